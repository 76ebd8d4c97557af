"""The Funk-Hecke OpenCL kernel (kernels/funk_hecke.cl, avrcl.voxelize.fh_kernel) against the float64
reference (avrcl.voxelize.funk_hecke) and against the sampled path.

Tolerances are per coefficient and scale with the *magnitude sum* of its terms,
S = sum_s |weight_{s,l}| * Ymax_l (Ymax_l = sqrt((2l+1)/(2 pi)) bounds |Y_lm|), the
quantity float rounding errors are proportional to whatever the cancellation between
segments (a high-l coefficient of many random tangents is ~sqrt(n) smaller than S).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from avrcl.core import sh
from avrcl.core.errors import SceneError
from avrcl.core.scene import Light, Material, Scene, SHSettings
from avrcl.core.sphere import hemisphere, octahedron_samples
from avrcl.voxelize.fh_kernel import KERNEL_MAX_COVERAGE, SERIES_RTOL_F32, SERIES_RTOL_F64, FunkHeckeKernel
from avrcl.voxelize.funk_hecke import (
    funk_hecke_voxel,
    headlight_terms,
    headlight_voxel_functions,
    power_moments,
    segment_weights,
)
from avrcl.voxelize.lighting import voxel_shade

pytestmark = pytest.mark.opencl

H = 0.01  # voxel edge, world units
HEAD = (Light.ambient_light((0.2, 0.2, 0.2)), Light.headlight())
HEAD_RGB = (Light.ambient_light((0.2, 0.25, 0.3)), Light.headlight((1.0, 0.9, 0.8)))
SHININESS = (0.0, 0.5, 1.0, 7.3, 1000.0)


def _scene(kind: str, order: int = 8, dtype: str = "float32") -> Scene:
    grey = lambda a, d, s, k: Material((a,) * 3, (d,) * 3, (s,) * 3, k)  # noqa: E731
    if kind == "grey":  # no specular: one material
        mats, lights = (grey(0.1, 0.8, 0.0, 16.0),), HEAD
    elif kind == "grey_spec":  # grey, specular, every shininess of the brief
        mats, lights = tuple(grey(0.1, 0.7, 0.5, k) for k in SHININESS), HEAD
    elif kind == "rgb_few":  # RGB, three materials: the by-material rows
        mats = (Material((0.1, 0.2, 0.3), (0.8, 0.5, 0.2), (0.5, 0.5, 0.9), 7.3),
                Material((0.2, 0.1, 0.1), (0.3, 0.9, 0.2), (1.0, 1.0, 1.0), 0.0),
                Material((0.0, 0.0, 0.0), (0.2, 0.2, 0.9), (0.0, 0.0, 0.0), 1.0))  # fmt: skip
        lights = HEAD_RGB
    elif kind == "rgb_many":  # RGB, five specular materials: the by-channel rows
        mats = tuple(Material((0.1, 0.05 * i, 0.2), (0.8, 0.5, 0.1 * i), (0.5, 0.3, 0.9), k)
                     for i, k in enumerate(SHININESS))  # fmt: skip
        lights = HEAD_RGB
    else:
        raise ValueError(kind)
    return Scene(materials=mats, lights=lights, sh=SHSettings(order=order), kernel_dtype=dtype)  # type: ignore[arg-type]


def _tangents(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random unit tangents, a fifth of them on or within 1e-7 of the axes and poles."""
    t = rng.standard_normal((n, 3))
    special = rng.random(n) < 0.2
    axes = np.eye(3)[rng.integers(0, 3, n)] * rng.choice([-1.0, 1.0], (n, 1))
    axes += rng.choice([0.0, 1e-7], (n, 1)) * rng.standard_normal((n, 3))
    t[special] = axes[special]
    return (t / np.linalg.norm(t, axis=1, keepdims=True)).astype(np.float32)


