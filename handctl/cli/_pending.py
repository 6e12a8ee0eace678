"""Commands whose implementation has not landed yet say so plainly and exit non-zero."""

from __future__ import annotations

import typer


def not_yet(command: str, issue: int) -> None:
    """Report that ``command`` is not available yet (tracked in ``issue``) and exit with 2."""
    typer.echo(f"error: handctl {command} is not available yet (issue #{issue})", err=True)
    raise typer.Exit(code=2)
