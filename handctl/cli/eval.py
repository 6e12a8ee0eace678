"""``handctl eval``: replay a session and write metrics and plots (perception: issue 3; the
fusion engine's ``local``, ``global`` and ``timing`` sections and ``fused.mcap``: issue 6), or a
batch of sessions with one summary (:mod:`handctl.evaluation.batch`, issue 24);
``handctl eval depth``: the depth estimator on a real labelled dataset (issue 23).

``handctl eval SESSION ...`` stays what it was: any first argument that is not a subcommand's
name is a session of ``handctl eval session``. One session file evaluates into ``--out`` itself.
Several sessions, a folder, a glob, or any of ``--engine`` / ``--workers`` / ``--ray-address`` /
``--force`` make a batch: ``--out`` then holds a folder per session plus ``summary.json`` and
``summary.html``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from typer.core import TyperGroup


class _EvalGroup(TyperGroup):
    """A group whose first argument, unless a subcommand's name, is the session to replay."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        if args and args[0] not in self.commands and args[0] not in ctx.help_option_names:
            args = ["session", *args]
        return super().parse_args(ctx, args)


eval_app = typer.Typer(
    cls=_EvalGroup,
    help="Evaluate: replay a session (handctl eval SESSION --out DIR) or a batch of them "
    "(handctl eval DIR|GLOB ... --out DIR), or score the depth estimator on a real dataset "
    "(handctl eval depth --dataset KIND:DIR).",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(eval_app, name="eval")


def _fmt(value: object, unit: str = "", digits: int = 3) -> str:
    return "n/a" if not isinstance(value, (int, float)) else f"{value:.{digits}g}{unit}"


@eval_app.command("session")
def eval_session(
    sessions: list[str] = typer.Argument(
        ..., help="Session files (.mcap), folders of sessions or glob patterns."
    ),
    out: Path = typer.Option(
        ...,
        "--out",
        help="Report folder (metrics.json, config.toml, plots/); for a batch, the folder of "
        "the per-session reports and summary.json / summary.html.",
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
    sections: str | None = typer.Option(
        None,
        "--sections",
        help="Comma-separated: perception, calibration, glove, fusion (default: all the session "
        "allows; fusion is left out with --frames/--every).",
    ),
    glove_model: Path | None = typer.Option(
        None, "--glove-model", help="Glove model (.pt) for fusion; default: personal, else base."
    ),
    fused: bool = typer.Option(
        True, "--fused/--no-fused", help="Write fused.mcap (input streams plus /fusion/*)."
    ),
    depth_ahead: bool = typer.Option(
        True,
        "--depth-ahead/--no-depth-ahead",
        help="Fusion on a multi-core CPU: depth poses computed ahead in a worker process "
        "(same results, faster).",
    ),
    merge: str = typer.Option(
        "learned",
        "--merge",
        help="Local merge: learned, error-model, alpha (the paper's Eq. 8) or a learned-merge "
        ".json.",
    ),
    engine: str | None = typer.Option(
        None,
        "--engine",
        help="Batch: where the sessions run: local (a process pool, the default), ray "
        "(pip install handctl[ray]) or sequential.",
    ),
    workers: int | None = typer.Option(
        None, "--workers", help="Batch: sessions at once (default: one per CPU)."
    ),
    ray_address: str | None = typer.Option(
        None, "--ray-address", help="Batch on Ray: an existing cluster (auto or ray://HOST:PORT)."
    ),
    force: bool = typer.Option(
        False, "--force", help="Batch: evaluate again sessions already done with the same inputs."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Replay sessions through perception and the fusion engine and report metrics (the same
    as handctl eval SESSION...)."""
    from handctl.cli._console import console, progress_bar
    from handctl.evaluation.batch import is_pattern
    from handctl.evaluation.run import EvalConfig, prepare_eval

    batch_options = engine is not None or workers is not None or ray_address or force
    if (
        len(sessions) > 1
        or batch_options
        or any(is_pattern(a) or Path(a).is_dir() for a in sessions)
    ):
        options = {
            "device": device,
            "frames": frames,
            "every": every,
            "model": None if model is None else str(Path(model).resolve()),
            "sections": sections,
            "glove_model": None if glove_model is None else str(Path(glove_model).resolve()),
            "write_fused": fused,
            "depth_ahead": False,  # one session is one core; the engine runs several at once
            "merge": merge if not Path(merge).is_file() else str(Path(merge).resolve()),
        }
        _batch(
            sessions,
            out,
            subject,
            options,
            engine or "local",
            workers,
            ray_address,
            force,
            device,
            quiet,
        )
        return
    session = Path(sessions[0])
    config = EvalConfig(
        session=str(session),
        out=str(out),
        subject=subject,
        device=device,
        frames=frames,
        every=every,
        model=None if model is None else str(model),
        sections=sections,
        glove_model=None if glove_model is None else str(glove_model),
        write_fused=fused,
        depth_ahead=depth_ahead,
        merge=merge,
    )
    job = prepare_eval(config)  # bad input fails here, before the progress bar
    # An option that does not apply to the sections that run is an error, not ignored.
    fusion_only = {
        "--glove-model": glove_model is not None,
        "--merge": merge != "learned",
        "--no-fused": not fused,
        "--no-depth-ahead": not depth_ahead,
    }
    if "fusion" not in job.sections and (given := [k for k, v in fusion_only.items() if v]):
        from handctl.errors import ConfigError

        raise ConfigError(
            f"{', '.join(given)} applies to the fusion section, which does not run here "
            f"(sections: {', '.join(job.sections)})"
        )
    _warn_merge(job.merge_check, "fusion" in job.sections)
    with progress_bar(" + ".join(job.sections), enabled=not quiet) as update:
        result = job.run(update)
    console.print(f"wrote [bold]{result.metrics_path}[/] ({', '.join(job.sections)})")
    if "perception" in job.sections:
        console.print(_perception_line(result.metrics["perception"]))
    if "calibration" in job.sections:
        console.print(_calibration_line(result.metrics["calibration"]))
    if "glove" in job.sections:
        console.print(_glove_line(result.metrics["glove"]))
    if "fusion" in job.sections:
        console.print(_fusion_line(result.metrics))
    from handctl.evaluation.html_report import write_html_report

    console.print(f"report: [bold]{write_html_report(result.metrics_path.parent)}[/]")


def _batch(
    args: list[str],
    out: Path,
    subject: str | None,
    options: dict,
    engine_name: str,
    workers: int | None,
    ray_address: str | None,
    force: bool,
    device: str,
    quiet: bool,
) -> None:
    from handctl.cli._console import console, task_progress
    from handctl.evaluation.batch import expand_sessions, plan_batch, run_batch
    from handctl.parallel.engine import make_engine

    sessions = expand_sessions(args)
    items = plan_batch(sessions, out, options, subject)  # bad options fail before any work
    engine = make_engine(engine_name, workers=workers, address=ray_address)
    label = f"{len(items)} sessions on {engine.workers} {engine.name} workers"
    try:
        with task_progress(enabled=not quiet) as update:
            result = run_batch(
                items,
                out,
                engine,
                force=force,
                gpus=1.0 if device.startswith("cuda") else 0.0,
                progress=lambda done, total, name: update(label, done, total),
                command={"sessions": args, "options": options, "subject": subject},
            )
    finally:
        engine.close()
    counts = result.summary["counts"]
    console.print(
        f"{counts['sessions']} sessions: {counts['evaluated']} evaluated, {counts['skipped']} "
        f"kept from an earlier run, {counts['failed']} failed"
    )
    for entry in result.summary["sessions"]:
        if entry["status"] != "ok":
            console.print(f"  [red]failed[/] {entry['name']}: {entry['error']}", markup=True)
    console.print(f"summary: [bold]{result.summary_path}[/], [bold]{result.html_path}[/]")
    if result.failed:
        raise typer.Exit(1)


def _warn_merge(check: dict | None, fusion: bool) -> None:
    """A merge fitted through other depth weights than the loaded ones: one warning line."""
    from rich.markup import escape

    from handctl.cli._console import console

    if fusion and check and check.get("consistent") is False:
        console.print(f"[yellow]warning: {escape(check['warning'])}[/]")


def _calibration_line(c: dict) -> str:
    if c.get("truth") != "present":
        return f"calibration: steps {', '.join(c.get('steps', [])) or 'none'} (no truth)"
    parts = []
    if "mounting_deg" in c or "npose_deg" in c:
        m = c.get("mounting_deg", c.get("npose_deg", {}))
        parts.append(f"mountings max {_fmt(m.get('max'), '°')}")
    if "camera_imu_deg" in c:
        parts.append(f"camera-IMU {_fmt(c['camera_imu_deg'], '°')}")
    if "segments_m" in c:
        parts.append(f"segments mean abs {_fmt(1e3 * c['segments_m']['mean_abs'], ' mm')}")
    if "bones_mm" in c and "mean_abs" in c["bones_mm"]:
        parts.append(f"bones mean abs {_fmt(c['bones_mm']['mean_abs'], ' mm')}")
    return "calibration: " + (", ".join(parts) or "no steps in the profile")


def _glove_line(g: dict) -> str:
    if g.get("truth") != "present":
        return f"glove: models {', '.join(g['models'])} (no truth)"
    maes = ", ".join(f"{k} {_fmt(v, ' rad')}" for k, v in g["mae_rad"].items())
    return f"glove: joint angle error {maes}"


def _fusion_line(m: dict) -> str:
    loc, glo, tim = m["local"], m["global"], m["timing"]
    line = f"fusion: {tim['estimates']['camera']} camera frames"
    if loc.get("truth") == "present":
        mae = loc["joint_mae_rad"]
        line += (
            f", joint MAE depth {_fmt(mae['depth'], ' rad')} glove {_fmt(mae['glove'], ' rad')}"
            f" merged {_fmt(mae['merged'], ' rad')}"
        )
    if glo.get("truth") == "present":
        err = glo["position_error_m"]["fused"]
        line += (
            f", hand position error visible {_fmt(err['visible']['mean'], ' m')}"
            f" occluded {_fmt(err['occluded']['mean'], ' m')}"
        )
    else:
        line += " (no truth in this session)"
    line += f", {_fmt(tim['realtime_factor'])}x real time"
    return line


def _perception_line(p: dict) -> str:
    line = f"perception: {p['frames']} frames"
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
    return line


@eval_app.command("depth")
def eval_depth(
    dataset: str = typer.Option(
        ..., "--dataset", help="KIND:DIR, KIND one of nyu, icvl, msra, hands2017."
    ),
    frames: int | None = typer.Option(
        None, "--frames", help="Score N frames spread over the dataset (default: all)."
    ),
    model: Path | None = typer.Option(
        None, "--model", help="Depth-to-pose weights (.pt); default: the shipped weights."
    ),
    device: str = typer.Option("cpu", "--device", help="Torch device: cpu or cuda."),
    estimator_name: str = typer.Option(
        "depth",
        "--estimator",
        help="depth (handctl's network), or mediapipe (MediaPipe Hands on the dataset's "
        "registered colour, lifted with the depth; NYU; needs the mediapipe package).",
    ),
    hand: str = typer.Option(
        "right",
        "--hand",
        help="right or left: a left hand is estimated on the mirrored frame (depth estimator).",
    ),
    free_space: bool = typer.Option(
        True,
        "--free-space/--no-free-space",
        help="Keep the joints out of the free space in front of the observed surface (depth "
        "estimator; --no-free-space: the network's joints as they are).",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the figures as JSON."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Score the depth estimator on a real labelled dataset (joint errors, AUROC of alpha,
    label-free surface checks)."""
    import json

    from handctl.cli._console import console, task_progress
    from handctl.evaluation.depth_dataset import evaluate_depth_dataset
    from handctl.perception.datasets.registry import open_dataset, parse_spec
    from handctl.perception.estimator import HANDS, DepthPoseEstimator

    if estimator_name not in ("depth", "mediapipe"):
        raise typer.BadParameter("--estimator must be depth or mediapipe")
    if hand not in HANDS:
        raise typer.BadParameter(f"--hand must be one of {', '.join(HANDS)}")
    if hand != "right" and estimator_name == "mediapipe":
        raise typer.BadParameter("--hand left goes with the depth estimator")
    kind, folder, _ = parse_spec(dataset)
    data = open_dataset(kind, folder)
    colour = estimator_name == "mediapipe"
    if colour:
        from handctl.perception.mediapipe_rgbd import MediaPipeRGBDEstimator

        estimator = MediaPipeRGBDEstimator.load()
    else:
        estimator = DepthPoseEstimator.load(model, device=device, hand=hand, free_space=free_space)
    with task_progress(enabled=not quiet and not as_json) as update:
        result = evaluate_depth_dataset(
            estimator,
            data,
            frames=frames,
            colour=colour,
            progress=lambda d, t: update("frames", d, t),
        )
    if as_json:
        typer.echo(json.dumps(result, indent=2))
        return
    for line in depth_lines(result, skipped=data.skipped):
        console.print(line)


def depth_lines(r: dict, *, skipped: int = 0) -> list[str]:
    """The figures of :func:`~handctl.evaluation.depth_dataset.evaluate_depth_dataset` as text."""
    err, srf = r["joint_error_mm"], r["surface"]
    missing = f" ({skipped} labels without depth)" if skipped else ""
    lines = [
        f"{r['dataset']} {r['folder']}: {r['frames']} frames, hand found "
        f"{_fmt(r['hand_found_share'])}{missing}",
        f"joint error mean {_fmt(err['mean'], ' mm')} median {_fmt(err['median'], ' mm')} "
        f"p90 {_fmt(err['p90'], ' mm')} over {err['n_joints']} joints; frames with every joint "
        f"within 20 mm {_fmt(r['frames_within_20mm'])}, 40 mm {_fmt(r['frames_within_40mm'])}; "
        f"confidence AUROC {_fmt(r['confidence_auroc'])}",
        f"label-free: joints on the surface {_fmt(srf['joints_on_surface'])}, confident joints "
        f"off it {_fmt(srf['confident_joints_off_surface'])}, joints confident "
        f"{_fmt(srf['joints_confident'])}; {_fmt(r['ms_per_frame'], ' ms')}/frame",
        "per joint (mm): "
        + ", ".join(f"{k} {_fmt(v, '', 3)}" for k, v in r["per_joint_error_mm"].items()),
    ]
    return lines
