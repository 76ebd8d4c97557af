"""Real spherical harmonics, projection, least squares and truncation (avrcl.core.sh)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import sph_harm_y

from avrcl.core import sh
from avrcl.core.sphere import hemisphere, octahedron_samples


def unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


AXES = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=float)


def product_rule(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre in z times uniform phi: exact for products of SH up to ``order``.

    After the phi sum (exact for trigonometric degree < n_phi), Y_lm Y_l'm' leaves a
    polynomial of degree <= 2 * order in z, which order + 1 Gauss nodes integrate exactly.
    """
    z, wz = np.polynomial.legendre.leggauss(order + 1)
    nphi = 2 * order + 3
    phi = 2 * np.pi * (np.arange(nphi) + 0.37) / nphi  # offset: no node on an axis plane
    Z, P = np.meshgrid(z, phi, indexing="ij")
    s = np.sqrt(1 - Z**2)
    d = np.stack([s * np.cos(P), s * np.sin(P), Z], axis=-1).reshape(-1, 3)
    w = (wz[:, None] * np.full(nphi, 2 * np.pi / nphi)[None, :]).ravel()
    return d, w


def scipy_real_sh(d: np.ndarray, order: int) -> np.ndarray:
    """The convention of avrcl.core.sh built from scipy's complex SH (Condon-Shortley included)."""
    # arctan2 keeps theta accurate next to the poles, where arccos(z) rounds to 0.
    theta = np.arctan2(np.hypot(d[:, 0], d[:, 1]), d[:, 2])
    phi = np.arctan2(d[:, 1], d[:, 0])
    ls, ms = sh.sh_lm(sh.n_coeffs(order))
    out = np.empty((len(d), len(ls)))
    for i, (l, m) in enumerate(zip(ls, ms, strict=True)):  # noqa: E741
        c = sph_harm_y(l, abs(m), theta, phi)
        out[:, i] = np.sqrt(2) * c.real if m > 0 else (c.real if m == 0 else np.sqrt(2) * c.imag)
    return out


