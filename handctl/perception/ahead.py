"""Depth poses of a recorded session computed ahead, in a worker process, for its replay.

Replaying a take does two kinds of work: the depth network with its crop and confidences, and
the filters (EKF at IMU rate, local fusion at camera rate). Both are many small NumPy calls under
Python's interpreter lock, so two threads of one process take turns on one core. In a replay the
frames are known in advance and a frame's pose does not depend on the filters (the engine gives
no hints), so :class:`DepthPosesAhead` reads the session's depth frames *itself*, in a child
process, and runs the estimator there on the same batches the engine forms; the engine's
``estimate_batch`` then only takes the next poses off a queue. Nothing large crosses between
the processes: the child reads the file, and the poses come back without their heatmaps
(the fusion does not use them; ``heatmaps`` has shape ``(23, 0, 0)``).

Each pose comes with a fingerprint of its frame (shape and a CRC of a strided sample of the
pixels) and the intrinsics it was computed with. When the engine's frames or intrinsics differ,
or it passes hints, or the child fails, the object falls back for good on the in-process
estimator it wraps, so the results are those of that estimator in any case (bit-identical with
one torch thread, as the child runs).

The child starts on :meth:`DepthPosesAhead.start` (model load: a few seconds, before the replay
is timed) and begins estimating at the first ``estimate_batch`` call, so its work is inside the
replay's wall time.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import time
import zlib
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.errors import HandctlError

if TYPE_CHECKING:
    from handctl.geometry.camera import CameraIntrinsics
    from handctl.perception.estimator import DepthPose, DepthPoseEstimator

__all__ = ["DepthPosesAhead", "frame_fingerprint"]

_LOG = logging.getLogger(__name__)
_READY_TIMEOUT_S = 120.0
_POLL_S = 0.5


def frame_fingerprint(depth_mm: np.ndarray) -> tuple[tuple[int, ...], int]:
    """A cheap identity of a depth frame: its shape and a CRC-32 of every 8th pixel of every
    8th row (about 0.02 ms for 640x480).

    Parameters
    ----------
    depth_mm : ndarray, shape (H, W), uint16
    """
    a = np.asarray(depth_mm)
    return a.shape, zlib.crc32(np.ascontiguousarray(a[::8, ::8]).tobytes())


class DepthPosesAhead:
    """An estimator for a replay of ``session`` whose poses a child process computes ahead.

    Parameters
    ----------
    session : str or Path
        The take that will be replayed.
    estimator : DepthPoseEstimator
        The in-process estimator: its weights go to the child, and it answers any batch the
        child cannot (see the module docstring).
    batch : int
        Frames per network call; the engine's ``depth_batch``, so that the child forms the
        same batches.

    Use as a context manager (or call :meth:`start` and :meth:`close`). ``compute_s`` is the
    time the child spent estimating, ``fallback_batches`` the batches answered in process.
    """

    def __init__(
        self, session: str | Path, estimator: DepthPoseEstimator, *, batch: int = 16
    ) -> None:
        if batch <= 0:
            raise HandctlError(f"batch must be positive, got {batch}")
        self.session = Path(session)
        self.estimator = estimator
        self.batch = int(batch)
        self.compute_s = 0.0
        self.fallback_batches = 0
        self._proc: Any = None
        self._results: Any = None
        self._go: Any = None
        self._stop: Any = None
        self._ready = False
        self._failed: str | None = None
        self._poses: deque[tuple[tuple[tuple[int, ...], int], Any, DepthPose]] = deque()
        self._child_done = False

    # -- life cycle --------------------------------------------------------------------------
    def start(self) -> DepthPosesAhead:
        """Start the child (it loads the weights and waits for the first batch)."""
        if self._proc is not None:
            return self
        import io
        import multiprocessing
        from dataclasses import asdict

        import torch

        buf = io.BytesIO()
        torch.save(self.estimator.model.state_dict(), buf)
        model = (buf.getvalue(), asdict(self.estimator.config), dict(self.estimator.metadata))
        # spawn, not fork: a forked child would inherit torch's and OpenMP's thread pools in
        # whatever state the parent's threads left them.
        ctx = multiprocessing.get_context("spawn")
        self._results = ctx.Queue()
        self._go = ctx.Event()
        self._stop = ctx.Event()
        self._proc = ctx.Process(
            target=_child,
            args=(str(self.session), model, self.batch, self._go, self._stop, self._results),
            name="handctl-depth-ahead",
            daemon=True,
        )
        self._proc.start()
        return self

    def wait_ready(self, timeout_s: float = _READY_TIMEOUT_S) -> bool:
        """Wait until the child has loaded the model; False (and in-process estimation from
        then on) when it failed."""
        if self._ready or self._failed is not None:
            return self._ready
        self.start()
        deadline = time.monotonic() + timeout_s
        while not self._ready and self._failed is None:
            if time.monotonic() > deadline:
                self._fail(f"the depth worker did not start within {timeout_s:.0f} s")
                break
            self._receive(block=True)
        return self._ready

    def close(self) -> None:
        """Stop the child (idempotent); later batches are estimated in process."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        self._failed = self._failed or "closed"
        self._stop.set()
        self._go.set()
        # Read what the child still sends: its queue's feeder thread flushes before it exits.
        deadline = time.monotonic() + 5.0
        while proc.is_alive() and time.monotonic() < deadline:
            with contextlib.suppress(queue.Empty):
                self._results.get(timeout=0.05)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=5.0)
        self._results.close()
        self._results.join_thread()

    def __enter__(self) -> DepthPosesAhead:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- estimator interface -------------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, Any]:
        """The wrapped estimator's sidecar."""
        return self.estimator.metadata

    def estimate(
        self,
        depth_mm: np.ndarray,
        intrinsics: CameraIntrinsics,
        hint_Sc: np.ndarray | None = None,
    ) -> DepthPose:
        """One frame (see :meth:`estimate_batch`)."""
        hints = None if hint_Sc is None else [hint_Sc]
        return self.estimate_batch([depth_mm], intrinsics, hints)[0]

    def estimate_batch(
        self,
        frames: list[np.ndarray],
        intrinsics: CameraIntrinsics,
        hints_Sc: list[np.ndarray | None] | None = None,
    ) -> list[DepthPose]:
        """The poses of the session's next frames, which must be ``frames``.

        Parameters
        ----------
        frames : list of ndarray, each shape (H, W), uint16
        intrinsics : CameraIntrinsics
        hints_Sc : list of (ndarray (3,) or None), optional
            With any hint the batch is estimated in process (the child runs without hints).
        """
        if hints_Sc is not None and any(h is not None for h in hints_Sc):
            self._fail("the replay passes position hints")
        if self._failed is None and self.wait_ready():
            self._go.set()
            poses = self._take(frames, intrinsics)
            if poses is not None:
                return poses
        self.fallback_batches += 1
        return self.estimator.estimate_batch(frames, intrinsics, hints_Sc)

    # -- internals -------------------------------------------------------------------------------
    def _take(
        self, frames: list[np.ndarray], intrinsics: CameraIntrinsics
    ) -> list[DepthPose] | None:
        while len(self._poses) < len(frames) and self._failed is None:
            if self._child_done:
                self._fail("the replay has more depth frames than the worker read")
                break
            self._receive(block=True)
        if self._failed is not None:
            return None
        taken = [self._poses.popleft() for _ in frames]
        for frame, (fingerprint, intr, _) in zip(frames, taken, strict=True):
            if fingerprint != frame_fingerprint(frame) or intr != intrinsics:
                self._fail("the replay's depth frames differ from the session's")
                return None
        return [pose for _, _, pose in taken]

    def _receive(self, *, block: bool) -> None:
        try:
            kind, payload = self._results.get(block=block, timeout=_POLL_S if block else None)
        except queue.Empty:
            if self._proc is None or not self._proc.is_alive():
                self._fail("the depth worker stopped")
            return
        if kind == "ready":
            self._ready = True
        elif kind == "poses":
            items, seconds = payload
            self._poses.extend(items)
            self.compute_s += seconds
        elif kind == "done":
            self._child_done = True
        else:
            self._fail(f"the depth worker failed: {payload}")

    def _fail(self, why: str) -> None:
        if self._failed is None:
            self._failed = why
            _LOG.info("depth poses estimated in process from here on: %s", why)
            self.close()


