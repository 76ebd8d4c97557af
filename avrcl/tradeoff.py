"""The speed-accuracy trade study: knobs against preprocessing time, render time, store size and error.

``avrcl tradeoff INPUT --scene spirals -o DIR`` runs the whole pipeline (``avrcl
preprocess`` as a function, then one render) for every point of a grid of settings, under
a headlight and under a world-fixed light, and compares each image with the supersampled
opaque-tube reference of the same view (:mod:`avrcl.reference`, cached: it does not
depend on the knobs). It writes

* ``DIR/tradeoff.csv`` and ``DIR/tradeoff.md``: one row per (light case, setting);
* ``DIR/tradeoff.png``: error against preprocess + render time and against store bytes,
  per light case, the Pareto fronts drawn and the recommended point starred;
* ``DIR/images/``: every image as PNG (and EXR), ``DIR/sidebyside-CASE.png``: reference,
  defaults, recommended and difference; ``DIR/tradeoff.json``: everything, for scripts.

The grid (:func:`default_grid`) moves one knob at a time around the default (SH order,
octahedron subdivisions, truncation tolerance, stored precision, voxel resolution,
specular table size, per-block vs per-voxel evaluation, float32 vs float64 kernels,
sampled vs Funk-Hecke accumulation) and adds a few combined points. A point that cannot
change a case's result is not run there (subdivisions and the specular table under the
Funk-Hecke path, Funk-Hecke under a world light).

Times are wall seconds on the machine that runs the study (``preprocess_s``: partition
and voxelize, as ``avrcl preprocess`` reports them; ``render_ms``: evaluation plus ray
casting of a second, warm frame; the store's load time is kept apart in ``load_ms``).
Error: every row has the metrics of :func:`avrcl.compare.compare_images` at full
resolution and after a Gaussian blur of sigma = the projected voxel edge of the *base*
grid (the default resolution), one sigma for every point so that a coarser grid is not
flattered by a wider blur. The fronts use ``rmse_blur`` (lighting and opacity
calibration) unless ``error=`` says otherwise.

Pareto front: a point is on the front of (cost, error) when no other point of the same
case has cost <= and error <= with one of them strictly smaller. The recommended point
(:func:`recommend`) is, among the settings on a front in every case, the cheapest in
total preprocess + render time over the cases whose blurred *and* full-resolution RMSE
are, in every case, within ``slack`` (5 %) of the smallest in that case.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .camera import Camera
from .errors import SceneError

log = logging.getLogger(__name__)

Progress = Callable[[str], None]

#: Error columns the front and the recommendation may use.
ERROR_COLUMNS = ("rmse", "rmse_blur", "dssim", "dssim_blur")


# ------------------------------------------------------------------------------ cases


@dataclass(frozen=True)
class LightCase:
    """A named set of lights in job-file form (``[[scene.lights]]`` tables)."""

    name: str
    lights: tuple[dict[str, Any], ...]


AMBIENT = {"kind": "ambient", "color": [0.3, 0.3, 0.3]}
#: Headlight plus ambient: the spirals preset's own lights (Funk-Hecke path under "auto").
HEADLIGHT = LightCase("headlight", (AMBIENT, {"kind": "directional", "frame": "eye", "direction": [0, 0, 1]}))
#: A light fixed in the world, above and in front of the default view (sampled path).
WORLD = LightCase("world", (AMBIENT, {"kind": "directional", "frame": "world", "direction": [0.3, -0.5, 0.8]}))
CASES = {c.name: c for c in (HEADLIGHT, WORLD)}


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class Setting:
    """One point of the grid: changes from the defaults, by job-file section.

    ``sh``, ``grid``, ``scene``: keys of the job file's ``[sh]``, ``[grid]``, ``[scene]``
    tables; ``render``: :class:`avrcl.render.RenderSettings` fields. ``knob`` names what
    was moved (``"default"`` for the defaults, ``"combined"`` for several at once).
    """

    name: str
    knob: str
    sh: tuple[tuple[str, Any], ...] = ()
    grid: tuple[tuple[str, Any], ...] = ()
    scene: tuple[tuple[str, Any], ...] = ()
    render: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def make(cls, name: str, knob: str, *, sh: dict[str, Any] | None = None, grid: dict[str, Any] | None = None,
             scene: dict[str, Any] | None = None, render: dict[str, Any] | None = None) -> Setting:
        def t(d: dict[str, Any] | None) -> tuple[tuple[str, Any], ...]:
            return tuple(sorted((d or {}).items()))

        return cls(name, knob, t(sh), t(grid), t(scene), t(render))

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "knob": self.knob, "sh": dict(self.sh), "grid": dict(self.grid),
                "scene": dict(self.scene), "render": dict(self.render)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Setting:
        return cls.make(str(d["name"]), str(d.get("knob", "custom")), sh=d.get("sh"), grid=d.get("grid"),
                        scene=d.get("scene"), render=d.get("render"))


def default_grid() -> list[Setting]:
    """One knob at a time around the defaults, then a few combined points."""
    S = Setting.make
    pts = [S("default", "default")]
    pts += [S(f"order {v}", "order", sh={"order": v}) for v in (4, 8, 12)]
    pts += [S(f"subdivisions {v}", "subdivisions", sh={"subdivisions": v}) for v in (3, 4)]
    pts += [S(f"tolerance {v:g}", "tolerance", sh={"tolerance": v}) for v in (1e-2, 3e-3, 3e-4, 1e-4)]
    pts += [S("float32 values", "precision", scene={"precision": "float32"})]
    pts += [S(f"resolution {v}", "resolution", grid={"resolution": v}) for v in (128, 384)]
    pts += [S(f"specular table {v}", "specular_table_size", scene={"specular_table_size": v}) for v in (64, 4096)]
    pts += [S("per-voxel evaluation", "evaluation", render={"evaluation": "voxel"})]
    pts += [S("float64 kernels", "kernel_dtype", scene={"kernel_dtype": "float64"})]
    pts += [S("sampled (headlight)", "method", sh={"method": "sampled"})]
    pts += [
        # the previous default (order 8, k 3, float32 values), and neighbours of the current one
        S("order 8, k 3, float32", "combined", sh={"order": 8, "subdivisions": 3}, scene={"precision": "float32"}),
        S("tol 3e-3", "combined", sh={"tolerance": 3e-3}),
        S("order 8, k 3, tol 3e-3", "combined", sh={"order": 8, "subdivisions": 3, "tolerance": 3e-3}),
        S("res 192", "combined", grid={"resolution": 192}),
    ]
    return pts


def tiny_grid() -> list[Setting]:
    """A handful of points for tests and smoke runs."""
    S = Setting.make
    return [S("default", "default"), S("order 4", "order", sh={"order": 4}),
            S("tolerance 1e-2", "tolerance", sh={"tolerance": 1e-2}),
            S("per-voxel evaluation", "evaluation", render={"evaluation": "voxel"})]


# ------------------------------------------------------------------------ job building


def job_dict(input_path: str, output: str, preset: str | None, case: LightCase, setting: Setting,
             base: dict[str, Any] | None = None, workers: int | None = None) -> dict[str, Any]:
    """The job-file table for one (case, setting): ``base`` sections, then the setting's changes."""
    base = base or {}
    d: dict[str, Any] = {
        "job": {"output": output, "name": Path(output).stem},
        "inputs": [{"path": str(input_path), **base.get("input", {})}],  # "input": e.g. the radius
        "grid": {**base.get("grid", {}), **dict(setting.grid)},
        "scene": {**base.get("scene", {}), "lights": [dict(lt) for lt in case.lights], **dict(setting.scene)},
        "sh": {**base.get("sh", {}), **dict(setting.sh)},
        "resources": {**base.get("resources", {})},
    }
    if preset:
        d["scene"]["preset"] = preset
    if workers is not None:
        d["resources"]["workers"] = workers
    return d


