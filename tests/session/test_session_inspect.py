"""summarize() and the topic-name helpers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.errors import SessionFormatError
from handctl.session import topics
from handctl.session.inspect import summarize
from handctl.session.samples import TextSample
from handctl.session.writer import SessionWriter

from helpers.session_factories import NS, imu_stream


def test_summary_reports_rates_gaps_and_metadata(tmp_path: Path) -> None:
    rng = np.random.default_rng(12)
    path = tmp_path / "s.mcap"
    imu = imu_stream(rng, 201, NS, NS // 100)  # 100 Hz for exactly 2 s
    del imu[100:105]  # a 60 ms gap in the middle
    with SessionWriter(path, chunk_size=4096) as writer:
        writer.add_metadata("subject", {"id": "s07"})
        for t, s in imu:
            writer.write(topics.IMU_FOREARM, s, t)
        writer.write(topics.TRUTH_PHASE, TextSample(NS + NS // 2, "free"), NS + NS // 2)
    summary = summarize(path).to_dict()
    assert set(summary) == {"duration_s", "topics", "metadata"}
    assert summary["duration_s"] == pytest.approx(2.0)
    forearm = summary["topics"][topics.IMU_FOREARM]
    assert set(forearm) == {"type", "count", "rate_hz", "max_gap_s"}
    assert forearm["type"] == "sensor_msgs/msg/Imu"
    assert forearm["count"] == 196
    assert forearm["rate_hz"] == pytest.approx(195 / 2.0)
    assert forearm["max_gap_s"] == pytest.approx(0.06)
    phase = summary["topics"][topics.TRUTH_PHASE]
    assert phase == {"type": "std_msgs/msg/String", "count": 1, "rate_hz": 0.0, "max_gap_s": 0.0}
    assert summary["metadata"] == {"subject": {"id": "s07"}}


def test_summary_of_an_empty_session(tmp_path: Path) -> None:
    path = tmp_path / "empty.mcap"
    with SessionWriter(path):
        pass
    assert summarize(path).to_dict() == {"duration_s": 0.0, "topics": {}, "metadata": {}}


def test_summary_refuses_non_sessions(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("not a session")
    with pytest.raises(SessionFormatError, match=r"notes\.txt is not an MCAP file"):
        summarize(path)


def test_topic_helpers() -> None:
    assert topics.is_truth_topic(topics.TRUTH_PHASE)
    assert topics.is_truth_topic("/truth")
    assert all(topics.is_truth_topic(t) for t in topics.TRUTH_IMU_TOPICS.values())
    assert not topics.is_truth_topic("/truthy/thing")
    assert not any(topics.is_truth_topic(t) for t in topics.IMU_TOPICS.values())
    assert not topics.is_truth_topic(topics.DEPTH_IMAGE)
    standard = [v for k, v in vars(topics).items() if k.isupper() and isinstance(v, str)]
    prefixes = (topics.TRUTH_PREFIX, topics.FUSION_PREFIX)
    assert all(topics.is_valid_topic(t) for t in standard if t not in prefixes)
    for bad in ("imu/head", "/imu/", "/imu//head", "/1imu", "/imu head", ""):
        assert not topics.is_valid_topic(bad), bad
