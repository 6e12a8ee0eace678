"""Metrics of the depth perception (issue 3): how accurate the joints are, how honest α is.

Everything here is pure numpy on the per-frame records of a replay (:class:`PerceptionRecords`);
reading the session and running the estimator is :mod:`handctl.evaluation.replay`.

Definitions (also written into the ``perception`` section, so a reader of ``metrics.json`` need
not come here):

- **clear frames** are those whose true ``view_state`` is VISIBLE or PARTIAL: the hand is in view
  and no occluder covers most of it. PARTIAL counts as clear because its hidden joints are hidden
  by the hand itself (fists, self-occlusion), which a depth-to-pose network is expected to infer;
  every one of the 23 joints is scored, seen or not.
- ``joint_error_mm``: Euclidean error of each joint, over clear frames in which the estimator
  found a hand. ``clear_frames_missed`` is the share of clear frames without a hand found.
- ``confidence_auroc``: AUROC of α as a score for "good" joints (error < 10 mm) against "bad"
  ones (error > 20 mm); joints in between are left out. 1.0: every good joint has a higher α
  than every bad one; 0.5: α says nothing; ties count one half. It is computed over every joint
  with truth in a frame where a hand was found, whatever the view state, because that is what
  fusion weights by α; ``confidence_auroc_clear`` restricts it to clear frames.
- ``occluded_frames_ambiguous``: share of OCCLUDED or OUT_OF_VIEW frames that are marked
  hand-ambiguous or have no hand found (both mean "do not trust the camera").
- ``clear_frames_confident``: share of VISIBLE frames with a hand found and not hand-ambiguous.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from handctl.errors import ShapeError
from handctl.session.samples import ViewState

__all__ = [
    "BAD_JOINT_MM",
    "GOOD_JOINT_MM",
    "NO_TRUTH",
    "PerceptionRecords",
    "auroc",
    "confidence_separation",
    "error_summary",
    "joint_errors_mm",
    "perception_section",
]

GOOD_JOINT_MM = 10.0
"""A joint with an error below this (mm) is "good" for the confidence AUROC."""
BAD_JOINT_MM = 20.0
"""A joint with an error above this (mm) is "bad" for the confidence AUROC."""
NO_TRUTH = -1
"""``view_state`` of a frame without a matching truth sample."""

_CLEAR = (int(ViewState.VISIBLE), int(ViewState.PARTIAL))
_HIDDEN = (int(ViewState.OCCLUDED), int(ViewState.OUT_OF_VIEW))


def auroc(scores: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``scores`` separating positives from negatives.

    The Mann-Whitney rank statistic: the probability that a random positive scores higher than a
    random negative, ties counting one half (average ranks).

    Parameters
    ----------
    scores : np.ndarray, shape (N,), float
        Score of each item (higher: more likely positive); finite.
    positive : np.ndarray, shape (N,), bool
        Class of each item.

    Returns
    -------
    float
        AUROC in [0, 1]; NaN when either class is empty.

    Raises
    ------
    ShapeError
        Shapes differ, are not 1-D, or a score is not finite.
    """
    from scipy.stats import rankdata

    s = np.asarray(scores, dtype=np.float64)
    pos = np.asarray(positive)
    if s.ndim != 1 or pos.shape != s.shape:
        raise ShapeError(
            f"scores and positive must be 1-D of one length, got {s.shape}, {pos.shape}"
        )
    if pos.dtype != np.bool_:
        raise ShapeError(f"positive must be boolean, got dtype {pos.dtype}")
    if not np.isfinite(s).all():
        raise ShapeError("scores must be finite")
    n_pos = int(pos.sum())
    n_neg = int(s.size - n_pos)
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = rankdata(s)  # average ranks: a tie between classes counts one half
    u = float(ranks[pos].sum()) - n_pos * (n_pos + 1) / 2.0
    return u / (n_pos * n_neg)


