"""The RealSense driver's live path, on a software camera that frames are pushed into.

pyrealsense2's software device stands in for a connected camera: the driver finds it (through a
context that lists it), selects its profiles by size and rate, streams it with callbacks and pairs
depth with colour frames whose timestamps differ, as a camera's free-running sensors' do. Frames
stop, or the camera is reported removed: the driver raises DeviceError for the recorder.
Skipped where pyrealsense2 is not installed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from handctl.devices.base import DeviceContext
from handctl.devices.realsense import RealSenseCamera, RealSenseConfig, import_pyrealsense2
from handctl.errors import DeviceError
from handctl.recording.clock import RecordingClock

try:
    rs = import_pyrealsense2()
except DeviceError as exc:  # pragma: no cover - depends on the environment
    pytest.skip(f"pyrealsense2 unavailable: {exc}", allow_module_level=True)

W, H, FPS = 64, 48, 30


class FakeCamera:
    """A software device with a depth sensor (1 mm units) and a colour sensor, 64x48 @ 30."""

    def __init__(self, serial: str = "839112060000") -> None:
        self.dev = rs.software_device()
        self.dev.register_info(rs.camera_info.name, "Intel RealSense D435 (software)")
        self.dev.register_info(rs.camera_info.serial_number, serial)
        self.depth_sensor = self.dev.add_sensor("Stereo Module")
        self.color_sensor = self.dev.add_sensor("RGB Camera")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
        self.depth = self._stream(self.depth_sensor, rs.stream.depth, rs.format.z16, 0, 2)
        self.color = self._stream(self.color_sensor, rs.stream.color, rs.format.rgb8, 1, 3)
        self.on_change: Any = None

    @staticmethod
    def _stream(sensor: Any, kind: Any, fmt: Any, uid: int, bpp: int) -> Any:
        intr = rs.intrinsics()
        intr.width, intr.height, intr.fx, intr.fy = W, H, 40.0, 40.0
        intr.ppx, intr.ppy, intr.model, intr.coeffs = 31.5, 23.5, rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height = kind, 0, uid, W, H
        vs.fps, vs.bpp, vs.fmt, vs.intrinsics = FPS, bpp, fmt, intr
        return sensor.add_video_stream(vs).as_video_stream_profile()

    def push(self, k: int, t_ms: float, color_offset_ms: float) -> None:
        for sensor, profile, pixels, bpp, t in (
            (self.depth_sensor, self.depth, np.full((H, W), 100 + k, np.uint16), 2, t_ms),
            (
                self.color_sensor,
                self.color,
                np.full((H, W, 3), k, np.uint8),
                3,
                t_ms + color_offset_ms,
            ),
        ):
            frame = rs.software_video_frame()
            frame.pixels, frame.bpp, frame.stride = pixels, bpp, bpp * W
            frame.timestamp, frame.domain = t, rs.timestamp_domain.hardware_clock
            frame.frame_number, frame.profile = k, profile
            sensor.on_video_frame(frame)


class FakeContext:
    """Lists the fake camera as ``rs.context().query_devices()`` lists connected ones."""

    def __init__(self, cameras: list[FakeCamera]) -> None:
        self.cameras = cameras
        self.callback: Any = None

    def query_devices(self) -> list[Any]:
        return [c.dev for c in self.cameras]

    def set_devices_changed_callback(self, callback: Any) -> None:
        self.callback = callback


@pytest.fixture
def camera(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[FakeCamera, FakeContext]]:
    cam = FakeCamera()
    ctx = FakeContext([cam])
    monkeypatch.setattr(rs, "context", lambda: ctx)
    yield cam, ctx


def _config(**changes: Any) -> RealSenseConfig:
    base: dict[str, Any] = {
        "width": W,
        "height": H,
        "fps": FPS,
        "color": True,
        "color_width": W,
        "color_height": H,
        "timeout_ms": 300,
    }
    return RealSenseConfig(**{**base, **changes})


def test_live_frames_are_paired_stamped_and_a_stall_is_a_fault(
    camera: tuple[FakeCamera, FakeContext],
) -> None:
    cam, _ = camera
    device = RealSenseCamera("camera", _config(), DeviceContext(clock=RecordingClock()))
    record = device.session_metadata()["realsense/camera"]
    assert record["serial"] == "839112060000" and record["source"] == "live"
    device.connect()
    t_push: list[int] = []

    def stream() -> None:
        for k in range(8):
            t_push.append(device.context.clock.now_ns())
            cam.push(k, 1000.0 + k * 33.3, color_offset_ms=-6.0)  # colour exposes 6 ms earlier
            time.sleep(1 / FPS)

    pusher = threading.Thread(target=stream)
    pusher.start()
    time.sleep(0.15)  # a reader held up: frames wait in the driver's queue
    t_first_read = device.context.clock.now_ns()
    batches = []
    try:
        with pytest.raises(DeviceError, match="no frame for 300 ms") as info:
            while True:
                batches.append(device.read())
        assert info.value.args[0].startswith("camera (RealSense camera)")
    finally:
        pusher.join()
        device.disconnect()
    # The last depth frame may wait for a colour frame after it, which never comes.
    assert len(batches) in (7, 8)
    for k, batch in enumerate(batches):
        depth, _, color, _ = (r.sample for r in batch)
        assert depth.stamp_ns == round((1000.0 + k * 33.3) * 1e6)
        assert color.stamp_ns == round((1000.0 + k * 33.3 - 6.0) * 1e6)
        assert (depth.depth_mm == 100 + k).all() and (color.rgb == k).all()
        # Logged when the frames arrived, not when read() was called.
        assert 0 <= batch[0].log_time_ns - t_push[k] < 100e6
    assert t_first_read - t_push[0] >= 150e6
    assert device.stats().get("overruns", 0) == 0
    assert device.clock_info()["timestamp_domain"] == "hardware_clock"


def test_unplug_is_reported_at_once(camera: tuple[FakeCamera, FakeContext]) -> None:
    cam, ctx = camera
    device = RealSenseCamera(
        "camera", _config(timeout_ms=5000), DeviceContext(clock=RecordingClock())
    )
    device.connect()
    try:
        assert ctx.callback is not None

        class Removed:
            def was_removed(self, dev: Any) -> bool:
                return True

        ctx.callback(Removed())
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match="unplugged"):
            device.read()
        assert time.monotonic() - t0 < 1.0  # not after timeout_ms
    finally:
        device.disconnect()
    # The recorder reconnects: a fresh connect streams again.
    device.connect()
    try:
        cam.push(0, 5000.0, color_offset_ms=0.0)
        batch = device.read()
        assert batch is not None and batch[0].sample.stamp_ns == 5_000_000_000
    finally:
        device.disconnect()


def test_camera_choice_and_modes_are_checked(camera: tuple[FakeCamera, FakeContext]) -> None:
    _, ctx = camera
    ctx.cameras.append(FakeCamera(serial="111"))
    context = DeviceContext(clock=RecordingClock())
    chosen = RealSenseCamera("c", _config(serial="111"), context)
    assert chosen.session_metadata()["realsense/c"]["serial"] == "111"
    with pytest.raises(DeviceError, match=r"not connected \(connected: 839112060000, 111\)"):
        RealSenseCamera("c", _config(serial="222"), context).connect()
    with pytest.raises(DeviceError, match=r"no depth mode 640x480@30 in z16.*offers: 64x48@30"):
        RealSenseCamera("c", _config(width=640, height=480), context).connect()
    with pytest.raises(DeviceError, match=r"no depth mode 64x48@60"):
        RealSenseCamera("c", _config(fps=60), context).connect()
    with pytest.raises(DeviceError, match=r"no color mode 320x48@30 in rgb8.*offers: 64x48@30"):
        RealSenseCamera("c", _config(color_width=320), context).connect()
