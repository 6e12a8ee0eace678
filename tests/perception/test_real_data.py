"""Real datasets in training (samples, masked losses, weighted sources) and ``eval depth``
(joint errors, the label-free surface checks), on fixtures written by the tests."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from handctl.body.hand import JOINT_NAMES
from handctl.cli.main import main
from handctl.errors import ConfigError
from handctl.evaluation.depth_dataset import evaluate_depth_dataset, surface_checks
from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.datasets.registry import open_dataset
from handctl.perception.datasets.training_samples import cache_path, dataset_samples
from handctl.perception.estimator import DepthPoseEstimator
from handctl.perception.network import build_network, targets
from handctl.perception.training import loss_terms, tiny_config, train

from helpers.dataset_fixtures import write_nyu
from helpers.perception import write_tiny_weights


@pytest.fixture(scope="module")
def nyu_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("nyu")
    write_nyu(folder, 3)
    return folder


def test_dataset_samples_crop_around_the_hand_and_mask_what_is_not_labelled(
    nyu_dir: Path, tmp_path: Path
) -> None:
    ds = open_dataset("nyu", nyu_dir)
    s = dataset_samples(ds, input_size=32, jitter_m=0.01, cache_dir=tmp_path)
    assert len(s) == 3 and s.crops.shape == (3, 32, 32) and s.crops.dtype == np.float16
    labelled = np.isfinite(s.joints_n).all(axis=2)
    for i in range(3):
        np.testing.assert_array_equal(labelled[i], ds[i].labelled)
    assert labelled.sum(axis=1).tolist() == [14, 14, 14]
    assert np.all(s.heat_weight[~labelled] == 0)
    # The crop is cut near the labelled joints' mean (jitter 10 mm per axis).
    from handctl.perception.crop import CROP_SIZE_M, DEPTH_WINDOW_M, HandCrop

    for i in range(3):
        crop = HandCrop(
            True, s.centre_uvz[i], float(s.size_px[i]), (0, 0, 0, 0), DEPTH_WINDOW_M,
            CROP_SIZE_M, ds.intrinsics,
        )  # fmt: skip
        back = crop.to_camera(np.nan_to_num(s.joints_n[i]))[labelled[i]]
        np.testing.assert_allclose(back, ds[i].joints_Sc[labelled[i]], atol=1e-5)
        mean = ds[i].joints_Sc[labelled[i]].mean(axis=0)
        assert np.all(np.abs(crop.centre_Sc - mean) <= 0.06 + 0.0101)
    # Cached: the second call reads the file.
    path = cache_path(tmp_path, ds, 32, 0.01, 0, 0)
    assert path.is_file()
    again = dataset_samples(ds, input_size=32, jitter_m=0.01, cache_dir=tmp_path)
    np.testing.assert_array_equal(again.crops, s.crops)


def test_masked_joints_add_nothing_to_any_loss() -> None:
    torch.manual_seed(0)
    cfg = tiny_config()
    cfg.loss_joint, cfg.loss_bone = 0.1, 0.2
    net_cfg = cfg.model.network()
    model = build_network(net_cfg)
    x = torch.rand(2, 1, 32, 32) * 0.4 - 0.2
    joints = (torch.rand(2, 23, 3) - 0.5) * 0.6
    weight = torch.ones(2, 23)
    labelled = torch.ones(2, 23, dtype=torch.bool)
    labelled[0, 5] = labelled[1, 17] = False
    out = model(x)
    tgt = targets(x, joints, weight, net_cfg)
    base = loss_terms(out, tgt, cfg, x, joints, weight, labelled)
    # Moving a masked joint's label anywhere changes nothing ...
    moved = joints.clone()
    moved[0, 5] += 0.3
    moved[1, 17] -= 0.2
    tgt2 = targets(x, moved, weight, net_cfg)
    other = loss_terms(out, tgt2, cfg, x, moved, weight, labelled)
    for k in base:
        assert torch.allclose(base[k], other[k]), k
    # ... while moving a labelled one does, and with every joint labelled the mask is a no-op.
    moved[0, 6] += 0.3
    tgt3 = targets(x, moved, weight, net_cfg)
    assert not torch.allclose(
        base["total"], loss_terms(out, tgt3, cfg, x, moved, weight, labelled)["total"]
    )
    full = loss_terms(out, tgt, cfg, x, joints, weight)
    every = loss_terms(out, tgt, cfg, x, joints, weight, torch.ones(2, 23, dtype=torch.bool))
    for k in full:
        assert torch.allclose(full[k], every[k]), k


def test_training_on_weighted_sim_and_real_sources(nyu_dir: Path, tmp_path: Path) -> None:
    cfg = tiny_config()
    cfg.sources = ["sim:0.5", f"nyu:{nyu_dir}:0.5"]
    lines: list[str] = []
    result = train(cfg, tmp_path / "mixed", log=lines.append)
    assert result.steps_done == 2 and np.isfinite(result.metrics["loss_total"])
    assert any(ln.startswith(f"nyu:{nyu_dir}:0.5: 3 samples") for ln in lines), lines
    assert any(list((tmp_path / "mixed" / "data").glob("real_nyu_*.npz")))
    side = json.loads((tmp_path / "mixed" / "model.json").read_text())
    assert side["train_config"]["sources"] == cfg.sources


def test_train_cli_takes_real_data_and_refuses_bad_sources(
    nyu_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "real"
    args = ["train", "depth", "--preset", "tiny", "--out", str(out), "-q"]
    assert main([*args, "--data", f"nyu:{nyu_dir}"]) == 0
    assert (out / "model.pt").is_file()
    bad = tmp_path / "bad"
    assert (
        main(["train", "depth", "--preset", "tiny", "--out", str(bad), "--data", "nyu:/no/such"])
        != 0
    )
    assert "not found" in capsys.readouterr().err
    assert not (bad / "data").exists()  # refused before anything was rendered
    with pytest.raises(ConfigError, match="unknown data kind"):
        cfg = tiny_config()
        cfg.sources = ["kinect:/x"]
        train(cfg, tmp_path / "bad2")


def test_surface_checks_follow_their_definition() -> None:
    intr = CameraIntrinsics(64, 48, 60.0, 60.0, 32.0, 24.0)
    depth = np.full(intr.shape, 600, dtype=np.uint16)
    depth[:, :10] = 0  # a hole on the left

    def at(u: float, v: float, z_mm: float) -> list[float]:
        z = z_mm / 1000.0
        return [(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z]

    joints = np.array(
        [
            at(30, 20, 600),  # on the surface
            at(30, 20, 596),  # 4 mm in front: allowed
            at(30, 20, 628),  # 28 mm inside: allowed
            at(30, 20, 590),  # 10 mm in front: floating
            at(30, 20, 640),  # 40 mm behind: off
            at(3, 20, 600),  # over the hole
            at(100, 20, 600),  # outside the image
            [np.nan, np.nan, np.nan],
        ]
    )
    on = surface_checks(joints, depth, intr)
    assert on.tolist() == [True, True, True, False, False, False, False, False]


def test_eval_depth_scores_a_dataset(nyu_dir: Path, tmp_path: Path, capsys) -> None:
    weights = write_tiny_weights(tmp_path)
    est = DepthPoseEstimator.load(weights)
    ds = open_dataset("nyu", nyu_dir)
    r = evaluate_depth_dataset(est, ds, frames=2)
    assert r["frames"] == 2 and r["dataset"] == "nyu"
    labelled = ds[0].labelled
    assert set(r["per_joint_error_mm"]) == {
        n for n, k in zip(JOINT_NAMES, labelled, strict=True) if k
    }
    # The reported mean is the mean of the errors it scored (recomputed here).
    errs = []
    for i in ds.spread(2):
        f = ds[i]
        p = est.estimate(f.depth_mm, f.intrinsics)
        if p.found:
            errs.extend(1000 * np.linalg.norm(p.joints_Sc - f.joints_Sc, axis=1)[f.labelled])
    if errs:
        assert r["joint_error_mm"]["mean"] == pytest.approx(np.mean(errs))
    assert 0.0 <= r["frames_within_20mm"] <= r["frames_within_40mm"] <= 1.0
    capsys.readouterr()
    args = ["eval", "depth", "--dataset", f"nyu:{nyu_dir}", "--model", str(weights)]
    assert main([*args, "--frames", "2", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["frames"] == 2 and "surface" in printed and "definitions" in printed
    assert main([*args, "-q"]) == 0
    assert "joint error mean" in capsys.readouterr().err
    assert main(["eval", "depth", "--dataset", f"nyu:{tmp_path / 'none'}"]) == 7


def test_eval_depth_hands_the_registered_colour_to_a_colour_estimator(tmp_path: Path) -> None:
    from handctl.errors import DatasetError

    tiny = DepthPoseEstimator.load(write_tiny_weights(tmp_path / "w"))

    class ColourStub:
        """Records the colour images it is given; answers with the depth network."""

        def __init__(self) -> None:
            self.seen: list[tuple[int, ...]] = []

        def estimate(self, depth_mm, intrinsics, *, rgb):
            self.seen.append(rgb.shape)
            return tiny.estimate(depth_mm, intrinsics)

    write_nyu(tmp_path / "c", 2, colour=True)
    stub = ColourStub()
    r = evaluate_depth_dataset(stub, open_dataset("nyu", tmp_path / "c"), colour=True)
    assert r["frames"] == 2 and stub.seen == [(480, 640, 3)] * 2
    write_nyu(tmp_path / "d", 1)
    with pytest.raises(DatasetError, match="no colour image"):
        evaluate_depth_dataset(stub, open_dataset("nyu", tmp_path / "d"), colour=True)
