"""``report.html``: one self-contained page of an evaluation, written for a person.

The page opens offline and prints: plots are embedded as base64 ``data:`` URIs, the style sheet
is inline, there are no scripts, fonts or links to anything outside the file, and it reads on a
phone (a viewport meta tag; wide tables scroll sideways inside their own box).

Its order answers "how good was this take" first:

1. a title with the take, the subject and when it was evaluated;
2. the **verdict** (``id="verdict"``, on the first screen): how many headline targets were met,
   and a card per headline figure with its value, its target, the paper's figure and one
   sentence saying what it measures (:mod:`handctl.evaluation.targets`);
3. every target in one table;
4. a part per section of ``metrics.json`` (depth perception, calibration, glove, local fusion,
   global tracking, timing): a short explanation, its figures with human names and units (mm,
   cm, °), a few tables where a table is the best view, and its plots with real captions;
5. folded away at the end: provenance (session file, models, versions) and the raw numbers of
   every section as JSON.

Everything it shows comes from ``metrics.json``; every text is escaped. The page never fails on
the content: a missing key is left out (or shown as ``n/a`` in the targets), a missing section
is marked unavailable, and a section it cannot lay out keeps only its raw numbers.
"""

from __future__ import annotations

import base64
import html
import json
import math
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from handctl.body.hand import FINGERS, JOINT_NAMES
from handctl.errors import HandctlError
from handctl.evaluation.names import (
    FINGER_LABELS,
    SOURCE_LABELS,
    VIEW_STATE_LABELS,
    angle_label,
    bone_label,
    joint_label,
    segment_label,
)
from handctl.evaluation.targets import (
    NO_TRUTH,
    NOT_EVALUATED,
    TARGETS,
    SummaryRow,
    Target,
    get,
    number,
    rad_as_deg,
    share,
    summary_rows,
)

__all__ = [
    "NOT_EVALUATED",
    "NO_TRUTH",
    "REPORT_FILE",
    "RIG_DEFAULTS",
    "SECTION_TITLES",
    "TARGETS",
    "SummaryRow",
    "Target",
    "caption",
    "document",
    "render_html",
    "summary_rows",
    "table",
    "write_html_report",
]

REPORT_FILE = "report.html"

SECTION_TITLES: dict[str, str] = {
    "perception": "Depth camera: the hand pose in each frame",
    "calibration": "Calibration of the user and the rig",
    "glove": "Glove: joint angles from the stretch sensors",
    "local": "Depth and glove merged",
    "global": "Where the hand is: global tracking",
    "timing": "Speed",
}
"""The known sections of ``metrics.json``, in the order the page shows them."""

RIG_DEFAULTS = "rig defaults: generic glove model, default body proportions and mountings"

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

_EXPLAIN: dict[str, str] = {
    "perception": (
        "Each depth frame is searched for the hand, cropped around it, and a neural network "
        "(after denseReg) predicts the 23 joints of the hand. Each joint also gets a confidence "
        "α between 0 and 1, read from the shape of the network's heatmap (paper Sec. 4.1); a "
        "finger or the whole hand with too little confidence is marked ambiguous and left to "
        "the glove. Errors are measured against the simulator's ground truth, over frames where "
        "the hand is in view and not covered."
    ),
    "calibration": (
        "Before tracking, handctl measures the user and the rig from the recordings alone "
        "(Sec. 5.3): how each IMU sits on the body (from a short N-pose hold), the rotation "
        "between the camera and the head IMU (from views of an AprilTag board), the lengths of "
        "the six head and arm segments (a Kalman filter over the user's movement) and the 15 "
        "finger bone lengths (from confident depth frames). Errors are against the simulator's "
        "truth; a positive length error means the estimate is too long."
    ),
    "glove": (
        "The glove's stretch sensors are mapped to the hand's 21 joint angles by a network. The "
        "generic model was trained on many users; personalisation side-tunes it to this user "
        "with labels made from the depth camera, without any ground truth (Sec. 4.2). Errors "
        "are mean absolute joint-angle errors against the simulator's truth over the whole take."
    ),
    "local": (
        "While the camera sees the hand, every camera frame's depth pose is merged with the "
        "glove's pose, joint angle by joint angle, trusting depth where its confidence is high "
        "(Sec. 4.3). Out of view the glove alone gives the pose. Errors are joint-angle errors "
        "against the truth over the frames the camera sees; the merge should beat both sources."
    ),
    "global": (
        "The hand's position in the room comes from the three IMUs through the calibrated arm "
        "model, corrected by the camera whenever it sees the hand (an extended Kalman filter, "
        "Sec. 5.4). The hard case is when the camera is blind (hand covered or out of view): "
        "then only the IMUs and the calibrated body say where the hand is. The comparison with "
        "hand-measured segment lengths shows what the automatic calibration is worth (Fig. 14)."
    ),
    "timing": (
        "How long the replay of the take through perception, glove model and fusion took on "
        "this machine. Above 1× the pipeline keeps up with a live rig."
    ),
}

