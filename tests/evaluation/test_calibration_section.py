"""The ``calibration`` section: profile against truth, and the segment convergence plot."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import default_hand_shape
from handctl.body.skeleton import SEGMENT_NAMES, SegmentLengths
from handctl.calibration.bones import BONE_NAMES, BoneCalibration
from handctl.calibration.camera_imu import CameraImuCalibration
from handctl.calibration.npose import NposeCalibration, StillWindow
from handctl.calibration.profile import CalibrationProfile
from handctl.calibration.segments import SegmentCalibration, SegmentPrior
from handctl.evaluation.calibration import (
    calibration_section,
    plot_segment_convergence,
    read_segment_history,
)
from handctl.geometry.quaternions import matrix_from_quaternion, quaternion_from_rotvec

TRUE_SEG = dict(zip(SEGMENT_NAMES, [0.15, 0.12, 0.1, 0.2, 0.3, 0.25], strict=True))
TRUE_BONES = np.linspace(0.02, 0.05, len(BONE_NAMES))
TRUTH = {
    "q_Bh_Sh": [1.0, 0.0, 0.0, 0.0],
    "q_Bu_Su": quaternion_from_rotvec([0.0, 0.0, 0.3]).tolist(),
    "q_Bf_Sf": [0.0, 1.0, 0.0, 0.0],
    "q_Sh_Sc": [1.0, 0.0, 0.0, 0.0],
    "segments_m": TRUE_SEG,
    "bone_lengths_m": TRUE_BONES.tolist(),
}


def _R(rotvec: list[float]) -> np.ndarray:
    return matrix_from_quaternion(quaternion_from_rotvec(rotvec))


def _profile(folder: Path, seg_delta: np.ndarray, bone_delta_m: np.ndarray) -> CalibrationProfile:
    locs = ("head", "upper_arm", "forearm")
    npose = NposeCalibration(
        R_B_S={
            "head": _R([math.radians(2.0), 0.0, 0.0]),
            "upper_arm": _R([0.0, 0.0, 0.3]),
            "forearm": _R([math.pi, 0.0, 0.0]),
        },
        std_deg=dict.fromkeys(locs, 3.0),
        window=StillWindow(0, 10**9, 1.0, 0.01),
        n_samples=dict.fromkeys(locs, 100),
        spread_deg=dict.fromkeys(locs, 0.5),
    )
    cam = CameraImuCalibration(
        R_Sh_Sc=_R([0.0, math.radians(0.4), 0.0]),
        std_deg=0.1,
        views_used=24,
        residual_deg=np.zeros(24),
        method="hand-eye",
    )
    est = np.array(list(TRUE_SEG.values())) + seg_delta
    prior = SegmentPrior(SegmentLengths.from_array(est), np.full(6, 0.03), "population")
    seg = SegmentCalibration(
        lengths=SegmentLengths.from_array(est),
        std_m=np.full(6, 0.002),
        covariance=np.eye(6) * 4e-6,
        n_updates=1000,
        n_gated=3,
        n_measurements=1003,
        n_available=1100,
        lag_s=0.023,
        prior=prior,
        max_updates=1000,
        updates=np.array([0, 1000]),
        mean_history=np.stack([est, est]),
        std_history=np.full((2, 6), 0.002),
    )
    lengths = TRUE_BONES + bone_delta_m
    n = len(BONE_NAMES)
    bones = BoneCalibration(
        lengths_m=lengths,
        std_m=np.full(n, 1e-4),
        frames_used=np.full(n, 50),
        frames_seen=np.full(n, 60),
        bone_names=BONE_NAMES,
        shape=default_hand_shape().with_bone_lengths(lengths.reshape(5, 3)),
        palm_estimated=False,
        palm_frames=0,
        frames_total=300,
        min_alpha=0.6,
    )
    tables = {"npose": npose, "camera_imu": cam, "segments": seg, "bones": bones}
    profile = CalibrationProfile("s1").with_sections({k: v.to_dict() for k, v in tables.items()})
    # Through TOML and back, as eval reads it.
    return CalibrationProfile.load(profile.save(folder))


def test_errors_against_truth(tmp_path: Path) -> None:
    seg_delta = np.array([0.01, -0.002, 0, 0, 0.003, 0])
    bone_delta = np.zeros(len(BONE_NAMES))
    bone_delta[:3] = [0.001, -0.002, 0.003]
    manual = {k: v + 0.02 for k, v in TRUE_SEG.items()}
    s = calibration_section(
        _profile(tmp_path, seg_delta, bone_delta), TRUTH, manual_segments_m=manual
    )
    assert s["truth"] == "present" and s["missing"] == [] and "errors" not in s
    assert s["npose_deg"]["head"] == pytest.approx(2.0)
    assert s["npose_deg"]["upper_arm"] == pytest.approx(0.0, abs=1e-5)
    # R(pi about x) is the truth's q = (0, 1, 0, 0) whatever its sign: 0 degrees.
    assert s["npose_deg"]["forearm"] == pytest.approx(0.0, abs=1e-5)
    assert s["npose_deg"]["max"] == pytest.approx(2.0)
    assert s["camera_imu_deg"] == pytest.approx(0.4)
    assert s["segments_m"]["l1"] == pytest.approx(0.01)
    assert s["segments_m"]["mean_abs"] == pytest.approx(0.015 / 6)
    assert s["segments_m"]["max_abs"] == pytest.approx(0.01)
    assert s["segments_m"]["updates"] == 1000
    assert s["segments_manual_m"]["mean_abs"] == pytest.approx(0.02)
    assert s["bones_mm"]["mean_abs"] == pytest.approx(6.0 / len(BONE_NAMES))
    assert s["bones_mm"]["per_bone"][BONE_NAMES[1]] == pytest.approx(-2.0)


def test_partial_profile_no_truth_and_broken_tables(tmp_path: Path) -> None:
    full = _profile(tmp_path, np.zeros(6), np.zeros(len(BONE_NAMES)))
    only_bones = CalibrationProfile("s1", {"bones": full.sections["bones"]})
    s = calibration_section(only_bones, None)
    assert s["truth"] == "absent" and s["steps"] == ["bones"]
    assert "bones_mm" not in s and set(s["missing"]) == {"npose", "camera_imu", "segments"}
    broken = CalibrationProfile("s1", {"camera_imu": {"q_Sh_Sc": "not a quaternion"}})
    s = calibration_section(broken, TRUTH)
    assert "camera_imu" in s["errors"] and "camera_imu_deg" not in s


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
