"""A replay with batches runs the networks in the engine's helper thread: the estimates are the
same however far the helper falls behind the caller (the queue is drained as if each batch had
run at once), and an error in a network surfaces from the replay."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from handctl.cli.main import main
from handctl.errors import HandctlError
from handctl.evaluation.fusion import replay_fusion
from handctl.fusion.engine import FusionParams
from handctl.fusion.setup import build_setup


class NearestBlob:
    """The default hand at the centre of the pixels nearer than 0.7 m (alpha 0.6); ``delay_s``
    per call, so that the engine's caller outruns its helper thread."""

    def __init__(self, delay_s: float = 0.0, fail_after: int | None = None) -> None:
        self.delay_s = delay_s
        self.fail_after = fail_after
        self.calls = 0

    def estimate_batch(self, frames: list[np.ndarray], intrinsics: Any) -> list[Any]:
        from handctl.body.hand import default_hand_shape, forward_kinematics
        from handctl.perception.confidence import ambiguity

        self.calls += 1
        if self.fail_after is not None and self.calls > self.fail_after:
            raise HandctlError("the stand-in network failed")
        time.sleep(self.delay_s)
        hand = forward_kinematics(np.full(21, 0.3), default_hand_shape())
        out = []
        for depth in frames:
            near = (depth > 100) & (depth < 700)
            if near.sum() < 300:
                a = np.zeros(23)
                joints = np.full((23, 3), np.nan)
                out.append(
                    SimpleNamespace(found=False, joints_Sc=joints, alpha=a, ambiguity=ambiguity(a))
                )
                continue
            v, u = np.nonzero(near)
            z = depth[v, u].mean() / 1000.0
            c = np.array(
                [
                    (u.mean() - intrinsics.cx) * z / intrinsics.fx,
                    (v.mean() - intrinsics.cy) * z / intrinsics.fy,
                    z,
                ]
            )
            a = np.full(23, 0.6)
            out.append(
                SimpleNamespace(found=True, joints_Sc=hand + c, alpha=a, ambiguity=ambiguity(a))
            )
        return out


class SlowLinearGlove:
    """Angles = 0.02 x the first 21 channels, after ``delay_s``."""

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s = delay_s

    def predict(self, readings: Any) -> np.ndarray:
        time.sleep(self.delay_s)
        return 0.02 * np.asarray(readings, dtype=np.float64)[:, :21]


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("take") / "protocol.mcap"
    args = ["record", "--quiet", "--scenario", "protocol", "--subject", "ci-threads"]
    assert main([*args, "--duration", "6", "--seed", "4", "--out", str(path)]) == 0
    return path


def _replay(
    take: Path,
    estimator: Any,
    glove: Any,
    depth_batch: int,
    glove_batch: int,
    depth_thread: bool = False,
) -> Any:
    params = FusionParams(
        depth_batch=depth_batch, glove_batch=glove_batch, depth_thread=depth_thread
    )
    setup, _ = build_setup(take, None, depth_estimator=estimator, glove_model=glove, params=params)
    return replay_fusion(take, setup)


def _table(replay: Any) -> np.ndarray:
    return np.array(
        [
            [e.t_ns, *e.p_Sc, *e.angles, *e.joints_Sc.ravel(), *e.alpha, e.depth_found]
            for e in replay.estimates
        ]
    )


def test_estimates_do_not_depend_on_how_fast_the_helper_thread_is(take: Path) -> None:
    fast = _replay(take, NearestBlob(), SlowLinearGlove(), 16, 32)
    a = _table(fast)
    assert len(a) > 400 and np.isfinite(a[:, 1:4]).all()
    # Hands were found and fused: the comparison covers the camera path.
    assert a[:, -1].sum() >= 10
    for depth_delay, glove_delay in ((0.03, 0.0), (0.0, 0.02)):
        slow = _replay(take, NearestBlob(delay_s=depth_delay), SlowLinearGlove(glove_delay), 16, 32)
        np.testing.assert_array_equal(_table(slow), a)
        assert slow.counts == fast.counts
    # The live path (everything in the caller's thread) runs too.
    live = _replay(take, NearestBlob(), SlowLinearGlove(), 1, 1)
    assert len(live.estimates) == len(fast.estimates)
    # The live tracker's path: each frame's network call in the helper thread, slower than the
    # frame interval here: the same estimates as every call at once.
    threaded = _replay(take, NearestBlob(delay_s=0.04), SlowLinearGlove(), 1, 1, True)
    np.testing.assert_array_equal(_table(threaded), _table(live))


def test_depth_in_flight_while_a_frame_is_estimated(take: Path) -> None:
    from handctl.fusion.engine import FusionEngine
    from handctl.session.reader import SessionReader
    from handctl.session.topics import DEPTH_IMAGE, DEPTH_INFO

    params = FusionParams(depth_batch=1, glove_batch=1, depth_thread=True)
    estimator = NearestBlob(delay_s=0.5)
    setup, _ = build_setup(
        take, None, depth_estimator=estimator, glove_model=SlowLinearGlove(), params=params
    )
    engine = FusionEngine(setup)
    before = []
    with SessionReader(take) as reader:
        samples = reader.samples()
        for sample in samples:
            engine.push(sample.topic, sample.value, sample.log_time_ns)
            if sample.topic == DEPTH_IMAGE:
                break
            before.append(engine.depth_in_flight)
        assert before and not any(before)  # nothing handed to the network yet
        assert engine.depth_in_flight  # the frame waits for its camera_info
        for sample in samples:
            engine.push(sample.topic, sample.value, sample.log_time_ns)
            if sample.topic == DEPTH_INFO:
                break
    # The frame's call sleeps 0.5 s in the helper thread: the engine says so meanwhile, and
    # its caller goes on.
    assert engine.depth_in_flight
    time.sleep(0.8)
    assert not engine.depth_in_flight and estimator.calls == 1
    engine.flush()


def test_a_failing_network_fails_the_replay(take: Path) -> None:
    with pytest.raises(HandctlError, match="stand-in network failed"):
        _replay(take, NearestBlob(fail_after=2), SlowLinearGlove(), 16, 32)
