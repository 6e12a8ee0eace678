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
    # Reconnected after the first two back-off waits (0.05 + 0.1 s); the counter then goes on
    # from where it stopped, so its stream has no hole beyond one sample period.
    assert faults[0]["back_at_s"] - faults[0]["at_s"] >= 0.14
    assert faults[0]["gap_s"] == pytest.approx(0.01, abs=1e-3)
    assert faults[0]["readings_before"] == 20
    assert faults[0]["last_reading_s"] == pytest.approx(0.19, abs=1e-3)
    assert faults[0]["next_reading_s"] == pytest.approx(0.20, abs=1e-3)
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


@dataclasses.dataclass
class ClockedConfig(CounterConfig):
    kind: str = "test_clocked"
    drift_ppm: float = doc_field(1000.0, "how fast the device clock runs, ppm")


@register_device("test_clocked")
class ClockedDevice(CounterDevice):
    """A live device with its own clock (started 100 s before the take, running fast) and
    driver counters."""

    config_class = ClockedConfig

    def _read(self) -> Sequence[Reading] | None:
        batch = super()._read()
        if not batch:
            return batch
        (reading,) = batch
        t = reading.log_time_ns - self.context.clock.start_ns
        stamp = 100 * 10**9 + round(t * (1 + self.config.drift_ppm * 1e-6))
        sample = dataclasses.replace(reading.sample, stamp_ns=stamp)
        return [Reading(reading.topic, sample, self.context.clock.now_ns())]

    def stats(self) -> dict[str, int]:
        return {"samples": self.i, "resyncs": 3}

    def clock_info(self) -> dict[str, object]:
        return {"source": "device"}


def test_a_live_rig_is_recorded_in_real_time_with_its_simulated_devices(tmp_path: Path) -> None:
    # realtime=False asked, but a live device is in the rig: the finite device is paced too.
    rig = make_rig(
        live=CounterConfig(count=0, rate_hz=100.0, topic="/imu/live"),
        sim=CounterConfig(count=30, rate_hz=100.0, topic="/imu/sim"),
    )
    rig.recorder.duration_s = 0.6
    t0 = time.monotonic()
    report = Recorder(rig, tmp_path / "t.mcap", realtime=False).run()
    assert report.realtime
    assert time.monotonic() - t0 >= 0.55
    assert report.messages["/imu/sim"] == 30
    assert 45 <= report.messages["/imu/live"] <= 70
    with SessionReader(tmp_path / "t.mcap") as reader:
        assert reader.json_metadata("session")["realtime"] is True
        assert reader.json_metadata("recording")["realtime"] is True


def test_a_finite_rig_runs_as_fast_as_it_goes() -> None:
    rig = make_rig(a=CounterConfig(count=200, rate_hz=100.0))
    t0 = time.monotonic()
    report = Recorder(rig, None).run()
    assert not report.realtime and time.monotonic() - t0 < 1.0  # 2 s of data
    assert report.messages["/imu/test"] == 200


def test_duration_zero_records_a_live_rig_until_stopped(tmp_path: Path) -> None:
    rig = make_rig(live=CounterConfig(count=0, rate_hz=100.0))
    recorder = Recorder(rig, tmp_path / "t.mcap")
    timer = threading.Timer(1.2, recorder.stop)
    timer.start()
    report = recorder.run()
    assert report.interrupted and report.duration_s > 1.0
    assert 100 <= report.messages["/imu/test"] <= 140


def test_driver_counters_and_clock_estimate_go_into_the_metadata(tmp_path: Path) -> None:
    rig = make_rig(dev=ClockedConfig(count=0, rate_hz=200.0, topic="/imu/dev"))
    rig.recorder.duration_s = 3.2
    recorder = Recorder(rig, tmp_path / "t.mcap")
    seen: list[object] = []
    timer = threading.Timer(2.0, lambda: seen.append(recorder.clock_estimates()["dev"]))
    timer.start()
    report = recorder.run()
    timer.join()
    live = seen[0]
    assert live is not None and live.samples > 300  # type: ignore[attr-defined]
    dev = report.devices["dev"]
    assert dev["stats"] == {"samples": report.messages["/imu/dev"], "resyncs": 3}
    clock = dev["clock"]
    assert clock["topic"] == "/imu/dev" and clock["source"] == "device"
    assert clock["samples"] == report.messages["/imu/dev"] and clock["segments"] == 1
    # A fast clock (1 ms/s) against the scheduling jitter of a loaded host over 3 s.
    assert clock["drift_ppm"] == pytest.approx(1000.0, abs=100.0)
    # The device clock is 100 s ahead of the take's start.
    with SessionReader(tmp_path / "t.mcap") as reader:
        start = reader.json_metadata("session")["started_at_ns"]
        written = reader.json_metadata("recording")["devices"]["dev"]["clock"]
    assert written == clock
    # Host times count from the take's start in the metadata.
    assert abs(clock["offset_ns"] - (-100 * 10**9)) < 5_000_000
    assert abs(live.offset_ns - (start - 100 * 10**9)) < 5_000_000  # type: ignore[attr-defined]
    assert clock["ref_device_ns"] == pytest.approx(100 * 10**9, abs=0.1 * 10**9)


def test_a_fault_before_any_reading_has_its_gap_from_the_fault(tmp_path: Path) -> None:
    rig = make_rig(late=CounterConfig(count=20, fail_at=0, fail_connects=1, topic="/imu/late"))
    report = Recorder(rig, tmp_path / "t.mcap").run()
    (fault,) = report.devices["late"]["faults"]
    assert fault["last_reading_s"] is None and fault["readings_before"] == 0
    assert fault["next_reading_s"] is not None and fault["gap_s"] is not None
    assert fault["back_at_s"] >= fault["at_s"]
