"""Tests of the ICVL loader: parsing, errors, and angles of the real sequences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.body import (
    ANGLE_INDEX,
    ANGLE_LIMITS,
    ANGLES,
    FINGER_CHAINS,
    FINGERS,
    JOINT_INDEX,
    N_ANGLES,
    HandShape,
    forward_kinematics,
    hand_shape_from_anthropometry,
    sample_angles,
)
from handctl.errors import HandctlError
from handctl.geometry import kabsch, matrix_from_quaternion, quaternion_from_rotvec, skew
from handctl.sim.icvl import (
    _ITERATIONS,
    _MODEL_JOINTS,
    _PRIOR_M_PER_RAD,
    ICVL_FRAME_RATE_HZ,
    _finger_abduction,
    _fit_frames,
    _kinematics,
    _sequence_angles,
    icvl_angles_from_points,
    icvl_hand_shape,
    icvl_sequences,
    icvl_to_camera,
    load_icvl_angles,
    read_icvl_labels,
)

ICVL_DIR = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "icvl"
needs_icvl = pytest.mark.skipif(not ICVL_DIR.is_dir(), reason=f"ICVL labels absent: {ICVL_DIR}")

LONG = ("index", "middle", "ring", "pinky")
PIP_DIP = [ANGLE_INDEX[f"{f}_{j}_flex"] for f in LONG for j in ("pip", "dip")]


@pytest.fixture(scope="module")
def sequences() -> dict[str, np.ndarray]:
    return icvl_sequences(ICVL_DIR)


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "labels.txt"
    p.write_text(text)
    return p


def test_parses_both_line_formats(tmp_path: Path) -> None:
    row = " ".join(f"{v:.3f}" for v in np.tile([160.0, 120.0, 400.0], 16))
    p = _write(tmp_path, f"seq/image_0000.png {row} \r\r\n{row}\n\n")
    uvd = read_icvl_labels(p)
    assert uvd.shape == (2, 16, 3)
    np.testing.assert_allclose(icvl_to_camera(uvd)[0, 0], [0.0, 0.0, 0.4])


@pytest.mark.parametrize(
    "content",
    [
        "",
        "img.png 1 2 3\n",
        "img.png " + " ".join(["1"] * 47 + ["x"]) + "\n",
        " ".join(["1"] * 47 + ["-5"]) + "\n",
    ],
)
def test_malformed_files_raise_a_handctl_error(tmp_path: Path, content: str) -> None:
    with pytest.raises(HandctlError):
        load_icvl_angles(_write(tmp_path, content))


def test_missing_file_and_folder_raise(tmp_path: Path) -> None:
    with pytest.raises(HandctlError, match="cannot read"):
        read_icvl_labels(tmp_path / "absent.txt")
    with pytest.raises(HandctlError, match="no ICVL sequence"):
        icvl_sequences(tmp_path)


def _synthetic_labels(
    rng: np.random.Generator, n: int, hand_length_m: float = 0.19
) -> tuple[np.ndarray, np.ndarray, HandShape]:
    """ICVL-like labels made from the model itself, mirrored as the real labels are.

    Returns camera-frame labels (n, 16, 3), the angles (n, 21) and the hand shape.
    """
    angles = sample_angles(rng, n)
    angles[:, ANGLE_INDEX["thumb_mcp_flex"]] = np.clip(angles[:, 3], 0.1, None)
    lo, hi = ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1]
    angles = np.clip(angles, lo + 0.1, hi - 0.1)
    shape = hand_shape_from_anthropometry(hand_length_m)
    joints = forward_kinematics(angles, shape)
    labels_H = np.concatenate(
        [
            np.broadcast_to(shape.palm_centre_m, (n, 1, 3)),
            joints[:, FINGER_CHAINS[:, 1:].ravel(), :],
        ],
        axis=1,
    )
    R = matrix_from_quaternion(quaternion_from_rotvec(rng.normal(0.0, 0.5, (n, 3))))
    cam = np.einsum("tij,tkj->tki", R, labels_H) + np.array([0.0, 0.0, 0.4])
    return cam * np.array([-1.0, 1.0, 1.0]), angles, shape


def test_recovers_angles_of_synthetic_labels() -> None:
    # Labels made from the model: the fit must find the angles again.
    cam, angles, shape = _synthetic_labels(np.random.default_rng(0), 40)
    fitted = icvl_angles_from_points(cam)
    fingers = [
        ANGLE_INDEX[f"{f}_{k}"]
        for f in LONG
        for k in ("mcp_flex", "mcp_abd", "pip_flex", "dip_flex")
    ]
    err = np.abs(fitted - angles)
    assert np.median(err[:, fingers]) < 0.03
    assert np.median(err[:, PIP_DIP]) < 0.03
    assert np.median(err) < 0.01
    assert icvl_hand_shape(cam).hand_length_m == pytest.approx(shape.hand_length_m, rel=0.05)


def _per_frame(shape: HandShape, n: int) -> tuple[np.ndarray, np.ndarray]:
    return (
        np.repeat(shape.bone_lengths_m[..., None], n, axis=-1),
        np.repeat(shape.base_offsets_m.T[..., None], n, axis=-1),
    )


def test_kinematics_match_forward_kinematics() -> None:
    rng = np.random.default_rng(3)
    shape = hand_shape_from_anthropometry(0.17, rng=rng, spread=0.05)
    # Well beyond the anatomical limits too: the rewrite must be the same map everywhere.
    angles = rng.uniform(-2.0, 2.5, (60, N_ANGLES))
    chain, _ = _kinematics(angles.T, *_per_frame(shape, 60), _finger_abduction(shape))
    joints = forward_kinematics(angles, shape)[:, FINGER_CHAINS]  # (60, 5, 4, 3)
    np.testing.assert_allclose(chain.transpose(3, 1, 2, 0), joints, rtol=0, atol=1e-12)


def test_joint_axes_give_the_derivatives_of_forward_kinematics() -> None:
    rng = np.random.default_rng(4)
    shape = hand_shape_from_anthropometry(0.2, rng=rng, spread=0.05)
    angles = sample_angles(rng, 30)
    _, axes = _kinematics(angles.T, *_per_frame(shape, 30), _finger_abduction(shape))
    joints = forward_kinematics(angles, shape)
    h = 1e-6
    for k, spec in enumerate(ANGLES):
        step = np.zeros(N_ANGLES)
        step[k] = h
        numeric = (
            forward_kinematics(angles + step, shape) - forward_kinematics(angles - step, shape)
        ) / (2 * h)
        digit = FINGER_CHAINS[FINGERS.index(spec.finger)]
        centre = JOINT_INDEX[spec.joint]
        moved = digit[list(digit).index(centre) + 1 :]
        expected = np.zeros_like(numeric)
        expected[:, moved] = np.cross(
            axes[:, k].T[:, None, :], joints[:, moved] - joints[:, [centre]]
        )
        np.testing.assert_allclose(numeric, expected, rtol=0, atol=1e-8, err_msg=spec.name)
        assert np.abs(expected[:, moved]).max() > 1e-3  # the angle does move its joints


def _reference_fit(
    points: np.ndarray, shape: HandShape, palm_H: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The per-angle fit that the batched solver replaced (slow; here only as a reference).

    The same damped Gauss-Newton, but with the Jacobian by forward differences (one
    ``forward_kinematics`` call per angle) and a dense 27 x 27 solve per frame.
    """
    n = points.shape[0]
    lo, hi = ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1]
    prior_w = np.concatenate([np.zeros(6), np.full(N_ANGLES, _PRIOR_M_PER_RAD)])

    def model_points(a: np.ndarray) -> np.ndarray:
        fk = forward_kinematics(a, shape)[:, _MODEL_JOINTS, :]
        return np.concatenate([np.broadcast_to(palm_H, (a.shape[0], 1, 3)), fk], axis=1)

    def residuals(R_: np.ndarray, t_: np.ndarray, a_: np.ndarray) -> tuple[np.ndarray, ...]:
        q_ = model_points(a_)
        r_ = (np.einsum("tij,tkj->tki", R_, q_) + t_[:, None, :] - points).reshape(n, -1)
        return r_, q_, np.sum(r_**2, axis=1) + np.sum((prior_w[6:] * a_) ** 2, axis=1)

    angles = np.zeros((n, N_ANGLES))
    start = kabsch(points, np.broadcast_to(model_points(angles[:1])[0], points.shape))
    R, t = start.R_a_b, start.t_a_b
    damping = np.full(n, 1e-3)
    r, q, c = residuals(R, t, angles)
    for _ in range(_ITERATIONS):
        J = np.zeros((n, 48, 6 + N_ANGLES))
        J[:, :, :3] = np.tile(np.eye(3), (16, 1))
        Rq = np.einsum("tij,tkj->tki", R, q)
        J[:, :, 3:6] = (-skew(Rq) @ R[:, None]).reshape(n, -1, 3)
        for k in range(N_ANGLES):
            da = angles.copy()
            da[:, k] += 1e-6
            dq = (model_points(da) - q) / 1e-6
            J[:, :, 6 + k] = np.einsum("tij,tkj->tki", R, dq).reshape(n, -1)
        g = np.einsum("tri,tr->ti", J, r) + prior_w**2 * np.concatenate(
            [np.zeros((n, 6)), angles], axis=1
        )
        A = np.einsum("tri,trj->tij", J, J) + np.diag(prior_w**2)
        step = -np.linalg.solve(A + damping[:, None, None] * np.eye(6 + N_ANGLES), g[..., None])
        step = step[..., 0]
        t_new = t + step[:, :3]
        R_new = R @ matrix_from_quaternion(quaternion_from_rotvec(step[:, 3:6]))
        a_new = np.clip(angles + step[:, 6:], lo, hi)
        r_new, q_new, c_new = residuals(R_new, t_new, a_new)
        better = c_new <= c
        R = np.where(better[:, None, None], R_new, R)
        t = np.where(better[:, None], t_new, t)
        angles = np.where(better[:, None], a_new, angles)
        r = np.where(better[:, None], r_new, r)
        q = np.where(better[:, None, None], q_new, q)
        c = np.where(better, c_new, c)
        damping = np.where(better, damping * 0.3, damping * 10.0).clip(1e-9, 1e3)
    return R, t, angles


