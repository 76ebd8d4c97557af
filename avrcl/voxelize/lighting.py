"""Averaged Phong lighting of thin cylinders and its per-voxel combination (paper Section 4).

This is the float64 numpy *reference*: written for clarity, vectorised and broadcastable,
and the contract that the OpenCL lighting kernels and the Funk-Hecke path are tested
against. Model and every departure from the paper: ``docs/model.md`` (lighting part).

Frames and conventions (all vectors in the world frame, unit length expected; inputs are
normalised here anyway, and a zero vector stays zero)
------------------------------------------------------------------------------------
* ``T``: cylinder axis (segment tangent). ``V``: from the segment *towards* the eye.
  ``L``: *towards* a directional light (see :func:`avrcl.core.scene.light_directions`).
* Cylinder frame (paper 4.1): ``V_p = V - (V.T) T``, ``N = V_p / |V_p|``, ``B = T x N``.
  A surface normal is ``n(theta) = N cos(theta) + B sin(theta)``, so ``theta`` turns from
  ``N`` towards ``B`` (right-handed about ``T``); the visible half is
  ``-pi/2 <= theta <= pi/2`` and ``V.n(theta) = |V_p| cos(theta)``.
* ``alpha = atan2(L.B, L.N)`` is the *signed* angle from ``V_p`` to ``L_p`` in the same
  sense as ``theta`` (``L.n(theta) = |L_p| cos(theta - alpha)``), and likewise
  ``beta = atan2(H.B, H.N)`` for the half vector ``H = normalize(L + V)``.
* Averages are "per unit projected area": a constant shading function ``F`` averages to
  ``F`` (Eq. 4, ``I = 1/2 int F cos(theta) dtheta``).

Phong model (OpenGL, per directional light, Eqs. 8-10): ``D_m D_l max(L.n, 0)`` plus
``S_m S_l max(H.n, 0)^k`` where ``L.n > 0`` (no specular on the unlit side), with
``x^0 = 1`` for every ``x >= 0`` (so ``k = 0`` is a constant specular on the lit side).
Ambient: ``A_m * sum of ambient light colours``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Literal

import numpy as np

from ..core.scene import Scene, light_directions

__all__ = [
    "DEGENERATE",
    "MAX_SEGMENT_COVERAGE",
    "MaterialArrays",
    "SpecularTable",
    "VoxelShade",
    "cylinder_frame",
    "diffuse_average",
    "diffuse_eq11",
    "integration_limits",
    "opacity_from_depth",
    "projected_area",
    "scene_lights",
    "segment_intensity",
    "segment_optical_depth",
    "specular_average",
    "specular_integral",
    "specular_table",
    "voxel_shade",
]

HALF_PI = 0.5 * math.pi

#: Below this length a projection (``|V_p|`` or ``|L_p|``) of a unit vector is rounding
#: noise of ``V - (V.T) T`` (about 64 ulp of 1): its direction means nothing, so the
#: projection is treated as exactly zero (end-on view, light along the axis).
DEGENERATE = 64.0 * float(np.finfo(np.float64).eps)

#: Largest share ``A_i / (S_c/4)`` of a voxel one segment may cover (Eq. 7). A segment
#: whose radius approaches the voxel edge can exceed 1; it is clamped to the largest
#: float32 below 1, so its opacity is "opaque to float32 precision" and its optical
#: depth ``24 ln 2 ~= 16.6`` is finite (never ``log(0)``).
MAX_SEGMENT_COVERAGE = 1.0 - 2.0**-24

Interpolation = Literal["linear", "hermite"]


# --------------------------------------------------------------------------- helpers


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def _unit(x: np.ndarray) -> np.ndarray:
    """``x / |x|`` along the last axis; a zero vector stays zero (no NaN, no warning)."""
    x = np.asarray(x, dtype=np.float64)
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, n, out=np.zeros(x.shape), where=n > 0)


def _any_perpendicular(t: np.ndarray) -> np.ndarray:
    """A deterministic unit vector perpendicular to each (unit or zero) ``t``."""
    # The world axis least aligned with t; its rejection from t is never short.
    axis = np.argmin(np.abs(t), axis=-1)
    e = np.zeros(t.shape)
    np.put_along_axis(e, axis[..., None], 1.0, axis=-1)
    return _unit(e - _dot(e, t)[..., None] * t)


# ------------------------------------------------------------------- one cylinder


def cylinder_frame(T: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cylinder frame of paper 4.1 for tangents ``T`` and views ``V`` (..., 3).

    Returns ``N`` (..., 3), ``B = T x N`` (..., 3) and ``|V_p|`` (...), with
    ``V = (V.T) T + |V_p| N``. End-on (``|V_p| <= DEGENERATE``, V parallel or
    antiparallel to T) gives ``|V_p| = 0`` exactly, so the projected area is 0, and ``N``
    is a fixed perpendicular of ``T`` (the world axis least aligned with ``T``,
    orthogonalised): the lighting is then evaluated on the half-cylinder facing ``N``
    (the specular half vector still uses the true ``V``), finite and of zero weight.
    """
    T = _unit(T)
    V = _unit(V)
    T, V = np.broadcast_arrays(T, V)
    vp_vec = V - _dot(V, T)[..., None] * T
    vp = np.linalg.norm(vp_vec, axis=-1)
    end_on = vp <= DEGENERATE
    N = np.where(end_on[..., None], _any_perpendicular(T), _unit(vp_vec))
    B = np.cross(T, N)
    return N, B, np.where(end_on, 0.0, vp)


