"""``handctl calibrate``: N-pose, camera-to-IMU, segment and bone lengths (issue #4)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command("calibrate")(calibrate)


def calibrate(
    step: str = typer.Argument(..., help="npose, camera-imu, segments, bones or all."),
    sessions: list[Path] = typer.Argument(..., help="Session files to calibrate from."),
    subject: str = typer.Option(..., "--subject", help="Subject whose profile is written."),
) -> None:
    """Calibrate a user and the rig from recorded sessions (not available yet)."""
    from handctl.cli._pending import not_yet

    not_yet("calibrate", 4)
