"""The learned local merge: glove recalibration and linear depth correction."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from handctl.body.hand import (
    ANGLES,
    FINGER_CHAINS,
    N_ANGLES,
    N_JOINTS,
    HandShape,
    default_hand_shape,
    forward_kinematics,
)
from handctl.errors import ConfigError, ShapeError
from handctl.fusion.error_model import AngleErrorModel
from handctl.fusion.learned_merge import (
    MAX_CORRECTION_RAD,
    N_CHAIN_FEATURES,
    N_MERGE_FEATURES,
    LearnedMerge,
    RecalibratedGlove,
    chain_disagreement,
    fit_glove_recalibration,
    fit_merge_weights,
    load_learned_merge,
    merge_features,
)
from handctl.fusion.local import LocalFusionParams, fuse_local_batch, local_params_for
from handctl.fusion.merges import AlphaMerge
from handctl.fusion.setup import build_live_setup

NO_FINGER = np.zeros(5, dtype=bool)
MIDDLE_ANGLES = list(range(9, 13))
FINGER_ANGLES = {
    0: range(0, 5),
    1: range(5, 9),
    2: range(9, 13),
    3: range(13, 17),
    4: range(17, 21),
}


def _constructed(seed: int, n: int) -> dict[str, np.ndarray]:
    """A glove with a common gain and offset error plus noise; depth noisier at low α."""
    rng = np.random.default_rng(seed)
    truth = rng.uniform(-0.2, 1.2, (n, N_ANGLES))
    glove = 0.7 * truth + 0.25 + rng.normal(0.0, 0.05, truth.shape)
    alpha = rng.uniform(0.05, 1.0, (n, N_ANGLES))
    depth = truth + rng.normal(0.0, 1.0, truth.shape) * (0.01 + 0.1 * (1.0 - alpha))
    return {"truth": truth, "glove": glove, "depth": depth, "alpha": alpha}


ZERO_MERGE = np.zeros((N_MERGE_FEATURES, N_ANGLES))


def _no_chain(n: int) -> np.ndarray:
    return np.zeros((n, N_CHAIN_FEATURES))


def _fitted(seed: int = 0, chain: bool = False) -> LearnedMerge:
    """Fitted on constructed data; with ``chain`` the chain block carries the recalibrated
    glove's remaining error (as a finger's tip offset does), else it is zero."""
    d = _constructed(seed, 4_000)
    A = fit_glove_recalibration(d["glove"], d["truth"])
    stage = LearnedMerge(A, ZERO_MERGE)
    g = stage.recalibrate_glove(d["glove"])
    c = _chain_like(g, d["truth"], seed) if chain else _no_chain(len(g))
    M = fit_merge_weights(g, d["depth"], d["truth"], d["alpha"], c)
    return LearnedMerge(A, M, provenance={"subjects": ["constructed"]})


def _chain_like(g: np.ndarray, truth: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(100 + seed)
    c = rng.normal(0.0, 0.01, (len(g), N_CHAIN_FEATURES))
    c[:, :N_ANGLES] += 0.3 * (truth - g)
    return c


def test_fit_removes_the_common_glove_error_and_the_merge_beats_the_recalibrated_glove() -> None:
    model = _fitted(0)
    test = _constructed(1, 3_000)
    raw = np.abs(test["glove"] - test["truth"]).mean()
    g = model.recalibrate_glove(test["glove"])
    rec = np.abs(g - test["truth"]).mean()
    # Gain and offset are gone; what is left is the noise (0.05 rad std, scaled by 1 / 0.7).
    assert rec < 0.5 * raw
    assert rec == pytest.approx(0.05 * np.sqrt(2 / np.pi) / 0.7, rel=0.1)
    merged, weight = model.merge(g, test["depth"], test["alpha"], _no_chain(len(g)))
    assert np.abs(merged - test["truth"]).mean() < 0.85 * rec
    assert ((weight >= 0.0) & (weight <= 1.0)).all() and 0.05 < weight.mean() < 0.95


def test_the_merge_uses_what_the_chain_offsets_carry() -> None:
    angles_only, with_chain = _fitted(0), _fitted(0, chain=True)
    test = _constructed(1, 3_000)
    g = with_chain.recalibrate_glove(test["glove"])
    plain, _ = angles_only.merge(g, test["depth"], test["alpha"], _no_chain(len(g)))
    chained, _ = with_chain.merge(g, test["depth"], test["alpha"], _chain_like(g, test["truth"], 1))
    err = np.abs(chained - test["truth"]).mean()
    assert err < 0.7 * np.abs(plain - test["truth"]).mean()
    with pytest.raises(ShapeError, match="chain"):
        with_chain.merge(g, test["depth"], test["alpha"], _no_chain(len(g) - 1))


def _skewed(seed: int, n: int) -> dict[str, np.ndarray]:
    """A glove whose per-angle error is skewed (exponential, median 0, mean 0.031 rad), depth
    little use: the frames' mean angle inherits the mean of the error, not its median."""
    rng = np.random.default_rng(seed)
    truth = rng.uniform(-0.2, 1.2, (n, N_ANGLES))
    glove = truth + rng.exponential(0.1, truth.shape) - 0.1 * np.log(2.0)
    depth = truth + rng.normal(0.0, 0.3, truth.shape)
    return {"truth": truth, "glove": glove, "depth": depth, "alpha": np.full(truth.shape, 0.8)}


