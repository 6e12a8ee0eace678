"""The glove's wire protocol: layout, CRC test vectors, the streaming decoder, sequence gaps."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handctl.devices.glove_protocol import (
    CRC_SIZE,
    HEADER_SIZE,
    INFO_PAYLOAD_SIZE,
    SYNC,
    FrameDecoder,
    FrameType,
    GloveInfo,
    SequenceTracker,
    crc32,
    encode_frame,
    encode_info,
    encode_info_request,
    encode_sample,
)
from handctl.errors import ShapeError

# The vectors printed in docs/glove_protocol.md.
INFO_REQUEST_HEX = "e7 9b 01 81 00 00 00 00 00 00 00 00 00 00 00 00 00 00 97 f1 af b5"
SAMPLE_HEX = (
    "e7 9b 01 01 08 00 01 00 00 00 40 42 0f 00 00 00 00 00 00 00 80 3f 00 00 20 c0 e8 0d 05 4c"
)
INFO_HEX = (
    "e7 9b 01 02 24 00 07 00 00 00 15 cd 5b 07 00 00 00 00 01 02 03 00 2c 00 00 00 60 ea 00 00 "
    "40 42 0f 00 ef be ad de 47 4c 2d 30 30 34 32 00 00 00 00 00 00 00 00 00 0f f0 39 5c"
)
DOC_INFO = GloveInfo((1, 2, 3), 44, 60.0, 1_000_000, 0xDEADBEEF, "GL-0042")


def reference_crc32(data: bytes) -> int:
    """Bit-by-bit CRC-32/ISO-HDLC, independent of binascii: reflected poly 0xEDB88320."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def sample_frames(rng: np.random.Generator, n: int, channels: int = 44) -> list[bytes]:
    t0 = int(rng.integers(0, 2**40))
    return [
        encode_sample(k, t0 + k * 16_667, rng.uniform(5, 60, channels).astype(np.float32))
        for k in range(n)
    ]


# -- layout and CRC ------------------------------------------------------------------------------
def test_crc_is_crc32_iso_hdlc() -> None:
    assert crc32(b"123456789") == 0xCBF43926
    assert reference_crc32(b"123456789") == 0xCBF43926
    rng = np.random.default_rng(0)
    for size in (0, 1, 17, 198):
        data = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        assert crc32(data) == reference_crc32(data)


def test_documented_vectors() -> None:
    assert encode_info_request() == bytes.fromhex(INFO_REQUEST_HEX)
    sample = encode_sample(1, 1_000_000, np.array([1.0, -2.5], np.float32))
    assert sample == bytes.fromhex(SAMPLE_HEX)
    assert encode_info(7, 123_456_789, DOC_INFO) == bytes.fromhex(INFO_HEX)
    for frame in (sample, bytes.fromhex(INFO_HEX), bytes.fromhex(INFO_REQUEST_HEX)):
        # The CRC covers everything after the sync bytes and before the CRC, little-endian.
        (crc,) = struct.unpack("<I", frame[-4:])
        assert crc == reference_crc32(frame[2:-4])


def test_header_layout() -> None:
    channels = np.arange(44, dtype=np.float32) * 0.5
    frame = encode_sample(0xFFFFFFFF + 3, 2**40 + 5, channels)
    assert frame[:2] == SYNC == b"\xe7\x9b"
    version, kind, length, seq, time_us = struct.unpack_from("<BBHIQ", frame, 2)
    assert (version, kind, length) == (1, FrameType.SAMPLE, 176)
    assert seq == 2  # wraps modulo 2**32
    assert time_us == 2**40 + 5
    assert len(frame) == HEADER_SIZE + 176 + CRC_SIZE == 198
    np.testing.assert_array_equal(np.frombuffer(frame[18:-4], "<f4"), channels)