def _segments(rng: np.random.Generator, counts: np.ndarray, nmat: int, thick: float = 0.02):
    """CSR offsets and float32 segments as the clipper returns them.

    Lengths up to the voxel diagonal; radii log-uniform from 1e-9 h to 0.05 h, and a
    share ``thick`` of them near the voxel edge (0.2 .. 1 h, coverage a up to ~2).
    """
    off = np.concatenate([[0], np.cumsum(counts)]).astype(np.uint32)
    n = int(off[-1])
    length = rng.uniform(0.0, math.sqrt(3.0) * H, n)
    radius = H * 10.0 ** rng.uniform(-9, math.log10(0.05), n)
    big = rng.random(n) < thick
    radius[big] = H * rng.uniform(0.2, 1.0, big.sum())
    length[rng.random(n) < 0.02] = 0.0  # zero-length pieces add nothing
    mat = rng.integers(0, nmat, n).astype(np.uint16)
    return off, _tangents(rng, n), length.astype(np.float32), radius.astype(np.float32), mat


def _reference(off, T, L, R, M, scene: Scene, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-voxel float64 coefficients (nvox, nch, nc), magnitude sums S (same shape) and
    the optical depth's sum of g_0 Ymax_l (nvox, nc), which bounds its series truncation.

    The reference's own per-segment weights (segment_weights) times real_sh_even, summed
    per voxel; checked against funk_hecke_voxel in test_reference_helper_is_funk_hecke_voxel.
    """
    terms = headlight_terms(scene)
    T64 = np.asarray(T, dtype=np.float64)
    T64 = T64 / np.linalg.norm(T64, axis=1, keepdims=True)
    aw, cw, tw = segment_weights(np.asarray(L, np.float64), np.asarray(R, np.float64), M, terms, H, order)
    cols = sh.even_indices(order)
    lc = sh.sh_lm(sh.n_coeffs(order))[0][cols]
    Y = sh.real_sh_even(T64, order) if len(T64) else np.zeros((0, len(cols)))
    w = np.concatenate([aw[:, None, lc], cw[:, :, lc], tw[:, None, lc]], axis=1)  # (n, nch, nce)
    ymax = np.sqrt((2 * lc + 1) / (2 * np.pi))
    # The optical depth's float rounding follows the magnitudes of its series terms
    # 2 pi a^n |M_l(n/2)| / n (they alternate in sign for l > 0), not |g_l|; the
    # truncation adds up to SERIES_RTOL of g_0 at every l (see _tolerance).
    a = 2.0 * np.asarray(R, np.float64) * np.asarray(L, np.float64) / (1.5 * H * H)
    n = np.arange(1, 65)  # the kernel sums at most 45 terms (float32); the rest is truncation
    absm = 2 * np.pi * np.abs(power_moments(n / 2.0, order)) / n[:, None]  # (64, L+1)
    series = a <= KERNEL_MAX_COVERAGE
    # a^n without denormals (slow): exp of n log a, flushed to 0 below 1e-300
    logp = n[None, :] * np.log(np.maximum(a, 1e-300))[:, None]
    pw = np.where(logp > -690.0, np.exp(np.maximum(logp, -690.0)), 0.0)
    tmag = np.where(series[:, None], pw @ absm, np.abs(tw))
    w_mag = np.abs(w)
    w_mag[:, -1, :] = tmag[:, lc]
    nvox = len(off) - 1
    contrib = np.concatenate([(w * Y[:, None, :]).reshape(len(Y), -1), (w_mag * ymax).reshape(len(Y), -1),
                              np.abs(tw[:, :1]) * ymax[None, :]], axis=1)  # fmt: skip
    sums = _per_voxel(contrib, off)
    nch, nce = w.shape[1], len(cols)
    ref = np.zeros((nvox, nch, sh.n_coeffs(order)))
    mag = np.zeros_like(ref)
    g0 = np.zeros((nvox, sh.n_coeffs(order)))
    ref[:, :, cols] = sums[:, : nch * nce].reshape(nvox, nch, nce)
    mag[:, :, cols] = sums[:, nch * nce : 2 * nch * nce].reshape(nvox, nch, nce)
    g0[:, cols] = sums[:, 2 * nch * nce :]
    return ref, mag, g0


def _per_voxel(x: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Sums of the rows of ``x`` per CSR voxel, zero for empty voxels (float64 pairwise)."""
    off = off.astype(np.int64)
    out = np.zeros((len(off) - 1, x.shape[1]))
    live = np.flatnonzero(np.diff(off) > 0)
    if len(live):
        out[live] = np.add.reduceat(x, off[live], axis=0)[: len(live)]
    return out


def _tolerance(mag: np.ndarray, g0: np.ndarray, order: int, fp64: bool) -> np.ndarray:
    """Allowed |kernel - reference| per coefficient (see the module docstring).

    Rounding: the weights take ~4 roundings, Y_lm ~2 per recurrence step (l steps),
    the block sum DEFAULT_BLOCK (16) + 3 pairwise + 2 compensated: at most
    (32 + 4 l) ulp of S (measured worst ~(3 + l/2) ulp, area and colour at 0.1 of this).
    Optical depth: + one rounding per Horner term. Series truncation: SERIES_RTOL of each segment's g_0 at
    every l (the remainder bound is relative to g_0, not g_l).
    """
    eps = np.finfo(np.float64 if fp64 else np.float32).eps
    rtol = SERIES_RTOL_F64 if fp64 else SERIES_RTOL_F32
    l = sh.sh_lm(sh.n_coeffs(order))[0]  # noqa: E741
    tol = mag * (eps * (32 + 4 * l)[None, None, :])
    tol[:, -1, :] += mag[:, -1, :] * eps * 48 + rtol * g0  # + Horner: one rounding per term (<= 45)
    return tol + 1e-300


@pytest.fixture(scope="module")
def kernels(rt):
    return {}


def _kernel(rt, cache: dict, scene: Scene, **kw) -> FunkHeckeKernel:
    key = (scene, tuple(sorted(kw.items())))
    if key not in cache:
        cache[key] = FunkHeckeKernel(rt, scene, H, **kw)
    return cache[key]


# ----------------------------------------------------------------------------- tests


def test_reference_helper_is_funk_hecke_voxel(rng):
    scene = _scene("rgb_few")
    off, T, L, R, M = _segments(rng, rng.integers(0, 9, 40), 3)
    ref, _, _ = _reference(off, T, L, R, M, scene, 8)
    for v in range(len(off) - 1):
        s = slice(off[v], off[v + 1])
        fv = funk_hecke_voxel(T[s], L[s], R[s], M[s], scene, H, 8)
        want = np.concatenate([fv.area[None], fv.colour_area, fv.optical_depth[None]])
        # Same float64 formulas summed in another order: a few ulp of the magnitudes.
        np.testing.assert_allclose(ref[v], want, rtol=1e-12, atol=1e-14 * np.abs(want).max(initial=1e-300))


@pytest.mark.parametrize("kind", ["grey", "grey_spec", "rgb_few", "rgb_many"])
@pytest.mark.parametrize("order", [8, 5])
def test_random_voxels_match_reference(rt, rng, kernels, kind, order):
    scene = _scene(kind, order)
    nvox = 3001  # thousands of voxels, not a multiple of the work-group size
    counts = rng.integers(0, 12, nvox)
    busy = rng.random(nvox) < 0.05  # some voxels span several blocks of the summation
    counts[busy] = rng.integers(12, 400, busy.sum())
    counts[:3] = (0, 1, 97)
    off, T, L, R, M = _segments(rng, counts, len(scene.materials))
    got = _kernel(rt, kernels, scene).run(off, T, L, R, M)
    ref, mag, g0 = _reference(off, T, L, R, M, scene, order)
    assert got.shape == (nvox, scene_nch(scene), (order + 1) ** 2) and got.dtype == np.float64
    l = sh.sh_lm(sh.n_coeffs(order))[0]  # noqa: E741
    assert np.all(got[:, :, l % 2 == 1] == 0.0)
    assert np.all(got[0] == 0.0)  # the empty voxel
    err = np.abs(got - ref)
    tol = _tolerance(mag, g0, order, fp64=False)
    _assert_within(err, tol)


def _assert_within(err: np.ndarray, tol: np.ndarray) -> None:
    bad = np.argwhere(err > tol)
    ratio = err / tol
    print(f"worst error / tolerance: {ratio.max():.3g} (per channel {ratio.max(axis=(0, 2)).round(3)})")
    assert len(bad) == 0, f"{len(bad)} coefficients off, worst ratio {ratio.max():.3g} at {bad[0]}"


def scene_nch(scene: Scene) -> int:
    from avrcl.core.scene import features

    return features(scene).channels + 2


def test_million_segments_in_one_voxel(rt, rng, kernels):
    """10^6 segments in one voxel keep float32 accuracy (compensated block sums).

    2000 distinct segments, each 500 times, interleaved: the float64 reference is 500
    times theirs. Naive float32 accumulation would drift by up to ~n eps = 0.06 of S;
    the tolerance is the same (32 + 4 l) ulp of S as for a few segments.
    """
    scene = _scene("rgb_few")
    distinct, rep = 2000, 500
    off, T, L, R, M = _segments(rng, np.array([distinct]), 3, thick=0.0)
    L[:] = np.float32(1e-3 * H)  # many tiny pieces: a large sum of small terms
    big = [np.tile(x, (rep,) + (1,) * (x.ndim - 1)) for x in (T, L, R, M)]
    got = _kernel(rt, kernels, scene).run(np.array([0, distinct * rep], np.uint32), *big)
    ref, mag, g0 = _reference(off, T, L, R, M, scene, 8)
    _assert_within(np.abs(got - rep * ref), _tolerance(rep * mag, rep * g0, 8, fp64=False))


@pytest.mark.parametrize("nvox", [1, 2, 15, 16, 17, 1023, 1029])
def test_awkward_voxel_counts_and_tiny_voxels(rt, rng, kernels, nvox):
    """0 and 1 segments per voxel, voxel counts around the work-group size, offsets
    that do not start at 0 (a slice of a larger segment array)."""
    scene = _scene("grey")
    counts = rng.choice([0, 1, 2, 7, 8, 9, 129], nvox)
    off, T, L, R, M = _segments(rng, counts, 1)
    shift = 5
    pad = lambda x: np.concatenate([np.repeat(x[:1], shift, axis=0), x]) if len(x) else np.zeros((shift,) + x.shape[1:], x.dtype)  # noqa: E731
    Tp, Lp, Rp, Mp = (pad(a) for a in (T, L, R, M))
    if len(T) == 0:
        Tp[:] = (1.0, 0.0, 0.0)
    got = _kernel(rt, kernels, scene).run(off + shift, Tp, Lp, Rp, Mp)
    ref, mag, g0 = _reference(off, T, L, R, M, scene, 8)
    assert np.all(got[counts == 0] == 0.0)
    _assert_within(np.abs(got - ref), _tolerance(mag, g0, 8, fp64=False))


def test_no_voxels_and_no_segments(rt, kernels):
    fh = _kernel(rt, kernels, _scene("grey"))
    assert fh.run(np.zeros(1, np.uint32), np.zeros((0, 3)), [], [], []).shape == (0, 3, 81)
    out = fh.run(np.zeros(4, np.uint32), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, int))
    assert out.shape == (3, 3, 81) and np.all(out == 0.0)


