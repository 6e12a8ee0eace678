"""Bounded chunk decompression: the output never exceeds what the chunk record states (plus one
byte), whatever the compressed frame claims; the cap, the CRC and the sizes are checked."""

from __future__ import annotations

import zlib
from pathlib import Path

import lz4.frame
import numpy as np
import pytest
import zstandard

from handctl.errors import ConfigError, SessionFormatError, SessionWarning
from handctl.session import topics
from handctl.session.reader import SessionReader
from handctl.session.records import (
    MAX_CHUNK_ENV,
    decompress_chunk,
    iter_records,
    max_chunk_bytes,
)

from helpers.hostile import restated, write_take

RAW = bytes(range(256)) * 64
BIG = 64 << 20  # what a small frame inflates to


def _zstd(data: bytes) -> bytes:
    return zstandard.ZstdCompressor(write_checksum=True).compress(data)


@pytest.mark.parametrize("compress", [_zstd, lz4.frame.compress, bytes])
def test_a_chunk_reads_back_with_its_crc(compress) -> None:
    name = {bytes: ""}.get(compress, "zstd" if compress is _zstd else "lz4")
    out = decompress_chunk(name, compress(RAW), len(RAW), zlib.crc32(RAW), limit=1 << 20)
    assert out == RAW


@pytest.mark.parametrize("name", ["zstd", "lz4"])
def test_a_frame_inflating_past_its_stated_size_is_refused_without_inflating(name: str) -> None:
    frame = _zstd(bytes(BIG)) if name == "zstd" else lz4.frame.compress(bytes(BIG))
    with pytest.raises(SessionFormatError, match="more bytes than"):
        decompress_chunk(name, frame, 1000, 0, limit=1 << 30)


@pytest.mark.parametrize("name", ["zstd", "lz4"])
def test_a_frame_shorter_than_stated_is_refused(name: str) -> None:
    frame = _zstd(RAW) if name == "zstd" else lz4.frame.compress(RAW)
    with pytest.raises(SessionFormatError, match="fewer bytes"):
        decompress_chunk(name, frame, len(RAW) + 10, 0, limit=1 << 20)


def test_cap_crc_and_compression_are_checked() -> None:
    with pytest.raises(SessionFormatError, match="cap"):
        decompress_chunk("", RAW, 2 << 20, 0, limit=1 << 20)
    with pytest.raises(SessionFormatError, match="CRC"):
        decompress_chunk("", RAW, len(RAW), zlib.crc32(RAW) ^ 1, limit=1 << 20)
    with pytest.raises(SessionFormatError, match="compression"):
        decompress_chunk("brotli", RAW, len(RAW), 0, limit=1 << 20)
    damaged = bytearray(_zstd(RAW))
    damaged[len(damaged) // 2] ^= 0xFF
    with pytest.raises(SessionFormatError):
        decompress_chunk("zstd", bytes(damaged), len(RAW), 0, limit=1 << 20)


def test_records_past_their_end_are_refused() -> None:
    record = bytes([5]) + (100).to_bytes(8, "little") + bytes(50)
    with pytest.raises(SessionFormatError, match="past its end"):
        list(iter_records(record, 0, len(record)))
    assert list(iter_records(record[:9] + bytes(100), 0, 109)) == [(5, 9, 109)]


def test_the_cap_comes_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(MAX_CHUNK_ENV, "3")
    assert max_chunk_bytes() == 3 << 20
    for bad in ("0", "-1", "lots", "1e3"):
        monkeypatch.setenv(MAX_CHUNK_ENV, bad)
        with pytest.raises(ConfigError, match=MAX_CHUNK_ENV):
            max_chunk_bytes()


def test_a_chunk_over_the_cap_is_skipped_with_one_warning(tmp_path: Path) -> None:
    rng = np.random.default_rng(21)
    good = write_take(tmp_path / "good.mcap", np.random.default_rng(21))
    bad = restated(tmp_path / "bad.mcap", rng, "uncompressed_size")
    with SessionReader(good) as reader:
        total = sum(i.count for i in reader.topics().values())
    with pytest.warns(SessionWarning, match="skipped 1 chunk") as record, SessionReader(bad) as r:
        kept = sum(i.count for i in r.topics().values())
        samples = list(r.samples())
    assert len(record) == 1
    assert 0 < total - kept <= 12 and len(samples) == kept
    with SessionReader(bad) as reader, pytest.warns(SessionWarning):
        assert reader.topics()[topics.DEPTH_IMAGE].count < 60
