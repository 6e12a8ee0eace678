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
uncertainty; headings: the IMU heading accuracy) so that combinations the camera cannot see —
each arm segment's twist about its own axis, the split of the head's camera-to-neck vector into
l1 and l2 against a head pitch — stay at their prior instead of wandering. The posterior
standard deviation of each parameter against its prior says how much of it the data observed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from handctl.body.skeleton import SEGMENT_NAMES, SegmentLengths, measurement_matrix
from handctl.calibration.segments import (
    CHAIN_LOCATIONS,
    ORIENTATION_SMOOTHING_S,
    SegmentMeasurements,
    SegmentPrior,
    WristNoise,
    smooth_orientations,
)
from handctl.calibration.streams import ImuTrack
from handctl.errors import CalibrationError, ShapeError
from handctl.geometry.checks import FloatArray, check_rotation_matrix
from handctl.geometry.quaternions import matrix_from_quaternion, quaternion_from_rotvec
from handctl.geometry.rotations import rotation_z

#: Mountings corrected, in parameter order.
MOUNT_KEYS: tuple[str, ...] = ("upper_arm", "forearm", "head")
#: Heading offsets fitted (relative to the head IMU), in parameter order.
HEADING_KEYS: tuple[str, ...] = ("upper_arm", "forearm", "trunk")

_N_LEN = 6
_N_PARAMS = _N_LEN + 3 * len(MOUNT_KEYS) + len(HEADING_KEYS)


def _exp(v: FloatArray) -> FloatArray:
    return np.asarray(matrix_from_quaternion(quaternion_from_rotvec(v)))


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
        ``forearm``, ``trunk``); applied as ``Rz(δ)`` on the left of ``R_G_B``.
    observed : dict of str to ndarray
        Per parameter, ``1 - posterior σ / prior σ`` in [0, 1]: 0 means the data said nothing
        (the prior holds it), 1 that the data fixed it. Keys ``"lengths"`` (6,), each mount
        (3,), ``"headings"`` (3,).
    rms_before_m, rms_after_m : float, m
        RMS wrist residual of the start and of the solution.
    n_frames : int
        Measurements used.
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
        }


