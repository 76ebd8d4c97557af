"""Where blocks run: a local process pool (default) or a Dask cluster.

Both keep their worker processes for the life of the service, so each worker builds
its OpenCL programs once (the pipeline caches them per process) and reuses them for
every block it is given. Both hand back :class:`concurrent.futures.Future` objects, so
the scheduler waits on either the same way. Before a job's first blocks the scheduler
runs :func:`warm_worker` once on every worker (:meth:`Executor.warm_up`): each worker
has its own PoCL cache (below), so a warm-up in one process would leave the others
to compile at their first block; warmed side by side, W workers compile in about
the time of one (each build is single-threaded) and the job's status can say that
it is compiling, instead of sitting at "0 blocks done".

* :class:`LocalExecutor`: ``workers`` single-process pools, spawned (OpenCL runtimes
  are not fork-safe). One pool per worker, so a worker that dies (killed, segfault in
  a driver) breaks only the future of the block it was running; that slot is
  restarted and the other workers carry on. Each worker gets its own
  ``POCL_CACHE_DIR`` (PoCL crashes when many processes share one cache) and
  ``POCL_MAX_PTHREAD_COUNT`` = cores / workers.
* :class:`DaskExecutor`: a ``distributed.Client`` to a scheduler address or file
  (``dask scheduler`` + ``dask worker``, or ``deploy/slurm/``), or to a
  dask-jobqueue cluster made by :func:`make_jobqueue_cluster`. Dask reschedules the
  tasks of a worker that dies; a block whose task keeps killing workers fails with
  ``KilledWorker`` and is retried by the scheduler like any failure.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import importlib
import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from avrcl.astlock import import_module

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------------
# The task every executor runs: one block.

#: The OpenCL device spec this worker process voxelizes on (``[scheduler] device``,
#: ``avrcl --device X serve``; None: the default choice): set once per worker, by the
#: local pool's initializer or, on Dask, by the task wrapper (:func:`_on_device`).
_device: str | None = None


def _runtime(mod: Any) -> tuple[Any, ...]:
    """The runtime argument for ``mod``'s stage functions: ``(rt,)`` from the pipeline's
    ``worker_runtime(device)`` (once per process: it keeps its runtime), or ``()`` for a
    pipeline without OpenCL (a test's), whose stages take none."""
    runtime = getattr(mod, "worker_runtime", None)
    return () if runtime is None else (runtime(_device),)


def coordinator_runtime(mod: Any, device: str | None) -> tuple[Any, ...]:
    """The runtime argument for the coordinator's own stage calls (the partition's block
    test, :func:`avrcl.partition.partition`): ``(rt,)`` on ``device``, or ``()`` where
    the pipeline has no OpenCL or this host has no such device (a Dask coordinator
    need not have one: the block test then runs on the host, the same bytes)."""
    from avrcl.errors import OpenCLUnavailable

    runtime = getattr(mod, "worker_runtime", None)
    if runtime is None:
        return ()
    try:
        return (runtime(device or None),)
    except (OpenCLUnavailable, ImportError) as exc:
        log.info("partitioning on the host: no OpenCL device here (%s)", exc)
        return ()


def worker_device(pipeline: str) -> str | None:
    """The device this worker resolved for ``pipeline`` (its description), or None for
    a pipeline without OpenCL: what a test asks a worker to prove the device arrived."""
    mod = importlib.import_module(pipeline)
    rt = _runtime(mod)
    return rt[0].info.describe() if rt else None


def _on_device(device: str | None, fn: Callable[..., Any], *args: Any) -> Any:
    """Run ``fn(*args)`` with this worker's device set to ``device`` (a Dask worker is
    not started by the service, so the device travels with each task)."""
    global _device
    _device = device
    return fn(*args)


def run_block(pipeline: str, job: Any, key: Any, hooks: dict[str, Any] | None = None
              ) -> tuple[list[Any], float, int]:
    """Voxelize one block with ``pipeline.voxelize_block``: (records, seconds, worker pid).

    ``hooks`` carries the scheduler's fault-injection settings into the worker (test
    use only, see :class:`avrcl.service.scheduler.TestHooks`): ``fail`` (key texts that
    always raise), ``delay`` (seconds to sleep first, so a test can kill things
    mid-block), ``slow`` (key text -> seconds: these blocks sleep that long instead,
    so a test can have exactly one block running).
    """
    from .db import key_text

    t0 = time.perf_counter()
    if hooks:
        pause = (hooks.get("slow") or {}).get(key_text(key), hooks.get("delay"))
        if pause:
            time.sleep(float(pause))
        if key_text(key) in hooks.get("fail", ()):
            raise RuntimeError(f"injected failure for block {key_text(key)} (AVRCL_SERVICE_FAIL_BLOCKS)")
    try:
        mod = import_module(pipeline)  # a first import on this thread (avrcl.astlock)
        records = mod.voxelize_block(job, key, *_runtime(mod))
    except Exception as exc:
        # Pickled back to the scheduler: pyopencl's errors do not pickle (their
        # _ErrorRecord), so they go as the project's own error, message and log kept.
        from avrcl.errors import portable

        out = portable(exc)
        if out is exc:
            raise
        raise out from exc
    return list(records), time.perf_counter() - t0, os.getpid()


def warm_worker(pipeline: str, job: Any, todo: list[tuple[int, Any]]) -> tuple[float, int]:
    """Get ``job``'s OpenCL kernels ready in this worker: (seconds, worker pid).

    Runs ``pipeline.warm_kernels(job, todo)`` (built and launched once, into this
    process's memo and this worker's PoCL cache; ``todo`` names the levels, as
    ``(level, key)`` pairs); a pipeline without one has nothing to warm.
    """
    t0 = time.perf_counter()
    mod = import_module(pipeline)
    warm = getattr(mod, "warm_kernels", None)
    if warm is not None:
        try:
            warm(job, todo, *_runtime(mod))
        except Exception as exc:  # as in run_block: pyopencl's errors do not pickle
            from avrcl.errors import portable

            out = portable(exc)
            if out is exc:
                raise
            raise out from exc
    return time.perf_counter() - t0, os.getpid()


class Executor:
    """What the scheduler needs: ``capacity`` tasks in flight, ``submit``, ``cancel``, ``close``."""

    name = "base"

    @property
    def capacity(self) -> int:
        raise NotImplementedError

    def submit(self, fn: Callable[..., Any], *args: Any) -> cf.Future:
        raise NotImplementedError

    def free_slots(self) -> int:
        """How many more tasks may be submitted now."""
        raise NotImplementedError

    def cancel(self, fut: cf.Future) -> None:
        fut.cancel()

    def warm_up(self, fn: Callable[..., Any], *args: Any) -> list[cf.Future]:
        """Run ``fn(*args)`` once on each worker, side by side (before a job's blocks)."""
        return warm_each_slot(self, fn, *args)

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "capacity": self.capacity}

    def close(self) -> None:
        pass


