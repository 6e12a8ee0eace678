"""``handctl train``: depth-to-pose (issue #3) and glove models (issue #5)."""

from __future__ import annotations

from pathlib import Path

import typer

train_app = typer.Typer(help="Train or personalise a model.", no_args_is_help=True)


def register(app: typer.Typer) -> None:
    app.add_typer(train_app, name="train")


@train_app.command("depth")
def depth(
    out: Path | None = typer.Option(
        None, "--out", help="Output folder; default runs/depth/<timestamp>/."
    ),
    epochs: int | None = typer.Option(None, "--epochs", help="Passes over the training renders."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    config: Path | None = typer.Option(None, "--config", help="Training config (TOML)."),
    preset: str = typer.Option("default", "--preset", help="default, or tiny (seconds; tests)."),
    overrides: list[str] = typer.Option(
        [], "--set", help="Override a setting, e.g. --set batch_size=32 --set data.n_takes=50."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint.pt."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Train the depth-to-pose network on simulated renders."""
    import datetime as dt

    from handctl.cli._console import console, progress_bar
    from handctl.perception.training import resolve_config, train

    sets = list(overrides) + ([f"epochs={epochs}"] if epochs is not None else [])
    cfg = resolve_config(preset, config, sets)
    if out is None:
        if resume:
            raise typer.BadParameter("--resume needs --out (the folder to continue)")
        out = Path("runs") / "depth" / dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    with progress_bar("training (steps)", enabled=not quiet) as update:
        result = train(
            cfg,
            out,
            device=device,
            resume=resume,
            progress=update,
            log=lambda msg: console.print(msg),
        )
    err = result.metrics.get("val_joint_error_mm", float("nan"))
    console.print(
        f"wrote [bold]{result.model_path}[/] after {result.steps_done} steps; "
        f"validation joint error {err:.1f} mm"
    )


def _pending(what: str) -> None:
    from handctl.cli._pending import not_yet

    not_yet(f"train {what}", 5)


@train_app.command(
    "glove-data", context_settings={"allow_extra_args": True, "ignore_unknown_options": True}
)
def glove_data() -> None:
    """Collect glove training data (not available yet)."""
    _pending("glove-data")


@train_app.command(
    "glove-base", context_settings={"allow_extra_args": True, "ignore_unknown_options": True}
)
def glove_base() -> None:
    """Train the base glove model (not available yet)."""
    _pending("glove-base")


@train_app.command(
    "glove", context_settings={"allow_extra_args": True, "ignore_unknown_options": True}
)
def glove() -> None:
    """Personalise the glove model (not available yet)."""
    _pending("glove")
