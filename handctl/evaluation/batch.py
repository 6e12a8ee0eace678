"""Evaluate many sessions at once: one report folder per session, one summary over all of them.

``handctl eval SESSION|DIR|GLOB ... --out DIR`` with more than one session (or a folder, a glob,
or ``--engine``) runs here. Every session becomes one task of :func:`evaluate_item` on an engine
of :mod:`handctl.parallel.engine` (a process pool by default, Ray on request); each writes
``DIR/<name>/`` exactly as a single ``handctl eval`` would (``metrics.json``, ``report.html``,
``fused.mcap``, plots), and this process then writes

- ``DIR/<name>/batch.json``: the task's input key, its status, its one-line error, its time;
- ``DIR/summary.json``: every session with its status and headline figures (read back from its
  own ``metrics.json``, so the summary equals the per-session metrics exactly), and per target
  the mean ± standard error over the sessions that have it, with pass/fail of the mean;
- ``DIR/summary.html``: the same for a person (:mod:`handctl.evaluation.batch_report`).

The batch is resumable: a session whose ``batch.json`` says it finished with the same input key
(the session file's sha256, the evaluation options, the sha256 of every model file the
evaluation reads and of the subject's profile folder, and the handctl version) is not evaluated
again (``force`` redoes it). A session that fails is reported with its one-line error and does
not stop the others.

What crosses to a worker is a :class:`BatchItem`: paths (absolute), the options, the subjects
folder. Sessions and the output folder must therefore be on storage every worker reaches under
the same path (see docs/batch.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import glob
import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from handctl import __version__
from handctl.calibration.subjects import profile_dir, subjects_env, subjects_root
from handctl.errors import ConfigError, HandctlError
from handctl.evaluation.batch_report import write_summary_html
from handctl.evaluation.html_report import write_html_report
from handctl.evaluation.report import METRICS_FILE, prepare_out_dir, read_metrics
from handctl.evaluation.run import EvalConfig, run_eval
from handctl.evaluation.targets import TARGETS, summary_rows
from handctl.parallel.engine import Engine, Outcome
from handctl.provenance import atomic_write_text, utc_now

__all__ = [
    "BATCH_FILE",
    "SUMMARY_FILE",
    "SUMMARY_SCHEMA",
    "BatchItem",
    "expand_sessions",
    "plan_batch",
    "run_batch",
]

BATCH_FILE = "batch.json"
SUMMARY_FILE = "summary.json"
SUMMARY_SCHEMA = "handctl batch summary v2"
"""v2: the three IMU mounting figures are ``mounting error used for tracking, ... IMU`` (v1:
``N-pose mounting error, ... IMU``, which scored Eq. 9's mountings alone)."""

_PACKAGE = Path(__file__).resolve().parents[1]
#: Folders of the models an evaluation may read by default; their files enter the input key.
_MODEL_DIRS = ("perception/weights", "glove_model/weights", "fusion/error_models")
_GLOB_CHARS = frozenset("*?[")
#: Session files that are outputs of handctl, never inputs of a batch.
_NOT_INPUTS = frozenset({"fused.mcap"})


@dataclasses.dataclass(frozen=True)
class BatchItem:
    """One session of a batch, everything a worker needs to evaluate it.

    Attributes
    ----------
    name : str
        The session's folder under the batch output (its path relative to the common parent of
        the batch's sessions, without ``.mcap``).
    session, out : str
        Absolute paths of the session file and of its report folder.
    options : dict
        :class:`~handctl.evaluation.run.EvalConfig` fields other than ``session`` and ``out``.
    subjects_root : str
        Absolute folder of the subject profiles the evaluation reads.
    key : str
        The input key (see the module docstring).
    """

    name: str
    session: str
    out: str
    options: dict[str, Any]
    subjects_root: str
    key: str


def is_pattern(arg: str) -> bool:
    """Whether a session argument is a glob pattern."""
    return any(c in arg for c in _GLOB_CHARS)


def expand_sessions(args: Sequence[str]) -> list[Path]:
    """The session files named by files, folders (every ``*.mcap`` below, handctl's own
    ``fused.mcap`` outputs left out) and glob patterns, each once, sorted.

    Raises
    ------
    ConfigError
        An argument that names nothing, or no session at all.
    """
    found: list[Path] = []
    for arg in args:
        if is_pattern(arg):
            matches = [Path(p) for p in glob.glob(arg, recursive=True)]
        elif Path(arg).is_dir():
            matches = list(Path(arg).rglob("*.mcap"))
        elif Path(arg).exists():
            matches = [Path(arg)]
        else:
            raise ConfigError(f"{arg}: no such session file or folder")
        matches = [p for p in matches if p.is_file() and p.name not in _NOT_INPUTS]
        if not matches:
            raise ConfigError(f"{arg}: no session (.mcap) found")
        found.extend(p.resolve() for p in matches)
    return sorted(dict.fromkeys(found))


def _names(sessions: Sequence[Path]) -> list[str]:
    """Each session's folder name: its path below the sessions' common parent, no suffix."""
    if len(sessions) == 1:
        return [sessions[0].stem]
    root = Path(os.path.commonpath([str(s.parent) for s in sessions]))
    return [str(s.relative_to(root).with_suffix("")) for s in sessions]


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file()) if folder.is_dir() else []


