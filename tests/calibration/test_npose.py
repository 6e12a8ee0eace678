"""N-pose mounting calibration (Eq. 9): still windows, rotation averaging, Eq. 9, a real take."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from handctl.calibration.npose import (
    NposeCalibration,
    calibrate_npose,
    find_still_window,
    mean_rotation,
)
from handctl.calibration.streams import ImuTrack, load_imu_tracks, trunk_rotation
from handctl.errors import CalibrationError, ShapeError
from handctl.geometry import (
    matrix_from_quaternion,
    quaternion_from_matrix,
    quaternion_from_rotvec,
    quaternion_multiply,
    rotation_angle,
)
from handctl.session.strip import strip_truth
from handctl.sim.subject import Subject

from helpers.calib_takes import CALIB_SUBJECT, record_protocol

RATE_HZ = 100.0


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return matrix_from_quaternion(q / np.linalg.norm(q))


def _track(location: str, q: np.ndarray, gyro: np.ndarray) -> ImuTrack:
    n = q.shape[0]
    t = np.round(np.arange(n) * 1e9 / RATE_HZ).astype(np.int64) + 10**12
    return ImuTrack(location, f"/imu/{location}", t, t, q, gyro, np.zeros((n, 3)))


def _gyro(rng: np.random.Generator, n: int, moving: list[tuple[float, float]]) -> np.ndarray:
    """BNO055-like gyro at rest (bias + noise) with fast turns in the given windows (s)."""
    g = np.radians(0.8) * rng.normal(size=3) + np.radians(0.1) * rng.normal(size=(n, 3))
    t = np.arange(n) / RATE_HZ
    for a, b in moving:
        inside = (t >= a) & (t < b)
        g[inside] += np.radians(60.0) * np.sin(np.pi * (t[inside] - a) / (b - a))[:, None]
    return g


def test_still_window_between_movements() -> None:
    rng = np.random.default_rng(0)
    n = int(12 * RATE_HZ)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    tracks = {
        "head": _track("head", q, _gyro(rng, n, [(0.0, 1.0), (9.0, 10.0)])),
        "forearm": _track("forearm", q, _gyro(rng, n, [(0.0, 2.0), (10.0, 11.0)])),
    }
    w = find_still_window(tracks, margin_s=0.25)
    t0 = tracks["head"].t_ns[0]
    # Still for both from 2 s to 9 s, less the smoothing and the margins.
    assert 2.0 < (w.start_ns - t0) / 1e9 < 2.5
    assert 8.5 < (w.end_ns - t0) / 1e9 < 9.0
    assert w.duration_s > 6.0 and w.gyro_rms_rad_s < math.radians(3.0)


def test_always_moving_or_too_short_is_an_error() -> None:
    rng = np.random.default_rng(1)
    n = int(6 * RATE_HZ)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    moving = {"head": _track("head", q, _gyro(rng, n, [(0.0, 6.0)]))}
    with pytest.raises(CalibrationError, match="no still window"):
        find_still_window(moving)
    short = {"head": _track("head", q, _gyro(rng, n, [(0.0, 2.5), (3.8, 6.0)]))}
    with pytest.raises(CalibrationError, match=r"longest still stretch lasts 0\.\d+ s"):
        find_still_window(short, min_duration_s=2.0)


def test_mean_rotation_recovers_the_centre_of_seeded_noise() -> None:
    rng = np.random.default_rng(2)
    R = _random_rotation(rng)
    q0 = quaternion_from_matrix(R)
    noise = quaternion_from_rotvec(np.radians(2.0) * rng.normal(size=(4000, 3)))
    q = quaternion_multiply(q0[None], noise)
    q[::2] *= -1.0  # the sign of a quaternion must not matter
    mean = mean_rotation(q)
    assert math.degrees(rotation_angle(mean.R, R)) < 0.15  # 2° / sqrt(4000) ~ 0.03° per axis
    assert np.allclose(np.degrees(mean.spread_rad), 2.0, atol=0.15)
    with pytest.raises(ShapeError):
        mean_rotation(np.zeros((0, 4)))


def test_eq9_on_an_exact_npose_gives_the_mounting() -> None:
    rng = np.random.default_rng(3)
    R_G_Bt = _random_rotation(rng)
    n = int(5 * RATE_HZ)
    truth, tracks = {}, {}
    for loc in ("head", "upper_arm", "forearm"):
        truth[loc] = _random_rotation(rng)
        q = np.tile(quaternion_from_matrix(R_G_Bt @ truth[loc]), (n, 1))
        tracks[loc] = _track(loc, q, np.zeros((n, 3)))
    cal = calibrate_npose(tracks, R_G_Bt)
    for loc, R in truth.items():
        assert np.abs(cal.R_B_S[loc] - R).max() < 1e-9
    assert np.abs(cal.R_Bu_Su - truth["upper_arm"]).max() < 1e-9
    back = NposeCalibration.from_dict(cal.to_dict())
    for loc, R in truth.items():
        assert np.abs(back.R_B_S[loc] - R).max() < 1e-9
        assert back.std_deg[loc] == cal.std_deg[loc]
    assert back.window == cal.window
    assert cal.to_dict()["imus"]["head"]["frames"] == "q_Bh_Sh"


@pytest.fixture(scope="module")
def protocol_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_protocol(tmp_path_factory.mktemp("npose") / "protocol.mcap", duration_s=14.0)


def test_npose_on_a_recorded_protocol_take(protocol_take: Path, tmp_path: Path) -> None:
    tracks = load_imu_tracks(protocol_take)
    cal = calibrate_npose(tracks, trunk_rotation(protocol_take))
    subject = Subject.from_name(CALIB_SUBJECT)
    # The protocol holds the N-pose for the first 6 s (less 1 s fading out of it).
    assert 4.0 < cal.window.duration_s < 5.5
    truth = {"head": subject.R_Bh_Sh, "upper_arm": subject.R_Bu_Su, "forearm": subject.R_Bf_Sf}
    for loc in ("head", "upper_arm"):
        err = math.degrees(rotation_angle(cal.R_B_S[loc], truth[loc]))
        # Eq. 9 sees the held pose as ideal: the error is about the subject's deviation ...
        dev = math.degrees(np.linalg.norm(subject.npose_deviation[loc]))
        assert abs(err - dev) < 2.5
        # ... and removing it leaves the trunk and heading errors (about 1° each).
        R_dev = matrix_from_quaternion(quaternion_from_rotvec(subject.npose_deviation[loc]))
        assert math.degrees(rotation_angle(R_dev.T @ cal.R_B_S[loc], truth[loc])) < 3.0
    assert math.degrees(rotation_angle(cal.R_Bf_Sf, truth["forearm"])) < 10.0
    for loc in truth:
        assert 3.0 < cal.std_deg[loc] < 5.0  # dominated by the unseen N-pose deviation

    # The no-leak rule: the same result without any truth in the file.
    clean = strip_truth(protocol_take, tmp_path / "clean.mcap")
    again = calibrate_npose(load_imu_tracks(clean), trunk_rotation(clean))
    for loc in truth:
        assert np.array_equal(again.R_B_S[loc], cal.R_B_S[loc])
