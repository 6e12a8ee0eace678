"""Per-angle error models and the minimum-variance merge (handctl.fusion.error_model).

The local-fusion limits are checked here for the learned merge as well."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from handctl.body.hand import (
    N_ANGLES,
    N_JOINTS,
    forward_kinematics,
    hand_shape_from_anthropometry,
    inverse_kinematics,
    sample_angles,
)
from handctl.errors import ConfigError
from handctl.fusion.error_model import (
    DEFAULT_ALPHA_EDGES,
    AngleErrorModel,
    fit_error_model,
    load_error_model,
    min_variance_weight,
)
from handctl.fusion.learned_merge import load_learned_merge
from handctl.fusion.local import LocalFusionParams, fuse_local

NO_FINGER = np.zeros(5, dtype=bool)


def _correlated_errors(
    rng: np.random.Generator, n: int, sg: np.ndarray, sd: np.ndarray, rho: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(n, 21) glove and depth errors with per-column std sg, sd and correlation rho."""
    z1 = rng.standard_normal((n, N_ANGLES))
    z2 = rng.standard_normal((n, N_ANGLES))
    eg = sg * z1
    ed = sd * (rho * z1 + np.sqrt(1.0 - rho**2) * z2)
    return eg, ed


def _constructed(seed: int, n: int) -> dict[str, np.ndarray]:
    """Frames whose depth error shrinks with α and is correlated with the glove's."""
    rng = np.random.default_rng(seed)
    truth = rng.uniform(-0.2, 1.2, (n, N_ANGLES))
    alpha = np.where(rng.uniform(size=(n, N_ANGLES)) < 0.4, 0.1, rng.uniform(0.6, 1.0, (n, 1)))
    sg = np.linspace(0.05, 0.2, N_ANGLES)
    # Depth: poor at low α, some angles better than the glove at high α, others far worse.
    sd = np.where(alpha < 0.3, 0.6, np.linspace(0.03, 0.5, N_ANGLES) * (1.6 - alpha))
    rho = np.linspace(0.0, 0.7, N_ANGLES)
    eg, ed = _correlated_errors(rng, n, sg, sd, rho)
    # The per-frame minimum variance that knowing sg, sd and rho exactly would reach.
    vg, vd, c = sg**2, sd**2, rho * sg * sd
    w = min_variance_weight(vg, vd, c)
    best = (1 - w) ** 2 * vg + w**2 * vd + 2 * w * (1 - w) * c
    return {
        "truth": truth,
        "glove": truth + eg,
        "depth": truth + ed,
        "alpha": alpha,
        "best_var": best,
    }


# --------------------------------------------------------------------------- weights


def test_min_variance_weight_known_cases() -> None:
    # Independent, equal variances: the mean.
    assert min_variance_weight(1.0, 1.0, 0.0) == pytest.approx(0.5)
    # Inverse-variance weighting when independent: w = vg / (vg + vd).
    assert min_variance_weight(0.04, 0.12, 0.0) == pytest.approx(0.25)
    # Depth error equal to the glove's plus independent noise (c = vg): nothing to gain.
    assert min_variance_weight(0.04, 0.09, 0.04) == pytest.approx(0.0)
    # Strongly correlated, depth much worse: the unclipped weight is negative, clipped to 0.
    assert min_variance_weight(0.04, 0.36, 0.1) == 0.0
    # A perfect depth estimate takes all the weight.
    assert min_variance_weight(0.04, 0.0, 0.0) == pytest.approx(1.0)
    # Identical estimates: any weight; 0.5.
    assert min_variance_weight(0.04, 0.04, 0.04) == pytest.approx(0.5)


def test_min_variance_weight_minimises_the_variance() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        sg, sd = rng.uniform(0.02, 0.5, 2)
        rho = rng.uniform(-0.9, 0.9)
        vg, vd, c = sg**2, sd**2, rho * sg * sd
        w = float(min_variance_weight(vg, vd, c))
        grid = np.linspace(0.0, 1.0, 1001)
        var = (1 - grid) ** 2 * vg + grid**2 * vd + 2 * grid * (1 - grid) * c
        assert (1 - w) ** 2 * vg + w**2 * vd + 2 * w * (1 - w) * c <= var.min() + 1e-12


# --------------------------------------------------------------------------- fitted merge


