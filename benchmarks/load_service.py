"""Load on a live service: 50 clients poll job status for 60 s while jobs run.

``avrcl serve --port 0`` (local executor, 2 workers; bench_service.py's start-up, config
and PoCL cache layout) runs the README's demo job (``avrcl generate spirals -n 100000``,
preset spirals, 256^3) back to back, each with a fresh output, in two phases:

* quiet: ``--quiet-seconds`` (default 30) of jobs with no other client: the baseline
  throughput (segments per second of the jobs' own server-side time, submitted to
  finished);
* load: the same for ``--seconds`` (default 60) while a separate process runs
  ``--clients`` (default 50) asyncio clients, each on its own keep-alive connection,
  polling ``GET /jobs/{id}`` of the job currently running as fast as answers come.

Reported: request latency percentiles (p50, p90, p99, max, ms, client side), requests
per second, non-200 answers and transport errors; the throughput drop under load
(1 - load / quiet); and that nothing is lost: every job ends ``done`` with all its
blocks and its store's block files byte-identical (sha256) to the first job's. Writes
``results/load_service.json`` and ``.md``.

    .venv/bin/python benchmarks/load_service.py [--seconds 60] [--clients 50]   # ~2.5 min
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _common as C  # noqa: E402
import bench_service as BS  # noqa: E402

# --------------------------------------------------------------------------- load child


async def _clients(url: str, token: str, current: Path, seconds: float, n: int) -> dict[str, Any]:
    import httpx

    lat: list[float] = []
    status: dict[str, int] = {}
    errors: dict[str, int] = {}
    stop = time.monotonic() + seconds

    def job_id() -> str:
        try:
            return current.read_text().strip()
        except OSError:
            return ""

    async def one(k: int) -> None:
        async with httpx.AsyncClient(base_url=url, timeout=30,
                                     headers={"Authorization": f"Bearer {token}"}) as http:
            jid, seen = job_id(), time.monotonic()
            while time.monotonic() < stop:
                if time.monotonic() - seen > 1.0:  # follow the job the main process runs now
                    jid, seen = job_id() or jid, time.monotonic()
                t0 = time.perf_counter()
                try:
                    r = await http.get(f"/jobs/{jid}" if jid else "/jobs")
                    lat.append(time.perf_counter() - t0)
                    status[str(r.status_code)] = status.get(str(r.status_code), 0) + 1
                except httpx.HTTPError as exc:
                    errors[type(exc).__name__] = errors.get(type(exc).__name__, 0) + 1

    t0 = time.perf_counter()
    await asyncio.gather(*(one(k) for k in range(n)))
    wall = time.perf_counter() - t0
    lat.sort()

    def pct(q: float) -> float | None:
        return round(1000 * lat[min(len(lat) - 1, int(q * len(lat)))], 2) if lat else None

    return {"clients": n, "seconds": round(wall, 1), "requests": len(lat), "requests_per_second": round(len(lat) / wall, 1),
            "latency_ms": {"p50": pct(0.50), "p90": pct(0.90), "p99": pct(0.99),
                           "max": round(1000 * lat[-1], 2) if lat else None,
                           "mean": round(1000 * sum(lat) / len(lat), 2) if lat else None},
            "status": status, "transport_errors": errors}


# --------------------------------------------------------------------------- jobs


def run_jobs(svc: dict[str, Any], data: Path, inp: Path, seconds: float, tag: str, current: Path,
             ref: dict[str, str] | None) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """Jobs back to back until ``seconds`` have passed; each checked and its store dropped."""
    http = svc["http"]
    jobs = []
    t_end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < t_end or not jobs:
        label = f"{tag}-{i}"
        import tomllib

        spec = tomllib.loads(BS.write_job(data, label, inp).read_text())
        r = http.post("/jobs", json={"spec": spec, "base_dir": str(data)})
        r.raise_for_status()
        jid = r.json()["id"]
        current.write_text(jid)
        j = BS._bounded_wait(lambda jid=jid: (x := http.get(f"/jobs/{jid}").json())["state"] in BS.TERMINAL and x,
                             BS.SUBMIT_TIMEOUT_S, f"job {label}", poll=0.2)
        hashes = BS.store_hashes(data / f"{label}.avr")
        ref = ref or hashes
        jobs.append({"label": label, "state": j["state"], "blocks_done": j["blocks_done"],
                     "blocks_total": j["blocks_total"], "n_segments": j["n_segments"],
                     "server_s": j["finished_at"] - j["submitted_at"], "errors": len(j["errors"]),
                     "store": BS.compare(ref, hashes)})
        BS.drop_store(data, label)
        i += 1
    return jobs, ref


def throughput(jobs: list[dict[str, Any]]) -> dict[str, Any]:
    seg = sum(j["n_segments"] for j in jobs)
    sec = sum(j["server_s"] for j in jobs)
    return {"jobs": len(jobs), "segments": seg, "server_seconds": round(sec, 2),
            "segments_per_second": round(seg / sec, 1) if sec else None,
            "all_done": all(j["state"] == "done" and j["blocks_done"] == j["blocks_total"] for j in jobs),
            "all_stores_identical": all(j["store"]["block_files_identical"] for j in jobs)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--quiet-seconds", type=float, default=30.0)
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--segments", type=int, default=100_000)
    ap.add_argument("--child", nargs=4, metavar=("URL", "TOKEN_FILE", "CURRENT", "SECONDS"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        url, token_file, current, secs = a.child
        res = asyncio.run(_clients(url, Path(token_file).read_text().strip(), Path(current), float(secs),
                                   a.clients))
        print(json.dumps(res))
        return 0
    mach = C.machine()
    root = C.SCRATCH / "load"
    data = root / "data"
    cache = C.SCRATCH / "service" / "pocl-cache"  # bench_service.py's, warm after it ran
    data.mkdir(parents=True, exist_ok=True)
    src = C.dataset("spirals", a.segments)
    inp = data / src.name
    if not inp.exists():
        try:
            os.link(src, inp)
        except OSError:
            shutil.copyfile(src, inp)
    current = root / "current-job"
    current.write_text("")
    with BS.service(root, data, cache, "local") as svc:
        warm, ref = run_jobs(svc, data, inp, 0, "warmup", current, None)  # workers start, kernels load
        quiet, ref = run_jobs(svc, data, inp, a.quiet_seconds, "quiet", current, ref)
        child = subprocess.Popen([sys.executable, __file__, "--clients", str(a.clients), "--child", svc["url"],
                                  svc["token_file"], str(current), str(a.seconds)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=BS._env())
        time.sleep(1.0)  # let the clients connect before the first timed job
        loaded, ref = run_jobs(svc, data, inp, a.seconds - 1.0, "load", current, ref)
        out, err = child.communicate(timeout=a.seconds + 120)
        if child.returncode != 0:
            raise RuntimeError(f"load clients failed: {err[-2000:]}")
        clients = json.loads(out)
        health = svc["http"].get("/healthz").json()
    q, ld = throughput(quiet), throughput(loaded)
    drop = 1 - ld["segments_per_second"] / q["segments_per_second"] if q["segments_per_second"] else None
    payload = {"machine": mach, "segments_per_job": a.segments, "warmup": warm, "quiet": q, "load": ld,
               "clients": clients, "throughput_drop": round(drop, 4) if drop is not None else None,
               "quiet_jobs": quiet, "load_jobs": loaded, "healthz_after": health}
    lat = clients["latency_ms"]
    md = C.md_table(
        ["phase", "jobs", "segments/s (server)", "all done", "stores identical", "requests", "req/s",
         "p50 ms", "p90 ms", "p99 ms", "max ms", "errors"],
        [["quiet", q["jobs"], q["segments_per_second"], q["all_done"], q["all_stores_identical"], "", "", "", "", "",
          "", ""],
         [f"{a.clients} clients", ld["jobs"], ld["segments_per_second"], ld["all_done"], ld["all_stores_identical"],
          clients["requests"], clients["requests_per_second"], lat["p50"], lat["p90"], lat["p99"], lat["max"],
          sum(v for k, v in clients["status"].items() if k != "200") + sum(clients["transport_errors"].values())]])
    md += f"\nThroughput drop under load: {100 * drop:.1f} %.\n" if drop is not None else ""
    C.write_results("load_service", payload, md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
