"""The wire protocol: frame layout, CRC, text lines, and a parser that survives damage."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from margsuit.server.acquisition import protocol
from margsuit.server.acquisition.protocol import Frame, Line, StreamParser


def bitwise_crc16_ccitt_false(data: bytes) -> int:
    """Reference CRC: shift register, poly 0x1021, init 0xFFFF, MSB first, no final xor."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def make_records(rng, count=15, indices=None):
    indices = np.arange(count) if indices is None else np.asarray(indices)
    values = rng.normal(size=(len(indices), 3, 3)) * [1.0, 9.81, 40.0]
    flags = rng.integers(0, 8, len(indices))
    return protocol.records_array(indices, flags, values[:, 0], values[:, 1], values[:, 2])


def make_frames(seed, count, sensors=15):
    rng = np.random.default_rng(seed)
    return [(i * 5000, i, make_records(rng, sensors)) for i in range(count)]


def assert_same_frames(parsed, expected):
    assert len(parsed) == len(expected)
    for frame, (hub_time_us, sequence, records) in zip(parsed, expected):
        assert isinstance(frame, Frame)
        assert frame.hub_time_us == hub_time_us and frame.sequence == sequence
        np.testing.assert_array_equal(frame.records, records)


def test_crc_matches_catalogue_check_value_and_bitwise_reference():
    assert protocol.crc16_ccitt_false(b"123456789") == 0x29B1
    rng = np.random.default_rng(1)
    for size in (0, 1, 7, 38, 600):
        data = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        assert protocol.crc16_ccitt_false(data) == bitwise_crc16_ccitt_false(data)


def test_frame_layout_follows_design():
    rng = np.random.default_rng(2)
    records = make_records(rng, 3)
    frame = protocol.encode_frame(0x1234_5678, 0xBEEF, records)
    assert len(frame) == 10 + 38 * 3 + 2 == protocol.frame_size(3)
    assert frame[:2] == b"\xa5\x5a" and frame[2] == 1 and frame[3] == 3
    assert struct.unpack_from("<IH", frame, 4) == (0x1234_5678, 0xBEEF)
    # First record: index, flags, then 9 little-endian f32.
    assert frame[10] == records["index"][0] and frame[11] == records["flags"][0]
    floats = struct.unpack_from("<9f", frame, 12)
    np.testing.assert_array_equal(np.float32(floats), records["values"][0])
    crc = struct.unpack_from("<H", frame, len(frame) - 2)[0]
    assert crc == bitwise_crc16_ccitt_false(frame[2:-2])


def test_encode_wraps_time_and_sequence_and_rejects_bad_counts():
    rng = np.random.default_rng(3)
    frame = protocol.encode_frame(2**32 + 5, 2**16 + 7, make_records(rng, 1))
    assert struct.unpack_from("<IH", frame, 4) == (5, 7)
    with pytest.raises(ValueError):
        protocol.encode_frame(0, 0, make_records(rng, 33))


def test_parser_recovers_frames_in_any_chunking():
    expected = make_frames(4, 50)
    stream = b"".join(protocol.encode_frame(*f) for f in expected)
    rng = np.random.default_rng(5)
    for chunking in ("bytewise", "random", "whole"):
        parser = StreamParser()
        out = []
        if chunking == "whole":
            out = parser.feed(stream)
        else:
            position = 0
            while position < len(stream):
                size = 1 if chunking == "bytewise" else int(rng.integers(1, 900))
                out += parser.feed(stream[position : position + size])
                position += size
        assert_same_frames(out, expected)
        assert parser.counters.garbage_bytes == 0 and parser.counters.crc_errors == 0


def corrupt_stream(seed, frames):
    """Garbage between frames, flipped bits, truncated frames, bad versions.

    Returns the bytes and the frames that stayed intact (those the parser must recover).
    """
    rng = np.random.default_rng(seed)
    parts, intact = [], []
    for frame in frames:
        data = bytearray(protocol.encode_frame(*frame))
        damage = rng.integers(0, 6)
        if damage == 1:  # flip one bit anywhere after the sync
            bit = int(rng.integers(16, len(data) * 8))
            data[bit // 8] ^= 1 << (bit % 8)
        elif damage == 2:  # torn: the tail is lost
            data = data[: int(rng.integers(1, len(data) - 1))]
        elif damage == 3:  # unknown version
            data[2] = 2
        else:
            intact.append(frame)
        parts.append(bytes(data))
        if rng.random() < 0.5:  # garbage, sometimes holding sync bytes and newlines
            garbage = bytearray(rng.integers(0, 256, int(rng.integers(1, 80)), dtype=np.uint8).tobytes())
            if rng.random() < 0.3:
                garbage[int(rng.integers(0, len(garbage)))] = 0xA5
                garbage += b"\x5a\x01\x20"
            parts.append(bytes(garbage))
    return b"".join(parts), intact


def test_parser_recovers_every_valid_frame_from_a_corrupted_stream():
    frames = make_frames(6, 400)
    stream, intact = corrupt_stream(7, frames)
    assert 150 < len(intact) < 350
    parser = StreamParser()
    out = []
    rng = np.random.default_rng(8)
    position = 0
    while position < len(stream):
        size = int(rng.integers(1, 1500))
        out += parser.feed(stream[position : position + size])
        position += size
    assert_same_frames([item for item in out if isinstance(item, Frame)], intact)
    counters = parser.counters
    assert counters.crc_errors > 0 and counters.bad_versions > 0 and counters.garbage_bytes > 0
    assert counters.frames == len(intact)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), frames=st.integers(1, 30))
