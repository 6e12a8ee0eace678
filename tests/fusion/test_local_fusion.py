"""Local hand fusion (paper Sec. 4.3, Eq. 8): limits, ambiguity rules, geometry, accuracy."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handctl.body.hand import (
    ALIGNMENT_NODES,
    ANGLE_INDEX,
    FINGER_CHAINS,
    FINGERS,
    JOINT_INDEX,
    N_ANGLES,
    N_JOINTS,
    HandShape,
    bone_lengths_from_joints,
    forward_kinematics,
    hand_shape_from_anthropometry,
    inverse_kinematics,
    sample_angles,
)
from handctl.fusion.local import (
    ANGLE_DEPENDENCIES,
    LocalFusionParams,
    angle_accuracy,
    angle_alpha,
    fuse_local,
    fuse_local_batch,
)
from handctl.fusion.merges import AlphaMerge, Merge, merge_for
from handctl.sim.motion import Phase, make_motion
from handctl.sim.subject import Subject

NO_FINGER = np.zeros(5, dtype=bool)


def _shape(seed: int = 0) -> HandShape:
    return hand_shape_from_anthropometry(0.185, np.random.default_rng(seed))


def _pose(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    p = np.array([0.0, 0.05, 0.45]) + rng.normal(0.0, 0.05, 3)
    return R, p


def _place(angles: np.ndarray, shape: HandShape, R: np.ndarray, p: np.ndarray) -> np.ndarray:
    return forward_kinematics(angles, shape) @ R.T + p


def _moderate_angles(rng: np.random.Generator, size: int | tuple[int, ...] = ()) -> np.ndarray:
    # Away from the singular straight thumb and from the limits, so IK is exact.
    return 0.15 + 0.6 * sample_angles(rng, size).clip(-0.2, 1.0)


# --------------------------------------------------------------------------- limits


def test_alpha_one_takes_the_depth_pose_angles() -> None:
    rng = np.random.default_rng(1)
    shape = _shape()
    R, p = _pose(1)
    truth = _moderate_angles(rng)
    depth = _place(truth, shape, R, p) + rng.normal(0.0, 0.003, (N_JOINTS, 3))
    glove = truth + 0.3
    out = fuse_local(
        glove,
        shape,
        joints_Sc=depth,
        alpha=np.ones(N_JOINTS),
        finger_ambiguous=NO_FINGER,
        hand_ambiguous=False,
    )
    assert out.hand_mode == "merged"
    assert out.source == ("depth",) * 5
    np.testing.assert_allclose(out.alpha_used, 1.0)
    # The depth pose's own angles (Fig. 6 planes), to rounding.
    np.testing.assert_allclose(out.angles, inverse_kinematics(depth, shape), atol=1e-9)
    # The base joints, wrist nodes and palm are the depth pose's.
    nodes = [*ALIGNMENT_NODES, JOINT_INDEX["palm"]]
    np.testing.assert_allclose(out.joints_Sc[nodes], depth[nodes], atol=1e-12)


def test_alpha_zero_takes_the_glove_angles_placed_on_the_depth_hand() -> None:
    rng = np.random.default_rng(2)
    shape = _shape()
    R, p = _pose(2)
    depth = _place(_moderate_angles(rng), shape, R, p)
    glove = _moderate_angles(rng)
    out = fuse_local(
        glove,
        shape,
        joints_Sc=depth,
        alpha=np.zeros(N_JOINTS),
        finger_ambiguous=NO_FINGER,
        hand_ambiguous=False,
    )
    assert out.hand_mode == "merged"
    assert out.source == ("glove",) * 5
    np.testing.assert_array_equal(out.angles, glove)
    np.testing.assert_allclose(out.R_Sc_H, R, atol=1e-9)
    np.testing.assert_allclose(out.joints_Sc, _place(glove, shape, R, p), atol=1e-9)


def test_intermediate_alpha_is_between_and_monotone() -> None:
    rng = np.random.default_rng(3)
    shape = _shape()
    R, p = _pose(3)
    depth_angles = _moderate_angles(rng)
    glove = depth_angles + rng.uniform(-0.4, 0.4, N_ANGLES)
    depth = _place(depth_angles, shape, R, p)
    levels = np.linspace(0.0, 1.0, 11)
    merged = np.array(
        [
            fuse_local(
                glove,
                shape,
                joints_Sc=depth,
                alpha=np.full(N_JOINTS, a),
                finger_ambiguous=NO_FINGER,
                hand_ambiguous=False,
            ).angles
            for a in levels
        ]
    )
    # The same alpha on every joint: each angle is that blend of the two (Eq. 8 on angles).
    expected = glove + levels[:, None] * (depth_angles - glove)
    np.testing.assert_allclose(merged, expected, atol=1e-9)
    to_glove = np.abs(merged - glove)
    to_depth = np.abs(merged - depth_angles)
    assert np.all(np.diff(to_glove, axis=0) >= -1e-12)
    assert np.all(np.diff(to_depth, axis=0) <= 1e-12)


def test_angle_weight_is_the_smallest_alpha_of_its_joints() -> None:
    alpha = np.ones(N_JOINTS)
    alpha[JOINT_INDEX["index_j2"]] = 0.3
    w = angle_alpha(alpha)
    for name in ("index_pip_flex", "index_dip_flex", "index_mcp_abd"):
        assert w[ANGLE_INDEX[name]] == pytest.approx(0.3)
    assert w[ANGLE_INDEX["index_mcp_flex"]] == 1.0
    assert np.sum(w < 1.0) == 3
    mean = angle_alpha(alpha, "mean")
    assert mean[ANGLE_INDEX["index_dip_flex"]] == pytest.approx((0.3 + 2.0) / 3.0)
    assert angle_alpha(alpha, "product")[ANGLE_INDEX["index_mcp_abd"]] == pytest.approx(0.3)
    # Every angle depends on joints of its own finger only, and on at least two.
    assert np.all(ANGLE_DEPENDENCIES.sum(axis=1) >= 2)


def test_partial_alpha_weights_each_angle_by_its_own_joints() -> None:
    rng = np.random.default_rng(4)
    shape = _shape()
    R, p = _pose(4)
    depth_angles = _moderate_angles(rng)
    glove = depth_angles + 0.2
    alpha = np.ones(N_JOINTS)
    alpha[JOINT_INDEX["ring_j3"]] = 0.5
    out = fuse_local(
        glove,
        shape,
        joints_Sc=_place(depth_angles, shape, R, p),
        alpha=alpha,
        finger_ambiguous=NO_FINGER,
        hand_ambiguous=False,
    )
    dip, pip = ANGLE_INDEX["ring_dip_flex"], ANGLE_INDEX["ring_pip_flex"]
    assert out.angles[dip] == pytest.approx(depth_angles[dip] + 0.1, abs=1e-9)
    assert out.angles[pip] == pytest.approx(depth_angles[pip], abs=1e-9)
    assert out.source[FINGERS.index("ring")] == "merged"


# --------------------------------------------------------------------------- ambiguity


def test_ambiguous_finger_takes_the_glove_for_that_finger_only() -> None:
    rng = np.random.default_rng(5)
    shape = _shape()
    R, p = _pose(5)
    depth_angles = _moderate_angles(rng)
    glove = _moderate_angles(rng)
    depth = _place(depth_angles, shape, R, p)
    middle = FINGERS.index("middle")
    # A grossly wrong middle finger in the depth pose, base included.
    depth[FINGER_CHAINS[middle]] += [0.03, -0.02, 0.01]
    amb = NO_FINGER.copy()
    amb[middle] = True
    out = fuse_local(
        glove,
        shape,
        joints_Sc=depth,
        alpha=np.ones(N_JOINTS),
        finger_ambiguous=amb,
        hand_ambiguous=False,
    )
    is_middle = np.array([n.startswith("middle") for n in ANGLE_INDEX])
    np.testing.assert_array_equal(out.angles[is_middle], glove[is_middle])
    # The other fingers keep the depth angles: the wrong middle base does not tilt the frame
    # (it weighs only the floor in the alignment and takes the glove base in the merge).
    np.testing.assert_allclose(out.angles[~is_middle], depth_angles[~is_middle], atol=2e-3)
    assert out.source == ("depth", "depth", "glove", "depth", "depth")
    assert np.all(out.alpha_used[is_middle] == 0.0)
    base = FINGER_CHAINS[middle, 0]
    np.testing.assert_allclose(out.joints_Sc[base], _place(glove, shape, R, p)[base], atol=2e-3)


def test_ambiguous_finger_can_be_merged_by_alpha_instead() -> None:
    rng = np.random.default_rng(55)
    shape = _shape()
    R, p = _pose(55)
    depth_angles = _moderate_angles(rng)
    glove = depth_angles + 0.2
    amb = NO_FINGER.copy()
    amb[1] = True
    alpha = np.ones(N_JOINTS)
    alpha[FINGER_CHAINS[1]] = 0.5
    out = fuse_local(
        glove,
        shape,
        joints_Sc=_place(depth_angles, shape, R, p),
        alpha=alpha,
        finger_ambiguous=amb,
        hand_ambiguous=False,
        params=LocalFusionParams(merge=AlphaMerge(ambiguous_finger="alpha")),
    )
    is_index = np.array([n.startswith("index") for n in ANGLE_INDEX])
    np.testing.assert_allclose(out.angles[is_index], depth_angles[is_index] + 0.1, atol=1e-9)
    assert out.source[1] == "merged"


@dataclasses.dataclass(frozen=True)
class _HalfWay:
    """A merge of a user's own making: every angle half-way, whatever the α (for the test
    that the fusion asks a merge only what the Merge protocol names)."""

    alpha_reduction: str = "min"
    ambiguous_finger: str = "glove"
    uses_chain: ClassVar[bool] = False
    temporal: None = None

    def merge(self, glove, depth, alpha_angle, chain=None):  # type: ignore[no-untyped-def]
        assert chain is None
        return glove + 0.5 * (depth - glove), np.full(np.shape(glove), 0.5)

    def glove_input(self, model: Any) -> Any:
        return model


def test_any_merge_of_the_protocol_is_used_as_it_says() -> None:
    rng = np.random.default_rng(56)
    shape = _shape()
    R, p = _pose(56)
    depth_angles = _moderate_angles(rng)
    glove = depth_angles + 0.2
    assert all(isinstance(merge_for(n), Merge) for n in ("alpha", "error-model", "learned"))
    assert isinstance(_HalfWay(), Merge) and not isinstance(object(), Merge)

    def fused(params: LocalFusionParams) -> Any:  # α 0.3 everywhere, no ambiguity
        return fuse_local(
            glove,
            shape,
            joints_Sc=_place(depth_angles, shape, R, p),
            alpha=np.full(N_JOINTS, 0.3),
            finger_ambiguous=NO_FINGER,
            hand_ambiguous=False,
            params=params,
        )

    out = fused(LocalFusionParams(merge=_HalfWay()))
    np.testing.assert_allclose(out.angles, depth_angles + 0.1, atol=1e-9)
    assert np.all(out.alpha_used == 0.5)
    # The α rule through the protocol moves every angle 0.3 of the way.
    np.testing.assert_allclose(fused(LocalFusionParams()).angles, glove - 0.3 * 0.2, atol=1e-9)
    with pytest.raises(ValueError, match="chain features"):
        merge_for("learned").merge(glove[None], depth_angles[None], np.ones((1, N_ANGLES)))


def test_ambiguity_flags_default_to_the_paper_rules() -> None:
    rng = np.random.default_rng(6)
    shape = _shape()
    R, p = _pose(6)
    depth_angles = _moderate_angles(rng)
    glove = depth_angles + 0.25
    alpha = np.ones(N_JOINTS)
    alpha[FINGER_CHAINS[FINGERS.index("thumb"), 1:3]] = 0.3  # two low joints: ambiguous thumb
    out = fuse_local(glove, shape, joints_Sc=_place(depth_angles, shape, R, p), alpha=alpha)
    assert out.source[0] == "glove"
    assert out.hand_mode == "merged"
    low = np.zeros(N_JOINTS)  # 23 low joints: ambiguous hand
    assert (
        fuse_local(glove, shape, joints_Sc=_place(depth_angles, shape, R, p), alpha=low).hand_mode
        == "glove_only"
    )


def test_ambiguous_hand_takes_the_glove_pose_at_the_fallback_pose() -> None:
    rng = np.random.default_rng(7)
    shape = _shape()
    R, p = _pose(7)
    glove = _moderate_angles(rng)
    depth = _place(_moderate_angles(rng), shape, R, p)
    R_fb, p_fb = _pose(8)
    out = fuse_local(
        glove,
        shape,
        joints_Sc=depth,
        alpha=np.ones(N_JOINTS),
        finger_ambiguous=NO_FINGER,
        hand_ambiguous=True,
        fallback_R_Sc_H=R_fb,
        fallback_p_Sc_H=p_fb,
    )
    assert out.hand_mode == "glove_only"
    assert out.placed
    assert out.source == ("glove",) * 5
    np.testing.assert_array_equal(out.angles, glove)
    np.testing.assert_allclose(out.joints_Sc, _place(glove, shape, R_fb, p_fb), atol=1e-12)
    np.testing.assert_allclose(out.R_Sc_H, R_fb)
    np.testing.assert_allclose(out.p_Sc_H, p_fb)


def test_no_depth_pose_and_no_fallback_stays_in_the_hand_frame() -> None:
    glove = _moderate_angles(np.random.default_rng(9))
    shape = _shape()
    out = fuse_local(glove, shape)
    assert out.hand_mode == "glove_only"
    assert not out.placed
    np.testing.assert_allclose(out.joints_Sc, forward_kinematics(glove, shape))
    np.testing.assert_allclose(out.R_Sc_H, np.eye(3))
    np.testing.assert_allclose(out.p_Sc_H, 0.0)


# --------------------------------------------------------------------------- geometry


def test_merged_pose_is_kinematically_valid() -> None:
    rng = np.random.default_rng(10)
    shape = _shape(3)
    n = 50
    truth = _moderate_angles(rng, n)
    R = Rotation.random(n, random_state=10).as_matrix()
    p = rng.normal(0.0, 0.05, (n, 3)) + np.array([0.0, 0.0, 0.45])
    depth = forward_kinematics(truth, shape) @ np.swapaxes(R, -1, -2) + p[:, None, :]
    depth += rng.normal(0.0, 0.006, depth.shape)  # not collinear, wrong bone lengths
    glove = truth + rng.normal(0.0, 0.25, truth.shape)
    alpha = rng.uniform(0.4, 1.0, (n, N_JOINTS))
    out = fuse_local_batch(
        glove,
        shape,
        joints_Sc=depth,
        alpha=alpha,
        finger_ambiguous=np.zeros((n, 5), bool),
        hand_ambiguous=np.zeros(n, bool),
    )
    assert np.all(out.hand_mode == "merged")
    # The subject's bone lengths.
    np.testing.assert_allclose(
        bone_lengths_from_joints(out.joints_Sc),
        np.broadcast_to(shape.bone_lengths_m, (n, 5, 3)),
        atol=1e-12,
    )
    # Each long finger in one plane through its base that contains the dorsal axis (no twist).
    dorsal = out.R_Sc_H[:, :, 0]
    for f in range(1, 5):
        chain = out.joints_Sc[:, FINGER_CHAINS[f]]
        rel = chain[:, 1:] - chain[:, :1]
        normal = np.cross(dorsal, rel[:, 0])
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        assert np.max(np.abs(np.einsum("nkj,nj->nk", rel, normal))) < 1e-12
    # Both representations agree: IK of the output joints gives the output angles.
    np.testing.assert_allclose(inverse_kinematics(out.joints_Sc, shape), out.angles, atol=1e-9)
    # The hand frame is the output's.
    np.testing.assert_allclose(
        out.p_Sc_H,
        out.joints_Sc[:, [JOINT_INDEX["wrist_radial"], JOINT_INDEX["wrist_ulnar"]]].mean(1),
    )


def test_alignment_recovers_a_known_rigid_transform() -> None:
    rng = np.random.default_rng(11)
    shape = _shape(4)
    angles = _moderate_angles(rng)
    for seed in range(5):
        R, p = _pose(100 + seed)
        depth = _place(angles, shape, R, p)
        out = fuse_local(
            angles,
            shape,
            joints_Sc=depth,
            alpha=rng.uniform(0.0, 1.0, N_JOINTS),
            finger_ambiguous=NO_FINGER,
            hand_ambiguous=False,
        )
        np.testing.assert_allclose(out.R_Sc_H, R, atol=1e-9)
        np.testing.assert_allclose(out.p_Sc_H, p, atol=1e-12)
        np.testing.assert_allclose(out.joints_Sc, depth, atol=1e-9)


def test_alignment_weights_follow_alpha() -> None:
    # One wrong wrist node: with its alpha low the glove lands on the confident nodes.
    rng = np.random.default_rng(12)
    shape = _shape()
    R, p = _pose(12)
    angles = _moderate_angles(rng)
    depth = _place(angles, shape, R, p)
    depth[JOINT_INDEX["wrist_ulnar"]] += [0.02, 0.02, 0.0]
    alpha = np.ones(N_JOINTS)
    alpha[JOINT_INDEX["wrist_ulnar"]] = 0.0
    kw = {
        "joints_Sc": depth,
        "alpha": alpha,
        "finger_ambiguous": NO_FINGER,
        "hand_ambiguous": False,
    }
    weighted = fuse_local(angles, shape, **kw)
    flat = fuse_local(angles, shape, params=LocalFusionParams(alignment_weight_floor=1.0), **kw)
    tips = FINGER_CHAINS[:, 3]
    truth = _place(angles, shape, R, p)
    err_w = np.linalg.norm(weighted.joints_Sc[tips] - truth[tips], axis=-1).mean()
    err_f = np.linalg.norm(flat.joints_Sc[tips] - truth[tips], axis=-1).mean()
    assert err_w < 0.5 * err_f


# --------------------------------------------------------------------------- inputs


def test_bad_inputs_raise_shape_error() -> None:
    shape = _shape()
    g = np.zeros(N_ANGLES)
    j = forward_kinematics(g, shape)
    a = np.ones(N_JOINTS)
    cases = [
        lambda: fuse_local(np.zeros(20), shape),
        lambda: fuse_local(np.full(N_ANGLES, np.nan), shape),
        lambda: fuse_local(g, "hand"),  # type: ignore[arg-type]
        lambda: fuse_local(g, shape, joints_Sc=j[:22], alpha=a),
        lambda: fuse_local(g, shape, joints_Sc=j),
        lambda: fuse_local(g, shape, joints_Sc=j, alpha=a[:22]),
        lambda: fuse_local(g, shape, joints_Sc=j, alpha=a * 2.0),
        lambda: fuse_local(g, shape, joints_Sc=j, alpha=a, finger_ambiguous=np.zeros(4, bool)),
        lambda: fuse_local(g, shape, fallback_R_Sc_H=np.eye(3)),
        lambda: fuse_local(g, shape, fallback_R_Sc_H=2 * np.eye(3), fallback_p_Sc_H=np.zeros(3)),
        lambda: fuse_local_batch(g, shape),
        lambda: fuse_local_batch(
            g[None], shape, found=np.ones(2, bool), joints_Sc=j[None], alpha=a[None]
        ),
        lambda: LocalFusionParams(alignment_weight_floor=0.0),
        lambda: AlphaMerge(alpha_reduction="max"),  # type: ignore[arg-type]
        lambda: AlphaMerge(ambiguous_finger="depth"),  # type: ignore[arg-type]
        lambda: angle_accuracy(np.zeros((3, N_ANGLES)), np.zeros((4, N_ANGLES))),
    ]
    for case in cases:
        with pytest.raises(ValueError):
            case()


def test_nan_depth_joints_are_handled_per_row_and_per_joint() -> None:
    rng = np.random.default_rng(13)
    shape = _shape()
    n = 5
    truth = _moderate_angles(rng, n)
    R, p = _pose(13)
    depth = forward_kinematics(truth, shape) @ R.T + p
    glove = truth + 0.2
    depth[1] = np.nan  # no hand in frame 1
    depth[2, JOINT_INDEX["index_j2"]] = np.nan  # one joint missing in frame 2
    depth[3, list(ALIGNMENT_NODES[:5])] = np.nan  # too few alignment nodes in frame 3
    found = np.ones(n, bool)
    found[4] = False
    out = fuse_local_batch(
        glove,
        shape,
        joints_Sc=depth,
        alpha=np.ones((n, N_JOINTS)),
        finger_ambiguous=np.zeros((n, 5), bool),
        hand_ambiguous=np.zeros(n, bool),
        found=found,
    )
    assert list(out.hand_mode) == ["merged", "glove_only", "merged", "glove_only", "glove_only"]
    assert np.isfinite(out.angles).all() and np.isfinite(out.joints_Sc).all()
    np.testing.assert_allclose(out.angles[0], truth[0], atol=1e-9)
    for i in (1, 3, 4):
        np.testing.assert_array_equal(out.angles[i], glove[i])
    deps = ANGLE_DEPENDENCIES[:, JOINT_INDEX["index_j2"]]
    np.testing.assert_array_equal(out.alpha_used[2, deps], 0.0)
    np.testing.assert_allclose(out.angles[2, deps], glove[2, deps])
    # The index base flexion sees the missing joint only through the finger's plane.
    np.testing.assert_allclose(out.angles[2, ~deps], truth[2, ~deps], atol=1e-3)
    assert np.isnan(out.depth_angles[1]).all()


def test_batch_equals_frame_by_frame() -> None:
    rng = np.random.default_rng(14)
    shape = _shape(5)
    n = 12
    truth = _moderate_angles(rng, n)
    R = Rotation.random(n, random_state=14).as_matrix()
    depth = forward_kinematics(truth, shape) @ np.swapaxes(R, -1, -2) + [0.0, 0.0, 0.5]
    depth += rng.normal(0.0, 0.004, depth.shape)
    glove = truth + rng.normal(0.0, 0.2, truth.shape)
    alpha = rng.uniform(0.0, 1.0, (n, N_JOINTS)) ** 0.3
    alpha[::4] = 0.1  # ambiguous hands
    batch = fuse_local_batch(
        glove,
        shape,
        joints_Sc=depth,
        alpha=alpha,
        fallback_R_Sc_H=np.eye(3),
        fallback_p_Sc_H=np.zeros(3),
    )
    assert set(batch.hand_mode) == {"merged", "glove_only"}
    for i in range(n):
        one = fuse_local(
            glove[i],
            shape,
            joints_Sc=depth[i],
            alpha=alpha[i],
            fallback_R_Sc_H=np.eye(3),
            fallback_p_Sc_H=np.zeros(3),
        )
        np.testing.assert_allclose(one.angles, batch.angles[i], atol=1e-12)
        np.testing.assert_allclose(one.joints_Sc, batch.joints_Sc[i], atol=1e-12)
        assert one.source == batch[i].source
        assert one.hand_mode == batch.hand_mode[i]


def test_angle_accuracy_figures() -> None:
    truth = np.zeros((4, N_ANGLES))
    est = truth.copy()
    est[0] = 0.1
    est[1, 0] = 2.1  # mean angle off by 0.1 as well
    est[3] = np.nan
    acc = angle_accuracy(est, truth)
    assert acc["frames"] == 3
    assert acc["joint_mae_rad"] == pytest.approx((0.1 * N_ANGLES + 2.1) / (3 * N_ANGLES))
    dev = acc["mean_angle_dev_rad"]
    assert isinstance(dev, dict)
    assert dev["mean"] == pytest.approx(0.2 / 3)
    assert dev["median"] == pytest.approx(0.1)
    assert dev["var"] == pytest.approx(np.var([0.1, 0.1, 0.0]))
    assert angle_accuracy(est, truth, valid=np.zeros(4, bool))["frames"] == 0


# --------------------------------------------------------------------------- accuracy


def _smooth_noise(rng: np.random.Generator, n: int, k: int, corr_frames: float) -> np.ndarray:
    """(n, k) unit-variance AR(1) noise with a correlation time of ``corr_frames`` frames."""
    lam = np.exp(-1.0 / corr_frames)
    e = rng.standard_normal((n, k)) * np.sqrt(1.0 - lam**2)
    out = np.empty((n, k))
    out[0] = rng.standard_normal(k)
    for i in range(1, n):
        out[i] = lam * out[i - 1] + e[i]
    return out


GLOVE_SHRINK = 0.35


def simulated_frames(
    truth: np.ndarray, phase: np.ndarray, shape: HandShape, seed: int
) -> dict[str, np.ndarray]:
    """Depth and glove estimates of the truth angles (the test's sensor models).

    Modelled on the depth network's behaviour on simulated protocol takes (α bimodal: most
    joints of a clear view at 0.8-1 with errors of about 5 mm, occluded ones below 0.3 with
    errors of centimetres). Depth: no hand found out of view; per-finger occlusion episodes
    (about a fifth of the time) and hand-wide ones (rare, but half of the time while the
    protocol's occluder passes) lower α; each joint gets Gaussian noise of 1.5 mm + 12 mm
    (1 - α) per axis, and joints with α < 0.4 a gross error of 25 mm in a random direction half
    of the time. Glove: the pose shrunk by 35 % towards the take's mean pose, a per-angle bias of
    0.18 rad, slow noise of 0.18 rad and white noise of 0.05 rad (about 0.2 rad mean absolute
    error, the paper's glove scale).
    """
    rng = np.random.default_rng(seed)
    n = truth.shape[0]
    R = Rotation.from_rotvec(0.3 * _smooth_noise(rng, n, 3, 60.0)).as_matrix()
    p = np.array([0.0, 0.05, 0.45]) + 0.03 * _smooth_noise(rng, n, 3, 60.0)
    joints = forward_kinematics(truth, shape) @ np.swapaxes(R, -1, -2) + p[:, None, :]

    def episodes(k: int, corr: float, level: float) -> np.ndarray:
        # Smooth on/off switching: about P(N(0, 1) > level) of the time on.
        return 1.0 / (1.0 + np.exp(-8.0 * (_smooth_noise(rng, n, k, corr) - level)))

    occ_finger = episodes(5, 20.0, 0.85)
    occ_hand = np.where(
        (phase == Phase.OCCLUSION)[:, None], episodes(1, 20.0, 0.0), episodes(1, 40.0, 1.5)
    )
    occ = np.zeros((n, N_JOINTS))
    for f, chain in enumerate(FINGER_CHAINS):
        occ[:, chain] = occ_finger[:, f, None]
    occ = np.maximum(occ, occ_hand)
    jitter = 0.12 * np.abs(rng.standard_normal((n, N_JOINTS)))
    alpha = np.clip(1.0 - 0.85 * occ - jitter, 0.0, 1.0)
    sigma = 0.0015 + 0.012 * (1.0 - alpha)
    depth = joints + sigma[..., None] * rng.standard_normal(joints.shape)
    gross = (alpha < 0.4) & (rng.uniform(size=alpha.shape) < 0.5)
    direction = rng.standard_normal(joints.shape)
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    depth += np.where(gross[..., None], 0.025 * direction, 0.0)
    found = phase != Phase.OUT_OF_VIEW
    depth[~found] = np.nan
    alpha[~found] = 0.0

    # A sensor-to-pose model shrinks poses towards the average one (a fist reads too open, a
    # spread hand too closed), which errs on all fingers together; plus a per-angle bias, slow
    # drift and white noise.
    glove = (
        truth
        - GLOVE_SHRINK * (truth - truth.mean(axis=0))
        + 0.18 * rng.standard_normal(N_ANGLES)
        + 0.18 * _smooth_noise(rng, n, N_ANGLES, 30.0)
        + 0.05 * rng.standard_normal((n, N_ANGLES))
    )
    return {"joints_Sc": depth, "alpha": alpha, "found": found, "glove": glove}


def _protocol_truth(duration_s: float, subject: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Truth hand angles (T, 21) and phase labels (T,) of a simulated protocol take at 30 Hz."""
    motion = make_motion("protocol", Subject.from_name(subject), duration_s, seed)
    state = motion.at(motion.sample_times(30.0))
    return state.hand_angles, state.phase


def test_simulated_merged_accuracy_beats_both_inputs() -> None:
    shape = Subject.from_name("eval-0001").hand
    truth, phase = _protocol_truth(30.0, "eval-0001", seed=15)
    sim = simulated_frames(truth, phase, shape, seed=16)
    out = fuse_local_batch(
        sim["glove"], shape, joints_Sc=sim["joints_Sc"], alpha=sim["alpha"], found=sim["found"]
    )
    depth_angles = np.full_like(truth, np.nan)
    depth_angles[sim["found"]] = inverse_kinematics(sim["joints_Sc"][sim["found"]], shape)
    # Depth counts only where it produced a pose; glove and merged everywhere.
    depth = angle_accuracy(depth_angles, truth)
    glove = angle_accuracy(sim["glove"], truth)
    merged = angle_accuracy(out.angles, truth)
    # The target: merged <= 0.85 x the better input, on the mean absolute error and on
    # the mean of the Table 4 metric; its median at least below both.
    best = {
        "mae": min(depth["joint_mae_rad"], glove["joint_mae_rad"]),
        "dev_mean": min(depth["mean_angle_dev_rad"]["mean"], glove["mean_angle_dev_rad"]["mean"]),
        "dev_median": min(
            depth["mean_angle_dev_rad"]["median"], glove["mean_angle_dev_rad"]["median"]
        ),
    }
    assert merged["joint_mae_rad"] <= 0.85 * best["mae"]
    assert merged["mean_angle_dev_rad"]["mean"] <= 0.85 * best["dev_mean"]
    assert merged["mean_angle_dev_rad"]["median"] < best["dev_median"]
    # The sensor models are in the paper's error range, so the comparison means something.
    assert 0.18 < glove["joint_mae_rad"] < 0.35
    assert 0.1 < depth["joint_mae_rad"] < 0.45
