"""The README's demo job through the preprocessing service, local and Dask executors,
against ``avrcl preprocess`` of the same job in the same run; the queue's overhead per block.

The job: ``avrcl generate spirals -n 100000 --seed 1`` (made once, cached under
``$AVRCL_BENCH_DIR``, default /tmp/avrcl-bench) and a job TOML with
``[scene] preset = "spirals"`` and otherwise defaults (256^3, blocks of 32, the
preset's headlights: the Funk-Hecke path). Per repeat, in this order so all three see
the same load:

* baseline: ``avrcl preprocess --job job.toml --json`` in a child process: wall time,
  and the partition and voxelize seconds it reports (2 pool workers);
* local: ``avrcl serve --port 0`` (executor local, 2 workers, every other setting the
  default) on a fresh state dir; ``avrcl submit job.toml --wait --json`` timed from
  launch to exit, twice: a first submission (workers start and load their kernels)
  and a second one with a fresh output to the running service (workers warm: the
  steady state a cluster user sees);
* dask: the same against a fresh ``dask scheduler`` on 127.0.0.1 with two
  ``dask worker --nthreads 1 --no-nanny`` processes.

For each submission the job's own times come from ``GET /jobs/{id}``
(``elapsed_s`` = claimed to finished, and finished - submitted) and the worker
seconds of its blocks from the ``avrcl_block_seconds`` summary of ``GET /metrics``
(the difference across the submission). ``GET /jobs/{id}`` does not report per-block
seconds, so the overhead per block is first taken as
``(service time, warm workers - baseline voxelize seconds) / blocks``, with the
service time taken server side (submitted to finished: no client poll rounding);
the same figure from the client's time, and one that also subtracts the baseline's
partition seconds (the service partitions too), are given beside it. The baseline's
voxelize seconds include starting its process pool and loading the kernels, which
warm service workers no longer pay, so these can go below zero; the figure that
isolates the queue uses the per-block seconds ``/metrics`` does report:
``(workers x (service time - baseline partition s) - sum of block seconds) / blocks``,
the worker time per block spent outside ``voxelize_block`` (dispatch, result transfer,
commits, the idle tail of the last blocks).

Every store is compared with the baseline's by the sha256 of each block file (and
the manifest). PoCL: one cache tree for everything, ``CACHE/worker-{0,1}`` (the local
executor's layout; the Dask workers and the baseline get the same folders), under
``$AVRCL_BENCH_DIR/service/pocl-cache``, kept between runs; a folder found empty is
filled first by an untimed ``avrcl preprocess`` (its time is recorded as the cold
compile run), so every timed run starts from a warm disk cache. Each repeat is
started only if the time so far plus the last repeat's stays under ``--budget``;
every wait is bounded and every process started here is killed (its process group)
in a ``finally``. Writes ``results/service.json`` and ``.md``.

    python benchmarks/bench_service.py [--repeats 3] [--budget 170] [--executors local dask]
    python benchmarks/bench_service.py --smoke     # 2000 segments, one repeat (cold PoCL cache: ~1-2 min)
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import _common as C

WORKERS = 2
TERMINAL = ("done", "failed", "cancelled")
SUBMIT_TIMEOUT_S = 150.0  # one submission; the job takes ~10 s here
START_TIMEOUT_S = 60.0  # service / Dask cluster start


# ------------------------------------------------------------------------- helpers


def service_env(**extra: str) -> dict[str, str]:
    """This environment without anything that changes the service's behaviour or token."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("AVRCL_TOKEN", "AVRCL_URL", "AVRCL_SERVICE_CONFIG", "AVRCL_SERVICE_FAIL_BLOCKS",
                        "AVRCL_SERVICE_BLOCK_DELAY", "POCL_CACHE_DIR", "POCL_MAX_PTHREAD_COUNT")}
    env.update(extra)
    return env


def bounded_wait(pred: Any, timeout: float, what: str, poll: float = 0.1) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(poll)


