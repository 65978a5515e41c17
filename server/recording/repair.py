"""``margsuit repair FILE``: a recording cut short (kill -9, power loss) made whole again.

Everything up to the last complete chunk is read (server/recording/mcap_io.py; a damaged chunk on the way
is left out) and written to a new, finished MCAP file (summary, indexes, footer), so that every
MCAP tool opens it. By default the file is repaired in place and the original kept next to it
as ``FILE.orig`` (``FILE.orig.1``, ... when that exists: a backup is never overwritten). A file
that cannot be written leaves the input as it was and no partial output.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from margsuit.server.recording.mcap_io import MAGIC, McapFile, open_recording
from mcap.writer import CompressionType, Writer

import margsuit
from margsuit.errors import UserError


@dataclass(frozen=True)
class RepairReport:
    source: str
    output: str
    messages: int
    channels: int
    was_complete: bool
    lost_bytes: int  # bytes after the last readable record
    damaged_chunks: int = 0  # chunks skipped because they did not decompress or failed their CRC
    damaged_bytes: int = 0


def same_file(path: str, output: str) -> bool:
    """Whether two paths name one file (a link, a hard link, or the same path spelt otherwise)."""
    if os.path.realpath(path) == os.path.realpath(output):
        return True
    try:
        return os.path.samefile(path, output)
    except OSError:
        return False


def remove_partial(path: str) -> None:
    """Remove a partial output: a regular file only (never a device such as /dev/full)."""
    try:
        if os.path.isfile(path) and not os.path.islink(path):
            os.remove(path)
    except OSError:
        pass


def repair(path: str, output: str, recording: McapFile | None = None) -> RepairReport:
    """Copy the readable part of ``path`` (or of ``recording``, opened on it) into a finished MCAP
    file ``output``, damaged chunks left out; UserError when ``output`` cannot be written, and
    no partial ``output`` is left."""
    if same_file(path, output):
        raise UserError("repair needs an output file different from its input")
    with recording if recording is not None else open_recording(path) as recording:
        contents = recording.contents
        try:
            stream = open(output, "wb")  # noqa: SIM115 - closed below
        except OSError as error:
            raise UserError(f"cannot write {output}: {error.strerror or error}") from None
        try:
            with stream:
                count, channels = _copy(recording, stream)
        except OSError as error:
            remove_partial(output)
            raise UserError(f"cannot write {output}: {error.strerror or error} (nothing was written; {path} is unchanged)") from None
        except BaseException:
            remove_partial(output)
            raise
        damaged = list(recording.damaged.values())
        return RepairReport(
            path,
            output,
            count,
            channels,
            contents.complete,
            max(recording.size - contents.valid_bytes - (len(MAGIC) if contents.complete else 0), 0),
            len(damaged),
            sum(chunk.length for chunk in damaged),
        )


def _copy(recording: McapFile, stream) -> tuple[int, int]:
    """Write every readable message of ``recording`` (with its schema, channel and the metadata)
    as a finished MCAP file to ``stream``; returns (messages, channels)."""
    writer = Writer(stream, compression=CompressionType.ZSTD)
    writer.start(profile="", library=f"margsuit {margsuit.__version__} repair")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    for name, values in recording.contents.metadata.items():
        writer.add_metadata(name, values)
    channels, schemas = recording.contents.channels, recording.contents.schemas
    count = 0
    for block in recording.blocks():
        for channel_id, log_time, publish_time, sequence, data in zip(
            block.channel.tolist(), block.log_time.tolist(), block.publish_time.tolist(), block.sequence.tolist(), block.payloads()
        ):
            if channel_id not in channel_ids:
                channel = channels.get(channel_id)
                if channel is None:
                    continue  # a message of a channel never defined: no reader could decode it
                schema_id = 0
                schema = schemas.get(channel.schema_id)
                if schema is not None:
                    if schema.id not in schema_ids:
                        schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                    schema_id = schema_ids[schema.id]
                channel_ids[channel_id] = writer.register_channel(channel.topic, channel.message_encoding, schema_id, dict(channel.metadata))
            writer.add_message(channel_ids[channel_id], log_time, data, publish_time, sequence)
            count += 1
    writer.finish()
    stream.flush()
    os.fsync(stream.fileno())
    return count, len(channel_ids)


def free_backup_name(base: str) -> str:
    """``base``, or ``base.1``, ``base.2``, ... : the first that does not exist (a backup is never overwritten)."""
    name, n = base, 0
    while os.path.lexists(name):
        n += 1
        name = f"{base}.{n}"
    return name


def needs_repair(recording: McapFile) -> bool:
    """Whether the file lacks a trustworthy summary or footer, or holds a damaged chunk (read whole)."""
    if not recording.contents.complete:
        return True
    summary = recording.contents
    walked = recording.scan(summary=False)  # opens every chunk: finds the damaged ones
    recording.contents = summary
    return not walked.complete or bool(recording.damaged)
