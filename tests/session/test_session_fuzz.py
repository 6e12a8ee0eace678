"""Fuzzing the session reader: flipped bytes, truncation at any point, foreign or damaged
schemas and messages. Every outcome is either the right data or one SessionFormatError line —
never a crash, a hang, or silently wrong samples."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import Writer

from handctl.errors import SessionFormatError
from handctl.session.reader import SessionReader

from helpers.session_factories import write_small_take

FUZZ = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("fuzz") / "take.mcap"
    streams = write_small_take(path, np.random.default_rng(7), seconds=1.0)
    return path, streams


def _read_all(path: Path) -> dict[str, list[tuple[int, object]]]:
    out: dict[str, list[tuple[int, object]]] = {}
    with SessionReader(path) as reader:
        reader.topics()
        for name in reader.metadata():
            # A record that is not JSON is a one-line error too.
            with contextlib.suppress(SessionFormatError):
                reader.json_metadata(name)
        for sample in reader.samples():
            out.setdefault(sample.topic, []).append((sample.log_time_ns, sample.value))
    return out


def _same(a: object, b: object) -> bool:
    for name in getattr(a, "__dataclass_fields__", {}):
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            if x.shape != y.shape or not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


def _check(path: Path, streams: dict) -> None:
    try:
        got = _read_all(path)
    except SessionFormatError as exc:
        assert "\n" not in str(exc), str(exc)
        return
    # It read: whatever it returned must be what was written (a prefix per topic at most).
    for topic, items in got.items():
        written = streams[topic]
        assert len(items) <= len(written)
        for (t, value), (t0, value0) in zip(items, written, strict=False):
            assert t == t0 and _same(value, value0), f"{topic}: a sample came back changed"


@FUZZ
@given(data=st.data())
def test_flipped_bytes_give_the_data_or_an_error(
    take: tuple[Path, dict], tmp_path: Path, data: st.DataObject
) -> None:
    blob, streams = take[0].read_bytes(), take[1]
    buf = bytearray(blob)
    flips = data.draw(
        st.lists(
            st.tuples(st.integers(0, len(buf) - 1), st.integers(1, 255)), min_size=1, max_size=6
        )
    )
    for offset, mask in flips:
        buf[offset] ^= mask
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(buf))
    _check(path, streams)


@FUZZ
@given(data=st.data())
def test_a_cut_anywhere_gives_an_error_naming_recover(
    take: tuple[Path, dict], tmp_path: Path, data: st.DataObject
) -> None:
    blob = take[0].read_bytes()
    cut = data.draw(st.integers(0, len(blob) - 1))
    path = tmp_path / "cut.mcap"
    path.write_bytes(blob[:cut])
    with pytest.raises(SessionFormatError) as info:
        _read_all(path)
    message = str(info.value)
    assert "\n" not in message
    if cut >= 8:
        assert "recover" in message or "not an MCAP" in message, message


def _foreign(path: Path, schema_name: str, schema: bytes, encoding: str, data: bytes) -> None:
    with path.open("wb") as fh:
        writer = Writer(fh)
        writer.start(profile="ros2", library="fuzz")
        sid = writer.register_schema(schema_name, "ros2msg", schema)
        cid = writer.register_channel("/imu/head", encoding, sid)
        for i in range(5):
            writer.add_message(cid, log_time=i, data=data, publish_time=i)
        writer.finish()


@FUZZ
@given(payload=st.binary(max_size=200))
def test_garbage_messages_under_a_known_type_are_one_line_errors(
    tmp_path: Path, payload: bytes
) -> None:
    path = tmp_path / "garbage.mcap"
    _foreign(path, "sensor_msgs/msg/Imu", b"", "cdr", payload)
    with pytest.raises(SessionFormatError) as info:
        _read_all(path)
    assert "\n" not in str(info.value)
    assert "/imu/head" in str(info.value)


@pytest.mark.parametrize(
    ("schema_name", "encoding"),
    [("my_msgs/msg/Thing", "cdr"), ("sensor_msgs/msg/Imu", "json"), ("", "protobuf")],
)
def test_unknown_types_are_skipped_by_default_and_named_when_asked_for(
    tmp_path: Path, schema_name: str, encoding: str
) -> None:
    path = tmp_path / "foreign.mcap"
    _foreign(path, schema_name, b"int32 x", encoding, b"\x00\x01\x00\x00\x05\x00\x00\x00")
    assert _read_all(path) == {}
    with SessionReader(path) as reader, pytest.raises(SessionFormatError, match="does not read"):
        list(reader.samples(["/imu/head"]))


def test_every_flipped_byte_of_the_message_indexes_gives_the_data_or_an_error(
    take: tuple[Path, dict], tmp_path: Path
) -> None:
    """Every byte of the Message Index records' headers (outside the checksummed chunks): one
    such flip once made the indexed reader drop samples without a word (a shorter entry
    count)."""
    from mcap.reader import make_reader

    blob, streams = take[0].read_bytes(), take[1]
    with open(take[0], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    spans = [
        (min(c.message_index_offsets.values()), c.message_index_length)
        for c in summary.chunk_indexes[:2]  # every record kind is in the first chunks
    ]
    # Each record's header (opcode, length, channel, entries' length) and its first entry.
    offsets = []
    for start, length in spans:
        pos = start
        while pos < start + length:
            offsets += range(pos, pos + 15 + 16)
            pos += 9 + int.from_bytes(blob[pos + 1 : pos + 9], "little")
    assert len(offsets) > 60
    path = tmp_path / "flipped.mcap"
    # Every such byte once, with a mask that changes a length by a whole entry (16) or a bit.
    for n, offset in enumerate(offsets):
        buf = bytearray(blob)
        buf[offset] ^= 0x10 if n % 2 == 0 else 0x01
        path.write_bytes(bytes(buf))
        try:
            got = _read_all(path)
        except SessionFormatError as exc:
            assert "\n" not in str(exc), str(exc)
            continue
        for topic, items in got.items():
            assert len(items) == len(streams[topic]), f"byte {offset}: {topic} lost samples"
            for (t, value), (t0, value0) in zip(items, streams[topic], strict=True):
                assert t == t0 and _same(value, value0), f"byte {offset}: {topic} changed"
