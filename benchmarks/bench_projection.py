"""Projection (fit) throughput in voxels/s against numpy's BLAS matrix product of the same shape;
and where one block's voxelization time goes.

The projection is the step of ``avrcl.voxelize.voxelizer.Voxelizer.coefficients`` that turns a
block's light samples ``[nvox, nch, nsamples]`` into SH coefficients: per channel
group, ``samples[:, c, :] @ M`` written into columns of a float64 ``[nvox, nch, nc]``
array. The code below repeats those lines exactly (they are inline in the library,
there is no function to call), on the real light samples of the busiest blocks of
the dark-current scene (1M segments, 256^3, default settings but the sampled
method: under the preset's headlights ``auto`` picks Funk-Hecke, which projects nothing). The yardstick is
``np.matmul`` of contiguous arrays doing the same products (same row counts, inner
dimension and columns, same dtypes) into a fresh contiguous output: the BLAS limit.
``ratio_library_over_matmul`` is the target (>= 0.7).

The same run times each step of one block apart (clip, light with transfers,
projection, truncation, packing, store write): the voxelize stage's budget.
Writes ``results/projection.json`` and ``.md``.

    python benchmarks/bench_projection.py [--segments 1000000] [--blocks 3] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time

import _common as C
import numpy as np


def library_projection(vox, samples: np.ndarray) -> np.ndarray:
    """The library's own projection step, ``Voxelizer.project``."""
    return vox.project(samples)


