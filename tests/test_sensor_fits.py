"""The sensor calibration's fits against the truth of sim:raw: the guided procedure on a simulated
turning session of under a minute finds every sensor's errors, and refuses what the data cannot give."""

from __future__ import annotations

import numpy as np
import pytest

from margsuit.server.acquisition import sensor_fits as fits
from margsuit.server.acquisition.calibration_procedure import DONE, TURN, CalibrationProcedure, ProcedureParams
from margsuit.server.acquisition.simulator import (
    CAL_STILL_S,
    CALIBRATION_S,
    DEGREE,
    Simulator,
    SimulatorParams,
)
from margsuit.skeleton.segments import SEGMENTS

FIELD_UT = 50.0


def run_procedure(seed: int, turns: str = "all", timeout_s: float = 120.0, **params):
    """The procedure fed with the calibration routine of a sim:raw suit; (procedure, truth at the still, truth at the end)."""
    simulator = Simulator(SimulatorParams(raw=True, calibration_turns=turns, **params), seed=seed)
    procedure = CalibrationProcedure(dict(enumerate(SEGMENTS)), ProcedureParams(field_ut=FIELD_UT, turn_timeout_s=timeout_s))
    truth_still = None
    while procedure.step() != DONE:
        block = simulator.next_block(50)
        for index in range(len(SEGMENTS)):
            procedure.feed(index, block.t_s, block.gyr[:, index], block.acc[:, index], block.mag[:, index])
        if truth_still is None and block.t_s[-1] >= 1.5:  # the middle of the first 3 s still
            truth_still = simulator.sensor_truth()
    return procedure, truth_still, simulator.sensor_truth()


@pytest.fixture(scope="module", params=[0, 7])
def turned(request):
    return run_procedure(request.param)


def test_the_turning_session_takes_under_a_minute_and_every_fit_is_accepted(turned):
    procedure, _, _ = turned
    calibration = procedure.result()
    assert procedure.now_s < 60.0
    assert calibration.refusals() == []
    assert sorted(calibration.sensors) == list(range(15))


def test_magnetometer_hard_iron_within_1_ut_and_soft_iron_within_2_percent_of_truth(turned):
    procedure, _, truth = turned
    calibration = procedure.result()
    hard, soft = [], []
    for index, correction in calibration.sensors.items():
        hard.append(np.linalg.norm(correction.mag_hard_iron - truth.hard_iron[index]))
        soft.append(np.abs(np.linalg.inv(correction.mag_matrix) - truth.soft_iron[index]).max())
        assert correction.mag_residual_ut < 1.0  # the noise (0.5 uT) and nothing else
        assert correction.mag_coverage >= fits.MAG_COVERAGE_MIN
    assert max(hard) < 1.0, hard
    assert max(soft) < 0.02, soft
    # the errors were there to be found: hard iron of up to 1.5 fields, soft iron of several percent
    assert np.linalg.norm(truth.hard_iron, axis=1).max() > FIELD_UT
    assert np.abs(truth.soft_iron - np.eye(3)).max() > 0.04


def test_gyroscope_offsets_within_0_1_deg_s_and_accelerometer_offset_and_scale(turned):
    procedure, truth_still, truth = turned
    calibration = procedure.result()
    for index, c in calibration.sensors.items():
        assert np.degrees(np.abs(c.gyr_offset - truth_still.gyr_offset[index])).max() < 0.1
        assert np.abs(c.acc_offset - truth.acc_offset[index]).max() < 0.03  # m/s^2 (offsets up to 0.3)
        assert np.abs(1.0 / np.diag(c.acc_matrix) - truth.acc_scale[index]).max() < 0.003  # scale errors up to 3 %
        assert c.acc_orientations >= fits.ACC_ORIENTATIONS_MIN
    assert np.degrees(np.abs(truth_still.gyr_offset)).max() > 1.0  # offsets of degrees per second


def test_sensors_turned_about_one_axis_only_are_refused_with_the_reason():
    procedure, _, _ = run_procedure(3, turns="one_axis", timeout_s=40.0)
    calibration = procedure.result()
    for correction in calibration.sensors.values():
        assert "covers" in correction.mag_refused and "one axis" in correction.mag_refused, correction.mag_refused
        assert correction.acc_refused  # one orientation held: no accelerometer fit either
        np.testing.assert_array_equal(correction.mag_matrix, np.eye(3))  # a refused part is no correction
        np.testing.assert_array_equal(correction.mag_hard_iron, np.zeros(3))
        assert not correction.gyr_refused  # the still start still gave the gyroscope offset
    assert len(calibration.refusals()) == 30


def test_the_procedure_says_what_each_sensor_still_needs_while_turning():
    simulator = Simulator(SimulatorParams(raw=True, calibration_turns="all"), seed=1)
    procedure = CalibrationProcedure(dict(enumerate(SEGMENTS)), ProcedureParams(field_ut=FIELD_UT))
    seen = []
    while procedure.step() != DONE and procedure.now_s < CALIBRATION_S:
        block = simulator.next_block(50)
        for index in range(15):
            procedure.feed(index, block.t_s, block.gyr[:, index], block.acc[:, index], block.mag[:, index])
        progress = procedure.progress()
        seen.append((procedure.now_s, progress.phase, len(progress.waiting_for), np.mean([s.coverage for s in progress.sensors])))
    phases = [phase for _, phase, _, _ in seen]
    assert phases.index(TURN) > 0 and seen[phases.index(TURN)][0] >= 3.0  # still first, for 3 s
    turning = [(t, waiting, cover) for t, phase, waiting, cover in seen if phase == TURN]
    assert turning[0][1] == 15 and turning[0][2] < 0.3  # all need turning at first
    assert turning[-1][2] > 0.8 and turning[-1][1] <= 3  # coverage grows, fewer sensors wait
    # what was turned through stays shown (a step back only when the centre estimate moved)
    assert all(b[2] >= a[2] - 0.1 for a, b in zip(turning, turning[1:]))
    assert procedure.phase == DONE


