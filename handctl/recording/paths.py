"""Where takes go by default: ``sessions/<subject>/<timestamp>_<scenario>.mcap``."""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path


def safe_name(text: str) -> str:
    """``text`` reduced to characters safe in a file name (letters, digits, ``-``, ``_``, ``.``)."""
    cleaned = re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.")
    return cleaned or "unnamed"


def default_session_path(
    root: Path, subject: str, scenario: str, now: dt.datetime | None = None
) -> Path:
    """The default output path of a take; a numeric suffix avoids overwriting an existing one."""
    stamp = (now or dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
    folder = root / safe_name(subject)
    path = folder / f"{stamp}_{safe_name(scenario)}.mcap"
    n = 1
    while path.exists():
        path = folder / f"{stamp}_{safe_name(scenario)}-{n}.mcap"
        n += 1
    return path
