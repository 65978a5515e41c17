"""The message types of every stream of DESIGN.md, one Struct each, JSON on the wire.

Each type has a JSON Schema (``schema_of``) so that a standard MCAP reader decodes the
recording; msgspec encodes and decodes them in about a microsecond. Every message carries
the sensor time ``t_ns`` (int nanoseconds) and a sequence number ``seq``. Quaternions are
q_E_S or q_E_B, scalar first [w, x, y, z].
"""

from __future__ import annotations

import json
from typing import Any

import msgspec

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

FLAG_GYR_SATURATED = 1
FLAG_ACC_SATURATED = 2
FLAG_MAG_INVALID = 4


class ImuSample(msgspec.Struct, frozen=True):
    """One raw MARG sample of one sensor: ``margsuit/<suit>/imu/<segment>``."""

    t_ns: int  # sensor time, ns
    seq: int  # per-sensor sample counter
    gyr: Vec3  # rad/s, sensor frame
    acc: Vec3  # m/s^2, specific force, sensor frame
    mag: Vec3 | None = None  # uT, sensor frame; None on a 6-axis sensor
    flags: int = 0  # bit 0 gyr saturated, bit 1 acc saturated, bit 2 mag not valid
    sensor: int = -1  # hub index the sample came from


class Orientation(msgspec.Struct, frozen=True):
    """Filter output of one segment's sensor: ``margsuit/<suit>/orientation/<segment>``."""

    t_ns: int  # sensor time of the sample this estimate includes, ns
    seq: int  # seq of that sample
    q: Quat  # q_E_S
    rate: Vec3  # estimated angular rate, rad/s, sensor frame
    cov_trace: float  # trace of the EKF covariance
    worker: str = ""  # id of the worker that ran the filter
    restarted: bool = False  # True on the first output after a (re)initialisation


class Truth(msgspec.Struct, frozen=True):
    """The simulator's true sensor orientation: ``margsuit/<suit>/truth/<segment>``."""

    t_ns: int
    seq: int
    q: Quat  # true q_E_S


class Pose(msgspec.Struct, frozen=True):
    """The avatar at one sensor time: ``margsuit/<suit>/pose``."""

    t_ns: int  # sensor time of the newest sample included, ns
    seq: int  # pose counter
    segments: list[str]  # names, in the order of the arrays below
    q: list[Quat]  # q_E_B of every segment
    positions: list[Vec3]  # proximal joint position of every segment, m, earth frame
    angles: dict[str, float] = {}  # joint angles, deg (knee_l_flexion, ...)
    source_ns: int = 0  # wall time (time.time_ns) when the newest sample was published


class SensorHealth(msgspec.Struct, frozen=True):
    """Health of one sensor, part of ``Status``."""

    segment: str
    sensor: int
    rate_hz: float
    received: int
    dropped: int
    crc_errors: int = 0
    saturated: int = 0  # samples with a saturation flag
    last_seen_s: float = 0.0  # age of the newest sample, s
    silent: bool = False


class WorkerHealth(msgspec.Struct, frozen=True):
    worker: str
    pid: int
    host: str
    segments: list[str]  # "<suit>/<segment>" keys it runs
    updates: int  # samples filtered since start
    calls: int = 0  # filter-bank calls since start (updates / calls = mean batch)
    busy: float = 0.0  # fraction of the last status period spent filtering
    sensor_calibrations: list[str] = []  # "<suit>:<id>" of every sensor calibration it applies


class Status(msgspec.Struct, frozen=True):
    """``margsuit/<suit>/status``: acquisition health, or one worker's health."""

    t_ns: int  # wall time, ns
    seq: int
    source: str  # "sim", "serial:/dev/ttyUSB0", "replay:x.mcap", or "worker"
    sensors: list[SensorHealth] = []
    workers: list[WorkerHealth] = []
    events: list[str] = []  # human-readable events since the previous status


class Command(msgspec.Struct, frozen=True):
    """A request to the server: ``margsuit/<suit>/command`` (calibrate, record, seek, ...)."""

    t_ns: int
    seq: int
    action: str  # "calibrate", "heading_reset", "record_start", "record_stop", ...
    args: dict[str, Any] = {}
    request_id: str = ""  # chosen by the sender; the answers to this command carry it back


class RecordState(msgspec.Struct, frozen=True):
    """``margsuit/@control/record``: what the recorder is doing."""

    t_ns: int  # wall time, ns
    seq: int
    recording: bool
    path: str = ""  # file being written (or last written)
    messages: int = 0  # messages written to it so far
    error: str = ""  # last error (unwritable path, disk full), empty when fine


class ReplayState(msgspec.Struct, frozen=True):
    """``margsuit/@control/replay``: the position of a replay, for the viewer's timeline."""

    t_ns: int  # wall time, ns
    seq: int
    path: str
    position_s: float  # seconds since the recording's first message
    duration_s: float
    playing: bool
    speed: float  # 1.0 = recorded timing, 0 = as fast as possible
    loop: bool


