"""``handctl fit``: the training users' data, and every fitted artifact that is not a network.

Thin commands over :mod:`handctl.fitting` (``data``, ``label-prior``, ``error-model``,
``merge``) and the rebuild recipe of every shipped artifact in dependency order (``chain``).
The networks are trained by ``handctl train depth`` and ``handctl train glove-base``.
"""

from __future__ import annotations

import contextlib
import json
import shlex
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import typer

fit_app = typer.Typer(
    help="Fit the label prior, error model and learned merge on training users' data.",
    no_args_is_help=True,
)

_ALLOW_DIRTY = typer.Option(
    False,
    "--allow-dirty",
    help="Fit from a source tree with uncommitted changes (an experiment: its manifest says "
    "dirty; never ship it).",
)
_DATA = typer.Argument(
    ..., help="User folders, or data folders of them (handctl fit data --out DIR)."
)


def register(app: typer.Typer) -> None:
    app.add_typer(fit_app, name="fit")


def command_line(ctx: typer.Context) -> str:
    """The running command as a shell line, options as resolved (defaults left out): what a
    manifest records as the command that made an artifact."""
    words = ctx.command_path.split()
    for param in ctx.command.params:
        value = ctx.params.get(param.name or "")
        values = list(value) if isinstance(value, (list, tuple)) else [value]
        if param.param_type_name == "argument":
            words += [str(v) for v in values if v is not None]
        elif value is not None and value is not False and value != param.default:
            flag = max(param.opts, key=len)
            words += [flag] if value is True else [flag, *map(str, values)]
    return shlex.join(words)


def _out_file(out: Path) -> Path:
    """A fit's ``--out``: a ``.json`` whose folder exists or is made (before any work)."""
    from handctl.errors import ConfigError

    if out.suffix != ".json":
        raise ConfigError(f"--out {out}: a fitted artifact is a .json file")
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create {out.parent}: {exc.strerror or exc}") from None
    return out


@contextlib.contextmanager
def _two_bars(enabled: bool) -> Iterator[Callable[[str, float, float], None]]:
    """A bar over the users and one for the current user's stage; yields
    ``update(task, done, total)`` (task ``users`` or a stage)."""
    if not enabled:
        yield lambda _t, _d, _n: None
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from handctl.cli._console import console

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        console=console,
    ) as progress:
        users = progress.add_task("users", total=None)
        stage: list[Any] = []  # the stage bar, added when a user's run starts

        def update(task: str, done: float, total: float) -> None:
            if task == "users":
                progress.update(users, completed=done, total=total or None)
                return
            if not stage:
                stage.append(progress.add_task(task, total=None))
            progress.update(stage[0], description=task, completed=done, total=total or None)

        yield update


@fit_app.command("data")
def data(
    users: str = typer.Option(
        ..., "--users", help="Training users, e.g. train-0480..0527 (ranges and commas)."
    ),
    out: Path = typer.Option(..., "--out", help="Data folder: one folder per user."),
    quick: bool = typer.Option(False, "--quick", help="The demo's short takes (trials, tests)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    glove_base: Path | None = typer.Option(
        None, "--glove-base", help="Base glove model to side-tune; default: shipped."
    ),
    engine: str = typer.Option(
        "sequential",
        "--engine",
        help="sequential (one user at a time, in this process: each already uses both cores of "
        "a 2-core machine), local (a process pool) or ray (docs/batch.md).",
    ),
    workers: int | None = typer.Option(
        None, "--workers", help="Users at once with local or ray (default: one per CPU)."
    ),
    ray_address: str | None = typer.Option(
        None, "--ray-address", help="With ray: an existing cluster (auto or ray://HOST:PORT)."
    ),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars."),
) -> None:
    """Make the training users' takes and demo outputs the fits read (resumable)."""
    from handctl.cli._console import console
    from handctl.errors import HandctlError
    from handctl.fitting.data import check_users, make_data, parse_users
    from handctl.parallel.engine import make_engine

    names = check_users(parse_users(users))  # refused before any bar opens
    runner = make_engine(engine, workers=workers, address=ray_address)
    try:
        with _two_bars(not quiet) as update:
            rows = make_data(
                names,
                out,
                quick=quick,
                device=device,
                glove_base=glove_base,
                progress=update,
                log=None if quiet else lambda m: console.print(m, markup=False),
                engine=None if runner.name == "sequential" else runner,
            )
    finally:
        runner.close()
    counts = {s: sum(r.status == s for r in rows) for s in ("made", "kept", "failed")}
    console.print(
        f"{out}: {counts['made']} made, {counts['kept']} kept (same inputs), "
        f"{counts['failed']} failed"
    )
    failed = [r for r in rows if r.status == "failed"]
    if failed:
        raise HandctlError(
            f"{len(failed)} user(s) failed ({', '.join(r.user for r in failed)}); the fits use "
            "the finished ones, or run again to retry them"
        )


