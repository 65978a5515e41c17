"""Re-estimation: raw imu samples of a recording through the filters and the skeleton again.

Deterministic by construction: one process, samples taken in file order, one filter bank
per suit, no clocks. Samples of a suit that share a sensor time form one tick (all sensors
of a hub frame or simulator step share t, as in the pose service); a tick is run as one
``bank.update`` and gives one Pose, as soon as every segment seen in the suit has reported
it, or when a sample of a later time arrives. dt of a segment's first sample is 0, as in the
live worker. Calibration: the one given, else the recorded one in force (metadata
``calibration``, then each ``margsuit/<suit>/calibration`` record as it comes by).

Samples come in batches (``feed``: a chunk of a recording at a time): the JSON of a batch is
decoded in one call, each suit's samples become arrays once, a tick is a slice of them, and
the postures of all the batch's ticks are computed in one vectorised pass
(``compute_postures``, equal to a loop of ``compute_posture``). Messages are built only on
request (``Tick.orientations``, ``Tick.pose``), so that no one pays for those nobody reads.
"""

from __future__ import annotations

import bisect
import logging
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from margsuit.server import messages
from margsuit.server.errors import UserError
from margsuit.server.messages import CalibrationRecord, ImuSample, Orientation, Pose
from margsuit.skeleton.segments import INDEX, SEGMENTS

log = logging.getLogger(__name__)

DEFAULT_FILTER = "marins"
WORKER_ID = "reestimate"
CALIBRATION = -1  # segment index of a feed event that is a calibration record
_NAN3 = (float("nan"),) * 3


class _Sample(msgspec.Struct, gc=False):
    """The fields of an ImuSample the filters need (the JSON of an ImuSample decodes to it)."""

    t_ns: int
    seq: int
    gyr: tuple[float, float, float]
    acc: tuple[float, float, float]
    mag: tuple[float, float, float] | None = None
    flags: int = 0


_samples_decoder = msgspec.json.Decoder(list[_Sample])
_sample_decoder = msgspec.json.Decoder(_Sample)

Event = tuple[Any, str, int, Any]  # (tag, suit, segment index or CALIBRATION, payload: JSON bytes or a decoded message)


class Tick:
    """One filter-bank call of one suit: the orientations of its samples and the pose after it.

    ``tag`` is the tag of the event whose arrival closed the tick (the replay sends the
    results right after that message)."""

    __slots__ = (
        "suit", "tag", "t_ns", "pose_seq", "index", "sample_t_ns", "seq", "q", "rate", "cov_trace", "restarted",
        "q_E_S", "present", "calibration", "q_E_B", "positions", "angles",
    )  # fmt: skip

    def orientations(self) -> list[tuple[str, Orientation]]:
        """(segment, Orientation) of every sample of the tick, in arrival order."""
        q, rate, trace, restarted = self.q.tolist(), self.rate.tolist(), self.cov_trace.tolist(), self.restarted.tolist()
        return [
            (
                SEGMENTS[index],
                Orientation(t_ns, seq, tuple(q[row]), tuple(rate[row]), trace[row], WORKER_ID, restarted[row]),
            )
            for row, (index, t_ns, seq) in enumerate(zip(self.index.tolist(), self.sample_t_ns.tolist(), self.seq))
        ]

    def orientation(self, row: int) -> Orientation:
        """The Orientation of sample ``row`` of the tick."""
        return Orientation(
            int(self.sample_t_ns[row]),
            self.seq[row],
            tuple(self.q[row].tolist()),
            tuple(self.rate[row].tolist()),
            float(self.cov_trace[row]),
            WORKER_ID,
            bool(self.restarted[row]),
        )

    def pose(self, source_ns: int = 0) -> Pose:
        """The avatar after this tick."""
        from margsuit.skeleton.posture import ANGLE_NAMES

        return Pose(
            t_ns=self.t_ns,
            seq=self.pose_seq,
            segments=list(SEGMENTS),
            q=[tuple(r) for r in self.q_E_B.tolist()],
            positions=[tuple(r) for r in self.positions.tolist()],
            angles=dict(zip(ANGLE_NAMES, self.angles.tolist())),
            source_ns=source_ns,
        )


