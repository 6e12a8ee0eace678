"""Input validators for arrays of points, quaternions and rotation matrices.

Every public function of :mod:`handctl.geometry` and :mod:`handctl.body` validates its array
arguments with these, so a wrong shape or a NaN fails at the call that caused it with a
:class:`handctl.errors.ShapeError` naming the argument and the shape it got.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from handctl.errors import ShapeError

FloatArray = NDArray[np.float64]


def _as_float(x: ArrayLike, name: str) -> FloatArray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be a numeric array, got {type(x).__name__}") from exc
    return arr


def check_finite(x: ArrayLike, name: str = "x") -> FloatArray:
    """Return ``x`` as a float64 array, raising if any element is NaN or infinite.

    Parameters
    ----------
    x : array_like, any shape
        Values to check.
    name : str
        Argument name used in the error message.

    Returns
    -------
    ndarray, same shape as ``x``, float64

    Raises
    ------
    ShapeError
        If ``x`` is not numeric or holds a non-finite value.
    """
    arr = _as_float(x, name)
    if not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise ShapeError(
            f"{name} must be finite, got {bad} non-finite value(s) in shape {arr.shape}"
        )
    return arr


def check_shape(x: ArrayLike, trailing: tuple[int, ...], name: str = "x") -> FloatArray:
    """Return ``x`` as a finite float64 array whose trailing dimensions equal ``trailing``.

    Parameters
    ----------
    x : array_like, shape (..., *trailing)
        Values to check; any number of leading dimensions.
    trailing : tuple of int
        Required trailing shape, e.g. ``(3, 3)``.
    name : str
        Argument name used in the error message.

    Returns
    -------
    ndarray, float64

    Raises
    ------
    ShapeError
        On a wrong shape or a non-finite value.
    """
    arr = _as_float(x, name)
    k = len(trailing)
    if arr.ndim < k or tuple(arr.shape[arr.ndim - k :]) != tuple(trailing):
        want = ", ".join(["..."] + [str(d) for d in trailing])
        raise ShapeError(f"{name} must have shape ({want}), got {arr.shape}")
    return check_finite(arr, name)


def check_points(p: ArrayLike, name: str = "points", n: int | None = None) -> FloatArray:
    """Validate 3-D points: shape (..., 3), or (..., n, 3) when ``n`` is given.

    Parameters
    ----------
    p : array_like, shape (..., 3) or (..., n, 3), metres
        Points or vectors.
    name : str
        Argument name used in the error message.
    n : int, optional
        Required number of points (second-to-last dimension).

    Returns
    -------
    ndarray, float64

    Raises
    ------
    ShapeError
        On a wrong shape or a non-finite value.
    """
    return check_shape(p, (3,) if n is None else (n, 3), name)


def check_quaternion(
    q: ArrayLike, name: str = "q", *, normalize: bool = False, atol: float = 1e-6
) -> FloatArray:
    """Validate (w, x, y, z) quaternions of shape (..., 4).

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Hamilton quaternions, scalar first.
    name : str
        Argument name used in the error message.
    normalize : bool
        If True, return unit-norm copies (sensor quaternions are a little off unit norm);
        if False, require unit norm within ``atol``.
    atol : float
        Tolerance on ``| |q| - 1 |`` when ``normalize`` is False.

    Returns
    -------
    ndarray, shape (..., 4), float64

    Raises
    ------
    ShapeError
        On a wrong shape or a non-finite value.
    ValueError
        A (near-)zero norm, or (``normalize=False``) a norm other than one.
    """
    arr = check_shape(q, (4,), name)
    norm = np.linalg.norm(arr, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ShapeError(f"{name} must have non-zero norm, got a zero quaternion in {arr.shape}")
    if normalize:
        return arr / norm
    worst = float(np.max(np.abs(norm - 1.0))) if norm.size else 0.0
    if worst > atol:
        raise ValueError(f"{name} must have unit norm, got |norm - 1| = {worst:.3g}")
    return arr


def check_rotation_matrix(R: ArrayLike, name: str = "R", atol: float = 1e-6) -> FloatArray:
    """Validate rotation matrices of shape (..., 3, 3): orthonormal with determinant +1.

    Parameters
    ----------
    R : array_like, shape (..., 3, 3)
        Rotation matrices.
    name : str
        Argument name used in the error message.
    atol : float
        Tolerance on ``R^T R - I`` (max abs element) and on ``det R - 1``.

    Returns
    -------
    ndarray, shape (..., 3, 3), float64

    Raises
    ------
    ShapeError
        On a wrong shape or a non-finite value.
    ValueError
        A matrix that is not a proper rotation.
    """
    arr = check_shape(R, (3, 3), name)
    if arr.size == 0:
        return arr
    ortho = float(np.max(np.abs(np.swapaxes(arr, -1, -2) @ arr - np.eye(3))))
    if ortho > atol:
        raise ValueError(f"{name} must be orthonormal, got max |R^T R - I| = {ortho:.3g}")
    det = float(np.max(np.abs(np.linalg.det(arr) - 1.0)))
    if det > atol:
        raise ShapeError(f"{name} must have determinant +1 (a rotation, not a reflection)")
    return arr
