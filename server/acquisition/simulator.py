"""A simulated person wearing 15 MARG sensors: truth and measurements, pure numpy.

The person stands still in the N-pose (upright, arms down, facing ``facing_deg``, default +x)
for the first ``STILL_S`` seconds (optionally followed by a held T-pose or forward bend, for a
two-pose calibration), then repeats a 35 s program: walk, turn on the spot, walk back, squat,
swing the arms, turn again, stand still. Every joint angle is a smooth function of time,
so the angular rate and the linear acceleration come from central differences of the
analytic motion (error ~1e-6 of the signal). Each sensor sits on its segment with a
mounting rotation q_B_S, and reads

    gyr_S = R(q_B_S)^T w_B + bias_g + noise            (w_B: segment rate in B)
    acc_S = R(q_E_S)^T (a_E + [0, 0, g]) + bias_a + noise   (specific force)
    mag_S = R(q_E_S)^T (m_E + d_E(p)) + bias_m + noise     (m_E = B [0, cos dip, -sin dip])

with biases that drift as random walks, values clipped at the sensor's range (flagged).
Deterministic for a seed, whatever the block sizes it is asked for.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from margsuit.estimator import quaternion as quat
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.kinematics import forward_kinematics
from margsuit.skeleton.segments import INDEX, PARENT, SEGMENTS

GRAVITY = 9.81  # m/s^2
STILL_S = 3.0  # s of N-pose at the start
DIFFERENCE_STEP_S = 5e-4  # s, step of the central differences
DEGREE = np.pi / 180.0
SECOND_POSE_MOVE_S, SECOND_POSE_HOLD_S = 1.0, 3.0  # s to move into (and out of) the second pose, s held
SECOND_POSE_S = 2 * SECOND_POSE_MOVE_S + SECOND_POSE_HOLD_S
FORWARD_BEND = 60.0 * DEGREE  # rad, trunk pitch of the forward bend


@dataclass(frozen=True)
class SimulatorParams:
    """Sensor and scene settings, independent of the sampling rate."""

    rate_hz: float = 100.0  # Hz, samples per second per sensor
    height_m: float | None = None  # m; None draws 1.60..1.90 from the seed
    field_ut: float = 50.0  # uT, local field magnitude
    dip_deg: float = 60.0  # deg, field below the horizon (northern hemisphere)
    gyr_noise_density: float = 5e-4  # rad/s/sqrt(Hz)
    acc_noise_density: float = 2e-3  # m/s^2/sqrt(Hz)
    mag_noise_density: float = 0.05  # uT/sqrt(Hz)
    gyr_bias_std: float = 0.01  # rad/s, initial bias spread
    acc_bias_std: float = 0.03  # m/s^2
    mag_bias_std: float = 0.5  # uT (residual hard iron)
    gyr_bias_walk: float = 2e-4  # rad/s/sqrt(s), bias random walk
    acc_bias_walk: float = 5e-4  # m/s^2/sqrt(s)
    mounting_tilt_deg: float = 30.0  # deg, largest tilt of a sensor on its segment
    gyr_range: float = 2000.0 * DEGREE  # rad/s, saturation
    acc_range: float = 16.0 * GRAVITY  # m/s^2, saturation
    noise: bool = True  # False: ideal sensors (no noise, no bias)
    disturbances: bool = False  # a magnetic disturbance near the walking path
    disturbance_ut: float = 40.0  # uT, peak extra field at the disturbance centre
    disturbance_radius_m: float = 0.35  # m, Gaussian radius of the disturbance
    extra_still_s: float | None = None  # s of N-pose after STILL_S; None: 0..2 s from the seed
    facing_deg: float = 0.0  # deg, the wearer's facing direction in E (from +x toward +y)
    second_pose: str | None = None  # "tpose" | "forward_bend": held after the N-pose, before the program
    # sim:raw, the sensors as they come from the factory and sit in a suit (see SensorErrors):
    raw: bool = False  # True: hard and soft iron, gyroscope offsets, accelerometer offsets and scale errors
    hard_iron_max: float = 1.5  # largest hard iron, in units of the field (up to 75 uT at 50 uT)
    soft_iron_max: float = 0.10  # largest soft-iron distortion: principal gains in 1 -+ this
    gyr_offset_max_deg: float = 3.0  # deg/s, largest gyroscope offset per axis
    acc_offset_max: float = 0.3  # m/s^2, largest accelerometer offset per axis
    acc_scale_max: float = 0.03  # largest accelerometer scale error per axis (3 %)
    # None: the person wears the sensors from the start. "all": first the sensor-calibration
    # routine (sensors held still, then each turned through all orientations, CALIBRATION_S),
    # then the sensors are put on and the program follows; "one_axis": the same routine with
    # every sensor only spun about its own z axis (too little for a magnetometer fit).
    calibration_turns: str | None = None


# ---- motion: joint angles as smooth functions of time ----

WALK_S, TURN_S, SQUAT_S, ARMS_S, REST_S = 8.0, 3.0, 5.0, 5.0, 3.0
# (activity, duration) of one program loop; the heading turns by pi in each "turn".
PROGRAM = (("walk", WALK_S), ("turn", TURN_S), ("walk", WALK_S), ("squat", SQUAT_S),
           ("arms", ARMS_S), ("turn", TURN_S), ("still", REST_S))
PROGRAM_S = sum(duration for _, duration in PROGRAM)
RAMP_S = 0.8  # s, each activity fades in and out over this time
WALK_SPEED = 1.1  # m/s
STRIDE_HZ = 0.9  # Hz, gait cycles per second


def _smootherstep(u: np.ndarray) -> np.ndarray:
    """0 -> 1 with zero first and second derivative at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