def _job(d: dict[str, Any]) -> Any:
    from .jobfile import job_from_dict

    return job_from_dict(d, ".")


def effective_key(job: Any, setting: Setting) -> str | None:
    """What decides the result of a (job, render settings) pair; None when it cannot run.

    The Funk-Hecke path reads neither the view samples nor the specular table, so those
    knobs are dropped from its key (a point equal to another is not run twice).
    """
    from .pipeline import resolve_method
    from .sh import n_coeffs

    scene = job.scene
    try:
        method = resolve_method(scene)
    except SceneError:
        return None
    sh = asdict(scene.sh)
    sh["method"] = method
    spec: Any = scene.specular_table_size
    if method == "funk-hecke":
        sh.pop("subdivisions")
        spec = None
    else:
        from .scene import features

        n_samples = 8 * 4 ** scene.sh.subdivisions // (2 if features(scene).colour_even else 1)
        fitted = (scene.sh.order + 1) * (scene.sh.order + 2) // 2 if features(scene).colour_even else n_coeffs(scene.sh.order)
        if fitted > n_samples:  # refused by the voxelizer: underdetermined fit
            return None
    key = {"sh": sh, "grid": [job.grid.resolution, job.grid.block_size], "precision": scene.precision,
           "kernel_dtype": scene.kernel_dtype, "specular": spec, "render": dict(setting.render)}
    return json.dumps(key, sort_keys=True, default=str)


