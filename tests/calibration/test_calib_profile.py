"""The subject profile: atomic writes, step-wise updates, strict reading."""

from __future__ import annotations

from pathlib import Path

import pytest

from handctl.calibration.profile import (
    PROFILE_FILE,
    CalibrationProfile,
    check_subject_name,
    provenance,
)
from handctl.errors import CalibrationError, ConfigError

NPOSE = {"q_Bh_Sh": [1.0, 0.0, 0.0, 0.0], "std_deg": {"head": 1.5}}
BONES = {"lengths_m": [0.03, 0.02], "names": ["a", "b"]}


def test_round_trip_and_step_updates(tmp_path: Path) -> None:
    p = CalibrationProfile("s-01").with_sections(
        {"npose": {**NPOSE, "provenance": provenance([tmp_path / "x.mcap"])}}
    )
    path = p.save(tmp_path)
    assert path == tmp_path / "s-01" / PROFILE_FILE
    back = CalibrationProfile.for_subject("s-01", tmp_path)
    assert back.sections == p.sections
    assert back.section("npose")["provenance"]["sessions"] == [str((tmp_path / "x.mcap").resolve())]
    # Updating one step keeps the others.
    both = back.with_sections({"bones": BONES})
    both.save(tmp_path)
    again = CalibrationProfile.for_subject("s-01", tmp_path)
    assert again.has("npose") and again.section("bones") == BONES
    replaced = again.with_sections({"npose": {"q_Bh_Sh": [0.0, 1.0, 0.0, 0.0]}})
    assert replaced.section("npose") == {"q_Bh_Sh": [0.0, 1.0, 0.0, 0.0]}
    assert replaced.section("bones") == BONES
    assert list(replaced.sections) == ["npose", "bones"]


def test_missing_and_bad_profiles(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="handctl calibrate all"):
        CalibrationProfile.for_subject("nobody", tmp_path)
    assert CalibrationProfile.for_subject("nobody", tmp_path, missing_ok=True).sections == {}
    with pytest.raises(CalibrationError, match="calibrate camera-imu"):
        CalibrationProfile("a").section("camera_imu")
    folder = tmp_path / "bad"
    folder.mkdir()
    (folder / PROFILE_FILE).write_text('[profile]\nsubject = "bad"\nformat = 99\n')
    with pytest.raises(ConfigError, match="format 99"):
        CalibrationProfile.for_subject("bad", tmp_path)
    (folder / PROFILE_FILE).write_text('[profile]\nsubject = "bad"\nformat = 1\n[nposee]\n')
    with pytest.raises(ConfigError, match="nposee"):
        CalibrationProfile.for_subject("bad", tmp_path)
    (folder / PROFILE_FILE).write_text('[profile]\nsubject = "other"\nformat = 1\n')
    with pytest.raises(ConfigError, match="not 'bad'"):
        CalibrationProfile.for_subject("bad", tmp_path)
    (folder / PROFILE_FILE).write_text("not toml [")
    with pytest.raises(ConfigError, match="invalid TOML"):
        CalibrationProfile.for_subject("bad", tmp_path)


@pytest.mark.parametrize("name", ["", "../x", "a/b", ".hidden", "x" * 65, "sp ace"])
def test_unsafe_subject_names_are_refused(name: str) -> None:
    with pytest.raises(ConfigError, match="subject name"):
        check_subject_name(name)
