"""Per-block (the paper's shortcut) against per-voxel SH evaluation on the demo scenes.

For each built-in scene, generate N segments, preprocess at the defaults (headlight
preset), and measure :func:`avrcl.render.evaluation_difference` at the default camera
and at a close-up camera (eye at 1.2x the grid's half diagonal), where the view vectors
inside a block differ most. Writes results/evaluation_modes.json and .md.

    python benchmarks/bench_evaluation_modes.py [--segments 300000]
    python benchmarks/bench_evaluation_modes.py --smoke     # 2000 segments, seconds
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
from pathlib import Path

import _common as C
import numpy as np

SCENES = ("spirals", "dark-current", "streamlines")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--segments", type=int, default=300_000)
    ap.add_argument("--resolution", type=int, default=256, help="grid voxels along the longest axis")
    a = C.parse_args(ap, {"segments": 2000, "resolution": 64})
    from avrcl import open_store
    from avrcl.io.generate import generate
    from avrcl.jobs.jobfile import job_from_dict
    from avrcl.jobs.pipeline import run_job
    from avrcl.ocl import get_runtime
    from avrcl.render import Renderer, RenderSettings, evaluation_difference

    mach = C.machine()
    rows, md = [], []
    work = Path(tempfile.mkdtemp(prefix="avrcl-evalmodes-"))
    try:
        for name in SCENES:
            src = work / f"{name}.npy"
            generate(name, a.segments, 1, src)
            job = job_from_dict({"inputs": [{"path": str(src)}], "job": {"output": str(work / f"{name}.avr")},
                                 "scene": {"preset": name}, "grid": {"resolution": a.resolution}}, work)
            run_job(job)
            r = Renderer(open_store(job.output), get_runtime())
            cam = r.default_camera(RenderSettings())
            grid = open_store(job.output).grid(0)
            centre = (grid.lo + grid.hi) / 2
            eye = centre + (np.asarray(cam.eye) - centre) / np.linalg.norm(np.asarray(cam.eye) - centre) * (
                0.6 * np.linalg.norm(grid.hi - grid.lo))
            close = cam.with_(eye=tuple(eye.tolist()), fov_deg=60.0)
            for label, camera in (("default camera", cam), ("close-up, fov 60", close)):
                d = evaluation_difference(r, camera, RenderSettings())
                row = {"scene": name, "camera": label, **dataclasses.asdict(d), "loadavg": C.loadavg()}
                rows.append(row)
                md.append([name, label, d.n_voxels, d.max_angle_deg, d.max_abs_alpha, d.rms_rgba, d.alpha_bound,
                           d.within_bound])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = C.md_table(["scene", "camera", "voxels", "max angle (deg)", "max |d alpha|", "rms |d rgba|",
                       "alpha bound", "within bound"], md)
    C.write_results("evaluation_modes", {"machine": mach, "segments": a.segments, "resolution": a.resolution,
                                         "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
