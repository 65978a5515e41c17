"""The compiled step of the Marins filter (Marins, Yun, Bachmann, McGhee, Zyda, IROS 2001).

Scalar code, one filter at a time, rows of a call in order. State x = [p, q, r, w, x, y, z]:
body angular rate (rad/s) and q_E_S (the paper orders the quaternion scalar last; the
equations are the same with the components permuted).

- ``predict``: Gauss-Markov rates and the integrated quaternion, P- = F P F^T + Q (eqs. 9-15);
- ``quaternion_fit.fit``: Gauss-Newton (eqs. 20-23) or Newton (eqs. 24-26) on gravity and field;
- ``update``: the measurement [gyro, fitted quaternion] with H = I, a 7 x 7 Cholesky;
- the real-sensor options (``MarinsParams`` in marins.py documents each): gyroscope bias at rest,
  the field's dip and strength learnt and disturbances rejected, the accelerometer low-passed in
  the gyro's inertial frame, R in inclination/heading directions, the gap restart;
- ``first_approach_step``: the paper's first approach, 9 outputs (eqs. 16-19), a cost reference.

State: one float64 row per filter, columns below; parameters: one float64 row of coefficients,
derived once from MarinsParams (marins.coefficients). No allocation in the per-sample loop, no
fastmath, nothing shared between filters: a filter's bits do not depend on its call's grouping.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np

from margsuit.estimator import quaternion_fit
from margsuit.estimator.algebra import (
    backward_substitute_transposed,
    cholesky_lower,
    coarse_quaternion,
    conjugate,
    dot3,
    dot4,
    exp_half,
    forward_substitute,
    matmul,
    matmul_transposed,
    multiply,
    njit,
    normalize,
    rotation_jacobian,
    rotation_matrix,
    transposed_matmul,
)

STATE_SIZE = 7
LARGE_DEVIATION = 10.0  # rad, measurement deviation of an unusable direction (no information)
MAX_INTERVAL_S = 60.0  # s without a usable sample after which a filter starts afresh from its next one

# --- state: the columns of a filter's row --------------------------------------------------------
RATE = 0  # (3) rad/s, the state's angular rate
QUATERNION = 3  # (4) q_E_S wxyz
COVARIANCE = 7  # (49) P, 7 x 7 row-major
GYROSCOPE_ORIENTATION = 56  # (4) q_I_S: the bias-corrected gyro alone, integrated
GYROSCOPE_BIAS = 60  # (3) rad/s
GYROSCOPE_LOWPASS = 63  # (3) rad/s, the rest detector's low-pass
ACCELEROMETER_LOWPASS = 66  # (3) m/s^2, the rest detector's low-pass
ACCELEROMETER_INERTIAL_LOWPASS = 69  # (3) m/s^2, specific force in frame I, low-passed
SKIPPED_TIME = 72  # s since the last sample used (unusable samples in between)
REST_DURATION = 73  # s
MAGNETIC_DIP = 74  # rad, the field reference
MAGNETIC_NORM = 75  # uT, NaN until known
MAGNETIC_REFERENCE_AGE = 76  # s of undisturbed field averaged so far
CANDIDATE_DIP = 77  # rad, a new field under test
CANDIDATE_NORM = 78  # uT
DISTURBED_DURATION = 79  # s the field has differed from the reference, steadily
STATE_COLUMNS = 80

# --- coefficients: the columns of the parameter row (flags are 0.0 / 1.0) -------------------------
FIRST_APPROACH = 0  # flag: the 9-output filter (eqs. 16-19) instead of H = I
RATE_DECAY = 1  # 1/s, -1/tau: every first-order process fades as 1 - e^(dt c)
RATE_DECAY_TWICE = 2  # 1/s, -2/tau
LOWPASS_RATE = 3  # 1/s, -1/acceleration_lowpass_time
REST_RATE = 4  # 1/s, -1/rest_filter_time
BIAS_RATE = 5  # 1/s, -1/bias_time
RATE_VARIANCE = 6  # (rad/s)^2, stationary variance of the rate process
GYROSCOPE_VARIANCE = 7  # (rad/s)^2
QUATERNION_VARIANCE = 8  # isotropic R of the fitted quaternion
WALK = 9  # flag: orientation walk or rate noise in the orientation
WALK_CONSTANT = 10  # 1/4 orientation_walk^2, 1/s
WALK_RATE = 11  # 1/12 when the rate noise turns q within an interval, else 0
INITIAL_RATE_VARIANCE = 12
INITIAL_QUATERNION_VARIANCE = 13
NEWTON = 14  # flag: Newton (eqs. 24-26) instead of Gauss-Newton
FIT_ITERATIONS = 15
INITIAL_FIT_ITERATIONS = 16
EXACT_INTEGRATION = 17  # flag
GRAVITY = 18  # m/s^2
ESTIMATE_MAGNETIC_REFERENCE = 19  # flag
MAGNETIC_REFERENCE_TIME = 20  # s
MAGNETIC_NORM_TOLERANCE = 21  # fraction; inf = never disturbed
MAGNETIC_DIP_TOLERANCE = 22  # rad; inf = never disturbed
CANDIDATE_NORM_TOLERANCE = 23  # fraction, a steady new field
CANDIDATE_DIP_TOLERANCE = 24  # rad
GAP_TIME = 25  # s; inf = never
MAGNETIC_NEW_FIELD_TIME = 26  # s
KEEP_HEMISPHERE = 27  # flag
TANGENT_INNOVATION = 28  # flag
MAGNETOMETER_WEIGHT = 29
DECOUPLED_NOISE = 30  # flag
INCLINATION_VARIANCE = 31  # rad^2
HEADING_VARIANCE = 32  # rad^2
ACCELERATION_LOWPASS = 33  # flag
ACCELERATION_TOLERANCE = 34  # m/s^2, 0 = off
ACCELERATION_GATE = 35  # m/s^2, 0 = off
GYROSCOPE_BIAS_ON = 36  # flag
REST_GYROSCOPE_LIMIT = 37  # (rad/s)^2
REST_ACCELEROMETER_LIMIT = 38  # (m/s^2)^2
BIAS_LIMIT = 39  # (rad/s)^2
REST_TIME = 40  # s
ACCELEROMETER_VARIANCE = 41  # first approach: R of each normalised accelerometer component
MAGNETOMETER_VARIANCE = 42  # first approach: R of each normalised magnetometer component
COEFFICIENTS = 43

Workspace = namedtuple(
    "Workspace",
    ["transition", "product", "predicted", "noisy", "whitened", "updated", "innovation", "body", "earth", "weights", "fitted",
     "matrix", "inertial_matrix", "fit", "measurement_matrix", "projected", "innovation_matrix", "gain_transposed", "residual"],
)


@njit
def workspace():
    """Scratch for one call, reused by every row (nothing in it outlives a step)."""
    return Workspace(
        np.zeros((7, 7)),  # F
        np.empty((7, 7)),  # F P
        np.empty((7, 7)),  # P-
        np.empty((7, 7)),  # P- + R, then its Cholesky factor
        np.empty((7, 7)),  # Y = L^-1 P-
        np.empty((7, 7)),  # P before symmetrising
        np.empty(7),  # z - x-, then y = L^-1 (z - x-)
        np.empty((2, 3)),  # [up, field direction] in the sensor frame
        np.zeros((2, 3)),  # [up, field] in the earth frame
        np.empty(2),  # fit weights [gravity, field]
        np.empty(4),  # the fitted quaternion
        np.empty((3, 3)),  # M(q-)
        np.empty((3, 3)),  # M(q_I_S)
        quaternion_fit.fit_workspace(),
        np.zeros((9, 7)),  # first approach: H
        np.empty((9, 7)),  # H P-
        np.empty((9, 9)),  # H P- H^T + R, then its Cholesky factor
        np.empty((9, 7)),  # K^T
        np.empty(9),  # z - h(x-)
    )


@njit
def fading(dt, rate):
    """1 - e^(dt c) of a first-order process with c = rate (1/s, negative)."""
    return -math.expm1(dt * rate)


@njit
def covariance_of(s):
    return s[COVARIANCE : COVARIANCE + 49].reshape((7, 7))


# --- the steps ------------------------------------------------------------------------------------


@njit
def initialise(s, c, gyr, acc, mag, mag_usable, w):
    """First sample: the quaternion fit of that sample (eqs. 20-23) from a closed-form start;
    P0 diagonal; the filter's history (low-passes, rest) starts here."""
    acc_norm = math.sqrt(dot3(acc, acc))
    mag_norm = math.sqrt(dot3(mag, mag))
    for j in range(3):
        w.body[0, j] = acc[j] / acc_norm
        w.body[1, j] = mag[j] / mag_norm if mag_usable else 0.0
    if c[ESTIMATE_MAGNETIC_REFERENCE] and mag_usable:
        s[MAGNETIC_DIP] = math.asin(min(max(-dot3(w.body[0], w.body[1]), -1.0), 1.0))
        s[MAGNETIC_NORM] = mag_norm
        s[MAGNETIC_REFERENCE_AGE] = 0.0
    start = coarse_quaternion(acc, mag, mag_usable, w.matrix)
    fit_measurement(s, c, start, mag_usable, int(c[INITIAL_FIT_ITERATIONS]), w)
    covariance = covariance_of(s)
    covariance[:] = 0.0
    for i in range(7):
        covariance[i, i] = c[INITIAL_RATE_VARIANCE] if i < 3 else c[INITIAL_QUATERNION_VARIANCE]
    q = (w.fitted[0], w.fitted[1], w.fitted[2], w.fitted[3])
    rotation_matrix(q, w.matrix)
    for j in range(3):
        s[RATE + j] = gyr[j] - s[GYROSCOPE_BIAS + j]
        s[GYROSCOPE_LOWPASS + j] = gyr[j]
        s[ACCELEROMETER_LOWPASS + j] = acc[j]
        s[ACCELEROMETER_INERTIAL_LOWPASS + j] = w.matrix[j, 0] * acc[0] + w.matrix[j, 1] * acc[1] + w.matrix[j, 2] * acc[2]
    for a in range(4):
        s[QUATERNION + a] = q[a]
        s[GYROSCOPE_ORIENTATION + a] = q[a]
    s[SKIPPED_TIME] = 0.0
    s[REST_DURATION] = 0.0


