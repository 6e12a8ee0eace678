"""``handctl eval`` end to end on a recorded 3 s simulated take, and its bad-input errors.

The estimator is a stand-in injected through ``handctl.evaluation.run.load_estimator`` (the
documented hook): it finds the nearest blob in the depth image and puts every joint there, so the
run is fast and its outputs are real but coarse. It sees only the depth image and intrinsics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from handctl.cli.main import main
from handctl.config.loader import load_toml
from handctl.geometry.camera import CameraIntrinsics
from handctl.session.reader import SessionReader
from handctl.session.strip import strip_truth
from handctl.session.topics import DEPTH_IMAGE, DEPTH_INFO, IMU_HEAD, TRUTH_HAND_JOINTS
from handctl.session.writer import SessionWriter

N_JOINTS = 23
HEATMAP = 32


NEAR_MM = (100, 700)


def blob_centre(depth_mm: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray | None:
    """Centre of mass (3,) m in Sc of the pixels nearer than 0.7 m; None below 300 pixels."""
    near = (depth_mm > NEAR_MM[0]) & (depth_mm < NEAR_MM[1])
    if near.sum() < 300:
        return None
    v, u = np.nonzero(near)
    z = depth_mm[v, u].mean() / 1000.0
    return np.array(
        [
            (u.mean() - intrinsics.cx) * z / intrinsics.fx,
            (v.mean() - intrinsics.cy) * z / intrinsics.fy,
            z,
        ]
    )


@dataclass
class BlobEstimator:
    """Nearest-blob stand-in for DepthPoseEstimator: joints at the blob's centre of mass."""

    calls: int = 0

    def estimate(
        self, depth_mm: np.ndarray, intrinsics: CameraIntrinsics, hint_Sc: np.ndarray | None = None
    ) -> SimpleNamespace:
        from handctl.perception.confidence import ambiguity, joint_confidences

        assert depth_mm.dtype == np.uint16 and depth_mm.shape == intrinsics.shape
        assert hint_Sc is None
        self.calls += 1
        centre = blob_centre(depth_mm, intrinsics)
        if centre is None:
            return SimpleNamespace(
                found=False,
                joints_Sc=np.full((N_JOINTS, 3), np.nan),
                heatmaps=np.zeros((N_JOINTS, HEATMAP, HEATMAP)),
                alpha=np.zeros(N_JOINTS),
                ambiguity=ambiguity(np.zeros(N_JOINTS)),
            )
        near = (depth_mm > NEAR_MM[0]) & (depth_mm < NEAR_MM[1])
        # Heatmaps: one blob per joint whose spread grows with the depth spread of the blob,
        # so that alpha varies from frame to frame.
        spread = 1.0 + depth_mm[near].std() / 10.0
        yy, xx = np.mgrid[0:HEATMAP, 0:HEATMAP]
        rng = np.random.default_rng(self.calls)
        peaks = rng.uniform(8, 24, size=(N_JOINTS, 2))
        heatmaps = np.exp(
            -((yy[None] - peaks[:, 0, None, None]) ** 2 + (xx[None] - peaks[:, 1, None, None]) ** 2)
            / (2.0 * spread**2)
        )
        alpha, _ = joint_confidences(heatmaps)
        return SimpleNamespace(
            found=True,
            joints_Sc=np.tile(centre, (N_JOINTS, 1)),
            heatmaps=heatmaps,
            alpha=alpha,
            ambiguity=ambiguity(alpha),
        )


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("take") / "occlusion.mcap"
    rc = main(
        [
            "record",
            "--quiet",
            "--scenario",
            "occlusion",
            "--duration",
            "3",
            "--seed",
            "2",
            "--out",
            str(path),
        ]
    )
    assert rc == 0
    return path


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> BlobEstimator:
    estimator = BlobEstimator()
    calls: list[tuple[str | None, str]] = []

    def load(model: str | None, device: str) -> BlobEstimator:
        calls.append((model, device))
        return estimator

    monkeypatch.setattr("handctl.evaluation.run.load_estimator", load)
    estimator.load_calls = calls  # type: ignore[attr-defined]
    return estimator


