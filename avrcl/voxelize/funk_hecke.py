"""Direct SH accumulation under headlights (Funk-Hecke), the float64 reference.

When every directional light is the headlight (L = V, so H = V) a segment's
lighting depends on the view V only through t = V . T (T its unit tangent).
With s = sqrt(1 - t^2) = |V_p| and the lit-visible range the whole visible half
(theta in [-pi/2, pi/2], paper Eq. 5 with alpha = 0), paper Eq. 3, 4 and 8-10 give

* projected area      A(t)  = 2 r l s                                  (Eq. 3)
* ambient             I_a   = A_m A_l                                  (Eq. 4, 8)
* diffuse             I_d   = D_m D_l (pi/4) s                         (Eq. 4, 9)
* specular            I_s   = S_m S_l (B_k / 2) s^k,
                      B_k   = int_{-pi/2}^{pi/2} cos^(k+1) u du        (Eq. 4, 10)
* colour times area   CA(t) = 2 r l (I_a s + D_m D_l (pi/4) s^2 + S_m S_l (B_k/2) s^(k+1))
* optical depth       tau(t) = -log(1 - a s),  a = 2 r l / (1.5 h^2)   (Eq. 7, S_c/4 = 1.5 h^2),
                      a s clamped at lighting.MAX_SEGMENT_COVERAGE like the sampled path

(``tests/test_funk_hecke.py`` checks these against a quadrature of Eq. 4.) A voxel's
area, colour-times-area and optical depth are sums of such terms over its segments;
the renderer recovers colour = CA / A (Eq. 6) and opacity = 1 - exp(-tau) (Eq. 7).

Each term is zonal about T, so by the Funk-Hecke theorem its real-SH coefficients are

    c_lm = 2 pi g_l Y_lm(T),   g_l = int_{-1}^{1} g(t) P_l(t) dt,

and odd l vanish because g is even in t. A kernel therefore adds
``weight_l * Y_lm(T)`` per segment, with ``weight_l = 2 pi g_l`` built from the
closed-form moments M_l(p/2) = int (1-t^2)^(p/2) P_l(t) dt of :func:`power_moments`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..core.errors import SceneError
from ..core.scene import Material, Scene, features
from ..core.sh import even_indices, n_coeffs, real_sh_even, sh_lm
from .lighting import MAX_SEGMENT_COVERAGE

#: Relative truncation target of the optical-depth series (relative to g_0).
SERIES_RTOL = 1e-12
#: Longest optical-depth series a kernel is asked to sum; beyond it, quadrature.
SERIES_MAX_TERMS = 200

HALF_PI = 0.5 * math.pi


# --------------------------------------------------------------------------------
# Legendre moments


def legendre_table(x: np.ndarray, order: int) -> np.ndarray:
    """P_l(x) for l = 0..order: (order+1, *x.shape), by Bonnet's recurrence."""
    x = np.asarray(x, dtype=np.float64)
    out = np.empty((order + 1, *x.shape))
    out[0] = 1.0
    if order >= 1:
        out[1] = x
    for l in range(1, order):  # noqa: E741
        out[l + 1] = ((2 * l + 1) * x * out[l] - l * out[l - 1]) / (l + 1)
    return out


