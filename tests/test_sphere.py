"""The subdivided-octahedron view samples (avrcl.core.sphere)."""

from __future__ import annotations

import numpy as np
import pytest

from avrcl.core.sphere import hemisphere, octahedron_samples, spherical_triangle_area

KS = range(6)


@pytest.mark.parametrize("k", KS)
def test_counts_and_shapes(k: int) -> None:
    s = octahedron_samples(k)
    n = 8 * 4**k
    assert len(s) == n
    assert s.directions.shape == (n, 3)
    assert s.weights.shape == (n,)
    assert s.vertices.shape == (n, 3, 3)
    assert s.antipode.shape == (n,)
    assert s.subdivisions == k


@pytest.mark.parametrize("k", KS)
def test_areas_tile_the_sphere(k: int) -> None:
    s = octahedron_samples(k)
    assert np.all(s.weights > 0)
    # 8192 positive terms of size ~1e-3 summed in float64: rounding ~ n * eps * 4pi
    # ~ 1e-11 worst case, ~1e-14 in practice; 1e-12 is the brief's bound.
    assert abs(s.weights.sum() - 4 * np.pi) < 1e-12


@pytest.mark.parametrize("k", KS)
def test_geometry(k: int) -> None:
    s = octahedron_samples(k)
    # Unit vectors: normalisation leaves |v| - 1 within a few ulps.
    np.testing.assert_allclose(np.linalg.norm(s.vertices, axis=-1), 1.0, rtol=0, atol=4e-16)
    np.testing.assert_allclose(np.linalg.norm(s.directions, axis=-1), 1.0, rtol=0, atol=4e-16)
    a, b, c = s.vertices[:, 0], s.vertices[:, 1], s.vertices[:, 2]
    # Outward counter-clockwise corners, and each direction inside its own triangle
    # (positive with respect to all three edge planes).
    assert np.all(np.einsum("ij,ij->i", a, np.cross(b, c)) > 0)
    d = s.directions
    for p, q in ((a, b), (b, c), (c, a)):
        assert np.all(np.einsum("ij,ij->i", d, np.cross(p, q)) > 0)


def _girard_area(v: np.ndarray) -> np.ndarray:
    """Independent area: spherical excess from the three corner angles."""

    def angle(p, q, r):
        # angle at p between the great circles towards q and r
        tq = q - p * np.einsum("ij,ij->i", p, q)[:, None]
        tr = r - p * np.einsum("ij,ij->i", p, r)[:, None]
        cr = np.linalg.norm(np.cross(tq, tr), axis=1)
        return np.arctan2(cr, np.einsum("ij,ij->i", tq, tr))

    a, b, c = v[:, 0], v[:, 1], v[:, 2]
    return angle(a, b, c) + angle(b, c, a) + angle(c, a, b) - np.pi


@pytest.mark.parametrize("k", [0, 1, 3])
def test_area_against_girard(k: int) -> None:
    s = octahedron_samples(k)
    # Girard subtracts pi from a sum ~pi, losing ~eps*pi absolute: 1e-14 covers it.
    np.testing.assert_allclose(s.weights, _girard_area(s.vertices), rtol=0, atol=1e-14)


def test_area_of_tiny_triangle_is_accurate() -> None:
    # A right triangle of legs e on the unit sphere has area e^2/2 (1 + O(e^2)).
    e = 1e-6
    v = np.array([[[0, 0, 1.0], [e, 0, 1.0], [0, e, 1.0]]])
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    area = spherical_triangle_area(v)[0]
    # relative O(e^2) = 1e-12 from the curvature; the formula itself stays at ~eps.
    assert abs(area / (e * e / 2) - 1) < 1e-9


@pytest.mark.parametrize("k", KS)
def test_antipodal_symmetry_exact(k: int) -> None:
    s = octahedron_samples(k)
    ap = s.antipode
    n = len(s)
    assert np.array_equal(np.sort(ap), np.arange(n))  # a permutation
    assert np.array_equal(ap[ap], np.arange(n))  # an involution
    assert not np.any(ap == np.arange(n))  # without fixed points
    # Bit-exact: directions negate, weights equal, vertex sets negate.
    assert np.array_equal(s.directions[ap], -s.directions)
    assert np.array_equal(s.weights[ap], s.weights)
    assert np.array_equal(
        np.sort(s.vertices[ap].reshape(n, -1), axis=1), np.sort(-s.vertices.reshape(n, -1), axis=1)
    )
    # And the index is the one a search finds, not only what the construction says.
    if k <= 3:
        dots = s.directions @ s.directions.T
        assert np.array_equal(np.argmin(dots, axis=1), ap)


@pytest.mark.parametrize("k", KS)
def test_hemisphere(k: int) -> None:
    s = octahedron_samples(k)
    hs = hemisphere(s)
    assert len(hs) == len(s) // 2
    assert np.all(hs.directions[:, 2] > 0)
    covered = np.concatenate([hs.source, s.antipode[hs.source]])
    assert np.array_equal(np.sort(covered), np.arange(len(s)))
    assert np.array_equal(hs.weights, 2 * s.weights[hs.source])
    assert abs(hs.weights.sum() - 4 * np.pi) < 1e-12  # as for the full set
    # An even function integrates identically on both (pairwise-equal terms).
    f = lambda v: v[:, 0] ** 2 + 3 * v[:, 1] * v[:, 2]  # noqa: E731
    full = np.sum(f(s.directions) * s.weights)
    half = np.sum(f(hs.directions) * hs.weights)
    assert abs(full - half) < 1e-13 * abs(full)  # only summation order differs


def test_cached_and_readonly() -> None:
    s = octahedron_samples(5)
    assert octahedron_samples(5) is s
    assert hemisphere(s) is hemisphere(s)
    with pytest.raises(ValueError):
        s.weights[0] = 1.0


@pytest.mark.parametrize("k", [-1, 6])
def test_bad_k(k: int) -> None:
    with pytest.raises(ValueError):
        octahedron_samples(k)


def test_deterministic_first_face() -> None:
    s = octahedron_samples(0)
    np.testing.assert_array_equal(s.vertices[0], np.eye(3))
    np.testing.assert_allclose(s.directions[0], np.ones(3) / np.sqrt(3), rtol=0, atol=1e-16)
