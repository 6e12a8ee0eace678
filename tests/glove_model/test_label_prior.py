"""The label prior: posterior means that behave as a Gaussian's must (limits, a coupled pair,
untouched non-labels), a fit that recovers what generated its data, files that round-trip or
fail in one line, and a shipped prior fitted on training subjects only."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import ANGLE_INDEX, N_ANGLES
from handctl.errors import ConfigError, ShapeError
from handctl.glove_model.label_prior import (
    LabelPrior,
    fit_label_prior,
    load_label_prior,
)

PIP, DIP = ANGLE_INDEX["index_pip_flex"], ANGLE_INDEX["index_dip_flex"]


def _prior(noise: float, *, coupled: bool = False, bias: float = 0.0) -> LabelPrior:
    cov = np.eye(N_ANGLES) * 0.25
    if coupled:  # the DIP follows the PIP almost exactly
        cov[PIP, DIP] = cov[DIP, PIP] = 0.2499
    return LabelPrior(
        mean=np.full(N_ANGLES, 0.3),
        cov=cov,
        bias=np.full(N_ANGLES, bias),
        noise=np.eye(N_ANGLES) * noise,
    )


def test_exact_labels_stay_and_useless_ones_give_the_prior_mean() -> None:
    rng = np.random.default_rng(0)
    z = rng.uniform(-0.2, 1.2, size=(50, N_ANGLES))
    valid = rng.random((50, N_ANGLES)) > 0.3
    exact = _prior(1e-9).posterior(z, valid)
    np.testing.assert_allclose(exact[valid], z[valid], atol=1e-6)
    np.testing.assert_array_equal(exact[~valid], z[~valid])  # non-labels are left alone
    useless = _prior(1e6).posterior(z, valid)
    np.testing.assert_allclose(useless[valid], 0.3, atol=1e-5)
    # A known bias is taken off an exact label.
    np.testing.assert_allclose(
        _prior(1e-9, bias=0.1).posterior(z, valid)[valid], z[valid] - 0.1, atol=1e-6
    )


def test_a_poor_dip_label_follows_a_good_pip_label() -> None:
    prior = _prior(1e-4, coupled=True)
    noise = np.eye(N_ANGLES) * 1e-4
    noise[DIP, DIP] = 1.0  # the DIP label is poor
    prior = LabelPrior(prior.mean, prior.cov, prior.bias, noise)
    z = np.full((1, N_ANGLES), 0.3)
    z[0, PIP], z[0, DIP] = 1.1, -0.4
    post = prior.posterior(z, np.ones_like(z, dtype=bool))
    assert abs(post[0, PIP] - 1.1) < 0.01
    assert abs(post[0, DIP] - 1.1) < 0.05  # from -0.4: what the PIP implies


def test_bad_input() -> None:
    prior = _prior(0.01)
    with pytest.raises(ShapeError, match="shape"):
        prior.posterior(np.zeros((3, 20)), np.ones((3, 20), bool))
    z = np.zeros((2, N_ANGLES))
    z[1, 4] = np.nan
    with pytest.raises(ShapeError, match="finite"):
        prior.posterior(z, np.ones_like(z, dtype=bool))
    # NaN where there is no label is fine.
    valid = np.ones_like(z, dtype=bool)
    valid[1, 4] = False
    assert np.isnan(prior.posterior(z, valid)[1, 4])
    with pytest.raises(ValueError, match="positive definite"):
        LabelPrior(prior.mean, -prior.cov, prior.bias, prior.noise)
    with pytest.raises(ShapeError, match="21 finite"):
        LabelPrior(prior.mean[:5], prior.cov, prior.bias, prior.noise)


def test_fit_recovers_the_generating_statistics() -> None:
    rng = np.random.default_rng(3)
    L = rng.normal(size=(N_ANGLES, N_ANGLES)) * 0.1
    cov = L @ L.T + np.eye(N_ANGLES) * 0.01
    mean = rng.uniform(0.0, 0.8, N_ANGLES)
    truth = rng.multivariate_normal(mean, cov, size=20000)
    bias = rng.uniform(-0.05, 0.05, N_ANGLES)
    err = bias + rng.normal(size=(20000, N_ANGLES)) * np.linspace(0.02, 0.3, N_ANGLES)
    err[rng.random(err.shape) < 0.3] = np.nan  # angles that were not labels
    prior = fit_label_prior([truth[:8000], truth[8000:]], [err], {"subjects": ["train-9"]})
    np.testing.assert_allclose(prior.mean, mean, atol=0.01)
    np.testing.assert_allclose(prior.cov, cov, atol=0.01)
    np.testing.assert_allclose(prior.bias, bias, atol=0.01)
    np.testing.assert_allclose(np.sqrt(np.diag(prior.noise)), np.linspace(0.02, 0.3, 21), rtol=0.05)
    assert prior.provenance["subjects"] == ["train-9"] and prior.provenance["true_frames"] == 20000
    with pytest.raises(ShapeError, match="labels of each angle"):
        fit_label_prior([truth], [err[:10]])


def test_files_round_trip_and_bad_files_fail_in_one_line(tmp_path: Path) -> None:
    prior = _prior(0.02, coupled=True, bias=0.01)
    back = load_label_prior(prior.save(tmp_path / "p.json"))
    for name in ("mean", "cov", "bias", "noise"):
        np.testing.assert_array_equal(getattr(back, name), getattr(prior, name))
    data = prior.to_dict()
    cases = {
        "other.json": {**data, "format": "something else"},
        "angles.json": {**data, "angles": data["angles"][::-1]},
        "missing.json": {k: v for k, v in data.items() if k != "noise"},
        "shape.json": {**data, "cov": [[1.0]]},
    }
    for name, content in cases.items():
        (tmp_path / name).write_text(json.dumps(content))
    (tmp_path / "garbage.json").write_bytes(b"\xff\x00not json")
    for name in [*cases, "garbage.json", "absent.json"]:
        with pytest.raises(ConfigError) as info:
            load_label_prior(tmp_path / name)
        assert name in str(info.value) and "\n" not in str(info.value)


def test_the_shipped_prior_is_fitted_on_training_subjects_only() -> None:
    prior = load_label_prior()
    subjects = [entry["subject"] for entry in prior.provenance["fitted_on"]]
    assert len(subjects) >= 6 and all(s.startswith("train-") for s in subjects)
    # The depth labels' distal flexions and thumb rotation are the poor ones it corrects.
    sd = np.sqrt(np.diag(prior.noise))
    assert sd[DIP] > 2 * sd[ANGLE_INDEX["index_mcp_flex"]]
