"""Elementary rotation matrices, SO(3)'s exponential and logarithm, the geodesic angle between
rotations, angle wrapping."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from handctl.geometry.checks import FloatArray, check_finite, check_points, check_rotation_matrix
from handctl.geometry.quaternions import (
    matrix_from_quaternion,
    quaternion_from_matrix,
    quaternion_from_rotvec,
    rotvec_from_quaternion,
)


def _elementary(angle: ArrayLike, axis: int) -> FloatArray:
    a = check_finite(angle, "angle")
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((*a.shape, 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rotation_x(angle: ArrayLike) -> FloatArray:
    """Right-handed rotation by ``angle`` about the x axis.

    Parameters
    ----------
    angle : array_like, shape (...), rad

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``[[1, 0, 0], [0, c, -s], [0, s, c]]``; it turns +y towards +z for a positive angle.
    """
    return _elementary(angle, 0)


def rotation_y(angle: ArrayLike) -> FloatArray:
    """Right-handed rotation by ``angle`` about the y axis (turns +z towards +x).

    Parameters
    ----------
    angle : array_like, shape (...), rad

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    return _elementary(angle, 1)


def rotation_z(angle: ArrayLike) -> FloatArray:
    """Right-handed rotation by ``angle`` about the z axis (turns +x towards +y).

    Parameters
    ----------
    angle : array_like, shape (...), rad

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    return _elementary(angle, 2)


def skew(v: ArrayLike) -> FloatArray:
    """Cross-product matrix: ``skew(v) @ u == np.cross(v, u)``.

    Parameters
    ----------
    v : array_like, shape (..., 3)

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    v = check_points(v, "v")
    S = np.zeros((*v.shape[:-1], 3, 3))
    S[..., 0, 1] = -v[..., 2]
    S[..., 0, 2] = v[..., 1]
    S[..., 1, 0] = v[..., 2]
    S[..., 1, 2] = -v[..., 0]
    S[..., 2, 0] = -v[..., 1]
    S[..., 2, 1] = v[..., 0]
    return S


def rotation_from_rotvec(v: ArrayLike) -> FloatArray:
    """The rotation matrix of a rotation vector (SO(3)'s exponential map).

    Parameters
    ----------
    v : array_like, shape (..., 3), rad
        Axis times angle.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    return np.asarray(matrix_from_quaternion(quaternion_from_rotvec(v)))


def rotvec_from_rotation(R: ArrayLike) -> FloatArray:
    """The rotation vector of a rotation matrix, angle in [0, pi] (SO(3)'s logarithm).

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)

    Returns
    -------
    ndarray, shape (..., 3), rad
    """
    return rotvec_from_quaternion(quaternion_from_matrix(R))


def rotation_angle(R1: ArrayLike, R2: ArrayLike) -> FloatArray:
    """Geodesic angle between two rotations, the angle of ``R1^T R2``.

    Computed with ``atan2(sin, cos)`` so it stays accurate near 0 and near pi, where
    ``arccos((trace - 1) / 2)`` loses half its digits.

    Parameters
    ----------
    R1, R2 : array_like, shape (..., 3, 3)
        Rotation matrices; leading dimensions broadcast.

    Returns
    -------
    ndarray, shape (...), rad in [0, pi]
    """
    R1 = check_rotation_matrix(R1, "R1", atol=1e-5)
    R2 = check_rotation_matrix(R2, "R2", atol=1e-5)
    M = np.swapaxes(R1, -1, -2) @ R2
    cos = (np.trace(M, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]],
        axis=-1,
    )
    sin = np.linalg.norm(vee, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Angles wrapped into [-pi, pi).

    Parameters
    ----------
    angle : array_like, shape (...), rad
        NaN stays NaN.

    Returns
    -------
    ndarray, same shape, rad
    """
    return (np.asarray(angle, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi
