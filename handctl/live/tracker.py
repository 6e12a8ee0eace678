"""Live tracking: a rig's readings through the fusion engine as they arrive, estimates out.

:class:`LiveTracker` runs a rig (real, emulated, or simulated and paced in real time) through
the :class:`~handctl.recording.recorder.Recorder` -- recording at the same time when given an
output file -- and feeds :class:`~handctl.fusion.engine.FusionEngine` in a thread of its own:

* The recorder hands over every batch of readings in its writer thread (``on_batch``); the
  tracker drops the ``/truth/*`` topics there (the no-leak rule: a simulated rig writes them,
  a tracker must work without them), and puts the rest on a bounded queue without ever
  waiting. A full queue drops the batch and counts it (``dropped``): fusion fell behind.
* The fusion thread pushes each sample into the engine (``depth_batch`` and ``glove_batch`` 1:
  no batching delay) and publishes inputs and estimates (:class:`Publisher`, e.g.
  :class:`~handctl.live.server.LiveServer`). The depth network is the one heavy step: it runs
  in the engine's helper thread (``depth_thread``), on another core, while the fusion thread
  goes on taking readings; the frame's estimates, and those of the readings after it (every
  stream is still fused in capture order), come out as soon as its pose is in: the same
  estimates as when the network runs in the fusion thread. When a newer depth frame is already
  waiting, a frame is older than ``max_depth_lag_s``, or the network is still on the frame
  before, the frame is skipped (``depth_skipped``) so that the glove and IMU streams stay live.
* Bounded latency: the fusion thread takes every waiting reading at once; one older than the
  latency budget ``max_lag_s`` is dropped as stale (counted per topic, ``stale_dropped``) --
  unless it already arrived that late and is the newest of its stream in hand (a late device is
  not silenced): when the machine cannot keep up, fusion skips ahead to the newest data instead
  of falling behind, and the fused pose keeps coming at a lower rate.
  Skipped depth frames are still published (``/live/depth``). What was shed, and each device's
  health, go out on ``/live/health`` once a status interval.
* Time: inputs and estimates are published at the acquisition time of their data (capture
  time: log time less the stream's latency, :meth:`~handctl.fusion.engine.StreamLatencies.
  capture_ns`; an estimate's ``t_ns``), see :mod:`handctl.live.server`.
* Latency, per estimate: host time when it was published minus the log time of the newest
  sample it depends on (the glove reading for a glove estimate; for a camera estimate the later
  of its depth frame and the glove reading it was merged with), and minus its capture time.

Time: log times are on the recorder's clock (host monotonic, anchored to the epoch at the start
of the take); the tracker's clock is built the same way just before the take, so they agree to
within microseconds.
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from handctl.devices.base import Reading
from handctl.errors import ConfigError, HandctlError
from handctl.live.latency import LatencyStats
from handctl.session.topics import DEPTH_IMAGE, GLOVE_RAW, is_truth_topic

if TYPE_CHECKING:
    from handctl.calibration.profile import CalibrationProfile
    from handctl.config.rig import RigConfig
    from handctl.fusion.engine import FusedEstimate, FusionEngine
    from handctl.fusion.setup import SetupSources
    from handctl.recording.recorder import RecordingReport

__all__ = [
    "FusionFeed",
    "LiveTracker",
    "Publisher",
    "TrackerOptions",
    "TrackerReport",
    "TrackerStatus",
]

_NS = 1_000_000_000
TRUTH_RECORD = "truth"
ARRIVAL_LAGS_KEPT = 100_000
"""Readings whose arrival lag the report summarises (the last ones: about 4 min of a rig)."""
"""The simulated take's ground-truth metadata record, never handed to the fusion setup."""


class Publisher(Protocol):
    """What the tracker publishes to (:class:`~handctl.live.server.LiveServer`)."""

    def publish_input(self, topic: str, sample: Any, t_ns: int) -> None:
        """One input sample, at its capture time (ns)."""
        ...

    def publish_estimate(
        self,
        estimate: Any,
        *,
        frame_id: str = ...,
        R_G_Sc: np.ndarray | None = None,
    ) -> None:
        """One fused estimate (at its capture time ``t_ns``)."""
        ...

    def publish_status(self, status: dict[str, Any], t_ns: int) -> None:
        """One status record, computed at ``t_ns``."""
        ...

    def publish_health(self, health: dict[str, Any], t_ns: int) -> None:
        """One health record, computed at ``t_ns``."""
        ...


