"""Piecewise-linear heading offsets over a take: knot times, interpolation weights, their prior.

A BNO055's fused heading is not constant over a take: it follows the gyro while the sensor turns,
with a gain error, and magnetic disturbances pull it for seconds (``handctl/sim/imu_model.py``
cites what users measure). The calibrations that compare two IMUs' orientations
(:mod:`handctl.calibration.mount_refine`, the arm chain; :mod:`handctl.calibration.camera_imu`,
the head camera and the AprilTag board) therefore model the IMUs' relative heading as piecewise
linear in time, with a knot every :data:`HEADING_KNOT_S` and a random-walk prior between knots
(:func:`walk_std_rad`).
"""

from __future__ import annotations

import math

import numpy as np

from handctl.geometry.checks import FloatArray

__all__ = [
    "HEADING_KNOT_S",
    "HEADING_WALK_DEG_PER_SQRT_S",
    "knot_times",
    "knot_weights",
    "walk_std_rad",
]

#: Spacing of the heading knots, s: the relative headings are piecewise linear in time between
#: knots this far apart. On simulated 40 s takes of the ``measured`` IMU model the head IMU's
#: heading error moves by 1.5-1.8° (1σ) about its mean, and one constant heading per IMU leaves
#: arm-segment errors of 7-24 mm (2 mm with the heading errors removed).
HEADING_KNOT_S = 4.0
#: Random walk of the relative headings between knots, deg/√s: the prior on the change from one
#: knot to the next is ``HEADING_WALK_DEG_PER_SQRT_S * sqrt(spacing)`` (1° over 4 s), the
#: heading-bias walk of the global EKF (:class:`~handctl.fusion.global_ekf.EkfNoise`).
HEADING_WALK_DEG_PER_SQRT_S = 0.5


def knot_times(t_span_ns: tuple[int, int], spacing_s: float | None) -> np.ndarray:
    """Knot times (K,) float64 ns, evenly spread over ``t_span_ns`` at most ``spacing_s`` apart.

    ``spacing_s=None``, or a span of zero length, gives one knot (a constant heading).
    """
    start, end = t_span_ns
    if spacing_s is not None and not spacing_s > 0:
        raise ValueError(f"heading knot spacing must be None or > 0 s, got {spacing_s}")
    n = 1
    if spacing_s is not None and end > start:
        n = max(1, math.ceil((end - start) / 1e9 / spacing_s)) + 1
    return np.linspace(start, end, n)


def knot_weights(t_ns: np.ndarray, knots_ns: np.ndarray) -> FloatArray:
    """Linear interpolation weights (N, K) of times ``t_ns`` (N,) between ``knots_ns`` (K,)
    (clamped to the first and last knot)."""
    K = knots_ns.shape[0]
    W = np.zeros((t_ns.shape[0], K))
    if K == 1:
        W[:, 0] = 1.0
        return W
    x = np.clip(t_ns.astype(np.float64), knots_ns[0], knots_ns[-1])
    hi = np.clip(np.searchsorted(knots_ns, x, side="right"), 1, K - 1)
    frac = (x - knots_ns[hi - 1]) / (knots_ns[hi] - knots_ns[hi - 1])
    rows = np.arange(t_ns.shape[0])
    W[rows, hi - 1] = 1.0 - frac
    W[rows, hi] = frac
    return W


def walk_std_rad(knots_ns: np.ndarray, walk_deg_per_sqrt_s: float) -> float:
    """Prior σ of the heading change from one knot to the next, rad (their spacing's walk)."""
    n = knots_ns.shape[0]
    spacing_s = max(float(knots_ns[-1] - knots_ns[0]), 1.0) / 1e9 / max(n - 1, 1)
    return math.radians(walk_deg_per_sqrt_s) * math.sqrt(spacing_s)
