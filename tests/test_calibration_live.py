"""Calibration flows of the pose service on a real Zenoh session, fed by the simulator through the real filter.

The simulated wearer faces a random direction: the avatar must come out facing +x with the right
joint angles all the same (one pose then a few steps, or two poses).
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np
import pytest

from margsuit.estimator import make_bank
from margsuit.estimator import quaternion
from margsuit.server.transport import bus, messages
from margsuit.server.transport.messages import CalibrationRecord, CalibrationRefusal, Command, Orientation, Pose
from margsuit.server.pipeline.pose_service import PoseService
from margsuit.server.acquisition.simulator import STILL_S, Simulator, SimulatorParams
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.calibration import Calibration, calibrate, yaw
from margsuit.skeleton.posture import joint_angles, segment_orientations
from margsuit.skeleton.segments import INDEX, SEGMENTS

RATE_HZ = 100.0
FACINGS = [float(value) for value in np.random.default_rng(20261212).uniform(-180.0, 180.0, 3)]


def simulate(seconds: float, **params) -> dict[str, np.ndarray]:
    """The simulator's MARG samples through the real filter: estimated q_E_S, truth q_E_B, t_ns."""
    simulator = Simulator(SimulatorParams(rate_hz=RATE_HZ, extra_still_s=1.0, **params), seed=4)
    block = simulator.next_block(int(seconds * RATE_HZ))
    bank = make_bank("marins", len(SEGMENTS))
    indices = np.arange(len(SEGMENTS))
    q = np.empty_like(block.q_E_S)
    dt = np.full(len(SEGMENTS), 1.0 / RATE_HZ)
    for row in range(block.t_s.shape[0]):
        q[row], _, _ = bank.update(indices, block.gyr[row], block.acc[row], block.mag[row], dt, np.ones(len(SEGMENTS), bool))
    t_ns = (1_000_000_000 + np.round(block.t_s * 1e9)).astype(np.int64)
    return {"q": q, "truth": block.q_E_B, "t_ns": t_ns, "q_S_B": quaternion.conjugate(simulator.q_B_S)}


class Fed:
    """A PoseService on one Zenoh session; feed it orientations, collect its poses and calibrations."""

    def __init__(self, session, **service_args):
        self.session = session
        self.poses: dict[int, Pose] = {}
        self.records: list[CalibrationRecord] = []
        self.refusals: list[CalibrationRefusal] = []
        self.lock = threading.Lock()
        self.service = PoseService(session, BodyModel.from_height(1.75), **service_args)
        self.publishers = [bus.publisher(session, bus.orientation_key("suit0", name)) for name in SEGMENTS]
        self.command_publisher = bus.publisher(session, bus.command_key("suit0"))

    def __enter__(self):
        self.subscribers = [
            self.session.declare_subscriber(bus.pose_key("suit0"), self._on_pose),
            self.session.declare_subscriber(bus.calibration_key("suit0"), self._on_calibration),
            self.session.declare_subscriber(bus.calibration_refusal_key("suit0"), self._on_refusal),
        ]
        self.service.__enter__()
        return self

    def __exit__(self, *exc):
        self.service.__exit__(*exc)
        for entity in [*self.subscribers, *self.publishers, self.command_publisher]:
            entity.undeclare()

    def _on_pose(self, sample):
        pose = messages.decode(Pose, sample.payload.to_bytes())
        with self.lock:
            self.poses[pose.t_ns] = pose

    def _on_calibration(self, sample):
        with self.lock:
            self.records.append(messages.decode(CalibrationRecord, sample.payload.to_bytes()))

    def _on_refusal(self, sample):
        with self.lock:
            self.refusals.append(messages.decode(CalibrationRefusal, sample.payload.to_bytes()))

    def feed(self, data, rows: slice = slice(None), segments: tuple[str, ...] = SEGMENTS) -> None:
        for row in range(*rows.indices(data["t_ns"].shape[0])):
            t_ns = int(data["t_ns"][row])
            for index, publisher in enumerate(self.publishers):
                if SEGMENTS[index] not in segments:
                    continue
                message = Orientation(t_ns=t_ns, seq=row, q=tuple(data["q"][row, index].tolist()), rate=(0.0, 0.0, 0.0), cov_trace=0.0)
                publisher.put(messages.encode(message))
        last = int(data["t_ns"][rows][-1])
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            with self.lock:
                if last in self.poses:
                    return
            time.sleep(0.01)
        raise AssertionError("the pose service never published the last fed tick")

    def command(self, action: str, args: dict, request_id: str = "") -> None:
        self.command_publisher.put(messages.encode(Command(t_ns=0, seq=0, action=action, args=args, request_id=request_id)))
        time.sleep(0.2)  # let the command reach the service before the next orientations

    def methods(self) -> list[str]:
        with self.lock:
            return [record.method for record in self.records]

    def last_calibration(self) -> Calibration:
        with self.lock:
            return Calibration.from_dict(self.records[-1].calibration)


