"""The per-process voxelizer: clip, light and project one block's segments of one type.

:class:`Voxelizer` holds a scene's compiled programs and device buffers for one grid;
:func:`voxelizer_for` keeps one per process and (scene, grid, runtime), so each worker
compiles once and reuses it for every block. :func:`resolve_method` names the lighting
path a scene takes; :func:`channel_names` the store channels it writes.
"""

from __future__ import annotations

import math
import threading
from functools import lru_cache

import numpy as np

from ..core.grid import BlockKey, Grid
from ..core.scene import Scene, features
from ..ocl import Runtime

CHANNEL_NAMES_GREY = ("area", "colour_area", "optical_depth")
CHANNEL_NAMES_RGB = ("area", "colour_area_r", "colour_area_g", "colour_area_b", "optical_depth")


def channel_names(scene: Scene) -> tuple[str, ...]:
    """The store channels a scene's voxels carry: area, colour area (grey, or r, g, b),
    optical depth."""
    return CHANNEL_NAMES_GREY if features(scene).channels == 1 else CHANNEL_NAMES_RGB


def resolve_method(scene: Scene) -> str:
    """"sampled" or "funk-hecke": Funk-Hecke is exact only with headlights (and ambient)."""
    f = features(scene)
    if scene.sh.method == "funk-hecke" and not f.headlight_only:
        from ..core.errors import SceneError

        raise SceneError("the Funk-Hecke path needs headlights only (every directional light eye-fixed "
                         "along the view); use method 'sampled' or 'auto' for world-fixed lights")
    if scene.sh.method == "auto":
        return "funk-hecke" if f.headlight_only else "sampled"
    return scene.sh.method


#: Scenes whose colour's odd part is of order 1 (diffuse under world lights, no specular)
#: take it in closed form and sample the even part on the hemisphere; False samples the
#: whole sphere and fits every order (the earlier path, for comparison).
ODD_CLOSED_FORM = True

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
        from ..core import sh as shm
        from ..core.sphere import hemisphere, octahedron_samples
        from .clip import Clipper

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
        self.odd_linear = False
        if self.method == "sampled":
            from .light_kernel import LightKernel

            full = octahedron_samples(scene.sh.subdivisions)
            #: Colour's odd part in V in closed form (order 1): every channel sampled as its
            #: even part on the hemisphere, the odd part's l = 1 coefficients from its
            #: vector (docs/model.md, "The odd part under world lights").
            self.odd_linear = (ODD_CLOSED_FORM and self.feat.colour_odd_linear and not self.feat.colour_even
                               and order >= 1)
            self.even_samples = self.feat.colour_even or self.odd_linear
            samples = hemisphere(full) if self.even_samples else full
            fitted = len(self.even_cols) if self.even_samples else self.nc
            if fitted > len(samples):
                from ..core.errors import SceneError

                # Fewer samples than coefficients: the fit is underdetermined and the
                # measured error runs to 60-1800 % (docs/model.md).
                raise SceneError(
                    f"SH order {order} needs {fitted} coefficients but {scene.sh.subdivisions} octahedron "
                    f"subdivisions give only {len(samples)} view samples; raise --subdivisions or lower --order")
            self.light = LightKernel(self.rt, scene, samples, grid.h, dtype=scene.kernel_dtype,
                                     even_part=self.odd_linear)
            # One GEMM in the kernel's float type per block: float32 sums over <= 8192
            # samples are ~1e-6 relative, far below the truncation tolerance.
            real = np.float64 if scene.kernel_dtype == "float64" else np.float32
            self.fit = np.ascontiguousarray(
                shm.fit_matrix(scene.sh.subdivisions, order, scene.sh.fit, even=self.even_samples), dtype=real)
            self.odd_cols = np.setdiff1d(np.arange(self.nc), self.even_cols)
            # The flat SH index of each coefficient column :meth:`coefficients` returns
            # (None: all of them, in order).
            self.coeff_cols = self.even_cols if self.even_samples else None
            if self.odd_linear:  # the even orders and l = 1 (columns 1, 2, 3)
                self.coeff_cols = np.union1d(self.even_cols, np.arange(1, 4))
                self._even_at = np.searchsorted(self.coeff_cols, self.even_cols)
                self._l1_at = np.searchsorted(self.coeff_cols, np.arange(1, 4))
                # l = 1 coefficients of (pi / 8) V.m: (pi / 8)(4 pi / 3) S m, Y_1(V) = S V
                s_rows = shm.real_sh(np.eye(3), 1)[:, 1:4].T
                self._l1_of = (math.pi / 8.0) * (4.0 * math.pi / 3.0) * s_rows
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
        the full layout cost several times the GEMM itself at the default order
        (docs/performance.md, "Design measurements"), and truncation and packing need
        them only. With :attr:`odd_linear`, :attr:`coeff_cols` are the even orders (the
        GEMM of the hemisphere's samples) and l = 1 (from the colour rows' odd-part
        vectors, the samples' last 3 columns).
        """
        nvox = samples.shape[0]
        if self.odd_linear:
            ns = self.fit.shape[0]
            out = np.zeros((nvox, self.nch, len(self.coeff_cols)), dtype=self.fit.dtype)
            even = np.ascontiguousarray(samples[:, :, :ns]).reshape(nvox * self.nch, ns) @ self.fit
            out[:, :, self._even_at] = even.reshape(nvox, self.nch, -1)
            odd = samples[:, 1:-1, ns:].astype(np.float64) @ self._l1_of.T  # (nvox, channels, 3)
            out[:, 1:-1, self._l1_at] = odd
            return out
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
        order, where ``coeff_cols`` is None). Float64, or float32 where a float32
        Funk-Hecke kernel's values come back as they are (:meth:`FunkHeckeKernel.run_device`)."""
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
            # unless it crosses the by-material limit; one bincount over the segments,
            # cheap next to the kernel (docs/performance.md, "Design measurements").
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
