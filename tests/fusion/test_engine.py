"""FusionEngine on constructed streams: capture-time ordering, rates, glove-only estimates between
camera frames, camera dropout, batching that changes nothing, truth topics ignored, bad input.

The streams: three static IMUs at 100 Hz, a glove at 60 Hz whose stand-in model turns the first
21 channels into angles, a depth camera at 30 Hz whose stand-in estimator returns the true hand
(forward kinematics of the true angles placed at a known position) encoded in the frame itself.
Log times carry each stream's latency (IMU 2 ms, glove 4 ms, camera 25 ms).
"""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from handctl.body.hand import WRIST_NODES, default_hand_shape, forward_kinematics
from handctl.body.skeleton import SegmentLengths
from handctl.errors import HandctlError, SessionFormatError
from handctl.fusion.engine import (
    FusedEstimate,
    FusionEngine,
    FusionParams,
    FusionSetup,
    StreamLatencies,
)
from handctl.fusion.global_ekf import BodyCalibration, EkfNoise, chain_position_Sc
from handctl.fusion.local import LocalFusionParams
from handctl.perception.confidence import ambiguity
from handctl.session.samples import (
    CameraInfoSample,
    DepthImage,
    GloveSample,
    HandAnglesSample,
    ImuSample,
)
from handctl.session.topics import (
    DEPTH_IMAGE,
    DEPTH_INFO,
    GLOVE_RAW,
    IMU_FOREARM,
    IMU_HEAD,
    IMU_UPPER_ARM,
    TRUTH_HAND_ANGLES,
)

NS = 1_000_000_000
MS = 1_000_000
LAT = {"imu": 2 * MS, "glove": 4 * MS, "camera": 25 * MS}
T0 = 5 * NS
CAL = BodyCalibration(
    SegmentLengths(0.11, 0.19, 0.08, 0.19, 0.32, 0.26),
    np.eye(3),
    np.eye(3),
    np.eye(3),
    np.eye(3),
    np.eye(3),
)
P_CHAIN = chain_position_Sc(np.eye(3), np.eye(3), np.eye(3), CAL)
OFFSET = np.array([0.04, -0.03, 0.02])  # camera hand position = skeleton + this
SHAPE = default_hand_shape()


def true_angles(t_s: float) -> np.ndarray:
    """Smooth finger motion (21,) rad."""
    k = np.arange(21)
    return 0.3 + 0.25 * np.sin(2.0 * t_s + 0.3 * k)


GLOVE_BIAS = 0.08  # the glove model's error, rad


class LinearGlove:
    """Stand-in glove model: angles are the first 21 channels."""

    def __init__(self) -> None:
        self.calls = 0

    def predict(self, readings: Any) -> np.ndarray:
        self.calls += 1
        r = np.asarray(readings, dtype=np.float64)
        return r[:, :21].copy()


class FrameEstimator:
    """Stand-in depth estimator: the frame's first pixels say found (1/0) and the frame index;
    the pose is the true hand at the camera hand position, every joint with alpha 0.9."""

    def __init__(self, times_s: dict[int, float]) -> None:
        self.times_s = times_s
        self.batches: list[int] = []

    def estimate_batch(self, frames: list[np.ndarray], intrinsics: Any) -> list[Any]:
        self.batches.append(len(frames))
        out = []
        for f in frames:
            found, index = bool(f[0, 0]), int(f[0, 1])
            if not found:
                alpha = np.zeros(23)
                out.append(
                    SimpleNamespace(
                        found=False,
                        joints_Sc=np.full((23, 3), np.nan),
                        alpha=alpha,
                        ambiguity=ambiguity(alpha),
                    )
                )
                continue
            joints = forward_kinematics(true_angles(self.times_s[index]), SHAPE)
            joints = joints + (P_CHAIN + OFFSET)
            alpha = np.full(23, 0.9)
            out.append(
                SimpleNamespace(
                    found=True, joints_Sc=joints, alpha=alpha, ambiguity=ambiguity(alpha)
                )
            )
        return out


