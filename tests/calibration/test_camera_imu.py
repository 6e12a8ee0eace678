"""Camera-to-head-IMU rotation: hand-eye solver on synthetic views, a recorded apriltag take."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from handctl.calibration.apriltag import BoardView
from handctl.calibration.camera_imu import (
    CameraImuCalibration,
    calibrate_camera_imu,
    collect_board_views,
)
from handctl.errors import CalibrationError
from handctl.geometry import (
    matrix_from_quaternion,
    quaternion_from_rotvec,
    rotation_angle,
    rotation_x,
    rotation_z,
)
from handctl.session.strip import strip_truth
from handctl.sim.subject import Subject

from helpers.calib_takes import CALIB_SUBJECT, record_apriltag


def _exp(v: np.ndarray) -> np.ndarray:
    return matrix_from_quaternion(quaternion_from_rotvec(np.asarray(v, dtype=np.float64)))


def _synthetic_views(
    rng: np.random.Generator,
    X: np.ndarray,
    n: int,
    head_tilt_deg: float,
    heading_deg: tuple[float, float],
    noise_deg: float,
    drift_deg_per_s: float = 0.0,
) -> list[BoardView]:
    """Views 2 s apart of a board held in front of a head camera; the IMUs carry heading
    offsets, the board IMU's drifting by ``drift_deg_per_s``."""
    psi_h, psi_p = (math.radians(a) for a in heading_deg)
    views = []
    for i in range(n):
        tilt = np.radians(head_tilt_deg) * rng.uniform(-1.0, 1.0, 3)
        R_G_Sc = rotation_z(1.0) @ rotation_x(-2.2) @ _exp(tilt)
        R_Sc_Sp = _exp(np.radians(35.0) * rng.uniform(-1.0, 1.0, 3))
        R_G_Sh = R_G_Sc @ X.T
        R_G_Sp = R_G_Sc @ R_Sc_Sp
        noise = np.radians(noise_deg)
        meas_h = rotation_z(psi_h) @ R_G_Sh @ _exp(noise * rng.normal(size=3))
        drift = math.radians(drift_deg_per_s * 2.0 * i)
        meas_p = rotation_z(psi_p + drift) @ R_G_Sp @ _exp(noise * rng.normal(size=3))
        centres = rng.normal(size=(4, 3))
        views.append(
            BoardView(
                R_Sc_Sp=R_Sc_Sp,
                t_Sc_Sp=np.array([0.0, 0.0, 0.4]),
                rms_px=0.1,
                n_tags=20,
                ids=np.arange(4),
                centres_Sp=centres - centres.mean(axis=0),
                centres_Sc=(centres - centres.mean(axis=0)) @ R_Sc_Sp.T,
                t_ns=int(2e9 * i),
                R_G_Sh=meas_h,
                R_G_Sp=meas_p,
            )
        )
    return views


def test_hand_eye_recovers_x_and_the_relative_heading() -> None:
    rng = np.random.default_rng(11)
    X = _exp(rng.normal(size=3))
    views = _synthetic_views(
        rng, X, 25, head_tilt_deg=15.0, heading_deg=(1.5, -1.5), noise_deg=0.05
    )
    eq15 = calibrate_camera_imu(views, method="eq15")
    hand_eye = calibrate_camera_imu(views)
    free = calibrate_camera_imu(views, heading_prior_deg=None)
    # Eq. 15 taken literally inherits the 3° relative heading; the hand-eye solution does not.
    assert 2.5 < math.degrees(rotation_angle(eq15.R_Sh_Sc, X)) < 3.5
    for cal in (hand_eye, free):
        assert math.degrees(rotation_angle(cal.R_Sh_Sc, X)) < 0.1
        assert abs(cal.relative_heading_deg - 3.0) < 0.1
        assert cal.std_deg < 0.1 and cal.views_used == 25
        assert np.all(cal.residual_deg < 0.5)
    back = CameraImuCalibration.from_dict(hand_eye.to_dict())
    assert np.allclose(back.R_Sh_Sc, hand_eye.R_Sh_Sc, atol=1e-12) and back.method == "hand-eye"