def warm_each_slot(ex: Any, fn: Callable[..., Any], *args: Any) -> list[cf.Future]:
    """One task per free slot: on the local pool each slot is its own worker process
    (``submit`` takes the first free one and marks it busy)."""
    return [ex.submit(fn, *args) for _ in range(max(0, ex.free_slots()))]


# ------------------------------------------------------------------------------------
# Local pool


def _init_local_worker(index: int, threads: int, cache_dir: str, parent: int, device: str | None = None) -> None:
    """Runs first in each spawned worker, before anything imports pyopencl."""
    global _device
    _device = device  # an initializer argument: given once, read by _runtime
    os.environ["POCL_MAX_PTHREAD_COUNT"] = str(threads)
    os.environ["POCL_CACHE_DIR"] = cache_dir
    os.environ["AVRCL_WORKER_INDEX"] = str(index)
    Path(cache_dir).mkdir(parents=True, exist_ok=True)
    # Ctrl-C in a terminal (SIGINT) or `timeout`/`kill -- -PGID` (SIGTERM) reach the whole
    # process group: the workers leave stopping to the service, which hands its job back
    # first and then ends them (LocalExecutor.close), so no attempt is charged.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)

    # A worker outlives a SIGKILLed service otherwise (it blocks on its task queue
    # forever); it exits when its parent goes away.
    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(3)

    threading.Thread(target=watch, name="avrcl-parent-watch", daemon=True).start()


def _pid() -> int:
    return os.getpid()


