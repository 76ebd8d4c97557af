"""Which blocks a segment's copy goes to, in numpy: the host block test and its exact reference."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..core.grid import Grid, float32_margin


def _all3(m: np.ndarray) -> np.ndarray:
    """``m.all(axis=1)`` for (n, 3) booleans; numpy's reduction over a short axis is
    some 50 times slower than three column ands."""
    return m[:, 0] & m[:, 1] & m[:, 2]


def columns(points: np.ndarray) -> np.ndarray:
    """(n, 3) points as a contiguous (3, n) float32 array.

    numpy's loops over a length-3 inner axis (or a strided field of a record array)
    run some 10 times slower than over contiguous rows; every per-chunk test works
    on this layout.
    """
    return np.ascontiguousarray(np.asarray(points, dtype=np.float32).T)


def assign_blocks(p0: np.ndarray, p1: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Every (segment, block) pair whose centreline passes through the block.

    ``p0``, ``p1`` (n, 3) world-frame ends, inside the grid (points a few ulps past
    its top face count as inside the last voxel). Returns ``(seg, block)`` int64
    arrays: segment index and flat block number (C order over ``grid.n_blocks``),
    sorted by segment and, within a segment, in order along it from ``p0``.

    Exact: a segment whose two ends lie in one block, farther than the float32
    rounding margin from its faces, goes to that block (float32 test, the fast path);
    any other is cut in float64 at every block plane it crosses, and the block of each
    piece is the block of the piece's midpoint. Pieces of zero length (the segment
    crosses an edge or corner exactly) may add a block that the segment only
    touches; that is conservative.
    """
    return assign_blocks_cols(columns(p0), columns(p1), grid)


def assign_blocks_cols(c0: np.ndarray, c1: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """:func:`assign_blocks` on (3, n) float32 columns (see :func:`columns`)."""
    n = c0.shape[1]
    if n == 0:
        z = np.zeros(0, np.int64)
        return z, z
    binner = Binner(grid)
    if not binner.fast:
        return assign_blocks_exact(c0.T, c1.T, grid)
    ok, flat = binner.fast_test((c0[0], c0[1], c0[2]), (c1[0], c1[1], c1[2]), n, in_grid=True)
    if ok.all():
        return np.arange(n, dtype=np.int64), flat.astype(np.int64)
    fast_idx = np.flatnonzero(ok)
    fast_bid = flat[fast_idx].astype(np.int64)
    slow = np.flatnonzero(~ok)
    seg_s, bid_s = assign_blocks_exact(c0[:, slow].T, c1[:, slow].T, grid)
    seg = np.concatenate([fast_idx, slow[seg_s]])
    bid = np.concatenate([fast_bid, bid_s])
    # Two sorted runs: the stable sort (timsort for int64) merges them in linear time.
    order = np.argsort(seg, kind="stable")
    return seg[order], bid[order]


class Binner:
    """The float32 fast test of :func:`assign_blocks` for one grid, with reused scratch.

    Per axis, ``A = min(x0, x1) * inv - (lo * inv + e)`` and ``B = max(x0, x1) * inv -
    (lo * inv - e)`` in float32 (block frame, shifted by the margin ``e``); when
    ``floor(A) == floor(B)`` on every axis the whole segment lies in block ``floor(A)``
    more than the rounding error away from its faces (``e`` is twice
    :func:`avrcl.core.grid.float32_margin`, which bounds that error), so no float64 work is needed.
    """

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        nb = grid.n_blocks
        self.n_blocks = int(np.prod(nb))
        eps = float32_margin(grid)
        # The flat block number is computed in float32: exact below 2**24 blocks.
        self.fast = eps is not None and self.n_blocks < 1 << 24
        self.key_dtype = np.dtype(np.uint16 if self.n_blocks <= 1 << 16 else np.int64)
        self._n = -1
        if self.fast:
            assert eps is not None
            inv = np.float32(1.0 / grid.block_edge)
            base = np.asarray(grid.lo, dtype=np.float64) * float(inv)
            self.inv = inv
            self.c_lo = (base + 2.0 * eps).astype(np.float32)
            self.c_hi = (base - 2.0 * eps).astype(np.float32)
            self.w = (np.float32(nb[1] * nb[2]), np.float32(nb[2]))
            self.nb32 = np.asarray(nb, dtype=np.float32)

    def _scratch(self, n: int) -> None:
        if n > self._n:  # grown rarely: chunks have one size but the last
            self._a = np.empty(n, np.float32)
            self._b = np.empty(n, np.float32)
            self._t = np.empty(n, np.float32)
            self._d = np.empty(n, np.float32)
            self._flat = np.empty(n, np.float32)
            self._eq = np.empty(n, bool)
            self._ok = np.empty(n, bool)
            self._n = n

    def fast_test(
        self,
        x0: Sequence[np.ndarray],
        x1: Sequence[np.ndarray],
        n: int,
        bounds32: tuple[np.ndarray, np.ndarray] | None = None,
        in_grid: bool = False,
    ) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, bool]:
        """``(ok, flat)`` for ends given per axis (1-D float32, strided views are fine):
        ``ok[i]``: segment ``i`` lies in block ``flat[i]`` (float32; garbage where not
        ok). Both arrays are scratch, overwritten by the next call.

        With ``bounds32 = (lo, hi)`` (float32, exact for these float32 ends: see
        :func:`avrcl.core.grid.float32_bounds`) also returns whether every segment surely passes
        validation (finite, inside ``[lo, hi]``, non-zero length, radius not tested
        here); False only means "run the exact validation". ``in_grid``: also require
        the block inside the grid (not needed for ends checked against bounds inside
        the grid: the margin keeps them off the top face).
        """
        self._scratch(n)
        a, b, t, d = self._a[:n], self._b[:n], self._t[:n], self._d[:n]
        flat, eq, ok = self._flat[:n], self._eq[:n], self._ok[:n]
        good = True
        with np.errstate(invalid="ignore", over="ignore"):
            for k in range(3):
                np.minimum(x0[k], x1[k], out=a)
                np.maximum(x0[k], x1[k], out=b)
                if bounds32 is not None:
                    # min/max propagate NaN, and NaN fails every comparison.
                    good = good and bool(a.min() >= bounds32[0][k]) and bool(b.max() <= bounds32[1][k])
                    # Extents summed in t: some axis differs <=> the sum is > 0
                    # (x - y == 0 only for x == y in IEEE arithmetic).
                    if k == 0:
                        np.subtract(b, a, out=t)
                    else:
                        np.subtract(b, a, out=d)
                        t += d
                        if k == 2:
                            good = good and bool(t.min() > 0)
                a *= self.inv
                a -= self.c_lo[k]
                np.floor(a, out=a)
                b *= self.inv
                b -= self.c_hi[k]
                np.floor(b, out=b)
                if k == 0:
                    np.equal(a, b, out=ok)
                    if in_grid:
                        ok &= a >= 0
                        ok &= b < self.nb32[0]
                    np.multiply(a, self.w[0], out=flat)
                else:
                    np.equal(a, b, out=eq)
                    ok &= eq
                    if in_grid:
                        ok &= a >= 0
                        ok &= b < self.nb32[k]
                    if k == 1:
                        a *= self.w[1]
                    flat += a
        if bounds32 is None:
            return ok, flat
        return ok, flat, good


