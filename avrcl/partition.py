"""Streaming out-of-core partitioner: line files -> per-block segment files + manifest.

One pass over the inputs in chunks (a first pass for the bounds only when neither a
grid nor bounds are given). Each segment goes to every block its centreline passes
through (exact segment/box test in the block frame; a segment touching a block only
on a face or edge may go to that block too, the clipper clips it to nothing there),
decided by an OpenCL kernel (``kernels/bin.cl``, :mod:`avrcl.bin_kernel`) or in numpy,
the same either way. Each chunk's copies are sorted by block, as runs of equal keys,
into one of two reused buffers; a block's run is
appended to its file only once the block has accumulated ``flush_segments`` copies
(short runs wait in per-block buffers, written when the buffers are full: the
paper's scheme, Section 3), through an LRU of at most ``max_open_files`` open files.

Memory: the pool, the chunk and every temporary are sized from ``memory_cap_bytes``;
the cap counts the partitioner's working memory, not the interpreter and numpy.

Output (docs/partition.md): ``out_dir/manifest.json`` and ``out_dir/blocks/*.seg``,
raw little-endian ``SEGMENT_DTYPE`` records. Everything is written into a temporary
sibling directory that is renamed to ``out_dir`` only when complete, the manifest
last (temp file + fsync + rename), so a crash never leaves a partition that looks
complete.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import os
import re
import shutil
import socket
import sys
import tempfile
import threading
import time
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

# Neither imports pyopencl (that waits for get_runtime): the modules load with this one.
from .bin_kernel import BinKernel
from .errors import InputError, OpenCLUnavailable, SceneError, StoreError
from .grid import BlockKey, Grid, float32_bounds, float32_margin
from .hostmem import PAGE, huge_empty
from .io import checksums
from .io.durable import TEMPORARY_RE, fsync_dir, write_atomic
from .io.inputs import Chunk, InputSpec, Tap
from .io.readers import TAPPED_KINDS, read_ahead, read_chunks
from .io.validate import valid_mask, validate_cols
from .ocl import get_runtime
from .paths import pid_alive
from .segments import SEGMENT_DTYPE

MANIFEST = "manifest.json"
BLOCK_DIR = "blocks"
FORMAT_NAME = "avrcl-partition"
FORMAT_VERSION = 1
DEFAULT_MEMORY_CAP = 1 << 30
DEFAULT_MAX_OPEN_FILES = 256  # as a job file's resources.max_open_files

# Working bytes per input segment of a chunk while it is binned (raw record, float64
# block coordinates of both ends, integer indices, copy lists, the validated copy);
# measured peak on scattered data is about 300, so 512 leaves room.
_CHUNK_BYTES_PER_SEGMENT = 512
# Budget per buffered copy (bytes) when sizing the block buffers from the cap: a
# copy is its 32-byte record plus a share of its run's bookkeeping (counted as
# BlockWriter._RUN_OVERHEAD copies per run); generous, so the cap holds with room.
_POOL_BYTES_PER_COPY = 2 * (SEGMENT_DTYPE.itemsize + 8) + 8 + 8 + 8
# Segments per chunk at most, whatever the cap (16 MiB of records): each launch of the
# OpenCL block test costs ~0.3 ms however small, and sorting runs needs no cache-sized
# chunks (numpy binning was as fast at 2^19 as at 2^16, alternating in development). One size for both binnings,
# so that they also raise the same first error (a reader's check of a whole chunk, a
# non-native type out of range say, against a bad record before it in that chunk).
_CHUNK_SEGMENTS_MAX = 1 << 19
BINNING_MODES = ("auto", "device", "host")
# "auto" starts the OpenCL block test only for inputs of at least this many bytes: it
# costs ~0.15 s to start (importing pyopencl, the context, the program), and numpy
# bins 32 MiB in less than that.
AUTO_DEVICE_MIN_BYTES = 32 << 20
# Default copies a block gathers before an append (256 KiB): larger appends are no
# faster, and the buffers they need are memory touched for nothing.
_FLUSH_SEGMENTS_MAX = 1 << 13

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str, int, "int | None"], None]


# --------------------------------------------------------------------------- binning


def _all3(m: np.ndarray) -> np.ndarray:
    """``m.all(axis=1)`` for (n, 3) booleans; numpy's reduction over a short axis is
    some 50 times slower than three column ands."""
    return m[:, 0] & m[:, 1] & m[:, 2]


def columns(points: np.ndarray) -> np.ndarray:
    """(n, 3) points as a contiguous (3, n) float32 array.

    numpy's loops over a length-3 inner axis (or a strided field of a record array)
    run some 10 times slower than over contiguous rows; every per-chunk test works
    on this layout.
    """
    return np.ascontiguousarray(np.asarray(points, dtype=np.float32).T)


def assign_blocks(p0: np.ndarray, p1: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Every (segment, block) pair whose centreline passes through the block.

    ``p0``, ``p1`` (n, 3) world-frame ends, inside the grid (points a few ulps past
    its top face count as inside the last voxel). Returns ``(seg, block)`` int64
    arrays: segment index and flat block number (C order over ``grid.n_blocks``),
    sorted by segment and, within a segment, in order along it from ``p0``.

    Exact: a segment whose two ends lie in one block, farther than the float32
    rounding margin from its faces, goes to that block (float32 test, the fast path);
    any other is cut in float64 at every block plane it crosses, and the block of each
    piece is the block of the piece's midpoint. Pieces of zero length (the segment
    crosses an edge or corner exactly) may add a block that the segment only
    touches; that is conservative.
    """
    return assign_blocks_cols(columns(p0), columns(p1), grid)