# ----------------------------------------------------------------------------- reference


@dataclass(frozen=True)
class ReferenceRequest:
    """What a reference image needs: the segments, the job (scene, lights), the view."""

    input_path: str
    job: Any  # JobSpec
    camera: Camera
    background: tuple[float, float, float, float]
    supersample: int


ReferenceFn = Callable[[ReferenceRequest], np.ndarray]


def load_job_segments(job: Any) -> np.ndarray:
    """Every segment of a job's inputs, typed as ``avrcl preprocess`` types them."""
    from .reference import load_segments

    return load_segments(job.input_specs())


def supersampled_reference(req: ReferenceRequest) -> np.ndarray:
    """The supersampled opaque-cylinder ground truth (premultiplied RGBA (H, W, 4)), :mod:`avrcl.reference`."""
    from .reference import render_tubes

    return render_tubes(load_job_segments(req.job), req.job.scene, req.camera, req.supersample,
                        req.background).image


def _file_fingerprint(path: str) -> str:
    st = os.stat(path)
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        h.update(f.read(1 << 20))  # the header and the first MiB, plus size and mtime
    return f"{h.hexdigest()}-{st.st_size}-{int(st.st_mtime)}"


def reference_key(req: ReferenceRequest, case: LightCase, extra: str = "") -> str:
    """Cache key of a reference image: input, lights, materials, view, supersampling."""
    from .pipeline import scene_to_dict

    scene = scene_to_dict(req.job.scene)
    for k in ("sh", "precision", "kernel_dtype", "specular_table_size"):
        scene.pop(k, None)  # the knobs: the reference does not depend on them
    d = {"input": _file_fingerprint(req.input_path), "case": case.name, "scene": scene,
         "camera": req.camera.to_dict(), "background": list(req.background), "supersample": req.supersample,
         "extra": extra}
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def cached_reference(cache_dir: Path, req: ReferenceRequest, case: LightCase, reference_fn: ReferenceFn,
                     label: str = "") -> tuple[np.ndarray, float, bool]:
    """The reference image from ``cache_dir`` or made now: (pixels, seconds, was_cached)."""
    from .io.imageio import read_image, write_image

    cache_dir.mkdir(parents=True, exist_ok=True)
    path = cache_dir / (f"reference-{label or Path(req.input_path).stem}-{case.name}-{req.supersample}x-"
                        f"{req.camera.width}x{req.camera.height}-{reference_key(req, case)}.exr")
    if path.exists():
        px, meta = read_image(path)
        return px, float(meta.get("seconds", 0.0)), True
    t0 = time.perf_counter()
    px = reference_fn(req)
    dt = time.perf_counter() - t0
    write_image(path, px, {"camera": req.camera.to_dict(), "supersample": req.supersample, "seconds": dt,
                           "case": case.name, "input": req.input_path,
                           "settings": {"background": list(req.background)}})
    return np.asarray(px, dtype=np.float32), dt, False