@njit
def increment_of(rotation, exact):
    """The quaternion increment of a rotation vector omega dt: exp(omega dt / 2), or the Euler
    step of eq. 15, n + dt/2 n * omega = n * [1, omega dt / 2]."""
    if exact:
        return exp_half(rotation)
    return (1.0, rotation[0] * 0.5, rotation[1] * 0.5, rotation[2] * 0.5)


@njit
def predict(s, c, dt, corrected, w):
    """x- = f(x), P- = F P F^T + Q (eqs. 9-15, discretised for the measured interval dt) into the
    row (x) and w.predicted (P-); with the low-pass, the gyro's own q_I_S is integrated too."""
    decay = 1.0 - fading(dt, c[RATE_DECAY])  # Gauss-Markov rates: omega_k+1 = e^(-dt/tau) omega_k
    rate = (s[RATE], s[RATE + 1], s[RATE + 2])
    q = (s[QUATERNION], s[QUATERNION + 1], s[QUATERNION + 2], s[QUATERNION + 3])
    increment = increment_of((rate[0] * dt, rate[1] * dt, rate[2] * dt), c[EXACT_INTEGRATION])
    # F = [[e^(-dt/tau) I, 0], [dn+/domega, dn+/dn]]: dn+/domega = dt/2 n * [0, e_j],
    # dn+/dn = R(increment) (column b: e_b * increment)
    transition = w.transition
    half_dt_q = (0.5 * dt * q[0], 0.5 * dt * q[1], 0.5 * dt * q[2], 0.5 * dt * q[3])
    for j in range(3):
        transition[j, j] = decay
        column = multiply(half_dt_q, (0.0, 1.0 if j == 0 else 0.0, 1.0 if j == 1 else 0.0, 1.0 if j == 2 else 0.0))
        for a in range(4):
            transition[3 + a, j] = column[a]
    for b in range(4):
        column = multiply((1.0 if b == 0 else 0.0, 1.0 if b == 1 else 0.0, 1.0 if b == 2 else 0.0, 1.0 if b == 3 else 0.0), increment)
        for a in range(4):
            transition[3 + a, 3 + b] = column[a]
    q_predicted = normalize(multiply(q, increment))  # n+ = n * increment, normalised (eq. 15)
    for j in range(3):
        s[RATE + j] = decay * rate[j]
    for a in range(4):
        s[QUATERNION + a] = q_predicted[a]
    if c[ACCELERATION_LOWPASS]:
        q_inertial = (s[GYROSCOPE_ORIENTATION], s[GYROSCOPE_ORIENTATION + 1], s[GYROSCOPE_ORIENTATION + 2], s[GYROSCOPE_ORIENTATION + 3])
        gyro_increment = increment_of((corrected[0] * dt, corrected[1] * dt, corrected[2] * dt), c[EXACT_INTEGRATION])
        q_inertial = normalize(multiply(q_inertial, gyro_increment))
        for a in range(4):
            s[GYROSCOPE_ORIENTATION + a] = q_inertial[a]
    # P- = F P F^T + Q
    predicted = w.predicted
    matmul(transition, covariance_of(s), w.product)
    matmul_transposed(w.product, transition, predicted)
    rate_variance = c[RATE_VARIANCE] * fading(dt, c[RATE_DECAY_TWICE])  # sigma^2 (1 - e^(-2 dt/tau))
    for j in range(3):
        predicted[j, j] += rate_variance
    if c[WALK]:
        # random walk of the orientation, tangent to the unit sphere: walk (I - q q^T), with the
        # rate noise of the interval integrated, 1/4 Q_omega dt^2 / 3
        walk = dt * (c[WALK_CONSTANT] + c[WALK_RATE] * rate_variance * dt)
        for a in range(4):
            for b in range(4):
                predicted[3 + a, 3 + b] -= (walk * q_predicted[a]) * q_predicted[b]
            predicted[3 + a, 3 + a] += walk


