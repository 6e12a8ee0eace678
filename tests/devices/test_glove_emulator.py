"""The emulated glove: its clock, its pacing, its INFO answer, and what it does when unread."""

from __future__ import annotations

import os
import select
import termios
import time
from pathlib import Path

import numpy as np
import pytest

from handctl.devices.glove_protocol import (
    FrameDecoder,
    FrameType,
    encode_info_request,
)
from handctl.emulators.faults import FaultConfig
from handctl.emulators.glove import GloveEmulator, synthetic_glove_source


class RawPort:
    """A bare reader of the emulated port (no driver), decoding what arrives."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        termios.tcflush(self.fd, termios.TCIFLUSH)
        self.decoder = FrameDecoder()

    def frames_for(self, seconds: float) -> list:
        out = []
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            ready, _, _ = select.select([self.fd], [], [], left)
            if ready:
                out += self.decoder.feed(os.read(self.fd, 4096))
        return out

    def close(self) -> None:
        os.close(self.fd)


def test_device_clock_drifts_and_starts_at_a_seeded_offset(tmp_path: Path) -> None:
    a = GloveEmulator(tmp_path / "a", seed=1)
    b = GloveEmulator(tmp_path / "b", seed=1, clock_drift_ppm=-50.0)
    c = GloveEmulator(tmp_path / "c", seed=2)
    assert a.device_time_us(0.0) == b.device_time_us(0.0) != c.device_time_us(0.0)
    assert a.device_time_us(0.0) >= 1_000_000  # it has been on for a while
    assert a.device_time_us(100.0) - a.device_time_us(0.0) == 100_003_000  # +30 ppm
    assert b.device_time_us(100.0) - b.device_time_us(0.0) == 99_995_000
    with pytest.raises(ValueError):
        GloveEmulator(tmp_path / "d", channels=0)


def test_paced_on_its_own_clock(tmp_path: Path) -> None:
    port = tmp_path / "ttyG"
    with GloveEmulator(port, rate_hz=100.0, channels=8, seed=4) as emulator:
        reader = RawPort(port)
        frames = reader.frames_for(1.0)
        reader.close()
    samples = [f for f in frames if f.type == FrameType.SAMPLE]
    assert 95 <= len(samples) <= 102
    assert np.all(np.diff([f.sequence for f in samples]) == 1)
    # The device timer fires every 10 000 µs of device time, exactly (absolute deadlines).
    assert set(np.diff([f.device_time_us for f in samples])) == {10_000}
    assert all(f.channels().shape == (8,) for f in samples)
    assert emulator.frames_sent >= len(samples)


def test_answers_an_info_request(tmp_path: Path) -> None:
    port = tmp_path / "ttyG"
    with GloveEmulator(port, serial_number="GL-77", firmware=(3, 1, 4)) as emulator:
        time.sleep(0.1)  # the power-up INFO goes out before anyone listens
        reader = RawPort(port)
        os.write(reader.fd, encode_info_request())
        frames = reader.frames_for(0.2)
        reader.close()
    infos = [f for f in frames if f.type == FrameType.INFO]
    assert len(infos) == 1 and emulator.info_sent == 2  # one at power-up, one on request
    info = infos[0].info()
    assert (info.serial_number, info.firmware, info.channels) == ("GL-77", (3, 1, 4), 44)
    assert info.rate_hz == 60.0 and info.clock_hz == 1_000_000 and info.boot_id != 0
    # An INFO frame carries the next sample's sequence number and the device clock.
    first_sample = next(f for f in frames if f.type == FrameType.SAMPLE and f.sequence >= 1)
    assert infos[0].device_time_us <= first_sample.device_time_us + 20_000


def test_unread_port_loses_frames_instead_of_blocking(tmp_path: Path) -> None:
    # Nobody reads: like a UART, the glove goes on sending and the frames are lost once the
    # host's buffer is full; its clock and its pacing are not held up.
    port = tmp_path / "ttyG"
    with GloveEmulator(port, seed=5) as emulator:
        time.sleep(1.5)
        reader = RawPort(port)  # flushes the stale bytes, as opening a serial port does
        frames = [f for f in reader.frames_for(0.3) if f.type == FrameType.SAMPLE]
        reader.close()
    assert emulator.frames_overflowed > 40
    expected = 60 * emulator.elapsed_s()
    total = emulator.frames_sent + emulator.frames_overflowed
    assert total == pytest.approx(expected, abs=4)
    assert len(frames) >= 15
    assert frames[-1].sequence >= 100  # the sequence kept counting through the losses


def test_stall_skips_the_frames_it_could_not_send(tmp_path: Path) -> None:
    port = tmp_path / "ttyG"
    with GloveEmulator(port, FaultConfig(stalls=[[0.3, 0.5]])) as emulator:
        reader = RawPort(port)
        frames = [f for f in reader.frames_for(1.2) if f.type == FrameType.SAMPLE]
        reader.close()
    seqs = np.array([f.sequence for f in frames])
    gaps = np.diff(seqs)
    # One jump of about 0.5 s worth of samples, less what MAX_LATENESS_S lets through late.
    assert gaps.max() >= 10 and np.sum(gaps > 1) == 1
    assert emulator.frames_late == gaps.max() - 1


def test_synthetic_source_is_smooth_and_bounded() -> None:
    source = synthetic_glove_source(44)
    t = np.arange(0, 10, 1 / 60)
    values = np.stack([source(x) for x in t])
    assert values.shape == (600, 44) and values.dtype == np.float32
    assert values.min() > 5 and values.max() < 45
    assert np.abs(np.diff(values, axis=0)).max() < 2.0  # pF per sample: smooth
    assert np.all(values.std(axis=0) > 1.0)  # every channel moves


def test_frames_are_paced_at_the_baud_rate(tmp_path: Path) -> None:
    # 44 channels at 60 Hz need 118 800 baud; at 38 400 the line carries at most 3840 bytes/s,
    # so the glove can send fewer frames than its timer asks for, never more bytes than fit.
    port = tmp_path / "ttyG"
    with GloveEmulator(port, rate_hz=60.0, baudrate=38400, seed=3) as emulator:
        reader = RawPort(port)
        try:
            received = 0
            t0 = time.monotonic()
            while (left := t0 + 1.5 - time.monotonic()) > 0:
                ready, _, _ = select.select([reader.fd], [], [], left)
                if ready:
                    received += len(os.read(reader.fd, 4096))
            elapsed = time.monotonic() - t0
        finally:
            reader.close()
    assert received <= elapsed * 3840 + 400  # plus what was queued when we began
    assert received >= 0.5 * elapsed * 3840  # the line is kept busy
    assert emulator.frames_late > 0  # frames that could not leave in time are dropped
