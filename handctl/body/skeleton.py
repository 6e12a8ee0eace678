"""Simplified upper-body skeleton of the paper's Fig. 7 (Sec. 5.1, Eq. 12-13, 16).

Points, from the head-mounted camera to the right wrist::

    A camera centre --l1--> B back of the head --l2--> C neck (3-DoF spherical joint)
      --l3--> D on the shoulder line --l4--> E right shoulder (3-DoF spherical joint)
      --l5--> F elbow (1-DoF revolute) --l6--> G wrist (3-DoF spherical joint to the hand)

Body frames (``Bt`` trunk, ``Bh`` head, ``Bu`` upper arm, ``Bf`` forearm): x lateral (to the
subject's right), y down along the segment in N-pose, z forward. In N-pose (standing upright,
arms hanging, thumbs forward) every body frame equals ``Bt``. Each segment is a fixed vector in
the frame of the body part it belongs to (Eq. 12); rotations ``R_G_B*`` move them into the
global frame G (x east, y north, z up) and ``R_Sc_G`` into the camera frame.

Rotation names carry frames: ``R_a_b`` maps frame-b coordinates to frame a.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike

from handctl.errors import ShapeError
from handctl.geometry.checks import FloatArray, check_finite, check_points, check_rotation_matrix
from handctl.geometry.rotations import rotation_x, rotation_y, rotation_z

SEGMENT_NAMES: tuple[str, ...] = ("l1", "l2", "l3", "l4", "l5", "l6")
"""State order of the segment-length Kalman filter (Eq. 10): AB, BC, CD, DE, EF, FG."""

SEGMENT_DESCRIPTIONS: dict[str, str] = {
    "l1": "AB: camera centre to the back of the head",
    "l2": "BC: back of the head down to the neck",
    "l3": "CD: neck down to the shoulder line",
    "l4": "DE: along the shoulder line to the right shoulder",
    "l5": "EF: upper arm, shoulder to elbow",
    "l6": "FG: forearm, elbow to wrist",
}

SKELETON_POINTS: tuple[str, ...] = ("A", "B", "C", "D", "E", "F", "G")
"""Point names of Fig. 7: camera, back of head, neck, shoulder line, shoulder, elbow, wrist."""

# Subject facing north: columns are the trunk axes in G = (east, down, north).
R_G_BT_FACING_NORTH: FloatArray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
R_G_BT_FACING_NORTH.setflags(write=False)

_X = np.array([1.0, 0.0, 0.0])
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SegmentLengths:
    """Lengths of the six skeleton segments (Eq. 10), metres.

    Attributes
    ----------
    l1, l2, l3, l4, l5, l6 : float
        AB, BC, CD, DE, EF, FG in metres; each positive and finite.
    """

    l1: float
    l2: float
    l3: float
    l4: float
    l5: float
    l6: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            try:
                v = float(value)
            except (TypeError, ValueError) as exc:
                msg = f"segment length {f.name} must be a number, got {value!r}"
                raise ValueError(msg) from exc
            if not np.isfinite(v) or v <= 0.0:
                raise ValueError(f"segment length {f.name} must be positive and finite, got {v}")
            object.__setattr__(self, f.name, v)

    def as_array(self) -> FloatArray:
        """Return the lengths as the KF state vector.

        Returns
        -------
        ndarray, shape (6,), metres
            ``[l1, l2, l3, l4, l5, l6]``.
        """
        return np.array([getattr(self, n) for n in SEGMENT_NAMES])

    @classmethod
    def from_array(cls, a: ArrayLike) -> SegmentLengths:
        """Build from a state vector.

        Parameters
        ----------
        a : array_like, shape (6,), metres
            ``[l1, ..., l6]``.

        Raises
        ------
        ShapeError
            If ``a`` is not six finite numbers.
        ValueError
            If one of them is not positive.
        """
        arr = check_finite(a, "lengths")
        if arr.shape != (6,):
            raise ShapeError(f"lengths must have shape (6,), got {arr.shape}")
        return cls(*(float(v) for v in arr))

    def as_dict(self) -> dict[str, float]:
        """Return ``{"l1": ..., ..., "l6": ...}`` in metres (for TOML files)."""
        return {n: getattr(self, n) for n in SEGMENT_NAMES}


@dataclass(frozen=True)
class SegmentVectors:
    """Segment vectors of Eq. 12, each in the frame of its body part (metres).

    Attributes
    ----------
    AC_Bh : ndarray, shape (3,)
        Camera to neck in the head frame, ``[0, l2, -l1]``.
    CE_Bt : ndarray, shape (3,)
        Neck to right shoulder in the trunk frame, ``[l4, l3, 0]``.
    EF_Bu : ndarray, shape (3,)
        Shoulder to elbow in the upper-arm frame, ``[0, l5, 0]``.
    FG_Bf : ndarray, shape (3,)
        Elbow to wrist in the forearm frame, ``[0, l6, 0]`` (Eq. 20's ``EF^{Bf}`` means this).
    """

    AC_Bh: FloatArray
    CE_Bt: FloatArray
    EF_Bu: FloatArray
    FG_Bf: FloatArray


def _lengths_array(lengths: SegmentLengths | ArrayLike) -> FloatArray:
    if isinstance(lengths, SegmentLengths):
        return lengths.as_array()
    arr = check_finite(lengths, "lengths")
    if arr.ndim < 1 or arr.shape[-1] != 6:
        raise ShapeError(f"lengths must have shape (..., 6), got {arr.shape}")
    if np.any(arr <= 0.0):
        raise ValueError("lengths must be positive")
    return arr


def segment_vectors(lengths: SegmentLengths | ArrayLike) -> SegmentVectors:
    """Segment vectors of Eq. 12.

    Parameters
    ----------
    lengths : SegmentLengths or array_like, shape (6,), metres

    Returns
    -------
    SegmentVectors
        Four vectors of shape (3,), metres.
    """
    arr = _lengths_array(lengths)
    if arr.shape != (6,):
        raise ShapeError(f"segment_vectors takes one set of lengths, shape (6,), got {arr.shape}")
    l1, l2, l3, l4, l5, l6 = (float(v) for v in arr)
    return SegmentVectors(
        AC_Bh=np.array([0.0, l2, -l1]),
        CE_Bt=np.array([l4, l3, 0.0]),
        EF_Bu=np.array([0.0, l5, 0.0]),
        FG_Bf=np.array([0.0, l6, 0.0]),
    )


def _rotations(**named: ArrayLike) -> list[FloatArray]:
    # A loose tolerance: IMU orientations arrive as float32-ish quaternions.
    return [check_rotation_matrix(R, name, atol=1e-4) for name, R in named.items()]


def measurement_matrix(
    R_Sc_G: ArrayLike,
    R_G_Bh: ArrayLike,
    R_G_Bt: ArrayLike,
    R_G_Bu: ArrayLike,
    R_G_Bf: ArrayLike,
) -> FloatArray:
    """Linear measurement matrix H of Eq. 16: wrist in camera ``z = H @ [l1..l6]``.

    Column k is the unit direction of segment k in the camera frame; Eq. 13 is linear in the
    lengths because every segment is a fixed axis of its body frame scaled by its length.

    Parameters
    ----------
    R_Sc_G : array_like, shape (3, 3) or (T, 3, 3)
        Global to camera.
    R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf : array_like, shape (3, 3) or (T, 3, 3)
        Head, trunk, upper-arm and forearm frames to global. Leading dimensions broadcast.

    Returns
    -------
    ndarray, shape (..., 3, 6), dimensionless
    """
    R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf = _rotations(
        R_Sc_G=R_Sc_G, R_G_Bh=R_G_Bh, R_G_Bt=R_G_Bt, R_G_Bu=R_G_Bu, R_G_Bf=R_G_Bf
    )
    cols_G = [
        R_G_Bh @ -_Z,  # l1: camera back to the back of the head
        R_G_Bh @ _Y,  # l2: down to the neck
        R_G_Bt @ _Y,  # l3: down to the shoulder line
        R_G_Bt @ _X,  # l4: across to the right shoulder
        R_G_Bu @ _Y,  # l5: upper arm
        R_G_Bf @ _Y,  # l6: forearm
    ]
    cols_G = np.broadcast_arrays(*cols_G)
    H_G = np.stack(cols_G, axis=-1)
    return R_Sc_G @ H_G


def wrist_in_camera(
    R_Sc_G: ArrayLike,
    R_G_Bh: ArrayLike,
    R_G_Bt: ArrayLike,
    R_G_Bu: ArrayLike,
    R_G_Bf: ArrayLike,
    lengths: SegmentLengths | ArrayLike,
) -> FloatArray:
    """Wrist position G in the camera frame, Eq. 13 without noise.

    ``z = R_Sc_G (R_G_Bh AC^Bh + R_G_Bt CE^Bt + R_G_Bu EF^Bu + R_G_Bf FG^Bf)``.

    Parameters
    ----------
    R_Sc_G : array_like, shape (3, 3) or (T, 3, 3)
        Global to camera.
    R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf : array_like, shape (3, 3) or (T, 3, 3)
        Body frames to global. Leading dimensions broadcast.
    lengths : SegmentLengths or array_like, shape (6,) or (T, 6), metres

    Returns
    -------
    ndarray, shape (..., 3), metres
        Wrist in the camera frame (origin at the camera centre A).
    """
    H = measurement_matrix(R_Sc_G, R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf)
    x = _lengths_array(lengths)
    return np.einsum("...ij,...j->...i", H, x)


def skeleton_points_G(
    R_G_Bh: ArrayLike,
    R_G_Bt: ArrayLike,
    R_G_Bu: ArrayLike,
    R_G_Bf: ArrayLike,
    lengths: SegmentLengths | ArrayLike,
    p_G_A: ArrayLike | None = None,
) -> dict[str, FloatArray]:
    """Positions of the skeleton points A..G in the global frame.

    Parameters
    ----------
    R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf : array_like, shape (3, 3) or (T, 3, 3)
        Body frames to global. Leading dimensions broadcast.
    lengths : SegmentLengths or array_like, shape (6,) or (T, 6), metres
    p_G_A : array_like, shape (3,) or (T, 3), metres, optional
        Camera centre A in G; zeros if omitted.

    Returns
    -------
    dict of str to ndarray, shape (..., 3), metres
        Keys ``"A"`` .. ``"G"`` (see :data:`SKELETON_POINTS`); E is the shoulder, F the elbow,
        G the wrist.
    """
    R_G_Bh, R_G_Bt, R_G_Bu, R_G_Bf = _rotations(
        R_G_Bh=R_G_Bh, R_G_Bt=R_G_Bt, R_G_Bu=R_G_Bu, R_G_Bf=R_G_Bf
    )
    x = _lengths_array(lengths)
    p_A = np.zeros(3) if p_G_A is None else check_points(p_G_A, "p_G_A")
    l1, l2, l3, l4, l5, l6 = (x[..., k, None] for k in range(6))
    steps = [
        l1 * (R_G_Bh @ -_Z),
        l2 * (R_G_Bh @ _Y),
        l3 * (R_G_Bt @ _Y),
        l4 * (R_G_Bt @ _X),
        l5 * (R_G_Bu @ _Y),
        l6 * (R_G_Bf @ _Y),
    ]
    shape = np.broadcast_shapes(p_A.shape, *(s.shape for s in steps))
    points = {"A": np.broadcast_to(p_A, shape).copy()}
    current = points["A"]
    for name, step in zip(SKELETON_POINTS[1:], steps, strict=True):
        current = current + step
        points[name] = current
    return points


def elbow_rotation(flexion: ArrayLike, pronation: ArrayLike) -> FloatArray:
    """Forearm relative to upper arm, ``R_Bu_Bf = Rx(flexion) @ Ry(-pronation)``.

    Signs: positive ``flexion`` turns the forearm's long axis (+y, down in N-pose) towards +z,
    bringing the hand forward; positive ``pronation`` turns the thumb (+z of the forearm in
    N-pose) medially, towards -x, as anatomical pronation of the right forearm does. The elbow
    is the paper's 1-DoF hinge; pronation is the forearm's twist about its own axis, which the
    forearm IMU sees.

    Parameters
    ----------
    flexion, pronation : array_like, shape (...), rad
        Broadcast together.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    return rotation_x(flexion) @ rotation_y(-np.asarray(pronation, dtype=np.float64))


def upper_arm_rotation(
    flexion: ArrayLike, abduction: ArrayLike, internal_rotation: ArrayLike
) -> FloatArray:
    """Upper arm relative to trunk, ``R_Bt_Bu = Rx(flexion) @ Rz(-abduction) @ Ry(-internal)``.

    An intrinsic X-Z'-Y'' sequence. Signs: positive ``flexion`` raises the arm forward (its +y
    axis turns towards +z); positive ``abduction`` raises it sideways (+y turns towards +x);
    positive ``internal_rotation`` turns the front of the arm (+z) medially, towards -x.

    Parameters
    ----------
    flexion, abduction, internal_rotation : array_like, shape (...), rad
        Broadcast together.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    abd = np.asarray(abduction, dtype=np.float64)
    rot = np.asarray(internal_rotation, dtype=np.float64)
    return rotation_x(flexion) @ rotation_z(-abd) @ rotation_y(-rot)


def head_rotation(yaw: ArrayLike, pitch: ArrayLike, roll: ArrayLike) -> FloatArray:
    """Head relative to trunk, ``R_Bt_Bh = Ry(yaw) @ Rx(-pitch) @ Rz(roll)``.

    An intrinsic Y-X'-Z'' sequence (the trunk's y axis points down). Signs: positive ``yaw``
    turns the face to the right (+z towards +x); positive ``pitch`` looks down (+z towards +y);
    positive ``roll`` tilts the top of the head to the right (-y towards +x).

    Parameters
    ----------
    yaw, pitch, roll : array_like, shape (...), rad
        Broadcast together.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    p = np.asarray(pitch, dtype=np.float64)
    return rotation_y(yaw) @ rotation_x(-p) @ rotation_z(roll)


def wrist_rotation(flexion: ArrayLike, radial_deviation: ArrayLike) -> FloatArray:
    """Hand frame relative to forearm, ``R_Bf_H = Rz(flexion) @ Rx(radial_deviation)``.

    At zero angles the hand frame H of :mod:`handctl.body.hand` (x dorsal, y distal, z radial)
    equals ``Bf``. Signs: positive ``flexion`` turns the fingers (+y) towards the palm (-x);
    positive ``radial_deviation`` turns them towards the thumb side (+z). The forearm's twist
    is in :func:`elbow_rotation`.

    Parameters
    ----------
    flexion, radial_deviation : array_like, shape (...), rad
        Broadcast together.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    return rotation_z(flexion) @ rotation_x(radial_deviation)