def joint_errors_mm(joints_Sc: np.ndarray, truth_Sc: np.ndarray) -> np.ndarray:
    """Euclidean error of every joint, in millimetres.

    Parameters
    ----------
    joints_Sc, truth_Sc : np.ndarray, shape (..., J, 3), float, m
        Estimated and true joint positions in one frame (the camera frame).

    Returns
    -------
    np.ndarray, shape (..., J), float, mm
        NaN where either position is NaN.
    """
    a = np.asarray(joints_Sc, dtype=np.float64)
    b = np.asarray(truth_Sc, dtype=np.float64)
    if a.shape != b.shape or a.ndim < 2 or a.shape[-1] != 3:
        raise ShapeError(f"joints must have one shape (..., J, 3), got {a.shape} and {b.shape}")
    return 1000.0 * np.linalg.norm(a - b, axis=-1)


def error_summary(errors_mm: np.ndarray) -> dict[str, float | int | None]:
    """Mean, median and 90th percentile of joint errors (NaN entries ignored).

    Parameters
    ----------
    errors_mm : np.ndarray, any shape, float, mm

    Returns
    -------
    dict
        ``mean``, ``median``, ``p90`` (mm; None without any error) and ``n_joints``.
    """
    e = np.asarray(errors_mm, dtype=np.float64).ravel()
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"mean": None, "median": None, "p90": None, "n_joints": 0}
    return {
        "mean": float(e.mean()),
        "median": float(np.median(e)),
        "p90": float(np.percentile(e, 90)),
        "n_joints": int(e.size),
    }


def confidence_separation(
    alpha: np.ndarray,
    errors_mm: np.ndarray,
    *,
    good_mm: float = GOOD_JOINT_MM,
    bad_mm: float = BAD_JOINT_MM,
) -> dict[str, float | int | None]:
    """How well α ranks good joints (error < ``good_mm``) above bad ones (error > ``bad_mm``).

    Parameters
    ----------
    alpha : np.ndarray, any shape, float
        Confidence of each joint.
    errors_mm : np.ndarray, same shape as ``alpha``, float, mm
        Error of each joint; NaN entries (no truth, no estimate) are left out.

    Returns
    -------
    dict
        ``auroc`` (None when either class is empty), ``n_good``, ``n_bad``.
    """
    a = np.asarray(alpha, dtype=np.float64).ravel()
    e = np.asarray(errors_mm, dtype=np.float64).ravel()
    if a.shape != e.shape:
        raise ShapeError(f"alpha and errors must have one shape, got {a.shape} and {e.shape}")
    good = np.isfinite(e) & (e < good_mm)
    bad = np.isfinite(e) & (e > bad_mm)
    keep = good | bad
    value = auroc(a[keep], good[keep])
    return {
        "auroc": None if math.isnan(value) else value,
        "n_good": int(good.sum()),
        "n_bad": int(bad.sum()),
    }


def _share(mask: np.ndarray, of: np.ndarray) -> float | None:
    n = int(of.sum())
    return None if n == 0 else float((mask & of).sum() / n)


@dataclass(frozen=True)
class PerceptionRecords:
    """What the estimator said about each replayed frame, with the truth paired to it.

    Attributes
    ----------
    log_time_ns : np.ndarray, shape (N,), int64
        Log time of each depth frame, ns.
    found : np.ndarray, shape (N,), bool
        Whether the estimator found a hand.
    alpha : np.ndarray, shape (N, J), float
        Confidence of each joint (0 when no hand was found).
    hand_ambiguous : np.ndarray, shape (N,), bool
        The hand ambiguity rule's verdict.
    joints_Sc : np.ndarray, shape (N, J, 3), float, m
        Estimated joints in the camera frame (NaN when no hand was found).
    elapsed_s : np.ndarray, shape (N,), float, s
        Wall time of each estimate.
    truth_joints_Sc : np.ndarray, shape (N, J, 3), float, m, or None
        True joints (NaN rows for frames without a truth sample); None for a session without
        truth.
    view_state : np.ndarray, shape (N,), int, or None
        True :class:`~handctl.session.samples.ViewState` of each frame (:data:`NO_TRUTH` where
        unmatched); None for a session without truth.
    """

    log_time_ns: np.ndarray
    found: np.ndarray
    alpha: np.ndarray
    hand_ambiguous: np.ndarray
    joints_Sc: np.ndarray
    elapsed_s: np.ndarray
    truth_joints_Sc: np.ndarray | None = None
    view_state: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.log_time_ns).shape[0] if np.ndim(self.log_time_ns) == 1 else -1
        if n < 0:
            raise ShapeError("log_time_ns must be 1-D")
        checks: list[tuple[str, Any, tuple[int, ...] | None]] = [
            ("found", self.found, (n,)),
            ("hand_ambiguous", self.hand_ambiguous, (n,)),
            ("elapsed_s", self.elapsed_s, (n,)),
            ("alpha", self.alpha, None),
            ("joints_Sc", self.joints_Sc, None),
        ]
        for name, value, shape in checks:
            arr = np.asarray(value)
            if shape is not None and arr.shape != shape:
                raise ShapeError(f"{name} must have shape {shape}, got {arr.shape}")
        alpha = np.asarray(self.alpha)
        if alpha.ndim != 2 or alpha.shape[0] != n:
            raise ShapeError(f"alpha must have shape ({n}, J), got {alpha.shape}")
        j = alpha.shape[1]
        if np.asarray(self.joints_Sc).shape != (n, j, 3):
            raise ShapeError(f"joints_Sc must have shape ({n}, {j}, 3)")
        if (self.truth_joints_Sc is None) != (self.view_state is None):
            raise ValueError("truth_joints_Sc and view_state are given together or not at all")
        if self.truth_joints_Sc is not None:
            if np.asarray(self.truth_joints_Sc).shape != (n, j, 3):
                raise ShapeError(f"truth_joints_Sc must have shape ({n}, {j}, 3)")
            if np.asarray(self.view_state).shape != (n,):
                raise ShapeError(f"view_state must have shape ({n},)")

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(np.asarray(self.log_time_ns).shape[0])

    @property
    def has_truth(self) -> bool:
        """Whether truth was paired (a simulated session)."""
        return self.truth_joints_Sc is not None


