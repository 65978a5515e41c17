"""The serial path end to end: a real pseudo-terminal, a writer thread as the hub, real Zenoh.

The hub side is the pty master; the reader opens the slave through a symlink, as with
/dev/serial/by-id/..., so that unplug (master closed, link removed) and replug (a new pty at
the same path) look like a USB hub going away and coming back.
"""

from __future__ import annotations

import os
import threading
import time
import tty

import numpy as np
import pytest

from margsuit.server.transport import bus, messages

from margsuit.server.acquisition import protocol
from margsuit.server.acquisition.service import parse_source_spec, run_acquisition
from margsuit.errors import UserError
from margsuit.server.acquisition.protocol import Frame, Line
from margsuit.server.acquisition.serial_source import HubClock, HubDecoder
from margsuit.skeleton.segments import SEGMENTS

WAIT_S = 10.0  # s, longest wait for an expected message


class Collector:
    """Everything the acquisition publishes, with a condition to wait on."""

    def __init__(self) -> None:
        self.samples: dict[str, list[messages.ImuSample]] = {}
        self.statuses: list[messages.Status] = []
        self.condition = threading.Condition()

    def __call__(self, sample) -> None:
        suit, stream, segment = messages.stream_of_key(str(sample.key_expr))
        payload = sample.payload.to_bytes()
        with self.condition:
            if stream == "imu":
                self.samples.setdefault(segment, []).append(messages.decode(messages.ImuSample, payload))
            elif stream == "status":
                self.statuses.append(messages.decode(messages.Status, payload))
            self.condition.notify_all()

    def wait_for(self, predicate, timeout: float = WAIT_S) -> bool:
        with self.condition:
            return self.condition.wait_for(lambda: predicate(self), timeout)

    def count(self) -> int:
        return sum(len(v) for v in self.samples.values())

    def events(self) -> list[str]:
        return [event for status in self.statuses for event in status.events]


