"""The service's sub-commands, as ``configure_<name>(parser)`` / ``<name>_command(args)`` pairs
that ``avrcl.cli`` registers: ``serve``, ``submit``, ``status``, ``cancel``, ``jobs``.

The client commands find the service from ``--url``, else ``$AVRCL_URL``, else the
config (``--config`` / ``$AVRCL_SERVICE_CONFIG``); the token from ``--token-file``,
else ``$AVRCL_TOKEN``, else the config's token file (the one ``serve`` creates).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from avrcl.errors import AvrclError

from .config import load_config


class ServiceUnavailable(AvrclError):
    """The service cannot be reached or answered with an error."""


# ------------------------------------------------------------------------------------
# Client


class ServiceClient:
    """A small httpx client for the REST API; errors become :class:`ServiceUnavailable`."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0) -> None:
        import httpx

        self.url = url.rstrip("/")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def request(self, method: str, path: str, accept: tuple[int, ...] = (), **kw: Any) -> Any:
        """The answer's JSON; an error status (not in ``accept``) raises :class:`ServiceUnavailable`."""
        import httpx

        try:
            r = self._http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            raise ServiceUnavailable(f"cannot reach the avrcl service at {self.url}: {exc} "
                                     f"(is `avrcl serve` running? set --url or $AVRCL_URL)") from None
        if r.status_code >= 400 and r.status_code not in accept:
            try:
                detail = r.json().get("detail")
            except ValueError:
                detail = r.text[:200]
            raise ServiceUnavailable(f"{method} {path}: HTTP {r.status_code}: {detail}")
        return r.json()

    def submit(self, spec: dict[str, Any], base_dir: str) -> dict[str, Any]:
        return self.request("POST", "/jobs", json={"spec": spec, "base_dir": base_dir})

    def job(self, job_id: str) -> dict[str, Any]:
        return self.request("GET", f"/jobs/{job_id}")

    def jobs(self, state: str | None = None) -> list[dict[str, Any]]:
        return self.request("GET", "/jobs", params={"state": state} if state else None)["jobs"]

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self.request("POST", f"/jobs/{job_id}/cancel")

    def health(self) -> dict[str, Any]:
        return self.request("GET", "/healthz", accept=(503,))  # degraded: the body says why

    def close(self) -> None:
        self._http.close()


def _client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="service config TOML (default $AVRCL_SERVICE_CONFIG)")
    p.add_argument("--url", default=None, help="service URL (default $AVRCL_URL, else from the config)")
    p.add_argument("--token-file", default=None, help="file holding the bearer token (default $AVRCL_TOKEN, "
                                                      "else the config's token file)")


def client_from_args(args: argparse.Namespace) -> ServiceClient:
    cfg = load_config(getattr(args, "config", None))
    url = args.url or os.environ.get("AVRCL_URL") or cfg.url
    from .security import load_token, read_token_file

    if args.token_file:
        try:
            token: str | None = read_token_file(args.token_file)
        except FileNotFoundError:
            raise AvrclError(f"cannot read the token file {args.token_file}: no such file") from None
    else:
        token = load_token(cfg.token_path, cfg.token_env)
    return ServiceClient(url, token)


def _fmt_s(s: float | None) -> str:
    if s is None:
        return "-"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m{s % 60:02d}s" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def job_line(j: dict[str, Any]) -> str:
    """One job's line. Rate and ETA only once the service gives them (a few blocks
    finished after the kernels' warm-up); while the kernels warm up, that phase instead."""
    rate = "" if j.get("segments_per_second") is None else f"{j['segments_per_second']:.0f} seg/s"
    eta = "" if j["state"] in ("done", "failed", "cancelled") or j.get("eta_s") is None \
        else f" eta {_fmt_s(j['eta_s'])}"
    phase = f"  {j['phase']}: {_fmt_s(j.get('kernels_s'))} so far" if j.get("phase") else ""
    return (f"{j['id']}  {j['state']:<12} {j['blocks_done']:>6}/{j['blocks_total']:<6} "
            f"{j['percent']:5.1f}%  {rate:>14}  elapsed {_fmt_s(j.get('elapsed_s'))}{eta}{phase}  {j['name']}")


