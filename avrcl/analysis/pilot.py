"""The pilot of ``avrcl preprocess --target-psnr``: a predicted image PSNR for one set of
settings, from a stratified sample of image tiles, against the supersampled tube reference.

What is predicted
-----------------
The PSNR that ``avrcl compare REF.exr AVR.png`` prints first (full resolution, linear RGB
composited over the render's background and clipped to [0, 1], ``20 log10(1 / RMSE)``),
where ``AVR`` is ``avrcl render STORE`` at its default view and ``--size``, and ``REF`` is
``avrcl reference INPUTS --like AVR`` (10 x 10 supersampled opaque cylinders,
:mod:`avrcl.analysis.reference`). The target is against the tubes, not the float64 AVR
model, because that is the picture a user compares with; so the pilot includes the
model's own approximations (averaged lighting, a voxel grid, no occlusion inside a
voxel), not only what the settings change.

How (one :class:`PilotSample` per grid resolution)
--------------------------------------------------
* The camera is the one ``avrcl render`` would frame the full store with
  (:func:`avrcl.analysis.reference.default_camera` of the full data box and that
  resolution). The image is cut into ``tile_px`` square tiles.
* Every segment gets a conservative screen capsule of its cylinder **grown by
  ``INFLUENCE_VOXELS`` voxel edges** (:func:`avrcl.analysis.reference.footprints`):
  a voxel a segment crosses lies within sqrt(3) h of it and the ray caster's trilinear
  reads reach one voxel further, so no segment outside the grown capsule changes a pixel
  of a tile it misses, in the AVR image or in the reference.
* A tile no grown capsule touches is background in both images: its error is exactly 0.
  The others are stratified by how many capsules touch them (quantiles of the count),
  and ``tiles`` of them drawn, seeded, an equal share per stratum.
* The sample's segments are those touching a drawn tile. Their tube reference is
  rendered once; each candidate setting preprocesses them (serial, this process) on the
  full job's grid (same bounds, resolution and blocks, so the same voxels) and renders
  them with the same camera. A pixel of a drawn tile depends only on those segments, so
  the drawn tiles' pixels are those of the full image, exactly, in both.
* The full image's squared error is the stratified estimate ``sum_s N_s / n_s * SSE_s``
  over the drawn tiles (``N_s`` tiles in stratum s, ``n_s`` drawn), with its standard
  error; the PSNR follows, and its standard error in dB to first order.

The predicted preprocess time scales the pilot's measured seconds by the segment count
(``N_total / N_sample``); it is a serial, one-process estimate, noisy on a shared machine.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..core.camera import Camera
from ..core.errors import SceneError

#: Voxel edges a segment's screen capsule grows by: sqrt(3) (its voxels) + 1 (trilinear reads),
#: rounded up.
INFLUENCE_VOXELS = 3.0

#: Strata of occupied tiles, at most.
MAX_STRATA = 4


@dataclass
class PilotSample:
    """The drawn tiles of one grid resolution, their segments and their tube reference."""

    resolution: int
    camera: Camera
    tile_px: int
    tiles: list[tuple[int, int]]  # (tx, ty) drawn
    stratum: list[int]  # of each drawn tile
    stratum_tiles: list[int]  # N_s: occupied tiles per stratum
    empty_tiles: int
    segments: np.ndarray  # the sample's segments (SEGMENT_DTYPE)
    total_segments: int
    reference: np.ndarray | None = None  # (H, W, 4) premultiplied, the sample's tubes
    reference_s: float = 0.0
    background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    @property
    def share(self) -> float:
        """Share of the segments the pilot preprocesses."""
        return len(self.segments) / max(self.total_segments, 1)


@dataclass
class Prediction:
    """What one candidate's pilot predicts for the full image and the full job."""

    psnr: float  # dB
    psnr_se: float  # standard error of ``psnr``, dB (first order)
    mse: float
    preprocess_s: float  # predicted, serial
    pilot_s: float  # measured: preprocess + render of the sample
    store_bytes_share: int  # bytes of the sample's store
    details: dict[str, Any] = field(default_factory=dict)


def grid_of_job(job: Any, resolution: int, bounds: tuple[np.ndarray, np.ndarray]) -> Any:
    """The level-0 :class:`avrcl.core.grid.Grid` of ``job`` at ``resolution`` over ``bounds``."""
    from ..core.grid import Grid

    return Grid.from_bounds(np.asarray(bounds[0], np.float64), np.asarray(bounds[1], np.float64), resolution,
                            job.grid.block_size)