def power_moments(lam: np.ndarray | float, order: int) -> np.ndarray:
    """M_l(lam) = int_{-1}^{1} (1 - t^2)^lam P_l(t) dt for l = 0..order: (*lam.shape, order+1).

    Closed form (lam > -1): M_0 = sqrt(pi) Gamma(lam+1) / Gamma(lam+3/2), odd l vanish, and
    M_{2n} = M_{2n-2} (n - 1 - lam)(n - 1/2) / (n (n + lam + 1/2)),
    a product of ratios that keeps full relative accuracy (checked against Gauss-Jacobi
    quadrature, exact for these integrals, in the tests). The ratio vanishes exactly
    for integer lam once 2n > 2 lam, as it must for a polynomial.
    """
    lam = np.asarray(lam, dtype=np.float64)
    if np.any(lam <= -1):
        raise ValueError("power_moments needs lam > -1")
    out = np.zeros((*lam.shape, order + 1))
    m = np.sqrt(np.pi) * np.exp(_lgamma(lam + 1.0) - _lgamma(lam + 1.5))
    out[..., 0] = m
    for n in range(1, order // 2 + 1):
        m = m * (n - 1.0 - lam) * (n - 0.5) / (n * (n + lam + 0.5))
        out[..., 2 * n] = m
    return out


def _lgamma(x: np.ndarray) -> np.ndarray:
    """log Gamma elementwise through the C library's ``lgamma`` (``math.lgamma``):
    scipy.special's import was ~0.4 s of every worker's start-up, for a handful of
    values per scene."""
    x = np.asarray(x, dtype=np.float64)
    return np.fromiter((math.lgamma(v) for v in x.ravel()), np.float64, x.size).reshape(x.shape)


def specular_integral(k: np.ndarray | float) -> np.ndarray:
    """B_k = int_{-pi/2}^{pi/2} cos^(k+1) u du = sqrt(pi) Gamma(k/2+1) / Gamma(k/2+3/2)."""
    return power_moments(np.asarray(k, dtype=np.float64) / 2.0, 0)[..., 0]


def default_nodes(order: int) -> int:
    """Gauss-Legendre nodes on theta in [0, pi/2] for :func:`zonal_legendre`.

    With t = cos(theta) the integrand g(cos theta) P_l(cos theta) sin(theta) is a
    smooth function of theta for smooth g(t) or g(s); P_l contributes a trigonometric
    polynomial of degree l. On an interval of length pi/2 about order/2 + 20 nodes
    resolve degree ``order`` plus a smooth g to double precision (the tests check
    against the closed forms up to order 64 and against doubled node counts).
    """
    return order // 2 + 24


@functools.lru_cache(maxsize=64)
def _theta_rule(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    theta = (x + 1.0) * (np.pi / 4.0)  # [0, pi/2]
    return theta, w * (np.pi / 4.0)


def zonal_legendre(g, order: int, n_nodes: int | None = None, even: bool = True) -> np.ndarray:
    """g_l = int_{-1}^{1} g(t) P_l(t) dt for l = 0..order: (..., order+1).

    ``g`` maps t (an array) to values (..., n_t) (leading dimensions broadcast). The
    integral is taken in theta (t = cos theta), which removes the sqrt(1 - t^2)
    endpoint behaviour of functions of s. ``even=True`` (g(-t) = g(t)): theta in
    [0, pi/2] doubled, odd l set to zero exactly. ``even=False``: both halves.
    """
    n = default_nodes(order) if n_nodes is None else int(n_nodes)
    theta, w = _theta_rule(n)
    if even:
        t = np.cos(theta)
        wt = 2.0 * w * np.sin(theta)
    else:
        t = np.concatenate([np.cos(theta), -np.cos(theta)])
        wt = np.concatenate([w * np.sin(theta), w * np.sin(theta)])
    vals = np.asarray(g(t), dtype=np.float64)
    P = legendre_table(t, order)  # (L+1, n_t)
    out = np.einsum("...j,lj->...l", vals * wt, P)
    if even:
        out[..., 1::2] = 0.0
    return out


# --------------------------------------------------------------------------------
# Optical depth


def tau_series_terms(a: np.ndarray | float) -> np.ndarray:
    """Terms N of sum_{n<=N} (a s)^n / n needed for a remainder <= SERIES_RTOL * g_0.

    Bound: |M_l(lam)| <= M_0(lam), decreasing in lam, so the remainder of every g_l is
    at most M_0((N+1)/2) a^(N+1) / ((N+1)(1-a)), compared with g_0 >= a M_0(1/2).
    Returns SERIES_MAX_TERMS + 1 where the series would be longer (use quadrature).
    """
    a = np.atleast_1d(np.asarray(a, dtype=np.float64))
    n = np.arange(1, SERIES_MAX_TERMS + 2)
    m0 = power_moments((n + 1) / 2.0, 0)[:, 0]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        loga = np.log(a)[:, None]
        logrem = (
            np.log(m0)[None, :] + (n[None, :] + 1) * loga - np.log(n[None, :] + 1.0) - np.log1p(-a)[:, None]
        )
        logtarget = np.log(SERIES_RTOL) + loga + np.log(np.pi / 2.0)
        ok = logrem <= logtarget
    terms = np.where(ok.any(axis=1), np.argmax(ok, axis=1) + 1, SERIES_MAX_TERMS + 1)
    return np.where(a == 0, 0, terms)


@functools.lru_cache(maxsize=16)
def _tau_table(order: int) -> np.ndarray:
    """M_l(n/2) / n for n = 1..SERIES_MAX_TERMS: (SERIES_MAX_TERMS, order+1)."""
    n = np.arange(1, SERIES_MAX_TERMS + 1)
    t = power_moments(n / 2.0, order) / n[:, None]
    t.setflags(write=False)
    return t


@functools.lru_cache(maxsize=8)
def _graded_rule(brk: float, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Composite 16-point Gauss-Legendre on theta in [0, pi/2], panels halving towards ``brk``.

    Geometric grading resolves a kink at ``brk`` and a singularity just beside it: a
    panel at distance d from ``brk`` is about d wide, so the nearest singularity stays
    a panel half-width away and 16 nodes reach ~1e-16 on every panel. Panels are also
    at most 8 / (order + 4) wide, so that P_order(cos theta) oscillates less than about
    1.3 times per panel, well inside what 16 nodes integrate to double precision.
    """
    x, w = np.polynomial.legendre.leggauss(16)
    left = brk * (1.0 - 0.5 ** np.arange(60))  # 0 .. brk, closing in on brk
    right = brk + (HALF_PI - brk) * 0.5 ** np.arange(60)  # pi/2 .. brk
    e = np.unique(np.concatenate([left, [brk], right]))
    width = 8.0 / (order + 4)
    parts = [
        np.linspace(a, b, int(np.ceil((b - a) / width)) + 1)[:-1] for a, b in zip(e[:-1], e[1:], strict=True)
    ]
    e = np.concatenate([*parts, [e[-1]]])
    lo, hi = e[:-1], e[1:]
    half = (hi - lo)[:, None] / 2.0
    theta = (lo[:, None] + half * (x[None, :] + 1.0)).ravel()
    return theta, (half * w[None, :]).ravel()


def _tau_quadrature(a: float, order: int) -> np.ndarray:
    """g_l of -log1p(-min(a s, MAX_SEGMENT_COVERAGE)) by graded quadrature in theta."""
    c = MAX_SEGMENT_COVERAGE
    # The clamp kinks the function where a sin(theta) = c; without it the function
    # peaks (nearly singular as a -> 1) at theta = pi/2.
    brk = math.asin(c / a) if a > c else HALF_PI
    theta, w = _graded_rule(brk, order)
    t, sn = np.cos(theta), np.sin(theta)
    vals = -np.log1p(-np.minimum(a * sn, c))
    out = legendre_table(t, order) @ (2.0 * w * sn * vals)
    out[1::2] = 0.0
    return out


def tau_legendre(a: np.ndarray | float, order: int) -> np.ndarray:
    """g_l of tau(t) = -log(1 - min(a s, MAX_SEGMENT_COVERAGE)), l = 0..order: (len(a), order+1).

    ``a = 2 r l / (1.5 h^2)`` per segment. Series sum_n a^n / n M_l(n/2), truncated
    per segment by :func:`tau_series_terms`; where it would exceed SERIES_MAX_TERMS
    terms (a above about 0.89) graded Gauss-Legendre quadrature in theta instead.
    The clamp is :data:`avrcl.voxelize.lighting.MAX_SEGMENT_COVERAGE`, as in the sampled path
    (:func:`avrcl.voxelize.lighting.segment_optical_depth`); it only acts for a > 1 - 2^-24.
    """
    a = np.atleast_1d(np.asarray(a, dtype=np.float64))
    if np.any(~np.isfinite(a)) or np.any(a < 0):
        raise ValueError("segment coverage a = 2 r l / (1.5 h^2) must be finite and >= 0")
    terms = tau_series_terms(np.minimum(a, 0.999))
    out = np.zeros((len(a), order + 1))
    series = (terms <= SERIES_MAX_TERMS) & (a < 0.999)
    if np.any(series):
        table = _tau_table(order)
        n = np.arange(1, SERIES_MAX_TERMS + 1)
        with np.errstate(under="ignore"):
            pw = a[series, None] ** n[None, :]
        pw[n[None, :] > terms[series, None]] = 0.0
        out[series] = pw @ table
    for i in np.flatnonzero(~series):
        out[i] = _tau_quadrature(float(a[i]), order)
    return out


# --------------------------------------------------------------------------------
# Headlight lighting per material


@dataclass(frozen=True)
class HeadlightTerms:
    """Per-material constants of CA(t) / (2 r l) = amb s + dif s^2 + spe s^(k+1).

    ``ambient``, ``diffuse``, ``specular``: (n_materials, channels), already multiplied
    by the light colours and by pi/4 and B_k/2; ``shininess``: (n_materials,).
    """

    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray

    @property
    def channels(self) -> int:
        return self.ambient.shape[1]


def headlight_terms(scene: Scene) -> HeadlightTerms:
    """Constants of the headlight lighting for every material of ``scene``.

    Raises SceneError unless every directional light is the headlight.
    """
    f = features(scene)
    if not f.headlight_only:
        raise SceneError("Funk-Hecke accumulation needs every directional light to be the headlight")
    ch = f.channels
    amb_l = np.zeros(3)
    dir_l = np.zeros(3)
    for light in scene.lights:
        if light.kind == "ambient":
            amb_l += light.color
        else:
            dir_l += light.color
    mats: tuple[Material, ...] = scene.materials
    k = np.array([m.shininess for m in mats])
    amb = np.array([m.ambient for m in mats]) * amb_l
    dif = np.array([m.diffuse for m in mats]) * dir_l * (np.pi / 4.0)
    spe = np.array([m.specular for m in mats]) * dir_l * (specular_integral(k)[:, None] / 2.0)
    return HeadlightTerms(amb[:, :ch], dif[:, :ch], spe[:, :ch], k)


def headlight_intensity(s: np.ndarray, terms: HeadlightTerms, material: np.ndarray) -> np.ndarray:
    """Averaged intensity I(s) = I_a + I_d + I_s of Eq. 4 under headlights: (channels, *s.shape)."""
    s = np.asarray(s, dtype=np.float64)
    mat = np.broadcast_to(np.asarray(material), s.shape)
    spow = s ** terms.shininess[mat]  # numpy's 0**0 = 1 matches OpenGL's pow
    out = terms.ambient[mat] + terms.diffuse[mat] * s[..., None] + terms.specular[mat] * spow[..., None]
    return np.moveaxis(out, -1, 0)


# --------------------------------------------------------------------------------
# One voxel


@dataclass(frozen=True)
class VoxelSeries:
    """SH coefficients of one voxel's view functions (flat index l*l + l + m).

    ``area`` (nc,): sum of projected areas (world units^2). ``colour_area``
    (channels, nc): sum of colour times area. ``optical_depth`` (nc,): sum of
    -log(1 - A_i / (1.5 h^2)). With ``even=True`` nc counts even l only.
    """

    area: np.ndarray
    colour_area: np.ndarray
    optical_depth: np.ndarray


def _segment_inputs(tangents, lengths, radii, material_ids, h):
    T = np.asarray(tangents, dtype=np.float64).reshape(-1, 3)
    length = np.asarray(lengths, dtype=np.float64).reshape(-1)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    mat = np.asarray(material_ids).reshape(-1).astype(np.intp)
    if not (len(T) == len(length) == len(r) == len(mat)):
        raise ValueError("tangents, lengths, radii and material_ids differ in length")
    if np.any(length < 0) or np.any(r < 0):
        raise ValueError("lengths and radii must be non-negative")
    if not h > 0:
        raise ValueError(f"voxel edge h must be positive, got {h}")
    live = (length > 0) & (r > 0)
    T, length, r, mat = T[live], length[live], r[live], mat[live]
    norm = np.linalg.norm(T, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("a segment of positive length has a zero tangent")
    return T / norm, length, r, mat


def segment_weights(
    lengths: np.ndarray,
    radii: np.ndarray,
    material_ids: np.ndarray,
    terms: HeadlightTerms,
    h: float,
    order: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-segment Funk-Hecke weights 2 pi g_l, l = 0..order (odd l zero).

    Returns area (nseg, L+1), colour_area (nseg, channels, L+1), optical_depth (nseg, L+1);
    a segment then adds weight[..., l] * Y_lm(T) to coefficient l*l + l + m.
    """
    length = np.asarray(lengths, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64)
    mat = np.asarray(material_ids).astype(np.intp)
    two_rl = 2.0 * r * length
    m_half = power_moments(0.5, order)  # s
    m_one = power_moments(1.0, order)  # s^2
    m_spec = power_moments((terms.shininess + 1.0) / 2.0, order)  # (nmat, L+1): s^(k+1)
    # Per material (nmat, channels, L+1), then gathered per segment.
    ca_mat = (
        terms.ambient[:, :, None] * m_half
        + terms.diffuse[:, :, None] * m_one
        + terms.specular[:, :, None] * m_spec[:, None, :]
    )
    two_pi = 2.0 * np.pi
    area_w = two_pi * two_rl[:, None] * m_half[None, :]
    ca_w = two_pi * two_rl[:, None, None] * ca_mat[mat]
    tau_w = two_pi * tau_legendre(two_rl / (1.5 * h * h), order) if len(r) else np.zeros((0, order + 1))
    return area_w, ca_w, tau_w


def funk_hecke_voxel(
    tangents: np.ndarray,
    lengths: np.ndarray,
    radii: np.ndarray,
    material_ids: np.ndarray,
    scene: Scene,
    h: float,
    order: int,
    even: bool = False,
) -> VoxelSeries:
    """Exact SH coefficients (up to ``order``) of one voxel's area, colour*area and tau.

    ``tangents`` (nseg, 3) world-frame directions (normalised here, sign irrelevant),
    ``lengths``, ``radii`` (nseg,) world units of the segments clipped to the voxel,
    ``material_ids`` (nseg,) indices into ``scene.materials``, ``h`` the voxel edge.
    Headlights and ambient lights only (SceneError otherwise). ``even=True`` returns
    the even-l columns only (the layout of :func:`avrcl.core.sh.real_sh_even`).
    """
    terms = headlight_terms(scene)
    T, length, r, mat = _segment_inputs(tangents, lengths, radii, material_ids, h)
    if len(mat) and (mat.min() < 0 or mat.max() >= len(scene.materials)):
        raise ValueError(f"material ids must be in 0..{len(scene.materials) - 1}")
    area_w, ca_w, tau_w = segment_weights(length, r, mat, terms, h, order)
    cols = even_indices(order)
    l_of_col = sh_lm(n_coeffs(order))[0][cols]
    Y = real_sh_even(T, order) if len(T) else np.zeros((0, len(cols)))  # (nseg, nce)
    area = np.einsum("sc,sc->c", area_w[:, l_of_col], Y)
    ca = np.einsum("skc,sc->kc", ca_w[:, :, l_of_col], Y)
    tau = np.einsum("sc,sc->c", tau_w[:, l_of_col], Y)
    if even:
        return VoxelSeries(area, ca, tau)
    nc = n_coeffs(order)
    full = [np.zeros(nc), np.zeros((terms.channels, nc)), np.zeros(nc)]
    full[0][cols], full[1][:, cols], full[2][cols] = area, ca, tau
    return VoxelSeries(*full)


def headlight_voxel_functions(
    directions: np.ndarray,
    tangents: np.ndarray,
    lengths: np.ndarray,
    radii: np.ndarray,
    material_ids: np.ndarray,
    scene: Scene,
    h: float,
) -> VoxelSeries:
    """The exact functions behind :func:`funk_hecke_voxel`, at view ``directions`` (n, 3).

    Returns a :class:`VoxelSeries` whose arrays hold values per direction instead of
    coefficients: area (n,), colour_area (channels, n), optical_depth (n,).
    """
    terms = headlight_terms(scene)
    T, length, r, mat = _segment_inputs(tangents, lengths, radii, material_ids, h)
    V = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    V = V / np.linalg.norm(V, axis=1, keepdims=True)
    t = np.clip(V @ T.T, -1.0, 1.0)  # (n, nseg)
    s = np.sqrt(1.0 - t * t)
    A = 2.0 * r * length * s
    intensity = headlight_intensity(s, terms, mat[None, :])  # (ch, n, nseg)
    tau = -np.log1p(-np.minimum(A / (1.5 * h * h), MAX_SEGMENT_COVERAGE))
    return VoxelSeries(A.sum(axis=1), (intensity * A).sum(axis=2), tau.sum(axis=1))
