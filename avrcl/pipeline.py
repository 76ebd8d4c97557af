"""The preprocessing pipeline as plain functions over files: what every executor runs.

``partition_job`` -> ``prepare_store`` -> ``voxelize_block`` (per block, any process)
-> ``commit_blocks`` (the single manifest writer). ``run_job`` strings them together
for ``avrcl preprocess``, driving the blocks with :class:`avrcl.driver.Driver` on an
:mod:`avrcl.executors` executor (here, a local pool or Dask); the service schedules
the same functions through the same driver and executors.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from .grid import BlockKey, Grid
from .jobfile import JobSpec
from .ocl import Runtime
from .partition import open_partition, partition
from .scene import Scene, features
from .store import StoreWriter, pack_coefficients, write_block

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


def level_resolutions(job: JobSpec) -> tuple[int, ...]:
    """Voxels along the longest axis per level: level 0 first, then ``grid.levels``."""
    return (job.grid.resolution, *job.grid.levels)


def inputs_unchanged(man: Any, job: JobSpec) -> bool:
    """A finished partition is reused only for the very same input bytes."""
    from .io import checksums

    if [os.path.abspath(i.path) for i in job.inputs] != [d["path"] for d in man.inputs]:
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
                     rt: Runtime | None = None) -> Any:
    from .errors import StoreError

    out = partition_dir(job, level)
    if (out / "manifest.json").exists():
        try:
            man = open_partition(out)
            if inputs_unchanged(man, job) and (not isinstance(grid_arg, Grid) or man.grid == grid_arg):
                log.info("reusing partition in %s", out)
                return man
        except StoreError as exc:
            log.warning("not reusing partition in %s: %s", out, exc)
    specs = job.input_specs()

    def relay(stage: str, done: int, total: int | None) -> None:
        if progress is not None:
            progress({"stage": "bounds" if stage == "bounds" else "partitioning", "level": level,
                      "segments_done": done, "segments_total": total})

    return partition(specs, out, grid_arg, job.grid.block_size, job.resources.memory_cap,
                     job.resources.max_open_files, skip_invalid=job.resources.skip_invalid,
                     progress=relay, overwrite=True, rt=rt)


def partition_job(job: JobSpec, progress: Progress | None = None, rt: Runtime | None = None) -> PartitionInfo:
    """Partition the job's inputs into block files, one partition per level.

    A finished partition of the same input bytes is reused, so resuming a job does
    not read its inputs again. Extra levels share level 0's bounds. ``rt``: the OpenCL
    runtime of the block test (``partition(binning="auto")``), the one voxelizing
    uses; None bins on the host.
    """
    grid_arg: Grid | int = job.grid.resolution
    if job.grid.bounds is not None:
        grid_arg = Grid.from_bounds(job.grid.bounds[0], job.grid.bounds[1], job.grid.resolution,
                                    job.grid.block_size)
    man0 = _partition_level(job, 0, grid_arg, progress, rt)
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


#: Voxel edges the float32 kernels compute with: 1/(1.5 h^2) and 2 r l stay normal floats.
H_RANGE = (1e-15, 1e15)


def check_grid(grid: Grid) -> None:
    """Refuse grids whose voxel edge the float32 kernels cannot represent (no silent zeros)."""
    from .errors import SceneError

    if not H_RANGE[0] <= grid.h <= H_RANGE[1]:
        raise SceneError(f"voxel edge h = {grid.h:.3g} world units is outside {H_RANGE[0]:g}..{H_RANGE[1]:g}, "
                         "where the float32 kernels overflow or underflow; rescale the coordinates "
                         "(or give --bounds of a sensible size)")


def prepare_store(job: JobSpec, part: PartitionInfo, force: bool = False) -> None:
    """Create the store skeleton, or reuse the one there when it was made with the same
    settings and inputs (a re-run resumes: its blocks stay).

    An existing store made otherwise is refused with the differences named, unless
    ``force``, which replaces it (an avrcl store only: see :func:`avrcl.store.remove_store`);
    a folder that is no avrcl store is never touched. Temporaries of killed writers are
    removed.
    """
    from .errors import StoreError
    from .store import remove_store, store_header

    for grid in part.grids or (part.grid,):
        check_grid(grid)

    path = Path(job.output)
    grids = [g.to_dict() for g in (part.grids or (part.grid,))]
    header = store_header(grids, list(job.scene.line_types), list(channel_names(job.scene)),
                          job.scene.sh.order, job.scene.precision, scene_to_dict(job.scene))
    inputs = part.inputs
    if _occupied(path):
        writer = _own_store(path)
        diff = store_differences(writer.header, header, inputs)
        if not diff:
            writer.clean_temporaries()
            return
        if not force:
            raise StoreError(rerun_message(path, diff))
        log.warning("replacing %s (--force): %s", path, rerun_message(path, diff))
        remove_store(path)
    StoreWriter.create(
        path,
        grids_per_level=grids,
        types=list(job.scene.line_types),
        channels=list(channel_names(job.scene)),
        sh_order=job.scene.sh.order,
        precision=job.scene.precision,
        scene_dict=scene_to_dict(job.scene),
        raw_segment_bytes=int(part.n_segments) * 32,
        inputs=inputs or None,
        expected_blocks=part.files,
    )


def _own_store(path: Path) -> StoreWriter:
    """The avrcl store at ``path``, or StoreError refusing to write into what is none."""
    from .errors import StoreError

    try:
        return StoreWriter.open(path)
    except StoreError as exc:
        raise StoreError(f"{path}: refusing to write the store there: {exc}. avrcl writes only into "
                         "an empty folder or a store it wrote; choose another output") from None


def _occupied(path: Path) -> bool:
    """Anything at ``path`` but nothing, an empty folder or a lone lock file (a create
    killed before its manifest)."""
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        return True
    if not path.exists():
        return False
    with os.scandir(path) as it:
        return any(e.name != "manifest.lock" for e in it)


def store_differences(old: dict[str, Any], new: dict[str, Any],
                      inputs: tuple[dict[str, Any], ...] | None = None, *,
                      bounds: bool = True) -> list[tuple[str, str, str]]:
    """How an existing store's manifest ``old`` differs from the header ``new`` a job
    would write (and its ``inputs``): ``(what, old, new)`` in words, empty when the same.
    Inputs are compared only where both sides recorded them (stores before they were)."""
    out: list[tuple[str, str, str]] = []

    def grid_words(levels: list[dict[str, Any]]) -> tuple[str, str, str]:
        g = [lv["grid"] for lv in levels]
        res = ", ".join(str(max(x["shape"])) for x in g)
        return (f"resolution {res}", f"block size {g[0]['block_size']}",
                f"bounds {g[0]['bounds']}" if bounds else "")

    for a, b in zip(grid_words(old["levels"]), grid_words(new["levels"]), strict=True):
        if a != b:
            out.append((a.rsplit(" ", 1)[0], a, b))
    if old.get("sh", {}).get("order") != new["sh"]["order"]:
        out.append(("order", f"order {old.get('sh', {}).get('order')}", f"order {new['sh']['order']}"))
    for key in ("types", "channels", "precision"):
        if old.get(key) != new[key]:
            out.append((key, f"{key} {old.get(key)}", f"{key} {new[key]}"))
    so, sn = old.get("scene") or {}, new["scene"]
    for key in sorted(set(so) | set(sn)):
        if so.get(key) == sn.get(key):
            continue
        if isinstance(sn.get(key), dict):  # sh settings: name the fields
            for k in sorted(set(so.get(key) or {}) | set(sn[key])):
                va, vb = (so.get(key) or {}).get(k), sn[key].get(k)
                if va != vb and not (key == "sh" and k == "order"):
                    out.append((f"{key}.{k}", f"{key}.{k} {va}", f"{key}.{k} {vb}"))
        elif key in ("lights", "materials"):
            out.append((key, f"{key} {_brief(so.get(key))}", f"{key} {_brief(sn.get(key))}"))
        elif key != "line_types":  # named as "types" above
            out.append((key, f"{key} {so.get(key)}", f"{key} {sn.get(key)}"))
    if inputs and old.get("inputs"):
        if [dict(d) for d in old["inputs"]] != [dict(d) for d in inputs]:
            same = [(d.get("bytes"), d.get("radius")) for d in old["inputs"]] == \
                [(d.get("bytes"), d.get("radius")) for d in inputs]
            out.append(("inputs", _inputs_words(old["inputs"]),
                        "inputs of the same sizes with other contents" if same else _inputs_words(list(inputs))))
    if not out and bounds:  # anything the words above miss still counts
        keys = sorted(k for k in new if old.get(k) != new[k])
        if keys:
            out.append(("description", f"another {', '.join(keys)}", f"its own {', '.join(keys)}"))
    return out


def _brief(items: Any) -> str:
    """Lights or materials in a few words: each one's fields, numbers short."""
    import json

    def short(v: Any) -> Any:
        if isinstance(v, float):
            return float(f"{v:.3g}")
        if isinstance(v, list | tuple):
            return [short(x) for x in v]
        return v

    text = " | ".join(" ".join(f"{k} {json.dumps(short(v))}" for k, v in d.items()) if isinstance(d, dict)
                     else str(d) for d in items or [])
    return f"[{text[:200]}{'...' if len(text) > 200 else ''}]"


