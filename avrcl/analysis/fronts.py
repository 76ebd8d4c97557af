"""Pareto fronts of the trade study and the recommended setting.

A point is on the front of (cost, error) when no other point of the same case has
cost <= and error <= with one of them strictly smaller. The recommended point
(:func:`recommend`) is, among the settings on a front in every case, the cheapest in
total preprocess + render time over the cases whose blurred *and* full-resolution RMSE
are, in every case, within ``slack`` (5 %) of the smallest in that case. The fronts use
``rmse_blur`` (lighting and opacity calibration) unless ``error=`` says otherwise.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .tradeoff_result import Row

#: Error columns the front and the recommendation may use.
ERROR_COLUMNS = ("rmse", "rmse_blur", "dssim", "dssim_blur")


# ------------------------------------------------------------------------------- fronts


def pareto_front(cost: Sequence[float], error: Sequence[float]) -> np.ndarray:
    """Mask of the points no other point dominates (cost <= and error <=, one strictly)."""
    c = np.asarray(cost, dtype=np.float64)
    e = np.asarray(error, dtype=np.float64)
    n = len(c)
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        dom = (c <= c[i]) & (e <= e[i]) & ((c < c[i]) | (e < e[i]))
        keep[i] = not dom.any()
    return keep


def mark_fronts(rows: list[Row], error: str = "rmse_blur") -> None:
    """Set ``front_time`` and ``front_bytes`` per case."""
    for case in {r.case for r in rows}:
        mine = [r for r in rows if r.case == case]
        err = [r.error(error) for r in mine]
        for r, f in zip(mine, pareto_front([r.cost_s for r in mine], err), strict=True):
            r.front_time = bool(f)
        for r, f in zip(mine, pareto_front([r.store_bytes for r in mine], err), strict=True):
            r.front_bytes = bool(f)


def recommend(rows: list[Row], error: str = "rmse_blur", slack: float = 0.05,
              also: Sequence[str] = ("rmse",), resolution: int | None = None) -> str | None:
    """Name of the recommended setting (see the module docstring); marks its rows ``recommended``.

    ``resolution``: consider only points at this voxel resolution (None: all). The
    resolution is set by the output image (about one voxel per pixel), not by accuracy
    alone: at a fixed image size a finer grid always wins on full-resolution error, at a
    cost the table shows. Candidates are the settings that ran in every case and lie on
    every case's time or bytes front of ``error``. A candidate qualifies when, in every case, each
    of ``error`` and the ``also`` columns is at most ``(1 + slack)`` times that column's
    smallest value among the considered points of the case. The qualifying candidate of least total cost (preprocess + render time summed
    over the cases) is chosen; if no candidate qualifies, the front condition is dropped.
    """
    for r in rows:
        r.recommended = False
    pool = [r for r in rows if resolution is None or r.resolution == resolution]
    cases = sorted({r.case for r in pool})
    if not cases:
        return None
    columns = (error, *also)
    best = {(c, k): min(r.error(k) for r in pool if r.case == c) for c in cases for k in columns}
    by_name: dict[str, dict[str, Row]] = {}
    for r in pool:
        by_name.setdefault(r.name, {})[r.case] = r
    complete = {n: d for n, d in by_name.items() if set(d) == set(cases)}

    def good(d: dict[str, Row]) -> bool:
        return all(d[c].error(k) <= (1 + slack) * best[(c, k)] for c in cases for k in columns)

    def on_front(d: dict[str, Row]) -> bool:
        # Either front: store bytes are exact, times on a shared machine are not.
        return all(d[c].front_time or d[c].front_bytes for c in cases)

    for need_front in (True, False):
        ok = [(sum(x.cost_s for x in d.values()), n) for n, d in complete.items()
              if good(d) and (on_front(d) or not need_front)]
        if ok:
            name = min(ok)[1]
            for r in rows:
                r.recommended = r.name == name
            return name
    return None
