"""The REST API (FastAPI): submit, list, inspect and cancel jobs; health, metrics, preview.

Security: the bearer token is required for ``POST /jobs`` and ``POST /jobs/{id}/cancel``
always, and for every endpoint (the status page included) when the server is bound
to anything but a loopback address. A request whose ``Host`` header names another
host than the bound address (or ``[server] allowed_hosts``) is refused with 400, so a
DNS-rebinding page cannot read the loopback endpoints. Every error is a 4xx with a
``{"detail": ...}`` message (FastAPI's own 422 for a body that is not JSON or not the
documented shape); a job database that cannot be written (or read) answers 503 with the
reason and ``Retry-After``, nothing changed; an unexpected exception becomes a 500
with a one-line message, never a traceback.

``/healthz`` answers 200 ``{"status": "ok"}``, or 503 ``{"status": "degraded",
"reasons": [...]}`` when the job database cannot be written, a job or block waited past
its lease with nobody taking it over, the scheduler thread is not running or the
executor cannot start: the status code is what load balancers, Kubernetes probes and
``curl -f`` look at, the reasons are for people.

Endpoints (OpenAPI schema at ``/openapi.json``, docs at ``/docs``)::

    POST /jobs                    submit {"spec": {job table}, "base_dir": "/data/x"} -> 201
    GET  /jobs[?state=...]        summaries, newest first
    GET  /jobs/{id}               state, blocks done of total, rate, ETA, per-block errors
    POST /jobs/{id}/cancel        cancel (queued: at once; running: at the next step)
    GET  /jobs/{id}/preview.png   the store rendered as far as it is done
    GET  /jobs/{id}/view/         the interactive viewer of a finished job's store (avrcl.view)
    GET  /healthz                 liveness + scheduler/executor state
    GET  /metrics                 Prometheus text format
    GET  /                        the status page
"""

from __future__ import annotations

import contextlib
import json
import logging
import sqlite3
import tempfile
import threading
import time
import uuid
from importlib import resources
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field

from avrcl import __version__
from avrcl.core.astlock import parsing
from avrcl.core.errors import AvrclError, SceneError
from avrcl.jobs.model import JobError, JobModel, describe_error
from avrcl.jobs.paths import conflicting_job
from avrcl.view.app import ViewStore, add_view_routes

from .config import ServiceConfig
from .db import JobDatabase
from .security import HostCheck, PathNotAllowed, allowed_hosts, is_loopback, real_path, token_matches
from .state import TERMINAL_JOB_STATES, JobState, progress
from .validation import JobInvalid, JobTooLarge, validate_job

log = logging.getLogger(__name__)

DB_RETRY_AFTER_S = 30  # Retry-After of a 503 for a job database that failed
STATUS_TTL_S = 0.25  # how far GET /jobs and GET /jobs/{id} may lag the scheduler (see _Snapshots)


# ------------------------------------------------------------------------------------
# Schemas


class JobSubmission(BaseModel):
    """A job: the same table a TOML job file holds, as JSON."""

    model_config = ConfigDict(extra="forbid")
    spec: JobModel = Field(description="the job table ([job], [[inputs]], [grid], [scene], [sh], "
                                       "[resources]) as in a TOML job file, checked by the same model")
    base_dir: str | None = Field(None, description="folder that relative paths in spec resolve against; "
                                                   "default: the first data root", max_length=4096)


class ErrorOut(BaseModel):
    detail: str


class BlockErrorOut(BaseModel):
    block: str = Field(description="block key, JSON")
    attempt: int
    error: str
    at: float = Field(description="seconds since the epoch")


class FailedBlockOut(BaseModel):
    block: str
    attempts: int
    error: str | None


class BlockCountsOut(BaseModel):
    pending: int
    running: int
    done: int
    failed: int
    total: int


