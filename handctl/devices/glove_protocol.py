"""The glove's wire protocol: framing, CRC, a streaming decoder and sequence tracking.

No public protocol exists for the 44-channel stretch-sensing glove, so handctl defines one; the
full specification, with test vectors, is ``docs/glove_protocol.md``. In short, every frame is

======  ====  ==========================================================================
offset  size  field (little-endian)
======  ====  ==========================================================================
0       2     sync ``E7 9B``
2       1     protocol version (1)
3       1     frame type (:class:`FrameType`)
4       2     payload length n, bytes
6       4     sequence number, uint32, wraps (samples count up by one per sample)
10      8     device clock, uint64 microseconds since the device powered up
18      n     payload (a sample: C x float32 channel values, device units)
18 + n  4     CRC-32 (``binascii.crc32``) of bytes 2 .. 17 + n (everything but sync and CRC)
======  ====  ==========================================================================

:class:`FrameDecoder` turns any byte stream into frames and never raises on what it is fed: it
resynchronises after garbage, truncation and flipped bits, and counts what it threw away.
:class:`SequenceTracker` turns the sample sequence numbers into dropped-frame counts and
detects a device restart (power cycle).
"""

from __future__ import annotations

import binascii
import dataclasses
import enum
import struct

import numpy as np

from handctl.errors import ShapeError

#: The two sync bytes that open every frame (see docs/glove_protocol.md for the choice).
SYNC = b"\xe7\x9b"
#: The protocol version this module speaks.
VERSION = 1
#: Bytes before the payload: sync, version, type, length, sequence, device clock.
HEADER_SIZE = 18
#: Bytes after the payload: the CRC-32.
CRC_SIZE = 4
#: Largest payload the decoder accepts by default (a 256-channel sample).
MAX_PAYLOAD = 1024
#: The device clock's tick rate: microseconds.
CLOCK_HZ = 1_000_000
#: Sequence numbers are uint32 and wrap.
SEQUENCE_MODULUS = 2**32

_HEADER = struct.Struct("<2sBBHIQ")
_CRC = struct.Struct("<I")
_INFO = struct.Struct("<BBBBHHIII16s")
#: Size of an INFO frame's payload.
INFO_PAYLOAD_SIZE = _INFO.size


class FrameType(enum.IntEnum):
    """What a frame carries. Host-to-device frames have the high bit set."""

    SAMPLE = 0x01
    """Device to host: one reading of every channel, float32 each."""
    INFO = 0x02
    """Device to host: firmware version, channel count, rates, boot id, serial number."""
    INFO_REQUEST = 0x81
    """Host to device: ask for an INFO frame (empty payload)."""


_KNOWN_TYPES = frozenset(int(t) for t in FrameType)