def test_info_round_trip() -> None:
    payload = DOC_INFO.to_payload()
    assert len(payload) == INFO_PAYLOAD_SIZE == 36
    assert GloveInfo.from_payload(payload) == DOC_INFO
    (frame,) = FrameDecoder().feed(encode_info(7, 123_456_789, DOC_INFO))
    assert frame.info() == DOC_INFO
    assert (frame.sequence, frame.device_time_us) == (7, 123_456_789)
    with pytest.raises(ValueError, match="not a SAMPLE"):
        frame.channels()


def test_encoder_rejects_bad_input() -> None:
    with pytest.raises(ShapeError):
        encode_sample(0, 0, np.zeros((2, 3)))
    with pytest.raises(ValueError):
        encode_frame(FrameType.SAMPLE, 0, -1, b"\0" * 4)
    with pytest.raises(ValueError):
        GloveInfo((1, 0, 0), 44, 60.0, 1_000_000, 1, "X" * 17).to_payload()


# -- decoder ------------------------------------------------------------------------------------
def test_decoder_byte_by_byte_and_values() -> None:
    rng = np.random.default_rng(1)
    frames = sample_frames(rng, 5)
    decoder = FrameDecoder()
    out = []
    for byte in b"".join(frames):
        out += decoder.feed(bytes([byte]))
    assert [f.sequence for f in out] == [0, 1, 2, 3, 4]
    for frame, wire in zip(out, frames, strict=True):
        np.testing.assert_array_equal(frame.channels(), np.frombuffer(wire[18:-4], "<f4"))
    assert decoder.stats() == {
        "frames": 5, "crc_errors": 0, "header_errors": 0, "resyncs": 0, "bytes_skipped": 0
    }  # fmt: skip
    assert decoder.buffered == 0


def test_decoder_counts_a_corrupted_frame() -> None:
    rng = np.random.default_rng(2)
    a, b, c = sample_frames(rng, 3)
    bad = bytearray(b)
    bad[100] ^= 0x10
    decoder = FrameDecoder()
    out = decoder.feed(a + bytes(bad) + c)
    assert [f.sequence for f in out] == [0, 2]
    assert decoder.crc_errors == 1
    assert decoder.resyncs == 1
    assert decoder.bytes_skipped == len(b)


def test_sync_inside_payload_does_not_hide_the_next_frame() -> None:
    # A payload holding a sync pair and a plausible header that claims a long frame.
    fake_header = SYNC + bytes([1, FrameType.SAMPLE]) + struct.pack("<H", 400)
    payload = np.frombuffer((fake_header + b"\0" * 2).ljust(176, b"\x11"), "<f4")
    frames = [encode_sample(0, 10, payload), encode_sample(1, 20, np.ones(44))]
    truncated = frames[0][:60]  # cut inside the payload, after the fake sync
    decoder = FrameDecoder()
    out = decoder.feed(truncated + frames[1])
    assert [f.sequence for f in out] == [1]
    # and the intact frame with the fake sync inside decodes as itself
    assert [f.sequence for f in FrameDecoder().feed(frames[0] + frames[1])] == [0, 1]


def test_waiting_candidate_does_not_hold_back_a_good_frame() -> None:
    # Garbage ending in a sync and a header that claims 1000 bytes, then one good frame: the
    # good frame comes out at once, not after 1000 more bytes.
    garbage = SYNC + bytes([1, FrameType.SAMPLE]) + struct.pack("<H", 1000) + b"\0" * 12
    good = encode_sample(9, 99, np.ones(44))
    decoder = FrameDecoder()
    out = decoder.feed(garbage + good)
    assert [f.sequence for f in out] == [9]
    assert decoder.buffered == 0


def test_max_payload_rejects_long_lengths_at_once() -> None:
    decoder = FrameDecoder(max_payload=176)
    long = encode_sample(0, 0, np.ones(45))
    assert decoder.feed(long) == []
    assert decoder.header_errors >= 1
    assert decoder.buffered < HEADER_SIZE


