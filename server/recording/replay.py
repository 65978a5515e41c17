"""Replay: a recording back on the bus, on its keys, with its recorded timing.

Message m goes out at ``anchor_wall + (m.log_time - anchor_log) / speed``; the anchor is
reset on play, seek and speed changes, so pauses and speed changes never make it race to
catch up. ``speed`` 0 sends as fast as the bus takes it. Commands on
``margsuit/@control/command``: ``play``, ``pause``, ``speed {value}``, ``seek {position_s}``,
``loop {value}``; the position goes out as ``ReplayState`` on ``margsuit/@control/replay``
at ``STATE_HZ``. Control keys and per-suit commands of the recording are not replayed (they
are requests, and would start or stop things in the live session), nor the Foxglove channels.
``reestimate``: only the raw streams go out, orientations and poses are computed here again
(server/recording/reestimate.py), a chunk at a time at speed 0 and a little ahead of the schedule
otherwise (the results depend on the file alone); with the banks in a process of their own, at
speed 0 a few pieces of a chunk are submitted ahead of the one being sent. ``raw_only``: only the
raw streams, the live pool estimates.

The file is read a chunk at a time into arrays (log time, route, where the data lies); the
messages that are due go out together, the clock and the commands are looked at between them. A
key that no subscriber matches (Zenoh's matching status, kept up to date by a listener) is
not put and its message not encoded: nobody would receive it.
"""

from __future__ import annotations

import bisect
import collections
import gc
import logging
import math
import threading
import time
from typing import Any

import msgspec
import numpy as np
from margsuit.server.recording.mcap_io import (
    JSON_ENCODING,
    McapFile,
    MessageBlock,
    is_control_key,
    open_recording,
)
from margsuit.server.recording.reestimate import AHEAD, CALIBRATION, PIECE
from margsuit.server.transport import bus, messages
from margsuit.skeleton.segments import INDEX, SEGMENTS

from margsuit.errors import UserError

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

    __slots__ = ("key", "stream", "suit", "index", "id", "publisher", "listener", "heard")

    def __init__(self, session: Any, key: str, stream: str | None = None, suit: str = "", index: int | None = None, id: int = 0):
        self.key, self.stream, self.suit, self.index, self.id = key, stream, suit, index, id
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


NOT_REESTIMATED = -2  # route kind of a message the re-estimation does not read


class _Items:
    """The replayed messages of a chunk (or a piece of one) in file order, as arrays: log time,
    route id, and where each one's data lies in the chunk."""

    __slots__ = ("data", "log_time", "log_times", "route", "start", "end")

    def __init__(self, data: bytes, log_time: np.ndarray, route: np.ndarray, start: np.ndarray, end: np.ndarray):
        self.data, self.log_time, self.route, self.start, self.end = data, log_time, route, start, end
        self.log_times: list[int] = log_time.tolist()

    def __len__(self) -> int:
        return len(self.log_times)

    def piece(self, begin: int, end: int) -> _Items:
        return _Items(self.data, self.log_time[begin:end], self.route[begin:end], self.start[begin:end], self.end[begin:end])