@dataclasses.dataclass(frozen=True, slots=True)
class GloveInfo:
    """What the glove says about itself in an INFO frame.

    Parameters
    ----------
    firmware : tuple of int
        Firmware version (major, minor, patch).
    channels : int
        Number of channels in every SAMPLE frame.
    rate_hz : float
        Nominal sample rate, Hz (sent in millihertz).
    clock_hz : int
        Tick rate of the device clock in the header; 1 000 000 (microseconds) in version 1.
    boot_id : int
        A random uint32 the device draws at power-up; a new value means the device restarted.
    serial_number : str
        Up to 16 ASCII characters.
    """

    firmware: tuple[int, int, int]
    channels: int
    rate_hz: float
    clock_hz: int
    boot_id: int
    serial_number: str

    def to_payload(self) -> bytes:
        """The INFO payload (``INFO_PAYLOAD_SIZE`` bytes)."""
        serial = self.serial_number.encode("ascii")
        if len(serial) > 16:
            raise ValueError(f"serial_number has at most 16 ASCII characters, got {serial!r}")
        major, minor, patch = self.firmware
        return _INFO.pack(
            major, minor, patch, 0, self.channels, 0,
            round(self.rate_hz * 1000), self.clock_hz, self.boot_id, serial,
        )  # fmt: skip

    @classmethod
    def from_payload(cls, payload: bytes) -> GloveInfo:
        """Parse an INFO payload; ShapeError when it has the wrong size."""
        if len(payload) != INFO_PAYLOAD_SIZE:
            raise ShapeError(f"INFO payload has {INFO_PAYLOAD_SIZE} bytes, got {len(payload)}")
        major, minor, patch, _, channels, _, rate_mhz, clock_hz, boot_id, serial = _INFO.unpack(
            payload
        )
        return cls(
            firmware=(major, minor, patch),
            channels=channels,
            rate_hz=rate_mhz / 1000.0,
            clock_hz=clock_hz,
            boot_id=boot_id,
            serial_number=serial.rstrip(b"\0").decode("ascii", errors="replace"),
        )

    def as_dict(self) -> dict[str, object]:
        """JSON-able form, for session metadata."""
        return {
            "firmware": ".".join(str(v) for v in self.firmware),
            "channels": self.channels,
            "rate_hz": self.rate_hz,
            "clock_hz": self.clock_hz,
            "boot_id": self.boot_id,
            "serial_number": self.serial_number,
        }


@dataclasses.dataclass(frozen=True, slots=True)
class Frame:
    """One decoded, CRC-checked frame.

    Parameters
    ----------
    type : int
        The frame type (a :class:`FrameType` value when known).
    sequence : int
        Sequence number, uint32.
    device_time_us : int
        Device clock, microseconds since the device powered up.
    payload : bytes
        The payload as sent.
    """

    type: int
    sequence: int
    device_time_us: int
    payload: bytes

    def channels(self) -> np.ndarray:
        """The channel values of a SAMPLE frame, shape (C,), float32, device units."""
        if self.type != FrameType.SAMPLE:
            raise ValueError(f"frame type {self.type:#04x} is not a SAMPLE frame")
        return np.frombuffer(self.payload, dtype="<f4").astype(np.float32)

    def info(self) -> GloveInfo:
        """The content of an INFO frame."""
        if self.type != FrameType.INFO:
            raise ValueError(f"frame type {self.type:#04x} is not an INFO frame")
        return GloveInfo.from_payload(self.payload)


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC of ``data``: poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF.

    The CRC of ``b"123456789"`` is ``0xCBF43926``.
    """
    return binascii.crc32(data) & 0xFFFFFFFF


def encode_frame(
    frame_type: int, sequence: int, device_time_us: int, payload: bytes = b""
) -> bytes:
    """One frame on the wire.

    Parameters
    ----------
    frame_type : int
        A :class:`FrameType` (any byte is accepted, so tests can send unknown types).
    sequence : int
        Sequence number; reduced modulo 2**32.
    device_time_us : int
        Device clock, microseconds, 0 <= t < 2**64.
    payload : bytes
        At most 65535 bytes.
    """
    if not 0 <= frame_type <= 0xFF:
        raise ValueError(f"frame type must be a byte, got {frame_type}")
    if not 0 <= device_time_us < 2**64:
        raise ValueError(f"device_time_us must fit in uint64, got {device_time_us}")
    if len(payload) > 0xFFFF:
        raise ShapeError(f"payload has at most 65535 bytes, got {len(payload)}")
    head = _HEADER.pack(
        SYNC, VERSION, frame_type, len(payload), sequence % SEQUENCE_MODULUS, device_time_us
    )
    body = head[2:] + payload
    return SYNC + body + _CRC.pack(crc32(body))


def encode_sample(sequence: int, device_time_us: int, channels: np.ndarray) -> bytes:
    """A SAMPLE frame carrying ``channels``, shape (C,), any real dtype (sent as float32)."""
    values = np.asarray(channels)
    if values.ndim != 1 or values.size == 0 or values.size * 4 > 0xFFFF:
        raise ShapeError(f"channels must have shape (C,) with 1 <= C, got {values.shape}")
    return encode_frame(
        FrameType.SAMPLE, sequence, device_time_us, values.astype("<f4", copy=False).tobytes()
    )


def encode_info(sequence: int, device_time_us: int, info: GloveInfo) -> bytes:
    """An INFO frame; ``sequence`` is the sequence number the next sample will carry."""
    return encode_frame(FrameType.INFO, sequence, device_time_us, info.to_payload())


def encode_info_request() -> bytes:
    """The host's INFO_REQUEST frame (sequence 0, time 0, no payload)."""
    return encode_frame(FrameType.INFO_REQUEST, 0, 0)


