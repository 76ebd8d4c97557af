"""avrcl's real SH coefficients in MRtrix3's SH image layout, and the area kernel's deconvolution.

MRtrix3 (3.0.x; ``docs/concepts/spherical_harmonics.rst``, ``core/math/SH.h``) stores an
SH image as a 4-D image of the even orders only, coefficient ``c_lm`` in volume
``l(l+1)/2 + m`` for ``l = 0, 2, ..., lmax`` and ``m = -l..l``, of the real orthonormal basis

* ``m < 0``: sqrt(2) Im Y_l^{-m}, ``m = 0``: Y_l^0, ``m > 0``: sqrt(2) Re Y_l^m,

with the complex Y_l^m carrying the Condon-Shortley phase. That is, function by
function, avrcl's basis (:mod:`avrcl.core.sh`: ``m > 0`` N P_l^m cos(m phi), ``m < 0``
N P_l^|m| sin(|m| phi), the same phase, the same sqrt(2)). The even columns of avrcl's
flat index ``l*l + l + m``, kept in order (:func:`avrcl.core.sh.even_indices`), put
(l, m) after the l(l-1)/2 even columns of lower l, at ``l(l-1)/2 + l + m = l(l+1)/2 + m``:
MRtrix's volume. So the map is a selection, with no sign, no ``(-1)^m`` and no sqrt(2)
(derivation in ``docs/export.md``; checked by brute force
against MRtrix's documented formula in ``tests/test_export.py``, and against MRtrix's
own ``sh2amp`` where MRtrix3 is installed). The odd orders, which MRtrix's images
cannot hold, are dropped; for the area channel they are zero up to the fit's rounding
(a line's projected area is the same from V and -V), and :func:`odd_share` says how much
was dropped.

``tod``: the area channel of a segment of length ``len``, radius ``r`` and unit tangent T
is ``A(V) = 2 r len sqrt(1 - (V.T)^2)`` (``avrcl.voxelize.funk_hecke``), whose
coefficients are ``2 pi g_l (2 r len) Y_lm(T)`` with ``g_l = int sqrt(1-t^2) P_l(t) dt``
(Funk-Hecke). Dividing band l by ``2 pi g_l`` (:func:`area_kernel`) gives
``sum_i 2 r_i len_i Y_lm(T_i)``: the SH projection of the segments' directions as
antipodal delta functions, each weighted by its silhouette area ``2 r len`` (for one
radius: ``2r`` times the length-weighted track orientation distribution), whose peaks
lie along the lines as those of ``tckmap -tod`` do.
"""

from __future__ import annotations

import numpy as np

from ..core.errors import SceneError
from ..core.sh import even_indices, n_coeffs, order_of, sh_lm
from ..voxelize.funk_hecke import power_moments

#: The MRtrix3 version whose ``sh2amp`` the layout was checked against (tests/test_export.py).
MRTRIX_VERSION_CHECKED = "3.0.3"


def mrtrix_lmax(order: int) -> int:
    """The largest even l <= ``order``: the lmax of the MRtrix image of an order-``order`` series."""
    if order < 0:
        raise SceneError(f"SH order must be >= 0, got {order}")
    return order - order % 2


def mrtrix_n_volumes(lmax: int) -> int:
    """Volumes of an MRtrix SH image of even ``lmax``: (lmax+1)(lmax+2)/2."""
    if lmax < 0 or lmax % 2:
        raise SceneError(f"an MRtrix SH image needs an even lmax >= 0, got {lmax}")
    return (lmax + 1) * (lmax + 2) // 2


def mrtrix_volume(l: int, m: int) -> int:  # noqa: E741 (l is the usual name)
    """MRtrix's volume index of (l, m), even l: l(l+1)/2 + m."""
    if l < 0 or l % 2 or abs(m) > l:
        raise SceneError(f"MRtrix SH volumes have even l >= 0 and |m| <= l, got l={l}, m={m}")
    return l * (l + 1) // 2 + m


def mrtrix_columns(lmax: int) -> np.ndarray:
    """avrcl's flat columns (int64, (N,)) that make MRtrix's volumes 0..N-1 for ``lmax``."""
    mrtrix_n_volumes(lmax)
    return np.asarray(even_indices(lmax), dtype=np.int64)


def to_mrtrix(coeffs: np.ndarray, lmax: int | None = None) -> np.ndarray:
    """avrcl coefficients (..., (L+1)^2) -> MRtrix volumes (..., N) up to even ``lmax``
    (default: the largest even l <= L), float64. Orders above ``lmax`` and odd orders
    are dropped."""
    c = np.asarray(coeffs, dtype=np.float64)
    order = order_of(c.shape[-1])
    lmax = mrtrix_lmax(order) if lmax is None else int(lmax)
    mrtrix_n_volumes(lmax)
    if lmax > order:
        pad = np.zeros((*c.shape[:-1], n_coeffs(lmax)))
        pad[..., : c.shape[-1]] = c
        c = pad
    return c[..., mrtrix_columns(lmax)]


def from_mrtrix(volumes: np.ndarray) -> np.ndarray:
    """MRtrix volumes (..., N) -> avrcl coefficients (..., (lmax+1)^2), odd orders zero."""
    v = np.asarray(volumes, dtype=np.float64)
    n = v.shape[-1]
    lmax = int(round((np.sqrt(8 * n + 1) - 3) / 2))
    if mrtrix_n_volumes(lmax) != n:
        raise SceneError(f"{n} volumes is not (lmax+1)(lmax+2)/2 for any even lmax")
    out = np.zeros((*v.shape[:-1], n_coeffs(lmax)))
    out[..., mrtrix_columns(lmax)] = v
    return out


def odd_share(coeffs: np.ndarray) -> float:
    """Share of the coefficients' energy (sum of squares, all voxels) in odd orders: what
    :func:`to_mrtrix` drops besides orders above its lmax (0 for no energy)."""
    c = np.asarray(coeffs, dtype=np.float64)
    ell, _ = sh_lm(c.shape[-1])
    total = float(np.sum(c * c))
    return float(np.sum(c[..., ell % 2 == 1] ** 2)) / total if total > 0 else 0.0


def area_kernel(lmax: int) -> np.ndarray:
    """``2 pi g_l`` per MRtrix volume (N,), g_l = int_{-1}^{1} sqrt(1-t^2) P_l(t) dt: the
    Funk-Hecke eigenvalue that takes a delta at T to the area kernel sqrt(1 - (V.T)^2)."""
    g = 2.0 * np.pi * power_moments(0.5, lmax)
    ell, _ = sh_lm(n_coeffs(lmax))
    return g[ell[mrtrix_columns(lmax)]]


def area_to_tod(volumes: np.ndarray) -> np.ndarray:
    """Area-channel MRtrix volumes (..., N) -> the silhouette-weighted orientation
    distribution ``sum 2 r len Y_lm(T)`` (module doc), float64."""
    v = np.asarray(volumes, dtype=np.float64)
    lmax = int(round((np.sqrt(8 * v.shape[-1] + 1) - 3) / 2))
    return v / area_kernel(lmax)
