"""What the per-block basis shortcut costs against exact per-voxel evaluation, for one view.

:func:`evaluation_difference` evaluates a view both ways on the device and compares;
:func:`alpha_difference_bound` is the a-priori bound on the opacity difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.camera import Camera
from .evaluate import block_view_vectors, style_arrays
from .renderer import Renderer
from .settings import OPACITY_PATHS, RenderSettings
from .volume import RegionData


@dataclass(frozen=True)
class EvaluationDifference:
    """How far the per-block basis shortcut is from exact per-voxel evaluation, for one view.

    ``max_abs_rgba`` / ``rms_rgba``: over the region's non-empty voxels and the four
    premultiplied RGBA components. ``max_abs_alpha``: opacity alone. ``max_angle_deg``:
    largest angle between a voxel's own V and its block's. ``alpha_bound``: the largest
    per-voxel a-priori bound on the opacity difference (:func:`alpha_difference_bound`,
    from the series' gradient); ``within_bound``: every voxel's difference is within its own
    bound (plus float32 rounding).
    """

    max_abs_rgba: float
    rms_rgba: float
    max_abs_alpha: float
    max_angle_deg: float
    alpha_bound: float
    within_bound: bool
    n_voxels: int


def alpha_difference_bound(region: RegionData, camera: Camera, settings: RenderSettings) -> np.ndarray:
    """Per-entry bound (n_entries,) on |alpha_block - alpha_voxel|.

    For a series f = sum_l f_l, the degree-l part has tangential gradient at most
    ``||c_l||_2 sqrt(l (l+1) (2l+1) / (4 pi))`` everywhere (Cauchy-Schwarz and the
    identity sum_m |grad Y_lm|^2 = l (l+1) (2l+1) / (4 pi), the Laplacian of the addition
    theorem), so f changes by at most ``theta`` times the sum of these between directions
    ``theta`` apart. alpha = curve(1 - exp(-s tau)) is Lipschitz in tau with constant
    ``max_slope * s``; types add with their scales.
    """
    ne, nch = region.n_entries, region.nch
    if ne == 0:
        return np.zeros(0)
    scale, _ = style_arrays(region, settings)
    L = region.order
    nrows = (region.n_slots + 1) * nch
    counts = np.diff(region.offsets.astype(np.int64))
    row = np.repeat(np.arange(nrows), counts)
    lm = region.lm.astype(np.int64)
    l_of = np.floor(np.sqrt(lm + 0.5)).astype(np.int64)
    energy = region.row_sums_to_entries(np.bincount(
        row * (L + 1) + l_of, weights=region.values_float32().astype(np.float64) ** 2,
        minlength=nrows * (L + 1)).reshape(nrows, L + 1))  # (ne, nt, nch, L + 1)
    ll = np.arange(L + 1, dtype=np.float64)
    grad_l = np.sqrt(ll * (ll + 1) * (2 * ll + 1) / (4 * np.pi))
    lipschitz_tau = (np.sqrt(energy[:, :, -1, :]) @ grad_l) @ scale  # (ne,) per radian
    v_vox = camera.view_vectors(region.voxel_centres())
    v_blk = block_view_vectors(region, camera)[region.entry_block.astype(np.int64)]
    theta = np.arccos(np.clip(np.sum(v_vox * v_blk, axis=1), -1.0, 1.0))
    return settings.transfer.max_slope * settings.transfer.scale * theta * lipschitz_tau


def evaluation_difference(renderer: Renderer, camera: Camera, settings: RenderSettings | None = None) -> EvaluationDifference:
    """Evaluate the view per block and per voxel on the device and compare (see the class)."""
    settings = settings or RenderSettings()
    # A step equal to the opacity path leaves each voxel's own opacity in the volume; float32
    # so that half-precision rounding does not hide (or fake) small differences.
    settings = settings.with_(step=OPACITY_PATHS[settings.opacity_path], volume_dtype="float32")
    renderer.prepare(settings)
    region = renderer.region
    assert region is not None
    renderer.evaluate(camera, settings.with_(evaluation="block"))
    blk = renderer.volume().reshape(-1, 4)
    renderer.evaluate(camera, settings.with_(evaluation="voxel"))
    vox = renderer.volume().reshape(-1, 4)
    idx = region.entry_voxel.astype(np.int64)
    diff = np.abs(blk[idx].astype(np.float64) - vox[idx])
    bound = alpha_difference_bound(region, camera, settings)
    v_vox = camera.view_vectors(region.voxel_centres()) if len(idx) else np.zeros((0, 3))
    v_blk = block_view_vectors(region, camera)[region.entry_block.astype(np.int64)] if len(idx) else v_vox
    angle = np.degrees(np.arccos(np.clip(np.sum(v_vox * v_blk, axis=1), -1, 1))) if len(idx) else np.zeros(0)
    # float32 evaluation of both sides: a few ulp of 1 on top of the analytic bound.
    slop = 1e-5
    return EvaluationDifference(
        max_abs_rgba=float(diff.max()) if len(idx) else 0.0,
        rms_rgba=float(np.sqrt(np.mean(diff**2))) if len(idx) else 0.0,
        max_abs_alpha=float(diff[:, 3].max()) if len(idx) else 0.0,
        max_angle_deg=float(angle.max()) if len(idx) else 0.0,
        alpha_bound=float(bound.max()) if len(idx) else 0.0,
        within_bound=bool(np.all(diff[:, 3] <= bound + slop)),
        n_voxels=len(idx),
    )
