"""``margsuit export FILE.mcap --format csv|bvh -o PATH``.

CSV (DESIGN.md): ``PATH/<suit>/<segment>.csv`` with ``time_s,qw,qx,qy,qz``, q_E_S from the
orientation stream, time_s the sensor time since the session's first sample (the earliest
imu, orientation or truth sample of the recording; a first pass over the message headers
finds it). BVH: one file per suit from the pose stream (skeleton/bvh.py), ``PATH/<suit>.bvh``,
or PATH itself when it ends in ``.bvh`` and the recording holds one suit. Files are written under
temporary names and renamed into place at the end: an export that fails or is interrupted
(Ctrl-C: exit 130) leaves no partial file.
"""

from __future__ import annotations

import csv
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


def export_csv(path: str, out_dir: str, show_progress: bool | None = None) -> dict[tuple[str, str], int]:
    """Write PATH/<suit>/<segment>.csv; returns the row count of each (suit, segment). All files
    or none: on an error or Ctrl-C no partial file is left."""
    outputs = Outputs()
    try:
        with open_recording(path) as recording:
            bar = Progress(recording.size, 2, "export csv", show_progress)
            try:
                start = session_start_ns(recording, bar.pass_callback())
                if start is None:
                    raise UserError(f"{path} holds no sensor samples to export")
                writers: dict[tuple[str, str], Any] = {}
                counts: dict[tuple[str, str], int] = {}
                decode = msgspec.json.Decoder(messages.Orientation).decode
                undecodable = 0
                for message in recording.messages(
                    topics=lambda topic: _sensor_topic(topic, "orientation") is not None, progress=bar.pass_callback()
                ):
                    if message.encoding != JSON_ENCODING:
                        continue
                    suit, _, segment = _sensor_topic(message.topic)
                    writer = writers.get((suit, segment))
                    if writer is None:
                        writer = writers[(suit, segment)] = _open_csv(Path(out_dir) / suit / f"{segment}.csv", outputs)
                        counts[(suit, segment)] = 0
                    try:
                        orientation = decode(message.data)
                    except msgspec.DecodeError:
                        undecodable += 1
                        continue
                    writer.writerow(((orientation.t_ns - start) / 1e9, *orientation.q))
                    counts[(suit, segment)] += 1
                if undecodable:
                    log.warning("%s: %d orientation message(s) that do not decode were left out", path, undecodable)
                if counts:
                    outputs.commit()
            except BaseException:
                bar.close(complete=False)
                raise
            bar.close()
    except OSError as error:
        raise UserError(f"cannot write the CSV files under {out_dir}: {error.strerror or error} (none was written)") from None
    finally:
        outputs.discard()
    if not counts:
        raise UserError(f"{path} has no orientation stream to export (replay it with --reestimate and record that)")
    return counts


def _open_csv(target: Path, outputs: Outputs) -> Any:
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        file = outputs.open_text(target)
    except OSError as error:
        raise UserError(f"cannot write {target}: {error.strerror or error}") from None
    writer = csv.writer(file)
    writer.writerow(CSV_HEADER)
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


def export_bvh(path: str, out: str, show_progress: bool | None = None) -> dict[str, Path]:
    """Write one BVH per suit from the pose stream; returns the file of each suit."""
    from margsuit.server.recording.reestimate import body_of
    from margsuit.skeleton.bvh import write_bvh

    with open_recording(path) as recording:
        bar = Progress(recording.size, 2, "export bvh", show_progress)
        try:
            start = session_start_ns(recording, bar.pass_callback())
            poses = read_poses(recording, bar.pass_callback())
        except BaseException:
            bar.close(complete=False)
            raise
        bar.close()
        body = body_of(metadata_values(recording.contents.metadata.get("body", {})) or None)
    if not poses:
        raise UserError(f"{path} has no pose stream to export (replay it with --reestimate and record that)")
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
