"""The depth estimator in a worker process gives the in-process estimator's poses (to float32
rounding: the thread pools of two processes may sum in another order)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.errors import ConfigError
from handctl.perception.estimator import DepthPoseEstimator
from handctl.perception.worker import DepthEstimatorProcess

from perception_helpers import sim_frames


def test_worker_poses_equal_in_process_poses() -> None:
    import torch

    frames = sim_frames("eval-0002", "free", np.array([2.0, 2.5, 3.0]), duration_s=4.0)
    images = [f[0] for f in frames]
    intrinsics = frames[0][3]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the worker's setting: same arithmetic
    try:
        expected = DepthPoseEstimator.load(None).estimate_batch(images, intrinsics)
    finally:
        torch.set_num_threads(threads)
    assert any(p.found for p in expected)
    with DepthEstimatorProcess(None) as worker:
        got = worker.estimate_batch(images, intrinsics)
        single = worker.estimate(images[0], intrinsics)
    for a, b in zip(expected, got, strict=True):
        assert a.found == b.found
        np.testing.assert_allclose(a.joints_Sc, b.joints_Sc, atol=1e-6)
        np.testing.assert_allclose(a.alpha, b.alpha, atol=1e-5)
    np.testing.assert_allclose(single.joints_Sc, expected[0].joints_Sc, atol=1e-6)


def test_weights_that_do_not_load_fail_at_start(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        DepthEstimatorProcess(tmp_path / "missing.pt").start()


def test_a_bad_frame_is_the_estimators_error_from_the_worker() -> None:
    from handctl.errors import ShapeError
    from handctl.geometry.camera import CameraIntrinsics

    intrinsics = CameraIntrinsics(640, 480, 380.0, 380.0, 320.0, 240.0)
    with DepthEstimatorProcess(None) as worker, pytest.raises(ShapeError):
        worker.estimate_batch([np.zeros((10, 10), np.uint16)], intrinsics)