def _timing(elapsed_s: np.ndarray) -> dict[str, float | None]:
    ms = 1000.0 * np.asarray(elapsed_s, dtype=np.float64)
    if ms.size == 0:
        return {
            "ms_per_frame_mean": None,
            "ms_per_frame_median": None,
            "ms_per_frame_p90": None,
            "frames_per_s": None,
        }
    mean = float(ms.mean())
    return {
        "ms_per_frame_mean": mean,
        "ms_per_frame_median": float(np.median(ms)),
        "ms_per_frame_p90": float(np.percentile(ms, 90)),
        "frames_per_s": 1000.0 / mean if mean > 0 else None,
    }


def _sensor_only(r: PerceptionRecords) -> dict[str, Any]:
    found = np.asarray(r.found, dtype=bool)
    alpha = np.asarray(r.alpha, dtype=np.float64)
    return {
        "frames": r.n_frames,
        "hand_found_share": float(found.mean()) if r.n_frames else None,
        "alpha_mean": float(alpha[found].mean()) if found.any() else None,
        # a frame without a hand is as untrustworthy as an ambiguous one
        "hand_ambiguous_share": float((np.asarray(r.hand_ambiguous, bool) | ~found).mean())
        if r.n_frames
        else None,
    }


def perception_section(
    records: PerceptionRecords,
    *,
    joint_names: tuple[str, ...] | None = None,
    good_mm: float = GOOD_JOINT_MM,
    bad_mm: float = BAD_JOINT_MM,
) -> dict[str, Any]:
    """The ``perception`` section of ``metrics.json`` (see the module docstring).

    Parameters
    ----------
    records : PerceptionRecords
        The replay's frames.
    joint_names : tuple of str, optional
        Names of the J joints, for the per-joint breakdown (default: ``handctl.body`` names when
        J = 23, indices otherwise).
    good_mm, bad_mm : float, mm
        Error thresholds of the confidence AUROC.

    Returns
    -------
    dict
        JSON-ready (floats, ints, None, str, lists, dicts). Without truth, only what needs none:
        ``frames``, ``hand_found_share``, ``alpha_mean``, ``hand_ambiguous_share``, and
        ``truth: "absent"``.
    """
    out: dict[str, Any] = _sensor_only(records)
    out["timing"] = _timing(records.elapsed_s)
    if not records.has_truth:
        out["truth"] = "absent"
        out["definitions"] = dict(_SENSOR_DEFINITIONS)
        return out
    assert records.truth_joints_Sc is not None and records.view_state is not None
    out["truth"] = "present"
    view = np.asarray(records.view_state, dtype=np.int64)
    found = np.asarray(records.found, dtype=bool)
    ambiguous = np.asarray(records.hand_ambiguous, dtype=bool)
    alpha = np.asarray(records.alpha, dtype=np.float64)
    n_joints = alpha.shape[1]
    if joint_names is None:
        if n_joints == 23:
            from handctl.body.hand import JOINT_NAMES

            joint_names = JOINT_NAMES
        else:
            joint_names = tuple(str(i) for i in range(n_joints))
    if len(joint_names) != n_joints:
        raise ShapeError(f"{len(joint_names)} joint names for {n_joints} joints")

    errors = np.full(alpha.shape, np.nan)
    if found.any():
        errors[found] = joint_errors_mm(records.joints_Sc[found], records.truth_joints_Sc[found])
    clear = np.isin(view, _CLEAR)
    visible = view == int(ViewState.VISIBLE)
    hidden = np.isin(view, _HIDDEN)
    scored = clear & found

    counts = {s.name.lower(): int((view == int(s)).sum()) for s in ViewState}
    counts["no_truth"] = int((view == NO_TRUTH).sum())
    out["frames_by_view_state"] = counts
    out["joint_error_mm"] = error_summary(errors[scored])
    out["joint_error_mm"]["n_frames"] = int(scored.sum())
    per_joint = errors[scored].mean(axis=0) if scored.any() else np.full(n_joints, np.nan)
    out["joint_error_mm"]["per_joint_mean"] = {
        name: (None if not np.isfinite(v) else float(v))
        for name, v in zip(joint_names, per_joint, strict=True)
    }
    out["clear_frames_missed"] = _share(~found, clear)

    with_truth = found & (view != NO_TRUTH)
    sep_all = confidence_separation(
        alpha[with_truth], errors[with_truth], good_mm=good_mm, bad_mm=bad_mm
    )
    sep_clear = confidence_separation(alpha[scored], errors[scored], good_mm=good_mm, bad_mm=bad_mm)
    out["confidence_auroc"] = sep_all["auroc"]
    out["confidence_auroc_clear"] = sep_clear["auroc"]
    out["confidence_joints"] = {
        "good_below_mm": good_mm,
        "bad_above_mm": bad_mm,
        "n_good": sep_all["n_good"],
        "n_bad": sep_all["n_bad"],
        "n_good_clear": sep_clear["n_good"],
        "n_bad_clear": sep_clear["n_bad"],
    }
    out["occluded_frames_ambiguous"] = _share(ambiguous | ~found, hidden)
    out["clear_frames_confident"] = _share(found & ~ambiguous, visible)

    by_state: dict[str, dict[str, float | None]] = {}
    for s in ViewState:
        of = view == int(s)
        by_state[s.name.lower()] = {
            "hand_found_share": _share(found, of),
            "hand_ambiguous_share": _share(ambiguous | ~found, of),
            "alpha_mean": float(alpha[of & found].mean()) if (of & found).any() else None,
        }
    out["by_view_state"] = by_state
    out["definitions"] = {**_SENSOR_DEFINITIONS, **_DEFINITIONS}
    return out


_SENSOR_DEFINITIONS: Mapping[str, str] = {
    "hand_found_share": "share of replayed frames in which the estimator found a hand",
    "alpha_mean": "mean alpha over the joints of frames with a hand found",
    "hand_ambiguous_share": "share of replayed frames hand-ambiguous or without a hand found",
    "timing": "wall time of the estimator alone per frame (crop, network, confidence); "
    "wall_s is the whole replay with reading and decoding",
}

_DEFINITIONS: Mapping[str, str] = {
    "clear frames": "true view_state VISIBLE or PARTIAL (in view, not covered by an occluder)",
    "joint_error_mm": "per-joint Euclidean error over clear frames with a hand found, all 23 "
    "joints (self-occluded ones included)",
    "clear_frames_missed": "share of clear frames with no hand found",
    "confidence_auroc": "AUROC of alpha: joints with error < good_below_mm against > "
    "bad_above_mm, every frame with a hand found and truth; ties count 1/2",
    "confidence_auroc_clear": "the same over clear frames only",
    "occluded_frames_ambiguous": "share of OCCLUDED or OUT_OF_VIEW frames hand-ambiguous or "
    "without a hand found",
    "clear_frames_confident": "share of VISIBLE frames with a hand found and not hand-ambiguous",
}