def rerun_message(path: Path, diff: list[tuple[str, str, str]]) -> str:
    """'s.avr was made with resolution 64, order 6; this job asks resolution 128, order 2; ...'"""
    return (f"{path} was made with {', '.join(d[1] for d in diff)}; this job asks "
            f"{', '.join(d[2] for d in diff)}; use --force to replace it (or choose another output)")


def check_output(job: JobSpec, force: bool = False) -> None:
    """Before any work: refuse an output that is not an avrcl store (never replaced) or,
    without ``force``, a store made with other settings than this job's, as far as
    they are known before partitioning (the grid's bounds and the inputs' digests are
    compared again by :func:`prepare_store`)."""
    from .errors import AvrclError, StoreError
    from .store import foreign_store_content, store_header

    path = Path(job.output)
    if not _occupied(path):
        return
    old = _own_store(path).header
    if force:
        why = foreign_store_content(path)
        if why is not None:  # remove_store would refuse: say so before the work
            raise StoreError(f"{path}: --force replaces only what avrcl wrote, and {why}; "
                             "move it away or choose another output")
        return
    # The grid as far as the job fixes it: the old bounds stand in where the data decide.
    lv = old["levels"]
    bounds = job.grid.bounds or (tuple(lv[0]["grid"]["bounds"][0]), tuple(lv[0]["grid"]["bounds"][1]))
    try:
        grids = [Grid.from_bounds(bounds[0], bounds[1], r, job.grid.block_size).to_dict()
                 for r in level_resolutions(job)]
    except AvrclError:  # an odd old box: leave the grid to prepare_store
        return
    header = store_header(grids, list(job.scene.line_types), list(channel_names(job.scene)),
                          job.scene.sh.order, job.scene.precision, scene_to_dict(job.scene))
    diff = store_differences(old, header, None, bounds=job.grid.bounds is not None)
    was = [(d.get("bytes"), d.get("radius")) for d in old.get("inputs") or []]
    now = [(_size(i.path), i.radius) for i in job.inputs]
    if was and was != now:
        diff.append(("inputs", _inputs_words(old["inputs"]), _inputs_words(
            [{"path": i.path, "bytes": n, "radius": r} for i, (n, r) in zip(job.inputs, now, strict=True)])))
    if diff:
        raise StoreError(rerun_message(path, diff))


