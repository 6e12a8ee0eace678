"""The RealSense driver against recordings written by pyrealsense2's software device.

No camera is needed: :mod:`handctl.devices.realsense_bag` writes a recording from known arrays
with librealsense's own recorder, and the driver plays it back through the same code that runs a
live camera. Skipped where pyrealsense2 is not installed.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from handctl.devices.base import DeviceContext, Reading
from handctl.devices.realsense import (
    RealSenseCamera,
    RealSenseConfig,
    import_pyrealsense2,
    list_realsense_devices,
    realsense_unavailable_reason,
)
from handctl.devices.realsense_bag import (
    RealSenseBagWriter,
    bag_from_session,
    native_recording_suffix,
    write_bag,
)
from handctl.errors import DeviceError, ShapeError
from handctl.recording.clock import RecordingClock
from handctl.session.samples import CameraInfoSample, ColorImage, DepthImage

try:
    import_pyrealsense2()
except DeviceError as exc:  # pragma: no cover - depends on the environment
    pytest.skip(f"pyrealsense2 unavailable: {exc}", allow_module_level=True)


W, H, N = 64, 48, 20
#: A D435 set to 0.1 mm depth units: the driver must apply it, not assume 1 mm.
SCALE_M = 0.0001
K_DEPTH = np.array([[40.0, 0.0, 31.5], [0.0, 41.0, 23.5], [0.0, 0.0, 1.0]])
D_DEPTH = np.array([0.1, -0.05, 0.001, 0.002, 0.01])
K_COLOR = np.array([[45.0, 0.0, 32.0], [0.0, 45.0, 24.0], [0.0, 0.0, 1.0]])


def _ramp(k: int) -> np.ndarray:
    """Depth frame k, mm: a ramp over the image, shifted per frame, holes on the border."""
    v, u = np.mgrid[0:H, 0:W]
    depth = (300 + 7 * u + 13 * v + 11 * k).astype(np.uint16)
    depth[0, :] = 0
    return depth


DEPTH = np.stack([_ramp(k) for k in range(N)])
RGB = np.zeros((N, H, W, 3), np.uint8)
RGB[..., 0] = np.arange(N, dtype=np.uint8)[:, None, None]
RGB[..., 1] = np.arange(W, dtype=np.uint8)[None, None, :]
# Device clock: ~5 s after its epoch, 30 fps with jitter, odd nanoseconds.
STAMPS = 5_000_000_007 + np.cumsum(np.r_[0, 33_333_333 + np.arange(1, N) * 1_001]).astype(np.int64)
DEPTH_INFO = CameraInfoSample(0, "cam", W, H, K_DEPTH, D_DEPTH)
COLOR_INFO = CameraInfoSample(0, "cam", W, H, K_COLOR, np.zeros(5))


def _context(realtime: bool = False) -> DeviceContext:
    return DeviceContext(clock=RecordingClock(), realtime=realtime)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Depth and colour, 20 frames of 64x48, depth scale 0.1 mm."""
    path = tmp_path_factory.mktemp("rs") / f"take{native_recording_suffix()}"
    summary = write_bag(
        path,
        DEPTH,
        STAMPS,
        DEPTH_INFO,
        rgb=RGB,
        color_info=COLOR_INFO,
        depth_scale_m=SCALE_M,
        serial="123456789012",
        firmware="5.16.0.1",
    )
    assert (summary.frames, summary.color_frames) == (N, N)
    assert (summary.first_stamp_ns, summary.last_stamp_ns) == (STAMPS[0], STAMPS[-1])
    return path


def _play(camera: RealSenseCamera) -> list[list[Reading]]:
    camera.connect()
    try:
        batches = []
        while (batch := camera.read()) is not None:
            batches.append(list(batch))
        assert camera.read() is None  # stays ended
        return batches
    finally:
        camera.disconnect()


def test_playback_gives_back_what_was_written(recording: Path) -> None:
    cfg = RealSenseConfig(playback=str(recording), color=True)
    camera = RealSenseCamera("camera", cfg, _context())
    batches = _play(camera)
    assert len(batches) == N
    for k, batch in enumerate(batches):
        topics = [r.topic for r in batch]
        assert topics == [
            cfg.depth_topic,
            cfg.depth_info_topic,
            cfg.color_topic,
            cfg.color_info_topic,
        ]
        depth, depth_info, color, color_info = (r.sample for r in batch)
        assert isinstance(depth, DepthImage) and isinstance(color, ColorImage)
        assert np.array_equal(depth.depth_mm, DEPTH[k])  # exact mm through a 0.1 mm scale
        assert np.array_equal(color.rgb, RGB[k])
        assert depth.stamp_ns == depth_info.stamp_ns == color.stamp_ns == STAMPS[k]
        assert color_info.stamp_ns == STAMPS[k]
        assert depth.frame_id == cfg.frame_id
        assert len({r.log_time_ns for r in batch}) == 1
    info = batches[0][1].sample
    assert isinstance(info, CameraInfoSample)
    assert (info.width, info.height, info.distortion_model) == (W, H, "plumb_bob")
    np.testing.assert_allclose(info.K, K_DEPTH, rtol=1e-6)
    np.testing.assert_allclose(info.D, D_DEPTH, rtol=1e-6)  # stored as float32
    np.testing.assert_allclose(batches[0][3].sample.K, K_COLOR, rtol=1e-6)
    stamps = [b[0].sample.stamp_ns for b in batches]
    assert stamps == STAMPS.tolist()
    log_times = [b[0].log_time_ns for b in batches]
    assert log_times == sorted(log_times)
    assert camera.stats() == {"color_frames": N, "depth_frames": N, "samples": N}
    clock = camera.clock_info()
    assert clock["timestamp_domain"] == "hardware_clock" and clock["source"] == "device"