# ----------------------------------------------------------------------------- one point


@dataclass
class Row:
    """One (case, setting) result; times in seconds / milliseconds, sizes in bytes."""

    case: str
    name: str
    knob: str
    method: str
    order: int
    subdivisions: int
    tolerance: float
    precision: str
    kernel_dtype: str
    resolution: int
    specular_table_size: int
    evaluation: str
    preprocess_s: float
    render_ms: float
    load_ms: float
    store_bytes: int
    coeffs_per_voxel: float
    rmse: float
    psnr: float
    ssim: float
    rmse_blur: float
    psnr_blur: float
    ssim_blur: float
    sigma_px: float
    image: str = ""
    front_time: bool = False
    front_bytes: bool = False
    recommended: bool = False

    @property
    def cost_s(self) -> float:
        """Preprocess plus one render, seconds."""
        return self.preprocess_s + self.render_ms / 1000.0

    @property
    def dssim(self) -> float:
        return 1.0 - self.ssim

    @property
    def dssim_blur(self) -> float:
        return 1.0 - self.ssim_blur

    def error(self, column: str) -> float:
        return float(getattr(self, column))


def fixed_camera(job: Any, width: int, height: int) -> Camera:
    """One camera for every point and the reference: ``avrcl render``'s default view of the
    job's default-resolution grid (:func:`avrcl.reference.default_camera`)."""
    from .reference import default_camera

    return default_camera(load_job_segments(job), width, height, resolution=job.grid.resolution,
                          bounds=job.grid.bounds, block_size=job.grid.block_size)


def footprint_px(job: Any, camera: Camera) -> float:
    """Projected edge (pixels, at the camera's target) of a voxel of the job's level-0 grid."""
    from .grid import Grid
    from .reference import data_bounds

    lo, hi = job.grid.bounds if job.grid.bounds is not None else data_bounds(load_job_segments(job))
    g = Grid.from_bounds(np.asarray(lo, np.float64), np.asarray(hi, np.float64), job.grid.resolution,
                         job.grid.block_size)
    depth = float(np.dot(np.subtract(camera.target, camera.eye), camera.frame()[2]))
    return float(g.h / float(camera.pixel_size(depth)))


def run_point(input_path: str, work: Path, preset: str | None, case: LightCase, setting: Setting,
              camera: Camera, reference: np.ndarray, *, base: dict[str, Any] | None = None,
              workers: int | None = None, device: str | None = None, store_cache: dict[str, Any] | None = None,
              keep_store: bool = False, image_dir: Path | None = None,
              images: dict[tuple[str, str], np.ndarray] | None = None, blur_sigma: float | None = None) -> Row | None:
    """Preprocess (or reuse a store whose preprocessing is the same), render, compare.

    ``blur_sigma``: pixels, for the blurred metrics; None: this point's own voxel footprint.
    """
    from .compare import compare_images
    from .io.imageio import write_image
    from .ocl import get_runtime
    from .pipeline import resolve_method, run_job
    from .render import Renderer, RenderSettings
    from .store import open_store

    slug = _slug(f"{case.name}-{setting.name}")
    out = work / f"{slug}.avr"
    job = _job(job_dict(input_path, str(out), preset, case, setting, base, workers))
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


# ------------------------------------------------------------------------------ outputs

CSV_COLUMNS = [f for f in Row.__dataclass_fields__]


def write_csv(path: Path, rows: list[Row]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS + ["cost_s"])
        for r in rows:
            w.writerow([getattr(r, k) for k in CSV_COLUMNS] + [r.cost_s])