def test_eval_writes_metrics_config_and_plots(
    take: Path, fake: BlobEstimator, tmp_path: Path
) -> None:
    out = tmp_path / "report"
    rc = main(["eval", str(take), "--out", str(out), "--every", "3", "--quiet", "--subject", "ci"])
    assert rc == 0
    assert fake.load_calls == [(None, "cpu")]  # type: ignore[attr-defined]
    with SessionReader(take) as reader:
        total = reader.topics()[DEPTH_IMAGE].count
        truth = [s.value for s in reader.samples_of(TRUTH_HAND_JOINTS)][::3]
        info = next(iter(reader.samples_of(DEPTH_INFO))).value
        depths = [s.value.depth_mm for s in reader.samples_of(DEPTH_IMAGE)][::3]
    views = [t.view_state for t in truth]
    # The error the report should give, computed here from the frames and truth directly.
    intr = CameraIntrinsics(
        info.width, info.height, info.K[0, 0], info.K[1, 1], info.K[0, 2], info.K[1, 2]
    )
    expected = []
    for depth, t in zip(depths, truth, strict=True):
        centre = blob_centre(depth, intr)
        if centre is not None and int(t.view_state) >= 2:
            expected.append(1000.0 * np.linalg.norm(t.positions - centre, axis=1))
    expected_mm = np.concatenate(expected)
    report = json.loads((out / "metrics.json").read_text())
    p = report["perception"]
    n = len(range(0, total, 3))
    assert p["frames"] == n and p["frames_total"] == total
    assert p["truth"] == "present"
    counts = p["frames_by_view_state"]
    assert sum(counts.values()) == n and counts["no_truth"] == 0
    assert counts["occluded"] == sum(int(v) == 1 for v in views)
    assert counts["visible"] == sum(int(v) == 3 for v in views)
    err = p["joint_error_mm"]
    assert err["n_joints"] == expected_mm.size > 0
    assert err["mean"] == pytest.approx(expected_mm.mean())
    assert err["median"] == pytest.approx(np.median(expected_mm))
    assert err["p90"] == pytest.approx(np.percentile(expected_mm, 90))
    for key in ("occluded_frames_ambiguous", "clear_frames_confident", "clear_frames_missed"):
        assert p[key] is None or 0.0 <= p[key] <= 1.0
    assert p["confidence_auroc"] is None or 0.0 <= p["confidence_auroc"] <= 1.0
    assert p["timing"]["ms_per_frame_mean"] > 0 and p["timing"]["frames_per_s"] > 0
    assert p["model"]["requested"] == "default"
    assert report["meta"]["subject"] == "ci"
    assert report["meta"]["session_record"]["scenario"] == "occlusion"
    # one estimate per replayed frame, plus the re-run of each figure's frame
    figures = sorted((out / "plots").glob("confidence_*.png"))
    assert 1 <= len(figures) <= 3
    assert fake.calls == n + len(figures)
    assert (out / "plots" / "alpha_vs_error.png").stat().st_size > 1000
    assert sorted(p["plots"]) == sorted(
        str(f.relative_to(out)) for f in [*figures, out / "plots" / "alpha_vs_error.png"]
    )
    config = load_toml(out / "config.toml")
    assert config["every"] == 3 and config["device"] == "cpu" and config["subject"] == "ci"
    assert config["session"] == str(take) and "frames" not in config

    # A second part of the report (a later issue's section) survives a re-run of perception.
    report["calibration"] = {"kept": True}
    (out / "metrics.json").write_text(json.dumps(report))
    assert main(["eval", str(take), "--out", str(out), "--frames", "4", "--quiet"]) == 0
    again = json.loads((out / "metrics.json").read_text())
    assert again["calibration"] == {"kept": True} and again["perception"]["frames"] == 4


def test_eval_without_truth_reports_sensor_figures(
    take: Path, fake: BlobEstimator, tmp_path: Path
) -> None:
    real = tmp_path / "real.mcap"
    strip_truth(take, real)
    out = tmp_path / "report"
    assert main(["eval", str(real), "--out", str(out), "--frames", "6", "--quiet"]) == 0
    p = json.loads((out / "metrics.json").read_text())["perception"]
    assert p["truth"] == "absent" and p["frames"] == 6
    assert 0.0 <= p["hand_found_share"] <= 1.0 and 0.0 <= p["hand_ambiguous_share"] <= 1.0
    assert "joint_error_mm" not in p and "confidence_auroc" not in p
    assert not (out / "plots" / "alpha_vs_error.png").exists()


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_eval_rejects_what_is_not_a_session(
    tmp_path: Path, fake: BlobEstimator, capsys: pytest.CaptureFixture[str]
) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("not a session")
    assert main(["eval", str(text), "--out", str(tmp_path / "r")]) != 0
    assert "not an MCAP file" in _one_error_line(capsys)
    assert main(["eval", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "r")]) != 0
    assert "does not exist" in _one_error_line(capsys)
    assert fake.calls == 0