_CAPTIONS: tuple[tuple[str, Callable[[re.Match[str]], str]], ...] = (
    (
        r"confidence_(\d+)",
        lambda m: (
            f"How the confidence α is read for four joints of frame {int(m.group(1))} (the "
            "paper's Fig. 3), top to bottom: the network's raw 2-D heatmap, the filtered "
            "heatmap, its DBSCAN clusters and its local maxima, with their counts under each "
            "panel. One compact blob gives α near 1; several blobs or maxima lower it."
        ),
    ),
    (
        r"alpha_vs_error",
        lambda m: (
            "Confidence α of every joint against its 3-D error. Honest confidence puts the "
            "confident joints at small errors; the dashed lines mark the 10 mm (good) and "
            "20 mm (bad) limits the AUROC compares."
        ),
    ),
    (
        r"segment_convergence",
        lambda m: (
            "The six segment-length estimates over the calibration take (blue, with ±1σ band), "
            "against the true lengths (dashed) and a tape measure's (dotted)."
        ),
    ),
    (
        r"glove_mean_angle",
        lambda m: (
            "Mean of the 21 joint angles over the take (the paper's Fig. 12): the truth, the "
            "generic glove model and the model personalised to this user."
        ),
    ),
    (
        r"glove_tuning",
        lambda m: (
            "Validation loss while the glove model is personalised (the paper's Fig. 13): "
            "lower is better; the best step is kept."
        ),
    ),
    (
        r"fusion_angles",
        lambda m: (
            "Joint angles over the take from the depth camera, the glove and their merge, with "
            "the truth; the grey area is the depth pose's confidence α (right axis)."
        ),
    ),
    (
        r"position_error_cdf",
        lambda m: (
            "Share of position estimates within a given error (the paper's Fig. 14), for the "
            "fused tracker, the IMUs alone with the auto-calibrated and the hand-measured body, "
            "and the camera alone; dashed: only while the camera is blind."
        ),
    ),
    (
        r"position_error_time",
        lambda m: (
            "Hand position error over the take; grey bands mark the time the camera does not "
            "see the hand."
        ),
    ),
)


# -- small HTML pieces ----------------------------------------------------------------------------
def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _fmt(value: Any, unit: str = "", digits: int = 1, scale: float = 1.0) -> str | None:
    """``scale * value`` with ``digits`` decimals and its unit, or None when not a number."""
    v = None if isinstance(value, Mapping) else number(value)
    if v is None:
        return None
    return f"{scale * v:.{digits}f}{unit}"


def _mm_of_m(value: Any) -> str | None:
    v = number(value)
    return None if v is None else f"{1e3 * v:+.1f}"


def _cm_of_m(value: Any) -> str | None:
    v = number(value)
    return None if v is None else f"{1e2 * v:.2f}"


def _deg_of_rad(value: Any) -> str | None:
    v = number(value)
    return None if v is None else f"{math.degrees(v):.1f}"


def _pct(value: Any) -> str | None:
    v = number(value)
    return None if v is None else share(v)


def _facts(items: Iterable[tuple[str, str | None]]) -> str:
    """Figures as a definition list; items whose value is None are left out."""
    shown = [(k, v) for k, v in items if v is not None]
    if not shown:
        return ""
    body = "".join(f"<div><dt>{_e(k)}</dt><dd>{_e(v)}</dd></div>" for k, v in shown)
    return f'<dl class="facts">{body}</dl>'


def table(caption: str, header: Sequence[str], rows: Sequence[Sequence[str | None]]) -> str:
    """A table with a header row, the first column as row labels, in a sideways-scrolling box;
    empty when no row has a value."""
    rows = [r for r in rows if any(c is not None for c in r[1:])]
    if not rows:
        return ""
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join(
        "<tr><th>"
        + _e(r[0])
        + "</th>"
        + "".join(f'<td class="num">{_e("–" if c is None else c)}</td>' for c in r[1:])
        + "</tr>"
        for r in rows
    )
    return (
        f'<div class="scroll"><table><caption>{_e(caption)}</caption>'
        f"<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>"
    )


def _join(parts: Iterable[str | None], sep: str = ", ") -> str | None:
    kept = [p for p in parts if p]
    return sep.join(kept) if kept else None


def _sources(data: Any, keys: Sequence[str], show: Callable[[Any], str | None]) -> str | None:
    """``depth camera 14.1°, glove 5.1°, merged 4.2°`` for the keys present in ``data``."""
    return _join(
        f"{SOURCE_LABELS.get(k, k)} {v}" for k in keys if (v := show(get(data, k))) is not None
    )


