"""A suit's publishers on the bus (imu, truth and status per segment) and its status messages,
shared by every source (simulator, serial hub, replay)."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from margsuit.server.acquisition.health import SensorHealthTracker
from margsuit.server.transport import bus, messages

log = logging.getLogger("margsuit.acquisition")

STATUS_PERIOD_S = 0.5  # s, 2 Hz status


@dataclass
class SuitChannels:
    suit: str
    imu: list
    truth: list
    status: object
    health: SensorHealthTracker
    status_seq: int = 0
    truth_wanted: list = field(default_factory=list)  # per segment: a subscriber matches its truth key
    listeners: list = field(default_factory=list)


def declare_channels(session, suit: str, segments: dict[int, str], truth: bool) -> SuitChannels:
    names = [segments[i] for i in sorted(segments)]
    channels = SuitChannels(
        suit=suit,
        imu=[bus.publisher(session, bus.imu_key(suit, name)) for name in names],
        truth=[bus.publisher(session, bus.truth_key(suit, name)) for name in names] if truth else [],
        status=bus.publisher(session, bus.status_key(suit)),
        health=SensorHealthTracker(dict(segments)),
    )
    # Truth is encoded and sent only while someone subscribes to it (the viewer, a recording).
    channels.truth_wanted = [publisher.matching_status.matching for publisher in channels.truth]
    for index, publisher in enumerate(channels.truth):
        def on_matching(matching: bool, _index=index) -> None:
            channels.truth_wanted[_index] = matching

        channels.listeners.append(bus.matching_listener(publisher, on_matching))
    return channels


def publish_status(channels: SuitChannels, source: str, events: list[str] = (), now: float | None = None) -> None:
    rows, health_events = channels.health.snapshot(now)
    status = messages.Status(
        t_ns=time.time_ns(), seq=channels.status_seq, source=source, sensors=rows,
        events=[*events, *health_events],
    )
    channels.status_seq += 1
    channels.status.put(messages.encode(status))
    for event in health_events:
        log.info("%s: %s", channels.suit, event)


def undeclare(channels: list[SuitChannels]) -> None:
    for suit in channels:
        for publisher in (*suit.listeners, *suit.imu, *suit.truth, suit.status):
            try:
                publisher.undeclare()
            except Exception:  # the session may be closing already
                pass