def test_parser_property_damage_never_loses_intact_frames(seed, frames):
    stream, intact = corrupt_stream(seed, make_frames(seed, frames, sensors=int(seed % 32) + 1))
    out = StreamParser().feed(stream)
    assert_same_frames([item for item in out if isinstance(item, Frame)], intact)


def test_a_false_header_does_not_hold_back_the_frame_behind_it():
    """Garbage ending in sync, version 1 and N = 32 claims 1228 bytes; the valid frame inside is not delayed."""
    rng = np.random.default_rng(11)
    frame = (123, 9, make_records(rng, 3))
    parser = StreamParser()
    out = parser.feed(b"\x13\x37\xa5\x5a\x01\x20\x00\x00" + protocol.encode_frame(*frame))
    assert_same_frames(out, [frame])
    assert parser.counters.crc_errors == 1 and parser.pending() == 0
    # A frame that is really still arriving is waited for.
    data = protocol.encode_frame(*frame)
    assert parser.feed(data[:-5]) == [] and parser.pending() == len(data) - 5
    assert_same_frames(parser.feed(data[-5:]), [frame])


def test_text_lines_comments_blanks_and_six_axis():
    text = (
        b"# a comment line\n"
        b"\n"
        b"1000,3,0.1,0.2,0.3,0,0,9.81,20,30,-40\n"
        b"2000,4,0.1,0.2,0.3,0,0,9.81,,,\r\n"
        b"not,a,line\n"
        b"3000,3,1,2,3,4,5,6,7,8,9\n"
    )
    parser = StreamParser()
    out = parser.feed(text[:30]) + parser.feed(text[30:])
    assert [type(item) for item in out] == [Line, Line, Line]
    first, six_axis, last = out
    assert first.hub_time_us == 1000 and first.index == 3 and first.flags == 0
    assert first.values == (0.1, 0.2, 0.3, 0.0, 0.0, 9.81, 20.0, 30.0, -40.0)
    assert six_axis.flags == protocol.FLAG_MAG_INVALID and all(math.isnan(v) for v in six_axis.values[6:])
    assert last.values[8] == 9.0
    assert parser.counters.bad_lines == 1


def test_encode_line_round_trips():
    values = (0.123456, -1.5, 2e-5, 0.0, 0.5, 9.80665, 21.5, -3.25, -41.0)
    line = protocol.parse_line(protocol.encode_line(123456, 7, values).rstrip(b"\n"))
    assert line.hub_time_us == 123456 and line.index == 7
    np.testing.assert_allclose(line.values, values, rtol=1e-6)
    line = protocol.parse_line(protocol.encode_line(5, 1, values, mag_valid=False).rstrip(b"\n"))
    assert line.flags == protocol.FLAG_MAG_INVALID


def test_mixed_binary_and_text_with_garbage_in_front_of_a_line():
    rng = np.random.default_rng(9)
    records = make_records(rng, 2)
    stream = (
        protocol.encode_frame(10, 1, records)
        + b"\x00\x17\xfe" + protocol.encode_line(20, 5, tuple(range(9)))
        + protocol.encode_frame(30, 2, records)
    )
    out = StreamParser().feed(stream)
    assert [type(item) for item in out] == [Frame, Line, Frame]
    assert out[1].hub_time_us == 20 and out[1].index == 5
    assert [out[0].sequence, out[2].sequence] == [1, 2]


def test_long_run_without_sync_or_newline_is_dropped_not_buffered():
    parser = StreamParser()
    assert parser.feed(b"x" * 10_000) == []
    assert parser.counters.garbage_bytes >= 10_000 - protocol.MAX_LINE
    rng = np.random.default_rng(10)
    frame = (1, 1, make_records(rng, 4))
    assert_same_frames(parser.feed(protocol.encode_frame(*frame)), [frame])