# -- the sections ---------------------------------------------------------------------------------
def _perception(s: Mapping[str, Any]) -> str:
    err = s.get("joint_error_mm")
    sel = s.get("selection") if isinstance(s.get("selection"), Mapping) else {}
    frames = _fmt(s.get("frames"), digits=0)
    total = _fmt(s.get("frames_total"), digits=0)
    every = _fmt(get(sel, "every"), digits=0)
    replayed = None
    if frames is not None:
        replayed = (
            frames
            + (f" of {total}" if total else "")
            + (f" (every {every}th)" if every and every != "1" else "")
        )
    timing = s.get("timing")
    facts = _facts(
        [
            ("Frames replayed", replayed),
            ("Hand found in", _join([_pct(s.get("hand_found_share")), "of the frames"], " ")),
            (
                "Joint error, clear frames",
                _join(
                    [
                        _fmt(get(err, "mean"), " mm mean"),
                        _fmt(get(err, "median"), " mm median"),
                        _fmt(get(err, "p90"), " mm for 90 % of joints"),
                    ]
                ),
            ),
            (
                "Confidence AUROC",
                _join(
                    [
                        _fmt(s.get("confidence_auroc"), digits=2),
                        _join(
                            [_fmt(s.get("confidence_auroc_clear"), digits=2), "on clear frames"],
                            " ",
                        )
                        if number(s.get("confidence_auroc_clear")) is not None
                        else None,
                    ]
                ),
            ),
            ("Blind frames judged ambiguous", _pct(s.get("occluded_frames_ambiguous"))),
            ("Clear frames judged confident", _pct(s.get("clear_frames_confident"))),
            ("Clear frames with no hand found", _pct(s.get("clear_frames_missed"))),
            (
                "Time per frame",
                _join(
                    [
                        _fmt(get(timing, "ms_per_frame_mean"), " ms mean"),
                        _fmt(get(timing, "ms_per_frame_median"), " ms median"),
                    ]
                ),
            ),
        ]
    )
    states = s.get("by_view_state") if isinstance(s.get("by_view_state"), Mapping) else {}
    counts = s.get("frames_by_view_state")
    view_rows = [
        [
            VIEW_STATE_LABELS.get(str(k), str(k)),
            _fmt(get(counts, str(k)), digits=0),
            _pct(get(v, "hand_found_share")),
            _pct(get(v, "hand_ambiguous_share")),
            _fmt(get(v, "alpha_mean"), digits=2),
        ]
        for k, v in states.items()
    ]
    views = table(
        "Each kind of frame, as the depth path judged it",
        ["hand", "frames", "hand found", "judged ambiguous", "mean α"],
        view_rows,
    )
    per = get(err, "per_joint_mean")
    joint_rows = [
        [FINGER_LABELS[f], *(_fmt(get(per, f"{f}_{k}")) for k in ("base", "j1", "j2", "j3"))]
        for f in FINGERS
    ]
    joints = table(
        "Mean error per joint, mm (thumb: CMC, MCP, IP, tip)",
        ["finger", "MCP", "PIP", "DIP", "tip"],
        joint_rows,
    )
    others = _join(
        f"{joint_label(n)} {v}"
        for n in JOINT_NAMES
        if n.split("_")[0] not in FINGERS and (v := _fmt(get(per, n), " mm")) is not None
    )
    return facts + views + joints + (f'<p class="small">{_e(others)}.</p>' if others else "")


def _calibration(s: Mapping[str, Any]) -> str:
    npose = s.get("npose_deg")
    refined = s.get("mounting_deg")
    seg = s.get("segments_m")
    locations = ("head", "upper_arm", "forearm")

    def mounts(d: Any) -> str | None:
        return _join(
            f"{loc.replace('_', ' ')} {v}" for loc in locations if (v := _fmt(get(d, loc), "°"))
        )

    facts = _facts(
        [
            (
                "Steps run",
                _join(str(x).replace("_", "-") for x in s.get("steps", []))
                if isinstance(s.get("steps"), list)
                else None,
            ),
            ("IMU mountings from the N-pose", mounts(npose)),
            ("IMU mountings after refinement", mounts(refined)),
            ("Camera-to-IMU rotation", _fmt(s.get("camera_imu_deg"), "°", 2)),
            (
                "Segment lengths",
                _join(
                    [
                        _fmt(get(seg, "mean_abs"), " mm mean error", 1, 1e3),
                        _fmt(get(seg, "max_abs"), " mm largest", 1, 1e3),
                        _fmt(get(seg, "updates"), " filter updates", 0),
                    ]
                ),
            ),
            (
                "Segment lengths, hand-measured",
                _fmt(get(s, "segments_manual_m", "mean_abs"), " mm mean error", 1, 1e3),
            ),
            (
                "Finger bone lengths",
                _join(
                    [
                        _fmt(get(s, "bones_mm", "mean_abs"), " mm mean error"),
                        _fmt(get(s, "bones_mm", "max_abs"), " mm largest"),
                    ]
                ),
            ),
        ]
    )
    seg_rows = [
        [
            segment_label(n),
            _mm_of_m(get(seg, n)),
            _mm_of_m(get(s, "segments_filter_m", n)),
            _mm_of_m(get(s, "segments_manual_m", n)),
        ]
        for n in ("l1", "l2", "l3", "l4", "l5", "l6")
    ]
    segments = table(
        "Segment length errors, mm",
        ["segment", "auto-calibrated", "filter alone", "hand-measured"],
        seg_rows,
    )
    per_bone = get(s, "bones_mm", "per_bone")
    order = {"thumb": ("metacarpal", "proximal", "distal")}
    bone_rows = [
        [
            FINGER_LABELS[f],
            *(
                _fmt(get(per_bone, f"{f}_{k}"), digits=1)
                for k in order.get(f, ("proximal", "middle", "distal"))
            ),
        ]
        for f in FINGERS
    ]
    bones = table(
        "Finger bone length errors, mm (thumb: metacarpal, proximal, distal)",
        ["finger", "proximal", "middle", "distal"],
        bone_rows,
    )
    if isinstance(per_bone, Mapping) and not bones:
        bones = _facts((bone_label(str(k)), _fmt(v, " mm")) for k, v in per_bone.items())
    return facts + segments + bones