# ------------------------------------------------------------------------------------
# serve


def configure_serve(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=None, help="service config TOML (default $AVRCL_SERVICE_CONFIG; "
                                                  "deploy/service.toml is an annotated sample)")
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; any other needs the token "
                                                "on every endpoint)")
    p.add_argument("--port", type=int, default=None, help="port (default 8642; 0 picks a free one and prints it)")
    p.add_argument("--fd", type=int, default=None, help="serve on this already bound socket (file descriptor)")
    p.add_argument("--state-dir", default=None, help="database and token folder")
    p.add_argument("--database", default=None, help="SQLite job database (default STATE_DIR/jobs.sqlite)")
    p.add_argument("--data-root", action="append", default=None, dest="data_roots",
                   help="folder jobs may read and write under (repeatable; replaces the config's)")
    p.add_argument("--executor", choices=("local", "dask", "slurm", "pbs"), default=None)
    p.add_argument("--workers", type=int, default=None, help="local worker processes (slurm/pbs: jobs)")
    p.add_argument("--dask-scheduler", default=None, help="Dask scheduler address or scheduler file")
    p.add_argument("--lease-seconds", type=float, default=None, help="claim lease (default 30 s)")
    p.add_argument("--max-attempts", type=int, default=None, help="attempts per block before the job fails")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))


def serve_command(args: argparse.Namespace) -> int:
    from .server import serve

    cfg = load_config(args.config)
    cfg = cfg.with_(host=args.host, port=args.port, state_dir=args.state_dir, database=args.database,
                    data_roots=tuple(args.data_roots) if args.data_roots else None, executor=args.executor,
                    workers=args.workers, dask_scheduler=args.dask_scheduler,
                    lease_seconds=args.lease_seconds, max_attempts=args.max_attempts,
                    device=getattr(args, "device", None))  # `avrcl --device X serve`
    cfg = cfg.validate()
    from .logs import configure

    configure(args.log_level)
    from .server import StartupError

    try:
        serve(cfg, fd=args.fd, log_level=args.log_level)
    except StartupError as exc:
        print(f"avrcl serve: error: {exc}", file=sys.stderr)
        return 2  # refused to start: nothing ran
    return 0


# ------------------------------------------------------------------------------------
# submit / status / cancel / jobs


def configure_submit(p: argparse.ArgumentParser) -> None:
    p.add_argument("job", help="job file (TOML); relative paths in it resolve against its folder")
    p.add_argument("--wait", action="store_true", help="follow the job until it ends; exit 1 unless done")
    p.add_argument("--json", action="store_true", help="print the job as JSON")
    _client_args(p)


def submit_command(args: argparse.Namespace) -> int:
    from avrcl.jobfile import read_job_table
    from avrcl.jobmodel import validate_table

    path = Path(args.job)
    spec = read_job_table(path)
    validate_table(spec, where=str(path))  # the service's own model: say what is wrong before sending
    client = client_from_args(args)
    try:
        job = client.submit(spec, str(path.resolve().parent))
        if args.json and not args.wait:
            print(json.dumps(job, indent=2))
        else:
            print(f"submitted {job['id']} ({job['name']} -> {job['output']})")
        if not args.wait:
            return 0
        return _follow(client, job["id"], args.json)
    finally:
        client.close()


def _follow(client: ServiceClient, job_id: str, as_json: bool, poll: float = 1.0) -> int:
    last = ""
    while True:
        j = client.job(job_id)
        line = job_line(j)
        if line != last and not as_json:
            print(line, flush=True)
            last = line
        if j["state"] in ("done", "failed", "cancelled"):
            if as_json:
                print(json.dumps(j, indent=2))
            elif j.get("reason"):
                print(f"{j['state']}: {j['reason']}", file=sys.stderr)
            return 0 if j["state"] == "done" else 1
        time.sleep(poll)


