"""IMU-to-segment mounting rotations from an N-pose hold (paper Sec. 5.3.1, Eq. 9).

The user stands still in the N-pose (arms hanging, palms in, head level) for a few seconds.
In the ideal N-pose every body frame equals the trunk frame ``Bt``, so with the trunk
orientation ``R_G_Bt`` measured offline, each IMU's mounting is

    R_B_S = R_G_Bt^T @ mean(R_G_S over the hold)        (Eq. 9 in our convention)

for B in (Bh, Bu, Bf). :func:`find_still_window` finds the hold from the gyros alone,
:func:`calibrate_npose` averages the orientations there (chordal L2 mean, the principal
eigenvector of the summed quaternion outer products) and applies Eq. 9.

Eq. 9 cannot see how far the user's held pose deviates from the ideal N-pose (a few degrees per
segment for a real person); that deviation goes straight into ``R_B_S`` and is part of the
stated uncertainty.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from handctl.calibration.streams import ImuTrack
from handctl.errors import CalibrationError, ShapeError
from handctl.geometry.checks import check_rotation_matrix
from handctl.geometry.quaternions import (
    matrix_from_quaternion,
    quaternion_canonical,
    quaternion_conjugate,
    quaternion_from_matrix,
    quaternion_multiply,
    rotvec_from_quaternion,
)

__all__ = [
    "GYRO_STILL_THRESHOLD_RAD_S",
    "HEADING_STD_DEG",
    "NPOSE_DEVIATION_STD_DEG",
    "TRUNK_STD_DEG",
    "NposeCalibration",
    "RotationMean",
    "StillWindow",
    "calibrate_npose",
    "find_still_window",
    "mean_rotation",
]

GYRO_STILL_THRESHOLD_RAD_S = math.radians(6.0)
"""Smoothed gyro norm below which an IMU counts as still, rad/s (6 °/s).

A BNO055 at rest reads its zero-rate offset (specified up to ±1 °/s per axis; the norm over
three axes reaches 2-2.5 °/s) plus white noise of about 0.1 °/s per axis at 100 Hz. A person
holding a pose sways by a few tenths of a degree at 0.1-0.5 Hz and trembles by hundredths at
6-11 Hz (< 1 °/s together): a still forearm IMU reads up to about 3 °/s. Moving into or out
of the pose turns the segments at 20-200 °/s. 6 °/s leaves a factor of two on the still side
and more than three on the moving side."""

SMOOTHING_S = 0.2
"""Length of the moving average applied to the gyro norm before thresholding, s (removes the
white noise and the tremor, keeps the onset of a real movement within 0.1 s)."""

TRUNK_STD_DEG = 1.0
"""Total-angle error of the offline trunk measurement ``R_G_Bt``, degrees (Sec. 5.1: an IMU
aligned to the trunk, about 1°)."""

HEADING_STD_DEG = 3.0
"""Standard deviation of a BNO055's heading offset about G's vertical, degrees (magnetometer
referenced; roll and pitch are pinned by gravity): what users measure after a power-on (about
±3° 1σ repeatability of the fused yaw on a turntable, Adafruit forum 2017; the figures of
``handctl/sim/imu_model.py``), not the datasheet's 1°."""

NPOSE_DEVIATION_STD_DEG = 2.0
"""Natural deviation of a held segment from the ideal N-pose, degrees per axis (a person's arms
do not hang exactly vertical, the head is not exactly level)."""