def draw_sample(job: Any, segments: np.ndarray, bounds: tuple[np.ndarray, np.ndarray], resolution: int,
                width: int, height: int, *, tiles: int = 16, tile_px: int = 32, seed: int = 0,
                background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)) -> PilotSample:
    """Draw the tiles of one resolution (see the module's text) and their segments."""
    from .reference import default_camera, footprints

    if len(segments) == 0:
        raise SceneError("the inputs hold no segments: nothing to tune settings for")
    g = grid_of_job(job, resolution, bounds)
    camera = default_camera(segments, width, height, resolution=resolution, bounds=bounds,
                            block_size=job.grid.block_size)
    grow = INFLUENCE_VOXELS * float(g.h)
    fp = footprints(segments["p0"], segments["p1"], segments["radius"].astype(np.float64) + grow, camera)
    lo = np.minimum(fp.c0, fp.c1) - fp.radius[:, None]
    hi = np.maximum(fp.c0, fp.c1) + fp.radius[:, None]
    nx, ny = -(-width // tile_px), -(-height // tile_px)
    on = fp.visible & (hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] <= width) & (lo[:, 1] <= height)
    with np.errstate(invalid="ignore"):
        t = [np.clip(np.floor(v / tile_px), 0, n - 1).astype(np.int64)
             for v, n in ((np.where(on, lo[:, 0], 0), nx), (np.where(on, hi[:, 0], 0), nx),
                          (np.where(on, lo[:, 1], 0), ny), (np.where(on, hi[:, 1], 0), ny))]
    tx0, tx1, ty0, ty1 = t
    # Tiles touched per segment, counted with a 2D difference array (exact for rectangles).
    diff = np.zeros((ny + 1, nx + 1), np.int64)
    idx = np.flatnonzero(on)
    np.add.at(diff, (ty0[idx], tx0[idx]), 1)
    np.add.at(diff, (ty0[idx], tx1[idx] + 1), -1)
    np.add.at(diff, (ty1[idx] + 1, tx0[idx]), -1)
    np.add.at(diff, (ty1[idx] + 1, tx1[idx] + 1), 1)
    count = diff.cumsum(0).cumsum(1)[:ny, :nx]
    occupied = np.argwhere(count > 0)  # (ty, tx)
    if len(occupied) == 0:
        raise SceneError("no segment is in view of the default camera: nothing to tune settings for")
    c = count[occupied[:, 0], occupied[:, 1]].astype(np.float64)
    n_strata = max(1, min(MAX_STRATA, tiles // 2, len(occupied)))
    edges = np.quantile(np.log(c), np.linspace(0, 1, n_strata + 1)[1:-1]) if n_strata > 1 else np.array([])
    strat = np.searchsorted(edges, np.log(c), side="right")
    rng = np.random.default_rng(seed)
    drawn: list[tuple[int, int]] = []
    which: list[int] = []
    sizes: list[int] = []
    per = max(1, tiles // n_strata)
    for s in range(n_strata):
        members = np.flatnonzero(strat == s)
        sizes.append(len(members))
        k = min(len(members), per)
        for m in rng.choice(members, size=k, replace=False) if k else []:
            drawn.append((int(occupied[m, 1]), int(occupied[m, 0])))
            which.append(s)
    keep = np.zeros(len(segments), bool)
    for tx, ty in drawn:
        keep |= on & (tx0 <= tx) & (tx1 >= tx) & (ty0 <= ty) & (ty1 >= ty)
    return PilotSample(resolution, camera, tile_px, drawn, which, sizes, int(nx * ny - len(occupied)),
                       np.ascontiguousarray(segments[keep]), len(segments), background=background)


def render_reference(sample: PilotSample, scene: Any, rt: Any, supersample: int) -> None:
    """The sample's tube reference (``avrcl reference``'s renderer), in place."""
    from .reference import TubeRenderer

    t0 = time.perf_counter()
    sample.reference = TubeRenderer(rt, supersample).render(sample.segments, scene, sample.camera,
                                                            sample.background).image
    sample.reference_s = time.perf_counter() - t0


def tile_errors(sample: PilotSample, image: np.ndarray) -> np.ndarray:
    """Sum of squared errors (composited, clipped linear RGB) of each drawn tile."""
    from .compare import composite

    assert sample.reference is not None
    bg = sample.background[:3]
    a = np.clip(composite(sample.reference, bg), 0.0, 1.0)
    b = np.clip(composite(image, bg), 0.0, 1.0)
    p = sample.tile_px
    return np.array([float(np.sum((a[ty * p:(ty + 1) * p, tx * p:(tx + 1) * p]
                                   - b[ty * p:(ty + 1) * p, tx * p:(tx + 1) * p]) ** 2))
                     for tx, ty in sample.tiles])


def estimate(sample: PilotSample, sse: np.ndarray) -> tuple[float, float, float]:
    """(MSE of the full image, PSNR dB, PSNR standard error dB): the stratified estimate."""
    h, w = sample.reference.shape[:2] if sample.reference is not None else (sample.camera.height,
                                                                            sample.camera.width)
    total = 0.0
    var = 0.0
    which = np.asarray(sample.stratum)
    for s, big_n in enumerate(sample.stratum_tiles):
        x = sse[which == s]
        if len(x) == 0 or big_n == 0:
            continue
        total += big_n * float(np.mean(x))
        if len(x) > 1:
            var += big_n ** 2 * (1 - len(x) / big_n) * float(np.var(x, ddof=1)) / len(x)
    mse = total / (h * w * 3)
    if mse <= 0:
        return 0.0, math.inf, 0.0
    psnr = -10.0 * math.log10(mse)
    se_db = 10.0 / math.log(10.0) * math.sqrt(var) / total
    return mse, psnr, se_db


def sample_job(job: Any, sample: PilotSample, settings: dict[str, Any], bounds: tuple[np.ndarray, np.ndarray],
               folder: Path) -> Any:
    """The JobSpec preprocessing the sample's segments with ``settings`` (flat names:
    resolution, order, tolerance, subdivisions, precision) on the full job's grid."""
    from ..core.scene import SHSettings
    from ..jobs.jobfile import GridSpec, InputFile

    folder.mkdir(parents=True, exist_ok=True)
    src = folder / "sample.npy"
    if not src.exists():
        np.save(src, sample.segments)
    sh_keys = set(SHSettings.__dataclass_fields__)
    sh = replace(job.scene.sh, **{k: v for k, v in settings.items() if k in sh_keys})
    scene_keys = {k: v for k, v in settings.items() if k in ("precision", "kernel_dtype", "specular_table_size")}
    scene = replace(job.scene, sh=sh, **scene_keys)
    res = int(settings.get("resolution", job.grid.resolution))
    grid = GridSpec(res, job.grid.block_size, (tuple(map(float, bounds[0])), tuple(map(float, bounds[1]))), ())
    out = folder / "pilot.avr"
    return replace(job, name="pilot", inputs=(InputFile(str(src)),), output=str(out), workdir=str(out) + ".parts",
                   grid=grid, scene=scene, resources=replace(job.resources, workers=1), target_psnr=None)


def run_candidate(job: Any, sample: PilotSample, settings: dict[str, Any], bounds: tuple[np.ndarray, np.ndarray],
                  rt: Any, folder: Path, device: str | None = None) -> Prediction:
    """Preprocess and render the sample with ``settings``; the predicted full-image PSNR."""
    from ..jobs.pipeline import run_job
    from ..render import Renderer, RenderSettings
    from ..store import open_store

    sub = sample_job(job, sample, settings, bounds, folder)
    for p in (Path(sub.output), Path(sub.workdir)):
        shutil.rmtree(p, ignore_errors=True)
    t0 = time.perf_counter()
    report = run_job(sub, executor="serial", device=device, keep_parts=False)
    pre_s = report.seconds_partition + report.seconds_voxelize
    store = open_store(sub.output)
    rs = RenderSettings(background=sample.background)
    image = Renderer(store, rt).render(sample.camera, rs).image
    pilot_s = time.perf_counter() - t0
    nbytes = int(store.summary()["bytes"])
    shutil.rmtree(sub.output, ignore_errors=True)
    sse = tile_errors(sample, image)
    mse, psnr, se = estimate(sample, sse)
    scale = sample.total_segments / max(len(sample.segments), 1)
    return Prediction(psnr, se, mse, pre_s * scale, pilot_s, nbytes,
                      {"tile_sse": sse.tolist(), "sample_segments": int(len(sample.segments))})


def scratch_folder(near: str | None = None) -> Path:
    """A new scratch folder for the pilot's files (beside ``near``'s folder when given)."""
    parent = Path(near).resolve().parent if near else None
    if parent is not None and not parent.exists():
        parent = None
    return Path(tempfile.mkdtemp(prefix=".avrcl-pilot-", dir=parent))


def warm_up(job: Any, sample: PilotSample, settings: dict[str, Any], bounds: tuple[np.ndarray, np.ndarray],
            rt: Any, folder: Path, device: str | None = None) -> None:
    """Preprocess and render the sample once with ``settings`` at 16^3, untimed, so that the
    first candidate's time does not hold the kernels' first build (as the trade study's
    warm-up; a later candidate with another SH order may still build its own)."""
    run_candidate(job, sample, {**settings, "resolution": 16}, bounds, rt, folder, device)
