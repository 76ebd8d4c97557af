"""Direct Funk-Hecke SH accumulation under headlights (avrcl.voxelize.funk_hecke)."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from scipy import integrate
from scipy.integrate import tanhsinh
from scipy.special import roots_jacobi

from avrcl.core import sh
from avrcl.core.errors import SceneError
from avrcl.core.scene import Light, Material, Scene
from avrcl.core.sphere import octahedron_samples
from avrcl.voxelize import funk_hecke as fh
from avrcl.voxelize import lighting


def unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def aligned_rule(T: np.ndarray, order: int, n_theta: int = 200) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sphere quadrature in a frame whose pole is T: Gauss-Legendre in theta, uniform phi.

    A zonal g(V.T) depends on theta alone, so the theta rule sees the smooth
    g(cos theta) sin theta (no sqrt endpoint), and n_phi > 2 * order makes the phi
    sum exact for every Y_lm. Returns directions (n, 3), weights (n,), t = V.T (n,).
    """
    x, w = np.polynomial.legendre.leggauss(n_theta)
    theta, wt = (x + 1) * np.pi / 2, w * np.pi / 2
    nphi = 2 * order + 5
    phi = 2 * np.pi * (np.arange(nphi) + 0.25) / nphi
    a = np.cross(T, [0.3, 0.5, 0.8])
    a /= np.linalg.norm(a)
    b = np.cross(T, a)
    TH, PH = np.meshgrid(theta, phi, indexing="ij")
    d = (
        np.cos(TH)[..., None] * T
        + (np.sin(TH) * np.cos(PH))[..., None] * a
        + (np.sin(TH) * np.sin(PH))[..., None] * b
    ).reshape(-1, 3)
    wts = (wt * np.sin(theta))[:, None] * np.full(nphi, 2 * np.pi / nphi)[None, :]
    return d, wts.ravel(), np.cos(TH).ravel()


COLOUR_SCENE = Scene(
    materials=(
        Material((0.1, 0.2, 0.3), (0.8, 0.5, 0.2), (0.5, 0.4, 0.3), 16.0),
        Material((0.05, 0.05, 0.1), (0.3, 0.9, 0.3), (0.2, 0.2, 0.2), 5.5),
        Material((0.0, 0.0, 0.0), (0.4, 0.4, 0.4), (0.7, 0.7, 0.7), 0.0),
    ),
    lights=(Light.ambient_light((0.2, 0.25, 0.2)), Light.headlight((0.9, 1.0, 0.8)), Light.headlight()),
)


def random_voxel(rng: np.random.Generator, n: int, n_mat: int = 3):
    T = rng.normal(size=(n, 3))
    lengths = rng.uniform(0.05, 1.0, n)
    radii = rng.uniform(0.005, 0.05, n)
    mats = rng.integers(0, n_mat, n)
    return T, lengths, radii, mats


# ------------------------------------------------------------------ moments


@pytest.mark.parametrize("lam", [0.5, 1.0, 1.5, 0.25, 2.75, 8.5, 17.0, 30.3])
def test_power_moments_against_gauss_jacobi(lam: float) -> None:
    L = 64
    x, w = roots_jacobi(60, lam, lam)  # exact for (1-t^2)^lam times degree <= 119
    ref = fh.legendre_table(x, L) @ w
    got = fh.power_moments(lam, L)
    # Gauss-Jacobi sums O(1) terms: absolute rounding ~ eps * M_0, a little worse
    # for large lam where scipy's Jacobi nodes and weights lose a few ulps.
    np.testing.assert_allclose(got, ref, rtol=0, atol=2e-14 * got[0])
    assert np.all(got[1::2] == 0)


@pytest.mark.parametrize("lam", [0, 1, 2, 3, 5])
def test_power_moments_exact_for_polynomials(lam: int) -> None:
    # Exact rational reference: expand (1-t^2)^lam P_l(t) with Fractions.
    L = 12

    def legendre_coeffs(l: int) -> list[Fraction]:  # noqa: E741
        p0, p1 = [Fraction(1)], [Fraction(0), Fraction(1)]
        if l == 0:
            return p0
        for n in range(1, l):
            nxt = [Fraction(0)] * (n + 2)
            for i, c in enumerate(p1):
                nxt[i + 1] += Fraction(2 * n + 1, n + 1) * c
            for i, c in enumerate(p0):
                nxt[i] -= Fraction(n, n + 1) * c
            p0, p1 = p1, nxt
        return p1

    weight = [Fraction(math.comb(lam, j) * (-1) ** j) for j in range(lam + 1)]  # in t^(2j)
    got = fh.power_moments(float(lam), L)
    for l in range(L + 1):  # noqa: E741
        p = legendre_coeffs(l)
        exact = sum(
            wj * c * Fraction(2, 2 * j + i + 1)
            for j, wj in enumerate(weight)
            for i, c in enumerate(p)
            if (2 * j + i) % 2 == 0
        )
        # The closed-form product is relatively accurate: a few ulps per factor.
        assert abs(got[l] - float(exact)) <= 1e-14 * abs(float(exact))  # zero stays zero
        if l > 2 * lam:
            assert got[l] == 0.0  # exactly, as a polynomial of degree 2 lam must give


