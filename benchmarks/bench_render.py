"""Render time per 512x512 frame against the segment count (the paper's Figure 9 remade),
AVR against the direct-geometry baseline (VTK lines and tubes, offscreen).

AVR: for each store ``bench_job.py --keep-stores`` left (dark-current, 256^3), open
the store, load the region (``Renderer.prepare``: read, verify, upload), then render
``--frames`` frames from different view directions; evaluation (per-block SH basis
-> RGBA volume) and ray casting (with the image download) are timed apart, wall and
kernel. ``first_frame_ms``: open + load + first frame (kernels built, or fetched
from PoCL's cache).

VTK (9.x, the offscreen render window VTK picks here: EGL on Mesa llvmpipe, see
``vtk_backend``): the same segments as GL lines (vtkPolyDataMapper), and as tubes
(vtkTubeFilter, ``--tube-sides`` sides, no caps) up to ``--tube-max`` segments,
beyond which the tube build is not attempted (time and memory grow linearly; the
cap is reported). ``build_s``: from the .npy to the polydata ready (tubes: the
filter run); ``first_render_s``: the first frame (uploads the geometry);
``frame_ms``: later frames, the camera moved each time, each ending with the pixels
read back (AVR's ray casting includes its image download too). Each VTK case runs in
a child process so its peak RSS is its own. Writes ``results/render.json`` and ``.md``.

    python benchmarks/bench_render.py [--sizes 100000 1000000 10000000] [--frames 5]
    python benchmarks/bench_render.py --smoke     # 2000 segments; makes its own store

Without VTK (or without a working offscreen GL) the VTK cases are left out, with the
reason in the JSON's ``left_out`` and on stderr, and AVR is still measured.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import _common as C
import numpy as np

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")  # no libOSMesa here; EGL works
DIRECTIONS = [(-1.0, -2.0, 1.0), (-1.2, -2.0, 1.0), (-0.8, -2.0, 1.2), (-1.0, -1.8, 0.8), (-1.1, -2.2, 1.1),
              (-0.9, -2.1, 0.9), (-1.0, -2.0, 1.3)]


def avr_case(store: Path, frames: int) -> dict:
    from avrcl.ocl import get_runtime
    from avrcl.render import Renderer, RenderSettings
    from avrcl.store import open_store

    rt = get_runtime()
    t0 = time.perf_counter()
    s = open_store(store)
    open_ms = (time.perf_counter() - t0) * 1e3
    r = Renderer(s, rt)
    settings = RenderSettings()
    t1 = time.perf_counter()
    load_ms = r.prepare(settings)
    first = r.render(r.default_camera(settings, 512, 512, direction=DIRECTIONS[0]), settings)
    first_ms = open_ms + (time.perf_counter() - t1) * 1e3
    keys = ("evaluate_ms", "raycast_ms", "evaluate_kernel_ms", "raycast_kernel_ms")
    got: dict[str, list[float]] = {k: [] for k in (*keys, "frame_ms")}
    for i in range(frames):
        cam = r.default_camera(settings, 512, 512, direction=DIRECTIONS[(i + 1) % len(DIRECTIONS)])
        t = time.perf_counter()
        res = r.render(cam, settings)
        got["frame_ms"].append((time.perf_counter() - t) * 1e3)
        for k in keys:
            got[k].append(res.timings[k])
    return {"open_ms": open_ms, "load_ms": load_ms, "first_frame_ms": first_ms,
            "first_frame_timings": first.timings, "region_dims": list(first.region_dims),
            "entries": int(r.region.n_entries), **{k: C.stats(v) for k, v in got.items()},
            "mean_alpha": float(first.image[..., 3].mean())}


def vtk_backend() -> dict:
    import re

    import vtk

    w = vtk.vtkRenderWindow()
    w.SetOffScreenRendering(1)
    w.SetSize(8, 8)
    w.Render()
    cap = w.ReportCapabilities()
    out = {"vtk": vtk.vtkVersion.GetVTKVersion(), "window_class": type(w).__name__,
           "VTK_DEFAULT_OPENGL_WINDOW": os.environ.get("VTK_DEFAULT_OPENGL_WINDOW")}
    for k in ("OpenGL vendor string", "OpenGL renderer string", "OpenGL version string"):
        m = re.search(k + r":\s*(.*)", cap)
        out[k.replace(" string", "").replace("OpenGL ", "gl_")] = m.group(1).strip() if m else None
    w.Finalize()
    return out


def time_vtk_frames(vtk: Any, data: Any, frames: int) -> tuple[float, list[float], Any]:
    """Render ``data`` offscreen at 512x512 (a fixed orange, the camera reset then turned
    30/20 degrees), then ``frames`` more frames turning 3 degrees each, each read back so
    that it is finished: (first frame s, frame ms list, the render window)."""
    mapper = vtk.vtkPolyDataMapper()
    mapper.SetInputData(data)
    mapper.ScalarVisibilityOff()
    actor = vtk.vtkActor()
    actor.SetMapper(mapper)
    actor.GetProperty().SetColor(0.9, 0.6, 0.3)
    ren = vtk.vtkRenderer()
    ren.AddActor(actor)
    ren.SetBackground(0, 0, 0)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.SetSize(512, 512)
    win.AddRenderer(ren)
    ren.ResetCamera()
    cam = ren.GetActiveCamera()
    cam.Azimuth(30)
    cam.Elevation(20)
    cam.SetViewAngle(30)

    def frame() -> None:
        win.Render()
        win.GetRGBACharPixelData(0, 0, 511, 511, 1)  # read back: the frame is finished

    t = time.perf_counter()
    frame()
    first_s = time.perf_counter() - t
    ms = []
    for _ in range(frames):
        cam.Azimuth(3)
        t = time.perf_counter()
        frame()
        ms.append((time.perf_counter() - t) * 1e3)
    return first_s, ms, win


def vtk_child(inp: str, mode: str, frames: int, sides: int) -> None:
    """One VTK case in this process; prints JSON."""
    import vtk
    from vtk.util import numpy_support as ns

    t0 = time.perf_counter()
    segs = np.load(inp, mmap_mode="r")
    n = len(segs)
    pts = np.empty((2 * n, 3), np.float32)
    pts[0::2] = segs["p0"]
    pts[1::2] = segs["p1"]
    points = vtk.vtkPoints()
    points.SetData(ns.numpy_to_vtk(pts, deep=False))
    conn = ns.numpy_to_vtkIdTypeArray(np.arange(2 * n, dtype=np.int64), deep=True)
    offs = ns.numpy_to_vtkIdTypeArray(np.arange(0, 2 * n + 1, 2, dtype=np.int64), deep=True)
    cells = vtk.vtkCellArray()
    cells.SetData(offs, conn)
    poly = vtk.vtkPolyData()
    poly.SetPoints(points)
    poly.SetLines(cells)
    data = poly
    if mode == "tubes":
        tube = vtk.vtkTubeFilter()
        tube.SetInputData(poly)
        tube.SetNumberOfSides(sides)
        tube.SetRadius(float(np.median(segs["radius"][: 100000])))
        tube.CappingOff()
        tube.Update()
        data = tube.GetOutput()
    build_s = time.perf_counter() - t0
    first_s, ms, win = time_vtk_frames(vtk, data, frames)
    print(json.dumps({"segments": n, "mode": mode, "build_s": build_s, "first_render_s": first_s,
                      "frame_ms": C.stats(ms), "cells": data.GetNumberOfCells(),
                      "points": data.GetNumberOfPoints(), "window_class": type(win).__name__}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 300_000, 1_000_000, 3_000_000, 10_000_000])
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--tube-sides", type=int, default=4)
    ap.add_argument("--tube-max", type=int, default=3_000_000, help="largest segment count rendered as tubes")
    ap.add_argument("--no-vtk", action="store_true")
    ap.add_argument("--out-name", default="render")
    ap.add_argument("--vtk-child", nargs=2, metavar=("IN", "MODE"), help=argparse.SUPPRESS)
    ap.add_argument("--vtk-probe", action="store_true", help=argparse.SUPPRESS)
    a = C.parse_args(ap, {"sizes": [2000], "frames": 2})
    if a.vtk_child:
        vtk_child(a.vtk_child[0], a.vtk_child[1], a.frames, a.tube_sides)
        return
    if a.vtk_probe:
        print(json.dumps(vtk_backend()))
        return
    mach = C.machine()
    left_out = []
    backend = None
    if not a.no_vtk:
        # In a child: a missing VTK, or an offscreen GL that crashes, must not end the run.
        probe = subprocess.run([C.PYTHON, __file__, "--vtk-probe"], capture_output=True, text=True)
        if probe.returncode == 0:
            backend = json.loads(probe.stdout.strip().splitlines()[-1])
        else:
            left_out.append(C.skipped("VTK lines and tubes", f"no working VTK offscreen window: {probe.stderr.strip()[-300:]}"))
            a.no_vtk = True
    rows, md = [], []
    from bench_job import one, store_path

    for n in a.sizes:
        entry: dict = {"segments": n}
        store = Path(store_path(n))
        if C.SMOKE and not store.exists():
            one(n, 1, "1GiB")  # a smoke run makes its own tiny store
        if store.exists():
            entry["avr"] = avr_case(store, a.frames)
        else:
            entry["avr"] = None
            print(f"no store for {n} (run bench_job.py --keep-stores): AVR skipped", file=sys.stderr)
        if not a.no_vtk:
            inp = C.dataset("dark-current", n)
            for mode in ("lines", "tubes"):
                if mode == "tubes" and n > a.tube_max:
                    entry[mode] = {"skipped": f"over --tube-max {a.tube_max}"}
                    continue
                r = C.run_measured([C.PYTHON, __file__, "--frames", str(a.frames), "--tube-sides",
                                    str(a.tube_sides), "--vtk-child", str(inp), mode])
                entry[mode] = json.loads(r["stdout"]) | {"peak_rss_bytes": r["max_process_rss_bytes"],
                                                          "process_wall_s": r["wall_s"]}
            if n > 10_000_000:
                inp.unlink(missing_ok=True)
        entry["loadavg"] = C.loadavg()
        rows.append(entry)
        print(json.dumps(entry), file=sys.stderr, flush=True)
        av = entry["avr"] or {}
        li = entry.get("lines") or {}
        tu = entry.get("tubes") or {}

        def g(d: dict, *path: str) -> float:
            for p in path:
                d = d.get(p, {}) if isinstance(d, dict) else {}
            return d if isinstance(d, float | int) else math.nan

        md.append([C.n_label(n), g(av, "frame_ms", "median"), g(av, "evaluate_ms", "median"),
                   g(av, "raycast_ms", "median"), g(av, "first_frame_ms"), g(li, "frame_ms", "median"),
                   g(li, "build_s"), g(li, "first_render_s"), g(tu, "frame_ms", "median"), g(tu, "build_s"),
                   g(tu, "peak_rss_bytes") / 2**20, entry["loadavg"][0]])
    text = C.md_table(["segments", "AVR frame ms", "evaluate ms", "raycast ms", "AVR open->first image ms",
                       "VTK lines frame ms", "lines build s", "lines first frame s", "VTK tubes frame ms",
                       "tubes build s", "tubes peak RSS MiB", "load 1 min"], md)
    C.write_results(a.out_name, {"machine": mach, "vtk_backend": backend, "image": [512, 512],
                                 "tube_sides": a.tube_sides, "tube_max": a.tube_max, "results": rows,
                                 "left_out": left_out}, text)
    print(text)


if __name__ == "__main__":
    main()
