"""The MediaPipe RGB-D estimator: lifting landmarks with depth, the derived nodes, its α, and
(when mediapipe is installed, in its own environment) the real NYU colour frame."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.body.hand import JOINT_INDEX, N_ANGLES, default_hand_shape, forward_kinematics
from handctl.errors import ConfigError
from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.joint_maps import MEDIAPIPE
from handctl.perception.mediapipe_rgbd import (
    EDGE_FACTOR,
    RAY_OFFSET_M,
    complete_hand,
    landmarks_pose,
    lift_landmarks,
)

from helpers.perception import NYU_DIR

INTR = CameraIntrinsics(64, 48, 60.0, 60.0, 32.0, 24.0)


def test_lift_puts_the_joint_behind_the_surface_along_the_ray() -> None:
    depth = np.full(INTR.shape, 600, dtype=np.uint16)
    depth[:, 40:] = 900  # an edge at u = 40
    depth[:, :6] = 0  # a hole on the left
    uv = np.array([[20.0, 20.0], [40.0, 20.0], [2.0, 20.0], [80.0, 20.0]])
    points, sure = lift_landmarks(uv, depth, INTR)
    surface = 0.6 * np.array([(20 - 32) / 60, (20 - 24) / 60, 1.0])
    expected = surface * (1 + RAY_OFFSET_M / np.linalg.norm(surface))
    np.testing.assert_allclose(points[0], expected, atol=1e-9)
    assert sure.tolist() == [True, False, False, False]
    assert np.isfinite(points[1]).all()  # on the edge: lifted, but not sure
    assert np.isnan(points[2:]).all()  # in the hole, outside the image


def test_derived_palm_and_wrist_nodes_match_the_default_hand() -> None:
    joints = forward_kinematics(np.zeros(N_ANGLES), default_hand_shape())
    wrist = joints[[JOINT_INDEX["wrist_radial"], JOINT_INDEX["wrist_ulnar"]]].mean(axis=0)
    gaps = joints.copy()
    for name in ("palm", "wrist_radial", "wrist_ulnar"):
        gaps[JOINT_INDEX[name]] = np.nan
    done = complete_hand(gaps, wrist)
    for name in ("palm", "wrist_radial", "wrist_ulnar"):
        err = np.linalg.norm(done[JOINT_INDEX[name]] - joints[JOINT_INDEX[name]])
        assert err < 0.004, (name, err)  # the default hand's proportions, to a few mm


def test_landmarks_pose_maps_lifts_and_scores() -> None:
    shape = default_hand_shape()
    hand = forward_kinematics(np.zeros(N_ANGLES), shape)[:, [2, 1, 0]] * [1, -1, 1]  # fingers up
    hand_Sc = hand + np.array([0.0, 0.0, 0.6])
    wrist = hand_Sc[[JOINT_INDEX["wrist_radial"], JOINT_INDEX["wrist_ulnar"]]].mean(axis=0)
    intr = CameraIntrinsics(320, 240, 240.0, 240.0, 160.0, 120.0)
    lm = MEDIAPIPE.from_hand(hand_Sc)
    lm[0] = wrist
    uv = intr.project(lm)
    depth = np.full(intr.shape, 600, dtype=np.uint16)
    u, v = np.round(uv[17]).astype(int)
    depth[v - 3 : v + 4, u - 3 : u + 4] = 0  # the pinky MCP over a hole: no complete hand
    pose = landmarks_pose(uv, 0.9, depth, intr)
    assert not pose.found and not pose.crop.found
    depth[:] = 600
    pose = landmarks_pose(uv, 0.9, depth, intr)
    assert pose.found and pose.crop.found and np.isfinite(pose.joints_Sc).all()
    np.testing.assert_allclose(
        intr.project(pose.joints_Sc[JOINT_INDEX["index_j3"]]), uv[8], atol=1e-6
    )
    assert pose.alpha[JOINT_INDEX["thumb_j3"]] == pytest.approx(0.9)
    assert pose.alpha[JOINT_INDEX["palm"]] == pytest.approx(0.45)
    depth[round(uv[8, 1]) :, :] = 1200  # an edge through the index tip's window
    edged = landmarks_pose(uv, 0.9, depth, intr)
    assert edged.alpha[JOINT_INDEX["index_j3"]] == pytest.approx(EDGE_FACTOR * 0.9)
    none = landmarks_pose(np.full((21, 2), np.nan), 0.0, depth, intr)
    assert not none.found and np.all(none.alpha == 0) and none.ambiguity.hand_ambiguous


def test_without_mediapipe_load_is_a_config_error() -> None:
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        from handctl.perception.mediapipe_rgbd import MediaPipeRGBDEstimator

        with pytest.raises(ConfigError, match="separate environment"):
            MediaPipeRGBDEstimator.load()
    else:
        pytest.skip("mediapipe is installed here")


@pytest.mark.skipif(not NYU_DIR.is_dir(), reason="shared NYU frame absent (../shared/data/nyu)")
def test_mediapipe_on_the_nyu_colour_frame() -> None:
    pytest.importorskip("mediapipe", reason="mediapipe not installed (its own environment)")
    from handctl.perception.datasets.nyu import open_nyu
    from handctl.perception.mediapipe_rgbd import MediaPipeRGBDEstimator, read_rgb

    frame = open_nyu(NYU_DIR)[0]
    rgb = read_rgb(NYU_DIR / "rgb_1_0000001.png", frame.depth_mm.shape)
    pose = MediaPipeRGBDEstimator.load().estimate(frame.depth_mm, frame.intrinsics, rgb=rgb)
    assert pose.found
    fingers = [
        JOINT_INDEX[f"{f}_{k}"] for f in ("index", "middle", "ring", "pinky") for k in ("j1", "j3")
    ] + [JOINT_INDEX[f"thumb_{k}"] for k in ("j1", "j2", "j3")]
    err = 1000 * np.linalg.norm(pose.joints_Sc[fingers] - frame.joints_Sc[fingers], axis=1)
    assert err.mean() < 20.0  # the issue measured 10.4 mm over these 11 joints