def paper_real_sh(d: np.ndarray, order: int) -> np.ndarray:
    """Eq. 18-23 literally: unnormalised recurrence, N_lm with factorials, m=0 over sqrt 2."""
    x = d[:, 2]
    phi = np.arctan2(d[:, 1], d[:, 0])
    P = {(0, 0): np.ones_like(x)}
    for m in range(1, order + 1):
        P[m, m] = (1 - 2 * m) * np.sqrt(1 - x * x) * P[m - 1, m - 1]  # Eq. 21
    for m in range(order):
        P[m + 1, m] = x * (2 * m + 1) * P[m, m]  # Eq. 22
    for m in range(order + 1):
        for l in range(m + 2, order + 1):  # noqa: E741
            P[l, m] = x * (2 * l - 1) / (l - m) * P[l - 1, m] - (l + m - 1) / (l - m) * P[l - 2, m]  # Eq. 23
    out = np.empty((len(d), sh.n_coeffs(order)))
    for l in range(order + 1):  # noqa: E741
        for m in range(-l, l + 1):
            am = abs(m)
            N = math.sqrt((2 * l + 1) / (2 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
            if m > 0:
                y = N * P[l, am] * np.cos(am * phi)
            elif m == 0:
                y = N * P[l, 0] / math.sqrt(2)
            else:
                y = N * P[l, am] * np.sin(am * phi)
            out[:, sh.sh_index(l, m)] = y
    return out


# ------------------------------------------------------------------ indexing


def test_index_round_trip() -> None:
    ls, ms = sh.sh_lm(sh.n_coeffs(64))
    for i in range(len(ls)):
        assert sh.sh_index(int(ls[i]), int(ms[i])) == i
    assert sh.sh_index(0, 0) == 0 and sh.sh_index(1, -1) == 1 and sh.sh_index(2, 2) == 8
    assert sh.order_of(81) == 8
    with pytest.raises(ValueError):
        sh.order_of(80)
    with pytest.raises(ValueError):
        sh.sh_index(2, 3)


def test_even_indices() -> None:
    idx = sh.even_indices(6)
    ls, _ = sh.sh_lm(sh.n_coeffs(6))
    assert np.array_equal(idx, np.flatnonzero(ls % 2 == 0))
    assert sh.n_coeffs_even(6) == 1 + 5 + 9 + 13
    assert sh.n_coeffs_even(0) == 1


# ------------------------------------------------------------------ values


def test_matches_scipy_to_order_40(rng: np.random.Generator) -> None:
    d = np.vstack([unit(rng, 301), AXES, [[1e-9, 0, 1], [0, -1e-12, -1]]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ours = sh.real_sh(d, 40)
    ref = scipy_real_sh(d, 40)
    # Values reach |Y| ~ 2.5 at l = 40; both sides use stable recurrences whose
    # rounding grows ~linearly in l (measured max 1.2e-13), so 1e-12 absolute is
    # "1e-12 relative" at the scale of the functions, with a 8x margin.
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_follows_the_paper_equations(rng: np.random.Generator) -> None:
    # The literal Eq. 18-23 (unnormalised P_lm, factorial N_lm) is fine at low order;
    # agreement pins down the paper's sign (Condon-Shortley) and m = 0 convention.
    d = np.vstack([unit(rng, 97), AXES])
    # Relative rounding of the unnormalised recurrence at l <= 12 is ~1e-14.
    np.testing.assert_allclose(sh.real_sh(d, 12), paper_real_sh(d, 12), rtol=0, atol=1e-12)


def test_orthonormal_under_exact_rule() -> None:
    L = 40
    d, w = product_rule(L)
    B = sh.real_sh(d, L)
    G = (B * w[:, None]).T @ B
    # Exact rule: only rounding of ~3500-term sums of O(1) products, ~1e-14.
    np.testing.assert_allclose(G, np.eye(len(G)), rtol=0, atol=1e-12)


def test_octahedron_orthonormality_improves_with_k() -> None:
    # The centroid rule is only second-order accurate: each subdivision shrinks the
    # Gram matrix error roughly fourfold (documented in docs/model.md).
    errs = [sh.orthonormality_error(k, 4) for k in range(1, 6)]
    assert all(b < a / 3 for a, b in zip(errs, errs[1:], strict=False))
    assert errs[-1] < 1e-3  # measured 7.6e-4


def test_poles_axes_and_parity(rng: np.random.Generator) -> None:
    L = 40
    Y = sh.real_sh(AXES, L)
    assert np.all(np.isfinite(Y))
    ls, ms = sh.sh_lm(sh.n_coeffs(L))
    # At +z only m = 0 survives, Y_l0 = sqrt((2l+1)/(4pi)); at -z times (-1)^l.
    zonal = np.sqrt((2 * ls + 1) / (4 * np.pi))
    np.testing.assert_allclose(Y[0], np.where(ms == 0, zonal, 0.0), rtol=1e-13, atol=0)
    np.testing.assert_allclose(Y[1], np.where(ms == 0, zonal * (-1.0) ** ls, 0.0), rtol=1e-13, atol=0)
    d = unit(rng, 50)
    # Negation commutes with IEEE rounding, so parity holds bit for bit.
    assert np.array_equal(sh.real_sh(-d, L), sh.real_sh(d, L) * (-1.0) ** ls)


def test_order_zero_and_scale_invariance(rng: np.random.Generator) -> None:
    d = unit(rng, 7)
    np.testing.assert_allclose(sh.real_sh(d, 0), np.full((7, 1), 0.5 / np.sqrt(np.pi)), rtol=1e-15)
    # Inputs are normalised: scaling by 3.5 changes only rounding.
    np.testing.assert_allclose(sh.real_sh(3.5 * d, 9), sh.real_sh(d, 9), rtol=0, atol=1e-14)
    assert sh.real_sh(np.zeros((0, 3)), 3).shape == (0, 16)
    with pytest.raises(ValueError):
        sh.real_sh(np.zeros((1, 3)), 3)
    with pytest.raises(ValueError):
        sh.real_sh(d, 65)


def test_even_basis(rng: np.random.Generator) -> None:
    d = unit(rng, 33)
    assert np.array_equal(sh.real_sh_even(d, 10), sh.real_sh(d, 10)[:, sh.even_indices(10)])


# ------------------------------------------------------------------ fitting


def test_project_exact_with_exact_rule(rng: np.random.Generator) -> None:
    L = 12
    d, w = product_rule(L)
    c = rng.normal(size=(3, sh.n_coeffs(L)))
    B = sh.real_sh(d, L)
    f = sh.evaluate(c, B)
    # Exact rule: the round trip loses only rounding.
    np.testing.assert_allclose(sh.project(f, B, w), c, rtol=0, atol=1e-12)


@pytest.mark.parametrize("k,L", [(3, 8), (4, 12), (5, 20)])
def test_band_limited_round_trip_on_octahedron(rng: np.random.Generator, k: int, L: int) -> None:
    s = octahedron_samples(k)
    B = sh.real_sh(s.directions, L)
    c = rng.normal(size=(2, sh.n_coeffs(L)))
    f = sh.evaluate(c, B)
    # Least squares is exact once the samples determine the basis (full rank):
    # only rounding, amplified by the condition number (< 10 here).
    np.testing.assert_allclose(sh.lstsq_fit(f, B, s.weights), c, rtol=0, atol=1e-10)
    # Projection carries the centroid rule's quadrature error: bounded by the Gram
    # matrix error times the coefficient norm.
    err = np.abs(sh.project(f, B, s.weights) - c).max()
    bound = sh.orthonormality_error(k, L) * np.abs(c).sum(axis=1).max()
    assert err <= bound


def test_fit_matrix_cached_and_even(rng: np.random.Generator) -> None:
    m = sh.fit_matrix(3, 6, "project")
    assert sh.fit_matrix(3, 6, "project") is m
    assert not m.flags.writeable
    s = octahedron_samples(3)
    hs = hemisphere(s)
    even_f = lambda v: np.exp(v[:, 0] ** 2 - v[:, 1] * v[:, 2])  # noqa: E731
    full = even_f(s.directions) @ sh.fit_matrix(3, 6, "project")
    half = even_f(hs.directions) @ sh.fit_matrix(3, 6, "project", even=True)
    # Antipodal pairs contribute equal terms: the two agree up to summation order,
    # and odd orders cancel pairwise to rounding.
    np.testing.assert_allclose(half, full[sh.even_indices(6)], rtol=0, atol=1e-14)
    odd = np.setdiff1d(np.arange(49), sh.even_indices(6))
    np.testing.assert_allclose(full[odd], 0.0, rtol=0, atol=1e-14)
    full_l = even_f(s.directions) @ sh.fit_matrix(3, 6, "lstsq")
    half_l = even_f(hs.directions) @ sh.fit_matrix(3, 6, "lstsq", even=True)
    # Even and odd columns are exactly orthogonal under the symmetric rule, so the
    # even-only least squares is the same problem: agreement to pinv rounding.
    np.testing.assert_allclose(half_l, full_l[sh.even_indices(6)], rtol=0, atol=1e-11)
    with pytest.raises(ValueError):
        sh.fit_matrix(3, 6, "magic")


def test_lstsq_underdetermined_is_min_norm() -> None:
    s = octahedron_samples(0)  # 8 samples, 81 coefficients
    B = sh.real_sh(s.directions, 8)
    f = np.arange(8.0)
    c = sh.lstsq_fit(f, B, s.weights)
    assert c.shape == (81,)
    # Interpolates the samples (rank 8), to pinv rounding.
    np.testing.assert_allclose(B @ c, f, rtol=0, atol=1e-10)


def test_shapes_and_errors() -> None:
    s = octahedron_samples(1)
    B = sh.real_sh(s.directions, 3)
    v = np.ones((2, 5, len(s)))
    assert sh.project(v, B, s.weights).shape == (2, 5, 16)
    assert sh.evaluate(np.ones((4, 16)), B).shape == (4, len(s))
    with pytest.raises(ValueError):
        sh.project(np.ones(7), B, s.weights)


# ------------------------------------------------------------------ truncation


def truncate_loop(c: np.ndarray, tol: float, cap: int | None) -> np.ndarray:
    """Row by row reference: drop smallest while the dropped energy fits the budget."""
    out = np.zeros(c.shape, dtype=bool)
    nc = c.shape[1]
    for i, row in enumerate(c):
        e = row * row
        order = np.argsort(e, kind="stable")
        budget = tol * np.cumsum(e[order])[-1] * (1 - 4 * nc * np.finfo(float).eps) if nc else 0
        dropped, n_drop = 0.0, 0
        for j in order:
            if dropped + e[j] <= budget:
                dropped += e[j]
                n_drop += 1
            else:
                break
        if cap is not None:
            n_drop = max(n_drop, nc - cap)
        out[i, order[n_drop:]] = True
    return out


@pytest.mark.parametrize("rows", [0, 1, 3, 27, 37])
@pytest.mark.parametrize("nc", [1, 4, 25, 81])
@pytest.mark.parametrize("tol,cap", [(0.0, None), (1e-3, None), (0.2, None), (1e-3, 5), (0.5, 1)])
def test_truncate_matches_loop(rng: np.random.Generator, rows: int, nc: int, tol: float, cap) -> None:
    c = rng.normal(size=(rows, nc)) * np.exp(-0.3 * np.arange(nc))
    if rows > 2:
        c[1] = 0.0  # a zero row keeps nothing
        c[2, : nc // 2] = 0.5  # ties
    mask = sh.truncate(c, tol, cap)
    assert np.array_equal(mask, truncate_loop(c, tol, cap))
    if rows > 2:
        assert not mask[1].any()


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 60),
    st.floats(0.0, 0.99),
    st.integers(0, 2**32 - 1),
    st.floats(1e-100, 1e100),
)
def test_truncation_energy_bound(nc: int, tol: float, seed: int, scale: float) -> None:
    c = np.random.default_rng(seed).standard_cauchy(size=(5, nc)) * scale
    c[np.abs(c) > 1e50 * scale] = 0  # keep the energies (and their sums) finite
    mask = sh.truncate(c, tol)
    e = c * c
    dropped = np.where(mask, 0.0, e)
    for row_e, row_d, row_m in zip(e, dropped, mask, strict=True):
        # The bound, summed in whatever order numpy chooses, with no slack.
        assert row_d.sum() <= tol * row_e.sum()
        # Minimality: the smallest kept coefficient would have broken the budget.
        if row_m.any() and row_e.sum() > 0:
            assert row_d.sum() + row_e[row_m].min() > tol * row_e.sum() * (1 - 1e-12)


def test_truncate_cap_keeps_largest(rng: np.random.Generator) -> None:
    c = rng.normal(size=(4, 30))
    mask = sh.truncate(c, 0.0, max_coeffs=3)
    assert np.all(mask.sum(axis=1) == 3)
    top = np.argsort(-np.abs(c), axis=1)[:, :3]
    assert np.array_equal(np.sort(np.flatnonzero(mask[0])), np.sort(top[0]))
    with pytest.raises(ValueError):
        sh.truncate(c, 1.0)


def test_compress_round_trip(rng: np.random.Generator) -> None:
    c = rng.normal(size=(2, 3, 16))
    mask = sh.truncate(c, 0.1)
    off, idx, val = sh.compress(c, mask)
    assert off[-1] == mask.sum() and len(idx) == len(val) == mask.sum()
    dense = sh.expand(off, idx, val, 16)
    assert np.array_equal(dense, np.where(mask, c, 0.0).reshape(6, 16))


@pytest.mark.parametrize("order", [0, 1, 4, 7])
@pytest.mark.parametrize("tol,cap", [(0.0, None), (1e-3, None), (0.3, None), (1e-3, 4), (0.5, 1), (0.0, 0)])
def test_truncate_on_even_columns_gives_the_full_mask(rng: np.random.Generator, order: int, tol: float, cap) -> None:
    nc = sh.n_coeffs(order)
    even = sh.even_indices(order)
    c = np.zeros((41, 3, nc))
    c[..., even] = rng.normal(size=(41, 3, len(even))) * np.exp(-0.2 * np.arange(len(even)))
    c[0] = 0.0  # zero rows keep nothing
    c[1, :, even[: len(even) // 2]] = 0.25  # ties among kept candidates
    c[2, :, even[-1:]] = 0.0  # an even coefficient that is exactly zero
    c[3] *= 1e-300  # tiny energies: products near underflow
    full = sh.truncate(c, tol, cap)
    assert np.array_equal(sh.truncate(c, tol, cap, columns=even), full)
    assert not full[0].any()
    if len(even) < nc:
        c[5, 1, np.setdiff1d(np.arange(nc), even)[-1]] = 1e-30  # a non-zero odd one: refused, not dropped
        with pytest.raises(ValueError, match="outside"):
            sh.truncate(c, tol, cap, columns=even)


def test_truncate_block_uses_even_columns_where_the_scene_allows(rng: np.random.Generator) -> None:
    from avrcl.core.scene import Light, Scene, SHSettings, features
    from avrcl.voxelize.block import truncate_block

    order = 5
    nc = sh.n_coeffs(order)
    even = sh.even_indices(order)
    head = Scene(sh=SHSettings(order=order))  # the default headlight
    sun = Scene(lights=(Light("directional", direction=(0.3, 0.4, 0.866), frame="world"),), sh=SHSettings(order=order))
    assert features(head).colour_even and not features(sun).colour_even
    for scene, nch, odd_rows in ((head, 3, ()), (sun, 5, (1, 2, 3))):
        c = np.zeros((30, nch, nc))
        c[..., even] = rng.normal(size=(30, nch, len(even)))
        for r in odd_rows:  # colour is not even under a sun
            c[:, r] = rng.normal(size=(30, nc))
        assert np.array_equal(truncate_block(c, scene), sh.truncate(c, scene.sh.tolerance, scene.sh.max_coeffs))


def truncate_sorted_reference(c: np.ndarray, tol: float, cap: int | None) -> np.ndarray:
    """The earlier vectorised truncation (np.cumsum, every tie compared and counted)."""
    nc = c.shape[1]
    e = c * c
    es = np.sort(e, axis=1)
    cum = np.cumsum(es, axis=1)
    budget = tol * cum[:, -1:] * (1.0 - 4.0 * nc * np.finfo(np.float64).eps)
    n_drop = np.sum(cum <= budget, axis=1)
    if cap is not None:
        n_drop = np.maximum(n_drop, nc - cap)
    rows = np.arange(len(e))
    thr = np.where(n_drop > 0, es[rows, np.maximum(n_drop - 1, 0)], -np.inf)[:, None]
    mask = e > thr
    tied = e == thr
    drop_tied = n_drop - np.sum(e < thr, axis=1)
    partial = np.flatnonzero(np.sum(tied, axis=1) > drop_tied)
    t = tied[partial]
    mask[partial] |= t & (np.cumsum(t, axis=1) > drop_tied[partial, None])
    return mask


@pytest.mark.parametrize("nc", [1, 2, 7, 28, 49])
@pytest.mark.parametrize("tol,cap", [(0.0, None), (1e-3, None), (0.3, None), (1e-3, 3), (0.5, 0), (0.2, 100)])
def test_truncate_rows_counts_is_the_reference_mask_and_its_counts(rng: np.random.Generator, nc: int, tol: float,
                                                                   cap) -> None:
    c = rng.normal(size=(300, nc)) * np.exp(-0.3 * np.arange(nc))
    c[:60] = rng.choice([0.0, 0.5, -0.5, 1.0, 2.0], size=(60, nc))  # ties everywhere, at every threshold
    c[60] = 0.0
    c[61] *= 1e-160  # energies underflowing to zero
    c[62, 0] = np.nan
    c[63, -1] = np.inf
    c[64, 0], c[64, -1] = np.inf, np.nan
    with np.errstate(invalid="ignore", over="ignore", under="ignore"):
        mask, counts = sh.truncate_rows_counts(c, tol, cap, nc)
        assert np.array_equal(mask, truncate_sorted_reference(c, tol, cap))
    assert np.array_equal(counts, mask.sum(axis=1))
