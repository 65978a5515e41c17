"""Sensor-to-segment calibration: q_S_B per segment from still poses, and the heading offset.

Per segment i the avatar orientation is q_A_B = heading[i] * q_E_S[i] * q_S_B[i], where
heading[i] (a rotation about z, "q_A_E") turns the sensor's earth frame into the avatar's
earth frame (the E that Posture reports: the wearer faces +x after a heading reset).

One pose (N-pose or T-pose, held still): q_E_B is known up to the wearer's heading h,
q_E_B = Rz(h) * q_ref_B, so q_S_B = conj(q_E_S) * Rz(h) * q_ref_B.

Two poses (N-pose, then T-pose or a forward bend): a segment that turns between the poses
about a known body axis a_B shows that axis in the sensor frame, a_S = axis of
conj(q_E_S1) * q_E_S2 = rotate(q_S_B, a_B); with the vertical up_S = rotate(conj(q_E_S1), z)
= rotate(q_S_B, z) of the N-pose the two vector pairs fix q_S_B (TRIAD) without any heading,
also for 6-axis sensors whose earth frames differ in heading.

Hinges (N-pose, then any motion bending knees and elbows): the flexion axis of each hinge is
the principal direction of the relative turns between the two sensors (calibrate_hinges).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from margsuit.estimator import quaternion
from margsuit.errors import UserError
from margsuit.skeleton.segments import INDEX, SEGMENTS
from margsuit.skeleton.tomlfile import read_toml, write_lines

POSES: tuple[str, ...] = ("npose", "tpose")
SECOND_POSES: tuple[str, ...] = ("tpose", "forward_bend")
# What ``run --calibrate`` and the viewer's calibrate command accept: one pose, or the N-pose then a second pose.
FLOWS: tuple[str, ...] = (*POSES, *(f"npose+{second}" for second in SECOND_POSES))

STILL_ANGLE = math.radians(5.0)  # rad, largest orientation spread accepted in a still pose
STILL_RATE = 0.2  # rad/s, largest mean angular rate accepted in a still pose (a short twitch passes)
TURN_ANGLE = math.radians(30.0)  # rad, a segment must turn this much between two poses to use its axis

COUNT = len(SEGMENTS)
_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])

# Body axis about which each segment turns from the N-pose into the second pose (positive angle).
TURN_AXES: dict[str, dict[str, np.ndarray]] = {
    "tpose": {
        **{name: _X for name in ("upper_arm_l", "forearm_l", "hand_l")},
        **{name: -_X for name in ("upper_arm_r", "forearm_r", "hand_r")},
    },
    "forward_bend": {name: _Y for name in ("pelvis", "torso", "head")},
}


class CalibrationError(UserError):
    """A calibration that cannot be trusted (the wearer moved, no data, a bad file)."""


def parse_flow(flow: str) -> tuple[str, str | None]:
    """'npose' -> ('npose', None), 'npose+tpose' -> ('npose', 'tpose'); CalibrationError names the choices."""
    if flow not in FLOWS:
        raise CalibrationError(f"unknown calibration {flow!r}; use one of {', '.join(FLOWS)}")
    first, _, second = flow.partition("+")
    return first, second or None


def reference_pose(pose: str) -> np.ndarray:
    """q_E_B (15, 4) of a named pose for a wearer facing +x: N-pose is identity, T-pose lifts the arms 90 deg."""
    if pose not in POSES:
        raise CalibrationError(f"unknown calibration pose {pose!r}; use one of {', '.join(POSES)}")
    q_E_B = np.tile(quaternion.IDENTITY, (COUNT, 1))
    if pose == "tpose":
        for name, axis in TURN_AXES["tpose"].items():
            q_E_B[INDEX[name]] = quaternion.from_axis_angle(axis, math.pi / 2)
    return q_E_B


def yaw(q: np.ndarray) -> np.ndarray:
    """Heading (rad, in (-pi, pi]) of q: the angle of its twist about z (swing-twist decomposition)."""
    q = quaternion.positive_w(q)
    return 2.0 * np.arctan2(q[..., 3], q[..., 0])


def about_z(angle: np.ndarray) -> np.ndarray:
    """Rotation about +z by ``angle`` (rad), shape (..., 4)."""
    half = 0.5 * np.asarray(angle, dtype=float)
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


@dataclass(frozen=True, eq=False)
class Calibration:
    """q_S_B (15, 4) per segment, the heading offset q_A_E (15, 4), and which segments were calibrated."""

    q_S_B: np.ndarray
    heading: np.ndarray
    calibrated: np.ndarray  # (15,) bool
    method: str = "identity"

    @cached_property
    def composition(self) -> np.ndarray:
        """M (15, 4, 4) with M[i] q = heading[i] * q * q_S_B[i]: the whole alignment as one product."""
        return quaternion.left_matrix(self.heading) @ quaternion.right_matrix(self.q_S_B)

    @classmethod
    def identity(cls) -> "Calibration":
        """No alignment: every sensor is taken as its segment frame."""
        identity = np.tile(quaternion.IDENTITY, (COUNT, 1))
        return cls(identity, identity.copy(), np.zeros(COUNT, dtype=bool), "identity")

    def with_heading_reset(
        self, q_E_S: np.ndarray, per_segment: bool = False, present: np.ndarray | None = None
    ) -> "Calibration":
        """Turn the avatar about z so it faces +x now; ``per_segment`` also aligns every sensor's heading.

        The whole reset takes the pelvis (else the torso) as the facing direction. With
        ``per_segment`` the wearer must stand upright facing one way (N-pose): each segment's own
        heading is zeroed, which also removes heading drift between 6-axis sensors.
        ``present`` (15,) marks the sensors to trust (default: those with finite q_E_S).
        """
        q_E_S = np.asarray(q_E_S, dtype=float).reshape(COUNT, 4)
        finite = np.all(np.isfinite(q_E_S), axis=-1)
        present = finite if present is None else np.asarray(present, dtype=bool) & finite
        q_E_S = np.where(present[:, None], q_E_S, quaternion.IDENTITY)
        q_A_B = quaternion.multiply(self.heading, quaternion.multiply(q_E_S, self.q_S_B))
        if per_segment:
            turn = np.where(present, -yaw(q_A_B), 0.0)
        else:
            reference = next((INDEX[name] for name in ("pelvis", "torso") if present[INDEX[name]]), None)
            if reference is None:
                raise CalibrationError("heading reset needs the pelvis or torso sensor, and neither is present")
            turn = np.full(COUNT, -yaw(q_A_B[reference]))
        heading = quaternion.normalize(quaternion.multiply(about_z(turn), self.heading))
        return Calibration(self.q_S_B, heading, self.calibrated, self.method)

    def to_dict(self) -> dict:
        """JSON-able form (for MCAP metadata and files)."""
        return {
            "format": "margsuit.calibration",
            "version": 1,
            "method": self.method,
            "segments": {
                name: {
                    "q_S_B": [float(value) for value in self.q_S_B[index]],
                    "heading": [float(value) for value in self.heading[index]],
                    "calibrated": bool(self.calibrated[index]),
                }
                for index, name in enumerate(SEGMENTS)
            },
        }

    @classmethod
    def from_dict(cls, document: dict) -> "Calibration":
        """Inverse of to_dict; a segment left out keeps the identity."""
        if not isinstance(document, dict) or document.get("format") != "margsuit.calibration":
            raise CalibrationError("not a margsuit calibration (format key missing)")
        if document.get("version") != 1:
            raise CalibrationError(f"unsupported calibration version {document.get('version')!r}")
        segments = document.get("segments", {})
        unknown = set(segments) - set(SEGMENTS)
        if unknown:
            raise CalibrationError(f"calibration names unknown segments: {', '.join(sorted(unknown))}")
        calibration = cls.identity()
        q_S_B, heading, calibrated = calibration.q_S_B, calibration.heading, calibration.calibrated
        for name, entry in segments.items():
            index = INDEX[name]
            q_S_B[index] = _unit_quaternion(name, "q_S_B", entry.get("q_S_B", quaternion.IDENTITY))
            heading[index] = _unit_quaternion(name, "heading", entry.get("heading", quaternion.IDENTITY))
            calibrated[index] = bool(entry.get("calibrated", True))
        return cls(q_S_B, heading, calibrated, str(document.get("method", "file")))

    def to_toml(self, path: str | Path) -> None:
        """Write the calibration as TOML (one table per segment)."""
        document = self.to_dict()
        lines = [
            "# margsuit calibration: quaternions scalar first [w, x, y, z]",
            f'format = "{document["format"]}"',
            f"version = {document['version']}",
            f'method = "{document["method"]}"',
        ]
        for name, entry in document["segments"].items():
            lines += [
                "",
                f"[segments.{name}]",
                f"q_S_B = [{', '.join(repr(value) for value in entry['q_S_B'])}]",
                f"heading = [{', '.join(repr(value) for value in entry['heading'])}]",
                f"calibrated = {'true' if entry['calibrated'] else 'false'}",
            ]
        write_lines(path, lines, "calibration", CalibrationError)

    @classmethod
    def from_toml(cls, path: str | Path) -> "Calibration":
        """Read a calibration written by to_toml."""
        return cls.from_dict(read_toml(path, "calibration", CalibrationError))


def _unit_quaternion(name: str, key: str, value: object) -> np.ndarray:
    try:
        q = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        q = np.array([])
    if q.shape != (4,) or not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 1e-3:
        raise CalibrationError(f"calibration of {name}: {key} must be a unit quaternion [w, x, y, z], got {value!r}")
    return quaternion.normalize(q)


def calibrate(
    q_E_S: np.ndarray,
    pose: str = "npose",
    gyr: np.ndarray | None = None,
    heading_rad: float = 0.0,
) -> Calibration:
    """Calibrate from one still pose: q_E_S (T, 15, 4) held in ``pose``, the wearer facing ``heading_rad``.

    ``heading_rad`` is the wearer's facing direction in E (rad, from +x toward +y); the avatar
    is turned so the wearer faces +x. One pose cannot see that heading: an error in it turns
    every q_S_B about the segment's vertical axis (flexion then reads partly as abduction), which
    a heading reset does not repair; calibrate_two_pose and calibrate_hinges need no heading.
    Segments whose samples are all NaN stay uncalibrated.
    """
    mean, present = still_mean(q_E_S, gyr, pose)
    q_E_B = quaternion.multiply(about_z(heading_rad), reference_pose(pose))
    q_S_B = np.where(present[:, None], quaternion.multiply(quaternion.conjugate(mean), q_E_B), quaternion.IDENTITY)
    heading = np.tile(about_z(-heading_rad), (COUNT, 1))
    return Calibration(quaternion.positive_w(q_S_B), heading, present, pose)


def calibrate_two_pose(
    q_E_S_npose: np.ndarray,
    q_E_S_second: np.ndarray,
    second: str = "tpose",
    gyr_npose: np.ndarray | None = None,
    gyr_second: np.ndarray | None = None,
) -> Calibration:
    """Calibrate from an N-pose then a second still pose (T-pose or forward bend), each (T, 15, 4).

    Segments that turn into the second pose get q_S_B from two vector pairs and need no
    heading; the others take the wearer's heading found from the turning ones (a common
    earth frame, as with 9-axis sensors). The avatar faces +x.
    """
    if second not in SECOND_POSES:
        raise CalibrationError(f"unknown second calibration pose {second!r}; use one of {', '.join(SECOND_POSES)}")
    first_mean, first_present = still_mean(q_E_S_npose, gyr_npose, "npose")
    second_mean, second_present = still_mean(q_E_S_second, gyr_second, second)
    present = first_present & second_present
    turn = quaternion.multiply(quaternion.conjugate(first_mean), second_mean)  # q_S1_S2
    turn_vector = quaternion.to_rotation_vector(np.where(present[:, None], turn, quaternion.IDENTITY))
    turn_angle = np.linalg.norm(turn_vector, axis=-1)
    up_S = quaternion.rotate(quaternion.conjugate(np.where(first_present[:, None], first_mean, quaternion.IDENTITY)), _Z)

    q_S_B = np.tile(quaternion.IDENTITY, (COUNT, 1))
    resolved = np.zeros(COUNT, dtype=bool)
    for name, axis_B in TURN_AXES[second].items():
        index = INDEX[name]
        if not present[index]:
            continue
        if turn_angle[index] < TURN_ANGLE:
            raise CalibrationError(
                f"calibration refused: {name} turned only {math.degrees(turn_angle[index]):.0f} deg between the "
                f"npose and the {second} (at least {math.degrees(TURN_ANGLE):.0f} deg needed); hold the {second} clearly"
            )
        axis_S = turn_vector[index] / turn_angle[index]
        q_S_B[index] = _triad(up_S[index], axis_S, _Z, axis_B)
        resolved[index] = True
    if not np.any(resolved):
        raise CalibrationError(f"calibration refused: none of the segments that turn in the {second} is present")

    return _finish(first_mean, first_present, q_S_B, resolved, f"npose+{second}")


# Hinge joints: (proximal, distal, body axis of a positive flexion turn of the distal segment).
HINGES: tuple[tuple[str, str, np.ndarray], ...] = (
    ("thigh_l", "shank_l", _Y),
    ("thigh_r", "shank_r", _Y),
    ("upper_arm_l", "forearm_l", -_Y),
    ("upper_arm_r", "forearm_r", -_Y),
)
HINGE_RANGE = math.radians(10.0)  # rad, rms turn about the hinge axis needed to trust it


def calibrate_hinges(
    q_E_S_npose: np.ndarray,
    q_E_S_motion: np.ndarray,
    gyr_npose: np.ndarray | None = None,
    every_joint: bool = True,
) -> Calibration:
    """Calibrate from a still N-pose and any motion that bends knees and elbows (walking, sitting).

    A hinge turns the distal segment about one body axis a_B; relative to the N-pose, the
    relative orientation r(t) = conj(q_rel(N)) * q_rel(t), q_rel = conj(q_E_S_proximal) * q_E_S_distal,
    equals q_S2_B2 * rot(a_B, theta(t)) * conj(q_S2_B2): its rotation vectors lie on the axis
    rotate(q_S2_B2, a_B), found as their principal direction across the distal segment's long
    axis (turns about that axis, like forearm pronation, are dropped), signed so that the joint flexes
    farther than it hyperextends; in the proximal sensor the axis is rotate(q_rel(N), axis_S2).
    With the N-pose vertical this fixes q_S_B of thighs, shanks, upper arms and forearms (TRIAD);
    the other segments take the wearer's heading shown by those (a common earth frame).
    With ``every_joint`` False a joint that did not bend keeps the one-pose alignment with that
    heading instead of refusing the calibration (walking bends the knees, not always the elbows).
    """
    first_mean, present = still_mean(q_E_S_npose, gyr_npose, "npose")
    motion = np.asarray(q_E_S_motion, dtype=float)
    if motion.ndim != 3 or motion.shape[1:] != (COUNT, 4) or motion.shape[0] < 10:
        raise CalibrationError(f"hinge calibration needs motion q_E_S shaped (samples >= 10, {COUNT}, 4), got {motion.shape}")
    up_S = quaternion.rotate(quaternion.conjugate(first_mean), _Z)
    q_S_B = np.tile(quaternion.IDENTITY, (COUNT, 1))
    resolved = np.zeros(COUNT, dtype=bool)
    for proximal_name, distal_name, axis_B in HINGES:
        proximal, distal = INDEX[proximal_name], INDEX[distal_name]
        if not (present[proximal] and present[distal]):
            continue
        relative_npose = quaternion.multiply(quaternion.conjugate(first_mean[proximal]), first_mean[distal])
        relative = quaternion.multiply(quaternion.conjugate(motion[:, proximal]), motion[:, distal])
        relative = relative[np.all(np.isfinite(relative), axis=-1)]
        turn = quaternion.to_rotation_vector(quaternion.multiply(quaternion.conjugate(relative_npose), relative))
        if turn.shape[0] < 10:
            continue
        # The hinge axis is across the segment: drop turns about its long axis (forearm pronation).
        long_axis = up_S[distal]
        turn = turn - np.outer(turn @ long_axis, long_axis)
        _, singular, directions = np.linalg.svd(turn, full_matrices=False)
        spread = singular / math.sqrt(turn.shape[0])  # rad, rms along each principal direction
        if spread[0] < HINGE_RANGE:
            if not every_joint:
                continue
            raise CalibrationError(
                f"calibration refused: the joint between {proximal_name} and {distal_name} bent only "
                f"{math.degrees(spread[0]):.0f} deg rms in the motion (at least {math.degrees(HINGE_RANGE):.0f} "
                "needed); walk or bend knees and elbows"
            )
        axis_distal = directions[0]
        low, high = np.percentile(turn @ axis_distal, [2.0, 98.0])
        if -low > high:
            axis_distal = -axis_distal  # a joint flexes farther than it hyperextends
        axis_proximal = quaternion.rotate(relative_npose, axis_distal)
        q_S_B[distal] = _triad(up_S[distal], axis_distal, _Z, axis_B)
        q_S_B[proximal] = _triad(up_S[proximal], axis_proximal, _Z, axis_B)
        resolved[[proximal, distal]] = True
    if not np.any(resolved):
        raise CalibrationError(
            "calibration refused: no thigh and shank or upper arm and forearm pair is present"
            + ("" if every_joint else " and bent")
        )
    return _finish(first_mean, present, q_S_B, resolved, "npose+hinges")


def _finish(first_mean: np.ndarray, present: np.ndarray, q_S_B: np.ndarray, resolved: np.ndarray, method: str) -> Calibration:
    """Headings from the resolved segments in the N-pose; the rest take the wearer's heading."""
    # Each resolved segment shows its earth frame's heading in the N-pose: q_E_B1 = Rz(h).
    headings = yaw(quaternion.multiply(first_mean[resolved], q_S_B[resolved]))
    wearer = math.atan2(np.mean(np.sin(headings)), np.mean(np.cos(headings)))
    heading = np.tile(about_z(-wearer), (COUNT, 1))
    heading[resolved] = about_z(-headings)
    others = present & ~resolved
    q_S_B = q_S_B.copy()
    q_S_B[others] = quaternion.multiply(quaternion.conjugate(first_mean[others]), about_z(wearer))
    return Calibration(quaternion.positive_w(q_S_B), heading, present, method)