def test_fitted_merge_is_never_worse_than_the_better_source() -> None:
    train, test = _constructed(1, 40_000), _constructed(2, 20_000)
    model = fit_error_model(train["glove"], train["depth"], train["truth"], train["alpha"])
    merged, w = model.merge(test["glove"], test["depth"], test["alpha"])
    assert np.all((w >= 0.0) & (w <= 1.0))

    def mse(x: np.ndarray) -> np.ndarray:
        return np.mean((x - test["truth"]) ** 2, axis=0)

    m, g, d = mse(merged), mse(test["glove"]), mse(test["depth"])
    # Per angle: never worse than the better source (sampling slack 2 %).
    assert np.all(m <= 1.02 * np.minimum(g, d))
    # Close to what exact knowledge of the variances would give (the bins are coarse in α).
    assert np.all(m <= 1.05 * test["best_var"].mean(axis=0))
    # And clearly better than the glove where depth carries information: the first angles have
    # precise, weakly correlated depth at high α.
    assert m[:5].mean() < 0.85 * g[:5].mean()
    # At low α depth is useless (std 0.6 rad): its weight there is small.
    low = test["alpha"] < 0.3
    assert w[low].mean() < 0.1


def test_fitted_weight_follows_the_known_variances() -> None:
    # One α bin's worth of frames with known statistics: the fitted weight is the theory's.
    rng = np.random.default_rng(3)
    n = 50_000
    truth = np.zeros((n, N_ANGLES))
    sg, sd, rho = np.full(N_ANGLES, 0.1), np.full(N_ANGLES, 0.2), np.full(N_ANGLES, 0.25)
    eg, ed = _correlated_errors(rng, n, sg, sd, rho)
    alpha = np.full((n, N_ANGLES), 0.97)
    model = fit_error_model(truth + eg, truth + ed, truth, alpha)
    expect = min_variance_weight(0.01, 0.04, 0.25 * 0.1 * 0.2)
    b = np.searchsorted(DEFAULT_ALPHA_EDGES, 0.97, side="right") - 1
    np.testing.assert_allclose(model.weight[:, b], expect, atol=0.01)
    np.testing.assert_allclose(model.glove_var[:, b], 0.01, rtol=0.03)
    np.testing.assert_allclose(model.depth_var[:, b], 0.04, rtol=0.03)


def test_absolute_objective_resists_depth_outliers() -> None:
    rng = np.random.default_rng(4)
    n = 12_000
    truth = rng.uniform(0.0, 1.0, (n, N_ANGLES))
    glove = truth + rng.normal(0.0, 0.1, truth.shape)
    # Depth: precise, but one frame in ten is a gross error.
    depth = truth + rng.normal(0.0, 0.03, truth.shape)
    depth += np.where(rng.uniform(size=truth.shape) < 0.1, rng.normal(0.0, 1.5, truth.shape), 0)
    alpha = np.full(truth.shape, 0.92)
    var_m = fit_error_model(glove, depth, truth, alpha)
    abs_m = fit_error_model(glove, depth, truth, alpha, objective="absolute")
    test = slice(0, 4_000)

    def mae(model: AngleErrorModel) -> float:
        m, _ = model.merge(glove[test], depth[test], alpha[test])
        return float(np.mean(np.abs(m - truth[test])))

    assert mae(abs_m) <= mae(var_m)
    assert mae(abs_m) < np.mean(np.abs(glove[test] - truth[test]))


def test_depth_weight_is_zero_at_alpha_zero_and_interpolates() -> None:
    data = _constructed(5, 20_000)
    model = fit_error_model(data["glove"], data["depth"], data["truth"], data["alpha"])
    np.testing.assert_array_equal(model.depth_weight(np.zeros(N_ANGLES)), 0.0)
    a = np.linspace(0.0, 1.0, 201)[:, None].repeat(N_ANGLES, axis=1)
    w = model.depth_weight(a)
    # Piecewise linear between bin centres: no jump larger than the biggest table step.
    step = np.max(np.abs(np.diff(np.concatenate([np.zeros((N_ANGLES, 1)), model.weight], 1))))
    assert np.max(np.abs(np.diff(w, axis=0))) <= step + 1e-12
    # At a bin centre the table value itself.
    edges = np.asarray(DEFAULT_ALPHA_EDGES)
    centre = 0.5 * (edges[-2] + edges[-1])
    np.testing.assert_allclose(model.depth_weight(np.full(N_ANGLES, centre)), model.weight[:, -1])


