"""``report.html``: one self-contained page of an evaluation, written beside ``metrics.json``.

The page opens offline and prints: plots are embedded as base64 ``data:`` URIs, the style sheet
is inline, there are no scripts, fonts or links to anything outside the file. It shows a header
(session, subject, calibration source, handctl version, git revision, date), a summary of the
headline figures against the targets of issues 3-6 with a pass/fail mark each, then one part per
section of ``metrics.json`` (``perception``, ``calibration``, ``glove``, ``local``, ``global``,
``timing`` and any other) with its numbers as tables and its plots.

Everything it shows comes from ``metrics.json``; every text is escaped. The page never fails on
the content: a missing key shows as ``n/a``, a missing section as unavailable, and a section it
cannot lay out as tables is shown as its raw JSON.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from handctl.errors import HandctlError

__all__ = [
    "REPORT_FILE",
    "SECTION_TITLES",
    "TARGETS",
    "SummaryRow",
    "Target",
    "render_html",
    "summary_rows",
    "write_html_report",
]

REPORT_FILE = "report.html"

SECTION_TITLES: dict[str, str] = {
    "perception": "Depth perception (Sec. 4.1)",
    "calibration": "User and rig calibration (Sec. 5.3)",
    "glove": "Glove model (Sec. 4.2)",
    "local": "Local hand fusion (Sec. 4.3)",
    "global": "Global hand tracking (Sec. 5.4)",
    "timing": "Timing",
}
"""The known sections of ``metrics.json``, in the order the page shows them."""

NO_TRUTH = "no ground truth in this session"
NOT_EVALUATED = "not evaluated in this run"
RIG_DEFAULTS = "rig defaults: generic glove model, default body proportions and mountings"

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SKIP_KEYS = frozenset({"plots", "definitions", "truth"})
_WIDE_KV = 12  # key/value tables longer than this are laid out three pairs to a row
_MATRIX_MAX_COLUMNS = 8
_LIST_SHOWN = 12


# -- reading the metrics --------------------------------------------------------------------------
def _get(data: Any, *path: str) -> Any:
    """``data[path[0]][path[1]]...``, or None when a step is missing or not a mapping."""
    for key in path:
        if not isinstance(data, Mapping) or key not in data:
            return None
        data = data[key]
    return data


def _num(value: Any) -> float | None:
    """A finite number, or the ``mean`` of a statistics table, else None."""
    if isinstance(value, Mapping):
        value = value.get("mean")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    f = float(value)
    return f if math.isfinite(f) else None


def _ratio(num: float | None, den: float | None) -> float | None:
    if num is None or den is None or den <= 0:
        return None
    return num / den


# -- the targets ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    """One headline figure and the issue's target for it.

    Attributes
    ----------
    section : str
        The ``metrics.json`` section it reads.
    figure : str
        What it is, for a person.
    value : callable
        ``value(section_dict) -> float or None`` (None: not in the metrics).
    limit : float
        The target, in the unit ``value`` returns.
    at_least : bool
        True: pass when ``value >= limit``; False: pass when ``value <= limit``.
    show : callable
        Formats a value of this figure (with its unit).
    detail : callable, optional
        ``detail(section_dict) -> str``: the numbers a ratio was formed from.
    needs_truth : bool
        Whether the figure needs ground truth (timing does not).
    issue : int
        The issue that set the target.
    headline : bool
        One of the few figures a one-screen summary (``handctl demo``) prints.
    """

    section: str
    figure: str
    value: Callable[[Mapping[str, Any]], float | None]
    limit: float
    at_least: bool
    show: Callable[[float], str]
    detail: Callable[[Mapping[str, Any]], str] | None = None
    needs_truth: bool = True
    issue: int = 0
    headline: bool = False

    @property
    def target_text(self) -> str:
        return ("≥ " if self.at_least else "≤ ") + self.show(self.limit)

    def passes(self, value: float) -> bool:
        return value >= self.limit if self.at_least else value <= self.limit


@dataclass(frozen=True)
class SummaryRow:
    """One line of the summary table.

    Attributes
    ----------
    section, figure : str
    value : float or None
        The figure (None: unavailable).
    shown : str
        The value as shown (with unit and the numbers behind a ratio), or why it is missing.
    target : str
    status : str
        ``pass``, ``fail`` or ``n/a``.
    headline : bool
        See :attr:`Target.headline`.
    """

    section: str
    figure: str
    value: float | None
    shown: str
    target: str
    status: str
    headline: bool = False


def _mm(v: float) -> str:
    return f"{v:.1f} mm"


def _m_as_mm(v: float) -> str:
    return f"{1e3 * v:.1f} mm"


def _m_as_cm(v: float) -> str:
    return f"{1e2 * v:.2f} cm"


def _deg(v: float) -> str:
    return f"{v:.2f}°"


def _plain(v: float) -> str:
    return f"{v:.3f}"


def _times(v: float) -> str:
    return f"{v:.2f}×"


def _rad(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.4f} rad"


def _segments_max_abs(s: Mapping[str, Any]) -> float | None:
    seg = s.get("segments_m")
    explicit = _num(_get(seg, "max_abs"))
    if explicit is not None or not isinstance(seg, Mapping):
        return explicit
    values = [_num(seg.get(f"l{i}")) for i in range(1, 7)]
    known = [abs(v) for v in values if v is not None]
    return max(known) if len(known) == len(values) else None


def _glove_mae(s: Mapping[str, Any], model: str) -> float | None:
    return _num(_get(s, "mae_rad", model))


def _local(s: Mapping[str, Any], metric: str, source: str) -> float | None:
    return _num(_get(s, metric, source))


def _local_ratio(metric: str) -> Callable[[Mapping[str, Any]], float | None]:
    def value(s: Mapping[str, Any]) -> float | None:
        depth, glove = _local(s, metric, "depth"), _local(s, metric, "glove")
        best = min((v for v in (depth, glove) if v is not None), default=None)
        return _ratio(_local(s, metric, "merged"), best)

    return value


def _local_detail(metric: str) -> Callable[[Mapping[str, Any]], str]:
    def detail(s: Mapping[str, Any]) -> str:
        glove_src = str(_get(s, "calibration_source", "glove_model") or "")
        # The fusion's glove may be the model recalibrated (handctl.fusion.learned_merge).
        glove = "glove (recalibrated)" if "recalibrated" in glove_src else "glove"
        merge = _get(s, "merge")
        merged = "merged" if merge is None else f"merged ({merge} merge)"
        return ", ".join(
            f"{name} {_rad(_local(s, metric, k))}"
            for k, name in (("merged", merged), ("depth", "depth"), ("glove", glove))
        )

    return detail


def _occluded_mean(s: Mapping[str, Any], source: str) -> float | None:
    return _num(_get(s, "position_error_m", source, "occluded", "mean"))


def _npose(location: str) -> Target:
    return Target(
        "calibration",
        f"N-pose mounting error, {location.replace('_', ' ')} IMU",
        lambda s: _num(_get(s, "npose_deg", location)),
        3.0,
        False,
        _deg,
        issue=4,
    )


TARGETS: tuple[Target, ...] = (
    Target(
        "perception",
        "joint error, mean",
        lambda s: _num(_get(s, "joint_error_mm", "mean")),
        15.0,
        False,
        _mm,
        issue=3,
        headline=True,
    ),
    Target(
        "perception",
        "confidence AUROC",
        lambda s: _num(s.get("confidence_auroc")),
        0.85,
        True,
        _plain,
        issue=3,
    ),
    Target(
        "perception",
        "occluded/out-of-view frames judged ambiguous",
        lambda s: _num(s.get("occluded_frames_ambiguous")),
        0.9,
        True,
        _plain,
        issue=3,
    ),
    Target(
        "perception",
        "clear frames judged confident",
        lambda s: _num(s.get("clear_frames_confident")),
        0.9,
        True,
        _plain,
        issue=3,
    ),
    _npose("head"),
    _npose("upper_arm"),
    _npose("forearm"),
    Target(
        "calibration",
        "camera-to-IMU rotation error",
        lambda s: _num(s.get("camera_imu_deg")),
        0.5,
        False,
        _deg,
        issue=4,
    ),
    Target(
        "calibration",
        "segment lengths, mean absolute error",
        lambda s: _num(_get(s, "segments_m", "mean_abs")),
        0.005,
        False,
        _m_as_mm,
        issue=4,
        headline=True,
    ),
    Target(
        "calibration",
        "segment lengths, largest error",
        _segments_max_abs,
        0.01,
        False,
        _m_as_mm,
        issue=4,
    ),
    Target(
        "calibration",
        "bone lengths, mean absolute error",
        lambda s: _num(_get(s, "bones_mm", "mean_abs")),
        3.0,
        False,
        _mm,
        issue=4,
    ),
    Target(
        "glove",
        "side-tuned / generic joint-angle MAE",
        lambda s: _ratio(_glove_mae(s, "side"), _glove_mae(s, "generic")),
        0.6,
        False,
        _times,
        detail=lambda s: (
            f"side {_rad(_glove_mae(s, 'side'))}, generic {_rad(_glove_mae(s, 'generic'))}"
        ),
        issue=5,
        headline=True,
    ),
    Target(
        "local",
        "merged / min(depth, glove) joint-angle MAE",
        _local_ratio("joint_mae_rad"),
        0.85,
        False,
        _times,
        detail=_local_detail("joint_mae_rad"),
        issue=6,
        headline=True,
    ),
    Target(
        "local",
        "merged / min(depth, glove) mean angle deviation (Table 4)",
        _local_ratio("mean_angle_dev_rad"),
        0.85,
        False,
        _times,
        detail=_local_detail("mean_angle_dev_rad"),
        issue=6,
    ),
    Target(
        "global",
        "fused hand position error, occluded, mean",
        lambda s: _occluded_mean(s, "fused"),
        0.03,
        False,
        _m_as_cm,
        issue=6,
        headline=True,
    ),
    Target(
        "global",
        "IMU-only error, manual / auto-calibrated segments (occluded mean)",
        lambda s: _ratio(_occluded_mean(s, "imu_manual"), _occluded_mean(s, "imu_auto")),
        2.5,
        True,
        _times,
        detail=lambda s: ", ".join(
            f"{k} {'n/a' if v is None else _m_as_cm(v)}"
            for k, v in (
                ("manual", _occluded_mean(s, "imu_manual")),
                ("auto", _occluded_mean(s, "imu_auto")),
            )
        ),
        issue=6,
    ),
    Target(
        "global",
        "largest jump when the camera sees the hand again",
        lambda s: _num(s.get("reacquire_jump_m")),
        0.02,
        False,
        _m_as_cm,
        issue=6,
    ),
    Target(
        "timing",
        "real-time factor",
        lambda s: _num(s.get("realtime_factor")),
        5.0,
        True,
        _times,
        needs_truth=False,
        issue=6,
        headline=True,
    ),
)
"""The headline figures and their targets (issues 3-6), in the summary's order."""