def markdown_table(rows: list[Row], case: str) -> str:
    """A Markdown table of one case's rows; front points marked T (time) and B (bytes), recommended **bold**."""
    head = ("| setting | method | pre s | render ms | store MB | coef/vox | RMSE | PSNR dB | SSIM "
            "| RMSE blur | PSNR blur | SSIM blur | front |\n"
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    lines = [head]
    for r in (r for r in rows if r.case == case):
        name = f"**{r.name}**" if r.recommended else r.name
        front = ("T" if r.front_time else "") + ("B" if r.front_bytes else "")
        lines.append(f"| {name} | {r.method} | {r.preprocess_s:.1f} | {r.render_ms:.0f} | {r.store_bytes / 1e6:.1f} "
                     f"| {r.coeffs_per_voxel:.1f} | {r.rmse:.5f} | {r.psnr:.2f} | {r.ssim:.4f} | {r.rmse_blur:.5f} "
                     f"| {r.psnr_blur:.2f} | {r.ssim_blur:.4f} | {front} |")
    return "\n".join(lines)


def plot(path: Path, rows: list[Row], error: str = "rmse_blur") -> None:
    """Error against time and against store bytes, one row of panels per case; fronts drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = sorted({r.case for r in rows})
    fig, axes = plt.subplots(len(cases), 2, figsize=(13, 5.2 * len(cases)), squeeze=False)
    knobs = sorted({r.knob for r in rows})
    colours = {k: plt.get_cmap("tab20")(i % 20) for i, k in enumerate(knobs)}
    for row_axes, case in zip(axes, cases, strict=True):
        mine = [r for r in rows if r.case == case]
        for ax, (xname, xlabel, front_attr) in zip(row_axes, (
                ("cost_s", "preprocess + render time (s)", "front_time"),
                ("store_bytes", "store size (MB)", "front_bytes")), strict=True):
            scale = 1e-6 if xname == "store_bytes" else 1.0
            for r in mine:
                x, y = getattr(r, xname) * scale, r.error(error)
                ax.scatter([x], [y], color=colours[r.knob], s=60 if getattr(r, front_attr) else 25,
                           edgecolors="k" if getattr(r, front_attr) else "none", zorder=3,
                           label=r.knob)
                ax.annotate(r.name, (x, y), textcoords="offset points", xytext=(4, 3), fontsize=6.5)
                if r.recommended:
                    ax.scatter([x], [y], marker="*", s=320, facecolors="none", edgecolors="crimson",
                               linewidths=1.6, zorder=4)
            front = sorted((getattr(r, xname) * scale, r.error(error)) for r in mine if getattr(r, front_attr))
            if front:
                fx, fy = zip(*front, strict=True)
                ax.step(fx, fy, where="post", color="crimson", lw=1.2, alpha=0.7, zorder=2, label="Pareto front")
            ax.set_xscale("log")
            ax.set_xlabel(xlabel)
            ax.set_ylabel(f"{error} vs reference")
            ax.set_title(f"{case}: {error} against {xlabel.split(' (')[0]}")
            ax.grid(True, which="both", alpha=0.3)
            handles, labels = ax.get_legend_handles_labels()
            uniq = dict(zip(labels, handles, strict=True))
            ax.legend(uniq.values(), uniq.keys(), fontsize=7, loc="upper right")
    fig.suptitle("avrcl trade study (star: recommended; ringed: on the front)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def side_by_side(path: Path, panels: Sequence[tuple[str, np.ndarray]], background: Sequence[float] = (0, 0, 0),
                 ) -> None:
    """A row of images (premultiplied RGBA float, or uint8 RGBA already display-ready) with titles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .compare import composite
    from .io.imageio import srgb_encode

    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.5), squeeze=False)
    for ax, (title, px) in zip(axes[0], panels, strict=True):
        if px.dtype == np.uint8:
            shown = px
        else:
            shown = srgb_encode(np.clip(composite(px, tuple(background)), 0, 1))  # type: ignore[arg-type]
        ax.imshow(shown, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------- the study


@dataclass
class StudyResult:
    rows: list[Row]
    recommended: str | None
    references: dict[str, dict[str, Any]]
    seconds: float
    error: str
    slack: float
    camera: Camera
    outputs: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"rows": [{**asdict(r), "cost_s": r.cost_s} for r in self.rows], "recommended": self.recommended,
                "references": self.references, "seconds": self.seconds, "error": self.error, "slack": self.slack,
                "camera": self.camera.to_dict(), "outputs": self.outputs}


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
    base_job = _job(job_dict(input_path, str(work / "ref.avr"), preset, cases[0], Setting.make("", ""), base, workers))
    camera = fixed_camera(base_job, width, height)
    sigma = footprint_px(base_job, camera)
    rows: list[Row] = []
    references: dict[str, dict[str, Any]] = {}
    pixels: dict[tuple[str, str], np.ndarray] = {}
    ref_pixels: dict[str, np.ndarray] = {}
    from .io.imageio import write_image
    from .render import RenderSettings

    bg = RenderSettings().background
    for case in cases:
        ref_job = _job(job_dict(input_path, str(work / "ref.avr"), preset, case, grid[0], base, workers))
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
            job = _job(job_dict(input_path, str(work / "x.avr"), preset, case, setting, base, workers))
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
    from .io.imageio import read_image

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
    from .pipeline import run_job

    d = job_dict(input_path, str(work / "warm-up.avr"), preset, case, Setting.make("", ""), base, workers)
    d["grid"]["resolution"] = 16
    job = _job(d)
    for p in (Path(job.output), Path(job.workdir)):
        shutil.rmtree(p, ignore_errors=True)
    run_job(job, device=device)
    for p in (Path(job.output), Path(job.workdir)):
        shutil.rmtree(p, ignore_errors=True)


