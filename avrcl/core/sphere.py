"""View-direction samples on the unit sphere: the subdivided octahedron of Section 5.

The octahedron's six vertices lie on the axes; each of its 8 faces is split ``k``
times into four by edge midpoints pushed back onto the unit sphere, giving
``8 * 4**k`` spherical triangles. Each triangle gives one sample: its direction is
the normalised centroid of its three vertices and its weight is its exact
spherical area (steradians), so the weights sum to ``4 pi``.

The set is antipodally symmetric by construction: the lower four faces are the
exact negations of the upper four, subdivided in the same order, so sample
``i + n/2`` is sample ``i`` negated bit for bit. Functions even in ``V`` (colour
and opacity under headlights) need only :func:`hemisphere`, one sample of each
pair with doubled weight.

All directions are in the world frame; they are the view vector ``V`` pointing
from the voxel towards the eye.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

MAX_SUBDIVISIONS = 5

# Upper faces, counter-clockwise seen from outside (a . (b x c) > 0).
_PX, _PY, _PZ = np.eye(3)
_UPPER_FACES = np.array(
    [
        [_PX, _PY, _PZ],
        [_PY, -_PX, _PZ],
        [-_PX, -_PY, _PZ],
        [-_PY, _PX, _PZ],
    ]
)


@dataclass(frozen=True, eq=False)
class SphereSamples:
    """Quadrature on the whole unit sphere (arrays are read-only, float64).

    ``directions`` (n, 3): unit sample directions (normalised triangle centroids).
    ``weights`` (n,): exact spherical triangle areas in steradians, summing to 4 pi.
    ``vertices`` (n, 3, 3): the triangle corners, outward counter-clockwise.
    ``antipode`` (n,): index of the sample whose direction is ``-directions[i]``.
    ``subdivisions``: k.
    """

    directions: np.ndarray
    weights: np.ndarray
    vertices: np.ndarray
    antipode: np.ndarray
    subdivisions: int

    def __len__(self) -> int:
        return len(self.weights)


@dataclass(frozen=True, eq=False)
class HemisphereSamples:
    """One sample of each antipodal pair, weights doubled (for functions even in V).

    ``source`` (n/2,) is the index of each sample in the full :class:`SphereSamples`.
    The doubled weights sum to 4 pi, so ``sum(f * w)`` is the whole-sphere integral
    of an even ``f``.
    """

    directions: np.ndarray
    weights: np.ndarray
    vertices: np.ndarray
    source: np.ndarray
    subdivisions: int

    def __len__(self) -> int:
        return len(self.weights)


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _subdivide(tri: np.ndarray) -> np.ndarray:
    """Split each triangle (m, 3, 3) into four, children of a parent kept together."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    # a + b == b + a exactly in IEEE arithmetic, so neighbouring triangles share
    # bit-identical midpoints and the areas tile the sphere without gaps.
    ab, bc, ca = _normalize(a + b), _normalize(b + c), _normalize(c + a)
    children = np.stack(
        [
            np.stack([a, ab, ca], axis=1),
            np.stack([ab, b, bc], axis=1),
            np.stack([ca, bc, c], axis=1),
            np.stack([ab, bc, ca], axis=1),
        ],
        axis=1,
    )
    return children.reshape(-1, 3, 3)


def spherical_triangle_area(vertices: np.ndarray) -> np.ndarray:
    """Exact area (steradians) of spherical triangles with unit corners (..., 3, 3).

    Van Oosterom and Strackee (1983): tan(E/2) = |a.(b x c)| / (1 + a.b + b.c + c.a);
    atan2 keeps it accurate for tiny triangles and correct when the denominator is
    not positive (triangles larger than a hemisphere's quarter).
    """
    a, b, c = vertices[..., 0, :], vertices[..., 1, :], vertices[..., 2, :]
    triple = np.abs(np.einsum("...i,...i->...", a, np.cross(b, c)))
    denom = (
        1.0
        + np.einsum("...i,...i->...", a, b)
        + np.einsum("...i,...i->...", b, c)
        + np.einsum("...i,...i->...", c, a)
    )
    return 2.0 * np.arctan2(triple, denom)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@functools.cache
def octahedron_samples(k: int) -> SphereSamples:
    """The octahedron subdivided ``k`` times (0 <= k <= 5): 8 * 4**k samples.

    Order: the four upper faces (z > 0) in the order (+x,+y), (-x,+y), (-x,-y),
    (+x,-y), each subdivided depth-first (children 0..3 of each parent kept
    together), then the same sequence negated. Cached: the result is shared.
    """
    k = int(k)
    if not 0 <= k <= MAX_SUBDIVISIONS:
        raise ValueError(f"octahedron subdivisions must be in 0..{MAX_SUBDIVISIONS}, got {k}")
    upper = _UPPER_FACES.copy()
    for _ in range(k):
        upper = _subdivide(upper)
    # Negation flips orientation; swap two corners to keep them counter-clockwise.
    # Directions and areas are computed once for the upper half and negated/copied,
    # so the symmetry is bit-exact (summing the swapped corners would round differently).
    vertices = np.concatenate([upper, -upper[:, [0, 2, 1]]])
    up_dir = _normalize(upper.sum(axis=1))
    directions = np.concatenate([up_dir, -up_dir])
    up_w = spherical_triangle_area(upper)
    weights = np.concatenate([up_w, up_w])
    half = len(upper)
    antipode = np.concatenate([np.arange(half, 2 * half), np.arange(half)])
    return SphereSamples(
        directions=_readonly(directions),
        weights=_readonly(weights),
        vertices=_readonly(vertices),
        antipode=_readonly(antipode),
        subdivisions=k,
    )


@functools.cache
def hemisphere(samples: SphereSamples) -> HemisphereSamples:
    """One sample of each antipodal pair (the lower index, i.e. z > 0), weights doubled."""
    source = np.flatnonzero(np.arange(len(samples)) < samples.antipode)
    w = samples.weights[source] + samples.weights[samples.antipode[source]]
    return HemisphereSamples(
        directions=_readonly(samples.directions[source]),
        weights=_readonly(w),
        vertices=_readonly(samples.vertices[source]),
        source=_readonly(source),
        subdivisions=samples.subdivisions,
    )
