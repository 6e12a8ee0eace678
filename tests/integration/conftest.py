"""Shared takes for the end-to-end tests: recorded once per test session through the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

from handctl.cli.main import main

PROTOCOL_S = 24.0


def record(path: Path, *args: str) -> Path:
    """Record a take through the CLI (no progress bar); fails the test on a non-zero exit."""
    rc = main(["record", "--quiet", "--out", str(path), *args])
    assert rc == 0, f"handctl record {' '.join(args)} exited {rc}"
    return path


@pytest.fixture(scope="session")
def protocol_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A protocol take: N-pose, free motion, occlusion, out of view, back in view."""
    path = tmp_path_factory.mktemp("takes") / "protocol.mcap"
    return record(path, "--scenario", "protocol", "--subject", "ci-subject", "--seed", "3",
                  "--duration", str(PROTOCOL_S))
