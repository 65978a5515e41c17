"""Small matrices for many filters at once, shaped (k, n, m) or filters-last (n, m, k).

A filter's result must not depend on how many filters share the call. Two kinds of kernels
keep that: elementwise arithmetic (every entry a fixed-order sum of that filter's own entries),
and per-filter kernels (stacked np.matmul, np.vecdot, LAPACK through np.linalg's gufuncs),
which run the same code on each filter's matrix whatever k is. A flat 2-D BLAS product over
all filters would not: its blocking can depend on k. Transcendental functions (exp, sin, ...)
are fed contiguous arrays: numpy's SIMD and scalar loops may differ in the last bit, and which
one runs can depend on the layout.
"""

from __future__ import annotations

import numpy as np

try:  # LAPACK's kernels behind np.linalg, without the wrapper's checks (~3 us a call at small k)
    from numpy.linalg import _umath_linalg as _lapack

    _lapack.cholesky_lo(np.eye(2)[None], signature="d->d")
    _lapack.solve(np.eye(2)[None], np.ones((1, 2, 1)), signature="dd->d")
except Exception:  # a numpy whose private module differs: the public wrappers, same kernels
    _lapack = None


def cholesky_lower(a: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Lower Cholesky factor of each (n, n) matrix of a stack; NaN for one that is not SPD.
    ``out``: an array of a's shape to write it into (saves an allocation at large k)."""
    if _lapack is not None:
        return _lapack.cholesky_lo(a, signature="d->d", out=out)
    try:
        lower = np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        lower = np.full_like(a, np.nan)
        for i in range(a.shape[0]):
            try:
                lower[i] = np.linalg.cholesky(a[i])
            except np.linalg.LinAlgError:
                pass
    if out is None:
        return lower
    out[...] = lower
    return out


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b for stacks (k, n, n), (k, n, m)."""
    if _lapack is not None:
        return _lapack.solve(a, b, signature="dd->d")
    return np.linalg.solve(a, b)


# without the invalid-value warning of a failed factorisation (errstate as a decorator: ~1 us less
# a call than the with-statement)
_cholesky_lower_quiet = np.errstate(invalid="ignore")(cholesky_lower)


def filters_last(a: np.ndarray) -> np.ndarray:
    """(k, n, m) -> contiguous (n, m, k): each entry of all filters is one contiguous vector."""
    return np.ascontiguousarray(a.transpose(*range(1, a.ndim), 0))


def filters_first(a: np.ndarray) -> np.ndarray:
    """(n, m, k) -> (k, n, m), a view."""
    return a.transpose(a.ndim - 1, *range(a.ndim - 1))


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a @ b for (k, n, m) and (k, m, p), summed over m in a fixed order."""
    a_last = filters_last(a)  # (n, m, k)
    b_last = filters_last(b)  # (m, p, k)
    result = a_last[:, 0, None, :] * b_last[None, 0, :, :]
    term = np.empty_like(result)
    for j in range(1, a_last.shape[1]):
        np.multiply(a_last[:, j, None, :], b_last[None, j, :, :], out=term)
        result += term
    return filters_first(result)


def cholesky_last(a: np.ndarray) -> np.ndarray:
    n = a.shape[0]
    lower = np.zeros_like(a)
    for j in range(n):
        diagonal = a[j, j]
        for p in range(j):
            diagonal = diagonal - lower[j, p] * lower[j, p]
        root = np.sqrt(np.maximum(diagonal, 1e-300))
        lower[j, j] = root
        if j + 1 < n:
            column = a[j + 1 :, j]
            for p in range(j):
                column = column - lower[j + 1 :, p] * lower[j, p]
            lower[j + 1 :, j] = column / root
    return lower


def forward_substitute_last(lower: np.ndarray, b: np.ndarray) -> np.ndarray:
    y = np.empty_like(b)
    for i in range(lower.shape[0]):
        total = b[i]
        for p in range(i):
            total = total - lower[i, p] * y[p]
        y[i] = total / lower[i, i]
    return y


def matvec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """a @ v for (k, n, m) and (k, m)."""
    result = a[:, :, 0] * v[:, None, 0]
    for j in range(1, a.shape[2]):
        result = result + a[:, :, j] * v[:, None, j]
    return result


def transpose(a: np.ndarray) -> np.ndarray:
    """Swap the last two axes."""
    return np.swapaxes(a, -1, -2)


def symmetrize(a: np.ndarray) -> np.ndarray:
    """(a + a^T) / 2, removes rounding asymmetry of a covariance."""
    return 0.5 * (a + transpose(a))


def solve_spd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve a x = b for symmetric positive definite a (k, n, n), b (k, n, m): Cholesky."""
    lower = cholesky_last(filters_last(a))
    y = forward_substitute_last(lower, filters_last(b))
    # backward: L^T x = y
    n = lower.shape[0]
    x = np.empty_like(y)
    for i in range(n - 1, -1, -1):
        total = y[i]
        for p in range(i + 1, n):
            total = total - lower[p, i] * x[p]
        x[i] = total / lower[i, i]
    return filters_first(x)


def solve_elimination(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve a x = b for a general (k, n, n), b (k, n, m): Gaussian elimination, row pivoting,
    elementwise over the filters (the Newton fit's solver; ``solve`` is LAPACK's)."""
    a = np.array(a, dtype=float)
    b = np.array(b, dtype=float)
    k, n = a.shape[0], a.shape[1]
    rows = np.arange(k)
    for column in range(n):
        pivot = column + np.argmax(np.abs(a[:, column:, column]), axis=1)
        for array in (a, b):
            top = array[rows, column].copy()
            array[rows, column] = array[rows, pivot]
            array[rows, pivot] = top
        diagonal = a[:, column, column]
        diagonal = np.where(np.abs(diagonal) > 1e-300, diagonal, 1e-300)
        for row in range(column + 1, n):
            factor = a[:, row, column] / diagonal
            a[:, row, :] = a[:, row, :] - factor[:, None] * a[:, column, :]
            b[:, row, :] = b[:, row, :] - factor[:, None] * b[:, column, :]
    x = np.empty_like(b)
    for i in range(n - 1, -1, -1):
        total = b[:, i, :]
        for p in range(i + 1, n):
            total = total - a[:, i, p, None] * x[:, p, :]
        diagonal = a[:, i, i]
        x[:, i, :] = total / np.where(np.abs(diagonal) > 1e-300, diagonal, 1e-300)[:, None]
    return x


def dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (k, 3) arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def norm3(a: np.ndarray) -> np.ndarray:
    """Row-wise Euclidean norm of (k, 3)."""
    return np.sqrt(dot3(a, a))


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (k, 3) arrays."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def normalize_quaternion(q: np.ndarray) -> np.ndarray:
    """Row-wise unit quaternion of (k, 4)."""
    length = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3])
    return q / length[:, None]