def configure_status(p: argparse.ArgumentParser) -> None:
    p.add_argument("job", nargs="?", default=None, help="job id (default: the service and every job)")
    p.add_argument("--json", action="store_true")
    _client_args(p)


def status_command(args: argparse.Namespace) -> int:
    client = client_from_args(args)
    try:
        if args.job is None:
            health = client.health()
            jobs = client.jobs()
            if args.json:
                print(json.dumps({"health": health, "jobs": jobs}, indent=2))
                return 0
            sch = health.get("scheduler", {})  # a 503 of a failed database read has "detail" only
            print(f"service {client.url}: {health.get('status', 'degraded')} (avrcl {health.get('version', '?')}, "
                  f"executor {sch.get('executor', '?')}, job running: {sch.get('current_job') or 'none'})")
            for why in health.get("reasons", [health["detail"]] if "detail" in health else []):
                print(f"  degraded: {why}")
            for j in jobs:
                print(job_line(j))
            return 0
        j = client.job(args.job)
        if args.json:
            print(json.dumps(j, indent=2))
            return 0
        print(job_line(j))
        b = j["blocks"]
        print(f"  blocks: {b['done']} done, {b['running']} running, {b['pending']} pending, {b['failed']} failed "
              f"of {b['total']} ({j['blocks_skipped']} found in the store at start)")
        if j.get("kernels_s") is not None and not j.get("phase"):
            print(f"  kernels: ready on the workers in {j['kernels_s']:.1f} s before the first blocks")
        print(f"  output: {j['output']}")
        if j.get("reason"):
            print(f"  reason: {j['reason']}")
        for e in j["errors"][-20:]:
            print(f"  block {e['block']} attempt {e['attempt']}: {e['error']}")
        return 0
    finally:
        client.close()


def configure_cancel(p: argparse.ArgumentParser) -> None:
    p.add_argument("job", help="job id")
    _client_args(p)


def cancel_command(args: argparse.Namespace) -> int:
    client = client_from_args(args)
    try:
        j = client.cancel(args.job)
        print(f"{j['id']}: {j['state']}" + (" (cancel requested)" if j["cancel_requested"]
                                           and j["state"] != "cancelled" else ""))
        return 0
    finally:
        client.close()


def configure_jobs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--state", default=None, choices=("queued", "partitioning", "voxelizing", "done", "failed",
                                                     "cancelled"))
    p.add_argument("--json", action="store_true")
    _client_args(p)


def jobs_command(args: argparse.Namespace) -> int:
    client = client_from_args(args)
    try:
        jobs = client.jobs(args.state)
        if args.json:
            print(json.dumps(jobs, indent=2))
        elif not jobs:
            print("no jobs")
        else:
            for j in jobs:
                print(job_line(j))
        return 0
    finally:
        client.close()


COMMANDS = {
    "serve": ("run the preprocessing service (REST API + scheduler)", configure_serve, serve_command),
    "submit": ("submit a job file to the service", configure_submit, submit_command),
    "status": ("the service's state, or one job's", configure_status, status_command),
    "cancel": ("cancel a job", configure_cancel, cancel_command),
    "jobs": ("list the service's jobs", configure_jobs, jobs_command),
}


def main(argv: list[str] | None = None) -> int:
    """``python -m avrcl.service COMMAND``: the same commands without the avrcl CLI."""
    parser = argparse.ArgumentParser(prog="python -m avrcl.service")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (help_, configure, handler) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        configure(sp)
        sp.set_defaults(handler=handler)
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except AvrclError as exc:
        print(f"avrcl {args.command}: error: {exc}", file=sys.stderr)
        return 1
