"""``margsuit emulate PORT --source sim|FILE``: a hub emulator writing the wire protocol.

PORT is a serial device (written with pyserial), ``pty`` (a new pseudo-terminal whose
path is printed) or ``pty:LINK`` (the same, plus a symlink LINK to it, so that
``margsuit run --source serial:LINK`` finds it at a fixed path). The samples come from the
simulator (``sim``, or ``sim:raw`` with uncalibrated sensors, optionally starting with the
sensor-calibration routine that ``margsuit calibrate-sensors --source serial:LINK`` guides) or from a file: an ``.npz`` in the layout of the 16-IMU full-body recording
(``t``, ``<segment>.gyr``, ``<segment>.acc``, optional ``<segment>.mag``; qmt segment names
are mapped onto ours), a ``.csv`` of one sensor in the ``estimate`` format
(``time_s,gx,gy,gz,ax,ay,az,mx,my,mz``) or a margsuit ``.mcap`` recording (the raw imu
streams of its first suit). Like a real UART, a full pseudo-terminal drops
frames rather than blocking the hub.
"""

from __future__ import annotations

import csv
import errno
import logging
import os
import select
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from margsuit.server.acquisition import protocol
from margsuit.skeleton.segments import INDEX, SEGMENTS

from margsuit.errors import UserError

log = logging.getLogger("margsuit.emulate")

READER_SETTLE_S = 0.2  # s between a reader opening the pty and the first byte sent
LINGER_S = 0.5  # s the port stays open after the last byte

# Segment names of the qmt full-body example -> ours (lower_back has no segment of its own).
QMT_SEGMENTS = {
    "hip": "pelvis", "upper_back": "torso", "head": "head",
    "upper_arm_left": "upper_arm_l", "forearm_left": "forearm_l", "hand_left": "hand_l",
    "upper_arm_right": "upper_arm_r", "forearm_right": "forearm_r", "hand_right": "hand_r",
    "upper_leg_left": "thigh_l", "lower_leg_left": "shank_l", "foot_left": "foot_l",
    "upper_leg_right": "thigh_r", "lower_leg_right": "shank_r", "foot_right": "foot_r",
}


@dataclass(frozen=True)
class HubSample:
    """One hub sample: the time and the records of every sensor at it."""

    t_s: float
    records: np.ndarray  # protocol.RECORD_DTYPE


def simulated_samples(rate_hz: float, seed: int, segments: list[str], six_axis: bool, raw: bool = False,
                      calibration_routine: bool = False) -> Iterator[HubSample]:
    """The simulator's samples; ``raw``: sim:raw sensors; ``calibration_routine``: the sensor-calibration
    routine (still, then every sensor turned through all orientations) before the walking program."""
    from margsuit.server.acquisition.simulator import Simulator, SimulatorParams

    params = SimulatorParams(rate_hz=rate_hz, raw=raw, calibration_turns="all" if calibration_routine else None)
    simulator = Simulator(params, seed=seed)
    indices = np.array([INDEX[name] for name in segments])
    flags_extra = protocol.FLAG_MAG_INVALID if six_axis else 0
    block_size = max(1, round(rate_hz * 0.5))
    while True:
        block = simulator.next_block(block_size)
        for row in range(block_size):
            records = protocol.records_array(
                indices, block.flags[row, indices] | flags_extra,
                block.gyr[row, indices], block.acc[row, indices], None if six_axis else block.mag[row, indices],
            )
            yield HubSample(float(block.t_s[row]), records)


def file_samples(path: Path, segments: list[str], index: int) -> tuple[list[HubSample], float]:
    """All samples of an .npz or .csv file, and its sample rate (Hz)."""
    if not path.is_file():
        raise UserError(f"emulator source {path} is not a file (expected sim, FILE.npz, FILE.csv or FILE.mcap)")
    if path.suffix == ".npz":
        return _npz_samples(path, segments)
    if path.suffix == ".csv":
        return _csv_samples(path, index)
    if path.suffix == ".mcap":
        return _mcap_samples(path, segments)
    raise UserError(f"emulator source {path}: unknown file type {path.suffix!r} (expected .npz, .csv or .mcap)")


