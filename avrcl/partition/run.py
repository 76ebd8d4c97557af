""":func:`partition`: hash, read, bin and write the inputs into block files, then the manifest."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import InputError, OpenCLUnavailable, SceneError, StoreError
from ..core.grid import Grid
from ..core.segments import SEGMENT_DTYPE
from ..io import checksums
from ..io.durable import boot_id, fsync_dir, write_atomic
from ..io.inputs import Chunk, InputSpec
from ..io.readers import TAPPED_KINDS
from ..ocl import Runtime
from .blockwriter import BlockWriter
from .chunkbin import ChunkBinner, DeviceKeys
from .device import DeviceStart
from .folders import check_replaceable, clean_stale_partials, partial_prefix, replace_dir
from .manifest import BlockInfo, PartitionManifest, PartitionReport, open_partition
from .reading import as_specs, input_chunks, input_size, scan_bounds
from .settings import (
    BINNING_MODES,
    BLOCK_DIR,
    CHUNK_BYTES_PER_SEGMENT,
    CHUNK_SEGMENTS_MAX,
    DEFAULT_MAX_OPEN_FILES,
    DEFAULT_MEMORY_CAP,
    FLUSH_SEGMENTS_MAX,
    FORMAT_NAME,
    FORMAT_VERSION,
    MANIFEST,
    POOL_BYTES_PER_COPY,
    ProgressCallback,
    log,
)


def partition(
    inputs: Sequence[InputSpec | str | os.PathLike[str]],
    out_dir: str | os.PathLike[str],
    grid_or_resolution: Grid | int,
    block_size: int = 32,
    memory_cap_bytes: int = DEFAULT_MEMORY_CAP,
    max_open_files: int = DEFAULT_MAX_OPEN_FILES,
    skip_invalid: bool = False,
    progress: ProgressCallback | None = None,
    *,
    bounds: tuple[Sequence[float], Sequence[float]] | None = None,
    flush_segments: int | None = None,
    pool_segments: int | None = None,
    overwrite: bool = False,
    fsync: bool = True,
    sync_blocks: bool | None = None,
    binning: str = "auto",
    rt: Runtime | None = None,
    on_grid: Callable[[Grid], None] | None = None,
) -> PartitionManifest:
    """Partition line files into block files under ``out_dir``; returns the manifest.

    ``grid_or_resolution``: a :class:`Grid`, or voxels along the longest axis of
    ``bounds`` (world frame, closed box; found by a first pass over the inputs when
    not given) with blocks of ``block_size``^3 voxels. Segments outside ``bounds``
    (the grid's box when a grid is given) are invalid. ``memory_cap_bytes``: the
    partitioner's working memory. ``max_open_files``: block files open at once.
    ``flush_segments``: copies a block accumulates before it is appended to its file
    (default: from the cap); ``pool_segments``: copies buffered over all blocks
    (default: half the cap's worth; a smaller value lowers memory, never raises
    it). ``fsync``: the manifest and the folders are fsynced, and so are the block files
    unless ``sync_blocks`` is False (None: as ``fsync``); unsynced block files are
    recorded with this boot's id, and a reader after a reboot checks them
    (:meth:`PartitionManifest.blocks_intact`). ``progress(stage, segments_done, total_or_None)`` is
    called per chunk, stage "bounds" or "partition". ``binning``: where the block test
    runs: "device" (the OpenCL kernel, :mod:`avrcl.partition.bin_kernel`, on ``rt``: the
    runtime the entry point resolved; an error without one), "host" (numpy), or "auto"
    (the kernel for inputs of 32 MiB or more when ``rt`` is given, else numpy, which
    also takes over if the device fails during the pass); the partition is the same either
    way, byte for byte, and so is the first error. ``on_grid(grid)`` is called once the
    grid is known (after the bounds pass, before the main pass reads), for work that
    needs only the grid to overlap the main pass; it should return at once.
    """
    if binning not in BINNING_MODES:
        raise SceneError(f"binning must be one of {', '.join(BINNING_MODES)}, got {binning!r}")
    t_start = time.perf_counter()
    specs = as_specs(inputs)
    if not specs:
        raise InputError("<no inputs>", None, "partition needs at least one input file")
    cap = int(memory_cap_bytes)
    if cap < (4 << 20):
        raise SceneError(f"memory_cap_bytes must be at least 4 MiB, got {cap}")
    # A quarter of the cap for the chunk being binned, half for the pool, the rest
    # for readers' buffers, the hashing thread, file handles and the manifest.
    chunk_segments = max(1024, min(cap // 4 // CHUNK_BYTES_PER_SEGMENT, CHUNK_SEGMENTS_MAX))
    dev = DeviceStart(binning, rt, sum(input_size(s.path) for s in specs))
    pool_capacity = max(4096, cap // 2 // POOL_BYTES_PER_COPY)
    if pool_segments is not None:
        pool_capacity = max(2, min(pool_capacity, int(pool_segments)))
    report = PartitionReport()
    hashing, taps, digests = _hash_inputs(specs)
    try:
        grid, lo, hi, taps = _grid_and_bounds(grid_or_resolution, bounds, block_size, specs, taps,
                                              chunk_segments, skip_invalid, report)
        out = _prepare_out(Path(out_dir), overwrite)
        # The kernel is made on a thread; the pass starts reading.
        dev.start(grid, lo, hi, None if on_grid is None else lambda: on_grid(grid))
    except BaseException:
        hashing.shutdown(wait=False, cancel_futures=True)
        dev.close()
        raise
    sync_blocks = fsync if sync_blocks is None else bool(sync_blocks)
    tmp = Path(tempfile.mkdtemp(prefix=partial_prefix(out), dir=out.parent))
    try:
        (tmp / BLOCK_DIR).mkdir()
        with hashing:
            fs = flush_segments if flush_segments is not None else min(max(1024, pool_capacity // 64), FLUSH_SEGMENTS_MAX)
            writer = BlockWriter(tmp, grid, max_open_files, min(fs, pool_capacity // 2), pool_capacity, sync_blocks)
            main = _MainPass(writer, dev, grid, lo, hi, chunk_segments, skip_invalid, binning, report, progress)
            blocks = main.run(specs, taps, sync_blocks)
            report.flushes, report.file_opens = writer.flushes, writer.opens
            input_info = _input_info(specs, digests)
        report.seconds = time.perf_counter() - t_start
        _write_manifest(tmp, grid, lo, hi, input_info, report, blocks, fsync, sync_blocks)
        replace_dir(tmp, out, fsync)
    except OSError as exc:  # disk full, quota, I/O error: say where, leave nothing behind
        hashing.shutdown(wait=False, cancel_futures=True)
        shutil.rmtree(tmp, ignore_errors=True)
        what = exc.strerror or str(exc)
        where = f" ({exc.filename})" if exc.filename else ""
        raise StoreError(f"partitioning into {out}: {what}{where}; nothing was written, free space and rerun") from exc
    except BaseException:
        hashing.shutdown(wait=False, cancel_futures=True)  # a no-op once it has finished
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return open_partition(out)


def _hash_inputs(
    specs: Sequence[InputSpec],
) -> tuple[_Pools, list[checksums.StreamedChecksum | None], list[Callable[[], tuple[str, int]]]]:
    """Start hashing the inputs: the pools doing it, each input's tap (None for an input
    hashed by a read of its own) and a call giving each input's (digest, bytes)."""
    # The inputs' hashes on threads (xxhash releases the GIL). A .npy input is hashed
    # from the chunks a pass reads (no second read); other formats are read once more
    # from the start, overlapping the passes.
    untapped = [s.kind not in TAPPED_KINDS for s in specs]
    hasher = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-hash")
    # One thread reads the other inputs one after another; the chunks fed by the
    # reader go to a thread of their own (submitted after them, they would wait).
    reads = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-hash-read") if any(untapped) else None
    taps: list[checksums.StreamedChecksum | None] = []
    digests: list[Callable[[], tuple[str, int]]] = []
    for s, other in zip(specs, untapped, strict=True):
        if other:
            assert reads is not None
            taps.append(None)
            digests.append(reads.submit(checksums.file_checksum, str(s.path), checksums.INPUT_KIND).result)
        else:
            taps.append(checksums.StreamedChecksum(str(s.path), checksums.INPUT_KIND, hasher))
            digests.append(taps[-1].result)
    return _Pools(hasher, reads), taps, digests