@pytest.fixture
def session():
    with bus.open_session() as opened:
        yield opened


def angle_errors(fed: Fed, data, when: np.ndarray) -> dict[str, float]:
    """Largest |avatar - truth| (deg) of knee and elbow flexion over the rows ``when``, from the published poses."""
    truth = joint_angles(data["truth"][when])
    errors = {}
    for name in ("knee_l_flexion", "knee_r_flexion", "elbow_l_flexion", "elbow_r_flexion", "hip_l_flexion"):
        shown = np.array([fed.poses[int(t)].angles[name] for t in data["t_ns"][when]])
        errors[name] = float(np.max(np.abs(shown - truth[name])))
    return errors


def facing_errors(fed: Fed, data, when: np.ndarray, facing_deg: float) -> np.ndarray:
    """Avatar pelvis heading minus the wearer's own heading relative to where it faced at the start (deg)."""
    shown = np.array([yaw(np.array(fed.poses[int(t)].q[INDEX["pelvis"]])) for t in data["t_ns"][when]])
    wanted = yaw(data["truth"][when, INDEX["pelvis"]]) - math.radians(facing_deg)
    return np.degrees(np.angle(np.exp(1j * (shown - wanted))))


def walking(data, start_s: float, stop_s: float) -> np.ndarray:
    t_s = (data["t_ns"] - data["t_ns"][0]) / 1e9
    return np.flatnonzero((t_s >= start_s) & (t_s < stop_s))


@pytest.mark.parametrize("facing_deg", FACINGS)
def test_npose_then_a_few_steps_finds_the_facing_of_a_wearer_facing_anywhere(session, facing_deg):
    data = simulate(14.0, facing_deg=facing_deg)
    with Fed(session, calibrate_at_start="npose") as fed:
        fed.feed(data)
    assert fed.methods() == ["npose", "npose+hinges"]
    assert fed.refusals == []
    # Calibrated at about 8.5 s (0.5 s settle, 1.5 s N-pose, 6 s of motion); the walk goes on to 12 s.
    when = walking(data, 9.0, 14.0)
    assert np.max(np.abs(facing_errors(fed, data, when, facing_deg))) < 3.0
    errors = angle_errors(fed, data, when)
    assert max(errors.values()) < 4.0, errors
    # The one-pose calibration alone, taking the wearer as facing +x, gets this wrong.
    naive = calibrate(data["q"][50:200], "npose")
    naive_knee = joint_angles(segment_orientations(naive, data["q"][when], np.ones(15, dtype=bool)))["knee_l_flexion"]
    if abs(facing_deg) > 45.0:
        assert np.max(np.abs(naive_knee - joint_angles(data["truth"][when])["knee_l_flexion"])) > 10.0


@pytest.mark.parametrize("facing_deg", FACINGS)
def test_npose_then_tpose_at_start_resolves_every_arm_sensor(session, facing_deg):
    data = simulate(16.0, facing_deg=facing_deg, second_pose="tpose")
    with Fed(session, calibrate_at_start="npose+tpose") as fed:
        fed.feed(data)
    assert fed.methods() == ["npose+tpose"]
    calibration = fed.last_calibration()
    arms = [INDEX[name] for name in ("upper_arm_l", "forearm_l", "hand_l", "upper_arm_r", "forearm_r", "hand_r")]
    error = np.degrees(quaternion.angle_between(calibration.q_S_B[arms], data["q_S_B"][arms]))
    assert np.max(error) < 3.0, error
    # N-pose ~1 s (plus 1 s), T-pose 1 s up, 3 s held, 1 s down: the program's walk starts at 9 s.
    when = walking(data, STILL_S + 1.0 + 5.0 + 1.5, 16.0)
    assert np.max(np.abs(facing_errors(fed, data, when, facing_deg))) < 3.0
    errors = angle_errors(fed, data, when)
    assert max(errors.values()) < 4.0, errors


def test_npose_then_forward_bend_from_a_command(session):
    data = simulate(12.0, facing_deg=FACINGS[0], second_pose="forward_bend")
    with Fed(session) as fed:
        fed.feed(data, slice(0, 50))
        fed.command("calibrate", {"pose": "npose+forward_bend"}, request_id="viewer-7")
        fed.feed(data, slice(50, None))
    assert fed.methods() == ["npose+forward_bend"]
    assert fed.records[-1].request_id == "viewer-7" and fed.refusals == []
    trunk = [INDEX[name] for name in ("pelvis", "torso", "head")]
    error = np.degrees(quaternion.angle_between(fed.last_calibration().q_S_B[trunk], data["q_S_B"][trunk]))
    assert np.max(error) < 3.0, error