def _inputs_words(inputs: list[dict[str, Any]]) -> str:
    def one(d: dict[str, Any]) -> str:
        r = f", radius {d['radius']}" if d.get("radius") is not None else ""
        return f"{d['path']} ({d.get('bytes')} bytes{r})" if d.get("path") else f"{d.get('bytes')} bytes{r}"

    return "inputs: " + ", ".join(one(d) for d in inputs)


def _size(p: str) -> int | None:
    try:
        return os.path.getsize(p)
    except OSError:
        return None


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    from dataclasses import asdict

    d = asdict(scene)
    d["method_used"] = resolve_method(scene)
    return d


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
# Per-block voxelization: one Voxelizer per process, compiled once, reused per block.

#: Voxelizers made without ``passthrough`` feed the lighting kernels straight from the
#: clipper's device arrays; False restores the host round trip (the reference path).
PASSTHROUGH = True


class Voxelizer:
    """Clip, light, accumulate, project and truncate one block's segments of one type.

    Holds the compiled OpenCL programs and device buffers for a scene and grid; made
    once per worker process (see :func:`voxelizer_for`). ``passthrough``: feed the
    lighting kernels from the clipper's device arrays (default :data:`PASSTHROUGH`)
    rather than from a host copy of them (the reference path, same results).
    """

    def __init__(self, scene: Scene, grid: Grid, rt: Runtime, *,
                 passthrough: bool | None = None) -> None:
        from . import sh as shm
        from .clip import Clipper
        from .sphere import hemisphere, octahedron_samples

        self.scene = scene
        self.grid = grid
        self.passthrough = PASSTHROUGH if passthrough is None else bool(passthrough)
        # Kernels and buffers are shared state: one block at a time per Voxelizer, even
        # under an executor that runs blocks in threads.
        self.lock = threading.Lock()
        self.rt = rt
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
            fitted = len(self.even_cols) if self.even_samples else self.nc
            if fitted > len(samples):
                from .errors import SceneError

                # Fewer samples than coefficients: the fit is underdetermined and the
                # measured error runs to 60-1800 % (docs/model.md).
                raise SceneError(
                    f"SH order {order} needs {fitted} coefficients but {scene.sh.subdivisions} octahedron "
                    f"subdivisions give only {len(samples)} view samples; raise --subdivisions or lower --order")
            self.light = LightKernel(self.rt, scene, samples, grid.h, dtype=scene.kernel_dtype)
            # One GEMM in the kernel's float type per block: float32 sums over <= 8192
            # samples are ~1e-6 relative, far below the truncation tolerance.
            real = np.float64 if scene.kernel_dtype == "float64" else np.float32
            self.fit = np.ascontiguousarray(
                shm.fit_matrix(scene.sh.subdivisions, order, scene.sh.fit, even=self.even_samples), dtype=real)
            self.odd_cols = np.setdiff1d(np.arange(self.nc), self.even_cols)
            # The flat SH index of each coefficient column :meth:`coefficients` returns
            # (None: all of them, in order).
            self.coeff_cols = self.even_cols if self.even_samples else None
        else:
            from .fh_kernel import FunkHeckeKernel

            # The even orders alone (odd ones are zero under headlights): what truncation
            # and packing need, 28 of 49 columns at the default order.
            self.fh = FunkHeckeKernel(self.rt, scene, grid.h, compact=True)
            self.coeff_cols = self.fh.cols

    @property
    def ncols(self) -> int:
        """Coefficient columns :meth:`coefficients` returns (see :attr:`coeff_cols`)."""
        return self.nc if self.coeff_cols is None else len(self.coeff_cols)

    def project(self, samples: np.ndarray) -> np.ndarray:
        """SH coefficients of light samples (nvox, nch, nsamples): one GEMM.

        (nvox, nch, nc) in the flat layout, or under headlights (every channel even in
        V) only the even orders' columns, :attr:`coeff_cols` of it: spreading them into
        the full layout took 3-5x the GEMM itself at the default order
        (benchmarks/bench_projection.py), and truncation and packing need them only.
        """
        nvox = samples.shape[0]
        flat = samples.reshape(nvox * self.nch, -1)
        if self.even_samples:  # headlights: every channel even: the even orders alone
            return (flat @ self.fit).reshape(nvox, self.nch, -1)
        out = (flat @ self.fit).reshape(nvox, self.nch, self.nc)
        # Area and optical depth are even in V; on the antipodal sample set their
        # odd-order coefficients are zero up to rounding: make them exactly zero.
        # (the odd orders of one l are contiguous columns: slices, not a fancy index)
        for a, b, _ in order_runs(self.nc, even=False):
            out[:, 0, a:b] = 0
            out[:, -1, a:b] = 0
        return out

    def coefficients(self, segments: np.ndarray, key: BlockKey) -> tuple[np.ndarray, np.ndarray]:
        """Voxel ids and dense coefficients (nvox, nch, ncols) of one block's segments of
        one type; column j holds flat SH index ``coeff_cols[j]`` (all nc of them, in
        order, where ``coeff_cols`` is None)."""
        if self.passthrough:
            return self.coefficients_device(segments, key)
        sub = self.clipper.clip(segments, key)
        nvox = len(sub.voxel_ids)
        if nvox == 0:
            return sub.voxel_ids, np.zeros((0, self.nch, self.ncols))
        if self.method == "sampled":
            samples = self.light.run(sub.voxel_offsets, sub.tangents, sub.lengths, sub.radii, sub.materials)
            return sub.voxel_ids, self.project(samples)
        return sub.voxel_ids, self.fh.run(sub.voxel_offsets, sub.tangents, sub.lengths, sub.radii,
                                          sub.materials)

    def coefficients_device(self, segments: np.ndarray, key: BlockKey) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`coefficients` without the pieces' round trip through the host: the
        clipper's device arrays are packed on the device for the lighting kernel."""
        import pyopencl as cl

        dsub = self.clipper.clip_device(segments, key)
        nvox = int(dsub.voxel_ids.shape[0]) if len(dsub) else 0
        ids = np.empty(nvox, np.uint32)
        if nvox == 0:
            return ids, np.zeros((0, self.nch, self.ncols))
        # Queued before the lighting kernels (the queue is in order, so their blocking
        # read finds it done); waited for explicitly all the same before ids is used.
        ids_read = cl.enqueue_copy(self.rt.queue, ids, dsub.voxel_ids.data, is_blocking=False)
        if self.method == "sampled":
            coeffs = self.project(self.light.run_device(dsub))
        else:
            # The Funk-Hecke row mode from the segments' materials: a superset of the
            # pieces' (a segment may leave no piece), which changes nothing but zero rows
            # unless it crosses the by-material limit; a bincount of uint16 costs ~3 ns
            # per segment.
            mats = np.bincount(np.asarray(segments["material"], dtype=np.intp), minlength=self.fh.nmat)
            coeffs = self.fh.run_device(dsub, np.flatnonzero(mats))
        ids_read.wait()
        return ids, coeffs



