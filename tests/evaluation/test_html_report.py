"""``report.html`` from a constructed ``metrics.json``: the verdict first, every section with human
names and units, embedded plots with captions, no external references, escaped text,
unavailable sections marked, pass/fail marks right, raw keys only in the folded raw section.

How the page looks in a browser (images load, nothing overflows at 1280 and 390 px) is checked
in ``test_report_browser.py``."""

from __future__ import annotations

import base64
import json
import re
import struct
import zlib
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import pytest

from benchmarks.report_browser import browser, browser_missing, open_page
from handctl.body.hand import JOINT_NAMES
from handctl.errors import HandctlError
from handctl.evaluation.html_report import (
    NO_TRUTH,
    NOT_EVALUATED,
    RIG_DEFAULTS,
    SECTION_TITLES,
    TARGETS,
    summary_rows,
    write_html_report,
)


def tiny_png(width: int = 3, height: int = 2) -> bytes:
    """A valid RGB PNG of the given size (pure zlib, no imaging library)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    raw = b"".join(b"\x00" + bytes([200, 30, 30]) * width for _ in range(height))
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


def stats(mean: float) -> dict[str, float]:
    return {"mean": mean, "median": 0.8 * mean, "p90": 2.0 * mean}


def full_metrics() -> dict[str, Any]:
    """A metrics.json with every section; every target met except the two marked FAIL."""
    return {
        "meta": {
            "session": "/data/take <b>.mcap",
            "session_record": {"scenario": "protocol", "subject": "eval-0001", "seed": 11},
            "subject": "eval-0001",
            "handctl_version": "0.1.0",
            "git_revision": "abc123-dirty",
            "created_utc": "2026-12-12T07:03:56+00:00",
        },
        "perception": {
            "truth": "present",
            "frames": 360,
            "joint_error_mm": {
                "mean": 6.9,
                "median": 4.7,
                "per_joint_mean": {name: float(i) for i, name in enumerate(JOINT_NAMES)},
            },
            "confidence_auroc": 0.95,
            "occluded_frames_ambiguous": 1.0,
            "clear_frames_confident": 0.98,
            "by_view_state": {
                "visible": {"hand_found_share": 1.0, "alpha_mean": 0.8},
                "occluded": {"hand_found_share": 0.7, "alpha_mean": 0.05},
            },
            "definitions": {"joint_error_mm": "per-joint Euclidean error <over clear frames>"},
            "plots": ["plots/confidence.png", "plots/absent.png"],
        },
        "calibration": {
            "truth": "present",
            "profile": "/subjects/eval-0001/calibration.toml",
            "steps": ["npose", "camera_imu", "segments", "bones"],
            "npose_deg": {"head": 1.2, "upper_arm": 3.4, "forearm": 2.0, "max": 3.4},  # FAIL
            "camera_imu_deg": 0.2,
            "segments_m": {
                **{f"l{i}": 0.002 * (-1) ** i for i in range(1, 7)},
                "mean_abs": 0.002,
                "max_abs": 0.002,
                "updates": 1000,
            },
            "bones_mm": {
                "mean_abs": 1.5,
                "per_bone": {"thumb_metacarpal": 1.0, "index_proximal": -2.0},
            },
            "plots": ["plots/segment_convergence.png"],
        },
        "glove": {"truth": "present", "mae_rad": {"generic": 0.10, "side": 0.05, "fine": 0.055}},
        "local": {
            "truth": "present",
            "calibration_source": {"segments": "profile", "glove_model": "/s/glove/side.pt"},
            "joint_mae_rad": {"depth": 0.20, "glove": 0.10, "merged": 0.08},
            "per_angle": {
                "angle_names": ["thumb_rot", "index_pip_flex"],
                "depth": [0.4, 0.3],
                "merged": [0.1, 0.25],
            },
            "mean_angle_dev_rad": {
                "depth": {"mean": 0.2, "median": 0.1, "var": 0.01},
                "glove": {"mean": 0.1, "median": 0.1, "var": 0.01},
                "merged": {"mean": 0.095, "median": 0.1, "var": 0.01},  # 0.95x: FAIL
            },
        },
        "global": {
            "truth": "present",
            "position_error_m": {
                src: {"visible": stats(0.01), "occluded": stats(m)}
                for src, m in (
                    ("fused", 0.025),
                    ("imu_auto", 0.05),
                    ("imu_manual", 0.15),
                    ("camera", 0.01),
                )
            },
            "reacquire_jump_m": 0.012,
        },
        "timing": {"wall_s": 10.0, "realtime_factor": 6.0},
    }


def write(tmp_path: Path, metrics: dict[str, Any], png: bool = True) -> str:
    (tmp_path / "plots").mkdir(parents=True, exist_ok=True)
    if png:
        (tmp_path / "plots" / "confidence.png").write_bytes(tiny_png())
        (tmp_path / "plots" / "segment_convergence.png").write_bytes(tiny_png(4, 4))
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    path = write_html_report(tmp_path)
    assert path == tmp_path / "report.html"
    return path.read_text(encoding="utf-8")


class _Collector(HTMLParser):
    """Parses the page strictly enough to find its tags, attributes and text."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.tags: list[tuple[str, dict[str, str | None]]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data: str) -> None:
        self.text.append(data)


