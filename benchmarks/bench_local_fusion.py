"""Speed and accuracy of the local hand fusion (handctl.fusion.local, paper Sec. 4.3, Table 4).

Speed: ``fuse_local_batch`` over N frames against ``fuse_local`` called frame by frame (both with
the engine's default merge, :mod:`handctl.fusion.learned_merge`), in the
same process on one core (BLAS and OpenMP pools limited to one thread). The frames are the
subject's hand at random poses with noisy depth joints, random α (a quarter of the frames
ambiguous) and a noisy glove pose. Target: at most 1 ms per frame.

Accuracy (``--session``): the depth network (``estimate_depth_track``, sensor topics only) on a
recorded simulated take, a glove stand-in (truth angles shrunk by 35 % towards the take's mean
pose, plus a per-angle bias of 0.18 rad, slow noise of 0.18 rad and white noise of 0.05 rad:
about the paper's glove error), and the fusion of the two; all three scored against the take's
``/truth/hand/angles`` with :func:`handctl.fusion.local.angle_accuracy` (mean absolute error per
angle, and the Table 4 metric). Depth counts only where it found a hand; glove and merged count
on every depth frame; ``variants`` repeats the merge with the other choices of
:class:`~handctl.fusion.local.LocalFusionParams`. ``--plot`` draws the paper's Fig. 8 (mean
joint angle over time for depth, glove, merged and truth, with the mean α).

Held-out users (``--demo DIR...``): folders written by ``handctl demo --subject NAME --out DIR``
(a new user taken through the whole pipeline: calibration take, glove side-tuned on its depth
labels, separate test take). On each test take: the depth network, the user's side-tuned glove
(interpolated at the camera frames' capture times, as the fusion engine does; ``glove_raw``),
the same glove recalibrated as the engine's default learned merge does (``glove``;
:mod:`handctl.fusion.learned_merge`, the shipped one or ``--learned PATH``), the profile's hand
shape, and the merge by the learned merge (``merged_learned``, the engine's default: the
per-frame merge, then the merge's temporal stage, :mod:`handctl.fusion.temporal`;
``merged_learned_per_frame`` is the per-frame merge alone), by the
per-angle error model on the glove as it comes (``merged_error_model``;
:mod:`handctl.fusion.error_model`, the shipped one or ``--error-model PATH``) and by the paper's
α rule (``merged_alpha``), scored as ``handctl eval`` scores ``local``. Merged and glove count on
every camera frame, depth where it found a hand. ``over_best_single`` is against the better of
depth and the *recalibrated* glove (what the engine's glove source is), and
``joint_mae_over_glove_raw`` against the glove as it comes. ``oracle_pick_better`` picks per frame
and angle whichever of depth and recalibrated glove is nearer the truth (uses truth: a bound, not
a method).

Novel motion (``--demo DIR... --novel-motion TRAIN_DIR...``): every simulated user's fingers
play excerpts of the same two ICVL sequences (:func:`handctl.fitting.inputs.motion_library`),
so held-out users move through poses the fit has seen. For each sequence, the merge is refitted
(with the learned merge's ridges) on the training users' frames of the other one and scored on
the held-out users' frames of this one (:func:`handctl.fitting.inputs.motion_sequence` tells
which sequence a frame plays), beside the paper's α rule and the glove as it comes
(``novel_motion``; ``merged_temporal``: the refitted merge through the learned merge's temporal
stage).

Fitting is not done here: ``handctl fit merge`` and ``handctl fit error-model``
(:mod:`handctl.fitting`) fit the merge and the error model on training users' folders, with the
subject rules and the model selection; this benchmark imports their code to refit on folds.
The shipped merge, on 24 held-out users, over the better of depth and the recalibrated glove
(joint MAE, Table 4): 0.843x and 0.824x, where the previous merge, fitted and selected on
``train-0300`` to ``train-0347`` (the depth network's own training subjects), gave 0.829x and
0.870x. Over the glove as it comes: merged joint MAE 0.758x (previously 0.755x), Table 4 0.685x
(0.737x); the recalibrated glove 0.900x (0.910x) and 0.831x (0.846x).

Depth tracks are cached as ``DIR/test.track.npz``, the glove's angles, truth and the hand shape
at the camera frames as ``DIR/test.inputs.npz`` (``--no-cache`` recomputes both from the take).

Prints one JSON object.

Run: ``python benchmarks/bench_local_fusion.py [--frames N]
[--session TAKE.mcap --subject NAME [--plot fig8.png] [--seed S]]
[--demo DIR... [--learned PATH] [--error-model PATH] [--novel-motion TRAIN_DIR...]]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from handctl.body.hand import (
    N_ANGLES,
    N_JOINTS,
    HandShape,
    forward_kinematics,
    inverse_kinematics,
    sample_angles,
)
from handctl.fitting.inputs import (
    demo_inputs,
    fuse,
    fuse_track,
    label_motion,
    motion_library,
    through_time,
    training_inputs,
    truth_at_log_time,
)
from handctl.fitting.merge import fit_learned, merged_accuracy
from handctl.fusion.error_model import AngleErrorModel, load_error_model
from handctl.fusion.learned_merge import LearnedMerge, load_learned_merge
from handctl.fusion.local import (
    LocalFusionParams,
    angle_accuracy,
    fuse_local,
    fuse_local_batch,
)
from handctl.fusion.merges import AlphaMerge

FRAME_BUDGET_MS = 1.0
GLOVE_SHRINK = 0.35
GLOVE_BIAS_RAD = 0.18
GLOVE_SLOW_RAD = 0.18
GLOVE_WHITE_RAD = 0.05
GLOVE_CORR_FRAMES = 30.0

#: Real ICVL finger motion beside the checkout (benchmarks may read ../shared).
SHARED_ICVL = Path(__file__).resolve().parents[2] / "shared" / "data" / "icvl"


def _smooth_noise(rng: np.random.Generator, n: int, k: int, corr_frames: float) -> np.ndarray:
    """(n, k) unit-variance AR(1) noise with a correlation time of ``corr_frames`` frames."""
    lam = np.exp(-1.0 / corr_frames)
    e = rng.standard_normal((n, k)) * np.sqrt(1.0 - lam**2)
    out = np.empty((n, k))
    out[0] = rng.standard_normal(k)
    for i in range(1, n):
        out[i] = lam * out[i - 1] + e[i]
    return out


def glove_stand_in(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A glove pose with the error structure of a sensor-to-pose model, (N, 21) rad."""
    n = truth.shape[0]
    return (
        truth
        - GLOVE_SHRINK * (truth - truth.mean(axis=0))
        + GLOVE_BIAS_RAD * rng.standard_normal(N_ANGLES)
        + GLOVE_SLOW_RAD * _smooth_noise(rng, n, N_ANGLES, GLOVE_CORR_FRAMES)
        + GLOVE_WHITE_RAD * rng.standard_normal((n, N_ANGLES))
    )


