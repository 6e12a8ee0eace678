"""Where an output came from: the git revision, the time, and atomic writes of text outputs.

Every file handctl writes for later use (reports, profiles, model sidecars) records the
revision and time that made it; writes go through a temporary file and a rename, so a crash
never leaves half a file.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from datetime import datetime, timezone
from pathlib import Path

from handctl.errors import HandctlError

__all__ = ["atomic_write_text", "git_revision", "utc_now"]


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once at import: os.umask can only be read by setting it


def git_revision() -> str | None:
    """The git revision of the handctl source tree (with ``-dirty`` when it has local changes),
    or None outside a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(
            ["git", "-C", str(root), "describe", "--always", "--dirty", "--abbrev=40"],
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return (rev.stdout.strip() or None) if rev.returncode == 0 else None


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename.

    Raises
    ------
    HandctlError
        The folder is missing or not writable.
    """
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
        try:
            # mkstemp makes the file private (0600); give it the permissions of a plain open().
            os.chmod(tmp, 0o666 & ~_UMASK)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(text)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    except OSError as exc:
        raise HandctlError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path