def parse(page: str) -> _Collector:
    c = _Collector()
    c.feed(page)
    c.close()
    return c


def section_html(page: str, name: str) -> str:
    m = re.search(rf'<section id="sec-{name}">(.*?)</section>', page, re.S)
    assert m, f"no section {name}"
    return m.group(1)


def visible_text(page: str) -> str:
    """The page's text outside the folded raw section, without tags and image data."""
    page = re.sub(r'<details id="raw".*?</body>', "", page, flags=re.S)
    page = re.sub(r"<style>.*?</style>", "", page, flags=re.S)
    return " ".join(parse(page).text)


def test_the_verdict_comes_first_with_a_card_per_headline_figure(tmp_path: Path) -> None:
    page = write(tmp_path, full_metrics())
    verdict = re.search(r'<section id="verdict" class="verdict (\w+)">(.*?)</section>', page, re.S)
    assert verdict is not None
    order = [page.index(f'<section id="{s}"') for s in ("verdict", "summary", "sec-perception")]
    assert order == sorted(order)
    headline = [t for t in TARGETS if t.headline]
    # The two failing targets of full_metrics() are not headline figures.
    assert verdict.group(1) == "pass"
    assert f"{len(headline)} of {len(headline)} headline targets met" in verdict.group(2)
    assert f"{len(TARGETS) - 2} of {len(TARGETS)} targets met in all" in verdict.group(2)
    assert "Missed: upper arm IMU mounting (3.40°, target ≤ 3.00°)" in verdict.group(2)
    cards = re.findall(r'<div class="card (\w+)"><h3>(.*?)</h3>(.*?)</div>', verdict.group(2), re.S)
    assert [c[1] for c in cards] == [t.title for t in headline]
    by_title = {c[1]: c for c in cards}
    assert "6.9 mm" in by_title["Depth camera: joint error"][2]
    assert "paper: 5.77 cm (Fig. 14)" in by_title["Hand position with the camera blind"][2]
    metrics = full_metrics()
    metrics["timing"]["realtime_factor"] = 2.0
    page = write(tmp_path, metrics)
    verdict = re.search(r'<section id="verdict" class="verdict (\w+)">(.*?)</section>', page, re.S)
    assert verdict is not None and verdict.group(1) == "fail"
    assert f"{len(headline) - 1} of {len(headline)} headline targets met" in verdict.group(2)
    assert re.search(r'<div class="card fail"><h3>Speed</h3>', verdict.group(2))


