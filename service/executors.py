"""What the service runs on its executors, and the executor its configuration names.

The executors themselves (:class:`LocalExecutor`, :class:`DaskExecutor`) are
:mod:`avrcl.jobs.executors`'s, the same classes ``avrcl preprocess`` drives: they keep
their worker processes for the life of the service, so each worker builds its
OpenCL programs once (the pipeline caches them per process). Before a job's first
blocks the scheduler runs :func:`warm_worker` once on every worker
(:meth:`Executor.warm_up`), so that W workers, each with its own PoCL cache, compile
side by side and the job's status can say that it is compiling. :func:`run_block`
is the task every executor runs; :func:`make_executor` builds the one a
:class:`~avrcl.service.config.ServiceConfig` asks for, Slurm and PBS through
dask-jobqueue (:func:`make_jobqueue_cluster`).
"""

from __future__ import annotations

import importlib
import logging
import os
import shlex
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from avrcl.core.astlock import import_module
from avrcl.jobs.executors import DaskExecutor, Executor, LocalExecutor, SerialExecutor, warm_each_slot

__all__ = ["DaskExecutor", "Executor", "JobQueueExecutor", "check_slurm_job", "import_jobqueue", "LocalExecutor", "SerialExecutor", "jobqueue_kwargs", "make_executor",
           "make_jobqueue_cluster", "pocl_prologue", "run_block", "warm_each_slot", "warm_worker"]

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
    getattr(mod, "one_blas_thread", lambda: None)()  # a worker: one BLAS thread (pipeline.one_blas_thread)
    return () if runtime is None else (runtime(_device),)


def coordinator_runtime(mod: Any, device: str | None) -> tuple[Any, ...]:
    """The runtime argument for the coordinator's own stage calls (the partition's block
    test, :func:`avrcl.partition.partition`): ``(rt,)`` on ``device``, or ``()`` where
    the pipeline has no OpenCL or this host has no such device (a Dask coordinator
    need not have one: the block test then runs on the host, the same bytes)."""
    from avrcl.core.errors import OpenCLUnavailable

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


def _set_device(device: str | None) -> None:
    """A local worker's initializer: its device, given once."""
    global _device
    _device = device or None


def _on_device(device: str | None, fn: Callable[..., Any], *args: Any) -> Any:
    """Run ``fn(*args)`` with this worker's device set to ``device`` (a Dask worker is
    not started by the service, so the device travels with each task)."""
    _set_device(device)
    return fn(*args)


class _DaskOnDevice(DaskExecutor):
    """A :class:`DaskExecutor` whose tasks carry the service's device (:func:`_on_device`)."""

    def __init__(self, target: Any, device: str | None) -> None:
        super().__init__(target)
        self.device = device or None

    def submit(self, fn: Callable[..., Any], *args: Any) -> Any:
        return super().submit(_on_device, self.device, fn, *args)

    def warm_up(self, fn: Callable[..., Any], *args: Any) -> list[Any]:
        return super().warm_up(_on_device, self.device, fn, *args)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "device": self.device}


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
        mod = import_module(pipeline)  # a first import on this thread (avrcl.core.astlock)
        records = mod.voxelize_block(job, key, *_runtime(mod))
    except Exception as exc:
        # Pickled back to the scheduler: pyopencl's errors do not pickle (their
        # _ErrorRecord), so they go as the project's own error, message and log kept.
        from avrcl.core.errors import portable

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
            from avrcl.core.errors import portable

            out = portable(exc)
            if out is exc:
                raise
            raise out from exc
    return time.perf_counter() - t0, os.getpid()


# ------------------------------------------------------------------------------------
# dask-jobqueue (Slurm, PBS)

def pocl_prologue(base: str = "") -> list[str]:
    """Job-script lines that give a worker job a node-local PoCL cache of its own.

    Caches live under ``base`` (``[cluster] pocl_cache_dir``; default
    ``${TMPDIR:-/tmp}/avrcl-pocl``, which must be node-local), one ``slot-i`` folder per
    worker job running on the node at once: the job takes the first slot whose lock
    (``flock`` on ``slot-i.lock``, held by the job's shell and worker until the job
    ends) is free. A shared cache has crashed PoCL; a slot is reused by the next worker
    job on that node, so a worker that replaces one (``scancel``, walltime) starts
    with the kernels already built. With every slot busy the job gets a folder of its own.
    """
    # a base naming variables ("$TMPDIR/avrcl-pocl") is expanded by the job's shell
    root = f'"{base}"' if "$" in base else shlex.quote(base) if base else '"${TMPDIR:-/tmp}/avrcl-pocl"'
    return [
        f"avrcl_pocl={root}; mkdir -p \"$avrcl_pocl\"; avrcl_slot=''",
        'for i in $(seq 0 63); do exec 9>"$avrcl_pocl/slot-$i.lock" && flock -n 9 && { avrcl_slot=$i; break; }; done',
        'export POCL_CACHE_DIR="$avrcl_pocl/${avrcl_slot:+slot-$avrcl_slot}"',
        '[ -n "$avrcl_slot" ] || export POCL_CACHE_DIR="$avrcl_pocl/job-${SLURM_JOB_ID:-${PBS_JOBID:-$$}}"',
        'mkdir -p "$POCL_CACHE_DIR"',
    ]


def jobqueue_kwargs(kind: str, options: dict[str, Any]) -> dict[str, Any]:
    """Keyword arguments for SLURMCluster / PBSCluster from the ``[cluster]`` table.

    Anything not given falls back to dask-jobqueue's own configuration
    (``~/.config/dask/jobqueue.yaml``, see ``deploy/dask-jobqueue.yaml``). avrcl adds:
    one worker process per job unless configured otherwise; ``cores`` are *booked*
    (Slurm ``job_cpu``, PBS ``ncpus``) while every worker process runs a single thread,
    one block at a time, which PoCL spreads over those cores; ``python`` = this
    interpreter; and a prologue that gives each worker job a node-local PoCL cache
    (:func:`pocl_prologue`, under ``pocl_cache_dir``), ``POCL_MAX_PTHREAD_COUNT`` =
    cores and the variables of the ``env`` table. avrcl's own keys: ``jobs``, ``adapt``,
    ``env``, ``keep_seconds`` (:class:`JobQueueExecutor`), ``pocl_cache_dir``;
    ``partition``, ``name`` and ``job_extra`` are read as ``queue``, ``job_name`` (as in
    jobqueue.yaml) and ``job_extra_directives``.
    """
    import dask.config

    if kind not in ("slurm", "pbs"):
        raise ValueError(f"cluster kind must be 'slurm' or 'pbs', got {kind!r}")
    kw = {_ALIASES.get(k, k): v for k, v in options.items() if k not in _AVRCL_KEYS}
    # the workers run the service's own interpreter (its venv) unless told otherwise
    kw.setdefault("python", dask.config.get(f"jobqueue.{kind}.python", None) or sys.executable)
    # No nanny unless asked for (`nanny = true`): the nanny starts the worker with
    # distributed's pre-spawn environment (MALLOC_TRIM_THRESHOLD_=65536, which also pins
    # glibc's mmap threshold, and OMP/MKL/OPENBLAS_NUM_THREADS=1), and the 10^7 job's
    # blocks took 1.7x as long in such workers (benchmarks/bench_slurm.py). Restarting a
    # dead worker is the keeper's work here: the job ends and a new one is asked for.
    kw.setdefault("nanny", False)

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
    env = options.get("env") or {}
    if not isinstance(env, dict):
        raise ValueError(f"[cluster] env must be a table of variable = value, got {env!r}")
    pocl = pocl_prologue(str(options.get("pocl_cache_dir") or ""))
    kw["job_script_prologue"] = [*pocl, *([f"export POCL_MAX_PTHREAD_COUNT={int(cores)}"] if cores else []),
                                 *[line for line in prologue if line not in pocl],
                                 *[f"export {k}={shlex.quote(str(v))}" for k, v in env.items()]]
    return kw


#: ``[cluster]`` keys avrcl reads itself (the rest go to dask-jobqueue).
_AVRCL_KEYS = ("jobs", "adapt", "env", "keep_seconds", "pocl_cache_dir")
#: ``[cluster]`` spellings for dask-jobqueue's arguments: Slurm's word for a queue, and
#: dask-jobqueue's names before 0.8.
_ALIASES = {"partition": "queue", "name": "job_name", "job_extra": "job_extra_directives", "extra": "worker_extra_args",
            "env_extra": "job_script_prologue"}


def _pbs_mem(memory: str) -> str:
    from dask.utils import parse_bytes

    return f"{max(1, parse_bytes(memory) // 2**20)}MB"


def import_jobqueue() -> Any:
    """``dask_jobqueue``, imported once; call it first from the main thread (``avrcl
    serve`` does, at start-up). Its ``runner`` module sets a SIGINT handler when
    imported, which Python allows only in the main thread, so a first import in the
    scheduler's thread fails ("signal only works in main thread"); the handler in
    place before the import is put back. ImportError without the ``cluster`` extra."""
    import signal

    if "dask_jobqueue" in sys.modules or threading.current_thread() is not threading.main_thread():
        import dask_jobqueue

        return dask_jobqueue
    before = signal.getsignal(signal.SIGINT)
    try:
        import dask_jobqueue
    finally:
        signal.signal(signal.SIGINT, before if before is not None else signal.SIG_DFL)
    return dask_jobqueue


