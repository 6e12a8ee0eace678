"""Joint refinement of lengths, arm mountings and IMU headings (beyond the paper)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handctl.calibration.mount_refine import refine_mounts
from handctl.calibration.segments import (
    calibrate_segments,
    population_prior,
    segment_measurements,
)
from handctl.calibration.streams import ImuTrack
from handctl.errors import CalibrationError
from handctl.geometry.quaternions import matrix_from_quaternion, quaternion_from_matrix
from handctl.geometry.rotations import rotation_angle, rotation_z

from segment_takes import small_rotation, synthetic_take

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
        assert ref.observed[loc][1] < 0.1 and ref.observed[loc][0] > 0.5
    assert float(rotation_angle(ref.mounts["head"], s.mounts["head"])) < np.radians(3.0)
    json.dumps(ref.to_dict())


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
