"""The no-leak rule for live tracking: the tracker's output is the same with or without the
simulated take's ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from handctl.config.rig import load_rig
from handctl.devices.base import Reading
from handctl.fusion.engine import FusionEngine, FusionParams
from handctl.fusion.setup import build_live_setup
from handctl.live.tracker import FusionFeed
from handctl.recording.recorder import Recorder
from handctl.session.reader import SessionReader
from handctl.session.strip import strip_truth


@pytest.fixture(scope="module")
def takes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("live_noleak")
    rig = load_rig(None, ["recorder.duration_s=2.0", "sim.scenario='free'", "sim.seed=3"])
    full = folder / "full.mcap"
    Recorder(rig, full).run()
    return full, strip_truth(full, folder / "stripped.mcap")


def _records(path: Path) -> dict[str, dict[str, Any]]:
    with SessionReader(path) as reader:
        return {name: reader.json_metadata(name) for name in reader.metadata()}


def _track(path: Path, records: dict[str, dict[str, Any]], estimator: Any) -> list[Any]:
    setup, _ = build_live_setup(
        records,
        None,
        depth_estimator=estimator,
        params=FusionParams(depth_batch=1, glove_batch=1),
    )
    feed = FusionFeed(FusionEngine(setup), keep_estimates=True)
    with SessionReader(path) as reader:
        for s in reader.samples():
            for reading in feed.admit([Reading(s.topic, s.value, s.log_time_ns)]):
                feed.push(reading)
    feed.finish()
    return feed.estimates


@pytest.fixture()
def one_torch_thread() -> Any:
    """As the live tracker runs (TrackerOptions.torch_threads): two threads on two busy cores
    make the small networks many times slower."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.mark.usefixtures("one_torch_thread")
def test_tracking_output_is_identical_without_truth(takes: tuple[Path, Path]) -> None:
    from handctl.perception.estimator import DepthPoseEstimator

    full, stripped = takes
    estimator = DepthPoseEstimator.load(None)
    records = _records(full)
    assert "truth" in records
    # The full take with a poisoned truth record, against the stripped take without any.
    poisoned = {**records, "truth": {"hand_bones_m": [1e3] * 20, "q_G_Bt": [0.0, 1.0, 0.0, 0.0]}}
    with_truth = _track(full, {k: v for k, v in poisoned.items() if k != "truth"}, estimator)
    without = _track(stripped, _records(stripped), estimator)
    assert len(with_truth) == len(without) > 100
    assert {e.kind for e in without} == {"camera", "glove"}
    for a, b in zip(with_truth, without, strict=True):
        assert (a.t_ns, a.kind, a.hand_mode) == (b.t_ns, b.kind, b.hand_mode)
        np.testing.assert_array_equal(a.joints_Sc, b.joints_Sc)
        np.testing.assert_array_equal(a.p_G, b.p_G)
        np.testing.assert_array_equal(a.alpha, b.alpha)


def test_admit_drops_every_truth_topic() -> None:
    class _Engine:
        class setup:  # noqa: N801 - stands in for FusionSetup's attributes
            class params:  # noqa: N801
                class latencies:  # noqa: N801
                    glove_s, camera_s = 0.004, 0.025

            class calibration:  # noqa: N801
                R_Sh_Sc = np.eye(3)

    feed = FusionFeed(_Engine())  # type: ignore[arg-type]
    batch = [
        Reading("/truth/hand/joints", None, 1),
        Reading("/truth", None, 2),
        Reading("/imu/head", None, 3),
        Reading("/truthful", None, 4),
    ]
    kept = feed.admit(batch)
    assert [r.topic for r in kept] == ["/imu/head", "/truthful"]
    assert feed.truth_dropped == 2
