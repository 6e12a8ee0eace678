"""The segment step: filter, then refinement; a refined start when the N-pose mountings are too
far off for the filter's gate."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.calibration.mount_refine import refine_mounts
from handctl.calibration.segments import (
    calibrate_segments,
    population_prior,
    segment_measurements,
)
from handctl.calibration.segments_refined import SegmentTake, calibrate_segments_refined
from handctl.errors import CalibrationError
from handctl.geometry.quaternions import matrix_from_quaternion, quaternion_from_rotvec
from handctl.geometry.rotations import rotation_x

from helpers.segment_takes import TRUE_LENGTHS, synthetic_take


def _tilted(mounts: dict, deg: float) -> dict:
    """The mountings with both arm segments tilted by ``deg`` (a large N-pose deviation: the
    user's arms hung forward and out). The simulator's train-0503 (7° and 8°) is gated out
    whole; this take's wider arm motion takes 15°."""
    out = dict(mounts)
    for loc, axis in (("upper_arm", [1.0, 0.0, 0.3]), ("forearm", [0.8, 0.0, -0.5])):
        v = np.radians(deg) * np.asarray(axis) / np.linalg.norm(axis)
        out[loc] = matrix_from_quaternion(quaternion_from_rotvec(v)) @ mounts[loc]
    return out


def test_a_large_npose_deviation_no_longer_stops_the_segment_step() -> None:
    s = synthetic_take(3, duration_s=30.0, lengths=TRUE_LENGTHS)
    prior = population_prior(1.75)
    mounts = _tilted(s.mounts, 15.0)
    take = SegmentTake(s.track, s.imus, s.R_G_Bt)
    # The filter alone, with these mountings, rejects every measurement.
    m = segment_measurements(s.track, s.imus, mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    with pytest.raises(CalibrationError, match="rejected by the filter's gate"):
        calibrate_segments(m, prior)
    step = calibrate_segments_refined([take], mounts, s.R_Sh_Sc, prior, lag_s=s.lag_s)
    assert step.refined_first
    assert step.filter.n_updates > 100 and step.filter.n_gated < 0.2 * step.filter.n_measurements
    truth = TRUE_LENGTHS.as_array()
    assert np.abs(step.refinement.lengths.as_array() - truth).max() < 0.006
    assert np.abs(step.filter.lengths.as_array() - truth).max() < 0.02
    assert step.refinement.rms_after_m < 0.007


def test_mountings_the_filter_accepts_take_the_usual_path() -> None:
    s = synthetic_take(4, duration_s=30.0, lengths=TRUE_LENGTHS)
    prior = population_prior(1.75)
    mounts = _tilted(s.mounts, 1.0)
    takes = [SegmentTake(s.track, s.imus, s.R_G_Bt)] * 2
    step = calibrate_segments_refined(takes, mounts, s.R_Sh_Sc, prior, lag_s=s.lag_s)
    assert not step.refined_first
    # The same as the filter on both takes' measurements, then the refinement from its lengths.
    m = segment_measurements(s.track, s.imus, mounts, s.R_Sh_Sc, s.R_G_Bt, lag_s=s.lag_s)
    assert step.filter.n_measurements == min(2 * len(m), step.filter.n_measurements)
    kf = calibrate_segments(m, prior)
    ref = refine_mounts(m, s.imus, mounts, s.R_Sh_Sc, s.R_G_Bt, step.filter.lengths, prior)
    np.testing.assert_allclose(step.refinement.lengths.as_array(), ref.lengths.as_array())
    assert kf.n_updates > 0 and len(step.measurements) == 2


def test_a_chain_nothing_explains_still_fails_clearly() -> None:
    s = synthetic_take(5, duration_s=20.0, lengths=TRUE_LENGTHS)
    take = SegmentTake(s.track, s.imus, s.R_G_Bt)
    wrong_camera = rotation_x(np.radians(60.0)) @ s.R_Sh_Sc
    with pytest.raises(CalibrationError, match="with the mountings refined from the prior: "):
        calibrate_segments_refined(
            [take], s.mounts, wrong_camera, population_prior(1.75), lag_s=s.lag_s
        )
    with pytest.raises(CalibrationError, match="at least one take"):
        calibrate_segments_refined([], s.mounts, s.R_Sh_Sc, population_prior(1.75))
