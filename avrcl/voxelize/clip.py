"""Clip line segments to the voxels of one block: the voxelizer's first step.

Each segment of a block's list is clipped to the block's box and split at every
voxel face it crosses (Amanatides & Woo's 3D DDA), giving one *subsegment* per voxel
it passes through with nonzero length. Subsegments are grouped by voxel (voxel ids
ascending; within a voxel, in input segment order) with CSR offsets over the
non-empty voxels, so that the lighting kernel loops over each voxel's pieces.

Frames and rules, the pieces' container and the float64 reference the tests compare
with (:func:`avrcl.voxelize.pieces.clip_reference`) are in :mod:`avrcl.voxelize.pieces`;
:class:`Clipper` runs on OpenCL in float32 with block-relative coordinates.

The chain of :meth:`Clipper.clip_device`: the pieces ``(voxel, seg, length)`` are
made in input segment order, grouped by voxel with a *stable* sort (so that within a
voxel they keep that order), and the CSR heads and the per-piece gather (tangent,
radius, type, material) follow. Two chains, chosen per device:

* CPU devices (whose buffers are host memory) with 16-bit voxel ids (``B <= 40``):
  each segment is walked once, into slots whose number per segment ``clip_bound``
  gives (an upper bound of its pieces; a host cumsum gives the starts), by
  ``clip_write_slots`` (8 segments a work-item as vectors, ``clip_write_slots_x8``,
  unless ``vector_walk=False``), which marks empty slots with :data:`SLOT_EMPTY`; then
  ``clip_group_serial`` groups them, a counting sort in one work-item (the empty slots
  dropped, the heads from the per-voxel counts), 2.3-3.4x faster than its reference,
  the host's grouping (``serial_group=False``): numpy's stable argsort of the ids as
  ``uint16`` (an O(n) LSD radix sort; the empty slots sort last), ``np.bincount`` for
  the heads, the sorted columns uploaded back. Should a segment have more pieces than
  slots (the kernel flags it), the list builder below makes the pieces instead, and
  they are grouped the same way (``single_walk=False`` always does so);
* elsewhere (GPUs, larger blocks, or ``Clipper(host_sort=False)``), on the device:
  pyopencl's ``ListOfListsBuilder`` (walk to count pieces per segment, scan, walk to
  write them), pyopencl's ``RadixSort`` by voxel id (LSD, hence stable) carrying seg
  and length, and a scan for the heads.

All give the same arrays byte for byte (tests/test_clip.py holds them to it). On PoCL
the CPU chain clips 1.6-3.1x faster (``benchmarks/bench_clip_sort.py``,
docs/performance.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.astlock import parsing
from ..core.grid import BlockKey
from ..core.segments import SEGMENT_DTYPE, make_segments
from ..ocl import OpenclProcessing, Runtime, build, build_options, load_source
from .pieces import BlockFrame, Subsegments, block_frame, grid_params

# -- OpenCL ----------------------------------------------------------------------------

_LISTS = [("voxel", np.uint32), ("seg", np.uint32), ("length", np.float32)]
_ARG_DECLS = ("__global const float *seg, float ohx, float ohy, float ohz, "
              "float olx, float oly, float olz, float thx, float thy, float thz, "
              "float tlx, float tly, float tlz, float h, int nx, int ny, int nz, int bsize")


def _split(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """float64 -> (hi, lo) float32 with hi + lo = x to about 2**-48 relative."""
    hi = x.astype(np.float32)
    return hi, (x - hi.astype(np.float64)).astype(np.float32)


@dataclass
class DeviceSubsegments:
    """:class:`Subsegments` as pyopencl arrays on the device, for the next kernel.

    Same fields and order; ``voxels`` and ``voxel_offsets`` have ``m`` and ``m + 1``
    entries. The arrays come from the clipper's memory pool, which reuses them only
    once they are garbage: later calls never overwrite a result still referenced.
    ``event``: what the last kernels writing them returned (the queue is in order).
    """

    piece_voxel: Any
    lengths: Any
    tangents: Any  # (n, 3) float32
    radii: Any
    materials: Any
    types: Any
    segments: Any
    voxel_ids: Any
    voxel_offsets: Any
    event: Any = None

    def __len__(self) -> int:
        return int(self.piece_voxel.shape[0])

    def get(self) -> Subsegments:
        """Copy to the host."""
        if len(self) == 0:
            return Subsegments.empty()
        return Subsegments(**{f: getattr(self, f).get() for f in Subsegments.__dataclass_fields__})


@dataclass
class _Compiled:
    """The clipper's own programs for one context: independent of grid and block size."""

    gather: Any    # clip_gather: per-piece tangent, radius, type, material
    bound: Any     # clip_bound: slots per segment (the host's grouping)
    write: Any     # clip_write_slots: one walk into those slots
    write8: Any    # clip_write_slots_x8: the same walk, 8 segments a work-item as vectors
    bound8: Any    # clip_bound_x8: the slots' bound, 8 segments a work-item as vectors
    group: Any     # clip_group_serial: the slots grouped by voxel in one work-item (CPUs)


