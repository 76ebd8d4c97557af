"""The averaged-lighting reference (avrcl.voxelize.lighting) against quadrature and brute force.

Three independent checks of the closed forms:
* direct quadrature of Eq. 2/4 in the paper's frame (scipy quad, tolerance 1e-12),
* a brute-force average over points of the cylinder surface in a frame chosen without
  looking at V (no N, B, alpha, beta, theta limits),
* the defining properties of Eq. 5, 6, 7 (lit set, weighted mean, product of coverages).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable

import numpy as np
import pytest
from scipy.integrate import quad, quad_vec

from avrcl.core.scene import Light, Material, Scene
from avrcl.voxelize import lighting as lg

HALF_PI = 0.5 * math.pi
# Closed form vs quadrature: both are float64 with quad asked for epsrel=1e-12 and a
# negligible epsabs, and the closed forms lose at most a few ulp of their O(1) terms, so
# 1e-9 relative is the brief's target with three orders of margin (measured: 2e-11).
RTOL_QUAD = 1e-9
# The diffuse form is accurate relative to its result everywhere; values below 1e-30
# (30 orders under any colour) are beyond what quad resolves with epsabs=1e-40.
ATOL_ZERO = 1e-30
# Eq. 17 sums O(1) terms (F and cos^(k+1) at the limits), each rounded to ~1e-16: for a
# lit range of width w at the silhouette the result is ~w^2 and only the absolute error
# (~1e-16 of a unit colour) is kept. 1e-15 is that floor with margin.
ATOL_SPEC = 1e-15


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _random_dirs(rng: np.random.Generator, n: int) -> np.ndarray:
    return _unit(rng.normal(size=(n, 3)))


def _random_k(rng: np.random.Generator) -> float:
    # Integer, special and non-integer shininess, from 0 to 1000.
    if rng.random() < 0.5:
        return float(rng.choice([0.0, 0.5, 1.0, 2.0, 16.0, 128.0, 1000.0]))
    return float(rng.uniform(0.0, 60.0))


# ----------------------------------------------------------------- direct quadrature


def _frame(T: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """N and B straight from paper 4.1 (no degenerate handling: tests avoid end-on)."""
    vp = V - (V @ T) * T
    N = vp / np.linalg.norm(vp)
    return N, np.cross(T, N)


def _lit_breakpoint(L: np.ndarray, N: np.ndarray, B: np.ndarray) -> list[float] | None:
    """Where L.n(theta) = 0 inside the visible half (a jump of the specular integrand)."""
    ln, lb = float(L @ N), float(L @ B)
    return [math.atan(-ln / lb)] if lb != 0.0 else None


def _quad_phong(T: np.ndarray, V: np.ndarray, L: np.ndarray, k: float) -> tuple[float, float]:
    """Diffuse and specular factors: 1/2 int_{-pi/2}^{pi/2} F(n(theta)) cos(theta) dtheta.

    F is the plain OpenGL model on every visible normal: max(L.n, 0) and, where L.n > 0,
    max(H.n, 0)^k with 0^0 = 1. No theta0/theta1, no alpha, no beta.
    """
    N, B = _frame(T, V)
    H = _unit(L + V)

    def n_of(t: float) -> np.ndarray:
        return N * math.cos(t) + B * math.sin(t)

    def fd(t: float) -> float:
        return max(float(L @ n_of(t)), 0.0) * math.cos(t)

    def fs(t: float) -> float:
        n = n_of(t)
        if float(L @ n) <= 0.0:
            return 0.0
        return max(float(H @ n), 0.0) ** k * math.cos(t)

    pts = _lit_breakpoint(L, N, B)
    return 0.5 * _quad(fd, pts), 0.5 * _quad(fs, pts)


def _quad(f: Callable[[float], float], pts: list[float] | None) -> float:
    """quad over the visible half, tolerance 1e-12 relative. QUADPACK's 'roundoff
    detected' (ier 2) means it reached the float64 floor, which is what we ask for; any
    other failure (ier 1, 3, 4, 5: no convergence) fails the test."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # ier is checked below instead
        val, _, info, *_ = quad(
            f, -HALF_PI, HALF_PI, points=pts, epsabs=1e-40, epsrel=1e-12, limit=500, full_output=1
        )
    ier = 0 if isinstance(info, dict) else info
    assert ier in (0, 2), f"quad failed, ier={ier}"
    return val


def _assert_rel(actual: float, expected: float, atol: float = ATOL_ZERO) -> None:
    assert np.isfinite(actual)
    assert abs(actual - expected) <= RTOL_QUAD * abs(expected) + atol, (actual, expected)


def test_diffuse_and_specular_match_quadrature() -> None:
    rng = np.random.default_rng(20040101)
    for _ in range(300):
        T, V, L = _random_dirs(rng, 3)
        k = _random_k(rng)
        d_ref, s_ref = _quad_phong(T, V, L, k)
        _assert_rel(float(lg.diffuse_average(T, V, L)), d_ref)
        _assert_rel(float(lg.specular_average(T, V, L, k)), s_ref, ATOL_SPEC)


