"""The renderer's host wrapper: one store's region loaded once, many frames evaluated and ray cast.

:class:`Renderer` (an :class:`~avrcl.ocl.OpenclProcessing`) reads the store's blocks for a region
once, uploads their coefficients once, and per frame uploads only the per-block basis and the
style table; it runs ``kernels/evaluate.cl`` then ``kernels/raycast.cl`` (world frame).
:func:`render` is the one-frame entry point.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from ..core.camera import DEFAULT_VIEW_DIRECTION, Camera, frame_box
from ..core.errors import SceneError
from ..core.sh import real_sh
from ..ocl import OpenclProcessing, Runtime
from .evaluate import block_view_vectors, step_ratio, style_arrays
from .programs import PACKETS, SCALAR, RenderKernels, launch_items
from .programs import finish_compiling as _finish_compiling
from .programs import float4 as _f4
from .programs import int4 as _i4
from .raycast import premultiplied_background
from .result import RenderResult
from .settings import AREA_FLOOR, MAX_PER_VOXEL_ORDER, RenderSettings
from .volume import RegionData, choose_level, corner_bits, grid_of, leap_distances, load_region, region_voxels

#: Edge of the bricks the device volume is stored in (evaluate.cl, raycast.cl).
BRICK = 4


def _bricks(dims: np.ndarray) -> np.ndarray:
    """Bricks per axis (x, y, z) of a region padded by one voxel on every side."""
    return -(-(np.asarray(dims, dtype=np.int64) + 2) // BRICK)


def _event_ms(ev: Any) -> float:
    try:
        return (ev.profile.end - ev.profile.start) * 1e-6
    except Exception:  # profiling info unavailable (no PROFILING queue)
        return float("nan")


class Renderer(OpenclProcessing):
    """Host wrapper of both stages for one store: load a region once, render many frames.

    ``store``: an opened store (:func:`avrcl.store.open_store`). ``rt``: the OpenCL
    runtime, resolved by the caller's entry point. The loaded region, its device
    buffers and the RGBA volume are kept until a frame asks for another level or region.
    ``value_dtype``: coefficient values on the device, see :func:`load_region` ("auto":
    as stored). The kernel reads float16 values with ``vload_half``, or on a CPU device
    (where that is a library call per value) converts their bits with integer operations
    (``evaluate.cl``); either gives the exact value, so both equal widening on the host,
    which costs a first image more (a copy of every coefficient, and twice their
    float16 bytes on the device) than the conversion costs a frame
    (docs/performance.md, "Design measurements"). ``explicit_vectors``: the kernels' forms
    in explicit vectors, faster where work-items are threads of a CPU (PoCL does not
    vectorise across work-items around a loop): ray casting 8 pixels a work-item
    (``avr_raycast_x8``, the same image bit for bit) and float16 coefficient rows summed 8
    at a time (``AVR_ROW_VECTORS``, a few ulp of the row's sum); None: on CPU devices only.
    ``compile_behind``: where PoCL has just compiled the render program from source (a
    cold kernel cache), the first frames are drawn by the scalar ray caster, which PoCL
    compiles for its work-group size in about half the time of the packets (0.2 against
    0.4 s), the same image bit for bit, while a thread compiles the packets for the frames
    after them (:meth:`finish_compiling` waits for it).
    """

    def __init__(self, store: Any, rt: Runtime, *, verify: bool = True,
                 work_group: int | None = None,
                 value_dtype: Literal["auto", "stored", "float32"] = "auto",
                 explicit_vectors: bool | None = None, compile_behind: bool = True) -> None:
        super().__init__(rt)
        self.store = store
        self.verify = verify
        self.value_dtype = value_dtype
        self.kernels = RenderKernels(rt, explicit_vectors, work_group)
        self.compile_behind = compile_behind
        #: The ray-casting kernel the last frame was drawn with.
        self.last_raycast_kernel: str | None = None
        self.region: RegionData | None = None
        self._dev: dict[str, Any] = {}
        self._volume_dtype: str | None = None
        self._sh_tables: dict[int, Any] = {}
        self._leap_for: RegionData | None = None  # the region the leaps were made for
        self._leap_key: bytes | None = None  # and its visible line types
        self._leap_buf: Any = None
        self._corner_buf: Any = None  # their voxels' corner cubes (corner_bits), for the packets
        self._image: tuple[tuple[int, int], Any] | None = None  # (width, height), device image

    @property
    def explicit_vectors(self) -> bool:
        return self.kernels.explicit_vectors

    @explicit_vectors.setter
    def explicit_vectors(self, value: bool) -> None:
        self.kernels.explicit_vectors = bool(value)

    @property
    def work_group(self) -> int | None:
        return self.kernels.work_group

    @work_group.setter
    def work_group(self, value: int | None) -> None:
        self.kernels.work_group = value

    @property
    def _is_cpu(self) -> bool:
        return self.kernels.is_cpu

    # -- programs -------------------------------------------------------------------

    def _kernel(self, name: str, defines: dict[str, int]) -> Any:
        return self.kernels.kernel(name, defines)

    def _defines(self, order: int, ntypes: int, nch: int, half_values: bool, per_voxel: bool,
                 settings: RenderSettings) -> dict[str, int]:
        return self.kernels.defines(order, ntypes, nch, half_values, per_voxel, settings)

    def _region_defines(self, region: RegionData, camera: Camera, settings: RenderSettings) -> dict[str, int]:
        return self._defines(region.order, len(region.types), region.nch, region.value.dtype == np.float16,
                             settings.evaluation == "voxel" and not camera.orthographic, settings)

    def _manifest_defines(self, settings: RenderSettings) -> dict[str, int]:
        """The program's defines for a perspective render of ``settings``, from the manifest."""
        half = self.value_dtype in ("auto", "stored") and str(getattr(self.store, "precision", "")) == "float16"
        return self._defines(int(self.store.sh_order), len(self.store.types), len(self.store.channels), half,
                             settings.evaluation == "voxel", settings)

    def warm(self, settings: RenderSettings | None = None) -> None:
        """Build the evaluation and ray-casting kernels a perspective render of this store
        with ``settings`` runs, from the manifest alone (nothing is loaded), and launch each
        once over nothing: ``avrcl preprocess`` does it once the store is complete, so that
        a first render after it finds them in PoCL's cache, compiled for their work-group
        sizes too, instead of compiling them on its path."""
        self.kernels.warm(self._manifest_defines(settings or RenderSettings()), self.raycast_kernel_name(None))

    def finish_compiling(self) -> None:
        """Wait for the threads compiling ray packets behind first frames in this process,
        if any run (``compile_behind``): the frames after this call take the packets."""
        _finish_compiling()

    def raycast_kernel_name(self, region: RegionData | None) -> str:
        """The ray-casting kernel for ``region`` (None: a region of any size below 2^31
        voxels): the packets with ``explicit_vectors``, but the scalar kernel where the
        packets' 32-bit offsets would not reach."""
        packets = self.explicit_vectors
        if region is not None:
            packets = packets and int(np.prod(_bricks(region.dims))) * BRICK**3 < 2**31
        return PACKETS if packets else SCALAR

    def _sh_constants(self, order: int) -> Any:
        """Device copy of the SH recurrence constants evaluate.cl's real_sh reads (once per order)."""
        from ..core.sh import legendre_constants

        if order not in self._sh_tables:
            ra, rb, qmm = legendre_constants(order)
            self._sh_tables[order] = self._buffer(np.concatenate([ra.ravel(), rb.ravel(), qmm]).astype(np.float32))
        return self._sh_tables[order]

    def _buffer(self, arr: np.ndarray, in_place: bool = False) -> Any:
        """A read-only device copy of ``arr``.

        ``in_place``: on a CPU device, let the buffer use ``arr``'s memory (no copy; the
        caller keeps ``arr`` unchanged and alive, as :class:`RegionData` does).
        """
        import pyopencl as cl

        mf = cl.mem_flags
        a = np.ascontiguousarray(arr)
        if a.nbytes == 0:  # OpenCL has no empty buffers
            a = np.zeros(1, dtype=a.dtype)
        if in_place and self._is_cpu:
            # pyopencl keeps a reference to hostbuf for the buffer's lifetime
            return cl.Buffer(self.rt.context, mf.READ_ONLY | mf.USE_HOST_PTR, hostbuf=a)
        return cl.Buffer(self.rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)

    # -- region ---------------------------------------------------------------------

    def level_and_region(self, settings: RenderSettings) -> tuple[int, np.ndarray, np.ndarray]:
        level = settings.level if settings.level is not None else choose_level(
            self.store, settings.roi, settings.max_voxels)
        if not 0 <= level < int(self.store.levels):
            raise SceneError(f"level {level} not in the store's 0..{int(self.store.levels) - 1}")
        lo, hi = region_voxels(grid_of(self.store, level), settings.roi)
        return level, lo, hi

    def _entries_estimate(self, settings: RenderSettings) -> int | None:
        """The entry count of the region ``settings`` loads, as far as the evaluation's
        compile ahead needs it (which side of 2^16 its grid is on), from the manifest: an
        entry is a voxel with one or more line types, so a block holds at least its largest
        type's voxel count and at most their sum. None where the bounds straddle 2^16 (or lie
        just under it) or a region of interest cuts the level."""
        if settings.roi is not None:
            return None
        try:
            level = self.level_and_region(settings)[0]
            per_block: dict[tuple[int, ...], list[int]] = {}
            for r in self.store.blocks(level):
                per_block.setdefault(tuple(r.block), []).append(int(r.voxels))
        except Exception:  # noqa: BLE001 - only a hint; the load meets and reports any problem
            return None
        least = sum(max(v) for v in per_block.values())
        most = sum(sum(v) for v in per_block.values())
        # the grid is launch_items(n, wg), wg <= 256: n just under 2^16 may round up past it
        known = (least >= 2**16) == (most >= 2**16) and not (2**16 - 256 < least < 2**16 or 2**16 - 256 < most < 2**16)
        return least if known else None

    def prepare(self, settings: RenderSettings) -> float:
        """Load and upload the region ``settings`` asks for, unless loaded; returns ms spent."""
        import pyopencl as cl

        level, lo, hi = self.level_and_region(settings)
        key = (level, tuple(lo.tolist()), tuple((hi - lo).tolist()), settings.cell_size)
        if self.region is not None and self.region.key() == key and self._volume_dtype == settings.volume_dtype:
            return 0.0
        t0 = time.perf_counter()
        if self.region is None or self.region.key() != key:
            self.region = None
            self._dev = {}
            vdt = self.value_dtype
            if vdt == "auto":
                vdt = "stored"
            region = load_region(self.store, level, lo, hi, settings.cell_size, self.verify, value_dtype=vdt)
            self._dev = {
                "entry_voxel": self._buffer(region.entry_voxel, in_place=True),
                "entry_block": self._buffer(region.entry_block, in_place=True),
                "entry_slot": self._buffer(region.entry_slot, in_place=True),
                "offsets": self._buffer(region.offsets, in_place=True),
                "lm": self._buffer(region.lm, in_place=True),
                "value": self._buffer(region.value, in_place=True),
                "coef_scale": self._buffer(region.coef_scale),
            }
            self.region = region
        region = self.region
        nvox = int(np.prod(_bricks(region.dims))) * BRICK**3  # padded, bricked (evaluate.cl)
        itemsize = 2 if settings.volume_dtype == "float16" else 4
        vol = cl.Buffer(self.rt.context, cl.mem_flags.READ_WRITE, size=max(1, nvox * 4 * itemsize))
        # Zero once: every frame rewrites exactly the entries, all other voxels stay empty.
        cl.enqueue_fill_buffer(self.rt.queue, vol, np.uint8(0), 0, max(1, nvox * 4 * itemsize)).wait()
        self._dev["volume"] = vol
        self._volume_dtype = settings.volume_dtype
        return (time.perf_counter() - t0) * 1e3

    def default_camera(self, settings: RenderSettings, width: int = 512, height: int = 512,
                       projection: str = "perspective", direction: Sequence[float] = DEFAULT_VIEW_DIRECTION,
                       fov_deg: float = 30.0) -> Camera:
        """A camera framing the region ``settings`` selects (its grid bounding box)."""
        level, lo, hi = self.level_and_region(settings)
        g = grid_of(self.store, level)
        return frame_box(g.lo + lo * g.h, g.lo + hi * g.h, width=width, height=height,
                         projection=projection, direction=direction, fov_deg=fov_deg)  # type: ignore[arg-type]

    # -- stages ---------------------------------------------------------------------

    def evaluate(self, camera: Camera, settings: RenderSettings) -> tuple[float, float]:
        """Stage 1 into the device volume; returns (wall ms, kernel ms)."""

        region = self.region
        assert region is not None, "prepare() first"
        t0 = time.perf_counter()
        if region.n_entries == 0:
            return (time.perf_counter() - t0) * 1e3, 0.0
        scale, tint = style_arrays(region, settings)
        per_voxel = settings.evaluation == "voxel" and not camera.orthographic
        if camera.orthographic:
            basis = real_sh(camera.view_vectors(np.zeros((1, 3))), region.order)
        elif per_voxel:
            basis = np.zeros((1, (region.order + 1) ** 2))
        else:
            basis = real_sh(block_view_vectors(region, camera), region.order)
        nc = basis.shape[1]  # rows padded to whole float16s (evaluate.cl: AVR_NC_PAD)
        basis = np.pad(basis, ((0, 0), (0, -nc % 16)))
        tints = np.zeros((len(region.types), 4), np.float32)
        tints[:, :3] = tint
        curve = np.array(settings.transfer.curve, dtype=np.float32)
        if per_voxel and region.order > MAX_PER_VOXEL_ORDER:
            raise SceneError(f"per-voxel evaluation supports SH order <= {MAX_PER_VOXEL_ORDER} (a private "
                             f"array of (L+1)^2 floats per work-item); the store has order {region.order}")
        k = self._kernel("avr_evaluate", self._region_defines(region, camera, settings))
        d = self._dev
        n = region.n_entries
        wg = min(self.work_group_size(k, self.work_group), 256)
        gsize = launch_items(n, wg)
        ev = k(self.rt.queue, (gsize,), (wg,),
               d["entry_voxel"], d["entry_block"], d["entry_slot"], d["offsets"], d["lm"], d["value"], d["coef_scale"],
               self._buffer(basis.astype(np.float32)), np.int32(not camera.orthographic),
               self._sh_constants(region.order),
               _f4(camera.eye), _f4(region.origin), np.float32(region.h),
               np.uint32(region.dims[0]), np.uint32(region.dims[1]),
               self._buffer(scale.astype(np.float32)), self._buffer(tints),
               np.float32(settings.transfer.scale), self._buffer(curve), np.int32(len(curve)),
               np.float32(AREA_FLOOR * 1.5 * region.h**2), np.float32(step_ratio(settings)), np.uint32(n),
               d["volume"])
        self.profile(ev).wait()
        return (time.perf_counter() - t0) * 1e3, _event_ms(ev)

    def _skipping(self, region: RegionData, visible: np.ndarray, corners: bool) -> tuple[Any, Any]:
        """The device copies of the macro cells' leaps (:func:`leap_distances`) of the line
        types ``visible`` shows and, with ``corners``, of their voxels' corner cubes
        (:func:`corner_bits`, else None); kept while the region and the visible types stay."""
        key = visible.tobytes()
        if self._leap_for is not region or self._leap_key != key:
            occupied = region.cells[visible].any(axis=0) if visible.any() else np.zeros(region.cells.shape[1:], bool)
            self._leap_buf = self._buffer(leap_distances(occupied))
            self._leap_for, self._leap_key, self._corner_buf = region, key, None
        if corners and self._corner_buf is None:
            voxels = region.entry_voxel  # every entry holds a type: all of them where all are shown
            if not visible.all():
                voxels = voxels[(region.entry_slot[:, visible] < region.n_slots).any(axis=1)]
            self._corner_buf = self._buffer(corner_bits(voxels, region.dims))
        return self._leap_buf, self._corner_buf

    def raycast(self, camera: Camera, settings: RenderSettings) -> tuple[np.ndarray, float, float]:
        """Stage 2: the image (H, W, 4) float32 from the device volume; (image, wall ms, kernel ms)."""
        import pyopencl as cl

        region = self.region
        assert region is not None, "prepare() first"
        t0 = time.perf_counter()
        scale, _ = style_arrays(region, settings)
        right, up, fwd = camera.frame()
        pitch = camera.pixel_pitch
        W, H = camera.width, camera.height
        if self._image is None or self._image[0] != (W, H):  # kept: a new 4 MB buffer's first
            # writes fault its pages in, 3 ms of a 512x512 frame; both kernels write every pixel
            self._image = (W, H), cl.Buffer(self.rt.context, cl.mem_flags.WRITE_ONLY, size=W * H * 16)
        img_buf = self._image[1]
        name = self.raycast_kernel_name(region)
        defines = self._region_defines(region, camera, settings)
        behind = name == PACKETS and self.compile_behind and not self.kernels.packets_ready(defines)
        if behind:  # the scalar kernel, the same image, while the packets compile
            name = SCALAR
        packets = name == PACKETS
        cells, corners = self._skipping(region, scale > 0, packets)
        k = self._kernel(name, defines)
        local = (8, 8) if self.work_group_size(k) >= 64 else None
        cols = -(-W // 8) if packets else W  # work-items along a row: 8 pixels each with packets
        gsize = (-(-cols // 8) * 8, -(-H // 8) * 8) if local else (cols, H)
        cz, cy, cx = region.cells.shape[1:]
        ev = k(self.rt.queue, gsize, local,
               self._dev["volume"], _i4(region.dims), _f4(region.origin), np.float32(region.h),
               cells, _i4((cx, cy, cz)), np.int32(region.cell_size), *((corners,) if packets else ()),
               _f4(camera.eye), _f4(right * pitch), _f4(up * pitch), _f4(fwd), np.int32(camera.orthographic),
               np.int32(W), np.int32(H), np.float32(settings.step), np.float32(settings.alpha_stop),
               _f4(premultiplied_background(settings)), img_buf)
        self.profile(ev)
        img = np.empty((H, W, 4), dtype=np.float32)
        cl.enqueue_copy(self.rt.queue, img, img_buf, wait_for=[ev])
        self.last_raycast_kernel = name
        if behind:  # the image is done: the packets compile while the caller looks at it
            self.kernels.compile_packets_behind(defines)
        return img, (time.perf_counter() - t0) * 1e3, _event_ms(ev)

    def volume(self) -> np.ndarray:
        """The device RGBA volume as float32 (nz, ny, nx, 4), without its padding.

        Premultiplied, opacity corrected for the step of the last :meth:`evaluate`.
        """
        import pyopencl as cl

        region = self.region
        assert region is not None, "prepare() first"
        nx, ny, nz = (int(x) for x in region.dims)
        dt = np.float16 if self._volume_dtype == "float16" else np.float32
        bx, by, bz = (int(b) for b in _bricks(region.dims))
        B = BRICK
        raw = np.empty((bz, by, bx, B, B, B, 4), dtype=dt)
        cl.enqueue_copy(self.rt.queue, raw, self._dev["volume"])
        full = raw.transpose(0, 3, 1, 4, 2, 5, 6).reshape(bz * B, by * B, bx * B, 4)
        return full[1 : nz + 1, 1 : ny + 1, 1 : nx + 1].astype(np.float32)

    def render(self, camera: Camera | None = None, settings: RenderSettings | None = None) -> RenderResult:
        """Both stages for one frame; ``camera`` None frames the region from the default direction."""
        settings = settings or RenderSettings()
        ahead = None
        if self.region is None:  # the program, the evaluation and a first ray caster compile while the region loads
            ahead = self.kernels.compile_ahead(self._manifest_defines(settings), self.raycast_kernel_name(None),
                                               self.compile_behind, self._entries_estimate(settings))
        try:
            load_ms = self.prepare(settings)
        finally:
            if ahead is not None:
                ahead.join()
        camera = camera or self.default_camera(settings)
        ev_ms, ev_k = self.evaluate(camera, settings)
        img, rc_ms, rc_k = self.raycast(camera, settings)
        region = self.region
        assert region is not None
        path = getattr(self.store, "path", None)
        return RenderResult(
            image=img, camera=camera, settings=settings, level=region.level,
            region_lo=tuple(int(x) for x in region.lo), region_dims=tuple(int(x) for x in region.dims),
            timings={"load_ms": load_ms, "evaluate_ms": ev_ms, "raycast_ms": rc_ms,
                     "evaluate_kernel_ms": ev_k, "raycast_kernel_ms": rc_k},
            store_path=str(path) if path is not None else None, device=self.rt.info.describe())


def render(store: Any, camera: Camera | None = None, settings: RenderSettings | None = None,
           rt: Runtime | None = None) -> RenderResult:
    """One frame of ``store`` (an opened store or a path) on ``rt``; an entry point, so
    None resolves the default device (:func:`avrcl.ocl.get_runtime`)."""
    from ..ocl import get_runtime

    if isinstance(store, str | Path):
        from ..store import open_store

        store = open_store(store)
    return Renderer(store, rt if rt is not None else get_runtime()).render(camera, settings)
