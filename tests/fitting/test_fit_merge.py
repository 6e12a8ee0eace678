"""The learned merge's fitting path (``handctl fit merge``, :mod:`handctl.fitting.merge`) and the
benchmark that scores it (``benchmarks/bench_local_fusion.py --demo``) on constructed user
folders: it is how the shipped merge is reproduced, so it is tested."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks import bench_local_fusion as bench
from handctl.body.hand import N_JOINTS, forward_kinematics, hand_shape_from_anthropometry
from handctl.body.hand import sample_angles as sample
from handctl.errors import ConfigError
from handctl.fitting import inputs as fit_inputs
from handctl.fitting import merge as fit
from handctl.fitting.artifacts import shipped_artifacts
from handctl.fusion.error_model import load_error_model
from handctl.fusion.learned_merge import load_learned_merge
from handctl.fusion.temporal import TemporalMergeParams
from handctl.provenance import fitted_through, read_manifest


def _artifacts() -> dict[str, dict[str, str]]:
    """What ``handctl fit data`` records of a folder's run: the shipped artifacts."""
    ship = shipped_artifacts()
    return fitted_through({k: ship[k] for k in ("depth_weights", "glove_base", "label_prior")})


def fit_merge(folders: list[Path], out: Path, **kw: object) -> dict:
    """:func:`handctl.fitting.merge.fit_merge` as the tests call it (any tree)."""
    return fit.fit_merge(folders, out, command="test", allow_dirty=True, **kw)  # type: ignore[arg-type]


def _motions(n: int = 150) -> list[np.ndarray]:
    """Two constructed finger motions (a library as motion_library gives): poses scattered
    about two random centres, far apart from each other."""
    rng = np.random.default_rng(99)
    centres = [0.15 + 0.6 * sample(rng).clip(-0.2, 1.0) for _ in range(2)]
    return [c + rng.normal(0.0, 0.08, (n, c.shape[0])) for c in centres]


