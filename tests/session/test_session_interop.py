"""Independent readers decode our files: ``rosbags`` (AnyReader) and ``mcap_ros2``.

handctl writes CDR and schemas itself (neither library is used to write), so these checks show
that the files are what Foxglove and ROS 2 tooling expect: profile, schema names and texts,
field layout, counts and values.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.session import topics
from handctl.session.samples import TextSample
from handctl.session.writer import SessionWriter

from helpers.session_factories import NS, one_of_each, write_small_take

EXPECTED_TYPES = {
    topics.IMU_HEAD: "sensor_msgs/msg/Imu",
    topics.GLOVE_RAW: "handctl_msgs/msg/GloveReading",
    topics.DEPTH_IMAGE: "sensor_msgs/msg/Image",
    topics.COLOR_IMAGE: "sensor_msgs/msg/Image",
    topics.DEPTH_INFO: "sensor_msgs/msg/CameraInfo",
    topics.TRUTH_HAND_ANGLES: "handctl_msgs/msg/HandAngles",
    topics.TRUTH_HAND_JOINTS: "handctl_msgs/msg/HandJoints",
    topics.TRUTH_HAND_POSITION: "geometry_msgs/msg/PointStamped",
    topics.TRUTH_IMU_HEAD: "geometry_msgs/msg/QuaternionStamped",
    topics.TRUTH_PHASE: "std_msgs/msg/String",
}


@pytest.fixture()
def all_types_file(tmp_path: Path) -> tuple[Path, dict]:
    written = dict(one_of_each(np.random.default_rng(8)))
    path = tmp_path / "all.mcap"
    with SessionWriter(path) as writer:
        for i, (topic, sample) in enumerate(written.items()):
            log = sample.stamp_ns if isinstance(sample, TextSample) else 2 * NS + i
            writer.write(topic, sample, log)
    return path, written


def _uint8s(value: object) -> np.ndarray:
    # mcap_ros2 gives uint8[] as bytes, rosbags as a numpy array.
    if isinstance(value, bytes | bytearray | memoryview):
        return np.frombuffer(value, np.uint8)
    return np.asarray(value)


def _check_values(decoded: dict, written: dict) -> None:
    imu = decoded[topics.IMU_HEAD]
    q = written[topics.IMU_HEAD].q_G_S
    o = imu.orientation
    np.testing.assert_array_equal([o.w, o.x, o.y, o.z], q)
    assert imu.header.frame_id == "Sh"
    stamp = written[topics.IMU_HEAD].stamp_ns
    assert (imu.header.stamp.sec, imu.header.stamp.nanosec) == divmod(stamp, NS)
    assert list(imu.orientation_covariance) == [0.0] * 9

    depth = decoded[topics.DEPTH_IMAGE]
    assert (depth.encoding, depth.height, depth.width, depth.step) == ("16UC1", 48, 64, 128)
    pixels = _uint8s(depth.data).view("<u2").reshape(48, 64)
    np.testing.assert_array_equal(pixels, written[topics.DEPTH_IMAGE].depth_mm)
    color = decoded[topics.COLOR_IMAGE]
    assert color.encoding == "rgb8"
    np.testing.assert_array_equal(
        _uint8s(color.data).reshape(48, 64, 3),
        written[topics.COLOR_IMAGE].rgb,
    )

    info = decoded[topics.DEPTH_INFO]
    K = written[topics.DEPTH_INFO].K
    np.testing.assert_array_equal(np.reshape(info.k, (3, 3)), K)
    np.testing.assert_array_equal(np.reshape(info.r, (3, 3)), np.eye(3))
    np.testing.assert_array_equal(np.reshape(info.p, (3, 4))[:, :3], K)
    assert info.distortion_model == "plumb_bob" and len(info.d) == 5

    glove = decoded[topics.GLOVE_RAW]
    assert glove.sequence == 4_000_000_000
    np.testing.assert_array_equal(
        np.asarray(glove.channels, np.float32), written[topics.GLOVE_RAW].channels
    )
    joints = decoded[topics.TRUTH_HAND_JOINTS]
    assert joints.view_state == 2
    np.testing.assert_array_equal(
        np.reshape(joints.positions, (-1, 3)), written[topics.TRUTH_HAND_JOINTS].positions
    )
    np.testing.assert_array_equal(
        _uint8s(joints.visible) != 0, written[topics.TRUTH_HAND_JOINTS].visible
    )
    quat = decoded[topics.TRUTH_IMU_HEAD].quaternion
    np.testing.assert_array_equal(
        [quat.w, quat.x, quat.y, quat.z], written[topics.TRUTH_IMU_HEAD].q
    )
    point = decoded[topics.TRUTH_HAND_POSITION].point
    np.testing.assert_array_equal(
        [point.x, point.y, point.z], written[topics.TRUTH_HAND_POSITION].p
    )
    assert decoded[topics.TRUTH_PHASE].data == written[topics.TRUTH_PHASE].text


def test_rosbags_reads_types_and_values(all_types_file: tuple[Path, dict]) -> None:
    from rosbags.highlevel import AnyReader

    path, written = all_types_file
    decoded = {}
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts = {c.topic: c.msgcount for c in reader.connections}
        for connection, _, raw in reader.messages():
            decoded[connection.topic] = reader.deserialize(raw, connection.msgtype)
    assert types == EXPECTED_TYPES
    assert set(counts.values()) == {1}
    _check_values(decoded, written)


def test_mcap_ros2_decoder_reads_types_and_values(all_types_file: tuple[Path, dict]) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, written = all_types_file
    decoded = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, _, message in reader.iter_decoded_messages():
            assert schema is not None and schema.encoding == "ros2msg"
            assert channel.message_encoding == "cdr"
            assert schema.name == EXPECTED_TYPES[channel.topic]
            decoded[channel.topic] = message
    assert set(decoded) == set(EXPECTED_TYPES)
    _check_values(decoded, written)


def test_rosbags_counts_and_order_on_a_multi_chunk_take(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    path = tmp_path / "take.mcap"
    streams = write_small_take(path, np.random.default_rng(9), seconds=1.0)
    with AnyReader([path]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        times = [t for _, t, _ in reader.messages()]
        first_glove = next(
            reader.deserialize(raw, c.msgtype)
            for c, _, raw in reader.messages()
            if c.topic == topics.GLOVE_RAW
        )
    assert counts == {topic: len(items) for topic, items in streams.items()}
    assert times == sorted(times) and len(times) == sum(counts.values())
    assert first_glove.sequence == 0