@lru_cache(maxsize=64)
def order_runs(nc: int, even: bool) -> tuple[tuple[int, int, int], ...]:
    """``(start, stop, source)`` per even (or odd) order l of the flat SH layout
    (l*l + l + m): columns ``start:stop`` hold order l, and ``source`` is where they
    begin among the even (odd) orders' columns alone."""
    runs, src, deg = [], 0, 0
    while deg * deg < nc:
        a, b = deg * deg, min((deg + 1) ** 2, nc)
        if (deg % 2 == 0) == even:
            runs.append((a, b, src))
            src += b - a
        deg += 1
    return tuple(runs)


@lru_cache(maxsize=4)
def _voxelizer(scene: Scene, grid: Grid, rt: Runtime) -> Voxelizer:
    return Voxelizer(scene, grid, rt)


_voxelizers_lock = threading.Lock()


def voxelizer_for(scene: Scene, grid: Grid, rt: Runtime) -> Voxelizer:
    """The process's Voxelizer for (scene, grid, rt): built and compiled once per worker
    (under a lock: a thread executor would otherwise build it twice at once)."""
    with _voxelizers_lock:
        return _voxelizer(scene, grid, rt)


def forget_voxelizers() -> None:
    """Drop the process's Voxelizers (:func:`voxelizer_for`): the next block builds anew,
    for instance after a module setting such as :data:`PASSTHROUGH` changed."""
    _voxelizer.cache_clear()