@dataclass
class ListKernels:
    """pyopencl's list builder, radix sort and heads scan for one context and radix width:
    the device's chain, and on CPU devices the fallback of a single walk that overflowed."""

    builder: Any   # ListOfListsBuilder: count, scan, write of (voxel, seg, length)
    sort: Any      # RadixSort by voxel id, stable, carrying seg and length
    heads: Any     # GenericScanKernel: unique voxel ids and CSR offsets


_compiled: dict[int, _Compiled] = {}
_lists_compiled: dict[tuple[int, int], ListKernels] = {}


def _options(rt: Runtime) -> str:
    import pyopencl as cl

    extra: tuple[str, ...] = ()
    if rt.device.single_fp_config & cl.device_fp_config.CORRECTLY_ROUNDED_DIVIDE_SQRT:
        # Crossings of two axes that coincide in real arithmetic (a segment through a
        # voxel edge or corner) coincide in float only with correctly rounded division.
        extra = ("-cl-fp32-correctly-rounded-divide-sqrt",)
    return build_options({}, extra=extra)


def _compile(rt: Runtime) -> _Compiled:
    """Build (once per process and context) the clipper's own kernels (kernels/clip.cl)."""
    import pyopencl as cl

    key = rt.context.int_ptr
    if key not in _compiled:
        program = build(rt, load_source("clip.cl"), _options(rt)).program
        _compiled[key] = _Compiled(cl.Kernel(program, "clip_gather"), cl.Kernel(program, "clip_bound"),
                                   cl.Kernel(program, "clip_write_slots"), cl.Kernel(program, "clip_write_slots_x8"),
                                   cl.Kernel(program, "clip_bound_x8"),
                                   cl.Kernel(program, "clip_group_serial"))
    return _compiled[key]


def _compile_lists(rt: Runtime, radix_bits: int) -> ListKernels:
    """Build (once per process, context and radix width) pyopencl's template kernels of
    the list chain: some ten programs, which took most of a CPU worker's start-up when
    built eagerly although its single walk never needs them (docs/performance.md)."""
    from pyopencl.algorithm import ListOfListsBuilder, RadixSort
    from pyopencl.scan import GenericScanKernel

    key = (rt.context.int_ptr, int(radix_bits))
    if key in _lists_compiled:
        return _lists_compiled[key]
    options = _options(rt)
    builder = ListOfListsBuilder(
        rt.context, _LISTS, load_source("clip.cl"), _ARG_DECLS,
        count_sharing={"seg": "voxel", "length": "voxel"},
        name_prefix="avr_clip", options=options)
    # LSD radix sort is stable: within a voxel, pieces keep their segment order.
    sort = RadixSort(
        rt.context, "uint *voxel, uint *seg, float *length", key_expr="voxel[i]",
        sort_arg_names=["voxel", "seg", "length"], bits_at_a_time=radix_bits,
        options=options)
    # One pass over the sorted voxel ids: the first piece of each run of equal ids
    # opens a CSR row.
    heads = GenericScanKernel(
        rt.context, np.uint32,
        arguments="__global const uint *voxel, __global uint *voxels, "
                  "__global uint *offsets, __global uint *count",
        input_expr="(i == 0 || voxel[i] != voxel[i - 1]) ? 1 : 0",
        scan_expr="a + b", neutral="0",
        output_statement="""
            if (prev_item != item) { voxels[item - 1] = voxel[i]; offsets[item - 1] = i; }
            if (i + 1 == N) { offsets[item] = N; count[0] = item; }
            """,
        options=options)
    _lists_compiled[key] = ListKernels(builder, sort, heads)
    return _lists_compiled[key]


