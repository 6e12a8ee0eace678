"""The recorder: threads per device, faults reported and survived, metadata, clean stops."""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from handctl.config.fields import doc_field
from handctl.config.rig import RecorderConfig, RigConfig
from handctl.devices.base import Device, DeviceConfig, Reading
from handctl.devices.registry import register_device
from handctl.errors import DeviceError, SessionFormatError
from handctl.recording.recorder import Recorder
from handctl.session.reader import SessionReader
from handctl.session.samples import ImuSample


@dataclasses.dataclass
class CounterConfig(DeviceConfig):
    kind: str = "test_counter"
    rate_hz: float = doc_field(100.0, "rate")
    count: int = doc_field(50, "readings before the stream ends; 0 = endless")
    fail_at: int = doc_field(-1, "raise DeviceError once at this reading")
    fail_connects: int = doc_field(0, "connect attempts that fail after the fault")
    topic: str = doc_field("/imu/test", "topic")


@register_device("test_counter")
class CounterDevice(Device):
    """A fake IMU paced by the recording clock; can fail once and refuse to reconnect a while."""

    config_class = CounterConfig

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.i = 0
        self.failed = False
        self.refusals = 0

    @property
    def ends_by_itself(self) -> bool:  # type: ignore[override]
        return self.config.count > 0

    def topics(self) -> dict[str, type]:
        return {self.config.topic: ImuSample}

    def _connect(self) -> None:
        if self.failed and self.refusals < self.config.fail_connects:
            self.refusals += 1
            raise DeviceError("unplugged")

    def _read(self) -> Sequence[Reading] | None:
        cfg = self.config
        if cfg.count and self.i >= cfg.count:
            return None
        if self.i == cfg.fail_at and not self.failed:
            self.failed = True
            raise DeviceError("bus error")
        t = self.context.clock.start_ns + int(self.i * 1e9 / cfg.rate_hz)
        if self.context.realtime:
            self.context.clock.sleep_until(t)
        sample = ImuSample(self.i, "S", np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3))
        self.i += 1
        return [Reading(cfg.topic, sample, t)]

    def _disconnect(self) -> None:
        pass


def make_rig(**devices: CounterConfig) -> RigConfig:
    return RigConfig(name="test", recorder=RecorderConfig(duration_s=0.0), devices=dict(devices))


def test_records_every_device_and_metadata(tmp_path: Path) -> None:
    rig = make_rig(
        a=CounterConfig(count=40, topic="/imu/a"), b=CounterConfig(count=25, topic="/imu/b")
    )
    report = Recorder(rig, tmp_path / "t.mcap").run()
    assert report.messages == {"/imu/a": 40, "/imu/b": 25}
    with SessionReader(tmp_path / "t.mcap") as reader:
        topics = reader.topics()
        assert topics["/imu/a"].count == 40 and topics["/imu/b"].count == 25
        meta = reader.metadata()
        assert {"session", "recording"} <= set(meta)
        assert 'kind = "test_counter"' in reader.json_metadata("session")["rig_config"]
        assert reader.json_metadata("recording")["devices"]["a"]["readings"] == 40
        times = [s.log_time_ns for s in reader.samples()]
        assert times == sorted(times)


def test_fault_is_reported_and_the_rest_goes_on(tmp_path: Path) -> None:
    rig = make_rig(
        flaky=CounterConfig(count=60, fail_at=20, fail_connects=2, topic="/imu/flaky"),
        steady=CounterConfig(count=60, topic="/imu/steady"),
    )
    logs: list[str] = []
    report = Recorder(rig, tmp_path / "t.mcap", log=logs.append).run()
    assert report.messages == {"/imu/flaky": 60, "/imu/steady": 60}
    # One outage, one fault: the failed reconnects belong to it and its gap covers them.
    faults = report.devices["flaky"]["faults"]
    assert [f["message"] for f in faults] == ["bus error"]
    assert faults[0]["gap_s"] >= 0.29  # the first two back-off waits, 0.1 + 0.2 s
    assert report.devices["steady"]["faults"] == []
    assert any("bus error" in line for line in logs)
    assert any("reconnect failed: unplugged" in line for line in logs)
    assert any("back after" in line for line in logs)
    with SessionReader(tmp_path / "t.mcap") as reader:
        assert reader.json_metadata("recording")["devices"]["flaky"]["faults"]


def test_stop_ends_an_open_ended_take_with_a_complete_file(tmp_path: Path) -> None:
    rig = make_rig(live=CounterConfig(count=0, rate_hz=200.0))
    recorder = Recorder(rig, tmp_path / "t.mcap", realtime=True)
    timer = threading.Timer(0.5, recorder.stop)
    timer.start()
    t0 = time.monotonic()
    report = recorder.run()
    assert time.monotonic() - t0 < 5.0
    assert report.interrupted
    n = report.messages["/imu/test"]
    assert 40 <= n <= 200
    with SessionReader(tmp_path / "t.mcap") as reader:
        assert reader.topics()["/imu/test"].count == n
        assert reader.json_metadata("recording")["interrupted"] is True


def test_duration_bounds_a_live_take(tmp_path: Path) -> None:
    rig = make_rig(live=CounterConfig(count=0, rate_hz=100.0))
    rig.recorder.duration_s = 0.5
    report = Recorder(rig, tmp_path / "t.mcap", realtime=True).run()
    assert not report.interrupted
    assert 40 <= report.messages["/imu/test"] <= 60


def test_unwritable_output_is_a_session_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    rig = make_rig(a=CounterConfig(count=5))
    with pytest.raises(SessionFormatError):
        Recorder(rig, blocker / "t.mcap").run()
