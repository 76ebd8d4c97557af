"""The partition's design choices, switched one at a time.

10M dark-current segments at 256^3 into 32^3 blocks, bounds given, 1 GiB cap, each
run a fresh process and a fresh output, the variants taking turns repeat by repeat:

* ``default``: as shipped (OpenCL block test, ``sync_file_range`` writeback);
* ``host``: ``binning="host"`` (numpy);
* ``pocl_1_thread``: ``POCL_MAX_PTHREAD_COUNT=1``;
* ``max_open_64``: ``max_open_files=64`` (the default before it became 256, a job
  file's default; here 72 blocks, so the LRU of handles reopens files).

Each run records the process's user and system CPU. Writes
``results/partition_variants.json`` and ``.md``.

Two measurements of earlier rounds are left out because they reached into private
names of ``avrcl/partition/`` (the benchmarks use public interfaces only, so that
they cannot rot): the ``fdatasync`` writeback variant (``partition._SFR = None``) and
``--threads`` (CPU per stage, by wrapping private functions). They come back when
``partition()`` has a public writeback switch and stage timings.

    python benchmarks/bench_partition_variants.py [--repeats 6]
    python benchmarks/bench_partition_variants.py --smoke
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
    "host": ({"binning": "host"}, {}),
    "pocl_1_thread": ({}, {"POCL_MAX_PTHREAD_COUNT": "1"}),
    "max_open_64": ({"max_open_files": 64}, {}),
}


def child(inp: str, out: str, bounds: str, opts: str) -> None:
    import resource

    import avrcl.partition as P

    o = json.loads(opts)
    kw = {k: o[k] for k in ("binning", "max_open_files") if k in o}
    if kw.get("binning") != "host":  # the runtime an entry point hands the partition
        from avrcl.ocl import get_runtime

        kw["rt"] = get_runtime()
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    man = P.partition([inp], out, 256, 32, 1 << 30, bounds=json.loads(bounds), overwrite=True, **kw)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    print(json.dumps({"wall_s": wall, "binning": man.report.binning, "user_s": r1.ru_utime - r0.ru_utime,
                      "sys_s": r1.ru_stime - r0.ru_stime}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--segments", type=int, default=10_000_000)
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    a = C.parse_args(ap, {"repeats": 1, "segments": 2000})
    if a.child:
        child(*a.child)
        return
    from bench_partition import input_bounds

    inp = C.dataset("dark-current", a.segments)
    box = json.dumps(input_bounds(inp))
    out = C.SCRATCH / "part-variants"

    def run(opts: dict, env: dict) -> dict:
        shutil.rmtree(out, ignore_errors=True)
        os.sync()  # the deletion committed (and trimmed) before the timing, as in bench_partition
        cmd = [C.PYTHON, __file__, "--child", str(inp), str(out), box, json.dumps(opts)]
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
    doc: dict = {"machine": C.machine(), "segments": a.segments, "variants": res, "loadavg": C.loadavg(),
                 "left_out": ["fdatasync writeback and per-stage thread CPU: need private names of avrcl/partition/"]}
    rows = [[name, f"{r['seconds']['median']:.3f} ({r['seconds']['min']:.3f}-{r['seconds']['max']:.3f})",
             r["over_default"], r["user_s"]["median"], r["sys_s"]["median"]] for name, r in res.items()]
    text = C.md_table(["variant", "s, median (min-max)", "/ default", "user CPU s", "system CPU s"], rows)
    C.write_results("partition_variants", doc, text)
    print(text)


if __name__ == "__main__":
    main()
