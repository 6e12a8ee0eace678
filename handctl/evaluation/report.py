"""The outputs of ``handctl eval``: ``metrics.json`` written section by section, ``config.toml``.

``metrics.json`` holds one top-level object per part of the system (``perception``,
``calibration``, ``glove``, ``local``, ``global`` and ``timing`` as their issues land) plus
``meta`` (who wrote it, from which session, when). :func:`update_metrics` replaces the sections it
is given and keeps the others, so parts can be evaluated separately into one report folder.
Writes are atomic (temporary file, then rename): a crash never leaves half a report.
"""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from handctl.errors import HandctlError
from handctl.provenance import atomic_write_text, git_revision

__all__ = [
    "METRICS_FILE",
    "SECTIONS",
    "git_revision",
    "json_ready",
    "prepare_out_dir",
    "read_metrics",
    "update_metrics",
    "write_config",
]

METRICS_FILE = "metrics.json"
SECTIONS: tuple[str, ...] = (
    "perception",
    "calibration",
    "glove",
    "local",
    "global",
    "timing",
)
"""The sections of ``metrics.json``; a new part of the evaluation adds its name here."""


def json_ready(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as Python numbers and lists, NaN/inf as None.

    Strict JSON has no NaN; a metric that could not be computed is ``null``.
    """
    if isinstance(value, Mapping):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"cannot write {type(value).__name__} to metrics.json")


def prepare_out_dir(out_dir: str | Path) -> Path:
    """Create the report folder (and ``plots/``) and check that it is writable.

    Raises
    ------
    HandctlError
        The folder cannot be created or written to.
    """
    out = Path(out_dir)
    try:
        if out.exists() and not out.is_dir():
            raise HandctlError(f"cannot write the report to {out}: it is a file, not a folder")
        (out / "plots").mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-check-"):
            pass
    except OSError as exc:
        raise HandctlError(f"cannot write the report to {out}: {exc.strerror or exc}") from None
    return out


def read_metrics(out_dir: str | Path) -> dict[str, Any]:
    """The ``metrics.json`` of a report folder ({} when there is none).

    Raises
    ------
    HandctlError
        The file exists but is not a JSON object.
    """
    path = Path(out_dir) / METRICS_FILE
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HandctlError(f"cannot read {path}: {exc}") from None
    if not isinstance(data, dict):
        raise HandctlError(f"{path} is not a JSON object")
    return data


def update_metrics(
    out_dir: str | Path, sections: Mapping[str, Mapping[str, Any]], meta: Mapping[str, Any]
) -> dict[str, Any]:
    """Write ``sections`` into ``out_dir/metrics.json``, keeping the sections already there.

    Parameters
    ----------
    out_dir : str or Path
        The report folder (must exist).
    sections : mapping
        Section name (one of :data:`SECTIONS`) to its JSON-ready content; each replaces the
        section of that name.
    meta : mapping
        Facts about this run (session, handctl version, git revision, time): the new ``meta``,
        whose ``sections`` entry keeps, per section, the ``session``, ``created_utc`` and
        ``git_revision`` of the run that wrote it.

    Returns
    -------
    dict
        The whole report as written.

    Raises
    ------
    ValueError
        A section name outside :data:`SECTIONS` (a programming error, not a user's).
    HandctlError
        The file cannot be read or written.
    """
    unknown = sorted(set(sections) - set(SECTIONS))
    if unknown:
        raise ValueError(f"unknown metrics sections {unknown}; known: {list(SECTIONS)}")
    report = read_metrics(out_dir)
    old_meta = report.get("meta") if isinstance(report.get("meta"), dict) else {}
    written_by = dict(old_meta.get("sections", {})) if isinstance(old_meta, dict) else {}
    run_meta = json_ready(dict(meta))
    stamp = {k: run_meta[k] for k in ("session", "created_utc", "git_revision") if k in run_meta}
    for name in sections:
        written_by[name] = stamp
    for name, content in sections.items():
        report[name] = json_ready(dict(content))
    report["meta"] = {**run_meta, "sections": written_by}
    ordered = {k: report[k] for k in ("meta", *SECTIONS) if k in report}
    ordered.update({k: v for k, v in report.items() if k not in ordered})
    text = json.dumps(ordered, indent=2, allow_nan=False) + "\n"
    atomic_write_text(Path(out_dir) / METRICS_FILE, text)
    return ordered


def write_config(out_dir: str | Path, config: Any, header: str) -> Path:
    """Write the resolved options of a run as ``out_dir/config.toml`` (documented fields).

    Parameters
    ----------
    config
        A dataclass with documented fields (``handctl.config.doc_field``).
    header : str
        Comment lines at the top (command, revision).
    """
    from handctl.config import dump_toml

    path = Path(out_dir) / "config.toml"
    atomic_write_text(path, dump_toml(config, header=header))
    return path
