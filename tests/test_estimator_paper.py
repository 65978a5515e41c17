"""The paper's claims (Marins et al. 2001): Gauss-Newton fit (eqs. 20-23), Newton (eqs. 24-26),
the ideal-data case and singularity-free tracking; the compiled kernel held to the numpy
reference of the paper's filter (estimator/reference.py).

The fit tested here is the kernel's own (quaternion_fit.fit, compiled, called per problem)."""

from pathlib import Path

import numpy as np
import pytest

from margsuit.estimator import PAPER_PARAMS, estimate_recording, make_bank, reference
from margsuit.estimator import quaternion as quat
from margsuit.estimator import quaternion_fit as fit
from margsuit.estimator.algebra import rotation_jacobian, rotation_matrix
from margsuit.estimator.marins import STATE_SIZE

DIP = np.radians(60.0)
GRAVITY_EARTH = np.array([0.0, 0.0, 1.0])  # normalised specific force at rest, ENU (up)
EXCERPT = Path(__file__).parent / "data" / "broad_01_slow_rotation_excerpt.npz"


def field_earth(dip):
    """Normalised earth field, ENU with magnetic north: [0, cos dip, -sin dip]."""
    return np.array([0.0, np.cos(dip), -np.sin(dip)])


def jacobian(q, v):
    out = np.empty((3, 4))
    rotation_jacobian((q[0], q[1], q[2], q[3]), (v[0], v[1], v[2]), out, 0)
    return out


def rotate_homogeneous(q, v):
    out = np.empty((3, 3))
    rotation_matrix((q[0], q[1], q[2], q[3]), out)
    return out @ v


def problem(q_true, noise=0.0, seed=0, dip=DIP):
    """Body-frame unit gravity and field of q_true (k, 4), with optional noise."""
    rng = np.random.default_rng(seed)
    k = len(q_true)
    earth = np.stack([np.tile(GRAVITY_EARTH, (k, 1)), np.tile(field_earth(dip), (k, 1))], axis=1)
    body = np.stack([quat.rotate(quat.conjugate(q_true), earth[:, m]) for m in range(2)], axis=1)
    body = body + rng.normal(0.0, noise, body.shape)
    body = body / np.linalg.norm(body, axis=-1, keepdims=True)
    return body, earth, np.ones((k, 2))


def random_quaternions(k, seed):
    return quat.positive_w(quat.normalize(np.random.default_rng(seed).normal(size=(k, 4))))


def rotated_by(q, angle_deg, seed):
    axes = np.random.default_rng(seed).normal(size=(len(q), 3))
    return quat.multiply(q, quat.from_axis_angle(axes, np.full(len(q), np.radians(angle_deg))))


def test_rotation_jacobian_matches_finite_differences_and_is_linear():
    rng = np.random.default_rng(5)
    step = 1e-6
    for q, v in zip(rng.normal(size=(6, 4)), rng.normal(size=(6, 3))):
        for b in range(4):
            dq = np.zeros(4)
            dq[b] = step
            numeric = (rotate_homogeneous(q + dq, v) - rotate_homogeneous(q - dq, v)) / (2 * step)
            assert np.allclose(jacobian(q, v)[:, b], numeric, atol=1e-7)
        assert np.allclose(0.5 * jacobian(q, v) @ q, rotate_homogeneous(q, v), atol=1e-12)  # M(q) v = 1/2 J q


def test_homogeneous_rotation_equals_the_rotation_of_a_unit_quaternion():
    q = random_quaternions(10, 1)
    v = np.random.default_rng(2).normal(size=(10, 3))
    assert np.allclose([rotate_homogeneous(a, b) for a, b in zip(q, v)], quat.rotate(q, v), atol=1e-12)


@pytest.mark.parametrize("initial_error_deg, iterations, tolerance_deg", [(30.0, 3, 1e-3), (90.0, 4, 1e-2)])
def test_gauss_newton_converges_within_four_iterations_from_large_errors(initial_error_deg, iterations, tolerance_deg):
    q_true = random_quaternions(200, 3)
    body, earth, weights = problem(q_true)
    q = fit.fit_quaternion(rotated_by(q_true, initial_error_deg, 4), body, earth, weights, iterations=iterations)
    error = np.degrees(quat.angle_between(q, q_true))
    assert np.max(error) < tolerance_deg, np.max(error)


def test_gauss_newton_is_not_done_after_one_iteration_from_a_large_error():
    q_true = random_quaternions(200, 3)
    body, earth, weights = problem(q_true)
    q = quat.normalize(fit.fit_step(rotated_by(q_true, 90.0, 4), body, earth, weights))
    assert np.median(np.degrees(quat.angle_between(q, q_true))) > 0.1


def wahba_best_fit(body, earth):
    """The rotation maximising sum_m y_E,m . R y_S,m (equal weights), by SVD."""
    out = []
    for b, e in zip(body, earth):
        u, _, vt = np.linalg.svd(e.T @ b)
        d = np.sign(np.linalg.det(u @ vt))
        out.append(quat.from_matrix(u @ np.diag([1, 1, d]) @ vt))
    return np.array(out)


