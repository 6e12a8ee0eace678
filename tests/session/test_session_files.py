"""Writer and reader together: round trips, ordering, metadata and error handling."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.errors import ConfigError, SessionFormatError
from handctl.session import topics
from handctl.session.reader import SessionReader
from handctl.session.samples import DepthImage, GloveSample, ImuSample, TextSample
from handctl.session.writer import SessionWriter

from helpers.session_factories import NS, imu_stream, one_of_each, write_small_take


def test_every_sample_type_round_trips_through_a_file(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    written = one_of_each(rng)
    path = tmp_path / "all.mcap"
    with SessionWriter(path) as writer:
        for i, (topic, sample) in enumerate(written):
            # TextSample has no header: its stamp is the log time.
            log_time = sample.stamp_ns if isinstance(sample, TextSample) else 5 * NS + i
            writer.write(topic, sample, log_time)
    with SessionReader(path) as reader:
        read = {s.topic: s for s in reader.samples()}
        infos = reader.topics()
    assert set(read) == {topic for topic, _ in written}
    for topic, sample in written:
        value = read[topic].value
        assert value == sample, topic
        for name in ("q_G_S", "channels", "depth_mm", "rgb", "K", "positions", "visible"):
            if hasattr(sample, name):
                assert getattr(value, name).dtype == getattr(sample, name).dtype
    assert infos[topics.IMU_HEAD].message_type == "sensor_msgs/msg/Imu"
    assert infos[topics.GLOVE_RAW].message_type == "handctl_msgs/msg/GloveReading"
    assert infos[topics.TRUTH_HAND_JOINTS].message_type == "handctl_msgs/msg/HandJoints"
    assert all(info.count == 1 for info in infos.values())


def test_samples_are_time_ordered_across_topics_and_chunks(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    head = imu_stream(rng, 300, NS, 10_000_000, "Sh")
    arm = imu_stream(rng, 300, NS + 3_333_333, 10_000_000, "Su")
    path = tmp_path / "order.mcap"
    # Topics arrive in bursts and slightly out of order, as from per-device threads; tiny
    # chunks make their time ranges overlap.
    with SessionWriter(path, chunk_size=1500) as writer:
        for k in range(0, 300, 25):
            for t, s in head[k : k + 25]:
                writer.write(topics.IMU_HEAD, s, t)
            for t, s in arm[k : k + 25]:
                writer.write(topics.IMU_UPPER_ARM, s, t)
    with SessionReader(path) as reader:
        got = list(reader.samples())
        window = list(reader.samples(start_ns=NS + 500_000_000, end_ns=NS + 1_000_000_000))
        only_arm = list(reader.samples_of(topics.IMU_UPPER_ARM))
        info = reader.topics()[topics.IMU_HEAD]
    times = [s.log_time_ns for s in got]
    assert len(got) == 600 and times == sorted(times)
    assert {s.topic for s in got[:3]} == {topics.IMU_HEAD, topics.IMU_UPPER_ARM}
    assert [s.value for s in got if s.topic == topics.IMU_HEAD] == [s for _, s in head]
    assert all(NS + 500_000_000 <= s.log_time_ns < NS + 1_000_000_000 for s in window)
    assert len(window) == 100
    assert [s.value for s in only_arm] == [s for _, s in arm]
    assert (info.count, info.first_log_time_ns, info.last_log_time_ns) == (
        300,
        head[0][0],
        head[-1][0],
    )


def test_topic_filter_ignores_absent_topics_and_samples_of_refuses_them(tmp_path: Path) -> None:
    path = tmp_path / "take.mcap"
    write_small_take(path, np.random.default_rng(5), seconds=0.5)
    with SessionReader(path) as reader:
        got = list(reader.samples([topics.GLOVE_RAW, topics.COLOR_IMAGE]))
        assert len(got) == 30 and all(isinstance(s.value, GloveSample) for s in got)
        assert list(reader.samples([topics.TRUTH_HAND_ANGLES])) == []
        with pytest.raises(SessionFormatError, match="no topic /truth/hand/angles"):
            reader.samples_of(topics.TRUTH_HAND_ANGLES)
        depth = next(iter(reader.samples_of(topics.DEPTH_IMAGE))).value
        assert isinstance(depth, DepthImage) and depth.depth_mm.shape == (24, 32)


def test_metadata_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "meta.mcap"
    nested = {
        "seed": 7,
        "scale": 0.5,
        "ok": True,
        "none": None,
        "list": [1, [2, 3]],
        "d": {"a": "ü"},
    }
    with SessionWriter(path) as writer:
        writer.add_metadata("subject", {"id": "s01", "hand": "right"})
        writer.add_json_metadata("sim", nested)
        with pytest.raises(SessionFormatError, match="already written"):
            writer.add_metadata("subject", {"id": "s02"})
        with pytest.raises(SessionFormatError, match="must be str"):
            writer.add_metadata("bad", {"n": 3})  # type: ignore[dict-item]
        with pytest.raises(SessionFormatError, match="not JSON"):
            writer.add_json_metadata("bad", {"x": object()})
    with SessionReader(path) as reader:
        assert reader.metadata()["subject"] == {"id": "s01", "hand": "right"}
        assert reader.json_metadata("sim") == nested
        assert set(reader.metadata()) == {"subject", "sim"}
        with pytest.raises(SessionFormatError, match="no metadata 'rig'"):
            reader.json_metadata("rig")
        with pytest.raises(SessionFormatError, match="not JSON"):
            reader.json_metadata("subject")


def test_writer_refuses_misuse(tmp_path: Path) -> None:
    path = tmp_path / "w.mcap"
    writer = SessionWriter(path)
    assert not path.exists()  # no I/O in the constructor
    imu = ImuSample(0, "Sh", [1, 0, 0, 0], [0, 0, 0], [0, 0, 0])
    with pytest.raises(SessionFormatError, match="not open"):
        writer.write(topics.IMU_HEAD, imu, 1)
    with writer:
        writer.write(topics.IMU_HEAD, imu, 1)
        with pytest.raises(SessionFormatError, match="carries ImuSample"):
            writer.write(topics.IMU_HEAD, TextSample(2, "x"), 2)
        with pytest.raises(SessionFormatError, match="invalid topic"):
            writer.write("imu head", imu, 3)
        with pytest.raises(SessionFormatError, match="log time"):
            writer.write(topics.IMU_HEAD, imu, -1)
        with pytest.raises(SessionFormatError, match="log time"):
            writer.write(topics.IMU_HEAD, imu, 1.5)  # type: ignore[arg-type]
        with pytest.raises(SessionFormatError, match="not a session sample type"):
            writer.write("/x", "text", 4)  # type: ignore[arg-type]
    with pytest.raises(SessionFormatError, match="closed"):
        writer.write(topics.IMU_HEAD, imu, 5)
    with SessionReader(path) as reader:
        assert reader.topics()[topics.IMU_HEAD].count == 1
    with pytest.raises(SessionFormatError, match="exists"):
        SessionWriter(path).open()
    with SessionWriter(path, overwrite=True) as writer:
        pass
    with SessionReader(path) as reader:
        assert reader.topics() == {}
    with pytest.raises(ConfigError):
        SessionWriter(path, compression="gzip")


def test_unwritable_path_names_the_path(tmp_path: Path) -> None:
    blocker = tmp_path / "not_a_folder"
    blocker.write_text("x")
    target = blocker / "take.mcap"
    with pytest.raises(SessionFormatError, match=str(target)):
        SessionWriter(target).open()


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_other_compressions_read_back(tmp_path: Path, compression: str) -> None:
    path = tmp_path / f"{compression}.mcap"
    rng = np.random.default_rng(6)
    stream = imu_stream(rng, 50, NS, NS // 100)
    with SessionWriter(path, compression=compression, chunk_size=1000) as writer:
        for t, s in stream:
            writer.write(topics.IMU_FOREARM, s, t)
    with SessionReader(path) as reader:
        assert [s.value for s in reader.samples()] == [s for _, s in stream]


def test_reader_errors_are_one_line_session_format_errors(tmp_path: Path) -> None:
    not_mcap = tmp_path / "x.bin"
    not_mcap.write_bytes(b"hello world, this is not a session file at all")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    cases = {
        tmp_path / "missing.mcap": "does not exist",
        not_mcap: r"x\.bin is not an MCAP file",
        empty: "is empty",
        tmp_path: "is a folder",
    }
    for path, message in cases.items():
        with pytest.raises(SessionFormatError, match=message) as info:
            SessionReader(path).open()
        assert "\n" not in str(info.value)

    take = tmp_path / "take.mcap"
    write_small_take(take, np.random.default_rng(7), seconds=0.5)
    data = take.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(SessionFormatError, match=r"truncated.*handctl recover"):
        SessionReader(cut).topics()  # opens on first use
