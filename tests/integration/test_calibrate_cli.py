"""``handctl calibrate`` end to end on recorded takes: the profile, step-wise updates, the
no-leak rule, and the expected failures (one line, exit code, no profile written)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import tomllib

from handctl.calibration.profile import HISTORY_FILE, CalibrationProfile
from handctl.cli.main import main
from handctl.geometry.quaternions import quaternion_angle, quaternion_from_matrix
from handctl.session.strip import strip_truth
from handctl.sim.subject import Subject

from helpers.takes import record

SUBJECT = "ci-subject"
EVERY = "2"  # every other depth frame: half the network time, still hundreds of updates


def calibrate(root: Path, *args: str) -> int:
    return main(["calibrate", *args, "--subject", SUBJECT, "--subjects-dir", str(root), "-q"])


def _deg(R: np.ndarray, R_true: np.ndarray) -> float:
    return math.degrees(
        float(quaternion_angle(quaternion_from_matrix(R), quaternion_from_matrix(R_true)))
    )


def _values(profile: CalibrationProfile) -> dict:
    return {
        k: {n: v for n, v in t.items() if n != "provenance"} for k, t in profile.sections.items()
    }


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory, protocol_take: Path, apriltag_take: Path) -> Path:
    root = tmp_path_factory.mktemp("subjects")
    rc = calibrate(
        root, "all", str(protocol_take), str(apriltag_take), "--min-views", "5", "--every", EVERY
    )
    assert rc == 0
    return root


def test_all_writes_a_profile_close_to_the_truth(calibrated: Path) -> None:
    profile = CalibrationProfile.for_subject(SUBJECT, calibrated)
    assert list(profile.sections) == ["npose", "camera_imu", "segments", "bones"]
    for table in profile.sections.values():
        assert table["provenance"]["sessions"] and table["provenance"]["handctl_version"]
    truth = Subject.from_name(SUBJECT)
    npose = profile.npose()
    # A 24 s take: short N-pose hold, few board views and updates; loose bounds, the accuracy
    # figures come from the held-out benchmark.
    assert _deg(npose.R_Bh_Sh, truth.R_Bh_Sh) < 8.0
    assert _deg(npose.R_Bu_Su, truth.R_Bu_Su) < 8.0
    assert _deg(npose.R_Bf_Sf, truth.R_Bf_Sf) < 8.0
    assert _deg(profile.camera_imu().R_Sh_Sc, truth.R_Sh_Sc) < 1.5
    seg = profile.segments()
    err = np.abs(seg.lengths.as_array() - truth.segments.as_array())
    assert seg.n_updates > 100 and err.mean() < 0.02
    bones = profile.bones()
    assert np.abs(bones.lengths_m - truth.hand.bone_lengths_m.ravel()).mean() < 0.005
    history = (calibrated / SUBJECT / HISTORY_FILE).read_text().splitlines()
    assert len(history) >= 2 and history[0].startswith("update,l1,")
    text = (calibrated / SUBJECT / "calibration.toml").read_text()
    assert tomllib.loads(text)["profile"]["subject"] == SUBJECT


def test_rerunning_one_step_keeps_the_others(
    calibrated: Path, protocol_take: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    before = CalibrationProfile.for_subject(SUBJECT, calibrated)
    assert calibrate(calibrated, "npose", str(protocol_take), "--json") == 0
    printed = json.loads(capsys.readouterr().out)
    after = CalibrationProfile.for_subject(SUBJECT, calibrated)
    assert set(printed) == {"subject", "npose"}
    assert (
        after.sections["npose"]["provenance"]["created_utc"]
        >= before.sections["npose"]["provenance"]["created_utc"]
    )
    for step in ("camera_imu", "segments", "bones"):
        assert after.sections[step] == before.sections[step]
    assert _values(after)["npose"] == _values(before)["npose"]  # same take, same answer


def test_no_truth_needed(
    calibrated: Path, protocol_take: Path, apriltag_take: Path, tmp_path: Path
) -> None:
    """The no-leak rule: the same profile from copies without /truth/* and the truth record."""
    proto = strip_truth(protocol_take, tmp_path / "protocol.mcap")
    april = strip_truth(apriltag_take, tmp_path / "apriltag.mcap")
    root = tmp_path / "subjects"
    rc = calibrate(root, "all", str(proto), str(april), "--min-views", "5", "--every", EVERY)
    assert rc == 0
    ours = _values(CalibrationProfile.for_subject(SUBJECT, root))
    reference = _values(CalibrationProfile.for_subject(SUBJECT, calibrated))
    assert ours == reference


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_bad_input_is_one_line_and_writes_nothing(
    tmp_path: Path, protocol_take: Path, apriltag_take: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "subjects"
    free = record(
        tmp_path / "free.mcap",
        "--scenario",
        "free",
        "--duration",
        "5",
        "--set",
        "devices.depth_camera.enabled=false",
    )
    npose = record(tmp_path / "npose.mcap", "--scenario", "npose", "--duration", "4")
    capsys.readouterr()

    assert calibrate(root, "npose", str(free)) == 5
    assert "still" in _one_line(capsys)
    assert calibrate(root, "camera-imu", str(apriltag_take)) == 5
    line = _one_line(capsys)
    assert "20" in line and "found" in line
    assert calibrate(root, "camera-imu", str(protocol_take)) == 5
    assert "AprilTag" in _one_line(capsys)
    assert calibrate(root, "npose", str(apriltag_take)) == 5
    assert "/imu/upper_arm" in _one_line(capsys)
    # Segments need the mountings first; with them, a take that never shows the hand fails.
    assert calibrate(root, "segments", str(npose)) == 5
    assert "npose" in _one_line(capsys)
    assert not (root / SUBJECT).exists()
    assert calibrate(root, "npose", str(npose)) == 0
    capsys.readouterr()
    assert calibrate(root, "camera-imu", str(apriltag_take), "--min-views", "5") == 0
    capsys.readouterr()
    before = (root / SUBJECT / "calibration.toml").read_text()
    assert calibrate(root, "segments", str(npose)) == 5
    assert "view" in _one_line(capsys)
    assert (root / SUBJECT / "calibration.toml").read_text() == before
    assert calibrate(root, "bones", str(tmp_path / "absent.mcap")) != 0
    assert "not found" in _one_line(capsys)