def _glove(s: Mapping[str, Any]) -> str:
    mae = s.get("mae_rad")
    models = [m for m in ("generic", "side", "fine") if number(get(mae, m)) is not None]
    tuning = s.get("tuning") if isinstance(s.get("tuning"), Mapping) else {}
    facts = _facts(
        [
            ("Readings scored", _fmt(s.get("readings") or s.get("frames"), digits=0)),
            ("Joint-angle error", _sources(mae, models, lambda v: _fmt_deg(v))),
            (
                "Personalised / generic",
                _join(
                    f"{SOURCE_LABELS.get(k, k)} {v:.2f}×"
                    for k, v in (s.get("ratio_to_generic") or {}).items()
                    if isinstance(v, (int, float)) and math.isfinite(v)
                )
                if isinstance(s.get("ratio_to_generic"), Mapping)
                else None,
            ),
            *(
                (
                    f"Personalisation ({k}-tuning)",
                    _join(
                        [
                            _fmt(get(v, "best_step"), digits=0, unit=" steps to the best model"),
                            _fmt(get(v, "best_val_loss"), digits=4, unit=" validation loss"),
                        ]
                    ),
                )
                for k, v in tuning.items()
            ),
        ]
    )
    per = s.get("per_joint_mae_rad")
    names: list[str] = []
    if isinstance(per, Mapping):
        for m in per.values():
            if isinstance(m, Mapping):
                names.extend(str(n) for n in m if str(n) not in names)
    per_angle = table(
        "Joint-angle error per angle, degrees",
        ["angle", *(SOURCE_LABELS.get(m, m) for m in models)],
        [[angle_label(n), *(_deg_of_rad(get(per, m, n)) for m in models)] for n in names],
    )
    return facts + per_angle


def _fmt_deg(value: Any) -> str | None:
    return None if number(value) is None else rad_as_deg(number(value))


def _local(s: Mapping[str, Any]) -> str:
    keys = ("merged", "depth", "glove")
    merge = s.get("merge")
    temporal = s.get("temporal") if isinstance(s.get("temporal"), Mapping) else {}
    ratio = s.get("merged_over_best_single")
    facts = _facts(
        [
            ("Merge", None if merge is None else f"{merge} merge"),
            ("Camera frames merged", _pct(s.get("merged_share"))),
            ("Joint-angle error", _sources(s.get("joint_mae_rad"), keys, _fmt_deg)),
            (
                "Merged / better single source",
                _join(
                    [
                        _fmt(get(ratio, "joint_mae_rad"), "× joint angles", 2),
                        _fmt(get(ratio, "mean_angle_dev_rad"), "× mean angle (Table 4)", 2),
                    ]
                ),
            ),
            (
                "Temporal stage",
                _join(
                    [
                        _fmt(temporal.get("smoothing_tau_s"), " ms smoothing", 0, 1e3),
                        _fmt(temporal.get("bias_tau_s"), " s bias memory", 0),
                        _fmt(temporal.get("bias_gain"), " bias gain", 2),
                    ]
                ),
            ),
            ("Glove used", _short_source(get(s, "calibration_source", "glove_model"))),
        ]
    )
    dev = s.get("mean_angle_dev_rad")
    table4 = table(
        "Deviation of the mean joint angle (the paper's Table 4), degrees",
        ["source", "mean", "median", "variance (°²)"],
        [
            [
                SOURCE_LABELS.get(k, k),
                _deg_of_rad(get(dev, k, "mean")),
                _deg_of_rad(get(dev, k, "median")),
                None
                if (v := number(get(dev, k, "var"))) is None
                else f"{math.degrees(math.degrees(v)):.2f}",
            ]
            for k in ("depth", "glove", "merged")
        ],
    )
    per = s.get("per_angle") if isinstance(s.get("per_angle"), Mapping) else {}
    names = per.get("angle_names") if isinstance(per.get("angle_names"), list) else []
    cols = [k for k in ("depth", "glove", "merged") if isinstance(per.get(k), list)]
    angles = table(
        "Joint-angle error per angle, degrees",
        ["angle", *(SOURCE_LABELS[k] for k in cols)],
        [
            [angle_label(str(n)), *(_deg_of_rad(_at(per[k], i)) for k in cols)]
            for i, n in enumerate(names)
        ],
    )
    return facts + table4 + angles


