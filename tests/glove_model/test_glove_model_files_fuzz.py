"""Model files from elsewhere: a damaged sidecar, a file that is not a checkpoint, a pickle that
would run code, a truncated checkpoint — each ends in one ConfigError line, never a crash."""

from __future__ import annotations

import copy
import json
import pickle
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from handctl.errors import ConfigError
from handctl.glove_model.model import DEFAULT_WEIGHTS, load_glove_model, sidecar_path

BASE_META = json.loads(sidecar_path(DEFAULT_WEIGHTS).read_text())


def _copy_model(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    pt = folder / "model.pt"
    shutil.copy(DEFAULT_WEIGHTS, pt)
    shutil.copy(sidecar_path(DEFAULT_WEIGHTS), sidecar_path(pt))
    return pt


class _RunsCode:
    """Unpickling this would call print: weights_only loading must refuse it."""

    def __reduce__(self) -> tuple[Any, ...]:
        return (print, ("pickle payload ran",))


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_a_pickle_with_code_is_refused_without_running_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pt = _copy_model(tmp_path)
    pt.write_bytes(pickle.dumps({"weight": _RunsCode()}))
    with pytest.raises(ConfigError, match="cannot load glove model"):
        load_glove_model(pt)
    assert "pickle payload ran" not in capsys.readouterr().out


@pytest.mark.parametrize("cut", [0, 1, 100, 0.5, 0.99])
def test_truncated_or_garbage_checkpoints_are_refused(tmp_path: Path, cut: float) -> None:
    pt = _copy_model(tmp_path)
    blob = DEFAULT_WEIGHTS.read_bytes()
    n = int(cut * len(blob)) if isinstance(cut, float) else cut
    pt.write_bytes(blob[:n])
    with pytest.raises(ConfigError) as info:
        load_glove_model(pt)
    assert "\n" not in str(info.value)


def test_a_checkpoint_of_another_network_is_refused(tmp_path: Path) -> None:
    import torch

    pt = _copy_model(tmp_path)
    torch.save({"layer.weight": torch.zeros(3, 3)}, pt)
    with pytest.raises(ConfigError, match="cannot load glove model"):
        load_glove_model(pt)


def _leaves(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = [prefix] if prefix else []
    if isinstance(node, dict):
        for key, value in node.items():
            out.extend(_leaves(value, (*prefix, key)))
    elif isinstance(node, list):
        for i, value in enumerate(node[:3]):
            out.extend(_leaves(value, (*prefix, i)))
    return out


META_PATHS = _leaves(BASE_META)
json_values = st.one_of(
    st.just("<missing>"),
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**31), max_value=2**31),
    st.floats(allow_nan=False),
    st.text(max_size=6),
    st.lists(st.integers(min_value=-3, max_value=70), max_size=4),
)


@settings(
    max_examples=120,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(path=st.sampled_from(META_PATHS), value=json_values)
def test_a_damaged_sidecar_loads_a_working_model_or_says_why(
    tmp_path: Path, path: tuple[Any, ...], value: Any
) -> None:
    pt = _copy_model(tmp_path / "m")
    meta = copy.deepcopy(BASE_META)
    node = meta
    for key in path[:-1]:
        node = node[key]
    if value == "<missing>":
        del node[path[-1]]
    else:
        node[path[-1]] = value
    sidecar_path(pt).write_text(json.dumps(meta))
    try:
        model = load_glove_model(pt)
    except ConfigError as exc:
        assert "\n" not in str(exc), str(exc)
        return
    # Loaded anyway: then it must work on glove readings of the size it declares.
    n = model.layout.n_channels
    angles = model.predict(np.zeros((2, n), dtype=np.float32))
    assert np.all(np.isfinite(angles))