class LocalExecutor(Executor):
    """``workers`` long-lived spawned worker processes, one block each at a time, on
    ``device`` (an OpenCL device spec; None: the default choice)."""

    name = "local"

    def __init__(self, workers: int = 2, threads_per_worker: int = 0, cache_dir: str | Path = "",
                 env: dict[str, str] | None = None, *, device: str | None = None) -> None:
        self.workers = int(workers)
        self.device = device or None
        self.threads = int(threads_per_worker) or max(1, (os.cpu_count() or 1) // self.workers)
        self.cache_root = Path(cache_dir) if cache_dir else Path.home() / ".cache" / "avrcl" / "pocl"
        self._ctx = mp.get_context("spawn")
        self._lock = threading.Lock()
        self._pools: list[cf.ProcessPoolExecutor | None] = [None] * self.workers
        # Each pool's first task reports its worker's pid (see _pool).
        self._pids: list[cf.Future | None] = [None] * self.workers
        self._busy: list[cf.Future | None] = [None] * self.workers
        self.restarts = 0

    @property
    def capacity(self) -> int:
        return self.workers

    def _pool(self, i: int) -> cf.ProcessPoolExecutor:
        p = self._pools[i]
        if p is None:
            p = cf.ProcessPoolExecutor(
                1, mp_context=self._ctx, initializer=_init_local_worker,
                initargs=(i, self.threads, str(self.cache_root / f"worker-{i}"), os.getpid(), self.device))
            self._pools[i] = p
            # The pool's one process runs its tasks in order, so this reports the pid
            # before any block starts (ProcessPoolExecutor keeps its processes private).
            self._pids[i] = p.submit(_pid)
        return p

    def free_slots(self) -> int:
        # A slot stays busy until its block ends, even when the block's job was
        # cancelled meanwhile (a running process-pool task cannot be interrupted).
        with self._lock:
            return sum(1 for f in self._busy if f is None or f.done())

    def submit(self, fn: Callable[..., Any], *args: Any) -> cf.Future:
        with self._lock:
            free = [i for i, f in enumerate(self._busy) if f is None or f.done()]
            if not free:
                raise RuntimeError("LocalExecutor: every worker is busy (submit at most `capacity` tasks)")
            i = free[0]
            try:
                fut = self._pool(i).submit(fn, *args)
            except BrokenProcessPool:
                self._restart(i)
                fut = self._pool(i).submit(fn, *args)
            self._busy[i] = fut
        fut.add_done_callback(lambda f, i=i: self._on_done(i, f))
        return fut

    def _on_done(self, i: int, fut: cf.Future) -> None:
        if not fut.cancelled() and isinstance(fut.exception(), BrokenProcessPool):
            with self._lock:
                if self._busy[i] is fut:
                    self._restart(i)

    def _restart(self, i: int) -> None:
        p = self._pools[i]
        self._pools[i] = None
        self._pids[i] = None
        self.restarts += 1
        if p is not None:
            p.shutdown(wait=False, cancel_futures=True)
        log.warning("local worker %d died; starting a new one", i)

    def worker_pids(self) -> list[int]:
        """Pids of the worker processes, one per slot (an idle slot's worker is started)."""
        with self._lock:
            for i in range(self.workers):
                self._pool(i)
            futs = list(self._pids)
        return [f.result() for f in futs if f is not None]

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "capacity": self.capacity, "threads_per_worker": self.threads,
                "worker_restarts": self.restarts, "device": self.device}

    def close(self) -> None:
        """Stop the workers now: a block still running is abandoned (its job was handed
        back or cancelled; the block file, if any, is written atomically or not at all)."""
        with self._lock:
            pools = [p for p in self._pools if p is not None]
            pid_futs = [f for f in self._pids if f is not None]
            self._pools = [None] * self.workers
            self._pids = [None] * self.workers
        pids = set()
        for f in pid_futs:
            # A worker still starting reports first; one that died reports nothing.
            with contextlib.suppress(Exception):
                pids.add(f.result(timeout=10.0))
        procs = [pr for pr in mp.active_children() if pr.pid in pids]
        for p in pools:
            p.shutdown(wait=False, cancel_futures=True)
        for pr in procs:
            pr.join(2.0)  # idle workers exit on the shutdown sentinel
            if pr.is_alive():
                pr.kill()  # SIGTERM is ignored by workers (see _init_local_worker)
                pr.join(5.0)


