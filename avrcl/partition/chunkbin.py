"""The main pass's per-chunk work: validate a chunk and sort its copies by block, with keys made ahead on the device."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np

from ..core.errors import OpenCLUnavailable
from ..core.grid import Grid, float32_bounds
from ..core.hostmem import PAGE, huge_empty
from ..core.segments import SEGMENT_DTYPE
from ..io.inputs import Chunk
from ..io.validate import valid_mask
from .blocktest import Binner, assign_blocks_exact
from .device import DeviceStart


class ChunkBinner:
    """Validates a chunk and sorts its copies by block: the main pass's per-chunk work.

    Every segment gets a key ``(block << 16) | type``: from the OpenCL kernel
    (:class:`avrcl.partition.bin_kernel.BinKernel`) when one is given, else from the float32 test
    (:class:`Binner`). Segments the key leaves undecided (crossing a face, near one
    in float32, or possibly invalid) are validated exactly and cut in float64
    (:func:`assign_blocks_exact`). The copies are then sorted by block in runs: line data is
    coherent (a path's consecutive segments share a block), so the chunk's keys form a
    few long runs of equal keys, and sorting the runs (stably, by block) orders the
    copies in (block, input order) without a sort of the copies themselves. The type
    in each key gives the counts per line type of each block from the runs' lengths.
    """

    def __init__(self, grid: Grid, lo: np.ndarray, hi: np.ndarray, kernel: Any = None, reserve: int = 0) -> None:
        self.grid = grid
        self.binner = Binner(grid)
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
        kernel's keys of ``chunk`` (see :func:`keyed_chunks`), when made ahead."""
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
            # Huge pages: a fresh buffer of 4 KiB pages takes a fault per page on first
            # write, in the middle of the pass (avrcl.core.hostmem).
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


class DeviceKeys:
    """The kernel as the reading thread sees it: it waits for the device's start
    (:class:`DeviceStart`) at its first chunk, which is read meanwhile; None once
    numpy bins (``disable()``, by the binning thread after a device failure)."""

    def __init__(self, start: DeviceStart) -> None:
        self._start: DeviceStart | None = start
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


def keyed_chunks(chunks: Iterator[Chunk], dev: DeviceKeys) -> Iterator[tuple[Chunk, Any]]:
    """``(chunk, keys)``: each chunk with the kernel's keys of it, made as the chunk is
    read, so on the read-ahead thread (:func:`input_chunks`) they are made while the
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
