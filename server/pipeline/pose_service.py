"""The skeleton stage: segment orientations in, the avatar's pose out, at the sensor rate.

Subscribes ``margsuit/<suit>/orientation/*``; a pose for sensor time t is published on
``margsuit/<suit>/pose`` as soon as every active segment of the suit has reported t (all
sensors of a hub frame, or of a simulator tick, share t), or after ``FLUSH_S`` with whatever
arrived (a silent sensor never stalls the avatar). Calibration: ``calibrate`` collects the
orientations of a still wearer and derives q_S_B (skeleton/calibration.py); it can run from
the start of a session (``run --calibrate``) or on a ``calibrate`` command from the viewer.

- One pose (``npose``, ``tpose``): the next CALIBRATION_WINDOW_S must be still, else refused.
  After an N-pose the next REFINE_S of motion is kept: if it bends the knees (a few steps), the
  hinge axes give the wearer's facing and the limbs' alignment (calibrate_hinges) and replace
  the one-pose result, which had to assume the wearer faced +x.
- Two poses (``npose+tpose``, ``npose+forward_bend``): the first window is the N-pose (still,
  else refused); then the service watches for the next still window in the second pose and
  calibrates from both (calibrate_two_pose); none within SECOND_POSE_TIMEOUT_S is refused.

Every answer carries the command's ``request_id``: a CalibrationRecord on
``margsuit/<suit>/calibration`` when applied, a CalibrationRefusal with its reason on
``margsuit/<suit>/calibration_refusal`` when not (the person at the suit sees it in the viewer).
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh
from margsuit.server.pipeline import scheduling
from margsuit.server.transport import bus, messages
from margsuit.server.transport.messages import (
    CalibrationRecord,
    CalibrationRefusal,
    Command,
    Orientation,
    Pose,
)
from margsuit.skeleton.body import BodyModel
from margsuit.skeleton.defaults import DEFAULT_ROOT, default_body
from margsuit.skeleton.calibration import (
    Calibration,
    CalibrationError,
    calibrate,
    calibrate_hinges,
    calibrate_two_pose,
    parse_flow,
)
from margsuit.skeleton.posture import (
    ANGLE_NAMES,
    IN_PLACE_CALIBRATIONS,
    ROOTS,
    FootContact,
    compute_postures,
)
from margsuit.skeleton.segments import INDEX, SEGMENTS

log = logging.getLogger("margsuit.pose")

FLUSH_S = 0.25  # publish an incomplete pose after this long (s)
QUEUE_LENGTH = 1 << 16  # orientations waiting for the assembly thread (Zenoh blocks its sender beyond)
ACTIVE_S = 1.0  # a segment silent this long no longer holds poses back (s)
CALIBRATION_WINDOW_S = 1.5  # stillness window a calibration uses (s of sensor time)
CALIBRATION_SETTLE_S = 0.5  # skip this long after the start before a start-up calibration (s)
SECOND_POSE_TIMEOUT_S = 15.0  # the second pose of a two-pose calibration must be held within this (s)
SECOND_POSE_CHECK_S = 0.1  # how often the window is tested for the second pose (s of sensor time)
REFINE_S = 6.0  # motion after an N-pose used to find the facing from the knees (s of sensor time)


@dataclass
class _Capture:
    """Orientations collected for a calibration in progress.

    stage "first": the first (or only) still pose; "second": watching for the second pose;
    "refine": motion after a one-pose N-pose, for the hinge axes.
    """

    flow: str
    stage: str = "first"
    start_t_ns: int | None = None
    samples: list[np.ndarray] = field(default_factory=list)
    times: list[int] = field(default_factory=list)
    first: np.ndarray | None = None  # (T, 15, 4) the N-pose, once taken
    next_check_t_ns: int = 0
    last_refusal: str = ""
    request_id: str = ""  # of the calibrate command; empty for a start-up calibration


_IDENTITY = (1.0, 0.0, 0.0, 0.0)


@dataclass
class _Suit:
    """One suit's assembly state. Rows are plain Python (tuples, lists): an orientation touches no numpy."""

    name: str
    publisher: zenoh.Publisher
    calibration_publisher: zenoh.Publisher
    refusal_publisher: zenoh.Publisher
    calibration: Calibration
    q_E_S: list = field(default_factory=lambda: [_IDENTITY] * len(SEGMENTS))  # latest q_E_S per segment
    present: tuple = (False,) * len(SEGMENTS)  # segments that ever reported
    last_seen: list = field(default_factory=lambda: [-math.inf] * len(SEGMENTS))  # monotonic s
    pending: dict[int, tuple[float, set[int]]] = field(default_factory=dict)  # t_ns -> (first seen, segments)
    last_pose_t_ns: int = -1
    seq: int = 0
    capture: _Capture | None = None
    first_t_ns: int | None = None
    startup_calibration: str | None = None
    active: int = 0  # segments that reported within ACTIVE_S: a tick is complete with this many
    foot_contact: FootContact | None = None  # places the root (ROOTS "feet"); None: the standing root


