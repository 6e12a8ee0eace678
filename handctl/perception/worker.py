"""The depth-to-pose estimator in a worker process.

Replaying a take runs two kinds of work side by side: the depth network with its crop and
heatmap confidences, and the filters (EKF at IMU rate, local fusion at camera rate). Both are
many small NumPy calls that hold Python's interpreter lock, so in two threads of one process they
take turns instead of using two cores. :class:`DepthEstimatorProcess` moves the estimator into a
child process (one torch thread, the same weights), behind the same ``estimate_batch`` call: the
engine's helper thread then only waits on a pipe. Results are those of the estimator run in
process with one torch thread, to float32 rounding.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from handctl.errors import HandctlError

if TYPE_CHECKING:
    import numpy as np

    from handctl.geometry.camera import CameraIntrinsics
    from handctl.perception.estimator import DepthPose, DepthPoseEstimator

_WORKER: DepthPoseEstimator | None = None


def _start_worker(weights: str | None, device: str, threads: int) -> None:
    import torch

    from handctl.perception.estimator import DepthPoseEstimator

    global _WORKER
    torch.set_num_threads(threads)
    _WORKER = DepthPoseEstimator.load(weights, device=device)


def _estimate_in_worker(
    frames: list[np.ndarray],
    intrinsics: CameraIntrinsics,
    hints_Sc: list[np.ndarray | None] | None,
) -> list[DepthPose]:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.estimate_batch(frames, intrinsics, hints_Sc)


class DepthEstimatorProcess:
    """A :class:`~handctl.perception.estimator.DepthPoseEstimator` running in a child process.

    Parameters
    ----------
    weights : str or Path, optional
        The ``.pt`` file; None: the shipped weights.
    device : str
        Torch device in the child.
    threads : int
        Torch threads in the child.

    The process starts on :meth:`start` (or the first estimate) and ends on :meth:`close`; use
    it as a context manager. Weights that do not load fail in :meth:`start` with the
    estimator's own :class:`~handctl.errors.ConfigError`.
    """

    def __init__(
        self, weights: str | Path | None = None, *, device: str = "cpu", threads: int = 1
    ) -> None:
        self.weights = None if weights is None else str(weights)
        self.device = device
        self.threads = int(threads)
        self._pool: Any = None

    def start(self) -> DepthEstimatorProcess:
        """Start the child and load the weights there (waits until they are loaded)."""
        if self._pool is not None:
            return self
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # spawn, not fork: a forked child would inherit torch's and OpenMP's thread pools in
        # whatever state the parent's threads left them.
        self._pool = ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn")
        )
        try:
            # The one worker keeps the estimator for the tasks after this one; loading it as a
            # task (not an initializer) hands a load error back as the estimator raised it.
            self._pool.submit(_start_worker, self.weights, self.device, self.threads).result()
        except HandctlError:
            self.close()
            raise
        except Exception as exc:
            self.close()
            raise HandctlError(f"the depth estimator process did not start: {exc}") from None
        return self

    def estimate_batch(
        self,
        frames: list[np.ndarray],
        intrinsics: CameraIntrinsics,
        hints_Sc: list[np.ndarray | None] | None = None,
    ) -> list[DepthPose]:
        """As :meth:`DepthPoseEstimator.estimate_batch`, computed in the child."""
        from concurrent.futures.process import BrokenProcessPool

        self.start()
        try:
            return self._pool.submit(
                _estimate_in_worker, list(frames), intrinsics, hints_Sc
            ).result()
        except BrokenProcessPool:
            raise HandctlError("the depth estimator process died (out of memory?)") from None

    def estimate(
        self,
        depth_mm: np.ndarray,
        intrinsics: CameraIntrinsics,
        hint_Sc: np.ndarray | None = None,
    ) -> DepthPose:
        """As :meth:`DepthPoseEstimator.estimate`, computed in the child."""
        return self.estimate_batch([depth_mm], intrinsics, None if hint_Sc is None else [hint_Sc])[
            0
        ]

    def close(self) -> None:
        """End the child process. Idempotent."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __enter__(self) -> DepthEstimatorProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