def test_vectorised_equals_scalar_calls() -> None:
    # Broadcasting (m, 1, 3) x (1, n, 3) must give the same numbers as one-by-one calls.
    rng = np.random.default_rng(7)
    T = _random_dirs(rng, 5)[None, :, :]
    V = _random_dirs(rng, 3)[:, None, :]
    L = _random_dirs(rng, 3)[:, None, :]
    k = np.array([0.0, 0.5, 3.0, 16.0, 1000.0])
    s = lg.specular_average(T, V, L, k)
    d = lg.diffuse_average(T, V, L)
    assert s.shape == d.shape == (3, 5)
    for i in range(3):
        for j in range(5):
            # Same float64 operations, element by element: equal to rounding.
            assert s[i, j] == pytest.approx(
                float(lg.specular_average(T[0, j], V[i, 0], L[i, 0], k[j])), rel=1e-14, abs=1e-300
            )
            assert d[i, j] == pytest.approx(
                float(lg.diffuse_average(T[0, j], V[i, 0], L[i, 0])), rel=1e-14, abs=1e-300
            )


def _phong_rgb_integrand(
    N: np.ndarray,
    B: np.ndarray,
    V: np.ndarray,
    Ls: np.ndarray,
    colors: np.ndarray,
    mat: lg.MaterialArrays,
    amb_light: np.ndarray,
) -> Callable[[float], np.ndarray]:
    """theta -> OpenGL Phong RGB on the normal n(theta), times cos(theta) (Eq. 2/4)."""
    Hs = _unit(Ls + V)
    k = float(mat.shininess)

    def f(t: float) -> np.ndarray:
        n = N * math.cos(t) + B * math.sin(t)
        rgb = mat.ambient * amb_light
        for L, H, c in zip(Ls, Hs, colors, strict=True):
            ln = float(L @ n)
            if ln > 0:
                rgb = rgb + mat.diffuse * c * ln + mat.specular * c * max(float(H @ n), 0.0) ** k
        return rgb * math.cos(t)

    return f


def test_full_average_matches_quadrature() -> None:
    """segment_intensity (ambient + several coloured lights) vs quad of the RGB integrand."""
    rng = np.random.default_rng(11)
    for _ in range(100):
        T, V = _random_dirs(rng, 2)
        n_lights = int(rng.integers(1, 4))
        Ls = _random_dirs(rng, n_lights)
        if rng.random() < 0.3:
            Ls[0] = V  # a headlight
        colors = rng.uniform(0, 1.5, (n_lights, 3))
        amb_light = rng.uniform(0, 0.5, 3)
        mat = lg.MaterialArrays(
            ambient=rng.uniform(0, 1, 3),
            diffuse=rng.uniform(0, 1, 3),
            specular=rng.uniform(0, 1, 3),
            shininess=np.array(_random_k(rng)),
        )
        got = lg.segment_intensity(T, V, Ls, colors, mat, amb_light)
        N, B = _frame(T, V)
        f = _phong_rgb_integrand(N, B, V, Ls, colors, mat, amb_light)
        pts = sorted(p for L in Ls for p in (_lit_breakpoint(L, N, B) or []))
        ref = (
            0.5
            * quad_vec(f, -HALF_PI, HALF_PI, epsabs=1e-40, epsrel=1e-12, points=pts or None, limit=2000)[0]
        )
        # quad_vec's error control is on the max-norm of the RGB vector: relative to the
        # largest channel, 1e-9 as above.
        np.testing.assert_allclose(got, ref, rtol=0, atol=RTOL_QUAD * np.abs(ref).max() + ATOL_ZERO)


# ------------------------------------------------------------ frame-free brute force


_BF_M = 1 << 18  # surface samples around the circumference


def _brute_force(
    T: np.ndarray,
    V: np.ndarray,
    Ls: np.ndarray,
    colors: np.ndarray,
    mat: lg.MaterialArrays,
    amb: np.ndarray,
    r: float = 0.37,
) -> tuple[np.ndarray, float]:
    """Average colour and projected area per unit length from points on the surface.

    The cross-section basis (e1, e2) is fixed by T alone; each sample is a point on the
    surface, its normal is its offset from the axis, back-facing points (V.n <= 0) are
    dropped and the rest weighted by their projected area r dphi (V.n). Directional
    lights and an orthographic view make shading independent of the position along the
    axis, so one ring of points stands for the whole length.
    """
    e1 = _unit(np.cross(T, [0.3, -0.5, 0.81]))
    e2 = np.cross(T, e1)
    dphi = 2 * math.pi / _BF_M
    phi = (np.arange(_BF_M) + 0.5) * dphi
    p = r * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2) + 0.25 * T
    radial = p - (p @ T)[:, None] * T
    n = radial / np.linalg.norm(radial, axis=1, keepdims=True)
    vn = n @ V
    keep = vn > 0
    n, w = n[keep], vn[keep] * r * dphi
    rgb = np.broadcast_to(mat.ambient * amb, (len(n), 3)).copy()
    for L, c in zip(Ls, colors, strict=True):
        H = _unit(L + V)
        ln = n @ L
        lit = ln > 0
        rgb += np.where(lit, ln, 0.0)[:, None] * (mat.diffuse * c)
        hn = np.maximum(n @ H, 0.0)
        rgb += np.where(lit, hn ** float(mat.shininess), 0.0)[:, None] * (mat.specular * c)
    return (w @ rgb) / w.sum(), float(w.sum())


