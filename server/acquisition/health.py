"""Per-sensor health for ``margsuit/<suit>/status``: rate, drops, CRC errors, saturation, silence.

``SensorHealthTracker`` takes counts cheaply (plain ints per sensor, one clock reading per
batch) and turns them into ``messages.SensorHealth`` rows on ``snapshot``. The rate is the
number of samples over the last RATE_WINDOW snapshot intervals (about 2 s at 2 Hz status). A sensor is
silent when nothing came for ``SILENT_AFTER_S``; at 2 Hz status that is reported within 1 s.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

from margsuit.server.transport import messages

SILENT_AFTER_S = 0.4  # s without a sample before a sensor is reported silent (+ <= 0.5 s to the next status)
RATE_WINDOW = 4  # snapshot intervals the rate is averaged over
SATURATION_FLAGS = messages.FLAG_GYR_SATURATED | messages.FLAG_ACC_SATURATED


@dataclass
class _Counts:
    segment: str
    received: int = 0
    dropped: int = 0
    saturated: int = 0
    last_seen: float | None = None  # monotonic s
    history: deque = field(default_factory=lambda: deque(maxlen=RATE_WINDOW + 1))  # (time, received)
    rate_hz: float = 0.0
    silent: bool = False


@dataclass
class SensorHealthTracker:
    """Counts per hub index; ``snapshot`` returns the SensorHealth list and silence events."""

    segments: dict[int, str]  # hub index -> segment name
    listed_before_seen: bool = True  # False: a sensor is listed only once it has sent a sample
    crc_errors: int = 0  # link-wide: a corrupt frame cannot be blamed on one sensor
    _counts: dict[int, _Counts] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._counts = {index: _Counts(segment) for index, segment in self.segments.items()}

    def received(self, index: int, count: int = 1, now: float | None = None) -> None:
        counts = self._counts[index]
        counts.received += count
        counts.last_seen = time.monotonic() if now is None else now

    def received_all(self, count: int, now: float) -> None:
        """Every known sensor delivered ``count`` samples (the simulator's case)."""
        for counts in self._counts.values():
            counts.received += count
            counts.last_seen = now

    def dropped(self, index: int, count: int) -> None:
        self._counts[index].dropped += count

    def saturated(self, index: int, count: int = 1) -> None:
        self._counts[index].saturated += count

    def snapshot(self, now: float | None = None) -> tuple[list[messages.SensorHealth], list[str]]:
        """Health rows (by hub index) and events such as "hand_l went silent"."""
        now = time.monotonic() if now is None else now
        rows: list[messages.SensorHealth] = []
        events: list[str] = []
        for index in sorted(self._counts):
            counts = self._counts[index]
            counts.history.append((now, counts.received))
            (then, received_then) = counts.history[0]
            if now > then:
                counts.rate_hz = (counts.received - received_then) / (now - then)
            if counts.last_seen is None and not self.listed_before_seen:
                continue
            age = 0.0 if counts.last_seen is None else now - counts.last_seen
            silent = counts.last_seen is not None and age > SILENT_AFTER_S
            if silent and not counts.silent:
                events.append(f"{counts.segment} (sensor {index}) went silent")
            elif counts.silent and not silent:
                events.append(f"{counts.segment} (sensor {index}) is back")
            counts.silent = silent
            rows.append(
                messages.SensorHealth(
                    segment=counts.segment,
                    sensor=index,
                    rate_hz=round(counts.rate_hz, 2),
                    received=counts.received,
                    dropped=counts.dropped,
                    crc_errors=self.crc_errors,
                    saturated=counts.saturated,
                    last_seen_s=round(max(age, 0.0), 3),
                    silent=silent,
                )
            )
        return rows, events