def test_use_bias_removes_a_constant_relative_bias_and_keeps_the_glove_limit() -> None:
    rng = np.random.default_rng(6)
    n = 20_000
    truth = rng.uniform(0.0, 1.0, (n, N_ANGLES))
    glove = truth + rng.normal(0.0, 0.1, truth.shape)
    depth = truth + 0.2 + rng.normal(0.0, 0.1, truth.shape)
    alpha = np.full(truth.shape, 0.92)
    plain = fit_error_model(glove, depth, truth, alpha)
    biased = fit_error_model(glove, depth, truth, alpha, use_bias=True)
    m_plain, _ = plain.merge(glove, depth, alpha)
    m_bias, _ = biased.merge(glove, depth, alpha)
    assert abs(np.mean(m_bias - truth)) < 0.01 < abs(np.mean(m_plain - truth))
    zero, w0 = biased.merge(glove[:5], depth[:5], np.zeros((5, N_ANGLES)))
    np.testing.assert_array_equal(w0, 0.0)
    np.testing.assert_array_equal(zero, glove[:5])


# --------------------------------------------------------------------------- in the local fusion


def _trusting_model(weight: float) -> AngleErrorModel:
    b = len(DEFAULT_ALPHA_EDGES) - 1
    z = np.zeros((N_ANGLES, b))
    return AngleErrorModel(
        alpha_edges=np.asarray(DEFAULT_ALPHA_EDGES),
        alpha_reduction="min",
        glove_var=z + 0.01,
        depth_var=z + 0.01,
        cov=z,
        glove_bias=z,
        depth_bias=z,
        counts=z + 1000,
        weight=z + weight,
    )