class CalibrationRecord(msgspec.Struct, frozen=True):
    """``margsuit/<suit>/calibration``: the sensor-to-segment calibration in force (on change)."""

    t_ns: int  # sensor time when it was taken, ns
    seq: int
    method: str  # "npose", "tpose", "npose+tpose", "npose+hinges", "heading_reset", "file", "identity"
    calibration: dict[str, Any]  # skeleton.calibration.Calibration.to_dict()
    request_id: str = ""  # the Command it answers; empty for one taken without a command (run --calibrate)


class CalibrationRefusal(msgspec.Struct, frozen=True):
    """``margsuit/<suit>/calibration_refusal``: a calibration or heading reset not applied, and why.

    A stream of its own, not a CalibrationRecord: re-estimation and the foot contact act on every
    calibration record, and a refusal changes nothing.
    """

    t_ns: int  # sensor time of the suit's newest tick when refused, ns (0 before any)
    seq: int
    method: str  # what was asked: "npose", "npose+tpose", "heading_reset", ...; "npose+hinges": the facing from the steps after an N-pose
    reason: str  # for the person at the suit: what was wrong and what to do
    request_id: str = ""  # the Command it answers; empty for one taken without a command


class SensorCalibrationRecord(msgspec.Struct, frozen=True):
    """``margsuit/<suit>/sensor_calibration``: the sensor calibration in force, applied to the imu
    samples on their way into the filters (the imu streams stay as received)."""

    t_ns: int  # wall time it took effect, ns: every sample of the suit from then on is corrected with it
    seq: int
    id: str  # short hash of the numbers; workers report the ids they apply
    source: str  # the file it came from
    calibration: dict[str, Any]  # server.acquisition.sensor_calibration.SensorCalibration.to_dict()


class SensorErrorTruth(msgspec.Struct, frozen=True):
    """One simulated sensor's errors (see simulator.SensorErrors), part of ``SensorTruth``."""

    sensor: int  # hub index
    segment: str
    hard_iron: Vec3  # uT, sensor frame
    soft_iron: list[Vec3]  # rows of the symmetric 3x3 matrix: mag = soft_iron m + hard_iron
    gyr_offset: Vec3  # rad/s, the random walk of the bias included
    acc_offset: Vec3  # m/s^2, the random walk of the bias included
    acc_scale: Vec3  # 1 + the scale error of each axis: acc = diag(acc_scale) f + acc_offset


class SensorTruth(msgspec.Struct, frozen=True):
    """``margsuit/<suit>/sensor_truth``: the errors of the simulated raw sensors (``--source sim:raw``)."""

    t_ns: int
    seq: int
    sensors: list[SensorErrorTruth]


# Stream name (the key part after the suit) -> message type.
STREAMS: dict[str, type[msgspec.Struct]] = {
    "imu": ImuSample,
    "orientation": Orientation,
    "truth": Truth,
    "pose": Pose,
    "status": Status,
    "command": Command,
    "calibration": CalibrationRecord,
    "calibration_refusal": CalibrationRefusal,
    "sensor_calibration": SensorCalibrationRecord,
    "sensor_truth": SensorTruth,
}

# Session-wide keys under margsuit/@control/ -> message type.
CONTROL_STREAMS: dict[str, type[msgspec.Struct]] = {
    "command": Command,  # record_start {path}, record_stop, play, pause, speed {value}, seek {position_s}, loop {value}
    "record": RecordState,
    "replay": ReplayState,
}

_encoder = msgspec.json.Encoder()
_decoders = {t: msgspec.json.Decoder(t) for t in (*STREAMS.values(), *CONTROL_STREAMS.values())}


def encode(message: msgspec.Struct) -> bytes:
    """JSON bytes of a message."""
    return _encoder.encode(message)


def decode(kind: type[msgspec.Struct], payload: bytes | memoryview) -> Any:
    """Parse JSON bytes into a message of type ``kind`` (raises msgspec.ValidationError)."""
    return _decoders[kind].decode(payload)


def schema_of(kind: type[msgspec.Struct]) -> bytes:
    """JSON Schema of a message type, as bytes for an MCAP Schema record."""
    schema = msgspec.json.schema(kind)
    schema["title"] = f"margsuit.{kind.__name__}"
    return json.dumps(schema, sort_keys=True).encode()


def stream_of_key(key: str) -> tuple[str, str, str | None]:
    """Split ``margsuit/<suit>/<stream>[/<segment>]`` into (suit, stream, segment)."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "margsuit":
        raise ValueError(f"not a margsuit key: {key!r}")
    return parts[1], parts[2], parts[3] if len(parts) > 3 else None
