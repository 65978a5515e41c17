"""The serial hub: pyserial reader with unplug/replug, and hub frames -> ImuSamples.

``SerialReader`` yields the bytes of a port; when the device goes away (a read raises
SerialException, or the path vanishes) it reports it, retries with a doubling backoff and
resumes when the device comes back at the same path. ``HubDecoder`` turns parsed frames and
lines into ImuSamples: the wrapping u32 hub time becomes int-ns sensor time (anchored on the
wall clock at the first sample), frame sequence gaps count as drops, and a sample not newer
than the last one of its sensor is dropped as a duplicate when it repeats one received before
(a hub repeats its last frames after a replug); a new one behind its sensor's last sample is a
restarted hub, whose clock starts again near 0 (even less than HUB_RESET_US back).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import os
import stat
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import serial
from margsuit.server.acquisition.health import SATURATION_FLAGS
from margsuit.server.acquisition.protocol import (
    FLAG_MAG_INVALID,
    Frame,
    Line,
    ParserCounters,
    StreamParser,
)
from margsuit.server.transport import messages

from margsuit.errors import UserError

log = logging.getLogger("margsuit.serial")

READ_TIMEOUT_S = 0.05  # s, longest a read blocks, so that stop and status are checked
BACKOFF_START_S = 0.1  # s, first wait before reopening a lost port
BACKOFF_MAX_S = 2.0  # s, longest wait between reopen attempts
HUB_RESET_US = 1_000_000  # us: hub time going back more than this is a hub restart (less: see HubDecoder)
RECENT_ITEMS = 4096  # frames and lines remembered to tell a repeat from a restarted hub
DAMAGE_LOG_S = 5.0  # s, link damage is logged when first seen, then at most this often (status has it at 2 Hz)
NO_DATA_S = 3.0  # s of an open port without a byte before the log says so


@dataclass
class HubClock:
    """Unwraps the u32 microsecond hub time into int-ns sensor time."""

    _anchor_ns: int | None = None  # sensor time of unwrapped hub time 0
    _last_us: int = 0
    _unwrapped_us: int = 0
    _newest_ns: int = 0
    resets: int = 0

    def to_ns(self, hub_time_us: int, wall_ns: int) -> int:
        if self._anchor_ns is None:
            return self._restart(hub_time_us, wall_ns)
        delta = (hub_time_us - self._last_us) & 0xFFFFFFFF
        if delta >= 0x80000000:  # behind the last time
            delta -= 0x100000000
            if -delta > HUB_RESET_US:
                self.resets += 1
                return self._restart(hub_time_us, wall_ns)
        self._unwrapped_us += delta
        self._last_us = hub_time_us
        t_ns = self._anchor_ns + self._unwrapped_us * 1000
        self._newest_ns = max(self._newest_ns, t_ns)
        return t_ns

    def restart(self, hub_time_us: int, wall_ns: int) -> int:
        """A hub restart that the time alone did not show (it went back less than HUB_RESET_US)."""
        self.resets += 1
        return self._restart(hub_time_us, wall_ns)

    def _restart(self, hub_time_us: int, wall_ns: int) -> int:
        # A restarted hub continues after everything already published.
        start_ns = max(wall_ns, self._newest_ns + 1000)
        self._anchor_ns = start_ns - hub_time_us * 1000
        self._unwrapped_us = hub_time_us
        self._last_us = hub_time_us
        self._newest_ns = start_ns
        return start_ns


@dataclass
class _SensorTrack:
    last_t_ns: int = -1
    last_frame_sequence: int | None = None
    seq: int = -1
    interval_ns: float = 0.0  # running estimate of the sample interval (text lines)


@dataclass
class DecodedSample:
    index: int  # hub index
    segment: str
    sample: messages.ImuSample
    dropped: int  # samples of this sensor lost just before this one


@dataclass
class HubDecoder:
    """Frames and lines -> DecodedSamples, with drops, duplicates and unmapped indices counted."""

    mapping: dict[int, str]  # hub index -> segment
    clock: HubClock = field(default_factory=HubClock)
    duplicates: int = 0
    unmapped: dict[int, int] = field(default_factory=dict)  # hub index -> samples ignored
    _tracks: dict[int, _SensorTrack] = field(default_factory=dict)
    _recent: collections.OrderedDict = field(default_factory=collections.OrderedDict)  # items seen lately

    def decode(self, items: list[Frame | Line], wall_ns: int | None = None) -> list[DecodedSample]:
        wall_ns = time.time_ns() if wall_ns is None else wall_ns
        out: list[DecodedSample] = []
        for item in items:
            t_ns = self.clock.to_ns(item.hub_time_us, wall_ns)
            # Behind its sensors' last samples: a repeat of an item already received is a duplicate
            # (dropped below); anything else comes from a restarted hub, whose clock went back less
            # than HUB_RESET_US (it restarted within a second of starting): before, its samples were
            # all dropped as duplicates until its time passed the old one, up to a second of them.
            fingerprint = _fingerprint(item)
            if fingerprint not in self._recent and self._behind(item, t_ns):
                t_ns = self.clock.restart(item.hub_time_us, wall_ns)
            self._recent[fingerprint] = None
            if len(self._recent) > RECENT_ITEMS:
                self._recent.popitem(last=False)
            if isinstance(item, Frame):
                records = item.records
                values = records["values"].tolist()
                for index, flags, row in zip(records["index"].tolist(), records["flags"].tolist(), values):
                    self._take(out, index, flags, row, t_ns, item.sequence)
            else:
                self._take(out, item.index, item.flags, item.values, t_ns, None)
        return out

    def _behind(self, item: Frame | Line, t_ns: int) -> bool:
        indices = item.records["index"].tolist() if isinstance(item, Frame) else [item.index]
        return any(track.last_t_ns >= t_ns for index in indices if (track := self._tracks.get(index)) is not None)

    def _take(self, out, index, flags, row, t_ns, frame_sequence) -> None:
        segment = self.mapping.get(index)
        if segment is None:
            self.unmapped[index] = self.unmapped.get(index, 0) + 1
            return
        track = self._tracks.get(index)
        if track is None:
            track = self._tracks[index] = _SensorTrack()
        if t_ns <= track.last_t_ns:
            self.duplicates += 1
            return
        dropped = 0
        if frame_sequence is not None:
            if track.last_frame_sequence is not None:
                gap = (frame_sequence - track.last_frame_sequence) & 0xFFFF
                if 1 < gap < 0x8000:
                    dropped = gap - 1
            track.last_frame_sequence = frame_sequence
        elif track.last_t_ns >= 0:
            # Text lines have no sequence: a gap of k intervals means k - 1 lost lines.
            interval = t_ns - track.last_t_ns
            if track.interval_ns > 0 and interval > 1.5 * track.interval_ns:
                dropped = int(round(interval / track.interval_ns)) - 1
            else:
                track.interval_ns = interval if track.interval_ns == 0 else 0.9 * track.interval_ns + 0.1 * interval
        track.last_t_ns = t_ns
        track.seq += 1 + dropped
        mag = None if flags & FLAG_MAG_INVALID else (row[6], row[7], row[8])
        sample = messages.ImuSample(t_ns, track.seq, (row[0], row[1], row[2]), (row[3], row[4], row[5]), mag, flags, index)
        out.append(DecodedSample(index, segment, sample, dropped))


def _fingerprint(item: Frame | Line) -> tuple:
    """What tells a repeated frame or line from a new one: time, sequence or sensor, and the values."""
    if isinstance(item, Frame):
        return (item.hub_time_us, item.sequence, item.records.tobytes())
    return (item.hub_time_us, item.index, item.flags, struct.pack(f"{len(item.values)}d", *item.values))


def check_port(port: str) -> None:
    """UserError unless ``port`` is a character device this user may read and write.

    Checked without opening it: opening a pseudo-terminal tells an emulator that its reader is
    there, and it would start streaming before the run reads.
    """
    try:
        mode = os.stat(port).st_mode
    except FileNotFoundError:
        raise UserError(f"serial port {port} does not exist (is the hub plugged in? try `margsuit emulate pty`)") from None
    except OSError as error:
        raise UserError(f"cannot open serial port {port}: {error.strerror}") from None
    if not stat.S_ISCHR(mode):
        raise UserError(f"{port} is not a serial port (not a character device)")
    if not os.access(port, os.R_OK | os.W_OK):
        raise UserError(f"cannot open serial port {port}: permission denied (is this user in the port's group, "
                        f"e.g. dialout?)")


@dataclass
class SerialReader:
    """Bytes from a serial port, surviving unplug and replug; ``events`` collects what happened."""

    port: str
    baud: int
    stop: threading.Event
    on_event: Callable[[str], None] = lambda text: None
    reconnects: int = 0
    connected: bool = False

    def open_first(self) -> serial.Serial:
        """Open the port once; UserError when it does not exist or cannot be opened."""
        check_port(self.port)
        try:
            return self._open()
        except (serial.SerialException, OSError, ValueError, OverflowError) as error:
            raise UserError(f"cannot open serial port {self.port} at {self.baud} baud: {error}") from None

    def _open(self) -> serial.Serial:
        # exclusive: a second reader on the same port would steal bytes from this one
        port = serial.Serial(self.port, self.baud, timeout=READ_TIMEOUT_S, exclusive=True)
        self.connected = True
        return port

    def chunks(self, port: serial.Serial | None = None) -> Iterator[bytes | None]:
        """Received bytes until stop is set: b"" when quiet for READ_TIMEOUT_S, None when the link broke."""
        backoff = BACKOFF_START_S
        while not self.stop.is_set():
            if port is None:
                try:
                    port = self._open()
                except (serial.SerialException, OSError, ValueError, OverflowError):
                    if self.stop.wait(backoff):
                        return
                    backoff = min(2 * backoff, BACKOFF_MAX_S)
                    yield b""
                    continue
                self.reconnects += 1
                backoff = BACKOFF_START_S
                self.on_event(f"serial port {self.port} reconnected")
            try:
                data = port.read(1)
                if data:
                    waiting = port.in_waiting
                    if waiting:
                        data += port.read(waiting)
                elif not os.path.exists(self.port):
                    raise serial.SerialException("the device path is gone")
            except (serial.SerialException, OSError) as error:
                self.connected = False
                self.on_event(f"serial port {self.port} lost: {error}; retrying")
                try:
                    port.close()
                except (serial.SerialException, OSError):
                    pass
                port = None
                yield None  # tells the caller that buffered partial data is stale
                continue
            yield data
        if port is not None:
            port.close()


def _damage_since(before: ParserCounters, now: ParserCounters) -> str:
    """One line on what the parser skipped since ``before``, or "" when nothing."""
    parts = []
    for name, label in (("crc_errors", "bad CRC or torn frames"), ("bad_versions", "unknown versions"),
                        ("bad_lengths", "bad record counts"), ("bad_lines", "bad text lines"),
                        ("garbage_bytes", "bytes skipped")):
        count = getattr(now, name) - getattr(before, name)
        if count:
            parts.append(f"{count} {label}")
    return "link damage: " + ", ".join(parts) if parts else ""


def run_serial(session, spec, suit: str, mapping: dict[int, str], stop: threading.Event) -> None:
    """Read one hub from ``spec.port`` and publish its samples and status for ``suit``."""
    from margsuit.server.acquisition.channels import (
        STATUS_PERIOD_S,
        declare_channels,
        publish_status,
        undeclare,
    )

    events: list[str] = []

    def on_event(text: str) -> None:
        log.warning("%s", text)
        events.append(text)

    reader = SerialReader(spec.port, spec.baud, stop, on_event)
    port = reader.open_first()
    source = str(spec)
    channels = declare_channels(session, suit, mapping, truth=False)
    channels.health.listed_before_seen = False
    publisher_of = {index: channels.imu[i] for i, index in enumerate(sorted(mapping))}
    parser = StreamParser()
    decoder = HubDecoder(mapping)
    reported_unmapped: set[int] = set()
    reported_counters = dataclasses.replace(parser.counters)
    logged_counters = dataclasses.replace(parser.counters)  # what the log has told of the link damage
    next_damage_log = 0.0
    opened_at = time.monotonic()
    received_bytes = 0
    said_no_data = False
    encode = messages.encode
    health = channels.health
    try:
        events.append(f"reading {spec.port} at {spec.baud} baud")
        publish_status(channels, source, events)
        events.clear()
        next_status = time.monotonic() + STATUS_PERIOD_S
        for data in reader.chunks(port):
            if data is None:
                parser = StreamParser(counters=parser.counters)  # drop the torn tail
            elif data:
                received_bytes += len(data)
                now = time.monotonic()
                for decoded in decoder.decode(parser.feed(data)):
                    publisher_of[decoded.index].put(encode(decoded.sample))
                    health.received(decoded.index, 1, now)
                    if decoded.dropped:
                        health.dropped(decoded.index, decoded.dropped)
                    if decoded.sample.flags & SATURATION_FLAGS:
                        health.saturated(decoded.index)
            now = time.monotonic()
            if now >= next_status:
                next_status = max(next_status + STATUS_PERIOD_S, now)
                health.crc_errors = parser.counters.crc_errors
                damage = _damage_since(reported_counters, parser.counters)
                if damage:
                    events.append(damage)
                reported_counters = dataclasses.replace(parser.counters)
                if now >= next_damage_log:
                    # The status carries it; a headless run's user reads the log (a wrong baud rate is only garbage).
                    damage = _damage_since(logged_counters, parser.counters)
                    if damage:
                        decoded = parser.counters.records - logged_counters.records
                        log.warning("%s: %s%s", spec.port, damage, "" if decoded else
                                    f"; nothing valid decoded: is the hub sending at {spec.baud} baud, the margsuit protocol?")
                        logged_counters = dataclasses.replace(parser.counters)
                        next_damage_log = now + DAMAGE_LOG_S
                if not received_bytes and not said_no_data and now - opened_at >= NO_DATA_S and reader.connected:
                    said_no_data = True
                    log.warning("%s: no data received in %.0f s since it was opened (is the hub on and sending?)",
                                spec.port, now - opened_at)
                for index in decoder.unmapped.keys() - reported_unmapped:
                    reported_unmapped.add(index)
                    events.append(f"hub index {index} is not mapped to a segment: its samples are ignored")
                    log.warning("%s: hub index %d is not mapped to a segment: its samples are ignored (see --mapping)",
                                spec.port, index)
                publish_status(channels, source, events, now=now)
                events.clear()
    finally:
        undeclare([channels])
