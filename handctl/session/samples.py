"""Typed samples: the values that devices produce, the recorder writes and the reader yields.

One frozen, slotted dataclass per message type. They hold numpy arrays and carry no I/O; the
mapping to ROS 2 messages lives in :mod:`handctl.session.messages`.

Every sample has ``stamp_ns``, the device's own clock in integer nanoseconds (it becomes the
ROS header stamp). The host's acquisition time is not part of the sample: it is the MCAP log time,
passed to the writer next to the sample and returned by the reader in
:class:`handctl.session.reader.Sample`.

Arrays are validated (shape, dtype) and stored as read-only views, so a sample cannot be changed
through its fields. Values are not range-checked: a file written by another tool may hold NaNs,
and a reader must still be able to show them. Two samples compare equal when they have the same
class and equal field values (arrays compared element-wise, NaN unequal as in numpy).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from enum import IntEnum
from typing import Any

import numpy as np

from handctl.errors import ShapeError

__all__ = [
    "CameraInfoSample",
    "ColorImage",
    "DepthImage",
    "GloveSample",
    "HandAnglesSample",
    "HandJointsSample",
    "ImuSample",
    "PointSample",
    "QuaternionSample",
    "SampleValue",
    "TextSample",
    "ViewState",
]


class ViewState(IntEnum):
    """How much of the hand the depth camera sees (the ``view_state`` of ``HandJoints``)."""

    OUT_OF_VIEW = 0
    OCCLUDED = 1
    PARTIAL = 2
    VISIBLE = 3


def _stamp(value: Any, name: str = "stamp_ns") -> int:
    # bool is an int subclass; a True stamp is always a bug.
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | np.integer):
        raise ShapeError(f"{name} must be an integer number of nanoseconds, got {value!r}")
    return int(value)


def _text(value: Any, name: str) -> str:
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a str, got {type(value).__name__}")
    return value


def _frozen(array: np.ndarray) -> np.ndarray:
    if not array.flags.writeable:  # already read-only (a decoder's view of the file's bytes)
        return array
    # A view, so that freezing does not touch the caller's array flags.
    view = array.view()
    view.flags.writeable = False
    return view


def _float_array(
    value: Any, name: str, shape: tuple[int | None, ...], dtype: type = np.float64
) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be a real array: {exc}") from None
    _check_shape(array, name, shape)
    return _frozen(array)


def _exact_array(value: Any, name: str, shape: tuple[int | None, ...], dtype: type) -> np.ndarray:
    # Integer images are never cast implicitly: float depth in metres cast to uint16 would be
    # silently wrong by a factor of 1000.
    array = np.asarray(value)
    if array.dtype != np.dtype(dtype):
        raise ShapeError(f"{name} must have dtype {np.dtype(dtype)}, got {array.dtype}")
    _check_shape(array, name, shape)
    return _frozen(array)


def _check_shape(array: np.ndarray, name: str, shape: tuple[int | None, ...]) -> None:
    if array.shape == shape:  # the common case, without the loop (decoders call this per field)
        return
    ok = array.ndim == len(shape) and all(
        want is None or got == want for got, want in zip(array.shape, shape, strict=True)
    )
    if not ok:
        pretty = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name} must have shape {pretty}, got {array.shape}")


class _Sample:
    """Value equality for dataclasses that hold numpy arrays."""

    __slots__ = ()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for field in fields(self):  # type: ignore[arg-type]
            a, b = getattr(self, field.name), getattr(other, field.name)
            if isinstance(a, np.ndarray):
                if a.dtype != b.dtype or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, slots=True, eq=False)
class ImuSample(_Sample):
    """One reading of an absolute-orientation IMU (BNO055-like).

    Parameters
    ----------
    stamp_ns : int
        Device clock, ns.
    frame_id : str
        Sensor frame name (e.g. ``"Sh"``).
    q_G_S : np.ndarray, shape (4,), float64
        Orientation ``R_G_S`` as a unit quaternion (w, x, y, z).
    gyro_S : np.ndarray, shape (3,), float64
        Angular velocity in the sensor frame, rad/s.
    accel_S : np.ndarray, shape (3,), float64
        Specific force in the sensor frame, m/s².
    """

    stamp_ns: int
    frame_id: str
    q_G_S: np.ndarray
    gyro_S: np.ndarray
    accel_S: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        object.__setattr__(self, "q_G_S", _float_array(self.q_G_S, "q_G_S", (4,)))
        object.__setattr__(self, "gyro_S", _float_array(self.gyro_S, "gyro_S", (3,)))
        object.__setattr__(self, "accel_S", _float_array(self.accel_S, "accel_S", (3,)))


@dataclass(frozen=True, slots=True, eq=False)
class GloveSample(_Sample):
    """One reading of the stretch-sensing glove.

    Parameters
    ----------
    stamp_ns : int
        Device clock, ns.
    frame_id : str
        Frame name of the glove.
    sequence : int
        The glove's own reading counter (uint32), to detect dropped readings.
    channels : np.ndarray, shape (C,), float32
        Raw stretch readings, device units; the rig's glove has C = 44.
    """

    stamp_ns: int
    frame_id: str
    sequence: int
    channels: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        sequence = _stamp(self.sequence, "sequence")
        if not 0 <= sequence < 2**32:
            raise ValueError(f"sequence must fit in uint32, got {sequence}")
        object.__setattr__(self, "sequence", sequence)
        object.__setattr__(
            self, "channels", _float_array(self.channels, "channels", (None,), np.float32)
        )


@dataclass(frozen=True, slots=True, eq=False)
class DepthImage(_Sample):
    """One depth frame.

    Parameters
    ----------
    stamp_ns : int
        Device clock, ns.
    frame_id : str
        Camera frame name.
    depth_mm : np.ndarray, shape (H, W), uint16
        Depth along the optical axis in millimetres; 0 = no measurement.
    """

    stamp_ns: int
    frame_id: str
    depth_mm: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        object.__setattr__(
            self, "depth_mm", _exact_array(self.depth_mm, "depth_mm", (None, None), np.uint16)
        )


@dataclass(frozen=True, slots=True, eq=False)
class ColorImage(_Sample):
    """One colour frame.

    Parameters
    ----------
    stamp_ns : int
        Device clock, ns.
    frame_id : str
        Camera frame name.
    rgb : np.ndarray, shape (H, W, 3), uint8
        Red, green, blue.
    """

    stamp_ns: int
    frame_id: str
    rgb: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        object.__setattr__(self, "rgb", _exact_array(self.rgb, "rgb", (None, None, 3), np.uint8))


@dataclass(frozen=True, slots=True, eq=False)
class CameraInfoSample(_Sample):
    """Intrinsics of a camera stream.

    Parameters
    ----------
    stamp_ns : int
        Device clock, ns (that of the image it accompanies).
    frame_id : str
        Camera frame name.
    width, height : int
        Image size, px.
    K : np.ndarray, shape (3, 3), float64
        Camera matrix, px.
    D : np.ndarray, shape (N,), float64
        Distortion coefficients of ``distortion_model`` (N = 5 for ``plumb_bob``).
    distortion_model : str
        ROS distortion model name.
    """

    stamp_ns: int
    frame_id: str
    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    distortion_model: str = "plumb_bob"

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        for name in ("width", "height"):
            size = _stamp(getattr(self, name), name)
            if not 0 <= size < 2**32:
                raise ShapeError(f"{name} must fit in uint32, got {size}")
            object.__setattr__(self, name, size)
        object.__setattr__(self, "K", _float_array(self.K, "K", (3, 3)))
        object.__setattr__(self, "D", _float_array(self.D, "D", (None,)))
        object.__setattr__(
            self, "distortion_model", _text(self.distortion_model, "distortion_model")
        )


@dataclass(frozen=True, slots=True, eq=False)
class HandAnglesSample(_Sample):
    """True hand pose in angle space (simulation only).

    Parameters
    ----------
    stamp_ns : int
        Simulation clock, ns.
    frame_id : str
        Frame the angles refer to.
    angles : np.ndarray, shape (21,), float64
        Joint angles in the order of the ``H_G`` table in ``handctl.body``, rad.
    """

    stamp_ns: int
    frame_id: str
    angles: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        object.__setattr__(self, "angles", _float_array(self.angles, "angles", (None,)))


@dataclass(frozen=True, slots=True, eq=False)
class HandJointsSample(_Sample):
    """True hand joint positions and their visibility (simulation only).

    Parameters
    ----------
    stamp_ns : int
        Simulation clock, ns.
    frame_id : str
        Frame of ``positions``.
    positions : np.ndarray, shape (23, 3), float64
        Joint positions of ``H_D`` in the order of ``handctl.body``, m.
    visible : np.ndarray, shape (23,), bool
        Whether each joint is seen by the depth camera.
    view_state : ViewState
        Summary of how much of the hand is in view.
    """

    stamp_ns: int
    frame_id: str
    positions: np.ndarray
    visible: np.ndarray
    view_state: ViewState

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        positions = _float_array(self.positions, "positions", (None, 3))
        object.__setattr__(self, "positions", positions)
        visible = np.asarray(self.visible)
        if visible.dtype != np.bool_:
            if visible.dtype.kind not in "iu" or not np.isin(visible, (0, 1)).all():
                raise ShapeError(f"visible must be boolean, got dtype {visible.dtype}")
            visible = visible.astype(np.bool_)
        _check_shape(visible, "visible", (positions.shape[0],))
        object.__setattr__(self, "visible", _frozen(visible))
        try:
            state = ViewState(self.view_state)
        except ValueError:
            raise ValueError(
                f"view_state must be one of {[s.value for s in ViewState]}, got {self.view_state!r}"
            ) from None
        object.__setattr__(self, "view_state", state)


@dataclass(frozen=True, slots=True, eq=False)
class PointSample(_Sample):
    """A 3-D point with a time stamp (e.g. the true hand position).

    Parameters
    ----------
    stamp_ns : int
        Clock of the producer, ns.
    frame_id : str
        Frame of ``p``.
    p : np.ndarray, shape (3,), float64
        Position, m.
    """

    stamp_ns: int
    frame_id: str
    p: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        object.__setattr__(self, "p", _float_array(self.p, "p", (3,)))


@dataclass(frozen=True, slots=True, eq=False)
class QuaternionSample(_Sample):
    """An orientation with a time stamp (e.g. a true ``R_G_S``).

    Parameters
    ----------
    stamp_ns : int
        Clock of the producer, ns.
    frame_id : str
        Frame the rotation maps into.
    q : np.ndarray, shape (4,), float64
        Unit quaternion (w, x, y, z).
    """

    stamp_ns: int
    frame_id: str
    q: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "frame_id", _text(self.frame_id, "frame_id"))
        object.__setattr__(self, "q", _float_array(self.q, "q", (4,)))


@dataclass(frozen=True, slots=True, eq=False)
class TextSample(_Sample):
    """A line of text (e.g. a phase change of the simulated take).

    ``std_msgs/String`` has no header, so the writer does not store ``stamp_ns``; the reader
    sets it to the message's log time. Writers should pass the same value as the log time.

    Parameters
    ----------
    stamp_ns : int
        Log time, ns.
    text : str
        The text.
    """

    stamp_ns: int
    text: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp_ns", _stamp(self.stamp_ns))
        object.__setattr__(self, "text", _text(self.text, "text"))


SampleValue = (
    ImuSample
    | GloveSample
    | DepthImage
    | ColorImage
    | CameraInfoSample
    | HandAnglesSample
    | HandJointsSample
    | PointSample
    | QuaternionSample
    | TextSample
)
"""Any typed sample that a session can hold."""
