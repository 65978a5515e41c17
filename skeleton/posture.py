"""The avatar's posture: segment orientations, joint positions and joint angles from q_E_S.

Joint angles (degrees) come from the distal segment's long axis d (its -z, pointing from the
joint to the segment's end in the reference pose) expressed in the proximal segment's frame,
through the swing s: the rotation vector of the shortest turn that takes -z onto d,
s = angle(-z, d) * (d_y, -d_x, 0) / |(d_x, d_y)|. It is continuous everywhere except with
the limb pointing straight up (180 deg), so the T-pose and reaching forward are both smooth.

- flexion is the swing about -y (d moves forward, +x) for hip, shoulder and elbow and about
  +y (d moves backward) for the knee: flexion = ±angle * d_x / |(d_x, d_y)|;
- abduction is the swing toward the limb's side (+y on the left, -y on the right):
  abduction = ±angle * d_y / |(d_x, d_y)|.

For a movement in one plane they are the plane angles (a knee bent 60 deg reads 60).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from margsuit.estimator import quaternion
from margsuit.skeleton.body import FOOT_FORWARD_SHARE, BodyModel
from margsuit.skeleton.calibration import Calibration
from margsuit.skeleton.kinematics import forward_kinematics_matrices
from margsuit.skeleton.segments import INDEX, PARENT

ANGLE_NAMES: tuple[str, ...] = (
    "knee_l_flexion",
    "knee_r_flexion",
    "elbow_l_flexion",
    "elbow_r_flexion",
    "hip_l_flexion",
    "hip_r_flexion",
    "hip_l_abduction",
    "hip_r_abduction",
    "shoulder_l_flexion",
    "shoulder_r_flexion",
    "shoulder_l_abduction",
    "shoulder_r_abduction",
)

# (joint, proximal, distal, sign of d_x for flexion, sign of d_y for abduction or 0 for none).
_JOINTS: tuple[tuple[str, str, str, float, float], ...] = (
    ("knee_l", "thigh_l", "shank_l", -1.0, 0.0),
    ("knee_r", "thigh_r", "shank_r", -1.0, 0.0),
    ("elbow_l", "upper_arm_l", "forearm_l", 1.0, 0.0),
    ("elbow_r", "upper_arm_r", "forearm_r", 1.0, 0.0),
    ("hip_l", "pelvis", "thigh_l", 1.0, 1.0),
    ("hip_r", "pelvis", "thigh_r", 1.0, -1.0),
    ("shoulder_l", "torso", "upper_arm_l", 1.0, 1.0),
    ("shoulder_r", "torso", "upper_arm_r", 1.0, -1.0),
)
_PROXIMAL = np.array([INDEX[joint[1]] for joint in _JOINTS])
_DISTAL = np.array([INDEX[joint[2]] for joint in _JOINTS])
_FLEXION_SIGN = np.array([joint[3] for joint in _JOINTS])
_ABDUCTION_SIGN = np.array([joint[4] for joint in _JOINTS])
_HAS_ABDUCTION = _ABDUCTION_SIGN != 0


_FEET = np.array([INDEX["foot_l"], INDEX["foot_r"]])
ROOTS = ("feet", "fixed")  # where the root goes: by foot contact, or at the standing height over the origin


class FootContact:
    """Root position from foot contact: the lowest point of the feet rests on the floor z = 0 and,
    while it stays the lowest, keeps its place on the floor, so the avatar walks instead of sliding.

    Each foot touches with its toe (the segment end) and its heel (behind the ankle). Pure state,
    no clock: call ``update`` once per frame, in time order.
    """

    def __init__(self, body: BodyModel, start_xy: tuple[float, float] = (0.0, 0.0)) -> None:
        self._points_B = foot_points(body)
        self._root = [float(start_xy[0]), float(start_xy[1]), body.pelvis_height]  # plain floats: cheap per frame
        self._contact: int | None = None  # index of the point on the floor: foot * 2 + (0 toe, 1 heel)
        self._anchor = (0.0, 0.0)  # floor position (x, y) of that point, m

    @property
    def root(self) -> np.ndarray:
        """The last root position (3,), m."""
        return np.array(self._root)

    def update(self, R_E_B: np.ndarray, positions_from_root: np.ndarray) -> np.ndarray:
        """Root (3,) from this frame's rotation matrices (15, 3, 3) and joint positions relative to the root (15, 3)."""
        return np.array(self.place(contact_points(self._points_B, R_E_B, positions_from_root).tolist()))

    def place(self, points: list[list[float]]) -> list[float]:
        """Root [x, y, z] from this frame's toe_l, heel_l, toe_r, heel_r relative to the root (4 x [x, y, z])."""
        heights = [point[2] for point in points]
        lowest = heights.index(min(heights))
        x, y, z = points[lowest]
        root = self._root
        if lowest != self._contact:
            # A new point touches down where it is now, under the root of the last frame.
            self._anchor = (root[0] + x, root[1] + y)
            self._contact = lowest
        root[0], root[1], root[2] = self._anchor[0] - x, self._anchor[1] - y, -z
        return list(root)