def input_key(session: Path, options: Mapping[str, Any], subject: str | None, root: Path) -> str:
    """The sha256 over everything an evaluation of ``session`` with ``options`` reads.

    That is: the session file, the options, every file of the shipped model folders, the files
    named by ``model`` / ``glove_model`` / ``merge``, the subject's profile folder (profile and
    personal glove models), and the handctl version. Not the code itself: after changing
    handctl, use ``force``.
    """
    parts: dict[str, Any] = {
        "session": _sha256(session),
        "options": dict(sorted(options.items())),
        "handctl_version": __version__,
    }
    models = [p for d in _MODEL_DIRS for p in _files(_PACKAGE / d)]
    for name in ("model", "glove_model", "merge"):
        value = options.get(name)
        if isinstance(value, str) and Path(value).is_file():
            models.append(Path(value))
    if subject is not None:
        models.extend(_files(profile_dir(subject, root)))
    parts["files"] = {str(p): _sha256(p) for p in models}
    text = json.dumps(parts, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _recorded_subject(session: Path) -> str | None:
    from handctl.session.reader import SessionReader

    try:
        with SessionReader(session) as reader:
            raw = reader.metadata().get("session", {}).get("subject")
    except HandctlError:
        return None  # the worker reports the unreadable session
    if raw is None:
        return None
    with contextlib.suppress(json.JSONDecodeError, TypeError):
        raw = json.loads(raw)
    return raw if isinstance(raw, str) and raw else None


def plan_batch(
    sessions: Sequence[Path], out: Path, options: Mapping[str, Any], subject: str | None = None
) -> list[BatchItem]:
    """One :class:`BatchItem` per session.

    Parameters
    ----------
    sessions : sequence of Path
        Session files (:func:`expand_sessions`).
    out : Path
        The batch folder; session ``i`` is evaluated into ``out / name_i``.
    options : mapping
        :class:`~handctl.evaluation.run.EvalConfig` fields other than session, out, subject.
    subject : str, optional
        The profile for every session; default: each session's recorded subject when a profile
        of that name exists, else none.

    Raises
    ------
    ConfigError
        Options that :class:`~handctl.evaluation.run.EvalConfig` refuses.
    """
    root = subjects_root().resolve()
    items = []
    for session, name in zip(sessions, _names(sessions), strict=True):
        who = subject
        if who is None:
            recorded = _recorded_subject(session)
            if recorded is not None and (profile_dir(recorded, root) / "calibration.toml").exists():
                who = recorded
        opts = {**options, "subject": who}
        folder = (out / name).resolve()
        EvalConfig(session=str(session), out=str(folder), **opts)  # bad options fail here
        items.append(
            BatchItem(
                name,
                str(session),
                str(folder),
                opts,
                str(root),
                input_key(session, opts, who, root),
            )
        )
    return items


def evaluate_item(item: BatchItem) -> float:
    """Evaluate one session into its report folder (runs in a worker); returns its wall time, s.

    One task is one core: the depth network runs in the task's own process (no depth-ahead
    worker), and the engine keeps torch to one thread.
    """
    t0 = time.perf_counter()
    with subjects_env(item.subjects_root):
        config = EvalConfig(session=item.session, out=item.out, **item.options)
        run_eval(config)
        write_html_report(item.out)
    return time.perf_counter() - t0


def _state(item: BatchItem) -> dict[str, Any] | None:
    path = Path(item.out) / BATCH_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return state if isinstance(state, dict) else None


def _done_before(item: BatchItem) -> bool:
    state = _state(item)
    return (
        state is not None
        and state.get("key") == item.key
        and state.get("status") == "ok"
        and (Path(item.out) / METRICS_FILE).is_file()
    )


def _write_state(item: BatchItem, outcome: Outcome) -> dict[str, Any]:
    state = {
        "key": item.key,
        "session": item.session,
        "status": "ok" if outcome.ok else "error",
        "error": outcome.error,
        "traceback": outcome.traceback,
        "wall_s": outcome.value if outcome.ok else None,
        "finished_utc": utc_now(),
    }
    folder = Path(item.out)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / BATCH_FILE, json.dumps(state, indent=2) + "\n")
    return state


