"""Segment-length Kalman filter (Sec. 5.3.2): measurement assembly, lag, filter, calibration."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import WRIST_NODES
from handctl.body.skeleton import SegmentLengths
from handctl.calibration.segments import (
    GATE_CHI2_3DOF_999,
    WRIST_ALPHA_MIN,
    SegmentCalibration,
    SegmentFilter,
    SegmentMeasurements,
    WristNoise,
    calibrate_segments,
    estimate_camera_lag,
    information_matrix,
    manual_prior,
    population_prior,
    prior_from_session,
    segment_measurements,
)
from handctl.errors import CalibrationError, ShapeError
from handctl.session.strip import strip_truth

from helpers.segment_takes import TRUE_LENGTHS, small_rotation, synthetic_take

SEEDS = (0, 1, 2, 3)

WIDE = 0.03  # m: a deliberately wide prior, so that the synthetic data decide


@pytest.fixture(scope="module")
def takes() -> dict[int, object]:
    return {seed: synthetic_take(seed) for seed in SEEDS}


def _measure(s: object, **kw: object) -> SegmentMeasurements:
    return segment_measurements(
        s.track, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=kw.pop("lag_s", s.lag_s), **kw
    )


# --- measurement assembly --------------------------------------------------------------------


def test_measurement_matrix_reproduces_the_wrist(takes: dict) -> None:
    s = takes[0]
    m = _measure(s)
    assert len(m) == len(s.track) and m.H.shape == (len(m), 3, 6)
    pred = np.einsum("nij,j->ni", m.H, s.lengths.as_array())
    # Left over: the camera's 3 ms jitter at arm speed, not a frame or sign error (cm).
    err = np.linalg.norm(pred - s.wrist_true_Sc, axis=1)
    assert np.median(err) < 2e-3 and err.max() < 1e-2
    # The wrist measurement is the mean of the two wrist nodes (placed ±3 cm about it).
    assert np.abs(m.z_Sc - s.wrist_true_Sc).std() < 0.01
    np.testing.assert_allclose(m.t_ns, s.track.log_time_ns - round(s.lag_s * 1e9))
    assert m.counts == {
        "frames": len(s.track),
        "found": len(s.track),
        "unambiguous": len(s.track),
        "confident": len(s.track),
    }


def test_wrong_lag_leaves_larger_residuals(takes: dict) -> None:
    s = takes[1]
    x = s.lengths.as_array()

    def rms(lag: float) -> float:
        m = _measure(s, lag_s=lag)
        return float(np.sqrt(np.mean((np.einsum("nij,j->ni", m.H, x) - s.wrist_true_Sc) ** 2)))

    assert rms(s.lag_s) < 0.5 * rms(s.lag_s + 0.06)


@pytest.mark.parametrize("true_lag", [0.012, 0.023, 0.061])
def test_lag_recovery(true_lag: float) -> None:
    s = synthetic_take(7, lag_s=true_lag, duration_s=30.0)
    lag = estimate_camera_lag(s.track, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt)
    assert abs(lag - true_lag) < 0.002
    m = segment_measurements(s.track, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt)  # lag estimated
    assert m.lag_s == pytest.approx(lag)


def test_unusable_frames_are_dropped_and_counted(takes: dict) -> None:
    s = takes[0]
    n = len(s.track)
    found = s.track.found.copy()
    found[:100] = False
    amb = s.track.hand_ambiguous.copy()
    amb[100:150] = True
    alpha = s.track.alpha.copy()
    # Mean wrist α below the threshold: dropped; one node sure and one lost: kept.
    alpha[150:175, WRIST_NODES[0]] = 2 * WRIST_ALPHA_MIN - 0.1
    alpha[150:175, WRIST_NODES[1]] = 0.0
    alpha[175:200, WRIST_NODES[0]] = 1.0
    alpha[175:200, WRIST_NODES[1]] = 0.02
    alpha[200:225, 3] = 0.0  # a fingertip does not matter
    joints = s.track.joints_Sc.copy()
    joints[:100] = np.nan
    track = replace(s.track, found=found, hand_ambiguous=amb, alpha=alpha, joints_Sc=joints)
    m = segment_measurements(track, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    assert m.counts == {"frames": n, "found": n - 100, "unambiguous": n - 150, "confident": n - 175}
    assert len(m) == n - 175 and np.all(m.alpha_wrist >= WRIST_ALPHA_MIN)
    assert np.isin(s.track.log_time_ns[175:200] - round(s.lag_s * 1e9), m.t_ns).all()


def test_no_usable_frame_says_the_hand_was_never_in_view(takes: dict) -> None:
    s = takes[0]
    n = len(s.track)
    track = replace(s.track, found=np.zeros(n, dtype=bool))
    with pytest.raises(CalibrationError, match=r"the hand was never in view .*found in 0"):
        segment_measurements(track, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=0.02)
    low = replace(s.track, alpha=np.full((n, 23), 0.2))
    with pytest.raises(CalibrationError, match=rf"never in view.*{n} depth frames.*found in {n}"):
        segment_measurements(low, s.imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt)


def test_missing_imu_or_mount_is_a_calibration_error(takes: dict) -> None:
    s = takes[0]
    imus = {k: v for k, v in s.imus.items() if k != "forearm"}
    with pytest.raises(CalibrationError, match="forearm IMU"):
        segment_measurements(s.track, imus, s.mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=0.02)
    mounts = {k: v for k, v in s.mounts.items() if k != "head"}
    with pytest.raises(CalibrationError, match="mounting rotation for the head"):
        segment_measurements(s.track, s.imus, mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=0.02)
    with pytest.raises(ValueError, match="R_Sh_Sc"):
        segment_measurements(s.track, s.imus, s.mounts, np.ones((3, 3)), s.R_G_Bt, lag_s=0.02)


def test_measurement_shapes_are_checked() -> None:
    with pytest.raises(ShapeError, match="H"):
        SegmentMeasurements(np.arange(4), np.zeros((4, 3)), np.zeros((4, 3, 5)), np.ones(4))
    with pytest.raises(ValueError, match="alpha_wrist"):
        SegmentMeasurements(np.arange(4), np.zeros((4, 3)), np.zeros((4, 3, 6)), np.zeros(4))
    with pytest.raises(ShapeError, match="finite"):
        SegmentMeasurements(np.arange(1), np.full((1, 3), np.nan), np.zeros((1, 3, 6)), [1.0])


# --- the filter ------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
def test_filter_converges_to_the_truth_within_its_sigma(takes: dict, seed: int) -> None:
    s = takes[seed]
    cal = calibrate_segments(_measure(s), population_prior(1.75, std_m=WIDE))
    err = cal.lengths.as_array() - s.lengths.as_array()
    prior_err = population_prior(1.75, std_m=WIDE).mean.as_array() - s.lengths.as_array()
    assert cal.n_updates == 1000 and cal.converged
    assert np.all(np.abs(err) < 3.5 * cal.std_m), (err, cal.std_m)
    assert np.all(cal.std_m < 0.004)
    assert np.abs(err).mean() < 0.25 * np.abs(prior_err).mean() + 1e-3


def test_filter_error_is_consistent_with_sigma_over_seeds(takes: dict) -> None:
    z = np.concatenate(
        [
            (
                calibrate_segments(
                    _measure(s), population_prior(1.75, std_m=WIDE)
                ).lengths.as_array()
                - s.lengths.as_array()
            )
            / calibrate_segments(_measure(s), population_prior(1.75, std_m=WIDE)).std_m
            for s in takes.values()
        ]
    )
    # Normalised errors of a consistent filter have unit spread (24 samples: loose bounds).
    assert 0.3 < float(np.sqrt(np.mean(z**2))) < 2.0


def test_covariance_shrinks_monotonically(takes: dict) -> None:
    q = 1e-5
    cal = calibrate_segments(
        _measure(takes[2]), population_prior(1.75, std_m=WIDE), process_std_m=q
    )
    var = cal.std_history**2
    assert np.all(np.diff(var, axis=0) <= q**2 + 1e-15)
    assert np.all(var[-1] < 0.05 * var[0])
    assert cal.updates.tolist() == list(range(1001))


def test_gate_rejects_outliers(takes: dict) -> None:
    s = takes[3]
    m = _measure(s)
    rng = np.random.default_rng(5)
    bad = rng.choice(np.arange(50, 900), size=60, replace=False)  # all before the stop
    z = m.z_Sc.copy()
    z[bad] += rng.choice([-1, 1], size=(60, 3)) * rng.uniform(0.08, 0.2, size=(60, 3))
    spoiled = replace(m, z_Sc=z)
    gated = calibrate_segments(spoiled, population_prior(1.75, std_m=WIDE))
    ungated = calibrate_segments(spoiled, population_prior(1.75, std_m=WIDE), gate_chi2=np.inf)
    truth = s.lengths.as_array()
    assert gated.n_gated >= 57 and ungated.n_gated == 0
    assert gated.n_measurements == 1000 + gated.n_gated
    assert np.abs(gated.lengths.as_array() - truth).max() < 0.006
    assert (
        np.abs(ungated.lengths.as_array() - truth).mean()
        > 2 * np.abs(gated.lengths.as_array() - truth).mean()
    )


def test_filter_stops_after_max_updates(takes: dict) -> None:
    m = _measure(takes[0])
    cal = calibrate_segments(m, population_prior(1.75, std_m=WIDE), max_updates=50)
    assert cal.n_updates == 50 and cal.n_measurements == 50 and cal.converged
    assert cal.mean_history.shape == (51, 6) and cal.std_history.shape == (51, 6)
    kf = SegmentFilter(
        population_prior(1.75, std_m=WIDE).mean,
        population_prior(1.75, std_m=WIDE).covariance,
        max_updates=2,
    )
    R = np.eye(3) * 1e-4
    assert kf.update(m.z_Sc[0], m.H[0], R) and kf.update(m.z_Sc[1], m.H[1], R)
    before = kf.mean
    assert kf.done and not kf.update(m.z_Sc[2], m.H[2], R)
    np.testing.assert_array_equal(kf.mean, before)
    few = calibrate_segments(m.select(np.arange(30)), population_prior(1.75, std_m=WIDE))
    assert few.n_updates == 30 and not few.converged


def test_joseph_form_keeps_p_symmetric_positive_definite(takes: dict) -> None:
    m = _measure(takes[1])
    prior = population_prior(1.75, std_m=0.5)
    kf = SegmentFilter(
        prior.mean, prior.covariance, process_std_m=0.0, gate_chi2=np.inf, max_updates=10_000
    )
    R = np.eye(3) * 1e-12  # near-exact measurements: the hard case for round-off
    for i in range(len(m)):
        kf.update(m.z_Sc[i], m.H[i], R)
    P = kf.covariance
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > 0


def test_positivity_guard(takes: dict) -> None:
    m = _measure(takes[0])
    prior = population_prior(1.75, std_m=0.5)
    kf = SegmentFilter(prior.mean, prior.covariance, gate_chi2=np.inf, min_length_m=0.01)
    # A wrist far behind the camera pulls some lengths negative; the guard holds them.
    kf.update(np.array([0.0, 0.0, -3.0]), m.H[0], np.eye(3) * 1e-4)
    assert np.all(kf.mean >= 0.01) and kf.n_clamped == 1


def test_filter_constructor_and_update_reject_bad_input() -> None:
    prior = population_prior(1.7, std_m=WIDE)
    with pytest.raises(ValueError, match="positive definite"):
        SegmentFilter(prior.mean, np.zeros((6, 6)))
    with pytest.raises(ValueError, match="symmetric"):
        SegmentFilter(prior.mean, np.eye(6) + np.triu(np.ones((6, 6)), 1))
    with pytest.raises(ShapeError, match=r"\(6, 6\)"):
        SegmentFilter(prior.mean, np.eye(5))
    with pytest.raises(ShapeError, match=r"\(6,\)"):
        SegmentFilter(np.ones(5), np.eye(6))
    with pytest.raises(TypeError):
        SegmentFilter(prior.mean)  # type: ignore[call-arg]  # no half-set-up filter
    kf = SegmentFilter(prior.mean, prior.covariance)
    with pytest.raises(ShapeError, match="update needs"):
        kf.update(np.zeros(3), np.zeros((3, 5)), np.eye(3))
    with pytest.raises(CalibrationError, match="never in view"):
        calibrate_segments(
            SegmentMeasurements(
                np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 6)), np.zeros(0)
            ),
            prior,
        )


def test_all_measurements_gated_is_a_calibration_error(takes: dict) -> None:
    m = _measure(takes[0]).select(np.arange(20))
    far = replace(m, z_Sc=m.z_Sc + 5.0)
    with pytest.raises(CalibrationError, match="rejected by the filter's gate"):
        calibrate_segments(far, population_prior(1.75, std_m=0.01))


def test_noise_model_scales_with_alpha() -> None:
    cov = WristNoise((0.005, 0.005, 0.01)).covariance([1.0, 0.5])
    np.testing.assert_allclose(
        np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), [[0.005, 0.005, 0.01], [0.01, 0.01, 0.02]]
    )
    with pytest.raises(ValueError):
        WristNoise((0.0, 1.0, 1.0))


# --- observability ---------------------------------------------------------------------------


def test_head_motion_makes_the_neck_and_shoulder_observable() -> None:
    moving = _measure(synthetic_take(4, duration_s=20.0))
    still = _measure(synthetic_take(4, duration_s=20.0, head_amp_rad=0.0))
    eig_moving = np.linalg.eigvalsh(information_matrix(moving))
    eig_still = np.linalg.eigvalsh(information_matrix(still))
    # With the head still the columns of l1..l4 are four constant vectors in 3-D: one
    # combination of them is not observed at all; head motion observes it.
    assert eig_still[0] < 1e-9 * eig_still[-1]
    assert eig_moving[0] > 1e-4 * eig_moving[-1]
    crlb = np.sqrt(np.diag(np.linalg.inv(information_matrix(moving))))
    assert np.all(crlb < 0.004)


# --- prior and results -----------------------------------------------------------------------


def test_population_prior() -> None:
    p = population_prior(1.75)
    np.testing.assert_allclose(p.mean.as_array(), TRUE_LENGTHS.as_array(), atol=0.01)
    # A few percent of each length (ANTHROPOMETRY.md), never below the floor.
    np.testing.assert_allclose(p.std_m, np.maximum(0.05 * p.mean.as_array(), 0.004))
    assert p.source == "population"
    assert np.all(population_prior(1.75, std_m=0.03).std_m == 0.03)
    with pytest.raises(CalibrationError, match="height"):
        population_prior(17.5)
    m = manual_prior(SegmentLengths(0.1, 0.2, 0.1, 0.2, 0.3, 0.25), std_m=0.02)
    assert m.source == "manual" and np.all(m.std_m == 0.02)


def test_calibration_round_trips_through_json(takes: dict) -> None:
    cal = calibrate_segments(
        _measure(takes[0]), population_prior(1.75, std_m=WIDE), max_updates=100
    )
    back = SegmentCalibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    assert back.lengths == cal.lengths and back.n_updates == 100 and back.lag_s == cal.lag_s
    np.testing.assert_array_equal(back.mean_history, cal.mean_history)
    np.testing.assert_array_equal(back.covariance, cal.covariance)
    assert back.prior.to_dict() == cal.prior.to_dict()
    with pytest.raises(CalibrationError, match="incomplete"):
        SegmentCalibration.from_dict({"lengths_m": {}})


def test_wrong_mounts_bias_the_lengths(takes: dict) -> None:
    """The chain needs the mountings: 4° of upper-arm mounting error shows in the result."""
    s = takes[0]
    rng = np.random.default_rng(3)
    good = calibrate_segments(_measure(s), population_prior(1.75, std_m=WIDE))
    tilted = dict(s.mounts, upper_arm=small_rotation(rng, np.radians(4.0)) @ s.mounts["upper_arm"])
    bad_m = segment_measurements(s.track, s.imus, tilted, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    bad = calibrate_segments(bad_m, population_prior(1.75, std_m=WIDE), gate_chi2=np.inf)
    truth = s.lengths.as_array()
    assert (
        np.abs(bad.lengths.as_array() - truth).max()
        > 1.5 * np.abs(good.lengths.as_array() - truth).max()
    )


# --- a recorded take through the real depth network ------------------------------------------


REAL_S = 18.0


@pytest.fixture(scope="module")
def protocol_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from handctl.cli.main import main

    path = tmp_path_factory.mktemp("segtakes") / "protocol.mcap"
    rc = main(
        [
            "record",
            "--quiet",
            "--out",
            str(path),
            "--scenario",
            "protocol",
            "--subject",
            "seg-ci",
            "--seed",
            "2",
            "--duration",
            str(REAL_S),
        ]
    )
    assert rc == 0
    return path


def _true_mounts(name: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    from handctl.sim.subject import Subject

    sub = Subject.from_name(name)
    return {"head": sub.R_Bh_Sh, "upper_arm": sub.R_Bu_Su, "forearm": sub.R_Bf_Sf}, sub.R_Sh_Sc


def _calibrate_take(path: Path, mounts: dict, R_Sh_Sc: np.ndarray) -> SegmentCalibration:
    import torch

    from handctl.calibration.streams import load_imu_tracks, trunk_rotation
    from handctl.perception.track import estimate_depth_track

    torch.set_num_threads(1)
    track = estimate_depth_track(path, every=8)
    imus = load_imu_tracks(path)
    m = segment_measurements(track, imus, mounts, R_Sh_Sc, trunk_rotation(path))
    # The tape-measure prior is centimetres off (Fig. 14): room to show the filter's pull.
    return calibrate_segments(m, prior_from_session(path, use_manual=True))


def test_recorded_take_moves_towards_the_truth_and_needs_no_truth(
    protocol_take: Path, tmp_path: Path
) -> None:
    from handctl.sim.subject import Subject

    mounts, R_Sh_Sc = _true_mounts("seg-ci")
    cal = _calibrate_take(protocol_take, mounts, R_Sh_Sc)
    truth = Subject.from_name("seg-ci").segments.as_array()
    err = np.abs(cal.lengths.as_array() - truth)
    prior_err = np.abs(cal.prior.mean.as_array() - truth)
    assert cal.n_updates >= 25
    assert cal.prior.source == "manual"
    # A few dozen updates: the arm and the shoulder offset (observed in every frame) move in,
    # l1..l3 need head pitch and more frames (see the observability test).
    assert err.mean() < 0.7 * prior_err.mean()
    assert np.all(err[3:] < prior_err[3:])
    assert np.all(cal.std_m < cal.prior.std_m)
    assert 0.0 < cal.lag_s < 0.06

    stripped = strip_truth(protocol_take, tmp_path / "no_truth.mcap")
    again = _calibrate_take(stripped, mounts, R_Sh_Sc)
    np.testing.assert_array_equal(again.lengths.as_array(), cal.lengths.as_array())
    assert again.lag_s == cal.lag_s and again.n_updates == cal.n_updates


def test_prior_from_session_reads_height_and_manual(protocol_take: Path, tmp_path: Path) -> None:
    from handctl.sim.subject import Subject

    sub = Subject.from_name("seg-ci")
    p = prior_from_session(protocol_take)
    np.testing.assert_allclose(p.mean.as_array(), population_prior(sub.height_m).mean.as_array())
    manual = prior_from_session(protocol_take, use_manual=True)
    assert manual.source == "manual"
    np.testing.assert_allclose(manual.mean.as_array(), sub.manual_measurements.as_array())


def test_gate_is_the_999_quantile_of_chi2_3dof() -> None:
    from scipy.stats import chi2

    assert chi2.ppf(0.999, 3) == pytest.approx(GATE_CHI2_3DOF_999, rel=1e-9)