def _npz_samples(path: Path, segments: list[str]) -> tuple[list[HubSample], float]:
    try:
        data = np.load(path)
        keys = set(data.files)
    except (OSError, ValueError) as error:
        raise UserError(f"cannot read {path}: {error}") from None
    names = {ours: theirs for theirs, ours in QMT_SEGMENTS.items()}
    for name in SEGMENTS:
        names.setdefault(name, name)
    present = [s for s in segments if f"{names[s]}.gyr" in keys or f"{s}.gyr" in keys]
    if "t" not in keys or not present:
        raise UserError(f"{path} holds no 't' and '<segment>.gyr'/'.acc' arrays of a known segment")
    t_s = np.asarray(data["t"], dtype=float)
    count = len(t_s)
    gyr = np.zeros((count, len(present), 3))
    acc = np.zeros_like(gyr)
    mag = np.zeros_like(gyr)
    flags = np.zeros(len(present), dtype=np.int64)
    for k, segment in enumerate(present):
        key = names[segment] if f"{names[segment]}.gyr" in keys else segment
        gyr[:, k] = data[f"{key}.gyr"]
        acc[:, k] = data[f"{key}.acc"]
        if f"{key}.mag" in keys:
            mag[:, k] = data[f"{key}.mag"]
        else:
            flags[k] = protocol.FLAG_MAG_INVALID
    indices = np.array([INDEX[s] for s in present])
    samples = [HubSample(float(t_s[i] - t_s[0]), protocol.records_array(indices, flags, gyr[i], acc[i], mag[i]))
               for i in range(count)]
    return samples, 1.0 / float(np.median(np.diff(t_s)))


def _mcap_samples(path: Path, segments: list[str]) -> tuple[list[HubSample], float]:
    """The raw imu samples of the first suit of a margsuit recording, one hub sample per t_ns."""
    from margsuit.server.recording.mcap_io import decode_json, open_recording
    from margsuit.server.transport import messages

    wanted = set(segments)
    rows: dict[int, list[tuple[int, int, list[float]]]] = {}
    suit = None
    with open_recording(path) as recording:
        for message in recording.messages(topics=lambda topic: "/imu/" in topic):
            sample = decode_json(message)
            key_suit, _, segment = messages.stream_of_key(message.topic)
            suit = suit or key_suit
            if key_suit != suit or segment not in wanted or not isinstance(sample, messages.ImuSample):
                continue
            mag = sample.mag if sample.mag is not None else (0.0, 0.0, 0.0)
            flags = sample.flags | (protocol.FLAG_MAG_INVALID if sample.mag is None else 0)
            rows.setdefault(sample.t_ns, []).append((INDEX[segment], flags, [*sample.gyr, *sample.acc, *mag]))
    if len(rows) < 2:
        raise UserError(f"{path} holds fewer than two imu samples (margsuit/<suit>/imu/<segment>)")
    times = np.array(sorted(rows))
    samples = []
    for t_ns in times:
        index, flags, values = zip(*rows[t_ns])
        values = np.array(values)
        records = protocol.records_array(list(index), list(flags), values[:, 0:3], values[:, 3:6], values[:, 6:9])
        samples.append(HubSample((int(t_ns) - int(times[0])) / 1e9, records))
    log.info("%s: %d hub samples of %s", path, len(samples), suit)
    return samples, 1e9 / float(np.median(np.diff(times)))