# Calibrations that do not come from a still pose: they turn the avatar where it stands. Any other
# (a pose held still) puts it back at the origin of the floor.
IN_PLACE_CALIBRATIONS = ("heading_reset", "npose+hinges")


def foot_points(body: BodyModel) -> np.ndarray:
    """The points a foot touches the floor with, in its frame (2, 3): toe (the segment end), heel (behind the ankle)."""
    heel = np.array([-(1.0 - FOOT_FORWARD_SHARE) * body.lengths["foot"], 0.0, -body.lengths["ankle_height"]])
    toe = np.asarray(body.ends[INDEX["foot_l"]], dtype=float)
    return np.stack([toe, heel])


def contact_points(points_B: np.ndarray, R_E_B: np.ndarray, positions_from_root: np.ndarray) -> np.ndarray:
    """toe_l, heel_l, toe_r, heel_r relative to the root (..., 4, 3): p = p_ankle + R_foot point_B,
    from rotation matrices (..., 15, 3, 3) and joint positions relative to the root (..., 15, 3)."""
    offsets = np.swapaxes(R_E_B[..., _FEET, :, :] @ points_B.T, -1, -2)  # (..., 2 feet, 2 points, 3)
    points = positions_from_root[..., _FEET, None, :] + offsets
    return points.reshape(points.shape[:-3] + (4, 3))


@dataclass(frozen=True, eq=False)
class Posture:
    """One avatar frame: q_E_B (15, 4), proximal joint positions (15, 3) in m, joint angles in degrees."""

    q_E_B: np.ndarray
    positions: np.ndarray
    angles: dict[str, float]


def segment_orientations(calibration: Calibration, q_E_S: np.ndarray, present: np.ndarray) -> np.ndarray:
    """q_E_B = heading * q_E_S * q_S_B (..., 15, 4); a segment not present takes its parent's orientation.

    Without a pelvis the root takes the torso's orientation, else the identity.
    """
    return _segment_orientations(calibration.composition, q_E_S, present)


def _segment_orientations(composition: np.ndarray, q_E_S: np.ndarray, present: np.ndarray) -> np.ndarray:
    """segment_orientations with the calibration's composition (15, 4, 4) or one per frame (..., 15, 4, 4)."""
    q_E_S = np.asarray(q_E_S, dtype=float)
    present = np.asarray(present, dtype=bool)
    q_E_B = np.einsum("...nij,...nj->...ni", composition, q_E_S)
    missing = ~np.broadcast_to(present, q_E_B.shape[:-1])
    if missing.ndim == 1 and np.any(missing):
        # One frame: walk the missing segments in SEGMENTS order (parents come first).
        torso = INDEX["torso"]
        if missing[0]:
            q_E_B[0] = quaternion.IDENTITY if missing[torso] else q_E_B[torso]
        for index in np.flatnonzero(missing[1:]) + 1:
            q_E_B[index] = q_E_B[PARENT[index]]
    elif np.any(missing):
        q_E_B = np.array(q_E_B)
        torso = INDEX["torso"]
        root_missing = missing[..., 0]
        fallback = np.where((~missing[..., torso])[..., None], q_E_B[..., torso, :], quaternion.IDENTITY)
        q_E_B[..., 0, :] = np.where(root_missing[..., None], fallback, q_E_B[..., 0, :])
        for index, parent in enumerate(PARENT):
            if parent >= 0:
                q_E_B[..., index, :] = np.where(missing[..., index, None], q_E_B[..., parent, :], q_E_B[..., index, :])
    return q_E_B


def joint_angles(q_E_B: np.ndarray) -> dict[str, np.ndarray]:
    """Knee and elbow flexion, hip and shoulder flexion and abduction (degrees) from q_E_B (..., 15, 4)."""
    return _angles_from_matrices(quaternion.to_matrix(q_E_B))


