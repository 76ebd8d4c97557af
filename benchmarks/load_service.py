"""Load on a live service: 50 clients poll a running job's status; this code against a baseline.

Per round, ``avrcl serve --port 0`` (local executor, 2 workers; bench_service.py's config
and PoCL cache layout) starts on a fresh state dir, runs one warm-up job (workers start,
kernels load), then runs the README's demo job (``avrcl generate spirals -n 100000``,
preset spirals, 256^3) back to back while a separate process, pinned to one core with
``taskset -c 1`` where taskset exists, runs ``--clients`` (default 50) asyncio clients,
each on its own keep-alive connection, polling ``GET /jobs/{id}`` of the job running now
as fast as answers come, for ``--seconds``. Rounds alternate between the baseline
(``--baseline``, default ``main``: that commit's avrcl, kernels and service extracted with
``git archive`` and run with ``PYTHONPATH``) and this checkout, ``--rounds`` of each, so
both see the same (shared, busy) machine; the load average is recorded per round.

Reported per round: request latency percentiles (p50, p90, p99, max, ms, client side),
requests per second, non-200 answers and transport errors, and that nothing is lost
(every job ``done`` with all its blocks, its store's block files byte-identical, sha256,
to the first job's); per variant the median of each figure with its range. Writes
``results/load_service.json`` and ``.md``.

    .venv/bin/python benchmarks/load_service.py [--rounds 3] [--seconds 20] [--baseline main]
    .venv/bin/python benchmarks/load_service.py --smoke      # seconds: this code, 4 clients, one job
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import _common as C  # noqa: E402
import bench_service as BS  # noqa: E402

THIS = "this checkout"

# --------------------------------------------------------------------------- load child


async def _get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, head: bytes) -> int:
    """One keep-alive HTTP/1.1 GET: send ``head``, read the status line, headers and
    Content-Length body; the status code."""
    writer.write(head)
    await writer.drain()
    status = int((await reader.readline()).split(b" ", 2)[1])
    length = 0
    while (line := await reader.readline()) not in (b"\r\n", b""):
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            length = int(value)
    await reader.readexactly(length)
    return status


def _job_id(current: Path) -> str:
    """The id of the job the main process runs now (written to ``current``); "" before any."""
    try:
        return current.read_text().strip()
    except OSError:
        return ""


class _Tally:
    """What the clients saw: latencies (s), answers by status code, transport errors by type."""

    def __init__(self) -> None:
        self.lat: list[float] = []
        self.status: dict[str, int] = {}
        self.errors: dict[str, int] = {}

    def answer(self, code: int, seconds: float) -> None:
        self.lat.append(seconds)
        self.status[str(code)] = self.status.get(str(code), 0) + 1

    def error(self, exc: BaseException) -> None:
        self.errors[type(exc).__name__] = self.errors.get(type(exc).__name__, 0) + 1


async def _measure(n: int, one: Callable[[], Awaitable[None]], tally: _Tally) -> dict[str, Any]:
    """Run ``n`` copies of the client ``one`` to their end; the figures with the wall time
    and this process's CPU share."""
    import resource

    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    await asyncio.gather(*(one() for _ in range(n)))
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_SELF)
    return _client_stats(n, wall, tally.lat, tally.status, tally.errors, cpu0, cpu1)


async def _clients(url: str, token: str, current: Path, seconds: float, n: int) -> dict[str, Any]:
    """``n`` clients, each on its own keep-alive connection, GET the current job as fast as
    answers come. A bare asyncio HTTP/1.1 client (no httpx): at ~20 us of CPU a request the
    generator is not what limits the rate (its CPU share is reported beside the figures)."""
    from urllib.parse import urlsplit

    u = urlsplit(url)
    tally = _Tally()
    stop = time.monotonic() + seconds

    def head(jid: str) -> bytes:
        path = f"/jobs/{jid}" if jid else "/jobs"
        return (f"GET {path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\nAuthorization: Bearer {token}\r\n"
                f"Accept: application/json\r\n\r\n").encode()

    async def one() -> None:
        jid, seen = _job_id(current), time.monotonic()
        request = head(jid)
        reader, writer = await asyncio.open_connection(u.hostname, u.port)
        try:
            while time.monotonic() < stop:
                if time.monotonic() - seen > 1.0:  # follow the job the main process runs now
                    jid, seen = _job_id(current) or jid, time.monotonic()
                    request = head(jid)
                t0 = time.perf_counter()
                try:
                    code = await _get(reader, writer, request)
                    tally.answer(code, time.perf_counter() - t0)
                except (OSError, ValueError, IndexError, asyncio.IncompleteReadError) as exc:
                    tally.error(exc)
                    writer.close()
                    reader, writer = await asyncio.open_connection(u.hostname, u.port)
        finally:
            writer.close()

    return await _measure(n, one, tally)


