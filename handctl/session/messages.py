"""The one registry between sample classes and ROS 2 message types.

For each type: its full ``ros2msg`` schema text (the root definition followed by every
dependency in the ``====…`` / ``MSG: pkg/Type`` form that Foxglove, ``mcap_ros2`` and
``rosbags`` read), an encoder (sample → CDR bytes) and a decoder (CDR bytes → sample).

Conversions at this boundary: quaternions are (w, x, y, z) in handctl and (x, y, z, w) in ROS;
time stamps are integer nanoseconds in handctl and ``(sec, nanosec)`` in ROS. IMU covariances
are written as all zeros, which ROS defines as "covariance unknown": the sample carries no
uncertainty, and inventing one would mislead consumers that weight by it.

Decoding is by type name: the reader trusts that a schema named ``sensor_msgs/msg/Imu`` has
the standard layout, as ROS 2 tooling does.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from handctl.errors import SessionFormatError
from handctl.session.cdr import CdrDecoder, CdrEncoder
from handctl.session.samples import (
    CameraInfoSample,
    ColorImage,
    DepthImage,
    GloveSample,
    HandAnglesSample,
    HandJointsSample,
    ImuSample,
    PointSample,
    QuaternionSample,
    SampleValue,
    TextSample,
)

__all__ = [
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "MessageType",
    "decode",
    "encode",
    "message_type_for",
    "message_type_named",
    "message_types",
]

SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"

# Single definitions, keyed by the short name used after "MSG:". Field lists follow the ROS 2
# (Humble and later) definitions; comments are ours and short.
_DEFINITIONS: dict[str, str] = {
    "builtin_interfaces/Time": """\
int32 sec
uint32 nanosec
""",
    "std_msgs/Header": """\
builtin_interfaces/Time stamp
string frame_id
""",
    "std_msgs/String": """\
string data
""",
    "geometry_msgs/Quaternion": """\
float64 x 0
float64 y 0
float64 z 0
float64 w 1
""",
    "geometry_msgs/Vector3": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/Point": """\
float64 x
float64 y
float64 z
""",
    "geometry_msgs/PointStamped": """\
std_msgs/Header header
geometry_msgs/Point point
""",
    "geometry_msgs/QuaternionStamped": """\
std_msgs/Header header
geometry_msgs/Quaternion quaternion
""",
    "sensor_msgs/Imu": """\
# Orientation R_G_S (sensor to global); covariances all zero = unknown.
std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
""",
    "sensor_msgs/Image": """\
std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
""",
    "sensor_msgs/RegionOfInterest": """\
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
""",
    "sensor_msgs/CameraInfo": """\
std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
sensor_msgs/RegionOfInterest roi
""",
    "handctl_msgs/GloveReading": """\
# One reading of the stretch-sensing glove (raw device units).
std_msgs/Header header
# The glove's own reading counter, to detect dropped readings.
uint32 sequence
float32[] channels
""",
    "handctl_msgs/HandAngles": """\
# True hand pose in angle space (simulation only), rad, in handctl.body's H_G order.
std_msgs/Header header
float64[] angles
""",
    "handctl_msgs/HandJoints": """\
