"""The recorder: every message on ``margsuit/**`` into an MCAP file, with its JSON Schema.

A Zenoh callback only stamps the receive time and queues the bytes; one writer thread does
the rest: opens and finishes files on ``record_start`` / ``record_stop`` Commands (on
``margsuit/@control/command``), writes messages (log_time = receive wall time, publish_time =
the message's t_ns), also writes each pose as ``foxglove.FrameTransforms`` on ``/<suit>/tf`` so
Foxglove shows the avatar, flushes a chunk at least every ``FLUSH_INTERVAL_S`` and syncs it to
the disk (fsync: a kill -9 or a power cut loses at most about that much) and publishes a
``RecordState`` on ``margsuit/@control/record`` at 1 Hz and on every change. A file that
cannot be written ends that recording with ``RecordState.error``; the session goes on.

A ``record_start`` from the bus (or the viewer) names a plain file in the run's recording folder
(``record_dir``): a path with a folder part, ``..``, an absolute path or a NUL is refused with
the reason in ``RecordState.error``. The file is created new (never through a symbolic link);
when the name exists, ``NAME-1.mcap``, ... is taken instead, and ``RecordState.path`` names it.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from typing import Any, Callable

import msgspec
import numpy as np
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from margsuit.estimator import quaternion
from margsuit.server.recording.mcap_io import (
    JSON_ENCODING,
    message_type_of_key,
    metadata_record,
)
from margsuit.server.transport import bus, messages
from margsuit.skeleton.segments import PARENT_NAME
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

import margsuit

log = logging.getLogger(__name__)

FLUSH_INTERVAL_S = 0.5  # s, at most this much data sits in memory only
STATE_INTERVAL_S = 1.0  # s, RecordState period
CHUNK_SIZE = 4 * 1024 * 1024  # bytes of uncompressed chunk before it is written anyway
WORLD_FRAME = "world"


def tf_topic(suit: str) -> str:
    """The Foxglove FrameTransforms channel of a suit."""
    return f"/{suit}/tf"


def frame_id(suit: str, segment: str) -> str:
    return f"{suit}/{segment}"


def frame_transforms(suit: str, pose: messages.Pose, stamp_ns: int) -> FrameTransforms:
    """A pose as a Foxglove transform tree: world -> pelvis -> ... (parent frames from the skeleton).

    Each child frame sits at its proximal joint; its rotation is q_P_B = conj(q_E_P) * q_E_B and its
    translation the joint offset seen from the parent, conj(q_E_P) (p_B - p_P) q_E_P. Stamped
    ``stamp_ns`` (the receive time, the clock Foxglove plays by).
    """
    transforms = FrameTransforms()
    if not pose.segments:
        return transforms
    q_E_B = np.asarray(pose.q, dtype=float)
    p_E = np.asarray(pose.positions, dtype=float)
    row = {name: i for i, name in enumerate(pose.segments)}
    seconds, nanos = divmod(stamp_ns, 1_000_000_000)
    for i, name in enumerate(pose.segments):
        parent = PARENT_NAME.get(name)
        while parent is not None and parent not in row:
            parent = PARENT_NAME.get(parent)
        if parent is None:
            q_P_B, offset_P = q_E_B[i], p_E[i]
            parent_frame = WORLD_FRAME
        else:
            q_E_P = q_E_B[row[parent]]
            q_P_B = quaternion.multiply(quaternion.conjugate(q_E_P), q_E_B[i])
            offset_P = quaternion.rotate(quaternion.conjugate(q_E_P), p_E[i] - p_E[row[parent]])
            parent_frame = frame_id(suit, parent)
        transform = transforms.transforms.add()
        transform.timestamp.seconds = int(seconds)
        transform.timestamp.nanos = int(nanos)
        transform.parent_frame_id = parent_frame
        transform.child_frame_id = frame_id(suit, name)
        transform.translation.x, transform.translation.y, transform.translation.z = (float(v) for v in offset_P)
        x, y, z, w = (float(v) for v in quaternion.to_xyzw(q_P_B))
        transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w = x, y, z, w
    return transforms


def unused_path(path: str) -> str:
    """``path``, or when a file of that name exists ``NAME-1.mcap``, ``NAME-2.mcap``, ...: the
    first free name. A recording started from the viewer (whose file field keeps its name) never
    replaces an earlier one; devices and folders are left to fail as themselves."""
    if not os.path.isfile(path):
        return path
    stem, extension = os.path.splitext(path)
    number = 1
    while os.path.lexists(f"{stem}-{number}{extension}"):
        number += 1
    chosen = f"{stem}-{number}{extension}"
    log.info("%s exists: recording to %s instead", path, chosen)
    return chosen


def confined_path(folder: str, name: str) -> str:
    """``folder/name`` for a plain file name; ValueError says why any other ``name`` is refused."""
    if not name:
        raise ValueError("record_start needs a file name")
    if "\0" in name:
        raise ValueError("a file name cannot hold a null character (NUL)")
    if os.path.isabs(name) or "/" in name or (os.altsep and os.altsep in name) or "\\" in name:
        raise ValueError(f"{name!r} is not a plain file name: recordings started from the viewer or the bus "
                         f"are written only in the recording folder {folder}")
    if name in (".", ".."):
        raise ValueError(f"{name!r} is not a file name")
    return os.path.join(folder, name)


Sync = Callable[[int], None]  # os.fsync, or a function that wraps it (tests observe the calls)


class _File:
    """One MCAP file being written: channels by topic, schemas by type.

    ``exclusive``: the file must be new (O_EXCL, which also refuses a symbolic link in its place).
    Every ``flush`` writes the chunk in progress and syncs the file to the disk (``sync``)."""

    def __init__(self, path: str, metadata: dict[str, Any], sync: Sync = os.fsync, exclusive: bool = False):
        self.path = path
        self.sync = sync
        flags = os.O_WRONLY | os.O_CREAT | (os.O_EXCL if exclusive else os.O_TRUNC)
        self.stream = os.fdopen(os.open(path, flags, 0o644), "wb")  # noqa: SIM115 - closed in finish()
        try:
            _sync_folder(path, sync)  # the file's name survives a power cut too
            self.writer = Writer(self.stream, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
            self.writer.start(profile="", library=f"margsuit {margsuit.__version__}")
            self.schemas: dict[str, int] = {}
            self.channels: dict[str, int] = {}
            self.messages = 0
            software = {name: value for name, value in metadata.items() if not isinstance(value, dict)}
            software["version"] = margsuit.__version__
            self.writer.add_metadata("margsuit", metadata_record(software))
            for name, values in metadata.items():
                if isinstance(values, dict):
                    self.writer.add_metadata(name, metadata_record(values))
            self.flush()
        except BaseException:
            self.stream.close()
            raise

    def channel(self, topic: str, kind: type[msgspec.Struct]) -> int:
        channel_id = self.channels.get(topic)
        if channel_id is None:
            name = f"margsuit.{kind.__name__}"
            schema_id = self.schemas.get(name)
            if schema_id is None:
                schema_id = self.schemas[name] = self.writer.register_schema(name, "jsonschema", messages.schema_of(kind))
            channel_id = self.channels[topic] = self.writer.register_channel(topic, JSON_ENCODING, schema_id)
        return channel_id

    def tf_channel(self, topic: str) -> int:
        channel_id = self.channels.get(topic)
        if channel_id is None:
            schema_id = self.schemas.get("foxglove.FrameTransforms")
            if schema_id is None:
                schema_id = self.schemas["foxglove.FrameTransforms"] = register_schema(self.writer, FrameTransforms)
            channel_id = self.channels[topic] = self.writer.register_channel(topic, "protobuf", schema_id)
        return channel_id

    def write(self, channel_id: int, log_time: int, publish_time: int, data: bytes) -> None:
        self.writer.add_message(channel_id, log_time, data, publish_time)
        self.messages += 1

    def flush(self) -> None:
        """The chunk in progress to the file, and the file to the disk."""
        self.writer.flush()
        self.sync(self.stream.fileno())

    def finish(self) -> None:
        try:
            self.writer.finish()
            self.stream.flush()
            self.sync(self.stream.fileno())
        finally:
            self.stream.close()

    def abandon(self) -> None:
        try:
            self.stream.close()
        except OSError:
            pass


def _sync_folder(path: str, sync: Sync) -> None:
    descriptor = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
    try:
        sync(descriptor)
    finally:
        os.close(descriptor)


class RecorderService:
    """Record ``margsuit/**`` to MCAP; a context manager. ``path=None`` waits for ``record_start``.

    ``record_dir``: the folder that ``record_start`` commands write in (default: the working
    folder now). ``sync``: how a flushed file is synced to the disk (os.fsync).
    """

    def __init__(self, session: Any, path: str | None = None, metadata: dict[str, Any] | None = None,
                 record_dir: str | None = None, sync: Sync = os.fsync):
        self.session = session
        self.initial_path = path
        self.record_dir = os.path.abspath(record_dir if record_dir is not None else os.getcwd())
        self.sync = sync
        # name -> dict of values, one MCAP metadata record each; plain values go into the "margsuit" record
        self.metadata: dict[str, Any] = {
            name: dict(values) if isinstance(values, dict) else values for name, values in (metadata or {}).items()
        }
        self.received = 0  # messages the subscriber saw
        self.dropped_unknown = 0  # messages on keys outside the contract
        self._queue: collections.deque[tuple[Any, bytes, int]] = collections.deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()  # guards _file, _path, _error and metadata
        self._file: _File | None = None
        self._path = ""
        self._error = ""
        self._state_seq = 0
        self._state_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._subscribers: list[Any] = []
        self._stream_subscriber: Any = None
        self._entered = False
        self._state_publisher = None
        self._kinds: dict[str, type[msgspec.Struct] | None] = {}
        self._malformed: set[str] = set()  # pose keys already warned about

    # -- public ---------------------------------------------------------------------------

    def __enter__(self) -> RecorderService:
        self._state_publisher = bus.publisher(self.session, bus.control_key("record"))
        # "@" chunks are verbatim in Zenoh: margsuit/** does not reach margsuit/@control/*.
        # The streams are subscribed only while a file is open (an idle recorder costs nothing
        # per sample); the control key always, for record_start.
        self._subscribers = [self.session.declare_subscriber(bus.control_key("*"), self._on_sample)]
        self._entered = True
        if self.initial_path:
            self.start(self.initial_path)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        self._publish_state()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Write what is queued, finish the file, stop listening."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []
        self._unsubscribe_streams()
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._drain()
        self.stop()
        if self._state_publisher is not None:
            self._publish_state()
            self._state_publisher.undeclare()
            self._state_publisher = None

    @property
    def recording(self) -> bool:
        return self._file is not None

    @property
    def path(self) -> str:
        return self._path

    @property
    def error(self) -> str:
        return self._error

    @property
    def messages_written(self) -> int:
        file = self._file
        return file.messages if file is not None else self._last_count

    _last_count = 0

    def start(self, path: str, exclusive: bool = False) -> bool:
        """Begin a new file (finishing the current one); False and ``error`` set when it cannot be opened.

        ``exclusive``: only a new file (see _File)."""
        self.stop()
        path = os.path.expanduser(path)
        with self._lock:
            self._path = path
            try:
                self._file = _File(path, self.metadata, self.sync, exclusive)
                self._error = ""
                self._last_count = 0
                log.info("recording to %s", path)
                if self._entered and self._stream_subscriber is None:
                    self._stream_subscriber = self.session.declare_subscriber("margsuit/**", self._on_sample)
            except OSError as error:
                self._file = None
                self._error = f"cannot record to {path}: {error.strerror or error}"
                log.error("%s", self._error)
            except ValueError as error:  # a path no file can have (a NUL in it): the writer thread must live on
                self._file = None
                self._error = f"cannot record to {path!r}: {error}"
                log.error("%s", self._error)
        self._publish_state()
        return self._file is not None

    def _unsubscribe_streams(self) -> None:
        subscriber, self._stream_subscriber = self._stream_subscriber, None
        if subscriber is not None:
            subscriber.undeclare()

    def stop(self) -> None:
        """Finish the current file, if any (with what was received up to now)."""
        self._unsubscribe_streams()
        if self._file is not None:
            self._drain()
        with self._lock:
            file, self._file = self._file, None
            if file is None:
                return
            self._last_count = file.messages
            try:
                file.finish()
                log.info("recorded %d messages to %s", file.messages, file.path)
            except OSError as error:
                file.abandon()
                self._error = f"cannot finish {file.path}: {error.strerror or error}"
                log.error("%s", self._error)
        self._publish_state()

    def update_metadata(self, name: str, values: dict[str, Any]) -> None:
        """Replace one metadata record (e.g. a calibration taken live); written now and into later files."""
        with self._lock:
            self.metadata[name] = dict(values)
            if self._file is not None:
                try:
                    self._file.writer.add_metadata(name, metadata_record(values))
                except OSError as error:
                    self._fail(error)

    def flush(self) -> None:
        """Write everything received so far to the file and sync it to the disk; a failure ends the file."""
        self._drain()
        failed = False
        with self._lock:
            if self._file is not None:
                try:
                    self._file.flush()
                except OSError as error:
                    self._fail(error)
                    failed = True
        if failed:
            self._publish_state()

    # -- inside ---------------------------------------------------------------------------

    def _on_sample(self, sample: Any) -> None:
        self._queue.append((sample.key_expr, sample.payload.to_bytes(), time.time_ns()))

    def _run(self) -> None:
        next_flush = time.monotonic() + FLUSH_INTERVAL_S
        next_state = time.monotonic() + STATE_INTERVAL_S
        while not self._stop.is_set():
            self._stop.wait(0.02)
            self._drain()
            now = time.monotonic()
            if now >= next_flush:
                next_flush = now + FLUSH_INTERVAL_S
                self.flush()
            if now >= next_state:
                next_state = now + STATE_INTERVAL_S
                self._publish_state()

    def _kind(self, key: str) -> type[msgspec.Struct] | None:
        try:
            return self._kinds[key]
        except KeyError:
            kind = self._kinds[key] = message_type_of_key(key)
            return kind

    def _drain(self) -> None:
        queue = self._queue
        commands: list[messages.Command] = []
        failed = False
        with self._lock:
            while queue:
                key_expr, data, log_time = queue.popleft()
                self.received += 1
                key = str(key_expr)
                kind = self._kind(key)
                if kind is None:
                    self.dropped_unknown += 1
                    continue
                message = None
                if kind is messages.Command or kind is messages.Pose:
                    try:
                        message = messages.decode(kind, data)
                    except msgspec.ValidationError:
                        log.warning("undecodable %s on %s: not recorded", kind.__name__, key)
                        continue
                    if kind is messages.Command and key == bus.control_key("command"):
                        commands.append(message)
                if self._file is None or failed:
                    continue
                try:
                    publish_time = message.t_ns if message is not None else _t_ns(data)
                    if not 0 <= publish_time < 1 << 64:
                        # a t_ns no MCAP time can hold (a negative one): the receive time stands in (not 0,
                        # which would pass for the session's first sample time in an export)
                        publish_time = log_time
                    self._file.write(self._file.channel(key, kind), log_time, publish_time, data)
                    if kind is messages.Pose:
                        if not len(message.segments) == len(message.q) == len(message.positions):
                            # recorded as it came, but no transform tree can be made of it
                            if key not in self._malformed:
                                self._malformed.add(key)
                                log.warning("a pose on %s whose arrays do not match its segments: no Foxglove transforms for it", key)
                            continue
                        suit = key.split("/")[1]
                        transforms = frame_transforms(suit, message, log_time).SerializeToString()
                        self._file.write(self._file.tf_channel(tf_topic(suit)), log_time, publish_time, transforms)
                except OSError as error:
                    self._fail(error)
                    failed = True
        if failed:
            self._publish_state()
        for command in commands:
            self._obey(command)

    def _obey(self, command: messages.Command) -> None:
        if command.action == "record_start":
            name = command.args.get("path") if isinstance(command.args, dict) else None
            try:
                if not isinstance(name, str):
                    raise ValueError("record_start needs a file name (args.path)")
                path = confined_path(self.record_dir, name)
            except ValueError as reason:
                # Refused: the state names the request as it came (the viewer matches its answer by it).
                with self._lock:
                    if self._file is None:  # (a recording going on goes on, under its own name)
                        self._path = name if isinstance(name, str) else ""
                    self._error = f"record_start refused: {reason}"
                log.error("%s", self._error)
                self._publish_state()
                return
            self.start(unused_path(path), exclusive=True)
        elif command.action == "record_stop":
            self.stop()

    def _fail(self, error: OSError) -> None:
        """End the current file after a write error (caller holds the lock)."""
        file, self._file = self._file, None
        if file is None:
            return
        self._last_count = file.messages
        file.abandon()
        self._error = (
            f"recording to {file.path} stopped: {error.strerror or error}; what was written before is kept"
            f" (`margsuit repair {file.path}` finishes the file)"
        )
        log.error("%s", self._error)

    def _publish_state(self) -> None:
        publisher = self._state_publisher
        if publisher is None:
            return
        with self._state_lock:
            self._state_seq += 1
            state = messages.RecordState(
                t_ns=time.time_ns(),
                seq=self._state_seq,
                recording=self._file is not None,
                path=self._path,
                messages=self.messages_written,
                error=self._error,
            )
            publisher.put(messages.encode(state))


def finished_message(path: str) -> tuple[int, str]:
    """The logging level and the line with which a run reports its recording at the end: a file
    that is not whole (the recorder stopped on an error) is said to be so, with the way to recover it."""
    from margsuit.server.recording.mcap_io import open_recording

    from margsuit.errors import UserError

    try:
        with open_recording(path) as recording:
            contents = recording.contents
    except UserError:
        return logging.ERROR, f"nothing was recorded to {path} (see the recorder's error above)"
    span = 0.0 if contents.start_time is None else (contents.end_time - contents.start_time) * 1e-9
    if not contents.complete:
        return logging.ERROR, (
            f"recording {path} is incomplete (the recorder stopped on an error, see above): {contents.message_count} "
            f"messages, {span:.1f} s; `margsuit repair {path}` makes it whole"
        )
    return logging.INFO, f"recording finished: {path} ({contents.message_count} messages, {span:.1f} s)"


class _TimeOnly(msgspec.Struct):
    t_ns: int = 0


_time_decoder = msgspec.json.Decoder(_TimeOnly)


def _t_ns(data: bytes) -> int:
    """The ``t_ns`` field of a JSON message without decoding the rest."""
    try:
        return _time_decoder.decode(data).t_ns
    except msgspec.DecodeError:
        return 0
