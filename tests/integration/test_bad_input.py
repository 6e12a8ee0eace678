"""Expected failures of the CLI: one line on stderr, a non-zero exit code, no traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "handctl.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def one_line_error(proc: subprocess.CompletedProcess[str]) -> str:
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


def test_unwritable_output_path(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    line = one_line_error(
        run("record", "--quiet", "--duration", "1", "--out", str(blocker / "take.mcap"))
    )
    assert str(blocker) in line


def test_existing_output_is_not_overwritten_without_force(tmp_path: Path) -> None:
    out = tmp_path / "take.mcap"
    out.write_bytes(b"precious")
    line = one_line_error(run("record", "--quiet", "--duration", "1", "--out", str(out)))
    assert "exists" in line
    assert out.read_bytes() == b"precious"


def test_unknown_scenario_is_named(tmp_path: Path) -> None:
    line = one_line_error(
        run("record", "--quiet", "--scenario", "juggling", "--out", str(tmp_path / "t.mcap"))
    )
    assert "juggling" in line and "protocol" in line


def test_inspect_and_recover_refuse_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    junk = tmp_path / "notes.mcap"
    junk.write_text("these are not the bytes you are looking for\n" * 10)
    assert "not an MCAP file" in one_line_error(run("inspect", str(junk)))
    assert "not an MCAP file" in one_line_error(run("recover", str(junk)))
    missing = tmp_path / "missing.mcap"
    assert str(missing) in one_line_error(run("inspect", str(missing)))


def test_default_output_goes_under_sessions(tmp_path: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "handctl.cli.main",
            "record",
            "--quiet",
            "--scenario",
            "npose",
            "--subject",
            "Ada Lovelace",
            "--duration",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    takes = list((tmp_path / "sessions" / "Ada-Lovelace").glob("*_npose.mcap"))
    assert len(takes) == 1
    assert str(takes[0].relative_to(tmp_path)) in proc.stderr
