"""Elementary rotations, geodesic angles, Kabsch and the paper's Eq. 14."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from handctl.errors import ShapeError
from handctl.geometry import (
    kabsch,
    rotation_angle,
    rotation_from_centered,
    rotation_from_rotvec,
    rotation_x,
    rotation_y,
    rotation_z,
    rotvec_from_rotation,
    skew,
    wrap_angle,
)

SEEDS = st.integers(min_value=0, max_value=2**32 - 1)


def random_rotations(seed: int, n: int) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


@settings(max_examples=30, deadline=None)
@given(SEEDS)
def test_exp_and_log_of_so3_match_scipy_and_invert(seed: int) -> None:
    rng = np.random.default_rng(seed)
    axis = rng.standard_normal((5, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    v = axis * rng.uniform(0.0, np.pi - 1e-6, (5, 1))
    v[0] = 1e-12 * axis[0]  # near the identity
    R = rotation_from_rotvec(v)
    np.testing.assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rotvec_from_rotation(R), v, atol=1e-9)
    # Angles past pi come back as the same rotation the short way round.
    long = axis[1] * (2 * np.pi - 0.5)
    np.testing.assert_allclose(
        rotvec_from_rotation(rotation_from_rotvec(long)), -0.5 * axis[1], atol=1e-9
    )


def test_elementary_rotations_follow_right_hand_rule() -> None:
    a = np.pi / 2
    np.testing.assert_allclose(rotation_x(a) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(rotation_y(a) @ [0, 0, 1], [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(rotation_z(a) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    for axis, fn in zip("xyz", (rotation_x, rotation_y, rotation_z), strict=True):
        np.testing.assert_allclose(fn(0.7), Rotation.from_euler(axis, 0.7).as_matrix(), atol=1e-15)


def test_elementary_rotations_vectorise() -> None:
    angles = np.linspace(-3.0, 3.0, 12).reshape(3, 4)
    R = rotation_z(angles)
    assert R.shape == (3, 4, 3, 3)
    np.testing.assert_allclose(R[2, 1], rotation_z(angles[2, 1]))
    np.testing.assert_allclose(rotation_angle(np.eye(3), R), np.abs(angles), atol=1e-12)


def test_skew_is_cross_product() -> None:
    rng = np.random.default_rng(0)
    v, u = rng.standard_normal((2, 10, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", skew(v), u), np.cross(v, u), atol=1e-14)


@settings(max_examples=25, deadline=None)
@given(SEEDS)
def test_rotation_angle_matches_scipy_including_near_pi(seed: int) -> None:
    R1, R2 = random_rotations(seed, 20).reshape(2, 10, 3, 3)
    expected = (Rotation.from_matrix(R1).inv() * Rotation.from_matrix(R2)).magnitude()
    np.testing.assert_allclose(rotation_angle(R1, R2), expected, atol=1e-9)
    near_pi = rotation_x(np.pi - 1e-9)
    np.testing.assert_allclose(rotation_angle(np.eye(3), near_pi), np.pi - 1e-9, atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(SEEDS)
def test_wrap_angle_lands_in_one_turn_and_keeps_the_direction(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-np.pi, np.pi, 50)
    turns = rng.integers(-5, 6, 50)
    w = wrap_angle(x + 2.0 * np.pi * turns)
    assert np.all((w >= -np.pi) & (w < np.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(x), atol=1e-9)
    np.testing.assert_allclose(np.sin(w), np.sin(x), atol=1e-9)
    np.testing.assert_allclose(w, np.where(np.isclose(x, np.pi), -np.pi, x), atol=1e-9)
    assert np.isnan(wrap_angle(np.nan))


@given(SEEDS, st.integers(min_value=3, max_value=40))
def test_kabsch_recovers_a_random_rigid_transform_exactly(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    R = random_rotations(seed, 1)[0]
    t = rng.normal(scale=2.0, size=3)
    b = rng.normal(size=(n, 3))
    a = b @ R.T + t
    fit = kabsch(a, b)
    np.testing.assert_allclose(fit.R_a_b, R, atol=1e-9)
    np.testing.assert_allclose(fit.t_a_b, t, atol=1e-9)
    assert fit.rmsd_m < 1e-9
    np.testing.assert_allclose(fit.apply(b), a, atol=1e-9)


def test_kabsch_returns_a_rotation_when_the_best_fit_is_a_reflection() -> None:
    rng = np.random.default_rng(11)
    b = rng.normal(size=(12, 3))
    a = b * np.array([1.0, 1.0, -1.0])  # mirror image: unconstrained SVD gives det -1
    fit = kabsch(a, b)
    np.testing.assert_allclose(np.linalg.det(fit.R_a_b), 1.0, atol=1e-12)
    np.testing.assert_allclose(fit.R_a_b.T @ fit.R_a_b, np.eye(3), atol=1e-12)
    assert fit.rmsd_m > 0.1
    # No proper rotation does better than the returned one (spot-check random candidates).
    cands = random_rotations(5, 500)
    resid = np.mean(
        np.sum(
            (
                a[None]
                - np.einsum("kij,nj->kni", cands, b)
                - (a.mean(0) - np.einsum("kij,j->ki", cands, b.mean(0)))[:, None]
            )
            ** 2,
            axis=-1,
        ),
        axis=-1,
    )
    assert fit.rmsd_m**2 <= resid.min() + 1e-12


def test_kabsch_weights_ignore_an_outlier() -> None:
    rng = np.random.default_rng(2)
    R = random_rotations(2, 1)[0]
    b = rng.normal(size=(8, 3))
    a = b @ R.T
    a[0] += 5.0
    w = np.ones(8)
    w[0] = 0.0
    np.testing.assert_allclose(kabsch(a, b, w).R_a_b, R, atol=1e-9)
    assert np.linalg.norm(kabsch(a, b).R_a_b - R) > 1e-3


def test_kabsch_batched() -> None:
    rng = np.random.default_rng(4)
    R = random_rotations(4, 6).reshape(2, 3, 3, 3)
    b = rng.normal(size=(2, 3, 5, 3))
    a = np.einsum("...ij,...nj->...ni", R, b) + 1.0
    fit = kabsch(a, b)
    assert fit.R_a_b.shape == (2, 3, 3, 3) and fit.t_a_b.shape == (2, 3, 3)
    np.testing.assert_allclose(fit.R_a_b, R, atol=1e-9)
    np.testing.assert_allclose(fit.rmsd_m, 0.0, atol=1e-9)


def test_rotation_from_centered_is_eq14_and_maps_b_onto_a() -> None:
    rng = np.random.default_rng(9)
    R_A_B = random_rotations(9, 1)[0]
    B = rng.normal(size=(10, 3))
    B -= B.mean(axis=0)
    A = B @ R_A_B.T
    R = rotation_from_centered(A, B)
    np.testing.assert_allclose(R, R_A_B, atol=1e-12)
    # Eq. 14 literally: [U, S, V] = SVD(B^T A), R = V U^T (MATLAB's V, not numpy's V^T).
    U, _, Vt = np.linalg.svd(B.T @ A)
    np.testing.assert_allclose(R, Vt.T @ U.T, atol=1e-12)


def test_alignment_input_validation() -> None:
    with pytest.raises(ShapeError, match="same number of points"):
        kabsch(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ShapeError, match="at least 3"):
        kabsch(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ShapeError, match=r"points_a must have shape \(\.\.\., 3\)"):
        kabsch(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="finite"):
        kabsch(np.full((4, 3), np.nan), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="non-negative"):
        kabsch(np.eye(3), np.eye(3), weights=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="positive sum"):
        kabsch(np.eye(3), np.eye(3), weights=[0.0, 0.0, 0.0])
