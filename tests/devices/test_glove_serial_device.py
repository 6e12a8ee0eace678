"""The serial glove driver against the emulated glove on a pseudo-terminal, faults included."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import theilslopes

from handctl.devices.base import DeviceContext, Reading
from handctl.devices.glove import GloveSerial, GloveSerialConfig, GloveUsbConfig
from handctl.devices.registry import device_class
from handctl.emulators.faults import FaultConfig
from handctl.emulators.glove import GloveEmulator, synthetic_glove_source
from handctl.errors import ConfigError, DeviceError
from handctl.recording.clock import RecordingClock


class RecordedSource:
    """The default synthetic source, remembering every vector it produced, in order."""

    def __init__(self, channels: int = 44) -> None:
        self._source = synthetic_glove_source(channels)
        self.index: dict[bytes, int] = {}

    def __call__(self, t_s: float) -> np.ndarray:
        values = self._source(t_s)
        self.index.setdefault(values.tobytes(), len(self.index))
        return values

    def position(self, channels: np.ndarray) -> int:
        """Where ``channels`` came in the source's output; KeyError if it never did."""
        return self.index[np.asarray(channels, np.float32).tobytes()]


def make_device(port: Path, **overrides: object) -> GloveSerial:
    config = GloveSerialConfig(port=str(port), **overrides)  # type: ignore[arg-type]
    return GloveSerial("glove", config, DeviceContext(clock=RecordingClock()))


def read_for(device: GloveSerial, seconds: float) -> list[Reading]:
    out: list[Reading] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        out += device.read()
    return out


@pytest.fixture
def port(tmp_path: Path) -> Path:
    return tmp_path / "ttyGLOVE0"


@pytest.fixture
def source() -> RecordedSource:
    return RecordedSource()


@pytest.fixture
def clean_glove(port: Path, source: RecordedSource) -> Iterator[GloveEmulator]:
    with GloveEmulator(port, source=source, seed=3) as emulator:
        yield emulator


def test_streams_at_rate_with_the_sources_values(
    port: Path, source: RecordedSource, clean_glove: GloveEmulator
) -> None:
    device = make_device(port)
    with device:
        readings = read_for(device, 2.0)
        assert device.info is not None
        assert device.info.serial_number == "EMU-GLOVE-0001"
        assert device.session_metadata()["glove_info/glove"]["channels"] == 44
    assert {r.topic for r in readings} == {"/glove/raw"}
    samples = [r.sample for r in readings]
    log_ns = np.array([r.log_time_ns for r in readings])
    stamps = np.array([s.stamp_ns for s in samples])
    seqs = np.array([s.sequence for s in samples])
    n = len(samples)
    assert 115 <= n <= 135
    # Host-side rate within 2 % of nominal: the robust (Theil-Sen) slope of arrival time over
    # sequence number, which reads delayed by a loaded machine do not bias; the device clock
    # ticks exactly 1/60 s per sample.
    period_s = theilslopes((log_ns - log_ns[0]) * 1e-9, seqs - seqs[0])[0]
    assert 1.0 / period_s == pytest.approx(60.0, rel=0.02)
    assert np.all(np.diff(seqs) == 1)
    assert np.all(np.abs(np.diff(stamps) - 16_666_667) <= 1000)
    # Values: exactly the source's, in the source's order.
    positions = [source.position(s.channels) for s in samples]
    assert positions == list(range(positions[0], positions[0] + n))
    assert all(s.channels.dtype == np.float32 and s.frame_id == "glove" for s in samples)
    # Acquisition time follows the device clock up to the transport's latency: most samples
    # sit near the lower envelope of host minus device time.
    offset = log_ns - stamps
    assert np.all(np.diff(log_ns) >= 0)
    assert np.median(offset - offset.min()) < 15e6
    stats = device.stats()
    assert stats["samples"] == n and stats["dropped"] == 0 and stats["crc_errors"] == 0
    assert stats["info_frames"] >= 1 and stats["connects"] == 1
    assert device.clock_info()["epoch"] == 0


def test_corrupted_frames_rejected_and_counted_good_frames_kept(
    port: Path, source: RecordedSource
) -> None:
    # 0.2 % of the bytes with a flipped bit: about a third of the 198-byte frames are hit.
    faults = FaultConfig(corrupt_rate=0.002, seed=11)
    with GloveEmulator(port, faults, source=source) as emulator:
        device = make_device(port)
        with device:
            readings = read_for(device, 2.0)
        sent = emulator.frames_sent
        assert emulator.byte_faults.corrupted > 25
    samples = [r.sample for r in readings]
    # Every accepted frame is a frame the source produced, with its own sequence number.
    positions = np.array([source.position(s.channels) for s in samples])
    seqs = np.array([s.sequence for s in samples])
    assert np.all(np.diff(positions) > 0)
    assert np.all(positions - positions[0] == seqs - seqs[0])
    stats = device.stats()
    lost = (seqs[-1] - seqs[0] + 1) - len(samples)
    assert stats["dropped"] == lost > 10
    # A frame whose sync bytes were hit is skipped without a candidate, hence not all counted.
    assert 0.8 * lost <= stats["crc_errors"] + stats["header_errors"] <= lost + 3
    assert stats["resyncs"] >= 1 and stats["bytes_skipped"] > 0
    assert len(samples) >= 0.5 * sent


