"""The preprocessing pipeline as plain functions over files: what every executor runs.

``partition_job`` -> ``prepare_store`` -> ``voxelize_block`` (per block, any process)
-> ``commit_blocks`` (the single manifest writer). ``run_job`` strings them together
for ``avrcl preprocess``, driving the blocks with :class:`avrcl.jobs.driver.Driver` on an
:mod:`avrcl.jobs.executors` executor (here, a local pool or Dask); the service schedules
the same functions through the same driver and executors. One block's voxelization
itself is :mod:`avrcl.voxelize`'s (:func:`avrcl.voxelize.block.write_block_files`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..core.errors import SceneError
from ..core.grid import BlockKey, Grid
from ..io.readers import check_input
from ..ocl import Runtime
from ..partition import MANIFEST, check_replaceable, open_partition, partition
from ..store import StoreWriter
from ..voxelize.block import write_block_files
from ..voxelize.voxelizer import voxelizer_for
from .jobfile import JobSpec

# The store's set-up lives in store_setup; its names stay the pipeline module's too
# (prepare_store is part of the service's `[scheduler] pipeline` contract).
from .store_setup import H_RANGE, check_grid, check_output, level_resolutions, prepare_store, scene_to_dict  # noqa: F401
from .warmup import EarlyWarm, warm_voxelizer

log = logging.getLogger(__name__)

Progress = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class PartitionInfo:
    """The partitions of a job: level 0 (``grid``, ``blocks``) and every extra level."""

    grid: Grid
    blocks: tuple[BlockKey, ...]
    n_segments: int
    report: dict[str, Any]
    grids: tuple[Grid, ...] = ()  # per level, level 0 first
    tasks: tuple[tuple[int, BlockKey], ...] = ()  # (level, block) over all levels
    inputs: tuple[dict[str, Any], ...] = ()  # bytes, digest, radius per input (for the store)
    files: int | None = None  # store block files the job writes: (level, type, block) with segments


def partition_dir(job: JobSpec, level: int = 0) -> Path:
    """Where level ``level``'s block files live (level 0: the job's workdir)."""
    w = Path(job.workdir)
    return w if level == 0 else w.with_name(f"{w.name}.L{level}")


def inputs_unchanged(man: Any, job: JobSpec) -> bool:
    """A finished partition is reused only for the very same input bytes, read with the
    same options (radius, line type, material, format, colouring)."""
    from ..io import checksums

    if [os.path.abspath(i.path) for i in job.inputs] != [d["path"] for d in man.inputs]:
        return False
    # The options written into the records (radius, line type, material, the format
    # read) make other block files from the same bytes.
    options = [(s.kind, s.line_type, s.radius, s.material) for s in job.input_specs()]
    if options != [(d.get("format"), d.get("line_type"), d.get("radius"), d.get("material")) for d in man.inputs]:
        return False
    if any(job.scene.colours) or any(d.get("colour") for d in man.inputs):
        # the segments' materials are their colours: another colouring is another partition
        colours = [None if s.colouring is None else s.colouring.text for s in job.input_specs()]
        if colours != [d.get("colour") for d in man.inputs]:
            return False
    for spec, recorded in zip(job.inputs, man.inputs, strict=True):
        try:
            if os.path.getsize(spec.path) != recorded["bytes"]:
                return False
        except OSError:
            return False
        # "blake2b": partitions written before the tagged "digest"
        if not checksums.matches(spec.path, recorded.get("digest", recorded.get("blake2b", ""))):
            return False
    return True


def _partition_level(job: JobSpec, level: int, grid_arg: Grid | int, progress: Progress | None,
                     rt: Runtime | None = None, on_grid: Callable[[Grid], None] | None = None) -> Any:
    from ..core.errors import StoreError

    out = partition_dir(job, level)
    if (out / "manifest.json").exists():
        try:
            man = open_partition(out)
            if inputs_unchanged(man, job) and (not isinstance(grid_arg, Grid) or man.grid == grid_arg):
                if man.blocks_intact():
                    log.info("reusing partition in %s", out)
                    if on_grid is not None:
                        on_grid(man.grid)
                    return man
                log.warning("not reusing partition in %s: its block files changed since it was written "
                            "(unsynced, and the machine restarted since); partitioning again", out)
        except StoreError as exc:
            log.warning("not reusing partition in %s: %s", out, exc)
    specs = job.input_specs()

    def relay(stage: str, done: int, total: int | None) -> None:
        if progress is not None:
            progress({"stage": "bounds" if stage == "bounds" else "partitioning", "level": level,
                      "segments_done": done, "segments_total": total})

    # The block files are the job's scratch, not fsynced (the manifest is): a job's
    # partition is deleted once its store is complete, and syncing 32 bytes a segment
    # to disk first cost a 10M job ~0.25 s, mostly in deleting the written files
    # (docs/performance.md, eighth round); a reuse after a reboot checks them instead.
    return partition(specs, out, grid_arg, job.grid.block_size, job.resources.memory_cap,
                     job.resources.max_open_files, skip_invalid=job.resources.skip_invalid,
                     progress=relay, overwrite=True, rt=rt, sync_blocks=False, on_grid=on_grid)


def partition_job(job: JobSpec, progress: Progress | None = None, rt: Runtime | None = None,
                  on_grid: Callable[[Grid], None] | None = None) -> PartitionInfo:
    """Partition the job's inputs into block files, one partition per level.

    A finished partition of the same input bytes is reused, so resuming a job does
    not read its inputs again. Extra levels share level 0's bounds. ``rt``: the OpenCL
    runtime of the block test (``partition(binning="auto")``), the one voxelizing
    uses; None bins on the host. ``on_grid(grid)``: level 0's grid, as soon as it is
    known (``partition(on_grid=...)``; a reused partition's at once).
    """
    grid_arg: Grid | int = job.grid.resolution
    if job.grid.bounds is not None:
        grid_arg = Grid.from_bounds(job.grid.bounds[0], job.grid.bounds[1], job.grid.resolution,
                                    job.grid.block_size)
    man0 = _partition_level(job, 0, grid_arg, progress, rt, on_grid)
    mans = [man0]
    lo, hi = man0.bounds
    for level, res in enumerate(level_resolutions(job)[1:], start=1):
        mans.append(_partition_level(job, level, Grid.from_bounds(lo, hi, res, job.grid.block_size), progress, rt))
    report = man0.report.to_dict()
    if report.get("thick_segments"):
        log.warning("%d segment(s) have a radius of at least the voxel edge h = %.6g: AVR assumes thin "
                    "lines (r < h); their opacity per voxel saturates (see docs/model.md). Use a finer "
                    "grid or thinner radii.", report["thick_segments"], man0.grid.h)
    return PartitionInfo(
        man0.grid, tuple(man0.keys), int(report["segments_written"]), report,
        grids=tuple(m.grid for m in mans),
        tasks=tuple((lv, k) for lv, m in enumerate(mans) for k in m.keys),
        files=sum(1 for m in mans for b in m.blocks for n in b.counts_by_type.values() if n > 0),
        # No path: the same bytes make the same store wherever they lie (and the store
        # stays byte-identical across folders and machines).
        inputs=tuple({"bytes": d["bytes"], "digest": d.get("digest", d.get("blake2b")),
                      "radius": spec.radius} for d, spec in zip(man0.inputs, job.inputs, strict=True)),
    )


def pending_tasks(job: JobSpec) -> list[tuple[int, BlockKey]]:
    """(level, block) pairs whose store files are not yet all valid, level 0 first."""

    writer = StoreWriter.open(Path(job.output))
    done = writer.done_blocks()
    if not partition_dir(job, 0).exists():
        # The partition folders go once the store is complete (run_job without
        # keep_parts): a store holding every block it expects has nothing pending.
        want = writer.header.get("expected_blocks")
        if isinstance(want, int) and len(done) >= want:
            return []
    out = []
    for level in range(len(level_resolutions(job))):
        man = open_partition(partition_dir(job, level))
        for b in man.blocks:
            if not all((level, t, b.key) in done for t, n in b.counts_by_type.items() if n > 0):
                out.append((level, b.key))
    return out


def pending_blocks(job: JobSpec) -> list[BlockKey]:
    """Level-0 blocks whose store files are not yet all valid."""
    return [key for level, key in pending_tasks(job) if level == 0]


# ------------------------------------------------------------------------------------
# Per block, in any process: the voxelization itself is avrcl.voxelize's.


def voxelize_block(job: JobSpec, key: BlockKey, rt: Runtime, level: int = 0,
                   durable: bool = True) -> list[Any]:
    """Voxelize every line type of one block of ``level`` on ``rt`` and write its store files.

    Runs in any process; deterministic, so running a block twice writes the same bytes.
    Returns the store records for :func:`commit_blocks`. ``durable=False`` leaves the
    files' fsyncs to that commit, which syncs every file it records: right when the
    committing process shares this host's page cache (``run_job``'s own workers), so
    the disk works while the worker computes. Workers on other nodes keep the default.

    The block file is read in chunks (:data:`avrcl.voxelize.block.VOXELIZE_CHUNK`
    segments), so a worker's memory is bounded by the chunk and the voxels' sums, not
    by the block (see :func:`avrcl.voxelize.block.write_block_files`).
    """

    man = _partition_read(partition_dir(job, level))
    vox = voxelizer_for(job.scene, man.grid, rt)
    return write_block_files(man, key, vox, job.scene, job.output, level, durable=durable)


_partitions: dict[Path, tuple[tuple[int, int, int], Any]] = {}
_partitions_lock = threading.Lock()


def _partition_read(folder: Path) -> Any:
    """:func:`open_partition` of ``folder``, kept while its manifest is the same file
    (inode, size, mtime): a worker's blocks of one job read it once, not once a block
    (its JSON parse and block records were ~1 ms a block)."""
    try:
        st = (folder / MANIFEST).stat()
    except OSError:
        return open_partition(folder)  # which says what is missing
    ident = (st.st_ino, st.st_size, st.st_mtime_ns)
    with _partitions_lock:
        hit = _partitions.get(folder)
        if hit is not None and hit[0] == ident:
            return hit[1]
    man = open_partition(folder)
    with _partitions_lock:
        if len(_partitions) >= 8:
            _partitions.clear()
        _partitions[folder] = (ident, man)
    return man


def commit_blocks(job: JobSpec, records: Iterable[Any]) -> None:
    """Record finished blocks in the store manifest (the single writer)."""

    StoreWriter.open(Path(job.output)).commit(list(records))


# ------------------------------------------------------------------------------------
# The whole job, for `avrcl preprocess`.


#: This process's BLAS limited to one thread (:func:`one_blas_thread`), once made.
_blas_limit: Any = None


def one_blas_thread() -> None:
    """Limit this worker process's BLAS to one thread, once: pool workers at their start,
    Dask and service workers at their first task, never a coordinator. A worker runs one
    block at a time on its share of the cores, and an idle BLAS pool spins after each
    matrix product (the sampled path's projection), on the cores of the other workers and
    of PoCL: a sun job's voxelize took as long on 2 workers as on 1 (docs/performance.md,
    "Sixth round")."""
    global _blas_limit
    if _blas_limit is None:
        _blas_limit = _blas_limited()


def _blas_limited() -> Any:
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def worker_runtime(device: str | None) -> Runtime:
    """The runtime a service worker runs this pipeline's stages on: ``device`` (the
    service's ``[scheduler] device``) resolved once per process (:func:`get_runtime`
    keeps it)."""
    from ..ocl import get_runtime

    return get_runtime(device)


#: The device a pool worker voxelizes on: the coordinator's own, as ``"P:D"`` indices
#: (:attr:`avrcl.ocl.Runtime.spec`), given once to the worker's initializer.
_worker_device: str | None = None


def _worker_init(threads: int, device: str) -> None:
    # An initializer argument, not $AVRCL_DEVICE: the coordinator's resolved device
    # travels once, explicitly, and nothing else in the worker reads it by accident.
    global _worker_device
    os.environ.setdefault("POCL_MAX_PTHREAD_COUNT", str(threads))
    one_blas_thread()
    _worker_device = device
    # The device (as the imports, in unpickling this function) while the coordinator
    # still partitions: run_job starts its pool first. A failure here is left to the
    # first block, which reports it with the block's name.
    with contextlib.suppress(Exception):
        from ..ocl import get_runtime

        get_runtime(device)


def _run_task(args: tuple[JobSpec, int, BlockKey]) -> list[Any]:
    from ..ocl import get_runtime

    job, level, key = args
    try:
        # get_runtime keeps one runtime per process: the worker resolves its device once.
        return voxelize_block(job, key, get_runtime(_worker_device), level, durable=False)  # the coordinator syncs at commit
    except Exception as exc:
        # Sent to the parent by pickling: pyopencl's errors do not pickle, and the
        # user would see "cannot pickle '_ErrorRecord'" instead of the build log.
        from ..core.errors import portable

        out = portable(exc)
        if out is exc:
            raise
        raise out from exc


def _run_here(job: JobSpec, level: int, key: BlockKey, rt: Runtime) -> list[Any]:
    """One block in this process (the serial executor), on run_job's runtime: its errors
    as they are."""
    return voxelize_block(job, key, rt, level, durable=False)  # committed (and synced) here


def _run_remote(job: JobSpec, level: int, key: BlockKey, device: str | None) -> list[Any]:
    """One block on a Dask worker, maybe on another node: written durably there. The
    worker resolves ``device`` (the user's spec: indices differ between hosts) once
    (:func:`worker_runtime`)."""
    one_blas_thread()
    try:
        return voxelize_block(job, key, worker_runtime(device), level)
    except Exception as exc:  # as in _run_task: pyopencl's errors do not pickle
        from ..core.errors import portable

        out = portable(exc)
        if out is exc:
            raise
        raise out from exc


def _warm_remote(job: JobSpec, todo: list[tuple[int, BlockKey]], device: str | None) -> None:
    one_blas_thread()
    warm_kernels(job, todo, worker_runtime(device))


#: Seconds of kernel warm-up after which it is announced as compiling (a warm-up from
#: the caches stays well under it: docs/performance.md, "Design measurements"; 0: always).
WARM_NOTICE_S = 2.0


def warm_kernels(job: JobSpec, todo: Iterable[tuple[int, BlockKey]], rt: Runtime) -> None:
    """Build the voxelizers of ``todo``'s levels in this process, before any block.

    A first run compiles the kernels for seconds: here, the builds are heard by this
    process's :data:`avrcl.core.progress.BUILD_LISTENERS` (the CLI says it is compiling),
    they are not counted in the first block's time, and pool workers, spawned later,
    load them from the cache instead of compiling them once each. One short segment
    is voxelized too: PoCL compiles each kernel for the machine at its first launch
    (most of a cold first run's time), and some programs are built at first use.
    """
    from ..ocl.program import notify_build

    # pyopencl's template kernels (the clipper's lists and sort) and PoCL's launch
    # compiles are no avrcl build: when the warm-up is slow, that is what it does.
    t0 = time.perf_counter()
    detail: dict[str, object] = {"device": rt.info.name, "since": t0}
    announced = threading.Event()

    def announce() -> None:
        announced.set()
        notify_build("start", detail)

    slow = threading.Timer(WARM_NOTICE_S, announce)
    slow.daemon = True
    if WARM_NOTICE_S > 0:
        slow.start()
    else:  # 0: always announced
        announce()
    try:
        for level in sorted({lv for lv, _ in todo}):
            warm_voxelizer(job.scene, open_partition(partition_dir(job, level)).grid, rt)
    finally:
        slow.cancel()
        if slow.is_alive():
            slow.join()
        if announced.is_set():
            notify_build("done", {**detail, "seconds": time.perf_counter() - t0, "how": "warm-up"})


def warm_worker(scene: Any, grid: Grid) -> None:
    """In a pool worker, before its first block: its voxelizer (:func:`warm_voxelizer`)."""
    from ..ocl import get_runtime

    one_blas_thread()
    warm_voxelizer(scene, grid, get_runtime(_worker_device))


def warm_render_kernels(job: JobSpec, rt: Runtime) -> None:
    """Build the kernels a default render of the job's store runs (``Renderer.warm``, from
    the store's header alone), so that the first ``avrcl render`` after preprocessing finds
    them in PoCL's cache; a cache fill, never fatal (a failure is logged)."""
    from ..render.renderer import Renderer
    from ..store import open_store

    try:
        Renderer(open_store(job.output), rt, verify=False).warm()
    except Exception as exc:  # noqa: BLE001
        log.warning("could not build the render kernels ahead (%s); the first render builds them", exc)


@dataclass
class JobReport:
    blocks: int
    segments: int
    seconds_partition: float
    seconds_voxelize: float
    partition_report: dict[str, Any]

    @property
    def segments_per_second(self) -> float:
        total = self.seconds_partition + self.seconds_voxelize
        return self.segments / total if total > 0 else 0.0


def remove_parts(job: JobSpec) -> None:
    """Delete the job's partition folders (every level), file by file avrcl wrote."""
    from ..partition import remove_partition_dir

    for level in range(len(level_resolutions(job))):
        d = partition_dir(job, level)
        if (d / "manifest.json").is_file():
            remove_partition_dir(d)


#: What ``run_job(executor=...)`` accepts by name.
EXECUTORS = ("serial", "local", "dask")


def local_pool(workers: int, rt: Runtime | None) -> Any:
    """run_job's pool of ``workers`` processes on ``rt``'s device (:class:`LocalExecutor`)."""
    from .executors import LocalExecutor

    threads = int(os.environ.get("POCL_MAX_PTHREAD_COUNT") or 0)  # a user's setting is kept
    # cache_dir None: the workers share this process's PoCL cache, which
    # warm_kernels fills before their first block.
    return LocalExecutor(workers, threads, cache_dir=None, initializer=_worker_init,
                         initargs=(threads or max(1, (os.cpu_count() or 1) // workers),
                                   None if rt is None else rt.spec))


def make_executor(executor: str | Any, todo: list[tuple[int, BlockKey]], workers: int, rt: Runtime | None,
                  scheduler: Any = None, pool: Any = None) -> tuple[Any, bool]:
    """The executor ``run_job`` drives, and whether it is run_job's to close.

    ``rt``: run_job's runtime; local pool workers get its device (:attr:`Runtime.spec`)
    once, as an initializer argument.

    "local" with one worker or one block runs here (serial), as "serial" does; "dask"
    needs ``scheduler``: a ``distributed.Client``, a scheduler address or a scheduler
    file. Anything else with ``submit``/``free_slots``/``cancel`` is used as it is.
    ``pool``: a :func:`local_pool` already started, for "local" to use.
    """
    from .executors import DaskExecutor, SerialExecutor

    check_executor(executor, scheduler)
    if not isinstance(executor, str):
        return executor, False
    if executor == "serial" or (executor == "local" and (workers <= 1 or len(todo) <= 1)):
        return SerialExecutor(), True
    if executor == "local":
        return (pool if pool is not None else local_pool(workers, rt)), True
    return DaskExecutor(scheduler), True


def check_executor(executor: str | Any, scheduler: Any = None) -> None:
    """ValueError unless ``executor`` is one :func:`run_job` can drive."""
    if isinstance(executor, str) and executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)} (or an executor object), "
                         f"got {executor!r}")
    if executor == "dask" and scheduler is None:
        raise ValueError("executor 'dask' needs scheduler= (a distributed.Client, an address or a scheduler file)")