def _folder(
    root: Path,
    subject: str,
    seed: int,
    n: int = 300,
    glove_bias: tuple[float, float] = (0.25, 0.25),
    glove_gain: float = 0.7,
    glove_noise: float = 0.05,
) -> Path:
    """A user folder holding only the fits' caches (a depth track and the glove inputs), the
    subject's (empty) profile folder and a ``demo.json`` naming the shipped artifacts.

    The hand plays the two :func:`_motions` one after the other (with a little pose noise); the
    glove has the gain ``glove_gain``, in motion k the offset ``glove_bias[k]``, and white noise
    of ``glove_noise`` rad.
    """
    rng = np.random.default_rng(seed)
    shape = hand_shape_from_anthropometry(0.185, rng)
    lib = _motions(n // 2)
    truth = np.concatenate(lib) + rng.normal(0.0, 0.005, (n, lib[0].shape[1]))
    bias = np.repeat(np.asarray(glove_bias), n // 2)[:, None]
    R = Rotation.random(n, random_state=seed).as_matrix()
    joints = forward_kinematics(truth, shape) @ np.swapaxes(R, -1, -2) + np.array([0, 0.05, 0.45])
    joints = joints + rng.normal(0.0, 0.004, joints.shape)
    found = rng.uniform(size=n) < 0.8
    joints[~found] = np.nan
    folder = root / subject
    (folder / "subjects" / subject).mkdir(parents=True)
    (folder / "demo.json").write_text(json.dumps({"subject": subject, "artifacts": _artifacts()}))
    (folder / "fit-data.json").write_text("{}")  # finished (handctl fit data)
    np.savez(
        folder / "test.track.npz",
        t=np.arange(n, dtype=np.int64) * 33_333_333,
        found=found,
        joints=joints,
        alpha=np.where(found[:, None], rng.uniform(0.7, 1.0, (n, N_JOINTS)), 0.0),
        amb=np.zeros(n, dtype=bool),
        fing=np.zeros((n, 5), dtype=bool),
    )
    np.savez(
        folder / "test.inputs.npz",
        subject=subject,
        glove=glove_gain * truth + bias + rng.normal(0.0, glove_noise, truth.shape),
        truth=truth,
        bones=shape.bone_lengths_m,
        offsets=shape.base_offsets_m,
        width=shape.wrist_width_m,
        palm=shape.palm_centre_m,
    )
    return folder


def test_fit_on_training_folders_and_score_a_held_out_one(tmp_path: Path) -> None:
    train = [_folder(tmp_path, f"train-990{i}", i) for i in range(3)]
    out = tmp_path / "learned.json"
    # Three users are too few to select the temporal stage on halves of them: it is given, and
    # off (this glove's error is white noise, which no smoothing across frames can follow).
    off = TemporalMergeParams(smoothing_tau_s=0.0, bias_gain=0.0)
    fitted = fit_merge(train, out, ridges=(1e-4, 1e-4), temporal=off, mean_weight=1.0)
    assert fitted["subjects"] == ["train-9900", "train-9901", "train-9902"]
    learned = load_learned_merge(out)
    assert learned.provenance["merge_frames"] == fitted["merge_frames"] > 400
    assert learned.provenance["ridge_per_frame"] == {"recalibration": 1e-4, "merge": 1e-4}
    assert learned.provenance["mean_weight"] == fitted["mean_weight"] == 1.0
    # The manifest names the users and the artifacts their folders were made through.
    manifest = read_manifest(out)
    assert manifest is not None and manifest.kind == "learned_merge"
    assert list(manifest.users) == fitted["subjects"]
    assert manifest.fitted_through == _artifacts()
    assert manifest.config["ridge_per_frame"] == {"recalibration": 1e-4, "merge": 1e-4}

    held_out = _folder(tmp_path, "eval-9900", 10)
    report = bench.demo_accuracy([held_out], learned, load_error_model(), cache=True)
    local = report["users"][0]["local"]
    # The constructed glove's gain and offset are common to every user: recalibrated away.
    assert local["glove"]["joint_mae_rad"] < 0.6 * local["glove_raw"]["joint_mae_rad"]
    # Accurate depth (4 mm joint noise) improves on the recalibrated glove.
    assert local["merged_learned"]["over_best_single"]["joint_mae"] < 1.0


def test_fit_refuses_users_that_are_not_training_subjects(tmp_path: Path) -> None:
    folder = _folder(tmp_path, "eval-9901", 0)
    with pytest.raises(ConfigError, match="not a training subject"):
        fit_merge([folder], tmp_path / "x.json", cache=True)
    assert not (tmp_path / "x.json").exists()


def test_fit_refuses_the_depth_networks_own_training_subjects(tmp_path: Path) -> None:
    # The shipped network was trained on renders of train-0000 to train-0479: its depth is
    # better on those hands than on a new user's, and a merge fitted there trusts it too much.
    seen = fit_inputs.depth_training_subjects()
    assert "train-0005" in seen and "train-9900" not in seen
    folder = _folder(tmp_path, "train-0005", 0)
    with pytest.raises(ConfigError, match="depth network was trained on renders of 'train-0005'"):
        fit_merge([folder], tmp_path / "x.json", cache=True)
    assert not (tmp_path / "x.json").exists()


def test_depth_training_subjects_are_read_from_the_sidecar(tmp_path: Path) -> None:
    weights = tmp_path / "net.pt"
    weights.with_suffix(".json").write_text(
        '{"train_config": {"data": {"subject_prefix": "sim", "n_takes": 3}}}'
    )
    assert fit_inputs.depth_training_subjects(weights) == {"sim-0000", "sim-0001", "sim-0002"}
    weights.with_suffix(".json").write_text('{"network": {}}')  # an older sidecar: unknown
    assert fit_inputs.depth_training_subjects(weights) == frozenset()


def test_the_mean_weight_is_the_merges_and_leaves_the_recalibration_alone(tmp_path: Path) -> None:
    inputs = fit_inputs.training_inputs(
        [_folder(tmp_path, f"train-995{i}", i, n=200) for i in range(2)], cache=True
    )
    every = [np.ones(len(inp["truth"]), bool) for inp in inputs]
    plain, _, _ = fit.fit_learned(inputs, every, 1e-4, 1e-4, mean_weight=0.0)
    weighted, _, _ = fit.fit_learned(inputs, every, 1e-4, 1e-4, mean_weight=30.0)
    # The recalibrated glove is the engine's output wherever depth has no pose.
    np.testing.assert_array_equal(plain.glove_weights, weighted.glove_weights)
    assert np.abs(plain.merge_weights - weighted.merge_weights).max() > 1e-3


def test_motion_sequence_names_the_nearest_motion_and_leaves_others_out() -> None:
    lib = _motions()
    frames = np.stack([lib[1][10] + 0.01, lib[0][100], lib[0][0] + 1.0, np.full(21, np.nan)])
    assert fit_inputs.motion_sequence(frames, lib).tolist() == [1, 0, -1, -1]


def test_motion_folds_check_on_users_and_motion_they_did_not_fit() -> None:
    inputs = [{"truth": np.zeros((4, 21)), "motion": np.array([0, 0, 1, -1])} for _ in range(4)]
    folds = fit.motion_folds(inputs)
    assert len(folds) == 4  # two halves of the users x two motions
    for rows, check_users, motion in folds:
        fitted_users = {i for i, r in enumerate(rows) if r.any()}
        assert fitted_users and not fitted_users & set(check_users)
        assert all((inputs[i]["motion"][r] == motion).all() for i, r in enumerate(rows))


def test_select_ridges_holds_out_motion_not_just_users(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The glove's offset differs between the two motions: a recalibration fitted on one motion
    # makes the glove worse on the other, though it is right for any user on the same motion.
    # Checked on held-out users of the *same* motion, the weak ridge would win.
    train = [
        _folder(tmp_path, f"train-980{i}", i, n=300, glove_bias=(0.3, -0.3), glove_gain=1.0)
        for i in range(6)
    ]
    monkeypatch.setattr(fit, "RIDGE_GRID_RECAL", (1e-4, 30.0))
    monkeypatch.setattr(fit, "RIDGE_GRID_MERGE", (1e-4,))
    inputs = fit_inputs.training_inputs(train, cache=True)
    for inp in inputs:
        inp["motion"] = fit_inputs.motion_sequence(inp["truth"], _motions(150))
    picked = fit.select_ridges(inputs)
    assert picked["ridge_recal"] == 30.0
    weak, strong = picked["grid"]
    assert weak["recal_over_glove_raw"] > 1.2 > strong["recal_over_glove_raw"]
    # The control: on held-out users of the motion it was fitted on, the weak ridge is right.
    rows = [(inp["motion"] == 0) & (i % 2 == 0) for i, inp in enumerate(inputs)]
    fitted_on_one, _, _ = fit.fit_learned(inputs, rows, 1e-4, 1e-4)
    same = fit.merged_accuracy(fitted_on_one, inputs[1], inputs[1]["motion"] == 0)["joint_mae_rad"]
    assert same["glove"] < 0.5 * same["glove_raw"]

    out = tmp_path / "learned.json"
    fitted = fit_merge(
        train,
        out,
        cache=True,
        library=_motions(150),
        temporal=TemporalMergeParams(bias_gain=0.0),
        mean_weight=0.0,
    )
    assert fitted["ridge_selection"]["ridge_recal"] == 30.0
    assert load_learned_merge(out).provenance["ridge_per_frame"]["recalibration"] == 30.0
    # Without the sequences (library takes), regions of pose space stand in for them: here they
    # are the two constructed motions, and the selection is the same.
    regions = fit_inputs.pose_regions(inputs)
    assert len(regions) == 2
    for inp in inputs:
        by_region = fit_inputs.motion_sequence(inp["truth"], regions)
        assert len(np.unique(by_region)) == 2
        # The same split as the sequences', up to the regions' order.
        assert abs(np.corrcoef(by_region, inp["motion"])[0, 1]) > 0.99
    plain = fit_merge(
        train,
        tmp_path / "plain.json",
        cache=True,
        temporal=TemporalMergeParams(bias_gain=0.0),
        mean_weight=0.0,
    )
    assert plain["ridge_selection"]["ridge_recal"] == 30.0


def test_novel_motion_scores_a_merge_on_the_motion_it_left_out(tmp_path: Path) -> None:
    def folders(prefix: str, seeds: range) -> list[Path]:
        return [
            _folder(tmp_path, f"{prefix}-97{i:02d}", i, glove_bias=(0.3, -0.3), glove_gain=1.0)
            for i in seeds
        ]

    train, held_out = folders("train", range(4)), folders("eval", range(10, 12))
    out = tmp_path / "learned.json"
    fit_merge(train, out, ridges=(1e-4, 1e-4), mean_weight=1.0)
    learned = load_learned_merge(out)
    report = bench.novel_motion(train, held_out, learned, cache=True, library=_motions(150))
    assert report["ridge_per_frame"] == {"recalibration": 1e-4, "merge": 1e-4}
    assert report["mean_weight"] == 1.0  # the refits use the learned merge's
    assert set(report["mean_angle_dev_rad"]) == set(report["joint_mae_rad"])
    # Fitted on one motion's offset, the recalibration makes the glove worse on the other.
    assert report["over_glove_raw"]["glove"] > 1.2
    assert set(report["joint_mae_rad"]) == {
        "glove_raw",
        "glove",
        "merged",
        "merged_temporal",  # the fit chose a temporal stage: the refit goes through it too
        "merged_alpha",
    }


def test_select_settings_carries_a_per_user_glove_bias_it_can_see(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Each user's glove is off by its own offset (no common part to recalibrate away); depth is
    # accurate where it finds the hand (80 % of frames). A bias learned from depth is what the
    # glove-only frames need, so a gain above 0 must win, on users the merge was not fitted on.
    def user(name: str, seed: int, bias: float) -> Path:
        return _folder(
            tmp_path, name, seed, n=400, glove_bias=(bias, bias), glove_gain=1.0, glove_noise=0
        )

    train = [user(f"train-960{i}", i, b) for i, b in enumerate((0.25, -0.2, 0.3, -0.25))]
    inputs = fit_inputs.training_inputs(train, cache=True)
    # A strong recalibration ridge: with four users an affine map of the glove angles could
    # tell the users apart by their offsets and learn each one's.
    ridges = (30.0, 0.03)
    with pytest.raises(ConfigError, match="needs each input's motion"):
        fit.select_settings(inputs, ridges, mean_weights=(0.0, 30.0))
    for inp in inputs:
        inp["motion"] = fit_inputs.motion_sequence(inp["truth"], _motions(200))
    grid = tuple((s, 10.0, g) for s in (0.0, 0.03) for g in (0.0, 0.3, 0.7))
    picked = fit.select_settings(inputs, ridges, mean_weights=(0.0, 30.0), temporal_grid=grid)
    assert picked["temporal"].bias_gain > 0.0
    by_gain, by_weight = {}, {}
    for row in picked["grid"]:
        score = row["merged_over_glove_joint_mae"] + row["merged_over_glove_mean_angle_dev"]
        by_gain.setdefault(row["bias_gain"], []).append(score)
        by_weight.setdefault(row["mean_weight"], []).append(score)
    assert min(by_gain[0.7]) < min(by_gain[0.0]) - 0.05
    # Every weight is fitted and scored with every temporal setting; the best pair wins.
    assert len(picked["grid"]) == 2 * len(grid)
    assert by_weight[0.0] != by_weight[30.0]
    # The weight is chosen on held-out users plus held-out motion, the temporal stage for it.
    scores = {w["mean_weight"]: w for w in picked["weights"]}
    for w, row in scores.items():
        assert row["held_out_users"] == min(by_weight[w])
        assert row["score"] == row["held_out_users"] + row["held_out_motion"]
    assert picked["mean_weight"] == min(scores, key=lambda w: scores[w]["score"])
    chosen = [r for r in picked["grid"] if r["mean_weight"] == picked["mean_weight"]]
    top = min(
        chosen,
        key=lambda r: r["merged_over_glove_joint_mae"] + r["merged_over_glove_mean_angle_dev"],
    )
    assert picked["temporal"].bias_gain == top["bias_gain"]

    out = tmp_path / "learned.json"
    monkeypatch.setattr(fit, "TEMPORAL_GRID", grid)
    fitted = fit_merge(train, out, cache=True, ridges=ridges, mean_weight=0.0)
    learned = load_learned_merge(out)
    assert learned.temporal is not None and learned.temporal.to_dict() == fitted["temporal"]
    assert learned.provenance["mean_weight"] == fitted["mean_weight"] == 0.0
    assert len(fitted["settings_selection"]) == len(grid)  # the weight was given
    assert learned.provenance["settings_selection"] == (
        "mean weight given (--mean-weight); temporal stage on held-out training users "
        "(select_settings)"
    )
    held_out = user("eval-9600", 20, 0.15)
    report = bench.demo_accuracy([held_out], learned, load_error_model(), cache=True)
    local = report["users"][0]["local"]
    # The engine's output (through the temporal stage) against the merge frame by frame.
    assert (
        local["merged_learned"]["mean_angle_dev_rad"]
        < local["merged_learned_per_frame"]["mean_angle_dev_rad"]
    )


def test_the_error_model_is_fitted_on_training_folders_with_a_manifest(tmp_path: Path) -> None:
    from handctl.fitting.error_model import fit_error_model_from_folders

    train = [_folder(tmp_path, f"train-993{i}", i) for i in range(3)]
    out = tmp_path / "error_model.json"
    fitted = fit_error_model_from_folders(train, out, command="test", allow_dirty=True)
    model = load_error_model(out)
    assert fitted["subjects"] == ["train-9930", "train-9931", "train-9932"]
    assert model.provenance["frames"] == fitted["frames"] > 400
    assert ((model.weight >= 0.0) & (model.weight <= 1.0)).all()
    # Minimum-variance weights: a noisier glove gives depth more weight.
    noisy = [_folder(tmp_path / "noisy", f"train-993{i}", i, glove_noise=0.4) for i in range(3)]
    louder = fit_error_model_from_folders(noisy, tmp_path / "n.json", command="t", allow_dirty=True)
    assert louder["mean_weight"] > fitted["mean_weight"] + 0.1
    manifest = read_manifest(out)
    assert manifest is not None and manifest.kind == "error_model"
    assert manifest.fitted_through == _artifacts() and list(manifest.users) == fitted["subjects"]
    with pytest.raises(ConfigError, match="not a training subject"):
        fit_error_model_from_folders(
            [_folder(tmp_path, "eval-9930", 0)], tmp_path / "x.json", command="t", allow_dirty=True
        )


def test_folders_made_through_other_artifacts_are_not_fitted_together(tmp_path: Path) -> None:
    train = [_folder(tmp_path, f"train-994{i}", i) for i in range(2)]
    meta = json.loads((train[1] / "demo.json").read_text())
    meta["artifacts"]["depth_weights"]["sha256"] = "0" * 64  # an older depth network's run
    (train[1] / "demo.json").write_text(json.dumps(meta))
    with pytest.raises(ConfigError, match="made through other depth_weights"):
        fit_merge(train, tmp_path / "x.json", ridges=(1e-4, 1e-4), mean_weight=1.0)
    (train[1] / "demo.json").write_text(json.dumps({"subject": "train-9941"}))  # an older demo
    with pytest.raises(ConfigError, match="does not name the artifacts"):
        fit_merge(train, tmp_path / "x.json", ridges=(1e-4, 1e-4), mean_weight=1.0)
    assert not (tmp_path / "x.json").exists()


def test_the_label_prior_refuses_users_a_fit_may_not_see(tmp_path: Path) -> None:
    from handctl.fitting.label_prior import fit_label_prior_from_folders

    for name in ("eval-9950", "train-0007"):
        with pytest.raises(ConfigError, match=r"not a training subject|trained on renders"):
            fit_label_prior_from_folders(
                [_folder(tmp_path, name, 0)], tmp_path / "p.json", command="t", allow_dirty=True
            )
    assert not (tmp_path / "p.json").exists()


def test_fit_merge_command_refuses_a_dirty_tree_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from handctl import provenance
    from handctl.cli.main import main

    train = [_folder(tmp_path / "data", f"train-996{i}", i) for i in range(3)]
    monkeypatch.setattr(provenance, "git_revision", lambda: "abc-dirty")
    out = tmp_path / "m.json"
    args = ["fit", "merge", str(tmp_path / "data"), "--out", str(out), "--ridges", "1e-4", "1e-4"]
    args += ["--mean-weight", "1", "--temporal", "0", "10", "0", "-q"]
    assert main(args) == 2
    assert "uncommitted changes" in capsys.readouterr().err and not out.exists()
    assert (train[0] / "test.track.npz").stat().st_size > 0  # untouched caches
    assert main([*args, "--allow-dirty"]) == 0
    manifest = read_manifest(out)
    assert manifest is not None and manifest.dirty and manifest.git_revision == "abc"
    assert manifest.command.startswith("handctl fit merge")
