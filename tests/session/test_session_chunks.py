"""Chunk layout of the session writer: each image topic in chunks of its own, the other topics
together, so that reading the small streams decompresses no image."""

from __future__ import annotations

import itertools
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from handctl.session import topics
from handctl.session.reader import SessionReader
from handctl.session.recover import recover
from handctl.session.samples import (
    CameraInfoSample,
    ColorImage,
    DepthImage,
    GloveSample,
    SampleValue,
)
from handctl.session.writer import SessionWriter

from helpers.session_factories import NS, imu_stream

IMAGE_TOPICS = {topics.DEPTH_IMAGE, topics.COLOR_IMAGE}


def _write_take(path: Path, *, chunk_size: int) -> list[tuple[int, str, SampleValue]]:
    """2 s of depth (with its camera_info) and colour at 30 Hz, two IMUs at 100 Hz, glove at
    60 Hz; returns what was written as (log time, topic, sample) in write (= log-time) order.

    Log times tie across chunk series: the head IMU and the glove, written before a depth frame
    at the same time, and the camera_info written after it."""
    rng = np.random.default_rng(8)
    frames = [NS + i * NS // 30 for i in range(60)]
    K = np.array([[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]])
    streams: dict[str, list[tuple[int, SampleValue]]] = {
        topics.IMU_HEAD: list(imu_stream(rng, 200, NS, NS // 100)),
        topics.IMU_FOREARM: list(imu_stream(rng, 200, NS + 3_000_000, NS // 100)),
        topics.GLOVE_RAW: [
            (t, GloveSample(t, "glove", i, rng.normal(size=44).astype(np.float32)))
            for i, t in enumerate(NS + i * NS // 60 for i in range(120))
        ],
        topics.DEPTH_IMAGE: [
            (t, DepthImage(t, "Sc", rng.integers(0, 3000, (24, 32), dtype=np.uint16)))
            for t in frames
        ],
        topics.DEPTH_INFO: [(t, CameraInfoSample(t, "Sc", 32, 24, K, np.zeros(5))) for t in frames],
        topics.COLOR_IMAGE: [
            (t + 1_000, ColorImage(t, "Sc", rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)))
            for t in frames
        ],
    }
    merged = sorted(
        ((t, topic, s) for topic, items in streams.items() for t, s in items), key=lambda x: x[0]
    )
    with SessionWriter(path, chunk_size=chunk_size) as writer:
        for t, topic, sample in merged:
            writer.write(topic, sample, t)
    return merged


def _chunk_topics(path: Path) -> list[set[str]]:
    """The topics of each chunk, from the chunk indexes as the MCAP library reads them."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    by_id = {c.id: c.topic for c in summary.channels.values()}
    return [{by_id[k] for k in c.message_index_offsets} for c in summary.chunk_indexes]


@pytest.mark.parametrize("chunk_size", [1000, 256 * 1024])
def test_each_image_topic_has_chunks_of_its_own(tmp_path: Path, chunk_size: int) -> None:
    path = tmp_path / "take.mcap"
    merged = _write_take(path, chunk_size=chunk_size)
    chunks = _chunk_topics(path)
    for chunk in chunks:
        assert len(chunk) == 1 or not chunk & IMAGE_TOPICS, chunk
    covered = set().union(*chunks)
    assert covered == {topic for _, topic, _ in merged}
    # Both series are split at the chunk size: small chunks give one image per chunk.
    if chunk_size == 1000:
        assert sum(chunk == {topics.DEPTH_IMAGE} for chunk in chunks) == 60
    # Every message comes back from the MCAP library in log-time order, as written.
    with path.open("rb") as f:
        read = [(m.log_time, c.topic) for _, c, m in make_reader(f).iter_messages()]
    assert read == [(t, topic) for t, topic, _ in merged]


def test_reading_small_topics_decompresses_no_image(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "take.mcap"
    merged = _write_take(path, chunk_size=4096)
    with SessionReader(path) as reader:
        summary = reader._summary
        assert summary is not None
        image_ids = {c.id for c in summary.channels.values() if c.topic in IMAGE_TOPICS}
        read_chunks = []
        original = SessionReader._read_chunk

        def counting(self: SessionReader, chunk, fd: int) -> bytes:
            read_chunks.append(chunk)
            return original(self, chunk, fd)

        monkeypatch.setattr(SessionReader, "_read_chunk", counting)
        wanted = [topics.IMU_HEAD, topics.IMU_FOREARM, topics.GLOVE_RAW, topics.DEPTH_INFO]
        got = [(s.log_time_ns, s.topic) for s in reader.samples(wanted)]
    assert got == [(t, topic) for t, topic, _ in merged if topic in wanted]
    assert read_chunks and not any(image_ids & c.message_index_offsets.keys() for c in read_chunks)
    images = sum(len(c.message_index_offsets.keys() & image_ids) > 0 for c in summary.chunk_indexes)
    assert images > 0


def test_every_series_is_flushed_on_time(tmp_path: Path) -> None:
    """The flush timer writes every series' open batch, not only the shared one: with no
    further writes, what a killed recorder leaves soon holds the image and the IMU sample."""
    path = tmp_path / "live.mcap"
    writer = SessionWriter(path, flush_interval_s=0.05).open()
    found: dict[str, int] = {}
    try:
        (t, imu), *_ = imu_stream(np.random.default_rng(1), 1, NS, NS // 100)
        writer.write(topics.IMU_HEAD, imu, t)
        depth = DepthImage(NS, "Sc", np.ones((24, 32), dtype=np.uint16))
        writer.write(topics.DEPTH_IMAGE, depth, NS + 1)
        assert writer.message_count == 2
        deadline = time.monotonic() + 10.0  # the interval is 0.05 s; slack for a loaded machine
        for attempt in itertools.count():
            copy, fixed = tmp_path / f"copy{attempt}.mcap", tmp_path / f"fixed{attempt}.mcap"
            shutil.copyfile(path, copy)  # what a killed recorder would leave now
            found = recover(copy, fixed).messages
            if len(found) == 2 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
    finally:
        writer.close()
    assert found == {topics.IMU_HEAD: 1, topics.DEPTH_IMAGE: 1}
