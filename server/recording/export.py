"""``margsuit export FILE.mcap --format csv|bvh -o PATH [--raw] [--partial-ok]``.

CSV (DESIGN.md), per suit: ``PATH/<suit>/<segment>.csv`` with ``time_s,qw,qx,qy,qz``, q_E_S from
the orientation stream; ``joints.csv`` (time_s and the joint angles, deg, in
skeleton.posture.ANGLE_NAMES) and ``positions.csv`` (time_s and each segment's proximal joint
position, m) from the pose stream; with ``--raw`` ``imu/<segment>.csv`` (the raw samples, in the
columns ``margsuit estimate`` reads). Beside each table a ``<table>.json`` names its frame, source
and the unit of every column (CSV readers trip on comment lines). time_s is the sensor time since
the session's first sample (the earliest imu, orientation or truth sample of the recording; a first
pass over the message headers finds it). BVH: one file per suit from the pose stream
(skeleton/bvh.py), ``PATH/<suit>.bvh``, or PATH itself when it ends in ``.bvh`` and the recording
holds one suit. Files are written under temporary names and renamed into place at the end: an
export that fails or is interrupted (Ctrl-C: exit 130) leaves no partial file. A recording cut short
or damaged is refused with how to repair it, unless ``--partial-ok``.
"""

from __future__ import annotations

import csv
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from margsuit.server.recording.mcap_io import (
    JSON_ENCODING,
    McapFile,
    metadata_values,
    open_recording,
)
from margsuit.server.transport import messages
from margsuit.skeleton.segments import INDEX, SEGMENTS

from margsuit.errors import UserError

log = logging.getLogger(__name__)

CSV_HEADER = ("time_s", "qw", "qx", "qy", "qz")
SENSOR_STREAMS = ("imu", "orientation", "truth")
IDENTITY = (1.0, 0.0, 0.0, 0.0)


class Progress:
    """A progress bar over passes through a file, in bytes (tqdm; shown only on a terminal)."""

    def __init__(self, file_size: int, passes: int, description: str, enabled: bool | None = None):
        from tqdm import tqdm

        # disable=None: tqdm shows the bar only on a terminal
        disable = True if enabled is False else None
        self._bar = tqdm(total=file_size * passes, unit="B", unit_scale=True, desc=description, disable=disable)
        self._file_size = file_size
        self._done = 0  # bytes of the current pass already counted
        self._started = False

    def _complete_pass(self) -> None:
        if self._started:
            self._bar.update(self._file_size - self._done)
        self._done = 0

    def pass_callback(self) -> Callable[[int], None]:
        """The callback of the next pass: it gets file offsets."""
        self._complete_pass()
        self._started = True

        def report(offset: int) -> None:
            if offset - self._done >= 1 << 20:
                self._bar.update(offset - self._done)
                self._done = offset

        return report

    def close(self, complete: bool = True) -> None:
        """``complete=False`` (an error or Ctrl-C): the bar stays where the work stopped."""
        if complete:
            self._complete_pass()
        self._bar.close()


class Outputs:
    """Files written under temporary names (``NAME.partial``) and renamed into place together at
    the end: an export that fails or is interrupted leaves no partial file and the files it would
    have replaced untouched."""

    SUFFIX = ".partial"

    def __init__(self) -> None:
        self._pending: list[tuple[Path, Path]] = []  # (partial, final)
        self._open: list[Any] = []

    def partial(self, final: Path) -> Path:
        partial = final.with_name(final.name + self.SUFFIX)
        self._pending.append((partial, final))
        return partial

    def open_text(self, final: Path) -> Any:
        file = open(self.partial(final), "w", newline="")  # noqa: SIM115 - closed in close_files()
        self._open.append(file)
        return file

    def close_files(self) -> None:
        files, self._open = self._open, []
        error = None
        for file in files:
            try:
                file.close()
            except OSError as failed:
                error = error or failed
        if error is not None:
            raise error

    def commit(self) -> None:
        self.close_files()
        for partial, final in self._pending:
            os.replace(partial, final)
        self._pending = []

    def discard(self) -> None:
        try:
            self.close_files()
        except OSError:
            pass
        for partial, _ in self._pending:
            try:
                os.remove(partial)
            except OSError:
                pass
        self._pending = []


def _sensor_topic(topic: str, stream: str | None = None) -> tuple[str, str, str] | None:
    parts = topic.split("/")
    if len(parts) == 4 and parts[0] == "margsuit" and not parts[1].startswith("@") and parts[2] in SENSOR_STREAMS:
        if stream is None or parts[2] == stream:
            return parts[1], parts[2], parts[3]
    return None


