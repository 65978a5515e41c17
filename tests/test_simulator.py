"""The simulated person: truth and measurements agree, the program moves, the seed fixes all."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from margsuit.estimator import quaternion as quat
from margsuit.server.acquisition.simulator import (
    GRAVITY,
    PROGRAM_S,
    REST_S,
    STILL_S,
    SimulatedBlock,
    Simulator,
    SimulatorParams,
)
from margsuit.skeleton.segments import INDEX

RATE_HZ = 100.0
DURATION_S = STILL_S + 2.0 + PROGRAM_S  # the N-pose (up to 5 s) and one whole program


def run(simulator: Simulator, seconds: float, block: int = 50) -> SimulatedBlock:
    """Concatenate blocks into one SimulatedBlock."""
    count = int(round(seconds * simulator.params.rate_hz))
    blocks = []
    while count > 0:
        blocks.append(simulator.next_block(min(block, count)))
        count -= block
    fields = {f.name: np.concatenate([getattr(b, f.name) for b in blocks]) for f in dataclasses.fields(SimulatedBlock)
              if f.name != "first_index"}
    return SimulatedBlock(first_index=blocks[0].first_index, **fields)


@pytest.fixture(scope="module")
def ideal():
    simulator = Simulator(SimulatorParams(rate_hz=RATE_HZ, noise=False), seed=11)
    return simulator, run(simulator, DURATION_S)


@pytest.fixture(scope="module")
def noisy():
    simulator = Simulator(SimulatorParams(rate_hz=RATE_HZ), seed=11)
    return simulator, run(simulator, DURATION_S)


def integrate(q_start: np.ndarray, gyr: np.ndarray, period: float) -> np.ndarray:
    """q_E_S after strapdown integration of gyr (n, 15, 3), trapezoidal rate per step."""
    q = q_start.copy()
    for k in range(gyr.shape[0] - 1):
        q = quat.normalize(quat.multiply(q, quat.from_rotation_vector(0.5 * (gyr[k] + gyr[k + 1]) * period)))
    return q


def test_n_pose_at_rest_for_the_first_seconds(ideal):
    simulator, block = ideal
    still = block.t_s < STILL_S + simulator.extra_still_s - 0.05
    assert still.sum() >= STILL_S * RATE_HZ
    # All segments at the reference pose: q_E_B is identity.
    assert np.degrees(quat.angle_between(block.q_E_B[still], quat.IDENTITY)).max() < 1e-6
    # At rest the accelerometer reads gravity, rotated into the sensor frame, and the gyro reads 0.
    acc_E = quat.rotate(block.q_E_S[still], block.acc[still])
    np.testing.assert_allclose(acc_E, np.broadcast_to([0.0, 0.0, GRAVITY], acc_E.shape), atol=1e-6)
    np.testing.assert_allclose(block.gyr[still], 0.0, atol=1e-6)


def test_noisy_sensors_at_rest_read_gravity_and_little_rate(noisy):
    simulator, block = noisy
    still = block.t_s < STILL_S
    norms = np.linalg.norm(block.acc[still], axis=-1)
    assert abs(norms.mean() - GRAVITY) < 0.1
    assert 0.005 < norms.std() < 0.2  # noise is there, and small
    assert np.abs(block.gyr[still].mean(axis=0)).max() < 0.06  # bias, a few 0.01 rad/s


def test_gyro_integrates_to_the_truth(ideal, noisy):
    """Over the whole moving program the ideal gyro reproduces the truth; the noisy one drifts within its noise."""
    period = 1.0 / RATE_HZ
    for (simulator, block), tolerance_deg in ((ideal, 0.3), (noisy, None)):
        start = int((STILL_S + 2.0) * RATE_HZ)
        stop = start + int(10.0 * RATE_HZ)
        q_end = integrate(block.q_E_S[start], block.gyr[start:stop], period)
        error = np.degrees(quat.angle_between(q_end, block.q_E_S[stop - 1]))
        if tolerance_deg is None:
            # Bias (up to ~3 sigma of 0.01 rad/s) over 10 s, plus the white noise and bias walk.
            tolerance_deg = np.degrees(3 * simulator.params.gyr_bias_std * 10.0 * np.sqrt(3) + 0.02)
            assert error.max() > 0.05  # the errors are really there
        assert error.max() < tolerance_deg, (error.max(), tolerance_deg)


def test_accelerometer_holds_the_linear_acceleration_of_the_sensor(ideal):
    """R(q_E_S) acc - g equals the second difference of the sensor's position."""
    _, block = ideal
    period = 1.0 / RATE_HZ
    p = block.sensor_positions
    acceleration = (p[2:] - 2 * p[1:-1] + p[:-2]) / period**2
    specific = quat.rotate(block.q_E_S[1:-1], block.acc[1:-1]) - np.array([0.0, 0.0, GRAVITY])
    assert np.abs(specific).max() > 3.0  # the motion accelerates the sensors noticeably
    assert np.sqrt(np.mean((specific - acceleration) ** 2)) < 0.05