def test_single_segment_poles_and_axes(rt, kernels):
    """One segment along each axis and pole (and the +-1e-7 neighbourhood of the pole)."""
    scene = _scene("grey_spec")
    T = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, -1, 0], [1e-7, 0, 1], [0.6, 0.8, 0]], np.float32)
    n = len(T)
    off = np.arange(n + 1, dtype=np.uint32)
    L = np.full(n, 0.5 * H, np.float32)
    R = np.full(n, 0.01 * H, np.float32)
    M = np.arange(n, dtype=np.uint16) % len(scene.materials)
    got = _kernel(rt, kernels, scene).run(off, T, L, R, M)
    ref, mag, g0 = _reference(off, T, L, R, M, scene, 8)
    _assert_within(np.abs(got - ref), _tolerance(mag, g0, 8, fp64=False))


def test_thick_segments_use_the_host_rule(rt, rng, kernels):
    """Coverage a above KERNEL_MAX_COVERAGE (incl. a > 1, the clamp) is done on the host:
    each segment exactly once, whichever side of the threshold its rounding falls."""
    scene = _scene("rgb_few")
    fh = _kernel(rt, kernels, scene)
    a = np.concatenate([[KERNEL_MAX_COVERAGE], np.nextafter(np.float32(KERNEL_MAX_COVERAGE), [0, 2]),
                        [0.5, 0.9, 0.999, 1.0, 1.7]])  # fmt: skip
    n = len(a)
    L = np.full(n, H, np.float32)
    R = (a * 1.5 * H * H / (2 * L.astype(np.float64))).astype(np.float32)
    T = _tangents(rng, n)
    M = (np.arange(n) % 3).astype(np.uint16)
    off = np.array([0, 3, 3, n], dtype=np.uint32)
    got = fh.run(off, T, L, R, M)
    ref, mag, g0 = _reference(off, T, L, R, M, scene, 8)
    _assert_within(np.abs(got - ref), _tolerance(mag, g0, 8, fp64=False))


