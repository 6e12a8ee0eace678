"""Joint refinement of lengths, arm mountings and IMU headings (beyond the paper)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from handctl.body.hand import BASE_JOINTS
from handctl.calibration.mount_refine import hinge_times, refine_mounts
from handctl.calibration.segments import (
    calibrate_segments,
    population_prior,
    segment_measurements,
)
from handctl.calibration.streams import ImuTrack
from handctl.errors import CalibrationError
from handctl.geometry.quaternions import (
    matrix_from_quaternion,
    quaternion_from_matrix,
    quaternion_from_rotvec,
    quaternion_multiply,
    rotvec_from_quaternion,
)
from handctl.geometry.rotations import rotation_angle, rotation_y, rotation_z

from helpers.segment_takes import NS, small_rotation, synthetic_take

HEADINGS_DEG = {"upper_arm": 2.0, "forearm": -1.5}


def _spoil(seed: int) -> tuple[object, dict, dict]:
    """A synthetic take whose arm IMUs have heading offsets and whose mountings are tilted by a
    3° N-pose-like error (what Eq. 9 leaves)."""
    s = synthetic_take(seed, duration_s=40.0)
    rng = np.random.default_rng(100 + seed)
    imus = dict(s.imus)
    for loc, deg in HEADINGS_DEG.items():
        tr = imus[loc]
        R = rotation_z(np.radians(deg)) @ matrix_from_quaternion(tr.q_G_S)
        imus[loc] = ImuTrack(
            tr.location,
            tr.topic,
            tr.t_ns,
            tr.stamp_ns,
            quaternion_from_matrix(R),
            tr.gyro_S,
            tr.accel_S,
        )
    mounts = dict(s.mounts)
    for loc in ("upper_arm", "forearm"):
        mounts[loc] = small_rotation(rng, np.radians(3.0)) @ s.mounts[loc]
    return s, imus, mounts


@pytest.mark.parametrize("seed", [0, 1])
def test_refinement_removes_mount_and_heading_bias(seed: int) -> None:
    s, imus, mounts = _spoil(seed)
    prior = population_prior(1.75, std_m=0.03)
    m = segment_measurements(s.track, imus, mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    kf = calibrate_segments(m, prior, gate_chi2=np.inf)
    ref = refine_mounts(m, imus, mounts, s.R_Sh_Sc, s.R_G_Bt, kf.lengths, prior)
    truth = s.lengths.as_array()
    err_kf = np.abs(kf.lengths.as_array() - truth)
    err_ref = np.abs(ref.lengths.as_array() - truth)
    assert err_kf.max() > 0.01  # the spoiled chain really biases the filter
    assert err_ref.max() < 0.006 and err_ref.mean() < 0.5 * err_kf.mean()
    # Down to the wrist noise (6 mm per axis plus the camera's jitter at arm speed).
    assert ref.rms_after_m < 0.85 * ref.rms_before_m and ref.rms_after_m < 0.007
    # Relative headings found (the synthetic head IMU has none).
    for loc, deg in HEADINGS_DEG.items():
        assert ref.headings_deg[loc] == pytest.approx(-deg, abs=0.5)
    # The tilt part of each arm mounting error shrinks (the twist about the segment's own axis
    # is unobservable and stays at its prior).
    y = np.array([0.0, 1.0, 0.0])

    def tilt(R: np.ndarray, true: np.ndarray) -> float:
        # Angle between the segment axis the mounting puts in the sensor frame and the truth's.
        return float(np.degrees(np.arccos(np.clip((R.T @ y) @ (true.T @ y), -1.0, 1.0))))

    for loc in ("upper_arm", "forearm"):
        assert tilt(ref.mounts[loc], s.mounts[loc]) < 0.5 * tilt(mounts[loc], s.mounts[loc]) + 0.3
        assert ref.observed[loc][0] > 0.5
    # The elbow hinge observes the upper arm's twist, the wrist the forearm's (the pronation).
    assert ref.observed["upper_arm"][1] > 0.5 and ref.observed["forearm"][1] > 0.5
    for loc in ("upper_arm", "forearm"):
        assert float(rotation_angle(ref.mounts[loc], s.mounts[loc])) < np.radians(1.0)
    assert float(rotation_angle(ref.mounts["head"], s.mounts["head"])) < np.radians(3.0)
    assert ref.n_hinge > 100 and ref.hinge_rms_after_deg < ref.hinge_rms_before_deg
    json.dumps(ref.to_dict())


def _with_orientation_noise(imus: dict, std_deg: float, seed: int) -> dict:
    """The tracks with white rotation-vector noise on each orientation sample (BNO055-like)."""
    rng = np.random.default_rng(seed)
    out = {}
    for loc, tr in imus.items():
        noise = np.radians(std_deg) * rng.standard_normal((len(tr), 3))
        q = quaternion_multiply(tr.q_G_S, quaternion_from_rotvec(noise))
        out[loc] = ImuTrack(loc, tr.topic, tr.t_ns, tr.stamp_ns, q, tr.gyro_S, tr.accel_S)
    return out


def _axial_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Body-frame rotation vector (3,) of ``R_true R_est^T``, deg (y: about the long axis)."""
    return np.degrees(rotvec_from_quaternion(quaternion_from_matrix(R_true @ R_est.T)))


