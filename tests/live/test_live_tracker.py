"""The live tracker on the simulated rig, paced in real time, with a Foxglove client attached."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import numpy as np
import pytest

from handctl.config.rig import load_rig
from handctl.errors import ConfigError
from handctl.fusion import engine as engine_module
from handctl.fusion import setup as fusion_setup
from handctl.live.server import (
    CHANNELS,
    HAND_JOINTS,
    HAND_STATE,
    HEALTH,
    IMU_PREFIX,
    LATENCY,
    TF,
    LiveServer,
)
from handctl.live.tracker import LiveTracker, TrackerOptions, TrackerReport
from handctl.session.topics import DEPTH_IMAGE, GLOVE_RAW

from helpers.foxglove_client import WEBSOCKET_V1, decode, foxglove_client

DURATION_S = 4.0
GLOVE_HZ = 60.0


@pytest.fixture(scope="module")
def live_run() -> dict[str, Any]:
    """One real-time run on the simulated rig (hand in view) with a subscribed client."""
    mp = pytest.MonkeyPatch()
    pushed: set[str] = set()
    records_seen: list[dict[str, Any]] = []
    real_push = engine_module.FusionEngine.push
    real_build = fusion_setup.build_live_setup

    def spy_push(self: Any, topic: str, sample: Any, log_time_ns: int) -> Any:
        pushed.add(topic)
        return real_push(self, topic, sample, log_time_ns)

    def spy_build(records: Any, *args: Any, **kwargs: Any) -> Any:
        records_seen.append(dict(records))
        return real_build(records, *args, **kwargs)

    mp.setattr(engine_module.FusionEngine, "push", spy_push)
    mp.setattr(fusion_setup, "build_live_setup", spy_build)
    rig = load_rig(None, [f"recorder.duration_s={DURATION_S}", "sim.scenario='free'"])
    server = LiveServer(port=0).start()
    out: dict[str, Any] = {"messages": [], "channels": {}}

    topics = [*CHANNELS, IMU_PREFIX + "head", IMU_PREFIX + "forearm"]

    def client() -> None:
        with foxglove_client(server.url, [WEBSOCKET_V1]) as c:
            out["subprotocol"] = c.subprotocol
            c.wait_for_channels(topics, timeout_s=30)
            out["channels"] = dict(c.channels)
            for topic in topics:
                c.subscribe(topic)
            out["messages"] = c.receive(100_000, timeout_s=DURATION_S + 8)

    thread = threading.Thread(target=client, daemon=True)
    thread.start()
    try:
        options = TrackerOptions(keep_estimates=True)
        tracker = LiveTracker(rig, None, publisher=server, options=options)
        report = tracker.run()
        thread.join(timeout=15)
    finally:
        server.stop()
        mp.undo()
    out.update(report=report, pushed=pushed, records=records_seen, url=server.url)
    return out


def test_every_reading_is_fused_or_counted_as_shed(live_run: dict[str, Any]) -> None:
    report: TrackerReport = live_run["report"]
    assert report.duration_s == pytest.approx(DURATION_S, abs=0.3)
    assert report.take_wall_s is not None and report.take_wall_s < DURATION_S + 2.0
    recorded = report.recording.messages if report.recording is not None else {}
    assert recorded[GLOVE_RAW] == pytest.approx(GLOVE_HZ * DURATION_S, rel=0.05)
    # Nothing lost on the queue; whatever fusion did not take is counted, per topic (on a loaded
    # machine, as stale or as a skipped depth frame; on an idle one nothing but depth frames).
    assert report.dropped == 0
    for topic, n in recorded.items():
        if topic.startswith("/truth/"):
            continue
        skipped = report.depth_skipped if topic == DEPTH_IMAGE else 0
        shed = report.stale_dropped.get(topic, 0) + skipped
        assert report.inputs.get(topic, 0) + shed == n, topic
    # One glove estimate per glove reading fused, once all IMUs have reported (the first ms);
    # fewer when IMU readings were shed.
    assert 0 < report.estimates["glove"] <= report.inputs[GLOVE_RAW]
    if not report.stale_dropped:
        assert report.estimates["glove"] == pytest.approx(report.inputs[GLOVE_RAW], abs=10)
    if report.inputs.get(DEPTH_IMAGE, 0) > 3:  # none when the simulated camera lags the take
        assert report.estimates["camera"] > 0


def test_latency_is_measured_and_bounded_below_by_the_reorder_window(
    live_run: dict[str, Any],
) -> None:
    report: TrackerReport = live_run["report"]
    lat = report.latency
    assert lat.n == pytest.approx(sum(report.estimates.values()), abs=20)
    # An estimate cannot leave the engine before the reorder window has passed after its
    # capture, nor be older than the whole take.
    window = TrackerOptions().reorder_window_s
    assert report.capture_latency.median_s >= window
    assert lat.median_s >= window - 0.004 - 0.002  # less the glove's latency, some jitter
    # Readings older than the budget are shed (but the newest of each stream); an estimate is
    # later than that by the reorder window and the work of the pushes until it completes (much
    # more on a loaded machine than on an idle one).
    budget = TrackerOptions().max_lag_s
    assert lat.median_s <= lat.p99_s < budget + window + 0.5
    assert report.capture_latency.median_s > lat.median_s


def test_no_truth_reaches_the_engine_or_the_setup(live_run: dict[str, Any]) -> None:
    report: TrackerReport = live_run["report"]
    assert report.truth_dropped > 0  # the simulated rig does write truth
    assert live_run["pushed"], "the engine was fed"
    assert not any(t.startswith("/truth") for t in live_run["pushed"])
    (records,) = live_run["records"]
    assert "truth" not in records and "trunk" in records
    assert report.sources is not None and report.sources.trunk == "session record"


def test_client_receives_fused_hand_messages(live_run: dict[str, Any]) -> None:
    assert live_run["url"].startswith("ws://127.0.0.1:")
    assert live_run["subprotocol"] == WEBSOCKET_V1
    channels = live_run["channels"]
    assert channels[HAND_STATE]["encoding"] == "json"
    assert channels[HAND_JOINTS]["schemaName"] == "foxglove.SceneUpdate"
    by_topic: dict[str, list[tuple[int, bytes]]] = {}
    for topic, log_time, payload in live_run["messages"]:
        by_topic.setdefault(topic, []).append((log_time, payload))
    states = [json.loads(p) for _, p in by_topic.get(HAND_STATE, [])]
    assert len(states) >= 10
    # What the client got is what the tracker estimated (the first ones may precede the
    # subscription).
    estimated = {int(e.t_ns) for e in live_run["report"].estimate_list}
    assert {s["t_ns"] for s in states} <= estimated
    for s in states:
        assert s["kind"] in ("camera", "glove")
        joints = np.array(s["joints_Sc"], dtype=float)
        assert joints.shape == (23, 3)
        assert np.isfinite(joints).all()
        # A hand in front of a head camera: tens of centimetres away along the optical axis.
        assert 0.1 < joints[:, 2].mean() < 1.5
        assert len(s["angles"]) == 21 and len(s["alpha"]) == 23
    kinds = {s["kind"] for s in states}
    assert "glove" in kinds
    if live_run["report"].estimates["camera"]:
        assert "camera" in kinds
    # Capture order, but for a reading that reached the host later than the reorder window
    # allows (a loaded machine), which the engine folds in late.
    times = np.array([s["t_ns"] for s in states])
    assert np.mean(np.diff(times) < 0) < 0.05
    scenes = by_topic.get(HAND_JOINTS, [])
    assert scenes and all(b"fused_hand" in p for _, p in scenes)
    status = [json.loads(p) for _, p in by_topic.get(LATENCY, [])]
    # (a status interval without an estimate, on a loaded machine, has no latency figure)
    assert status and any((st["latency_ms_median"] or 0) > 0 for st in status)


def test_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="reorder_window_s"):
        TrackerOptions(reorder_window_s=-0.1)
    with pytest.raises(ConfigError, match="queue_size"):
        TrackerOptions(queue_size=0)
    with pytest.raises(ConfigError, match="merge must be one of"):
        TrackerOptions(merge="median")


def test_every_channel_keeps_one_time_policy(live_run: dict[str, Any]) -> None:
    """Message times never go backwards per channel, and each message's header stamp is its
    log time: the acquisition time of the data it describes."""
    channels = live_run["channels"]
    by_topic: dict[str, list[tuple[int, Any]]] = {}
    for topic, log_time, payload in live_run["messages"]:
        by_topic.setdefault(topic, []).append((log_time, decode(channels[topic], payload)))
    assert {TF, HAND_STATE, IMU_PREFIX + "head", "/live/glove", HEALTH} <= set(by_topic)
    for topic, msgs in by_topic.items():
        times = np.array([t for t, _ in msgs])
        assert (np.diff(times) >= 0).all(), topic
        for log_time, msg in msgs:
            if isinstance(msg, dict):
                stamp = msg.get("t_ns")
            elif topic == TF:
                stamp = {tf.timestamp.seconds * 10**9 + tf.timestamp.nanos for tf in msg.transforms}
                assert len(stamp) == 1, stamp
                (stamp,) = stamp
            else:
                ts = getattr(msg, "timestamp", None) or msg.entities[0].timestamp
                stamp = ts.seconds * 10**9 + ts.nanos
            assert stamp is None or stamp == log_time, topic
    # /tf carries the IMU frames and the camera frame at the fused estimates' capture times.
    tf_frames = {tf.child_frame_id for _, m in by_topic[TF] for tf in m.transforms}
    assert {"imu_head", "imu_forearm", "camera_depth_optical_frame"} <= tf_frames
    estimate_times = {int(e.t_ns) for e in live_run["report"].estimate_list}
    assert {t for t, _ in by_topic[TF]} <= estimate_times
    # An input is stamped at its capture time: its log time less its stream's latency.
    report: TrackerReport = live_run["report"]
    glove = by_topic["/live/glove"]
    assert len(glove) > 20 and report.inputs["/glove/raw"] >= len(glove)


def _slow_push(extra_s: float) -> Any:
    """An engine push that costs ``extra_s`` seconds more, as under a CPU hog."""
    real_push = engine_module.FusionEngine.push

    def push(engine: Any, *args: Any) -> Any:
        time.sleep(extra_s)
        return real_push(engine, *args)

    return push


class _Collector:
    """A publisher that keeps what it is given."""

    def __init__(self) -> None:
        self.health: list[dict[str, Any]] = []
        self.status: list[dict[str, Any]] = []

    def publish_input(self, topic: str, sample: Any, t_ns: int) -> None:
        return None

    def publish_estimate(self, estimate: Any, **kwargs: Any) -> None:
        return None

    def publish_status(self, status: dict[str, Any], t_ns: int) -> None:
        self.status.append(status)

    def publish_health(self, health: dict[str, Any], t_ns: int) -> None:
        self.health.append(health)


def test_when_fusion_cannot_keep_up_it_sheds_stale_readings_and_stays_live(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # 4 ms more per push: about 1.6 s of work per second of input (400 readings/s).
    monkeypatch.setattr(engine_module.FusionEngine, "push", _slow_push(0.004))
    duration, budget = 4.0, 0.2
    rig = load_rig(None, [f"recorder.duration_s={duration}", "sim.scenario='free'"])
    collector = _Collector()
    options = TrackerOptions(keep_estimates=True, max_lag_s=budget, status_interval_s=0.5)
    report = LiveTracker(rig, None, publisher=collector, options=options).run()
    stale = sum(report.stale_dropped.values())
    assert stale > 0.1 * sum(report.inputs.values())
    assert report.dropped == 0  # shed before the queue could fill
    # Never further behind than the budget, plus the reorder window and the pushes' work.
    assert report.latency.p99_s < budget + 0.05 + 0.5
    # The fused pose keeps coming, over the whole take, at a lower rate.
    t = np.array([e.t_ns for e in report.estimate_list]) * 1e-9
    assert len(t) > 2 * duration
    assert np.diff(np.sort(t)).max() < 1.0
    assert report.take_wall_s is not None and report.take_wall_s < duration + 2.0
    # Said on /live/health, with the counts.
    assert collector.health and collector.health[-1]["budget_ms"] == budget * 1e3
    assert sum(collector.health[-1]["stale_dropped"].values()) > 0
    assert set(collector.health[-1]["devices"]) >= {"glove", "imu_head", "depth_camera"}
    assert collector.status[-1]["stale_dropped"] > 0
    assert report.as_dict()["stale_dropped_total"] == stale


class _SlowNetwork:
    """The shipped depth estimator, ``delay_s`` slower a call, noting the thread it runs in."""

    def __init__(self, delay_s: float) -> None:
        from handctl.perception.estimator import DepthPoseEstimator

        self.inner = DepthPoseEstimator.load(None)
        self.delay_s = delay_s
        self.threads: set[str] = set()

    def estimate_batch(self, frames: Any, intrinsics: Any) -> Any:
        self.threads.add(threading.current_thread().name)
        time.sleep(self.delay_s)
        return self.inner.estimate_batch(frames, intrinsics)


def test_the_network_runs_beside_the_fusion_thread_and_skips_frames_while_busy() -> None:
    # A network three frame intervals slow: it runs in the engine's helper thread, frames that
    # come while it works are skipped, and the glove and IMU streams stay live meanwhile.
    duration = 4.0
    rig = load_rig(None, [f"recorder.duration_s={duration}", "sim.scenario='free'"])
    network = _SlowNetwork(0.1)
    options = TrackerOptions(keep_estimates=True)
    report = LiveTracker(rig, None, depth_estimator=network, options=options).run()
    recorded = report.recording.messages if report.recording is not None else {}
    stale = sum(report.stale_dropped.values())
    if not network.threads or stale > 0.2 * sum(recorded.values()):
        pytest.skip(
            f"fusion could not keep up on this machine ({stale} readings stale, "
            f"{len(network.threads)} network threads used): the busy-network path is not reached"
        )
    assert all(n.startswith("handctl-fusion") for n in network.threads), network.threads
    assert report.estimates["camera"] > 0
    assert report.depth_skipped > 0  # frames that came while the network was busy
    # Readings after a frame wait for its pose (capture order), about 0.1 s, not more.
    assert report.latency.median_s < 0.05 + 0.1 + 0.15
    assert report.estimates["glove"] > 0.5 * report.inputs[GLOVE_RAW]
