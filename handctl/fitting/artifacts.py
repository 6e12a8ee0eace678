"""The fitted artifacts handctl ships and finds: where they lie, their manifests, staleness.

Five kinds of artifact are fitted (:data:`ARTIFACT_KINDS`), each shipped once in the package
(:func:`shipped_artifacts`) with a manifest beside it (:mod:`handctl.provenance`). An artifact is
**stale** when its file no longer matches its manifest's sha256, or when an artifact it was
fitted through has changed since (a learned merge fitted through other depth weights than the
ones shipped now): :func:`artifact_status`. :func:`merge_check` is the same test for the merge a
``handctl eval`` or ``handctl track`` runs against the depth weights it loads. What a fit only
started from (:data:`STARTING_POINTS`: the weights a network was fine-tuned from) is recorded but
makes nothing stale: the network does not read it, and shipping it usually overwrites the file it
started from.

Not from the paper: its models are fitted once, by hand.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from handctl.errors import ConfigError, HandctlError
from handctl.fusion.error_model import DEFAULT_ERROR_MODEL
from handctl.fusion.learned_merge import DEFAULT_LEARNED_MERGE
from handctl.glove_model.label_prior import DEFAULT_LABEL_PRIOR
from handctl.glove_model.model import DEFAULT_WEIGHTS as DEFAULT_GLOVE_BASE
from handctl.perception.estimator import DEFAULT_WEIGHTS as DEFAULT_DEPTH_WEIGHTS
from handctl.provenance import (
    Manifest,
    atomic_write_text,
    manifest_path,
    package_relative,
    read_manifest,
    resolve_recorded,
    sha256_file,
)

__all__ = [
    "ARTIFACT_KINDS",
    "STARTING_POINTS",
    "ArtifactStatus",
    "artifact_status",
    "find_models",
    "merge_check",
    "ship_artifact",
    "shipped_artifacts",
]

ARTIFACT_KINDS = ("depth_weights", "glove_base", "label_prior", "error_model", "learned_merge")
"""In dependency order: each is fitted through some of the ones before it."""


def shipped_artifacts() -> dict[str, Path]:
    """The shipped file of each kind, ``{kind: path}`` in :data:`ARTIFACT_KINDS` order."""
    return {
        "depth_weights": DEFAULT_DEPTH_WEIGHTS,
        "glove_base": DEFAULT_GLOVE_BASE,
        "label_prior": DEFAULT_LABEL_PRIOR,
        "error_model": DEFAULT_ERROR_MODEL,
        "learned_merge": DEFAULT_LEARNED_MERGE,
    }


@dataclasses.dataclass(frozen=True)
class ArtifactStatus:
    """One artifact as ``handctl models`` shows it.

    Attributes
    ----------
    kind : str
        One of :data:`ARTIFACT_KINDS` (the manifest's; ``unknown`` without one).
    path : Path
    shipped : bool
        In the package.
    manifest : Manifest or None
    problems : tuple of str
        Why it is stale (empty: up to date with its manifest and its inputs).
    """

    kind: str
    path: Path
    shipped: bool
    manifest: Manifest | None
    problems: tuple[str, ...]

    @property
    def stale(self) -> bool:
        """Whether anything in :attr:`problems` says so."""
        return bool(self.problems)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record (``handctl models --json``)."""
        m = self.manifest
        return {
            "kind": self.kind,
            "path": package_relative(self.path),
            "shipped": self.shipped,
            "stale": self.stale,
            "problems": list(self.problems),
            "manifest": None if m is None else m.to_dict(),
        }


#: Records of ``fitted_through`` that name where a fit started, not what its artifact works through.
STARTING_POINTS = frozenset({"init_weights"})


def _through_problems(manifest: Manifest) -> list[str]:
    """What has changed among the artifacts ``manifest`` was fitted through."""
    out = []
    for kind, record in manifest.fitted_through.items():
        if kind in STARTING_POINTS:
            continue
        now = resolve_recorded(str(record["path"]))
        if not now.is_file():
            out.append(f"fitted through {kind} {record['path']}, which is not there now")
        elif sha256_file(now) != record["sha256"]:
            out.append(
                f"fitted through other {kind} (sha256 {str(record['sha256'])[:12]}) than "
                f"{record['path']} holds now ({sha256_file(now)[:12]})"
            )
    return out


def artifact_status(path: str | Path, kind: str | None = None) -> ArtifactStatus:
    """The manifest of ``path`` and what makes the artifact stale (module docstring).

    Raises
    ------
    ConfigError
        A manifest that cannot be read.
    """
    path = Path(path).resolve()
    shipped = path in {p.resolve() for p in shipped_artifacts().values()}
    manifest = read_manifest(path)
    if manifest is None:
        return ArtifactStatus(kind or "unknown", path, shipped, None, ("no manifest",))
    problems = []
    if not path.is_file():
        problems.append("the file is missing")
    elif sha256_file(path) != manifest.sha256:
        problems.append("the file has changed since its manifest was written")
    problems += _through_problems(manifest)
    return ArtifactStatus(manifest.kind, path, shipped, manifest, tuple(problems))


def find_models(roots: Iterable[str | Path]) -> list[ArtifactStatus]:
    """The shipped artifacts, then every artifact with a manifest under ``roots`` (user models:
    ``handctl fit`` and ``handctl train`` outputs), each with :func:`artifact_status`."""
    rows = [artifact_status(p, kind) for kind, p in shipped_artifacts().items()]
    seen = {r.path for r in rows}
    for root in roots:
        root = Path(root)
        if not root.is_dir():
            continue
        for found in sorted(root.rglob("*.manifest.json")):
            artifact = _artifact_of(found)
            if artifact is not None and artifact.resolve() not in seen:
                seen.add(artifact.resolve())
                rows.append(artifact_status(artifact))
    return rows


def _artifact_of(manifest_file: Path) -> Path | None:
    """The artifact a manifest file describes (its ``artifact`` field names it)."""
    try:
        name = json.loads(manifest_file.read_text(encoding="utf-8")).get("artifact")
    except (OSError, ValueError):
        return None
    if not isinstance(name, str):
        return None
    artifact = manifest_file.with_name(name)
    return artifact if manifest_path(artifact) == manifest_file else None


_MERGE_FILES: Mapping[str, Path] = {
    "learned": DEFAULT_LEARNED_MERGE,
    "error-model": DEFAULT_ERROR_MODEL,
}


def merge_check(merge: str, depth_weights: str | Path | None) -> dict[str, Any]:
    """Whether the merge a replay runs was fitted through the depth weights it loads.

    Parameters
    ----------
    merge : str
        The ``--merge`` option (``learned``, ``error-model``, ``alpha`` or a ``.json`` file).
    depth_weights : path or None
        The ``--model`` option (None: the shipped weights).

    Returns
    -------
    dict
        ``merge_file`` (None for ``alpha``, which is fitted on nothing), ``fitted_through``
        (the depth weights' sha256 in the merge's manifest, or None when it has no manifest or
        does not say), ``depth_weights`` and ``depth_weights_sha256`` (what is loaded),
        ``consistent`` (True, False, or None when unknown) and ``warning`` (a sentence, or None).
        Recorded in ``metrics.json`` as ``local.merge_check``.
    """
    weights = Path(depth_weights) if depth_weights is not None else DEFAULT_DEPTH_WEIGHTS
    file = _MERGE_FILES.get(merge) or (Path(merge) if merge.endswith(".json") else None)
    out: dict[str, Any] = {
        "merge_file": None if file is None else package_relative(file),
        "fitted_through": None,
        "depth_weights": package_relative(weights),
        "depth_weights_sha256": sha256_file(weights) if weights.is_file() else None,
        "consistent": None,
        "warning": None,
    }
    if file is None:
        return out
    try:
        manifest = read_manifest(file)
    except ConfigError as exc:
        out["warning"] = f"the merge's manifest cannot be read ({exc})"
        return out
    record = None if manifest is None else manifest.fitted_through.get("depth_weights")
    if record is None:
        out["warning"] = (
            f"the merge {out['merge_file']} has no manifest naming the depth weights it was "
            "fitted through: whether it suits these weights is unknown"
        )
        return out
    out["fitted_through"] = record["sha256"]
    out["consistent"] = record["sha256"] == out["depth_weights_sha256"]
    if not out["consistent"]:
        out["warning"] = (
            f"the merge {out['merge_file']} was fitted through other depth weights "
            f"(sha256 {str(record['sha256'])[:12]}, {record['path']}) than the ones loaded "
            f"({out['depth_weights']}, {str(out['depth_weights_sha256'])[:12]}): its "
            "corrections were learnt on another network's errors; refit it (handctl fit merge) "
            "or compare with --merge alpha"
        )
    return out


def ship_artifact(source: str | Path, kind: str) -> Path:
    """Copy a fitted artifact, its sidecar (``.json`` beside a ``.pt``) and its manifest over the
    shipped one of ``kind``; the only way a rebuilt artifact enters the package.

    Refuses an artifact without a manifest, of another kind, changed since its manifest, or
    made from a tree with uncommitted changes (``--allow-dirty``).

    Returns
    -------
    Path
        The shipped file.

    Raises
    ------
    ConfigError
        Any of the refusals above, or an unknown ``kind``.
    """
    ship = shipped_artifacts()
    if kind not in ship:
        raise ConfigError(f"kind must be one of {', '.join(ARTIFACT_KINDS)}, got {kind!r}")
    source = Path(source)
    if not source.is_file():
        raise ConfigError(f"{source}: no such file")
    manifest = read_manifest(source)
    if manifest is None:
        raise ConfigError(f"{source} has no manifest ({manifest_path(source).name}): not shipped")
    if manifest.kind != kind:
        raise ConfigError(f"{source} is a {manifest.kind}, not a {kind}")
    if sha256_file(source) != manifest.sha256:
        raise ConfigError(f"{source} has changed since its manifest was written: not shipped")
    if manifest.dirty:
        raise ConfigError(
            f"{source} was fitted from a tree with uncommitted changes (--allow-dirty): refit "
            "it from a clean tree to ship it"
        )
    dest = ship[kind]
    sidecar = source.with_suffix(".json")
    try:
        shutil.copyfile(source, dest)
        if source.suffix == ".pt" and sidecar.is_file():
            shutil.copyfile(sidecar, dest.with_suffix(".json"))
    except OSError as exc:
        raise HandctlError(f"cannot ship {source} to {dest}: {exc.strerror or exc}") from None
    record = dataclasses.replace(manifest, artifact=dest.name).to_dict()
    atomic_write_text(manifest_path(dest), json.dumps(record, indent=2) + "\n")
    return dest