def session_start_ns(recording: McapFile, progress: Callable[[int], None] | None = None) -> int | None:
    """The earliest sensor time of the recording's imu/orientation/truth messages (their publish_time)."""
    first: int | None = None
    for message in recording.messages(topics=lambda topic: _sensor_topic(topic) is not None, progress=progress):
        if first is None or message.publish_time < first:
            first = message.publish_time
    return first


class IncompleteRecording(UserError):
    """A recording cut short or with damaged parts, exported without --partial-ok."""


def readable_only(recording: McapFile) -> str | None:
    """What is missing from a recording that is cut short or damaged (a phrase), else None."""
    contents = recording.contents
    problems = []
    if not contents.complete:
        lost = max(recording.size - contents.valid_bytes, 0)
        problems.append(f"was cut short ({lost} unreadable bytes at its end)" if lost else "was cut short (no summary or footer)")
    if recording.damaged:
        problems.append(f"has {len(recording.damaged)} damaged part(s) whose messages are lost (named above)")
    return " and ".join(problems) or None


def check_readable(recording: McapFile, partial_ok: bool) -> None:
    """Warn of a recording cut short or damaged (with how to repair it); IncompleteRecording unless ``partial_ok``."""
    problem = readable_only(recording)
    if problem is None:
        return
    repair = f"`margsuit repair {recording.path}` makes a complete file of what is readable"
    if not partial_ok:
        raise IncompleteRecording(f"{recording.path} {problem}: nothing was exported; {repair}, or --partial-ok exports what is readable")
    log.warning("%s %s: exported what is readable (%s)", recording.path, problem, repair)


# The frames and units of the CSV tables, written beside each as <table>.json.
TIME_COLUMN = {"name": "time_s", "unit": "s", "description": "sensor time since the session's first sample"}
ORIENTATION_SIDECAR = {
    "frame": "q_E_S: the orientation of the sensor frame S in the earth frame E (ENU: x east, y magnetic north, z up), "
    "Hamilton product, scalar first, unit norm; it maps S coordinates to E",
    "source": "the orientation stream margsuit/<suit>/orientation/<segment>",
    "columns": [TIME_COLUMN] + [{"name": f"q{axis}", "unit": "1", "description": f"quaternion {axis}"} for axis in "wxyz"],
}
JOINTS_SIDECAR = {
    "frame": "joint angles of the distal segment's long axis in the proximal segment's frame (skeleton.posture.joint_angles): "
    "flexion forward positive (the knee: backward), abduction toward the limb's side positive",
    "source": "the pose stream margsuit/<suit>/pose",
}
POSITIONS_SIDECAR = {
    "frame": "earth frame E (ENU: x east, y magnetic north, z up); each segment's proximal joint position",
    "source": "the pose stream margsuit/<suit>/pose",
}
IMU_SIDECAR = {
    "frame": "sensor frame S (the sensor's own axes), as received; the columns margsuit estimate reads",
    "source": "the raw stream margsuit/<suit>/imu/<segment>",
    "columns": [TIME_COLUMN]
    + [{"name": f"g{axis}", "unit": "rad/s", "description": f"angular rate about {axis}"} for axis in "xyz"]
    + [{"name": f"a{axis}", "unit": "m/s^2", "description": f"specific force along {axis}"} for axis in "xyz"]
    + [{"name": f"m{axis}", "unit": "uT", "description": f"magnetic field along {axis}; empty: none or not valid"} for axis in "xyz"],
}


def _joints_sidecar() -> dict[str, Any]:
    from margsuit.skeleton.posture import ANGLE_NAMES

    columns = [TIME_COLUMN] + [{"name": name, "unit": "deg", "description": name.replace("_", " ")} for name in ANGLE_NAMES]
    return {**JOINTS_SIDECAR, "columns": columns}


def _positions_sidecar() -> dict[str, Any]:
    columns = [TIME_COLUMN] + [
        {"name": f"{segment}_{axis}", "unit": "m", "description": f"{segment}'s proximal joint, {axis}"} for segment in SEGMENTS for axis in "xyz"
    ]
    return {**POSITIONS_SIDECAR, "columns": columns}


