"""The acquisition service on a real Zenoh session: source specs, the simulated suits, health."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from margsuit.estimator import quaternion as quat
from margsuit.server.transport import bus, messages
from margsuit.server.acquisition.service import (
    DEFAULT_BAUD,
    SourceSpec,
    check_mapping,
    parse_mapping,
    parse_source_spec,
    run_acquisition,
)
from margsuit.errors import UserError
from margsuit.server.acquisition.health import SILENT_AFTER_S, SensorHealthTracker
from margsuit.server.acquisition.simulator import SimulatorParams
from margsuit.skeleton.segments import SEGMENTS

WAIT_S = 15.0


def test_parse_source_specs():
    assert parse_source_spec("sim") == SourceSpec("sim")
    assert parse_source_spec("serial:/dev/ttyUSB0@115200") == SourceSpec("serial", port="/dev/ttyUSB0", baud=115200)
    assert parse_source_spec("serial:/dev/ttyACM1") == SourceSpec("serial", port="/dev/ttyACM1", baud=DEFAULT_BAUD)
    assert parse_source_spec("replay:take 1.mcap") == SourceSpec("replay", path="take 1.mcap")
    assert str(parse_source_spec("serial:/dev/ttyUSB0@9600")) == "serial:/dev/ttyUSB0"


@pytest.mark.parametrize(
    "text, message",
    [
        ("simulator", "unknown source"),
        ("serial:", "expected serial:PORT"),
        ("serial:/dev/ttyUSB0@fast", "bad baud rate 'fast'"),
        ("serial:/dev/ttyUSB0@0", "bad baud rate"),
        ("serial:/dev/ttyUSB0@", "bad baud rate"),
        ("replay:", "expected replay:FILE"),
        ("", "unknown source"),
    ],
)
def test_bad_source_specs_are_user_errors(text, message):
    with pytest.raises(UserError, match=message):
        parse_source_spec(text)


def test_mapping_is_checked():
    assert check_mapping({3: "head"}) == {3: "head"}
    with pytest.raises(UserError, match="unknown segment 'nose'"):
        check_mapping({0: "nose"})
    with pytest.raises(UserError, match="hub indices 0 and 1"):
        check_mapping({0: "head", 1: "head"})
    with pytest.raises(UserError, match="0..255"):
        check_mapping({300: "head"})


def test_parse_mapping():
    assert parse_mapping("0=pelvis, 7=head,") == {0: "pelvis", 7: "head"}
    with pytest.raises(UserError, match="expected INDEX=SEGMENT"):
        parse_mapping("pelvis")
    with pytest.raises(UserError, match="given twice"):
        parse_mapping("1=head,1=torso")
    with pytest.raises(UserError, match="unknown segment 'tail'"):
        parse_mapping("1=tail")


def test_replay_is_not_an_acquisition_source():
    with pytest.raises(UserError, match="replay"):
        run_acquisition(None, parse_source_spec("replay:x.mcap"), ["suit0"], 100.0, 0, threading.Event())


class Collector:
    def __init__(self) -> None:
        self.condition = threading.Condition()
        self.order: list[tuple[str, str, str | None]] = []
        self.imu: dict[tuple[str, str], list[messages.ImuSample]] = {}
        self.truth: dict[tuple[str, str], list[messages.Truth]] = {}
        self.status: dict[str, list[messages.Status]] = {}

    def __call__(self, sample) -> None:
        suit, stream, segment = messages.stream_of_key(str(sample.key_expr))
        payload = sample.payload.to_bytes()
        with self.condition:
            self.order.append((suit, stream, segment))
            if stream == "imu":
                self.imu.setdefault((suit, segment), []).append(messages.decode(messages.ImuSample, payload))
            elif stream == "truth":
                self.truth.setdefault((suit, segment), []).append(messages.decode(messages.Truth, payload))
            elif stream == "status":
                self.status.setdefault(suit, []).append(messages.decode(messages.Status, payload))
            self.condition.notify_all()

    def wait_for(self, predicate, timeout: float = WAIT_S) -> bool:
        with self.condition:
            return self.condition.wait_for(lambda: predicate(self), timeout)


@pytest.fixture(scope="module")
def simulated_run():
    """Two simulated suits at 100 Hz until every sensor delivered 1.2 s of samples."""
    endpoint = bus.free_tcp_endpoint()
    collector = Collector()
    with bus.open_session(listen=[endpoint]) as source, bus.open_session(connect=[endpoint], listen=[]) as sink:
        subscriber = sink.declare_subscriber("margsuit/**", collector)
        # Wait until the two sessions see each other before the source starts.
        probe = source.declare_publisher("margsuit/probe/status")
        while not probe.matching_status.matching:
            threading.Event().wait(0.01)
        probe.undeclare()
        stop = threading.Event()
        errors: list[BaseException] = []

        def target() -> None:
            try:
                run_acquisition(source, parse_source_spec("sim"), ["suitA", "suitB"], 100.0, 3, stop)
            except BaseException as error:
                errors.append(error)

        thread = threading.Thread(target=target)
        thread.start()
        try:
            done = collector.wait_for(
                lambda c: len(c.imu) == 30 and min(len(v) for v in c.imu.values()) >= 120
                and all(len(c.status.get(s, [])) >= 3 for s in ("suitA", "suitB"))
            )
        finally:
            stop.set()
            thread.join(timeout=5)
        subscriber.undeclare()
    assert not thread.is_alive() and not errors, errors
    assert done, "the simulated suits did not deliver"
    return collector


def test_status_comes_first_and_names_every_segment(simulated_run):
    order = simulated_run.order
    for suit in ("suitA", "suitB"):
        first_status = order.index((suit, "status", None))
        first_sample = min(i for i, key in enumerate(order) if key[0] == suit and key[1] == "imu")
        assert first_status < first_sample
        status = simulated_run.status[suit][0]
        assert status.source == "sim"
        assert [(h.sensor, h.segment) for h in status.sensors] == list(enumerate(SEGMENTS))


def test_samples_are_paced_numbered_and_carry_the_slot_time(simulated_run):
    for (suit, segment), samples in simulated_run.imu.items():
        seqs = [s.seq for s in samples]
        assert seqs == list(range(len(samples)))
        assert set(np.diff([s.t_ns for s in samples])) == {10_000_000}
        assert all(s.sensor == SEGMENTS.index(segment) and s.mag is not None for s in samples)
    # Real-time pacing: the status rate of every sensor is close to 100 Hz.
    for suit in ("suitA", "suitB"):
        rates = [h.rate_hz for h in simulated_run.status[suit][-1].sensors]
        assert all(70 < r < 130 for r in rates), rates
        assert not any(h.silent for h in simulated_run.status[suit][-1].sensors)


def test_truth_matches_the_samples_and_the_suits_differ(simulated_run):
    a_imu = simulated_run.imu[("suitA", "hand_l")]
    a_truth = simulated_run.truth[("suitA", "hand_l")]
    assert [t.seq for t in a_truth[: len(a_imu)]] == [s.seq for s in a_imu[: len(a_truth)]]
    assert a_truth[0].t_ns == a_imu[0].t_ns
    # The N-pose at the start: the accelerometer reads gravity rotated into the sensor frame.
    for sample, truth in zip(a_imu[:50], a_truth[:50]):
        acc_E = quat.rotate(np.array(truth.q), np.array(sample.acc))
        np.testing.assert_allclose(acc_E, [0.0, 0.0, 9.81], atol=0.3)
    b_truth = simulated_run.truth[("suitB", "hand_l")]
    assert quat.angle_between(np.array(a_truth[0].q), np.array(b_truth[0].q)) > 0.01  # other mountings


def test_health_tracker_reports_silence_rate_and_drops():
    tracker = SensorHealthTracker({0: "pelvis", 4: "forearm_l"}, listed_before_seen=False)
    rows, _ = tracker.snapshot(now=100.0)
    assert rows == []  # nothing seen yet
    for k in range(50):
        tracker.received(0, now=100.0 + 0.01 * k)
        tracker.received(4, now=100.0 + 0.01 * k)
    tracker.dropped(4, 3)
    tracker.saturated(4, 2)
    rows, events = tracker.snapshot(now=100.5)
    assert [r.segment for r in rows] == ["pelvis", "forearm_l"]
    assert rows[0].rate_hz == pytest.approx(100.0) and rows[1].dropped == 3 and rows[1].saturated == 2
    assert events == []
    tracker.received(0, now=101.0)
    rows, events = tracker.snapshot(now=100.49 + SILENT_AFTER_S + 0.02)
    assert [r.silent for r in rows] == [False, True]
    assert events == ["forearm_l (sensor 4) went silent"]
    tracker.received(4, now=101.1)
    rows, events = tracker.snapshot(now=101.2)
    assert not rows[1].silent and events == ["forearm_l (sensor 4) is back"]


def test_simulated_saturation_is_flagged_and_counted():
    """A sensor range below the gyro's bias and noise saturates every sample."""
    endpoint = bus.free_tcp_endpoint()
    collector = Collector()
    with bus.open_session(listen=[endpoint]) as source, bus.open_session(connect=[endpoint], listen=[]) as sink:
        subscriber = sink.declare_subscriber("margsuit/**", collector)
        stop = threading.Event()
        params = SimulatorParams(gyr_range=1e-4)
        thread = threading.Thread(
            target=run_acquisition,
            args=(source, parse_source_spec("sim"), ["suitS"], 50.0, 1, stop),
            kwargs={"simulator_params": params},
        )
        thread.start()
        try:
            assert collector.wait_for(
                lambda c: any(h.saturated > 0 for status in c.status.get("suitS", []) for h in status.sensors)
            )
        finally:
            stop.set()
            thread.join(timeout=5)
        subscriber.undeclare()
    samples = collector.imu[("suitS", "pelvis")]
    assert all(s.flags & messages.FLAG_GYR_SATURATED for s in samples)
    assert max(abs(v) for s in samples for v in s.gyr) <= 1e-4
    assert set(np.diff([s.t_ns for s in samples])) == {20_000_000}  # --rate 50 Hz
