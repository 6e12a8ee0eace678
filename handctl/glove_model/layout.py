"""The glove's channel layout: which channel sits in which cell of its flat 2-D pattern.

The glove network sees the 44 channels as an image (paper Fig. 4: "mapped sensor readings"),
so neighbouring cells of the pattern are neighbouring pixels. A glove states its layout in the
session's ``glove`` metadata record (``channel_names``, ``grid_shape``, ``grid_index``): the
simulated glove writes it there, a real glove's driver does the same, and library code reads it
from there rather than from the simulator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from handctl.errors import SessionFormatError, ShapeError

__all__ = ["GloveLayout", "layout_of_session"]


MAX_GRID_SIDE = 64
"""Largest side of the sensor grid a layout may declare (a glove has a few dozen channels)."""


@dataclass(frozen=True, eq=False)
class GloveLayout:
    """Channel names and their cells on the glove's 2-D pattern.

    Attributes
    ----------
    channel_names : tuple of str
        One name per channel, in the order of every (..., C) reading array.
    grid_shape : tuple of (int, int)
        (rows, cols) of the pattern.
    grid_index : (C, 2) intp
        (row, col) of every channel; no two channels share a cell.
    """

    channel_names: tuple[str, ...]
    grid_shape: tuple[int, int]
    grid_index: np.ndarray

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.channel_names)
        if not names or len(set(names)) != len(names):
            raise ValueError("glove layout: channel names must be unique and not empty")
        shape = tuple(int(v) for v in self.grid_shape)
        if len(shape) != 2 or min(shape) <= 0 or max(shape) > MAX_GRID_SIDE:
            raise ValueError(
                f"glove layout: grid_shape must be two ints in [1, {MAX_GRID_SIDE}], got {shape}"
            )
        idx = np.asarray(self.grid_index)
        if idx.shape != (len(names), 2) or not np.issubdtype(idx.dtype, np.integer):
            raise ShapeError(
                f"glove layout: grid_index must be ({len(names)}, 2) integers, got "
                f"{idx.dtype} {idx.shape}"
            )
        idx = idx.astype(np.intp)
        if np.any(idx < 0) or np.any(idx[:, 0] >= shape[0]) or np.any(idx[:, 1] >= shape[1]):
            raise ValueError(f"glove layout: a grid_index lies outside the {shape} grid")
        if len({(int(r), int(c)) for r, c in idx}) != len(names):
            raise ValueError("glove layout: two channels share a grid cell")
        idx.setflags(write=False)
        object.__setattr__(self, "channel_names", names)
        object.__setattr__(self, "grid_shape", (shape[0], shape[1]))
        object.__setattr__(self, "grid_index", idx)

    @property
    def n_channels(self) -> int:
        """Number of channels C."""
        return len(self.channel_names)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GloveLayout):
            return NotImplemented
        return (
            self.channel_names == other.channel_names
            and self.grid_shape == other.grid_shape
            and np.array_equal(self.grid_index, other.grid_index)
        )

    def __hash__(self) -> int:
        return hash((self.channel_names, self.grid_shape, self.grid_index.tobytes()))

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> GloveLayout:
        """The layout of a ``glove`` metadata record (or of :meth:`as_record`'s output).

        Raises
        ------
        SessionFormatError
            A key is missing or a value has the wrong form.
        """
        missing = [k for k in ("channel_names", "grid_shape", "grid_index") if k not in record]
        if missing:
            raise SessionFormatError(f"glove layout record lacks {', '.join(missing)}")
        try:
            return cls(
                tuple(record["channel_names"]),
                tuple(record["grid_shape"]),  # type: ignore[arg-type]
                np.asarray(record["grid_index"], dtype=np.int64).reshape(-1, 2),
            )
        except (TypeError, ValueError, OverflowError) as exc:  # ShapeError is a ValueError
            raise SessionFormatError(f"glove layout record is invalid: {exc}") from None

    def as_record(self) -> dict[str, Any]:
        """JSON-able form (the ``glove`` metadata record's keys)."""
        return {
            "channel_names": list(self.channel_names),
            "grid_shape": list(self.grid_shape),
            "grid_index": self.grid_index.tolist(),
        }

    def check_readings(self, readings: Any) -> np.ndarray:
        """Readings as a float32 array of shape (N, C).

        Parameters
        ----------
        readings : (N, C) or (C,)
            Raw channel values, device units (pF for the rig's glove).

        Raises
        ------
        ShapeError
            Not numeric, or not C channels.
        """
        try:
            r = np.asarray(readings, dtype=np.float32)
        except (TypeError, ValueError):
            raise ShapeError("glove readings must be numeric") from None
        if r.ndim == 1:
            r = r[None]
        if r.ndim != 2 or r.shape[1] != self.n_channels:
            raise ShapeError(
                f"glove readings must have shape (N, {self.n_channels}), got {np.shape(readings)}"
            )
        return r

    def to_grid(self, readings: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Scatter channel values onto the pattern grid: the glove network's 2-D input.

        Parameters
        ----------
        readings : (..., C)
            Values in :attr:`channel_names` order.
        fill : float
            Value of the cells without a channel.

        Returns
        -------
        (..., rows, cols)
            Same dtype as ``readings``.
        """
        r = np.asarray(readings)
        if r.ndim < 1 or r.shape[-1] != self.n_channels:
            raise ShapeError(f"readings must have shape (..., {self.n_channels}), got {r.shape}")
        grid = np.full((*r.shape[:-1], *self.grid_shape), fill, dtype=r.dtype)
        grid[..., self.grid_index[:, 0], self.grid_index[:, 1]] = r
        return grid

    def flat_cells(self) -> np.ndarray:
        """(C,) intp: each channel's cell in the row-major flattened grid."""
        return self.grid_index[:, 0] * self.grid_shape[1] + self.grid_index[:, 1]

    def reorder_from(self, names: Sequence[str]) -> np.ndarray:
        """Indices that take an array with channels ``names`` into this layout's order.

        Raises
        ------
        SessionFormatError
            ``names`` (a recording's glove channels) lacks one of this layout's channels.
        """
        pos = {n: i for i, n in enumerate(names)}
        missing = [n for n in self.channel_names if n not in pos]
        if missing:
            raise SessionFormatError(f"glove channels missing: {', '.join(missing[:5])}")
        return np.array([pos[n] for n in self.channel_names], dtype=np.intp)


def layout_of_session(session: str | Path) -> GloveLayout:
    """The glove layout a session states in its ``glove`` metadata record.

    Raises
    ------
    SessionFormatError
        No ``glove`` record, or an invalid one.
    """
    from handctl.session.reader import SessionReader

    path = Path(session)
    with SessionReader(path) as reader:
        record = reader.json_metadata("glove")
    try:
        return GloveLayout.from_record(record)
    except SessionFormatError as exc:
        raise SessionFormatError(f"{path.name}: {exc}") from None
