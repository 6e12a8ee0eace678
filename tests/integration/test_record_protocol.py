"""A recorded protocol take holds every stream at its rate, the truth, and readable metadata."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from handctl.session.topics import TRUTH_HAND_JOINTS, TRUTH_PHASE

from helpers.takes import PROTOCOL_S

RATES = {
    "/imu/head": ("sensor_msgs/msg/Imu", 100.0),
    "/imu/upper_arm": ("sensor_msgs/msg/Imu", 100.0),
    "/imu/forearm": ("sensor_msgs/msg/Imu", 100.0),
    "/glove/raw": ("handctl_msgs/msg/GloveReading", 60.0),
    "/camera/depth/image_raw": ("sensor_msgs/msg/Image", 30.0),
    "/camera/depth/camera_info": ("sensor_msgs/msg/CameraInfo", 30.0),
    "/truth/hand/angles": ("handctl_msgs/msg/HandAngles", 60.0),
    "/truth/hand/joints": ("handctl_msgs/msg/HandJoints", 30.0),
    "/truth/hand/position": ("geometry_msgs/msg/PointStamped", 100.0),
    "/truth/imu/head": ("geometry_msgs/msg/QuaternionStamped", 100.0),
    "/truth/imu/upper_arm": ("geometry_msgs/msg/QuaternionStamped", 100.0),
    "/truth/imu/forearm": ("geometry_msgs/msg/QuaternionStamped", 100.0),
}


def inspect_json(path: Path) -> dict:
    proc = subprocess.run(
        [sys.executable, "-m", "handctl.cli.main", "inspect", str(path), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return json.loads(proc.stdout)


def test_inspect_shows_every_stream_at_its_rate(protocol_take: Path) -> None:
    summary = inspect_json(protocol_take)
    assert abs(summary["duration_s"] - PROTOCOL_S) < 0.2
    topics = summary["topics"]
    for topic, (msg_type, rate) in RATES.items():
        assert topic in topics, topic
        info = topics[topic]
        assert info["type"] == msg_type
        assert abs(info["rate_hz"] - rate) <= 0.02 * rate, (topic, info["rate_hz"])
        assert info["count"] >= 0.98 * rate * PROTOCOL_S
        assert info["max_gap_s"] < 2.5 / rate
    assert TRUTH_PHASE in topics
    assert "/imu/board" not in topics  # no board in the protocol
    meta = summary["metadata"]
    for name in (
        "session",
        "recording",
        "truth",
        "trunk",
        "manual_measurements",
        "hand_model",
        "glove",
        "camera",
    ):
        assert name in meta, name
    session = {k: json.loads(v) for k, v in meta["session"].items()}
    assert session["scenario"] == "protocol" and session["seed"] == 3
    assert session["subject"] == "ci-subject" and session["handctl_version"]
    assert "[devices.glove]" in session["rig_config"]
    truth_segments = json.loads(meta["truth"]["segments_m"])
    manual = json.loads(meta["manual_measurements"]["segments_m"])
    assert set(truth_segments) == set(manual) == {"l1", "l2", "l3", "l4", "l5", "l6"}
    assert truth_segments != manual


def test_an_independent_reader_decodes_the_take(protocol_take: Path) -> None:
    """mcap_ros2's decoder (which our writer does not use) reads every message."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: dict[str, int] = {}
    types: dict[str, str] = {}
    seen_depth = False
    with protocol_take.open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, _message, ros in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            types[channel.topic] = (
                schema.name.replace("/", "/msg/", 1) if "/msg/" not in schema.name else schema.name
            )
            if channel.topic == "/camera/depth/image_raw" and not seen_depth:
                assert (ros.width, ros.height, ros.encoding) == (640, 480, "16UC1")
                assert len(ros.data) == 640 * 480 * 2
                seen_depth = True
            if channel.topic == "/imu/head" and counts[channel.topic] == 1:
                q = np.array(
                    [ros.orientation.w, ros.orientation.x, ros.orientation.y, ros.orientation.z]
                )
                assert abs(np.linalg.norm(q) - 1.0) < 1e-6
    summary = inspect_json(protocol_take)
    assert counts == {t: info["count"] for t, info in summary["topics"].items()}
    for topic, (msg_type, _rate) in RATES.items():
        assert types[topic] == msg_type


def test_phases_follow_the_protocol(protocol_take: Path) -> None:
    from handctl.session.reader import SessionReader

    with SessionReader(protocol_take) as reader:
        phases = [(s.log_time_ns, s.value.text) for s in reader.samples_of(TRUTH_PHASE)]
        start = reader.json_metadata("session")["started_at_ns"]
    names = [p for _, p in phases]
    assert names[0] == "npose"
    order = [n for i, n in enumerate(names) if i == 0 or n != names[i - 1]]
    for later in ("free", "occlusion", "out_of_view", "back_in_view"):
        assert later in order
    assert (
        order.index("npose")
        < order.index("free")
        < order.index("occlusion")
        < order.index("out_of_view")
        < order.index("back_in_view")
    )
    # The N-pose is held at least 5 s.
    t_free = next(t for t, n in phases if n != "npose")
    assert (t_free - start) * 1e-9 >= 5.0


def test_joint_truth_marks_views(protocol_take: Path) -> None:
    from handctl.session.reader import SessionReader
    from handctl.session.samples import ViewState

    with SessionReader(protocol_take) as reader:
        states = [s.value.view_state for s in reader.samples_of(TRUTH_HAND_JOINTS)]
    assert ViewState.VISIBLE in states
    assert ViewState.OCCLUDED in states
    assert ViewState.OUT_OF_VIEW in states
