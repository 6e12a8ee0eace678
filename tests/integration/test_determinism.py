"""Same subject, scenario, seed and duration: the same take; another seed: another take."""

from __future__ import annotations

import hashlib
from pathlib import Path

from mcap.reader import make_reader

from helpers.takes import record

# Timing of the host, not content of the take.
VOLATILE = {("session", "started_at_ns"), ("recording", "wall_s"), ("recording", "queue_peak")}


def content(path: Path) -> tuple[dict[str, str], dict[tuple[str, str], str]]:
    """Per-topic digest of (log time relative to the take's start, payload), and metadata."""
    with path.open("rb") as fh:
        reader = make_reader(fh)
        meta = {(m.name, k): v for m in reader.iter_metadata() for k, v in m.metadata.items()}
        start = int(meta[("session", "started_at_ns")])
        per_topic: dict[str, list[tuple[int, bytes]]] = {}
        for _schema, channel, message in reader.iter_messages():
            per_topic.setdefault(channel.topic, []).append((message.log_time - start, message.data))
    digests = {}
    for topic, items in per_topic.items():
        h = hashlib.sha256()
        for t, data in sorted(items):
            h.update(t.to_bytes(8, "little", signed=True))
            h.update(data)
        digests[topic] = h.hexdigest()
    return digests, {k: v for k, v in meta.items() if k not in VOLATILE}


def test_same_name_and_seed_give_the_same_take(tmp_path: Path) -> None:
    args = ("--scenario", "occlusion", "--subject", "twin", "--seed", "7", "--duration", "3")
    a = content(record(tmp_path / "a.mcap", *args))
    b = content(record(tmp_path / "b.mcap", *args))
    assert a[0] == b[0]
    assert a[1] == b[1]
    c = content(
        record(
            tmp_path / "c.mcap",
            "--scenario",
            "occlusion",
            "--subject",
            "twin",
            "--seed",
            "8",
            "--duration",
            "3",
        )
    )
    changed = [t for t in a[0] if a[0][t] != c[0].get(t)]
    assert "/imu/head" in changed and "/camera/depth/image_raw" in changed
    d = content(
        record(
            tmp_path / "d.mcap",
            "--scenario",
            "occlusion",
            "--subject",
            "other",
            "--seed",
            "7",
            "--duration",
            "3",
        )
    )
    assert d[1][("truth", "segments_m")] != a[1][("truth", "segments_m")]
