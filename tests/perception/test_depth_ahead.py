"""Depth poses computed ahead in a worker process give the replay exactly the estimates of the
in-process estimator, and anything unexpected (other frames, hints, a failing worker) falls
back on that estimator instead of giving wrong poses."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from handctl.cli.main import main
from handctl.evaluation.fusion import replay_fusion
from handctl.fusion.engine import FusionParams
from handctl.fusion.setup import build_setup
from handctl.perception.ahead import DepthPosesAhead, frame_fingerprint
from handctl.perception.estimator import DepthPoseEstimator


@pytest.fixture(scope="module")
def takes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("ahead")
    out = []
    for seed in (5, 6):
        path = folder / f"free-{seed}.mcap"
        args = ["record", "--quiet", "--scenario", "free", "--subject", "ci-ahead"]
        assert main([*args, "--duration", "4", "--seed", str(seed), "--out", str(path)]) == 0
        out.append(path)
    return out[0], out[1]


@pytest.fixture(scope="module")
def estimator() -> DepthPoseEstimator:
    import torch

    torch.set_num_threads(1)
    return DepthPoseEstimator.load()


class LinearGlove:
    def predict(self, readings: Any) -> np.ndarray:
        return 0.02 * np.asarray(readings, dtype=np.float64)[:, :21]


def _replay(take: Path, depth: Any) -> np.ndarray:
    params = FusionParams(depth_batch=8)
    setup, _ = build_setup(
        take, None, depth_estimator=depth, glove_model=LinearGlove(), params=params
    )
    replay = replay_fusion(take, setup)
    return np.array(
        [
            [e.t_ns, *e.p_Sc, *e.angles, *e.joints_Sc.ravel(), *e.alpha, e.depth_found]
            for e in replay.estimates
        ]
    )


def test_the_worker_gives_the_in_process_estimates(
    takes: tuple[Path, Path], estimator: DepthPoseEstimator
) -> None:
    take, other = takes
    reference = _replay(take, estimator)
    assert reference[:, -1].sum() >= 10  # hands were found: the camera path is compared
    with DepthPosesAhead(take, estimator, batch=8) as ahead:
        np.testing.assert_array_equal(_replay(take, ahead), reference)
        assert ahead.fallback_batches == 0 and ahead.compute_s > 0
    # Closed, it still answers: in process.
    np.testing.assert_array_equal(_replay(take, ahead), reference)
    assert ahead.fallback_batches > 0
    # Set up for one take, used on another: every frame's fingerprint differs, and the
    # estimates are still the in-process estimator's.
    with DepthPosesAhead(take, estimator, batch=8) as ahead:
        np.testing.assert_array_equal(_replay(other, ahead), _replay(other, estimator))
        assert ahead.fallback_batches > 0


def test_a_worker_that_fails_leaves_the_estimator_in_process(
    tmp_path: Path, takes: tuple[Path, Path], estimator: DepthPoseEstimator
) -> None:
    take = takes[0]
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(b"not a session")
    with DepthPosesAhead(damaged, estimator, batch=8) as ahead:
        np.testing.assert_array_equal(_replay(take, ahead), _replay(take, estimator))
        assert ahead.fallback_batches > 0


def test_hints_and_odd_input(estimator: DepthPoseEstimator, tmp_path: Path) -> None:
    from handctl.errors import HandctlError
    from handctl.geometry.camera import CameraIntrinsics

    with pytest.raises(HandctlError, match="batch must be positive"):
        DepthPosesAhead(tmp_path / "x.mcap", estimator, batch=0)
    intr = CameraIntrinsics(640, 480, 600.0, 600.0, 319.5, 239.5)
    frame = np.full((480, 640), 500, dtype=np.uint16)
    ahead = DepthPosesAhead(tmp_path / "missing.mcap", estimator, batch=1)
    try:
        # A hint is not something the worker knows: the frame is estimated in process.
        pose = ahead.estimate(frame, intr, np.array([0.0, 0.0, 0.5]))
        expected = estimator.estimate(frame, intr, np.array([0.0, 0.0, 0.5]))
        np.testing.assert_array_equal(pose.alpha, expected.alpha)
        assert ahead.fallback_batches == 1 and ahead._proc is None
    finally:
        ahead.close()


def test_fingerprint_sees_a_changed_pixel() -> None:
    rng = np.random.default_rng(0)
    a = rng.integers(0, 4000, size=(480, 640), dtype=np.uint16)
    b = a.copy()
    b[8, 16] += 1
    assert frame_fingerprint(a) == frame_fingerprint(a.copy())
    assert frame_fingerprint(a) != frame_fingerprint(b)
    assert frame_fingerprint(a) != frame_fingerprint(a[:, :320])
