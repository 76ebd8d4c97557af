"""The trade study's ground truth: the supersampled tube reference, cached on disk, and
the one fixed view every point and the reference share (:mod:`avrcl.analysis.reference`)."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.camera import Camera
from .tradeoff_grid import LightCase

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
    from ..jobs.pipeline import scene_to_dict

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
    from ..io.imageio import read_image, write_image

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


def fixed_camera(job: Any, width: int, height: int) -> Camera:
    """One camera for every point and the reference: ``avrcl render``'s default view of the
    job's default-resolution grid (:func:`avrcl.reference.default_camera`)."""
    from .reference import default_camera

    return default_camera(load_job_segments(job), width, height, resolution=job.grid.resolution,
                          bounds=job.grid.bounds, block_size=job.grid.block_size)


def footprint_px(job: Any, camera: Camera) -> float:
    """Projected edge (pixels, at the camera's target) of a voxel of the job's level-0 grid."""
    from ..core.grid import Grid
    from .reference import data_bounds

    lo, hi = job.grid.bounds if job.grid.bounds is not None else data_bounds(load_job_segments(job))
    g = Grid.from_bounds(np.asarray(lo, np.float64), np.asarray(hi, np.float64), job.grid.resolution,
                         job.grid.block_size)
    depth = float(np.dot(np.subtract(camera.target, camera.eye), camera.frame()[2]))
    return float(g.h / float(camera.pixel_size(depth)))
