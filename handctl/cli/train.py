"""``handctl train``: depth-to-pose and glove models (issues #3 and #5)."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    app.command(
        "train", context_settings={"allow_extra_args": True, "ignore_unknown_options": True}
    )(train)


def train(
    what: str = typer.Argument(..., help="depth, glove-data, glove-base or glove."),
) -> None:
    """Train or personalise a model (not available yet)."""
    from handctl.cli._pending import not_yet

    not_yet(f"train {what}", 3 if what == "depth" else 5)