def test_float64_kernel(rt, rng, kernels):
    if not rt.info.fp64:
        pytest.xfail(f"{rt.info.describe()} has no fp64")
    scene = _scene("rgb_many", dtype="float64")
    off, T, L, R, M = _segments(rng, rng.integers(0, 20, 777), len(scene.materials))
    T = T.astype(np.float64)
    got = _kernel(rt, kernels, scene).run(off, T, L, R, M)
    ref, mag, g0 = _reference(off, T, L, R, M, scene, 8)
    # The reference itself truncates its series at 1e-12 of g_0 (funk_hecke.SERIES_RTOL).
    _assert_within(np.abs(got - ref), _tolerance(mag, g0, 8, fp64=True) + 2e-12 * g0[:, None, :])


@pytest.mark.parametrize("order", [0, 1, 2])
def test_lowest_orders(rt, rng, kernels, order):
    scene = _scene("grey_spec", order)
    off, T, L, R, M = _segments(rng, rng.integers(0, 9, 50), len(scene.materials))
    got = _kernel(rt, kernels, scene).run(off, T, L, R, M)
    assert got.shape == (50, 3, (order + 1) ** 2)
    ref, mag, g0 = _reference(off, T, L, R, M, scene, order)
    _assert_within(np.abs(got - ref), _tolerance(mag, g0, order, fp64=False))