@dataclass
class _Frame:
    """A completed tick, its orientations as they were then, waiting to be composed and published."""

    suit: _Suit
    t_ns: int
    seq: int
    q_E_S: tuple
    present: tuple
    calibration: Calibration
    foot_contact: FootContact | None


def _reason(error: CalibrationError | str) -> str:
    """A calibration error's text without its "calibration refused: " lead (the answer says refused)."""
    return str(error).removeprefix("calibration refused: ")


class PoseService:
    """Composes the avatar of every suit seen on the bus; use as a context manager."""

    def __init__(
        self,
        session: zenoh.Session,
        body: BodyModel | None = None,
        calibration: Calibration | None = None,
        calibrate_at_start: str | None = None,
        calibration_path: str | None = None,
        root: str = DEFAULT_ROOT,
    ):
        if root not in ROOTS:
            raise ValueError(f"root must be one of {', '.join(ROOTS)}, got {root!r}")
        self.session = session
        self.root = root
        self.calibration_path = calibration_path
        self.body = body or default_body()
        self.initial_calibration = calibration or Calibration.identity()
        self.calibrate_at_start = calibrate_at_start
        self.suits: dict[str, _Suit] = {}
        self.lock = threading.Lock()
        self.poses_published = 0
        self._subscribers: list[zenoh.Subscriber] = []
        self._flusher: threading.Thread | None = None
        self._assembler: threading.Thread | None = None
        self._routes: dict[str, tuple[str, int] | None] = {}  # orientation key -> (suit, segment index)
        self._stop = threading.Event()
        self._realtime = False  # set on entry: yield after each pose only under real-time scheduling

    def __enter__(self) -> "PoseService":
        self._realtime = scheduling.current() == "realtime"
        # Orientations go through a channel to one assembly thread: a Python callback on Zenoh's
        # own thread costs more per message, and a thread that drains what arrived while it was
        # busy composes the poses of all the suits that completed meanwhile in one numpy pass.
        orientations = self.session.declare_subscriber("margsuit/*/orientation/*", zenoh.handlers.FifoChannel(QUEUE_LENGTH))
        self._subscribers.append(orientations)
        self._subscribers.append(self.session.declare_subscriber("margsuit/*/command", self._on_command))
        self._assembler = threading.Thread(target=self._assemble_loop, args=(orientations.handler,), name="pose-assembly",
                                           daemon=True)
        self._assembler.start()
        self._flusher = threading.Thread(target=self._flush_loop, name="pose-flush", daemon=True)
        self._flusher.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._flusher is not None:
            self._flusher.join(timeout=2)
        for subscriber in self._subscribers:
            subscriber.undeclare()  # closes the channel: the assembly thread ends
        if self._assembler is not None:
            self._assembler.join(timeout=2)
        with self.lock:
            for suit in self.suits.values():
                suit.publisher.undeclare()
                suit.calibration_publisher.undeclare()
                suit.refusal_publisher.undeclare()

    # ---- inputs (Zenoh callback threads) ----

    def _suit(self, name: str) -> _Suit:
        suit = self.suits.get(name)
        if suit is None:
            suit = _Suit(
                name,
                bus.publisher(self.session, bus.pose_key(name)),
                bus.publisher(self.session, bus.calibration_key(name)),
                bus.publisher(self.session, bus.calibration_refusal_key(name)),
                self.initial_calibration,
                startup_calibration=self.calibrate_at_start,
                foot_contact=self._new_foot_contact(),
            )
            self.suits[name] = suit
        return suit

    def _assemble_loop(self, channel) -> None:
        """Take in orientations as they come, in batches of whatever arrived meanwhile."""
        closed = False
        while not closed:
            try:
                batch = [channel.recv()]
            except zenoh.ZError:
                return  # the subscriber was undeclared and everything it got is taken in
            while len(batch) < 4096:
                try:
                    sample = channel.try_recv()
                except zenoh.ZError:
                    closed = True
                    break
                if sample is None:
                    break
                batch.append(sample)
            try:
                emitted = self._take_batch(batch)
            except Exception:
                log.exception("orientations dropped on an error")
                continue
            if emitted and self._realtime:
                os.sched_yield()  # let the stages that feed us run (server/pipeline/worker.py)

    def _route(self, key: str) -> tuple[str, int] | None:
        route = self._routes.get(key, False)
        if route is False:
            _, suit_name, _, segment = key.split("/")
            index = INDEX.get(segment)
            route = self._routes[key] = None if index is None else (suit_name, index)
        return route

    def _take_batch(self, batch: list) -> bool:
        """Ingest a batch of orientation samples; True when poses were published."""
        decode = messages.decode
        frames: list[_Frame] = []
        now = time.monotonic()
        with self.lock:
            for sample in batch:
                key = str(sample.key_expr)
                route = self._route(key)
                if route is None:
                    continue
                try:
                    message = decode(Orientation, sample.payload.to_bytes())
                except Exception:  # msgspec.ValidationError: not ours to crash on
                    log.warning("ignored a malformed orientation on %s", key)
                    continue
                suit = self.suits.get(route[0]) or self._suit(route[0])
                frame = self._ingest(suit, route[1], message, now)
                if frame is not None:
                    frames.append(frame)
            if frames:
                self._publish(frames)
        return bool(frames)

    def _on_command(self, sample: zenoh.Sample) -> None:
        suit_name = str(sample.key_expr).split("/")[1]
        try:
            command = messages.decode(Command, sample.payload.to_bytes())
        except Exception:
            log.warning("ignored a malformed command on %s", sample.key_expr)
            return
        request_id = command.request_id
        with self.lock:
            suit = self._suit(suit_name)
            if command.action == "calibrate":
                flow = str(command.args.get("pose", "npose"))
                try:
                    parse_flow(flow)
                except CalibrationError as error:
                    self._refuse(suit, flow, str(error), request_id)
                    return
                previous = suit.capture
                if previous is not None:
                    self._refuse(suit, "npose+hinges" if previous.stage == "refine" else previous.flow,
                                 "a new calibrate command came before this one finished", previous.request_id)
                suit.capture = _Capture(flow, request_id=request_id)
                log.info("%s: calibrating (%s), hold still for %.1f s", suit_name, flow, CALIBRATION_WINDOW_S)
            elif command.action == "heading_reset":
                if not any(suit.present):
                    self._refuse(suit, "heading_reset", f"no orientations from {suit_name} have arrived yet: is the suit streaming?",
                                 request_id)
                    return
                try:
                    suit.calibration = suit.calibration.with_heading_reset(np.array(suit.q_E_S), present=np.array(suit.present))
                except CalibrationError as error:
                    self._refuse(suit, "heading_reset", str(error), request_id)
                    return
                self._publish_calibration(suit, "heading_reset", suit.last_pose_t_ns, request_id)
                log.info("%s: heading reset", suit_name)

    # ---- assembly (under self.lock) ----

    def _ingest(self, suit: _Suit, index: int, message: Orientation, now: float) -> _Frame | None:
        """Take in one orientation; the frame of its tick when it completed it."""
        suit.q_E_S[index] = message.q
        last_seen = suit.last_seen
        if now - last_seen[index] >= ACTIVE_S:
            last_seen[index] = now
            suit.active = sum(1 for seen in last_seen if now - seen < ACTIVE_S)  # a segment (re)joined
            if not suit.present[index]:
                suit.present = suit.present[:index] + (True,) + suit.present[index + 1:]
        last_seen[index] = now
        t_ns = message.t_ns
        if suit.first_t_ns is None:
            suit.first_t_ns = t_ns
        if t_ns <= suit.last_pose_t_ns:
            return None  # a late sample of a tick already shown: its orientation is kept for the next pose
        pending = suit.pending.get(t_ns)
        if pending is None:
            pending = suit.pending[t_ns] = (now, set())
        reported = pending[1]
        reported.add(index)
        if len(reported) >= suit.active:
            return self._complete(suit, t_ns)
        return None

    def _complete(self, suit: _Suit, t_ns: int) -> _Frame:
        """Close the tick ``t_ns`` (and any older one still open): its frame, as the suit stands now."""
        if len(suit.pending) == 1:
            suit.pending.clear()
        else:
            for pending_t in [t for t in suit.pending if t <= t_ns]:
                del suit.pending[pending_t]
        suit.last_pose_t_ns = t_ns
        self._calibration_step(suit, t_ns)
        frame = _Frame(suit, t_ns, suit.seq, tuple(suit.q_E_S), suit.present, suit.calibration, suit.foot_contact)
        suit.seq += 1
        return frame

    def _new_foot_contact(self) -> FootContact | None:
        return FootContact(self.body) if self.root == "feet" else None

    def _publish(self, frames: list[_Frame]) -> None:
        """Compose the poses of completed ticks (of any suits) in one pass and publish them in order."""
        q_E_B, positions, angles = compute_postures(
            self.body, [frame.calibration for frame in frames], [frame.q_E_S for frame in frames],
            [frame.present for frame in frames],
            foot_contacts=[frame.foot_contact for frame in frames] if self.root == "feet" else None,
        )
        segments = list(SEGMENTS)
        encode = messages.encode
        for frame, q_rows, position_rows, angle_row in zip(frames, q_E_B.tolist(), positions.tolist(), angles.tolist()):
            pose = Pose(
                t_ns=frame.t_ns,
                seq=frame.seq,
                segments=segments,
                q=q_rows,
                positions=position_rows,
                angles=dict(zip(ANGLE_NAMES, angle_row)),
                source_ns=time.time_ns(),
            )
            frame.suit.publisher.put(encode(pose))
        self.poses_published += len(frames)

    def _calibration_step(self, suit: _Suit, t_ns: int) -> None:
        if suit.startup_calibration and suit.first_t_ns is not None:
            if t_ns - suit.first_t_ns >= CALIBRATION_SETTLE_S * 1e9:
                suit.capture = _Capture(suit.startup_calibration)
                suit.startup_calibration = None
        capture = suit.capture
        if capture is None:
            return
        if capture.start_t_ns is None:
            capture.start_t_ns = t_ns
        capture.samples.append(np.array(suit.q_E_S))
        capture.times.append(t_ns)
        elapsed_s = (t_ns - capture.start_t_ns) / 1e9
        if capture.stage == "first":
            if elapsed_s >= CALIBRATION_WINDOW_S:
                self._first_pose(suit, capture, t_ns)
        elif capture.stage == "second":
            self._second_pose(suit, capture, t_ns, elapsed_s)
        elif elapsed_s >= REFINE_S:
            suit.capture = None
            try:
                refined = calibrate_hinges(capture.first, np.stack(capture.samples), every_joint=False)
            except CalibrationError as error:
                self._refuse(suit, "npose+hinges",
                             f"kept the N-pose calibration, which takes the wearer as facing +x: the {REFINE_S:.0f} s "
                             f"after it did not show the facing ({_reason(error)}); take a few steps after the N-pose",
                             capture.request_id)
                return
            suit.calibration = refined
            log.info("%s: calibrated (npose+hinges): the knees and elbows of the %.0f s after the N-pose gave the "
                     "wearer's facing", suit.name, REFINE_S)
            self._publish_calibration(suit, "npose+hinges", t_ns, capture.request_id)

    def _first_pose(self, suit: _Suit, capture: _Capture, t_ns: int) -> None:
        first, second = parse_flow(capture.flow)
        samples = np.stack(capture.samples)
        try:
            calibration = calibrate(samples, pose=first)
        except CalibrationError as error:
            suit.capture = None
            self._refuse(suit, capture.flow, _reason(error), capture.request_id)
            return
        if second is None:
            suit.calibration = calibration
            log.info("%s: calibrated (%s) from %d poses", suit.name, first, len(samples))
            self._publish_calibration(suit, first, t_ns, capture.request_id)
            if first != "npose":
                suit.capture = None
                return
        else:
            log.info("%s: npose taken; now hold the %s still for %.1f s", suit.name, second, CALIBRATION_WINDOW_S)
        capture.first = samples
        capture.stage = "second" if second else "refine"
        capture.start_t_ns, capture.samples, capture.times = t_ns, [], []

    def _second_pose(self, suit: _Suit, capture: _Capture, t_ns: int, elapsed_s: float) -> None:
        """Test the last CALIBRATION_WINDOW_S for a still second pose every SECOND_POSE_CHECK_S."""
        _, second = parse_flow(capture.flow)
        window_ns = CALIBRATION_WINDOW_S * 1e9
        while capture.times and t_ns - capture.times[0] > window_ns:
            capture.times.pop(0)
            capture.samples.pop(0)
        if elapsed_s >= SECOND_POSE_TIMEOUT_S:
            suit.capture = None
            self._refuse(suit, capture.flow,
                         f"no still {second} within {SECOND_POSE_TIMEOUT_S:.0f} s after the npose "
                         f"(last: {_reason(capture.last_refusal) if capture.last_refusal else 'no window'}); "
                         f"hold the {second} still for {CALIBRATION_WINDOW_S:.1f} s", capture.request_id)
            return
        if elapsed_s * 1e9 < window_ns or t_ns < capture.next_check_t_ns:
            return
        capture.next_check_t_ns = t_ns + int(SECOND_POSE_CHECK_S * 1e9)
        try:
            calibration = calibrate_two_pose(capture.first, np.stack(capture.samples), second)
        except CalibrationError as error:
            capture.last_refusal = str(error)  # still moving, or not yet in the second pose
            return
        suit.capture = None
        suit.calibration = calibration
        log.info("%s: calibrated (%s)", suit.name, capture.flow)
        self._publish_calibration(suit, capture.flow, t_ns, capture.request_id)

    def _save(self, suit: _Suit) -> None:
        """Store a new calibration in the calibration file, one per suit beyond the first."""
        if not self.calibration_path:
            return
        path = self.calibration_path
        if suit.name != "suit0":
            stem, dot, extension = path.rpartition(".")
            path = f"{stem}-{suit.name}.{extension}" if dot else f"{path}-{suit.name}"
        try:
            suit.calibration.to_toml(path)
            log.info("%s: calibration saved to %s", suit.name, path)
        except CalibrationError as error:
            log.error("%s: %s", suit.name, error)

    def _publish_calibration(self, suit: _Suit, method: str, t_ns: int, request_id: str = "") -> None:
        if method not in IN_PLACE_CALIBRATIONS:
            suit.foot_contact = self._new_foot_contact()  # the avatar starts again at the origin
        record = CalibrationRecord(t_ns=t_ns, seq=suit.seq, method=method, calibration=suit.calibration.to_dict(),
                                   request_id=request_id)
        suit.calibration_publisher.put(messages.encode(record))
        self._save(suit)

    def _refuse(self, suit: _Suit, method: str, reason: str, request_id: str) -> None:
        """Say on the bus (and in the log) that a calibration or heading reset was not applied, and why."""
        log.warning("%s: %s refused: %s", suit.name, "heading reset" if method == "heading_reset" else f"calibration ({method})",
                    reason)
        refusal = CalibrationRefusal(t_ns=max(suit.last_pose_t_ns, 0), seq=suit.seq, method=method, reason=reason,
                                     request_id=request_id)
        suit.refusal_publisher.put(messages.encode(refusal))

    def _flush_loop(self) -> None:
        while not self._stop.wait(FLUSH_S / 4):
            now = time.monotonic()
            with self.lock:
                frames = []
                for suit in self.suits.values():
                    # Segments silent for ACTIVE_S no longer hold poses back.
                    suit.active = sum(1 for seen in suit.last_seen if now - seen < ACTIVE_S)
                    due = [t for t, (first_seen, _) in suit.pending.items() if now - first_seen >= FLUSH_S]
                    if due:
                        frames.append(self._complete(suit, max(due)))
                if frames:
                    self._publish(frames)
