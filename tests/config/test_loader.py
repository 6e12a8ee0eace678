"""Strict config loading: unknown keys and wrong types are named; overrides and dumps round-trip."""

from __future__ import annotations

import dataclasses
from typing import Literal

import pytest
import tomllib

from handctl.config import apply_overrides, doc_field, dump_toml, from_mapping
from handctl.errors import ConfigError


@dataclasses.dataclass
class Inner:
    rate_hz: float = doc_field(100.0, "sample rate in Hz")
    mode: Literal["a", "b"] = doc_field("a", "mode")


@dataclasses.dataclass
class Outer:
    name: str = doc_field("x", "a name")
    count: int = doc_field(3, "how many")
    flags: list[bool] = doc_field([True], "flags")
    inner: Inner = doc_field(Inner(), "nested table")
    maybe: float | None = doc_field(None, "optional value")


def test_defaults_are_not_shared_between_instances() -> None:
    a, b = Outer(), Outer()
    a.flags.append(False)
    a.inner.rate_hz = 1.0
    assert b.flags == [True]
    assert b.inner.rate_hz == 100.0


def test_unknown_key_is_named_with_its_path_and_a_suggestion() -> None:
    with pytest.raises(
        ConfigError, match=r"inner\.rat_hz: unknown key \(did you mean inner\.rate_hz\?\)"
    ):
        from_mapping(Outer, {"inner": {"rat_hz": 5}})


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"count": "3"}, r"count: expected int, got str"),
        ({"count": True}, r"count: expected int, got bool"),
        ({"inner": {"rate_hz": "fast"}}, r"inner\.rate_hz: expected float"),
        ({"inner": {"mode": "c"}}, r"inner\.mode: 'c' is not one of 'a', 'b'"),
        ({"flags": [1]}, r"flags\[0\]: expected bool"),
        ({"inner": 3}, r"inner: expected a table"),
    ],
)
def test_wrong_types_are_named(data: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        from_mapping(Outer, data)


def test_int_is_accepted_for_float_and_optional() -> None:
    cfg = from_mapping(Outer, {"inner": {"rate_hz": 60}, "maybe": 2})
    assert cfg.inner.rate_hz == 60.0 and isinstance(cfg.inner.rate_hz, float)
    assert cfg.maybe == 2.0


def test_overrides_parse_toml_literals_and_bare_strings() -> None:
    data = apply_overrides(
        {"inner": {"rate_hz": 1.0}}, ["inner.rate_hz=90", "name=bob", "maybe=0.5"]
    )
    cfg = from_mapping(Outer, data)
    assert (cfg.inner.rate_hz, cfg.name, cfg.maybe) == (90.0, "bob", 0.5)
    with pytest.raises(ConfigError, match=r"key\.path=value"):
        apply_overrides({}, ["novalue"])
    with pytest.raises(ConfigError, match="is not a table"):
        apply_overrides({"name": "x"}, ["name.sub=1"])


def test_dump_round_trips_and_documents_each_field() -> None:
    cfg = Outer(name='quote " and \\ slash', count=7, inner=Inner(rate_hz=12.5, mode="b"))
    text = dump_toml(cfg, header="resolved config")
    assert text.startswith("# resolved config")
    assert "# sample rate in Hz" in text.splitlines()[text.splitlines().index("rate_hz = 12.5") + 1]
    back = from_mapping(Outer, tomllib.loads(text))
    assert back == cfg