def streams(
    duration_s: float = 2.0, dropout: tuple[float, float] | None = None
) -> tuple[list[tuple[str, Any, int]], dict[int, float]]:
    """Samples of all streams, (topic, sample, log_time_ns) in log-time order."""
    events: list[tuple[int, int, str, Any]] = []
    q = np.array([1.0, 0.0, 0.0, 0.0])
    for i in range(int(duration_s * 100)):
        t = T0 + i * 10 * MS
        for topic in (IMU_HEAD, IMU_UPPER_ARM, IMU_FOREARM):
            events.append(
                (t + LAT["imu"], 0, topic, ImuSample(t, "S", q, np.zeros(3), np.zeros(3)))
            )
    for i in range(int(duration_s * 60)):
        t = T0 + round(i * NS / 60)
        ch = np.zeros(44)
        ch[:21] = true_angles((t - T0) / NS) + GLOVE_BIAS
        events.append((t + LAT["glove"], 1, GLOVE_RAW, GloveSample(t, "glove", i, ch)))
    times: dict[int, float] = {}
    K = np.array([[300.0, 0, 2.0], [0, 300.0, 2.0], [0, 0, 1.0]])
    for i in range(int(duration_s * 30)):
        t = T0 + round(i * NS / 30)
        t_s = (t - T0) / NS
        times[i] = t_s
        seen = dropout is None or not (dropout[0] <= t_s < dropout[1])
        img = np.zeros((4, 4), dtype=np.uint16)
        img[0, 0], img[0, 1] = int(seen), i
        log = t + LAT["camera"]
        events.append((log, 2, DEPTH_IMAGE, DepthImage(t, "cam", img)))
        events.append((log, 3, DEPTH_INFO, CameraInfoSample(t, "cam", 4, 4, K, np.zeros(5))))
    events.sort(key=lambda e: (e[0], e[1]))
    return [(topic, sample, log) for log, _, topic, sample in events], times


def run(
    samples: list[tuple[str, Any, int]], setup: FusionSetup, *, flush: bool = True
) -> list[FusedEstimate]:
    engine = FusionEngine(setup)
    out: list[FusedEstimate] = []
    for topic, sample, log in samples:
        out += engine.push(topic, sample, log)
    if flush:
        out += engine.flush()
    return out


def make_setup(times: dict[int, float], **params: Any) -> FusionSetup:
    # The paper's α rule, which these constructed streams (depth right, glove biased) test;
    # the shipped error model would weigh them by the training subjects' statistics instead.
    params.setdefault("local", LocalFusionParams())
    return FusionSetup(
        calibration=CAL,
        hand_shape=SHAPE,
        glove_model=LinearGlove(),
        depth_estimator=FrameEstimator(times),
        params=FusionParams(**params),
    )


def test_estimates_come_in_capture_order_at_each_stream_rate() -> None:
    samples, times = streams()
    out = run(samples, make_setup(times))
    t = np.array([e.t_ns for e in out])
    assert np.all(np.diff(t) >= 0)
    cams = [e for e in out if e.kind == "camera"]
    gloves = [e for e in out if e.kind == "glove"]
    # Every frame and reading after the filter's start (the first IMU sample) gives one.
    assert len(cams) == 60 and len(gloves) == 120
    # Capture times: log time less the stream's latency (the default latencies are these).
    cam_capture = sorted(s.stamp_ns for topic, s, _ in samples if topic == DEPTH_IMAGE)
    assert [e.t_ns for e in cams] == cam_capture
    glove_capture = sorted(s.stamp_ns for topic, s, _ in samples if topic == GLOVE_RAW)
    assert [e.t_ns for e in gloves] == glove_capture


def test_glove_only_between_frames_and_merged_at_frames() -> None:
    samples, times = streams()
    out = run(samples, make_setup(times))
    for e in out:
        truth = true_angles((e.t_ns - T0) / NS)
        if e.kind == "glove":
            assert e.hand_mode == "glove_only" and not e.alpha.any()
            np.testing.assert_allclose(e.angles, truth + GLOVE_BIAS, atol=1e-12)
        else:
            assert e.hand_mode == "merged" and np.all(e.alpha == 0.9)
            # The glove pose is interpolated at the frame's capture time: its error is the bias
            # plus the interpolation error of a smooth curve between 60 Hz readings.
            assert np.max(np.abs(e.glove_angles - truth - GLOVE_BIAS)) < 2e-3
            # The depth pose is right, the glove is biased: merged lies between, near depth.
            err_m = np.abs(e.angles - truth).mean()
            assert err_m < 0.5 * GLOVE_BIAS
            np.testing.assert_allclose(e.camera_p_Sc, P_CHAIN + OFFSET, atol=1e-9)
            np.testing.assert_allclose(
                e.joints_Sc[list(WRIST_NODES)].mean(axis=0), P_CHAIN + OFFSET, atol=5e-3
            )


def test_camera_dropout_keeps_the_learned_offset_and_reacquires_smoothly() -> None:
    samples, times = streams(3.0, dropout=(1.0, 2.0))
    out = run(samples, make_setup(times))
    target = P_CHAIN + OFFSET
    cams = [e for e in out if e.kind == "camera"]
    in_gap = [e for e in cams if 1.0 <= (e.t_ns - T0) / NS < 2.0]
    assert in_gap and all(e.hand_mode == "glove_only" and e.camera_accepted is None for e in in_gap)
    assert all(not e.alpha.any() for e in in_gap)
    before = [e for e in out if 0.9 <= (e.t_ns - T0) / NS < 1.0]
    during = [e for e in out if 1.0 <= (e.t_ns - T0) / NS < 2.0]
    # The camera pulled the fused position from the skeleton onto the camera's...
    assert np.linalg.norm(cams[0].camera_correction_Sc) > 0.04
    assert all(np.linalg.norm(e.p_Sc - target) < 0.01 for e in before)
    # ...and out of view the skeleton's learned error fades slowly (tau 20 s), not at once.
    assert all(np.linalg.norm(e.p_Sc - target) < 0.01 for e in during)
    back = next(e for e in cams if (e.t_ns - T0) / NS >= 2.0)
    assert back.camera_accepted and np.linalg.norm(back.camera_correction_Sc) < 0.01
    # Glove-only estimates in the gap are placed at the fused position.
    for e in during:
        np.testing.assert_allclose(e.joints_Sc[list(WRIST_NODES)].mean(axis=0), e.p_Sc, atol=1e-9)


