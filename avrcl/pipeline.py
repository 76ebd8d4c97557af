"""The preprocessing pipeline as plain functions over files: what every executor runs.

``partition_job`` -> ``prepare_store`` -> ``voxelize_block`` (per block, any process)
-> ``commit_blocks`` (the single manifest writer). ``run_job`` strings them together
with a local process pool for ``avrcl preprocess``; the service schedules the same
functions on its executors.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from .grid import BlockKey, Grid
from .jobfile import JobSpec
from .scene import Scene, features

log = logging.getLogger(__name__)

Progress = Callable[[dict[str, Any]], None]

CHANNEL_NAMES_GREY = ("area", "colour_area", "optical_depth")
CHANNEL_NAMES_RGB = ("area", "colour_area_r", "colour_area_g", "colour_area_b", "optical_depth")


def channel_names(scene: Scene) -> tuple[str, ...]:
    return CHANNEL_NAMES_GREY if features(scene).channels == 1 else CHANNEL_NAMES_RGB


def resolve_method(scene: Scene) -> str:
    """"sampled" or "funk-hecke": Funk-Hecke is exact only with headlights (and ambient)."""
    f = features(scene)
    if scene.sh.method == "funk-hecke" and not f.headlight_only:
        from .errors import SceneError

        raise SceneError("the Funk-Hecke path needs headlights only (every directional light eye-fixed "
                         "along the view); use method 'sampled' or 'auto' for world-fixed lights")
    if scene.sh.method == "auto":
        return "funk-hecke" if f.headlight_only else "sampled"
    return scene.sh.method


@dataclass(frozen=True)
class PartitionInfo:
    grid: Grid
    blocks: tuple[BlockKey, ...]
    n_segments: int
    report: dict[str, Any]


def _partition_dir(job: JobSpec) -> Path:
    return Path(job.workdir)


def _inputs_unchanged(man: Any, job: JobSpec) -> bool:
    """A finished partition is reused only for the very same input bytes."""
    from .partition import _blake2b_file

    if [os.path.abspath(i.path) for i in job.inputs] != [d["path"] for d in man.inputs]:
        return False
    for spec, recorded in zip(job.inputs, man.inputs, strict=True):
        try:
            if os.path.getsize(spec.path) != recorded["bytes"]:
                return False
        except OSError:
            return False
        if _blake2b_file(spec.path)[0] != recorded["blake2b"]:
            return False
    return True


def partition_job(job: JobSpec, progress: Progress | None = None) -> PartitionInfo:
    """Partition the job's inputs into block files; a finished partition of the same
    inputs is reused, so resuming a job does not read its inputs again."""
    from .errors import StoreError
    from .partition import open_partition, partition
    from .readers import InputSpec

    out = _partition_dir(job)
    if (out / "manifest.json").exists():
        try:
            man = open_partition(out)
            if _inputs_unchanged(man, job):
                log.info("reusing partition in %s", out)
                return _info(man)
        except StoreError as exc:
            log.warning("not reusing partition in %s: %s", out, exc)
    types = job.scene.line_types
    specs = [InputSpec(i.path, line_type=types.index(i.type) if i.type in types else None, radius=i.radius)
             for i in job.inputs]
    grid_arg: Any = job.grid.resolution
    if job.grid.bounds is not None:
        grid_arg = Grid.from_bounds(job.grid.bounds[0], job.grid.bounds[1], job.grid.resolution,
                                    job.grid.block_size)

    def relay(stage: str, done: int, total: int | None) -> None:
        if progress is not None:
            progress({"stage": "bounds" if stage == "bounds" else "partitioning",
                      "segments_done": done, "segments_total": total})

    man = partition(specs, out, grid_arg, job.grid.block_size, job.resources.memory_cap,
                    job.resources.max_open_files, skip_invalid=job.resources.skip_invalid,
                    progress=relay, overwrite=True)
    return _info(man)


def _info(man: Any) -> PartitionInfo:
    report = man.report.to_dict()
    return PartitionInfo(man.grid, tuple(man.keys), int(report["segments_written"]), report)


def prepare_store(job: JobSpec, part: PartitionInfo) -> None:
    """Create the store skeleton (idempotent: an existing store with its blocks stays)."""
    from .store import StoreWriter

    path = Path(job.output)
    if (path / "manifest.json").exists():
        StoreWriter.open(path)  # validates format and version
        return
    StoreWriter.create(
        path,
        grids_per_level=[part.grid.to_dict()],
        types=list(job.scene.line_types),
        channels=list(channel_names(job.scene)),
        sh_order=job.scene.sh.order,
        precision=job.scene.precision,
        scene_dict=scene_to_dict(job.scene),
        raw_segment_bytes=int(part.n_segments) * 32,
    )


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    from dataclasses import asdict

    d = asdict(scene)
    d["method_used"] = resolve_method(scene)
    return d


def pending_blocks(job: JobSpec) -> list[BlockKey]:
    """Blocks of the partition whose store files are not yet all valid."""
    from .partition import open_partition
    from .store import StoreWriter

    man = open_partition(_partition_dir(job))
    done = StoreWriter.open(Path(job.output)).done_blocks()
    out = []
    for b in man.blocks:
        if not all((0, t, b.key) in done for t, n in b.counts_by_type.items() if n > 0):
            out.append(b.key)
    return out


# ------------------------------------------------------------------------------------
# Per-block voxelization: one Voxelizer per process, compiled once, reused per block.


class Voxelizer:
    """Clip, light, accumulate, project and truncate one block's segments of one type.

    Holds the compiled OpenCL programs and device buffers for a scene and grid; made
    once per worker process (see :func:`voxelizer_for`).
    """

    def __init__(self, scene: Scene, grid: Grid, device: str | None = None) -> None:
        from . import sh as shm
        from .clip import Clipper
        from .ocl import get_runtime
        from .sphere import hemisphere, octahedron_samples

        self.scene = scene
        self.grid = grid
        self.rt = get_runtime(device)
        self.feat = features(scene)
        self.method = resolve_method(scene)
        self.clipper = Clipper(self.rt, grid, grid.block_size)
        order = scene.sh.order
        self.nc = shm.n_coeffs(order)
        self.even_cols = shm.even_indices(order)
        self.nch = 2 + self.feat.channels
        if self.method == "sampled":
            from .light_kernel import LightKernel

            full = octahedron_samples(scene.sh.subdivisions)
            self.even_samples = self.feat.colour_even
            samples = hemisphere(full) if self.even_samples else full
            self.light = LightKernel(self.rt, scene, samples, grid.h, dtype=scene.kernel_dtype)
            self.m_even = shm.fit_matrix(scene.sh.subdivisions, order, scene.sh.fit, even=self.even_samples)
            if not self.even_samples:
                # even channels (area, optical depth) projected on even orders only:
                # odd orders of an even function vanish on an antipodal sample set.
                self.m_full = self.m_even
                self.m_even = np.ascontiguousarray(self.m_full[:, self.even_cols])
        else:
            from .fh_kernel import FunkHeckeKernel

            self.fh = FunkHeckeKernel(self.rt, scene, grid.h)

    def coefficients(self, segments: np.ndarray, key: BlockKey) -> tuple[np.ndarray, np.ndarray]:
        """Dense coefficients (nvox, nch, nc) float64 and voxel ids of one block's segments."""
        sub = self.clipper.clip(segments, key)
        nvox = len(sub.voxel_ids)
        out = np.zeros((nvox, self.nch, self.nc), dtype=np.float64)
        if nvox == 0:
            return sub.voxel_ids, out
        if self.method == "sampled":
            samples = self.light.run(sub.voxel_offsets, sub.tangents, sub.lengths, sub.radii, sub.materials)
            even = self.even_cols
            for c in (0, self.nch - 1):  # area and optical depth: even in V
                out[:, c, even] = samples[:, c, :] @ self.m_even
            if self.even_samples:  # headlights: colour is even too
                out[:, 1:-1, even] = samples[:, 1:-1, :] @ self.m_even
            else:
                out[:, 1:-1, :] = samples[:, 1:-1, :] @ self.m_full
        else:
            out[...] = self.fh.run(sub.voxel_offsets, sub.tangents, sub.lengths, sub.radii, sub.materials)
        return sub.voxel_ids, out


