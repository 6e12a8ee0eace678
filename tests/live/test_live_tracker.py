"""The live tracker on the simulated rig, paced in real time, with a Foxglove client attached."""

from __future__ import annotations

import json
import threading
from typing import Any

import numpy as np
import pytest
from live_foxglove_client import foxglove_client

from handctl.config.rig import load_rig
from handctl.errors import ConfigError
from handctl.fusion import engine as engine_module
from handctl.fusion import setup as fusion_setup
from handctl.live.server import HAND_JOINTS, HAND_STATE, LATENCY, LiveServer
from handctl.live.tracker import LiveTracker, TrackerOptions, TrackerReport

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

    def client() -> None:
        with foxglove_client(server.url) as c:
            out["subprotocol"] = c.subprotocol
            c.wait_for_channels([HAND_STATE, HAND_JOINTS, LATENCY])
            out["channels"] = dict(c.channels)
            for topic in (HAND_STATE, HAND_JOINTS, LATENCY):
                c.subscribe(topic)
            out["messages"] = c.receive(400, timeout_s=DURATION_S + 8)

    thread = threading.Thread(target=client, daemon=True)
    thread.start()
    try:
        tracker = LiveTracker(
            rig, None, publisher=server, options=TrackerOptions(keep_estimates=True)
        )
        report = tracker.run()
        thread.join(timeout=15)
    finally:
        server.stop()
        mp.undo()
    out.update(report=report, pushed=pushed, records=records_seen, url=server.url)
    return out


def test_tracker_keeps_up_in_real_time(live_run: dict[str, Any]) -> None:
    report: TrackerReport = live_run["report"]
    assert report.duration_s == pytest.approx(DURATION_S, abs=0.3)
    rates = report.rates_hz
    assert rates["/glove/raw"] == pytest.approx(GLOVE_HZ, rel=0.05)
    # One glove estimate per glove reading once all IMUs have reported (the first few ms).
    assert rates["fused_glove"] == pytest.approx(rates["/glove/raw"], rel=0.05)
    assert report.estimates["camera"] > 0
    # Nothing lost and no growing queue: the backlog stays within a fraction of a second.
    assert report.dropped == 0
    assert report.max_backlog < 0.5 * sum(r for k, r in rates.items() if not k.startswith("fused"))
    assert report.realtime_margin < 1.0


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
    assert lat.median_s <= lat.p99_s < 1.0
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
    assert live_run["subprotocol"] in ("foxglove.sdk.v1", "foxglove.websocket.v1")
    channels = live_run["channels"]
    assert channels[HAND_STATE]["encoding"] == "json"
    assert channels[HAND_JOINTS]["schemaName"] == "foxglove.SceneUpdate"
    by_topic: dict[str, list[tuple[int, bytes]]] = {}
    for topic, log_time, payload in live_run["messages"]:
        by_topic.setdefault(topic, []).append((log_time, payload))
    states = [json.loads(p) for _, p in by_topic.get(HAND_STATE, [])]
    assert len(states) > 20
    for s in states:
        assert s["kind"] in ("camera", "glove")
        joints = np.array(s["joints_Sc"], dtype=float)
        assert joints.shape == (23, 3)
        assert np.isfinite(joints).all()
        # A hand in front of a head camera: tens of centimetres away along the optical axis.
        assert 0.1 < joints[:, 2].mean() < 1.5
        assert len(s["angles"]) == 21 and len(s["alpha"]) == 23
    kinds = {s["kind"] for s in states}
    assert kinds == {"camera", "glove"}
    # Capture order, but for a reading that reached the host later than the reorder window
    # allows (a loaded machine), which the engine folds in late.
    times = np.array([s["t_ns"] for s in states])
    assert np.mean(np.diff(times) < 0) < 0.05
    scenes = by_topic.get(HAND_JOINTS, [])
    assert scenes and all(b"fused_hand" in p for _, p in scenes)
    status = [json.loads(p) for _, p in by_topic.get(LATENCY, [])]
    assert status and status[-1]["latency_ms_median"] > 0


def test_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="reorder_window_s"):
        TrackerOptions(reorder_window_s=-0.1)
    with pytest.raises(ConfigError, match="queue_size"):
        TrackerOptions(queue_size=0)
    with pytest.raises(ConfigError, match="merge must be one of"):
        TrackerOptions(merge="median")
