"""The speed-accuracy trade study: knobs against preprocessing time, render time, store size and error.

``avrcl tradeoff INPUT --scene spirals -o DIR`` runs the whole pipeline (``avrcl
preprocess`` as a function, then one render) for every point of a grid of settings, under
a headlight and under a world-fixed light, and compares each image with the supersampled
opaque-tube reference of the same view (:mod:`avrcl.analysis.reference`, cached: it does not
depend on the knobs). It writes

* ``DIR/tradeoff.csv`` and ``DIR/tradeoff.md``: one row per (light case, setting);
* ``DIR/tradeoff.png``: error against preprocess + render time and against store bytes,
  per light case, the Pareto fronts drawn and the recommended point starred;
* ``DIR/images/``: every image as PNG (and EXR), ``DIR/sidebyside-CASE.png``: reference,
  defaults, recommended and difference; ``DIR/tradeoff.json``: everything, for scripts.

The grid (:func:`avrcl.analysis.tradeoff_grid.default_grid`) moves one knob at a time around the default (SH order,
octahedron subdivisions, truncation tolerance, stored precision, voxel resolution,
specular table size, per-block vs per-voxel evaluation, float32 vs float64 kernels,
sampled vs Funk-Hecke accumulation) and adds a few combined points. A point that cannot
change a case's result is not run there (subdivisions and the specular table under the
Funk-Hecke path, Funk-Hecke under a world light).

Times are wall seconds on the machine that runs the study (``preprocess_s``: partition
and voxelize, as ``avrcl preprocess`` reports them; ``render_ms``: evaluation plus ray
casting of a second, warm frame; the store's load time is kept apart in ``load_ms``).
Error: every row has the metrics of :func:`avrcl.analysis.compare.compare_images` at full
resolution and after a Gaussian blur of sigma = the projected voxel edge of the *base*
grid (the default resolution), one sigma for every point so that a coarser grid is not
flattered by a wider blur. The fronts use ``rmse_blur`` (lighting and opacity
calibration) unless ``error=`` says otherwise.

Pareto fronts and the recommended point: :mod:`avrcl.analysis.fronts`.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from ..core.camera import Camera
from ..core.errors import SceneError
from .fronts import ERROR_COLUMNS, mark_fronts, recommend
from .tradeoff_grid import (
    HEADLIGHT,
    WORLD,
    LightCase,
    Setting,
    build_job,
    default_grid,
    effective_key,
    job_dict,
)
from .tradeoff_reference import (
    ReferenceFn,
    ReferenceRequest,
    cached_reference,
    fixed_camera,
    footprint_px,
    supersampled_reference,
)
from .tradeoff_report import write_outputs, write_side_by_side
from .tradeoff_result import Row, StudyResult

Progress = Callable[[str], None]


def run_point(input_path: str, work: Path, preset: str | None, case: LightCase, setting: Setting,
              camera: Camera, reference: np.ndarray, *, base: dict[str, Any] | None = None,
              workers: int | None = None, device: str | None = None, store_cache: dict[str, Any] | None = None,
              keep_store: bool = False, image_dir: Path | None = None,
              images: dict[tuple[str, str], np.ndarray] | None = None, blur_sigma: float | None = None) -> Row | None:
    """Preprocess (or reuse a store whose preprocessing is the same), render, compare.

    ``blur_sigma``: pixels, for the blurred metrics; None: this point's own voxel footprint.
    """
    from ..io.imageio import write_image
    from ..jobs.pipeline import run_job
    from ..ocl import get_runtime
    from ..render import Renderer, RenderSettings
    from ..store import open_store
    from ..voxelize.voxelizer import resolve_method
    from .compare import compare_images

    slug = _slug(f"{case.name}-{setting.name}")
    out = work / f"{slug}.avr"
    job = build_job(job_dict(input_path, str(out), preset, case, setting, base, workers))
    if effective_key(job, setting) is None:
        return None
    pre_key = effective_key(job, Setting.make("", ""))  # the same without the render knobs
    store_cache = store_cache if store_cache is not None else {}
    if pre_key in store_cache:  # render-only knob: the very same store
        store_path, pre_s = store_cache[pre_key]
    else:
        for p in (Path(job.output), Path(job.workdir)):
            shutil.rmtree(p, ignore_errors=True)
        report = run_job(job, device=device)
        pre_s = report.seconds_partition + report.seconds_voxelize
        shutil.rmtree(job.workdir, ignore_errors=True)
        store_path = job.output
        store_cache[pre_key] = (store_path, pre_s)
    store = open_store(store_path)
    summary = store.summary()
    settings = RenderSettings(**dict(setting.render))
    renderer = Renderer(store, get_runtime(device))
    first = renderer.render(camera, settings)
    # A second, warm frame: what an interactive session pays per view.
    ev_ms, _ = renderer.evaluate(camera, settings)
    img, rc_ms, _ = renderer.raycast(camera, settings)
    h = store.grid(first.level).h
    depth = float(np.dot(np.subtract(camera.target, camera.eye), camera.frame()[2]))
    sigma = h / float(camera.pixel_size(depth)) if blur_sigma is None else float(blur_sigma)
    bg = tuple(settings.background[:3])
    c = compare_images(reference, img, background=bg, sigma_px=sigma)  # type: ignore[arg-type]
    image = ""
    if image_dir is not None:
        image_dir.mkdir(parents=True, exist_ok=True)
        image = str(image_dir / f"{slug}.png")
        first.store_path = str(Path(store_path).resolve())
        write_image(image, img, {**first.metadata(), "voxel_size": h})
        write_image(image[:-4] + ".exr", img, {**first.metadata(), "voxel_size": h})  # exact, for re-analysis
    scene = job.scene
    row = Row(
        case=case.name, name=setting.name, knob=setting.knob, method=resolve_method(scene),
        order=scene.sh.order, subdivisions=scene.sh.subdivisions, tolerance=scene.sh.tolerance,
        precision=scene.precision, kernel_dtype=scene.kernel_dtype, resolution=job.grid.resolution,
        specular_table_size=scene.specular_table_size, evaluation=settings.evaluation,
        preprocess_s=pre_s, render_ms=ev_ms + rc_ms, load_ms=first.timings["load_ms"],
        store_bytes=int(summary["bytes"]),
        coeffs_per_voxel=float(summary["coeffs"]) / max(int(summary["voxels"]), 1),
        rmse=c.full.rmse, psnr=c.full.psnr, ssim=c.full.ssim,
        rmse_blur=c.blurred.rmse if c.blurred else math.nan, psnr_blur=c.blurred.psnr if c.blurred else math.nan,
        ssim_blur=c.blurred.ssim if c.blurred else math.nan, sigma_px=sigma, image=image,
    )
    if images is not None:
        images[(case.name, setting.name)] = img
    del renderer
    return row


def _slug(text: str) -> str:
    return "".join(ch if ch.isalnum() else "-" for ch in text.lower()).strip("-").replace("--", "-")


def run_study(input_path: str, out_dir: str | os.PathLike[str], *, preset: str | None = None,
              cases: Sequence[LightCase] = (HEADLIGHT, WORLD), grid: Sequence[Setting] | None = None,
              width: int = 512, height: int = 512, supersample: int = 10,
              reference_fn: ReferenceFn = supersampled_reference, base: dict[str, Any] | None = None,
              workers: int | None = None, device: str | None = None, error: str = "rmse_blur", slack: float = 0.05,
              keep_stores: bool = False, progress: Progress | None = None) -> StudyResult:
    """Run every (case, setting), compare with the cached reference, mark fronts, write the outputs."""
    if error not in ERROR_COLUMNS:
        raise SceneError(f"error must be one of {ERROR_COLUMNS}, got {error!r}")
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    out = Path(out_dir)
    work = out / "work"
    images = out / "images"
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(exist_ok=True)
    grid = list(grid if grid is not None else default_grid())
    base_job = build_job(job_dict(input_path, str(work / "ref.avr"), preset, cases[0], Setting.make("", ""), base, workers))
    camera = fixed_camera(base_job, width, height)
    sigma = footprint_px(base_job, camera)
    rows: list[Row] = []
    references: dict[str, dict[str, Any]] = {}
    pixels: dict[tuple[str, str], np.ndarray] = {}
    ref_pixels: dict[str, np.ndarray] = {}
    from ..io.imageio import write_image
    from ..render import RenderSettings

    bg = RenderSettings().background
    for case in cases:
        ref_job = build_job(job_dict(input_path, str(work / "ref.avr"), preset, case, grid[0], base, workers))
        req = ReferenceRequest(str(input_path), ref_job, camera, bg, supersample)
        ref, ref_s, hit = cached_reference(out / "references", req, case, reference_fn)
        ref_pixels[case.name] = ref
        images.mkdir(exist_ok=True)
        write_image(images / f"reference-{case.name}.png", ref)
        references[case.name] = {"seconds": ref_s, "cached": hit, "supersample": supersample}
        say(f"[{time.perf_counter() - t0:6.1f} s] {case.name}: reference {supersample}x{supersample} "
            f"{'from cache' if hit else f'made in {ref_s:.1f} s'}")
        seen: dict[str, Row | None] = {}
        stores: dict[str, Any] = {}
        warm_up(input_path, work, preset, case, base, workers, device)
        for setting in grid:
            job = build_job(job_dict(input_path, str(work / "x.avr"), preset, case, setting, base, workers))
            key = effective_key(job, setting)
            if key is None or key in seen:
                twin = seen.get(key) if key is not None else None
                say(f"[{time.perf_counter() - t0:6.1f} s] {case.name}: {setting.name}: "
                    f"{'not applicable' if key is None else f'the same as {twin.name if twin else None}'}, skipped")
                if twin is not None:  # same result: the row is repeated under this name
                    rows.append(replace(twin, name=setting.name, knob=setting.knob))
                continue
            seen[key] = None
            row = run_point(input_path, work, preset, case, setting, camera, ref, base=base, workers=workers,
                            device=device, store_cache=stores, image_dir=images, images=pixels, blur_sigma=sigma)
            if row is None:
                continue
            seen[key] = row
            rows.append(row)
            say(f"[{time.perf_counter() - t0:6.1f} s] {case.name}: {setting.name}: pre {row.preprocess_s:.1f} s, "
                f"render {row.render_ms:.0f} ms, {row.store_bytes / 1e6:.1f} MB, RMSE {row.rmse:.5f}, "
                f"PSNR {row.psnr:.2f} dB, SSIM {row.ssim:.4f} (blurred {row.psnr_blur:.2f} dB, {row.ssim_blur:.4f})")
        if not keep_stores:
            for store_path, _ in stores.values():
                shutil.rmtree(store_path, ignore_errors=True)
    mark_fronts(rows, error)
    name = recommend(rows, error, slack, resolution=base_job.grid.resolution)
    result = StudyResult(rows, name, references, time.perf_counter() - t0, error, slack, camera)
    result.outputs = write_outputs(out, result)
    for case in cases:
        p = out / f"sidebyside-{case.name}.png"
        if write_side_by_side(p, case.name, rows, ref_pixels[case.name], pixels, supersample):
            result.outputs[f"sidebyside_{case.name}"] = str(p)
    if not keep_stores:
        shutil.rmtree(work, ignore_errors=True)
    say(f"[{result.seconds:6.1f} s] done; recommended: {name}")
    return result


def reanalyse(out_dir: str | os.PathLike[str], error: str = "rmse_blur", slack: float = 0.05,
              resolution: int | None = 256) -> StudyResult:
    """Fronts, recommendation and outputs again from a finished study's ``tradeoff.json`` and images."""
    from ..io.imageio import read_image

    out = Path(out_dir)
    d = json.loads((out / "tradeoff.json").read_text())
    fields = set(Row.__dataclass_fields__)
    rows = [Row(**{k: v for k, v in r.items() if k in fields}) for r in d["rows"]]
    mark_fronts(rows, error)
    name = recommend(rows, error, slack, resolution=resolution)
    result = StudyResult(rows, name, d["references"], float(d["seconds"]), error, slack,
                         Camera.from_dict(d["camera"]))
    result.outputs = write_outputs(out, result)
    for case in sorted({r.case for r in rows}):
        refs = sorted((out / "references").glob(f"reference-*-{case}-*.exr"))
        pixels = {(r.case, r.name): read_image(r.image[:-4] + ".exr")[0] for r in rows
                  if r.case == case and (r.name == "default" or r.recommended) and r.image}
        if refs:
            p = out / f"sidebyside-{case}.png"
            if write_side_by_side(p, case, rows, read_image(refs[0])[0], pixels,
                                  int(d["references"][case]["supersample"])):
                result.outputs[f"sidebyside_{case}"] = str(p)
    return result


def warm_up(input_path: str, work: Path, preset: str | None, case: LightCase, base: dict[str, Any] | None,
            workers: int | None, device: str | None) -> None:
    """Preprocess the defaults once at 16^3, untimed, so no point pays for a cold kernel cache."""
    from ..jobs.pipeline import run_job

    d = job_dict(input_path, str(work / "warm-up.avr"), preset, case, Setting.make("", ""), base, workers)
    d["grid"]["resolution"] = 16
    job = build_job(d)
    for p in (Path(job.output), Path(job.workdir)):
        shutil.rmtree(p, ignore_errors=True)
    run_job(job, device=device)
    for p in (Path(job.output), Path(job.workdir)):
        shutil.rmtree(p, ignore_errors=True)