def _speed_frames(n: int, shape: HandShape, seed: int) -> dict[str, np.ndarray]:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    truth = sample_angles(rng, n)
    R = Rotation.random(n, random_state=seed).as_matrix()
    p = rng.normal(0.0, 0.05, (n, 3)) + np.array([0.0, 0.05, 0.45])
    joints = forward_kinematics(truth, shape) @ np.swapaxes(R, -1, -2) + p[:, None, :]
    joints += rng.normal(0.0, 0.004, joints.shape)
    alpha = rng.uniform(0.0, 1.0, (n, N_JOINTS)) ** 0.3
    alpha[rng.uniform(size=n) < 0.25] *= 0.2
    glove = truth + rng.normal(0.0, 0.2, truth.shape)
    return {"glove": glove, "joints": joints, "alpha": alpha}


def speed(n: int, shape: HandShape, seed: int = 0, repeats: int = 5) -> dict[str, Any]:
    """Median ms per frame of the batch and the frame-by-frame paths (with the engine's default
    merge, the learned one); they must agree."""
    f = _speed_frames(n, shape, seed)
    prm = LocalFusionParams(merge=load_learned_merge())
    batch_s = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fuse_local_batch(
            f["glove"], shape, joints_Sc=f["joints"], alpha=f["alpha"], params=prm
        )
        batch_s.append(time.perf_counter() - t0)
    m = min(n, 300)
    single_s = []
    for i in range(m):
        t0 = time.perf_counter()
        one = fuse_local(
            f["glove"][i], shape, joints_Sc=f["joints"][i], alpha=f["alpha"][i], params=prm
        )
        single_s.append(time.perf_counter() - t0)
        if not np.allclose(one.angles, out.angles[i], atol=1e-12):
            raise AssertionError(f"frame {i}: batch and single-frame fusion disagree")
    batch_ms = 1e3 * float(np.median(batch_s)) / n
    single_ms = 1e3 * float(np.median(single_s))
    return {
        "frames": n,
        "batch_ms_per_frame": round(batch_ms, 4),
        "single_ms_per_frame": round(single_ms, 4),
        "batch_speedup": round(single_ms / batch_ms, 1),
        "budget_ms": FRAME_BUDGET_MS,
        "batch_within_budget": batch_ms <= FRAME_BUDGET_MS,
        "single_within_budget": single_ms <= FRAME_BUDGET_MS,
        "glove_only_share": round(float(np.mean(out.hand_mode == "glove_only")), 3),
    }