class JobSummary(BaseModel):
    id: str
    name: str
    state: JobState
    output: str
    reason: str | None = Field(description="why it failed or was cancelled")
    cancel_requested: bool
    submitted_at: float
    started_at: float | None
    finished_at: float | None
    blocks_done: int
    blocks_total: int
    percent: float
    n_segments: int | None
    segments_per_second: float | None = Field(description="this run's rate, once a few blocks finished "
                                                          "after the kernels' warm-up")
    elapsed_s: float | None
    eta_s: float | None = Field(description="seconds left at this run's block rate (given with the rate)")
    phase: str | None = Field(None, description="what the job does beyond its state: 'compiling OpenCL kernels "
                                                "(first run; cached afterwards)' before the first blocks")
    kernels_s: float | None = Field(None, description="seconds the workers took to get the OpenCL kernels "
                                                      "ready before the first blocks (so far, while `phase` "
                                                      "says so); null where this service did not drive the job")


class JobDetail(JobSummary):
    blocks: BlockCountsOut
    blocks_skipped: int = Field(description="blocks found already in the store when the job (re)started")
    claims: int = Field(description="times a coordinator took the job (more than 1: it was resumed)")
    failed_blocks: list[FailedBlockOut]
    errors: list[BlockErrorOut] = Field(description="every failed block attempt, oldest first")
    stage: dict[str, Any] | None = Field(description="latest progress report of the running stage")


class JobList(BaseModel):
    jobs: list[JobSummary]


class Health(BaseModel):
    status: str = Field(description="ok (HTTP 200) or degraded (HTTP 503)")
    reasons: list[str] = Field(description="why degraded, one line each; empty when ok")
    version: str
    database: str
    scheduler: dict[str, Any]


# ------------------------------------------------------------------------------------


