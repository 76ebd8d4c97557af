"""Host wrapper of ``kernels/light.cl``: per-voxel lighting over many view samples.

For each voxel of a batch (segments given as CSR: ``voxel_offsets``) and each view
direction ``V`` of a fixed sample set (world frame, unit, from the voxel towards the
eye), the kernel returns the additive channels of the shared contract in the layout
``[nvox, nch, nsamples]`` (``nch = channels + 2``: area, colour_area x channels,
optical_depth), so that projection onto spherical harmonics is one matrix product
``out.reshape(-1, nsamples) @ fit_matrix`` done by the caller.

Semantics are those of the float64 reference :func:`avrcl.voxelize.lighting.voxel_shade` with
``table_size=scene.specular_table_size, interpolation="linear"``:
``area = A``, ``colour_area = intensity * A`` (first channel only for grey scenes),
``optical_depth = tau``. The specular table *is* the reference's
:class:`avrcl.voxelize.lighting.SpecularTable` (same nodes, same values), so its own error
against the exact integral is the reference's business (``SpecularTable.error_bound``).

Forms used by the kernel (equal to the reference's in exact arithmetic)
----------------------------------------------------------------------
Reflecting ``theta -> -theta`` (``B -> -B``) leaves every average unchanged, so the
kernel works with ``lb = |L.B| >= 0``: ``alpha = atan2(lb, L.N)`` in ``[0, pi]``,
``theta0 = alpha - pi/2``, ``theta1 = pi/2``. Then

* Eq. 11 collapses to ``d = (lb + (pi - alpha) L.N) / 4``.
* With ``H' = (L.N + |V_p|, lb)`` (``= |L+V| H_p``), ``beta = atan2(lb, L.N + |V_p|)``
  lies in ``[0, alpha]``, so both limits ``u1 = pi/2 - beta`` and
  ``u0 = gamma - pi/2`` (``gamma = alpha - beta``) lie in ``[-pi/2, pi/2]``, where
  ``max(cos u, 0) = cos u``; ``cos u1 = sin beta``, ``cos u0 = sin gamma``, and
  ``|H_p| sin gamma = lb |V_p| / (|L_p| |L+V|)``. The reference's Eq. 17 form
  ``s = |H_p|^k [cos(beta) F + sin(beta) (cos^(k+1) u1 - cos^(k+1) u0)/(k+1)] / 2`` becomes
  ``s = [E0 H'_N F + lb (E1 - E2)/(k+1)] / (2 |H'|)`` with
  ``E0 = |H_p|^k``, ``E1 = |H_p|^k sin^(k+1) beta``, ``E2 = |H_p|^k sin^(k+1) gamma``,
  each one ``exp`` of a sum of logs: no trigonometry besides two ``atan2``.
* A headlight (``L = V``): ``alpha = beta = 0``, ``d = pi |V_p| / 4``,
  ``s = |V_p|^k F(-pi/2, pi/2) / 2``; the colours of all headlights are summed.

Inputs: :meth:`LightKernel.run` packs host arrays in numpy (:meth:`LightKernel.pack`, the
reference path); :meth:`LightKernel.run_device` packs the clipper's device output with
``kernels/pack.cl`` instead, so the pieces stay on the device.

Sums over a voxel's segments are compensated (Kahan within blocks of 64 and over the
blocks, ``kernels/light.cl``): each channel is within a few ulp of the sum of its
terms whatever the segment count (10^7 identical segments: 6e-8 in float32), which
needs IEEE evaluation order, so :attr:`LightKernel.build_options` never holds
fast-math options.

Degenerate cases follow the reference: ``|V_p| <= 64 ulp(1)`` of the kernel's float
type is end-on (area 0), ``|L_p| <= 64 ulp(1)`` is a light along the axis (no light).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import KernelBuildError
from ..core.scene import Scene, features, light_directions
from ..ocl import OpenclProcessing, Runtime, build, build_options, load_source, work_group_size
from .lighting import MAX_SEGMENT_COVERAGE, specular_table

if TYPE_CHECKING:
    from .clip import DeviceSubsegments

__all__ = ["LightKernel", "LightLayout", "MAT_STRIDE", "PACK_ABSENT", "PACK_INVALID", "PACK_THICK",
           "PackingKernel", "default_vector_width", "light_layout", "pack_program", "voxel_edge"]

MAT_STRIDE = 16  # reals per material row; the M_* offsets of light.cl
_SOURCES = ("avrmath.cl", "light.cl")
_PACK_SOURCES = ("avrmath.cl", "pack.cl")
#: Bits of the pack kernels' flag word (kernels/pack.cl).
PACK_INVALID, PACK_THICK, PACK_ABSENT = 1, 2, 4
#: Work-items per group of the pack kernels (a bound: capped by the device's).
_PACK_GROUP = 64


def pack_program(rt: Runtime, fp64: bool, pack_fp64: bool) -> object:
    """``kernels/pack.cl`` built for output type float64 (``fp64``) or float32, normalising
    tangents in double (``pack_fp64``) or float; built once per process and options."""
    import pyopencl as cl

    if fp64 and not pack_fp64:
        raise ValueError("float64 outputs are packed in double")
    if pack_fp64 and not rt.info.fp64:
        raise KernelBuildError(f"{rt.info.describe()} has no fp64; pack in float")
    extra: tuple[str, ...] = ()
    if rt.device.single_fp_config & cl.device_fp_config.CORRECTLY_ROUNDED_DIVIDE_SQRT:  # type: ignore[attr-defined]
        # The float packer's renormalisation then rounds like numpy's (within 1 ulp of it).
        extra = ("-cl-fp32-correctly-rounded-divide-sqrt",)
    opts = build_options({"AVR_PACK_FP64": int(pack_fp64)}, fp64=fp64, extra=extra)
    return build(rt, load_source(*_PACK_SOURCES), opts).program


def launch_1d(rt: Runtime, kernel: object, items: int, args: tuple, wait_for: list | None = None) -> object:
    """Enqueue ``kernel`` over ``items`` work-items (rounded up to whole groups; the
    kernel tests its own bound); returns the event."""
    import pyopencl as cl

    wg = max(1, min(_PACK_GROUP, work_group_size(kernel, rt)))
    kernel.set_args(*args)  # type: ignore[attr-defined]
    return cl.enqueue_nd_range_kernel(rt.queue, kernel, (-(-max(items, 1) // wg) * wg,), (wg,), wait_for=wait_for)


def voxel_edge(h: float) -> float:
    """``h``, the voxel edge (world units), as a float: finite and > 0."""
    edge = float(h)
    if not (math.isfinite(edge) and edge > 0):
        raise ValueError(f"voxel edge must be finite and > 0, got {h!r}")
    return edge


class PackingKernel(OpenclProcessing):
    """What the voxel kernels' ``run_device`` shares (:class:`LightKernel`,
    :class:`avrcl.voxelize.fh_kernel.FunkHeckeKernel`): the clipper's pieces packed on
    the device by a kernel of ``kernels/pack.cl``, which raises bits of a flag word.

    ``pack_fp64``: whether the packer normalises tangents in double (default: where the
    device has fp64). Subclasses set :attr:`fp64` (:meth:`set_float_type`) and have a
    host ``run(voxel_offsets, tangents, lengths, radii, materials)``.
    """

    def __init__(self, rt: Runtime, pack_fp64: bool | None = None) -> None:
        super().__init__(rt)
        self.pack_fp64 = bool(rt.info.fp64 if pack_fp64 is None else pack_fp64)
        self._packers: dict[str, object] = {}  # pack kernels by name, built on first use

    def launch_pack(self, name: str, items: int, args: tuple, sub: DeviceSubsegments,
                    wait_for: list | tuple = ()) -> tuple[object, np.ndarray, object]:
        """Zero the flag word, launch pack kernel ``name`` over ``items`` work-items on
        ``args`` and the flag buffer (its last argument) once ``wait_for`` and the
        clipper's events are done, and read the flag word back. Returns the pack's event,
        the host flag word (valid once the third, its read's event, is done)."""
        import pyopencl as cl

        if name not in self._packers:
            self._packers[name] = cl.Kernel(pack_program(self.rt, self.fp64, self.pack_fp64), name)
        q = self.rt.queue
        b_flags = self.buffer("flags", 4)
        zero = np.zeros(1, np.uint32)
        flags = np.zeros(1, np.uint32)
        evs = [cl.enqueue_copy(q, b_flags, zero, is_blocking=False), *wait_for]
        if sub.event is not None:
            evs.extend(sub.event if isinstance(sub.event, list) else [sub.event])
        pev = launch_1d(self.rt, self._packers[name], items, (*args, b_flags), wait_for=evs)
        fev = cl.enqueue_copy(q, flags, b_flags, wait_for=[pev], is_blocking=False)
        return pev, flags, fev

    def run_host_copy(self, sub: DeviceSubsegments) -> np.ndarray:
        """``run`` on the host copy of ``sub``: where the packer flags an invalid piece,
        ``run`` raises as it would have."""
        h = sub.get()
        return self.run(h.voxel_offsets, h.tangents, h.lengths, h.radii, h.materials)  # type: ignore[attr-defined]


@dataclass(frozen=True)
class LightLayout:
    """How a scene's directional lights are split for the kernel.

    ``world``: indices (into ``scene.lights``) of world-fixed lights, uploaded once as
    directions. ``eye``: eye-fixed lights other than headlights, uploaded once as a
    world direction per sample (:func:`avrcl.core.scene.light_directions`). ``head``:
    headlights, in closed form. ``ambient``: summed ambient light colour (3,).
    """

    world: tuple[int, ...]
    eye: tuple[int, ...]
    head: tuple[int, ...]
    ambient: tuple[float, float, float]


def light_layout(scene: Scene, *, headlight_closed_form: bool = True) -> LightLayout:
    """Split ``scene.lights``; ``headlight_closed_form=False`` treats headlights as
    general eye lights (a slower build, used to check the closed form)."""
    world, eye, head = [], [], []
    amb = np.zeros(3)
    for i, lt in enumerate(scene.lights):
        if lt.kind == "ambient":
            amb += lt.color
        elif lt.frame == "world":
            world.append(i)
        elif lt.is_headlight and headlight_closed_form:
            head.append(i)
        else:
            eye.append(i)
    return LightLayout(tuple(world), tuple(eye), tuple(head), tuple(float(x) for x in amb))  # type: ignore[arg-type]


def default_vector_width(rt: Runtime, fp64: bool) -> int:
    """Lanes per work-item: 1 on GPUs (their SIMT lanes are the work-items); on CPUs 8,
    or 16 floats where the device prefers 16-float vectors (AVX-512: one register).

    On AVX-512, float16 (one register) is faster than float8, and double16 (two
    registers) slower than double8 (docs/performance.md, "Design measurements").
    """
    if not rt.info.is_cpu:
        return 1
    if not fp64 and rt.info.preferred_vector_width_float >= 16:
        return 16
    return 8


class LightKernel(PackingKernel):
    """Lights and accumulates voxels for one scene, sample set and voxel edge.

    ``rt``: the OpenCL runtime. ``samples``: (m, 3) view directions (world, towards the
    eye), or an :class:`avrcl.core.sphere.SphereSamples` / ``HemisphereSamples`` (under
    headlights only, colour is even in V and the hemisphere suffices). ``h``: voxel
    edge (world units). ``vector_width``: lanes per work-item (1, 2, 4, 8, 16; default
    :func:`default_vector_width`). ``dtype``: the kernel's float type (default
    ``scene.kernel_dtype``). ``work_group``: override of the queried work-group size.
    ``pack_fp64``: whether :meth:`run_device` normalises tangents in double (default:
    where the device has fp64; float otherwise, within a few ulp of :meth:`pack`).
    ``even_part``: for a scene whose colour's odd part is of order 1
    (:attr:`~avrcl.core.scene.KernelFeatures.colour_odd_linear`): the samples hold the
    even part in V of every channel (so that the hemisphere suffices), and each colour
    row 3 more columns, the odd part's vector ``sum w dif lc L_p`` (the odd part itself
    is ``pi/8`` times its dot product with V; area and depth rows hold zeros there).
    Compiles once; constant inputs are uploaded once; output buffers only grow.
    """

    kernel_files = _SOURCES

    def __init__(
        self,
        rt: Runtime,
        scene: Scene,
        samples: object,
        h: float,
        vector_width: int | None = None,
        dtype: str | None = None,
        *,
        work_group: int | None = None,
        headlight_closed_form: bool = True,
        pack_fp64: bool | None = None,
        even_part: bool = False,
    ) -> None:
        super().__init__(rt, pack_fp64)
        self.scene = scene
        self.h = voxel_edge(h)
        self.set_float_type(dtype or scene.kernel_dtype)
        self.vector_width = self.checked_vector_width(vector_width, default_vector_width(rt, self.fp64))

        self.features = features(scene)
        self.layout = light_layout(scene, headlight_closed_form=headlight_closed_form)
        self.channels = self.features.channels
        self.nch = self.channels + 2
        defines = dict(self.features.defines())
        defines.update(
            AVR_VW=self.vector_width,
            AVR_N_WORLD=len(self.layout.world),
            AVR_N_EYE=len(self.layout.eye),
            AVR_N_HEAD=len(self.layout.head),
            AVR_HEADLIGHT_ONLY=int(not self.layout.world and not self.layout.eye),
        )
        self.even_part = bool(even_part)
        if self.even_part:
            if not self.features.colour_odd_linear or self.layout.eye:
                raise ValueError("even_part needs a scene without specular and without eye-fixed lights "
                                 "(but headlights in closed form)")
            defines["AVR_EVEN_PART"] = 1
        #: Columns of each output row after the samples: the odd part's vector (even_part).
        self.extra = 3 if self.even_part else 0
        self.defines = defines
        #: The kernel's build options: never fast-math, its compensated sums need IEEE order.
        self.build_options = build_options(defines, fp64=self.fp64)
        self.built = self.compile(options=self.build_options)
        self.kernel = self.get_kernel("light_voxels", options=self.build_options)
        self.odd_kernel = self.get_kernel("light_odd_l1", options=self.build_options) if self.even_part else None
        self._wg_override = work_group
        self.max_work_group = self.work_group_size(self.kernel, work_group)

        directions = np.asarray(getattr(samples, "directions", samples), dtype=np.float64).reshape(-1, 3)
        norms = np.linalg.norm(directions, axis=1, keepdims=True)
        if len(directions) == 0 or not np.all(norms > 0):
            raise ValueError("need at least one non-zero view direction")
        self.directions = directions / norms
        self.nsamples = len(directions)
        vw = self.vector_width
        self.nchunks = -(-self.nsamples // vw)
        self.nsp = self.nchunks * vw  # padded sample count: the output's row stride
        padded = np.concatenate([self.directions, np.repeat(self.directions[-1:], self.nsp - self.nsamples, 0)])
        self._upload_constants(padded)

    # ------------------------------------------------------------------ constants

    def _upload_constants(self, padded: np.ndarray) -> None:
        scene, lay, real = self.scene, self.layout, self.real
        lights = scene.lights
        views = np.ascontiguousarray(padded.T, dtype=real)  # (3, nsp)
        world = np.zeros((len(lay.world), 4), dtype=real)
        for j, i in enumerate(lay.world):
            world[j, :3] = lights[i].direction
        eye = np.zeros((len(lay.eye), 3, self.nsp), dtype=real)
        for j, i in enumerate(lay.eye):
            eye[j] = light_directions(lights[i], padded).T
        rgb = np.zeros((len(lay.world) + len(lay.eye) + 1, 4), dtype=real)
        for j, i in enumerate(lay.world + lay.eye):
            rgb[j, :3] = lights[i].color
        rgb[-1, :3] = np.sum([lights[i].color for i in lay.head], axis=0) if lay.head else 0.0

        size = int(scene.specular_table_size)
        ks = sorted({m.shininess for m in scene.materials if m.has_specular}) if self.features.specular else []
        row_of = {k: r for r, k in enumerate(ks)}
        tables = np.zeros((max(len(ks), 1), size, 2), dtype=np.float64)
        mats = np.zeros((len(scene.materials), MAT_STRIDE), dtype=np.float64)
        amb = np.asarray(lay.ambient)
        for r, k in enumerate(ks):
            g = specular_table(k, size, "linear").values
            tables[r, :, 0] = g
            tables[r, :-1, 1] = np.diff(g)
        for i, m in enumerate(scene.materials):
            mats[i, 0:3] = np.asarray(m.ambient) * amb
            mats[i, 3:6] = m.diffuse
            mats[i, 6:9] = m.specular
            mats[i, 9] = m.shininess
            mats[i, 10] = 1.0 / (m.shininess + 1.0)
            if m.shininess in row_of:
                mats[i, 11] = row_of[m.shininess] * size
                # the headlight's F(-pi/2, pi/2), from the same table as the reference
                mats[i, 12] = 0.5 * float(specular_table(m.shininess, size, "linear").integral(-0.5 * math.pi, 0.5 * math.pi))
        self._host_constants = {"views": views, "world": world, "eye": eye, "rgb": rgb,
                                "materials": mats.astype(real), "tables": tables.astype(real)}  # fmt: skip
        self._views = self.constant(views)
        self._world = self.constant(world)
        self._eye = self.constant(eye)
        self._rgb = self.constant(rgb)
        self._mats = self.constant(self._host_constants["materials"])
        self._tables = self.constant(self._host_constants["tables"])
        self._table_last = np.int32(size - 2)
        self._table_scale = real.type((size - 1) / (2.0 * math.pi))
        self._inv_cov = real.type(1.0 / (1.5 * self.h**2))
        assert MAX_SEGMENT_COVERAGE == 1.0 - 2.0**-24  # the constant compiled into light.cl

    def constant_inputs(self) -> dict[str, object]:
        """Copies of the constant inputs as uploaded, in the kernel's float type: ``views``
        (3, nsp) unit view directions (world), ``world`` (n_world, 4) light directions,
        ``eye`` (n_eye, 3, nsp) eye-light directions per sample, ``rgb``
        (n_world + n_eye + 1, 4) colours (the last: the headlights' sum), ``materials``
        (n_materials, MAT_STRIDE), ``tables`` (n_tables, size, 2) specular tables,
        ``table_last`` and ``table_scale`` (nodes per radian), ``inv_coverage``
        (1 / (1.5 h^2), world units^-2). For feeding the same arithmetic to another
        implementation (``benchmarks/c/light_baseline.c``)."""
        out: dict[str, object] = {k: v.copy() for k, v in self._host_constants.items()}
        out.update(table_last=int(self._table_last), table_scale=self._table_scale, inv_coverage=self._inv_cov)
        return out

    # -------------------------------------------------------------------- buffers

    def local_size(self) -> int:
        """Work-items per group along the view chunks (one voxel per group row).

        All chunks of a voxel in one group when they fit, so that groups are voxels and
        PoCL spreads voxels over its threads; capped by the kernel's queried (or
        overridden) work-group size.
        """
        return max(1, min(self.max_work_group, self.nchunks))

    # ------------------------------------------------------------------------ run

    def pack(self, tangents: np.ndarray, lengths: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Segments as the kernel reads them: (n, 4) unit tangent (world) and ``2 r l``."""
        t = np.asarray(tangents, dtype=np.float64).reshape(-1, 3)
        n = len(t)
        norm = np.linalg.norm(t, axis=1, keepdims=True)
        seg = np.empty((n, 4), dtype=np.float64)
        np.divide(t, norm, out=seg[:, :3], where=norm > 0)
        seg[:, :3][(norm == 0)[:, 0]] = 0.0  # a zero tangent stays zero, as in the reference
        seg[:, 3] = 2.0 * np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,)) * np.broadcast_to(
            np.asarray(lengths, dtype=np.float64), (n,)
        )
        return seg.astype(self.real)

    def run(
        self,
        voxel_offsets: np.ndarray,
        tangents: np.ndarray,
        lengths: np.ndarray,
        radii: np.ndarray,
        materials: np.ndarray,
        *,
        wait_for: list | None = None,
    ) -> np.ndarray:
        """Channels of each voxel for every sample: ``[nvox, nch, nsamples]`` in the
        kernel's float type (with ``even_part``, ``nsamples + 3``: the odd part's vectors).

        ``voxel_offsets`` (nvox + 1,): voxel ``v`` owns segments
        ``offsets[v]:offsets[v+1]`` of ``tangents`` (n, 3, world frame, any length),
        ``lengths`` and ``radii`` (n,) world units, ``materials`` (n,) indices into
        ``scene.materials``.
        """
        import pyopencl as cl

        off = np.asarray(voxel_offsets, dtype=np.int64).reshape(-1)
        nvox = max(len(off) - 1, 0)
        if nvox == 0:
            return np.zeros((0, self.nch, self.nsamples + self.extra), dtype=self.real)
        seg = self.pack(tangents, lengths, radii)
        n = len(seg)
        mat = np.broadcast_to(np.asarray(materials), (n,))
        if off[0] < 0 or off[-1] > n or np.any(np.diff(off) < 0) or n >= 2**32:
            raise ValueError("voxel_offsets must be non-decreasing indices into the segments (< 2**32)")
        if n and (mat.min() < 0 or mat.max() >= len(self.scene.materials)):
            raise ValueError(f"material indices must be in [0, {len(self.scene.materials)})")
        mat = np.ascontiguousarray(mat, dtype=np.uint16)
        off32 = off.astype(np.uint32)
        q = self.rt.queue
        b_off = self.buffer("offsets", off32.nbytes)
        b_seg = self.buffer("segments", seg.nbytes)
        b_mat = self.buffer("materials", mat.nbytes)
        b_out = self.buffer("out", self._out_bytes(nvox))
        evs = [cl.enqueue_copy(q, b_off, off32, is_blocking=False, wait_for=wait_for)]
        if n:
            evs.append(cl.enqueue_copy(q, b_seg, seg, is_blocking=False, wait_for=wait_for))
            evs.append(cl.enqueue_copy(q, b_mat, mat, is_blocking=False, wait_for=wait_for))
        ev = self.enqueue(nvox, b_off, b_seg, b_mat, b_out, wait_for=evs)
        return self._read_out(nvox, b_out, ev)

    def _out_bytes(self, nvox: int) -> int:
        return nvox * self.nch * (self.nsp + self.extra) * self.real.itemsize

    def _read_out(self, nvox: int, b_out: object, ev: object) -> np.ndarray:
        import pyopencl as cl

        out = np.empty((nvox, self.nch, self.nsp + self.extra), dtype=self.real)
        cl.enqueue_copy(self.rt.queue, out, b_out, wait_for=[ev], is_blocking=True)
        if self.nsp != self.nsamples:  # the padding lanes out, the odd part's columns kept
            out = np.concatenate([out[:, :, : self.nsamples], out[:, :, self.nsp :]], axis=2)
        return out

    def run_device(self, sub: DeviceSubsegments) -> np.ndarray:
        """:meth:`run` on the clipper's device output, packed on the device: no host copy
        of the pieces. Same result as ``run`` on ``sub.get()`` (bit for bit when the
        packer works in double, see ``pack_fp64``; else within a few ulp of each tangent).

        What ``run`` checks needs no check here: the clipper's CSR offsets are ascending
        indices of its own pieces (fewer than 2**32), its lengths finite and > 0. Material
        indices it copies from the segments unchecked: the packer flags those outside
        the scene (reading them as 0, so the kernel stays in bounds), and then ``run``
        on the host copy raises as it would have.
        """
        nvox = int(sub.voxel_ids.shape[0])
        if nvox == 0:
            return np.zeros((0, self.nch, self.nsamples + self.extra), dtype=self.real)
        n = len(sub)
        b_seg = self.buffer("segments", n * 4 * self.real.itemsize)
        b_mat = self.buffer("materials", n * 2)
        b_out = self.buffer("out", self._out_bytes(nvox))
        pev, flags, fev = self.launch_pack("pack_light", n, (
            np.uint32(n), sub.tangents.data, sub.lengths.data, sub.radii.data, sub.materials.data,
            np.uint32(len(self.scene.materials)), b_seg, b_mat), sub)
        ev = self.enqueue(nvox, sub.voxel_offsets.data, b_seg, b_mat, b_out, wait_for=[pev])
        out = self._read_out(nvox, b_out, ev)
        fev.wait()
        if flags[0] & PACK_INVALID:
            return self.run_host_copy(sub)
        return out

    def enqueue(self, nvox: int, offsets, segments, seg_materials, out, *, wait_for: list | None = None):
        """Launch on device buffers (uint32 offsets, real4 segments from :meth:`pack`,
        uint16 materials, output of ``nvox * nch * (nsp + extra)`` reals); returns the
        event (the odd part's, where there is one: it follows the samples')."""
        import pyopencl as cl

        l0 = self.local_size()
        g0 = -(-self.nchunks // l0) * l0
        k = self.kernel
        k.set_args(
            np.uint32(nvox), np.uint32(self.nchunks), offsets, segments, seg_materials,
            self._views, self._world, self._eye, self._rgb, self._mats, self._tables,
            self._table_last, self._table_scale, self._inv_cov, out,
        )  # fmt: skip
        ev = self.profile(cl.enqueue_nd_range_kernel(self.rt.queue, k, (g0, nvox), (l0, 1), wait_for=wait_for))
        if self.odd_kernel is None:
            return ev
        odd = self.odd_kernel
        odd.set_args(np.uint32(nvox), np.uint32(self.nsp), offsets, segments, seg_materials, self._world, self._rgb,
                     self._mats, out)
        # one work-group size whatever nvox (PoCL compiles a kernel anew for each size it picks)
        wg = min(64, self.work_group_size(odd, self._wg_override))
        return cl.enqueue_nd_range_kernel(self.rt.queue, odd, (-(-nvox // wg) * wg,), (wg,), wait_for=[ev])