def _at(values: list[Any], i: int) -> Any:
    return values[i] if i < len(values) else None


def _short_source(text: Any) -> str | None:
    """A model path cut to its last two parts (the full path is under provenance)."""
    if not isinstance(text, str) or not text:
        return None
    path, sep, rest = text.partition(", ")
    return "/".join(Path(path).parts[-2:]) + (sep + rest if sep else "")


def _global(s: Mapping[str, Any]) -> str:
    pos = s.get("position_error_m") if isinstance(s.get("position_error_m"), Mapping) else {}
    updates = s.get("camera_updates")
    events = s.get("reacquire_events")
    facts = _facts(
        [
            ("Position estimates", _fmt(s.get("estimates"), digits=0)),
            ("Time with the camera blind", _pct(s.get("occluded_share"))),
            (
                "Fused error, camera blind",
                _join(
                    [
                        _fmt(get(pos, "fused", "occluded", "mean"), " cm mean", 2, 1e2),
                        _fmt(get(pos, "fused", "occluded", "p90"), " cm for 90 %", 2, 1e2),
                    ]
                ),
            ),
            (
                "Hand-measured / auto-calibrated body",
                _join(
                    [
                        _fmt(
                            s.get("manual_over_auto_occluded_headed"),
                            "× the blind error with the learnt heading offsets",
                            2,
                        ),
                        _fmt(s.get("manual_over_auto_occluded"), "× without them", 2),
                    ]
                ),
            ),
            (
                "Camera updates accepted",
                _join(
                    [
                        _fmt(get(updates, "accepted"), digits=0),
                        _fmt(get(updates, "offered"), digits=0),
                    ],
                    " of ",
                ),
            ),
            (
                "Camera sees the hand again",
                _join(
                    [
                        f"{len(events)} times" if isinstance(events, list) else None,
                        _fmt(s.get("reacquire_jump_m"), " cm largest jump", 2, 1e2),
                    ]
                ),
            ),
        ]
    )
    cols = (("visible", "in view"), ("occluded", "camera blind"))
    rows = [
        [
            SOURCE_LABELS.get(str(src), str(src)),
            *(
                _cm_of_m(get(by, state, stat))
                for state, _ in cols
                for stat in ("mean", "median", "p90")
            ),
        ]
        for src, by in pos.items()
    ]
    header = [
        "estimate",
        *(f"{label}, {stat}" for _, label in cols for stat in ("mean", "median", "90 %")),
    ]
    return facts + table("Hand position error, cm", header, rows)


def _timing(s: Mapping[str, Any]) -> str:
    samples = s.get("samples") if isinstance(s.get("samples"), Mapping) else {}
    return _facts(
        [
            ("Take length", _fmt(s.get("duration_s"), " s")),
            ("Replay took", _fmt(s.get("wall_s"), " s")),
            ("Real-time factor", _fmt(s.get("realtime_factor"), "×", 2)),
            ("Depth network (in its worker)", _fmt(s.get("depth_worker_s"), " s")),
            ("Glove model", _fmt(s.get("glove_model_s"), " s")),
            ("Writing the fused take", _fmt(s.get("write_fused_s"), " s")),
            (
                "Samples read",
                _join(
                    f"{v} {k}" for k, v in samples.items() if k != "ignored" and isinstance(v, int)
                ),
            ),
            ("Device", s.get("device") if isinstance(s.get("device"), str) else None),
        ]
    )


_LAYOUTS: dict[str, Callable[[Mapping[str, Any]], str]] = {
    "perception": _perception,
    "calibration": _calibration,
    "glove": _glove,
    "local": _local,
    "global": _global,
    "timing": _timing,
}


# -- plots ----------------------------------------------------------------------------------------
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


def caption(rel: str) -> str:
    """What a plot shows, for a person, from its file name (the name itself when unknown)."""
    stem = Path(rel).stem
    for pattern, text in _CAPTIONS:
        m = re.fullmatch(pattern, stem)
        if m:
            return text(m)
    return "Plot: " + stem.replace("_", " ") + "."