@njit
def update_gyroscope_bias(s, c, gyr, acc, dt):
    """Rest detector on low-passed gyro and accelerometer; at rest the bias follows the gyro
    low-pass (a running mean over the rest, then an average over bias_time). Returns at rest."""
    alpha = fading(dt, c[REST_RATE])
    gyro_deviation = 0.0
    acc_deviation = 0.0
    for j in range(3):
        s[GYROSCOPE_LOWPASS + j] += alpha * (gyr[j] - s[GYROSCOPE_LOWPASS + j])
        s[ACCELEROMETER_LOWPASS + j] += alpha * (acc[j] - s[ACCELEROMETER_LOWPASS + j])
    gyro_lowpass = (s[GYROSCOPE_LOWPASS], s[GYROSCOPE_LOWPASS + 1], s[GYROSCOPE_LOWPASS + 2])
    gyro_deviation = (gyr[0] - gyro_lowpass[0], gyr[1] - gyro_lowpass[1], gyr[2] - gyro_lowpass[2])
    acc_deviation = (acc[0] - s[ACCELEROMETER_LOWPASS], acc[1] - s[ACCELEROMETER_LOWPASS + 1], acc[2] - s[ACCELEROMETER_LOWPASS + 2])
    still = (
        dot3(gyro_deviation, gyro_deviation) < c[REST_GYROSCOPE_LIMIT]
        and dot3(acc_deviation, acc_deviation) < c[REST_ACCELEROMETER_LIMIT]
        and dot3(gyro_lowpass, gyro_lowpass) < c[BIAS_LIMIT]
    )
    s[REST_DURATION] = s[REST_DURATION] + dt if still else 0.0
    at_rest = s[REST_DURATION] > c[REST_TIME]
    if at_rest:
        averaged = max(s[REST_DURATION] - c[REST_TIME], dt)
        beta = max(dt / averaged, fading(dt, c[BIAS_RATE]))
        for j in range(3):
            s[GYROSCOPE_BIAS + j] += beta * (gyro_lowpass[j] - s[GYROSCOPE_BIAS + j])
    return at_rest


