"""The inference API: load_glove_model, predict, bad input, personal model paths."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from handctl.errors import ConfigError, ShapeError
from handctl.glove_model.model import (
    DEFAULT_WEIGHTS,
    load_glove_model,
    personal_model_path,
    sidecar_path,
)

from helpers.glove import small_reference


@pytest.fixture(scope="module")
def shipped() -> object:
    if not DEFAULT_WEIGHTS.is_file():
        pytest.fail(f"the shipped base model {DEFAULT_WEIGHTS} is missing")
    return load_glove_model()


def _generic_accuracy(model: object, fingers: str) -> tuple[float, float, float]:
    """MAE, spread (mean absolute deviation from the mean pose) and the median per-joint
    correlation of the model's angles on 8 users it never saw (5 s each), rad."""
    data = small_reference(8, 5.0, first=9100, fingers=fingers)
    pred = model.predict(data.readings)  # type: ignore[attr-defined]
    assert pred.shape == (len(data), 21) and pred.dtype == np.float64
    mae = float(np.abs(pred - data.angles).mean())
    spread = float(np.abs(data.angles - data.angles.mean(axis=0)).mean())
    corr = [np.corrcoef(pred[:, j], data.angles[:, j])[0, 1] for j in range(pred.shape[1])]
    return mae, spread, float(np.nanmedian(corr))


def test_shipped_base_model_predicts_angles_of_unseen_users(shipped: object) -> None:
    meta = shipped.metadata  # type: ignore[attr-defined]
    assert shipped.kind == "base" and meta["data"]["label_source"] == "reference"  # type: ignore[attr-defined]
    # Trained only on reference subjects, never on the held-out eval-* names.
    assert all(s.startswith("train-") for s in meta["data"]["subjects"])
    # New hands fit the glove differently (the domain gap personalisation closes), so the
    # generic model is only somewhat better than the best constant pose (measured: MAE 0.77 of
    # the spread); but it follows the motion of most joints (median correlation 0.69).
    mae, spread, corr = _generic_accuracy(shipped, "library")
    assert mae < 0.9 * spread and corr > 0.5
    # A single reading works too, and gives the same as within a batch.
    data = small_reference(1, 1.0, first=9100)
    np.testing.assert_allclose(
        shipped.predict(data.readings[3]),  # type: ignore[attr-defined]
        shipped.predict(data.readings)[3:4],  # type: ignore[attr-defined]
        atol=1e-5,
    )


def test_shipped_base_model_follows_real_motion_it_never_saw(
    shipped: object, icvl_fingers: str
) -> None:
    """Held-out real finger motion (ICVL): the base model is fitted on the motion library only
    (measured: MAE 0.84 of the spread, median correlation 0.56)."""
    mae, spread, corr = _generic_accuracy(shipped, icvl_fingers)
    assert mae < spread and corr > 0.5


def test_bad_readings_are_rejected_or_masked(shipped: object) -> None:
    r = small_reference(1, 1.0).readings[:5].copy()
    with pytest.raises(ShapeError, match="44"):
        shipped.predict(r[:, :40])  # type: ignore[attr-defined]
    r[1, 3] = np.nan
    with pytest.raises(ShapeError, match="non-finite values in 1 of 5 rows"):
        shipped.predict(r)  # type: ignore[attr-defined]
    out = shipped.predict(r, on_nan="mask")  # type: ignore[attr-defined]
    assert np.isnan(out[1]).all() and np.isfinite(np.delete(out, 1, axis=0)).all()
    clean = shipped.predict(np.delete(r, 1, axis=0))  # type: ignore[attr-defined]
    np.testing.assert_allclose(np.delete(out, 1, axis=0), clean, atol=1e-6)


def test_load_errors_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no glove model"):
        load_glove_model(tmp_path / "missing.pt")
    pt = tmp_path / "m.pt"
    shutil.copy(DEFAULT_WEIGHTS, pt)
    with pytest.raises(ConfigError, match="sidecar"):
        load_glove_model(pt)
    meta = json.loads(sidecar_path(DEFAULT_WEIGHTS).read_text())
    meta["network"]["fc1"] = 7  # does not fit the state dict
    sidecar_path(pt).write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="cannot load"):
        load_glove_model(pt)
    with pytest.raises(ConfigError, match="device"):
        load_glove_model(None, device="tpu")


def test_personal_model_path() -> None:
    p = personal_model_path("alice", "side")
    assert p == Path("configs") / "subjects" / "alice" / "glove" / "side.pt"
    assert personal_model_path("bob", "fine", "/x").as_posix() == "/x/bob/glove/fine.pt"
    with pytest.raises(ConfigError, match="subject"):
        personal_model_path("../etc", "side")
    with pytest.raises(ConfigError, match="method"):
        personal_model_path("alice", "ridge")
