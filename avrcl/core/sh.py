"""Real orthonormal spherical harmonics, projection, least-squares fit and truncation.

Convention (paper Eq. 18-23, checked by brute force in ``tests/test_sh.py``):
physics angles, ``theta`` from +z, ``phi`` from +x towards +y, and

* ``m > 0``:  Y_lm = N_lm P_l^m(cos theta) cos(m phi)
* ``m = 0``:  Y_l0 = N_l0 P_l^0(cos theta) / sqrt(2)
* ``m < 0``:  Y_lm = N_l|m| P_l^|m|(cos theta) sin(|m| phi)

with N_lm = sqrt((2l+1)/(2 pi) (l-|m|)!/(l+|m|)!). These are orthonormal as printed
(the integral of Y_lm^2 over the sphere is 1), so nothing departs from the paper's
normalisation. P_l^m carries the Condon-Shortley phase (-1)^m, exactly as the paper's
Eq. 21 (P_mm = (1-2m) sqrt(1-x^2) P_{m-1,m-1}) produces it; in terms of scipy's complex
``sph_harm_y`` (which also includes the phase): Y_lm = sqrt(2) Re Y_l^m for m > 0,
Y_l^0 for m = 0 and sqrt(2) Im Y_l^|m| for m < 0.

Flat index: ``i = l*l + l + m``, so order ``L`` has ``(L+1)**2`` coefficients. The
even-order basis (:func:`real_sh_even`) keeps the columns of even ``l`` in the same
relative order (:func:`even_indices`).

Evaluation is from Cartesian unit vectors: r^m e^{i m phi} = (x + i y)^m by a complex
recurrence, and the normalised associated Legendre functions divided by
sin(theta)^m by the standard stable three-term recurrence, so nothing divides by
sin(theta) (no NaN at the poles) and nothing overflows up to order 64.
"""

from __future__ import annotations

import functools
from typing import Literal

import numpy as np

from .sphere import hemisphere, octahedron_samples

#: Highest order the numerics here support (tested against scipy to order 40). A job asks
#: for at most avrcl.core.scene.MAX_SH_ORDER, the bound every renderer supports.
MAX_ORDER = 64


def sh_index(l: int, m: int) -> int:  # noqa: E741 (l is the paper's name)
    """Flat column index of (l, m), ``l*l + l + m``."""
    if l < 0 or abs(m) > l:
        raise ValueError(f"need l >= 0 and |m| <= l, got l={l}, m={m}")
    return l * l + l + m


def n_coeffs(order: int) -> int:
    """Number of coefficients up to and including order ``order``: (order+1)**2."""
    return (order + 1) ** 2


