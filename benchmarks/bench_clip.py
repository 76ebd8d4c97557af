"""Clip throughput: subsegments (segment pieces inside one voxel) per second, on OpenCL.

One 32^3 block, segments about one voxel long with random directions (so each makes
about two pieces), ``Clipper.clip_device`` end to end (upload, list builder, grouping
by voxel: the host's argsort on CPU devices, else the device's radix sort; gather,
voxel heads; the result stays on the device) and each step apart, plus
``Clipper.clip`` with the download to host arrays. Writes ``results/clip.json``
and ``.md``.

    python benchmarks/bench_clip.py [--sizes 100000 1000000] [--repeats 5]
    python benchmarks/bench_clip.py --smoke

The steps apart come from ``Clipper.clip_device(..., timings=)``, which waits after
each step (so the steps' sum exceeds the overlapped end-to-end time).
"""

from __future__ import annotations

import argparse
import json
import sys

import _common as C
import numpy as np


def make_block(n: int, grid: dict, seed: int = 2) -> np.ndarray:
    from avrcl.core.segments import make_segments

    rng = np.random.default_rng(seed)
    h = grid["voxel_size"]
    edge = h * grid["block_size"]
    p0 = np.array(grid["origin"]) + rng.uniform(0, edge, (n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    p1 = p0 + d * h * rng.uniform(0.5, 1.5, (n, 1))  # about one voxel long
    return make_segments(p0, p1, 0.01)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--repeats", type=int, default=5)
    a = C.parse_args(ap, {"sizes": [5000], "repeats": 2})

    from avrcl.ocl import get_runtime
    from avrcl.voxelize.clip import Clipper

    mach = C.machine()
    rt = get_runtime()
    q = rt.queue
    grid = {"origin": (10.0, -20.0, 5.0), "voxel_size": 0.1, "dims": (32, 32, 32), "block_size": 32}
    clipper = Clipper(rt, grid)
    rows, md = [], []
    for n in a.sizes:
        seg = make_block(n, grid)
        clipper.clip(seg[:1000], (0, 0, 0))  # compile and warm the pools

        def end_to_end(seg=seg):
            q.finish()
            d = clipper.clip_device(seg, (0, 0, 0))
            q.finish()
            return d

        secs, dev = C.repeat(end_to_end, a.repeats)
        pieces = len(dev)
        host_secs, _ = C.repeat(lambda seg=seg: clipper.clip(seg, (0, 0, 0)), a.repeats, warmup=0)

        # the steps apart, each waited for
        steps: dict[str, list[float]] = {}
        for _ in range(a.repeats):
            q.finish()
            timings: dict[str, float] = {}
            clipper.clip_device(seg, (0, 0, 0), timings=timings)
            for k, v in timings.items():
                steps.setdefault(k, []).append(v)
        entry = {
            "segments": n,
            "subsegments": pieces,
            "seconds_device": C.stats(secs),
            "subsegments_per_s": C.rate_stats(secs, pieces),
            "segments_per_s": C.rate_stats(secs, n),
            "seconds_with_download": C.stats(host_secs),
            "subsegments_per_s_with_download": C.rate_stats(host_secs, pieces),
            "steps_seconds": {k: C.stats(v) for k, v in steps.items()},
            "loadavg": C.loadavg(),
        }
        rows.append(entry)
        print(json.dumps(entry), file=sys.stderr, flush=True)
        st = entry["steps_seconds"]
        md.append([C.n_label(n), pieces, entry["subsegments_per_s"]["median"] / 1e6,
                   entry["subsegments_per_s_with_download"]["median"] / 1e6, st["upload"]["median"] * 1e3,
                   st["build_lists"]["median"] * 1e3, st["sort"]["median"] * 1e3, st["gather_heads"]["median"] * 1e3,
                   secs and np.median(secs) * 1e3])
    text = C.md_table(["segments", "subsegments", "M subseg/s (device)", "M subseg/s (+download)", "upload ms",
                       "build lists ms", "grouping ms", "gather + heads ms", "total ms"], md)
    C.write_results("clip", {"machine": mach, "block": "32^3, segments ~1 voxel long", "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
