"""Scalar quaternion and small-matrix helpers for the compiled filter (numba, no allocation).

Quaternions are 4-tuples (w, x, y, z), Hamilton product, scalar first, as in quaternion.py;
tests/test_quaternion.py holds each helper equal to its numpy counterpart there. Matrices are
float arrays written in place (``out``), sized by their shape.
"""

from __future__ import annotations

import math

import numba

# numpy semantics: x / 0 is inf or NaN, not an exception. The filter's steps allocate nothing, so
# they are compiled without numba's reference counting (_nrt=False): an array handed to a step
# that calls out (expm1, sin) would otherwise cost two atomic counts at every call, 10 % of the
# filter; a function that makes an array (np.empty) is ``njit_allocating``.
njit = numba.njit(cache=True, error_model="numpy", _nrt=False)
njit_allocating = numba.njit(cache=True, error_model="numpy")

# The filter passes whole arrays, row offsets and tuples between its functions rather than views
# made at every call (each is a struct built and, with reference counting, counted).


@njit
def multiply(p, q):
    """Hamilton product p * q of 4-tuples (quaternion.multiply)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


@njit
def conjugate(q):
    """[w, -x, -y, -z] (quaternion.conjugate)."""
    return (q[0], -q[1], -q[2], -q[3])


@njit
def dot4(p, q):
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2] + p[3] * q[3]


@njit
def normalize(q):
    """q / |q| (quaternion.normalize)."""
    length = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return (q[0] / length, q[1] / length, q[2] / length, q[3] / length)


@njit
def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit
def cross3(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@njit
def exp_half(rotation):
    """exp([0, rotation / 2]) for a rotation vector (rad): the increment q * exp(omega dt / 2)
    (quaternion.from_rotation_vector)."""
    angle = math.sqrt(dot3(rotation, rotation))
    half = 0.5 * angle
    # sin(angle / 2) / angle -> 1/2 - angle^2 / 48 near zero
    scale = 0.5 - angle * angle / 48.0 if angle < 1e-9 else math.sin(half) / angle
    return (math.cos(half), scale * rotation[0], scale * rotation[1], scale * rotation[2])


@njit
def rotation_matrix(q, out):
    """M(q) with M(q) v = q v q*, homogeneous in q (a rotation for unit q), into out (3, 3):
    (w^2 - r.r) I + 2 r r^T + 2 w [r]x (quaternion.to_matrix_unit)."""
    w, x, y, z = q
    diagonal = w * w - (x * x + y * y + z * z)
    out[0, 0] = diagonal + 2.0 * x * x
    out[0, 1] = 2.0 * x * y - 2.0 * w * z
    out[0, 2] = 2.0 * x * z + 2.0 * w * y
    out[1, 0] = 2.0 * y * x + 2.0 * w * z
    out[1, 1] = diagonal + 2.0 * y * y
    out[1, 2] = 2.0 * y * z - 2.0 * w * x
    out[2, 0] = 2.0 * z * x - 2.0 * w * y
    out[2, 1] = 2.0 * z * y + 2.0 * w * x
    out[2, 2] = diagonal + 2.0 * z * z


@njit
def matrix_vector(m, v):
    """m v for m (3, 3) and a 3-vector, as a tuple."""
    return (
        m[0, 0] * v[0] + m[0, 1] * v[1] + m[0, 2] * v[2],
        m[1, 0] * v[0] + m[1, 1] * v[1] + m[1, 2] * v[2],
        m[2, 0] * v[0] + m[2, 1] * v[1] + m[2, 2] * v[2],
    )


@njit
def transposed_matrix_vector(m, v):
    """m^T v for m (3, 3) and a 3-vector, as a tuple."""
    return (
        m[0, 0] * v[0] + m[1, 0] * v[1] + m[2, 0] * v[2],
        m[0, 1] * v[0] + m[1, 1] * v[1] + m[2, 1] * v[2],
        m[0, 2] * v[0] + m[1, 2] * v[1] + m[2, 2] * v[2],
    )


@njit
def rotation_jacobian(q, v, out, row):
    """d(M(q) v)/dq into out[row : row + 3, :4], columns d/dw, d/dx, d/dy, d/dz (Marins et al. eq. 22):
    d/dw = 2 (w v + r x v), d/dr = 2 [(r.v) I + r v^T - v r^T - w [v]x]. Linear in q, so that
    M(q) v = 1/2 J(q, v) q."""
    w = q[0]
    r = (q[1], q[2], q[3])
    r_cross_v = cross3(r, v)
    r_dot_v = dot3(r, v)
    for i in range(3):
        out[row + i, 0] = 2.0 * (w * v[i] + r_cross_v[i])
        for j in range(3):
            entry = r[i] * v[j] - v[i] * r[j]
            if i == j:
                entry = entry + r_dot_v
            out[row + i, 1 + j] = 2.0 * entry
    # - 2 w [v]x, [v]x = [[0, -v3, v2], [v3, 0, -v1], [-v2, v1, 0]]
    out[row + 0, 2] += 2.0 * w * v[2]
    out[row + 0, 3] -= 2.0 * w * v[1]
    out[row + 1, 1] -= 2.0 * w * v[2]
    out[row + 1, 3] += 2.0 * w * v[0]
    out[row + 2, 1] += 2.0 * w * v[1]
    out[row + 2, 2] -= 2.0 * w * v[0]


@njit
def from_matrix(m):
    """Unit quaternion (w >= 0) of a rotation matrix m (3, 3) (quaternion.from_matrix): the
    branch of the largest of [trace, m00, m11, m22], stable there."""
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    best, largest = 0, trace
    for i in range(3):
        if m[i, i] > largest:
            best, largest = i + 1, m[i, i]
    if best == 0:
        q = (1 + trace, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1])
    elif best == 1:
        q = (m[2, 1] - m[1, 2], 1 + 2 * m[0, 0] - trace, m[0, 1] + m[1, 0], m[0, 2] + m[2, 0])
    elif best == 2:
        q = (m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 + 2 * m[1, 1] - trace, m[1, 2] + m[2, 1])
    else:
        q = (m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 + 2 * m[2, 2] - trace)
    q = normalize(q)
    if q[0] < 0:
        return (-q[0], -q[1], -q[2], -q[3])
    return q


@njit
def coarse_quaternion(acc, mag, use_mag, matrix):
    """A closed-form q_E_S to start the fit from: up from the accelerometer, north from the
    horizontal magnetometer (TRIAD); without a usable field, heading from the sensor's x axis.
    ``matrix``: (3, 3) scratch."""
    acc_norm = math.sqrt(dot3(acc, acc))
    up = (acc[0] / acc_norm, acc[1] / acc_norm, acc[2] / acc_norm)
    east = cross3(mag, up)
    east_norm = math.sqrt(dot3(east, east))
    if use_mag and math.isfinite(east_norm) and east_norm > 1e-9:
        east = (east[0] / east_norm, east[1] / east_norm, east[2] / east_norm)
    else:  # any horizontal axis: the sensor x axis projected, or y when x is near vertical
        axis = (1.0, 0.0, 0.0) if abs(up[0]) < 0.9 else (0.0, 1.0, 0.0)
        along = dot3(axis, up)
        east = (axis[0] - along * up[0], axis[1] - along * up[1], axis[2] - along * up[2])
        east_norm = math.sqrt(dot3(east, east))
        east = (east[0] / east_norm, east[1] / east_norm, east[2] / east_norm)
    north = cross3(up, east)
    for j in range(3):  # the rows of R_E_S are the earth axes in sensor coordinates
        matrix[0, j] = east[j]
        matrix[1, j] = north[j]
        matrix[2, j] = up[j]
    return from_matrix(matrix)


# --- small dense matrices -----------------------------------------------------------------------


# Each entry is a sum in ascending order of its terms, started from 0.0; the loops run over the
# output columns innermost, so that the independent entries of a row go side by side (the same
# bits as one dot product per entry, without its chain of dependent additions).


@njit
def matmul(a, b, out):
    """out = a b."""
    for i in range(a.shape[0]):
        for j in range(b.shape[1]):
            out[i, j] = 0.0
        for p in range(a.shape[1]):
            factor = a[i, p]
            for j in range(b.shape[1]):
                out[i, j] += factor * b[p, j]


@njit
def matmul_transposed(a, b, out):
    """out = a b^T."""
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i, j] = 0.0
        for p in range(a.shape[1]):
            factor = a[i, p]
            for j in range(b.shape[0]):
                out[i, j] += factor * b[j, p]


@njit
def transposed_matmul(a, b, out):
    """out = a^T b."""
    for i in range(a.shape[1]):
        for j in range(b.shape[1]):
            out[i, j] = 0.0
    for p in range(a.shape[0]):
        for i in range(a.shape[1]):
            factor = a[p, i]
            for j in range(b.shape[1]):
                out[i, j] += factor * b[p, j]


@njit
def cholesky_lower(a):
    """a = L L^T in place, L in the lower triangle (the upper one is left as it was). A pivot
    below 1e-300 is clamped there (finite for a matrix that is not positive definite; NaN stays NaN)."""
    n = a.shape[0]
    for j in range(n):
        pivot = a[j, j]
        for p in range(j):
            pivot -= a[j, p] * a[j, p]
        if pivot < 1e-300:
            pivot = 1e-300
        root = math.sqrt(pivot)
        a[j, j] = root
        for i in range(j + 1, n):
            total = a[i, j]
            for p in range(j):
                total -= a[i, p] * a[j, p]
            a[i, j] = total / root


@njit
def forward_substitute(lower, b):
    """b <- L^-1 b in place, for each column of b (n, m) or for a vector b (n,)."""
    n = lower.shape[0]
    if b.ndim == 1:
        for i in range(n):
            total = b[i]
            for p in range(i):
                total -= lower[i, p] * b[p]
            b[i] = total / lower[i, i]
        return
    for i in range(n):
        for p in range(i):
            factor = lower[i, p]
            for column in range(b.shape[1]):
                b[i, column] -= factor * b[p, column]
        for column in range(b.shape[1]):
            b[i, column] /= lower[i, i]


@njit
def backward_substitute_transposed(lower, b):
    """b <- L^-T b in place, for each column of b (n, m)."""
    n = lower.shape[0]
    for column in range(b.shape[1]):
        for i in range(n - 1, -1, -1):
            total = b[i, column]
            for p in range(i + 1, n):
                total -= lower[p, i] * b[p, column]
            b[i, column] = total / lower[i, i]


@njit
def solve_augmented(a, first, n):
    """x <- A^-1 b for the augmented [A, b] in a[first : first + n, : n + 1], in place (x in
    column n): Gaussian elimination with row pivoting; a pivot below 1e-300 in magnitude is
    clamped there."""
    for column in range(n):
        pivot = column
        for row in range(column + 1, n):
            if abs(a[first + row, column]) > abs(a[first + pivot, column]):
                pivot = row
        if pivot != column:
            for j in range(n + 1):
                a[first + column, j], a[first + pivot, j] = a[first + pivot, j], a[first + column, j]
        diagonal = a[first + column, column]
        if abs(diagonal) <= 1e-300:
            diagonal = 1e-300
        for row in range(column + 1, n):
            factor = a[first + row, column] / diagonal
            for j in range(column, n + 1):
                a[first + row, j] -= factor * a[first + column, j]
    for i in range(n - 1, -1, -1):
        total = a[first + i, n]
        for p in range(i + 1, n):
            total -= a[first + i, p] * a[first + p, n]
        diagonal = a[first + i, i]
        if abs(diagonal) <= 1e-300:
            diagonal = 1e-300
        a[first + i, n] = total / diagonal