@dataclasses.dataclass(frozen=True)
class TrackerOptions:
    """Settings of the live tracker.

    Attributes
    ----------
    reorder_window_s : float
        The engine's reorder window, s (its added latency; must exceed the camera's latency
        over the IMUs' plus jitter).
    queue_size : int
        Batches buffered between the recorder and the fusion thread.
    max_depth_lag_s : float
        A depth frame older than this when its turn comes is skipped, s.
    max_lag_s : float
        The latency budget: any reading older than this when the fusion thread takes it is
        dropped as stale, s.
    torch_threads : int or None
        Torch intra-op threads while tracking (None: leave torch's setting); 1 by default,
        because the device threads need the other cores and small networks run fastest so.
    status_interval_s : float
        Seconds between status updates.
    keep_estimates : bool
        Keep every estimate in the report (tests, benchmarks).
    merge : str
        The local merge (:func:`~handctl.fusion.local.local_params_for`): ``learned``,
        ``error-model``, ``alpha`` or a learned-merge ``.json``.
    """

    reorder_window_s: float = 0.05
    queue_size: int = 4096
    max_depth_lag_s: float = 0.1
    max_lag_s: float = 0.2
    torch_threads: int | None = 1
    status_interval_s: float = 1.0
    keep_estimates: bool = False
    merge: str = "learned"

    def __post_init__(self) -> None:
        from handctl.fusion.local import local_params_for

        local_params_for(self.merge)  # a bad name or file fails before any device starts
        if not 0 <= self.reorder_window_s < 1:
            raise ConfigError(f"reorder_window_s must be in [0, 1) s, got {self.reorder_window_s}")
        if self.queue_size < 1:
            raise ConfigError(f"queue_size must be >= 1, got {self.queue_size}")
        if not self.max_depth_lag_s > 0:
            raise ConfigError(f"max_depth_lag_s must be > 0, got {self.max_depth_lag_s}")
        if not 0 < self.max_lag_s <= 10:
            raise ConfigError(f"max_lag_s must be in (0, 10] s, got {self.max_lag_s}")
        if self.torch_threads is not None and self.torch_threads < 1:
            raise ConfigError(f"torch_threads must be >= 1, got {self.torch_threads}")
        if not self.status_interval_s > 0:
            raise ConfigError(f"status_interval_s must be > 0, got {self.status_interval_s}")


