"""Real finger motion from the ICVL hand-pose labels, converted to H_G angles.

File format: one frame a line, 16 joints × (u px, v px, d mm); sequence files start each line
with an image name (``test_seq_1/image_0000.png``), the test-set label file does not. The
camera is the ICVL one: fx 240.99, fy 240.96, cx 160, cy 120 (320 × 240 depth), so a joint
back-projects to ``x = (u - cx) d / fx``, ``y = (v - cy) d / fy``, ``z = d`` (x right, y down).

Joint order: palm, then thumb, index, middle, ring, pinky with three joints each. The three
joints of a digit are its three *distal* joints: the finger labels are PIP, DIP and fingertip,
the thumb's MCP, IP and tip. (The labels show it: the lengths between the first and second
joints of index, middle, ring, pinky are about 28, 32, 28, 22 mm and between the second and
third 18, 20, 19, 18 mm, the middle and distal phalanges of an adult hand of about 0.19 m in the
anthropometric table; proximal phalanges would be 50, 53, 49 and 39 mm.) The MCPs, CMC and the
wrist are not labelled, so the angles cannot be read off the joints directly.

Conversion: the H_G model (:func:`handctl.body.forward_kinematics`) is fitted to every frame by
damped Gauss-Newton over the hand's pose (rotation, translation) and all 21 angles, with the
finger PIP/DIP/tip and thumb MCP/IP/tip labels matched to the model's ``j1``/``j2``/``j3``
joints and the palm label matched to a fixed point of the palm. The per-sequence hand shape
takes the labelled bones (finger middle and distal phalanges, thumb proximal and distal) as
measured and the unlabelled ones (finger proximal phalanges, thumb metacarpal) from the
anthropometric ratios for the hand length each digit's labelled bones imply. The palm label's
position in the hand frame and the thumb's CMC position are estimated for the sequence by
alternating with fits of a subset of frames. A weak prior towards the open hand settles what
the labels leave open (the thumb's axial rotation when it is straight). DIP flexion is labelled
(DIP and tip are both there), so no PIP-DIP coupling is assumed. Angles are clipped to
:data:`handctl.body.ANGLE_LIMITS`.

The labelled hand is the mirror image of the right-hand model: fitted as given, the fingers
must bend backwards and residuals reach 10-40 mm; mirrored (x -> -x) the fit leaves about 4 mm
per joint. A reflection keeps every joint angle, so the points are mirrored before fitting.

Limits: finger flexion and abduction are well determined (on labels made from the model the
fit recovers them to about 0.01 rad). The thumb is not: without a CMC label its MCP flexion
trades off against the CMC angles and ends at its hyperextension limit in most real frames, so
the thumb angles are plausible motion, not measurements.

The label files carry no timestamps; sequences are taken to be at :data:`ICVL_FRAME_RATE_HZ`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from handctl.body import (
    ANGLE_LIMITS,
    FINGER_CHAINS,
    FINGERS,
    HAND_BONE_RATIOS,
    N_ANGLES,
    HandShape,
    forward_kinematics,
    hand_shape_from_anthropometry,
)
from handctl.errors import HandctlError
from handctl.geometry import kabsch, matrix_from_quaternion, quaternion_from_rotvec

ICVL_FX, ICVL_FY, ICVL_CX, ICVL_CY = 240.99, 240.96, 160.0, 120.0
"""ICVL depth camera intrinsics, px."""

ICVL_FRAME_RATE_HZ = 30.0
"""Assumed frame rate of the ICVL sequences, Hz (the camera's 30 fps; no timestamps stored)."""

N_ICVL_JOINTS = 16

# H_D joint index of every ICVL label after the palm: thumb MCP/IP/tip = thumb j1/j2/j3, each
# finger's PIP/DIP/tip = its j1/j2/j3.
_MODEL_JOINTS = np.array([FINGER_CHAINS[d, k] for d in range(5) for k in (1, 2, 3)])

_PRIOR_M_PER_RAD = 0.002  # a 1 rad deviation from the open hand weighs like a 2 mm misfit
_ITERATIONS = 20
_PALM_ROUNDS = 4
_PALM_FRAMES = 150
_FD_STEP_RAD = 1e-6


class IcvlFormatError(HandctlError):
    """An ICVL label file is missing or malformed."""


def read_icvl_labels(path: str | Path) -> np.ndarray:
    """Read an ICVL label file.

    Parameters
    ----------
    path : str or Path
        Sequence file (image name + 48 numbers a line) or label file (48 numbers a line).

    Returns
    -------
    (T, 16, 3) float64
        Per frame and joint (u px, v px, d mm).

    Raises
    ------
    IcvlFormatError
        If the file is missing, empty, or a line does not hold 16 × 3 numbers.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as exc:
        raise IcvlFormatError(f"cannot read ICVL labels {p}: {exc}") from exc
    frames: list[list[float]] = []
    # The sequence files end their lines with '\r\r\n'; splitlines turns that into blank lines.
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            float(parts[0])
        except ValueError:
            parts = parts[1:]  # leading image name
        if len(parts) != 3 * N_ICVL_JOINTS:
            raise IcvlFormatError(
                f"{p}:{lineno}: expected {3 * N_ICVL_JOINTS} numbers, got {len(parts)}"
            )
        try:
            values = [float(v) for v in parts]
        except ValueError as exc:
            raise IcvlFormatError(f"{p}:{lineno}: not a number: {exc}") from exc
        frames.append(values)
    if not frames:
        raise IcvlFormatError(f"{p}: no frames")
    uvd = np.array(frames).reshape(-1, N_ICVL_JOINTS, 3)
    if not np.all(np.isfinite(uvd)) or np.any(uvd[..., 2] <= 0):
        raise IcvlFormatError(f"{p}: non-finite values or non-positive depth")
    return uvd


def icvl_to_camera(uvd: np.ndarray) -> np.ndarray:
    """Back-project ICVL (u, v, d) labels into the camera frame.

    Parameters
    ----------
    uvd : (..., 3)
        Pixel column u, pixel row v, depth d in mm.

    Returns
    -------
    (..., 3) float64
        Points in the camera frame (x right, y down, z along the optical axis), m.
    """
    a = np.asarray(uvd, dtype=float)
    d = a[..., 2] / 1000.0
    return np.stack(
        [(a[..., 0] - ICVL_CX) * d / ICVL_FX, (a[..., 1] - ICVL_CY) * d / ICVL_FY, d], axis=-1
    )


def icvl_hand_shape(points: np.ndarray) -> HandShape:
    """Hand shape of a sequence from its labelled phalanges.

    Parameters
    ----------
    points : (T, 16, 3)
        Labelled joints in the camera frame, m.

    Returns
    -------
    HandShape
        Labelled bones (finger middle and distal phalanges, thumb proximal and distal) are the
        sequence medians; the unlabelled ones follow the anthropometric ratios for the hand
        length that the labelled ones imply.
    """
    chain = points[:, 1:, :].reshape(-1, 5, 3, 3)
    bones = np.median(np.linalg.norm(np.diff(chain, axis=2), axis=-1), axis=0)  # (5, 2)
    names = [("proximal", "distal")] + [("middle", "distal")] * 4
    # Hand length implied by each digit's labelled bones (digits are not all in proportion:
    # the ICVL thumb is short for its fingers).
    implied = np.array(
        [
            [bones[d, k] / HAND_BONE_RATIOS[f][names[d][k]] for k in range(2)]
            for d, f in enumerate(FINGERS)
        ]
    ).mean(axis=1)
    hand_length = float(np.clip(np.median(implied[1:]), 0.12, 0.26))
    shape = hand_shape_from_anthropometry(hand_length)
    lengths = shape.bone_lengths_m.copy()
    lengths[:, 1:] = bones
    first = ["metacarpal"] + ["proximal"] * 4
    lengths[:, 0] = [HAND_BONE_RATIOS[f][first[d]] * implied[d] for d, f in enumerate(FINGERS)]
    return shape.with_bone_lengths(lengths)


def _fit_frames(
    points: np.ndarray, shape: HandShape, palm_H: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit pose and angles of every frame; returns (R (T,3,3), t (T,3), angles (T,21))."""
    n = points.shape[0]
    lo, hi = ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1]
    target = points  # (T, 16, 3), m

    def model_points(angles: np.ndarray) -> np.ndarray:
        fk = forward_kinematics(angles, shape)[:, _MODEL_JOINTS, :]
        return np.concatenate([np.broadcast_to(palm_H, (angles.shape[0], 1, 3)), fk], axis=1)

    angles = np.zeros((n, N_ANGLES))
    start = kabsch(target, np.broadcast_to(model_points(angles[:1])[0], target.shape))
    R, t = start.R_a_b, start.t_a_b
    damping = np.full(n, 1e-3)
    eye = np.eye(6 + N_ANGLES)
    prior_w = np.concatenate([np.zeros(6), np.full(N_ANGLES, _PRIOR_M_PER_RAD)])

    def cost(R_: np.ndarray, t_: np.ndarray, a_: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = model_points(a_)
        r = (np.einsum("tij,tkj->tki", R_, q) + t_[:, None, :] - target).reshape(n, -1)
        return r, q

    r, q = cost(R, t, angles)
    for _ in range(_ITERATIONS):
        # Jacobian of the 48 residuals: translation (identity), local rotation (-R [q]x) and
        # the angles by forward differences of the kinematics.
        J = np.zeros((n, 3 * N_ICVL_JOINTS, 6 + N_ANGLES))
        J[:, :, :3] = np.tile(np.eye(3), (N_ICVL_JOINTS, 1))
        Rq = np.einsum("tij,tkj->tki", R, q)
        # d(R exp(w) q)/dw at 0 = -R [q]x = -[Rq]x R, as a (3, 3) per joint.
        skew = np.zeros((n, N_ICVL_JOINTS, 3, 3))
        skew[..., 0, 1], skew[..., 0, 2] = -Rq[..., 2], Rq[..., 1]
        skew[..., 1, 0], skew[..., 1, 2] = Rq[..., 2], -Rq[..., 0]
        skew[..., 2, 0], skew[..., 2, 1] = -Rq[..., 1], Rq[..., 0]
        J[:, :, 3:6] = (-skew @ R[:, None]).reshape(n, -1, 3)
        for k in range(N_ANGLES):
            da = angles.copy()
            da[:, k] += _FD_STEP_RAD
            dq = (model_points(da) - q) / _FD_STEP_RAD
            J[:, :, 6 + k] = np.einsum("tij,tkj->tki", R, dq).reshape(n, -1)
        g = np.einsum("tri,tr->ti", J, r) + (prior_w**2) * np.concatenate(
            [np.zeros((n, 6)), angles], axis=1
        )
        JtJ = np.einsum("tri,trj->tij", J, J) + np.diag(prior_w**2)
        step = -np.linalg.solve(JtJ + damping[:, None, None] * eye, g[..., None])[..., 0]
        t_new = t + step[:, :3]
        R_new = R @ matrix_from_quaternion(quaternion_from_rotvec(step[:, 3:6]))
        a_new = np.clip(angles + step[:, 6:], lo, hi)
        r_new, q_new = cost(R_new, t_new, a_new)
        old = np.sum(r**2, axis=1) + np.sum((prior_w[6:] * angles) ** 2, axis=1)
        new = np.sum(r_new**2, axis=1) + np.sum((prior_w[6:] * a_new) ** 2, axis=1)
        better = new <= old
        R = np.where(better[:, None, None], R_new, R)
        t = np.where(better[:, None], t_new, t)
        angles = np.where(better[:, None], a_new, angles)
        r = np.where(better[:, None], r_new, r)
        q = np.where(better[:, None, None], q_new, q)
        damping = np.where(better, damping * 0.3, damping * 10.0).clip(1e-9, 1e3)
    return R, t, angles


def icvl_angles_from_points(points: np.ndarray) -> np.ndarray:
    """H_G angles of ICVL frames (one sequence: its frames share one hand shape).

    Parameters
    ----------
    points : (T, 16, 3)
        Labelled joints in the camera frame, m (:func:`icvl_to_camera`).

    Returns
    -------
    (T, 21) float64
        Angles in :data:`handctl.body.ANGLE_NAMES` order, rad, within ``ANGLE_LIMITS``.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 3 or pts.shape[1:] != (N_ICVL_JOINTS, 3) or pts.shape[0] == 0:
        raise IcvlFormatError(f"ICVL points must have shape (T, 16, 3), got {pts.shape}")
    # The labels are a mirror image of the right-hand model (module docstring).
    pts = pts * np.array([-1.0, 1.0, 1.0])
    shape = icvl_hand_shape(pts)
    palm_H = shape.palm_centre_m.copy()
    # The palm label's place in H is one point per sequence: estimate it on every few frames.
    subset = pts[:: max(1, pts.shape[0] // _PALM_FRAMES)]
    for _ in range(_PALM_ROUNDS):
        R, t, fitted = _fit_frames(subset, shape, palm_H)
        # Where the fitted hands put the palm and thumb-MCP labels, in H, against the model.
        labels_H = np.einsum("tji,tkj->tki", R, subset[:, :2, :] - t[:, None, :])
        palm_H = labels_H[:, 0].mean(axis=0)
        thumb_mcp = forward_kinematics(fitted, shape)[:, _MODEL_JOINTS[0]]
        offsets = shape.base_offsets_m.copy()
        offsets[0] += (labels_H[:, 1] - thumb_mcp).mean(axis=0)
        shape = dataclasses.replace(shape, base_offsets_m=offsets)
    _R, _t, angles = _fit_frames(pts, shape, palm_H)
    return np.clip(angles, ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1])


def load_icvl_angles(path: str | Path) -> np.ndarray:
    """Load an ICVL label file as H_G angles.

    Parameters
    ----------
    path : str or Path
        ICVL sequence or label file.

    Returns
    -------
    (T, 21) float64
        Angles per frame, rad, in :data:`handctl.body.ANGLE_NAMES` order, within
        :data:`handctl.body.ANGLE_LIMITS`; frames at :data:`ICVL_FRAME_RATE_HZ`.

    Raises
    ------
    IcvlFormatError
        On a missing or malformed file.
    """
    return icvl_angles_from_points(icvl_to_camera(read_icvl_labels(path)))


def icvl_sequences(data_dir: str | Path) -> dict[str, np.ndarray]:
    """All ICVL test sequences in a folder as H_G angle trajectories.

    Parameters
    ----------
    data_dir : str or Path
        Folder holding ``test_seq_*.txt`` (e.g. ``<repo>/../shared/data/icvl``).

    Returns
    -------
    dict of str to (T, 21) float64
        Sequence name (file stem, e.g. ``"test_seq_1"``) to angles, rad, at
        :data:`ICVL_FRAME_RATE_HZ`.

    Raises
    ------
    IcvlFormatError
        If the folder holds no sequence file or one is malformed.
    """
    d = Path(data_dir)
    files = sorted(d.glob("test_seq_*.txt"))
    if not files:
        raise IcvlFormatError(f"no ICVL sequence files (test_seq_*.txt) in {d}")
    return {f.stem: load_icvl_angles(f) for f in files}