def _bf_tol(mat: lg.MaterialArrays, colors: np.ndarray) -> float:
    # The midpoint rule meets a jump of the specular term at each light's lit boundary
    # (OpenGL's L.n > 0 rule): error at most dphi * jump / 2 per light in the average.
    # Kinks elsewhere are O(dphi^2) ~ 4e-11. Doubled for margin.
    dphi = 2 * math.pi / _BF_M
    return dphi * float(np.sum(mat.specular * colors)) + 1e-9


def _random_case(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, lg.MaterialArrays, np.ndarray]:
    n_lights = int(rng.integers(1, 3))
    Ls = _random_dirs(rng, n_lights)
    colors = rng.uniform(0, 1, (n_lights, 3))
    mat = lg.MaterialArrays(
        rng.uniform(0, 1, 3), rng.uniform(0, 1, 3), rng.uniform(0, 1, 3), np.array(_random_k(rng))
    )
    return Ls, colors, mat, rng.uniform(0, 0.3, 3)


def test_brute_force_surface_average() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        T, V = _random_dirs(rng, 2)
        Ls, colors, mat, amb = _random_case(rng)
        ref, area_per_length = _brute_force(T, V, Ls, colors, mat, amb)
        got = lg.segment_intensity(T, V, Ls, colors, mat, amb)
        np.testing.assert_allclose(got, ref, rtol=0, atol=_bf_tol(mat, colors))
        # Eq. 3 per unit length: midpoint rule on a kinked integrand, O(dphi^2) ~ 1e-11.
        assert float(lg.projected_area(0.37, 1.0, T, V)) == pytest.approx(area_per_length, rel=1e-9)


@pytest.mark.parametrize("angle", [1e-7, 1e-4, 1e-2])
def test_grazing_view_against_brute_force(angle: float) -> None:
    """V almost along T: |V_p| tiny, the frame must still be the right one."""
    rng = np.random.default_rng(int(angle * 1e9))
    T = _unit(np.array([0.2, -0.7, 0.4]))
    side = _unit(np.cross(T, [1.0, 0.0, 0.0]))
    V = math.cos(angle) * T + math.sin(angle) * side
    for _ in range(3):
        Ls, colors, mat, amb = _random_case(rng)
        ref, area_per_length = _brute_force(T, V, Ls, colors, mat, amb)
        got = lg.segment_intensity(T, V, Ls, colors, mat, amb)
        np.testing.assert_allclose(got, ref, rtol=0, atol=_bf_tol(mat, colors))
        # |V_p| = sin(angle): the rejection V - (V.T)T is accurate to ~1e-16 absolute.
        assert float(lg.projected_area(0.37, 1.0, T, V)) == pytest.approx(
            2 * 0.37 * math.sin(angle), rel=1e-8
        )
        assert area_per_length == pytest.approx(2 * 0.37 * math.sin(angle), rel=1e-8)


# ------------------------------------------------------------------- Eq. 5 and frame


def test_integration_limits_are_the_lit_visible_set() -> None:
    """theta in [theta0, theta1] exactly where L.n(theta) > 0 on the visible half."""
    rng = np.random.default_rng(5)
    theta = np.linspace(-HALF_PI, HALF_PI, 2001)
    for _ in range(200):
        T, V, L = _random_dirs(rng, 3)
        N, B, _ = lg.cylinder_frame(T, V)
        t0, t1 = lg.integration_limits(N, B, L)
        inside = (theta >= t0) & (theta <= t1)
        ln = np.cos(theta) * (L @ N) + np.sin(theta) * (L @ B)
        # Away from the boundary (1e-9 rad: far above rounding of the limits) membership
        # must agree exactly.
        clear = (np.abs(theta - t0) > 1e-9) & (np.abs(theta - t1) > 1e-9)
        np.testing.assert_array_equal(inside[clear], (ln > 0)[clear])


def test_reduced_diffuse_equals_eq11() -> None:
    """Eq. 11 as printed and its reduction |L_p| (sin w - w cos w) / 4 are the same."""
    rng = np.random.default_rng(19)
    T, V, L = (_random_dirs(rng, 500) for _ in range(3))
    N, B, _ = lg.cylinder_frame(T, V)
    t0, t1 = lg.integration_limits(N, B, L)
    ln, lb = np.sum(L * N, -1), np.sum(L * B, -1)
    # Both are sums of O(1) terms rounded to ~1e-16: 1e-15 absolute.
    np.testing.assert_allclose(
        lg.diffuse_average(T, V, L), lg.diffuse_eq11(ln, lb, t0, t1), rtol=0, atol=1e-15
    )


