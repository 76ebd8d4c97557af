"""Deterministic, 64-byte aligned, stored ``.npz`` block files: writing bytes and reading them back (memory-mapped where possible)."""

from __future__ import annotations

import contextlib
import io
import re
import struct
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import BinaryIO

import numpy as np

from ..core.astlock import read_npy_header
from ..core.errors import StoreError
from .format import ALIGN, PAD_EXTRA_ID, ZIP_EPOCH

# --------------------------------------------------------------------------------
# Deterministic, aligned, stored .npz


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(arr), version=(1, 0), allow_pickle=False)
    return buf.getvalue()


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An uncompressed .npz of ``arrays`` (in order), byte-identical for equal input.

    Timestamps are the zip epoch, permissions fixed, and each member's local header
    carries an extra-field pad so its .npy (hence its data) starts 64-byte aligned.
    """
    return npz_buffer(arrays).getvalue()


def npz_buffer(arrays: Mapping[str, np.ndarray]) -> io.BytesIO:
    """:func:`npz_bytes` in the buffer it was written to (``getbuffer()`` spares a copy).

    Each member is what ``zipfile.ZipFile.writestr`` of its ``.npy`` bytes writes
    (writestr is that ``open(info, "w")`` and one write): here the ``.npy`` header
    and the array's own memory are written in turn, so the array is copied once,
    into the zip, instead of through three intermediate ``bytes``.
    """
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            a = np.ascontiguousarray(arr)
            if a.dtype.hasobject:
                raise ValueError(f"{name}: object arrays are not stored")
            head = io.BytesIO()  # what np.lib.format.write_array writes before the data, version 1.0
            np.lib.format.write_array_header_1_0(head, np.lib.format.header_data_from_array_1_0(a))
            header = head.getvalue()
            info = zipfile.ZipInfo(f"{name}.npy", date_time=ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_STORED
            info.create_system = 3  # Unix, on every host
            info.external_attr = 0o100644 << 16
            buf.seek(0, io.SEEK_END)
            start = buf.tell() + 30 + len(info.filename.encode("ascii"))  # 30: local header
            pad = (-(start + 4)) % ALIGN  # 4: the extra field's own id and length
            info.extra = struct.pack("<HH", PAD_EXTRA_ID, pad) + b"\0" * pad
            info.file_size = len(header) + a.nbytes
            with zf.open(info, mode="w") as dest:
                dest.write(header)
                dest.write(a.reshape(-1).view(np.uint8))
    return buf


_LOCAL_HEADER = struct.Struct("<4sHHHHHIIIHH")  # a zip member's local header, 30 bytes
# The .npy header numpy writes (and npz_bytes therefore): dict keys in this order, padded.
_NPY_HEADER = re.compile(
    rb"\{'descr': '([<>|=][a-zA-Z]\d+)', 'fortran_order': (False|True), 'shape': \(((?:\d+, )*\d*,?)\), \} *\n")


def npz_arrays_fast(mapped: np.ndarray) -> dict[str, np.ndarray] | None:
    """:func:`npz_arrays` of a whole .npz in memory, for what :func:`npz_bytes` writes.

    Walks the local headers and matches numpy's own .npy header text, without
    ``zipfile`` and ``ast.literal_eval`` (which cost a block far more than the match,
    and the latter serialises the loading threads on AST_LOCK; docs/performance.md,
    "Design measurements"). None for anything else (a data
    descriptor, compression, zip64, another header): the caller then parses it the
    general way.
    """
    out: dict[str, np.ndarray] = {}
    mv = memoryview(mapped)
    n, off = len(mapped), 0
    while off + 30 <= n and mv[off:off + 4] == b"PK\x03\x04":
        _, _, flags, method, _, _, _, csize, _, name_len, extra_len = _LOCAL_HEADER.unpack_from(mv, off)
        if flags & 0x08 or method != 0 or csize == 0xFFFFFFFF:
            return None
        start = off + 30 + name_len + extra_len
        end = start + csize
        if end > n or mv[start:start + 6] != b"\x93NUMPY":
            return None
        name = bytes(mv[off + 30:off + 30 + name_len]).decode("ascii", "replace")
        if mv[start + 6] == 1:
            hlen, hdr = struct.unpack_from("<H", mv, start + 8)[0], start + 10
        elif mv[start + 6] in (2, 3):
            hlen, hdr = struct.unpack_from("<I", mv, start + 8)[0], start + 12
        else:
            return None
        m = _NPY_HEADER.fullmatch(bytes(mv[hdr:hdr + hlen]))
        if m is None:
            return None
        dtype = np.dtype(m.group(1).decode("ascii"))
        shape = tuple(int(x) for x in m.group(3).decode("ascii").replace(",", " ").split())
        data = hdr + hlen
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if data + nbytes > end:
            return None
        order = "F" if m.group(2) == b"True" else "C"
        out[name.removesuffix(".npy")] = mapped[data:data + nbytes].view(dtype).reshape(shape, order=order)
        off = end
    return out if off + 4 <= n and mv[off:off + 4] == b"PK\x01\x02" else None  # the central directory next


def npz_arrays(path: Path, mmap: bool, mapped: np.ndarray | None = None,
                   file: BinaryIO | None = None) -> dict[str, np.ndarray]:
    """The arrays of a stored .npz, memory-mapped in place (or read, if ``mmap`` is False).

    With ``mapped`` (the whole file as a uint8 array, e.g. the np.memmap that was just
    verified) the arrays are views into it: the bytes checked are the bytes used.
    ``file``: the block already open (``path`` then only names it in errors).
    """
    if mapped is not None:
        fast = npz_arrays_fast(mapped)
        if fast is not None:
            return fast
    out: dict[str, np.ndarray] = {}
    opened = contextlib.nullcontext(file) if file is not None else open(path, "rb")
    with opened as f, zipfile.ZipFile(f) as zf:
        for info in zf.infolist():
            if info.compress_type != zipfile.ZIP_STORED:
                raise StoreError(f"{path}: member {info.filename} is compressed; not an avrcl block")
            f.seek(info.header_offset)
            local = f.read(30)
            if len(local) != 30 or local[:4] != b"PK\x03\x04":
                raise StoreError(f"{path}: bad zip local header for {info.filename}")
            name_len, extra_len = struct.unpack("<HH", local[26:30])
            f.seek(info.header_offset + 30 + name_len + extra_len)
            major, _minor = np.lib.format.read_magic(f)
            shape, fortran, dtype = read_npy_header(f, major)
            if dtype.hasobject:
                raise StoreError(f"{path}: member {info.filename} holds Python objects")
            offset = f.tell()
            count = int(np.prod(shape, dtype=np.int64))
            order = "F" if fortran else "C"
            key = info.filename.removesuffix(".npy")
            if mapped is not None:
                nbytes = count * dtype.itemsize
                if offset + nbytes > len(mapped):
                    raise StoreError(f"{path}: member {info.filename} is truncated")
                out[key] = mapped[offset : offset + nbytes].view(dtype).reshape(shape, order=order)
            elif mmap and count > 0:
                out[key] = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape, order=order)
            else:
                data = f.read(count * dtype.itemsize)
                if len(data) != count * dtype.itemsize:
                    raise StoreError(f"{path}: member {info.filename} is truncated")
                a = np.frombuffer(data, dtype=dtype).reshape(shape, order=order)
                out[key] = a
    return out