# ------------------------------------------------------------------------------------
# Dask


def _set_pocl_env(dask_worker: Any = None) -> dict[str, str]:
    """Give a Dask worker its own PoCL cache (node-local, under the worker's directory)
    unless its launcher set one; runs on the worker via ``Client.run``."""
    if "POCL_CACHE_DIR" not in os.environ and dask_worker is not None:
        os.environ["POCL_CACHE_DIR"] = str(Path(dask_worker.local_directory) / "pocl-cache")
    return {"pid": str(os.getpid()), "POCL_CACHE_DIR": os.environ.get("POCL_CACHE_DIR", "")}


class DaskExecutor(Executor):
    """Blocks as Dask tasks; ``target`` is a scheduler address, a scheduler file, or a
    ``distributed`` cluster object (e.g. from :func:`make_jobqueue_cluster`)."""

    name = "dask"

    def __init__(self, target: Any, *, tasks_per_thread: int = 2, timeout: float = 30.0,
                 device: str | None = None) -> None:
        from distributed import Client

        self.device = device or None
        self._cluster = None if isinstance(target, str) else target
        if isinstance(target, str) and "://" not in target:
            self.client = Client(scheduler_file=target, timeout=timeout)
        else:
            self.client = Client(target, timeout=timeout)
        self.tasks_per_thread = tasks_per_thread
        self._nthreads = 0
        self._checked = 0.0
        self._outstanding: set[cf.Future] = set()
        self._olock = threading.Lock()
        try:
            self.client.run(_set_pocl_env)
        except Exception as exc:  # no workers yet is fine: they set their own env
            log.info("could not set PoCL env on Dask workers: %s", exc)

    @property
    def capacity(self) -> int:
        now = time.monotonic()
        if now - self._checked > 2.0:
            try:
                self._nthreads = sum(self.client.nthreads().values())
            except Exception:  # scheduler briefly unreachable: keep the last count
                pass
            self._checked = now
        # Keep a few tasks queued per thread so workers never idle between blocks; at
        # least one so a job starts while an adaptive cluster is still scaling up.
        return max(1, self._nthreads * self.tasks_per_thread)

    def free_slots(self) -> int:
        with self._olock:
            return max(0, self.capacity - len(self._outstanding))

    def submit(self, fn: Callable[..., Any], *args: Any) -> cf.Future:
        return self._wrap(self.client.submit(_on_device, self.device, fn, *args, pure=False))

    def warm_up(self, fn: Callable[..., Any], *args: Any) -> list[cf.Future]:
        """One task per worker connected now, each asked of that worker (a worker that
        leaves meanwhile hands its task to another: a cheap repeat, never a task
        waiting for ever). Workers that join later compile at their first block."""
        try:
            workers = list(self.client.scheduler_info().get("workers", {}))
        except Exception as exc:  # scheduler briefly unreachable: no warm-up, blocks compile
            log.info("Dask workers unknown (%s); no kernel warm-up", exc)
            return []
        return [self._wrap(self.client.submit(_on_device, self.device, fn, *args, pure=False, workers=[addr],
                                              allow_other_workers=True))
                for addr in workers]

    def _wrap(self, dfut: Any) -> cf.Future:
        out: cf.Future = cf.Future()
        out.set_running_or_notify_cancel()
        out._dask_future = dfut  # type: ignore[attr-defined]
        with self._olock:
            self._outstanding.add(out)

        def forget(f: cf.Future) -> None:
            with self._olock:
                self._outstanding.discard(f)

        out.add_done_callback(forget)

        def transfer(f: Any) -> None:
            try:
                if f.cancelled():
                    out.set_exception(cf.CancelledError())
                    return
                exc = f.exception()
                if exc is not None:
                    out.set_exception(exc)
                else:
                    out.set_result(f.result())
            except Exception as exc:  # CancelledError from a dropped future, lost scheduler
                if not out.done():
                    out.set_exception(exc)

        dfut.add_done_callback(transfer)
        return out

    def cancel(self, fut: cf.Future) -> None:
        dfut = getattr(fut, "_dask_future", None)
        if dfut is not None:
            dfut.cancel()
        with self._olock:
            self._outstanding.discard(fut)

    def describe(self) -> dict[str, Any]:
        return {"executor": self.name, "capacity": self.capacity, "scheduler": self.client.scheduler.address,
                "threads": self._nthreads}

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None and hasattr(self._cluster, "close"):
            self._cluster.close()


