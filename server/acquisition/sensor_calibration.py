"""A suit's sensor calibration: per hub index, the corrections of gyroscope, accelerometer and
magnetometer, their TOML file, and the one function that applies them.

    gyr_corrected = gyr - gyr_offset
    acc_corrected = acc_matrix (acc - acc_offset)
    mag_corrected = mag_matrix (mag - mag_hard_iron)

``margsuit calibrate-sensors`` writes the file; ``margsuit run --sensor-calibration FILE.toml``
loads it in the source stage, which announces it on ``margsuit/<suit>/sensor_calibration``
(a SensorCalibrationRecord, with the time it took effect; a queryable answers late joiners).
The imu streams stay the samples as received; the estimator workers apply the calibration in
force to the samples on their way into the filters (``CalibrationsInForce``), and the recording
holds the record and the file (MCAP metadata), so that a re-estimation applies it, or a better
one, with ``apply_sensor_calibration``. A part whose fit was refused is stored as no correction
(zero offset, identity matrix) with its reason.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from margsuit.errors import UserError

log = logging.getLogger("margsuit.acquisition")

FILE_VERSION = 1
PARTS = ("gyr", "acc", "mag")


def sensor_calibration_key(suit: str) -> str:
    return f"margsuit/{suit}/sensor_calibration"


def sensor_truth_key(suit: str) -> str:
    return f"margsuit/{suit}/sensor_truth"


@dataclass(frozen=True)
class SensorCorrection:
    """The corrections of one sensor (hub index) and how their fits went."""

    index: int  # hub index
    segment: str = ""  # where it sat when calibrated (the correction follows the hub index)
    sensor_id: str = ""  # the sensor's own id, where the hub reports one (protocol v1 does not)
    gyr_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad/s
    acc_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # m/s^2
    acc_matrix: np.ndarray = field(default_factory=lambda: np.eye(3))
    mag_hard_iron: np.ndarray = field(default_factory=lambda: np.zeros(3))  # uT
    mag_matrix: np.ndarray = field(default_factory=lambda: np.eye(3))
    # why a part was not fitted ("" = fitted and applied); a refused part is stored as no correction
    gyr_refused: str = ""
    acc_refused: str = ""
    mag_refused: str = ""
    # how the fits went
    acc_at_rest: float = math.nan  # m/s^2, |acc| (uncorrected) in the first still stretch
    acc_residual: float = math.nan  # m/s^2, RMS over the still orientations
    acc_orientations: int = 0
    mag_residual_ut: float = math.nan  # uT, RMS of |corrected| - field
    mag_coverage: float = 0.0  # share of the sphere covered
    mag_field_ut: float = math.nan  # uT, the norm the field is corrected to

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"index": self.index, "segment": self.segment, "sensor_id": self.sensor_id}
        for name in ("gyr_offset", "acc_offset", "acc_matrix", "mag_hard_iron", "mag_matrix"):
            out[name] = np.asarray(getattr(self, name), dtype=float).tolist()
        for part in PARTS:
            out[f"{part}_refused"] = getattr(self, f"{part}_refused")
        for name in ("acc_at_rest", "acc_residual", "acc_orientations", "mag_residual_ut", "mag_coverage", "mag_field_ut"):
            value = getattr(self, name)
            if not (isinstance(value, float) and math.isnan(value)):  # TOML has nan, JSON has not: leave it out
                out[name] = value
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any], where: str = "") -> SensorCorrection:
        def vector(name: str, shape: tuple[int, ...], default: np.ndarray) -> np.ndarray:
            if name not in values:
                return default
            try:
                array = np.asarray(values[name], dtype=float)
            except (TypeError, ValueError):
                array = np.zeros(0)
            if array.shape != shape or not np.isfinite(array).all():
                raise UserError(f"{where}{name} must be {'x'.join(map(str, shape))} finite numbers")
            return array

        index = values.get("index")
        if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index <= 255:
            raise UserError(f"{where}index must be a hub index 0..255 (got {index!r})")
        where = f"{where}sensor {index}: "
        correction = cls(
            index=index,
            segment=str(values.get("segment", "")),
            sensor_id=str(values.get("sensor_id", "")),
            gyr_offset=vector("gyr_offset", (3,), np.zeros(3)),
            acc_offset=vector("acc_offset", (3,), np.zeros(3)),
            acc_matrix=vector("acc_matrix", (3, 3), np.eye(3)),
            mag_hard_iron=vector("mag_hard_iron", (3,), np.zeros(3)),
            mag_matrix=vector("mag_matrix", (3, 3), np.eye(3)),
            **{f"{part}_refused": str(values.get(f"{part}_refused", "")) for part in PARTS},
            **{name: float(values[name]) for name in ("acc_at_rest", "acc_residual", "mag_residual_ut",
                                                      "mag_coverage", "mag_field_ut") if name in values},
            acc_orientations=int(values.get("acc_orientations", 0)),
        )
        for name in ("acc_matrix", "mag_matrix"):
            if abs(np.linalg.det(getattr(correction, name))) < 1e-6:
                raise UserError(f"{where}{name} is singular")
        return correction


@dataclass(frozen=True)
class SensorCalibration:
    """Every sensor of a suit (by hub index), with where and how the calibration was taken."""

    sensors: dict[int, SensorCorrection]
    created: str = ""  # ISO 8601 time of the calibration
    source: str = ""  # what it was taken from (sim:raw, serial:/dev/ttyUSB0)
    field_ut: float = math.nan  # uT, the local field the magnetometers were corrected to

    @property
    def id(self) -> str:
        """A short hash of the numbers: equal calibrations have equal ids."""
        text = json.dumps(self.to_dict()["sensor"], sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:12]

    def correction(self, segment_or_index: int | str) -> SensorCorrection | None:
        """The correction of a hub index, or of the sensor calibrated on a segment; None if absent."""
        if isinstance(segment_or_index, str):
            return next((c for c in self.sensors.values() if c.segment == segment_or_index), None)
        return self.sensors.get(int(segment_or_index))

    def refusals(self) -> list[str]:
        """One line per refused fit: 'hand_l (3) magnetometer: covers 31 % ...'."""
        names = {"gyr": "gyroscope", "acc": "accelerometer", "mag": "magnetometer"}
        return [f"{c.segment or '?'} ({c.index}) {names[part]}: {getattr(c, f'{part}_refused')}"
                for c in self.sensors.values() for part in PARTS if getattr(c, f"{part}_refused")]

    def to_dict(self) -> dict[str, Any]:
        head: dict[str, Any] = {"version": FILE_VERSION, "created": self.created, "source": self.source}
        if not math.isnan(self.field_ut):
            head["field_ut"] = self.field_ut
        return {"calibration": head, "sensor": [self.sensors[i].to_dict() for i in sorted(self.sensors)]}

    @classmethod
    def from_dict(cls, document: dict[str, Any], where: str = "") -> SensorCalibration:
        head = document.get("calibration")
        if not isinstance(head, dict) or head.get("version") != FILE_VERSION:
            raise UserError(f"{where}not a margsuit sensor calibration (no [calibration] with version = {FILE_VERSION}); "
                            "write one with margsuit calibrate-sensors")
        rows = document.get("sensor", [])
        if not isinstance(rows, list) or not rows or not all(isinstance(row, dict) for row in rows):
            raise UserError(f"{where}holds no [[sensor]] entries")
        sensors: dict[int, SensorCorrection] = {}
        for row in rows:
            correction = SensorCorrection.from_dict(row, where)
            if correction.index in sensors:
                raise UserError(f"{where}hub index {correction.index} is given twice")
            sensors[correction.index] = correction
        field_ut = head.get("field_ut", math.nan)
        return cls(sensors, created=str(head.get("created", "")), source=str(head.get("source", "")),
                   field_ut=float(field_ut) if isinstance(field_ut, (int, float)) else math.nan)

    def to_toml(self, path: str | Path) -> None:
        """Write the file whole or not at all: via PATH.partial, renamed at the end."""
        import os

        path = Path(path)
        partial = path.with_name(path.name + ".partial")
        try:
            partial.write_text(self.toml_text())
            os.replace(partial, path)
        except OSError as error:
            partial.unlink(missing_ok=True)
            raise UserError(f"cannot write {path}: {error.strerror}") from None

    def toml_text(self) -> str:
        document = self.to_dict()
        lines = ["# margsuit sensor calibration, written by margsuit calibrate-sensors.",
                 "# Per hub index: gyr - gyr_offset (rad/s); acc_matrix (acc - acc_offset) (m/s^2);",
                 "# mag_matrix (mag - mag_hard_iron) (uT). A part with a *_refused reason is not corrected.",
                 "", "[calibration]"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in document["calibration"].items()]
        for row in document["sensor"]:
            lines += ["", "[[sensor]]"] + [f"{key} = {_toml_value(value)}" for key, value in row.items()]
        return "\n".join(lines) + "\n"

    @classmethod
    def from_toml(cls, path: str | Path) -> SensorCalibration:
        from margsuit.skeleton.tomlfile import read_toml

        return cls.from_dict(read_toml(path, "sensor calibration"), where=f"sensor calibration {path}: ")


def _toml_value(value: Any) -> str:
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else "nan"
    return str(value)


# ---- applying it ----


@dataclass(frozen=True)
class _Table:
    """The corrections of a calibration as stacked arrays; the last row is 'no correction'."""

    row_of: dict[int, int]
    row_of_segment: dict[str, int]
    gyr_offset: np.ndarray  # (k + 1, 3)
    acc_offset: np.ndarray
    acc_matrix: np.ndarray  # (k + 1, 3, 3)
    mag_hard_iron: np.ndarray
    mag_matrix: np.ndarray

    @classmethod
    def of(cls, calibration: SensorCalibration) -> _Table:
        corrections = [calibration.sensors[i] for i in sorted(calibration.sensors)] + [SensorCorrection(index=0)]

        def stack(name: str) -> np.ndarray:
            return np.array([np.asarray(getattr(c, name), dtype=float) for c in corrections])

        return cls(
            row_of={c.index: row for row, c in enumerate(corrections[:-1])},
            row_of_segment={c.segment: row for row, c in enumerate(corrections[:-1]) if c.segment},
            gyr_offset=stack("gyr_offset"), acc_offset=stack("acc_offset"), acc_matrix=stack("acc_matrix"),
            mag_hard_iron=stack("mag_hard_iron"), mag_matrix=stack("mag_matrix"),
        )

    def rows(self, sensors) -> np.ndarray:
        none = len(self.gyr_offset) - 1
        if isinstance(sensors, (str, int, np.integer)):
            sensors = [sensors]
        return np.array([self.row_of_segment.get(s, none) if isinstance(s, str) else self.row_of.get(int(s), none)
                         for s in sensors], dtype=np.intp)

    def apply(self, rows: np.ndarray, gyr, acc, mag):
        gyr = np.asarray(gyr, dtype=float) - self.gyr_offset[rows]
        acc = np.einsum("nij,nj->ni", self.acc_matrix[rows], np.asarray(acc, dtype=float) - self.acc_offset[rows])
        if mag is not None:
            mag = np.einsum("nij,nj->ni", self.mag_matrix[rows], np.asarray(mag, dtype=float) - self.mag_hard_iron[rows])
        return gyr, acc, mag


_tables: dict[int, tuple[SensorCalibration, _Table]] = {}


def apply_sensor_calibration(calibration: SensorCalibration, segment_or_index, gyr, acc, mag):
    """Correct samples of one sensor (n, 3 each; ``mag`` may be None): returns (gyr, acc, mag).

    ``segment_or_index``: a hub index, the name of the segment the sensor was calibrated on, or a
    sequence of either with one entry per row (rows of several sensors). A sensor the calibration
    does not hold is returned unchanged; NaN rows stay NaN.
    """
    key = id(calibration)
    cached = _tables.get(key)
    if cached is None or cached[0] is not calibration:
        if len(_tables) > 64:
            _tables.clear()
        cached = _tables[key] = (calibration, _Table.of(calibration))
    table = cached[1]
    gyr = np.atleast_2d(np.asarray(gyr, dtype=float))
    rows = table.rows(segment_or_index)
    if len(rows) == 1 and len(gyr) != 1:
        rows = np.repeat(rows, len(gyr))
    if len(rows) != len(gyr):
        raise ValueError(f"{len(rows)} sensors given for {len(gyr)} rows")
    return table.apply(rows, gyr, np.atleast_2d(acc), None if mag is None else np.atleast_2d(mag))


def record_of(calibration: SensorCalibration, source: str, t_ns: int, seq: int = 0):
    from margsuit.server.transport.messages import SensorCalibrationRecord

    return SensorCalibrationRecord(t_ns=t_ns, seq=seq, id=calibration.id, source=source, calibration=calibration.to_dict())


# ---- on the bus ----


class CalibrationAnnouncer:
    """The source's side: publishes the calibration in force for its suits and answers queries for it."""

    def __init__(self, session, suits: list[str], calibration: SensorCalibration, source: str) -> None:
        from margsuit.server.transport import messages

        self.calibration = calibration
        self.t_ns = time.time_ns()
        self._seq = 0
        self._records = {suit: record_of(calibration, source, self.t_ns) for suit in suits}
        self._encode = messages.encode
        from margsuit.server.transport import bus

        self.publishers = {suit: bus.publisher(session, sensor_calibration_key(suit)) for suit in suits}
        self.queryables = [session.declare_queryable(sensor_calibration_key(suit), self._answer(suit)) for suit in suits]

    def _answer(self, suit: str):
        def answer(query) -> None:
            query.reply(sensor_calibration_key(suit), self._encode(self._records[suit]))

        return answer

    def publish(self) -> None:
        """Say it again (the same t_ns: still the one in force since then)."""
        for suit, publisher in self.publishers.items():
            self._records[suit] = msgspec.structs.replace(self._records[suit], seq=self._seq)
            publisher.put(self._encode(self._records[suit]))
        self._seq += 1

    def ids(self) -> set[str]:
        return {f"{suit}:{self.calibration.id}" for suit in self.publishers}

    def close(self) -> None:
        for entity in (*self.queryables, *self.publishers.values()):
            try:
                entity.undeclare()
            except Exception:  # the session may be closing already
                pass


