"""Tests of the stretch-glove model: layout, response properties, streaming and the domain gap."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.body import (
    ANGLE_INDEX,
    ANGLE_NAMES,
    N_ANGLES,
    hand_shape_from_anthropometry,
    sample_angles,
)
from handctl.errors import ConfigError, ShapeError
from handctl.sim.glove_model import (
    CHANNEL_INDEX,
    CHANNEL_NAMES,
    GLOVE_LAYOUT,
    GRID_MASK,
    GRID_SHAPE,
    N_CHANNELS,
    GloveFit,
    GloveModel,
    GloveNoise,
    channel_grid_index,
    draw_glove_fit,
    readings_to_grid,
)

# Users for the domain-gap experiment: hand lengths spread like adults' (0.17-0.21 m).
N_TRAIN_USERS = 20
SAMPLES_PER_USER = 1500


def _user(seed: int) -> GloveModel:
    rng = np.random.default_rng(seed)
    hand_length = float(np.clip(0.19 + 0.01 * rng.standard_normal(), 0.17, 0.21))
    hand = hand_shape_from_anthropometry(hand_length, rng)
    return GloveModel.for_subject(draw_glove_fit(hand, rng), rng)


def test_layout_has_44_unique_channels_on_distinct_cells() -> None:
    assert len(GLOVE_LAYOUT) == N_CHANNELS == len(CHANNEL_NAMES) == 44
    assert len(set(CHANNEL_NAMES)) == 44
    cells = channel_grid_index()
    assert cells.shape == (44, 2)
    assert len({tuple(c) for c in cells}) == 44
    assert np.all(cells >= 0) and np.all(cells < np.array(GRID_SHAPE))
    assert GRID_MASK.sum() == 44
    # Every joint angle stretches at least one channel.
    covered = {name for ch in GLOVE_LAYOUT for term in ch.terms for name, _ in term.combo}
    assert covered == set(ANGLE_NAMES)
    # Each long finger has cells over its MCP, PIP and DIP, in one column, proximal to distal.
    for f in ("index", "middle", "ring", "pinky"):
        rows = [GLOVE_LAYOUT[CHANNEL_INDEX[f"{f}_{j}"]].row for j in ("mcp", "pip", "dip")]
        cols = {GLOVE_LAYOUT[CHANNEL_INDEX[f"{f}_{j}"]].col for j in ("mcp", "pip", "dip")}
        assert rows == sorted(rows) and len(cols) == 1


def test_readings_to_grid_places_each_channel_in_its_cell() -> None:
    values = np.arange(44, dtype=np.float32)[None].repeat(3, axis=0)
    grid = readings_to_grid(values, fill=-1.0)
    assert grid.shape == (3, *GRID_SHAPE) and grid.dtype == np.float32
    cells = channel_grid_index()
    np.testing.assert_array_equal(grid[:, cells[:, 0], cells[:, 1]], values)
    assert np.all(grid[:, ~GRID_MASK] == -1.0)
    with pytest.raises(ShapeError):
        readings_to_grid(np.zeros((3, 43)))


def test_readings_shape_dtype_and_units() -> None:
    model = _user(1)
    angles = sample_angles(np.random.default_rng(0), 200)
    r = model.readings(angles)
    assert r.shape == (200, 44) and r.dtype == np.float32
    assert np.all(np.isfinite(r))
    # Capacitances of tens of pF, changing by several pF over the range of motion.
    assert r.min() > 10.0 and r.max() < 200.0
    assert np.median(r.max(axis=0) - r.min(axis=0)) > 5.0


def test_response_is_smooth_monotone_in_flexion_and_local() -> None:
    model = _user(2)
    theta = np.linspace(0.0, 1.5, 61)
    angles = np.zeros((61, N_ANGLES))
    angles[:, ANGLE_INDEX["index_pip_flex"]] = theta
    resp = model.response(angles)
    pip = resp[:, CHANNEL_INDEX["index_pip"]]
    assert np.all(np.diff(pip) > 0)  # the cell over the joint stretches with flexion
    # Smooth: second differences are small compared with the first.
    assert np.max(np.abs(np.diff(pip, 2))) < 0.2 * np.max(np.abs(np.diff(pip)))
    # Nonlinear: the response saturates, the slope falls along the range.
    slope = np.diff(pip)
    assert slope[-1] < 0.8 * slope[len(slope) // 3]
    # Local: a pinky channel far away barely moves (cross-talk only reaches neighbours).
    change = np.abs(resp[-1] - resp[0])
    assert change[CHANNEL_INDEX["pinky_dip"]] < 0.01 * change[CHANNEL_INDEX["index_pip"]]


def test_users_differ_at_rest_and_bigger_hands_stretch_more() -> None:
    # The same draw of the random part of the fit (gains, girth, ...) for both hands, the glove
    # centred on the joints and a linear sensor (no saturation, no cross-talk): the per-user
    # spread, where the cells sit and the saturation (a pre-stretched cell has less range left)
    # would hide the effect of size on the elongation.
    small_hand = hand_shape_from_anthropometry(0.17)
    big_hand = hand_shape_from_anthropometry(0.21)

    def linear_glove(hand: object) -> GloveModel:
        d = draw_glove_fit(hand, np.random.default_rng(3)).as_dict()  # type: ignore[arg-type]
        d["saturation_strain"] = [50.0] * N_CHANNELS
        d["crosstalk"] = 0.0
        for key in ("placement_shift", "cell_shift", "twist_rad"):
            d[key] = [0.0] * len(d[key])  # type: ignore[arg-type]
        return GloveModel.for_subject(GloveFit.from_dict(d), np.random.default_rng(4), redon=False)

    small, big = linear_glove(small_hand), linear_glove(big_hand)
    assert not np.array_equal(small.rest_capacitance_pF, big.rest_capacitance_pF)
    assert small.fit.fit_ratio < 1.0 < big.fit.fit_ratio
    assert np.mean(big.prestrain) > np.mean(small.prestrain) + 0.1
    flexed = np.zeros(N_ANGLES)
    for f in ("index", "middle", "ring", "pinky"):
        flexed[ANGLE_INDEX[f"{f}_pip_flex"]] = 1.2
    cols = [CHANNEL_INDEX[f"{f}_pip"] for f in ("index", "middle", "ring", "pinky")]
    d_small = (small.response(flexed) - small.rest_capacitance_pF)[cols]
    d_big = (big.response(flexed) - big.rest_capacitance_pF)[cols]
    assert np.all(d_big > d_small)


def test_stream_blocks_match_one_call_and_drift_carries_over() -> None:
    model = _user(4)
    angles = sample_angles(np.random.default_rng(5), 600)
    t = np.arange(600, dtype=np.int64) * 16_666_667
    whole = model.stream(np.random.default_rng(6)).step_block(angles, t)
    stream = model.stream(np.random.default_rng(6))
    parts = [stream.step_block(angles[a:b], t[a:b]) for a, b in ((0, 1), (1, 250), (250, 600))]
    np.testing.assert_array_equal(np.concatenate(parts), whole)
    assert np.any(stream.drift_pF != 0.0)
    with pytest.raises(ValueError, match="continue"):
        stream.step_block(angles[:5], t[:5])


def test_noise_and_drift_levels() -> None:
    model = _user(7)
    noise = GloveNoise(white_pF=0.1, drift_pF_per_sqrt_s=0.05)
    model = GloveModel(model.fit, noise, np.random.default_rng(8))
    n = 6000  # 100 s at 60 Hz
    angles = np.zeros((n, N_ANGLES))
    r = model.readings(angles).astype(float) - model.response(angles)
    # Sample-to-sample differences are dominated by white noise (sqrt 2 sigma).
    assert np.diff(r, axis=0).std() / np.sqrt(2) == pytest.approx(0.1, rel=0.05)
    # Over 100 s the drift wanders by about 0.05 * sqrt(100) = 0.5 pF per channel.
    end_drift = r[-500:].mean(axis=0) - r[:500].mean(axis=0)
    assert 0.2 < end_drift.std() < 0.9


def test_same_subject_same_fit_and_bad_inputs() -> None:
    hand = hand_shape_from_anthropometry(0.19)
    a = draw_glove_fit(hand, np.random.default_rng(9))
    b = draw_glove_fit(hand, np.random.default_rng(9))
    np.testing.assert_array_equal(a.channel_gain, b.channel_gain)
    assert GloveFit.from_dict(a.as_dict()).crosstalk == a.crosstalk
    model = GloveModel.for_subject(a, np.random.default_rng(0))
    with pytest.raises(ShapeError):
        model.response(np.zeros((4, 20)))
    with pytest.raises(ShapeError):
        model.response(np.full((1, N_ANGLES), np.nan))
    with pytest.raises(ConfigError):
        GloveModel.for_subject("nobody", np.random.default_rng(0))  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        GloveNoise(white_pF=-0.1)


def _features(x: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    z = (x - mean) / std
    return np.hstack([np.ones((z.shape[0], 1)), z, z**2, z**3])


def _ridge(f: np.ndarray, y: np.ndarray, lam: float = 1e-3) -> np.ndarray:
    a = f.T @ f + lam * f.shape[0] * np.eye(f.shape[1])
    return np.linalg.solve(a, f.T @ y)


def test_generic_model_has_a_domain_gap_that_a_personal_model_closes() -> None:
    rng = np.random.default_rng(10)
    xs, ys = [], []
    for u in range(N_TRAIN_USERS):
        angles = sample_angles(rng, SAMPLES_PER_USER)
        xs.append(_user(1000 + u).readings(angles).astype(float))
        ys.append(angles)
    x, y = np.vstack(xs), np.vstack(ys)
    mean, std = x.mean(axis=0), x.std(axis=0)
    generic = _ridge(_features(x, mean, std), y)

    generic_err, personal_err, redonned_err = [], [], []
    for u in range(3):
        user = _user(5000 + u)
        a_train, a_test = sample_angles(rng, SAMPLES_PER_USER), sample_angles(rng, SAMPLES_PER_USER)
        x_train = user.readings(a_train).astype(float)
        x_test = user.readings(a_test).astype(float)
        m_u, s_u = x_train.mean(axis=0), x_train.std(axis=0)
        personal = _ridge(_features(x_train, m_u, s_u), a_train)
        generic_err.append(np.abs(_features(x_test, mean, std) @ generic - a_test).mean())
        personal_err.append(np.abs(_features(x_test, m_u, s_u) @ personal - a_test).mean())
        # The same user in a later session: the glove taken off and put on again.
        again = GloveModel.for_subject(user.fit, np.random.default_rng(6000 + u))
        x_again = again.readings(a_test).astype(float)
        redonned_err.append(np.abs(_features(x_again, m_u, s_u) @ personal - a_test).mean())
    g, p = float(np.mean(generic_err)), float(np.mean(personal_err))
    r = float(np.mean(redonned_err))
    print(
        f"glove domain gap: generic MAE {g:.3f} rad, personal MAE {p:.3f} rad "
        f"(after re-donning {r:.3f}), ratio {g / p:.1f}"
    )
    assert g >= 3.0 * p  # a large domain gap on a new user...
    assert p < 0.08  # ...while each user's mapping stays learnable (mean error < 4.6°)
    assert r < 0.12  # and it is the user's: it carries over to the next session
    assert r < 0.5 * g


def test_for_subject_uses_the_subjects_fit() -> None:
    from handctl.sim.subject import Subject

    subject = Subject.from_name("glove_user")
    model = GloveModel.for_subject(subject, np.random.default_rng(0), redon=False)
    np.testing.assert_array_equal(model.fit.channel_gain, subject.glove_fit.channel_gain)
    # Re-donning moves offsets a little, not a lot.
    redone = GloveModel.for_subject(subject, np.random.default_rng(1))
    shift = redone.rest_capacitance_pF - model.rest_capacitance_pF
    assert 0.0 < np.abs(shift).mean() < 1.0