def _child(
    session: str,
    model: tuple[bytes, dict[str, Any], dict[str, Any]],
    batch: int,
    go: Any,
    stop: Any,
    results: Any,
) -> None:
    """The worker: load the estimator, then estimate the session's frames in the engine's
    batches (a full batch runs once its last frame's camera_info is in, as in the engine)."""
    try:
        import io

        import torch

        from handctl.perception.estimator import DepthPoseEstimator
        from handctl.perception.network import NetworkConfig, build_network
        from handctl.perception.track import intrinsics_from_info
        from handctl.session.reader import SessionReader
        from handctl.session.topics import DEPTH_IMAGE, DEPTH_INFO

        torch.set_num_threads(1)
        state_bytes, config_dict, metadata = model
        config = NetworkConfig(**config_dict)
        network = build_network(config)
        network.load_state_dict(torch.load(io.BytesIO(state_bytes), weights_only=True))
        estimator = DepthPoseEstimator(network, config, metadata=metadata)
        results.put(("ready", None))
        go.wait()
        if stop.is_set():
            return
        pending: list[np.ndarray] = []
        intrinsics = None
        due_ns: int | None = None

        def run() -> None:
            nonlocal pending, due_ns
            if not pending:
                return
            t0 = time.perf_counter()
            poses = estimator.estimate_batch(pending, intrinsics)
            items = [
                (frame_fingerprint(f), intrinsics, _light(p))
                for f, p in zip(pending, poses, strict=True)
            ]
            results.put(("poses", (items, time.perf_counter() - t0)))
            pending, due_ns = [], None

        with SessionReader(session) as reader:
            for sample in reader.samples([DEPTH_IMAGE, DEPTH_INFO]):
                if stop.is_set():
                    return
                log = sample.log_time_ns
                if due_ns is not None and log > due_ns:
                    run()
                if sample.topic == DEPTH_INFO:
                    intrinsics = intrinsics_from_info(sample.value)
                    if due_ns is not None:
                        run()
                    continue
                pending.append(np.asarray(sample.value.depth_mm))
                if len(pending) >= batch:
                    due_ns = log
            run()
        results.put(("done", None))
    except BaseException as exc:  # the parent falls back on its own estimator
        first = str(exc).splitlines()[0] if str(exc) else ""
        results.put(("error", f"{type(exc).__name__}: {first}"))


def _light(pose: DepthPose) -> DepthPose:
    """The pose without its heatmaps (the fusion does not read them; they are most of its
    size)."""
    from dataclasses import replace

    return replace(pose, heatmaps=np.zeros((pose.heatmaps.shape[0], 0, 0), np.float32))
