"""How the depth estimator does on real frames: labelled datasets, and checks that need no labels.

``handctl eval depth --dataset KIND:DIR`` runs :func:`evaluate_depth_dataset`: the estimator
(crop, network, confidence; exactly as at inference, never shown the labels) on the frames of a
dataset read by :mod:`handctl.perception.datasets`, scored on the joints the dataset labels
(:mod:`handctl.perception.joint_maps`; masked joints are left out).

Definitions (also in the output's ``definitions``):

- ``joint_error_mm``: 3-D distance of each labelled joint from its label, over the frames where
  a hand was found (mean, median, p90); ``per_joint_error_mm`` the mean of each ``H_D`` joint.
- ``frames_within_20mm`` / ``frames_within_40mm``: share of the frames whose every labelled
  joint lies within 20 / 40 mm of its label (a frame without a hand found fails).
- ``confidence_auroc``: AUROC of α with good joints (error < 10 mm) against bad ones (> 20 mm),
  as in the ``perception`` section of ``handctl eval`` (:mod:`handctl.evaluation.perception`).
- The **label-free** checks (:func:`surface_checks`, any real frame): a joint is *on the
  observed surface* when the camera sees something at its pixel and the joint lies from 5 mm in
  front of that surface to 30 mm behind it (a joint sits inside the finger, up to about 15 mm
  under the skin the camera sees, plus sensor noise; in front of the surface it is floating in
  the air); the surface at a pixel is the median of the valid depths in a 5x5 window around it
  (holes and edges), and a joint projecting outside the image or onto a window without depth is
  off it. ``joints_on_surface`` is the share of all estimated joints on the surface,
  ``confident_joints_off_surface`` the share of joints with α ≥ 0.4 (the paper's confidence
  threshold) that are off it, ``joints_confident`` the share of joints with α ≥ 0.4; frames
  without a hand found add no joints.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.body.hand import JOINT_NAMES
from handctl.errors import DatasetError, ShapeError
from handctl.evaluation.perception import confidence_separation, error_summary, joint_errors_mm
from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.surface import surface_depth_m

if TYPE_CHECKING:
    from handctl.perception.datasets.base import DepthDataset
    from handctl.perception.estimator import DepthPoseEstimator
    from handctl.perception.mediapipe_rgbd import MediaPipeRGBDEstimator

#: A joint may lie this far in front of the observed surface, m.
SURFACE_FRONT_M = 0.005
#: A joint may lie this far behind the observed surface (inside the finger), m.
SURFACE_BEHIND_M = 0.030
#: α at or above which a joint is confident (the paper's threshold, Sec. 4.1).
CONFIDENT_ALPHA = 0.4

DEFINITIONS: dict[str, str] = {
    "joint_error_mm": "3-D error of each labelled joint, frames with a hand found",
    "per_joint_error_mm": "mean error of each H_D joint the dataset labels",
    "frames_within_20mm": "share of frames whose every labelled joint is within 20 mm",
    "frames_within_40mm": "share of frames whose every labelled joint is within 40 mm",
    "confidence_auroc": "AUROC of alpha: joints with error < 10 mm against > 20 mm",
    "joints_on_surface": "share of joints from 5 mm in front of to 30 mm behind the observed "
    "surface (5x5 median depth) at their pixel",
    "confident_joints_off_surface": "share of joints with alpha >= 0.4 off the surface",
    "joints_confident": "share of joints with alpha >= 0.4",
}


def surface_checks(
    joints_Sc: np.ndarray, depth_mm: np.ndarray, intrinsics: CameraIntrinsics
) -> np.ndarray:
    """Which joints lie on the observed surface at their pixel (definition in the module doc).

    Parameters
    ----------
    joints_Sc : ndarray, shape (J, 3), m
        Estimated joints in the camera frame (NaN rows are off the surface).
    depth_mm : ndarray, shape (H, W), uint16
        The frame's depth, mm (0 = no data).
    intrinsics : CameraIntrinsics

    Returns
    -------
    ndarray, shape (J,), bool
    """
    p = np.asarray(joints_Sc, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"joints must have shape (J, 3), got {p.shape}")
    if depth_mm.shape != intrinsics.shape:
        raise ShapeError(f"depth image is {depth_mm.shape}, the intrinsics say {intrinsics.shape}")
    ok = np.isfinite(p).all(axis=1) & intrinsics.in_view(np.nan_to_num(p, nan=-1.0))
    uv = np.full((len(p), 2), np.nan)
    uv[ok] = intrinsics.project(p[ok])
    surface = surface_depth_m(depth_mm, uv)  # NaN: outside the image or no depth: off it
    return (surface - SURFACE_FRONT_M <= p[:, 2]) & (p[:, 2] <= surface + SURFACE_BEHIND_M)


def surface_summary(
    on_surface: np.ndarray, alpha: np.ndarray, found: np.ndarray
) -> dict[str, float | None]:
    """The three label-free shares over frames with a hand found.

    Parameters
    ----------
    on_surface : ndarray, shape (N, J), bool
    alpha : ndarray, shape (N, J), float
    found : ndarray, shape (N,), bool

    Returns
    -------
    dict
        ``joints_on_surface``, ``confident_joints_off_surface``, ``joints_confident`` (None
        where nothing is counted).
    """
    on = np.asarray(on_surface, dtype=bool)[found]
    conf = np.asarray(alpha, dtype=np.float64)[found] >= CONFIDENT_ALPHA

    def share(num: np.ndarray, den: np.ndarray) -> float | None:
        n = int(den.sum())
        return None if n == 0 else float((num & den).sum() / n)

    every = np.ones_like(on)
    return {
        "joints_on_surface": share(on, every),
        "confident_joints_off_surface": share(~on, conf),
        "joints_confident": share(conf, every),
    }


def evaluate_depth_dataset(
    estimator: DepthPoseEstimator | MediaPipeRGBDEstimator,
    dataset: DepthDataset,
    *,
    frames: int | None = None,
    colour: bool = False,
    progress: Callable[[float, float], None] | None = None,
) -> dict[str, Any]:
    """Run the estimator on (some of) a dataset's frames and score it.

    Parameters
    ----------
    estimator : DepthPoseEstimator or MediaPipeRGBDEstimator
    dataset : DepthDataset
    frames : int, optional
        Score this many frames spread over the dataset (default: all).
    colour : bool
        Hand the estimator each frame's registered colour image too (``rgb=``; MediaPipe).
    progress : callable, optional
        ``progress(done, total)`` after each frame.

    Returns
    -------
    dict
        JSON-ready: ``dataset``, ``folder``, ``frames``, ``hand_found_share``,
        ``joint_error_mm``, ``per_joint_error_mm``, ``frames_within_20mm``,
        ``frames_within_40mm``, ``confidence_auroc``, ``surface`` (the label-free shares),
        ``ms_per_frame`` (estimator only, mean over the frames after the first) and
        ``definitions``.
    """
    indices = dataset.spread(frames)
    n = len(indices)
    pred = np.full((n, len(JOINT_NAMES), 3), np.nan)
    truth = np.full_like(pred, np.nan)
    alpha = np.zeros((n, len(JOINT_NAMES)))
    on = np.zeros((n, len(JOINT_NAMES)), dtype=bool)
    found = np.zeros(n, dtype=bool)
    elapsed = np.zeros(n)
    for k, i in enumerate(indices):
        frame = dataset[i]
        extra = {}
        if colour:
            from handctl.perception.mediapipe_rgbd import read_rgb

            if frame.colour_path is None:
                raise DatasetError(f"{dataset.kind} frame {frame.name} has no colour image")
            extra["rgb"] = read_rgb(frame.colour_path, frame.depth_mm.shape)
        t0 = time.perf_counter()
        pose = estimator.estimate(frame.depth_mm, frame.intrinsics, **extra)
        elapsed[k] = time.perf_counter() - t0
        truth[k] = frame.joints_Sc
        found[k] = pose.found
        if pose.found:
            pred[k], alpha[k] = pose.joints_Sc, pose.alpha
            on[k] = surface_checks(pose.joints_Sc, frame.depth_mm, frame.intrinsics)
        if progress:
            progress(float(k + 1), float(n))
    errors = joint_errors_mm(pred, truth)  # NaN: not labelled, or no hand found
    labelled = np.isfinite(truth).all(axis=2)
    worst = np.where(labelled, np.nan_to_num(errors, nan=np.inf), 0.0).max(axis=1)
    per_joint = {
        name: (float(np.nanmean(errors[:, j])) if np.isfinite(errors[:, j]).any() else None)
        for j, name in enumerate(JOINT_NAMES)
        if labelled[:, j].any()
    }
    sep = confidence_separation(alpha[found], errors[found])
    return {
        "dataset": dataset.kind,
        "folder": str(dataset.root),
        "frames": n,
        "hand_found_share": float(found.mean()),
        "joint_error_mm": error_summary(errors),
        "per_joint_error_mm": per_joint,
        "frames_within_20mm": float(np.mean(worst <= 20.0)),
        "frames_within_40mm": float(np.mean(worst <= 40.0)),
        "confidence_auroc": sep["auroc"],
        "confidence_joints": {"good": sep["n_good"], "bad": sep["n_bad"]},
        "surface": surface_summary(on, alpha, found),
        # The first call warms the network up (allocations, kernels): left out when others ran.
        "ms_per_frame": 1000.0 * float(elapsed[1:].mean() if n > 1 else elapsed[0]),
        "definitions": DEFINITIONS,
    }
