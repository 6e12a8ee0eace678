"""Tests of the ICVL loader: parsing, errors, and angles of the real sequences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.body import (
    ANGLE_INDEX,
    ANGLE_LIMITS,
    FINGER_CHAINS,
    forward_kinematics,
    hand_shape_from_anthropometry,
    sample_angles,
)
from handctl.errors import HandctlError
from handctl.geometry import matrix_from_quaternion, quaternion_from_rotvec
from handctl.sim.icvl import (
    ICVL_FRAME_RATE_HZ,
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


def test_recovers_angles_of_synthetic_labels() -> None:
    # Make ICVL-like labels from the model itself (mirrored, as the real labels are) and check
    # that the fit finds the angles again.
    rng = np.random.default_rng(0)
    angles = sample_angles(rng, 40)
    angles[:, ANGLE_INDEX["thumb_mcp_flex"]] = np.clip(angles[:, 3], 0.1, None)
    lo, hi = ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1]
    angles = np.clip(angles, lo + 0.1, hi - 0.1)
    shape = hand_shape_from_anthropometry(0.19)
    joints = forward_kinematics(angles, shape)
    labels_H = np.concatenate(
        [
            np.broadcast_to(shape.palm_centre_m, (40, 1, 3)),
            joints[:, FINGER_CHAINS[:, 1:].ravel(), :],
        ],
        axis=1,
    )
    R = matrix_from_quaternion(quaternion_from_rotvec(rng.normal(0.0, 0.5, (40, 3))))
    cam = np.einsum("tij,tkj->tki", R, labels_H) + np.array([0.0, 0.0, 0.4])
    cam = cam * np.array([-1.0, 1.0, 1.0])
    fitted = icvl_angles_from_points(cam)
    fingers = [
        ANGLE_INDEX[f"{f}_{k}"]
        for f in LONG
        for k in ("mcp_flex", "mcp_abd", "pip_flex", "dip_flex")
    ]
    err = np.abs(fitted - angles)
    assert np.median(err[:, fingers]) < 0.03
    assert np.median(err[:, PIP_DIP]) < 0.03
    assert np.median(err) < 0.03
    assert icvl_hand_shape(cam).hand_length_m == pytest.approx(shape.hand_length_m, rel=0.05)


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
