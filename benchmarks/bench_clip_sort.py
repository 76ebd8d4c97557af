"""The clip's grouping by voxel: pyopencl's RadixSort on the device (the old chain)
against numpy's stable 16-bit radix argsort on the host (the chain CPU devices use now).

On the busiest blocks of the dark-current scene (``--segments``, 256^3 grid, 32^3
blocks, one line type at a time as the voxelizer clips them) the same block is
clipped by two clippers, ``Clipper(host_sort=False)`` and ``Clipper(host_sort=True)``,
alternating repeat by repeat; ``clip_device`` end to end (upload, list builder,
grouping, gather, heads; the result stays on the device) and each step apart
(``timings=``, which waits after each step). Every result of both is compared field
by field, byte for byte. Also the synthetic block of ``bench_clip.py``. Writes
``results/clip_sort.json`` and ``.md``.

    python benchmarks/bench_clip_sort.py [--segments 10000000] [--blocks 4] [--repeats 5]
    python benchmarks/bench_clip_sort.py --smoke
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
from bench_clip import make_block

VARIANTS = {"radix_sort_device": False, "argsort_host": True}


def same(a, b) -> bool:
    from avrcl.voxelize.clip import Subsegments

    return all(getattr(a, f).dtype == getattr(b, f).dtype and getattr(a, f).tobytes() == getattr(b, f).tobytes()
               for f in Subsegments.__dataclass_fields__)


def measure(clippers, q, segs, key, repeats: int) -> dict:
    secs: dict[str, list[float]] = {v: [] for v in clippers}
    steps: dict[str, dict[str, list[float]]] = {v: {} for v in clippers}
    outs = {v: c.clip(segs, key) for v, c in clippers.items()}  # warm the pools; compare
    identical = same(*outs.values())
    pieces = len(next(iter(outs.values())))
    for _ in range(repeats):
        for v, c in clippers.items():  # alternating
            q.finish()
            t = time.perf_counter()
            c.clip_device(segs, key)
            q.finish()
            secs[v].append(time.perf_counter() - t)
            timings: dict[str, float] = {}
            q.finish()
            c.clip_device(segs, key, timings=timings)
            for k, x in timings.items():
                steps[v].setdefault(k, []).append(x)
    old, new = (C.stats(secs[v])["median"] for v in VARIANTS)
    return {
        "block": list(key), "segments": len(segs), "subsegments": pieces, "identical": identical,
        "variants": {v: {"seconds": C.stats(secs[v]), "subsegments_per_s": C.rate_stats(secs[v], pieces),
                         "segments_per_s": C.rate_stats(secs[v], len(segs)),
                         "steps_seconds": {k: C.stats(x) for k, x in steps[v].items()}} for v in clippers},
        "speedup_new_over_old": old / new,
        "loadavg": C.loadavg(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segments", type=int, default=10_000_000)
    ap.add_argument("--blocks", type=int, default=4, help="busiest blocks to measure")
    ap.add_argument("--synthetic", type=int, default=1_000_000, help="segments of the bench_clip.py block (0: none)")
    ap.add_argument("--repeats", type=int, default=5)
    a = C.parse_args(ap, {"segments": 3000, "blocks": 1, "synthetic": 2000, "repeats": 2})

    from avrcl.jobs.jobfile import job_from_dict
    from avrcl.jobs.pipeline import partition_job
    from avrcl.ocl import get_runtime
    from avrcl.partition import open_partition
    from avrcl.voxelize.clip import Clipper

    mach = C.machine()
    rt = get_runtime()
    q = rt.queue
    rows, md = [], []

    def record(label: str, entry: dict) -> None:
        rows.append({"input": label, **entry})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
        o, n = (entry["variants"][v] for v in VARIANTS)
        md.append([label, str(tuple(entry["block"])), entry["segments"], entry["subsegments"],
                   o["subsegments_per_s"]["median"] / 1e6, n["subsegments_per_s"]["median"] / 1e6,
                   f"{o['seconds']['median'] * 1e3:.1f} ({o['seconds']['min'] * 1e3:.1f}-{o['seconds']['max'] * 1e3:.1f})",
                   f"{n['seconds']['median'] * 1e3:.1f} ({n['seconds']['min'] * 1e3:.1f}-{n['seconds']['max'] * 1e3:.1f})",
                   o["steps_seconds"]["build_lists"]["median"] * 1e3, o["steps_seconds"]["sort"]["median"] * 1e3,
                   n["steps_seconds"]["sort"]["median"] * 1e3, entry["speedup_new_over_old"],
                   "yes" if entry["identical"] else "NO"])

    if a.synthetic:
        grid = {"origin": (10.0, -20.0, 5.0), "voxel_size": 0.1, "dims": (32, 32, 32), "block_size": 32}
        clippers = {v: Clipper(rt, grid, host_sort=hs) for v, hs in VARIANTS.items()}
        record("synthetic", measure(clippers, q, make_block(a.synthetic, grid), (0, 0, 0), a.repeats))

    inp = C.dataset("dark-current", a.segments)
    C.SCRATCH.mkdir(parents=True, exist_ok=True)
    work = tempfile.mkdtemp(prefix="clipsort-", dir=C.SCRATCH)
    try:
        job = job_from_dict({"job": {"output": f"{work}/s.avr"}, "inputs": [{"path": str(inp)}],
                             "scene": {"preset": "dark-current"}, "grid": {"resolution": 256}})
        partition_job(job)
        man = open_partition(job.workdir)
        clippers = {v: Clipper(rt, man.grid, man.grid.block_size, host_sort=hs) for v, hs in VARIANTS.items()}
        sizes = {b.key: len(man.read_block(b.key)) for b in man.blocks}
        for key in sorted(sizes, key=lambda k: -sizes[k])[: a.blocks]:
            segs = man.read_block(key)
            t0 = np.unique(segs["type"])[0]
            record(f"dark-current {C.n_label(a.segments)}", measure(clippers, q, segs[segs["type"] == t0], key, a.repeats))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = C.md_table(["input", "block", "segments", "subsegments", "old M subseg/s", "new M subseg/s",
                       "old ms median (min-max)", "new ms median (min-max)", "build lists ms", "radix sort ms",
                       "host argsort ms", "old/new", "byte-identical"], md)
    C.write_results("clip_sort", {"machine": mach, "segments": a.segments, "resolution": 256,
                                  "variants": {"radix_sort_device": "Clipper(host_sort=False): pyopencl RadixSort",
                                               "argsort_host": "Clipper(host_sort=True): numpy stable argsort"},
                                  "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