def test_every_section_in_human_names_and_units(tmp_path: Path) -> None:
    page = write(tmp_path, full_metrics())
    for name, title in SECTION_TITLES.items():
        body = section_html(page, name)
        assert title in page
        assert "Unavailable" not in body, name
        assert '<p class="explain">' in body, name
    perception = section_html(page, "perception")
    assert "0.95" in perception  # AUROC
    # The per-joint errors as a finger x joint table (joint_i's value is i mm).
    row = re.search(r"<th>index</th>" + r'<td class="num">([\d.]+)</td>' * 4, perception)
    assert row is not None and row.groups() == ("4.0", "5.0", "6.0", "7.0")
    row = re.search(r"<th>little finger</th>" + r'<td class="num">([\d.]+)</td>' * 4, perception)
    assert row is not None and row.groups() == ("16.0", "17.0", "18.0", "19.0")
    assert "wrist, thumb side 20.0 mm" in perception
    # View states by their human names.
    assert re.search(r"<th>covered</th><td[^>]*>–</td><td[^>]*>70 %</td>", perception)
    glob = section_html(page, "global")
    # Position errors in cm, a row per estimate: fused occluded mean 0.025 m.
    fused = re.search(r"<th>fused \(IMUs \+ camera\)</th>((?:<td[^>]*>[^<]*</td>)+)", glob)
    assert fused is not None
    assert re.findall(r">([^<]*)</td>", fused.group(1)) == [
        "1.00",
        "0.80",
        "2.00",
        "2.50",
        "2.00",
        "5.00",
    ]
    assert "camera blind, 90 %" in glob
    calibration = section_html(page, "calibration")
    assert "1000 filter updates" in calibration
    assert "upper arm, shoulder to elbow (l5)" in calibration
    assert re.search(r"<th>index</th><td[^>]*>-2.0</td>", calibration)  # index proximal bone
    # Angles in degrees: 0.3 rad = 17.2°, 0.25 rad = 14.3°.
    local = section_html(page, "local")
    assert re.search(r"<th>index PIP flexion</th><td[^>]*>17.2</td><td[^>]*>14.3</td>", local)
    assert "generic glove model 5.7°, side-tuned to this user 2.9°" in section_html(page, "glove")
    assert "6.00×" in section_html(page, "timing")
    raw = page.split('<details id="raw"')[1]
    facts = ("eval-0001", "0.1.0", "abc123-dirty", "2026-12-12T07:03:56", "calibration.toml")
    for fact in (*facts, "glove model: /s/glove/side.pt"):
        assert fact in raw, fact
    assert RIG_DEFAULTS not in page  # a subject was given


def test_no_raw_keys_outside_the_folded_section_and_few_tables(tmp_path: Path) -> None:
    page = write(tmp_path, full_metrics())
    text = visible_text(page)
    keys = re.findall(r"\b[a-z][a-z0-9]*_[a-z0-9_]+\b", text)
    assert keys == [], keys
    assert "pinky_j3" in page.split('<details id="raw"')[1]  # the raw numbers are all there
    assert page.count("<table") <= 15
    assert re.search(r"\b\d+\.\d+ rad\b", text) is None  # angles are shown in degrees


def test_plots_are_embedded_with_captions_and_nothing_is_external(tmp_path: Path) -> None:
    page = write(tmp_path, full_metrics())
    doc = parse(page)
    imgs = [a for tag, a in doc.tags if tag == "img"]
    assert len(imgs) == 2
    for attrs in imgs:
        src, alt = attrs["src"], attrs["alt"]
        assert src is not None and src.startswith("data:image/png;base64,")
        assert alt and "plots/" not in alt and ".png" not in alt
    assert base64.b64decode(imgs[0]["src"].split(",", 1)[1]) == tiny_png()
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", page, re.S)
    assert len(captions) == 2 and "paper's Fig. 3" not in captions[1]
    assert "segment-length estimates" in captions[1]
    assert "A plot is missing: absent.png" in page
    # Base64 data may spell "http" by chance; everything else may not.
    assert "http" not in re.sub(r"base64,[A-Za-z0-9+/=]+", "", page).lower()
    assert not [t for t, _ in doc.tags if t in ("script", "link", "iframe", "object")]
    for _, attrs in doc.tags:
        for key in ("src", "href"):
            value = attrs.get(key)
            assert value is None or value.startswith(("data:", "#")), value
    assert '<meta name="viewport" content="width=device-width, initial-scale=1">' in page