def _twisted(seed: int, location: str, deg: float) -> tuple[object, tuple]:
    """A 20 s synthetic take with BNO055-like orientation noise whose ``location`` mounting
    is turned by ``deg`` about the segment's own long axis (body y), which the wrist positions
    cannot see; returns the take and :func:`refine_mounts`' positional arguments."""
    s = synthetic_take(seed, duration_s=20.0)
    imus = _with_orientation_noise(s.imus, 0.5, seed=seed + 4)
    mounts = dict(s.mounts)
    mounts[location] = rotation_y(np.radians(deg)) @ s.mounts[location]
    prior = population_prior(1.75, std_m=0.03)
    m = segment_measurements(s.track, imus, mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    return s, (m, imus, mounts, s.R_Sh_Sc, s.R_G_Bt, s.lengths, prior)


def test_hinge_recovers_the_upper_arms_twist() -> None:
    s, args = _twisted(3, "upper_arm", 4.0)
    without = refine_mounts(*args, hinge=False)
    with_hinge = refine_mounts(*args)
    err_without = _axial_error_deg(without.mounts["upper_arm"], s.mounts["upper_arm"])
    err_with = _axial_error_deg(with_hinge.mounts["upper_arm"], s.mounts["upper_arm"])
    assert abs(err_without[1]) > 3.5  # stays where the prior holds it
    assert without.observed["upper_arm"][1] < 0.05 < 0.7 < with_hinge.observed["upper_arm"][1]
    # Recovered to within the posterior σ the result claims (the synthetic elbow flexes over
    # 0.7-1.7 rad only, so the twist trades off a little against the forearm's tilt).
    post_std_deg = (1.0 - with_hinge.observed["upper_arm"][1]) * 3.0  # prior σ 3°
    assert abs(err_with[1]) < min(1.0, 2.5 * post_std_deg)
    assert without.n_hinge == 0 and with_hinge.n_hinge > 100
    # The hinge residual drops to the orientation noise (0.5° per axis per sample, smoothed).
    assert with_hinge.hinge_rms_before_deg > 2.0 > 0.5 > with_hinge.hinge_rms_after_deg
    # The lengths do not suffer.
    err = np.abs(with_hinge.lengths.as_array() - s.lengths.as_array())
    err_without_hinge = np.abs(without.lengths.as_array() - s.lengths.as_array())
    assert err.max() < 0.007 and err.max() < err_without_hinge.max() + 0.0005


def test_wrist_recovers_the_forearms_twist() -> None:
    # 5° of forearm twist: the elbow hinge cannot see it either (it is the pronation).
    s, args = _twisted(4, "forearm", 5.0)
    m = args[0]
    assert m.x_H_Sc is not None and np.isfinite(m.x_H_Sc).all()
    without = refine_mounts(*args, wrist=False)
    with_wrist = refine_mounts(*args)
    err_without = _axial_error_deg(without.mounts["forearm"], s.mounts["forearm"])
    err_with = _axial_error_deg(with_wrist.mounts["forearm"], s.mounts["forearm"])
    assert abs(err_without[1]) > 4.5 and without.observed["forearm"][1] < 0.05
    assert abs(err_with[1]) < 0.5 and with_wrist.observed["forearm"][1] > 0.8
    assert without.n_wrist == 0 and with_wrist.n_wrist == len(m)
    # The residual drops from the twist to the hand frame's noise (1.5° per axis per frame).
    assert with_wrist.wrist_rms_before_deg > 3.0 > 2.0 > with_wrist.wrist_rms_after_deg
    assert "n_wrist" in with_wrist.to_dict() and "n_wrist" not in without.to_dict()
    # Measurements without hand frames (older callers) leave the term out.
    plain = refine_mounts(dataclasses.replace(m, x_H_Sc=None), *args[1:])
    assert plain.n_wrist == 0
    np.testing.assert_allclose(plain.mounts["forearm"], without.mounts["forearm"], atol=1e-9)


def test_hinge_times_thin_out_a_still_hold() -> None:
    s = synthetic_take(4, duration_s=20.0)
    hold_end = 8 * NS
    tracks = {}
    for loc in ("upper_arm", "forearm"):
        tr = s.imus[loc]
        q = tr.q_G_S.copy()
        held = tr.t_ns < hold_end
        q[held] = q[np.flatnonzero(held)[-1]]  # an N-pose-like hold over the first 8 s
        tracks[loc] = ImuTrack(loc, tr.topic, tr.t_ns, tr.stamp_ns, q, tr.gyro_S, tr.accel_S)
    t = hinge_times(tracks["upper_arm"], tracks["forearm"], rate_hz=10.0, min_turn_deg=2.0)
    assert np.all(np.diff(t) > 0)
    assert np.count_nonzero(t < hold_end) <= 2
    moving = np.count_nonzero(t >= hold_end)
    assert 40 < moving <= 121  # most of the 10 Hz grid while the arm moves
    full = hinge_times(tracks["upper_arm"], tracks["forearm"], rate_hz=10.0, min_turn_deg=0.0)
    assert full.shape[0] == 200
    with pytest.raises(ValueError):
        hinge_times(tracks["upper_arm"], tracks["forearm"], rate_hz=0.0)


def test_refinement_needs_measurements() -> None:
    s = synthetic_take(2, duration_s=5.0)
    m = segment_measurements(s.track, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    with pytest.raises(CalibrationError, match="at least 30"):
        refine_mounts(
            m.select(np.arange(10)),
            s.imus,
            s.mounts,
            s.R_Sh_Sc,
            s.R_G_Bt,
            population_prior(1.75, std_m=0.03).mean,
            population_prior(1.75, std_m=0.03),
        )
    imus = {k: v for k, v in s.imus.items() if k != "forearm"}
    with pytest.raises(CalibrationError, match="forearm"):
        refine_mounts(
            m,
            imus,
            s.mounts,
            s.R_Sh_Sc,
            s.R_G_Bt,
            population_prior(1.75, std_m=0.03).mean,
            population_prior(1.75, std_m=0.03),
        )


def _drifting_headings(imus: dict, amplitude_deg: float) -> dict:
    """The arm IMUs' headings wander over the take as a BNO055's do (a slow sine per IMU,
    different phases), on top of the constant offsets of :data:`HEADINGS_DEG`."""
    out = dict(imus)
    for k, (loc, deg) in enumerate(HEADINGS_DEG.items()):
        tr = imus[loc]
        t_s = (tr.t_ns - tr.t_ns[0]) / NS
        h = np.radians(deg + amplitude_deg * np.sin(2 * np.pi * t_s / 15.0 + 2.0 * k))
        R = rotation_z(h) @ matrix_from_quaternion(tr.q_G_S)
        out[loc] = ImuTrack(
            loc, tr.topic, tr.t_ns, tr.stamp_ns, quaternion_from_matrix(R), tr.gyro_S, tr.accel_S
        )
    return out


def test_heading_knots_follow_headings_that_wander_over_the_take() -> None:
    """Headings that move by ±4° over a 40 s take bias the lengths fitted with one heading per
    IMU; the heading knots (every HEADING_KNOT_S) follow them and the lengths come back."""
    s = synthetic_take(0, duration_s=40.0)
    imus = _drifting_headings(dict(s.imus), 4.0)
    prior = population_prior(1.75, std_m=0.03)
    m = segment_measurements(s.track, imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    args = (m, imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, prior.mean, prior)
    constant = refine_mounts(*args, heading_knot_s=None)
    knots = refine_mounts(*args)
    truth = s.lengths.as_array()
    err_constant = np.abs(constant.lengths.as_array() - truth).mean()
    err_knots = np.abs(knots.lengths.as_array() - truth).mean()
    assert constant.heading_track_deg.shape == (1, 3)
    assert knots.heading_track_deg.shape[0] >= 10
    assert err_knots < 0.5 * err_constant and err_knots < 0.002
    assert knots.rms_after_m < constant.rms_after_m
    # The upper arm's fitted heading follows the truth's wander (the sign: a correction).
    t_s = (knots.heading_knots_ns - s.imus["upper_arm"].t_ns[0]) / NS
    true = -(HEADINGS_DEG["upper_arm"] + 4.0 * np.sin(2 * np.pi * t_s / 15.0))
    fitted = knots.heading_track_deg[:, 0]
    assert np.corrcoef(fitted, true)[0, 1] > 0.8
    assert np.sqrt(np.mean((fitted - true) ** 2)) < 1.5
    with pytest.raises(ValueError, match="heading_knot_s"):
        refine_mounts(*args, heading_knot_s=0.0)


def test_hand_axes_are_left_out_where_the_palm_is_not_confident() -> None:
    s = synthetic_take(5, duration_s=6.0)
    alpha = s.track.alpha.copy()
    alpha[::2, BASE_JOINTS[2]] = 0.1  # the middle finger's base, every other frame
    track = dataclasses.replace(s.track, alpha=alpha)
    m = segment_measurements(track, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    assert m.x_H_Sc is not None
    rows = np.isfinite(m.x_H_Sc).all(axis=1)
    np.testing.assert_array_equal(rows, alpha[:, BASE_JOINTS[2]] > 0.5)
    np.testing.assert_allclose(np.linalg.norm(m.x_H_Sc[rows], axis=1), 1.0, atol=1e-9)
    ref = refine_mounts(m, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, s.lengths, population_prior(1.75))
    assert ref.n_wrist == rows.sum()
    assert m.select(np.flatnonzero(rows)).x_H_Sc.shape == (rows.sum(), 3)
