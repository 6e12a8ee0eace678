"""The depth track of a session: every chosen frame, in order, batched, sensor topics only."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from handctl.errors import SessionFormatError, ShapeError
from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.track import DepthTrack, estimate_depth_track, iter_depth_frames
from handctl.session import topics
from handctl.session.samples import CameraInfoSample, DepthImage, HandJointsSample, ViewState
from handctl.session.writer import SessionWriter

NS = 1_000_000_000


def _info(fx: float) -> CameraInfoSample:
    K = np.array([[fx, 0.0, 16.0], [0.0, fx, 12.0], [0.0, 0.0, 1.0]])
    return CameraInfoSample(0, "Sc", 32, 24, K, np.zeros(5))


def _write(path: Path, n: int = 20, *, switch_at: int = 12) -> Path:
    with SessionWriter(path) as w:
        for i in range(n):
            t = NS + i * NS // 30
            # The frame's index is its depth value, so a fake estimator can tell frames apart.
            w.write(
                topics.DEPTH_IMAGE, DepthImage(t, "Sc", np.full((24, 32), 500 + i, np.uint16)), t
            )
            w.write(topics.DEPTH_INFO, _info(30.0 if i < switch_at else 40.0), t)
            # Truth in the file must not reach the estimator's inputs.
            w.write(
                topics.TRUTH_HAND_JOINTS,
                HandJointsSample(t, "Sc", np.zeros((23, 3)), np.ones(23, bool), ViewState.VISIBLE),
                t,
            )
    return path


class FakeEstimator:
    """Says frame i (depth 500 + i) has its hand at x = i mm; odd frames have no hand."""

    def __init__(self) -> None:
        self.batches: list[tuple[int, float]] = []

    def estimate_batch(self, frames: list[np.ndarray], intrinsics: CameraIntrinsics) -> list:
        self.batches.append((len(frames), intrinsics.fx))
        out = []
        for f in frames:
            i = int(f[0, 0]) - 500
            found = i % 2 == 0
            joints = np.full((23, 3), np.nan) if not found else np.tile([i * 1e-3, 0, 0.5], (23, 1))
            amb = SimpleNamespace(hand_ambiguous=i % 4 == 2, finger_ambiguous=np.zeros(5, bool))
            alpha = np.full(23, 0.9 if found else 0.0)
            out.append(SimpleNamespace(found=found, joints_Sc=joints, alpha=alpha, ambiguity=amb))
        return out


def test_track_keeps_order_and_splits_batches_on_new_intrinsics(tmp_path: Path) -> None:
    path = _write(tmp_path / "a.mcap")
    fake = FakeEstimator()
    track = estimate_depth_track(path, fake, batch_size=5)
    assert isinstance(track, DepthTrack) and len(track) == 20
    np.testing.assert_array_equal(track.log_time_ns, NS + np.arange(20) * NS // 30)
    assert [b[0] for b in fake.batches] == [5, 5, 2, 5, 3]  # batch ends where fx changes
    assert [b[1] for b in fake.batches] == [30.0, 30.0, 30.0, 40.0, 40.0]
    even = np.arange(20) % 2 == 0
    np.testing.assert_array_equal(track.found, even)
    np.testing.assert_allclose(track.joints_Sc[even, 0, 0], np.arange(0, 20, 2) * 1e-3)
    assert np.all(np.isnan(track.joints_Sc[~even]))
    # Not found counts as ambiguous everywhere.
    assert np.all(track.hand_ambiguous[~even]) and np.all(track.finger_ambiguous[~even])
    np.testing.assert_array_equal(track.usable(), even & (np.arange(20) % 4 != 2))
    sub = track.select(track.usable())
    assert len(sub) == 5


def test_frame_selection_and_progress(tmp_path: Path) -> None:
    path = _write(tmp_path / "b.mcap")
    seen: list[float] = []
    track = estimate_depth_track(
        path, FakeEstimator(), every=3, progress=lambda d, t: seen.append(d)
    )
    assert len(track) == 7 and seen[-1] == pytest.approx(19 / 30, abs=1e-6)
    assert [f.index for f in iter_depth_frames(path, np.array([0, 19]))] == [0, 19]


def test_session_without_depth_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "c.mcap"
    with SessionWriter(path) as w:
        w.write(topics.DEPTH_INFO, _info(30.0), NS)
    with pytest.raises(SessionFormatError, match="no depth frames"):
        estimate_depth_track(path, FakeEstimator())


class SlowFirstBatchEstimator(FakeEstimator):
    """The first batch takes longest: a parallel run must still return frames in order."""

    def estimate_batch(self, frames: list[np.ndarray], intrinsics: CameraIntrinsics) -> list:
        if int(frames[0][0, 0]) == 500:
            time.sleep(0.05)
        return super().estimate_batch(frames, intrinsics)


def test_parallel_workers_give_the_same_track_in_order(tmp_path: Path) -> None:
    path = _write(tmp_path / "c.mcap", n=40)
    one = estimate_depth_track(path, FakeEstimator(), batch_size=3)
    many = estimate_depth_track(path, SlowFirstBatchEstimator(), batch_size=3, workers=3)
    np.testing.assert_array_equal(one.log_time_ns, many.log_time_ns)
    np.testing.assert_array_equal(one.found, many.found)
    np.testing.assert_array_equal(one.joints_Sc, many.joints_Sc)
    with pytest.raises(ValueError, match="workers"):
        estimate_depth_track(path, FakeEstimator(), workers=0)


def test_a_failing_batch_in_a_worker_is_a_session_error(tmp_path: Path) -> None:
    class Broken(FakeEstimator):
        def estimate_batch(self, frames: list[np.ndarray], intrinsics: CameraIntrinsics) -> list:
            raise ShapeError("depth frame is not 2-D")

    path = _write(tmp_path / "d.mcap")
    with pytest.raises(SessionFormatError, match="not 2-D"):
        estimate_depth_track(path, Broken(), workers=2)
