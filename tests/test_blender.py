"""An exported BVH imported into real Blender (bpy, Blender as a Python module): its bones stand
where the recorded poses put the joints."""

from __future__ import annotations

import json
import subprocess
import sys

import msgspec
import numpy as np
import pytest

from margsuit.server.recording.mcap_io import open_recording
from margsuit.server.transport import messages

# Blender's importer, by default, takes BVH's -Z as forward and Y as up; it keeps what it reads in
# Blender's frame (x right, y forward, z up). The export writes BVH (X, Y, Z) = (y, z, x) of the
# earth frame, so a point p_E lands at (p_y, -p_x, p_z) in Blender.
E_TO_BLENDER = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])

BLENDER_SCRIPT = """
import json, sys
import bpy
path, frames = sys.argv[1], json.loads(sys.argv[2])
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_anim.bvh(filepath=path, update_scene_fps=True, update_scene_duration=True)
armature = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
scene = bpy.context.scene
heads = {}
for frame in frames:
    scene.frame_set(scene.frame_start + frame)
    heads[frame] = {b.name: list(armature.matrix_world @ b.head) for b in armature.pose.bones}
print(json.dumps({"fps": scene.render.fps / scene.render.fps_base, "frames": scene.frame_end - scene.frame_start + 1, "heads": heads}))
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    folder = tmp_path_factory.mktemp("blender")
    recording = folder / "walk.mcap"
    run = [sys.executable, "-m", "margsuit"]
    done = subprocess.run([*run, "run", "--headless", "--duration", "6", "--record", str(recording)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    done = subprocess.run([*run, "export", str(recording), "--format", "bvh", "-o", str(folder / "walk.bvh")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return recording, folder / "walk.bvh"


def recorded_poses(path) -> list[messages.Pose]:
    decode = msgspec.json.Decoder(messages.Pose).decode
    with open_recording(str(path)) as recording:
        return [decode(m.data) for m in recording.messages(topics=lambda topic: topic == "margsuit/suit0/pose")]


def test_blender_imports_the_bvh_and_its_bones_stand_on_the_recorded_joints(exported):
    recording, bvh = exported
    poses = recorded_poses(recording)
    assert len(poses) > 300
    from margsuit.skeleton.bvh import read_bvh

    _, motion = read_bvh(bvh)
    first_ns = min(pose.t_ns for pose in poses)  # the session's first sample is no later than its first pose
    with open_recording(str(recording)) as handle:
        from margsuit.server.recording.export import session_start_ns

        start_ns = session_start_ns(handle)
    grid_ns = start_ns + np.round(motion.times_s * 1e9).astype(np.int64)
    by_time = {pose.t_ns: pose for pose in poses}
    # frames of the even BVH grid that fall on a recorded pose (not interpolated): early, middle, late
    on_pose = [k for k, t in enumerate(grid_ns) if int(t) in by_time or int(t) + 1 in by_time or int(t) - 1 in by_time]
    assert len(on_pose) > 100 and first_ns >= start_ns
    frames = [on_pose[len(on_pose) // 10], on_pose[len(on_pose) // 2], on_pose[-1]]
    script = subprocess.run([sys.executable, "-c", BLENDER_SCRIPT, str(bvh), json.dumps(frames)], capture_output=True, text=True, timeout=300)
    assert script.returncode == 0, script.stderr[-2000:]
    result = json.loads(script.stdout.strip().splitlines()[-1])
    assert result["frames"] >= motion.values.shape[0]  # the importer may end the scene one frame later
    assert result["fps"] == pytest.approx(1.0 / motion.frame_time_s, rel=1e-3)
    moved = []
    for frame in frames:
        t = int(grid_ns[frame])
        pose = by_time.get(t) or by_time.get(t + 1) or by_time.get(t - 1)
        heads = result["heads"][str(frame)]
        assert set(heads) == set(pose.segments)
        for name, position in zip(pose.segments, pose.positions):
            expected = E_TO_BLENDER @ np.asarray(position)
            np.testing.assert_allclose(heads[name], expected, atol=2e-3, err_msg=f"{name} at frame {frame}")
        moved.append(np.asarray(heads["hand_l"]))
    # the avatar moves between those frames, so the comparison is not of one still pose
    assert max(np.linalg.norm(a - b) for a in moved for b in moved) > 0.05