def test_frame_is_orthonormal_and_reconstructs_v() -> None:
    rng = np.random.default_rng(9)
    T = _random_dirs(rng, 257)
    V = _random_dirs(rng, 257)
    N, B, vp = lg.cylinder_frame(T, V)
    # Orthonormality and V = (V.T)T + |V_p| N to ~20 ulp of 1 (a few rounded products).
    np.testing.assert_allclose(np.sum(N * T, -1), 0, atol=5e-15)
    np.testing.assert_allclose(np.linalg.norm(N, axis=-1), 1, atol=5e-15)
    np.testing.assert_allclose(np.cross(T, N), B, atol=5e-15)
    np.testing.assert_allclose(np.sum(T * V, -1)[:, None] * T + vp[:, None] * N, V, atol=5e-15)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_end_on_view(sign: float) -> None:
    T = _unit(np.array([0.3, 0.4, -0.5]))
    V = sign * T
    N, B, vp = lg.cylinder_frame(T, V)
    assert vp == 0.0
    assert abs(float(N @ T)) < 1e-15 and np.all(np.isfinite(B))
    assert float(lg.projected_area(0.1, 1.0, T, V)) == 0.0
    sun = _unit(np.array([1.0, 0.2, 0.1]))
    lights = np.stack([V, sun])
    shiny = lg.MaterialArrays(np.full(3, 0.1), np.full(3, 0.7), np.full(3, 0.5), np.array(8.0))
    assert np.all(np.isfinite(lg.segment_intensity(T, V, lights, np.ones((2, 3)), shiny, np.ones(3))))
    # Documented colour: the half-cylinder facing N. The headlight L = V = +-T lights no
    # point (L.n = 0); the sun's diffuse term is that of a view from N.
    matte = lg.MaterialArrays(np.full(3, 0.1), np.full(3, 0.7), np.zeros(3), np.array(8.0))
    c = lg.segment_intensity(T, V, lights, np.ones((2, 3)), matte, np.ones(3))
    np.testing.assert_allclose(c, 0.1 + 0.7 * lg.diffuse_average(T, N, sun), rtol=1e-14)  # same ops


# --------------------------------------------------------------------- light cases


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_light_parallel_to_axis_gives_no_diffuse_or_specular(sign: float) -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        T, V = _random_dirs(rng, 2)
        L = sign * T
        assert float(lg.diffuse_average(T, V, L)) == 0.0
        for k in (0.0, 0.5, 16.0):
            assert float(lg.specular_average(T, V, L, k)) == 0.0


def test_light_nearly_parallel_to_axis_matches_quadrature() -> None:
    """Just off the axis the lit half is a real half: OpenGL's rule applies, quad agrees."""
    rng = np.random.default_rng(4)
    # T = +z so that L_p = eps (cos phi, sin phi, 0) is exact: a generic rounded unit L
    # would fix L_p only to ~1e-16 absolute, i.e. its direction to 1e-16/eps, an input
    # uncertainty rather than an error of either computation.
    T = np.array([0.0, 0.0, 1.0])
    for eps in (1e-10, 1e-6, 1e-3):
        V = _random_dirs(rng, 1)[0]
        phi = rng.uniform(0, 2 * math.pi)
        L = np.array([eps * math.cos(phi), eps * math.sin(phi), math.sqrt(1 - eps * eps)])
        for k in (0.0, 0.5, 1.0, 30.0):
            d_ref, s_ref = _quad_phong(T, V, L, k)
            _assert_rel(float(lg.diffuse_average(T, V, L)), d_ref)
            _assert_rel(float(lg.specular_average(T, V, L, k)), s_ref, ATOL_SPEC)


def test_light_opposite_view() -> None:
    """L = -V: lit side is exactly the hidden side. H = normalize(0) is set to 0."""
    rng = np.random.default_rng(6)
    T = _random_dirs(rng, 50)
    V = _random_dirs(rng, 50)
    for k in (0.0, 0.5, 1.0, 1000.0):
        s = lg.specular_average(T, V, -V, k)
        # alpha = +-pi up to rounding of L.B: the range has width <= ~1e-16 rad.
        assert np.all(np.isfinite(s)) and np.all(s <= 1e-15)
    assert np.all(lg.diffuse_average(T, V, -V) <= 1e-15)


def test_empty_and_tiny_lit_range() -> None:
    """L_p opposite V_p (alpha = pi, L != -V), then slightly off: tiny range vs quad."""
    T = np.array([0.0, 0.0, 1.0])
    V = _unit(np.array([0.6, 0.0, 0.3]))
    L = _unit(np.array([-0.2, 0.0, 0.9]))  # L_p = -c V_p
    N, B, _ = lg.cylinder_frame(T, V)
    t0, t1 = lg.integration_limits(N, B, L)
    assert t1 - t0 == 0.0
    assert float(lg.diffuse_average(T, V, L)) == 0.0
    assert float(lg.specular_average(T, V, L, 5.0)) == 0.0
    for off in (1e-6, 1e-3, 0.1):
        L2 = _unit(np.array([-0.2, off, 0.9]))
        for k in (0.0, 0.5, 7.3, 1000.0):
            d_ref, s_ref = _quad_phong(T, V, L2, k)
            _assert_rel(float(lg.diffuse_average(T, V, L2)), d_ref)
            _assert_rel(float(lg.specular_average(T, V, L2, k)), s_ref, ATOL_SPEC)


