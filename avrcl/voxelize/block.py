"""One block's voxelization: its segments read in chunks, their coefficients summed,
truncated and packed, and the block's store files written (one per line type)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..core.grid import BlockKey
from ..core.scene import Scene, features
from ..store import pack_coefficients, write_block
from .voxelizer import Voxelizer


def truncate_block(coeffs: np.ndarray, scene: Scene) -> np.ndarray:
    """Keep mask (nvox, nch, nc) by the scene's tolerance and cap, per voxel and channel.

    Area and optical depth are even in V, and so is colour under headlights: their
    odd orders are exactly zero (the projection and the Funk-Hecke kernel write
    none), so only the even columns are sorted: the same mask, for less of the
    largest host step of a block (docs/model.md, "Fitting and truncation").
    """
    from ..core.sh import even_indices, n_coeffs, truncate

    tol, cap = scene.sh.tolerance, scene.sh.max_coeffs
    if coeffs.ndim != 3 or coeffs.shape[-1] != n_coeffs(scene.sh.order):
        return truncate(coeffs, tol, cap)  # not this scene's layout: no shortcut
    even = even_indices(scene.sh.order)
    if features(scene).colour_even:
        return truncate(coeffs, tol, cap, columns=even)
    mask = np.zeros(coeffs.shape, dtype=bool)
    ends = [0, coeffs.shape[1] - 1]
    mask[:, ends] = truncate(coeffs[:, ends], tol, cap, columns=even)
    mask[:, 1:-1] = truncate(coeffs[:, 1:-1], tol, cap)
    return mask


def _channel_groups(scene: Scene, nch: int) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """The full layout's channels and the columns each is truncated on, as
    :func:`truncate_block` does: (channel indices, even columns or None for all)."""
    from ..core.sh import even_indices

    even = even_indices(scene.sh.order)
    if features(scene).colour_even or nch < 2:
        return [(np.arange(nch), even)]
    groups: list[tuple[np.ndarray, np.ndarray | None]] = [(np.array([0, nch - 1]), even)]
    if nch > 2:
        groups.append((np.arange(1, nch - 1), None))
    return groups


def _full_keep_counts(part: np.ndarray, groups: list[tuple[np.ndarray, np.ndarray | None]], odd: np.ndarray,
                      tol: float, cap: int | None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`truncate_block`'s mask of float64 (rows, nch, nc) ``part`` and its kept counts per
    (row, channel), the channels in ``groups`` truncated on their columns."""
    from ..core.sh import truncate_rows_counts

    rows, nch, nc = part.shape
    keep = np.zeros(part.shape, dtype=bool)
    counts = np.empty((rows, nch), dtype=np.int64)
    for chans, cols in groups:
        sub = part[:, chans]
        if cols is None:
            m, cnt = truncate_rows_counts(sub.reshape(-1, nc), tol, cap, nc)
            keep[:, chans] = m.reshape(sub.shape)
        else:
            if np.any(sub[:, :, odd]):  # as truncate(columns=...) refuses them
                raise ValueError("coefficients outside `columns` must be zero")
            m, cnt = truncate_rows_counts(sub[:, :, cols].reshape(-1, len(cols)), tol, cap, nc)
            keep[:, chans[:, None], cols] = m.reshape(rows, len(chans), len(cols))
        counts[:, chans] = cnt.reshape(rows, len(chans))
    return keep, counts.reshape(-1)


def _increasing_columns(cols: np.ndarray | None, nc: int) -> bool:
    """Whether ``cols`` (None: all) names ``nc`` increasing columns below 65536, as
    :func:`pack_coefficients` requires."""
    return cols is None or (len(cols) == nc and (nc == 0 or (cols.min() >= 0 and cols.max() < 1 << 16
                                                             and bool(np.all(np.diff(cols) > 0)))))


