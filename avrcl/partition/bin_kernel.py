"""Host wrapper of ``kernels/bin.cl``: the partitioner's block test on the OpenCL device.

The numpy test (:class:`avrcl.partition._Binner` and the float64 cut of
``assign_blocks_exact``) costs some 40 numpy passes per chunk over strided fields, about a
third of the whole partition; the kernel reads each 32-byte record once and writes one
key. It decides every segment lying in one block exactly as the host's float64 test
does, in float32 alone (per-axis block thresholds, :func:`block_thresholds`), so
segments lying *in* block faces (the dark-current scene's beam axis) need no host work
and devices without fp64 run it too. The host cuts only the segments a key marks
``slow`` and validates a chunk only when a key says ``bad``: the partition is the same
byte for byte as the numpy path's (``tests/test_bin_kernel.py``).

Keys: ``(block << 16) | type`` as uint32 (grids of up to 65534 blocks) or uint64, with
the block bits all set for "bad" and all but the lowest for "slow".
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ..core.errors import AvrclError, OpenCLUnavailable
from ..core.grid import Grid, float32_bounds, float32_margin
from ..core.hostmem import huge_empty
from ..core.segments import SEGMENT_DTYPE
from ..ocl import OpenclProcessing, Runtime

log = logging.getLogger(__name__)

_SOURCES = ("bin.cl",)
# Records per work-item (the kernel's vector width) and work-items per group: whole
# groups over the chunk, the kernel clamps its loads.
_LANES = 8
_GROUP = 64


def _block_index(x: np.ndarray, lo: float, edge: float) -> np.ndarray:
    """The host's block coordinate of float32 ``x`` on one axis, before clamping
    (``assign_blocks_exact``: floor of the float64 quotient)."""
    return np.floor((x.astype(np.float64) - lo) / edge)


def block_thresholds(grid: Grid) -> np.ndarray:
    """Per axis, ``nb + 1`` float32 thresholds: ``-inf``, then for each block j > 0 the
    smallest float32 ``x`` the host puts in block j or above, then ``+inf``.

    The host's block coordinate is a non-decreasing function of ``x`` (a rounded
    difference, a rounded quotient by a positive edge, a floor), so ``x`` is in block
    j or above exactly when ``x >= T[j]``. Found from ``lo + j * edge`` by stepping one
    float32 at a time until ``T[j]`` is in and the float32 below it is not.
    """
    out = []
    up, down = np.float32(np.inf), np.float32(-np.inf)
    for a in range(3):
        lo, e, nb = float(grid.lo[a]), float(grid.block_edge), int(grid.n_blocks[a])
        j = np.arange(1, nb, dtype=np.float64)
        x = (lo + j * e).astype(np.float32)
        for _ in range(1 << 12):
            inside = _block_index(x, lo, e) >= j
            below = np.nextafter(x, down)
            lower = inside & (_block_index(below, lo, e) >= j)
            if not (lower | ~inside).any():
                break
            x = np.where(~inside, np.nextafter(x, up), np.where(lower, below, x))
        else:
            raise AvrclError(f"block thresholds of axis {a} did not converge")
        t = np.concatenate(([down], x, [up])).astype(np.float32)
        if not np.all(t[1:] > t[:-1]):
            raise AvrclError(f"blocks of axis {a} are narrower than float32 resolves")
        out.append(t)
    return np.concatenate(out)


# The kernel's nearest-plane estimate must err by less than half a block; the float32
# rounding bound of grid.float32_margin (in blocks) is held far below that.
_MAX_ESTIMATE_ERROR = 0.25
# Blocks along an axis up to which the kernel counts thresholds instead of gathering.
COUNT_MAX_BLOCKS = 16


class BinKernel(OpenclProcessing):
    """Block keys of chunks of records for one grid and bounds, on one device.

    ``rt``: the OpenCL runtime. ``lo``, ``hi``: the validity bounds (world frame,
    closed; inside the grid). ``gather``: the kernel's block search, gathering
    thresholds (True) or counting them (False); default by the grid (counting up to 16
    blocks an axis).
    """

    kernel_files = _SOURCES

    def __init__(self, rt: Runtime, grid: Grid, lo: np.ndarray, hi: np.ndarray, *,
                 gather: bool | None = None) -> None:
        import pyopencl as cl

        eps = float32_margin(grid)
        if eps is None or eps > _MAX_ESTIMATE_ERROR:
            raise AvrclError(
                "the OpenCL block test works in float32, which cannot place these coordinates in blocks this "
                "small (they lie far from the origin for the block edge); bin on the host (binning='host' or 'auto')"
            )
        if not rt.device.single_fp_config & cl.device_fp_config.DENORM:  # type: ignore[attr-defined]
            # A device flushing subnormals would compare a coordinate of -1e-45 with a
            # bound of 0 as equal and pass an end outside the bounds as valid.
            raise AvrclError(f"{rt.info.describe()} flushes float32 subnormals; the block test needs them")
        super().__init__(rt)
        nb = tuple(int(x) for x in grid.n_blocks)
        n_blocks = nb[0] * nb[1] * nb[2]
        self.key64 = n_blocks > (1 << 16) - 2
        self.key_dtype = np.dtype(np.uint64 if self.key64 else np.uint32)
        all_bits = (1 << 48) - 1 if self.key64 else (1 << 16) - 1
        self.bad_key = all_bits << 16
        self.slow_key = (all_bits - 1) << 16
        l32, h32 = float32_bounds(lo, hi)
        params = np.zeros(10, np.float32)
        params[0:3], params[3:6] = l32, h32
        params[6:9] = np.asarray(grid.lo, np.float64).astype(np.float32)
        params[9] = np.float32(1.0 / float(grid.block_edge))
        self._params = self.constant(params)
        self._thr = self.constant(block_thresholds(grid))
        # Counting thresholds (vector comparisons with a broadcast) is cheaper than one
        # gather while an axis has few blocks; the count's cost grows with the blocks and
        # the two are even by the time an axis has tens of them (docs/performance.md,
        # "Design measurements").
        self.gather = max(nb) > COUNT_MAX_BLOCKS if gather is None else bool(gather)
        # Its own kernel object: arguments are per object, and partitions may run at once.
        self.kernel = self.get_kernel("block_keys", {"AVR_KEY64": int(self.key64), "AVR_GATHER": int(self.gather)})
        self._nb = tuple(np.int32(x) for x in nb)
        # Two sets of host outputs used in turn: one call's keys stay valid while the
        # next call runs (the partition computes them a chunk ahead, on its reading thread).
        self._outs = [(np.empty(0, self.key_dtype), np.empty(0, self.key_dtype)) for _ in range(2)]
        self._turn = 0
        self._dev_keys: Any = None
        self._dev_keys2: Any = None
        self._dev_n = 0
        self._staging: Any = None  # device copy of a chunk not aligned for USE_HOST_PTR
        self._staging_bytes = 0
        self.align = max(SEGMENT_DTYPE.itemsize, int(self.rt.device.mem_base_addr_align) // 8)

    @property
    def constant_args(self) -> tuple[Any, ...]:
        """The kernel's constant arguments after ``(records, n)``: the parameter buffer
        (float32 bounds, grid origin, 1 / block edge), the thresholds buffer and the
        blocks per axis, for launching a variant of ``kernels/bin.cl`` on the same inputs."""
        return (self._params, self._thr, *self._nb)

    def keys(self, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(key, key2)`` of ``segs`` (contiguous SEGMENT_DTYPE records; see
        ``kernels/bin.cl``), in buffers reused by the next call but one. A failure of
        the device (out of resources, say) raises :class:`OpenCLUnavailable`. One
        thread at a time."""
        import pyopencl as cl

        try:
            return self._keys_of(segs)
        except cl.Error as exc:
            raise OpenCLUnavailable(f"{self.rt.info.describe()}: the block test failed: {exc}") from exc

    def _keys_of(self, segs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import pyopencl as cl

        n = len(segs)
        if segs.dtype != SEGMENT_DTYPE or not segs.flags.c_contiguous:
            raise ValueError("BinKernel.keys takes contiguous SEGMENT_DTYPE records")
        t = self._turn
        if n == 0:
            return self._outs[t][0][:0], self._outs[t][1][:0]
        self._turn = 1 - t
        items = -(-n // _LANES)
        glob = -(-items // _GROUP) * _GROUP
        if glob * _LANES > self._dev_n:
            self._dev_n = glob * _LANES
            nbytes = self._dev_n * self.key_dtype.itemsize
            self._dev_keys = cl.Buffer(self.rt.context, cl.mem_flags.WRITE_ONLY, nbytes)
            self._dev_keys2 = cl.Buffer(self.rt.context, cl.mem_flags.WRITE_ONLY, nbytes)
        if len(self._outs[t][0]) < n:
            self._outs[t] = (huge_empty(self._dev_n, self.key_dtype), huge_empty(self._dev_n, self.key_dtype))
        # The records as they are when aligned as the device asks (the readers' buffers
        # are: avrcl.core.hostmem.aligned_empty): a buffer made on the host's memory once
        # the chunk is read (zero-copy on CPU devices, one upload elsewhere), released
        # before the reader reuses it. Otherwise one copy to a device buffer.
        if segs.ctypes.data % self.align == 0:
            src = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY | cl.mem_flags.USE_HOST_PTR, hostbuf=segs)
        else:
            if segs.nbytes > self._staging_bytes:
                self._staging = cl.Buffer(self.rt.context, cl.mem_flags.READ_ONLY, segs.nbytes)
                self._staging_bytes = segs.nbytes
            cl.enqueue_copy(self.rt.queue, self._staging, segs)
            src = None
        try:
            args = [self._staging if src is None else src, np.uint32(n), self._params, self._thr, *self._nb,
                    self._dev_keys, self._dev_keys2]
            self.kernel.set_args(*args)
            ev = self.profile(cl.enqueue_nd_range_kernel(self.rt.queue, self.kernel, (glob,), (_GROUP,)))
            out, out2 = self._outs[t][0][:n], self._outs[t][1][:n]
            cl.enqueue_copy(self.rt.queue, out2, self._dev_keys2, wait_for=[ev], is_blocking=False)
            cl.enqueue_copy(self.rt.queue, out, self._dev_keys, wait_for=[ev], is_blocking=True)
        finally:
            if src is not None:
                src.release()
        return out, out2
