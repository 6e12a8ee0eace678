"""Camera-to-head-IMU rotation from an AprilTag board with its own IMU (paper Sec. 5.3.2).

The user holds the board (its IMU aligned with the grid, so the board-IMU frame is ``Sp``) in
front of the head camera and turns it through varied still views. Per view the camera gives the
board pose ``R_Sc_Sp`` (:func:`handctl.calibration.apriltag.board_pose`), the IMUs give
``R_G_Sh`` and ``R_G_Sp``. The paper's Eq. 15 then reads, per view,

    R_Sh_Sc = R_G_Sh^T @ R_G_Sp @ R_Sp_Sc.

Each BNO055 has its own heading offset about G's vertical (σ about 1°, plus a slow drift), so
Eq. 15 taken literally inherits the *relative* heading error of the two IMUs. Written with the
constant relative rotation ``Y`` between the two IMUs' global frames it is a hand-eye problem
on SO(3),

    A_i X = Y B_i,   A_i = R_G_Sh_i,   X = R_Sh_Sc,   B_i = R_G_Sp_i R_Sp_Sc_i,

solved here in closed form (quaternion stacking, smallest singular vector) and then refined by
nonlinear least squares with ``Y`` a rotation about the vertical (the physics of the heading
error) and a prior on that angle from the heading repeatability BNO055 users measure.
Departure from a constant ``Y``: a BNO055's fused heading drifts while it turns and is pulled
by magnetic disturbances, and the board turns a lot during the take, so the refinement lets the
angle vary over the take, ``Y_i = Rz(psi(t_i))`` piecewise linear in time with a random-walk
prior between knots (:mod:`handctl.calibration.heading_knots`, as the arm chain's refinement
does); on simulated takes under the ``measured`` IMU model a constant ``Y`` left ``X`` up to
4.6° off, the knots 0.1-0.2°. When the head barely
tilts between views the data cannot separate ``X``'s rotation about the vertical from the
relative heading; the prior then keeps the answer at the Eq. 15 value instead of letting it
wander, and the reported ``std_deg`` says how well each part is determined.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from handctl.calibration.apriltag import BoardSpec, BoardView, board_pose, detect_tags
from handctl.calibration.heading_knots import (
    HEADING_KNOT_S,
    HEADING_WALK_DEG_PER_SQRT_S,
    knot_times,
    knot_weights,
    walk_std_rad,
)
from handctl.calibration.npose import HEADING_STD_DEG, _moving_average, mean_rotation
from handctl.calibration.streams import ImuTrack, load_imu_tracks
from handctl.errors import CalibrationError, SessionFormatError
from handctl.geometry.camera import CameraIntrinsics
from handctl.geometry.quaternions import (
    matrix_from_quaternion,
    quaternion_canonical,
    quaternion_from_matrix,
    quaternion_slerp,
)
from handctl.geometry.rotations import (
    rotation_angle,
    rotation_from_rotvec,
    rotation_z,
    rotvec_from_rotation,
)
from handctl.session.reader import SessionReader
from handctl.session.samples import CameraInfoSample, ColorImage
from handctl.session.topics import COLOR_IMAGE, COLOR_INFO, DEPTH_INFO

__all__ = [
    "BOARD_STILL_THRESHOLD_RAD_S",
    "FRAME_DELAY_S",
    "CameraImuCalibration",
    "calibrate_camera_imu",
    "collect_board_views",
    "color_intrinsics",
    "eq15_literal",
    "hand_eye_closed_form",
]

BOARD_STILL_THRESHOLD_RAD_S = math.radians(3.0)
"""Smoothed board-gyro norm below which the board counts as held still, rad/s. At rest a
BNO055 reads its zero-rate offset (norm up to ~2 °/s) plus noise; the board turns between views
at 20-150 °/s."""

FRAME_DELAY_S = 0.023
"""How much later a colour frame is logged than an IMU reading taken at the same instant, s:
the camera's exposure-to-host latency (about 25 ms on a D435 over USB) minus the IMU's (about
2 ms over UART). The board is still in every view used, so an error of a few ms in this only
matters through the slow head motion."""

_SMOOTHING_S = 0.1


@dataclass(frozen=True, eq=False)
class CameraImuCalibration:
    """The camera-to-head-IMU rotation.

    Attributes
    ----------
    R_Sh_Sc : (3, 3) float64
        Camera frame to head-IMU frame.
    std_deg : float
        Total-angle standard deviation of ``R_Sh_Sc``, degrees.
    views_used : int
        Views that entered the solution.
    residual_deg : (views_used,) float64
        Per view, the angle by which the view disagrees with the solution, degrees.
    method : str
        ``"hand-eye"`` or ``"eq15"``.
    relative_heading_deg : float
        Estimated heading of the board IMU's global frame relative to the head IMU's, degrees
        (``R_Gh_Gp``), its mean over the views (0 for ``"eq15"``, which assumes it).
    std_axes_deg : (3,) float64
        Standard deviation of ``R_Sh_Sc`` per axis of the head-IMU frame, degrees.
    """

    R_Sh_Sc: np.ndarray
    std_deg: float
    views_used: int
    residual_deg: np.ndarray
    method: str
    relative_heading_deg: float = 0.0
    std_axes_deg: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-able form (quaternion w, x, y, z)."""
        return {
            "q_Sh_Sc": [
                float(v) for v in quaternion_canonical(quaternion_from_matrix(self.R_Sh_Sc))
            ],
            "std_deg": float(self.std_deg),
            "std_axes_deg": [float(v) for v in self.std_axes_deg],
            "views_used": int(self.views_used),
            "residual_deg": [float(v) for v in self.residual_deg],
            "method": self.method,
            "relative_heading_deg": float(self.relative_heading_deg),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraImuCalibration:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        CalibrationError
            Missing or malformed entries.
        """
        try:
            return cls(
                R_Sh_Sc=matrix_from_quaternion(np.asarray(d["q_Sh_Sc"], dtype=np.float64)),
                std_deg=float(d["std_deg"]),
                views_used=int(d["views_used"]),
                residual_deg=np.asarray(d["residual_deg"], dtype=np.float64),
                method=str(d["method"]),
                relative_heading_deg=float(d.get("relative_heading_deg", 0.0)),
                std_axes_deg=np.asarray(d.get("std_axes_deg", [0.0, 0.0, 0.0]), dtype=np.float64),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationError(f"bad camera-IMU calibration record: {exc}") from None


# ---------------------------------------------------------------------------------------------
# views from a session


def color_intrinsics(reader: SessionReader) -> tuple[CameraIntrinsics, np.ndarray]:
    """Intrinsics and distortion coefficients of the colour stream.

    ``/camera/color/camera_info`` when present, else the depth stream's (aligned streams).

    Raises
    ------
    CalibrationError
        Neither info topic holds a message.
    """
    topics = reader.topics()
    for topic in (COLOR_INFO, DEPTH_INFO):
        if topic in topics and topics[topic].count > 0:
            for sample in reader.samples_of(topic):
                info = sample.value
                if isinstance(info, CameraInfoSample):
                    K = np.asarray(info.K, dtype=np.float64)
                    intr = CameraIntrinsics(
                        width=int(info.width),
                        height=int(info.height),
                        fx=float(K[0, 0]),
                        fy=float(K[1, 1]),
                        cx=float(K[0, 2]),
                        cy=float(K[1, 2]),
                    )
                    return intr, np.asarray(info.D, dtype=np.float64)
    raise CalibrationError(
        f"{reader.path.name}: no camera intrinsics ({COLOR_INFO} or {DEPTH_INFO})"
    )


def _still_holds(
    board: ImuTrack, threshold: float, min_duration_s: float, margin_s: float
) -> list[tuple[int, int]]:
    """Log-time intervals (ns) in which the board is held still."""
    dt = float(np.median(np.diff(board.t_ns))) / 1e9
    smooth = _moving_average(np.linalg.norm(board.gyro_S, axis=1), max(1, round(_SMOOTHING_S / dt)))
    still = np.concatenate([[False], smooth < threshold, [False]])
    edges = np.flatnonzero(np.diff(still.astype(np.int8)))
    margin = round(margin_s * 1e9)
    holds = []
    for a, b in zip(edges[0::2], edges[1::2] - 1, strict=True):
        s, e = int(board.t_ns[a]) + margin, int(board.t_ns[b]) - margin
        if (e - s) / 1e9 >= min_duration_s:
            holds.append((s, e))
    return holds


def _slerp_rotations(t_ref: np.ndarray, q_ref: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Quaternions (M, 4) at times ``t`` (M,) by slerp between the reference samples
    ``(t_ref (N,), q_ref (N, 4))``, clamped at the ends."""
    if t_ref.shape[0] == 1:
        return np.repeat(q_ref, t.shape[0], axis=0)
    hi = np.clip(np.searchsorted(t_ref, t, side="right"), 1, t_ref.shape[0] - 1)
    lo = hi - 1
    frac = np.clip((t - t_ref[lo]) / (t_ref[hi] - t_ref[lo]), 0.0, 1.0)
    return quaternion_slerp(q_ref[lo], q_ref[hi], frac)


def _frame_gray(value: Any) -> np.ndarray:
    import cv2

    if not isinstance(value, ColorImage):
        raise SessionFormatError(f"{COLOR_IMAGE} does not hold colour images")
    return cv2.cvtColor(np.ascontiguousarray(value.rgb), cv2.COLOR_RGB2GRAY)


def collect_board_views(
    session: str | Path,
    spec: BoardSpec | None = None,
    *,
    max_views: int = 60,
    frames_per_view: int = 5,
    frame_delay_s: float = FRAME_DELAY_S,
    min_hold_s: float = 0.4,
    progress: Callable[[int, int], None] | None = None,
) -> list[BoardView]:
    """The still board views of an ``apriltag`` session, each with both IMUs' orientations.

    A hold is a stretch where the board IMU's smoothed gyro norm stays below
    :data:`BOARD_STILL_THRESHOLD_RAD_S` (minus 0.1 s at each end). In each hold up to
    ``frames_per_view`` colour frames spread over it are detected and solved for the board
    pose. The head keeps moving slowly during a hold, so the view is built from every head-IMU
    sample between the first and the last good frame: the board pose is interpolated (slerp)
    to each sample's time (frame log time minus ``frame_delay_s``), and the head orientations,
    the interpolated board poses and the board IMU's orientations over the hold are each
    averaged (chordal mean, which keeps ``A X = Y B`` exact because it commutes with fixed
    left and right factors).

    Parameters
    ----------
    session : str or Path
        An ``apriltag`` session with ``/imu/head``, ``/imu/board`` and colour images.
    spec : BoardSpec, optional
        The board; :class:`BoardSpec` defaults when omitted.
    max_views : int
        At most this many views, spread evenly over the take.
    frames_per_view : int
        Colour frames decoded and detected per hold.
    frame_delay_s : float
        Log-time delay of a frame behind an IMU reading of the same instant, s.
    min_hold_s : float
        Shorter holds are skipped, s.
    progress : callable, optional
        Called as ``progress(done, total)`` after each hold.

    Returns
    -------
    list of BoardView
        In time order, with ``t_ns``, ``R_G_Sh`` and ``R_G_Sp`` filled in and
        ``extra = {"frames", "head_samples", "hold_s", "board_gyro_deg_s"}``.

    Raises
    ------
    CalibrationError
        A missing IMU topic, no colour images or no intrinsics.
    """
    spec = BoardSpec() if spec is None else spec
    path = Path(session)
    tracks = load_imu_tracks(path, ("head", "board"), purpose="the camera-to-IMU calibration")
    head, board = tracks["head"], tracks["board"]
    holds = _still_holds(board, BOARD_STILL_THRESHOLD_RAD_S, min_hold_s, 0.1)
    if len(holds) > max_views:
        pick = np.unique(np.round(np.linspace(0, len(holds) - 1, max_views)).astype(int))
        holds = [holds[k] for k in pick]
    delay_ns = round(frame_delay_s * 1e9)
    views: list[BoardView] = []
    with SessionReader(path) as reader:
        topics = reader.topics()
        if COLOR_IMAGE not in topics or topics[COLOR_IMAGE].count == 0:
            raise CalibrationError(
                f"{path.name}: no colour images on {COLOR_IMAGE} (needed for the camera-to-IMU "
                "calibration; record an apriltag take)"
            )
        intr, dist = color_intrinsics(reader)
        frame_log = reader.log_times(COLOR_IMAGE)
        frame_imu_time = frame_log - delay_ns
        for k, (s, e) in enumerate(holds):
            inside = np.flatnonzero((frame_imu_time >= s) & (frame_imu_time <= e))
            if inside.shape[0] > frames_per_view:
                inside = inside[
                    np.round(np.linspace(0, inside.shape[0] - 1, frames_per_view)).astype(int)
                ]
            poses: list[tuple[int, BoardView]] = []
            for idx in inside:
                t_log = int(frame_log[idx])
                for sample in reader.samples([COLOR_IMAGE], start_ns=t_log, end_ns=t_log + 1):
                    pose = board_pose(
                        detect_tags(_frame_gray(sample.value)), spec, intr, distortion=dist
                    )
                    if pose is not None:
                        poses.append((t_log - delay_ns, pose))
                    break
            if progress is not None:
                progress(k + 1, len(holds))
            if not poses:
                continue
            view = _hold_view(poses, head, board, s, e)
            views.append(view)
    return views


def _hold_view(
    poses: list[tuple[int, BoardView]], head: ImuTrack, board: ImuTrack, s: int, e: int
) -> BoardView:
    """One view from the good frames of a hold (see :func:`collect_board_views`)."""
    t_frames = np.array([t for t, _ in poses], dtype=np.int64)
    q_frames = quaternion_canonical(quaternion_from_matrix(np.stack([p.R_Sc_Sp for _, p in poses])))
    # Sign-continuous so that slerp takes the short way between neighbouring frames.
    for i in range(1, q_frames.shape[0]):
        if q_frames[i] @ q_frames[i - 1] < 0:
            q_frames[i] = -q_frames[i]
    sel = (head.t_ns >= t_frames[0]) & (head.t_ns <= t_frames[-1])
    if not np.any(sel):
        # One frame (or frames closer than an IMU period): the head samples around it.
        nearest = np.argsort(np.abs(head.t_ns - t_frames.mean()))[:2]
        sel = np.zeros(head.t_ns.shape[0], dtype=bool)
        sel[nearest] = True
    t_head = head.t_ns[sel]
    q_board_pose = _slerp_rotations(
        t_frames.astype(np.float64), q_frames, t_head.astype(np.float64)
    )
    A = mean_rotation(head.q_G_S[sel])
    C = mean_rotation(q_board_pose)
    board_sel = (board.t_ns >= s) & (board.t_ns <= e)
    P = mean_rotation(board.q_G_S[board_sel])
    first = poses[len(poses) // 2][1]
    R_Sc_Sp = C.R
    t_Sc_Sp = np.mean([p.t_Sc_Sp for _, p in poses], axis=0)
    centres_Sc = first.centres_Sp @ R_Sc_Sp.T
    gyro = np.linalg.norm(board.gyro_S[board_sel], axis=1)
    return replace(
        first,
        R_Sc_Sp=R_Sc_Sp,
        t_Sc_Sp=t_Sc_Sp,
        rms_px=float(np.mean([p.rms_px for _, p in poses])),
        n_tags=int(min(p.n_tags for _, p in poses)),
        centres_Sc=centres_Sc - centres_Sc.mean(axis=0),
        t_ns=int(t_frames.mean()),
        R_G_Sh=A.R,
        R_G_Sp=P.R,
        extra={
            "frames": float(len(poses)),
            "head_samples": float(int(sel.sum())),
            "hold_s": (e - s) / 1e9,
            "board_gyro_deg_s": float(math.degrees(np.sqrt(np.mean(gyro**2)))),
        },
    )


# ---------------------------------------------------------------------------------------------
# solvers


def _view_arrays(views: Sequence[BoardView]) -> tuple[np.ndarray, np.ndarray]:
    """``A_i = R_G_Sh_i`` and ``B_i = R_G_Sp_i R_Sp_Sc_i``, each (N, 3, 3)."""
    A, B = [], []
    for v in views:
        if v.R_G_Sh is None or v.R_G_Sp is None:
            raise CalibrationError(
                "a board view lacks its IMU orientations (use collect_board_views)"
            )
        A.append(np.asarray(v.R_G_Sh, dtype=np.float64))
        B.append(np.asarray(v.R_G_Sp, dtype=np.float64) @ np.asarray(v.R_Sc_Sp, dtype=np.float64).T)
    return np.stack(A), np.stack(B)


def _mean_of(R: np.ndarray) -> np.ndarray:
    return mean_rotation(quaternion_from_matrix(R)).R


def eq15_literal(views: Sequence[BoardView]) -> np.ndarray:
    """The paper's Eq. 14-15 applied per view and averaged: ``R_Sh_Sc`` (3, 3).

    Per view ``R_Sp_Sc`` comes from Eq. 14 (Arun's SVD on the centred tag centres), then
    ``R_Sh_Sc,i = R_G_Sh_i^T R_G_Sp_i R_Sp_Sc_i``; the views are combined by the chordal mean.
    """
    from handctl.geometry.alignment import rotation_from_centered

    per_view = []
    for v in views:
        if v.R_G_Sh is None or v.R_G_Sp is None:
            raise CalibrationError(
                "a board view lacks its IMU orientations (use collect_board_views)"
            )
        R_Sp_Sc = rotation_from_centered(v.centres_Sp, v.centres_Sc)
        per_view.append(v.R_G_Sh.T @ v.R_G_Sp @ R_Sp_Sc)
    return _mean_of(np.stack(per_view))


def hand_eye_closed_form(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Closed-form ``A_i X = Y B_i`` on SO(3) (quaternion stacking, Dornaika-Horaud style).

    ``q_A q_X - q_Y q_B = 0`` is linear in ``(q_X, q_Y)``: ``[L(q_A), -R(q_B)] [q_X; q_Y] = 0``
    per view; the stacked system's smallest right singular vector gives both, each normalised.

    Parameters
    ----------
    A, B : (N, 3, 3)

    Returns
    -------
    X, Y : (3, 3)
    conditioning : float
        Ratio of the smallest to the second smallest singular value (near 1: X and Y are not
        separable from these views).
    """
    qA = quaternion_canonical(quaternion_from_matrix(A))
    qB = quaternion_canonical(quaternion_from_matrix(B))
    # Consistent signs: the Eq. 15 guess (Y = I) tells which of +-q_B goes with q_A.
    X0 = _mean_of(np.swapaxes(A, -1, -2) @ B)
    qX0 = quaternion_from_matrix(X0)
    left = _left(qA) @ qX0
    flip = np.einsum("ni,ni->n", left, qB) < 0
    qB[flip] = -qB[flip]
    M = np.concatenate([np.concatenate([_left(qA), -_right(qB)], axis=2)], axis=0).reshape(-1, 8)
    _, s, vt = np.linalg.svd(M)
    v = vt[-1]
    qX = v[:4] / np.linalg.norm(v[:4])
    qY = v[4:] / np.linalg.norm(v[4:])
    return matrix_from_quaternion(qX), matrix_from_quaternion(qY), float(s[-1] / max(s[-2], 1e-300))


def _left(q: np.ndarray) -> np.ndarray:
    """Matrices (N, 4, 4) with ``L(p) q = p ⊗ q`` for quaternions p (N, 4) (w, x, y, z)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([w, -x, -y, -z], -1),
            np.stack([x, w, -z, y], -1),
            np.stack([y, z, w, -x], -1),
            np.stack([z, -y, x, w], -1),
        ],
        axis=1,
    )


def _right(q: np.ndarray) -> np.ndarray:
    """Matrices (N, 4, 4) with ``R(p) q = q ⊗ p`` for quaternions p (N, 4) (w, x, y, z)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([w, -x, -y, -z], -1),
            np.stack([x, w, z, -y], -1),
            np.stack([y, -z, w, x], -1),
            np.stack([z, y, -x, w], -1),
        ],
        axis=1,
    )


def _refine_heading(
    A: np.ndarray,
    B: np.ndarray,
    X0: np.ndarray,
    psi0: float,
    prior_rad: float | None,
    W: np.ndarray,
    walk_rad: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Least squares over ``X = X0 Exp(a)`` and the relative heading at K knots, ``psi_k``, of
    the view residuals ``Log(Rz(psi(t_i))^T A_i X B_i^T)`` with ``psi(t_i) = W[i] @ psi``, plus
    the prior ``psi_0 / prior_rad`` (when given) and the random walk
    ``(psi_k+1 - psi_k) / walk_rad`` between knots.

    Returns ``X``, the knots' headings (K,) rad, the covariance (3 + K, 3 + K) of ``(a, psi)``
    scaled by the residual variance, and the per-view residual angles (N,) rad.
    """
    from scipy.optimize import least_squares

    n, k = W.shape
    Bt = np.swapaxes(B, -1, -2)

    def residual(p: np.ndarray) -> np.ndarray:
        X = X0 @ rotation_from_rotvec(p[:3])
        E = rotation_z(-(W @ p[3:])) @ A @ X @ Bt
        parts = [rotvec_from_rotation(E).reshape(-1)]
        if prior_rad is not None:
            parts.append([p[3] / prior_rad * sigma[0]])
        if k > 1:
            parts.append(np.diff(p[3:]) / walk_rad * sigma[0])
        return np.concatenate(parts)

    # Per-axis view noise: from the Eq. 15 spread, refined once after the first solve.
    sigma = [
        max(
            float(np.std(rotvec_from_rotation(np.swapaxes(A, -1, -2) @ B @ X0.T), axis=0).mean()),
            1e-6,
        )
    ]
    p = np.concatenate([np.zeros(3), np.full(k, psi0)])
    for _ in range(2):
        sol = least_squares(residual, p, method="lm", xtol=1e-14, ftol=1e-14)
        p = sol.x
        res = sol.fun[: 3 * n].reshape(n, 3)
        sigma = [max(float(np.sqrt(np.mean(res**2) * 3 * n / max(3 * n - 3 - k, 1))), 1e-9)]
    J = sol.jac
    cov = np.linalg.pinv(J.T @ J) * sigma[0] ** 2
    X = X0 @ rotation_from_rotvec(p[:3])
    angles = np.linalg.norm(res, axis=1)
    return X, p[3:], cov, angles


def calibrate_camera_imu(
    views: Sequence[BoardView],
    *,
    min_views: int = 20,
    method: Literal["hand-eye", "eq15"] = "hand-eye",
    heading_prior_deg: float | None = math.sqrt(2.0) * HEADING_STD_DEG,
    heading_knot_s: float | None = HEADING_KNOT_S,
    heading_walk_deg_per_sqrt_s: float = HEADING_WALK_DEG_PER_SQRT_S,
) -> CameraImuCalibration:
    """Camera-to-head-IMU rotation ``R_Sh_Sc`` from board views with IMU orientations.

    Parameters
    ----------
    views : sequence of BoardView
        Views from :func:`collect_board_views` (``R_G_Sh`` and ``R_G_Sp`` set).
    min_views : int
        Fewer usable views: :class:`CalibrationError`.
    method : {"hand-eye", "eq15"}
        ``"eq15"``: the paper's Eq. 14-15 per view, averaged (assumes both IMUs share one
        heading). ``"hand-eye"``: ``A_i X = Y B_i`` with ``Y`` the relative heading of the two
        IMUs, solved from the closed-form start by nonlinear least squares.
    heading_prior_deg : float or None
        Prior standard deviation of the relative heading, degrees (two independent BNO055
        heading offsets of :data:`HEADING_STD_DEG` each); None: no prior (the heading is then
        determined by the head's tilt changes between views alone).
    heading_knot_s : float or None, s
        ``"hand-eye"``: spacing of the knots of the relative heading, piecewise linear in time
        over the views (:mod:`handctl.calibration.heading_knots`); None: one constant heading.
    heading_walk_deg_per_sqrt_s : float
        Prior σ of the relative heading's change between knots per √s of their spacing.

    Returns
    -------
    CameraImuCalibration

    Raises
    ------
    CalibrationError
        Fewer than ``min_views`` usable views, or an unknown method.
    """
    usable = [v for v in views if v.R_G_Sh is not None and v.R_G_Sp is not None]
    if len(usable) < min_views:
        raise CalibrationError(
            f"camera-to-IMU calibration needs {min_views} still board views, found {len(usable)}"
        )
    A, B = _view_arrays(usable)
    if method == "eq15":
        X = eq15_literal(usable)
        per_view = np.swapaxes(A, -1, -2) @ B
        resid = rotation_angle(per_view, X[None])
        dev = rotvec_from_rotation(np.swapaxes(X, -1, -2)[None] @ per_view)
        axes = np.degrees(np.std(dev, axis=0) / math.sqrt(len(usable)))
        # Eq. 15 cannot see the relative heading: its full prior enters, about Sh's vertical.
        heading = 0.0 if heading_prior_deg is None else heading_prior_deg
        std = math.sqrt(float(np.sum(axes**2)) + heading**2)
        return CameraImuCalibration(
            R_Sh_Sc=X,
            std_deg=std,
            views_used=len(usable),
            residual_deg=np.degrees(resid),
            method="eq15",
            relative_heading_deg=0.0,
            std_axes_deg=axes,
        )
    if method != "hand-eye":
        raise CalibrationError(f"unknown camera-IMU method {method!r}; use 'hand-eye' or 'eq15'")
    if not heading_walk_deg_per_sqrt_s > 0:
        raise CalibrationError(
            f"heading_walk_deg_per_sqrt_s must be > 0, got {heading_walk_deg_per_sqrt_s}"
        )
    X_cf, Y_cf, _ = hand_eye_closed_form(A, B)
    # Start from the closed form's X and the heading part of its Y.
    psi0 = math.atan2(Y_cf[1, 0], Y_cf[0, 0])
    prior = None if heading_prior_deg is None else math.radians(heading_prior_deg)
    if prior is not None and abs(psi0) > 5 * prior:
        psi0 = 0.0
        X_cf = eq15_literal(usable)
    t_ns = np.array([v.t_ns for v in usable], dtype=np.int64)
    knots = knot_times((int(t_ns.min()), int(t_ns.max())), heading_knot_s)
    W = knot_weights(t_ns, knots)
    walk = walk_std_rad(knots, heading_walk_deg_per_sqrt_s)
    X, psi, cov, resid = _refine_heading(A, B, X_cf, psi0, prior, W, walk)
    # Covariance of a (perturbation in Sc) -> axes of Sh.
    C = X @ cov[:3, :3] @ X.T
    axes = np.degrees(np.sqrt(np.clip(np.diag(C), 0.0, None)))
    return CameraImuCalibration(
        R_Sh_Sc=X,
        std_deg=float(np.degrees(math.sqrt(max(float(np.trace(cov[:3, :3])), 0.0)))),
        views_used=len(usable),
        residual_deg=np.degrees(resid),
        method="hand-eye",
        relative_heading_deg=math.degrees(float(np.mean(W @ psi))),
        std_axes_deg=axes,
    )
