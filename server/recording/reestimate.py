"""Re-estimation: raw imu samples of a recording through the filters and the skeleton again.

Deterministic by construction: one process, samples taken in file order, one filter bank
per suit, no clocks. Samples of a suit that share a sensor time form one tick (all sensors
of a hub frame or simulator step share t, as in the pose service); a tick is run as one
``bank.update`` and gives one Pose, as soon as every segment seen in the suit has reported
it, or when a sample of a later time arrives. dt of a segment's first sample is 0, as in the
live worker. Calibration: the one given, else the recorded one in force (metadata
``calibration``, then each ``margsuit/<suit>/calibration`` record as it comes by).

Samples come in batches (``feed``: a chunk of a recording at a time; ``submit_rows`` for
columns): the JSON of a batch is decoded in one call, each suit's samples become arrays once, a
tick is a slice of them, and the postures of all the batch's ticks are computed in one vectorised
pass (``compute_postures``, equal to a loop of ``compute_posture``). Messages are built only on
request (``Tick.orientations``, ``Tick.pose``), so that no one pays for those nobody reads.

``feed`` is ``submit`` then ``collect``. With ``parallel`` the banks live in a forked process of
their own that runs each submitted batch's bank calls, in order, while this process goes on
(reading, decoding, postures, publishing); a caller submits a few batches ahead and collects them
in order. The calls and their inputs are those of one process, and so are the results.
"""

from __future__ import annotations

import bisect
import collections
import gc
import itertools
import logging
import multiprocessing
import os
import pickle
import signal
import time
import weakref
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
from margsuit.server.transport import messages
from margsuit.server.transport.messages import (
    CalibrationRecord,
    ImuSample,
    Orientation,
    Pose,
)
from margsuit.skeleton.segments import INDEX, SEGMENTS

from margsuit.errors import UserError

log = logging.getLogger(__name__)

DEFAULT_FILTER = "marins"
WORKER_ID = "reestimate"
CALIBRATION = -1  # segment index of a feed event that is a calibration record
PIECE = 1024  # messages of a chunk submitted at once when the banks run in parallel (~30-70 ticks of one suit)
AHEAD = 8  # pieces submitted before the oldest is collected (~70 ms of one suit's bank calls: slack for a busy machine)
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
        "q_E_S", "present", "calibration", "foot_contact", "q_E_B", "positions", "angles", "inputs",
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


@dataclass
class Pending:
    """A submitted batch: its closed ticks (filter outputs to come) and what ``collect`` needs."""

    ticks: list[Tick]
    events: Sequence[Event] | None
    sort: bool
    token: int


def can_run_in_parallel() -> bool:
    """Whether the banks get a process of their own (``parallel=None``): fork to start it in
    milliseconds (spawn would take 0.2-0.3 s to import numpy and the filters again), at least 2
    cores to run on, and one of them free by the 1-minute load average. On a machine busy with
    other work the bank process would share a core with this one and lose to one process (here,
    with 3-10 other jobs running: 0.5-1.1 x its speed)."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):
        load = 0.0
    return cores >= 2 and load < cores - 0.5 and "fork" in multiprocessing.get_all_start_methods()


Job = tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # suit, index, gyr, acc, mag, dt, mag_valid


def _run_jobs(banks: dict[str, Any], make: Any, jobs: Sequence[Job]) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One bank.update per job, in order (a bank per suit, made on first use): q, rate and
    cov_trace of all the jobs' rows, and the seconds spent inside the banks."""
    rows = sum(len(job[1]) for job in jobs)
    q, rate, trace = np.empty((rows, 4)), np.empty((rows, 3)), np.empty(rows)
    spent, row = 0.0, 0
    clock = time.perf_counter
    for suit, index, gyr, acc, mag, dt, mag_valid in jobs:
        bank = banks.get(suit)
        if bank is None:
            bank = banks[suit] = make()
        started = clock()
        out = bank.update(index, gyr, acc, mag, dt, mag_valid)
        spent += clock() - started
        end = row + len(index)
        q[row:end], rate[row:end], trace[row:end] = out
        row = end
    return q, rate, trace, spent