def _grid_and_bounds(
    grid_or_resolution: Grid | int,
    bounds: tuple[Sequence[float], Sequence[float]] | None,
    block_size: int,
    specs: Sequence[InputSpec],
    taps: list[checksums.StreamedChecksum | None],
    chunk_segments: int,
    skip_invalid: bool,
    report: PartitionReport,
) -> tuple[Grid, np.ndarray, np.ndarray, list[checksums.StreamedChecksum | None]]:
    """The grid and the validity bounds (world frame), with the bounds pass when they
    are not given; and the taps left for the main pass (those the bounds pass did not
    feed)."""
    if isinstance(grid_or_resolution, Grid):
        grid = grid_or_resolution
        lo, hi = (grid.lo, grid.hi) if bounds is None else (np.asarray(bounds[0], float), np.asarray(bounds[1], float))
    else:
        if bounds is None:
            # An input whose spec overrides fields is hashed in the main pass: the
            # reader writes the overrides into the bytes just read, after waiting
            # for their hash, and the bounds pass (reading and a box) cannot hide
            # that wait the way the main pass does, behind the binning.
            first = [None if s.overrides else t for s, t in zip(specs, taps, strict=True)]
            lo, hi = scan_bounds(specs, chunk_segments, skip_invalid, first)
            taps = [t if f is None else None for t, f in zip(taps, first, strict=True)]  # the rest
            report.bounds_pass = True
        else:
            lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
        grid = Grid.from_bounds(lo, hi, int(grid_or_resolution), block_size)
    if np.any(lo < grid.lo) or np.any(hi > grid.hi):
        raise SceneError(f"bounds [{lo.tolist()}, {hi.tolist()}] reach outside the grid [{grid.lo.tolist()}, {grid.hi.tolist()})")
    return grid, lo, hi, taps


