"""Where the late elbow hyperextension of the full-body recording comes from (not a test; run by hand).

    .venv/bin/python tests/data/fullbody_elbow_diagnosis.py /work/shared/data/fullbody/qmt_full_body_example.npz

Prints, per 5 s window from 90 s, the lowest elbow flexion (deg) with the hinge calibration of
41-44 s from (1) the shipped orientations (what fullbody_excerpt.npz holds), (2) margsuit's own
6-axis filter on the raw gyr/acc, (3) the gyroscopes alone, integrated from the shipped
orientation at the still stand of 86-88 s with the bias of that stand (no accelerometer, no
heading reference: heading drift cannot enter). The gyroscopes are turned into the shipped
quaternions' frames first (those are segment-aligned frames, not the gyroscopes' own axes).
Then the elbow's flexion and pronation axes found from the first and from the second half.
"""

from __future__ import annotations

import sys

import numpy as np

from margsuit.estimator import make_bank
from margsuit.estimator import quaternion as Q
from margsuit.skeleton.calibration import calibrate_hinges
from margsuit.skeleton.posture import joint_angles, segment_orientations

with np.load(sys.argv[1]) as data:
    excerpt = np.load(__file__.replace("fullbody_elbow_diagnosis.py", "fullbody_excerpt.npz"))
    names = [str(name) for name in excerpt["source_segments"]]
    t = data["t"]
    quat = np.stack([data[f"{name}.quat"] for name in names], axis=1)
    gyr = np.stack([data[f"{name}.gyr"] for name in names], axis=1)
    acc = np.stack([data[f"{name}.acc"] for name in names], axis=1)
dt = float(np.median(np.diff(t)))
standing = (t >= 41.0) & (t < 44.0)

# (2) margsuit's filter, 6-axis
bank = make_bank("marins", 15)
own = np.empty_like(quat)
for row in range(t.shape[0]):
    own[row], _, _ = bank.update(np.arange(15), gyr[row], acc[row], None, np.full(15, dt), np.zeros(15, bool))

# (3) gyroscopes alone from the still stand at 86-88 s, in the shipped quaternions' frames
step = Q.to_rotation_vector(Q.multiply(Q.conjugate(quat[:-1]), quat[1:])) / dt
mean_rate = 0.5 * (gyr[1:] + gyr[:-1])
moving = t[1:] > 44.0
frames = []
for k in range(15):
    u, _, vt = np.linalg.svd(step[moving, k].T @ mean_rate[moving, k])
    if np.linalg.det(u @ vt) < 0:
        u[:, -1] *= -1
    frames.append(u @ vt)
rate = np.einsum("kij,nkj->nki", np.array(frames), gyr)
still = (t >= 86.0) & (t < 88.2)
bias, start = rate[still].mean(axis=0), np.flatnonzero(still)[-1]
gyro_only = quat.copy()
for row in range(start + 1, t.shape[0]):
    turn = Q.from_rotation_vector((0.5 * (rate[row] + rate[row - 1]) - bias) * dt)
    gyro_only[row] = Q.normalize(Q.multiply(gyro_only[row - 1], turn))

for label, q in (("shipped", quat), ("margsuit 6-axis", own), ("gyroscopes only", gyro_only)):
    calibration = calibrate_hinges(quat[standing] if label == "gyroscopes only" else q[standing], quat if label == "gyroscopes only" else q,
                                   gyr_npose=gyr[standing])
    angles = joint_angles(segment_orientations(calibration, q, np.ones(15, dtype=bool)))
    for name in ("knee_l_flexion", "elbow_l_flexion", "elbow_r_flexion"):
        lows = [angles[name][(t >= lo) & (t < lo + 5)].min() for lo in range(90, 140, 5)]
        print(f"{label:16s} {name:16s} " + " ".join(f"{value:5.0f}" for value in lows))

# The elbow's two axes from the motion (flexion j1 fixed in the upper arm sensor, pronation j2 in
# the forearm sensor, j1 . R(q_rel) j2 = 0 for a 2-DoF joint), from the first and the second half:
# if the sensors kept their places on the bones the two halves would agree.
from margsuit.skeleton.calibration import still_mean  # noqa: E402
from margsuit.skeleton.segments import INDEX  # noqa: E402

mean, _ = still_mean(quat[standing], gyr[standing], "npose")
calibration = calibrate_hinges(quat[standing], quat, gyr_npose=gyr[standing])
for side in ("l", "r"):
    upper, fore = INDEX[f"upper_arm_{side}"], INDEX[f"forearm_{side}"]
    R = Q.to_matrix(Q.multiply(Q.conjugate(quat[:, upper]), quat[:, fore]))
    found = []
    for use in ((t >= 44.0) & (t < 90.0), t >= 90.0):
        j1 = Q.rotate(calibration.q_S_B[upper], np.array([0.0, -1.0, 0.0]))
        j2 = Q.rotate(Q.conjugate(mean[fore]), np.array([0.0, 0.0, 1.0]))
        for _ in range(100):  # alternating least squares: each axis is the smallest eigenvector
            v = np.einsum("nij,j->ni", R[use], j2)
            j1 = np.linalg.eigh(v.T @ v)[1][:, 0] * np.sign(np.linalg.eigh(v.T @ v)[1][:, 0] @ j1)
            u = np.einsum("nji,j->ni", R[use], j1)
            j2 = np.linalg.eigh(u.T @ u)[1][:, 0] * np.sign(np.linalg.eigh(u.T @ u)[1][:, 0] @ j2)
        found.append((j1, j2))
    (a1, a2), (b1, b2) = found
    print(f"elbow_{side}: axes of 44-90 s vs 90-140 s differ by {np.degrees(np.arccos(np.clip(a1 @ b1, -1, 1))):.0f} deg "
          f"(flexion) and {np.degrees(np.arccos(np.clip(a2 @ b2, -1, 1))):.0f} deg (pronation)")
