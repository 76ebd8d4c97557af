"""Per-block voxelize time with and without the host round trip between clipping and lighting.

``Voxelizer.coefficients`` on the busiest blocks of a 10^6-segment dark-current
partition (256^3 voxels, 32^3 blocks, the preset's headlight scene): the host path
(``passthrough=False``: clip, copy the pieces to the host, validate and re-pack them
there, upload again) against the device path (``passthrough=True``: pack.cl on the
clipper's device arrays), timed alternately in the same run, median/min/max over
repeats. Two methods: Funk-Hecke (what the preset resolves to) and the sampled path
(``method = "sampled"``, no preset uses it by default). Also per block: the clip alone
(``clip_device``) and the download alone (``DeviceSubsegments.get``), which bound what
the round trip can cost, and the largest coefficient difference between the paths.
Writes ``results/passthrough.json`` and ``.md``.

    python benchmarks/bench_passthrough.py [--segments 1000000] [--blocks 4] [--repeats 5] [--workdir /tmp/pt]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import _common as C
import numpy as np


def make_partition(workdir: Path, n: int, resolution: int, block_size: int):
    """Generate dark-current segments and partition them (reused when present)."""
    from avrcl.jobs.jobfile import job_from_dict
    from avrcl.jobs.pipeline import partition_job

    workdir.mkdir(parents=True, exist_ok=True)
    src = workdir / f"dark-current-{n}.npy"
    if not src.exists():
        subprocess.run(C.avrcl_cmd("generate", "dark-current", "-n", str(n), "--seed", "1", "-o", str(src)),
                       check=True, capture_output=True)
    d = {"job": {"name": "bench-passthrough", "output": str(workdir / f"dc-{n}.avr")},
         "inputs": [{"path": str(src)}],
         "grid": {"resolution": resolution, "block_size": block_size},
         "scene": {"preset": "dark-current"},
         "resources": {"workers": 1}}
    job = job_from_dict(d, workdir)
    partition_job(job)
    return job


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segments", type=int, default=1_000_000)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--block-size", type=int, default=32)
    ap.add_argument("--blocks", type=int, default=4, help="busiest blocks to time")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--methods", nargs="+", default=["funk-hecke", "sampled"])
    ap.add_argument("--workdir", default=None, help="where the input and its partition are kept (default $AVRCL_BENCH_DIR/passthrough)")
    a = C.parse_args(ap, {"segments": 3000, "resolution": 64, "blocks": 2, "repeats": 2})
    if a.workdir is None:
        a.workdir = str(C.SCRATCH / "passthrough")

    from avrcl.ocl import get_runtime
    from avrcl.partition import open_partition
    from avrcl.voxelize.voxelizer import Voxelizer

    mach = C.machine()
    job = make_partition(Path(a.workdir), a.segments, a.resolution, a.block_size)
    man = open_partition(job.workdir)
    busiest = sorted(man.blocks, key=lambda b: -b.segments)[: a.blocks]
    rows, md = [], []
    for method in a.methods:
        scene = job.scene.with_(sh=replace(job.scene.sh, method=method))
        host = Voxelizer(scene, man.grid, get_runtime(), passthrough=False)
        dev = Voxelizer(scene, man.grid, get_runtime(), passthrough=True)
        q = dev.rt.queue
        for b in busiest:
            segs = man.read_block(b.key)
            ids_h, c_h = host.coefficients(segs, b.key)  # warm-up: compiles, grows the pools
            ids_d, c_d = dev.coefficients(segs, b.key)
            assert np.array_equal(ids_h, ids_d)
            scale = np.abs(c_h).max(axis=2, keepdims=True)
            diff = float(np.max(np.abs(c_d - c_h) / np.where(scale > 0, scale, 1.0))) if len(c_h) else 0.0
            t_host, t_dev, t_clip, t_get = [], [], [], []
            for _ in range(a.repeats):  # alternate, so both see the same load
                for v, out in ((host, t_host), (dev, t_dev)):
                    q.finish()
                    t0 = time.perf_counter()
                    v.coefficients(segs, b.key)
                    out.append(time.perf_counter() - t0)
                q.finish()
                t0 = time.perf_counter()
                dsub = dev.clipper.clip_device(segs, b.key)
                q.finish()
                t1 = time.perf_counter()
                dsub.get()
                t_get.append(time.perf_counter() - t1)
                t_clip.append(t1 - t0)
            entry = {
                "method": dev.method,
                "block": list(b.key),
                "segments": int(len(segs)),
                "pieces": int(len(dsub)),
                "voxels": int(len(ids_h)),
                "seconds_host_path": C.stats(t_host),
                "seconds_device_path": C.stats(t_dev),
                "seconds_clip_device_only": C.stats(t_clip),
                "seconds_download_only": C.stats(t_get),
                "speedup_median": float(np.median(t_host) / np.median(t_dev)),
                "max_diff_over_voxel_channel_max": diff,
                "loadavg": C.loadavg(),
            }
            rows.append(entry)
            print(json.dumps(entry), file=sys.stderr, flush=True)
            sh_, sd = entry["seconds_host_path"], entry["seconds_device_path"]
            md.append([dev.method, "_".join(map(str, b.key)), len(segs), len(dsub), len(ids_h),
                       f"{sh_['median'] * 1e3:.1f} ({sh_['min'] * 1e3:.1f}-{sh_['max'] * 1e3:.1f})",
                       f"{sd['median'] * 1e3:.1f} ({sd['min'] * 1e3:.1f}-{sd['max'] * 1e3:.1f})",
                       entry["speedup_median"], entry["seconds_clip_device_only"]["median"] * 1e3,
                       entry["seconds_download_only"]["median"] * 1e3, diff])
    text = C.md_table(["method", "block", "segments", "pieces", "voxels", "host path ms median (min-max)",
                       "device path ms median (min-max)", "host/device", "clip only ms", "download only ms",
                       "max diff / scale"], md)
    C.write_results("passthrough", {
        "machine": mach,
        "data": f"dark-current, {a.segments} segments, {a.resolution} voxels on the longest axis, "
                f"{a.block_size}^3 blocks; the {a.blocks} busiest blocks",
        "repeats": a.repeats,
        "results": rows,
    }, text)
    print(text)


if __name__ == "__main__":
    main()
