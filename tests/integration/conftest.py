"""Shared takes for the end-to-end tests: recorded once per test session through the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers.takes import PROTOCOL_S, record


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


@pytest.fixture(scope="session")
def apriltag_take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short AprilTag take of the same subject: about 7 still board views, colour at 10 Hz,
    only the head and board IMUs (what camera-to-IMU calibration reads)."""
    path = tmp_path_factory.mktemp("takes") / "apriltag.mcap"
    return record(
        path,
        "--scenario",
        "apriltag",
        "--subject",
        "ci-subject",
        "--seed",
        "3",
        "--duration",
        "14",
        "--set",
        "devices.depth_camera.rate_hz=10",
        "--set",
        "devices.glove.enabled=false",
        "--set",
        "devices.imu_upper_arm.enabled=false",
        "--set",
        "devices.imu_forearm.enabled=false",
    )