def _figure(out_dir: Path, rel: str) -> str:
    """One plot as an embedded image with its caption, or a note saying why it is not there."""
    root = out_dir.resolve()
    path = (out_dir / rel).resolve()
    name = Path(rel).name
    if not path.is_relative_to(root):
        return f'<p class="note">A plot outside the report folder is not shown ({_e(name)}).</p>'
    try:
        data = path.read_bytes()
    except OSError:
        return f'<p class="note">A plot is missing: {_e(name)}.</p>'
    if not data.startswith(_PNG_SIGNATURE):
        return f'<p class="note">A plot is not a PNG image and is not shown ({_e(name)}).</p>'
    uri = "data:image/png;base64," + base64.b64encode(data).decode("ascii")
    text = caption(rel)
    return f'<figure><img src="{uri}" alt="{_e(text)}"><figcaption>{_e(text)}</figcaption></figure>'


# -- the page -------------------------------------------------------------------------------------
def _raw_json(value: Any) -> str:
    try:
        text = json.dumps(value, indent=2, default=str)
    except (TypeError, ValueError):
        text = repr(value)
    return f'<pre class="raw">{_e(text)}</pre>'


def _unavailable(reason: str) -> str:
    return f'<p class="unavailable">Unavailable: {_e(reason)}.</p>'


def _truth_absent(section: Any) -> bool:
    return isinstance(section, Mapping) and section.get("truth") == "absent"


def _section_title(name: str) -> str:
    return SECTION_TITLES.get(name, name.replace("_", " ").capitalize())


def _section_html(name: str, section: Any, out_dir: Path, stamp: Any, run: Mapping) -> str:
    title = _section_title(name)
    head = f'<section id="sec-{_e(name)}"><h2>{_e(title)}</h2>'
    if name in _EXPLAIN:
        head += f'<p class="explain">{_e(_EXPLAIN[name])}</p>'
    # A section kept from an earlier run (metrics.json merges runs) says where it came from.
    earlier = isinstance(stamp, Mapping) and any(
        stamp.get(k) != run.get(k) for k in ("session", "created_utc") if k in stamp
    )
    if earlier:
        bits = [f"{k} {stamp[k]}" for k in ("session", "created_utc", "git_revision") if k in stamp]
        head += f'<p class="stamp">written from {_e("; ".join(bits))}</p>'
    if section is None:
        return head + _unavailable(NOT_EVALUATED) + "</section>"
    raw_note = '<p class="note">Its numbers are in the raw section at the end of the page.</p>'
    if not isinstance(section, Mapping) or name not in _LAYOUTS:
        return head + raw_note + "</section>"
    body = _unavailable(NO_TRUTH) if _truth_absent(section) else ""
    try:
        body += _LAYOUTS[name](section)
    except Exception:  # any odd structure must still give a page, never a traceback
        body += '<p class="note">This section could not be laid out.</p>' + raw_note
    body += "".join(_figure(out_dir, p) for p in _plot_paths(section))
    return head + body + "</section>"


def _glove_model_used(metrics: Mapping[str, Any]) -> str | None:
    """The glove model the fusion ran with, as its sections record it."""
    for name in ("local", "global"):
        used = get(metrics, name, "calibration_source", "glove_model")
        if isinstance(used, str) and used:
            return used
    return None


def _calibration_source(metrics: Mapping[str, Any]) -> str:
    meta = metrics.get("meta") if isinstance(metrics.get("meta"), Mapping) else {}
    explicit = get(meta, "calibration_source")
    profile = get(metrics, "calibration", "profile")
    steps = get(metrics, "calibration", "steps")
    if isinstance(explicit, str) and explicit:
        text = explicit
    elif isinstance(profile, str) and profile:
        text = profile
        if isinstance(steps, list) and steps:
            text += f" (steps: {', '.join(map(str, steps))})"
    elif not get(meta, "subject"):
        text = "rig defaults (no subject profile)"
    else:
        text = f"profile of {get(meta, 'subject')} (path not recorded)"
    glove = _glove_model_used(metrics)
    return text if glove is None else f"{text}; glove model: {glove}"


def _uses_rig_defaults(metrics: Mapping[str, Any]) -> bool:
    meta = metrics.get("meta")
    if not isinstance(meta, Mapping):
        return True
    return meta.get("rig_defaults") is True or not meta.get("subject")


def _meta(metrics: Mapping[str, Any]) -> Mapping[str, Any]:
    meta = metrics.get("meta")
    return meta if isinstance(meta, Mapping) else {}


def _title(metrics: Mapping[str, Any]) -> tuple[str, str]:
    """The page title and the line under it (take, scenario, rig, date)."""
    meta = _meta(metrics)
    subject = get(meta, "subject")
    title = "Hand-tracking report" + (f": {subject}" if subject else "")
    record = get(meta, "session_record")
    session = get(meta, "session")
    bits = [f"Take {Path(str(session)).name}" if session else "Take of unknown origin"]
    if isinstance(record, Mapping):
        if record.get("scenario"):
            bits.append(f"{record['scenario']} scenario")
        if record.get("rig"):
            bits.append(f"{record['rig']} rig")
    created = get(meta, "created_utc")
    if isinstance(created, str) and created:
        bits.append("evaluated " + created.replace("T", " ")[:16] + " UTC")
    return title, " · ".join(bits)