class _BodyLimit:
    """ASGI middleware: refuse request bodies over ``limit`` bytes with 413, before they are read
    into memory (Content-Length checked up front, chunked bodies counted as they arrive)."""

    def __init__(self, app: Any, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    await self._reject(send, 400, "Content-Length is not a number")
                    return
                if n > self.limit:
                    await self._reject(send, 413, f"request body over {self.limit} bytes")
                    return
        seen = 0
        too_large = False

        async def limited() -> dict[str, Any]:
            # Past the limit the app sees the body end (raising here would reach FastAPI's
            # body parser, which turns any exception into a 400); its answer is then
            # replaced by the 413.
            nonlocal seen, too_large
            if too_large:
                return {"type": "http.disconnect"}
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    too_large = True
                    return {"type": "http.request", "body": b"", "more_body": False}
            return msg

        async def guarded_send(message: dict[str, Any]) -> None:
            if not too_large:
                await send(message)

        await self.app(scope, limited, guarded_send)
        if too_large:
            await self._reject(send, 413, f"request body over {self.limit} bytes")

    @staticmethod
    async def _reject(send: Any, status: int, detail: str) -> None:
        body = json.dumps({"detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})



def _summary(db: JobDatabase, row: dict[str, Any], now: float,
             phase: tuple[str | None, float | None] = (None, None)) -> dict[str, Any]:
    """``phase``: (phase, kernels_s) from the scheduler driving the job (``Scheduler.job_phase``)."""
    counts = db.block_counts(row["id"])
    total = row["n_blocks"] if row["n_blocks"] is not None else counts.total
    p = progress(state=row["state"], blocks_done=counts.done, blocks_total=total or 0,
                 n_segments=row["n_segments"], started_at=row["started_at"], finished_at=row["finished_at"],
                 run_started_at=row["run_started_at"], run_blocks_done=row["run_blocks_done"], now=now)
    return {"id": row["id"], "name": row["name"], "state": row["state"], "output": row["output"],
            "reason": row["reason"], "cancel_requested": bool(row["cancel_requested"]),
            "submitted_at": row["submitted_at"], "started_at": row["started_at"],
            "finished_at": row["finished_at"], "blocks_done": p.blocks_done, "blocks_total": p.blocks_total,
            "percent": round(p.percent, 3), "n_segments": row["n_segments"],
            "segments_per_second": p.segments_per_second, "elapsed_s": p.elapsed_s, "eta_s": p.eta_s,
            "phase": phase[0] if row["state"] not in TERMINAL_JOB_STATES else None,
            "kernels_s": None if phase[1] is None else round(phase[1], 3), "_counts": counts}


def _detail(db: JobDatabase, row: dict[str, Any], live: dict[str, Any] | None, now: float,
            phase: tuple[str | None, float | None] = (None, None)) -> dict[str, Any]:
    s = _summary(db, row, now, phase)
    c = s.pop("_counts")
    s["blocks"] = {"pending": c.pending, "running": c.running, "done": c.done, "failed": c.failed,
                   "total": c.total}
    s["blocks_skipped"] = row["blocks_skipped"]
    s["claims"] = row["claims"]
    s["failed_blocks"] = [{"block": b["key"], "attempts": b["attempts"], "error": b["error"]}
                          for b in db.failed_blocks(row["id"])]
    s["errors"] = [{"block": e["key"], "attempt": e["attempt"], "error": e["error"], "at": e["at"]}
                   for e in db.block_errors(row["id"])]
    s["stage"] = live
    return s


def _prom_labels(**kw: str) -> str:
    inner = ",".join(f'{k}="{str(v).replace(chr(92), chr(92) * 2).replace(chr(34), chr(92) + chr(34))}"'
                     for k, v in kw.items())
    return "{" + inner + "}" if inner else ""


def metrics_text(db: JobDatabase, scheduler: Any | None) -> str:
    """Prometheus text exposition format 0.0.4."""
    m = db.metrics()
    out: list[str] = []

    def metric(name: str, kind: str, help_: str, samples: list[tuple[dict[str, str], float]]) -> None:
        out.append(f"# HELP {name} {help_}")
        out.append(f"# TYPE {name} {kind}")
        for labels, value in samples:
            out.append(f"{name}{_prom_labels(**labels)} {float(value):.17g}")

    metric("avrcl_jobs", "gauge", "Jobs in the database by state.",
           [({"state": s.value}, m["jobs"].get(s.value, 0)) for s in JobState])
    metric("avrcl_blocks", "gauge", "Blocks of all jobs by state.",
           [({"state": s}, m["blocks"].get(s, 0)) for s in ("pending", "running", "done", "failed")])
    metric("avrcl_block_attempt_failures_total", "counter", "Failed block attempts, all jobs.",
           [({}, m["block_errors"])])
    metric("avrcl_block_seconds", "summary", "Worker seconds of successful block attempts.", [])
    out.append(f"avrcl_block_seconds_sum {m['block_seconds_sum']:.17g}")
    out.append(f"avrcl_block_seconds_count {m['block_seconds_count']}")
    if scheduler is not None:
        st = scheduler.stats
        metric("avrcl_scheduler_blocks_submitted_total", "counter", "Block tasks this process submitted.",
               [({}, st["blocks_submitted"])])
        metric("avrcl_scheduler_commits_total", "counter", "Manifest commits this process made.",
               [({}, st["commits"])])
        metric("avrcl_scheduler_commit_seconds_total", "counter", "Seconds spent committing to manifests.",
               [({}, st["commit_seconds"])])
        metric("avrcl_scheduler_up", "gauge", "1 while this process's scheduler thread runs.",
               [({}, 1 if scheduler.running else 0)])
    return "\n".join(out) + "\n"


class _Previewer:
    """Renders a store with :mod:`avrcl.render`, one at a time, cached per manifest version,
    on ``device`` (the service's ``[scheduler] device``; None: the default choice)."""

    def __init__(self, device: str | None = None) -> None:
        self.device = device or None
        self._lock = threading.Lock()
        self._cache: dict[tuple[str, int, int, int], bytes] = {}

    def png(self, store_path: str, width: int, height: int) -> bytes:
        manifest = Path(store_path) / "manifest.json"
        try:
            stamp = manifest.stat().st_mtime_ns
        except FileNotFoundError:
            raise _NotYet("the job's store has no manifest yet") from None
        key = (store_path, stamp, width, height)
        with self._lock:
            if key in self._cache:
                return self._cache[key]
            try:
                with parsing():  # a first import on a server thread (avrcl.core.astlock)
                    from avrcl.io.imageio import write_png
                    from avrcl.ocl import get_runtime
                    from avrcl.render import Renderer, RenderSettings
                    from avrcl.store import open_store
            except ImportError as exc:
                raise _NotYet(f"the renderer is not available in this installation ({exc})") from None
            store = open_store(store_path)
            if not store.blocks():
                raise _NotYet("no block is in the store yet; try again when some are done")
            renderer = Renderer(store, get_runtime(self.device))
            settings = RenderSettings()
            result = renderer.render(renderer.default_camera(settings, width, height), settings)
            with tempfile.TemporaryDirectory(prefix="avrcl-preview-") as d:
                out = Path(d) / "preview.png"
                write_png(out, result.image, result.metadata())
                data = out.read_bytes()
            self._cache = {k: v for k, v in self._cache.items() if k[0] != store_path}
            self._cache[key] = data
            return data


class _NotYet(Exception):
    pass


class _Snapshots:
    """Encoded answers of the status endpoints, shared by every client for ``ttl`` seconds
    (a finished job's for good: it changes no more). Fifty clients polling one running
    job cost one database read and one encoding per ``ttl``, not fifty: before, each poll
    took a thread and five queries, and the pollers' threads queued behind each other and
    the scheduler for the GIL (p99 in seconds). Submit and cancel clear it, so a client
    sees its own change at once; the scheduler's changes show within ``ttl``."""

    def __init__(self, ttl: float, max_entries: int = 2048) -> None:
        self.ttl, self.max_entries = ttl, max_entries
        self._lock = threading.Lock()
        self._data: dict[tuple[Any, ...], tuple[float, bytes]] = {}

    def get(self, key: tuple[Any, ...]) -> bytes | None:
        hit = self._data.get(key)
        return hit[1] if hit is not None and hit[0] > time.monotonic() else None

    def put(self, key: tuple[Any, ...], data: bytes, final: bool = False) -> None:
        with self._lock:
            if len(self._data) >= self.max_entries:
                self._data.clear()
            self._data[key] = (float("inf") if final else time.monotonic() + self.ttl, data)

    def clear(self) -> None:
        with self._lock:
            self._data.clear()


def _unfinished_jobs(db: JobDatabase, config: ServiceConfig) -> list[tuple[str, Any]]:
    """(id, JobSpec) of the queued and running jobs, for the overlap check at submission."""
    from avrcl.jobs.jobfile import job_from_dict

    out = []
    for state in JobState:
        if state in TERMINAL_JOB_STATES:
            continue
        for row in db.list_jobs(state.value, config.limits.max_queued_jobs + 1):
            try:
                out.append((row["id"], job_from_dict(json.loads(row["spec"]), row["base_dir"],
                                                     limits=config.limits.for_jobfile())))
            except (AvrclError, ValueError):  # validated at its submission; a changed limit
                continue
    return out


def _safe(text: str) -> str:
    # Messages quote user input, which may hold lone surrogates that UTF-8 cannot encode.
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def _err(status: int, detail: str, **headers: str) -> HTTPException:
    return HTTPException(status_code=status, detail=_safe(detail), headers=headers or None)


def create_app(config: ServiceConfig, db: JobDatabase, *, token: str | None, scheduler: Any | None = None,
               bound_host: str | None = None) -> FastAPI:
    """The FastAPI app over ``db``; ``bound_host`` (default ``config.host``) decides whether
    every endpoint needs the token (any non-loopback address) or only submit and cancel."""
    host = bound_host if bound_host is not None else config.host
    protect_all = not is_loopback(host)
    if protect_all and not token:
        raise AvrclError(f"refusing to serve on {host} without a token: set ${config.token_env} or "
                         f"create {config.token_path}")
    bearer = HTTPBearer(auto_error=False, description="the service token (file or $" + config.token_env + ")")

    # async: a sync dependency would cost every request a trip to the thread pool
    async def need_token(creds: HTTPAuthorizationCredentials | None = Depends(bearer)) -> None:  # noqa: B008
        given = creds.credentials if creds is not None and creds.scheme.lower() == "bearer" else None
        if not token_matches(token, given):
            raise _err(401, "a valid bearer token is required (Authorization: Bearer TOKEN)",
                       **{"WWW-Authenticate": "Bearer"})

    async def no_check() -> None:
        return None

    read_auth = need_token if protect_all else no_check
    # Off loopback the schema needs the token too, and the interactive docs (which a
    # browser cannot send a bearer token from) are not offered.
    app = FastAPI(title="avrcl preprocessing service", version=__version__,
                  description="Submit AVR preprocessing jobs, follow their blocks, fetch previews.",
                  dependencies=[Depends(read_auth)], openapi_url=None if protect_all else "/openapi.json",
                  docs_url=None if protect_all else "/docs", redoc_url=None)
    if protect_all:
        @app.get("/openapi.json", include_in_schema=False)
        def openapi() -> JSONResponse:
            return JSONResponse(app.openapi())
    app.state.config = config
    app.state.db = db
    app.state.scheduler = scheduler
    previewer = _Previewer(config.device)
    snapshots = _Snapshots(STATUS_TTL_S)
    write_responses = {401: {"model": ErrorOut}}
    common = {400: {"model": ErrorOut}, 401: {"model": ErrorOut}} if protect_all else {400: {"model": ErrorOut}}

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's 422 shape (loc, msg, type), in the job model's words for the job table, and
        # without echoing the input: it may be large, or hold lone surrogates UTF-8 cannot encode.
        detail = []
        for e in exc.errors():
            loc = tuple(e.get("loc", ()))
            msg = describe_error(e, loc[2:]) if loc[:2] == ("body", "spec") else str(e.get("msg", ""))
            detail.append({"loc": [x if isinstance(x, int) else _safe(str(x)) for x in loc], "msg": _safe(msg),
                           "type": str(e.get("type", ""))})
        return JSONResponse({"detail": detail}, 422)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:  # no traceback to clients
        log.exception("unexpected error on %s %s", request.method, request.url.path)
        return JSONResponse({"detail": f"internal error: {type(exc).__name__} (logged on the server)"}, 500)

    @app.exception_handler(sqlite3.OperationalError)
    async def _database(request: Request, exc: sqlite3.OperationalError) -> JSONResponse:
        # A full disk or a lock held past the busy timeout: the statement was not applied
        # (each change is one statement or transaction), so the client may simply retry.
        log.error("%s %s: the job database failed: %s", request.method, request.url.path, exc)
        what = "read" if request.method == "GET" else "written"
        return JSONResponse({"detail": f"the job database cannot be {what} ({exc}); nothing was changed, "
                                       f"try again later"}, 503, headers={"Retry-After": str(DB_RETRY_AFTER_S)})

    @app.post("/jobs", status_code=201, response_model=JobDetail, dependencies=[Depends(need_token)],
              responses={**common, **write_responses, 403: {"model": ErrorOut}, 409: {"model": ErrorOut},
                         413: {"model": ErrorOut}, 429: {"model": ErrorOut}})
    def submit(sub: JobSubmission, response: Response) -> dict[str, Any]:
        """Validate and queue a job (paths under the data roots, sizes under the limits)."""
        try:
            job, base = validate_job(sub.spec, sub.base_dir, config)
        except JobError as exc:
            # What the schema cannot say (this service's lower limits, a preset's line types):
            # FastAPI's own 422, key paths under body.spec, as for the schema's checks.
            raise RequestValidationError([{"type": "value_error", "loc": ("body", "spec", *loc), "msg": msg}
                                          for loc, msg in exc.problems]) from None
        except PathNotAllowed as exc:
            raise _err(403, str(exc)) from None
        except JobTooLarge as exc:
            raise _err(413, str(exc)) from None
        except (SceneError, JobInvalid) as exc:
            raise _err(400, str(exc)) from None
        except AvrclError as exc:
            raise _err(400, str(exc)) from None
        output = str(real_path(job.output))
        other = db.unfinished_with_output(output)
        if other:
            raise _err(409, f"job {other} is already writing {output}")
        clash = conflicting_job(job, _unfinished_jobs(db, config))
        if clash:
            raise _err(409, clash)
        if db.count_unfinished() >= config.limits.max_queued_jobs:
            raise _err(429, f"{config.limits.max_queued_jobs} jobs are already queued or running; try later")
        jid = uuid.uuid4().hex[:12]
        # The table as given (defaults left out, sizes in bytes): the scheduler checks it again.
        row = db.submit(jid, job.name, sub.spec.model_dump(exclude_unset=True), base, output, db.now())
        snapshots.clear()  # this client, and the others, see the new job at once
        response.headers["Location"] = f"/jobs/{jid}"
        log.info("job %s submitted: %s -> %s", jid, job.name, output)
        return _detail(db, row, None, db.now())

    def phase_of(job_id: str) -> tuple[str | None, float | None]:
        return scheduler.job_phase(job_id) if scheduler is not None else (None, None)

    def render_list(state: str | None, limit: int) -> bytes:
        now = db.now()
        jobs = []
        for row in db.list_jobs(state, limit):
            s = _summary(db, row, now, phase_of(row["id"]))
            s.pop("_counts")
            jobs.append(s)
        return JobList(jobs=jobs).model_dump_json().encode()

    def render_job(job_id: str) -> tuple[bytes, bool]:
        row = db.get_job(job_id)
        if row is None:
            raise _err(404, f"no job {job_id!r}")
        live = scheduler.live.get(job_id) if scheduler is not None else None
        detail = JobDetail.model_validate(_detail(db, row, live, db.now(), phase_of(job_id)))
        return detail.model_dump_json().encode(), row["state"] in TERMINAL_JOB_STATES

    # The status endpoints are what pollers hit: async, so an answer from the snapshots
    # costs the event loop microseconds and no thread; a miss reads the database in the
    # thread pool, once per STATUS_TTL_S for all pollers of the same job.
    @app.get("/jobs", response_model=JobList, responses=common)
    async def list_jobs(state: JobState | None = Query(None, description="only jobs in this state"),  # noqa: B008
                        limit: int = Query(200, ge=1, le=10000)) -> Response:
        """Job summaries, newest first."""
        key = ("list", state.value if state else None, limit)
        data = snapshots.get(key)
        if data is None:
            data = await run_in_threadpool(render_list, key[1], limit)
            snapshots.put(key, data)
        return Response(data, media_type="application/json")

    @app.get("/jobs/{job_id}", response_model=JobDetail, responses={**common, 404: {"model": ErrorOut}})
    async def get_job(job_id: str) -> Response:
        """State, blocks done of total, segments per second, elapsed, ETA and per-block errors."""
        key = ("job", job_id)
        data = snapshots.get(key)
        if data is None:
            data, final = await run_in_threadpool(render_job, job_id)
            snapshots.put(key, data, final=final)
        return Response(data, media_type="application/json")

    @app.post("/jobs/{job_id}/cancel", response_model=JobDetail, dependencies=[Depends(need_token)],
              responses={**common, **write_responses, 404: {"model": ErrorOut}, 409: {"model": ErrorOut}})
    def cancel(job_id: str) -> dict[str, Any]:
        """Cancel a job: a queued one at once, a running one at its driver's next step."""
        row = db.get_job(job_id)
        if row is None:
            raise _err(404, f"no job {job_id!r}")
        if row["state"] in TERMINAL_JOB_STATES:
            raise _err(409, f"job {job_id} is already {row['state']}")
        db.request_cancel(job_id, db.now())
        snapshots.clear()
        return _detail(db, db.get_job(job_id), None, db.now())  # type: ignore[arg-type]

    @app.get("/jobs/{job_id}/preview.png", response_class=Response,
             responses={200: {"content": {"image/png": {}}, "description": "sRGB PNG"},
                        **common, 404: {"model": ErrorOut}, 409: {"model": ErrorOut}})
    def preview(job_id: str, width: int = Query(256, ge=16, le=2048),
                height: int = Query(256, ge=16, le=2048)) -> Response:
        """The job's store rendered as far as it is done (409 while nothing is)."""
        row = db.get_job(job_id)
        if row is None:
            raise _err(404, f"no job {job_id!r}")
        try:
            data = previewer.png(row["output"], width, height)
        except _NotYet as exc:
            raise _err(409, str(exc)) from None
        except AvrclError as exc:
            raise _err(409, f"cannot render the store yet: {exc}") from None
        return Response(data, media_type="image/png")

    @app.get("/healthz", response_model=Health, responses={**common, 503: {"model": Health}})
    def healthz() -> JSONResponse:
        """200 when healthy; 503 with the reasons when the job database cannot be written, a job
        or block is stuck past its lease, or the scheduler or its executor is down."""
        now = db.now()
        with contextlib.suppress(sqlite3.OperationalError):
            db.probe_write(now)  # its outcome lands in db.write_error
        reasons = []
        if db.write_error is not None:
            msg, since = db.write_error
            reasons.append(f"the job database {db.path} cannot be written: {msg} (failing for "
                           f"{now - since:.0f} s, {db.write_failures} failed writes)")
        reasons += db.stuck(now, grace=2 * config.lease_seconds + 10)
        sched = scheduler.describe() if scheduler is not None else {"running": False}
        if scheduler is not None and not scheduler.running:
            reasons.append("the scheduler thread is not running")
        if scheduler is not None and scheduler.executor_error:
            reasons.append(f"the {config.executor} executor cannot start: {scheduler.executor_error}")
        body = {"status": "degraded" if reasons else "ok", "reasons": reasons, "version": __version__,
                "database": str(db.path), "scheduler": sched}
        return JSONResponse(body, 503 if reasons else 200)

    @app.get("/metrics", response_class=PlainTextResponse,
             responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format 0.0.4"},
                        **common})
    def metrics() -> PlainTextResponse:
        """Prometheus metrics."""
        return PlainTextResponse(metrics_text(db, scheduler), media_type="text/plain; version=0.0.4")

    @app.get("/", response_class=HTMLResponse, responses={200: {"content": {"text/html": {}}}, **common})
    def index() -> HTMLResponse:
        """The status page."""
        html = resources.files("avrcl.service").joinpath("static/index.html").read_text(encoding="utf-8")
        return HTMLResponse(html)

    views: dict[str, ViewStore] = {}
    views_lock = threading.Lock()

    def job_view(request: Request) -> ViewStore:
        """The viewer's store of a finished job (``avrcl view``'s page per job, same rules)."""
        job_id = request.path_params["job_id"]
        row = db.get_job(job_id)
        if row is None:
            raise _err(404, f"no job {job_id!r}")
        if row["state"] != JobState.DONE:
            raise _err(409, f"job {job_id} is {row['state']}; the viewer shows finished jobs")
        with views_lock:
            if job_id not in views:
                if len(views) >= 8:
                    views.pop(next(iter(views)))
                try:
                    views[job_id] = ViewStore(row["output"], config.device)
                except AvrclError as exc:
                    raise _err(409, f"cannot open the job's store: {exc}") from None
            return views[job_id]

    add_view_routes(app, "/jobs/{job_id}/view", job_view)

    app.add_middleware(_BodyLimit, limit=config.limits.max_request_bytes)
    names = allowed_hosts(host, config.allowed_hosts)
    if names is not None:
        app.add_middleware(HostCheck, names=names)  # added last: runs first
    return app