def check_slurm_job(script: str) -> None:
    """``sbatch --test-only`` of a worker job script: a job Slurm would refuse (more
    memory or cores than a node has, an unknown partition) is a clear error at start-up
    instead of a job waiting for workers that never come (dask-jobqueue only logs a
    failed ``sbatch``)."""
    import subprocess
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".sh") as f:
        f.write(script)
        f.flush()
        try:
            r = subprocess.run(["sbatch", "--test-only", f.name], capture_output=True, text=True, timeout=60)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise RuntimeError(f"cannot run sbatch to check the worker job: {exc}") from None
    if r.returncode != 0:
        why = " ".join(ln.removeprefix("sbatch: error: ") for ln in r.stderr.strip().splitlines())
        raise RuntimeError(f"Slurm refuses the worker job ([cluster] cores/memory/queue/job_extra): {why}")


def make_jobqueue_cluster(kind: str, options: dict[str, Any]) -> Any:
    """A dask-jobqueue cluster (SLURMCluster or PBSCluster) from the ``[cluster]`` table,
    scaled to ``jobs`` worker jobs (default 1) or made adaptive with ``adapt = {minimum, maximum}``."""
    dask_jobqueue = import_jobqueue()
    cls = dask_jobqueue.SLURMCluster if kind == "slurm" else dask_jobqueue.PBSCluster
    cluster = cls(**jobqueue_kwargs(kind, options))
    if kind == "slurm":
        try:
            check_slurm_job(cluster.job_script())
        except BaseException:
            cluster.close()
            raise
    if "adapt" in options:
        cluster.adapt(**dict(options["adapt"]))
    else:
        cluster.scale(jobs=int(options.get("jobs", 1)))
    return cluster


class JobQueueExecutor(_DaskOnDevice):
    """Blocks on Dask workers that run as Slurm (or PBS) jobs of a dask-jobqueue cluster.

    Worker jobs end under the service: ``scancel``, a walltime reached, a node lost.
    Dask hands a lost worker's task to another worker (or keeps it until one comes);
    the cluster forgets the job once its worker has been gone for
    ``distributed.deploy.lost-worker-timeout`` (Dask's setting, 15 s by default), but
    dask-jobqueue asks for no job in its place. The keeper does: every
    ``keep_seconds`` (``[cluster] keep_seconds``, default 5) it rescales the cluster to
    its plan, which submits a new job for each forgotten one (adaptive clusters too,
    whose plan only changes with the load). :meth:`describe` lists the live worker
    jobs (name -> Slurm job id) and how many were replaced.
    """

    def __init__(self, kind: str, options: dict[str, Any], device: str | None) -> None:
        cluster = make_jobqueue_cluster(kind, options)
        try:
            super().__init__(cluster, device)
        except BaseException:
            cluster.close()
            raise
        self.name = kind
        self.cluster = cluster
        self.keep_seconds = float(options.get("keep_seconds", 5.0))
        self.replaced = 0
        self._stop = threading.Event()
        self._keeper = threading.Thread(target=self._keep_loop, name="avrcl-jobqueue-keeper", daemon=True)
        self._keeper.start()

    def worker_jobs(self) -> dict[str, str]:
        """The cluster's worker jobs now: Dask worker name -> batch job id."""
        for _ in range(3):  # the cluster's event loop may change the dict meanwhile
            try:
                return {str(n): str(getattr(job, "job_id", "")) for n, job in dict(self.cluster.workers).items()}
            except RuntimeError:
                continue
        return {}

    def keep(self) -> int:
        """Submit a job for each planned worker whose job the cluster has forgotten
        (ended, cancelled, past its walltime, or never submitted: ``sbatch`` failed);
        how many were asked for."""
        cluster = self.cluster
        lost = set(cluster.worker_spec) - set(cluster.workers)
        if lost:
            log.warning("%s worker job(s) %s ended; asking for new ones", self.name, ", ".join(sorted(map(str, lost))))
            cluster.scale(jobs=len(cluster.worker_spec))
            self.replaced += len(lost)
        return len(lost)

    def _keep_loop(self) -> None:
        while not self._stop.wait(self.keep_seconds):
            try:
                self.keep()
            except Exception as exc:  # the scheduler (or sbatch) briefly failing: try again next round
                log.warning("could not replace ended %s worker jobs: %s", self.name, exc)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "worker_jobs": self.worker_jobs(), "jobs_replaced": self.replaced}

    def close(self) -> None:
        self._stop.set()
        self._keeper.join(self.keep_seconds + 5)
        super().close()


def make_executor(config: Any) -> Executor:
    """The executor a :class:`~avrcl.service.config.ServiceConfig` asks for."""
    if config.executor == "local":
        # The device as an initializer argument: each worker gets it once, at its start.
        return LocalExecutor(config.workers, config.threads_per_worker, config.pocl_cache_path,
                             initializer=_set_device, initargs=(config.device,))
    if config.executor == "dask":
        return _DaskOnDevice(config.dask_scheduler, config.device)
    if config.executor in ("slurm", "pbs"):
        return JobQueueExecutor(config.executor, {"jobs": config.workers, **config.cluster}, config.device)
    raise ValueError(f"unknown executor {config.executor!r}")
