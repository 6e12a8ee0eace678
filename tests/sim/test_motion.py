"""Motion scenarios of the simulated rig: determinism, smoothness, phases, views, occlusion."""

from __future__ import annotations

import functools
import itertools
from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import ANGLE_INDEX, ANGLE_LIMITS
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import realsense_d435_depth
from handctl.geometry.quaternions import matrix_from_quaternion, quaternion_from_rotvec
from handctl.geometry.rotations import rotation_angle
from handctl.sim.motion import (
    CHANNEL_NAMES,
    Crossfade,
    Motion,
    MoveHold,
    Phase,
    Pulses,
    UniformBSpline,
    in_view,
    make_motion,
    smootherstep,
)
from handctl.sim.scenarios import (
    HAND_POSES,
    IN_VIEW_Z_M,
    SCENARIOS,
    protocol_durations,
    smooth_finger_frames,
)
from handctl.sim.subject import Subject

ICVL_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "icvl"
INTRINSICS = realsense_d435_depth()
SUBJECTS = ("motion-subject-a", "motion-subject-b", "motion-subject-c")


@functools.cache
def _motion(
    scenario: str, name: str = SUBJECTS[0], duration_s: float = 30.0, seed: int = 3
) -> Motion:
    """Motions shared between tests (building one solves a few dozen arm IK problems)."""
    return make_motion(scenario, Subject.from_name(name), duration_s, seed)


@pytest.fixture(scope="module")
def subject() -> Subject:
    return Subject.from_name(SUBJECTS[0])


@pytest.fixture(scope="module")
def protocol() -> Motion:
    return _motion("protocol")


@pytest.fixture(scope="module")
def protocol_state(protocol: Motion):
    return protocol.at(protocol.sample_times(100.0))


def _wrist_Sc(state) -> np.ndarray:
    return state.to_camera(state.p_G_wrist)


