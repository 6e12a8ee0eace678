"""Glove datasets: readings with their H_G angle labels and provenance, stored as HDF5.

A file holds the datasets

- ``readings`` (N, C) float32: raw glove channels, device units (pF for the rig's glove);
- ``angles`` (N, 21) float32: H_G angle labels, rad, in ``angle_names`` order;
- ``weights`` (N, 21) float32: 1 where a label is valid, 0 where not (a depth label of an
  ambiguous finger, say); training losses are masked by it;
- ``log_time_ns`` (N,) int64: host log time of each reading, ns;
- ``session_index`` (N,) int32: which entry of ``sessions`` a row came from;

and the attributes ``format``, ``channel_names``, ``angle_names``, ``grid_shape``,
``grid_index`` (the glove's layout, :class:`~handctl.glove_model.layout.GloveLayout`),
``label_source`` (``reference``: a reference capture, allowed only for the base model's data;
``depth``: the user's confident depth poses), ``sessions`` (JSON: one entry per session with
its ``name``, ``subject``, ``scenario``, ``seed`` where known), ``provenance`` (JSON: how the
file was made), ``handctl_version`` and ``created`` (UTC, ISO 8601).
"""

from __future__ import annotations

import datetime as dt
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from handctl import __version__
from handctl.body import ANGLE_NAMES, N_ANGLES
from handctl.errors import ConfigError, SessionFormatError, ShapeError
from handctl.glove_model.layout import GloveLayout

__all__ = [
    "FORMAT",
    "LABEL_SOURCES",
    "GloveData",
    "concatenate",
    "read_glove_data",
    "write_glove_data",
]

FORMAT = "handctl glove_data v1"
LABEL_SOURCES = ("reference", "depth")


@dataclass(frozen=True, eq=False)
class GloveData:
    """Glove readings with angle labels (see the module docstring for the fields' meaning).

    Attributes
    ----------
    readings : (N, C) float32
    angles : (N, 21) float32, rad
    weights : (N, 21) float32
    log_time_ns : (N,) int64, ns
    session_index : (N,) int32
    layout : GloveLayout
    label_source : str
        ``reference`` or ``depth``.
    sessions : list of dict
        Per session: ``name``, ``subject``, ``scenario``, ``seed`` (where known).
    angle_names : tuple of str
    provenance : dict
        How the data was made (generator settings, estimator, ...), JSON-able.
    handctl_version : str
    created : str
        UTC time of creation, ISO 8601.
    """

    readings: np.ndarray
    angles: np.ndarray
    weights: np.ndarray
    log_time_ns: np.ndarray
    session_index: np.ndarray
    layout: GloveLayout
    label_source: str
    sessions: list[dict[str, Any]]
    angle_names: tuple[str, ...] = ANGLE_NAMES
    provenance: dict[str, Any] = field(default_factory=dict)
    handctl_version: str = __version__
    created: str = field(
        default_factory=lambda: dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    )

    def __post_init__(self) -> None:
        r = np.asarray(self.readings, dtype=np.float32)
        n = r.shape[0] if r.ndim == 2 else -1
        if r.ndim != 2 or r.shape[1] != self.layout.n_channels:
            raise ShapeError(
                f"readings must be (N, {self.layout.n_channels}), got {np.shape(self.readings)}"
            )
        a = np.asarray(self.angles, dtype=np.float32)
        w = np.asarray(self.weights, dtype=np.float32)
        t = np.asarray(self.log_time_ns)
        s = np.asarray(self.session_index)
        if tuple(self.angle_names) != ANGLE_NAMES:
            raise ValueError("angle_names must be handctl.body.ANGLE_NAMES in that order")
        for name, arr, shape in (
            ("angles", a, (n, N_ANGLES)),
            ("weights", w, (n, N_ANGLES)),
            ("log_time_ns", t, (n,)),
            ("session_index", s, (n,)),
        ):
            if arr.shape != shape:
                raise ShapeError(f"{name} must have shape {shape}, got {arr.shape}")
        if not (np.issubdtype(t.dtype, np.integer) and np.issubdtype(s.dtype, np.integer)):
            raise ValueError("log_time_ns and session_index must be integers")
        if n > 0 and (np.any(s < 0) or np.any(s >= len(self.sessions))):
            raise ShapeError(f"session_index must index the {len(self.sessions)} sessions")
        if np.any((w != 0) & ~np.isfinite(a)):
            raise ShapeError("a label with a non-zero weight is not finite")
        if self.label_source not in LABEL_SOURCES:
            raise ConfigError(
                f"label_source must be one of {', '.join(LABEL_SOURCES)}, got {self.label_source!r}"
            )
        object.__setattr__(self, "readings", r)
        object.__setattr__(self, "angles", np.where(w != 0, a, 0.0).astype(np.float32))
        object.__setattr__(self, "weights", w)
        object.__setattr__(self, "log_time_ns", t.astype(np.int64))
        object.__setattr__(self, "session_index", s.astype(np.int32))
        object.__setattr__(self, "angle_names", tuple(self.angle_names))

    def __len__(self) -> int:
        return int(self.readings.shape[0])

    def select(self, rows: np.ndarray) -> GloveData:
        """The rows given by a (N,) bool mask or an index array (provenance kept)."""
        return GloveData(
            self.readings[rows],
            self.angles[rows],
            self.weights[rows],
            self.log_time_ns[rows],
            self.session_index[rows],
            self.layout,
            self.label_source,
            list(self.sessions),
            self.angle_names,
            dict(self.provenance),
            self.handctl_version,
            self.created,
        )

    @property
    def subjects(self) -> list[str]:
        """The distinct subjects of the sessions, sorted."""
        return sorted({str(s.get("subject", "")) for s in self.sessions})


