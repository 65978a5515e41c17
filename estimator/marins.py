"""The quaternion EKF of Marins, Yun, Bachmann, McGhee, Zyda (IROS 2001), for many filters at once.

State x = [p, q, r, w, x, y, z]: body angular rate (rad/s) and the quaternion q_E_S. The paper
orders the quaternion scalar last (n = a i + b j + c k + d); here it is scalar first, the
equations are the same with the components permuted.

Process model (eqs. 9-15): each rate is a first-order Gauss-Markov process with time constant
tau, the quaternion integrates n_dot = 1/2 n * omega and is normalised.
Second approach (``MarinsBank``): the measurement is [gyro, fitted quaternion] with H = I; the
quaternion comes from the Gauss-Newton fit of eqs. 20-23 (or Newton, eqs. 24-26).
First approach (``FirstApproachBank``): the measurement is [gyro, accelerometer, magnetometer]
(9 outputs, eqs. 16-19), with the nonlinear measurement Jacobian; kept as a cost reference.

``MarinsParams`` with the defaults is the paper; ``REAL_SENSOR_PARAMS`` switches on what real
sensors need, each an option measured by benchmarks/bench_estimator_accuracy.py --ablation:
dip and strength of the field learnt from the data at rest; the fit kept on the prediction's
hemisphere and projected onto its tangent plane; R in inclination/heading directions (the field
only turns heading); the accelerometer low-passed in the gyro's non-rotating frame (linear
acceleration averages out) with its noise raised by | |acc| - g |; magnetic disturbances rejected
by strength and dip; gyroscope bias averaged at rest; a long tau; gaps restart the fit.

Cost per call (the worker pool calls with 8..60 filters; at that size a numpy call costs its
overhead, about 0.5 us on contiguous operands of one shape and 1.3-2.7 us on strided, broadcast
or transposed ones, so the step is written to make few): the state is packed, one row of
PACKED_SIZE floats per filter, taken and put back once per call (stepped in place in a view
when the call's slots are a contiguous run in order); the quaternion algebra is
constant tensors read off the formulas below on basis vectors, applied with stacked matmul
(one numpy call for all filters, the same kernel for each filter whatever their number); the
exponentials of all first-order processes are one call; q_E_S and the gyro's q_I_S are stepped
as a pair; the Kalman update is one LAPACK Cholesky factorisation per filter of the augmented
matrix [[S, .], [[P-, z - x-]^T, dummy]] (15 x 15), whose lower-left block is the whitened
[P-, z - x-], and one stacked product; the per-filter scalars are packed side by side and stepped
as one filters-last block; any/all tests use np.count_nonzero (0.2 us against ~1 us for a ufunc
reduce); buffers of each call size are reused.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np

from margsuit.estimator import quaternion_fit as fit
from margsuit.estimator import smallmatrix as sm

STATE_SIZE = 7
CHUNK = 768  # filters per inner step: the temporaries stay in cache; results are per filter
LARGE_DEVIATION = 10.0  # rad, measurement deviation of an unusable direction (no information)
MAX_INTERVAL_S = 60.0  # s without a usable sample after which a filter starts afresh from its next one


@dataclass(frozen=True)
class MarinsParams:
    """Tuning, independent of the sampling rate. Defaults: the paper's filter (``marins-paper``)."""

    rate_time_constant: float = 0.5  # s, tau of the Gauss-Markov rate model (eqs. 9-11)
    rate_deviation: float = 10.0  # rad/s, stationary deviation of the rate process
    gyroscope_noise: float = 0.01  # rad/s, deviation of a gyroscope sample
    quaternion_noise: float = 0.02  # deviation of each fitted quaternion component (isotropic R)
    orientation_walk: float = 0.0  # rad/sqrt(s), random walk of the orientation (paper: none)
    rate_noise_in_orientation: bool = False  # the rate noise within an interval also turns q (gaps)
    initial_rate_deviation: float = 1.0  # rad/s, P0 of the rates
    initial_quaternion_deviation: float = 0.1  # P0 of the quaternion components
    fit_method: str = "gauss-newton"  # "gauss-newton" (eqs. 20-23) or "newton" (eqs. 24-26)
    fit_iterations: int = 1  # fit iterations per sample while tracking (paper: about 1 suffices)
    initial_fit_iterations: int = 8  # fit iterations on a filter's first sample
    exact_integration: bool = False  # q * exp(omega dt / 2) instead of the Euler step of eq. 15
    gravity: float = 9.81  # m/s^2, magnitude of the specific force at rest
    magnetic_dip: float = 0.0  # rad, assumed dip of the earth field (used when not estimated)
    estimate_magnetic_reference: bool = False  # take dip and field strength from the data
    magnetic_reference_time: float = 30.0  # s, averaging time of the dip and field strength
    magnetic_norm_tolerance: float = 0.0  # fraction of field strength beyond which mag is rejected; 0 = never
    magnetic_dip_tolerance: float = 0.0  # rad of dip deviation beyond which mag is rejected; 0 = never
    gap_time: float = 0.0  # s, an interval longer than this restarts the fit and low-pass; 0 = never
    magnetic_new_field_time: float = 20.0  # s, a steady new field is adopted as reference after this
    keep_hemisphere: bool = False  # flip the fitted quaternion onto the prediction's hemisphere
    tangent_innovation: bool = False  # project the fit onto the prediction's tangent plane, z / (z . q-)
    magnetometer_weight: float = 1.0  # weight of the field against gravity in the fit
    decoupled_noise: bool = False  # R in inclination/heading directions instead of isotropic
    inclination_noise: float = 0.05  # rad, deviation of the fitted inclination (decoupled_noise)
    heading_noise: float = 0.1  # rad, deviation of the fitted heading (decoupled_noise)
    acceleration_lowpass_time: float = 0.0  # s, low-pass the accelerometer in the earth frame first; 0 = off
    acceleration_tolerance: float = 0.0  # m/s^2, |acc| - g that doubles the inclination variance; 0 = off
    acceleration_gate: float = 0.0  # m/s^2, |acc| - g beyond which the accelerometer is ignored; 0 = off
    gyroscope_bias: bool = False  # estimate the gyroscope bias while at rest
    rest_filter_time: float = 0.5  # s, low-pass time constant of the rest detector
    rest_gyroscope_threshold: float = 0.03  # rad/s, largest gyro deviation from its low-pass at rest
    rest_accelerometer_threshold: float = 0.3  # m/s^2, largest acc deviation from its low-pass at rest
    rest_time: float = 1.0  # s, duration of rest before the bias is averaged
    bias_time: float = 10.0  # s, averaging time constant of the bias at rest (after a running mean)
    bias_limit: float = 0.05  # rad/s, largest bias accepted


PAPER_PARAMS = MarinsParams()

REAL_SENSOR_PARAMS = MarinsParams(
    rate_time_constant=100.0,  # long: e^(-dt/tau) would otherwise shrink every integrated rate
    gyroscope_noise=0.005,
    orientation_walk=0.01,
    rate_noise_in_orientation=True,
    gap_time=0.25,
    exact_integration=True,
    estimate_magnetic_reference=True,
    magnetic_norm_tolerance=0.1,
    magnetic_dip_tolerance=np.radians(10.0),
    keep_hemisphere=True,
    tangent_innovation=True,
    magnetometer_weight=0.05,
    fit_iterations=1,
    decoupled_noise=True,
    inclination_noise=0.2,
    heading_noise=2.0,
    acceleration_lowpass_time=3.0,
    acceleration_tolerance=1.0,
    acceleration_gate=4.0,
    gyroscope_bias=True,
)


