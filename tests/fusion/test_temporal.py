"""The local fusion's memory across frames (handctl.fusion.temporal): the smoothed correction,
the slow angle bias, their limits, bad input, the batch path and the engine's use of it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import N_ANGLES, inverse_kinematics
from handctl.errors import ConfigError, ShapeError
from handctl.fusion.learned_merge import (
    N_MERGE_FEATURES,
    LearnedMerge,
    load_learned_merge,
)
from handctl.fusion.local import LocalFusionParams
from handctl.fusion.temporal import TemporalMerge, TemporalMergeParams, temporal_merge_batch

FRAME_NS = 33_333_333
ONES = np.ones(N_ANGLES)


def _take(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A take of n frames at 30 Hz: glove, a merge's output, depth, α, merged flags."""
    rng = np.random.default_rng(seed)
    glove = rng.uniform(0.0, 1.0, (n, N_ANGLES))
    merged = glove + rng.normal(0.0, 0.05, glove.shape)
    depth = merged + rng.normal(0.0, 0.1, glove.shape)
    alpha = rng.uniform(0.0, 1.0, glove.shape)
    is_merged = rng.uniform(size=n) < 0.7
    return {
        "t_ns": np.arange(n, dtype=np.int64) * FRAME_NS,
        "glove": glove,
        "merged": merged,
        "depth": np.where(is_merged[:, None], depth, np.nan),
        "depth_alpha": np.where(is_merged[:, None], alpha, 0.0),
        "is_merged": is_merged,
    }


def test_off_is_the_per_frame_merge_and_batch_equals_steps() -> None:
    take = _take(200)
    off = TemporalMergeParams(smoothing_tau_s=0.0, bias_gain=0.0)
    out = temporal_merge_batch(**take, params=off)
    want = np.where(take["is_merged"][:, None], take["merged"], take["glove"])
    np.testing.assert_allclose(out, want, atol=1e-12)

    on = TemporalMergeParams()
    batch = temporal_merge_batch(**take, params=on)
    filt = TemporalMerge(on)
    for i in range(200):
        if take["is_merged"][i]:
            row = filt.step(
                int(take["t_ns"][i]),
                take["glove"][i],
                take["merged"][i],
                take["depth"][i],
                take["depth_alpha"][i],
            )
        else:
            row = filt.step(int(take["t_ns"][i]), take["glove"][i], take["merged"][i])
        np.testing.assert_allclose(batch[i], row, atol=1e-12)
    assert not np.allclose(batch, want)


def test_a_steady_depth_offset_becomes_the_bias_of_every_pose() -> None:
    prm = TemporalMergeParams(smoothing_tau_s=0.0, bias_tau_s=10.0, bias_gain=0.5)
    filt = TemporalMerge(prm)
    g = np.full(N_ANGLES, 0.4)
    corr = 0.02
    delta = np.linspace(-0.1, 0.1, N_ANGLES)  # where depth lies against the merged pose
    alpha = np.full(N_ANGLES, 0.8)
    alpha[3] = 0.0  # an angle without confidence never moves its bias...
    depth = g + corr + delta
    depth[3] = 5.0  # ...whatever its depth value
    out = filt.step(0, g, g + corr)
    np.testing.assert_allclose(out, g)  # nothing seen yet: the glove's pose
    for i in range(1, 600):  # 20 s: the running means are within 5 % of the offsets
        out = filt.step(i * FRAME_NS, g, g + corr, depth, alpha)
    seen = alpha > 0
    want = g + corr + 0.5 * np.where(seen, delta, 0.0)
    np.testing.assert_allclose(out, want, atol=0.05 * 0.5 * 0.1)
    assert np.all(np.abs(out - g - corr) <= np.abs(want - g - corr) + 1e-12)  # shrunk, not more
    assert filt.offset[3] == 0.0
    # Out of view: the glove's pose gets the glove's bias against depth, and keeps it.
    glove_bias = 0.5 * np.where(seen, corr + delta, 0.0)
    np.testing.assert_allclose(filt.offset, glove_bias, atol=0.05 * 0.12)
    later = filt.step(100 * NS_PER_S, g + 0.3, g + 0.3)
    np.testing.assert_allclose(later, g + 0.3 + filt.offset, atol=1e-12)
    np.testing.assert_allclose(filt.offset, glove_bias, atol=0.05 * 0.12)


NS_PER_S = 1_000_000_000


