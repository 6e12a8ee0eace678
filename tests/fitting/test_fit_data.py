"""``handctl fit data`` (:mod:`handctl.fitting.data`): user specs, resuming, refusals. The demo's
run itself is tested end to end in tests/integration/test_demo_cli.py; here it is replaced by
a stand-in that writes what the real one writes and counts its calls."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from handctl.cli.main import main
from handctl.errors import CalibrationError, ConfigError
from handctl.fitting import data as fit_data


def test_users_are_ranges_and_names() -> None:
    assert fit_data.parse_users("train-0480..0482, train-0490") == [
        "train-0480",
        "train-0481",
        "train-0482",
        "train-0490",
    ]
    assert fit_data.parse_users("train-0009..train-0011,train-0010") == [
        "train-0009",
        "train-0010",
        "train-0011",
    ]
    with pytest.raises(ConfigError, match="runs backwards"):
        fit_data.parse_users("train-0482..0480")
    with pytest.raises(ConfigError, match="not a range"):
        fit_data.parse_users("train-0480..eval-0002")
    with pytest.raises(ConfigError, match="names no user"):
        fit_data.parse_users(" , ")


@pytest.fixture
def fake_demo(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The demo's run and the depth track replaced; returns the users the demo ran for."""
    calls: list[str] = []

    def run_demo(out: Path, *, subject: str, **_: Any) -> None:
        if subject == "train-0999":
            raise CalibrationError("demo, calibration: the N-pose filter did not converge")
        calls.append(subject)
        (out / "sessions").mkdir(parents=True)
        for take in ("calibration", "apriltag", "test"):
            (out / "sessions" / f"{take}.mcap").write_bytes(b"take")
        (out / "subjects" / subject).mkdir(parents=True)
        (out / "report").mkdir()
        (out / "report" / "index.html").write_text("<html></html>")
        (out / "demo.json").write_text(json.dumps({"subject": subject}))

    def load_track(take: Path, cached: Path) -> None:
        assert take.is_file()
        cached.write_bytes(b"track")

    monkeypatch.setattr(fit_data, "run_demo", run_demo)
    monkeypatch.setattr(fit_data, "load_track", load_track)
    return calls