#: The voxel id of an empty slot of ``clip_write_slots`` (``CLIP_SLOT_EMPTY`` in
#: kernels/clip.cl): above every id of a block the host groups (``B^3 <= 64000``).
SLOT_EMPTY = 0xFFFF

#: Unused pool memory a clipper keeps for reuse at most (bytes; see :meth:`Clipper.trim`).
POOL_HELD_BYTES = 192 << 20


class Clipper(OpenclProcessing):
    """Clips a block's segments to its voxels on OpenCL (float32, block-relative).

    ``grid``: an :class:`avrcl.core.grid.Grid` or grid dict (see :func:`grid_params`);
    ``block_size`` overrides its block size. Programs are compiled once per process
    and context; each clipper keeps its device buffers in a memory pool reused
    across blocks. :meth:`clip` returns host arrays, :meth:`clip_device` pyopencl
    arrays that stay on the device. Not thread-safe (kernel arguments are shared).
    ``host_sort``: group the pieces by voxel on the host (default: on CPU devices when
    voxel ids fit 16 bits) or on the device (``False``); ``single_walk`` (with
    ``host_sort``): make the pieces in one walk into bounded slots, not with the list
    builder; ``vector_walk`` (with ``single_walk``): that walk 8 segments a work-item as
    vectors (``clip_write_slots_x8``), else one; ``serial_group`` (with ``host_sort``):
    group them with ``clip_group_serial``, one work-item on the device, else with numpy.
    The results are the same.
    """

    def __init__(self, rt: Runtime, grid: Any, block_size: int | None = None,
                 radix_bits: int = 3, work_group: int | None = None,
                 host_sort: bool | None = None, single_walk: bool = True, vector_walk: bool = True,
                 serial_group: bool = True) -> None:
        import pyopencl.array as cla
        import pyopencl.tools as cl_tools

        super().__init__(rt)
        self.grid = grid
        _, _, _, bs = grid_params(grid)
        self.block_size = int(block_size or bs)
        # voxel ids < B^3: sort only the bits they use
        self.key_bits = max(1, (self.block_size**3 - 1).bit_length())
        #: Whether the grouping by voxel runs on the host (see :meth:`clip_device`):
        #: by default on CPU devices, whose buffers are host memory, when the voxel
        #: ids fit in 16 bits (B <= 40), where numpy's stable argsort is a radix sort.
        fits = self.key_bits <= 16
        if host_sort is None:
            host_sort = bool(rt.info.is_cpu) and fits
        elif host_sort and not fits:
            raise ValueError(f"host_sort needs voxel ids of at most 16 bits (block size {self.block_size})")
        self.host_sort = bool(host_sort)
        #: With :attr:`host_sort`: walk each segment once into bounded slots
        #: (``clip_bound``, ``clip_write_slots``) instead of the list builder's two walks.
        self.single_walk = bool(single_walk)
        #: With :attr:`single_walk`: the walk's kernel takes 8 segments a work-item.
        self.vector_walk = bool(vector_walk)
        #: With :attr:`host_sort`: group the pieces with ``clip_group_serial`` (one
        #: work-item on the CPU device) rather than numpy on the host (its reference).
        self.serial_group = bool(serial_group)
        self._group_count = None  # clip_group_serial's per-voxel scratch, made at first use
        #: Whether the last single walk found a segment with more pieces than its slots
        #: (and the lists were built instead).
        self.last_walk_overflowed = False
        #: The pyopencl memory pool its device arrays come from (see :meth:`trim`).
        self.pool = cl_tools.MemoryPool(cl_tools.ImmediateAllocator(rt.queue))
        self._seg_dev = None  # device copy of the current block's segments, grown as needed
        self._count = cla.empty(rt.queue, 1, np.uint32, allocator=self.pool)
        self.radix_bits = int(radix_bits)
        self._lists: ListKernels | None = None
        # pyopencl makes its list-builder, sort and scan kernels from mako templates,
        # some at their first call: they are built and run once, under the AST lock
        # (avrcl.core.astlock), so that no later block parses beside another thread.
        with parsing():
            #: The compiled kernels (gather, bound and slot walk), shared per context; a
            #: test or benchmark may hand one clipper a copy with a kernel wrapped
            #: (``dataclasses.replace``).
            self.kernels = _compile(rt)
            self._gather_wg = self.work_group_size(self.kernels.gather, work_group)
            self._bound_wg = self.work_group_size(self.kernels.bound, work_group)
            self._write_wg = self.work_group_size(self.kernels.write, work_group)
            self._write8_wg = self.work_group_size(self.kernels.write8, work_group)
            self._bound8_wg = self.work_group_size(self.kernels.bound8, work_group)
            self._overflow = cla.empty(rt.queue, 1, np.uint32, allocator=self.pool)
            if self.host_sort and self.single_walk:
                self.clip(self._warm_segment(), (0, 0, 0))
            else:  # the device's chain needs the lists for every block: built now
                _ = self.lists

    def _warm_segment(self) -> np.ndarray:
        origin, h, _, _ = grid_params(self.grid)
        return make_segments([origin + 0.25 * h], [origin + 0.5 * h], 0.01 * h)

    @property
    def lists(self) -> ListKernels:
        """The list chain's kernels (:class:`ListKernels`), built and run once at their
        first need, under the AST lock: at construction for the device's chain; on CPU
        devices when a single walk first overflows its slots, which most jobs never see."""
        if self._lists is None:
            with parsing():
                self._lists = _compile_lists(self.rt, self.radix_bits)
                # The warm clip gets an upload buffer of its own: a block whose walk
                # overflowed is still in the clipper's, and goes on after this.
                walk, self.single_walk = self.single_walk, False
                held, self._seg_dev = self._seg_dev, None
                try:
                    self.clip(self._warm_segment(), (0, 0, 0))
                finally:
                    self.single_walk, self._seg_dev = walk, held
        return self._lists

    # -- helpers ---------------------------------------------------------------------

    def upload(self, segments: np.ndarray) -> Any:
        """Copy segments to the clipper's device buffer (reused, grown as needed);
        returns a float32 pyopencl array of 8 words per segment."""
        import pyopencl.array as cla

        seg = np.ascontiguousarray(segments, dtype=SEGMENT_DTYPE)
        words = seg.view(np.float32).reshape(-1)
        need = max(len(words), 8)
        if self._seg_dev is None or self._seg_dev.shape[0] < need:
            self._seg_dev = cla.empty(self.rt.queue, int(need * 1.25) + 8, np.float32,
                                      allocator=self.pool)
        if len(words):
            self._seg_dev[: len(words)].set(words)
        return self._seg_dev[: len(words)]

    def trim(self, max_held_bytes: int | None = None) -> None:
        """Release the memory pool's unused buffers once they exceed ``max_held_bytes``
        (default :data:`POOL_HELD_BYTES`). The pool keeps every freed buffer for reuse
        by size class, and blocks of ever other sizes kept adding classes: a worker
        grew by ~100 MB per large block (2.1 GB at 10^8 segments). Freeing only past
        the limit keeps the reuse that spares fresh memory's page faults."""
        limit = POOL_HELD_BYTES if max_held_bytes is None else int(max_held_bytes)
        if self.pool.managed_bytes - self.pool.active_bytes > limit:
            self.pool.free_held()

    def frame(self, block: BlockKey) -> BlockFrame:
        return block_frame(self.grid, block, self.block_size)

    # -- the step --------------------------------------------------------------------

    def clip_device(self, segments: np.ndarray | Any, block: BlockKey, n_segments: int | None = None,
                    wait_for: list | None = None, *, timings: dict[str, float] | None = None) -> DeviceSubsegments:
        """Clip to block ``block``; results stay on the device.

        ``segments``: a host ``SEGMENT_DTYPE`` array, or a device float32 array of
        8 words per segment (``n_segments`` of them; :meth:`upload` makes one).
        ``timings``: when given, each step is waited for and its wall seconds stored
        under ``upload``, ``build_lists``, ``sort``, ``gather_heads`` (for benchmarks:
        the steps then no longer overlap). With :attr:`host_sort`, ``sort`` is the
        host's grouping with its heads and uploads, ``gather_heads`` the gather alone.

        The chain (see the module docstring): pieces in segment order (one walk into
        bounded slots on CPU devices, else the list builder) -> stable grouping by
        voxel (the host's argsort on CPU devices, else the device's radix sort) ->
        gather and CSR heads. With :attr:`host_sort`, ``build_lists`` times the walk.
        """
        import pyopencl.array as cla

        self.trim()
        t = self._step(timings, "", time.perf_counter())
        if isinstance(segments, np.ndarray):
            seg_dev = self.upload(segments)
            t = self._step(timings, "upload", t)
            n_seg = len(segments)
        else:
            seg_dev = segments
            n_seg = int(n_segments if n_segments is not None else segments.shape[0] // 8)
        fr = self.frame(block)
        q = self.rt.queue
        if n_seg == 0 or min(fr.n) <= 0:
            return self._empty_device()
        corners = [np.float32(x) for c in (*_split(fr.origin), *_split(fr.top)) for x in c]
        if self.host_sort:
            pieces = self._walk_into_slots(seg_dev, n_seg, fr, corners, wait_for) if self.single_walk else None
            if pieces is None:  # the list builder (or a bound broken by rounding)
                lists, _ = self.lists.builder(
                    q, n_seg, seg_dev, *corners, np.float32(fr.h),
                    *(np.int32(x) for x in fr.n), np.int32(self.block_size),
                    allocator=self.pool, wait_for=wait_for)
                pieces = (lists["voxel"].lists, lists["seg"].lists, lists["length"].lists)
            t = self._step(timings, "build_lists", t)
            grouped = self.group_pieces(*pieces)
            if grouped is None:
                return self._empty_device()
            voxel, segi, length, voxels, offsets = grouped
            n = int(voxel.shape[0])
            t = self._step(timings, "sort", t)
            gathered, gevt = self._gather(seg_dev, segi, n, [])
            if timings is not None:
                gevt.wait()
                self._step(timings, "gather_heads", t)
            return DeviceSubsegments(voxel, length, *gathered, segi, voxels, offsets, event=[gevt])
        lists, evt = self.lists.builder(
            q, n_seg, seg_dev, *corners, np.float32(fr.h),
            *(np.int32(x) for x in fr.n), np.int32(self.block_size),
            allocator=self.pool, wait_for=wait_for)
        n = int(lists["voxel"].count)
        t = self._step(timings, "build_lists", t)
        if n == 0:
            return self._empty_device()
        (voxel, segi, length), evt = self.lists.sort(
            lists["voxel"].lists, lists["seg"].lists, lists["length"].lists,
            queue=q, allocator=self.pool, key_bits=self.key_bits, wait_for=[evt])
        if timings is not None:
            evt.wait()
            t = self._step(timings, "sort", t)
        gathered, gevt = self._gather(seg_dev, segi, n, [evt])
        cap = min(n, self.block_size**3)
        voxels = cla.empty(q, cap, np.uint32, allocator=self.pool)
        offsets = cla.empty(q, cap + 1, np.uint32, allocator=self.pool)
        hevt = self.lists.heads(voxel, voxels, offsets, self._count, queue=q, wait_for=[evt])
        m = int(self._count.get(queue=q)[0])  # waits for the scan
        if timings is not None:
            gevt.wait()
            self._step(timings, "gather_heads", t)
        return DeviceSubsegments(voxel, length, *gathered, segi,
                                 voxels[:m], offsets[: m + 1], event=[gevt, hevt])

    def _gather(self, seg_dev: Any, segi: Any, n: int, wait_for: list) -> tuple[tuple, Any]:
        """Enqueue clip_gather: ((tangent, radius, material, type), its event)."""
        import pyopencl.array as cla

        q = self.rt.queue
        tangent = cla.empty(q, (n, 3), np.float32, allocator=self.pool)
        radius = cla.empty(q, n, np.float32, allocator=self.pool)
        type_ = cla.empty(q, n, np.uint16, allocator=self.pool)
        material = cla.empty(q, n, np.uint16, allocator=self.pool)
        wg = self._gather_wg
        evt = self.kernels.gather(q, (-(-n // wg) * wg,), (wg,), seg_dev.data, segi.data, tangent.data, radius.data,
                             type_.data, material.data, np.uint32(n), wait_for=wait_for)
        return (tangent, radius, material, type_), evt

    def _walk_into_slots(self, seg_dev: Any, n_seg: int, fr: BlockFrame, corners: list,
                         wait_for: list | None) -> tuple[Any, Any, Any] | None:
        """One walk of every segment into bounded slots (``clip_bound``, a host cumsum,
        ``clip_write_slots``): (voxel, seg, length) per slot in segment order, the
        empty slots' voxel :data:`SLOT_EMPTY`; None when a segment had more pieces
        than its slots (then the caller builds the lists)."""
        import pyopencl.array as cla

        q = self.rt.queue
        frame = (*corners[:6], np.float32(fr.h), *(np.int32(x) for x in fr.n))
        bound = cla.empty(q, n_seg, np.uint32, allocator=self.pool)
        kernel, wg, items = ((self.kernels.bound8, self._bound8_wg, -(-n_seg // 8)) if self.vector_walk
                             else (self.kernels.bound, self._bound_wg, n_seg))
        kernel(q, (-(-items // wg) * wg,), (wg,), seg_dev.data, *frame, bound.data, np.uint32(n_seg),
               wait_for=wait_for)
        total = np.zeros(n_seg + 1, np.int64)
        np.cumsum(bound.get(queue=q), out=total[1:])
        n_slots = int(total[-1])
        if n_slots >= 1 << 32:
            return None
        start = cla.to_device(q, total.astype(np.uint32), allocator=self.pool)
        voxel = cla.empty(q, max(n_slots, 1), np.uint32, allocator=self.pool)
        segi = cla.empty(q, max(n_slots, 1), np.uint32, allocator=self.pool)
        length = cla.empty(q, max(n_slots, 1), np.float32, allocator=self.pool)
        self._overflow.fill(0, queue=q)
        kernel, wg, items = ((self.kernels.write8, self._write8_wg, -(-n_seg // 8)) if self.vector_walk
                             else (self.kernels.write, self._write_wg, n_seg))
        kernel(q, (-(-items // wg) * wg,), (wg,), seg_dev.data, *corners, np.float32(fr.h),
               *(np.int32(x) for x in fr.n), np.int32(self.block_size), start.data, voxel.data,
               segi.data, length.data, self._overflow.data, np.uint32(n_seg), wait_for=wait_for)
        self.last_walk_overflowed = bool(self._overflow.get(queue=q)[0])
        if self.last_walk_overflowed:
            return None
        return voxel[:n_slots], segi[:n_slots], length[:n_slots]

    def group_pieces(self, voxel_d: Any, seg_d: Any, length_d: Any) -> tuple[Any, Any, Any, Any, Any] | None:
        """The pieces (device arrays, segment order; slots of voxel :data:`SLOT_EMPTY`
        dropped) grouped stably by voxel: the sorted (voxel, seg, length) and the CSR
        heads (voxel_ids, voxel_offsets) as device arrays, or None when there are no
        pieces. With :attr:`serial_group` by ``clip_group_serial`` on the device, else by
        numpy on the host (the reference: the same arrays)."""
        if not self.serial_group:
            return self._group_on_host(voxel_d, seg_d, length_d)
        import pyopencl.array as cla

        q = self.rt.queue
        n = int(voxel_d.shape[0])
        nvox = self.block_size**3
        if self._group_count is None:
            self._group_count = cla.empty(q, nvox, np.uint32, allocator=self.pool)
            self._group_totals = np.zeros(2, np.uint32)
            self._group_totals_d = cla.empty(q, 2, np.uint32, allocator=self.pool)
        out = [cla.empty(q, max(n, 1), t, allocator=self.pool) for t in (np.uint32, np.uint32, np.float32)]
        ids = cla.empty(q, nvox, np.uint32, allocator=self.pool)
        offsets = cla.empty(q, nvox + 1, np.uint32, allocator=self.pool)
        self.kernels.group(q, (1,), (1,), voxel_d.data, seg_d.data, length_d.data, np.uint32(n), np.uint32(nvox),
                           self._group_count.data, *(a.data for a in out), ids.data, offsets.data,
                           self._group_totals_d.data)
        kept, m = (int(x) for x in self._group_totals_d.get(queue=q, ary=self._group_totals))
        if kept == 0:
            return None
        return out[0][:kept], out[1][:kept], out[2][:kept], ids[:m], offsets[: m + 1]

    def _group_on_host(self, voxel_d: Any, seg_d: Any, length_d: Any) -> tuple[Any, Any, Any, Any, Any] | None:
        """Group pieces by voxel on the host (CPU devices): the same order as the
        device's stable radix sort, the pieces given in segment order (slots with the
        voxel id :data:`SLOT_EMPTY` are dropped: the sort puts them last).

        numpy's stable argsort of 16-bit keys is an LSD radix sort (O(n)); the voxel
        column and the CSR heads follow from the per-voxel counts alone. Returns the
        sorted (voxel, seg, length) and (voxel_ids, voxel_offsets) as device arrays,
        or None when there are no pieces.
        """
        import pyopencl.array as cla

        q = self.rt.queue
        key = voxel_d.get(queue=q).astype(np.uint16)
        order = np.argsort(key, kind="stable")
        counts = np.bincount(key, minlength=1)[:SLOT_EMPTY]
        ids = np.flatnonzero(counts).astype(np.uint32)
        rows = counts[ids]
        offsets = np.zeros(len(ids) + 1, np.uint32)
        np.cumsum(rows, out=offsets[1:])
        n = int(offsets[-1])
        if n == 0:
            return None
        order = order[:n]
        seg = seg_d.get(queue=q)[order]
        length = length_d.get(queue=q)[order]

        def dev(a: np.ndarray) -> Any:
            return cla.to_device(q, a, allocator=self.pool)

        return (dev(np.repeat(ids, rows)), dev(seg), dev(length), dev(ids), dev(offsets))

    def _step(self, timings: dict[str, float] | None, name: str, t0: float) -> float:
        """With ``timings``: finish the queue, store the seconds since ``t0`` under ``name``
        (unless empty) and return now; without, nothing waits."""
        if timings is None:
            return t0
        self.rt.queue.finish()
        t = time.perf_counter()
        if name:
            timings[name] = t - t0
        return t

    def clip(self, segments: np.ndarray, block: BlockKey) -> Subsegments:
        """Clip a block's segments (``SEGMENT_DTYPE``) to block ``block``; host arrays."""
        return self.clip_device(segments, block).get()

    def _empty_device(self) -> DeviceSubsegments:
        import pyopencl.array as cla

        q = self.rt.queue
        e = Subsegments.empty()
        return DeviceSubsegments(**{f: cla.to_device(q, getattr(e, f), allocator=self.pool)
                                    for f in Subsegments.__dataclass_fields__})