@pytest.mark.parametrize("k", [0.0, 1.0, 2.0, 5.5, 16.0, 128.0])
def test_specular_integral(k: float) -> None:
    ref, _ = integrate.quad(lambda u: np.cos(u) ** (k + 1), -np.pi / 2, np.pi / 2, epsabs=0, epsrel=1e-13)
    # quad's own relative accuracy is ~1e-14 here (asked for 1e-13).
    assert abs(fh.specular_integral(k) - ref) < 1e-13 * ref
    assert fh.specular_integral(0.0) == pytest.approx(2.0, rel=1e-15)
    assert fh.specular_integral(1.0) == pytest.approx(np.pi / 2, rel=1e-15)


@pytest.mark.parametrize("p", [1, 2, 3, 7, 17, 40])
def test_zonal_legendre_nodes_suffice(p: int) -> None:
    L = 64
    g = lambda t: (1 - t * t) ** (p / 2)  # noqa: E731
    got = fh.zonal_legendre(g, L)
    # Default node count reaches the closed form to ~rounding of a 56-node sum.
    np.testing.assert_allclose(got, fh.power_moments(p / 2, L), rtol=0, atol=2e-15)
    np.testing.assert_allclose(
        got, fh.zonal_legendre(g, L, n_nodes=2 * fh.default_nodes(L)), rtol=0, atol=1e-14
    )


def test_zonal_legendre_odd_function() -> None:
    # t^3 = (3/5) P_1 + (2/5) P_3, so g_1 = (3/5)(2/3) and g_3 = (2/5)(2/7).
    got = fh.zonal_legendre(lambda t: t**3, 6, even=False)
    np.testing.assert_allclose(got, [0, 2 / 5, 0, 4 / 35, 0, 0, 0], rtol=0, atol=1e-15)


def test_funk_hecke_normalisation(rng: np.random.Generator) -> None:
    # Brute force: int g(V.T) Y_lm(V) dV against 2 pi g_l Y_lm(T), g neither even nor odd.
    L = 12
    g = lambda t: np.exp(1.3 * t) + t**3  # noqa: E731
    gl = fh.zonal_legendre(g, L, even=False)
    ls, _ = sh.sh_lm(sh.n_coeffs(L))
    for T in unit(rng, 3):
        d, w, t = aligned_rule(T, L, n_theta=40)
        brute = sh.project(g(t), sh.real_sh(d, L), w)
        fhc = 2 * np.pi * gl[ls] * sh.real_sh(T[None], L)[0]
        # Both exact rules for an entire integrand; rounding only.
        np.testing.assert_allclose(brute, fhc, rtol=0, atol=1e-13)


# ------------------------------------------------------------------ optical depth


@pytest.mark.parametrize("a", [1e-6, 0.03, 0.3, 0.6, 0.85, 0.89, 0.9, 0.97, 0.999, 1 - 1e-7])
def test_tau_legendre(a: float) -> None:
    L = 40
    got = fh.tau_legendre(a, L)[0]
    # Reference: tanh-sinh per l on [0, pi/2]; its nodes crowd the end theta = pi/2
    # where the integrand peaks (nearly singular as a -> 1). a stays below the clamp.
    assert a < lighting.MAX_SEGMENT_COVERAGE
    for l in (0, 2, 10, 40):  # noqa: E741

        def f(th, l=l):  # noqa: E741
            return 2 * np.sin(th) * fh.legendre_table(np.cos(th), l)[l] * -np.log1p(-a * np.sin(th))

        ref = tanhsinh(f, 0.0, np.pi / 2, rtol=1e-14, atol=1e-16 * got[0]).integral
        # Series truncation <= 1e-12 g_0 by construction; tanh-sinh adds ~1e-14 g_0.
        assert abs(got[l] - ref) <= 2e-12 * got[0], (l, got[l], ref)
    assert np.all(got[1::2] == 0)


def test_tau_series_terms() -> None:
    n = fh.tau_series_terms(np.array([1e-6, 0.1, 0.5, 0.9]))
    assert list(n[:3]) == sorted(n[:3]) and n[0] <= 3
    assert n[3] == fh.SERIES_MAX_TERMS + 1  # too long: quadrature


