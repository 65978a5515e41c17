"""The viewer without a browser: shapes, panel text, port handling, rendering from the bus."""

from __future__ import annotations

import os
import socket
import time
from collections import Counter

import numpy as np
import pytest
from conftest_browser import BODY, PosePublisher, two_sessions, wait_for_peer, wait_until, waving_pose

from margsuit.estimator import quaternion
from margsuit.server.transport import bus, messages
from margsuit.errors import UserError
from margsuit.skeleton.kinematics import forward_kinematics
from margsuit.skeleton.segments import INDEX, SEGMENTS
from margsuit.web import panel, shapes
from margsuit.web.viewer import SILENT_COLOR, Viewer

# ---------------------------------------------------------------- shapes


@pytest.mark.parametrize("length", [0.0, 0.05, 0.4])
def test_capsule_is_closed_with_outward_faces_at_its_radius(length):
    rng = np.random.default_rng(1)
    start = rng.normal(size=3)
    direction = rng.normal(size=3)
    end = start + length * direction / np.linalg.norm(direction)
    radius = 0.03
    vertices, faces = shapes.capsule_mesh(start, end, radius)
    # Closed: every edge is shared by exactly two faces, once in each direction.
    directed = Counter((int(a), int(b)) for face in faces for a, b in zip(face, np.roll(face, -1)))
    assert all(count == 1 for count in directed.values())
    assert all((b, a) in directed for a, b in directed)
    # Every vertex lies at the radius from the start-end segment.
    axis = end - start
    t = np.clip((vertices - start) @ axis / max(axis @ axis, 1e-12), 0.0, 1.0)
    distance = np.linalg.norm(vertices - (start + t[:, None] * axis), axis=1)
    np.testing.assert_allclose(distance, radius, atol=1e-6)
    # Normals point away from the axis.
    a, b, c = (vertices[faces[:, k]].astype(float) for k in range(3))
    centroid = (a + b + c) / 3
    t = np.clip((centroid - start) @ axis / max(axis @ axis, 1e-12), 0.0, 1.0)
    outward = centroid - (start + t[:, None] * axis)
    assert np.all(np.einsum("ij,ij->i", np.cross(b - a, c - a), outward) > 0)


def test_segment_ends_do_not_depend_on_the_posture():
    """Child joints seen from each segment's frame B are the body model's offsets, whatever the pose."""
    rng = np.random.default_rng(7)
    q_E_B = quaternion.normalize(rng.normal(size=(len(SEGMENTS), 4)))
    positions = forward_kinematics(BODY, q_E_B, np.array([0.3, -0.2, 0.9]))
    end_offsets = {name: BODY.ends[INDEX[name]] for name in SEGMENTS}
    ends = shapes.segment_ends(list(SEGMENTS), q_E_B, positions, end_offsets)
    np.testing.assert_allclose(ends["torso"], BODY.offsets[[INDEX["head"], INDEX["upper_arm_l"], INDEX["upper_arm_r"]]], atol=1e-9)
    np.testing.assert_allclose(ends["forearm_l"], BODY.offsets[[INDEX["hand_l"]]], atol=1e-9)
    np.testing.assert_allclose(ends["foot_r"], BODY.ends[[INDEX["foot_r"]]], atol=1e-12)
    # A pose without the hands makes the forearms end segments.
    partial = [name for name in SEGMENTS if not name.startswith("hand")]
    keep = [INDEX[name] for name in partial]
    ends = shapes.segment_ends(partial, q_E_B[keep], positions[keep], end_offsets)
    np.testing.assert_allclose(ends["forearm_l"], BODY.ends[[INDEX["forearm_l"]]])


def test_ends_changed_tolerance():
    old = np.array([[0.0, 0.0, -0.3]])
    assert shapes.ends_changed(None, old)
    assert not shapes.ends_changed(old, old + 0.005)
    assert shapes.ends_changed(old, old + 0.02)
    assert shapes.ends_changed(old, np.zeros((2, 3)))


# ---------------------------------------------------------------- panel text