def _assert_fit_matches_reference(points: np.ndarray, shape: HandShape) -> None:
    palm_H = shape.palm_centre_m + np.array([0.0, 0.01, -0.005])
    ((R, t, angles),) = _fit_frames([points], [shape], [palm_H])
    R_ref, t_ref, angles_ref = _reference_fit(points, shape, palm_H)
    # Analytic against finite-difference derivatives: equal to ~1e-6 relative, which the
    # 20 steps carry through to a few 1e-6 rad.
    np.testing.assert_allclose(angles, angles_ref, rtol=0, atol=5e-5)
    np.testing.assert_allclose(t, t_ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(R, R_ref, rtol=0, atol=1e-5)


def test_batched_fit_matches_the_per_frame_reference_on_synthetic_labels() -> None:
    rng = np.random.default_rng(5)
    cam, _, shape = _synthetic_labels(rng, 8)
    # Noise of the size of the real labels' misfit, so the fit does not end at zero residual.
    _assert_fit_matches_reference(cam + rng.normal(0.0, 0.004, cam.shape), shape)


@needs_icvl
def test_batched_fit_matches_the_per_frame_reference_on_real_frames() -> None:
    pts = icvl_to_camera(read_icvl_labels(ICVL_DIR / "test_seq_1.txt")) * np.array([-1, 1, 1])
    _assert_fit_matches_reference(pts[::70], icvl_hand_shape(pts))


def test_sequences_fitted_together_equal_fitted_alone() -> None:
    rng = np.random.default_rng(6)
    a = _synthetic_labels(rng, 12, 0.17)[0]
    b = _synthetic_labels(rng, 7, 0.21)[0]
    together = _sequence_angles([a, b])
    # Equal up to rounding (which the fixed-step fit may amplify a little).
    np.testing.assert_allclose(together[0], _sequence_angles([a])[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(together[1], _sequence_angles([b])[0], rtol=0, atol=1e-6)


@needs_icvl
def test_real_sequences_shapes_finite_and_within_limits(sequences: dict[str, np.ndarray]) -> None:
    assert set(sequences) == {"test_seq_1", "test_seq_2"}
    assert sequences["test_seq_1"].shape == (702, 21)
    assert sequences["test_seq_2"].shape == (894, 21)
    for a in sequences.values():
        assert np.all(np.isfinite(a))
        assert np.all(a >= ANGLE_LIMITS[:, 0]) and np.all(a <= ANGLE_LIMITS[:, 1])
        # Real motion: the fingers move through a good part of their range.
        assert np.all(np.ptp(a[:, PIP_DIP], axis=0) > 0.8)
    assert ICVL_FRAME_RATE_HZ == 30.0


@needs_icvl
def test_real_sequences_are_temporally_smooth(sequences: dict[str, np.ndarray]) -> None:
    rng = np.random.default_rng(1)
    for a in sequences.values():
        step = np.median(np.abs(np.diff(a, axis=0)).mean(axis=1))
        i, j = rng.integers(0, a.shape[0], (2, 3000))
        apart = np.median(np.abs(a[i] - a[j]).mean(axis=1))
        assert step < 0.3 * apart, (step, apart)


@needs_icvl
def test_open_hand_frames_have_small_flexion_and_fists_large(
    sequences: dict[str, np.ndarray],
) -> None:
    for name, a in sequences.items():
        pts = icvl_to_camera(read_icvl_labels(ICVL_DIR / f"{name}.txt"))
        # Fingertip to palm distance per finger: near its maximum = straight finger.
        reach = np.linalg.norm(pts[:, [6, 9, 12, 15]] - pts[:, :1], axis=-1)
        top = np.percentile(reach, 99, axis=0)
        open_hand = np.all(reach >= 0.9 * top, axis=1)
        curled = np.all(reach <= 0.7 * top, axis=1)
        assert open_hand.sum() > 20 and curled.sum() > 5
        assert np.mean(np.abs(a[open_hand][:, PIP_DIP])) < 0.2
        assert np.mean(a[curled][:, PIP_DIP]) > 0.8
