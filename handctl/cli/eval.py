"""``handctl eval``: replay a session through the fusion engine and report (issues #3-#6)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_session)


def eval_session(
    session: Path = typer.Argument(..., help="Session file to evaluate."),
    subject: str | None = typer.Option(None, "--subject", help="Subject profile to use."),
    out: Path | None = typer.Option(None, "--out", help="Report folder."),
) -> None:
    """Evaluate a session against its ground truth (not available yet)."""
    from handctl.cli._pending import not_yet

    not_yet("eval", 6)
