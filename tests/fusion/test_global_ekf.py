"""Global hand-tracking EKF (paper Sec. 5.4): unit properties, the reference, a simulated take."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from handctl.body.skeleton import SegmentLengths
from handctl.errors import ConfigError, ShapeError
from handctl.fusion.global_ekf import (
    LOCATIONS,
    STATE_DIM,
    BodyCalibration,
    CameraReading,
    EkfNoise,
    GlobalEkf,
    ImuReading,
    ImuReadings,
    chain_position_Sc,
    imu_slices,
)
from handctl.fusion.reference_ekf import ReferenceEkf
from handctl.geometry import (
    matrix_from_quaternion,
    quaternion_angle,
    quaternion_conjugate,
    quaternion_from_matrix,
    quaternion_from_rotvec,
    quaternion_multiply,
    rotvec_from_quaternion,
)

SEGMENTS = SegmentLengths(0.11, 0.19, 0.08, 0.19, 0.32, 0.26)
MS = 1_000_000
PAPER_NOISE = EkfNoise(
    heading_bias_initial_std_rad=0.0, heading_bias_random_walk_rad_per_sqrt_s=0.0
)
"""The filter without heading-bias states (the paper's, and handctl's before issue 26)."""


def _rot(v: list[float] | np.ndarray) -> np.ndarray:
    return matrix_from_quaternion(quaternion_from_rotvec(np.asarray(v, dtype=float)))


def _random_calibration(rng: np.random.Generator) -> BodyCalibration:
    R = [_rot(rng.normal(0.0, 1.0, 3)) for _ in range(5)]
    return BodyCalibration(SEGMENTS, *R)


def _readings(q: list[np.ndarray], gyro: list[np.ndarray], t_ns: int = 0) -> ImuReadings:
    return ImuReadings(t_ns, *(ImuReading(a, b) for a, b in zip(q, gyro, strict=True)))


def _perturb(q: np.ndarray, rng: np.random.Generator, std: float) -> np.ndarray:
    return quaternion_multiply(quaternion_from_rotvec(rng.normal(0.0, std, 3)), q)


# -- process model -------------------------------------------------------------------------------


def test_first_order_integration_is_second_order_accurate() -> None:
    """Eq. 21 (renormalised) for constant omega: global error O(dt^2) against Exp(omega T)."""
    omega = np.array([0.9, -0.5, 1.6])  # rad/s, 1.9 rad/s
    q0 = quaternion_from_rotvec([0.3, -0.2, 0.5])
    cal = BodyCalibration(SEGMENTS, *(np.eye(3) for _ in range(5)))
    exact = quaternion_multiply(q0, quaternion_from_rotvec(omega * 1.0))
    errors = []
    for dt_ms in (20, 10, 5):
        f = GlobalEkf(cal, EkfNoise(), _readings([q0] * 3, [omega] * 3))
        for _ in range(1000 // dt_ms):
            f.predict(dt_ms / 1000)
        errors.append(float(quaternion_angle(f.q_G_S("forearm"), exact)))
    # Halving dt quarters the error; the leading term is |omega|^3 dt^2 T / 12.
    assert errors[0] / errors[1] == pytest.approx(4.0, rel=0.05)
    assert errors[1] / errors[2] == pytest.approx(4.0, rel=0.05)
    assert errors[1] == pytest.approx(np.linalg.norm(omega) ** 3 * 0.01**2 / 12, rel=0.05)


def test_paper_model_with_zero_correlation_time_is_eq20() -> None:
    """chain_correlation_s = 0 is the paper's p_t = chain(q_t) + e^p: after a predict the hand
    position is the skeleton's, whatever the camera said before."""
    rng = np.random.default_rng(3)
    cal = _random_calibration(rng)
    q = [quaternion_from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    w = [rng.normal(0, 1, 3) for _ in range(3)]
    f = GlobalEkf(cal, EkfNoise(chain_correlation_s=0.0), _readings(q, w))
    f.update_camera(f.p_Sc + np.array([0.02, -0.01, 0.015]), 1.0)
    assert not np.allclose(f.p_Sc, f.chain_position_Sc())
    f.predict(0.01)
    np.testing.assert_allclose(f.p_Sc, f.chain_position_Sc(), atol=1e-15)
    # The default keeps what the camera taught: the offset decays with tau, not at once.
    g = GlobalEkf(cal, EkfNoise(), _readings(q, w))
    g.update_camera(g.p_Sc + np.array([0.02, -0.01, 0.015]), 1.0)
    before = g.p_Sc - g.chain_position_Sc()
    g.predict(0.01)
    after = g.p_Sc - g.chain_position_Sc()
    np.testing.assert_allclose(after, math.exp(-0.01 / 20.0) * before, rtol=1e-12)


def test_fast_chain_matches_the_skeleton_module() -> None:
    rng = np.random.default_rng(4)
    cal = _random_calibration(rng)
    q = [quaternion_from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    f = GlobalEkf(cal, EkfNoise(), _readings(q, [np.zeros(3)] * 3))
    expected = chain_position_Sc(*(matrix_from_quaternion(x) for x in q), cal)
    np.testing.assert_allclose(f.chain_position_Sc(), expected, atol=1e-14)
    np.testing.assert_allclose(f.p_Sc, expected, atol=1e-14)
    # Broadcasting over T orientations, as the IMU-only baseline uses it.
    Rs = [np.stack([matrix_from_quaternion(x)] * 4) for x in q]
    assert chain_position_Sc(*Rs, cal).shape == (4, 3)
    # The hand in G relative to the neck: camera-frame hand minus the camera-to-neck vector.
    R_G_Sc = matrix_from_quaternion(q[0]) @ cal.R_Sh_Sc
    R_G_Bh = matrix_from_quaternion(q[0]) @ cal.R_Bh_Sh.T
    AC_G = R_G_Bh @ np.array([0.0, SEGMENTS.l2, -SEGMENTS.l1])
    np.testing.assert_allclose(f.hand_position_G(), R_G_Sc @ f.p_Sc - AC_G, atol=1e-14)


def test_chain_with_heading_biases_undoes_them_per_imu() -> None:
    """``chain_position_Sc(..., heading_bias_rad=h)`` on outputs ``Rz(h_k) R_k`` is the chain of
    the true ``R_k``; a bias on the wrong IMU (or of the wrong sign) does not undo it."""
    from handctl.geometry.rotations import rotation_z

    rng = np.random.default_rng(7)
    cal = _random_calibration(rng)
    R = [np.stack([_rot(rng.normal(0, 1, 3)) for _ in range(5)]) for _ in range(3)]
    h = rng.normal(0.0, 0.1, (5, 3))
    measured = [rotation_z(h[:, k]) @ R[k] for k in range(3)]
    truth = chain_position_Sc(*R, cal)
    np.testing.assert_allclose(chain_position_Sc(*measured, cal, h), truth, atol=1e-12)
    assert np.abs(chain_position_Sc(*measured, cal) - truth).max() > 1e-3
    assert np.abs(chain_position_Sc(*measured, cal, h[:, ::-1]) - truth).max() > 1e-3
    assert np.abs(chain_position_Sc(*measured, cal, -h) - truth).max() > 1e-3
    # One bias per IMU broadcasts over the T orientations.
    one = [rotation_z(h[0, k]) @ R[k] for k in range(3)]
    np.testing.assert_allclose(chain_position_Sc(*one, cal, h[0]), truth, atol=1e-12)
    with pytest.raises(ShapeError, match="heading_bias_rad"):
        chain_position_Sc(*measured, cal, np.zeros(2))
    with pytest.raises(ShapeError, match="heading_bias_rad"):
        chain_position_Sc(*measured, cal, np.full(3, np.nan))


# -- estimation properties ------------------------------------------------------------------------


def test_static_filter_converges_on_a_constant_gyro_bias() -> None:
    rng = np.random.default_rng(5)
    cal = BodyCalibration(SEGMENTS, *(np.eye(3) for _ in range(5)))
    q0 = [quaternion_from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    bias = [rng.normal(0.0, math.radians(0.7), 3) for _ in range(3)]
    f = GlobalEkf(cal, EkfNoise(), _readings(q0, bias))
    for i in range(1, 2001):  # 20 s at 100 Hz
        readings = {
            loc: ImuReading(
                _perturb(q0[k], rng, math.radians(0.5)),
                bias[k] + rng.normal(0.0, math.radians(0.1), 3),
            )
            for k, loc in enumerate(LOCATIONS)
        }
        f.step(i * 10 * MS, imu=readings)
    for k, loc in enumerate(LOCATIONS):
        err = np.abs(f.gyro_bias_S(loc) - bias[k])
        assert err.max() < math.radians(0.02), (loc, np.degrees(err))
        assert np.abs(f.omega_S(loc)).max() < math.radians(0.3)  # the gyro noise level
        sd = np.sqrt(np.diag(f.P)[imu_slices(loc)[2]])
        assert np.all(err < 4 * sd)  # consistent with its own covariance


def test_covariance_stays_symmetric_positive_definite_over_10k_random_steps() -> None:
    rng = np.random.default_rng(6)
    cal = _random_calibration(rng)
    q = [quaternion_from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    f = GlobalEkf(cal, EkfNoise(), _readings(q, [rng.normal(0, 1, 3) for _ in range(3)]))
    worst_asym, worst_eig = 0.0, np.inf
    for i in range(10_000):
        op = rng.integers(0, 5)
        if op == 0:
            f.predict(float(rng.uniform(0.0, 0.05)))
        elif op <= 3:
            loc = LOCATIONS[op - 1]
            f.update_imu(
                loc, _perturb(f.q_G_S(loc), rng, 0.02), f.omega_S(loc) + rng.normal(0, 0.5, 3)
            )
        else:
            f.update_camera(f.p_Sc + rng.normal(0, 0.05, 3), float(rng.uniform(0, 1)))
        if i % 50 == 0 or i > 9_990:
            P = f.P
            worst_asym = max(worst_asym, float(np.abs(P - P.T).max()))
            worst_eig = min(worst_eig, float(np.linalg.eigvalsh(P).min()))
    assert worst_asym == 0.0
    assert worst_eig > 0.0
    assert np.all(np.isfinite(f.P))


def _steady_filter(rng: np.random.Generator) -> tuple[GlobalEkf, np.ndarray]:
    """A filter that has seen a static hand for 2 s (IMUs at 100 Hz, camera at 30 Hz)."""
    cal = _random_calibration(rng)
    q = [quaternion_from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    f = GlobalEkf(cal, EkfNoise(), _readings(q, [np.zeros(3)] * 3))
    hand = f.p_Sc + np.array([0.01, 0.0, -0.01])
    for i in range(1, 201):
        imu = {
            loc: ImuReading(_perturb(q[k], rng, 0.005), np.zeros(3))
            for k, loc in enumerate(LOCATIONS)
        }
        cam = CameraReading(hand + rng.normal(0, 0.003, 3), 1.0) if i % 3 == 0 else None
        f.step(i * 10 * MS, imu=imu, camera=cam)
    return f, hand


def test_gate_rejects_a_30_cm_jump_and_accepts_a_1_cm_one() -> None:
    rng = np.random.default_rng(7)
    f, hand = _steady_filter(rng)
    p0, P0 = f.p_Sc, f.P
    jump = np.array([0.0, -0.3, 0.0])  # the occluder in front of the hand, mistaken for it
    inn = f.update_camera(hand + jump, 1.0)
    assert not inn.accepted and inn.nis > f.noise.camera_gate_chi2
    np.testing.assert_array_equal(f.p_Sc, p0)
    np.testing.assert_array_equal(f.P, P0)
    # Even a low-confidence outlier (sigma 20x larger) at 30 cm does not get in at alpha 0.3.
    assert not f.update_camera(hand + jump, 0.3).accepted
    inn = f.update_camera(hand + np.array([0.006, 0.006, -0.005]), 1.0)
    assert inn.accepted and inn.kind == "camera"
    assert np.linalg.norm(f.p_Sc - p0) > 1e-3
    assert np.trace(f.P[:3, :3]) < np.trace(P0[:3, :3])


def test_camera_confidence_scales_the_measurement_noise() -> None:
    nz = EkfNoise(camera_std_m=0.01, camera_alpha_min=0.1)
    assert nz.camera_sigma_m(1.0) == pytest.approx(0.01)
    assert nz.camera_sigma_m(0.5) == pytest.approx(0.02)
    assert nz.camera_sigma_m(0.0) == pytest.approx(0.1)
    moves = []
    for alpha in (1.0, 0.2):
        f, _ = _steady_filter(np.random.default_rng(8))
        p0 = f.p_Sc
        f.update_camera(p0 + np.array([0.01, 0.0, 0.0]), alpha)
        moves.append(float(f.p_Sc[0] - p0[0]))
    assert moves[0] > 3 * moves[1] > 0


def test_camera_corrects_orientation_tilt_through_the_chain() -> None:
    """A forearm orientation that is off by 8° about a horizontal axis, no forearm orientation
    readings: the camera's hand position pulls the forearm back through the cross-covariance
    of p and dtheta (Eq. 20), and the error about the forearm's own axis (unobservable from a
    point) stays."""
    rng = np.random.default_rng(9)
    R_G_Bt = _rot([-math.pi / 2, 0, 0])  # facing north: trunk y (down) is -z_G
    cal = BodyCalibration(SEGMENTS, np.eye(3), np.eye(3), np.eye(3), np.eye(3), R_G_Bt)
    # Arms forward and bent (elbow flexed 70°), head looking down at the hand.
    R_G_Sh = R_G_Bt @ _rot([-0.6, 0, 0])
    R_G_Su = R_G_Bt @ _rot([0.3, 0, 0])
    R_G_Sf = R_G_Bt @ _rot([1.5, 0, 0])
    true = [quaternion_from_matrix(R) for R in (R_G_Sh, R_G_Su, R_G_Sf)]
    hand = chain_position_Sc(R_G_Sh, R_G_Su, R_G_Sf, cal)
    axis_G = R_G_Sf @ np.array([0.0, 1.0, 0.0])  # the forearm's long axis in G
    tilt_axis = np.cross(axis_G, [0.0, 0.0, 1.0])
    tilt_axis /= np.linalg.norm(tilt_axis)
    wrong = quaternion_multiply(quaternion_from_rotvec(math.radians(8.0) * tilt_axis), true[2])
    # A static scene: a small rate random walk keeps the unobservable twist from wandering.
    noise = EkfNoise(
        orientation_tilt_std_rad=math.radians(10),
        chain_std_m=0.01,
        angular_rate_random_walk_rad_s_per_sqrt_s=0.01,
    )
    f = GlobalEkf(cal, noise, _readings([true[0], true[1], wrong], [np.zeros(3)] * 3))
    P0 = f.P
    th = imu_slices("forearm")[0]
    assert np.abs(P0[0:3, th]).max() > 1e-4  # p is tied to the forearm's attitude
    for i in range(1, 301):
        imu = {
            loc: ImuReading(_perturb(true[k], rng, math.radians(0.5)), np.zeros(3))
            for k, loc in enumerate(LOCATIONS[:2])
        }
        cam = CameraReading(hand + rng.normal(0, 0.003, 3), 1.0) if i % 3 == 0 else None
        f.step(i * 10 * MS, imu=imu, camera=cam)
    err = rotvec_from_quaternion(
        quaternion_multiply(f.q_G_S("forearm"), quaternion_conjugate(true[2]))
    )
    # Started at 8° about tilt_axis: now well under a degree about it, while the twist about
    # the forearm's axis (which moves the wrist nowhere) gets no correction and stays small.
    assert abs(float(err @ tilt_axis)) < math.radians(1.0)
    assert abs(float(err @ axis_G)) < math.radians(1.0)
    assert np.linalg.norm(f.p_Sc - hand) < 0.005


@pytest.mark.parametrize(("heading_states", "tol_deg"), [(False, 0.05), (True, 0.1)])
def test_noise_free_motion_converges_from_a_wrong_start(
    heading_states: bool, tol_deg: float
) -> None:
    """Constant rotation of all three IMUs, exact readings: started 3° and 0.5 rad/s off, the
    filter ends on the truth. With heading-bias states part of the start's heading error is
    first taken for a heading bias, which only the camera tells apart: it ends within 0.1°."""
    rng = np.random.default_rng(10)
    cal = _random_calibration(rng)
    q0 = [quaternion_from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    omega = [rng.normal(0, 1.0, 3) for _ in range(3)]
    start = [_perturb(q, rng, math.radians(3.0)) for q in q0]
    noise = EkfNoise() if heading_states else PAPER_NOISE
    f = GlobalEkf(cal, noise, _readings(start, [w + 0.5 for w in omega]))

    def truth(t_s: float) -> list[np.ndarray]:
        return [
            quaternion_multiply(q, quaternion_from_rotvec(w * t_s))
            for q, w in zip(q0, omega, strict=True)
        ]

    for i in range(1, 501):
        t = i / 100
        qt = truth(t)
        imu = {loc: ImuReading(qt[k], omega[k]) for k, loc in enumerate(LOCATIONS)}
        hand = chain_position_Sc(*(matrix_from_quaternion(x) for x in qt), cal)
        cam = CameraReading(hand, 1.0) if i % 3 == 0 else None
        f.step(i * 10 * MS, imu=imu, camera=cam)
    qt = truth(5.0)
    for k, loc in enumerate(LOCATIONS):
        assert float(quaternion_angle(f.q_G_S(loc), qt[k])) < math.radians(tol_deg)
        assert np.abs(f.omega_S(loc) - omega[k]).max() < 0.01
    hand = chain_position_Sc(*(matrix_from_quaternion(x) for x in qt), cal)
    assert np.linalg.norm(f.p_Sc - hand) < 1e-3


def _heading_biased_run(noise: EkfNoise, bias_rad: float) -> tuple[GlobalEkf, list[np.ndarray]]:
    """10 s of constant rotation; the forearm IMU's orientation output is ``Rz(bias) R`` (a
    BNO055 heading offset), every other reading exact; the camera sees the hand at 33 Hz."""
    rng = np.random.default_rng(12)
    cal = _random_calibration(rng)
    q0 = [quaternion_from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    omega = [rng.normal(0, 0.5, 3) for _ in range(3)]
    out_z = quaternion_from_rotvec(np.array([0.0, 0.0, bias_rad]))

    def truth(t_s: float) -> list[np.ndarray]:
        return [
            quaternion_multiply(q, quaternion_from_rotvec(w * t_s))
            for q, w in zip(q0, omega, strict=True)
        ]

    def output(qt: list[np.ndarray]) -> list[np.ndarray]:
        return [qt[0], qt[1], quaternion_multiply(out_z, qt[2])]

    f = GlobalEkf(cal, noise, _readings(output(truth(0.0)), omega))
    for i in range(1, 1001):
        qt = truth(i / 100)
        out = output(qt)
        imu = {loc: ImuReading(out[k], omega[k]) for k, loc in enumerate(LOCATIONS)}
        hand = chain_position_Sc(*(matrix_from_quaternion(x) for x in qt), cal)
        f.step(i * 10 * MS, imu=imu, camera=CameraReading(hand, 1.0) if i % 3 == 0 else None)
    return f, truth(10.0)


def test_heading_bias_of_one_imu_is_learnt_from_the_camera() -> None:
    """In 10 s the camera teaches the filter most of a 5° forearm heading offset (the rest is
    spread over the other IMUs' headings and the skeleton's error, which the camera cannot
    tell apart in so short a take); the paper's filter takes the output for the orientation."""
    bias = math.radians(5.0)
    f, qt = _heading_biased_run(EkfNoise(), bias)
    paper, _ = _heading_biased_run(PAPER_NOISE, bias)
    assert f.heading_bias("forearm") > math.radians(2.0)
    err = [float(quaternion_angle(f.q_G_S(loc), qt[k])) for k, loc in enumerate(LOCATIONS)]
    err_paper = [
        float(quaternion_angle(paper.q_G_S(loc), qt[k])) for k, loc in enumerate(LOCATIONS)
    ]
    assert err_paper[2] == pytest.approx(bias, abs=math.radians(0.1))
    assert err[2] < 0.6 * err_paper[2]
    assert sum(err) < sum(err_paper)
    assert paper.heading_bias("forearm") == 0.0 and paper.P[30:, 30:].max() == 0.0
    np.testing.assert_array_equal(f.heading_biases, [f.heading_bias(loc) for loc in LOCATIONS])


# -- the reference ----------------------------------------------------------------------------


def test_reference_ekf_agrees_to_1e9_on_a_random_sequence() -> None:
    rng = np.random.default_rng(11)
    cal = _random_calibration(rng)
    q = [quaternion_from_rotvec(rng.normal(0, 1, 3)) for _ in range(3)]
    init = _readings(q, [rng.normal(0, 1, 3) for _ in range(3)])
    noise = EkfNoise()
    fast, ref = GlobalEkf(cal, noise, init), ReferenceEkf(cal, noise, init)
    np.testing.assert_allclose(fast.P, ref.P, rtol=0, atol=1e-12)
    gated = 0
    for i in range(12):
        dt = float(rng.uniform(0.005, 0.04))
        fast.predict(dt)
        ref.predict(dt)
        for loc in LOCATIONS:
            qm = _perturb(fast.q_G_S(loc), rng, 0.01)
            g = fast.omega_S(loc) + fast.gyro_bias_S(loc) + rng.normal(0, 0.3, 3)
            a, b = fast.update_imu(loc, qm, g), ref.update_imu(loc, qm, g)
            np.testing.assert_allclose(a.residual, b.residual, atol=1e-9)
        if i % 3 == 0:
            z = fast.p_Sc + rng.normal(0, 0.01, 3) + (0.4 if i == 6 else 0.0)
            alpha = float(rng.uniform(0.2, 1.0))
            a, b = fast.update_camera(z, alpha), ref.update_camera(z, alpha)
            assert a.accepted == b.accepted
            assert a.nis == pytest.approx(b.nis, rel=1e-7)
            gated += not a.accepted
    assert gated == 1
    np.testing.assert_allclose(fast.p_Sc, ref.p_Sc, rtol=0, atol=1e-9)
    for loc in LOCATIONS:
        assert float(quaternion_angle(fast.q_G_S(loc), ref.q_G_S(loc))) < 1e-9
        np.testing.assert_allclose(fast.omega_S(loc), ref.omega_S(loc), rtol=0, atol=1e-9)
        np.testing.assert_allclose(fast.gyro_bias_S(loc), ref.gyro_bias_S(loc), rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.heading_biases, ref.heading_biases, rtol=0, atol=1e-9)
    assert np.abs(ref.heading_biases).max() > 1e-4  # the sequence moves them
    scale = np.sqrt(np.outer(np.diag(ref.P), np.diag(ref.P)))
    assert np.abs(fast.P - ref.P).max() < 1e-9 * max(1.0, float(scale.max()))
    assert np.abs((fast.P - ref.P) / scale).max() < 1e-6


# -- validation -----------------------------------------------------------------------------------


def test_bad_shapes_and_values_raise_shape_or_config_errors() -> None:
    rng = np.random.default_rng(12)
    cal = _random_calibration(rng)
    q = quaternion_from_rotvec([0.1, 0.2, 0.3])
    with pytest.raises(ShapeError, match="q_G_S"):
        ImuReading(np.zeros(3), np.zeros(3))
    with pytest.raises(ShapeError, match="gyro_S"):
        ImuReading(q, np.zeros(4))
    with pytest.raises(ValueError, match="non-zero"):
        ImuReading(np.zeros(4), np.zeros(3))
    with pytest.raises(ShapeError, match="finite"):
        ImuReading(q, [0.0, np.nan, 0.0])
    with pytest.raises(ShapeError, match="p_Sc"):
        CameraReading(np.zeros(2), 1.0)
    with pytest.raises(ValueError, match="alpha"):
        CameraReading(np.zeros(3), 1.5)
    with pytest.raises(ValueError, match="R_Bu_Su"):
        replace(cal, R_Bu_Su=2.0 * np.eye(3))
    with pytest.raises(ShapeError, match="R_G_Bt"):
        replace(cal, R_G_Bt=np.eye(4))
    with pytest.raises(TypeError, match="SegmentLengths"):
        replace(cal, segments=[0.1] * 6)
    with pytest.raises(ConfigError, match="chain_std_m"):
        EkfNoise(chain_std_m=-0.01)
    with pytest.raises(ConfigError, match="camera_std_m"):
        EkfNoise(camera_std_m=0.0)
    with pytest.raises(ConfigError, match="camera_alpha_min"):
        EkfNoise(camera_alpha_min=0.0)
    with pytest.raises(TypeError, match="t_ns"):
        ImuReadings(0.5, *(ImuReading(q, np.zeros(3)) for _ in range(3)))  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="initial"):
        GlobalEkf(cal, EkfNoise(), {"head": ImuReading(q, np.zeros(3))})  # type: ignore[arg-type]

    f = GlobalEkf(cal, EkfNoise(), _readings([q] * 3, [np.zeros(3)] * 3, t_ns=1000 * MS))
    with pytest.raises(ValueError, match="location"):
        f.update_imu("left_arm", q, np.zeros(3))
    with pytest.raises(ShapeError, match="q_G_S"):
        f.update_imu("head", np.eye(3), np.zeros(3))
    with pytest.raises(ShapeError, match=r"shape \(3,\)"):
        f.update_camera(np.zeros((1, 3)), 1.0)
    with pytest.raises(ValueError, match="alpha"):
        f.update_camera(np.zeros(3), -0.1)
    with pytest.raises(ShapeError, match="dt_s"):
        f.predict(-0.01)
    with pytest.raises(ValueError, match="time-ordered"):
        f.step(999 * MS)
    with pytest.raises(ValueError, match="location"):
        f.q_G_S("hand")
    with pytest.raises(ShapeError, match="shape"):
        chain_position_Sc(np.eye(3), np.eye(3), np.eye(4), cal)
    # Nothing above changed the filter.
    assert f.t_ns == 1000 * MS and f.last_innovation is None
    assert f.P.shape == (STATE_DIM, STATE_DIM)


# -- a simulated take (Fig. 14-15) ----------------------------------------------------------------


@dataclass(frozen=True)
class _Take:
    t_imu: np.ndarray  # (T,) ns
    imu: dict[str, tuple[np.ndarray, np.ndarray]]  # location -> (T,4) q_G_S, (T,3) gyro_S
    truth: np.ndarray  # (T, 3) wrist in Sc at the IMU times
    visible: np.ndarray  # (T,) the camera sees the hand (in view, not occluded)
    t_cam: np.ndarray  # (C,) ns
    cam_truth: np.ndarray  # (C, 3)
    cam_visible: np.ndarray  # (C,)
    occluder_Sc: np.ndarray  # (C, 3) centre of the occluding object in Sc
    occluder_seen: np.ndarray  # (C,) the depth pipeline takes the occluder for the hand
    npose: np.ndarray  # (T,) N-pose phase
    after_npose: np.ndarray  # (T,) from the first free motion on
    truth_segments: SegmentLengths
    manual_segments: SegmentLengths
    R_Sh_Sc: np.ndarray
    R_G_Bt_measured: np.ndarray


@pytest.fixture(scope="module")
def protocol_take() -> _Take:
    from handctl.config.rig import SimConfig
    from handctl.sim.motion import Phase, in_view
    from handctl.sim.world import SimWorld, sample_times_ns

    world = SimWorld(SimConfig(subject="eval-0001", scenario="protocol", seed=0), 24.0)
    imu = {}
    for loc in LOCATIONS:
        stream = world.imu_stream(loc, 100.0, loc)
        ticks = []
        while (block := stream.next_block()) is not None:
            ticks += block
        t_imu = np.array([t.t_ns for t in ticks], dtype=np.int64)
        imu[loc] = (
            np.array([t.items["imu"].q_G_S for t in ticks]),
            np.array([t.items["imu"].gyro_S for t in ticks]),
        )
    st = world.motion.at(t_imu / 1e9)
    truth = st.to_camera(st.p_G_wrist)
    t_cam = sample_times_ns(24.0, 30.0)
    sc = world.motion.at(t_cam / 1e9)
    cam_truth = sc.to_camera(sc.p_G_wrist)
    s = world.subject
    return _Take(
        t_imu=t_imu,
        imu=imu,
        truth=truth,
        visible=in_view(truth, world.intrinsics) & (st.phase != Phase.OCCLUSION),
        t_cam=t_cam,
        cam_truth=cam_truth,
        cam_visible=in_view(cam_truth, world.intrinsics) & (sc.phase != Phase.OCCLUSION),
        occluder_Sc=sc.to_camera(sc.occluder.centre_G),
        occluder_seen=sc.occluder.active & (sc.phase == Phase.OCCLUSION),
        npose=st.phase == Phase.NPOSE,
        after_npose=st.phase >= Phase.FREE,
        truth_segments=s.segments,
        manual_segments=s.manual_measurements,
        R_Sh_Sc=s.R_Sh_Sc,
        R_G_Bt_measured=s.R_G_Bt_measured,
    )


def _npose_mounting(take: _Take, loc: str) -> np.ndarray:
    """Eq. 9 from the N-pose readings alone: R_B_S = R_G_Bt^T mean(R_G_S)."""
    hold = take.npose & (take.t_imu > 1e9)
    M = matrix_from_quaternion(take.imu[loc][0][hold]).sum(axis=0)
    U, _, Vt = np.linalg.svd(M)
    R_G_S = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return take.R_G_Bt_measured.T @ R_G_S


def _calibration(take: _Take, segments: SegmentLengths) -> BodyCalibration:
    """What a user has after calibration: N-pose mountings (a few degrees off: the subject's
    N-pose is not perfect), the rig's camera-to-IMU rotation, the offline trunk measurement."""
    return BodyCalibration(
        segments,
        _npose_mounting(take, "head"),
        _npose_mounting(take, "upper_arm"),
        _npose_mounting(take, "forearm"),
        take.R_Sh_Sc,
        take.R_G_Bt_measured,
    )


@dataclass(frozen=True)
class _Run:
    fused: np.ndarray  # (T, 3) after each IMU step
    imu_only: np.ndarray  # (T, 3)
    camera_only: np.ndarray  # (T, 3) last genuine camera position (NaN before the first)
    reacquire: list[tuple[float, float]]  # (time s, |correction| m) after >= 0.5 s without
    outliers_accepted: int
    wall_s: float


def _replay(take: _Take, cal: BodyCalibration, seed: int = 1) -> _Run:
    import time

    rng = np.random.default_rng(seed)
    # Truth + noise of 1 cm RMS in 3-D for the camera's wrist position.
    cam_z = take.cam_truth + rng.normal(0.0, 0.01 / math.sqrt(3), take.cam_truth.shape)
    events = [(int(t), 0, i) for i, t in enumerate(take.t_imu) if i > 0]
    events += [
        (int(t), 1, j)
        for j, t in enumerate(take.t_cam)
        if take.cam_visible[j] or take.occluder_seen[j]
    ]
    events.sort()
    first = ImuReadings(
        int(take.t_imu[0]),
        *(ImuReading(take.imu[loc][0][0], take.imu[loc][1][0]) for loc in LOCATIONS),
    )
    f = GlobalEkf(cal, EkfNoise(), first)
    fused = np.empty_like(take.truth)
    fused[0] = f.p_Sc
    reacquire, accepted_outliers, last_ok = [], 0, None
    t0 = time.perf_counter()
    for t, kind, i in events:
        if kind == 0:
            readings = {
                loc: ImuReading(take.imu[loc][0][i], take.imu[loc][1][i]) for loc in LOCATIONS
            }
            fused[i] = f.step(t, imu=readings).p_Sc
            continue
        genuine = bool(take.cam_visible[i])
        f.step(t)
        before = f.p_Sc
        est = f.step(t, camera=CameraReading(cam_z[i] if genuine else take.occluder_Sc[i], 1.0))
        if est.camera_accepted:
            accepted_outliers += not genuine
            if last_ok is not None and t - last_ok > 500 * MS:
                reacquire.append((t / 1e9, float(np.linalg.norm(est.p_Sc - before))))
            last_ok = t
    wall = time.perf_counter() - t0
    R = [matrix_from_quaternion(take.imu[loc][0]) for loc in LOCATIONS]
    cam_t, cam_p = take.t_cam[take.cam_visible], cam_z[take.cam_visible]
    k = np.searchsorted(cam_t, take.t_imu, side="right") - 1
    camera_only = np.where((k >= 0)[:, None], cam_p[np.maximum(k, 0)], np.nan)
    return _Run(fused, chain_position_Sc(*R, cal), camera_only, reacquire, accepted_outliers, wall)


def _mean_error(take: _Take, est: np.ndarray, mask: np.ndarray) -> float:
    return float(np.nanmean(np.linalg.norm(est - take.truth, axis=1)[mask]))


def _report(take: _Take, run: _Run) -> dict[str, dict[str, float]]:
    vis, out = take.visible, ~take.visible & take.after_npose
    return {
        name: {"in_view": _mean_error(take, est, vis), "out_of_view": _mean_error(take, est, out)}
        for name, est in (("fused", run.fused), ("imu", run.imu_only), ("camera", run.camera_only))
    }


def test_simulated_take_fused_beats_imu_only_and_reacquires_smoothly(
    protocol_take: _Take,
) -> None:
    """Fig. 14-15 on a 24 s protocol take of a held-out subject, auto-calibration stand-in
    (segments 1 cm off, N-pose mountings): IMUs at 100 Hz, camera at 30 Hz in view, occluder
    mistaken for the hand during the occlusion phase."""
    take = protocol_take
    rng = np.random.default_rng(2)
    auto = SegmentLengths.from_array(take.truth_segments.as_array() + rng.normal(0, 0.01, 6))
    run = _replay(take, _calibration(take, auto))
    err = _report(take, run)
    assert run.outliers_accepted == 0
    assert err["fused"]["in_view"] < 0.5 * err["imu"]["in_view"]
    assert err["fused"]["in_view"] < 0.01
    assert err["fused"]["out_of_view"] < 0.7 * err["imu"]["out_of_view"]
    # The end of the occlusion (the hand has stayed in front of the chest): a small correction.
    assert run.reacquire and run.reacquire[0][1] < 0.02


@pytest.mark.slow
def test_simulated_take_with_tape_measured_segments(protocol_take: _Take) -> None:
    take = protocol_take
    run = _replay(take, _calibration(take, take.manual_segments))
    err = _report(take, run)
    assert run.outliers_accepted == 0
    assert err["fused"]["in_view"] < 0.3 * err["imu"]["in_view"]
    assert err["fused"]["out_of_view"] <= err["imu"]["out_of_view"]