def sh_lm(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(l, m) integer arrays of the first ``n`` flat indices."""
    i = np.arange(n)
    ell = np.floor(np.sqrt(i)).astype(np.int64)
    # floor(sqrt) of a perfect square can land one low in floating point; fix it up.
    ell += (ell + 1) ** 2 <= i
    ell -= ell * ell > i
    return ell, i - ell * ell - ell


def order_of(nc: int) -> int:
    """The order L with (L+1)**2 == nc; raises if nc is not a full square."""
    L = int(round(np.sqrt(nc))) - 1
    if (L + 1) ** 2 != nc:
        raise ValueError(f"{nc} coefficients is not (order+1)**2 for any order")
    return L


@functools.cache
def _even_indices(order: int) -> np.ndarray:
    ell, _ = sh_lm(n_coeffs(order))
    idx = np.flatnonzero(ell % 2 == 0)
    idx.setflags(write=False)
    return idx


def even_indices(order: int) -> np.ndarray:
    """Columns of the full order-``order`` basis with even l (read-only int64 array)."""
    return _even_indices(int(order))


def n_coeffs_even(order: int) -> int:
    """Number of even-l coefficients up to ``order``."""
    return len(even_indices(order))


@functools.cache
def legendre_constants(order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Recurrence constants for the normalised Legendre functions over sin^m.

    With Q_l^m = sqrt((2l+1)/(4 pi) (l-m)!/(l+m)!) P_l^m / sin(theta)^m:
    Q_m^m = -sqrt((2m+1)/(2m)) Q_{m-1}^{m-1},  Q_{m+1}^m = sqrt(2m+3) x Q_m^m,
    Q_l^m = a_lm (x Q_{l-1}^m - b_lm Q_{l-2}^m).

    Returns ``(a, b, qmm)``: ``a``, ``b`` (order+1, order+1) float64 indexed ``[l, m]``
    (zero where unused), ``qmm`` (order+1,) the Q_m^m. Cached per order and shared
    with the CPU evaluation and the kernels' tables: do not modify them.
    """
    L = order + 1
    a = np.zeros((L, L))
    b = np.zeros((L, L))
    for m in range(L):
        for l in range(m + 2, L):  # noqa: E741
            a[l, m] = np.sqrt((4.0 * l * l - 1.0) / (l * l - m * m))
            b[l, m] = np.sqrt(((l - 1.0) ** 2 - m * m) / (4.0 * (l - 1.0) ** 2 - 1.0))
    qmm = np.empty(L)
    qmm[0] = np.sqrt(1.0 / (4.0 * np.pi))
    for m in range(1, L):
        qmm[m] = -np.sqrt((2.0 * m + 1.0) / (2.0 * m)) * qmm[m - 1]
    return a, b, qmm


def real_sh(directions: np.ndarray, order: int) -> np.ndarray:
    """Real orthonormal SH up to ``order`` at unit ``directions`` (n, 3): (n, (order+1)**2).

    Directions are normalised here, so any non-zero vectors are accepted.
    """
    return _real_sh(directions, order, even_only=False)


def real_sh_even(directions: np.ndarray, order: int) -> np.ndarray:
    """Even-l columns only, (n, len(even_indices(order))), equal to real_sh[:, even_indices]."""
    return _real_sh(directions, order, even_only=True)


def _real_sh(directions: np.ndarray, order: int, even_only: bool) -> np.ndarray:
    order = int(order)
    if not 0 <= order <= MAX_ORDER:
        raise ValueError(f"SH order must be in 0..{MAX_ORDER}, got {order}")
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(norm == 0) or not np.all(np.isfinite(norm)):
        raise ValueError("directions must be finite and non-zero")
    d = d / norm
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    n = len(d)
    a, b, qmm = legendre_constants(order)
    full = np.empty((n, n_coeffs(order)))
    sqrt2 = np.sqrt(2.0)
    # c + i s = (x + i y)^m = sin(theta)^m e^{i m phi}
    c = np.ones(n)
    s = np.zeros(n)
    for m in range(order + 1):
        if m > 0:
            c, s = x * c - y * s, x * s + y * c
        q_prev2 = np.full(n, qmm[m])  # Q_m^m
        q_prev1 = None
        for l in range(m, order + 1):  # noqa: E741
            if l == m:
                q = q_prev2
            elif l == m + 1:
                q = np.sqrt(2.0 * m + 3.0) * z * q_prev2
                q_prev1 = q
            else:
                q = a[l, m] * (z * q_prev1 - b[l, m] * q_prev2)
                q_prev2, q_prev1 = q_prev1, q
            base = l * l + l
            if m == 0:
                full[:, base] = q
            else:
                full[:, base + m] = sqrt2 * q * c
                full[:, base - m] = sqrt2 * q * s
    if even_only:
        return np.ascontiguousarray(full[:, even_indices(order)])
    return full


# --------------------------------------------------------------------------------
# Projection, least squares, evaluation


def projection_matrix(basis: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Eq. 24 as a matrix: (n, nc) = basis * weights, so coeffs = values @ matrix."""
    return np.asarray(basis, dtype=np.float64) * np.asarray(weights, dtype=np.float64)[:, None]


def lstsq_matrix(basis: np.ndarray, weights: np.ndarray, rcond: float | None = None) -> np.ndarray:
    """Weighted least-squares operator (n, nc): coeffs = values @ matrix.

    Minimises sum_i w_i (f_i - sum_j c_j B_ij)^2; with fewer samples than
    coefficients the pseudo-inverse gives the minimum-norm solution.
    """
    sw = np.sqrt(np.asarray(weights, dtype=np.float64))
    B = np.asarray(basis, dtype=np.float64) * sw[:, None]
    pinv = np.linalg.pinv(B, rcond=1e-12 if rcond is None else rcond)  # (nc, n)
    return (pinv * sw[None, :]).T.copy()


def _apply(values: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    if v.shape[-1] != matrix.shape[0]:
        raise ValueError(f"values have {v.shape[-1]} samples, the basis {matrix.shape[0]}")
    lead = v.shape[:-1]
    return (v.reshape(-1, v.shape[-1]) @ matrix).reshape(*lead, matrix.shape[1])


def project(
    values: np.ndarray,
    basis: np.ndarray,
    weights: np.ndarray,
    *,
    matrix: np.ndarray | None = None,
) -> np.ndarray:
    """Laplace-series coefficients by quadrature (Eq. 24): values (..., n) -> (..., nc).

    ``matrix`` from :func:`projection_matrix` (or :func:`fit_matrix`) skips rebuilding it.
    """
    return _apply(values, projection_matrix(basis, weights) if matrix is None else matrix)


def lstsq_fit(
    values: np.ndarray,
    basis: np.ndarray,
    weights: np.ndarray,
    *,
    matrix: np.ndarray | None = None,
) -> np.ndarray:
    """Weighted least-squares coefficients: values (..., n) -> (..., nc).

    ``matrix`` from :func:`lstsq_matrix` (or :func:`fit_matrix`) skips the pseudo-inverse.
    """
    return _apply(values, lstsq_matrix(basis, weights) if matrix is None else matrix)


def evaluate(coeffs: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Series values at the basis' directions: coeffs (..., nc), basis (n, nc) -> (..., n)."""
    c = np.asarray(coeffs, dtype=np.float64)
    return (c.reshape(-1, c.shape[-1]) @ np.asarray(basis).T).reshape(*c.shape[:-1], basis.shape[0])


@functools.lru_cache(maxsize=32)
def fit_matrix(
    subdivisions: int,
    order: int,
    fit: Literal["project", "lstsq"] = "project",
    even: bool = False,
) -> np.ndarray:
    """Cached read-only fitting operator (n, nc) for octahedron samples.

    ``even``: samples are the :func:`avrcl.core.sphere.hemisphere` (doubled weights) and the
    basis holds even orders only, valid for functions even in V.
    """
    full = octahedron_samples(subdivisions)
    samples = hemisphere(full) if even else full
    basis = (real_sh_even if even else real_sh)(samples.directions, order)
    if fit == "project":
        m = projection_matrix(basis, samples.weights)
    elif fit == "lstsq":
        m = lstsq_matrix(basis, samples.weights)
    else:
        raise ValueError(f"fit must be 'project' or 'lstsq', got {fit!r}")
    m.setflags(write=False)
    return m


def orthonormality_error(subdivisions: int, order: int) -> float:
    """max |B^T W B - I| of the order-``order`` basis under octahedron quadrature."""
    s = octahedron_samples(subdivisions)
    B = real_sh(s.directions, order)
    G = (B * s.weights[:, None]).T @ B
    return float(np.max(np.abs(G - np.eye(len(G)))))


# --------------------------------------------------------------------------------
# Nonlinear approximation (coefficient truncation)


def truncate(coeffs: np.ndarray, tolerance: float, max_coeffs: int | None = None,
             columns: np.ndarray | None = None) -> np.ndarray:
    """Which coefficients to keep: a boolean mask shaped like ``coeffs`` (..., nc).

    Per row, the smallest-|C| coefficients are discarded while the discarded energy
    sum |C|^2 stays <= ``tolerance`` times the row's total energy; then at most
    ``max_coeffs`` of the largest survivors are kept (the cap wins over the tolerance).
    Ties are broken by the lower flat index being discarded first. A row of zeros
    keeps nothing.

    ``columns``: the only flat indices that may be non-zero (say the even orders of a
    function even in V); the others must be exactly zero (ValueError otherwise) and
    are not sorted at all. The mask is the same as without ``columns``: zeros are
    always discarded first and add exactly nothing to the sums.
    """
    if not 0.0 <= tolerance < 1.0:
        raise ValueError(f"tolerance must be in [0, 1), got {tolerance}")
    if max_coeffs is not None and max_coeffs < 0:
        raise ValueError(f"max_coeffs must be >= 0, got {max_coeffs}")
    c = np.asarray(coeffs, dtype=np.float64)
    if columns is not None:
        cols = np.asarray(columns, dtype=np.intp)
        others = np.ones(c.shape[-1], bool)
        others[cols] = False
        if np.any(c[..., others]):
            raise ValueError("coefficients outside `columns` must be zero")
        return _truncate(c, tolerance, max_coeffs, cols)
    return _truncate(c, tolerance, max_coeffs, None)


#: Rows truncated at once: the temporaries (sorted energies, sums, masks) then stay
#: in cache and in reused heap memory; whole-block arrays of tens of MB are slower,
#: most of it first-touch page faults (docs/performance.md, "Design measurements").
TRUNCATE_ROWS = 2048


def _truncate(c: np.ndarray, tolerance: float, max_coeffs: int | None, cols: np.ndarray | None) -> np.ndarray:
    """:func:`truncate` of float64 ``c``, in chunks of rows, on columns ``cols`` (all if None)."""
    nc = c.shape[-1]
    flat = c.reshape(-1, nc)
    mask = np.zeros(flat.shape, dtype=bool) if cols is not None else np.empty(flat.shape, dtype=bool)
    for i in range(0, len(flat), TRUNCATE_ROWS):
        part = flat[i : i + TRUNCATE_ROWS]
        if cols is None:
            mask[i : i + TRUNCATE_ROWS] = _truncate_rows(part, tolerance, max_coeffs, nc)
        else:
            mask[i : i + TRUNCATE_ROWS, cols] = _truncate_rows(part[:, cols], tolerance, max_coeffs, nc)
    return mask.reshape(c.shape)


def _truncate_rows(c: np.ndarray, tolerance: float, max_coeffs: int | None, terms: int) -> np.ndarray:
    """:func:`_truncate` of (rows, nc)."""
    return truncate_rows_counts(c, tolerance, max_coeffs, terms)[0]


def truncate_rows_counts(c: np.ndarray, tolerance: float, max_coeffs: int | None,
                         terms: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_truncate` of float64 (rows, nc) ``c``, and the coefficients each row keeps.

    Each step is a pass over the rows' sorted energies or one value per row; the
    threshold's ties are found from the sorted row (the entry after the threshold is
    equal to it) instead of comparing and counting every entry, and the kept counts
    follow from the number dropped, so packing needs no count of its own.
    """
    shape = c.shape
    nc = shape[-1]
    e = (c * c).reshape(-1, nc)
    if nc == 0 or len(e) == 0:
        return np.zeros(shape, dtype=bool), np.zeros(len(e), dtype=np.int64)
    # Sorting values (not indices) and thresholding is ~2x faster than an argsort
    # and gives the same mask: the stable order only matters among equal energies.
    es = np.sort(e, axis=1)  # ascending energy (NaN last)
    # Running sums column by column, in the sorted array's transpose (contiguous rows of
    # one column each): the same additions in the same order as np.cumsum(es, axis=1),
    # an accumulate being sequential, and the budget's comparisons and their counts
    # are contiguous passes too (the 10^7 dark-current scene's largest blocks: 10.5 -> 9.0 ms).
    est = np.ascontiguousarray(es.T)
    cum = np.empty_like(est)
    cum[0] = est[0]
    for j in range(1, nc):
        np.add(cum[j - 1], est[j], out=cum[j])
    total = cum[-1]
    # Shrink the budget by the worst-case rounding of a sum of nc non-negative terms,
    # so that the bound holds for the discarded energy summed in any order.
    budget = tolerance * total * (1.0 - 4.0 * terms * np.finfo(np.float64).eps)
    fits = cum <= budget  # per row: True up to n_drop, False after (the sums only grow)
    n_drop = np.add.reduce(fits, axis=0, dtype=np.intp)
    if max_coeffs is not None:
        n_drop = np.maximum(n_drop, nc - int(max_coeffs))
    rows = np.arange(len(e))
    thr = np.where(n_drop > 0, es[rows, np.maximum(n_drop - 1, 0)], -np.inf)
    mask = e > thr[:, None]
    # Some entries equal to the threshold stay (the first, lowest flat index, ones go)
    # exactly where the sorted entry after the dropped ones equals it: rare.
    partial = np.flatnonzero((n_drop > 0) & (n_drop < nc) & (es[rows, np.minimum(n_drop, nc - 1)] <= thr))
    counts = nc - n_drop
    if len(partial):
        ep, tp = e[partial], thr[partial, None]
        t = ep == tp
        drop_tied = n_drop[partial] - np.sum(ep < tp, axis=1)
        mask[partial] |= t & (np.cumsum(t, axis=1) > drop_tied[:, None])
    # Rows with a tie kept, or with a non-finite entry (never kept if NaN): counted.
    odd = np.union1d(partial, np.flatnonzero(~np.isfinite(total)))
    if len(odd):
        counts[odd] = np.count_nonzero(mask[odd], axis=1)
    return mask.reshape(shape), counts


def compress(coeffs: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Kept coefficients as CSR rows: (offsets (rows+1,), indices (nnz,) int32, values (nnz,)).

    Rows are the flattened leading dimensions of ``coeffs`` (..., nc); within a row
    the indices increase.
    """
    c = np.asarray(coeffs).reshape(-1, np.shape(coeffs)[-1])
    m = np.asarray(mask, dtype=bool).reshape(c.shape)
    counts = m.sum(axis=1)
    offsets = np.zeros(len(c) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    rows, cols = np.nonzero(m)
    return offsets, cols.astype(np.int32), c[rows, cols]


def expand(offsets: np.ndarray, indices: np.ndarray, values: np.ndarray, nc: int) -> np.ndarray:
    """Inverse of :func:`compress`: dense (rows, nc), zeros where nothing was kept."""
    rows = len(offsets) - 1
    out = np.zeros((rows, nc), dtype=np.asarray(values).dtype)
    row_of = np.repeat(np.arange(rows), np.diff(offsets))
    out[row_of, indices] = values
    return out