def dot4(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (k, 4) arrays."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2] + a[:, 3] * b[:, 3]


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """q * v * conj(q) for unit q (k, 4) and v (k, 3)."""
    w = q[:, 0:1]
    r = q[:, 1:]
    t = 2.0 * cross3(r, v)
    return v + w * t + cross3(r, t)


def rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """conj(q) * v * q for unit q (k, 4) and v (k, 3)."""
    w = q[:, 0:1]
    r = -q[:, 1:]
    t = 2.0 * cross3(r, v)
    return v + w * t + cross3(r, t)


# --- per-filter kernels: one numpy call for all filters ----------------------------------------
# np.matmul on stacks (k, n, m) and np.vecdot compute each filter's result with the same kernel
# whatever k is, as long as the inner strides are the same; every helper below feeds them arrays
# whose inner strides do not depend on k (tests/test_estimator_broad.py checks it bitwise).


def bilinear_tensor(form, n: int, m: int) -> np.ndarray:
    """T (n*m, out) with form(a, b) = (a outer b) @ T, read off a bilinear ``form`` on basis rows."""
    eye_n, eye_m = np.eye(n), np.eye(m)
    return np.stack([np.asarray(form(eye_n[i : i + 1], eye_m[j : j + 1]))[0].reshape(-1) for i in range(n) for j in range(m)])


def linear_tensor(form, n: int) -> np.ndarray:
    """T (n, out) with form(a) = a @ T, read off a linear ``form`` on basis rows."""
    eye_n = np.eye(n)
    return np.stack([np.asarray(form(eye_n[i : i + 1]))[0].reshape(-1) for i in range(n)])


def bilinear(a: np.ndarray, b: np.ndarray, tensor: np.ndarray) -> np.ndarray:
    """form(a, b) for rows a (k, n), b (k, m): one outer product, one stacked matmul, (k, out)."""
    outer = a[:, :, None] * b[:, None, :]
    return np.matmul(outer.reshape(a.shape[0], 1, -1), tensor)[:, 0]


def linear(a: np.ndarray, tensor: np.ndarray) -> np.ndarray:
    """form(a) for rows a (k, n), (k, out)."""
    return np.matmul(a[:, None, :], tensor)[:, 0]


def rows_dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of (k, n) arrays: one vecdot, a dot per filter."""
    return np.vecdot(a, b)


def rows_norm(a: np.ndarray) -> np.ndarray:
    """Row-wise Euclidean norm of (k, n)."""
    return np.sqrt(rows_dot(a, a))


def mat_vec(a: np.ndarray, v: np.ndarray) -> np.ndarray:
    """a @ v for (k, n, m) and (k, m): one vecdot, a dot per row of each filter's matrix."""
    return np.vecdot(a, v[:, None, :])


def unit_rows(q: np.ndarray) -> np.ndarray:
    """Rows scaled to unit length."""
    return q / rows_norm(q)[:, None]


def whiten_last(augmented: np.ndarray, n: int) -> np.ndarray:
    """L^-1 b for filters-last augmented [a | b] (n, n + m, k) with L L^T = a (SPD, symmetric).

    One right-looking elimination does the Cholesky factorisation and the forward substitution
    together, in place: row j divided by its pivot root is [L[j+1:, j]; (L^-1 b)[j]], and it
    is subtracted from the rows below as an outer product. Returns the (n, m, k) part."""
    for j in range(n):
        root = np.sqrt(np.maximum(augmented[j, j], 1e-300))
        row = augmented[j, j + 1 :] / root
        augmented[j, j + 1 :] = row
        if j + 1 < n:
            augmented[j + 1 : n, j + 1 :] -= row[: n - j - 1, None] * row[None, :]
    return augmented[:, n:]


AUGMENTED_DUMMY = 1e100  # the trailing diagonal of an augmented matrix: its Schur complement stays positive


def augmented_cholesky_rows(augmented: np.ndarray, n: int, out: np.ndarray | None = None) -> np.ndarray:
    """(L^-1 b)^T with L L^T = a (SPD) from augmented (k, n + m, n + m) whose lower triangle holds
    [[a, .], [b^T, AUGMENTED_DUMMY I]]: one LAPACK Cholesky per filter (the kernel of
    np.linalg.cholesky, the same whatever k) of the whole matrix, whose lower-left block is
    b^T L^-T (the trailing block is a dummy, never read). Returns that (k, m, n) block, a view
    of a new array. A filter whose a is not positive definite (or not finite) is factorised by
    ``whiten_last`` instead, alone, so the others keep the result they would have had.
    ``out``: an array of augmented's shape for the factor (the block returned is a view of it)."""
    lower = _cholesky_lower_quiet(augmented, out)  # a failed factorisation is NaN, handled below
    rows_block = lower[:, n:, :n]
    failed = np.isnan(lower[:, -1, -1])  # NaN anywhere reaches the last pivot
    if np.count_nonzero(failed):
        rows = np.flatnonzero(failed)
        a = augmented[rows, :n, :n]
        a = np.tril(a) + np.swapaxes(np.tril(a, -1), 1, 2)  # the lower triangle, as LAPACK reads it
        b = np.swapaxes(augmented[rows, n:, :n], 1, 2)
        whitened = whiten_last(filters_last(np.concatenate([a, b], axis=2)), n)  # (n, m, r)
        rows_block[rows] = whitened.transpose(2, 1, 0)
    return rows_block


def cholesky_whitened_rows(a: np.ndarray, b_last: np.ndarray) -> np.ndarray:
    """(L^-1 b)^T with L L^T = a (SPD) for a (k, n, n) and b given filters-last (n, m, k), (k, m, n),
    through ``augmented_cholesky_rows``."""
    k, n = a.shape[0], a.shape[1]
    m = b_last.shape[1]
    augmented = np.zeros((k, n + m, n + m))
    augmented[:, :n, :n] = a
    augmented[:, n:, :n] = b_last.transpose(2, 1, 0)
    augmented.reshape(k, -1)[:, (n + m + 1) * n :: n + m + 1] = AUGMENTED_DUMMY
    return augmented_cholesky_rows(augmented, n)


def cholesky_whiten(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """L^-1 b with L L^T = a (SPD) for a (k, n, n), b (k, n, m), as ``cholesky_whitened_rows``."""
    return cholesky_whitened_rows(a, filters_last(b)).transpose(0, 2, 1)
