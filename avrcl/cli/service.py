"""The service's commands: ``serve`` (the REST API, job queue and scheduler), and its
clients ``submit``, ``status``, ``cancel``, ``jobs`` (:mod:`avrcl.service.cli`'s
:class:`~avrcl.service.cli.ServiceClient`). ``python -m avrcl.service`` runs these
commands alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from . import Command
from .flags import add_device, add_json, device_from


def add_client(p: argparse.ArgumentParser) -> None:
    """How a client command finds the service: ``--config``, ``--url``, ``--token-file``."""
    p.add_argument("--config", default=None, help="service config TOML (default $AVRCL_SERVICE_CONFIG)")
    p.add_argument("--url", default=None, help="service URL (default $AVRCL_URL, else from the config)")
    p.add_argument("--token-file", default=None, help="file holding the bearer token (default $AVRCL_TOKEN, "
                                                      "else the config's token file)")


def _client(args: argparse.Namespace) -> Any:
    from ..service.cli import client_for

    return client_for(args.config, args.url, args.token_file)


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
    p.add_argument("--database", default=None, help="job database: an SQLite file (default STATE_DIR/jobs.sqlite) or a "
                   "postgresql://user@host:port/dbname URL")
    p.add_argument("--data-root", action="append", default=None, dest="data_roots",
                   help="folder jobs may read and write under (repeatable; replaces the config's)")
    p.add_argument("--executor", choices=("local", "dask", "slurm", "pbs"), default=None)
    p.add_argument("--workers", type=int, default=None, help="local worker processes (slurm/pbs: jobs)")
    p.add_argument("--dask-scheduler", default=None, help="Dask scheduler address or scheduler file")
    p.add_argument("--lease-seconds", type=float, default=None, help="claim lease (default 30 s)")
    p.add_argument("--max-attempts", type=int, default=None, help="attempts per block before the job fails")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    # The workers' device ([scheduler] device), before or after `serve`; no compile
    # notices (a server is no device command).
    add_device(p)


def serve_command(args: argparse.Namespace) -> int:
    from ..service.config import load_config
    from ..service.server import serve

    cfg = load_config(args.config)
    cfg = cfg.with_(host=args.host, port=args.port, state_dir=args.state_dir, database=args.database,
                    data_roots=tuple(args.data_roots) if args.data_roots else None, executor=args.executor,
                    workers=args.workers, dask_scheduler=args.dask_scheduler,
                    lease_seconds=args.lease_seconds, max_attempts=args.max_attempts, device=device_from(args))
    cfg = cfg.validate()
    from ..service.logs import configure

    configure(args.log_level)
    from ..service.server import StartupError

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
    add_json(p, "print the job as JSON")
    add_client(p)


def submit_command(args: argparse.Namespace) -> int:
    from ..jobs.jobfile import read_job_table
    from ..jobs.model import validate_table

    path = Path(args.job)
    spec = read_job_table(path)
    validate_table(spec, where=str(path))  # the service's own model: say what is wrong before sending
    client = _client(args)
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


def _follow(client: Any, job_id: str, as_json: bool, poll: float = 1.0) -> int:
    from ..service.cli import job_line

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
    add_json(p, None)
    add_client(p)


def status_command(args: argparse.Namespace) -> int:
    from ..service.cli import job_line

    client = _client(args)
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
    add_client(p)


def cancel_command(args: argparse.Namespace) -> int:
    client = _client(args)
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
    add_json(p, None)
    add_client(p)


def jobs_command(args: argparse.Namespace) -> int:
    from ..service.cli import job_line

    client = _client(args)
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


COMMANDS = (
    Command("serve", "run the preprocessing service: REST API, job queue and scheduler", configure_serve,
            serve_command),
    Command("submit", "submit a job file to the service", configure_submit, submit_command),
    Command("status", "show a job's (or every job's) state and progress", configure_status, status_command),
    Command("cancel", "cancel a queued or running job", configure_cancel, cancel_command),
    Command("jobs", "list the service's jobs", configure_jobs, jobs_command),
)
