"""Hand bone lengths from depth tracks: synthetic tracks from forward kinematics of a known hand."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handctl.body.hand import (
    ANGLE_INDEX,
    FINGER_CHAINS,
    JOINT_INDEX,
    N_JOINTS,
    HandShape,
    default_hand_shape,
    forward_kinematics,
    hand_shape_from_anthropometry,
    sample_angles,
)
from handctl.calibration.bones import (
    BONE_JOINTS,
    BONE_NAMES,
    BoneCalibration,
    calibrate_bones,
)
from handctl.errors import CalibrationError
from handctl.geometry.rotations import rotation_x, rotation_y, rotation_z
from handctl.perception.track import DepthTrack


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    a, b, c = rng.uniform(-np.pi, np.pi, (3, n))
    return rotation_z(a) @ rotation_y(b / 2) @ rotation_x(c)


def synthetic_track(
    shape: HandShape,
    n: int,
    rng: np.random.Generator,
    *,
    noise_m: float = 0.0015,
) -> DepthTrack:
    """N frames of FK joints of ``shape`` placed in front of a camera, with Gaussian noise."""
    angles = sample_angles(rng, n)
    p_H = forward_kinematics(angles, shape)
    R = _random_rotations(rng, n)
    t = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.3, 0.5, n)])
    joints = p_H @ np.swapaxes(R, -1, -2) + t.T[:, None, :]
    joints = joints + rng.normal(0.0, noise_m, joints.shape)
    return DepthTrack(
        log_time_ns=np.arange(n, dtype=np.int64) * 33_333_333,
        found=np.ones(n, bool),
        joints_Sc=joints,
        alpha=rng.uniform(0.85, 1.0, (n, N_JOINTS)),
        hand_ambiguous=np.zeros(n, bool),
        finger_ambiguous=np.zeros((n, 5), bool),
    )


def concat(*tracks: DepthTrack) -> DepthTrack:
    return DepthTrack(
        *(
            np.concatenate([getattr(t, f) for t in tracks])
            for f in (
                "log_time_ns",
                "found",
                "joints_Sc",
                "alpha",
                "hand_ambiguous",
                "finger_ambiguous",
            )
        )
    )


@pytest.fixture(scope="module")
def subject_hand() -> HandShape:
    return hand_shape_from_anthropometry(0.205, np.random.default_rng(7))


def test_bone_table_matches_the_hand_model() -> None:
    assert len(BONE_NAMES) == 15 == len(set(BONE_NAMES))
    assert BONE_NAMES[0] == "thumb_metacarpal" and BONE_NAMES[-1] == "pinky_distal"
    # Bone k of digit d runs from chain joint k to k+1.
    assert tuple(BONE_JOINTS[4]) == (FINGER_CHAINS[1, 1], FINGER_CHAINS[1, 2])
    assert tuple(BONE_JOINTS[4]) == (JOINT_INDEX["index_j1"], JOINT_INDEX["index_j2"])


def test_lengths_recovered_despite_noise_and_outlier_frames(subject_hand: HandShape) -> None:
    rng = np.random.default_rng(1)
    track = synthetic_track(subject_hand, 400, rng)
    joints = track.joints_Sc.copy()
    # 20 % of frames with one joint snapped 3-5 cm away (a fingertip on the wrong finger).
    bad = rng.choice(400, 80, replace=False)
    joints[bad, rng.integers(0, 20, 80)] += rng.uniform(0.03, 0.05, (80, 3))
    track = DepthTrack(
        track.log_time_ns,
        track.found,
        joints,
        track.alpha,
        track.hand_ambiguous,
        track.finger_ambiguous,
    )
    # Every confident frame (no straight-finger selection) to see the outlier gate alone.
    cal = calibrate_bones(track, straight_flex_rad=None)
    truth = subject_hand.bone_lengths_m.reshape(-1)
    err = np.abs(cal.lengths_m - truth)
    # Noise of 1.5 mm per coordinate on each end joint biases a ~2-5 cm length upwards by
    # about sigma^2 / L: well under a millimetre.
    assert err.max() < 1.0e-3, err
    assert err.mean() < 0.5e-3
    # Standard error of a median of samples with 1.5 mm noise on each end (sqrt(2) * 1.5 mm
    # along the bone): sqrt(pi / 2) * 2.1 mm / sqrt(n).
    expected = np.sqrt(np.pi / 2) * np.sqrt(2) * 1.5e-3 / np.sqrt(cal.frames_used)
    np.testing.assert_allclose(cal.std_m, expected, rtol=0.4)
    # The outlier gate removed samples of the bones next to the snapped joints.
    np.testing.assert_array_equal(cal.frames_seen, 400)
    assert np.all(cal.frames_used < 400)
    assert cal.frames_total == 400
    np.testing.assert_allclose(cal.shape.bone_lengths_m, cal.bone_lengths_m)
    # Without the gate (plain mean) the outliers would have cost more than the gated median.
    plain = np.nanmean(
        np.linalg.norm(joints[:, BONE_JOINTS[:, 1]] - joints[:, BONE_JOINTS[:, 0]], axis=-1),
        axis=0,
    )
    assert np.abs(plain - truth).mean() > 3 * err.mean()
    # With the straight-finger selection too: fewer frames, still within a millimetre.
    straight = calibrate_bones(track)
    assert np.all(straight.frames_used < cal.frames_used)
    assert np.abs(straight.lengths_m - truth).max() < 1.5e-3


def test_unconfident_ambiguous_and_missing_frames_are_ignored(subject_hand: HandShape) -> None:
    rng = np.random.default_rng(2)
    good = synthetic_track(subject_hand, 200, rng)
    reference = calibrate_bones(good)

    garbage = synthetic_track(hand_shape_from_anthropometry(0.3), 300, rng)
    low = DepthTrack(
        garbage.log_time_ns[:100],
        garbage.found[:100],
        garbage.joints_Sc[:100] * 3.0,
        rng.uniform(0.0, 0.5, (100, N_JOINTS)),
        garbage.hand_ambiguous[:100],
        garbage.finger_ambiguous[:100],
    )
    ambiguous = DepthTrack(
        garbage.log_time_ns[100:200],
        garbage.found[100:200],
        garbage.joints_Sc[100:200],
        garbage.alpha[100:200],
        np.ones(100, bool),
        garbage.finger_ambiguous[100:200],
    )
    missing = DepthTrack(
        garbage.log_time_ns[200:],
        np.zeros(100, bool),
        np.full((100, N_JOINTS, 3), np.nan),
        np.zeros((100, N_JOINTS)),
        np.ones(100, bool),
        np.ones((100, 5), bool),
    )
    cal = calibrate_bones(concat(good, low, ambiguous, missing))
    np.testing.assert_array_equal(cal.lengths_m, reference.lengths_m)
    np.testing.assert_array_equal(cal.frames_used, reference.frames_used)
    np.testing.assert_array_equal(cal.frames_seen, reference.frames_seen)
    assert cal.frames_total == 500


def test_one_unconfident_joint_only_drops_its_two_bones(subject_hand: HandShape) -> None:
    rng = np.random.default_rng(3)
    track = synthetic_track(subject_hand, 100, rng)
    alpha = track.alpha.copy()
    alpha[:50, JOINT_INDEX["middle_j2"]] = 0.1
    joints = track.joints_Sc.copy()
    joints[:50, JOINT_INDEX["middle_j2"]] += 0.2  # garbage where it is unconfident
    cal = calibrate_bones(
        DepthTrack(
            track.log_time_ns,
            track.found,
            joints,
            alpha,
            track.hand_ambiguous,
            track.finger_ambiguous,
        )
    )
    seen = dict(zip(BONE_NAMES, cal.frames_seen, strict=True))
    assert seen["middle_middle"] == 50 and seen["middle_distal"] == 50
    assert seen["middle_proximal"] == 100 and seen["index_middle"] == 100
    assert np.all(cal.frames_used <= cal.frames_seen)
    every = calibrate_bones(
        DepthTrack(
            track.log_time_ns,
            track.found,
            joints,
            alpha,
            track.hand_ambiguous,
            track.finger_ambiguous,
        ),
        straight_flex_rad=None,
    )
    np.testing.assert_array_equal(every.frames_seen, cal.frames_seen)
    assert np.all(every.frames_used >= 0.9 * every.frames_seen)
    assert np.abs(cal.lengths_m - subject_hand.bone_lengths_m.reshape(-1)).max() < 1.5e-3


def test_ambiguous_finger_is_not_measured(subject_hand: HandShape) -> None:
    rng = np.random.default_rng(4)
    track = synthetic_track(subject_hand, 60, rng)
    fingers = track.finger_ambiguous.copy()
    fingers[:45, 4] = True  # pinky ambiguous in most frames
    track = DepthTrack(
        track.log_time_ns, track.found, track.joints_Sc, track.alpha, track.hand_ambiguous, fingers
    )
    with pytest.raises(CalibrationError, match=r"pinky_\w+ was seen in 15 of 60 frames.*need 20"):
        calibrate_bones(track)
    cal = calibrate_bones(track, min_frames=15)
    np.testing.assert_array_equal(cal.frames_seen[-3:], 15)
    np.testing.assert_array_equal(cal.frames_seen[:-3], 60)


def test_too_few_confident_frames_reports_counts(subject_hand: HandShape) -> None:
    rng = np.random.default_rng(5)
    track = synthetic_track(subject_hand, 30, rng)
    alpha = track.alpha.copy()
    alpha[8:] = 0.3
    track = DepthTrack(
        track.log_time_ns,
        track.found,
        track.joints_Sc,
        alpha,
        track.hand_ambiguous,
        track.finger_ambiguous,
    )
    with pytest.raises(CalibrationError, match=r"seen in 8 of 30 frames \(alpha >= 0.6\), need 20"):
        calibrate_bones(track)
    with pytest.raises(CalibrationError, match="need 9"):
        calibrate_bones(track, min_frames=9)
    np.testing.assert_array_equal(calibrate_bones(track, min_frames=8).frames_seen, 8)
    empty = track.select(np.zeros(30, bool))
    with pytest.raises(CalibrationError, match="seen in 0 of 0 frames"):
        calibrate_bones(empty)
    with pytest.raises(ValueError):
        calibrate_bones(track, min_alpha=1.5)
    with pytest.raises(ValueError):
        calibrate_bones(track, min_frames=0)


def test_straight_frames_undo_the_shortening_of_curled_fingers(subject_hand: HandShape) -> None:
    # A depth network that regresses a fist towards the mean hand measures curled phalanges
    # short: here by 3 mm per rad of the digit's total flexion beyond 0.8 rad.
    rng = np.random.default_rng(10)
    n = 600
    angles = sample_angles(rng, n)
    digit_flex = [["thumb_mcp_flex", "thumb_ip_flex"]] + [
        [f"{f}_{j}_flex" for j in ("mcp", "pip", "dip")]
        for f in ("index", "middle", "ring", "pinky")
    ]
    flex = np.stack(
        [np.abs(angles[:, [ANGLE_INDEX[a] for a in names]]).sum(axis=1) for names in digit_flex],
        axis=1,
    )
    biased = (
        np.repeat(subject_hand.bone_lengths_m[None], n, 0)
        - 0.003 * np.maximum(flex - 0.8, 0.0)[:, :, None]
    )
    joints = np.stack(
        [
            forward_kinematics(a, subject_hand.with_bone_lengths(b))
            for a, b in zip(angles, biased, strict=True)
        ]
    )
    track = DepthTrack(
        np.arange(n, dtype=np.int64),
        np.ones(n, bool),
        joints + rng.normal(0, 0.001, joints.shape),
        np.ones((n, N_JOINTS)),
        np.zeros(n, bool),
        np.zeros((n, 5), bool),
    )
    truth = subject_hand.bone_lengths_m.reshape(-1)
    straight = calibrate_bones(track)
    every = calibrate_bones(track, straight_flex_rad=None)
    assert np.all(straight.frames_used < every.frames_used)
    assert np.abs(straight.lengths_m - truth).mean() < 0.5 * np.abs(every.lengths_m - truth).mean()
    assert np.abs(straight.lengths_m - truth).max() < 1.0e-3


def test_palm_layout_estimated_when_precise(subject_hand: HandShape) -> None:
    rng = np.random.default_rng(6)
    track = synthetic_track(subject_hand, 300, rng, noise_m=0.001)
    assert not calibrate_bones(track).palm_estimated  # off unless asked
    cal = calibrate_bones(track, estimate_palm=True)
    assert cal.palm_estimated and cal.palm_frames == 300
    # The hand frame is the SVD fit on the seven nodes, so the layout is known up to the
    # small rotation by which the anthropometric template and this hand's palm differ.
    np.testing.assert_allclose(cal.shape.base_offsets_m, subject_hand.base_offsets_m, atol=2e-3)
    assert abs(cal.shape.wrist_width_m - subject_hand.wrist_width_m) < 1e-3
    np.testing.assert_allclose(cal.shape.palm_centre_m, subject_hand.palm_centre_m, atol=2e-3)
    # Better than the default template the calibration starts from.
    default = default_hand_shape()
    assert (
        np.abs(cal.shape.base_offsets_m - subject_hand.base_offsets_m).mean()
        < 0.5 * np.abs(default.base_offsets_m - subject_hand.base_offsets_m).mean()
    )


def test_imprecise_palm_falls_back_to_the_scaled_template(subject_hand: HandShape) -> None:
    rng = np.random.default_rng(8)
    track = synthetic_track(subject_hand, 40, rng)
    joints = track.joints_Sc.copy()
    joints[:, JOINT_INDEX["palm"]] += rng.normal(0.0, 0.02, (40, 3))
    cal = calibrate_bones(
        DepthTrack(
            track.log_time_ns,
            track.found,
            joints,
            track.alpha,
            track.hand_ambiguous,
            track.finger_ambiguous,
        ),
        estimate_palm=True,
    )
    assert not cal.palm_estimated and cal.palm_frames == 0
    default = default_hand_shape()
    scale = cal.shape.wrist_width_m / default.wrist_width_m
    # A 0.205 m hand against the 0.19 m template: the palm is scaled up by about 8 %.
    assert 1.03 < scale < 1.13
    np.testing.assert_allclose(cal.shape.base_offsets_m, default.base_offsets_m * scale)


def test_dict_round_trip_through_json(subject_hand: HandShape) -> None:
    cal = calibrate_bones(
        synthetic_track(subject_hand, 50, np.random.default_rng(9)), estimate_palm=True
    )
    back = BoneCalibration.from_dict(json.loads(json.dumps(cal.to_dict())))
    np.testing.assert_array_equal(back.lengths_m, cal.lengths_m)
    np.testing.assert_array_equal(back.std_m, cal.std_m)
    np.testing.assert_array_equal(back.frames_used, cal.frames_used)
    np.testing.assert_array_equal(back.frames_seen, cal.frames_seen)
    np.testing.assert_array_equal(back.shape.base_offsets_m, cal.shape.base_offsets_m)
    assert back.bone_names == BONE_NAMES
    assert (back.palm_estimated, back.palm_frames, back.frames_total, back.min_alpha) == (
        cal.palm_estimated,
        cal.palm_frames,
        cal.frames_total,
        cal.min_alpha,
    )
    d = cal.to_dict()
    del d["std_m"]
    with pytest.raises(CalibrationError, match="missing std_m"):
        BoneCalibration.from_dict(d)
    d = cal.to_dict()
    d["lengths_m"] = [0.01] * 3
    with pytest.raises(CalibrationError):
        BoneCalibration.from_dict(d)
