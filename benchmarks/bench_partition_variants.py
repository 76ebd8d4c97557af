"""The partition's design choices, switched one at a time, and where its CPU goes.

10M dark-current segments at 256^3 into 32^3 blocks, bounds given, 1 GiB cap, each
run a fresh process and a fresh output, the variants taking turns repeat by repeat:

* ``default``: as shipped (OpenCL block test, ``sync_file_range`` writeback);
* ``fdatasync``: writeback by ``fdatasync`` every MiB (``partition._SFR = None``, the
  fallback where ``sync_file_range`` is missing);
* ``host``: ``binning="host"`` (numpy);
* ``pocl_1_thread``: ``POCL_MAX_PTHREAD_COUNT=1``;
* ``max_open_64``: ``max_open_files=64`` (the default before it became 256, a job
  file's default; here 72 blocks, so the LRU of handles reopens files).

With ``--threads``, one more run of the default records per stage the CPU seconds of
the thread that ran it (``time.thread_time`` around each call) against its wall time,
and the process's user and system CPU. Writes ``results/partition_variants.json``
and ``.md``.

    python benchmarks/bench_partition_variants.py [--repeats 6] [--threads]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

import _common as C

VARIANTS = {
    "default": ({}, {}),
    "fdatasync": ({"sfr": "off"}, {}),
    "host": ({"binning": "host"}, {}),
    "pocl_1_thread": ({}, {"POCL_MAX_PTHREAD_COUNT": "1"}),
    "max_open_64": ({"max_open_files": 64}, {}),
}


def _wrap(obj, name: str, label: str, acc: dict) -> None:  # type: ignore[no-untyped-def]
    f = getattr(obj, name)

    def timed(*a, **k):  # type: ignore[no-untyped-def]
        c0, w0 = time.thread_time(), time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            d = acc.setdefault(label, [0.0, 0.0])
            d[0] += time.thread_time() - c0
            d[1] += time.perf_counter() - w0

    setattr(obj, name, timed)


def child(inp: str, out: str, bounds: str, opts: str, threads: bool) -> None:
    import resource

    import avrcl.partition as P

    o = json.loads(opts)
    if o.get("sfr") == "off":
        P._SFR = None
    acc: dict[str, list[float]] = {}
    if threads:
        _wrap(P, "_warm_runtime", "import pyopencl, context (opencl thread)", acc)
        _wrap(P, "_bin_kernel", "kernel build (opencl thread)", acc)
        _wrap(P.BinKernel, "keys", "block keys on the device (read-ahead thread)", acc)
        _wrap(P._ChunkBinner, "bin", "binning: sort and gather (main thread)", acc)
        _wrap(P._BlockWriter, "hash_runs", "block xxh3 (main thread)", acc)
        _wrap(P._BlockWriter, "add_runs", "appending (writer thread)", acc)
        _wrap(P._BlockWriter, "close", "closing: last writes and fsyncs (main)", acc)
        _wrap(P, "_writeback_close", "writeback starts (sync thread)", acc)
        feed = P.checksums.StreamedChecksum.feed

        def timed_feed(self, buf):  # type: ignore[no-untyped-def]
            h = self._h

            class Timed:  # the hash thread's update, timed there
                def update(self, b):  # type: ignore[no-untyped-def]
                    c0, w0 = time.thread_time(), time.perf_counter()
                    h.update(b)
                    d = acc.setdefault("input xxh3 of the chunks read (hash thread)", [0.0, 0.0])
                    d[0] += time.thread_time() - c0
                    d[1] += time.perf_counter() - w0

            self._h = Timed()
            try:
                feed(self, buf)
            finally:
                self._h = h

        P.checksums.StreamedChecksum.feed = timed_feed
        reader = P.read_chunks

        def read_chunks(*a, **k):  # type: ignore[no-untyped-def]
            it = reader(*a, **k)
            while True:
                c0, w0 = time.thread_time(), time.perf_counter()
                try:
                    ch = next(it)
                except StopIteration:
                    return
                d = acc.setdefault("reading (read-ahead thread)", [0.0, 0.0])
                d[0] += time.thread_time() - c0
                d[1] += time.perf_counter() - w0
                yield ch

        P.read_chunks = read_chunks
    kw = {k: o[k] for k in ("binning", "max_open_files") if k in o}
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    man = P.partition([inp], out, 256, 32, 1 << 30, bounds=json.loads(bounds), overwrite=True, **kw)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"wall_s": wall, "binning": man.report.binning, "user_s": r1.ru_utime - r0.ru_utime,
                      "sys_s": r1.ru_stime - r0.ru_stime,
                      "stages": {k: {"cpu_s": v[0], "wall_s": v[1]} for k, v in acc.items()}}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--segments", type=int, default=10_000_000)
    ap.add_argument("--threads", action="store_true", help="also the per-thread CPU of the default")
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    ap.add_argument("--child-threads", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(*a.child, threads=a.child_threads)
        return
    from bench_partition import input_bounds

    inp = C.dataset("dark-current", a.segments)
    box = json.dumps(input_bounds(inp))
    out = C.SCRATCH / "part-variants"

    def run(opts: dict, env: dict, threads: bool = False) -> dict:
        shutil.rmtree(out, ignore_errors=True)
        os.sync()  # the deletion committed (and trimmed) before the timing, as in bench_partition
        cmd = [C.PYTHON, __file__, "--child", str(inp), str(out), box, json.dumps(opts)]
        if threads:
            cmd.append("--child-threads")
        r = C.run_measured(cmd, env={**os.environ, **env})
        return json.loads(r["stdout"])

    got: dict[str, list[dict]] = {k: [] for k in VARIANTS}
    for _ in range(a.repeats):
        for name, (opts, env) in VARIANTS.items():
            got[name].append(run(opts, env))
            print(name, round(got[name][-1]["wall_s"], 3), file=sys.stderr, flush=True)
    shutil.rmtree(out, ignore_errors=True)
    res = {name: {"seconds": C.stats([x["wall_s"] for x in runs]), "binning": runs[0]["binning"],
                  "user_s": C.stats([x["user_s"] for x in runs]), "sys_s": C.stats([x["sys_s"] for x in runs])}
           for name, runs in got.items()}
    base = res["default"]["seconds"]["median"]
    for r in res.values():
        r["over_default"] = r["seconds"]["median"] / base
    doc: dict = {"machine": C.machine(), "segments": a.segments, "variants": res, "loadavg": C.loadavg()}
    rows = [[name, f"{r['seconds']['median']:.3f} ({r['seconds']['min']:.3f}-{r['seconds']['max']:.3f})",
             r["over_default"], r["user_s"]["median"], r["sys_s"]["median"]] for name, r in res.items()]
    text = C.md_table(["variant", "s, median (min-max)", "/ default", "user CPU s", "system CPU s"], rows)
    if a.threads:
        prof = [run({}, {}, threads=True) for _ in range(3)]
        best = sorted(prof, key=lambda x: x["wall_s"])[1]  # the median of three
        doc["threads"] = best
        text += "\n\nPer stage, the median of 3 profiled runs of the default " \
                f"({best['wall_s']:.3f} s wall, user {best['user_s']:.3f} s, system {best['sys_s']:.3f} s of CPU):\n\n"
        text += C.md_table(["stage (thread)", "CPU s", "wall s"],
                           [[k, v["cpu_s"], v["wall_s"]] for k, v in best["stages"].items()])
    C.write_results("partition_variants", doc, text)
    print(text)


if __name__ == "__main__":
    main()
