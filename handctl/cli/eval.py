"""``handctl eval``: replay a session and write metrics and plots (perception: issue 3)."""

from __future__ import annotations

from pathlib import Path

import typer


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_session)


def _fmt(value: object, unit: str = "", digits: int = 3) -> str:
    return "n/a" if not isinstance(value, (int, float)) else f"{value:.{digits}g}{unit}"


def eval_session(
    session: Path = typer.Argument(..., help="Session file to evaluate (.mcap)."),
    out: Path = typer.Option(
        ..., "--out", help="Report folder (metrics.json, config.toml, plots/)."
    ),
    subject: str | None = typer.Option(None, "--subject", help="Subject profile to use."),
    device: str = typer.Option("cpu", "--device", help="Torch device: cpu or cuda."),
    frames: int | None = typer.Option(
        None, "--frames", help="Replay N depth frames spread over the take (default: all)."
    ),
    every: int | None = typer.Option(None, "--every", help="Replay every K-th depth frame."),
    model: Path | None = typer.Option(
        None, "--model", help="Depth-to-pose weights (.pt); default: the shipped weights."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Replay a session's depth frames through the depth-to-pose network and report metrics."""
    from handctl.cli._console import console, progress_bar
    from handctl.evaluation.run import EvalConfig, prepare_eval

    config = EvalConfig(
        session=str(session),
        out=str(out),
        subject=subject,
        device=device,
        frames=frames,
        every=every,
        model=None if model is None else str(model),
    )
    job = prepare_eval(config)  # bad input fails here, before the progress bar
    with progress_bar("perception", enabled=not quiet) as update:
        result = job.run(update)
    p = result.metrics["perception"]
    line = f"wrote [bold]{result.metrics_path}[/]: {p['frames']} frames"
    if p.get("truth") == "present":
        err = p["joint_error_mm"]
        line += (
            f", joint error mean {_fmt(err['mean'], ' mm')} median {_fmt(err['median'], ' mm')}"
            f", confidence AUROC {_fmt(p['confidence_auroc'])}"
            f", occluded ambiguous {_fmt(p['occluded_frames_ambiguous'])}"
            f", clear confident {_fmt(p['clear_frames_confident'])}"
        )
    else:
        line += f", hand found {_fmt(p['hand_found_share'])} (no truth in this session)"
    line += f", {_fmt(p['timing']['ms_per_frame_mean'], ' ms')}/frame"
    console.print(line)
