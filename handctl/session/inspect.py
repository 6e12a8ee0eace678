"""A quick summary of a session file: duration, per-topic type, count, rate and largest gap.

Everything comes from the file's indexes (no message is decompressed), so it is fast even for
long takes. The CLI (``handctl inspect``) prints it as a table or as JSON.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handctl.session.reader import SessionReader

__all__ = ["SessionSummary", "TopicSummary", "summarize"]


@dataclass(frozen=True, slots=True)
class TopicSummary:
    """Statistics of one topic.

    Attributes
    ----------
    type : str
        ROS type name.
    count : int
        Messages.
    rate_hz : float
        ``(count - 1) / (last - first)`` over log times, Hz; 0.0 for fewer than two messages
        or a zero span.
    max_gap_s : float
        Largest interval between consecutive log times, s; 0.0 for fewer than two messages.
    """

    type: str
    count: int
    rate_hz: float
    max_gap_s: float


@dataclass(frozen=True, slots=True)
class SessionSummary:
    """Summary of one session file.

    Attributes
    ----------
    path : Path
        The file.
    duration_s : float
        Last minus first log time over all topics, s (0.0 when empty).
    topics : dict of str to TopicSummary
        Per topic, in file order.
    metadata : dict of str to dict of str to str
        Every metadata record.
    """

    path: Path
    duration_s: float
    topics: dict[str, TopicSummary] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """``{"duration_s", "topics": {topic: {type, count, rate_hz, max_gap_s}}, "metadata"}``."""
        return {
            "duration_s": self.duration_s,
            "topics": {
                topic: {
                    "type": t.type,
                    "count": t.count,
                    "rate_hz": t.rate_hz,
                    "max_gap_s": t.max_gap_s,
                }
                for topic, t in self.topics.items()
            },
            "metadata": {name: dict(values) for name, values in self.metadata.items()},
        }


def summarize(path: str | os.PathLike[str]) -> SessionSummary:
    """Summarise a session file.

    Raises
    ------
    SessionFormatError
        The file is missing, not MCAP or truncated (see :class:`SessionReader`).
    """
    with SessionReader(path) as reader:
        infos = reader.topics()
        topics: dict[str, TopicSummary] = {}
        firsts: list[int] = []
        lasts: list[int] = []
        for topic, info in infos.items():
            times = reader.log_times(topic)
            rate = gap = 0.0
            if times.size >= 2:
                gaps = np.diff(times)
                span = int(times[-1] - times[0])
                rate = (times.size - 1) / (span / 1e9) if span > 0 else 0.0
                gap = float(gaps.max()) / 1e9
            if times.size:
                firsts.append(int(times[0]))
                lasts.append(int(times[-1]))
            topics[topic] = TopicSummary(
                type=info.message_type, count=info.count, rate_hz=rate, max_gap_s=gap
            )
        duration = (max(lasts) - min(firsts)) / 1e9 if firsts else 0.0
        return SessionSummary(
            path=Path(path), duration_s=duration, topics=topics, metadata=reader.metadata()
        )
