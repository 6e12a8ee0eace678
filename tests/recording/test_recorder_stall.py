"""A device that stalls forever (its read never returns) is reported with the moment it went
silent; the take ends on time with everything the other devices recorded."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pytest

from handctl.config.rig import RecorderConfig, RigConfig
from handctl.devices.base import Device, DeviceConfig, Reading
from handctl.devices.registry import register_device
from handctl.recording.recorder import Recorder
from handctl.session.reader import SessionReader
from handctl.session.samples import ImuSample

RELEASE = threading.Event()


@dataclasses.dataclass
class TickerConfig(DeviceConfig):
    kind: str = "test_ticker"
    topic: str = "/imu/head"
    stall_after_s: float = 0.0  # 0: never stalls


@register_device("test_ticker")
class Ticker(Device):
    """A live 100 Hz device; with ``stall_after_s`` its read blocks until the test ends."""

    config_class = TickerConfig

    def topics(self) -> dict[str, type]:
        return {self.config.topic: ImuSample}  # type: ignore[attr-defined]

    def _connect(self) -> None:
        self._t0 = time.monotonic()
        self._n = 0

    def _read(self) -> Sequence[Reading] | None:
        cfg: TickerConfig = self.config  # type: ignore[assignment]
        if cfg.stall_after_s and time.monotonic() - self._t0 > cfg.stall_after_s:
            RELEASE.wait()  # stuck, as a driver blocked in a read without timeout
            return []
        time.sleep(0.01)
        self._n += 1
        now = self.context.clock.now_ns()
        sample = ImuSample(now, "S", np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3))
        return [Reading(cfg.topic, sample, now)]

    def _disconnect(self) -> None:
        return None


@pytest.fixture(autouse=True)
def _release_stuck_threads() -> Iterator[None]:
    RELEASE.clear()
    yield
    RELEASE.set()


def test_a_device_stuck_in_read_is_reported_and_the_take_ends_on_time(tmp_path: Path) -> None:
    rig = RigConfig(
        name="stall-test",
        recorder=RecorderConfig(duration_s=2.5, stall_timeout_s=0.5),
        devices={
            "good": TickerConfig(topic="/imu/head"),
            "stuck": TickerConfig(topic="/imu/forearm", stall_after_s=0.6),
        },
    )
    take = tmp_path / "take.mcap"
    t0 = time.monotonic()
    report = Recorder(rig, take).run()
    wall = time.monotonic() - t0
    assert wall < 2.5 + 2.0, wall  # not held up by the thread that never returns

    faults = report.devices["stuck"]["faults"]
    assert len(faults) == 1 and "stalled" in faults[0]["message"]
    assert faults[0]["last_reading_s"] == pytest.approx(0.6, abs=0.15)
    assert faults[0]["gap_s"] is None  # it never came back
    assert report.devices["good"]["faults"] == []

    with SessionReader(take) as reader:
        topics = reader.topics()
        assert topics["/imu/forearm"].count < 0.8 * 100
        t = np.diff(reader.log_times("/imu/head")) * 1e-9
        assert t.sum() > 2.3 and t.max() < 0.3
