"""The segment step: the segment filter (paper Sec. 5.3), then the joint refinement of lengths,
mountings and headings (:mod:`handctl.calibration.mount_refine`), over one or more takes.

The filter builds its measurement matrices from the N-pose mountings and gates each wrist
measurement against its prediction (χ² test). A user who stood far enough from the ideal N-pose
(7° to 8° on both arm segments is enough) tilts every predicted wrist by several centimetres,
and the gate then rejects every measurement, though the refinement, which is what removes the
N-pose deviation, would have corrected it. So when the filter accepts nothing, the refinement is
run first, from the prior's lengths, and the filter again on measurements built with the refined
mountings. The final refinement always starts from the filter's lengths and the N-pose
mountings, as for every other user.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from handctl.calibration.heading_knots import HEADING_KNOT_S
from handctl.calibration.mount_refine import MountRefinement, refine_mounts
from handctl.calibration.segments import (
    SegmentCalibration,
    SegmentMeasurements,
    SegmentPrior,
    calibrate_segments,
    segment_measurements,
)
from handctl.calibration.streams import ImuTrack
from handctl.errors import CalibrationError

__all__ = ["SegmentTake", "SegmentsRefined", "calibrate_segments_refined"]


@dataclass(frozen=True)
class SegmentTake:
    """One take's inputs to the segment step.

    Attributes
    ----------
    track : DepthTrack
        Depth-to-pose estimates of the take's camera frames.
    imus : mapping of str to ImuTrack
        ``head``, ``upper_arm``, ``forearm``.
    R_G_Bt : ndarray, shape (3, 3)
        Trunk to global (the rig's trunk record).
    """

    track: Any
    imus: Mapping[str, ImuTrack]
    R_G_Bt: np.ndarray


@dataclass(frozen=True)
class SegmentsRefined:
    """Result of :func:`calibrate_segments_refined`.

    Attributes
    ----------
    filter : SegmentCalibration
        The segment filter's result (on the measurements of :attr:`measurements`).
    refinement : MountRefinement
        Lengths, mountings and headings refined from the filter's lengths.
    measurements : list of SegmentMeasurements
        Per take, the measurements the filter ran on.
    refined_first : bool
        True when the filter rejected every measurement built with the N-pose mountings and
        ran on measurements built with mountings refined from the prior.
    """

    filter: SegmentCalibration
    refinement: MountRefinement
    measurements: list[SegmentMeasurements]
    refined_first: bool


def _concat(parts: list[SegmentMeasurements]) -> SegmentMeasurements:
    if len(parts) == 1:
        return parts[0]
    return SegmentMeasurements(
        np.concatenate([m.t_ns for m in parts]),
        np.concatenate([m.z_Sc for m in parts]),
        np.concatenate([m.H for m in parts]),
        np.concatenate([m.alpha_wrist for m in parts]),
        parts[0].lag_s,
        {k: sum(m.counts.get(k, 0) for m in parts) for k in parts[0].counts},
        None if any(m.x_H_Sc is None for m in parts) else np.concatenate([m.x_H_Sc for m in parts]),
    )


def calibrate_segments_refined(
    takes: Sequence[SegmentTake],
    mounts: Mapping[str, ArrayLike],
    R_Sh_Sc: ArrayLike,
    prior: SegmentPrior,
    *,
    max_updates: int = 1000,
    lag_s: float | None = None,
    heading_knot_s: float | None = HEADING_KNOT_S,
) -> SegmentsRefined:
    """Segment lengths by the filter, refined with the mountings (module docstring).

    Parameters
    ----------
    takes : sequence of SegmentTake
        At least one; the refinement uses the take with the most wrist measurements.
    mounts : mapping of str to array_like, shape (3, 3)
        N-pose mountings ``R_B_S``.
    R_Sh_Sc : array_like, shape (3, 3)
        Camera to head IMU.
    prior : SegmentPrior
        The lengths' prior.
    max_updates : int
        The filter's update budget.
    lag_s : float or None, s
        Camera latency; ``None`` estimates it per take.
    heading_knot_s : float or None, s
        Spacing of the refinement's heading knots (None: one heading per IMU), see
        :func:`~handctl.calibration.mount_refine.refine_mounts`.

    Returns
    -------
    SegmentsRefined

    Raises
    ------
    CalibrationError
        No take, no wrist measurement, or a filter that rejects every measurement even with
        the refined mountings.
    """
    if not takes:
        raise CalibrationError("the segment step needs at least one take")
    parts = [
        segment_measurements(t.track, t.imus, mounts, R_Sh_Sc, t.R_G_Bt, lag_s=lag_s) for t in takes
    ]
    meas = _concat(parts)
    best = max(range(len(takes)), key=lambda i: len(parts[i]))
    refined_first = False
    try:
        result = calibrate_segments(meas, prior, max_updates=max_updates)
    except CalibrationError as exc:
        if len(meas) == 0:
            raise
        try:
            start = refine_mounts(
                parts[best],
                takes[best].imus,
                mounts,
                R_Sh_Sc,
                takes[best].R_G_Bt,
                prior.mean,
                prior,
                heading_knot_s=heading_knot_s,
            )
            parts = [
                segment_measurements(
                    t.track, t.imus, start.mounts, R_Sh_Sc, t.R_G_Bt, lag_s=m.lag_s
                )
                for t, m in zip(takes, parts, strict=True)
            ]
            result = calibrate_segments(_concat(parts), prior, max_updates=max_updates)
        except CalibrationError as again:
            raise CalibrationError(
                f"{exc}; with the mountings refined from the prior: {again}"
            ) from None
        refined_first = True
    # The refinement reads the measurements' times and wrist positions only (it builds its
    # own chain), so those of the refined mountings serve as well.
    refinement = refine_mounts(
        parts[best],
        takes[best].imus,
        mounts,
        R_Sh_Sc,
        takes[best].R_G_Bt,
        result.lengths,
        prior,
        heading_knot_s=heading_knot_s,
    )
    return SegmentsRefined(result, refinement, parts, refined_first)