@njit
def update_magnetic_reference(s, c, vertical_row, acc_norm, field_direction, field_norm, mag_usable, dt, gap, at_rest):
    """Average the field's dip (in the predicted earth frame) and strength while undisturbed;
    reject disturbed samples; adopt a new, steady field after magnetic_new_field_time. Returns
    whether the field is usable. After a gap the prediction says nothing about the dip: only the
    strength is checked."""
    dip = math.asin(min(max(-dot3(vertical_row, field_direction), -1.0), 1.0))  # from (M(q-) m)_z
    if mag_usable and math.isnan(s[MAGNETIC_NORM]):  # the first field of a 6-axis start
        s[MAGNETIC_DIP] = dip
        s[MAGNETIC_NORM] = field_norm
    reference_norm = 1.0 if math.isnan(s[MAGNETIC_NORM]) else s[MAGNETIC_NORM]
    far = abs(field_norm / reference_norm - 1.0) > c[MAGNETIC_NORM_TOLERANCE]
    far = far or (abs(dip - s[MAGNETIC_DIP]) > c[MAGNETIC_DIP_TOLERANCE] and not gap)
    disturbed = mag_usable and far
    # learn while at rest (with the gyroscope bias's rest detector), else while calm
    calm = at_rest if c[GYROSCOPE_BIAS_ON] else abs(acc_norm - c[GRAVITY]) < 0.5
    if calm and mag_usable and not far and not gap:
        age = s[MAGNETIC_REFERENCE_AGE] + dt
        alpha = min(max(dt / max(age, 1e-9), dt / c[MAGNETIC_REFERENCE_TIME]), 1.0)
        s[MAGNETIC_DIP] += alpha * (dip - s[MAGNETIC_DIP])
        s[MAGNETIC_NORM] += alpha * (field_norm - s[MAGNETIC_NORM])
        s[MAGNETIC_REFERENCE_AGE] = age
    if not disturbed:  # nothing under test: the candidate restarts with the next disturbance
        s[DISTURBED_DURATION] = 0.0
        return mag_usable
    # a new field: steady (close to the candidate) for magnetic_new_field_time -> the reference
    candidate_norm = s[CANDIDATE_NORM] if s[CANDIDATE_NORM] > 0 else 1.0
    steady = abs(field_norm / candidate_norm - 1.0) < c[CANDIDATE_NORM_TOLERANCE] and abs(dip - s[CANDIDATE_DIP]) < c[CANDIDATE_DIP_TOLERANCE]
    if steady:
        s[DISTURBED_DURATION] += dt
        s[CANDIDATE_DIP] += 0.01 * (dip - s[CANDIDATE_DIP])
        s[CANDIDATE_NORM] += 0.01 * (field_norm - s[CANDIDATE_NORM])
    else:
        s[DISTURBED_DURATION] = 0.0
        s[CANDIDATE_DIP] = dip
        s[CANDIDATE_NORM] = field_norm
    if s[DISTURBED_DURATION] > c[MAGNETIC_NEW_FIELD_TIME]:
        s[MAGNETIC_DIP] = s[CANDIDATE_DIP]
        s[MAGNETIC_NORM] = s[CANDIDATE_NORM]
        s[MAGNETIC_REFERENCE_AGE] = 0.0
        s[DISTURBED_DURATION] = 0.0
        return True
    return False


