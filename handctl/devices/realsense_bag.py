"""Write RealSense recordings without a camera: pyrealsense2's software device and recorder.

A software device is a camera made of code: it has a depth sensor (``z16``, with its depth scale
as the ``depth_units`` option) and optionally a colour sensor (``rgb8``), with intrinsics and the
depth-to-colour extrinsics, and it takes frames from arrays. librealsense's own recorder writes
what it streams into the file format that ``rs-record`` and the RealSense Viewer write, and that
:class:`~handctl.devices.realsense.RealSenseCamera` plays back through the same code as a live
camera. librealsense up to 2.58 writes ROS 1 ``.bag`` files, 2.59 on ROS 2 ``.db3`` files (and
refuses any other name): :func:`native_recording_suffix` says which this one writes.

Timestamps go in as integer ns, become librealsense's ms (a double; exact back to the ns for
stamps below about 10^15 ns, i.e. a device clock of up to ~11 days) and come out of playback
as the frames' device timestamps. The recorder writes the host time of each injected frame as
the file's own time: real-time playback by librealsense replays that, so :class:`RealSenseCamera`
plays frame by frame and paces by the device timestamps instead (``pace=True`` here injects at
the recorded rate, for other players).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from handctl.devices.realsense import import_pyrealsense2
from handctl.errors import DeviceError, SessionFormatError, ShapeError
from handctl.session.samples import CameraInfoSample

__all__ = [
    "BagSummary",
    "RealSenseBagWriter",
    "bag_from_session",
    "native_recording_suffix",
    "write_bag",
]

#: Depth scale of handctl's depth images: 1 mm per unit.
MM_SCALE_M = 0.001


@dataclasses.dataclass(frozen=True, slots=True)
class BagSummary:
    """What a written recording holds.

    Attributes
    ----------
    path : Path
        The file.
    frames : int
        Depth frames written.
    color_frames : int
        Colour frames written.
    first_stamp_ns, last_stamp_ns : int or None
        Device timestamps of the first and last depth frame, ns (None when empty).
    """

    path: Path
    frames: int
    color_frames: int
    first_stamp_ns: int | None
    last_stamp_ns: int | None


@functools.cache
def native_recording_suffix() -> str:
    """The file suffix this librealsense records to: ``".bag"`` (<= 2.58) or ``".db3"``.

    Probed once by creating a recorder on an empty software device in a temporary folder.
    """
    rs = import_pyrealsense2()
    with tempfile.TemporaryDirectory(prefix="handctl-rs-") as tmp:
        dev = rs.software_device()
        dev.add_sensor("probe")
        try:
            recorder = rs.recorder(os.path.join(tmp, "probe.bag"), dev)
        except RuntimeError as exc:
            if ".db3" in str(exc):
                return ".db3"
            raise DeviceError(f"librealsense cannot record: {exc}") from None
        recorder.pause()
        del recorder
    return ".bag"


def _intrinsics(rs: Any, info: CameraInfoSample) -> Any:
    intr = rs.intrinsics()
    intr.width, intr.height = int(info.width), int(info.height)
    intr.fx, intr.fy = float(info.K[0, 0]), float(info.K[1, 1])
    intr.ppx, intr.ppy = float(info.K[0, 2]), float(info.K[1, 2])
    d = [float(c) for c in info.D]
    if info.distortion_model == "equidistant":
        intr.model = rs.distortion.kannala_brandt4
    elif info.distortion_model in ("plumb_bob", "rational_polynomial", ""):
        intr.model = rs.distortion.brown_conrady if any(d) else rs.distortion.none
    else:
        raise ValueError(
            f"distortion model {info.distortion_model!r} has no librealsense equivalent"
        )
    intr.coeffs = (d + [0.0] * 5)[:5]
    return intr


def _video_stream(rs: Any, kind: Any, fmt: Any, uid: int, bpp: int, fps: float, info: Any) -> Any:
    vs = rs.video_stream()
    vs.type = kind
    vs.index = 0
    vs.uid = uid
    vs.width, vs.height = int(info.width), int(info.height)
    vs.fps = max(1, round(fps))
    vs.bpp = bpp
    vs.fmt = fmt
    vs.intrinsics = _intrinsics(rs, info)
    return vs


class RealSenseBagWriter:
    """Writes a RealSense recording frame by frame (use as a context manager).

    Parameters
    ----------
    path : str or Path
        Output file; its suffix must be :func:`native_recording_suffix`.
    depth_info : CameraInfoSample
        Intrinsics of the depth stream (size, K, D).
    depth_scale_m : float
        Metres per depth unit stored in the file (0.001 = mm; 0.0001 as a D435 set to 0.1 mm).
    color_info : CameraInfoSample, optional
        Intrinsics of the colour stream; None writes depth only.
    fps : float
        Nominal frame rate stored in the stream profiles, Hz.
    R_color_depth : np.ndarray, shape (3, 3), optional
        Rotation from the depth to the colour camera frame (identity by default).
    t_color_depth : np.ndarray, shape (3,), optional
        Depth camera origin in the colour frame, m (zero by default).
    name, serial, firmware : str
        Camera identity stored in the file.
    compress : bool
        Let librealsense compress the frames (lossless for depth; smaller files).
    pace : bool
        Inject each frame at its timestamp's offset from the first, so that the file's own
        times (which librealsense's real-time playback follows) match the frame rate.
    overwrite : bool
        Replace an existing file instead of refusing.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        depth_info: CameraInfoSample,
        *,
        depth_scale_m: float = MM_SCALE_M,
        color_info: CameraInfoSample | None = None,
        fps: float = 30.0,
        R_color_depth: np.ndarray | None = None,
        t_color_depth: np.ndarray | None = None,
        name: str = "handctl software camera",
        serial: str = "000000000000",
        firmware: str = "0.0.0.0",
        compress: bool = False,
        pace: bool = False,
        overwrite: bool = False,
    ) -> None:
        if not isinstance(depth_info, CameraInfoSample):
            raise TypeError("depth_info must be a CameraInfoSample")
        if color_info is not None and not isinstance(color_info, CameraInfoSample):
            raise TypeError("color_info must be a CameraInfoSample or None")
        if not depth_scale_m > 0:
            raise ValueError(f"depth_scale_m must be > 0, got {depth_scale_m}")
        if not 0 < fps <= 1000:
            raise ValueError(f"fps must be in (0, 1000] Hz, got {fps}")
        self.path = Path(path)
        self.depth_info = depth_info
        self.color_info = color_info
        self.depth_scale_m = float(depth_scale_m)
        self.fps = float(fps)
        R = np.eye(3) if R_color_depth is None else np.asarray(R_color_depth, dtype=np.float64)
        t = np.zeros(3) if t_color_depth is None else np.asarray(t_color_depth, dtype=np.float64)
        if R.shape != (3, 3) or t.shape != (3,):
            raise ShapeError(
                f"R_color_depth must be (3, 3) and t_color_depth (3,), got {R.shape}, {t.shape}"
            )
        self._R, self._t = R, t
        self._identity = {"name": name, "serial": serial, "firmware": firmware}
        self._compress = compress
        self._pace = pace
        self._overwrite = overwrite
        self._rs: Any = None
        self._dev: Any = None
        self._recorder: Any = None
        self._sensors: list[Any] = []
        self._depth_profile: Any = None
        self._color_profile: Any = None
        self._frames = 0
        self._color_frames = 0
        self._first: int | None = None
        self._last: int | None = None
        self._t0: tuple[float, int] | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> RealSenseBagWriter:
        """Create the software camera and start recording it (a no-op when open)."""
        if self._recorder is not None:
            return self
        rs = import_pyrealsense2()
        suffix = native_recording_suffix()
        if self.path.suffix.lower() != suffix:
            raise DeviceError(
                f"{self.path.name}: this librealsense ({rs.__version__}) writes {suffix} "
                f"recordings; name the file *{suffix}"
            )
        if self.path.exists():
            if not self._overwrite:
                raise DeviceError(f"{self.path} exists (pass overwrite=True to replace it)")
            self.path.unlink()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rs = rs
        dev = rs.software_device()
        dev.register_info(rs.camera_info.name, self._identity["name"])
        dev.register_info(rs.camera_info.serial_number, self._identity["serial"])
        dev.register_info(rs.camera_info.firmware_version, self._identity["firmware"])
        depth_sensor = dev.add_sensor("Stereo Module")
        depth_sensor.add_read_only_option(rs.option.depth_units, self.depth_scale_m)
        depth_stream = _video_stream(
            rs, rs.stream.depth, rs.format.z16, 0, 2, self.fps, self.depth_info
        )
        self._depth_profile = depth_sensor.add_video_stream(depth_stream).as_video_stream_profile()
        sensors = [(depth_sensor, self._depth_profile)]
        if self.color_info is not None:
            color_sensor = dev.add_sensor("RGB Camera")
            color_stream = _video_stream(
                rs, rs.stream.color, rs.format.rgb8, 1, 3, self.fps, self.color_info
            )
            self._color_profile = color_sensor.add_video_stream(
                color_stream
            ).as_video_stream_profile()
            extrinsics = rs.extrinsics()
            # librealsense stores the rotation column-major.
            extrinsics.rotation = [float(v) for v in self._R.T.ravel()]
            extrinsics.translation = [float(v) for v in self._t]
            self._depth_profile.register_extrinsics_to(self._color_profile, extrinsics)
            sensors.append((color_sensor, self._color_profile))
        try:
            self._recorder = rs.recorder(str(self.path), dev, self._compress)
        except RuntimeError as exc:
            raise DeviceError(f"cannot record to {self.path}: {exc}") from None
        self._dev = dev
        for sensor, profile in sensors:
            sensor.open(profile)
            sensor.start(lambda frame: None)
            self._sensors.append(sensor)
        return self

    def __enter__(self) -> RealSenseBagWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> BagSummary:
        """Stop recording and finish the file; returns what it holds."""
        for sensor in self._sensors:
            sensor.stop()
            sensor.close()
        self._sensors = []
        if self._recorder is not None:
            self._recorder.pause()
            # The file is completed when the recorder is destroyed.
            self._recorder = None
        self._dev = None
        return self.summary()

    def summary(self) -> BagSummary:
        """What has been written so far."""
        return BagSummary(self.path, self._frames, self._color_frames, self._first, self._last)

    # -- frames ------------------------------------------------------------------------------
    def write(self, stamp_ns: int, depth_mm: np.ndarray, rgb: np.ndarray | None = None) -> None:
        """Record one depth frame (and the colour frame taken with it).

        Parameters
        ----------
        stamp_ns : int
            Device timestamp, ns; strictly increasing.
        depth_mm : np.ndarray, shape (H, W), uint16
            Depth in millimetres (0 = no measurement), at the depth stream's size.
        rgb : np.ndarray, shape (Hc, Wc, 3), uint8, optional
            Colour at the colour stream's size; required when the writer has a colour stream.
        """
        if self._recorder is None:
            raise DeviceError(f"{self.path.name}: write() before open()")
        rs = self._rs
        stamp_ns = int(stamp_ns)
        if self._last is not None and stamp_ns <= self._last:
            raise ValueError(
                f"stamps must increase: {stamp_ns} ns after {self._last} ns ({self.path.name})"
            )
        raw = self._raw_depth(depth_mm)
        if (rgb is None) != (self.color_info is None):
            raise ValueError("rgb is required with a colour stream and refused without one")
        if self._pace:
            self._wait_for(stamp_ns)
        t_ms = stamp_ns * 1e-6
        self._inject(self._sensors[0], self._depth_profile, raw, 2, t_ms, rs)
        self._frames += 1
        if rgb is not None:
            info = self.color_info
            assert info is not None
            rgb = np.asarray(rgb)
            if rgb.dtype != np.uint8 or rgb.shape != (info.height, info.width, 3):
                raise ShapeError(
                    f"rgb must be uint8 of shape ({info.height}, {info.width}, 3), "
                    f"got {rgb.dtype} {rgb.shape}"
                )
            self._inject(self._sensors[1], self._color_profile, rgb, 3, t_ms, rs)
            self._color_frames += 1
        if self._first is None:
            self._first = stamp_ns
        self._last = stamp_ns

    def _raw_depth(self, depth_mm: np.ndarray) -> np.ndarray:
        info = self.depth_info
        depth = np.asarray(depth_mm)
        if depth.dtype != np.uint16 or depth.shape != (info.height, info.width):
            raise ShapeError(
                f"depth_mm must be uint16 of shape ({info.height}, {info.width}), "
                f"got {depth.dtype} {depth.shape}"
            )
        units_per_mm = MM_SCALE_M / self.depth_scale_m
        if abs(units_per_mm - 1.0) < 1e-9:
            return np.ascontiguousarray(depth)
        raw = np.rint(depth.astype(np.float64) * units_per_mm)
        if raw.max(initial=0.0) > 65535:
            raise ValueError(
                f"depth up to {int(depth.max())} mm does not fit 16 bits at "
                f"{self.depth_scale_m} m per unit"
            )
        return raw.astype(np.uint16)

    def _wait_for(self, stamp_ns: int) -> None:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = (now, stamp_ns)
            return
        delay = self._t0[0] + (stamp_ns - self._t0[1]) * 1e-9 - now
        if delay > 0:
            time.sleep(delay)

    def _inject(
        self, sensor: Any, profile: Any, pixels: np.ndarray, bpp: int, t_ms: float, rs: Any
    ) -> None:
        # A fresh frame each time: pyrealsense2 copies the pixels into it and frees that copy
        # with the frame, so a reused one would be freed twice.
        frame = rs.software_video_frame()
        frame.pixels = np.ascontiguousarray(pixels)
        frame.bpp = bpp
        frame.stride = bpp * int(pixels.shape[1])
        frame.timestamp = t_ms
        frame.domain = rs.timestamp_domain.hardware_clock
        frame.frame_number = self._frames
        frame.profile = profile
        if profile is self._depth_profile:
            frame.depth_units = self.depth_scale_m
        sensor.on_video_frame(frame)