def test_refusals(rt, kernels):
    sun = Scene(lights=(Light.sun((0.0, 0.0, 1.0)),))
    with pytest.raises(SceneError, match="headlight"):
        FunkHeckeKernel(rt, sun, H)
    fh = _kernel(rt, kernels, _scene("grey"))
    off = np.array([0, 2], np.uint32)
    T = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="zero tangent"):
        fh.run(off, T, [H, H], [0.01 * H, 0.01 * H], [0, 0])
    # a zero tangent of zero length adds nothing, as in the reference
    out = fh.run(off, T, [0.0, H], [0.01 * H, 0.01 * H], [0, 0])
    ref, _, _ = _reference(np.array([0, 1], np.uint32), T[1:], [H], [0.01 * H], [0], _scene("grey"), 8)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6 * np.abs(ref).max())  # float32 kernel
    with pytest.raises(ValueError, match="material"):
        fh.run(off, T + 1, [H, H], [H, H], [0, 1])
    with pytest.raises(ValueError, match="offsets"):
        fh.run(np.array([0, 3], np.uint32), T + 1, [H, H], [H, H], [0, 0])


# ------------------------------------------------------------- against the sampled path


@pytest.mark.parametrize("kind,order", [("grey_spec", 8), ("rgb_few", 8), ("rgb_few", 16)])
def test_at_least_as_accurate_as_sampling(rt, rng, kernels, kind, order):
    """The FH series vs the sampled path's: the exact headlight functions at octahedron
    samples (k = 5, 8192 views; lighting.voxel_shade, exact specular integral)
    projected with sh.fit_matrix, both compared with the exact functions at random views.

    The FH coefficients are the exact L2 projection, so their error is the truncation
    error alone; sampling adds aliasing on top. RMS over 20000 random directions.
    """
    scene = _scene(kind, order)
    nvox = 6
    off, T, L, R, M = _segments(rng, rng.integers(5, 40, nvox), len(scene.materials), thick=0.0)
    fh = _kernel(rt, kernels, scene).run(off, T, L, R, M)
    samples = octahedron_samples(5)
    hs = hemisphere(samples)
    m_even = sh.fit_matrix(5, order, "project", even=True)
    cols = sh.even_indices(order)
    V = _tangents(np.random.default_rng(7), 20000).astype(np.float64)
    B = sh.real_sh(V, order)
    nch = fh.shape[1]
    worse = []
    for v in range(nvox):
        s = slice(off[v], off[v + 1])
        shade = voxel_shade(T[s], L[s], R[s], M[s], hs.directions, scene, H)
        vals = np.concatenate([shade.area[None], (shade.intensity.T * shade.area)[: nch - 2],
                               shade.optical_depth[None]])  # fmt: skip
        sampled = np.zeros((nch, sh.n_coeffs(order)))
        sampled[:, cols] = vals @ m_even
        exact = headlight_voxel_functions(V, T[s], L[s], R[s], M[s], scene, H)
        want = np.concatenate([exact.area[None], exact.colour_area, exact.optical_depth[None]])
        # the sampled inputs are the same exact functions (a consistency check of the two references)
        chk = headlight_voxel_functions(hs.directions, T[s], L[s], R[s], M[s], scene, H)
        np.testing.assert_allclose(vals[0], chk.area, rtol=1e-12)
        rms_fh = np.sqrt(np.mean((fh[v] @ B.T - want) ** 2, axis=1))
        rms_s = np.sqrt(np.mean((sampled @ B.T - want) ** 2, axis=1))
        print(f"voxel {v}: rms FH {rms_fh} sampled {rms_s}")
        # FH is the L2-optimal truncation; the 1e-3 allowance covers the Monte Carlo
        # noise of the cross term when sampling's aliasing is far below the truncation.
        worse.append(rms_fh > rms_s * (1 + 1e-3))
    assert not np.any(worse)


@pytest.mark.parametrize("kind,order,thick", [("grey", 8, 0.02), ("rgb_few", 5, 0.02), ("rgb_many", 6, 0.6)])
def test_compact_output_is_the_full_output_s_even_columns(rt, rng, kernels, kind, order, thick):
    """compact=True writes only the even orders' columns, the same values bit for bit
    (the odd ones of the full layout are zero), thick segments' host sums included."""
    scene = _scene(kind, order)
    full = _kernel(rt, kernels, scene)
    comp = _kernel(rt, kernels, scene, compact=True)
    counts = rng.integers(0, 40, 23)
    off, T, L, R, M = _segments(rng, counts, len(scene.materials), thick=thick)
    a = full.run(off, T, L, R, M)
    b = comp.run(off, T, L, R, M)
    assert comp.out_nc == len(comp.cols) and b.shape == (*a.shape[:2], comp.out_nc)
    assert np.array_equal(b, a[:, :, comp.cols])
    odd = np.setdiff1d(np.arange(full.nc), full.cols)
    assert not np.any(a[:, :, odd])
    if thick > 0.5:  # some pieces took the host path for their optical depth
        assert np.any(2 * R.astype(np.float64) * L / (1.5 * H * H) > KERNEL_MAX_COVERAGE)
