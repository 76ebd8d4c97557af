"""Benchmark of the lighting kernel (kernels/light.cl) against a C loop doing the same arithmetic.

Counts lighting evaluations per second: one (segment, view direction) pair, all lights
included. Two scenes: ``spec_world`` (RGB ambient + diffuse + specular under one world
light, the general build) and ``head_grey`` (grey diffuse under a headlight only, the
shortcut build). For each, float32 and float64, the OpenCL kernel (vector widths 8 and
16) and ``benchmarks/c/light_baseline.c`` compiled here with
``gcc -O3 -march=native -fopenmp`` (+ ``-fno-math-errno -fno-trapping-math``, which
change no result but let gcc vectorise sqrt and the selects; both the 256- and the
512-bit preference are built and the faster is the yardstick) run on the same inputs
in the same process run. Both sum with the same two-level Kahan compensation. Kernel
rates are from the OpenCL profiling events (the kernel alone, as the C timing is its
loop alone); ``*_with_transfers`` times ``LightKernel.run`` end to end (packing,
upload, read-back). Writes ``results/light.json`` and ``light.md``: median, min, max over
repeats, ratio kernel/C (>= 0.8 is the target), the C/kernel agreement, machine and
device. About a minute on two cores; run with ``python benchmarks/bench_light.py``.

``--before COMMIT``: also the kernel alone as ``kernels/light.cl`` (and ``avrmath.cl``) of
that commit, built in this process with this tree's build options and launched on the
same device buffers and arguments (so its signature must be today's), the two kernels
taking turns launch by launch (``--pairs``), so that both see the same load: the cost
of a kernel change (the compensated sums) as the ratio after/before of each pair,
median and spread.
``--smoke``: tiny sizes, a few seconds (C loop included, 256-bit only).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import _common as C
import numpy as np

from avrcl.core.scene import Light, Material, Scene
from avrcl.core.sphere import octahedron_samples
from avrcl.ocl import get_runtime
from avrcl.voxelize.light_kernel import MAT_STRIDE, LightKernel

HERE = Path(__file__).resolve().parent

SCENES = {
    "spec_world": Scene(
        materials=(
            Material((0.1, 0.2, 0.3), (0.8, 0.5, 0.2), (0.5, 0.5, 0.9), 16.0),
            Material((0.2, 0.1, 0.1), (0.3, 0.9, 0.2), (1.0, 1.0, 1.0), 2.5),
        ),
        lights=(Light.ambient_light((0.2, 0.2, 0.2)), Light.sun((0.3, -0.5, 0.8), (1.0, 0.9, 0.8))),
    ),
    "head_grey": Scene(
        materials=(Material((0.1,) * 3, (0.8,) * 3, (0.0,) * 3, 16.0),),
        lights=(Light.ambient_light((0.2,) * 3), Light.headlight()),
    ),
}


def make_input(rng: np.random.Generator, nvox: int, per_voxel: int, nmat: int) -> dict[str, np.ndarray]:
    n = nvox * per_voxel
    t = rng.standard_normal((n, 3))
    return {
        "offsets": np.arange(nvox + 1) * per_voxel,
        "tangents": t / np.linalg.norm(t, axis=1, keepdims=True),
        "lengths": rng.uniform(0.002, 0.02, n),
        "radii": rng.uniform(1e-4, 2e-3, n),
        "materials": rng.integers(0, nmat, n),
    }


def c_defines(lk: LightKernel) -> list[str]:
    d = lk.defines
    if d["AVR_N_EYE"]:
        raise ValueError("the C baseline has no eye-fixed lights")
    out = [f"-D{k}={d['AVR_' + k]}" for k in ("CHANNELS", "AMBIENT", "DIFFUSE", "SPECULAR", "N_WORLD", "N_HEAD")]
    return out + (["-DREAL_DOUBLE"] if lk.fp64 else [])


def write_c_input(path: Path, lk: LightKernel, data: dict[str, np.ndarray]) -> None:
    """The kernel's own inputs (:meth:`LightKernel.constant_inputs`, :meth:`LightKernel.pack`)
    in the C program's raw layout."""
    real = lk.real
    k = lk.constant_inputs()
    seg = lk.pack(data["tangents"], data["lengths"], data["radii"])
    nw = len(lk.layout.world)
    size = lk.scene.specular_table_size
    rgb = np.asarray(k["rgb"]).reshape(-1, 4)
    with open(path, "wb") as f:
        f.write(np.array([len(data["offsets"]) - 1, len(seg), lk.nsp, len(lk.scene.materials), size], np.int32).tobytes())
        f.write(np.array([k["table_scale"], k["inv_coverage"]], real).tobytes())
        f.write(np.asarray(data["offsets"], np.uint32).tobytes())
        f.write(seg.tobytes())
        f.write(np.asarray(data["materials"], np.uint16).tobytes())
        f.write(np.asarray(k["views"], real)[:, : lk.nsp].tobytes())
        f.write(np.asarray(k["world"], real)[:nw].tobytes())
        f.write(np.concatenate([rgb[:nw], rgb[-1:]]).astype(real).tobytes())
        f.write(np.asarray(k["materials"], real).reshape(-1, MAT_STRIDE).tobytes())
        f.write(np.asarray(k["tables"], real).tobytes())