def write_bag(
    path: str | os.PathLike[str],
    depth_mm: np.ndarray | Iterable[np.ndarray],
    stamps_ns: np.ndarray | Iterable[int],
    depth_info: CameraInfoSample,
    *,
    rgb: np.ndarray | Iterable[np.ndarray] | None = None,
    color_info: CameraInfoSample | None = None,
    **options: Any,
) -> BagSummary:
    """Write a recording from arrays.

    Parameters
    ----------
    path : str or Path
        Output file (suffix :func:`native_recording_suffix`).
    depth_mm : np.ndarray, shape (N, H, W), uint16, or an iterable of (H, W) frames
        Depth in millimetres.
    stamps_ns : np.ndarray, shape (N,), int64, or an iterable of int
        Device timestamps, ns, strictly increasing.
    depth_info : CameraInfoSample
        Depth intrinsics.
    rgb : np.ndarray, shape (N, Hc, Wc, 3), uint8, or an iterable of frames, optional
        Colour frames, one per depth frame (needs ``color_info``).
    color_info : CameraInfoSample, optional
        Colour intrinsics.
    **options
        Further :class:`RealSenseBagWriter` options (``depth_scale_m``, ``fps``, ...).
    """
    if (rgb is None) != (color_info is None):
        raise ValueError("rgb and color_info go together")
    stamps = [int(s) for s in stamps_ns]
    frames = list(depth_mm)
    colours = None if rgb is None else list(rgb)
    if len(frames) != len(stamps) or (colours is not None and len(colours) != len(stamps)):
        raise ShapeError(
            f"{len(stamps)} stamps, {len(frames)} depth frames"
            + ("" if colours is None else f", {len(colours)} colour frames")
            + ": they must match"
        )
    with RealSenseBagWriter(path, depth_info, color_info=color_info, **options) as writer:
        for i, (stamp, depth) in enumerate(zip(stamps, frames, strict=True)):
            writer.write(stamp, depth, None if colours is None else colours[i])
    return writer.summary()