# With noise the residual is not zero and Gauss-Newton converges linearly (slowly where the two
# vectors are nearly opposite), Newton quadratically.
@pytest.mark.parametrize("method, iterations", [("gauss-newton", 40), ("newton", 8)])
def test_fit_with_noise_reaches_the_least_squares_optimum(method, iterations):
    q_true = random_quaternions(100, 6)
    body, earth, weights = problem(q_true, noise=0.05, seed=7)
    q = fit.fit_quaternion(rotated_by(q_true, 20.0, 8), body, earth, weights, iterations=iterations, method=method)
    best = wahba_best_fit(body, earth)
    assert np.max(np.degrees(quat.angle_between(q, best))) < 1e-3
    assert np.all(fit.fit_residual(q, body, earth, weights) <= fit.fit_residual(best, body, earth, weights) + 1e-12)
    # and the noise moved it off the truth, so the test is about the optimum, not the truth
    assert np.median(np.degrees(quat.angle_between(q, q_true))) > 0.5


def test_gauss_newton_needs_about_one_step_while_tracking():
    q_true = random_quaternions(200, 9)
    body, earth, weights = problem(q_true)
    start = rotated_by(q_true, 2.0, 10)  # the prediction of a tracking filter is close
    q = quat.normalize(fit.fit_step(start, body, earth, weights))
    before = np.degrees(quat.angle_between(start, q_true))
    after = np.degrees(quat.angle_between(q, q_true))
    assert np.max(after) < 0.01 * np.min(before)


def distance(q, q_true):
    """|q - q_true| with the sign of q_true: precise near zero, unlike an arccos."""
    q = quat.normalize(q)
    q = np.where(np.sum(q * q_true, axis=-1, keepdims=True) < 0, -q, q)
    return np.linalg.norm(q - q_true, axis=-1)


def test_newton_converges_quadratically_near_the_solution():
    q_true = random_quaternions(100, 11)
    body, earth, weights = problem(q_true)
    q = rotated_by(q_true, 5.0, 12)
    errors = [np.max(distance(q, q_true))]
    for _ in range(3):
        q = fit.fit_step(q, body, earth, weights, method="newton")
        errors.append(np.max(distance(q, q_true)))
    assert errors[0] > 1e-2 and errors[2] < 1e-12, errors  # noise-free: exact within two steps


def ideal_stationary(q_true, seconds, rate, dip=0.0):
    count = int(seconds * rate)
    conj = quat.conjugate(q_true)
    acc = np.tile(quat.rotate(conj, np.array([0.0, 0.0, 9.81])), (count, 1))
    mag = np.tile(quat.rotate(conj, 40.0 * field_earth(dip)), (count, 1))
    return np.zeros((count, 3)), acc, mag


@pytest.mark.parametrize("name", ["marins-paper", "marins-paper-newton", "marins-first"])
def test_ideal_data_120_degrees_about_111_from_the_all_ones_state_converges_in_half_a_second(name):
    rate = 100.0
    q_true = quat.from_axis_angle(np.array([1.0, 1.0, 1.0]), np.array(np.radians(120.0)))
    assert np.allclose(q_true, 0.5)
    gyr, acc, mag = ideal_stationary(q_true, 0.5, rate)
    bank = make_bank(name, 1)
    state = bank.get_state()
    state.x[:] = 1.0  # the paper's initial state [1, 1, 1, 1, 1, 1, 1]
    state.covariance[:] = np.eye(STATE_SIZE)
    state.initialised[:] = True
    bank.set_state(state)
    for i in range(len(gyr)):
        q, rates, _ = bank.update([0], gyr[i : i + 1], acc[i : i + 1], mag[i : i + 1], [1.0 / rate], [True])
    assert np.max(np.abs(rates)) < 1e-3, rates
    assert np.allclose(q[0], [0.5, 0.5, 0.5, 0.5], atol=1e-3), q


@pytest.mark.parametrize("method", ["gauss-newton", "newton"])
def test_the_reference_converges_from_the_all_ones_state_too_and_so_does_the_kernel_alike(method):
    """The same experiment through the numpy reference, and the kernel beside it step by step."""
    import dataclasses

    rate = 100.0
    params = dataclasses.replace(PAPER_PARAMS, fit_method=method)
    q_true = quat.from_axis_angle(np.array([1.0, 1.0, 1.0]), np.array(np.radians(120.0)))
    gyr, acc, mag = ideal_stationary(q_true, 0.5, rate)
    paper = reference.PaperFilter(params)
    paper.x = np.ones(STATE_SIZE)
    paper.covariance = np.eye(STATE_SIZE)
    bank = make_bank("marins-paper", 1, params)
    state = bank.get_state()
    state.x[:] = 1.0
    state.covariance[:] = np.eye(STATE_SIZE)
    state.initialised[:] = True
    bank.set_state(state)
    for i in range(len(gyr)):
        q_reference, rate_reference, _ = paper.update(gyr[i], acc[i], mag[i], 1.0 / rate, True)
        q, rates, _ = bank.update([0], gyr[i : i + 1], acc[i : i + 1], mag[i : i + 1], [1.0 / rate], [True])
        assert np.max(np.abs(q[0] - q_reference)) < 1e-9 and np.max(np.abs(rates[0] - rate_reference)) < 1e-9
    assert np.max(np.abs(rate_reference)) < 1e-3 and np.allclose(q_reference, 0.5, atol=1e-3)


