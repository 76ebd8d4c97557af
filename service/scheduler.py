"""The coordinator: claims jobs from the database and farms their blocks to an executor.

One :class:`Scheduler` per service process drives one job at a time (several
services may share a database; each claims its own jobs). For a job it runs the
pipeline's stages in order: ``partition_job`` and ``prepare_store`` here, in the
coordinator; ``pending_blocks`` to learn what the store already holds (so a resumed
job skips those); then every pending block as a ``voxelize_block`` task on the
executor, claimed in the database with a lease (first, the kernels are warmed on
every worker, see :meth:`Scheduler._warm_up`); finished blocks' records go to
``commit_blocks`` (this process is the single manifest writer) in batches, and only
then are the blocks marked done. The blocks are driven by :class:`avrcl.jobs.driver.Driver`,
the driver ``avrcl preprocess`` uses, with the claims, failures and marking done in
the database; what to do next is decided by the pure :func:`avrcl.service.state.step`.

A heartbeat thread renews the leases of the job being driven (and of its blocks),
nothing else. If this process dies, or is paused past its lease, its leases expire
and another (or a restarted) service claims the job again and resumes it; blocks
whose lease ran out are claimed again whether or not others are pending.

When the job database cannot be written (a full disk), nothing is failed for it:
the driver and the loop log the error (the service's log filter folds repeats into
one line with a count) and retry until the write goes through.

Fault injection for tests (``TestHooks``), read from the environment of the
*service* process and shipped to the workers with each task:
``AVRCL_SERVICE_FAIL_BLOCKS`` a JSON list of block keys that always fail,
``AVRCL_SERVICE_BLOCK_DELAY`` seconds each block sleeps before it runs,
``AVRCL_SERVICE_SLOW_BLOCKS`` a JSON object block key text -> seconds those blocks
sleep instead (``{"[1,1,1]": 60}``).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import importlib
import json
import logging
import os
import socket
import sqlite3
import threading
import time
import uuid
from collections import OrderedDict
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from typing import Any

from avrcl.core.astlock import import_module
from avrcl.core.errors import AvrclError
from avrcl.jobs.driver import Driver, Finished

from .config import ServiceConfig
from .db import JobDatabase, key_text
from .executors import Executor, coordinator_runtime, make_executor, run_block, warm_each_slot, warm_worker
from .state import (
    CancelInFlight,
    Claim,
    Commit,
    Finish,
    JobState,
    JobView,
    step,
)
from .validation import validate_job

log = logging.getLogger(__name__)

DB_RETRY_SECONDS = 1.0  # between attempts while the job database cannot be written

#: Seconds of kernel warm-up after which a job's phase says it is compiling (loading
#: from the cache takes well under a second; 0: always), as avrcl.jobs.pipeline.WARM_NOTICE_S.
KERNEL_NOTICE_S = 2.0
COMPILING = "compiling OpenCL kernels (first run; cached afterwards)"
LOADING = "loading OpenCL kernels"
KEEP_WARMUPS = 256  # jobs whose warm-up time is still reported after they ended


@dataclass(frozen=True)
class TestHooks:
    """Fault injection (tests only): blocks that always fail, a delay per block."""

    __test__ = False  # not a pytest class

    fail: tuple[str, ...] = ()
    delay: float = 0.0
    slow: tuple[tuple[str, float], ...] = ()  # (key text, seconds)

    @classmethod
    def from_env(cls, env: dict[str, str] | None = None) -> TestHooks:
        env = os.environ if env is None else env
        raw = env.get("AVRCL_SERVICE_FAIL_BLOCKS", "").strip()
        fail: tuple[str, ...] = ()
        if raw:
            fail = tuple(key_text(tuple(k) if isinstance(k, list) else k) for k in json.loads(raw))
        raw = env.get("AVRCL_SERVICE_SLOW_BLOCKS", "").strip()
        slow = tuple(sorted((k, float(v)) for k, v in json.loads(raw).items())) if raw else ()
        return cls(fail, float(env.get("AVRCL_SERVICE_BLOCK_DELAY", "0") or 0), slow)

    def as_dict(self) -> dict[str, Any] | None:
        if not self.fail and not self.delay and not self.slow:
            return None
        return {"fail": list(self.fail), "delay": self.delay, "slow": dict(self.slow)}


def _error_text(exc: BaseException) -> str:
    msg = str(exc).strip()
    name = type(exc).__name__
    if isinstance(exc, BrokenProcessPool):
        return "worker process died mid-block (killed or crashed); attempt lost"
    return f"{name}: {msg}" if msg else name


@dataclass
class WarmUp:
    """A job's kernel warm-up on the workers, before its first blocks (this process's run)."""

    t0: float  # time.monotonic() at its start
    workers: int = 0
    seconds: float | None = None  # once over
    errors: list[str] = field(default_factory=list)

    def phase(self, now: float) -> tuple[str | None, float]:
        """(what the job does now, or None once the kernels are ready; seconds so far or in all)."""
        if self.seconds is not None:
            return None, self.seconds
        took = max(0.0, now - self.t0)
        return (COMPILING if took >= KERNEL_NOTICE_S else LOADING), took


@dataclass(frozen=True)
class _Task:
    key: str
    attempt: int


class Scheduler:
    """Claims queued (or orphaned) jobs and runs them; ``start()`` it in a service."""

    def __init__(self, db: JobDatabase, config: ServiceConfig, *, executor: Executor | None = None,
                 owner: str | None = None, hooks: TestHooks | None = None) -> None:
        self.db = db
        self.config = config
        import_module(config.pipeline)  # loaded once, here (avrcl.core.astlock)
        self.owner = owner or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.hooks = hooks if hooks is not None else TestHooks.from_env()
        self._executor = executor
        self.executor_error: str | None = None
        self._db_down: tuple[float, int] | None = None  # (since, failed rounds) while writes fail
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.current_job: str | None = None
        self.live: dict[str, dict[str, Any]] = {}  # job id -> latest stage progress
        self.warmups: OrderedDict[str, WarmUp] = OrderedDict()  # job id -> its kernels' warm-up
        self.stats = {"blocks_submitted": 0, "blocks_finished": 0, "commits": 0, "commit_seconds": 0.0}

    # ---- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        for name, target in (("avrcl-scheduler", self._loop), ("avrcl-heartbeat", self._heartbeat)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self, timeout: float = 30.0) -> None:
        """Stop claiming, hand the current job back to the queue, close the executor."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()
        if self._executor is not None:
            self._executor.close()
            self._executor = None

    @property
    def running(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def executor(self) -> Executor:
        if self._executor is None:
            self._executor = make_executor(self.config)
            self.executor_error = None
        return self._executor

    def describe(self) -> dict[str, Any]:
        ex = self._executor.describe() if self._executor is not None else {"executor": self.config.executor}
        return {"owner": self.owner, "running": self.running, "current_job": self.current_job,
                "executor_error": self.executor_error, **ex}

    def job_phase(self, jid: str) -> tuple[str | None, float | None]:
        """(phase, kernels_s) for the status: what the job does beyond its state (while
        its kernels warm up) and the seconds that took (so far); (None, None) for a job
        this process did not warm."""
        w = self.warmups.get(jid)
        return (None, None) if w is None else w.phase(time.monotonic())

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                if not self.run_once():
                    self._stop.wait(self.config.poll_seconds)
                self._database_back()
            except sqlite3.OperationalError as exc:  # disk full, locked: no bug, retry
                self._database_failed(exc)
                log.error("scheduler: the job database cannot be written (%s); retrying", exc)
                self._stop.wait(DB_RETRY_SECONDS)
            except Exception:  # a bug must not kill the service's only scheduler thread
                log.exception("scheduler loop error")
                self._stop.wait(1.0)

    def _heartbeat(self) -> None:
        period = self.config.lease_seconds / 3
        while not self._stop.wait(period):
            jid = self.current_job
            if jid is None:
                continue  # a job this process no longer drives must expire, not live on
            try:
                self.db.renew(self.owner, self.config.lease_seconds, self.db.now(), job_id=jid)
            except sqlite3.OperationalError as exc:
                log.error("lease renewal: the job database cannot be written (%s)", exc)
            except Exception:
                log.exception("lease renewal failed")

    def _database_failed(self, exc: BaseException) -> None:
        """Count a round lost to the database (``_database_back`` reports the outage once)."""
        if self._db_down is None:
            self._db_down = (time.monotonic(), 0)
        self._db_down = (self._db_down[0], self._db_down[1] + 1)

    def _database_back(self) -> None:
        if self._db_down is not None:
            since, n = self._db_down
            self._db_down = None
            log.warning("the job database takes writes again (%d round(s) failed over %.0f s)", n,
                        time.monotonic() - since)

    # ---- one job -------------------------------------------------------------------
    def run_once(self) -> bool:
        """Claim and run one job to its end (or until stopped); False when none was queued."""
        try:
            ex = self.executor()
        except Exception as exc:
            self.executor_error = _error_text(exc)
            log.error("cannot start the %s executor: %s", self.config.executor, self.executor_error)
            self._stop.wait(5.0)
            return False
        row = self.db.claim_job(self.owner, self.config.lease_seconds, self.db.now())
        if row is None:
            return False
        self.current_job = row["id"]
        try:
            self._drive(row, ex)
        except sqlite3.OperationalError as exc:
            # The database, not the job, failed (before voxelizing: that loop retries in
            # place). Hand the job back; it is claimed again once writes go through.
            log.error("job %s: the job database cannot be written (%s); handing the job back", row["id"], exc)
            with contextlib.suppress(sqlite3.OperationalError):
                self.db.release_job(row["id"], self.owner, self.db.now())
            self._stop.wait(DB_RETRY_SECONDS)
        except Exception as exc:
            log.exception("job %s: internal error", row["id"])
            self.db.finish_job(row["id"], self.owner, JobState.FAILED, f"internal error: {_error_text(exc)}",
                               self.db.now())
        finally:
            self.current_job = None
            self.live.pop(row["id"], None)
        return True

    def _finish(self, jid: str, state: JobState, reason: str | None) -> None:
        if not self.db.finish_job(jid, self.owner, state, reason, self.db.now()):
            log.warning("job %s: could not record %s (lease lost?)", jid, state)
        else:
            log.info("job %s: %s%s", jid, state.value, f" ({reason})" if reason else "")

    def _drive(self, row: dict[str, Any], ex: Executor) -> None:
        jid = row["id"]
        if row["cancel_requested"]:
            self._finish(jid, JobState.CANCELLED, "cancelled on request")
            return
        try:
            job, _ = validate_job(json.loads(row["spec"]), row["base_dir"], self.config)
        except AvrclError as exc:
            self._finish(jid, JobState.FAILED, f"job no longer valid: {exc}")
            return
        pipe = importlib.import_module(self.config.pipeline)  # loaded by __init__

        def on_progress(info: dict[str, Any]) -> None:
            self.live[jid] = dict(info)

        try:
            part = pipe.partition_job(job, on_progress, *coordinator_runtime(pipe, self.config.device))
            pipe.prepare_store(job, part)
            pending = [key_text(k) for k in pipe.pending_blocks(job)]
        except Exception as exc:
            self._finish(jid, JobState.FAILED, f"partitioning failed: {_error_text(exc)}")
            return
        keymap = {key_text(k): k for k in part.blocks}
        now = self.db.now()
        done = self.db.reconcile_blocks(jid, list(keymap), pending, now)
        if not self.db.start_voxelizing(jid, self.owner, len(keymap), int(part.n_segments), done, now):
            log.warning("job %s: lost before voxelizing (cancelled or lease taken)", jid)
            return
        log.info("job %s: %d blocks, %d already in the store", jid, len(keymap), done)
        if pending:
            self._warm_up(jid, job, pipe, ex, keymap[pending[0]])
        self._voxelize(jid, job, keymap, pipe, ex)

    def _warm_up(self, jid: str, job: Any, pipe: Any, ex: Executor, key: Any) -> None:
        """Get the job's kernels ready on every worker before its first block.

        A cold cache compiles for tens of seconds: the job's phase says so meanwhile
        (:meth:`job_phase`), and this run's rate and ETA count from its end (they are
        block work, this is not). It ends early when the service stops, the job is
        cancelled or its lease is lost: the voxelizing loop, next, acts on those. A
        failed warm-up fails nothing: the blocks build the kernels themselves, and
        their errors go the blocks' way (attempts, the job's reason).
        """
        if not hasattr(pipe, "warm_kernels"):
            return  # a pipeline with nothing to warm
        warm = WarmUp(time.monotonic())
        self.warmups[jid] = warm
        while len(self.warmups) > KEEP_WARMUPS:
            self.warmups.popitem(last=False)
        args = (self.config.pipeline, job, [(0, key)])
        spread = getattr(ex, "warm_up", None)  # a test's executor may have none: one per free slot
        futs = set(spread(warm_worker, *args) if spread is not None else warm_each_slot(ex, warm_worker, *args))
        warm.workers = len(futs)
        while futs:
            if self._stop.is_set() or not self._still_wanted(jid):
                for f in futs:
                    ex.cancel(f)  # a local worker finishes its warm-up; its slot frees then
                warm.seconds = time.monotonic() - warm.t0
                return
            done, futs = cf.wait(futs, timeout=self.config.poll_seconds)
            for f in done:
                exc = None if f.cancelled() else f.exception()
                if exc is not None:
                    warm.errors.append(_error_text(exc))
                    log.warning("job %s: kernel warm-up failed on a worker (its blocks build them): %s", jid,
                                warm.errors[-1])
        warm.seconds = time.monotonic() - warm.t0
        log.info("job %s: OpenCL kernels ready on %d worker(s) in %.1f s%s", jid, warm.workers, warm.seconds,
                 " (compiled: a first run with these settings)" if warm.seconds >= KERNEL_NOTICE_S else "")
        try:
            self.db.restart_run(jid, self.owner, self.db.now())
        except sqlite3.OperationalError as exc:  # the rate then counts the warm-up too: no harm
            log.error("job %s: the job database cannot be written (%s)", jid, exc)

    def _still_wanted(self, jid: str) -> bool:
        """The job is still this driver's and not cancelled (a database that cannot be
        read says nothing: yes)."""
        try:
            row = self.db.get_job(jid)
            return self.db.owns(jid, self.owner) and not (row and row["cancel_requested"])
        except sqlite3.OperationalError:
            return True

    def _voxelize(self, jid: str, job: Any, keymap: dict[str, Any], pipe: Any, ex: Executor) -> None:
        """The job's blocks on ``ex`` through the one driver (:class:`avrcl.jobs.driver.Driver`):
        what to do each round is :func:`~avrcl.service.state.step`'s decision over the
        database; claims, failures and marking done are this method's, in the
        database, and the commit hook marks blocks done only once the manifest has them."""
        cfg = self.config
        first_failure: str | None = None
        hooks = self.hooks.as_dict()

        def commit_hook(done: list[Finished[_Task]]) -> bool:
            if not self.db.owns(jid, self.owner):  # someone else is the manifest writer now
                return False
            t0 = time.perf_counter()
            pipe.commit_blocks(job, [r for f in done for r in f.records])
            self.db.blocks_done(jid, self.owner, [(f.task.key, f.task.attempt, f.seconds) for f in done],
                                self.db.now())
            self.stats["commits"] += 1
            self.stats["commit_seconds"] += time.perf_counter() - t0
            return True

        # No batch limit: the state machine decides when to commit (the interval, or
        # nothing else running).
        driver: Driver[_Task] = Driver(ex, commit_hook, batch=None, interval=cfg.commit_interval)
        in_flight = driver.in_flight
        commit = driver.commit
        drop_in_flight = driver.cancel_in_flight

        def lost() -> None:
            drop_in_flight()
            # give back what we still hold, so the new owner need not wait for its leases
            with contextlib.suppress(sqlite3.OperationalError):
                self.db.release_blocks(jid, self.owner)

        def one_round() -> bool:
            """One round of the loop; True when the job is over for this driver."""
            nonlocal first_failure
            if self._stop.is_set():
                drop_in_flight()
                commit()
                self.db.release_job(jid, self.owner, self.db.now())
                log.info("job %s: handed back to the queue (service stopping)", jid)
                return True
            if not self.db.owns(jid, self.owner):
                lost()
                log.warning("job %s: lease lost; another coordinator has it", jid)
                return True
            row = self.db.get_job(jid)
            now = self.db.now()
            counts = self.db.block_counts(jid)
            free = ex.free_slots()  # excludes our own in-flight tasks
            view = JobView(counts=counts, in_flight=len(in_flight), capacity=len(in_flight) + max(0, free),
                           uncommitted=driver.uncommitted, commit_due=driver.commit_due(),
                           cancel_requested=bool(row and row["cancel_requested"]), fail_fast=cfg.fail_fast,
                           first_failure=first_failure, expired=self.db.expired_blocks(jid, now))
            if counts.failed and view.first_failure is None:  # failed by a lease sweep or an earlier run
                fb = self.db.failed_blocks(jid)
                if fb:
                    first_failure = (f"block {fb[0]['key']} failed after {fb[0]['attempts']} "
                                     f"attempt(s): {fb[0]['error']}")
                view = replace(view, first_failure=first_failure)
            waiting = True
            for ins in step(view):
                if isinstance(ins, Claim):
                    for k, attempt in self.db.claim_blocks(jid, self.owner, ins.n, cfg.lease_seconds,
                                                           cfg.max_attempts, self.db.now()):
                        waiting = False
                        if k not in keymap:
                            self.db.block_failed(jid, k, self.owner, attempt, "not a block of the partition",
                                                 cfg.max_attempts, self.db.now())
                            continue
                        driver.submit(_Task(k, attempt), run_block, cfg.pipeline, job, keymap[k], hooks)
                        self.stats["blocks_submitted"] += 1
                elif isinstance(ins, Commit):
                    try:
                        if not commit():
                            lost()
                            return True
                    except sqlite3.OperationalError:
                        raise  # the database, not the store: retried by the caller
                    except Exception as exc:
                        drop_in_flight()
                        self._finish(jid, JobState.FAILED, f"committing to the store failed: {_error_text(exc)}")
                        return True
                    waiting = False
                elif isinstance(ins, CancelInFlight):
                    drop_in_flight()
                elif isinstance(ins, Finish):
                    self._finish(jid, ins.state, ins.reason)
                    return True
            if in_flight:
                for fut in driver.wait(cfg.poll_seconds):
                    task = in_flight[fut]  # out of flight only once its outcome is recorded
                    if fut.cancelled() or self._stop.is_set():
                        driver.forget(fut)
                        continue  # stopping: a worker ended under us is no failure of the block
                    exc = fut.exception()
                    if exc is None:
                        records, secs, _pid = fut.result()
                        driver.succeeded(fut, records, secs)
                        self.stats["blocks_finished"] += 1
                        continue
                    msg = _error_text(exc)
                    new = self.db.block_failed(jid, task.key, self.owner, task.attempt, msg,
                                               cfg.max_attempts, self.db.now())
                    driver.forget(fut)
                    log.warning("job %s block %s attempt %d failed: %s -> %s", jid, task.key, task.attempt,
                                msg, new)
                    if new == "failed" and first_failure is None:
                        first_failure = f"block {task.key} failed after {task.attempt} attempt(s): {msg}"
            elif waiting:
                self._stop.wait(cfg.poll_seconds)
            return False

        while True:
            try:
                if one_round():
                    return
                self._database_back()
            except sqlite3.OperationalError as exc:
                self._database_failed(exc)
                if self._stop.is_set():  # cannot hand the job back: its lease runs out instead
                    drop_in_flight()
                    log.error("job %s: stopping with the job database unwritable (%s); another service "
                              "takes the job over once its lease expires", jid, exc)
                    return
                # Nothing is lost: claims are atomic, finished blocks stay in the driver's
                # `finished` and results not yet recorded stay in flight until their write
                # succeeds.
                log.error("job %s: the job database cannot be written (%s); retrying", jid, exc)
                self._stop.wait(DB_RETRY_SECONDS)
