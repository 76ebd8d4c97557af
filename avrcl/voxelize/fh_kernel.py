"""Host wrapper of ``kernels/funk_hecke.cl``: SH coefficients of headlight voxels, no view sampling.

Under headlights (and ambient lights) every segment's area, colour times area and
optical depth are zonal about its tangent ``T``, so its real-SH coefficients are
``weight_l * Y_lm(T)`` (Funk-Hecke; weights and their derivation in
:mod:`avrcl.voxelize.funk_hecke`, the float64 reference this kernel is tested against).
:class:`FunkHeckeKernel` sums those per voxel on the OpenCL device and returns the
shared contract's channels ``[area, colour_area (1 or 3), optical_depth]`` as dense
coefficients ``(nvox, nch, (order+1)**2)`` float64, odd-l columns exactly zero.

What the kernel sums, and what the host adds
--------------------------------------------
* Rows "by material" (when few materials occur in a call: at most ``channels + 1``):
  the kernel sums ``2 r l Y_lm(T)`` per occurring material; the host multiplies by the
  material's Legendre constants (area ``2 pi M_l(1/2)``, colour ``2 pi`` times the
  reference's per-material ``ambient M_l(1/2) + diffuse M_l(1) + specular M_l((k+1)/2)``)
  in float64. Otherwise rows "by channel": the kernel applies those constants per lane.
* Optical depth ``2 pi sum_n a^n M_l(n/2) / n`` with ``a = 2 r l / (1.5 h^2)``, truncated
  per chunk of segments at the fewest terms whose remainder bound (the reference's,
  :func:`avrcl.voxelize.funk_hecke.tau_series_terms`) is below :data:`SERIES_RTOL_F32` (float32)
  or :data:`SERIES_RTOL_F64` (float64) of the segment's ``g_0``.
* **Rule for thick segments:** a segment with ``a > KERNEL_MAX_COVERAGE`` (0.75, i.e.
  ``r l > 0.5625 h^2``) gets its optical depth on the host from the reference
  :func:`avrcl.voxelize.funk_hecke.tau_legendre` (series or graded quadrature, with the
  reference's clamp at ``MAX_SEGMENT_COVERAGE``) in float64; its area and colour still
  come from the kernel. The decision uses the kernel's own rounding of ``a`` (same
  float type, same single multiplication), so no segment is counted twice or missed.

Inputs: :meth:`FunkHeckeKernel.run` takes host arrays and packs them in numpy (the
reference path); :meth:`FunkHeckeKernel.run_device` takes the clipper's
:class:`avrcl.voxelize.clip.DeviceSubsegments` and packs them on the device (``kernels/pack.cl``)
with the same arithmetic, so the pieces never travel to the host and back.

Accuracy (float32 kernel, ``tests/test_fh_kernel.py``): each coefficient within
``(32 + 4 l)`` ulp of S, the sum of its terms' magnitudes (optical depth: + one ulp per
series term, + ``SERIES_RTOL`` of the summed ``g_0``); measured at most 0.1 of that bound
for area and colour and 0.7 for the optical depth, for 1 to 10^6 segments per voxel:
blocks of ``vector_width * block`` segments are summed in lanes, reduced pairwise and
added compensated (Neumaier), so the error does not grow with the segment count.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..core.errors import SceneError
from ..core.scene import Scene, features
from ..core.sh import MAX_ORDER, even_indices, legendre_constants, n_coeffs, real_sh_even, sh_lm
from ..ocl import Runtime
from .funk_hecke import headlight_terms, power_moments, tau_legendre
from .light_kernel import PACK_ABSENT, PACK_INVALID, PACK_THICK, PackingKernel, voxel_edge

if TYPE_CHECKING:
    from .clip import DeviceSubsegments

__all__ = [
    "FunkHeckeKernel",
    "KERNEL_MAX_COVERAGE",
    "SERIES_RTOL_F32",
    "SERIES_RTOL_F64",
    "series_thresholds",
]

_SOURCES = ("funk_hecke.cl",)

#: Largest segment coverage ``a = 2 r l / (1.5 h^2)`` whose optical depth the kernel sums;
#: above it the host does (see the module docstring). 0.75 keeps the series under ~60
#: terms in float32 while leaving only segments thicker than about half a voxel to the host.
KERNEL_MAX_COVERAGE = 0.75
#: Relative truncation target of the optical-depth series: 2^-24 (float32 rounding).
SERIES_RTOL_F32 = 2.0**-24
#: The same for float64 kernels.
SERIES_RTOL_F64 = 1e-15
#: Chunks of ``vector_width`` segments summed in the vector accumulator before the
#: compensated add (the two-level summation of funk_hecke.cl).
DEFAULT_BLOCK = 16


def series_thresholds(rtol: float, a_max: float) -> np.ndarray:
    """Largest ``a`` that ``N`` series terms resolve to ``rtol``, ``N = 1 .. len``: ascending.

    Bound (reference :func:`avrcl.voxelize.funk_hecke.tau_series_terms`): the remainder of every
    ``g_l`` after ``N`` terms is at most ``M_0((N+1)/2) a^(N+1) / ((N+1)(1-a))``, and
    ``g_0 >= a M_0(1/2) = a pi/2``. The table runs to the first ``N`` whose threshold
    reaches ``a_max``.
    """
    if not 0 < a_max < 1:
        raise ValueError("a_max must be in (0, 1)")
    out: list[float] = []
    n = 1
    while True:
        m0 = float(power_moments((n + 1) / 2.0, 0)[0])

        def excess(a: float, m0: float = m0, n: int = n) -> float:  # log(bound / target), increasing in a
            return math.log(m0) + n * math.log(a) - math.log(n + 1.0) - math.log1p(-a) - math.log(rtol * math.pi / 2)

        lo, hi = 1e-300, 1.0 - 1e-16
        if excess(hi) <= 0:
            thr = hi
        else:
            for _ in range(200):  # bisection in log a
                mid = math.sqrt(lo * hi) if hi < 0.5 else 0.5 * (lo + hi)
                lo, hi = (mid, hi) if excess(mid) <= 0 else (lo, mid)
            thr = lo
        out.append(thr)
        if thr >= a_max:
            return np.array(out)
        n += 1
        if n > 10_000:
            raise ValueError("series would not converge; lower a_max")


def _default_vector_width(rt: Runtime) -> int:
    # CPUs: 8 lanes (explicit SIMD, see funk_hecke.cl); GPUs: 1, their lanes are work-items.
    return 8 if rt.info.is_cpu else 1


@dataclass
class _Variant:
    """One compiled specialisation: row mode and row count."""

    kernel: object
    mode: int  # 0 by material, 1 by channel
    rows: int
    local: int


class FunkHeckeKernel(PackingKernel):
    """Funk-Hecke SH coefficients of headlight voxels for one scene and voxel edge.

    ``rt``: the OpenCL runtime. ``scene``: headlights and ambient lights only
    (SceneError otherwise); ``scene.sh.order`` is the SH order unless ``order`` is
    given. ``h``: voxel edge (world units). ``dtype``: the kernel's float type
    (default ``scene.kernel_dtype``). ``vector_width``: segments per work-item step
    (1, 2, 4, 8, 16; default 8 on CPUs, 1 on GPUs). ``block``: chunks per compensated
    block. ``work_group``: work-items (voxels) per group (default: 16 on CPUs, capped
    by the queried size). ``pack_fp64``: whether :meth:`run_device` renormalises
    tangents in double (default: where the device has fp64). ``compact``: return the
    even orders' columns alone (``cols`` of the flat layout) instead of all ``nc``, odd
    orders being zero. Compiles each specialisation once (lazily: by-material rows for 1 .. channels+1 occurring
    materials, or by-channel rows); constant tables are uploaded once; device buffers
    only grow.
    """

    kernel_files = _SOURCES

    def __init__(
        self,
        rt: Runtime,
        scene: Scene,
        h: float,
        *,
        order: int | None = None,
        dtype: str | None = None,
        vector_width: int | None = None,
        block: int = DEFAULT_BLOCK,
        work_group: int | None = None,
        pack_fp64: bool | None = None,
        compact: bool = False,
    ) -> None:
        super().__init__(rt, pack_fp64)
        self.scene = scene
        self.h = voxel_edge(h)
        self.features = features(scene)
        if not self.features.headlight_only:
            raise SceneError("the Funk-Hecke kernel needs every directional light to be the headlight")
        self.order = int(scene.sh.order if order is None else order)
        if not 0 <= self.order <= MAX_ORDER:
            raise ValueError(f"SH order must be in 0..{MAX_ORDER}, got {self.order}")
        self.korder = self.order - (self.order % 2)  # odd orders of even functions vanish
        self.set_float_type(dtype or scene.kernel_dtype)
        self.vector_width = self.checked_vector_width(vector_width, _default_vector_width(rt))
        self.block = int(block)
        if self.block < 1:
            raise ValueError("block must be >= 1")
        self._work_group = work_group
        self.channels = self.features.channels
        self.nch = self.channels + 2
        self.nmat = len(scene.materials)
        self.nc = n_coeffs(self.order)
        self.cols = even_indices(self.order)  # even-l columns of the full layout
        self.nce = len(self.cols)
        self.nl = self.korder // 2 + 1
        self.l_of_col = sh_lm(self.nc)[0][self.cols]
        # Output columns: all nc of the flat layout, or (compact) the even orders' alone,
        # self.cols of it, as the voxelizer truncates and packs them.
        self.compact = bool(compact)
        self.out_nc = self.nce if self.compact else self.nc
        self._out_cols = np.arange(self.nce) if self.compact else self.cols
        self.a_max = self.real.type(KERNEL_MAX_COVERAGE)
        self.inv_cov = self.real.type(1.0 / (1.5 * self.h * self.h))
        self._tables()
        self._variants: dict[tuple[int, int], _Variant] = {}

    # ------------------------------------------------------------------ constants

    def _tables(self) -> None:

        L, real = self.korder, self.real
        a, b, qmm = legendre_constants(L)
        L1 = L + 1
        rec = np.concatenate([a.reshape(L1 * L1), b.reshape(L1 * L1), qmm, np.sqrt(2.0 * np.arange(L1) + 3.0)])
        terms = headlight_terms(self.scene)
        lev = np.arange(0, L + 1, 2)
        m_half = power_moments(0.5, L)[lev]
        m_one = power_moments(1.0, L)[lev]
        m_spec = power_moments((terms.shininess + 1.0) / 2.0, L)[:, lev]  # (nmat, nl)
        ca = (terms.ambient[:, :, None] * m_half + terms.diffuse[:, :, None] * m_one
              + terms.specular[:, :, None] * m_spec[:, None, :])  # fmt: skip
        two_pi = 2.0 * math.pi
        # K[mat, row, l]: row 0 area, rows 1.. colour_area; 2 pi included (float64 for the host).
        self.kconst = two_pi * np.concatenate(
            [np.broadcast_to(m_half, (self.nmat, 1, self.nl)), ca], axis=1
        )
        rtol = SERIES_RTOL_F64 if self.fp64 else SERIES_RTOL_F32
        thr = series_thresholds(rtol, KERNEL_MAX_COVERAGE)
        self.nterms = len(thr)
        n = np.arange(1, self.nterms + 1)
        tt = two_pi * power_moments(n / 2.0, L)[:, lev] / n[:, None]  # (nterms, nl)

        def const(x: np.ndarray) -> object:
            return self.constant(x, real)

        self._rec = const(rec)
        self._kmat = const(self.kconst)
        self._tt = const(tt)
        # Thresholds rounded down to the kernel's type, so "a <= thr" in the kernel's
        # arithmetic implies the float64 bound holds.
        thr_r = thr.astype(real)
        thr_r = np.where(thr_r.astype(np.float64) > thr, np.nextafter(thr_r, real.type(0)), thr_r)
        self._thr = const(thr_r)

    def _variant(self, mode: int, rows: int) -> _Variant:

        key = (mode, rows)
        if key not in self._variants:
            defines = {
                "AVR_ORDER": self.korder,
                "AVR_OUT_ORDER": self.order,
                "AVR_ROW_MODE": mode,
                "AVR_NMAT": rows - 1 if mode == 0 else self.nmat,
                "AVR_CHANNELS": self.channels,
                "AVR_ROWS": rows,
                "AVR_NTERMS": self.nterms,
                "AVR_VW": self.vector_width,
                "AVR_BLOCK": self.block,
                "AVR_COMPACT": int(self.compact),
            }
            k = self.get_kernel("funk_hecke_voxels", defines, fp64=self.fp64)
            wg = self.work_group_size(k, self._work_group)
            if self._work_group is None:
                wg = min(wg, 16 if self.rt.info.is_cpu else 64)
            self._variants[key] = _Variant(k, mode, rows, max(1, wg))
        return self._variants[key]

    # ------------------------------------------------------------------------ run

    def run(
        self,
        voxel_offsets: np.ndarray,
        tangents: np.ndarray,
        lengths: np.ndarray,
        radii: np.ndarray,
        materials: np.ndarray,
    ) -> np.ndarray:
        """Coefficients ``(nvox, nch, (order+1)**2)`` float64 of each voxel's channels.

        ``voxel_offsets`` (nvox + 1,): voxel ``v`` owns segments ``offsets[v]:offsets[v+1]``
        of ``tangents`` (n, 3; world frame, normalised here, sign irrelevant), ``lengths``
        and ``radii`` (n,) world units, ``materials`` (n,) indices into
        ``scene.materials``. Segments of zero length or radius add nothing; a zero
        tangent with positive weight is an error (as in the reference).
        """
        import pyopencl as cl

        off = np.asarray(voxel_offsets, dtype=np.int64).reshape(-1)
        nvox = max(len(off) - 1, 0)
        if nvox == 0:
            return np.zeros((0, self.nch, self.out_nc))
        real = self.real
        T = np.asarray(tangents).reshape(-1, 3)
        n = len(T)
        if off[0] < 0 or off[-1] > n or np.any(np.diff(off) < 0) or n >= 2**32 - self.vector_width:
            raise ValueError("voxel_offsets must be non-decreasing indices into the segments (< 2**32)")
        lo, hi = int(off[0]), int(off[-1])  # the kernel reads only these segments
        mat = np.broadcast_to(np.asarray(materials), (n,))
        if hi > lo and (mat[lo:hi].min() < 0 or mat[lo:hi].max() >= self.nmat):
            raise ValueError(f"material indices must be in [0, {self.nmat})")

        # Structure-of-arrays rows x, y, z, w = 2 r l in the kernel's type, zero padded.
        pad = n + self.vector_width
        soa = np.zeros((4, pad), dtype=real)
        soa[:3, :n] = T.T
        np.multiply(np.broadcast_to(np.asarray(radii, dtype=real), (n,)),
                    np.broadcast_to(np.asarray(lengths, dtype=real), (n,)), out=soa[3, :n])  # fmt: skip
        soa[3, :n] *= 2.0
        w = soa[3, :n]
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("lengths and radii must be finite and >= 0")
        # Unit tangents, normalised in float64 unless already unit to the kernel's rounding.
        sq = np.einsum("ij,ij->j", soa[:3, :n], soa[:3, :n])
        off_unit = ~(np.abs(sq - 1.0) <= 4 * np.finfo(real).eps)
        if np.any(off_unit):
            if not np.all(np.isfinite(T[off_unit])):
                raise ValueError("tangents must be finite")
            T64 = np.asarray(T[off_unit], dtype=np.float64)
            nrm = np.linalg.norm(T64, axis=1)
            if np.any((nrm == 0) & (w[off_unit] > 0)):
                raise ValueError("a segment of positive length and radius has a zero tangent")
            soa[:3, np.flatnonzero(off_unit)] = (T64 / np.where(nrm > 0, nrm, 1.0)[:, None]).T

        # Row mode: by material when few materials occur in this call.
        m16 = np.zeros(pad, dtype=np.uint16)
        present = np.flatnonzero(np.bincount(mat[lo:hi].astype(np.intp), minlength=self.nmat)) if hi > lo else np.zeros(1, np.intp)
        var, pres, remap = self._rows(present)
        if var.mode == 1:
            m16[:n] = mat
        elif len(present) == 1:
            m16[:n] = 0
        else:
            m16[:n] = np.where(remap == 0xFFFF, 0, remap)[mat]

        q = self.rt.queue
        off32 = np.ascontiguousarray(off, dtype=np.uint32)
        b_off = self.buffer("offsets", off32.nbytes)
        b_soa = self.buffer("segments", soa.nbytes)
        b_mat = self.buffer("materials", m16.nbytes)
        b_pres = self.buffer("present", pres.nbytes)
        b_out = self.buffer("out", nvox * self.nch * self.out_nc * real.itemsize)
        evs = [
            cl.enqueue_copy(q, b_off, off32, is_blocking=False),
            cl.enqueue_copy(q, b_soa, soa, is_blocking=False),
            cl.enqueue_copy(q, b_mat, m16, is_blocking=False),
            cl.enqueue_copy(q, b_pres, pres, is_blocking=False),
        ]
        ev = self.enqueue(var, nvox, b_off, b_soa, pad, b_mat, b_pres, b_out, wait_for=evs)
        out = self._read_out(nvox, b_out, ev)

        self.add_thick(out, off, lo, hi, soa, radii, lengths)
        return out

    def _read_out(self, nvox: int, b_out: object, ev: object, wide: bool = True) -> np.ndarray:
        """The kernel's output ``(nvox, nch, out_nc)`` once ``ev`` is done, as float64
        (``wide``) or in the kernel's own type."""
        import pyopencl as cl

        res = np.empty((nvox, self.nch, self.out_nc), dtype=self.real)
        cl.enqueue_copy(self.rt.queue, res, b_out, wait_for=[ev], is_blocking=True)
        return res if self.fp64 or not wide else res.astype(np.float64)

    def _rows(self, present: np.ndarray) -> tuple[_Variant, np.ndarray, np.ndarray]:
        """Row mode for the materials ``present`` (sorted indices): the variant, the
        material of each row padded to 8 (mode 0), and each material's row (the
        present materials' rows 0 .. k-1, others 0xffff; mode 1: the identity)."""
        remap = np.full(self.nmat, 0xFFFF, dtype=np.uint16)
        if len(present) <= self.channels + 1:
            var = self._variant(0, len(present) + 1)
            remap[present] = np.arange(len(present), dtype=np.uint16)
        else:
            var = self._variant(1, self.channels + 2)
            remap[:] = np.arange(self.nmat, dtype=np.uint16)
        pres = np.zeros(max(len(present), 8), dtype=np.uint16)
        pres[: len(present)] = present
        return var, pres, remap

    def add_thick(self, out: np.ndarray, off: np.ndarray, lo: int, hi: int, soa: np.ndarray,
                   radii: np.ndarray, lengths: np.ndarray) -> None:
        """Thick segments: optical depth on the host, added to ``out`` in place.

        ``soa``: the (4, pad) rows the kernel read. ``w * inv_cov`` is the kernel's own
        single rounding of a, so each segment is done exactly once.
        """
        n = soa.shape[1] - self.vector_width
        thick = np.flatnonzero(soa[3, lo:hi] * self.inv_cov > self.a_max) + lo
        if len(thick):
            vox = np.searchsorted(off, thick, side="right") - 1
            # a from the float64 inputs: near a = 1 the optical depth is very sensitive to a.
            r64 = np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,))[thick]
            l64 = np.broadcast_to(np.asarray(lengths, dtype=np.float64), (n,))[thick]
            a64 = 2.0 * r64 * l64 / (1.5 * self.h * self.h)
            tw = 2.0 * math.pi * tau_legendre(a64, self.korder)
            Y = real_sh_even(soa[:3, thick].T.astype(np.float64), self.order)
            np.add.at(out[:, -1, :], (vox[:, None], self._out_cols[None, :]), tw[:, self.l_of_col] * Y)

    def run_device(self, sub: DeviceSubsegments, materials: np.ndarray | None = None) -> np.ndarray:
        """:meth:`run` on the clipper's device output, packed on the device: only the
        coefficients (and one flag word) come back to the host, in the kernel's type
        (float64 where thick pieces add the host's terms): the same values as ``run``'s.

        ``materials``: sorted indices of every material the pieces may have (a superset
        is fine: a material row without pieces sums to exact zeros; default: all of the
        scene's); it chooses the row mode as ``run`` does from the pieces' own. Same
        result as ``run`` on ``sub.get()`` for the same row mode (bit for bit when the
        packer works in double, see ``pack_fp64``; else within a few ulp per tangent).

        What ``run`` checks and the clipper guarantees is not checked again: CSR
        offsets are ascending indices of its own pieces, from 0 to their count, piece
        lengths finite and > 0, tangents its own ``d / |d|`` of a nonzero ``d``. What it
        copies from the segments unchecked (radius, material) the packer flags, and
        then ``run`` on the host copy raises as it would have. Pieces thick enough for
        the host's optical depth (flagged with the kernel's own rounding) get it from
        the packed rows, read back only then.
        """
        import pyopencl as cl

        nvox = int(sub.voxel_ids.shape[0])
        if nvox == 0:
            return np.zeros((0, self.nch, self.out_nc))
        n = len(sub)
        if n >= 2**32 - self.vector_width:
            raise ValueError("too many pieces for uint32 indices")
        present = np.arange(self.nmat) if materials is None else np.unique(np.asarray(materials, dtype=np.intp))
        present = present[(present >= 0) & (present < self.nmat)]
        if len(present) == 0:
            present = np.zeros(1, np.intp)
        var, pres, remap = self._rows(present)
        real = self.real
        pad = n + self.vector_width
        q = self.rt.queue
        b_soa = self.buffer("segments", 4 * pad * real.itemsize)
        b_mat = self.buffer("materials", 2 * pad)
        b_pres = self.buffer("present", pres.nbytes)
        b_remap = self.buffer("remap", remap.nbytes)
        b_out = self.buffer("out", nvox * self.nch * self.out_nc * real.itemsize)
        evs = [
            cl.enqueue_copy(q, b_pres, pres, is_blocking=False),
            cl.enqueue_copy(q, b_remap, remap, is_blocking=False),
        ]
        pev, flags, fev = self.launch_pack("pack_funk_hecke", pad, (
            np.uint32(n), np.uint32(pad), sub.tangents.data, sub.lengths.data, sub.radii.data,
            sub.materials.data, b_remap, np.uint32(self.nmat), self.inv_cov, self.a_max, b_soa, b_mat),
            sub, wait_for=evs)
        ev = self.enqueue(var, nvox, sub.voxel_offsets.data, b_soa, pad, b_mat, b_pres, b_out, wait_for=[pev])
        # In the kernel's type: a block's float64 copy (tens of MB, faulted in anew each
        # block) cost more than its truncation, which widens a few rows at a time.
        out = self._read_out(nvox, b_out, ev, wide=False)
        fev.wait()
        if flags[0] & PACK_INVALID:
            return self.run_host_copy(sub)
        if flags[0] & PACK_ABSENT:
            raise ValueError("a piece has a material missing from `materials`")
        if flags[0] & PACK_THICK:
            out = out.astype(np.float64, copy=False)  # the host's terms are float64
            soa = np.empty((4, pad), dtype=real)
            cl.enqueue_copy(q, soa, b_soa, is_blocking=True)
            self.add_thick(out, sub.voxel_offsets.get(), 0, n, soa, sub.radii.get(), sub.lengths.get())
        return out

    def enqueue(self, var: _Variant, nvox: int, offsets, segments, stride: int, seg_materials, present, out,
                *, wait_for: list | None = None):
        """Launch on device buffers: uint32 offsets, the (4, stride) SoA segments (x, y, z
        unit tangent, 2 r l), uint16 material rows, uint16 material of each row (mode 0),
        output of ``nvox * nch * (order+1)**2`` reals; returns the event."""
        import pyopencl as cl

        l0 = var.local
        g0 = -(-nvox // l0) * l0
        k = var.kernel
        k.set_args(np.uint32(nvox), offsets, segments, np.uint32(stride), seg_materials, self._rec, self._kmat, present, self._tt, self._thr,
                   self.inv_cov, self.a_max, out)  # fmt: skip
        return self.profile(cl.enqueue_nd_range_kernel(self.rt.queue, k, (g0,), (l0,), wait_for=wait_for))
