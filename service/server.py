"""Running the service: the job database, the scheduler thread and uvicorn in one process."""

from __future__ import annotations

import asyncio
import logging
import socket
import sqlite3
import sys
from typing import Any

from avrcl.core.errors import AvrclError

from .api import create_app
from .config import ServiceConfig
from .db import JobDatabase
from .db_postgres import PostgresUnavailable, redact
from .executors import import_jobqueue
from .logs import install_all
from .scheduler import Scheduler
from .security import load_token, os_reason

log = logging.getLogger(__name__)


class StartupError(AvrclError):
    """The service cannot start: its state folder, database or token file is unusable."""


def _why(exc: BaseException) -> str:
    if isinstance(exc, PostgresUnavailable | AvrclError):
        return str(exc)
    if isinstance(exc, sqlite3.Error):
        return f"{exc} (is it a folder, or in a folder that is not writable?)"
    return os_reason(exc)


def _check_device(spec: str, db: JobDatabase) -> None:
    """Refuse to start when the local workers' device (``[scheduler] device``) is not
    here: each worker would fail every block otherwise. (Dask workers choose on their
    own hosts.)"""
    from avrcl.ocl import select_device

    try:
        select_device(spec)
    except AvrclError as exc:
        db.close()
        raise StartupError(f"[scheduler] device {spec!r}: {exc}") from None


def build_service(config: ServiceConfig, *, start_scheduler: bool = True, bound_host: str | None = None,
                  executor: Any = None) -> tuple[Any, JobDatabase, Scheduler | None]:
    """The app, its job database and (unless ``start_scheduler`` is False) a scheduler, not started;
    :class:`StartupError` when the state folder, database or token file cannot be used."""
    target = config.database_target
    try:
        db = JobDatabase(target)
    except (OSError, sqlite3.Error, AvrclError) as exc:  # a URL is named without its password
        where = redact(target) if isinstance(target, str) else f"{target}"
        state = "" if isinstance(target, str) else f" (the state folder is {config.state_path})"
        raise StartupError(f"cannot open the job database {where}: {_why(exc)}{state}") from None
    try:
        token = load_token(config.token_path, config.token_env, create=True)
    except (OSError, AvrclError) as exc:
        db.close()
        raise StartupError(str(exc) if isinstance(exc, AvrclError) else
                           f"cannot create the token file {config.token_path}: {_why(exc)}") from None
    if config.device and config.executor == "local" and executor is None:
        _check_device(config.device, db)
    if config.executor in ("slurm", "pbs") and executor is None:
        try:
            import_jobqueue()  # here, in the main thread (see import_jobqueue)
        except ImportError as exc:
            db.close()
            raise StartupError(f"executor {config.executor!r} needs dask-jobqueue (pip install 'avrcl[cluster]'): "
                               f"{_why(exc)}") from None
    scheduler = Scheduler(db, config, executor=executor) if start_scheduler else None
    app = create_app(config, db, token=token, scheduler=scheduler, bound_host=bound_host)
    return app, db, scheduler


def serve(config: ServiceConfig, *, fd: int | None = None, log_level: str = "info",
          start_scheduler: bool = True) -> None:
    """Serve until SIGINT/SIGTERM; on a clean stop the running job goes back to the queue.

    ``fd``: an already bound listening socket (tests bind port 0 themselves). With port 0
    and no fd, the port the OS picked is printed as ``listening on http://HOST:PORT``.
    """
    import uvicorn

    bound = config.host
    if fd is not None:
        with socket.socket(fileno=socket.dup(fd)) as s:
            bound = s.getsockname()[0]
    app, db, scheduler = build_service(config, start_scheduler=start_scheduler, bound_host=bound)

    class Server(uvicorn.Server):
        async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
            await super().shutdown(sockets)
            # Here, not after run(): uvicorn re-raises the SIGTERM/SIGINT it caught once
            # run() unwinds, which ends the process before any `finally` of ours.
            if scheduler is not None:
                await asyncio.to_thread(scheduler.stop)

        async def startup(self, sockets: list[socket.socket] | None = None) -> None:
            await super().startup(sockets)
            for srv in getattr(self, "servers", []):
                for s in srv.sockets:
                    host, port = s.getsockname()[:2]
                    print(f"avrcl serve: listening on http://{host}:{port}", flush=True)

    uv = uvicorn.Config(app, host=config.host, port=config.port, fd=fd, log_level=log_level,
                        lifespan="off", access_log=False, server_header=False)
    install_all()  # uvicorn's handlers exist now: escape and fold theirs too
    server = Server(uv)
    if scheduler is not None:
        scheduler.start()
    print(f"avrcl serve: database {db.path}, executor {config.executor}, data roots "
          f"{', '.join(map(str, config.roots))}", file=sys.stderr, flush=True)
    try:
        server.run()
    finally:
        if scheduler is not None:
            scheduler.stop()
        db.close()
