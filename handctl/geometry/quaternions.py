"""Quaternions in handctl's convention: (w, x, y, z), Hamilton product, unit norm.

``q`` represents the rotation ``R(q)``; if ``q = q_a_b`` then ``v_a = R(q) @ v_b``, and
``q_a_c = quaternion_multiply(q_a_b, q_b_c)``. SciPy's scalar-last order appears only at the
two conversion functions here. All functions vectorise over leading dimensions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import ArrayLike

from handctl.errors import ShapeError
from handctl.geometry.checks import (
    FloatArray,
    check_finite,
    check_points,
    check_quaternion,
    check_rotation_matrix,
    check_shape,
)

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation


def quaternion_multiply(q1: ArrayLike, q2: ArrayLike) -> FloatArray:
    """Hamilton product ``q1 ⊗ q2``, so that ``R(q1 ⊗ q2) = R(q1) @ R(q2)``.

    Parameters
    ----------
    q1, q2 : array_like, shape (..., 4)
        (w, x, y, z); leading dimensions broadcast. Not normalised.

    Returns
    -------
    ndarray, shape (..., 4)
    """
    a = check_shape(q1, (4,), "q1")
    b = check_shape(q2, (4,), "q2")
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quaternion_conjugate(q: ArrayLike) -> FloatArray:
    """Conjugate ``(w, -x, -y, -z)``; the inverse rotation for a unit quaternion.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)
    """
    return check_shape(q, (4,), "q") * np.array([1.0, -1.0, -1.0, -1.0])


def quaternion_normalize(q: ArrayLike) -> FloatArray:
    """Scale to unit norm.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)

    Raises
    ------
    ShapeError
        On a zero or non-finite quaternion.
    """
    return check_quaternion(q, "q", normalize=True)


def quaternion_canonical(q: ArrayLike) -> FloatArray:
    """Unit quaternion with ``w >= 0`` (one of the two that represent the rotation).

    For ``w == 0`` the first non-zero of x, y, z is made positive so the choice is unique.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 4)
    """
    q = check_quaternion(q, "q", normalize=True)
    first = np.take_along_axis(q, np.argmax(q != 0.0, axis=-1)[..., None], axis=-1)[..., 0]
    flip = (q[..., 0] < 0.0) | ((q[..., 0] == 0.0) & (first < 0.0))
    return np.where(flip[..., None], -q, q)


def matrix_from_quaternion(q: ArrayLike) -> FloatArray:
    """Rotation matrix of a quaternion (normalised first).

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    q = check_quaternion(q, "q", normalize=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty((*q.shape[:-1], 3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def _to_scipy_order(q: FloatArray) -> FloatArray:
    return np.roll(q, -1, axis=-1)


def _from_scipy_order(q: FloatArray) -> FloatArray:
    return np.roll(q, 1, axis=-1)


def quaternion_from_matrix(R: ArrayLike, atol: float = 1e-5) -> FloatArray:
    """Quaternion of a rotation matrix, canonical (``w >= 0``).

    Uses SciPy's branch-selecting method, accurate for every angle including pi.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
        Rotation matrices, orthonormal within ``atol``.
    atol : float
        Tolerance of the rotation-matrix check.

    Returns
    -------
    ndarray, shape (..., 4)
    """
    from scipy.spatial.transform import Rotation

    R = check_rotation_matrix(R, "R", atol=atol)
    lead = R.shape[:-2]
    flat = R.reshape(-1, 3, 3)
    if flat.shape[0] == 0:
        return np.zeros((*lead, 4))
    q = _from_scipy_order(Rotation.from_matrix(flat).as_quat())
    return quaternion_canonical(q.reshape(*lead, 4))


def quaternion_from_scipy(rot: Rotation) -> FloatArray:
    """(w, x, y, z) quaternion(s) of a SciPy ``Rotation``.

    Parameters
    ----------
    rot : scipy.spatial.transform.Rotation
        Single or stacked.

    Returns
    -------
    ndarray, shape (4,) or (N, 4)
    """
    from scipy.spatial.transform import Rotation

    if not isinstance(rot, Rotation):
        raise TypeError(f"rot must be a scipy Rotation, got {type(rot).__name__}")
    return _from_scipy_order(np.asarray(rot.as_quat(), dtype=np.float64))


def scipy_from_quaternion(q: ArrayLike) -> Rotation:
    """SciPy ``Rotation`` of (w, x, y, z) quaternion(s).

    Parameters
    ----------
    q : array_like, shape (4,) or (N, 4)

    Returns
    -------
    scipy.spatial.transform.Rotation
    """
    from scipy.spatial.transform import Rotation

    q = check_quaternion(q, "q", normalize=True)
    if q.ndim > 2:
        raise ShapeError(f"q must have shape (4,) or (N, 4) for scipy, got {q.shape}")
    return Rotation.from_quat(_to_scipy_order(q))


def quaternion_from_rotvec(v: ArrayLike) -> FloatArray:
    """Quaternion of a rotation vector (axis times angle).

    Parameters
    ----------
    v : array_like, shape (..., 3), rad

    Returns
    -------
    ndarray, shape (..., 4)
        Canonical for angles up to pi.
    """
    v = check_points(v, "v")
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    # sin(a/2)/a = sinc(a / (2 pi)) / 2 with numpy's normalised sinc: exact at a = 0.
    xyz = v * (0.5 * np.sinc(angle / (2.0 * np.pi)))
    return np.concatenate([np.cos(angle / 2.0), xyz], axis=-1)


def rotvec_from_quaternion(q: ArrayLike) -> FloatArray:
    """Rotation vector (axis times angle, angle in [0, pi]) of a quaternion.

    Parameters
    ----------
    q : array_like, shape (..., 4)

    Returns
    -------
    ndarray, shape (..., 3), rad
    """
    q = quaternion_canonical(q)
    w = q[..., :1]
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, w)
    small = s < 1e-8
    # angle / s -> 2 / w as s -> 0 (w -> 1); the series term keeps it exact to rounding.
    scale = np.where(small, 2.0 / w - (2.0 / 3.0) * s**2 / w**3, angle / np.where(small, 1.0, s))
    return xyz * scale


def quaternion_from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> FloatArray:
    """Quaternion of a rotation by ``angle`` about ``axis``.

    Parameters
    ----------
    axis : array_like, shape (3,) or (..., 3)
        Rotation axis; normalised here, must be non-zero.
    angle : array_like, shape (...), rad
        Broadcast against the axis' leading dimensions.

    Returns
    -------
    ndarray, shape (..., 4)
    """
    axis = check_points(axis, "axis")
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("axis must be non-zero")
    a = check_finite(angle, "angle")[..., None]
    unit = axis / n
    half = a / 2.0
    xyz = np.sin(half) * unit
    w = np.broadcast_to(np.cos(half), (*xyz.shape[:-1], 1))
    return np.concatenate([w, xyz], axis=-1)


def quaternion_angle(q1: ArrayLike, q2: ArrayLike) -> FloatArray:
    """Geodesic angle between two orientations, blind to the sign of either quaternion.

    ``2 atan2(|vec(q1* ⊗ q2)|, |w(q1* ⊗ q2)|)``, accurate near 0 where ``2 arccos|dot|`` is not.

    Parameters
    ----------
    q1, q2 : array_like, shape (..., 4)
        Leading dimensions broadcast.

    Returns
    -------
    ndarray, shape (...), rad in [0, pi]
    """
    a = check_quaternion(q1, "q1", normalize=True)
    b = check_quaternion(q2, "q2", normalize=True)
    r = quaternion_multiply(quaternion_conjugate(a), b)
    return 2.0 * np.arctan2(np.linalg.norm(r[..., 1:], axis=-1), np.abs(r[..., 0]))


def quaternion_slerp(q0: ArrayLike, q1: ArrayLike, t: ArrayLike) -> FloatArray:
    """Spherical linear interpolation along the shorter arc.

    Parameters
    ----------
    q0, q1 : array_like, shape (..., 4)
        End orientations (t = 0 and t = 1).
    t : array_like, shape (...)
        Interpolation parameter; values outside [0, 1] extrapolate. Broadcasts with the
        quaternions' leading dimensions.

    Returns
    -------
    ndarray, shape (..., 4), unit norm
    """
    a = check_quaternion(q0, "q0", normalize=True)
    b = check_quaternion(q1, "q1", normalize=True)
    tt = check_finite(t, "t")[..., None]
    delta = quaternion_multiply(quaternion_conjugate(a), b)
    step = quaternion_from_rotvec(tt * rotvec_from_quaternion(delta))
    return quaternion_normalize(quaternion_multiply(a, step))


def quaternion_rotate(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """Rotate vectors: ``R(q) @ v``.

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Normalised first.
    v : array_like, shape (..., 3)
        Leading dimensions broadcast with ``q``'s.

    Returns
    -------
    ndarray, shape (..., 3)
    """
    q = check_quaternion(q, "q", normalize=True)
    v = check_points(v, "v")
    w = q[..., :1]
    u = q[..., 1:]
    uv = np.cross(u, v)
    return v + 2.0 * (w * uv + np.cross(u, uv))


def angular_velocity_from_quaternions(
    q: ArrayLike, t_s: ArrayLike, frame: Literal["body", "global"] = "body"
) -> FloatArray:
    """Angular velocity from a sequence of orientations ``q = q_G_S(t)``.

    Central differences on the rotation group: ``omega_k = log(q_{k-1}* ⊗ q_{k+1}) / (t_{k+1} -
    t_{k-1})`` in the body (sensor) frame, what a gyroscope measures; ``log(q_{k+1} ⊗ q_{k-1}*)``
    for the global frame. The first and last samples use one-sided differences. Exact for a
    constant angular velocity.

    Parameters
    ----------
    q : array_like, shape (T, 4)
        Orientations sensor-to-global, T >= 2; each step must turn by less than pi.
    t_s : array_like, shape (T,), seconds
        Strictly increasing sample times.
    frame : {"body", "global"}
        Frame the angular velocity is expressed in.

    Returns
    -------
    ndarray, shape (T, 3), rad/s
    """
    q = check_quaternion(q, "q", normalize=True)
    t = check_finite(t_s, "t_s")
    if q.ndim != 2 or q.shape[0] < 2:
        raise ShapeError(f"q must have shape (T, 4) with T >= 2, got {q.shape}")
    if t.shape != (q.shape[0],):
        raise ShapeError(f"t_s must have shape ({q.shape[0]},), got {t.shape}")
    if np.any(np.diff(t) <= 0.0):
        raise ValueError("t_s must be strictly increasing")
    if frame not in ("body", "global"):
        raise ValueError(f"frame must be 'body' or 'global', got {frame!r}")
    idx = np.arange(q.shape[0])
    lo = np.maximum(idx - 1, 0)
    hi = np.minimum(idx + 1, q.shape[0] - 1)
    if frame == "body":
        delta = quaternion_multiply(quaternion_conjugate(q[lo]), q[hi])
    else:
        delta = quaternion_multiply(q[hi], quaternion_conjugate(q[lo]))
    return rotvec_from_quaternion(delta) / (t[hi] - t[lo])[:, None]
