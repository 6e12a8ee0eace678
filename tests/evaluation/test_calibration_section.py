"""The ``calibration`` section: profile against truth, and the segment convergence plot."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from handctl.body.skeleton import SEGMENT_NAMES
from handctl.evaluation.calibration import (
    calibration_section,
    plot_segment_convergence,
    read_segment_history,
)
from handctl.geometry.quaternions import quaternion_from_rotvec

TRUE_SEG = dict(zip(SEGMENT_NAMES, [0.15, 0.12, 0.1, 0.2, 0.3, 0.25], strict=True))
TRUTH = {
    "q_Bh_Sh": [1.0, 0.0, 0.0, 0.0],
    "q_Bu_Su": quaternion_from_rotvec([0.0, 0.0, 0.3]).tolist(),
    "q_Bf_Sf": [0.0, 1.0, 0.0, 0.0],
    "q_Sh_Sc": [1.0, 0.0, 0.0, 0.0],
    "segments_m": TRUE_SEG,
    "bone_lengths_m": [0.04, 0.03, 0.02],
}


def test_errors_against_truth() -> None:
    deltas = [0.01, -0.002, 0, 0, 0.003, 0]
    est_seg = {k: v + d for (k, v), d in zip(TRUE_SEG.items(), deltas, strict=True)}
    profile = {
        "npose": {
            "q_Bh_Sh": quaternion_from_rotvec([math.radians(2.0), 0, 0]).tolist(),
            "q_Bu_Su": quaternion_from_rotvec([0.0, 0.0, 0.3]).tolist(),
            # -q is the same rotation: 0 degrees.
            "q_Bf_Sf": [0.0, -1.0, 0.0, 0.0],
        },
        "camera_imu": {"q_Sh_Sc": quaternion_from_rotvec([0, math.radians(0.4), 0]).tolist()},
        "segments": {"lengths_m": est_seg, "updates": 1000},
        "bones": {"lengths_m": [0.041, 0.028, 0.02], "names": ["a", "b", "c"]},
    }
    manual = {k: v + 0.02 for k, v in TRUE_SEG.items()}
    s = calibration_section(profile, TRUTH, manual_segments_m=manual)
    assert s["truth"] == "present" and s["missing"] == []
    assert s["npose_deg"]["head"] == pytest.approx(2.0)
    assert s["npose_deg"]["upper_arm"] == pytest.approx(0.0, abs=1e-6)
    assert s["npose_deg"]["forearm"] == pytest.approx(0.0, abs=1e-6)
    assert s["npose_deg"]["max"] == pytest.approx(2.0)
    assert s["camera_imu_deg"] == pytest.approx(0.4)
    assert s["segments_m"]["l1"] == pytest.approx(0.01)
    assert s["segments_m"]["mean_abs"] == pytest.approx(0.015 / 6)
    assert s["segments_m"]["max_abs"] == pytest.approx(0.01)
    assert s["segments_manual_m"]["mean_abs"] == pytest.approx(0.02)
    assert s["bones_mm"]["mean_abs"] == pytest.approx(1.0)
    assert s["bones_mm"]["names"] == ["a", "b", "c"]


def test_partial_profile_and_no_truth() -> None:
    s = calibration_section({"bones": {"lengths_m": [0.04, 0.03, 0.02]}}, None)
    assert s["truth"] == "absent" and s["steps"] == ["bones"]
    assert "bones_mm" not in s and set(s["missing"]) == {"npose", "camera_imu", "segments"}
    s = calibration_section({"bones": {"lengths_m": [0.04]}}, TRUTH)
    assert "error" in s["bones_mm"]


def test_history_round_trip_and_plot(tmp_path: Path) -> None:
    path = tmp_path / "segment_filter.csv"
    k = np.arange(1, 51)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["update", *SEGMENT_NAMES, *(f"std_{n}" for n in SEGMENT_NAMES)])
        for i in k:
            w.writerow([i, *[0.1 + 0.01 / i] * 6, *[0.02 / math.sqrt(i)] * 6])
    h = read_segment_history(path)
    assert h is not None and h["mean"].shape == (50, 6) and h["update"][-1] == 50
    png = plot_segment_convergence(h, tmp_path / "plots" / "c.png", truth_m=TRUE_SEG)
    assert png.stat().st_size > 10_000
    path.write_text("garbage\n")
    assert read_segment_history(path) is None
    assert read_segment_history(tmp_path / "absent.csv") is None
