"""The voxel grid and its blocks: where every world point lands.

Frames and units
----------------
* World frame: the coordinates of the input segments (world units).
* Voxel frame: ``(p - origin) / h``; voxel ``i`` covers ``[i*h, (i+1)*h)`` along each
  axis, so a point on a face between two voxels belongs to the upper one.
* Block frame: ``(p - origin) / (h * block_size)``; block ``b`` holds the voxels
  ``[b*block_size, (b+1)*block_size)`` of each axis. The last block of an axis may
  reach past the last voxel (its voxels beyond ``shape`` are simply empty).

The grid is half-open: it covers ``[origin, origin + shape*h)``. :meth:`Grid.from_bounds`
makes ``h`` a hair larger than ``extent / resolution`` (relative 1e-6) so that points on
the upper face of the stated bounds still fall inside the last voxel and the half-open
rule needs no exception. Index functions clamp to the grid anyway, so a point that
rounding puts a few ulps past the top lands in the last voxel, not outside.

The float32 block tests (the partitioner's fast path and the OpenCL block test) rest
on :func:`float32_margin` and :func:`float32_bounds`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import SceneError

BlockKey = tuple[int, int, int]

# Relative padding of h in from_bounds: large against float32 rounding of world
# coordinates near the top face (6e-8), small against anything a user would notice.
_H_PAD = 1e-6


@dataclass(frozen=True)
class Grid:
    """A regular grid of cubic voxels of edge ``h`` (world units), grouped in blocks.

    ``origin``: world position of the low corner of voxel (0, 0, 0).
    ``shape``: voxels per axis (x, y, z). ``block_size``: voxels per block edge.
    """

    origin: tuple[float, float, float]
    h: float
    shape: tuple[int, int, int]
    block_size: int = 32

    def __post_init__(self) -> None:
        o = tuple(float(x) for x in self.origin)
        s = tuple(int(x) for x in self.shape)
        h = float(self.h)
        if len(o) != 3 or not all(math.isfinite(x) for x in o):
            raise SceneError(f"grid origin must be three finite numbers, got {self.origin!r}")
        if len(s) != 3 or min(s) < 1:
            raise SceneError(f"grid shape must be three positive integers, got {self.shape!r}")
        if not (math.isfinite(h) and h > 0):
            raise SceneError(f"voxel edge h must be finite and > 0, got {self.h!r}")
        if int(self.block_size) < 1:
            raise SceneError(f"block_size must be >= 1, got {self.block_size!r}")
        object.__setattr__(self, "origin", o)
        object.__setattr__(self, "shape", s)
        object.__setattr__(self, "h", h)
        object.__setattr__(self, "block_size", int(self.block_size))

    @classmethod
    def from_bounds(
        cls,
        lo: tuple[float, float, float] | np.ndarray,
        hi: tuple[float, float, float] | np.ndarray,
        resolution: int,
        block_size: int = 32,
    ) -> Grid:
        """Grid over the box ``[lo, hi]`` with ``resolution`` voxels along its longest axis.

        Other axes get ``ceil(extent / h)`` voxels (at least one), so the grid covers
        the box; ``origin = lo``. A box flat in some axis (all lines in a plane) is
        fine; a box of zero extent in every axis is not.
        """
        lo_a = np.asarray(lo, dtype=np.float64).reshape(3)
        hi_a = np.asarray(hi, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a))):
            raise SceneError(f"grid bounds must be finite, got {lo!r}, {hi!r}")
        if np.any(hi_a < lo_a):
            raise SceneError(f"grid bounds need lo <= hi on every axis, got {lo!r}, {hi!r}")
        if int(resolution) < 1:
            raise SceneError(f"resolution must be >= 1, got {resolution!r}")
        extent = hi_a - lo_a
        longest = float(extent.max())
        if longest <= 0:
            raise SceneError(f"grid bounds have zero extent on every axis: {lo!r}, {hi!r}")
        h = longest / int(resolution) * (1.0 + _H_PAD)
        shape = np.maximum(1, np.ceil(extent / h)).astype(np.int64)
        return cls(tuple(lo_a.tolist()), h, tuple(int(x) for x in shape), block_size)

    # -- derived sizes -------------------------------------------------------------

    @property
    def n_blocks(self) -> tuple[int, int, int]:
        """Blocks per axis: ``ceil(shape / block_size)``."""
        b = self.block_size
        return tuple(-(-n // b) for n in self.shape)  # type: ignore[return-value]

    @property
    def block_edge(self) -> float:
        """World length of a block edge, ``h * block_size``."""
        return self.h * self.block_size

    @property
    def lo(self) -> np.ndarray:
        return np.asarray(self.origin, dtype=np.float64)

    @property
    def hi(self) -> np.ndarray:
        """World position of the (excluded) top corner, ``origin + shape * h``."""
        return self.lo + np.asarray(self.shape, dtype=np.float64) * self.h

    # -- point location --------------------------------------------------------------

    def voxel_coords(self, points: np.ndarray) -> np.ndarray:
        """Continuous voxel-frame coordinates (float64) of world points (..., 3)."""
        return (np.asarray(points, dtype=np.float64) - self.lo) / self.h

    def voxel_index(self, points: np.ndarray) -> np.ndarray:
        """Integer voxel index (..., 3) of world points, clamped to the grid."""
        v = np.floor(self.voxel_coords(points)).astype(np.int64)
        return np.clip(v, 0, np.asarray(self.shape) - 1)

    def block_index(self, points: np.ndarray) -> np.ndarray:
        """Integer block index (..., 3) of world points, clamped to the grid."""
        q = (np.asarray(points, dtype=np.float64) - self.lo) / self.block_edge
        b = np.floor(q).astype(np.int64)
        return np.clip(b, 0, np.asarray(self.n_blocks) - 1)

    def block_id(self, block_ijk: np.ndarray) -> np.ndarray:
        """Flat C-order block number of integer block indices (..., 3)."""
        b = np.asarray(block_ijk, dtype=np.int64)
        return np.ravel_multi_index((b[..., 0], b[..., 1], b[..., 2]), self.n_blocks)

    def block_key(self, block_id: int) -> BlockKey:
        """Block index triple of a flat block number."""
        i, j, k = np.unravel_index(int(block_id), self.n_blocks)
        return (int(i), int(j), int(k))

    def block_bounds(self, key: BlockKey) -> tuple[np.ndarray, np.ndarray]:
        """World box ``[lo, hi)`` of block ``key`` (the full block, even past ``shape``)."""
        b = np.asarray(key, dtype=np.float64)
        lo = self.lo + b * self.block_edge
        return lo, lo + self.block_edge

    def block_voxels(self, key: BlockKey) -> tuple[tuple[int, int, int], tuple[int, int, int]]:
        """First voxel index and voxel counts of block ``key`` that lie inside ``shape``."""
        first = tuple(int(k) * self.block_size for k in key)
        count = tuple(
            max(0, min(self.block_size, n - f)) for f, n in zip(first, self.shape, strict=True)
        )
        return first, count  # type: ignore[return-value]

    # -- manifests -------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description; floats are written exactly (repr round-trips)."""
        return {
            "origin": list(self.origin),
            "h": self.h,
            "shape": list(self.shape),
            "block_size": self.block_size,
            "n_blocks": list(self.n_blocks),
            "bounds": [self.lo.tolist(), self.hi.tolist()],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Grid:
        """Inverse of :meth:`to_dict` (derived keys are ignored)."""
        try:
            return cls(tuple(d["origin"]), d["h"], tuple(d["shape"]), d.get("block_size", 32))
        except (KeyError, TypeError) as exc:
            raise SceneError(f"not a grid description: {d!r}") from exc


# ------------------------------------------------ float32 tests of block membership


def float32_margin(grid: Grid) -> float | None:
    """Block-frame error bound of the float32 fast path, or None where it is too coarse.

    ``(p - lo32) * inv32`` in float32 errs by the rounding of ``lo`` and of the
    product; a margin of a few ulps of the largest world coordinate (over the block
    edge) plus a few ulps of the largest block coordinate covers both.
    """
    big = float(np.max(np.abs(np.concatenate([grid.lo, grid.hi]))))
    eps = 4.0 * float(np.spacing(np.float32(big))) / grid.block_edge
    eps += 4.0 * float(np.spacing(np.float32(max(grid.n_blocks))))
    return eps if eps < 1e-2 else None


def float32_bounds(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float32 ``(lo', hi')`` with ``lo <= x <=> lo' <= x`` and ``x <= hi <=> x <= hi'``
    for every float32 ``x`` (the smallest float32 >= lo, the largest <= hi)."""
    lo64, hi64 = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    l32, h32 = lo64.astype(np.float32), hi64.astype(np.float32)
    l32 = np.where(l32.astype(np.float64) < lo64, np.nextafter(l32, np.float32(np.inf)), l32)
    h32 = np.where(h32.astype(np.float64) > hi64, np.nextafter(h32, np.float32(-np.inf)), h32)
    return l32.astype(np.float32), h32.astype(np.float32)