@lru_cache(maxsize=4)
def voxelizer_for(scene: Scene, grid: Grid, device: str | None = None) -> Voxelizer:
    """The process's Voxelizer for (scene, grid): built and compiled once per worker."""
    return Voxelizer(scene, grid, device)


def truncate_block(coeffs: np.ndarray, scene: Scene) -> np.ndarray:
    """Keep mask (nvox, nch, nc) by the scene's tolerance and cap, per voxel and channel."""
    from .sh import truncate

    return truncate(coeffs, scene.sh.tolerance, scene.sh.max_coeffs)


def voxelize_block(job: JobSpec, key: BlockKey, device: str | None = None) -> list[Any]:
    """Voxelize every line type of one block and write its store files; returns records.

    Runs in any process; deterministic, so running a block twice writes the same bytes.
    """
    from .partition import open_partition
    from .store import pack_coefficients, write_block

    man = open_partition(_partition_dir(job))
    segs = man.read_block(key)
    vox = voxelizer_for(job.scene, man.grid, device)
    records = []
    for t in range(len(job.scene.line_types)):
        mine = segs[segs["type"] == t]
        if len(mine) == 0:
            continue
        ids, coeffs = vox.coefficients(mine, key)
        mask = truncate_block(coeffs, job.scene)
        offsets, lm, values = pack_coefficients(ids, coeffs, mask)
        records.append(write_block(job.output, 0, t, key, ids, offsets, lm, values, job.scene.precision))
    return records