def test_the_mean_weight_fits_the_frames_mean_angle_not_only_each_angle() -> None:
    fit, test = _skewed(0, 2_000), _skewed(1, 2_000)
    identity = np.zeros((N_ANGLES + 1, N_ANGLES))
    errors = {}
    for weight in (0.0, 1.0):
        M = fit_merge_weights(
            fit["glove"],
            fit["depth"],
            fit["truth"],
            fit["alpha"],
            _no_chain(2_000),
            mean_weight=weight,
        )
        merged, _ = LearnedMerge(identity, M).merge(
            test["glove"], test["depth"], test["alpha"], _no_chain(2_000)
        )
        e = merged - test["truth"]
        errors[weight] = (np.abs(e).mean(), np.abs(e.mean(axis=1)).mean())
    # Per angle alone the fit keeps each angle's median (0): the frame mean stays 0.031 off.
    assert errors[0.0][1] > 0.022
    assert errors[1.0][1] < 0.75 * errors[0.0][1]
    assert errors[1.0][0] < 1.05 * errors[0.0][0]
    # The recalibration's fit is the same.
    recal = {}
    for weight in (0.0, 1.0):
        A = fit_glove_recalibration(fit["glove"], fit["truth"], mean_weight=weight)
        e = LearnedMerge(A, ZERO_MERGE).recalibrate_glove(test["glove"]) - test["truth"]
        recal[weight] = np.abs(e.mean(axis=1)).mean()
    assert recal[0.0] > 0.022 and recal[1.0] < 0.75 * recal[0.0]
    with pytest.raises(ValueError, match="mean_weight"):
        fit_glove_recalibration(fit["glove"], fit["truth"], mean_weight=-1)
    with pytest.raises(ValueError, match="mean_weight"):
        fit_merge_weights(
            fit["glove"], fit["depth"], fit["truth"], fit["alpha"], _no_chain(2_000), mean_weight=-1
        )


def _hand(n: int) -> tuple[HandShape, np.ndarray]:
    shape = default_hand_shape()
    angles = np.tile(np.linspace(0.0, 0.6, N_ANGLES), (n, 1))
    return shape, forward_kinematics(angles, shape)


def test_chain_disagreement_is_the_gated_offset_against_the_base() -> None:
    _, glove_H = _hand(3)
    depth_H = glove_H.copy()
    tip = FINGER_CHAINS[2, 3]  # the middle fingertip
    depth_H[:, tip, 0] += 0.01
    depth_H[:, FINGER_CHAINS[4]] += 0.02  # the whole pinky moved: no offset against its base
    alpha = np.ones((3, N_JOINTS))
    alpha[1, tip] = 0.5
    alpha[2, FINGER_CHAINS[2, 0]] = 0.0  # the middle base without confidence
    depth_H[2, FINGER_CHAINS[2, 0]] = np.nan  # ... may be missing
    c = chain_disagreement(depth_H, glove_H, alpha).reshape(3, 5, 3, 3)
    want = np.zeros((3, 5, 3, 3))
    want[0, 2, 2, 0] = 0.1  # decimetres
    want[1, 2, 2, 0] = 0.05
    np.testing.assert_allclose(c, want, atol=1e-12)
    depth_H[0, tip] = np.nan
    with pytest.raises(ShapeError, match="finite where"):
        chain_disagreement(depth_H, glove_H, alpha)
    with pytest.raises(ShapeError, match="shape"):
        chain_disagreement(glove_H[:2], glove_H, alpha)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        chain_disagreement(glove_H, glove_H, alpha * 2.0)