def truncate_block(coeffs: np.ndarray, scene: Scene) -> np.ndarray:
    """Keep mask (nvox, nch, nc) by the scene's tolerance and cap, per voxel and channel.

    Area and optical depth are even in V, and so is colour under headlights: their
    odd orders are exactly zero (the projection and the Funk-Hecke kernel write
    none), so only the even columns are sorted: the same mask, for less of the
    largest host step of a block (docs/model.md, "Fitting and truncation").
    """
    from .sh import even_indices, n_coeffs, truncate

    tol, cap = scene.sh.tolerance, scene.sh.max_coeffs
    if coeffs.ndim != 3 or coeffs.shape[-1] != n_coeffs(scene.sh.order):
        return truncate(coeffs, tol, cap)  # not this scene's layout: no shortcut
    even = even_indices(scene.sh.order)
    if features(scene).colour_even:
        return truncate(coeffs, tol, cap, columns=even)
    mask = np.zeros(coeffs.shape, dtype=bool)
    ends = [0, coeffs.shape[1] - 1]
    mask[:, ends] = truncate(coeffs[:, ends], tol, cap, columns=even)
    mask[:, 1:-1] = truncate(coeffs[:, 1:-1], tol, cap)
    return mask


#: Segments clipped and lit at once: bounds a worker's memory whatever a block holds.
VOXELIZE_CHUNK = 1 << 20