def _csv_samples(path: Path, index: int) -> tuple[list[HubSample], float]:
    columns = ["time_s", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz"]
    samples = []
    try:
        with open(path, newline="") as file:
            reader = csv.DictReader(file)
            missing = set(columns[:7]) - set(reader.fieldnames or [])
            if missing:
                raise UserError(f"{path}: missing columns {', '.join(sorted(missing))} (expected {','.join(columns)})")
            for line, row in enumerate(reader, start=2):
                try:
                    numbers = [float(row[c]) for c in columns[:7]]
                    mag_text = [row.get(c) or "" for c in columns[7:]]
                    six_axis = not any(v.strip() for v in mag_text)
                    mag = [0.0, 0.0, 0.0] if six_axis else [float(v) for v in mag_text]
                except ValueError:
                    raise UserError(f"{path}:{line}: not a number in {row}") from None
                flags = protocol.FLAG_MAG_INVALID if six_axis else 0
                records = protocol.records_array([index], flags, [numbers[1:4]], [numbers[4:7]], [mag])
                samples.append(HubSample(numbers[0], records))
    except OSError as error:
        raise UserError(f"cannot read {path}: {error.strerror}") from None
    if len(samples) < 2:
        raise UserError(f"{path} holds fewer than two samples")
    times = np.array([s.t_s for s in samples])
    return [HubSample(s.t_s - times[0], s.records) for s in samples], 1.0 / float(np.median(np.diff(times)))


class PortWriter:
    """Writes to a serial device, or to the master side of a pseudo-terminal (dropping when full)."""

    def __init__(self, port: str, baud: int) -> None:
        self.dropped = 0
        self.written = 0
        self.link: str | None = None
        self._serial = None
        self._master = None
        if port == "pty" or port.startswith("pty:"):
            self._master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(self._master, False)
            self.path = os.ttyname(slave)
            # Without our own slave descriptor the master polls POLLHUP until a reader opens it.
            os.close(slave)
            if port.startswith("pty:"):
                self.link = port[4:]
                if os.path.lexists(self.link):
                    if not os.path.islink(self.link):
                        raise UserError(f"{self.link} exists and is not a symlink: not replacing it")
                    os.unlink(self.link)
                try:
                    os.symlink(self.path, self.link)
                except OSError as error:
                    os.close(self._master)
                    raise UserError(f"cannot create the link {self.link}: {error.strerror}") from None
        else:
            import serial

            try:
                self._serial = serial.Serial(port, baud, write_timeout=1.0)
            except (serial.SerialException, OSError) as error:
                raise UserError(f"cannot open serial port {port}: {error}") from None
            self.path = port

    @property
    def is_pty(self) -> bool:
        return self._master is not None

    def wait_for_reader(self, stop: threading.Event, settle_s: float = READER_SETTLE_S) -> bool:
        """Block until someone opens the pseudo-terminal (True), or stop is set (False)."""
        poll = select.poll()
        poll.register(self._master, select.POLLOUT)
        while not stop.is_set():
            if not any(event & select.POLLHUP for _, event in poll.poll(0)):
                # A reader flushes its input right after opening (pyserial does): let it.
                return not stop.wait(settle_s)
            stop.wait(0.02)
        return False

    def write(self, data: bytes) -> None:
        if self._serial is not None:
            import serial

            try:
                self._serial.write(data)
            except serial.SerialTimeoutException:
                self.dropped += 1
                return
            self.written += 1
            return
        try:
            sent = os.write(self._master, data)
        except OSError as error:
            if error.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                self.dropped += 1  # nobody reads: the hub's UART does not wait
                return
            raise
        if sent < len(data):  # a torn frame, as on a real overflowing link
            self.dropped += 1
        else:
            self.written += 1

    def close(self) -> None:
        if self._serial is not None:
            self._serial.close()
        if self._master is not None:
            os.close(self._master)
        if self.link is not None and os.path.islink(self.link):
            os.unlink(self.link)


def emulate(writer: PortWriter, samples, rate_hz: float, text: bool, stop: threading.Event,
            duration_s: float | None = None, loop: bool = False) -> int:
    """Write samples paced at their times; returns the number of hub samples sent."""
    sequence = 0
    start = time.monotonic()
    offset_s = 0.0  # time added on each loop of a file
    sent = 0
    while True:
        last_t = 0.0
        for sample in samples:
            t_s = sample.t_s + offset_s
            if duration_s is not None and t_s >= duration_s:
                return sent
            delay = start + t_s - time.monotonic()
            if delay > 0 and stop.wait(delay):
                return sent
            if stop.is_set():
                return sent
            hub_time_us = int(round(t_s * 1e6))
            if text:
                records = sample.records
                data = b"".join(
                    protocol.encode_line(hub_time_us, int(r["index"]), r["values"].tolist(),
                                         mag_valid=not r["flags"] & protocol.FLAG_MAG_INVALID)
                    for r in records
                )
            else:
                data = protocol.encode_frame(hub_time_us, sequence, sample.records)
            writer.write(data)
            sequence += 1
            sent += 1
            last_t = sample.t_s
        if not loop:
            return sent
        offset_s += last_t + 1.0 / rate_hz