def test_health_table_marks_silent_and_saturated_sensors():
    status = messages.Status(
        t_ns=0,
        seq=1,
        source="sim",
        sensors=[
            messages.SensorHealth("pelvis", 0, 100.0, 500, 0, last_seen_s=0.01),
            messages.SensorHealth("head", 2, 0.0, 10, 3, crc_errors=4, last_seen_s=2.5, silent=True),
            messages.SensorHealth("hand_l", 5, 99.0, 490, 1, saturated=7),
        ],
        events=["sensor 2 silent"],
    )
    text = panel.health_markdown(status, age_s=0.5)
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ") and "segment" not in line}
    assert panel.SILENT_MARK in rows["head"] and "| 2.50 |" in rows["head"] and "| 4 |" in rows["head"]
    assert panel.SATURATED_MARK in rows["hand_l"] and "(7)" in rows["hand_l"]
    assert panel.OK_MARK in rows["pelvis"] and panel.SILENT_MARK not in rows["pelvis"]
    assert "sensor 2 silent" in text
    assert "no status" in panel.health_markdown(None, 0.0)
    assert "STALE" not in text and "STALE" in panel.health_markdown(status, age_s=10.0)


def test_record_and_replay_lines_name_the_file():
    recording = messages.RecordState(t_ns=0, seq=1, recording=True, path="/tmp/a.mcap", messages=42)
    assert panel.record_markdown(recording) == "**REC** `a.mcap` in folder `/tmp`: 42 messages"
    # A relative path is said with the absolute folder it is written in.
    relative = messages.RecordState(t_ns=0, seq=1, recording=False, path="takes/b.mcap", messages=7)
    assert f"`b.mcap` in folder `{os.path.join(os.getcwd(), 'takes')}`" in panel.record_markdown(relative)
    failed = messages.RecordState(t_ns=0, seq=2, recording=False, path="/nope/x.mcap", error="cannot write")
    assert "cannot write" in panel.record_markdown(failed)
    replay = messages.ReplayState(0, 1, "x.mcap", position_s=3.25, duration_s=10.0, playing=False, speed=0.0, loop=True)
    line = panel.replay_markdown(replay)
    assert "3.2 / 10.0" in line and "paused" in line and "as fast as possible" in line and "looping" in line


# ---------------------------------------------------------------- the viewer on a real bus


def test_a_busy_port_is_refused_with_a_clear_error():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with two_sessions() as (session, _):
            with pytest.raises(UserError, match=f"port {port} is in use"):
                Viewer(session, ["suit0"], port=port).start()


def test_no_suits_is_a_user_error():
    with two_sessions() as (session, _):
        with pytest.raises(UserError, match="at least one suit"):
            Viewer(session, [], port=0)


def test_renders_the_newest_pose_at_most_at_60_hz():
    with two_sessions() as (viewer_session, test_session):
        with Viewer(viewer_session, ["suit0", "suit1"], port=0) as viewer:
            assert viewer.url.startswith("http://127.0.0.1:") and viewer.port > 0
            wait_for_peer(viewer_session, test_session, bus.pose_key("suit0"))
            with PosePublisher(test_session, ["suit0"], rate_hz=200.0) as publisher:
                wait_until(lambda: viewer.renders > 0, what="a first render")
                renders_before, sent_before, start = viewer.renders, publisher.sent, time.monotonic()
                time.sleep(1.0)
                elapsed = time.monotonic() - start
                renders, sent = viewer.renders - renders_before, publisher.sent - sent_before
            assert sent > 100, "the publisher should outpace the renderer"
            assert 10 < renders <= 60 * elapsed + 2
            last = publisher.last
            hand = last.segments.index("hand_l")
            node = viewer.segment_node("suit0", "hand_l")
            wait_until(lambda: np.allclose(node.position, last.positions[hand], atol=1e-6), 2.0, "the newest pose drawn")
            np.testing.assert_allclose(node.wxyz, last.q[hand], atol=1e-6)
            assert viewer.segment_shape("suit0", "hand_l") is not None
            # suit1 got no pose: its segments stay hidden.
            assert not viewer.segment_node("suit1", "hand_l").visible
            assert viewer.segment_node("suit0", "hand_l").visible
            assert viewer.render_errors == 0


def test_a_partial_suit_hides_the_missing_segments_and_marks_silent_ones():
    worn = ("pelvis", "torso", "head", "thigh_l", "shank_l")
    with two_sessions() as (viewer_session, test_session):
        with Viewer(viewer_session, ["suit0"], port=0) as viewer:
            wait_for_peer(viewer_session, test_session, bus.status_key("suit0"))
            status = messages.Status(
                t_ns=time.time_ns(),
                seq=1,
                source="sim",
                sensors=[messages.SensorHealth("shank_l", 4, 0.0, 10, 0, last_seen_s=3.0, silent=True)],
            )
            test_session.put(bus.status_key("suit0"), messages.encode(status))
            test_session.put(bus.pose_key("suit0"), messages.encode(waving_pose(0.0, 1, worn)))
            wait_until(lambda: viewer.segment_node("suit0", "shank_l").visible, what="the pose drawn")
            assert not viewer.segment_node("suit0", "hand_l").visible
            assert viewer.segment_node("suit0", "head").visible
            wait_until(lambda: tuple(viewer.segment_shape("suit0", "shank_l").color) == SILENT_COLOR, 3.0, "silent colour")
            assert tuple(viewer.segment_shape("suit0", "thigh_l").color) != SILENT_COLOR


def test_plots_follow_the_chosen_sensor_and_show_the_error_against_truth():
    with two_sessions() as (viewer_session, test_session):
        with Viewer(viewer_session, ["suit0"], port=0) as viewer:
            wait_for_peer(viewer_session, test_session, bus.truth_key("suit0", "pelvis"))
            error_deg = 12.0
            for seq in range(20):
                t_ns = seq * 10_000_000
                test_session.put(
                    bus.imu_key("suit0", "pelvis"),
                    messages.encode(messages.ImuSample(t_ns, seq, (0.1 * seq, 0.0, 0.0), (0.0, 0.0, 9.81), (0.0, 20.0, -40.0))),
                )
                true_q = quaternion.from_axis_angle(np.array([0.0, 0.0, 1.0]), np.array(0.01 * seq))
                off = quaternion.multiply(true_q, quaternion.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(error_deg)))
                test_session.put(bus.truth_key("suit0", "pelvis"), messages.encode(messages.Truth(t_ns, seq, tuple(true_q.tolist()))))
                test_session.put(
                    bus.orientation_key("suit0", "pelvis"),
                    messages.encode(messages.Orientation(t_ns, seq, tuple(off.tolist()), (0.0, 0.0, 0.0), 0.5 / (seq + 1))),
                )
                # Another sensor's samples must not reach the plots.
                test_session.put(
                    bus.imu_key("suit0", "head"),
                    messages.encode(messages.ImuSample(t_ns, seq, (9.0, 9.0, 9.0), (9.0, 9.0, 9.0))),
                )
            plots = viewer.plots.handles
            wait_until(lambda: len(plots["error"].data[0]) == 20 and len(plots["gyr"].data[0]) == 20, 3.0, "20 plotted samples")
            time_s, gyro_x = plots["gyr"].data[0], plots["gyr"].data[1]
            np.testing.assert_allclose(time_s, np.arange(20) * 0.01, atol=1e-9)
            np.testing.assert_allclose(gyro_x, 0.1 * np.arange(20), atol=1e-9)
            np.testing.assert_allclose(plots["error"].data[1], error_deg, atol=1e-6)
            # The trace (0.025 .. 0.5) is drawn in thousandths, said in the title: uPlot's ticks keep 3 decimals.
            np.testing.assert_allclose(plots["cov"].data[1] * 1e-3, 0.5 / (np.arange(20) + 1))
            assert plots["cov"].title == "Covariance trace (×10⁻³)"
            assert plots["error"].visible