def test_split_sync_across_chunks() -> None:
    frame = encode_sample(3, 4, np.ones(44))
    decoder = FrameDecoder()
    assert decoder.feed(b"\x00\x01" + frame[:1]) == []
    assert [f.sequence for f in decoder.feed(frame[1:])] == [3]
    assert decoder.bytes_skipped == 2


def test_unknown_type_and_version_are_rejected() -> None:
    decoder = FrameDecoder()
    bad_type = encode_frame(0x33, 0, 0, b"")
    bad_version = bytearray(encode_sample(0, 0, np.ones(4)))
    bad_version[2] = 2
    good = encode_sample(1, 1, np.ones(4))
    out = decoder.feed(bad_type + bytes(bad_version) + good)
    assert [f.sequence for f in out] == [1]
    assert decoder.header_errors == 2
    assert decoder.crc_errors == 0


@st.composite
def noisy_streams(draw: st.DrawFn) -> tuple[bytes, list[int], int]:
    """Frames with garbage between them, some with flipped bits, some truncated."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    n = draw(st.integers(1, 12))
    frames = sample_frames(rng, n, channels=draw(st.integers(1, 44)))
    wire = bytearray()
    intact: list[int] = []
    for k, frame in enumerate(frames):
        garbage = draw(st.binary(max_size=40))
        if draw(st.booleans()):
            garbage += SYNC  # garbage that looks like the start of a frame
        wire += garbage
        fate = draw(st.sampled_from(["intact", "intact", "flip", "truncate"]))
        if fate == "intact":
            wire += frame
            intact.append(k)
        elif fate == "flip":
            bad = bytearray(frame)
            for _ in range(draw(st.integers(1, 3))):
                pos = draw(st.integers(0, len(bad) - 1))
                bad[pos] ^= 1 << draw(st.integers(0, 7))
            wire += bad
            if bad == frame:  # two flips of the same bit cancel out
                intact.append(k)
        else:
            wire += frame[: draw(st.integers(1, len(frame) - 1))]
    chunk = draw(st.integers(1, 300))
    return bytes(wire), intact, chunk


@settings(max_examples=150, deadline=None)
@given(noisy_streams())
def test_every_intact_frame_recovered_no_corrupted_frame_accepted(
    stream: tuple[bytes, list[int], int],
) -> None:
    wire, intact, chunk = stream
    decoder = FrameDecoder()
    out = []
    for i in range(0, len(wire), chunk):
        out += decoder.feed(wire[i : i + chunk])
    # Only intact frames come out (a flipped frame never passes), each once, in order.
    assert [f.sequence for f in out] == intact


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=2000), st.integers(1, 64))
def test_garbage_never_raises(garbage: bytes, chunk: int) -> None:
    decoder = FrameDecoder()
    out = []
    for i in range(0, len(garbage), chunk):
        out += decoder.feed(garbage[i : i + chunk])
    assert out == []
    # Everything fed is either skipped or still buffered waiting for a frame's end.
    assert decoder.bytes_skipped + decoder.buffered == len(garbage)
    assert decoder.buffered <= HEADER_SIZE + 1024 + CRC_SIZE


# -- sequence tracking ----------------------------------------------------------------------------
def test_sequence_gaps_wrap_duplicates_restart() -> None:
    tracker = SequenceTracker()
    events = [
        tracker.update(seq, t)
        for seq, t in [
            (2**32 - 2, 100), (2**32 - 1, 200), (0, 300),  # wrap is not a gap
            (3, 600),  # 2 lost
            (3, 600),  # duplicate
            (0, 50),  # back to zero and an earlier clock: a restart
            (1, 70),
        ]
    ]  # fmt: skip
    assert events == ["first", "next", "next", "gap", "duplicate", "restart", "next"]
    assert (tracker.dropped, tracker.duplicates, tracker.restarts) == (2, 1, 1)
    tracker.restart()
    assert tracker.update(10, 5) == "first"
    assert tracker.restarts == 2
