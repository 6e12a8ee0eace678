"""Shared takes for the end-to-end tests: recorded once per test session through the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

from takes import PROTOCOL_S, record


@pytest.fixture(scope="session")
def protocol_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A protocol take: N-pose, free motion, occlusion, out of view, back in view."""
    path = tmp_path_factory.mktemp("takes") / "protocol.mcap"
    return record(
        path,
        "--scenario",
        "protocol",
        "--subject",
        "ci-subject",
        "--seed",
        "3",
        "--duration",
        str(PROTOCOL_S),
    )
