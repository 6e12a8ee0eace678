"""Latency bookkeeping: the summary and what each estimate is timed against."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from handctl.devices.base import Reading
from handctl.errors import ShapeError
from handctl.fusion.engine import StreamLatencies
from handctl.live.latency import LatencyStats
from handctl.live.tracker import FusionFeed


def test_latency_stats_match_numpy() -> None:
    rng = np.random.default_rng(4)
    d = rng.gamma(2.0, 0.01, 1000)
    s = LatencyStats.of(d)
    assert s.n == 1000
    assert s.median_s == pytest.approx(np.median(d))
    assert s.p99_s == pytest.approx(np.percentile(d, 99))
    assert s.median_s < s.p99_s <= s.max_s
    assert s.as_dict()["median_ms"] == pytest.approx(np.median(d) * 1e3, abs=1e-3)
    empty = LatencyStats.of([])
    assert empty.n == 0 and empty.as_dict()["p99_ms"] is None
    with pytest.raises(ShapeError):
        LatencyStats.of([[0.1]])
    with pytest.raises(ShapeError):
        LatencyStats.of([np.nan])


class _ScriptedEngine:
    """Returns scripted estimates on given pushes, like the engine after its reorder window."""

    def __init__(self, script: dict[int, list[Any]]) -> None:
        self.setup = SimpleNamespace(
            params=SimpleNamespace(latencies=StreamLatencies()),
            calibration=SimpleNamespace(R_Sh_Sc=np.eye(3)),
        )
        self.ekf = None
        self._script = script
        self._n = 0

    def push(self, topic: str, sample: Any, log_time_ns: int) -> list[Any]:
        self._n += 1
        return self._script.get(self._n, [])

    def flush(self) -> list[Any]:
        return [SimpleNamespace(kind="glove", t_ns=0)]


def test_estimates_are_timed_against_their_newest_input() -> None:
    ms = 1_000_000
    glove_est = SimpleNamespace(kind="glove", t_ns=100 * ms)
    camera_est = SimpleNamespace(kind="camera", t_ns=110 * ms)
    # Pushes: glove @104 ms (capture 100), glove @121 ms (capture 117), IMU @170 -> both out.
    engine = _ScriptedEngine({3: [glove_est, camera_est]})
    clock = iter([180 * ms, 181 * ms])
    feed = FusionFeed(engine, now_ns=lambda: next(clock))  # type: ignore[arg-type]
    feed.push(Reading("/glove/raw", None, 104 * ms))
    feed.push(Reading("/glove/raw", None, 121 * ms))
    feed.push(Reading("/imu/head", None, 170 * ms))
    # Glove estimate: its own reading (log 104 ms); camera estimate: the later of its frame
    # (log 110 + 25 = 135 ms) and the glove reading it was merged with (121 ms).
    assert feed.latency_s == pytest.approx([0.076, 0.046])
    assert feed.capture_latency_s == pytest.approx([0.080, 0.071])
    assert feed.estimate_counts == {"glove": 1, "camera": 1}
    feed.finish()  # the end-of-take flush is counted, not timed
    assert len(feed.latency_s) == 2 and feed.estimate_counts["glove"] == 2
    assert feed.inputs == {"/glove/raw": 2, "/imu/head": 1}