def test_users_done_with_the_same_inputs_are_kept(
    tmp_path: Path, fake_demo: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    users = ["train-0600", "train-0601"]
    rows = fit_data.make_data(users, tmp_path, quick=True)
    assert [r.status for r in rows] == ["made", "made"] and fake_demo == users
    assert all((tmp_path / u / fit_data.FINISHED_FILE).is_file() for u in users)
    # What no fit reads is gone: the report and the calibration takes.
    folder = tmp_path / users[0]
    assert sorted(p.name for p in folder.iterdir()) == [
        "demo.json",
        fit_data.FINISHED_FILE,
        "sessions",
        "subjects",
        "test.track.npz",
    ]
    assert [p.name for p in (folder / "sessions").iterdir()] == ["test.mcap"]
    again = fit_data.make_data(users, tmp_path, quick=True)
    assert [r.status for r in again] == ["kept", "kept"] and fake_demo == users
    # The full plan is another input: every user is made again.
    assert [r.status for r in fit_data.make_data(users[:1], tmp_path)] == ["made"]
    # So is a new artifact (a retrained depth network changes its sha256).
    real = fit_data.demo_artifacts
    monkeypatch.setattr(
        fit_data,
        "demo_artifacts",
        lambda base=None: {**real(base), "depth_weights": {"path": "x", "sha256": "new"}},
    )
    assert [r.status for r in fit_data.make_data(users[:1], tmp_path)] == ["made"]
    assert fit_data.data_folders([tmp_path]) == [tmp_path / u for u in users]


def test_an_interrupted_user_is_made_again_and_a_failed_one_lets_the_rest_go_on(
    tmp_path: Path, fake_demo: list[str]
) -> None:
    half = tmp_path / "train-0600"
    (half / "sessions").mkdir(parents=True)
    (half / "sessions" / "calibration.mcap").write_bytes(b"half a take")
    rows = fit_data.make_data(["train-0999", "train-0600"], tmp_path, quick=True)
    assert [r.status for r in rows] == ["failed", "made"]
    assert "calibration" in rows[0].message
    assert not (half / "sessions" / "calibration.mcap").exists()
    assert not (tmp_path / "train-0999" / fit_data.FINISHED_FILE).exists()
    assert fit_data.data_folders([tmp_path]) == [half]


def test_folders_holding_other_files_and_depth_training_users_are_refused(
    tmp_path: Path, fake_demo: list[str]
) -> None:
    mine = tmp_path / "train-0600"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    (row,) = fit_data.make_data(["train-0600"], tmp_path, quick=True)
    assert row.status == "failed" and "notes.txt" in row.message
    assert (mine / "notes.txt").read_text() == "mine"
    with pytest.raises(ConfigError, match="depth network was trained on renders of train-0005"):
        fit_data.make_data(["train-0005", "train-0600"], tmp_path, quick=True)
    with pytest.raises(ConfigError, match="holds no finished user folder"):
        fit_data.data_folders([tmp_path])
    assert fake_demo == []


def test_the_command_reports_each_user_and_fails_when_one_did(
    tmp_path: Path, fake_demo: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "data"
    assert main(["fit", "data", "--users", "train-0600..0601", "--out", str(out), "-q"]) == 0
    assert "2 made, 0 kept" in " ".join(capsys.readouterr().err.split())  # rich wraps lines
    rc = main(["fit", "data", "--users", "train-0600,train-0999", "--out", str(out), "-q"])
    err = capsys.readouterr().err
    assert rc == 1 and "0 made, 1 kept (same inputs), 1 failed" in " ".join(err.split())
    assert err.strip().splitlines()[-1].startswith("error: 1 user(s) failed (train-0999)")


def test_the_chain_ships_each_artifact_after_what_it_is_fitted_through(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import shlex

    from handctl.fitting.artifacts import ARTIFACT_KINDS
    from handctl.fitting.chain import rebuild_steps

    steps = [s.command for s in rebuild_steps("train-0480..0483", Path("runs/d"))]
    shipped = [
        next(i for i, c in enumerate(steps) if c.endswith(f"--kind {k}")) for k in ARTIFACT_KINDS
    ]
    assert shipped == sorted(shipped)  # depth -> glove base -> label prior -> error model -> merge
    for i in shipped:
        assert steps[i + 1].startswith("git add handctl/ && git commit")
    fits = {
        k: steps.index(next(c for c in steps if c.startswith(f"handctl fit {k} ")))
        for k in ("label-prior", "error-model", "merge")
    }
    data = [
        i for i, c in enumerate(steps) if c.startswith("handctl fit data --users train-0480..0483")
    ]
    # The label prior's data after the depth weights and glove base are committed; the data is
    # made again after the label prior is, before the error model and the merge.
    assert shipped[1] < data[0] < fits["label-prior"] < shipped[2] < data[1] < fits["error-model"]
    assert fits["error-model"] < fits["merge"]
    for command in steps:
        words = shlex.split(command)
        if words[0] == "handctl" and words[1] in ("fit", "train"):
            assert main([words[1], words[2], "--help"]) == 0, command  # every step exists
    capsys.readouterr()
    assert main(["fit", "chain", "--users", "train-0480..0483"]) == 0
    assert capsys.readouterr().out.count("handctl fit ship") == len(ARTIFACT_KINDS)


def test_an_engine_makes_the_same_users_as_the_loop(tmp_path: Path, fake_demo: list[str]) -> None:
    """The engine path (here the sequential engine, so the stand-ins apply) gives the rows and
    folders of the in-process loop, in the users' order, with a failing user kept as failed."""
    from handctl.parallel.engine import make_engine

    users = ["train-0480", "train-0999", "train-0481"]
    loop = fit_data.make_data(users, tmp_path / "loop")
    engine = make_engine("sequential")
    on_engine = fit_data.make_data(users, tmp_path / "engine", engine=engine)
    assert [(r.user, r.status, r.message) for r in on_engine] == [
        (r.user, r.status, r.message) for r in loop
    ]
    assert [r.status for r in on_engine] == ["made", "failed", "made"]
    for user in ("train-0480", "train-0481"):
        for name in ("demo.json", "test.track.npz"):
            a, b = tmp_path / "loop" / user / name, tmp_path / "engine" / user / name
            assert a.read_bytes() == b.read_bytes()


@pytest.mark.slow
def test_a_process_pool_makes_what_the_loop_makes(tmp_path: Path) -> None:
    """One real quick user, made in this process and in a pool worker: the same depth track."""
    import numpy as np

    from handctl.parallel.engine import make_engine

    fit_data.make_data(["train-0480"], tmp_path / "loop", quick=True)
    engine = make_engine("local", workers=1)
    try:
        rows = fit_data.make_data(["train-0480"], tmp_path / "pool", quick=True, engine=engine)
    finally:
        engine.close()
    assert [r.status for r in rows] == ["made"]
    with (
        np.load(tmp_path / "loop" / "train-0480" / "test.track.npz") as a,
        np.load(tmp_path / "pool" / "train-0480" / "test.track.npz") as b,
    ):
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            np.testing.assert_array_equal(a[key], b[key])


def _options(command: str) -> tuple[list[str], dict[str, str]]:
    """A chain command's ``--set`` values and its other ``--name value`` options."""
    import shlex

    words = shlex.split(command)
    sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    named = {
        w[2:]: words[i + 1]
        for i, w in enumerate(words[:-1])
        if w.startswith("--") and w != "--set" and not words[i + 1].startswith("--")
    }
    return sets, named


def test_the_chain_commands_name_settings_the_commands_accept() -> None:
    """Every depth run's settings load through the strict loader, and the glove data names a
    finger motion the reference capture accepts (the chain once named ``mixed``, which needs
    an ICVL folder since the simulator stopped looking for one beside the checkout)."""
    from handctl.fitting.chain import SHIPPED_DEPTH_RUN, rebuild_steps
    from handctl.glove_model.reference import ReferenceConfig
    from handctl.perception.training import resolve_config

    steps = [s.command for s in rebuild_steps("train-0480..0483", Path("runs/d"))]
    depth = [c for c in steps if c.startswith("handctl train depth ")]
    assert depth and all(resolve_config("default", None, _options(c)[0]) for c in depth)
    assert f"handctl fit ship runs/depth/{SHIPPED_DEPTH_RUN}/model.pt --kind depth_weights" in steps
    (glove,) = [c for c in steps if c.startswith("handctl train glove-data ")]
    _, named = _options(glove)
    cfg = ReferenceConfig(
        n_subjects=int(named["reference-subjects"]),
        seconds=float(named["seconds"]),
        every=int(named["every"]),
        fingers=named["fingers"],
        seed=int(named["seed"]),
    )
    assert cfg.fingers == "library"
