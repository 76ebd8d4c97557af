"""This tree against an earlier commit: the partition alone and the whole job, alternating.

For each size, the dark-current input (``_common.dataset``) is partitioned at 256^3 into
32^3 blocks with the bounds given (``bench_partition.py``'s child: ``partition()`` timed
inside a fresh process, a fresh output each time), and run through ``avrcl preprocess
--scene dark-current --workers 2 --memory-cap 1GiB --json`` (wall time, and the
partition and voxelize times the job reports), once with this tree's avrcl and once
with the avrcl of ``--before COMMIT`` (extracted with ``git archive``, imported through
``PYTHONPATH`` from a directory outside the repository), alternating repeat by repeat
so that drifts in the machine's load hit both. This tree runs from a copy in the same
layout (``_common.copy_tree``, uncommitted changes included), so that its own kernels
run whatever editable install the interpreter has. The stores of the two variants are
compared block by block (their coefficient files' sha256). Writes
``results/before_after.json`` and ``.md``.

    python benchmarks/bench_before_after.py --before 72ce41b [--sizes 1000000 10000000] [--repeats 3]
    python benchmarks/bench_before_after.py --before 716b079 --format tck --sizes 10000000   # .tck input
    python benchmarks/bench_before_after.py --before 716b079 --format tck --light sun:0.3,-0.5,0.8   # a world sun
    python benchmarks/bench_before_after.py --smoke      # 2000 segments against HEAD, seconds
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import _common as C
from bench_partition import input_bounds

from avrcl.io.generate import radius_for

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", metavar="COMMIT", help="required (with --smoke: HEAD)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000_000, 10_000_000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--format", choices=("npy", "tck"), default="npy",
                    help="the input: .npy segments with --scene, or the same scene as a .tck with its --radius "
                         "(no partition-alone run)")
    ap.add_argument("--light", action="append", default=[], metavar="TEXT",
                    help="passed to `avrcl preprocess --light` (say sun:0.3,-0.5,0.8: the sampled path)")
    ap.add_argument("--out-name", default="before_after")
    a = C.parse_args(ap, {"before": "HEAD", "sizes": [2000], "repeats": 1})
    if not a.before:
        ap.error("--before COMMIT is required")
    mach = C.machine()
    rows, md = [], []
    with tempfile.TemporaryDirectory(prefix="avrcl-before-") as tmp:
        (Path(tmp) / "before").mkdir()
        (Path(tmp) / "after").mkdir()
        trees = {"before": str(C.extract_commit(a.before, Path(tmp) / "before")),
                 "after": str(C.copy_tree(Path(tmp) / "after"))}
        cwd = tempfile.gettempdir()  # not the repository: PYTHONPATH decides which avrcl runs
        for n in a.sizes:
            tck = a.format == "tck"
            inp = C.tck_dataset("dark-current", n) if tck else C.dataset("dark-current", n)
            box = None if tck else json.dumps(input_bounds(inp))
            how = ["--radius", repr(radius_for("dark-current", n))] if tck else ["--scene", "dark-current"]
            for light in a.light:
                how += ["--light", light]
            got: dict[str, dict[str, list]] = {v: {"partition_s": [], "wall_s": [], "cpu_s": [], "seconds_partition": [],
                                                   "seconds_voxelize": [], "digest": []} for v in trees}
            for _ in range(a.repeats):
                for variant, tree in trees.items():
                    env = {**os.environ, "PYTHONPATH": tree}
                    if box is not None:
                        out = C.SCRATCH / f"ba-part-{variant}-{n}"
                        shutil.rmtree(out, ignore_errors=True)
                        r = C.run_measured([C.PYTHON, str(HERE / "bench_partition.py"), "--child", str(inp), str(out),
                                            box, "auto"], cwd=cwd, env=env)
                        got[variant]["partition_s"].append(json.loads(r["stdout"])["wall_s"])
                        shutil.rmtree(out, ignore_errors=True)
                    store = C.SCRATCH / f"ba-store-{variant}-{n}.avr"
                    shutil.rmtree(store, ignore_errors=True)
                    shutil.rmtree(str(store) + ".parts", ignore_errors=True)
                    r = C.run_measured(C.avrcl_cmd("preprocess", str(inp), *how, "-o", str(store),
                                                   "--resolution", "256", "--memory-cap", "1GiB", "--workers", "2",
                                                   "--json"), cwd=cwd, env=env)
                    rep = json.loads(r["stdout"])
                    g = got[variant]
                    g["wall_s"].append(r["wall_s"])
                    g["cpu_s"].append(r["cpu_s"])
                    g["seconds_partition"].append(rep["seconds_partition"])
                    g["seconds_voxelize"].append(rep["seconds_voxelize"])
                    g["digest"].append(C.store_digest(store))
                    shutil.rmtree(store, ignore_errors=True)
                    shutil.rmtree(str(store) + ".parts", ignore_errors=True)
            entry: dict = {"segments": n, "loadavg": C.loadavg()}
            for variant, g in got.items():
                entry[variant] = {k: C.stats(v) for k, v in g.items() if k != "digest" and v}
                entry[variant]["store_sha256"] = sorted(set(g["digest"]))
            entry["same_stores"] = entry["before"]["store_sha256"] == entry["after"]["store_sha256"]
            kinds = [k for k in ("partition_s", "wall_s", "cpu_s", "seconds_partition", "seconds_voxelize")
                     if k in entry["after"]]
            for k in kinds:
                entry[f"speedup_{k}"] = entry["before"][k]["median"] / entry["after"][k]["median"]
            rows.append(entry)
            print(json.dumps(entry), file=sys.stderr, flush=True)
            for k, label in (("partition_s", "partition alone (bounds given)"), ("wall_s", "whole job, wall"),
                             ("cpu_s", "whole job, CPU"), ("seconds_partition", "job: partition"),
                             ("seconds_voxelize", "job: voxelize")):
                if k not in kinds:
                    continue
                b, f = entry["before"][k], entry["after"][k]
                md.append([C.n_label(n), label, f"{b['median']:.3f} ({b['min']:.3f}-{b['max']:.3f})",
                           f"{f['median']:.3f} ({f['min']:.3f}-{f['max']:.3f})", entry[f"speedup_{k}"],
                           entry["loadavg"][0]])
    text = C.md_table(["segments", "what", f"before ({a.before}) s median (min-max)", "after s median (min-max)",
                       "before/after", "load 1 min"], md)
    text += "\n\nStores before and after: " + ", ".join(
        f"{C.n_label(r['segments'])} {'byte-identical' if r['same_stores'] else 'differ'}" for r in rows) + "\n"
    if a.light:
        text += "Lights: " + ", ".join(a.light) + " (the input's own scene otherwise).\n"
    C.write_results(a.out_name, {"machine": mach, "before": a.before, "repeats": a.repeats, "format": a.format,
                                 "lights": a.light,
                                 "results": rows}, text)
    print(text)


if __name__ == "__main__":
    main()