# ---- the fits on synthetic data ----


def random_rotations(rng, count):
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    from margsuit.estimator import quaternion as quat

    return quat.to_matrix(q)


def test_the_ellipsoid_fit_recovers_exact_data_exactly():
    rng = np.random.default_rng(4)
    soft = np.array([[1.08, 0.03, -0.02], [0.03, 0.95, 0.04], [-0.02, 0.04, 1.01]])
    hard = np.array([40.0, -55.0, 20.0])
    field = FIELD_UT * np.array([0.0, 0.5, -np.sqrt(0.75)])
    mag = np.einsum("ij,nkj,k->ni", soft, random_rotations(rng, 2000), field) + hard
    fit = fits.fit_ellipsoid(mag, FIELD_UT)
    assert fit.refused == ""
    np.testing.assert_allclose(fit.hard_iron, hard, atol=1e-6)
    np.testing.assert_allclose(fit.soft_iron, soft, atol=1e-8)
    assert fit.residual_ut < 1e-6 and fit.coverage > 0.95
    # Without the field strength: the shape, at the data's own size.
    own = fits.fit_ellipsoid(mag)
    np.testing.assert_allclose(own.hard_iron, hard, atol=1e-6)
    scale = np.cbrt(np.linalg.det(soft))
    np.testing.assert_allclose(own.soft_iron, soft / scale, atol=1e-8)
    assert own.radius_ut == pytest.approx(FIELD_UT * scale)


def test_a_field_that_changes_while_turning_is_refused_for_its_residual():
    rng = np.random.default_rng(5)
    field = FIELD_UT * np.array([0.0, 0.5, -np.sqrt(0.75)])
    rotations = random_rotations(rng, 3000)
    mag = np.einsum("nkj,k->nj", rotations, field)
    mag[1500:] += rng.normal(0, 4.0, (1500, 3))  # something magnetic moved beside it
    fit = fits.fit_ellipsoid(mag, FIELD_UT)
    assert fit.refused.startswith("residual") and "metal or a magnet" in fit.refused, fit.refused
    assert fit.residual_ut > fits.MAG_RESIDUAL_MAX * FIELD_UT


def test_a_flat_spin_and_too_few_samples_are_refused():
    angle = np.linspace(0, 6 * np.pi, 3000)
    circle = np.column_stack([25 * np.cos(angle), 25 * np.sin(angle), np.full_like(angle, -43.0)]) + [30.0, 0, 0]
    fit = fits.fit_ellipsoid(circle + np.random.default_rng(6).normal(0, 0.5, circle.shape), FIELD_UT)
    assert "one axis" in fit.refused
    assert "samples" in fits.fit_ellipsoid(circle[:50], FIELD_UT).refused


def test_the_accelerometer_fit_needs_six_orientations_each_axis_up_and_down():
    rng = np.random.default_rng(8)
    scale, offset = np.array([1.02, 0.97, 1.01]), np.array([0.2, -0.15, 0.1])
    down = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [1, 1, 1], [-1, 1, -1]], float)
    down /= np.linalg.norm(down, axis=1, keepdims=True)
    means = scale * (fits.GRAVITY * down) + offset
    fit = fits.fit_accelerometer(means)
    assert fit.refused == ""
    np.testing.assert_allclose(fit.offset, offset, atol=1e-9)
    np.testing.assert_allclose(1.0 / np.diag(fit.correction), scale, atol=1e-9)
    assert "5 distinct" in fits.fit_accelerometer(means[:5]).refused
    tilted = np.array([-1.0, -1.0, 1.0]) / np.sqrt(3.0)
    upright = np.vstack([means[[0, 1, 2, 3, 4, 6]], scale * fits.GRAVITY * tilted + offset])  # z never pointed down
    assert fits.fit_accelerometer(upright + rng.normal(0, 1e-3, upright.shape)).refused.startswith("the z axis")


def test_stillness_is_judged_by_spread_not_by_offset():
    rng = np.random.default_rng(9)
    gyr = np.full((300, 3), 3.0 * DEGREE) + rng.normal(0, 0.005, (300, 3))  # a 3 deg/s offset, lying still
    acc = np.array([0.0, 0.0, 9.81]) + rng.normal(0, 0.02, (300, 3))
    gyr[150:200] += np.sin(np.linspace(0, np.pi, 50))[:, None] * 1.5  # picked up and put down again
    still = fits.still_mask(gyr, acc, 100.0)
    assert still[:140].all() and not still[155:195].any() and still[210:].all()
    assert fits.still_runs(still, 60) == [(0, int(np.flatnonzero(~still)[0])), (int(np.flatnonzero(~still)[-1]) + 1, 300)]


def test_the_routine_starts_still_for_the_prompt():
    simulator = Simulator(SimulatorParams(raw=True, calibration_turns="all", noise=False), seed=2)
    block = simulator.next_block(int(CAL_STILL_S * 100))
    np.testing.assert_allclose(block.gyr, np.broadcast_to(simulator.sensor_errors.gyr_offset, block.gyr.shape), atol=1e-9)