def test_local_fusion_hands_the_merge_the_chain_offsets_in_the_hand_frame() -> None:
    shape, glove_H = _hand(2)
    angles = np.tile(np.linspace(0.0, 0.6, N_ANGLES), (2, 1))
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    joints_Sc = glove_H @ rot.T + np.array([0.1, 0.0, 0.4])
    tip = FINGER_CHAINS[1, 3]
    joints_Sc[1, tip] += rot @ np.array([0.0, 0.0, 0.01])  # 1 cm along H's z in frame 1
    fused = fuse_local_batch(
        angles,
        shape,
        joints_Sc=joints_Sc,
        alpha=np.ones((2, N_JOINTS)),
        finger_ambiguous=np.zeros((2, 5), dtype=bool),
        hand_ambiguous=np.zeros(2, dtype=bool),
        params=LocalFusionParams(
            merge=LearnedMerge(np.zeros((N_ANGLES + 1, N_ANGLES)), ZERO_MERGE)
        ),
    )
    c = fused.chain_disagreement.reshape(2, 5, 3, 3)
    want = np.zeros((2, 5, 3, 3))
    want[1, 1, 2, 2] = 0.1
    np.testing.assert_allclose(c, want, atol=1e-9)


def test_recalibration_keeps_non_finite_rows_and_caps_the_correction() -> None:
    A = np.zeros((N_ANGLES + 1, N_ANGLES))
    A[-1] = 2.0  # a 2 rad offset: capped
    model = LearnedMerge(A, ZERO_MERGE)
    g = np.zeros((3, N_ANGLES))
    g[1, 4] = np.nan
    out = model.recalibrate_glove(g)
    np.testing.assert_allclose(out[[0, 2]], MAX_CORRECTION_RAD)
    assert np.isnan(out[1, 4]) and (out[1, :4] == 0.0).all()
    assert model.recalibrate_glove(np.zeros(N_ANGLES)).shape == (N_ANGLES,)


def test_features_are_gated_by_confidence() -> None:
    rng = np.random.default_rng(3)
    g = rng.uniform(0, 1, (4, N_ANGLES))
    d = rng.uniform(0, 1, (4, N_ANGLES))
    a = rng.uniform(0.2, 1, (4, N_ANGLES))
    a[:, 7] = 0.0
    d[:, 7] = np.nan  # a missing depth angle is allowed where its confidence is 0
    f = merge_features(g, d, a).reshape(4, 4, N_ANGLES)
    assert (f[:, :, 7] == 0.0).all()
    assert np.isfinite(f).all()
    d[0, 3] = np.nan
    with pytest.raises(ShapeError, match="finite where their confidence"):
        merge_features(g, d, a)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        merge_features(g, g, a * 2.0)
    with pytest.raises(ShapeError, match="share a shape"):
        merge_features(g, g[:2], a)


class _Glove:
    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.layout = "layout"

    def predict(self, readings: Any) -> np.ndarray:
        return np.zeros((len(readings), N_ANGLES))


def test_recalibrated_glove_wraps_only_the_kinds_it_was_fitted_on() -> None:
    model = load_learned_merge()
    side, base = _Glove("side"), _Glove("base")
    assert RecalibratedGlove.applies(side, model)
    assert not RecalibratedGlove.applies(base, model)
    assert not RecalibratedGlove.applies(side, None)
    wrapped = RecalibratedGlove(side, model)
    assert wrapped.layout == "layout" and wrapped.kind == "side"
    np.testing.assert_allclose(
        wrapped.predict(np.zeros((2, 5))), model.recalibrate_glove(np.zeros((2, N_ANGLES)))
    )
    with pytest.raises(ValueError, match="predict"):
        RecalibratedGlove(object(), model)


def test_the_fusion_setup_recalibrates_a_side_model_only() -> None:
    records = {"trunk": {"q_G_Bt": [1.0, 0.0, 0.0, 0.0]}, "subject": {"height_m": 1.75}}
    side, _ = build_live_setup(records, None, depth_estimator=_Depth(), glove_model=_Glove("side"))
    assert isinstance(side.glove_model, RecalibratedGlove)
    base, _ = build_live_setup(records, None, depth_estimator=_Depth(), glove_model=_Glove("base"))
    assert isinstance(base.glove_model, _Glove)


class _Depth:
    def estimate_batch(self, frames: Any, intrinsics: Any) -> list[Any]:
        return []


def test_local_params_for_names_the_merges_and_reads_a_fitted_file(tmp_path: Path) -> None:
    assert isinstance(local_params_for("learned").merge, LearnedMerge)
    assert isinstance(local_params_for("error-model").merge, AngleErrorModel)
    assert local_params_for("alpha").merge == AlphaMerge()
    mine = _fitted(2)
    own = local_params_for(str(mine.save(tmp_path / "mine.json"))).merge
    assert isinstance(own, LearnedMerge)
    np.testing.assert_allclose(own.merge_weights, mine.merge_weights, atol=1e-6)
    with pytest.raises(ConfigError, match="merge must be one of"):
        local_params_for("median")


