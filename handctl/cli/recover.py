"""``handctl recover``: rebuild a readable session from a truncated one."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command("recover")(recover)


def recover(
    file: Path = typer.Argument(..., help="Truncated session file (.mcap)."),
    out: Path | None = typer.Option(
        None, "--out", help="Where to write the rebuilt file; default FILE.recovered.mcap."
    ),
) -> None:
    """Keep every complete message of a take whose writer was killed, in a new indexed file."""
    from handctl.cli._console import console
    from handctl.session.recover import recover as recover_session

    dst = out if out is not None else file.with_name(file.stem + ".recovered.mcap")
    report = recover_session(file, dst)
    console.print(f"wrote [bold]{dst}[/]: {report}")
