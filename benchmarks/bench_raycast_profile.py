"""Where a 512x512 frame's ray cast goes (issue 18): kernel times of ``raycast.cl`` on the
dark-current stores ``bench_job.py --keep-stores`` left, against what would change them.

For each store: the region is loaded and evaluated once per macro-cell size (``--cells``),
then the ray-cast kernel alone is launched ``--repeats`` times per variant, the variants
alternating within each repeat (so drifts in the machine's load hit all): the default
settings, every cell size (empty-space skipping is exact, so the images must be
identical: their sha256 are recorded), step 1.0 and 0.25 voxel (samples per ray halved
and doubled), ``alpha_stop`` 0.5 (early ray termination sooner), and a camera turned away
from the volume (no ray enters it: the launch's fixed cost). Also recorded: how many of the
region's entries the evaluation left at exactly zero opacity (what an occupancy grid of the
evaluated RGBA volume could skip beyond the store's occupancy), and, over a transparent
background, the fraction of pixels with any opacity and with opacity above ``alpha_stop``
(what early ray termination could stop). Kernel times from PoCL's profiling events.
Writes ``results/raycast_profile.json`` and ``.md``::

    python benchmarks/bench_raycast_profile.py [--sizes 1000000 10000000] [--repeats 8]
    python benchmarks/bench_raycast_profile.py --smoke     # 2000 segments; makes its own store
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import _common as C
import numpy as np


def profile(store: Path, repeats: int, cells: list[int]) -> dict:
    from avrcl.core.camera import Camera
    from avrcl.ocl import get_runtime
    from avrcl.render import Renderer, RenderSettings
    from avrcl.store import open_store

    rt = get_runtime()
    by_cell = {}
    for cs in cells:
        r = Renderer(open_store(store), rt)
        s = RenderSettings(cell_size=cs)
        r.prepare(s)
        cam = r.default_camera(s, 512, 512)
        r.evaluate(cam, s)
        by_cell[cs] = (r, s, cam)
    r, s, cam = by_cell[8 if 8 in by_cell else cells[0]]
    eye = np.asarray(cam.eye, dtype=np.float64)
    away = Camera(tuple(eye), tuple(eye - cam.frame()[2]), width=512, height=512)
    variants = {f"cell_size {cs}": (rr, ss, cc) for cs, (rr, ss, cc) in by_cell.items()}
    variants |= {"step 1.0": (r, RenderSettings(cell_size=s.cell_size, step=1.0), cam),
                 "step 0.25": (r, RenderSettings(cell_size=s.cell_size, step=0.25), cam),
                 "alpha_stop 0.5": (r, RenderSettings(cell_size=s.cell_size, alpha_stop=0.5), cam),
                 "camera turned away": (r, s, away)}
    kms: dict[str, list[float]] = {k: [] for k in variants}
    sha: dict[str, str] = {}
    for _ in range(repeats):
        for k, (rr, ss, cc) in variants.items():
            img, _, ms = rr.raycast(cc, ss)
            kms[k].append(ms)
            sha[k] = hashlib.sha256(img.tobytes()).hexdigest()
    alpha = r.volume()[..., 3]
    img, _, _ = r.raycast(cam, RenderSettings(cell_size=s.cell_size, background=(0.0, 0.0, 0.0, 0.0)))
    a = img[..., 3]
    return {"region_dims": [int(x) for x in r.region.dims], "entries": int(r.region.n_entries),
            "entries_at_zero_opacity": int(r.region.n_entries - np.count_nonzero(alpha > 0)),
            "occupied_cells": {cs: float(rr.region.cells.any(axis=0).mean()) for cs, (rr, _, _) in by_cell.items()},
            "pixels_with_opacity": float((a > 0).mean()), "pixels_over_alpha_stop": float((a > s.alpha_stop).mean()),
            "max_pixel_opacity": float(a.max()),
            "cell_sizes_identical": len({sha[f"cell_size {cs}"] for cs in by_cell}) == 1,
            "raycast_kernel_ms": {k: C.stats(v) for k, v in kms.items()}, "loadavg": C.loadavg()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--cells", type=int, nargs="+", default=[2, 4, 8, 16])
    ap.add_argument("--out-name", default="raycast_profile")
    a = C.parse_args(ap, {"sizes": [2000], "repeats": 1, "cells": [4, 8]})
    from bench_job import one, store_path

    rows, md = [], []
    for n in a.sizes:
        store = Path(store_path(n))
        if C.SMOKE and not store.exists():
            one(n, 1, "1GiB")
        if not store.exists():
            print(f"no store for {n} (run bench_job.py --keep-stores): skipped", file=sys.stderr)
            continue
        entry = {"segments": n, **profile(store, a.repeats, a.cells)}
        rows.append(entry)
        for k, st in entry["raycast_kernel_ms"].items():
            md.append([C.n_label(n), k, f"{st['median']:.1f} ({st['min']:.1f}-{st['max']:.1f})"])
        md.append([C.n_label(n), "entries at zero opacity / pixels with opacity / over alpha_stop",
                   f"{entry['entries_at_zero_opacity']} of {entry['entries']} / {entry['pixels_with_opacity']:.3f} / "
                   f"{entry['pixels_over_alpha_stop']:.3f} (cell sizes identical: {entry['cell_sizes_identical']})"])
    text = C.md_table(["segments", "variant", "ray-cast kernel ms median (min-max)"], md)
    C.write_results(a.out_name, {"machine": C.machine(), "image": [512, 512], "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