def matmul_inputs(vox, samples: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The same product on contiguous operands: (nvox*nch, nsamples) @ (nsamples, cols)."""
    nvox, nch, ns = samples.shape
    return [(np.ascontiguousarray(samples).reshape(nvox * nch, ns), np.ascontiguousarray(vox.fit))]


def flops(pairs: list[tuple[np.ndarray, np.ndarray]]) -> int:
    return sum(2 * a.shape[0] * a.shape[1] * m.shape[1] for a, m in pairs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segments", type=int, default=1_000_000)
    ap.add_argument("--blocks", type=int, default=3, help="busiest blocks to measure")
    ap.add_argument("--repeats", type=int, default=5)
    a = C.parse_args(ap, {"segments": 3000, "blocks": 1, "repeats": 2})

    from avrcl.jobs.jobfile import job_from_dict
    from avrcl.jobs.pipeline import partition_job
    from avrcl.ocl import get_runtime
    from avrcl.store import StoreWriter, pack_coefficients, write_block
    from avrcl.voxelize.block import truncate_block
    from avrcl.voxelize.voxelizer import voxelizer_for

    mach = C.machine()
    inp = C.dataset("dark-current", a.segments)
    C.SCRATCH.mkdir(parents=True, exist_ok=True)
    work = tempfile.mkdtemp(prefix="proj-", dir=C.SCRATCH)
    # Two scenes: the preset's headlights (colour even in V: hemisphere samples and the
    # even orders only, written into the full SH layout) and a world-fixed sun (every
    # order of colour, the full layout straight from the GEMM).
    scenes = {
        "headlight": {"preset": "dark-current"},
        "world": {"preset": "dark-current", "lights": [
            {"kind": "ambient", "color": [0.2, 0.2, 0.2]},
            {"kind": "directional", "frame": "world", "direction": [0.3, 0.2, 1.0], "color": [1, 1, 1]}]},
    }
    rows, md = [], []
    try:
        for scene_name, scene in scenes.items():
            job = job_from_dict({"job": {"output": f"{work}/{scene_name}.avr"}, "inputs": [{"path": str(inp)}],
                                 "scene": scene, "grid": {"resolution": 256},
                                 # the preset's headlights pick Funk-Hecke by default, which
                                 # has no projection step: force the sampled path here
                                 "sh": {"method": "sampled"}})
            part = partition_job(job)
            from avrcl.partition import open_partition

            man = open_partition(job.workdir)
            vox = voxelizer_for(job.scene, man.grid, get_runtime())
            assert vox.method == "sampled", vox.method
            StoreWriter.create(f"{work}/{scene_name}.avr", [man.grid.to_dict()], list(job.scene.line_types),
                               ["area", "r", "g", "b", "od"][: vox.nch], job.scene.sh.order, job.scene.precision)
            sizes = {b.key: len(man.read_block(b.key)) for b in man.blocks}
            keys = sorted(sizes, key=lambda k: -sizes[k])[: a.blocks]
            del part
            for key in keys:
                segs = man.read_block(key)
                segs = segs[segs["type"] == 0]
                vox.coefficients(segs[:100], key)  # warm-up: compile
                step: dict[str, list[float]] = {k: [] for k in ("clip", "light", "project", "truncate", "pack", "write")}
                for _ in range(a.repeats):
                    t = time.perf_counter()
                    sub = vox.clipper.clip(segs, key)
                    step["clip"].append(time.perf_counter() - t)
                    t = time.perf_counter()
                    samples = vox.light.run(sub.voxel_offsets, sub.tangents, sub.lengths, sub.radii, sub.materials)
                    step["light"].append(time.perf_counter() - t)
                    t = time.perf_counter()
                    coeffs = library_projection(vox, samples)
                    step["project"].append(time.perf_counter() - t)
                    t = time.perf_counter()
                    mask = truncate_block(coeffs, job.scene)
                    step["truncate"].append(time.perf_counter() - t)
                    t = time.perf_counter()
                    packed = pack_coefficients(sub.voxel_ids, coeffs, mask, vox.coeff_cols)
                    step["pack"].append(time.perf_counter() - t)
                    t = time.perf_counter()
                    write_block(f"{work}/{scene_name}.avr", 0, 0, key, sub.voxel_ids, *packed, job.scene.precision)
                    step["write"].append(time.perf_counter() - t)
                nvox = samples.shape[0]
                pairs = matmul_inputs(vox, samples)

                def baseline(pairs=pairs):
                    return [a_ @ m_ for a_, m_ in pairs]

                lib_s, lib_out = C.repeat(lambda samples=samples, vox=vox: library_projection(vox, samples), a.repeats)
                mm_s, mm_out = C.repeat(baseline, a.repeats)
                # Same numbers either way (the same product; under headlights the library
                # returns the even orders' columns, vox.coeff_cols, as the GEMM makes them).
                ref = lib_out[:, 1:-1]
                got = mm_out[0].reshape(nvox, vox.nch, -1)[:, 1:-1]
                agree = float(np.max(np.abs(ref - got)) / (np.max(np.abs(ref)) + 1e-300))
                fl = flops(pairs)
                entry = {
                    "scene": scene_name, "block": list(key), "segments": len(segs), "subsegments": len(sub.tangents), "voxels": nvox,
                    "samples_shape": list(samples.shape), "samples_dtype": str(samples.dtype),
                    "matrices": [list(m.shape) for _, m in pairs], "flops": fl,
                    "library_seconds": C.stats(lib_s), "library_voxels_per_s": C.rate_stats(lib_s, nvox),
                    "library_gflops": C.rate_stats(lib_s, fl / 1e9),
                    "matmul_seconds": C.stats(mm_s), "matmul_voxels_per_s": C.rate_stats(mm_s, nvox),
                    "matmul_gflops": C.rate_stats(mm_s, fl / 1e9),
                    "ratio_library_over_matmul": C.stats(mm_s)["median"] / C.stats(lib_s)["median"],
                    "max_rel_diff": agree,
                    "block_steps_seconds": {k: C.stats(v) for k, v in step.items()},
                    "loadavg": C.loadavg(),
                }
                rows.append(entry)
                print(json.dumps(entry), file=sys.stderr, flush=True)
                st = entry["block_steps_seconds"]
                md.append([scene_name, str(tuple(key)), nvox, entry["library_voxels_per_s"]["median"] / 1e3,
                           entry["matmul_voxels_per_s"]["median"] / 1e3, entry["ratio_library_over_matmul"],
                           *(st[k]["median"] * 1e3 for k in ("clip", "light", "project", "truncate", "pack", "write"))])
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = C.md_table(["scene", "block", "voxels", "library kvox/s", "matmul kvox/s", "ratio (target >= 0.7)",
                       "clip ms", "light ms", "project ms", "truncate ms", "pack ms", "write ms"], md)
    C.write_results("projection", {"machine": mach, "scene": "dark-current", "segments": a.segments,
                                   "resolution": 256, "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
