"""Helpers of the end-to-end tests: record takes through the CLI."""

from __future__ import annotations

from pathlib import Path

from handctl.cli.main import main

PROTOCOL_S = 24.0


def record(path: Path, *args: str) -> Path:
    """Record a take through the CLI (no progress bar); fails the test on a non-zero exit."""
    rc = main(["record", "--quiet", "--out", str(path), *args])
    assert rc == 0, f"handctl record {' '.join(args)} exited {rc}"
    return path
