"""The Foxglove server on its own: binding, channels, message content."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from websockets.exceptions import InvalidStatus

from handctl.body.hand import N_ANGLES, N_JOINTS, default_hand_shape, forward_kinematics
from handctl.errors import ConfigError
from handctl.fusion.engine import FusedEstimate
from handctl.live.server import (
    CHANNELS,
    DEPTH,
    GLOVE,
    HAND_JOINTS,
    HAND_POSITION,
    HAND_STATE,
    HEALTH,
    IMU_PREFIX,
    LATENCY,
    TF,
    LiveServer,
    estimate_to_json,
    is_local_host,
)
from handctl.session.samples import DepthImage, GloveSample, ImuSample

from helpers.foxglove_client import SDK_V1, WEBSOCKET_V1, decode, foxglove_client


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


def _publish_everything(server: LiveServer, t_ns: int, depth: np.ndarray) -> None:
    """One message for every channel, all describing data acquired at ``t_ns``."""
    q = np.array([np.cos(0.2), 0.0, 0.0, np.sin(0.2)])
    imu = ImuSample(t_ns, "imu_head", q, np.zeros(3), np.zeros(3))
    server.publish_input("/imu/head", imu, t_ns)
    server.publish_input("/glove/raw", GloveSample(t_ns, "glove", 7, np.arange(44.0)), t_ns)
    server.publish_input("/camera/depth/image_raw", DepthImage(t_ns, "cam", depth), t_ns)
    server.publish_estimate(_estimate(t_ns), frame_id="cam", R_G_Sc=np.eye(3))
    server.publish_status({"elapsed_s": 1.0}, t_ns)
    server.publish_health({"elapsed_s": 1.0, "stale_dropped": {"/glove/raw": 3}}, t_ns)


@pytest.mark.parametrize(
    "offered",
    [[WEBSOCKET_V1], [SDK_V1], [WEBSOCKET_V1, SDK_V1], ["x.unknown", SDK_V1]],
    ids=["websocket.v1 only", "sdk.v1 only", "websocket.v1 first", "unknown first"],
)
def test_a_client_of_either_protocol_name_decodes_every_channel(offered: list[str]) -> None:
    chosen = next(p for p in offered if p in (SDK_V1, WEBSOCKET_V1))
    imu_topic = IMU_PREFIX + "head"
    topics = [*CHANNELS, imu_topic]
    depth = np.arange(480 * 640, dtype=np.uint16).reshape(480, 640)
    with LiveServer(port=0, depth_every=1, depth_stride=4) as server:
        _publish_everything(server, 1_000_000_000, depth)  # advertises the IMU's channel
        assert server.published == {}  # nothing is built for channels nobody subscribes to
        with foxglove_client(server.url, offered) as client:
            assert client.subprotocol == chosen  # the first offered that the server knows
            client.wait_for_channels(topics)
            for topic in topics:
                client.subscribe(topic)
            got: dict[str, tuple[int, bytes]] = {}
            t = 2_000_000_000
            while len(got) < len(topics) and t < 2_000_000_000 + 200 * 10**7:
                t += 10**7  # the subscriptions take effect asynchronously
                _publish_everything(server, t, depth)
                for topic, log_time, payload in client.receive(len(topics), timeout_s=0.05):
                    got[topic] = (log_time, payload)
            channels = client.channels
        assert server.connections[chosen] == 1
    assert set(got) == set(topics)
    msgs = {topic: decode(channels[topic], payload) for topic, (_, payload) in got.items()}
    # Every message at the acquisition time of its data: the log time, and the header stamp.
    for topic, (log_time, _) in got.items():
        stamp = getattr(msgs[topic], "timestamp", None)
        if stamp is not None and stamp.ByteSize():
            assert stamp.seconds * 10**9 + stamp.nanos == log_time, topic
    log_t = {topic: log for topic, (log, _) in got.items()}
    assert msgs[HAND_STATE]["t_ns"] == log_t[HAND_STATE]
    assert len(msgs[HAND_STATE]["angles"]) == N_ANGLES
    assert msgs[GLOVE]["channels"] == list(range(44)) and msgs[GLOVE]["sequence"] == 7
    assert msgs[LATENCY] == {"elapsed_s": 1.0}
    assert msgs[HEALTH]["stale_dropped"] == {"/glove/raw": 3} and "out_of_order" in msgs[HEALTH]
    image = msgs[DEPTH]
    assert (image.width, image.height, image.encoding) == (160, 120, "16UC1")
    assert image.data == depth[::4, ::4].astype("<u2").tobytes()
    assert msgs[imu_topic].pose.orientation.z == pytest.approx(np.sin(0.2))
    assert msgs[HAND_POSITION].pose.position.x == pytest.approx(0.2)
    entity = msgs[HAND_JOINTS].entities[0]
    assert entity.id == "fused_hand" and len(entity.spheres) == N_JOINTS - 1  # one is NaN
    frames = {tf.child_frame_id: tf for tf in msgs[TF].transforms}
    assert set(frames) == {"imu_head", "cam"}
    assert frames["imu_head"].rotation.z == pytest.approx(np.sin(0.2))
    # The camera origin in G: p_G(hand) - R_G_Sc p_Sc(hand), with R_G_Sc = I here.
    assert frames["cam"].translation.y == pytest.approx(-0.3 - 0.1)


def test_a_client_offering_neither_name_is_refused_with_the_names() -> None:
    logs: list[str] = []
    with LiveServer(port=0, log=logs.append) as server:
        with pytest.raises(InvalidStatus) as info, foxglove_client(server.url, ["x.v2"]):
            pass
        assert info.value.response.status_code == 400
        body = info.value.response.body.decode()
        assert SDK_V1 in body and WEBSOCKET_V1 in body and "x.v2" in body
        assert logs and "refused" in logs[0]
        # A browser opening the address is told what it is for.
        with socket.create_connection(("127.0.0.1", server.port), timeout=2) as sock:
            sock.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            answer = sock.recv(4096)
        assert answer.startswith(b"HTTP/1.1 400") and b"Foxglove WebSocket" in answer
        assert server.connections == {SDK_V1: 0, WEBSOCKET_V1: 0}


def test_messages_older_than_their_channel_s_last_are_not_sent() -> None:
    with LiveServer(port=0) as server, foxglove_client(server.url, [WEBSOCKET_V1]) as client:
        client.wait_for_channels([HAND_STATE])
        client.subscribe(HAND_STATE)
        received: list[int] = []
        for i in range(200):  # the subscription takes effect asynchronously
            server.publish_estimate(_estimate(10**9 + i * 10**7))
            received += [log for _, log, _ in client.receive(1, timeout_s=0.02)]
            if received:
                break
        last = 10**9 + i * 10**7
        server.publish_estimate(_estimate(last - 5 * 10**6))  # a late one: not sent
        server.publish_estimate(_estimate(last))  # the same time again: sent
        server.publish_estimate(_estimate(last + 10**7))
        received += [log for _, log, _ in client.receive(2, timeout_s=2.0)]
    assert received[-2:] == [last, last + 10**7]
    assert server.out_of_order == {HAND_STATE: 1}


# -- the official JavaScript client ----------------------------------------------------------------
JS_PACKAGES = ("@foxglove/ws-protocol@0.8.0", "protobufjs@7.6.6")
"""The official client (which offers only ``foxglove.websocket.v1``) and the protobuf library the
Foxglove app decodes with; installed once into a cache folder outside the repository."""
JS_CLIENT = Path(__file__).with_name("foxglove_js_client.cjs")


@pytest.fixture(scope="module")
def node_client() -> tuple[list[str], Path]:
    """``node`` (with the flags it needs for a WebSocket) and the folder holding the packages."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are needed for the official JavaScript Foxglove client")
    cache_root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    cache = cache_root / "handctl-tests" / ("node-" + "-".join(JS_PACKAGES).replace("/", "_"))
    if not (cache / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        tmp = cache.with_name(f"{cache.name}.{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        done = subprocess.run(
            [npm, "install", "--no-audit", "--no-fund", "--prefix", str(tmp), *JS_PACKAGES],
            capture_output=True,
            text=True,
            timeout=300,
        )
        if done.returncode != 0:
            shutil.rmtree(tmp, ignore_errors=True)
            last = (done.stderr.strip().splitlines() or ["no output"])[-1]
            pytest.skip(f"npm could not install {' '.join(JS_PACKAGES)}: {last}")
        if cache.exists():  # another run installed it meanwhile
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.rename(cache)
    has_ws = subprocess.run(
        [node, "-e", "process.exit(typeof WebSocket === 'function' ? 0 : 1)"], timeout=30
    )
    # Node 20 has the browser WebSocket behind a flag; 22 and later by default.
    return ([node] if has_ws.returncode == 0 else [node, "--experimental-websocket"]), cache


def test_the_official_javascript_client_decodes_every_channel(
    node_client: tuple[list[str], Path],
) -> None:
    node, modules = node_client
    imu_topic = IMU_PREFIX + "head"
    topics = [*CHANNELS, imu_topic]
    depth = np.arange(480 * 640, dtype=np.uint16).reshape(480, 640)
    with LiveServer(port=0, depth_every=1, depth_stride=4) as server:
        _publish_everything(server, 1_000_000_000, depth)  # advertises the IMU's channel
        done = threading.Event()

        def publish() -> None:
            t = 2_000_000_000
            while not done.wait(0.01):
                t += 10**7
                _publish_everything(server, t, depth)

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        try:
            run = subprocess.run(
                [*node, str(JS_CLIENT), str(modules), server.url, *topics],
                capture_output=True,
                text=True,
                timeout=60,
            )
        finally:
            done.set()
            publisher.join(timeout=5)
        connections = server.connections
    assert run.returncode == 0, run.stdout + run.stderr
    out = json.loads(run.stdout)
    assert out["subprotocol"] == WEBSOCKET_V1 and connections[WEBSOCKET_V1] == 1
    assert out["errors"] == []
    assert set(out["messages"]) == set(topics)
    msgs = {t: m["message"] for t, m in out["messages"].items()}
    log_t = {t: int(m["logTime"]) for t, m in out["messages"].items()}
    assert out["channels"][HAND_JOINTS]["schemaName"] == "foxglove.SceneUpdate"
    assert msgs[HAND_STATE]["t_ns"] == log_t[HAND_STATE]
    assert len(msgs[HAND_STATE]["joints_Sc"]) == N_JOINTS
    assert msgs[GLOVE]["sequence"] == 7 and msgs[LATENCY] == {"elapsed_s": 1.0}
    assert msgs[HEALTH]["stale_dropped"] == {"/glove/raw": 3}
    stamp = msgs[DEPTH]["timestamp"]
    assert int(stamp["seconds"]) * 10**9 + int(stamp.get("nanos", 0)) == log_t[DEPTH]
    assert (msgs[DEPTH]["width"], msgs[DEPTH]["height"]) == (160, 120)
    assert msgs[DEPTH]["encoding"] == "16UC1"
    assert msgs[imu_topic]["pose"]["orientation"]["z"] == pytest.approx(np.sin(0.2))
    assert msgs[HAND_POSITION]["pose"]["position"]["x"] == pytest.approx(0.2)
    assert msgs[HAND_JOINTS]["entities"][0]["id"] == "fused_hand"
    assert {tf["child_frame_id"] for tf in msgs[TF]["transforms"]} == {"imu_head", "cam"}
