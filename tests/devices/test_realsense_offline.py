"""The RealSense driver's parts that need no pyrealsense2: config, import errors, pairing, units."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from handctl.devices import realsense
from handctl.devices.base import DeviceContext
from handctl.devices.realsense import (
    EXTRA_MESSAGE,
    Arrival,
    FramePairer,
    RealSenseCamera,
    RealSenseConfig,
    camera_info_from_intrinsics,
    depth_to_mm,
    import_pyrealsense2,
    list_realsense_devices,
    realsense_unavailable_reason,
)
from handctl.errors import ConfigError, DeviceError
from handctl.recording.clock import RecordingClock

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def no_pyrealsense2(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make ``import pyrealsense2`` fail as it does where the extra is not installed."""
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)


def test_modules_import_without_pyrealsense2() -> None:
    code = (
        "import sys; sys.modules['pyrealsense2'] = None\n"
        "import handctl.devices.realsense, handctl.devices.realsense_bag\n"
        "from handctl.devices.registry import _REGISTRY\n"
        "assert _REGISTRY['realsense'].__name__ == 'RealSenseCamera'\n"
        "assert sys.modules['pyrealsense2'] is None\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr


def test_missing_extra_gives_one_line(no_pyrealsense2: None) -> None:
    with pytest.raises(DeviceError) as info:
        import_pyrealsense2()
    assert str(info.value) == EXTRA_MESSAGE
    assert list_realsense_devices() == []
    assert realsense_unavailable_reason() == EXTRA_MESSAGE
    camera = RealSenseCamera(
        "camera", RealSenseConfig(), DeviceContext(clock=RecordingClock(), realtime=False)
    )
    with pytest.raises(DeviceError, match=r"pip install 'handctl\[realsense\]'"):
        camera.connect()
    assert not camera.is_connected
    with pytest.raises(DeviceError, match="needs pyrealsense2"):
        camera.session_metadata()


def test_missing_extra_with_a_bag_writer(no_pyrealsense2: None, tmp_path: Path) -> None:
    from handctl.devices.realsense_bag import RealSenseBagWriter
    from handctl.session.samples import CameraInfoSample

    info = CameraInfoSample(0, "c", 4, 3, np.eye(3), np.zeros(5))
    with pytest.raises(DeviceError, match="needs pyrealsense2"):
        RealSenseBagWriter(tmp_path / "x.db3", info).open()


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"align": "depth_to_color"}, "needs color = true"),
        ({"align": "color_to_depth"}, "align must be"),
        ({"width": 0}, "width must be"),
        ({"color_height": 10_000}, "color_height must be"),
        ({"fps": 0}, "fps must be"),
        ({"timeout_ms": 0}, "timeout_ms must be"),
    ],
)
def test_config_is_checked(changes: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        RealSenseConfig(**changes)  # type: ignore[arg-type]


def test_topics_follow_the_simulated_camera() -> None:
    from handctl.session.samples import CameraInfoSample, ColorImage, DepthImage
    from handctl.sim.devices import SimDepthCameraConfig

    sim = SimDepthCameraConfig()
    ctx = DeviceContext(clock=RecordingClock(), realtime=False)
    depth_only = RealSenseCamera("c", RealSenseConfig(), ctx).topics()
    assert depth_only == {sim.depth_topic: DepthImage, sim.depth_info_topic: CameraInfoSample}
    both = RealSenseCamera("c", RealSenseConfig(color=True), ctx).topics()
    assert both[sim.color_topic] is ColorImage
    assert both[sim.color_info_topic] is CameraInfoSample
    assert RealSenseConfig().frame_id == sim.frame_id
    assert not RealSenseCamera("c", RealSenseConfig(), ctx).ends_by_itself
    assert RealSenseCamera("c", RealSenseConfig(playback="x.bag"), ctx).ends_by_itself


# -- depth units ---------------------------------------------------------------------------------


def test_millimetre_scale_passes_depth_through_bit_for_bit() -> None:
    raw = np.arange(65536, dtype=np.uint16).reshape(256, 256)
    # librealsense reports 0.001 as a float32.
    out = depth_to_mm(raw, float(np.float32(0.001)))
    assert out.dtype == np.uint16
    assert np.array_equal(out, raw)
    out[0, 0] = 7
    assert raw[0, 0] == 0  # a copy, not a view of the camera's buffer


def test_finer_scale_is_applied_and_rounded() -> None:
    raw = np.array([[0, 10, 16, 12346, 65534]], dtype=np.uint16)
    out = depth_to_mm(raw, float(np.float32(0.0001)))  # a D435 set to 0.1 mm units
    assert out.tolist() == [[0, 1, 2, 1235, 6553]]
    coarse = depth_to_mm(np.array([[0, 3, 40000]], dtype=np.uint16), 0.002)
    assert coarse.tolist() == [[0, 6, 65535]]  # saturates instead of wrapping
    with pytest.raises(DeviceError, match="depth scale"):
        depth_to_mm(raw, 0.0)


# -- intrinsics ----------------------------------------------------------------------------------


def _intrinsics(model: str, coeffs: list[float]) -> SimpleNamespace:
    return SimpleNamespace(
        width=848,
        height=480,
        fx=421.5,
        fy=420.25,
        ppx=424.1,
        ppy=238.7,
        model=SimpleNamespace(name=model),
        coeffs=coeffs,
    )


def test_intrinsics_become_camera_info() -> None:
    coeffs = [0.1, -0.2, 0.003, 0.004, 0.05]
    info = camera_info_from_intrinsics(_intrinsics("brown_conrady", coeffs), 123, "cam")
    assert (info.stamp_ns, info.frame_id, info.width, info.height) == (123, "cam", 848, 480)
    assert np.array_equal(info.K, [[421.5, 0, 424.1], [0, 420.25, 238.7], [0, 0, 1]])
    assert info.distortion_model == "plumb_bob"
    assert info.D.tolist() == coeffs  # librealsense's order is k1, k2, p1, p2, k3
    fisheye = camera_info_from_intrinsics(_intrinsics("kannala_brandt4", [1, 2, 3, 4, 0]), 0, "c")
    assert fisheye.distortion_model == "equidistant" and fisheye.D.tolist() == [1, 2, 3, 4]


# -- pairing depth with colour -------------------------------------------------------------------


def _a(kind: str, t_ms: float) -> Arrival:
    return Arrival(kind, t_ms, int(t_ms * 1e6) + 1000, f"{kind}@{t_ms}")


def _names(pairs: list[tuple[Arrival, Arrival | None]]) -> list[tuple[str, str | None]]:
    return [(d.frame, None if c is None else c.frame) for d, c in pairs]


def test_pairer_pairs_equal_and_nearby_stamps() -> None:
    pairer = FramePairer(tolerance_ms=16.0)
    assert pairer.push(_a("depth", 0.0)) == []  # waits for its colour
    assert _names(pairer.push(_a("color", 0.0))) == [("depth@0.0", "color@0.0")]
    # Colour first, 9 ms before depth (free-running sensors): still pairs with the nearest.
    assert pairer.push(_a("color", 24.0)) == []
    assert pairer.push(_a("color", 57.0)) == []
    assert _names(pairer.push(_a("depth", 33.0))) == [("depth@33.0", "color@24.0")]
    # Depth 66 waits: a colour frame after it could be nearer than 57. Colour 90 is not.
    assert pairer.push(_a("depth", 66.0)) == []
    assert _names(pairer.push(_a("color", 90.0))) == [("depth@66.0", "color@57.0")]


def test_pairer_gives_up_on_a_missing_colour_frame() -> None:
    pairer = FramePairer(tolerance_ms=16.0)
    pairer.push(_a("depth", 0.0))
    pairer.push(_a("color", 0.0))
    # Colour frame 33 was lost: after two newer depth frames, depth 33 goes out alone.
    assert pairer.push(_a("depth", 33.0)) == []
    assert pairer.push(_a("depth", 66.0)) == []
    assert _names(pairer.push(_a("depth", 100.0))) == [("depth@33.0", None)]
    assert _names(pairer.push(_a("color", 66.5))) == [("depth@66.0", "color@66.5")]
    assert _names(pairer.flush()) == [("depth@100.0", None)]
    assert pairer.flush() == []


def test_pairer_uses_a_colour_frame_once_and_respects_the_tolerance() -> None:
    pairer = FramePairer(tolerance_ms=5.0)
    pairer.push(_a("depth", 0.0))
    assert _names(pairer.push(_a("color", 20.0))) == [("depth@0.0", None)]  # 20 ms > 5 ms
    # Colour 20 is at or after depth 19, so depth 19 is decided at once, and takes it.
    assert _names(pairer.push(_a("depth", 19.0))) == [("depth@19.0", "color@20.0")]
    assert pairer.push(_a("depth", 21.0)) == []
    assert _names(pairer.flush()) == [("depth@21.0", None)]  # colour 20 is used up


def test_unavailable_reason_is_none_or_a_line() -> None:
    reason = realsense_unavailable_reason()
    assert reason is None or ("\n" not in reason and reason)
    assert realsense.EXTRA_MESSAGE.endswith("pip install 'handctl[realsense]'")