def _round(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _round(v) for k, v in d.items()}
    return round(d, 4) if isinstance(d, float) else d


def accuracy(session: Path, subject: str, seed: int, plot: Path | None) -> dict[str, Any]:
    """Depth, glove stand-in and merged accuracy on a recorded take (module docstring)."""
    from handctl.perception.track import estimate_depth_track
    from handctl.sim.subject import Subject

    shape = Subject.from_name(subject).hand
    t0 = time.perf_counter()
    track = estimate_depth_track(session)
    depth_s = time.perf_counter() - t0
    truth = truth_at_log_time(session, track.log_time_ns)
    glove = glove_stand_in(truth, np.random.default_rng(seed))
    t0 = time.perf_counter()
    out = fuse_track(glove, shape, track)
    fuse_s = time.perf_counter() - t0
    depth = np.full_like(truth, np.nan)
    depth[track.found] = inverse_kinematics(track.joints_Sc[track.found], shape)
    scores = {
        "depth": angle_accuracy(depth, truth),
        "glove": angle_accuracy(glove, truth),
        "merged": angle_accuracy(out.angles, truth),
    }
    merged_mode = out.hand_mode == "merged"
    best_mae = min(scores["depth"]["joint_mae_rad"], scores["glove"]["joint_mae_rad"])
    best_dev = min(
        scores["depth"]["mean_angle_dev_rad"]["mean"],  # type: ignore[index]
        scores["glove"]["mean_angle_dev_rad"]["mean"],  # type: ignore[index]
    )
    result = {
        "session": str(session),
        "subject": subject,
        "frames": len(track),
        "found": int(track.found.sum()),
        "merged_frames": int(merged_mode.sum()),
        "finger_sources_in_merged_frames": {
            s: int(np.sum(out.source[merged_mode] == s)) for s in ("depth", "merged", "glove")
        },
        "local": scores,
        "merged_over_best": {
            "joint_mae": scores["merged"]["joint_mae_rad"] / best_mae,  # type: ignore[operator]
            "mean_angle_dev": scores["merged"]["mean_angle_dev_rad"]["mean"] / best_dev,  # type: ignore[index]
        },
        "in_merged_frames": {
            "depth": angle_accuracy(depth, truth, merged_mode)["joint_mae_rad"],
            "glove": angle_accuracy(glove, truth, merged_mode)["joint_mae_rad"],
            "merged": angle_accuracy(out.angles, truth, merged_mode)["joint_mae_rad"],
        },
        "variants": _variants(glove, shape, track, truth),
        "depth_network_s": round(depth_s, 2),
        "fusion_ms_per_frame": round(1e3 * fuse_s / len(track), 4),
    }
    if plot is not None:
        t_s = (track.log_time_ns - track.log_time_ns[0]) * 1e-9
        result["plot"] = str(_plot_fig8(plot, t_s, truth, depth, glove, out.angles, track.alpha))
    return _round(result)


