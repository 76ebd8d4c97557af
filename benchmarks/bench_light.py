"""Benchmark of the lighting kernel (kernels/light.cl) against a C loop doing the same arithmetic.

Counts lighting evaluations per second: one (segment, view direction) pair, all lights
included. Two scenes: ``spec_world`` (RGB ambient + diffuse + specular under one world
light, the general build) and ``head_grey`` (grey diffuse under a headlight only, the
shortcut build). For each, float32 and float64, the OpenCL kernel (vector widths 8 and
16) and ``benchmarks/c/light_baseline.c`` compiled here with
``gcc -O3 -march=native -fopenmp`` (+ ``-fno-math-errno -fno-trapping-math``, which
change no result but let gcc vectorise sqrt and the selects; both the 256- and the
512-bit preference are built and the faster is the yardstick) run on the same inputs
in the same process run. Kernel rates are from the OpenCL profiling events (the
kernel alone, as the C timing is its loop alone); ``*_with_transfers`` times
``LightKernel.run`` end to end (packing, upload, read-back). Writes ``benchmarks/results/light.json``: median, min, max
over repeats, ratio kernel/C (>= 0.8 is the target), the C/kernel agreement, machine
and device. About a minute on two cores; run with ``python benchmarks/bench_light.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from avrcl.light_kernel import LightKernel  # noqa: E402
from avrcl.ocl import get_runtime  # noqa: E402
from avrcl.scene import Light, Material, Scene  # noqa: E402
from avrcl.sphere import octahedron_samples  # noqa: E402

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
    """The kernel's own device inputs, read back, in the C program's raw layout."""
    import pyopencl as cl

    real = lk.real
    q = lk.rt.queue

    def read(buf, dtype) -> np.ndarray:
        a = np.empty(buf.size // np.dtype(dtype).itemsize, dtype=dtype)
        cl.enqueue_copy(q, a, buf, is_blocking=True)
        return a

    seg = lk.pack(data["tangents"], data["lengths"], data["radii"])
    nw = len(lk.layout.world)
    size = lk.scene.specular_table_size
    with open(path, "wb") as f:
        f.write(np.array([len(data["offsets"]) - 1, len(seg), lk.nsp, len(lk.scene.materials), size], np.int32).tobytes())
        f.write(np.array([lk._table_scale, lk._inv_cov], real).tobytes())
        f.write(np.asarray(data["offsets"], np.uint32).tobytes())
        f.write(seg.tobytes())
        f.write(np.asarray(data["materials"], np.uint16).tobytes())
        f.write(read(lk._views, real)[: 3 * lk.nsp].tobytes())
        f.write(read(lk._world, real)[: 4 * nw].tobytes())
        rgb = read(lk._rgb, real).reshape(-1, 4)
        f.write(np.concatenate([rgb[:nw], rgb[-1:]]).tobytes())
        f.write(read(lk._mats, real)[: 16 * len(lk.scene.materials)].tobytes())
        f.write(read(lk._tables, real).tobytes())


def build_c(workdir: Path, defines: list[str], width: int) -> Path:
    exe = workdir / f"light_{abs(hash((tuple(defines), width)))}"
    cmd = ["gcc", "-O3", "-march=native", "-fopenmp", "-fno-math-errno", "-fno-trapping-math",
           f"-mprefer-vector-width={width}", *defines, str(HERE / "c" / "light_baseline.c"), "-o", str(exe), "-lm"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return exe


def stats(seconds: list[float], evals: int) -> dict[str, float]:
    rates = [evals / s for s in seconds]
    return {"median": statistics.median(rates), "min": min(rates), "max": max(rates), "repeats": len(rates)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", type=int, default=1024)
    ap.add_argument("--per-voxel", type=int, default=32)
    ap.add_argument("--subdivisions", type=int, default=3, help="octahedron k: 8 * 4**k view samples")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=HERE / "results" / "light.json")
    args = ap.parse_args()

    rt = get_runtime()
    samples = octahedron_samples(args.subdivisions)
    rng = np.random.default_rng(2004)
    have_gcc = shutil.which("gcc") is not None
    results = []
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name, scene in SCENES.items():
            data = make_input(rng, args.voxels, args.per_voxel, len(scene.materials))
            evals = len(data["tangents"]) * len(samples)
            for dtype in ("float32", "float64"):
                if dtype == "float64" and not rt.info.fp64:
                    continue
                entry: dict[str, object] = {"scene": name, "dtype": dtype, "evaluations": evals}
                kernel_out = None
                for vw in (8, 16):
                    lk = LightKernel(rt, scene, samples, 0.05, vector_width=vw, dtype=dtype)
                    lk.run(data["offsets"][:3], data["tangents"], data["lengths"], data["radii"], data["materials"])  # warm-up
                    secs, device_secs = [], []
                    for _ in range(args.repeats):
                        t0 = time.perf_counter()
                        out = lk.run(data["offsets"], data["tangents"], data["lengths"], data["radii"], data["materials"])
                        secs.append(time.perf_counter() - t0)
                    bufs = [lk._buffers[b][0] for b in ("offsets", "segments", "materials", "out")]
                    for _ in range(args.repeats):  # the kernel alone, on the uploaded inputs
                        ev = lk.enqueue(len(data["offsets"]) - 1, *bufs)
                        ev.wait()
                        device_secs.append((ev.profile.end - ev.profile.start) * 1e-9)
                    entry[f"kernel_vw{vw}_with_transfers"] = stats(secs, evals)
                    secs = device_secs
                    entry[f"kernel_vw{vw}"] = stats(secs, evals)
                    kernel_out = out if kernel_out is None else kernel_out
                if have_gcc:
                    inp, outp = work / "in.bin", work / "out.bin"
                    write_c_input(inp, lk, data)
                    best = None
                    for width in (256, 512):
                        exe = build_c(work, c_defines(lk), width)
                        run = subprocess.run([str(exe), str(inp), str(outp), str(args.repeats)],
                                             check=True, capture_output=True, text=True)  # fmt: skip
                        timing = json.loads(run.stdout)
                        st = stats(timing["seconds"], evals)
                        entry[f"c_{width}bit"] = st | {"threads": timing["threads"]}
                        if best is None or st["median"] > best["median"]:
                            best = st
                            c_out = np.fromfile(outp, dtype=lk.real).reshape(kernel_out.shape[0], lk.nch, lk.nsp)
                    k_best = max(entry["kernel_vw8"]["median"], entry["kernel_vw16"]["median"])  # type: ignore[index]
                    entry["ratio_kernel_over_c"] = k_best / best["median"]  # type: ignore[index]
                    scale = np.abs(c_out[:, :, : lk.nsamples]).max(axis=2, keepdims=True) + 1e-300
                    entry["max_rel_diff_kernel_vs_c"] = float(np.max(np.abs(kernel_out - c_out[:, :, : lk.nsamples]) / scale))
                results.append(entry)
                print(json.dumps(entry), flush=True)

    cpu = ""
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    report = {
        "benchmark": "light kernel: lighting evaluations (segment x view direction, all lights) per second",
        "voxels": args.voxels,
        "segments_per_voxel": args.per_voxel,
        "samples": len(samples),
        "wall_seconds": time.perf_counter() - t_start,
        "machine": {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_1min": os.getloadavg()[0]},  # fmt: skip
        "device": rt.info.as_dict(),
        "gcc": subprocess.run(["gcc", "--version"], capture_output=True, text=True).stdout.splitlines()[0] if have_gcc else None,
        "results": results,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
