"""Benchmark of the Funk-Hecke kernel (kernels/funk_hecke.cl) against the sampled path.

Same headlight scene and segments for both paths, in the same process run:

* ``funk_hecke``: :class:`avrcl.fh_kernel.FunkHeckeKernel.run` end to end (host packing,
  transfers, kernel, float64 result) and the kernel alone (event profiling);
* ``sampled``: :class:`avrcl.light_kernel.LightKernel` on the hemisphere of the scene's
  octahedron samples (k = ``scene.sh.subdivisions``) plus the projection matmul the
  pipeline does (``samples[:, c, :] @ fit_matrix``), end to end.

Throughput is segments per second (median, min, max over repeats). Accuracy: both
paths' series evaluated at random directions against the exact headlight functions
(:func:`avrcl.funk_hecke.headlight_voxel_functions`) on a subset of voxels, as RMS error
relative to the RMS of the exact function, per channel (median and max over voxels).
Writes ``benchmarks/results/funk_hecke.json``. Under two minutes on two cores.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from avrcl import sh  # noqa: E402
from avrcl.fh_kernel import FunkHeckeKernel  # noqa: E402
from avrcl.funk_hecke import headlight_voxel_functions  # noqa: E402
from avrcl.light_kernel import LightKernel  # noqa: E402
from avrcl.ocl import get_runtime  # noqa: E402
from avrcl.scene import Light, Material, Scene, SHSettings  # noqa: E402
from avrcl.sphere import hemisphere, octahedron_samples  # noqa: E402

H = 0.01


def scenes(order: int) -> dict[str, Scene]:
    return {
        "head_grey": Scene(
            materials=(Material((0.1,) * 3, (0.8,) * 3, (0.0,) * 3, 16.0),),
            lights=(Light.ambient_light((0.2,) * 3), Light.headlight()),
            sh=SHSettings(order=order),
        ),
        "head_rgb_spec": Scene(
            materials=(Material((0.1, 0.2, 0.3), (0.8, 0.5, 0.2), (0.5, 0.5, 0.9), 16.0),),
            lights=(Light.ambient_light((0.2, 0.2, 0.2)), Light.headlight((1.0, 0.9, 0.8))),
            sh=SHSettings(order=order),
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
    ap.add_argument("--out", type=Path, default=HERE / "results" / "funk_hecke.json")
    args = ap.parse_args()

    import pyopencl as cl

    rt = get_runtime()
    rng = np.random.default_rng(20041010)
    data = make_input(rng, args.voxels, args.per_voxel)
    n = len(data["lengths"])
    args_run = (data["offsets"], data["tangents"], data["lengths"], data["radii"], data["materials"])
    check = rng.choice(args.voxels, 24, replace=False)
    result: dict = {
        "device": rt.info.describe(),
        "device_info": rt.info.as_dict(),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "python": sys.version.split()[0]},
        "segments": n, "voxels": args.voxels, "order": args.order,
        "unit": "segments per second",
        "sampled_baseline": "avrcl.light_kernel.LightKernel + projection matmul (as avrcl.pipeline.Voxelizer)",
        "scenes": {},
    }  # fmt: skip
    for name, scene in scenes(args.order).items():
        fh = FunkHeckeKernel(rt, scene, H)
        ts_fh, c_fh = timed(lambda fh=fh: fh.run(*args_run), args.repeats)
        var = next(iter(fh._variants.values()))
        b = fh._buffers
        kts = []
        for _ in range(args.repeats):
            ev = fh.enqueue(var, args.voxels, b["offsets"][0], b["segments"][0], n + fh.vector_width,
                            b["materials"][0], b["present"][0], b["out"][0])  # fmt: skip
            ev.wait()
            kts.append((ev.profile.end - ev.profile.start) * 1e-9)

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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")
    del cl


if __name__ == "__main__":
    main()
