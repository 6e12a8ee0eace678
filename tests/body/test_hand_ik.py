"""Inverse kinematics H_D -> H_G: exact round trips, any input frame, noisy depth-style joints."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handctl.body import (
    ANGLE_INDEX,
    ANGLE_LIMITS,
    FINGER_CHAINS,
    JOINT_INDEX,
    N_ANGLES,
    HandShape,
    bone_lengths_from_joints,
    clip_angles,
    forward_kinematics,
    hand_frame_from_joints,
    hand_shape_from_anthropometry,
    inverse_kinematics,
    joints_in_hand_frame,
    sample_angles,
)
from handctl.errors import ShapeError


@pytest.fixture(scope="module")
def shape() -> HandShape:
    return hand_shape_from_anthropometry(0.185, np.random.default_rng(42), spread=0.04)


def test_round_trip_in_hand_frame(shape: HandShape) -> None:
    angles = sample_angles(np.random.default_rng(1), 2000)
    back = inverse_kinematics(forward_kinematics(angles, shape), shape)
    assert back.shape == (2000, N_ANGLES)
    np.testing.assert_allclose(back, angles, atol=1e-6)


def test_round_trip_from_the_camera_frame(shape: HandShape) -> None:
    rng = np.random.default_rng(2)
    angles = sample_angles(rng, (10, 100))
    R_Sc_H = Rotation.random(1000, random_state=3).as_matrix().reshape(10, 100, 3, 3)
    p_Sc_H = rng.uniform(-0.3, 0.3, (10, 100, 3)) + np.array([0.0, 0.0, 0.5])
    p_H = forward_kinematics(angles, shape)
    p_Sc = np.einsum("...ij,...nj->...ni", R_Sc_H, p_H) + p_Sc_H[..., None, :]
    R, t = hand_frame_from_joints(p_Sc, shape)
    np.testing.assert_allclose(R, R_Sc_H, atol=1e-9)
    np.testing.assert_allclose(t, p_Sc_H, atol=1e-12)
    np.testing.assert_allclose(joints_in_hand_frame(p_Sc, shape), p_H, atol=1e-12)
    np.testing.assert_allclose(inverse_kinematics(p_Sc, shape), angles, atol=1e-6)
    # The default template differs from this user's palm only by per-node scale, which the
    # about-the-wrist SVD alignment is blind to.
    np.testing.assert_allclose(inverse_kinematics(p_Sc), angles, atol=1e-6)


def test_bone_lengths_recovered(shape: HandShape) -> None:
    p = forward_kinematics(sample_angles(np.random.default_rng(4), 30), shape)
    np.testing.assert_allclose(
        bone_lengths_from_joints(p).mean(axis=0), shape.bone_lengths, atol=1e-12
    )


def test_extreme_poses_fist_and_hyperextension(shape: HandShape) -> None:
    fist = ANGLE_LIMITS[:, 1].copy()
    fist[[ANGLE_INDEX[f"{f}_mcp_abd"] for f in ("index", "middle", "ring", "pinky")]] = 0.0
    flat = ANGLE_LIMITS[:, 0].copy()
    for a in (fist, flat):
        np.testing.assert_allclose(
            inverse_kinematics(forward_kinematics(a, shape), shape), a, atol=1e-9
        )


def test_out_of_plane_joint_error_does_not_leak_into_flexion(shape: HandShape) -> None:
    """Fig. 6: a joint pushed out of the finger plane must not read as extra flexion."""
    angles = np.zeros(N_ANGLES)
    angles[ANGLE_INDEX["index_mcp_flex"]] = 0.3
    angles[ANGLE_INDEX["index_pip_flex"]] = 0.4
    p = forward_kinematics(angles, shape)
    j1 = JOINT_INDEX["index_j1"]
    # The long fingers' planes contain the dorsal axis: their normal is about the radial axis.
    p_bad = p.copy()
    p_bad[j1, 2] += 0.006
    ours = inverse_kinematics(p_bad, shape)
    # Naive: the 3-D angle between the phalanges at the PIP.
    base, j2 = p_bad[JOINT_INDEX["index_base"]], p_bad[JOINT_INDEX["index_j2"]]
    u, v = p_bad[j1] - base, j2 - p_bad[j1]
    naive_pip = np.arccos(u @ v / np.linalg.norm(u) / np.linalg.norm(v))
    truth = angles[ANGLE_INDEX["index_pip_flex"]]
    ours_err = abs(ours[ANGLE_INDEX["index_pip_flex"]] - truth)
    assert ours_err < 0.03
    assert abs(naive_pip - truth) > 5 * ours_err
    others = [i for n, i in ANGLE_INDEX.items() if not n.startswith("index")]
    np.testing.assert_allclose(ours[others], angles[others], atol=1e-9)


def test_noisy_joints_give_bounded_errors_and_never_nan(shape: HandShape) -> None:
    rng = np.random.default_rng(5)
    angles = sample_angles(rng, 3000)
    R_Sc_H = Rotation.random(3000, random_state=6).as_matrix()
    p_H = forward_kinematics(angles, shape)
    p_Sc = np.einsum("nij,nkj->nki", R_Sc_H, p_H) + np.array([0.05, 0.0, 0.45])
    noisy = p_Sc + rng.normal(scale=0.002, size=p_Sc.shape)  # 2 mm per axis, like a depth net
    est = inverse_kinematics(noisy, shape)
    assert np.all(np.isfinite(est))
    err = np.abs(est - angles)
    flex = [i for n, i in ANGLE_INDEX.items() if n.endswith("_flex")]
    # The noise floor for a 20 mm phalanx is about 0.15 rad; flexion must stay near it.
    assert err[:, flex].mean() < 0.2
    assert np.median(err[:, flex]) < 0.15
    # Re-posing the hand from the estimate stays within the joint noise (3.5 mm rms norm).
    rec = forward_kinematics(est, shape)
    pos_err = np.linalg.norm(rec - p_H, axis=-1)
    assert pos_err.mean() < 0.0035
    # Clipping keeps estimates inside the limits.
    clipped = inverse_kinematics(noisy, shape, clip=True)
    assert np.all((clipped >= ANGLE_LIMITS[:, 0]) & (clipped <= ANGLE_LIMITS[:, 1]))
    np.testing.assert_array_equal(clipped, clip_angles(est))


def test_degenerate_inputs_stay_finite(shape: HandShape) -> None:
    assert np.all(np.isfinite(inverse_kinematics(np.zeros((23, 3)))))
    p = forward_kinematics(np.zeros(N_ANGLES), shape)
    p[FINGER_CHAINS[2]] = p[FINGER_CHAINS[2, 0]]  # middle finger collapsed onto its base
    est = inverse_kinematics(p, shape)
    assert np.all(np.isfinite(est))
    # A straight thumb has no observable rotation: reported as 0.
    assert est[ANGLE_INDEX["thumb_rot"]] == 0.0


def test_ik_rejects_bad_input() -> None:
    with pytest.raises(ShapeError, match=r"positions must have shape \(\.\.\., 23, 3\)"):
        inverse_kinematics(np.zeros((21, 3)))
    bad = np.zeros((23, 3))
    bad[3, 1] = np.nan
    with pytest.raises(ShapeError, match="positions must be finite"):
        inverse_kinematics(bad)