def test_magnetometer_reads_the_local_field_with_its_dip(ideal):
    simulator, block = ideal
    field_E = quat.rotate(block.q_E_S, block.mag)
    np.testing.assert_allclose(np.linalg.norm(field_E, axis=-1), 50.0, atol=1e-6)
    dip = np.degrees(np.arctan2(-field_E[..., 2], field_E[..., 1]))
    np.testing.assert_allclose(dip, 60.0, atol=1e-6)
    np.testing.assert_allclose(field_E[..., 0], 0.0, atol=1e-6)  # y is magnetic north


def test_magnetic_disturbance_near_the_path(ideal):
    params = SimulatorParams(rate_hz=RATE_HZ, noise=False, disturbances=True)
    simulator = Simulator(params, seed=11)
    block = run(simulator, DURATION_S)
    field_E = quat.rotate(block.q_E_S, block.mag)
    deviation = np.linalg.norm(field_E - simulator.field_E, axis=-1).max(axis=0)  # per sensor, uT
    assert deviation.max() > 10.0  # some segment passes close to the disturbance
    assert deviation[INDEX["head"]] < deviation.max() / 3  # and not every segment does
    np.testing.assert_allclose(block.q_E_S, ideal[1].q_E_S)  # the motion is the same


def test_mountings_are_tilted_at_most_thirty_degrees_with_any_yaw(ideal):
    simulator, _ = ideal
    z_S_in_B = quat.rotate(simulator.q_B_S, np.array([0.0, 0.0, 1.0]))
    tilt = np.degrees(np.arccos(np.clip(z_S_in_B[:, 2], -1, 1)))
    assert tilt.max() <= 30.0 + 1e-9 and tilt.max() > 5.0
    x_S_in_B = quat.rotate(simulator.q_B_S, np.array([1.0, 0.0, 0.0]))
    yaw = np.degrees(np.arctan2(x_S_in_B[:, 1], x_S_in_B[:, 0]))
    assert np.ptp(yaw) > 90.0


def test_the_program_walks_squats_turns_and_stands_still(ideal):
    simulator, block = ideal
    pelvis = simulator.truth(block.t_s)[2][:, INDEX["pelvis"]]
    assert np.ptp(pelvis[:, 0]) > 5.0  # walked several metres
    assert np.ptp(pelvis[:, 2]) > 0.2  # squatted
    forward = quat.rotate(block.q_E_B[:, INDEX["pelvis"]], np.array([1.0, 0.0, 0.0]))
    heading = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    assert np.ptp(heading) > np.radians(170)  # turned around on the spot
    rates = np.linalg.norm(block.gyr, axis=-1).max(axis=-1)
    assert rates.max() > 2.0  # limbs swing fast
    # The 3 s rest at the end of the program: everything still again.
    loop_time = simulator.program_time(block.t_s) - STILL_S
    rest = (loop_time > PROGRAM_S - REST_S) & (loop_time < PROGRAM_S)
    assert rest.sum() > 2.5 * RATE_HZ
    assert rates[rest].max() < 1e-6
    # Shoulder abduction in the arm phase lifts the hands above the shoulders' height half.
    hand = simulator.truth(block.t_s)[2][:, INDEX["hand_l"]]
    assert hand[:, 2].max() > pelvis[:, 2].max() + 0.3


def test_the_seed_fixes_everything_whatever_the_block_sizes():
    params = SimulatorParams(rate_hz=RATE_HZ)
    a = run(Simulator(params, seed=5), 4.0, block=7)
    b = run(Simulator(params, seed=5), 4.0, block=50)
    c = run(Simulator(params, seed=6), 4.0, block=50)
    for name in ("gyr", "acc", "mag", "q_E_S"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-12)
    assert not np.allclose(a.gyr, c.gyr)
    people = [Simulator(params, seed=5, person=k) for k in range(3)]
    assert len({round(p.height_m, 6) for p in people}) == 3