@dataclass
class MarinsState:
    """Everything that changes, per filter (leading axis n). Read and set for checkpoints."""

    # the packed row follows this order: q_E_S and q_I_S side by side (one product for both), the
    # two low-passes side by side (one low-pass step for both)
    x: np.ndarray  # (n, 7) [rate (rad/s), q_E_S wxyz]
    gyroscope_orientation: np.ndarray  # (n, 4) q_I_S, the bias-corrected gyro alone integrated
    covariance: np.ndarray  # (n, 7, 7)
    initialised: np.ndarray  # (n,) bool
    skipped_time: np.ndarray  # (n,) s since the last sample used (NaN samples in between)
    gyroscope_bias: np.ndarray  # (n, 3) rad/s
    gyroscope_lowpass: np.ndarray  # (n, 3) rad/s
    accelerometer_lowpass: np.ndarray  # (n, 3) m/s^2
    accelerometer_inertial_lowpass: np.ndarray  # (n, 3) m/s^2, specific force in frame I, low-passed
    rest_duration: np.ndarray  # (n,) s
    magnetic_dip: np.ndarray  # (n,) rad
    magnetic_norm: np.ndarray  # (n,) uT, NaN until known
    magnetic_reference_age: np.ndarray  # (n,) s of undisturbed field averaged so far
    candidate_dip: np.ndarray  # (n,) rad, a new field under test
    candidate_norm: np.ndarray  # (n,) uT
    disturbed_duration: np.ndarray  # (n,) s the field has differed from the reference, steadily

    @classmethod
    def empty(cls, n: int, params: MarinsParams) -> "MarinsState":
        x = np.zeros((n, STATE_SIZE))
        x[:, 3] = 1.0
        return cls(
            x=x,
            covariance=np.broadcast_to(np.eye(STATE_SIZE), (n, STATE_SIZE, STATE_SIZE)).copy(),
            initialised=np.zeros(n, dtype=bool),
            skipped_time=np.zeros(n),
            gyroscope_bias=np.zeros((n, 3)),
            gyroscope_lowpass=np.zeros((n, 3)),
            accelerometer_lowpass=np.zeros((n, 3)),
            gyroscope_orientation=np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
            accelerometer_inertial_lowpass=np.zeros((n, 3)),
            rest_duration=np.zeros(n),
            magnetic_dip=np.full(n, params.magnetic_dip),
            magnetic_norm=np.full(n, np.nan),
            magnetic_reference_age=np.zeros(n),
            candidate_dip=np.zeros(n),
            candidate_norm=np.zeros(n),
            disturbed_duration=np.zeros(n),
        )

    @classmethod
    def views(cls, packed: np.ndarray, initialised: np.ndarray) -> "MarinsState":
        """The state as views into a packed (n, PACKED_SIZE) array (see PACKED_LAYOUT)."""
        fields = {name: packed[:, begin:end] if shape else packed[:, begin] for name, shape, begin, end in PACKED_LAYOUT}
        fields["covariance"] = fields["covariance"].reshape(-1, STATE_SIZE, STATE_SIZE)
        return cls(initialised=initialised, **fields)

    def pack(self) -> np.ndarray:
        """The float fields side by side, (n, PACKED_SIZE)."""
        n = self.x.shape[0]
        return np.concatenate([np.asarray(getattr(self, name), dtype=float).reshape(n, end - begin) for name, _, begin, end in PACKED_LAYOUT], axis=1)


# per-filter scalars: packed last, side by side, so that a step takes them as one filters-last block
SCALAR_FIELDS = ("skipped_time", "rest_duration", "magnetic_dip", "magnetic_norm", "magnetic_reference_age", "candidate_dip", "candidate_norm", "disturbed_duration")


def _packed_layout():
    """(name, per-filter shape, first column, end column) of every float field of MarinsState."""
    shapes = {"x": (STATE_SIZE,), "covariance": (STATE_SIZE, STATE_SIZE), "gyroscope_bias": (3,), "gyroscope_lowpass": (3,)}
    shapes |= {"accelerometer_lowpass": (3,), "gyroscope_orientation": (4,), "accelerometer_inertial_lowpass": (3,)}
    names = [f.name for f in dataclasses.fields(MarinsState) if f.name != "initialised" and f.name not in SCALAR_FIELDS]
    layout, column = [], 0
    for name in names + list(SCALAR_FIELDS):
        shape = shapes.get(name, ())
        size = int(np.prod(shape, dtype=int))
        layout.append((name, shape, column, column + size))
        column += size
    return tuple(layout), column


PACKED_LAYOUT, PACKED_SIZE = _packed_layout()
PACKED_COLUMNS = {name: begin for name, _, begin, _ in PACKED_LAYOUT}  # first column of each field
SCALARS_BEGIN = PACKED_COLUMNS[SCALAR_FIELDS[0]]
MAGNETIC_REFERENCE_ROWS = slice(SCALAR_FIELDS.index("magnetic_dip"), SCALAR_FIELDS.index("magnetic_norm") + 1)  # [dip, strength], side by side


# --- quaternion algebra as constant tensors: each built from its formula on basis vectors ---------


def _multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (k, 4) rows (the formula; the filter uses HAMILTON)."""
    pw, px, py, pz = p[:, 0], p[:, 1], p[:, 2], p[:, 3]
    qw, qx, qy, qz = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=1,
    )


def left_matrix_vector_part(q: np.ndarray) -> np.ndarray:
    """Columns of q * [0, e_j] for j = x, y, z: d(q * [0, v])/dv, shape (k, 4, 3)."""
    return sm.linear(q, LEFT_VECTOR_PART).reshape(-1, 4, 3)


def right_matrix(p: np.ndarray) -> np.ndarray:
    """R(p) with q * p = R(p) q, shape (k, 4, 4)."""
    return sm.linear(p, RIGHT).reshape(-1, 4, 4)


def earth_tangent(q: np.ndarray) -> np.ndarray:
    """Xi with d([0, delta] * q) = Xi delta for an earth-frame rotation delta, shape (k, 4, 3)."""
    return sm.linear(q, EARTH_TANGENT).reshape(-1, 4, 3)


def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """M(q) with M(q) v = q v q*, homogeneous (a rotation for unit q), shape (k, 3, 3)."""
    return sm.bilinear(q, q, ROTATION).reshape(-1, 3, 3)


def _rotation_bilinear(p, q, v):
    """B(p, q) v with B(q, q) v = q v q* = (w^2 - r.r) v + 2 (r.v) r + 2 w (r x v)."""
    return (p[:, 0] * q[:, 0] - sm.dot3(p[:, 1:], q[:, 1:]))[:, None] * v + 2.0 * sm.dot3(p[:, 1:], v)[:, None] * q[:, 1:] + 2.0 * p[:, :1] * sm.cross3(q[:, 1:], v)


def _with_zero_scalar(v):
    return np.concatenate([np.zeros((v.shape[0], 1)), v], axis=1)


HAMILTON = sm.bilinear_tensor(_multiply, 4, 4)  # (16, 4): p * q
LEFT_VECTOR_PART = sm.linear_tensor(lambda q: np.stack([_multiply(q, _with_zero_scalar(e[None])) for e in np.eye(3)], axis=-1), 4)
RIGHT = sm.linear_tensor(lambda p: np.stack([_multiply(e[None], p) for e in np.eye(4)], axis=-1), 4)
EARTH_TANGENT = sm.linear_tensor(lambda q: np.stack([_multiply(_with_zero_scalar(e[None]), q) for e in np.eye(3)], axis=-1), 4)
ROTATION = sm.bilinear_tensor(lambda p, q: np.stack([_rotation_bilinear(p, q, e[None]) for e in np.eye(3)], axis=-1), 4, 4)
# d(M(q) y)/dq as a bilinear form of (q, y): (12, 12) -> (3, 4)
ROTATION_JACOBIAN = sm.bilinear_tensor(lambda q, y: fit.rotation_jacobian(q, y), 4, 3)
# the same with a zero fifth column per row: [J, 0] (12, 15), room for the residual
ROTATION_JACOBIAN_AND_ZERO = np.concatenate([ROTATION_JACOBIAN.reshape(12, 3, 4), np.zeros((12, 3, 1))], axis=2).reshape(12, 15)


def _transition(u):
    """F from u = [e^(-dt/tau), dt/2 n, increment] (eqs. 9-15), the formula TRANSITION is read off."""
    transition = np.zeros((u.shape[0], STATE_SIZE, STATE_SIZE))
    transition[:, :3, :3] = u[:, 0, None, None] * np.eye(3)
    transition[:, 3:, :3] = left_matrix_vector_part(u[:, 1:5])
    transition[:, 3:, 3:] = right_matrix(u[:, 5:9])
    return transition


TRANSITION = sm.linear_tensor(_transition, 9)  # (9, 49)
# [F, F^T] flattened (9, 98): F^T contiguous for the product F P F^T (a transposed operand costs
# twice as much); every entry is one component of u times +-1 or 0, exact either way
TRANSITION_AND_TRANSPOSE = np.concatenate([TRANSITION, TRANSITION.reshape(9, STATE_SIZE, STATE_SIZE).transpose(0, 2, 1).reshape(9, -1)], axis=1)


def multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p * q of (k, 4) rows."""
    return sm.bilinear(p, q, HAMILTON)


