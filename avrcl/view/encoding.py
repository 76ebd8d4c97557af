"""A store's level and region as the dense coefficient textures the viewer's shaders read.

Layout (little-endian float32, what ``static/viewer.js`` uploads as one RGBA32F 2D texture
of :data:`TEXTURE_WIDTH` texels per row, read with ``texelFetch``): texel ``n = g * nvox + v``
holds four values of *group* ``g`` at region voxel ``v = i + nx (j + ny k)`` (region voxel
frame, x fastest). Group 0 is the occupancy: ``x`` is 1 where some line type has a stored
series (the renderer's *entries*, :class:`~avrcl.render.volume.RegionData`), else 0.
Group ``1 + (t * nch + c) * ngroups + q`` holds coefficients ``4q .. 4q + 3`` of the
region's coefficient list :attr:`RegionTexture.lms` (flat SH indices ``l*l + l + m`` that
occur in the region, ascending) for line type ``t`` and channel ``c``, with the block's
power-of-two scale applied (:meth:`RegionData.values_float32`, exact), zero where nothing
is stored. The data is padded with zero texels to whole rows.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.errors import SceneError
from ..core.sh import legendre_constants, n_coeffs
from ..render.settings import Vec3
from ..render.volume import RegionData, grid_of, load_region, region_voxels

#: Texels per row of the coefficient texture (WebGL2 guarantees 2048).
TEXTURE_WIDTH = 2048
#: Default budget of the coefficient texture in the browser's memory, bytes.
DEFAULT_BUDGET = 256 << 20
#: Rows a WebGL2 texture may have on every implementation (MAX_TEXTURE_SIZE >= 2048).
MIN_TEXTURE_ROWS = 2048


def region_bytes(store: Any, level: int, roi: tuple[Vec3, Vec3] | None) -> int:
    """Upper bound of the texture bytes of ``level``'s region: every SH index of the store's order."""
    lo, hi = region_voxels(grid_of(store, level), roi)
    nvox = int(np.prod(hi - lo))
    groups = 1 + len(store.types) * int(store.nch) * -(-n_coeffs(int(store.sh_order)) // 4)
    rows = -(-groups * nvox // TEXTURE_WIDTH)
    return rows * TEXTURE_WIDTH * 16


def fitting_level(store: Any, roi: tuple[Vec3, Vec3] | None, budget: int = DEFAULT_BUDGET,
                  max_rows: int | None = None) -> int:
    """The finest level whose region fits ``budget`` bytes (and ``max_rows`` texture rows),
    else the coarsest."""
    n = int(store.levels)
    by_h = sorted(range(n), key=lambda lv: grid_of(store, lv).h)
    for lv in by_h:
        b = region_bytes(store, lv, roi)
        if b <= budget and (max_rows is None or b // (TEXTURE_WIDTH * 16) <= max_rows):
            return lv
    return by_h[-1]


@dataclass(eq=False)
class RegionTexture:
    """One level's region encoded for the page (see the module's layout)."""

    level: int
    lo: np.ndarray  # (3,) first voxel of the region in the level's grid (voxel frame)
    dims: np.ndarray  # (3,) region voxels (nx, ny, nz)
    lms: np.ndarray  # (nlm,) flat SH indices, ascending
    ngroups: int  # texel groups per (type, channel)
    data: np.ndarray  # (rows * TEXTURE_WIDTH * 4,) float32
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def rows(self) -> int:
        return len(self.data) // (4 * TEXTURE_WIDTH)

    def values(self) -> np.ndarray:
        """The coefficients as (ntypes, nch, ngroups * 4, nz, ny, nx) float32 (a view), occupancy left out."""
        nt, nch = len(self.meta["types"]), int(self.meta["nch"])
        nx, ny, nz = (int(x) for x in self.dims)
        nvox = nx * ny * nz
        body = self.data[4 * nvox : 4 * nvox * (1 + nt * nch * self.ngroups)]
        g = body.reshape(nt, nch, self.ngroups, nz, ny, nx, 4)
        return np.moveaxis(g, 6, 3).reshape(nt, nch, self.ngroups * 4, nz, ny, nx)

    def occupancy(self) -> np.ndarray:
        nx, ny, nz = (int(x) for x in self.dims)
        return self.data[: 4 * nx * ny * nz].reshape(nz, ny, nx, 4)[..., 0]


def encode_region(region: RegionData) -> tuple[np.ndarray, np.ndarray, int]:
    """(data, lms, ngroups) of a loaded region: the texture layout of the module's docstring."""
    nx, ny, nz = (int(x) for x in region.dims)
    nvox = nx * ny * nz
    nt, nch = len(region.types), region.nch
    lms = np.unique(region.lm.astype(np.int64)) if len(region.lm) else np.zeros(1, np.int64)
    ngroups = -(-len(lms) // 4)
    ngroups_all = 1 + nt * nch * ngroups
    rows = max(1, -(-ngroups_all * nvox // TEXTURE_WIDTH))
    data = np.zeros(rows * TEXTURE_WIDTH * 4, dtype=np.float32)
    if region.n_entries:
        occ = data[: 4 * nvox].reshape(nvox, 4)
        occ[region.entry_voxel.astype(np.int64), 0] = 1.0
        counts = np.diff(region.offsets.astype(np.int64))
        row = np.repeat(np.arange(len(counts)), counts)
        entry, typ = region.slot_owners()
        slot = row // nch
        e, t, c = entry[slot], typ[slot], row % nch
        vox = region.entry_voxel.astype(np.int64)[e]
        q = np.searchsorted(lms, region.lm.astype(np.int64))
        g = 1 + (t * nch + c) * ngroups + q // 4
        data[(g * nvox + vox) * 4 + q % 4] = region.values_float32()
    return data, lms, ngroups


def sh_tables(order: int) -> np.ndarray:
    """The SH recurrence constants ``kernels/evaluate.cl`` reads, as the page's table texture
    (3, (order+1)^2) float32: row 0 ``a[l][m]``, row 1 ``b[l][m]`` (row-major l, m), row 2 the Q_m^m."""
    nc = n_coeffs(order)
    ra, rb, qmm = legendre_constants(order)
    out = np.zeros((3, nc), dtype=np.float32)
    out[0], out[1] = ra.ravel(), rb.ravel()
    out[2, : len(qmm)] = qmm
    return out


def load_texture(store: Any, level: int, roi: tuple[Vec3, Vec3] | None, verify: bool = True) -> RegionTexture:
    """Read ``level``'s region covering the world ``roi`` (None: the whole grid) and encode it."""
    if not 0 <= level < int(store.levels):
        raise SceneError(f"level {level} not in the store's 0..{int(store.levels) - 1}")
    grid = grid_of(store, level)
    lo, hi = region_voxels(grid, roi)
    region = load_region(store, level, lo, hi, verify=verify, value_dtype="float32")
    data, lms, ngroups = encode_region(region)
    origin = region.origin
    meta = {
        "level": level, "lo": lo.tolist(), "dims": (hi - lo).tolist(), "origin": origin.tolist(),
        "h": float(grid.h), "grid_lo": np.asarray(grid.lo, dtype=np.float64).tolist(),
        "block_size": int(grid.block_size), "types": list(region.types), "nch": region.nch,
        "order": region.order, "lms": lms.tolist(), "ngroups": ngroups, "texture_width": TEXTURE_WIDTH,
        "rows": len(data) // (4 * TEXTURE_WIDTH), "bytes": int(data.nbytes), "entries": region.n_entries,
        "sh_tables": sh_tables(region.order).tolist(),
    }
    return RegionTexture(level, lo, hi - lo, lms, ngroups, data, meta)
