"""Where tasks run: in this process, a local process pool, or a Dask cluster.

Every executor hands back :class:`concurrent.futures.Future` objects and says how
many more tasks it takes now (``free_slots``), so one driver (:mod:`avrcl.jobs.driver`)
waits on any of them the same way: ``avrcl preprocess`` (:func:`avrcl.jobs.pipeline.run_job`)
and the service's scheduler use these same classes.

* :class:`SerialExecutor`: runs each task at ``submit``, in the calling process.
* :class:`LocalExecutor`: ``workers`` single-process pools, forked by a forkserver
  (never by the caller: OpenCL runtimes are not fork-safe, and the caller has one) that
  imports the workers' modules once, kept for the executor's life so each worker builds
  its OpenCL programs once. One pool per worker, so a worker that dies (killed, segfault in a
  driver) breaks only the future of the block it was running; that slot is
  restarted and the other workers carry on. Each worker gets its own
  ``POCL_CACHE_DIR`` (PoCL crashes when many processes share one cache) unless
  ``cache_dir`` is None, and ``POCL_MAX_PTHREAD_COUNT`` = cores / workers.
* :class:`DaskExecutor`: a ``distributed.Client`` (given, or made for a scheduler
  address or file: ``dask scheduler`` + ``dask worker``, or ``deploy/slurm/``), or a
  dask-jobqueue cluster (:func:`avrcl.service.executors.make_jobqueue_cluster`). Dask
  reschedules the tasks of a worker that dies; a block whose task keeps killing
  workers fails with ``KilledWorker`` and is retried like any failure.

Before a job's first blocks the service runs a warm-up once on every worker
(:meth:`Executor.warm_up`): each worker has its own PoCL cache, so a warm-up in one
process would leave the others to compile at their first block; warmed side by
side, W workers compile in about the time of one.
"""

from __future__ import annotations

import atexit
import concurrent.futures as cf
import contextlib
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

log = logging.getLogger(__name__)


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


class SerialExecutor(Executor):
    """Runs each task at ``submit``, here: one slot, a future already done.

    An ``Exception`` goes into the future; anything else (``KeyboardInterrupt``)
    propagates from ``submit``.
    """

    name = "serial"

    @property
    def capacity(self) -> int:
        return 1

    def free_slots(self) -> int:
        return 1

    def submit(self, fn: Callable[..., Any], *args: Any) -> cf.Future:
        fut: cf.Future = cf.Future()
        fut.set_running_or_notify_cancel()
        try:
            fut.set_result(fn(*args))
        except Exception as exc:
            fut.set_exception(exc)
        return fut


# ------------------------------------------------------------------------------------
# Local pool


#: What the local pools' forkserver imports before it forks any worker: its set-up
#: (:mod:`avrcl.jobs.forkserver_setup`), then what a voxelizing worker needs. Imports
#: only: no OpenCL platform is touched before the fork. Against spawned workers, a
#: pool of two costs 0.69 instead of 1.11 s of CPU and closes in 9 instead of 89 ms
#: (``benchmarks/bench_pool.py``, docs/performance.md).
PRELOAD = ("avrcl.jobs.forkserver_setup", "numpy", "pyopencl", "avrcl.jobs.pipeline", "avrcl.voxelize.block",
           "avrcl.voxelize.clip", "avrcl.voxelize.fh_kernel", "avrcl.voxelize.light_kernel",
           "avrcl.voxelize.funk_hecke", "avrcl.voxelize.lighting", "avrcl.voxelize.pieces", "avrcl.store")

_preloaded: list[str] = []
_stop_registered = False  # _stop_forkserver is registered at exit once, whatever the preloads
#: Whether a pool of this process has started a worker (through the forkserver or not).
_forked = False


def pool_context(preload: tuple[str, ...] = PRELOAD) -> Any:
    """The multiprocessing context of the local pools: the forkserver, importing
    ``preload`` (the union of every pool's, as of the server's start: it starts once per
    process, at the first pool's first worker), where the platform has one; else spawn."""
    if "forkserver" not in mp.get_all_start_methods():
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    global _stop_registered
    if not _stop_registered:
        _stop_registered = True
        atexit.register(_stop_forkserver)
    new = [m for m in preload if m not in _preloaded]
    if new:
        _preloaded.extend(new)
        ctx.set_forkserver_preload(list(_preloaded))
    return ctx


