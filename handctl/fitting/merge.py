"""Fitting the learned merge (:mod:`handctl.fusion.learned_merge`) on training users' folders,
with its model selection: ``handctl fit merge``.

The recalibration is fitted on every camera frame, then the merge on the merged frames with the
recalibrated glove (:func:`fit_learned`), with the ridges that did best on users and motion left
out of the fit (:func:`select_ridges`, leave-one-motion-out over the training users), and the
merge's mean weight (the frame's mean-angle deviation, the Table 4 metric, in the merge's loss;
:func:`~handctl.fusion.learned_merge.fit_merge_weights`) that did best on users and on motion
left out of the fit, with the temporal stage's settings that did best with it on users left out
(:func:`select_settings`). :func:`fit_merge` runs them all and writes the merge with its manifest
(fitted through the depth weights, glove base and label prior the users' folders were made
through). On 47 users and two cores the fit takes about half an hour with every selection,
10 minutes with the ridges given.

The shipped merge was fitted on ``train-0480`` to ``train-0527`` (without ``train-0503``, whose
calibration failed then), with everything selected as above (ridges 0.2 and 0.03, mean weight 3,
temporal 0.03 s / 10 s / 0.5). On 24 held-out users, over the better of depth and the
recalibrated glove (joint MAE, Table 4): 0.843x and 0.824x.

Not from the paper: its local fusion is the α rule of Eq. 8, fitted on nothing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from handctl.body.hand import N_ANGLES
from handctl.errors import ConfigError, ShapeError
from handctl.fitting.inputs import (
    common_artifacts,
    fuse,
    label_motion,
    pose_regions,
    through_time,
    training_inputs,
)
from handctl.fusion.learned_merge import (
    N_MERGE_FEATURES,
    LearnedMerge,
    fit_glove_recalibration,
    fit_merge_weights,
)
from handctl.fusion.local import LocalFusionParams, angle_accuracy
from handctl.fusion.temporal import TemporalMergeParams
from handctl.provenance import require_clean_tree, write_manifest

__all__ = [
    "FIT_RULES",
    "MEAN_WEIGHT_GRID",
    "RIDGE_GRID_MERGE",
    "RIDGE_GRID_RECAL",
    "TEMPORAL_GRID",
    "fit_learned",
    "fit_merge",
    "merged_accuracy",
    "motion_folds",
    "novel_motion_score",
    "score",
    "select_ridges",
    "select_settings",
]

# Ridges tried by select_ridges, per fitted frame (the fit's ridge is this times its frames).
RIDGE_GRID_RECAL = (1e-4, 0.05, 0.2, 0.7)
RIDGE_GRID_MERGE = (1e-4, 0.003, 0.03, 0.1)
# The fit's alpha_reduction and ambiguous_finger rule (LearnedMerge). With the fine-tuned depth
# network (v4), on the six held-out users at the ridges chosen for ("min", "glove"): merged /
# recalibrated glove joint MAE 0.878x for ("min", "glove"), 0.852x for ("min", "alpha"), 0.837x
# for ("mean", "alpha"). With v5 (ridges 0.2 / 0.03): 0.870x, 0.850x, 0.864x for ("mean",
# "glove"), 0.835x for ("mean", "alpha").
FIT_RULES: tuple[Literal["min", "mean", "product"], Literal["glove", "alpha"]] = ("mean", "alpha")
# Mean weights of the merge's fit tried by select_settings (fit_merge_weights' mean_weight).
MEAN_WEIGHT_GRID = (0.0, 3.0, 10.0, 30.0)
# Temporal settings tried by select_settings: (smoothing_tau_s, bias_tau_s, bias_gain).
TEMPORAL_GRID = tuple(
    (smoothing, tau, gain)
    for smoothing in (0.0, 0.02, 0.03, 0.05)
    for tau in (3.0, 10.0, 30.0)
    for gain in (0.0, 0.3, 0.5, 0.7)
)


def fit_learned(
    inputs: list[dict[str, Any]],
    rows: list[np.ndarray],
    ridge_recal: float,
    ridge_merge: float,
    mean_weight: float = 0.0,
) -> tuple[LearnedMerge, int, int]:
    """The learned merge fitted on the given frames of each input; ridges are per fitted frame,
    ``mean_weight`` is the merge's (:func:`fit_merge_weights`; the recalibration is fitted on
    each angle's error alone: it is the glove the engine gives whenever depth has no pose).

    Returns the merge and the numbers of frames the recalibration and the merge were fitted on.
    """
    g_raw = np.concatenate([inp["glove_raw"][r] for inp, r in zip(inputs, rows, strict=True)])
    truth = np.concatenate([inp["truth"][r] for inp, r in zip(inputs, rows, strict=True)])
    A = fit_glove_recalibration(g_raw, truth, ridge=ridge_recal * len(truth))
    # The merge is fitted on what the engine gives it: the recalibrated glove, the depth angles
    # on the bases merged with it, the per-angle α and the chain offsets it passes on.
    stage = LearnedMerge(A, np.zeros((N_MERGE_FEATURES, N_ANGLES)), ("side",), *FIT_RULES)
    glove, depth, ref, alpha, chain = [], [], [], [], []
    for inp, r in zip(inputs, rows, strict=True):
        recal = {**inp, "glove": stage.recalibrate_glove(inp["glove_raw"])}
        fused = fuse(recal, LocalFusionParams(merge=stage))
        m = (fused.hand_mode == "merged") & r
        glove.append(recal["glove"][m])
        depth.append(fused.depth_angles[m])
        ref.append(inp["truth"][m])
        alpha.append(fused.depth_alpha[m])
        chain.append(fused.chain_disagreement[m])
    n_merge = int(sum(len(x) for x in glove))
    M = fit_merge_weights(
        *(np.concatenate(x) for x in (glove, depth, ref, alpha, chain)),
        ridge=ridge_merge * n_merge,
        mean_weight=mean_weight,
    )
    return LearnedMerge(A, M, ("side",), *FIT_RULES), len(truth), n_merge


def merged_accuracy(
    learned: LearnedMerge,
    inp: dict[str, Any],
    rows: np.ndarray,
    temporal: TemporalMergeParams | None = None,
) -> dict[str, dict[str, float]]:
    """Joint MAE and Table 4 mean (rad) on ``rows`` of the glove as it comes, recalibrated, and
    merged frame by frame; with ``temporal`` also ``merged_temporal``, the merge through that
    temporal stage over the whole take (scored on ``rows``). ``{metric: {series: value}}``."""
    recal = {**inp, "glove": learned.recalibrate_glove(inp["glove_raw"])}
    fused = fuse(recal, LocalFusionParams(merge=learned))
    series = {"glove_raw": inp["glove_raw"], "glove": recal["glove"], "merged": fused.angles}
    if temporal is not None:
        series["merged_temporal"] = through_time(recal, fused, temporal)
    acc = {k: angle_accuracy(v, inp["truth"], rows) for k, v in series.items()}
    return {
        "joint_mae_rad": {k: float(a["joint_mae_rad"]) for k, a in acc.items()},  # type: ignore[arg-type]
        "mean_angle_dev_rad": {k: float(a["mean_angle_dev_rad"]["mean"]) for k, a in acc.items()},  # type: ignore[index]
    }


def motion_folds(inputs: list[dict[str, Any]]) -> list[tuple[list[np.ndarray], list[int], int]]:
    """Leave-one-motion-out folds over training users: fit on one half of the users' frames of
    one motion, check on the other half's frames of every other motion (fit rows, check users,
    check motion); neither the users nor the poses of a check were fitted on."""
    motions = sorted({int(k) for inp in inputs for k in np.unique(inp["motion"]) if k >= 0})
    if len(motions) < 2 or len(inputs) < 2:
        raise ConfigError("the ridge selection needs two users and two motions at least")
    folds = []
    for half in (0, 1):
        fit_users = [i for i in range(len(inputs)) if i % 2 == half]
        check_users = [i for i in range(len(inputs)) if i % 2 != half]
        for m in motions:
            rows = [
                (inp["motion"] == m) if i in fit_users else np.zeros(len(inp["truth"]), bool)
                for i, inp in enumerate(inputs)
            ]
            folds.append((rows, check_users, m))
    return folds


def select_ridges(inputs: list[dict[str, Any]]) -> dict[str, Any]:
    """The ridges (per fitted frame) that generalise best to users *and* motions not fitted on.

    Every input needs ``motion`` (:func:`motion_sequence`). For each pair of ridges in
    :data:`RIDGE_GRID_RECAL` x :data:`RIDGE_GRID_MERGE`, the merge is fitted on each fold of
    :func:`_motion_folds` and scored on the check users' frames of the motions the fold did not
    fit by the merged joint MAE plus the recalibrated glove's, each over the glove's as it
    comes; the pair with the lowest mean wins. The glove counts because it is the engine's
    output whenever depth has no pose (out of view, occluded): where two pairs merge alike, the
    one with the better glove is the better tracker.
    Held-out motion, not just held-out users: a fit checked on poses it was fitted on rewards
    memorising them (a recalibration that helps there makes the glove worse elsewhere), and in
    ICVL-driven takes every user replays the same few sequences.
    """
    folds = motion_folds(inputs)
    table = []
    for lam_a in RIDGE_GRID_RECAL:
        for lam_m in RIDGE_GRID_MERGE:
            ratios, recal = [], []
            for rows, check_users, motion in folds:
                learned, _, _ = fit_learned(inputs, rows, lam_a, lam_m)
                for i in check_users:
                    inp = inputs[i]
                    unseen = (inp["motion"] >= 0) & (inp["motion"] != motion)
                    if unseen.sum() < 10:
                        continue
                    mae = merged_accuracy(learned, inp, unseen)["joint_mae_rad"]
                    ratios.append(mae["merged"] / mae["glove_raw"])
                    recal.append(mae["glove"] / mae["glove_raw"])
            table.append(
                {
                    "ridge_recal": lam_a,
                    "ridge_merge": lam_m,
                    "merged_over_glove_raw": float(np.mean(ratios)),
                    "recal_over_glove_raw": float(np.mean(recal)),
                }
            )
    best = min(table, key=lambda r: r["merged_over_glove_raw"] + r["recal_over_glove_raw"])
    return {"ridge_recal": best["ridge_recal"], "ridge_merge": best["ridge_merge"], "grid": table}


def score(acc: dict[str, dict[str, float]], merged: str = "merged") -> float:
    """Merged / recalibrated glove, joint MAE plus the Table 4 metric (the two figures issue 6
    asks of the merge), from :func:`_merged_accuracy`-shaped figures."""
    mae, dev = acc["joint_mae_rad"], acc["mean_angle_dev_rad"]
    return mae[merged] / mae["glove"] + dev[merged] / dev["glove"]


def novel_motion_score(
    inputs: list[dict[str, Any]], ridges: tuple[float, float], mean_weight: float
) -> float:
    """Mean :func:`score` of the merge frame by frame over the folds of :func:`_motion_folds`:
    on the check users' frames of the motions the fold did not fit."""
    scores = []
    for rows, check_users, motion in motion_folds(inputs):
        learned, _, _ = fit_learned(inputs, rows, *ridges, mean_weight=mean_weight)
        for i in check_users:
            unseen = (inputs[i]["motion"] >= 0) & (inputs[i]["motion"] != motion)
            if unseen.sum() >= 10:
                scores.append(score(merged_accuracy(learned, inputs[i], unseen)))
    return float(np.mean(scores))