def truncate_pack(ids: np.ndarray, coeffs: np.ndarray, scene: Scene,
                  columns: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``pack_coefficients(ids, coeffs, truncate_block(coeffs, scene), columns)``, the
    same arrays, with the mask made and packed a chunk of rows at a time.

    Each chunk's mask is packed while it is in cache, with the kept counts the
    truncation already has: the whole block's mask is never made, nor counted and
    searched again. The compact layouts (the even orders alone) truncate every column
    together; the full layout (a world light's odd orders) truncates each channel on
    the columns :func:`truncate_block` does, a chunk of voxels at a time. Input the
    two calls refuse takes the two calls, for their messages.
    """
    from ..core.sh import TRUNCATE_ROWS, even_indices, n_coeffs, truncate_rows_counts

    tol, cap = scene.sh.tolerance, scene.sh.max_coeffs
    c = np.asarray(coeffs)
    n = len(np.asarray(ids))
    nc = c.shape[-1] if c.ndim else 0
    cols = None if columns is None else np.asarray(columns, dtype=np.int64)
    full = c.ndim == 3 and nc == n_coeffs(scene.sh.order) and cols is None
    plain = (c.ndim == 3 and c.shape[0] == n and nc <= 1 << 16 and 0.0 <= tol < 1.0 and (cap is None or cap >= 0)
             and (full or (nc != n_coeffs(scene.sh.order) and _increasing_columns(cols, nc))))
    if not plain:  # another layout, or input the two calls refuse (with their messages)
        return pack_coefficients(ids, coeffs, truncate_block(coeffs, scene), columns)
    nch = c.shape[1]
    flat = c.reshape(-1, nc)
    # chunks of whole voxels, so that the full layout's channels are truncated apart
    step = max(1, TRUNCATE_ROWS // max(nch, 1)) * max(nch, 1)
    lm_row = (np.arange(nc) if cols is None else cols).astype(np.uint16)
    lm_tile = np.tile(lm_row, (min(step, len(flat)), 1))
    groups = _channel_groups(scene, nch) if full else []
    odd = np.setdiff1d(np.arange(nc), even_indices(scene.sh.order)) if full else np.zeros(0, np.int64)
    counts = np.empty(len(flat), dtype=np.int64)
    vals, lms = [np.zeros(0, np.float32)], [np.zeros(0, np.uint16)]
    for i in range(0, len(flat), step):
        part = flat[i : i + step]
        wide = part.astype(np.float64, copy=False)
        if full:
            keep, counts[i : i + step] = _full_keep_counts(wide.reshape(-1, nch, nc), groups, odd, tol, cap)
        else:
            keep, counts[i : i + step] = truncate_rows_counts(wide, tol, cap, nc)
        flat_keep = keep.reshape(-1)  # np.compress: ~4x faster than a boolean index here
        vals.append(np.compress(flat_keep, part.reshape(-1)).astype(np.float32))
        lms.append(np.compress(flat_keep, lm_tile[: len(part)].reshape(-1)))
    offsets = np.zeros(len(flat) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    if offsets[-1] >= 1 << 32:
        raise ValueError(f"{offsets[-1]} coefficients in one block overflow the uint32 offsets")
    return offsets.astype(np.uint32), np.concatenate(lms), np.concatenate(vals)


#: Segments clipped and lit at once: bounds a worker's memory whatever a block holds.
VOXELIZE_CHUNK = 1 << 20


class BlockSums:
    """Voxel ids and dense coefficients summed over chunks of one block and type.

    Exact up to rounding, since every channel is a sum over segments; the chunks are
    fixed by the block file and VOXELIZE_CHUNK, so the result (and the block file) is
    still deterministic. A block that fits one chunk is computed in one call, as
    without chunking.
    """

    def __init__(self) -> None:
        self.ids: np.ndarray | None = None
        self.total: np.ndarray | None = None

    def add(self, ids: np.ndarray, coeffs: np.ndarray) -> None:
        if self.ids is None or self.total is None:
            self.ids, self.total = ids, coeffs
            return
        union = np.union1d(self.ids, ids)
        # float64 sums, whatever the chunks' type (a float32 kernel's values are widened exactly)
        merged = np.zeros((len(union), *self.total.shape[1:]), dtype=np.result_type(self.total, coeffs, np.float64))
        merged[np.searchsorted(union, self.ids)] = self.total
        merged[np.searchsorted(union, ids)] += coeffs
        self.ids, self.total = union.astype(self.ids.dtype), merged


def write_block_files(man: Any, key: BlockKey, vox: Voxelizer, scene: Scene, output: str | Path,
                      level: int = 0, *, durable: bool = True) -> list[Any]:
    """Voxelize every line type of block ``key`` of the partition ``man`` with ``vox``
    and write its store files under ``output`` (level ``level``); the store records.

    The block file is read in chunks of :data:`VOXELIZE_CHUNK` segments into one buffer
    and each chunk's types are voxelized in turn, so memory is bounded by the chunk and
    the voxels' sums, not by the block. ``durable``: as in
    :func:`avrcl.jobs.pipeline.voxelize_block`.
    """
    info = man.block(key)
    ntypes = len(scene.line_types)
    sums = [BlockSums() for _ in range(ntypes)]
    wanted = [t for t in range(ntypes) if info.counts_by_type.get(t, 0) > 0]
    for chunk in man.iter_block(info, VOXELIZE_CHUNK):
        types = chunk["type"]
        for t in wanted:
            mine = chunk[types == t] if len(wanted) > 1 or np.any(types != t) else chunk
            if len(mine):
                with vox.lock:
                    sums[t].add(*vox.coefficients(mine, key))
    records = []
    for t in wanted:
        ids, coeffs = sums[t].ids, sums[t].total
        if ids is None or coeffs is None:
            continue
        offsets, lm, values = truncate_pack(ids, coeffs, scene, vox.coeff_cols)
        records.append(write_block(output, level, t, key, ids, offsets, lm, values, scene.precision,
                                   durable=durable))
    return records
