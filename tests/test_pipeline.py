"""``margsuit run`` end to end with real processes, a real Zenoh bus and a real MCAP file."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from collections import Counter, defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader

from margsuit.errors import UserError
from margsuit.estimator import quaternion
from margsuit.server.transport import bus, messages
from margsuit.server.transport.messages import Orientation, Status
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.calibration import Calibration
from margsuit.skeleton.posture import contact_points, foot_points
from margsuit.skeleton.segments import SEGMENTS

from conftest import margsuit_command, start_margsuit

pytestmark = pytest.mark.slow
BODY = BodyModel.from_height(1.75)  # the body model of a run without --body


def read_mcap_counts(path):
    """Messages per (stream, segment) of the recording, decoded with each channel's JSON Schema."""
    counts: Counter = Counter()
    pose_segments = set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            if schema is None or schema.encoding != "jsonschema":
                continue
            parts = channel.topic.split("/")
            if len(parts) < 3 or parts[0] != "margsuit" or parts[1].startswith("@"):
                continue
            data = json.loads(message.data)
            assert "t_ns" in data and "seq" in data, channel.topic
            stream = parts[2]
            counts[(stream, parts[3] if len(parts) > 3 else None)] += 1
            if stream == "pose":
                pose_segments.update(data["segments"])
    return counts, pose_segments


def test_headless_run_records_every_stream_at_the_expected_rate(tmp_path, endpoint, run_cli):
    path = tmp_path / "x.mcap"
    calibration_file = tmp_path / "calibration.toml"
    duration, rate = 5.0, 100.0
    result = run_cli(
        "run", "--headless", "--duration", str(duration), "--record", str(path), "--listen", endpoint,
        "--calibration", str(calibration_file), timeout=90,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    counts, pose_segments = read_mcap_counts(path)
    # The simulated wearer starts in N-pose: the start-up calibration is taken, saved and recorded.
    assert Calibration.from_toml(calibration_file).method == "npose"
    assert counts[("calibration", None)] >= 1
    # Configuration, body model, calibration in force at the start, and version, as metadata.
    with open(path, "rb") as f:
        metadata = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in make_reader(f).iter_metadata()}
    assert metadata["body"]["height_m"] == 1.75 and metadata["body"]["lengths"]
    assert Calibration.from_dict(metadata["calibration"]).method == "identity"
    assert metadata["config"]["source"] == "sim"
    assert metadata["margsuit"]["version"]
    expected = duration * rate
    for segment in SEGMENTS:
        assert counts[("imu", segment)] >= 0.9 * expected, (segment, counts[("imu", segment)])
        assert counts[("orientation", segment)] >= 0.85 * expected, (segment, counts[("orientation", segment)])
    assert counts[("pose", None)] >= 0.85 * expected, counts[("pose", None)]
    assert pose_segments == set(SEGMENTS)
    assert counts[("status", None)] >= 2
    # The root goes by foot contact (the default): in every pose the lowest toe or heel is on the floor.
    q_E_B, positions = recorded_poses(path)
    points = contact_points(foot_points(BODY), quaternion.to_matrix_unit(q_E_B), positions - positions[:, :1])
    np.testing.assert_allclose(positions[:, 0, 2] + points[..., 2].min(axis=-1), 0.0, atol=1e-9)


def recorded_poses(path) -> tuple[np.ndarray, np.ndarray]:
    """q_E_B (N, 15, 4) and joint positions (N, 15, 3) of suit0's recorded poses, in SEGMENTS order."""
    q_E_B, positions = [], []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["margsuit/suit0/pose"]):
            data = json.loads(message.data)
            assert data["segments"] == list(SEGMENTS)
            q_E_B.append(data["q"])
            positions.append(data["positions"])
    return np.array(q_E_B), np.array(positions)


def test_a_fixed_root_stands_the_avatar_over_the_origin(tmp_path, endpoint, run_cli):
    path = tmp_path / "fixed.mcap"
    result = run_cli("run", "--headless", "--duration", "2", "--root", "fixed", "--record", str(path), "--listen", endpoint,
                     timeout=90)
    assert result.returncode == 0, result.stderr[-3000:]
    _, positions = recorded_poses(path)
    assert len(positions) > 100
    np.testing.assert_array_equal(positions[:, 0], np.broadcast_to(BODY.reference_root, (len(positions), 3)))
    with open(path, "rb") as f:
        metadata = {m.name: {k: json.loads(v) for k, v in m.metadata.items()} for m in make_reader(f).iter_metadata()}
    assert metadata["config"]["root"] == "fixed"  # a re-estimation places the root as recorded


