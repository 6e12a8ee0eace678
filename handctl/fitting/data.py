"""The fits' training data: one user folder per simulated user (``handctl fit data``).

:func:`make_user_data` makes one user's folder (:mod:`handctl.fitting.inputs` says what the fits
read from it): the whole demo run (:func:`handctl.pipeline.demo.run_demo`: calibration take,
AprilTag take, calibration, side-tuning on the depth labels, test take and its evaluation), then
the test take's depth track (``test.track.npz``); then it removes what no fit reads (the report
and the two calibration takes, about 1.5 GB of a user's 2 GB). It depends on its arguments and
the shipped artifacts alone and touches nothing outside its folder, so a process pool can map it
over users; :func:`make_data` maps it in this process. A folder is finished when its
``fit-data.json`` lies beside the rest; a user whose folder is finished with the same inputs (the
plan, the device and the sha256 of the artifacts the run goes through) is kept, so an
interrupted run goes on where it stopped, and a new depth network or label prior remakes every
user.

Users the depth network was trained on are refused (no fit may see them,
:func:`~handctl.fitting.inputs.check_training_subject`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import shutil
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from handctl.errors import ConfigError, HandctlError
from handctl.fitting.inputs import depth_training_subjects, load_track
from handctl.parallel.engine import Engine
from handctl.pipeline.demo import DEFAULT_PLAN, QUICK_PLAN, demo_artifacts, run_demo
from handctl.provenance import atomic_write_text, utc_now

__all__ = [
    "FINISHED_FILE",
    "UserData",
    "check_users",
    "data_folders",
    "make_data",
    "make_user_data",
    "parse_users",
]

FINISHED_FILE = "fit-data.json"
# The files a user folder holds; a folder holding others is not removed to be made again.
_FOLDER_ENTRIES = frozenset(
    {"sessions", "subjects", "report", "demo.json", "test.track.npz", "test.inputs.npz"}
)
# What the fits read (handctl.fitting.inputs): the rest is removed once the folder is made.
_TEST_TAKE = "test.mcap"
_UNREAD = ("report",)
_RANGE = re.compile(r"^(?P<prefix>[A-Za-z][\w-]*?-)(?P<a>\d+)\.\.(?:(?P=prefix))?(?P<b>\d+)$")

Progress = Callable[[str, float, float], None]


def parse_users(spec: str) -> list[str]:
    """User names from ``train-0480..0527`` (or ``train-0480..train-0527``), comma-separated
    names and ranges, in order and without repeats.

    Raises
    ------
    ConfigError
        An empty spec or a range that runs backwards.
    """
    users: list[str] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        m = _RANGE.match(part)
        if m is None:
            if ".." in part:
                raise ConfigError(f"--users: {part!r} is not a range such as train-0480..0527")
            users.append(part)
            continue
        a, b = int(m["a"]), int(m["b"])
        if b < a:
            raise ConfigError(f"--users: the range {part!r} runs backwards")
        width = len(m["a"])
        users += [f"{m['prefix']}{i:0{width}d}" for i in range(a, b + 1)]
    if not users:
        raise ConfigError("--users names no user")
    return list(dict.fromkeys(users))


@dataclasses.dataclass(frozen=True)
class UserData:
    """One user's outcome.

    Attributes
    ----------
    user : str
    folder : Path
    status : str
        ``made``, ``kept`` (finished before with the same inputs) or ``failed``.
    seconds : float
        Wall time of this call, s.
    message : str
        Why it failed (empty otherwise).
    """

    user: str
    folder: Path
    status: str
    seconds: float
    message: str = ""


def _inputs(user: str, quick: bool, device: str, glove_base: Path | None) -> dict[str, Any]:
    """What a finished folder must have been made with to be kept."""
    return {
        "subject": user,
        "plan": dataclasses.asdict(QUICK_PLAN if quick else DEFAULT_PLAN),
        "device": device,
        "artifacts": demo_artifacts(glove_base),
    }


def _finished_with(folder: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((folder / FINISHED_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc.get("inputs") if isinstance(doc, dict) else None


def _clear(folder: Path) -> None:
    """Remove an unfinished or outdated user folder, if it holds only what this step writes."""
    if not folder.exists():
        return
    if not folder.is_dir():
        raise ConfigError(f"{folder} is a file, not a user folder")
    entries = {p.name for p in folder.iterdir()} - {FINISHED_FILE}
    foreign = sorted(entries - _FOLDER_ENTRIES)
    if foreign:
        raise ConfigError(
            f"{folder} holds files a user folder does not ({', '.join(foreign)}); move them or "
            "choose another --out"
        )
    (folder / FINISHED_FILE).unlink(missing_ok=True)  # unfinished from here on
    for name in entries:
        path = folder / name
        shutil.rmtree(path) if path.is_dir() else path.unlink()


def _remove_unread(folder: Path) -> None:
    """Remove from a made user folder what no fit reads: the report and every take but the
    test take."""
    for name in _UNREAD:
        path = folder / name
        shutil.rmtree(path) if path.is_dir() else path.unlink(missing_ok=True)
    for path in (folder / "sessions").iterdir():
        if path.name != _TEST_TAKE:
            shutil.rmtree(path) if path.is_dir() else path.unlink()


def make_user_data(
    user: str,
    out: Path,
    *,
    quick: bool = False,
    device: str = "cpu",
    glove_base: Path | None = None,
    progress: Progress | None = None,
) -> UserData:
    """Make (or keep) one user's folder ``out/USER`` (module docstring).

    Parameters
    ----------
    user : str
        The simulated user.
    out : Path
        The data folder; the user's folder is ``out/USER``.
    quick : bool
        The demo's reduced plan (tests, trials) instead of the full one.
    device : str
        ``cpu`` or ``cuda``.
    glove_base : Path, optional
        The base glove model to side-tune (default: the shipped one).
    progress : callable, optional
        ``progress(stage, done, total)`` while it works.

    Returns
    -------
    UserData

    Raises
    ------
    HandctlError
        A bad option or a failed stage (the message names the stage).
    """
    t0 = time.perf_counter()
    folder = out / user
    inputs = _inputs(user, quick, device, glove_base)
    if _finished_with(folder) == inputs and (folder / "test.track.npz").is_file():
        return UserData(user, folder, "kept", time.perf_counter() - t0)
    _clear(folder)
    update = progress or (lambda _s, _d, _t: None)
    run_demo(
        folder,
        subject=user,
        quick=quick,
        device=device,
        glove_base=glove_base,
        progress=lambda: contextlib.nullcontext(update),
    )
    update("depth track of the test take", 0.0, 1.0)
    load_track(folder / "sessions" / _TEST_TAKE, folder / "test.track.npz")
    update("depth track of the test take", 1.0, 1.0)
    _remove_unread(folder)
    doc = {"inputs": inputs, "created_utc": utc_now()}
    atomic_write_text(folder / FINISHED_FILE, json.dumps(doc, indent=2) + "\n")
    return UserData(user, folder, "made", time.perf_counter() - t0)


def check_users(users: Iterable[str]) -> list[str]:
    """``users`` as a list, refusing those the depth network was trained on.

    Raises
    ------
    ConfigError
        One of them is a training subject of the shipped depth network.
    """
    users = list(users)
    seen = depth_training_subjects()
    trained = [u for u in users if u in seen]
    if trained:
        raise ConfigError(
            f"the depth network was trained on renders of {', '.join(trained[:3])}"
            f"{' ...' if len(trained) > 3 else ''}: no fit may use them; choose users it never "
            "saw (e.g. train-0480 on)"
        )
    return users


def _user_task(args: tuple[str, Path, bool, str, Path | None]) -> UserData:
    """:func:`make_user_data` as one engine task (no stage progress across processes)."""
    user, out, quick, device, glove_base = args
    return make_user_data(user, out, quick=quick, device=device, glove_base=glove_base)


def make_data(
    users: Iterable[str],
    out: Path,
    *,
    quick: bool = False,
    device: str = "cpu",
    glove_base: Path | None = None,
    progress: Progress | None = None,
    log: Callable[[str], None] | None = None,
    engine: Engine | None = None,
) -> list[UserData]:
    """:func:`make_user_data` of every user; a user that fails is reported (``failed``) and the
    rest go on.

    Parameters
    ----------
    users : iterable of str
    out : Path
        The data folder (created; on storage every worker reaches, for Ray).
    quick, device, glove_base
        See :func:`make_user_data`.
    progress : callable, optional
        ``progress(task, done, total)``: the task ``users`` over the users, and (in this
        process only) the current user's stage.
    log : callable, optional
        One line per user.
    engine : Engine, optional
        Where the users are made, several at once (:mod:`handctl.parallel.engine`: a process
        pool, Ray); the caller closes it. Default: one after the other in this process. Each
        user's folder is the same whichever runs it (each is a deterministic function of the
        user and the inputs).

    Raises
    ------
    ConfigError
        A user the depth network was trained on, or an unusable ``out``.
    """
    users = check_users(users)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create {out}: {exc.strerror or exc}") from None
    update = progress or (lambda _t, _d, _n: None)
    say = log or (lambda _m: None)
    done: list[UserData] = []
    if engine is not None:
        update("users", 0, len(users))
        tasks = [(user, out, quick, device, glove_base) for user in users]
        rows: dict[int, UserData] = {}
        for outcome in engine.map(_user_task, tasks, gpus=1.0 if device != "cpu" else 0.0):
            user = users[outcome.index]
            if outcome.traceback is not None:  # a bug: keep where it happened
                raise RuntimeError(f"{user}: {outcome.error}\n{outcome.traceback}")
            row = (
                outcome.value
                if outcome.ok
                else UserData(user, out / user, "failed", 0.0, outcome.error or "")
            )
            rows[outcome.index] = row
            say(f"{row.user}: {row.status}" + (f" ({row.message})" if row.message else ""))
            update("users", len(rows), len(users))
        return [rows[i] for i in range(len(users))]
    for i, user in enumerate(users):
        update("users", i, len(users))
        try:
            row = make_user_data(
                user,
                out,
                quick=quick,
                device=device,
                glove_base=glove_base,
                progress=lambda stage, d, n, _u=user: update(f"{_u}: {stage}", d, n),
            )
        except HandctlError as exc:
            row = UserData(user, out / user, "failed", 0.0, str(exc))
        done.append(row)
        say(f"{row.user}: {row.status}" + (f" ({row.message})" if row.message else ""))
    update("users", len(users), len(users))
    return done


def data_folders(paths: Iterable[str | Path]) -> list[Path]:
    """The finished user folders among ``paths``: each path is a user folder, or a data folder
    whose finished user folders (:data:`FINISHED_FILE`) are taken in name order.

    Raises
    ------
    ConfigError
        A path that is neither, or no folder at all.
    """
    folders: list[Path] = []
    for p in map(Path, paths):
        if (p / "demo.json").is_file():
            folders.append(p)
        elif p.is_dir():
            found = sorted(c for c in p.iterdir() if (c / FINISHED_FILE).is_file())
            if not found:
                raise ConfigError(f"{p} holds no finished user folder (see handctl fit data)")
            folders += found
        else:
            raise ConfigError(f"{p} is not a user folder or a data folder")
    if not folders:
        raise ConfigError("no user folders given")
    return list(dict.fromkeys(folders))