def test_a_two_pose_calibration_taken_while_walking_is_refused(session, caplog):
    data = simulate(10.0)
    with caplog.at_level(logging.WARNING, logger="margsuit.pose"), Fed(session) as fed:
        fed.feed(data, slice(0, 600))  # the walk has started at 4 s
        fed.command("calibrate", {"pose": "npose+tpose"}, request_id="viewer-1")
        fed.feed(data, slice(600, None))
    assert fed.methods() == []
    assert any("refused: the wearer was moving during the npose" in record.message for record in caplog.records)
    # The refusal is on the bus with its reason, for the person at the suit, and answers the command.
    [refusal] = fed.refusals
    assert refusal.request_id == "viewer-1" and refusal.method == "npose+tpose"
    assert refusal.reason.startswith("the wearer was moving during the npose: ") and " deg" in refusal.reason


def test_a_second_pose_never_held_is_refused_after_the_timeout(session, caplog):
    data = simulate(19.0)  # N-pose, then the program: no T-pose
    with caplog.at_level(logging.WARNING, logger="margsuit.pose"), Fed(session, calibrate_at_start="npose+tpose") as fed:
        fed.feed(data)
    assert fed.methods() == []
    assert any("no still tpose within 15 s after the npose" in record.message for record in caplog.records)
    [refusal] = fed.refusals
    assert refusal.request_id == "" and "no still tpose within 15 s after the npose" in refusal.reason


def test_an_unknown_calibration_is_refused_with_the_choices(session, caplog):
    data = simulate(1.0)
    with caplog.at_level(logging.WARNING, logger="margsuit.pose"), Fed(session) as fed:
        fed.command("calibrate", {"pose": "apose"}, request_id="viewer-2")
        fed.feed(data)
    assert any("unknown calibration 'apose'" in record.message and "npose+tpose" in record.message for record in caplog.records)
    assert [(r.request_id, r.method) for r in fed.refusals] == [("viewer-2", "apose")]
    assert "npose+tpose" in fed.refusals[0].reason


def test_a_heading_reset_answers_its_request_and_refusals_say_why(session):
    data = simulate(1.0)
    with Fed(session) as fed:
        fed.command("heading_reset", {}, request_id="viewer-3")  # nothing has arrived from the suit yet
        wait_for(lambda: fed.refusals, "the refusal")
        fed.feed(data, slice(0, 20))
        fed.command("heading_reset", {}, request_id="viewer-4")
        wait_for(lambda: fed.records, "the heading reset's record")
    assert [(r.request_id, r.method) for r in fed.records] == [("viewer-4", "heading_reset")]
    assert [(r.request_id, r.method) for r in fed.refusals] == [("viewer-3", "heading_reset")]
    assert "no orientations from suit0 have arrived yet" in fed.refusals[0].reason


def test_a_heading_reset_without_pelvis_or_torso_sensors_is_refused(session):
    data = simulate(1.0)
    limbs = tuple(name for name in SEGMENTS if name not in ("pelvis", "torso"))
    with Fed(session) as fed:
        fed.feed(data, slice(0, 20), segments=limbs)
        fed.command("heading_reset", {}, request_id="viewer-5")
        wait_for(lambda: fed.refusals, "the refusal")
    assert fed.records == []
    assert fed.refusals[0].request_id == "viewer-5"
    assert "needs the pelvis or torso sensor" in fed.refusals[0].reason


def wait_for(condition, what: str, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.mark.slow
def test_run_calibrates_from_npose_then_tpose_of_the_simulated_wearer(tmp_path, endpoint, run_cli):
    """``margsuit run --calibrate npose+tpose``: the simulated wearer holds both poses, the result is saved."""
    path = tmp_path / "calibration.toml"
    result = run_cli(
        "run", "--headless", "--duration", "12", "--listen", endpoint, "--calibrate", "npose+tpose",
        "--calibration", str(path), timeout=120,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "calibrated (npose+tpose)" in result.stderr + result.stdout
    calibration = Calibration.from_toml(path)
    assert calibration.method == "npose+tpose" and calibration.calibrated.all()
    # The run's simulated wearer (seed 0, person 0) wears these mountings.
    truth = quaternion.conjugate(Simulator(SimulatorParams(), seed=0).q_B_S)
    arms = [INDEX[name] for name in ("upper_arm_l", "forearm_l", "hand_l", "upper_arm_r", "forearm_r", "hand_r")]
    error = np.degrees(quaternion.angle_between(calibration.q_S_B[arms], truth[arms]))
    assert np.max(error) < 3.0, error


def test_run_names_the_calibration_choices(run_cli):
    result = run_cli("run", "--headless", "--calibrate", "apose", "--duration", "1")
    assert result.returncode == 2
    assert "--calibrate must be npose, tpose, npose+tpose, npose+forward_bend or none" in result.stderr
    assert "Traceback" not in result.stderr
