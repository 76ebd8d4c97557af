"""Evaluation stage, numpy reference (float64): SH series at the view -> premultiplied RGBA voxels.

What ``kernels/evaluate.cl`` computes, written plainly for the tests: every entry's series of
area, colour x area and optical depth at the view vector, recombined over line types with
their styles (the store contract, ``docs/store.md``; formulas in ``docs/render.md``).
"""

from __future__ import annotations

import numpy as np

from ..core.camera import Camera
from ..core.errors import SceneError
from ..core.sh import real_sh
from .settings import AREA_FLOOR, OPACITY_PATHS, Evaluation, RenderSettings
from .volume import RegionData


def style_arrays(region: RegionData, settings: RenderSettings) -> tuple[np.ndarray, np.ndarray]:
    """Per line type of the region, in its order: effective scale (ntypes,) and linear RGB tint
    (ntypes, 3), float64. Raises :class:`~avrcl.core.errors.SceneError` for styles of unknown types."""
    unknown = sorted(set(dict(settings.styles)) - set(region.types))
    if unknown:
        raise SceneError(f"styles name line types {unknown} that the store lacks; it has {list(region.types)}")
    styles = [settings.style(t) for t in region.types]
    return (np.array([s.effective_scale for s in styles], dtype=np.float64),
            np.array([s.tint for s in styles], dtype=np.float64).reshape(-1, 3))


def block_view_vectors(region: RegionData, camera: Camera) -> np.ndarray:
    """V (nb, 3) at every loaded block's centre (world frame, towards the eye)."""
    return camera.view_vectors(region.block_centres) if len(region.block_centres) else np.zeros((0, 3))


def channel_sums(region: RegionData, camera: Camera, evaluation: Evaluation) -> np.ndarray:
    """Every (entry, type, channel) series at the view, float64 (n_entries, ntypes, nch) (numpy reference)."""
    ne, nt, nch = region.n_entries, len(region.types), region.nch
    nrows = (region.n_slots + 1) * nch
    if ne == 0:
        return np.zeros((0, nt, nch))
    counts = np.diff(region.offsets.astype(np.int64))
    row = np.repeat(np.arange(nrows), counts)
    entry = region.slot_owners()[0][row // nch]  # >= 0: the empty slot holds no coefficient
    lm = region.lm.astype(np.int64)
    if evaluation == "voxel" and not camera.orthographic:
        Y = real_sh(camera.view_vectors(region.voxel_centres()), region.order)  # (ne, nc)
        y = Y[entry, lm]
    else:
        Y = real_sh(block_view_vectors(region, camera), region.order)  # (nb, nc)
        y = Y[region.entry_block.astype(np.int64)[entry], lm]
    sums = np.bincount(row, weights=region.values_float32().astype(np.float64) * y, minlength=nrows)
    return region.row_sums_to_entries(sums)


def combine(sums: np.ndarray, region: RegionData, settings: RenderSettings) -> np.ndarray:
    """Recombine line types into premultiplied RGBA (n_entries, 4), float64 (contract formulas)."""
    scale, tint = style_arrays(region, settings)
    area = sums[:, :, 0] @ scale
    if region.nch == 5:
        ca = np.einsum("t,tc,etc->ec", scale, tint, sums[:, :, 1:4])
    else:
        ca = np.einsum("t,tc,et->ec", scale, tint, sums[:, :, 1])
    tau = sums[:, :, -1] @ scale
    floor = AREA_FLOOR * 1.5 * region.h**2
    ok = area > floor
    colour = np.zeros_like(ca)
    colour[ok] = np.maximum(ca[ok] / area[ok, None], 0.0)
    alpha = -np.expm1(-settings.transfer.scale * np.maximum(tau, 0.0))
    alpha = np.clip(settings.transfer.apply(alpha), 0.0, 1.0)
    return np.concatenate([colour * alpha[:, None], alpha[:, None]], axis=1)


def step_ratio(settings: RenderSettings) -> float:
    """Ray step over the path for which voxel opacity is defined (both in voxel edges)."""
    return settings.step / OPACITY_PATHS[settings.opacity_path]


def correct_for_step(rgba: np.ndarray, ratio: float) -> np.ndarray:
    """Premultiplied RGBA (..., 4) with alpha -> 1 - (1 - alpha)^ratio, colour scaled alike."""
    a = np.asarray(rgba, dtype=np.float64)
    alpha = a[..., 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        corr = np.where(alpha < 1.0, -np.expm1(ratio * np.log1p(-np.minimum(alpha, 1.0))), 1.0)
        k = np.where(alpha > 0, corr / alpha, 0.0)
    return a * k[..., None]


def evaluate_reference(region: RegionData, camera: Camera, settings: RenderSettings) -> np.ndarray:
    """Dense region volume (nz, ny, nx, 4) float64 as the evaluation kernel leaves it:
    premultiplied RGBA with opacity corrected for one ray step (:func:`step_ratio`)."""
    nx, ny, nz = (int(x) for x in region.dims)
    out = np.zeros((nx * ny * nz, 4))
    rgba = combine(channel_sums(region, camera, settings.evaluation), region, settings)
    out[region.entry_voxel.astype(np.int64)] = correct_for_step(rgba, step_ratio(settings))
    return out.reshape(nz, ny, nx, 4)