def test_values_are_escaped(tmp_path: Path) -> None:
    metrics = full_metrics()
    metrics["perception"]["note"] = "<script>alert(1)</script>"
    metrics["meta"]["subject"] = 'eve"><script>x()</script>'
    metrics["perception"]["plots"].append('plots/<img src=x onerror="y">.png')
    page = write(tmp_path, metrics)
    assert "<script" not in page.lower()
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "&lt;over clear frames&gt;" in page  # definitions too (raw section)
    assert "&lt;b&gt;" in page  # the session path
    assert not [t for t, a in parse(page).tags if t == "img" and "onerror" in a]


def test_missing_and_truthless_sections_are_marked(tmp_path: Path) -> None:
    metrics = {
        "meta": {"session": "/data/x.mcap", "subject": None},
        "perception": {"truth": "absent", "frames": 10, "hand_found_share": 0.5},
        "timing": {"wall_s": 3.0, "realtime_factor": 8.0},
        "calibration": ["not", "a", "table"],
    }
    page = write(tmp_path, metrics, png=False)
    for name in ("glove", "local", "global"):
        assert f"Unavailable: {NOT_EVALUATED}" in section_html(page, name)
    perception = section_html(page, "perception")
    assert f"Unavailable: {NO_TRUTH}" in perception
    assert "50 % of the frames" in perception  # what needs no truth is still shown
    assert "raw section" in section_html(page, "calibration")
    assert "&quot;table&quot;" in page.split('<details id="raw"')[1]  # raw JSON
    assert RIG_DEFAULTS in page
    verdict = page.split('id="verdict"')[1].split("</section>")[0]
    assert "1 of 1 headline targets met" in verdict  # only the speed could be scored
    assert f"{len(TARGETS) - 1} could not be scored" in verdict
    rows = {r.figure: r for r in summary_rows(metrics)}
    assert rows["joint error, mean"].status == "n/a"
    assert rows["joint error, mean"].shown == NO_TRUTH
    assert rows["fused hand position error, occluded, mean"].shown == NOT_EVALUATED
    assert rows["real-time factor"].status == "pass"  # timing needs no truth


def test_the_tape_measure_target_reads_the_headed_skeletons() -> None:
    """With heading offsets learnt by the filter in the metrics (``imu_*_headed``), the target
    compares those skeletons and names the raw ratio beside them; without, the raw ones."""
    name = "IMU-only error, manual / auto-calibrated segments (occluded mean)"
    metrics = full_metrics()
    raw = {r.figure: r for r in summary_rows(metrics)}[name]
    pos = metrics["global"]["position_error_m"]
    pos["imu_auto_headed"] = {"occluded": {"mean": 0.012}}
    pos["imu_manual_headed"] = {"occluded": {"mean": 0.036}}
    headed = {r.figure: r for r in summary_rows(metrics)}[name]
    assert headed.value == pytest.approx(3.0) and headed.status == "pass"
    assert "manual 3.60 cm" in headed.shown and "auto 1.20 cm" in headed.shown
    assert f"without heading offsets {raw.value:.2f}×" in headed.shown
    pos["imu_manual_headed"]["occluded"]["mean"] = 0.024
    failing = {r.figure: r for r in summary_rows(metrics)}[name]
    assert failing.value == pytest.approx(2.0) and failing.status == "fail"
    assert raw.value == pytest.approx(3.0) and "without" not in raw.shown


def by_figure(rows: list[Any]) -> dict[str, Any]:
    return {r.figure: r for r in rows}


