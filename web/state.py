"""What the bus has told the viewer: the newest message of each stream, and the answers to its
requests, under one lock (Zenoh callbacks write, the render thread reads)."""

from __future__ import annotations

import dataclasses
import threading

from margsuit.server.transport import messages

ANSWERED_REQUESTS = 16  # requests whose answers are kept (the panel shows the newest)


@dataclasses.dataclass
class SuitState:
    """The newest messages of one suit."""

    name: str
    pose: messages.Pose | None = None
    poses_received: int = 0
    status: messages.Status | None = None
    status_received_s: float = 0.0  # time.monotonic() of its arrival
    workers: dict[str, messages.Status] = dataclasses.field(default_factory=dict)
    silent: frozenset[str] = frozenset()
    calibration: messages.CalibrationRecord | None = None  # the newest, whoever asked for it
    calibration_wall_s: float = 0.0  # time.time() of its arrival
    unasked_refusal: messages.CalibrationRefusal | None = None  # the newest of a calibration no command asked for (start-up)
    unasked_refusal_wall_s: float = 0.0


@dataclasses.dataclass(frozen=True)
class Answer:
    """A CalibrationRecord or CalibrationRefusal that answers a request, with its arrival."""

    message: messages.CalibrationRecord | messages.CalibrationRefusal
    received_s: float  # time.monotonic()
    wall_s: float  # time.time()

    @property
    def refused(self) -> bool:
        return isinstance(self.message, messages.CalibrationRefusal)


@dataclasses.dataclass
class Request:
    """A calibrate or heading reset sent to some suits, waiting for the pose service's answers."""

    id: str  # the commands' request_id
    action: str  # "calibrate" or "heading_reset"
    flow: str  # the calibration asked for ("npose", "npose+tpose", ...); "" for a heading reset
    label: str  # for the panel: "Heading reset", "Calibrate (N-pose)"
    suits: list[str]
    sent_s: float  # time.monotonic(), taken before the commands went out
    wall_s: float  # time.time() of the same moment
    deadline_s: float  # no answer by then: the panel says so


class BusState:
    """Every suit's newest messages, the recorder's and replay's state, and the requests' answers."""

    def __init__(self, suits: list[str]) -> None:
        self.lock = threading.Lock()
        self.suits = {name: SuitState(name) for name in suits}
        self.record: messages.RecordState | None = None
        self.record_received_s = 0.0
        self.replay: messages.ReplayState | None = None
        self._answers: dict[str, dict[str, list[Answer]]] = {}  # request_id -> suit -> answers in arrival order

    def add_answer(self, suit: str, answer: Answer) -> None:
        """Keep an answer to a request (call under ``lock``)."""
        request_id = answer.message.request_id
        per_suit = self._answers.get(request_id)
        if per_suit is None:
            per_suit = self._answers[request_id] = {}
            while len(self._answers) > ANSWERED_REQUESTS:
                self._answers.pop(next(iter(self._answers)))
        per_suit.setdefault(suit, []).append(answer)

    def answers(self, request_id: str) -> dict[str, list[Answer]]:
        """The answers to one request so far, per suit (call under ``lock``)."""
        return {suit: list(answers) for suit, answers in self._answers.get(request_id, {}).items()}