def test_a_killed_worker_is_replaced_by_the_others(endpoint):
    """kill -9 one of three workers: within a second every segment gets orientations again."""
    process, output = start_margsuit("run", "--headless", "--duration", "30", "--workers", "3", "--listen", endpoint)
    last_seen: dict[str, float] = {}
    owner: dict[str, str] = {}
    pids: dict[str, int] = {}
    lock = threading.Lock()

    def on_orientation(sample):
        message = messages.decode(Orientation, sample.payload.to_bytes())
        with lock:
            segment = str(sample.key_expr).rsplit("/", 1)[-1]
            last_seen[segment] = time.monotonic()
            owner[segment] = message.worker

    def on_status(sample):
        status = messages.decode(Status, sample.payload.to_bytes())
        with lock:
            for worker in status.workers:
                pids[worker.worker] = worker.pid

    try:
        with bus.open_session(connect=[endpoint]) as session:
            subscribers = [
                session.declare_subscriber("margsuit/suit0/orientation/*", on_orientation),
                session.declare_subscriber("margsuit/suit0/status", on_status),
            ]
            deadline = time.monotonic() + 40
            while time.monotonic() < deadline:
                with lock:
                    if len(last_seen) == len(SEGMENTS) and len(set(owner.values())) == 3 and set(owner.values()) <= set(pids):
                        break
                time.sleep(0.1)
            else:
                pytest.fail(f"the pool never came up: owners {owner}, pids {pids}\n{''.join(output)[-3000:]}")
            with lock:
                victim = owner["head"]
                victim_segments = sorted(s for s, w in owner.items() if w == victim)
            os.kill(pids[victim], signal.SIGKILL)
            killed_at = time.monotonic()
            time.sleep(1.5)
            with lock:
                stale = {s: round(killed_at - t, 3) for s, t in last_seen.items() if t < killed_at + 1.0}
                new_owners = {s: owner[s] for s in victim_segments}
            assert not stale, f"segments without orientations 1 s after the kill: {stale}"
            assert victim not in new_owners.values()
            for subscriber in subscribers:
                subscriber.undeclare()
    finally:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            process.kill()
            raise
        process.reader.join(timeout=5)
    assert process.returncode == 0, "".join(output)[-3000:]
    log = "".join(output)
    assert "died" in log or "left the pool" in log, log[-3000:]


def test_ctrl_c_stops_cleanly_and_finishes_the_file(tmp_path, endpoint):
    path = tmp_path / "ctrl_c.mcap"
    process = subprocess.Popen(
        margsuit_command("run", "--headless", "--record", str(path), "--listen", endpoint),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    deadline = time.monotonic() + 40
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 20_000):
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    out, _ = process.communicate(timeout=30)
    assert process.returncode == 0, out[-3000:]
    counts, _ = read_mcap_counts(path)  # a finished file: the summary reads without error
    assert counts[("imu", "pelvis")] > 0
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None, "the file was not finished"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--source", "bogus"], "source"),
        (["--source", "replay:/nonexistent/file.mcap"], "/nonexistent/file.mcap"),
        (["--record", "/nonexistent/folder/x.mcap"], "/nonexistent/folder"),
        (["--connect", "nowhere"], "endpoint"),
        (["--workers", "-1"], "--workers"),
    ],
)
def test_bad_input_is_one_clear_line_and_exit_2(run_cli, args, message, endpoint):
    result = run_cli("run", "--headless", "--duration", "1", "--listen", endpoint, *args)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr


def test_a_busy_viewer_port_is_refused(run_cli, endpoint, http_port):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", http_port))
        s.listen()
        result = run_cli("run", "--duration", "1", "--port", str(http_port), "--listen", endpoint)
    assert result.returncode == 2
    assert str(http_port) in result.stderr and "Traceback" not in result.stderr


def test_a_viewer_port_just_freed_is_taken(http_port):
    """A run stopped while a browser was connected leaves the server's side of that connection in
    TIME_WAIT; the next run on the same port must not call it busy (the viewer's server can bind)."""
    import socket

    from margsuit.server.pipeline.config import check_http_port

    with socket.socket() as server:
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind(("127.0.0.1", http_port))
        server.listen()
        client = socket.create_connection(("127.0.0.1", http_port))
        accepted, _ = server.accept()
        accepted.close()  # the server closes first: its port is now in TIME_WAIT
        client.recv(1)
        client.close()
    check_http_port("127.0.0.1", http_port)  # no UserError
    with socket.socket() as listener:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", http_port))
        listener.listen()
        with pytest.raises(UserError, match=str(http_port)):
            check_http_port("127.0.0.1", http_port)


def test_a_busy_zenoh_endpoint_is_refused(run_cli, endpoint):
    with bus.open_session(listen=[endpoint]):
        result = run_cli("run", "--headless", "--duration", "1", "--listen", endpoint)
    assert result.returncode == 2
    assert "already in use" in result.stderr and "Traceback" not in result.stderr


