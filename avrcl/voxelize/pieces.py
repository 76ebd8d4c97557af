"""What clipping makes, and its float64 reference: a block's frame, the pieces of
segments in its voxels (:class:`Subsegments`), and :func:`clip_reference`, the numpy
reference that :class:`avrcl.voxelize.clip.Clipper` is tested against.

Frames and rules (see also :mod:`avrcl.core.grid`):

* voxel ``(i, j, k)`` of a block covers ``[i h, (i+1) h)`` etc. from the block's low
  corner, and its linear index in the block is ``i + B*(j + B*k)`` (x fastest);
* the clip box is the part of the block inside the grid (a partial last block has
  fewer than ``B`` voxels along some axis), half-open like the voxels;
* a segment lying exactly on a voxel face belongs to the voxel above the face, so
  every piece is counted once; pieces of zero length (a segment touching a voxel
  only along an edge or at a corner) and degenerate segments emit nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.grid import BlockKey
from ..core.segments import SEGMENT_DTYPE


@dataclass(frozen=True)
class BlockFrame:
    """Where a block lies: float64 world low corner, voxel edge, voxel counts in the grid.

    ``origin``: world position of the block's voxel (0, 0, 0) low corner;
    ``top``: of the clip box's high corner, ``origin + n h``. Both are the grid's
    ``grid_origin + v h`` for an integer voxel coordinate ``v``, so the top of one
    block is bit for bit the origin of the next. ``h``: voxel edge (world units).
    ``n``: voxels per axis of the block that lie in the grid (0 for a block outside
    it). ``block_size``: ``B``, the stride of the linear voxel index.
    """

    origin: np.ndarray
    top: np.ndarray
    h: float
    n: tuple[int, int, int]
    block_size: int


def grid_params(grid: Any) -> tuple[np.ndarray, float, tuple[int, int, int], int]:
    """(origin, h, shape, block_size) of an :class:`avrcl.core.grid.Grid` or a grid dict.

    Dicts may use the contract's keys (``origin``, ``voxel_size``, ``dims``,
    ``block_size``) or :meth:`Grid.to_dict`'s (``origin``, ``h``, ``shape``).
    """
    if isinstance(grid, dict):
        h = grid["voxel_size"] if "voxel_size" in grid else grid["h"]
        shape = grid["dims"] if "dims" in grid else grid["shape"]
        origin, bs = grid["origin"], grid.get("block_size", 32)
    else:
        origin, h, shape, bs = grid.origin, grid.h, grid.shape, grid.block_size
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    return o, float(h), tuple(int(s) for s in shape), int(bs)  # type: ignore[return-value]


def block_frame(grid: Any, block: BlockKey, block_size: int | None = None) -> BlockFrame:
    """The frame of block ``block`` = (bx, by, bz) of ``grid`` (block size from the grid
    unless given)."""
    origin, h, shape, bs = grid_params(grid)
    b = int(block_size or bs)
    key = np.asarray(block, dtype=np.int64).reshape(3)
    n = np.array([max(0, min(b, s - int(k) * b)) for k, s in zip(key, shape, strict=True)])
    first = key * b
    return BlockFrame(origin + first * h, origin + (first + n) * h, h,
                      tuple(int(x) for x in n), b)  # type: ignore[arg-type]


@dataclass
class Subsegments:
    """A block's segments cut at voxel faces, grouped by voxel (host arrays).

    Per piece (``n`` of them), sorted by voxel then by input segment:
    ``piece_voxel`` (n,) uint32 linear voxel index in the block (ascending);
    ``lengths`` (n,) world units; ``tangents`` (n, 3) unit direction p0 -> p1 (world
    frame), both float32 (float64 from :func:`clip_reference`); ``radii`` (n,) float32
    world units; ``materials``, ``types`` (n,) uint16; ``segments`` (n,) uint32 index
    of the piece's segment in the input array.
    Per non-empty voxel (``m``): ``voxel_ids`` (m,) uint32 ascending and CSR
    ``voxel_offsets`` (m + 1,) uint32: the pieces of ``voxel_ids[v]`` are
    ``voxel_offsets[v]:voxel_offsets[v + 1]``.
    """

    piece_voxel: np.ndarray
    lengths: np.ndarray
    tangents: np.ndarray
    radii: np.ndarray
    materials: np.ndarray
    types: np.ndarray
    segments: np.ndarray
    voxel_ids: np.ndarray
    voxel_offsets: np.ndarray

    def __len__(self) -> int:
        return len(self.piece_voxel)

    @classmethod
    def empty(cls) -> Subsegments:
        return group_pieces(np.zeros(0, np.uint32), np.zeros(0, np.float32), np.zeros((0, 3), np.float32),
                      np.zeros(0, np.float32), np.zeros(0, np.uint16), np.zeros(0, np.uint16),
                      np.zeros(0, np.uint32))


def group_pieces(voxel, length, tangent, radius, material, type_, segment) -> Subsegments:
    """Stable sort by voxel and CSR offsets over the unique voxels."""
    order = np.argsort(voxel, kind="stable")
    voxel = np.ascontiguousarray(voxel[order], dtype=np.uint32)
    voxels, starts = np.unique(voxel, return_index=True)
    offsets = np.append(starts, len(voxel)).astype(np.uint32)
    return Subsegments(
        piece_voxel=voxel,
        lengths=np.ascontiguousarray(length[order]),
        tangents=np.ascontiguousarray(tangent[order]).reshape(-1, 3),
        radii=np.ascontiguousarray(radius[order], dtype=np.float32),
        materials=np.ascontiguousarray(material[order], dtype=np.uint16),
        types=np.ascontiguousarray(type_[order], dtype=np.uint16),
        segments=np.ascontiguousarray(segment[order], dtype=np.uint32),
        voxel_ids=voxels.astype(np.uint32),
        voxel_offsets=offsets,
    )


# -- float64 reference ---------------------------------------------------------------


def reference_pieces(u0: np.ndarray, u1: np.ndarray, n: tuple[int, int, int],
                     inside: np.ndarray) -> list[tuple[tuple[int, int, int], float, float]]:
    """Voxel and parameter interval ``(ijk, t0, t1)`` of every nonzero piece of the
    segment ``u0 -> u1`` (float64 voxel frame of the block) inside the box ``[0, n)``.
    ``inside[a]``: whether the start is in the box's half-open range along axis ``a``,
    used for axes along which the segment does not move.

    Written for clarity: clip the parameter range to the box, collect every parameter
    where the segment meets an integer plane, and give each interval between two
    consecutive ones to the voxel containing its midpoint.
    """
    du = u1 - u0
    t_lo, t_hi = 0.0, 1.0
    for a in range(3):
        if du[a] == 0.0:
            if not inside[a]:
                return []
        else:
            ta, tb = (0.0 - u0[a]) / du[a], (n[a] - u0[a]) / du[a]
            t_lo, t_hi = max(t_lo, min(ta, tb)), min(t_hi, max(ta, tb))
    if not t_lo < t_hi:
        return []
    ts = [t_lo, t_hi]
    for a in range(3):
        if du[a] != 0.0:
            lo, hi = sorted((u0[a] + t_lo * du[a], u0[a] + t_hi * du[a]))
            for k in range(math.floor(lo), math.ceil(hi) + 1):
                t = (k - u0[a]) / du[a]
                if t_lo < t < t_hi:
                    ts.append(t)
    ts = np.unique(np.asarray(ts))  # sorted; crossings of several planes at once merge
    out = []
    for t0, t1 in zip(ts[:-1], ts[1:], strict=True):
        ijk = np.floor(u0 + 0.5 * (t0 + t1) * du).astype(np.int64)
        if np.all(ijk >= 0) and np.all(ijk < np.asarray(n)):
            out.append(((int(ijk[0]), int(ijk[1]), int(ijk[2])), float(t0), float(t1)))
    return out


def clip_reference(segments: np.ndarray, grid: Any, block: BlockKey,
                   block_size: int | None = None) -> Subsegments:
    """float64 numpy reference of :meth:`Clipper.clip` (a Python loop over segments)."""
    fr = block_frame(grid, block, block_size)
    seg = np.asarray(segments, dtype=SEGMENT_DTYPE)
    if len(seg) == 0 or min(fr.n) <= 0:
        return Subsegments.empty()
    p0 = seg["p0"].astype(np.float64)
    p1 = seg["p1"].astype(np.float64)
    u0s = (p0 - fr.origin) / fr.h
    u1s = (p1 - fr.origin) / fr.h
    lengths = np.linalg.norm(p1 - p0, axis=1)
    # half-open test in world coordinates, as the kernel does (see BlockFrame)
    inside = (p0 >= fr.origin) & (p0 < fr.top)
    rows: list[tuple[int, float, int]] = []
    B = fr.block_size
    for s in range(len(seg)):
        if not lengths[s] > 0.0:
            continue
        for (i, j, k), t0, t1 in reference_pieces(u0s[s], u1s[s], fr.n, inside[s]):
            piece = (t1 - t0) * lengths[s]
            if piece > 0.0:
                rows.append((i + B * (j + B * k), piece, s))
    if not rows:
        return Subsegments.empty()
    voxel = np.array([r[0] for r in rows], dtype=np.uint32)
    length = np.array([r[1] for r in rows], dtype=np.float64)
    sidx = np.array([r[2] for r in rows], dtype=np.int64)
    tangent = (p1 - p0)[sidx] / lengths[sidx, None]
    return group_pieces(voxel, length, tangent, seg["radius"][sidx], seg["material"][sidx],
                  seg["type"][sidx], sidx.astype(np.uint32))


def inside_length(segments: np.ndarray, grid: Any, block: BlockKey | None = None,
                  block_size: int | None = None) -> np.ndarray:
    """float64 world length of each segment inside a block's box (or, with
    ``block=None``, inside the grid's box ``[origin, origin + shape h)``)."""
    seg = np.asarray(segments, dtype=SEGMENT_DTYPE)
    if block is None:
        origin, h, shape, _ = grid_params(grid)
        lo, hi = origin, origin + np.asarray(shape, dtype=np.float64) * h
    else:
        fr = block_frame(grid, block, block_size)
        lo, hi = fr.origin, fr.top
    p0 = seg["p0"].astype(np.float64)
    d = seg["p1"].astype(np.float64) - p0
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - p0) / d, (hi - p0) / d
    flat = d == 0.0
    inside_flat = (p0 >= lo) & (p0 < hi)
    t_lo = np.where(flat, 0.0, np.minimum(ta, tb))
    t_hi = np.where(flat, 1.0, np.maximum(ta, tb))
    t_lo = np.max(np.where(flat & ~inside_flat, np.inf, t_lo), axis=1).clip(min=0.0)
    t_hi = np.min(np.where(flat & ~inside_flat, -np.inf, t_hi), axis=1).clip(max=1.0)
    return np.maximum(t_hi - t_lo, 0.0) * np.linalg.norm(d, axis=1)