class _Chain:
    """The wrist the chain predicts for parameters p, vectorised over the frames."""

    def __init__(
        self,
        R_G_S: Mapping[str, FloatArray],
        mounts: Mapping[str, FloatArray],
        R_Sh_Sc: FloatArray,
        R_G_Bt: FloatArray,
    ) -> None:
        self.R_Sc_G = np.swapaxes(R_G_S["head"] @ R_Sh_Sc, -1, -2)
        self.R_G_B0 = {loc: R_G_S[loc] @ mounts[loc].T for loc in CHAIN_LOCATIONS}
        self.R_G_Bt0 = R_G_Bt

    @staticmethod
    def unpack(p: FloatArray) -> tuple[FloatArray, dict[str, FloatArray], dict[str, float]]:
        eps = {k: p[_N_LEN + 3 * i : _N_LEN + 3 * i + 3] for i, k in enumerate(MOUNT_KEYS)}
        off = _N_LEN + 3 * len(MOUNT_KEYS)
        head = {k: float(p[off + i]) for i, k in enumerate(HEADING_KEYS)}
        return p[:_N_LEN], eps, head

    def H(self, p: FloatArray) -> FloatArray:
        _, eps, head = self.unpack(p)
        R_G_Bh = self.R_G_B0["head"] @ _exp(eps["head"])
        R_G_Bu = rotation_z(head["upper_arm"]) @ self.R_G_B0["upper_arm"] @ _exp(eps["upper_arm"])
        R_G_Bf = rotation_z(head["forearm"]) @ self.R_G_B0["forearm"] @ _exp(eps["forearm"])
        R_G_Bt = rotation_z(head["trunk"]) @ self.R_G_Bt0
        return measurement_matrix(self.R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf)

    def predict(self, p: FloatArray) -> FloatArray:
        return np.einsum("nij,j->ni", self.H(p), p[:_N_LEN])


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
    max_frames: int = 3000,
    smooth_s: float = ORIENTATION_SMOOTHING_S,
) -> MountRefinement:
    """Refine lengths, mountings and IMU headings jointly from the wrist measurements.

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
        Prior σ of each relative heading offset.
    max_frames : int
        Use at most this many measurements, evenly spread (keeps the fit fast).
    smooth_s : float, s
        IMU orientation smoothing, as for the measurements.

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
    if not (mount_std_deg > 0 and heading_std_deg > 0 and max_frames >= 30):
        raise ShapeError("mount_std_deg, heading_std_deg must be > 0 and max_frames >= 30")
    idx = np.unique(np.linspace(0, n_all - 1, min(n_all, max_frames)).round().astype(int))
    m = measurements.select(idx)
    R_B_S = {
        loc: check_rotation_matrix(mounts[loc], f"mounting of {loc}", atol=1e-4)
        for loc in CHAIN_LOCATIONS
    }
    missing = [loc for loc in CHAIN_LOCATIONS if loc not in imus or loc not in mounts]
    if missing:
        raise CalibrationError(f"mount refinement needs the IMU and mounting of {missing}")
    R_G_S = {
        loc: np.asarray(smooth_orientations(imus[loc], smooth_s).rotation_at(m.t_ns))
        for loc in CHAIN_LOCATIONS
    }
    chain = _Chain(
        R_G_S,
        R_B_S,
        check_rotation_matrix(R_Sh_Sc, "R_Sh_Sc", atol=1e-4),
        check_rotation_matrix(R_G_Bt, "R_G_Bt", atol=1e-4),
    )
    sigma = np.sqrt(np.diagonal((noise or WristNoise()).covariance(m.alpha_wrist), 0, 1, 2))
    prior_mean = np.concatenate([prior.mean.as_array(), np.zeros(_N_PARAMS - _N_LEN)])
    prior_std = np.concatenate([
        prior.std_m,
        np.full(3 * len(MOUNT_KEYS), math.radians(mount_std_deg)),
        np.full(len(HEADING_KEYS), math.radians(heading_std_deg)),
    ])

    def residuals(p: FloatArray) -> FloatArray:
        r = ((chain.predict(p) - m.z_Sc) / sigma).reshape(-1)
        return np.concatenate([r, (p - prior_mean) / prior_std])

    p0 = np.concatenate([start.as_array(), np.zeros(_N_PARAMS - _N_LEN)])
    rms_before = float(np.sqrt(np.mean((chain.predict(p0) - m.z_Sc) ** 2)))
    sol = least_squares(
        residuals, p0, loss="soft_l1", f_scale=3.0, x_scale=prior_std, method="trf",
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
    observed = np.clip(1.0 - post_std / prior_std, 0.0, 1.0)
    lengths, eps, head = chain.unpack(p)
    # R_G_B = R_G_S R_B_S^T Exp(ε) = R_G_S (Exp(-ε) R_B_S)^T: the corrected mounting.
    new_mounts = {loc: _exp(-eps[loc]) @ R_B_S[loc] for loc in MOUNT_KEYS}
    obs = {"lengths": observed[:_N_LEN]}
    for i, k in enumerate(MOUNT_KEYS):
        obs[k] = observed[_N_LEN + 3 * i : _N_LEN + 3 * i + 3]
    obs["headings"] = observed[_N_LEN + 3 * len(MOUNT_KEYS) :]
    return MountRefinement(
        lengths=SegmentLengths.from_array(lengths),
        std_m=post_std[:_N_LEN],
        mounts=new_mounts,
        corrections_deg={k: np.degrees(v) for k, v in eps.items()},
        headings_deg={k: math.degrees(v) for k, v in head.items()},
        observed=obs,
        rms_before_m=rms_before,
        rms_after_m=float(np.sqrt(np.mean((chain.predict(p) - m.z_Sc) ** 2))),
        n_frames=len(m),
    )
