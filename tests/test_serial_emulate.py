"""``margsuit emulate``: the hub emulator as a real process on a pseudo-terminal, read back over serial."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

from margsuit.server.transport import bus, messages
from margsuit.server.acquisition.service import parse_source_spec, run_acquisition

WAIT_S = 15.0


class Collector:
    def __init__(self) -> None:
        self.condition = threading.Condition()
        self.samples: dict[str, list[messages.ImuSample]] = {}

    def __call__(self, sample) -> None:
        _, stream, segment = messages.stream_of_key(str(sample.key_expr))
        if stream != "imu":
            return
        with self.condition:
            self.samples.setdefault(segment, []).append(messages.decode(messages.ImuSample, sample.payload.to_bytes()))
            self.condition.notify_all()

    def wait_for(self, predicate, timeout: float = WAIT_S) -> bool:
        with self.condition:
            return self.condition.wait_for(lambda: predicate(self), timeout)


def start_emulator(*arguments: str) -> subprocess.Popen:
    process = subprocess.Popen(
        [sys.executable, "-m", "margsuit", "emulate", *arguments],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    banner = process.stdout.readline()  # printed once the port exists
    assert banner.startswith("emulating a hub on"), (banner, process.stderr.read() if process.poll() is not None else "")
    return process


def read_back(link: str, predicate) -> Collector:
    endpoint = bus.free_tcp_endpoint()
    collector = Collector()
    with bus.open_session(listen=[endpoint]) as source, bus.open_session(connect=[endpoint], listen=[]) as sink:
        subscriber = sink.declare_subscriber("margsuit/suit0/**", collector)
        stop = threading.Event()
        thread = threading.Thread(
            target=run_acquisition, args=(source, parse_source_spec(f"serial:{link}"), ["suit0"], 100.0, 0, stop)
        )
        thread.start()
        try:
            assert collector.wait_for(predicate)
        finally:
            stop.set()
            thread.join(timeout=5)
            subscriber.undeclare()
    return collector


def test_emulated_six_axis_simulator_in_text_mode(tmp_path):
    link = str(tmp_path / "hub")
    process = start_emulator(f"pty:{link}", "--segments", "pelvis,head", "--six-axis", "--format", "text")
    try:
        assert os.path.islink(link)
        collector = read_back(link, lambda c: len(c.samples.get("pelvis", [])) >= 50 and len(c.samples.get("head", [])) >= 50)
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
    assert set(collector.samples) == {"pelvis", "head"}
    for segment, index in (("pelvis", 0), ("head", 2)):
        samples = collector.samples[segment]
        assert all(s.mag is None and s.sensor == index for s in samples)
        assert set(np.diff([s.t_ns for s in samples])) == {10_000_000}
        accelerometer = np.array([s.acc for s in samples])
        assert abs(np.linalg.norm(accelerometer, axis=1).mean() - 9.81) < 0.3  # the N-pose at the start
    assert not os.path.lexists(link)  # the emulator removes its link


def test_emulated_csv_file_arrives_unchanged(tmp_path):
    rng = np.random.default_rng(12)
    rows = np.round(rng.normal(size=(40, 9)) * [1, 1, 1, 9.81, 9.81, 9.81, 40, 40, 40], 3)
    csv = tmp_path / "sensor.csv"
    lines = ["time_s,gx,gy,gz,ax,ay,az,mx,my,mz"]
    lines += [",".join([f"{0.02 * k:.2f}"] + [f"{v:g}" for v in row]) for k, row in enumerate(rows)]
    csv.write_text("\n".join(lines) + "\n")
    link = str(tmp_path / "hub")
    # The CSV is sent once the reader is up: --loop repeats it until the reader has 40 samples.
    process = start_emulator(f"pty:{link}", "--source", str(csv), "--index", "3", "--loop")
    try:
        collector = read_back(link, lambda c: len(c.samples.get("upper_arm_l", [])) >= 40)
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
    samples = collector.samples["upper_arm_l"]
    got = np.array([(*s.gyr, *s.acc, *s.mag) for s in samples])
    # Find where the received stream starts in the file, then every value is the file's (as f32).
    start = int(np.argmin(np.abs(rows[:, 0] - got[0, 0])))
    expected = rows[(start + np.arange(len(got))) % len(rows)]
    np.testing.assert_array_equal(np.float32(got), np.float32(expected))
    assert set(np.diff([s.t_ns for s in samples])) == {20_000_000}


def test_emulated_mcap_recording_replays_its_raw_samples(tmp_path):
    """A recording written with the standard mcap writer: its imu samples come back over serial."""
    from mcap.writer import Writer

    path = tmp_path / "take.mcap"
    rng = np.random.default_rng(13)
    recorded = {}
    with open(path, "wb") as file:
        writer = Writer(file)
        writer.start()
        schema = writer.register_schema("margsuit.ImuSample", "jsonschema", messages.schema_of(messages.ImuSample))
        for segment, index in (("torso", 1), ("foot_r", 14)):
            channel = writer.register_channel(f"margsuit/suitR/imu/{segment}", "json", schema)
            recorded[segment] = rng.normal(size=(30, 9)).astype(np.float32).astype(float)
            for k, row in enumerate(recorded[segment].tolist()):
                mag = None if segment == "foot_r" else tuple(row[6:])
                sample = messages.ImuSample(1_000_000_000 + 10_000_000 * k, k, tuple(row[:3]), tuple(row[3:6]), mag, 0, index)
                writer.add_message(channel, log_time=sample.t_ns, data=messages.encode(sample), publish_time=sample.t_ns)
        writer.finish()
    link = str(tmp_path / "hub")
    process = start_emulator(f"pty:{link}", "--source", str(path), "--loop")
    try:
        collector = read_back(link, lambda c: all(len(c.samples.get(s, [])) >= 30 for s in recorded))
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
    for segment, rows in recorded.items():
        samples = collector.samples[segment][:30]
        start = int(np.argmin(np.abs(rows[:, 0] - samples[0].gyr[0])))
        expected = rows[(start + np.arange(len(samples))) % len(rows)]
        np.testing.assert_array_equal([(*s.gyr, *s.acc) for s in samples], expected[:, :6])
        if segment == "foot_r":
            assert all(s.mag is None for s in samples)
        else:
            np.testing.assert_array_equal([s.mag for s in samples], expected[:, 6:])


def test_emulated_real_full_body_recording(tmp_path):
    """Real 6-axis data in the qmt layout: 15 of its 16 IMUs arrive on our segments, unchanged."""
    from pathlib import Path

    from margsuit.server.acquisition.emulate import QMT_SEGMENTS

    excerpt = Path(__file__).parent / "data" / "fullbody_acquisition_excerpt.npz"
    data = np.load(excerpt)
    link = str(tmp_path / "hub")
    process = start_emulator(f"pty:{link}", "--source", str(excerpt))
    try:
        collector = read_back(link, lambda c: len(c.samples) == 15 and all(len(v) == 200 for v in c.samples.values()))
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=10) == 0
    assert set(collector.samples) == set(QMT_SEGMENTS.values())
    for theirs, ours in QMT_SEGMENTS.items():
        samples = collector.samples[ours]
        np.testing.assert_array_equal([s.gyr for s in samples], data[f"{theirs}.gyr"])
        np.testing.assert_array_equal([s.acc for s in samples], data[f"{theirs}.acc"])
        assert all(s.mag is None for s in samples)
    t_ns = np.array([s.t_ns for s in collector.samples["pelvis"]])
    np.testing.assert_allclose(np.diff(t_ns) / 1e9, np.diff(data["t"]), atol=2e-6)


@pytest.mark.parametrize(
    "arguments, message",
    [
        (["pty", "--source", "missing.npz"], "is not a file"),
        (["pty", "--segments", "nose"], "unknown segment"),
        (["/nonexistent/ttyUSB9"], "cannot open serial port"),
        (["pty:/nonexistent/dir/hub"], "cannot create the link"),
    ],
)
def test_emulator_user_errors(arguments, message):
    result = subprocess.run([sys.executable, "-m", "margsuit", "emulate", *arguments], capture_output=True, text=True, timeout=30)
    assert result.returncode == 2
    assert message in result.stderr and "Traceback" not in result.stderr
