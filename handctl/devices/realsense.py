"""Intel RealSense depth cameras (the ``realsense`` extra): live, or played back from a recording.

The driver streams the depth sensor (``z16``) and, when asked, the colour sensor (``rgb8``)
through librealsense's sensor API, pairs each depth frame with the colour frame nearest in
device time, optionally aligns depth to colour (``rs.align``), converts depth to millimetres with
the camera's real depth scale and hands the recorder one frameset per :meth:`read`: depth and
its ``CameraInfo`` (and colour and its ``CameraInfo``), on the topics of the simulated camera.

The same code runs a live camera and a recorded file (``.bag``, or ``.db3`` from librealsense
2.59 on), so the tests that play a file written by :mod:`handctl.devices.realsense_bag` exercise
what a live camera runs. The sensor API is used rather than ``rs.pipeline`` because a played-back
pipeline starts in real-time mode (a short file can be over before it is switched) and because
its frame aggregator repeats frames instead of pairing them; here playback is always
frame-by-frame (nothing dropped) and, when the take is real time, paced by the frames' own
timestamps.

Header stamps are the device timestamps (librealsense ms converted to ns). By default the raw
hardware clock is kept (``global_time = false``) so that the recorder can estimate the offset to
the host clock; the timestamp domain actually seen is reported in :meth:`clock_info`.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import importlib
import queue
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Any, Literal

import numpy as np

from handctl.config.fields import doc_field
from handctl.devices.base import Device, DeviceConfig, Reading
from handctl.devices.registry import register_device
from handctl.errors import ConfigError, DeviceError

__all__ = [
    "EXTRA_MESSAGE",
    "RealSenseCamera",
    "RealSenseConfig",
    "camera_info_from_intrinsics",
    "depth_to_mm",
    "import_pyrealsense2",
    "list_realsense_devices",
    "realsense_unavailable_reason",
]

#: What a user without the extra is told.
EXTRA_MESSAGE = "RealSense support needs pyrealsense2: pip install 'handctl[realsense]'"

#: Frames buffered between librealsense's callback threads and :meth:`RealSenseCamera.read`:
#: 200 ms of depth and colour at 30 fps, for a reader held up by other threads. Not more: each
#: held frame pins one buffer of its sensor's frame pool (16 by default).
_QUEUE_FRAMES = 12

#: After playback reports "stopped", how long to wait for a frame still on its way, s.
_END_GRACE_S = 0.1


# -- importing the optional dependency --------------------------------------------------------


def _preload_libusb() -> bool:
    """Load a ``libusb-1.0`` globally so that pyrealsense2's extension finds it.

    The system library first; the copy shipped by ``libusb_package`` when there is none (wheels
    of pyrealsense2 link against ``libusb-1.0.so.0`` without bundling it).
    """
    import ctypes

    for name in ("libusb-1.0.so.0", "libusb-1.0.so", "libusb-1.0.dylib", "libusb-1.0.dll"):
        try:
            ctypes.CDLL(name, mode=ctypes.RTLD_GLOBAL)
            return True
        except OSError:
            continue
    try:
        import libusb_package  # type: ignore[import-untyped]
    except ImportError:
        return False
    path = libusb_package.get_library_path()
    if path is None:
        return False
    try:
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except OSError:
        return False
    return True


def import_pyrealsense2() -> ModuleType:
    """The ``pyrealsense2`` module, with ``libusb-1.0`` loaded first when it needs one.

    Raises
    ------
    DeviceError
        pyrealsense2 is not installed (:data:`EXTRA_MESSAGE`), or it cannot load libusb.
    """
    module = sys.modules.get("pyrealsense2")
    if module is not None:
        return module
    try:
        return importlib.import_module("pyrealsense2")
    except ModuleNotFoundError as exc:
        if exc.name in (None, "pyrealsense2"):
            raise DeviceError(EXTRA_MESSAGE) from None
        first_error: ImportError = exc
    except ImportError as exc:
        first_error = exc
    # The extension failed to load (typically no libusb-1.0 on the system): preload one, retry.
    if _preload_libusb():
        try:
            return importlib.import_module("pyrealsense2")
        except ImportError as exc:
            first_error = exc
    raise DeviceError(
        f"pyrealsense2 is installed but cannot load ({first_error}); install libusb-1.0 "
        "(e.g. pip install libusb-package) or reinstall 'handctl[realsense]'"
    ) from None


_last_listing_note: str | None = None


def realsense_unavailable_reason() -> str | None:
    """Why :func:`list_realsense_devices` found nothing (None when it found cameras).

    The import failure when pyrealsense2 is missing, else the note of the last listing.
    """
    try:
        import_pyrealsense2()
    except DeviceError as exc:
        return str(exc)
    return _last_listing_note


def list_realsense_devices() -> list[dict[str, str]]:
    """RealSense cameras connected now: name, serial, firmware, USB type, product line, port.

    Returns ``[]`` when pyrealsense2 is missing or no camera is connected;
    :func:`realsense_unavailable_reason` then says which.
    """
    global _last_listing_note
    try:
        rs = import_pyrealsense2()
    except DeviceError as exc:
        _last_listing_note = str(exc)
        return []
    try:
        devices = list(rs.context().query_devices())
    except RuntimeError as exc:
        _last_listing_note = f"librealsense could not list cameras: {exc}"
        return []
    out = [_device_info(rs, dev) for dev in devices]
    _last_listing_note = (
        None
        if out
        else "no RealSense camera found (check the USB 3 cable and the udev rules, "
        "see docs/realsense.md)"
    )
    return out


def _device_info(rs: ModuleType, dev: Any) -> dict[str, str]:
    fields = {
        "name": rs.camera_info.name,
        "serial": rs.camera_info.serial_number,
        "firmware": rs.camera_info.firmware_version,
        "usb_type": rs.camera_info.usb_type_descriptor,
        "product_line": rs.camera_info.product_line,
        "port": rs.camera_info.physical_port,
    }
    info: dict[str, str] = {}
    for key, field in fields.items():
        try:
            info[key] = str(dev.get_info(field)) if dev.supports(field) else ""
        except RuntimeError:
            info[key] = ""
    return info


# -- conversions -------------------------------------------------------------------------------


def depth_to_mm(raw: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """Depth in the camera's units to millimetres.

    Parameters
    ----------
    raw : np.ndarray, shape (H, W), uint16
        Depth as the camera sends it, in units of ``depth_scale_m``; 0 = no measurement.
    depth_scale_m : float
        Metres per unit (a D435 reports 0.001, settable down to 0.0001).

    Returns
    -------
    np.ndarray, shape (H, W), uint16
        Depth in millimetres, rounded to the nearest mm, saturating at 65535.
    """
    if not depth_scale_m > 0:
        raise DeviceError(f"depth scale must be > 0 m per unit, got {depth_scale_m}")
    factor = depth_scale_m * 1000.0
    # librealsense stores the scale as float32 (0.001 reads 0.0010000000474974513): treat
    # that as exactly 1 mm per unit, so depth passes through bit for bit.
    if abs(factor - 1.0) < 1e-6:
        return np.array(raw, dtype=np.uint16, copy=True)
    mm = np.rint(np.asarray(raw, dtype=np.float64) * factor)
    np.clip(mm, 0.0, 65535.0, out=mm)
    return mm.astype(np.uint16)


def ms_to_ns(t_ms: float) -> int:
    """A librealsense timestamp (ms, double) in integer nanoseconds."""
    return round(t_ms * 1e6)


#: librealsense distortion model name -> ROS ``distortion_model`` (what realsense-ros writes).
_ROS_DISTORTION = {
    "none": "plumb_bob",
    "brown_conrady": "plumb_bob",
    "modified_brown_conrady": "plumb_bob",
    "inverse_brown_conrady": "plumb_bob",
    "kannala_brandt4": "equidistant",
}


def _model_name(model: Any) -> str:
    return str(getattr(model, "name", str(model).rsplit(".", 1)[-1]))


def camera_info_from_intrinsics(intr: Any, stamp_ns: int, frame_id: str) -> Any:
    """A :class:`~handctl.session.samples.CameraInfoSample` from an ``rs.intrinsics``.

    ``K = [[fx, 0, ppx], [0, fy, ppy], [0, 0, 1]]``; the Brown-Conrady family maps to ROS
    ``plumb_bob`` with ``D = (k1, k2, p1, p2, k3)`` (librealsense's coefficient order),
    Kannala-Brandt to ``equidistant`` with its four coefficients.
    """
    from handctl.session.samples import CameraInfoSample

    model = _model_name(intr.model)
    coeffs = np.asarray(list(intr.coeffs), dtype=np.float64)
    ros_model = _ROS_DISTORTION.get(model, model)
    if ros_model == "equidistant":
        coeffs = coeffs[:4]
    k = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])
    return CameraInfoSample(
        stamp_ns, frame_id, int(intr.width), int(intr.height), k, coeffs, ros_model
    )


def _intrinsics_dict(intr: Any) -> dict[str, Any]:
    return {
        "width": int(intr.width),
        "height": int(intr.height),
        "fx": float(intr.fx),
        "fy": float(intr.fy),
        "ppx": float(intr.ppx),
        "ppy": float(intr.ppy),
        "model": _model_name(intr.model),
        "coeffs": [float(c) for c in intr.coeffs],
    }


# -- configuration -----------------------------------------------------------------------------


@dataclasses.dataclass
class RealSenseConfig(DeviceConfig):
    """An Intel RealSense depth camera (D400 series), live or played back from a recording."""

    kind: str = doc_field("realsense", "device kind (a key of the device registry)")
    serial: str = doc_field("", "serial number of the camera to open; empty: the first found")
    playback: str = doc_field(
        "", "recorded file (.bag, or .db3 from librealsense 2.59) to play instead; empty: live"
    )
    realtime: bool = doc_field(
        False,
        "pace playback by the frames' timestamps (a real-time take always paces); "
        "false plays as fast as the take is written",
    )
    width: int = doc_field(640, "depth width in px (live; playback uses the file's)")
    height: int = doc_field(480, "depth height in px (live; playback uses the file's)")
    fps: int = doc_field(30, "frame rate in Hz (live; playback uses the file's)")
    color: bool = doc_field(False, "also stream colour (rgb8) and its camera_info")
    color_width: int = doc_field(640, "colour width in px (live)")
    color_height: int = doc_field(480, "colour height in px (live)")
    align: Literal["none", "depth_to_color"] = doc_field(
        "none",
        "none: depth in the depth camera's geometry; depth_to_color: depth reprojected into "
        "the colour camera (its intrinsics and size), needs color = true",
    )
    global_time: bool = doc_field(
        False,
        "true: librealsense maps device time to host time (global_time domain); false: the "
        "raw hardware clock, whose offset to the host the recorder estimates",
    )
    frame_id: str = doc_field("camera_depth_optical_frame", "camera frame id (Sc)")
    depth_topic: str = doc_field("/camera/depth/image_raw", "topic of the 16UC1 depth images")
    depth_info_topic: str = doc_field("/camera/depth/camera_info", "topic of the depth intrinsics")
    color_topic: str = doc_field("/camera/color/image_raw", "topic of the rgb8 images")
    color_info_topic: str = doc_field("/camera/color/camera_info", "topic of the colour intrinsics")
    timeout_ms: int = doc_field(
        2000, "no frame for this long (ms) counts as a lost camera (unplugged, stalled)"
    )

    def __post_init__(self) -> None:
        for name in ("width", "height", "color_width", "color_height"):
            value = getattr(self, name)
            if not 0 < value <= 8192:
                raise ConfigError(f"{name} must be in (0, 8192] px, got {value}")
        if not 0 < self.fps <= 1000:
            raise ConfigError(f"fps must be in (0, 1000] Hz, got {self.fps}")
        if self.align not in ("none", "depth_to_color"):
            raise ConfigError(f"align must be 'none' or 'depth_to_color', got {self.align!r}")
        if self.align == "depth_to_color" and not self.color:
            raise ConfigError("align = 'depth_to_color' needs color = true")
        if self.timeout_ms <= 0:
            raise ConfigError(f"timeout_ms must be > 0, got {self.timeout_ms}")


# -- pairing depth with colour ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class Arrival:
    """One frame as it came out of librealsense.

    Attributes
    ----------
    kind : str
        ``"depth"`` or ``"color"``.
    t_ms : float
        Device timestamp, ms.
    host_ns : int
        Host log time when the frame arrived, ns.
    frame : Any
        The librealsense frame (or any payload).
    """

    kind: str
    t_ms: float
    host_ns: int
    frame: Any


class FramePairer:
    """Pairs each depth frame with the colour frame nearest in device time.

    A depth frame is decided once a colour frame at or after its time has arrived (later ones
    can only be farther), or when two newer depth frames are waiting (the colour stream lags or
    stopped), or at the end. A colour frame pairs with at most one depth frame.

    Parameters
    ----------
    tolerance_ms : float
        Largest |t_color - t_depth| that still pairs, ms (half a frame period by default).
    """

    def __init__(self, tolerance_ms: float) -> None:
        self.tolerance_ms = tolerance_ms
        self._depth: collections.deque[Arrival] = collections.deque()
        self._color: collections.deque[Arrival] = collections.deque()

    def push(self, arrival: Arrival) -> list[tuple[Arrival, Arrival | None]]:
        """Add one frame; the (depth, colour or None) pairs that are now decided."""
        (self._depth if arrival.kind == "depth" else self._color).append(arrival)
        return self._decide(final=False)

    def flush(self) -> list[tuple[Arrival, Arrival | None]]:
        """Decide every waiting depth frame with the colour frames there are (end of stream)."""
        return self._decide(final=True)

    def _decide(self, *, final: bool) -> list[tuple[Arrival, Arrival | None]]:
        out: list[tuple[Arrival, Arrival | None]] = []
        while self._depth:
            d = self._depth[0]
            colour_after = any(c.t_ms >= d.t_ms for c in self._color)
            if not (final or colour_after or len(self._depth) > 2):
                break
            self._depth.popleft()
            best = min(self._color, key=lambda c: abs(c.t_ms - d.t_ms), default=None)
            if best is not None and abs(best.t_ms - d.t_ms) <= self.tolerance_ms:
                while self._color and self._color[0] is not best:
                    self._color.popleft()
                self._color.popleft()
                out.append((d, best))
            else:
                # Colour frames this old can pair with no later depth frame either.
                while self._color and self._color[0].t_ms < d.t_ms - self.tolerance_ms:
                    self._color.popleft()
                out.append((d, None))
        if len(self._color) > 8:  # depth stopped: keep the newest colour frames only
            for _ in range(len(self._color) - 8):
                self._color.popleft()
        return out


# -- the device --------------------------------------------------------------------------------


@dataclasses.dataclass
class _Plan:
    """What to stream: sensors with their profiles, and the facts read before streaming."""

    device: Any
    sensors: list[tuple[Any, list[Any]]]
    depth_profile: Any
    color_profile: Any | None
    depth_scale_m: float
    description: dict[str, Any]


@register_device("realsense")
class RealSenseCamera(Device):
    """An Intel RealSense camera: depth in mm (+ colour), intrinsics, device timestamps."""

    config_class = RealSenseConfig

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._rs: ModuleType | None = None
        self._ctx: Any = None
        self._plan: _Plan | None = None
        self._started: list[Any] = []
        self._frames: queue.Queue[Arrival] = queue.Queue(maxsize=_QUEUE_FRAMES)
        self._stopping = threading.Event()
        self._ended = threading.Event()
        self._removed = threading.Event()
        self._pairer: FramePairer | None = None
        self._out: collections.deque[list[Reading]] = collections.deque()
        self._finished = False
        self._align: Any = None
        self._composer: Any = None
        self._composed: Any = None
        self._partner: list[Any] = []
        self._pace_anchor: tuple[int, int] | None = None
        self._last_stamp_ns: int | None = None
        self._description: dict[str, Any] | None = None
        self._domains: collections.Counter[str] = collections.Counter()
        self._counts: collections.Counter[str] = collections.Counter()
        self._counts_lock = threading.Lock()
        self._depth_info: Any = None
        self._color_info: Any = None
        self._resumer: threading.Thread | None = None

    @property
    def cfg(self) -> RealSenseConfig:
        """The config, typed."""
        return self.config  # type: ignore[return-value]

    @property
    def ends_by_itself(self) -> bool:  # type: ignore[override]
        """A played-back file ends; a live camera streams until stopped."""
        return bool(self.cfg.playback)

    def topics(self) -> dict[str, type]:
        from handctl.session.samples import CameraInfoSample, ColorImage, DepthImage

        cfg = self.cfg
        out: dict[str, type] = {cfg.depth_topic: DepthImage, cfg.depth_info_topic: CameraInfoSample}
        if cfg.color:
            out[cfg.color_topic] = ColorImage
            out[cfg.color_info_topic] = CameraInfoSample
        return out

    # -- opening -----------------------------------------------------------------------------
    def _where(self) -> str:
        cfg = self.cfg
        if cfg.playback:
            return f"playback {cfg.playback}"
        return f"camera {cfg.serial}" if cfg.serial else "camera"

    def _fail(self, what: str) -> DeviceError:
        return DeviceError(f"{self.name} (RealSense {self._where()}): {what}")

    def _open_device(self, rs: ModuleType, ctx: Any) -> Any:
        cfg = self.cfg
        if cfg.playback:
            path = Path(cfg.playback)
            if not path.is_file():
                raise self._fail("the recorded file does not exist")
            try:
                dev = ctx.load_device(str(path))
            except RuntimeError as exc:
                raise self._fail(f"cannot play the file: {_one_line(exc)}") from None
            return dev
        try:
            devices = list(ctx.query_devices())
        except RuntimeError as exc:
            raise self._fail(f"librealsense cannot list cameras: {_one_line(exc)}") from None
        if not devices:
            raise self._fail("no RealSense camera connected")
        if not cfg.serial:
            return devices[0]
        serials = [_device_info(rs, d)["serial"] for d in devices]
        for dev, serial in zip(devices, serials, strict=True):
            if serial == cfg.serial:
                return dev
        raise self._fail(f"not connected (connected: {', '.join(serials)})")

    def _make_plan(self, rs: ModuleType, dev: Any) -> _Plan:
        cfg = self.cfg
        live = not cfg.playback
        depth = _find_profile(
            rs, dev, rs.stream.depth, ("z16",), (cfg.width, cfg.height, cfg.fps) if live else None
        )
        if depth is None:
            raise self._fail(_no_profile_message(rs, dev, rs.stream.depth, "z16", live, cfg))
        color = None
        if cfg.color:
            want = (cfg.color_width, cfg.color_height, cfg.fps) if live else None
            formats = ("rgb8",) if live else ("rgb8", "bgr8")
            color = _find_profile(rs, dev, rs.stream.color, formats, want)
            if color is None:
                if not live:
                    raise self._fail("the file has no rgb8/bgr8 colour stream; set color = false")
                raise self._fail(_no_profile_message(rs, dev, rs.stream.color, "rgb8", live, cfg))
        groups: dict[int, tuple[Any, list[Any]]] = {}
        for sensor_index, profile in (depth, color) if color is not None else (depth,):
            groups.setdefault(sensor_index, (list(dev.query_sensors())[sensor_index], []))[
                1
            ].append(profile)
        depth_sensor = groups[depth[0]][0]
        scale = _depth_scale(rs, depth_sensor)
        if scale is None:
            raise self._fail("the depth sensor reports no depth scale")
        plan = _Plan(
            device=dev,
            sensors=list(groups.values()),
            depth_profile=depth[1],
            color_profile=None if color is None else color[1],
            depth_scale_m=scale,
            description={},
        )
        plan.description = self._describe(rs, plan)
        return plan

    def _describe(self, rs: ModuleType, plan: _Plan) -> dict[str, Any]:
        info = _device_info(rs, plan.device)
        streams = []
        for profile in (plan.depth_profile, plan.color_profile):
            if profile is None:
                continue
            video = profile.as_video_stream_profile()
            streams.append(
                {
                    "stream": _model_name(profile.stream_type()),
                    "format": _model_name(profile.format()),
                    "width": int(video.width()),
                    "height": int(video.height()),
                    "fps": int(profile.fps()),
                    "intrinsics": _intrinsics_dict(video.get_intrinsics()),
                }
            )
        return {
            "source": f"playback:{self.cfg.playback}" if self.cfg.playback else "live",
            **info,
            "depth_scale_m": plan.depth_scale_m,
            "streams": streams,
            "align": self.cfg.align,
            "depth_unit": "mm (uint16, depth_scale_m applied)",
            "stamp": "device timestamp, librealsense ms converted to ns (see clock_info)",
        }

    def _connect(self) -> None:
        cfg = self.cfg
        rs = import_pyrealsense2()
        self._rs = rs
        self._ctx = ctx = rs.context()
        dev = self._open_device(rs, ctx)
        self._reset_stream_state()
        plan = self._make_plan(rs, dev)
        self._plan = plan
        self._description = plan.description
        self._depth_info = camera_info_from_intrinsics(
            plan.depth_profile.as_video_stream_profile().get_intrinsics(), 0, cfg.frame_id
        )
        if plan.color_profile is not None:
            self._color_info = camera_info_from_intrinsics(
                plan.color_profile.as_video_stream_profile().get_intrinsics(), 0, cfg.frame_id
            )
            fps = max(plan.depth_profile.fps(), plan.color_profile.fps(), 1)
            self._pairer = FramePairer(tolerance_ms=0.5 * 1000.0 / fps)
        if cfg.align == "depth_to_color":
            self._setup_align(rs)
        playback = dev.as_playback() if cfg.playback else None
        try:
            if playback is not None:
                # Frame by frame: playback waits for each callback, so nothing is dropped;
                # pacing, when wanted, is done here from the frames' timestamps.
                playback.set_real_time(False)
                playback.set_status_changed_callback(self._on_status)
                # Paused until every sensor is started, or the first sensor's frames would
                # flow before the second one listens.
                playback.pause()
            else:
                for sensor, _ in plan.sensors:
                    # Not every model or firmware has the option; its default then stands.
                    with contextlib.suppress(RuntimeError):
                        if sensor.supports(rs.option.global_time_enabled):
                            sensor.set_option(
                                rs.option.global_time_enabled, 1.0 if cfg.global_time else 0.0
                            )
                # An unplug is then reported at once, not after timeout_ms without frames.
                ctx.set_devices_changed_callback(self._on_devices_changed)
            for sensor, profiles in plan.sensors:
                sensor.open(profiles if len(profiles) > 1 else profiles[0])
                self._started.append(sensor)
                sensor.start(self._on_frame)
            if playback is not None:
                # resume() returns once the first frame has been handed to _on_frame, which
                # may wait for read(): so it runs beside, not before, the first read.
                self._resumer = threading.Thread(
                    target=self._resume, args=(playback,), name=f"{self.name}-resume", daemon=True
                )
                self._resumer.start()
        except RuntimeError as exc:
            self._stop_streaming()
            raise self._fail(f"cannot start streaming: {_one_line(exc)}") from None

    def _reset_stream_state(self) -> None:
        self._frames = queue.Queue(maxsize=_QUEUE_FRAMES)
        self._stopping.clear()
        self._ended.clear()
        self._removed.clear()
        self._pairer = None
        self._out.clear()
        self._finished = False
        self._pace_anchor = None
        self._started = []

    def _setup_align(self, rs: ModuleType) -> None:
        # rs.align wants a composite frame; a processing block builds one from our pair.
        self._align = rs.align(rs.stream.color)
        self._composed = rs.frame_queue(2)

        def compose(frame: Any, source: Any) -> None:
            source.frame_ready(source.allocate_composite_frame([frame, *self._partner]))

        self._composer = rs.processing_block(compose)
        self._composer.start(self._composed)

    def _resume(self, playback: Any) -> None:
        try:
            playback.resume()
        except RuntimeError:
            self._count("callback_errors")
            self._ended.set()

    def _count(self, key: str) -> None:
        # Called from librealsense's threads too.
        with self._counts_lock:
            self._counts[key] += 1

    # -- librealsense callbacks (its threads) ---------------------------------------------------
    def _on_frame(self, frame: Any) -> None:
        host_ns = self.context.clock.now_ns()
        try:
            rs = self._rs
            assert rs is not None
            kind = "depth" if frame.get_profile().stream_type() == rs.stream.depth else "color"
            arrival = Arrival(kind, float(frame.get_timestamp()), host_ns, frame)
            if self.cfg.playback:
                # Back-pressure: frame-by-frame playback waits for this callback to return.
                while not self._stopping.is_set():
                    try:
                        self._frames.put(arrival, timeout=0.05)
                        return
                    except queue.Full:
                        continue
            else:
                try:
                    self._frames.put_nowait(arrival)
                except queue.Full:
                    self._count("overruns")
        except Exception:  # never raise into librealsense's thread
            self._count("callback_errors")

    def _on_status(self, status: Any) -> None:
        if _model_name(status) == "stopped":
            self._ended.set()

    def _on_devices_changed(self, event: Any) -> None:
        plan = self._plan
        try:
            if plan is not None and event.was_removed(plan.device):
                self._removed.set()
        except Exception:
            self._count("callback_errors")

    # -- reading -----------------------------------------------------------------------------
    def _next_arrival(self) -> Arrival | None:
        """The next frame; None at the end of a played-back file."""
        deadline = time.monotonic() + self.cfg.timeout_ms * 1e-3
        while True:
            try:
                return self._frames.get(timeout=0.02)
            except queue.Empty:
                pass
            if self._removed.is_set():
                raise self._fail("the camera was unplugged")
            if self.cfg.playback and self._ended.is_set():
                try:
                    return self._frames.get(timeout=_END_GRACE_S)
                except queue.Empty:
                    return None
            if time.monotonic() > deadline:
                raise self._fail(f"no frame for {self.cfg.timeout_ms} ms (unplugged or stalled?)")

    def _read(self) -> Sequence[Reading] | None:
        while not self._out:
            if self._finished:
                return None
            arrival = self._next_arrival()
            if arrival is None:
                self._finished = True
                pairs = self._pairer.flush() if self._pairer is not None else []
            elif self._pairer is None:
                pairs = [(arrival, None)] if arrival.kind == "depth" else []
            else:
                pairs = self._pairer.push(arrival)
            for depth, color in pairs:
                readings = self._readings(depth, color)
                if readings:
                    self._out.append(readings)
        batch = self._out.popleft()
        return self._paced(batch)

    def _readings(self, depth: Arrival, color: Arrival | None) -> list[Reading] | None:
        from handctl.session.samples import CameraInfoSample, ColorImage, DepthImage

        cfg = self.cfg
        plan = self._plan
        assert plan is not None
        self._count("depth_frames")
        if color is not None:
            self._count("color_frames")
        elif cfg.color:
            self._count("unpaired_depth")
            if self._align is not None:
                return None  # cannot reproject without the colour frame
        depth_frame, color_frame = depth.frame, None if color is None else color.frame
        depth_info = self._depth_info
        if self._align is not None and color_frame is not None:
            depth_frame, color_frame = self._aligned(depth_frame, color_frame)
            depth_info = self._color_info
        stamp_ns = ms_to_ns(depth.t_ms)
        if self._last_stamp_ns is not None and stamp_ns <= self._last_stamp_ns:
            if cfg.playback:
                # Reopened after a fault, the file plays from its start again: go on from
                # where the take was instead of writing the same frames twice.
                self._count("replayed_skipped")
                return None
            self._count("stamp_not_increasing")
        self._last_stamp_ns = stamp_ns
        self._domains[_model_name(depth.frame.get_frame_timestamp_domain())] += 1
        raw = np.asanyarray(depth_frame.get_data())
        depth_mm = depth_to_mm(raw, plan.depth_scale_m)
        log_ns = depth.host_ns if color is None else max(depth.host_ns, color.host_ns)
        readings = [
            Reading(cfg.depth_topic, DepthImage(stamp_ns, cfg.frame_id, depth_mm), log_ns),
            Reading(cfg.depth_info_topic, _restamp(CameraInfoSample, depth_info, stamp_ns), log_ns),
        ]
        if color is not None and color_frame is not None:
            rgb = np.array(np.asanyarray(color_frame.get_data()), dtype=np.uint8, copy=True)
            if _model_name(color_frame.get_profile().format()) == "bgr8":
                rgb = np.ascontiguousarray(rgb[..., ::-1])
            c_stamp = ms_to_ns(color.t_ms)
            readings += [
                Reading(cfg.color_topic, ColorImage(c_stamp, cfg.frame_id, rgb), log_ns),
                Reading(
                    cfg.color_info_topic,
                    _restamp(CameraInfoSample, self._color_info, c_stamp),
                    log_ns,
                ),
            ]
        self._count("samples")
        return readings

    def _aligned(self, depth_frame: Any, color_frame: Any) -> tuple[Any, Any]:
        self._partner = [color_frame]
        try:
            self._composer.invoke(depth_frame)
            frameset = self._composed.wait_for_frame(self.cfg.timeout_ms).as_frameset()
            aligned = self._align.process(frameset)
        except RuntimeError as exc:
            raise self._fail(f"alignment failed: {_one_line(exc)}") from None
        finally:
            self._partner = []
        return aligned.get_depth_frame(), aligned.get_color_frame()

    def _paced(self, batch: list[Reading]) -> list[Reading]:
        """In a real-time take, hand a played-back frameset over at its recorded time."""
        if not self.cfg.playback or not (self.cfg.realtime or self.context.realtime):
            return batch
        stamp_ns = batch[0].sample.stamp_ns
        clock = self.context.clock
        anchor = self._pace_anchor
        if anchor is None or stamp_ns < anchor[1]:
            anchor = self._pace_anchor = (clock.now_ns(), stamp_ns)
        clock.sleep_until(anchor[0] + (stamp_ns - anchor[1]))
        now = clock.now_ns()
        return [dataclasses.replace(r, log_time_ns=now) for r in batch]

    # -- closing -----------------------------------------------------------------------------
    def _stop_streaming(self) -> None:
        self._stopping.set()
        # Free a callback blocked on a full queue, so that stop() can join librealsense's thread.
        with contextlib.suppress(queue.Empty):
            while True:
                self._frames.get_nowait()
        if self._resumer is not None:
            self._resumer.join(timeout=1.0)
            self._resumer = None
        for sensor in self._started:
            with contextlib.suppress(RuntimeError):
                sensor.stop()
            with contextlib.suppress(RuntimeError):
                sensor.close()
        self._started = []

    def _disconnect(self) -> None:
        self._stop_streaming()
        with contextlib.suppress(queue.Empty):
            while True:
                self._frames.get_nowait()
        self._out.clear()
        self._plan = None
        self._align = self._composer = self._composed = None
        self._ctx = None

    # -- reports -----------------------------------------------------------------------------
    def session_metadata(self) -> dict[str, dict[str, Any]]:
        """One record ``realsense/<name>``: camera name, serial, firmware, depth scale, streams.

        Read from the camera (or the file) without streaming when not yet connected. A live
        camera that is not plugged in yet gives a record that says so (the recorder retries
        the camera); a missing pyrealsense2 or playback file raises :class:`DeviceError`.
        """
        key = f"realsense/{self.name}"
        if self._description is not None:
            return {key: dict(self._description)}
        rs = import_pyrealsense2()
        ctx = rs.context()
        try:
            dev = self._open_device(rs, ctx)
            description = self._make_plan(rs, dev).description
        except DeviceError as exc:
            if self.cfg.playback:
                raise
            return {key: {"source": "live", "serial": self.cfg.serial, "unavailable": str(exc)}}
        return {key: description}

    def stats(self) -> dict[str, int]:
        """Framesets delivered (``samples``), frames, unpaired depth frames, overruns."""
        with self._counts_lock:
            return dict(sorted(self._counts.items()))

    def clock_info(self) -> dict[str, Any]:
        """The timestamp domain of the stamps (hardware_clock, global_time or system_time)."""
        domains = dict(self._domains)
        main = max(domains, key=domains.__getitem__) if domains else "unknown"
        source = {
            "hardware_clock": "device",
            "global_time": "device, mapped to host time by librealsense",
            "system_time": "host arrival time (no frame metadata from the camera)",
        }.get(main, "unknown")
        return {
            "source": source,
            "timestamp_domain": main,
            "domains_seen": domains,
            "unit": "librealsense ms converted to ns",
        }


# -- helpers -----------------------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _restamp(cls: type, info: Any, stamp_ns: int) -> Any:
    return cls(
        stamp_ns, info.frame_id, info.width, info.height, info.K, info.D, info.distortion_model
    )


def _find_profile(
    rs: ModuleType,
    dev: Any,
    stream: Any,
    formats: tuple[str, ...],
    want: tuple[int, int, int] | None,
) -> tuple[int, Any] | None:
    """(sensor index, profile) of the first matching video profile; ``want`` = (w, h, fps)."""
    for index, sensor in enumerate(dev.query_sensors()):
        for profile in sensor.get_stream_profiles():
            if profile.stream_type() != stream or _model_name(profile.format()) not in formats:
                continue
            if not profile.is_video_stream_profile():
                continue
            video = profile.as_video_stream_profile()
            if want is None or (video.width(), video.height(), profile.fps()) == want:
                return index, profile
    return None


def _no_profile_message(
    rs: ModuleType, dev: Any, stream: Any, fmt: str, live: bool, cfg: RealSenseConfig
) -> str:
    name = _model_name(stream)
    if not live:
        return f"the file has no {name} stream in {fmt}"
    modes = sorted(
        {
            f"{p.as_video_stream_profile().width()}x{p.as_video_stream_profile().height()}"
            f"@{p.fps()}"
            for s in dev.query_sensors()
            for p in s.get_stream_profiles()
            if p.stream_type() == stream
            and _model_name(p.format()) == fmt
            and p.is_video_stream_profile()
        }
    )
    size = (cfg.width, cfg.height) if name == "depth" else (cfg.color_width, cfg.color_height)
    return (
        f"no {name} mode {size[0]}x{size[1]}@{cfg.fps} in {fmt}; the camera offers: "
        f"{', '.join(modes) or 'none'}"
    )


def _depth_scale(rs: ModuleType, sensor: Any) -> float | None:
    with contextlib.suppress(RuntimeError):
        if sensor.is_depth_sensor():
            return float(sensor.as_depth_sensor().get_depth_scale())
    with contextlib.suppress(RuntimeError):
        if sensor.supports(rs.option.depth_units):
            return float(sensor.get_option(rs.option.depth_units))
    return None