def assign_blocks_exact(p0: np.ndarray, p1: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """The float64 path of :func:`assign_blocks` (same contract)."""
    n = len(p0)
    nb = np.asarray(grid.n_blocks, dtype=np.int64)
    if n == 0:
        z = np.zeros(0, np.int64)
        return z, z
    lo = grid.lo
    e = grid.block_edge
    q0 = (np.asarray(p0, dtype=np.float64) - lo) / e
    q1 = (np.asarray(p1, dtype=np.float64) - lo) / e
    b0 = np.floor(q0).astype(np.int64)
    b1 = np.floor(q1).astype(np.int64)
    for b in (b0, b1):  # np.clip is slow on small arrays; maximum/minimum are not
        np.maximum(b, 0, out=b)
        np.minimum(b, nb - 1, out=b)
    same = _all3(b0 == b1)
    if same.all():
        return np.arange(n, dtype=np.int64), np.ravel_multi_index(b0.T, grid.n_blocks)
    c_all = np.flatnonzero(~same)
    ncross_all = np.abs(b1[c_all] - b0[c_all])  # block planes crossed per axis
    # The common case: one face crossed, so the two end blocks are the whole answer.
    one = ncross_all.sum(axis=1) == 1
    c1x = c_all[one]
    one_seg = np.repeat(c1x, 2)
    one_bid = np.stack([np.ravel_multi_index(b0[c1x].T, grid.n_blocks), np.ravel_multi_index(b1[c1x].T, grid.n_blocks)], 1).reshape(-1)
    c = c_all[~one]
    ncross = ncross_all[~one]
    qc0, qc1 = q0[c], q1[c]
    lo_b = np.minimum(b0[c], b1[c])
    seg_parts = [np.arange(len(c), dtype=np.int64)]
    t_parts = [np.zeros(len(c))]
    d = qc1 - qc0
    for a in range(3):
        na = ncross[:, a]
        tot = int(na.sum())
        if tot == 0:
            continue
        rep = np.repeat(np.arange(len(c), dtype=np.int64), na)
        start = np.cumsum(na) - na
        plane = lo_b[rep, a] + 1 + (np.arange(tot, dtype=np.int64) - start[rep])
        seg_parts.append(rep)
        t_parts.append((plane - qc0[rep, a]) / d[rep, a])
    seg_c = np.concatenate(seg_parts)
    t = np.clip(np.concatenate(t_parts), 0.0, 1.0)
    order = np.lexsort((t, seg_c))
    seg_c, t = seg_c[order], t[order]
    t_end = np.empty_like(t)
    t_end[:-1] = t[1:]
    last = np.ones(len(t), dtype=bool)
    last[:-1] = seg_c[1:] != seg_c[:-1]
    t_end[last] = 1.0
    tm = 0.5 * (t + t_end)
    pm = qc0[seg_c] + tm[:, None] * d[seg_c]
    bm = np.floor(pm).astype(np.int64)
    np.maximum(bm, 0, out=bm)
    np.minimum(bm, nb - 1, out=bm)
    bid_c = np.ravel_multi_index(bm.T, grid.n_blocks)
    # A segment never re-enters a block (both are convex): drop repeats in a row.
    keep = np.ones(len(bid_c), dtype=bool)
    keep[1:] = (bid_c[1:] != bid_c[:-1]) | (seg_c[1:] != seg_c[:-1])
    seg_c, bid_c = c[seg_c[keep]], bid_c[keep]
    s_idx = np.flatnonzero(same)
    seg = np.concatenate([s_idx, one_seg, seg_c])
    bid = np.concatenate([np.ravel_multi_index(b0[s_idx].T, grid.n_blocks), one_bid, bid_c])
    order = np.argsort(seg, kind="stable")
    return seg[order], bid[order]


# --------------------------------------------------------------------------- manifest