def commit_blocks(job: JobSpec, records: Iterable[Any]) -> None:
    """Record finished blocks in the store manifest (the single writer)."""
    from .store import StoreWriter

    StoreWriter.open(Path(job.output)).commit(list(records))


# ------------------------------------------------------------------------------------
# The whole job, for `avrcl preprocess`.


def _worker_init(threads: int, device: str | None) -> None:
    os.environ.setdefault("POCL_MAX_PTHREAD_COUNT", str(threads))
    if device:
        os.environ["AVRCL_DEVICE"] = device


def _run_block(args: tuple[JobSpec, BlockKey, str | None]) -> list[Any]:
    job, key, device = args
    return voxelize_block(job, key, device)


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


def run_job(job: JobSpec, executor: str = "local", workers: int | None = None,
            progress: Progress | None = None, device: str | None = None) -> JobReport:
    """Partition, voxelize every pending block, commit; resumable and idempotent."""
    t0 = time.perf_counter()
    part = partition_job(job, progress)
    t1 = time.perf_counter()
    prepare_store(job, part)
    todo = pending_blocks(job)
    workers = workers or job.resources.workers
    total = len(part.blocks)
    done = total - len(todo)
    emit = progress or (lambda _: None)
    emit({"stage": "voxelizing", "blocks_done": done, "blocks_total": total})
    if executor != "local":
        raise ValueError(f"run_job runs the local executor; use the service for {executor!r}")
    if workers <= 1 or len(todo) <= 1:
        for key in todo:
            commit_blocks(job, voxelize_block(job, key, device))
            done += 1
            emit({"stage": "voxelizing", "blocks_done": done, "blocks_total": total})
    else:
        import multiprocessing as mp

        threads = max(1, (os.cpu_count() or 1) // workers)
        ctx = mp.get_context("spawn")  # no fork: OpenCL runtimes are not fork-safe
        with ctx.Pool(workers, initializer=_worker_init, initargs=(threads, device)) as pool:
            for recs in pool.imap_unordered(_run_block, [(job, k, device) for k in todo]):
                commit_blocks(job, recs)
                done += 1
                emit({"stage": "voxelizing", "blocks_done": done, "blocks_total": total})
    t2 = time.perf_counter()
    return JobReport(total, part.n_segments, t1 - t0, t2 - t1, part.report)
