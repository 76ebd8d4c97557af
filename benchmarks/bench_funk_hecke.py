"""Benchmark of the Funk-Hecke kernel (kernels/funk_hecke.cl) against the sampled path.

Same headlight scene and segments for both paths, in the same process run:

* ``funk_hecke``: :class:`avrcl.voxelize.fh_kernel.FunkHeckeKernel.run` end to end (host packing,
  transfers, kernel, float64 result) and the kernel alone (event profiling);
* ``sampled``: :class:`avrcl.voxelize.light_kernel.LightKernel` on the hemisphere of the scene's
  octahedron samples (k = ``scene.sh.subdivisions``) plus the projection matmul the
  pipeline does (``samples[:, c, :] @ fit_matrix``), end to end.

Throughput is segments per second (median, min, max over repeats). Accuracy: both
paths' series evaluated at random directions against the exact headlight functions
(:func:`avrcl.voxelize.funk_hecke.headlight_voxel_functions`) on a subset of voxels, as RMS error
relative to the RMS of the exact function, per channel (median and max over voxels).
Writes ``results/funk_hecke.json`` and ``funk_hecke.md``. Under two minutes on two cores;
``--smoke``: tiny sizes, a few seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import _common as C
import numpy as np

from avrcl.core import sh
from avrcl.core.scene import Light, Material, Scene, SHSettings
from avrcl.core.sphere import hemisphere, octahedron_samples
from avrcl.ocl import get_runtime
from avrcl.voxelize.fh_kernel import FunkHeckeKernel
from avrcl.voxelize.funk_hecke import headlight_voxel_functions
from avrcl.voxelize.light_kernel import LightKernel

H = 0.01


def scenes(order: int, subdivisions: int | None = None) -> dict[str, Scene]:
    sh_settings = SHSettings(order=order) if subdivisions is None else SHSettings(order=order, subdivisions=subdivisions)
    return {
        "head_grey": Scene(
            materials=(Material((0.1,) * 3, (0.8,) * 3, (0.0,) * 3, 16.0),),
            lights=(Light.ambient_light((0.2,) * 3), Light.headlight()),
            sh=sh_settings,
        ),
        "head_rgb_spec": Scene(
            materials=(Material((0.1, 0.2, 0.3), (0.8, 0.5, 0.2), (0.5, 0.5, 0.9), 16.0),),
            lights=(Light.ambient_light((0.2, 0.2, 0.2)), Light.headlight((1.0, 0.9, 0.8))),
            sh=sh_settings,
        ),
    }


def make_input(rng: np.random.Generator, nvox: int, per_voxel: int) -> dict[str, np.ndarray]:
    """Clipper-like float32 input: unit tangents, lengths up to the voxel diagonal, thin radii."""
    n = nvox * per_voxel
    t = rng.standard_normal((n, 3))
    return {
        "offsets": (np.arange(nvox + 1) * per_voxel).astype(np.uint32),
        "tangents": (t / np.linalg.norm(t, axis=1, keepdims=True)).astype(np.float32),
        "lengths": rng.uniform(0.05 * H, 1.7 * H, n).astype(np.float32),
        "radii": rng.uniform(1e-3 * H, 0.03 * H, n).astype(np.float32),
        "materials": np.zeros(n, np.uint16),
    }


def stats(seconds: list[float], n: int) -> dict[str, float]:
    rates = [n / s for s in seconds]
    return {"median": statistics.median(rates), "min": min(rates), "max": max(rates), "repeats": len(rates)}


def timed(fn, repeats: int) -> tuple[list[float], object]:
    out = fn()  # warm-up (builds, buffer growth)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return ts, out


def rel_rms_errors(coeffs: np.ndarray, data: dict, scene: Scene, voxels: np.ndarray, order: int) -> dict:
    rng = np.random.default_rng(99)
    V = rng.standard_normal((4000, 3))
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    B = sh.real_sh(V, order)
    off = data["offsets"]
    errs = []
    for v in voxels:
        s = slice(off[v], off[v + 1])
        ex = headlight_voxel_functions(V, data["tangents"][s], data["lengths"][s], data["radii"][s],
                                       data["materials"][s], scene, H)  # fmt: skip
        want = np.concatenate([ex.area[None], ex.colour_area, ex.optical_depth[None]])
        got = coeffs[v] @ B.T
        errs.append(np.sqrt(np.mean((got - want) ** 2, axis=1)) / np.sqrt(np.mean(want**2, axis=1)))
    e = np.array(errs)
    return {"median": np.median(e, axis=0).tolist(), "max": e.max(axis=0).tolist()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxels", type=int, default=8192)
    ap.add_argument("--per-voxel", type=int, default=32)
    ap.add_argument("--order", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--check-voxels", type=int, default=24, help="voxels whose error is measured")
    ap.add_argument("--subdivisions", type=int, default=None,
                    help="the sampled path's octahedron k (default: the scene default, SHSettings)")
    ap.add_argument("--out-name", default="funk_hecke", help="results/<name>.json")
    args = C.parse_args(ap, {"voxels": 64, "per_voxel": 8, "order": 4, "repeats": 2, "check_voxels": 4})

    mach = C.machine()
    rt = get_runtime()
    rng = np.random.default_rng(20041010)
    data = make_input(rng, args.voxels, args.per_voxel)
    n = len(data["lengths"])
    args_run = (data["offsets"], data["tangents"], data["lengths"], data["radii"], data["materials"])
    check = rng.choice(args.voxels, min(args.check_voxels, args.voxels), replace=False)
    result: dict = {
        "device": rt.info.describe(),
        "device_info": rt.info.as_dict(),
        "machine": mach,
        "smoke": C.SMOKE,
        "pocl_max_pthread_count": os.environ.get("POCL_MAX_PTHREAD_COUNT"),
        "segments": n, "voxels": args.voxels, "order": args.order,
        "unit": "segments per second",
        "sampled_baseline": "avrcl.voxelize.light_kernel.LightKernel + projection matmul (as avrcl.voxelize.voxelizer.Voxelizer)",
        "scenes": {},
    }  # fmt: skip
    for name, scene in scenes(args.order, args.subdivisions).items():
        fh = FunkHeckeKernel(rt, scene, H)
        kts: list[float] = []

        def run_fh(fh=fh, kts=kts) -> np.ndarray:
            out = fh.run(*args_run)
            kts.append(fh.last_kernel_seconds)  # the kernel alone, from its profiling event
            return out

        ts_fh, c_fh = timed(run_fh, args.repeats)
        del kts[0]  # the warm-up's

        k = scene.sh.subdivisions
        hs = hemisphere(octahedron_samples(k))
        lk = LightKernel(rt, scene, hs, H)
        m_even = sh.fit_matrix(k, args.order, scene.sh.fit, even=True)
        cols = sh.even_indices(args.order)
        nch = lk.nch

        def sampled(lk=lk, nch=nch, cols=cols, m_even=m_even) -> np.ndarray:
            smp = lk.run(*args_run)
            out = np.zeros((args.voxels, nch, sh.n_coeffs(args.order)))
            for c in range(nch):  # all channels even in V under headlights
                out[:, c, cols] = smp[:, c, :] @ m_even
            return out

        ts_s, c_s = timed(sampled, args.repeats)
        r_fh, r_s = stats(ts_fh, n), stats(ts_s, n)
        result["scenes"][name] = {
            "funk_hecke": {"run": r_fh, "kernel_only": stats(kts, n),
                           "rel_rms_error": rel_rms_errors(c_fh, data, scene, check, args.order)},
            "sampled": {"run": r_s, "samples": len(hs), "subdivisions": k,
                        "rel_rms_error": rel_rms_errors(c_s, data, scene, check, args.order)},
            "speedup_median": r_fh["median"] / r_s["median"],
        }  # fmt: skip
        print(name, json.dumps(result["scenes"][name], indent=1))
    rows = [[name, s["funk_hecke"]["run"]["median"] / 1e6, s["funk_hecke"]["kernel_only"]["median"] / 1e6,
             s["sampled"]["run"]["median"] / 1e6, s["speedup_median"], max(s["funk_hecke"]["rel_rms_error"]["max"]),
             max(s["sampled"]["rel_rms_error"]["max"])] for name, s in result["scenes"].items()]  # fmt: skip
    md = C.md_table(["scene", "FH run (M seg/s)", "FH kernel (M seg/s)", "sampled run (M seg/s)", "speed-up",
                     "FH max rel RMS err", "sampled max rel RMS err"], rows)  # fmt: skip
    C.write_results(args.out_name, result, md)


if __name__ == "__main__":
    main()