def _provenance(metrics: Mapping[str, Any]) -> str:
    meta = _meta(metrics)
    record = get(meta, "session_record")
    session = str(get(meta, "session") or "n/a")
    if isinstance(record, Mapping):
        what = ", ".join(
            f"{k} {record[k]}" for k in ("scenario", "subject", "seed", "rig") if k in record
        )
        if what:
            session += f" ({what})"
    model = get(metrics, "perception", "model")
    depth = None
    if isinstance(model, Mapping):
        sidecar = model.get("sidecar") if isinstance(model.get("sidecar"), Mapping) else {}
        depth = _join(
            [
                str(model.get("path") or model.get("requested") or ""),
                f"trained at {sidecar['git_revision'][:12]}"
                if sidecar.get("git_revision")
                else None,
                str(sidecar.get("created") or ""),
            ]
        )
    rows = [
        ("session", session),
        ("subject", get(meta, "subject") or "none (rig defaults)"),
        ("calibration source", _calibration_source(metrics)),
        ("depth network", depth or "n/a"),
        ("handctl version", get(meta, "handctl_version") or "n/a"),
        ("git revision", get(meta, "git_revision") or "unknown"),
        ("date (UTC)", get(meta, "created_utc") or "n/a"),
    ]
    cells = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    return f'<div class="scroll"><table class="header"><tbody>{cells}</tbody></table></div>'


_MARKS = {"pass": "✓ met", "fail": "✗ missed", "n/a": "– n/a"}


def _cards(rows: list[SummaryRow]) -> str:
    cards = []
    for r in rows:
        value = r.value_text if r.value is not None else r.shown
        paper = f"<br>paper: {_e(r.paper)}" if r.paper else ""
        cards.append(
            f'<div class="card {_e(r.status.replace("/", ""))}"><h3>{_e(r.title)}</h3>'
            f'<p class="value">{_e(value)} <span class="mark">{_e(_MARKS[r.status])}</span></p>'
            f'<p class="target">target {_e(r.target)}{paper}</p>'
            f'<p class="what">{_e(r.what)}</p></div>'
        )
    return f'<div class="cards">{"".join(cards)}</div>'


def _verdict(metrics: Mapping[str, Any], rows: list[SummaryRow]) -> str:
    headline = [r for r in rows if r.headline]
    scored = [r for r in headline if r.status != "n/a"]
    met = [r for r in scored if r.status == "pass"]
    all_scored = [r for r in rows if r.status != "n/a"]
    all_met = [r for r in all_scored if r.status == "pass"]
    if not scored:
        cls, text = "na", "No headline target could be scored for this take"
    else:
        cls = "pass" if len(met) == len(scored) else "fail"
        text = f"{len(met)} of {len(scored)} headline targets met"
    line = f"{len(all_met)} of {len(all_scored)} targets met in all" if all_scored else ""
    missed = [r for r in all_scored if r.status == "fail"]
    if missed:
        line += ". Missed: " + "; ".join(
            f"{r.title} ({r.value_text}, target {r.target})" for r in missed
        )
    unscored = len(rows) - len(all_scored)
    if unscored:
        line += f". {unscored} could not be scored (no ground truth or not evaluated)"
    note = ""
    if _uses_rig_defaults(metrics):
        note = f'<p class="note">Evaluated without a subject profile: {_e(RIG_DEFAULTS)}.</p>'
    return (
        f'<section id="verdict" class="verdict {cls}"><h2>{_e(text)}</h2>'
        f'<p class="line">{_e(line)}.</p>{note}{_cards(headline)}</section>'
    )


def _targets(rows: list[SummaryRow]) -> str:
    body = "".join(
        f'<tr class="{_e(r.status.replace("/", ""))}"><th>{_e(r.title)}</th>'
        f'<td>{_e(r.shown)}</td><td class="nowrap">{_e(r.target)}</td>'
        f"<td>{_e(r.paper or '–')}</td>"
        f'<td class="mark nowrap">{_e(_MARKS[r.status])}</td></tr>'
        for r in rows
    )
    return (
        '<section id="summary"><h2>Every target</h2><p class="explain">Each figure this '
        "evaluation checks, with the target handctl sets itself and the paper's figure where "
        'it reports one.</p><div class="scroll"><table class="summary"><thead><tr>'
        "<th>figure</th><th>this take</th><th>target</th><th>paper</th><th>result</th>"
        f"</tr></thead><tbody>{body}</tbody></table></div></section>"
    )


