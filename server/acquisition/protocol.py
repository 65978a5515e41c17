"""The serial wire protocol of DESIGN.md: binary v1 frames and text lines, hub -> host.

``encode_frame``/``encode_line`` write what a hub sends; ``StreamParser`` reads a byte
stream in any chunking, accepts both framings mixed, counts and skips garbage, bad CRCs,
unknown versions and torn frames, and resynchronises on the next sync bytes so that no
valid frame after the damage is lost.
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass, field

import numpy as np

SYNC = b"\xa5\x5a"
VERSION = 1
HEADER_SIZE = 10  # sync (2), version (1), N (1), hub time u32 (4), sequence u16 (2)
RECORD_SIZE = 38  # index u8, flags u8, 9 x f32
CRC_SIZE = 2
MAX_RECORDS = 32
MAX_LINE = 512  # bytes; a longer run without newline or sync is garbage

FLAG_GYR_SATURATED = 1
FLAG_ACC_SATURATED = 2
FLAG_MAG_INVALID = 4

# One record on the wire; ``values`` holds gyr xyz (rad/s), acc xyz (m/s^2), mag xyz (uT).
RECORD_DTYPE = np.dtype([("index", "u1"), ("flags", "u1"), ("values", "<f4", (9,))])
assert RECORD_DTYPE.itemsize == RECORD_SIZE

_HEADER = struct.Struct("<2sBBIH")
_CRC = struct.Struct("<H")


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor.

    ``binascii.crc_hqx`` is exactly this non-reflected 0x1021 CRC with a given start value
    (check value of b"123456789" is 0x29B1, CRC catalogue of Greg Cook).
    """
    return binascii.crc_hqx(data, 0xFFFF)


def frame_size(count: int) -> int:
    """Bytes of a binary frame with ``count`` records."""
    return HEADER_SIZE + RECORD_SIZE * count + CRC_SIZE


@dataclass(frozen=True)
class Frame:
    """A decoded binary frame: one hub sample of several sensors."""

    hub_time_us: int  # u32, wraps
    sequence: int  # u16, wraps
    records: np.ndarray  # RECORD_DTYPE, shape (N,)


@dataclass(frozen=True)
class Line:
    """A decoded text line: one sample of one sensor."""

    hub_time_us: int
    index: int
    values: tuple[float, ...]  # gx gy gz ax ay az mx my mz; mag is nan on a 6-axis sensor
    flags: int  # FLAG_MAG_INVALID when the mag columns are empty


@dataclass
class ParserCounters:
    """What the parser skipped, since it was created."""

    frames: int = 0
    lines: int = 0
    records: int = 0
    crc_errors: int = 0  # frames with a bad CRC (corrupted or torn)
    bad_versions: int = 0  # sync bytes followed by a version other than 1
    bad_lengths: int = 0  # sync bytes followed by N outside 1..32
    bad_lines: int = 0  # text lines that do not parse
    garbage_bytes: int = 0  # bytes skipped outside any frame or line


def records_array(index, flags, gyr, acc, mag) -> np.ndarray:
    """Pack per-sensor arrays (N,), (N,), (N,3) x3 into RECORD_DTYPE records; mag may be None."""
    index = np.atleast_1d(np.asarray(index))
    records = np.zeros(index.shape[0], dtype=RECORD_DTYPE)
    records["index"] = index
    records["flags"] = flags
    records["values"][:, 0:3] = gyr
    records["values"][:, 3:6] = acc
    if mag is not None:
        records["values"][:, 6:9] = mag
    return records


def encode_frame(hub_time_us: int, sequence: int, records: np.ndarray) -> bytes:
    """One binary v1 frame; hub time and sequence are wrapped to u32 and u16."""
    count = len(records)
    if not 1 <= count <= MAX_RECORDS:
        raise ValueError(f"a frame holds 1..{MAX_RECORDS} records, not {count}")
    body = _HEADER.pack(SYNC, VERSION, count, hub_time_us & 0xFFFFFFFF, sequence & 0xFFFF)
    body += np.ascontiguousarray(records, dtype=RECORD_DTYPE).tobytes()
    return body + _CRC.pack(crc16_ccitt_false(memoryview(body)[2:]))


def encode_line(hub_time_us: int, index: int, values, mag_valid: bool = True) -> bytes:
    """One text line ``t_us,index,gx,gy,gz,ax,ay,az,mx,my,mz\\n``; empty mag when not valid."""
    numbers = [f"{v:.7g}" for v in values[:6]]
    numbers += [f"{v:.7g}" for v in values[6:9]] if mag_valid else ["", "", ""]
    return f"{hub_time_us},{index},{','.join(numbers)}\n".encode("ascii")


def parse_line(text: bytes) -> Line | None:
    """A text line without its newline; None for a comment or blank; ValueError when bad."""
    text = text.strip()
    if not text or text.startswith(b"#"):
        return None
    fields = text.split(b",")
    if len(fields) != 11:
        raise ValueError(f"expected 11 fields, got {len(fields)}")
    hub_time_us = int(fields[0])
    index = int(fields[1])
    if hub_time_us < 0 or not 0 <= index <= 255:
        raise ValueError("time or index out of range")
    motion = tuple(float(f) for f in fields[2:8])
    magnetic = fields[8:11]
    if all(not f.strip() for f in magnetic):
        return Line(hub_time_us, index, motion + (math.nan,) * 3, FLAG_MAG_INVALID)
    values = motion + tuple(float(f) for f in magnetic)
    if not all(math.isfinite(v) for v in values):
        raise ValueError("non-finite value")
    return Line(hub_time_us, index, values, 0)