def _stop_forkserver() -> None:
    """At exit: end the forkserver and wait for it, so that this process's parent counts
    its CPU time and its workers' (they are the forkserver's children: their times reach
    this process only through it; left alone it would end after this one, unreaped
    here). One that never forked a worker (started ahead, then the command failed) may
    still be importing: it is killed, not waited for. Through the method Python's own
    tests use: a no-op where it is missing."""
    from multiprocessing import forkserver

    server = forkserver._forkserver
    stop = getattr(server, "_stop", None)
    if stop is None:
        return
    pid = getattr(server, "_forkserver_pid", None)
    if not _forked and isinstance(pid, int):
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(Exception):
        stop()


def start_forkserver(preload: tuple[str, ...] = PRELOAD) -> bool:
    """Start the local pools' forkserver now (it starts at the first pool's first worker
    otherwise), so that its imports run beside the caller's own instead of during the
    work that follows; False where the platform has no forkserver. Returns at once."""
    ctx = pool_context(preload)
    if ctx.get_start_method() != "forkserver":
        return False
    from multiprocessing import forkserver

    forkserver.ensure_running()
    return True


def _parent_gone(parent: int, ppid: int) -> bool:
    """Whether the process that made the pool has ended: this worker was handed to
    another parent (its forkserver ends with that process), or it is gone or a zombie."""
    if os.getppid() != ppid:
        return True
    try:
        os.kill(parent, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    try:  # killed but not yet reaped: gone too (Linux; elsewhere the forkserver's end tells)
        with open(f"/proc/{parent}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] == b"Z"
    except (OSError, IndexError):
        return False


def _init_local_worker(index: int, threads: int, cache_dir: str | None, parent: int,
                       env: dict[str, str] | None = None,
                       then: Callable[..., Any] | None = None, then_args: tuple[Any, ...] = ()) -> None:
    """Runs first in each worker, before anything touches OpenCL; ``then`` (the
    caller's initializer) runs last. ``env``: the pool's environment when it was made
    (a forked worker has its forkserver's, from whenever that started), so a worker
    sees what a spawned one would."""
    if env is not None:
        for k in set(os.environ) - set(env):
            del os.environ[k]
        os.environ.update(env)
    os.environ["POCL_MAX_PTHREAD_COUNT"] = str(threads)
    if cache_dir is not None:
        os.environ["POCL_CACHE_DIR"] = cache_dir
        Path(cache_dir).mkdir(parents=True, exist_ok=True)
    os.environ["AVRCL_WORKER_INDEX"] = str(index)
    # Ctrl-C in a terminal (SIGINT) or `timeout`/`kill -- -PGID` (SIGTERM) reach the whole
    # process group: the workers leave stopping to the service, which hands its job back
    # first and then ends them (LocalExecutor.close), so no attempt is charged.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)

    # A worker outlives a SIGKILLed service otherwise (it blocks on its task queue
    # forever); it exits when the process that made its pool goes away.
    ppid = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if _parent_gone(parent, ppid):
                os._exit(3)

    threading.Thread(target=watch, name="avrcl-parent-watch", daemon=True).start()
    if then is not None:
        then(*then_args)


def _pid() -> int:
    return os.getpid()


class LocalExecutor(Executor):
    """``workers`` long-lived worker processes, one block each at a time.

    ``cache_dir``: the folder of the workers' own PoCL caches (``worker-<i>`` each;
    "": ``~/.cache/avrcl/pocl``), or None for the cache this process uses (so a
    warm-up here serves the workers). ``initializer(*initargs)`` runs in each worker
    after the executor's own set-up. ``env``: variables the workers get on top of this
    process's environment (as it is when each worker starts). ``preload``: the modules the workers' forkserver
    imports (:func:`pool_context`); ``start_method`` "spawn" starts each worker as a
    fresh interpreter instead.
    """

    name = "local"

    def __init__(self, workers: int = 2, threads_per_worker: int = 0, cache_dir: str | Path | None = "",
                 env: dict[str, str] | None = None, *, initializer: Callable[..., Any] | None = None,
                 initargs: tuple[Any, ...] = (), preload: tuple[str, ...] = PRELOAD,
                 start_method: str = "forkserver") -> None:
        self.workers = int(workers)
        self.threads = int(threads_per_worker) or max(1, (os.cpu_count() or 1) // self.workers)
        self.cache_root: Path | None = (None if cache_dir is None else Path(cache_dir) if cache_dir
                                        else Path.home() / ".cache" / "avrcl" / "pocl")
        self._then = (initializer, tuple(initargs))
        self.env = dict(env or {})
        if start_method not in ("forkserver", "spawn"):
            raise ValueError(f"start_method must be 'forkserver' or 'spawn', got {start_method!r}")
        self._ctx = pool_context(preload) if start_method == "forkserver" else mp.get_context("spawn")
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
            global _forked
            _forked = True
            p = cf.ProcessPoolExecutor(
                1, mp_context=self._ctx, initializer=_init_local_worker,
                initargs=(i, self.threads, None if self.cache_root is None else str(self.cache_root / f"worker-{i}"),
                          os.getpid(), {**os.environ, **self.env}, *self._then))
            self._pools[i] = p
            # The pool's one process runs its tasks in order, so this reports the pid
            # before any block starts (ProcessPoolExecutor keeps its processes private).
            self._pids[i] = p.submit(_pid)
        return p

    def start(self) -> None:
        """Start every worker process now, on a thread (they start at their slot's first
        task otherwise): their set-up, and a first forkserver's imports, then overlap
        what the caller does next instead of delaying it."""
        def start_all() -> None:
            with self._lock:
                for i in range(self.workers):
                    self._pool(i)

        threading.Thread(target=start_all, name="avrcl-pool-start", daemon=True).start()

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
                "worker_restarts": self.restarts}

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
    """Blocks as Dask tasks; ``target`` is a ``distributed.Client`` (used as it is, and
    left open by :meth:`close`), a scheduler address, a scheduler file, or a
    ``distributed`` cluster object (e.g. from
    :func:`avrcl.service.executors.make_jobqueue_cluster`)."""

    name = "dask"

    def __init__(self, target: Any, *, tasks_per_thread: int = 2, timeout: float = 30.0) -> None:
        from distributed import Client

        self._own_client = not isinstance(target, Client)
        self._cluster = None if isinstance(target, str | Client) else target
        self._target, self.timeout = target, timeout
        self.client = target if not self._own_client else self._connect()
        self.reconnects = 0  # clients made again after distributed closed one (see _live_client)
        self._relock = threading.Lock()
        self.tasks_per_thread = tasks_per_thread
        self._nthreads = 0
        self._checked = 0.0
        self._outstanding: set[cf.Future] = set()
        self._olock = threading.Lock()
        try:
            self.client.run(_set_pocl_env)
        except Exception as exc:  # no workers yet is fine: they set their own env
            log.info("could not set PoCL env on Dask workers: %s", exc)

    def _connect(self) -> Any:
        from distributed import Client

        if isinstance(self._target, str) and "://" not in self._target:
            return Client(scheduler_file=self._target, timeout=self.timeout)
        return Client(self._target, timeout=self.timeout)

    def _live_client(self) -> Any:
        """The client, made again if distributed closed it: a ``Client`` whose scheduler
        stays away longer than its ``timeout`` stops reconnecting for good (distributed
        2026.11, ``Client._reconnect``) and every later submit raises ``ClosedClientError``;
        a scheduler restarted within ``timeout`` is reconnected to by the client itself.
        A client given by the caller is the caller's to replace."""
        if self._own_client and self.client.status == "closed":
            with self._relock:
                if self.client.status == "closed":
                    log.warning("the Dask client closed (its scheduler was away over %.0f s); connecting again",
                                self.timeout)
                    self.client = self._connect()
                    self.reconnects += 1
                    with contextlib.suppress(Exception):
                        self.client.run(_set_pocl_env)
        return self.client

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
        try:
            client = self._live_client()
        except Exception as exc:  # the scheduler still away: this attempt fails (and is retried)
            out: cf.Future = cf.Future()
            out.set_running_or_notify_cancel()
            out.set_exception(exc)
            return out
        return self._wrap(client.submit(fn, *args, pure=False))

    def warm_up(self, fn: Callable[..., Any], *args: Any) -> list[cf.Future]:
        """One task per worker connected now, each asked of that worker (a worker that
        leaves meanwhile hands its task to another: a cheap repeat, never a task
        waiting for ever). Workers that join later compile at their first block."""
        try:
            workers = list(self._live_client().scheduler_info().get("workers", {}))
        except Exception as exc:  # scheduler briefly unreachable: no warm-up, blocks compile
            log.info("Dask workers unknown (%s); no kernel warm-up", exc)
            return []
        return [self._wrap(self.client.submit(fn, *args, pure=False, workers=[addr], allow_other_workers=True))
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
                "threads": self._nthreads, "client_reconnects": self.reconnects}

    def close(self) -> None:
        if self._own_client:
            self.client.close()
        if self._cluster is not None and hasattr(self._cluster, "close"):
            self._cluster.close()
