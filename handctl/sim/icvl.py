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
    ANGLE_INDEX,
    ANGLE_LIMITS,
    ANGLES,
    FINGER_CHAINS,
    FINGERS,
    HAND_BONE_RATIOS,
    JOINT_INDEX,
    N_ANGLES,
    R_H_T0,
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


def _slot_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per slot and digit (thumb first): angle index, centre joint, labels moved.

    Returns (5, 5) H_G angle indices (-1 pads the fingers' fifth slot), (5, 5) H_D index of
    the joint each angle turns about, and (5, 5, 3) whether the angle moves the digit's
    labelled ``j1``, ``j2``, ``j3``; all indexed [slot, digit].
    """
    angle = np.full((5, 5), -1, dtype=np.intp)
    centre = np.zeros((5, 5), dtype=np.intp)
    moves = np.zeros((5, 5, 3), dtype=bool)
    for d, finger in enumerate(FINGERS):
        chain = [int(j) for j in FINGER_CHAINS[d]]
        specs = [(k, a) for k, a in enumerate(ANGLES) if a.finger == finger]
        for slot, (k, spec) in enumerate(specs):
            pos = chain.index(JOINT_INDEX[spec.joint])
            angle[slot, d], centre[slot, d] = k, chain[pos]
            moves[slot, d, pos:] = True  # label l sits at chain position l + 1
    return angle, centre, moves


_SLOT_ANGLE, _SLOT_CENTRE, _SLOT_MOVES = _slot_tables()
# Flat [slot, digit] index of every angle, to gather a per-digit step back into angle order.
_ANGLE_SLOT = np.array([int(np.flatnonzero(_SLOT_ANGLE.ravel() == k)[0]) for k in range(N_ANGLES)])
_FINGER_ABD = np.array([ANGLE_INDEX[f"{f}_mcp_abd"] for f in FINGERS[1:]])
_FINGER_FLEX = np.array(
    [[ANGLE_INDEX[f"{f}_{j}_flex"] for j in ("mcp", "pip", "dip")] for f in FINGERS[1:]]
)
_THUMB = {
    k: ANGLE_INDEX[f"thumb_{k}"] for k in ("cmc_flex", "cmc_abd", "rot", "mcp_flex", "ip_flex")
}


def _finger_abduction(shape: HandShape) -> tuple[np.ndarray, np.ndarray]:
    """Finger plane angle about H's x axis as ``splay + gain * abduction``, per finger.

    Read off :func:`forward_kinematics` at zero and unit abduction: (4,) splay rad, (4,) gain.
    """
    probe = np.zeros((2, N_ANGLES))
    probe[1, _FINGER_ABD] = 1.0
    joints = forward_kinematics(probe, shape)
    u = joints[:, FINGER_CHAINS[1:, 1]] - joints[:, FINGER_CHAINS[1:, 0]]
    plane = np.arctan2(u[..., 2], u[..., 1])
    return plane[0], plane[1] - plane[0]


def _joint_axes(angles: np.ndarray, abduction: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Unit rotation axis in H of every angle at ``angles``.

    ``d joint / d angle = axis x (joint - centre)`` for every joint the angle moves. The axes
    follow the rotation order of :func:`handctl.body.forward_kinematics` (fingers
    ``Rx(splay + gain abd) Rz(mcp) Rz(pip) Rz(dip)``, thumb ``R_H_T0 Rx(abd) Rz(flex)
    Ry(-rot) Rz(mcp) Rz(ip)``); tests check them against its finite differences.

    Parameters
    ----------
    angles : (21, n)
        rad, frames last.
    abduction : ((4,), (4,))
        :func:`_finger_abduction` of the hand shape.

    Returns
    -------
    (3, 22, n)
        Axis (x, y, z) per angle and frame; angle row 21 is zero (the padding of
        :data:`_SLOT_ANGLE`).
    """
    splay, gain = abduction
    axes = np.zeros((3, N_ANGLES + 1, angles.shape[1]))
    alpha = splay[:, None] + gain[:, None] * angles[_FINGER_ABD]  # (4, n)
    axes[0, _FINGER_ABD] = gain[:, None]
    axes[1, _FINGER_FLEX] = -np.sin(alpha)[:, None]
    axes[2, _FINGER_FLEX] = np.cos(alpha)[:, None]
    a, f, r = (angles[_THUMB[k]] for k in ("cmc_abd", "cmc_flex", "rot"))
    ca, sa, cf, sf, cr, sr = np.cos(a), np.sin(a), np.cos(f), np.sin(f), np.cos(r), np.sin(r)
    # In T0: Rx(a) z, -Rx(a) Rz(f) y and Rx(a) Rz(f) Ry(-r) z.
    v = (-sr * cf, -sr * sf, cr)
    axes[:, _THUMB["cmc_abd"]] = R_H_T0[:, :1]
    axes[:, _THUMB["cmc_flex"]] = R_H_T0 @ np.stack([np.zeros_like(a), -sa, ca])
    axes[:, _THUMB["rot"]] = R_H_T0 @ np.stack([sf, -cf * ca, -cf * sa])
    mcp = R_H_T0 @ np.stack([v[0], v[1] * ca - v[2] * sa, v[1] * sa + v[2] * ca])
    axes[:, _THUMB["mcp_flex"]] = mcp
    axes[:, _THUMB["ip_flex"]] = mcp
    return axes


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the first axis (x, y, z), the rest broadcast."""
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _eliminate(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward Gaussian elimination of a batch of symmetric positive definite systems.

    Without pivoting (stable for SPD matrices), unrolled over the matrix size and vectorised
    over the batch, which is stored last: numpy's batched LAPACK calls cost about a
    microsecond per 5 x 5 system, several times more. With ``A = L D L^T`` (L unit lower) the
    result is ``U = D L^T`` and ``L^-1 B``.

    Parameters
    ----------
    A : (m, m, N)
    B : (m, r, N)

    Returns
    -------
    U : (m, m, N)
        Upper triangle and diagonal valid.
    (m, r, N)
        ``L^-1 B``.
    """
    U = A.copy()
    X = B.copy()
    for j in range(A.shape[0] - 1):
        f = U[j + 1 :, j] / U[j, j]
        U[j + 1 :, j + 1 :] -= f[:, None] * U[j, j + 1 :][None]
        X[j + 1 :] -= f[:, None] * X[j][None]
    return U, X


def _back_substitute(U: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Solve ``U x = y`` for :func:`_eliminate`'s U (m, m, N) and y (m, N); returns (m, N)."""
    x = y.copy()
    m = U.shape[0]
    for j in range(m - 1, -1, -1):
        if j < m - 1:
            x[j] -= np.sum(U[j, j + 1 :] * x[j + 1 :], axis=0)
        x[j] /= U[j, j]
    return x


def _fit_frames(
    points: np.ndarray, shape: HandShape, palm_H: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit pose and angles of every frame; returns (R (T,3,3), t (T,3), angles (T,21)).

    Damped Gauss-Newton on all frames at once with the analytic Jacobian; arrays keep the
    frame axis last so that every operation runs over contiguous frames. The residuals are
    turned into the hand frame by the current rotation and the translation step is taken in
    that frame: both are rotations of the least-squares problem, which leave the steps
    unchanged and make the pose columns ``[I, -[q]x]``. A digit's angles move only its own
    three labels, so the normal equations are solved by eliminating the five per-digit blocks
    (5 x 5, the fingers' fifth slot padding) and then the 6 x 6 pose system that remains.
    """
    n = points.shape[0]
    lo, hi = ANGLE_LIMITS[:, :1], ANGLE_LIMITS[:, 1:]
    target = np.ascontiguousarray(points.transpose(2, 1, 0))  # (3, 16, n), m
    abduction = _finger_abduction(shape)
    w2 = _PRIOR_M_PER_RAD**2
    diag5, diag6 = np.arange(5), np.arange(6)

    def cost(R_: np.ndarray, t_: np.ndarray, a_: np.ndarray) -> tuple[np.ndarray, ...]:
        joints = np.ascontiguousarray(forward_kinematics(a_.T, shape).transpose(2, 1, 0))
        q = np.empty((3, N_ICVL_JOINTS, a_.shape[1]))
        q[:, 0] = palm_H[:, None]
        q[:, 1:] = joints[:, _MODEL_JOINTS]
        d = target - t_[:, None, :]
        r = q - (R_[0, :, None] * d[0] + R_[1, :, None] * d[1] + R_[2, :, None] * d[2])
        return q, r, joints, np.sum(r**2, axis=(0, 1)) + w2 * np.sum(a_**2, axis=0)

    q, _, _, _ = cost(np.eye(3)[:, :, None], np.zeros((3, 1)), np.zeros((N_ANGLES, 1)))
    start = kabsch(points, np.broadcast_to(q[:, :, 0].T, points.shape))
    R, t = start.R_a_b.transpose(1, 2, 0), start.t_a_b.T  # (3, 3, n), (3, n)
    angles = np.zeros((N_ANGLES, n))
    damping = np.full(n, 1e-3)
    q, r, joints, c = cost(R, t, angles)
    for _ in range(_ITERATIONS):
        # Angle columns (xyz, slot, digit, label, n): axis x (label - centre) where it moves.
        axes = _joint_axes(angles, abduction)[:, _SLOT_ANGLE]
        labels = q[:, 1:].reshape(3, 1, 5, 3, n)
        V = _cross(axes[:, :, :, None], labels - joints[:, _SLOT_CENTRE][:, :, :, None])
        V *= _SLOT_MOVES[None, :, :, :, None]
        a_pad = np.concatenate([angles, np.zeros((1, n))])[_SLOT_ANGLE]
        g_d = np.sum(V * r[:, 1:].reshape(3, 1, 5, 3, n), axis=(0, 3)) + w2 * a_pad
        # Digit-pose blocks: translation rows sum the angle columns, rotation rows sum
        # label x column (from v^T (-[q]x) = (q x v)^T); g_d is the eliminated right side.
        B = np.concatenate([V.sum(axis=3), _cross(labels, V).sum(axis=3), g_d[None]])
        Vr = V.transpose(1, 2, 0, 3, 4).reshape(5, 5, 9, n)
        A_dd = np.einsum("sdjn,tdjn->stdn", Vr, Vr)
        A_dd[diag5, diag5] += w2 + damping
        U, Bp = _eliminate(A_dd.reshape(5, 5, -1), B.transpose(1, 0, 2, 3).reshape(5, 7, -1))
        P = Bp.reshape(5, 7, 5, n)
        Ps = P[:, :6] / U[diag5, diag5].reshape(5, 1, 5, n)
        # Pose block of the 16 labels' [I, -[q]x] rows, in closed form, less the digits.
        qs = q.sum(axis=1)
        S = -np.einsum("sidn,sjdn->ijn", Ps, P[:, :6])
        S[:3, :3] += N_ICVL_JOINTS * np.eye(3)[:, :, None]
        skew = np.zeros((3, 3, n))
        skew[0, 1], skew[0, 2], skew[1, 2] = qs[2], -qs[1], qs[0]
        skew[1, 0], skew[2, 0], skew[2, 1] = -qs[2], qs[1], -qs[0]
        S[:3, 3:] += skew
        S[3:, :3] -= skew
        S[3:, 3:] -= np.einsum("ikn,jkn->ijn", q, q)
        S[3 + diag5[:3], 3 + diag5[:3]] += np.sum(q**2, axis=(0, 1))
        S[diag6, diag6] += damping
        h = np.concatenate([r.sum(axis=1), _cross(q, r).sum(axis=1)])
        h -= np.einsum("sidn,sdn->in", Ps, P[:, 6])
        U6, h6 = _eliminate(S, h[:, None])
        x_p = _back_substitute(U6, h6[:, 0])  # (6, n)
        y_d = P[:, 6] - np.einsum("sidn,in->sdn", P[:, :6], x_p)
        x_d = _back_substitute(U, y_d.reshape(5, -1)).reshape(25, n)[_ANGLE_SLOT]
        t_new = t - np.sum(R * x_p[None, :3], axis=1)
        turn = matrix_from_quaternion(quaternion_from_rotvec(-x_p[3:].T)).transpose(1, 2, 0)
        R_new = np.sum(R[:, :, None] * turn[None], axis=1)
        a_new = np.clip(angles - x_d, lo, hi)
        q_new, r_new, joints_new, c_new = cost(R_new, t_new, a_new)
        # Keep a frame's step only where it lowers its cost; damp more where it does not.
        better = c_new <= c
        R = np.where(better, R_new, R)
        t = np.where(better, t_new, t)
        angles = np.where(better, a_new, angles)
        q = np.where(better, q_new, q)
        r = np.where(better, r_new, r)
        joints = np.where(better, joints_new, joints)
        c = np.where(better, c_new, c)
        damping = np.where(better, damping * 0.3, damping * 10.0).clip(1e-9, 1e3)
    return R.transpose(2, 0, 1), t.T, angles.T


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
