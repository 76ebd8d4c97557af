"""MRtrix ``.tck`` point data read in blocks with numpy: the streamlines nibabel yields, without a Python step per streamline.

nibabel parses the header (:func:`tck_layout`); the data, float32 triplets in which an
all-NaN triplet ends a streamline and ``inf inf inf`` ends the file (MRtrix3's file
format documentation, "Tracks file format"), is then read a block of triplets at a time
and turned into segments by array operations alone: at 25,000 streamlines of 400 points
nibabel's lazy iteration took 1.0 s for 10^7 segments, most of a ``.tck`` job's
partition stage (docs/performance.md). Only a file well formed at its ends takes this
path; any other goes through nibabel, whose errors the readers report.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..core.segments import SEGMENT_DTYPE

#: Triplets read per block (12 bytes each: 12 MiB).
BLOCK_TRIPLETS = 1 << 20


@dataclass(frozen=True)
class TckLayout:
    """Where a ``.tck`` file's triplets lie: ``offset`` bytes in, ``n_rows`` triplets of
    ``dtype`` before the ``inf inf inf`` terminator (which is not counted)."""

    offset: int
    dtype: np.dtype
    n_rows: int


def tck_layout(path: str, header: dict) -> TckLayout | None:
    """The layout of ``path`` from its nibabel ``header``, or None unless the data is
    whole triplets ending in a delimiter (or nothing) and then the terminator: the
    files nibabel reads without an error, for which :func:`tck_segments` yields
    exactly nibabel's streamlines."""
    offset, dtype = header.get("_offset_data"), header.get("_dtype")
    if not isinstance(offset, int) or dtype is None:
        return None
    dtype = np.dtype(dtype)
    item = 3 * dtype.itemsize
    size = os.path.getsize(path) - offset
    if size < item or size % item:
        return None
    rows = size // item
    with open(path, "rb") as f:
        f.seek(offset + (rows - min(rows, 2)) * item)
        tail = np.frombuffer(f.read(min(rows, 2) * item), dtype=dtype).astype(np.float32).reshape(-1, 3)
    if not np.isinf(tail[-1]).all():
        return None
    if rows >= 2 and not np.isnan(tail[0]).all():
        return None  # the last streamline is not closed: nibabel refuses the file
    return TckLayout(offset, dtype, rows - 1)


def tck_segments(path: str, layout: TckLayout, block: int = BLOCK_TRIPLETS) -> Iterator[tuple[np.ndarray, np.ndarray, int]]:
    """``(segments, line, lines_started)`` per block of triplets, in file order:
    ``segments`` (``SEGMENT_DTYPE``; only ``p0`` and ``p1`` set) join consecutive points
    of one streamline, ``line`` their streamline's index (empty streamlines, two
    delimiters in a row, are not counted, as nibabel yields none), ``lines_started``
    the streamlines begun so far. A streamline may span blocks: its last point is
    carried into the next."""
    block = max(2, int(block))
    item = 3 * layout.dtype.itemsize
    carry: np.ndarray | None = None  # last point of the streamline still open
    open_line = -1
    started = 0
    buf = bytearray(block * item)
    with open(path, "rb") as f:
        f.seek(layout.offset)
        left = layout.n_rows
        while left > 0:
            k = min(block, left)
            view = memoryview(buf)[: k * item]
            if f.readinto(view) != k * item:
                raise OSError(f"{path}: the file shrank while it was read")
            left -= k
            rows = np.frombuffer(view, dtype=layout.dtype).astype(np.float32, copy=False).reshape(k, 3)
            # Delimiters are rare (one per streamline): candidates from x alone, then all three.
            cand = np.flatnonzero(np.isnan(rows[:, 0]))
            d = cand[np.isnan(rows[cand]).all(axis=1)]
            if carry is not None:
                rows = np.concatenate([carry[None], rows])
                d = d + 1
            segs, line, started, open_line = _pairs(rows, d, open_line if carry is not None else started, started)
            # Open at the block's end unless its last triplet is a delimiter.
            carry = rows[-1].copy() if open_line >= 0 else None
            yield segs, line, started


#: Streamlines per triplet above which a block's segments are gathered with one index
#: array rather than copied streamline by streamline (slices: 0.9 ms a block of 2^16
#: triplets at 400 points a streamline, the index: 2.0 ms at any length).
GATHER_ABOVE = 1 / 100


def _pairs(rows: np.ndarray, d: np.ndarray, base: int, started: int) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Segments joining the points of ``rows`` between the delimiter rows ``d``; the
    first run is streamline ``base`` (the open one when a point was carried). Returns
    (segments, their streamline, streamlines started, the streamline left open or -1)."""
    starts = np.concatenate([[0], d + 1])
    ends = np.concatenate([d, [len(rows)]])
    points = ends - starts  # 0: two delimiters in a row, no streamline (nibabel yields none)
    nonempty = points > 0
    run_line = base + np.cumsum(nonempty) - 1
    if nonempty.any():
        started = int(run_line[nonempty][-1]) + 1
    nseg = np.maximum(points - 1, 0)
    segs = np.empty(int(nseg.sum()), SEGMENT_DTYPE)
    if len(starts) > GATHER_ABOVE * len(rows):
        pair = np.ones(max(len(rows) - 1, 0), bool)  # pair i joins rows i and i + 1
        pair[d[d < len(pair)]] = False
        pair[d[d > 0] - 1] = False
        keep = np.flatnonzero(pair)
        segs["p0"] = rows[keep]
        segs["p1"] = rows[keep + 1]
    else:
        w = segs.view(np.float32).reshape(-1, SEGMENT_DTYPE.itemsize // 4)
        o = 0
        for a, e in zip(starts.tolist(), ends.tolist(), strict=True):
            if e - a > 1:
                w[o:o + e - a - 1, 0:3] = rows[a:e - 1]
                w[o:o + e - a - 1, 3:6] = rows[a + 1:e]
                o += e - a - 1
    open_line = int(run_line[-1]) if points[-1] > 0 else -1
    return segs, np.repeat(run_line, nseg), started, open_line