def test_the_correction_is_smoothed_and_starts_afresh_after_a_gap() -> None:
    prm = TemporalMergeParams(smoothing_tau_s=0.05, restart_gap_s=0.1, bias_gain=0.0)
    filt = TemporalMerge(prm)
    g = np.zeros(N_ANGLES)
    d, a = np.zeros(N_ANGLES), np.ones(N_ANGLES)
    assert np.allclose(filt.step(0, g, g + 0.1, d, a), 0.1)  # first frame: taken whole
    # A step of the correction to 0.3: the next frame moves by 1 - exp(-dt / tau) of it.
    k = 1.0 - math.exp(-FRAME_NS * 1e-9 / 0.05)
    out = filt.step(FRAME_NS, g, g + 0.3, d, a)
    np.testing.assert_allclose(out, 0.1 + k * 0.2, atol=1e-12)
    # A glove-only frame in between does not count as a gap filler...
    filt.step(2 * FRAME_NS, g, g)
    out = filt.step(3 * FRAME_NS, g, g + 0.3, d, a)
    assert 0.1 + k * 0.2 < out[0] < 0.3
    # ...but 0.2 s without a merged frame starts the smoothing afresh.
    out = filt.step(3 * FRAME_NS + NS_PER_S // 5, g, g - 0.2, d, a)
    np.testing.assert_allclose(out, -0.2, atol=1e-12)


def test_bad_input_and_settings_are_clear_errors() -> None:
    filt = TemporalMerge()
    g = np.zeros(N_ANGLES)
    filt.step(10, g, g)
    with pytest.raises(ValueError, match="time order"):
        filt.step(5, g, g)
    with pytest.raises(ShapeError, match="glove"):
        filt.step(20, np.zeros(3), g)
    with pytest.raises(ShapeError, match="merged"):
        filt.step(20, g, np.full(N_ANGLES, np.nan))
    with pytest.raises(ValueError, match="depth_alpha is required"):
        filt.step(20, g, g, g)
    with pytest.raises(ShapeError, match=r"\[0, 1\]"):
        filt.step(20, g, g, g, np.full(N_ANGLES, 2.0))
    bad_depth = g.copy()
    bad_depth[0] = np.nan
    with pytest.raises(ShapeError, match="finite"):
        filt.step(20, g, g, bad_depth, ONES)
    # A NaN depth angle without confidence is fine.
    filt.step(20, g, g, bad_depth, np.where(np.arange(N_ANGLES) == 0, 0.0, 1.0))
    for key, value in (
        ("bias_gain", 1.5),
        ("bias_tau_s", 0.0),
        ("smoothing_tau_s", -1.0),
        ("restart_gap_s", float("nan")),
        ("bias_gain", True),
    ):
        with pytest.raises(ConfigError, match=key):
            TemporalMergeParams(**{key: value})
    with pytest.raises(ConfigError, match=r"unknown key.*bias_gian"):
        TemporalMergeParams.from_dict({"bias_gian": 0.5})
    with pytest.raises(TypeError, match="TemporalMergeParams"):
        TemporalMerge({"bias_gain": 0.5})  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match="shape"):
        temporal_merge_batch(
            np.zeros(3), np.zeros((3, N_ANGLES)), g[None], g[None], g[None], np.zeros(3, bool)
        )


def test_the_learned_merge_file_carries_the_settings(tmp_path: Path) -> None:
    prm = TemporalMergeParams(smoothing_tau_s=0.02, bias_tau_s=30.0, bias_gain=0.3)
    merge = LearnedMerge(
        np.zeros((N_ANGLES + 1, N_ANGLES)), np.zeros((N_MERGE_FEATURES, N_ANGLES)), temporal=prm
    )
    back = load_learned_merge(merge.save(tmp_path / "m.json"))
    assert back.temporal == prm
    record = json.loads((tmp_path / "m.json").read_text())
    assert record["temporal"]["bias_gain"] == 0.3
    # Files without the key (fitted before the stage existed) run frame by frame.
    del record["temporal"]
    (tmp_path / "old.json").write_text(json.dumps(record))
    assert load_learned_merge(tmp_path / "old.json").temporal is None
    record["temporal"] = {"bias_gain": 0.3, "smoothing": 1.0}
    (tmp_path / "bad.json").write_text(json.dumps(record))
    with pytest.raises(ConfigError, match=r"bad\.json.*unknown key.*smoothing"):
        load_learned_merge(tmp_path / "bad.json")
    assert load_learned_merge().temporal is not None  # the shipped merge has one


def test_the_engine_carries_the_bias_into_glove_only_poses() -> None:
    from tests.fusion.test_engine import (
        GLOVE_BIAS,
        NS,
        SHAPE,
        T0,
        make_setup,
        run,
        streams,
        true_angles,
    )

    # A merge that corrects nothing per frame, with a bias that takes the depth's whole pull:
    # depth is right and the glove is off by GLOVE_BIAS, so once the running means hold a few
    # seconds of frames every pose, glove-only ones and those while the camera is blind
    # included, is within a fifth of that (the means start from a zero prior).
    prm = TemporalMergeParams(smoothing_tau_s=0.0, bias_tau_s=10.0, bias_gain=1.0)
    merge = LearnedMerge(
        np.zeros((N_ANGLES + 1, N_ANGLES)), np.zeros((N_MERGE_FEATURES, N_ANGLES)), temporal=prm
    )
    samples, times = streams(5.0, dropout=(3.0, 4.0))
    out = run(samples, make_setup(times, local=LocalFusionParams(merge=merge)))
    late = [e for e in out if (e.t_ns - T0) / NS > 2.5]
    assert {e.kind for e in late} == {"camera", "glove"}
    assert any(e.hand_mode == "glove_only" and e.kind == "camera" for e in late)
    for e in late:
        truth = true_angles((e.t_ns - T0) / NS)
        assert np.abs(e.angles - truth).max() < 0.2 * GLOVE_BIAS, (e.kind, e.hand_mode)
        assert np.abs(e.glove_angles - truth - GLOVE_BIAS).max() < 2e-3  # the glove as it is
        # Both representations still agree.
        np.testing.assert_allclose(inverse_kinematics(e.joints_Sc, SHAPE), e.angles, atol=1e-6)
    # Without the stage the glove-only poses keep the glove's error.
    plain = LearnedMerge(merge.glove_weights, merge.merge_weights)
    out = run(samples, make_setup(times, local=LocalFusionParams(merge=plain)))
    glove_only = [e for e in out if e.kind == "glove"]
    assert min(np.abs(e.angles - true_angles((e.t_ns - T0) / NS)).min() for e in glove_only) > 0.07