class BlockSums:
    """Voxel ids and dense coefficients summed over chunks of one block and type.

    Exact up to rounding, since every channel is a sum over segments; the chunks are
    fixed by the block file and VOXELIZE_CHUNK, so the result (and the block file) is
    still deterministic. A block that fits one chunk is computed in one call, as
    without chunking.
    """

    def __init__(self) -> None:
        self.ids: np.ndarray | None = None
        self.total: np.ndarray | None = None

    def add(self, ids: np.ndarray, coeffs: np.ndarray) -> None:
        if self.ids is None or self.total is None:
            self.ids, self.total = ids, coeffs
            return
        union = np.union1d(self.ids, ids)
        merged = np.zeros((len(union), *self.total.shape[1:]), dtype=np.result_type(self.total, coeffs))
        merged[np.searchsorted(union, self.ids)] = self.total
        merged[np.searchsorted(union, ids)] += coeffs
        self.ids, self.total = union.astype(self.ids.dtype), merged


def voxelize_block(job: JobSpec, key: BlockKey, rt: Runtime, level: int = 0,
                   durable: bool = True) -> list[Any]:
    """Voxelize every line type of one block of ``level`` on ``rt`` and write its store files.

    Runs in any process; deterministic, so running a block twice writes the same bytes.
    Returns the store records for :func:`commit_blocks`. ``durable=False`` leaves the
    files' fsyncs to that commit, which syncs every file it records: right when the
    committing process shares this host's page cache (``run_job``'s own workers), so
    the disk works while the worker computes. Workers on other nodes keep the default.

    The block file is read in chunks of VOXELIZE_CHUNK segments into one buffer and
    each chunk's types are voxelized in turn, so a worker's memory is bounded by the
    chunk and the voxels' sums, not by the block (10^8 segments put up to ~10^7 in one
    block here).
    """

    man = open_partition(partition_dir(job, level))
    info = man.block(key)
    vox = voxelizer_for(job.scene, man.grid, rt)
    ntypes = len(job.scene.line_types)
    sums = [BlockSums() for _ in range(ntypes)]
    wanted = [t for t in range(ntypes) if info.counts_by_type.get(t, 0) > 0]
    for chunk in man.iter_block(info, VOXELIZE_CHUNK):
        types = chunk["type"]
        for t in wanted:
            mine = chunk[types == t] if len(wanted) > 1 or np.any(types != t) else chunk
            if len(mine):
                with vox.lock:
                    sums[t].add(*vox.coefficients(mine, key))
    records = []
    for t in wanted:
        ids, coeffs = sums[t].ids, sums[t].total
        if ids is None or coeffs is None:
            continue
        mask = truncate_block(coeffs, job.scene)
        offsets, lm, values = pack_coefficients(ids, coeffs, mask, vox.coeff_cols)
        records.append(write_block(job.output, level, t, key, ids, offsets, lm, values, job.scene.precision,
                                   durable=durable))
    return records


def commit_blocks(job: JobSpec, records: Iterable[Any]) -> None:
    """Record finished blocks in the store manifest (the single writer)."""

    StoreWriter.open(Path(job.output)).commit(list(records))


# ------------------------------------------------------------------------------------
# The whole job, for `avrcl preprocess`.


