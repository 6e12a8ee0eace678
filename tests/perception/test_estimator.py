"""The estimator: crop + network + confidence on frames, no-hand frames, bad input, weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import FINGERS, JOINT_INDEX
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import CameraIntrinsics, realsense_d435_depth
from handctl.perception.datasets.nyu import open_nyu
from handctl.perception.estimator import DEFAULT_WEIGHTS, DepthPose, DepthPoseEstimator
from handctl.perception.surface import carve_free_space
from handctl.session.samples import ViewState

from helpers.perception import NYU_DIR, sim_frames, write_tiny_weights

shipped = pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights yet")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> DepthPoseEstimator:
    return DepthPoseEstimator.load(write_tiny_weights(tmp_path_factory.mktemp("w")))


@pytest.fixture(scope="module")
def frames() -> list:
    return sim_frames("ci-estimator", "free", np.array([4.0, 9.0, 15.0]))


def test_estimate_returns_the_shared_api(tiny: DepthPoseEstimator, frames: list) -> None:
    depth, _, _, intr = frames[0]
    pose = tiny.estimate(depth, intr)
    assert isinstance(pose, DepthPose) and pose.found and pose.crop.found
    assert pose.joints_Sc.shape == (23, 3) and np.isfinite(pose.joints_Sc).all()
    assert pose.heatmaps.shape == (23, 16, 16)
    assert pose.alpha.shape == (23,) and np.all((pose.alpha >= 0) & (pose.alpha <= 1))
    assert pose.ambiguity.finger_ambiguous.shape == (5,)
    # Even an untrained network answers inside its crop window.
    n = pose.crop.from_camera(pose.joints_Sc)
    assert np.all(np.abs(n[:, :2]) <= 1.5)


def test_batch_matches_single_frames(tiny: DepthPoseEstimator, frames: list) -> None:
    intr = frames[0][3]
    batch = tiny.estimate_batch([f[0] for f in frames], intr)
    for pose, f in zip(batch, frames, strict=True):
        single = tiny.estimate(f[0], intr)
        np.testing.assert_allclose(pose.joints_Sc, single.joints_Sc, atol=1e-5)
        np.testing.assert_allclose(pose.alpha, single.alpha, atol=1e-4)


def test_a_window_off_the_estimate_is_cropped_again_around_it(frames: list, tmp_path: Path) -> None:
    """``recentre_m``: a first estimate off its window's centre gets a second pass in a window
    centred on it (here every frame, with a threshold of 0.1 mm); off (0), one pass."""
    weights = write_tiny_weights(tmp_path)
    # The network's own joints (the carving comes after both passes).
    one = DepthPoseEstimator.load(weights, free_space=False)
    assert one.recentre_m == 0.0  # sidecars without the key (the shipped one): one pass
    two = DepthPoseEstimator.load(weights, free_space=False)
    two.recentre_m = 1e-4
    intr = frames[0][3]
    for first, second, f in zip(
        one.estimate_batch([f[0] for f in frames], intr),
        two.estimate_batch([f[0] for f in frames], intr),
        frames,
        strict=True,
    ):
        single = one.estimate(f[0], intr)
        np.testing.assert_allclose(first.crop.centre_Sc, single.crop.centre_Sc)
        np.testing.assert_allclose(second.crop.centre_Sc, first.joints_Sc.mean(axis=0), atol=1e-6)
        assert not np.allclose(second.crop.centre_Sc, first.crop.centre_Sc, atol=1e-3)
        assert second.found and np.isfinite(second.joints_Sc).all()


def test_a_left_hand_is_the_mirrored_frames_right_hand(frames: list, tmp_path: Path) -> None:
    """``hand="left"``: the frame mirrored left to right (intrinsics too), the right-hand
    estimate on it, mirrored back: joints x -> -x, heatmaps and the crop window flipped."""
    weights = write_tiny_weights(tmp_path)
    right = DepthPoseEstimator.load(weights)
    left = DepthPoseEstimator.load(weights, hand="left")
    depth, _, _, intr = frames[0]
    w = intr.width
    mirrored = CameraIntrinsics(w, intr.height, intr.fx, intr.fy, w - 1 - intr.cx, intr.cy)
    r = right.estimate(depth, intr)
    lp = left.estimate(np.ascontiguousarray(depth[:, ::-1]), mirrored)
    assert lp.found and r.found
    np.testing.assert_allclose(lp.joints_Sc, r.joints_Sc * [-1.0, 1.0, 1.0], atol=1e-12)
    np.testing.assert_array_equal(lp.heatmaps, r.heatmaps[..., ::-1])
    np.testing.assert_array_equal(lp.alpha, r.alpha)
    np.testing.assert_allclose(lp.crop.centre_Sc, r.crop.centre_Sc * [-1.0, 1.0, 1.0], atol=1e-12)
    u0, v0, u1, v1 = r.crop.box
    assert lp.crop.box == (w - 1 - u1, v0, w - 1 - u0, v1)
    assert lp.crop.intrinsics == mirrored
    # The window maps the mirrored network outputs onto the left hand's joints.
    n = r.crop.from_camera(r.joints_Sc) * [-1.0, 1.0, 1.0]
    np.testing.assert_allclose(lp.crop.to_camera(n), lp.joints_Sc, atol=1e-9)
    with pytest.raises(ConfigError, match="hand"):
        DepthPoseEstimator.load(weights, hand="both")


def test_joints_are_kept_out_of_the_free_space_unless_asked(frames: list, tmp_path: Path) -> None:
    """``free_space`` (default): the network's joints carved out of the free space in front of
    the observed surface, and no confidence for those left stranded in it; off, the network's
    joints and confidences as they are."""
    weights = write_tiny_weights(tmp_path)
    raw = DepthPoseEstimator.load(weights, free_space=False)
    carved = DepthPoseEstimator.load(weights)
    assert carved.free_space and not raw.free_space
    moved_any = False
    for depth, _, _, intr in frames:
        r, c = raw.estimate(depth, intr), carved.estimate(depth, intr)
        expected, moved, stranded = carve_free_space(r.joints_Sc, depth, intr)
        np.testing.assert_array_equal(c.joints_Sc, expected)
        np.testing.assert_array_equal(c.alpha, np.where(stranded, 0.0, r.alpha))
        assert c.ambiguity.n_low >= r.ambiguity.n_low
        np.testing.assert_array_equal(c.crop.centre_Sc, r.crop.centre_Sc)
        moved_any |= bool((moved > 0).any())
    assert moved_any  # an untrained network's joints float in front of the hand


def test_no_hand_is_an_answer_not_an_error(tiny: DepthPoseEstimator) -> None:
    intr = realsense_d435_depth()
    pose = tiny.estimate(np.zeros(intr.shape, dtype=np.uint16), intr)
    assert not pose.found and not pose.crop.found
    assert np.isnan(pose.joints_Sc).all()
    assert np.all(pose.alpha == 0)
    assert pose.ambiguity.hand_ambiguous and pose.ambiguity.finger_ambiguous.all()
    assert pose.ambiguity.n_low == 23


def test_bad_input_raises_shape_error(tiny: DepthPoseEstimator) -> None:
    intr = realsense_d435_depth()
    with pytest.raises(ShapeError, match="uint16"):
        tiny.estimate(np.zeros(intr.shape, dtype=np.float32), intr)
    with pytest.raises(ShapeError, match="intrinsics"):
        tiny.estimate(np.zeros((240, 320), dtype=np.uint16), intr)
    small = CameraIntrinsics(320, 240, 190.0, 190.0, 160.0, 120.0)
    with pytest.raises(ShapeError):
        tiny.estimate(np.zeros(intr.shape, dtype=np.uint16), small)
    with pytest.raises(TypeError):
        tiny.estimate(np.zeros(intr.shape, dtype=np.uint16), "d435")  # type: ignore[arg-type]


def test_load_errors_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        DepthPoseEstimator.load(tmp_path / "missing.pt")
    path = write_tiny_weights(tmp_path)
    path.with_suffix(".json").write_text('{"network": {"input_size": 64, "width": 16}}')
    with pytest.raises(ConfigError, match="cannot load"):
        DepthPoseEstimator.load(path)
    path.with_suffix(".json").unlink()
    with pytest.raises(ConfigError, match="sidecar"):
        DepthPoseEstimator.load(path)


@shipped
def test_shipped_weights_load_with_provenance() -> None:
    est = DepthPoseEstimator.load()
    meta = est.metadata
    assert meta["handctl_version"] and meta["git_revision"] and meta["metrics"]
    # Everything the estimator reads comes from the training config (shipping is a copy).
    power = meta["train_config"]["model"]["heatmap_power"]
    assert est.heatmap_power == meta["heatmap_power"] == power
    assert DEFAULT_WEIGHTS.stat().st_size < 4 * 2**20


@shipped
@pytest.mark.skipif(not NYU_DIR.is_dir(), reason="shared NYU frame absent (../shared/data/nyu)")
@pytest.mark.xfail(
    strict=True,
    reason="issue 23: the shipped network, trained on renders only, misses the real NYU frame "
    "(96 mm over the 14 labels; finger order wrong: every predicted fingertip lies nearest the "
    "little finger's label); this flips when a network that passes ships",
)
def test_nyu_frame_joints_match_the_labels() -> None:
    frame = open_nyu(NYU_DIR)[0]
    pose = DepthPoseEstimator.load().estimate(frame.depth_mm, frame.intrinsics)
    assert pose.found
    labelled = frame.labelled
    assert labelled.sum() == 14
    err = 1000.0 * np.linalg.norm(pose.joints_Sc - frame.joints_Sc, axis=1)[labelled]
    # The target on this frame (denseReg, the paper's network, reports 10.2 mm on NYU).
    assert err.mean() <= 20.0
    # Finger order: each predicted fingertip and PIP is nearest to its own finger's label.
    for kind in ("j3", "j1"):
        idx = [JOINT_INDEX[f"{f}_{kind}"] for f in FINGERS]
        d = np.linalg.norm(pose.joints_Sc[idx, None] - frame.joints_Sc[None, idx], axis=2)
        assert np.argmin(d, axis=1).tolist() == list(range(5)), kind


@shipped
@pytest.mark.slow
def test_shipped_weights_accuracy_on_a_held_out_subject(icvl_fingers: str) -> None:
    est = DepthPoseEstimator.load()
    # Real (ICVL) finger motion, which the renders of the shipped weights' last run (v9) never
    # drove; the runs before it did. With library motion this subject's take is harder: 15.9 mm
    # (15.2 mm with the weights before v9).
    times = np.arange(12.0, 60.0, 0.5)
    frames = sim_frames("eval-accuracy", "protocol", times, duration_s=60.0, fingers=icvl_fingers)
    errs = []
    for depth, joints, view, intr in frames:
        if view in (ViewState.VISIBLE, ViewState.PARTIAL):
            pose = est.estimate(depth, intr)
            if pose.found:
                errs.append(np.linalg.norm(pose.joints_Sc - joints, axis=1).mean() * 1000)
            else:
                errs.append(np.inf)
    assert len(errs) > 40
    # The issue asks for 15 mm; the shipped weights measure 10.8 mm here (12.0 mm and 16.7 mm
    # the two before them, with the same crop), so this also guards against regressions.
    assert np.mean(np.minimum(errs, 300.0)) < 15.0