class _Rows:
    """One suit's samples of a batch as columns: arrays for the bank, lists for the messages."""

    __slots__ = ("columns", "seq", "t_ns", "index", "positions")
    COLUMNS = ("gyr", "acc", "mag", "mag_valid", "t_ns", "index", "dt", "restarted")

    def __init__(self, columns: tuple[np.ndarray, ...], seq: list[int], t_ns: list[int], index: list[int], positions: list[int]):
        self.columns = columns  # as COLUMNS: (n, 3) float x3, (n,) bool, int64, intp, float (s), bool
        self.seq, self.t_ns, self.index, self.positions = seq, t_ns, index, positions


@dataclass
class _Open:
    """The tick being gathered: its samples are rows start:end of the batch, after ``carry``."""

    t_ns: int
    indices: list[int] = field(default_factory=list)
    start: int | None = None
    end: int = 0
    carry: tuple[np.ndarray, ...] | None = None  # its rows from earlier batches, as _Rows.COLUMNS
    carry_seq: list[int] = field(default_factory=list)


@dataclass
class _SuitState:
    bank: Any
    calibration: Any
    fixed_calibration: bool
    last_t_ns: np.ndarray = field(default_factory=lambda: np.full(len(SEGMENTS), -1, dtype=np.int64))
    q_E_S: np.ndarray = field(default_factory=lambda: np.tile([1.0, 0.0, 0.0, 0.0], (len(SEGMENTS), 1)))
    present: np.ndarray = field(default_factory=lambda: np.zeros(len(SEGMENTS), dtype=bool))
    expected: set[int] = field(default_factory=set)  # segments seen so far in this suit
    tick: _Open | None = None
    pose_seq: int = 0


Output = tuple[str, str | None, Any]  # (suit, segment or None for the pose, message)


