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

from ..core.hostmem import huge_empty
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


#: Bytes of a header :func:`tck_header` reads at most (MRtrix writes a few hundred).
HEADER_BYTES_MAX = 1 << 16
_MAGIC = b"mrtrix tracks"


def tck_header(path: str) -> dict | None:
    """The fields of a plain ``.tck`` header that :func:`tck_layout` and the readers use
    (``_offset_data``, ``_dtype``, and ``count`` when present), as nibabel's header
    parser gives them, read without nibabel (whose import was ~75 ms of a job's serial
    start), or None for nibabel to read: only headers nibabel reads the same way and
    without a warning are taken. nibabel's rules (``TckFile._read_header``): the magic
    ``mrtrix tracks`` and one byte; lines up to ``END``, each stripped, empty ones
    skipped, ``key: value`` split at the first colon; ``datatype`` Float32 (BE: big
    endian, else little); ``file`` ``. OFFSET``. Anything else (a continuation line, a
    key twice, a missing or other datatype or file, no ``END`` in the first
    :data:`HEADER_BYTES_MAX` bytes, bytes that are not UTF-8) is left to nibabel."""
    try:
        with open(path, "rb") as f:
            head = f.read(HEADER_BYTES_MAX)
    except OSError:
        return None
    if not head.startswith(_MAGIC):
        return None
    fields: dict[str, str] = {}
    ended = False
    for raw in head[len(_MAGIC) + 1:].split(b"\n")[:-1]:  # whole lines only (nibabel skips one byte after the magic)
        try:
            line = raw.decode("utf-8").strip()
        except UnicodeDecodeError:
            return None
        if not line:
            continue
        if line == "END":
            ended = True
            break
        key, colon, value = line.partition(":")
        key = key.strip()
        if not colon or key in fields:
            return None
        fields[key] = value.strip()
    if not ended or fields.get("datatype") not in ("Float32LE", "Float32BE"):
        return None
    where = fields.get("file", "").split()
    if len(where) != 2 or where[0] != "." or not (where[1].isascii() and where[1].isdigit()):
        return None
    out: dict = {"_offset_data": int(where[1]), "_dtype": np.dtype(">f4" if fields["datatype"].endswith("BE") else "<f4")}
    if "count" in fields:
        out["count"] = fields["count"]
    return out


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
    carried into the next. ``segments`` is a view of one buffer that the next block
    overwrites (as other readers' chunks: a caller keeping them copies): fresh records
    each block faulted in 16 MiB of new memory, the largest step of the ``.tck``
    partition's reading."""
    carry: np.ndarray | None = None  # last point of the streamline still open
    open_line = -1
    started = 0
    out = np.empty(0, SEGMENT_DTYPE)  # the records' buffer, made at the first block
    lines = np.empty(0, np.int64)  # their streamlines' buffer
    nan = np.empty(0, bool)
    for window in _triplet_blocks(path, layout, block, head=1):
        if len(out) < len(window):  # a block's segments: at most its triplets (one carried in, no delimiter)
            out = huge_empty(max(2, int(block)) + 1, SEGMENT_DTYPE)
            lines = np.empty(len(out), np.int64)
            nan = np.empty(len(out), bool)
        if carry is not None:
            window[0] = carry
        rows = (window if carry is not None else window[1:]).astype(np.float32, copy=False)
        # Delimiters are rare (one per streamline): candidates from x alone, then all three.
        cand = np.flatnonzero(np.isnan(rows[:, 0], out=nan[: len(rows)]))
        d = cand[np.isnan(rows[cand]).all(axis=1)]
        segs, line, started, open_line = _pairs(rows, d, open_line if carry is not None else started, started,
                                                out, lines)
        # Open at the block's end unless its last triplet is a delimiter.
        carry = rows[-1].copy() if open_line >= 0 else None
        yield segs, line, started


def _triplet_blocks(path: str, layout: TckLayout, block: int, head: int = 0) -> Iterator[np.ndarray]:
    """The file's triplets, at most ``block`` (>= 2) rows at a time, each as the view
    ``(head + k, 3)`` of the file's dtype of one buffer that the next block overwrites:
    the block's ``k`` rows after ``head`` rows the caller may fill (the rows it carries
    over from the block before, which it must copy out before asking for the next), so
    that a window of carried and new rows needs no new array (fresh memory is dear here:
    docs/performance.md, "Ninth round")."""
    block = max(2, int(block))
    item = 3 * layout.dtype.itemsize
    buf = np.empty((head + block, 3), layout.dtype)
    raw = memoryview(buf.view(np.uint8).reshape(-1))
    with open(path, "rb") as f:
        f.seek(layout.offset)
        left = layout.n_rows
        while left > 0:
            k = min(block, left)
            if f.readinto(raw[head * item:(head + k) * item]) != k * item:
                raise OSError(f"{path}: the file shrank while it was read")
            left -= k
            yield buf[: head + k]


def _pair_items(a: np.ndarray) -> np.ndarray:
    """24-byte items over ``a``'s memory: for C-contiguous (n, 3) float32 points, item i
    is points i and i + 1 (n - 1 items, 12 bytes apart); for segment records
    (``SEGMENT_DTYPE``), a record's ``p0`` and ``p1`` (one item a record)."""
    if a.dtype == SEGMENT_DTYPE:
        return np.ndarray((len(a),), np.dtype("V24"), a, 0, (SEGMENT_DTYPE.itemsize,))
    a = np.ascontiguousarray(a, dtype="<f4")  # the records' byte order, whatever the machine's
    return np.ndarray((max(len(a) - 1, 0),), np.dtype("V24"), a, 0, (12,))


#: Streamlines per triplet above which a block's segments are gathered with one index
#: array rather than copied streamline by streamline (slices: 0.9 ms a block of 2^16
#: triplets at 400 points a streamline, the index: 2.0 ms at any length).
GATHER_ABOVE = 1 / 100


def _pairs(rows: np.ndarray, d: np.ndarray, base: int, started: int, out: np.ndarray | None = None,
           lines: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Segments joining the points of ``rows`` between the delimiter rows ``d``; the
    first run is streamline ``base`` (the open one when a point was carried). Returns
    (segments, their streamline, streamlines started, the streamline left open or -1).
    ``out`` (``SEGMENT_DTYPE``) and ``lines`` (int64): buffers the segments and their
    streamlines are written to the start of, when they fit (else new arrays)."""
    starts = np.concatenate([[0], d + 1])
    ends = np.concatenate([d, [len(rows)]])
    points = ends - starts  # 0: two delimiters in a row, no streamline (nibabel yields none)
    nonempty = points > 0
    run_line = base + np.cumsum(nonempty) - 1
    if nonempty.any():
        started = int(run_line[nonempty][-1]) + 1
    nseg = np.maximum(points - 1, 0)
    total = int(nseg.sum())
    segs = out[:total] if out is not None and len(out) >= total else np.empty(total, SEGMENT_DTYPE)
    # A segment's p0 and p1 (6 floats at its record's start) are rows i and i + 1: the 24
    # bytes from row i on. Both sides as 24-byte items (the source's overlapping, 12
    # bytes apart), each segment is one item copied: 3.3x faster than p0 and p1 copied
    # as two (n, 3) float arrays, the 10M-segment .tck's partition 0.28 -> 0.07 s.
    pairs, out = _pair_items(rows), _pair_items(segs)
    if len(starts) > GATHER_ABOVE * len(rows):
        pair = np.ones(len(pairs), bool)  # pair i joins rows i and i + 1
        pair[d[d < len(pair)]] = False
        pair[d[d > 0] - 1] = False
        out[:] = pairs[np.flatnonzero(pair)]
    else:
        o = 0
        for a, e in zip(starts.tolist(), ends.tolist(), strict=True):
            if e - a > 1:
                out[o:o + e - a - 1] = pairs[a:e - 1]
                o += e - a - 1
    open_line = int(run_line[-1]) if points[-1] > 0 else -1
    return segs, _repeat_into(run_line, nseg, lines), started, open_line


def _repeat_into(values: np.ndarray, counts: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """``np.repeat(values, counts)`` (int64 values) written to the start of ``out`` when it
    fits: each run's first place holds its step from the run before, and a running sum
    fills the runs (exact in integers)."""
    n = int(counts.sum())
    if out is None or len(out) < n:
        return np.repeat(values, counts)
    o = out[:n]
    o.fill(0)
    kept = counts > 0
    if n:
        v = values[kept]
        at = (np.cumsum(counts) - counts)[kept]
        o[at[0]] = v[0]
        o[at[1:]] = np.diff(v)
        np.cumsum(o, out=o)
    return o



#: Rows of the reductions in :func:`_nan_box`: 512 triplets, one contiguous 6 KiB row,
#: so numpy's reduction over rows runs along 1536 values, not 3.
BOX_ROWS = 512


def _nan_box(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column minima and maxima of the (n, 3) float32 ``a``, NaN rows ignored
    (``fmin``); reductions over :data:`BOX_ROWS`-triplet rows first."""
    full = len(a) // BOX_ROWS * BOX_ROWS
    parts = [a[full:]]
    if full:
        wide = a[:full].reshape(-1, 3 * BOX_ROWS)
        parts += [np.fmin.reduce(wide, axis=0).reshape(-1, 3), np.fmax.reduce(wide, axis=0).reshape(-1, 3)]
    both = np.concatenate(parts)
    return np.fmin.reduce(both, axis=0), np.fmax.reduce(both, axis=0)


def tck_box(path: str, layout: TckLayout, block: int = BLOCK_TRIPLETS) -> tuple[np.ndarray, np.ndarray] | None:
    """The box (float64 ``lo``, ``hi``) of the segment ends of a well-formed ``.tck``,
    from its triplets alone: the box the bounds pass finds from the segments
    :func:`tck_segments` makes, without making them (10^7 segments: 320 MB of records).

    None, for the caller to take the segments' path and its validation, where a triplet
    that is not a delimiter has a non-finite value, or two consecutive points of a
    streamline are equal (a zero-length segment, which the validation drops or refuses),
    or no streamline has two points. A one-point streamline's point ends no segment and
    is left out. The box is over float32 values, as the segments are.
    """
    lo = np.full(3, np.inf, np.float32)
    hi = np.full(3, -np.inf, np.float32)
    # Each window is the rows before the block's (at first a virtual delimiter, then the
    # last two rows of the window before) and the block's; its rows but the first and
    # last are judged, each with both of its neighbours, so every row is judged once.
    carry = np.full((1, 3), np.nan, np.float32)
    # the tests' temporaries, made once: fresh memory each block cost more than the tests
    flags = np.empty(3 * (max(2, int(block)) + 2), bool)
    same = np.empty(len(flags) // 3, bool)

    def judge(rows: np.ndarray) -> bool:
        """Grow the box by the segment ends among ``rows[1:-1]``; False: not this path."""
        nonlocal lo, hi
        flat = rows.reshape(-1)
        # column operations: numpy is slow along rows of 3
        cand = np.flatnonzero(np.isnan(rows[:, 0], out=same[: len(rows)]))
        d = cand[np.isnan(rows[cand, 1]) & np.isnan(rows[cand, 2])]  # the delimiters
        if flat.size - np.count_nonzero(np.isfinite(flat, out=flags[: flat.size])) != 3 * len(d):
            return False  # a non-finite value outside a delimiter
        eq = np.equal(flat[3:], flat[:-3], out=flags[: flat.size - 3]).reshape(-1, 3)  # NaN rows are never equal
        both = np.logical_and(eq[:, 0], eq[:, 1], out=same[: len(eq)])
        if np.logical_and(both, eq[:, 2], out=both).any():
            return False
        mid = rows[1:-1]
        lone = d[:-1][np.diff(d) == 2] + 1  # one point between two delimiters
        if len(lone):
            mid = mid.copy()
            mid[lone - 1] = np.nan
        if len(mid):
            a, b = _nan_box(mid)
            np.fmin(lo, a, out=lo)
            np.fmax(hi, b, out=hi)
        return True

    with np.errstate(invalid="ignore"):
        for window in _triplet_blocks(path, layout, block, head=2):
            window[2 - len(carry):2] = carry
            rows = window[2 - len(carry):].astype(np.float32, copy=False)
            if not judge(rows):
                return None
            carry = rows[-2:].copy()  # the buffer is read into again
        if not judge(np.concatenate([carry, np.full((1, 3), np.nan, np.float32)])):  # the terminator ends the last
            return None
    if not np.isfinite(lo).all():
        return None  # no segment at all: the segments' path says so
    return lo.astype(np.float64), hi.astype(np.float64)