def _triad(primary_S: np.ndarray, secondary_S: np.ndarray, primary_B: np.ndarray, secondary_B: np.ndarray) -> np.ndarray:
    """q_S_B with rotate(q_S_B, primary_B) = primary_S exactly and the secondary pair as close as possible."""

    def frame(first: np.ndarray, second: np.ndarray) -> np.ndarray:
        first = first / np.linalg.norm(first)
        cross = np.cross(first, second)
        cross = cross / np.linalg.norm(cross)
        return np.stack([first, cross, np.cross(first, cross)], axis=-1)

    R_S_B = frame(primary_S, secondary_S) @ frame(primary_B, secondary_B).T
    return quaternion.from_matrix(R_S_B)


def still_mean(q_E_S: np.ndarray, gyr: np.ndarray | None, pose: str) -> tuple[np.ndarray, np.ndarray]:
    """Mean orientation (15, 4) of a still pose and which segments have data; refuses motion."""
    q_E_S = np.asarray(q_E_S, dtype=float)
    if q_E_S.ndim != 3 or q_E_S.shape[1:] != (COUNT, 4):
        raise CalibrationError(f"calibration needs q_E_S shaped (samples, {COUNT}, 4), got {q_E_S.shape}")
    if q_E_S.shape[0] < 2:
        raise CalibrationError(f"calibration needs at least 2 samples of the {pose}, got {q_E_S.shape[0]}")
    finite = np.all(np.isfinite(q_E_S), axis=-1)  # (T, 15)
    present = np.mean(finite, axis=0) > 0.5
    if not np.any(present):
        raise CalibrationError(f"calibration refused: no sensor sent data during the {pose}")
    samples = np.where(finite[..., None], q_E_S, 0.0)
    # Align signs with the first valid sample of each sensor, then average and normalise.
    first = samples[np.argmax(finite, axis=0), np.arange(COUNT)]
    sign = np.where(np.sum(samples * first, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    total = np.sum(sign * samples, axis=0)
    mean = np.where(present[:, None], total, quaternion.IDENTITY)
    mean = quaternion.normalize(mean)

    spread = np.where(finite, quaternion.angle_between(np.where(finite[..., None], q_E_S, mean), mean), 0.0)
    spread = np.max(spread, axis=0)
    moving = present & (spread > STILL_ANGLE)
    rate = np.zeros(COUNT)
    if gyr is not None:
        gyr = np.asarray(gyr, dtype=float)
        if gyr.shape != q_E_S.shape[:2] + (3,):
            raise CalibrationError(f"calibration gyr must be shaped {q_E_S.shape[:2] + (3,)}, got {gyr.shape}")
        speed = np.linalg.norm(gyr, axis=-1)
        speed = np.where(np.isfinite(speed), speed, 0.0)
        rate = np.mean(speed, axis=0)
        moving |= present & (rate > STILL_RATE)
    if np.any(moving):
        # Without gyroscope samples only the turn is known: no rate is claimed.
        names = ", ".join(
            f"{SEGMENTS[index]} ({math.degrees(spread[index]):.0f} deg"
            + (f", {math.degrees(rate[index]):.0f} deg/s)" if gyr is not None else ")")
            for index in np.flatnonzero(moving)
        )
        limits = f"under {math.degrees(STILL_ANGLE):.0f} deg" + (f" and {math.degrees(STILL_RATE):.0f} deg/s" if gyr is not None else "")
        raise CalibrationError(
            f"calibration refused: the wearer was moving during the {pose}: {names}; "
            f"hold the {pose} still ({limits}) and try again"
        )
    return mean, present