@njit
def fit_measurement(s, c, start, mag_usable, iterations, w):
    """w.fitted <- the fit of w.body onto gravity and the reference field (eqs. 20-23 or 24-26)."""
    w.earth[0, 2] = 1.0  # up (ENU)
    w.earth[1, 0] = 0.0  # magnetic north, dipping: [0, cos dip, -sin dip]
    w.earth[1, 1] = math.cos(s[MAGNETIC_DIP])
    w.earth[1, 2] = -math.sin(s[MAGNETIC_DIP])
    w.weights[0] = 1.0
    w.weights[1] = c[MAGNETOMETER_WEIGHT] if mag_usable else 0.0
    quaternion_fit.fit(w.fitted, start, w.body, w.earth, w.weights, iterations, c[NEWTON] != 0.0, w.fit)


@njit
def add_measurement_noise(c, q, acc_norm, mag_usable, w):
    """w.noisy <- P- + R. R: the gyroscope block, then the fitted quaternion's block: isotropic
    (the paper), or in earth-frame inclination/heading directions with adaptive deviations."""
    noisy = w.noisy
    noisy[:] = w.predicted
    for j in range(3):
        noisy[j, j] += c[GYROSCOPE_VARIANCE]
    heading_direction = multiply((0.0, 0.0, 0.0, 1.0), q)  # e_z * q: dq of a turn about up, dq = 1/2 Xi delta
    if not c[DECOUPLED_NOISE]:
        for a in range(4):
            noisy[3 + a, 3 + a] += c[QUATERNION_VARIANCE]
        if not mag_usable:  # no field: the fit keeps the predicted heading; say so in R, not only in z
            for a in range(4):
                for b in range(4):
                    noisy[3 + a, 3 + b] += 0.25 * LARGE_DEVIATION**2 * (heading_direction[a] * heading_direction[b])
        return
    # variances of the fitted inclination (two directions) and heading, rad^2
    inclination = c[INCLINATION_VARIANCE]
    excess = acc_norm - c[GRAVITY]
    if c[ACCELERATION_TOLERANCE] > 0.0:
        inclination = inclination * (1.0 + (excess / c[ACCELERATION_TOLERANCE]) ** 2)
    if c[ACCELERATION_GATE] > 0.0 and abs(excess) > c[ACCELERATION_GATE]:
        inclination = LARGE_DEVIATION**2
    heading = c[HEADING_VARIANCE] if mag_usable else LARGE_DEVIATION**2
    # R_q = 1/4 Xi diag(inclination, inclination, heading) Xi^T + 1/4 inclination_noise^2 q q^T
    # (radial: tiny, the fit and the prediction are both unit), Xi = [e_x q, e_y q, e_z q].
    # {q, e_x q, e_y q, e_z q} is orthonormal for unit q, so Xi_x Xi_x^T + Xi_y Xi_y^T =
    # I - q q^T - Xi_z Xi_z^T: R_q = 1/4 [i I + (i0 - i) q q^T + (h - i) Xi_z Xi_z^T]
    radial = (c[INCLINATION_VARIANCE] - inclination) * 0.25
    turn = (heading - inclination) * 0.25
    for a in range(4):
        for b in range(4):
            noisy[3 + a, 3 + b] += (q[a] * radial) * q[b] + (heading_direction[a] * turn) * heading_direction[b]
        noisy[3 + a, 3 + a] += 0.25 * inclination