def _angles_from_matrices(R_E_B: np.ndarray) -> dict[str, np.ndarray]:
    # d_P = R_E_P^T (-z column of R_E_D): the distal long axis in the proximal frame.
    down_E = -R_E_B[..., _DISTAL, :, :][..., 2]
    d = np.einsum("...ji,...j->...i", R_E_B[..., _PROXIMAL, :, :], down_E)
    sideways = np.hypot(d[..., 0], d[..., 1])
    swing = np.arctan2(sideways, -d[..., 2])  # angle from hanging straight, [0, pi]
    scale = np.degrees(np.where(sideways > 1e-12, swing / np.where(sideways > 1e-12, sideways, 1.0), 1.0))
    flexion = _FLEXION_SIGN * scale * d[..., 0]
    abduction = _ABDUCTION_SIGN * scale * d[..., 1]
    angles: dict[str, np.ndarray] = {}
    for column, joint in enumerate(_JOINTS):
        angles[f"{joint[0]}_flexion"] = flexion[..., column]
        if _HAS_ABDUCTION[column]:
            angles[f"{joint[0]}_abduction"] = abduction[..., column]
    return {name: angles[name] for name in ANGLE_NAMES}


def compute_posture(
    body: BodyModel,
    calibration: Calibration,
    q_E_S: np.ndarray,
    present: np.ndarray | None = None,
    root: np.ndarray | None = None,
    foot_contact: FootContact | None = None,
) -> Posture:
    """One avatar frame from the 15 sensor orientations q_E_S (15, 4).

    ``present`` (15,) marks the sensors that report (default: those with finite q_E_S);
    ``root`` is the pelvis position in E, m (default: standing height of the body model);
    ``foot_contact`` (one per suit, kept between calls) places the root by foot contact instead.
    """
    q_E_S = np.asarray(q_E_S, dtype=float)
    if present is None:
        present = np.all(np.isfinite(q_E_S), axis=-1)
    q_E_S = np.where(np.asarray(present, dtype=bool)[:, None], q_E_S, quaternion.IDENTITY)
    q_E_B = segment_orientations(calibration, q_E_S, present)
    q_E_B /= np.linalg.norm(q_E_B, axis=-1, keepdims=True)
    R_E_B = quaternion.to_matrix_unit(q_E_B)
    if foot_contact is not None:
        positions = forward_kinematics_matrices(body, R_E_B, np.zeros(3))
        positions += foot_contact.update(R_E_B, positions)
    else:
        positions = forward_kinematics_matrices(body, R_E_B, body.reference_root if root is None else root)
    angles = {name: float(value) for name, value in _angles_from_matrices(R_E_B).items()}
    return Posture(q_E_B=q_E_B, positions=positions, angles=angles)


def compute_postures(
    body: BodyModel,
    calibration: Calibration | Sequence[Calibration],
    q_E_S: np.ndarray,
    present: np.ndarray,
    foot_contacts: Sequence[FootContact] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``compute_posture`` for T frames in one pass (the standing root, or foot contact).

    q_E_S (T, 15, 4) and present (T, 15) give q_E_B (T, 15, 4), positions (T, 15, 3) in m and
    the joint angles (T, 12) in degrees, columns in ANGLE_NAMES order; frame t equals
    ``compute_posture(body, calibration, q_E_S[t], present[t])``. ``calibration`` may also be
    one per frame (the frames of several suits), frame t then using ``calibration[t]``.
    ``foot_contacts``: one per frame (the same object for the frames of one suit, in time order)
    places the roots by foot contact, frame t as ``compute_posture(..., foot_contact=foot_contacts[t])``.
    """
    q_E_S = np.asarray(q_E_S, dtype=float)
    present = np.asarray(present, dtype=bool)
    if isinstance(calibration, Calibration):
        composition = calibration.composition
    else:
        composition = np.stack([each.composition for each in calibration])
    q_E_S = np.where(present[..., None], q_E_S, quaternion.IDENTITY)
    q_E_B = _segment_orientations(composition, q_E_S, present)
    q_E_B /= np.linalg.norm(q_E_B, axis=-1, keepdims=True)
    R_E_B = quaternion.to_matrix_unit(q_E_B)
    if foot_contacts is None:
        positions = forward_kinematics_matrices(body, R_E_B, body.reference_root)
    else:
        positions = forward_kinematics_matrices(body, R_E_B, np.zeros(3))
        points = contact_points(foot_points(body), R_E_B, positions)
        positions += np.array([contact.place(frame_points) for contact, frame_points in zip(foot_contacts, points.tolist())])[:, None, :]
    angles = _angles_from_matrices(R_E_B)
    return q_E_B, positions, np.stack([angles[name] for name in ANGLE_NAMES], axis=-1)
