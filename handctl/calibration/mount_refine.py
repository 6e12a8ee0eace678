"""Joint refinement of the segment lengths, the arm IMU mountings and the IMU headings.

Beyond the paper. The segment filter (:mod:`handctl.calibration.segments`) takes every body
frame's orientation as exact; two rig errors make that untrue, and both move the wrist the
chain predicts by a centimetre or more, which the linear filter turns into length bias:

* **N-pose mounting errors** (Eq. 9): the user's natural deviation from the ideal N-pose (a few
  degrees per axis) stays in ``R_B_S`` as a constant body-fixed rotation, tilting each arm
  segment's direction;
* **IMU heading offsets**: each consumer IMU's magnetometer-referenced heading is off by about a
  degree, differently for each (roll and pitch are pinned by gravity). A relative heading error
  between the head IMU and an arm IMU turns the arm about the vertical as seen by the camera:
  1.5° on a 0.6 m arm is 15 mm at the wrist. Eq. 9 cannot remove it (the segments' long axes are
  vertical in the N-pose, so a heading error leaves them unchanged there).

:func:`refine_mounts` fits, by robust nonlinear least squares (scipy ``least_squares``,
``soft_l1`` loss), the six lengths together with

* small rotation-vector corrections ``ε`` of the upper-arm, forearm and head mountings,
  ``R_G_B = R_G_S R_B_S^T Exp(ε)`` (body-fixed, right side);
* heading offsets ``δ`` about G's vertical of the upper-arm IMU, forearm IMU and the trunk
  measurement relative to the head IMU, ``R_G_B = Rz(δ) R_G_S R_B_S^T`` (global, left side); the
  head IMU is the reference (a heading common to every sensor does not change what the camera
  sees),

with Gaussian priors on every parameter (lengths: the segment prior; corrections: the N-pose
uncertainty; headings: the IMU heading accuracy) so that combinations the data cannot see stay
at their prior instead of wandering. The posterior standard deviation of each parameter against
its prior says how much of it the data observed.

**Headings that move.** A BNO055's fused heading is not constant over a take: it follows the
gyro while the sensor turns (with a gain error) and magnetic disturbances pull it for seconds
(``handctl/sim/imu_model.py`` cites what users measure). One constant ``δ`` per IMU then leaves
the rest in the lengths: on simulated 40 s ``protocol`` takes of the ``measured`` IMU model the
refined lengths were 7-24 mm off (mean absolute error per user, 12 mm over eval-2600..2604),
against 2 mm with the heading errors removed from the readings and the same with only each
IMU's mean heading error removed. So each ``δ`` is piecewise linear in time, with knots every
:data:`HEADING_KNOT_S` and a random-walk prior between knots
(:data:`HEADING_WALK_DEG_PER_SQRT_S`): 3.5 mm on the same takes (``heading_knot_s=None`` gives
the constant headings).

**The elbow hinge.** The wrist positions cannot see the rotation of an arm segment about its own
long axis (y): it leaves the segment's direction unchanged. The elbow can: it is a 1-DoF hinge
(:func:`handctl.body.skeleton.elbow_rotation`, ``R_Bu_Bf = Rx(flexion) Ry(-pronation)``), so the
upper arm's x axis (the flexion axis) stays perpendicular to the forearm's long axis in every
pose, ``x_Bu · y_Bf = R_Bu_Bf[0, 1] = 0``. With

    R_Bu_Bf(t) = (Rz(δu) R_G_Su(t) R_Bu_Su^T Exp(εu))^T Rz(δf) R_G_Sf(t) R_Bf_Sf^T Exp(εf)

a correction ``εu`` changes this element by ``εu_z cos(flexion) - εu_y sin(flexion)``: over a
take with varied elbow flexion the hinge fixes the upper arm's twist ``εu_y`` (and the tilt
``εu_z``); on the forearm it sees ``εf_x, εf_z`` (through the pronation) and the relative heading
``δf - δu``. The forearm's own twist is invisible to it (it is the pronation itself); the wrist
term below sees it. The hinge uses the two arm IMUs only, so every phase of the take serves, the
camera frames or not (:func:`hinge_times` picks the samples).

**The wrist.** The forearm's twist can be seen where the camera sees the hand: the wrist is a
2-DoF joint (:func:`handctl.body.skeleton.wrist_rotation`, ``R_Bf_H = Rz(flexion)
Rx(deviation)``; the forearm's twist is the pronation, in the elbow), so the hand's dorsal axis
stays perpendicular to the forearm's z axis in every pose, ``z_Bf · x_H = R_Bf_H[2, 0] = 0``.
With the hand frame from the depth joints (:func:`handctl.body.hand.hand_frame_from_joints`,
:attr:`SegmentMeasurements.x_H_Sc`) put in G through the head IMU and the camera,

    z_Bf(t) · R_G_Sh(t) R_Sh_Sc x_H_Sc(t),   R_G_Bf = Rz(δf) R_G_Sf R_Bf_Sf^T Exp(εf),

a twist ``εf_y`` changes this by about ``εf_y cos(flexion)``: the wrist fixes the forearm's
twist, which the wrist positions and the hinge leave at its prior (on simulated takes the
N-pose's forearm twist error, 2-6°, is most of its mounting error). It also sees ``εf_x`` and
the forearm heading. Not in the paper, whose forearm IMU mounting is Eq. 9's alone.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from handctl.body.skeleton import SEGMENT_NAMES, SegmentLengths, measurement_matrix
from handctl.calibration.heading_knots import (
    HEADING_KNOT_S,
    HEADING_WALK_DEG_PER_SQRT_S,
    knot_times,
    knot_weights,
    walk_std_rad,
)
from handctl.calibration.segments import (
    CHAIN_LOCATIONS,
    ORIENTATION_SMOOTHING_S,
    SegmentMeasurements,
    SegmentPrior,
    WristNoise,
    smooth_orientations,
)
from handctl.calibration.streams import ImuTrack
from handctl.errors import CalibrationError
from handctl.geometry.checks import FloatArray, check_rotation_matrix
from handctl.geometry.rotations import rotation_from_rotvec, rotation_z

#: Mountings corrected, in parameter order.
MOUNT_KEYS: tuple[str, ...] = ("upper_arm", "forearm", "head")
#: Heading offsets fitted (relative to the head IMU), in parameter order.
HEADING_KEYS: tuple[str, ...] = ("upper_arm", "forearm", "trunk")

_N_LEN = 6
_N_FIXED = _N_LEN + 3 * len(MOUNT_KEYS)

#: σ of one hinge residual ``x_Bu · y_Bf`` (the sine of the forearm axis's departure from the
#: plane normal to the flexion axis), rad: 1°. What the residual sees: each arm IMU's white
#: orientation noise (BNO055 0.5° per axis per sample, 0.17° after the 9-sample smoothing; about
#: 0.25° for the pair), the slow heading random walk between the two IMUs (about 0.4° over a
#: minute), the two IMUs' time misalignment in fast motion, and for a real arm the elbow's
#: departure from an ideal hinge. 1° is three to four times the residual left after the fit on
#: simulated 60 s protocol takes (0.26-0.31° RMS), a margin like the one
#: :class:`~handctl.calibration.segments.WristNoise` leaves the wrist positions, so neither
#: term drowns the other. On those takes the upper arm's twist comes out with a posterior σ of
#: 0.3-0.5° (``observed`` 0.82-0.89): what limits it is its trade-off against the forearm's tilt
#: and the arm IMUs' relative heading over the flexion range the take covers, not this σ.
HINGE_STD_DEG = 1.0
#: Rate of the hinge samples, Hz. The smoothed orientations' noise is independent between
#: samples 0.1 s apart; faster sampling would mostly repeat the same pose.
HINGE_RATE_HZ = 10.0
#: A hinge sample is used only once an arm IMU has turned by this much since the last used one,
#: deg. It thins out still holds (the N-pose, where the flexion is constant and every sample
#: repeats one constraint with correlated errors) to a sample or two, without the gyros.
HINGE_MIN_TURN_DEG = 2.0
#: σ of one wrist residual ``z_Bf · x_H`` (the sine of the hand's dorsal axis's departure from
#: the plane normal to the forearm's z axis), rad: 3°. What the residual sees: the depth
#: network's hand frame (on a simulated held-out take, 1.6° per frame about the hand's distal
#: axis, no mean), the head and forearm IMUs' orientation noise, and for a real hand the
#: wrist's departure from a 2-DoF joint (a few degrees of passive axial play) and the forearm
#: IMU's strap turning on the skin with the pronation. About twice the simulated network's
#: spread; with the ``soft_l1`` loss a frame whose hand frame is wrong counts little.
WRIST_STD_DEG = 3.0


_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class MountRefinement:
    """Result of :func:`refine_mounts`.

    Attributes
    ----------
    lengths : SegmentLengths
        Refined segment lengths, m.
    std_m : ndarray, shape (6,), m
        Their posterior standard deviations (Gauss-Newton, at the solution).
    mounts : dict of str to ndarray, shape (3, 3)
        Corrected mountings ``R_B_S`` (``head``, ``upper_arm``, ``forearm``).
    corrections_deg : dict of str to ndarray, shape (3,), deg
        The body-fixed corrections ``ε`` applied (rotation vector in the body frame).
    headings_deg : dict of str to float, deg
        Heading offsets ``δ`` about G's vertical relative to the head IMU (``upper_arm``,
        ``forearm``, ``trunk``); applied as ``Rz(δ)`` on the left of ``R_G_B``. With heading
        knots, their mean over the knots.
    observed : dict of str to ndarray
        Per parameter, ``1 - posterior σ / prior σ`` in [0, 1]: 0 means the data said nothing
        (the prior holds it), 1 that the data fixed it. Keys ``"lengths"`` (6,), each mount
        (3,), ``"headings"`` (3,).
    rms_before_m, rms_after_m : float, m
        RMS wrist residual of the start and of the solution.
    n_frames : int
        Measurements used.
    n_hinge : int
        Elbow-hinge samples used (0: the hinge term was off).
    hinge_rms_before_deg, hinge_rms_after_deg : float, deg
        RMS departure of the forearm's long axis from the plane normal to the upper arm's
        flexion axis, at the start and at the solution (NaN without hinge samples).
    n_wrist : int
        Wrist residuals used (0: the wrist term was off or no frame had a hand frame).
    wrist_rms_before_deg, wrist_rms_after_deg : float, deg
        RMS departure of the hand's dorsal axis from the plane normal to the forearm's z axis,
        at the start and at the solution (NaN without wrist residuals).
    heading_knots_ns : ndarray, shape (K,), int64
        Times of the heading knots, ns (K = 1: one constant heading per IMU).
    heading_track_deg : ndarray, shape (K, 3), deg
        The headings at the knots, columns in :data:`HEADING_KEYS` order (linear in between).
    """

    lengths: SegmentLengths
    std_m: FloatArray
    mounts: dict[str, FloatArray]
    corrections_deg: dict[str, FloatArray]
    headings_deg: dict[str, float]
    observed: dict[str, FloatArray]
    rms_before_m: float
    rms_after_m: float
    n_frames: int
    n_hinge: int = 0
    hinge_rms_before_deg: float = math.nan
    hinge_rms_after_deg: float = math.nan
    n_wrist: int = 0
    wrist_rms_before_deg: float = math.nan
    wrist_rms_after_deg: float = math.nan
    heading_knots_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    heading_track_deg: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {
            "lengths_m": self.lengths.as_dict(),
            "std_m": dict(zip(SEGMENT_NAMES, self.std_m.tolist(), strict=True)),
            "mounts_R_B_S": {k: v.tolist() for k, v in self.mounts.items()},
            "corrections_deg": {k: v.tolist() for k, v in self.corrections_deg.items()},
            "headings_deg": dict(self.headings_deg),
            "observed": {k: v.tolist() for k, v in self.observed.items()},
            "rms_before_m": self.rms_before_m,
            "rms_after_m": self.rms_after_m,
            "n_frames": self.n_frames,
            "n_hinge": self.n_hinge,
            **(
                {
                    "hinge_rms_before_deg": self.hinge_rms_before_deg,
                    "hinge_rms_after_deg": self.hinge_rms_after_deg,
                }
                if self.n_hinge
                else {}
            ),
            **(
                {
                    "n_wrist": self.n_wrist,
                    "wrist_rms_before_deg": self.wrist_rms_before_deg,
                    "wrist_rms_after_deg": self.wrist_rms_after_deg,
                }
                if self.n_wrist
                else {}
            ),
        }


def _unpack(p: FloatArray) -> tuple[FloatArray, dict[str, FloatArray], dict[str, FloatArray]]:
    """Lengths (6,), mounting corrections (3,) per key, heading knots (K,) per key."""
    eps = {k: p[_N_LEN + 3 * i : _N_LEN + 3 * i + 3] for i, k in enumerate(MOUNT_KEYS)}
    knots = p[_N_FIXED:].reshape(-1, len(HEADING_KEYS))
    head = {k: knots[:, i] for i, k in enumerate(HEADING_KEYS)}
    return p[:_N_LEN], eps, head


class _Chain:
    """The wrist the chain predicts for parameters p, vectorised over the frames."""

    def __init__(
        self,
        R_G_S: Mapping[str, FloatArray],
        mounts: Mapping[str, FloatArray],
        R_Sh_Sc: FloatArray,
        R_G_Bt: FloatArray,
        weights: FloatArray,
    ) -> None:
        self.R_Sc_G = np.swapaxes(R_G_S["head"] @ R_Sh_Sc, -1, -2)
        self.R_G_B0 = {loc: R_G_S[loc] @ mounts[loc].T for loc in CHAIN_LOCATIONS}
        self.R_G_Bt0 = R_G_Bt
        self.W = weights  # (N, K): heading knots to frames

    def H(self, p: FloatArray) -> FloatArray:
        _, eps, knots = _unpack(p)
        head = {k: self.W @ v for k, v in knots.items()}
        R_G_Bh = self.R_G_B0["head"] @ rotation_from_rotvec(eps["head"])
        R_G_Bu = (
            rotation_z(head["upper_arm"])
            @ self.R_G_B0["upper_arm"]
            @ rotation_from_rotvec(eps["upper_arm"])
        )
        R_G_Bf = (
            rotation_z(head["forearm"])
            @ self.R_G_B0["forearm"]
            @ rotation_from_rotvec(eps["forearm"])
        )
        R_G_Bt = rotation_z(head["trunk"]) @ self.R_G_Bt0
        return measurement_matrix(self.R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf)

    def predict(self, p: FloatArray) -> FloatArray:
        return np.einsum("nij,j->ni", self.H(p), p[:_N_LEN])


class _Hinge:
    """The elbow-hinge residual ``x_Bu · y_Bf`` for parameters p, vectorised over samples."""

    def __init__(
        self,
        R_G_Su: FloatArray,
        R_G_Sf: FloatArray,
        mounts: Mapping[str, FloatArray],
        weights: FloatArray,
    ) -> None:
        self.R_G_Bu0 = R_G_Su @ mounts["upper_arm"].T
        self.R_G_Bf0 = R_G_Sf @ mounts["forearm"].T
        self.W = weights  # (M, K): heading knots to samples

    def __len__(self) -> int:
        return int(self.R_G_Bu0.shape[0])

    def residual(self, p: FloatArray) -> FloatArray:
        _, eps, knots = _unpack(p)
        # x of Bu and y of Bf in G; Exp(ε) acts on the body axis before the frame turns it.
        x_u = self.R_G_Bu0 @ (rotation_from_rotvec(eps["upper_arm"]) @ _X)
        y_f = self.R_G_Bf0 @ (rotation_from_rotvec(eps["forearm"]) @ _Y)
        # Only the relative heading of the two arm IMUs changes the product.
        rel = rotation_z(self.W @ (knots["forearm"] - knots["upper_arm"]))
        return np.einsum("ni,ni->n", x_u, np.einsum("nij,nj->ni", rel, y_f))


class _Wrist:
    """The wrist residual ``z_Bf · x_H`` for parameters p, over the frames with a hand frame."""

    def __init__(self, chain: _Chain, rows: np.ndarray, x_H_Sc: FloatArray) -> None:
        # x_H in G through the head IMU and the camera (the heading reference: no δ).
        self.x_G = np.einsum("nji,nj->ni", chain.R_Sc_G[rows], x_H_Sc)
        self.R_G_Bf0 = chain.R_G_B0["forearm"][rows]
        self.W = chain.W[rows]

    def __len__(self) -> int:
        return int(self.x_G.shape[0])

    def residual(self, p: FloatArray) -> FloatArray:
        _, eps, knots = _unpack(p)
        z_f = self.R_G_Bf0 @ (rotation_from_rotvec(eps["forearm"]) @ _Z)
        turn = rotation_z(self.W @ knots["forearm"])
        return np.einsum("ni,ni->n", np.einsum("nij,nj->ni", turn, z_f), self.x_G)


def hinge_times(
    upper_arm: ImuTrack,
    forearm: ImuTrack,
    *,
    rate_hz: float = HINGE_RATE_HZ,
    min_turn_deg: float = HINGE_MIN_TURN_DEG,
) -> np.ndarray:
    """Host times at which to evaluate the elbow-hinge constraint.

    A grid at ``rate_hz`` over the time both arm IMUs cover, thinned so that a sample is kept
    only when the upper-arm or the forearm IMU has turned by at least ``min_turn_deg`` since the
    last kept one: a still hold (the N-pose) contributes one or two samples instead of a
    run of repeats of the same constraint.

    Parameters
    ----------
    upper_arm, forearm : ImuTrack
        The arm IMUs (orientations as recorded; the caller smooths them if wanted).
    rate_hz : float, Hz
    min_turn_deg : float, deg
        0 keeps the whole grid.

    Returns
    -------
    ndarray, shape (M,), int64
        Host log times, ns, increasing (empty when the tracks do not overlap).

    Raises
    ------
    ValueError
        A non-positive rate or a negative turn.
    """
    if not (rate_hz > 0 and min_turn_deg >= 0):
        raise ValueError("hinge rate_hz must be > 0 and min_turn_deg >= 0")
    t0 = max(int(upper_arm.t_ns[0]), int(forearm.t_ns[0]))
    t1 = min(int(upper_arm.t_ns[-1]), int(forearm.t_ns[-1]))
    if t1 <= t0:
        return np.zeros(0, dtype=np.int64)
    t = np.arange(t0, t1 + 1, round(1e9 / rate_hz), dtype=np.int64)
    if min_turn_deg == 0 or t.shape[0] == 0:
        return t
    qs = [track.quaternion_at(t) for track in (upper_arm, forearm)]
    cos_half = math.cos(0.5 * math.radians(min_turn_deg))
    keep = np.zeros(t.shape[0], dtype=bool)
    last = 0
    keep[0] = True
    for i in range(1, t.shape[0]):
        # |q_last · q_i| = cos(angle / 2) of the turn between the two samples.
        if any(abs(float(q[last] @ q[i])) < cos_half for q in qs):
            keep[i] = True
            last = i
    return t[keep]


def refine_mounts(
    measurements: SegmentMeasurements,
    imus: Mapping[str, ImuTrack],
    mounts: Mapping[str, ArrayLike],
    R_Sh_Sc: ArrayLike,
    R_G_Bt: ArrayLike,
    start: SegmentLengths,
    prior: SegmentPrior,
    *,
    noise: WristNoise | None = None,
    mount_std_deg: float = 3.0,
    heading_std_deg: float = 2.0,
    heading_knot_s: float | None = HEADING_KNOT_S,
    heading_walk_deg_per_sqrt_s: float = HEADING_WALK_DEG_PER_SQRT_S,
    max_frames: int = 3000,
    smooth_s: float = ORIENTATION_SMOOTHING_S,
    hinge: bool = True,
    hinge_std_deg: float = HINGE_STD_DEG,
    hinge_rate_hz: float = HINGE_RATE_HZ,
    hinge_min_turn_deg: float = HINGE_MIN_TURN_DEG,
    wrist: bool = True,
    wrist_std_deg: float = WRIST_STD_DEG,
) -> MountRefinement:
    """Refine lengths, mountings and IMU headings jointly from the wrist measurements and the
    elbow hinge.

    Parameters
    ----------
    measurements : SegmentMeasurements
        As assembled for the filter (their ``t_ns`` are the capture times on the IMU clock).
    imus : mapping of str to ImuTrack
        ``head``, ``upper_arm``, ``forearm``.
    mounts : mapping of str to array_like, shape (3, 3)
        Mountings ``R_B_S`` to correct (N-pose step).
    R_Sh_Sc, R_G_Bt : array_like, shape (3, 3)
        Camera to head IMU; trunk to global.
    start : SegmentLengths
        Starting lengths (the filter's result), m.
    prior : SegmentPrior
        The lengths' prior (the filter's), used as a regulariser.
    noise : WristNoise, optional
        Measurement σ per frame (from α).
    mount_std_deg : float, deg
        Prior σ per axis of the mounting corrections (the N-pose deviation plus margin).
    heading_std_deg : float, deg
        Prior σ of each relative heading offset (at the first knot).
    heading_knot_s : float or None, s
        Spacing of the heading knots (:data:`HEADING_KNOT_S`); None: one constant heading per
        IMU over the take.
    heading_walk_deg_per_sqrt_s : float, deg/√s
        Prior σ of the heading change between knots per √s of their spacing
        (:data:`HEADING_WALK_DEG_PER_SQRT_S`).
    max_frames : int
        Use at most this many measurements, evenly spread (keeps the fit fast).
    smooth_s : float, s
        IMU orientation smoothing, as for the measurements.
    hinge : bool
        Add the elbow-hinge residuals (see the module docstring); without them the upper arm's
        twist about its own axis stays at its prior.
    hinge_std_deg : float, deg
        σ of one hinge residual (:data:`HINGE_STD_DEG`).
    hinge_rate_hz, hinge_min_turn_deg : float
        Hinge sampling (:func:`hinge_times`) over the whole time the arm IMUs cover.
    wrist : bool
        Add the wrist residuals of the frames with a hand frame
        (:attr:`~handctl.calibration.segments.SegmentMeasurements.x_H_Sc`; see the module
        docstring); without them the forearm's twist stays at its prior.
    wrist_std_deg : float, deg
        σ of one wrist residual (:data:`WRIST_STD_DEG`).

    Returns
    -------
    MountRefinement

    Raises
    ------
    CalibrationError
        With fewer than 30 measurements (too few for 21 parameters), or if the fit fails.
    """
    from scipy.optimize import least_squares

    n_all = len(measurements)
    if n_all < 30:
        raise CalibrationError(
            f"mount refinement needs at least 30 wrist measurements, got {n_all}"
        )
    if not (
        mount_std_deg > 0
        and heading_std_deg > 0
        and max_frames >= 30
        and hinge_std_deg > 0
        and wrist_std_deg > 0
    ):
        raise ValueError(
            "mount_std_deg, heading_std_deg, hinge_std_deg, wrist_std_deg must be > 0 and "
            "max_frames >= 30"
        )
    if not ((heading_knot_s is None or heading_knot_s > 0) and heading_walk_deg_per_sqrt_s > 0):
        raise ValueError("heading_knot_s must be None or > 0, heading_walk_deg_per_sqrt_s > 0")
    idx = np.unique(np.linspace(0, n_all - 1, min(n_all, max_frames)).round().astype(int))
    m = measurements.select(idx)
    R_B_S = {
        loc: check_rotation_matrix(mounts[loc], f"mounting of {loc}", atol=1e-4)
        for loc in CHAIN_LOCATIONS
    }
    missing = [loc for loc in CHAIN_LOCATIONS if loc not in imus or loc not in mounts]
    if missing:
        raise CalibrationError(f"mount refinement needs the IMU and mounting of {missing}")
    smoothed = {loc: smooth_orientations(imus[loc], smooth_s) for loc in CHAIN_LOCATIONS}
    R_G_S = {loc: np.asarray(smoothed[loc].rotation_at(m.t_ns)) for loc in CHAIN_LOCATIONS}
    t_span = (int(m.t_ns.min()), int(m.t_ns.max()))
    hinge_t = np.zeros(0, dtype=np.int64)
    if hinge:
        hinge_t = hinge_times(
            smoothed["upper_arm"],
            smoothed["forearm"],
            rate_hz=hinge_rate_hz,
            min_turn_deg=hinge_min_turn_deg,
        )
        if hinge_t.shape[0]:
            t_span = (min(t_span[0], int(hinge_t[0])), max(t_span[1], int(hinge_t[-1])))
    knots_ns = knot_times(t_span, heading_knot_s)
    n_knots = knots_ns.shape[0]
    chain = _Chain(
        R_G_S,
        R_B_S,
        check_rotation_matrix(R_Sh_Sc, "R_Sh_Sc", atol=1e-4),
        check_rotation_matrix(R_G_Bt, "R_G_Bt", atol=1e-4),
        knot_weights(m.t_ns, knots_ns),
    )
    sigma = np.sqrt(np.diagonal((noise or WristNoise()).covariance(m.alpha_wrist), 0, 1, 2))
    elbow: _Hinge | None = None
    if hinge_t.shape[0]:
        elbow = _Hinge(
            np.asarray(smoothed["upper_arm"].rotation_at(hinge_t)),
            np.asarray(smoothed["forearm"].rotation_at(hinge_t)),
            R_B_S,
            knot_weights(hinge_t, knots_ns),
        )
    sigma_hinge = math.radians(hinge_std_deg)
    hand: _Wrist | None = None
    if wrist and m.x_H_Sc is not None:
        rows = np.flatnonzero(np.all(np.isfinite(m.x_H_Sc), axis=1))
        if rows.shape[0]:
            hand = _Wrist(chain, rows, m.x_H_Sc[rows])
    sigma_wrist = math.radians(wrist_std_deg)
    n_params = _N_FIXED + n_knots * len(HEADING_KEYS)
    prior_mean = np.concatenate([prior.mean.as_array(), np.zeros(n_params - _N_LEN)])
    # Lengths, corrections and the first knot's headings: their priors; each later knot: a
    # random-walk step from the one before.
    prior_std = np.concatenate(
        [
            prior.std_m,
            np.full(3 * len(MOUNT_KEYS), math.radians(mount_std_deg)),
            np.full(len(HEADING_KEYS), math.radians(heading_std_deg)),
        ]
    )
    walk_std = walk_std_rad(knots_ns, heading_walk_deg_per_sqrt_s)
    n_head = len(HEADING_KEYS)

    def residuals(p: FloatArray) -> FloatArray:
        r = ((chain.predict(p) - m.z_Sc) / sigma).reshape(-1)
        steps = np.diff(p[_N_FIXED:].reshape(n_knots, n_head), axis=0).reshape(-1) / walk_std
        first = p[: _N_FIXED + n_head]
        parts = [r, (first - prior_mean[: _N_FIXED + n_head]) / prior_std, steps]
        if elbow is not None:
            parts.append(elbow.residual(p) / sigma_hinge)
        if hand is not None:
            parts.append(hand.residual(p) / sigma_wrist)
        return np.concatenate(parts)

    def rms_deg(term: _Hinge | _Wrist | None, p: FloatArray) -> float:
        if term is None:
            return math.nan
        angle = np.arcsin(np.clip(term.residual(p), -1.0, 1.0))
        return math.degrees(float(np.sqrt(np.mean(angle**2))))

    p0 = np.concatenate([start.as_array(), np.zeros(n_params - _N_LEN)])
    x_scale = np.concatenate(
        [prior_std, np.full((n_knots - 1) * n_head, math.radians(heading_std_deg))]
    )
    rms_before = float(np.sqrt(np.mean((chain.predict(p0) - m.z_Sc) ** 2)))
    sol = least_squares(
        residuals,
        p0,
        loss="soft_l1",
        f_scale=3.0,
        x_scale=x_scale,
        method="trf",
        diff_step=1e-6,
    )
    if not sol.success or not np.all(np.isfinite(sol.x)):
        raise CalibrationError(f"mount refinement did not converge: {sol.message}")
    p = sol.x
    if np.any(p[:_N_LEN] <= 0):
        raise CalibrationError("mount refinement gave a non-positive segment length")
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        raise CalibrationError("mount refinement: singular normal equations") from None
    post_std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    # Each knot's heading against the heading prior (a knot's own prior is wider: the walk).
    observed = np.clip(1.0 - post_std / x_scale, 0.0, 1.0)
    lengths, eps, knots = _unpack(p)
    # R_G_B = R_G_S R_B_S^T Exp(ε) = R_G_S (Exp(-ε) R_B_S)^T: the corrected mounting.
    new_mounts = {loc: rotation_from_rotvec(-eps[loc]) @ R_B_S[loc] for loc in MOUNT_KEYS}
    obs = {"lengths": observed[:_N_LEN]}
    for i, k in enumerate(MOUNT_KEYS):
        obs[k] = observed[_N_LEN + 3 * i : _N_LEN + 3 * i + 3]
    obs["headings"] = observed[_N_FIXED:].reshape(n_knots, n_head).mean(axis=0)
    return MountRefinement(
        lengths=SegmentLengths.from_array(lengths),
        std_m=post_std[:_N_LEN],
        mounts=new_mounts,
        corrections_deg={k: np.degrees(v) for k, v in eps.items()},
        headings_deg={k: math.degrees(float(v.mean())) for k, v in knots.items()},
        heading_knots_ns=knots_ns.round().astype(np.int64),
        heading_track_deg=np.degrees(p[_N_FIXED:].reshape(n_knots, n_head)),
        observed=obs,
        rms_before_m=rms_before,
        rms_after_m=float(np.sqrt(np.mean((chain.predict(p) - m.z_Sc) ** 2))),
        n_frames=len(m),
        n_hinge=0 if elbow is None else len(elbow),
        hinge_rms_before_deg=rms_deg(elbow, p0),
        hinge_rms_after_deg=rms_deg(elbow, p),
        n_wrist=0 if hand is None else len(hand),
        wrist_rms_before_deg=rms_deg(hand, p0),
        wrist_rms_after_deg=rms_deg(hand, p),
    )
