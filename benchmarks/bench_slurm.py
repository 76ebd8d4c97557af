"""The 10M job through the service's Slurm executor (2 worker jobs on a real Slurm
cluster) against the service's local pool (2 workers) and ``avrcl preprocess``, with
the per-block overhead of each path.

The job: bench_job.py's 10^7 dark-current segments (``avrcl generate dark-current -n N
--seed 1``, cached under ``$AVRCL_BENCH_DIR``), a job TOML with ``[scene] preset =
"dark-current"``, 256^3, blocks of 32, defaults otherwise. The cluster:
``deploy/slurm/minicluster.py`` on this host (munged, slurmctld, a slurmd for each of
the node names n1 and n2, one CPU each, in a new folder under /tmp), so each worker
job (``cores = 1``) lands on its own node; the hosts share this machine's 2 cores,
as the two local workers do. Per repeat, in this order so all see the same load:

* baseline: ``avrcl preprocess --job job.toml --workers 2 --json`` in a child: wall,
  partition and voxelize seconds;
* local: ``avrcl serve`` (executor local, 2 workers); ``avrcl submit --wait --json``
  twice: a first job (workers start) and a second one (workers warm);
* slurm: ``avrcl serve`` with ``executor = "slurm"`` (dask-jobqueue's SLURMCluster: the
  service's scheduler on 127.0.0.1, ``sbatch`` of 2 worker jobs at the first job); the
  same two submissions; ``squeue`` while the service holds the workers and
  ``sacct -c`` after it stopped.

Overhead per block, as in bench_service.py: ``(server time of the warm job - baseline
voxelize s) / blocks``, and from the block seconds of ``/metrics``: ``(2 x (server time
- baseline partition s) - block seconds) / blocks``, the worker time per block spent
outside ``voxelize_block`` (dispatch, transfer of the records to the service over
Dask's TCP for Slurm, commits, the idle tail). Stores are compared with the
baseline's by the sha256 of every file. PoCL caches under
``$AVRCL_BENCH_DIR/slurm/pocl-cache`` (``preprocess``, ``local/worker-i``,
``slurm/slot-i``: the Slurm jobs' prologue slots), kept between runs; an empty one is
seeded with a copy of the baseline's (a PoCL cache is keyed by device, source and
options, so the copy is valid), so only the first baseline ever compiles. Without
the Slurm programs the Slurm rows are left out with the reason. Writes
``results/slurm.json`` and ``.md``.

    python benchmarks/bench_slurm.py [--segments 10000000] [--repeats 2]
    python benchmarks/bench_slurm.py --smoke      # 2000 segments, one repeat
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import _common as C
import bench_service as S

sys.path.insert(0, str(C.ROOT / "deploy" / "slurm"))
import minicluster  # noqa: E402

WORKERS = 2
SUBMIT_TIMEOUT_S = 600.0


def write_job(data: Path, label: str, inp: Path) -> Path:
    import tomli_w

    S.drop_store(data, label)
    path = data / f"job-{label}.toml"
    path.write_text(tomli_w.dumps({"job": {"name": label, "output": f"{label}.avr"}, "inputs": [{"path": inp.name}],
                                   "grid": {"resolution": 256, "block_size": 32},
                                   "scene": {"preset": "dark-current"}}))
    return path


def baseline(data: Path, label: str, inp: Path, cache: Path) -> tuple[dict[str, Any], dict[str, str]]:
    job = write_job(data, label, inp)
    r = C.run_measured(C.avrcl_cmd("preprocess", "--job", str(job), "--workers", str(WORKERS), "--json"),
                       cwd=str(data), env=S.service_env(POCL_CACHE_DIR=str(cache)))
    rep = json.loads(r["stdout"])
    hashes = S.store_hashes(data / f"{label}.avr")
    S.drop_store(data, label)
    return ({"wall_s": r["wall_s"], "seconds_partition": rep["seconds_partition"],
             "seconds_voxelize": rep["seconds_voxelize"], "blocks": rep["blocks"], "segments": rep["segments"],
             "loadavg": C.loadavg()}, hashes)


def seed_cache(src: Path, dest: Path) -> bool:
    """Copy the PoCL cache ``src`` to ``dest`` if ``dest`` has no file yet."""
    if dest.exists() and any(p.is_file() for p in dest.rglob("*")):
        return False
    shutil.rmtree(dest, ignore_errors=True)
    shutil.copytree(src, dest)
    return True


def session(executor: str, root: Path, data: Path, cache: Path, inp: Path, ref: dict[str, str], rep: int,
            slurm: minicluster.MiniSlurm | None) -> dict[str, Any]:
    sroot = root / f"{executor}-r{rep}"
    shutil.rmtree(sroot, ignore_errors=True)
    sroot.mkdir(parents=True)
    sched: dict[str, Any] = {"executor": executor, "workers": WORKERS, "pocl_cache_dir": str(cache / "local")}
    cluster = None
    env: dict[str, str] = {}
    if executor == "slurm":
        assert slurm is not None
        env = slurm.env
        cluster = {"name": "avrcl-worker", "cores": 1, "memory": "1GB", "walltime": "01:00:00",
                   "pocl_cache_dir": str(cache / "slurm"), "log_directory": str(sroot / "worker-logs"),
                   "scheduler_options": {"host": "127.0.0.1", "dashboard_address": ":0"}}
    out: dict[str, Any] = {"executor": executor, "repeat": rep}
    tables = {"scheduler": sched, **({"cluster": cluster} if cluster else {})}
    with S.serve_tables(sroot, data, tables, env, stop_wait=60) as svc:
        out["service_start_s"] = svc["start_s"]
        out["first"] = S.submit(svc, data, f"{executor}-r{rep}-first", inp, ref, write_job, SUBMIT_TIMEOUT_S)
        if slurm is not None:
            q = slurm.run("squeue", "-h", "-o", "%i %j %T %N").stdout.split("\n")
            out["squeue_after_first"] = [ln for ln in q if ln.strip()]
        out["warm"] = S.submit(svc, data, f"{executor}-r{rep}-warm", inp, ref, write_job, SUBMIT_TIMEOUT_S)
        out["health"] = svc["http"].get("/healthz").json().get("scheduler")
    if slurm is not None:
        ids = set((out["health"] or {}).get("worker_jobs", {}).values())
        S.bounded_wait(lambda: not ids & set(slurm.job_ids()), 60, "the worker jobs to end")
        out["sacct_worker_jobs"] = [ln for ln in slurm.run("sacct", "-c", "-n", "-P", "-o",
                                                            "jobid,jobname,nodelist,state").stdout.splitlines()
                                    if ln.split("|")[0] in ids]
    shutil.rmtree(sroot / "state", ignore_errors=True)
    return out


def overheads(base: dict[str, Any], warm: dict[str, Any]) -> dict[str, float]:
    b = warm["blocks"]
    t = warm["server_submitted_to_finished_s"]
    return {"per_block_s": (t - base["seconds_voxelize"]) / b,
            "slot_idle_per_block_s": (WORKERS * (t - base["seconds_partition"]) - warm["block_seconds_sum"]) / b}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segments", type=int, default=10_000_000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--executors", nargs="+", default=["local", "slurm"], choices=["local", "slurm"])
    ap.add_argument("--out-name", default="slurm")
    a = C.parse_args(ap, {"segments": 2000, "repeats": 1})
    # `timeout` or a kill: unwind, so the Slurm daemons and the services started here end
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    t_start = time.perf_counter()
    mach = C.machine()
    root = C.SCRATCH / "slurm"
    data = root / "data"
    cache = root / "pocl-cache"
    if C.SMOKE and os.environ.get("POCL_CACHE_DIR"):
        cache = Path(os.environ["POCL_CACHE_DIR"]) / "bench-slurm-smoke"  # only the first smoke run compiles
    data.mkdir(parents=True, exist_ok=True)
    src = C.dataset("dark-current", a.segments)
    inp = data / src.name
    if not inp.exists():
        try:
            os.link(src, inp)
        except OSError:
            shutil.copyfile(src, inp)
    left_out = []
    executors = list(a.executors)
    missing = minicluster.missing_programs()
    if "slurm" in executors and missing:
        left_out.append(C.skipped("slurm", f"not installed: {' '.join(missing)} (tools/system-deps.sh)"))
        executors.remove("slurm")
    cold = not (cache / "preprocess").exists() or not any((cache / "preprocess").rglob("*"))
    warm_up, ref = baseline(data, "warmup", inp, cache / "preprocess")  # fills the cache; untimed
    seeded = [str(d.relative_to(cache)) for d in (cache / "local" / "worker-0", cache / "local" / "worker-1",
                                                   cache / "slurm" / "slot-0", cache / "slurm" / "slot-1")
              if seed_cache(cache / "preprocess", d)]
    slurm = None
    runs: list[dict[str, Any]] = []
    with contextlib.ExitStack() as stack:
        if "slurm" in executors:
            # a short path: munged's socket name must fit in 108 bytes
            folder = Path(tempfile.mkdtemp(prefix="avrcl-slurm-", dir="/tmp"))
            stack.callback(shutil.rmtree, folder, True)
            slurm = minicluster.MiniSlurm(folder, nodes=("n1", "n2"), cpus=1)
            t0 = time.perf_counter()
            slurm.start()
            stack.callback(slurm.stop)
            cluster_start = time.perf_counter() - t0
        for rep in range(a.repeats):
            run: dict[str, Any] = {"repeat": rep}
            run["baseline"], h = baseline(data, f"baseline-r{rep}", inp, cache / "preprocess")
            run["baseline_store_identical"] = S.compare(ref, h)["block_files_identical"]
            for ex in executors:
                run[ex] = session(ex, root, data, cache, inp, ref, rep, slurm if ex == "slurm" else None)
                run[ex]["overhead"] = overheads(run["baseline"], run[ex]["warm"])
                print(json.dumps({ex: {s: round(run[ex][s]["submit_to_done_s"], 2) for s in ("first", "warm")}}),
                      file=sys.stderr, flush=True)
            runs.append(run)

    summ: dict[str, Any] = {"baseline": {k: C.stats([r["baseline"][k] for r in runs])
                                         for k in ("wall_s", "seconds_partition", "seconds_voxelize")}}
    for ex in executors:
        e: dict[str, Any] = {s: {k: C.stats([r[ex][s][k] for r in runs])
                                 for k in ("submit_to_done_s", "server_submitted_to_finished_s", "job_elapsed_s",
                                           "block_seconds_sum")} for s in ("first", "warm")}
        e["overhead"] = {k: C.stats([r[ex]["overhead"][k] for r in runs]) for k in ("per_block_s",
                                                                                   "slot_idle_per_block_s")}
        e["all_stores_identical"] = all(r[ex][s]["store"]["block_files_identical"] and
                                        r[ex][s]["store"]["manifest_identical"] for r in runs for s in ("first", "warm"))
        summ[ex] = e
    blocks = runs[0]["baseline"]["blocks"]
    payload = {"machine": mach, "segments": a.segments, "scene": "dark-current", "resolution": 256, "block_size": 32,
               "workers": WORKERS, "blocks": blocks, "repeats_done": len(runs), "left_out": left_out,
               "slurm_cluster": None if slurm is None else {"nodes": list(slurm.nodes), "cpus_per_node": slurm.cpus,
                                                            "start_s": cluster_start,
                                                            "version": _slurm_version(slurm)},
               "pocl_cache": {"dir": str(cache), "baseline_cache_cold_at_start": cold, "seeded": seeded,
                              "warmup_wall_s": warm_up["wall_s"]},
               "summary": summ, "runs": runs, "total_seconds": time.perf_counter() - t_start}

    def f(s: dict[str, Any]) -> str:
        return f"{s['median']:.2f} [{s['min']:.2f}, {s['max']:.2f}]"

    b = summ["baseline"]
    rows = [["`avrcl preprocess --job --workers 2`", "-", f(b["wall_s"]),
             f"partition {b['seconds_partition']['median']:.2f}, voxelize {b['seconds_voxelize']['median']:.2f}",
             "reference"]]
    for ex in executors:
        for sub, what in (("first", "first job (workers start)"), ("warm", "second job (workers warm)")):
            s = summ[ex][sub]
            rows.append([f"service, {ex}", what, f(s["submit_to_done_s"]), f"server {f(s['server_submitted_to_finished_s'])}; "
                         f"block s {s['block_seconds_sum']['median']:.1f}",
                         "identical" if summ[ex]["all_stores_identical"] else "DIFFERENT"])
    md = [f"{a.segments} dark-current segments, 256^3, blocks of 32 ({blocks} blocks), {WORKERS} workers, "
          f"{len(runs)} repeat(s), median [min, max] seconds."
          + ("" if slurm is None else f" Slurm: {', '.join(slurm.nodes)} on this host, {slurm.cpus} CPU each, "
             f"one worker job per node."), "",
          C.md_table(["run", "submission", "client s (submit --wait)", "detail", "store vs baseline (sha256)"], rows),
          "", "Overhead per block, ms, second job (warm workers): (server time - baseline voxelize s) / blocks, and "
          f"the worker time per block outside blocks from /metrics: ({WORKERS} x (server time - baseline partition "
          "s) - block s) / blocks.", "",
          C.md_table(["executor", "(server - voxelize) / blocks", "worker idle per block"],
                     [[ex] + [f"{1e3 * summ[ex]['overhead'][k]['median']:.1f} [{1e3 * summ[ex]['overhead'][k]['min']:.1f},"
                              f" {1e3 * summ[ex]['overhead'][k]['max']:.1f}]"
                              for k in ("per_block_s", "slot_idle_per_block_s")] for ex in executors])]
    if left_out:
        md += ["", "Left out: " + "; ".join(f"{x['left_out']} ({x['reason']})" for x in left_out)]
    C.write_results(a.out_name, payload, "\n".join(md))
    print("\n".join(md))


def _slurm_version(slurm: minicluster.MiniSlurm) -> str:
    try:
        return slurm.run("sinfo", "--version", check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError) as exc:
        return f"unknown ({exc})"


if __name__ == "__main__":
    main()