class _Tables:
    """The CSV tables of an export and their sidecars, opened on first use, all renamed into place at the end."""

    def __init__(self, out_dir: str, outputs: Outputs):
        self.out_dir, self.outputs = Path(out_dir), outputs
        self.writers: dict[Path, Any] = {}
        self.counts: dict[Path, int] = {}

    def row(self, relative: str, sidecar: dict[str, Any], values: Any) -> None:
        target = self.out_dir / relative
        writer = self.writers.get(target)
        if writer is None:
            writer = self.writers[target] = _open_csv(target, self.outputs, [column["name"] for column in sidecar["columns"]])
            self.counts[target] = 0
            meta = self.outputs.open_text(target.with_suffix(".json"))
            json.dump({"table": target.name, **sidecar}, meta, indent=2)
            meta.write("\n")
        writer.writerow(values)
        self.counts[target] += 1


def export_csv(path: str, out_dir: str, show_progress: bool | None = None, partial_ok: bool = False, raw: bool = False) -> dict[Path, int]:
    """Write, per suit, PATH/<suit>/<segment>.csv (orientations), joints.csv (angles) and positions.csv
    (from the pose stream), with ``raw`` imu/<segment>.csv too, each with a <table>.json sidecar
    naming its frame and units; returns the row count of each file. All files or none: on an error
    or Ctrl-C no partial file is left. A recording cut short or damaged: IncompleteRecording unless
    ``partial_ok`` (then a warning)."""
    from margsuit.skeleton.posture import ANGLE_NAMES

    outputs = Outputs()
    tables = _Tables(out_dir, outputs)
    try:
        with open_recording(path) as recording:
            if not recording.contents.complete:
                check_readable(recording, partial_ok)  # known before reading: refused at once
            bar = Progress(recording.size, 2, "export csv", show_progress)
            try:
                start = session_start_ns(recording, bar.pass_callback())
                if start is None:
                    raise UserError(f"{path} holds no sensor samples to export")
                streams = ("orientation", "pose", "imu") if raw else ("orientation", "pose")
                decoders = {
                    "orientation": msgspec.json.Decoder(messages.Orientation).decode,
                    "pose": msgspec.json.Decoder(messages.Pose).decode,
                    "imu": msgspec.json.Decoder(messages.ImuSample).decode,
                }
                joints, positions = _joints_sidecar(), _positions_sidecar()
                undecodable: dict[str, int] = {}
                has_orientations = False

                def wanted(topic: str) -> bool:
                    parts = topic.split("/")
                    if len(parts) not in (3, 4) or parts[0] != "margsuit" or parts[1].startswith("@") or parts[2] not in streams:
                        return False
                    return (len(parts) == 3) == (parts[2] == "pose")

                for message in recording.messages(topics=wanted, progress=bar.pass_callback()):
                    if message.encoding != JSON_ENCODING:
                        continue
                    parts = message.topic.split("/")
                    suit, stream = parts[1], parts[2]
                    try:
                        decoded = decoders[stream](message.data)
                    except msgspec.DecodeError:
                        undecodable[stream] = undecodable.get(stream, 0) + 1
                        continue
                    time_s = (decoded.t_ns - start) / 1e9
                    if stream == "orientation":
                        tables.row(f"{suit}/{parts[3]}.csv", ORIENTATION_SIDECAR, (time_s, *decoded.q))
                        has_orientations = True
                    elif stream == "imu":
                        mag = decoded.mag if decoded.mag is not None and not decoded.flags & messages.FLAG_MAG_INVALID else ("", "", "")
                        tables.row(f"{suit}/imu/{parts[3]}.csv", IMU_SIDECAR, (time_s, *decoded.gyr, *decoded.acc, *mag))
                    else:
                        if not len(decoded.segments) == len(decoded.q) == len(decoded.positions):
                            undecodable["pose"] = undecodable.get("pose", 0) + 1  # arrays that do not match the segment names
                            continue
                        tables.row(f"{suit}/joints.csv", joints, (time_s, *(decoded.angles.get(name, "") for name in ANGLE_NAMES)))
                        by_segment = dict(zip(decoded.segments, decoded.positions))
                        tables.row(f"{suit}/positions.csv", positions,
                                   (time_s, *(value for segment in SEGMENTS for value in by_segment.get(segment, ("", "", "")))))  # fmt: skip
                for stream, count in undecodable.items():
                    log.warning("%s: %d %s message(s) that do not decode were left out", path, count, stream)
                if not has_orientations:
                    raise UserError(f"{path} has no orientation stream to export (margsuit reestimate makes one from the raw imu streams)")
                check_readable(recording, partial_ok)
                outputs.commit()
            except BaseException:
                bar.close(complete=False)
                raise
            bar.close()
    except OSError as error:
        raise UserError(f"cannot write the CSV files under {out_dir}: {error.strerror or error} (none was written)") from None
    finally:
        outputs.discard()
    return tables.counts


