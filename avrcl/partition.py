"""Streaming out-of-core partitioner: line files -> per-block segment files + manifest.

One pass over the inputs in chunks (a first pass for the bounds only when neither a
grid nor bounds are given). Each segment goes to every block its centreline passes
through (exact segment/box test in the block frame; a segment touching a block only
on a face or edge may go to that block too, the clipper clips it to nothing there).
Copies are buffered in one memory pool and appended to a block's file only when that
block has accumulated ``flush_segments`` copies or the pool is full (the paper's
scheme, Section 3), through an LRU of at most ``max_open_files`` open files.

Memory: the pool, the chunk and every temporary are sized from ``memory_cap_bytes``;
the cap counts the partitioner's working memory, not the interpreter and numpy.

Output (docs/partition.md): ``out_dir/manifest.json`` and ``out_dir/blocks/*.seg``,
raw little-endian ``SEGMENT_DTYPE`` records. Everything is written into a temporary
sibling directory that is renamed to ``out_dir`` only when complete, the manifest
last (temp file + fsync + rename), so a crash never leaves a partition that looks
complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from .errors import InputError, SceneError, StoreError
from .grid import BlockKey, Grid
from .readers import InputSpec, read_chunks, validate_cols
from .segments import SEGMENT_DTYPE

MANIFEST = "manifest.json"
BLOCK_DIR = "blocks"
FORMAT_NAME = "avrcl-partition"
FORMAT_VERSION = 1
DEFAULT_MEMORY_CAP = 1 << 30
DEFAULT_MAX_OPEN_FILES = 64

# Working bytes per input segment of a chunk while it is binned (raw record, float64
# block coordinates of both ends, integer indices, copy lists, the validated copy);
# measured peak on scattered data is about 300, so 512 leaves room.
_CHUNK_BYTES_PER_SEGMENT = 512
# Pool bytes per buffered copy: record + block id, twice (what stays after a flush
# is compacted into the second pool), plus the sort's permutation and sorted ids.
_POOL_BYTES_PER_COPY = 2 * (SEGMENT_DTYPE.itemsize + 8) + 8 + 8 + 8

ProgressCallback = Callable[[str, int, "int | None"], None]


def _blake2b_file(path: str, bufsize: int = 1 << 20) -> tuple[str, int]:
    """blake2b hex digest and byte size of a file, streamed (bounded memory)."""
    h = hashlib.blake2b()
    n = 0
    buf = bytearray(bufsize)
    mv = memoryview(buf)
    with open(path, "rb", buffering=0) as f:
        while True:
            k = f.readinto(mv)
            if not k:
                break
            h.update(mv[:k])  # hashlib releases the GIL for large buffers
            n += k
    return h.hexdigest(), n


# --------------------------------------------------------------------------- binning


def _all3(m: np.ndarray) -> np.ndarray:
    """``m.all(axis=1)`` for (n, 3) booleans; numpy's reduction over a short axis is
    some 50 times slower than three column ands."""
    return m[:, 0] & m[:, 1] & m[:, 2]


def _float32_margin(grid: Grid) -> float | None:
    """Block-frame error bound of the float32 fast path, or None where it is too coarse.

    ``(p - lo32) * inv32`` in float32 errs by the rounding of ``lo`` and of the
    product; a margin of a few ulps of the largest world coordinate (over the block
    edge) plus a few ulps of the largest block coordinate covers both.
    """
    big = float(np.max(np.abs(np.concatenate([grid.lo, grid.hi]))))
    eps = 4.0 * float(np.spacing(np.float32(big))) / grid.block_edge
    eps += 4.0 * float(np.spacing(np.float32(max(grid.n_blocks))))
    return eps if eps < 1e-2 else None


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
    eps = _float32_margin(grid)
    nbx, nby, nbz = grid.n_blocks
    if eps is None or nbx * nby * nbz >= 1 << 24:
        slow = np.arange(n, dtype=np.int64)
        fast_idx = slow[:0]
        fast_bid = slow[:0]
    else:
        lo32 = grid.lo.astype(np.float32)[:, None]
        inv = np.float32(1.0 / grid.block_edge)
        thr = np.float32(0.5 - eps)
        ok = None
        fl0 = None
        for c in (c0, c1):
            q = c - lo32
            q *= inv
            fl = np.floor(q)
            q -= fl  # fractional part in [0, 1)
            q -= np.float32(0.5)
            np.abs(q, out=q)
            m = q < thr  # farther than the margin from both faces
            safe = m[0] & m[1] & m[2]
            if fl0 is None:
                fl0, ok = fl, safe
            else:
                ok &= safe
                same = fl == fl0
                ok &= same[0] & same[1] & same[2]
        nb32 = np.asarray(grid.n_blocks, dtype=np.float32)[:, None]
        inside = (fl0 >= 0) & (fl0 < nb32)
        ok &= inside[0] & inside[1] & inside[2]
        # Flat block number in float32: exact below 2**24 blocks (checked above).
        w = np.array([nby * nbz, nbz, 1], dtype=np.float32)
        flat = w @ fl0
        if ok.all():
            return np.arange(n, dtype=np.int64), flat.astype(np.int64)
        fast_idx = np.flatnonzero(ok)
        fast_bid = flat[fast_idx].astype(np.int64)
        slow = np.flatnonzero(~ok)
    seg_s, bid_s = _assign_exact(c0[:, slow].T, c1[:, slow].T, grid)
    seg = np.concatenate([fast_idx, slow[seg_s]])
    bid = np.concatenate([fast_bid, bid_s])
    # Two sorted runs: the stable sort (timsort for int64) merges them in linear time.
    order = np.argsort(seg, kind="stable")
    return seg[order], bid[order]


def _assign_exact(p0: np.ndarray, p1: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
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
    blake2b: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "key": list(self.key),
            "file": self.file,
            "segments": self.segments,
            "counts_by_type": {str(k): v for k, v in sorted(self.counts_by_type.items())},
            "bytes": self.nbytes,
            "blake2b": self.blake2b,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BlockInfo:
        return cls(
            tuple(int(x) for x in d["key"]),  # type: ignore[arg-type]
            str(d["file"]),
            int(d["segments"]),
            {int(k): int(v) for k, v in d["counts_by_type"].items()},
            int(d["bytes"]),
            str(d["blake2b"]),
        )


@dataclass
class PartitionReport:
    """What the pass did. ``segments_read``: segments the readers decoded (valid or
    not); ``segments_written``: those that passed validation (each once);
    ``copies_written``: records written over all blocks (>= segments_written, a
    segment crossing k blocks counts k times). ``skipped``: per reason (see
    ``avrcl.readers.REASONS``), in segments, except ``truncated_lines`` (lines).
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

    def to_dict(self) -> dict[str, Any]:
        return {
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
        ``verify`` also checks the blake2b checksum (reads the whole file).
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
            digest, _ = _blake2b_file(str(path))
            if digest != info.blake2b:
                raise StoreError(f"{path}: checksum mismatch (corrupt block file)")
        if info.segments == 0:
            return np.zeros(0, dtype=SEGMENT_DTYPE)
        return np.memmap(path, dtype=SEGMENT_DTYPE, mode="r", shape=(info.segments,))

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


class _BlockWriter:
    """Appends records to block files through an LRU of open handles; hashes as it goes."""

    def __init__(self, root: Path, grid: Grid, max_open_files: int) -> None:
        self.root = root
        self.grid = grid
        self.max_open = max(1, int(max_open_files))
        self.n_blocks = int(np.prod(grid.n_blocks))
        self.handles: OrderedDict[int, BinaryIO] = OrderedDict()
        self.hashes: dict[int, Any] = {}
        self.nbytes: dict[int, int] = {}
        self.types: dict[int, np.ndarray] = {}
        self.opens = 0
        self.flushes = 0

    def _handle(self, bid: int) -> BinaryIO:
        f = self.handles.get(bid)
        if f is not None:
            self.handles.move_to_end(bid)
            return f
        while len(self.handles) >= self.max_open:
            _, old = self.handles.popitem(last=False)
            old.close()
        path = self.root / block_filename(self.grid.block_key(bid))
        f = open(path, "ab", buffering=0)
        self.opens += 1
        self.handles[bid] = f
        return f

    def append(self, bid: int, recs: np.ndarray) -> None:
        data = memoryview(np.ascontiguousarray(recs)).cast("B")
        f = self._handle(bid)
        done = 0
        while done < len(data):  # raw writes may be partial
            done += f.write(data[done:])
        h = self.hashes.get(bid)
        if h is None:
            h = self.hashes[bid] = hashlib.blake2b()
        h.update(data)
        self.nbytes[bid] = self.nbytes.get(bid, 0) + len(data)
        t = np.bincount(recs["type"])
        old = self.types.get(bid)
        if old is None:
            self.types[bid] = t
        else:
            if len(t) > len(old):
                t[: len(old)] += old
                self.types[bid] = t
            else:
                old[: len(t)] += t
        self.flushes += 1

    def close(self, fsync: bool) -> list[BlockInfo]:
        for f in self.handles.values():
            f.close()
        self.handles.clear()
        infos = []
        for bid in sorted(self.nbytes):
            key = self.grid.block_key(bid)
            name = block_filename(key)
            if fsync:
                fd = os.open(self.root / name, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            t = self.types[bid]
            infos.append(
                BlockInfo(
                    key,
                    name,
                    self.nbytes[bid] // SEGMENT_DTYPE.itemsize,
                    {int(i): int(v) for i, v in enumerate(t) if v},
                    self.nbytes[bid],
                    self.hashes[bid].hexdigest(),
                )
            )
        return infos


class _Pool:
    """Buffered copies (record + block id) awaiting their block files.

    When full, the pool is sorted by block; blocks with at least ``flush_segments``
    copies are appended to their files, then the largest others until the pool is at
    most half full; the rest stay buffered.
    """

    def __init__(self, capacity: int, flush_segments: int, writer: _BlockWriter) -> None:
        self.cap = max(2, int(capacity))
        self.flush_segments = max(1, min(int(flush_segments), self.cap // 2))
        self.recs = np.empty(self.cap, dtype=SEGMENT_DTYPE)
        self.bid = np.empty(self.cap, dtype=np.int64)
        self.recs2 = np.empty_like(self.recs)
        self.bid2 = np.empty_like(self.bid)
        self.scratch = np.empty(min(self.cap, 1 << 16), dtype=SEGMENT_DTYPE)
        self.fill = 0
        self.writer = writer
        # (np.take with out= and the default mode="raise" copies through a buffer:
        # 10x slower. Indices here are valid by construction, so "clip" is exact.)

    def add(self, segs: np.ndarray, seg_idx: np.ndarray, bid: np.ndarray) -> None:
        """Buffer copies ``segs[seg_idx]`` for blocks ``bid``."""
        pos = 0
        n = len(seg_idx)
        while pos < n:
            room = self.cap - self.fill
            if room == 0:
                self.flush(final=False)
                continue
            k = min(room, n - pos)
            dst = slice(self.fill, self.fill + k)
            np.take(segs, seg_idx[pos : pos + k], out=self.recs[dst], mode="clip")
            self.bid[dst] = bid[pos : pos + k]
            self.fill += k
            pos += k

    def flush(self, final: bool) -> None:
        n = self.fill
        if n == 0:
            return
        b = self.bid[:n]
        # Stable, so a block's records stay in input order; numpy's stable sort is a
        # linear radix sort for 16-bit keys.
        key = b.astype(np.uint16) if self.writer.n_blocks <= 1 << 16 else b
        order = np.argsort(key, kind="stable")
        del key
        bs = b[order]
        starts = np.flatnonzero(np.concatenate(([True], bs[1:] != bs[:-1])))
        ends = np.append(starts[1:], n)
        counts = ends - starts
        if final:
            chosen = np.ones(len(starts), dtype=bool)
        else:
            chosen = counts >= self.flush_segments
            left = n - int(counts[chosen].sum())
            if left > self.cap // 2:
                # Flush the largest remaining blocks until at most half full.
                rest = np.flatnonzero(~chosen)
                rest = rest[np.argsort(-counts[rest], kind="stable")]
                need = left - self.cap // 2
                upto = int(np.searchsorted(np.cumsum(counts[rest]), need)) + 1
                chosen[rest[:upto]] = True
        # Gather each flushed block through a small reused scratch buffer rather than
        # permuting the whole pool: a scattered first write to fresh pages is slow.
        sc = self.scratch
        for i in np.flatnonzero(chosen):
            s, e, blk = int(starts[i]), int(ends[i]), int(bs[starts[i]])
            for a in range(s, e, len(sc)):
                z = min(e, a + len(sc)) - a
                np.take(self.recs, order[a : a + z], out=sc[:z], mode="clip")
                self.writer.append(blk, sc[:z])
        if final:
            self.fill = 0
            return
        kept = order[np.repeat(~chosen, counts)]
        k = len(kept)
        np.take(self.recs, kept, out=self.recs2[:k], mode="clip")
        np.take(self.bid, kept, out=self.bid2[:k], mode="clip")
        self.recs, self.recs2 = self.recs2, self.recs
        self.bid, self.bid2 = self.bid2, self.bid
        self.fill = k


# --------------------------------------------------------------------------- the pass


def _as_specs(inputs: Sequence[InputSpec | str | os.PathLike[str]]) -> list[InputSpec]:
    return [x if isinstance(x, InputSpec) else InputSpec(x) for x in inputs]


def scan_bounds(
    inputs: Sequence[InputSpec],
    chunk_segments: int,
    skip_invalid: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """World-frame bounding box of the valid segments' ends (first pass)."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for spec in inputs:
        scratch: Counter[str] = Counter()  # counted for real in the main pass
        for chunk in read_chunks(spec, chunk_segments, skip_invalid, scratch):
            segs, c0, c1 = validate_cols(chunk, str(spec.path), None, None, skip_invalid, scratch)
            if len(segs):
                for c in (c0, c1):
                    lo = np.minimum(lo, c.min(axis=1))
                    hi = np.maximum(hi, c.max(axis=1))
    if not np.all(np.isfinite(lo)):
        where = str(inputs[0].path) if inputs else "<no inputs>"
        raise InputError(where, None, "no valid segments in the inputs: cannot derive bounds")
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
    called per chunk, stage "bounds" or "partition".
    """
    t_start = time.perf_counter()
    specs = _as_specs(inputs)
    if not specs:
        raise InputError("<no inputs>", None, "partition needs at least one input file")
    cap = int(memory_cap_bytes)
    if cap < (4 << 20):
        raise SceneError(f"memory_cap_bytes must be at least 4 MiB, got {cap}")
    # A quarter of the cap for the chunk being binned, half for the pool, the rest
    # for readers' buffers, the hashing thread, file handles and the manifest.
    chunk_segments = max(1024, cap // 4 // _CHUNK_BYTES_PER_SEGMENT)
    pool_capacity = max(4096, cap // 2 // _POOL_BYTES_PER_COPY)
    if pool_segments is not None:
        pool_capacity = max(2, min(pool_capacity, int(pool_segments)))
    report = PartitionReport()

    if isinstance(grid_or_resolution, Grid):
        grid = grid_or_resolution
        lo, hi = (grid.lo, grid.hi) if bounds is None else (np.asarray(bounds[0], float), np.asarray(bounds[1], float))
    else:
        if bounds is None:
            lo, hi = scan_bounds(specs, chunk_segments, skip_invalid)
            report.bounds_pass = True
        else:
            lo, hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
        grid = Grid.from_bounds(lo, hi, int(grid_or_resolution), block_size)
    if np.any(lo < grid.lo) or np.any(hi > grid.hi):
        raise SceneError(f"bounds [{lo.tolist()}, {hi.tolist()}] reach outside the grid [{grid.lo.tolist()}, {grid.hi.tolist()})")

    out = Path(out_dir)
    if out.exists() and not (out.is_dir() and not any(out.iterdir())) and not overwrite:
        raise StoreError(f"{out}: exists and is not empty (pass overwrite=True to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        (tmp / BLOCK_DIR).mkdir()
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="avrcl-hash") as pool_ex:
            digests: list[Future[tuple[str, int]]] = [pool_ex.submit(_blake2b_file, str(s.path)) for s in specs]
            writer = _BlockWriter(tmp, grid, max_open_files)
            fs = flush_segments if flush_segments is not None else max(1024, pool_capacity // 64)
            pool = _Pool(pool_capacity, fs, writer)
            done = 0
            for spec in specs:
                skipped: Counter[str] = Counter()
                read0, written0 = report.segments_read, report.segments_written
                path = str(spec.path)
                for chunk in read_chunks(spec, chunk_segments, skip_invalid, skipped):
                    report.segments_read += len(chunk.segments)
                    segs, c0, c1 = validate_cols(chunk, path, lo, hi, skip_invalid, skipped)
                    seg_idx, bid = assign_blocks_cols(c0, c1, grid)
                    pool.add(segs, seg_idx, bid)
                    report.segments_written += len(segs)
                    report.copies_written += len(seg_idx)
                    done += len(chunk.segments)
                    if progress is not None:
                        progress("partition", done, None)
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
            pool.flush(final=True)
            del pool
            blocks = writer.close(fsync)
            report.flushes, report.file_opens = writer.flushes, writer.opens
            input_info = []
            for spec, fut in zip(specs, digests, strict=True):
                digest, size = fut.result()
                input_info.append(
                    {
                        "path": os.path.abspath(spec.path),
                        "format": spec.kind,
                        "line_type": spec.line_type,
                        "radius": spec.radius,
                        "material": spec.material,
                        "bytes": size,
                        "blake2b": digest,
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
        _write_atomic(tmp / MANIFEST, json.dumps(manifest, indent=1).encode(), fsync)
        if fsync:
            _fsync_dir(tmp / BLOCK_DIR)
            _fsync_dir(tmp)
        _replace_dir(tmp, out, fsync)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return open_partition(out)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_atomic(path: Path, data: bytes, fsync: bool) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        if fsync:
            os.fsync(f.fileno())
    os.replace(tmp, path)


def _replace_dir(tmp: Path, out: Path, fsync: bool) -> None:
    """Move the finished directory to ``out``; an existing ``out`` is replaced."""
    old = None
    if out.exists():
        if out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        else:
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
    os.replace(tmp, out)
    if fsync:
        _fsync_dir(out.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