@pytest.mark.parametrize("a", [1 - 1e-9, 1.0, 1.2, 3.0])
def test_tau_clamped_like_lighting(a: float) -> None:
    # Above full coverage the sampled path clamps A/(1.5h^2) at MAX_SEGMENT_COVERAGE.
    c = lighting.MAX_SEGMENT_COVERAGE
    got = fh.tau_legendre(a, 10)[0]
    brk = math.asin(min(c / a, 1.0))
    for l in (0, 4, 10):  # noqa: E741

        def f(th, l=l):  # noqa: E741
            return (
                2
                * np.sin(th)
                * fh.legendre_table(np.cos(th), l)[l]
                * -np.log1p(-np.minimum(a * np.sin(th), c))
            )

        ref = sum(
            tanhsinh(f, lo, hi, rtol=1e-14, atol=1e-16 * got[0]).integral
            for lo, hi in ((0, brk), (brk, np.pi / 2))
        )
        # tanh-sinh on both sides of the kink is good to ~1e-13 relative here.
        assert abs(got[l] - ref) <= 1e-11 * got[0], (l, got[l], ref)
    with pytest.raises(ValueError):
        fh.tau_legendre(-0.1, 4)


# ------------------------------------------------------------------ lighting


def test_headlight_terms_against_eq4(rng: np.random.Generator) -> None:
    # Quadrature of Eq. 4 with Eq. 8-10, L = V (so H = V), over theta in [-pi/2, pi/2].
    terms = fh.headlight_terms(COLOUR_SCENE)
    x, w = np.polynomial.legendre.leggauss(120)
    theta, wt = x * np.pi / 2, w * np.pi / 2
    Ts, Vs = unit(rng, 20), unit(rng, 20)
    mats = rng.integers(0, 3, 20)
    am = np.array([0.2, 0.25, 0.2])
    dl = np.array([0.9, 1.0, 0.8]) + 1.0
    for T, V, mi in zip(Ts, Vs, mats, strict=True):
        m = COLOUR_SCENE.materials[mi]
        Vp = V - (V @ T) * T
        N = Vp / np.linalg.norm(Vp)
        B = np.cross(T, N)
        n = np.cos(theta)[:, None] * N + np.sin(theta)[:, None] * B
        ln = np.maximum(n @ V, 0.0)  # L = V
        F = (
            np.asarray(m.ambient) * am
            + np.outer(ln, np.asarray(m.diffuse) * dl)
            + np.outer(ln**m.shininess, np.asarray(m.specular) * dl)
        )
        ref = 0.5 * (wt * np.cos(theta)) @ F
        s = np.linalg.norm(Vp)
        got = fh.headlight_intensity(np.array([s]), terms, np.array([mi]))[:, 0]
        # On the visible half L.n = s cos(theta) >= 0, so max() never cuts and the
        # integrand is smooth (cos^6.5 at worst at the ends): measured 1e-15 at 100 nodes.
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=0)


def test_voxel_functions_match_lighting_reference(rng: np.random.Generator) -> None:
    T, lengths, radii, mats = random_voxel(rng, 23)
    V = unit(rng, 41)
    h = 0.9
    ours = fh.headlight_voxel_functions(V, T, lengths, radii, mats, COLOUR_SCENE, h)
    ref = lighting.voxel_shade(T, lengths, radii, mats, V, COLOUR_SCENE, h)
    # Both evaluate the same closed forms in float64; the lighting reference goes
    # through Eq. 11 and 17 in general form, so agreement is to ~1e-14 relative.
    np.testing.assert_allclose(ours.area, ref.area, rtol=1e-12)
    np.testing.assert_allclose(ours.colour_area, (ref.intensity * ref.area[:, None]).T, rtol=1e-12)
    np.testing.assert_allclose(ours.optical_depth, ref.optical_depth, rtol=1e-12)


# ------------------------------------------------------------------ one voxel


