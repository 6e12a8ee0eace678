"""Fuzzing the rig config loader: whatever a rig file holds, loading it either succeeds with
values the devices accept or fails with one ConfigError naming the key at fault."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from handctl.config.loader import load_toml
from handctl.config.rig import rig_from_mapping, rig_to_mapping, sim_rig
from handctl.errors import ConfigError

BASE = rig_to_mapping(sim_rig())


def _leaf_paths(node: Any, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    if isinstance(node, dict):
        out: list[tuple[str, ...]] = []
        for key, value in node.items():
            out.extend(_leaf_paths(value, (*prefix, key)))
        return out
    return [prefix]


LEAVES = _leaf_paths(BASE)

#: Any value TOML can hold (no datetimes: handctl has no such field).
toml_values = st.recursive(
    st.one_of(
        st.booleans(),
        st.integers(min_value=-(2**63), max_value=2**63 - 1),
        st.floats(allow_nan=True, allow_infinity=True),
        st.text(max_size=12),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=6,
)


def _set(data: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


def _finite_floats(node: Any) -> bool:
    if isinstance(node, dict):
        return all(_finite_floats(v) for v in node.values())
    if isinstance(node, (list, tuple)):
        return all(_finite_floats(v) for v in node)
    if dataclass_fields := getattr(node, "__dataclass_fields__", None):
        return all(_finite_floats(getattr(node, name)) for name in dataclass_fields)
    return not (isinstance(node, float) and not math.isfinite(node))


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutations=st.lists(st.tuples(st.sampled_from(LEAVES), toml_values), min_size=1, max_size=3))
def test_any_value_anywhere_loads_or_names_its_key(
    mutations: list[tuple[tuple[str, ...], Any]],
) -> None:
    data = copy.deepcopy(BASE)
    for path, value in mutations:
        _set(data, path, value)
    try:
        rig = rig_from_mapping(data)
    except ConfigError as exc:
        message = str(exc)
        assert "\n" not in message
        named = [".".join(p[1:] if p[0] == "devices" else p) for p, _ in mutations]
        # The message points at the table or the key it rejects.
        assert any(part in message for path in named for part in (path, path.rsplit(".", 1)[-1])), (
            message
        )
        return
    # Accepted: every number the rig carries is finite, and the rig round-trips.
    assert _finite_floats(rig)
    assert rig_from_mapping(rig_to_mapping(rig)) == rig


@settings(max_examples=100, deadline=None)
@given(path=st.sampled_from(LEAVES), key=st.text(min_size=1, max_size=8))
def test_an_unknown_key_is_named(path: tuple[str, ...], key: str) -> None:
    data = copy.deepcopy(BASE)
    node = data
    for part in path[:-1]:
        node = node[part]
    if key in node:
        return
    node[key] = 1
    with pytest.raises(ConfigError, match="unknown key"):
        rig_from_mapping(data)


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(blob=st.binary(max_size=300))
def test_any_bytes_as_a_rig_file_give_a_config_error_or_a_rig(tmp_path: Path, blob: bytes) -> None:
    path = tmp_path / "rig.toml"
    path.write_bytes(blob)
    try:
        data = load_toml(path)
        rig_from_mapping(data)
    except ConfigError as exc:
        assert "\n" not in str(exc).strip()
