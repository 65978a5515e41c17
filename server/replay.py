"""Replay: a recording back on the bus, on its keys, with its recorded timing.

Message m goes out at ``anchor_wall + (m.log_time - anchor_log) / speed``; the anchor is
reset on play, seek and speed changes, so pauses and speed changes never make it race to
catch up. ``speed`` 0 sends as fast as the bus takes it. Commands on
``margsuit/@control/command``: ``play``, ``pause``, ``speed {value}``, ``seek {position_s}``,
``loop {value}``; the position goes out as ``ReplayState`` on ``margsuit/@control/replay``
at ``STATE_HZ``. Control keys and per-suit commands of the recording are not replayed (they
are requests, and would start or stop things in the live session), nor the Foxglove channels.
``reestimate``: only the raw streams go out, orientations and poses are computed here again
(server/reestimate.py), a chunk at a time at speed 0 and a little ahead of the schedule
otherwise (the results depend on the file alone). ``raw_only``: only the raw streams, the
live pool estimates.

The file is read a chunk at a time into plain (log_time, route, data) tuples; the messages
that are due go out together, the clock and the commands are looked at between them. A
key that no subscriber matches (Zenoh's matching status, kept up to date by a listener) is
not put and its message not encoded: nobody would receive it.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import gc
import logging
import math
import os
import threading
import time
from typing import Any

import msgspec

from margsuit.server import bus, messages
from margsuit.server.errors import UserError
from margsuit.server.mcap_io import JSON_ENCODING, McapFile, is_control_key, open_recording
from margsuit.server.reestimate import CALIBRATION
from margsuit.skeleton.segments import INDEX, SEGMENTS

log = logging.getLogger(__name__)

STATE_HZ = 5.0
RAW_STREAMS = frozenset({"imu", "truth", "status", "calibration"})
DERIVED_STREAMS = frozenset({"orientation", "pose"})
STATE_PERIOD_NS = int(1e9 / STATE_HZ)
COMMAND_POLL_S = 0.05  # s, longest wait before commands are looked at again
BURST = 256  # messages sent at speed 0 between two looks at the commands
WINDOW_S = 0.01  # s of wall time re-estimated at once when the replay keeps a schedule
LOOKAHEAD_NS = 50_000_000  # ns, how far ahead of the schedule re-estimation may run


def _stream(topic: str) -> str | None:
    parts = topic.split("/")
    if len(parts) < 3 or parts[0] != "margsuit" or parts[1].startswith("@"):
        return None
    return parts[2]


class _Route:
    """One key the replay publishes on: its publisher, and whether any subscriber matches it now."""

    __slots__ = ("key", "stream", "suit", "index", "publisher", "listener", "heard")

    def __init__(self, session: Any, key: str, stream: str | None = None, suit: str = "", index: int | None = None):
        self.key, self.stream, self.suit, self.index = key, stream, suit, index
        self.heard = False
        self.publisher = bus.publisher(session, key)
        # Zenoh calls this on every change (and soon after, when a subscriber already matches);
        # the status read now covers the messages sent before that first call.
        self.listener = bus.matching_listener(self.publisher, self._on_matching)
        if self.publisher.matching_status.matching:
            self.heard = True

    def _on_matching(self, matching: bool) -> None:
        self.heard = matching

    def close(self) -> None:
        self.listener.undeclare()
        self.publisher.undeclare()


class _Routes(dict):
    """channel id -> route, each made on first use by ``make``; a channel not defined yet is asked again."""

    def __init__(self, make: Any, channels: dict[int, Any]):
        super().__init__()
        self._make, self._channels = make, channels

    def __missing__(self, channel_id: int) -> _Route | None:
        route = self._make(channel_id)
        if channel_id in self._channels:
            self[channel_id] = route
        return route


class Replayer:
    """One replay of one file; ``run(stop)`` until the end (or ``stop``)."""

    def __init__(
        self,
        session: Any,
        path: str,
        speed: float = 1.0,
        loop: bool = False,
        reestimate: bool = False,
        raw_only: bool = False,
        hold_at_end: bool = False,
        filter_name: str | None = None,
        calibration: Any = None,
    ):
        if speed < 0:
            raise UserError(f"--speed must be 0 (as fast as possible) or positive (got {speed})")
        self.session = session
        self.path = path
        self.recording: McapFile = open_recording(path)
        contents = self.recording.contents
        if contents.message_count == 0 or contents.start_time is None:
            self.recording.close()
            raise UserError(f"{path} holds no messages to replay")
        self.start_time: int = contents.start_time
        self.end_time: int = contents.end_time or contents.start_time
        self.speed = float(speed)
        self.loop = loop
        self.playing = True
        self.hold_at_end = hold_at_end
        self.reestimate = reestimate
        self.raw_only = raw_only or reestimate
        self.reestimator = None
        if reestimate:
            from margsuit.server.reestimate import reestimator_for

            self.reestimator = reestimator_for(self.recording, filter_name, calibration)
        self.published = 0  # messages sent out (to the bus, or dropped because no subscriber matched)
        self.unheard = 0  # of those, the ones no subscriber matched
        self.position_ns = 0  # log time of the last message sent, relative to start_time
        self._routes = _Routes(self._route, contents.channels)  # channel id -> route (None: not replayed)
        self._by_key: dict[str, _Route] = {}
        self._outputs: dict[str, tuple[list[_Route | None], _Route]] = {}  # suit -> orientation routes by segment, pose
        self._commands: collections.deque[messages.Command] = collections.deque()
        self._wake = threading.Event()
        self._state_seq = 0
        self._state_publisher = None
        self._command_subscriber = None
        self._chunk_times = [mark.start_time for mark in contents.chunks]
        self._keep: dict[str, bool] = {}
        self._window_ns = 0  # wall time the last re-estimated stretch took
        self.started = time.perf_counter()

    @property
    def duration_s(self) -> float:
        return (self.end_time - self.start_time) * 1e-9

    # -- bus ------------------------------------------------------------------------------

    def __enter__(self) -> Replayer:
        self._state_publisher = bus.publisher(self.session, bus.control_key("replay"))
        self._command_subscriber = self.session.declare_subscriber(bus.control_key("command"), self._on_command)
        # Declare every publisher now: a declaration in the timed loop would delay its message.
        for channel_id in list(self.recording.contents.channels):
            self._routes[channel_id]  # noqa: B018 - made now, out of the timed loop
        if self.reestimator is not None:
            for suit in self.reestimator.expected_segments:
                self._output_routes(suit)
        return self

    def __exit__(self, *_exc: object) -> None:
        if self._command_subscriber is not None:
            self._command_subscriber.undeclare()
        for route in self._by_key.values():
            route.close()
        self._by_key.clear()
        self._routes.clear()
        self._outputs.clear()
        if self._state_publisher is not None:
            self._publish_state()
            self._state_publisher.undeclare()
        self.recording.close()

    def _key_route(self, key: str, stream: str | None = None, suit: str = "", index: int | None = None) -> _Route:
        route = self._by_key.get(key)
        if route is None:
            route = self._by_key[key] = _Route(self.session, key, stream, suit, index)
        return route

    def _route(self, channel_id: int) -> _Route | None:
        """The route of a channel of the file (None: not replayed, or not defined yet)."""
        channel = self.recording.contents.channels.get(channel_id)
        route = None
        if channel is not None and self._wanted(channel.topic, channel.message_encoding):
            parts = channel.topic.split("/")
            index = None
            if self.reestimator is not None:
                if parts[2] == "imu" and len(parts) == 4:
                    index = INDEX.get(parts[3])
                elif parts[2] == "calibration" and len(parts) == 3:
                    index = CALIBRATION
            route = self._key_route(channel.topic, parts[2], parts[1], index)
        if channel is not None:
            self._routes[channel_id] = route
        return route

    def _all_routed(self) -> bool:
        """Every channel of the file has its route (so that the reader may drop the others' messages)."""
        return all(channel_id in self._routes for channel_id in self.recording.contents.channels)

    def _output_routes(self, suit: str) -> tuple[list[_Route | None], _Route]:
        """The orientation routes (by segment index) and the pose route of a re-estimated suit."""
        routes = self._outputs.get(suit)
        if routes is None:
            expected = self.reestimator.expected_segments.get(suit, set()) if self.reestimator is not None else set()
            orientation = [self._key_route(bus.orientation_key(suit, segment)) if i in expected else None for i, segment in enumerate(SEGMENTS)]
            routes = self._outputs[suit] = orientation, self._key_route(bus.pose_key(suit))
        return routes

    def _on_command(self, sample: Any) -> None:
        try:
            command = messages.decode(messages.Command, sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 - a malformed request is logged, never fatal
            log.warning("ignored a malformed command on %s", sample.key_expr)
            return
        if command.action in ("play", "pause", "speed", "seek", "loop"):
            self._commands.append(command)
            self._wake.set()

    def _publish_state(self) -> None:
        if self._state_publisher is None:
            return
        self._state_seq += 1
        state = messages.ReplayState(
            t_ns=time.time_ns(),
            seq=self._state_seq,
            path=self.path,
            position_s=self.position_ns * 1e-9,
            duration_s=self.duration_s,
            playing=self.playing,
            speed=self.speed,
            loop=self.loop,
        )
        self._state_publisher.put(messages.encode(state))

    # -- the loop -------------------------------------------------------------------------

    def _wanted(self, topic: str, encoding: str) -> bool:
        keep = self._keep.get(topic)
        if keep is None:
            stream = _stream(topic)
            keep = (
                encoding == JSON_ENCODING
                and stream is not None
                and stream != "command"
                and not is_control_key(topic)
                and (stream in RAW_STREAMS or (stream in DERIVED_STREAMS and not self.raw_only))
            )
            self._keep[topic] = keep
        return keep

    def _offset_for(self, target_ns: int) -> int | None:
        """The offset of the chunk to read from to reach log time ``target_ns`` (absolute)."""
        chunks = self.recording.contents.chunks
        if not chunks:
            return None
        # Chunks are written in log-time order; start one chunk early for messages stamped out of order.
        index = bisect.bisect_right(self._chunk_times, target_ns) - 2
        return chunks[max(index, 0)].offset

    def _items(self, batch: list[tuple[int, int, int, bytes]], skip_before: int, routed: bool) -> list[tuple[int, _Route, bytes]]:
        """(log_time, route, data) of the batch's messages that are replayed, from ``skip_before`` on.
        ``routed``: the batch holds only channels with a route (the reader dropped the others)."""
        routes = self._routes
        if routed and skip_before <= self.start_time:
            return [(log_time, routes[channel_id], data) for channel_id, log_time, _publish_time, data in batch]
        return [
            (log_time, route, data)
            for channel_id, log_time, _publish_time, data in batch
            if (route := routes[channel_id]) is not None and log_time >= skip_before
        ]

    def run(self, stop: threading.Event) -> None:
        """Replay until the end of the file (or forever with loop / hold_at_end) or ``stop``."""
        seek_to: int | None = 0
        next_state = 0
        while not stop.is_set():
            if seek_to is not None:
                target = self.start_time + seek_to
                offset = self._offset_for(target) if seek_to > 0 else None
                replayed = {channel_id for channel_id, route in self._routes.items() if route is not None}
                routed = self._all_routed()
                batches = self.recording.batches(offset, channels=replayed if routed else None)
                skip_before, seek_to = target, None
                if self.reestimator is not None:
                    self.reestimator.reset()
                anchor_wall, anchor_log = time.monotonic_ns(), target
            restart = False
            for batch in batches:
                items = self._items(batch, skip_before, routed)
                count = len(items)
                ticks_at: dict[int, list] = {}
                computed = 0 if self.reestimator is not None else count  # items whose re-estimation is done
                k = 0
                while k < count:
                    # Look at commands, the stop and the state between sends.
                    if self._commands:
                        anchor_wall, anchor_log, seek_to = self._obey(anchor_wall, anchor_log, items[k][0])
                        if seek_to is not None:
                            restart = True
                            break
                    if stop.is_set():
                        return
                    now = time.monotonic_ns()
                    if now >= next_state:
                        next_state = now + STATE_PERIOD_NS
                        self._publish_state()
                    if not self.playing:
                        self._wake.wait(COMMAND_POLL_S)
                        self._wake.clear()
                        continue
                    speed = self.speed
                    if speed == 0:
                        limit = math.inf
                        last = min(count, k + BURST)
                    else:
                        due = anchor_wall + (items[k][0] - anchor_log) / speed
                        if due > now:
                            if (
                                computed < count
                                and due - now > self._window_ns
                                and anchor_wall + (items[computed][0] - anchor_log) / speed - now < LOOKAHEAD_NS
                            ):
                                # Re-estimate the next stretch while waiting for this one, when there is time.
                                computed = self._reestimate(items, computed, ticks_at, speed)
                                continue
                            self._wait((due - now) * 1e-9)
                            continue
                        limit = anchor_log + (now - anchor_wall) * speed  # every message due by now goes
                        last = count
                    if k >= computed:
                        computed = self._reestimate(items, computed, ticks_at, speed)
                    k = self._send(items, k, min(last, computed), limit, ticks_at)
                if restart:
                    break
            if restart:
                continue
            self._finish_reestimate()
            # The end of the recording.
            if self.loop:
                seek_to = 0
                continue
            if not self.hold_at_end:
                break
            seek_to = self._hold(stop)
        self._publish_state()

    def _wait(self, remaining_s: float) -> None:
        """Sleep until ``remaining_s`` from now, or a command. Not spun: a timed wait wakes 0.1-0.3 ms
        late here, and spinning the last 0.5 ms (0.1 ms late) takes a core from Zenoh's threads under load."""
        if self._wake.wait(min(remaining_s, COMMAND_POLL_S)):
            self._wake.clear()

    def _send(self, items: list, k: int, last: int, limit: float, ticks_at: dict[int, list]) -> int:
        """Send items k.. up to ``last`` (excluded) whose log time is at most ``limit``; returns the next k."""
        start, unheard = k, 0
        while k < last:
            log_time, route, data = items[k]
            if log_time > limit and k > start:
                break
            if route.heard:
                if route.stream == "pose":
                    # source_ns is the wall time the newest sample went out: now, in a replay.
                    pose = messages.decode(messages.Pose, data)
                    data = messages.encode(msgspec.structs.replace(pose, source_ns=time.time_ns()))
                route.publisher.put(data)
            else:
                unheard += 1
            if ticks_at and k in ticks_at:
                self._publish_ticks(ticks_at.pop(k))
            k += 1
        self.published += k - start
        self.unheard += unheard
        self.position_ns = items[k - 1][0] - self.start_time
        return k

    def _reestimate(self, items: list, begin: int, ticks_at: dict[int, list], speed: float) -> int:
        """Feed items from ``begin`` through the re-estimator (the whole batch at speed 0, else
        WINDOW_S of wall time); file the ticks under the item after which they go out."""
        started = time.monotonic_ns()
        count = len(items)
        if speed == 0:
            end = count
        else:
            horizon = items[begin][0] + WINDOW_S * 1e9 * speed
            end = begin + 1
            while end < count and items[end][0] < horizon:
                end += 1
        events = []
        for position in range(begin, end):
            _log_time, route, data = items[position]
            index = route.index
            if index is None:
                continue
            if index == CALIBRATION:
                try:
                    data = messages.decode(messages.CalibrationRecord, data)
                except msgspec.DecodeError:
                    log.warning("ignored a calibration record on %s that does not decode", route.key)
                    continue
            events.append((position, route.suit, index, data))
        if events:
            for tick in self.reestimator.feed(events):
                ticks_at.setdefault(tick.tag, []).append(tick)
        if speed != 0:
            self._window_ns = time.monotonic_ns() - started  # what the next stretch will probably cost
        return end

    def _publish_ticks(self, ticks: list) -> None:
        """The orientations and pose of re-estimated ticks, on the keys someone listens to."""
        for tick in ticks:
            orientation_routes, pose_route = self._output_routes(tick.suit)
            for row, index in enumerate(tick.index.tolist()):
                route = orientation_routes[index]
                if route is None:
                    route = orientation_routes[index] = self._key_route(bus.orientation_key(tick.suit, SEGMENTS[index]))
                if route.heard:
                    route.publisher.put(messages.encode(tick.orientation(row)))
                else:
                    self.unheard += 1
            if pose_route.heard:
                pose_route.publisher.put(messages.encode(tick.pose(source_ns=time.time_ns())))
            else:
                self.unheard += 1
            self.published += len(tick.index) + 1

    def _hold(self, stop: threading.Event) -> int | None:
        """At the end: paused until a seek (go there) or play (start again); None when stopped."""
        self.playing = False
        self.position_ns = self.end_time - self.start_time
        self._publish_state()
        while not stop.is_set():
            if self._commands:
                _, _, seek_to = self._obey(0, 0, 0)
                if seek_to is not None:
                    return seek_to
                if self.playing:
                    return 0
            if self._wake.wait(1.0 / STATE_HZ):
                self._wake.clear()
            else:
                self._publish_state()
        return None

    def _obey(self, anchor_wall: int, anchor_log: int, next_log: int) -> tuple[int, int, int | None]:
        """Apply queued commands; returns the new timing anchor and a seek target (ns since start) or None."""
        seek_to = None
        while self._commands:
            command = self._commands.popleft()
            args = command.args if isinstance(command.args, dict) else {}
            try:
                if command.action == "play":
                    self.playing = True
                elif command.action == "pause":
                    self.playing = False
                elif command.action == "speed":
                    value = float(args.get("value", self.speed))
                    if value < 0:
                        raise ValueError("negative speed")
                    self.speed = value
                elif command.action == "loop":
                    self.loop = bool(args.get("value", not self.loop))
                elif command.action == "seek":
                    position = float(args.get("position_s", 0.0))
                    seek_to = int(min(max(position, 0.0), self.duration_s) * 1e9)
                    self.position_ns = seek_to
            except (TypeError, ValueError):
                log.warning("ignored replay command %s with arguments %s", command.action, args)
        self._publish_state()
        # Re-anchor: the next message is due now (or, after a seek, the seek target is).
        return time.monotonic_ns(), next_log, seek_to

    def _finish_reestimate(self) -> None:
        if self.reestimator is not None:
            self._publish_ticks(self.reestimator.finish_ticks())


def run_replay(
    session: Any,
    path: str,
    speed: float = 1.0,
    loop: bool = False,
    stop: threading.Event | None = None,
    reestimate: bool = False,
    raw_only: bool = False,
    hold_at_end: bool = False,
    filter_name: str | None = None,
) -> None:
    """Republish a recording on ``session`` until its end (``loop``/``hold_at_end``: until ``stop``)."""
    replayer = Replayer(session, path, speed, loop, reestimate, raw_only, hold_at_end, filter_name)
    with replayer:
        replayer.run(stop if stop is not None else threading.Event())


def _run_frozen(replayer: Replayer, stop: threading.Event) -> None:
    """Run with what was set up moved out of the garbage collector's sight (as the run's stages do):
    a full collection over the modules and buffers takes 10-20 ms, a stall in the schedule."""
    gc.collect()
    gc.freeze()
    replayer.started = time.perf_counter()
    replayer.run(stop)


def suits_of(path: str) -> list[str]:
    """The suits a recording holds (from its channel topics)."""
    with open_recording(path) as recording:
        return sorted(
            {
                channel.topic.split("/")[1]
                for channel in recording.contents.channels.values()
                if _stream(channel.topic) is not None
            }
        )


# -- the command ------------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="the recording to replay")
    parser.add_argument("--speed", type=float, default=1.0, help="1 = recorded timing, 0 = as fast as possible")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--reestimate", action="store_true", help="compute orientations and poses from the raw imu again")
    parser.add_argument("--filter", dest="filter_name", default=None, help="filter for --reestimate (default: the recorded one)")
    parser.add_argument("--headless", action="store_true", help="no browser viewer")
    parser.add_argument("--host", default="127.0.0.1", help="viewer HTTP host (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8080, help="viewer HTTP port (default 8080)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="join a Zenoh router or peer")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="Zenoh listen endpoint")


def main(args: argparse.Namespace) -> int:
    path = args.file
    if not os.path.exists(path):
        raise UserError(f"recording {path} does not exist")
    if args.speed < 0:
        raise UserError(f"--speed must be 0 (as fast as possible) or positive (got {args.speed})")
    if args.filter_name is not None:
        from margsuit.estimator import FILTER_NAMES

        if args.filter_name not in FILTER_NAMES:
            raise UserError(f"unknown filter {args.filter_name!r}: choose one of {', '.join(FILTER_NAMES)}")
    stop = threading.Event()
    listen = args.listen if args.listen is not None else [bus.LOOPBACK_ANY_PORT]
    with bus.open_session(connect=args.connect, listen=listen) as session:
        replayer = Replayer(
            session,
            path,
            args.speed,
            args.loop,
            reestimate=args.reestimate,
            hold_at_end=not args.headless,
            filter_name=args.filter_name,
        )
        with replayer:
            log.info("replaying %s (%.1f s, %d messages)", path, replayer.duration_s, replayer.recording.contents.message_count)
            try:
                if args.headless:
                    _run_frozen(replayer, stop)
                else:
                    from margsuit.web.viewer import Viewer

                    suits = suits_of(path)
                    with Viewer(session, suits, args.host, args.port, f"replay:{os.path.basename(path)}"):
                        _run_frozen(replayer, stop)
            except KeyboardInterrupt:
                stop.set()
            took = time.perf_counter() - replayer.started
            log.info(
                "replay finished: %d messages published (%d had no subscriber) in %.2f s",
                replayer.published,
                replayer.unheard,
                took,
            )
    return 0
