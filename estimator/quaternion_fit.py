"""The quaternion that maps measured body-frame vectors onto their earth values (compiled).

Marins et al. 2001, eqs. 20-23 (Gauss-Newton) and 24-26 (Newton): the residual
``epsilon(q) = y_E - M(q) y_S`` stacks, for gravity and the magnetic field, the earth value
minus the normalised measurement rotated into the earth frame (eq. 20), and is minimised over
the four quaternion components. ``M(q) v = q v q*`` is the homogeneous quadratic form, exact for
any q (not only unit q), so its Jacobian is linear in q and M(q) v = 1/2 J(q, v) q.

``fit`` is the one fit of the package: the filter's kernel runs it, and so do the paper tests
(through ``fit_quaternion``, a loop over problems for numpy callers).
Shapes of one problem: q (4,) wxyz, body and earth (2, 3) [gravity, field], weights (2,).
"""

from __future__ import annotations

import numpy as np

from margsuit.estimator import quaternion as quat
from margsuit.estimator.algebra import njit, njit_allocating, normalize, rotation_jacobian, solve_augmented

GAUSS_NEWTON_PRIOR = 1e-6  # mu: weight of |q - start|^2, keeps heading where it started without a field



# scratch of one fit: J in rows 0-5 with eps beside it in column 4 (eq. 20-22), J^T W J in rows
# 6-9 with J^T W eps beside it, a basis quaternion's J in rows 10-12
WORKSPACE_SHAPE = (16, 5)


@njit_allocating
def fit_workspace():
    """Scratch of one fit, WORKSPACE_SHAPE."""
    return np.empty(WORKSPACE_SHAPE)


@njit
def residual_and_jacobian(q, body, earth, work):
    """[J, eps] into work rows 0-5: eps = y_E - M(q) y_S (eq. 20) and J = d(M(q) y_S)/dq =
    -d eps/dq (eq. 22), gravity then field."""
    for m in range(2):
        rotation_jacobian(q, (body[m, 0], body[m, 1], body[m, 2]), work, 3 * m)
        for i in range(3):
            rotated = 0.0  # M(q) y = 1/2 J q
            for a in range(4):
                rotated += work[3 * m + i, a] * q[a]
            work[3 * m + i, 4] = earth[m, i] - 0.5 * rotated


