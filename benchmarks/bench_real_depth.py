"""The depth estimator on real depth (issue 23): the NYU test frame 1 and a crop with no hand.

Reads ``../shared/data/nyu`` (NYU Hand Pose Dataset test frame 1, Kinect v1, 14 labelled
joints); exits with a message when it is absent. Prints one JSON object per case:

- ``nyu_frame_1``: the estimator as at inference (the crop from the depth alone) scored on the
  14 labels (:mod:`handctl.perception.joint_maps`): mean / median / per-joint 3-D error (mm),
  whether the finger order is right (each predicted fingertip and PIP nearest its own finger's
  label), the label-free shares of :mod:`handctl.evaluation.depth_dataset` (joints on the
  observed surface, confident joints off it, joints confident), the hand ambiguity, and the
  network + confidence time per frame on one core (median of ``--repeats``);
- ``nyu_frame_1_palm_crop``: the same with the crop centred on the labelled palm (a caller's
  hint), which separates the crop's share of the error from the network's;
- ``nyu_frame_1_jittered``: the estimate from 27 crops centred up to 15 mm off the located
  centre (a 3 x 3 x 3 grid, steps of 15 mm): the mean, spread and worst of the mean error and
  the share of crops with the finger order right. One real frame is one sample: a network whose
  answer turns over when its window moves by a finger's width is not yet right on it;
- ``nyu_frame_1_distances``: the frame as if the hand were nearer or farther along the optical
  axis (by :data:`DISTANCE_SHIFTS_M`: the image scaled about the principal point by the ratio of
  the hand's depths, nearest-neighbour, every depth shifted; the labels' depth shifted with it;
  an approximation that treats the hand as thin against its distance): the mean error, the
  label-free shares and whether a hand was found at each distance, the crop from the depth. Other
  cameras see hands at other distances than this Kinect frame's 0.76 m;
- ``no_hand_forearm``: the crop centred on the forearm, :data:`FOREARM_M` from the labelled wrist
  points' middle on the line from the palm label through it, at the observed depth there (the
  crop then holds the forearm and the wrist, not the fingers): the same two figures as for the
  torso;
- ``no_hand_torso``: the crop centred on the subject's chest (pixel (380, 400), about 0.98 m,
  more than 15 cm from every labelled joint): how many joints come out confident (α ≥ 0.4;
  should be none) and whether the hand is judged ambiguous (it should be).

The targets of issue 23 for this frame: mean error ≤ 20 mm (stretch 12 mm), finger order right;
on real frames ≥ 90 % of joints on the surface and ≤ 5 % of the confident joints off it.

With ``--estimator mediapipe`` (in an environment with the ``mediapipe`` package,
``docs/real_depth.md``) the same figures for MediaPipe Hands on the registered colour frame,
lifted with the depth (:mod:`handctl.perception.mediapipe_rgbd`), detecting every frame
anew and in tracking (video) mode; ``finger_joints_error_mm`` is the mean over the 11 labelled
finger joints (MediaPipe's wrist is one skin point, the palm and wrist nodes are derived).

``--no-free-space`` gives the network's joints as they are, without the estimator's free-space
carving (:mod:`handctl.perception.surface`): the label-free shares then say how the network
alone does.

Run: ``python benchmarks/bench_real_depth.py [--model PT] [--repeats N] [--no-free-space]
[--estimator E]``
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from handctl.body.hand import FINGERS, JOINT_INDEX, JOINT_NAMES
from handctl.evaluation.depth_dataset import CONFIDENT_ALPHA, surface_checks, surface_summary
from handctl.perception.datasets.base import uvd_to_camera
from handctl.perception.estimator import DepthPose, DepthPoseEstimator
from handctl.perception.surface import surface_depth_m

NYU_DIR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "nyu"
TORSO_PX = (380, 400)
FOREARM_M = 0.15
TARGET_MM = 20.0


def finger_order(joints_Sc: np.ndarray, labels_Sc: np.ndarray) -> dict[str, list[int]]:
    """Per joint kind (tips ``j3``, PIPs ``j1``), the finger whose label each predicted finger's
    joint is nearest to (0..4 thumb..pinky; right when it reads 0, 1, 2, 3, 4)."""
    out = {}
    for kind in ("j3", "j1"):
        idx = [JOINT_INDEX[f"{f}_{kind}"] for f in FINGERS]
        d = np.linalg.norm(joints_Sc[idx, None] - labels_Sc[None, idx], axis=2)
        out[kind] = np.argmin(d, axis=1).tolist()
    return out


#: The 11 labelled finger joints of the NYU frame (tips and PIPs, thumb tip, IP, MCP).
FINGER_JOINTS = [JOINT_INDEX[f"{f}_{k}"] for f in FINGERS[1:] for k in ("j1", "j3")] + [
    JOINT_INDEX[f"thumb_{k}"] for k in ("j1", "j2", "j3")
]


def case(name: str, estimate: Callable[[], DepthPose], frame, repeats: int, scored: bool) -> dict:
    """Run ``estimate`` once for the figures and ``repeats`` times for the timing."""
    pose = estimate()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        estimate()
        times.append(time.perf_counter() - t0)
    on = surface_checks(pose.joints_Sc, frame.depth_mm, frame.intrinsics)
    conf = pose.alpha >= CONFIDENT_ALPHA
    out = {
        "case": name,
        "found": bool(pose.found),
        "hand_ambiguous": bool(pose.ambiguity.hand_ambiguous),
        "confident_joints": int(conf.sum()),
        "alpha_max": float(pose.alpha.max()),
        **surface_summary(on[None], pose.alpha[None], np.array([pose.found])),
        "ms_per_frame": 1000.0 * float(np.median(times)),
    }
    if scored:
        lab = frame.labelled
        err = 1000.0 * np.linalg.norm(pose.joints_Sc - frame.joints_Sc, axis=1)
        order = finger_order(pose.joints_Sc, frame.joints_Sc)
        out.update(
            mean_error_mm=float(err[lab].mean()),
            median_error_mm=float(np.median(err[lab])),
            finger_joints_error_mm=float(err[FINGER_JOINTS].mean()),
            target_mm=TARGET_MM,
            finger_order=order,
            finger_order_right=all(v == list(range(5)) for v in order.values()),
            per_joint_error_mm={
                n: round(float(err[j]), 1) for j, n in enumerate(JOINT_NAMES) if lab[j]
            },
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="weights (.pt); default shipped")
    parser.add_argument("--repeats", type=int, default=20, help="timed runs per case")
    parser.add_argument(
        "--hand",
        choices=("right", "left"),
        default="right",
        help="the hand the depth estimator is told it sees (the NYU hand is a right hand: left "
        "mirrors the frame, a check of whether the network reads it as mirrored)",
    )
    parser.add_argument(
        "--free-space",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="keep the joints out of the free space in front of the observed surface (the "
        "estimator's default); --no-free-space: the network's joints as they are",
    )
    parser.add_argument(
        "--estimator",
        choices=("depth", "mediapipe"),
        default="depth",
        help="depth: the depth network; mediapipe: MediaPipe Hands on the registered colour frame "
        "(needs the mediapipe package)",
    )
    args = parser.parse_args(argv)
    if not NYU_DIR.is_dir():
        print(f"bench_real_depth: {NYU_DIR} absent (the shared NYU frame); nothing to measure")
        return 0
    from handctl.perception.datasets.nyu import open_nyu

    frame = open_nyu(NYU_DIR)[0]
    if args.estimator == "mediapipe":
        return _mediapipe(frame, args.repeats)
    import torch

    torch.set_num_threads(1)
    estimator = DepthPoseEstimator.load(args.model, hand=args.hand, free_space=args.free_space)
    intr = frame.intrinsics
    u, v = TORSO_PX
    z = frame.depth_mm[v, u] * 1e-3
    torso = np.array([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z])
    gap = np.linalg.norm(frame.joints_Sc[frame.labelled] - torso, axis=1).min()
    assert gap > 0.15, f"the torso point lies {gap:.3f} m from a labelled joint"
    palm = frame.joints_Sc[JOINT_INDEX["palm"]]
    cases = (
        ("nyu_frame_1", None),
        ("nyu_frame_1_palm_crop", palm),
        ("no_hand_forearm", forearm_point(frame)),
        ("no_hand_torso", torso),
    )
    for name, hint in cases:

        def estimate(hint: np.ndarray | None = hint) -> DepthPose:
            return estimator.estimate(frame.depth_mm, intr, hint)

        scored = not name.startswith("no_hand")
        print(json.dumps(case(name, estimate, frame, args.repeats, scored)))
    print(json.dumps(jittered(estimator, frame)))
    print(json.dumps(distances(estimator, frame)))
    return 0


def forearm_point(frame) -> np.ndarray:
    """The ``no_hand_forearm`` crop centre (module docstring), camera frame, m."""
    j = frame.joints_Sc
    wrist = 0.5 * (j[JOINT_INDEX["wrist_radial"]] + j[JOINT_INDEX["wrist_ulnar"]])
    along = wrist - j[JOINT_INDEX["palm"]]
    intr = frame.intrinsics
    uv = intr.project((wrist + FOREARM_M * along / np.linalg.norm(along))[None])
    uv = np.rint(uv)
    (z,) = surface_depth_m(frame.depth_mm, uv)
    return uvd_to_camera(np.array([uv[0, 0], uv[0, 1], 1000.0 * z]), intr)


#: Shifts of the hand along the optical axis in ``nyu_frame_1_distances``, m.
DISTANCE_SHIFTS_M = (-0.3, -0.2, -0.1, 0.15, 0.3)


def distances(estimator: DepthPoseEstimator, frame) -> dict:
    """The NYU figures with the hand moved along the optical axis (module docstring)."""
    import cv2

    intr, lab = frame.intrinsics, frame.labelled
    z0 = float(frame.joints_Sc[lab, 2].mean())
    rows = []
    for dz in DISTANCE_SHIFTS_M:
        k = z0 / (z0 + dz)
        warp = np.array([[k, 0.0, (1 - k) * intr.cx], [0.0, k, (1 - k) * intr.cy]])
        depth = cv2.warpAffine(
            frame.depth_mm, warp, (intr.width, intr.height), flags=cv2.INTER_NEAREST, borderValue=0
        )
        shifted = np.clip(depth.astype(np.int64) + round(1000 * dz), 1, 65535)
        depth = np.where(depth > 0, shifted, 0).astype(np.uint16)
        truth = frame.joints_Sc + np.array([0.0, 0.0, dz])
        pose = estimator.estimate(depth, intr)
        on = surface_checks(pose.joints_Sc, depth, intr)
        err = 1000.0 * np.linalg.norm(pose.joints_Sc - truth, axis=1)[lab]
        rows.append(
            {
                "hand_depth_m": round(z0 + dz, 3),
                "found": bool(pose.found),
                "mean_error_mm": float(err.mean()) if pose.found else None,
                **surface_summary(on[None], pose.alpha[None], np.array([pose.found])),
            }
        )
    return {"case": "nyu_frame_1_distances", "rows": rows}


#: Offsets of the jittered crops along each camera axis, m.
JITTER_M = (-0.015, 0.0, 0.015)


def jittered(estimator: DepthPoseEstimator, frame) -> dict:
    """The NYU figures over crops centred on a grid of :data:`JITTER_M` around the located one."""
    from handctl.perception.crop import locate_hand

    centre = locate_hand(frame.depth_mm, frame.intrinsics, None)
    lab = frame.labelled
    errors, right = [], []
    for offset in itertools.product(JITTER_M, repeat=3):
        pose = estimator.estimate(frame.depth_mm, frame.intrinsics, centre + np.array(offset))
        errors.append(1000.0 * np.linalg.norm(pose.joints_Sc - frame.joints_Sc, axis=1)[lab].mean())
        order = finger_order(pose.joints_Sc, frame.joints_Sc)
        right.append(all(v == list(range(5)) for v in order.values()))
    e = np.array(errors)
    return {
        "case": "nyu_frame_1_jittered",
        "crops": len(e),
        "offset_step_mm": 1000.0 * JITTER_M[-1],
        "mean_error_mm": float(e.mean()),
        "std_error_mm": float(e.std()),
        "worst_error_mm": float(e.max()),
        "best_error_mm": float(e.min()),
        "finger_order_right_share": float(np.mean(right)),
    }


def _mediapipe(frame, repeats: int) -> int:
    from handctl.perception.mediapipe_rgbd import MediaPipeRGBDEstimator, read_rgb

    rgb = read_rgb(NYU_DIR / "rgb_1_0000001.png", frame.depth_mm.shape)
    for name, tracking in (("mediapipe_nyu_frame_1", False), ("mediapipe_tracking", True)):
        estimator = MediaPipeRGBDEstimator.load(tracking=tracking)

        def estimate(est: MediaPipeRGBDEstimator = estimator) -> DepthPose:
            return est.estimate(frame.depth_mm, frame.intrinsics, rgb=rgb)

        print(json.dumps(case(name, estimate, frame, repeats, True)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
