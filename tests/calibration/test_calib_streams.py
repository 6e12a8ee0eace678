"""Reading IMU tracks, the trunk and the tape measurements from a session (synthetic takes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.calibration.streams import (
    load_imu_tracks,
    manual_segments,
    trunk_rotation,
)
from handctl.errors import CalibrationError
from handctl.geometry.quaternions import (
    matrix_from_quaternion,
    quaternion_from_rotvec,
    quaternion_multiply,
)
from handctl.session import topics
from handctl.session.samples import ImuSample
from handctl.session.writer import SessionWriter

NS = 1_000_000_000
OMEGA = np.array([0.3, -0.2, 0.5])  # rad/s, constant
Q0 = quaternion_from_rotvec([0.4, 0.1, -0.7])


def _q_at(t_s: np.ndarray) -> np.ndarray:
    return quaternion_multiply(Q0, quaternion_from_rotvec(np.outer(t_s, OMEGA)))


def _write(path: Path, *, locations=("head", "upper_arm", "forearm"), trunk=True, flip=True):
    t = np.arange(200) / 100.0
    q = _q_at(t)
    if flip:
        q[::3] *= -1.0  # the same rotations with alternating signs, as devices may send them
    with SessionWriter(path) as w:
        if trunk:
            w.add_json_metadata("trunk", {"q_G_Bt": [1.0, 0.0, 0.0, 0.0]})
        w.add_json_metadata(
            "manual_measurements",
            {"segments_m": {"l1": 0.1, "l2": 0.12, "l3": 0.1, "l4": 0.2, "l5": 0.3, "l6": 0.25}},
        )
        for i, ti in enumerate(t):
            for loc in locations:
                sample = ImuSample(i, loc, q[i], OMEGA, [0.0, 0.0, 9.81])
                w.write(topics.IMU_TOPICS[loc], sample, NS + round(ti * NS))
    return path


def test_tracks_interpolate_between_readings(tmp_path: Path) -> None:
    tracks = load_imu_tracks(_write(tmp_path / "a.mcap"))
    assert set(tracks) == {"head", "upper_arm", "forearm"}
    head = tracks["head"]
    assert len(head) == 200
    # Signs made continuous: neighbours on one hemisphere.
    assert np.all(np.einsum("ij,ij->i", head.q_G_S[1:], head.q_G_S[:-1]) > 0)
    t_query = NS + np.array([5_000_000, 123_400_000, 1_987_000_000])
    R = head.rotation_at(t_query)
    expected = matrix_from_quaternion(_q_at((t_query - NS) / NS))
    np.testing.assert_allclose(R, expected, atol=1e-9)
    np.testing.assert_allclose(head.gyro_at(t_query), np.tile(OMEGA, (3, 1)))
    # Clamped outside the take.
    np.testing.assert_allclose(head.rotation_at([0])[0], matrix_from_quaternion(_q_at([0.0]))[0])


def test_missing_imu_names_the_topic(tmp_path: Path) -> None:
    path = _write(tmp_path / "b.mcap", locations=("head", "upper_arm"))
    with pytest.raises(CalibrationError, match="/imu/forearm"):
        load_imu_tracks(path)
    with pytest.raises(CalibrationError, match="unknown IMU"):
        load_imu_tracks(path, ["elbow"])


def test_trunk_and_manual_measurements(tmp_path: Path) -> None:
    path = _write(tmp_path / "c.mcap")
    np.testing.assert_allclose(trunk_rotation(path), np.eye(3))
    assert manual_segments(path).l5 == pytest.approx(0.3)
    bare = _write(tmp_path / "d.mcap", trunk=False)
    with pytest.raises(CalibrationError, match="no trunk orientation"):
        trunk_rotation(bare)