@njit
def update(s, measured, w):
    """H = I: K = P- S^-1, S = P- + R; x = x- + K (z - x-); P = P- - P- S^-1 P-, with L L^T = S,
    Y = L^-1 P-, y = L^-1 (z - x-): K (z - x-) = Y^T y, P = P- - Y^T Y (symmetrised)."""
    for i in range(7):
        w.innovation[i] = measured[i] - s[RATE + i]
    cholesky_lower(w.noisy)
    w.whitened[:] = w.predicted
    forward_substitute(w.noisy, w.whitened)
    forward_substitute(w.noisy, w.innovation)
    for b in range(7):
        total = 0.0
        for r in range(7):
            total += w.innovation[r] * w.whitened[r, b]
        s[RATE + b] += total
    q = normalize((s[QUATERNION], s[QUATERNION + 1], s[QUATERNION + 2], s[QUATERNION + 3]))
    for a in range(4):
        s[QUATERNION + a] = q[a]
    transposed_matmul(w.whitened, w.whitened, w.product)  # Y^T Y
    covariance = covariance_of(s)
    for i in range(7):
        for j in range(7):
            w.updated[i, j] = w.predicted[i, j] - w.product[i, j]
    for i in range(7):
        for j in range(7):
            covariance[i, j] = (w.updated[i, j] + w.updated[j, i]) * 0.5


