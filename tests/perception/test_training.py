"""Training: the tiny preset end to end, outputs, resume, config handling, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from handctl.cli.main import main
from handctl.errors import ConfigError
from handctl.perception.dataset import DataConfig, build_dataset, render_take
from handctl.perception.training import TrainConfig, resolve_config, tiny_config, train


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("train") / "run"
    train(tiny_config(), out)
    return out


def test_tiny_run_writes_every_output(tiny_run: Path) -> None:
    for name in ("config.toml", "model.pt", "model.json", "metrics.jsonl", "checkpoint.pt"):
        assert (tiny_run / name).is_file(), name
    lines = (tiny_run / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 1
    m = json.loads(lines[0])
    assert m["step"] == 2 and m["epoch"] == 1
    assert np.isfinite(m["loss_total"]) and m["loss_total"] > 0
    assert "val_joint_error_mm" in m
    side = json.loads((tiny_run / "model.json").read_text())
    assert side["network"]["input_size"] == 32 and side["training"]["steps"] == 2
    # The estimator's setting comes from the training config, so shipping is a plain copy.
    assert side["heatmap_power"] == tiny_config().model.heatmap_power
    assert side["handctl_version"] and side["git_revision"]
    state = torch.load(tiny_run / "model.pt", weights_only=True)
    assert all(isinstance(v, torch.Tensor) for v in state.values())


def test_resolved_config_reloads_to_the_same_config(tiny_run: Path) -> None:
    text = (tiny_run / "config.toml").read_text()
    assert text.startswith("# handctl") and "git" in text.splitlines()[0]
    assert resolve_config("default", tiny_run / "config.toml") == tiny_config()


def test_resume_continues_from_the_checkpoint(tiny_run: Path) -> None:
    cfg = tiny_config()
    cfg.epochs, cfg.max_steps = 2, 4
    before = torch.load(tiny_run / "checkpoint.pt", weights_only=True)
    result = train(cfg, tiny_run, resume=True)
    assert result.steps_done == 4 and result.epochs_done == 2
    lines = (tiny_run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["epoch"] for x in lines] == [1, 2]
    after = torch.load(tiny_run / "checkpoint.pt", weights_only=True)
    assert after["step"] == 4 and before["step"] == 2
    changed = [not torch.equal(before["model"][k], after["model"][k]) for k in before["model"]]
    assert any(changed)


def test_init_weights_start_from_a_given_model(tiny_run: Path, tmp_path: Path) -> None:
    cfg = tiny_config()
    cfg.init_weights, cfg.lr = str(tiny_run / "model.pt"), 0.0
    train(cfg, tmp_path / "init")
    start = torch.load(tiny_run / "model.pt", weights_only=True)
    end = torch.load(tmp_path / "init" / "model.pt", weights_only=True)
    # lr 0: the weights stay those loaded (batch-norm statistics still move).
    weights = [k for k in start if "running" not in k and "num_batches" not in k]
    assert weights and all(torch.equal(start[k], end[k]) for k in weights)
    cfg.init_weights = str(tmp_path / "missing.pt")
    with pytest.raises(ConfigError, match="init_weights"):
        train(cfg, tmp_path / "bad")


def test_resume_without_checkpoint_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no checkpoint"):
        train(tiny_config(), tmp_path / "empty", resume=True)


def test_config_errors_name_the_key() -> None:
    with pytest.raises(ConfigError, match=r"data\.n_takez"):
        resolve_config("tiny", None, ["data.n_takez=3"])
    with pytest.raises(ConfigError, match="preset"):
        resolve_config("huge")
    assert resolve_config("tiny", None, ["model.width=6"]).model.width == 6


def test_renders_are_deterministic_and_labelled(tmp_path: Path) -> None:
    cfg = DataConfig(n_takes=1, frames_per_take=5, takes_per_chunk=1, take_duration_s=20.0)
    a = render_take(cfg, 2, 32)
    b = render_take(cfg, 2, 32)
    assert a is not None and b is not None and len(a) > 0
    np.testing.assert_array_equal(a.crops, b.crops)
    np.testing.assert_array_equal(a.joints_n, b.joints_n)
    assert set(np.unique(a.heat_weight)) <= {0.0, 0.5, 1.0}
    # Cached chunks are reused, not rendered again.
    s1 = build_dataset(cfg, tmp_path, input_size=32)
    files = sorted(tmp_path.glob("*.npz"))
    mtime = files[0].stat().st_mtime_ns
    s2 = build_dataset(cfg, tmp_path, input_size=32)
    assert files[0].stat().st_mtime_ns == mtime and len(s1) == len(s2)


def test_more_takes_reuse_full_chunks_and_render_a_short_last_one_again() -> None:
    from handctl.perception.dataset import _chunk_path

    small, large = DataConfig(n_takes=13), DataConfig(n_takes=30)
    folder = Path("cache")
    assert _chunk_path(folder, small, 0, 64) == _chunk_path(folder, large, 0, 64)
    assert _chunk_path(folder, small, 1, 64) != _chunk_path(folder, large, 1, 64)
    assert _chunk_path(folder, large, 2, 64).name.endswith("takes0024-0029.npz")


def test_cli_trains_the_tiny_preset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert main(["train", "depth", "--preset", "tiny", "--out", str(out), "-q"]) == 0
    assert (out / "model.pt").is_file()
    assert (
        main(
            [
                "train",
                "depth",
                "--preset",
                "tiny",
                "--set",
                "bogus=1",
                "--out",
                str(tmp_path / "x"),
                "-q",
            ]
        )
        != 0
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error:") and "bogus" in err[-1]
    assert main(["train", "glove"]) == 2


def _flat_scene(config: TrainConfig) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """A flat surface with joints just under it, and the maps that vote them exactly."""
    from handctl.perception.network import N_JOINTS, pixel_points, targets

    net = config.model.network()
    x = torch.zeros(2, 1, net.input_size, net.input_size)
    points, _ = pixel_points(x, net)
    rng = np.random.default_rng(7)
    idx = rng.integers(3, net.input_size // 2 - 3, (2, N_JOINTS, 2))
    under_skin = np.array([0.01, -0.02, 0.08])
    j = np.stack(
        [[points[b, :, r, c].numpy() + under_skin for r, c in idx[b]] for b in range(2)]
    ).astype(np.float32)
    joints = torch.from_numpy(j)
    tgt = targets(x, joints, torch.ones(2, N_JOINTS), net)
    return x, joints, tgt


def test_joint_and_bone_losses_score_the_voted_joints() -> None:
    from handctl.perception.training import loss_terms

    cfg = tiny_config()
    cfg.loss_joint, cfg.loss_bone = 0.5, 2.0
    x, joints, tgt = _flat_scene(cfg)
    maps = {k: tgt[k].clone().requires_grad_(True) for k in ("heat2d", "heat3d", "offset")}
    seen = torch.ones(joints.shape[:2])
    exact = loss_terms(maps, tgt, cfg, x, joints, seen)
    assert exact["joint"].item() < 1e-4 and exact["bone"].item() < 1e-4
    # Labels moved as a whole: every joint is off by the shift, no bone is.
    shift = torch.tensor([0.02, -0.01, 0.01])
    moved = loss_terms(maps, tgt, cfg, x, joints + shift, seen)
    assert moved["joint"].item() == pytest.approx(0.04, abs=1e-4)
    assert moved["bone"].item() < 1e-4
    # One joint moved alone: its bones to the parent and to its children are off.
    one = joints.clone()
    one[:, 5] += shift
    bent = loss_terms(maps, tgt, cfg, x, one, seen)
    assert bent["bone"].item() > 1e-3
    assert bent["total"].item() == pytest.approx(
        (bent["heat2d"] + bent["heat3d"] + cfg.loss_offset * bent["offset"]).item()
        + 0.5 * bent["joint"].item()
        + 2.0 * bent["bone"].item(),
        rel=1e-5,
    )
    bent["total"].backward()
    assert float(maps["offset"].grad.abs().sum()) > 0
    assert float(maps["heat3d"].grad.abs().sum()) > 0
    # Joints without a 2-D target do not count.
    unseen = seen.clone()
    unseen[:, 5] = 0
    assert loss_terms(maps, tgt, cfg, x, one, unseen)["joint"].item() < 1e-4
    with pytest.raises(ConfigError, match="loss_joint"):
        loss_terms(maps, tgt, cfg)


def test_without_joint_losses_the_terms_are_the_map_losses() -> None:
    from handctl.perception.training import loss_terms

    cfg = tiny_config()
    _, _, tgt = _flat_scene(cfg)
    terms = loss_terms({k: tgt[k] for k in ("heat2d", "heat3d", "offset")}, tgt, cfg)
    assert set(terms) == {"total", "heat2d", "heat3d", "offset"}
    assert float(terms["total"]) == pytest.approx(0.0, abs=1e-9)


def test_training_with_the_bone_loss_logs_it(tmp_path: Path) -> None:
    cfg = tiny_config()
    cfg.loss_joint, cfg.loss_bone = 0.1, 0.2
    train(cfg, tmp_path / "bones")
    m = json.loads((tmp_path / "bones" / "metrics.jsonl").read_text().splitlines()[-1])
    assert np.isfinite(m["loss_bone"]) and m["loss_bone"] > 0 and m["loss_joint"] > 0
    assert m["loss_total"] > m["loss_heat2d"] + m["loss_heat3d"]
