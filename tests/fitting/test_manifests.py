"""Artifact manifests (:mod:`handctl.provenance`), staleness, the merge check of eval and track,
shipping, and ``handctl models`` (:mod:`handctl.fitting.artifacts`)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from handctl import provenance
from handctl.cli.main import main
from handctl.errors import ConfigError
from handctl.fitting import artifacts
from handctl.provenance import (
    Manifest,
    fitted_through,
    manifest_path,
    read_manifest,
    require_clean_tree,
    sha256_file,
    write_manifest,
)

REPO = Path(__file__).resolve().parents[2]


def _artifact(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    return path


def _manifest(path: Path, kind: str, through: dict | None = None, dirty: bool = False) -> Path:
    return write_manifest(
        path,
        kind=kind,
        command="handctl fit test",
        config={"x": 1},
        users=["train-9000"],
        through=through or {},
        source=("abc123", dirty),
    )


def test_a_dirty_tree_is_refused_unless_allowed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(provenance, "git_revision", lambda: "abc123-dirty")
    with pytest.raises(ConfigError, match=r"uncommitted changes.*--allow-dirty"):
        require_clean_tree(False)
    assert require_clean_tree(True) == ("abc123", True)
    monkeypatch.setattr(provenance, "git_revision", lambda: "abc123")
    assert require_clean_tree(False) == ("abc123", False)
    monkeypatch.setattr(provenance, "git_revision", lambda: None)  # an installed package
    assert require_clean_tree(False) == ("unknown", False)


def test_a_manifest_records_the_artifact_and_what_it_went_through(tmp_path: Path) -> None:
    base = _artifact(tmp_path, "base.pt", "weights")
    merge = _artifact(tmp_path, "merge.json", "{}")
    path = _manifest(merge, "learned_merge", fitted_through({"glove_base": base}), dirty=True)
    assert path == tmp_path / "merge.manifest.json" == manifest_path(merge)
    m = read_manifest(merge)
    assert m is not None
    assert (m.kind, m.artifact, m.git_revision, m.dirty) == (
        "learned_merge",
        "merge.json",
        "abc123",
        True,
    )
    assert m.sha256 == sha256_file(merge)
    assert m.fitted_through == {"glove_base": {"path": str(base), "sha256": sha256_file(base)}}
    assert list(m.users) == ["train-9000"] and m.legacy is None
    assert read_manifest(base) is None


def test_a_bad_manifest_is_one_clear_error(tmp_path: Path) -> None:
    merge = _artifact(tmp_path, "merge.json", "{}")
    manifest_path(merge).write_text('{"format": "something else"}')
    with pytest.raises(ConfigError, match="not a 'handctl manifest v1' file"):
        read_manifest(merge)
    manifest_path(merge).write_text("{not json")
    with pytest.raises(ConfigError, match="cannot read the manifest"):
        read_manifest(merge)
    record = {"format": provenance.MANIFEST_FORMAT, "kind": "learned_merge"}
    with pytest.raises(ConfigError, match="missing artifact"):
        Manifest.from_dict(record)


def test_staleness_of_the_file_and_of_what_it_was_fitted_through(tmp_path: Path) -> None:
    depth = _artifact(tmp_path, "depth.pt", "v1")
    merge = _artifact(tmp_path, "merge.json", "{}")
    assert artifacts.artifact_status(merge).problems == ("no manifest",)
    _manifest(merge, "learned_merge", fitted_through({"depth_weights": depth}))
    assert not artifacts.artifact_status(merge).stale
    depth.write_text("v2")  # the depth network is retrained
    (problem,) = artifacts.artifact_status(merge).problems
    assert problem.startswith("fitted through other depth_weights")
    merge.write_text('{"edited": 1}')
    assert "the file has changed since its manifest was written" in (
        artifacts.artifact_status(merge).problems
    )
    depth.unlink()
    assert any("not there now" in p for p in artifacts.artifact_status(merge).problems)


def test_the_weights_a_network_started_from_make_it_not_stale(tmp_path: Path) -> None:
    """Shipping a fine-tuned network overwrites the file it was fine-tuned from: the record of
    where it started stays, and the network is not stale for it."""
    init = _artifact(tmp_path, "depth_pose.pt", "v5")
    net = _artifact(tmp_path, "model.pt", "v9")
    _manifest(net, "depth_weights", fitted_through({"init_weights": init}))
    init.write_text("v9")  # shipped over its starting point
    status = artifacts.artifact_status(net)
    assert not status.stale and status.problems == ()
    assert status.manifest is not None and "init_weights" in status.manifest.fitted_through


def test_every_shipped_artifact_has_a_manifest_that_matches_it() -> None:
    ship = artifacts.shipped_artifacts()
    assert tuple(ship) == artifacts.ARTIFACT_KINDS
    for kind, path in ship.items():
        m = read_manifest(path)
        assert m is not None, kind
        assert m.kind == kind and m.artifact == path.name
        assert m.sha256 == sha256_file(path), f"{kind} changed without its manifest"
        assert m.users and m.command and m.created_utc
    # The merge names the depth weights and the glove base its training data went through.
    merge = read_manifest(ship["learned_merge"])
    assert merge is not None and {"depth_weights", "glove_base"} <= set(merge.fitted_through)


def test_provenance_under_handctl_points_at_benchmarks_only_in_legacy_records() -> None:
    """The files made by benchmark scripts before ``handctl fit`` say so in their own records
    and in manifests marked legacy; nothing else under handctl/ points there as provenance."""
    hits = subprocess.run(
        ["git", "grep", "-l", "benchmarks/bench_", "--", "handctl/"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=False,
    )
    if hits.returncode > 1:
        pytest.skip("not a git checkout")
    own_records = {
        f"handctl/{p}"
        for p in (
            "fusion/error_models/default.json",
            "fusion/error_models/learned_merge.json",
            "glove_model/weights/label_prior.json",
        )
    }
    # These cite a benchmark's figure, not an origin.
    measured = {"handctl/perception/training.py", "handctl/recording/memory.py"}
    for name in hits.stdout.split():
        if name.endswith(".manifest.json"):
            m = read_manifest(
                (REPO / name).with_name(json.loads((REPO / name).read_text())["artifact"])
            )
            assert m is not None and m.legacy and "benchmark" in m.legacy, name
        else:
            assert name in own_records | measured, name


def test_merge_check_compares_the_merges_depth_weights_with_the_loaded_ones(
    tmp_path: Path,
) -> None:
    depth = _artifact(tmp_path, "depth.pt", "v1")
    other = _artifact(tmp_path, "other.pt", "v2")
    merge = _artifact(tmp_path, "merge.json", "{}")
    assert artifacts.merge_check(str(merge), depth)["warning"].endswith("unknown")
    _manifest(merge, "learned_merge", fitted_through({"depth_weights": depth}))
    same = artifacts.merge_check(str(merge), depth)
    assert same["consistent"] is True and same["warning"] is None
    assert same["fitted_through"] == sha256_file(depth)
    changed = artifacts.merge_check(str(merge), other)
    assert changed["consistent"] is False
    assert "fitted through other depth weights" in changed["warning"]
    assert changed["depth_weights_sha256"] == sha256_file(other)
    alpha = artifacts.merge_check("alpha", other)  # fitted on nothing
    assert alpha["merge_file"] is None and alpha["warning"] is None
    shipped = artifacts.merge_check("learned", None)
    assert shipped["merge_file"] == "handctl/fusion/error_models/learned_merge.json"
    assert shipped["consistent"] is not None


def test_ship_refuses_what_may_not_be_shipped_and_copies_the_rest(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "pkg" / "label_prior.json"
    target.parent.mkdir()
    monkeypatch.setattr(artifacts, "shipped_artifacts", lambda: {"label_prior": target})
    prior = _artifact(tmp_path, "prior.json", "{}")
    with pytest.raises(ConfigError, match="has no manifest"):
        artifacts.ship_artifact(prior, "label_prior")
    _manifest(prior, "label_prior", dirty=True)
    with pytest.raises(ConfigError, match="uncommitted changes"):
        artifacts.ship_artifact(prior, "label_prior")
    _manifest(prior, "error_model")
    with pytest.raises(ConfigError, match="is a error_model, not a label_prior"):
        artifacts.ship_artifact(prior, "label_prior")
    with pytest.raises(ConfigError, match="kind must be one of"):
        artifacts.ship_artifact(prior, "merge")
    _manifest(prior, "label_prior")
    prior.write_text('{"edited": 1}')
    with pytest.raises(ConfigError, match="changed since its manifest"):
        artifacts.ship_artifact(prior, "label_prior")
    assert not target.exists()
    _manifest(prior, "label_prior")
    assert artifacts.ship_artifact(prior, "label_prior") == target
    assert target.read_text() == prior.read_text()
    m = read_manifest(target)
    assert m is not None and m.artifact == "label_prior.json" and m.sha256 == sha256_file(target)


def test_models_lists_shipped_and_user_models(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    user = _artifact(tmp_path, "merge.json", "{}")
    _manifest(user, "learned_merge")
    _artifact(tmp_path, "loose.json", "{}")  # no manifest: not a model handctl knows
    assert main(["models", str(tmp_path), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["kind"] for r in rows[:5]] == list(artifacts.ARTIFACT_KINDS)
    assert all(r["shipped"] for r in rows[:5])
    assert len(rows) == 6 and rows[5]["path"] == str(user.resolve())
    assert rows[5]["stale"] is False and rows[5]["manifest"]["users"] == ["train-9000"]
    assert main(["models", str(tmp_path)]) == 0
    table = capsys.readouterr().err
    # One status per row (the user's merge is up to date); why a model is stale is printed
    # below the table.
    stale = sum(r["stale"] for r in rows)
    assert table.count("up to date") == len(rows) - stale and table.count("stale") == stale
    assert stale == 0 or "fitted through other" in table


def test_train_depth_writes_the_networks_manifest(tmp_path: Path) -> None:
    out = tmp_path / "run"
    assert main(["train", "depth", "--preset", "tiny", "--out", str(out), "-q"]) == 0
    manifest = read_manifest(out / "model.pt")
    assert manifest is not None and manifest.kind == "depth_weights"
    assert manifest.sha256 == sha256_file(out / "model.pt")
    assert list(manifest.users) == ["train-0000"]  # the tiny preset renders one subject
    assert manifest.command == f"handctl train depth --out {out} --preset tiny --quiet"
    assert manifest.config["data"]["n_takes"] == 1