def test_a_drifting_relative_heading_is_followed_by_its_knots() -> None:
    """A BNO055's heading drifts while it turns (the board's: 0.15 °/s here, 7° over the 48 s
    take, on top of 4° of offsets): a constant relative heading leaves X degrees off; the
    piecewise-linear heading (a knot every 4 s) follows the drift."""
    rng = np.random.default_rng(14)
    X = _exp(rng.normal(size=3))
    views = _synthetic_views(
        rng,
        X,
        25,
        head_tilt_deg=15.0,
        heading_deg=(-2.0, 2.0),
        noise_deg=0.05,
        drift_deg_per_s=0.15,
    )
    constant = calibrate_camera_imu(views, heading_knot_s=None)
    knots = calibrate_camera_imu(views)
    assert math.degrees(rotation_angle(constant.R_Sh_Sc, X)) > 0.5
    assert np.median(constant.residual_deg) > 1.0
    assert math.degrees(rotation_angle(knots.R_Sh_Sc, X)) < 0.3
    assert np.median(knots.residual_deg) < 0.2
    # The mean relative heading over the views (head minus board): -4° less half the drift.
    assert abs(knots.relative_heading_deg + (4.0 + 0.15 * 24)) < 0.3


def test_hand_eye_without_head_tilt_falls_back_to_the_prior() -> None:
    # A head that never tilts cannot tell X's turn about the vertical from the relative
    # heading: the prior then holds the heading near 0 (the Eq. 15 answer) and the stated
    # uncertainty says so. (The knots between views follow the views' own noise, 0.05°, so the
    # mean heading over the views lies within a few tenths of a degree of the first knot's 0.)
    rng = np.random.default_rng(12)
    X = _exp(rng.normal(size=3))
    views = _synthetic_views(rng, X, 25, head_tilt_deg=0.0, heading_deg=(0.4, 0.0), noise_deg=0.05)
    eq15 = calibrate_camera_imu(views, method="eq15")
    cal = calibrate_camera_imu(views)
    assert abs(cal.relative_heading_deg) < 0.3
    assert math.degrees(rotation_angle(cal.R_Sh_Sc, eq15.R_Sh_Sc)) < 0.3
    assert cal.std_deg > 1.0


def test_too_few_views_say_how_many() -> None:
    rng = np.random.default_rng(13)
    views = _synthetic_views(rng, np.eye(3), 7, 5.0, (0.0, 0.0), 0.1)
    with pytest.raises(CalibrationError, match="needs 20 still board views, found 7"):
        calibrate_camera_imu(views)
    with pytest.raises(CalibrationError, match="unknown camera-IMU method"):
        calibrate_camera_imu(views, min_views=3, method="magic")  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def apriltag_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_apriltag(tmp_path_factory.mktemp("camimu") / "apriltag.mcap", duration_s=8.0)


def test_camera_imu_on_a_recorded_apriltag_take(apriltag_take: Path, tmp_path: Path) -> None:
    views = collect_board_views(apriltag_take, frames_per_view=3)
    # About one still view every 2 s.
    assert 3 <= len(views) <= 6
    for v in views:
        assert v.n_tags >= 10 and v.rms_px < 0.5 and v.extra["board_gyro_deg_s"] < 3.0
    truth = Subject.from_name(CALIB_SUBJECT).R_Sh_Sc
    eq15 = calibrate_camera_imu(views, min_views=3, method="eq15")
    hand_eye = calibrate_camera_imu(views, min_views=3)
    # Both are within the two IMUs' heading offsets (σ 1° each) of the truth.
    for cal in (eq15, hand_eye):
        assert math.degrees(rotation_angle(cal.R_Sh_Sc, truth)) < 4.0
        assert np.median(cal.residual_deg) < 0.5

    clean = strip_truth(apriltag_take, tmp_path / "clean.mcap")
    again = collect_board_views(clean, frames_per_view=3)
    assert len(again) == len(views)
    for a, b in zip(again, views, strict=True):
        assert np.array_equal(a.R_Sc_Sp, b.R_Sc_Sp) and np.array_equal(a.R_G_Sh, b.R_G_Sh)
    assert np.array_equal(calibrate_camera_imu(again, min_views=3).R_Sh_Sc, hand_eye.R_Sh_Sc)