def write_side_by_side(path: Path, case: str, rows: list[Row], reference: np.ndarray,
                       pixels: dict[tuple[str, str], np.ndarray], supersample: int) -> bool:
    """Reference | defaults | recommended | difference (recommended - reference) of one case."""
    from .compare import difference_image

    by = {r.name: r for r in rows if r.case == case}
    rec = next((r for r in by.values() if r.recommended), None)
    panels: list[tuple[str, np.ndarray]] = [(f"reference, {supersample}x{supersample} supersampled tubes", reference)]
    if "default" in by and (case, "default") in pixels:
        d = by["default"]
        panels.append((f"AVR defaults: PSNR {d.psnr:.2f} dB, SSIM {d.ssim:.3f}", pixels[(case, "default")]))
    if rec is not None and rec.name != "default" and (case, rec.name) in pixels:
        panels.append((f"AVR {rec.name}: PSNR {rec.psnr:.2f} dB, SSIM {rec.ssim:.3f}", pixels[(case, rec.name)]))
    chosen = rec if rec is not None else by.get("default")
    if chosen is None or (case, chosen.name) not in pixels:
        return False
    diff, scale = difference_image(reference, pixels[(case, chosen.name)])
    panels.append((f"{chosen.name} - reference (luminance, +-{scale:.3f})", diff))
    side_by_side(path, panels)
    return True


def write_outputs(out: Path, result: StudyResult) -> dict[str, str]:
    """CSV, Markdown, JSON and the plot of a study; returns their paths."""
    paths = {"csv": out / "tradeoff.csv", "markdown": out / "tradeoff.md", "json": out / "tradeoff.json",
             "plot": out / "tradeoff.png"}
    write_csv(paths["csv"], result.rows)
    md = [f"# Trade study ({result.seconds:.0f} s, error = {result.error}, recommended: {result.recommended})", ""]
    for case in sorted({r.case for r in result.rows}):
        md += [f"## {case}", "", markdown_table(result.rows, case), ""]
    paths["markdown"].write_text("\n".join(md))
    result.outputs = {k: str(v) for k, v in paths.items()}
    paths["json"].write_text(json.dumps(result.to_dict(), indent=1, default=json_default, allow_nan=True))
    if result.rows:
        plot(paths["plot"], result.rows, result.error)
    return {k: str(v) for k, v in paths.items()}


def json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


# ------------------------------------------------------------------------------ Figure 4


