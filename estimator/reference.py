"""The paper's filter in plain numpy, one filter, one sample a step: the reference a reader holds
against Marins et al. (IROS 2001), and the compiled kernel against it (tests/test_estimator_paper.py).

Second approach with the paper's options (``PAPER_PARAMS``, Euler or exact integration,
Gauss-Newton or Newton): prediction (eqs. 9-15), the quaternion fit (eqs. 20-23, the package's
one fit, quaternion_fit), the update with H = I written as K = P- (P- + R)^-1. Every sample must
be usable (finite gyro and accelerometer); the real-sensor options are the kernel's alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from margsuit.estimator import quaternion as quat
from margsuit.estimator.marins import LARGE_DEVIATION, PAPER_PARAMS, MarinsParams
from margsuit.estimator.quaternion_fit import fit_quaternion

# the options the reference implements; every other field must keep the paper's value
REFERENCE_OPTIONS = ("rate_time_constant", "rate_deviation", "gyroscope_noise", "quaternion_noise", "initial_rate_deviation",
                     "initial_quaternion_deviation", "fit_method", "fit_iterations", "initial_fit_iterations", "exact_integration",
                     "magnetic_dip", "magnetometer_weight")


def triad(acc: np.ndarray, mag: np.ndarray | None) -> np.ndarray:
    """q_E_S from up (accelerometer) and north (horizontal field); heading from the sensor's x axis without a field."""
    up = acc / np.linalg.norm(acc)
    east = None if mag is None else np.cross(mag, up)
    if east is None or not np.linalg.norm(east) > 1e-9:
        axis = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        east = axis - (axis @ up) * up
    east = east / np.linalg.norm(east)
    return quat.from_matrix(np.stack([east, np.cross(up, east), up]))  # rows: earth axes in S


class PaperFilter:
    """One Marins filter (second approach); ``update`` takes one sample."""

    def __init__(self, params: MarinsParams = PAPER_PARAMS) -> None:
        changed = [f.name for f in dataclasses.fields(MarinsParams) if f.name not in REFERENCE_OPTIONS and getattr(params, f.name) != getattr(PAPER_PARAMS, f.name)]
        if changed:
            raise ValueError(f"the reference has only the paper's options, not {', '.join(changed)}")
        self.params = params
        self.x: np.ndarray | None = None  # [rate (rad/s), q_E_S wxyz]
        self.covariance: np.ndarray | None = None

    def update(self, gyr, acc, mag, dt: float, mag_valid: bool) -> tuple[np.ndarray, np.ndarray, float]:
        """One sample; returns q_E_S (4,), rate (3,) rad/s, trace(P)."""
        gyr, acc, mag = (np.asarray(v, dtype=float) for v in (gyr, acc, mag))
        if not (np.isfinite(gyr).all() and np.isfinite(acc).all()):
            raise ValueError("the reference takes usable samples only")
        mag_usable = bool(mag_valid) and np.isfinite(mag).all() and mag @ mag > 1e-18
        if self.x is None:
            self.initialise(gyr, acc, mag, mag_usable)
        else:
            x_predicted, covariance = self.predict(dt)
            self.x, self.covariance = self.correct(x_predicted, covariance, gyr, acc, mag, mag_usable)
        return self.x[3:].copy(), self.x[:3].copy(), float(np.trace(self.covariance))

    def fit(self, start, acc, mag, mag_usable, iterations) -> np.ndarray:
        """The quaternion mapping measured up and field onto the earth's (eqs. 20-23 or 24-26)."""
        p = self.params
        body = np.stack([acc / np.linalg.norm(acc), mag / np.linalg.norm(mag) if mag_usable else np.zeros(3)])
        earth = np.array([[0.0, 0.0, 1.0], [0.0, np.cos(p.magnetic_dip), -np.sin(p.magnetic_dip)]])  # ENU, magnetic north
        weights = np.array([1.0, p.magnetometer_weight if mag_usable else 0.0])
        return fit_quaternion(start[None], body[None], earth[None], weights[None], iterations, p.fit_method)[0]

    def initialise(self, gyr, acc, mag, mag_usable) -> None:
        """First sample: the fit from a closed-form start; P0 diagonal."""
        p = self.params
        q = self.fit(triad(acc, mag if mag_usable else None), acc, mag, mag_usable, p.initial_fit_iterations)
        self.x = np.concatenate([gyr, q])
        self.covariance = np.diag([p.initial_rate_deviation**2] * 3 + [p.initial_quaternion_deviation**2] * 4)

    def predict(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """x- = f(x), P- = F P F^T + Q (eqs. 9-15)."""
        p = self.params
        rate, q = self.x[:3], self.x[3:]
        decay = np.exp(-dt / p.rate_time_constant)  # each rate a first-order Gauss-Markov process (eqs. 9-11)
        # n+ = n + dt/2 n * omega = n * [1, omega dt / 2] (eq. 15), or n * exp(omega dt / 2)
        increment = quat.from_rotation_vector(rate * dt) if p.exact_integration else np.concatenate([[1.0], 0.5 * dt * rate])
        x_predicted = np.concatenate([decay * rate, quat.normalize(quat.multiply(q, increment))])
        transition = np.zeros((7, 7))
        transition[:3, :3] = decay * np.eye(3)
        transition[3:, :3] = 0.5 * dt * quat.left_matrix(q)[:, 1:]  # d(n * [0, omega] dt/2)/domega
        transition[3:, 3:] = quat.right_matrix(increment)  # d(n * increment)/dn
        process_noise = np.zeros((7, 7))
        process_noise[:3, :3] = p.rate_deviation**2 * (1.0 - decay**2) * np.eye(3)  # discrete Gauss-Markov noise
        return x_predicted, transition @ self.covariance @ transition.T + process_noise

    def correct(self, x_predicted, covariance, gyr, acc, mag, mag_usable) -> tuple[np.ndarray, np.ndarray]:
        """z = [gyro, fitted quaternion], H = I: K = P- (P- + R)^-1, x = x- + K (z - x-), P = (I - K) P-."""
        p = self.params
        q_predicted = x_predicted[3:]
        z = np.concatenate([gyr, self.fit(q_predicted, acc, mag, mag_usable, p.fit_iterations)])
        noise = np.diag([p.gyroscope_noise**2] * 3 + [p.quaternion_noise**2] * 4)
        if not mag_usable:  # no field: the fit keeps the predicted heading, so heading is not measured
            heading = quat.multiply(np.array([0.0, 0.0, 0.0, 1.0]), q_predicted)  # e_z * q-
            noise[3:, 3:] += 0.25 * LARGE_DEVIATION**2 * np.outer(heading, heading)
        gain = np.linalg.solve(covariance + noise, covariance).T  # P- S^-1 (both symmetric)
        x = x_predicted + gain @ (z - x_predicted)
        x[3:] = quat.normalize(x[3:])
        updated = (np.eye(7) - gain) @ covariance
        return x, 0.5 * (updated + updated.T)


def run(time_s, gyr, acc, mag, params: MarinsParams = PAPER_PARAMS) -> np.ndarray:
    """q_E_S (N, 4) of a recording through the reference; dt from time_s (s)."""
    reference = PaperFilter(params)
    dt = np.diff(np.asarray(time_s, dtype=float), prepend=time_s[0])
    return np.array([reference.update(gyr[i], acc[i], mag[i], dt[i], True)[0] for i in range(len(dt))])
