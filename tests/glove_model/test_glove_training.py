"""Base training and personalisation: outputs, resume, configs, frozen base, splits."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from handctl.errors import ConfigError, HandctlError
from handctl.glove_model.model import load_glove_model
from handctl.glove_model.training import (
    masked_loss,
    personalise,
    resolve_base_config,
    resolve_personal_config,
    split_blocks,
    split_subjects,
    tiny_base_config,
    tiny_personal_config,
    train_base,
)

from helpers.glove import as_depth_labels, small_reference, tiny_base


@pytest.fixture(scope="module")
def reference() -> object:
    return small_reference(3, 6.0)


@pytest.fixture(scope="module")
def base_run(tmp_path_factory: pytest.TempPathFactory, reference: object) -> Path:
    out = tmp_path_factory.mktemp("glove") / "base"
    tiny_base(out, reference)  # type: ignore[arg-type]
    return out


@pytest.fixture(scope="module")
def user_data() -> object:
    return as_depth_labels(small_reference(1, 12.0, first=40), seed=1)


def test_tiny_base_run_writes_every_output(base_run: Path) -> None:
    for name in ("config.toml", "model.pt", "model.json", "metrics.jsonl", "checkpoint.pt"):
        assert (base_run / name).is_file(), name
    lines = [json.loads(x) for x in (base_run / "metrics.jsonl").read_text().splitlines()]
    # eval_every=1 in the tiny preset: one validation line per step.
    assert [m["step"] for m in lines] == [1, 2]
    assert all(np.isfinite(m["val_loss"]) and m["val_mae_rad"] > 0 for m in lines)
    side = json.loads((base_run / "model.json").read_text())
    assert side["kind"] == "base" and side["format"] == "handctl glove_model v1"
    assert side["training"]["steps"] == 2 and side["data"]["label_source"] == "reference"
    assert len(side["training"]["val_subjects"]) == 1
    assert len(side["normalisation"]["mean"]) == 44 and side["layout"]["grid_shape"] == [6, 10]
    state = torch.load(base_run / "model.pt", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    # Input normalisation travels with the weights.
    np.testing.assert_allclose(state["input.mean"].numpy(), side["normalisation"]["mean"])
    model = load_glove_model(base_run / "model.pt")
    assert model.kind == "base" and model.predict(np.full((2, 44), 40.0)).shape == (2, 21)


def test_resolved_config_reloads_to_the_same_config(base_run: Path) -> None:
    text = (base_run / "config.toml").read_text()
    assert text.startswith("# handctl") and "glove-base" in text.splitlines()[0]
    assert resolve_base_config("default", base_run / "config.toml") == tiny_base_config()


def test_resume_continues_from_the_checkpoint(base_run: Path, reference: object) -> None:
    cfg = tiny_base_config()
    cfg.epochs, cfg.max_steps = 2, 4
    before = torch.load(base_run / "checkpoint.pt", weights_only=True)
    result = train_base(cfg, reference, base_run, resume=True)  # type: ignore[arg-type]
    assert result.steps_done == 4 and result.epochs_done == 2
    after = torch.load(base_run / "checkpoint.pt", weights_only=True)
    assert before["step"] == 2 and after["step"] == 4
    assert any(not torch.equal(before["model"][k], after["model"][k]) for k in before["model"])
    with pytest.raises(ConfigError, match="no checkpoint"):
        train_base(cfg, reference, base_run / "empty", resume=True)  # type: ignore[arg-type]


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"network\.fc9"):
        resolve_base_config("tiny", None, ["network.fc9=3"])
    with pytest.raises(ConfigError, match="steps"):
        resolve_personal_config("default", None, ["stepz=3"])
    with pytest.raises(ConfigError, match="preset"):
        resolve_base_config("huge")
    with pytest.raises(ConfigError, match="loss"):
        resolve_personal_config("tiny", None, ["loss='l2'"])
    assert resolve_personal_config("tiny", None, ["steps=7"]).steps == 7


def test_base_training_refuses_depth_labels_and_personalisation_reference_labels(
    base_run: Path, reference: object, user_data: object, tmp_path: Path
) -> None:
    with pytest.raises(HandctlError, match="reference labels"):
        train_base(tiny_base_config(), user_data, tmp_path / "b")  # type: ignore[arg-type]
    with pytest.raises(HandctlError, match="depth labels"):
        personalise(reference, "side", tmp_path / "s.pt", base_path=base_run / "model.pt")  # type: ignore[arg-type]


@pytest.mark.parametrize("method", ["side", "fine"])
def test_two_step_personalisation_writes_model_sidecar_and_metrics(
    method: str, base_run: Path, user_data: object, tmp_path: Path
) -> None:
    out = tmp_path / "subj" / "glove" / f"{method}.pt"
    base_before = torch.load(base_run / "model.pt", weights_only=True)
    res = personalise(
        user_data,  # type: ignore[arg-type]
        method,
        out,
        config=tiny_personal_config(),
        base_path=base_run / "model.pt",
        subject="subj",
    )
    assert out.is_file() and out.with_suffix(".json").is_file()
    assert out.with_suffix(".config.toml").is_file()
    lines = [json.loads(x) for x in out.with_suffix(".metrics.jsonl").read_text().splitlines()]
    assert [m["step"] for m in lines] == [0, 1, 2]  # validation loss at every step (Fig. 13)
    assert res.train_samples >= 40 and res.val_samples > 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["kind"] == method and meta["subject"] == "subj"
    assert meta["metrics"]["best_step"] == res.best_step
    model = load_glove_model(out)
    assert model.kind == method
    state = torch.load(out, weights_only=True)
    # The stored base file is untouched by either method.
    after = torch.load(base_run / "model.pt", weights_only=True)
    assert all(torch.equal(base_before[k], after[k]) for k in base_before)
    if method == "side":
        # Frozen base: the side model's copy of the base is bit-identical to the base model.
        for k, v in base_before.items():
            assert torch.equal(state[f"base.{k}"], v), k
        assert meta["trainable_parameters"] < meta["parameters"]
    else:
        assert meta["trainable_parameters"] == meta["parameters"]


def test_side_tuning_moves_side_weights_but_not_the_base(
    base_run: Path, user_data: object, tmp_path: Path
) -> None:
    cfg = tiny_personal_config()
    cfg.steps, cfg.lr = 5, 1e-2
    out = tmp_path / "side.pt"
    # Keep the final weights (not the best-validation ones) to see them move.
    cfg.eval_every = 100
    personalise(user_data, "side", out, config=cfg, base_path=base_run / "model.pt")  # type: ignore[arg-type]
    state = torch.load(out, weights_only=True)
    base = torch.load(base_run / "model.pt", weights_only=True)
    assert all(torch.equal(state[f"base.{k}"], v) for k, v in base.items())
    assert float(state["post.2.weight"].abs().sum()) > 0  # started at zero, trained


def test_split_blocks_and_subjects(reference: object, user_data: object) -> None:
    tr, va = split_blocks(user_data, 100, 0.5, seed=0)  # type: ignore[arg-type]
    assert 100 <= tr.size < 100 + 20 and np.intersect1d(tr, va).size == 0
    assert tr.size + va.size == len(user_data)  # type: ignore[arg-type]
    tr2, _ = split_blocks(user_data, 100, 0.5, seed=0)  # type: ignore[arg-type]
    np.testing.assert_array_equal(tr, tr2)
    with pytest.raises(HandctlError, match="personalisation needs"):
        split_blocks(user_data, 10_000, 0.5, seed=0)  # type: ignore[arg-type]
    tr, va = split_subjects(reference, 0.34, seed=0)  # type: ignore[arg-type]
    subj_tr = set(reference.session_index[tr].tolist())  # type: ignore[attr-defined]
    subj_va = set(reference.session_index[va].tolist())  # type: ignore[attr-defined]
    assert subj_tr.isdisjoint(subj_va) and len(subj_va) == 1


def test_masked_loss_ignores_unlabelled_angles() -> None:
    pred = torch.zeros(2, 21)
    target = torch.ones(2, 21)
    w = torch.zeros(2, 21)
    w[0, 3] = 1.0
    target[1] = 100.0  # unlabelled rows do not count
    assert float(masked_loss(pred, target, w, "l1", 0.05)) == pytest.approx(1.0)
    assert float(masked_loss(pred, target, w, "smooth_l1", 0.05)) == pytest.approx(0.975)