@njit
def track(s, c, gyr, acc, mag, dt, mag_usable, measured, w):
    """One tracking step of the second approach: bias, prediction (eqs. 9-15), the vectors to
    fit, the field reference, fit (eqs. 20-23), update with H = I."""
    at_rest = update_gyroscope_bias(s, c, gyr, acc, dt) if c[GYROSCOPE_BIAS_ON] else False
    gap = dt > c[GAP_TIME]
    for j in range(3):
        measured[j] = gyr[j] - s[GYROSCOPE_BIAS + j]  # the rate measurement
    predict(s, c, dt, measured, w)
    q_predicted = (s[QUATERNION], s[QUATERNION + 1], s[QUATERNION + 2], s[QUATERNION + 3])

    # the vectors to fit: accelerometer (low-passed in frame I) and magnetometer
    if c[ACCELERATION_LOWPASS] or c[ESTIMATE_MAGNETIC_REFERENCE]:
        rotation_matrix(q_predicted, w.matrix)
    if c[ACCELERATION_LOWPASS]:
        # linear acceleration averages out in a non-rotating frame (velocity stays bounded):
        # low-pass the specific force in frame I of the gyro alone (not moved by the corrections,
        # so a constant error stays visible), then look at it from the sensor now
        q_inertial = (s[GYROSCOPE_ORIENTATION], s[GYROSCOPE_ORIENTATION + 1], s[GYROSCOPE_ORIENTATION + 2], s[GYROSCOPE_ORIENTATION + 3])
        rotation_matrix(q_inertial, w.inertial_matrix)
        m = w.inertial_matrix
        alpha = fading(dt, c[LOWPASS_RATE])
        for j in range(3):
            acc_inertial = m[j, 0] * acc[0] + m[j, 1] * acc[1] + m[j, 2] * acc[2]
            lowpass = ACCELEROMETER_INERTIAL_LOWPASS + j
            s[lowpass] = acc_inertial if gap else s[lowpass] + alpha * (acc_inertial - s[lowpass])  # stale after a gap
        inertial = (s[ACCELEROMETER_INERTIAL_LOWPASS], s[ACCELEROMETER_INERTIAL_LOWPASS + 1], s[ACCELEROMETER_INERTIAL_LOWPASS + 2])
        for j in range(3):
            w.body[0, j] = m[0, j] * inertial[0] + m[1, j] * inertial[1] + m[2, j] * inertial[2]
    else:
        for j in range(3):
            w.body[0, j] = acc[j]
    for j in range(3):
        w.body[1, j] = mag[j] if mag_usable else (1.0 if j == 2 else 0.0)  # finite, weighs nothing
    acc_norm = math.sqrt(dot3(w.body[0], w.body[0]))
    field_norm = math.sqrt(dot3(w.body[1], w.body[1]))
    for j in range(3):
        w.body[0, j] /= acc_norm
        w.body[1, j] /= field_norm
    if c[ESTIMATE_MAGNETIC_REFERENCE]:
        mag_usable = update_magnetic_reference(s, c, w.matrix[2], acc_norm, w.body[1], field_norm, mag_usable, dt, gap, at_rest)

    # the measured quaternion: the fit from the prediction (about one step while tracking); after
    # a gap the prediction may be far off: fit as on a first sample (from the closed form with a
    # field, from the prediction's heading without)
    if gap:
        start = coarse_quaternion(acc, mag, True, w.inertial_matrix) if mag_usable else q_predicted
        fit_measurement(s, c, start, mag_usable, int(c[INITIAL_FIT_ITERATIONS]), w)
    else:
        fit_measurement(s, c, q_predicted, mag_usable, int(c[FIT_ITERATIONS]), w)
    fitted = (w.fitted[0], w.fitted[1], w.fitted[2], w.fitted[3])
    alignment = dot4(fitted, q_predicted)
    scale = 1.0
    if c[TANGENT_INNOVATION]:
        # the additive update moves q- in its tangent plane: the point there that normalises to
        # the fit is z / (z . q-), so a large innovation (after a gap) is not cut short; its sign
        # keeps the fit on the prediction's hemisphere
        scale = max(abs(alignment), 0.1)
        if c[KEEP_HEMISPHERE]:
            scale = math.copysign(scale, alignment)
    elif c[KEEP_HEMISPHERE] and alignment < 0.0:
        scale = -1.0
    for a in range(4):
        measured[3 + a] = fitted[a] / scale if c[TANGENT_INNOVATION] else fitted[a] * scale

    add_measurement_noise(c, q_predicted, acc_norm, mag_usable, w)
    update(s, measured, w)


@njit
def first_approach_step(s, c, gyr, acc, mag, dt, mag_usable, w):
    """The paper's first approach: the measurement [gyro, acc, mag] normalised, 9 outputs with
    the nonlinear h(x) = [omega, M(q)^T g_E, M(q)^T m_E] (eqs. 16-19)."""
    predict(s, c, dt, gyr, w)
    q_conjugate = conjugate((s[QUATERNION], s[QUATERNION + 1], s[QUATERNION + 2], s[QUATERNION + 3]))
    acc_norm = math.sqrt(dot3(acc, acc))
    mag_norm = math.sqrt(dot3(mag, mag))
    dip = s[MAGNETIC_DIP]
    h = w.measurement_matrix
    for j in range(3):
        h[j, j] = 1.0
        w.residual[j] = gyr[j] - s[RATE + j]
    for m in range(2):
        earth = (0.0, 0.0, 1.0) if m == 0 else (0.0, math.cos(dip), -math.sin(dip))
        block = w.fit.basis_jacobian
        rotation_jacobian(q_conjugate, earth, block)  # d(M(q*) y_E)/dq*, and dq*/dq = diag(1, -1, -1, -1)
        rotation_matrix(q_conjugate, w.matrix)
        for i in range(3):
            for a in range(4):
                h[3 + 3 * m + i, 3 + a] = block[i, a] if a == 0 else -block[i, a]
            measured = acc[i] / acc_norm if m == 0 else (mag[i] / mag_norm if mag_usable else 0.0)
            predicted = w.matrix[i, 0] * earth[0] + w.matrix[i, 1] * earth[1] + w.matrix[i, 2] * earth[2]
            w.residual[3 + 3 * m + i] = measured - predicted
    # S = H P H^T + R; K = P H^T S^-1; x = x- + K (z - h(x-)); P = P- - K H P-
    matmul(h, w.predicted, w.projected)  # H P-
    matmul_transposed(w.projected, h, w.innovation_matrix)
    for i in range(9):
        if i < 3:
            w.innovation_matrix[i, i] += c[GYROSCOPE_VARIANCE]
        elif i < 6:
            w.innovation_matrix[i, i] += c[ACCELEROMETER_VARIANCE]
        else:
            w.innovation_matrix[i, i] += c[MAGNETOMETER_VARIANCE] if mag_usable else LARGE_DEVIATION**2
    cholesky_lower(w.innovation_matrix)
    gain_transposed = w.gain_transposed  # S^-1 H P- = K^T
    gain_transposed[:] = w.projected
    forward_substitute(w.innovation_matrix, gain_transposed)
    backward_substitute_transposed(w.innovation_matrix, gain_transposed)
    for i in range(7):
        total = 0.0
        for r in range(9):
            total += gain_transposed[r, i] * w.residual[r]
        s[RATE + i] += total
    q = normalize((s[QUATERNION], s[QUATERNION + 1], s[QUATERNION + 2], s[QUATERNION + 3]))
    for a in range(4):
        s[QUATERNION + a] = q[a]
    transposed_matmul(gain_transposed, w.projected, w.product)  # K H P-
    for i in range(7):
        for j in range(7):
            w.updated[i, j] = w.predicted[i, j] - w.product[i, j]
    covariance = covariance_of(s)
    for i in range(7):
        for j in range(7):
            covariance[i, j] = (w.updated[i, j] + w.updated[j, i]) * 0.5


