"""Personalisation labels from depth poses, their pairing with the glove, and reading the glove."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import (
    ANGLE_INDEX,
    ANGLE_LIMITS,
    ANGLE_NAMES,
    ANGLES,
    JOINT_INDEX,
    N_ANGLES,
    N_JOINTS,
    HandShape,
    default_hand_shape,
    forward_kinematics,
    hand_shape_from_anthropometry,
)
from handctl.errors import SessionFormatError, ShapeError
from handctl.geometry.rotations import rotation_x, rotation_y, rotation_z
from handctl.glove_model.labels import (
    ANGLE_JOINTS,
    DEFAULT_LAG_S,
    AngleLabels,
    depth_angle_labels,
    estimate_glove_lag,
    pair_with_glove,
    read_glove,
)
from handctl.perception.track import DepthTrack
from handctl.session import topics
from handctl.session.samples import GloveSample, HandAnglesSample
from handctl.session.writer import SessionWriter

NS = 1_000_000_000


def interior_angles(rng: np.random.Generator, n: int) -> np.ndarray:
    """Angles well inside the limits (away from the straight-thumb singularity)."""
    lo, hi = ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1]
    pad = 0.15 * (hi - lo)
    a = rng.uniform(lo + pad, hi - pad, (n, N_ANGLES))
    a[:, ANGLE_INDEX["thumb_mcp_flex"]] = rng.uniform(0.3, 0.8, n)
    a[:, ANGLE_INDEX["thumb_ip_flex"]] = rng.uniform(0.3, 1.1, n)
    return a


def fk_track(
    angles: np.ndarray, shape: HandShape, rng: np.random.Generator, noise_m: float = 0.0
) -> DepthTrack:
    n = angles.shape[0]
    p_H = forward_kinematics(angles, shape)
    a, b, c = rng.uniform(-np.pi, np.pi, (3, n))
    R = rotation_z(a) @ rotation_y(b / 2) @ rotation_x(c)
    t = np.stack([rng.uniform(-0.1, 0.1, n), rng.uniform(-0.1, 0.1, n), rng.uniform(0.3, 0.5, n)])
    joints = p_H @ np.swapaxes(R, -1, -2) + t.T[:, None, :]
    return DepthTrack(
        log_time_ns=1_000 * NS + np.arange(n, dtype=np.int64) * 33_333_333,
        found=np.ones(n, bool),
        joints_Sc=joints + rng.normal(0.0, noise_m, joints.shape),
        alpha=np.full((n, N_JOINTS), 0.95),
        hand_ambiguous=np.zeros(n, bool),
        finger_ambiguous=np.zeros((n, 5), bool),
    )


def with_fields(track: DepthTrack, **kw: np.ndarray) -> DepthTrack:
    fields = ("log_time_ns", "found", "joints_Sc", "alpha", "hand_ambiguous", "finger_ambiguous")
    return DepthTrack(*(kw.get(f, getattr(track, f)) for f in fields))


@pytest.fixture(scope="module")
def hand() -> HandShape:
    return hand_shape_from_anthropometry(0.18, np.random.default_rng(3))


# ------------------------------------------------------------------------------ labels


def test_ik_round_trip_recovers_the_angles(hand: HandShape) -> None:
    rng = np.random.default_rng(0)
    angles = interior_angles(rng, 50)
    labels = depth_angle_labels(fk_track(angles, hand, rng), hand)
    assert labels.source == "depth" and len(labels) == 50
    np.testing.assert_allclose(labels.angles, angles, atol=1e-6)
    np.testing.assert_allclose(labels.weight, 0.95)
    assert labels.valid.all()


def test_ik_round_trip_with_joint_noise(hand: HandShape) -> None:
    rng = np.random.default_rng(1)
    angles = interior_angles(rng, 300)
    labels = depth_angle_labels(fk_track(angles, hand, rng, noise_m=0.001), hand)
    err = np.abs(labels.angles - angles)
    # 1 mm per coordinate on 2-5 cm phalanges: a few hundredths of a radian on most angles,
    # about 0.1 rad on the short distal phalanges (the error grows linearly with the noise).
    assert err.mean() < 0.07
    per_angle = err.mean(axis=0)
    assert per_angle[ANGLE_INDEX["index_mcp_flex"]] < 0.04
    assert per_angle.max() < 0.15, dict(zip(ANGLE_NAMES, per_angle.round(3), strict=True))


def test_wrong_template_still_close(hand: HandShape) -> None:
    # The labels of a user whose palm differs from the template: the frame tilts a little.
    rng = np.random.default_rng(2)
    angles = interior_angles(rng, 100)
    labels = depth_angle_labels(fk_track(angles, hand, rng), default_hand_shape())
    assert np.abs(labels.angles - angles).mean() < 0.03


def test_ambiguous_fingers_and_unconfident_joints_are_masked(hand: HandShape) -> None:
    rng = np.random.default_rng(3)
    track = fk_track(interior_angles(rng, 20), hand, rng)
    fingers = track.finger_ambiguous.copy()
    fingers[:10, 2] = True  # middle ambiguous in the first half
    alpha = track.alpha.copy()
    alpha[:, JOINT_INDEX["index_j3"]] = 0.2  # index tip never confident
    labels = depth_angle_labels(with_fields(track, finger_ambiguous=fingers, alpha=alpha), hand)
    middle = [i for i, n in enumerate(ANGLE_NAMES) if n.startswith("middle")]
    others = [i for i, n in enumerate(ANGLE_NAMES) if not n.startswith(("middle", "index"))]
    assert not labels.valid[:10, middle].any()
    assert labels.valid[10:, middle].all()
    assert labels.valid[:, others].all()
    # The tip defines the DIP flexion and the finger's plane (abduction), not MCP/PIP flexion.
    for name, valid in (
        ("index_dip_flex", False),
        ("index_mcp_abd", False),
        ("index_mcp_flex", True),
        ("index_pip_flex", True),
    ):
        assert labels.valid[:, ANGLE_INDEX[name]].all() == valid, name
    # Weight follows the smallest alpha of an angle's joints.
    alpha = track.alpha.copy()
    alpha[:, JOINT_INDEX["ring_base"]] = 0.7
    labels = depth_angle_labels(with_fields(track, alpha=alpha), hand)
    for name in ("ring_mcp_flex", "ring_pip_flex", "ring_dip_flex", "ring_mcp_abd"):
        want = 0.95 if name == "ring_dip_flex" else 0.7
        np.testing.assert_allclose(labels.weight[:, ANGLE_INDEX[name]], want, err_msg=name)
    assert (
        depth_angle_labels(with_fields(track, alpha=alpha), hand, min_alpha=0.8)
        .valid[:, ANGLE_INDEX["ring_pip_flex"]]
        .sum()
        == 0
    )


def test_every_angle_depends_on_its_own_joint() -> None:
    for spec, joints in zip(ANGLES, ANGLE_JOINTS, strict=True):
        assert JOINT_INDEX[spec.joint] in joints, spec.name


def test_label_arrays_are_checked() -> None:
    with pytest.raises(ShapeError, match=r"angles must have shape \(2, 21\)"):
        AngleLabels(np.array([1, 2]), np.zeros((2, 20)), np.zeros((2, 21)), "depth")
    with pytest.raises(ShapeError, match="integer nanoseconds"):
        AngleLabels(np.array([1.0, 2.0]), np.zeros((2, 21)), np.zeros((2, 21)), "depth")
    labels = AngleLabels([3, 4, 5], np.zeros((3, 21)), np.ones((3, 21)), "depth")
    assert labels.log_time_ns.dtype == np.int64 and len(labels.select([0, 2])) == 2


def test_unusable_frames_are_dropped(hand: HandShape) -> None:
    rng = np.random.default_rng(4)
    track = fk_track(interior_angles(rng, 12), hand, rng)
    found = track.found.copy()
    found[[1, 5]] = False
    joints = track.joints_Sc.copy()
    joints[[1, 5]] = np.nan
    hand_amb = track.hand_ambiguous.copy()
    hand_amb[[2, 5, 7]] = True
    labels = depth_angle_labels(
        with_fields(track, found=found, joints_Sc=joints, hand_ambiguous=hand_amb), hand
    )
    keep = np.setdiff1d(np.arange(12), [1, 2, 5, 7])
    np.testing.assert_array_equal(labels.log_time_ns, track.log_time_ns[keep])
    assert np.isfinite(labels.angles).all()
    empty = depth_angle_labels(track.select(np.zeros(12, bool)), hand)
    assert len(empty) == 0 and empty.angles.shape == (0, N_ANGLES)
    with pytest.raises(ValueError):
        depth_angle_labels(track, hand, min_alpha=-0.1)


# ------------------------------------------------------------------------------ pairing


def _labels_at(t_ns: np.ndarray, seed: int = 0) -> AngleLabels:
    rng = np.random.default_rng(seed)
    return AngleLabels(
        np.asarray(t_ns, np.int64),
        rng.uniform(-0.2, 1.0, (len(t_ns), N_ANGLES)),
        np.ones((len(t_ns), N_ANGLES)),
        "depth",
    )


def _glove_ramp(t_ns: np.ndarray) -> np.ndarray:
    # Readings linear in time: interpolation is exact, and a reading says when it was taken.
    s = (t_ns - t_ns[0]) / NS
    return np.stack([s * (k + 1) + k for k in range(44)], axis=1)


def test_pairing_reads_the_glove_at_the_frame_exposure() -> None:
    glove_t = 5 * NS + np.round(np.arange(600) * NS / 60).astype(np.int64)  # 10 s at 60 Hz
    glove = _glove_ramp(glove_t)
    cam_t = 5 * NS + 400_000_000 + np.round(np.arange(150) * NS / 30).astype(np.int64)
    labels = _labels_at(cam_t)
    X, Y, W = pair_with_glove(labels, glove_t, glove)
    assert X.shape == (150, 44) and Y.shape == (150, N_ANGLES) and W.shape == (150, N_ANGLES)
    np.testing.assert_allclose(X, _glove_ramp_at(cam_t - round(DEFAULT_LAG_S * NS), glove_t))
    np.testing.assert_array_equal(Y, labels.angles)
    # A frame logged exactly on a glove reading (lag 0) takes that reading.
    X0, _, _ = pair_with_glove(_labels_at(glove_t[[30, 31]]), glove_t, glove, lag_s=0.0)
    np.testing.assert_array_equal(X0, glove[[30, 31]])


def _glove_ramp_at(t_ns: np.ndarray, glove_t: np.ndarray) -> np.ndarray:
    s = (t_ns - glove_t[0]) / NS
    return np.stack([s * (k + 1) + k for k in range(44)], axis=1)


def test_pairing_skips_gaps_edges_and_empty_labels() -> None:
    glove_t = np.round(np.arange(120) * NS / 60).astype(np.int64) + NS
    glove = _glove_ramp(glove_t)
    drop = np.r_[50:54]  # a 4-reading dropout (83 ms)
    glove_t_gap, glove_gap = np.delete(glove_t, drop), np.delete(glove, drop, axis=0)
    lag = round(DEFAULT_LAG_S * NS)
    inside = glove_t[52] + lag  # in the dropout
    one_missing = glove_t[20] + 5_000_000 + lag  # reading 21 missing: the next is 28 ms away
    before = glove_t[0] - 1 + lag
    after = glove_t[-1] + 1 + lag
    fine = glove_t[70] + 3_000_000 + lag
    t = np.array([inside, before, after, fine, one_missing])
    X, _, _ = pair_with_glove(
        _labels_at(t), np.delete(glove_t_gap, 21), np.delete(glove_gap, 21, axis=0)
    )
    np.testing.assert_allclose(X, _glove_ramp_at(np.array([fine - lag]), glove_t))
    # A wider tolerance bridges the single missing reading, not the dropout.
    X, _, _ = pair_with_glove(
        _labels_at(t), np.delete(glove_t_gap, 21), np.delete(glove_gap, 21, axis=0), max_dt_s=0.04
    )
    assert X.shape[0] == 2
    # Labels whose every weight is 0 carry nothing; NaN readings are never paired.
    labels = _labels_at(t)
    weight = labels.weight.copy()
    weight[3] = 0.0
    labels = AngleLabels(labels.log_time_ns, labels.angles, weight, "depth")
    assert pair_with_glove(labels, glove_t, glove)[0].shape[0] == 2  # one_missing + inside
    nan_glove = glove.copy()
    nan_glove[70:72, 5] = np.nan
    assert pair_with_glove(_labels_at(t[3:4]), glove_t, nan_glove)[0].shape[0] == 0
    with pytest.raises(ShapeError):
        pair_with_glove(_labels_at(t), glove_t[:-1], glove)
    with pytest.raises(ShapeError):
        pair_with_glove(_labels_at(t), glove_t.astype(float), glove)
    with pytest.raises(ValueError):
        pair_with_glove(_labels_at(t), glove_t, glove, max_dt_s=0.0)


def test_lag_estimate_recovers_camera_minus_glove_latency() -> None:
    rng = np.random.default_rng(5)
    capture_g = np.round(np.arange(1800) * NS / 60).astype(np.int64)  # 30 s glove
    capture_c = capture_g[::2]

    def pose(t_ns: np.ndarray) -> np.ndarray:
        s = t_ns / NS
        f = np.linspace(0.3, 1.1, N_ANGLES)
        return 0.5 + 0.4 * np.sin(2 * np.pi * f * s[:, None] + np.arange(N_ANGLES))

    mix = rng.normal(size=(N_ANGLES, 44))
    glove = np.tanh(pose(capture_g) @ mix / 4) + rng.normal(0, 0.01, (capture_g.size, 44))
    glove_log = capture_g + 4_000_000 + rng.normal(0, 1e6, capture_g.size).astype(np.int64)
    cam_log = capture_c + 25_000_000 + rng.normal(0, 3e6, capture_c.size).astype(np.int64)
    labels = AngleLabels(
        cam_log,
        pose(capture_c) + rng.normal(0, 0.05, (capture_c.size, N_ANGLES)),
        np.ones((capture_c.size, N_ANGLES)),
        "depth",
    )
    lag = estimate_glove_lag(labels, np.sort(glove_log), glove[np.argsort(glove_log)])
    assert abs(lag - 0.021) < 0.003


# ------------------------------------------------------------------------------ reading


def _write_glove_session(path: Path, *, with_glove: bool, names: bool = True) -> Path:
    rng = np.random.default_rng(6)
    with SessionWriter(path) as w:
        if names:
            w.add_json_metadata("glove", {"channel_names": [f"s{i}" for i in range(44)]})
        for k in range(30):
            t = 2 * NS + k * 16_666_667
            if with_glove:
                w.write(
                    topics.GLOVE_RAW,
                    GloveSample(t, "glove", k, rng.normal(size=44).astype(np.float32)),
                    t + 4_000_000,
                )
            w.write(topics.TRUTH_HAND_ANGLES, HandAnglesSample(t, "hand", np.zeros(N_ANGLES)), t)
    return path


def test_read_glove(tmp_path: Path) -> None:
    path = _write_glove_session(tmp_path / "g.mcap", with_glove=True)
    t, readings, names = read_glove(path)
    assert t.dtype == np.int64 and t.shape == (30,) and np.all(np.diff(t) > 0)
    assert t[0] == 2 * NS + 4_000_000
    assert readings.shape == (30, 44) and readings.dtype == np.float64
    assert names == tuple(f"s{i}" for i in range(44))
    _, _, generic = read_glove(
        _write_glove_session(tmp_path / "n.mcap", with_glove=True, names=False)
    )
    assert generic[0] == "ch00" and len(generic) == 44


def test_read_glove_without_topic_is_a_clear_error(tmp_path: Path) -> None:
    path = _write_glove_session(tmp_path / "none.mcap", with_glove=False)
    with pytest.raises(
        SessionFormatError, match=r"none.mcap has no glove readings \(topic /glove/raw\)"
    ):
        read_glove(path)


# ------------------------------------------------------------------------------ end to end


@pytest.fixture(scope="module")
def short_take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 10 s take with the hand in view, and its copy without truth."""
    from handctl.cli.main import main
    from handctl.session.strip import strip_truth

    folder = tmp_path_factory.mktemp("labels_take")
    path = folder / "free.mcap"
    args = ["--scenario", "free", "--subject", "eval-0006", "--seed", "2", "--duration", "10"]
    assert main(["record", "--quiet", "--out", str(path), *args]) == 0
    return path, strip_truth(path, folder / "free_no_truth.mcap")