def _entry(item: BatchItem, state: Mapping[str, Any], skipped: bool, batch_out: Path) -> dict:
    """One session of the summary: its status and, when it finished, its figures as its own
    ``metrics.json`` gives them."""
    entry: dict[str, Any] = {
        "name": item.name,
        "session": item.session,
        "report": str(Path(item.out).relative_to(batch_out)),
        "subject": item.options.get("subject"),
        "status": state.get("status", "error"),
        "skipped": skipped,
        "error": state.get("error"),
        "wall_s": state.get("wall_s"),
    }
    if entry["status"] != "ok":
        return entry
    try:
        metrics = read_metrics(item.out)
    except HandctlError as exc:
        entry.update(status="error", error=f"its metrics.json does not read: {exc}")
        return entry
    record = metrics.get("meta", {}).get("session_record", {})
    entry["recorded_subject"] = record.get("subject")
    entry["take"] = {k: record[k] for k in ("scenario", "seed", "rig") if k in record}
    entry["figures"] = {
        r.figure: {"value": r.value, "status": r.status} for r in summary_rows(metrics)
    }
    return entry


def aggregate(entries: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per target: n, mean, standard error (sample std / √n; None for one session), min, max,
    how many sessions pass, and whether the mean passes."""
    out: dict[str, dict[str, Any]] = {}
    for t in TARGETS:
        values = [
            e["figures"][t.figure]["value"]
            for e in entries
            if e.get("figures", {}).get(t.figure, {}).get("value") is not None
        ]
        n = len(values)
        if n == 0:
            out[t.figure] = {"n": 0}
            continue
        mean = sum(values) / n
        sem = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1) / n) if n > 1 else None
        out[t.figure] = {
            "n": n,
            "mean": mean,
            "sem": sem,
            "min": min(values),
            "max": max(values),
            "passed": sum(t.passes(v) for v in values),
            "mean_status": "pass" if t.passes(mean) else "fail",
            "target": t.target_text,
        }
    return out


@dataclasses.dataclass(frozen=True)
class BatchResult:
    """What :func:`run_batch` wrote.

    Attributes
    ----------
    summary : dict
        The content of ``summary.json``.
    summary_path, html_path : Path
    failed : int
        Sessions whose evaluation failed.
    """

    summary: dict[str, Any]
    summary_path: Path
    html_path: Path
    failed: int


def run_batch(
    items: Sequence[BatchItem],
    out: Path,
    engine: Engine,
    *,
    force: bool = False,
    cpus: float = 1.0,
    gpus: float = 0.0,
    progress: Callable[[int, int, str], None] | None = None,
    command: Mapping[str, Any] | None = None,
) -> BatchResult:
    """Evaluate ``items`` on ``engine`` (skipping those done before unless ``force``) and write
    the summary.

    Parameters
    ----------
    items : sequence of BatchItem
        From :func:`plan_batch`.
    out : Path
        The batch folder (created).
    engine : Engine
    force : bool
        Evaluate every session, also those finished before with the same inputs.
    cpus, gpus : float
        What one session's task needs (Ray schedules by it).
    progress : callable, optional
        ``progress(done, total, name)`` after each session.
    command : mapping, optional
        What ran (options, engine), recorded in the summary.

    Raises
    ------
    HandctlError
        The batch folder cannot be written.
    """
    out = prepare_out_dir(out)
    t0 = time.perf_counter()
    todo = [i for i in items if force or not _done_before(i)]
    skipped = {i.name for i in items if i not in todo}
    states: dict[str, Mapping[str, Any]] = {
        i.name: _state(i) or {} for i in items if i.name in skipped
    }
    done = len(skipped)
    if progress:
        progress(done, len(items), "")
    for outcome in engine.map(evaluate_item, todo, cpus=cpus, gpus=gpus):
        item = todo[outcome.index]
        states[item.name] = _write_state(item, outcome)
        done += 1
        if progress:
            progress(done, len(items), item.name)
    entries = [_entry(i, states[i.name], i.name in skipped, out) for i in items]
    failed = sum(e["status"] != "ok" for e in entries)
    summary = {
        "schema": SUMMARY_SCHEMA,
        "created_utc": utc_now(),
        "handctl_version": __version__,
        "engine": {"name": engine.name, "workers": engine.workers},
        "command": dict(command or {}),
        "wall_s": time.perf_counter() - t0,
        "sessions": entries,
        "counts": {
            "sessions": len(entries),
            "evaluated": len(todo),
            "skipped": len(skipped),
            "failed": failed,
        },
        "targets": aggregate([e for e in entries if e["status"] == "ok"]),
    }
    path = atomic_write_text(out / SUMMARY_FILE, json.dumps(summary, indent=2, default=str) + "\n")
    html_path = write_summary_html(out, summary)
    return BatchResult(summary, path, html_path, failed)