def test_five_percent_corrupted_bytes_is_a_dead_link(port: Path, source: RecordedSource) -> None:
    # At 5 % of the bytes almost no 198-byte frame arrives intact (0.95**198 ~ 4e-5): nothing
    # corrupted may be accepted, and the driver must declare the link dead after timeout_s.
    faults = FaultConfig(corrupt_rate=0.05, seed=5)
    with GloveEmulator(port, faults, source=source):
        device = make_device(port, timeout_s=0.4)
        accepted: list[Reading] = []
        with pytest.raises(DeviceError, match=r"glove.*ttyGLOVE0.*0\.4 s"):
            device.connect()
            accepted += read_for(device, 3.0)
        device.disconnect()
    for reading in accepted:
        source.position(reading.sample.channels)
    stats = device.stats()
    assert stats["crc_errors"] + stats["header_errors"] > 5


def test_unplug_raises_reconnect_works_and_sequence_restart_is_handled(
    port: Path, source: RecordedSource
) -> None:
    faults = FaultConfig(unplugs=[[0.7, 1.0]])
    with GloveEmulator(port, faults, source=source) as emulator:
        device = make_device(port)
        device.connect()
        before: list[Reading] = []
        with pytest.raises(DeviceError, match=r"glove.*ttyGLOVE0.*unplugged"):
            while True:
                before += device.read()
        device.disconnect()
        with pytest.raises(DeviceError, match="no such port"):
            device.connect()
        deadline = time.monotonic() + 3.0
        while not device.is_connected:
            assert time.monotonic() < deadline, "did not reconnect after the replug"
            try:
                device.connect()
            except DeviceError:
                time.sleep(0.05)
        after = read_for(device, 0.5)
        device.disconnect()
        assert emulator.unplug_count == 1 and emulator.boots == 2
    assert len(before) >= 30 and len(after) >= 25
    first_after = after[0].sample
    # The glove powered up again: sequence and clock start from zero, and the driver says so.
    assert first_after.sequence < 5 < before[-1].sample.sequence
    assert first_after.stamp_ns < before[-1].sample.stamp_ns
    assert np.all(np.diff([r.sample.sequence for r in after]) == 1)
    stats = device.stats()
    assert stats["restarts"] == 1 and stats["connects"] == 2
    assert stats["dropped"] == 0
    assert device.clock_info()["epoch"] == 1
    for reading in before + after:
        source.position(reading.sample.channels)


def test_stall_raises_after_timeout(port: Path) -> None:
    with GloveEmulator(port, FaultConfig(stalls=[[0.5, 3.0]])):
        device = make_device(port, timeout_s=0.5)
        device.connect()
        last = time.monotonic()
        with pytest.raises(DeviceError, match=r"no valid frame.*ttyGLOVE0.*0\.5 s"):
            while True:
                if device.read():
                    last = time.monotonic()
        waited = time.monotonic() - last
        device.disconnect()
    assert 0.45 <= waited <= 0.8


def test_missing_port(tmp_path: Path) -> None:
    device = make_device(tmp_path / "ttyNOPE")
    with pytest.raises(DeviceError, match=r"glove: .*ttyNOPE: no such port"):
        device.connect()
    assert not device.is_connected


def test_silent_port_fails_connect(port: Path) -> None:
    # A port that exists but never sends a frame (another device, or a wrong baud rate).
    with GloveEmulator(port, FaultConfig(stalls=[[0.0, 10.0]])):
        device = make_device(port, timeout_s=0.3)
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match=r"no valid glove frame .*0\.3 s"):
            device.connect()
        assert time.monotonic() - t0 < 1.0
        assert not device.is_connected


@pytest.mark.parametrize(
    ("overrides", "message"),
    [({"channels": 22}, "has 44 channels, the config says channels = 22"),
     ({"rate_hz": 100.0}, "samples at 60 Hz, the config says rate_hz = 100")],
)  # fmt: skip
def test_config_mismatch_with_the_glove(
    port: Path, clean_glove: GloveEmulator, overrides: dict[str, object], message: str
) -> None:
    device = make_device(port, **overrides)
    with pytest.raises(DeviceError, match=message):
        device.connect()
    assert not device.is_connected


def test_registered_kinds_and_config_checks() -> None:
    assert device_class("glove_serial") is GloveSerial
    assert device_class("glove_usb").config_class is GloveUsbConfig
    with pytest.raises(ConfigError, match="channels"):
        GloveSerialConfig(channels=0)
    with pytest.raises(ConfigError, match="timeout_s"):
        GloveSerialConfig(timeout_s=0.01)
    with pytest.raises(ConfigError, match="endpoint_in"):
        GloveUsbConfig(endpoint_in=0x01)
    with pytest.raises(ConfigError, match="packet_size"):
        GloveUsbConfig(packet_size=100)
