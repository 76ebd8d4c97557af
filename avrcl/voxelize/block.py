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
        merged = np.zeros((len(union), *self.total.shape[1:]), dtype=np.result_type(self.total, coeffs))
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
        mask = truncate_block(coeffs, scene)
        offsets, lm, values = pack_coefficients(ids, coeffs, mask, vox.coeff_cols)
        records.append(write_block(output, level, t, key, ids, offsets, lm, values, scene.precision,
                                   durable=durable))
    return records
