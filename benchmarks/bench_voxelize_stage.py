"""The voxelize stage alone, this tree against an earlier commit: every block of one
partition voxelized and written in one process, as one pool worker does it.

A job's wall time mixes the partition, the workers' start and the machine's load on
two cores; this isolates the per-block work (read, clip, light, truncate, pack,
write). Once, with this tree, the dark-current input (``_common.dataset``, the preset's
scene, 256^3) is partitioned (``avrcl.jobs.pipeline.partition_job``). Then a child
process of each variant (this tree from a copy in the wheel layout, ``--before COMMIT``
extracted with ``git archive``; as in ``bench_before_after.py``), with PoCL on
``--threads`` threads and one BLAS thread (a worker's share of two cores under two
workers), builds its voxelizer on one block, then runs
``avrcl.jobs.pipeline.voxelize_block`` over every block into a fresh store folder,
timing the loop: wall, CPU (user and system) and minor page faults. The variants
alternate round by round, so that drifts in the machine's load hit both; the block
files' sha256 (in path order) must agree between them. Writes
``results/<--out-name>.json`` and ``.md``.

    python benchmarks/bench_voxelize_stage.py --before f873e01 [--segments 10000000] [--rounds 5]
    python benchmarks/bench_voxelize_stage.py --before f873e01 --light sun:0.3,-0.5,0.8   # the sampled path
    python benchmarks/bench_voxelize_stage.py --smoke      # 3000 segments against HEAD, seconds
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import _common as C


def make_partition(inp: str, folder: str, lights: list[str]) -> None:
    """Child: the job's partition, under ``folder``."""
    from avrcl.jobs.pipeline import partition_job

    d = Path(folder)
    job = C.preset_job(inp, str(d / "unused.avr"), lights, str(d / "parts"))
    part = partition_job(job)
    print(json.dumps({"blocks": len(part.tasks), "segments": part.n_segments}))


def voxelize_all(inp: str, folder: str, lights: list[str]) -> None:
    """Child: every block of the partition voxelized and written, timed."""
    import resource

    from avrcl.jobs.pipeline import voxelize_block
    from avrcl.ocl import get_runtime
    from avrcl.partition import open_partition

    d = Path(folder)
    out = Path(tempfile.mkdtemp(prefix="stage-", dir=d))
    job = C.preset_job(inp, str(out / "s.avr"), lights, str(d / "parts"))
    Path(job.output).mkdir()
    rt = get_runtime()
    keys = [b.key for b in open_partition(job.workdir).blocks]
    first = min(keys, key=lambda k: open_partition(job.workdir).block(k).segments)
    voxelize_block(job, first, rt, durable=False)  # the voxelizer built, its kernels loaded
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for k in keys:
        voxelize_block(job, k, rt, durable=False)
    wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    h = hashlib.sha256()
    for p in sorted(Path(job.output).rglob("*.npz")):
        h.update(str(p.relative_to(job.output)).encode())
        h.update(p.read_bytes())
    shutil.rmtree(out)
    print(json.dumps({"wall_s": wall, "user_s": r1.ru_utime - r0.ru_utime, "sys_s": r1.ru_stime - r0.ru_stime,
                      "minor_faults": r1.ru_minflt - r0.ru_minflt, "blocks": len(keys), "digest": h.hexdigest()}))


