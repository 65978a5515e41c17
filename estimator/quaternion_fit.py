"""The quaternion that maps measured body-frame vectors onto their earth values.

Marins et al. 2001, eqs. 20-23 (Gauss-Newton) and 24-26 (Newton): the residual
``epsilon(q) = y_E - M(q) y_S`` stacks, for gravity and the magnetic field, the earth value
minus the normalised measurement rotated into the earth frame, and is minimised over the four
quaternion components. ``M(q) v = q v q*`` is written as the homogeneous quadratic form, so it is
exact for any q (not only unit q) and its Jacobian is linear in q.

All arrays are batched over filters: q (k, 4) wxyz, vectors (k, m, 3), weights (k, m).
"""

from __future__ import annotations

import numpy as np

from margsuit.estimator import quaternion as quat
from margsuit.estimator import smallmatrix as sm

GRAVITY_EARTH = np.array([0.0, 0.0, 1.0])  # normalised specific force at rest, ENU (up)


def rotate_homogeneous(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """q v q* = (w^2 - r.r) v + 2 (r.v) r + 2 w (r x v), for any q (k, 4), v (k, 3)."""
    w = q[:, 0]
    r = q[:, 1:]
    return (w * w - sm.dot3(r, r))[:, None] * v + 2.0 * sm.dot3(r, v)[:, None] * r + 2.0 * w[:, None] * sm.cross3(r, v)


def rotation_jacobian(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """d(q v q*)/dq, shape (k, 3, 4): columns d/dw, d/dx, d/dy, d/dz."""
    w = q[:, 0]
    r = q[:, 1:]
    k = q.shape[0]
    jacobian = np.empty((k, 3, 4))
    # d/dw = 2 (w v + r x v)
    jacobian[:, :, 0] = 2.0 * (w[:, None] * v + sm.cross3(r, v))
    # d/dr = 2 [(r.v) I + r v^T - v r^T - w [v]x]
    r_dot_v = sm.dot3(r, v)
    for i in range(3):
        for j in range(3):
            entry = r[:, i] * v[:, j] - v[:, i] * r[:, j]
            if i == j:
                entry = entry + r_dot_v
            jacobian[:, i, 1 + j] = 2.0 * entry
    # - 2 w [v]x, [v]x = [[0, -v3, v2], [v3, 0, -v1], [-v2, v1, 0]]
    jacobian[:, 0, 2] += 2.0 * w * v[:, 2]
    jacobian[:, 0, 3] -= 2.0 * w * v[:, 1]
    jacobian[:, 1, 1] -= 2.0 * w * v[:, 2]
    jacobian[:, 1, 3] += 2.0 * w * v[:, 0]
    jacobian[:, 2, 1] += 2.0 * w * v[:, 1]
    jacobian[:, 2, 2] -= 2.0 * w * v[:, 0]
    return jacobian


def _normal_equations(q, body, earth, weights):
    """Residual terms of the weighted problem: J^T W J (k, 4, 4), J^T W eps (k, 4), and the
    per-vector residuals and Jacobians (eq. 21-22)."""
    normal = np.zeros((q.shape[0], 4, 4))
    gradient = np.zeros((q.shape[0], 4))
    residuals, jacobians = [], []
    for m in range(body.shape[1]):
        residual = earth[:, m] - rotate_homogeneous(q, body[:, m])  # eps = y_E - M(q) y_S  (eq. 20)
        jacobian = rotation_jacobian(q, body[:, m])  # d(M(q) y_S)/dq = -d eps/dq  (eq. 22)
        weight = weights[:, m]
        jacobian_t = sm.transpose(jacobian)
        normal = normal + weight[:, None, None] * sm.matmul(jacobian_t, jacobian)
        gradient = gradient + weight[:, None] * sm.matvec(jacobian_t, residual)
        residuals.append(residual)
        jacobians.append(jacobian)
    return normal, gradient, residuals, jacobians


def gauss_newton_step(q, body, earth, weights, prior=None, prior_weight=0.0):
    """One Gauss-Newton step, eq. 23: q <- q + (J^T W J)^-1 J^T W eps (not normalised).

    q is free in norm (M(q) is homogeneous), so the iteration converges to the stationary point of
    the unconstrained cost, whose direction is the best-fit rotation; normalise once at the end.

    ``prior`` (k, 4) with ``prior_weight`` adds prior_weight * |q - prior|^2 to the cost: it keeps
    the problem well posed when a vector is missing (weight 0), e.g. heading without magnetometer.
    """
    normal, gradient, _, _ = _normal_equations(q, body, earth, weights)
    if prior is not None and prior_weight > 0.0:
        normal = normal + prior_weight * np.eye(4)[None]
        gradient = gradient - prior_weight * (q - prior)
    step = sm.solve_spd(normal, gradient[:, :, None])[:, :, 0]
    return q + step


def newton_step(q, body, earth, weights):
    """One Newton step, eqs. 24-26: q <- q - (d2f/dq2)^-1 df/dq for f = 1/2 eps^T W eps, normalised.

    M(q) v is quadratic in q, so d2(M v)_i/dq_a dq_b is the Jacobian of the basis quaternion e_b.
    """
    normal, gradient, residuals, _ = _normal_equations(q, body, earth, weights)
    hessian = normal.copy()  # J^T W J - sum_i w_i eps_i d2(M v)_i/dq2
    basis = np.eye(4)
    for m in range(body.shape[1]):
        weight = weights[:, m]
        for b in range(4):
            basis_jacobian = rotation_jacobian(np.broadcast_to(basis[b], q.shape), body[:, m])  # (k, 3, 4)
            for i in range(3):
                hessian[:, :, b] = hessian[:, :, b] - (weight * residuals[m][:, i])[:, None] * basis_jacobian[:, i, :]
    step = sm.solve_elimination(hessian, gradient[:, :, None])[:, :, 0]
    return sm.normalize_quaternion(q + step)


def fit_residual(q, body, earth, weights) -> np.ndarray:
    """The cost sum_m w_m |y_E,m - M(q) y_S,m|^2 for unit q, shape (k,)."""
    total = np.zeros(q.shape[0])
    for m in range(body.shape[1]):
        residual = earth[:, m] - sm.rotate(q, body[:, m])
        total = total + weights[:, m] * sm.dot3(residual, residual)
    return total


def fit_quaternion(q_start, body, earth, weights, iterations: int = 4, method: str = "gauss-newton"):
    """Iterate Gauss-Newton (eq. 23) or Newton (eq. 26) ``iterations`` times from ``q_start``."""
    q = sm.normalize_quaternion(np.asarray(q_start, dtype=float))
    step = gauss_newton_step if method == "gauss-newton" else newton_step
    for _ in range(iterations):
        q = step(q, body, earth, weights)
    return sm.normalize_quaternion(q)


def magnetic_earth_reference(dip: np.ndarray) -> np.ndarray:
    """Normalised earth field in ENU with magnetic north: [0, cos dip, -sin dip], dip (k,) rad."""
    dip = np.asarray(dip, dtype=float)
    return np.stack([np.zeros_like(dip), np.cos(dip), -np.sin(dip)], axis=-1)


def coarse_quaternion(acc: np.ndarray, mag: np.ndarray | None) -> np.ndarray:
    """A closed-form start for the fit: up from the accelerometer, north from the horizontal
    magnetometer (TRIAD); yaw zero when mag is None or a row is not finite. (k, 4) q_E_S."""
    up = acc / sm.norm3(acc)[:, None]
    if mag is None:
        mag = np.full_like(acc, np.nan)
    east = sm.cross3(mag, up)
    east_norm = sm.norm3(east)
    usable = np.isfinite(east_norm) & (east_norm > 1e-9)
    # without a magnetometer: any horizontal axis, the sensor x axis projected if possible
    x_axis = np.where(np.abs(up[:, 0:1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    fallback = x_axis - sm.dot3(x_axis, up)[:, None] * up
    east = np.where(usable[:, None], east / np.where(usable, east_norm, 1.0)[:, None], fallback / sm.norm3(fallback)[:, None])
    north = sm.cross3(up, east)
    # the rows of R_E_S are the earth axes in sensor coordinates
    matrix_e_s = np.stack([east, north, up], axis=1)
    return quat.from_matrix(matrix_e_s)
