"""Body-segment lengths l1..l6 from the camera's wrist positions and the IMUs (Sec. 5.3.2).

The wrist G seen by the depth camera, written in the camera frame, is linear in the six segment
lengths of Fig. 7 once the IMUs give every body frame's orientation (Eq. 12-13, 16)::

    z = R_Sc_G (R_G_Bh AC^Bh + R_G_Bt CE^Bt + R_G_Bu EF^Bu + R_G_Bf FG^Bf) + ω = H x + ω

with ``R_G_Bh = R_G_Sh R_Bh_Sh^T`` (and likewise for the arm), ``R_Sc_G = (R_G_Sh R_Sh_Sc)^T``
and the static trunk ``R_G_Bt`` from the rig. This module

1. assembles the measurements: the wrist centre (mean of the two wrist nodes of the
   depth-to-pose estimate) in the frames where the hand was found, is not ambiguous and both
   wrist nodes are confident, each with its ``H`` built from the IMU orientations interpolated
   at the frame's capture time (:func:`segment_measurements`);
2. estimates the camera's latency relative to the IMUs, which the host log times hide
   (:func:`estimate_camera_lag`);
3. runs the linear Kalman filter of Eq. 10-11 and 16 over ``x = [l1..l6]``
   (:class:`SegmentFilter`, :func:`calibrate_segments`) and keeps its convergence history.

Only sensor topics and non-truth metadata are used (the no-leak rule of docs/conventions.md §7).

Observability (why a take needs head motion): the camera is rigid on the head, so the columns
of ``H`` for l1 and l2 are constant in the camera frame, and the columns of l3 and l4 move only
when the head turns (the trunk is static). :func:`information_matrix` gives the Fisher
information ``Σ H^T Σ_z^-1 H`` of a set of measurements to check this.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from handctl.body.hand import ALIGNMENT_NODES, WRIST_NODES, hand_frame_from_joints
from handctl.body.skeleton import SEGMENT_NAMES, SegmentLengths, measurement_matrix
from handctl.calibration.streams import ImuTrack, manual_segments
from handctl.errors import CalibrationError, ShapeError
from handctl.geometry.checks import FloatArray, check_finite, check_rotation_matrix
from handctl.session.reader import SessionReader

if TYPE_CHECKING:
    from handctl.perception.track import DepthTrack

_NS = 1_000_000_000

#: The IMUs the chain needs, by location (``load_imu_tracks`` keys).
CHAIN_LOCATIONS: tuple[str, ...] = ("head", "upper_arm", "forearm")

#: A frame's wrist centre is used only when the mean confidence α (Eq. 7) of its two wrist nodes
#: is at least this. The shipped network's wrist α is bimodal: in most unambiguous frames one
#: wrist node (usually the ulnar one, hidden behind the hand) has α < 0.2 while the other has
#: α ≈ 1, and such frames give a wrist centre with about twice the error of frames where both
#: are confident (measured on simulated protocol takes). Requiring both nodes confident would
#: drop about 60 % of the usable frames; the mean (the paper's "α of these two joints") at
#: 0.4 keeps them with a doubled σ (see :class:`WristNoise`) and drops the frames where neither
#: node is confident. The Mahalanobis gate catches the outliers left.
WRIST_ALPHA_MIN = 0.4

#: Length of the centred moving average applied to the IMU orientations, s. The orientation
#: output's white noise (BNO055: about 0.5° per axis per sample) is noise in the regressors H:
#: it attenuates the weakly excited combinations of segments (l2 against l3, separated only by
#: head pitch) by several millimetres. Averaging 9 samples at 100 Hz cuts the noise threefold
#: while attenuating 1 Hz motion by under 2 %.
ORIENTATION_SMOOTHING_S = 0.09

#: Chi-square quantile of the innovation gate: 3 degrees of freedom, 99.9 %.
GATE_CHI2_3DOF_999 = 16.266236196238129

# Population ratios of the segments (fractions of standing height H plus offsets in metres), from
# the anthropometric tables of handctl.sim.subject (Drillis and Contini via Winter): camera ~2.5 cm
# above the eyes and 1.5 cm in front of the forehead, neck joint midway between chin and
# shoulder heights, shoulder joint centre 2 % H below the acromion and 15 % of the half
# shoulder width medial of it. Population knowledge, not the subject's: a prior only.
_POPULATION_SLOPE = np.array(
    [0.5 * 0.85 * 0.130, 0.936 - 0.844, 0.844 - 0.798, 0.85 * 0.1295, 0.186, 0.146]
)
_POPULATION_OFFSET_M = np.array([0.015, 0.025, 0.0, 0.0, 0.0, 0.0])


# --------------------------------------------------------------------------------------------
# measurement noise and prior
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WristNoise:
    """Noise of the depth pipeline's wrist centre, per camera axis, scaled by confidence α.

    The standard deviation on axis k of a frame whose wrist nodes have mean confidence α is
    ``sigma_m[k] / α``: a frame with both wrist nodes confident (α ≈ 1) gets ``sigma_m``, one
    with a single confident node (α ≈ 0.5) twice that — the ratio measured for the shipped
    network on simulated protocol takes, whose wrist centre is off by 1.5-2 mm per axis at
    α ≈ 1 and 3-6 mm at α ≈ 0.5. The defaults are wider than the network's own error because Σ
    must also cover the chain's errors that the filter does not model (IMU orientation noise,
    mounting and heading errors of the rig: 3-10 mm RMS wrist residual on those takes); with the
    network's bare error the gate would reject good frames. Larger along the optical axis (z).

    Attributes
    ----------
    sigma_m : tuple of 3 float, m
        Standard deviation along the camera's x, y, z at α = 1.
    """

    sigma_m: tuple[float, float, float] = (0.006, 0.006, 0.009)

    def __post_init__(self) -> None:
        s = np.asarray(self.sigma_m, dtype=np.float64)
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError(f"WristNoise.sigma_m must be 3 positive numbers, got {self.sigma_m}")

    def covariance(self, alpha: ArrayLike) -> FloatArray:
        """Measurement covariances Σ for frames with wrist confidence ``alpha``.

        Parameters
        ----------
        alpha : array_like, shape (N,), in (0, 1]

        Returns
        -------
        ndarray, shape (N, 3, 3), m²
            Diagonal covariances in the camera frame.
        """
        a = np.clip(np.asarray(alpha, dtype=np.float64).reshape(-1), 1e-3, 1.0)
        var = (np.asarray(self.sigma_m)[None, :] / a[:, None]) ** 2
        out = np.zeros((a.shape[0], 3, 3))
        out[:, [0, 1, 2], [0, 1, 2]] = var
        return out


@dataclass(frozen=True)
class SegmentPrior:
    """Prior of the segment filter: mean lengths and their standard deviations.

    Attributes
    ----------
    mean : SegmentLengths
        Prior mean, m.
    std_m : ndarray, shape (6,), m
        Prior standard deviation per segment (independent segments).
    source : str
        Where the prior came from (``"population"`` or ``"manual"``).
    """

    mean: SegmentLengths
    std_m: FloatArray
    source: str

    def __post_init__(self) -> None:
        std = check_finite(self.std_m, "prior std_m")
        if std.shape != (6,) or np.any(std <= 0):
            raise ShapeError(f"prior std_m must be 6 positive numbers, got shape {std.shape}")
        object.__setattr__(self, "std_m", std)

    @property
    def covariance(self) -> FloatArray:
        """Prior covariance, shape (6, 6), m²."""
        return np.diag(self.std_m**2)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"mean_m": self.mean.as_dict(), "std_m": self.std_m.tolist(), "source": self.source}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SegmentPrior:
        """Inverse of :meth:`to_dict`."""
        try:
            mean = SegmentLengths(**{n: d["mean_m"][n] for n in SEGMENT_NAMES})
            return cls(mean, np.asarray(d["std_m"], dtype=np.float64), str(d["source"]))
        except (KeyError, TypeError) as exc:
            raise CalibrationError(f"segment prior record is incomplete: {exc}") from None


POPULATION_REL_STD = 0.05
"""Relative spread of a segment about its height-proportional length: the anthropometric tables
the simulated subjects are drawn from (:mod:`handctl.sim.subject`) give a person-to-person spread
of "a few percent" on each ratio; 5 % is the loose end of that."""
MIN_PRIOR_STD_M = 0.004


def population_prior(
    height_m: float,
    *,
    rel_std: float = POPULATION_REL_STD,
    min_std_m: float = MIN_PRIOR_STD_M,
    std_m: float | None = None,
) -> SegmentPrior:
    """Prior from the population ratios of the segments times the subject's height.

    The prior matters where the camera observes little: l1 against l2 is only seen through a
    head-mounting tilt the N-pose cannot fix (see :mod:`handctl.calibration.mount_refine`), so
    its width is the population's spread, not an arbitrary wide value.

    Parameters
    ----------
    height_m : float, m
        Standing height (the ``subject`` metadata record's ``height_m``).
    rel_std : float
        Standard deviation of each segment as a fraction of its prior length.
    min_std_m : float, m
        Floor of that standard deviation.
    std_m : float, m, optional
        One standard deviation for every segment instead (tests, deliberately wide priors).

    Raises
    ------
    CalibrationError
        If the height is not a plausible adult height (1.0-2.5 m), or a non-positive spread.
    """
    h = float(height_m)
    if not math.isfinite(h) or not 1.0 <= h <= 2.5:
        raise CalibrationError(f"subject height must be 1.0-2.5 m for the segment prior, got {h}")
    if not (rel_std > 0 and min_std_m > 0 and (std_m is None or std_m > 0)):
        raise CalibrationError("the segment prior's spread must be positive")
    mean = SegmentLengths.from_array(_POPULATION_SLOPE * h + _POPULATION_OFFSET_M)
    if std_m is not None:
        std = np.full(6, float(std_m))
    else:
        std = np.maximum(rel_std * mean.as_array(), float(min_std_m))
    return SegmentPrior(mean, std, "population")


def manual_prior(lengths: SegmentLengths, *, std_m: float = 0.03) -> SegmentPrior:
    """Prior from a manual (tape-measure) measurement of the segments (Fig. 14's baseline).

    Tape measures miss the joint centres hidden in the body by centimetres, so the default
    standard deviation is as wide as the population prior's.
    """
    return SegmentPrior(lengths, np.full(6, float(std_m)), "manual")


def prior_from_session(
    session: str | os.PathLike[str],
    *,
    use_manual: bool = False,
    manual_std_m: float = 0.03,
) -> SegmentPrior:
    """The segment prior of a session: population ratios × the ``subject`` record's height, or
    the ``manual_measurements`` record when ``use_manual`` and present.

    Raises
    ------
    CalibrationError
        Without a ``subject`` record with ``height_m`` (and no manual measurement to use).
    """
    path = Path(session)
    if use_manual:
        manual = manual_segments(path)
        if manual is not None:
            return manual_prior(manual, std_m=manual_std_m)
    with SessionReader(path) as reader:
        records = reader.metadata()
        subject = reader.json_metadata("subject") if "subject" in records else {}
    try:
        height = float(subject["height_m"])
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(
            f"{path.name}: no 'subject' metadata record with height_m (needed for the segment "
            "prior)"
        ) from None
    return population_prior(height)


# --------------------------------------------------------------------------------------------
# measurement assembly
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SegmentMeasurements:
    """Wrist positions seen by the camera and the matching measurement matrices (Eq. 13, 16).

    Attributes
    ----------
    t_ns : ndarray, shape (N,), int64
        Capture time of each used camera frame on the IMUs' log clock (camera log time minus
        ``lag_s``), ns.
    z_Sc : ndarray, shape (N, 3), m
        Wrist centre (mean of the two wrist nodes) in the camera frame.
    H : ndarray, shape (N, 3, 6)
        Measurement matrices: column k is segment k's unit direction in the camera frame.
    alpha_wrist : ndarray, shape (N,)
        Mean confidence α of the two wrist nodes.
    lag_s : float, s
        Camera latency relative to the IMUs used to align the streams.
    counts : dict of str to int
        Frames in the track, frames with the hand found, unambiguous, with confident wrist
        nodes (= N): keys ``"frames"``, ``"found"``, ``"unambiguous"``, ``"confident"``.
    x_H_Sc : ndarray, shape (N, 3), optional
        The hand frame's dorsal axis (unit) in the camera frame
        (:func:`~handctl.body.hand.hand_frame_from_joints` of the depth joints); NaN rows where
        an alignment node is not confident. None: not measured. The refinement's wrist term
        reads it (:mod:`handctl.calibration.mount_refine`).
    """

    t_ns: np.ndarray
    z_Sc: FloatArray
    H: FloatArray
    alpha_wrist: FloatArray
    lag_s: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)
    x_H_Sc: FloatArray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns)
        n = t.shape[0] if t.ndim == 1 else -1
        z = check_finite(self.z_Sc, "z_Sc")
        H = check_finite(self.H, "H")
        a = check_finite(self.alpha_wrist, "alpha_wrist")
        if t.ndim != 1 or z.shape != (n, 3) or H.shape != (n, 3, 6) or a.shape != (n,):
            raise ShapeError(
                "segment measurements need t_ns (N,), z_Sc (N, 3), H (N, 3, 6), alpha_wrist (N,)"
                f"; got {t.shape}, {z.shape}, {H.shape}, {a.shape}"
            )
        if np.any(a <= 0) or np.any(a > 1):
            raise ValueError("alpha_wrist must lie in (0, 1]")
        object.__setattr__(self, "t_ns", t.astype(np.int64))
        object.__setattr__(self, "z_Sc", z)
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "alpha_wrist", a)
        if self.x_H_Sc is not None:
            x = np.asarray(self.x_H_Sc, dtype=np.float64)
            if x.shape != (n, 3):
                raise ShapeError(f"x_H_Sc must have shape ({n}, 3), got {x.shape}")
            object.__setattr__(self, "x_H_Sc", x)

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    def select(self, mask: ArrayLike) -> SegmentMeasurements:
        """The measurements where ``mask`` (bool (N,) or indices) holds."""
        idx = np.asarray(mask)
        return SegmentMeasurements(
            self.t_ns[idx],
            self.z_Sc[idx],
            self.H[idx],
            self.alpha_wrist[idx],
            self.lag_s,
            dict(self.counts),
            None if self.x_H_Sc is None else self.x_H_Sc[idx],
        )


def _mount(mounts: Mapping[str, ArrayLike], location: str) -> FloatArray:
    if location not in mounts:
        raise CalibrationError(
            f"no mounting rotation for the {location} IMU (run the N-pose calibration first)"
        )
    return check_rotation_matrix(mounts[location], f"mounting R_B_S of {location}", atol=1e-4)


def smooth_orientations(track: ImuTrack, window_s: float = ORIENTATION_SMOOTHING_S) -> ImuTrack:
    """The track with its orientations averaged over a centred window of ``window_s``.

    The quaternions are first made sign-continuous (q and -q are one rotation), so that a
    normalised moving average of their components is the chordal mean of nearby rotations.
    Windows shorter than three samples return the track unchanged.

    Parameters
    ----------
    track : ImuTrack
    window_s : float, s

    Returns
    -------
    ImuTrack
        Same times, gyro and accelerometer; smoothed ``q_G_S``.
    """
    from scipy.ndimage import uniform_filter1d

    if len(track) < 3 or window_s <= 0:
        return track
    dt = float(np.median(np.diff(track.t_ns))) / _NS
    n = round(window_s / dt) | 1  # odd: centred
    if n < 3:
        return track
    q = np.array(track.q_G_S, dtype=np.float64)
    flips = np.sign(np.einsum("ij,ij->i", q[1:], q[:-1]))
    flips[flips == 0] = 1.0
    q[1:] *= np.cumprod(flips)[:, None]
    q = uniform_filter1d(q, n, axis=0, mode="nearest")
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return replace(track, q_G_S=q)


def _smoothed(imus: Mapping[str, ImuTrack], window_s: float) -> dict[str, ImuTrack]:
    return {loc: smooth_orientations(_imu(imus, loc), window_s) for loc in CHAIN_LOCATIONS}


def _imu(imus: Mapping[str, ImuTrack], location: str) -> ImuTrack:
    if location not in imus:
        raise CalibrationError(f"no {location} IMU track (needed for the segment lengths)")
    return imus[location]


def chain_matrices(
    imus: Mapping[str, ImuTrack],
    mounts: Mapping[str, ArrayLike],
    R_Sh_Sc: ArrayLike,
    R_G_Bt: ArrayLike,
    t_ns: ArrayLike,
) -> FloatArray:
    """Measurement matrices H (Eq. 13, 16) at IMU log times ``t_ns``.

    Parameters
    ----------
    imus : mapping of str to ImuTrack
        ``"head"``, ``"upper_arm"``, ``"forearm"`` tracks (``R_G_S`` by slerp).
    mounts : mapping of str to array_like, shape (3, 3)
        Mounting rotations ``R_B_S`` of the same locations (``R_Bh_Sh``, ``R_Bu_Su``,
        ``R_Bf_Sf``).
    R_Sh_Sc : array_like, shape (3, 3)
        Camera to head IMU.
    R_G_Bt : array_like, shape (3, 3)
        Trunk to global.
    t_ns : array_like, shape (N,), int64 ns
        Query times on the IMUs' log clock.

    Returns
    -------
    ndarray, shape (N, 3, 6)
    """
    R_Sh_Sc = check_rotation_matrix(R_Sh_Sc, "R_Sh_Sc", atol=1e-4)
    R_G_Bt = check_rotation_matrix(R_G_Bt, "R_G_Bt", atol=1e-4)
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    R_G_S = {loc: np.asarray(_imu(imus, loc).rotation_at(t)) for loc in CHAIN_LOCATIONS}
    R_B_S = {loc: _mount(mounts, loc) for loc in CHAIN_LOCATIONS}
    R_G_Sh = R_G_S["head"]
    R_Sc_G = np.swapaxes(R_G_Sh @ R_Sh_Sc, -1, -2)
    R_G_Bh = R_G_Sh @ R_B_S["head"].T
    R_G_Bu = R_G_S["upper_arm"] @ R_B_S["upper_arm"].T
    R_G_Bf = R_G_S["forearm"] @ R_B_S["forearm"].T
    return measurement_matrix(R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf)


def usable_wrist_frames(
    track: DepthTrack, *, alpha_min: float = WRIST_ALPHA_MIN
) -> tuple[np.ndarray, dict[str, int]]:
    """Which frames of a depth track give a usable wrist position, with the counts per stage.

    A frame is usable when the hand was found, the hand is not ambiguous (Sec. 4.1 rules), the
    mean confidence of the two wrist nodes is ``>= alpha_min`` and both have finite positions.

    Returns
    -------
    mask : ndarray, shape (N,), bool
    counts : dict of str to int
        ``"frames"``, ``"found"``, ``"unambiguous"``, ``"confident"``.
    """
    n = len(track)
    joints = np.asarray(track.joints_Sc, dtype=np.float64)
    alpha = np.asarray(track.alpha, dtype=np.float64)
    found = np.asarray(track.found, dtype=bool)
    ambiguous = np.asarray(track.hand_ambiguous, dtype=bool)
    if joints.shape[1:] != (23, 3) or alpha.shape != (n, 23) or found.shape != (n,):
        raise ShapeError(
            f"depth track needs joints_Sc (N, 23, 3), alpha (N, 23), found (N,); got "
            f"{joints.shape}, {alpha.shape}, {found.shape}"
        )
    wrist = joints[:, list(WRIST_NODES), :]
    finite = np.all(np.isfinite(wrist), axis=(1, 2))
    clear = found & ~ambiguous
    confident = clear & finite & (alpha[:, list(WRIST_NODES)].mean(axis=1) >= alpha_min)
    counts = {
        "frames": n,
        "found": int(found.sum()),
        "unambiguous": int(clear.sum()),
        "confident": int(confident.sum()),
    }
    return confident, counts


def hand_axes(track: DepthTrack, mask: np.ndarray, alpha_min: float) -> FloatArray:
    """The hand's dorsal axis in the camera frame, (M, 3), at the frames ``mask`` selects;
    NaN rows where an alignment node's α is below ``alpha_min`` or its position not finite."""
    joints = np.asarray(track.joints_Sc, dtype=np.float64)[mask]
    alpha = np.asarray(track.alpha, dtype=np.float64)[mask][:, list(ALIGNMENT_NODES)]
    nodes = joints[:, list(ALIGNMENT_NODES), :]
    good = np.all(np.isfinite(nodes), axis=(1, 2)) & np.all(alpha >= alpha_min, axis=1)
    x = np.full((joints.shape[0], 3), np.nan)
    if good.any():
        R_Sc_H, _ = hand_frame_from_joints(joints[good])
        x[good] = R_Sc_H[:, :, 0]
    return x


def _wrist_data(
    track: DepthTrack, alpha_min: float
) -> tuple[np.ndarray, FloatArray, FloatArray, dict[str, int], np.ndarray]:
    """Times, wrist centres, their α and the counts of the usable frames, and which frames of
    the track those are (:func:`usable_wrist_frames`)."""
    mask, counts = usable_wrist_frames(track, alpha_min=alpha_min)
    if not mask.any():
        raise CalibrationError(
            f"the hand was never in view with confident wrist nodes (mean α ≥ {alpha_min:g}): "
            f"{counts['frames']} depth frames, hand found in {counts['found']}, unambiguous in "
            f"{counts['unambiguous']}, confident in 0; the segment lengths need the hand in view"
        )
    wrist = np.asarray(track.joints_Sc, dtype=np.float64)[mask][:, list(WRIST_NODES), :]
    alpha = np.asarray(track.alpha, dtype=np.float64)[mask][:, list(WRIST_NODES)]
    t = np.asarray(track.log_time_ns, dtype=np.int64)[mask]
    return t, wrist.mean(axis=1), alpha.mean(axis=1), counts, mask


def _lag_residual(H: FloatArray, z: FloatArray, w: FloatArray) -> float:
    # Weighted batch least squares of z ≈ H l; the weighted RSS at its solution.
    sw = np.sqrt(w)[:, None, None]
    A = (H * sw).reshape(-1, 6)
    b = (z * sw[:, :, 0]).reshape(-1)
    sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    r = A @ sol - b
    return float(r @ r)


def estimate_camera_lag(
    track: DepthTrack,
    imus: Mapping[str, ImuTrack],
    mounts: Mapping[str, ArrayLike],
    R_Sh_Sc: ArrayLike,
    R_G_Bt: ArrayLike,
    *,
    max_lag_s: float = 0.1,
    step_s: float = 0.005,
    alpha_min: float = WRIST_ALPHA_MIN,
    smooth_s: float = ORIENTATION_SMOOTHING_S,
) -> float:
    """The camera's latency relative to the IMUs that best explains the camera's wrist positions.

    Host log times are arrival times: a camera frame arrives tens of milliseconds after its
    exposure, an IMU sample a few. For each candidate lag τ on a grid over ``[0, max_lag_s]``
    the IMU chain is evaluated at ``camera log time - τ``, the lengths are fitted by batch least
    squares and the residual kept; a parabola through the best grid point and its neighbours
    gives the refined lag.

    Parameters
    ----------
    track, imus, mounts, R_Sh_Sc, R_G_Bt
        As for :func:`segment_measurements`.
    max_lag_s, step_s : float, s
        Search grid.
    alpha_min : float
        Wrist confidence threshold (see :data:`WRIST_ALPHA_MIN`).
    smooth_s : float, s
        IMU orientation smoothing (see :data:`ORIENTATION_SMOOTHING_S`); 0 turns it off.

    Returns
    -------
    float, s
        The estimated lag (camera latency minus IMU latency).

    Raises
    ------
    CalibrationError
        Without usable frames, or with too few (< 10) to fit six lengths against a lag.
    """
    if not (max_lag_s > 0 and 0 < step_s <= max_lag_s):
        raise ValueError(f"lag grid needs 0 < step_s <= max_lag_s, got {step_s}, {max_lag_s}")
    t_cam, z, alpha, _, _ = _wrist_data(track, alpha_min)
    if t_cam.shape[0] < 10:
        raise CalibrationError(
            f"only {t_cam.shape[0]} usable wrist positions: too few to estimate the camera lag"
        )
    w = alpha**2  # inverse variance under WristNoise's σ/α model, up to a constant
    imus = _smoothed(imus, smooth_s)
    grid = np.arange(0.0, max_lag_s + 0.5 * step_s, step_s)

    def residual(lag_s: float) -> float:
        H = chain_matrices(imus, mounts, R_Sh_Sc, R_G_Bt, t_cam - round(lag_s * _NS))
        return _lag_residual(H, z, w)

    costs = np.array([residual(float(g)) for g in grid])
    k = int(np.argmin(costs))
    if k == 0 or k == grid.shape[0] - 1:
        return float(grid[k])  # at the edge of the search: no bracket to refine in
    c0, c1, c2 = costs[k - 1 : k + 2]
    denom = c0 - 2.0 * c1 + c2
    shift = 0.5 * (c0 - c2) / denom if denom > 0 else 0.0
    return float(grid[k] + np.clip(shift, -1.0, 1.0) * step_s)


def segment_measurements(
    track: DepthTrack,
    imus: Mapping[str, ImuTrack],
    mounts: Mapping[str, ArrayLike],
    R_Sh_Sc: ArrayLike,
    R_G_Bt: ArrayLike,
    *,
    lag_s: float | None = None,
    alpha_min: float = WRIST_ALPHA_MIN,
    smooth_s: float = ORIENTATION_SMOOTHING_S,
) -> SegmentMeasurements:
    """Assemble the segment filter's measurements from a depth track and the IMU tracks.

    Parameters
    ----------
    track : DepthTrack
        Depth-to-pose estimates of the session's camera frames (log times, joints, α).
    imus : mapping of str to ImuTrack
        ``"head"``, ``"upper_arm"``, ``"forearm"`` tracks.
    mounts : mapping of str to array_like, shape (3, 3)
        Mounting rotations ``R_B_S`` (N-pose step) for the same keys.
    R_Sh_Sc : array_like, shape (3, 3)
        Camera to head IMU (AprilTag step).
    R_G_Bt : array_like, shape (3, 3)
        Trunk to global (rig's trunk record).
    lag_s : float or None, s
        Camera latency relative to the IMUs; ``None`` estimates it with
        :func:`estimate_camera_lag`.
    alpha_min : float
        Wrist confidence threshold.
    smooth_s : float, s
        IMU orientation smoothing (see :data:`ORIENTATION_SMOOTHING_S`); 0 turns it off.

    Returns
    -------
    SegmentMeasurements

    Raises
    ------
    CalibrationError
        No usable frame ("the hand was never in view ..." with the counts), a missing IMU or
        mounting.
    """
    imus = _smoothed(imus, smooth_s)
    if lag_s is None:
        lag_s = estimate_camera_lag(
            track, imus, mounts, R_Sh_Sc, R_G_Bt, alpha_min=alpha_min, smooth_s=0.0
        )
    lag = float(lag_s)
    if not math.isfinite(lag):
        raise ShapeError(f"lag_s must be finite, got {lag_s}")
    t_cam, z, alpha, counts, mask = _wrist_data(track, alpha_min)
    t = t_cam - round(lag * _NS)
    H = chain_matrices(imus, mounts, R_Sh_Sc, R_G_Bt, t)
    return SegmentMeasurements(t, z, H, alpha, lag, counts, hand_axes(track, mask, alpha_min))


def information_matrix(
    measurements: SegmentMeasurements, noise: WristNoise | None = None
) -> FloatArray:
    """Fisher information of the lengths in a set of measurements, ``Σ_i H_i^T Σ_i^-1 H_i``.

    Its inverse is the best covariance any unbiased estimator reaches from these measurements
    alone; a small eigenvalue marks a badly observed combination of segments.

    Returns
    -------
    ndarray, shape (6, 6), 1/m²
    """
    noise = noise or WristNoise()
    cov = noise.covariance(measurements.alpha_wrist)
    inv = 1.0 / cov[:, [0, 1, 2], [0, 1, 2]]
    H = measurements.H
    return np.einsum("nki,nk,nkj->ij", H, inv, H)


# --------------------------------------------------------------------------------------------
# the Kalman filter
# --------------------------------------------------------------------------------------------


class SegmentFilter:
    """Linear Kalman filter over the six segment lengths (Eq. 10-11, 16).

    Process model ``x_t = x_{t-1} + v`` (rigid segments; a tiny random walk ``Q`` keeps the
    filter from becoming numerically overconfident), measurement ``z = H x + ω``, ``ω ~ N(0, Σ)``.
    Each update is gated on the Mahalanobis distance of its innovation (chi-square, 3 dof);
    the covariance update is in Joseph form. A length pushed below ``min_length_m`` by an update
    is held there (positivity guard; counted in :attr:`n_clamped`). The filter stops after
    ``max_updates`` accepted updates.

    Parameters
    ----------
    prior_mean : SegmentLengths or array_like, shape (6,), m
    prior_cov : array_like, shape (6, 6), m²
        Symmetric positive definite.
    process_std_m : float, m
        Standard deviation of the random walk per update.
    gate_chi2 : float
        Mahalanobis gate (squared distance) for a 3-D innovation.
    max_updates : int
        Accepted updates after which the filter stops.
    min_length_m : float, m
        Positivity guard.
    """

    def __init__(
        self,
        prior_mean: SegmentLengths | ArrayLike,
        prior_cov: ArrayLike,
        *,
        process_std_m: float = 1e-5,
        gate_chi2: float = GATE_CHI2_3DOF_999,
        max_updates: int = 1000,
        min_length_m: float = 0.01,
    ) -> None:
        x = (
            prior_mean.as_array()
            if isinstance(prior_mean, SegmentLengths)
            else check_finite(prior_mean, "prior_mean")
        )
        P = check_finite(prior_cov, "prior_cov")
        if x.shape != (6,):
            raise ShapeError(f"prior_mean must have shape (6,), got {x.shape}")
        if P.shape != (6, 6):
            raise ShapeError(f"prior_cov must have shape (6, 6), got {P.shape}")
        if not np.allclose(P, P.T, rtol=1e-9, atol=1e-15):
            raise ValueError("prior_cov must be symmetric")
        try:
            np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            raise ValueError("prior_cov must be positive definite") from None
        if np.any(x <= 0):
            raise ValueError("prior_mean must be positive")
        if not (process_std_m >= 0 and gate_chi2 > 0 and max_updates >= 1 and min_length_m > 0):
            raise ValueError(
                "SegmentFilter needs process_std_m >= 0, gate_chi2 > 0, max_updates >= 1 and "
                "min_length_m > 0"
            )
        self._x = x.copy()
        self._P = 0.5 * (P + P.T)
        self._Q = np.eye(6) * float(process_std_m) ** 2
        self.gate_chi2 = float(gate_chi2)
        self.max_updates = int(max_updates)
        self.min_length_m = float(min_length_m)
        self.n_updates = 0
        self.n_gated = 0
        self.n_clamped = 0

    @property
    def mean(self) -> FloatArray:
        """Current estimate ``[l1..l6]``, shape (6,), m (a copy)."""
        return self._x.copy()

    @property
    def covariance(self) -> FloatArray:
        """Current covariance P, shape (6, 6), m² (a copy)."""
        return self._P.copy()

    @property
    def std(self) -> FloatArray:
        """Standard deviation per segment, ``sqrt(diag P)``, shape (6,), m."""
        return np.sqrt(np.diag(self._P))

    @property
    def done(self) -> bool:
        """Whether ``max_updates`` updates have been accepted."""
        return self.n_updates >= self.max_updates

    def update(self, z: ArrayLike, H: ArrayLike, R: ArrayLike) -> bool:
        """Predict one step and fuse one wrist measurement.

        Parameters
        ----------
        z : array_like, shape (3,), m
            Wrist in the camera frame.
        H : array_like, shape (3, 6)
        R : array_like, shape (3, 3), m²
            Measurement covariance Σ.

        Returns
        -------
        bool
            True if the measurement was fused; False if gated out or the filter is done.
        """
        if self.done:
            return False
        z = np.asarray(z, dtype=np.float64)
        H = np.asarray(H, dtype=np.float64)
        R = np.asarray(R, dtype=np.float64)
        if z.shape != (3,) or H.shape != (3, 6) or R.shape != (3, 3):
            raise ShapeError(
                f"update needs z (3,), H (3, 6), R (3, 3); got {z.shape}, {H.shape}, {R.shape}"
            )
        P = self._P + self._Q
        y = z - H @ self._x
        S = H @ P @ H.T + R
        S = 0.5 * (S + S.T)
        try:
            cho = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise np.linalg.LinAlgError("innovation covariance is not positive definite") from None
        u = np.linalg.solve(cho, y)
        if float(u @ u) > self.gate_chi2:
            self._P = P  # time still passed
            self.n_gated += 1
            return False
        K = np.linalg.solve(S, H @ P).T  # P H^T S^-1 (S and P symmetric)
        x = self._x + K @ y
        A = np.eye(6) - K @ H
        P = A @ P @ A.T + K @ R @ K.T  # Joseph form: stays symmetric PD under round-off
        self._P = 0.5 * (P + P.T)
        low = x < self.min_length_m
        if low.any():
            x[low] = self.min_length_m
            self.n_clamped += 1
        self._x = x
        self.n_updates += 1
        return True


# --------------------------------------------------------------------------------------------
# the calibration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SegmentCalibration:
    """Result of the segment-length calibration.

    Attributes
    ----------
    lengths : SegmentLengths
        Final estimate, m.
    std_m : ndarray, shape (6,), m
        Standard deviation per segment, ``sqrt(diag P)``.
    covariance : ndarray, shape (6, 6), m²
        Final covariance P.
    n_updates : int
        Accepted updates.
    n_gated : int
        Measurements rejected by the Mahalanobis gate.
    n_measurements : int
        Measurements offered to the filter (until it stopped or ran out).
    n_available : int
        Measurements available in the input.
    lag_s : float, s
        Camera latency relative to the IMUs used to assemble the measurements.
    prior : SegmentPrior
    max_updates : int
        The filter's update budget.
    updates : ndarray, shape (K,), int
        History: update count after each accepted update, starting with 0 (the prior).
    mean_history : ndarray, shape (K, 6), m
        Estimate after each entry of ``updates``.
    std_history : ndarray, shape (K, 6), m
        Standard deviation after each entry of ``updates``.
    """

    lengths: SegmentLengths
    std_m: FloatArray
    covariance: FloatArray
    n_updates: int
    n_gated: int
    n_measurements: int
    n_available: int
    lag_s: float
    prior: SegmentPrior
    max_updates: int
    updates: np.ndarray
    mean_history: FloatArray
    std_history: FloatArray

    @property
    def converged(self) -> bool:
        """Whether the filter reached its update budget (``max_updates``)."""
        return self.n_updates >= self.max_updates

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (lengths and σ by segment name, the history as lists)."""
        return {
            "lengths_m": self.lengths.as_dict(),
            "std_m": dict(zip(SEGMENT_NAMES, self.std_m.tolist(), strict=True)),
            "covariance_m2": self.covariance.tolist(),
            "n_updates": self.n_updates,
            "n_gated": self.n_gated,
            "n_measurements": self.n_measurements,
            "n_available": self.n_available,
            "lag_s": self.lag_s,
            "prior": self.prior.to_dict(),
            "max_updates": self.max_updates,
            "history": {
                "updates": self.updates.tolist(),
                "mean_m": self.mean_history.tolist(),
                "std_m": self.std_history.tolist(),
            },
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SegmentCalibration:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        CalibrationError
            If a field is missing or malformed.
        """
        try:
            hist = d["history"]
            return cls(
                lengths=SegmentLengths(**{n: d["lengths_m"][n] for n in SEGMENT_NAMES}),
                std_m=np.array([d["std_m"][n] for n in SEGMENT_NAMES], dtype=np.float64),
                covariance=np.asarray(d["covariance_m2"], dtype=np.float64).reshape(6, 6),
                n_updates=int(d["n_updates"]),
                n_gated=int(d["n_gated"]),
                n_measurements=int(d["n_measurements"]),
                n_available=int(d["n_available"]),
                lag_s=float(d["lag_s"]),
                prior=SegmentPrior.from_dict(d["prior"]),
                max_updates=int(d["max_updates"]),
                updates=np.asarray(hist["updates"], dtype=np.int64),
                mean_history=np.asarray(hist["mean_m"], dtype=np.float64).reshape(-1, 6),
                std_history=np.asarray(hist["std_m"], dtype=np.float64).reshape(-1, 6),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"segment calibration record is incomplete: {exc}") from None


def calibrate_segments(
    measurements: SegmentMeasurements,
    prior: SegmentPrior,
    *,
    max_updates: int = 1000,
    noise: WristNoise | None = None,
    process_std_m: float = 1e-5,
    gate_chi2: float = GATE_CHI2_3DOF_999,
) -> SegmentCalibration:
    """Run the segment filter over the measurements in time order (Sec. 5.3.2).

    Parameters
    ----------
    measurements : SegmentMeasurements
    prior : SegmentPrior
        Population ratios × height, or a manual measurement.
    max_updates : int
        The filter stops after this many accepted updates (the paper's 1,000).
    noise : WristNoise, optional
        Measurement noise model (σ per camera axis, scaled by 1/α).
    process_std_m : float, m
        Random walk of the lengths per update.
    gate_chi2 : float
        Mahalanobis gate.

    Returns
    -------
    SegmentCalibration

    Raises
    ------
    CalibrationError
        If there is no measurement, or every measurement was gated out.
    """
    n_avail = len(measurements)
    if n_avail == 0:
        raise CalibrationError(
            "the hand was never in view: no wrist measurement for the segment lengths"
        )
    noise = noise or WristNoise()
    kf = SegmentFilter(
        prior.mean,
        prior.covariance,
        process_std_m=process_std_m,
        gate_chi2=gate_chi2,
        max_updates=max_updates,
    )
    order = np.argsort(measurements.t_ns, kind="stable")
    covs = noise.covariance(measurements.alpha_wrist)
    updates = [0]
    means = [kf.mean]
    stds = [kf.std]
    offered = 0
    for i in order:
        if kf.done:
            break
        offered += 1
        if kf.update(measurements.z_Sc[i], measurements.H[i], covs[i]):
            updates.append(kf.n_updates)
            means.append(kf.mean)
            stds.append(kf.std)
    if kf.n_updates == 0:
        raise CalibrationError(
            f"all {offered} wrist measurements were rejected by the filter's gate (χ² > "
            f"{gate_chi2:.1f}): the IMU chain does not explain the camera's wrist positions "
            "(wrong mountings, camera-to-IMU rotation or lag?)"
        )
    return SegmentCalibration(
        lengths=SegmentLengths.from_array(kf.mean),
        std_m=kf.std,
        covariance=kf.covariance,
        n_updates=kf.n_updates,
        n_gated=kf.n_gated,
        n_measurements=offered,
        n_available=n_avail,
        lag_s=measurements.lag_s,
        prior=prior,
        max_updates=int(max_updates),
        updates=np.asarray(updates, dtype=np.int64),
        mean_history=np.asarray(means),
        std_history=np.asarray(stds),
    )
