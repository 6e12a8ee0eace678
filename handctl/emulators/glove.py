"""An emulated 44-channel stretch-sensing glove on a pseudo-terminal.

It speaks ``docs/glove_protocol.md`` byte for byte: an INFO frame at power-up and on request,
then one SAMPLE frame per period of its own sample timer. Its clock is a crystal of its own: it
starts at a random time since power-up and runs ``clock_drift_ppm`` fast against the host's, and
frames are paced on that clock's absolute deadlines, so the rate does not drift with the
scheduler. Each frame leaves the UART at its deadline and reaches the host at the baud rate (10
bits per byte, 8N1: a 44-channel SAMPLE frame takes 2.2 ms at 921600 baud); a frame waits for the
one before it to leave the line. Unplugging is a power cycle: after the replug the clock and the
sequence number start again from zero, with a new boot id.

Like a real UART, the glove does not wait for a host that is not reading: when the host's
receive buffer is full (nobody has the port open, or the driver is stuck) frames are lost and
counted in :attr:`GloveEmulator.frames_overflowed`.
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import termios
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handctl.devices.glove_protocol import (
    FrameDecoder,
    FrameType,
    GloveInfo,
    encode_info,
    encode_sample,
)
from handctl.emulators.emulator import SerialEmulator
from handctl.emulators.faults import FaultConfig
from handctl.errors import ShapeError

GloveSource = Callable[[float], np.ndarray]
"""``source(t_s) -> (C,) float32``: channel values (device units) at ``t_s`` seconds after the
emulator started (host time of the sample's deadline)."""

#: Unread bytes at which the host's receive buffer counts as full (Linux's tty buffer is 4 KiB).
HOST_BUFFER_BYTES = 4000
#: Frames later than this are dropped rather than sent in a burst (after a stall).
MAX_LATENESS_S = 0.25


def synthetic_glove_source(channels: int = 44) -> GloveSource:
    """Smooth, bounded channel values in picofarads: each channel a sum of two slow sines.

    Parameters
    ----------
    channels : int
        Number of channels C.

    Returns
    -------
    callable
        ``source(t_s) -> np.ndarray (C,) float32``, values in about [10, 40] pF.
    """
    c = np.arange(channels, dtype=np.float64)
    base = 20.0 + 5.0 * np.sin(0.7 * c)
    f1, f2 = 0.15 + 0.023 * c, 0.9 + 0.041 * c
    p1, p2 = 0.37 * c, 1.3 * c

    def source(t_s: float) -> np.ndarray:
        wave = 6.0 * np.sin(2 * np.pi * f1 * t_s + p1) + 2.5 * np.sin(2 * np.pi * f2 * t_s + p2)
        return (base + wave).astype(np.float32)

    return source


class GloveEmulator(SerialEmulator):
    """A stretch-sensing glove streaming on an emulated serial port.

    Parameters
    ----------
    path : str or Path
        Port path the driver opens.
    faults : FaultConfig, optional
        Byte faults, stalls and unplugs.
    source : callable, optional
        ``source(t_s) -> (C,) float32`` channel values; default :func:`synthetic_glove_source`.
    rate_hz : float
        Nominal sample rate, Hz, on the device's clock.
    channels : int
        Channels per sample, C.
    clock_drift_ppm : float
        How much faster the device's crystal runs than the host's, parts per million.
    seed : int
        Seed of the clock offset and boot ids.
    serial_number : str
        Reported in the INFO frame (at most 16 ASCII characters).
    firmware : tuple of int
        Reported firmware version.
    baudrate : int
        UART rate, bit/s, at which the frames are paced (default 921600, the driver's default).

    Attributes
    ----------
    frames_sent, frames_overflowed, frames_late, info_sent : int
        Samples sent; samples lost because the host's buffer was full; samples skipped because
        they were more than ``MAX_LATENESS_S`` late (stall); INFO frames sent.
    """

    def __init__(
        self,
        path: str | Path,
        faults: FaultConfig | None = None,
        *,
        source: GloveSource | None = None,
        rate_hz: float = 60.0,
        channels: int = 44,
        clock_drift_ppm: float = 30.0,
        seed: int = 0,
        serial_number: str = "EMU-GLOVE-0001",
        firmware: tuple[int, int, int] = (1, 0, 0),
        baudrate: int = 921600,
    ) -> None:
        super().__init__(path, faults, baudrate=baudrate)
        if not 0 < rate_hz <= 2000:
            raise ValueError(f"rate_hz must be in (0, 2000], got {rate_hz}")
        if not 1 <= channels <= 256:
            raise ValueError(f"channels must be in [1, 256], got {channels}")
        if abs(clock_drift_ppm) >= 1000:
            raise ShapeError(f"clock_drift_ppm must be below 1000 in size, got {clock_drift_ppm}")
        self.source = source or synthetic_glove_source(channels)
        self.rate_hz = float(rate_hz)
        self.channels = int(channels)
        self.clock_drift_ppm = float(clock_drift_ppm)
        self.serial_number = serial_number
        self.firmware = firmware
        self._rng = np.random.default_rng(seed)
        self._requests = FrameDecoder(max_payload=0)
        self._monitor_fd: int | None = None
        self._boot_t: float | None = None  # host seconds (since start) of the power-up
        self._clock0_us = int(self._rng.integers(1_000_000, 3_600_000_000))
        self._boot_id = 0
        self._next = 0  # index of the next sample since power-up
        self.boots = 0
        self.frames_sent = 0
        self.frames_overflowed = 0
        self.frames_late = 0
        self.info_sent = 0

    # -- the device's clock ------------------------------------------------------------------
    @property
    def _speed(self) -> float:
        return 1.0 + self.clock_drift_ppm * 1e-6

    def device_time_us(self, t_s: float) -> int:
        """The device clock (µs since power-up) at host time ``t_s`` (s since start)."""
        boot = self._boot_t if self._boot_t is not None else 0.0
        return self._clock0_us + math.floor((t_s - boot) * self._speed * 1e6)

    def _sample_time_us(self, k: int) -> int:
        """Device clock of sample ``k``: its timer fires every 1/rate_hz of device time."""
        return self._clock0_us + (k * 1_000_000_000) // round(self.rate_hz * 1000)

    def _deadline_s(self, k: int) -> float:
        """Host time (s since start) at which sample ``k`` is due."""
        assert self._boot_t is not None
        return self._boot_t + k / (self.rate_hz * self._speed)

    def info(self) -> GloveInfo:
        """What the INFO frame reports now."""
        return GloveInfo(
            firmware=self.firmware,
            channels=self.channels,
            rate_hz=self.rate_hz,
            clock_hz=1_000_000,
            boot_id=self._boot_id,
            serial_number=self.serial_number,
        )

    # -- serving -----------------------------------------------------------------------------
    def _power_on(self, t_s: float) -> None:
        self._boot_t = t_s
        self._next = 0
        self._boot_id = int(self._rng.integers(1, 2**32))
        self.boots += 1
        self._open_monitor()
        self._send_info(t_s)

    def _send_info(self, t_s: float) -> None:
        self.send(encode_info(self._next, self.device_time_us(t_s), self.info()))
        self.info_sent += 1

    def _open_monitor(self) -> None:
        # A second handle on the port's device side, only to ask how much the host left unread.
        self._close_monitor()
        with contextlib.suppress(OSError):
            self._monitor_fd = os.open(self.path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)

    def _close_monitor(self) -> None:
        if self._monitor_fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._monitor_fd)
            self._monitor_fd = None

    def _host_buffer_full(self) -> bool:
        if self._monitor_fd is None:
            return False
        try:
            unread = int.from_bytes(
                fcntl.ioctl(self._monitor_fd, termios.FIONREAD, b"\0\0\0\0"), "little"
            )
        except OSError:
            return False
        return unread >= HOST_BUFFER_BYTES

    def _serve(self, t_s: float) -> None:
        if self._boot_t is None:
            self._power_on(t_s)
        wait = max(0.0, min(0.005, self._deadline_s(self._next) - t_s))
        for frame in self._requests.feed(self.link.read(4096, wait)):
            if frame.type == FrameType.INFO_REQUEST:
                self._send_info(self.elapsed_s())
        now = self.elapsed_s()
        while self._deadline_s(self._next) <= now:
            k = self._next
            self._next += 1
            deadline = self._deadline_s(k)
            if now - deadline > MAX_LATENESS_S:
                self.frames_late += 1
                continue
            values = np.asarray(self.source(deadline), dtype=np.float32)
            if values.shape != (self.channels,):
                raise ShapeError(
                    f"glove source returned shape {values.shape}, expected ({self.channels},)"
                )
            if self._host_buffer_full():
                self.frames_overflowed += 1
                continue
            self.send(encode_sample(k, self._sample_time_us(k), values), start_s=deadline)
            self.frames_sent += 1

    def _on_replug(self) -> None:
        # A power cycle: the clock restarts at the firmware's boot time, the sequence at 0.
        self._boot_t = None
        self._clock0_us = int(self._rng.integers(50_000, 300_000))
        self._requests.reset()

    def stop(self) -> None:
        """Stop serving and remove the port."""
        super().stop()
        self._close_monitor()