KEYS = ("wall_s", "user_s", "sys_s", "minor_faults")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--partition-child":
        return make_partition(sys.argv[2], sys.argv[3], json.loads(sys.argv[4]))
    if len(sys.argv) > 1 and sys.argv[1] == "--voxelize-child":
        return voxelize_all(sys.argv[2], sys.argv[3], json.loads(sys.argv[4]))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", metavar="COMMIT", help="required (with --smoke: HEAD)")
    ap.add_argument("--segments", type=int, default=10_000_000)
    ap.add_argument("--rounds", type=int, default=5, help="alternating rounds (one child per variant each)")
    ap.add_argument("--threads", type=int, default=1, help="PoCL threads of each child (default 1, a worker's)")
    ap.add_argument("--light", action="append", default=[], metavar="TEXT",
                    help="the scene's lights as `avrcl preprocess --light` takes them (default: the preset's "
                         "headlight); sun:X,Y,Z gives the sampled path")
    ap.add_argument("--out-name", default="voxelize_stage")
    a = C.parse_args(ap, {"before": "HEAD", "segments": 3000, "rounds": 1})
    if not a.before:
        ap.error("--before COMMIT is required")
    mach = C.machine()
    inp = str(C.dataset("dark-current", a.segments))
    C.SCRATCH.mkdir(parents=True, exist_ok=True)
    me = str(Path(__file__).resolve())
    with tempfile.TemporaryDirectory(prefix="avrcl-vs-") as tmp, \
            tempfile.TemporaryDirectory(prefix="vs-parts-", dir=C.SCRATCH) as work:
        (Path(tmp) / "before").mkdir()
        trees = {"before": str(C.extract_commit(a.before, Path(tmp) / "before")),
                 "after": str(C.copy_tree(Path(tmp) / "after"))}
        cwd = tempfile.gettempdir()  # not the repository: PYTHONPATH decides which avrcl runs
        base = {**os.environ, "POCL_MAX_PTHREAD_COUNT": str(a.threads), "OPENBLAS_NUM_THREADS": "1"}
        info = json.loads(C.run_measured([C.PYTHON, me, "--partition-child", inp, work, json.dumps(a.light)],
                                         cwd=cwd, env={**base, "PYTHONPATH": trees["after"]})["stdout"])
        got: dict[str, dict[str, list]] = {v: {k: [] for k in (*KEYS, "digest")} for v in trees}
        for _ in range(a.rounds):
            for variant, tree in trees.items():
                r = json.loads(C.run_measured([C.PYTHON, me, "--voxelize-child", inp, work, json.dumps(a.light)],
                                              cwd=cwd, env={**base, "PYTHONPATH": tree})["stdout"])
                for k in got[variant]:
                    got[variant][k].append(r[k])
    entry: dict = {"segments": a.segments, "lights": a.light, "threads": a.threads, **info, "loadavg": C.loadavg()}
    for variant, g in got.items():
        entry[variant] = {k: C.stats(g[k]) for k in KEYS} | {"store_sha256": sorted(set(g["digest"]))}
    entry["same_stores"] = entry["before"]["store_sha256"] == entry["after"]["store_sha256"]
    # per round, before over after: the pairs share the machine's state of that moment
    pairs = [b / x for b, x in zip(got["before"]["wall_s"], got["after"]["wall_s"], strict=True)]
    entry["ratio_wall_by_round"] = C.stats(pairs)
    entry["speedup_wall"] = entry["before"]["wall_s"]["median"] / entry["after"]["wall_s"]["median"]
    print(json.dumps(entry), file=sys.stderr, flush=True)

    def cell(variant: str, k: str) -> str:
        s = entry[variant][k]
        return f"{s['median']:.3f} ({s['min']:.3f}-{s['max']:.3f})" if k != "minor_faults" else f"{s['median']:.0f}"

    md = [[label, cell("before", k), cell("after", k)]
          for k, label in (("wall_s", "wall s"), ("user_s", "user CPU s"), ("sys_s", "system CPU s"),
                           ("minor_faults", "minor page faults"))]
    rr = entry["ratio_wall_by_round"]
    lit = f" under {', '.join(a.light)}" if a.light else ""
    text = (f"{a.segments} dark-current segments{lit}, {info['blocks']} blocks, one process on {a.threads} PoCL "
            f"thread(s); before {a.before}; {a.rounds} alternating rounds, median (min-max). Wall before/after "
            f"{entry['speedup_wall']:.3f} (by round {rr['median']:.3f}, {rr['min']:.3f}-{rr['max']:.3f}). "
            f"Stores byte-identical: {entry['same_stores']}.\n\n"
            + C.md_table(["", "before", "after"], md))
    C.write_results(a.out_name, {"machine": mach, "before": a.before, "rounds": a.rounds, "results": [entry]}, text)
    print(text)


if __name__ == "__main__":
    main()