def test_metadata_describes_the_camera(recording: Path) -> None:
    camera = RealSenseCamera(
        "camera", RealSenseConfig(playback=str(recording), color=True), _context()
    )
    before = camera.session_metadata()["realsense/camera"]  # read without streaming
    camera.connect()
    after = camera.session_metadata()["realsense/camera"]
    camera.disconnect()
    assert before == after
    assert after["serial"] == "123456789012" and after["firmware"] == "5.16.0.1"
    assert after["depth_scale_m"] == pytest.approx(SCALE_M, rel=1e-6)
    streams = {s["stream"]: s for s in after["streams"]}
    assert (streams["depth"]["format"], streams["depth"]["width"], streams["depth"]["fps"]) == (
        "z16",
        W,
        30,
    )
    assert streams["color"]["format"] == "rgb8"
    assert streams["depth"]["intrinsics"]["fx"] == pytest.approx(40.0)


def test_depth_only_compressed_recording(tmp_path: Path) -> None:
    path = tmp_path / f"depth{native_recording_suffix()}"
    write_bag(path, DEPTH[:5], STAMPS[:5], DEPTH_INFO, compress=True)  # 1 mm units
    batches = _play(RealSenseCamera("c", RealSenseConfig(playback=str(path)), _context()))
    assert [len(b) for b in batches] == [2] * 5
    for k, batch in enumerate(batches):
        assert np.array_equal(batch[0].sample.depth_mm, DEPTH[k])
    with pytest.raises(DeviceError, match="no rgb8/bgr8 colour stream"):
        RealSenseCamera("c", RealSenseConfig(playback=str(path), color=True), _context()).connect()


def test_depth_aligned_to_colour_moves_by_the_baseline(tmp_path: Path) -> None:
    # A box at 0.4 m before a wall at 0.5 m, seen by a colour camera (fx 45) whose centre is
    # 5 cm to the left of the depth camera's (t_color_depth = +5 cm along x).
    depth = np.full((3, H, W), 500, np.uint16)
    depth[:, 10:38, 10:50] = 400
    info = CameraInfoSample(
        0, "c", W, H, np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]]), np.zeros(5)
    )
    color_info = CameraInfoSample(0, "c", W, H, K_COLOR, np.zeros(5))
    path = tmp_path / f"align{native_recording_suffix()}"
    write_bag(
        path,
        depth,
        STAMPS[:3],
        info,
        rgb=RGB[:3],
        color_info=color_info,
        t_color_depth=np.array([0.05, 0.0, 0.0]),
    )
    cfg = RealSenseConfig(playback=str(path), color=True, align="depth_to_color")
    batches = _play(RealSenseCamera("c", cfg, _context()))
    assert len(batches) == 3
    aligned, aligned_info = batches[0][0].sample, batches[0][1].sample
    np.testing.assert_allclose(aligned_info.K, K_COLOR, rtol=1e-6)  # depth in the colour camera
    row = aligned.depth_mm[24]
    # The box's outer pixel edges u = 9.5 and 49.5 (fx 40, cx 31.5) are x = -0.22 and +0.18 m
    # at z = 0.4 m; in the colour camera x + 0.05 m projects to 32 + 45 x / 0.4 = 12.9 and 57.9.
    box = np.flatnonzero(row == 400)
    assert abs(box[0] - 13) <= 1 and abs(box[-1] - 58) <= 1
    assert (row[box[0] : box[-1] + 1] == 400).all()
    wall = np.flatnonzero(row == 500)
    assert wall[0] > 0 and (row[: wall[0]] == 0).all()  # a stereo shadow on the left border
    assert set(np.unique(aligned.depth_mm)) <= {0, 400, 500}


def test_realtime_playback_is_paced_by_the_timestamps(recording: Path) -> None:
    cfg = RealSenseConfig(playback=str(recording), color=True, realtime=True)
    t0 = time.monotonic()
    batches = _play(RealSenseCamera("c", cfg, _context()))
    wall = time.monotonic() - t0
    span_s = (STAMPS[-1] - STAMPS[0]) * 1e-9
    assert len(batches) == N
    assert wall >= span_s * 0.95
    log = np.array([b[0].log_time_ns for b in batches])
    # Never handed over early; late only by sleep overshoot (this machine may be busy).
    lag = (log - log[0]) - (STAMPS - STAMPS[0])
    assert lag.min() > -1e6
    assert np.median(lag) < 10e6 and lag.max() < 200e6


