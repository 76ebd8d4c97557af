"""The clip's chain, old against new: pyopencl's list builder and RadixSort on the device
(the old chain); the list builder and numpy's stable 16-bit radix argsort on the host;
one walk into bounded slots (``clip_bound``, ``clip_write_slots``) and the host's
argsort; the same with the walk 8 segments a work-item as vectors
(``clip_write_slots_x8``); and that walk grouped by ``clip_group_serial`` (one work-item,
a counting sort) instead of the host's argsort (the chain CPU devices use now).

On the busiest blocks of the dark-current scene (``--segments``, 256^3 grid, 32^3
blocks, one line type at a time as the voxelizer clips them) the same block is
clipped by five clippers, ``Clipper(host_sort=False)``, ``Clipper(single_walk=False)``,
``Clipper(vector_walk=False)``, ``Clipper(serial_group=False)`` and ``Clipper()`` (on a
CPU device; the last three with ``host_sort=True`` made explicit), alternating repeat by repeat; ``clip_device`` end to end (upload, list builder,
grouping, gather, heads; the result stays on the device) and each step apart
(``timings=``, which waits after each step). Every result is compared with the old
chain's field by field, byte for byte; ``speedup_over_old`` is each variant's median
time against the old chain's in the same run. Also the synthetic block of ``bench_clip.py``. Writes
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

VARIANTS = {"old": {"host_sort": False}, "builder_argsort_host": {"host_sort": True, "single_walk": False},
            "single_walk_argsort_host": {"host_sort": True, "single_walk": True, "vector_walk": False},
            "single_walk_x8_argsort_host": {"host_sort": True, "single_walk": True, "serial_group": False},
            "single_walk_x8_serial_group": {"host_sort": True, "single_walk": True}}


def same(a, *others) -> bool:
    from avrcl.voxelize.pieces import Subsegments

    return all(getattr(a, f).dtype == getattr(b, f).dtype and getattr(a, f).tobytes() == getattr(b, f).tobytes()
               for b in others for f in Subsegments.__dataclass_fields__)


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
    old = C.stats(secs["old"])["median"]
    return {
        "block": list(key), "segments": len(segs), "subsegments": pieces, "identical": identical,
        "variants": {v: {"seconds": C.stats(secs[v]), "subsegments_per_s": C.rate_stats(secs[v], pieces),
                         "segments_per_s": C.rate_stats(secs[v], len(segs)),
                         "steps_seconds": {k: C.stats(x) for k, x in steps[v].items()},
                         "speedup_over_old": old / C.stats(secs[v])["median"]} for v in clippers},
        "loadavg": C.loadavg(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segments", type=int, default=10_000_000)
    ap.add_argument("--blocks", type=int, default=4, help="busiest blocks to measure")
    ap.add_argument("--synthetic", type=int, default=1_000_000, help="segments of the bench_clip.py block (0: none)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out-name", default="clip_sort")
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
        for v, r in entry["variants"].items():
            sec, st = r["seconds"], r["steps_seconds"]
            md.append([label, str(tuple(entry["block"])), entry["segments"], entry["subsegments"], v,
                       f"{r['subsegments_per_s']['median'] / 1e6:.2f} ({r['subsegments_per_s']['min'] / 1e6:.2f}"
                       f"-{r['subsegments_per_s']['max'] / 1e6:.2f})", r["segments_per_s"]["median"] / 1e6,
                       f"{sec['median'] * 1e3:.1f} ({sec['min'] * 1e3:.1f}-{sec['max'] * 1e3:.1f})",
                       st["build_lists"]["median"] * 1e3, st["sort"]["median"] * 1e3,
                       st["gather_heads"]["median"] * 1e3, r["speedup_over_old"],
                       "yes" if entry["identical"] else "NO"])

    if a.synthetic:
        grid = {"origin": (10.0, -20.0, 5.0), "voxel_size": 0.1, "dims": (32, 32, 32), "block_size": 32}
        clippers = {v: Clipper(rt, grid, **kw) for v, kw in VARIANTS.items()}
        record("synthetic", measure(clippers, q, make_block(a.synthetic, grid), (0, 0, 0), a.repeats))

    inp = C.dataset("dark-current", a.segments)
    C.SCRATCH.mkdir(parents=True, exist_ok=True)
    work = tempfile.mkdtemp(prefix="clipsort-", dir=C.SCRATCH)
    try:
        job = job_from_dict({"job": {"output": f"{work}/s.avr"}, "inputs": [{"path": str(inp)}],
                             "scene": {"preset": "dark-current"}, "grid": {"resolution": 256}})
        partition_job(job)
        man = open_partition(job.workdir)
        clippers = {v: Clipper(rt, man.grid, man.grid.block_size, **kw) for v, kw in VARIANTS.items()}
        sizes = {b.key: b.segments for b in man.blocks}  # the manifest's counts: no block read to rank them
        for key in sorted(sizes, key=lambda k: -sizes[k])[: a.blocks]:
            segs = man.read_block(key)
            t0 = np.unique(segs["type"])[0]
            record(f"dark-current {C.n_label(a.segments)}", measure(clippers, q, segs[segs["type"] == t0], key, a.repeats))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    text = C.md_table(["input", "block", "segments", "subsegments", "chain", "M subseg/s median (min-max)",
                       "M seg/s", "ms median (min-max)", "lists/walk ms", "grouping ms", "gather+heads ms",
                       "old/this", "byte-identical"], md)
    C.write_results(a.out_name, {"machine": mach, "segments": a.segments, "resolution": 256,
                                  "variants": {v: f"Clipper(**{kw})" for v, kw in VARIANTS.items()},
                                  "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
