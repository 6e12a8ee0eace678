"""Online estimate of a device clock against the host's: offset, drift and latency jitter.

Every reading pairs a device stamp ``d`` (the sample's ``stamp_ns``) with the host log time ``h``
at which its bytes arrived. ``h - d`` is the clock offset plus the link latency, and the latency
is never negative: its lower envelope follows the true clock relation, its spread above the
envelope is the latency jitter. So the estimator keeps, per window of device time, the smallest
``h - d`` (a min-filter that rejects the jitter and the late outliers of a busy host) and fits a
line through these minima, with a robust second pass that drops minima far above the line
(windows in which every reading was late). The slope is the drift, the intercept the offset.

The offset includes the link's smallest latency: no host-side measurement can tell a constant
latency from a constant clock offset.

A device that restarts (power cycle, replug) starts its clock again; a step back in device time
or a jump of ``h - d`` by more than ``jump_s`` starts a new segment with its own estimate.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import Any

import numpy as np

_NS = 1_000_000_000


@dataclasses.dataclass(frozen=True)
class ClockEstimate:
    """The relation between one device clock and the host's over one segment.

    ``host_ns ≈ device_ns + offset_ns + slope * (device_ns - ref_device_ns)`` where
    ``slope = -drift_ppm * 1e-6 / (1 + drift_ppm * 1e-6)``.

    Attributes
    ----------
    offset_ns
        Host time minus device time at ``ref_device_ns`` (includes the smallest link latency), ns.
    ref_device_ns
        Device time of the segment's first reading, ns.
    drift_ppm
        How much faster the device clock runs than the host's, in parts per million (positive:
        the device gains); None until the segment spans at least three windows.
    jitter_ns
        Standard deviation of the latency within a window, ns (spread of the delay).
    excess_latency_ns
        Mean latency above the lower envelope, ns (how late a typical reading is).
    samples
        Readings in the segment.
    windows
        Windows in the segment (points of the envelope fit).
    span_s
        Device time the segment covers, s.
    first_host_ns
        Host log time of the segment's first reading, ns.
    """

    offset_ns: int
    ref_device_ns: int
    drift_ppm: float | None
    jitter_ns: float
    excess_latency_ns: float
    samples: int
    windows: int
    span_s: float
    first_host_ns: int

    @property
    def slope(self) -> float:
        """d(host - device) / d(device): the drift as a slope of the offset."""
        if self.drift_ppm is None:
            return 0.0
        r = self.drift_ppm * 1e-6
        return -r / (1.0 + r)

    def to_host_ns(self, device_ns: int | np.ndarray) -> int | np.ndarray:
        """Host time (ns) of device time ``device_ns`` (ns, scalar or array of int64)."""
        d = np.asarray(device_ns, dtype=np.int64)
        host = d + self.offset_ns + np.round(self.slope * (d - self.ref_device_ns)).astype(np.int64)
        return int(host) if host.ndim == 0 else host

    def to_dict(self, origin_ns: int = 0) -> dict[str, Any]:
        """JSON-able form, as written into the ``recording`` metadata.

        Host times are counted from ``origin_ns`` (the take's ``started_at_ns``), so that the
        record of a take does not depend on the date it was made: there ``offset_ns`` is the
        log time since the start minus the device time, and ``first_log_s`` the segment's first
        log time since the start.
        """
        return {
            "offset_ns": int(self.offset_ns - origin_ns),
            "ref_device_ns": int(self.ref_device_ns),
            "drift_ppm": None if self.drift_ppm is None else round(self.drift_ppm, 3),
            "jitter_ns": round(self.jitter_ns, 1),
            "excess_latency_ns": round(self.excess_latency_ns, 1),
            "samples": self.samples,
            "windows": self.windows,
            "span_s": round(self.span_s, 3),
            "first_log_s": round((self.first_host_ns - origin_ns) * 1e-9, 6),
        }


@dataclasses.dataclass
class _Window:
    """Statistics of ``y = h - d - base`` (ns, float) over one window of device time."""

    start_d: int
    x_min: float = 0.0  # device time of the minimum, ns relative to the segment's first reading
    y_min: float = float("inf")
    count: int = 0
    mean: float = 0.0
    m2: float = 0.0  # sum of squared deviations (Welford)

    def add(self, x: float, y: float) -> None:
        self.count += 1
        delta = y - self.mean
        self.mean += delta / self.count
        self.m2 += delta * (y - self.mean)
        if y < self.y_min:
            self.x_min, self.y_min = x, y

    def merge(self, other: _Window) -> None:
        n = self.count + other.count
        delta = other.mean - self.mean
        self.m2 += other.m2 + delta * delta * self.count * other.count / n
        self.mean += delta * other.count / n
        self.count = n
        if other.y_min < self.y_min:
            self.x_min, self.y_min = other.x_min, other.y_min


class _Segment:
    """Readings of one uninterrupted run of the device clock."""

    def __init__(self, d: int, h: int, window_ns: int) -> None:
        self.d0 = d
        self.h0 = h
        self.base = h - d  # y values are relative to it, so floats keep ns precision
        self.last_d = d
        self.window_ns = window_ns
        self.closed: list[_Window] = []
        self.current = _Window(start_d=d)
        self.samples = 0

    def add(self, d: int, h: int, max_windows: int) -> None:
        if d - self.current.start_d >= self.window_ns:
            if self.current.count:
                self.closed.append(self.current)
            # Windows start on the grid, so a device that pauses leaves no overlong window.
            start = self.d0 + (d - self.d0) // self.window_ns * self.window_ns
            self.current = _Window(start_d=start)
            if len(self.closed) > max_windows:
                self._coarsen()
        self.current.add(float(d - self.d0), float(h - d - self.base))
        self.last_d = d
        self.samples += 1

    def _coarsen(self) -> None:
        # Bounded memory over long takes: pairs of windows merge, the window length doubles.
        merged: list[_Window] = []
        for i in range(0, len(self.closed) - 1, 2):
            a, b = self.closed[i], self.closed[i + 1]
            a.merge(b)
            merged.append(a)
        if len(self.closed) % 2:
            merged.append(self.closed[-1])
        self.closed = merged
        self.window_ns *= 2

    def predicted_y(self) -> float:
        """The envelope's latest value (y units), for jump detection."""
        ref = self.current if self.current.count else self.closed[-1]
        return ref.y_min

    def estimate(self) -> ClockEstimate:
        windows = [*self.closed, *([self.current] if self.current.count else [])]
        x = np.array([w.x_min for w in windows])
        y = np.array([w.y_min for w in windows])
        slope = 0.0
        drift: float | None = None
        if len(windows) >= 3:
            slope, intercept = _robust_lower_fit(x, y)
            drift = -slope / (1.0 + slope) * 1e6
        else:
            intercept = float(y.min())
        counts = np.array([w.count for w in windows], dtype=float)
        variances = np.array([w.m2 / w.count for w in windows])
        jitter = float(np.sqrt(np.sum(counts * variances) / counts.sum()))
        means = np.array([w.mean for w in windows])
        envelope = intercept + slope * x
        excess = float(np.sum(counts * (means - envelope)) / counts.sum())
        return ClockEstimate(
            offset_ns=int(self.base + round(intercept)),
            ref_device_ns=self.d0,
            drift_ppm=drift,
            jitter_ns=jitter,
            excess_latency_ns=max(excess, 0.0),
            samples=self.samples,
            windows=len(windows),
            span_s=(self.last_d - self.d0) / _NS,
            first_host_ns=self.h0,
        )


def _robust_lower_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Line through the window minima, refitted without minima far above it (late windows)."""
    keep = np.ones(x.size, dtype=bool)
    slope, intercept = 0.0, float(np.median(y))
    for _ in range(3):
        if keep.sum() < 2 or np.ptp(x[keep]) <= 0:
            break
        slope, intercept = np.polyfit(x[keep], y[keep], 1)
        resid = y - (intercept + slope * x)
        mad = float(np.median(np.abs(resid[keep] - np.median(resid[keep]))))
        # The floor keeps a near-perfect fit from rejecting windows over sub-µs noise.
        limit = 3.0 * max(1.4826 * mad, 1_000.0)
        new_keep = resid <= limit
        if np.array_equal(new_keep, keep) or new_keep.sum() < 2:
            break
        keep = new_keep
    return float(slope), float(intercept)


class ClockSync:
    """Online estimator of one device clock against the host clock (thread-safe).

    Parameters
    ----------
    window_s
        Length of a min-filter window in device time, s: long enough to hold a few readings with
        little latency, short enough for drift to be resolved over a take.
    jump_s
        A change of ``host - device`` by more than this (s), or a step back in device time,
        means the device clock restarted: a new segment begins. Large, so that a host that
        stalls for a moment (a late reading) does not split the estimate.
    max_windows
        Bound on the windows kept per segment (beyond it windows merge pairwise).
    """

    def __init__(self, window_s: float = 1.0, jump_s: float = 5.0, max_windows: int = 4096) -> None:
        if window_s <= 0 or jump_s <= 0 or max_windows < 4:
            raise ValueError("window_s and jump_s must be > 0 and max_windows >= 4")
        self.window_ns = int(window_s * _NS)
        self.jump_ns = int(jump_s * _NS)
        self.max_windows = max_windows
        self._segments: list[_Segment] = []
        self._new_segment = True
        self._lock = threading.Lock()

    def add(self, device_ns: int, host_ns: int) -> None:
        """Add one reading: its device stamp and its host log time, both int ns."""
        d, h = int(device_ns), int(host_ns)
        with self._lock:
            seg = self._segments[-1] if self._segments else None
            if seg is not None and not self._new_segment:
                y = h - d - seg.base
                if d < seg.last_d or abs(y - seg.predicted_y()) > self.jump_ns:
                    seg = None
            if seg is None or self._new_segment:
                seg = _Segment(d, h, self.window_ns)
                self._segments.append(seg)
                self._new_segment = False
            seg.add(d, h, self.max_windows)

    def add_many(self, device_ns: np.ndarray, host_ns: np.ndarray) -> None:
        """Add readings in order; arrays of shape (N,) int64 ns."""
        for d, h in zip(np.asarray(device_ns).tolist(), np.asarray(host_ns).tolist(), strict=True):
            self.add(d, h)

    def new_segment(self) -> None:
        """Start a new segment with the next reading (e.g. after the device was reconnected)."""
        with self._lock:
            self._new_segment = True

    @property
    def samples(self) -> int:
        """Readings added so far, all segments."""
        with self._lock:
            return sum(s.samples for s in self._segments)

    def estimate(self) -> ClockEstimate | None:
        """The current segment's estimate; None before the first reading."""
        with self._lock:
            return self._segments[-1].estimate() if self._segments else None

    def segments(self) -> list[ClockEstimate]:
        """The estimate of every segment, oldest first."""
        with self._lock:
            return [s.estimate() for s in self._segments]

    def to_dict(self, origin_ns: int = 0) -> dict[str, Any] | None:
        """The latest segment's estimate plus the number of segments (None before any reading);
        earlier segments are listed under ``earlier`` when the clock restarted. Host times
        count from ``origin_ns`` (see :meth:`ClockEstimate.to_dict`)."""
        segs = self.segments()
        if not segs:
            return None
        out = segs[-1].to_dict(origin_ns)
        out["segments"] = len(segs)
        if len(segs) > 1:
            out["earlier"] = [s.to_dict(origin_ns) for s in segs[:-1]]
        return out
