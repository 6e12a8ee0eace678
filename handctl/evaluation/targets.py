"""The headline figures of an evaluation and their targets (issues 3-6), read from ``metrics.json``.

One :class:`Target` per figure says which section it reads, how to compute it, its limit, how
to show it to a person (mm, cm and degrees, never raw metres or radians), the paper's figure for
the same quantity where the paper reports one, and a sentence saying what it measures.
:func:`summary_rows` scores a whole ``metrics.json``; ``report.html``
(:mod:`handctl.evaluation.html_report`) and ``handctl demo``'s terminal summary both show its
rows.

The paper's figures (Gosala et al. 2021): denseReg's joint error (< 10 mm, Sec. 6.2; 10.2 mm on
NYU in denseReg's own paper), side-tuned / generic glove error 0.209 / 0.361 rad = 12.0° / 20.7°
(Table 5),
merged / best single mean-angle deviation 0.84-0.93x over the three runs of Table 4, the fused
hand position error with the camera blind 5.77 cm and the hand-measured body's 15.68 cm
(Fig. 14, Sec. 6.2).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "NOT_EVALUATED",
    "NO_TRUTH",
    "TARGETS",
    "SummaryRow",
    "Target",
    "get",
    "number",
    "summary_rows",
]

NO_TRUTH = "no ground truth in this session"
NOT_EVALUATED = "not evaluated in this run"


# -- reading the metrics --------------------------------------------------------------------------
def get(data: Any, *path: str) -> Any:
    """``data[path[0]][path[1]]...``, or None when a step is missing or not a mapping."""
    for key in path:
        if not isinstance(data, Mapping) or key not in data:
            return None
        data = data[key]
    return data


def number(value: Any) -> float | None:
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


# -- how figures are shown ------------------------------------------------------------------------
def mm(v: float) -> str:
    """A length already in mm."""
    return f"{v:.1f} mm"


def m_as_mm(v: float) -> str:
    """A length in m, shown in mm."""
    return f"{1e3 * v:.1f} mm"


def m_as_cm(v: float) -> str:
    """A length in m, shown in cm."""
    return f"{1e2 * v:.2f} cm"


def deg(v: float) -> str:
    """An angle already in degrees."""
    return f"{v:.2f}°"


def rad_as_deg(v: float | None) -> str:
    """An angle in rad, shown in degrees (n/a for None)."""
    return "n/a" if v is None else f"{math.degrees(v):.1f}°"


def share(v: float) -> str:
    """A fraction in [0, 1], shown in percent."""
    return f"{100 * v:.0f} %"


def plain(v: float) -> str:
    """A dimensionless score."""
    return f"{v:.2f}"


def times(v: float) -> str:
    """A ratio."""
    return f"{v:.2f}×"


# -- the targets ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Target:
    """One headline figure and the issue's target for it.

    Attributes
    ----------
    section : str
        The ``metrics.json`` section it reads.
    figure : str
        What it is, precisely (the summary table's row, ``handctl demo``'s line).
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
        One of the few figures of the report's first screen and ``handctl demo``'s summary.
    title : str
        A short name for a person (the report's headline cards); ``figure`` when empty.
    what : str
        One sentence: what the figure measures and why it matters.
    paper : str
        The paper's figure for the same quantity, with where it is reported; empty if none.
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
    title: str = ""
    what: str = ""
    paper: str = ""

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
    title, what, paper : str
        See :class:`Target`.
    value_text : str
        The value alone with its unit (no detail), or ``n/a``.
    """

    section: str
    figure: str
    value: float | None
    shown: str
    target: str
    status: str
    headline: bool = False
    title: str = ""
    what: str = ""
    paper: str = ""
    value_text: str = "n/a"


def _segments_max_abs(s: Mapping[str, Any]) -> float | None:
    seg = s.get("segments_m")
    explicit = number(get(seg, "max_abs"))
    if explicit is not None or not isinstance(seg, Mapping):
        return explicit
    values = [number(seg.get(f"l{i}")) for i in range(1, 7)]
    known = [abs(v) for v in values if v is not None]
    return max(known) if len(known) == len(values) else None


def _glove_mae(s: Mapping[str, Any], model: str) -> float | None:
    return number(get(s, "mae_rad", model))


def _local(s: Mapping[str, Any], metric: str, source: str) -> float | None:
    return number(get(s, metric, source))


def _local_ratio(metric: str) -> Callable[[Mapping[str, Any]], float | None]:
    def value(s: Mapping[str, Any]) -> float | None:
        depth, glove = _local(s, metric, "depth"), _local(s, metric, "glove")
        best = min((v for v in (depth, glove) if v is not None), default=None)
        return _ratio(_local(s, metric, "merged"), best)

    return value


def _local_detail(metric: str) -> Callable[[Mapping[str, Any]], str]:
    def detail(s: Mapping[str, Any]) -> str:
        glove_src = str(get(s, "calibration_source", "glove_model") or "")
        # The fusion's glove may be the model recalibrated (handctl.fusion.learned_merge).
        glove = "glove (recalibrated)" if "recalibrated" in glove_src else "glove"
        merge = get(s, "merge")
        merged = "merged" if merge is None else f"merged ({merge} merge)"
        return ", ".join(
            f"{name} {rad_as_deg(_local(s, metric, k))}"
            for k, name in (("merged", merged), ("depth", "depth"), ("glove", glove))
        )

    return detail


def _occluded_mean(s: Mapping[str, Any], source: str) -> float | None:
    return number(get(s, "position_error_m", source, "occluded", "mean"))


def _imu_only(s: Mapping[str, Any]) -> tuple[float | None, float | None, bool]:
    """Occluded means of the manual and auto IMU-only skeletons, m, and whether they are the
    ``_headed`` ones (each IMU corrected by the heading bias the global EKF learnt), which are
    taken when the metrics have them; else the raw ones (metrics written before heading biases;
    the paper's filter)."""
    auto = _occluded_mean(s, "imu_auto_headed")
    if auto is not None:
        return _occluded_mean(s, "imu_manual_headed"), auto, True
    return _occluded_mean(s, "imu_manual"), _occluded_mean(s, "imu_auto"), False


def _imu_only_detail(s: Mapping[str, Any]) -> str:
    manual, auto, headed = _imu_only(s)
    parts = [
        f"{k} {'n/a' if v is None else m_as_cm(v)}" for k, v in (("manual", manual), ("auto", auto))
    ]
    if headed:
        raw = _ratio(_occluded_mean(s, "imu_manual"), _occluded_mean(s, "imu_auto"))
        parts.append(f"without heading offsets {'n/a' if raw is None else times(raw)}")
    return ", ".join(parts)


def _mounting(s: Mapping[str, Any], location: str) -> float | None:
    """The mounting tracking uses: refined when the profile has it, else the N-pose's."""
    refined = number(get(s, "mounting_deg", location))
    return refined if refined is not None else number(get(s, "npose_deg", location))


def _mounting_target(location: str) -> Target:
    where = location.replace("_", " ")

    def detail(s: Mapping[str, Any]) -> str:
        raw = number(get(s, "npose_deg", location))
        refined = get(s, "mounting_deg", location) is not None
        return (
            f"{'refined' if refined else 'N-pose'}; N-pose (Eq. 9) "
            f"{'n/a' if raw is None else deg(raw)}"
        )

    return Target(
        "calibration",
        f"mounting error used for tracking, {where} IMU",
        lambda s: _mounting(s, location),
        3.0,
        False,
        deg,
        detail=detail,
        issue=4,
        title=f"{where} IMU mounting",
        what=f"How far the {where} IMU's mounting on the body that tracking uses is off: the "
        "N-pose's (Eq. 9), refined on the camera's wrist positions, the elbow and the wrist.",
    )


TARGETS: tuple[Target, ...] = (
    Target(
        "perception",
        "joint error, mean",
        lambda s: number(get(s, "joint_error_mm", "mean")),
        15.0,
        False,
        mm,
        issue=3,
        headline=True,
        title="Depth camera: joint error",
        what="Mean 3-D distance between the 23 joints the depth network finds and the true "
        "ones, over frames where the hand is in view.",
        paper="denseReg < 10 mm (Sec. 6.2)",
    ),
    Target(
        "perception",
        "confidence AUROC",
        lambda s: number(s.get("confidence_auroc")),
        0.85,
        True,
        plain,
        issue=3,
        title="Confidence separates good joints from bad",
        what="Area under the ROC curve of α: 1 when every joint within 10 mm is more confident "
        "than every joint off by over 20 mm, 0.5 for a coin toss.",
    ),
    Target(
        "perception",
        "occluded/out-of-view frames judged ambiguous",
        lambda s: number(s.get("occluded_frames_ambiguous")),
        0.9,
        True,
        share,
        issue=3,
        title="Blind frames judged ambiguous",
        what="Share of frames where the hand is covered or out of view that the depth path "
        "correctly refuses to trust.",
    ),
    Target(
        "perception",
        "clear frames judged confident",
        lambda s: number(s.get("clear_frames_confident")),
        0.9,
        True,
        share,
        issue=3,
        title="Clear frames judged confident",
        what="Share of frames with the hand fully in view where the depth pose is trusted.",
    ),
    _mounting_target("head"),
    _mounting_target("upper_arm"),
    _mounting_target("forearm"),
    Target(
        "calibration",
        "camera-to-IMU rotation error",
        lambda s: number(s.get("camera_imu_deg")),
        0.5,
        False,
        deg,
        issue=4,
        title="Camera-to-IMU rotation",
        what="Error of the rotation between the depth camera and the head IMU, estimated from "
        "the AprilTag board.",
    ),
    Target(
        "calibration",
        "segment lengths, mean absolute error",
        lambda s: number(get(s, "segments_m", "mean_abs")),
        0.005,
        False,
        m_as_mm,
        issue=4,
        headline=True,
        title="Body measured automatically",
        what="Mean error of the six arm and head segment lengths handctl estimated from the "
        "user's movement (no tape measure).",
    ),
    Target(
        "calibration",
        "segment lengths, largest error",
        _segments_max_abs,
        0.01,
        False,
        m_as_mm,
        issue=4,
        title="Worst segment length",
        what="The largest error among the six estimated segment lengths.",
    ),
    Target(
        "calibration",
        "bone lengths, mean absolute error",
        lambda s: number(get(s, "bones_mm", "mean_abs")),
        3.0,
        False,
        mm,
        issue=4,
        title="Finger bone lengths",
        what="Mean error of the 15 finger bone lengths measured from confident depth frames.",
    ),
    Target(
        "glove",
        "side-tuned / generic joint-angle MAE",
        lambda s: _ratio(_glove_mae(s, "side"), _glove_mae(s, "generic")),
        0.6,
        False,
        times,
        detail=lambda s: (
            f"side {rad_as_deg(_glove_mae(s, 'side'))}, "
            f"generic {rad_as_deg(_glove_mae(s, 'generic'))}"
        ),
        issue=5,
        headline=True,
        title="Glove personalised to the user",
        what="Joint-angle error of the glove model side-tuned to this user with depth labels, "
        "as a share of the generic model's error (smaller is better).",
        paper="0.58× (12.0° / 20.7°, Table 5)",
    ),
    Target(
        "local",
        "merged / min(depth, glove) joint-angle MAE",
        _local_ratio("joint_mae_rad"),
        0.85,
        False,
        times,
        detail=_local_detail("joint_mae_rad"),
        issue=6,
        headline=True,
        title="Depth and glove merged",
        what="Joint-angle error of the merged hand pose as a share of the better of depth and "
        "glove alone, over frames the camera sees (below 1: the merge beats both).",
    ),
    Target(
        "local",
        "merged / min(depth, glove) mean angle deviation (Table 4)",
        _local_ratio("mean_angle_dev_rad"),
        0.85,
        False,
        times,
        detail=_local_detail("mean_angle_dev_rad"),
        issue=6,
        title="Merged mean-angle deviation",
        what="The paper's Table 4 measure: deviation of the mean of the 21 angles, merged "
        "over the better single source.",
        paper="0.84-0.93× (Table 4, runs 1-3)",
    ),
    Target(
        "global",
        "fused hand position error, occluded, mean",
        lambda s: _occluded_mean(s, "fused"),
        0.03,
        False,
        m_as_cm,
        issue=6,
        headline=True,
        title="Hand position with the camera blind",
        what="Mean error of the tracked hand position while the camera does not see the hand "
        "(IMUs and the calibrated body alone).",
        paper="5.77 cm (Fig. 14)",
    ),
    Target(
        "global",
        "IMU-only error, manual / auto-calibrated segments (occluded mean)",
        lambda s: _ratio(*_imu_only(s)[:2]),
        2.5,
        True,
        times,
        detail=_imu_only_detail,
        issue=6,
        title="Auto-calibration against a tape measure",
        what="How many times larger the blind-camera position error is with hand-measured "
        "segment lengths than with the automatically calibrated ones (the IMU-only skeletons "
        "with the heading offsets the filter learnt while the camera saw the hand).",
        paper="2.72× (15.68 / 5.77 cm, Sec. 6.2)",
    ),
    Target(
        "global",
        "largest jump when the camera sees the hand again",
        lambda s: number(s.get("reacquire_jump_m")),
        0.02,
        False,
        m_as_cm,
        issue=6,
        title="Jump when the camera sees the hand again",
        what="The largest step of the tracked position when the camera finds the hand after "
        "losing it.",
    ),
    Target(
        "timing",
        "real-time factor",
        lambda s: number(s.get("realtime_factor")),
        5.0,
        True,
        times,
        needs_truth=False,
        issue=6,
        headline=True,
        title="Speed",
        what="Seconds of recording replayed through perception and fusion per second of "
        "computing (above 1: faster than real time).",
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
            SummaryRow(
                t.section,
                t.figure,
                value,
                shown,
                t.target_text,
                status,
                t.headline,
                t.title or t.figure,
                t.what,
                t.paper,
                "n/a" if value is None else t.show(value),
            )
        )
    return rows