def _truth_absent(section: Any) -> bool:
    return isinstance(section, Mapping) and section.get("truth") == "absent"


def summary_rows(metrics: Mapping[str, Any]) -> list[SummaryRow]:
    """The summary table: every target with its value and a pass/fail mark.

    Parameters
    ----------
    metrics : mapping
        The whole ``metrics.json``.

    Returns
    -------
    list of SummaryRow
        One per :data:`TARGETS` entry; ``n/a`` (with the reason in ``shown``) where the
        section was not evaluated, has no ground truth, or lacks the figure.
    """
    rows: list[SummaryRow] = []
    for t in TARGETS:
        section = metrics.get(t.section)
        value: float | None = None
        if section is None:
            shown = NOT_EVALUATED
        elif not isinstance(section, Mapping):
            shown = "section unreadable"
        elif t.needs_truth and _truth_absent(section):
            shown = NO_TRUTH
        else:
            try:
                value = t.value(section)
            except (TypeError, ValueError, AttributeError):
                value = None
            shown = "not in the metrics" if value is None else t.show(value)
            if value is not None and t.detail is not None:
                shown += f" ({t.detail(section)})"
        status = "n/a" if value is None else ("pass" if t.passes(value) else "fail")
        rows.append(
            SummaryRow(t.section, t.figure, value, shown, t.target_text, status, t.headline)
        )
    return rows


