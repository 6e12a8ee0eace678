"""The one safe loader of model and data files: torch weights, JSON (sidecars, learned merges)
and ``.npz`` caches.

Torch files load with ``weights_only`` always; JSON is read with a size and a nesting-depth
limit (a deeply nested file would otherwise end in a RecursionError); ``.npz`` files with
``allow_pickle=False`` (an object array is a pickle that could run code). Every way a file can
be wrong (missing, not UTF-8, truncated, a pickle, another network's weights) ends in one
:class:`~handctl.errors.ConfigError` line instead of a multi-line traceback.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from handctl.errors import ConfigError

#: Largest JSON file read, bytes (sidecars and learned merges are a few hundred KB at most).
MAX_JSON_BYTES = 64 << 20
#: Deepest nesting of arrays and objects accepted in a JSON file.
MAX_JSON_DEPTH = 64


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
        with warnings.catch_warnings():
            # torch warns about a pickle protocol it did not write before refusing the file;
            # the refusal below says all there is to say.
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(p, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        # weights_only refuses anything but tensors and plain containers: either a pickle of
        # other objects (which could run code on load) or a file that is not a checkpoint.
        raise ConfigError(
            f"cannot load {what} {p}: not a plain state dict ({_first_line(exc)[:120]})"
        ) from None
    except (
        RuntimeError,
        OSError,
        ValueError,
        EOFError,
        zipfile.BadZipFile,
        KeyError,
        IndexError,  # the unpickler's stack on random bytes: about 5 % of random 4 KiB files
    ) as exc:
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


def _json_depth_ok(text: str, limit: int) -> bool:
    """Whether no array or object in ``text`` nests deeper than ``limit`` (strings skipped)."""
    depth, in_string, escaped = 0, False, False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > limit:
                return False
        elif ch in "]}":
            depth -= 1
    return True


def parse_json(text: str | bytes, *, what: str, max_depth: int = MAX_JSON_DEPTH) -> Any:
    """``json.loads`` with a nesting limit and a one-line error.

    Raises
    ------
    ConfigError
        Not UTF-8, not JSON, or nested deeper than ``max_depth``.
    """
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"cannot read {what}: not UTF-8 text (byte {exc.start})") from None
    if not _json_depth_ok(text, max_depth):
        raise ConfigError(f"cannot read {what}: nested deeper than {max_depth} levels")
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ConfigError(f"cannot read {what}: not JSON ({_first_line(exc)})") from None


def load_json_file(
    path: str | Path, *, what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES
) -> Any:
    """A JSON file read with a size limit (:func:`parse_json` for the rest).

    Raises
    ------
    ConfigError
        Missing, unreadable, larger than ``max_bytes``, not UTF-8, not JSON or too deep.
    """
    p = Path(path)
    try:
        with p.open("rb") as fh:
            data = fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise ConfigError(f"no {what} at {p}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {what} {p}: {exc.strerror or exc}") from None
    if len(data) > max_bytes:
        raise ConfigError(f"cannot read {what} {p}: larger than {max_bytes >> 20} MiB")
    return parse_json(data, what=f"{what} {p}")


def load_npz(path: str | Path, *, what: str = "data file") -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, read without pickles.

    Returns
    -------
    dict of str to np.ndarray
        The arrays by name, shapes and dtypes as saved.

    Raises
    ------
    ConfigError
        Missing, not an ``.npz``, damaged, or holding object arrays (pickles).
    """
    import zipfile

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"no {what} at {p}")
    try:
        with np.load(p, allow_pickle=False) as data:
            return {name: data[name] for name in data.files}
    except ValueError as exc:
        if "allow_pickle" in str(exc):
            raise ConfigError(
                f"refusing {what} {p}: it holds object arrays (pickles), which handctl never "
                "loads; delete it to rebuild it"
            ) from None
        raise ConfigError(f"cannot load {what} {p}: {_first_line(exc)}") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ConfigError(f"cannot load {what} {p}: {_first_line(exc)}") from None