def _open_csv(target: Path, outputs: Outputs, header: Any = CSV_HEADER) -> Any:
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        file = outputs.open_text(target)
    except OSError as error:
        raise UserError(f"cannot write {target}: {error.strerror or error}") from None
    writer = csv.writer(file)
    writer.writerow(header)
    return writer


def read_poses(recording: McapFile, progress: Callable[[int], None] | None = None) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per suit: sensor times (N,) ns, q_E_B (N, 15, 4) in SEGMENTS order and root positions (N, 3)."""
    frames: dict[str, tuple[list[int], list[np.ndarray], list[np.ndarray]]] = {}
    decode = msgspec.json.Decoder(messages.Pose).decode
    identity = np.array(IDENTITY)

    def is_pose(topic: str) -> bool:
        parts = topic.split("/")
        return len(parts) == 3 and parts[0] == "margsuit" and not parts[1].startswith("@") and parts[2] == "pose"

    malformed = 0
    for message in recording.messages(topics=is_pose, progress=progress):
        if message.encoding != JSON_ENCODING:
            continue
        try:
            pose = decode(message.data)
        except msgspec.DecodeError:
            malformed += 1
            continue
        if not len(pose.segments) == len(pose.q) == len(pose.positions):
            malformed += 1  # arrays that do not match the segment names: no frame can be made of it
            continue
        q = np.tile(identity, (len(SEGMENTS), 1))
        root = np.zeros(3)
        for row, name in enumerate(pose.segments):
            index = INDEX.get(name)
            if index is None:
                continue
            q[index] = pose.q[row]
            if index == 0:
                root = np.asarray(pose.positions[row], dtype=float)
        times, qs, roots = frames.setdefault(message.topic.split("/")[1], ([], [], []))
        times.append(pose.t_ns)
        qs.append(q)
        roots.append(root)
    if malformed:
        log.warning("%s: %d pose(s) that do not decode or whose arrays do not match their segments were left out", recording.path, malformed)
    return {
        suit: (np.asarray(times, dtype=np.int64), np.stack(qs), np.stack(roots)) for suit, (times, qs, roots) in frames.items()
    }


def bvh_paths(out: str, suits: list[str]) -> dict[str, Path]:
    """Where each suit's BVH goes: PATH itself for one suit and PATH *.bvh, else PATH/<suit>.bvh."""
    target = Path(out)
    if target.suffix.lower() == ".bvh":
        if len(suits) == 1:
            return {suits[0]: target}
        return {suit: target.with_name(f"{target.stem}_{suit}.bvh") for suit in suits}
    return {suit: target / f"{suit}.bvh" for suit in suits}


def export_bvh(path: str, out: str, show_progress: bool | None = None, partial_ok: bool = False) -> dict[str, Path]:
    """Write one BVH per suit from the pose stream; returns the file of each suit. A recording cut
    short or damaged: IncompleteRecording unless ``partial_ok`` (then a warning)."""
    from margsuit.server.recording.reestimate import body_of
    from margsuit.skeleton.bvh import write_bvh

    with open_recording(path) as recording:
        if not recording.contents.complete:
            check_readable(recording, partial_ok)
        bar = Progress(recording.size, 2, "export bvh", show_progress)
        try:
            start = session_start_ns(recording, bar.pass_callback())
            poses = read_poses(recording, bar.pass_callback())
            check_readable(recording, partial_ok)
        except BaseException:
            bar.close(complete=False)
            raise
        bar.close()
        body = body_of(metadata_values(recording.contents.metadata.get("body", {})) or None)
    if not poses:
        raise UserError(f"{path} has no pose stream to export (margsuit reestimate makes one from the raw imu streams)")
    targets = bvh_paths(out, sorted(poses))
    outputs = Outputs()  # every suit's file or none
    try:
        for suit, (times_ns, q_E_B, roots) in poses.items():
            origin = start if start is not None else int(times_ns[0])
            order = np.argsort(times_ns, kind="stable")
            times_s = (times_ns[order] - origin) * 1e-9
            keep = np.concatenate([[True], np.diff(times_s) > 0])  # one frame per sensor time
            target = targets[suit]
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise UserError(f"cannot create {target.parent}: {error.strerror or error}") from None
            partial = outputs.partial(target)
            try:
                write_bvh(partial, body, times_s[keep], q_E_B[order][keep], roots[order][keep])
            except UserError as error:
                raise UserError(str(error).replace(str(partial), str(target))) from None
        try:
            outputs.commit()
        except OSError as error:
            raise UserError(f"cannot write {out}: {error.strerror or error}") from None
    finally:
        outputs.discard()
    return targets


# -- the command ------------------------------------------------------------------------------