def kill_group(p: subprocess.Popen, term_wait: float = 30.0) -> None:
    """SIGTERM the process (a clean stop), then SIGKILL its whole session (it was started
    with ``start_new_session``, so its pgid is its pid)."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(term_wait)
        except subprocess.TimeoutExpired:
            pass
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(p.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        p.wait(10)


def cache_files(cache: Path) -> dict[str, int]:
    """Files per PoCL cache folder (0: cold)."""
    return {f"worker-{i}": sum(1 for q in (cache / f"worker-{i}").rglob("*") if q.is_file())
            if (cache / f"worker-{i}").exists() else 0 for i in range(WORKERS)}


def store_hashes(store: Path) -> dict[str, str]:
    """sha256 of every file of a store, temporaries and the lock file excluded."""
    out = {}
    for p in sorted(store.rglob("*")):
        if p.is_file() and not p.name.startswith(".") and p.name != "manifest.lock":
            out[p.relative_to(store).as_posix()] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def compare(ref: dict[str, str], got: dict[str, str]) -> dict[str, Any]:
    blocks_ref = {k: v for k, v in ref.items() if k != "manifest.json"}
    blocks_got = {k: v for k, v in got.items() if k != "manifest.json"}
    differ = sorted(k for k in set(blocks_ref) | set(blocks_got) if blocks_ref.get(k) != blocks_got.get(k))
    return {"block_files": len(blocks_got), "block_files_identical": not differ and bool(blocks_got),
            "differing": differ[:10], "manifest_identical": ref.get("manifest.json") == got.get("manifest.json")}


def write_job(data: Path, label: str, inp: Path) -> Path:
    """``job-LABEL.toml``: the demo job (preset spirals, defaults otherwise), output LABEL.avr."""
    import tomli_w

    path = data / f"job-{label}.toml"
    for old in (data / f"{label}.avr", data / f"{label}.avr.parts"):
        shutil.rmtree(old, ignore_errors=True)
    path.write_text(tomli_w.dumps({"job": {"name": label, "output": f"{label}.avr"},
                                   "inputs": [{"path": inp.name}], "scene": {"preset": "spirals"}}))
    return path


def drop_store(data: Path, label: str) -> None:
    for old in (data / f"{label}.avr", data / f"{label}.avr.parts"):
        shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------------ baseline


def baseline(data: Path, label: str, inp: Path, cache_dir: Path) -> tuple[dict[str, Any], dict[str, str]]:
    """``avrcl preprocess --job`` in a child: wall, partition and voxelize seconds; store hashes."""
    job = write_job(data, label, inp)
    r = C.run_measured(C.avrcl_cmd("preprocess", "--job", str(job), "--json"), cwd=str(data),
                       env=service_env(POCL_CACHE_DIR=str(cache_dir)))
    rep = json.loads(r["stdout"])
    hashes = store_hashes(data / f"{label}.avr")
    drop_store(data, label)
    return ({"wall_s": r["wall_s"], "seconds_partition": rep["seconds_partition"],
             "seconds_voxelize": rep["seconds_voxelize"], "blocks": rep["blocks"], "segments": rep["segments"],
             "max_process_rss_bytes": r["max_process_rss_bytes"], "tree_rss_peak_bytes": r["tree_rss_peak_bytes"],
             "loadavg": C.loadavg()}, hashes)


# ------------------------------------------------------------------ service, Dask


@contextlib.contextmanager
def dask_cluster(root: Path, cache: Path) -> Iterator[dict[str, Any]]:
    """``dask scheduler`` + ``WORKERS`` x ``dask worker --nthreads 1`` on 127.0.0.1."""
    bin_dir = Path(C.PYTHON).parent
    sched_file = root / "scheduler.json"
    sched_file.unlink(missing_ok=True)
    procs: list[subprocess.Popen] = []
    log = (root / "dask.log").open("a")
    t0 = time.perf_counter()
    try:
        procs.append(subprocess.Popen(
            [str(bin_dir / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(sched_file)], stdout=log, stderr=subprocess.STDOUT, env=service_env(),
            start_new_session=True))
        bounded_wait(lambda: sched_file.exists() and sched_file.stat().st_size > 0, START_TIMEOUT_S,
                      "the Dask scheduler file")
        address = json.loads(sched_file.read_text())["address"]
        for i in range(WORKERS):
            # the local executor's per-worker cache folders and thread count (cores / workers)
            wenv = service_env(POCL_CACHE_DIR=str(cache / f"worker-{i}"),
                        POCL_MAX_PTHREAD_COUNT=str(max(1, (os.cpu_count() or 1) // WORKERS)))
            procs.append(subprocess.Popen(
                [str(bin_dir / "dask"), "worker", "--scheduler-file", str(sched_file), "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}",
                 "--local-directory", str(root / f"dask-{i}")],
                stdout=log, stderr=subprocess.STDOUT, env=wenv, start_new_session=True))
        from distributed import Client

        with Client(address, timeout=30) as c:
            c.wait_for_workers(WORKERS, timeout=START_TIMEOUT_S)
        yield {"file": str(sched_file), "address": address, "start_s": time.perf_counter() - t0}
    finally:
        for p in reversed(procs):
            kill_group(p, term_wait=15)
        log.close()


@contextlib.contextmanager
def service(root: Path, data: Path, cache: Path, executor: str, dask_file: str | None = None
            ) -> Iterator[dict[str, Any]]:
    """``avrcl serve --port 0`` on a fresh state dir with ``executor``; yields url, token file
    and an httpx client (:func:`serve_tables`)."""
    sched: dict[str, Any] = {"executor": executor, "workers": WORKERS, "pocl_cache_dir": str(cache)}
    if dask_file:
        sched["dask_scheduler"] = dask_file
    with serve_tables(root, data, {"scheduler": sched}) as svc:
        yield svc


@contextlib.contextmanager
def serve_tables(root: Path, data: Path, tables: dict[str, Any], env: dict[str, str] | None = None,
                 stop_wait: float = 30.0) -> Iterator[dict[str, Any]]:
    """``avrcl serve --port 0`` on a fresh state dir, its config ``tables`` besides
    ``[server]`` (``[scheduler]``, ``[cluster]``, ...) and ``env`` added to
    :func:`service_env`; yields url, token file, an httpx client, the start-up seconds and
    the log's path. Stopped (SIGTERM, ``stop_wait`` s, then its session killed) at the end."""
    import httpx
    import tomli_w

    state = root / "state"
    shutil.rmtree(state, ignore_errors=True)
    cfg = root / "service.toml"
    cfg.write_text(tomli_w.dumps({"server": {"state_dir": str(state), "data_roots": [str(data)], "port": 0},
                                  **tables}))
    out, err = root / "serve.out", root / "serve.log"
    t0 = time.perf_counter()
    with out.open("w") as fo, err.open("w") as fe:
        p = subprocess.Popen(C.avrcl_cmd("serve", "--config", str(cfg), "--log-level", "warning"), cwd=str(data),
                             stdout=fo, stderr=fe, env=service_env(**(env or {})), start_new_session=True)
    http = None
    try:
        def listening() -> str | None:
            if p.poll() is not None:
                raise RuntimeError(f"avrcl serve exited ({p.returncode}):\n{err.read_text()[-3000:]}")
            for ln in out.read_text().splitlines():
                if "listening on " in ln:
                    return ln.split("listening on ", 1)[1].strip()
            return None

        url = bounded_wait(listening, START_TIMEOUT_S, "avrcl serve to print its port")
        token_file = state / "token"
        bounded_wait(lambda: token_file.exists() and token_file.read_text().strip(), 10, "the token file")
        http = httpx.Client(base_url=url, timeout=10,
                            headers={"Authorization": f"Bearer {token_file.read_text().strip()}"})
        bounded_wait(lambda: http.get("/healthz").status_code == 200, START_TIMEOUT_S, "/healthz")
        yield {"url": url, "token_file": str(token_file), "http": http, "start_s": time.perf_counter() - t0,
               "log": str(err)}
    finally:
        if http is not None:
            http.close()
        kill_group(p, term_wait=stop_wait)