# -- HTML pieces ----------------------------------------------------------------------------------
def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _is_scalar(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, float, str))


def _is_scalar_list(value: Any) -> bool:
    return isinstance(value, list) and all(_is_scalar(v) for v in value)


def _fmt(value: Any) -> str:
    """A value as (unescaped) text: numbers to 4 significant digits, None as n/a."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "n/a"
        if value != 0.0 and (abs(value) >= 1e5 or abs(value) < 1e-3):
            return f"{value:.3e}"
        return f"{value:.4g}"
    if isinstance(value, list):
        shown = ", ".join(_fmt(v) for v in value[:_LIST_SHOWN])
        more = len(value) - _LIST_SHOWN
        return shown + (f", … (+{more} more)" if more > 0 else "")
    return str(value)


def _cell(value: Any) -> str:
    cls = ' class="num"' if isinstance(value, (int, float)) and not isinstance(value, bool) else ""
    return f"<td{cls}>{_e(_fmt(value))}</td>"


def _kv_table(items: Sequence[tuple[str, Any]], caption: str = "") -> str:
    if not items:
        return ""
    cap = f"<caption>{_e(caption)}</caption>" if caption else ""
    per_row = 3 if len(items) > _WIDE_KV else 1
    rows = []
    for i in range(0, len(items), per_row):
        chunk = items[i : i + per_row]
        cells = "".join(f"<th>{_e(k)}</th>{_cell(v)}" for k, v in chunk)
        cells += "<td></td><td></td>" * (per_row - len(chunk))
        rows.append(f"<tr>{cells}</tr>")
    return f'<table class="kv">{cap}<tbody>{"".join(rows)}</tbody></table>'


def _matrix_table(
    caption: str, row_labels: list[str], columns: list[str], cells: list[dict[str, Any]]
) -> str:
    head = "".join(f"<th>{_e(c)}</th>" for c in columns)
    body = []
    for label, row in zip(row_labels, cells, strict=True):
        tds = "".join(_cell(row[c]) if c in row else "<td></td>" for c in columns)
        body.append(f"<tr><th>{_e(label)}</th>{tds}</tr>")
    return (
        f'<table class="matrix"><caption>{_e(caption)}</caption>'
        f"<thead><tr><th></th>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"
    )


def _leaves(
    value: Mapping[str, Any], prefix: tuple[str, ...] = ()
) -> list[tuple[tuple[str, ...], Any]]:
    """Every scalar (or list of scalars) below ``value`` with its key path; other lists as
    compact JSON text."""
    out: list[tuple[tuple[str, ...], Any]] = []
    for key, item in value.items():
        path = (*prefix, str(key))
        if isinstance(item, Mapping):
            if path[-1] in _SKIP_KEYS:
                continue
            out.extend(_leaves(item, path))
        elif _is_scalar(item) or _is_scalar_list(item):
            if path[-1] != "plots":
                out.append((path, item))
        else:
            out.append((path, json.dumps(item, separators=(",", ":"), default=str)))
    return out


def _columns(name: str, value: Mapping[str, Any]) -> str | None:
    """Parallel lists (``angle_names``, ``depth``, ``glove``, ... of one length) as one table
    with a row per name; None when ``value`` is not of that shape."""
    lists = {str(k): v for k, v in value.items() if isinstance(v, list)}
    if len(lists) != len(value) or len(lists) < 2 or not all(map(_is_scalar_list, lists.values())):
        return None
    lengths = {len(v) for v in lists.values()}
    names = [k for k, v in lists.items() if v and all(isinstance(x, str) for x in v)]
    if len(lengths) != 1 or lengths == {0} or not names:
        return None
    labels = [str(x) for x in lists[names[0]]]
    columns = [k for k in lists if k != names[0]]
    cells = [{c: lists[c][i] for c in columns} for i in range(len(labels))]
    return _matrix_table(name, labels, columns, cells)


def _dict_block(name: str, value: Mapping[str, Any]) -> str:
    """A nested table as HTML tables: groups of leaves that share their parent keys; groups
    with the same leaf names (``fused/visible: mean, median, p90``, ...) as one matrix;
    parallel lists as columns."""
    columnar = _columns(name, value)
    if columnar is not None:
        return columnar
    groups: dict[tuple[str, ...], dict[str, Any]] = {}
    for path, leaf in _leaves(value):
        groups.setdefault(path[:-1], {})[path[-1]] = leaf
    if not groups:
        return ""
    keysets = [list(g) for g in groups.values()]
    union: list[str] = []
    for ks in keysets:
        union.extend(k for k in ks if k not in union)
    shared = len(groups) >= 2 and all(len(ks) * 2 >= len(union) for ks in keysets)
    if shared:
        labels = [" / ".join(p) or "(all)" for p in groups]
        cells = list(groups.values())
        if len(union) > _MATRIX_MAX_COLUMNS and len(labels) <= _MATRIX_MAX_COLUMNS:
            # Many leaf names (per joint, per bone) and few groups: one column per group.
            transposed = [
                {lab: row[k] for lab, row in zip(labels, cells, strict=True) if k in row}
                for k in union
            ]
            return _matrix_table(name, union, labels, transposed)
        return _matrix_table(name, labels, union, cells)
    parts = []
    for prefix, leaves in groups.items():
        caption = " / ".join((name, *prefix))
        parts.append(_kv_table(list(leaves.items()), caption))
    return "".join(parts)


def _list_block(name: str, value: list[Any]) -> str:
    """A list of tables as one table (a row each); anything else as compact JSON."""
    if value and all(
        isinstance(v, Mapping) and all(_is_scalar(x) for x in v.values()) for v in value
    ):
        columns: list[str] = []
        for row in value:
            columns.extend(str(k) for k in row if str(k) not in columns)
        cells = [{str(k): v for k, v in row.items()} for row in value]
        return _matrix_table(name, [str(i) for i in range(len(value))], columns, cells)
    return _kv_table([(name, json.dumps(value, separators=(",", ":"), default=str))])


def _section_tables(section: Mapping[str, Any]) -> str:
    scalars = [
        (str(k), v)
        for k, v in section.items()
        if k not in _SKIP_KEYS and (_is_scalar(v) or _is_scalar_list(v))
    ]
    parts = [_kv_table(scalars, "figures")]
    for key, value in section.items():
        if key in _SKIP_KEYS:
            continue
        if isinstance(value, Mapping):
            parts.append(_dict_block(str(key), value))
        elif isinstance(value, list) and not _is_scalar_list(value):
            parts.append(_list_block(str(key), value))
    definitions = section.get("definitions")
    if isinstance(definitions, Mapping) and definitions:
        items = "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in definitions.items())
        parts.append(f'<h3>Definitions</h3><dl class="defs">{items}</dl>')
    return "".join(parts)


def _plot_paths(value: Any) -> list[str]:
    """Every entry of a ``plots`` list anywhere in a section, in order, once each."""
    found: list[str] = []
    if isinstance(value, Mapping):
        plots = value.get("plots")
        if isinstance(plots, list):
            found.extend(str(p) for p in plots if isinstance(p, (str, Path)))
        for key, item in value.items():
            if key != "plots":
                found.extend(_plot_paths(item))
    elif isinstance(value, list):
        for item in value:
            found.extend(_plot_paths(item))
    return list(dict.fromkeys(found))


def _figure(out_dir: Path, rel: str) -> str:
    """One plot as an embedded image, or a note saying why it is not there."""
    root = out_dir.resolve()
    path = (out_dir / rel).resolve()
    if not path.is_relative_to(root):
        return f'<p class="note">plot {_e(rel)} is outside the report folder (not embedded)</p>'
    try:
        data = path.read_bytes()
    except OSError:
        return f'<p class="note">plot {_e(rel)} is missing</p>'
    if not data.startswith(_PNG_SIGNATURE):
        return f'<p class="note">plot {_e(rel)} is not a PNG image (not embedded)</p>'
    uri = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
    return f'<figure><img src="{uri}" alt="{_e(rel)}"><figcaption>{_e(rel)}</figcaption></figure>'


def _raw_json(value: Any) -> str:
    try:
        text = json.dumps(value, indent=2, default=str)
    except (TypeError, ValueError):
        text = repr(value)
    return f'<pre class="raw">{_e(text)}</pre>'


def _unavailable(reason: str) -> str:
    return f'<p class="unavailable">Unavailable: {_e(reason)}.</p>'


def _section_html(name: str, section: Any, out_dir: Path, stamp: Any, run: Mapping) -> str:
    title = SECTION_TITLES.get(name, name)
    head = f'<section id="sec-{_e(name)}"><h2>{_e(title)}</h2>'
    # A section kept from an earlier run (metrics.json merges runs) says where it came from.
    earlier = isinstance(stamp, Mapping) and any(
        stamp.get(k) != run.get(k) for k in ("session", "created_utc") if k in stamp
    )
    if earlier:
        bits = [f"{k} {stamp[k]}" for k in ("session", "created_utc", "git_revision") if k in stamp]
        head += f'<p class="stamp">written from {_e("; ".join(bits))}</p>'
    if section is None:
        return head + _unavailable(NOT_EVALUATED) + "</section>"
    if not isinstance(section, Mapping):
        return (
            head
            + '<p class="note">This section is not a table; its raw JSON:</p>'
            + (_raw_json(section) + "</section>")
        )
    body = _unavailable(NO_TRUTH) if _truth_absent(section) else ""
    try:
        body += _section_tables(section)
        body += "".join(_figure(out_dir, p) for p in _plot_paths(section))
    except Exception:  # any odd structure must still give a page, never a traceback
        body = '<p class="note">This section could not be laid out as tables; its raw JSON:</p>'
        body += _raw_json(section)
    return head + body + "</section>"


def _glove_model_used(metrics: Mapping[str, Any]) -> str | None:
    """The glove model the fusion ran with, as its sections record it."""
    for name in ("local", "global"):
        used = _get(metrics, name, "calibration_source", "glove_model")
        if isinstance(used, str) and used:
            return used
    return None


def _calibration_source(metrics: Mapping[str, Any]) -> str:
    meta = metrics.get("meta") if isinstance(metrics.get("meta"), Mapping) else {}
    explicit = _get(meta, "calibration_source")
    profile = _get(metrics, "calibration", "profile")
    steps = _get(metrics, "calibration", "steps")
    if isinstance(explicit, str) and explicit:
        text = explicit
    elif isinstance(profile, str) and profile:
        text = profile
        if isinstance(steps, list) and steps:
            text += f" (steps: {', '.join(map(str, steps))})"
    elif not _get(meta, "subject"):
        text = "rig defaults (no subject profile)"
    else:
        text = f"profile of {_get(meta, 'subject')} (path not recorded)"
    glove = _glove_model_used(metrics)
    return text if glove is None else f"{text}; glove model: {glove}"


def _uses_rig_defaults(metrics: Mapping[str, Any]) -> bool:
    meta = metrics.get("meta")
    if not isinstance(meta, Mapping):
        return True
    return meta.get("rig_defaults") is True or not meta.get("subject")


def _header(metrics: Mapping[str, Any]) -> str:
    meta = metrics.get("meta") if isinstance(metrics.get("meta"), Mapping) else {}
    record = _get(meta, "session_record")
    session = str(_get(meta, "session") or "n/a")
    if isinstance(record, Mapping):
        what = ", ".join(
            f"{k} {record[k]}" for k in ("scenario", "subject", "seed", "rig") if k in record
        )
        if what:
            session += f" ({what})"
    rows = [
        ("session", session),
        ("subject", _get(meta, "subject") or "none (rig defaults)"),
        ("calibration source", _calibration_source(metrics)),
        ("handctl version", _get(meta, "handctl_version") or "n/a"),
        ("git revision", _get(meta, "git_revision") or "unknown"),
        ("date (UTC)", _get(meta, "created_utc") or "n/a"),
    ]
    cells = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    out = f'<table class="header"><tbody>{cells}</tbody></table>'
    if _uses_rig_defaults(metrics):
        out += f'<p class="note">Evaluated without a subject profile: {_e(RIG_DEFAULTS)}.</p>'
    return out


_MARKS = {"pass": "✓ pass", "fail": "✗ fail", "n/a": "– n/a"}


def _summary(metrics: Mapping[str, Any]) -> str:
    body = []
    for r in summary_rows(metrics):
        body.append(
            f'<tr class="{_e(r.status.replace("/", ""))}"><td>{_e(r.section)}</td>'
            f"<td>{_e(r.figure)}</td><td>{_e(r.shown)}</td><td>{_e(r.target)}</td>"
            f'<td class="mark">{_e(_MARKS[r.status])}</td></tr>'
        )
    return (
        '<section id="summary"><h2>Summary</h2><table class="summary"><thead><tr>'
        "<th>section</th><th>figure</th><th>value</th><th>target</th><th>result</th>"
        f"</tr></thead><tbody>{''.join(body)}</tbody></table></section>"
    )


_CSS = """
body { font-family: sans-serif; margin: 2em auto; max-width: 72em; padding: 0 1em;
       color: #111; background: #fff; line-height: 1.4; }
h1 { font-size: 1.6em; margin-bottom: 0.3em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #999; padding-bottom: 0.2em; margin-top: 2em; }
h3 { font-size: 1.05em; }
table { border-collapse: collapse; margin: 0.6em 0 1em 0; font-size: 0.9em; }
caption { text-align: left; font-weight: bold; padding: 0.2em 0; }
th, td { border: 1px solid #bbb; padding: 0.2em 0.5em; text-align: left; vertical-align: top; }
th { background: #f0f0f0; font-weight: normal; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
table.header th { width: 11em; }
tr.pass td.mark { color: #11661a; font-weight: bold; }
tr.fail td.mark { color: #a30000; font-weight: bold; }
tr.na td { color: #666; }
.unavailable { background: #f6f6f6; border-left: 4px solid #999; padding: 0.4em 0.8em; }
.note { background: #fff8e0; border-left: 4px solid #d9a400; padding: 0.4em 0.8em; }
.stamp { color: #555; font-size: 0.85em; margin-top: -0.5em; }
nav ul { padding-left: 1.2em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #555; }
dl.defs dt { font-weight: bold; margin-top: 0.4em; }
dl.defs dd { margin-left: 1.5em; }
pre.raw { background: #f6f6f6; padding: 0.6em; overflow-x: auto; font-size: 0.85em;
          white-space: pre-wrap; }
@media print {
  body { margin: 0; max-width: none; font-size: 10pt; }
  nav { display: none; }
  table, figure, pre { break-inside: avoid; }
  h2 { break-after: avoid; }
}
"""


def render_html(metrics: Mapping[str, Any], out_dir: str | Path) -> str:
    """The report page for ``metrics`` (plots are read relative to ``out_dir``).

    Parameters
    ----------
    metrics : mapping
        The content of ``metrics.json``.
    out_dir : str or Path
        The report folder (where the plots' relative paths start).

    Returns
    -------
    str
        A complete HTML document with no external references.
    """
    out = Path(out_dir)
    meta = metrics.get("meta") if isinstance(metrics.get("meta"), Mapping) else {}
    stamps = _get(meta, "sections") if isinstance(_get(meta, "sections"), Mapping) else {}
    names = [n for n in SECTION_TITLES]
    names += [str(k) for k in metrics if k != "meta" and k not in SECTION_TITLES]
    nav = "".join(
        f'<li><a href="#sec-{_e(n)}">{_e(SECTION_TITLES.get(n, n))}</a>'
        f"{'' if n in metrics else ' (unavailable)'}</li>"
        for n in names
    )
    sections = "".join(_section_html(n, metrics.get(n), out, stamps.get(n), meta) for n in names)
    subject = _get(meta, "subject")
    title = "handctl evaluation" + (f": {subject}" if subject else "")
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>"
        f"<h1>{_e(title)}</h1>{_header(metrics)}"
        f'<nav><ul><li><a href="#summary">Summary</a></li>{nav}</ul></nav>'
        f"{_summary(metrics)}{sections}</body></html>\n"
    )


def write_html_report(out_dir: str | Path) -> Path:
    """Write ``out_dir/report.html`` from ``out_dir/metrics.json`` and its plots.

    Parameters
    ----------
    out_dir : str or Path
        A report folder written by ``handctl eval``.

    Returns
    -------
    Path
        The page written.

    Raises
    ------
    HandctlError
        No ``metrics.json`` in the folder, a file that is not a JSON object, or a page that
        cannot be written.
    """
    from handctl.evaluation.report import METRICS_FILE, read_metrics
    from handctl.provenance import atomic_write_text

    out = Path(out_dir)
    if not (out / METRICS_FILE).is_file():
        raise HandctlError(f"no {METRICS_FILE} in {out}: run handctl eval into it first")
    metrics = read_metrics(out)
    return atomic_write_text(out / REPORT_FILE, render_html(metrics, out))