def assign_blocks_cols(c0: np.ndarray, c1: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """:func:`assign_blocks` on (3, n) float32 columns (see :func:`columns`)."""
    n = c0.shape[1]
    if n == 0:
        z = np.zeros(0, np.int64)
        return z, z
    binner = _Binner(grid)
    if not binner.fast:
        return assign_blocks_exact(c0.T, c1.T, grid)
    ok, flat = binner.fast_test((c0[0], c0[1], c0[2]), (c1[0], c1[1], c1[2]), n, in_grid=True)
    if ok.all():
        return np.arange(n, dtype=np.int64), flat.astype(np.int64)
    fast_idx = np.flatnonzero(ok)
    fast_bid = flat[fast_idx].astype(np.int64)
    slow = np.flatnonzero(~ok)
    seg_s, bid_s = assign_blocks_exact(c0[:, slow].T, c1[:, slow].T, grid)
    seg = np.concatenate([fast_idx, slow[seg_s]])
    bid = np.concatenate([fast_bid, bid_s])
    # Two sorted runs: the stable sort (timsort for int64) merges them in linear time.
    order = np.argsort(seg, kind="stable")
    return seg[order], bid[order]


class _Binner:
    """The float32 fast test of :func:`assign_blocks` for one grid, with reused scratch.

    Per axis, ``A = min(x0, x1) * inv - (lo * inv + e)`` and ``B = max(x0, x1) * inv -
    (lo * inv - e)`` in float32 (block frame, shifted by the margin ``e``); when
    ``floor(A) == floor(B)`` on every axis the whole segment lies in block ``floor(A)``
    more than the rounding error away from its faces (``e`` is twice
    :func:`avrcl.grid.float32_margin`, which bounds that error), so no float64 work is needed.
    """

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        nb = grid.n_blocks
        self.n_blocks = int(np.prod(nb))
        eps = float32_margin(grid)
        # The flat block number is computed in float32: exact below 2**24 blocks.
        self.fast = eps is not None and self.n_blocks < 1 << 24
        self.key_dtype = np.dtype(np.uint16 if self.n_blocks <= 1 << 16 else np.int64)
        self._n = -1
        if self.fast:
            assert eps is not None
            inv = np.float32(1.0 / grid.block_edge)
            base = np.asarray(grid.lo, dtype=np.float64) * float(inv)
            self.inv = inv
            self.c_lo = (base + 2.0 * eps).astype(np.float32)
            self.c_hi = (base - 2.0 * eps).astype(np.float32)
            self.w = (np.float32(nb[1] * nb[2]), np.float32(nb[2]))
            self.nb32 = np.asarray(nb, dtype=np.float32)

    def _scratch(self, n: int) -> None:
        if n > self._n:  # grown rarely: chunks have one size but the last
            self._a = np.empty(n, np.float32)
            self._b = np.empty(n, np.float32)
            self._t = np.empty(n, np.float32)
            self._d = np.empty(n, np.float32)
            self._flat = np.empty(n, np.float32)
            self._eq = np.empty(n, bool)
            self._ok = np.empty(n, bool)
            self._n = n

    def fast_test(
        self,
        x0: Sequence[np.ndarray],
        x1: Sequence[np.ndarray],
        n: int,
        bounds32: tuple[np.ndarray, np.ndarray] | None = None,
        in_grid: bool = False,
    ) -> tuple[np.ndarray, np.ndarray] | tuple[np.ndarray, np.ndarray, bool]:
        """``(ok, flat)`` for ends given per axis (1-D float32, strided views are fine):
        ``ok[i]``: segment ``i`` lies in block ``flat[i]`` (float32; garbage where not
        ok). Both arrays are scratch, overwritten by the next call.

        With ``bounds32 = (lo, hi)`` (float32, exact for these float32 ends: see
        :func:`avrcl.grid.float32_bounds`) also returns whether every segment surely passes
        validation (finite, inside ``[lo, hi]``, non-zero length, radius not tested
        here); False only means "run the exact validation". ``in_grid``: also require
        the block inside the grid (not needed for ends checked against bounds inside
        the grid: the margin keeps them off the top face).
        """
        self._scratch(n)
        a, b, t, d = self._a[:n], self._b[:n], self._t[:n], self._d[:n]
        flat, eq, ok = self._flat[:n], self._eq[:n], self._ok[:n]
        good = True
        with np.errstate(invalid="ignore", over="ignore"):
            for k in range(3):
                np.minimum(x0[k], x1[k], out=a)
                np.maximum(x0[k], x1[k], out=b)
                if bounds32 is not None:
                    # min/max propagate NaN, and NaN fails every comparison.
                    good = good and bool(a.min() >= bounds32[0][k]) and bool(b.max() <= bounds32[1][k])
                    # Extents summed in t: some axis differs <=> the sum is > 0
                    # (x - y == 0 only for x == y in IEEE arithmetic).
                    if k == 0:
                        np.subtract(b, a, out=t)
                    else:
                        np.subtract(b, a, out=d)
                        t += d
                        if k == 2:
                            good = good and bool(t.min() > 0)
                a *= self.inv
                a -= self.c_lo[k]
                np.floor(a, out=a)
                b *= self.inv
                b -= self.c_hi[k]
                np.floor(b, out=b)
                if k == 0:
                    np.equal(a, b, out=ok)
                    if in_grid:
                        ok &= a >= 0
                        ok &= b < self.nb32[0]
                    np.multiply(a, self.w[0], out=flat)
                else:
                    np.equal(a, b, out=eq)
                    ok &= eq
                    if in_grid:
                        ok &= a >= 0
                        ok &= b < self.nb32[k]
                    if k == 1:
                        a *= self.w[1]
                    flat += a
        if bounds32 is None:
            return ok, flat
        return ok, flat, good


def assign_blocks_exact(p0: np.ndarray, p1: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """The float64 path of :func:`assign_blocks` (same contract)."""
    n = len(p0)
    nb = np.asarray(grid.n_blocks, dtype=np.int64)
    if n == 0:
        z = np.zeros(0, np.int64)
        return z, z
    lo = grid.lo
    e = grid.block_edge
    q0 = (np.asarray(p0, dtype=np.float64) - lo) / e
    q1 = (np.asarray(p1, dtype=np.float64) - lo) / e
    b0 = np.floor(q0).astype(np.int64)
    b1 = np.floor(q1).astype(np.int64)
    for b in (b0, b1):  # np.clip is slow on small arrays; maximum/minimum are not
        np.maximum(b, 0, out=b)
        np.minimum(b, nb - 1, out=b)
    same = _all3(b0 == b1)
    if same.all():
        return np.arange(n, dtype=np.int64), np.ravel_multi_index(b0.T, grid.n_blocks)
    c_all = np.flatnonzero(~same)
    ncross_all = np.abs(b1[c_all] - b0[c_all])  # block planes crossed per axis
    # The common case: one face crossed, so the two end blocks are the whole answer.
    one = ncross_all.sum(axis=1) == 1
    c1x = c_all[one]
    one_seg = np.repeat(c1x, 2)
    one_bid = np.stack([np.ravel_multi_index(b0[c1x].T, grid.n_blocks), np.ravel_multi_index(b1[c1x].T, grid.n_blocks)], 1).reshape(-1)
    c = c_all[~one]
    ncross = ncross_all[~one]
    qc0, qc1 = q0[c], q1[c]
    lo_b = np.minimum(b0[c], b1[c])
    seg_parts = [np.arange(len(c), dtype=np.int64)]
    t_parts = [np.zeros(len(c))]
    d = qc1 - qc0
    for a in range(3):
        na = ncross[:, a]
        tot = int(na.sum())
        if tot == 0:
            continue
        rep = np.repeat(np.arange(len(c), dtype=np.int64), na)
        start = np.cumsum(na) - na
        plane = lo_b[rep, a] + 1 + (np.arange(tot, dtype=np.int64) - start[rep])
        seg_parts.append(rep)
        t_parts.append((plane - qc0[rep, a]) / d[rep, a])
    seg_c = np.concatenate(seg_parts)
    t = np.clip(np.concatenate(t_parts), 0.0, 1.0)
    order = np.lexsort((t, seg_c))
    seg_c, t = seg_c[order], t[order]
    t_end = np.empty_like(t)
    t_end[:-1] = t[1:]
    last = np.ones(len(t), dtype=bool)
    last[:-1] = seg_c[1:] != seg_c[:-1]
    t_end[last] = 1.0
    tm = 0.5 * (t + t_end)
    pm = qc0[seg_c] + tm[:, None] * d[seg_c]
    bm = np.floor(pm).astype(np.int64)
    np.maximum(bm, 0, out=bm)
    np.minimum(bm, nb - 1, out=bm)
    bid_c = np.ravel_multi_index(bm.T, grid.n_blocks)
    # A segment never re-enters a block (both are convex): drop repeats in a row.
    keep = np.ones(len(bid_c), dtype=bool)
    keep[1:] = (bid_c[1:] != bid_c[:-1]) | (seg_c[1:] != seg_c[:-1])
    seg_c, bid_c = c[seg_c[keep]], bid_c[keep]
    s_idx = np.flatnonzero(same)
    seg = np.concatenate([s_idx, one_seg, seg_c])
    bid = np.concatenate([np.ravel_multi_index(b0[s_idx].T, grid.n_blocks), one_bid, bid_c])
    order = np.argsort(seg, kind="stable")
    return seg[order], bid[order]


# --------------------------------------------------------------------------- manifest


@dataclass(frozen=True)
class BlockInfo:
    """One block file: its key (block index triple), counts and integrity data."""

    key: BlockKey
    file: str  # relative to the partition directory
    segments: int  # records in the file
    counts_by_type: dict[int, int]
    nbytes: int
    checksum: str  # "xxh3:" + 16 hex digits (see avrcl.io.checksums for older kinds)

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": list(self.key),
            "file": self.file,
            "segments": self.segments,
            "counts_by_type": {str(k): v for k, v in sorted(self.counts_by_type.items())},
            "bytes": self.nbytes,
            "checksum": self.checksum,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BlockInfo:
        key = tuple(int(x) for x in d["key"])
        if len(key) != 3 or str(d["file"]) != block_filename(key):  # type: ignore[arg-type]
            # The manifest cannot point a reader outside the partition.
            raise ValueError(f"block {list(key)}: file {str(d['file'])[:200]!r} is not its own "
                             f"{BLOCK_DIR}/b_X_Y_Z.seg")
        return cls(
            key,  # type: ignore[arg-type]
            str(d["file"]),
            int(d["segments"]),
            {int(k): int(v) for k, v in d["counts_by_type"].items()},
            int(d["bytes"]),
            str(d["checksum"] if "checksum" in d else d["blake2b"]),  # "blake2b": older partitions
        )


@dataclass
class PartitionReport:
    """What the pass did. ``segments_read``: segments the readers decoded (valid or
    not); ``segments_written``: those that passed validation (each once);
    ``copies_written``: records written over all blocks (>= segments_written, a
    segment crossing k blocks counts k times). ``skipped``: per reason (see
    ``avrcl.io.inputs.REASONS``), in segments, except ``truncated_lines`` (lines).
    ``segments_read == segments_written + skipped`` of the record-level reasons.
    """

    segments_read: int = 0
    segments_written: int = 0
    copies_written: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    per_input: list[dict[str, Any]] = field(default_factory=list)
    flushes: int = 0  # appends to block files
    file_opens: int = 0  # opens of block files (LRU misses)
    seconds: float = 0.0
    bounds_pass: bool = False
    # segments whose radius is at least the voxel edge h: AVR assumes r < h (paper Sec. 4.1);
    # their opacity per voxel saturates (docs/model.md), so the pipeline warns about them
    thick_segments: int = 0
    binning: str = "host"  # where the block test ran: "host" or "device (<the device>)"

    def to_dict(self) -> dict[str, Any]:
        return {
            "binning": self.binning,
            "thick_segments": self.thick_segments,
            "segments_read": self.segments_read,
            "segments_written": self.segments_written,
            "copies_written": self.copies_written,
            "skipped": dict(sorted(self.skipped.items())),
            "per_input": self.per_input,
            "flushes": self.flushes,
            "file_opens": self.file_opens,
            "seconds": self.seconds,
            "bounds_pass": self.bounds_pass,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PartitionReport:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


@dataclass
class PartitionManifest:
    """A finished partition: its grid, blocks and report, read from ``manifest.json``."""

    root: Path
    grid: Grid
    blocks: list[BlockInfo]
    inputs: list[dict[str, Any]]
    report: PartitionReport
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]

    def __post_init__(self) -> None:
        self._by_key = {b.key: b for b in self.blocks}

    @property
    def keys(self) -> list[BlockKey]:
        return [b.key for b in self.blocks]

    def block(self, key: BlockKey | BlockInfo) -> BlockInfo:
        k = key.key if isinstance(key, BlockInfo) else tuple(int(x) for x in key)
        try:
            return self._by_key[k]  # type: ignore[index]
        except KeyError:
            raise StoreError(f"{self.root}: block {k} is not in the manifest") from None

    def read_block(self, key: BlockKey | BlockInfo, verify: bool = False) -> np.ndarray:
        """The block's segments, memory-mapped read-only (``SEGMENT_DTYPE``).

        Refuses blocks not in the manifest and files of the wrong size; with
        ``verify`` also checks the checksum (reads the whole file; any kind
        :mod:`avrcl.io.checksums` reads).
        """
        info = self.block(key)
        path = self.root / info.file
        try:
            size = path.stat().st_size
        except OSError as exc:
            raise StoreError(f"{path}: block file missing: {exc}") from exc
        if size != info.nbytes or size != info.segments * SEGMENT_DTYPE.itemsize:
            raise StoreError(f"{path}: {size} bytes, the manifest says {info.nbytes}")
        if verify:
            if not checksums.matches(str(path), info.checksum):
                raise StoreError(f"{path}: checksum mismatch (corrupt block file)")
        if info.segments == 0:
            return np.zeros(0, dtype=SEGMENT_DTYPE)
        return np.memmap(path, dtype=SEGMENT_DTYPE, mode="r", shape=(info.segments,))

    def iter_block(self, key: BlockKey | BlockInfo, chunk_segments: int) -> Iterator[np.ndarray]:
        """The block's segments in chunks of at most ``chunk_segments``, read into one
        reused buffer (each chunk is valid until the next): memory bounded by the
        chunk, where :meth:`read_block`'s mapping makes the whole file resident.
        Refuses what :meth:`read_block` refuses (no checksum: see its ``verify``)."""
        info = self.block(key)
        path = self.root / info.file
        self.read_block(info)  # the manifest and size checks
        if info.segments == 0:
            return
        k = max(1, int(chunk_segments))
        buf = np.empty(min(k, info.segments), dtype=SEGMENT_DTYPE)
        raw = memoryview(buf.view(np.uint8))
        done = 0
        with open(path, "rb", buffering=0) as f:
            while done < info.segments:
                n = min(k, info.segments - done)
                want = n * SEGMENT_DTYPE.itemsize
                got = 0
                while got < want:
                    r = f.readinto(raw[got:want])
                    if not r:
                        raise StoreError(f"{path}: block file shrank while being read")
                    got += r
                done += n
                yield buf[:n]

    def counts_by_type(self) -> dict[int, int]:
        """Copies per line type over all blocks."""
        total: Counter[int] = Counter()
        for b in self.blocks:
            total.update(b.counts_by_type)
        return dict(sorted(total.items()))


def open_partition(out_dir: str | os.PathLike[str]) -> PartitionManifest:
    """Read the manifest of a finished partition (raises StoreError when there is none)."""
    root = Path(out_dir)
    mpath = root / MANIFEST
    try:
        d = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise StoreError(f"{root}: no {MANIFEST} (not a finished partition)") from None
    except (OSError, ValueError) as exc:
        raise StoreError(f"{mpath}: unreadable manifest: {exc}") from exc
    if d.get("format") != FORMAT_NAME or d.get("version") != FORMAT_VERSION:
        raise StoreError(
            f"{mpath}: format {d.get('format')!r} version {d.get('version')!r}, "
            f"expected {FORMAT_NAME!r} version {FORMAT_VERSION}"
        )
    if d.get("record_size") != SEGMENT_DTYPE.itemsize:
        raise StoreError(f"{mpath}: record size {d.get('record_size')}, expected {SEGMENT_DTYPE.itemsize}")
    try:
        b = d["bounds"]
        return PartitionManifest(
            root,
            Grid.from_dict(d["grid"]),
            [BlockInfo.from_dict(x) for x in d["blocks"]],
            list(d["inputs"]),
            PartitionReport.from_dict(d["report"]),
            (tuple(b[0]), tuple(b[1])),  # type: ignore[arg-type]
        )
    except (KeyError, TypeError, ValueError, SceneError) as exc:
        raise StoreError(f"{mpath}: malformed manifest: {exc}") from exc


# --------------------------------------------------------------------------- writer


def block_filename(key: BlockKey) -> str:
    return f"{BLOCK_DIR}/b_{key[0]:04d}_{key[1]:04d}_{key[2]:04d}.seg"


class BlockWriter:
    """Appends runs of records to block files, buffering short runs per block.

    A block's run from a chunk is written straight from the caller's buffer (one
    ``writev`` with whatever the block had buffered before it, so records keep input
    order) once the block has ``flush_segments`` copies; shorter runs are copied into
    the block's buffer. When the buffers hold more than ``capacity`` copies, the
    fullest blocks are written until at most half remain (the paper's scheme:
    append when a block's buffer fills). Files are opened through an LRU of at most
    ``max_open_files`` handles; an xxh3-64 checksum and the counts per line type
    follow each block's bytes.
    """

    # Bookkeeping of one buffered run, in copies (array header, list slot, malloc).
    _RUN_OVERHEAD = 8

    def __init__(
        self, root: Path, grid: Grid, max_open_files: int, flush_segments: int, capacity: int, fsync: bool = True
    ) -> None:
        self.root = root
        self.grid = grid
        self.max_open = max(1, int(max_open_files))
        self.flush_segments = max(1, int(flush_segments))
        self.capacity = max(2, int(capacity))
        self.handles: OrderedDict[int, BinaryIO] = OrderedDict()
        self.hashes: dict[int, checksums.Hasher] = {}
        self.nbytes: dict[int, int] = {}
        self.types: dict[int, np.ndarray] = {}
        self.pending: dict[int, list[np.ndarray]] = {}
        self.pending_n: dict[int, int] = {}
        self.buffered = 0  # copies in pending, with the per-run overhead
        self.opens = 0
        self.flushes = 0
        # With fsync, a thread flushes each block's data to disk as it grows, so the
        # disk writes while the main thread bins and the final fsyncs find little left.
        self.unsynced: dict[int, int] = {}
        self._syncer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-sync") if fsync else None
        self._syncs: deque[Future[None]] = deque()
        self._dir_fd: int | None = None

    def _handle(self, bid: int) -> BinaryIO:
        f = self.handles.get(bid)
        if f is not None:
            self.handles.move_to_end(bid)
            return f
        while len(self.handles) >= self.max_open:
            _, old = self.handles.popitem(last=False)
            old.close()
        # Relative to the blocks folder's descriptor, never through a link (the
        # folder is this pass's own temporary; a swapped-in link stops the pass).
        name = block_filename(self.grid.block_key(bid)).removeprefix(f"{BLOCK_DIR}/")
        fd = os.open(name, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644,
                     dir_fd=self._blocks_fd())
        f = open(fd, "ab", buffering=0)
        self.opens += 1
        self.handles[bid] = f
        return f

    def hash_runs(self, recs: np.ndarray, blocks: np.ndarray, starts: np.ndarray) -> None:
        """Checksum the runs :meth:`add_runs` will append (called first, in chunk order).

        Each block's bytes are hashed in the order they are appended: its run of each
        chunk, chunk after chunk, whatever the buffering. Done by the binning thread
        just after the runs are gathered (cache-hot) and not by the writer's: the
        writer thread was the pass's bottleneck, busy from the first chunk to the
        last (benchmarks/bench_partition_variants.py --threads).
        """
        if len(recs) == 0:
            return
        raw = recs.view(np.uint8)
        sz = SEGMENT_DTYPE.itemsize
        ends = np.append(starts[1:], len(recs))
        for blk, a, b in zip(blocks.tolist(), starts.tolist(), ends.tolist(), strict=True):
            h = self.hashes.get(blk)
            if h is None:
                h = self.hashes[blk] = checksums.new(checksums.BLOCK_KIND)
            h.update(raw[a * sz : b * sz])

    def add_runs(self, recs: np.ndarray, blocks: np.ndarray, starts: np.ndarray, per_run: Any) -> None:
        """Append ``recs[starts[i]:starts[i+1]]`` (the last to the end) to ``blocks[i]``;
        ``per_run[i]``: its copies per line type (an int64 array indexed by type)."""
        if len(recs) == 0:
            return
        ends_a = np.append(starts[1:], len(recs))
        fs = self.flush_segments
        ends = ends_a.tolist()
        raw = recs.view(np.uint8)
        sz = SEGMENT_DTYPE.itemsize
        for i, (blk, s, e) in enumerate(zip(blocks.tolist(), starts.tolist(), ends, strict=True)):
            t = per_run[i]
            old = self.types.get(blk)
            if old is None:
                self.types[blk] = t.copy()
            elif len(t) > len(old):
                t = t.copy()
                t[: len(old)] += old
                self.types[blk] = t
            else:
                old[: len(t)] += t
            run = raw[s * sz : e * sz]
            pn = self.pending_n.get(blk, 0)
            if pn + (e - s) >= fs:
                self._write(blk, run)
            else:
                self.pending.setdefault(blk, []).append(run.copy())
                self.pending_n[blk] = pn + (e - s)
                self.buffered += (e - s) + self._RUN_OVERHEAD
        if self.buffered > self.capacity:
            # Write the fullest blocks until at most half the capacity is buffered.
            for blk in sorted(self.pending_n, key=self.pending_n.__getitem__, reverse=True):
                if self.buffered <= self.capacity // 2:
                    break
                self._write(blk, None)

    def _write(self, blk: int, run: np.ndarray | None) -> None:
        """One append to ``blk``'s file: its buffered runs, then ``run``."""
        arrays = self.pending.pop(blk, [])
        if arrays:
            self.buffered -= self.pending_n[blk] + self._RUN_OVERHEAD * len(arrays)
        self.pending_n.pop(blk, None)
        if run is not None:
            arrays.append(run)
        if not arrays:
            return
        views = arrays  # uint8 views of records
        total = sum(len(v) for v in views)
        fd = self._handle(blk).fileno()
        for i in range(0, len(views), _IOV_MAX):
            part = views[i : i + _IOV_MAX]
            want = sum(len(v) for v in part)
            done = os.writev(fd, part)
            if done < want:  # a partial write: finish it piece by piece
                rest = memoryview(b"".join(part))[done:]
                while len(rest):
                    rest = rest[os.write(fd, rest) :]
        self.nbytes[blk] = self.nbytes.get(blk, 0) + total
        self.flushes += 1
        if self._syncer is not None:
            u = self.unsynced.get(blk, 0) + total
            while self._syncs and self._syncs[0].done():
                self._syncs.popleft().result()  # an I/O error surfaces here
            # A bounded queue (each holds a dup'd descriptor); when the disk lags, the
            # final fsync does the rest.
            if u >= _SYNC_BYTES and len(self._syncs) < _SYNC_QUEUE:
                self._syncs.append(self._syncer.submit(_writeback_close, os.dup(fd)))
                u = 0
            self.unsynced[blk] = u

    def _blocks_fd(self) -> int:
        if self._dir_fd is None:
            self._dir_fd = os.open(self.root / BLOCK_DIR, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC)
        return self._dir_fd

    def _close_dir(self) -> None:
        if self._dir_fd is not None:
            os.close(self._dir_fd)
            self._dir_fd = None

    def abort(self) -> None:
        """Close everything without writing what is buffered (after an error)."""
        for f in self.handles.values():
            f.close()
        self.handles.clear()
        self._close_dir()
        if self._syncer is not None:
            self._syncer.shutdown(wait=True)

    def close(self, fsync: bool) -> list[BlockInfo]:
        for blk in sorted(self.pending):
            self._write(blk, None)
        for f in self.handles.values():
            f.close()
        self.handles.clear()
        self._close_dir()
        if self._syncer is not None:
            self._syncer.shutdown(wait=True)
            for fut in self._syncs:
                fut.result()  # an I/O error of the early flushes surfaces here
        if fsync:
            _fsync_files([self.root / block_filename(self.grid.block_key(b)) for b in sorted(self.nbytes)], self.max_open)
        infos = []
        for bid in sorted(self.nbytes):
            key = self.grid.block_key(bid)
            name = block_filename(key)
            t = self.types[bid]
            infos.append(
                BlockInfo(
                    key,
                    name,
                    self.nbytes[bid] // SEGMENT_DTYPE.itemsize,
                    {int(i): int(v) for i, v in enumerate(t) if v},
                    self.nbytes[bid],
                    checksums.tag(checksums.BLOCK_KIND, self.hashes[bid]),
                )
            )
        return infos


# Buffers per writev call (Linux's IOV_MAX).
_IOV_MAX = 1024
# Bytes a block file gathers before the sync thread starts writing it to disk (small:
# the last fsyncs then find almost nothing left; the syncs cost the main thread nothing).
_SYNC_BYTES = 1 << 20
_SYNC_QUEUE = 16


def _sync_file_range() -> Callable[[int, int, int, int], int] | None:
    """libc's ``sync_file_range`` (Linux), or None."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        import ctypes

        # The process's own symbols (libc among them): ctypes.util.find_library would
        # run ldconfig in a subprocess at import.
        f = ctypes.CDLL(None, use_errno=True).sync_file_range
    except (OSError, AttributeError):
        return None
    f.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    f.restype = ctypes.c_int
    return f  # type: ignore[no-any-return]


_SFR = _sync_file_range()
_SFR_WRITE = 2  # SYNC_FILE_RANGE_WRITE: start writeback of the dirty pages, do not wait


def _writeback_close(fd: int) -> None:
    """Start writing ``fd``'s dirty pages to disk, then close it.

    Durability still comes from the fsync of every block file at the end; this only
    moves the disk's work into the pass. ``sync_file_range`` starts it without the
    journal commit that each ``fdatasync`` of a growing file forces on ext4 (one per
    MiB appended): 0.51 against 0.59 s for 10M segments with fdatasync
    (benchmarks/bench_partition_variants.py); elsewhere, fdatasync.
    """
    try:
        if _SFR is None or _SFR(fd, 0, 0, _SFR_WRITE) != 0:
            os.fdatasync(fd)  # no sync_file_range, or it refused (some file systems)
    finally:
        os.close(fd)


class _ChunkBinner:
    """Validates a chunk and sorts its copies by block: the main pass's per-chunk work.

    Every segment gets a key ``(block << 16) | type``: from the OpenCL kernel
    (:class:`avrcl.bin_kernel.BinKernel`) when one is given, else from the float32 test
    (:class:`_Binner`). Segments the key leaves undecided (crossing a face, near one
    in float32, or possibly invalid) are validated exactly and cut in float64
    (:func:`assign_blocks_exact`). The copies are then sorted by block in runs: line data is
    coherent (a path's consecutive segments share a block), so the chunk's keys form a
    few long runs of equal keys, and sorting the runs (stably, by block) orders the
    copies in (block, input order) without a sort of the copies themselves. The type
    in each key gives the counts per line type of each block from the runs' lengths.
    """

    def __init__(self, grid: Grid, lo: np.ndarray, hi: np.ndarray, kernel: Any = None, reserve: int = 0) -> None:
        self.grid = grid
        self.binner = _Binner(grid)
        self.kernel: Any = None
        self.lo, self.hi = lo, hi
        self.bounds32 = float32_bounds(lo, hi)
        self.key_dtype = np.dtype(np.uint32 if self.binner.n_blocks <= (1 << 16) - 2 else np.uint64)
        # Keys of invalid rows: block bits all set (no block has that number).
        self.drop_block = (1 << 16) - 1 if self.key_dtype == np.uint32 else (1 << 48) - 1
        self.drop_key = self.key_dtype.type(self.drop_block << 16)
        if kernel is not None:
            self.use(kernel)
        # Two output buffers used in turn: the writer thread appends one chunk's copies
        # while the next chunk is binned into the other. ``reserve`` segments (and a
        # sixteenth more for second copies) are made and faulted in now, ahead of the
        # pass (a first write to fresh pages is several times slower than a reuse).
        self._outs = [np.empty(0, dtype=SEGMENT_DTYPE), np.empty(0, dtype=SEGMENT_DTYPE)]
        if reserve:
            self._outs = [huge_empty(reserve + reserve // 16, SEGMENT_DTYPE) for _ in range(2)]
            for o in self._outs:
                o.view(np.uint8)[::PAGE] = 0
        self._turn = 0
        self._key = np.empty(0, dtype=self.key_dtype)
        self._types = np.empty(0, np.uint16)
        self._arange = np.arange(0, dtype=np.intp)

    def use(self, kernel: Any) -> None:
        """Bin with ``kernel`` (a :class:`BinKernel` for this grid) from now on."""
        if kernel.key_dtype != self.key_dtype:
            raise ValueError("the kernel's keys do not match the grid's")
        self.kernel = kernel

    def _host_keys(self, segs: np.ndarray, f: np.ndarray, chunk: Chunk, path: str, skip_invalid: bool,
                   skipped: Counter[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """``(keys, slow, valid)`` from the numpy tests: keys (garbage at the ``slow``
        rows, which are valid and need the float64 cut), and the validity mask or None."""
        n = len(segs)
        bn = self.binner
        if len(self._key) < n:
            self._key = np.empty(n, dtype=self.key_dtype)
            self._types = np.empty(n, np.uint16)
        key = self._key[:n]
        if not bn.fast:
            valid = valid_mask(chunk, path, self.lo, self.hi, skip_invalid, skipped)
            return key, (np.arange(n) if valid is None else np.flatnonzero(valid)), valid
        ok, flat, good = bn.fast_test((f[:, 0], f[:, 1], f[:, 2]), (f[:, 3], f[:, 4], f[:, 5]), n, self.bounds32)
        if good:
            r = bn._a[:n]  # free scratch; a contiguous copy reduces faster
            np.copyto(r, f[:, 6])
            with np.errstate(invalid="ignore"):
                good = bool(r.min() > 0) and bool(r.max() < np.inf)
        with np.errstate(invalid="ignore"):
            np.copyto(key, flat, casting="unsafe")  # garbage where not ok: replaced or dropped
        key <<= 16
        types = self._types[:n]
        np.copyto(types, segs["type"])  # a contiguous copy: the 32-byte stride is slow
        key |= types
        valid = None if good else valid_mask(chunk, path, self.lo, self.hi, skip_invalid, skipped)
        slow_m = ~ok
        if valid is not None:
            slow_m &= valid
        return key, np.flatnonzero(slow_m), valid

    def _device_keys(self, segs: np.ndarray, chunk: Chunk, path: str, skip_invalid: bool,
                     skipped: Counter[str], keys: tuple[np.ndarray, np.ndarray] | None,
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, tuple | None]:
        """:meth:`_host_keys` from the kernel (or its ``keys`` of ``segs``, made ahead),
        with the second copies of the segments that cross one block plane as ``(rows,
        keys)``. Only a chunk with a key marked "bad" is validated on the host (the
        readers' tests, errors and counts)."""
        k = self.kernel
        key, key2 = keys if keys is not None else k.keys(segs)
        special = np.flatnonzero(key >= k.slow_key)
        valid = None
        if len(special) and bool((key[special] >= k.bad_key).any()):
            valid = valid_mask(chunk, path, self.lo, self.hi, skip_invalid, skipped)
        if valid is not None:
            special = special[valid[special]]
        two = np.flatnonzero(key2 < k.slow_key)
        return key, special, valid, ((two, key2[two]) if len(two) else None)

    def bin(
        self, chunk: Chunk, path: str, skip_invalid: bool, skipped: Counter[str],
        keys: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, Any]:
        """``(valid, recs, blocks, starts, counts)``: the number of valid segments, their
        copies sorted by block (a view of one of two buffers used in turn: valid
        until the next call but one), the blocks present with the index in ``recs``
        where each one's run starts, and the copies per line type of each of those
        runs (a (blocks, types) array, or a list of per-type arrays). ``keys``: the
        kernel's keys of ``chunk`` (see :func:`_keyed`), when made ahead."""
        chunk = _native(chunk)
        segs = chunk.segments
        n = len(segs)
        z = np.zeros(0, np.int64)
        if n == 0:
            return 0, segs, z, z, np.zeros((0, 1), np.int64)
        f = segs.view(np.float32).reshape(n, SEGMENT_DTYPE.itemsize // 4)
        extra = None
        if self.kernel is not None:
            key, slow, valid, extra = self._device_keys(segs, chunk, path, skip_invalid, skipped, keys)
        else:
            key, slow, valid = self._host_keys(segs, f, chunk, path, skip_invalid, skipped)
        n_valid = n if valid is None else int(np.count_nonzero(valid))
        kd = self.key_dtype
        sixteen = kd.type(16)
        keys = key  # the caller's scratch: ours until the next chunk
        extra_rows: np.ndarray | None = None
        if extra is not None:
            extra_rows, extra_keys = extra
        if len(slow):
            # Whole 32-byte rows gathered as floats, then sliced: some 15x faster than
            # gathering the structured fields.
            rows_s = np.take(f, slow, axis=0)
            seg_s, bid_s = assign_blocks_exact(rows_s[:, 0:3], rows_s[:, 3:6], self.grid)
            types_s = rows_s[:, 7].view(np.uint32) & np.uint32(0xFFFF)
            key_s = (bid_s.astype(kd) << sixteen) | types_s[seg_s].astype(kd)
            # A segment's first copy takes its row's place; the others become runs of
            # one copy inserted after the run holding the row (below).
            first_s = np.ones(len(seg_s), bool)
            first_s[1:] = seg_s[1:] != seg_s[:-1]
            keys[slow] = key_s[first_s]
            if len(seg_s) > len(slow):
                rows_x, keys_x = slow[seg_s[~first_s]], key_s[~first_s]
                if extra_rows is None:
                    extra_rows, extra_keys = rows_x, keys_x
                else:  # both sorted by row: merged so, stably
                    extra_rows = np.concatenate([extra_rows, rows_x])
                    order_x = np.argsort(extra_rows, kind="stable")
                    extra_rows, extra_keys = extra_rows[order_x], np.concatenate([extra_keys, keys_x])[order_x]
        if valid is not None:
            keys[~valid] = self.drop_key  # sorted last, then dropped
        # Runs of equal keys in input order.
        brk = np.flatnonzero(keys[1:] != keys[:-1])
        rs = np.empty(len(brk) + 1, np.intp)
        rs[0] = 0
        np.add(brk, 1, out=rs[1:])
        rk = keys[rs]
        rl = np.diff(rs, append=n)
        if extra_rows is not None:
            # After the run holding the row: the extra copies go to other blocks than
            # the row's first copy, so each block keeps its copies in input order.
            at = np.searchsorted(rs, extra_rows, side="right")
            rs = np.insert(rs, at, extra_rows)
            rl = np.insert(rl, at, 1)
            rk = np.insert(rk, at, extra_keys)
        # Sorted stably by block: the copies in (block, input order).
        rb = (rk >> sixteen).astype(np.int64)
        order = np.argsort(rb, kind="stable")
        rs, rl, rb, rk = rs[order], rl[order], rb[order], rk[order]
        if valid is not None and rb[-1] == self.drop_block:
            keep = int(np.searchsorted(rb, self.drop_block))
            rs, rl, rb, rk = rs[:keep], rl[:keep], rb[:keep], rk[:keep]
        ro = np.cumsum(rl)
        m = int(ro[-1]) if len(ro) else 0
        ro -= rl  # where each run starts in the output
        t = self._turn
        self._turn = 1 - t
        if len(self._outs[t]) < m:
            # Huge pages: 16 MiB of fresh 4 KiB pages took ~40 ms to fault in here.
            self._outs[t] = huge_empty(max(m, n), SEGMENT_DTYPE)
        out = self._outs[t][:m]
        if m == 0:
            return n_valid, out, z, z, np.zeros((0, 1), np.int64)
        rt = (rk & kd.type(0xFFFF)).astype(np.intp)
        if len(rs) == m:
            src = rs  # runs of one copy each
        else:
            if len(self._arange) < m:
                self._arange = np.arange(max(m, n), dtype=np.intp)
            src = np.repeat(rs - ro, rl)
            src += self._arange[:m]
        # Through a void view: np.take moves opaque 32-byte items faster than records;
        # indices are valid by construction, so mode="clip" is exact (and unbuffered).
        v = np.dtype((np.void, SEGMENT_DTYPE.itemsize))
        np.take(segs.view(v), src, out=out.view(v), mode="clip")
        first = np.flatnonzero(np.concatenate(([True], rb[1:] != rb[:-1])))
        blocks, starts = rb[first], ro[first]
        nb, nt = len(first), int(rt.max()) + 1
        counts: Any
        if nb * nt <= 4 * m + 4096:
            run_block = np.repeat(np.arange(nb, dtype=np.intp), np.diff(first, append=len(rs)))
            counts = np.bincount(run_block * nt + rt, weights=rl, minlength=nb * nt).astype(np.int64).reshape(nb, nt)
        else:  # large type numbers: per block, as long as its largest type
            ends = np.append(first[1:], len(rs))
            counts = [np.bincount(rt[a:b], weights=rl[a:b]).astype(np.int64)
                      for a, b in zip(first.tolist(), ends.tolist(), strict=True)]
        return n_valid, out, blocks, starts, counts


def _native(chunk: Chunk) -> Chunk:
    """``chunk`` with contiguous SEGMENT_DTYPE records (a copy only if needed)."""
    segs = chunk.segments
    if segs.dtype == SEGMENT_DTYPE and segs.flags.c_contiguous:
        return chunk
    return Chunk(np.ascontiguousarray(segs, dtype=SEGMENT_DTYPE), chunk.first, chunk.records, chunk.unit)


class _Keys:
    """The kernel as the reading thread sees it: it waits for the device's start
    (:class:`_DeviceStart`) at its first chunk, which is read meanwhile; None once
    numpy bins (``disable()``, by the binning thread after a device failure)."""

    def __init__(self, start: _DeviceStart) -> None:
        self._start: _DeviceStart | None = start
        self._kernel: Any = None
        self._lock = threading.Lock()

    @property
    def kernel(self) -> Any:
        if self._start is not None:
            with self._lock:
                if self._start is not None:
                    self._kernel = self._start.result()  # "device": its error is raised here
                    self._start = None
        return self._kernel

    def disable(self) -> None:
        with self._lock:
            self._start, self._kernel = None, None


def _keyed(chunks: Iterator[Chunk], dev: _Keys) -> Iterator[tuple[Chunk, Any]]:
    """``(chunk, keys)``: each chunk with the kernel's keys of it, made as the chunk is
    read, so on the read-ahead thread (:func:`_chunks`) they are made while the
    binning thread sorts the chunk before; None without a kernel, or the
    :class:`OpenCLUnavailable` the kernel raised (the binning thread decides)."""
    try:
        for chunk in chunks:
            k = dev.kernel
            if k is None:
                yield chunk, None
                continue
            chunk = _native(chunk)
            try:
                keys: Any = k.keys(chunk.segments)
            except OpenCLUnavailable as exc:
                keys = exc
            yield chunk, keys
            keys = None
    finally:
        # Closed with this generator, not when a traceback holding its frame goes.
        close = getattr(chunks, "close", None)
        if close is not None:
            close()


# --------------------------------------------------------------------------- the pass


def _size(path: str | os.PathLike[str]) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0  # the reader says what is wrong with it


def _as_specs(inputs: Sequence[InputSpec | str | os.PathLike[str]]) -> list[InputSpec]:
    return [x if isinstance(x, InputSpec) else InputSpec(x) for x in inputs]


# Records per row of the reductions in fast_box: 512 records of 8 words are one
# contiguous 16 KiB row, so numpy's reduction over rows runs vectorised.
BOX_ROW = 512
# Rows of BOX_ROW records reduced at once in fast_box: 32 x 16 KiB.
BOX_SLAB = 32
# Bytes 0-2 of a record's 8 comparison flags (little-endian uint64): x, y, z equal.
_XYZ_EQUAL = np.uint64(0x010101)


def fast_box(segs: np.ndarray, scratch: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray] | None:
    """Box of the ends of a chunk whose segments are all valid, else None (then the
    exact validation decides). Reductions only: min/max propagate NaN. ``scratch``:
    buffers reused from chunk to chunk.

    The records are reduced as they lie, 8 words each: the column minima and maxima
    over rows of :data:`BOX_ROW` records are contiguous elementwise reductions, and
    ``p0 == p1`` is one comparison of the words with those 3 further on, read 8 flags
    at a time as an integer: a few contiguous passes instead of some twenty over the
    strided fields. They run slab by slab of :data:`BOX_SLAB` rows (512 KiB, in
    the core's cache), so that the chunk comes from memory once, not once a pass:
    2.9 against 4.0 ms for a chunk of 2^19 records here.
    """
    n = len(segs)
    if n == 0 or segs.dtype != SEGMENT_DTYPE or not segs.flags.c_contiguous:
        return None
    w = SEGMENT_DTYPE.itemsize // 4
    f = segs.view(np.float32).reshape(-1)
    width = BOX_ROW * w
    if len(scratch) != 3:
        scratch[:] = [np.empty(BOX_SLAB * width, bool), np.empty(width, np.float32), np.empty(width, np.float32)]
    eqb, lo_acc, hi_acc = scratch
    lo_acc.fill(np.inf)
    hi_acc.fill(-np.inf)
    full = n // BOX_ROW * BOX_ROW
    rows = f[: full * w].reshape(-1, width)
    rest = f[full * w :].reshape(-1, w)
    with np.errstate(invalid="ignore", over="ignore"):
        slabs = [rows[a : a + BOX_SLAB] for a in range(0, len(rows), BOX_SLAB)]
        for slab in slabs + ([rest] if len(rest) else []):
            if slab is rest:  # the last records, fewer than a row: into the first record's words
                np.minimum(lo_acc[:w], slab.min(axis=0), out=lo_acc[:w])
                np.maximum(hi_acc[:w], slab.max(axis=0), out=hi_acc[:w])
            else:
                np.minimum(lo_acc, np.minimum.reduce(slab, axis=0), out=lo_acc)
                np.maximum(hi_acc, np.maximum.reduce(slab, axis=0), out=hi_acc)
            words = slab.reshape(-1)
            eq = eqb[: len(words)]
            np.equal(words[:-3], words[3:], out=eq[:-3])
            eq[-3:] = False
            flags = eq.view(np.uint64)  # one per record: byte k says word k equals word k + 3
            flags &= _XYZ_EQUAL
            if bool((flags == _XYZ_EQUAL).any()):  # some p0 == p1: zero length
                return None
        mn = lo_acc.reshape(BOX_ROW, w).min(axis=0).astype(np.float64)
        mx = hi_acc.reshape(BOX_ROW, w).max(axis=0).astype(np.float64)
        lo, hi = np.minimum(mn[0:3], mn[3:6]), np.maximum(mx[0:3], mx[3:6])
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and mn[6] > 0 and mx[6] < np.inf):
            return None
    return lo, hi


def scan_bounds(
    inputs: Sequence[InputSpec],
    chunk_segments: int,
    skip_invalid: bool = False,
    taps: Sequence[Tap | None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """World-frame bounding box of the valid segments' ends (first pass); ``taps``: per
    input, None or what to feed the bytes read (see :func:`avrcl.io.readers.read_chunks`)."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    buffers: list[np.ndarray] = []
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-read") as pool:
        for spec, tap in zip(inputs, taps or [None] * len(inputs), strict=True):
            # Skipped records are counted for real in the main pass.
            with closing(_chunks(spec, chunk_segments, skip_invalid, Counter(), tap, pool)) as chunks:
                lo, hi = _scan_box(chunks, str(spec.path), skip_invalid, buffers, lo, hi)
    if not np.all(np.isfinite(lo)):
        where = str(inputs[0].path) if inputs else "<no inputs>"
        raise InputError(where, None, "no valid segments in the inputs: cannot derive bounds")
    return lo, hi


def _chunks(spec: InputSpec, chunk_segments: int, skip_invalid: bool, skipped: Counter[str], tap: Tap | None,
            pool: ThreadPoolExecutor, dev: _Keys | None = None) -> Iterator[Any]:
    """The chunks of one input, read ahead on ``pool``'s thread where the format allows
    (the next chunk is read, and its bytes hashed, while this one is worked on; each
    chunk then stays valid until two more are read). ``skipped``: the reader's counts,
    then updated on that thread: the caller's own counting needs another Counter.
    With ``dev``, ``(chunk, keys)`` pairs (:func:`_keyed`), the keys made ahead too."""
    if spec.kind in TAPPED_KINDS:
        chunks = read_chunks(spec, chunk_segments, skip_invalid, skipped, tap, buffers=2)
        return read_ahead(chunks if dev is None else _keyed(chunks, dev), pool)  # type: ignore[arg-type]
    chunks = read_chunks(spec, chunk_segments, skip_invalid, skipped)
    return chunks if dev is None else _keyed(chunks, dev)


def _scan_box(chunks: Iterator[Chunk], path: str, skip_invalid: bool, buffers: list[np.ndarray],
              lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``lo``, ``hi`` grown by the valid segments' ends in ``chunks``."""
    scratch: Counter[str] = Counter()
    for chunk in chunks:
        box = fast_box(chunk.segments, buffers)
        if box is not None:
            lo = np.minimum(lo, box[0])
            hi = np.maximum(hi, box[1])
            continue
        segs, c0, c1 = validate_cols(chunk, path, None, None, skip_invalid, scratch)
        if len(segs):
            for c in (c0, c1):
                lo = np.minimum(lo, c.min(axis=1))
                hi = np.maximum(hi, c.max(axis=1))
    return lo, hi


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
    binning: str = "auto",
    device: str | None = None,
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
    it). ``progress(stage, segments_done, total_or_None)`` is
    called per chunk, stage "bounds" or "partition". ``binning``: where the block test
    runs: "device" (the OpenCL kernel, :mod:`avrcl.bin_kernel`, on ``device``: an
    OpenCL device spec as ``avrcl --device`` takes), "host" (numpy), or "auto" (the
    kernel for inputs of 32 MiB or more when OpenCL works here, else numpy, which also
    takes over if the device fails during the pass); the partition is the same either
    way, byte for byte, and so is the first error.
    """
    if binning not in BINNING_MODES:
        raise SceneError(f"binning must be one of {', '.join(BINNING_MODES)}, got {binning!r}")
    t_start = time.perf_counter()
    specs = _as_specs(inputs)
    if not specs:
        raise InputError("<no inputs>", None, "partition needs at least one input file")
    cap = int(memory_cap_bytes)
    if cap < (4 << 20):
        raise SceneError(f"memory_cap_bytes must be at least 4 MiB, got {cap}")
    # A quarter of the cap for the chunk being binned, half for the pool, the rest
    # for readers' buffers, the hashing thread, file handles and the manifest.
    chunk_segments = max(1024, min(cap // 4 // _CHUNK_BYTES_PER_SEGMENT, _CHUNK_SEGMENTS_MAX))
    dev = _DeviceStart(binning, device, sum(_size(s.path) for s in specs))
    pool_capacity = max(4096, cap // 2 // _POOL_BYTES_PER_COPY)
    if pool_segments is not None:
        pool_capacity = max(2, min(pool_capacity, int(pool_segments)))
    report = PartitionReport()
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
    hashing = _Pools(hasher, reads)
    try:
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

        out = Path(out_dir)
        if out.is_symlink() or (out.exists() and not (out.is_dir() and not any(out.iterdir()))):
            if not overwrite:
                raise StoreError(f"{out}: exists and is not empty (pass overwrite=True to replace it)")
            why = foreign_content(out)
            if why is not None:
                raise StoreError(f"{out}: refusing to replace it: {why}. avrcl replaces only an empty "
                                 "folder or a partition it wrote; choose another working folder (workdir)")
        out.parent.mkdir(parents=True, exist_ok=True)
        clean_stale_partials(out)
        dev.start(grid, lo, hi)  # the kernel is made on a thread; the pass starts reading
    except BaseException:
        hashing.shutdown(wait=False, cancel_futures=True)
        dev.close()
        raise
    tmp = Path(tempfile.mkdtemp(prefix=_partial_prefix(out), dir=out.parent))
    try:
        (tmp / BLOCK_DIR).mkdir()
        with hashing:
            fs = flush_segments if flush_segments is not None else min(max(1024, pool_capacity // 64), _FLUSH_SEGMENTS_MAX)
            writer = BlockWriter(tmp, grid, max_open_files, min(fs, pool_capacity // 2), pool_capacity, fsync)
            appender = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-append")
            reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-read")
            chunks: Iterator[Chunk] | None = None
            try:
                keyer = _Keys(dev)
                binner: _ChunkBinner | None = None
                done = 0
                # The writer appends chunk i's copies on its own thread while chunk i+1
                # is read and binned (its checksum and writev release the GIL); one
                # chunk in flight, so each of the binner's two buffers is free when
                # reused.
                appending: Future[None] | None = None
                for spec, tap in zip(specs, taps, strict=True):
                    skipped: Counter[str] = Counter()
                    read0, written0 = report.segments_read, report.segments_written
                    path = str(spec.path)
                    read_skipped: Counter[str] = Counter()  # the reader's, on its thread
                    chunks = _chunks(spec, chunk_segments, skip_invalid, read_skipped, tap, reader, keyer)
                    if binner is None:
                        # Its buffers made (and faulted in) while the first chunk is read
                        # and the device starts.
                        reserve = min(chunk_segments, sum(_size(x.path) for x in specs) // SEGMENT_DTYPE.itemsize + 1)
                        binner = _ChunkBinner(grid, lo, hi, None, reserve=reserve)
                    for chunk, keys in chunks:
                        report.segments_read += len(chunk.segments)
                        if binner.kernel is None and keyer.kernel is not None:
                            binner.use(keyer.kernel)  # ready: the first chunk waited for it
                            report.binning = f"device ({keyer.kernel.rt.info.describe()})"
                        if isinstance(keys, OpenCLUnavailable):
                            if binning != "auto":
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
                        writer.hash_runs(recs, blocks, starts)
                        if appending is not None:
                            appending.result()  # a write error surfaces here
                        appending = appender.submit(writer.add_runs, recs, blocks, starts, counts)
                        report.segments_written += n_valid
                        report.copies_written += len(recs)
                        report.thick_segments += int(np.count_nonzero(chunk.segments["radius"] >= grid.h))
                        done += len(chunk.segments)
                        if progress is not None:
                            progress("partition", done, None)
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
                if appending is not None:
                    appending.result()
                del binner
                if binning == "device":
                    keyer.kernel  # noqa: B018  # raises if it could not be made, chunks or none
                dev.close()  # no chunk asked for the kernel (an empty input)
                appender.shutdown(wait=True)
                reader.shutdown(wait=True)
                blocks = writer.close(fsync)
            except BaseException:
                dev.close()
                if chunks is not None:
                    chunks.close()  # type: ignore[attr-defined]  # a generator: its file, its read ahead
                reader.shutdown(wait=True, cancel_futures=True)
                appender.shutdown(wait=True, cancel_futures=True)  # before its files close
                writer.abort()  # close the files and the sync thread
                raise
            report.flushes, report.file_opens = writer.flushes, writer.opens
            input_info = []
            for spec, digest_of in zip(specs, digests, strict=True):
                digest, size = digest_of()
                input_info.append(
                    {
                        "path": os.path.abspath(spec.path),
                        "format": spec.kind,
                        "line_type": spec.line_type,
                        "radius": spec.radius,
                        "material": spec.material,
                        "bytes": size,
                        "digest": digest,
                    }
                )
        report.seconds = time.perf_counter() - t_start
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
        }
        if fsync:
            fsync_dir(tmp / BLOCK_DIR)
        write_atomic(tmp / MANIFEST, json.dumps(manifest, indent=1).encode(), durable=fsync)  # syncs tmp
        _replace_dir(tmp, out, fsync)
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


def make_bin_kernel(device: str | None, grid: Grid, lo: np.ndarray, hi: np.ndarray) -> Any:
    """The OpenCL block test (:class:`avrcl.bin_kernel.BinKernel`) for ``grid`` and the
    validity bounds ``[lo, hi]`` (world frame) on ``device``: the one place the
    partitioner makes it (a test replaces it to play a machine without OpenCL)."""
    return BinKernel(grid, lo, hi, get_runtime(device))


def _warm_runtime(device: str | None) -> None:
    get_runtime(device)  # the import of pyopencl, the platform and the context: the slow part


class _DeviceStart:
    """The OpenCL block test for ``binning``.

    "device": always (an error if it cannot be made). "auto": on inputs large enough
    to gain from it, when pyopencl is installed; a failure leaves the pass in numpy,
    saying why in the log (and a device failing during the pass hands the rest to
    numpy: see partition()). "host": never. Importing pyopencl and making a context
    (~40-50 ms) start on a thread at once, overlapping the bounds pass and the set-up;
    the kernel is made there once the grid is known (~7 ms from a kept binary), while
    the first chunk is read (:class:`_Keys` waits for it). (Binning the first chunks in numpy meanwhile was slower, the two
    competing for the cores: 0.47 against 0.42 s for 10M segments, and again with
    the kernel from a binary and the input hashed from its chunks, 0.54 against
    0.46 s.)
    """

    def __init__(self, binning: str, device: str | None, input_bytes: int) -> None:
        self.binning, self.device = binning, device
        self._warm: Future[None] | None = None
        self._kernel: Future[Any] | None = None
        self._ex: ThreadPoolExecutor | None = None
        big = binning == "device" or (input_bytes >= AUTO_DEVICE_MIN_BYTES and importlib.util.find_spec("pyopencl"))
        if binning != "host" and big:
            self._ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-opencl")
            self._warm = self._ex.submit(_warm_runtime, device)

    def start(self, grid: Grid, lo: np.ndarray, hi: np.ndarray) -> None:
        """Make the kernel on the thread, once the runtime is up (see :meth:`result`)."""
        if self._ex is not None and self._kernel is None:
            self._kernel = self._ex.submit(make_bin_kernel, self.device, grid, lo, hi)

    def result(self) -> Any:
        """The kernel (waiting for it), or None for numpy; "device" raises its error."""
        if self._kernel is None:
            return None
        try:
            self._warm.result()  # type: ignore[union-attr]
            return self._kernel.result()
        except Exception as exc:  # no pyopencl, no platform, a build error
            if self.binning == "device":
                raise
            log.info("partition: binning on the host (numpy): %s", exc)
            return None
        finally:
            self._kernel = None
            self.close()

    def close(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(wait=False, cancel_futures=True)
            self._ex = None


def _fsync_files(paths: list[Path], at_once: int) -> None:
    """fsync each file, having first started the writeback of ``at_once`` of them at a
    time: the disk then writes them together instead of one file per round trip
    (measured 21 against 43 ms for the last fsyncs of 72 blocks)."""
    for i in range(0, len(paths), max(1, at_once)):
        fds: list[int] = []
        try:
            for p in paths[i : i + max(1, at_once)]:
                fds.append(os.open(p, os.O_RDONLY))
            if _SFR is not None:
                for fd in fds:
                    _SFR(fd, 0, 0, _SFR_WRITE)  # a failure only loses the head start
            for fd in fds:
                os.fsync(fd)
        finally:
            for fd in fds:
                os.close(fd)


def _replace_dir(tmp: Path, out: Path, fsync: bool) -> None:
    """Move the finished directory to ``out``; an existing ``out`` (empty, or a
    partition avrcl wrote: checked again here, just before) is replaced."""
    old = None
    if out.exists() or out.is_symlink():
        if out.is_dir() and not out.is_symlink() and not any(out.iterdir()):
            out.rmdir()
        else:
            why = foreign_content(out)
            if why is not None:
                raise StoreError(f"{out}: refusing to replace it: {why}")
            old = out.with_name(f"{_partial_prefix(out, 'old')}{os.urandom(4).hex()}")
            os.replace(out, old)
    os.replace(tmp, out)
    if fsync:
        fsync_dir(out.parent)
    if old is not None:
        remove_partition_dir(old)


# ---------------------------------------------------------------- what avrcl wrote

_BLOCK_RE = re.compile(r"b_\d+_\d+_\d+\.seg")


def _partial_prefix(out: Path, kind: str = "partial") -> str:
    # Host and pid in the name: a later run removes the leftovers of a dead writer only.
    return f".{out.name}.{kind}-{socket.gethostname()}-{os.getpid()}-"


def _is_manifest_file(name: str) -> bool:
    """The manifest, or a temporary of it (:func:`avrcl.io.durable.temporary_name`; an
    older avrcl wrote it as ``manifest.json.tmp``)."""
    if name in (MANIFEST, MANIFEST + ".tmp"):
        return True
    m = TEMPORARY_RE.fullmatch(name)
    return m is not None and m["final"] == MANIFEST and m["suffix"] is None


def foreign_content(path: Path) -> str | None:
    """None if ``path`` is a partition avrcl wrote (its manifest, of this format, and
    block files, nothing else; no links), else what makes it someone else's."""
    if path.is_symlink():
        return "it is a symbolic link"
    if not path.is_dir():
        return "it is not a folder"
    try:
        with open(path / MANIFEST, "rb") as f:
            fmt = json.loads(f.read(1 << 26)).get("format")
    except (OSError, ValueError, AttributeError):
        fmt = None
    if fmt != FORMAT_NAME:
        return f"it holds files avrcl did not write (no {MANIFEST} of format {FORMAT_NAME!r})"
    with os.scandir(path) as entries:
        for entry in entries:
            if _is_manifest_file(entry.name) and entry.is_file(follow_symlinks=False):
                continue
            if entry.name == BLOCK_DIR and entry.is_dir(follow_symlinks=False):
                with os.scandir(entry.path) as blocks:
                    for b in blocks:
                        if not (_BLOCK_RE.fullmatch(b.name) and b.is_file(follow_symlinks=False)):
                            return f"{BLOCK_DIR}/{b.name} is not a block file avrcl wrote"
                continue
            return f"{entry.name} is not a file avrcl wrote"
    return None


def remove_partition_dir(path: Path) -> bool:
    """Delete a partition folder avrcl wrote, file by known file (never a tree walk of
    whatever is there): a file someone added survives, and so does its folder (logged)."""
    blocks = path / BLOCK_DIR
    try:
        if blocks.is_dir() and not blocks.is_symlink():
            with os.scandir(blocks) as it:
                names = [b.path for b in it if _BLOCK_RE.fullmatch(b.name) and b.is_file(follow_symlinks=False)]
            for b in names:
                os.unlink(b)
            blocks.rmdir()
        with os.scandir(path) as it:
            names = [e.path for e in it if _is_manifest_file(e.name) and e.is_file(follow_symlinks=False)]
        for name in names:
            os.unlink(name)
        path.rmdir()
    except OSError as exc:
        log.warning("partition folder %s was not removed (%s): it holds files avrcl did not write",
                    path, exc.strerror or exc)
        return False
    return True


def clean_stale_partials(out: Path) -> list[Path]:
    """Remove the ``.<out>.partial-*`` and ``.<out>.old-*`` folders beside ``out`` that a
    killed run of this host left (their writer's pid is gone); returns them."""
    host = socket.gethostname()
    pat = re.compile(rf"\.{re.escape(out.name)}\.(partial|old)-{re.escape(host)}-(\d+)-\w+")
    removed = []
    try:
        with os.scandir(out.parent) as it:
            entries = list(it)
    except OSError:
        return removed
    for e in entries:
        m = pat.fullmatch(e.name)
        if m is None or not e.is_dir(follow_symlinks=False) or pid_alive(int(m[2])):
            continue
        if remove_partition_dir(Path(e.path)):
            removed.append(Path(e.path))
    return removed
