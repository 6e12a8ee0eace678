"""Perception metrics on synthetic records with known answers; the metrics.json writer."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import JOINT_NAMES
from handctl.errors import HandctlError, ShapeError
from handctl.evaluation.perception import (
    NO_TRUTH,
    PerceptionRecords,
    auroc,
    confidence_separation,
    error_summary,
    joint_errors_mm,
    perception_section,
)
from handctl.evaluation.replay import select_frames
from handctl.evaluation.report import read_metrics, update_metrics
from handctl.session.samples import ViewState

J = 23


# --- AUROC ---------------------------------------------------------------------------------------


def test_auroc_perfect_reversed_and_uninformative() -> None:
    scores = np.array([0.9, 0.8, 0.7, 0.2, 0.1])
    pos = np.array([True, True, True, False, False])
    assert auroc(scores, pos) == 1.0
    assert auroc(scores, ~pos) == 0.0
    assert auroc(np.full(5, 0.3), pos) == 0.5


def test_auroc_known_pairs_and_ties() -> None:
    # positives 0.9, 0.4 against negatives 0.5, 0.1: 3 of 4 pairs ordered.
    assert auroc(np.array([0.9, 0.4, 0.5, 0.1]), np.array([True, True, False, False])) == 0.75
    # a positive tied with one negative and above the other: (0.5 + 1) / 2.
    assert auroc(np.array([0.5, 0.5, 0.2]), np.array([True, False, False])) == 0.75


def test_auroc_matches_sklearn_with_ties() -> None:
    from sklearn.metrics import roc_auc_score

    rng = np.random.default_rng(7)
    scores = np.round(rng.random(400), 1)  # many ties
    pos = rng.random(400) < scores * 0.8 + 0.1
    assert auroc(scores, pos) == pytest.approx(roc_auc_score(pos, scores), abs=1e-12)


def test_auroc_undefined_and_bad_input() -> None:
    assert math.isnan(auroc(np.array([0.1, 0.2]), np.array([True, True])))
    with pytest.raises(ShapeError):
        auroc(np.array([0.1, np.nan]), np.array([True, False]))
    with pytest.raises(ShapeError):
        auroc(np.array([0.1, 0.2]), np.array([1, 0]))
    with pytest.raises(ShapeError):
        auroc(np.array([0.1, 0.2]), np.array([True]))


# --- errors --------------------------------------------------------------------------------------


def test_joint_errors_and_summary() -> None:
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(4, J, 3))
    assert np.all(joint_errors_mm(truth, truth) == 0.0)
    pred = truth + np.array([0.003, 0.004, 0.0])
    np.testing.assert_allclose(joint_errors_mm(pred, truth), 5.0)
    errs = np.array([1.0, 2.0, 3.0, np.nan, 10.0])
    s = error_summary(errs)
    assert s["mean"] == 4.0 and s["median"] == 2.5 and s["n_joints"] == 4
    assert s["p90"] == pytest.approx(np.percentile([1, 2, 3, 10], 90))
    assert error_summary(np.array([np.nan]))["mean"] is None
    with pytest.raises(ShapeError):
        joint_errors_mm(np.zeros((J, 3)), np.zeros((J, 2)))


def test_confidence_separation_leaves_out_the_middle() -> None:
    errors = np.array([5.0, 15.0, 30.0, np.nan])
    # the 15 mm joint has the lowest alpha: counted, it would spoil the perfect ranking
    sep = confidence_separation(np.array([0.9, 0.0, 0.2, 0.0]), errors)
    assert sep == {"auroc": 1.0, "n_good": 1, "n_bad": 1}
    assert confidence_separation(np.array([0.9]), np.array([5.0]))["auroc"] is None


# --- the section ---------------------------------------------------------------------------------

V, P, OC, X = ViewState.VISIBLE, ViewState.PARTIAL, ViewState.OCCLUDED, ViewState.OUT_OF_VIEW


def _records(
    views: list[ViewState],
    found: list[bool],
    ambiguous: list[bool],
    offsets_mm: np.ndarray,
    alpha: np.ndarray,
    *,
    truth: bool = True,
) -> PerceptionRecords:
    n = len(views)
    rng = np.random.default_rng(3)
    truth_j = rng.normal(0.0, 0.05, size=(n, J, 3)) + np.array([0.0, 0.0, 0.5])
    pred = truth_j.copy()
    pred[..., 0] += offsets_mm / 1000.0
    f = np.asarray(found)
    pred[~f] = np.nan
    return PerceptionRecords(
        log_time_ns=np.arange(n, dtype=np.int64) * 33_333_333,
        found=f,
        alpha=np.where(f[:, None], alpha, 0.0),
        hand_ambiguous=np.asarray(ambiguous),
        joints_Sc=pred,
        elapsed_s=np.full(n, 0.004),
        truth_joints_Sc=truth_j if truth else None,
        view_state=np.array([int(v) for v in views]) if truth else None,
    )


def test_perfect_predictions_score_zero_error() -> None:
    views = [V, V, P, OC, X]
    rec = _records(views, [True] * 5, [False] * 5, np.zeros((5, J)), np.full((5, J), 0.9))
    sec = perception_section(rec)
    assert sec["joint_error_mm"]["mean"] == 0.0 and sec["joint_error_mm"]["median"] == 0.0
    assert sec["joint_error_mm"]["n_frames"] == 3  # VISIBLE and PARTIAL only
    assert sec["joint_error_mm"]["n_joints"] == 3 * J
    assert sec["frames_by_view_state"] == {
        "out_of_view": 1,
        "occluded": 1,
        "partial": 1,
        "visible": 2,
        "no_truth": 0,
    }
    per_joint = sec["joint_error_mm"]["per_joint_mean"]
    assert list(per_joint) == list(JOINT_NAMES) and set(per_joint.values()) == {0.0}
    # every joint good: the AUROC has no bad class
    assert sec["confidence_auroc"] is None
    assert sec["timing"]["ms_per_frame_mean"] == pytest.approx(4.0)
    assert sec["timing"]["frames_per_s"] == pytest.approx(250.0)
    json.dumps(sec, allow_nan=False)


def test_error_counts_only_clear_found_frames() -> None:
    views = [V, P, V, OC]
    offsets = np.array([[2.0] * J, [4.0] * J, [100.0] * J, [500.0] * J])
    rec = _records(views, [True, True, False, True], [False] * 4, offsets, np.full((4, J), 0.5))
    sec = perception_section(rec)
    assert sec["joint_error_mm"]["mean"] == pytest.approx(3.0)
    assert sec["joint_error_mm"]["median"] == pytest.approx(3.0)
    assert sec["clear_frames_missed"] == pytest.approx(1 / 3)


@pytest.mark.parametrize(("flip", "expected"), [(False, 1.0), (True, 0.0)])
def test_auroc_of_alpha_against_error(flip: bool, expected: float) -> None:
    rng = np.random.default_rng(5)
    n = 6
    bad = rng.random((n, J)) < 0.4
    offsets = np.where(bad, 30.0, 5.0)
    alpha = np.where(bad, 0.1, 0.9)
    if flip:
        alpha = 1.0 - alpha
    rec = _records([V] * n, [True] * n, [False] * n, offsets, alpha)
    sec = perception_section(rec)
    assert sec["confidence_auroc"] == expected
    assert sec["confidence_auroc_clear"] == expected
    assert sec["confidence_joints"]["n_bad"] == int(bad.sum())
    assert sec["confidence_joints"]["n_good"] == int((~bad).sum())


def test_constant_alpha_gives_half() -> None:
    offsets = np.tile(np.where(np.arange(J) % 2 == 0, 5.0, 40.0), (3, 1))
    rec = _records([V] * 3, [True] * 3, [False] * 3, offsets, np.full((3, J), 0.7))
    assert perception_section(rec)["confidence_auroc"] == 0.5


def test_ambiguity_shares() -> None:
    views = [OC, OC, X, X, V, V, V, V, V, P]
    found = [True, True, False, True, True, True, True, True, False, True]
    ambiguous = [True, False, False, True, False, False, False, True, False, True]
    rec = _records(views, found, ambiguous, np.zeros((10, J)), np.full((10, J), 0.8))
    sec = perception_section(rec)
    # hidden frames: O amb, O confident, X not found, X amb -> 3 of 4 "do not trust"
    assert sec["occluded_frames_ambiguous"] == 0.75
    # VISIBLE frames: 3 confident, 1 ambiguous, 1 not found -> 3 of 5
    assert sec["clear_frames_confident"] == 0.6
    assert sec["by_view_state"]["occluded"]["hand_ambiguous_share"] == 0.5
    assert sec["by_view_state"]["visible"]["hand_found_share"] == 0.8


def test_frames_without_matching_truth_are_not_scored() -> None:
    rec = _records([V, V], [True, True], [False, False], np.zeros((2, J)), np.full((2, J), 0.9))
    view = np.array([int(V), NO_TRUTH])
    rec = PerceptionRecords(**{**rec.__dict__, "view_state": view})
    sec = perception_section(rec)
    assert sec["frames_by_view_state"]["no_truth"] == 1
    assert sec["joint_error_mm"]["n_frames"] == 1


def test_without_truth_only_sensor_figures() -> None:
    rec = _records(
        [V, V, OC, OC],
        [True, True, True, False],
        [False, True, True, True],
        np.zeros((4, J)),
        np.full((4, J), 0.6),
        truth=False,
    )
    sec = perception_section(rec)
    assert sec["truth"] == "absent"
    assert sec["frames"] == 4
    assert sec["hand_found_share"] == 0.75
    assert sec["alpha_mean"] == pytest.approx(0.6)
    assert sec["hand_ambiguous_share"] == 0.75
    assert "joint_error_mm" not in sec and "confidence_auroc" not in sec


def test_records_check_shapes() -> None:
    rec = _records([V], [True], [False], np.zeros((1, J)), np.full((1, J), 0.9))
    with pytest.raises(ShapeError):
        PerceptionRecords(**{**rec.__dict__, "alpha": np.zeros((2, J))})
    with pytest.raises(ValueError):
        PerceptionRecords(**{**rec.__dict__, "view_state": None})


# --- frame selection -----------------------------------------------------------------------------


def test_select_frames() -> None:
    assert select_frames(5).tolist() == [0, 1, 2, 3, 4]
    assert select_frames(10, every=4).tolist() == [0, 4, 8]
    assert select_frames(10, frames=3).tolist() == [0, 4, 9]  # spread, ends included
    assert select_frames(3, frames=10).tolist() == [0, 1, 2]
    with pytest.raises(HandctlError):
        select_frames(10, frames=2, every=2)
    with pytest.raises(HandctlError):
        select_frames(10, every=0)


# --- metrics.json --------------------------------------------------------------------------------


def test_metrics_sections_merge(tmp_path: Path) -> None:
    update_metrics(tmp_path, {"perception": {"a": 1.0, "b": float("nan")}}, {"session": "1"})
    update_metrics(tmp_path, {"calibration": {"c": np.float32(2.5)}}, {"session": "2"})
    report = json.loads((tmp_path / "metrics.json").read_text())
    assert report["perception"] == {"a": 1.0, "b": None}
    assert report["calibration"] == {"c": 2.5}
    assert report["meta"]["sections"]["perception"] == {"session": "1"}
    assert report["meta"]["sections"]["calibration"] == {"session": "2"}
    update_metrics(tmp_path, {"perception": {"a": np.int64(3)}}, {"session": "3"})
    report = read_metrics(tmp_path)
    assert report["perception"] == {"a": 3} and report["calibration"] == {"c": 2.5}
    assert report["meta"]["session"] == "3"
    assert report["meta"]["sections"]["calibration"] == {"session": "2"}
    assert list(report)[:3] == ["meta", "perception", "calibration"]
    with pytest.raises(ValueError, match="unknown metrics sections"):
        update_metrics(tmp_path, {"perceptoin": {}}, {})
    assert not list(tmp_path.glob(".metrics.json*"))  # no temporary file left behind


def test_metrics_refuses_a_damaged_report(tmp_path: Path) -> None:
    (tmp_path / "metrics.json").write_text("[1, 2")
    with pytest.raises(HandctlError, match="cannot read"):
        update_metrics(tmp_path, {"perception": {}}, {})