def box_downsample(img: np.ndarray, factor: int) -> np.ndarray:
    """Average ``factor`` x ``factor`` pixel blocks (H*f, W*f, C) -> (H, W, C), float64.

    A reference rendered at ``factor`` times the size with N x N subsamples per pixel,
    averaged down, is the N*factor x N*factor stratified supersampling of the small image
    (the subsample grid of the big pixels tiles the small ones exactly).
    """
    h, w, c = img.shape
    if h % factor or w % factor:
        raise SceneError(f"image of {w}x{h} pixels is not a multiple of {factor}")
    return np.asarray(img, np.float64).reshape(h // factor, factor, w // factor, factor, c).mean(axis=(1, 3))


def _densest_window(img: np.ndarray, size: int) -> tuple[int, int]:
    """Top-left (row, col) of the ``size`` x ``size`` window of greatest mean luminance (the
    images are composited over an opaque background, so alpha says nothing)."""
    from scipy.ndimage import uniform_filter

    from .compare import LUMINANCE

    a = uniform_filter(np.asarray(img[..., :3], np.float64) @ LUMINANCE, size=size, mode="constant")
    h, w = a.shape
    half = size // 2
    inner = a[half : h - size + half + 1, half : w - size + half + 1]
    r, c = np.unravel_index(int(np.argmax(inner)), inner.shape)
    return int(r), int(c)


def figure4(inputs: Sequence[str], out_dir: str | os.PathLike[str], *, preset: str | None = "spirals",
            case: LightCase = HEADLIGHT, setting: Setting | None = None, width: int = 512, height: int = 512,
            supersample: int = 10, fine_supersample: int = 16, fine_factor: int = 2, crop: int = 96,
            base: dict[str, Any] | None = None, workers: int | None = None, device: str | None = None,
            reference_fn: ReferenceFn = supersampled_reference, progress: Progress | None = None,
            ) -> dict[str, Any]:
    """The paper's Figure 4: AVR against the 10x10 supersampled tubes, per input (100k, 1M).

    Besides the paper's 10 x 10 reference, a converged one is rendered: ``fine_factor``
    times the image size at ``fine_supersample`` per axis, averaged down
    (:func:`box_downsample`; 32 x 32 by default). The distance of the 10 x 10 reference
    from the converged one says whether supersampling itself breaks down; AVR is compared
    with both. Writes ``DIR/figure4.png`` (rows: AVR, 10 x 10, converged; columns per
    input: whole image and the densest ``crop``-pixel window) and ``DIR/figure4.json``.
    """
    from .compare import compare_images
    from .render import RenderSettings

    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    setting = setting or Setting.make("default", "default")
    bg = RenderSettings().background
    results: list[dict[str, Any]] = []
    panels: list[tuple[str, dict[str, np.ndarray]]] = []
    for path in inputs:
        stem = Path(path).stem
        work = out / "work" / stem
        work.mkdir(parents=True, exist_ok=True)
        job = _job(job_dict(path, str(work / "ref.avr"), preset, case, setting, base, workers))
        n = int(len(load_job_segments(job)))
        camera = fixed_camera(job, width, height)
        ref, ref_s, _ = cached_reference(out / "references", ReferenceRequest(path, job, camera, bg, supersample),
                                         case, reference_fn)
        fine_req = ReferenceRequest(path, job, camera.with_(width=width * fine_factor, height=height * fine_factor),
                                    bg, fine_supersample)
        fine, fine_s, _ = cached_reference(out / "references", fine_req, case, reference_fn)
        conv = box_downsample(fine, fine_factor).astype(np.float32)
        say(f"[{time.perf_counter() - t0:6.1f} s] {stem}: {n} segments; references {supersample}x in {ref_s:.1f} s, "
            f"{fine_supersample * fine_factor}x in {fine_s:.1f} s")
        warm_up(path, work, preset, case, base, workers, device)
        pix: dict[tuple[str, str], np.ndarray] = {}
        row = run_point(path, work, preset, case, setting, camera, ref, base=base, workers=workers, device=device,
                        images=pix)
        assert row is not None
        avr = pix[(case.name, setting.name)]
        sigma = row.sigma_px
        cmp = {
            "avr_vs_ref": compare_images(ref, avr, sigma_px=sigma).to_dict(),
            "avr_vs_converged": compare_images(conv, avr, sigma_px=sigma).to_dict(),
            "ref_vs_converged": compare_images(conv, ref, sigma_px=sigma).to_dict(),
        }
        # A coarser reference too, to see how the reference's own error falls with N.
        half = max(1, supersample // 2)
        coarse, _, _ = cached_reference(out / "references", ReferenceRequest(path, job, camera, bg, half), case,
                                        reference_fn)
        cmp["half_ref_vs_converged"] = compare_images(conv, coarse, sigma_px=sigma).to_dict()
        results.append({"input": str(path), "segments": n, "radius": float(np.median(load_job_segments(job)["radius"])),
                        "supersample": supersample, "converged_supersample": fine_supersample * fine_factor,
                        "half_supersample": half, "preprocess_s": row.preprocess_s, "render_ms": row.render_ms,
                        "reference_s": ref_s, "converged_reference_s": fine_s, "sigma_px": sigma, **cmp})
        panels.append((f"{n:,} segments", {"AVR": avr, f"{supersample}x{supersample}": ref,
                                           f"{fine_supersample * fine_factor}x{fine_supersample * fine_factor}": conv}))
        say(f"[{time.perf_counter() - t0:6.1f} s] {stem}: AVR vs {supersample}x: PSNR "
            f"{cmp['avr_vs_ref']['full']['psnr']:.2f} dB; {supersample}x vs converged: PSNR "
            f"{cmp['ref_vs_converged']['full']['psnr']:.2f} dB; AVR vs converged: PSNR "
            f"{cmp['avr_vs_converged']['full']['psnr']:.2f} dB")
        shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(out / "work", ignore_errors=True)
    _figure4_plot(out / "figure4.png", panels, crop)
    doc = {"results": results, "seconds": time.perf_counter() - t0, "case": case.name, "setting": setting.to_dict(),
           "plot": str(out / "figure4.png")}
    (out / "figure4.json").write_text(json.dumps(doc, indent=1, default=json_default))
    return doc


def _figure4_plot(path: Path, panels: list[tuple[str, dict[str, np.ndarray]]], crop: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .compare import composite
    from .io.imageio import srgb_encode

    if not panels:
        return
    kinds = list(panels[0][1])
    fig, axes = plt.subplots(len(kinds), 2 * len(panels), figsize=(3.6 * 2 * len(panels), 3.7 * len(kinds)),
                             squeeze=False)
    for j, (title, imgs) in enumerate(panels):
        last = imgs[kinds[-1]]
        r0, c0 = _densest_window(last, crop)
        for i, kind in enumerate(kinds):
            shown = srgb_encode(np.clip(composite(imgs[kind]), 0, 1))
            ax = axes[i][2 * j]
            ax.imshow(shown, interpolation="nearest")
            ax.add_patch(plt.Rectangle((c0, r0), crop, crop, fill=False, edgecolor="yellow", lw=0.8))
            ax.set_title(f"{title}: {kind}", fontsize=9)
            ax.axis("off")
            ax = axes[i][2 * j + 1]
            ax.imshow(shown[r0 : r0 + crop, c0 : c0 + crop], interpolation="nearest")
            ax.set_title(f"{title}: {kind}, {crop} px crop", fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ------------------------------------------------------------------------ input check


def check_input(input_path: str, preset: str | None, base: dict[str, Any]) -> None:
    """Read the input's first records, so that a bad input (missing, no radius, wrong
    format) fails at once with its reason, before any output folder is made."""
    from collections import Counter

    from .io.readers import read_chunks

    job = _job(job_dict(input_path, "check.avr", preset, HEADLIGHT, Setting.make("", ""), base))
    chunks = read_chunks(job.input_specs()[0], 1024, False, Counter())
    try:
        next(iter(chunks), None)
    finally:
        close = getattr(chunks, "close", None)
        if close is not None:
            close()
