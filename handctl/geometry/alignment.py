"""Rigid alignment of corresponding point sets (Kabsch / Arun SVD, the paper's Eq. 14).

Both functions return the rotation that maps the second point set onto the first,
``a_i ~ R_a_b @ b_i`` (+ ``t_a_b``), in line with the ``R_a_b`` naming of the rest of handctl.
They vectorise over leading dimensions: (..., N, 3) in, (..., 3, 3) out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from handctl.errors import ShapeError
from handctl.geometry.checks import FloatArray, check_finite, check_shape


@dataclass(frozen=True, eq=False)
class RigidAlignment:
    """Result of :func:`kabsch`: ``a ~ R_a_b @ b + t_a_b``.

    Attributes
    ----------
    R_a_b : ndarray, shape (..., 3, 3)
        Rotation from frame b (second point set) to frame a (first point set).
    t_a_b : ndarray, shape (..., 3), metres
        Origin of frame b expressed in frame a.
    rmsd_m : ndarray or float, shape (...), metres
        Root of the (weighted) mean squared residual after alignment.
    """

    R_a_b: FloatArray
    t_a_b: FloatArray
    rmsd_m: FloatArray | float

    def apply(self, points_b: ArrayLike) -> FloatArray:
        """Map points from frame b to frame a.

        Parameters
        ----------
        points_b : array_like, shape (..., N, 3), metres

        Returns
        -------
        ndarray, shape (..., N, 3), metres
        """
        p = check_shape(points_b, (3,), "points_b")
        return p @ np.swapaxes(self.R_a_b, -1, -2) + self.t_a_b[..., None, :]


def _pair(
    points_a: ArrayLike, points_b: ArrayLike, min_points: int
) -> tuple[FloatArray, FloatArray]:
    a = check_shape(points_a, (3,), "points_a")
    b = check_shape(points_b, (3,), "points_b")
    if a.ndim < 2 or b.ndim < 2:
        raise ShapeError(f"point sets must have shape (..., N, 3), got {a.shape} and {b.shape}")
    if a.shape[-2] != b.shape[-2]:
        raise ShapeError(
            f"point sets must have the same number of points, got {a.shape} and {b.shape}"
        )
    if a.shape[-2] < min_points:
        raise ShapeError(f"need at least {min_points} point pairs, got {a.shape[-2]}")
    return a, b


def _svd_rotation(H: FloatArray) -> FloatArray:
    # H = sum_i b_i a_i^T. R = V diag(1, 1, d) U^T with d = det(V U^T) keeps det R = +1 when
    # the best orthogonal fit would be a reflection (noisy or planar points).
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0.0, 1.0, d)
    D = np.zeros((*H.shape[:-2], 3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return V @ D @ np.swapaxes(U, -1, -2)


def rotation_from_centered(A: ArrayLike, B: ArrayLike) -> FloatArray:
    """Rotation between two centred point sets, the paper's Eq. 14 (Arun et al. SVD).

    With one point per row, ``[U, S, V] = SVD(B^T A)`` and ``R = V U^T``; the returned ``R``
    satisfies ``A[i] ~ R @ B[i]``, i.e. it is ``R_A_B`` mapping B's frame into A's. For the
    camera-to-board calibration (A: tag centres in the board frame Sp, B: the same tags in the
    camera frame Sc) this is ``R_Sp_Sc``, the paper's ``R_{S^c}^{S^p}``. A reflection fix keeps
    ``det R = +1``. The caller centres the points (or, as the hand frame does, expresses both
    sets about one corresponding point); nothing is subtracted here.

    Parameters
    ----------
    A, B : array_like, shape (..., N, 3)
        Corresponding points, N >= 2 and not all collinear for a unique answer.

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    a, b = _pair(A, B, min_points=2)
    return _svd_rotation(np.swapaxes(b, -1, -2) @ a)


def kabsch(
    points_a: ArrayLike, points_b: ArrayLike, weights: ArrayLike | None = None
) -> RigidAlignment:
    """Least-squares rigid transform minimising ``sum_i w_i ||a_i - (R b_i + t)||^2``.

    Parameters
    ----------
    points_a : array_like, shape (..., N, 3)
        Target points (frame a), N >= 3.
    points_b : array_like, shape (..., N, 3)
        Source points (frame b), same N.
    weights : array_like, shape (N,) or (..., N), optional
        Non-negative per-pair weights with a positive sum; uniform if omitted.

    Returns
    -------
    RigidAlignment
        ``R_a_b`` (..., 3, 3) with det +1 (reflection fix), ``t_a_b`` (..., 3) and ``rmsd_m``.
        Collinear points leave the rotation about their line undetermined.

    Raises
    ------
    ShapeError
        On mismatched shapes, fewer than 3 pairs, or NaN.
    ValueError
        Negative weights, or weights that sum to zero.
    """
    a, b = _pair(points_a, points_b, min_points=3)
    n = a.shape[-2]
    if weights is None:
        w = np.full(n, 1.0 / n)
    else:
        w = check_finite(weights, "weights")
        if w.ndim < 1 or w.shape[-1] != n:
            raise ShapeError(f"weights must have shape (..., {n}), got {w.shape}")
        if np.any(w < 0.0):
            raise ValueError("weights must be non-negative")
        total = w.sum(axis=-1, keepdims=True)
        if np.any(total <= 0.0):
            raise ValueError("weights must have a positive sum")
        w = w / total
    ca = np.einsum("...n,...nk->...k", w, a)
    cb = np.einsum("...n,...nk->...k", w, b)
    a0 = a - ca[..., None, :]
    b0 = b - cb[..., None, :]
    H = np.einsum("...n,...ni,...nj->...ij", w, b0, a0)
    R = _svd_rotation(H)
    t = ca - np.einsum("...ij,...j->...i", R, cb)
    resid = a - (b @ np.swapaxes(R, -1, -2) + t[..., None, :])
    rmsd = np.sqrt(np.einsum("...n,...n->...", w, np.sum(resid**2, axis=-1)))
    return RigidAlignment(R_a_b=R, t_a_b=t, rmsd_m=rmsd if rmsd.ndim else float(rmsd))