def _ramp_integral(x: np.ndarray) -> np.ndarray:
    """Integral of _smootherstep(x / RAMP_S) from 0 to x (s)."""
    u = np.clip(x / RAMP_S, 0.0, 1.0)
    inside = RAMP_S * u**4 * (u * (u - 3.0) + 2.5)
    return np.where(x > RAMP_S, 0.5 * RAMP_S + (x - RAMP_S), np.where(x > 0, inside, 0.0))


def _envelope(local: np.ndarray, duration: float) -> np.ndarray:
    """1 inside an activity, fading over RAMP_S at both ends, 0 outside."""
    return _smootherstep(local / RAMP_S) - _smootherstep((local - (duration - RAMP_S)) / RAMP_S)


def _euler_quaternion(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Rz(yaw) * Ry(pitch) * Rx(roll) as a quaternion, broadcasting."""
    cy, sy = np.cos(0.5 * yaw), np.sin(0.5 * yaw)
    cp, sp = np.cos(0.5 * pitch), np.sin(0.5 * pitch)
    cr, sr = np.cos(0.5 * roll), np.sin(0.5 * roll)
    return np.stack([cy * cp * cr + sy * sp * sr, cy * cp * sr - sy * sp * cr,
                     cy * sp * cr + sy * cp * sr, sy * cp * cr - cy * sp * sr], axis=-1)


def body_motion(t_s: np.ndarray, body: BodyModel) -> tuple[np.ndarray, np.ndarray]:
    """Segment orientations q_E_B (n, 15, 4) and pelvis position (n, 3) at times t_s (s)."""
    t_s = np.asarray(t_s, dtype=float)
    n = t_s.shape[0]
    angles = np.zeros((n, len(SEGMENTS), 3))  # local yaw, pitch, roll of each joint, rad
    heading = np.zeros(n)
    drop = np.zeros(n)  # m, pelvis lowered by bent knees
    moving = t_s >= STILL_S
    program_time = np.where(moving, t_s - STILL_S, 0.0)
    loop_time = np.mod(program_time, PROGRAM_S)
    start = 0.0
    turns_before = 0
    walks_before = 0
    x = np.zeros(n)  # m, pelvis along +x: out on the first walk, back on the second
    for activity, duration in PROGRAM:
        local = loop_time - start
        inside = (local >= 0) & (local < duration) & moving
        weight = np.where(inside, _envelope(local, duration), 0.0)
        if activity == "walk":
            distance = WALK_SPEED * (_ramp_integral(local) - _ramp_integral(local - (duration - RAMP_S)))
            leg_length = WALK_SPEED * (duration - RAMP_S)
            if walks_before == 0:
                x = np.where(inside, distance, np.where(local >= duration, leg_length, x))
            else:
                x = np.where(inside, leg_length - distance, np.where(local >= duration, 0.0, x))
            walks_before += 1
            _add_walk(angles, drop, program_time, weight)
        elif activity == "turn":
            # Turn by pi on the spot, smoothly; afterwards keep the new heading.
            turned = np.pi * (turns_before + _smootherstep(local / duration))
            heading = np.where(inside | ((local >= duration) & moving), turned, heading)
            turns_before += 1
            _add_stepping(angles, program_time, weight)
        elif activity == "squat":
            _add_squat(angles, drop, local, weight, body)
        elif activity == "arms":
            _add_arm_swings(angles, local, weight)
        start += duration
    root = np.zeros((n, 3))
    root[:, 0] = x
    root[:, 2] = body.pelvis_height - drop
    # Orientations: the pelvis carries the heading, every joint composes on its parent.
    local_q = _euler_quaternion(angles[..., 0], angles[..., 1], angles[..., 2])
    local_q[:, 0] = quat.multiply(_euler_quaternion(heading, 0.0 * heading, 0.0 * heading), local_q[:, 0])
    q_E_B = np.empty_like(local_q)
    q_E_B[:, 0] = local_q[:, 0]
    for i in range(1, len(SEGMENTS)):
        q_E_B[:, i] = quat.multiply(q_E_B[:, PARENT[i]], local_q[:, i])
    return q_E_B, root


_L, _R = "_l", "_r"
YAW, PITCH, ROLL = 0, 1, 2


def _add_walk(angles, drop, time_s, weight):
    phase = 2 * np.pi * STRIDE_HZ * time_s
    w = weight
    for side, shift in ((_L, 0.0), (_R, np.pi)):
        p = phase + shift
        angles[:, INDEX["thigh" + side], PITCH] += w * -(25 * DEGREE * np.sin(p) + 5 * DEGREE)
        angles[:, INDEX["shank" + side], PITCH] += w * 55 * DEGREE * (0.5 - 0.5 * np.cos(p + 1.2)) ** 2
        angles[:, INDEX["foot" + side], PITCH] += w * 10 * DEGREE * np.sin(p - 0.5)
        angles[:, INDEX["upper_arm" + side], PITCH] += w * 20 * DEGREE * np.sin(p)
        angles[:, INDEX["forearm" + side], PITCH] += w * -(20 * DEGREE + 10 * DEGREE * np.sin(p))
    angles[:, INDEX["pelvis"], YAW] += w * 5 * DEGREE * np.sin(phase)
    angles[:, INDEX["pelvis"], ROLL] += w * 3 * DEGREE * np.sin(phase)
    angles[:, INDEX["torso"], YAW] += w * -7 * DEGREE * np.sin(phase)
    angles[:, INDEX["torso"], PITCH] += w * 4 * DEGREE
    angles[:, INDEX["head"], PITCH] += w * 3 * DEGREE * np.sin(2 * phase)
    drop += w * 0.012 * (1 + np.cos(2 * phase))


def _add_stepping(angles, time_s, weight):
    phase = 2 * np.pi * 1.5 * time_s
    for side, shift in ((_L, 0.0), (_R, np.pi)):
        lift = (0.5 - 0.5 * np.cos(phase + shift)) ** 2
        angles[:, INDEX["thigh" + side], PITCH] += weight * -20 * DEGREE * lift
        angles[:, INDEX["shank" + side], PITCH] += weight * 35 * DEGREE * lift
    angles[:, INDEX["head"], YAW] += weight * 15 * DEGREE


def _add_squat(angles, drop, local, weight, body):
    depth = weight * (0.5 - 0.5 * np.cos(2 * np.pi * local / 2.5))
    hip, knee = 80 * DEGREE * depth, 110 * DEGREE * depth
    for side in (_L, _R):
        angles[:, INDEX["thigh" + side], PITCH] += -hip
        angles[:, INDEX["shank" + side], PITCH] += knee
        angles[:, INDEX["foot" + side], PITCH] += -(knee - hip)  # keep the foot flat
        angles[:, INDEX["upper_arm" + side], PITCH] += -70 * DEGREE * depth
    angles[:, INDEX["torso"], PITCH] += 35 * DEGREE * depth
    thigh, shank = body.lengths["thigh"], body.lengths["shank"]
    drop += thigh * (1 - np.cos(hip)) + shank * (1 - np.cos(knee - hip))


def _add_arm_swings(angles, local, weight):
    raise_ = weight * (0.5 - 0.5 * np.cos(2 * np.pi * local / 2.5))
    bend = weight * (0.5 - 0.5 * np.cos(2 * np.pi * local / 1.25))
    angles[:, INDEX["upper_arm_l"], ROLL] += 80 * DEGREE * raise_
    angles[:, INDEX["upper_arm_r"], ROLL] += -80 * DEGREE * raise_
    angles[:, INDEX["upper_arm_l"], PITCH] += -30 * DEGREE * bend
    angles[:, INDEX["upper_arm_r"], PITCH] += -30 * DEGREE * bend
    angles[:, INDEX["forearm_l"], PITCH] += -70 * DEGREE * bend
    angles[:, INDEX["forearm_r"], PITCH] += -70 * DEGREE * bend
    angles[:, INDEX["hand_l"], ROLL] += 30 * DEGREE * bend
    angles[:, INDEX["hand_r"], ROLL] += -30 * DEGREE * bend
    angles[:, INDEX["head"], YAW] += weight * 35 * DEGREE * np.sin(2 * np.pi * local / 4.0)


def _add_second_pose(q_E_B: np.ndarray, in_pose: np.ndarray, second: str) -> None:
    """Turn the arms up (T-pose) or the trunk forward (forward bend) while 0 <= in_pose < SECOND_POSE_S."""
    share = _smootherstep(in_pose / SECOND_POSE_MOVE_S) - _smootherstep(
        (in_pose - SECOND_POSE_MOVE_S - SECOND_POSE_HOLD_S) / SECOND_POSE_MOVE_S
    )
    if second == "tpose":
        turns = {name: (np.array([sign, 0.0, 0.0]), 90.0 * DEGREE)
                 for side, sign in ((_L, 1.0), (_R, -1.0)) for name in ("upper_arm" + side, "forearm" + side, "hand" + side)}
    elif second == "forward_bend":
        upper = ("pelvis", "torso", "head", "upper_arm_l", "forearm_l", "hand_l", "upper_arm_r", "forearm_r", "hand_r")
        turns = {name: (np.array([0.0, 1.0, 0.0]), FORWARD_BEND) for name in upper}
    else:
        raise ValueError(f"unknown second pose {second!r}")
    for name, (axis, angle) in turns.items():
        # Before the program starts every segment stands in the N-pose: turn each in its own frame.
        index = INDEX[name]
        q_E_B[:, index] = quat.multiply(q_E_B[:, index], quat.from_axis_angle(axis, angle * share))


# ---- the sensor-calibration routine: still, then every sensor turned through all orientations ----

CAL_STILL_S = 5.0  # s, the sensors lie still (gyroscope offsets, accelerometer check)
CAL_MOVE_S, CAL_HOLD_S = 2.2, 1.0  # s turning to the next orientation (with one full spin), s held still there
CAL_PUT_ON_S = 3.0  # s from the last orientation to the sensors' places on the body
# Twelve "down" directions in the sensor frame: the vertices of an icosahedron, spread evenly.
_GOLDEN = (1.0 + 5.0**0.5) / 2.0
CAL_DOWN = np.array([[0, s1, s2 * _GOLDEN] for s1 in (-1, 1) for s2 in (-1, 1)]
                    + [[s1, s2 * _GOLDEN, 0] for s1 in (-1, 1) for s2 in (-1, 1)]
                    + [[s2 * _GOLDEN, 0, s1] for s1 in (-1, 1) for s2 in (-1, 1)], dtype=float)
CAL_DOWN /= np.linalg.norm(CAL_DOWN, axis=1, keepdims=True)
CAL_TURNING_S = len(CAL_DOWN) * (CAL_MOVE_S + CAL_HOLD_S)
CALIBRATION_S = CAL_STILL_S + CAL_TURNING_S + CAL_PUT_ON_S  # s, the whole routine before the program
CAL_TABLE = np.array([0.0, 0.0, 0.9])  # m, where the sensors are held (far from the disturbance)


def _calibration_holds(rng: np.random.Generator, turns: str) -> tuple[np.ndarray, np.ndarray]:
    """q_E_S held by each sensor (K+1, 15, 4): flat first, then in each orientation; spin axes (K, 15, 3).

    ``turns == "all"``: orientation k points the sensor's CAL_DOWN[order[k]] down, any yaw; each
    move adds a full spin about a sensor axis (x, y, z in turn), so the field sweeps the sphere.
    ``"one_axis"``: the sensors stay flat and only spin about their z axis.
    """
    count = len(CAL_DOWN)
    yaw = rng.uniform(-np.pi, np.pi, (count + 1, 15))
    z = np.array([0.0, 0.0, 1.0])
    holds = np.empty((count + 1, 15, 4))
    holds[0] = quat.from_axis_angle(z, yaw[0])
    spin = np.zeros((count, 15, 3))
    for sensor in range(15):
        order = rng.permutation(count)
        for k in range(1, count + 1):
            if turns == "one_axis":
                target = quat.from_axis_angle(z, yaw[k, sensor])
                spin[k - 1, sensor] = z
            else:
                # q_E_S maps the sensor's "down" direction d_S onto -z: q = yaw * (rotation from d_S to -z).
                down = CAL_DOWN[order[k - 1]]
                axis = np.cross(down, -z)
                angle = np.arccos(np.clip(np.dot(down, -z), -1.0, 1.0))
                tilt = quat.from_axis_angle(axis if np.linalg.norm(axis) > 1e-9 else np.array([1.0, 0.0, 0.0]), angle)
                target = quat.multiply(quat.from_axis_angle(z, yaw[k, sensor]), tilt)
                spin[k - 1, sensor] = np.eye(3)[(k - 1 + sensor) % 3]
            previous = holds[k - 1, sensor]
            if np.dot(previous, target) < 0:
                target = -target  # the short way; the spin (one full turn) then flips the sign
            holds[k, sensor] = -target
    return holds, spin


def _calibration_orientation(t_s: np.ndarray, holds: np.ndarray, spin: np.ndarray) -> np.ndarray:
    """q_E_S (n, 15, 4) of the routine's still and turning parts (t_s < CAL_STILL_S + CAL_TURNING_S)."""
    step = CAL_MOVE_S + CAL_HOLD_S
    since = np.clip(t_s - CAL_STILL_S, 0.0, CAL_TURNING_S - 1e-9)
    k = np.minimum((since // step).astype(int), len(spin) - 1)  # the move (and hold) under way
    share = _smootherstep((since - k * step) / CAL_MOVE_S)[:, None]  # 0 -> 1 over the move, then 1 held
    share = np.where((t_s < CAL_STILL_S)[:, None], 0.0, share)
    start, end = holds[k], -holds[k + 1]  # end: the sign before the spin's flip
    rotation = quat.to_rotation_vector(quat.multiply(quat.conjugate(start), end))
    # q = q_start * exp(share * log(q_start^-1 q_end)) * spin(2 pi share)
    q = quat.multiply(start, quat.from_rotation_vector(share[..., None] * rotation))
    return quat.multiply(q, quat.from_axis_angle(spin[k], 2.0 * np.pi * np.broadcast_to(share, k.shape + (15,))))


# ---- sensors ----


@dataclass(frozen=True)
class SensorErrors:
    """What a sim:raw sensor adds to the true values, in its own frame (the truth a calibration fits).

        gyr = w + gyr_offset (+ the bias random walk)
        acc = diag(acc_scale) f + acc_offset (+ the bias random walk)
        mag = soft_iron m + hard_iron
    """

    hard_iron: np.ndarray  # (15, 3) uT
    soft_iron: np.ndarray  # (15, 3, 3), symmetric, near the identity
    gyr_offset: np.ndarray  # (15, 3) rad/s
    acc_offset: np.ndarray  # (15, 3) m/s^2
    acc_scale: np.ndarray  # (15, 3), 1 + the scale error of each axis


def _draw_sensor_errors(rng: np.random.Generator, p: "SimulatorParams") -> SensorErrors:
    direction = rng.normal(size=(15, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    hard_iron = direction * rng.uniform(0.2, p.hard_iron_max, (15, 1)) * p.field_ut
    # S = R diag(1 + e) R^T: principal gains within 1 -+ soft_iron_max along random axes.
    axes = quat.to_matrix(quat.normalize(rng.normal(size=(15, 4))))
    gains = 1.0 + rng.uniform(-p.soft_iron_max, p.soft_iron_max, (15, 3))
    soft_iron = np.einsum("nij,nj,nkj->nik", axes, gains, axes)
    return SensorErrors(
        hard_iron=hard_iron,
        soft_iron=soft_iron,
        gyr_offset=rng.uniform(-1.0, 1.0, (15, 3)) * p.gyr_offset_max_deg * DEGREE,
        acc_offset=rng.uniform(-p.acc_offset_max, p.acc_offset_max, (15, 3)),
        acc_scale=1.0 + rng.uniform(-p.acc_scale_max, p.acc_scale_max, (15, 3)),
    )


@dataclass(frozen=True)
class SimulatedBlock:
    """Consecutive samples of all 15 sensors; arrays are (n, 15, ...)."""

    first_index: int  # sample number of the first row
    t_s: np.ndarray  # (n,) s since the start
    q_E_S: np.ndarray  # (n, 15, 4) true sensor orientation
    q_E_B: np.ndarray  # (n, 15, 4) true segment orientation
    gyr: np.ndarray  # (n, 15, 3) rad/s
    acc: np.ndarray  # (n, 15, 3) m/s^2
    mag: np.ndarray  # (n, 15, 3) uT
    flags: np.ndarray  # (n, 15) int, protocol flags
    sensor_positions: np.ndarray  # (n, 15, 3) m, in E


@dataclass
class _SensorState:
    gyr_bias: np.ndarray  # (15, 3)
    acc_bias: np.ndarray
    mag_bias: np.ndarray


@dataclass
class Simulator:
    """One simulated person; ``next_block(n)`` returns the next n samples of its 15 sensors."""

    params: SimulatorParams = field(default_factory=SimulatorParams)
    seed: int = 0
    person: int = 0  # one seed gives a different person (body, mountings, noise) per number

    def __post_init__(self) -> None:
        seeds = np.random.SeedSequence([self.seed % 2**63, self.person]).spawn(6)
        setup = np.random.default_rng(seeds[0])
        p = self.params
        self.height_m = p.height_m if p.height_m is not None else float(setup.uniform(1.60, 1.90))
        self.extra_still_s = p.extra_still_s if p.extra_still_s is not None else float(setup.uniform(0.0, 2.0))
        self.body = BodyModel.from_height(self.height_m)
        # Each sensor sits half way along its segment.
        self.sensor_levers = 0.5 * np.asarray(self.body.ends)
        self.q_B_S = _random_mountings(setup, p.mounting_tilt_deg * DEGREE)
        dip = p.dip_deg * DEGREE
        self.field_E = p.field_ut * np.array([0.0, np.cos(dip), -np.sin(dip)])
        # A disturbance sits beside the walking path at hand height (e.g. a steel cabinet).
        self.disturbance_centre = np.array([2.0, -0.45, 0.9]) * (self.height_m / 1.75)
        self.disturbance_field = p.disturbance_ut * np.array([0.6, -0.3, 0.75])
        scale = 1.0 if p.noise else 0.0
        self._state = _SensorState(
            gyr_bias=scale * setup.normal(0, p.gyr_bias_std, (15, 3)),
            acc_bias=scale * setup.normal(0, p.acc_bias_std, (15, 3)),
            mag_bias=scale * setup.normal(0, p.mag_bias_std, (15, 3)),
        )
        self._noise_rng = [np.random.default_rng(s) for s in seeds[1:4]]
        # One generator per random stream keeps the values independent of the block sizes.
        self._walk_rng = [np.random.default_rng(s) for s in seeds[4:6]]
        self._next_index = 0
        # sim:raw and the calibration routine draw from generators of their own: plain sim is unchanged.
        raw_rng = np.random.default_rng(np.random.SeedSequence([self.seed % 2**63, self.person, 17]))
        self.sensor_errors = _draw_sensor_errors(raw_rng, p) if p.raw else None
        if p.calibration_turns not in (None, "all", "one_axis"):
            raise ValueError(f"unknown calibration_turns {p.calibration_turns!r}")
        self._calibration = (_calibration_holds(np.random.default_rng(np.random.SeedSequence(
            [self.seed % 2**63, self.person, 18])), p.calibration_turns) if p.calibration_turns else None)
        # Where the sensors are held during the routine: in a row, 5 cm apart.
        self.calibration_positions = CAL_TABLE + np.outer(np.arange(15) - 7.0, [0.05, 0.0, 0.0])

    @property
    def calibration_s(self) -> float:
        """s of the sensor-calibration routine before the program (0 without one)."""
        return CALIBRATION_S if self._calibration is not None else 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.params.rate_hz

    def program_time(self, t_s: np.ndarray) -> np.ndarray:
        """Motion time: this person holds the N-pose ``extra_still_s`` longer than STILL_S."""
        return np.asarray(t_s, dtype=float) - self.extra_still_s

    def truth(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q_E_B (n,15,4), q_E_S (n,15,4) and sensor positions (n,15,3) at times t_s."""
        t_s = np.asarray(t_s, dtype=float)
        if self._calibration is not None:
            return self._truth_with_routine(t_s)
        return self._worn_truth(t_s)

    def _truth_with_routine(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The routine (sensors in the hand), the sensors put on over CAL_PUT_ON_S, then the program."""
        q_E_B, q_E_S, positions = self._worn_truth(t_s - CALIBRATION_S)
        holds, spin = self._calibration
        routine_q = _calibration_orientation(t_s, holds, spin)
        put_on = ((t_s - (CALIBRATION_S - CAL_PUT_ON_S)) / CAL_PUT_ON_S)[:, None]
        _, worn_q, worn_positions = self._worn_truth(np.zeros(1))
        share = _smootherstep(put_on)
        moving_q = quat.slerp(np.broadcast_to(holds[-1], routine_q.shape), np.broadcast_to(worn_q[0], routine_q.shape), share)
        moving_positions = self.calibration_positions + share[..., None] * (worn_positions[0] - self.calibration_positions)
        in_hand = (put_on < 0)[..., None]
        putting_on = ((put_on >= 0) & (put_on < 1))[..., None]
        q_E_S = np.where(in_hand, routine_q, np.where(putting_on, moving_q, q_E_S))
        positions = np.where(in_hand, self.calibration_positions, np.where(putting_on, moving_positions, positions))
        # The segments are where the sensors say (q_E_B = q_E_S q_S_B) until they are worn.
        q_E_B = np.where(in_hand | putting_on, quat.multiply(q_E_S, quat.conjugate(self.q_B_S)), q_E_B)
        return q_E_B, q_E_S, positions

    def _worn_truth(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        motion_time = self.program_time(t_s)
        second = self.params.second_pose
        if second is not None:
            # The second pose is held after the N-pose; the program starts after it.
            in_pose = motion_time - STILL_S
            motion_time = np.where(in_pose < 0, motion_time, STILL_S + np.maximum(in_pose - SECOND_POSE_S, 0.0))
        q_E_B, root = body_motion(motion_time, self.body)
        if second is not None:
            _add_second_pose(q_E_B, in_pose, second)
        if self.params.facing_deg:
            facing = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), self.params.facing_deg * DEGREE)
            q_E_B = quat.multiply(facing, q_E_B)
            root = quat.rotate(facing, root)
        joints = forward_kinematics(self.body, q_E_B, root)
        positions = joints + quat.rotate(q_E_B, self.sensor_levers)
        return q_E_B, quat.multiply(q_E_B, self.q_B_S), positions

    def next_block(self, count: int) -> SimulatedBlock:
        """The next ``count`` samples (sequential; the seed fixes every value)."""
        p = self.params
        first = self._next_index
        self._next_index += count
        t_s = (first + np.arange(count)) * self.period_s
        h = DIFFERENCE_STEP_S
        # Truth at t - h, t, t + h in one call: rate and acceleration by central differences.
        q_E_B_all, q_E_S_all, positions_all = self.truth(np.concatenate([t_s - h, t_s, t_s + h]))
        q_before, q_E_B, q_after = np.split(q_E_B_all, 3)
        p_before, positions, p_after = np.split(positions_all, 3)
        q_E_S = q_E_S_all[count : 2 * count]
        if self._calibration is not None:
            # q and -q are one rotation: the routine's pieces may meet with opposite signs.
            q_before = q_before * np.sign(np.sum(q_before * q_E_B, axis=-1, keepdims=True))
            q_after = q_after * np.sign(np.sum(q_after * q_E_B, axis=-1, keepdims=True))
        # w_B = 2 vec(conj(q) * dq/dt)
        rate_B = 2.0 * quat.multiply(quat.conjugate(q_E_B), (q_after - q_before) / (2 * h))[..., 1:]
        acceleration_E = (p_after - 2.0 * positions + p_before) / (h * h)
        if p.disturbances:
            distance = np.linalg.norm(positions - self.disturbance_centre, axis=-1, keepdims=True)
            field_E = self.field_E + self.disturbance_field * np.exp(-0.5 * (distance / p.disturbance_radius_m) ** 2)
        else:
            field_E = np.broadcast_to(self.field_E, positions.shape)
        gyr = quat.rotate(quat.conjugate(self.q_B_S), rate_B)
        acc = quat.rotate(quat.conjugate(q_E_S), acceleration_E + np.array([0.0, 0.0, GRAVITY]))
        mag = quat.rotate(quat.conjugate(q_E_S), field_E)
        if self.sensor_errors is not None:
            errors = self.sensor_errors
            gyr = gyr + errors.gyr_offset
            acc = errors.acc_scale * acc + errors.acc_offset
            mag = np.einsum("sij,nsj->nsi", errors.soft_iron, mag) + errors.hard_iron
        if p.noise:
            gyr, acc, mag = self._add_errors(gyr, acc, mag)
        flags = np.zeros((count, 15), dtype=np.int64)
        flags |= np.where(np.any(np.abs(gyr) > p.gyr_range, axis=-1), 1, 0)
        flags |= np.where(np.any(np.abs(acc) > p.acc_range, axis=-1), 2, 0)
        gyr = np.clip(gyr, -p.gyr_range, p.gyr_range)
        acc = np.clip(acc, -p.acc_range, p.acc_range)
        return SimulatedBlock(first, t_s, q_E_S, q_E_B, gyr, acc, mag, flags, positions)

    def _add_errors(self, gyr, acc, mag):
        p = self.params
        count = gyr.shape[0]
        root_rate = np.sqrt(p.rate_hz)
        gyr_noise, acc_noise, mag_noise = (rng.standard_normal((count, 15, 3)) for rng in self._noise_rng)
        # Bias random walks: b[k] = b[k-1] + sigma_walk sqrt(dt) n[k]
        steps = [rng.standard_normal((count, 15, 3)) * np.sqrt(self.period_s) for rng in self._walk_rng]
        gyr_bias = self._state.gyr_bias + np.cumsum(p.gyr_bias_walk * steps[0], axis=0)
        acc_bias = self._state.acc_bias + np.cumsum(p.acc_bias_walk * steps[1], axis=0)
        self._state.gyr_bias, self._state.acc_bias = gyr_bias[-1], acc_bias[-1]
        gyr = gyr + gyr_bias + p.gyr_noise_density * root_rate * gyr_noise
        acc = acc + acc_bias + p.acc_noise_density * root_rate * acc_noise
        mag = mag + self._state.mag_bias + p.mag_noise_density * root_rate * mag_noise
        return gyr, acc, mag

    def skip(self, count: int) -> None:
        """Jump ``count`` samples ahead (a lagging real-time loop drops them)."""
        self._next_index += count

    def gyr_bias(self) -> np.ndarray:
        """The current gyroscope biases (15, 3), rad/s."""
        return self._state.gyr_bias.copy()

    def sensor_truth(self) -> SensorErrors | None:
        """sim:raw: every error of every sensor now (the biases' random walk included); else None."""
        errors = self.sensor_errors
        if errors is None:
            return None
        return SensorErrors(
            hard_iron=errors.hard_iron + self._state.mag_bias,
            soft_iron=errors.soft_iron.copy(),
            gyr_offset=errors.gyr_offset + self._state.gyr_bias,
            acc_offset=errors.acc_offset + self._state.acc_bias,
            acc_scale=errors.acc_scale.copy(),
        )


def _random_mountings(rng: np.random.Generator, max_tilt: float) -> np.ndarray:
    """q_B_S per sensor: any yaw about the segment's z axis, then a tilt up to max_tilt."""
    yaw = rng.uniform(-np.pi, np.pi, 15)
    q_yaw = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
    tilt_axis = rng.normal(size=(15, 3))
    tilt_axis[:, 2] = 0.0
    tilt = rng.uniform(0.0, max_tilt, 15)
    q_tilt = quat.from_axis_angle(tilt_axis, tilt)
    return quat.multiply(q_yaw, q_tilt)