def test_estimates_carry_the_filters_heading_biases() -> None:
    """Every estimate carries the EKF's three heading biases at its time: learnt from the
    camera's offset with the default filter (so they move), zero with the paper's."""
    samples, times = streams()
    out = run(samples, make_setup(times))
    h = np.stack([e.heading_bias_rad for e in out])
    assert h.shape == (len(out), 3) and np.isfinite(h).all()
    assert np.abs(h[-1]).max() > 1e-4 and np.abs(np.diff(h, axis=0)).max() > 0
    paper = replace(
        make_setup(times),
        noise=EkfNoise(heading_bias_initial_std_rad=0, heading_bias_random_walk_rad_per_sqrt_s=0),
    )
    assert all(not e.heading_bias_rad.any() for e in run(samples, paper))


def _as_array(out: list[FusedEstimate]) -> np.ndarray:
    return np.array([[e.t_ns, *e.p_Sc, *e.angles, *e.joints_Sc.ravel()] for e in out])


def test_batching_changes_when_not_what() -> None:
    samples, times = streams()
    live = make_setup(times, depth_batch=1, glove_batch=1)
    replay = make_setup(times, depth_batch=16, glove_batch=32)
    a = run(samples, live)
    b = run(samples, replay)
    np.testing.assert_array_equal(_as_array(a), _as_array(b))
    assert set(live.depth_estimator.batches) == {1}
    assert max(replay.depth_estimator.batches) == 16
    # Live: each push returns what completed; nothing waits beyond the reorder window.
    engine = FusionEngine(make_setup(times, depth_batch=1, glove_batch=1))
    last_log = None
    for topic, sample, log in samples:
        for e in engine.push(topic, sample, log):
            assert log - e.t_ns <= 0.05 * NS + 20 * MS  # window plus a glove period
        last_log = log
    assert last_log is not None


def test_truth_topics_are_ignored() -> None:
    samples, times = streams(1.0)
    rng = np.random.default_rng(0)
    noisy = list(samples)
    for topic, _, log in samples:
        if topic == GLOVE_RAW:
            noisy.append(
                (TRUTH_HAND_ANGLES, HandAnglesSample(log, "hand", rng.normal(size=21)), log)
            )
    noisy.sort(key=lambda x: x[2])
    setup = make_setup(times)
    engine = FusionEngine(setup)
    b = []
    for topic, sample, log in noisy:
        b += engine.push(topic, sample, log)
    b += engine.flush()
    assert engine.counts["ignored"] == 60
    np.testing.assert_array_equal(_as_array(run(samples, make_setup(times))), _as_array(b))


def test_other_latencies_shift_capture_times() -> None:
    samples, times = streams(1.0)
    setup = make_setup(times, latencies=StreamLatencies(imu_s=0.002, glove_s=0.004, camera_s=0.03))
    cams = [e for e in run(samples, setup) if e.kind == "camera"]
    stamps = sorted(s.stamp_ns for topic, s, _ in samples if topic == DEPTH_IMAGE)
    # The first frame, now captured before the first IMU sample, has no estimate.
    assert [e.t_ns for e in cams] == [t - 5 * MS for t in stamps if t - 5 * MS >= T0]


def test_bad_input_is_a_clear_error() -> None:
    samples, times = streams(0.5)
    engine = FusionEngine(make_setup(times))
    with pytest.raises(SessionFormatError, match="ImuSample"):
        engine.push(IMU_HEAD, GloveSample(1, "g", 0, np.zeros(44)), 1)
    with pytest.raises(TypeError, match="integer"):
        engine.push(IMU_HEAD, samples[0][1], 1.5)  # type: ignore[arg-type]
    no_info = [s for s in samples if s[0] != DEPTH_INFO]
    with pytest.raises(HandctlError, match="intrinsics"):
        run(no_info, make_setup(times))
    with pytest.raises(TypeError, match="FusionSetup"):
        FusionEngine("setup")  # type: ignore[arg-type]
    with pytest.raises(HandctlError, match="depth_batch"):
        FusionParams(depth_batch=0)
    with pytest.raises(TypeError, match="glove_model"):
        replace(make_setup(times), glove_model=object())
