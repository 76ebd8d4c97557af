"""Native ``.npy`` segment files: a bounded header parser and a chunked reader."""

from __future__ import annotations

import io
import os
import struct
import tokenize
from collections import Counter
from collections.abc import Iterator
from typing import BinaryIO

import numpy as np

from ..core.astlock import read_npy_header as _parse_header
from ..core.errors import InputError
from ..core.hostmem import huge_empty
from ..core.segments import SEGMENT_DTYPE
from .inputs import (
    BAD_TYPE,
    DEFAULT_CHUNK_SEGMENTS,
    TRUNCATED,
    WRONG_DTYPE,
    Chunk,
    InputSpec,
    Tap,
    apply_spec,
    missing_field,
    store_u16,
)

#: numpy's own limit on a .npy header's length (numpy.lib.format._MAX_HEADER_SIZE).
NPY_MAX_HEADER = 10000


def read_npy_header(fp: BinaryIO, path: str) -> tuple[tuple[int, ...], bool, np.dtype]:
    """Shape, Fortran order and dtype of a .npy header; every parser failure is an InputError.

    The magic and the header length are read here, so that a length field of 4 GiB is
    refused before anything reads that many bytes (numpy would try), and numpy only
    parses the bounded header text.
    """
    try:
        magic = fp.read(8)
        if len(magic) < 8 or not magic.startswith(b"\x93NUMPY"):
            raise ValueError("not a .npy file (bad magic string)")
        version = (magic[6], magic[7])
        if version not in ((1, 0), (2, 0), (3, 0)):
            raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]}")
        fmt = "<H" if version == (1, 0) else "<I"
        raw = fp.read(struct.calcsize(fmt))
        if len(raw) < struct.calcsize(fmt):
            raise ValueError("truncated header length")
        (n,) = struct.unpack(fmt, raw)
        if n > NPY_MAX_HEADER:
            raise ValueError(f"header of {n} bytes exceeds numpy's limit of {NPY_MAX_HEADER}")
        buf = io.BytesIO(raw + fp.read(n))
        return _parse_header(buf, version[0])
    except (ValueError, OSError, SyntaxError, TypeError, EOFError, UnicodeDecodeError,
            tokenize.TokenError) as exc:
        raise InputError(path, None, f"not a readable .npy header: {exc}") from exc


def _segment_dtype_problem(dt: np.dtype) -> str | None:
    """Why a structured dtype is not a native segment record, or None when it is."""
    if dt.names is None:
        return f"expected a structured dtype with fields p0, p1, radius, got {dt}"
    for name in dt.names:
        # Python objects (pickled, or references) cannot be read as bytes, nor trusted.
        if dt.fields[name][0].hasobject:
            return f"field {name!r} holds Python objects ({dt.fields[name][0]}); a segment file holds numbers only"
    for name in ("p0", "p1"):
        if name not in dt.names:
            return f"missing field {name!r} (fields: {dt.names})"
        f = dt.fields[name][0]
        if f.shape != (3,) or f.base.kind != "f":
            return f"field {name!r} must be 3 floats, got {f}"
    if "radius" not in dt.names:
        return f"missing field 'radius' (fields: {dt.names})"
    f = dt.fields["radius"][0]
    if f.shape != () or f.kind != "f":
        return f"field 'radius' must be a float, got {f}"
    for name in ("type", "material"):
        if name in dt.names:
            f = dt.fields[name][0]
            if f.shape != () or f.kind not in "ui":
                return f"field {name!r} must be an integer, got {f}"
    return None


def _read_exact(fp: BinaryIO, buf: memoryview) -> int:
    """Fill ``buf`` from ``fp``; returns bytes read (less only at end of file)."""
    got = 0
    while got < len(buf):
        n = fp.readinto(buf[got:])  # type: ignore[attr-defined]
        if not n:
            break
        got += n
    return got


