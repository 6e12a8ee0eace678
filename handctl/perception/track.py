"""A session's depth frames through the depth-to-pose network: the hand track calibration,
personalisation labels and fusion start from.

Only the sensor topics ``/camera/depth/image_raw`` and ``/camera/depth/camera_info`` are read
(the no-leak rule): what a live rig would give the estimator.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.errors import HandctlError, SessionFormatError, ShapeError
from handctl.geometry.camera import CameraIntrinsics
from handctl.session.reader import SessionReader
from handctl.session.samples import CameraInfoSample, DepthImage
from handctl.session.topics import DEPTH_IMAGE, DEPTH_INFO

if TYPE_CHECKING:
    from handctl.perception.estimator import DepthPoseEstimator

__all__ = [
    "DepthFrame",
    "DepthTrack",
    "depth_frame_count",
    "estimate_depth_track",
    "intrinsics_from_info",
    "iter_depth_frames",
    "select_frames",
]


def intrinsics_from_info(info: CameraInfoSample) -> CameraIntrinsics:
    """Pinhole intrinsics of a ``camera_info`` sample (distortion is not modelled: a rectified
    depth stream, as the RealSense D435 reports, has none).

    Raises
    ------
    SessionFormatError
        The camera matrix is not a valid pinhole matrix.
    """
    K = info.K
    try:
        return CameraIntrinsics(
            width=int(info.width),
            height=int(info.height),
            fx=float(K[0, 0]),
            fy=float(K[1, 1]),
            cx=float(K[0, 2]),
            cy=float(K[1, 2]),
        )
    except ValueError as exc:  # ShapeError too: the session's camera_info, not the caller's
        raise SessionFormatError(f"invalid camera_info: {exc}") from None


def select_frames(total: int, *, frames: int | None = None, every: int | None = None) -> np.ndarray:
    """Indices of the depth frames to replay.

    Parameters
    ----------
    total : int
        Depth frames in the session.
    frames : int, optional
        Replay this many frames, spread evenly over the take (first and last included).
    every : int, optional
        Replay every ``every``-th frame, starting with the first.

    Returns
    -------
    np.ndarray, shape (N,), int64
        Sorted, unique indices (all frames when neither option is given).

    Raises
    ------
    HandctlError
        Both options given, or one that is not positive.
    """
    if frames is not None and every is not None:
        raise HandctlError("give --frames or --every, not both")
    if frames is not None:
        if frames <= 0:
            raise HandctlError(f"--frames must be positive, got {frames}")
        if frames >= total:
            return np.arange(total, dtype=np.int64)
        return np.unique(np.round(np.linspace(0, total - 1, frames)).astype(np.int64))
    if every is not None:
        if every <= 0:
            raise HandctlError(f"--every must be positive, got {every}")
        return np.arange(0, total, every, dtype=np.int64)
    return np.arange(total, dtype=np.int64)


@dataclass(frozen=True)
class DepthFrame:
    """One depth frame of a session.

    Attributes
    ----------
    index : int
        Position among the session's depth frames.
    log_time_ns : int
        Host log time, ns.
    depth_mm : ndarray, shape (H, W), uint16, mm
    intrinsics : CameraIntrinsics
        Of the newest ``camera_info`` logged with or before the frame.
    """

    index: int
    log_time_ns: int
    depth_mm: np.ndarray
    intrinsics: CameraIntrinsics


def depth_frame_count(session: str | Path) -> tuple[int, int, int]:
    """Depth frames in a session and the first and last frame's log time (ns).

    Raises
    ------
    SessionFormatError
        Not a session, or no depth frames or intrinsics.
    """
    path = Path(session)
    with SessionReader(path) as reader:
        topics = reader.topics()
    depth = topics.get(DEPTH_IMAGE)
    if depth is None or depth.count == 0:
        raise SessionFormatError(f"{path.name} has no depth frames (topic {DEPTH_IMAGE})")
    if DEPTH_INFO not in topics:
        raise SessionFormatError(f"{path.name} has no depth intrinsics (topic {DEPTH_INFO})")
    assert depth.first_log_time_ns is not None and depth.last_log_time_ns is not None
    return depth.count, depth.first_log_time_ns, depth.last_log_time_ns


def iter_depth_frames(
    session: str | Path, indices: np.ndarray | None = None
) -> Iterator[DepthFrame]:
    """The session's depth frames (only ``indices`` of them, if given) with their intrinsics.

    Raises
    ------
    SessionFormatError
        No depth frames or intrinsics, or a frame before any ``camera_info``.
    """
    path = Path(session)
    depth_frame_count(path)
    wanted = None if indices is None else set(np.asarray(indices).tolist())
    info: CameraInfoSample | None = None
    intr: CameraIntrinsics | None = None
    pending: tuple[int, int, DepthImage] | None = None
    index = -1

    def frame(i: int, t_ns: int, image: DepthImage) -> DepthFrame:
        nonlocal intr
        if info is None:
            raise SessionFormatError(f"{path.name}: depth frame at {t_ns} ns has no camera_info")
        if (
            intr is None
            or (intr.width, intr.height) != (info.width, info.height)
            or not np.array_equal(intr.K, info.K)
        ):
            intr = intrinsics_from_info(info)
        return DepthFrame(i, t_ns, np.asarray(image.depth_mm), intr)

    with SessionReader(path) as reader:
        # A writer may log the intrinsics just after the first image: start with the first ones.
        first_info = next(iter(reader.samples_of(DEPTH_INFO)), None)
        if first_info is not None and isinstance(first_info.value, CameraInfoSample):
            info = first_info.value
        for sample in reader.samples([DEPTH_IMAGE, DEPTH_INFO]):
            # camera_info shares its image's log time but may follow it in the file: hand a
            # frame out once the log time moves on, with the newest intrinsics seen by then.
            if pending is not None and sample.log_time_ns != pending[1]:
                yield frame(*pending)
                pending = None
            value = sample.value
            if isinstance(value, CameraInfoSample):
                info = value
            elif isinstance(value, DepthImage):
                if pending is not None:
                    yield frame(*pending)
                    pending = None
                index += 1
                if wanted is None or index in wanted:
                    pending = (index, sample.log_time_ns, value)
        if pending is not None:
            yield frame(*pending)


@dataclass(frozen=True, eq=False)
class DepthTrack:
    """The depth camera's hand estimates over a take.

    Attributes
    ----------
    log_time_ns : ndarray, shape (N,), int64
        Host log time of each frame, ns.
    found : ndarray, shape (N,), bool
        Whether a hand was found.
    joints_Sc : ndarray, shape (N, 23, 3), m
        Joints in the camera frame (NaN where not found).
    alpha : ndarray, shape (N, 23)
        Heatmap confidence per joint (0 where not found).
    hand_ambiguous : ndarray, shape (N,), bool
        The hand ambiguity rule's verdict (True where not found).
    finger_ambiguous : ndarray, shape (N, 5), bool
        Per finger in :data:`handctl.body.hand.FINGERS` order (True where not found).
    """

    log_time_ns: np.ndarray
    found: np.ndarray
    joints_Sc: np.ndarray
    alpha: np.ndarray
    hand_ambiguous: np.ndarray
    finger_ambiguous: np.ndarray

    def __post_init__(self) -> None:
        n = self.log_time_ns.shape[0]
        shapes = {
            "found": (n,),
            "joints_Sc": (n, 23, 3),
            "alpha": (n, 23),
            "hand_ambiguous": (n,),
            "finger_ambiguous": (n, 5),
        }
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise HandctlError(
                    f"DepthTrack.{name} has shape {getattr(self, name).shape}, expected {shape}"
                )

    def __len__(self) -> int:
        return int(self.log_time_ns.shape[0])

    def select(self, mask: np.ndarray) -> DepthTrack:
        """The frames where ``mask`` (N,) bool is True (or at the given indices)."""
        return DepthTrack(
            self.log_time_ns[mask],
            self.found[mask],
            self.joints_Sc[mask],
            self.alpha[mask],
            self.hand_ambiguous[mask],
            self.finger_ambiguous[mask],
        )

    def usable(self) -> np.ndarray:
        """Frames with a hand found and not ambiguous, shape (N,) bool."""
        return self.found & ~self.hand_ambiguous


def estimate_depth_track(
    session: str | Path,
    estimator: DepthPoseEstimator | Any | None = None,
    *,
    every: int | None = None,
    frames: int | None = None,
    batch_size: int = 16,
    progress: Callable[[float, float], None] | None = None,
    workers: int = 1,
) -> DepthTrack:
    """Run the depth-to-pose estimator over a session's depth frames.

    Parameters
    ----------
    session : str or Path
    estimator : DepthPoseEstimator, optional
        Anything with ``estimate_batch(frames, intrinsics)`` (or ``estimate``); default: the
        shipped weights on the CPU.
    every, frames : int, optional
        Which frames to run (see :func:`select_frames`).
    batch_size : int
        Frames per network call (same intrinsics within a batch).
    progress : callable, optional
        ``progress(done_s, total_s)`` in seconds of the take.
    workers : int
        Batches estimated at once, each in its own thread with one torch thread (the network,
        OpenCV and most of NumPy release the GIL); the results do not depend on it.

    Raises
    ------
    SessionFormatError
        No depth frames or intrinsics, or a frame the estimator rejects.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    path = Path(session)
    total, t_first, t_last = depth_frame_count(path)
    chosen = select_frames(total, frames=frames, every=every)
    if estimator is None:
        from handctl.perception.estimator import DepthPoseEstimator

        estimator = DepthPoseEstimator.load(None)
    span_s = (t_last - t_first) / 1e9
    out: dict[str, list[Any]] = {k: [] for k in ("t", "found", "joints", "alpha", "amb", "fing")}

    def estimate(frames: list[DepthFrame]) -> list[Any]:
        intr = frames[0].intrinsics
        try:
            if hasattr(estimator, "estimate_batch"):
                return list(estimator.estimate_batch([f.depth_mm for f in frames], intr))
            return [estimator.estimate(f.depth_mm, intr) for f in frames]
        except (HandctlError, ShapeError) as exc:  # the session's frames, not the caller's
            raise SessionFormatError(
                f"{path.name}, depth frame at {frames[0].log_time_ns} ns: {exc}"
            ) from None

    def collect(frames: list[DepthFrame], poses: list[Any]) -> None:
        for f, pose in zip(frames, poses, strict=True):
            out["t"].append(f.log_time_ns)
            out["found"].append(bool(pose.found))
            out["joints"].append(np.asarray(pose.joints_Sc, dtype=np.float64))
            out["alpha"].append(np.asarray(pose.alpha, dtype=np.float64))
            out["amb"].append(bool(pose.ambiguity.hand_ambiguous) or not pose.found)
            out["fing"].append(np.asarray(pose.ambiguity.finger_ambiguous, dtype=bool))
        if progress is not None:
            progress((frames[-1].log_time_ns - t_first) / 1e9, span_s)

    def batches() -> Iterator[list[DepthFrame]]:
        batch: list[DepthFrame] = []
        for f in iter_depth_frames(path, chosen):
            if batch and (len(batch) >= batch_size or f.intrinsics != batch[0].intrinsics):
                yield batch
                batch = []
            batch.append(f)
        if batch:
            yield batch

    if workers == 1:
        for frames_ in batches():
            collect(frames_, estimate(frames_))
    else:
        _estimate_in_threads(batches(), estimate, collect, workers)
    if progress is not None:
        progress(span_s, span_s)
    found = np.asarray(out["found"], dtype=bool)
    return DepthTrack(
        log_time_ns=np.asarray(out["t"], dtype=np.int64),
        found=found,
        joints_Sc=np.stack(out["joints"]),
        alpha=np.stack(out["alpha"]),
        hand_ambiguous=np.asarray(out["amb"], dtype=bool),
        finger_ambiguous=np.stack(out["fing"]) | ~found[:, None],
    )


def _estimate_in_threads(
    batches: Iterator[list[DepthFrame]],
    estimate: Callable[[list[DepthFrame]], list[Any]],
    collect: Callable[[list[DepthFrame], list[Any]], None],
    workers: int,
) -> None:
    """``collect(batch, estimate(batch))`` for every batch, in order, ``workers`` at a time."""
    import collections
    import sys
    from concurrent.futures import Future, ThreadPoolExecutor

    def one_torch_thread() -> None:
        # Each worker is one core's worth: a torch pool per worker would oversubscribe the CPU.
        torch = sys.modules.get("torch")
        if torch is not None:
            torch.set_num_threads(1)

    pending: collections.deque[tuple[list[DepthFrame], Future[list[Any]]]] = collections.deque()
    with ThreadPoolExecutor(workers, initializer=one_torch_thread) as pool:
        try:
            for frames in batches:
                pending.append((frames, pool.submit(estimate, frames)))
                # Bounded look-ahead: decoded frames wait in memory for a free worker.
                while len(pending) > 2 * workers:
                    done, future = pending.popleft()
                    collect(done, future.result())
            while pending:
                done, future = pending.popleft()
                collect(done, future.result())
        finally:
            for _, future in pending:
                future.cancel()