async def _clients_httpx(url: str, token: str, current: Path, seconds: float, n: int) -> dict[str, Any]:
    """The same load through ``httpx.AsyncClient`` (``--client httpx``, the issue's set-up): about
    1 ms of CPU a request, so on one shared core the generator itself limits the rate."""
    import httpx

    tally = _Tally()
    stop = time.monotonic() + seconds

    async def one() -> None:
        async with httpx.AsyncClient(base_url=url, timeout=30, headers={"Authorization": f"Bearer {token}"}) as http:
            jid, seen = _job_id(current), time.monotonic()
            while time.monotonic() < stop:
                if time.monotonic() - seen > 1.0:
                    jid, seen = _job_id(current) or jid, time.monotonic()
                t0 = time.perf_counter()
                try:
                    r = await http.get(f"/jobs/{jid}" if jid else "/jobs")
                    tally.answer(r.status_code, time.perf_counter() - t0)
                except httpx.HTTPError as exc:
                    tally.error(exc)

    return await _measure(n, one, tally)


def _client_stats(n: int, wall: float, lat: list[float], status: dict[str, int], errors: dict[str, int],
                  cpu0: Any, cpu1: Any) -> dict[str, Any]:
    lat.sort()

    def pct(q: float) -> float | None:
        return round(1000 * lat[min(len(lat) - 1, int(q * len(lat)))], 2) if lat else None

    return {"clients": n, "seconds": round(wall, 1), "requests": len(lat),
            "requests_per_second": round(len(lat) / wall, 1),
            "client_cpu_share": round((cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) / wall, 3),
            "latency_ms": {"p50": pct(0.50), "p90": pct(0.90), "p99": pct(0.99),
                           "max": round(1000 * lat[-1], 2) if lat else None,
                           "mean": round(1000 * sum(lat) / len(lat), 2) if lat else None},
            "status": status, "transport_errors": errors}