def _variants(glove: np.ndarray, shape: HandShape, track: Any, truth: np.ndarray) -> dict:
    """Merged accuracy with the choices of LocalFusionParams other than the defaults."""

    def score(prm: LocalFusionParams) -> dict[str, Any]:
        fused = fuse_track(glove, shape, track, prm)
        acc = angle_accuracy(fused.angles, truth)
        return {
            "joint_mae_rad": acc["joint_mae_rad"],
            "mean_angle_dev_mean_rad": acc["mean_angle_dev_rad"]["mean"],  # type: ignore[index]
        }

    out: dict[str, Any] = {}
    for finger in ("glove", "alpha"):
        for how in ("min", "mean", "product"):
            rule = AlphaMerge(alpha_reduction=how, ambiguous_finger=finger)  # type: ignore[arg-type]
            prm = LocalFusionParams(merge=rule)
            out[f"ambiguous_finger={finger},angle_alpha={how}"] = score(prm)
        # The shipped error model was fitted on side-tuned gloves, not on this stand-in's error
        # structure: a check that it does no harm here, not a measure of its gain.
        model = dataclasses.replace(load_error_model(), ambiguous_finger=finger)  # type: ignore[arg-type]
        prm = LocalFusionParams(merge=model)
        out[f"ambiguous_finger={finger},error_model=shipped"] = score(prm)
    return out


def _plot_fig8(
    path: Path,
    t_s: np.ndarray,
    truth: np.ndarray,
    depth: np.ndarray,
    glove: np.ndarray,
    merged: np.ndarray,
    alpha: np.ndarray,
) -> Path:
    """The paper's Fig. 8: mean joint angle of each pose over time, with the mean α below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_a) = plt.subplots(
        2, 1, figsize=(10, 5), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    for name, a, colour in (
        ("depth", depth, "tab:orange"),
        ("glove", glove, "tab:green"),
        ("merged", merged, "tab:blue"),
        ("truth", truth, "tab:purple"),
    ):
        # Depth is NaN where no hand was found: gaps in its curve.
        ax.plot(t_s, a.mean(axis=1), label=name, color=colour, lw=1.0)
    ax.set_ylabel("mean joint angle (rad)")
    ax.legend(loc="upper right", ncol=4)
    ax_a.plot(t_s, alpha.mean(axis=1), color="k", lw=0.8)
    ax_a.set_ylim(0.0, 1.0)
    ax_a.set_ylabel("mean α")
    ax_a.set_xlabel("time (s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# -- held-out users and fitting from demo folders ----------------------------------------------


def _scores(inp: dict[str, Any], merged: dict[str, np.ndarray]) -> dict[str, Any]:
    """Accuracy of every source; ratios against the better of depth and the fusion's glove."""
    from handctl.body.hand import inverse_kinematics

    track, truth = inp["track"], inp["truth"]
    depth = np.full_like(truth, np.nan)
    ok = track.found & np.isfinite(track.joints_Sc).all(axis=(1, 2))
    depth[ok] = inverse_kinematics(track.joints_Sc[ok], inp["shape"])
    single = {"depth": depth, "glove": inp["glove"]}
    acc = {
        k: angle_accuracy(v, truth)
        for k, v in {**single, "glove_raw": inp["glove_raw"], **merged}.items()
    }
    best_mae = min(acc[k]["joint_mae_rad"] for k in single)
    best_dev = min(acc[k]["mean_angle_dev_rad"]["mean"] for k in single)  # type: ignore[index]
    raw_mae = acc["glove_raw"]["joint_mae_rad"]
    out: dict[str, Any] = {}
    for k, a in acc.items():
        out[k] = {
            "joint_mae_rad": a["joint_mae_rad"],
            "mean_angle_dev_rad": a["mean_angle_dev_rad"]["mean"],  # type: ignore[index]
        }
        if k in merged:
            out[k]["over_best_single"] = {
                "joint_mae": a["joint_mae_rad"] / best_mae,  # type: ignore[operator]
                "mean_angle_dev": a["mean_angle_dev_rad"]["mean"] / best_dev,  # type: ignore[index]
            }
            out[k]["joint_mae_over_glove_raw"] = a["joint_mae_rad"] / raw_mae  # type: ignore[operator]
    return out