def _frame(seed: int) -> tuple[object, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    shape = hand_shape_from_anthropometry(0.185, rng)
    truth = 0.15 + 0.6 * sample_angles(rng).clip(-0.2, 1.0)
    R = Rotation.random(random_state=seed).as_matrix()
    depth = forward_kinematics(truth, shape) @ R.T + np.array([0.0, 0.05, 0.45])
    depth = depth + rng.normal(0.0, 0.003, depth.shape)
    glove = truth + 0.25
    return shape, truth, depth, glove


@pytest.mark.parametrize("which", ["error_model", "learned_merge"])
def test_model_fusion_keeps_the_alpha_zero_and_ambiguity_limits(which: str) -> None:
    shape, _, depth, glove = _frame(7)
    # The shipped learned merge gives an ambiguous finger its own α (the rule it was fitted
    # with; test_learned_merge checks it); with the paper's rule it keeps the paper's limits.
    model = (
        _trusting_model(0.8)
        if which == "error_model"
        else dataclasses.replace(load_learned_merge(), ambiguous_finger="glove")
    )
    params = LocalFusionParams(merge=model)
    zero = fuse_local(
        glove,
        shape,
        joints_Sc=depth,
        alpha=np.zeros(N_JOINTS),
        finger_ambiguous=NO_FINGER,
        hand_ambiguous=False,
        params=params,
    )
    assert zero.hand_mode == "merged"
    np.testing.assert_array_equal(zero.angles, glove)
    np.testing.assert_array_equal(zero.alpha_used, 0.0)
    # An ambiguous finger is the glove's, whatever the table says.
    amb = NO_FINGER.copy()
    amb[2] = True
    out = fuse_local(
        glove,
        shape,
        joints_Sc=depth,
        alpha=np.ones(N_JOINTS),
        finger_ambiguous=amb,
        hand_ambiguous=False,
        params=params,
    )
    assert out.source[2] == "glove"
    assert out.source[1] == "merged"
    middle = list(range(9, 13))  # the middle finger's angles
    np.testing.assert_array_equal(out.angles[middle], glove[middle])
    assert not np.array_equal(out.angles[:9], glove[:9])
    # An ambiguous hand takes the glove pose whole.
    whole = fuse_local(
        glove, shape, joints_Sc=depth, alpha=np.ones(N_JOINTS), hand_ambiguous=True, params=params
    )
    assert whole.hand_mode == "glove_only"
    np.testing.assert_array_equal(whole.angles, glove)


def test_error_model_fusion_uses_the_table_weight_at_full_confidence() -> None:
    shape, _, depth, glove = _frame(8)
    kw = {
        "joints_Sc": depth,
        "alpha": np.ones(N_JOINTS),
        "finger_ambiguous": NO_FINGER,
        "hand_ambiguous": False,
    }
    paper = fuse_local(glove, shape, **kw)
    # A table that trusts depth fully reproduces the paper's α = 1 limit (the depth angles).
    full = fuse_local(glove, shape, params=LocalFusionParams(merge=_trusting_model(1.0)), **kw)
    np.testing.assert_allclose(full.angles, paper.angles, atol=1e-12)
    np.testing.assert_allclose(full.angles, inverse_kinematics(depth, shape), atol=1e-6)
    # A table weight of 0.3: the merged angle sits 30 % of the way from glove to depth.
    part = fuse_local(glove, shape, params=LocalFusionParams(merge=_trusting_model(0.3)), **kw)
    np.testing.assert_allclose(part.alpha_used, 0.3)
    np.testing.assert_allclose(part.angles, glove + 0.3 * (paper.angles - glove), atol=1e-9)


# --------------------------------------------------------------------------- storage


def test_round_trip_and_shipped_model(tmp_path: Path) -> None:
    data = _constructed(9, 5_000)
    model = fit_error_model(
        data["glove"], data["depth"], data["truth"], data["alpha"], provenance={"subjects": ["x"]}
    )
    back = load_error_model(model.save(tmp_path / "m.json"))
    for name in ("alpha_edges", "weight", "glove_var", "depth_var", "cov", "counts"):
        np.testing.assert_allclose(getattr(back, name), getattr(model, name), atol=1e-6)
    assert back.alpha_reduction == model.alpha_reduction
    assert back.provenance["subjects"] == ["x"]

    shipped = load_error_model()
    assert shipped.weight.shape == (N_ANGLES, shipped.n_bins)
    subjects = shipped.provenance["subjects"]
    # The no-leak rule: the shipped statistics come from training subjects only.
    assert subjects and all(s.startswith("train-") for s in subjects)
    # Fitted on real fusion output: depth is not trusted blindly anywhere.
    assert shipped.weight.max() < 1.0


def test_bad_input_raises_shape_or_config_error(tmp_path: Path) -> None:
    data = _constructed(10, 2_000)
    model = fit_error_model(data["glove"], data["depth"], data["truth"], data["alpha"])
    g = data["glove"][:3]
    cases = [
        lambda: model.depth_weight(np.ones(20)),
        lambda: model.depth_weight(np.full(N_ANGLES, 1.5)),
        lambda: model.merge(g, g[:2], data["alpha"][:3]),
        lambda: model.merge(g, g, data["alpha"][:2]),
        lambda: model.merge(np.full_like(g, np.nan), g, data["alpha"][:3]),
        lambda: fit_error_model(g, g[:2], g, data["alpha"][:3]),
        lambda: fit_error_model(g, g, g, data["alpha"][:3] * 3.0),
        lambda: fit_error_model(g, np.full_like(g, np.nan), g, data["alpha"][:3]),
        lambda: fit_error_model(g, g, g, data["alpha"][:3], objective="median"),  # type: ignore[arg-type]
        lambda: AngleErrorModel(
            **{**_fields(model), "alpha_edges": np.array([0.0, 0.5, 0.4, 1.0])}
        ),
        lambda: AngleErrorModel(**{**_fields(model), "weight": model.weight * 2.0}),
        lambda: AngleErrorModel(**{**_fields(model), "cov": model.cov[:5]}),
        lambda: AngleErrorModel(**{**_fields(model), "alpha_reduction": "max"}),
        lambda: dataclasses.replace(model, ambiguous_finger="depth"),  # type: ignore[arg-type]
    ]
    for case in cases:
        with pytest.raises(ValueError):
            case()
    with pytest.raises(TypeError, match="must be a Merge"):
        LocalFusionParams(merge="table")  # type: ignore[arg-type]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something else"}))
    for path in (bad, tmp_path / "missing.json"):
        with pytest.raises(ConfigError):
            load_error_model(path)
    broken = model.to_dict()
    del broken["weight"]
    with pytest.raises(ConfigError):
        AngleErrorModel.from_dict(broken)


def _fields(model: AngleErrorModel) -> dict[str, object]:
    return {
        k: getattr(model, k)
        for k in (
            "alpha_edges",
            "alpha_reduction",
            "glove_var",
            "depth_var",
            "cov",
            "glove_bias",
            "depth_bias",
            "counts",
            "weight",
        )
    }
