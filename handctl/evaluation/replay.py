"""Replay a session's depth frames through a depth-to-pose estimator and pair the truth.

The estimator sees exactly what a live rig gives it: each depth image and the intrinsics of its
``camera_info``. The truth (``/truth/hand/joints``, simulation only) is read here, after the
estimate, and only to score it — this module is part of :mod:`handctl.evaluation`, the one place
allowed to read it (the no-leak rule).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from handctl.errors import HandctlError, SessionFormatError, ShapeError
from handctl.evaluation.perception import NO_TRUTH, PerceptionRecords
from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.track import (
    depth_frame_count,
    intrinsics_from_info,
    iter_depth_frames,
    select_frames,
)
from handctl.session.reader import SessionReader
from handctl.session.samples import CameraInfoSample, DepthImage, HandJointsSample
from handctl.session.topics import DEPTH_IMAGE, DEPTH_INFO, TRUTH_HAND_JOINTS

__all__ = [
    "PoseEstimator",
    "ReplayResult",
    "check_depth_session",
    "depth_frame_at",
    "intrinsics_from_info",
    "replay_perception",
    "select_frames",
]

# Truth is logged at the depth frame's own log time; anything within this is the same instant
# (a third of a 30 Hz frame period, so a neighbour frame never matches).
_MATCH_TOLERANCE_NS = 11_000_000


class PoseEstimator(Protocol):
    """What the replay needs of an estimator (``handctl.perception.DepthPoseEstimator``).

    ``estimate`` returns a ``DepthPose``: ``found`` (bool), ``joints_Sc`` (23, 3) m, ``alpha``
    (23,), ``ambiguity.hand_ambiguous`` (bool) and ``heatmaps`` (23, h, w).
    """

    def estimate(
        self, depth_mm: np.ndarray, intrinsics: CameraIntrinsics, hint_Sc: np.ndarray | None = None
    ) -> Any:
        """Estimate the hand pose of one depth frame."""
        ...


@dataclass(frozen=True)
class ReplayResult:
    """A replay's records and what it ran over.

    Attributes
    ----------
    records : PerceptionRecords
        One entry per replayed frame.
    frame_indices : np.ndarray, shape (N,), int
        Index of each replayed frame among the session's depth frames.
    total_frames : int
        Depth frames in the session.
    intrinsics : CameraIntrinsics
        Intrinsics of the last replayed frame.
    wall_s : float, s
        Wall time of the whole replay (reading and decoding included).
    """

    records: PerceptionRecords
    frame_indices: np.ndarray
    total_frames: int
    intrinsics: CameraIntrinsics
    wall_s: float


def check_depth_session(session: str | Path) -> None:
    """Check that ``session`` is a readable session with depth frames and their intrinsics.

    Raises
    ------
    SessionFormatError
        Not a session file, or no depth frames / intrinsics.
    """
    depth_frame_count(session)


def replay_perception(
    session: str | Path,
    estimator: PoseEstimator,
    *,
    frames: int | None = None,
    every: int | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> ReplayResult:
    """Run ``estimator`` over a session's depth frames and pair each estimate with the truth.

    Parameters
    ----------
    session : str or Path
        The session file.
    estimator : PoseEstimator
        Called once per replayed frame with the depth image (480, 640) uint16 mm and the
        intrinsics of its ``camera_info``; no position hint.
    frames, every : int, optional
        Which frames to replay (see :func:`select_frames`).
    progress : callable, optional
        ``progress(done_s, total_s)`` in seconds of the take.

    Raises
    ------
    SessionFormatError
        Not a session, no depth topic or intrinsics, or a depth frame the estimator rejects.
    """
    path = Path(session)
    t_wall = time.perf_counter()
    total, t_first, t_last = depth_frame_count(path)
    chosen = select_frames(total, frames=frames, every=every)
    span_s = (t_last - t_first) / 1e9
    log_times: list[int] = []
    found: list[bool] = []
    alpha: list[np.ndarray] = []
    ambiguous: list[bool] = []
    joints: list[np.ndarray] = []
    elapsed: list[float] = []
    intr: CameraIntrinsics | None = None
    for frame in iter_depth_frames(path, chosen):
        intr = frame.intrinsics
        t0 = time.perf_counter()
        try:
            pose = estimator.estimate(frame.depth_mm, intr, None)
        except (HandctlError, ShapeError) as exc:  # the session's frame, not the caller's
            raise SessionFormatError(
                f"{path.name}, depth frame at {frame.log_time_ns} ns: {exc}"
            ) from None
        elapsed.append(time.perf_counter() - t0)
        log_times.append(frame.log_time_ns)
        found.append(bool(pose.found))
        alpha.append(np.asarray(pose.alpha, dtype=np.float64))
        ambiguous.append(bool(pose.ambiguity.hand_ambiguous))
        joints.append(np.asarray(pose.joints_Sc, dtype=np.float64))
        if progress is not None:
            progress((frame.log_time_ns - t_first) / 1e9, span_s)
    truth_t: list[int] = []
    truth_p: list[np.ndarray] = []
    truth_v: list[int] = []
    with SessionReader(path) as reader:
        truth_info = reader.topics().get(TRUTH_HAND_JOINTS)
        has_truth = truth_info is not None and truth_info.count > 0
        for sample in reader.samples([TRUTH_HAND_JOINTS] if has_truth else []):
            if isinstance(sample.value, HandJointsSample):
                truth_t.append(sample.log_time_ns)
                truth_p.append(np.asarray(sample.value.positions, dtype=np.float64))
                truth_v.append(int(sample.value.view_state))
    if progress is not None:
        progress(span_s, span_s)
    if intr is None:
        # Frames were counted but none decoded as a depth image: the topic holds another type.
        raise SessionFormatError(
            f"{path.name}: no message on {DEPTH_IMAGE} is a depth image with its camera_info "
            "(the topic's schema is not the one handctl writes)"
        )

    n_joints = alpha[0].shape[0]
    truth_joints = view = None
    if has_truth:
        truth_joints, view = _pair_truth(
            np.asarray(log_times, np.int64), truth_t, truth_p, truth_v, n_joints
        )
    records = PerceptionRecords(
        log_time_ns=np.asarray(log_times, dtype=np.int64),
        found=np.asarray(found, dtype=bool),
        alpha=np.stack(alpha),
        hand_ambiguous=np.asarray(ambiguous, dtype=bool),
        joints_Sc=np.stack(joints),
        elapsed_s=np.asarray(elapsed, dtype=np.float64),
        truth_joints_Sc=truth_joints,
        view_state=view,
    )
    return ReplayResult(records, chosen, total, intr, time.perf_counter() - t_wall)


def _pair_truth(
    frame_t: np.ndarray,
    truth_t: list[int],
    truth_p: list[np.ndarray],
    truth_v: list[int],
    n_joints: int,
) -> tuple[np.ndarray, np.ndarray]:
    n = frame_t.size
    joints = np.full((n, n_joints, 3), np.nan)
    view = np.full(n, NO_TRUTH, dtype=np.int64)
    if not truth_t:
        return joints, view
    tt = np.asarray(truth_t, dtype=np.int64)
    order = np.argsort(tt, kind="stable")
    tt = tt[order]
    right = np.clip(np.searchsorted(tt, frame_t), 0, tt.size - 1)
    left = np.clip(right - 1, 0, tt.size - 1)
    nearest = np.where(np.abs(tt[left] - frame_t) <= np.abs(tt[right] - frame_t), left, right)
    for i, k in enumerate(nearest):
        if abs(int(tt[k]) - int(frame_t[i])) > _MATCH_TOLERANCE_NS:
            continue
        src = int(order[k])
        if truth_p[src].shape == (n_joints, 3):
            joints[i] = truth_p[src]
            view[i] = truth_v[src]
    return joints, view


def depth_frame_at(session: str | Path, log_time_ns: int) -> tuple[np.ndarray, CameraIntrinsics]:
    """The depth image and intrinsics logged at ``log_time_ns`` (to re-run one frame).

    Returns
    -------
    depth_mm : np.ndarray, shape (H, W), uint16, mm
    intrinsics : CameraIntrinsics

    Raises
    ------
    SessionFormatError
        No depth frame with its camera_info at that log time.
    """
    path = Path(session)
    image: DepthImage | None = None
    info: CameraInfoSample | None = None
    with SessionReader(path) as reader:
        for sample in reader.samples(
            [DEPTH_IMAGE, DEPTH_INFO], start_ns=log_time_ns, end_ns=log_time_ns + 1
        ):
            if isinstance(sample.value, DepthImage) and image is None:
                image = sample.value
            elif isinstance(sample.value, CameraInfoSample):
                info = sample.value
    if image is None or info is None:
        raise SessionFormatError(
            f"{path.name} has no depth frame with intrinsics at {log_time_ns} ns"
        )
    return np.asarray(image.depth_mm), intrinsics_from_info(info)