_VARIANTS = (
    "merged_learned",
    "merged_learned_per_frame",
    "merged_error_model",
    "merged_alpha",
    "oracle_pick_better",
)


def demo_accuracy(
    folders: list[Path], learned: LearnedMerge, model: AngleErrorModel, cache: bool
) -> dict[str, Any]:
    """The learned merge, the error-model merge and the paper's α rule on held-out users."""
    rows = []
    for folder in folders:
        inp = demo_inputs(folder, cache, learned)
        with_learned = fuse(inp, LocalFusionParams(merge=learned))
        learned_angles = through_time(inp, with_learned, learned.temporal)
        # The error model and the α rule were the merges of the glove as it comes.
        with_model = fuse(inp, LocalFusionParams(merge=model), "glove_raw")
        alpha_rule = fuse(inp, LocalFusionParams(), "glove_raw")
        merged_mode = alpha_rule.hand_mode == "merged"
        # A bound: per frame and angle whichever source is nearer the truth.
        pick = with_learned.depth_angles.copy()
        near = np.abs(pick - inp["truth"]) < np.abs(inp["glove"] - inp["truth"])
        pick = np.where(merged_mode[:, None] & near, pick, inp["glove"])
        rows.append(
            {
                "folder": str(folder),
                "subject": inp["subject"],
                "camera_frames": len(inp["track"]),
                "merged_share": float(merged_mode.mean()),
                "local": _scores(
                    inp,
                    {
                        "merged_learned": learned_angles,
                        "merged_learned_per_frame": with_learned.angles,
                        "merged_error_model": with_model.angles,
                        "merged_alpha": alpha_rule.angles,
                        "oracle_pick_better": pick,
                    },
                ),
            }
        )
    mean: dict[str, Any] = {
        k: {
            m: float(np.mean([r["local"][k]["over_best_single"][m] for r in rows]))
            for m in ("joint_mae", "mean_angle_dev")
        }
        for k in _VARIANTS
    }
    for k in ("glove", *_VARIANTS):
        raw = [
            r["local"][k]["joint_mae_rad"] / r["local"]["glove_raw"]["joint_mae_rad"] for r in rows
        ]
        mean.setdefault(k, {})["joint_mae_over_glove_raw"] = float(np.mean(raw))
    return {
        "learned_merge": dict(learned.provenance),
        "error_model": dict(model.provenance),
        "users": rows,
        "mean_over_best_single": mean,
    }