def _start_clients(svc: dict[str, Any], current: Path, seconds: float, clients: int,
                   kind: str = "raw") -> subprocess.Popen[str]:
    """The load generator, a separate process on one core (taskset), so the clients' own
    CPU time is bounded and visible instead of hidden in the service's figures."""
    pin = ["taskset", "-c", "1"] if shutil.which("taskset") and (os.cpu_count() or 1) > 1 else []
    return subprocess.Popen([*pin, sys.executable, __file__, "--clients", str(clients), "--client", kind,
                             "--child", svc["url"], svc["token_file"], str(current), str(seconds)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=BS.service_env())


def _finish_clients(child: subprocess.Popen[str], seconds: float) -> dict[str, Any]:
    out, err = child.communicate(timeout=seconds + 120)
    if child.returncode != 0:
        raise RuntimeError(f"load clients failed: {err[-2000:]}")
    return json.loads(out)


# --------------------------------------------------------------------------- services


@contextlib.contextmanager
def serve(root: Path, data: Path, cache: Path, pythonpath: Path | None) -> Iterator[dict[str, Any]]:
    """bench_service.service(), with the code of ``pythonpath`` (None: this checkout)."""
    if pythonpath is None:
        with BS.service(root, data, cache, "local") as svc:
            yield svc
        return
    real = BS.service_env

    def env(**extra: str) -> dict[str, str]:
        return {**real(**extra), "PYTHONPATH": str(pythonpath)}

    BS.service_env = env  # the serve child only; restored at once
    try:
        with BS.service(root, data, cache, "local") as svc:
            BS.service_env = real
            yield svc
    finally:
        BS.service_env = real


def run_jobs(svc: dict[str, Any], data: Path, inp: Path, seconds: float, tag: str, current: Path,
             ref: dict[str, str] | None, spec_extra: dict[str, Any] | None = None,
             wait: bool = True) -> tuple[list[dict[str, Any]], dict[str, str]]:
    """Jobs back to back until ``seconds`` have passed (at least one); each checked and its
    store dropped. ``wait=False``: submit one and return (the smoke run)."""
    http = svc["http"]
    jobs = []
    t_end = time.monotonic() + seconds
    i = 0
    while time.monotonic() < t_end or not jobs:
        label = f"{tag}-{i}"
        spec = tomllib.loads(BS.write_job(data, label, inp).read_text())
        for table, values in (spec_extra or {}).items():
            spec.setdefault(table, {}).update(values)
        r = http.post("/jobs", json={"spec": spec, "base_dir": str(data)})
        r.raise_for_status()
        jid = r.json()["id"]
        current.write_text(jid)
        if not wait:
            return [{"label": label, "id": jid}], ref or {}
        j = BS.bounded_wait(lambda jid=jid: (x := http.get(f"/jobs/{jid}").json())["state"] in BS.TERMINAL and x,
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


def _round(variant: str, pythonpath: Path | None, root: Path, data: Path, inp: Path, cache: Path,
           current: Path, a: argparse.Namespace, ref: dict[str, str] | None, k: int
           ) -> tuple[dict[str, Any], dict[str, str] | None]:
    load_start = C.loadavg()
    tag = "base" if pythonpath else "this"
    with serve(root, data, cache, pythonpath) as svc:
        _, ref = run_jobs(svc, data, inp, 0, f"{tag}{k}-warm", current, ref)  # workers start, kernels load
        server = _serve_process()
        cpu0, t0 = _cpu_seconds(server), time.perf_counter()
        child = _start_clients(svc, current, a.seconds, a.clients, a.client)
        time.sleep(1.0)  # let the clients connect before the first timed job
        jobs, ref = run_jobs(svc, data, inp, a.seconds - 1.0, f"{tag}{k}-load", current, ref)
        clients = _finish_clients(child, a.seconds)
        cpu1, t1 = _cpu_seconds(server), time.perf_counter()
        health = svc["http"].get("/healthz")
    clients["service_cpu_share"] = round((cpu1 - cpu0) / (t1 - t0), 3) if server is not None else None
    return {"variant": variant, "round": k, "loadavg_start": load_start, "loadavg_end": C.loadavg(),
            "clients": clients, "jobs": jobs, "healthz_status": health.status_code,
            "all_done": all(j["state"] == "done" and j["blocks_done"] == j["blocks_total"] for j in jobs),
            "all_stores_identical": all(j["store"]["block_files_identical"] for j in jobs)}, ref


def _serve_process() -> Any:
    """The ``avrcl serve`` child (its main process: API, scheduler; not the pool workers)."""
    try:
        import psutil
    except ImportError:
        return None
    for c in psutil.Process().children():
        with contextlib.suppress(psutil.Error):
            if "serve" in c.cmdline():
                return c
    return None


def _cpu_seconds(proc: Any) -> float:
    if proc is None:
        return 0.0
    t = proc.cpu_times()
    return t.user + t.system


def _median_range(values: list[float | None]) -> dict[str, float | None]:
    vals = [v for v in values if v is not None]
    if not vals:
        return {"median": None, "min": None, "max": None}
    return {"median": round(statistics.median(vals), 2), "min": round(min(vals), 2), "max": round(max(vals), 2)}


def summarize(rounds: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for variant in dict.fromkeys(r["variant"] for r in rounds):
        rs = [r for r in rounds if r["variant"] == variant]
        out[variant] = {
            "rounds": len(rs),
            **{q: _median_range([r["clients"]["latency_ms"][q] for r in rs]) for q in ("p50", "p90", "p99", "max")},
            "requests_per_second": _median_range([r["clients"]["requests_per_second"] for r in rs]),
            "client_cpu_share": _median_range([r["clients"].get("client_cpu_share") for r in rs]),
            "service_cpu_share": _median_range([r["clients"].get("service_cpu_share") for r in rs]),
            "errors": sum(sum(v for s, v in r["clients"]["status"].items() if s != "200")
                          + sum(r["clients"]["transport_errors"].values()) for r in rs),
            "jobs": sum(len(r["jobs"]) for r in rs),
            "job_segments_per_second": _median_range([sum(j["n_segments"] for j in r["jobs"])
                                                      / sum(j["server_s"] for j in r["jobs"]) for r in rs]),
            "all_done": all(r["all_done"] for r in rs), "all_stores_identical": all(r["all_stores_identical"] for r in rs),
            "loadavg_1min": _median_range([r["loadavg_start"][0] for r in rs])}
    return out


def _fmt(m: dict[str, float | None]) -> str:
    return "-" if m["median"] is None else f"{m['median']:g} ({m['min']:g}-{m['max']:g})"


def smoke(a: argparse.Namespace, out_dir: Path) -> int:
    """Seconds, not minutes: this checkout's service, a tiny job submitted and cancelled,
    4 clients polling it for 1.5 s; every answer a 200."""
    root = Path(tempfile.mkdtemp(prefix="avrcl-load-smoke-"))
    try:
        data = root / "data"
        data.mkdir()
        src = C.dataset("spirals", 2000)
        inp = data / src.name
        shutil.copyfile(src, inp)
        current = root / "current-job"
        current.write_text("")
        with BS.service(root, data, root / "pocl-cache", "local") as svc:
            jobs, _ = run_jobs(svc, data, inp, 0, "smoke", current, None,
                               spec_extra={"grid": {"resolution": 32, "block_size": 16}}, wait=False)
            # cancelled at once: no kernel build to wait for when the service stops
            svc["http"].post(f"/jobs/{jobs[0]['id']}/cancel").raise_for_status()
            child = _start_clients(svc, current, 1.5, 4)
            clients = _finish_clients(child, 1.5)
        bad = {s: n for s, n in clients["status"].items() if s != "200"}
        ok = clients["requests"] > 0 and not bad and not clients["transport_errors"]
        C.write_results("load_service_smoke", {"smoke": True, "clients": clients, "ok": ok},
                        f"smoke: {clients['requests']} requests, status {clients['status']}, "
                        f"errors {clients['transport_errors']}\n", out_dir=out_dir)
        if not ok:
            print(f"smoke run failed: {clients}", file=sys.stderr)
            return 1
        print(f"smoke ok: {clients['requests']} requests, p99 {clients['latency_ms']['p99']} ms")
        return 0
    finally:
        shutil.rmtree(root, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3, help="rounds per variant, alternating")
    ap.add_argument("--seconds", type=float, default=20.0, help="load phase of each round")
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--segments", type=int, default=100_000)
    ap.add_argument("--client", choices=("raw", "httpx"), default="raw",
                    help="load generator: bare asyncio HTTP/1.1 (default) or httpx.AsyncClient")
    ap.add_argument("--baseline", default="main", help="commit to compare with; '' for this checkout only")
    ap.add_argument("--child", nargs=4, metavar=("URL", "TOKEN_FILE", "CURRENT", "SECONDS"), help=argparse.SUPPRESS)
    a = C.parse_args(ap, smoke={})  # --smoke and --out-dir, as every benchmark has them
    if a.child:
        url, token_file, current, secs = a.child
        fn = _clients_httpx if a.client == "httpx" else _clients
        res = asyncio.run(fn(url, Path(token_file).read_text().strip(), Path(current), float(secs), a.clients))
        print(json.dumps(res))
        return 0
    if a.smoke:
        return smoke(a, C.OUT)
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
    rounds: list[dict[str, Any]] = []
    ref = None
    with tempfile.TemporaryDirectory(prefix="avrcl-load-base-") as tmp:
        variants: list[tuple[str, Path | None]] = [(THIS, None)]
        if a.baseline:
            base = subprocess.run(["git", "-C", str(C.ROOT), "rev-parse", "--short", a.baseline], check=True,
                                  capture_output=True, text=True).stdout.strip()
            variants.insert(0, (f"{a.baseline} ({base})", C.extract_commit(a.baseline, Path(tmp), ("kernels", "service"))))
        for k in range(a.rounds):
            for name, path in variants:
                r, ref = _round(name, path, root, data, inp, cache, current, a, ref, k)
                rounds.append(r)
                lat = r["clients"]["latency_ms"]
                print(f"round {k} {name}: p50 {lat['p50']} ms, p99 {lat['p99']} ms, "
                      f"{r['clients']['requests_per_second']} req/s, load {r['loadavg_start']}", flush=True)
    summary = summarize(rounds)
    payload = {"machine": mach, "segments_per_job": a.segments, "clients": a.clients, "client": a.client,
               "seconds": a.seconds,
               "pinned_clients": bool(shutil.which("taskset")), "summary": summary, "rounds": rounds}
    md = C.md_table(
        ["code", "rounds", "jobs", "job segments/s", "all done, stores identical", "req/s", "p50 ms", "p90 ms", "p99 ms", "max ms",
         "errors", "service CPU (cores)", "client CPU (cores)", "load avg (1 min)"],
        [[v, s["rounds"], s["jobs"], _fmt(s["job_segments_per_second"]), s["all_done"] and s["all_stores_identical"], _fmt(s["requests_per_second"]),
          _fmt(s["p50"]), _fmt(s["p90"]), _fmt(s["p99"]), _fmt(s["max"]), s["errors"], _fmt(s["service_cpu_share"]),
          _fmt(s["client_cpu_share"]), _fmt(s["loadavg_1min"])]
         for v, s in summary.items()])
    md += (f"\n\n{a.clients} clients ({a.client}) polling `GET /jobs/{{id}}` for {a.seconds:g} s per round from a process pinned "
           f"to one core, while the demo job ({a.segments} segments) runs back to back; medians over rounds, "
           f"range in brackets; rounds alternate between the variants.\n")
    C.write_results("load_service" if a.client == "raw" else "load_service_httpx", payload, md, out_dir=a.out_dir)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