def bag_from_session(
    session: Any,
    out_bag: str | os.PathLike[str],
    *,
    max_frames: int | None = None,
    depth_topic: str = "/camera/depth/image_raw",
    depth_info_topic: str = "/camera/depth/camera_info",
    color_topic: str = "/camera/color/image_raw",
    color_info_topic: str = "/camera/color/camera_info",
    **options: Any,
) -> BagSummary:
    """Write the depth (and colour) stream of a handctl session as a RealSense recording.

    The frames' header stamps become the device timestamps; the session's first camera_info
    gives the intrinsics; colour is written when the session has it (paired with depth by
    stamp, as the simulated camera writes them) and shares the depth camera's frame.

    Parameters
    ----------
    session : str, Path or SessionReader
        The session file (or an open reader).
    out_bag : str or Path
        Output file (suffix :func:`native_recording_suffix`).
    max_frames : int, optional
        Write at most this many depth frames.
    **options
        Further :class:`RealSenseBagWriter` options (``fps`` defaults to the session's rate).
    """
    from handctl.session.reader import SessionReader
    from handctl.session.samples import ColorImage, DepthImage

    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    reader = session if isinstance(session, SessionReader) else SessionReader(session)
    own = reader is not session
    try:
        reader.open()
        topics = reader.topics()
        if depth_topic not in topics or depth_info_topic not in topics:
            raise SessionFormatError(
                f"{reader.path.name} has no depth camera ({depth_topic} with {depth_info_topic})"
            )
        has_color = color_topic in topics and color_info_topic in topics
        depth_info, color_info = _first_infos(
            reader, depth_info_topic, color_info_topic if has_color else None
        )
        options.setdefault("fps", _session_fps(reader, depth_topic))
        wanted = [depth_topic] + ([color_topic] if has_color else [])
        writer = RealSenseBagWriter(out_bag, depth_info, color_info=color_info, **options)
        with writer:
            pending_depth: DepthImage | None = None
            colours: dict[int, ColorImage] = {}
            for sample in reader.samples(wanted):
                value = sample.value
                if isinstance(value, ColorImage):
                    colours[value.stamp_ns] = value
                elif isinstance(value, DepthImage):
                    if pending_depth is not None:
                        _write_pair(writer, pending_depth, colours, has_color)
                        if max_frames is not None and writer.summary().frames >= max_frames:
                            pending_depth = None
                            break
                    pending_depth = value
                # Colour older than the waiting depth frame can no longer pair.
                if pending_depth is not None:
                    for stamp in [s for s in colours if s < pending_depth.stamp_ns]:
                        del colours[stamp]
            if pending_depth is not None:
                _write_pair(writer, pending_depth, colours, has_color)
        return writer.summary()
    finally:
        if own:
            reader.close()