def read_npy_segments(
    spec: InputSpec,
    chunk_segments: int = DEFAULT_CHUNK_SEGMENTS,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
    tap: Tap | None = None,
    buffers: int = 1,
) -> Iterator[Chunk]:
    """Chunks of a native ``.npy`` segment file (structured records, see docs).

    The chunks' arrays are ``buffers`` buffers used in turn: a chunk is valid until
    ``buffers`` more have been read (with 2, a consumer may read the next chunk ahead,
    :func:`read_ahead`); copy what you keep. ``tap``: given the file's bytes as they
    are read, in order from the first (see :class:`Tap`).
    """
    path = str(spec.path)
    skipped = Counter() if skipped is None else skipped
    with open(path, "rb") as fp:
        shape, _fortran, dt = read_npy_header(fp, path)
        start = fp.tell()
        if tap is not None:
            tap.feed(os.pread(fp.fileno(), start, 0))
        if len(shape) != 1:
            raise InputError(path, None, f"expected a 1-D array of records, got shape {shape}")
        n = int(shape[0])
        problem = _segment_dtype_problem(dt)
        if problem is not None:
            if not skip_invalid:
                raise InputError(path, None, f"wrong dtype: {problem}")
            skipped[WRONG_DTYPE] += n
            return
        size = os.fstat(fp.fileno()).st_size
        complete = (size - start) // dt.itemsize
        if complete < n:
            if not skip_invalid:
                raise InputError(
                    path,
                    int(complete),
                    f"truncated: header declares {n} records, file holds {complete} complete",
                )
            skipped[TRUNCATED] += n - int(complete)
            n = int(complete)
        elif size - start > n * dt.itemsize:
            # More bytes than the header declares: a header rewritten short, or two files
            # concatenated. Loading only the declared records would drop the rest unseen.
            raise InputError(path, n, f"the header declares {n} records but the file holds "
                                      f"{size - start - n * dt.itemsize} trailing bytes after them")
        names = dt.names or ()
        field = spec.scalar_field
        if field is not None:
            f = dt.fields.get(field) if dt.fields else None
            if f is None or f[0].shape != () or f[0].kind not in "fiu":
                if f is not None:
                    raise InputError(path, None, f"scalar field {field!r} must be one number per segment, got {f[0]}")
                raise missing_field(path, field, names)
        native = dt == SEGMENT_DTYPE
        cs = max(1, int(chunk_segments))
        # Page-aligned (a CPU OpenCL device reads it in place) in huge pages (one page
        # fault per 2 MiB instead of per 4 KiB): avrcl.core.hostmem.
        nbuf = max(1, int(buffers))
        raws = [huge_empty(min(cs, max(n, 1)), dt) for _ in range(min(nbuf, -(-n // cs) or 1))]
        outs = raws if native else [huge_empty(len(raws[0]), SEGMENT_DTYPE) for _ in raws]
        done = 0
        turn = 0
        while done < n:
            k = min(cs, n - done)
            raw, out = raws[turn], outs[turn]
            turn = (turn + 1) % len(raws)
            if tap is not None:
                tap.wait()  # done with the buffer's last contents
            got = _read_exact(fp, memoryview(raw[:k].view(np.uint8)))
            if tap is not None and got:
                tap.feed(memoryview(raw.view(np.uint8))[:got])
            # An error found in a chunk is raised after the records before it have been
            # yielded: a consumer then meets the file's first bad record first, whatever
            # the chunk size.
            error: InputError | None = None
            if got < k * dt.itemsize:  # the file shrank under us
                kk = got // dt.itemsize
                if not skip_invalid:
                    error = InputError(path, done + kk, "truncated while reading")
                else:
                    skipped[TRUNCATED] += n - done - kk
                k, n = kk, done + kk
            drop = None
            first_bad = k
            if not native:
                seg = out[:k]
                seg["p0"] = raw["p0"][:k]
                seg["p1"] = raw["p1"][:k]
                seg["radius"] = raw["radius"][:k]
                cols = [(name, raw[name][:k]) for name in ("type", "material") if name in names]
                bad, drop = store_u16(seg, cols, skip_invalid)
                if bad is not None:
                    first_bad = bad[0]
                    error = InputError(path, done + first_bad, bad[1])
            seg = out[:k]
            if tap is not None and native and spec.overrides:
                tap.wait()  # the overrides write into the bytes being hashed
            apply_spec(seg, spec, "type" in names, "material" in names)
            scal = None if field is None else raw[field][:k].astype(np.float64)
            if error is not None:
                if first_bad:
                    yield Chunk(seg[:first_bad], done, scalar=None if scal is None else scal[:first_bad])
                raise error
            if drop is None:
                yield Chunk(seg, done, scalar=scal)
            else:
                skipped[BAD_TYPE] += int(drop.sum())
                keep = np.flatnonzero(~drop)
                yield Chunk(seg[keep], done, done + keep, scalar=None if scal is None else scal[keep])
            done += k


# --------------------------------------------------------------------------- polylines
