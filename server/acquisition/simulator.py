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


# ---- sensors ----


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

    @property
    def period_s(self) -> float:
        return 1.0 / self.params.rate_hz

    def program_time(self, t_s: np.ndarray) -> np.ndarray:
        """Motion time: this person holds the N-pose ``extra_still_s`` longer than STILL_S."""
        return np.asarray(t_s, dtype=float) - self.extra_still_s

    def truth(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """q_E_B (n,15,4), q_E_S (n,15,4) and sensor positions (n,15,3) at times t_s."""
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


def _random_mountings(rng: np.random.Generator, max_tilt: float) -> np.ndarray:
    """q_B_S per sensor: any yaw about the segment's z axis, then a tilt up to max_tilt."""
    yaw = rng.uniform(-np.pi, np.pi, 15)
    q_yaw = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), yaw)
    tilt_axis = rng.normal(size=(15, 3))
    tilt_axis[:, 2] = 0.0
    tilt = rng.uniform(0.0, max_tilt, 15)
    q_tilt = quat.from_axis_angle(tilt_axis, tilt)
    return quat.multiply(q_yaw, q_tilt)
