"""The skeleton on a real 16-IMU full-body recording (15 IMUs mapped; tests/data/README-skeleton.md)."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from margsuit.estimator import quaternion
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.calibration import CalibrationError, calibrate, calibrate_hinges
from margsuit.skeleton.kinematics import forward_kinematics
from margsuit.skeleton.posture import (
    FootContact, compute_posture, compute_postures, contact_points, foot_points, joint_angles, segment_orientations,
)
from margsuit.skeleton.segments import INDEX

DATA = pathlib.Path(__file__).parent / "data" / "fullbody_excerpt.npz"

# Anatomical ranges (deg): knees hyperextend a little, elbows up to some 10-15 deg in many people.
KNEE_RANGE = (-15.0, 150.0)
ELBOW_RANGE = (-15.0, 150.0)
# From about 90 s (fast walking or jogging, arms swinging) the elbows read down to -35 deg (left)
# and -26 deg (right) at the back of each swing. Not mainly heading drift of the 6-axis estimates:
# the gyroscopes alone, integrated from the still stand at 86-88 s (no heading reference at all),
# give -25 and -20 deg, and margsuit's own 6-axis filter does no better (-34); the elbow axes that
# the relative motion implies differ by 26-52 deg between the first and the second half
# (tests/data/fullbody_elbow_diagnosis.py). So the sensors themselves turn that way relative to
# each other; over the whole recording the elbows are only held to this wider band.
ELBOW_RANGE_LATE = (-40.0, 150.0)
FRESH = 85.0  # s, end of the stretch in which the calibration is fresh

@pytest.fixture(scope="module")
def recording() -> dict[str, np.ndarray]:
    with np.load(DATA) as data:
        return {key: data[key] for key in data.files}


def window(recording, start: float, stop: float) -> slice:
    t = recording["t"]
    indices = np.flatnonzero((t >= start) & (t < stop))
    return slice(indices[0], indices[-1] + 1)


@pytest.fixture(scope="module")
def calibrated(recording):
    standing = window(recording, 41.0, 44.0)
    q = recording["quat"].astype(float)
    calibration = calibrate_hinges(q[standing], q, gyr_npose=recording["gyr"][standing].astype(float))
    return calibration, segment_orientations(calibration, q, np.ones(15, dtype=bool))


def test_the_standing_start_is_accepted_and_the_first_moves_are_refused(recording):
    q, gyr = recording["quat"].astype(float), recording["gyr"].astype(float)
    standing = window(recording, 41.0, 44.0)
    assert calibrate(q[standing], "npose", gyr=gyr[standing]).calibrated.all()
    moving = window(recording, 46.0, 49.0)
    with pytest.raises(CalibrationError, match="moving"):
        calibrate(q[moving], "npose", gyr=gyr[moving])


def test_knee_and_elbow_angles_stay_anatomical_through_the_whole_recording(recording, calibrated):
    calibration, q_E_B = calibrated
    t = recording["t"]
    after_start = t >= 40.2  # the shipped filter's first samples are still converging
    fresh = after_start & (t < FRESH)
    angles = joint_angles(q_E_B)
    checks = [
        ("knee_l_flexion", after_start, KNEE_RANGE),
        ("knee_r_flexion", after_start, KNEE_RANGE),
        ("elbow_l_flexion", fresh, ELBOW_RANGE),
        ("elbow_r_flexion", fresh, ELBOW_RANGE),
        ("elbow_l_flexion", after_start, ELBOW_RANGE_LATE),
        ("elbow_r_flexion", after_start, ELBOW_RANGE_LATE),
    ]
    for name, when, (low, high) in checks:
        values = angles[name][when]
        assert low <= values.min() and values.max() <= high, (name, values.min(), values.max())
    # The recording does bend them: this is not a wearer standing still.
    for name in ("knee_l_flexion", "knee_r_flexion", "elbow_l_flexion", "elbow_r_flexion"):
        assert np.ptp(angles[name][fresh]) > 60.0, name


def test_sitting_reads_as_bent_knees_and_flexed_hips(recording, calibrated):
    _, q_E_B = calibrated
    angles = joint_angles(q_E_B)
    sitting, standing = window(recording, 60.0, 75.0), window(recording, 41.0, 44.0)
    for side in ("l", "r"):
        assert 60.0 < np.median(angles[f"knee_{side}_flexion"][sitting]) < 110.0
        assert 40.0 < np.median(angles[f"hip_{side}_flexion"][sitting]) < 100.0
        assert abs(np.median(angles[f"knee_{side}_flexion"][standing])) < 3.0


def test_sitting_puts_the_knees_forward_of_the_hips(recording, calibrated):
    _, q_E_B = calibrated
    body = BodyModel.from_height(1.75)
    sitting = window(recording, 60.0, 75.0)
    positions = forward_kinematics(body, q_E_B[sitting], body.reference_root)
    for side in ("l", "r"):
        thigh = positions[:, INDEX[f"shank_{side}"]] - positions[:, INDEX[f"thigh_{side}"]]
        # The avatar faces +x: a thigh of a sitter points forward and only a little down.
        assert np.median(thigh[:, 0]) > 0.6 * body.lengths["thigh"]


def test_a_calibration_facing_the_wrong_way_would_fail_the_range_check(recording):
    """The range check can fail: one pose with the wearer's heading taken as 0 turns flexion around."""
    q = recording["quat"].astype(float)
    standing = window(recording, 41.0, 44.0)
    naive = calibrate(q[standing], "npose", heading_rad=0.0)
    angles = joint_angles(segment_orientations(naive, q, np.ones(15, dtype=bool)))
    assert angles["knee_l_flexion"].min() < KNEE_RANGE[0] - 30.0


