"""Faults an emulated link injects on purpose, reproducibly (seeded).

Byte faults (corruption, loss) apply to what the device sends; timed faults (stalls, unplugs)
are windows in seconds after the emulator started.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from handctl.config.fields import doc_field
from handctl.errors import ConfigError


def _windows(value: object, key: str) -> tuple[tuple[float, float], ...]:
    try:
        pairs = tuple((float(a), float(b)) for a, b in value)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected a list of [start_s, duration_s] pairs") from None
    for start, duration in pairs:
        if start < 0 or duration <= 0:
            raise ConfigError(
                f"{key}: start must be >= 0 and duration > 0, got {start}, {duration}"
            )
    return pairs


@dataclasses.dataclass
class FaultConfig:
    """Faults of one emulated link."""

    corrupt_rate: float = doc_field(0.0, "fraction of sent bytes with one random bit flipped")
    drop_rate: float = doc_field(0.0, "fraction of sent bytes lost on the wire")
    stalls: list[list[float]] = doc_field(
        [], "windows [start_s, duration_s] in which the device answers nothing"
    )
    unplugs: list[list[float]] = doc_field(
        [], "windows [start_s, duration_s] in which the port is gone (cable pulled)"
    )
    seed: int = doc_field(0, "seed of the byte faults")

    def __post_init__(self) -> None:
        for key in ("corrupt_rate", "drop_rate"):
            rate = getattr(self, key)
            if not 0.0 <= rate < 1.0:
                raise ConfigError(f"{key} must be in [0, 1), got {rate}")
        _windows(self.stalls, "stalls")
        _windows(self.unplugs, "unplugs")

    def stall_windows(self) -> tuple[tuple[float, float], ...]:
        """Stalls as (start_s, duration_s) pairs."""
        return _windows(self.stalls, "stalls")

    def unplug_windows(self) -> tuple[tuple[float, float], ...]:
        """Unplugs as (start_s, duration_s) pairs."""
        return _windows(self.unplugs, "unplugs")


def in_window(windows: tuple[tuple[float, float], ...], t_s: float) -> bool:
    """Whether ``t_s`` falls inside one of the (start_s, duration_s) windows."""
    return any(start <= t_s < start + duration for start, duration in windows)


class ByteFaults:
    """Applies a :class:`FaultConfig`'s corruption and loss to outgoing bytes.

    Counts what it did in :attr:`corrupted` and :attr:`dropped`, so tests can check that the
    faults really happened.
    """

    def __init__(self, config: FaultConfig) -> None:
        self.config = config
        self._rng = np.random.default_rng(config.seed)
        self.corrupted = 0
        self.dropped = 0

    def apply(self, data: bytes) -> bytes:
        """``data`` as it arrives at the other end of the faulty wire."""
        cfg = self.config
        if not data or (cfg.corrupt_rate <= 0.0 and cfg.drop_rate <= 0.0):
            return data
        buf = np.frombuffer(data, dtype=np.uint8).copy()
        if cfg.corrupt_rate > 0.0:
            hit = self._rng.random(buf.size) < cfg.corrupt_rate
            bits = self._rng.integers(0, 8, size=buf.size).astype(np.uint8)
            buf[hit] ^= (np.uint8(1) << bits[hit]).astype(np.uint8)
            self.corrupted += int(hit.sum())
        if cfg.drop_rate > 0.0:
            keep = self._rng.random(buf.size) >= cfg.drop_rate
            self.dropped += int((~keep).sum())
            buf = buf[keep]
        return buf.tobytes()