def build_c(workdir: Path, defines: list[str], width: int) -> Path:
    exe = workdir / f"light_{abs(hash((tuple(defines), width)))}"
    cmd = ["gcc", "-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-fno-trapping-math",
           f"-mprefer-vector-width={width}", *defines, str(HERE / "c" / "light_baseline.c"), "-o", str(exe), "-lm"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return exe


def stats(seconds: list[float], evals: int) -> dict[str, float]:
    rates = [evals / s for s in seconds]
    return {"median": statistics.median(rates), "min": min(rates), "max": max(rates), "repeats": len(rates)}


def device_inputs(lk: LightKernel, data: dict[str, np.ndarray]) -> tuple[Any, ...]:
    """The batch on the device as :meth:`LightKernel.enqueue` takes it (offsets, packed
    segments, materials) and an output buffer: uploaded once, so that the kernel alone
    is timed."""
    import pyopencl as cl

    ctx, mf = lk.rt.context, cl.mem_flags
    arrays = (np.asarray(data["offsets"], np.uint32), lk.pack(data["tangents"], data["lengths"], data["radii"]),
              np.asarray(data["materials"], np.uint16))  # fmt: skip
    bufs = [cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a)) for a in arrays]
    nvox = len(data["offsets"]) - 1
    return (*bufs, cl.Buffer(ctx, mf.WRITE_ONLY, nvox * lk.nch * lk.nsp * lk.real.itemsize))


def kernel_seconds(lk: LightKernel, data: dict[str, np.ndarray], repeats: int) -> list[float]:
    """Seconds of the kernel alone (profiling events) over ``repeats`` launches."""
    bufs = device_inputs(lk, data)
    nvox = len(data["offsets"]) - 1
    lk.enqueue(nvox, *bufs).wait()  # warm-up
    out = []
    for _ in range(repeats):
        ev = lk.enqueue(nvox, *bufs)
        ev.wait()
        out.append((ev.profile.end - ev.profile.start) * 1e-9)
    return out


def configs(rt: Any, args: argparse.Namespace) -> list[tuple[str, Scene, str, int]]:
    return [(name, scene, dtype, vw) for name, scene in SCENES.items() for dtype in ("float32", "float64")
            if dtype == "float32" or rt.info.fp64 for vw in (8, 16)]  # fmt: skip


def inputs(args: argparse.Namespace) -> dict[str, dict[str, np.ndarray]]:
    rng = np.random.default_rng(2004)
    return {name: make_input(rng, args.voxels, args.per_voxel, len(scene.materials)) for name, scene in SCENES.items()}


