"""The validators raise ShapeError naming the argument and the shape they got."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.errors import ShapeError
from handctl.geometry import (
    check_finite,
    check_points,
    check_quaternion,
    check_rotation_matrix,
    rotation_z,
)


def test_check_points_shapes() -> None:
    assert check_points(np.zeros((2, 5, 3)), "p").shape == (2, 5, 3)
    assert check_points(np.zeros((5, 3)), "p", n=5).dtype == np.float64
    with pytest.raises(ShapeError, match=r"joints must have shape \(\.\.\., 3\), got \(5, 2\)"):
        check_points(np.zeros((5, 2)), "joints")
    with pytest.raises(
        ShapeError, match=r"joints must have shape \(\.\.\., 23, 3\), got \(22, 3\)"
    ):
        check_points(np.zeros((22, 3)), "joints", n=23)
    with pytest.raises(ShapeError, match="joints must be finite, got 1 non-finite"):
        check_points([[0.0, np.inf, 0.0]], "joints")
    with pytest.raises(ShapeError, match="numeric"):
        check_points([["a", "b", "c"]], "joints")


def test_check_finite() -> None:
    np.testing.assert_array_equal(check_finite([1, 2], "x"), [1.0, 2.0])
    with pytest.raises(ShapeError, match="x must be finite"):
        check_finite([1.0, np.nan], "x")


def test_check_quaternion_norms() -> None:
    q = np.array([2.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(check_quaternion(q, normalize=True), [1.0, 0, 0, 0])
    with pytest.raises(ValueError, match="q_G_S must have unit norm"):
        check_quaternion(q, "q_G_S")
    with pytest.raises(ShapeError, match=r"got \(3, 3\)"):
        check_quaternion(np.eye(3), "q")
    with pytest.raises(ShapeError, match="non-zero"):
        check_quaternion(np.zeros(4), "q", normalize=True)


def test_check_rotation_matrix() -> None:
    R = rotation_z(np.linspace(0, 3, 4))
    assert check_rotation_matrix(R).shape == (4, 3, 3)
    with pytest.raises(ValueError, match="R_G_S must be orthonormal"):
        check_rotation_matrix(R * 1.01, "R_G_S")
    with pytest.raises(ShapeError, match="determinant"):
        check_rotation_matrix(-np.eye(3))
    with pytest.raises(ShapeError, match=r"R must have shape \(\.\.\., 3, 3\), got \(3, 4\)"):
        check_rotation_matrix(np.zeros((3, 4)))
    nan = np.eye(3)
    nan[0, 0] = np.nan
    with pytest.raises(ShapeError, match="finite"):
        check_rotation_matrix(nan)