def test_a_remote_worker_joins_the_pool(endpoint):
    """`margsuit worker --connect` (as on another machine) takes over part of the segments."""
    run = subprocess.Popen(
        margsuit_command("run", "--headless", "--duration", "30", "--workers", "1", "--listen", endpoint),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    worker = subprocess.Popen(
        margsuit_command("worker", "--connect", endpoint, "--id", "remote-1"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    owners: dict[str, str] = {}
    lock = threading.Lock()

    def on_orientation(sample):
        message = messages.decode(Orientation, sample.payload.to_bytes())
        with lock:
            owners[str(sample.key_expr).rsplit("/", 1)[-1]] = message.worker

    try:
        with bus.open_session(connect=[endpoint]) as session:
            subscriber = session.declare_subscriber("margsuit/suit0/orientation/*", on_orientation)
            deadline = time.monotonic() + 40
            while time.monotonic() < deadline:
                with lock:
                    counts = Counter(owners.values())
                if len(owners) == len(SEGMENTS) and counts.get("remote-1", 0) >= 5 and len(counts) == 2:
                    break
                time.sleep(0.1)
            subscriber.undeclare()
    finally:
        worker.send_signal(signal.SIGINT)
        run.send_signal(signal.SIGINT)
        worker_out, _ = worker.communicate(timeout=20)
        run.wait(timeout=20)
    counts = Counter(owners.values())
    assert len(owners) == len(SEGMENTS), owners
    # Balanced: 15 segments over 2 workers, at most 8 each.
    assert counts["remote-1"] in (7, 8), (counts, worker_out[-2000:])
    assert worker.returncode == 0 and run.returncode == 0


def test_the_serial_path_end_to_end_through_a_pseudo_terminal(tmp_path, endpoint, run_cli):
    """`margsuit emulate` on a real pty -> `run --source serial:` with a 5-sensor 6-axis suit."""
    link = tmp_path / "hub"
    path = tmp_path / "serial.mcap"
    segments = ["pelvis", "torso", "head", "thigh_l", "shank_l"]
    emulator = subprocess.Popen(
        margsuit_command("emulate", f"pty:{link}", "--segments", ",".join(segments), "--six-axis", "--duration", "20"),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        deadline = time.monotonic() + 20
        while not link.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert link.exists(), "the emulator made no pty"
        mapping = ",".join(f"{i}={name}" for i, name in enumerate(("pelvis", "torso", "head", "upper_arm_l", "forearm_l", "hand_l", "upper_arm_r", "forearm_r", "hand_r", "thigh_l", "shank_l")))
        result = run_cli(
            "run", "--headless", "--duration", "4", "--source", f"serial:{link}", "--mapping", mapping,
            "--record", str(path), "--listen", endpoint, timeout=60,
        )
        assert result.returncode == 0, result.stderr[-3000:]
    finally:
        emulator.kill()
        emulator.wait(timeout=10)
    counts, pose_segments = read_mcap_counts(path)
    for segment in segments:
        assert counts[("imu", segment)] >= 300, (segment, counts)
        assert counts[("orientation", segment)] >= 0.9 * counts[("imu", segment)], (segment, counts)
    assert not any(counts[("imu", s)] for s in SEGMENTS if s not in segments)
    assert counts[("pose", None)] >= 300


def _stage_pids(parent_pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(parent_pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _wait_for_stages(process, count: int, timeout_s: float = 30) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        pids = _stage_pids(process.pid)
        if len(pids) >= count:
            return pids
        time.sleep(0.2)
    pytest.fail(f"only {_stage_pids(process.pid)} stages started")


def test_sigterm_to_the_whole_process_group_stops_cleanly(tmp_path, endpoint):
    """`timeout` and service managers signal every process of the group: the run still stops in order."""
    path = tmp_path / "term.mcap"
    process = subprocess.Popen(
        margsuit_command("run", "--headless", "--record", str(path), "--listen", endpoint),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    _wait_for_stages(process, 5)  # resource tracker + recorder + pose + 2 workers (+ source)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not path.exists() or path.stat().st_size < 20_000):
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGTERM)
    out, _ = process.communicate(timeout=30)
    assert process.returncode == 0, out[-3000:]
    with open(path, "rb") as f:
        assert make_reader(f).get_summary() is not None, "the file was not finished"


def test_stages_do_not_outlive_a_killed_parent(endpoint):
    process = subprocess.Popen(
        margsuit_command("run", "--headless", "--listen", endpoint),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    stages = _wait_for_stages(process, 6)
    process.kill()
    process.wait(timeout=10)
    deadline = time.monotonic() + 15
    alive = stages
    while time.monotonic() < deadline:
        alive = [pid for pid in stages if os.path.exists(f"/proc/{pid}") and "zombie" not in open(f"/proc/{pid}/status").read()]
        if not alive:
            break
        time.sleep(0.2)
    assert not alive, f"stages still running after the parent died: {alive}"


def test_the_pose_service_composes_every_tick_of_several_suits_as_each_alone(endpoint):
    """Three suits' orientations in bursts, as the workers publish them: every tick of every suit gives
    one pose, in order, equal (bitwise, through the JSON wire) to compute_posture of that tick with the
    suit's own sensors and calibration (suit2 resets its heading half way); a suit without a head sensor
    completes its ticks with the 14 it has."""
    import numpy as np

    from margsuit.estimator import quaternion
    from margsuit.server.transport.messages import Pose
    from margsuit.server.pipeline.pose_service import PoseService
    from margsuit.skeleton.body import BodyModel
    from margsuit.skeleton.posture import ANGLE_NAMES, FootContact, compute_posture

    rng = np.random.default_rng(5)
    body = BodyModel.from_height(1.7)
    calibration = Calibration(quaternion.normalize(rng.normal(size=(15, 4))), quaternion.normalize(rng.normal(size=(15, 4))),
                              np.ones(15, dtype=bool), "npose")
    suits = {"suit0": list(range(15)), "suit1": [i for i in range(15) if SEGMENTS[i] != "head"], "suit2": list(range(15))}
    ticks = 40
    q = {suit: quaternion.normalize(rng.normal(size=(ticks, 15, 4))) for suit in suits}
    poses: dict[str, list] = defaultdict(list)
    lock = threading.Lock()
    reset = threading.Event()

    def wait_until(condition, timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not condition() and time.monotonic() < deadline:
            time.sleep(0.02)

    def on_pose(sample):
        suit = str(sample.key_expr).split("/")[1]
        with lock:
            poses[suit].append(messages.decode(Pose, sample.payload.to_bytes()))

    with bus.open_session(listen=[endpoint]) as session, PoseService(session, body, calibration):
        listener = session.declare_subscriber("margsuit/*/pose", on_pose)
        publishers = {(suit, i): bus.publisher(session, bus.orientation_key(suit, SEGMENTS[i])) for suit, segs in suits.items() for i in segs}
        time.sleep(0.5)
        for tick in range(ticks):
            t_ns = 1_000_000_000 + tick * 10_000_000
            for suit, segments in suits.items():
                for i in segments:
                    message = Orientation(t_ns=t_ns, seq=tick, q=tuple(q[suit][tick, i].tolist()), rate=(0.0, 0.0, 0.0), cov_trace=0.1)
                    publishers[(suit, i)].put(messages.encode(message))
            if tick % 10 == 9:
                time.sleep(0.02)  # some ticks arrive in bursts, some one by one
            if tick == ticks // 2 - 1:
                # suit2 turns its avatar (a calibration of its own) before the second half.
                wait_until(lambda: len(poses["suit2"]) == ticks // 2)
                command = bus.publisher(session, bus.command_key("suit2"))
                records = session.declare_subscriber(bus.calibration_key("suit2"), lambda sample: reset.set())
                time.sleep(0.2)
                command.put(messages.encode(messages.Command(t_ns=0, seq=0, action="heading_reset")))
                assert reset.wait(5)
                records.undeclare()
                command.undeclare()
        wait_until(lambda: all(len(poses[s]) >= ticks for s in suits))
        listener.undeclare()
        for publisher in publishers.values():
            publisher.undeclare()
    for suit, segments in suits.items():
        got = poses[suit]
        # The very first tick is published with the first sensor that reports (no sensor is known yet).
        assert [p.t_ns for p in got] == [1_000_000_000 + tick * 10_000_000 for tick in range(ticks)], suit
        assert [p.seq for p in got] == list(range(ticks))
        present = np.zeros(15, dtype=bool)
        present[segments] = True
        # The root goes by foot contact, one FootContact per suit, over every tick in order (the
        # first tick with its one sensor); a heading reset turns the avatar where it stands.
        contact = FootContact(body)
        first = np.zeros(15, dtype=bool)
        first[segments[0]] = True
        compute_posture(body, calibration, q[suit][0], first, foot_contact=contact)
        for tick in range(1, ticks):
            own = calibration
            if suit == "suit2" and tick >= ticks // 2:
                own = calibration.with_heading_reset(q[suit][ticks // 2 - 1])
            want = compute_posture(body, own, q[suit][tick], present, foot_contact=contact)
            assert np.array_equal(np.array(got[tick].q), want.q_E_B), (suit, tick)
            assert np.array_equal(np.array(got[tick].positions), want.positions)
            assert [got[tick].angles[name] for name in ANGLE_NAMES] == [want.angles[name] for name in ANGLE_NAMES]
            assert got[tick].segments == list(SEGMENTS)
