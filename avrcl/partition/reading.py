"""Reading the inputs for a pass: chunks read ahead on a thread, and the bounds pass (:func:`scan_bounds`)."""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import closing
from typing import Any

import numpy as np

from ..core.errors import InputError
from ..core.segments import SEGMENT_DTYPE
from ..io.inputs import Chunk, InputSpec, Tap
from ..io.readers import TAPPED_KINDS, read_ahead, read_chunks
from ..io.tractogram import tractogram_box
from ..io.validate import validate_cols
from .chunkbin import DeviceKeys, keyed_chunks

# --------------------------------------------------------------------------- the pass


def input_size(path: str | os.PathLike[str]) -> int:
    """An input file's size in bytes, 0 if it cannot be read (its reader then says why)."""
    try:
        return os.path.getsize(path)
    except OSError:
        return 0  # the reader says what is wrong with it


def as_specs(inputs: Sequence[InputSpec | str | os.PathLike[str]]) -> list[InputSpec]:
    """The inputs as :class:`InputSpec` s (a path becomes a spec with the defaults)."""
    return [x if isinstance(x, InputSpec) else InputSpec(x) for x in inputs]


# Records per row of the reductions in fast_box: 512 records of 8 words are one
# contiguous 16 KiB row, so numpy's reduction over rows runs vectorised.
BOX_ROW = 512
# Rows of BOX_ROW records reduced at once in fast_box: 32 x 16 KiB.
BOX_SLAB = 32
# Bytes 0-2 of a record's 8 comparison flags (little-endian uint64): x, y, z equal.
_XYZ_EQUAL = np.uint64(0x010101)


def fast_box(segs: np.ndarray, scratch: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """Box of the ends of a chunk whose segments are all valid, else None (then the
    exact validation decides). Reductions only: min/max propagate NaN. ``scratch``:
    buffers reused from chunk to chunk.

    The records are reduced as they lie, 8 words each: the column minima and maxima
    over rows of :data:`BOX_ROW` records are contiguous elementwise reductions, and
    ``p0 == p1`` is one comparison of the words with those 3 further on, read 8 flags
    at a time as an integer: a few contiguous passes instead of some twenty over the
    strided fields. They run slab by slab of :data:`BOX_SLAB` rows (512 KiB, in
    the core's cache), so that the chunk comes from memory once, not once a pass
    (docs/performance.md, "Design measurements").
    """
    n = len(segs)
    if n == 0 or segs.dtype != SEGMENT_DTYPE or not segs.flags.c_contiguous:
        return None
    w = SEGMENT_DTYPE.itemsize // 4
    f = segs.view(np.float32).reshape(-1)
    width = BOX_ROW * w
    if len(scratch) != 3:
        scratch[:] = [np.empty(BOX_SLAB * width, bool), np.empty(width, np.float32), np.empty(width, np.float32)]
    eqb, lo_acc, hi_acc = scratch
    lo_acc.fill(np.inf)
    hi_acc.fill(-np.inf)
    full = n // BOX_ROW * BOX_ROW
    rows = f[: full * w].reshape(-1, width)
    rest = f[full * w :].reshape(-1, w)
    with np.errstate(invalid="ignore", over="ignore"):
        slabs = [rows[a : a + BOX_SLAB] for a in range(0, len(rows), BOX_SLAB)]
        for slab in slabs + ([rest] if len(rest) else []):
            if slab is rest:  # the last records, fewer than a row: into the first record's words
                np.minimum(lo_acc[:w], slab.min(axis=0), out=lo_acc[:w])
                np.maximum(hi_acc[:w], slab.max(axis=0), out=hi_acc[:w])
            else:
                np.minimum(lo_acc, np.minimum.reduce(slab, axis=0), out=lo_acc)
                np.maximum(hi_acc, np.maximum.reduce(slab, axis=0), out=hi_acc)
            words = slab.reshape(-1)
            eq = eqb[: len(words)]
            np.equal(words[:-3], words[3:], out=eq[:-3])
            eq[-3:] = False
            flags = eq.view(np.uint64)  # one per record: byte k says word k equals word k + 3
            flags &= _XYZ_EQUAL
            if bool((flags == _XYZ_EQUAL).any()):  # some p0 == p1: zero length
                return None
        mn = lo_acc.reshape(BOX_ROW, w).min(axis=0).astype(np.float64)
        mx = hi_acc.reshape(BOX_ROW, w).max(axis=0).astype(np.float64)
        lo, hi = np.minimum(mn[0:3], mn[3:6]), np.maximum(mx[0:3], mx[3:6])
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and mn[6] > 0 and mx[6] < np.inf):
            return None
    return lo, hi


def scan_bounds(
    inputs: Sequence[InputSpec],
    chunk_segments: int,
    skip_invalid: bool = False,
    taps: Sequence[Tap | None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """World-frame bounding box of the valid segments' ends (first pass); ``taps``: per
    input, None or what to feed the bytes read (see :func:`avrcl.io.readers.read_chunks`)."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    buffers: list[np.ndarray] = []
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-read") as pool:
        for spec, tap in zip(inputs, taps or [None] * len(inputs), strict=True):
            box = tractogram_box(spec) if spec.kind == "tck" else None
            if box is not None:  # a .tck's triplets alone: no segments made
                lo, hi = np.minimum(lo, box[0]), np.maximum(hi, box[1])
                continue
            # Skipped records are counted for real in the main pass.
            with closing(input_chunks(spec, chunk_segments, skip_invalid, Counter(), tap, pool)) as chunks:
                lo, hi = _scan_box(chunks, str(spec.path), skip_invalid, buffers, lo, hi)
    if not np.all(np.isfinite(lo)):
        where = str(inputs[0].path) if inputs else "<no inputs>"
        raise InputError(where, None, "no valid segments in the inputs: cannot derive bounds")
    return lo, hi


def input_chunks(spec: InputSpec, chunk_segments: int, skip_invalid: bool, skipped: Counter[str], tap: Tap | None,
            pool: ThreadPoolExecutor, dev: DeviceKeys | None = None) -> Iterator[Any]:
    """The chunks of one input, read ahead on ``pool``'s thread where the format allows
    (the next chunk is read, and its bytes hashed, while this one is worked on; each
    chunk then stays valid until two more are read). ``skipped``: the reader's counts,
    then updated on that thread: the caller's own counting needs another Counter.
    With ``dev``, ``(chunk, keys)`` pairs (:func:`keyed_chunks`), the keys made ahead too."""
    if spec.kind in TAPPED_KINDS:
        chunks = read_chunks(spec, chunk_segments, skip_invalid, skipped, tap, buffers=2)
        return read_ahead(chunks if dev is None else keyed_chunks(chunks, dev), pool)  # type: ignore[arg-type]
    chunks = read_chunks(spec, chunk_segments, skip_invalid, skipped)
    return chunks if dev is None else keyed_chunks(chunks, dev)


def _scan_box(chunks: Iterator[Chunk], path: str, skip_invalid: bool, buffers: list[np.ndarray],
              lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``lo``, ``hi`` grown by the valid segments' ends in ``chunks``."""
    scratch: Counter[str] = Counter()
    for chunk in chunks:
        box = fast_box(chunk.segments, buffers)
        if box is not None:
            lo = np.minimum(lo, box[0])
            hi = np.maximum(hi, box[1])
            continue
        segs, c0, c1 = validate_cols(chunk, path, None, None, skip_invalid, scratch)
        if len(segs):
            for c in (c0, c1):
                lo = np.minimum(lo, c.min(axis=1))
                hi = np.maximum(hi, c.max(axis=1))
    return lo, hi
