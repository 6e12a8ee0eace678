"""The learned merge's fitting path (``benchmarks/bench_local_fusion.py --fit`` / ``--demo``) on
constructed demo folders: it is how the shipped merge is reproduced, so it is tested."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from benchmarks import bench_local_fusion as bench
from handctl.body.hand import N_JOINTS, forward_kinematics, hand_shape_from_anthropometry
from handctl.body.hand import sample_angles as sample
from handctl.fusion.learned_merge import load_learned_merge


def _folder(root: Path, subject: str, seed: int, n: int = 300) -> Path:
    """A demo folder holding only the benchmark's caches: a depth track and the glove inputs."""
    rng = np.random.default_rng(seed)
    shape = hand_shape_from_anthropometry(0.185, rng)
    truth = np.stack([0.15 + 0.6 * sample(rng).clip(-0.2, 1.0) for _ in range(n)])
    R = Rotation.random(n, random_state=seed).as_matrix()
    joints = forward_kinematics(truth, shape) @ np.swapaxes(R, -1, -2) + np.array([0, 0.05, 0.45])
    joints = joints + rng.normal(0.0, 0.004, joints.shape)
    found = rng.uniform(size=n) < 0.8
    joints[~found] = np.nan
    folder = root / subject
    folder.mkdir()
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
        glove=0.7 * truth + 0.25 + rng.normal(0.0, 0.05, truth.shape),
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
    fitted = bench.fit_learned_from_demos(train, out, cache=True)
    assert fitted["subjects"] == ["train-9900", "train-9901", "train-9902"]
    learned = load_learned_merge(out)
    assert learned.provenance["merge_frames"] == fitted["merge_frames"] > 500

    held_out = _folder(tmp_path, "eval-9900", 10)
    report = bench.demo_accuracy([held_out], learned, bench.load_error_model(), cache=True)
    local = report["users"][0]["local"]
    # The constructed glove's gain and offset are common to every user: recalibrated away.
    assert local["glove"]["joint_mae_rad"] < 0.6 * local["glove_raw"]["joint_mae_rad"]
    # Accurate depth (4 mm joint noise) improves on the recalibrated glove.
    assert local["merged_learned"]["over_best_single"]["joint_mae"] < 1.0


def test_fit_refuses_users_that_are_not_training_subjects(tmp_path: Path) -> None:
    folder = _folder(tmp_path, "eval-9901", 0)
    with pytest.raises(SystemExit, match="not a training subject"):
        bench.fit_learned_from_demos([folder], tmp_path / "x.json", cache=True)
    assert not (tmp_path / "x.json").exists()