def projected_area(r: np.ndarray, length: np.ndarray, T: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Eq. 3: projected visible area ``2 r l |V_p|`` of cylinders of radius ``r`` and
    length ``l`` (world units; result in world units squared) seen from ``V``."""
    _, _, vp = cylinder_frame(T, V)
    return 2.0 * np.asarray(r, dtype=np.float64) * np.asarray(length, dtype=np.float64) * vp


def integration_limits(N: np.ndarray, B: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 5: the lit-and-visible range ``[theta0, theta1]`` for light directions ``L``.

    ``theta0 = max(-pi/2, alpha - pi/2)``, ``theta1 = min(pi/2, alpha + pi/2)`` with the
    signed ``alpha = atan2(L.B, L.N)`` in ``[-pi, pi]``, so ``theta1 - theta0 = pi - |alpha|
    >= 0`` and Eq. 5 needs no wrap-around. Cases the paper leaves out: a light along the
    axis (``|L_p| <= DEGENERATE``) lights no point (``L.n = 0`` everywhere) and gives the
    empty range ``theta0 = theta1 = 0``; ``L_p`` opposite ``V_p`` (``alpha = +-pi``, e.g.
    ``L = -V``) gives ``theta0 = theta1 = +-pi/2``. An empty range contributes nothing.
    """
    L = _unit(L)
    ln = _dot(L, N)
    lb = _dot(L, B)
    alpha = np.arctan2(lb, ln)
    theta0 = np.maximum(-HALF_PI, alpha - HALF_PI)
    theta1 = np.minimum(HALF_PI, alpha + HALF_PI)
    dark = np.hypot(ln, lb) <= DEGENERATE
    theta0 = np.where(dark, 0.0, theta0)
    theta1 = np.where(dark, 0.0, np.maximum(theta1, theta0))
    return theta0, theta1


def diffuse_eq11(ln: np.ndarray, lb: np.ndarray, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
    """Eq. 11 as printed, without the colours: ``1/2 int_t0^t1 (L.n) cos(theta) dtheta``
    from ``L.N``, ``L.B`` and the limits. Kept as the paper's form (and tested equal to
    :func:`diffuse_average`); it cancels to ``~1e-16 / w^2`` relative error as the lit
    range width ``w -> 0``, so :func:`diffuse_average` uses an exact reduction instead."""
    return 0.125 * (
        ln * (np.sin(2 * t1) - np.sin(2 * t0) + 2 * (t1 - t0)) - lb * (np.cos(2 * t1) - np.cos(2 * t0))
    )


# Taylor coefficients of sin w - w cos w = sum_n (-1)^(n+1) 2n / (2n+1)! w^(2n+1), n >= 1.
_SWC = [(-1) ** (n + 1) * 2 * n / math.factorial(2 * n + 1) for n in range(1, 9)]


def _sin_minus_w_cos(w: np.ndarray) -> np.ndarray:
    """``sin w - w cos w`` for ``w`` in ``[0, pi]``, accurate relative to the result
    (it is ``w^3/3 + O(w^5)``: the direct form cancels for small ``w``)."""
    w2 = w * w
    series = w * w2 * sum(c * w2**i for i, c in enumerate(_SWC))  # truncation ~1.5e-16 w^19
    return np.where(w < 0.5, series, np.sin(w) - w * np.cos(w))


def _diffuse(ln: np.ndarray, lb: np.ndarray) -> np.ndarray:
    """Eq. 11 reduced, without the colours, from ``L.N`` and ``L.B`` alone.

    With Eq. 5 the limits satisfy ``theta0 + theta1 = alpha`` and ``theta1 - theta0 = w
    = pi - |alpha|``; writing ``L.N = |L_p| cos(alpha)``, ``L.B = |L_p| sin(alpha)`` Eq. 11
    becomes ``|L_p| (sin w - w cos w) / 4``. ``w = atan2(|L.B|, -L.N)`` keeps full relative
    precision as the lit range closes (``alpha -> pi``); the result is then ``~ w^3``.
    """
    lp = np.hypot(ln, lb)
    w = np.arctan2(np.abs(lb), -ln)
    return np.where(lp <= DEGENERATE, 0.0, 0.25 * lp * _sin_minus_w_cos(w))


def diffuse_average(T: np.ndarray, V: np.ndarray, L: np.ndarray) -> np.ndarray:
    """Averaged diffuse factor (Eq. 11 divided by ``D_m D_l``), in ``[0, 1]``.

    ``T``, ``V``, ``L`` broadcast (..., 3); returns (...). Multiply by ``D_m * D_l``.
    """
    N, B, _ = cylinder_frame(T, V)
    L = _unit(L)
    return _diffuse(_dot(L, N), _dot(L, B))


# ------------------------------------------------------------- specular integral


def _cos_power_cumulative(u: np.ndarray, m: np.ndarray | float) -> np.ndarray:
    """Exact ``G(u) = int_{-pi}^{u} max(cos w, 0)^m dw`` for ``m >= 1``.

    With ``s = sin^2 w``, ``int_0^x cos^m = 1/2 B(1/2, (m+1)/2) I_{sin^2 x}(1/2, (m+1)/2)``
    (regularised incomplete beta), and ``G`` is constant outside ``[-pi/2, pi/2]``.
    """
    from scipy import special  # here: the float64 reference only; the import costs a worker ~0.4 s

    u = np.clip(u, -HALF_PI, HALF_PI)
    b = 0.5 * (np.asarray(m, dtype=np.float64) + 1.0)
    half = 0.5 * special.beta(0.5, b)  # int_0^{pi/2} cos^m
    return half * (1.0 + np.sign(u) * special.betainc(0.5, b, np.sin(u) ** 2))


def _cos_power_integral_exact(u0: np.ndarray, u1: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Exact ``int_{u0}^{u1} max(cos u, 0)^m du`` (``m >= 1``, ``u0 <= u1``), accurate
    relative to the result, also far in the tails where it is tiny.

    ``G(u1) - G(u0)`` would lose everything below ``1e-16`` of ``G``; instead, with
    ``P(u) = int_0^|u| cos^m`` and ``Q(u) = int_|u|^(pi/2) cos^m`` (both from the incomplete
    beta function and its complement), straddling 0 is ``P(u0) + P(u1)`` and a range on
    one side subtracts whichever pair (P or Q) has the smaller terms.
    """
    from scipy import special

    u0 = np.clip(u0, -HALF_PI, HALF_PI)
    u1 = np.clip(u1, -HALF_PI, HALF_PI)
    b = 0.5 * (m + 1.0)
    half = 0.5 * special.beta(0.5, b)
    s0, s1 = np.sin(u0) ** 2, np.sin(u1) ** 2
    p0, p1 = half * special.betainc(0.5, b, s0), half * special.betainc(0.5, b, s1)
    q0, q1 = half * special.betaincc(0.5, b, s0), half * special.betaincc(0.5, b, s1)
    # One side of 0: |u| runs from `near` to `far` (closest to / farthest from 0).
    near_p, far_p = np.where(u0 >= 0, p0, p1), np.where(u0 >= 0, p1, p0)
    near_q, far_q = np.where(u0 >= 0, q0, q1), np.where(u0 >= 0, q1, q0)
    # Each difference errs by ~1 ulp of its larger term: take the pair with the smaller.
    one_side = np.where(near_q < far_p, near_q - far_q, far_p - near_p)
    straddle = (u0 < 0) & (u1 > 0)
    return np.maximum(np.where(straddle, p0 + p1, one_side), 0.0)


@dataclass(frozen=True, eq=False)
class SpecularTable:
    """Lookup table of ``G(u) = int_{-pi}^{u} max(cos w, 0)^(k+1) dw`` on ``[-pi, pi]``.

    ``size`` equispaced nodes including both ends (spacing ``h = 2 pi / (size - 1)``), exact
    node values. ``interpolation="linear"`` is what a kernel does with one array;
    ``"hermite"`` (cubic, also using the exact slope ``max(cos u, 0)^(k+1)`` at the nodes,
    a second array) is far more accurate for the same size. ``G`` is flat outside
    ``[-pi/2, pi/2]``, so a kernel may store only that half; the domain follows the paper.
    """

    k: float
    size: int = 1024
    interpolation: Interpolation = "linear"
    nodes: np.ndarray = field(init=False, repr=False)  # (size,) the u of each entry
    values: np.ndarray = field(init=False, repr=False)  # (size,) exact G at the nodes
    slopes: np.ndarray = field(init=False, repr=False)  # (size,) exact G' at the nodes

    def __post_init__(self) -> None:
        k = float(self.k)
        if not (math.isfinite(k) and k >= 0):
            raise ValueError(f"shininess must be finite and >= 0, got {self.k!r}")
        if int(self.size) < 2:
            raise ValueError(f"table size must be >= 2, got {self.size!r}")
        if self.interpolation not in ("linear", "hermite"):
            raise ValueError(f"interpolation must be linear or hermite, got {self.interpolation!r}")
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "size", int(self.size))
        nodes = np.linspace(-math.pi, math.pi, self.size)
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "values", _cos_power_cumulative(nodes, k + 1.0))
        object.__setattr__(self, "slopes", np.maximum(np.cos(nodes), 0.0) ** (k + 1.0))

    @property
    def spacing(self) -> float:
        return 2.0 * math.pi / (self.size - 1)

    @property
    def error_bound(self) -> float:
        """A priori bound on ``|G_table(u) - G(u)|`` for linear interpolation.

        ``h^2/8 max|G''|`` with ``max|(k+1) cos^k u sin u| = sqrt(k+1) (k/(k+1))^(k/2)``
        (at ``tan^2 u = 1/k``; 1 for ``k = 0``). The Hermite table is measured, not bounded.
        """
        k = self.k
        return self.spacing**2 / 8.0 * math.sqrt(k + 1.0) * (k / (k + 1.0)) ** (k / 2.0)

    def cumulative(self, u: np.ndarray) -> np.ndarray:
        """Interpolated ``G(u)``; ``u`` is clamped to ``[-pi, pi]``."""
        u = np.clip(np.asarray(u, dtype=np.float64), -math.pi, math.pi)
        if self.interpolation == "linear":
            return np.interp(u, self.nodes, self.values)
        h = self.spacing
        i = np.clip(np.floor((u + math.pi) / h).astype(np.int64), 0, self.size - 2)
        t = (u - self.nodes[i]) / h
        t2, t3 = t * t, t * t * t
        return (
            (2 * t3 - 3 * t2 + 1) * self.values[i]
            + (t3 - 2 * t2 + t) * h * self.slopes[i]
            + (-2 * t3 + 3 * t2) * self.values[i + 1]
            + (t3 - t2) * h * self.slopes[i + 1]
        )

    def integral(self, u0: np.ndarray, u1: np.ndarray) -> np.ndarray:
        """``F(u0, u1) = int_{u0}^{u1} max(cos u, 0)^(k+1) du`` from the table."""
        return self.cumulative(u1) - self.cumulative(u0)


@lru_cache(maxsize=64)
def specular_table(k: float, size: int = 1024, interpolation: Interpolation = "linear") -> SpecularTable:
    """A cached :class:`SpecularTable` (one per shininess, size and interpolation)."""
    return SpecularTable(float(k), int(size), interpolation)


def specular_integral(
    u0: np.ndarray,
    u1: np.ndarray,
    k: np.ndarray | float,
    table_size: int | None = None,
    interpolation: Interpolation = "linear",
) -> np.ndarray:
    """``F(u0, u1) = int_{u0}^{u1} max(cos u, 0)^(k+1) du``, broadcast over all arguments.

    ``table_size=None``: exact (incomplete beta function; needs ``u0 <= u1``). Otherwise
    one :class:`SpecularTable` per distinct ``k`` of that size and interpolation.
    """
    u0, u1, k = np.broadcast_arrays(
        np.asarray(u0, dtype=np.float64), np.asarray(u1, dtype=np.float64), np.asarray(k, dtype=np.float64)
    )
    if table_size is None:
        return _cos_power_integral_exact(u0, u1, k + 1.0)
    out = np.empty(u0.shape)
    for kv in np.unique(k):
        sel = k == kv
        out[sel] = specular_table(float(kv), int(table_size), interpolation).integral(u0[sel], u1[sel])
    return out


def _specular(
    N: np.ndarray,
    B: np.ndarray,
    V: np.ndarray,
    L: np.ndarray,
    t0: np.ndarray,
    t1: np.ndarray,
    k: np.ndarray,
    table_size: int | None,
    interpolation: Interpolation,
) -> np.ndarray:
    """Eq. 17 without the colours, in a form that stays finite for every ``k >= 0``.

    ``H.n(theta) = |H_p| cos(theta - beta)``; with ``u = theta - beta`` and
    ``cos(theta) = cos(u) cos(beta) - sin(u) sin(beta)``::

        1/2 |H_p|^k [cos(beta) F(t0 - beta, t1 - beta)
                     + sin(beta) (c(t1 - beta)^(k+1) - c(t0 - beta)^(k+1)) / (k+1)]

    where ``c = max(cos, 0)``. This is the paper's Eq. 17 with ``|H_p|^(k-1) H.N`` written
    as ``|H_p|^k cos(beta)`` (no ``0 * inf`` when ``|H_p| -> 0`` and ``k < 1``) and with
    the F limits ``theta - beta`` (the paper's ``theta + beta`` is a typo).
    """
    H = _unit(L + V)  # L = -V: H = 0, and then the range is empty anyway
    hn = _dot(H, N)
    hb = _dot(H, B)
    beta = np.arctan2(hb, hn)  # atan2(0, 0) = 0: harmless, |H_p|^k weights it
    u0 = t0 - beta
    u1 = t1 - beta
    k1 = k + 1.0
    closed = (np.maximum(np.cos(u1), 0.0) ** k1 - np.maximum(np.cos(u0), 0.0) ** k1) / k1
    F = specular_integral(u0, u1, k, table_size, interpolation)
    s = 0.5 * np.hypot(hn, hb) ** k * (np.cos(beta) * F + np.sin(beta) * closed)
    # Empty range: exactly zero. Clamp rounding (and table error) below zero.
    return np.where(t1 > t0, np.maximum(s, 0.0), 0.0)


def specular_average(
    T: np.ndarray,
    V: np.ndarray,
    L: np.ndarray,
    k: np.ndarray | float,
    table_size: int | None = None,
    interpolation: Interpolation = "linear",
) -> np.ndarray:
    """Averaged specular factor (Eq. 17 divided by ``S_m S_l``), in ``[0, 1]``.

    ``T``, ``V``, ``L`` (..., 3) and shininess ``k`` (...) broadcast; returns (...).
    ``table_size=None`` integrates exactly; an int uses a :class:`SpecularTable`, whose
    error is at most its ``error_bound`` (linear).
    """
    N, B, _ = cylinder_frame(T, V)
    V = _unit(V)
    L = _unit(L)
    t0, t1 = integration_limits(N, B, L)
    k = _check_shininess(k)
    return _specular(N, B, V, L, t0, t1, k, table_size, interpolation)


def _check_shininess(k: np.ndarray | float) -> np.ndarray:
    k = np.asarray(k, dtype=np.float64)
    if not np.all(np.isfinite(k) & (k >= 0)):
        raise ValueError("shininess must be finite and >= 0")
    return k


# -------------------------------------------------------------------- materials, lights


@dataclass(frozen=True, eq=False)
class MaterialArrays:
    """Phong materials as arrays: colours (..., 3) linear RGB, ``shininess`` (...)."""

    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray

    @classmethod
    def from_scene(cls, scene: Scene) -> MaterialArrays:
        """One row per ``scene.materials`` entry: (n_materials, 3) and (n_materials,)."""
        m = scene.materials
        return cls(
            ambient=np.array([x.ambient for x in m], dtype=np.float64),
            diffuse=np.array([x.diffuse for x in m], dtype=np.float64),
            specular=np.array([x.specular for x in m], dtype=np.float64),
            shininess=np.array([x.shininess for x in m], dtype=np.float64),
        )

    def take(self, ids: np.ndarray) -> MaterialArrays:
        """The materials of segments with material indices ``ids`` (n,)."""
        ids = np.asarray(ids, dtype=np.intp)
        return MaterialArrays(self.ambient[ids], self.diffuse[ids], self.specular[ids], self.shininess[ids])


def scene_lights(scene: Scene, V: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The scene's lights for views ``V`` (..., 3).

    Returns world directions of the directional lights (..., n_dir, 3) (from
    :func:`avrcl.core.scene.light_directions`; the headlight is ``L = V``), their colours
    (n_dir, 3), and the summed ambient light colour (3,).
    """
    V = np.asarray(V, dtype=np.float64)
    directional = [lt for lt in scene.lights if lt.kind == "directional"]
    dirs = (
        np.stack([light_directions(lt, V) for lt in directional], axis=-2)
        if directional
        else np.zeros(V.shape[:-1] + (0, 3))
    )
    colors = np.array([lt.color for lt in directional], dtype=np.float64).reshape(-1, 3)
    ambient = np.zeros(3)
    for lt in scene.lights:
        if lt.kind == "ambient":
            ambient += lt.color
    return dirs, colors, ambient


def segment_intensity(
    T: np.ndarray,
    V: np.ndarray,
    light_dirs: np.ndarray,
    light_colors: np.ndarray,
    material: MaterialArrays,
    ambient_light: np.ndarray = (0.0, 0.0, 0.0),  # type: ignore[assignment]
    *,
    table_size: int | None = None,
    interpolation: Interpolation = "linear",
) -> np.ndarray:
    """Averaged RGB intensity of cylinders (Eq. 8-17), summed over all lights.

    ``T``, ``V`` (..., 3) world frame; ``light_dirs`` (..., n_lights, 3) towards each
    directional light (per view, see :func:`scene_lights`); ``light_colors`` (n_lights, 3);
    ``material`` colours (..., 3) and shininess (...), already per segment (see
    :meth:`MaterialArrays.take`); ``ambient_light`` (3,) the summed ambient colour.
    All leading shapes broadcast. Returns (..., 3), linear RGB, non-premultiplied.
    ``table_size``: None integrates the specular exactly, an int uses a lookup table.
    """
    N, B, _ = cylinder_frame(T, V)
    V = _unit(V)
    L = _unit(light_dirs)
    colors = np.asarray(light_colors, dtype=np.float64).reshape(-1, 3)
    # One more axis for the lights: (..., 1, 3) against (..., n_lights, 3).
    N_, B_, V_ = N[..., None, :], B[..., None, :], V[..., None, :]
    t0, t1 = integration_limits(N_, B_, L)
    d = _diffuse(_dot(L, N_), _dot(L, B_))
    out = np.asarray(material.ambient, dtype=np.float64) * np.asarray(ambient_light, dtype=np.float64)
    out = out + np.asarray(material.diffuse) * (d @ colors)
    spec = np.asarray(material.specular, dtype=np.float64)
    if np.any(spec > 0):  # skip the costliest term where no material has it
        k = _check_shininess(material.shininess)[..., None]
        s = _specular(N_, B_, V_, L, t0, t1, k, table_size, interpolation)
        out = out + spec * (s @ colors)
    return out


# ----------------------------------------------------------------------- one voxel


def segment_optical_depth(area: np.ndarray, h: float) -> np.ndarray:
    """Optical depth ``-log1p(-A / (S_c/4))`` of segments of projected area ``area`` in a
    cube of edge ``h`` (``S_c/4 = 1.5 h^2``), the share clamped to ``MAX_SEGMENT_COVERAGE``.

    Depths add over segments, line types and radius scalings; Eq. 7 is
    ``opacity_from_depth(sum of depths)``.
    """
    share = np.asarray(area, dtype=np.float64) / (1.5 * float(h) ** 2)
    return -np.log1p(-np.clip(share, 0.0, MAX_SEGMENT_COVERAGE))


def opacity_from_depth(tau: np.ndarray) -> np.ndarray:
    """``1 - exp(-tau)``, accurate for tiny ``tau``."""
    return -np.expm1(-np.asarray(tau, dtype=np.float64))


@dataclass(frozen=True, eq=False)
class VoxelShade:
    """Colour and opacity of one voxel for ``m`` views (Eq. 6, 7).

    ``intensity`` (m, 3): area-weighted mean RGB, non-premultiplied, 0 where ``area`` is 0.
    ``area`` (m,): summed projected area (world units squared). ``optical_depth`` (m,):
    ``tau``, the stored form. ``opacity`` (m,): ``1 - exp(-tau)``.
    """

    intensity: np.ndarray
    area: np.ndarray
    optical_depth: np.ndarray
    opacity: np.ndarray


def voxel_shade(
    tangents: np.ndarray,
    lengths: np.ndarray,
    radii: np.ndarray,
    material_ids: np.ndarray,
    views: np.ndarray,
    scene: Scene,
    h: float,
    *,
    table_size: int | None = None,
    interpolation: Interpolation = "linear",
    chunk: int = 1 << 18,
) -> VoxelShade:
    """Shade the ``n`` (clipped) segments inside one cube voxel of edge ``h`` for ``m`` views.

    ``tangents`` (n, 3) world frame, ``lengths`` (n,) and ``radii`` (n,) world units,
    ``material_ids`` (n,) into ``scene.materials``, ``views`` (m, 3) towards the eye.
    Segments are processed ``chunk`` (segment x view pairs) at a time, so memory stays
    bounded for millions of segments. ``table_size`` as in :func:`segment_intensity`
    (pass ``scene.specular_table_size`` to mimic a table-based kernel).
    """
    tangents = np.asarray(tangents, dtype=np.float64).reshape(-1, 3)
    n = len(tangents)
    lengths = np.broadcast_to(np.asarray(lengths, dtype=np.float64), (n,))
    radii = np.broadcast_to(np.asarray(radii, dtype=np.float64), (n,))
    material_ids = np.broadcast_to(np.asarray(material_ids, dtype=np.intp), (n,))
    views = np.asarray(views, dtype=np.float64).reshape(-1, 3)
    m = len(views)
    materials = MaterialArrays.from_scene(scene)
    dirs, colors, ambient = scene_lights(scene, views)  # (m, n_dir, 3)
    weighted = np.zeros((m, 3))
    area = np.zeros(m)
    tau = np.zeros(m)
    step = max(1, chunk // max(m, 1))
    for start in range(0, n, step):
        sl = slice(start, start + step)
        T = tangents[sl][None, :, :]  # (1, c, 3)
        Vs = views[:, None, :]  # (m, 1, 3)
        a = projected_area(radii[sl], lengths[sl], T, Vs)  # (m, c)
        mat = materials.take(material_ids[sl])
        c = segment_intensity(
            T,
            Vs,
            dirs[:, None, :, :],
            colors,
            mat,
            ambient,
            table_size=table_size,
            interpolation=interpolation,
        )  # (m, c, 3)
        weighted += np.einsum("mc,mcj->mj", a, c)
        area += a.sum(axis=1)
        tau += segment_optical_depth(a, h).sum(axis=1)
    intensity = np.divide(weighted, area[:, None], out=np.zeros((m, 3)), where=area[:, None] > 0)
    return VoxelShade(intensity=intensity, area=area, optical_depth=tau, opacity=opacity_from_depth(tau))