def _jobs(ticks: Sequence[Tick]) -> list[Job]:
    jobs = [(tick.suit, tick.index, *tick.inputs) for tick in ticks]
    for tick in ticks:
        tick.inputs = None
    return jobs


class _LocalBanks:
    """The filter banks in this process: a batch runs as it is submitted."""

    def __init__(self, filter_name: str):
        from margsuit.estimator import make_bank

        self._make = lambda: make_bank(filter_name, len(SEGMENTS))
        self.banks: dict[str, Any] = {}
        self.bank_s = 0.0
        self._done: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._next = 0

    def submit(self, ticks: Sequence[Tick]) -> int:
        *out, spent = _run_jobs(self.banks, self._make, _jobs(ticks))
        self.bank_s += spent
        token, self._next = self._next, self._next + 1
        self._done[token] = tuple(out)
        return token

    def results(self, token: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._done.pop(token)

    def reset(self) -> None:
        self.banks.clear()
        self._done.clear()

    def close(self) -> None:
        self.reset()


class _BankProcess:
    """The filter banks in a process of their own, forked (the modules already loaded), fed a
    batch of ticks at a time over a pipe as concatenated arrays; results come back in order over
    another. The bank calls and their inputs are those of _LocalBanks, so are the results, bit for
    bit. At most a pipe's capacity of requests is in flight, so that a send never waits on a bank
    process that is itself waiting for its replies to be read."""

    def __init__(self, filter_name: str):
        self._filter_name = filter_name
        self._process: Any = None  # started on the first submit (after the caller's set-up, e.g. a GC freeze)
        self.bank_s = 0.0
        self.process_cpu_s = 0.0  # CPU time the bank process spent on the batches (unpacking them, the bank calls)
        self._next = 0  # the next token
        self._in_flight: collections.deque[tuple[int, int]] = collections.deque()  # (token, request bytes), replies come in this order
        self._in_flight_bytes = 0
        self._keep_from = 0  # replies of earlier tokens are dropped (a reset came after them)
        self._done: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _start(self) -> None:
        context = multiprocessing.get_context("fork")
        request_reader, self._requests = context.Pipe(duplex=False)
        self._replies, reply_writer = context.Pipe(duplex=False)
        self._capacity = _widen(self._requests.fileno())
        _widen(reply_writer.fileno())
        self._process = context.Process(
            target=_serve_banks,
            args=(request_reader, reply_writer, (self._requests, self._replies), self._filter_name),
            name="margsuit-reestimate-banks",
            daemon=True,
        )
        self._process.start()
        request_reader.close()
        reply_writer.close()
        self._finalizer = weakref.finalize(self, _end_bank_process, self._requests, self._replies, self._process)

    def submit(self, ticks: Sequence[Tick]) -> int:
        token, self._next = self._next, self._next + 1
        if not ticks:
            self._done[token] = (np.empty((0, 4)), np.empty((0, 3)), np.empty(0))
            return token
        jobs = _jobs(ticks)
        columns = [np.concatenate(column) for column in list(zip(*jobs))[1:]]
        lengths = [len(job[1]) for job in jobs]
        size = self._send(("run", [job[0] for job in jobs], lengths, *columns))
        self._in_flight.append((token, size))
        self._in_flight_bytes += size
        return token

    def results(self, token: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        while token not in self._done:
            if not self._in_flight:
                raise RuntimeError(f"re-estimation: batch {token} was never submitted, or dropped by a reset")
            self._receive()
        return self._done.pop(token)

    def _receive(self) -> None:
        try:
            reply = pickle.loads(self._replies.recv_bytes())
        except (EOFError, OSError):
            raise RuntimeError(f"re-estimation: the filter bank process ended (exit code {self._process.exitcode})") from None
        token, size = self._in_flight.popleft()
        self._in_flight_bytes -= size
        if reply[0] != "ok":
            raise RuntimeError(f"re-estimation: the filter bank process failed: {reply[1]}")
        self.bank_s += reply[4]
        self.process_cpu_s += reply[5]
        if token >= self._keep_from:
            self._done[token] = reply[1:4]

    def _send(self, message: Any) -> int:
        if self._process is None:
            self._start()
        payload = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        while self._in_flight and self._in_flight_bytes + len(payload) > self._capacity:
            self._receive()  # the pipe could fill: wait for the oldest reply first
        try:
            self._requests.send_bytes(payload)
        except OSError:
            raise RuntimeError(f"re-estimation: the filter bank process ended (exit code {self._process.exitcode})") from None
        return len(payload)

    def reset(self) -> None:
        """Fresh banks; the replies still to come are dropped as they arrive."""
        if self._process is not None:
            self._send(("reset",))
        self._keep_from = self._next
        self._done.clear()

    def close(self) -> None:
        if self._process is not None:
            self._finalizer()


PIPE_BYTES = 1 << 20  # asked of each pipe (Linux lets a process have up to /proc/sys/fs/pipe-max-size, 1 MiB by default)


def _widen(fd: int) -> int:
    """Enlarge a pipe to PIPE_BYTES where the system allows; returns its capacity less a margin for the framing."""
    capacity = 65536
    try:
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        capacity = fcntl.fcntl(fd, fcntl.F_GETPIPE_SZ)
    except (ImportError, AttributeError, OSError):
        pass
    return capacity - 4096


def _end_bank_process(requests: Any, replies: Any, process: Any) -> None:
    try:
        requests.send_bytes(pickle.dumps(None))
    except OSError:
        pass
    requests.close()
    replies.close()
    process.join(5.0)
    if process.is_alive():
        process.terminate()
        process.join(1.0)


def _serve_banks(requests: Any, replies: Any, parent_ends: tuple[Any, ...], filter_name: str) -> None:
    """The bank process: run each batch it is sent, reply with the outputs; end on None or when the parent goes."""
    for end in parent_ends:
        end.close()  # so that the parent's ends closing is seen here
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    # What came with the fork stays out of the collector's sight: a full collection would walk
    # (and so copy, page by page) the parent's whole heap, in the middle of a bank call.
    gc.freeze()
    from margsuit.estimator import make_bank

    banks: dict[str, Any] = {}
    make = lambda: make_bank(filter_name, len(SEGMENTS))  # noqa: E731
    while True:
        try:
            request = pickle.loads(requests.recv_bytes())
        except (EOFError, OSError):
            return
        if request is None:
            return
        if request[0] == "reset":
            banks.clear()
            continue
        cpu = time.thread_time()
        try:
            _, suits, lengths, index, gyr, acc, mag, dt, mag_valid = request
            bounds = np.cumsum([0, *lengths]).tolist()
            jobs = [
                (suit, index[a:b], gyr[a:b], acc[a:b], mag[a:b], dt[a:b], mag_valid[a:b])
                for suit, a, b in zip(suits, bounds, bounds[1:])
            ]
            reply: Any = ["ok", *_run_jobs(banks, make, jobs), 0.0]
        except Exception as error:  # noqa: BLE001 - reported to the parent, which raises it
            reply = ["error", f"{type(error).__name__}: {error}"]
        if reply[0] == "ok":
            reply[-1] = time.thread_time() - cpu
        try:
            replies.send_bytes(pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))
        except OSError:
            return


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
    calibration: Any
    fixed_calibration: bool
    last_t_ns: np.ndarray = field(default_factory=lambda: np.full(len(SEGMENTS), -1, dtype=np.int64))
    q_E_S: np.ndarray = field(default_factory=lambda: np.tile([1.0, 0.0, 0.0, 0.0], (len(SEGMENTS), 1)))
    present: np.ndarray = field(default_factory=lambda: np.zeros(len(SEGMENTS), dtype=bool))
    expected: set[int] = field(default_factory=set)  # segments seen so far in this suit
    tick: _Open | None = None
    pose_seq: int = 0
    foot_contact: Any = None  # places the root (root "feet"); None: the standing root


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
        parallel: bool | None = False,
        root: str = "feet",
    ):
        from margsuit.skeleton.body import BodyModel
        from margsuit.skeleton.calibration import Calibration
        from margsuit.skeleton.posture import ROOTS

        if root not in ROOTS:
            raise UserError(f"root must be one of {', '.join(ROOTS)} (got {root!r})")
        self.root = root

        self._calibration_type = Calibration
        self.filter_name = filter_name
        self.body = body if body is not None else BodyModel.from_height(1.75)
        self.calibration = calibration
        self.recorded_calibration = recorded_calibration
        self.expected_segments = {
            suit: {INDEX[name] for name in names if name in INDEX} for suit, names in (expected_segments or {}).items()
        }
        self.suits: dict[str, _SuitState] = {}
        parallel = can_run_in_parallel() if parallel is None else parallel
        self._banks: Any = _BankProcess(filter_name) if parallel else _LocalBanks(filter_name)
        self.ticks = 0

    @property
    def parallel(self) -> bool:
        """The filter banks run in a process of their own."""
        return isinstance(self._banks, _BankProcess)

    @property
    def bank_s(self) -> float:
        """s spent inside bank.update (in the bank process when parallel), for the benchmark's time split."""
        return self._banks.bank_s

    @property
    def bank_process_cpu_s(self) -> float:
        """CPU s of the bank process (0 when the banks run in this one)."""
        return getattr(self._banks, "process_cpu_s", 0.0)

    def close(self) -> None:
        """End the bank process (if any); the Reestimator is not used after."""
        self._banks.close()

    def __enter__(self) -> Reestimator:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def reset(self) -> None:
        """Forget all filter state (a seek or a loop starts afresh, identically); pending batches are dropped."""
        self.suits.clear()
        self._banks.reset()

    def _suit(self, name: str) -> _SuitState:
        state = self.suits.get(name)
        if state is None:
            if self.calibration is not None:
                calibration, fixed = self.calibration, True
            else:
                calibration, fixed = self._read_calibration(self.recorded_calibration), False
            state = self.suits[name] = _SuitState(calibration, fixed, foot_contact=self._new_foot_contact())
            state.expected = set(self.expected_segments.get(name, ()))
        return state

    def calibration_record(self, suit: str, record: CalibrationRecord) -> None:
        """A recorded calibration comes into force (unless one was given explicitly)."""
        from margsuit.skeleton.posture import IN_PLACE_CALIBRATIONS

        state = self._suit(suit)
        if not state.fixed_calibration:
            state.calibration = self._read_calibration(record.calibration, state.calibration)
            if record.method not in IN_PLACE_CALIBRATIONS:
                state.foot_contact = self._new_foot_contact()  # as live: the avatar starts again at the origin

    def _new_foot_contact(self) -> Any:
        from margsuit.skeleton.posture import FootContact

        return FootContact(self.body) if self.root == "feet" else None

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
        return self.collect(self.submit(events))

    def submit(self, events: Sequence[Event]) -> Pending:
        """``feed`` in two halves: the ticks of the batch are closed and their filter work handed
        to the banks (in their own process when parallel, which runs it meanwhile); ``collect``
        the Pending for the ticks, in submit order. A batch may be submitted before the ones
        before it are collected."""
        by_suit: dict[str, tuple[list[int], list[int], list[Any], list[tuple[int, Any]]]] = {}
        for position, (_tag, suit, index, payload) in enumerate(events):
            rows = by_suit.get(suit)
            if rows is None:
                rows = by_suit[suit] = ([], [], [], [])
            if index == CALIBRATION:
                rows[3].append((position, payload))
            else:
                rows[0].append(position)
                rows[1].append(index)
                rows[2].append(payload)
        closed: list[Tick] = []
        for suit, (positions, indices, payloads, calibrations) in by_suit.items():
            closed += self._feed_suit(suit, positions, indices, payloads, calibrations)
        return self._submit(closed, events, len(by_suit) > 1)

    def submit_rows(
        self,
        tags: np.ndarray,
        suit: np.ndarray,
        names: Sequence[str],
        index: np.ndarray,
        payloads: Sequence[Any],
        calibrations: Sequence[tuple[int, str, CalibrationRecord]] = (),
    ) -> Pending:
        """``submit`` for imu samples given as columns: tags (ints, in file order), suit (an index
        into ``names``), segment index and payload (ImuSample JSON) of each; calibration records as
        (tag, suit name, record). The ticks' tags are these tags."""
        closed: list[Tick] = []
        present = np.unique(suit).tolist() if len(names) > 1 else ([0] if len(tags) else [])
        suits = [names[s] for s in present]
        suits += sorted({name for _, name, _ in calibrations} - set(suits))
        for name in suits:
            if len(suits) == 1 and len(names) == 1:
                rows = None
            else:
                rows = np.flatnonzero(suit == names.index(name)) if name in names else np.zeros(0, dtype=np.intp)
            own = [(tag, record) for tag, suit_name, record in calibrations if suit_name == name]
            if rows is None:
                closed += self._feed_suit(name, tags.tolist(), index.tolist(), payloads, own)
            else:
                closed += self._feed_suit(name, tags[rows].tolist(), index[rows].tolist(), [payloads[row] for row in rows.tolist()], own)
        return self._submit(closed, None, len(suits) > 1)

    def collect(self, pending: Pending) -> list[Tick]:
        """The ticks of a submitted batch, filter outputs and postures in (see ``feed``)."""
        ticks = pending.ticks
        q, rate, cov_trace = self._banks.results(pending.token)
        row = 0
        suits = self.suits
        for tick in ticks:
            index = tick.index
            end = row + len(index)
            tick.q, tick.rate, tick.cov_trace = q[row:end], rate[row:end], cov_trace[row:end]
            row = end
            state = suits[tick.suit]
            state.q_E_S[index] = tick.q
            state.present[index] = True
            tick.q_E_S, tick.present = state.q_E_S.copy(), state.present.copy()
        self._postures(ticks)
        if pending.sort:
            ticks.sort(key=lambda tick: tick.tag)  # positions; stable within one event
        events = pending.events
        if events is not None:
            for tick in ticks:
                tick.tag = events[tick.tag][0]
        return ticks

    def _submit(self, closed: list[Tick], events: Sequence[Event] | None, sort: bool) -> Pending:
        self.ticks += len(closed)
        token = self._banks.submit(closed)
        return Pending(closed, events, sort, token)

    def finish_ticks(self) -> list[Tick]:
        """The open ticks of every suit, run (end of the recording); their tag is None."""
        closed = [self._close_tick(suit, state, None, None) for suit, state in self.suits.items() if state.tick is not None]
        return self.collect(self._submit(closed, None, False))

    def _feed_suit(
        self, suit: str, positions: list[int], indices: list[int], payloads: list[Any], calibrations: list[tuple[int, Any]]
    ) -> list[Tick]:
        """One suit's imu samples of a batch (positions in file order) and its calibration records
        (position, record) into ticks."""
        state = self._suit(suit)
        decoded = _decode_samples(payloads)
        if decoded and decoded[-1] is _SKIPPED:  # some did not decode (marked None)
            decoded.pop()
            kept = [row for row, sample in enumerate(decoded) if sample is not None]
            decoded, indices, positions = [decoded[r] for r in kept], [indices[r] for r in kept], [positions[r] for r in kept]
        rows = _rows(state, decoded, indices, positions)
        closed: list[Tick] = []
        # Calibration records split the rows into stretches; each comes into force between two.
        begin = 0
        for position, record in calibrations:
            end = bisect.bisect_left(rows.positions, position, begin)
            self._stretch(suit, state, rows, begin, end, closed)
            self.calibration_record(suit, record)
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
                    closed.append(self._close_tick(suit, state, rows.positions[run_start], rows))
                state.tick = _Open(t, run, run_start, run_end)
                if len(run) >= len(expected):
                    closed.append(self._close_tick(suit, state, rows.positions[run_end - 1], rows))
                continue
            for row in range(run_start, run_end):
                index = indices[row]
                expected.add(index)
                tick = state.tick
                if tick is not None and (tick.t_ns != t or index in tick.indices):
                    closed.append(self._close_tick(suit, state, rows.positions[row], rows))
                    tick = None
                if tick is None:
                    tick = state.tick = _Open(t)
                if tick.start is None:
                    tick.start = row
                tick.indices.append(index)
                tick.end = row + 1
                if len(tick.indices) >= len(expected):
                    closed.append(self._close_tick(suit, state, rows.positions[row], rows))

    @staticmethod
    def _tick_rows(tick: _Open, rows: _Rows | None) -> tuple[tuple[np.ndarray, ...], list[int]]:
        """The tick's samples as _Rows.COLUMNS, and their seq."""
        if tick.start is None:
            return tick.carry, tick.carry_seq
        here = slice(tick.start, tick.end)
        columns = [column[here] for column in rows.columns]
        seq = rows.seq[here]
        if tick.carry is None:
            return columns, seq
        return [np.concatenate(pair) for pair in zip(tick.carry, columns)], tick.carry_seq + seq

    def _close_tick(self, suit: str, state: _SuitState, tag: Any, rows: _Rows | None) -> Tick:
        """The open tick, closed: its samples become the bank's inputs (run on submit, or collect)."""
        open_tick, state.tick = state.tick, None
        (gyr, acc, mag, mag_valid, t_ns, index, dt, restarted), seq = self._tick_rows(open_tick, rows)
        tick = Tick()
        tick.suit, tick.tag, tick.t_ns, tick.pose_seq = suit, tag, open_tick.t_ns, state.pose_seq
        tick.index, tick.sample_t_ns, tick.seq = index, t_ns, seq
        tick.restarted = restarted
        tick.inputs = (gyr, acc, mag, dt, mag_valid)
        tick.calibration = state.calibration
        tick.foot_contact = state.foot_contact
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
                foot_contacts=[tick.foot_contact for tick in group] if self.root == "feet" else None,
            )
            for tick, q_row, positions_row, angles_row in zip(group, q_E_B, positions, angles):
                tick.q_E_B, tick.positions, tick.angles = q_row, positions_row, angles_row


