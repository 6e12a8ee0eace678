"""The Foxglove server on its own: binding, channels, message content."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest
from live_foxglove_client import foxglove_client

from handctl.body.hand import N_ANGLES, N_JOINTS, default_hand_shape, forward_kinematics
from handctl.errors import ConfigError
from handctl.fusion.engine import FusedEstimate
from handctl.live.server import (
    CHANNELS,
    DEPTH,
    HAND_STATE,
    LiveServer,
    estimate_to_json,
    is_local_host,
)
from handctl.session.samples import DepthImage


def _estimate(t_ns: int = 5_000_000_000) -> FusedEstimate:
    angles = np.full(N_ANGLES, 0.2)
    joints = forward_kinematics(angles, default_hand_shape()) + np.array([0.0, 0.1, 0.4])
    joints[3] = np.nan  # a joint the fusion could not place
    return FusedEstimate(
        t_ns=t_ns,
        kind="camera",
        p_Sc=np.array([0.0, 0.1, 0.4]),
        p_G=np.array([0.2, -0.3, 0.1]),
        angles=angles,
        joints_Sc=joints,
        alpha=np.linspace(0.0, 1.0, N_JOINTS),
        alpha_angles=np.zeros(N_ANGLES),
        finger_source=("merged", "glove", "depth", "merged", "merged"),
        hand_mode="merged",
        glove_angles=angles,
        depth_found=True,
    )


def test_default_binding_is_localhost_and_port_zero_picks_one() -> None:
    server = LiveServer(port=0)
    assert server.host == "127.0.0.1"
    with server:
        assert server.port > 0
        assert server.url == f"ws://127.0.0.1:{server.port}"
        with socket.create_connection(("127.0.0.1", server.port), timeout=2):
            pass
    assert is_local_host("localhost") and is_local_host("::1")
    assert not is_local_host("0.0.0.0") and not is_local_host("192.168.1.5")


def test_other_host_warns_and_busy_port_is_a_config_error() -> None:
    warnings: list[str] = []
    with LiveServer("0.0.0.0", 0, log=warnings.append) as server:
        assert warnings and "not localhost" in warnings[0]
        with pytest.raises(ConfigError, match=f"127.0.0.1:{server.port}"):
            LiveServer(port=server.port).start()
    with pytest.raises(ConfigError, match="port"):
        LiveServer(port=70000)


def test_estimate_json_names_angles_and_nulls_missing_joints() -> None:
    est = _estimate()
    msg = json.loads(json.dumps(estimate_to_json(est, "cam")))
    assert msg["frame_id"] == "cam" and msg["kind"] == "camera"
    assert len(msg["angles"]) == N_ANGLES and "thumb_rot" in msg["angles"]
    assert msg["joints_Sc"][3] == [None, None, None]
    np.testing.assert_allclose(msg["joints_Sc"][0], est.joints_Sc[0], atol=1e-6)
    assert msg["finger_source"]["index"] == "glove"


def test_client_gets_published_estimate_and_downsampled_depth() -> None:
    with LiveServer(port=0, depth_every=1, depth_stride=4) as server:
        # Nothing is built for channels nobody subscribes to.
        server.publish_estimate(_estimate(), 1)
        assert server.published == {}
        with foxglove_client(server.url) as client:
            client.wait_for_channels(list(CHANNELS))
            client.subscribe(HAND_STATE)
            client.subscribe(DEPTH)
            depth = np.arange(480 * 640, dtype=np.uint16).reshape(480, 640)
            messages = []
            for _ in range(50):  # the subscription takes effect asynchronously
                server.publish_estimate(_estimate(), 7_000_000_000)
                server.publish_input(
                    "/camera/depth/image_raw", DepthImage(1, "cam", depth), 7_000_000_001
                )
                messages = client.receive(2, timeout_s=0.1)
                if len(messages) == 2:
                    break
        by_topic = {topic: (log, payload) for topic, log, payload in messages}
        log_time, payload = by_topic[HAND_STATE]
        assert log_time == 7_000_000_000
        assert json.loads(payload)["t_ns"] == 5_000_000_000
        _, image = by_topic[DEPTH]
        # 160 x 120 16-bit pixels, every 4th of the original in both directions.
        sub = depth[::4, ::4].astype("<u2").tobytes()
        assert sub in image