@dataclasses.dataclass(frozen=True)
class TrackerStatus:
    """A live status snapshot (over the last status interval).

    Attributes
    ----------
    elapsed_s : float
        Seconds since the first input.
    rates_hz : dict of str to float
        Input samples per second per topic, and ``fused`` estimates per second.
    latency : LatencyStats
        Input-to-output latency of the interval's estimates.
    capture_latency : LatencyStats
        Capture-to-output latency of the same estimates.
    lag_s : float or None
        Age of the newest sample the engine has taken, s (how far fusion is behind).
    backlog : int
        Samples waiting for the engine.
    dropped, depth_skipped, stale_dropped : int
        Totals so far (readings lost on a full queue, depth frames skipped, readings dropped
        as older than the latency budget).
    """

    elapsed_s: float
    rates_hz: dict[str, float]
    latency: LatencyStats
    capture_latency: LatencyStats
    lag_s: float | None
    backlog: int
    dropped: int
    depth_skipped: int
    stale_dropped: int = 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (``/live/latency``)."""
        lat = self.latency.as_dict()
        return {
            "elapsed_s": round(self.elapsed_s, 3),
            "latency_ms_median": lat["median_ms"],
            "latency_ms_p99": lat["p99_ms"],
            "capture_latency_ms_median": self.capture_latency.as_dict()["median_ms"],
            "lag_ms": None if self.lag_s is None else round(self.lag_s * 1e3, 3),
            "backlog": self.backlog,
            "dropped": self.dropped,
            "depth_skipped": self.depth_skipped,
            "stale_dropped": self.stale_dropped,
            "rates_hz": {k: round(v, 2) for k, v in self.rates_hz.items()},
        }

    def line(self) -> str:
        """One console line: rates, latency, fusion lag."""
        r = self.rates_hz
        imu = sum(v for k, v in r.items() if k.startswith("/imu/"))
        lat = self.latency.as_dict()
        lag = "-" if self.lag_s is None else f"{self.lag_s * 1e3:.0f} ms"
        parts = [
            f"{self.elapsed_s:6.1f} s",
            f"imu {imu:.0f} Hz",
            f"glove {r.get(GLOVE_RAW, 0.0):.0f} Hz",
            f"depth {r.get(DEPTH_IMAGE, 0.0):.0f} Hz",
            f"fused {r.get('fused', 0.0):.0f} Hz",
            f"latency {lat['median_ms'] or 0:.0f}/{lat['p99_ms'] or 0:.0f} ms (median/p99)",
            f"lag {lag}",
            f"backlog {self.backlog}",
        ]
        if self.dropped:
            parts.append(f"[behind: {self.dropped} dropped]")
        if self.depth_skipped:
            parts.append(f"{self.depth_skipped} depth frames skipped")
        if self.stale_dropped:
            parts.append(f"{self.stale_dropped} stale readings dropped")
        return " | ".join(parts)


@dataclasses.dataclass
class TrackerReport:
    """What a live run did.

    Attributes
    ----------
    duration_s : float
        Span of the fused input, first to last log time, s.
    wall_s : float
        Wall time of the run, s (model loading excluded).
    inputs : dict of str to int
        Samples given to the engine, per topic.
    estimates : dict of str to int
        Estimates per kind (``camera``, ``glove``).
    latency, capture_latency : LatencyStats
        Input-to-output and capture-to-output latency of the live estimates (the engine's
        final flush excluded).
    fusion_busy_s : float
        Wall time the fusion thread spent in the engine and publishing, s.
    dropped, depth_skipped, truth_dropped : int
        Batches' samples dropped on a full queue, depth frames skipped, ``/truth/*`` samples
        kept away from the engine.
    max_backlog : int
        Most samples ever waiting for the engine.
    stale_dropped : dict of str to int
        Readings dropped as older than the latency budget, per topic.
    max_lag_s : float
        The latency budget, s.
    take_wall_s : float or None
        Wall time from the start of the take (the devices' start) to the end of the run, s.
    max_wait_s : float or None
        Longest a reading the engine was given had waited in the tracker, s (within the budget
        but for the newest reading of a stream that reached the tracker late).
    arrival_lag : LatencyStats or None
        How late readings reached the tracker (host time then minus their log time; the
        devices' and the recorder's delay, not fusion's), over the last
        :data:`ARRIVAL_LAGS_KEPT` readings.
    sources : SetupSources or None
        Where the setup's parts came from.
    recording : RecordingReport or None
        The recorder's report (with ``path`` when recording).
    estimate_list : list of FusedEstimate
        Every estimate, when :attr:`TrackerOptions.keep_estimates`.
    """

    duration_s: float
    wall_s: float
    inputs: dict[str, int]
    estimates: dict[str, int]
    latency: LatencyStats
    capture_latency: LatencyStats
    fusion_busy_s: float
    dropped: int
    depth_skipped: int
    truth_dropped: int
    max_backlog: int
    stale_dropped: dict[str, int] = dataclasses.field(default_factory=dict)
    max_lag_s: float = TrackerOptions.max_lag_s
    take_wall_s: float | None = None
    max_wait_s: float | None = None
    arrival_lag: LatencyStats | None = None
    sources: SetupSources | None = None
    recording: RecordingReport | None = None
    estimate_list: list[FusedEstimate] = dataclasses.field(default_factory=list)

    @property
    def realtime_margin(self) -> float:
        """Fusion time per second of input (below 1: keeps up; the rest is headroom)."""
        return self.fusion_busy_s / self.duration_s if self.duration_s > 0 else float("nan")

    @property
    def rates_hz(self) -> dict[str, float]:
        """Input samples and estimates per second of input."""
        if self.duration_s <= 0:
            return {}
        out = {k: v / self.duration_s for k, v in sorted(self.inputs.items())}
        out.update({f"fused_{k}": v / self.duration_s for k, v in self.estimates.items()})
        return out

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {
            "duration_s": round(self.duration_s, 3),
            "wall_s": round(self.wall_s, 3),
            "inputs": dict(sorted(self.inputs.items())),
            "estimates": dict(self.estimates),
            "rates_hz": {k: round(v, 2) for k, v in self.rates_hz.items()},
            "latency": self.latency.as_dict(),
            "capture_latency": self.capture_latency.as_dict(),
            "fusion_busy_s": round(self.fusion_busy_s, 3),
            "realtime_margin": round(self.realtime_margin, 4),
            "dropped": self.dropped,
            "depth_skipped": self.depth_skipped,
            "truth_dropped": self.truth_dropped,
            "max_backlog": self.max_backlog,
            "stale_dropped": dict(sorted(self.stale_dropped.items())),
            "stale_dropped_total": sum(self.stale_dropped.values()),
            "budget_ms": round(self.max_lag_s * 1e3, 3),
            "take_wall_s": None if self.take_wall_s is None else round(self.take_wall_s, 3),
            "max_wait_ms": None if self.max_wait_s is None else round(self.max_wait_s * 1e3, 3),
            "arrival_lag": None if self.arrival_lag is None else self.arrival_lag.as_dict(),
            "sources": None if self.sources is None else self.sources.as_dict(),
            "recorded": None
            if self.recording is None or self.recording.path is None
            else str(self.recording.path),
        }


class FusionFeed:
    """The tracker's path from readings to published estimates, without threads or devices.

    The live tracker runs it in its fusion thread; tests drive it directly to compare runs.

    Parameters
    ----------
    engine : FusionEngine
    publisher : Publisher, optional
    now_ns : callable
        The log-time clock (ns), read when an estimate has been published.
    keep_estimates : bool
        Keep every estimate (:attr:`estimates`).
    """

    def __init__(
        self,
        engine: FusionEngine,
        *,
        publisher: Publisher | None = None,
        now_ns: Callable[[], int] = time.time_ns,
        keep_estimates: bool = False,
    ) -> None:
        self.engine = engine
        self.publisher = publisher
        self._now_ns = now_ns
        self.keep_estimates = keep_estimates
        lat = engine.setup.params.latencies
        self._latencies = lat
        self._glove_lat_ns = round(lat.glove_s * _NS)
        self._camera_lat_ns = round(lat.camera_s * _NS)
        self._R_Sh_Sc = engine.setup.calibration.R_Sh_Sc
        # (capture time, log time) of recent glove readings: what a camera estimate waited for.
        self._gloves: collections.deque[tuple[int, int]] = collections.deque()
        self.frame_id = "camera_depth_optical_frame"
        self.estimates: list[FusedEstimate] = []
        self.latency_s: list[float] = []
        self.capture_latency_s: list[float] = []
        self.inputs: dict[str, int] = {}
        self.estimate_counts: dict[str, int] = {"camera": 0, "glove": 0}
        self.truth_dropped = 0
        self.busy_s = 0.0
        self.first_log_ns: int | None = None
        self.last_log_ns: int | None = None

    def admit(self, batch: Sequence[Reading]) -> list[Reading]:
        """The readings of ``batch`` the engine may see: every ``/truth/*`` topic dropped."""
        kept = [r for r in batch if not is_truth_topic(r.topic)]
        self.truth_dropped += len(batch) - len(kept)
        return kept

    def push(self, reading: Reading) -> list[FusedEstimate]:
        """Publish ``reading``, push it into the engine, publish and time what completes."""
        t0 = time.perf_counter()
        topic, log = reading.topic, int(reading.log_time_ns)
        if is_truth_topic(topic):  # admit() drops them; a direct caller must not slip one in
            self.truth_dropped += 1
            return []
        self.inputs[topic] = self.inputs.get(topic, 0) + 1
        if self.first_log_ns is None:
            self.first_log_ns = log
        self.last_log_ns = log if self.last_log_ns is None else max(self.last_log_ns, log)
        if topic == DEPTH_IMAGE:
            self.frame_id = getattr(reading.sample, "frame_id", "") or self.frame_id
        elif topic == GLOVE_RAW:
            self._gloves.append((log - self._glove_lat_ns, log))
            while self._gloves and self._gloves[0][1] < log - 2 * _NS:
                self._gloves.popleft()
        if self.publisher is not None:
            self.publisher.publish_input(
                topic, reading.sample, self._latencies.capture_ns(topic, log)
            )
        out = self.engine.push(topic, reading.sample, log)
        self._emit(out, timed=True)
        self.busy_s += time.perf_counter() - t0
        return out

    def show(self, reading: Reading) -> None:
        """Publish an input that is not fused (a depth frame skipped to stay live)."""
        if self.publisher is not None and not is_truth_topic(reading.topic):
            log = int(reading.log_time_ns)
            t_ns = self._latencies.capture_ns(reading.topic, log)
            self.publisher.publish_input(reading.topic, reading.sample, t_ns)

    def finish(self) -> list[FusedEstimate]:
        """The engine's last estimates (published, not timed: they waited for the end)."""
        t0 = time.perf_counter()
        out = self.engine.flush()
        self._emit(out, timed=False)
        self.busy_s += time.perf_counter() - t0
        return out

    def _depends_on_ns(self, est: FusedEstimate) -> int:
        if est.kind == "glove":
            return int(est.t_ns) + self._glove_lat_ns
        dep = int(est.t_ns) + self._camera_lat_ns
        for t_capture, log in self._gloves:
            if t_capture >= est.t_ns:
                return max(dep, log)
        return dep

    def _emit(self, estimates: Sequence[FusedEstimate], *, timed: bool) -> None:
        for est in estimates:
            self.estimate_counts[est.kind] = self.estimate_counts.get(est.kind, 0) + 1
            if self.publisher is not None:
                self.publisher.publish_estimate(est, frame_id=self.frame_id, R_G_Sc=self._R_G_Sc())
            if timed:
                now = self._now_ns()
                self.latency_s.append((now - self._depends_on_ns(est)) / _NS)
                self.capture_latency_s.append((now - int(est.t_ns)) / _NS)
            if self.keep_estimates:
                self.estimates.append(est)

    def _R_G_Sc(self) -> np.ndarray | None:
        from handctl.geometry import matrix_from_quaternion

        ekf = self.engine.ekf
        if ekf is None:
            return None
        return matrix_from_quaternion(ekf.q_G_S("head")) @ self._R_Sh_Sc


class LiveTracker:
    """Run a rig live through the fusion engine (module docstring).

    Parameters
    ----------
    rig : RigConfig
        The rig; its ``recorder.duration_s`` ends the run (0: until :meth:`stop` / Ctrl-C,
        real rigs only).
    profile : CalibrationProfile or None
        The subject's calibration (None or missing steps: the rig's defaults).
    out : str or Path, optional
        Also record the take here (the inputs, as ``handctl record`` would).
    overwrite : bool
        Replace an existing ``out``.
    publisher : Publisher, optional
        Where inputs and estimates go (None: headless).
    depth_estimator, glove_model : optional
        Loaded models (default: the shipped depth network, the subject's glove model).
    glove_model_path : str, optional
    device : str
        Torch device of the models (``cpu`` or ``cuda``).
    options : TrackerOptions, optional
    log : callable, optional
        Device and tracker messages, one line each.
    on_status : callable, optional
        Called with a :class:`TrackerStatus` every ``status_interval_s`` (fusion thread).
    """

    def __init__(
        self,
        rig: RigConfig,
        profile: CalibrationProfile | None = None,
        *,
        out: str | Path | None = None,
        overwrite: bool = False,
        publisher: Publisher | None = None,
        depth_estimator: Any = None,
        glove_model: Any = None,
        glove_model_path: str | None = None,
        device: str = "cpu",
        options: TrackerOptions | None = None,
        log: Callable[[str], None] | None = None,
        on_status: Callable[[TrackerStatus], None] | None = None,
    ) -> None:
        self.rig = rig
        self.profile = profile
        self.out = None if out is None else Path(out)
        self.overwrite = overwrite
        self.publisher = publisher
        self.depth_estimator = depth_estimator
        self.glove_model = glove_model
        self.glove_model_path = glove_model_path
        self.device = device
        self.options = options or TrackerOptions()
        self._log = log or (lambda msg: None)
        self._on_status = on_status
        # (host time the batch reached the tracker, its readings)
        self._queue: queue.Queue[tuple[int, list[Reading]]] = queue.Queue(
            maxsize=self.options.queue_size
        )
        self._ending = threading.Event()
        self._thread: threading.Thread | None = None
        self._recorder: Any = None
        self._feed: FusionFeed | None = None
        self._sources: SetupSources | None = None
        self._error: BaseException | None = None
        self._clock: Any = None
        # Each counter has one writer thread: *_in the recorder's, *_out the fusion thread's.
        self._samples_in = 0
        self._samples_out = 0
        self._depth_in = 0
        self._depth_out = 0
        self._truth_in = 0
        self._dropped = 0
        self._depth_skipped = 0
        self._max_backlog = 0
        self._behind_logged = False
        self._stale: dict[str, int] = {}  # the fusion thread's
        self._input_lag_ns: dict[str, int] = {}  # the recorder's: newest reading's lag, per topic
        self._arrival_lags: collections.deque[int] = collections.deque(maxlen=ARRIVAL_LAGS_KEPT)
        self._stale_logged = False
        self._max_wait_ns: int | None = None  # the fusion thread's

    # -- control -------------------------------------------------------------------------------
    def stop(self) -> None:
        """End the run cleanly (from another thread or a signal handler)."""
        if self._recorder is not None:
            self._recorder.stop()

    @property
    def sources(self) -> SetupSources | None:
        """Where the setup came from (once the take has started)."""
        return self._sources

    def run(self) -> TrackerReport:
        """Track until the rig's duration is reached, the devices end, or :meth:`stop`.

        Raises
        ------
        HandctlError
            A rig, model or calibration that cannot be used; an error of the fusion thread.
        """
        from handctl.recording.clock import RecordingClock
        from handctl.recording.recorder import Recorder

        self._load_models()
        restore = self._set_torch_threads()
        try:
            self._clock = RecordingClock()
            self._recorder = Recorder(
                self.rig,
                self.out,
                realtime=True,
                overwrite=self.overwrite,
                log=self._log,
                on_batch=self._on_batch,
                on_metadata=self._on_metadata,
                extra_metadata={
                    "live_tracking": {"reorder_window_s": self.options.reorder_window_s}
                },
            )
            t_wall = time.monotonic()
            try:
                recording = self._recorder.run()
            finally:
                t_recorded = time.monotonic()
                self._ending.set()
                if self._thread is not None:
                    self._thread.join()
            wall = time.monotonic() - t_wall
            # The recorder's wall time runs from the take's start; fusion's last work follows.
            take_wall = recording.wall_s + (time.monotonic() - t_recorded)
        finally:
            restore()
        if self._error is not None:
            if self._feed is None and self.out is not None:
                # The setup failed before any device started: the file holds no take.
                self.out.unlink(missing_ok=True)
            raise self._error
        feed = self._feed
        assert feed is not None  # on_metadata ran (or _error is set)
        span = 0.0
        if feed.first_log_ns is not None and feed.last_log_ns is not None:
            span = (feed.last_log_ns - feed.first_log_ns) / _NS
        return TrackerReport(
            duration_s=span,
            wall_s=wall,
            inputs=dict(feed.inputs),
            estimates=dict(feed.estimate_counts),
            latency=LatencyStats.of(feed.latency_s),
            capture_latency=LatencyStats.of(feed.capture_latency_s),
            fusion_busy_s=feed.busy_s,
            dropped=self._dropped,
            depth_skipped=self._depth_skipped,
            truth_dropped=feed.truth_dropped,
            max_backlog=self._max_backlog,
            stale_dropped=dict(self._stale),
            max_lag_s=self.options.max_lag_s,
            take_wall_s=take_wall,
            max_wait_s=None if self._max_wait_ns is None else self._max_wait_ns / _NS,
            arrival_lag=LatencyStats.of(np.asarray(self._arrival_lags, dtype=np.float64) / _NS),
            sources=self._sources,
            recording=recording,
            estimate_list=list(feed.estimates),
        )

    # -- set-up --------------------------------------------------------------------------------
    def _load_models(self) -> None:
        if self.depth_estimator is None:
            from handctl.perception.estimator import DepthPoseEstimator

            self.depth_estimator = DepthPoseEstimator.load(None, device=self.device)

    def _set_torch_threads(self) -> Callable[[], None]:
        n = self.options.torch_threads
        if n is None:
            return lambda: None
        import torch

        previous = torch.get_num_threads()
        torch.set_num_threads(n)
        return lambda: torch.set_num_threads(previous)

    def _on_metadata(self, records: dict[str, dict[str, Any]]) -> None:
        """Recorder callback before the devices start: build the engine, start fusion."""
        from handctl.fusion.engine import FusionEngine, FusionParams
        from handctl.fusion.local import local_params_for
        from handctl.fusion.setup import build_live_setup

        sensor_records = {k: v for k, v in records.items() if k != TRUTH_RECORD}
        try:
            setup, sources = build_live_setup(
                sensor_records,
                self.profile,
                depth_estimator=self.depth_estimator,
                glove_model=self.glove_model,
                glove_model_path=self.glove_model_path,
                device="cuda" if self.device.startswith("cuda") else "cpu",
                params=FusionParams(
                    reorder_window_s=self.options.reorder_window_s,
                    depth_batch=1,
                    depth_thread=True,
                    glove_batch=1,
                    local=local_params_for(self.options.merge),
                ),
            )
        except HandctlError as exc:
            self._fail(exc)
            return
        self._sources = sources
        defaults = sources.defaults_used()
        if defaults:
            self._log(f"tracking with the rig's defaults for {'; '.join(defaults)}")
        self._feed = FusionFeed(
            FusionEngine(setup),
            publisher=self.publisher,
            now_ns=self._clock.now_ns,
            keep_estimates=self.options.keep_estimates,
        )
        self._thread = threading.Thread(target=self._fusion_loop, name="live-fusion", daemon=True)
        self._thread.start()

    def _fail(self, exc: BaseException) -> None:
        if self._error is None:
            self._error = exc
        if self._recorder is not None:
            self._recorder.stop()

    # -- the recorder's side -------------------------------------------------------------------
    def _on_batch(self, batch: Sequence[Reading]) -> None:
        """Recorder callback (writer thread): admit and enqueue; never wait."""
        feed = self._feed
        if feed is None or self._error is not None:
            return
        kept = feed.admit(batch)
        if not kept:
            return
        now = self._clock.now_ns()
        for r in kept:
            self._input_lag_ns[r.topic] = now - r.log_time_ns
            self._arrival_lags.append(now - r.log_time_ns)
        depth = sum(1 for r in kept if r.topic == DEPTH_IMAGE)
        try:
            self._queue.put_nowait((now, kept))
        except queue.Full:
            self._dropped += len(kept)
            return
        self._samples_in += len(kept)
        self._depth_in += depth
        backlog = self._samples_in - self._samples_out
        if backlog > self._max_backlog:
            self._max_backlog = backlog

    # -- the fusion thread ---------------------------------------------------------------------
    def _fusion_loop(self) -> None:
        feed = self._feed
        assert feed is not None
        window = _StatusWindow(self._clock.now_ns())
        next_status = time.monotonic() + self.options.status_interval_s
        try:
            while True:
                readings = self._take_all()
                if not readings and self._ending.is_set():
                    break
                newest = {r.topic: i for i, (_, r) in enumerate(readings)}
                for i, (arrived_ns, reading) in enumerate(readings):
                    self._samples_out += 1
                    if self._shed(reading, arrived_ns, newest=newest[reading.topic] == i):
                        if reading.topic == DEPTH_IMAGE:
                            feed.show(reading)  # seen on /live/depth, not fused
                        continue
                    n_before = len(feed.latency_s)
                    feed.push(reading)
                    window.add(
                        reading, feed.latency_s[n_before:], feed.capture_latency_s[n_before:]
                    )
                if self._dropped and not self._behind_logged:
                    self._log("live fusion is behind: readings are being dropped")
                    self._behind_logged = True
                if self._stale and not self._stale_logged:
                    self._log(
                        "live fusion cannot keep up: readings older than the "
                        f"{self.options.max_lag_s * 1e3:.0f} ms budget are dropped "
                        "(counted on /live/health)"
                    )
                    self._stale_logged = True
                if time.monotonic() >= next_status:
                    next_status = time.monotonic() + self.options.status_interval_s
                    self._status(window, feed)
                    window = _StatusWindow(self._clock.now_ns())
            feed.finish()
        except BaseException as exc:
            self._fail(exc)

    def _take_all(self) -> list[tuple[int, Reading]]:
        """Every reading waiting, with the host time it reached the tracker (after up to 50 ms
        for the first), oldest first: one wait per round, not one per reading, so that a fusion
        thread short of CPU catches up at once."""
        try:
            batches = [self._queue.get(timeout=0.05)]
        except queue.Empty:
            return []
        while True:
            try:
                batches.append(self._queue.get_nowait())
            except queue.Empty:
                return [(arrived, r) for arrived, batch in batches for r in batch]

    def _shed(self, reading: Reading, arrived_ns: int, *, newest: bool) -> bool:
        """Whether to leave ``reading`` out to stay live (counted): older than the budget (but
        the newest reading of a stream that reached the tracker already that late: dropping it
        would silence a late device, not make the output fresher), or a depth frame with a newer
        one waiting, older than ``max_depth_lag_s``, or coming while the network still works on
        the one before (it runs beside the fusion thread; waiting for it would hold every stream
        back)."""
        now = self._clock.now_ns()
        age = now - reading.log_time_ns
        budget = self.options.max_lag_s * _NS
        depth = reading.topic == DEPTH_IMAGE
        if depth:
            self._depth_out += 1
        if age > budget and not (newest and arrived_ns - reading.log_time_ns > budget):
            self._stale[reading.topic] = self._stale.get(reading.topic, 0) + 1
            return True
        if depth and (
            self._depth_in > self._depth_out
            or age > self.options.max_depth_lag_s * _NS
            or (self._feed is not None and self._feed.engine.depth_in_flight)
        ):
            self._depth_skipped += 1
            return True
        wait = now - arrived_ns
        if self._max_wait_ns is None or wait > self._max_wait_ns:
            self._max_wait_ns = wait
        return False

    def _health(self, elapsed_s: float) -> dict[str, Any]:
        """The ``/live/health`` record: what was shed to stay live, and each device's state."""
        devices = {}
        for name, h in (self._recorder.health() if self._recorder is not None else {}).items():
            faults = h.get("faults") or []
            open_fault = faults[-1] if faults and faults[-1].get("next_reading_s") is None else None
            devices[name] = {
                "readings": h.get("readings"),
                "dropped": h.get("dropped"),
                "faults": len(faults),
                "stalled": bool(open_fault and open_fault.get("stall")),
                "fault": None if open_fault is None else open_fault.get("message"),
                "ended": h.get("ended"),
            }
        return {
            "elapsed_s": round(elapsed_s, 3),
            "budget_ms": round(self.options.max_lag_s * 1e3, 3),
            "stale_dropped": dict(sorted(self._stale.items())),
            "depth_skipped": self._depth_skipped,
            "queue_dropped": self._dropped,
            "input_lag_ms": {
                k: round(v * 1e-6, 3) for k, v in sorted(dict(self._input_lag_ns).items())
            },
            "devices": devices,
        }

    def _status(self, window: _StatusWindow, feed: FusionFeed) -> None:
        now = self._clock.now_ns()
        elapsed = 0.0 if feed.first_log_ns is None else (now - feed.first_log_ns) / _NS
        status = TrackerStatus(
            elapsed_s=elapsed,
            rates_hz=window.rates(now),
            latency=LatencyStats.of(window.latency),
            capture_latency=LatencyStats.of(window.capture_latency),
            lag_s=None if window.last_log_ns is None else (now - window.last_log_ns) / _NS,
            backlog=max(0, self._samples_in - self._samples_out),
            dropped=self._dropped,
            depth_skipped=self._depth_skipped,
            stale_dropped=sum(self._stale.values()),
        )
        if self.publisher is not None:
            self.publisher.publish_status(status.as_dict(), now)
            self.publisher.publish_health(self._health(elapsed), now)
        if self._on_status is not None:
            self._on_status(status)


class _StatusWindow:
    """Counts and delays of one status interval."""

    def __init__(self, start_ns: int) -> None:
        self.start_ns = start_ns
        self.counts: dict[str, int] = {}
        self.latency: list[float] = []
        self.capture_latency: list[float] = []
        self.last_log_ns: int | None = None

    def add(self, reading: Reading, latency: list[float], capture: list[float]) -> None:
        self.counts[reading.topic] = self.counts.get(reading.topic, 0) + 1
        self.last_log_ns = int(reading.log_time_ns)
        if latency:
            self.counts["fused"] = self.counts.get("fused", 0) + len(latency)
            self.latency += latency
            self.capture_latency += capture

    def rates(self, now_ns: int) -> dict[str, float]:
        span = max((now_ns - self.start_ns) / _NS, 1e-9)
        return {k: v / span for k, v in sorted(self.counts.items())}