_SKIPPED = object()  # last of _decode_samples' list when some samples did not decode


def _decode_samples(payloads: list[Any]) -> list[Any]:
    """ImuSample JSON (or decoded samples) -> samples; one decoder call for a batch. When some do
    not decode: None for those, and _SKIPPED appended."""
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
        samples.append(_SKIPPED)
        return samples


def _rows(state: _SuitState, samples: list[Any], index: list[int], positions: list[int]) -> _Rows:
    """A suit's samples of a batch as _Rows; dt and restarted from the sample before of the same
    segment (in this batch, else ``state.last_t_ns``, which then moves on to this batch's last)."""
    if not samples:
        empty = np.zeros((0, 3))
        none = np.zeros(0, dtype=bool)
        return _Rows((empty, empty, empty, none, np.zeros(0, np.int64), np.zeros(0, np.intp), np.zeros(0), none), [], [], [], [])
    flat = np.fromiter(
        itertools.chain.from_iterable(s.gyr + s.acc + (s.mag or _NAN3) for s in samples), dtype=float, count=9 * len(samples)
    ).reshape(-1, 9)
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


def reestimate_batches(recording: Any, reestimator: Reestimator, piece: int = 0, ahead: int = 0) -> Iterator[list[Tick]]:
    """Offline: the ticks of a scanned recording (imu and calibration channels) a piece of at most
    ``piece`` messages of a chunk at a time (0: whole chunks), then the open ones; a tick's tag is
    the position in its chunk of the message that closed it. ``ahead`` pieces are submitted before
    the oldest is collected, so that a parallel Reestimator filters them while this process does
    the postures (default: PIECE and AHEAD when parallel)."""
    if reestimator.parallel:
        piece, ahead = piece or PIECE, ahead or AHEAD
    channels = recording.contents.channels
    routes = {channel_id: _route(channel) for channel_id, channel in channels.items()}
    names = sorted({route[0] for route in routes.values() if route is not None})
    kinds = np.full(max(channels, default=-1) + 1, _NOT_READ, dtype=np.int64)  # channel -> segment index or CALIBRATION
    suits = np.full(len(kinds), -1, dtype=np.int64)  # channel -> index into names
    for channel_id, route in routes.items():
        if route is not None:
            kinds[channel_id], suits[channel_id] = route[1], names.index(route[0])
    pending: collections.deque[Pending] = collections.deque()
    for block in recording.blocks():
        channel = block.channel
        known = channel < len(kinds)
        kind = np.where(known, kinds[np.where(known, channel, 0)], _NOT_READ)
        step = piece or len(block)
        for begin in range(0, len(block), step):
            here = kind[begin : begin + step]
            imu = np.flatnonzero(here >= 0) + begin
            calibrations = []
            for row in (np.flatnonzero(here == CALIBRATION) + begin).tolist():
                try:
                    calibrations.append((row, names[suits[channel[row]]], messages.decode(CalibrationRecord, block.payload(row))))
                except msgspec.DecodeError:
                    log.warning("ignored a calibration record that does not decode")
            if imu.size or calibrations:
                pending.append(reestimator.submit_rows(imu, suits[channel[imu]], names, kind[imu], block.payloads(imu), calibrations))
            while len(pending) > ahead:
                yield reestimator.collect(pending.popleft())
    while pending:
        yield reestimator.collect(pending.popleft())
    yield reestimator.finish_ticks()


