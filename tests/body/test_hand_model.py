"""Hand model tables, anthropometric shapes and forward kinematics (H_G -> H_D)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from handctl.body import (
    ALIGNMENT_NODES,
    ANGLE_INDEX,
    ANGLE_LIMITS,
    ANGLE_NAMES,
    ANGLES,
    BASE_JOINTS,
    FINGER_CHAINS,
    FINGERS,
    JOINT_INDEX,
    JOINT_NAMES,
    JOINT_PARENTS,
    JOINTS,
    N_ANGLES,
    N_JOINTS,
    WRIST_NODES,
    HandShape,
    bone_lengths_from_joints,
    forward_kinematics,
    hand_shape_from_anthropometry,
    sample_angles,
)
from handctl.errors import ShapeError

SHAPE = hand_shape_from_anthropometry(0.19)


def test_joint_table() -> None:
    assert N_JOINTS == len(JOINT_NAMES) == 23
    expected = [f"{f}_{k}" for f in FINGERS for k in ("base", "j1", "j2", "j3")]
    assert list(JOINT_NAMES) == [*expected, "wrist_radial", "wrist_ulnar", "palm"]
    assert all(JOINT_INDEX[n] == i for i, n in enumerate(JOINT_NAMES))
    assert WRIST_NODES == (20, 21)
    assert BASE_JOINTS == (0, 4, 8, 12, 16)
    assert ALIGNMENT_NODES == (0, 4, 8, 12, 16, 20, 21)
    assert {j.kind for j in JOINTS} == {"base", "j1", "j2", "j3", "wrist", "palm"}
    for j in JOINTS:
        assert (j.finger is None) == (j.kind in ("wrist", "palm"))
        if j.finger is not None:
            assert j.name.startswith(j.finger)


def test_parents_form_one_tree_rooted_at_the_palm() -> None:
    roots = [i for i, p in enumerate(JOINT_PARENTS) if p < 0]
    assert roots == [JOINT_INDEX["palm"]]
    for i in range(N_JOINTS):
        seen, k = set(), i
        while JOINT_PARENTS[k] >= 0:  # every chain reaches the root without a cycle
            assert k not in seen
            seen.add(k)
            k = JOINT_PARENTS[k]
        assert k == roots[0]
    for chain in FINGER_CHAINS:
        for parent, child in itertools.pairwise(chain):
            assert JOINT_PARENTS[child] == parent


def test_angle_table() -> None:
    assert N_ANGLES == len(ANGLE_NAMES) == len(ANGLES) == 21
    assert ANGLE_NAMES[:5] == (
        "thumb_cmc_flex",
        "thumb_cmc_abd",
        "thumb_rot",
        "thumb_mcp_flex",
        "thumb_ip_flex",
    )
    for i, f in enumerate(FINGERS[1:]):
        assert ANGLE_NAMES[5 + 4 * i : 9 + 4 * i] == (
            f"{f}_mcp_flex",
            f"{f}_mcp_abd",
            f"{f}_pip_flex",
            f"{f}_dip_flex",
        )
    assert all(ANGLE_INDEX[n] == i for i, n in enumerate(ANGLE_NAMES))
    assert ANGLE_LIMITS.shape == (21, 2)
    assert np.all(ANGLE_LIMITS[:, 0] < 0.0) and np.all(ANGLE_LIMITS[:, 1] > 0.0)
    assert np.all(ANGLE_LIMITS[:, 1] - ANGLE_LIMITS[:, 0] < np.pi)
    for a in ANGLES:
        assert a.joint in JOINT_INDEX and JOINTS[JOINT_INDEX[a.joint]].finger == a.finger
        assert a.kind in ("flex", "abd", "rot")
    mcp = ANGLE_LIMITS[ANGLE_INDEX["index_mcp_flex"]]
    assert -0.5 < mcp[0] < 0.0 and 1.4 < mcp[1] < 1.8


def test_anthropometric_shape() -> None:
    assert SHAPE.bone_lengths.shape == (5, 3)
    assert SHAPE.hand_length_m == pytest.approx(0.19, abs=1e-12)
    # Buchholz ratios: index proximal phalanx 0.265 HL, thumb metacarpal 0.251 HL.
    assert SHAPE.bone_lengths[1, 0] == pytest.approx(0.265 * 0.19)
    assert SHAPE.bone_lengths[0, 0] == pytest.approx(0.251 * 0.19)
    # Phalanges within the 18-32 mm of the ICVL cross-check (distal ones shorter).
    assert np.all((SHAPE.bone_lengths[1:, :2] > 0.018) & (SHAPE.bone_lengths[1:, :2] < 0.055))
    big = hand_shape_from_anthropometry(0.21)
    np.testing.assert_allclose(big.bone_lengths, SHAPE.bone_lengths * 0.21 / 0.19)


def test_anthropometric_spread_is_seeded_and_small() -> None:
    a = hand_shape_from_anthropometry(0.19, np.random.default_rng(5), spread=0.03)
    b = hand_shape_from_anthropometry(0.19, np.random.default_rng(5), spread=0.03)
    c = hand_shape_from_anthropometry(0.19, np.random.default_rng(6), spread=0.03)
    np.testing.assert_array_equal(a.bone_lengths, b.bone_lengths)
    assert not np.allclose(a.bone_lengths, c.bone_lengths)
    ratio = a.bone_lengths / SHAPE.bone_lengths
    assert np.all(np.abs(ratio - 1.0) <= 0.09 + 1e-12) and np.std(ratio) > 0.005


def test_shape_validation_and_dict_round_trip() -> None:
    with pytest.raises(ShapeError, match="metres"):
        hand_shape_from_anthropometry(190.0)
    with pytest.raises(ShapeError, match="bone_lengths_m"):
        SHAPE.with_bone_lengths(np.zeros((5, 3)))
    with pytest.raises(ShapeError, match="bone_lengths_m"):
        SHAPE.with_bone_lengths(np.ones((4, 3)))
    back = HandShape.from_dict(SHAPE.as_dict())
    np.testing.assert_array_equal(back.base_offsets_m, SHAPE.base_offsets_m)
    assert back.wrist_width_m == SHAPE.wrist_width_m
    with pytest.raises(ShapeError, match="missing"):
        HandShape.from_dict({"bone_lengths_m": []})
    with pytest.raises(ValueError, match="read-only"):
        SHAPE.bone_lengths_m[0, 0] = 1.0


def test_neutral_pose_layout() -> None:
    p = forward_kinematics(np.zeros(N_ANGLES), SHAPE)
    assert p.shape == (23, 3)
    np.testing.assert_allclose(p[list(WRIST_NODES)].mean(axis=0), 0.0, atol=1e-15)
    assert p[JOINT_INDEX["wrist_radial"], 2] > 0.0  # radial = +z
    tips = p[FINGER_CHAINS[1:, 3]]
    assert np.all(tips[:, 1] > 0.12)  # fingers point distally (+y)
    assert np.all(np.diff(tips[:, 2]) < 0.0)  # index..pinky from radial to ulnar
    assert p[JOINT_INDEX["thumb_j3"], 2] > p[JOINT_INDEX["index_j3"], 2]  # thumb most radial


def test_flexion_curls_towards_the_palm_and_abduction_spreads() -> None:
    a = np.zeros(N_ANGLES)
    a[ANGLE_INDEX["index_mcp_flex"]] = np.pi / 2
    p = forward_kinematics(a, SHAPE)
    seg = p[JOINT_INDEX["index_j1"]] - p[JOINT_INDEX["index_base"]]
    np.testing.assert_allclose(seg / np.linalg.norm(seg), [-1.0, 0.0, 0.0], atol=1e-12)
    neutral = forward_kinematics(np.zeros(N_ANGLES), SHAPE)
    for finger, sign in (("index", 1), ("ring", -1), ("pinky", -1)):
        b = np.zeros(N_ANGLES)
        b[ANGLE_INDEX[f"{finger}_mcp_abd"]] = 0.2
        moved = forward_kinematics(b, SHAPE)[JOINT_INDEX[f"{finger}_j3"], 2]
        assert sign * (moved - neutral[JOINT_INDEX[f"{finger}_j3"], 2]) > 0.0
    c = np.zeros(N_ANGLES)
    c[ANGLE_INDEX["thumb_cmc_abd"]] = 0.6
    thumb_tip = forward_kinematics(c, SHAPE)[JOINT_INDEX["thumb_j3"]]
    assert thumb_tip[0] < neutral[JOINT_INDEX["thumb_j3"], 0]  # palmar abduction: -x


def test_fk_keeps_bone_lengths_and_planarity() -> None:
    rng = np.random.default_rng(0)
    angles = sample_angles(rng, (4, 50))
    p = forward_kinematics(angles, SHAPE)
    assert p.shape == (4, 50, 23, 3)
    np.testing.assert_allclose(
        bone_lengths_from_joints(p), np.broadcast_to(SHAPE.bone_lengths, (4, 50, 5, 3)), atol=1e-14
    )
    for chain in FINGER_CHAINS:
        pts = p[..., chain, :]
        rel = pts[..., 1:, :] - pts[..., :1, :]
        # Base, j1, j2, j3 of every digit are coplanar: the 3x3 of their offsets is singular.
        vol = np.abs(np.linalg.det(rel))
        scale = np.prod(np.linalg.norm(rel, axis=-1), axis=-1)
        assert np.all(vol <= 1e-12 * scale)
    # Long fingers' planes contain the dorsal axis x (the abduction axis).
    for chain in FINGER_CHAINS[1:]:
        rel = p[..., chain[1:], :] - p[..., chain[:1], :]
        n = np.cross(rel[..., 0, :], rel[..., 2, :])
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        np.testing.assert_allclose(n[..., 0], 0.0, atol=1e-9)


def test_fk_rejects_bad_angles() -> None:
    with pytest.raises(ShapeError, match=r"angles must have shape \(\.\.\., 21\), got \(20,\)"):
        forward_kinematics(np.zeros(20), SHAPE)
    with pytest.raises(ShapeError, match="finite"):
        forward_kinematics(np.full(21, np.nan), SHAPE)