def _prepare_out(out: Path, overwrite: bool) -> Path:
    """Check that ``out`` may be (re)placed, make its parent, remove this host's dead
    writers' leftovers beside it; returns ``out``."""
    if out.is_symlink() or (out.exists() and not (out.is_dir() and not any(out.iterdir()))):
        if not overwrite:
            raise StoreError(f"{out}: exists and is not empty (pass overwrite=True to replace it)")
        check_replaceable(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale_partials(out)
    return out


class _MainPass:
    """The main pass over the inputs and its two pools: one thread reads chunks (and
    makes their device keys) ahead, the caller's thread bins them, one thread appends
    the copies to the block files."""

    def __init__(self, writer: BlockWriter, dev: DeviceStart, grid: Grid, lo: np.ndarray, hi: np.ndarray,
                 chunk_segments: int, skip_invalid: bool, binning: str, report: PartitionReport,
                 progress: ProgressCallback | None) -> None:
        self.writer, self.dev, self.grid, self.lo, self.hi = writer, dev, grid, lo, hi
        self.chunk_segments, self.skip_invalid, self.binning = chunk_segments, skip_invalid, binning
        self.report, self.progress = report, progress
        self.appender = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-append")
        self.reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-read")
        self.chunks: Iterator[Chunk] | None = None
        self.binner: ChunkBinner | None = None
        self.done = 0
        # The writer appends chunk i's copies on its own thread while chunk i+1
        # is read and binned (its checksum and writev release the GIL); one
        # chunk in flight, so each of the binner's two buffers is free when
        # reused.
        self.appending: Future[None] | None = None

    def run(self, specs: Sequence[InputSpec], taps: Sequence[checksums.StreamedChecksum | None],
            fsync: bool) -> list[BlockInfo]:
        """Bin every input into the writer's block files; returns their records. On any
        failure the pools, the reading and the writer's files are closed first."""
        try:
            self.keyer = DeviceKeys(self.dev)
            for spec, tap in zip(specs, taps, strict=True):
                self._input(spec, tap, specs)
            if self.appending is not None:
                self.appending.result()
            self.binner = None
            if self.binning == "device":
                self.keyer.kernel  # noqa: B018  # raises if it could not be made, chunks or none
            self.dev.close()  # no chunk asked for the kernel (an empty input)
            self.appender.shutdown(wait=True)
            self.reader.shutdown(wait=True)
            return self.writer.close(fsync)
        except BaseException:
            self.dev.close()
            if self.chunks is not None:
                self.chunks.close()  # type: ignore[attr-defined]  # a generator: its file, its read ahead
            self.reader.shutdown(wait=True, cancel_futures=True)
            self.appender.shutdown(wait=True, cancel_futures=True)  # before its files close
            self.writer.abort()  # close the files and the sync thread
            raise

    def _input(self, spec: InputSpec, tap: checksums.StreamedChecksum | None, specs: Sequence[InputSpec]) -> None:
        """Read, bin and hand to the appender one input's chunks; count them in the report."""
        report, grid, keyer, skip_invalid = self.report, self.grid, self.keyer, self.skip_invalid
        skipped: Counter[str] = Counter()
        read0, written0 = report.segments_read, report.segments_written
        path = str(spec.path)
        read_skipped: Counter[str] = Counter()  # the reader's, on its thread
        self.chunks = input_chunks(spec, self.chunk_segments, skip_invalid, read_skipped, tap, self.reader, keyer)
        if self.binner is None:
            # Its buffers made (and faulted in) while the first chunk is read
            # and the device starts.
            reserve = min(self.chunk_segments, sum(input_size(x.path) for x in specs) // SEGMENT_DTYPE.itemsize + 1)
            self.binner = ChunkBinner(grid, self.lo, self.hi, None, reserve=reserve)
        binner = self.binner
        for chunk, keys in self.chunks:
            report.segments_read += len(chunk.segments)
            if binner.kernel is None and keyer.kernel is not None:
                binner.use(keyer.kernel)  # ready: the first chunk waited for it
                report.binning = f"device ({keyer.kernel.rt.info.describe()})"
            if isinstance(keys, OpenCLUnavailable):
                if self.binning != "auto":
                    raise keys
                if binner.kernel is not None:
                    # Both binnings give the same copies: numpy takes over.
                    log.warning("partition: the OpenCL block test failed, binning in numpy from "
                                "segment %d of %s: %s", chunk.first, path, keys)
                    binner.kernel = None
                    keyer.disable()
                    report.binning = f"host (the device failed at segment {chunk.first} of {path})"
                keys = None
            elif binner.kernel is None:
                keys = None  # made ahead before the failure: numpy bins from there on
            n_valid, recs, blocks, starts, counts = binner.bin(chunk, path, skip_invalid, skipped, keys)
            self.writer.hash_runs(recs, blocks, starts)
            if self.appending is not None:
                self.appending.result()  # a write error surfaces here
            self.appending = self.appender.submit(self.writer.add_runs, recs, blocks, starts, counts)
            report.segments_written += n_valid
            report.copies_written += len(recs)
            report.thick_segments += int(np.count_nonzero(chunk.segments["radius"] >= grid.h))
            self.done += len(chunk.segments)
            if self.progress is not None:
                self.progress("partition", self.done, None)
        skipped.update(read_skipped)
        report.per_input.append(
            {
                "path": path,
                "segments_read": report.segments_read - read0,
                "segments_written": report.segments_written - written0,
                "skipped": dict(sorted(skipped.items())),
            }
        )
        for k, v in skipped.items():
            report.skipped[k] = report.skipped.get(k, 0) + v


def _input_info(specs: Sequence[InputSpec], digests: Sequence[Callable[[], tuple[str, int]]]) -> list[dict[str, Any]]:
    """The manifest's record of each input, waiting for its hash."""
    input_info = []
    for spec, digest_of in zip(specs, digests, strict=True):
        digest, size = digest_of()
        info: dict[str, Any] = {
            "path": os.path.abspath(spec.path),
            "format": spec.kind,
            "line_type": spec.line_type,
            "radius": spec.radius,
            "material": spec.material,
            "bytes": size,
            "digest": digest,
        }
        if spec.colouring is not None:  # how its segments were coloured (docs/colour.md), ranges resolved
            info["colour"] = spec.colouring.text
        input_info.append(info)
    return input_info


def _write_manifest(tmp: Path, grid: Grid, lo: np.ndarray, hi: np.ndarray, input_info: list[dict[str, Any]],
                    report: PartitionReport, blocks: Sequence[BlockInfo], fsync: bool, sync_blocks: bool) -> None:
    """Write the partition's manifest last into the temporary folder ``tmp`` (after
    syncing its blocks folder when ``fsync``); ``sync_blocks``: whether the block files
    were fsynced, recorded with this boot's id when not."""
    manifest = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "record_dtype": SEGMENT_DTYPE.descr,
        "record_size": SEGMENT_DTYPE.itemsize,
        "byte_order": "little",
        "grid": grid.to_dict(),
        "bounds": [np.asarray(lo, float).tolist(), np.asarray(hi, float).tolist()],
        "inputs": input_info,
        "report": report.to_dict(),
        "blocks": [b.to_dict() for b in blocks],
        "created_unix": time.time(),
        "blocks_synced": bool(sync_blocks),
        "boot_id": None if sync_blocks else boot_id(),
    }
    if fsync:
        fsync_dir(tmp / BLOCK_DIR)
    write_atomic(tmp / MANIFEST, json.dumps(manifest, indent=1).encode(), durable=fsync)  # syncs tmp


class _Pools:
    """Thread pools shut down together."""

    def __init__(self, *pools: ThreadPoolExecutor | None) -> None:
        self.pools = [p for p in pools if p is not None]

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        for p in self.pools:
            p.shutdown(wait=wait, cancel_futures=cancel_futures)

    def __enter__(self) -> _Pools:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown(wait=True)