def worker_runtime(device: str | None) -> Runtime:
    """The runtime a service worker runs this pipeline's stages on: ``device`` (the
    service's ``[scheduler] device``) resolved once per process (:func:`get_runtime`
    keeps it)."""
    from .ocl import get_runtime

    return get_runtime(device)


#: The device a pool worker voxelizes on: the coordinator's own, as ``"P:D"`` indices
#: (:attr:`avrcl.ocl.Runtime.spec`), given once to the worker's initializer.
_worker_device: str | None = None


def _worker_init(threads: int, device: str) -> None:
    # An initializer argument, not $AVRCL_DEVICE: the coordinator's resolved device
    # travels once, explicitly, and nothing else in the worker reads it by accident.
    global _worker_device
    os.environ.setdefault("POCL_MAX_PTHREAD_COUNT", str(threads))
    _worker_device = device


def _run_task(args: tuple[JobSpec, int, BlockKey]) -> list[Any]:
    from .ocl import get_runtime

    job, level, key = args
    try:
        # get_runtime keeps one runtime per process: the worker resolves its device once.
        return voxelize_block(job, key, get_runtime(_worker_device), level, durable=False)  # the coordinator syncs at commit
    except Exception as exc:
        # Sent to the parent by pickling: pyopencl's errors do not pickle, and the
        # user would see "cannot pickle '_ErrorRecord'" instead of the build log.
        from .errors import portable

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
    try:
        return voxelize_block(job, key, worker_runtime(device), level)
    except Exception as exc:  # as in _run_task: pyopencl's errors do not pickle
        from .errors import portable

        out = portable(exc)
        if out is exc:
            raise
        raise out from exc


def _warm_remote(job: JobSpec, todo: list[tuple[int, BlockKey]], device: str | None) -> None:
    warm_kernels(job, todo, worker_runtime(device))


#: Seconds of kernel warm-up after which it is announced as compiling (cached: ~0.3 s;
#: 0: always).
WARM_NOTICE_S = 2.0


def warm_kernels(job: JobSpec, todo: Iterable[tuple[int, BlockKey]], rt: Runtime) -> None:
    """Build the voxelizers of ``todo``'s levels in this process, before any block.

    A first run compiles the kernels for seconds: here, the builds are heard by this
    process's :data:`avrcl.ocl.program.BUILD_LISTENERS` (the CLI says it is compiling),
    they are not counted in the first block's time, and pool workers, spawned later,
    load them from the cache instead of compiling them once each. One short segment
    is voxelized too: PoCL compiles each kernel for the machine at its first launch
    (most of a cold first run: 24 of 29 s here), and some programs are built at first use.
    """
    from .ocl.program import notify_build
    from .segments import make_segments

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
            grid = open_partition(partition_dir(job, level)).grid
            vox = voxelizer_for(job.scene, grid, rt)
            seg = make_segments([grid.lo + 0.25 * grid.h], [grid.lo + 0.5 * grid.h], 0.01 * grid.h)
            with vox.lock:
                vox.coefficients(seg, (0, 0, 0))
    finally:
        slow.cancel()
        if slow.is_alive():
            slow.join()
        if announced.is_set():
            notify_build("done", {**detail, "seconds": time.perf_counter() - t0, "how": "warm-up"})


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
    from .partition import remove_partition_dir

    for level in range(len(level_resolutions(job))):
        d = partition_dir(job, level)
        if (d / "manifest.json").is_file():
            remove_partition_dir(d)


#: What ``run_job(executor=...)`` accepts by name.
EXECUTORS = ("serial", "local", "dask")


