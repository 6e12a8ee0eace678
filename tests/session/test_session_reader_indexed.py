"""The reader (message indexes, chunks decompressed ahead in a helper thread, bounded and
CRC-checked) gives exactly what the MCAP library's reader gives: same samples, same order, same
windows."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from handctl.errors import SessionFormatError
from handctl.session import topics
from handctl.session.messages import decode
from handctl.session.reader import Sample, SessionReader
from handctl.session.writer import SessionWriter

from helpers.session_factories import write_small_take


def _library(reader: SessionReader, wanted: list[str], start: int | None, end: int | None):
    with reader.path.open("rb") as fh:
        messages = make_reader(fh).iter_messages(
            topics=wanted, log_time_order=True, starting_at=start, ending_before=end
        )
        return [
            Sample(channel.topic, m.log_time, decode(schema.name, m.data, m.log_time))
            for schema, channel, m in messages
        ]


def _same(a: list[Sample], b: list[Sample]) -> None:
    assert [(s.topic, s.log_time_ns) for s in a] == [(s.topic, s.log_time_ns) for s in b]
    assert all(x.value == y.value for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_indexed_path_matches_the_library_reader(tmp_path: Path, compression: str) -> None:
    path = tmp_path / "take.mcap"
    rng = np.random.default_rng(3)
    streams = write_small_take(path, rng, chunk_size=3000)
    if compression == "none":
        # Rewrite the same samples uncompressed.
        other = tmp_path / "plain.mcap"
        merged = sorted(
            ((t, topic, s) for topic, items in streams.items() for t, s in items),
            key=lambda x: x[0],
        )
        with SessionWriter(other, chunk_size=3000, compression="none") as writer:
            for t, topic, sample in merged:
                writer.write(topic, sample, t)
        path = other
    everything = [topics.IMU_HEAD, topics.IMU_FOREARM, topics.GLOVE_RAW, topics.DEPTH_IMAGE]
    with SessionReader(path) as reader:
        assert len(reader._summary.chunk_indexes) > 20
        _same(list(reader.samples()), _library(reader, everything, None, None))
        for wanted in ([topics.DEPTH_IMAGE], [topics.IMU_FOREARM, topics.GLOVE_RAW]):
            _same(list(reader.samples(wanted)), _library(reader, wanted, None, None))
        start, end = 1_400_000_000, 2_100_000_000
        window = list(reader.samples(everything, start, end))
        assert window and all(start <= s.log_time_ns < end for s in window)
        _same(window, _library(reader, everything, start, end))
        assert list(reader.samples(everything, 10**18, None)) == []
    n = sum(len(v) for v in streams.values())
    with SessionReader(path) as reader:
        assert len(list(reader.samples())) == n


def test_an_abandoned_iteration_leaves_no_reading_thread(tmp_path: Path) -> None:
    path = tmp_path / "take.mcap"
    write_small_take(path, np.random.default_rng(4), chunk_size=2048)
    with SessionReader(path) as reader:
        it = reader.samples([topics.DEPTH_IMAGE])
        first = next(it)
        assert first.topic == topics.DEPTH_IMAGE
        it.close()
    assert not [t for t in threading.enumerate() if t.name.startswith("handctl-read")]


def test_a_corrupt_chunk_is_a_session_format_error(tmp_path: Path) -> None:
    path = tmp_path / "take.mcap"
    write_small_take(path, np.random.default_rng(5), chunk_size=2048)
    with SessionReader(path) as reader:
        chunk = reader._summary.chunk_indexes[3]
        start = chunk.chunk_start_offset + chunk.chunk_length - chunk.compressed_size
    data = bytearray(path.read_bytes())
    data[start : start + chunk.compressed_size] = bytes(chunk.compressed_size)
    path.write_bytes(bytes(data))
    with SessionReader(path) as reader, pytest.raises(SessionFormatError, match=path.name):
        list(reader.samples())