def ideal_rotations(rate):
    """90 degrees about x, then y, then z (each in one second, at rest in between), ideal data."""
    segments = []
    for axis in np.eye(3):
        segments.append(np.zeros((int(0.5 * rate), 3)))
        segments.append(np.tile(axis * np.radians(90.0), (int(rate), 1)))
    segments.append(np.zeros((int(0.5 * rate), 3)))
    gyr = np.concatenate(segments)
    q = np.empty((len(gyr), 4))
    q_now = np.array([1.0, 0.0, 0.0, 0.0])
    for i, w in enumerate(gyr):
        q_now = quat.normalize(quat.multiply(q_now, quat.from_rotation_vector(w / rate)))
        q[i] = q_now
    conj = quat.conjugate(q)
    acc = quat.rotate(conj, np.array([0.0, 0.0, 9.81]))
    return gyr, acc, conj, q


@pytest.mark.parametrize("name", ["marins-paper", "marins", "marins-first"])
def test_consecutive_90_degree_rotations_about_x_y_z_have_no_singularity(name):
    rate = 100.0
    gyr, acc, conj, q_true = ideal_rotations(rate)
    dip = 0.0 if name != "marins" else DIP
    mag = quat.rotate(conj, 40.0 * field_earth(dip))
    bank = make_bank(name, 1)
    errors = []
    for i in range(len(gyr)):
        q, _, trace = bank.update([0], gyr[i : i + 1], acc[i : i + 1], mag[i : i + 1], [1.0 / rate], [True])
        errors.append(np.degrees(quat.angle_between(q[0], q_true[i])))
        assert np.isfinite(trace).all()
    assert np.max(errors) < 2.0, np.max(errors)
    assert errors[-1] < 0.5


def motion(count, rate=100.0, seed=0):
    """A sensor turning smoothly, gyro, accelerometer and magnetometer with noise."""
    rng = np.random.default_rng(seed)
    time_s = np.arange(count) / rate
    omega = np.stack([0.8 * np.sin(0.7 * time_s), 0.5 * np.cos(0.3 * time_s), 0.6 * np.sin(0.2 * time_s + 1)], axis=1)
    q = np.empty((count, 4))
    q[0] = quat.from_axis_angle(np.array([1.0, 2.0, 3.0]), np.array(0.7))
    for i in range(1, count):
        q[i] = quat.normalize(quat.multiply(q[i - 1], quat.from_rotation_vector(omega[i - 1] / rate)))
    conj = quat.conjugate(q)
    acc = quat.rotate(conj, np.array([0.0, 0.0, 9.81])) + rng.normal(0, 0.2, (count, 3))
    mag = quat.rotate(conj, 40.0 * field_earth(DIP)) + rng.normal(0, 0.5, (count, 3))
    return time_s, omega + rng.normal(0, 0.01, (count, 3)), acc, mag


@pytest.mark.parametrize("name", ["marins-paper", "marins-paper-newton"])
@pytest.mark.parametrize("exact", [False, True])
def test_kernel_equals_the_numpy_reference_on_synthetic_motion(name, exact):
    import dataclasses

    from margsuit.estimator import FILTERS

    params = dataclasses.replace(FILTERS[name][1], exact_integration=exact)
    time_s, gyr, acc, mag = motion(1500)
    time_s[700:] += 0.3  # an uneven interval
    kernel_q = estimate_recording(name, time_s, gyr, acc, mag, params=params).q
    reference_q = reference.run(time_s, gyr, acc, mag, params)
    assert np.max(np.abs(kernel_q - reference_q)) < 1e-9


def test_kernel_equals_the_numpy_reference_on_real_data():
    """The BROAD excerpt (tests/data/README-estimator.md): 3000 samples through the paper's filter."""
    with np.load(EXCERPT) as data:
        count = 3000
        gyr, acc, mag = data["imu_gyr"][:count], data["imu_acc"][:count], data["imu_mag"][:count]
        time_s = np.arange(count) / float(data["sampling_rate"])
    kernel_q = estimate_recording("marins-paper", time_s, gyr, acc, mag).q
    reference_q = reference.run(time_s, gyr, acc, mag)
    assert np.max(np.abs(kernel_q - reference_q)) < 1e-9
    assert np.degrees(quat.angle_between(kernel_q[0], kernel_q[-1])) > 5.0  # the sensor did turn


def test_the_reference_refuses_the_real_sensor_options():
    from margsuit.estimator import REAL_SENSOR_PARAMS

    with pytest.raises(ValueError, match="only the paper"):
        reference.PaperFilter(REAL_SENSOR_PARAMS)