def _write_pair(
    writer: RealSenseBagWriter, depth: Any, colours: dict[int, Any], has_color: bool
) -> None:
    if not has_color:
        writer.write(depth.stamp_ns, depth.depth_mm)
        return
    colour = colours.pop(depth.stamp_ns, None)
    if colour is None:
        # The stream holds a colour frame with every depth frame or none: a depth frame alone
        # is skipped rather than written with a made-up image.
        return
    writer.write(depth.stamp_ns, depth.depth_mm, colour.rgb)


def _first_infos(
    reader: Any, depth_info_topic: str, color_info_topic: str | None
) -> tuple[CameraInfoSample, CameraInfoSample | None]:
    depth_info = next(iter(reader.samples([depth_info_topic])), None)
    if depth_info is None:
        raise SessionFormatError(f"{reader.path.name}: {depth_info_topic} has no message")
    color_info = None
    if color_info_topic is not None:
        first = next(iter(reader.samples([color_info_topic])), None)
        color_info = None if first is None else first.value
    return depth_info.value, color_info


def _session_fps(reader: Any, depth_topic: str) -> float:
    times = np.asarray(reader.log_times(depth_topic), dtype=np.int64)
    if times.size < 2:
        return 30.0
    period_ns = float(np.median(np.diff(times)))
    return float(min(max(1e9 / period_ns, 1.0), 1000.0)) if period_ns > 0 else 30.0