def make_executor(executor: str | Any, todo: list[tuple[int, BlockKey]], workers: int, rt: Runtime | None,
                  scheduler: Any = None) -> tuple[Any, bool]:
    """The executor ``run_job`` drives, and whether it is run_job's to close.

    ``rt``: run_job's runtime; local pool workers get its device (:attr:`Runtime.spec`)
    once, as an initializer argument.

    "local" with one worker or one block runs here (serial), as "serial" does; "dask"
    needs ``scheduler``: a ``distributed.Client``, a scheduler address or a scheduler
    file. Anything else with ``submit``/``free_slots``/``cancel`` is used as it is.
    """
    from .executors import DaskExecutor, LocalExecutor, SerialExecutor

    check_executor(executor, scheduler)
    if not isinstance(executor, str):
        return executor, False
    if executor == "serial" or (executor == "local" and (workers <= 1 or len(todo) <= 1)):
        return SerialExecutor(), True
    if executor == "local":
        threads = int(os.environ.get("POCL_MAX_PTHREAD_COUNT") or 0)  # a user's setting is kept
        # cache_dir None: the workers share this process's PoCL cache, which
        # warm_kernels fills before they start.
        return LocalExecutor(workers, threads, cache_dir=None, initializer=_worker_init,
                             initargs=(threads or max(1, (os.cpu_count() or 1) // workers),
                                       None if rt is None else rt.spec)), True
    return DaskExecutor(scheduler), True


def check_executor(executor: str | Any, scheduler: Any = None) -> None:
    """ValueError unless ``executor`` is one :func:`run_job` can drive."""
    if isinstance(executor, str) and executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)} (or an executor object), "
                         f"got {executor!r}")
    if executor == "dask" and scheduler is None:
        raise ValueError("executor 'dask' needs scheduler= (a distributed.Client, an address or a scheduler file)")


def run_job(job: JobSpec, executor: str | Any = "local", workers: int | None = None,
            progress: Progress | None = None, device: str | None = None, *,
            force: bool = False, keep_parts: bool = True, scheduler: Any = None) -> JobReport:
    """Partition, voxelize every pending block, commit; resumable and idempotent.

    The paths are checked first (:func:`avrcl.paths.check_job_paths`, :func:`check_output`):
    an existing store made with other settings is replaced only with ``force``. The
    partition folders (``job.workdir``, about as large as the inputs) are removed once
    the store is complete when ``keep_parts`` is False (``avrcl preprocess`` without
    ``--keep-parts``); after a failure they stay, so a rerun resumes without reading
    the inputs again.

    ``executor``: "local" (a pool of ``workers`` processes; in this process for one
    worker or one block), "serial" (in this process), "dask" (on the cluster of
    ``scheduler``: a ``distributed.Client``, left open, or a scheduler address or
    file), or an :mod:`avrcl.executors` object. Every one is driven by
    :class:`avrcl.driver.Driver`, and the store is the same bytes whichever ran it.

    ``device``: an OpenCL device spec (``avrcl --device``), resolved here once into the
    :class:`avrcl.ocl.Runtime` the partition, the warm-up and the blocks of this process
    and of its pool's workers use (Dask workers resolve the spec themselves; a
    coordinator without such a device then partitions on the host, the same bytes).
    """
    from .driver import Driver, Finished
    from .errors import OpenCLUnavailable
    from .ocl import get_runtime
    from .paths import check_job_paths

    check_executor(executor, scheduler)
    check_job_paths(job)
    check_output(job, force)
    remote = executor == "dask" or getattr(executor, "name", "") == "dask"
    try:
        rt: Runtime | None = get_runtime(device)
    except OpenCLUnavailable:
        if not remote:
            raise
        rt = None
    t0 = time.perf_counter()
    part = partition_job(job, progress, rt)
    t1 = time.perf_counter()
    prepare_store(job, part, force=force)
    todo = pending_tasks(job)
    workers = workers or job.resources.workers
    total = len(part.tasks)
    done = total - len(todo)
    emit = progress or (lambda _: None)
    emit({"stage": "voxelizing", "blocks_done": done, "blocks_total": total})
    ex, own = make_executor(executor, todo, workers, rt, scheduler) if todo else (None, False)
    try:
        if todo:
            remote = getattr(ex, "name", "") == "dask"
            if remote:  # each worker, not this process, builds the kernels it launches
                from concurrent.futures import wait

                wait(ex.warm_up(_warm_remote, job, todo, device))
            else:
                assert rt is not None
                warm_kernels(job, todo, rt)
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
            driver.run(todo, call, on_finished=finished)
    finally:
        if own and ex is not None:
            ex.close()
    t2 = time.perf_counter()
    if not keep_parts:
        remove_parts(job)
    return JobReport(total, part.n_segments, t1 - t0, t2 - t1, part.report)