# True hand joint positions (simulation only), m, in handctl.body's H_D order.
uint8 OUT_OF_VIEW=0
uint8 OCCLUDED=1
uint8 PARTIAL=2
uint8 VISIBLE=3
std_msgs/Header header
# N joints times (x, y, z), row-major.
float64[] positions
# 1 where the depth camera sees the joint.
uint8[] visible
uint8 view_state
""",
}

_SEPARATOR = "=" * 80


def _dependencies(short_name: str) -> list[str]:
    """Complex field types of a definition, depth first, each once."""
    found: list[str] = []

    def visit(name: str) -> None:
        for line in _DEFINITIONS[name].splitlines():
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            field_type = line.split()[0].split("[", 1)[0]
            if "/" in field_type and field_type not in found:
                found.append(field_type)
                visit(field_type)

    visit(short_name)
    return found


def _schema_text(short_name: str) -> str:
    parts = [_DEFINITIONS[short_name]]
    for dep in _dependencies(short_name):
        parts.append(f"{_SEPARATOR}\nMSG: {dep}\n{_DEFINITIONS[dep]}")
    return "".join(parts)


@dataclass(frozen=True, slots=True)
class MessageType:
    """A ROS 2 message type that handctl reads and writes.

    Attributes
    ----------
    name : str
        Full type name, e.g. ``"sensor_msgs/msg/Imu"`` (the MCAP schema name).
    sample_types : tuple of type
        Sample classes stored as this type.
    schema : bytes
        Full ``ros2msg`` definition with dependencies, UTF-8.
    encode : callable
        ``encode(sample) -> bytes-like`` CDR message.
    decode : callable
        ``decode(data, log_time_ns) -> sample``.
    """

    name: str
    sample_types: tuple[type, ...]
    schema: bytes
    encode: Callable[[SampleValue], bytes | bytearray]
    decode: Callable[[memoryview, int], SampleValue]


# --- encoders and decoders --------------------------------------------------------------------

_ZERO9 = np.zeros(9)
_IMU_Q_TO_ROS = [1, 2, 3, 0]  # (w, x, y, z) -> (x, y, z, w)
_ROS_Q_TO_IMU = [3, 0, 1, 2]


def _encode_imu(s: ImuSample) -> bytearray:
    e = CdrEncoder()
    e.header(s.stamp_ns, s.frame_id)
    # orientation, its covariance, gyro, covariance, accel, covariance: 37 float64 in a row.
    e.array(
        np.concatenate((s.q_G_S[_IMU_Q_TO_ROS], _ZERO9, s.gyro_S, _ZERO9, s.accel_S, _ZERO9)),
        "<f8",
    )
    return e.getvalue()


def _decode_imu(data: memoryview, log_time_ns: int) -> ImuSample:
    d = CdrDecoder(data)
    stamp, frame = d.header()
    values = d.array(37, "f8")
    return ImuSample(stamp, frame, values[_ROS_Q_TO_IMU], values[13:16], values[25:28])


def _encode_glove(s: GloveSample) -> bytearray:
    e = CdrEncoder()
    e.header(s.stamp_ns, s.frame_id)
    e.uint32(s.sequence)
    e.sequence(s.channels, "<f4")
    return e.getvalue()


def _decode_glove(data: memoryview, log_time_ns: int) -> GloveSample:
    d = CdrDecoder(data)
    stamp, frame = d.header()
    sequence = d.uint32()
    return GloveSample(stamp, frame, sequence, d.sequence("f4"))


def _encode_image(s: DepthImage | ColorImage) -> bytearray:
    if isinstance(s, DepthImage):
        pixels, encoding, channels = np.ascontiguousarray(s.depth_mm, dtype="<u2"), "16UC1", 1
    else:
        pixels, encoding, channels = np.ascontiguousarray(s.rgb), "rgb8", 3
    height, width = pixels.shape[:2]
    e = CdrEncoder()
    e.header(s.stamp_ns, s.frame_id)
    e.uint32(height)
    e.uint32(width)
    e.string(encoding)
    e.uint8(0)  # is_bigendian: always written little endian
    e.uint32(width * channels * pixels.itemsize)
    e.sequence(pixels.reshape(-1).view(np.uint8), "<u1")
    return e.getvalue()


# Image encodings handctl can turn into a sample: (channels, numpy kind of one channel).
_IMAGE_ENCODINGS = {
    "16UC1": (1, "u2"),
    "mono16": (1, "u2"),
    "rgb8": (3, "u1"),
    "bgr8": (3, "u1"),
}


def _decode_image(data: memoryview, log_time_ns: int) -> DepthImage | ColorImage:
    d = CdrDecoder(data)
    stamp, frame = d.header()
    height, width = d.uint32(), d.uint32()
    encoding = d.string()
    big_endian = d.uint8() != 0
    step = d.uint32()
    raw = d.sequence("u1")
    if encoding not in _IMAGE_ENCODINGS:
        raise SessionFormatError(
            f"image encoding {encoding!r} is not supported (use one of "
            f"{', '.join(_IMAGE_ENCODINGS)})"
        )
    channels, kind = _IMAGE_ENCODINGS[encoding]
    dtype = np.dtype((">" if big_endian else "<") + kind)
    row = width * channels * dtype.itemsize
    if step < row or raw.size < step * (height - 1) + row:
        raise SessionFormatError(
            f"image of {width}x{height} {encoding} with step {step} needs more than "
            f"{raw.size} bytes"
        )
    # Rows may be padded to `step` bytes; strides skip the padding without a copy.
    shape = (height, width) if channels == 1 else (height, width, channels)
    strides = (step, dtype.itemsize) if channels == 1 else (step, 3, 1)
    pixels = np.ndarray(shape, dtype=dtype, buffer=raw, strides=strides)
    if channels == 1:
        return DepthImage(stamp, frame, pixels.astype(np.uint16, copy=False))
    if encoding == "bgr8":
        pixels = pixels[:, :, ::-1]
    return ColorImage(stamp, frame, np.ascontiguousarray(pixels))


def _encode_camera_info(s: CameraInfoSample) -> bytearray:
    e = CdrEncoder()
    e.header(s.stamp_ns, s.frame_id)
    e.uint32(s.height)
    e.uint32(s.width)
    e.string(s.distortion_model)
    e.sequence(s.D, "<f8")
    # k, r = identity (monocular), p = [K | 0]: 30 float64 in a row.
    projection = np.hstack((s.K, np.zeros((3, 1))))
    e.array(np.concatenate((s.K.ravel(), np.eye(3).ravel(), projection.ravel())), "<f8")
    e.uint32(0)  # binning_x
    e.uint32(0)  # binning_y
    for _ in range(4):  # roi: x_offset, y_offset, height, width = 0 means the full image
        e.uint32(0)
    e.uint8(0)  # roi.do_rectify
    return e.getvalue()


def _decode_camera_info(data: memoryview, log_time_ns: int) -> CameraInfoSample:
    d = CdrDecoder(data)
    stamp, frame = d.header()
    height, width = d.uint32(), d.uint32()
    model = d.string()
    distortion = d.sequence("f8")
    k = d.array(9, "f8")
    return CameraInfoSample(stamp, frame, width, height, k.reshape(3, 3), distortion, model)


def _encode_hand_angles(s: HandAnglesSample) -> bytearray:
    e = CdrEncoder()
    e.header(s.stamp_ns, s.frame_id)
    e.sequence(s.angles, "<f8")
    return e.getvalue()


def _decode_hand_angles(data: memoryview, log_time_ns: int) -> HandAnglesSample:
    d = CdrDecoder(data)
    stamp, frame = d.header()
    return HandAnglesSample(stamp, frame, d.sequence("f8"))


def _encode_hand_joints(s: HandJointsSample) -> bytearray:
    e = CdrEncoder()
    e.header(s.stamp_ns, s.frame_id)
    e.sequence(s.positions, "<f8")
    e.sequence(s.visible, "<u1")
    e.uint8(int(s.view_state))
    return e.getvalue()


def _decode_hand_joints(data: memoryview, log_time_ns: int) -> HandJointsSample:
    d = CdrDecoder(data)
    stamp, frame = d.header()
    positions = d.sequence("f8")
    visible = d.sequence("u1")
    view_state = d.uint8()
    if positions.size % 3:
        raise SessionFormatError(f"HandJoints has {positions.size} coordinates, not 3 per joint")
    return HandJointsSample(stamp, frame, positions.reshape(-1, 3), visible != 0, view_state)


def _encode_point(s: PointSample) -> bytearray:
    e = CdrEncoder()
    e.header(s.stamp_ns, s.frame_id)
    e.array(s.p, "<f8")
    return e.getvalue()


def _decode_point(data: memoryview, log_time_ns: int) -> PointSample:
    d = CdrDecoder(data)
    stamp, frame = d.header()
    return PointSample(stamp, frame, d.array(3, "f8"))


def _encode_quaternion(s: QuaternionSample) -> bytearray:
    e = CdrEncoder()
    e.header(s.stamp_ns, s.frame_id)
    e.array(s.q[_IMU_Q_TO_ROS], "<f8")
    return e.getvalue()


def _decode_quaternion(data: memoryview, log_time_ns: int) -> QuaternionSample:
    d = CdrDecoder(data)
    stamp, frame = d.header()
    return QuaternionSample(stamp, frame, d.array(4, "f8")[_ROS_Q_TO_IMU])


def _encode_text(s: TextSample) -> bytearray:
    e = CdrEncoder()
    e.string(s.text)
    return e.getvalue()


def _decode_text(data: memoryview, log_time_ns: int) -> TextSample:
    return TextSample(log_time_ns, CdrDecoder(data).string())


# --- the registry -----------------------------------------------------------------------------


def _entry(
    short_name: str,
    sample_types: tuple[type, ...],
    encoder: Callable[..., bytearray],
    decoder: Callable[[memoryview, int], SampleValue],
) -> MessageType:
    package, name = short_name.split("/")
    return MessageType(
        name=f"{package}/msg/{name}",
        sample_types=sample_types,
        schema=_schema_text(short_name).encode(),
        encode=encoder,
        decode=decoder,
    )


_TYPES: tuple[MessageType, ...] = (
    _entry("sensor_msgs/Imu", (ImuSample,), _encode_imu, _decode_imu),
    _entry("handctl_msgs/GloveReading", (GloveSample,), _encode_glove, _decode_glove),
    _entry("sensor_msgs/Image", (DepthImage, ColorImage), _encode_image, _decode_image),
    _entry("sensor_msgs/CameraInfo", (CameraInfoSample,), _encode_camera_info, _decode_camera_info),
    _entry(
        "handctl_msgs/HandAngles", (HandAnglesSample,), _encode_hand_angles, _decode_hand_angles
    ),
    _entry(
        "handctl_msgs/HandJoints", (HandJointsSample,), _encode_hand_joints, _decode_hand_joints
    ),
    _entry("geometry_msgs/PointStamped", (PointSample,), _encode_point, _decode_point),
    _entry(
        "geometry_msgs/QuaternionStamped",
        (QuaternionSample,),
        _encode_quaternion,
        _decode_quaternion,
    ),
    _entry("std_msgs/String", (TextSample,), _encode_text, _decode_text),
)

_BY_CLASS: dict[type, MessageType] = {cls: t for t in _TYPES for cls in t.sample_types}
_BY_NAME: dict[str, MessageType] = {t.name: t for t in _TYPES}


def message_types() -> tuple[MessageType, ...]:
    """All message types handctl reads and writes."""
    return _TYPES


def message_type_for(sample_type: type) -> MessageType:
    """The message type that stores samples of ``sample_type``.

    Raises
    ------
    SessionFormatError
        ``sample_type`` is not a handctl sample class.
    """
    try:
        return _BY_CLASS[sample_type]
    except KeyError:
        raise SessionFormatError(
            f"{sample_type.__name__} is not a session sample type "
            f"(use one of {', '.join(sorted(c.__name__ for c in _BY_CLASS))})"
        ) from None


def message_type_named(name: str) -> MessageType | None:
    """The message type named ``name`` (e.g. ``"sensor_msgs/msg/Imu"``), or None if unknown.

    The ROS 1 style short form (``"sensor_msgs/Imu"``) is accepted too.
    """
    found = _BY_NAME.get(name)
    if found is None and name.count("/") == 1:
        package, short = name.split("/")
        found = _BY_NAME.get(f"{package}/msg/{short}")
    return found


def encode(sample: SampleValue) -> tuple[MessageType, bytes | bytearray]:
    """Encode a sample as a CDR message.

    Returns
    -------
    (MessageType, bytes-like)
        The message type and the message, encapsulation header included.
    """
    message_type = message_type_for(type(sample))
    return message_type, message_type.encode(sample)


def decode(type_name: str, data: bytes | memoryview, log_time_ns: int) -> SampleValue:
    """Decode one CDR message of ROS type ``type_name`` into a sample.

    Parameters
    ----------
    type_name : str
        ROS type name, e.g. ``"sensor_msgs/msg/Imu"``.
    data : bytes-like
        The message, encapsulation header included.
    log_time_ns : int
        The message's log time, ns (the stamp of samples whose message has no header).

    Raises
    ------
    SessionFormatError
        Unknown type, or a message that does not match its type.
    """
    message_type = message_type_named(type_name)
    if message_type is None:
        raise SessionFormatError(f"message type {type_name!r} is not one handctl reads")
    try:
        return message_type.decode(memoryview(data), log_time_ns)
    except (ValueError, TypeError, struct.error) as exc:  # ShapeError, UnicodeDecodeError too
        raise SessionFormatError(f"malformed {type_name} message: {exc}") from None
