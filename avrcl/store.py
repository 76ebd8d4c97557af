"""The coefficient store: per-block files of kept SH coefficients plus one manifest.

The store is the contract between preprocessing and rendering; its format is
documented, with a numpy-only reader, in ``docs/store.md`` (format version 1).

Layout of a store directory ``STORE.avr/``::

    manifest.json                      the only index: a block not listed here does not exist
    manifest.lock                      flock(2) target serialising manifest updates
    L{level}/T{type}/b{bx}_{by}_{bz}.npz   one block of one line type at one resolution level

A block file is an uncompressed (stored) ``.npz`` with fixed zip timestamps, so the
same coefficients always give the same bytes, and with every member's ``.npy`` data
64-byte aligned, so each array can be memory-mapped in place. It holds the block's
non-empty voxels only:

* ``voxel``   (n,) uint32, linear voxel index within the block, ``i + B*(j + B*k)``
  (block frame, x fastest), strictly increasing;
* ``offsets`` (n*nch + 1,) uint32, CSR row starts, row ``v*nch + c`` = voxel v, channel c;
* ``lm``      (ncoef,) uint16, flat SH index ``l*l + l + m``, increasing within a row;
* ``value``   (ncoef,) float32 or float16, the stored coefficient;
* ``scale``   (nch,) float32 powers of two, coefficient = ``value * scale[channel]``
  (all ones for float32; empty, shape (0,), in a block without voxels).

Writers: :func:`write_block` is a plain function for any worker process (temporary
file, fsync, rename, so a block is either complete or absent); the one coordinator
merges the returned :class:`BlockRecord` s into the manifest with
:meth:`StoreWriter.commit` (exclusive flock on ``manifest.lock``, temporary file,
fsync, rename). Readers: :func:`open_store` (lazy, one block at a time, checksums
verified on read).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import hashlib
import io
import json
import os
import re
import socket
import struct
import zipfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np

from .astlock import read_npy_header
from .durable import TEMPORARY_RE, fsync_dir, write_atomic
from .errors import StoreError
from .grid import Grid
from .paths import dir_beneath, open_beneath, pid_alive

FORMAT = "avrcl-store"
VERSION = 1
MANIFEST = "manifest.json"
LOCK = "manifest.lock"
ARRAYS = ("voxel", "offsets", "lm", "value", "scale")
PRECISIONS = ("float32", "float16")
# Members' .npy data start on this boundary (the .npy header itself pads to 64).
_ALIGN = 64
# Extra-field id of the alignment padding; the one Android's zipalign uses.
_PAD_EXTRA_ID = 0xD935
# Every zip member gets this timestamp (the zip epoch), so bytes depend on data only.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
# float16 stores value / scale with the channel's largest |value| in [2**14, 2**15):
# far from the float16 overflow (65504 < 2**16) and ~2**28 above its smallest normal.
_F16_TOP_EXP = 15

BlockXYZ = tuple[int, int, int]
BlockKey = tuple[int, int, BlockXYZ]  # (level, type index, (bx, by, bz))


# --------------------------------------------------------------------------------
# Records


@dataclass(frozen=True)
class BlockRecord:
    """What the manifest knows of one block file (the return value of :func:`write_block`).

    ``path``: POSIX path relative to the store root. ``block``: block index (block
    frame) in the grid of ``level``. ``bytes``: file size. ``voxels``: non-empty
    voxels stored. ``coeffs``: coefficients stored, over all voxels and channels.
    """

    path: str
    level: int
    type: int
    block: BlockXYZ
    sha256: str
    bytes: int
    voxels: int
    coeffs: int

    @property
    def key(self) -> BlockKey:
        return (self.level, self.type, self.block)

    def to_manifest(self) -> dict[str, Any]:
        return {
            "level": self.level,
            "type": self.type,
            "block": list(self.block),
            "sha256": self.sha256,
            "bytes": self.bytes,
            "voxels": self.voxels,
            "coeffs": self.coeffs,
        }

    @classmethod
    def from_manifest(cls, path: str, d: Mapping[str, Any], manifest: str | os.PathLike[str] = "manifest") -> BlockRecord:
        """The record of manifest entry ``path``; its path must be the block's own
        :func:`block_path` (relative, normalised, inside the store), else StoreError
        naming ``manifest`` and the entry: a manifest cannot point a reader elsewhere."""
        try:
            rec = cls(
                path=str(path),
                level=int(d["level"]),
                type=int(d["type"]),
                block=tuple(int(x) for x in d["block"]),  # type: ignore[arg-type]
                sha256=str(d["sha256"]),
                bytes=int(d["bytes"]),
                voxels=int(d["voxels"]),
                coeffs=int(d["coeffs"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{manifest}: entry {str(path)[:200]!r} is malformed: {exc}") from exc
        if len(rec.block) != 3 or rec.path != block_path(rec.level, rec.type, rec.block):
            raise StoreError(f"{manifest}: entry {str(path)[:200]!r} is not the path of its block "
                             f"(level {rec.level}, type {rec.type}, block {list(rec.block)}); block paths "
                             "must be L<level>/T<type>/b<x>_<y>_<z>.npz inside the store")
        return rec


def block_path(level: int, type_index: int, block_xyz: Sequence[int]) -> str:
    """Relative POSIX path of a block file: ``L{level}/T{type}/b{bx}_{by}_{bz}.npz``."""
    bx, by, bz = (int(x) for x in block_xyz)
    return f"L{int(level)}/T{int(type_index)}/b{bx}_{by}_{bz}.npz"


# --------------------------------------------------------------------------------
# Packing and value precision


def pack_coefficients(
    voxel_ids: np.ndarray, dense_coeffs: np.ndarray, keep_mask: np.ndarray, columns: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense truncated coefficients to the store's CSR arrays ``(offsets, lm, values)``.

    ``dense_coeffs``, ``keep_mask``: (n, nch, nc), one row per (voxel, channel) in the
    order of ``voxel_ids`` (n,). Returns ``offsets`` (n*nch + 1,) uint32, ``lm``
    (ncoef,) uint16 and ``values`` (ncoef,) float32. Pass only non-empty voxels: a
    voxel whose rows keep nothing is still stored (as empty rows). ``columns``: the
    flat SH index of each column, increasing, when the arrays hold only some (say the
    even orders); None: column j is index j.
    """
    c = np.asarray(dense_coeffs)
    m = np.asarray(keep_mask, dtype=bool)
    n = len(np.asarray(voxel_ids))
    if c.ndim != 3 or c.shape[0] != n or m.shape != c.shape:
        raise ValueError(
            f"need dense_coeffs and keep_mask of shape (n={n}, nch, nc), got {c.shape} and {m.shape}"
        )
    nc = c.shape[2]
    if nc > 1 << 16:
        raise ValueError(f"{nc} coefficients per row do not fit the uint16 lm index")
    rows = c.reshape(-1, nc)
    mr = m.reshape(-1, nc)
    counts = mr.sum(axis=1, dtype=np.int64)
    offsets = np.zeros(len(rows) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    if offsets[-1] >= 1 << 32:
        raise ValueError(f"{offsets[-1]} coefficients in one block overflow the uint32 offsets")
    r, col = np.nonzero(mr)  # row-major: lm increases within a row
    vals = rows[r, col].astype(np.float32)
    if columns is not None:
        cmap = np.asarray(columns, dtype=np.int64)
        if len(cmap) != nc or (nc and (cmap.min() < 0 or cmap.max() >= 1 << 16 or np.any(np.diff(cmap) <= 0))):
            raise ValueError(f"columns must be {nc} increasing indices below 65536")
        col = cmap[col]
    return offsets.astype(np.uint32), col.astype(np.uint16), vals


def quantize(
    values: np.ndarray, channel: np.ndarray, nch: int, precision: str
) -> tuple[np.ndarray, np.ndarray]:
    """Stored ``(value, scale)`` for float32 coefficients ``values`` of rows' ``channel``.

    float32: values unchanged, scales 1 (a lossless round trip). float16: per channel
    a power-of-two scale ``s`` with max|value|/s in [2**14, 2**15), stored value
    ``float16(value / s)``; the round trip's error per value is at most
    ``2**-11 * |value| + 2**-25 * s`` (float16's unit roundoff, plus half its
    subnormal spacing for values below ``2**-14 * s``, i.e. ~2**-28 of the channel's
    largest), and nothing overflows. Non-finite input raises ValueError.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    v = np.asarray(values, dtype=np.float32)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v))[0])
        raise ValueError(f"coefficient {bad} is not finite ({v[bad]!r})")
    if precision == "float32":
        return v, np.ones(nch, dtype=np.float32)
    peak = np.zeros(nch, dtype=np.float64)
    if len(v):
        np.maximum.at(peak, channel, np.abs(v.astype(np.float64)))
    _, exp = np.frexp(peak)  # peak = f * 2**exp, f in [0.5, 1); exp = 0 for peak 0
    exp = np.where(peak > 0, exp - _F16_TOP_EXP, 0)
    # The smallest float32 is 2**-149; clamp so the scale stays representable (and
    # float16 then holds the channel's largest value a little lower, still finite).
    scale = np.ldexp(1.0, np.clip(exp, -149, 127)).astype(np.float32)
    stored = (v.astype(np.float64) / scale.astype(np.float64)[channel]).astype(np.float16)
    return stored, scale


def dequantize(value: np.ndarray, scale: np.ndarray, channel: np.ndarray) -> np.ndarray:
    """float32 coefficients from stored ``value`` and per-channel ``scale``."""
    v = np.asarray(value).astype(np.float32)
    if len(scale) == 0:
        return v
    return v * np.asarray(scale, dtype=np.float32)[channel]


def _row_channel(offsets: np.ndarray, nch: int) -> np.ndarray:
    """Channel of every stored coefficient, from the CSR row starts."""
    counts = np.diff(np.asarray(offsets, dtype=np.int64))
    return np.repeat(np.arange(len(counts), dtype=np.int64) % max(nch, 1), counts)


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
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in arrays.items():
            payload = _npy_bytes(arr)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_STORED
            info.create_system = 3  # Unix, on every host
            info.external_attr = 0o100644 << 16
            buf.seek(0, io.SEEK_END)
            start = buf.tell() + 30 + len(info.filename.encode("ascii"))  # 30: local header
            pad = (-(start + 4)) % _ALIGN  # 4: the extra field's own id and length
            info.extra = struct.pack("<HH", _PAD_EXTRA_ID, pad) + b"\0" * pad
            zf.writestr(info, payload)
    return buf.getvalue()


_LOCAL_HEADER = struct.Struct("<4sHHHHHIIIHH")  # a zip member's local header, 30 bytes
# The .npy header numpy writes (and npz_bytes therefore): dict keys in this order, padded.
_NPY_HEADER = re.compile(
    rb"\{'descr': '([<>|=][a-zA-Z]\d+)', 'fortran_order': (False|True), 'shape': \(((?:\d+, )*\d*,?)\), \} *\n")


def npz_arrays_fast(mapped: np.ndarray) -> dict[str, np.ndarray] | None:
    """:func:`npz_arrays` of a whole .npz in memory, for what :func:`npz_bytes` writes.

    Walks the local headers and matches numpy's own .npy header text, without
    ``zipfile`` and ``ast.literal_eval`` (1.1 ms against 0.06 ms a block here; the
    latter serialised the loading threads on AST_LOCK). None for anything else (a data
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


# --------------------------------------------------------------------------------
# Durable file writes


def _sync_files(root: Path, rels: Sequence[str]) -> None:
    """fsync files under ``root`` and then their directories (each once)."""
    try:
        for rel in rels:
            fd = open_beneath(root, rel)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        for d in sorted({rel.rpartition("/")[0] for rel in rels}):
            with dir_beneath(root, d.split("/") if d else ()) as dfd:
                fsync_dir(dfd)
    except OSError as exc:
        raise StoreError(f"{root}: syncing block files before the commit failed ({exc.strerror or exc})") from exc


def _atomic_write(root: Path, rel: str, data: bytes, durable: bool = True) -> None:
    """Write ``data`` to ``root/rel`` with :func:`avrcl.durable.write_atomic`.

    The folders below ``root`` are made as needed and opened without following
    symlinks (:func:`avrcl.paths.dir_beneath`), and the file is made and renamed
    relative to its folder's descriptor: a folder swapped for a link mid-job makes
    the write fail instead of landing outside the store.

    ``durable=False`` skips the fsyncs (of the file and of its directory): the rename
    is still atomic for readers, but after a power loss the file may be short, so
    whoever relies on it must sync it first (:meth:`StoreWriter.commit` does).
    """
    final = root / rel
    folder, _, name = rel.rpartition("/")
    try:
        with dir_beneath(root, folder.split("/") if folder else (), create=True) as dfd:
            write_atomic(name, data, durable=durable, dir_fd=dfd, mode=0o644)
    except BaseException as exc:
        if isinstance(exc, OSError):
            full = exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
            what = "ran out of space (disk full, quota or file size limit)" if full else "failed"
            raise StoreError(
                f"writing {final} {what} ({exc.strerror or exc}); the store is unchanged, fix that and rerun"
            ) from exc
        raise


def _sha256_fd(fd: int) -> str:
    with os.fdopen(os.dup(fd), "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


# --------------------------------------------------------------------------------
# Worker side: one block


def write_block(
    store_path: str | os.PathLike[str],
    level: int,
    type_index: int,
    block_xyz: Sequence[int],
    voxel_ids: np.ndarray,
    offsets: np.ndarray,
    lm: np.ndarray,
    values: np.ndarray,
    precision: str | None = None,
    *,
    nch: int | None = None,
    durable: bool = True,
) -> BlockRecord:
    """Write one block file atomically; return its record for :meth:`StoreWriter.commit`.

    ``voxel_ids`` (n,): linear voxel indices within the block (block frame, x fastest),
    strictly increasing. ``offsets`` (n*nch + 1,), ``lm`` and ``values`` (ncoef,): CSR
    as from :func:`pack_coefficients`, ``values`` in float32. ``nch`` is inferred from
    ``offsets`` when omitted; ``precision`` is read from the manifest when omitted
    (pass it to spare workers the read). Overwrites an existing (say, corrupt) file of the same
    block. Equal input gives byte-identical files. Needs no shared state beyond the
    directory: safe in any worker process; the block is invisible to readers until
    the coordinator commits the record. ``durable=False`` leaves the fsyncs to that
    commit (which syncs every file it records), so a worker never waits on the disk.
    """
    where = f"block L{level}/T{type_index}/{tuple(int(x) for x in block_xyz)}"
    vox = np.asarray(voxel_ids)
    off = np.asarray(offsets)
    lmi = np.asarray(lm)
    val = np.asarray(values)
    n = len(vox)
    if vox.ndim != 1 or off.ndim != 1 or lmi.ndim != 1 or val.ndim != 1:
        raise StoreError(f"{where}: voxel_ids, offsets, lm and values must be 1-D")
    if n and nch is None:
        if (len(off) - 1) % n:
            raise StoreError(f"{where}: {len(off)} offsets do not fit {n} voxels")
        nch = (len(off) - 1) // n
    nch_i = int(nch) if n and nch is not None else 0
    if n and len(off) != n * nch_i + 1:
        raise StoreError(f"{where}: need n*nch+1 = {n * nch_i + 1} offsets, got {len(off)}")
    if n == 0 and (len(off) != 1 or len(lmi) or len(val)):
        raise StoreError(f"{where}: a block without voxels needs offsets [0] and no coefficients")
    if len(lmi) != len(val) or int(off[0]) != 0 or int(off[-1]) != len(val):
        raise StoreError(f"{where}: offsets [0, ..., {int(off[-1])}] do not span {len(val)} coefficients")
    if np.any(np.diff(off.astype(np.int64)) < 0):
        raise StoreError(f"{where}: offsets decrease")
    if n and (vox.min() < 0 or vox.max() >= 1 << 32 or np.any(np.diff(vox.astype(np.int64)) <= 0)):
        raise StoreError(f"{where}: voxel ids must be strictly increasing uint32")
    if len(lmi) and (lmi.min() < 0 or lmi.max() >= 1 << 16):
        raise StoreError(f"{where}: lm indices must fit uint16")
    if precision is None:
        precision = str(_read_manifest(Path(store_path))["precision"])
    try:
        stored, scale = quantize(val, _row_channel(off, nch_i), nch_i, precision)
    except ValueError as exc:
        raise StoreError(f"{where}: {exc}") from exc
    data = npz_bytes(
        {
            "voxel": vox.astype(np.uint32),
            "offsets": off.astype(np.uint32),
            "lm": lmi.astype(np.uint16),
            "value": stored,
            "scale": scale,
        }
    )
    rel = block_path(level, type_index, block_xyz)
    _atomic_write(Path(store_path), rel, data, durable)
    return BlockRecord(
        path=rel,
        level=int(level),
        type=int(type_index),
        block=tuple(int(x) for x in block_xyz),  # type: ignore[arg-type]
        sha256=hashlib.sha256(data).hexdigest(),
        bytes=len(data),
        voxels=n,
        coeffs=len(val),
    )


# --------------------------------------------------------------------------------
# Manifest


def _grid_dict(g: Grid | Mapping[str, Any]) -> dict[str, Any]:
    if isinstance(g, Grid):
        return g.to_dict()
    d = dict(g)
    # Accept the contract's interim names too (voxel_size, dims).
    if "h" not in d and "voxel_size" in d:
        d["h"] = d["voxel_size"]
    if "shape" not in d and "dims" in d:
        d["shape"] = d["dims"]
    return Grid.from_dict(d).to_dict()


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    return obj


def _read_manifest(root: Path) -> dict[str, Any]:
    p = root / MANIFEST
    try:
        with os.fdopen(open_beneath(root, MANIFEST), "rb") as f:
            text = f.read().decode("utf-8")
    except FileNotFoundError as exc:
        raise StoreError(f"{root}: not an avrcl store (no {MANIFEST})") from exc
    except OSError as exc:
        raise StoreError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    try:
        man = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise StoreError(f"{p}: not valid JSON ({exc})") from exc
    if not isinstance(man, dict) or man.get("format") != FORMAT:
        raise StoreError(f"{p}: not an avrcl store manifest (format {man.get('format')!r})")
    if man.get("version") != VERSION:
        raise StoreError(
            f"{p}: store format version {man.get('version')!r}; this avrcl reads version {VERSION}"
        )
    for k in ("levels", "types", "channels", "sh", "precision", "blocks"):
        if k not in man:
            raise StoreError(f"{p}: manifest lacks {k!r}")
    return man


def manifest_text(man: Mapping[str, Any]) -> str:
    """The manifest as JSON: the header indented, then one line per block (readable, diffable)."""
    head = {k: v for k, v in man.items() if k != "blocks"}
    rows = [f"  {json.dumps(p)}: {json.dumps(d)}" for p, d in man.get("blocks", {}).items()]
    return json.dumps(head, indent=1)[:-2] + ',\n "blocks": {\n' + ",\n".join(rows) + "\n }\n}\n"


def _write_manifest(root: Path, man: Mapping[str, Any]) -> None:
    _atomic_write(root, MANIFEST, manifest_text(man).encode("utf-8"))


@contextlib.contextmanager
def _manifest_lock(root: Path) -> Iterator[None]:
    # flock(2) serialises read-modify-write of the manifest between processes, on
    # this host and (NFSv4; Lustre mounted with -o flock) across hosts.
    fd = open_beneath(root, LOCK, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _sort_blocks(blocks: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    def key(item: tuple[str, Mapping[str, Any]]) -> tuple[int, int, tuple[int, ...]]:
        d = item[1]
        return (int(d["level"]), int(d["type"]), tuple(int(x) for x in d["block"]))

    return dict(sorted(blocks.items(), key=key))


@dataclass(frozen=True)
class StoreCheck:
    """Result of checking listed block files: valid, missing and corrupt (path, reason)."""

    ok: tuple[BlockRecord, ...]
    missing: tuple[BlockRecord, ...]
    corrupt: tuple[tuple[BlockRecord, str], ...]

    @property
    def clean(self) -> bool:
        return not self.missing and not self.corrupt


def _check_record(root: Path, rec: BlockRecord, verify: str) -> str | None:
    """None if the block file matches its record, else why not ("missing" or a reason)."""
    try:
        fd = open_beneath(root, rec.path)
    except FileNotFoundError:
        return "missing"
    try:
        size = os.fstat(fd).st_size
        if size != rec.bytes:
            return f"{size} bytes, manifest says {rec.bytes}"
        if verify == "sha256":
            got = _sha256_fd(fd)
            if got != rec.sha256:
                return f"sha256 {got[:12]}..., manifest says {rec.sha256[:12]}..."
    finally:
        os.close(fd)
    return None


def _check_bytes(data: np.ndarray, rec: BlockRecord) -> str | None:
    """None if a block file's bytes (uint8) match its record, else why not (as :func:`_check_record`)."""
    if len(data) != rec.bytes:
        return f"{len(data)} bytes, manifest says {rec.bytes}"
    got = hashlib.sha256(data).hexdigest()
    if got != rec.sha256:
        return f"sha256 {got[:12]}..., manifest says {rec.sha256[:12]}..."
    return None


def check_blocks(root: Path, records: Iterable[BlockRecord], verify: str = "sha256") -> StoreCheck:
    """Check block files against their records (``verify``: "sha256" or "size" only)."""
    ok, missing, corrupt = [], [], []
    for rec in records:
        why = _check_record(root, rec, verify)
        if why is None:
            ok.append(rec)
        elif why == "missing":
            missing.append(rec)
        else:
            corrupt.append((rec, why))
    return StoreCheck(tuple(ok), tuple(missing), tuple(corrupt))


def store_header(
    grids_per_level: Sequence[Grid | Mapping[str, Any]],
    types: Sequence[str],
    channels: Sequence[str],
    sh_order: int,
    precision: str = "float32",
    scene_dict: Mapping[str, Any] | Any = None,
) -> dict[str, Any]:
    """The manifest's description of a store (everything but its blocks and sizes): what
    :meth:`StoreWriter.create` writes and what a re-run is compared against."""
    if not grids_per_level:
        raise StoreError("a store needs at least one level")
    if not types or len(set(types)) != len(types):
        raise StoreError(f"line type names must be non-empty and unique, got {list(types)}")
    if not channels or len(set(channels)) != len(channels):
        raise StoreError(f"channel names must be non-empty and unique, got {list(channels)}")
    if precision not in PRECISIONS:
        raise StoreError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    order = int(sh_order)
    if not 0 <= order <= 255:
        raise StoreError(f"SH order must be in 0..255 (uint16 lm), got {sh_order}")
    grids = [_grid_dict(g) for g in grids_per_level]
    header: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "grid": grids[0],
        "levels": [{"level": i, "grid": g} for i, g in enumerate(grids)],
        "types": [str(t) for t in types],
        "channels": [str(c) for c in channels],
        "sh": {
            "order": order,
            "n_coeffs": (order + 1) ** 2,
            "index": "l*l+l+m",
            "basis": "real orthonormal spherical harmonics (avrcl.sh.real_sh)",
        },
        "precision": precision,
        "scene": _jsonable(scene_dict) if scene_dict is not None else {},
    }
    try:
        header = json.loads(json.dumps(header))  # tuples to lists, and fail early
    except (TypeError, ValueError) as exc:
        raise StoreError(f"scene description is not JSON-serialisable: {exc}") from exc
    return header


class StoreWriter:
    """The coordinator's handle on a store: creates it and commits block records.

    Only the manifest is shared state; every update of it takes the store's flock, so
    even two coordinator processes cannot lose each other's records.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self._header = _read_manifest(self.path)

    # -- construction ----------------------------------------------------------

    @classmethod
    def create(
        cls,
        path: str | os.PathLike[str],
        grids_per_level: Sequence[Grid | Mapping[str, Any]],
        types: Sequence[str],
        channels: Sequence[str],
        sh_order: int,
        precision: Literal["float32", "float16"] = "float32",
        scene_dict: Mapping[str, Any] | Any = None,
        raw_segment_bytes: int | Sequence[int] | None = None,
        exist_ok: bool = False,
        inputs: Sequence[Mapping[str, Any]] | None = None,
        expected_blocks: int | None = None,
    ) -> StoreWriter:
        """Create an empty store (no blocks) at ``path``.

        ``grids_per_level``: level 0 (finest) first. ``types``: line type names (type
        index = position). ``channels``: channel names, in array order. ``sh_order``:
        highest SH order L (nc = (L+1)**2). ``scene_dict``: JSON-ready scene description
        (a dataclass is converted). ``raw_segment_bytes``: bytes of the input segments,
        total or per type (for Figure 8's comparison). With ``exist_ok`` an existing
        store of identical description is opened for resuming; a different one is an error.
        ``inputs``: what the store was made from (bytes, digest and radius per input
        file, no path), recorded so a re-run with other inputs is told apart
        (``manifest["inputs"]``).
        ``expected_blocks``: block files the finished store will list (all levels and
        types), so a reader can tell an incomplete store (``manifest["expected_blocks"]``).
        """
        root = Path(path)
        header = store_header(grids_per_level, types, channels, sh_order, precision, scene_dict)
        try:
            root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create store directory {root}: {exc.strerror or exc}") from exc
        # Decide under the lock, so that two coordinators creating one store agree.
        with _manifest_lock(root):
            if not (root / MANIFEST).exists():
                from . import __version__  # here: avrcl/__init__ may be importing this module

                man = dict(
                    header,
                    writer=f"avrcl {__version__}",
                    **_raw_fields(raw_segment_bytes, len(types)),
                    **({"inputs": [dict(i) for i in inputs]} if inputs is not None else {}),
                    **({"expected_blocks": int(expected_blocks)} if expected_blocks is not None else {}),
                    blocks={},
                )
                _write_manifest(root, man)
            elif not exist_ok:
                raise StoreError(f"{root}: a store exists already (pass exist_ok to resume it)")
            else:
                man = _read_manifest(root)
                old = {k: man.get(k) for k in header}
                if old != header:
                    diff = sorted(k for k in header if old[k] != header[k])
                    raise StoreError(f"{root}: existing store differs in {diff}; use another path")
                if raw_segment_bytes is not None:
                    man.update(_raw_fields(raw_segment_bytes, len(types)))
                    _write_manifest(root, man)
        return cls(root)

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> StoreWriter:
        """Open an existing store to resume writing it."""
        return cls(path)

    # -- description -------------------------------------------------------------

    @property
    def header(self) -> dict[str, Any]:
        """The manifest as read when opened (blocks as then)."""
        return dict(self._header)

    @property
    def precision(self) -> str:
        return str(self._header["precision"])

    @property
    def types(self) -> list[str]:
        return list(self._header["types"])

    @property
    def channels(self) -> list[str]:
        return list(self._header["channels"])

    def grid(self, level: int = 0) -> Grid:
        return Grid.from_dict(self._header["levels"][level]["grid"])

    def records(self) -> list[BlockRecord]:
        """Committed block records, as the manifest holds them now."""
        man = _read_manifest(self.path)
        return [BlockRecord.from_manifest(p, d, self.path / MANIFEST) for p, d in man["blocks"].items()]

    # -- updates -------------------------------------------------------------------

    def commit(self, records: Iterable[BlockRecord], verify: Literal["size", "sha256"] = "size") -> None:
        """Merge block records into the manifest, atomically and under the store's lock.

        Each record's file must exist with the recorded size (``verify="sha256"`` also
        rehashes it), and is synced to disk with its directory before the manifest
        names it (a no-op for files written durably; workers write with
        ``durable=False`` so the disk works while they compute). A record replaces an
        earlier one of the same block. Commit in batches: each call rewrites the
        whole manifest.
        """
        recs = list(records)
        if not recs:
            return
        levels = self._header["levels"]
        ntypes = len(self._header["types"])
        for r in recs:
            if not 0 <= r.level < len(levels):
                raise StoreError(f"{r.path}: level {r.level} not in 0..{len(levels) - 1}")
            if not 0 <= r.type < ntypes:
                raise StoreError(f"{r.path}: type {r.type} not in 0..{ntypes - 1}")
            nb = Grid.from_dict(levels[r.level]["grid"]).n_blocks
            if len(r.block) != 3 or not all(0 <= b < n for b, n in zip(r.block, nb, strict=True)):
                raise StoreError(f"{r.path}: block {r.block} outside the level's {nb} blocks")
            if r.path != block_path(r.level, r.type, r.block):
                raise StoreError(f"{r.path}: path does not match block {r.key}")
            why = _check_record(self.path, r, verify)
            if why is not None:
                raise StoreError(f"{self.path / r.path}: cannot commit, block file {why}")
        _sync_files(self.path, [r.path for r in recs])
        with _manifest_lock(self.path):
            man = _read_manifest(self.path)  # fresh: another coordinator may have committed
            blocks = dict(man["blocks"])
            for r in recs:
                blocks[r.path] = r.to_manifest()
            man["blocks"] = _sort_blocks(blocks)
            _write_manifest(self.path, man)

    def forget(self, keys: Iterable[BlockKey | BlockRecord]) -> None:
        """Drop blocks from the manifest (their files stay; readers no longer see them)."""
        paths = {k.path if isinstance(k, BlockRecord) else block_path(k[0], k[1], k[2]) for k in keys}
        with _manifest_lock(self.path):
            man = _read_manifest(self.path)
            man["blocks"] = {p: d for p, d in man["blocks"].items() if p not in paths}
            _write_manifest(self.path, man)

    def set_raw_segment_bytes(self, raw_segment_bytes: int | Sequence[int]) -> None:
        """Record the input segments' size (total or per type) for the store/raw ratio."""
        fields = _raw_fields(raw_segment_bytes, len(self._header["types"]))
        with _manifest_lock(self.path):
            man = _read_manifest(self.path)
            man.update(fields)
            _write_manifest(self.path, man)

    # -- resuming ------------------------------------------------------------------

    def check(self, verify: Literal["size", "sha256"] = "sha256") -> StoreCheck:
        """Committed blocks whose files are valid, missing, or corrupt."""
        return check_blocks(self.path, self.records(), verify)

    def done_blocks(self, verify: Literal["size", "sha256"] = "sha256") -> set[BlockKey]:
        """Keys ``(level, type, (bx, by, bz))`` of committed blocks whose files are valid.

        Anything else (never written, interrupted, missing, corrupt) is to be redone:
        rerunning its job rewrites the file and recommits the record.
        """
        return {r.key for r in self.check(verify).ok}

    def clean_temporaries(self) -> list[Path]:
        """Remove temporary files left by interrupted writers of this host; return them.

        Only files whose writer process (host and pid in the name) is gone are removed,
        so running writers are safe.
        """
        host = socket.gethostname()
        removed = []
        # The store's own folders only (the root and L*/T*), links not followed, and
        # only temporaries of the store's files (avrcl.durable.temporary_name):
        # .<manifest.json|bN_N_N.npz>.tmp-<host>-<pid>-<8 hex>.
        for folder, dirs, files in os.walk(self.path, followlinks=False):
            rel = Path(folder).relative_to(self.path).parts
            dirs[:] = [d for d in dirs if len(rel) < 2 and re.fullmatch(r"[LT]\d+", d)]
            for name in files:
                m = _temporary(name)
                if m is None or m["host"] != host or pid_alive(int(m["pid"])):
                    continue
                if not (m["final"] in (MANIFEST, LOCK) if not rel else re.fullmatch(r"b\d+_\d+_\d+\.npz", m["final"])):
                    continue
                p = Path(folder) / name
                with contextlib.suppress(FileNotFoundError):
                    if not p.is_symlink() and p.is_file():
                        p.unlink()
                        removed.append(p)
        return removed


# ------------------------------------------------------------------ what avrcl wrote

_BLOCK_NAME_RE = re.compile(r"b\d+_\d+_\d+\.npz")


def _own_files(root: Path) -> tuple[list[Path], list[Path], str | None]:
    """(files, folders) of a store that avrcl wrote, deepest folders first, and None; or
    what in it avrcl did not write (then the lists are incomplete)."""
    files: list[Path] = []
    folders: list[Path] = []
    for folder, dirs, names in os.walk(root, topdown=True, followlinks=False):
        rel = Path(folder).relative_to(root).parts
        for d in dirs:
            ok = len(rel) < 2 and re.fullmatch(r"L\d+" if not rel else r"T\d+", d)
            if not ok or os.path.islink(os.path.join(folder, d)):
                return files, folders, f"{Path(folder, d).relative_to(root)} is not a folder avrcl wrote"
        for n in names:
            m = _temporary(n)
            ours = (n in (MANIFEST, LOCK) or (m is not None and m["final"] == MANIFEST)) if not rel else \
                len(rel) == 2 and (_BLOCK_NAME_RE.fullmatch(n) or (m is not None and _BLOCK_NAME_RE.fullmatch(m["final"])))
            if not ours or os.path.islink(os.path.join(folder, n)):
                return files, folders, f"{Path(folder, n).relative_to(root)} is not a file avrcl wrote"
            files.append(Path(folder, n))
        folders.append(Path(folder))
    return files, folders[::-1], None


def foreign_store_content(root: str | os.PathLike[str]) -> str | None:
    """None if ``root`` is an avrcl store holding only what avrcl writes there (the
    manifest of this format, its lock, L*/T*/b*.npz and their temporaries), else why not."""
    r = Path(root)
    if r.is_symlink() or not r.is_dir():
        return "it is not a folder"
    try:
        _read_manifest(r)
    except StoreError as exc:
        return str(exc)
    return _own_files(r)[2]


def remove_store(root: str | os.PathLike[str]) -> None:
    """Delete a store avrcl wrote, known file by known file; refuses (StoreError, naming
    what is foreign) before deleting anything when it holds anything else."""
    r = Path(root)
    why = foreign_store_content(r)
    if why is not None:
        raise StoreError(f"{r}: refusing to delete it: {why}")
    files, folders, _ = _own_files(r)
    for f in files:
        with contextlib.suppress(FileNotFoundError):
            f.unlink()
    for d in folders:
        d.rmdir()


def _temporary(name: str) -> re.Match[str] | None:
    """``name`` parsed as a temporary of a store file (those carry no suffix), or None."""
    m = TEMPORARY_RE.fullmatch(name)
    return m if m is not None and m["suffix"] is None else None


def _raw_fields(raw: int | Sequence[int] | None, ntypes: int) -> dict[str, Any]:
    if raw is None:
        return {"raw_segment_bytes": None, "raw_segment_bytes_per_type": None}
    if isinstance(raw, int | np.integer):
        return {"raw_segment_bytes": int(raw), "raw_segment_bytes_per_type": None}
    per = [int(x) for x in raw]
    if len(per) != ntypes:
        raise StoreError(f"raw_segment_bytes per type: need {ntypes} numbers, got {len(per)}")
    return {"raw_segment_bytes": sum(per), "raw_segment_bytes_per_type": per}


# --------------------------------------------------------------------------------
# Reader


@dataclass(frozen=True)
class BlockData:
    """One block's arrays as stored (memory-mapped), with what is needed to use them.

    ``voxel`` (n,) uint32 block-frame linear index; ``offsets`` (n*nch+1,) uint32;
    ``lm`` (ncoef,) uint16; ``value`` (ncoef,) stored dtype; ``scale`` (nch,) float32.
    """

    record: BlockRecord
    voxel: np.ndarray
    offsets: np.ndarray
    lm: np.ndarray
    value: np.ndarray
    scale: np.ndarray
    nch: int
    nc: int
    block_size: int

    @property
    def n(self) -> int:
        return len(self.voxel)

    def values_float32(self) -> np.ndarray:
        """Coefficient values (ncoef,) float32, scale applied."""
        return dequantize(self.value, self.scale, _row_channel(self.offsets, self.nch))

    def dense(self) -> np.ndarray:
        """Coefficients (n, nch, nc) float32, zero where truncation dropped them."""
        out = np.zeros((self.n * self.nch, self.nc), dtype=np.float32)
        counts = np.diff(self.offsets.astype(np.int64))
        rows = np.repeat(np.arange(self.n * self.nch, dtype=np.int64), counts)
        out[rows, self.lm.astype(np.int64)] = self.values_float32()
        return out.reshape(self.n, self.nch, self.nc)

    def voxel_local(self) -> np.ndarray:
        """Block-frame voxel indices (n, 3) int64: (i, j, k) in [0, B)."""
        v = self.voxel.astype(np.int64)
        b = self.block_size
        return np.stack([v % b, (v // b) % b, v // (b * b)], axis=1)

    def voxel_xyz(self) -> np.ndarray:
        """Grid voxel indices (n, 3) int64 of the stored voxels (voxel frame)."""
        return self.voxel_local() + np.asarray(self.record.block, dtype=np.int64) * self.block_size


def _validate_block(
    rec: BlockRecord, a: Mapping[str, np.ndarray], nch: int, nc: int, block_size: int, precision: str
) -> None:
    """Structural checks of a block's arrays; a wrong file raises StoreError naming it."""
    missing = [k for k in ARRAYS if k not in a]
    if missing:
        raise StoreError(f"{rec.path}: block file lacks arrays {missing}")
    n = len(a["voxel"])
    off = a["offsets"]
    problems = []
    if n != rec.voxels or len(a["value"]) != rec.coeffs or len(a["lm"]) != rec.coeffs:
        problems.append("sizes differ from the manifest")
    elif len(off) != (n * nch + 1 if n else 1) or (len(off) and int(off[-1]) != rec.coeffs):
        problems.append("offsets do not match the voxels and coefficients")
    elif n and (int(a["voxel"].max()) >= block_size**3):
        problems.append("voxel index outside the block")
    elif rec.coeffs and int(a["lm"].max()) >= nc:
        problems.append("lm index beyond the SH order")
    elif n and len(a["scale"]) != nch:
        problems.append("scale has the wrong length")
    elif a["value"].dtype != np.dtype(precision):
        problems.append(f"values are {a['value'].dtype}, the store is {precision}")
    if problems:
        raise StoreError(f"{rec.path}: corrupt block file: {problems[0]}")


class Store:
    """A read-only, lazy view of a store: the manifest now, block files on demand.

    Use :func:`open_store`. Block keys are ``(level, type, (bx, by, bz))`` with type an
    index or name, a :class:`BlockRecord`, or the record's relative path.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.manifest = _read_manifest(self.path)
        where = self.path / MANIFEST
        self._records = {p: BlockRecord.from_manifest(p, d, where) for p, d in self.manifest["blocks"].items()}
        self._grids = [Grid.from_dict(lv["grid"]) for lv in self.manifest["levels"]]

    # -- description -----------------------------------------------------------

    @property
    def levels(self) -> int:
        return len(self._grids)

    def grid(self, level: int = 0) -> Grid:
        return self._grids[level]

    @property
    def types(self) -> list[str]:
        return list(self.manifest["types"])

    @property
    def channels(self) -> list[str]:
        return list(self.manifest["channels"])

    @property
    def nch(self) -> int:
        return len(self.manifest["channels"])

    @property
    def sh_order(self) -> int:
        return int(self.manifest["sh"]["order"])

    @property
    def nc(self) -> int:
        return (self.sh_order + 1) ** 2

    @property
    def precision(self) -> str:
        return str(self.manifest["precision"])

    @property
    def scene(self) -> dict[str, Any]:
        return dict(self.manifest.get("scene") or {})

    @property
    def expected_blocks(self) -> int | None:
        """Block files the finished store lists (all levels and types); None where the
        manifest does not say (older stores)."""
        want = self.manifest.get("expected_blocks")
        return int(want) if isinstance(want, int) else None

    @property
    def missing_blocks(self) -> int | None:
        """Block files the finished store will list that it does not yet (its job is
        running or was stopped); None where the manifest does not say (older stores)."""
        want = self.expected_blocks
        return max(0, want - len(self._records)) if want is not None else None

    def type_index(self, t: int | str) -> int:
        if isinstance(t, str):
            try:
                return self.types.index(t)
            except ValueError:
                raise StoreError(f"{self.path}: no line type {t!r}; types are {self.types}") from None
        if not 0 <= int(t) < len(self.types):
            raise StoreError(f"{self.path}: type index {t} not in 0..{len(self.types) - 1}")
        return int(t)

    # -- blocks ----------------------------------------------------------------

    def blocks(self, level: int = 0, type: int | str | None = None) -> list[BlockRecord]:  # noqa: A002
        """Committed blocks of ``level`` (and line ``type``, or all), in (type, block) order."""
        ti = None if type is None else self.type_index(type)
        return [r for r in self._records.values() if r.level == level and (ti is None or r.type == ti)]

    def record(self, key: BlockKey | BlockRecord | str) -> BlockRecord:
        """The manifest record of a block; StoreError if the block does not exist."""
        if isinstance(key, BlockRecord):
            path = key.path
        elif isinstance(key, str):
            path = key
        else:
            level, t, xyz = key
            path = block_path(level, self.type_index(t), xyz)
        try:
            return self._records[path]
        except KeyError:
            raise StoreError(f"{self.path}: block {path} is not in the store") from None

    def read_block(self, key: BlockKey | BlockRecord | str, verify: bool = True) -> BlockData:
        """One block's arrays: memory-mapped, or with ``verify`` views into the verified bytes.

        With ``verify`` the file is read once into memory, its size and sha256 are
        checked against the manifest, and the arrays are parsed from those same bytes
        (so what is used is exactly what was verified); a missing or corrupt file
        raises StoreError naming it. Safe to call from several threads at once (file
        reads and hashing release the GIL).
        """
        rec = self.record(key)
        p = self.path / rec.path
        mapped: np.ndarray | None = None
        try:
            # Opened below the store without following links (the record's path is its
            # block's own, checked when the manifest was read).
            f = os.fdopen(open_beneath(self.path, rec.path), "rb")
        except FileNotFoundError:
            raise StoreError(f"{p}: block file missing (listed in the manifest); rerun its job") from None
        except OSError as exc:
            raise StoreError(f"{p}: unreadable block file ({exc.strerror or exc})") from None
        with f:
            size = os.fstat(f.fileno()).st_size
            if verify:
                why = f"{size} bytes, manifest says {rec.bytes}" if size != rec.bytes else None
                if why is None:
                    try:
                        mapped = np.memmap(f, dtype=np.uint8, mode="r")
                    except (ValueError, OSError) as exc:
                        raise StoreError(f"{p}: unreadable block file ({exc})") from exc
                    why = _check_bytes(mapped, rec)
                if why is not None:
                    raise StoreError(f"{p}: corrupt block file ({why}); rerun its job")
            elif size:
                try:
                    mapped = np.memmap(f, dtype=np.uint8, mode="r")
                except (ValueError, OSError) as exc:
                    raise StoreError(f"{p}: unreadable block file ({exc})") from exc
            try:
                arrays = npz_arrays(p, mmap=True, mapped=mapped, file=f)
            except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
                raise StoreError(f"{p}: unreadable block file ({exc})") from exc
        _validate_block(rec, arrays, self.nch, self.nc, self._grids[rec.level].block_size, self.precision)
        return BlockData(
            record=rec,
            voxel=arrays["voxel"],
            offsets=arrays["offsets"],
            lm=arrays["lm"],
            value=arrays["value"],
            scale=arrays["scale"],
            nch=self.nch,
            nc=self.nc,
            block_size=self._grids[rec.level].block_size,
        )

    def dense_block(
        self, key: BlockKey | BlockRecord | str, verify: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(voxel_ids (n,) uint32, coeffs (n, nch, nc) float32)`` of one block."""
        b = self.read_block(key, verify)
        return np.asarray(b.voxel), b.dense()

    def region(
        self,
        level: int,
        lo_voxel: Sequence[int],
        hi_voxel: Sequence[int],
        type: int | str | None = None,  # noqa: A002
        verify: bool = True,
    ) -> Iterator[BlockData]:
        """Blocks overlapping the voxel box ``[lo_voxel, hi_voxel)`` (voxel frame), one at a time.

        Whole blocks are yielded; filter with :meth:`BlockData.voxel_xyz` if needed.
        """
        for rec in blocks_in_box(self.blocks(level, type), self._grids[level].block_size, lo_voxel, hi_voxel):
            yield self.read_block(rec, verify)

    def check(self, verify: Literal["size", "sha256"] = "sha256") -> StoreCheck:
        """Which listed block files are valid, missing or corrupt."""
        return check_blocks(self.path, self._records.values(), verify)

    # -- summary -----------------------------------------------------------------

    def summary(self) -> dict[str, Any]:
        """What ``avrcl info`` prints: grid, types, blocks, voxels, coefficients, bytes.

        ``bytes`` counts block files plus the manifest; ``bytes_vs_raw_segments`` is
        that over the input segments' bytes (the paper's Figure 8), None if unknown.
        ``dense_bytes`` is what the same voxels would take with all nc coefficients.
        ``expected_blocks`` and ``missing_blocks`` are the manifest's count of block
        files the finished store lists and how many of them it lacks (None where the
        manifest does not say: older stores).
        """
        itemsize = 2 if self.precision == "float16" else 4
        manifest_bytes = (self.path / MANIFEST).stat().st_size
        per: list[dict[str, Any]] = []
        for level, g in enumerate(self._grids):
            for ti, name in enumerate(self.types):
                recs = self.blocks(level, ti)
                vox = sum(r.voxels for r in recs)
                coe = sum(r.coeffs for r in recs)
                per.append(
                    {
                        "level": level,
                        "type": name,
                        "blocks": len(recs),
                        "blocks_in_grid": int(np.prod(g.n_blocks)),
                        "voxels": vox,
                        "voxels_in_grid": int(np.prod(g.shape)),
                        "coeffs": coe,
                        "coeffs_per_voxel": coe / vox if vox else 0.0,
                        "coeffs_per_voxel_channel": coe / (vox * self.nch) if vox else 0.0,
                        "bytes": sum(r.bytes for r in recs),
                        "dense_bytes": vox * self.nch * self.nc * itemsize,
                    }
                )
        block_bytes = sum(r.bytes for r in self._records.values())
        total = block_bytes + manifest_bytes
        raw = self.manifest.get("raw_segment_bytes")
        return {
            "path": str(self.path),
            "format": FORMAT,
            "version": VERSION,
            "levels": [{"level": i, "grid": g.to_dict()} for i, g in enumerate(self._grids)],
            "types": self.types,
            "channels": self.channels,
            "sh_order": self.sh_order,
            "n_coeffs": self.nc,
            "precision": self.precision,
            "blocks": len(self._records),
            "expected_blocks": self.expected_blocks,
            "missing_blocks": self.missing_blocks,
            "voxels": sum(r.voxels for r in self._records.values()),
            "coeffs": sum(r.coeffs for r in self._records.values()),
            "bytes": total,
            "block_bytes": block_bytes,
            "manifest_bytes": manifest_bytes,
            "raw_segment_bytes": raw,
            "raw_segment_bytes_per_type": self.manifest.get("raw_segment_bytes_per_type"),
            "bytes_vs_raw_segments": (total / raw) if raw else None,
            "per_level_type": per,
        }


def blocks_in_box(records: Iterable[BlockRecord], block_size: int, lo_voxel: Sequence[int],
                  hi_voxel: Sequence[int]) -> list[BlockRecord]:
    """The records whose block (of ``block_size``^3 voxels) overlaps the voxel box
    ``[lo_voxel, hi_voxel)`` (voxel frame of their level), in their order."""
    lo = np.asarray(lo_voxel, dtype=np.int64)
    hi = np.asarray(hi_voxel, dtype=np.int64)
    out = []
    for rec in records:
        b0 = np.asarray(rec.block, dtype=np.int64) * block_size
        if np.all(b0 < hi) and np.all(b0 + block_size > lo):
            out.append(rec)
    return out


def incomplete_text(missing: int, expected: int) -> str:
    """How ``avrcl info`` and ``avrcl render`` say that a store lacks block files."""
    return (f"{missing} of {expected} block files are missing "
            "(its job is still running or was stopped: rerun it to finish)")


def open_store(path: str | os.PathLike[str]) -> Store:
    """Open a coefficient store for reading (reads the manifest only)."""
    return Store(path)