class PtyHub:
    """A hub on a pseudo-terminal, reachable at a fixed symlink path."""

    def __init__(self, link: str) -> None:
        self.link = link
        self.plug()

    def plug(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.symlink(os.ttyname(self.slave), self.link)

    def unplug(self) -> None:
        os.unlink(self.link)
        os.close(self.master)
        os.close(self.slave)

    def write_paced(self, chunks: list[bytes], pause_s: float = 0.002) -> threading.Thread:
        """Write chunks from a thread, as a hub streams them."""

        def write() -> None:
            for chunk in chunks:
                view = memoryview(chunk)
                while view:
                    view = view[os.write(self.master, view) :]
                time.sleep(pause_s)

        thread = threading.Thread(target=write, daemon=True)
        thread.start()
        return thread


@pytest.fixture
def sessions():
    endpoint = bus.free_tcp_endpoint()
    with bus.open_session(listen=[endpoint]) as source, bus.open_session(connect=[endpoint], listen=[]) as sink:
        collector = Collector()
        subscriber = sink.declare_subscriber("margsuit/suit0/**", collector)
        try:
            yield source, collector
        finally:
            subscriber.undeclare()


@pytest.fixture
def hub(tmp_path):
    hub = PtyHub(str(tmp_path / "ttyHUB0"))
    yield hub
    if os.path.lexists(hub.link):
        hub.unplug()


class Running:
    """run_acquisition in a thread, stopped and joined on exit."""

    def __init__(self, session, link: str, collector: Collector, mapping=None) -> None:
        self.stop = threading.Event()
        self.error: list[BaseException] = []
        spec = parse_source_spec(f"serial:{link}@921600")

        def target() -> None:
            try:
                run_acquisition(session, spec, ["suit0"], 100.0, 0, self.stop, mapping)
            except BaseException as error:  # reported by the test
                self.error.append(error)

        self.thread = threading.Thread(target=target)
        self.collector = collector

    def __enter__(self) -> "Running":
        self.thread.start()
        # The port is open (and its input flushed) once the first status is out.
        assert self.collector.wait_for(lambda c: c.statuses), "no status from the serial source"
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        assert not self.thread.is_alive()
        assert not self.error, self.error


def hub_frames(seed: int, count: int, indices=range(15), start_us: int = 0, step_us: int = 10_000, start_seq: int = 0):
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(count):
        values = rng.normal(size=(len(indices), 3, 3)) * [1.0, 9.81, 40.0]
        records = protocol.records_array(list(indices), 0, values[:, 0], values[:, 1], values[:, 2])
        frames.append(((start_us + k * step_us) & 0xFFFFFFFF, (start_seq + k) & 0xFFFF, records))
    return frames


def encoded(frames) -> list[bytes]:
    return [protocol.encode_frame(*frame) for frame in frames]


def test_clean_binary_stream_delivers_every_sample(sessions, hub):
    session, collector = sessions
    frames = hub_frames(1, 60)
    with Running(session, hub.link, collector):
        hub.write_paced(encoded(frames))
        assert collector.wait_for(lambda c: c.count() == 60 * 15)
    for index, segment in enumerate(SEGMENTS):
        samples = collector.samples[segment]
        assert [s.seq for s in samples] == list(range(60))
        assert all(s.sensor == index for s in samples)
        assert set(np.diff([s.t_ns for s in samples])) == {10_000_000}
        expected = np.array([records["values"][index] for _, _, records in frames])
        got = np.array([(*s.gyr, *s.acc, *s.mag) for s in samples])
        np.testing.assert_array_equal(got, expected)
    # Sensor time is anchored on the wall clock at the first sample.
    assert abs(collector.samples["pelvis"][0].t_ns - time.time_ns()) < 30e9


def test_corrupted_stream_recovers_every_valid_frame(sessions, hub):
    session, collector = sessions
    frames = hub_frames(2, 300, indices=range(4))
    rng = np.random.default_rng(3)
    chunks, intact = [], 0
    for k, frame in enumerate(frames):
        data = bytearray(protocol.encode_frame(*frame))
        damage = 0 if k in (0, len(frames) - 1) else int(rng.integers(0, 5))
        if damage == 1:
            bit = int(rng.integers(16, 8 * len(data)))
            data[bit // 8] ^= 1 << (bit % 8)
        elif damage == 2:
            data = data[: int(rng.integers(1, len(data) - 1))]
        elif damage == 3:
            data[2] = 7  # a version this host does not know
        else:
            intact += 1
        chunks.append(bytes(data))
        if rng.random() < 0.4:
            chunks.append(rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8).tobytes())
    with Running(session, hub.link, collector):
        hub.write_paced(chunks, pause_s=0.0005)
        assert collector.wait_for(lambda c: c.count() == intact * 4)
        assert collector.wait_for(lambda c: c.statuses[-1].sensors and c.statuses[-1].sensors[0].received == intact)
    status = collector.statuses[-1]
    assert status.source == f"serial:{hub.link}"
    assert any(e.startswith("link damage:") and "bad CRC" in e for e in collector.events())
    for health in status.sensors:
        assert health.dropped == len(frames) - intact  # every lost frame is a sequence gap
        assert health.crc_errors > 0
    for segment in SEGMENTS[:4]:
        seqs = [s.seq for s in collector.samples[segment]]
        assert seqs == sorted(set(seqs)) and seqs[-1] == len(frames) - 1


def test_text_lines_six_axis_fewer_sensors_and_a_mapping(sessions, hub):
    session, collector = sessions
    mapping = {7: "head", 2: "hand_l"}
    lines = [b"# hub firmware 0.3, text mode\n"]
    for k in range(20):
        t_us = 1000 + 10_000 * k
        lines.append(protocol.encode_line(t_us, 7, (0.1, 0.2, 0.3, 0.0, 0.0, 9.81, 20.0, 30.0, -40.0)))
        lines.append(protocol.encode_line(t_us, 2, (k, 0.0, 0.0, 0.0, 9.81, 0.0, 0, 0, 0), mag_valid=False))
        lines.append(protocol.encode_line(t_us, 9, tuple(range(9))))  # not on the suit
    with Running(session, hub.link, collector, mapping=mapping):
        hub.write_paced(lines)
        assert collector.wait_for(lambda c: c.count() == 40)
        assert collector.wait_for(lambda c: any("hub index 9" in e for e in c.events()))
        assert collector.wait_for(lambda c: len(c.statuses[-1].sensors) == 2)
    assert set(collector.samples) == {"head", "hand_l"}
    hand = collector.samples["hand_l"]
    assert all(s.mag is None and s.flags & protocol.FLAG_MAG_INVALID for s in hand)
    assert [s.gyr[0] for s in hand] == list(range(20)) and all(s.sensor == 2 for s in hand)
    head = collector.samples["head"]
    assert head[0].mag == pytest.approx((20.0, 30.0, -40.0)) and head[0].sensor == 7
    assert {(h.sensor, h.segment) for h in collector.statuses[-1].sensors} == {(2, "hand_l"), (7, "head")}


def test_wrap_of_the_u32_hub_time(sessions, hub):
    session, collector = sessions
    frames = hub_frames(4, 12, indices=[0], start_us=2**32 - 55_000, start_seq=2**16 - 5)
    assert frames[-1][0] < frames[0][0]  # the hub time wrapped
    with Running(session, hub.link, collector):
        hub.write_paced(encoded(frames))
        assert collector.wait_for(lambda c: c.count() == 12)
    t_ns = [s.t_ns for s in collector.samples["pelvis"]]
    assert set(np.diff(t_ns)) == {10_000_000}
    assert [s.seq for s in collector.samples["pelvis"]] == list(range(12))  # u16 wrap is no drop


def test_unplug_and_replug_resumes_without_duplicates(sessions, hub):
    session, collector = sessions
    frames = hub_frames(5, 400, indices=range(3))
    with Running(session, hub.link, collector):
        hub.write_paced(encoded(frames[:20])).join()
        assert collector.wait_for(lambda c: c.count() == 20 * 3)
        hub.unplug()
        assert collector.wait_for(lambda c: any("lost" in e for e in c.events()))
        assert collector.wait_for(lambda c: any(h.silent for h in c.statuses[-1].sensors))
        hub.plug()
        assert collector.wait_for(lambda c: any("reconnected" in e for e in c.events()))
        # The hub repeats its last 5 frames after the replug, then streams on at 100 Hz.
        writer = hub.write_paced(encoded(frames[15:]), pause_s=0.01)
        assert collector.wait_for(lambda c: c.count() >= 50 * 3)
        assert collector.wait_for(lambda c: any("is back" in e for e in c.events()))
        assert collector.wait_for(lambda c: not any(h.silent for h in c.statuses[-1].sensors))
        writer.join()
        assert collector.wait_for(lambda c: c.count() == 400 * 3)
    for segment in SEGMENTS[:3]:
        samples = collector.samples[segment]
        assert [s.seq for s in samples] == list(range(400))
        assert len({s.t_ns for s in samples}) == 400


def test_a_silent_sensor_is_reported_within_one_second(sessions, hub):
    session, collector = sessions
    with Running(session, hub.link, collector):
        writer_stop = threading.Event()
        went_quiet: list[float] = []

        def stream() -> None:
            k = 0
            while not writer_stop.is_set():
                indices = [0, 1, 2] if k < 50 else [0, 2]  # sensor 1 stops after 0.5 s
                if k == 50:
                    went_quiet.append(time.monotonic())
                (frame,) = hub_frames(k, 1, indices=indices, start_us=k * 10_000, start_seq=k)
                os.write(hub.master, protocol.encode_frame(*frame))
                k += 1
                time.sleep(0.01)

        writer = threading.Thread(target=stream, daemon=True)
        writer.start()
        try:
            assert collector.wait_for(lambda c: "torso" in c.samples)

            def torso_silent(c: Collector) -> bool:
                rows = {h.segment: h for h in c.statuses[-1].sensors}
                return "torso" in rows and rows["torso"].silent

            assert collector.wait_for(torso_silent, timeout=5.0)
            reported = time.monotonic()
            rows = {h.segment: h for h in collector.statuses[-1].sensors}
        finally:
            writer_stop.set()
            writer.join()
    assert reported - went_quiet[0] <= 1.1  # 1 s, plus scheduling slack on a busy machine
    assert not rows["pelvis"].silent and not rows["head"].silent
    assert rows["pelvis"].rate_hz > 50


def test_a_missing_port_is_a_user_error(sessions, tmp_path):
    session, _ = sessions
    spec = parse_source_spec(f"serial:{tmp_path / 'nothing'}")
    with pytest.raises(UserError, match="does not exist"):
        run_acquisition(session, spec, ["suit0"], 100.0, 0, threading.Event())


def test_a_port_in_use_by_another_reader_is_a_user_error(sessions, hub):
    import serial

    session, _ = sessions
    other = serial.Serial(hub.link, 921600, exclusive=True)
    try:
        with pytest.raises(UserError, match=f"cannot open serial port {hub.link}"):
            run_acquisition(session, parse_source_spec(f"serial:{hub.link}"), ["suit0"], 100.0, 0, threading.Event())
    finally:
        other.close()


# ---- the decoder without a port ----


def test_hub_clock_unwraps_and_survives_a_hub_restart():
    clock = HubClock()
    wall = 1_700_000_000_000_000_000
    first = clock.to_ns(2**32 - 10, wall)
    assert first == wall
    assert clock.to_ns(5, wall) == wall + 15_000  # wrapped: 15 us later
    assert clock.to_ns(3, wall) == wall + 13_000  # a little behind: kept as is
    assert clock.to_ns(5_000_005, wall) == wall + 5_000_015_000
    # A restarted hub starts its clock near 0 again: continue after the newest sample.
    restarted = clock.to_ns(100, wall)
    assert restarted > wall + 5_000_015_000 and clock.resets == 1
    assert clock.to_ns(1100, wall) == restarted + 1_000_000


def test_decoder_counts_drops_duplicates_and_unmapped():
    decoder = HubDecoder({0: "pelvis", 1: "torso"})
    frames = [Frame(10_000 * k, k, protocol.records_array([0, 1, 5], 0, np.zeros((3, 3)), np.zeros((3, 3)), None))
              for k in (0, 1, 4, 4, 5)]
    out = decoder.decode(frames, wall_ns=0)
    pelvis = [d for d in out if d.segment == "pelvis"]
    assert [d.sample.seq for d in pelvis] == [0, 1, 4, 5]
    assert [d.dropped for d in pelvis] == [0, 0, 2, 0]
    assert decoder.duplicates == 2 and decoder.unmapped == {5: 5}
    lines = [Line(1000 * k, 0, (0.0,) * 9, 0) for k in (100, 101, 102, 103, 106, 107)]
    text = [d for d in HubDecoder({0: "pelvis"}).decode(lines, wall_ns=0)]
    assert [d.dropped for d in text] == [0, 0, 0, 0, 2, 0]


def test_a_stream_of_garbage_is_said_in_the_log_with_a_baud_hint(sessions, hub, caplog):
    """A wrong baud rate delivers only garbage: a headless run's log must say so, not stay quiet."""
    import logging

    session, collector = sessions
    rng = np.random.default_rng(11)
    garbage = [rng.integers(0, 256, 200, dtype=np.uint8).tobytes().replace(b"\xa5", b"\x00") for _ in range(50)]
    caplog.set_level(logging.WARNING, logger="margsuit.serial")
    with Running(session, hub.link, collector):
        hub.write_paced(garbage, pause_s=0.01).join()
        assert collector.wait_for(lambda c: any(e.startswith("link damage:") for e in c.events()))
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not any("link damage" in r.getMessage() for r in caplog.records):
            time.sleep(0.05)
    messages_logged = [r.getMessage() for r in caplog.records if "link damage" in r.getMessage()]
    assert messages_logged and "bytes skipped" in messages_logged[0] and "921600 baud" in messages_logged[0], messages_logged
    assert collector.count() == 0


def test_an_unmapped_hub_index_and_a_silent_port_are_said_in_the_log(sessions, hub, caplog):
    import logging

    session, collector = sessions
    caplog.set_level(logging.WARNING, logger="margsuit.serial")
    with Running(session, hub.link, collector, mapping={0: "pelvis"}):
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and not any("no data" in r.getMessage() for r in caplog.records):
            time.sleep(0.05)
        hub.write_paced(encoded(hub_frames(6, 5, indices=[0, 9])))
        assert collector.wait_for(lambda c: c.count() == 5)
        while time.monotonic() < deadline and not any("hub index 9" in r.getMessage() for r in caplog.records):
            time.sleep(0.05)
    logged = [r.getMessage() for r in caplog.records]
    assert any("no data received" in m for m in logged), logged
    assert sum("hub index 9 is not mapped" in m for m in logged) == 1, logged