@njit
def normal_equations(weights, work):
    """[J^T W J, J^T W eps] (eq. 23) into work rows 6-9, W = diag(weights[0] x3, weights[1] x3)."""
    for a in range(4):
        for b in range(5):
            total = 0.0  # in a register: work's rows could alias, each += would be a store
            for r in range(6):
                total += (weights[r // 3] * work[r, a]) * work[r, b]
            work[6 + a, b] = total


@njit
def gauss_newton_step(q, start, body, earth, weights, work):
    """q <- q + (J^T W J + mu I)^-1 (J^T W eps - mu (q - start))  (eq. 23, with a weak prior).

    q is free in norm (M(q) is homogeneous): the iteration converges to the stationary point of
    the unconstrained cost, whose direction is the best-fit rotation; normalise at the end."""
    residual_and_jacobian(q, body, earth, work)
    normal_equations(weights, work)
    for a in range(4):
        work[6 + a, a] += GAUSS_NEWTON_PRIOR
        work[6 + a, 4] -= GAUSS_NEWTON_PRIOR * (q[a] - start[a])
    solve_augmented(work, 6, 4)
    for a in range(4):
        q[a] += work[6 + a, 4]


@njit
def newton_step(q, body, earth, weights, work):
    """q <- q - (d2f/dq2)^-1 df/dq for f = 1/2 eps^T W eps, normalised (eqs. 24-26).

    M(q) v is quadratic in q, so d2(M v)_i / dq_a dq_b = J(e_b, v)[i, a]: the Hessian is
    J^T W J - sum_m w_m sum_i eps_m,i J(e_b, y_m)[i, a]."""
    residual_and_jacobian(q, body, earth, work)
    normal_equations(weights, work)
    for m in range(2):
        for b in range(4):
            basis = (1.0 if b == 0 else 0.0, 1.0 if b == 1 else 0.0, 1.0 if b == 2 else 0.0, 1.0 if b == 3 else 0.0)
            rotation_jacobian(basis, (body[m, 0], body[m, 1], body[m, 2]), work, 10)
            for i in range(3):
                for a in range(4):
                    work[6 + a, b] -= (weights[m] * work[3 * m + i, 4]) * work[10 + i, a]
    solve_augmented(work, 6, 4)
    stepped = normalize((q[0] + work[6, 4], q[1] + work[7, 4], q[2] + work[8, 4], q[3] + work[9, 4]))
    for a in range(4):
        q[a] = stepped[a]


@njit
def fit(q, start, body, earth, weights, iterations, newton, work):
    """q <- the fit of ``body`` onto ``earth`` after ``iterations`` Gauss-Newton (eq. 23) or Newton
    (eq. 26) steps from ``start`` (normalised first), normalised."""
    unit = normalize((start[0], start[1], start[2], start[3]))
    for a in range(4):
        q[a] = unit[a]
    for _ in range(iterations):
        if newton:
            newton_step(q, body, earth, weights, work)
        else:
            gauss_newton_step(q, start, body, earth, weights, work)
    unit = normalize((q[0], q[1], q[2], q[3]))
    for a in range(4):
        q[a] = unit[a]


@njit_allocating
def fit_many(starts, body, earth, weights, iterations, newton, out):
    """``fit`` of k problems: starts (k, 4), body and earth (k, 2, 3), weights (k, 2) -> out (k, 4)."""
    work = fit_workspace()
    for k in range(starts.shape[0]):
        fit(out[k], starts[k], body[k], earth[k], weights[k], iterations, newton, work)


@njit_allocating
def step_many(q, body, earth, weights, newton, out):
    """One step (not normalised for Gauss-Newton, prior at q itself) of k problems, for tests."""
    work = fit_workspace()
    for k in range(q.shape[0]):
        out[k] = q[k]
        if newton:
            newton_step(out[k], body[k], earth[k], weights[k], work)
        else:
            gauss_newton_step(out[k], q[k], body[k], earth[k], weights[k], work)


def _problems(q, body, earth, weights):
    k = np.shape(q)[0]
    as_array = lambda a, shape: np.ascontiguousarray(np.broadcast_to(np.asarray(a, dtype=float), shape))
    return as_array(q, (k, 4)), as_array(body, (k, 2, 3)), as_array(earth, (k, 2, 3)), as_array(weights, (k, 2))


def fit_quaternion(start, body, earth, weights, iterations: int = 4, method: str = "gauss-newton") -> np.ndarray:
    """``fit`` for numpy callers: k problems, start (k, 4), body, earth (k, 2, 3), weights (k, 2)."""
    if method not in ("gauss-newton", "newton"):
        raise ValueError(f"unknown fit method {method!r}")
    start, body, earth, weights = _problems(start, body, earth, weights)
    out = np.empty_like(start)
    fit_many(start, body, earth, weights, int(iterations), method == "newton", out)
    return out


def fit_step(q, body, earth, weights, method: str = "gauss-newton") -> np.ndarray:
    """One ``gauss_newton_step`` (not normalised) or ``newton_step`` of k problems from q (k, 4)."""
    q, body, earth, weights = _problems(q, body, earth, weights)
    out = np.empty_like(q)
    step_many(q, body, earth, weights, method == "newton", out)
    return out


def fit_residual(q, body, earth, weights) -> np.ndarray:
    """The cost sum_m w_m |y_E,m - M(q) y_S,m|^2 for unit q (k, 4), shape (k,)."""
    residual = np.asarray(earth) - quat.rotate(np.asarray(q)[:, None, :], np.asarray(body))
    return np.sum(np.asarray(weights) * np.sum(residual * residual, axis=-1), axis=-1)
