"""Upper-body skeleton (Fig. 7, Eq. 12-13, 16): frames, segment vectors, H matrix, joint signs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handctl.body import (
    R_G_BT_FACING_NORTH,
    SEGMENT_NAMES,
    SegmentLengths,
    elbow_rotation,
    head_rotation,
    measurement_matrix,
    segment_vectors,
    skeleton_points_G,
    upper_arm_rotation,
    wrist_in_camera,
    wrist_rotation,
)
from handctl.errors import ShapeError

EAST, NORTH, UP = np.eye(3)
R_T = R_G_BT_FACING_NORTH
LENGTHS = SegmentLengths(l1=0.09, l2=0.13, l3=0.07, l4=0.19, l5=0.31, l6=0.25)


def test_trunk_frame_facing_north() -> None:
    np.testing.assert_array_equal(R_T[:, 0], EAST)  # x lateral right
    np.testing.assert_array_equal(R_T[:, 1], -UP)  # y down
    np.testing.assert_array_equal(R_T[:, 2], NORTH)  # z forward
    assert np.linalg.det(R_T) == pytest.approx(1.0)


def test_n_pose_frames_are_the_trunk_frame() -> None:
    for R in (
        elbow_rotation(0.0, 0.0),
        upper_arm_rotation(0.0, 0.0, 0.0),
        head_rotation(0.0, 0.0, 0.0),
    ):
        np.testing.assert_allclose(R, np.eye(3), atol=1e-15)


def test_segment_lengths_round_trip_and_validation() -> None:
    arr = LENGTHS.as_array()
    assert arr.shape == (6,)
    assert SegmentLengths.from_array(arr) == LENGTHS
    assert list(LENGTHS.as_dict()) == list(SEGMENT_NAMES)
    with pytest.raises(ValueError, match="l3"):
        SegmentLengths(0.1, 0.1, -0.1, 0.1, 0.1, 0.1)
    with pytest.raises(ValueError, match="l6"):
        SegmentLengths(0.1, 0.1, 0.1, 0.1, 0.1, float("nan"))
    with pytest.raises(ShapeError, match=r"\(6,\)"):
        SegmentLengths.from_array([0.1] * 5)
    with pytest.raises(ValueError):  # ShapeError is a ValueError too
        SegmentLengths.from_array([0.1, 0.1, 0.1, 0.1, 0.1, 0.0])


def test_eq12_segment_vectors() -> None:
    v = segment_vectors(LENGTHS)
    np.testing.assert_array_equal(v.AC_Bh, [0.0, 0.13, -0.09])
    np.testing.assert_array_equal(v.CE_Bt, [0.19, 0.07, 0.0])
    np.testing.assert_array_equal(v.EF_Bu, [0.0, 0.31, 0.0])
    np.testing.assert_array_equal(v.FG_Bf, [0.0, 0.25, 0.0])


def random_body(seed: int, n: int) -> tuple[np.ndarray, ...]:
    rots = Rotation.random(4 * n, random_state=seed).as_matrix().reshape(4, n, 3, 3)
    return rots[0], rots[1], np.broadcast_to(R_T, (n, 3, 3)), rots[2], rots[3]


def test_wrist_in_camera_equals_h_times_lengths() -> None:
    R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf = random_body(1, 50)
    H = measurement_matrix(R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf)
    assert H.shape == (50, 3, 6)
    z = wrist_in_camera(R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf, LENGTHS)
    np.testing.assert_allclose(z, H @ LENGTHS.as_array(), atol=1e-14)
    # ...and both agree with Eq. 13 written out with the Eq. 12 vectors.
    v = segment_vectors(LENGTHS)
    eq13 = np.einsum(
        "nij,nj->ni",
        R_Sc_G,
        R_G_Bh @ v.AC_Bh + R_G_Bt @ v.CE_Bt + R_G_Bu @ v.EF_Bu + R_G_Bf @ v.FG_Bf,
    )
    np.testing.assert_allclose(z, eq13, atol=1e-14)
    # and with the point chain: the wrist relative to the camera, rotated into the camera.
    pts = skeleton_points_G(R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf, LENGTHS, p_G_A=[1.0, 2.0, 3.0])
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R_Sc_G, pts["G"] - pts["A"]), z, atol=1e-14)


def test_per_frame_lengths_broadcast() -> None:
    R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf = random_body(2, 4)
    L = np.stack([LENGTHS.as_array() * s for s in (0.9, 1.0, 1.1, 1.2)])
    z = wrist_in_camera(R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf, L)
    z1 = wrist_in_camera(R_Sc_G[3], R_G_Bh[3], R_G_Bt[3], R_G_Bu[3], R_G_Bf[3], L[3])
    np.testing.assert_allclose(z[3], z1, atol=1e-15)


def test_n_pose_hand_hangs_below_the_shoulder() -> None:
    pts = skeleton_points_G(R_T, R_T, R_T, R_T, LENGTHS)
    np.testing.assert_allclose(pts["A"], 0.0)
    np.testing.assert_allclose(pts["B"], -0.09 * NORTH)  # behind the camera
    np.testing.assert_allclose(pts["E"] - pts["D"], 0.19 * EAST)  # shoulder to the right
    np.testing.assert_allclose(pts["G"] - pts["E"], -(0.31 + 0.25) * UP, atol=1e-15)
    np.testing.assert_allclose(pts["E"], [0.19, -0.09, -0.2], atol=1e-15)


def test_elbow_flexion_brings_the_hand_forward() -> None:
    R_G_Bf = R_T @ elbow_rotation(np.pi / 2, 0.0)
    pts = skeleton_points_G(R_T, R_T, R_T, R_G_Bf, LENGTHS)
    np.testing.assert_allclose(pts["G"] - pts["F"], 0.25 * NORTH, atol=1e-15)
    # Pronation twists the forearm about its own axis: the wrist stays put.
    pron = skeleton_points_G(R_T, R_T, R_T, R_T @ elbow_rotation(np.pi / 2, 1.0), LENGTHS)
    np.testing.assert_allclose(pron["G"], pts["G"], atol=1e-15)


def test_pronation_turns_the_thumb_medially() -> None:
    thumb_Bt = elbow_rotation(0.0, 0.3) @ np.array([0.0, 0.0, 1.0])
    assert thumb_Bt[0] < 0.0  # towards -x, the body's midline for the right arm


def test_upper_arm_signs() -> None:
    down = np.array([0.0, 1.0, 0.0])
    forward = upper_arm_rotation(np.pi / 2, 0.0, 0.0) @ down
    np.testing.assert_allclose(forward, [0.0, 0.0, 1.0], atol=1e-15)
    sideways = upper_arm_rotation(0.0, np.pi / 2, 0.0) @ down
    np.testing.assert_allclose(sideways, [1.0, 0.0, 0.0], atol=1e-15)
    front = upper_arm_rotation(0.0, 0.0, 0.4) @ np.array([0.0, 0.0, 1.0])
    assert front[0] < 0.0  # internal rotation turns the front of the arm medially
    R = upper_arm_rotation(np.array([0.1, 0.2]), 0.3, np.array([[0.0], [0.5]]))
    assert R.shape == (2, 2, 3, 3)


def test_head_signs() -> None:
    gaze = np.array([0.0, 0.0, 1.0])
    assert (head_rotation(0.0, 0.3, 0.0) @ gaze)[1] > 0.0  # pitch down: +y is down
    assert (head_rotation(0.3, 0.0, 0.0) @ gaze)[0] > 0.0  # yaw right
    top = np.array([0.0, -1.0, 0.0])
    assert (head_rotation(0.0, 0.0, 0.3) @ top)[0] > 0.0  # roll right
    pts = skeleton_points_G(R_T @ head_rotation(0.0, 0.5, 0.0), R_T, R_T, R_T, LENGTHS)
    # Looking down moves the camera (A, at the origin) relative to the neck: the neck C then
    # lies further back and higher than in N-pose.
    n_pose = skeleton_points_G(R_T, R_T, R_T, R_T, LENGTHS)
    assert (pts["C"] - n_pose["C"]) @ UP > 0.0


def test_rejects_bad_rotations() -> None:
    R_bad = np.eye(3) * 2.0
    with pytest.raises(ValueError, match="R_G_Bu"):
        wrist_in_camera(np.eye(3), R_T, R_T, R_bad, R_T, LENGTHS)
    with pytest.raises(ShapeError, match="R_Sc_G"):
        measurement_matrix(np.eye(2), R_T, R_T, R_T, R_T)
    with pytest.raises(ShapeError, match="lengths"):
        wrist_in_camera(np.eye(3), R_T, R_T, R_T, R_T, [0.1, 0.2])


def test_wrist_signs() -> None:
    np.testing.assert_allclose(wrist_rotation(0.0, 0.0), np.eye(3))
    fingers = np.array([0.0, 1.0, 0.0])
    assert (wrist_rotation(0.4, 0.0) @ fingers)[0] < 0.0  # flexion: towards the palm (-x)
    assert (wrist_rotation(0.0, 0.3) @ fingers)[2] > 0.0  # radial deviation: thumb side
