"""Tests of simulated subjects: determinism, anthropometry, mountings, truth vs input."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from handctl.body import R_G_BT_FACING_NORTH, head_rotation
from handctl.errors import ConfigError
from handctl.geometry import matrix_from_quaternion, rotation_angle
from handctl.sim.subject import (
    R_BF_SF_NOMINAL,
    R_BU_SU_NOMINAL,
    R_SC_SH_NOMINAL,
    Subject,
    seed_from_name,
)

NAMES = [f"subject_{i:02d}" for i in range(40)]


@pytest.fixture(scope="module")
def subjects() -> list[Subject]:
    return [Subject.from_name(n) for n in NAMES]


def test_same_name_same_subject_and_seed_is_stable() -> None:
    a, b = Subject.from_name("alice"), Subject.from_name("alice")
    assert a.seed == b.seed == seed_from_name("alice")
    # The seed is a digest, not Python's salted hash(): a fixed value on every run.
    digest = hashlib.sha256(b"alice").digest()
    assert seed_from_name("alice") == int.from_bytes(digest[:8], "little") >> 1
    assert a.to_truth_dict() == b.to_truth_dict()
    c = Subject.from_name("bob")
    assert c.seed != a.seed and c.height_m != a.height_m


def test_bad_name_raises() -> None:
    with pytest.raises(ConfigError):
        Subject.from_name("")
    with pytest.raises(ConfigError):
        Subject.from_name(None)  # type: ignore[arg-type]


def test_segments_follow_anthropometry_with_spread(subjects: list[Subject]) -> None:
    heights = np.array([s.height_m for s in subjects])
    assert np.all((heights >= 1.60) & (heights <= 1.90))
    assert heights.std() > 0.03
    seg = np.array([s.segments.as_array() for s in subjects])
    ratios = seg / heights[:, None]
    # Upper arm 0.186 H and forearm 0.146 H with a few per cent spread.
    assert np.mean(ratios[:, 4]) == pytest.approx(0.186, rel=0.02)
    assert np.mean(ratios[:, 5]) == pytest.approx(0.146, rel=0.02)
    spread = ratios.std(axis=0) / ratios.mean(axis=0)
    assert np.all(spread[2:] > 0.01) and np.all(spread[2:] < 0.06)
    # Camera to the head's axis 8-12 cm, camera to neck joint well below it, half shoulders.
    assert np.all((seg[:, 0] > 0.08) & (seg[:, 0] < 0.13))
    assert np.all((seg[:, 1] > 0.14) & (seg[:, 1] < 0.23))
    assert np.all((seg[:, 2] > 0.05) & (seg[:, 2] < 0.11))
    assert np.all((seg[:, 3] > 0.15) & (seg[:, 3] < 0.23))


def test_hand_length_from_height(subjects: list[Subject]) -> None:
    ratio = np.array([s.hand_length_m / s.height_m for s in subjects])
    assert ratio.mean() == pytest.approx(0.108, rel=0.03)
    lengths = np.array([s.hand_length_m for s in subjects])
    assert np.all((lengths > 0.15) & (lengths < 0.23))
    assert len({round(float(v), 6) for v in lengths}) == len(lengths)


def test_mountings_are_rotations_perturbed_from_nominal(subjects: list[Subject]) -> None:
    for s in subjects:
        for R in (s.R_Bh_Sh, s.R_Bu_Su, s.R_Bf_Sf, s.R_Bh_Sc, s.R_Sh_Sc, s.R_G_Bt):
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            assert np.linalg.det(R) == pytest.approx(1.0)
        for R, nominal in ((s.R_Bu_Su, R_BU_SU_NOMINAL), (s.R_Bf_Sf, R_BF_SF_NOMINAL)):
            dev = math.degrees(float(rotation_angle(R, nominal)))
            assert 5.0 - 1e-9 <= dev <= 20.0 + 1e-9
        # Head IMU = camera mount composed with the rig's camera-to-IMU rotation.
        np.testing.assert_allclose(s.R_Bh_Sh, s.R_Bh_Sc @ s.R_Sh_Sc.T, atol=1e-12)
        assert math.degrees(float(rotation_angle(s.R_Sh_Sc.T, R_SC_SH_NOMINAL))) < 4.0 + 1e-9
        # The upper-arm IMU's face points laterally (+x of the arm) within the strap error.
        assert s.R_Bu_Su[:, 2] @ np.array([1.0, 0.0, 0.0]) > math.cos(math.radians(20.5))


def test_camera_looks_down_at_the_hand(subjects: list[Subject]) -> None:
    for s in subjects:
        assert 30.0 <= math.degrees(s.camera_pitch_rad) <= 45.0
        axis_Bh = s.R_Bh_Sc @ np.array([0.0, 0.0, 1.0])
        # Optical axis forward (+z) and down (+y) by about the pitch.
        assert axis_Bh[2] > 0.6 and axis_Bh[1] > 0.4
        pitch = math.atan2(axis_Bh[1], axis_Bh[2])
        assert pitch == pytest.approx(s.camera_pitch_rad, abs=math.radians(6.0))
        # Same sign convention as the skeleton's head pitch (positive looks down).
        down = head_rotation(0.0, s.camera_pitch_rad, 0.0) @ np.array([0.0, 0.0, 1.0])
        assert down @ axis_Bh > math.cos(math.radians(6.0))
        np.testing.assert_allclose(s.p_Bh_C_A, [0.0, -s.segments.l2, s.segments.l1])


def test_trunk_orientation_and_its_measurement(subjects: list[Subject]) -> None:
    errors = []
    headings = []
    for s in subjects:
        # Standing upright within a few degrees: the trunk's y axis points down in G.
        down = s.R_G_Bt @ np.array([0.0, 1.0, 0.0])
        assert down[2] < -math.cos(math.radians(8.0))
        headings.append(s.heading_rad)
        errors.append(math.degrees(float(rotation_angle(s.R_G_Bt, s.R_G_Bt_measured))))
        # Heading = turn about G's z from facing north: the forward axis in G.
        forward = s.R_G_Bt @ np.array([0.0, 0.0, 1.0])
        north_fwd = R_G_BT_FACING_NORTH @ np.array([0.0, 0.0, 1.0])
        expected = np.array([-math.sin(s.heading_rad), math.cos(s.heading_rad), 0.0])
        assert north_fwd @ np.array([0.0, 1.0, 0.0]) == pytest.approx(1.0)
        assert forward @ expected > math.cos(math.radians(8.0))
    errors_a = np.array(errors)
    assert 0.3 < errors_a.mean() < 2.0 and errors_a.max() < 4.0
    assert np.ptp(headings) > math.pi  # random headings, not all facing one way


def test_manual_measurements_are_worse_on_hidden_segments(subjects: list[Subject]) -> None:
    truth = np.array([s.segments.as_array() for s in subjects])
    manual = np.array([s.manual_measurements.as_array() for s in subjects])
    err = np.abs(manual - truth)
    assert np.all(err.mean(axis=0)[:4] > 0.015)  # l1..l4: several cm, biased
    assert np.all(err.mean(axis=0)[4:] < 0.015)  # upper arm and forearm: about 1 cm
    assert np.all(np.abs((manual - truth).mean(axis=0)[:4]) > 0.01)  # systematic bias
    assert np.all(manual > 0)


def test_npose_deviation_is_a_few_degrees(subjects: list[Subject]) -> None:
    dev = np.array(
        [
            [np.linalg.norm(s.npose_deviation[k]) for k in ("head", "upper_arm", "forearm")]
            for s in subjects
        ]
    )
    assert 1.0 < math.degrees(dev.mean()) < 6.0
    assert math.degrees(dev.max()) < 15.0


def test_truth_and_input_dicts_are_json_and_separate(subjects: list[Subject]) -> None:
    s = subjects[0]
    truth = json.loads(json.dumps(s.to_truth_dict()))
    given = json.loads(json.dumps(s.to_input_dict()))
    assert set(given) == {"name", "height_m", "q_G_Bt_measured", "manual_measurements_m"}
    # Nothing a real user cannot know leaks into the input dict.
    assert not {"segments_m", "q_Bu_Su", "q_Sh_Sc", "glove_fit"} & set(given)
    assert truth["segments_m"]["l5"] == pytest.approx(s.segments.l5)
    np.testing.assert_allclose(truth["bone_lengths_m"], s.hand.bone_lengths_m)
    for key, R in (
        ("q_Bh_Sh", s.R_Bh_Sh),
        ("q_Bu_Su", s.R_Bu_Su),
        ("q_Bf_Sf", s.R_Bf_Sf),
        ("q_Sh_Sc", s.R_Sh_Sc),
        ("q_G_Bt", s.R_G_Bt),
    ):
        q = np.array(truth[key])
        assert q.shape == (4,) and q[0] >= 0
        np.testing.assert_allclose(matrix_from_quaternion(q), R, atol=1e-12)
    np.testing.assert_allclose(
        matrix_from_quaternion(np.array(given["q_G_Bt_measured"])), s.R_G_Bt_measured, atol=1e-12
    )
    assert given["manual_measurements_m"]["l1"] == pytest.approx(s.manual_measurements.l1)


def test_glove_fit_follows_the_hand(subjects: list[Subject]) -> None:
    ratio = np.array([s.glove_fit.fit_ratio for s in subjects])
    lengths = np.array([s.hand_length_m for s in subjects])
    np.testing.assert_allclose(ratio, lengths / subjects[0].glove_fit.glove_hand_length_m)
    assert ratio.min() < 1.0 < ratio.max()