def test_half_vector_parallel_to_axis() -> None:
    """L + V along T: H_p = 0 (and alpha = pi). Exactly 0, for every k, no NaN."""
    T = np.array([0.0, 0.0, 1.0])
    a = 0.7
    V = np.array([math.sin(a), 0.0, math.cos(a)])
    L = np.array([-math.sin(a), 0.0, math.cos(a)])
    for k in (0.0, 0.5, 1.0, 1000.0):
        assert float(lg.specular_average(T, V, L, k)) == 0.0


def test_small_half_vector_projection_with_small_k() -> None:
    """|H_p| -> 0 with a full lit range (V and L both near T): the paper's |H_p|^(k-1)
    would be 0 * inf for k < 1; the rewritten form stays finite and matches quad."""
    T = np.array([0.0, 0.0, 1.0])
    for tilt in (1e-3, 1e-6):
        V = _unit(np.array([tilt, 0.0, 1.0]))
        L = _unit(np.array([tilt, 0.3 * tilt, 1.0]))
        for k in (0.0, 0.25, 0.5, 0.99):
            _, s_ref = _quad_phong(T, V, L, k)
            _assert_rel(float(lg.specular_average(T, V, L, k)), s_ref, ATOL_SPEC)


# ------------------------------------------------------------------------- shininess


def test_k_zero_is_constant_specular_on_the_lit_side() -> None:
    # 0^0 = 1: under a headlight every visible point is lit, the average is exactly 1.
    rng = np.random.default_rng(8)
    T, V = _random_dirs(rng, 2)
    assert float(lg.specular_average(T, V, V, 0.0)) == pytest.approx(1.0, rel=1e-14)
    # Generally the lit share of the projected area: (sin theta1 - sin theta0) / 2.
    for _ in range(20):
        T, V, L = _random_dirs(rng, 3)
        N, B, _ = lg.cylinder_frame(T, V)
        t0, t1 = lg.integration_limits(N, B, L)
        assert float(lg.specular_average(T, V, L, 0.0)) == pytest.approx(
            0.5 * (math.sin(t1) - math.sin(t0)), rel=1e-12, abs=1e-16
        )


@pytest.mark.parametrize("k", [0.0, 0.5, 1.0, 1000.0, 1e6])
def test_special_shininess_headlight(k: float) -> None:
    """Headlight: H = V, H.n = |V_p| cos(theta), so the average is |V_p|^k B(1/2,(k+2)/2)/2."""
    rng = np.random.default_rng(10)
    T = _random_dirs(rng, 64)
    V = _random_dirs(rng, 64)
    _, _, vp = lg.cylinder_frame(T, V)
    from scipy.special import beta

    ref = vp**k * 0.5 * beta(0.5, (k + 2) / 2)  # 1/2 int cos^(k+1) over [-pi/2, pi/2]
    got = lg.specular_average(T, V, V, k)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-300)  # same beta, few ulp


def test_paper_eq17_literal_limits_are_wrong() -> None:
    """Evidence for the departure: Eq. 17 as printed (F(theta0 + beta, theta1 + beta),
    |H_p|^(k-1) H.N) disagrees with quadrature once beta != 0, ours agrees; with beta = 0
    (headlight) they coincide."""
    rng = np.random.default_rng(12)
    wrong = 0
    for _ in range(40):
        T, V, L = _random_dirs(rng, 3)
        k = 8.0
        N, B, _ = lg.cylinder_frame(T, V)
        t0, t1 = lg.integration_limits(N, B, L)
        H = _unit(L + V)
        hn, hb = float(H @ N), float(H @ B)
        hp, beta = math.hypot(hn, hb), math.atan2(hb, hn)
        closed = (max(math.cos(t1 - beta), 0) ** (k + 1) - max(math.cos(t0 - beta), 0) ** (k + 1)) / (k + 1)
        paper = (
            0.5 * hp ** (k - 1) * (hn * float(lg.specular_integral(t0 + beta, t1 + beta, k)) + hb * closed)
        )
        _, s_ref = _quad_phong(T, V, L, k)
        _assert_rel(float(lg.specular_average(T, V, L, k)), s_ref, ATOL_SPEC)
        if abs(beta) > 0.1 and s_ref > 1e-3 and abs(paper - s_ref) > 1e-3 * s_ref:
            wrong += 1
    assert wrong >= 10
    T, V = _random_dirs(rng, 2)  # headlight, beta = 0: both readings agree
    N, B, _ = lg.cylinder_frame(T, V)
    hp = float(np.hypot(V @ N, V @ B))
    paper = 0.5 * hp ** (k - 1) * float(V @ N) * float(lg.specular_integral(-HALF_PI, HALF_PI, k))
    assert float(lg.specular_average(T, V, V, k)) == pytest.approx(paper, rel=1e-12)


# ----------------------------------------------------------------------------- table