_CSS = """
* { box-sizing: border-box; }
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; margin: 0 auto;
       max-width: 72em; padding: 1em; color: #111; background: #fff; line-height: 1.45;
       font-size: 16px; overflow-wrap: anywhere; }
h1 { font-size: 1.6em; margin: 0.2em 0; }
.lede { color: #444; margin: 0 0 0.8em 0; }
h2 { font-size: 1.3em; border-bottom: 1px solid #bbb; padding-bottom: 0.2em; margin-top: 1.8em; }
h3 { font-size: 1em; margin: 0 0 0.3em 0; }
.verdict h2 { margin-top: 0.3em; border: none; }
.verdict.pass h2 { color: #11661a; } .verdict.fail h2 { color: #a30000; }
.verdict .line { margin: 0 0 0.6em 0; }
.cards { display: grid; grid-template-columns: repeat(auto-fit, minmax(16em, 1fr)); gap: 0.7em; }
.card { border: 1px solid #ccc; border-left: 6px solid #999; border-radius: 4px;
        padding: 0.5em 0.8em; }
.card.pass { border-left-color: #1c8a2a; } .card.fail { border-left-color: #c40000; }
.card .value { font-size: 1.5em; margin: 0; font-variant-numeric: tabular-nums; }
.card .mark { font-size: 0.6em; vertical-align: middle; white-space: nowrap; }
.card.pass .mark { color: #11661a; } .card.fail .mark { color: #a30000; }
.card .target { color: #444; font-size: 0.85em; margin: 0.1em 0; }
.card .what { font-size: 0.85em; margin: 0.3em 0 0 0; }
.explain { max-width: 50em; }
dl.facts { display: grid; grid-template-columns: repeat(auto-fit, minmax(19em, 1fr));
           gap: 0.2em 1.5em; margin: 0.6em 0 1em 0; }
dl.facts div { border-bottom: 1px dotted #ccc; padding: 0.15em 0; }
dl.facts dt { color: #555; font-size: 0.85em; } dl.facts dd { margin: 0; }
.scroll { overflow-x: auto; max-width: 100%; }
table { border-collapse: collapse; margin: 0.6em 0 1em 0; font-size: 0.9em; }
caption { text-align: left; font-weight: bold; padding: 0.2em 0; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.5em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; font-weight: normal; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
.nowrap { white-space: nowrap; }
table.header th { width: 11em; }
table.summary, .summary td { overflow-wrap: normal; }
tr.pass td.mark { color: #11661a; font-weight: bold; }
tr.fail td.mark { color: #a30000; font-weight: bold; }
tr.na td { color: #666; }
.unavailable { background: #f6f6f6; border-left: 4px solid #999; padding: 0.4em 0.8em; }
.note { background: #fff8e0; border-left: 4px solid #d9a400; padding: 0.4em 0.8em; }
.small { font-size: 0.85em; color: #444; }
.stamp { color: #555; font-size: 0.85em; margin-top: -0.5em; }
nav ul { padding-left: 1.2em; margin: 0.3em 0; columns: 2 16em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: 0.9em; color: #333; max-width: 50em; }
details { margin-top: 2em; border-top: 1px solid #bbb; padding-top: 0.5em; }
details details { margin-top: 0.5em; border: none; }
summary { cursor: pointer; font-weight: bold; }
pre.raw { background: #f6f6f6; padding: 0.6em; overflow-x: auto; font-size: 0.8em;
          white-space: pre-wrap; overflow-wrap: anywhere; }
@media print {
  body { margin: 0; max-width: none; font-size: 10pt; }
  nav { display: none; }
  table, figure, pre, .card { break-inside: avoid; }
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
    meta = _meta(metrics)
    stamps = get(meta, "sections") if isinstance(get(meta, "sections"), Mapping) else {}
    names = list(SECTION_TITLES)
    names += [str(k) for k in metrics if k != "meta" and k not in SECTION_TITLES]
    nav = "".join(
        f'<li><a href="#sec-{_e(n)}">{_e(_section_title(n))}</a>'
        f"{'' if n in metrics else ' (not evaluated)'}</li>"
        for n in names
    )
    sections = "".join(_section_html(n, metrics.get(n), out, stamps.get(n), meta) for n in names)
    raw = "".join(
        f"<details><summary>{_e(n)}</summary>{_raw_json(metrics[n])}</details>"
        for n in ("meta", *names)
        if n in metrics
    )
    rows = summary_rows(metrics)
    title, lede = _title(metrics)
    return document(
        title,
        f'<header><h1>{_e(title)}</h1><p class="lede">{_e(lede)}</p></header>'
        f"{_verdict(metrics, rows)}"
        f'<nav><ul><li><a href="#summary">Every target</a></li>{nav}'
        '<li><a href="#raw">Provenance and raw numbers</a></li></ul></nav>'
        f"{_targets(rows)}{sections}"
        '<details id="raw" class="raw"><summary>Provenance and raw numbers</summary>'
        f"<h3>Provenance</h3>{_provenance(metrics)}<h3>Raw numbers (metrics.json)</h3>{raw}"
        "</details>",
    )


def document(title: str, body: str) -> str:
    """A complete page around ``body`` (HTML) with the report's style sheet, no external
    references; ``title`` is escaped."""
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>{body}</body></html>\n"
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