# ------------------------------------------------------------------------------------
# dask-jobqueue (Slurm, PBS)

_POCL_PROLOGUE = [
    # Node-local PoCL cache per worker job (shared caches have crashed PoCL).
    'export POCL_CACHE_DIR="${TMPDIR:-/tmp}/avrcl-pocl-${SLURM_JOB_ID:-${PBS_JOBID:-$$}}"',
    'mkdir -p "$POCL_CACHE_DIR"',
]


def jobqueue_kwargs(kind: str, options: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments for SLURMCluster / PBSCluster from the ``[cluster]`` table.

    Anything not given falls back to dask-jobqueue's own configuration
    (``~/.config/dask/jobqueue.yaml``, see ``deploy/dask-jobqueue.yaml``). avrcl adds:
    one worker process per job unless configured otherwise; ``cores`` are *booked*
    (Slurm ``job_cpu``, PBS ``ncpus``) while every worker process runs a single thread,
    one block at a time, which PoCL spreads over those cores; and a prologue that gives
    each worker job a node-local PoCL cache and ``POCL_MAX_PTHREAD_COUNT`` = cores.
    """
    import dask.config

    if kind not in ("slurm", "pbs"):
        raise ValueError(f"cluster kind must be 'slurm' or 'pbs', got {kind!r}")
    kw = {k: v for k, v in options.items() if k not in ("jobs", "adapt")}

    def conf(key: str) -> Any:
        return kw.get(key.replace("-", "_"), dask.config.get(f"jobqueue.{kind}.{key}", None))

    processes = conf("processes")
    if processes is None:
        processes = kw["processes"] = 1
    cores = conf("cores")
    if cores:
        # `cores` are booked for the job, but each Dask worker process runs ONE thread:
        # the pipeline's per-process voxelizer is not shared between threads, and PoCL
        # already spreads one block over every core (POCL_MAX_PTHREAD_COUNT below).
        kw["cores"] = int(processes)
        if kind == "slurm":
            kw.setdefault("job_cpu", int(cores))
        elif conf("resource-spec") is None:
            mem = conf("memory")
            kw["resource_spec"] = f"select=1:ncpus={int(cores)}" + (f":mem={_pbs_mem(mem)}" if mem else "")
    prologue = list(conf("job-script-prologue") or [])
    kw["job_script_prologue"] = [*_POCL_PROLOGUE, *([f"export POCL_MAX_PTHREAD_COUNT={int(cores)}"] if cores else []),
                                 *[line for line in prologue if line not in _POCL_PROLOGUE]]
    return kw


def _pbs_mem(memory: str) -> str:
    from dask.utils import parse_bytes

    return f"{max(1, parse_bytes(memory) // 2**20)}MB"


def make_jobqueue_cluster(kind: str, options: dict[str, Any]) -> Any:
    """A dask-jobqueue cluster (SLURMCluster or PBSCluster) from the ``[cluster]`` table,
    scaled to ``jobs`` worker jobs (default 1) or made adaptive with ``adapt = {minimum, maximum}``."""
    import dask_jobqueue

    cls = dask_jobqueue.SLURMCluster if kind == "slurm" else dask_jobqueue.PBSCluster
    cluster = cls(**jobqueue_kwargs(kind, options))
    if "adapt" in options:
        cluster.adapt(**dict(options["adapt"]))
    else:
        cluster.scale(jobs=int(options.get("jobs", 1)))
    return cluster


def make_executor(config: Any) -> Executor:
    """The executor a :class:`~avrcl.service.config.ServiceConfig` asks for."""
    if config.executor == "local":
        return LocalExecutor(config.workers, config.threads_per_worker, config.pocl_cache_path,
                             device=config.device)
    if config.executor == "dask":
        return DaskExecutor(config.dask_scheduler, device=config.device)
    if config.executor in ("slurm", "pbs"):
        options = {"jobs": config.workers, **config.cluster}
        return DaskExecutor(make_jobqueue_cluster(config.executor, options), device=config.device)
    raise ValueError(f"unknown executor {config.executor!r}")
