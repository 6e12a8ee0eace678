"""Property tests of the (w, x, y, z) quaternion functions against SciPy and each other."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from handctl.errors import ShapeError
from handctl.geometry import (
    angular_velocity_from_quaternions,
    matrix_from_quaternion,
    quaternion_angle,
    quaternion_canonical,
    quaternion_conjugate,
    quaternion_from_axis_angle,
    quaternion_from_matrix,
    quaternion_from_rotvec,
    quaternion_from_scipy,
    quaternion_multiply,
    quaternion_normalize,
    quaternion_rotate,
    quaternion_slerp,
    rotation_angle,
    rotvec_from_quaternion,
    scipy_from_quaternion,
)

SEEDS = st.integers(min_value=0, max_value=2**32 - 1)


def random_quaternions(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def same_rotation(q1: np.ndarray, q2: np.ndarray, atol: float = 1e-12) -> bool:
    return bool(np.all(np.abs(np.abs(np.sum(q1 * q2, axis=-1)) - 1.0) < atol))


def test_identity_and_scalar_first_order() -> None:
    np.testing.assert_allclose(matrix_from_quaternion([1.0, 0.0, 0.0, 0.0]), np.eye(3))
    # 90 degrees about z, scalar first: x maps to y.
    q = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]
    np.testing.assert_allclose(quaternion_rotate(q, [1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(
        scipy_from_quaternion(q).as_quat(), [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    )


@settings(max_examples=25, deadline=None)
@given(SEEDS)
def test_matrix_round_trips_and_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = random_quaternions(rng, 64)
    R = matrix_from_quaternion(q)
    np.testing.assert_allclose(R, scipy_from_quaternion(q).as_matrix(), atol=1e-12)
    q_back = quaternion_from_matrix(R)
    assert np.all(q_back[:, 0] >= 0.0)
    assert same_rotation(q_back, q)
    assert same_rotation(quaternion_from_scipy(scipy_from_quaternion(q)), q)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(SEEDS)
def test_rotvec_round_trip(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = quaternion_canonical(random_quaternions(rng, 64))
    v = rotvec_from_quaternion(q)
    assert np.all(np.linalg.norm(v, axis=-1) <= np.pi + 1e-12)
    np.testing.assert_allclose(v, scipy_from_quaternion(q).as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(quaternion_from_rotvec(v), q, atol=1e-12)


def test_rotvec_small_angles_are_accurate() -> None:
    v = np.array([[1e-12, -2e-12, 3e-12], [0.0, 0.0, 0.0], [1e-7, 0.0, 0.0]])
    q = quaternion_from_rotvec(v)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(rotvec_from_quaternion(q), v, rtol=1e-9, atol=1e-20)


@settings(max_examples=25, deadline=None)
@given(SEEDS)
def test_double_cover(seed: int) -> None:
    q = random_quaternions(np.random.default_rng(seed), 32)
    np.testing.assert_allclose(matrix_from_quaternion(-q), matrix_from_quaternion(q), atol=1e-15)
    np.testing.assert_allclose(quaternion_angle(q, -q), 0.0, atol=1e-7)
    np.testing.assert_allclose(rotvec_from_quaternion(-q), rotvec_from_quaternion(q), atol=1e-12)
    np.testing.assert_allclose(quaternion_canonical(-q), quaternion_canonical(q), atol=1e-15)


@settings(max_examples=25, deadline=None)
@given(SEEDS)
def test_composition_is_matrix_product(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q1, q2 = random_quaternions(rng, 32), random_quaternions(rng, 32)
    R12 = matrix_from_quaternion(quaternion_multiply(q1, q2))
    np.testing.assert_allclose(
        R12, matrix_from_quaternion(q1) @ matrix_from_quaternion(q2), atol=1e-12
    )
    ident = quaternion_multiply(q1, quaternion_conjugate(q1))
    np.testing.assert_allclose(ident, np.tile([1.0, 0, 0, 0], (32, 1)), atol=1e-12)
    v = rng.standard_normal((32, 3))
    np.testing.assert_allclose(
        quaternion_rotate(q1, v), np.einsum("nij,nj->ni", matrix_from_quaternion(q1), v), atol=1e-12
    )


def test_multiply_broadcasts_over_leading_dimensions() -> None:
    rng = np.random.default_rng(3)
    q1 = random_quaternions(rng, 6).reshape(2, 3, 4)
    q2 = random_quaternions(rng, 3)
    out = quaternion_multiply(q1, q2)
    assert out.shape == (2, 3, 4)
    np.testing.assert_allclose(out[1, 2], quaternion_multiply(q1[1, 2], q2[2]))


@settings(max_examples=25, deadline=None)
@given(SEEDS)
def test_angle_matches_matrix_geodesic(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q1, q2 = random_quaternions(rng, 32), random_quaternions(rng, 32)
    a = quaternion_angle(q1, q2)
    assert np.all((a >= 0.0) & (a <= np.pi + 1e-12))
    np.testing.assert_allclose(
        a, rotation_angle(matrix_from_quaternion(q1), matrix_from_quaternion(q2)), atol=1e-9
    )
    np.testing.assert_allclose(
        a, (scipy_from_quaternion(q1).inv() * scipy_from_quaternion(q2)).magnitude(), atol=1e-9
    )


def test_axis_angle_and_small_angle_accuracy() -> None:
    q = quaternion_from_axis_angle([0.0, 0.0, 2.0], np.array([0.0, 1e-9, np.pi / 2]))
    assert q.shape == (3, 4)
    np.testing.assert_allclose(quaternion_rotate(q[2], [1.0, 0.0, 0.0]), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(quaternion_angle(q[0], q[1]), 1e-9, rtol=1e-6)


@settings(max_examples=20, deadline=None)
@given(SEEDS, st.floats(min_value=0.0, max_value=1.0))
def test_slerp_follows_the_geodesic(seed: int, t: float) -> None:
    rng = np.random.default_rng(seed)
    q0, q1 = random_quaternions(rng, 2)
    qt = quaternion_slerp(q0, q1, t)
    total = quaternion_angle(q0, q1)
    np.testing.assert_allclose(quaternion_angle(q0, qt), t * total, atol=1e-9)
    np.testing.assert_allclose(quaternion_angle(qt, q1), (1 - t) * total, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(qt), 1.0, atol=1e-12)
    # Same result on the other sheet of the double cover.
    assert same_rotation(quaternion_slerp(q0, -q1, t), qt, atol=1e-9)


def test_slerp_vectorises_over_t() -> None:
    q0 = np.array([1.0, 0, 0, 0])
    q1 = quaternion_from_axis_angle([1.0, 0, 0], 1.0)
    qt = quaternion_slerp(q0, q1, np.linspace(0.0, 1.0, 5))
    assert qt.shape == (5, 4)
    np.testing.assert_allclose(quaternion_angle(q0, qt), np.linspace(0.0, 1.0, 5), atol=1e-12)


def test_angular_velocity_constant_rate_body_and_global() -> None:
    rng = np.random.default_rng(7)
    q0 = random_quaternions(rng, 1)[0]
    omega_S = np.array([0.4, -1.3, 2.2])  # rad/s, sensor frame
    t = np.cumsum(rng.uniform(0.005, 0.015, 300))  # irregular sampling
    q = quaternion_multiply(q0, quaternion_from_rotvec((t - t[0])[:, None] * omega_S))
    np.testing.assert_allclose(
        angular_velocity_from_quaternions(q, t), np.tile(omega_S, (300, 1)), atol=1e-9
    )
    omega_G = np.einsum("nij,j->ni", matrix_from_quaternion(q), omega_S)
    np.testing.assert_allclose(
        angular_velocity_from_quaternions(q, t, frame="global"), omega_G, atol=1e-9
    )
    # Sign flips of single samples (the double cover) must not matter.
    flipped = q * np.where(rng.random(300) < 0.5, -1.0, 1.0)[:, None]
    np.testing.assert_allclose(
        angular_velocity_from_quaternions(flipped, t), np.tile(omega_S, (300, 1)), atol=1e-9
    )


def test_angular_velocity_rejects_bad_time() -> None:
    q = np.tile([1.0, 0, 0, 0], (3, 1))
    with pytest.raises(ValueError, match="t_s"):
        angular_velocity_from_quaternions(q, [0.0, 0.0, 1.0])
    with pytest.raises(ShapeError, match="t_s"):
        angular_velocity_from_quaternions(q, [0.0, 1.0])
    with pytest.raises(ValueError, match="frame"):
        angular_velocity_from_quaternions(q, [0.0, 1.0, 2.0], frame="sensor")  # type: ignore[arg-type]


def test_validation_of_quaternion_inputs() -> None:
    with pytest.raises(ShapeError, match=r"q must have shape \(\.\.\., 4\), got \(3,\)"):
        matrix_from_quaternion([1.0, 0.0, 0.0])
    with pytest.raises(ShapeError, match="finite"):
        quaternion_normalize([np.nan, 0.0, 0.0, 1.0])
    with pytest.raises(ShapeError, match="non-zero"):
        quaternion_normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="orthonormal"):
        quaternion_from_matrix(np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ShapeError, match="determinant"):
        quaternion_from_matrix(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(TypeError, match="Rotation"):
        quaternion_from_scipy(np.eye(3))  # type: ignore[arg-type]


def test_canonical_is_unique_at_w_zero() -> None:
    q = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, -0.6, 0.8]])
    c = quaternion_canonical(q)
    np.testing.assert_allclose(c[0], c[1])
    np.testing.assert_allclose(c[2], [0.0, 0.0, 0.6, -0.8])