class FrameDecoder:
    """Streaming frame decoder: feed it bytes as they arrive, get the valid frames back.

    A candidate frame starts at every sync pair. It is accepted only when its header is
    plausible (version 1, a known type, a payload length within ``max_payload`` and right for
    its type) and its CRC matches. A rejected candidate costs one byte: the search goes on from
    the byte after its first sync byte, so a sync pair inside a payload, a frame cut short or a
    corrupted length never hides a good frame that starts within the span it claimed. While a
    candidate waits for the rest of its bytes, later candidates already complete in the buffer
    are checked too; a valid one proves the waiting one false, so a good frame is never held
    back by garbage before it.

    Parameters
    ----------
    max_payload : int
        Largest payload accepted, bytes; a driver that knows its channel count passes
        ``4 * channels`` so a corrupted length is rejected at once instead of waited for.

    Attributes
    ----------
    frames, crc_errors, header_errors, resyncs, bytes_skipped, bytes_fed : int
        Valid frames; candidates whose CRC failed; candidates with an impossible header; times
        the decoder lost alignment and discarded bytes before the next valid frame; bytes
        discarded; bytes fed.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        if not 0 <= max_payload <= 0xFFFF:
            raise ValueError(f"max_payload must be in [0, 65535], got {max_payload}")
        self.max_payload = max_payload
        self._buf = bytearray()
        self._skipping = False
        self.frames = 0
        self.crc_errors = 0
        self.header_errors = 0
        self.resyncs = 0
        self.bytes_skipped = 0
        self.bytes_fed = 0

    def reset(self) -> None:
        """Forget buffered bytes (after reopening the link); the counters are kept."""
        self._buf.clear()
        self._skipping = False

    @property
    def buffered(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    def stats(self) -> dict[str, int]:
        """The counters, by name."""
        return {
            "frames": self.frames,
            "crc_errors": self.crc_errors,
            "header_errors": self.header_errors,
            "resyncs": self.resyncs,
            "bytes_skipped": self.bytes_skipped,
        }

    def _plausible(self, frame_type: int, length: int) -> bool:
        if frame_type not in _KNOWN_TYPES or length > self.max_payload:
            return False
        if frame_type == FrameType.SAMPLE:
            return length > 0 and length % 4 == 0
        if frame_type == FrameType.INFO:
            return length == INFO_PAYLOAD_SIZE
        return length == 0

    def _candidate(self, start: int) -> Frame | int | None:
        """The frame at ``start``; else its total size if incomplete, ``None`` if invalid."""
        buf = self._buf
        if len(buf) - start < HEADER_SIZE:
            # The header is not all here yet; reject early what is already impossible.
            if len(buf) - start >= 3 and buf[start + 2] != VERSION:
                return None
            return HEADER_SIZE + CRC_SIZE
        _, version, frame_type, length, sequence, device_us = _HEADER.unpack_from(buf, start)
        if version != VERSION or not self._plausible(frame_type, length):
            return None
        end = start + HEADER_SIZE + length
        if len(buf) < end + CRC_SIZE:
            return end + CRC_SIZE - start
        if binascii.crc32(memoryview(buf)[start + 2 : end]) != _CRC.unpack_from(buf, end)[0]:
            return None
        return Frame(frame_type, sequence, device_us, bytes(buf[start + HEADER_SIZE : end]))

    def _skip(self, n: int) -> None:
        if n <= 0:
            return
        if not self._skipping:
            self._skipping = True
            self.resyncs += 1
        self.bytes_skipped += n
        del self._buf[:n]

    def _accept(self, frame: Frame, out: list[Frame]) -> None:
        del self._buf[: HEADER_SIZE + len(frame.payload) + CRC_SIZE]
        self._skipping = False
        self.frames += 1
        out.append(frame)

    def feed(self, data: bytes) -> list[Frame]:
        """Add ``data`` to the stream; the frames it completes, in order. Never raises."""
        self.bytes_fed += len(data)
        self._buf += data
        out: list[Frame] = []
        buf = self._buf
        while buf:
            start = buf.find(SYNC)
            if start < 0:
                # Keep a trailing first sync byte: its partner may be in the next chunk.
                self._skip(len(buf) - 1 if buf[-1] == SYNC[0] else len(buf))
                break
            self._skip(start)
            found = self._candidate(0)
            if isinstance(found, Frame):
                self._accept(found, out)
                continue
            if found is None:
                self._count_rejected()
                self._skip(1)
                continue
            # Incomplete: accept a later complete frame inside its claimed span, if any.
            later = self._later_frame(found)
            if later is None:
                break
            self._skip(later)
        return out

    def _count_rejected(self) -> None:
        buf = self._buf
        if len(buf) >= HEADER_SIZE:
            _, version, frame_type, length, _, _ = _HEADER.unpack_from(buf, 0)
            if version == VERSION and self._plausible(frame_type, length):
                self.crc_errors += 1
                return
        self.header_errors += 1

    def _later_frame(self, span: int) -> int | None:
        """Offset of a valid frame starting inside the first ``span`` bytes, else None."""
        buf = self._buf
        start = buf.find(SYNC, 1, span)
        while start >= 0:
            if isinstance(self._candidate(start), Frame):
                # The waiting candidate was false; count it like any rejected candidate.
                self._count_rejected()
                return start
            start = buf.find(SYNC, start + 1, span)
        return None


@dataclasses.dataclass
class SequenceTracker:
    """Follows a device's sample sequence numbers: drops, duplicates and restarts.

    A forward jump of ``k`` (modulo 2**32, less than 2**31) means ``k - 1`` samples were lost. A
    step backwards in the sequence or in the device clock means the device restarted (power
    cycle): its counter and clock started again from zero, so nothing is counted as lost.

    Attributes
    ----------
    dropped, duplicates, restarts : int
        Samples lost by sequence gap, samples seen twice, device restarts detected.
    """

    dropped: int = 0
    duplicates: int = 0
    restarts: int = 0
    last_sequence: int | None = None
    last_time_us: int | None = None

    def update(self, sequence: int, device_time_us: int) -> str:
        """Account for one sample; returns ``"first"``, ``"next"``, ``"gap"``, ``"duplicate"``
        or ``"restart"``. A duplicate should be discarded by the caller."""
        last, last_t = self.last_sequence, self.last_time_us
        if last is None or last_t is None:
            result = "first"
        else:
            step = (sequence - last) % SEQUENCE_MODULUS
            if device_time_us < last_t or step >= SEQUENCE_MODULUS // 2:
                self.restarts += 1
                result = "restart"
            elif step == 0:
                self.duplicates += 1
                return "duplicate"
            elif step == 1:
                result = "next"
            else:
                self.dropped += step - 1
                result = "gap"
        self.last_sequence, self.last_time_us = sequence, device_time_us
        return result

    def restart(self) -> None:
        """Forget the last sequence number (the device said it restarted)."""
        if self.last_sequence is not None:
            self.restarts += 1
        self.last_sequence = self.last_time_us = None