def test_pass_fail_marks(tmp_path: Path) -> None:
    metrics = full_metrics()
    rows = summary_rows(metrics)
    assert len(rows) == len(TARGETS)
    status = {r.figure: r.status for r in rows}
    failing = {
        "mounting error used for tracking, upper arm IMU",
        "merged / min(depth, glove) mean angle deviation (Table 4)",
    }
    assert {f for f, s in status.items() if s == "fail"} == failing
    # Without refined mountings the N-pose's are scored; with them, the refined ones.
    upper = "mounting error used for tracking, upper arm IMU"
    assert by_figure(rows)[upper].value == pytest.approx(3.4)
    assert "N-pose; N-pose (Eq. 9) 3.40°" in by_figure(rows)[upper].shown
    refined = full_metrics()
    refined["calibration"]["mounting_deg"] = {"head": 0.5, "upper_arm": 0.8, "forearm": 0.6}
    row = by_figure(summary_rows(refined))[upper]
    assert row.value == pytest.approx(0.8) and row.status == "pass"
    assert "refined; N-pose (Eq. 9) 3.40°" in row.shown
    assert {f for f, s in status.items() if s == "n/a"} == set()
    by = {r.figure: r for r in rows}
    assert by["side-tuned / generic joint-angle MAE"].value == pytest.approx(0.5)
    assert by["merged / min(depth, glove) joint-angle MAE"].value == pytest.approx(0.8)
    local = by["merged / min(depth, glove) joint-angle MAE"].shown
    assert local == "0.80× (merged 4.6°, depth 11.5°, glove 5.7°)"
    recal = full_metrics()
    recal["local"]["calibration_source"] = {"glove_model": "side.pt, recalibrated (learned merge)"}
    shown = {r.figure: r.shown for r in summary_rows(recal)}
    assert "glove (recalibrated)" in shown["merged / min(depth, glove) joint-angle MAE"]
    recal["local"]["merge"] = "alpha"
    shown = {r.figure: r.shown for r in summary_rows(recal)}
    assert "merged (alpha merge)" in shown["merged / min(depth, glove) joint-angle MAE"]
    manual = by["IMU-only error, manual / auto-calibrated segments (occluded mean)"]
    assert manual.value == pytest.approx(3.0) and manual.status == "pass"
    assert by["fused hand position error, occluded, mean"].shown.startswith("2.50 cm")
    # A value at the limit meets it; just past the limit flips the mark.
    at_limit = full_metrics()
    at_limit["timing"]["realtime_factor"] = 5.0
    at_limit["calibration"]["camera_imu_deg"] = 0.5
    by_limit = {r.figure: r.status for r in summary_rows(at_limit)}
    assert by_limit["real-time factor"] == "pass"
    assert by_limit["camera-to-IMU rotation error"] == "pass"
    metrics["global"]["position_error_m"]["fused"]["occluded"]["mean"] = 0.0301
    metrics["timing"]["realtime_factor"] = 4.9
    metrics["calibration"]["segments_m"]["max_abs"] = 0.0101
    by = {r.figure: r.status for r in summary_rows(metrics)}
    assert by["fused hand position error, occluded, mean"] == "fail"
    assert by["real-time factor"] == "fail"
    assert by["segment lengths, largest error"] == "fail"
    page = write(tmp_path, metrics)
    summary = page.split('<section id="summary">')[1].split("</section>")[0]
    assert summary.count("✗ missed") == 5
    assert summary.count("✓ met") == len(TARGETS) - 5