def _file_ticks(due: collections.deque, ticks: list) -> None:
    """Ticks into ``due``, (tag, ticks of that tag) in tag order (they come in tag order)."""
    for tick in ticks:
        if due and due[-1][0] == tick.tag:
            due[-1][1].append(tick)
        elif not due or due[-1][0] < tick.tag:
            due.append((tick.tag, [tick]))
        else:  # out of order: not expected, kept correct anyway
            entries = sorted([*due, (tick.tag, [tick])], key=lambda entry: entry[0])
            due.clear()
            for tag, group in entries:
                if due and due[-1][0] == tag:
                    due[-1][1].extend(group)
                else:
                    due.append((tag, group))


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
        parallel: bool | None = None,
        root: str | None = None,
    ):
        check_speed(speed)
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
            from margsuit.server.recording.reestimate import reestimator_for

            if not any(_stream(channel.topic) == "imu" for channel in contents.channels.values()):
                self.recording.close()
                raise UserError(f"{path} holds no raw imu streams to re-estimate (replay it without --reestimate)")
            try:
                self.reestimator = reestimator_for(self.recording, filter_name, calibration, parallel, root)
            except BaseException:
                self.recording.close()
                raise
        self.published = 0  # messages sent out (to the bus, or dropped because no subscriber matched)
        self.unheard = 0  # of those, the ones no subscriber matched
        self.position_ns = 0  # log time of the last message sent, relative to start_time
        self._routes = _Routes(self._route, contents.channels)  # channel id -> route (None: not replayed)
        self._by_key: dict[str, _Route] = {}
        self._route_list: list[_Route] = []  # by route id
        self._channel_routes = np.zeros(0, dtype=np.int64)  # channel id -> route id, -1: not replayed
        self._route_kinds = np.zeros(0, dtype=np.int64)  # route id -> segment index, CALIBRATION or NOT_REESTIMATED
        self._route_suits = np.zeros(0, dtype=np.int64)  # route id -> index into _suit_names (re-estimated routes)
        self._suit_names: list[str] = []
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
        self._route_list.clear()
        self._routes.clear()
        self._outputs.clear()
        if self._state_publisher is not None:
            self._publish_state()
            self._state_publisher.undeclare()
        if self.reestimator is not None:
            self.reestimator.close()
        self.recording.close()

    def _key_route(self, key: str, stream: str | None = None, suit: str = "", index: int | None = None) -> _Route:
        route = self._by_key.get(key)
        if route is None:
            route = self._by_key[key] = _Route(self.session, key, stream, suit, index, len(self._route_list))
            self._route_list.append(route)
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

    def _tables(self) -> None:
        """The channel -> route id and route id -> kind lookups for the channels known now."""
        channels = self.recording.contents.channels
        table = np.full(max(channels, default=-1) + 1, -1, dtype=np.int64)
        for channel_id in channels:
            route = self._routes[channel_id]
            if route is not None:
                table[channel_id] = route.id
        self._channel_routes = table
        self._route_kinds = np.array(
            [NOT_REESTIMATED if route.index is None else route.index for route in self._route_list], dtype=np.int64
        ).reshape(-1)
        self._suit_names = sorted({route.suit for route in self._route_list if route.index is not None})
        self._route_suits = np.array(
            [self._suit_names.index(route.suit) if route.index is not None else -1 for route in self._route_list], dtype=np.int64
        ).reshape(-1)

    def _items(self, block: MessageBlock, skip_before: int) -> _Items:
        """The block's messages that are replayed, from log time ``skip_before`` on."""
        table = self._channel_routes
        channel = block.channel
        known = channel < len(table)
        route = table[np.where(known, channel, 0)]
        keep = known & (route >= 0)
        if skip_before > self.start_time:
            keep &= block.log_time >= skip_before
        if keep.all():
            return _Items(block.data, block.log_time, route, block.start, block.end)
        return _Items(block.data, block.log_time[keep], route[keep], block.start[keep], block.end[keep])

    def run(self, stop: threading.Event) -> None:
        """Replay until the end of the file (or forever with loop / hold_at_end) or ``stop``."""
        seek_to: int | None = 0
        next_state = 0
        while not stop.is_set():
            if seek_to is not None:
                target = self.start_time + seek_to
                offset = self._offset_for(target) if seek_to > 0 else None
                self._tables()
                replayed = {channel_id for channel_id, route in self._routes.items() if route is not None}
                batches = self.recording.blocks(offset, channels=replayed if self._all_routed() else None)
                skip_before, seek_to = target, None
                if self.reestimator is not None:
                    self.reestimator.reset()
                anchor_wall, anchor_log = time.monotonic_ns(), target
            restart = False
            for items, pending in self._pieces(batches, skip_before):
                count = len(items)
                log_times = items.log_times
                ticks_at: collections.deque = collections.deque()  # (tag, ticks): ticks that go out after item tag
                computed = 0 if self.reestimator is not None else count  # items whose re-estimation is done
                if pending is not None:  # re-estimated meanwhile (submitted ahead)
                    _file_ticks(ticks_at, self.reestimator.collect(pending))
                    computed = count
                k = 0
                while k < count:
                    # Look at commands, the stop and the state between sends.
                    if self._commands:
                        anchor_wall, anchor_log, seek_to = self._obey(anchor_wall, anchor_log, log_times[k])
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
                        due = anchor_wall + (log_times[k] - anchor_log) / speed
                        if due > now:
                            if (
                                computed < count
                                and due - now > self._window_ns
                                and anchor_wall + (log_times[computed] - anchor_log) / speed - now < LOOKAHEAD_NS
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

    def _pieces(self, batches: Any, skip_before: int) -> Any:
        """(items, Pending or None) of the chunks, in order. With the banks in a process of their
        own, a chunk goes in pieces of PIECE items, and at speed 0 each piece is submitted for
        re-estimation AHEAD pieces before it is sent: the banks filter those while this process
        sends this one. Only pieces whose predecessors are all re-estimated are submitted (the
        generator resumes when the piece before is done), so the bank calls keep the file order."""
        reestimator = self.reestimator
        parallel = reestimator is not None and reestimator.parallel
        queue: collections.deque[list] = collections.deque()  # [items, Pending or None]
        for block in batches:
            items = self._items(block, skip_before)
            if not len(items):
                continue
            if not parallel:
                yield items, None
                continue
            for begin in range(0, len(items), PIECE):
                queue.append([items.piece(begin, begin + PIECE), None])
                self._submit_ahead(queue)
                while len(queue) > AHEAD:
                    yield tuple(queue.popleft())
        while queue:
            self._submit_ahead(queue)
            yield tuple(queue.popleft())

    def _submit_ahead(self, queue: collections.deque[list]) -> None:
        if self.speed != 0:
            return
        for entry in queue:
            if entry[1] is None:
                entry[1] = self._submit(entry[0], 0, len(entry[0]))

    def _wait(self, remaining_s: float) -> None:
        """Sleep until ``remaining_s`` from now, or a command. Not spun: a timed wait wakes 0.1-0.3 ms
        late here, and spinning the last 0.5 ms (0.1 ms late) takes a core from Zenoh's threads under load."""
        if self._wake.wait(min(remaining_s, COMMAND_POLL_S)):
            self._wake.clear()

    def _send(self, items: _Items, k: int, last: int, limit: float, ticks_at: collections.deque) -> int:
        """Send items k.. up to ``last`` (excluded) whose log time is at most ``limit`` (the first
        always), and the ticks filed under them; returns the next k. Only the messages of keys a
        subscriber matches (as of now) are looked at one by one."""
        if limit != math.inf and last - k > 1:
            over = np.flatnonzero(items.log_time[k + 1 : last] > limit)
            if over.size:
                last = k + 1 + int(over[0])
        routes = self._route_list
        heard = np.fromiter((route.heard for route in routes), dtype=bool, count=len(routes))
        ids = items.route[k:last]
        rows = np.flatnonzero(heard[ids])
        listening: dict[str, bool] = {}
        sent = 0
        if rows.size:
            data = items.data
            rows += k
            row_list = rows.tolist()
            starts, ends, route_ids = items.start[rows].tolist(), items.end[rows].tolist(), items.route[rows].tolist()
            for row, start, end, route_id in zip(row_list, starts, ends, route_ids):
                while ticks_at and ticks_at[0][0] < row:
                    self._publish_ticks(ticks_at.popleft()[1], listening)
                route = routes[route_id]
                payload = data[start:end]
                if route.stream == "pose":
                    # source_ns is the wall time the newest sample went out: now, in a replay.
                    try:
                        pose = messages.decode(messages.Pose, payload)
                        payload = messages.encode(msgspec.structs.replace(pose, source_ns=time.time_ns()))
                    except msgspec.DecodeError:
                        pass  # not a pose: it goes out as it was recorded
                route.publisher.put(payload)
                sent += 1
        if ticks_at and ticks_at[0][0] < last:
            due = []
            while ticks_at and ticks_at[0][0] < last:
                due += ticks_at.popleft()[1]
            self._publish_ticks(due, listening)
        self.published += last - k
        self.unheard += last - k - sent
        self.position_ns = items.log_times[last - 1] - self.start_time
        return last

    def _reestimate(self, items: _Items, begin: int, ticks_at: collections.deque, speed: float) -> int:
        """Feed items from ``begin`` through the re-estimator (the whole batch at speed 0, else
        WINDOW_S of wall time); file the ticks under the item after which they go out."""
        started = time.monotonic_ns()
        count = len(items)
        if speed == 0:
            end = count
        else:
            log_times = items.log_times
            horizon = log_times[begin] + WINDOW_S * 1e9 * speed
            end = begin + 1
            while end < count and log_times[end] < horizon:
                end += 1
        pending = self._submit(items, begin, end)
        if pending is not None:
            _file_ticks(ticks_at, self.reestimator.collect(pending))
        if speed != 0:
            self._window_ns = time.monotonic_ns() - started  # what the next stretch will probably cost
        return end

    def _submit(self, items: _Items, begin: int, end: int) -> Any:
        """Items begin:end (their imu samples and calibration records) submitted for re-estimation,
        tagged with their positions; None when there are none."""
        route = items.route[begin:end]
        kinds = self._route_kinds[route]
        imu = np.flatnonzero(kinds >= 0)
        calibrations = []
        for row in np.flatnonzero(kinds == CALIBRATION).tolist():
            known = self._route_list[int(route[row])]
            try:
                record = messages.decode(messages.CalibrationRecord, items.data[int(items.start[begin + row]) : int(items.end[begin + row])])
            except msgspec.DecodeError:
                log.warning("ignored a calibration record on %s that does not decode", known.key)
                continue
            calibrations.append((begin + row, known.suit, record))
        if not imu.size and not calibrations:
            return None
        data, rows = items.data, imu + begin
        payloads = [data[a:b] for a, b in zip(items.start[rows].tolist(), items.end[rows].tolist())]
        return self.reestimator.submit_rows(rows, self._route_suits[route[imu]], self._suit_names, kinds[imu], payloads, calibrations)

    def _publish_ticks(self, ticks: list, listening: dict[str, bool] | None = None) -> None:
        """The orientations and pose of re-estimated ticks, on the keys someone listens to.
        ``listening``: suit -> whether any of its output keys had a subscriber when the send began
        (filled here as suits come up)."""
        for tick in ticks:
            suit = tick.suit
            orientation_routes, pose_route = self._output_routes(suit)
            count = len(tick.index) + 1
            self.published += count
            heard = None if listening is None else listening.get(suit)
            if heard is None:
                heard = pose_route.heard or any(route.heard for route in orientation_routes if route is not None)
                if listening is not None:
                    listening[suit] = heard
            if not heard:
                self.unheard += count  # nobody listens to this suit's outputs now
                continue
            for (_, orientation), index in zip(tick.orientations(), tick.index.tolist()):
                route = orientation_routes[index]
                if route is None:
                    route = orientation_routes[index] = self._key_route(bus.orientation_key(suit, SEGMENTS[index]))
                if route.heard:
                    route.publisher.put(messages.encode(orientation))
                else:
                    self.unheard += 1
            if pose_route.heard:
                pose_route.publisher.put(messages.encode(tick.pose(source_ns=time.time_ns())))
            else:
                self.unheard += 1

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
                    if not value >= 0:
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


def run_until_stopped(replayer: Replayer, stop: threading.Event) -> None:
    """Run with what was set up moved out of the garbage collector's sight (as the run's stages do):
    a full collection over the modules and buffers takes 10-20 ms, a stall in the schedule."""
    gc.collect()
    gc.freeze()
    replayer.started = time.perf_counter()
    replayer.run(stop)


def check_speed(speed: float) -> None:
    """UserError unless ``speed`` is 0 (as fast as possible) or positive (not NaN)."""
    if not speed >= 0:
        raise UserError(f"--speed must be 0 (as fast as possible) or positive (got {speed})")


def check_replayable(path: str, speed: float = 1.0) -> None:
    """UserError unless ``path`` is a recording with messages to replay and ``speed`` a speed
    (``run --source replay:`` checks this before any stage starts)."""
    check_speed(speed)
    with open_recording(path) as recording:
        if recording.contents.message_count == 0 or recording.contents.start_time is None:
            raise UserError(f"{path} holds no messages to replay")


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