def test_single_segment_against_brute_force(rng: np.random.Generator) -> None:
    L = 16
    h = 0.7
    T = unit(rng, 1)[0]
    args = (T[None] * 2.5, [0.6], [0.04], [1])
    got = fh.funk_hecke_voxel(*args, COLOUR_SCENE, h, L)
    d, w, _ = aligned_rule(T, L, n_theta=120)
    f = fh.headlight_voxel_functions(d, *args, COLOUR_SCENE, h)
    B = sh.real_sh(d, L)
    # In T's frame the integrands are smooth in theta, so 120 Gauss nodes are exact
    # to rounding, except s^(k+1) with k = 5.5 (endpoint theta^6.5): ~1e-13.
    for name in ("area", "colour_area", "optical_depth"):
        ref = sh.project(getattr(f, name), B, w)
        np.testing.assert_allclose(getattr(got, name), ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def test_voxel_is_sum_of_segments_and_layouts(rng: np.random.Generator) -> None:
    L = 10
    T, lengths, radii, mats = random_voxel(rng, 11)
    full = fh.funk_hecke_voxel(T, lengths, radii, mats, COLOUR_SCENE, 1.0, L)
    parts = [
        fh.funk_hecke_voxel(
            T[i : i + 1], lengths[i : i + 1], radii[i : i + 1], mats[i : i + 1], COLOUR_SCENE, 1.0, L
        )
        for i in range(11)
    ]
    # Linearity; sums of 11 terms in another order: rounding only.
    np.testing.assert_allclose(full.area, sum(p.area for p in parts), rtol=0, atol=1e-15)
    np.testing.assert_allclose(full.colour_area, sum(p.colour_area for p in parts), rtol=0, atol=1e-15)
    even = fh.funk_hecke_voxel(T, lengths, radii, mats, COLOUR_SCENE, 1.0, L, even=True)
    cols = sh.even_indices(L)
    assert np.array_equal(even.area, full.area[cols])
    assert np.array_equal(even.colour_area, full.colour_area[:, cols])
    odd = np.setdiff1d(np.arange(sh.n_coeffs(L)), cols)
    assert np.all(full.area[odd] == 0) and np.all(full.optical_depth[odd] == 0)
    # The tangent's sign does not matter (even orders), bit for bit.
    flipped = fh.funk_hecke_voxel(-T, lengths, radii, mats, COLOUR_SCENE, 1.0, L)
    assert np.array_equal(flipped.colour_area, full.colour_area)
    assert full.colour_area.shape == (3, sh.n_coeffs(L))


def test_edge_cases(rng: np.random.Generator) -> None:
    grey = Scene()
    empty = fh.funk_hecke_voxel(np.zeros((0, 3)), [], [], [], grey, 1.0, 4)
    assert empty.colour_area.shape == (1, 25) and not empty.area.any()
    # Zero-length segments (with zero tangents) contribute nothing.
    T, lengths, radii, mats = random_voxel(rng, 5, 1)
    base = fh.funk_hecke_voxel(T, lengths, radii, mats, grey, 1.0, 4)
    more = fh.funk_hecke_voxel(
        np.vstack([T, np.zeros((2, 3))]),
        np.r_[lengths, 0, 0],
        np.r_[radii, 0.1, 0.1],
        np.r_[mats, 0, 0],
        grey,
        1.0,
        4,
    )
    assert np.array_equal(base.area, more.area)
    # Ambient only: colour*area is the ambient colour times the area series.
    amb = Scene(
        materials=(Material((0.3, 0.3, 0.3), (0, 0, 0), (0, 0, 0)),),
        lights=(Light.ambient_light((0.5, 0.5, 0.5)),),
    )
    a = fh.funk_hecke_voxel(T, lengths, radii, mats, amb, 1.0, 6)
    np.testing.assert_allclose(a.colour_area[0], 0.15 * a.area, rtol=1e-15, atol=1e-18)
    sun = Scene(lights=(Light.sun((0, 0, 1)),))
    with pytest.raises(SceneError):
        fh.funk_hecke_voxel(T, lengths, radii, mats, sun, 1.0, 4)
    with pytest.raises(ValueError):
        fh.funk_hecke_voxel(T, lengths, radii, mats + 5, grey, 1.0, 4)


@pytest.mark.parametrize("L", [4, 8, 16])
def test_against_sampled_path(rng: np.random.Generator, L: int) -> None:
    # The sampled path: the same functions at the k = 5 octahedron, projected (Eq. 24).
    T, lengths, radii, mats = random_voxel(rng, 37)
    h = 1.0
    s = octahedron_samples(5)
    got = fh.funk_hecke_voxel(T, lengths, radii, mats, COLOUR_SCENE, h, L)
    samp = fh.headlight_voxel_functions(s.directions, T, lengths, radii, mats, COLOUR_SCENE, h)
    B = sh.real_sh(s.directions, L)
    Vr = unit(rng, 3000)
    Br = sh.real_sh(Vr, L)
    exact = fh.headlight_voxel_functions(Vr, T, lengths, radii, mats, COLOUR_SCENE, h)
    for name in ("area", "colour_area", "optical_depth"):
        c_fh = getattr(got, name)
        c_s = sh.project(getattr(samp, name), B, s.weights)
        # Coefficients differ by the centroid rule's quadrature error (measured
        # 1.5e-4, 7.7e-4, 9.6e-4 of max |C| for L = 4, 8, 16).
        assert np.abs(c_s - c_fh).max() <= 2e-3 * np.abs(c_fh).max()
        # Against the exact functions, Funk-Hecke has only truncation error and so
        # is at least as accurate; from L = 8 on clearly so (documented table).
        e = getattr(exact, name)
        err_fh = np.sqrt(np.mean((sh.evaluate(c_fh, Br) - e) ** 2))
        err_s = np.sqrt(np.mean((sh.evaluate(c_s, Br) - e) ** 2))
        assert err_fh <= err_s * (1.0 + 1e-3 if L == 4 else 0.8)