class Reestimator:
    """Feed raw samples in file order (``feed`` a batch, or ``add`` one); get ticks (or messages) back."""

    def __init__(
        self,
        filter_name: str = DEFAULT_FILTER,
        body: Any = None,
        calibration: Any = None,
        recorded_calibration: dict[str, Any] | None = None,
        expected_segments: dict[str, set[str]] | None = None,
    ):
        from margsuit.estimator import make_bank
        from margsuit.skeleton.body import BodyModel
        from margsuit.skeleton.calibration import Calibration

        self._make_bank = make_bank
        self._calibration_type = Calibration
        self.filter_name = filter_name
        self.body = body if body is not None else BodyModel.from_height(1.75)
        self.calibration = calibration
        self.recorded_calibration = recorded_calibration
        self.expected_segments = {
            suit: {INDEX[name] for name in names if name in INDEX} for suit, names in (expected_segments or {}).items()
        }
        self.suits: dict[str, _SuitState] = {}
        self.bank_s = 0.0  # s spent inside bank.update (for the benchmark's time split)
        self.ticks = 0

    def reset(self) -> None:
        """Forget all filter state (a seek or a loop starts afresh, identically)."""
        self.suits.clear()

    def _suit(self, name: str) -> _SuitState:
        state = self.suits.get(name)
        if state is None:
            if self.calibration is not None:
                calibration, fixed = self.calibration, True
            else:
                calibration, fixed = self._read_calibration(self.recorded_calibration), False
            state = self.suits[name] = _SuitState(self._make_bank(self.filter_name, len(SEGMENTS)), calibration, fixed)
            state.expected = set(self.expected_segments.get(name, ()))
        return state

    def calibration_record(self, suit: str, record: CalibrationRecord) -> None:
        """A recorded calibration comes into force (unless one was given explicitly)."""
        state = self._suit(suit)
        if not state.fixed_calibration:
            state.calibration = self._read_calibration(record.calibration, state.calibration)

    def _read_calibration(self, document: dict[str, Any] | None, fallback: Any = None) -> Any:
        """A recorded calibration, or ``fallback`` (identity) when there is none or it is unreadable."""
        if fallback is None:
            fallback = self._calibration_type.identity()
        if not document:
            return fallback
        try:
            return self._calibration_type.from_dict(document)
        except UserError as error:
            log.warning("recorded calibration ignored: %s", error)
            return fallback

    # -- one at a time ----------------------------------------------------------------------

    def add(self, suit: str, segment: str, sample: ImuSample) -> list[Output]:
        """One raw sample; returns the messages that are ready (orientations, then a pose)."""
        index = INDEX.get(segment)
        if index is None:
            return []
        return _outputs(self.feed([(None, suit, index, sample)]))

    def finish(self) -> list[Output]:
        """Run the ticks still open (end of the recording)."""
        return _outputs(self.finish_ticks())

    # -- batches ----------------------------------------------------------------------------

    def feed(self, events: Sequence[Event]) -> list[Tick]:
        """A batch of events in file order: (tag, suit, segment index, payload) for imu samples
        (payload: ImuSample JSON bytes, or a decoded ImuSample) and (tag, suit, CALIBRATION,
        CalibrationRecord) for calibration records. Returns the ticks they close, in the order
        they close, postures computed; a tick's ``tag`` is that of the event that closed it."""
        by_suit: dict[str, list[int]] = {}
        for position, event in enumerate(events):
            by_suit.setdefault(event[1], []).append(position)
        closed: list[Tick] = []
        for suit, positions in by_suit.items():
            closed += self._feed_suit(suit, events, positions)
        self._postures(closed)
        if len(by_suit) > 1:
            closed.sort(key=lambda tick: tick.tag)  # positions; stable within one event
        for tick in closed:
            tick.tag = events[tick.tag][0]
        return closed

    def finish_ticks(self) -> list[Tick]:
        """The open ticks of every suit, run (end of the recording); their tag is None."""
        closed = [self._run_tick(suit, state, None, None) for suit, state in self.suits.items() if state.tick is not None]
        self._postures(closed)
        return closed

    def _feed_suit(self, suit: str, events: Sequence[Event], positions: list[int]) -> list[Tick]:
        state = self._suit(suit)
        imu = [position for position in positions if events[position][2] != CALIBRATION]
        decoded = _decode_samples([events[position][3] for position in imu])
        kept = [(position, sample) for position, sample in zip(imu, decoded) if sample is not None]
        rows = _rows(state, [sample for _, sample in kept], [events[position][2] for position, _ in kept], [p for p, _ in kept])
        closed: list[Tick] = []
        # Calibration records split the rows into stretches; each comes into force between two.
        begin = 0
        for position in positions:
            if events[position][2] == CALIBRATION:
                end = bisect.bisect_left(rows.positions, position, begin)
                self._stretch(suit, state, rows, begin, end, closed)
                self.calibration_record(suit, events[position][3])
                begin = end
        self._stretch(suit, state, rows, begin, len(rows.positions), closed)
        tick = state.tick
        if tick is not None and tick.start is not None:  # carried into the next batch
            tick.carry, tick.carry_seq = self._tick_rows(tick, rows)
            tick.start = None
        return closed

    def _stretch(self, suit: str, state: _SuitState, rows: _Rows, begin: int, end: int, closed: list[Tick]) -> None:
        """Rows begin:end into ticks. A run of rows of one sensor time is a whole tick when its
        segments are distinct and all seen before (the steady state); else sample by sample."""
        if begin >= end:
            return
        t_ns, indices, expected = rows.t_ns, rows.index, state.expected
        t_column = rows.columns[4][begin:end]
        starts = (np.flatnonzero(t_column[1:] != t_column[:-1]) + begin + 1).tolist()
        for run_start, run_end in zip([begin, *starts], [*starts, end]):
            run = indices[run_start:run_end]
            tick = state.tick
            t = t_ns[run_start]
            distinct = set(run)
            if len(distinct) == len(run) and distinct <= expected and (tick is None or tick.t_ns != t):
                if tick is not None:
                    closed.append(self._run_tick(suit, state, rows.positions[run_start], rows))
                state.tick = _Open(t, run, run_start, run_end)
                if len(run) >= len(expected):
                    closed.append(self._run_tick(suit, state, rows.positions[run_end - 1], rows))
                continue
            for row in range(run_start, run_end):
                index = indices[row]
                expected.add(index)
                tick = state.tick
                if tick is not None and (tick.t_ns != t or index in tick.indices):
                    closed.append(self._run_tick(suit, state, rows.positions[row], rows))
                    tick = None
                if tick is None:
                    tick = state.tick = _Open(t)
                if tick.start is None:
                    tick.start = row
                tick.indices.append(index)
                tick.end = row + 1
                if len(tick.indices) >= len(expected):
                    closed.append(self._run_tick(suit, state, rows.positions[row], rows))

    @staticmethod
    def _tick_rows(tick: _Open, rows: _Rows | None) -> tuple[tuple[np.ndarray, ...], list[int]]:
        """The tick's samples as _Rows.COLUMNS, and their seq."""
        if tick.start is None:
            return tick.carry, tick.carry_seq
        here = slice(tick.start, tick.end)
        columns = tuple(column[here] for column in rows.columns)
        seq = rows.seq[here]
        if tick.carry is None:
            return columns, seq
        return tuple(np.concatenate(pair) for pair in zip(tick.carry, columns)), tick.carry_seq + seq

    def _run_tick(self, suit: str, state: _SuitState, tag: Any, rows: _Rows | None) -> Tick:
        open_tick, state.tick = state.tick, None
        (gyr, acc, mag, mag_valid, t_ns, index, dt, restarted), seq = self._tick_rows(open_tick, rows)
        started = time.perf_counter()
        q, rate, cov_trace = state.bank.update(index, gyr, acc, mag, dt, mag_valid)
        self.bank_s += time.perf_counter() - started
        self.ticks += 1
        q = np.asarray(q, dtype=float)
        state.q_E_S[index] = q
        state.present[index] = True
        tick = Tick()
        tick.suit, tick.tag, tick.t_ns, tick.pose_seq = suit, tag, open_tick.t_ns, state.pose_seq
        tick.index, tick.sample_t_ns, tick.seq = index, t_ns, seq
        tick.q, tick.rate, tick.cov_trace = q, np.asarray(rate, dtype=float), np.asarray(cov_trace, dtype=float)
        tick.restarted = restarted
        tick.q_E_S, tick.present, tick.calibration = state.q_E_S.copy(), state.present.copy(), state.calibration
        state.pose_seq += 1
        return tick

    def _postures(self, ticks: list[Tick]) -> None:
        """The posture after each tick, one vectorised pass per suit and calibration in force."""
        from margsuit.skeleton.posture import compute_postures

        groups: dict[tuple[str, int], list[Tick]] = {}
        for tick in ticks:
            groups.setdefault((tick.suit, id(tick.calibration)), []).append(tick)
        for group in groups.values():
            q_E_B, positions, angles = compute_postures(
                self.body,
                group[0].calibration,
                np.stack([tick.q_E_S for tick in group]),
                np.stack([tick.present for tick in group]),
            )
            for tick, q_row, positions_row, angles_row in zip(group, q_E_B, positions, angles):
                tick.q_E_B, tick.positions, tick.angles = q_row, positions_row, angles_row