def novel_motion(
    train_folders: list[Path],
    held_out: list[Path],
    learned: LearnedMerge,
    cache: bool,
    library: list[np.ndarray] | None = None,
) -> dict[str, Any]:
    """The held-out users' figures on motion the merge was not fitted on.

    For each ICVL sequence: the learned merge refitted (with ``learned``'s ridges and mean
    weight) on the training users' frames of the *other* sequences, then scored on the held-out
    users' frames of this one, with the paper's α rule and the glove as it comes beside it, and
    (when ``learned`` has one) the refitted merge through ``learned``'s temporal stage
    (``merged_temporal``). Joint MAE and the Table 4 mean, rad, and each over the glove as it
    comes (``over_glove_raw``, ``mean_angle_dev_over_glove_raw``); means over users and
    sequences. ``library`` replaces :func:`motion_library` (tests).
    """
    library = motion_library(SHARED_ICVL) if library is None else library
    inputs = label_motion(training_inputs(train_folders, cache), library)
    prov = learned.provenance
    # Files fitted before the selection used a ridge of 1 over all their frames.
    ridge = prov.get("ridge_per_frame") or {
        "recalibration": 1.0 / float(prov.get("frames", 1)),
        "merge": 1.0 / float(prov.get("merge_frames", 1)),
    }
    # Files fitted before the mean-angle term had none.
    mean_weight = float(prov.get("mean_weight", 0.0))
    tests = label_motion([demo_inputs(folder, cache) for folder in held_out], library)
    # The α rule is fitted on nothing: one fusion per held-out user serves every sequence.
    alpha_rule = [fuse(inp, LocalFusionParams(), "glove_raw").angles for inp in tests]
    per = []
    for m in range(len(library)):
        rows = [(inp["motion"] >= 0) & (inp["motion"] != m) for inp in inputs]
        refit, _, _ = fit_learned(inputs, rows, ridge["recalibration"], ridge["merge"], mean_weight)
        for inp, alpha in zip(tests, alpha_rule, strict=True):
            unseen = inp["motion"] == m
            if unseen.sum() < 10:
                continue
            acc = merged_accuracy(refit, inp, unseen, learned.temporal)
            alpha_acc = angle_accuracy(alpha, inp["truth"], unseen)
            acc["joint_mae_rad"]["merged_alpha"] = float(alpha_acc["joint_mae_rad"])  # type: ignore[arg-type]
            acc["mean_angle_dev_rad"]["merged_alpha"] = float(
                alpha_acc["mean_angle_dev_rad"]["mean"]  # type: ignore[index]
            )
            per.append(acc)
    out: dict[str, Any] = {"ridge_per_frame": ridge, "mean_weight": mean_weight}
    for metric, ratio in (
        ("joint_mae_rad", "over_glove_raw"),
        ("mean_angle_dev_rad", "mean_angle_dev_over_glove_raw"),
    ):
        values = [p[metric] for p in per]
        out[metric] = {k: float(np.mean([v[k] for v in values])) for k in values[0]}
        out[ratio] = {
            k: float(np.mean([v[k] / v["glove_raw"] for v in values]))
            for k in values[0]
            if k != "glove_raw"
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=2000, help="frames for the speed run")
    ap.add_argument("--session", type=Path, help="recorded simulated take for the accuracy run")
    ap.add_argument("--subject", default="eval-0001", help="subject of --session")
    ap.add_argument("--seed", type=int, default=0, help="seed of the glove stand-in")
    ap.add_argument("--plot", type=Path, help="write the Fig. 8 plot here (with --session)")
    ap.add_argument("--demo", type=Path, nargs="+", help="held-out users' handctl demo folders")
    ap.add_argument("--error-model", type=Path, help="error model for --demo; default: shipped")
    ap.add_argument("--learned", type=Path, help="learned merge for --demo; default: shipped")
    ap.add_argument(
        "--novel-motion",
        type=Path,
        nargs="+",
        help="training users' demo folders: with --demo, also score the merge on motion it was "
        "not fitted on",
    )
    ap.add_argument("--no-cache", action="store_true", help="recompute the depth tracks")
    args = ap.parse_args()
    if args.demo:
        learned = load_learned_merge(args.learned)
        model = load_error_model(args.error_model)
        report = demo_accuracy(args.demo, learned, model, not args.no_cache)
        if args.novel_motion:
            report["novel_motion"] = novel_motion(
                args.novel_motion, args.demo, learned, not args.no_cache
            )
        print(json.dumps(_round(report), indent=2))
        return

    from threadpoolctl import threadpool_limits

    from handctl.sim.subject import Subject

    with threadpool_limits(limits=1):
        report: dict[str, Any] = {"speed": speed(args.frames, Subject.from_name(args.subject).hand)}
        if args.session is not None:
            report["accuracy"] = accuracy(args.session, args.subject, args.seed, args.plot)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
