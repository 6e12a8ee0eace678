"""The one safe loader: JSON with size and depth limits, .npz without pickles, torch files
weights-only, every failure one ConfigError line."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from handctl.checkpoint import (
    MAX_JSON_DEPTH,
    load_json_file,
    load_npz,
    load_torch_file,
    parse_json,
)
from handctl.errors import ConfigError


def _one_line(exc: pytest.ExceptionInfo) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_json_nesting_is_limited_but_strings_do_not_count() -> None:
    deep = "[" * (MAX_JSON_DEPTH + 1) + "]" * (MAX_JSON_DEPTH + 1)
    with pytest.raises(ConfigError, match="deeper than") as info:
        parse_json(deep, what="x")
    _one_line(info)
    with pytest.raises(ConfigError, match="deeper than"):
        parse_json("[" * 1_000_000, what="x")
    ok = "[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH
    assert parse_json(ok, what="x") is not None
    assert parse_json('{"a": "[[[[\\"{{{{"}', what="x") == {"a": '[[[["{{{{'}


def test_json_files_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no model"):
        load_json_file(tmp_path / "missing.json", what="model")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00{")
    with pytest.raises(ConfigError, match="not UTF-8") as info:
        load_json_file(tmp_path / "bin.json")
    _one_line(info)
    (tmp_path / "big.json").write_text("[" + "0," * 600 + "0]")
    with pytest.raises(ConfigError, match="larger than"):
        load_json_file(tmp_path / "big.json", max_bytes=1000)
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(ConfigError, match="not JSON"):
        load_json_file(tmp_path / "bad.json")
    (tmp_path / "good.json").write_text('{"a": [1, 2]}')
    assert load_json_file(tmp_path / "good.json") == {"a": [1, 2]}


def test_an_npz_with_object_arrays_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "cache.npz"
    np.savez(path, x=np.arange(3), poison=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ConfigError, match="object arrays") as info:
        load_npz(path, what="training cache")
    _one_line(info)
    np.savez(path, x=np.arange(3))
    assert load_npz(path)["x"].tolist() == [0, 1, 2]
    path.write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(ConfigError, match="cannot load"):
        load_npz(path)


def test_the_training_cache_goes_through_it(tmp_path: Path) -> None:
    from handctl.perception.dataset import Samples

    path = tmp_path / "train.npz"
    np.savez(path, depth=np.array([object()], dtype=object))
    with pytest.raises(ConfigError, match="object arrays"):
        Samples.load(path)


class _Boom:
    def __reduce__(self) -> tuple:
        return (exec, ("raise SystemExit('ran')",))


@pytest.mark.parametrize(
    "payload",
    [pickle.dumps({"w": _Boom()}), b"\x80\x04garbage", bytes(range(256))],
    ids=["pickle with code", "cut pickle", "random bytes"],
)
def test_a_torch_file_that_is_a_pickle_or_garbage_is_one_line(tmp_path: Path, payload) -> None:
    path = tmp_path / "m.pt"
    path.write_bytes(payload)
    with pytest.raises(ConfigError, match="cannot load") as info:
        load_torch_file(path, what="model")
    _one_line(info)


def test_random_bytes_are_one_line_whatever_the_unpickler_trips_on(tmp_path: Path) -> None:
    """Seeded random 4 KiB files: torch's weights-only unpickler fails on them with
    UnpicklingError, IndexError (about 5 %), UnicodeDecodeError or KeyError; each is one line."""
    rng = np.random.default_rng(0)
    path = tmp_path / "m.pt"
    for _ in range(200):
        path.write_bytes(rng.bytes(4096))
        with pytest.raises(ConfigError, match="cannot load") as info:
            load_torch_file(path, what="model")
        _one_line(info)
