"""Block files: :class:`BlockWriter` appends runs of records per block, with early writeback."""

from __future__ import annotations

import os
import sys
from collections import OrderedDict, deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from ..core.grid import Grid
from ..core.segments import SEGMENT_DTYPE
from ..io import checksums
from .manifest import BlockInfo, block_filename
from .settings import BLOCK_DIR

# --------------------------------------------------------------------------- writer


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
        last (docs/performance.md, the partition's stages: the timeline and the CPU
        of each thread).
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

    def _release(self) -> None:
        """Close the block files and the directory, and wait for the early flushes."""
        for f in self.handles.values():
            f.close()
        self.handles.clear()
        self._close_dir()
        if self._syncer is not None:
            self._syncer.shutdown(wait=True)

    def abort(self) -> None:
        """Close everything without writing what is buffered (after an error)."""
        self._release()

    def close(self, fsync: bool) -> list[BlockInfo]:
        for blk in sorted(self.pending):
            self._write(blk, None)
        self._release()
        for fut in self._syncs:  # queued only when there is a syncer
            fut.result()  # an I/O error of the early flushes surfaces here
        if fsync:
            fsync_files([self.root / block_filename(self.grid.block_key(b)) for b in sorted(self.nbytes)], self.max_open)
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
    MiB appended: the file's size changed, and fdatasync must make the new size
    durable too), so the pass does not wait on the journal (docs/performance.md,
    "Design measurements"); elsewhere, fdatasync.
    """
    try:
        if _SFR is None or _SFR(fd, 0, 0, _SFR_WRITE) != 0:
            os.fdatasync(fd)  # no sync_file_range, or it refused (some file systems)
    finally:
        os.close(fd)


def fsync_files(paths: list[Path], at_once: int) -> None:
    """fsync each file, having first started the writeback of ``at_once`` of them at a
    time: the disk then writes them together instead of one file per round trip, and
    each fsync finds its file mostly written (docs/performance.md, "Design
    measurements")."""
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