def test_eval_rejects_a_session_without_depth(
    tmp_path: Path, fake: BlobEstimator, capsys: pytest.CaptureFixture[str]
) -> None:
    from handctl.session.samples import ImuSample

    path = tmp_path / "imu_only.mcap"
    with SessionWriter(path) as writer:
        writer.write(IMU_HEAD, ImuSample(1, "Sh", [1.0, 0, 0, 0], [0.0] * 3, [0.0] * 3), 1)
    assert main(["eval", str(path), "--out", str(tmp_path / "r")]) != 0
    assert "no depth frames" in _one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def test_eval_rejects_bad_options_and_unwritable_out(
    take: Path, tmp_path: Path, fake: BlobEstimator, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["eval", str(take), "--out", str(blocker)]) != 0
    assert "cannot write the report" in _one_error_line(capsys)
    assert main(["eval", str(take), "--out", str(blocker / "sub")]) != 0
    assert "cannot write the report" in _one_error_line(capsys)
    out = str(tmp_path / "r")
    assert main(["eval", str(take), "--out", out, "--frames", "2", "--every", "2"]) != 0
    assert "not both" in _one_error_line(capsys)
    assert main(["eval", str(take), "--out", out, "--every", "0"]) != 0
    assert "must be positive" in _one_error_line(capsys)
    assert main(["eval", str(take), "--out", out, "--device", "tpu"]) != 0
    assert "--device" in _one_error_line(capsys)
    assert fake.calls == 0


def _random_weights(path: Path) -> Path:
    """A tiny untrained network saved as weights + JSON sidecar, as training writes them."""
    import dataclasses

    import torch

    from handctl.perception.network import NetworkConfig, build_network

    torch.manual_seed(0)
    config = NetworkConfig(input_size=32, width=4, top_k=8)
    torch.save(build_network(config).state_dict(), path)
    sidecar = {"format": "handctl depth_pose v1", "network": dataclasses.asdict(config)}
    path.with_suffix(".json").write_text(json.dumps(sidecar))
    return path


def test_eval_with_a_tiny_random_weight_model(
    take: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The real estimator end to end (crop, network, confidence) with random weights."""
    pytest.importorskip(
        "handctl.perception.estimator", reason="DepthPoseEstimator (issue 3, P2) not landed yet"
    )
    weights = _random_weights(tmp_path / "tiny.pt")
    out = tmp_path / "report"
    rc = main(
        [
            "eval",
            str(take),
            "--out",
            str(out),
            "--frames",
            "5",
            "--quiet",
            "--model",
            str(weights),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    p = json.loads((out / "metrics.json").read_text())["perception"]
    assert p["frames"] == 5 and p["truth"] == "present"
    assert p["model"]["path"] == str(weights.resolve())
    assert p["model"]["sidecar"]["format"].startswith("handctl depth_pose")
    assert p["model"]["sidecar"]["network"]["width"] == 4
    assert p["timing"]["ms_per_frame_mean"] > 0
    if p["hand_found_share"] > 0:
        assert list((out / "plots").glob("confidence_*.png"))

    # The no-leak check: with every /truth/* topic stripped, the same pipeline still runs.
    real = tmp_path / "real.mcap"
    strip_truth(take, real)
    out2 = tmp_path / "report-real"
    rc = main(
        [
            "eval",
            str(real),
            "--out",
            str(out2),
            "--frames",
            "3",
            "--quiet",
            "--model",
            str(weights),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    p2 = json.loads((out2 / "metrics.json").read_text())["perception"]
    assert p2["truth"] == "absent" and p2["frames"] == 3
    capsys.readouterr()
    rc = main(["eval", str(take), "--out", str(out), "--model", str(tmp_path / "none.pt")])
    assert rc != 0
    assert "weights not found" in _one_error_line(capsys)