def _decode_samples(payloads: list[Any]) -> list[Any]:
    """ImuSample JSON (or decoded samples) -> samples (None for one that does not decode); one decoder call for a batch."""
    if not payloads or not isinstance(payloads[0], (bytes, bytearray, memoryview)):
        return payloads
    try:
        return _samples_decoder.decode(b"[" + b",".join(payloads) + b"]")
    except msgspec.DecodeError:
        samples = []
        for payload in payloads:
            try:
                samples.append(_sample_decoder.decode(payload))
            except msgspec.DecodeError as error:
                log.warning("skipped an imu sample that does not decode: %s", error)
                samples.append(None)
        return samples


def _rows(state: _SuitState, samples: list[Any], index: list[int], positions: list[int]) -> _Rows:
    """A suit's samples of a batch as _Rows; dt and restarted from the sample before of the same
    segment (in this batch, else ``state.last_t_ns``, which then moves on to this batch's last)."""
    flat = np.array([s.gyr + s.acc + (s.mag if s.mag is not None else _NAN3) for s in samples], dtype=float).reshape(-1, 9)
    t_list = [s.t_ns for s in samples]
    t_ns = np.array(t_list, dtype=np.int64)
    segment = np.array(index, dtype=np.intp)
    # The previous time of each row's segment: sort by segment (stable), look one row back.
    order = np.argsort(segment, kind="stable")
    sorted_segment, sorted_t = segment[order], t_ns[order]
    same = sorted_segment[1:] == sorted_segment[:-1]
    last = np.empty_like(t_ns)
    last[order] = np.concatenate([state.last_t_ns[sorted_segment[:1]], np.where(same, sorted_t[:-1], state.last_t_ns[sorted_segment[1:]])])
    newest = np.append(~same, True)  # the last row of each segment
    state.last_t_ns[sorted_segment[newest]] = sorted_t[newest]
    restarted = last < 0
    columns = (
        np.ascontiguousarray(flat[:, 0:3]),
        np.ascontiguousarray(flat[:, 3:6]),
        np.ascontiguousarray(flat[:, 6:9]),
        np.array([s.mag is not None and not s.flags & messages.FLAG_MAG_INVALID for s in samples], dtype=bool),
        t_ns,
        segment,
        np.where(restarted, 0.0, (t_ns - last) * 1e-9),
        restarted,
    )
    return _Rows(columns, [s.seq for s in samples], t_list, index, positions)