def select_settings(
    inputs: list[dict[str, Any]],
    ridges: tuple[float, float],
    mean_weights: tuple[float, ...] = MEAN_WEIGHT_GRID,
    temporal_grid: tuple[tuple[float, float, float], ...] = TEMPORAL_GRID,
) -> dict[str, Any]:
    """The merge's mean weight and temporal stage that do best where the merge was not fitted.

    For each weight of ``mean_weights``, the merge (at ``ridges``) is fitted on every other
    training user and each temporal setting of ``temporal_grid`` ((smoothing_tau_s, bias_tau_s,
    bias_gain)) is tried on the takes of the rest, and the other way round, scored by the mean
    over those users of :func:`score` (merged / recalibrated glove, joint MAE plus Table 4).
    The temporal stage works on what persists within one user's take, so held-out users are its
    test. The weight is also a pose-dependent correction: each weight's best score on held-out
    users is added to its score on motion the fit did not see (:func:`_novel_motion_score`;
    needs ``motion`` in every input, :func:`motion_sequence`, when there is more than one weight
    to choose from), and the lowest sum wins. On held-out users alone the weight looks better
    than it is: they move through poses the fit has seen.

    Returns ``mean_weight``, ``temporal``, the scored ``grid`` (weight x temporal setting, held-out
    users) and ``weights`` (per weight: its best held-out-user score, its novel-motion score
    or None, and their sum).
    """
    halves = [[i for i in range(len(inputs)) if i % 2 == h] for h in (0, 1)]
    if len(halves[1]) < 2:
        raise ConfigError("the settings selection needs four training users at least")
    if len(mean_weights) > 1 and not all("motion" in inp for inp in inputs):
        raise ConfigError("choosing the mean weight needs each input's motion (motion_sequence)")
    table: list[dict[str, Any]] = []
    weights: list[dict[str, Any]] = []
    temporal_of: dict[float, TemporalMergeParams] = {}
    for weight in mean_weights:
        takes = []
        for fit_users, check_users in (halves, halves[::-1]):
            rows = [
                np.full(len(inp["truth"]), i in fit_users, dtype=bool)
                for i, inp in enumerate(inputs)
            ]
            learned, _, _ = fit_learned(inputs, rows, *ridges, mean_weight=weight)
            for i in check_users:
                inp = {**inputs[i], "glove": learned.recalibrate_glove(inputs[i]["glove_raw"])}
                fused = fuse(inp, LocalFusionParams(merge=learned))
                takes.append((inp, fused, angle_accuracy(inp["glove"], inp["truth"])))
        users = np.inf
        for smoothing, tau, gain in temporal_grid:
            prm = TemporalMergeParams(smoothing_tau_s=smoothing, bias_tau_s=tau, bias_gain=gain)
            mae, dev = [], []
            for inp, fused, glove in takes:
                merged = angle_accuracy(through_time(inp, fused, prm), inp["truth"])
                mae.append(merged["joint_mae_rad"] / glove["joint_mae_rad"])  # type: ignore[operator]
                dev.append(
                    merged["mean_angle_dev_rad"]["mean"] / glove["mean_angle_dev_rad"]["mean"]  # type: ignore[index]
                )
            row = {
                "mean_weight": weight,
                **prm.to_dict(),
                "merged_over_glove_joint_mae": float(np.mean(mae)),
                "merged_over_glove_mean_angle_dev": float(np.mean(dev)),
            }
            table.append(row)
            score = row["merged_over_glove_joint_mae"] + row["merged_over_glove_mean_angle_dev"]
            if score < users:
                users, temporal_of[weight] = score, prm
        motion = novel_motion_score(inputs, ridges, weight) if len(mean_weights) > 1 else None
        weights.append(
            {
                "mean_weight": weight,
                "held_out_users": users,
                "held_out_motion": motion,
                "score": users + (motion or 0.0),
            }
        )
    weight = min(weights, key=lambda w: w["score"])["mean_weight"]
    return {
        "mean_weight": weight,
        "temporal": temporal_of[weight],
        "grid": table,
        "weights": weights,
    }


