"""A subject's calibration profile: ``configs/subjects/<name>/calibration.toml``.

One table per calibration step (``npose``, ``camera_imu``, ``segments``, ``bones``), each with
its values, their uncertainties and a ``provenance`` table (the sessions it came from, handctl
version, git revision, time). Re-running a step replaces only that step's table; the file is
written atomically, so a failed calibration never leaves half a profile. Bulky per-step
outputs (the segment filter's convergence history) live beside it in the same folder.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from handctl.errors import CalibrationError, ConfigError

__all__ = [
    "PROFILE_FILE",
    "PROFILE_FORMAT",
    "STEPS",
    "CalibrationProfile",
    "check_subject_name",
    "profile_dir",
    "provenance",
    "subjects_root",
]

PROFILE_FILE = "calibration.toml"
PROFILE_FORMAT = 1
STEPS: tuple[str, ...] = ("npose", "camera_imu", "segments", "bones")
"""Calibration steps, in the order ``handctl calibrate all`` runs them."""

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
SUBJECTS_ENV = "HANDCTL_SUBJECTS_DIR"


def check_subject_name(name: str) -> str:
    """A subject name that is safe as a folder name (letters, digits, ``._-``; ≤ 64).

    Raises
    ------
    ConfigError
        Anything else (empty, path separators, leading dot).
    """
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ConfigError(
            f"subject name {name!r} must be 1-64 letters, digits, '.', '_' or '-' "
            "and start with a letter or digit"
        )
    return name


def subjects_root() -> Path:
    """Folder of the subject profiles: ``$HANDCTL_SUBJECTS_DIR``, else ``configs/subjects``
    below the current directory."""
    env = os.environ.get(SUBJECTS_ENV)
    return Path(env) if env else Path("configs") / "subjects"


def profile_dir(subject: str, root: str | Path | None = None) -> Path:
    """The profile folder of ``subject`` (not created)."""
    base = subjects_root() if root is None else Path(root)
    return base / check_subject_name(subject)


def provenance(sessions: list[str | Path], **extra: Any) -> dict[str, Any]:
    """The provenance table of a step: resolved session paths, version, revision, time."""
    from handctl import __version__
    from handctl.provenance import git_revision, utc_now

    record: dict[str, Any] = {
        "sessions": [str(Path(s).resolve()) for s in sessions],
        "handctl_version": __version__,
        "git_revision": git_revision() or "unknown",
        "created_utc": utc_now(),
    }
    record.update(extra)
    return record


@dataclass(frozen=True)
class CalibrationProfile:
    """The calibration of one subject.

    Attributes
    ----------
    subject : str
        The subject's name (the profile folder's name).
    sections : mapping of str to dict
        Step name (one of :data:`STEPS`) to its TOML table.
    """

    subject: str
    sections: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_subject_name(self.subject)
        unknown = sorted(set(self.sections) - set(STEPS))
        if unknown:
            raise ConfigError(f"unknown calibration step(s) {unknown}; known: {list(STEPS)}")

    # -- reading --------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> CalibrationProfile:
        """Read a profile file.

        Raises
        ------
        ConfigError
            Missing or malformed file, an unsupported format, or unknown tables.
        """
        from handctl.config.loader import load_toml

        path = Path(path)
        data = load_toml(path)
        head = data.get("profile")
        if not isinstance(head, dict):
            raise ConfigError(f"{path}: not a calibration profile (no [profile] table)")
        fmt = head.get("format")
        if fmt != PROFILE_FORMAT:
            raise ConfigError(
                f"{path}: profile format {fmt!r} is not supported (this handctl reads "
                f"format {PROFILE_FORMAT})"
            )
        subject = head.get("subject")
        if not isinstance(subject, str):
            raise ConfigError(f"{path}: profile.subject must be a string")
        extra = sorted(set(data) - {"profile", *STEPS})
        if extra:
            known = ", ".join(("profile", *STEPS))
            raise ConfigError(f"{path}: unknown table(s) {extra}; known: {known}")
        sections = {k: data[k] for k in STEPS if k in data}
        for name, table in sections.items():
            if not isinstance(table, dict):
                raise ConfigError(f"{path}: [{name}] must be a table")
        return cls(subject, sections)

    @classmethod
    def for_subject(
        cls, subject: str, root: str | Path | None = None, *, missing_ok: bool = False
    ) -> CalibrationProfile:
        """The profile of ``subject`` under ``root`` (an empty one if absent and ``missing_ok``).

        Raises
        ------
        CalibrationError
            No profile and not ``missing_ok``.
        ConfigError
            A profile that does not read.
        """
        path = profile_dir(subject, root) / PROFILE_FILE
        if not path.exists():
            if missing_ok:
                return cls(subject)
            raise CalibrationError(
                f"subject {subject!r} has no calibration profile ({path}); "
                f"run `handctl calibrate all SESSION... --subject {subject}`"
            )
        profile = cls.load(path)
        if profile.subject != subject:
            raise ConfigError(f"{path} is the profile of {profile.subject!r}, not {subject!r}")
        return profile

    def has(self, step: str) -> bool:
        """Whether the profile holds ``step``."""
        return step in self.sections

    def section(self, step: str) -> Mapping[str, Any]:
        """The table of ``step``.

        Raises
        ------
        CalibrationError
            The profile lacks it (with the command that makes it).
        """
        if step not in self.sections:
            cli = step.replace("_", "-")
            raise CalibrationError(
                f"the profile of {self.subject!r} has no {step} calibration; run "
                f"`handctl calibrate {cli} SESSION... --subject {self.subject}`"
            )
        return self.sections[step]

    # -- writing --------------------------------------------------------------------------------
    def with_sections(self, updates: Mapping[str, Mapping[str, Any]]) -> CalibrationProfile:
        """A copy with ``updates`` replacing (or adding) those steps' tables."""
        merged = {k: v for k, v in self.sections.items() if k not in updates}
        merged.update(updates)
        return CalibrationProfile(self.subject, {k: merged[k] for k in STEPS if k in merged})

    def to_toml(self) -> str:
        """The profile as TOML text, steps in :data:`STEPS` order."""
        from handctl.config.dump import dump_toml
        from handctl.provenance import utc_now

        header = (
            f"Calibration profile of subject {self.subject}, written by `handctl calibrate`.\n"
            "Re-running one step (npose, camera-imu, segments, bones) replaces only its table.\n"
            "Rotations are quaternions (w, x, y, z); R_a_b maps frame-b coordinates to frame a;\n"
            "lengths in metres, angles in degrees where the key says _deg."
        )
        body: dict[str, Any] = {
            "profile": {"subject": self.subject, "format": PROFILE_FORMAT, "updated_utc": utc_now()}
        }
        body.update({k: dict(self.sections[k]) for k in STEPS if k in self.sections})
        return dump_toml(body, header=header)

    def save(self, root: str | Path | None = None) -> Path:
        """Write ``<root>/<subject>/calibration.toml`` atomically; returns its path.

        Raises
        ------
        HandctlError
            The folder cannot be created or written.
        """
        from handctl.errors import HandctlError
        from handctl.provenance import atomic_write_text

        folder = profile_dir(self.subject, root)
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise HandctlError(f"cannot create {folder}: {exc.strerror or exc}") from None
        return atomic_write_text(folder / PROFILE_FILE, self.to_toml())