def test_exact_specular_integral_matches_quadrature() -> None:
    """F(u0, u1) = int max(cos u, 0)^(k+1): relative accuracy also deep in the tails,
    where G(u1) - G(u0) would return rounding noise."""
    rng = np.random.default_rng(21)
    for _ in range(300):
        k = _random_k(rng)
        u0, u1 = np.sort(rng.uniform(-HALF_PI - 0.3, HALF_PI + 0.3, 2))
        if rng.random() < 0.3:  # a short range far in a tail
            u0 = rng.uniform(1.0, HALF_PI)
            u1 = min(u0 + rng.uniform(1e-6, 0.3), HALF_PI + 0.1)
        a, b = max(u0, -HALF_PI), min(u1, HALF_PI)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a smooth integrand: quad must converge cleanly
            ref = (
                quad(lambda u, m=k + 1: math.cos(u) ** m, a, b, epsabs=1e-300, epsrel=1e-13, limit=200)[0]
                if b > a
                else 0.0
            )
        got = float(lg.specular_integral(u0, u1, k))
        # quad at 1e-13 and the incomplete beta at ~1e-15: 1e-10 relative (values below
        # 1e-280 underflow in quad's own arithmetic).
        assert got == pytest.approx(ref, rel=1e-10, abs=1e-280), (k, u0, u1)


@pytest.mark.parametrize("k", [0.0, 0.5, 1.0, 16.0, 100.0, 1000.0])
@pytest.mark.parametrize("size", [64, 1024])
def test_table_error_within_bound(k: float, size: int) -> None:
    table = lg.SpecularTable(k, size)
    u = np.linspace(-math.pi - 0.5, math.pi + 0.5, 100_003)
    exact = lg.specular_integral(-math.pi, u, k)
    err = np.abs(table.cumulative(u) - exact).max()
    # The a priori bound h^2/8 max|G''| (plus float64 rounding of G, ~1e-16).
    assert err <= table.error_bound + 1e-15
    if size == 1024:  # and it is sharp once the peak spans many nodes (measured ratio ~1)
        assert err >= 0.5 * table.error_bound
    hermite = lg.SpecularTable(k, size, "hermite")
    herr = np.abs(hermite.cumulative(u) - exact).max()
    assert herr < err  # cubic Hermite (with exact slopes) beats linear at every size


def test_table_path_of_specular_average() -> None:
    """specular_average with a table is off the exact path by at most error_bound
    (|error| <= 1/2 |H_p|^k |cos beta| * 2 * error_bound)."""
    rng = np.random.default_rng(13)
    T = _random_dirs(rng, 2000)
    V = _random_dirs(rng, 2000)
    L = _random_dirs(rng, 2000)
    for k in (0.0, 0.5, 3.0, 16.0, 1000.0):
        for size in (64, 256, 1024):
            exact = lg.specular_average(T, V, L, k)
            tab = lg.specular_average(T, V, L, k, table_size=size)
            bound = lg.specular_table(k, size).error_bound
            assert np.abs(tab - exact).max() <= bound + 1e-15


def test_table_per_material_shininess() -> None:
    # Mixed shininess in one call: one table per distinct k, same as separate calls.
    rng = np.random.default_rng(14)
    T, V, L = (_random_dirs(rng, 30) for _ in range(3))
    k = rng.choice([0.5, 16.0, 100.0], 30)
    mixed = lg.specular_average(T, V, L, k, table_size=256)
    for kv in (0.5, 16.0, 100.0):
        sel = k == kv
        # Same table and operations; numpy's SIMD sin/cos may differ by an ulp with length.
        np.testing.assert_allclose(
            mixed[sel],
            lg.specular_average(T[sel], V[sel], L[sel], kv, table_size=256),
            rtol=1e-14,
            atol=1e-300,
        )


# ---------------------------------------------------------------------- robustness


def test_no_nan_or_inf_on_degenerate_inputs() -> None:
    rng = np.random.default_rng(15)
    T0 = _unit(np.array([0.1, 0.2, 0.97]))
    special = np.array(
        [T0, -T0, [0, 0, 0], [1, 0, 0], [0, 0, 1], T0 + [1e-17, 0, 0], T0 + [1e-300, 0, 0], [1e-300, 0, 0]],
        dtype=np.float64,
    )
    dirs = np.concatenate([special, _random_dirs(rng, 9)])
    T = dirs[:, None, :]
    V = dirs[None, :, :]
    n = len(dirs)
    L = np.concatenate(
        [np.broadcast_to(dirs, (1, n, n, 3)), -V[..., None, :], V[..., None, :]], axis=2
    )  # and L = +-V
    mat = lg.MaterialArrays(np.full(3, 0.1), np.full(3, 0.6), np.full(3, 0.9), np.array(0.0))
    with np.errstate(divide="raise", invalid="raise", over="raise"):
        for k in (0.0, 0.5, 1.0, 1000.0, 1e6):
            for size in (None, 64):
                m = lg.MaterialArrays(mat.ambient, mat.diffuse, mat.specular, np.array(k))
                c = lg.segment_intensity(T, V, L, np.ones((L.shape[-2], 3)), m, np.ones(3), table_size=size)
                assert c.shape == (len(dirs), len(dirs), 3) and np.all(np.isfinite(c))
                # Each light adds at most diffuse 1 + specular 1 per unit colour.
                assert np.all(c >= 0) and np.all(c <= 0.1 + L.shape[-2] * 1.5 + 1e-12)
        a = lg.projected_area(0.1, 1.0, T, V)
        assert np.all(np.isfinite(a)) and np.all(a >= 0)


# -------------------------------------------------------------------------- voxels