@dataclass(frozen=True)
class StillWindow:
    """A stretch of a take where every IMU is still.

    Attributes
    ----------
    start_ns, end_ns : int
        Host log times of its first and last IMU sample, ns.
    duration_s : float
        ``(end_ns - start_ns) / 1e9``.
    gyro_rms_rad_s : float
        RMS over the window and the IMUs of the gyro norm, rad/s (zero-rate offset included).
    """

    start_ns: int
    end_ns: int
    duration_s: float
    gyro_rms_rad_s: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {
            "start_ns": int(self.start_ns),
            "end_ns": int(self.end_ns),
            "duration_s": float(self.duration_s),
            "gyro_rms_rad_s": float(self.gyro_rms_rad_s),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StillWindow:
        """Inverse of :meth:`to_dict`."""
        return cls(
            int(d["start_ns"]), int(d["end_ns"]), float(d["duration_s"]), float(d["gyro_rms_rad_s"])
        )


@dataclass(frozen=True)
class RotationMean:
    """Chordal L2 mean of a set of rotations.

    Attributes
    ----------
    q : (4,) float64
        Mean rotation as a unit quaternion (w, x, y, z), w >= 0.
    spread_rad : (3,) float64
        Standard deviation of the samples about the mean, per axis of the mean's own frame
        (right-multiplied deviations ``R_mean^T R_i``), rad.
    n : int
        Number of samples.
    """

    q: np.ndarray
    spread_rad: np.ndarray
    n: int

    @property
    def R(self) -> np.ndarray:
        """The mean as a rotation matrix, (3, 3)."""
        return matrix_from_quaternion(self.q)


def mean_rotation(q: ArrayLike, weights: ArrayLike | None = None) -> RotationMean:
    """Chordal L2 mean of rotations given as quaternions (Markley et al. 2007).

    The mean maximises ``sum_i w_i (q_i . q)^2``: the principal eigenvector of
    ``M = sum_i w_i q_i q_i^T``. It is sign-invariant (q and -q are one rotation) and equal to
    the projection of the mean rotation matrix onto SO(3).

    Parameters
    ----------
    q : (N, 4) array
        Unit quaternions (w, x, y, z), N >= 1.
    weights : (N,) array, optional
        Non-negative weights with a positive sum; uniform when omitted.

    Returns
    -------
    RotationMean

    Raises
    ------
    ShapeError
        Bad shapes, no samples or bad weights.
    """
    qs = np.asarray(q, dtype=np.float64)
    if qs.ndim != 2 or qs.shape[1] != 4 or qs.shape[0] == 0:
        raise ShapeError(f"quaternions must have shape (N, 4) with N >= 1, got {qs.shape}")
    if not np.all(np.isfinite(qs)):
        raise ShapeError("quaternions must be finite")
    qs = qs / np.linalg.norm(qs, axis=1, keepdims=True)
    if weights is None:
        w = np.full(qs.shape[0], 1.0 / qs.shape[0])
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape[0] != qs.shape[0] or np.any(w < 0) or not w.sum() > 0:
            raise ShapeError("weights must be (N,) non-negative with a positive sum")
        w = w / w.sum()
    M = (qs * w[:, None]).T @ qs
    _, vecs = np.linalg.eigh(M)
    mean = quaternion_canonical(vecs[:, -1])
    dev = rotvec_from_quaternion(
        quaternion_canonical(quaternion_multiply(quaternion_conjugate(mean)[None], qs))
    )
    spread = np.sqrt(np.sum(w[:, None] * dev**2, axis=0))
    return RotationMean(q=mean, spread_rad=spread, n=int(qs.shape[0]))


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    if n <= 1 or x.shape[0] < n:
        return x
    c = np.cumsum(np.concatenate([[0.0], x]))
    core = (c[n:] - c[:-n]) / n
    # Centre the window; pad the ends with the nearest full-window value.
    lead = (n - 1) // 2
    return np.concatenate([np.full(lead, core[0]), core, np.full(n - 1 - lead, core[-1])])


def find_still_window(
    tracks: Mapping[str, ImuTrack],
    *,
    min_duration_s: float = 2.0,
    gyro_threshold_rad_s: float = GYRO_STILL_THRESHOLD_RAD_S,
    margin_s: float = 0.25,
) -> StillWindow:
    """The longest stretch of the take in which every given IMU is still.

    Each IMU's gyro norm is smoothed by a :data:`SMOOTHING_S` moving average and resampled onto
    the first track's sample times; a sample is still when every IMU's smoothed norm is below
    ``gyro_threshold_rad_s``. The longest still run, shortened by ``margin_s`` at each end
    (where the user settles into or leaves the pose), is the window.

    Parameters
    ----------
    tracks : mapping of str to ImuTrack
        The IMUs that must all be still (e.g. head, upper arm, forearm).
    min_duration_s : float
        Shortest acceptable window (after the margins), s.
    gyro_threshold_rad_s : float
        Stillness threshold on the smoothed gyro norm, rad/s (see
        :data:`GYRO_STILL_THRESHOLD_RAD_S`).
    margin_s : float
        Time dropped at both ends of the still run, s.

    Returns
    -------
    StillWindow

    Raises
    ------
    CalibrationError
        No IMU given, or no still window of ``min_duration_s``; the message gives the longest
        still stretch found.
    """
    if not tracks:
        raise CalibrationError("no IMU tracks given to find a still window in")
    ref = next(iter(tracks.values()))
    t = ref.t_ns
    if t.shape[0] < 2:
        raise CalibrationError(f"IMU {ref.location} has too few samples to find a still window")
    still = np.ones(t.shape[0], dtype=bool)
    norms = []
    for track in tracks.values():
        dt = float(np.median(np.diff(track.t_ns))) / 1e9
        n = max(1, round(SMOOTHING_S / dt))
        norm = np.linalg.norm(track.gyro_S, axis=1)
        smooth = _moving_average(norm, n)
        resampled = np.interp(t, track.t_ns, smooth, left=np.inf, right=np.inf)
        still &= resampled < gyro_threshold_rad_s
        norms.append(np.interp(t, track.t_ns, norm))
    # Longest run of True.
    padded = np.concatenate([[False], still, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    starts, ends = edges[0::2], edges[1::2] - 1  # inclusive sample indices
    if starts.shape[0] == 0:
        raise CalibrationError(
            f"no still window: the IMUs never stay below {math.degrees(gyro_threshold_rad_s):.1f} "
            f"°/s together (need {min_duration_s:.1f} s of N-pose)"
        )
    lengths = (t[ends] - t[starts]) / 1e9
    k = int(np.argmax(lengths))
    margin_ns = round(margin_s * 1e9)
    start_ns = int(t[starts[k]]) + margin_ns
    end_ns = int(t[ends[k]]) - margin_ns
    duration = (end_ns - start_ns) / 1e9
    if duration < min_duration_s:
        raise CalibrationError(
            f"no still window of {min_duration_s:.1f} s: the longest still stretch lasts "
            f"{max(duration, 0.0):.2f} s (after {margin_s:.2f} s margins; threshold "
            f"{math.degrees(gyro_threshold_rad_s):.1f} °/s)"
        )
    inside = (t >= start_ns) & (t <= end_ns)
    rms = float(np.sqrt(np.mean(np.concatenate([n[inside] ** 2 for n in norms]))))
    return StillWindow(start_ns, end_ns, duration, rms)


_BODY_FRAME = {"head": "Bh", "upper_arm": "Bu", "forearm": "Bf"}
_SENSOR_FRAME = {"head": "Sh", "upper_arm": "Su", "forearm": "Sf"}


@dataclass(frozen=True, eq=False)
class NposeCalibration:
    """IMU mounting rotations from an N-pose hold.

    Attributes
    ----------
    R_B_S : dict of str to (3, 3)
        Sensor-to-segment rotation by IMU location (``head``: R_Bh_Sh, ``upper_arm``: R_Bu_Su,
        ``forearm``: R_Bf_Sf).
    std_deg : dict of str to float
        Total-angle standard deviation of each estimate, degrees (see :func:`calibrate_npose`).
    window : StillWindow
        The hold that was averaged.
    n_samples : dict of str to int
        IMU samples averaged per location.
    spread_deg : dict of str to float
        RMS total angle of the samples about their mean within the window, degrees.
    """

    R_B_S: dict[str, np.ndarray]
    std_deg: dict[str, float]
    window: StillWindow
    n_samples: dict[str, int]
    spread_deg: dict[str, float]

    @property
    def R_Bh_Sh(self) -> np.ndarray:
        """Head IMU to head frame, (3, 3)."""
        return self._get("head")

    @property
    def R_Bu_Su(self) -> np.ndarray:
        """Upper-arm IMU to upper-arm frame, (3, 3)."""
        return self._get("upper_arm")

    @property
    def R_Bf_Sf(self) -> np.ndarray:
        """Forearm IMU to forearm frame, (3, 3)."""
        return self._get("forearm")

    def _get(self, location: str) -> np.ndarray:
        if location not in self.R_B_S:
            raise CalibrationError(f"the N-pose calibration has no {location} IMU")
        return self.R_B_S[location]

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-able form: per location ``q_<B>_<S>`` (w, x, y, z), ``std_deg``, counts."""
        imus = {}
        for loc, R in self.R_B_S.items():
            name = f"q_{_BODY_FRAME.get(loc, 'B')}_{_SENSOR_FRAME.get(loc, 'S')}"
            imus[loc] = {
                "frames": name,
                "q": [float(v) for v in quaternion_canonical(quaternion_from_matrix(R))],
                "std_deg": float(self.std_deg[loc]),
                "n_samples": int(self.n_samples[loc]),
                "spread_deg": float(self.spread_deg[loc]),
            }
        return {"imus": imus, "window": self.window.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NposeCalibration:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        CalibrationError
            Missing or malformed entries.
        """
        try:
            imus = d["imus"]
            R = {
                k: matrix_from_quaternion(np.asarray(v["q"], dtype=np.float64))
                for k, v in imus.items()
            }
            return cls(
                R_B_S=R,
                std_deg={k: float(v["std_deg"]) for k, v in imus.items()},
                window=StillWindow.from_dict(d["window"]),
                n_samples={k: int(v["n_samples"]) for k, v in imus.items()},
                spread_deg={k: float(v["spread_deg"]) for k, v in imus.items()},
            )
        except (KeyError, TypeError, ValueError) as exc:  # ShapeError is a ValueError
            raise CalibrationError(f"bad N-pose calibration record: {exc}") from None


def _effective_samples(dev: np.ndarray) -> float:
    """Number of independent samples in a (N, 3) deviation series, from its lag-1
    autocorrelation (slow sway makes neighbouring samples nearly equal)."""
    n = dev.shape[0]
    if n < 3:
        return float(n)
    x = dev - dev.mean(axis=0)
    var = np.sum(x * x)
    if var <= 0:
        return float(n)
    rho = float(np.clip(np.sum(x[1:] * x[:-1]) / var, 0.0, 0.999))
    return max(1.0, n * (1.0 - rho) / (1.0 + rho))


def calibrate_npose(
    tracks: Mapping[str, ImuTrack],
    R_G_Bt: ArrayLike,
    *,
    window: StillWindow | None = None,
    min_duration_s: float = 2.0,
) -> NposeCalibration:
    """Mounting rotations ``R_B_S`` of the body IMUs from the N-pose hold (Eq. 9).

    Parameters
    ----------
    tracks : mapping of str to ImuTrack
        IMU tracks by location (``head``, ``upper_arm``, ``forearm``; any subset).
    R_G_Bt : (3, 3) array
        Trunk orientation measured offline (:func:`handctl.calibration.streams.trunk_rotation`).
    window : StillWindow, optional
        The hold to use; found with :func:`find_still_window` over all given IMUs when omitted.
    min_duration_s : float
        Shortest hold accepted when searching, s.

    Returns
    -------
    NposeCalibration

    Notes
    -----
    Uncertainty, total angle in degrees, per IMU: three independent parts added in quadrature,

    * averaging: ``|spread| / sqrt(n_eff)``, the within-window spread (RMS total angle about
      the mean) over the square root of the effective number of samples (lag-1
      autocorrelation; sway is slow, so n_eff << n);
    * the trunk measurement: :data:`TRUNK_STD_DEG`;
    * the IMU's heading offset about the vertical: :data:`HEADING_STD_DEG`;
    * the user's deviation from the ideal pose, invisible to Eq. 9:
      :data:`NPOSE_DEVIATION_STD_DEG` per axis, i.e. ``sqrt(3)`` times that in total angle.

    Raises
    ------
    CalibrationError
        No still window, or an IMU with no samples inside the window.
    """
    if not tracks:
        raise CalibrationError("no IMU tracks given for the N-pose calibration")
    R_G_Bt = check_rotation_matrix(np.asarray(R_G_Bt, dtype=np.float64), "R_G_Bt", atol=1e-5)
    if window is None:
        window = find_still_window(tracks, min_duration_s=min_duration_s)
    R_out: dict[str, np.ndarray] = {}
    std: dict[str, float] = {}
    counts: dict[str, int] = {}
    spread: dict[str, float] = {}
    fixed = math.sqrt(TRUNK_STD_DEG**2 + HEADING_STD_DEG**2 + 3.0 * NPOSE_DEVIATION_STD_DEG**2)
    for loc, track in tracks.items():
        inside = (track.t_ns >= window.start_ns) & (track.t_ns <= window.end_ns)
        if not np.any(inside):
            raise CalibrationError(f"IMU {loc} has no samples inside the N-pose window")
        q = track.q_G_S[inside]
        mean = mean_rotation(q)
        R_out[loc] = R_G_Bt.T @ mean.R
        dev = rotvec_from_quaternion(
            quaternion_canonical(quaternion_multiply(quaternion_conjugate(mean.q)[None], q))
        )
        total_spread = float(np.linalg.norm(mean.spread_rad))
        averaging = math.degrees(total_spread) / math.sqrt(_effective_samples(dev))
        std[loc] = math.hypot(averaging, fixed)
        counts[loc] = int(q.shape[0])
        spread[loc] = math.degrees(total_spread)
    return NposeCalibration(R_out, std, window, counts, spread)