def _segment_hits_box(a: np.ndarray, b: np.ndarray, centre, R, half) -> np.ndarray:
    """Whether segments a->b (T, 3) cross oriented boxes (slab test in the box frame)."""
    a_o = np.einsum("tji,tj->ti", R, a - centre)
    b_o = np.einsum("tji,tj->ti", R, b - centre)
    d = b_o - a_o
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - a_o) / d
        t2 = (half - a_o) / d
    lo = np.where(d == 0, np.where(np.abs(a_o) <= half, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(d == 0, np.where(np.abs(a_o) <= half, np.inf, -np.inf), np.maximum(t1, t2))
    enter = np.maximum(lo.max(axis=1), 0.0)
    leave = np.minimum(hi.min(axis=1), 1.0)
    return enter <= leave


# ---------------------------------------------------------------------------------------------
# primitives


def test_smootherstep_is_flat_at_both_ends() -> None:
    x = np.array([-1.0, 0.0, 1e-4, 0.5, 1.0 - 1e-4, 1.0, 2.0])
    y = smootherstep(x)
    assert y[0] == 0.0 and y[1] == 0.0 and y[-2] == 1.0 and y[-1] == 1.0
    assert y[3] == pytest.approx(0.5)
    # Value, slope and curvature vanish at the ends: y(h) ~ 10 h^3.
    assert y[2] < 2e-11 and 1.0 - y[4] < 2e-11


def test_bspline_stays_inside_control_range_and_holds_at_ends() -> None:
    rng = np.random.default_rng(0)
    ctrl = rng.uniform(-1.0, 2.0, (12, 3))
    spline = UniformBSpline(0.5, 0.3, ctrl)
    t = np.linspace(-2.0, 6.0, 4001)
    y = spline(t)
    assert np.all(y >= ctrl.min(axis=0) - 1e-12) and np.all(y <= ctrl.max(axis=0) + 1e-12)
    np.testing.assert_allclose(spline(np.array([-1.0, 10.0])), ctrl[[0, -1]], atol=1e-12)
    # C2 with a piecewise-constant third derivative bounded by the control points' third
    # differences (repeated end points included): no acceleration step at any knot.
    dt = t[1] - t[0]
    ext = np.concatenate([ctrl[:1].repeat(3, 0), ctrl, ctrl[-1:].repeat(3, 0)])
    bound = np.abs(np.diff(ext, 3, axis=0)).max() / 0.3**3
    assert np.abs(np.diff(y, 3, axis=0)).max() / dt**3 <= 1.01 * bound


def test_movehold_reaches_and_holds_every_key() -> None:
    mh = MoveHold(
        np.array([0.0, 1.0, 3.0]), np.array([[0.0], [2.0], [-1.0]]), np.array([0.4, 0.5, 0.0])
    )
    np.testing.assert_allclose(
        mh(np.array([0.0, 0.2, 0.4, 1.0, 1.5, 3.0, 5.0]))[:, 0], [0, 0, 0, 2, 2, -1, -1], atol=1e-12
    )
    with pytest.raises(ValueError):
        MoveHold(np.array([0.0, 1.0]), np.zeros((2, 1)), np.array([1.5, 0.0]))


def test_crossfade_and_pulses_are_convex_mixtures() -> None:
    a = UniformBSpline(0.0, 1.0, np.zeros((3, 1)))
    b = UniformBSpline(0.0, 1.0, np.ones((3, 1)))
    fade = Crossfade((a, b), np.array([[1.0, 2.0]]))
    t = np.linspace(0.0, 3.0, 301)
    w = fade.weights(t)
    np.testing.assert_allclose(w.sum(axis=1), 1.0)
    y = fade(t)[:, 0]
    assert y[0] == 0.0 and y[-1] == pytest.approx(1.0, abs=1e-15) and np.all(np.diff(y) >= -1e-15)
    pulses = Pulses(a, np.array([[0.5, 0.8, 1.2, 1.5]]), np.array([[3.0]]))
    p = pulses(t)[:, 0]
    assert p.max() == pytest.approx(3.0) and p[0] == 0.0 and p[-1] == 0.0
    with pytest.raises(ValueError):
        Crossfade((a, b), np.array([[2.0, 1.0]]))


# ---------------------------------------------------------------------------------------------
# registry, errors, determinism, evaluation


def test_registry_and_errors(subject: Subject) -> None:
    assert set(SCENARIOS) == {"npose", "free", "occlusion", "apriltag", "protocol"}
    with pytest.raises(ConfigError, match="unknown scenario"):
        make_motion("dance", subject, 10.0, 0)
    with pytest.raises(ConfigError, match="duration"):
        make_motion("free", subject, 0.0, 0)
    with pytest.raises(ConfigError, match="ICVL"):
        make_motion("free", subject, 5.0, 0, fingers="icvl:/nonexistent/icvl")
    with pytest.raises(ConfigError, match=r"sim\.fingers"):
        make_motion("free", subject, 5.0, 0, fingers="synthetic")
    assert len(CHANNEL_NAMES) == 31


@pytest.mark.parametrize("scenario", ["free", "occlusion", "protocol"])
def test_same_seed_same_motion_other_seed_other_motion(subject: Subject, scenario: str) -> None:
    duration = 20.0 if scenario == "protocol" else 10.0
    t = np.linspace(0.0, duration, 401)
    one = make_motion(scenario, subject, duration, 3).at(t)
    two = make_motion(scenario, subject, duration, 3).at(t)
    other = make_motion(scenario, subject, duration, 4).at(t)
    for name in ("R_G_Bh", "R_G_Bu", "R_G_Bf", "R_Bf_H", "hand_angles", "p_G_A"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))
    np.testing.assert_array_equal(one.occluder.centre_G, two.occluder.centre_G)
    assert np.abs(one.body_angles - other.body_angles).max() > 0.05
    assert np.abs(one.hand_angles - other.hand_angles).max() > 0.05


def test_evaluation_at_any_times_is_pointwise(protocol: Motion) -> None:
    rng = np.random.default_rng(1)
    t = rng.uniform(-1.0, 32.0, 50)  # unsorted, some outside the take
    full = protocol.at(t)
    for i in (0, 7, 23, 49):
        one = protocol.at(t[i : i + 1])
        sliced = full[i]
        for name in (
            "R_G_Bh",
            "R_G_Bu",
            "R_G_Bf",
            "R_Bf_H",
            "R_G_Sc",
            "p_G_A",
            "p_G_wrist",
            "hand_angles",
            "phase",
        ):
            np.testing.assert_allclose(getattr(one, name), getattr(sliced, name), atol=1e-12)
        np.testing.assert_allclose(one.occluder.centre_G, sliced.occluder.centre_G, atol=1e-12)
        assert one.occluder.active[0] == sliced.occluder.active[0]
    with pytest.raises(ShapeError):
        protocol.at(np.zeros((2, 2)))


def test_frames_are_rotations_and_camera_rotates_about_the_neck(
    subject: Subject, protocol_state
) -> None:
    s = protocol_state
    for name in ("R_G_Bh", "R_G_Bu", "R_G_Bf", "R_Bf_H", "R_G_Sc"):
        R = getattr(s, name)
        np.testing.assert_allclose(
            R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
        )
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_array_equal(s.R_G_Bt, np.broadcast_to(subject.R_G_Bt, s.R_G_Bt.shape))
    seg = subject.segments
    # The camera turns with the head about the static neck joint C, so A moves on a sphere.
    neck = s.p_G_A + np.einsum("tij,j->ti", s.R_G_Bh, [0.0, seg.l2, -seg.l1])
    np.testing.assert_allclose(neck, np.broadcast_to(neck[0], neck.shape), atol=1e-12)
    assert np.linalg.norm(s.p_G_A - s.p_G_A[0], axis=1).max() > 0.02
    # The wrist is an arm's length chain away from the shoulder.
    shoulder = neck + np.einsum("tij,j->ti", s.R_G_Bt, [seg.l4, seg.l3, 0.0])
    reach = np.linalg.norm(s.p_G_wrist - shoulder, axis=1)
    assert np.all(reach <= seg.l5 + seg.l6 + 1e-9)


# ---------------------------------------------------------------------------------------------
# smoothness and limits


def _smoothness(motion: Motion, t0: float, t1: float) -> dict[str, float]:
    dt = 1e-3
    t = np.arange(t0, t1, dt)
    s = motion.at(t)
    step = max(float(rotation_angle(R[1:], R[:-1]).max()) for R in (s.R_G_Bh, s.R_G_Bu, s.R_G_Bf))
    q = np.concatenate([s.body_angles, s.hand_angles], axis=1)
    p = np.concatenate([s.p_G_A, s.p_G_wrist], axis=1)
    return {
        "step_rad": step,
        "vel": float(np.abs(np.diff(q, axis=0)).max() / dt),
        "acc": float(np.abs(np.diff(q, 2, axis=0)).max() / dt**2),
        "jerk": float(np.abs(np.diff(q, 3, axis=0)).max() / dt**3),
        "lin_acc": float(np.abs(np.diff(p, 2, axis=0)).max() / dt**2),
    }


@pytest.mark.parametrize("scenario", ["npose", "free", "occlusion", "protocol"])
def test_motion_is_smooth_at_1khz(scenario: str) -> None:
    motion = _motion(scenario)
    m = _smoothness(motion, -0.5, 30.5)
    # No jumps: < 6 rad/s on every body frame; no kinks (C1): joint accelerations stay
    # physiological; no acceleration steps (C2): a 20 rad/s² step would show as 2e4 rad/s³.
    assert m["step_rad"] < 6.0e-3
    assert m["vel"] < 15.0
    assert m["acc"] < 200.0
    assert m["jerk"] < 2.0e4
    assert m["lin_acc"] < 20.0


@pytest.mark.parametrize("scenario", ["npose", "free", "occlusion", "protocol"])
@pytest.mark.parametrize("name", SUBJECTS[:2])
def test_hand_angles_stay_within_limits(name: str, scenario: str) -> None:
    motion = _motion(scenario, name)
    q = motion.at(motion.sample_times(60.0)).hand_angles
    assert np.all(q >= ANGLE_LIMITS[:, 0]) and np.all(q <= ANGLE_LIMITS[:, 1])


# ---------------------------------------------------------------------------------------------
# scenarios


def test_npose_frames_stay_within_the_subjects_deviation(subject: Subject) -> None:
    motion = make_motion("npose", subject, 20.0, 2)
    s = motion.at(motion.sample_times(50.0))
    assert np.all(s.phase == Phase.NPOSE)
    R_Bt = s.R_G_Bt
    sway = np.radians(0.6)
    for key, R_G_B in (("head", s.R_G_Bh), ("upper_arm", s.R_G_Bu), ("forearm", s.R_G_Bf)):
        v = np.asarray(subject.npose_deviation[key])
        angle = rotation_angle(R_Bt, R_G_B)
        assert angle.max() <= np.linalg.norm(v) + sway + np.radians(1.0), key
        if key != "forearm":  # 3-DoF joints hold exactly the drawn deviation, plus sway
            R_dev = R_Bt[0] @ matrix_from_quaternion(quaternion_from_rotvec(v))
            assert rotation_angle(R_G_B, np.broadcast_to(R_dev, R_G_B.shape)).max() < sway
        # still: sway and tremor only
        assert np.ptp(angle) < 2 * sway
    # arms hang: the wrist is an arm's length straight below the shoulder, to a few cm
    seg = subject.segments
    neck = s.p_G_A + np.einsum("tij,j->ti", s.R_G_Bh, [0.0, seg.l2, -seg.l1])
    shoulder = neck + R_Bt[0] @ np.array([seg.l4, seg.l3, 0.0])
    arm = s.p_G_wrist - shoulder
    assert np.all(arm[:, 2] < -0.97 * (seg.l5 + seg.l6))
    assert np.linalg.norm(arm[:, :2], axis=1).max() < 0.08
    assert np.ptp(s.p_G_wrist, axis=0).max() < 0.01


def test_protocol_starts_with_a_still_npose(subject: Subject, protocol, protocol_state) -> None:
    s = protocol_state
    hold = s.phase == Phase.NPOSE
    assert hold.sum() == 500  # 5 s at 100 Hz, then the 1 s transition
    dev = max(np.linalg.norm(v) for v in subject.npose_deviation.values())
    for R_G_B in (s.R_G_Bh, s.R_G_Bu, s.R_G_Bf):
        assert rotation_angle(s.R_G_Bt[hold], R_G_B[hold]).max() < dev + np.radians(1.6)
    assert rotation_angle(s.R_G_Bt, s.R_G_Bu)[s.phase == Phase.FREE].min() > np.radians(15.0)


def test_protocol_durations_scale_and_respect_minimums() -> None:
    d30 = protocol_durations(30.0)
    assert d30 == pytest.approx(
        {"npose": 6.0, "free": 11.0, "occlusion": 5.0, "out_of_view": 4.0, "back_in_view": 4.0}
    )
    d60 = protocol_durations(60.0)
    assert sum(d60.values()) == pytest.approx(60.0)
    assert d60["free"] == pytest.approx(22.0)
    d18 = protocol_durations(18.0)
    assert sum(d18.values()) == pytest.approx(18.0)
    assert d18["npose"] >= 6.0 and d18["occlusion"] >= 2.5 and d18["out_of_view"] >= 2.6


def test_protocol_phases_cover_the_take_in_order(protocol: Motion) -> None:
    phases = protocol.phases
    assert phases[0].start_s == 0.0 and phases[-1].end_s == pytest.approx(30.0)
    for prev, nxt in itertools.pairwise(phases):
        assert prev.end_s == pytest.approx(nxt.start_s)
    order = [w.phase for w in phases if w.phase != Phase.TRANSITION]
    assert order == [
        Phase.NPOSE,
        Phase.FREE,
        Phase.OCCLUSION,
        Phase.OUT_OF_VIEW,
        Phase.BACK_IN_VIEW,
    ]
    assert protocol.windows(Phase.NPOSE)[0].duration_s >= 5.0


def test_short_protocol_ends_early_but_keeps_the_npose_hold(subject: Subject) -> None:
    motion = make_motion("protocol", subject, 8.0, 0)
    assert motion.phases[-1].end_s == pytest.approx(8.0)
    assert [w.phase for w in motion.phases] == [Phase.NPOSE, Phase.TRANSITION, Phase.FREE]
    assert motion.windows(Phase.NPOSE)[0].duration_s == pytest.approx(5.0)


@pytest.mark.parametrize("name", SUBJECTS)
def test_protocol_views(name: str) -> None:
    subject = Subject.from_name(name)
    motion = _motion("protocol", name)
    s = motion.at(motion.sample_times(100.0))
    wrist = _wrist_Sc(s)
    seen = in_view(wrist, INTRINSICS, z_range_m=IN_VIEW_Z_M)
    joints = s.to_camera(s.hand_joints_G(subject.hand))
    joints_seen = in_view(joints, INTRINSICS, z_range_m=IN_VIEW_Z_M).mean(axis=1)
    for phase in (Phase.FREE, Phase.OCCLUSION, Phase.BACK_IN_VIEW):
        mask = s.phase == phase
        assert seen[mask].mean() >= 0.9, phase
        assert np.median(joints_seen[mask]) >= 0.8, phase
    out = s.phase == Phase.OUT_OF_VIEW
    assert out.sum() >= 150
    assert not np.any(INTRINSICS.in_view(wrist[out]))
    assert np.all(INTRINSICS.in_view(joints[out]).mean(axis=1) <= 0.2)
    npose = s.phase == Phase.NPOSE
    assert not np.any(seen[npose])  # arms hang at the sides, below the camera's view


@pytest.mark.parametrize("name", SUBJECTS)
def test_protocol_occluder_passes_between_camera_and_hand(name: str) -> None:
    motion = _motion("protocol", name)
    s = motion.at(motion.sample_times(100.0))
    occ = s.occluder
    np.testing.assert_allclose(occ.half_extents, [0.125, 0.10, 0.015])
    hits = _segment_hits_box(s.p_G_A, s.p_G_wrist, occ.centre_G, occ.R_G_O, occ.half_extents)
    hits &= occ.active
    in_phase = s.phase == Phase.OCCLUSION
    assert hits[in_phase].mean() >= 0.3
    assert not np.any(occ.active[~in_phase])
    # several separate passes, each leaving the line of sight clear again
    starts = np.flatnonzero(np.diff(hits[in_phase].astype(int)) == 1)
    assert len(starts) >= 2
    assert hits[in_phase].mean() <= 0.8
    # in front of the wrist, not behind the camera
    depth = np.einsum("ti,ti->t", occ.centre_G - s.p_G_A, s.p_G_wrist - s.p_G_A)
    assert np.all(depth[hits] > 0)


def test_occlusion_scenario_has_repeated_passes(subject: Subject) -> None:
    motion = make_motion("occlusion", subject, 20.0, 9)
    s = motion.at(motion.sample_times(100.0))
    occ = s.occluder
    hits = _segment_hits_box(s.p_G_A, s.p_G_wrist, occ.centre_G, occ.R_G_O, occ.half_extents)
    hits &= occ.active
    assert 0.2 <= hits.mean() <= 0.8
    assert np.count_nonzero(np.diff(hits.astype(int)) == 1) >= 4
    assert in_view(_wrist_Sc(s), INTRINSICS, z_range_m=IN_VIEW_Z_M).mean() >= 0.9


def test_free_motion_is_in_view_and_varied() -> None:
    motion = _motion("free")
    s = motion.at(motion.sample_times(100.0))
    wrist = _wrist_Sc(s)
    assert in_view(wrist, INTRINSICS, z_range_m=IN_VIEW_Z_M).mean() >= 0.9
    uv = INTRINSICS.project(wrist)
    assert np.ptp(uv[:, 0]) > 150 and np.ptp(uv[:, 1]) > 100  # moves around the image
    assert np.ptp(wrist[:, 2]) > 0.1  # and in depth
    assert np.ptp(s.body_angles[:, :3], axis=0).min() > 0.03  # the head moves too
    assert not np.any(s.board.active) and not np.any(s.occluder.active)


def _fraction_like(q: np.ndarray, pose: str, tol: float = 0.15) -> float:
    return float(np.mean(np.abs(q - HAND_POSES[pose]).max(axis=1) < tol))


def test_free_phases_include_fists_and_self_occluding_poses(protocol_state) -> None:
    q = protocol_state.hand_angles
    free = protocol_state.phase == Phase.FREE
    mcp = [ANGLE_INDEX[f"{f}_mcp_flex"] for f in ("index", "middle", "ring", "pinky")]
    assert _fraction_like(q[free], "fist") > 0.02
    assert np.mean(q[free][:, mcp].mean(axis=1) > 1.2) > 0.02
    assert np.mean(q[free][:, mcp].mean(axis=1) < 0.6) > 0.2  # and open hands


@pytest.mark.skipif(not ICVL_DIR.is_dir(), reason="ICVL labels not present in ../shared/data")
def test_fingers_follow_icvl_when_given(subject: Subject, tmp_path: Path) -> None:
    from handctl.sim.icvl import icvl_sequences

    # The first 200 frames of a real sequence keep the test fast (the loader fits every frame).
    lines = (ICVL_DIR / "test_seq_1.txt").read_text().splitlines()[:200]
    (tmp_path / "test_seq_1.txt").write_text("\n".join(lines) + "\n")
    frames = smooth_finger_frames(icvl_sequences(tmp_path)["test_seq_1"])

    synthetic = make_motion("free", subject, 20.0, 1)
    real = make_motion("free", subject, 20.0, 1, fingers=f"icvl:{tmp_path}")
    assert real.finger_source == "icvl" and synthetic.finger_source == "library"
    t = real.sample_times(30.0)
    q_real = real.at(t).hand_angles
    q_syn = synthetic.at(t).hand_angles
    assert np.all(q_real >= ANGLE_LIMITS[:, 0]) and np.all(q_real <= ANGLE_LIMITS[:, 1])

    def nearest_frame_error(q: np.ndarray) -> np.ndarray:
        return np.abs(q[:, None, :] - frames[None, :, :]).max(axis=2).min(axis=1)

    # Between the scripted fist/self-occlusion pulses the hand takes the (smoothed) real ICVL
    # poses; the library's poses are far from all of them.
    err_real = nearest_frame_error(q_real)
    err_syn = nearest_frame_error(q_syn)
    assert np.percentile(err_real, 25) < 0.03
    assert np.median(err_real) < 0.2 < np.median(err_syn)
    m = _smoothness(real, 0.0, 20.0)
    assert m["vel"] < 15.0 and m["acc"] < 300.0


def test_apriltag_board_views(subject: Subject) -> None:
    from handctl.sim.apriltag_board import default_board

    board = default_board()
    motion = make_motion("apriltag", subject, 60.0, 5)
    s = motion.at(motion.sample_times(30.0))
    assert np.all(s.phase == Phase.APRILTAG) and np.all(s.board.active)
    R_Sc_Sp = np.einsum("tji,tjk->tik", s.R_G_Sc, s.board.R_G_Sp)
    t_Sc_Sp = np.einsum("tji,tj->ti", s.R_G_Sc, s.board.p_G_Sp - s.p_G_A)
    corners = board.tag_corners_Sp().reshape(-1, 3)
    c_Sc = np.einsum("tij,nj->tni", R_Sc_Sp, corners) + t_Sc_Sp[:, None, :]
    whole = INTRINSICS.in_view(c_Sc).all(axis=1)
    centre_z = c_Sc[:, :, 2].mean(axis=1)
    assert whole.mean() >= 0.8  # the board is in view most of the time
    assert np.all((centre_z > 0.25) & (centre_z < 0.75))
    # distinct still views: greedy pick of in-view orientations at least 5 degrees apart
    views = R_Sc_Sp[whole][:1]
    for R in R_Sc_Sp[whole]:
        if rotation_angle(np.broadcast_to(R, views.shape), views).min() >= np.radians(5.0):
            views = np.concatenate([views, R[None]])
    assert len(views) >= 20
    # varied: the print turns away from facing the camera squarely by up to about 40 degrees
    tilt = np.degrees(np.arccos(np.clip(R_Sc_Sp[:, 2, 2], -1.0, 1.0)))
    assert tilt.max() > 25.0 and tilt.max() < 55.0
    assert np.percentile(tilt, 50) > 10.0