def _exp_half(rotation: np.ndarray) -> np.ndarray:
    """exp([0, rotation / 2]) for rotation vectors (..., 3), rad: (..., 4)."""
    angle = np.sqrt(np.vecdot(rotation, rotation))
    half = 0.5 * angle
    if np.count_nonzero(angle < 1e-9):  # count_nonzero: the cheapest any/all test
        small = angle < 1e-9
        scale = np.where(small, 0.5 - angle * angle / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    else:
        scale = np.sin(half) / angle
    increment = np.empty(rotation.shape[:-1] + (4,))
    increment[..., 0] = np.cos(half)  # computed contiguous: the same kernel whatever the layout
    np.multiply(scale[..., None], rotation, out=increment[..., 1:])
    return increment


# --- the filter ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class MarinsCoefficients:
    """Derived once from the params. Every first-order process is 1 - e^(dt c), c in 1/s."""

    rates: np.ndarray  # (5,) c of: rate decay -1/tau, its square -2/tau, acceleration low-pass, rest filter, bias average
    gyroscope_noise: np.ndarray  # (7, 7), R's gyroscope block, zero elsewhere
    isotropic_noise: np.ndarray  # (7, 7), R of the paper: gyroscope block and quaternion_noise^2 I
    rest_limits: np.ndarray  # (3,) squared: gyro and accelerometer deviation from their low-pass, gyro low-pass
    walk: tuple[float, float]  # orientation walk variance = dt (a + b Q_omega dt), (a, b)

    @classmethod
    def of(cls, p: MarinsParams) -> "MarinsCoefficients":
        gyroscope_noise = np.zeros((STATE_SIZE, STATE_SIZE))
        gyroscope_noise[:3, :3] = p.gyroscope_noise**2 * np.eye(3)
        isotropic_noise = gyroscope_noise.copy()
        isotropic_noise[3:, 3:] = p.quaternion_noise**2 * np.eye(4)
        lowpass = -1.0 / p.acceleration_lowpass_time if p.acceleration_lowpass_time > 0.0 else 0.0
        return cls(
            rates=np.array([-1.0 / p.rate_time_constant, -2.0 / p.rate_time_constant, lowpass, -1.0 / p.rest_filter_time, -1.0 / p.bias_time]),
            gyroscope_noise=gyroscope_noise,
            isotropic_noise=isotropic_noise,
            rest_limits=np.square([p.rest_gyroscope_threshold, p.rest_accelerometer_threshold, p.bias_limit]),
            # 1/4 sigma^2 dt, plus the rate noise of the interval integrated, 1/4 Q_omega dt^2 / 3
            walk=(0.25 * p.orientation_walk**2, 0.25 / 3.0 if p.rate_noise_in_orientation else 0.0),
        )


class _Views:
    """The fields of a packed (k, PACKED_SIZE) block as views, and the pairs stepped together."""

    def __init__(self, part: np.ndarray, initialised: np.ndarray) -> None:
        self.state = MarinsState.views(part, initialised)
        self.rate = part[:, 0:3]
        self.q = part[:, 3:7]
        self.quaternions = part[:, 3:11].reshape(-1, 2, 4)  # [q_E_S, q_I_S]
        begin = PACKED_COLUMNS["gyroscope_lowpass"]
        self.lowpasses = part[:, begin : begin + 6].reshape(-1, 2, 3)  # [gyroscope, accelerometer]
        self.scalars = part[:, SCALARS_BEGIN:]  # (k, len(SCALAR_FIELDS))


class _ScalarRows:
    """The SCALAR_FIELDS of a call's filters as rows of one filters-last block (contiguous)."""

    def __init__(self, block: np.ndarray) -> None:
        for name, row in zip(SCALAR_FIELDS, block):
            setattr(self, name, row)


class _Scratch:
    """Buffers for calls of k filters: written and read within one step, nothing kept in them."""

    def __init__(self, k: int) -> None:
        self.rotation = np.empty((k, 2, 3))  # rotation vectors: state rate dt, bias-corrected gyro dt
        self.transition_input = np.empty((k, 9))
        self.product = np.empty((k, STATE_SIZE, STATE_SIZE))
        self.deviations = np.empty((k, 3, 3))
        self.vectors = np.empty((k, 2, 3))  # [accelerometer, magnetometer] in the sensor frame
        self.vectors_acc, self.vectors_mag = self.vectors[:, 0], self.vectors[:, 1]
        self.earth = np.zeros((k, 2, 3))  # [gravity, field] in the earth frame (ENU, magnetic north)
        self.earth[:, 0, 2] = 1.0
        self.fit_weights = np.ones((k, 2, 1, 1))
        self.field = np.empty((2, k))  # the measured field's [dip, strength]
        self.field_deviations = np.empty((2, k))
        self.basis = np.zeros((k, 2, STATE_SIZE))  # [q, e_z * q] (after the rates), the directions of R's quaternion block
        self.coefficients = np.empty((k, 2))
        self.noise_diagonal = np.empty((k, STATE_SIZE))  # R's diagonal terms: gyroscope, 1/4 inclination
        self.predicted = np.empty((k, STATE_SIZE, STATE_SIZE))  # P-
        self.noisy = np.empty((k, STATE_SIZE, STATE_SIZE))  # P- + R
        # [[P- + R, .], [[P-, z - x-]^T, dummy]] (lower triangle), factorised in the update
        self.augmented = np.zeros((k, 2 * STATE_SIZE + 1, 2 * STATE_SIZE + 1))
        self.augmented.reshape(k, -1)[:, (2 * STATE_SIZE + 2) * STATE_SIZE :: 2 * STATE_SIZE + 2] = sm.AUGMENTED_DUMMY
        self.factor = np.empty_like(self.augmented)  # its Cholesky factor
        self.update = np.empty((k, STATE_SIZE + 1, STATE_SIZE))
        self.measured = np.empty((k, STATE_SIZE))  # z = [gyro - bias, fitted quaternion]
        self.scalars = np.empty((len(SCALAR_FIELDS), k))  # the step's scalars, filters last
        self.rows = _ScalarRows(self.scalars)


class MarinsBank:
    """n independent Marins filters (second approach), updated together in numpy.

    The state lives packed, one row of PACKED_SIZE floats per filter: a call takes the rows of
    its filters once, steps them in place and puts them back once."""

    def __init__(self, params: MarinsParams = PAPER_PARAMS, n: int = 15) -> None:
        if params.fit_method not in ("gauss-newton", "newton"):
            raise ValueError(f"unknown fit method {params.fit_method!r}")
        self.params = params
        self.n = n
        empty = MarinsState.empty(n, params)
        self._packed = empty.pack()
        self._initialised = empty.initialised
        self._workspaces: dict[int, tuple[np.ndarray, _Views, _Scratch]] = {}
        self._ranges: dict[tuple[int, int], tuple[np.ndarray, _Views]] = {}  # views of contiguous slots
        self._slots = np.arange(n)
        self._coefficients = MarinsCoefficients.of(params)
        # |strength / reference - 1|, |dip - reference| beyond which the field is disturbed (inf: never)
        self._field_tolerances = np.array([t if t > 0.0 else np.inf for t in (params.magnetic_norm_tolerance, params.magnetic_dip_tolerance)])

    # public API ---------------------------------------------------------------------------------

    @property
    def state(self) -> MarinsState:
        """The live state (views: writing them writes the bank)."""
        return MarinsState.views(self._packed, self._initialised)

    def update(self, idx, gyr, acc, mag, dt, mag_valid):
        """One sample for each filter in ``idx`` (unique). Returns q (k, 4), rate (k, 3), cov_trace (k,)."""
        idx = np.asarray(idx, dtype=np.intp).reshape(-1)
        k = idx.shape[0]
        if k == 0:
            return np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0)
        part, views, scratch, inputs = self._workspace(k)
        inputs[:, 0] = np.asarray(gyr, dtype=float).reshape(k, 3)
        inputs[:, 1] = np.asarray(acc, dtype=float).reshape(k, 3)
        if mag is None:
            inputs[:, 2] = np.nan
        else:
            inputs[:, 2] = np.asarray(mag, dtype=float).reshape(k, 3)
        dt = np.asarray(dt, dtype=float)
        if dt.shape != (k,):
            dt = np.full(k, dt)
        dt = np.fmax(dt, 0.0)  # NaN, inf and negative intervals count 0
        if np.count_nonzero(dt == np.inf):
            dt = np.where(dt < np.inf, dt, 0.0)
        # usable: finite gyro, a finite non-zero accelerometer (magnetometer: flagged valid too)
        squares = np.vecdot(inputs, inputs)  # |gyr|^2, |acc|^2, |mag|^2, NaN or inf where a component is
        fine = np.isfinite(squares) & (squares > USABLE_SQUARES)
        usable = fine[:, 0] & fine[:, 1]
        mag_usable = fine[:, 2] & np.asarray(mag_valid, dtype=bool)
        started = self._initialised[idx]
        if np.count_nonzero(dt > MAX_INTERVAL_S):
            # after a minute without a sample the prediction means nothing (and beyond ~1e7 s its
            # covariance overflows): start afresh from this sample, keeping the gyroscope bias
            stale = dt > MAX_INTERVAL_S
            self._initialised[idx[stale]] = False
            started = started & ~stale

        if np.count_nonzero(usable & started) == k:  # the steady state: every filter tracking
            if k <= CHUNK:
                return self._track(idx, part, views, scratch, inputs, dt, mag_usable)
            outputs = []
            for begin in range(0, k, CHUNK):
                c = slice(begin, begin + CHUNK)
                chunk = self._workspace(idx[c].shape[0])
                chunk[3][:] = inputs[c]
                outputs.append(self._track(idx[c], *chunk, dt[c], mag_usable[c]))
            return tuple(np.concatenate(column) for column in zip(*outputs))

        q_out = np.full((k, 4), np.nan)
        rate_out = np.full((k, 3), np.nan)
        trace_out = np.full(k, np.nan)
        # NaN samples: no output, the time counts toward the next sample's interval
        skipped = ~usable & started
        skipped_column = PACKED_COLUMNS["skipped_time"]
        self._packed[idx[skipped], skipped_column] += dt[skipped]
        stale = skipped & (self._packed[idx, skipped_column] > MAX_INTERVAL_S)
        if np.count_nonzero(stale):  # a long run of unusable samples: start afresh from the next usable one
            self._initialised[idx[stale]] = False
            started = started & ~stale
        for rows, step in ((usable & ~started, self._initialise), (usable & started, self._step)):
            selected = np.flatnonzero(rows)
            for begin in range(0, selected.size, CHUNK):
                where = selected[begin : begin + CHUNK]
                self._step_rows(step, idx, where, inputs, dt, mag_usable, q_out, rate_out, trace_out)
        return q_out, rate_out, trace_out

    def _track(self, idx, part, views, scratch, inputs, dt, mag_usable):
        """The steady state for up to CHUNK filters: one take, the step in a reused workspace, one
        put; slots a, a+1, ..., b-1 in order are stepped in place in a view of the packed state
        (the same arithmetic on rows of the same strides: the same bits)."""
        k = idx.shape[0]
        first = int(idx[0])
        if 0 <= first <= self.n - k and np.count_nonzero(idx == self._slots[first : first + k]) == k:
            key = (first, k)
            if key not in self._ranges:
                if len(self._ranges) > 64:
                    self._ranges.clear()
                view = self._packed[first : first + k]
                self._ranges[key] = view, _Views(view, views.state.initialised)
            part, views = self._ranges[key]
            self._step(views, scratch, inputs, dt, mag_usable)
        else:
            self._packed.take(idx, axis=0, out=part, mode="wrap")  # idx is checked by the caller
            self._step(views, scratch, inputs, dt, mag_usable)
            self._packed[idx] = part
        x = part[:, :STATE_SIZE].copy()
        return x[:, 3:], x[:, :3], np.vecdot(part[:, TRACE_COLUMNS], ONES_7)

    def _step_rows(self, step, idx, where, inputs, dt, mag_usable, q_out, rate_out, trace_out):
        """``step`` (initialise or step) on rows ``where`` of the call, outputs written in place."""
        filters = idx[where]
        part = self._packed[filters]
        initialised = self._initialised[filters]
        step(_Views(part, initialised), self._workspace(where.size)[2], inputs[where], dt[where], mag_usable[where])
        self._packed[filters] = part
        self._initialised[filters] = initialised
        q_out[where] = part[:, 3:7]
        rate_out[where] = part[:, 0:3]
        trace_out[where] = np.vecdot(part[:, TRACE_COLUMNS], ONES_7)

    def _workspace(self, k: int) -> tuple[np.ndarray, _Views, _Scratch, np.ndarray]:
        """Buffers reused by calls of k filters: packed rows, their views, scratch, inputs (k, 3, 3)."""
        if k not in self._workspaces:
            if len(self._workspaces) > 64:
                self._workspaces.clear()
            part = np.empty((k, PACKED_SIZE))
            scratch = _Scratch(k)
            scratch.noise_diagonal[:, :3] = self.params.gyroscope_noise**2
            self._workspaces[k] = part, _Views(part, np.ones(k, dtype=bool)), scratch, np.empty((k, 3, 3))
        return self._workspaces[k]

    def reset(self, idx) -> None:
        """Restart those filters from their next sample."""
        idx = np.asarray(idx, dtype=np.intp).reshape(-1)
        fresh = MarinsState.empty(len(idx), self.params)
        self._packed[idx] = fresh.pack()
        self._initialised[idx] = False

    def get_state(self) -> MarinsState:
        return copy.deepcopy(self.state)

    def set_state(self, state: MarinsState) -> None:
        if state.x.shape != (self.n, STATE_SIZE):
            raise ValueError(f"state is for {state.x.shape[0]} filters, this bank has {self.n}")
        self._packed = state.pack()
        self._initialised = np.array(state.initialised, dtype=bool)
        self._ranges.clear()  # views of the previous array

    # steps: each writes its filters' state in place --------------------------------------------

    def _initialise(self, v: _Views, w: _Scratch, inputs, dt, mag_usable) -> None:
        """First sample: the quaternion fit of that sample (eqs. 20-23) from a closed-form start."""
        p = self.params
        s = v.state
        gyr, acc, mag = inputs[:, 0], inputs[:, 1], inputs[:, 2]
        norms = sm.rows_norm(inputs[:, 1:])
        body = inputs[:, 1:] / np.where(np.isfinite(norms) & (norms > 0.0), norms, 1.0)[:, :, None]
        body[:, 1] = np.where(mag_usable[:, None], body[:, 1], 0.0)
        if p.estimate_magnetic_reference:
            dip = np.arcsin(np.clip(-sm.rows_dot(body[:, 0], body[:, 1]), -1.0, 1.0))
            s.magnetic_dip[:] = np.where(mag_usable, dip, s.magnetic_dip)
            s.magnetic_norm[:] = np.where(mag_usable, norms[:, 1], s.magnetic_norm)
            s.magnetic_reference_age[:] = np.where(mag_usable, 0.0, s.magnetic_reference_age)
        start = fit.coarse_quaternion(acc, np.where(mag_usable[:, None], mag, np.nan))
        earth = self._earth(w, s.magnetic_dip)
        q = self._fit(w, start, body, earth, mag_usable * p.magnetometer_weight, p.initial_fit_iterations)
        s.x[:, :3] = gyr - s.gyroscope_bias
        s.x[:, 3:] = q
        s.covariance[:] = np.diag(np.r_[np.full(3, p.initial_rate_deviation**2), np.full(4, p.initial_quaternion_deviation**2)])
        s.initialised[:] = True
        s.skipped_time[:] = 0.0
        s.gyroscope_lowpass[:] = gyr
        s.accelerometer_lowpass[:] = acc
        s.gyroscope_orientation[:] = q
        s.accelerometer_inertial_lowpass[:] = sm.mat_vec(rotation_matrix(q), acc)
        s.rest_duration[:] = 0.0

    @staticmethod
    def _earth(w: _Scratch, dip) -> np.ndarray:
        """[gravity, field] in the earth frame: up, and [0, cos dip, -sin dip] (k, 2, 3)."""
        earth = w.earth
        dip = np.ascontiguousarray(dip)  # a packed column: contiguous, the same cos/sin loop for any k
        earth[:, 1, 1] = np.cos(dip)
        earth[:, 1, 2] = -np.sin(dip)
        return earth

    def _fit(self, w: _Scratch | None, start, body, earth, mag_weight, iterations, start_is_unit=False):
        """Gauss-Newton (eqs. 20-23) or Newton (eqs. 24-26) fit of the unit vectors ``body``
        (k, 2, 3) [gravity, field] onto ``earth`` from ``start``; the field weighs ``mag_weight``.
        ``w``: scratch of this k (or None)."""
        k = start.shape[0]
        q = start if start_is_unit else sm.unit_rows(start)
        if self.params.fit_method == "newton":
            weights = np.ones((k, 2))
            weights[:, 1] = mag_weight
            for _ in range(iterations):
                q = fit.newton_step(q, body, earth, weights)
            return sm.unit_rows(q)
        weights = np.ones((k, 2, 1, 1)) if w is None else w.fit_weights  # W = diag(1 x3, mag_weight x3)
        weights[:, 1, 0, 0] = mag_weight
        earth_rows = earth.reshape(k, 6)
        for i in range(iterations):
            # [J, eps]: J_m = d(M(q) y_m)/dq (eq. 22) for both vectors, one bilinear form of (q, y_m),
            # and eps = y_E - M(q) y_S (eq. 20), M(q) y = 1/2 J q (homogeneous), (k, 6, 5)
            stacked = np.matmul((q[:, None, :, None] * body[:, :, None, :]).reshape(k, 2, 12), ROTATION_JACOBIAN_AND_ZERO).reshape(k, 6, 5)
            jacobian = stacked[:, :, :4]
            np.subtract(earth_rows, 0.5 * np.vecdot(jacobian, q[:, None, :]), out=stacked[:, :, 4])
            weighted = (jacobian.reshape(k, 2, 3, 4) * weights).reshape(k, 6, 4).transpose(0, 2, 1)  # J^T W
            # q <- q + (J^T W J + mu I)^-1 (J^T W eps - mu (q - start))  (eq. 23, with a weak prior
            # that keeps heading where it started when there is no field)
            normal = np.matmul(weighted, stacked)  # [J^T W J, J^T W eps]
            normal += GAUSS_NEWTON_PRIOR_MATRIX
            gradient = normal[:, :, 4:]
            if q is not start:  # the prior's pull is zero on the first step from a unit start
                gradient -= GAUSS_NEWTON_PRIOR * (q - start)[:, :, None]
            q = q + _solve(normal[:, :, :4], gradient)[:, :, 0]
        return sm.unit_rows(q)

    def _predict(self, s: MarinsState, dt):
        """x- = f(x), P- = F P F^T + Q (eqs. 9-15, discretised for the measured interval dt);
        the cost reference's prediction (FirstApproachBank). MarinsBank._step does the same inline."""
        p = self.params
        k = dt.shape[0]
        rate = s.x[:, :3]
        q = s.x[:, 3:]
        decay = np.exp(dt * self._coefficients.rates[0])  # Gauss-Markov: omega_k+1 = e^(-dt/tau) omega_k
        if p.exact_integration:
            increment = _exp_half(rate * dt[:, None])
        else:
            increment = np.concatenate([np.ones((k, 1)), 0.5 * dt[:, None] * rate], axis=1)
        q_predicted = sm.unit_rows(multiply(q, increment))  # n+ = n + dt/2 n * omega, normalised
        transition = sm.linear(np.concatenate([decay[:, None], (0.5 * dt)[:, None] * q, increment], axis=1), TRANSITION).reshape(k, STATE_SIZE, STATE_SIZE)
        covariance = np.matmul(np.matmul(transition, s.covariance), transition.transpose(0, 2, 1))
        rate_variance = p.rate_deviation**2 * (1.0 - decay * decay)  # discrete Gauss-Markov noise
        covariance.reshape(k, -1)[:, RATE_DIAGONAL] += rate_variance[:, None]
        if p.orientation_walk > 0.0 or p.rate_noise_in_orientation:
            walk = dt * (self._coefficients.walk[0] + self._coefficients.walk[1] * rate_variance * dt)
            covariance[:, 3:, 3:] += walk[:, None, None] * (np.eye(4) - q_predicted[:, :, None] * q_predicted[:, None, :])
        return decay[:, None] * rate, q_predicted, covariance

    def _step(self, v: _Views, w: _Scratch, inputs, dt, mag_usable) -> None:
        """One tracking step: prediction (eqs. 9-15), fit (eqs. 20-23), update with H = I."""
        p = self.params
        c = self._coefficients
        s = v.state
        k = dt.shape[0]
        gyr, raw_acc, mag = inputs[:, 0], inputs[:, 1], inputs[:, 2]
        t = w.rows  # the scalar fields, contiguous rows of w.scalars (put back at the end)
        np.copyto(w.scalars, v.scalars.T)
        if np.count_nonzero(t.skipped_time):  # time of NaN samples since the last one used
            dt = dt + t.skipped_time
            t.skipped_time[:] = 0.0
        dt_column = dt[:, None]
        # 1 - e^(dt c) of every first-order process at once: [rate decay, its square, acceleration
        # low-pass, rest filter, bias average]
        fading = -np.expm1(dt_column * c.rates)
        decay = 1.0 - fading[:, 0]  # Gauss-Markov rates: omega_k+1 = e^(-dt/tau) omega_k  (eqs. 9-11)

        at_rest = self._update_bias(v, w, inputs, dt, fading) if p.gyroscope_bias else None
        lowpass = p.acceleration_lowpass_time > 0.0
        if p.gap_time > 0.0:
            gap = dt > p.gap_time
            any_gap = np.count_nonzero(gap) > 0
        else:
            gap, any_gap = None, False

        # --- prediction: q_E_S and (with the low-pass) the gyro's own q_I_S in one product ---
        pairs = 2 if lowpass else 1
        rotation = w.rotation[:, :pairs]
        np.multiply(v.rate, dt_column, out=rotation[:, 0])
        measured = w.measured  # z = [rate, quaternion] of the update
        corrected = np.subtract(gyr, s.gyroscope_bias, out=measured[:, :3])  # the rate measurement
        if lowpass:
            np.multiply(corrected, dt_column, out=rotation[:, 1])
        if p.exact_integration:
            increments = _exp_half(rotation)  # q * exp(omega dt / 2)
        else:
            increments = np.empty((k, pairs, 4))  # eq. 15: n + dt/2 n * omega = n * [1, omega dt / 2]
            increments[:, :, 0] = 1.0
            np.multiply(rotation, 0.5, out=increments[:, :, 1:])
        quaternions = v.quaternions[:, :pairs]
        # F = [[e^(-dt/tau) I, 0], [dn+/domega, dn+/dn]] = [[e^(-dt/tau) I, 0], [dt/2 Lv(n), R(increment)]]
        u = w.transition_input
        u[:, 0] = decay
        np.multiply(0.5 * dt_column, v.q, out=u[:, 1:5])
        u[:, 5:] = increments[:, 0]
        transitions = np.matmul(u[:, None, :], TRANSITION_AND_TRANSPOSE).reshape(k, 2, STATE_SIZE, STATE_SIZE)  # F, F^T
        product = np.matmul((quaternions[:, :, :, None] * increments[:, :, None, :]).reshape(k, pairs, 16), HAMILTON)
        np.divide(product, np.sqrt(np.vecdot(product, product))[:, :, None], out=quaternions)  # normalised
        x_predicted = s.x  # holds the prediction until the update
        rate_predicted, q_predicted = v.rate, v.q
        rate_predicted *= decay[:, None]
        # P- = F P F^T + Q  (eqs. 9-15, discretised for the measured interval dt)
        covariance = np.matmul(np.matmul(transitions[:, 0], s.covariance, out=w.product), transitions[:, 1], out=w.predicted)
        flat = covariance.reshape(k, STATE_SIZE * STATE_SIZE)
        rate_variance = p.rate_deviation**2 * fading[:, 1]  # discrete Gauss-Markov noise, sigma^2 (1 - e^(-2 dt/tau))
        flat[:, RATE_DIAGONAL] += rate_variance[:, None]
        if p.orientation_walk > 0.0 or p.rate_noise_in_orientation:
            # random walk of the orientation, tangent to the unit sphere: walk (I - q q^T)
            walk = dt * (c.walk[0] + c.walk[1] * rate_variance * dt)
            covariance[:, 3:, 3:] -= (walk[:, None] * q_predicted)[:, :, None] * q_predicted[:, None, :]
            flat[:, QUATERNION_DIAGONAL] += walk[:, None]

        # --- the vectors to fit: accelerometer (low-passed in frame I) and magnetometer ---
        vectors = w.vectors
        if lowpass or p.estimate_magnetic_reference:
            matrices = np.matmul((quaternions[:, :, :, None] * quaternions[:, :, None, :]).reshape(k, pairs, 16), ROTATION)  # M(q-), M(q_I_S)
        if lowpass:
            # linear acceleration averages out in a non-rotating frame (velocity stays bounded):
            # low-pass the specific force in frame I of the gyro alone (not moved by the
            # corrections, so a constant error stays visible), then look at it from the sensor now
            matrix_i_s = matrices[:, 1].reshape(k, 3, 3)
            inertial = s.accelerometer_inertial_lowpass
            inertial += fading[:, 2:3] * (np.vecdot(matrix_i_s, raw_acc[:, None, :]) - inertial)
            if any_gap:
                inertial[gap] = sm.mat_vec(matrix_i_s[gap], raw_acc[gap])  # stale after a gap
            np.vecdot(matrix_i_s.transpose(0, 2, 1), inertial[:, None, :], out=w.vectors_acc)
        else:
            w.vectors_acc[:] = raw_acc
        w.vectors_mag[:] = mag
        if np.count_nonzero(mag_usable) < mag_usable.size:
            vectors[~mag_usable, 1] = UNIT_Z  # finite, weighs nothing
        norms = np.sqrt(np.vecdot(vectors, vectors))
        acc_norm = norms[:, 0]
        body = vectors / norms[:, :, None]  # [up, field direction] in the sensor frame
        if p.estimate_magnetic_reference:
            mag_usable = self._update_magnetic_reference(w, t, matrices[:, 0, 6:9], acc_norm, body[:, 1], norms[:, 1], mag_usable, dt, gap if any_gap else None, at_rest)

        # --- measured quaternion: fit from the prediction (eqs. 20-23; about one step while tracking) ---
        mag_weight = mag_usable * p.magnetometer_weight
        earth = self._earth(w, t.magnetic_dip)
        q_measured = self._fit(w, q_predicted, body, earth, mag_weight, p.fit_iterations, start_is_unit=True)
        if any_gap:
            # after a gap the prediction may be far off: fit as on a first sample (from the closed
            # form with a field, from the prediction's heading without)
            rows = np.flatnonzero(gap)
            start = np.where(mag_usable[rows, None], fit.coarse_quaternion(raw_acc[rows], mag[rows]), q_predicted[rows])
            q_measured[rows] = self._fit(None, start, body[rows], earth[rows], mag_weight[rows], p.initial_fit_iterations)
        if p.keep_hemisphere or p.tangent_innovation:
            alignment = np.vecdot(q_measured, q_predicted)
            if p.tangent_innovation:
                # the additive update moves q- in its tangent plane: the point there that normalises
                # to the fit is z / (z . q-), so a large innovation (after a gap) is not cut short;
                # its sign keeps the fit on the prediction's hemisphere
                scale = np.maximum(np.abs(alignment), 0.1)
                if p.keep_hemisphere:
                    scale = np.copysign(scale, alignment)
                np.divide(q_measured, scale[:, None], out=measured[:, 3:])
            else:
                measured[:, 3:] = np.where((alignment < 0.0)[:, None], -q_measured, q_measured)
        else:
            measured[:, 3:] = q_measured

        # --- update, H = I: K = P- S^-1, S = P- + R; x = x- + K (z - x-); P = P- - P- S^-1 P- ---
        # With L L^T = S, Y = L^-1 P-, y = L^-1 (z - x-): K (z - x-) = Y^T y, P = P- - Y^T Y.
        # All three from one Cholesky factorisation of [[S, .], [[P-, z - x-]^T, dummy]]: its lower-left
        # block is [P-, z - x-]^T L^-T = [Y^T; y^T].
        augmented = w.augmented
        self._measurement_noise(w, q_predicted, acc_norm, mag_usable, covariance, augmented[:, :STATE_SIZE, :STATE_SIZE])
        augmented[:, STATE_SIZE : 2 * STATE_SIZE, :STATE_SIZE] = covariance  # (a contiguous P- is cheaper to work on at large k)
        np.subtract(measured, x_predicted, out=augmented[:, 2 * STATE_SIZE, :STATE_SIZE])
        whitened = sm.augmented_cholesky_rows(augmented, STATE_SIZE, w.factor)  # (k, 8, 7): [Y^T; y^T]
        update = np.matmul(whitened, whitened[:, :STATE_SIZE].transpose(0, 2, 1), out=w.update)  # [Y^T Y; y^T Y]
        x_predicted += update[:, STATE_SIZE]
        q_predicted /= np.sqrt(np.vecdot(q_predicted, q_predicted))[:, None]
        updated = np.subtract(covariance, update[:, :STATE_SIZE], out=w.product)
        symmetric = np.add(updated, updated.transpose(0, 2, 1), out=w.noisy)
        np.multiply(symmetric, 0.5, out=s.covariance)
        np.copyto(v.scalars, w.scalars.T)

    def _measurement_noise(self, w: _Scratch, q, acc_norm, mag_usable, covariance, out):
        """covariance + R into ``out`` (k, 7, 7). R: gyroscope block, then the fitted quaternion's
        block (isotropic, or in earth-frame inclination/heading directions with adaptive deviations)."""
        p = self.params
        k = q.shape[0]
        if not p.decoupled_noise:
            np.add(covariance, self._coefficients.isotropic_noise, out=out)
            if np.count_nonzero(mag_usable) < mag_usable.size:
                # no field: the fit keeps the predicted heading; say so in R, not only in z
                heading = earth_tangent(q)[:, :, 2]  # dq = 1/2 Xi delta
                out[:, 3:, 3:] += (0.25 * LARGE_DEVIATION**2 * (~mag_usable).astype(float))[:, None, None] * (heading[:, :, None] * heading[:, None, :])
            return
        # variances of the fitted inclination (two directions) and heading, rad^2
        inclination = p.inclination_noise**2
        if p.acceleration_tolerance > 0.0 or p.acceleration_gate > 0.0:
            excess = acc_norm - p.gravity
            if p.acceleration_tolerance > 0.0:
                inclination = inclination * (1.0 + np.square(excess / p.acceleration_tolerance))
            else:
                inclination = np.full(k, inclination)
            if p.acceleration_gate > 0.0:
                gated = np.abs(excess) > p.acceleration_gate
                if np.count_nonzero(gated):
                    inclination = np.where(gated, LARGE_DEVIATION**2, inclination)
        else:
            inclination = np.full(k, inclination)
        heading = p.heading_noise**2 if np.count_nonzero(mag_usable) == k else np.where(mag_usable, p.heading_noise**2, LARGE_DEVIATION**2)
        # R_q = 1/4 Xi diag(inclination, inclination, heading) Xi^T + 1/4 inclination_noise^2 q q^T
        # (radial: tiny, the fit and the prediction are both unit), Xi = [e_x q, e_y q, e_z q].
        # {q, e_x q, e_y q, e_z q} is orthonormal for unit q, so Xi_x Xi_x^T + Xi_y Xi_y^T =
        # I - q q^T - Xi_z Xi_z^T: R_q = 1/4 [i I + (i0 - i) q q^T + (h - i) Xi_z Xi_z^T]
        basis = w.basis  # [q, e_z * q] in the quaternion's rows of the state, zero in the rates'
        basis[:, 0, 3:] = q
        np.multiply(q[:, ::-1], E_Z_LEFT_SIGNS, out=basis[:, 1, 3:])  # e_z * q = [-z, -y, x, w]
        coefficients = w.coefficients
        np.subtract(p.inclination_noise**2, inclination, out=coefficients[:, 0])
        np.subtract(heading, inclination, out=coefficients[:, 1])
        coefficients *= 0.25
        noise = np.matmul((basis * coefficients[:, :, None]).transpose(0, 2, 1), basis)  # R, (k, 7, 7)
        diagonal = w.noise_diagonal  # [gyroscope_noise^2 x3 (set with the scratch), 1/4 inclination x4]
        np.multiply(0.25, inclination[:, None], out=diagonal[:, 3:])
        noise.reshape(k, STATE_SIZE * STATE_SIZE)[:, :: STATE_SIZE + 1] += diagonal
        np.add(covariance, noise, out=out)

    def _update_bias(self, v: _Views, w: _Scratch, inputs, dt, fading):
        """Rest detector on low-passed gyro and accelerometer; at rest the bias follows the gyro.
        Returns the filters at rest."""
        p = self.params
        s = v.state
        lowpasses = v.lowpasses  # [gyroscope, accelerometer]
        lowpasses += fading[:, 3, None, None] * (inputs[:, :2] - lowpasses)
        deviations = w.deviations  # |gyr - its low-pass|, |acc - its low-pass|, |gyro low-pass|
        np.subtract(inputs[:, :2], lowpasses, out=deviations[:, :2])
        deviations[:, 2] = s.gyroscope_lowpass
        still = np.logical_and.reduce(np.vecdot(deviations, deviations) < self._coefficients.rest_limits, axis=1)
        rest = w.rows.rest_duration
        rest += dt
        rest *= still  # zero when moving
        at_rest = rest > p.rest_time
        if np.count_nonzero(at_rest):
            # the mean over this rest so far, then an average over the last bias_time
            averaged = np.maximum(rest - p.rest_time, dt)
            beta = np.where(at_rest, np.maximum(dt / averaged, fading[:, 4]), 0.0)[:, None]
            s.gyroscope_bias += beta * (s.gyroscope_lowpass - s.gyroscope_bias)
        return at_rest

    def _update_magnetic_reference(self, w: _Scratch, s: _ScalarRows, vertical_row, acc_norm, mag_unit, mag_norm, mag_usable, dt, gap, at_rest):
        """Average the field's dip (in the predicted earth frame) and strength while undisturbed;
        reject disturbed samples; adopt a new, steady field after a while. Returns usable rows.
        After a gap the prediction says nothing about the dip: only the strength is checked."""
        p = self.params
        # dip from the earth-frame vertical of the field: (M(q) m)_z = third row of M(q) . m;
        # [dip, strength] as the rows of one block, beside the reference's [dip, strength] rows
        field = w.field
        dip = np.arcsin(np.minimum(np.maximum(-np.vecdot(vertical_row, mag_unit), -1.0), 1.0), out=field[0])
        field[1] = mag_norm
        mag_norm = field[1]
        if np.count_nonzero(s.magnetic_norm == s.magnetic_norm) < s.magnetic_norm.size:  # NaN until known
            fresh = mag_usable & np.isnan(s.magnetic_norm)  # first field of a 6-axis start
            s.magnetic_dip[:] = np.where(fresh, dip, s.magnetic_dip)
            s.magnetic_norm[:] = np.where(fresh, mag_norm, s.magnetic_norm)
            reference_norm = np.where(np.isnan(s.magnetic_norm), 1.0, s.magnetic_norm)
        else:
            reference_norm = s.magnetic_norm
        # disturbed: strength or dip off the reference (the dip not after a gap)
        deviations = w.field_deviations  # (2, k): strength ratio - 1, dip difference
        np.divide(mag_norm, reference_norm, out=deviations[0])
        deviations[0] -= 1.0
        np.subtract(dip, s.magnetic_dip, out=deviations[1])
        far = np.abs(deviations) > self._field_tolerances[:, None]
        if gap is not None:  # None: no gap in this call
            far[1] &= ~gap
        far = far[0] | far[1]
        disturbed = mag_usable & far
        # learn while at rest (the rest detector runs with the gyroscope bias), else while calm
        calm = at_rest if at_rest is not None else np.abs(acc_norm - p.gravity) < 0.5
        learn = calm & mag_usable
        learn &= ~far
        if gap is not None:
            learn &= ~gap
        if np.count_nonzero(learn):
            age = s.magnetic_reference_age + dt
            alpha = np.minimum(np.maximum(dt / np.maximum(age, 1e-9), dt / p.magnetic_reference_time), 1.0)
            reference = w.scalars[MAGNETIC_REFERENCE_ROWS]  # [dip, strength]
            np.copyto(reference, reference + alpha * (field - reference), where=learn)
            np.copyto(s.magnetic_reference_age, age, where=learn)
        if not np.count_nonzero(disturbed):  # nothing under test: the candidate restarts with the next disturbance
            s.disturbed_duration[:] = 0.0
            return mag_usable
        # a new field: steady (close to the candidate) for magnetic_new_field_time -> the reference
        steady = (
            disturbed
            & (np.abs(mag_norm / np.where(s.candidate_norm > 0, s.candidate_norm, 1.0) - 1.0) < max(p.magnetic_norm_tolerance, 1e-9))
            & (np.abs(dip - s.candidate_dip) < max(p.magnetic_dip_tolerance, 1e-9))
        )
        s.disturbed_duration[:] = np.where(steady, s.disturbed_duration + dt, 0.0)
        restart = disturbed & ~steady
        s.candidate_dip[:] = np.where(restart, dip, np.where(steady, s.candidate_dip + 0.01 * (dip - s.candidate_dip), s.candidate_dip))
        s.candidate_norm[:] = np.where(restart, mag_norm, np.where(steady, s.candidate_norm + 0.01 * (mag_norm - s.candidate_norm), s.candidate_norm))
        adopt = s.disturbed_duration > p.magnetic_new_field_time
        s.magnetic_dip[:] = np.where(adopt, s.candidate_dip, s.magnetic_dip)
        s.magnetic_norm[:] = np.where(adopt, s.candidate_norm, s.magnetic_norm)
        s.magnetic_reference_age[:] = np.where(adopt, 0.0, s.magnetic_reference_age)
        s.disturbed_duration[:] = np.where(adopt, 0.0, s.disturbed_duration)
        return mag_usable & (~disturbed | adopt)


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a^-1 b for stacks (k, n, n), (k, n, m): the LAPACK kernel of np.linalg.solve, per filter,
    without the wrapper's checks (a is positive definite here)."""
    return sm.solve(a, b)


RATE_DIAGONAL = slice(0, 17, 8)  # the rate diagonal of a flattened 7 x 7 matrix (a view)
QUATERNION_DIAGONAL = slice(24, 49, 8)
GAUSS_NEWTON_PRIOR = 1e-6  # mu, the weight of the fit's prior
GAUSS_NEWTON_PRIOR_MATRIX = np.concatenate([GAUSS_NEWTON_PRIOR * np.eye(4), np.zeros((4, 1))], axis=1)  # [mu I, 0]
TRACE_COLUMNS = slice(PACKED_COLUMNS["covariance"], PACKED_COLUMNS["covariance"] + STATE_SIZE * STATE_SIZE, STATE_SIZE + 1)  # the covariance diagonal in a packed row
ONES_7 = np.ones(STATE_SIZE)
UNIT_Z = np.array([0.0, 0.0, 1.0])
E_Z_LEFT_SIGNS = np.array([-1.0, -1.0, 1.0, 1.0])  # e_z * q = [-z, -y, x, w] * these on q reversed
USABLE_SQUARES = np.array([-1.0, 1e-18, 1e-18])  # squared norms: gyro any, accelerometer and field > (1e-9)^2


class FirstApproachBank(MarinsBank):
    """The paper's first approach: measurement [gyro, acc, mag] normalised, 9 outputs (eqs. 16-19)."""

    accelerometer_noise: float = 0.05  # deviation of each normalised accelerometer component
    magnetometer_noise: float = 0.05  # deviation of each normalised magnetometer component

    def _step(self, v: _Views, w: _Scratch, inputs, dt, mag_usable) -> None:
        p = self.params
        s = v.state
        gyr, acc, mag = inputs[:, 0], inputs[:, 1], inputs[:, 2]
        dt = dt + s.skipped_time
        s.skipped_time[:] = 0.0
        rate_predicted, q_predicted, covariance = self._predict(s, dt)
        k = len(dt)
        up = acc / sm.norm3(acc)[:, None]
        mag_unit = np.where(mag_usable[:, None], mag / sm.norm3(mag)[:, None], 0.0)
        conjugate = q_predicted * np.array([1.0, -1.0, -1.0, -1.0])
        gravity_earth = np.broadcast_to(fit.GRAVITY_EARTH, (k, 3))
        field_earth = fit.magnetic_earth_reference(s.magnetic_dip)
        # h(x) = [omega, M(q)^T g_E, M(q)^T m_E]  (eqs. 16-19); dh/dq through conj(q)
        flip = np.array([1.0, -1.0, -1.0, -1.0])
        measurement_matrix = np.zeros((k, 9, STATE_SIZE))
        measurement_matrix[:, 0, 0] = measurement_matrix[:, 1, 1] = measurement_matrix[:, 2, 2] = 1.0
        measurement_matrix[:, 3:6, 3:] = fit.rotation_jacobian(conjugate, gravity_earth) * flip
        measurement_matrix[:, 6:9, 3:] = fit.rotation_jacobian(conjugate, field_earth) * flip
        predicted = np.concatenate(
            [rate_predicted, fit.rotate_homogeneous(conjugate, gravity_earth), fit.rotate_homogeneous(conjugate, field_earth)], axis=1
        )
        z = np.concatenate([gyr, up, mag_unit], axis=1)
        noise = np.zeros((k, 9, 9))
        for i in range(3):
            noise[:, i, i] = p.gyroscope_noise**2
            noise[:, 3 + i, 3 + i] = self.accelerometer_noise**2
            noise[:, 6 + i, 6 + i] = np.where(mag_usable, self.magnetometer_noise**2, LARGE_DEVIATION**2)
        # S = H P H^T + R; K = P H^T S^-1; x = x- + K (z - h(x-)); P = P - K H P
        h_covariance = sm.matmul(measurement_matrix, covariance)  # H P (k, 9, 7)
        innovation_covariance = sm.matmul(h_covariance, sm.transpose(measurement_matrix)) + noise
        gain_transposed = sm.solve_spd(innovation_covariance, h_covariance)  # S^-1 H P = K^T
        x_predicted = np.concatenate([rate_predicted, q_predicted], axis=1)
        x = x_predicted + sm.matvec(sm.transpose(gain_transposed), z - predicted)
        covariance = sm.symmetrize(covariance - sm.matmul(sm.transpose(gain_transposed), h_covariance))
        x[:, 3:] = sm.normalize_quaternion(x[:, 3:])
        s.x[:] = x
        s.covariance[:] = covariance