def fit_merge(
    folders: list[Path],
    out: Path,
    *,
    command: str,
    cache: bool = True,
    ridges: tuple[float, float] | None = None,
    mean_weight: float | None = None,
    temporal: TemporalMergeParams | None = None,
    library: list[np.ndarray] | None = None,
    allow_dirty: bool = False,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Fit the learned merge on training users' folders; write it and its manifest.

    Parameters
    ----------
    folders : list of Path
        Training users' folders (:mod:`handctl.fitting.inputs`; ``handctl fit data``).
    out : Path
        The merge's ``.json`` (its manifest goes beside it).
    command : str
        The command line, for the manifest.
    cache : bool
        Read and write the folders' caches (``test.track.npz``, ``test.inputs.npz``).
    ridges : (float, float), optional
        Recalibration and merge ridges per fitted frame; skips :func:`select_ridges`.
    mean_weight : float, optional
        The merge's mean weight; skips its selection (:func:`select_settings`).
    temporal : TemporalMergeParams, optional
        The temporal stage; skips its selection.
    library : list of ndarray, optional
        The sequences the takes' fingers replay (:func:`~handctl.fitting.inputs.motion_library`
        of the ICVL folder, each (T, 21) rad), for the selections' held-out motion; default:
        :func:`~handctl.fitting.inputs.pose_regions` of the training poses.
    allow_dirty : bool
        Fit from a tree with uncommitted changes (the manifest says so).
    log : callable, optional
        One line per stage.

    Returns
    -------
    dict
        ``written``, ``subjects``, ``merge_frames``, the selections and their scores.

    Raises
    ------
    ConfigError
        A dirty tree, a user a fit may not see, folders made through different artifacts.
    """
    say = log or (lambda _m: None)
    source = require_clean_tree(allow_dirty)
    if not folders:
        raise ConfigError("no training users' folders to fit on")
    through = common_artifacts(folders)
    inputs = training_inputs(folders, cache)
    say(f"read {len(inputs)} training users")
    if ridges is None or mean_weight is None:
        # Both selections check on motion the fit did not see: the ICVL sequences the takes
        # replay when given, else regions of pose space (the motion library's takes).
        inputs = label_motion(inputs, pose_regions(inputs) if library is None else library)
    if ridges is None:
        say("selecting the ridges (leave-one-motion-out)")
        try:
            selection = select_ridges(inputs)
        except ShapeError as exc:
            raise ConfigError(
                f"too few frames to select the ridges on held-out motion ({exc}): fit on more "
                "users or full takes (not --quick), or give --ridges"
            ) from None
        ridges = (selection["ridge_recal"], selection["ridge_merge"])
    else:
        selection = {"ridge_recal": ridges[0], "ridge_merge": ridges[1], "grid": "given"}
    settings_how = {
        "mean weight": "given (--mean-weight)"
        if mean_weight is not None
        else "on held-out training users and motion (select_settings)",
        "temporal stage": "given (--temporal)"
        if temporal is not None
        else "on held-out training users (select_settings)",
    }
    if mean_weight is None or temporal is None:
        say("selecting the mean weight and the temporal stage (held-out users and motion)")
        picked = select_settings(
            inputs,
            ridges,
            MEAN_WEIGHT_GRID if mean_weight is None else (mean_weight,),
            TEMPORAL_GRID
            if temporal is None
            else ((temporal.smoothing_tau_s, temporal.bias_tau_s, temporal.bias_gain),),
        )
        mean_weight = picked["mean_weight"] if mean_weight is None else mean_weight
        temporal = picked["temporal"] if temporal is None else temporal
        settings_grid: Any = picked["grid"]
        weight_scores: Any = picked["weights"]
    else:
        settings_grid = weight_scores = "given"
    every = [np.ones(len(inp["truth"]), bool) for inp in inputs]
    stage, n_recal, n_merge = fit_learned(inputs, every, *ridges, mean_weight=mean_weight)
    subjects = [inp["subject"] for inp in inputs]
    prov = {
        "subjects": subjects,
        "takes": "handctl fit data per subject: calibration (protocol, seed 1), side-tuned "
        "glove on its depth labels, test take (protocol, seed 3); recalibration on every "
        "camera frame, merge on the merged frames",
        "fitted_by": "handctl fit merge",
        "frames": n_recal,
        "merge_frames": n_merge,
        "ridge_per_frame": {"recalibration": ridges[0], "merge": ridges[1]},
        "mean_weight": mean_weight,
        "ridge_selection": "leave-one-motion-out over training users (select_ridges)"
        if selection["grid"] != "given"
        else "given (--ridges)",
        "settings_selection": "; ".join(f"{k} {v}" for k, v in settings_how.items()),
    }
    learned = dataclasses.replace(stage, provenance=prov, temporal=temporal)
    learned.save(out)
    write_manifest(
        out,
        kind="learned_merge",
        command=command,
        config={
            **{k: v for k, v in prov.items() if k != "subjects"},
            "temporal": temporal.to_dict(),
            "alpha_reduction": FIT_RULES[0],
            "ambiguous_finger": FIT_RULES[1],
            "ridge_grid": selection["grid"],
            "mean_weight_scores": weight_scores,
        },
        users=subjects,
        through=through,
        source=source,
    )
    return {
        "written": str(out),
        "subjects": subjects,
        "merge_frames": n_merge,
        "ridge_selection": selection,
        "mean_weight": mean_weight,
        "temporal": temporal.to_dict(),
        "settings_selection": settings_grid,
        "mean_weight_selection": weight_scores,
    }
