"""The fusion engine: every sensor stream in, one hand estimate stream out (paper Sec. 4.3, 5.4).

:class:`FusionEngine` is what ``handctl eval`` replays a session through and what a live tracker
pushes samples into; both use the same :meth:`FusionEngine.push` / :meth:`FusionEngine.flush`
path. Samples arrive in log-time (arrival) order at their own rates: IMUs at 100 Hz, the glove
at 60 Hz, depth frames at 30 Hz.

Time. A log time is when a sample reached the host; each stream is late by its own latency
(:class:`StreamLatencies`: IMU about 2 ms, glove about 4 ms, camera about 25 ms, the camera's
relative to the IMUs as the segment calibration estimated it, ``lag_s``). The engine works in
*capture time*, ``t = log_time - latency``, and processes the samples of all streams in capture
order: a sample waits in a reorder queue until samples with log times ``reorder_window_s``
later have arrived (then no earlier capture can still come), so a camera frame is fused into the
EKF at the instant it was exposed, between the right IMU samples. The window is the engine's
added output latency (50 ms by default).

Per stream, in capture order:

* **IMU** (one sample of each of the three IMUs, grouped when their capture times lie within
  ``imu_group_s``): a :class:`~handctl.fusion.global_ekf.GlobalEkf` step (predict, then each
  IMU's orientation and gyro update, Eq. 21-27). The filter starts at the first time all three
  IMUs have reported.
* **Depth frame**: the depth-to-pose network (:class:`~handctl.perception.estimator.
  DepthPoseEstimator`) runs on frames in batches of ``depth_batch`` (1 for live use: each frame
  as it comes); a frame holds the queue until its batch ran, so batching changes when results
  come out, never what they are. With batches of more than one frame (replay), or single frames
  with ``depth_thread`` (live), the network runs in a helper thread while the engine goes on
  with the other streams (torch and most of numpy release the GIL, so a second core does the
  network's work): the queue is drained afterwards exactly as it would have been had the batch
  run at once (same horizons, same order), so the estimates are the same, only returned by a
  later :meth:`FusionEngine.push`. The glove
  model's batches go the same way. When a hand is found and the hand is not ambiguous, the mean of
  the two depth wrist nodes is the EKF's camera measurement (Eq. 25) at the frame's capture time,
  with ``alpha`` the smaller of the two wrist nodes' confidences. Local fusion of the frame
  (:func:`~handctl.fusion.local.fuse_local`) waits for the next glove reading, so that the glove
  pose is interpolated at the frame's capture time.
* **Glove reading**: the glove model turns it into the 21 H_G angles. Every reading gives one
  glove-only estimate (between camera frames the hand pose is the glove's, plus the learned
  merge's slow per-angle bias when it has a temporal stage), placed at the EKF's
  hand position and at the hand orientation predicted from the forearm IMU (the hand frame
  relative to the forearm IMU as last seen by the camera; the nominal neutral wrist, H = Bf,
  before that).

Every camera frame gives one ``"camera"`` :class:`FusedEstimate` (merged pose, or the glove pose
whole when the depth pose is ambiguous or missing; with a learned merge that has one, both
through its :class:`~handctl.fusion.temporal.TemporalMerge`, the one memory the local fusion
keeps across frames) and every glove reading one ``"glove"``
estimate; :meth:`FusionEngine.push` returns them in capture-time order as they complete.

No ground truth reaches the engine: it ignores every topic it does not consume, ``/truth/*``
included.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections import deque
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from handctl.body.hand import (
    N_ANGLES,
    N_JOINTS,
    WRIST_NODES,
    HandShape,
)
from handctl.errors import ConfigError, HandctlError, SessionFormatError, ShapeError
from handctl.fusion.global_ekf import (
    LOCATIONS,
    BodyCalibration,
    EkfNoise,
    GlobalEkf,
    ImuReading,
    ImuReadings,
)
from handctl.fusion.local import LocalFusionParams, fuse_local, local_params_for
from handctl.fusion.temporal import TemporalMerge
from handctl.geometry import matrix_from_quaternion
from handctl.geometry.camera import CameraIntrinsics
from handctl.geometry.checks import FloatArray
from handctl.session.samples import CameraInfoSample, DepthImage, GloveSample, ImuSample
from handctl.session.topics import DEPTH_IMAGE, DEPTH_INFO, GLOVE_RAW, IMU_TOPICS

__all__ = [
    "ESTIMATE_KINDS",
    "FusedEstimate",
    "FusionEngine",
    "FusionParams",
    "FusionSetup",
    "GlovePredictor",
    "StreamLatencies",
    "sort_estimates",
]

ESTIMATE_KINDS: tuple[str, ...] = ("camera", "glove")
"""``camera``: an estimate at a depth frame's capture time (local fusion ran); ``glove``: at a
glove reading's capture time, glove pose only (plus the temporal stage's bias)."""

_NS = 1_000_000_000
_IMU_TOPIC_LOCATION: dict[str, str] = {IMU_TOPICS[loc]: loc for loc in LOCATIONS}
# Event order at equal capture times: IMUs first (the filter is at t), then camera, then glove.
_IMU, _CAMERA, _GLOVE = 0, 1, 2
# Depth batches running in the helper thread at most; the engine waits for the oldest beyond.
_MAX_INFLIGHT = 2


class GlovePredictor(Protocol):
    """What the engine needs of a glove model (:class:`handctl.glove_model.model.GloveModel`)."""

    def predict(self, readings: Any) -> np.ndarray:
        """H_G angles (N, 21) rad for raw readings (N, C)."""
        ...


@dataclass(frozen=True)
class StreamLatencies:
    """Mean delay from capture to host log time per stream, s.

    Attributes
    ----------
    imu_s, glove_s, camera_s : float
        Defaults: the rig configuration's 2, 4 and 25 ms (``configs/rig/sim.toml``).
    """

    imu_s: float = 0.002
    glove_s: float = 0.004
    camera_s: float = 0.025

    def __post_init__(self) -> None:
        for name in ("imu_s", "glove_s", "camera_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and 0 <= value < 1):
                raise ConfigError(f"StreamLatencies.{name} must be in [0, 1) s, got {value!r}")

    def capture_ns(self, topic: str, log_time_ns: int) -> int:
        """The capture time of a sample of ``topic`` logged at ``log_time_ns``, ns: the log time
        less its stream's latency (IMU topics ``/imu/*``, the glove ``/glove/*``, the camera
        ``/camera/*``); any other topic (truth, the engine's output) is taken as captured when
        logged."""
        if topic.startswith("/imu/"):
            lat = self.imu_s
        elif topic.startswith("/glove/"):
            lat = self.glove_s
        elif topic.startswith("/camera/"):
            lat = self.camera_s
        else:
            return int(log_time_ns)
        return int(log_time_ns) - round(lat * 1e9)


def _default_local_params() -> LocalFusionParams:
    return local_params_for("learned")


@dataclass(frozen=True)
class FusionParams:
    """Engine settings.

    Attributes
    ----------
    latencies : StreamLatencies
        Capture-to-log delays used to put the streams on one clock.
    reorder_window_s : float
        How long past its capture time a sample waits for earlier captures of slower streams,
        s; must exceed the largest latency difference plus its jitter (camera 25 ms ± 3 ms).
    depth_batch : int
        Depth frames per network call; 1 for live use, more for a replay (the calls then run
        in the engine's helper thread).
    depth_thread : bool
        Run single-frame network calls (``depth_batch`` 1) in the helper thread too, as the
        live tracker does: the caller's thread goes on with the IMUs and the glove while the
        network runs on another core, and the frame's estimates come out of a later
        :meth:`FusionEngine.push` (the same estimates; :attr:`FusionEngine.depth_in_flight`
        says whether a frame is still being estimated). False: in the caller's thread.
    glove_batch : int
        Glove readings per glove-model call; 1 for live use, more for a replay (likewise).
    imu_group_s : float
        IMU samples of different IMUs whose capture times lie within this are one EKF step, s.
    glove_max_gap_s : float
        A camera frame is merged with the glove pose interpolated between the readings around
        it when they are at most this far apart, else with the nearer one, s.
    local : LocalFusionParams
        Choices of the local fusion; by default its angles are merged by the shipped learned
        merge (:func:`handctl.fusion.learned_merge.load_learned_merge`, fitted on training
        subjects only), whose glove recalibration :func:`handctl.fusion.setup` puts in the glove
        path of the personalised glove models it was fitted for.
    """

    latencies: StreamLatencies = field(default_factory=StreamLatencies)
    reorder_window_s: float = 0.05
    depth_batch: int = 16
    depth_thread: bool = False
    glove_batch: int = 32
    imu_group_s: float = 0.005
    glove_max_gap_s: float = 0.05
    local: LocalFusionParams = field(default_factory=_default_local_params)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.reorder_window_s) and self.reorder_window_s >= 0):
            raise ConfigError(f"reorder_window_s must be >= 0, got {self.reorder_window_s}")
        for name in ("depth_batch", "glove_batch"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name} must be a positive integer, got {value!r}")
        if not (0 <= self.imu_group_s < 0.01):
            raise ConfigError(f"imu_group_s must be in [0, 0.01) s, got {self.imu_group_s}")
        if not self.glove_max_gap_s > 0:
            raise ConfigError(f"glove_max_gap_s must be > 0, got {self.glove_max_gap_s}")


@dataclass(frozen=True)
class FusionSetup:
    """Everything the engine runs with; built without I/O (see :mod:`handctl.fusion.setup`).

    Attributes
    ----------
    calibration : BodyCalibration
        Segments, IMU mountings, camera-to-IMU rotation, trunk orientation (the EKF's skeleton).
    hand_shape : HandShape
        The subject's hand (bone lengths, palm layout) for local fusion.
    glove_model : GlovePredictor
        Glove readings to H_G angles.
    depth_estimator : object
        ``estimate_batch(frames, intrinsics)`` or ``estimate(frame, intrinsics)`` giving depth
        poses (``found``, ``joints_Sc`` (23, 3) m, ``alpha`` (23,), ``ambiguity``).
    noise : EkfNoise
    params : FusionParams
    """

    calibration: BodyCalibration
    hand_shape: HandShape
    glove_model: Any
    depth_estimator: Any
    noise: EkfNoise = field(default_factory=EkfNoise)
    params: FusionParams = field(default_factory=FusionParams)

    def __post_init__(self) -> None:
        if not isinstance(self.calibration, BodyCalibration):
            raise TypeError("FusionSetup.calibration must be a BodyCalibration")
        if not isinstance(self.hand_shape, HandShape):
            raise ShapeError("FusionSetup.hand_shape must be a HandShape")
        if not hasattr(self.glove_model, "predict"):
            raise TypeError("FusionSetup.glove_model must have a predict(readings) method")
        if not (
            hasattr(self.depth_estimator, "estimate_batch")
            or hasattr(self.depth_estimator, "estimate")
        ):
            raise TypeError("FusionSetup.depth_estimator must have estimate_batch or estimate")


@dataclass(frozen=True, eq=False)
class FusedEstimate:
    """The engine's hand estimate at one capture time.

    Attributes
    ----------
    t_ns : int
        Capture time, ns, on the log-time clock (log time less the stream's latency).
    kind : str
        One of :data:`ESTIMATE_KINDS`.
    p_Sc : ndarray, shape (3,), m
        Fused hand (wrist centre) position in the camera frame (the EKF's).
    p_G : ndarray, shape (3,), m
        The same in the global frame, relative to the neck joint C.
    angles : ndarray, shape (21,), rad
        Merged H_G angles (the glove's in ``glove`` estimates and glove-only frames, plus the
        temporal stage's bias when the learned merge has one).
    joints_Sc : ndarray, shape (23, 3), m
        Merged H_D joints in the camera frame.
    alpha : ndarray, shape (23,)
        Depth confidence each joint was merged with (0: glove only).
    alpha_angles : ndarray, shape (21,)
        Weight of the depth angle in each merged angle.
    finger_source : tuple of str, length 5
        Per finger: ``merged``, ``glove`` or ``depth`` (:data:`handctl.fusion.local.SOURCES`).
    hand_mode : str
        ``merged`` or ``glove_only``.
    glove_angles : ndarray, shape (21,), rad
        The glove model's angles at ``t_ns``.
    depth_found : bool
        ``camera`` estimates: whether the depth network found a hand.
    depth_joints_Sc : ndarray, shape (23, 3), m, or None
        ``camera`` estimates with a hand found: the depth pose.
    depth_alpha : ndarray, shape (23,), or None
        Its per-joint confidence.
    camera_p_Sc : ndarray, shape (3,), m, or None
        The camera hand position offered to the EKF (mean of the depth wrist nodes), if any.
    camera_accepted : bool or None
        Whether the EKF's gate accepted it (None: none offered).
    camera_correction_Sc : ndarray, shape (3,), m, or None
        The accepted camera update's change of the fused position.
    heading_bias_rad : ndarray, shape (3,), rad, or None
        The EKF's heading biases of the head, upper-arm and forearm IMUs
        (:data:`~handctl.fusion.global_ekf.LOCATIONS` order) at the estimate: what the camera
        has taught it about each IMU's heading error (the IMU-only skeleton with these,
        :func:`~handctl.fusion.global_ekf.chain_position_Sc`, is the ``*_headed`` figure of
        ``metrics.json``).
    """

    t_ns: int
    kind: str
    p_Sc: FloatArray
    p_G: FloatArray
    angles: FloatArray
    joints_Sc: FloatArray
    alpha: FloatArray
    alpha_angles: FloatArray
    finger_source: tuple[str, ...]
    hand_mode: str
    glove_angles: FloatArray
    depth_found: bool = False
    depth_joints_Sc: FloatArray | None = None
    depth_alpha: FloatArray | None = None
    camera_p_Sc: FloatArray | None = None
    camera_accepted: bool | None = None
    camera_correction_Sc: FloatArray | None = None
    heading_bias_rad: FloatArray | None = None


@dataclass
class _GloveReading:
    """A glove reading from arrival to its angles."""

    channels: np.ndarray
    angles: FloatArray | None = None
    done: bool = False
    ready_push: int | None = None  # the push whose glove batch holds the reading (run or running)


@dataclass
class _Frame:
    """A depth frame from arrival to its estimate."""

    t_ns: int
    depth_mm: np.ndarray | None
    pose: Any = None
    ready_push: int | None = None  # the push whose depth batch holds the frame (run or running)
    # Filled when the frame is fused into the EKF (capture order).
    p_Sc: FloatArray | None = None
    p_G: FloatArray | None = None
    R_Sc_Sf: FloatArray | None = None
    camera_p_Sc: FloatArray | None = None
    camera_accepted: bool | None = None
    correction: FloatArray | None = None
    heading_bias_rad: FloatArray | None = None


class FusionEngine:
    """Time-ordered samples of all streams in, :class:`FusedEstimate` out (module docstring).

    Parameters
    ----------
    setup : FusionSetup

    Notes
    -----
    No I/O: models and calibration come loaded in ``setup``.
    """

    def __init__(self, setup: FusionSetup) -> None:
        if not isinstance(setup, FusionSetup):
            raise TypeError(f"setup must be a FusionSetup, got {type(setup).__name__}")
        self._setup = setup
        p = setup.params
        self._latencies = p.latencies
        self._window_ns = round(p.reorder_window_s * _NS)
        self._group_ns = round(p.imu_group_s * _NS)
        self._glove_gap_ns = round(p.glove_max_gap_s * _NS)
        cal = setup.calibration
        self._R_Sc_Sh = cal.R_Sh_Sc.T
        # Neutral wrist: H = Bf, so R_Sf_H = R_Bf_Sf^T until the camera shows otherwise.
        self._R_Sf_H = cal.R_Bf_Sf.T.copy()
        self._queue: list[tuple[int, int, int, Any]] = []
        self._seq = itertools.count()
        self._latest_log_ns: int | None = None
        self._pending_depth: list[_Frame] = []
        self._pending_glove: list[_GloveReading] = []
        self._depth_due_ns: int | None = None  # log time of a full batch waiting for its info
        self._intrinsics: CameraIntrinsics | None = None
        self._ekf: GlobalEkf | None = None
        self._imu_latest: dict[str, ImuReading] = {}
        self._glove_prev: tuple[int, FloatArray] | None = None
        temporal = p.local.merge.temporal
        self._temporal = None if temporal is None else TemporalMerge(temporal)
        self._waiting: list[_Frame] = []  # fused into the EKF, waiting for the next glove reading
        self._last_t_ns: int | None = None
        self._counts = {"imu": 0, "glove": 0, "camera": 0, "ignored": 0}
        # Deferred draining: every push's horizon, drained in order as far as the depth
        # batches running in the helper thread allow (see the module docstring).
        self._push_no = 0
        self._horizons: deque[tuple[int, int | None]] = deque()
        # Batches handed to the helper thread, oldest first, with what takes their result.
        self._inflight: deque[tuple[Future[Any], Callable[[Any], None]]] = deque()
        self._pool: ThreadPoolExecutor | None = None
        self._depth_future: Future[Any] | None = None  # the newest depth batch's

    # -- read-only views ---------------------------------------------------------------------
    @property
    def setup(self) -> FusionSetup:
        """What the engine runs with."""
        return self._setup

    @property
    def ekf(self) -> GlobalEkf | None:
        """The global filter (None until every IMU has reported)."""
        return self._ekf

    @property
    def depth_in_flight(self) -> bool:
        """Whether a depth frame handed to the engine is still being estimated: its batch
        runs in the helper thread, or waits for its camera_info or to fill."""
        running = self._depth_future is not None and not self._depth_future.done()
        return bool(self._pending_depth) or running

    @property
    def counts(self) -> dict[str, int]:
        """Samples consumed per stream (``ignored``: topics the engine does not use)."""
        return dict(self._counts)

    # -- input -------------------------------------------------------------------------------
    def push(self, topic: str, sample: Any, log_time_ns: int) -> list[FusedEstimate]:
        """Take one sample; return the estimates that completed, in capture-time order.

        Parameters
        ----------
        topic : str
            The sample's topic: ``/imu/{head,upper_arm,forearm}``, ``/glove/raw``,
            ``/camera/depth/image_raw`` or ``/camera/depth/camera_info``; any other is ignored.
        sample
            The typed sample (:mod:`handctl.session.samples`).
        log_time_ns : int
            Host arrival time, ns; non-decreasing over calls (within the reorder window).

        Raises
        ------
        TypeError
            A log time that is not an integer.
        SessionFormatError
            A sample of the wrong type for its topic.
        """
        if not isinstance(log_time_ns, int | np.integer) or isinstance(log_time_ns, bool):
            raise TypeError(f"log_time_ns must be an integer (ns), got {log_time_ns!r}")
        log = int(log_time_ns)
        self._push_no += 1
        if self._depth_due_ns is not None and log > self._depth_due_ns:
            self._run_depth()
        if topic in _IMU_TOPIC_LOCATION:
            value = _typed(sample, ImuSample, topic)
            reading = ImuReading(np.asarray(value.q_G_S), np.asarray(value.gyro_S))
            self._enqueue(
                self._latencies.capture_ns(topic, log), _IMU, (_IMU_TOPIC_LOCATION[topic], reading)
            )
            self._counts["imu"] += 1
        elif topic == GLOVE_RAW:
            value = _typed(sample, GloveSample, topic)
            reading = _GloveReading(np.asarray(value.channels, dtype=np.float64))
            self._pending_glove.append(reading)
            self._enqueue(self._latencies.capture_ns(topic, log), _GLOVE, reading)
            self._counts["glove"] += 1
            if len(self._pending_glove) >= self._setup.params.glove_batch:
                self._run_glove()
        elif topic == DEPTH_IMAGE:
            value = _typed(sample, DepthImage, topic)
            frame = _Frame(self._latencies.capture_ns(topic, log), np.asarray(value.depth_mm))
            self._pending_depth.append(frame)
            self._enqueue(frame.t_ns, _CAMERA, frame)
            self._counts["camera"] += 1
            if len(self._pending_depth) >= self._setup.params.depth_batch:
                # Run it once the frame's camera_info (same log time, maybe next) is in.
                self._depth_due_ns = log
        elif topic == DEPTH_INFO:
            self._intrinsics = _intrinsics(_typed(sample, CameraInfoSample, topic))
            if self._depth_due_ns is not None:
                self._run_depth()
        else:
            self._counts["ignored"] += 1
            return self._drain_pending() if self._horizons else []
        if self._latest_log_ns is None or log > self._latest_log_ns:
            self._latest_log_ns = log
        self._horizons.append((self._push_no, self._latest_log_ns - self._window_ns))
        return self._drain_pending()

    def flush(self) -> list[FusedEstimate]:
        """Run the network on pending frames and process everything queued (end of a replay)."""
        self._push_no += 1
        self._run_depth()
        self._run_glove()
        self._resolve(wait=True)
        out = self._drain_pending()
        out += self._drain(None, self._push_no)[0]
        # Frames after the last glove reading are merged with the last glove pose.
        out += self._merge_waiting(None, final=True)
        if self._pool is not None:
            self._pool.shutdown(wait=False)
            self._pool = None
        return out

    # -- queue ---------------------------------------------------------------------------------
    def _enqueue(self, t_ns: int, kind: int, payload: Any) -> None:
        heapq.heappush(self._queue, (t_ns, kind, next(self._seq), payload))

    def _drain_pending(self) -> list[FusedEstimate]:
        """Drain the queue at each recorded push's horizon, oldest first, until a frame's batch
        is still running in the helper thread."""
        out: list[FusedEstimate] = []
        while self._horizons:
            push_no, horizon = self._horizons[0]
            new, blocked = self._drain(horizon, push_no)
            out += new
            if blocked:
                break
            self._horizons.popleft()
        return out

    def _drain(self, horizon_ns: int | None, push_no: int) -> tuple[list[FusedEstimate], bool]:
        """Process the queue up to ``horizon_ns`` as it stood after push ``push_no``.

        Returns the estimates and whether it stopped at a frame whose batch is still running
        (then it is to be called again with the same arguments).
        """
        out: list[FusedEstimate] = []
        q = self._queue
        while q and (horizon_ns is None or q[0][0] <= horizon_ns):
            t_ns, kind, _, payload = q[0]
            if kind == _CAMERA:
                if payload.ready_push is None or payload.ready_push > push_no:
                    break  # its batch had not run by then: later samples wait for it
                if payload.pose is None:
                    self._resolve(wait=False)
                    if payload.pose is None:
                        return out, True
            elif kind == _GLOVE:
                if payload.ready_push is None or payload.ready_push > push_no:
                    break
                if not payload.done:
                    self._resolve(wait=False)
                    if not payload.done:
                        return out, True
            heapq.heappop(q)
            if self._last_t_ns is not None and t_ns < self._last_t_ns:
                # Later than the reorder window allows: fold it in at the current time.
                t_ns = self._last_t_ns
            self._last_t_ns = t_ns
            if kind == _IMU:
                group = {payload[0]: payload[1]}
                while (
                    q
                    and q[0][1] == _IMU
                    and q[0][0] - t_ns <= self._group_ns
                    and q[0][3][0] not in group
                    and (horizon_ns is None or q[0][0] <= horizon_ns)
                ):
                    _, _, _, (loc, reading) = heapq.heappop(q)
                    group[loc] = reading
                self._on_imu(t_ns, group)
            elif kind == _CAMERA:
                self._on_camera(payload)
            else:
                out += self._on_glove(t_ns, payload)
        return out, False

    # -- streams -------------------------------------------------------------------------------
    def _on_imu(self, t_ns: int, group: dict[str, ImuReading]) -> None:
        if self._ekf is None:
            self._imu_latest.update(group)
            if len(self._imu_latest) == len(LOCATIONS):
                first = ImuReadings(t_ns, **{loc: self._imu_latest[loc] for loc in LOCATIONS})
                self._ekf = GlobalEkf(self._setup.calibration, self._setup.noise, first)
            return
        self._ekf.step(t_ns, imu=group)

    def _run_depth(self) -> None:
        frames = self._pending_depth
        if not frames:
            return
        if self._intrinsics is None:
            raise HandctlError(
                f"depth frames arrived without intrinsics (topic {DEPTH_INFO}); cannot run the "
                "depth network"
            )
        images = [f.depth_mm for f in frames]
        for f in frames:
            f.ready_push = self._push_no
            f.depth_mm = None  # the batch holds the images now
        self._pending_depth = []
        self._depth_due_ns = None
        params = self._setup.params
        if params.depth_batch == 1 and not params.depth_thread:
            # Each frame's pose at once, in the caller's thread.
            self._assign(frames, _estimate(self._setup.depth_estimator, images, self._intrinsics))
            return
        est, intr = self._setup.depth_estimator, self._intrinsics
        self._depth_future = self._submit(
            lambda: _estimate(est, images, intr), lambda poses: self._assign(frames, poses)
        )

    def _submit(self, work: Callable[[], Any], take: Callable[[Any], None]) -> Future[Any]:
        """Run ``work`` in the helper thread; ``take`` its result when it is resolved."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="handctl-fusion")
        future = self._pool.submit(work)
        self._inflight.append((future, take))
        if len(self._inflight) > _MAX_INFLIGHT:
            self._resolve(wait=False, keep=_MAX_INFLIGHT)
        return future

    def _resolve(self, *, wait: bool, keep: int = 0) -> None:
        """Hand the results of finished batches on, in submission order; with ``wait`` (or
        beyond ``keep`` batches still running) wait for them."""
        while self._inflight:
            future, take = self._inflight[0]
            if not (wait or len(self._inflight) > keep or future.done()):
                return
            self._inflight.popleft()
            take(future.result())

    @staticmethod
    def _assign(frames: list[_Frame], poses: Sequence[Any]) -> None:
        if len(poses) != len(frames):
            raise ShapeError(f"depth estimator gave {len(poses)} poses for {len(frames)} frames")
        for f, pose in zip(frames, poses, strict=True):
            f.pose = pose

    def _run_glove(self) -> None:
        readings = self._pending_glove
        if not readings:
            return
        widths = {r.channels.shape for r in readings}
        if len(widths) != 1:
            raise SessionFormatError(
                f"glove readings with differing channel counts {sorted(widths)}"
            )
        for r in readings:
            r.ready_push = self._push_no
        self._pending_glove = []
        model = self._setup.glove_model
        channels = np.stack([r.channels for r in readings])
        if self._setup.params.glove_batch == 1:
            self._take_angles(readings, model.predict(channels))
            return
        self._submit(lambda: model.predict(channels), lambda a: self._take_angles(readings, a))

    @staticmethod
    def _take_angles(readings: list[_GloveReading], predicted: Any) -> None:
        angles = np.asarray(predicted, dtype=np.float64)
        if angles.shape != (len(readings), N_ANGLES):
            raise ShapeError(
                f"glove model returned shape {angles.shape}, expected ({len(readings)}, 21)"
            )
        for r, a in zip(readings, angles, strict=True):
            r.angles = a if np.isfinite(a).all() else None
            r.done = True

    def _on_camera(self, frame: _Frame) -> None:
        ekf = self._ekf
        pose = frame.pose
        if ekf is None:
            return  # before every IMU has reported there is no hand position: no estimate
        ekf.step(max(frame.t_ns, ekf.t_ns))
        if bool(pose.found) and not bool(pose.ambiguity.hand_ambiguous):
            wrist = np.asarray(pose.joints_Sc, dtype=np.float64)[list(WRIST_NODES)]
            a = np.asarray(pose.alpha, dtype=np.float64)[list(WRIST_NODES)]
            if np.isfinite(wrist).all():
                z = wrist.mean(axis=0)
                before = ekf.p_Sc
                innovation = ekf.update_camera(z, float(np.clip(a.min(), 0.0, 1.0)))
                frame.camera_p_Sc = z
                frame.camera_accepted = innovation.accepted
                if innovation.accepted:
                    frame.correction = ekf.p_Sc - before
        frame.p_Sc = ekf.p_Sc
        frame.p_G = ekf.hand_position_G()
        frame.R_Sc_Sf = self._R_Sc_Sf()
        frame.heading_bias_rad = ekf.heading_biases
        self._waiting.append(frame)

    def _R_Sc_Sf(self) -> FloatArray:
        ekf = self._ekf
        assert ekf is not None
        R_G_Sh = matrix_from_quaternion(ekf.q_G_S("head"))
        R_G_Sf = matrix_from_quaternion(ekf.q_G_S("forearm"))
        return self._R_Sc_Sh @ R_G_Sh.T @ R_G_Sf

    def _on_glove(self, t_ns: int, reading: _GloveReading) -> list[FusedEstimate]:
        g = reading.angles
        if g is None:
            return []  # a reading the model cannot use: no glove pose at this instant
        out = self._merge_waiting((t_ns, g), final=False)
        self._glove_prev = (t_ns, g)
        if self._ekf is not None:
            out.append(self._glove_estimate(t_ns, g))
        return out

    # -- estimates -----------------------------------------------------------------------------
    def _glove_at(self, t_ns: int, nxt: tuple[int, FloatArray] | None) -> FloatArray | None:
        prev = self._glove_prev
        if prev is None and nxt is None:
            return None
        if prev is None or nxt is None:
            return (prev or nxt)[1]  # type: ignore[index]
        t0, g0 = prev
        t1, g1 = nxt
        if t1 - t0 > self._glove_gap_ns or t1 <= t0:
            return g0 if abs(t_ns - t0) <= abs(t1 - t_ns) else g1
        w = float(np.clip((t_ns - t0) / (t1 - t0), 0.0, 1.0))
        return (1.0 - w) * g0 + w * g1

    def _merge_waiting(
        self, nxt: tuple[int, FloatArray] | None, *, final: bool
    ) -> list[FusedEstimate]:
        out: list[FusedEstimate] = []
        keep: list[_Frame] = []
        for frame in self._waiting:
            if not final and nxt is not None and frame.t_ns > nxt[0]:
                keep.append(frame)
                continue
            g = self._glove_at(frame.t_ns, nxt)
            if g is None:
                if not final:
                    keep.append(frame)
                continue
            out.append(self._camera_estimate(frame, g))
        self._waiting = keep
        return out

    def _camera_estimate(self, frame: _Frame, g: FloatArray) -> FusedEstimate:
        setup = self._setup
        pose = frame.pose
        assert frame.p_Sc is not None and frame.p_G is not None and frame.R_Sc_Sf is not None
        found = bool(pose.found)
        joints = np.asarray(pose.joints_Sc, dtype=np.float64) if found else None
        alpha = np.asarray(pose.alpha, dtype=np.float64) if found else None
        R_fb = frame.R_Sc_Sf @ self._R_Sf_H
        res = fuse_local(
            g,
            setup.hand_shape,
            joints_Sc=joints,
            alpha=alpha,
            finger_ambiguous=np.asarray(pose.ambiguity.finger_ambiguous) if found else None,
            hand_ambiguous=bool(pose.ambiguity.hand_ambiguous) if found else None,
            fallback_R_Sc_H=R_fb,
            fallback_p_Sc_H=frame.p_Sc,
            params=setup.params.local,
        )
        if self._temporal is not None:
            merged = res.hand_mode == "merged"
            angles = self._temporal.step(
                frame.t_ns,
                g,
                res.angles,
                res.depth_angles if merged else None,
                res.depth_alpha if merged else None,
            )
            res = res.with_angles(angles, setup.hand_shape)
        if res.hand_mode == "merged":
            # The hand's orientation relative to the forearm IMU, for the glove-only frames.
            self._R_Sf_H = frame.R_Sc_Sf.T @ res.R_Sc_H
        joint_alpha = np.zeros(N_JOINTS)
        if res.hand_mode == "merged" and alpha is not None:
            joint_alpha = np.where(np.isfinite(joints).all(axis=-1), alpha, 0.0)
        return FusedEstimate(
            t_ns=frame.t_ns,
            kind="camera",
            p_Sc=frame.p_Sc,
            p_G=frame.p_G,
            angles=res.angles,
            joints_Sc=res.joints_Sc,
            alpha=joint_alpha,
            alpha_angles=res.alpha_used,
            finger_source=res.source,
            hand_mode=res.hand_mode,
            glove_angles=g,
            depth_found=found,
            depth_joints_Sc=joints,
            depth_alpha=alpha,
            camera_p_Sc=frame.camera_p_Sc,
            camera_accepted=frame.camera_accepted,
            camera_correction_Sc=frame.correction,
            heading_bias_rad=frame.heading_bias_rad,
        )

    def _glove_estimate(self, t_ns: int, g: FloatArray) -> FusedEstimate:
        ekf = self._ekf
        assert ekf is not None
        p = ekf.p_Sc
        R_fb = self._R_Sc_Sf() @ self._R_Sf_H
        res = fuse_local(
            g if self._temporal is None else g + self._temporal.offset,
            self._setup.hand_shape,
            fallback_R_Sc_H=R_fb,
            fallback_p_Sc_H=p,
            params=self._setup.params.local,
        )
        return FusedEstimate(
            t_ns=t_ns,
            kind="glove",
            p_Sc=p,
            p_G=ekf.hand_position_G(),
            angles=res.angles,
            joints_Sc=res.joints_Sc,
            alpha=np.zeros(N_JOINTS),
            alpha_angles=res.alpha_used,
            finger_source=res.source,
            hand_mode=res.hand_mode,
            glove_angles=g,
            heading_bias_rad=ekf.heading_biases,
        )


def _estimate(est: Any, images: list[np.ndarray], intrinsics: CameraIntrinsics) -> list[Any]:
    """Depth poses of a batch of frames (``estimate_batch``, else one ``estimate`` each)."""
    if hasattr(est, "estimate_batch"):
        return list(est.estimate_batch(images, intrinsics))
    return [est.estimate(image, intrinsics) for image in images]


def _typed(sample: Any, cls: type, topic: str) -> Any:
    if not isinstance(sample, cls):
        raise SessionFormatError(f"{topic} carries {cls.__name__}, got {type(sample).__name__}")
    return sample


def _intrinsics(info: CameraInfoSample) -> CameraIntrinsics:
    from handctl.perception.track import intrinsics_from_info

    return intrinsics_from_info(info)


def sort_estimates(estimates: Sequence[FusedEstimate]) -> list[FusedEstimate]:
    """Estimates in capture-time order (camera before glove at equal times)."""
    return sorted(estimates, key=lambda e: (e.t_ns, ESTIMATE_KINDS.index(e.kind)))