class CalibrationsInForce:
    """A worker's side: the sensor calibration each suit announces, applied to samples before the filters."""

    def __init__(self, session) -> None:
        from margsuit.server.transport import messages

        self._lock = threading.Lock()
        self._suits: dict[str, tuple[str, _Table]] = {}  # suit -> (id, table)
        self._decode = lambda payload: messages.decode(messages.SensorCalibrationRecord, payload)
        self.subscriber = session.declare_subscriber("margsuit/*/sensor_calibration", self._on_sample)
        # Late joiners (a worker started again, one on another machine) ask the source.
        session.get("margsuit/*/sensor_calibration", self._on_reply)

    def _on_reply(self, reply) -> None:
        if reply.ok is not None:
            self._on_sample(reply.ok)

    def _on_sample(self, sample) -> None:
        try:
            record = self._decode(sample.payload.to_bytes())
            calibration = SensorCalibration.from_dict(record.calibration)
        except Exception as error:  # a malformed record is not applied, and not ours to crash on
            log.warning("ignoring a sensor calibration on %s: %s", sample.key_expr, error)
            return
        suit = str(sample.key_expr).split("/")[1]
        with self._lock:
            if self._suits.get(suit, ("",))[0] == calibration.id:
                return
            self._suits[suit] = (calibration.id, _Table.of(calibration))
        log.info("%s: applying sensor calibration %s (%d sensors, from %s)", suit, calibration.id,
                 len(calibration.sensors), record.source)

    @property
    def active(self) -> bool:
        """A calibration is in force for some suit (without one, the hot path skips ``apply``)."""
        return bool(self._suits)

    def ids(self) -> list[str]:
        with self._lock:
            return sorted(f"{suit}:{entry[0]}" for suit, entry in self._suits.items())

    def apply(self, rows: list[tuple[str, int, str]], gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray):
        """Correct the rows (suit, hub index or -1, segment) of a batch that have a calibration in force."""
        with self._lock:
            suits = dict(self._suits)
        if not suits:
            return gyr, acc, mag
        gyr, acc, mag = gyr.copy(), acc.copy(), mag.copy()
        for suit, (_, table) in suits.items():
            mine = [k for k, row in enumerate(rows) if row[0] == suit]
            if not mine:
                continue
            sensors = [index if index >= 0 else segment for _, index, segment in (rows[k] for k in mine)]
            gyr[mine], acc[mine], mag[mine] = table.apply(table.rows(sensors), gyr[mine], acc[mine], mag[mine])
        return gyr, acc, mag

    def close(self) -> None:
        try:
            self.subscriber.undeclare()
        except Exception:
            pass