def block_seconds(http: Any) -> tuple[float, int]:
    """(sum, count) of the ``avrcl_block_seconds`` summary (worker seconds of successful blocks)."""
    s, n = 0.0, 0
    for ln in http.get("/metrics").text.splitlines():
        if ln.startswith("avrcl_block_seconds_sum "):
            s = float(ln.split()[1])
        elif ln.startswith("avrcl_block_seconds_count "):
            n = int(float(ln.split()[1]))
    return s, n


def submit(svc: dict[str, Any], data: Path, label: str, inp: Path, ref: dict[str, str],
           job_file: Callable[[Path, str, Path], Path] = write_job,
           timeout: float = SUBMIT_TIMEOUT_S) -> dict[str, Any]:
    """``avrcl submit JOB --wait --json``, timed (the job file from ``job_file``, by default
    :func:`write_job`; at most ``timeout`` s); the job from GET /jobs/{id}; store compared."""
    job = job_file(data, label, inp)
    s0, n0 = block_seconds(svc["http"])
    load0 = C.loadavg()
    t0 = time.perf_counter()
    r = subprocess.run(C.avrcl_cmd("submit", str(job), "--wait", "--json", "--url", svc["url"],
                                   "--token-file", svc["token_file"]),
                       capture_output=True, text=True, env=service_env(), timeout=timeout)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"avrcl submit {label} failed ({r.returncode}):\n{r.stderr[-2000:]}\n"
                           f"service log:\n{Path(svc['log']).read_text()[-2000:]}")
    # `--wait --json` prints "submitted ID (...)" first, then the final job as JSON
    jid = json.loads(r.stdout[r.stdout.index("{"):])["id"]
    j = svc["http"].get(f"/jobs/{jid}").json()
    s1, n1 = block_seconds(svc["http"])
    cmp = compare(ref, store_hashes(data / f"{label}.avr"))
    drop_store(data, label)
    return {"label": label, "job_id": jid, "state": j["state"], "submit_to_done_s": wall,
            "server_submitted_to_finished_s": j["finished_at"] - j["submitted_at"],
            "job_elapsed_s": j["elapsed_s"], "blocks": j["blocks_total"], "n_segments": j["n_segments"],
            "segments_per_second": j["segments_per_second"], "claims": j["claims"], "errors": len(j["errors"]),
            "block_seconds_sum": s1 - s0, "block_seconds_count": n1 - n0, "store": cmp,
            "loadavg_before": load0, "loadavg": C.loadavg()}


