"""``handctl inspect``: what a session file holds."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command("inspect")(inspect)


def inspect(
    file: Path = typer.Argument(..., help="Session file (.mcap)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
    snapshots: Path | None = typer.Option(
        None, "--snapshots", help="Also write depth frames spread over the take as PNGs here."
    ),
    count: int = typer.Option(8, "--count", help="Number of depth snapshots."),
) -> None:
    """Show topics (type, count, rate, largest gap), duration and metadata of a session."""
    from handctl.session.inspect import summarize

    if snapshots is not None:
        from handctl.cli._console import console
        from handctl.session.preview import depth_snapshots

        files = depth_snapshots(file, snapshots, count)
        console.print(f"wrote {len(files) - 1} depth snapshots and {files[-1]}")

    summary = summarize(file).to_dict()
    if as_json:
        typer.echo(json.dumps(summary, indent=2, sort_keys=True))
        return
    from rich.table import Table

    from handctl.cli._console import console

    table = Table(title=f"{file} — {summary['duration_s']:.2f} s")
    for col, justify in (
        ("topic", "left"),
        ("type", "left"),
        ("count", "right"),
        ("rate Hz", "right"),
        ("max gap s", "right"),
    ):
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    for topic, info in sorted(summary["topics"].items()):
        table.add_row(
            topic,
            info["type"],
            str(info["count"]),
            f"{info['rate_hz']:.2f}",
            f"{info['max_gap_s']:.3f}",
        )
    out = console.__class__(highlight=False)
    out.print(table)
    for name, record in sorted(summary["metadata"].items()):
        out.print(f"[bold]metadata {name}[/]")
        for key, value in sorted(record.items()):
            text = value if len(value) <= 100 else value[:97] + "..."
            out.print(f"  {key} = {text}", markup=False)