def _scene() -> Scene:
    return Scene(
        materials=(
            Material((0.1, 0.05, 0.0), (0.8, 0.5, 0.2), (0.5, 0.5, 0.5), 24.0),
            Material((0.0, 0.1, 0.1), (0.1, 0.6, 0.9), (0.0, 0.0, 0.0), 1.0),
        ),
        lights=(
            Light.ambient_light((0.2, 0.2, 0.3)),
            Light.headlight(),
            Light.sun((0.3, -0.4, 0.8), (1.0, 0.9, 0.7)),
        ),
        line_types=("a", "b"),
    )


def test_voxel_shade_is_eq6_and_eq7() -> None:
    rng = np.random.default_rng(16)
    scene = _scene()
    h = 0.5
    n, m = 37, 11
    T = _random_dirs(rng, n)
    lengths = rng.uniform(0.01, 0.8, n)
    radii = rng.uniform(0.001, 0.02, n)
    ids = rng.integers(0, 2, n)
    views = _random_dirs(rng, m)
    out = lg.voxel_shade(T, lengths, radii, ids, views, scene, h)
    mats = lg.MaterialArrays.from_scene(scene).take(ids)
    for j, v in enumerate(views):
        dirs, colors, amb = lg.scene_lights(scene, v)
        c = lg.segment_intensity(T, v, dirs, colors, mats, amb)  # (n, 3)
        a = 2 * radii * lengths * np.linalg.norm(v - (T @ v)[:, None] * T, axis=1)
        # Same numbers summed in another order: 1e-12.
        np.testing.assert_allclose(out.area[j], a.sum(), rtol=1e-12)
        np.testing.assert_allclose(out.intensity[j], (a @ c) / a.sum(), rtol=1e-12)
        np.testing.assert_allclose(out.opacity[j], 1 - np.prod(1 - a / (1.5 * h * h)), rtol=1e-12)
    np.testing.assert_allclose(out.opacity, -np.expm1(-out.optical_depth), rtol=1e-15)
    # Chunking (here 5 segment-view pairs at a time) changes only the summation order.
    small = lg.voxel_shade(T, lengths, radii, ids, views, scene, h, chunk=5)
    for f in ("intensity", "area", "optical_depth", "opacity"):
        np.testing.assert_allclose(getattr(small, f), getattr(out, f), rtol=1e-12)
    # The table path stays within the table bound of the exact one (specular <= 1/light).
    tab = lg.voxel_shade(T, lengths, radii, ids, views, scene, h, table_size=scene.specular_table_size)
    bound = 2 * lg.specular_table(24.0, scene.specular_table_size).error_bound
    np.testing.assert_allclose(tab.intensity, out.intensity, rtol=0, atol=bound)


def test_voxel_with_end_on_and_empty_segments() -> None:
    scene = _scene()
    T = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    views = np.array([[0.0, 0.0, 1.0]])
    out = lg.voxel_shade(T[:1], [0.3], [0.01], [0], views, scene, 1.0)
    assert out.area[0] == 0.0 and out.opacity[0] == 0.0 and out.optical_depth[0] == 0.0
    np.testing.assert_array_equal(out.intensity, 0.0)
    both = lg.voxel_shade(T, [0.3, 0.3], [0.01, 0.01], [0, 0], views, scene, 1.0)
    side = lg.voxel_shade(T[1:], [0.3], [0.01], [0], views, scene, 1.0)
    # The end-on segment has zero weight: the colour is the side-on one to rounding.
    np.testing.assert_allclose(both.intensity, side.intensity, rtol=1e-15)
    none = lg.voxel_shade(np.zeros((0, 3)), [], [], [], views, scene, 1.0)
    assert none.area[0] == 0.0 and np.all(none.intensity == 0.0) and none.opacity[0] == 0.0


def test_tiny_radius_keeps_colour_and_linear_opacity() -> None:
    scene = _scene()
    h = 2.0
    T = _unit(np.array([[0.3, 0.1, 0.9]]))
    views = _random_dirs(np.random.default_rng(17), 5)
    big = lg.voxel_shade(T, [1.0], [0.05 * h], [0], views, scene, h)
    tiny = lg.voxel_shade(T, [1.0], [1e-9 * h], [0], views, scene, h)
    # Non-premultiplied: the colour does not depend on the radius (1e-14: rounding).
    np.testing.assert_allclose(tiny.intensity, big.intensity, rtol=1e-14)
    share = tiny.area / (1.5 * h * h)
    # log1p/expm1 keep full relative precision at 1e-10: 1e-14.
    np.testing.assert_allclose(tiny.opacity, share, rtol=1e-14)
    assert np.all(tiny.opacity > 0)


def test_radius_near_voxel_edge_is_clamped() -> None:
    scene = _scene()
    h = 1.0
    T = np.array([[1.0, 0.0, 0.0]])
    V = np.array([[0.0, 1.0, 0.0]])
    under = lg.voxel_shade(T, [1.0], [0.6], [0], V, scene, h)  # share 2*0.6*1/1.5 = 0.8
    assert under.opacity[0] == pytest.approx(0.8, rel=1e-14)
    over = lg.voxel_shade(T, [math.sqrt(3.0)], [0.99], [0], V, scene, h)  # share 2.29 > 1
    assert over.optical_depth[0] == pytest.approx(24 * math.log(2), rel=1e-12)
    assert over.opacity[0] == pytest.approx(1 - 2.0**-24, rel=1e-15)
    two = lg.voxel_shade(np.repeat(T, 2, 0), [math.sqrt(3.0)] * 2, [0.99] * 2, [0, 1], V, scene, h)
    assert np.isfinite(two.optical_depth[0]) and two.optical_depth[0] == pytest.approx(
        48 * math.log(2), rel=1e-12
    )


