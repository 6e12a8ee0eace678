"""Short simulated takes for the calibration tests, recorded in-process through the CLI."""

from __future__ import annotations

from pathlib import Path

from handctl.cli.main import main

CALIB_SUBJECT = "calib-ci"

# Only what the calibration reads: no glove; the colour stream at 10 Hz is plenty for holds of
# about a second and keeps the take cheap to render.
_LEAN = ("--set", "devices.glove.enabled=false")
_NO_CAMERA = ("--set", "devices.depth_camera.enabled=false")
_SLOW_CAMERA = ("--set", "devices.depth_camera.rate_hz=10")
_NO_ARMS = (
    "--set",
    "devices.imu_upper_arm.enabled=false",
    "--set",
    "devices.imu_forearm.enabled=false",
)


def record(path: Path, *args: str) -> Path:
    """Record a take through the CLI (no progress bar); fails the test on a non-zero exit."""
    rc = main(["record", "--quiet", "--force", "--out", str(path), *args])
    assert rc == 0, f"handctl record {' '.join(args)} exited {rc}"
    return path


def record_protocol(path: Path, duration_s: float = 20.0, seed: int = 4) -> Path:
    """A protocol take (N-pose hold first) with the IMUs only."""
    return record(
        path,
        "--scenario",
        "protocol",
        "--subject",
        CALIB_SUBJECT,
        "--seed",
        str(seed),
        "--duration",
        str(duration_s),
        *_LEAN,
        *_NO_CAMERA,
    )


def record_apriltag(path: Path, duration_s: float = 12.0, seed: int = 4) -> Path:
    """An apriltag take with the head and board IMUs and a 10 Hz colour stream."""
    return record(
        path,
        "--scenario",
        "apriltag",
        "--subject",
        CALIB_SUBJECT,
        "--seed",
        str(seed),
        "--duration",
        str(duration_s),
        *_LEAN,
        *_SLOW_CAMERA,
        *_NO_ARMS,
    )
