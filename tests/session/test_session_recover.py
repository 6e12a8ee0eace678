"""Recovering truncated sessions, and the writer's once-a-second flush that makes it worthwhile."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import handctl
from handctl.errors import SessionFormatError
from handctl.session import topics
from handctl.session.inspect import summarize
from handctl.session.reader import SessionReader
from handctl.session.recover import RECOVERY_METADATA, recover
from handctl.session.samples import ImuSample
from handctl.session.writer import SessionWriter

from helpers.session_factories import NS, write_small_take

REPO = Path(handctl.__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("take") / "take.mcap"
    streams = write_small_take(path, np.random.default_rng(10), chunk_size=2048, seconds=2.0)
    return path, streams


def _read_log_times(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    with SessionReader(path) as reader:
        for sample in reader.samples():
            out.setdefault(sample.topic, []).append(sample.log_time_ns)
    return out


def test_recover_of_a_complete_file_keeps_everything(take: tuple[Path, dict], tmp_path: Path):
    path, streams = take
    report = recover(path, tmp_path / "copy.mcap")
    assert report.complete and report.bytes_ignored == 0
    assert report.messages == {topic: len(items) for topic, items in streams.items()}
    assert report.metadata_records == 2
    assert report.start_ns == min(t for items in streams.values() for t, _ in items)
    with SessionReader(tmp_path / "copy.mcap") as reader:
        assert reader.json_metadata("rig") == {"imus": 3, "rates": {"imu": 100, "glove": 60}}
        assert reader.metadata()[RECOVERY_METADATA]["complete"] == "true"
        first = next(iter(reader.samples_of(topics.GLOVE_RAW))).value
    assert first == streams[topics.GLOVE_RAW][0][1]


def test_recover_at_random_cuts_keeps_a_prefix(take: tuple[Path, dict], tmp_path: Path) -> None:
    path, streams = take
    data = path.read_bytes()
    rng = np.random.default_rng(11)
    cuts = sorted({9, 20, 60, len(data) - 1, *rng.integers(8, len(data), 60).tolist()})
    written = {topic: [t for t, _ in items] for topic, items in streams.items()}
    previous_total = -1
    for cut in cuts:
        src = tmp_path / "cut.mcap"
        src.write_bytes(data[:cut])
        dst = tmp_path / "fixed.mcap"
        report = recover(src, dst, overwrite=True)
        assert report.bytes_total == cut
        assert 0 <= report.bytes_ignored < 64 * 1024
        kept = _read_log_times(dst)
        for topic, times in kept.items():
            assert times == written[topic][: len(times)], (cut, topic)
        assert {t: len(v) for t, v in kept.items()} == report.messages
        total = report.message_count
        assert total >= previous_total  # a longer prefix never keeps less
        previous_total = total
        with SessionReader(dst) as reader:
            assert reader.metadata()[RECOVERY_METADATA]["bytes_total"] == str(cut)
    # The last cut removes only the final magic byte: every message survives.
    assert previous_total == sum(len(v) for v in written.values())


def test_recover_refuses_bad_inputs(take: tuple[Path, dict], tmp_path: Path) -> None:
    path, _ = take
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"PK\x03\x04 definitely a zip file")
    with pytest.raises(SessionFormatError, match="not an MCAP file"):
        recover(junk, tmp_path / "out.mcap")
    short = tmp_path / "short.mcap"
    short.write_bytes(path.read_bytes()[:5])
    with pytest.raises(SessionFormatError, match="not an MCAP file"):
        recover(short, tmp_path / "out.mcap")
    with pytest.raises(SessionFormatError, match="does not exist"):
        recover(tmp_path / "missing.mcap", tmp_path / "out.mcap")
    with pytest.raises(SessionFormatError, match="onto itself"):
        recover(path, path)
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"")
    with pytest.raises(SessionFormatError, match="exists"):
        recover(path, existing)
    assert not (tmp_path / "out.mcap").exists()


def test_recovering_twice_keeps_both_recovery_records(take: tuple[Path, dict], tmp_path: Path):
    path, _ = take
    once, twice = tmp_path / "once.mcap", tmp_path / "twice.mcap"
    recover(path, once)
    recover(once, twice)
    with SessionReader(twice) as reader:
        meta = reader.metadata()
    assert {RECOVERY_METADATA, f"{RECOVERY_METADATA}.1", "subject", "rig"} == set(meta)
    assert meta[f"{RECOVERY_METADATA}.1"]["source"] == path.name
    assert meta[RECOVERY_METADATA]["source"] == once.name


_CHILD = """
import sys, time
from handctl.session.samples import ImuSample
from handctl.session.writer import SessionWriter
writer = SessionWriter(sys.argv[1]).open()
writer.add_metadata("subject", {"id": "killed"})
print("ready", flush=True)
while True:
    t = time.monotonic_ns()
    writer.write("/imu/head", ImuSample(t, "Sh", [1, 0, 0, 0], [0, 0, 0], [0, 0, 9.81]), t)
    time.sleep(0.01)
"""


def test_killed_writer_loses_at_most_about_a_second(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
    }
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "ready"
        started = time.monotonic_ns()
        time.sleep(2.5)
        killed_at = time.monotonic_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
    with pytest.raises(SessionFormatError, match="truncated"):
        SessionReader(path).open()
    report = recover(path, tmp_path / "fixed.mcap")
    assert not report.complete and report.metadata_records == 1
    kept = report.messages.get(topics.IMU_HEAD, 0)
    assert report.start_ns is not None and report.end_ns is not None
    assert report.start_ns - started < 200_000_000  # the first message survived
    # Flush interval 1 s; allow 0.3 s for timer and scheduling slack on a loaded machine.
    assert killed_at - report.end_ns < 1_300_000_000
    assert kept >= 0.9 * (report.end_ns - report.start_ns) / 10_000_000
    assert summarize(tmp_path / "fixed.mcap").topics[topics.IMU_HEAD].count == kept


def test_idle_writer_still_flushes_buffered_messages(tmp_path: Path) -> None:
    path = tmp_path / "idle.mcap"
    imu = ImuSample(0, "Sh", [1, 0, 0, 0], [0, 0, 0], [0, 0, 9.81])
    with SessionWriter(path, flush_interval_s=0.3) as writer:
        for i in range(3):
            writer.write(topics.IMU_HEAD, imu, NS + i)
        # No further writes: only the flush timer can get these to the file.
        time.sleep(0.8)
        snapshot = tmp_path / "snapshot.mcap"
        shutil.copyfile(path, snapshot)
        report = recover(snapshot, tmp_path / "fixed.mcap")
    assert report.messages == {topics.IMU_HEAD: 3}