@njit
def check_indices(idx, n):
    """The position of the first index outside 0..n-1, or -1."""
    for j in range(idx.shape[0]):
        if idx[j] < 0 or idx[j] >= n:
            return j
    return -1


@njit
def update_rows(state, initialised, c, idx, gyr, acc, mag, dt, mag_valid, q_out, rate_out, trace_out):
    """Row j is one sample of filter idx[j], in order (an index may repeat: a later row sees the
    state its earlier rows left). Writes q_E_S, rate and the covariance trace of each row (NaN
    for a sample without a finite gyro and a finite non-zero accelerometer). Returns the
    position of an index outside the bank (nothing done then), or -1."""
    bad = check_indices(idx, state.shape[0])
    if bad >= 0:
        return bad
    w = workspace()
    measured = np.empty(7)  # z = [gyro - bias, fitted quaternion]
    for j in range(idx.shape[0]):
        i = idx[j]
        s = state[i]
        interval = dt[j]
        if not (interval > 0.0 and interval < math.inf):  # NaN, inf and negative intervals count 0
            interval = 0.0
        g, a, m = gyr[j], acc[j], mag[j]
        acc_square = dot3(a, a)
        mag_square = dot3(m, m)
        usable = math.isfinite(dot3(g, g)) and math.isfinite(acc_square) and acc_square > 1e-18
        mag_usable = mag_valid[j] and math.isfinite(mag_square) and mag_square > 1e-18
        if interval > MAX_INTERVAL_S:
            # after a minute without a sample the prediction means nothing (and beyond ~1e7 s its
            # covariance overflows): start afresh from this sample, keeping what was learnt
            initialised[i] = False
        if not usable:
            if initialised[i]:  # no output; the time counts toward the next sample's interval
                s[SKIPPED_TIME] += interval
                if s[SKIPPED_TIME] > MAX_INTERVAL_S:
                    initialised[i] = False
            for k in range(4):
                q_out[j, k] = math.nan
            for k in range(3):
                rate_out[j, k] = math.nan
            trace_out[j] = math.nan
            continue
        if not initialised[i]:
            initialise(s, c, g, a, m, mag_usable, w)
            initialised[i] = True
        else:
            interval += s[SKIPPED_TIME]
            s[SKIPPED_TIME] = 0.0
            if c[FIRST_APPROACH]:
                first_approach_step(s, c, g, a, m, interval, mag_usable, w)
            else:
                track(s, c, g, a, m, interval, mag_usable, measured, w)
        for k in range(4):
            q_out[j, k] = s[QUATERNION + k]
        for k in range(3):
            rate_out[j, k] = s[RATE + k]
        trace = 0.0
        for k in range(7):
            trace += s[COVARIANCE + 8 * k]
        trace_out[j] = trace
    return -1