def test_missing_garbage_and_absent_camera_give_one_line(tmp_path: Path) -> None:
    missing = tmp_path / "nope.db3"
    with pytest.raises(DeviceError) as info:
        RealSenseCamera("cam", RealSenseConfig(playback=str(missing)), _context()).connect()
    assert str(missing) in str(info.value) and "does not exist" in str(info.value)
    assert "\n" not in str(info.value)
    garbage = tmp_path / f"garbage{native_recording_suffix()}"
    garbage.write_bytes(b"not a recording\n" * 10)
    with pytest.raises(DeviceError, match="cannot play the file") as info:
        RealSenseCamera("cam", RealSenseConfig(playback=str(garbage)), _context()).connect()
    assert "\n" not in str(info.value)
    with pytest.raises(DeviceError, match=r"nope\.db3"):
        RealSenseCamera(
            "cam", RealSenseConfig(playback=str(missing)), _context()
        ).session_metadata()
    if list_realsense_devices():
        pytest.skip("a RealSense camera is connected; the no-camera checks do not apply")
    assert "no RealSense camera" in (realsense_unavailable_reason() or "")
    for serial in ("", "123"):
        camera = RealSenseCamera("cam", RealSenseConfig(serial=serial), _context())
        with pytest.raises(DeviceError, match="no RealSense camera connected") as info:
            camera.connect()
        assert info.value.args[0].startswith("cam (RealSense camera")
        record = camera.session_metadata()["realsense/cam"]
        assert "no RealSense camera connected" in record["unavailable"]


def test_writer_refuses_bad_input(tmp_path: Path) -> None:
    suffix = native_recording_suffix()
    other = ".bag" if suffix == ".db3" else ".db3"
    with pytest.raises(DeviceError, match=f"name the file \\*{suffix}"):
        RealSenseBagWriter(tmp_path / f"x{other}", DEPTH_INFO).open()
    path = tmp_path / f"x{suffix}"
    with RealSenseBagWriter(path, DEPTH_INFO, depth_scale_m=SCALE_M) as writer:
        writer.write(10, DEPTH[0])
        with pytest.raises(ValueError, match="stamps must increase"):
            writer.write(10, DEPTH[1])
        with pytest.raises(ValueError, match="does not fit 16 bits"):
            writer.write(20, np.full((H, W), 7000, np.uint16))  # 70000 units of 0.1 mm
        with pytest.raises(ShapeError, match="uint16 of shape"):
            writer.write(30, DEPTH[0].astype(np.float32))
        with pytest.raises(ValueError, match="rgb is required"):
            writer.write(40, DEPTH[0], RGB[0])
    assert writer.summary().frames == 1
    with pytest.raises(DeviceError, match="exists"):
        RealSenseBagWriter(path, DEPTH_INFO).open()


def test_recorder_writes_the_played_camera_into_a_session(recording: Path, tmp_path: Path) -> None:
    from handctl.config.rig import RecorderConfig, RigConfig
    from handctl.recording.recorder import Recorder
    from handctl.session.reader import SessionReader

    cfg = RealSenseConfig(playback=str(recording), color=True)
    rig = RigConfig(
        name="realsense-playback",
        recorder=RecorderConfig(duration_s=0.0),
        devices={"camera": cfg},
    )
    out = tmp_path / "take.mcap"
    report = Recorder(rig, out).run()
    assert report.messages == {
        cfg.depth_topic: N,
        cfg.depth_info_topic: N,
        cfg.color_topic: N,
        cfg.color_info_topic: N,
    }
    with SessionReader(out) as reader:
        depth = [s.value for s in reader.samples([cfg.depth_topic])]
        color = [s.value for s in reader.samples([cfg.color_topic])]
        infos = [s.value for s in reader.samples([cfg.depth_info_topic])]
        meta = reader.json_metadata("realsense/camera")
        recording_meta = reader.json_metadata("recording")
    assert [d.stamp_ns for d in depth] == STAMPS.tolist()
    assert all(np.array_equal(d.depth_mm, DEPTH[k]) for k, d in enumerate(depth))
    assert all(np.array_equal(c.rgb, RGB[k]) for k, c in enumerate(color))
    np.testing.assert_allclose(infos[0].K, K_DEPTH, rtol=1e-6)
    assert meta["serial"] == "123456789012"
    assert recording_meta["devices"]["camera"]["faults"] == []

    # And back: the session's camera as a recording plays the same frames.
    again = tmp_path / f"again{native_recording_suffix()}"
    summary = bag_from_session(out, again, max_frames=12)
    assert (summary.frames, summary.color_frames) == (12, 12)
    replay = _play(
        RealSenseCamera("c", RealSenseConfig(playback=str(again), color=True), _context())
    )
    assert [b[0].sample.stamp_ns for b in replay] == STAMPS[:12].tolist()
    assert all(np.array_equal(b[0].sample.depth_mm, DEPTH[k]) for k, b in enumerate(replay))
    assert all(np.array_equal(b[2].sample.rgb, RGB[k]) for k, b in enumerate(replay))
