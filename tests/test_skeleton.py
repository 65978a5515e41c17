"""Body model, forward kinematics and posture (skeleton/)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from margsuit.errors import UserError
from margsuit.estimator import quaternion
from margsuit.skeleton.body import PROPORTIONS, BodyModel
from margsuit.skeleton.calibration import Calibration, about_z
from margsuit.skeleton.kinematics import forward_kinematics, forward_kinematics_matrices, segment_ends
from margsuit.skeleton.posture import ANGLE_NAMES, compute_posture, compute_postures, joint_angles, segment_orientations
from margsuit.skeleton.segments import INDEX, PARENT, SEGMENTS

X = np.array([1.0, 0.0, 0.0])
Y = np.array([0.0, 1.0, 0.0])
Z = np.array([0.0, 0.0, 1.0])
IDENTITY_POSE = np.tile(quaternion.IDENTITY, (15, 1))


@pytest.fixture(scope="module")
def body() -> BodyModel:
    return BodyModel.from_height(1.75)


def pose_with(**turns: tuple[np.ndarray, float]) -> np.ndarray:
    """q_E_B with the named segments turned (axis, degrees) in E, the rest identity."""
    q = IDENTITY_POSE.copy()
    for name, (axis, degrees) in turns.items():
        q[INDEX[name]] = quaternion.from_axis_angle(axis, math.radians(degrees))
    return q


def test_lengths_scale_with_height_and_overrides_win():
    short, tall = BodyModel.from_height(1.5), BodyModel.from_height(2.0)
    for name in PROPORTIONS:
        assert tall.lengths[name] / short.lengths[name] == pytest.approx(2.0 / 1.5)
    custom = BodyModel.from_height(1.75, {"thigh": 0.5})
    assert custom.lengths["thigh"] == 0.5
    assert custom.offsets[INDEX["shank_l"]][2] == -0.5
    assert custom.lengths["shank"] == BodyModel.from_height(1.75).lengths["shank"]


def test_reference_pose_stands_on_the_floor_with_the_head_at_full_height(body):
    positions = forward_kinematics(body, IDENTITY_POSE, body.reference_root)
    ends = segment_ends(body, IDENTITY_POSE, positions)
    assert ends[INDEX["head"], 2] == pytest.approx(1.75)
    assert ends[INDEX["foot_l"], 2] == pytest.approx(0.0, abs=1e-12)
    assert positions[INDEX["upper_arm_l"], 2] == pytest.approx(0.818 * 1.75)
    # Left is +y, the arms hang below the shoulders, the feet point forward (+x).
    assert positions[INDEX["upper_arm_l"], 1] > 0 > positions[INDEX["upper_arm_r"], 1]
    assert positions[INDEX["hand_l"], 2] < positions[INDEX["forearm_l"], 2] < positions[INDEX["upper_arm_l"], 2]
    assert ends[INDEX["foot_r"], 0] > 0


def test_fk_of_the_reference_pose_is_the_sum_of_offsets(body):
    positions = forward_kinematics(body, IDENTITY_POSE, np.zeros(3))
    for index in range(15):
        expected = np.zeros(3)
        walk = index
        while PARENT[walk] >= 0:
            expected += body.offsets[walk]
            walk = PARENT[walk]
        np.testing.assert_allclose(positions[index], expected, atol=1e-12)


def test_fk_keeps_every_bone_length_and_turns_children_with_the_parent(body):
    rng = np.random.default_rng(3)
    q_E_B = quaternion.normalize(rng.normal(size=(20, 15, 4)))
    root = rng.normal(size=(20, 3))
    positions = forward_kinematics(body, q_E_B, root)
    assert positions.shape == (20, 15, 3)
    np.testing.assert_allclose(positions[:, 0], root)
    for index, parent in enumerate(PARENT):
        if parent >= 0:
            bone = np.linalg.norm(positions[:, index] - positions[:, parent], axis=-1)
            np.testing.assert_allclose(bone, np.linalg.norm(body.offsets[index]), atol=1e-12)
    # A turn of the whole body turns every joint about the root.
    turn = quaternion.from_axis_angle(Z, 0.7)
    turned = forward_kinematics(body, quaternion.multiply(turn, q_E_B[0]), root[0])
    np.testing.assert_allclose(turned - root[0], quaternion.rotate(turn, positions[0] - root[0]), atol=1e-12)


def test_fk_of_a_bent_elbow_puts_the_hand_forward(body):
    q_E_B = pose_with(forearm_l=(Y, -90.0), hand_l=(Y, -90.0))
    positions = forward_kinematics(body, q_E_B, body.reference_root)
    elbow, wrist = positions[INDEX["forearm_l"]], positions[INDEX["hand_l"]]
    np.testing.assert_allclose(wrist - elbow, [body.lengths["forearm"], 0.0, 0.0], atol=1e-12)


ARM_L, ARM_R = ("upper_arm_l", "forearm_l", "hand_l"), ("upper_arm_r", "forearm_r", "hand_r")
LEG_L, LEG_R = ("thigh_l", "shank_l", "foot_l"), ("thigh_r", "shank_r", "foot_r")


@pytest.mark.parametrize(
    "chain, axis, degrees, name, expected",
    [
        (LEG_L[1:], Y, 60.0, "knee_l_flexion", 60.0),
        (LEG_R[1:], Y, 100.0, "knee_r_flexion", 100.0),
        (LEG_R[1:], Y, -5.0, "knee_r_flexion", -5.0),
        (ARM_L[1:], Y, -75.0, "elbow_l_flexion", 75.0),
        (ARM_R[1:], Y, -30.0, "elbow_r_flexion", 30.0),
        (LEG_L, Y, -40.0, "hip_l_flexion", 40.0),
        (LEG_R, Y, 15.0, "hip_r_flexion", -15.0),
        (LEG_R, X, -25.0, "hip_r_abduction", 25.0),
        (LEG_L, X, 20.0, "hip_l_abduction", 20.0),
        (ARM_L, X, 90.0, "shoulder_l_abduction", 90.0),
        (ARM_R, X, -90.0, "shoulder_r_abduction", 90.0),
        (ARM_R, Y, -120.0, "shoulder_r_flexion", 120.0),
        (ARM_L, Y, -60.0, "shoulder_l_flexion", 60.0),
    ],
)
def test_joint_angles_of_known_poses(chain, axis, degrees, name, expected):
    angles = joint_angles(pose_with(**{segment: (axis, degrees) for segment in chain}))
    assert set(angles) == set(ANGLE_NAMES)
    assert angles[name] == pytest.approx(expected, abs=1e-9)
    for other, value in angles.items():
        if other != name:
            assert value == pytest.approx(0.0, abs=1e-9), other


def test_joint_angles_do_not_depend_on_the_whole_body_orientation():
    q_E_B = pose_with(shank_l=(Y, 45.0), forearm_r=(Y, -80.0), thigh_r=(X, -15.0))
    turn = quaternion.from_axis_angle(np.array([0.3, -0.5, 0.8]), 2.0)
    before, after = joint_angles(q_E_B), joint_angles(quaternion.multiply(turn, q_E_B))
    for name in ANGLE_NAMES:
        assert after[name] == pytest.approx(before[name], abs=1e-9)


def test_compute_posture_applies_the_calibration(body):
    rng = np.random.default_rng(11)
    q_S_B = quaternion.normalize(rng.normal(size=(15, 4)))
    heading = np.tile(about_z(0.4), (15, 1))
    calibration = Calibration(q_S_B, heading, np.ones(15, dtype=bool), "test")
    q_A_B = pose_with(shank_r=(Y, 70.0), forearm_l=(Y, -50.0))
    # q_E_S = conj(heading) * q_A_B * conj(q_S_B) so that heading * q_E_S * q_S_B = q_A_B.
    q_E_S = quaternion.multiply(quaternion.multiply(quaternion.conjugate(heading), q_A_B), quaternion.conjugate(q_S_B))
    posture = compute_posture(body, calibration, q_E_S, np.ones(15, dtype=bool))
    assert np.max(quaternion.angle_between(posture.q_E_B, q_A_B)) < 1e-7
    assert posture.angles["knee_r_flexion"] == pytest.approx(70.0, abs=1e-6)
    assert posture.angles["elbow_l_flexion"] == pytest.approx(50.0, abs=1e-6)
    np.testing.assert_allclose(posture.positions[0], [0.0, 0.0, body.pelvis_height])
    assert all(isinstance(value, float) for value in posture.angles.values())


def test_a_missing_segment_takes_its_parents_orientation(body):
    q_E_S = pose_with(thigh_l=(Y, -30.0), shank_l=(Y, 20.0), upper_arm_r=(X, -60.0))
    present = np.ones(15, dtype=bool)
    present[INDEX["shank_l"]] = False
    present[INDEX["forearm_r"]] = False
    q_E_S[INDEX["forearm_r"]] = np.nan  # what a silent sensor leaves behind
    posture = compute_posture(body, Calibration.identity(), q_E_S, present)
    assert quaternion.angle_between(posture.q_E_B[INDEX["shank_l"]], q_E_S[INDEX["thigh_l"]]) < 1e-9
    # The foot hangs on the shank, which itself follows the thigh: the foot keeps its own sensor.
    assert quaternion.angle_between(posture.q_E_B[INDEX["foot_l"]], quaternion.IDENTITY) < 1e-9
    assert quaternion.angle_between(posture.q_E_B[INDEX["forearm_r"]], q_E_S[INDEX["upper_arm_r"]]) < 1e-9
    assert posture.angles["knee_l_flexion"] == pytest.approx(0.0, abs=1e-9)
    assert np.all(np.isfinite(posture.positions))
    # Present defaults to the finite rows.
    default = compute_posture(body, Calibration.identity(), q_E_S)
    assert quaternion.angle_between(default.q_E_B[INDEX["forearm_r"]], q_E_S[INDEX["upper_arm_r"]]) < 1e-9


def test_a_missing_pelvis_follows_the_torso():
    q_E_S = pose_with(torso=(Z, 50.0))
    present = np.ones(15, dtype=bool)
    present[0] = False
    q_E_B = segment_orientations(Calibration.identity(), q_E_S, present)
    assert quaternion.angle_between(q_E_B[0], q_E_S[INDEX["torso"]]) < 1e-9


def test_body_toml_round_trip(tmp_path, body):
    custom = BodyModel.from_height(1.62, {"forearm": 0.25, "hip_width": 0.3})
    path = tmp_path / "body.toml"
    custom.to_toml(path)
    loaded = BodyModel.from_toml(path)
    assert loaded.height_m == 1.62
    assert loaded.lengths == custom.lengths
    np.testing.assert_array_equal(loaded.offsets, custom.offsets)
    np.testing.assert_array_equal(loaded.ends, custom.ends)
    # A file with the height alone takes every proportion from it.
    short = tmp_path / "short.toml"
    short.write_text("[body]\nheight_m = 1.5\n")
    assert BodyModel.from_toml(short).lengths == BodyModel.from_height(1.5).lengths


@pytest.mark.parametrize(
    "text, message",
    [
        ("[body]\nheight_m = -1\n", "positive"),
        ("[body]\nheight = 1.8\n", "height_m"),
        ("[body]\nheight_m = 1.8\n[body.lengths]\nthumb = 0.1\n", "thumb"),
        ("[body]\nheight_m = 1.8\n[body.lengths]\nthigh = 'long'\n", "thigh"),
        ("[body\nheight_m = 1.8\n", "not valid TOML"),
        ("[body]\nheight_m = 1.8\nweight_kg = 80\n", "weight_kg"),
    ],
)
def test_bad_body_files_raise_user_errors(tmp_path, text, message):
    path = tmp_path / "body.toml"
    path.write_text(text)
    with pytest.raises(UserError, match=message):
        BodyModel.from_toml(path)


def test_a_missing_body_file_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="cannot read body model"):
        BodyModel.from_toml(tmp_path / "nowhere.toml")


def test_every_segment_has_an_offset_and_an_end(body):
    assert body.offsets.shape == (15, 3) and body.ends.shape == (15, 3)
    for index, name in enumerate(SEGMENTS):
        assert np.linalg.norm(body.ends[index]) > 0.01, name
        if PARENT[index] >= 0 and name != "head":
            assert np.linalg.norm(body.offsets[index]) > 0.01, name


@pytest.mark.parametrize("degrees", [88.0, 89.999, 90.0, 90.001, 92.0])
def test_shoulder_angles_are_smooth_through_the_t_pose(degrees):
    angles = joint_angles(pose_with(**{segment: (X, degrees) for segment in ARM_L}))
    assert angles["shoulder_l_abduction"] == pytest.approx(degrees, abs=1e-6)
    assert angles["shoulder_l_flexion"] == pytest.approx(0.0, abs=1e-6)


def test_fast_forward_kinematics_equals_the_loop_over_parents(body):
    rng = np.random.default_rng(21)
    q_E_B = quaternion.normalize(rng.normal(size=(7, 15, 4)))
    root = rng.normal(size=(7, 3))
    loop = forward_kinematics(body, q_E_B, root)
    fast = forward_kinematics_matrices(body, quaternion.to_matrix(q_E_B), root)
    np.testing.assert_allclose(fast, loop, atol=1e-12)


def test_posture_normalises_slightly_off_unit_input(body):
    rng = np.random.default_rng(22)
    q_E_S = quaternion.normalize(rng.normal(size=(15, 4))) * 1.01
    posture = compute_posture(body, Calibration.identity(), q_E_S)
    np.testing.assert_allclose(np.linalg.norm(posture.q_E_B, axis=-1), 1.0)
    for index, parent in enumerate(PARENT):
        if parent >= 0:
            bone = np.linalg.norm(posture.positions[index] - posture.positions[parent])
            assert bone == pytest.approx(np.linalg.norm(body.offsets[index]))


def test_foot_contact_keeps_the_stance_foot_in_place_and_walks(body):
    from margsuit.skeleton.posture import FootContact

    contact = FootContact(body)
    standing = compute_posture(body, Calibration.identity(), IDENTITY_POSE, foot_contact=contact)
    np.testing.assert_allclose(standing.positions[0], body.reference_root, atol=1e-12)
    # Swing the right leg forward (hip flexion, knee bent): the left foot stays put on the floor.
    toes = []
    for degrees in np.linspace(0.0, 30.0, 10):
        q = pose_with(
            thigh_r=(Y, -degrees), shank_r=(Y, -degrees + 0.5 * degrees), foot_r=(Y, -0.5 * degrees),
            thigh_l=(Y, 0.5 * degrees), shank_l=(Y, 0.5 * degrees), foot_l=(Y, 0.5 * degrees),
        )
        posture = compute_posture(body, Calibration.identity(), q, foot_contact=contact)
        ends = segment_ends(body, posture.q_E_B, posture.positions)
        toes.append(ends[INDEX["foot_l"]])
        assert min(ends[INDEX["foot_l"], 2], ends[INDEX["foot_r"], 2]) == pytest.approx(0.0, abs=1e-9)
    toes = np.array(toes)
    # The left toe is the pivot from the first bend on: it does not slide.
    np.testing.assert_allclose(toes[1:, :2], np.broadcast_to(toes[1, :2], (9, 2)), atol=1e-9)
    np.testing.assert_allclose(toes[1:, 2], 0.0, atol=1e-9)
    # Leaning forward over the planted toe carries the pelvis forward (and up onto the toes).
    assert posture.positions[0, 0] > 0.05
    assert posture.positions[0, 2] > body.pelvis_height


def test_batched_segment_orientations_equal_one_frame_at_a_time():
    rng = np.random.default_rng(23)
    q_E_S = quaternion.normalize(rng.normal(size=(6, 15, 4)))
    present = rng.random(size=(6, 15)) > 0.3
    present[0, :2] = False  # no pelvis and no torso in the first frame
    calibration = Calibration(quaternion.normalize(rng.normal(size=(15, 4))), np.tile(about_z(0.3), (15, 1)),
                              np.ones(15, dtype=bool))
    batched = segment_orientations(calibration, q_E_S, present)
    for frame in range(6):
        single = segment_orientations(calibration, q_E_S[frame], present[frame])
        np.testing.assert_allclose(batched[frame], single, atol=1e-12)
    np.testing.assert_allclose(batched[0, 0], quaternion.IDENTITY)


def test_postures_of_several_suits_in_one_pass_equal_each_frame_alone():
    """compute_postures with one calibration per frame (the pose service composes every suit whose tick
    completed in one batch) gives, bitwise, compute_posture of each frame with its own calibration."""
    rng = np.random.default_rng(12)
    body = BodyModel.from_height(1.81)
    q_E_S = quaternion.normalize(rng.normal(size=(9, 15, 4)))
    present = rng.random((9, 15)) > 0.2
    present[0] = True
    present[4, INDEX["pelvis"]] = False
    calibrations = [
        Calibration(quaternion.normalize(rng.normal(size=(15, 4))), quaternion.normalize(rng.normal(size=(15, 4))),
                    np.ones(15, dtype=bool), "npose")
        for _ in range(3)
    ]
    per_frame = [calibrations[frame % 3] for frame in range(9)]
    q_E_B, positions, angles = compute_postures(body, per_frame, q_E_S, present)
    for frame in range(9):
        one = compute_posture(body, per_frame[frame], q_E_S[frame], present[frame])
        assert np.array_equal(one.q_E_B, q_E_B[frame]) and np.array_equal(one.positions, positions[frame])
        assert np.array_equal([one.angles[name] for name in ANGLE_NAMES], angles[frame])
    # Each frame's own calibration counts: the same orientations under another calibration differ.
    other = compute_posture(body, calibrations[1], q_E_S[0], present[0])
    assert not np.allclose(other.q_E_B, q_E_B[0])