def concatenate(parts: Sequence[GloveData], provenance: dict[str, Any] | None = None) -> GloveData:
    """Join datasets of the same layout and label source; session indices are renumbered.

    Raises
    ------
    ValueError
        No parts, or parts of different layouts or label sources.
    """
    if not parts:
        raise ValueError("nothing to concatenate")
    first = parts[0]
    for p in parts[1:]:
        if p.layout != first.layout:
            raise ValueError("cannot join glove data of different channel layouts")
        if p.label_source != first.label_source:
            raise ValueError(
                f"cannot join {p.label_source} labels with {first.label_source} labels"
            )
    sessions: list[dict[str, Any]] = []
    offsets = []
    for p in parts:
        offsets.append(len(sessions))
        sessions.extend(p.sessions)
    return GloveData(
        np.concatenate([p.readings for p in parts]),
        np.concatenate([p.angles for p in parts]),
        np.concatenate([p.weights for p in parts]),
        np.concatenate([p.log_time_ns for p in parts]),
        np.concatenate([p.session_index + o for p, o in zip(parts, offsets, strict=True)]),
        first.layout,
        first.label_source,
        sessions,
        first.angle_names,
        dict(provenance if provenance is not None else first.provenance),
    )


def write_glove_data(path: str | Path, data: GloveData) -> Path:
    """Write a dataset to an HDF5 file (replacing it).

    Raises
    ------
    ConfigError
        The file cannot be written.
    """
    import h5py

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        with h5py.File(tmp, "w") as f:
            opts: dict[str, Any] = {"compression": "gzip", "compression_opts": 4}
            if len(data) > 0:
                opts["chunks"] = True
            f.create_dataset("readings", data=data.readings, **opts)
            f.create_dataset("angles", data=data.angles, **opts)
            f.create_dataset("weights", data=data.weights, **opts)
            f.create_dataset("log_time_ns", data=data.log_time_ns, **opts)
            f.create_dataset("session_index", data=data.session_index, **opts)
            strings = h5py.string_dtype()
            f.attrs["format"] = FORMAT
            f.attrs.create("channel_names", list(data.layout.channel_names), dtype=strings)
            f.attrs.create("angle_names", list(data.angle_names), dtype=strings)
            f.attrs["grid_shape"] = np.asarray(data.layout.grid_shape, dtype=np.int64)
            f.attrs["grid_index"] = data.layout.grid_index.astype(np.int64)
            f.attrs["label_source"] = data.label_source
            f.attrs["sessions"] = json.dumps(data.sessions)
            f.attrs["provenance"] = json.dumps(data.provenance)
            f.attrs["handctl_version"] = data.handctl_version
            f.attrs["created"] = data.created
        tmp.replace(path)
    except OSError as exc:
        raise ConfigError(f"cannot write glove data {path}: {exc}") from None
    return path


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def read_glove_data(path: str | Path) -> GloveData:
    """Read a dataset written by :func:`write_glove_data`.

    Raises
    ------
    SessionFormatError
        Missing file, not HDF5, or not a handctl glove dataset.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise SessionFormatError(f"glove data {path} does not exist")
    try:
        with h5py.File(path, "r") as f:
            if _text(f.attrs.get("format", "")) != FORMAT:
                raise SessionFormatError(f"{path.name} is not a handctl glove dataset ({FORMAT})")
            arrays = {
                k: np.asarray(f[k][()])
                for k in ("readings", "angles", "weights", "log_time_ns", "session_index")
            }
            a = f.attrs
            layout = GloveLayout(
                tuple(_text(n) for n in a["channel_names"]),
                tuple(int(v) for v in a["grid_shape"]),  # type: ignore[arg-type]
                np.asarray(a["grid_index"], dtype=np.int64),
            )
            return GloveData(
                **arrays,
                layout=layout,
                label_source=_text(a["label_source"]),
                sessions=json.loads(_text(a["sessions"])),
                angle_names=tuple(_text(n) for n in a["angle_names"]),
                provenance=json.loads(_text(a["provenance"])),
                handctl_version=_text(a["handctl_version"]),
                created=_text(a["created"]),
            )
    except (OSError, KeyError, json.JSONDecodeError) as exc:
        raise SessionFormatError(f"{path.name} is not a readable glove dataset: {exc}") from None
    except (ValueError, TypeError, ConfigError) as exc:  # ShapeError is a ValueError
        raise SessionFormatError(f"{path.name}: {exc}") from None