def test_posture_runs_on_every_real_sample(recording, calibrated):
    calibration, q_E_B = calibrated
    body = BodyModel.from_height(1.75)
    q = recording["quat"].astype(float)
    for index in range(0, q.shape[0], 250):
        posture = compute_posture(body, calibration, q[index], np.ones(15, dtype=bool))
        assert np.max(quaternion.angle_between(posture.q_E_B, q_E_B[index])) < 1e-6
        assert np.all(np.isfinite(posture.positions))


@pytest.fixture(scope="module")
def walked(recording, calibrated):
    """Postures of the whole recording with the root placed by foot contact (one pass)."""
    calibration, _ = calibrated
    body = BodyModel.from_height(1.75)
    q = recording["quat"].astype(float)
    present = np.ones(q.shape[:2], dtype=bool)
    contact = FootContact(body)
    q_E_B, positions, angles = compute_postures(body, calibration, q, present, foot_contacts=[contact] * q.shape[0])
    return body, q_E_B, positions


def test_foot_contact_walks_the_avatar_at_a_walking_pace_and_sits_it_down(recording, walked):
    body, q_E_B, positions = walked
    t, root = recording["t"], positions[:, INDEX["pelvis"]]
    standing, sitting = window(recording, 41.0, 44.0), window(recording, 60.0, 75.0)
    # Standing still: on its feet at the body model's pelvis height, not moving.
    assert abs(np.median(root[standing, 2]) - body.pelvis_height) < 0.05
    assert np.ptp(root[standing, :2], axis=0).max() < 0.02
    # Sitting: the pelvis comes down towards chair height and stays where it sat.
    assert np.median(root[sitting, 2]) < body.pelvis_height - 0.2
    assert np.ptp(root[sitting, :2], axis=0).max() < 0.1
    # Walking (95 s on): the pelvis travels at a human walking pace, without jumps.
    walking = window(recording, 95.0, t[-1])
    steps = np.linalg.norm(np.diff(root[walking, :2], axis=0), axis=1)
    speed = steps.sum() / (t[walking][-1] - t[walking][0])
    assert 1.2 < speed < 1.6, speed  # about 1.4 m/s
    assert steps.max() < 0.25  # m in one frame of 40 ms
    # The lowest point of the feet is on the floor in every frame.
    points = contact_points(foot_points(body), quaternion.to_matrix_unit(q_E_B), positions)
    np.testing.assert_allclose(points[..., 2].min(axis=-1), 0.0, atol=1e-9)


def test_foot_contact_in_one_pass_equals_one_frame_at_a_time(recording, calibrated, walked):
    calibration, _ = calibrated
    body, _, positions = walked
    q = recording["quat"].astype(float)
    contact = FootContact(body)
    for index in range(q.shape[0]):
        posture = compute_posture(body, calibration, q[index], np.ones(15, dtype=bool), foot_contact=contact)
        assert np.array_equal(posture.positions, positions[index]), index