def session(executor: str, root: Path, data: Path, cache: Path, inp: Path, ref: dict[str, str], rep: int
            ) -> dict[str, Any]:
    """A fresh service (and Dask cluster): a first submission, then one to the warm service."""
    sroot = root / f"{executor}-r{rep}"
    shutil.rmtree(sroot, ignore_errors=True)
    sroot.mkdir(parents=True)
    out: dict[str, Any] = {"executor": executor, "repeat": rep, "cache_files_before": cache_files(cache)}
    with contextlib.ExitStack() as stack:
        dask_file = None
        if executor == "dask":
            cl = stack.enter_context(dask_cluster(sroot, cache))
            out["cluster_start_s"] = cl["start_s"]
            dask_file = cl["file"]
        svc = stack.enter_context(service(sroot, data, cache, executor, dask_file))
        out["service_start_s"] = svc["start_s"]
        out["first"] = submit(svc, data, f"{executor}-r{rep}-first", inp, ref)
        out["warm"] = submit(svc, data, f"{executor}-r{rep}-warm", inp, ref)
        out["health"] = svc["http"].get("/healthz").json().get("scheduler")
    shutil.rmtree(sroot / "state", ignore_errors=True)
    return out


# ---------------------------------------------------------------------------- main


def overheads(base: dict[str, Any], warm: dict[str, Any]) -> dict[str, float]:
    b = warm["blocks"]
    return {
        # the brief's fallback (no per-block seconds in GET /jobs/{id}): server-side service time
        "per_block_s": (warm["server_submitted_to_finished_s"] - base["seconds_voxelize"]) / b,
        "per_block_s_client_time": (warm["submit_to_done_s"] - base["seconds_voxelize"]) / b,
        "per_block_s_excluding_partition": (warm["server_submitted_to_finished_s"] - base["seconds_voxelize"]
                                            - base["seconds_partition"]) / b,
        # From the per-block worker seconds that /metrics does report: worker-slot time per block
        # not spent inside a block (dispatch, result transfer, commit, the last blocks' tail),
        # with the service's own partitioning taken as long as the baseline's.
        "slot_idle_per_block_s": (WORKERS * (warm["server_submitted_to_finished_s"] - base["seconds_partition"])
                                  - warm["block_seconds_sum"]) / b,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--segments", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--budget", type=float, default=170.0,
                    help="seconds: no repeat is started that would end past this (by the last one's length)")
    ap.add_argument("--executors", nargs="+", default=["local", "dask"], choices=["local", "dask"])
    ap.add_argument("--out-name", default="service")
    a = C.parse_args(ap, {"segments": 2000, "repeats": 1, "budget": 60.0})
    t_start = time.perf_counter()
    mach = C.machine()
    root = C.SCRATCH / "service"
    data = root / "data"
    cache = root / "pocl-cache"
    if C.SMOKE and os.environ.get("POCL_CACHE_DIR"):
        # a smoke run's scratch is new each time: keep its kernel caches beside the caller's,
        # so only the first smoke run compiles
        cache = Path(os.environ["POCL_CACHE_DIR"]) / "bench-service-smoke"
    data.mkdir(parents=True, exist_ok=True)
    src = C.dataset("spirals", a.segments)  # avrcl generate spirals -n N --seed 1
    inp = data / src.name
    if not inp.exists():
        try:
            os.link(src, inp)
        except OSError:
            shutil.copyfile(src, inp)

    # Fill any empty PoCL cache folder first (untimed for the comparison, recorded).
    cache_before = cache_files(cache)
    warmups = []
    ref: dict[str, str] | None = None
    for name, nfiles in cache_before.items():
        if nfiles == 0:
            w, h = baseline(data, f"warmup-{name}", inp, cache / name)
            warmups.append({"cache": name, **w})
            ref = ref or h
    runs: list[dict[str, Any]] = []
    last = 0.0
    for rep in range(a.repeats):
        elapsed = time.perf_counter() - t_start
        if rep and elapsed + last > a.budget:
            print(f"stopping after {rep} repeat(s): {elapsed:.0f} s + {last:.0f} s > budget {a.budget:.0f} s",
                  file=sys.stderr)
            break
        t0 = time.perf_counter()
        run: dict[str, Any] = {"repeat": rep, "cache_files_before": cache_files(cache)}
        run["baseline"], h = baseline(data, f"baseline-r{rep}", inp, cache / "worker-0")
        run["baseline_store_identical_to_first"] = compare(ref or h, h)
        ref = ref or h
        for ex in a.executors:
            run[ex] = session(ex, root, data, cache, inp, ref, rep)
            run[ex]["overhead"] = overheads(run["baseline"], run[ex]["warm"])
            print(json.dumps({ex: {k: run[ex][s][k] for s in ("first", "warm")
                                   for k in ("submit_to_done_s",)}}), file=sys.stderr, flush=True)
        last = time.perf_counter() - t0
        run["seconds"] = last
        runs.append(run)

    # ------------------------------------------------------------------ summary
    def st(vals: list[float]) -> dict[str, Any]:
        return C.stats(vals)

    summ: dict[str, Any] = {"baseline": {k: st([r["baseline"][k] for r in runs])
                                         for k in ("wall_s", "seconds_partition", "seconds_voxelize")}}
    for ex in a.executors:
        e: dict[str, Any] = {}
        for sub in ("first", "warm"):
            e[sub] = {k: st([r[ex][sub][k] for r in runs])
                      for k in ("submit_to_done_s", "server_submitted_to_finished_s", "job_elapsed_s",
                                "block_seconds_sum")}
        e["overhead"] = {k: st([r[ex]["overhead"][k] for r in runs]) for k in runs[0][ex]["overhead"]}
        e["service_start_s"] = st([r[ex]["service_start_s"] for r in runs])
        if ex == "dask":
            e["cluster_start_s"] = st([r[ex]["cluster_start_s"] for r in runs])
        e["all_stores_identical"] = all(r[ex][s]["store"]["block_files_identical"] for r in runs
                                        for s in ("first", "warm"))
        e["all_manifests_identical"] = all(r[ex][s]["store"]["manifest_identical"] for r in runs
                                           for s in ("first", "warm"))
        summ[ex] = e
    blocks = runs[0]["baseline"]["blocks"]
    payload = {
        "machine": mach, "segments": a.segments, "scene": "spirals", "resolution": 256, "block_size": 32,
        "workers": WORKERS, "blocks": blocks, "repeats_done": len(runs),
        "pocl_cache": {"dir": str(cache), "files_at_start": cache_before,
                       "warm_at_start": all(n > 0 for n in cache_before.values()),
                       "every_timed_run_warm": all(n > 0 for r in runs for n in r["cache_files_before"].values()),
                       "warmup_runs": warmups},
        "overhead_method": "GET /jobs/{id} reports no per-block seconds, so overhead per block = "
                           "(service time with warm workers - baseline voxelize seconds) / blocks; service "
                           "time = finished_at - submitted_at of the job record (client time beside it); "
                           "slot_idle_per_block_s uses the block seconds of /metrics instead: (workers x "
                           "(service time - baseline partition s) - sum of block seconds) / blocks",
        "summary": summ, "runs": runs, "total_seconds": time.perf_counter() - t_start,
    }
    md = [f"The README's demo job ({a.segments} spiral segments, `--seed 1`, `[scene] preset = \"spirals\"`, "
          f"256^3, blocks of 32: {blocks} blocks), {len(runs)} repeat(s), median [min, max]. PoCL cache "
          f"{'warm' if payload['pocl_cache']['warm_at_start'] else 'cold'} at the start"
          + (f" (filled first by {len(warmups)} untimed preprocess run(s): "
             + ", ".join(f"{w['wall_s']:.1f} s" for w in warmups) + ")" if warmups else "")
          + ("; warm for every timed run." if payload["pocl_cache"]["every_timed_run_warm"] else "; COLD for some "
             "timed run (see cache_files_before in the JSON)."), ""]

    def f(s: dict[str, Any]) -> str:
        return f"{s['median']:.2f} [{s['min']:.2f}, {s['max']:.2f}]"

    b = summ["baseline"]
    rows = [["`avrcl preprocess --job`", "-", f(b["wall_s"]), "-",
             f"partition {b['seconds_partition']['median']:.2f}, voxelize {b['seconds_voxelize']['median']:.2f}",
             "reference"]]
    for ex in a.executors:
        for sub, what in (("first", "first job (workers start)"), ("warm", "second job (workers warm)")):
            s = summ[ex][sub]
            rows.append([f"service, {ex}", what, f(s["submit_to_done_s"]), f(s["server_submitted_to_finished_s"]),
                         f"job elapsed {s['job_elapsed_s']['median']:.2f}; block s {s['block_seconds_sum']['median']:.1f}",
                         "identical" if summ[ex]["all_stores_identical"] else "DIFFERENT"])
    md.append(C.md_table(["run", "submission", "client s (submit --wait)", "server s (submitted->finished)",
                          "detail s", "store vs baseline (block sha256)"], rows))
    md.append("")
    orow = []
    for ex in a.executors:
        o = summ[ex]["overhead"]
        orow.append([ex] + [f"{1e3 * o[k]['median']:.1f} [{1e3 * o[k]['min']:.1f}, {1e3 * o[k]['max']:.1f}]"
                            for k in ("per_block_s", "per_block_s_client_time", "per_block_s_excluding_partition",
                                      "slot_idle_per_block_s")])
    md.append("Queue overhead per block, ms, second job (warm workers). `GET /jobs/{id}` gives no per-block "
              "seconds, so the first three columns are the fallback (service time - baseline voxelize s) / blocks "
              "(the baseline's voxelize seconds include starting its pool and loading the kernels, which warm "
              "service workers do not pay, so this can go below zero); the last uses the block seconds of "
              f"`/metrics`: ({WORKERS} x (server time - baseline partition s) - block s) / blocks, the worker "
              "time per block spent outside blocks.")
    md.append("")
    md.append(C.md_table(["executor", "server time", "client time", "server time, baseline partition also "
                          "subtracted", "worker idle per block (/metrics)"], orow))
    md.append("")
    md.append("`block s`: worker seconds of the job's blocks summed (`avrcl_block_seconds` in `/metrics`, "
              f"over {WORKERS} workers running side by side). Service start (to /healthz): "
              + ", ".join(f"{ex} {summ[ex]['service_start_s']['median']:.1f} s" for ex in a.executors)
              + (f"; Dask cluster start {summ['dask']['cluster_start_s']['median']:.1f} s" if "dask" in summ else "")
              + ".")
    C.write_results(a.out_name, payload, "\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
