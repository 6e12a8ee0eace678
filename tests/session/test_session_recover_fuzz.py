"""Fuzzing ``recover``: flipped bytes, overwritten stretches, cuts and inserted junk anywhere.
It never raises for a file that starts as MCAP, what it writes always reads back, every
message it keeps is one that was written (unchanged), and it says it lost nothing only when it
kept everything. Then the issue's cases as fixed examples of their classes."""

from __future__ import annotations

import struct
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from handctl.session.reader import SessionReader
from handctl.session.recover import recover

from helpers.hostile import length_past_end, write_take

FUZZ = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
LONG = settings(
    max_examples=400, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


class _Take(tuple):
    """(path, messages) with a short repr for hypothesis' reports."""

    def __repr__(self) -> str:
        return f"<take {self[0].name}: {sum(self[1].values())} messages>"


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Counter]:
    path = write_take(tmp_path_factory.mktemp("rfuzz") / "take.mcap", np.random.default_rng(8))
    return _Take((path, _messages(path)))


def _messages(path: Path) -> Counter:
    """Every message of a file as (topic, log time, encoded value) — a multiset."""
    with SessionReader(path) as reader:
        return Counter((s.topic, s.log_time_ns, repr(s.value)) for s in reader.samples())


def _check(path: Path, written: Counter, tmp_path: Path) -> None:
    report = recover(path, tmp_path / "fixed.mcap", overwrite=True)
    kept = _messages(tmp_path / "fixed.mcap")  # always readable
    assert not kept - written, "recover kept a message that was never written"
    with SessionReader(tmp_path / "fixed.mcap") as reader:
        # All topics: a flip in a schema or channel record (which carry no CRC) can leave a
        # topic of a type handctl does not read, which samples() leaves out by default.
        assert sum(i.count for i in reader.topics().values()) == report.message_count
    if not report.data_lost and report.complete:
        assert kept == written
    # (A cut exactly between records is not known to have lost anything: a killed take.)
    assert all("\n" not in line for line in report.summary())


damage = st.one_of(
    st.tuples(st.just("flip"), st.integers(0, 10**9), st.integers(1, 255)),
    st.tuples(st.just("zero"), st.integers(0, 10**9), st.integers(1, 64)),
    st.tuples(st.just("cut"), st.integers(0, 10**9), st.just(0)),
    st.tuples(st.just("junk"), st.integers(0, 10**9), st.integers(1, 64)),
)


def _apply(blob: bytes, edits: list[tuple[str, int, int]], rng: np.random.Generator) -> bytes:
    buf = bytearray(blob)
    for kind, where, n in edits:
        if len(buf) <= 8:
            break  # only the magic is left
        at = 8 + where % (len(buf) - 8)
        if kind == "flip":
            buf[at] ^= n
        elif kind == "zero":
            buf[at : at + n] = bytes(len(buf[at : at + n]))
        elif kind == "cut":
            del buf[at:]
        else:
            buf[at:at] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    return bytes(buf)


def _fuzz(take: tuple[Path, Counter], tmp_path: Path, edits, seed: int) -> None:
    path = tmp_path / "damaged.mcap"
    path.write_bytes(_apply(take[0].read_bytes(), edits, np.random.default_rng(seed)))
    _check(path, take[1], tmp_path)


@FUZZ
@given(edits=st.lists(damage, min_size=1, max_size=4), seed=st.integers(0, 2**32 - 1))
def test_recover_keeps_only_written_messages(take, tmp_path: Path, edits, seed: int) -> None:
    _fuzz(take, tmp_path, edits, seed)


@pytest.mark.slow
@LONG
@given(edits=st.lists(damage, min_size=1, max_size=8), seed=st.integers(0, 2**32 - 1))
def test_recover_keeps_only_written_messages_long(take, tmp_path: Path, edits, seed: int) -> None:
    _fuzz(take, tmp_path, edits, seed)


def _chunk_offsets(path: Path) -> list[tuple[int, int]]:
    with SessionReader(path) as reader:
        return [(c.chunk_start_offset, c.chunk_length) for c in reader._summary.chunk_indexes]


@pytest.mark.parametrize("where", ["data", "length", "opcode"])
def test_a_damaged_chunk_in_the_middle_costs_that_chunk_only(
    take: tuple[Path, Counter], tmp_path: Path, where: str
) -> None:
    """The issue's case: one flipped bit in the middle lost every chunk after it (47 %)."""
    source, written = take
    chunks = _chunk_offsets(source)
    rng = np.random.default_rng(len(where))
    for _ in range(5):
        start, length = chunks[int(rng.integers(len(chunks) // 4, 3 * len(chunks) // 4))]
        buf = bytearray(source.read_bytes())
        if where == "data":
            buf[start + int(rng.integers(40, length))] ^= 1 << int(rng.integers(8))
        elif where == "length":
            buf[start + 1 + int(rng.integers(8))] ^= 1 << int(rng.integers(8))
        else:
            buf[start] ^= 1 << int(rng.integers(8))
        path = tmp_path / "hit.mcap"
        path.write_bytes(bytes(buf))
        report = recover(path, tmp_path / "fixed.mcap", overwrite=True)
        total = sum(written.values())
        assert report.data_lost and report.dropped
        assert report.message_count >= total - 12, report.summary()  # a chunk holds <= ~8
        assert report.chunks >= len(chunks) - 1


def test_a_length_past_the_end_keeps_what_precedes_it(tmp_path: Path) -> None:
    """The issue's case: 0 messages kept, exit 0, on a record length pointing past the end."""
    path = length_past_end(tmp_path / "past.mcap", np.random.default_rng(5))
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.message_count > 100 and report.data_lost and report.bytes_ignored > 0


def test_junk_between_records_is_skipped(take: tuple[Path, Counter], tmp_path: Path) -> None:
    source, written = take
    start, _ = _chunk_offsets(source)[10]
    blob = source.read_bytes()
    junk = struct.pack("<BQ", 0x06, 1 << 50) + bytes(range(256)) * 4
    path = tmp_path / "junk.mcap"
    path.write_bytes(blob[:start] + junk + blob[start:])
    report = recover(path, tmp_path / "fixed.mcap")
    assert report.message_count == sum(written.values())
    assert report.data_lost
    assert [(d.offset, d.length) for d in report.dropped] == [(start, len(junk))]
