"""Record checks of a chunk (NaN, bad radius, zero length, outside the bounds): raise or count the skipped."""

from __future__ import annotations

from collections import Counter

import numpy as np

from ..core.errors import InputError
from .inputs import BAD_RADIUS, NON_FINITE, OUT_OF_BOUNDS, ZERO_LENGTH, Chunk


def validate(
    chunk: Chunk,
    path: str,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> np.ndarray:
    """The chunk's valid segments; raises on the first bad one unless ``skip_invalid``.

    Tests, in order: finite coordinates, radius finite and > 0, non-zero length, both
    ends inside the closed box ``[lo, hi]`` (world frame; skipped when ``lo`` is None).
    """
    return validate_cols(chunk, path, lo, hi, skip_invalid, skipped)[0]


def validate_cols(
    chunk: Chunk,
    path: str,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`validate`, also returning the valid segments' ends as contiguous (3, n)
    float32 columns (numpy is some 10 times faster on these than on record fields)."""
    segs = chunk.segments
    c0 = np.ascontiguousarray(segs["p0"].T)
    c1 = np.ascontiguousarray(segs["p1"].T)
    ok = _valid(chunk, path, lo, hi, skip_invalid, skipped, c0, c1)
    if ok is None:
        return segs, c0, c1
    keep = np.flatnonzero(ok)
    return segs[keep], c0[:, keep], c1[:, keep]


def valid_mask(
    chunk: Chunk,
    path: str,
    lo: np.ndarray | None = None,
    hi: np.ndarray | None = None,
    skip_invalid: bool = False,
    skipped: Counter[str] | None = None,
) -> np.ndarray | None:
    """Which of the chunk's segments are valid (bool per segment), or None when all are.

    The tests, errors and counts of :func:`validate`, without copying the segments.
    """
    segs = chunk.segments
    return _valid(chunk, path, lo, hi, skip_invalid, skipped, segs["p0"].T, segs["p1"].T)


def _valid(
    chunk: Chunk,
    path: str,
    lo: np.ndarray | None,
    hi: np.ndarray | None,
    skip_invalid: bool,
    skipped: Counter[str] | None,
    c0: np.ndarray,
    c1: np.ndarray,
) -> np.ndarray | None:
    """The record tests of :func:`validate` on (3, n) ends ``c0``, ``c1``: None when every
    segment passes, else the bool mask of those that do (after raising or counting)."""
    segs = chunk.segments
    r = np.ascontiguousarray(segs["radius"])
    with np.errstate(invalid="ignore"):
        f = np.isfinite(c0) & np.isfinite(c1)
        fin = f[0] & f[1] & f[2]
        rad_ok = np.isfinite(r) & (r > 0)
        eq = c0 == c1
        nonzero = ~(eq[0] & eq[1] & eq[2])
        ok = fin & rad_ok & nonzero
        inside = None
        if lo is not None and hi is not None:
            lo_a = np.asarray(lo, dtype=np.float64)
            hi_a = np.asarray(hi, dtype=np.float64)
            # Compare in float32 when the bounds are float32 numbers (the usual case:
            # bounds scanned from the data); else in float64, exactly.
            if np.array_equal(lo_a.astype(np.float32), lo_a) and np.array_equal(hi_a.astype(np.float32), hi_a):
                lo_a, hi_a = lo_a.astype(np.float32), hi_a.astype(np.float32)
            lo_c, hi_c = lo_a[:, None], hi_a[:, None]
            m = (c0 >= lo_c) & (c0 <= hi_c) & (c1 >= lo_c) & (c1 <= hi_c)
            inside = m[0] & m[1] & m[2]
            ok &= inside
    if ok.all():
        return None
    reasons = [(NON_FINITE, ~fin), (BAD_RADIUS, fin & ~rad_ok), (ZERO_LENGTH, fin & rad_ok & ~nonzero)]
    if inside is not None:
        reasons.append((OUT_OF_BOUNDS, fin & rad_ok & nonzero & ~inside))
    if not skip_invalid:
        i = int(np.flatnonzero(~ok)[0])
        reason = next(name for name, m in reasons if m[i])
        p0, p1 = segs["p0"], segs["p1"]
        detail = f"p0={p0[i].tolist()} p1={p1[i].tolist()} radius={float(r[i])!r}"
        if reason == OUT_OF_BOUNDS:
            detail += f" bounds=[{np.asarray(lo).tolist()}, {np.asarray(hi).tolist()}]"
        where = f" (segment {chunk.first + i} of the file)" if chunk.unit == "line" else ""
        raise InputError(path, chunk.record(i), f"{reason}: {detail}{where}")
    assert skipped is not None, "skip_invalid needs a Counter to count in"
    for name, m in reasons:
        k = int(m.sum())
        if k:
            skipped[name] += k
    return ok