def test_million_tiny_segments_in_one_voxel() -> None:
    """10^6 segments of share ~1e-9: the optical depth stays exact where the naive
    float32 product of (1 - a_i) rounds every factor to 1 and the opacity to 0."""
    rng = np.random.default_rng(18)
    n = 1_000_000
    h = 1.0
    scene = Scene(materials=(Material(specular=(0.0, 0.0, 0.0)),))  # ambient + headlight
    T = _random_dirs(rng, n)
    lengths = rng.uniform(0.1, 1.7, n)
    radii = np.full(n, 1e-9)
    views = _random_dirs(rng, 2)
    out = lg.voxel_shade(T, lengths, radii, np.zeros(n, dtype=int), views, scene, h)
    for j, v in enumerate(views):
        a = 2 * radii * lengths * np.linalg.norm(v - (T @ v)[:, None] * T, axis=1) / (1.5 * h * h)
        # -log1p(-a) = a + a^2/2 + O(a^3): with a <= 2.3e-9 the cubic term is < 1e-20 of
        # tau; fsum makes the reference exact to rounding, so 1e-12 is summation noise.
        tau = math.fsum(a) + 0.5 * math.fsum(a * a)
        assert out.optical_depth[j] == pytest.approx(tau, rel=1e-12)
        assert out.opacity[j] == pytest.approx(-math.expm1(-tau), rel=1e-12)
        naive32 = 1 - np.prod((1 - a).astype(np.float32), dtype=np.float32)
        assert abs(naive32 - out.opacity[j]) > 0.5 * out.opacity[j]  # the naive form fails
        assert 5e-4 < out.opacity[j] < 2e-3
    assert np.all(np.isfinite(out.intensity)) and np.all(out.intensity > 0)


def test_area_weighted_diffuse_under_a_world_light_is_separable_and_its_odd_part_linear() -> None:
    """A * d of one segment under a world light L, against the reference: with a = V.(L x T)
    and b = V.L_p (L_p = L - (L.T) T), A d = (w/4)(|a| + (pi - atan2(|a|, b)) b), no
    |V_p| division; in the segment's frame (z = T, x along L_p) that is
    (w/4) |L_p| sin(theta) h(phi), h(phi) = |sin phi| + (pi - |phi|) cos phi, one fixed
    function: its SH coefficients there are sums of products of 1-D integrals, rotated per
    segment (the proposal for a sun path without view samples, docs/performance.md,
    "What is left")."""
    rng = np.random.default_rng(18)
    n = 20000
    T, V = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in rng.normal(size=(2, n, 3)))
    L = np.broadcast_to(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), (n, 3))
    r, length = rng.uniform(1e-3, 1.0, n), rng.uniform(1e-3, 1.0, n)
    w = 2 * r * length
    got = lg.projected_area(r, length, T, V) * lg.diffuse_average(T, V, L)
    lt, vt = np.sum(L * T, axis=1), np.sum(V * T, axis=1)
    lp = L - lt[:, None] * T
    a, b = np.sum(V * np.cross(L, T), axis=1), np.sum(V * lp, axis=1)
    scale_free = 0.25 * w * (np.abs(a) + (math.pi - np.arctan2(np.abs(a), b)) * b)
    lp_norm = np.linalg.norm(lp, axis=1)
    phi = np.arctan2(a, b)  # the azimuth of V about T, from L_p (a and b both carry |L_p|)
    sin_theta = np.sqrt(np.maximum(1.0 - vt * vt, 0.0))
    separable = 0.25 * w * lp_norm * sin_theta * (np.abs(np.sin(phi)) + (math.pi - np.abs(phi)) * np.cos(phi))
    # float64 sums of O(1) terms: a few ulp of the largest value (measured 4e-16, 4e-15)
    for form in (scale_free, separable):
        np.testing.assert_allclose(form, got, rtol=0, atol=1e-13 * np.max(got))
    assert np.max(got) > 0.1 and np.min(got) >= 0
    # its parts in V: odd (w pi / 8) V.L_p, of order 1 (what light.cl's AVR_EVEN_PART build
    # and light_odd_l1 compute), even (w/8)(2|a| + (pi - 2 alpha) b)
    flipped = lg.projected_area(r, length, T, -V) * lg.diffuse_average(T, -V, L)
    np.testing.assert_allclose((got - flipped) / 2, math.pi / 8 * w * b, rtol=0, atol=1e-13 * np.max(got))
    even = 0.125 * w * (2 * np.abs(a) + (math.pi - 2 * np.arctan2(np.abs(a), b)) * b)
    np.testing.assert_allclose((got + flipped) / 2, even, rtol=0, atol=1e-13 * np.max(got))
