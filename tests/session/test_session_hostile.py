"""Hostile and damaged session files, by class (tests/helpers/hostile.py), through the CLI in a
subprocess under a memory cap: no traceback, at most two lines on stderr, peak memory under
1 GB, no hang, and an exit status that says the input was bad. Then recover's promise: one
flipped bit in the middle of a take costs at most the chunk it hit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from handctl.session.recover import EXIT_DATA_LOST, recover

from helpers.hostile import SESSION_CLASSES, flipped, run_capped, write_take

#: Classes whose damage lies in the summary only: recover rebuilds it and loses nothing.
_SUMMARY_ONLY = {"huge compressed size", "huge message index"}
#: Classes the reader reads around with one warning (a chunk over the cap is skipped).
_SKIPPED_WITH_WARNING = {"huge uncompressed size"}
_FIXTURE = [HealthCheck.function_scoped_fixture]


def _check(outcome, *, bad: bool) -> None:
    assert not outcome.timed_out, "hung"
    assert not outcome.traceback, outcome.stderr
    assert outcome.stderr_lines <= 2, outcome.stderr
    assert outcome.peak_rss_mb <= 1024, f"peak {outcome.peak_rss_mb:.0f} MB"
    if bad:
        assert outcome.rc != 0, outcome.stderr


@pytest.mark.parametrize("name", sorted(SESSION_CLASSES))
def test_a_damaged_session_is_one_line_under_a_memory_cap(name: str, tmp_path: Path) -> None:
    rng = np.random.default_rng(sum(map(ord, name)))
    path = SESSION_CLASSES[name](tmp_path / "bad.mcap", rng)
    snapshots = run_capped(["inspect", str(path), "--snapshots", str(tmp_path / "s")])
    _check(snapshots, bad=name not in _SKIPPED_WITH_WARNING)
    if name in _SKIPPED_WITH_WARNING:
        assert "warning:" in snapshots.stderr and "cap" in snapshots.stderr
    fixed = run_capped(["recover", str(path), "--out", str(tmp_path / "fixed.mcap")])
    _check(fixed, bad=name not in _SUMMARY_ONLY)
    assert fixed.rc == (0 if name in _SUMMARY_ONLY else EXIT_DATA_LOST), fixed.stderr
    # What recover wrote reads back cleanly.
    again = run_capped(["inspect", str(tmp_path / "fixed.mcap")])
    assert again.rc == 0, again.stderr


@pytest.fixture(scope="module")
def plain_take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    path = write_take(tmp_path_factory.mktemp("flip") / "take.mcap", np.random.default_rng(3))
    report = recover(path, path.with_name("copy.mcap"))
    return path, report.message_count


def _flipped_bit_keeps_the_rest(plain_take: tuple[Path, int], tmp_path: Path, seed: int) -> None:
    source, total = plain_take
    path = flipped(tmp_path / "flipped.mcap", np.random.default_rng(seed), source)
    report = recover(path, tmp_path / "fixed.mcap", overwrite=True)
    assert report.message_count >= 0.95 * total, report.summary()
    if report.message_count < total:
        assert report.data_lost  # a loss is never hidden (a damaged index alone is reported too)
    assert all("\n" not in line for line in report.summary())


@settings(
    max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**32 - 1))
def test_one_flipped_bit_costs_at_most_a_chunk(
    plain_take: tuple[Path, int], tmp_path: Path, seed: int
) -> None:
    _flipped_bit_keeps_the_rest(plain_take, tmp_path, seed)


@pytest.mark.slow
@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**32 - 1))
def test_one_flipped_bit_costs_at_most_a_chunk_long(
    plain_take: tuple[Path, int], tmp_path: Path, seed: int
) -> None:
    _flipped_bit_keeps_the_rest(plain_take, tmp_path, seed)
