"""The message registry: CDR round trips, ROS field order, and decoding other writers' bytes."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import numpy as np
import pytest
from mcap_ros2._dynamic import serialize_dynamic

from handctl.errors import SessionFormatError
from handctl.session import messages
from handctl.session.samples import ColorImage, DepthImage, ImuSample

from helpers.session_factories import one_of_each


def _ros_encoder(type_name: str):
    mt = messages.message_type_named(type_name)
    assert mt is not None
    return serialize_dynamic(mt.name, mt.schema.decode())[mt.name]


def test_every_sample_class_round_trips_through_cdr() -> None:
    rng = np.random.default_rng(1)
    samples = one_of_each(rng)
    assert {type(s) for _, s in samples} == {
        cls for mt in messages.message_types() for cls in mt.sample_types
    }
    for _, sample in samples:
        message_type, data = messages.encode(sample)
        back = messages.decode(message_type.name, bytes(data), sample.stamp_ns)
        assert back == sample, type(sample).__name__


def test_imu_quaternion_is_written_x_y_z_w() -> None:
    s = ImuSample(3_000_000_001, "Sh", [0.1, 0.2, 0.3, 0.9], [1, 2, 3], [4, 5, 6])
    _, data = messages.encode(s)
    data = bytes(data)
    # Encapsulation (4), stamp (8), string length (4), "Sh\0" (3) end at byte 19; float64s are
    # aligned to 8 counted from byte 4, so the orientation starts at byte 20.
    assert struct.unpack_from("<iI", data, 4) == (3, 1)
    assert struct.unpack_from("<4d", data, 20) == (0.2, 0.3, 0.9, 0.1)


def test_schema_texts_carry_dependencies_in_msg_form() -> None:
    imu = messages.message_type_named("sensor_msgs/msg/Imu")
    assert imu is not None
    text = imu.schema.decode()
    assert text.startswith("# Orientation") or text.startswith("std_msgs/Header header")
    for dep in ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Quaternion"):
        assert f"\n{'=' * 80}\nMSG: {dep}\n" in text
    joints = messages.message_type_named("handctl_msgs/HandJoints")
    assert joints is not None and "uint8 OCCLUDED=1" in joints.schema.decode()


def test_decodes_padded_big_endian_depth_written_by_mcap_ros2() -> None:
    encode = _ros_encoder("sensor_msgs/msg/Image")
    depth = np.arange(12, dtype=">u2").reshape(3, 4)
    rows = [depth[r].tobytes() + b"\xff\xff" for r in range(3)]  # step = 10 bytes
    msg = SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=2, nanosec=5), frame_id="cam"),
        height=3,
        width=4,
        encoding="16UC1",
        is_bigendian=1,
        step=10,
        data=b"".join(rows),
    )
    sample = messages.decode("sensor_msgs/msg/Image", encode(msg), 0)
    assert isinstance(sample, DepthImage)
    assert sample.stamp_ns == 2_000_000_005 and sample.frame_id == "cam"
    np.testing.assert_array_equal(sample.depth_mm, depth.astype(np.uint16))
    assert sample.depth_mm.dtype == np.uint16


def test_decodes_bgr8_as_rgb() -> None:
    encode = _ros_encoder("sensor_msgs/msg/Image")
    rgb = np.random.default_rng(2).integers(0, 256, (2, 3, 3), dtype=np.uint8)
    msg = SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id=""),
        height=2,
        width=3,
        encoding="bgr8",
        is_bigendian=0,
        step=9,
        data=rgb[:, :, ::-1].tobytes(),
    )
    sample = messages.decode("sensor_msgs/msg/Image", encode(msg), 0)
    assert isinstance(sample, ColorImage)
    np.testing.assert_array_equal(sample.rgb, rgb)


def test_unsupported_or_malformed_messages_raise_session_format_error() -> None:
    encode = _ros_encoder("sensor_msgs/msg/Image")
    msg = SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0), frame_id=""),
        height=1,
        width=1,
        encoding="32FC1",
        is_bigendian=0,
        step=4,
        data=b"\0\0\0\0",
    )
    with pytest.raises(SessionFormatError, match="32FC1"):
        messages.decode("sensor_msgs/msg/Image", encode(msg), 0)
    _, data = messages.encode(ImuSample(0, "Sh", [1, 0, 0, 0], [0, 0, 0], [0, 0, 0]))
    with pytest.raises(SessionFormatError, match="shorter"):
        messages.decode("sensor_msgs/msg/Imu", bytes(data)[:-8], 0)
    with pytest.raises(SessionFormatError, match="not plain CDR"):
        messages.decode("sensor_msgs/msg/Imu", b"\x00\x03\x00\x00" + bytes(data)[4:], 0)
    with pytest.raises(SessionFormatError, match="not one handctl reads"):
        messages.decode("tf2_msgs/msg/TFMessage", bytes(data), 0)
    with pytest.raises(SessionFormatError, match="not a session sample type"):
        messages.message_type_for(dict)


def test_short_type_names_are_accepted() -> None:
    assert messages.message_type_named("sensor_msgs/Imu") is messages.message_type_named(
        "sensor_msgs/msg/Imu"
    )
    assert messages.message_type_named("nope/msg/Nope") is None