def check_inputs_and_folders(job: JobSpec) -> None:
    """Before the device is resolved: every input readable as far as its name and the
    spec tell (:func:`avrcl.io.readers.check_input`), and every partition folder the job
    would replace empty, absent or avrcl's own (:func:`avrcl.partition.check_replaceable`).
    A job that cannot run for these reasons says so first, on any machine."""
    for spec in job.input_specs():
        check_input(spec)
    for level in range(len(job.grid.levels) + 1):
        check_replaceable(partition_dir(job, level))


def run_job(job: JobSpec, executor: str | Any = "local", workers: int | None = None,
            progress: Progress | None = None, device: str | None = None, *,
            force: bool = False, keep_parts: bool = True, scheduler: Any = None) -> JobReport:
    """Partition, voxelize every pending block, commit; resumable and idempotent.

    The paths are checked first (:func:`avrcl.jobs.paths.check_job_paths`, :func:`check_output`):
    an existing store made with other settings is replaced only with ``force``. The
    partition folders (``job.workdir``, about as large as the inputs) are removed once
    the store is complete when ``keep_parts`` is False (``avrcl preprocess`` without
    ``--keep-parts``); after a failure they stay, so a rerun resumes without reading
    the inputs again.

    ``executor``: "local" (a pool of ``workers`` processes; in this process for one
    worker or one block), "serial" (in this process), "dask" (on the cluster of
    ``scheduler``: a ``distributed.Client``, left open, or a scheduler address or
    file), or an :mod:`avrcl.jobs.executors` object. Every one is driven by
    :class:`avrcl.jobs.driver.Driver`, and the store is the same bytes whichever ran it.

    ``device``: an OpenCL device spec (``avrcl --device``), resolved here once into the
    :class:`avrcl.ocl.Runtime` the partition, the warm-up and the blocks of this process
    and of its pool's workers use (Dask workers resolve the spec themselves; a
    coordinator without such a device then partitions on the host, the same bytes).
    """
    from ..core.errors import OpenCLUnavailable
    from ..ocl import get_runtime
    from .driver import Driver, Finished
    from .paths import check_job_paths

    if getattr(job, "target_psnr", None) is not None:
        raise SceneError(f"{job.name}: target_psnr {job.target_psnr:g} dB asks for settings chosen by a pilot, "
                         "which this front door does not run; use avrcl preprocess --target-psnr or "
                         "avrcl.preprocess(target_psnr=...), or give the settings instead")
    check_executor(executor, scheduler)
    check_job_paths(job)
    check_output(job, force)
    check_inputs_and_folders(job)
    remote = executor == "dask" or getattr(executor, "name", "") == "dask"
    try:
        rt: Runtime | None = get_runtime(device)
    except OpenCLUnavailable:
        if not remote:
            raise
        rt = None
    workers = workers or job.resources.workers
    # A local pool's workers start (imports, device) while this process partitions; a
    # job that turns out to need one worker or none closes it unused.
    pool = local_pool(workers, rt) if executor == "local" and workers > 1 else None
    # Blocks on this host: their kernels are made while the partition runs (EarlyWarm).
    early = EarlyWarm(job.scene, rt, pool, warm_worker) if rt is not None and executor in ("local", "serial") else None
    ex, own = None, False
    try:
        if pool is not None:
            pool.start()
        t0 = time.perf_counter()
        part = partition_job(job, progress, rt, on_grid=early)
        t1 = time.perf_counter()
        if early is not None:
            early.join()  # before the pool is used or closed
        prepare_store(job, part, force=force)
        todo = pending_tasks(job)
        total = len(part.tasks)
        done = total - len(todo)
        emit = progress or (lambda _: None)
        emit({"stage": "voxelizing", "blocks_done": done, "blocks_total": total})
        ex, own = make_executor(executor, todo, workers, rt, scheduler, pool) if todo else (None, False)
    finally:
        if pool is not None and ex is not pool:
            pool.close()
    try:
        if todo:
            remote = getattr(ex, "name", "") == "dask"
            if remote:  # each worker, not this process, builds the kernels it launches
                from concurrent.futures import wait

                wait(ex.warm_up(_warm_remote, job, todo, device))
            else:
                assert rt is not None
                warm_kernels(job, todo, rt)
                # With the voxelizer's builds, before the blocks: a first render of the
                # store finds its kernels built (its header is written; no block is needed).
                warm_render_kernels(job, rt)
                if early is not None and ex is pool:
                    early.wait_workers()
            emit({"stage": "voxelizing", "blocks_done": done, "blocks_total": total})  # compiled: the work starts
            here = {"serial": _run_here, "dask": _run_remote}.get(getattr(ex, "name", ""))

            def call(t: tuple[int, BlockKey]) -> tuple[Any, tuple[Any, ...]]:
                lv, k = t
                if here is None:  # a pool's worker: _run_task takes one tuple
                    return _run_task, ((job, lv, k),)
                return here, (job, lv, k, device if here is _run_remote else rt)

            def finished(_: Finished[tuple[int, BlockKey]]) -> None:
                nonlocal done
                done += 1
                emit({"stage": "voxelizing", "blocks_done": done, "blocks_total": total})

            driver: Driver[tuple[int, BlockKey]] = Driver(
                ex, lambda fin: commit_blocks(job, [r for f in fin for r in f.records]))
            # blocks in this process: its BLAS on one thread while they run, as a worker's
            # (one_blas_thread), then as it was
            with _blas_limited() if here is _run_here else contextlib.nullcontext():
                driver.run(todo, call, on_finished=finished)
    finally:
        if own and ex is not None:
            ex.close()
    t2 = time.perf_counter()
    if not keep_parts:
        remove_parts(job)
    return JobReport(total, part.n_segments, t1 - t0, t2 - t1, part.report)
