"""Fuzzing calibration profiles: a profile with any value changed, any field missing or another
format either reads into valid calibrations or fails with one CalibrationError/ConfigError line."""

from __future__ import annotations

import contextlib
import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from handctl.calibration.profile import PROFILE_FILE, CalibrationProfile
from handctl.config.loader import load_toml
from handctl.errors import CalibrationError, ConfigError

PROFILE = Path(__file__).with_name("data") / "calibration_demo_user.toml"
BASE = load_toml(PROFILE)


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every table key and leaf (list elements included) of ``node``."""
    out: list[tuple[Any, ...]] = [prefix] if prefix else []
    if isinstance(node, dict):
        for key, value in node.items():
            out.extend(_paths(value, (*prefix, key)))
    elif isinstance(node, list):
        for i, value in enumerate(node[:4]):
            out.extend(_paths(value, (*prefix, i)))
    return out


PATHS = [p for p in _paths(BASE) if p[0] != "profile"]

values = st.one_of(
    st.none(),  # stands for "remove this key"
    st.booleans(),
    st.integers(min_value=-(2**40), max_value=2**40),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6),
    st.lists(st.floats(allow_nan=False, width=32), max_size=5),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


def _mutate(data: dict[str, Any], path: tuple[Any, ...], value: Any) -> None:
    node = data
    for key in path[:-1]:
        node = node[key]
    if isinstance(node, dict) and not isinstance(path[-1], str):
        return  # an earlier mutation turned a list into a table: TOML keys are strings
    if value is None:
        del node[path[-1]]
    else:
        node[path[-1]] = value


def _read_everything(profile: CalibrationProfile) -> None:
    """Every accessor the fusion and the eval use; checks what they return is sound."""
    for step, read in (
        ("npose", profile.npose),
        ("camera_imu", profile.camera_imu),
        ("segments", profile.segments),
        ("bones", profile.bones),
    ):
        if profile.has(step):
            read()
    if profile.has("segments"):
        lengths = profile.segment_lengths()
        for name in ("l1", "l2", "l3", "l4", "l5", "l6"):
            value = getattr(lengths, name)
            assert math.isfinite(value) and value > 0, (name, value)
    if profile.has("npose"):
        for R in profile.mountings().values():
            assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-6)


def test_the_fixture_profile_reads_completely() -> None:
    profile = CalibrationProfile.load(PROFILE)
    assert all(profile.has(s) for s in ("npose", "camera_imu", "segments", "bones"))
    _read_everything(profile)


@settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(mutations=st.lists(st.tuples(st.sampled_from(PATHS), values), min_size=1, max_size=2))
def test_a_damaged_profile_reads_soundly_or_says_why(
    tmp_path: Path, mutations: list[tuple[tuple[Any, ...], Any]]
) -> None:
    data = copy.deepcopy(BASE)
    for path, value in mutations:
        # An earlier mutation may have removed or replaced the parent.
        with contextlib.suppress(KeyError, IndexError, TypeError):
            _mutate(data, path, value)
    folder = tmp_path / "demo-user"
    folder.mkdir(exist_ok=True)
    (folder / PROFILE_FILE).write_text(tomli_w.dumps(data))
    try:
        profile = CalibrationProfile.for_subject("demo-user", tmp_path)
        _read_everything(profile)
    except (CalibrationError, ConfigError) as exc:
        assert "\n" not in str(exc), str(exc)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"format": 99}, "format 99 is not supported"),
        ({"format": "1"}, "format '1' is not supported"),
        ({"subject": 3}, "must be a string"),
    ],
)
def test_profile_header_problems_are_named(
    tmp_path: Path, change: dict[str, Any], message: str
) -> None:
    data = copy.deepcopy(BASE)
    data["profile"].update(change)
    path = tmp_path / PROFILE_FILE
    path.write_text(tomli_w.dumps(data))
    with pytest.raises(ConfigError, match=message):
        CalibrationProfile.load(path)