_NOT_READ = -2  # kind of a channel the re-estimation does not read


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


def reestimator_for(recording: Any, filter_name: str | None = None, calibration: Any = None, parallel: bool | None = None,
                    root: str | None = None) -> Reestimator:
    """A Reestimator set up from a scanned recording (body, filter, root placement and calibration
    metadata); ``parallel`` None: the banks in a process of their own when ``can_run_in_parallel``."""
    from margsuit.server.recording.mcap_io import metadata_values

    metadata = {name: metadata_values(values) for name, values in recording.contents.metadata.items()}
    configuration = metadata.get("configuration") or metadata.get("config") or {}
    name = filter_name or configuration.get("filter_name") or configuration.get("filter") or DEFAULT_FILTER
    from margsuit.estimator import FILTER_NAMES

    if str(name) not in FILTER_NAMES:
        raise UserError(
            f"the recording's filter {name!r} is not one of this version's ({', '.join(FILTER_NAMES)}): choose one with --filter"
        )
    body = body_of(metadata.get("body"))
    expected: dict[str, set[str]] = {}
    for channel in recording.contents.channels.values():
        parts = channel.topic.split("/")
        if len(parts) == 4 and parts[0] == "margsuit" and parts[2] == "imu":
            expected.setdefault(parts[1], set()).add(parts[3])
    recorded = metadata.get("calibration") or None
    root = root or str(configuration.get("root") or "feet")
    return Reestimator(str(name), body, calibration, recorded, expected, parallel, root)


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
