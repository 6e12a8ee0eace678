"""Latency figures of live tracking: median and tail of a set of delays."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from handctl.errors import ShapeError

__all__ = ["LatencyStats"]


@dataclass(frozen=True)
class LatencyStats:
    """Summary of delays, s (NaN for an empty set).

    Attributes
    ----------
    n : int
        Number of delays.
    median_s, p99_s, mean_s, max_s : float
        Their median, 99th percentile, mean and maximum, s.
    """

    n: int
    median_s: float
    p99_s: float
    mean_s: float
    max_s: float

    @classmethod
    def of(cls, delays_s: Any) -> LatencyStats:
        """The summary of ``delays_s`` (N,) s.

        Raises
        ------
        ShapeError
            Not a 1-D array of finite values.
        """
        d = np.asarray(delays_s, dtype=np.float64)
        if d.ndim != 1:
            raise ShapeError(f"delays must be 1-D, got shape {d.shape}")
        if not np.isfinite(d).all():
            raise ShapeError("delays must be finite")
        if d.size == 0:
            nan = float("nan")
            return cls(0, nan, nan, nan, nan)
        return cls(
            n=int(d.size),
            median_s=float(np.median(d)),
            p99_s=float(np.percentile(d, 99)),
            mean_s=float(d.mean()),
            max_s=float(d.max()),
        )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form in ms (``None`` for an empty set)."""

        def ms(v: float) -> float | None:
            return None if v != v else round(v * 1e3, 3)

        return {
            "n": self.n,
            "median_ms": ms(self.median_s),
            "p99_ms": ms(self.p99_s),
            "mean_ms": ms(self.mean_s),
            "max_ms": ms(self.max_s),
        }
