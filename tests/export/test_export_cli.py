"""``handctl export`` on bad input: one line on stderr, a non-zero status, no file left behind,
the input untouched; the default output names; a profile that does not fit the fused joints."""

from __future__ import annotations

from pathlib import Path

import pytest

from handctl.cli.main import main


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], match: str) -> None:
    capsys.readouterr()
    assert main(argv) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and match in err[0], err


def test_default_outputs_sit_beside_the_fused_take(fused_dir: Path, tmp_path: Path) -> None:
    import shutil

    folder = tmp_path / "session"
    shutil.copytree(fused_dir, folder, ignore=shutil.ignore_patterns("plots", "*.html"))
    assert main(["export", str(folder), "--format", "gltf", "-q"]) == 0
    assert (folder / "fused.glb").is_file()
    assert main(["export", str(folder / "fused.mcap"), "--format", "csv", "-q"]) == 0
    assert (folder / "fused.csv").is_file()
    assert not list(folder.glob(".*partial"))


def test_bad_input_is_one_line(
    fused_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fused = fused_dir / "fused.mcap"
    size = fused.stat().st_size
    out = str(tmp_path / "x.bvh")
    _fails(["export", str(tmp_path / "nothing"), "-f", "bvh", "--out", out], capsys, "no such")
    _fails(["export", str(tmp_path), "-f", "bvh", "--out", out], capsys, "holds no fused.mcap")
    _fails(["export", str(fused_dir), "-f", "fbx", "--out", out], capsys, "unknown export format")
    _fails(["export", str(fused_dir), "--out", str(tmp_path / "x.txt")], capsys, "give --format")
    _fails(["export", str(fused_dir), "-f", "csv", "--fps", "30", "--out", out], capsys, "BVH only")
    _fails(["export", str(fused_dir), "-f", "bvh", "--fps", "-1", "--out", out], capsys, "--fps")
    _fails(
        ["export", str(fused_dir), "-f", "csv", "--out", str(fused)], capsys, "fused take itself"
    )
    _fails(
        ["export", str(fused_dir), "-f", "bvh", "--subject", "nobody", "--out", out],
        capsys,
        "HANDCTL_SUBJECTS_DIR",
    )
    plain = tmp_path / "plain.mcap"
    assert (
        main(
            ["record", "--quiet", "--scenario", "protocol", "--duration", "1", "--out", str(plain)]
        )
        == 0
    )
    _fails(["export", str(plain), "-f", "bvh", "--out", out], capsys, "not a fused take")
    assert not Path(out).exists() and not list(tmp_path.glob(".*partial"))
    assert fused.stat().st_size == size


def test_a_profile_that_does_not_fit_is_refused(
    fused_dir: Path, subjects_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from handctl.calibration.profile import CalibrationProfile

    from helpers.export_takes import SUBJECT, bones_step

    own = CalibrationProfile.for_subject(SUBJECT)
    other = CalibrationProfile("ci-other").with_sections(
        {"npose": own.section("npose"), "bones": bones_step(0.17)}
    )
    other.save()
    out = tmp_path / "x.bvh"
    argv = ["export", str(fused_dir), "-f", "bvh", "--subject", "ci-other", "--out", str(out), "-q"]
    _fails(argv, capsys, "another profile")
    assert not out.exists()
