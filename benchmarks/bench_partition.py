"""Partition throughput (segments/s) against a plain sequential copy of the same bytes.

For each size, the dark-current scene's ``.npy`` input is (a) copied to a new file on
the same disk (``shutil.copyfile`` then ``fsync``: read N*32 bytes, write them once),
and (b) partitioned at 256^3 into 32^3 blocks with the given memory cap, once with
the bounds pass ``avrcl preprocess`` does when no bounds are given (the input is
read twice) and once with the bounds given (one pass), both with the default
``binning="auto"`` (the OpenCL block test, ``kernels/bin.cl``); and (c) with the bounds
given and ``binning="host"`` (numpy), the baseline of the kernel in the same run. Each partition runs in a child
process so that its peak RSS is its own. The input was just written, so both read
from the page cache: the yardstick is the disk's write path and the copy loop, the
same for both. The copy and the modes take turns, repeat by repeat, each after the
last run's output is deleted and ``os.sync()`` has committed that (this disk is
mounted with ``discard``: without it, a copy's fsync once waited for the trimming
of the partition deleted before it, 0.61 s against 0.27 s).
``ratio_copy_over_partition`` = copy time / partition time (target >= 0.5), medians.
Writes ``results/partition.json`` and ``.md``.

    python benchmarks/bench_partition.py [--sizes 1000000 10000000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import _common as C


def input_bounds(inp: Path, chunk: int = 1 << 18) -> list[list[float]]:
    """World-frame box of the segments' ends, read in chunks (outside the timed child).

    Read with ``np.fromfile``, not a memory map: the kernel's peak-RSS figure of a child
    (``ru_maxrss``) starts from its parent's peak at fork, and mapping the whole input
    here showed as ~330 MB in every partition child.
    """
    import numpy as np

    segs = np.load(inp, mmap_mode="r")
    n, dtype, offset = len(segs), segs.dtype, segs.offset
    del segs
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i in range(0, n, chunk):
        s = np.fromfile(inp, dtype=dtype, count=min(chunk, n - i), offset=offset + i * dtype.itemsize)
        for f in ("p0", "p1"):
            lo = np.minimum(lo, s[f].min(axis=0))
            hi = np.maximum(hi, s[f].max(axis=0))
    return [lo.astype(float).tolist(), hi.astype(float).tolist()]


def child(inp: str, out: str, cap: int, bounds: str, binning: str) -> None:
    """One partition in this process (``bounds``: "0" or a JSON box); prints its report as JSON."""
    import inspect

    from avrcl.partition import partition

    b = json.loads(bounds) if bounds != "0" else None
    # "auto" is the default: left out, the child also runs an older avrcl without the
    # keyword (bench_before_after.py).
    kw: dict = {} if binning == "auto" else {"binning": binning}
    if binning != "host" and "rt" in inspect.signature(partition).parameters:
        # The runtime an entry point hands the partition (an older avrcl made its own).
        from avrcl.ocl import get_runtime

        kw["rt"] = get_runtime()
    t0 = time.perf_counter()
    man = partition([inp], out, 256, 32, cap, bounds=b, overwrite=True, **kw)
    wall = time.perf_counter() - t0
    print(json.dumps({"wall_s": wall, "report": man.report.to_dict(), "blocks": len(man.keys)}))


def copy_once(src: Path, dst: Path) -> float:
    t0 = time.perf_counter()
    shutil.copyfile(src, dst)
    fd = os.open(dst, os.O_RDONLY)
    try:
        os.fsync(fd)  # the partitioner fsyncs its block files too
    finally:
        os.close(fd)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--memory-cap", type=int, default=1 << 30, help="bytes (default 1 GiB)")
    ap.add_argument("--child", nargs=4, metavar=("IN", "OUT", "BOUNDS", "BINNING"), help=argparse.SUPPRESS)
    a = C.parse_args(ap, {"sizes": [2000], "repeats": 1})
    if a.child:
        child(a.child[0], a.child[1], a.memory_cap, a.child[2], a.child[3])
        return
    mach = C.machine()
    rows, md = [], []
    for n in a.sizes:
        inp = C.dataset("dark-current", n)
        nbytes = inp.stat().st_size
        dst = C.SCRATCH / f"copy-{n}.bin"
        box = json.dumps(input_bounds(inp))
        modes = (("with_bounds_pass", "0", "auto"), ("bounds_given", box, "auto"), ("bounds_given_host", box, "host"))
        out = C.SCRATCH / f"part-{n}"
        copy_s: list[float] = []
        runs: dict[str, list[dict]] = {m: [] for m, _, _ in modes}
        # Round-robin: each repeat runs the copy and every mode once, so a drift in the
        # machine's load or disk state falls on all of them alike.
        for _ in range(a.repeats):
            dst.unlink(missing_ok=True)  # a fresh file each time, as the partition's are
            shutil.rmtree(out, ignore_errors=True)
            os.sync()  # the deletions' journal commit (and discards) before, not inside, the timing
            copy_s.append(copy_once(inp, dst))
            for mode, bounds, binning in modes:
                # A fresh output each time: replacing the last run's partition would time
                # its deletion too, which the copy does not pay.
                dst.unlink(missing_ok=True)
                shutil.rmtree(out, ignore_errors=True)
                os.sync()
                r = C.run_measured([C.PYTHON, __file__, "--memory-cap", str(a.memory_cap), "--child",
                                    str(inp), str(out), bounds, binning])
                rep = json.loads(r["stdout"])
                runs[mode].append({"wall_s": rep["wall_s"], "process_wall_s": r["wall_s"],
                                   "max_rss": r["max_process_rss_bytes"], "copies": rep["report"]["copies_written"],
                                   "blocks": rep["blocks"], "binning": rep["report"].get("binning")})
        shutil.rmtree(out, ignore_errors=True)
        dst.unlink(missing_ok=True)
        entry: dict = {"segments": n, "input_bytes": nbytes, "copy": {"seconds": C.stats(copy_s),
                       "bytes_per_s": C.rate_stats(copy_s, nbytes)}}
        for mode, _, _ in modes:
            rs = runs[mode]
            secs = [x["wall_s"] for x in rs]
            entry[mode] = {
                "seconds": C.stats(secs),
                "segments_per_s": C.rate_stats(secs, n),
                "input_bytes_per_s": C.rate_stats(secs, nbytes),
                "copies_written": rs[0]["copies"],
                "blocks": rs[0]["blocks"],
                "peak_rss_bytes": max(x["max_rss"] for x in rs),
                "ratio_copy_over_partition": C.stats(copy_s)["median"] / C.stats(secs)["median"],
                "process_seconds": C.stats([x["process_wall_s"] for x in rs]),
                "binning": rs[0]["binning"],
            }
        entry["memory_cap_bytes"] = a.memory_cap
        entry["loadavg"] = C.loadavg()
        rows.append(entry)
        print(json.dumps(entry), file=sys.stderr, flush=True)
        entry["host_over_device_bounds_given"] = (entry["bounds_given_host"]["seconds"]["median"]
                                                  / entry["bounds_given"]["seconds"]["median"])
        for mode, _, _ in modes:
            e = entry[mode]
            sec, cp = e["seconds"], entry["copy"]["seconds"]
            md.append([C.n_label(n), mode, (e["binning"] or "host").split(" (")[0],
                       f"{sec['median']:.3f} ({sec['min']:.3f}-{sec['max']:.3f})", e["segments_per_s"]["median"] / 1e6,
                       f"{cp['median']:.3f} ({cp['min']:.3f}-{cp['max']:.3f})", e["ratio_copy_over_partition"],
                       e["peak_rss_bytes"] / 2**20, a.memory_cap / 2**20])
    text = C.md_table(["segments", "mode", "binning", "partition s, median (min-max)", "Msegments/s",
                       "plain copy s, median (min-max)", "copy/partition (target >= 0.5)", "peak RSS MiB",
                       "cap MiB"], md)
    C.write_results("partition", {"machine": mach, "scene": "dark-current", "resolution": 256, "block_size": 32,
                                  "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