def _truth_angles_at_frames(path: Path, frame_log_ns: np.ndarray) -> np.ndarray:
    """The true angles at each depth frame's exposure (tests only: reads /truth)."""
    from handctl.session.reader import SessionReader

    with SessionReader(path) as reader:
        exposure = {
            s.log_time_ns: s.value.stamp_ns for s in reader.samples_of(topics.TRUTH_HAND_JOINTS)
        }
        truth = {
            s.value.stamp_ns: s.value.angles for s in reader.samples_of(topics.TRUTH_HAND_ANGLES)
        }
    stamps = np.array(sorted(truth))
    out = []
    for t in frame_log_ns:
        # The glove's 60 Hz grid holds every 30 Hz camera instant (to rounding).
        k = int(np.argmin(np.abs(stamps - exposure[int(t)])))
        assert abs(int(stamps[k]) - exposure[int(t)]) < 1_000_000
        out.append(truth[int(stamps[k])])
    return np.stack(out)


def test_labels_from_the_real_network_without_truth(short_take: tuple[Path, Path]) -> None:
    from handctl.calibration.bones import calibrate_bones
    from handctl.perception.estimator import DepthPoseEstimator
    from handctl.perception.track import estimate_depth_track
    from handctl.sim.subject import Subject

    path, stripped = short_take
    estimator = DepthPoseEstimator.load()
    results = []
    for session in (path, stripped):
        # 10 s, every frame: the networks fine-tuned with the bone loss (v4 on) are less sure of
        # the ring finger's distal bone than v3 was (v4: in the first 5 s, 5 of 150 frames see it
        # with alpha >= 0.6, against 34), so 20 frames of a 5 s take held no confident view.
        track = estimate_depth_track(session, estimator)
        bones = calibrate_bones(track, min_frames=3)
        labels = depth_angle_labels(track, bones.shape)
        glove_t, glove, names = read_glove(session)
        results.append((bones, labels, pair_with_glove(labels, glove_t, glove), names))

    (bones, labels, (X, Y, W), names), (bones2, labels2, pairs2, names2) = results
    # No leak: the copy without /truth gives exactly the same calibration and labels.
    np.testing.assert_array_equal(bones.lengths_m, bones2.lengths_m)
    np.testing.assert_array_equal(labels.log_time_ns, labels2.log_time_ns)
    np.testing.assert_array_equal(labels.angles, labels2.angles)
    np.testing.assert_array_equal(labels.weight, labels2.weight)
    for a, b in zip((X, Y, W), pairs2, strict=True):
        np.testing.assert_array_equal(a, b)
    assert names == names2 and len(names) == 44

    # Against the truth (measured on 60 s held-out takes: bones 1.4-1.6 mm, labels 0.11-0.14
    # rad mean absolute error over the valid angles).
    truth_bones = Subject.from_name("eval-0006").hand.bone_lengths_m.reshape(-1)
    assert np.abs(bones.lengths_m - truth_bones).mean() < 3e-3
    assert len(labels) >= 15 and labels.valid.mean() > 0.4
    truth = _truth_angles_at_frames(path, labels.log_time_ns)
    err = np.abs(labels.angles - truth)[labels.valid]
    assert err.mean() < 0.25
    # Every label but possibly the first (before the glove's first reading) is paired.
    assert X.shape[1] == 44 and X.shape[0] >= len(labels) - 1
    assert np.isfinite(X).all()


def test_label_and_bone_code_never_touch_truth() -> None:
    import handctl.calibration.bones as bones_module
    import handctl.glove_model.labels as labels_module

    for module in (bones_module, labels_module):
        source = Path(module.__file__).read_text()
        assert "handctl.sim" not in source and "TRUTH" not in source, module.__name__
        assert '"/truth' not in source, module.__name__