def test_round_trip_bad_files_and_the_shipped_merge(tmp_path: Path) -> None:
    model = _fitted(2)
    back = load_learned_merge(model.save(tmp_path / "m.json"))
    np.testing.assert_allclose(back.glove_weights, model.glove_weights, atol=1e-6)
    np.testing.assert_allclose(back.merge_weights, model.merge_weights, atol=1e-6)
    assert back.glove_kinds == ("side",) and back.provenance["subjects"] == ["constructed"]

    shipped = load_learned_merge()
    subjects = shipped.provenance["subjects"]
    # The no-leak rule: fitted on training subjects only.
    assert subjects and all(s.startswith("train-") for s in subjects)
    assert shipped.provenance["merge_frames"] > 4 * N_ANGLES

    record = model.to_dict()
    for bad, match in (
        ({**record, "format": "other"}, "not a learned merge"),
        ({k: v for k, v in record.items() if k != "merge_weights"}, "merge_weights"),
        ({**record, "glove_weights": [[0.0]]}, "glove_weights"),
    ):
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(bad))
        with pytest.raises(ConfigError, match=match) as exc:
            load_learned_merge(path)
        assert "\n" not in str(exc.value)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ConfigError, match="cannot read"):
        load_learned_merge(tmp_path / "broken.json")
    with pytest.raises(ShapeError, match="more"):
        fit_glove_recalibration(np.zeros((10, N_ANGLES)), np.zeros((10, N_ANGLES)))
    with pytest.raises(TypeError, match="merge must be a Merge"):
        LocalFusionParams(merge="learned")  # type: ignore[arg-type]
    # The field's name up to 0.1.0 is read for one more release, with a warning.
    shipped = load_learned_merge()
    with pytest.warns(DeprecationWarning, match="merge="):
        assert LocalFusionParams(error_model=shipped).merge is shipped


def test_the_merge_brings_the_ambiguous_finger_rule_it_was_fitted_with(tmp_path: Path) -> None:
    shape, _ = _hand(1)
    angles = np.zeros((1, N_ANGLES))
    # Depth sees every joint of the glove pose, the index bent by 0.3 rad at the PIP; the
    # index finger is flagged ambiguous, with its joints at α 0.5.
    bent = angles.copy()
    pip = [a.name for a in ANGLES].index("index_pip_flex")
    bent[0, pip] = 0.3
    joints_Sc = forward_kinematics(bent, shape) + np.array([0.0, 0.0, 0.4])
    alpha = np.ones((1, N_JOINTS))
    alpha[0, FINGER_CHAINS[1]] = 0.5
    finger_amb = np.zeros((1, 5), dtype=bool)
    finger_amb[0, 1] = True
    # A merge that takes the depth angle where it has any confidence.
    M = ZERO_MERGE.copy()
    M[np.arange(N_ANGLES), np.arange(N_ANGLES)] = 1.0 / 0.5  # first block: α wrap(d - g)
    weights = {}
    for rule in ("glove", "alpha"):
        merge = LearnedMerge(
            np.zeros((N_ANGLES + 1, N_ANGLES)),
            M,
            ("side",),
            "min",
            rule,  # type: ignore[arg-type]
        )
        assert load_learned_merge(merge.save(tmp_path / f"{rule}.json")).ambiguous_finger == rule
        fused = fuse_local_batch(
            angles,
            shape,
            joints_Sc=joints_Sc,
            alpha=alpha,
            finger_ambiguous=finger_amb,
            hand_ambiguous=np.zeros(1, dtype=bool),
            params=LocalFusionParams(merge=merge),
        )
        weights[rule] = fused.alpha_used[0, pip]
        if rule == "alpha":
            assert fused.angles[0, pip] == pytest.approx(0.3, abs=0.02)
    assert weights["glove"] == 0.0 and weights["alpha"] > 0.9
    # A file written before the rule was stored was fitted with the paper's.
    record = merge.to_dict()
    del record["ambiguous_finger"]
    (tmp_path / "old.json").write_text(json.dumps(record))
    assert load_learned_merge(tmp_path / "old.json").ambiguous_finger == "glove"
    (tmp_path / "bad.json").write_text(json.dumps({**record, "ambiguous_finger": "depth"}))
    with pytest.raises(ConfigError, match="ambiguous_finger"):
        load_learned_merge(tmp_path / "bad.json")
