"""Kernels made before the blocks that launch them: a voxelizer built and run once on one
short segment (:func:`warm_voxelizer`), and the same while the partition still runs
(:class:`EarlyWarm`). :func:`avrcl.jobs.pipeline.warm_kernels` is the warm-up after the
partition, which the service calls too."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Any

from ..core.grid import Grid
from ..ocl import Runtime
from ..voxelize.voxelizer import voxelizer_for

log = logging.getLogger("avrcl.jobs.pipeline")  # the pipeline's messages, as before the split


def warm_voxelizer(scene: Any, grid: Grid, rt: Runtime) -> None:
    """Build the process's voxelizer for ``scene`` on ``grid`` (:func:`voxelizer_for`) and
    voxelize one short segment with it (PoCL compiles each kernel at its first launch)."""
    from ..core.segments import make_segments

    vox = voxelizer_for(scene, grid, rt)
    seg = make_segments([grid.lo + 0.25 * grid.h], [grid.lo + 0.5 * grid.h], 0.01 * grid.h)
    with vox.lock:
        vox.coefficients(seg, (0, 0, 0))


class EarlyWarm:
    """The voxelizer's kernels made while the partition's main pass runs: ``partition_job``'s
    ``on_grid`` hook, called with level 0's grid once it is known (after the bounds pass,
    and after the partition's own block-test kernel is made: builds take one lock). On a
    thread, this process's voxelizer first (it fills the kernel caches, compiling on a cold
    one), then ``worker_task(scene, grid)`` on each free slot of ``pool``
    (:func:`avrcl.jobs.pipeline.warm_worker`), whose workers then load their
    kernels before their first block (they read the caches this process filled, so they
    never compile at once with it). :func:`avrcl.jobs.pipeline.warm_kernels` after the partition then finds
    everything built. A failure here is left to it, which reports it.
    """

    def __init__(self, scene: Any, rt: Runtime, pool: Any = None,
                 worker_task: Callable[[Any, Grid], None] | None = None) -> None:
        self.scene, self.rt, self.pool, self.worker_task = scene, rt, pool, worker_task
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._tasks: list[Any] = []
        self._closed = False

    def __call__(self, grid: Grid) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, args=(grid,), name="avrcl-early-warm", daemon=True)
            self._thread.start()

    def _run(self, grid: Grid) -> None:
        from .executors import warm_each_slot

        try:
            warm_voxelizer(self.scene, grid, self.rt)
        except Exception as exc:  # noqa: BLE001
            log.debug("early kernel warm-up failed (%s); warm_kernels reports it", exc)
            return
        with self._lock:
            if self.pool is not None and self.worker_task is not None and not self._closed:
                self._tasks = warm_each_slot(self.pool, self.worker_task, self.scene, grid)

    def join(self) -> None:
        """Wait for this process's warm-up; no worker task is started after this."""
        if self._thread is not None:
            self._thread.join()
        with self._lock:
            self._closed = True

    def wait_workers(self) -> None:
        """Wait for the workers' warm-ups (their slots are free again after it); a failed
        one is left to the worker's first block, which reports it with the block's name."""
        self.join()
        for fut in self._tasks:
            with contextlib.suppress(Exception):
                fut.result()