def _next_valid_frame(buffer: bytearray, start: int, end: int) -> int:
    """Offset of the first complete frame with a good CRC in buffer[start:end], or -1."""
    while True:
        position = buffer.find(SYNC, start, end)
        if position < 0 or end - position < HEADER_SIZE:
            return -1
        count = buffer[position + 3]
        size = HEADER_SIZE + RECORD_SIZE * count + CRC_SIZE
        if buffer[position + 2] == VERSION and 1 <= count <= MAX_RECORDS and end - position >= size:
            crc_end = position + size - CRC_SIZE
            expected = buffer[crc_end] | (buffer[crc_end + 1] << 8)
            if binascii.crc_hqx(memoryview(buffer)[position + 2 : crc_end], 0xFFFF) == expected:
                return position
        start = position + 1


# Bytes a text line may contain; anything else marks garbage in front of a line.
_TEXT_BYTES = frozenset(b"0123456789+-.eE,# \t\rnaifINAF")


@dataclass
class StreamParser:
    """Incremental parser for a byte stream holding binary frames and/or text lines."""

    counters: ParserCounters = field(default_factory=ParserCounters)
    _buffer: bytearray = field(default_factory=bytearray)

    def feed(self, data: bytes) -> list[Frame | Line]:
        """Add bytes; return every frame and line completed by them, in stream order."""
        self._buffer += data
        buffer = self._buffer
        counters = self.counters
        out: list[Frame | Line] = []
        position = 0
        end = len(buffer)
        while position < end:
            if buffer[position] == 0xA5:
                if end - position < 4:
                    break  # wait for the header
                if buffer[position + 1] != 0x5A:
                    counters.garbage_bytes += 1
                    position += 1
                    continue
                version = buffer[position + 2]
                count = buffer[position + 3]
                if version != VERSION:
                    counters.bad_versions += 1
                    counters.garbage_bytes += 2
                    position += 2
                    continue
                if not 1 <= count <= MAX_RECORDS:
                    counters.bad_lengths += 1
                    counters.garbage_bytes += 2
                    position += 2
                    continue
                size = HEADER_SIZE + RECORD_SIZE * count + CRC_SIZE
                if end - position < size:
                    # Wait for the rest, unless a whole valid frame already starts inside it:
                    # then this one is torn (or a false sync) and waiting would only delay that.
                    later = _next_valid_frame(buffer, position + 2, end)
                    if later < 0:
                        break
                    counters.crc_errors += 1
                    counters.garbage_bytes += later - position
                    position = later
                    continue
                crc_end = position + size - CRC_SIZE
                view = memoryview(buffer)
                expected = view[crc_end] | (view[crc_end + 1] << 8)
                if binascii.crc_hqx(view[position + 2 : crc_end], 0xFFFF) != expected:
                    # Corrupt or torn: skip only the sync bytes, a frame may start inside.
                    view.release()
                    counters.crc_errors += 1
                    counters.garbage_bytes += 2
                    position += 2
                    continue
                _, _, _, hub_time_us, sequence = _HEADER.unpack_from(view, position)
                records = np.frombuffer(
                    bytes(view[position + HEADER_SIZE : crc_end]), dtype=RECORD_DTYPE
                )
                view.release()
                out.append(Frame(hub_time_us, sequence, records))
                counters.frames += 1
                counters.records += count
                position += size
                continue
            # Not at a sync byte: a text line up to the next newline, or garbage up to a sync.
            sync = buffer.find(SYNC, position)
            newline = buffer.find(b"\n", position, sync if sync >= 0 else end)
            if newline >= 0:
                self._take_line(bytes(buffer[position:newline]), out)
                position = newline + 1
                continue
            if sync >= 0:
                counters.garbage_bytes += sync - position
                position = sync
                continue
            # Neither: keep a possible line start, drop a run too long to be a line.
            if end - position > MAX_LINE:
                skip = end - position - 1
                counters.garbage_bytes += skip
                position += skip
            break
        del buffer[:position]
        return out

    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame or line."""
        return len(self._buffer)

    def _take_line(self, text: bytes, out: list[Frame | Line]) -> None:
        counters = self.counters
        try:
            line = parse_line(text)
        except ValueError:
            # Garbage may sit in front of a good line: retry after the last foreign byte.
            start = max((i for i, b in enumerate(text) if b not in _TEXT_BYTES), default=-1) + 1
            line = None
            if 0 < start < len(text):
                try:
                    line = parse_line(text[start:])
                except ValueError:
                    line = None
            if line is None:
                counters.bad_lines += 1
                counters.garbage_bytes += len(text) + 1
                return
            counters.garbage_bytes += start
        if line is not None:
            out.append(line)
            counters.lines += 1
            counters.records += 1
