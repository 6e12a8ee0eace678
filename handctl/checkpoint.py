"""Reading torch files safely: ``weights_only`` always, and every way a file can be wrong (not a
checkpoint, truncated, a pickle that would run code, another network's weights) ends in one
:class:`~handctl.errors.ConfigError` line instead of torch's multi-line traceback."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from handctl.errors import ConfigError


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def load_torch_file(path: str | Path, *, device: str = "cpu", what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)``, with a one-line error for a bad file.

    Parameters
    ----------
    path : str or Path
        The ``.pt`` file.
    device : str
        ``map_location`` of the tensors.
    what : str
        What the file is meant to be, for the message (e.g. ``"glove model"``).

    Raises
    ------
    ConfigError
        No such file, or a file torch cannot read as plain tensors and containers.
    """
    import pickle
    import zipfile

    import torch

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"no {what} at {p}")
    try:
        return torch.load(p, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        # weights_only refuses anything but tensors and plain containers: either a pickle of
        # other objects (which could run code on load) or a file that is not a checkpoint.
        raise ConfigError(
            f"cannot load {what} {p}: not a plain state dict ({_first_line(exc)[:120]})"
        ) from None
    except (RuntimeError, OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ConfigError(f"cannot load {what} {p}: {_first_line(exc)}") from None


def load_state_dict_into(
    module: Any, path: str | Path, *, device: str = "cpu", what: str = "checkpoint"
) -> None:
    """Load the state dict in ``path`` into ``module`` (ConfigError if it does not fit)."""
    state = load_torch_file(path, device=device, what=what)
    if not isinstance(state, dict):
        raise ConfigError(
            f"cannot load {what} {path}: holds a {type(state).__name__}, not a state dict"
        )
    try:
        module.load_state_dict(state)
    except (RuntimeError, ValueError, TypeError, KeyError) as exc:
        raise ConfigError(f"cannot load {what} {path}: {_first_line(exc)}") from None