def _outputs(ticks: list[Tick]) -> list[Output]:
    out: list[Output] = []
    for tick in ticks:
        out += [(tick.suit, segment, orientation) for segment, orientation in tick.orientations()]
        out.append((tick.suit, None, tick.pose()))
    return out


def reestimate_batches(recording: Any, reestimator: Reestimator) -> Iterator[list[Tick]]:
    """Offline: the ticks of every chunk of a scanned recording (imu and calibration channels), then the open ones."""
    routes: dict[int, tuple[str, int] | None] = {}
    for batch in recording.batches():
        events: list[Event] = []
        for position, (channel_id, _log_time, _publish_time, data) in enumerate(batch):
            route = routes.get(channel_id, False)
            if route is False:
                route = routes[channel_id] = _route(recording.contents.channels.get(channel_id))
            if route is None:
                continue
            if route[1] == CALIBRATION:
                data = messages.decode(CalibrationRecord, data)
            events.append((position, route[0], route[1], data))
        if events:
            yield reestimator.feed(events)
    yield reestimator.finish_ticks()


def _route(channel: Any) -> tuple[str, int] | None:
    """(suit, segment index or CALIBRATION) of a channel the re-estimation reads, else None."""
    if channel is None or channel.message_encoding != "json":
        return None
    parts = channel.topic.split("/")
    if len(parts) == 4 and parts[0] == "margsuit" and parts[2] == "imu" and parts[3] in INDEX:
        return parts[1], INDEX[parts[3]]
    if len(parts) == 3 and parts[0] == "margsuit" and not parts[1].startswith("@") and parts[2] == "calibration":
        return parts[1], CALIBRATION
    return None


def reestimator_for(recording: Any, filter_name: str | None = None, calibration: Any = None) -> Reestimator:
    """A Reestimator set up from a scanned recording (body, filter and calibration metadata)."""
    from margsuit.server.mcap_io import metadata_values

    metadata = {name: metadata_values(values) for name, values in recording.contents.metadata.items()}
    configuration = metadata.get("configuration") or metadata.get("config") or {}
    name = filter_name or configuration.get("filter_name") or configuration.get("filter") or DEFAULT_FILTER
    body = body_of(metadata.get("body"))
    expected: dict[str, set[str]] = {}
    for channel in recording.contents.channels.values():
        parts = channel.topic.split("/")
        if len(parts) == 4 and parts[0] == "margsuit" and parts[2] == "imu":
            expected.setdefault(parts[1], set()).add(parts[3])
    recorded = metadata.get("calibration") or None
    return Reestimator(str(name), body, calibration, recorded, expected)


def body_of(values: dict[str, Any] | None) -> Any:
    """The body model a recording's ``body`` metadata describes (height, lengths), else 1.75 m."""
    from margsuit.skeleton.body import BodyModel

    if not values:
        return BodyModel.from_height(1.75)
    try:
        height = float(values.get("height_m", 1.75))
        lengths = values.get("lengths")
        return BodyModel.from_height(height, lengths=dict(lengths) if isinstance(lengths, dict) else None)
    except (TypeError, ValueError, UserError):
        return BodyModel.from_height(1.75)