def _launch(lk: LightKernel, kernel: Any, consts: tuple[Any, ...], nvox: int, bufs: tuple[Any, ...]) -> float:
    """One launch of ``kernel`` (light.cl's signature) with ``lk``'s geometry; device seconds."""
    import pyopencl as cl

    off, seg, mat, out = bufs
    views, world, eye, rgb, mats, tables, last, scale, inv_cov = consts
    kernel.set_args(np.uint32(nvox), np.uint32(lk.nchunks), off, seg, mat, views, world, eye, rgb, mats, tables,
                    np.int32(last), scale, inv_cov, out)  # fmt: skip
    l0 = lk.local_size()
    ev = cl.enqueue_nd_range_kernel(lk.rt.queue, kernel, (-(-lk.nchunks // l0) * l0, nvox), (l0, 1))
    ev.wait()
    return (ev.profile.end - ev.profile.start) * 1e-9


def before_after(args: argparse.Namespace, rt: Any, samples: Any, data_by_scene: dict) -> dict[str, Any]:
    """This tree's kernel against ``args.before``'s light.cl, alternating launches."""
    import pyopencl as cl

    from avrcl.ocl import build

    def source(name: str) -> str:
        return subprocess.run(["git", "-C", str(C.ROOT), "show", f"{args.before}:kernels/{name}"], check=True,
                              capture_output=True, text=True).stdout  # fmt: skip

    old_src = "\n".join(f'#line 1 "{n}"\n' + source(n) for n in ("avrmath.cl", "light.cl"))
    out: dict[str, Any] = {}
    for name, scene, dtype, vw in configs(rt, args):
        data = data_by_scene[name]
        lk = LightKernel(rt, scene, samples, 0.05, vector_width=vw, dtype=dtype)
        old = cl.Kernel(build(rt, old_src, lk.build_options).program, "light_voxels")
        k = lk.constant_inputs()
        mf = cl.mem_flags
        consts = (*(cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(k[n]))
                    if np.asarray(k[n]).nbytes else cl.Buffer(rt.context, mf.READ_ONLY, 16)
                    for n in ("views", "world", "eye", "rgb", "materials", "tables")),
                  k["table_last"], k["table_scale"], k["inv_coverage"])  # fmt: skip
        bufs = device_inputs(lk, data)
        nvox = len(data["offsets"]) - 1
        evals = len(data["tangents"]) * len(samples)
        _launch(lk, old, consts, nvox, bufs)  # warm-up
        secs: dict[str, list[float]] = {"before": [], "after": []}
        for i in range(args.pairs):  # the order swapped every pair
            for side in (("before", "after") if i % 2 == 0 else ("after", "before")):
                secs[side].append(_launch(lk, old if side == "before" else lk.kernel, consts, nvox, bufs))
        ratios = [b / a for a, b in zip(secs["after"], secs["before"], strict=True)]  # rate after / rate before
        out[f"{name} {dtype} vw{vw}"] = {"before": stats(secs["before"], evals), "after": stats(secs["after"], evals),
                                         "ratio_after_over_before": C.stats(ratios)}  # fmt: skip
        print(f"{name} {dtype} vw{vw}: after/before {C.stats(ratios)}", flush=True)
    return {"before": args.before, "pairs": args.pairs, "unit": "evaluations per second, kernel alone",
            "configs": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", type=int, default=1024)
    ap.add_argument("--per-voxel", type=int, default=32)
    ap.add_argument("--subdivisions", type=int, default=3, help="octahedron k: 8 * 4**k view samples")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--c-widths", type=int, nargs="+", default=[256, 512], help="gcc -mprefer-vector-width values")
    ap.add_argument("--before", metavar="COMMIT", help="also time the light.cl of this commit, alternating")
    ap.add_argument("--pairs", type=int, default=21, help="with --before: launches of each kernel, taking turns")
    args = C.parse_args(ap, {"voxels": 16, "per_voxel": 8, "subdivisions": 1, "repeats": 2, "c_widths": [256],
                             "pairs": 3})  # fmt: skip

    mach = C.machine()
    rt = get_runtime()
    samples = octahedron_samples(args.subdivisions)
    data_by_scene = inputs(args)
    have_gcc = shutil.which("gcc") is not None
    left_out = [] if have_gcc else [C.skipped("the C loop", "gcc not found")]
    results = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name, scene in SCENES.items():
            data = data_by_scene[name]
            evals = len(data["tangents"]) * len(samples)
            for dtype in ("float32", "float64"):
                if dtype == "float64" and not rt.info.fp64:
                    left_out.append(C.skipped(f"{name} float64", "the device has no fp64"))
                    continue
                entry: dict[str, Any] = {"scene": name, "dtype": dtype, "evaluations": evals}
                kernel_out = None
                for vw in (8, 16):
                    lk = LightKernel(rt, scene, samples, 0.05, vector_width=vw, dtype=dtype)
                    run_args = (data["offsets"], data["tangents"], data["lengths"], data["radii"], data["materials"])
                    lk.run(data["offsets"][:3], *run_args[1:])  # warm-up
                    secs = []
                    for _ in range(args.repeats):
                        t0 = time.perf_counter()
                        out = lk.run(*run_args)
                        secs.append(time.perf_counter() - t0)
                    entry[f"kernel_vw{vw}_with_transfers"] = stats(secs, evals)
                    entry[f"kernel_vw{vw}"] = stats(kernel_seconds(lk, data, args.repeats), evals)
                    kernel_out = out if kernel_out is None else kernel_out
                if have_gcc:
                    inp, outp = work / "in.bin", work / "out.bin"
                    write_c_input(inp, lk, data)
                    best = None
                    for width in args.c_widths:
                        exe = build_c(work, c_defines(lk), width)
                        run = subprocess.run([str(exe), str(inp), str(outp), str(args.repeats)],
                                             check=True, capture_output=True, text=True)  # fmt: skip
                        timing = json.loads(run.stdout)
                        st = stats(timing["seconds"], evals)
                        entry[f"c_{width}bit"] = st | {"threads": timing["threads"]}
                        if best is None or st["median"] > best["median"]:
                            best = st
                            c_out = np.fromfile(outp, dtype=lk.real).reshape(kernel_out.shape[0], lk.nch, lk.nsp)
                    k_best = max(entry["kernel_vw8"]["median"], entry["kernel_vw16"]["median"])
                    entry["ratio_kernel_over_c"] = k_best / best["median"]
                    scale = np.abs(c_out[:, :, : lk.nsamples]).max(axis=2, keepdims=True) + 1e-300
                    entry["max_rel_diff_kernel_vs_c"] = float(np.max(np.abs(kernel_out - c_out[:, :, : lk.nsamples]) / scale))
                results.append(entry)
                print(json.dumps(entry), flush=True)

    report: dict[str, Any] = {
        "what": "light kernel: lighting evaluations (segment x view direction, all lights) per second",
        "smoke": C.SMOKE,
        "voxels": args.voxels,
        "segments_per_voxel": args.per_voxel,
        "samples": len(samples),
        "wall_seconds": time.perf_counter() - t_start,
        "machine": mach,
        "pocl_max_pthread_count": os.environ.get("POCL_MAX_PTHREAD_COUNT"),
        "gcc": subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0] if have_gcc else None,
        "results": results,
        "left_out": left_out,
    }
    rows = [[r["scene"], r["dtype"], r["kernel_vw8"]["median"] / 1e6, r["kernel_vw16"]["median"] / 1e6,
             max(r.get(f"c_{w}bit", {}).get("median", 0) for w in args.c_widths) / 1e6 if have_gcc else "-",
             r.get("ratio_kernel_over_c", "-"), r.get("max_rel_diff_kernel_vs_c", "-")] for r in results]  # fmt: skip
    md = C.md_table(["scene", "dtype", "kernel vw8 (M/s)", "kernel vw16 (M/s)", "C best (M/s)", "kernel / C",
                     "max rel diff"], rows)  # fmt: skip
    if args.before:
        report["before_after"] = ba = before_after(args, rt, samples, data_by_scene)
        md += f"\n\nKernel alone, this tree / {args.before}'s light.cl ({args.pairs} alternating launches each):\n\n" + C.md_table(
            ["config", "before (M/s)", "after (M/s)", "after / before median", "min", "max"],
            [[k, v["before"]["median"] / 1e6, v["after"]["median"] / 1e6, v["ratio_after_over_before"]["median"],
              v["ratio_after_over_before"]["min"], v["ratio_after_over_before"]["max"]] for k, v in ba["configs"].items()])  # fmt: skip
    C.write_results("light", report, md)


if __name__ == "__main__":
    main()