@fit_app.command("label-prior")
def label_prior(
    ctx: typer.Context,
    folders: list[Path] = _DATA,
    out: Path = typer.Option(..., "--out", help="The prior's .json (manifest beside it)."),
    allow_dirty: bool = _ALLOW_DIRTY,
) -> None:
    """Fit the depth labels' prior on training users' test takes."""
    from handctl.cli._console import console
    from handctl.fitting.data import data_folders
    from handctl.fitting.label_prior import fit_label_prior_from_folders

    result = fit_label_prior_from_folders(
        data_folders(folders),
        _out_file(out),
        command=command_line(ctx),
        allow_dirty=allow_dirty,
        log=lambda m: console.print(m, markup=False),
    )
    console.print(f"wrote {result['written']} ({result['subjects']} users) and its manifest")


@fit_app.command("error-model")
def error_model(
    ctx: typer.Context,
    folders: list[Path] = _DATA,
    out: Path = typer.Option(..., "--out", help="The error model's .json (manifest beside it)."),
    no_cache: bool = typer.Option(False, "--no-cache", help="Recompute the folders' caches."),
    allow_dirty: bool = _ALLOW_DIRTY,
) -> None:
    """Fit the per-angle error model (--merge error-model) on training users' data."""
    from handctl.cli._console import console
    from handctl.fitting.data import data_folders
    from handctl.fitting.error_model import fit_error_model_from_folders

    result = fit_error_model_from_folders(
        data_folders(folders),
        _out_file(out),
        command=command_line(ctx),
        cache=not no_cache,
        allow_dirty=allow_dirty,
    )
    console.print(
        f"wrote {result['written']} ({len(result['subjects'])} users, {result['frames']} "
        f"merged frames, mean depth weight {result['mean_weight']:.3f}) and its manifest"
    )


@fit_app.command("merge")
def merge(
    ctx: typer.Context,
    folders: list[Path] = _DATA,
    out: Path = typer.Option(..., "--out", help="The learned merge's .json (manifest beside it)."),
    ridges: tuple[float, float] | None = typer.Option(
        None, "--ridges", help="Recalibration and merge ridges per frame (skips their selection)."
    ),
    mean_weight: float | None = typer.Option(
        None, "--mean-weight", help="The merge's mean-angle weight (skips its selection)."
    ),
    temporal: tuple[float, float, float] | None = typer.Option(
        None,
        "--temporal",
        help="Temporal stage: smoothing_tau_s bias_tau_s bias_gain (skips its selection).",
    ),
    motion_icvl: Path | None = typer.Option(
        None,
        "--motion-icvl",
        help="ICVL folder whose sequences tell the training takes' motions apart for the "
        "selections (takes played with sim.fingers=icvl:DIR); default: regions of pose space "
        "(the motion library's takes).",
    ),
    no_cache: bool = typer.Option(False, "--no-cache", help="Recompute the folders' caches."),
    report: Path | None = typer.Option(
        None, "--report", help="Also write the selections' scores here (JSON)."
    ),
    allow_dirty: bool = _ALLOW_DIRTY,
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No stage lines."),
) -> None:
    """Fit the learned merge (the engine's default) on training users' data."""
    from handctl.cli._console import console
    from handctl.fitting.data import data_folders
    from handctl.fitting.inputs import motion_library
    from handctl.fitting.merge import fit_merge
    from handctl.fusion.temporal import TemporalMergeParams
    from handctl.provenance import atomic_write_text

    stage = None
    if temporal is not None:
        stage = TemporalMergeParams(
            smoothing_tau_s=temporal[0], bias_tau_s=temporal[1], bias_gain=temporal[2]
        )
    result = fit_merge(
        data_folders(folders),
        _out_file(out),
        command=command_line(ctx),
        cache=not no_cache,
        ridges=ridges,
        mean_weight=mean_weight,
        temporal=stage,
        allow_dirty=allow_dirty,
        log=None if quiet else lambda m: console.print(m, markup=False),
        library=None if motion_icvl is None else motion_library(motion_icvl),
    )
    if report is not None:
        atomic_write_text(report, json.dumps(result, indent=2, default=str) + "\n")
    sel = result["ridge_selection"]
    console.print(
        f"wrote {result['written']} ({len(result['subjects'])} users, {result['merge_frames']} "
        f"merged frames; ridges {sel['ridge_recal']:g} / {sel['ridge_merge']:g}, mean weight "
        f"{result['mean_weight']:g}) and its manifest"
    )


@fit_app.command("chain")
def chain(
    users: str = typer.Option(
        "train-0480..0527", "--users", help="Training users of the data step."
    ),
    data_dir: Path = typer.Option(Path("runs/fit-data"), "--data", help="Data folder."),
) -> None:
    """Print the rebuild of every shipped artifact, in dependency order, as a shell script."""
    from handctl.fitting.chain import rebuild_steps

    for step in rebuild_steps(users, data_dir):
        typer.echo(f"# {step.why}")
        typer.echo(step.command)


@fit_app.command("ship")
def ship(
    artifact: Path = typer.Argument(..., help="A fitted file with its manifest beside it."),
    kind: str = typer.Option(
        ...,
        "--kind",
        help="depth_weights, glove_base, label_prior, error_model or learned_merge.",
    ),
) -> None:
    """Copy a fitted artifact (and its sidecar and manifest) over the shipped one."""
    from handctl.cli._console import console
    from handctl.fitting.artifacts import ship_artifact

    dest = ship_artifact(artifact, kind)
    console.print(f"shipped {artifact} as {dest} (commit it before fitting through it)")
