"""Calibration: q_S_B from synthetic still poses, refusal of motion, heading reset, storage."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from margsuit.estimator import quaternion
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.calibration import (
    TURN_AXES,
    Calibration,
    CalibrationError,
    about_z,
    calibrate,
    calibrate_hinges,
    calibrate_two_pose,
    reference_pose,
    yaw,
)
from margsuit.skeleton.posture import compute_posture
from margsuit.skeleton.segments import INDEX, SEGMENTS

ONE_DEGREE = math.radians(1.0)
NOISE = math.radians(0.3)  # rad, per-sample orientation noise of the synthetic filter output
SAMPLES = 150  # 1.5 s at 100 Hz


def random_rotations(rng: np.random.Generator, count: int) -> np.ndarray:
    return quaternion.normalize(rng.normal(size=(count, 4)))


def held_pose(
    rng: np.random.Generator,
    q_E_B: np.ndarray,
    q_S_B: np.ndarray,
    earth_heading: np.ndarray | None = None,
    noise: float = NOISE,
) -> np.ndarray:
    """Filter output q_E_S (T, 15, 4) of a pose held still, with noise and per-sensor earth headings."""
    q_E_S = quaternion.multiply(q_E_B, quaternion.conjugate(q_S_B))
    if earth_heading is not None:
        q_E_S = quaternion.multiply(about_z(earth_heading), q_E_S)
    jitter = quaternion.from_rotation_vector(rng.normal(scale=noise, size=(SAMPLES, 15, 3)))
    return quaternion.multiply(q_E_S, jitter)


def wearer(pose: str, heading: float, second_turn: float = math.pi / 2) -> np.ndarray:
    """q_E_B of a wearer facing ``heading``; the turning segments of a second pose turn by ``second_turn``."""
    if pose == "npose":
        reference = reference_pose("npose")
    elif pose == "forward_bend":
        reference = reference_pose("npose")
        for name, axis in TURN_AXES["forward_bend"].items():
            reference[INDEX[name]] = quaternion.from_axis_angle(axis, second_turn)
    else:
        reference = reference_pose("npose")
        for name, axis in TURN_AXES["tpose"].items():
            reference[INDEX[name]] = quaternion.from_axis_angle(axis, second_turn)
    return quaternion.multiply(about_z(heading), reference)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("pose", ["npose", "tpose"])
def test_one_pose_recovers_random_mountings_within_a_degree(seed, pose):
    rng = np.random.default_rng(seed)
    q_S_B = random_rotations(rng, 15)
    heading = rng.uniform(-math.pi, math.pi)
    q_E_S = held_pose(rng, wearer(pose, heading), q_S_B)
    calibration = calibrate(q_E_S, pose, heading_rad=heading)
    error = quaternion.angle_between(calibration.q_S_B, q_S_B)
    assert np.max(error) < ONE_DEGREE, np.degrees(error)
    assert calibration.calibrated.all()
    assert calibration.method == pose


def test_one_pose_with_the_wrong_heading_misses_by_that_heading():
    rng = np.random.default_rng(20)
    q_S_B = random_rotations(rng, 15)
    q_E_S = held_pose(rng, wearer("npose", 0.5), q_S_B, noise=0.0)
    calibration = calibrate(q_E_S, "npose", heading_rad=0.0)
    np.testing.assert_allclose(quaternion.angle_between(calibration.q_S_B, q_S_B), 0.5, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_npose_then_tpose_recovers_mountings_without_knowing_the_heading(seed):
    rng = np.random.default_rng(100 + seed)
    q_S_B = random_rotations(rng, 15)
    heading = rng.uniform(-math.pi, math.pi)
    lift = math.radians(rng.uniform(70.0, 100.0))  # nobody holds exactly 90 deg
    first = held_pose(rng, wearer("npose", heading), q_S_B)
    second = held_pose(rng, wearer("tpose", heading, lift), q_S_B)
    calibration = calibrate_two_pose(first, second, "tpose")
    error = quaternion.angle_between(calibration.q_S_B, q_S_B)
    assert np.max(error) < ONE_DEGREE, np.degrees(error)
    # The avatar faces +x in the N-pose, whatever the wearer's heading.
    posture = compute_posture(BodyModel.from_height(1.8), calibration, first[0], np.ones(15, dtype=bool))
    assert np.max(quaternion.angle_between(posture.q_E_B, quaternion.IDENTITY)) < 2 * ONE_DEGREE


@pytest.mark.parametrize("seed", range(3))
def test_two_poses_resolve_the_arms_of_six_axis_sensors_with_their_own_headings(seed):
    rng = np.random.default_rng(200 + seed)
    q_S_B = random_rotations(rng, 15)
    earth_heading = rng.uniform(-math.pi, math.pi, size=15)  # every 6-axis filter picks its own heading
    first = held_pose(rng, wearer("npose", 0.3), q_S_B, earth_heading)
    second = held_pose(rng, wearer("tpose", 0.3), q_S_B, earth_heading)
    calibration = calibrate_two_pose(first, second, "tpose")
    arms = [INDEX[name] for name in TURN_AXES["tpose"]]
    error = quaternion.angle_between(calibration.q_S_B[arms], q_S_B[arms])
    assert np.max(error) < ONE_DEGREE, np.degrees(error)
    # The per-sensor heading offsets bring every arm segment into one avatar frame.
    posture = compute_posture(BodyModel.from_height(1.8), calibration, second[0], np.ones(15, dtype=bool))
    expected = reference_pose("tpose")
    assert np.max(quaternion.angle_between(posture.q_E_B[arms], expected[arms])) < 2 * ONE_DEGREE
    assert posture.angles["shoulder_l_abduction"] == pytest.approx(90.0, abs=2.0)


def test_npose_then_forward_bend_resolves_pelvis_torso_and_head():
    rng = np.random.default_rng(300)
    q_S_B = random_rotations(rng, 15)
    earth_heading = rng.uniform(-math.pi, math.pi, size=15)
    first = held_pose(rng, wearer("npose", -1.0), q_S_B, earth_heading)
    second = held_pose(rng, wearer("forward_bend", -1.0, math.radians(60.0)), q_S_B, earth_heading)
    calibration = calibrate_two_pose(first, second, "forward_bend")
    trunk = [INDEX[name] for name in ("pelvis", "torso", "head")]
    assert np.max(quaternion.angle_between(calibration.q_S_B[trunk], q_S_B[trunk])) < ONE_DEGREE


def hinge_motion(rng: np.random.Generator, heading: float, count: int = 400, pronation: float = 0.35) -> np.ndarray:
    """q_E_B (count, 15, 4) of a wearer walking in place: hips, knees, shoulders and elbows bend, forearms twist."""
    y, x, z = np.eye(3)[1], np.eye(3)[0], np.eye(3)[2]
    phase = np.linspace(0.0, 6 * math.pi, count)
    q = np.tile(quaternion.IDENTITY, (count, 15, 1))
    for side, sign, offset in (("l", 1.0, 0.0), ("r", -1.0, math.pi)):
        hip = quaternion.multiply(
            quaternion.from_axis_angle(y, -0.5 * np.sin(phase + offset)),
            quaternion.from_axis_angle(x, sign * 0.1 * (1 + np.sin(2 * phase))),
        )
        knee = quaternion.from_axis_angle(y, 0.7 * (1 + np.sin(phase + offset + 1.0)))
        shoulder = quaternion.multiply(
            quaternion.from_axis_angle(y, 0.4 * np.sin(phase + offset + math.pi)),
            quaternion.from_axis_angle(x, sign * 0.2 * (1 + np.cos(phase))),
        )
        elbow = quaternion.from_axis_angle(y, -0.8 * (1 + np.sin(phase + offset)))
        twist = quaternion.from_axis_angle(z, pronation * np.sin(1.7 * phase))
        q[:, INDEX[f"thigh_{side}"]] = hip
        q[:, INDEX[f"shank_{side}"]] = quaternion.multiply(hip, knee)
        q[:, INDEX[f"foot_{side}"]] = q[:, INDEX[f"shank_{side}"]]
        q[:, INDEX[f"upper_arm_{side}"]] = shoulder
        q[:, INDEX[f"forearm_{side}"]] = quaternion.multiply(quaternion.multiply(shoulder, elbow), twist)
        q[:, INDEX[f"hand_{side}"]] = q[:, INDEX[f"forearm_{side}"]]
    q[:, INDEX["torso"]] = quaternion.from_axis_angle(x, 0.1 * np.sin(phase))
    return quaternion.multiply(about_z(heading + 0.3 * np.sin(0.5 * phase))[:, None], q)


@pytest.mark.parametrize("seed", range(4))
def test_hinge_motion_recovers_random_mountings_within_a_degree(seed):
    rng = np.random.default_rng(400 + seed)
    q_S_B = random_rotations(rng, 15)
    heading = rng.uniform(-math.pi, math.pi)
    standing = held_pose(rng, wearer("npose", heading), q_S_B)
    motion_B = hinge_motion(rng, heading)
    jitter = quaternion.from_rotation_vector(rng.normal(scale=NOISE, size=motion_B.shape[:2] + (3,)))
    motion = quaternion.multiply(quaternion.multiply(motion_B, quaternion.conjugate(q_S_B)), jitter)
    calibration = calibrate_hinges(standing, motion)
    error = np.degrees(quaternion.angle_between(calibration.q_S_B, q_S_B))
    assert np.max(error) < 1.0, dict(zip(SEGMENTS, error.round(2)))
    assert calibration.method == "npose+hinges"
    posture = compute_posture(BodyModel.from_height(1.8), calibration, motion[123])
    truth = compute_posture(BodyModel.from_height(1.8), Calibration(q_S_B, np.tile(about_z(-heading), (15, 1)), np.ones(15, dtype=bool)), motion[123])
    for name in ("knee_l_flexion", "elbow_r_flexion", "hip_l_flexion"):
        assert posture.angles[name] == pytest.approx(truth.angles[name], abs=2.0)


def test_hinge_calibration_refuses_joints_that_never_bend():
    rng = np.random.default_rng(450)
    q_S_B = random_rotations(rng, 15)
    standing = held_pose(rng, wearer("npose", 0.0), q_S_B)
    with pytest.raises(CalibrationError, match="bent only"):
        calibrate_hinges(standing, held_pose(rng, wearer("npose", 0.0), q_S_B))


def test_a_second_pose_that_does_not_turn_is_refused():
    rng = np.random.default_rng(5)
    q_S_B = random_rotations(rng, 15)
    first = held_pose(rng, wearer("npose", 0.0), q_S_B)
    with pytest.raises(CalibrationError, match="turned only"):
        calibrate_two_pose(first, held_pose(rng, wearer("npose", 0.0), q_S_B), "tpose")


def test_moving_wearer_is_refused_by_orientation_spread():
    rng = np.random.default_rng(6)
    q_S_B = random_rotations(rng, 15)
    q_E_S = held_pose(rng, wearer("npose", 0.0), q_S_B)
    swing = quaternion.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.linspace(0.0, 0.6, SAMPLES))
    q_E_S[:, INDEX["forearm_r"]] = quaternion.multiply(swing, q_E_S[:, INDEX["forearm_r"]])
    with pytest.raises(CalibrationError, match="moving.*forearm_r") as caught:
        calibrate(q_E_S, "npose")
    assert "upper_arm_r" not in str(caught.value)
    # Without gyroscope samples the message names the turn from the mean only (17 of 34 deg), claiming no rate.
    assert "forearm_r (17 deg)" in str(caught.value) and "deg/s" not in str(caught.value)


def test_moving_wearer_is_refused_by_the_gyroscope():
    rng = np.random.default_rng(7)
    q_E_S = held_pose(rng, wearer("npose", 0.0), random_rotations(rng, 15))
    gyr = rng.normal(scale=0.01, size=(SAMPLES, 15, 3))
    assert calibrate(q_E_S, "npose", gyr=gyr).calibrated.all()
    gyr[:, INDEX["head"], 2] = 1.0  # rad/s: turning the head, orientation output lagging
    with pytest.raises(CalibrationError, match=r"moving.*head \(\d+ deg, 57 deg/s\)"):
        calibrate(q_E_S, "npose", gyr=gyr)


def test_silent_sensors_stay_uncalibrated_and_bad_input_is_refused():
    rng = np.random.default_rng(8)
    q_E_S = held_pose(rng, wearer("npose", 0.0), random_rotations(rng, 15))
    q_E_S[:, INDEX["hand_l"]] = np.nan
    calibration = calibrate(q_E_S, "npose")
    assert not calibration.calibrated[INDEX["hand_l"]]
    assert calibration.calibrated.sum() == 14
    np.testing.assert_array_equal(calibration.q_S_B[INDEX["hand_l"]], quaternion.IDENTITY)
    with pytest.raises(CalibrationError, match="shaped"):
        calibrate(q_E_S[:, :10], "npose")
    with pytest.raises(CalibrationError, match="unknown calibration pose"):
        calibrate(q_E_S, "apose")
    with pytest.raises(CalibrationError, match="no sensor"):
        calibrate(np.full((10, 15, 4), np.nan), "npose")


def test_heading_reset_turns_the_avatar_to_face_forward():
    rng = np.random.default_rng(9)
    q_S_B = random_rotations(rng, 15)
    calibration = calibrate(held_pose(rng, wearer("npose", 0.0), q_S_B), "npose")
    # Later the wearer has turned 70 deg left and bends the right knee.
    turned = wearer("npose", math.radians(70.0))
    turned[INDEX["shank_r"]] = quaternion.multiply(turned[INDEX["shank_r"]], quaternion.from_axis_angle([0, 1, 0], 1.0))
    q_E_S = quaternion.multiply(turned, quaternion.conjugate(q_S_B))
    body = BodyModel.from_height(1.7)
    before = compute_posture(body, calibration, q_E_S)
    assert math.degrees(yaw(before.q_E_B[0])) == pytest.approx(70.0, abs=0.2)  # calibration noise
    reset = calibration.with_heading_reset(q_E_S)
    after = compute_posture(body, reset, q_E_S)
    assert math.degrees(yaw(after.q_E_B[0])) == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_array_equal(reset.q_S_B, calibration.q_S_B)
    for name, value in before.angles.items():
        assert after.angles[name] == pytest.approx(value, abs=1e-6)
    assert after.angles["knee_r_flexion"] == pytest.approx(math.degrees(1.0), abs=0.2)


def test_per_segment_heading_reset_realigns_drifted_six_axis_sensors():
    rng = np.random.default_rng(10)
    q_S_B = random_rotations(rng, 15)
    calibration = calibrate(held_pose(rng, wearer("npose", 0.0), q_S_B), "npose")
    drift = rng.uniform(-0.5, 0.5, size=15)
    q_E_S = quaternion.multiply(about_z(drift), quaternion.multiply(wearer("npose", 0.2), quaternion.conjugate(q_S_B)))
    body = BodyModel.from_height(1.7)
    drifted = compute_posture(body, calibration, q_E_S)
    assert np.max(quaternion.angle_between(drifted.q_E_B, quaternion.IDENTITY)) > math.radians(20.0)
    reset = calibration.with_heading_reset(q_E_S, per_segment=True)
    posture = compute_posture(body, reset, q_E_S)
    assert np.max(quaternion.angle_between(posture.q_E_B, quaternion.IDENTITY)) < math.radians(0.2)


def test_heading_reset_needs_a_trunk_sensor():
    q_E_S = np.tile(quaternion.IDENTITY, (15, 1))
    q_E_S[[INDEX["pelvis"], INDEX["torso"]]] = np.nan
    with pytest.raises(CalibrationError, match="pelvis or torso"):
        Calibration.identity().with_heading_reset(q_E_S)


def test_dict_survives_json_and_toml_round_trips(tmp_path):
    rng = np.random.default_rng(12)
    first = held_pose(rng, wearer("npose", 0.4), random_rotations(rng, 15))
    calibration = calibrate(first, "npose", heading_rad=0.4)
    document = json.loads(json.dumps(calibration.to_dict()))
    back = Calibration.from_dict(document)
    np.testing.assert_allclose(back.q_S_B, calibration.q_S_B, atol=1e-15)
    np.testing.assert_allclose(back.heading, calibration.heading, atol=1e-15)
    np.testing.assert_array_equal(back.calibrated, calibration.calibrated)
    assert back.method == "npose"
    path = tmp_path / "calibration.toml"
    calibration.to_toml(path)
    loaded = Calibration.from_toml(path)
    np.testing.assert_allclose(loaded.q_S_B, calibration.q_S_B, atol=1e-15)
    np.testing.assert_allclose(loaded.heading, calibration.heading, atol=1e-15)
    assert set(document["segments"]) == set(SEGMENTS)


@pytest.mark.parametrize(
    "document, message",
    [
        ({"format": "something else"}, "not a margsuit calibration"),
        ({"format": "margsuit.calibration", "version": 9}, "version"),
        ({"format": "margsuit.calibration", "version": 1, "segments": {"tail": {}}}, "tail"),
        ({"format": "margsuit.calibration", "version": 1, "segments": {"head": {"q_S_B": [1, 2]}}}, "head"),
        ({"format": "margsuit.calibration", "version": 1, "segments": {"head": {"q_S_B": [2, 0, 0, 0]}}}, "unit"),
    ],
)
def test_bad_calibration_documents_are_refused(document, message):
    with pytest.raises(CalibrationError, match=message):
        Calibration.from_dict(document)


def test_bad_calibration_files_are_refused(tmp_path):
    with pytest.raises(CalibrationError, match="cannot read"):
        Calibration.from_toml(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("format = \n")
    with pytest.raises(CalibrationError, match="not valid TOML"):
        Calibration.from_toml(broken)


def test_identity_calibration_passes_orientations_through():
    rng = np.random.default_rng(13)
    q_E_S = random_rotations(rng, 15)
    posture = compute_posture(BodyModel.from_height(1.7), Calibration.identity(), q_E_S)
    assert np.max(quaternion.angle_between(posture.q_E_B, q_E_S)) < 1e-9


def test_heading_reset_skips_a_sensor_marked_absent():
    q_E_S = np.tile(quaternion.IDENTITY, (15, 1))
    q_E_S[INDEX["pelvis"]] = about_z(1.0)  # a stale pelvis value the service still holds
    q_E_S[INDEX["torso"]] = about_z(0.25)
    present = np.ones(15, dtype=bool)
    present[INDEX["pelvis"]] = False
    reset = Calibration.identity().with_heading_reset(q_E_S, present=present)
    assert yaw(reset.heading[0]) == pytest.approx(-0.25)
    assert yaw(Calibration.identity().with_heading_reset(q_E_S).heading[0]) == pytest.approx(-1.0)