def test_odd_content_never_breaks_the_page(tmp_path: Path) -> None:
    metrics = {
        "meta": "not a table",
        "perception": {"joint_error_mm": "n/a", "confidence_auroc": None, "plots": "x.png"},
        "global": {"position_error_m": {"fused": None}, "runs": [{"a": 1}, {"a": 2, "b": [1]}]},
        "local": {"per_angle": {"angle_names": ["x"], "depth": "oops"}, "joint_mae_rad": [1]},
        "calibration": {"steps": "npose", "bones_mm": {"per_bone": [1, 2]}},
        "extra": {"deep": {"er": {"still": [1, {"x": 2}]}}},
    }
    page = write(tmp_path, metrics, png=False)
    assert "Extra" in page and "still" in page
    rows = {r.figure: r.status for r in summary_rows(metrics)}
    assert rows["joint error, mean"] == "n/a" and rows["confidence AUROC"] == "n/a"


def test_plots_outside_the_folder_are_not_read(tmp_path: Path) -> None:
    outside = tmp_path / "secret.png"
    outside.write_bytes(tiny_png())
    report = tmp_path / "report"
    metrics = {"meta": {}, "perception": {"plots": ["../secret.png"]}}
    page = write(report, metrics, png=False)
    assert "data:image" not in page and "outside the report folder" in page


def test_errors_are_handctl_errors(tmp_path: Path) -> None:
    with pytest.raises(HandctlError, match=r"metrics\.json"):
        write_html_report(tmp_path)
    (tmp_path / "metrics.json").write_text("[1, 2]")
    with pytest.raises(HandctlError, match="not a JSON object"):
        write_html_report(tmp_path)


def test_sections_kept_from_an_earlier_run_say_so(tmp_path: Path) -> None:
    metrics = full_metrics()
    now = {"session": metrics["meta"]["session"], "created_utc": metrics["meta"]["created_utc"]}
    before = {"session": "/data/older.mcap", "created_utc": "2026-12-01T00:00:00+00:00"}
    metrics["meta"]["sections"] = {"perception": now, "calibration": before}
    page = write(tmp_path, metrics)
    assert "written from" not in section_html(page, "perception")
    assert "/data/older.mcap" in section_html(page, "calibration")


@pytest.mark.parametrize(
    ("rel", "words"),
    [
        ("plots/confidence_00108.png", "frame 108"),
        ("plots/alpha_vs_error.png", "AUROC"),
        ("plots/position_error_cdf.png", "Fig. 14"),
        ("plots/new_kind_of_plot.png", "Plot: new kind of plot."),
    ],
)
def test_captions_say_what_a_plot_shows(rel: str, words: str) -> None:
    from handctl.evaluation.html_report import caption

    assert words in caption(rel)
    assert "plots/" not in caption(rel)


# -- in a browser ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tab() -> Any:
    reason = browser_missing()
    if reason:
        pytest.skip(reason)

    with browser() as port, open_page(port) as page:
        yield page


def wide_png(path: Path) -> None:
    """A real plot as matplotlib writes it, 1200 px wide (wider than a phone)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 4), dpi=100)
    ax.plot([0, 1, 2], [1, 0, 1], label="a line")
    ax.legend()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


@pytest.mark.parametrize("width", [1280, 390])
def test_report_in_a_browser(tab: Any, tmp_path: Path, width: int) -> None:
    metrics = full_metrics()
    # A long unbreakable path must not push the page sideways on a phone.
    metrics["meta"]["session"] = "/data/" + "very-long-folder-name" * 8 + "/take.mcap"
    metrics["perception"]["plots"] = ["plots/confidence_00108.png", "plots/alpha_vs_error.png"]
    for name in ("confidence_00108", "alpha_vs_error", "segment_convergence"):
        wide_png(tmp_path / "plots" / f"{name}.png")
    (tmp_path / "metrics.json").write_text(json.dumps(metrics))
    check = tab.check(write_html_report(tmp_path), width)
    assert check.console_errors == []
    assert check.overflow == [] and check.scroll_width <= width
    assert len(check.images) == 3 and all(i["loaded"] for i in check.images)
    assert all(i["caption"] and i["alt"] for i in check.images)
    assert check.tables <= 15
    if width == 1280:
        assert check.verdict_bottom is not None and check.verdict_bottom <= 800
