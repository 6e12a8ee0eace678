"""The ``glove`` section of eval: every model found, errors against truth, Fig. 12 and Fig. 13."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from handctl.cli.main import main
from handctl.evaluation.glove import glove_models, glove_section
from handctl.glove_model.model import DEFAULT_WEIGHTS, personal_model_path, sidecar_path
from handctl.session.strip import strip_truth


@pytest.fixture(scope="module")
def glove_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("glove") / "free.mcap"
    args = [
        "record",
        "--quiet",
        "--out",
        str(path),
        "--scenario",
        "free",
        "--subject",
        "eval-0009",
        "--seed",
        "2",
        "--duration",
        "4",
        "--set",
        "devices.depth_camera.enabled=false",
    ]
    assert main(args) == 0
    return path


def _fake_personal(root: Path, method: str, val: list[float]) -> Path:
    """The shipped base model filed as a subject's personal model, with a metrics log."""
    path = personal_model_path("eval-0009", method, root)
    path.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(DEFAULT_WEIGHTS, path)
    shutil.copy(sidecar_path(DEFAULT_WEIGHTS), sidecar_path(path))
    lines = [json.dumps({"step": 10 * i, "val_loss": v}) for i, v in enumerate(val)]
    path.with_suffix(".metrics.jsonl").write_text("\n".join(lines) + "\n")
    return path


def test_models_and_errors(glove_take: Path, tmp_path: Path) -> None:
    root = tmp_path / "subjects"
    assert glove_models("eval-0009", root) == {"generic": None}
    _fake_personal(root, "side", [0.3, 0.2, 0.25])
    _fake_personal(root, "fine", [0.3, 0.1, 0.2, 0.22])
    assert set(glove_models("eval-0009", root)) == {"generic", "fine", "side"}
    out = tmp_path / "report"
    s = glove_section(glove_take, "eval-0009", out / "plots", out, root=root)
    assert s["truth"] == "present" and s["frames"] == s["readings"] > 200
    # The shipped model on a held-out user: well below a guess of the mean pose.
    assert 0.0 < s["mae_rad"]["generic"] < 0.4
    # The "personal" models are the same network: exactly the generic error.
    assert s["ratio_to_generic"] == {"fine": pytest.approx(1.0), "side": pytest.approx(1.0)}
    assert len(s["per_joint_mae_rad"]["side"]) == 21
    assert s["tuning"] == {
        "side": {"best_step": 10, "best_val_loss": 0.2},
        "fine": {"best_step": 10, "best_val_loss": 0.1},
    }
    assert sorted(s["plots"]) == ["plots/glove_mean_angle.png", "plots/glove_tuning.png"]
    assert all((out / p).stat().st_size > 5_000 for p in s["plots"])


def test_without_truth(glove_take: Path, tmp_path: Path) -> None:
    real = strip_truth(glove_take, tmp_path / "real.mcap")
    s = glove_section(real, None, tmp_path / "plots", tmp_path)
    assert s["truth"] == "absent" and s["models"] == ["generic"] and "mae_rad" not in s
    assert np.isfinite(s["readings"]) and s["plots"] == []
