"""The local fusion's memory across frames: a smoothed merge correction and a slow angle bias.

The per-frame merge (:mod:`handctl.fusion.learned_merge`) sees one depth frame at a time, so
two things it cannot use:

* **Depth noise is fast, the glove's error is slow.** The merge's correction of the glove
  (merged less glove angles) carries the depth frame's noise. Over consecutive merged frames it
  is smoothed by a first-order filter with time constant ``smoothing_tau_s`` (about one camera
  frame: a longer one lags the pose); it starts afresh after ``restart_gap_s`` without a merged
  frame.
* **The glove's error has a per-user, per-take part that outlives the camera's view.** Each
  angle keeps two running means over the merged frames, weighted by the angle's confidence
  (time constant ``bias_tau_s``): where the depth angle lies against the merged one,
  ``wrap(theta_d - theta_m)``, and against the glove's, ``wrap(theta_d - theta_g)``.
  ``bias_gain`` times the first is added to a merged pose, times the second to a glove-only
  pose (in view without a usable depth pose, or out of view). The merge is fitted to shrink
  toward the glove (one frame's depth angle is noisy); what remains of the depth's pull over
  many frames is mostly the glove's bias for this user, and a gain below 1 leaves room for the
  depth's own.

Both are causal (an output depends on the frames before it and the current one) and work from
sensor data alone. The parameters are chosen on training subjects with the learned merge they
go with and stored in its file (:attr:`~handctl.fusion.learned_merge.LearnedMerge.temporal`;
``handctl fit merge``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from handctl.body.hand import N_ANGLES
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.checks import FloatArray
from handctl.geometry.rotations import wrap_angle

__all__ = ["TemporalMerge", "TemporalMergeParams", "temporal_merge_batch"]

_S_PER_NS = 1e-9
_BIAS_PRIOR_WEIGHT = 10.0
"""The running biases start from zero with the weight of ten fully confident frames, so that
the first frames' depth noise is not carried whole into every pose (and a long take's mean is
shrunk by a few per cent)."""


@dataclass(frozen=True)
class TemporalMergeParams:
    """Settings of :class:`TemporalMerge` (module docstring).

    Attributes
    ----------
    smoothing_tau_s : float
        Time constant of the correction's smoothing over merged frames, s; 0 turns it off.
    restart_gap_s : float
        A merged frame more than this after the previous one starts the smoothing afresh, s.
    bias_tau_s : float
        Time constant of the running angle bias, s.
    bias_gain : float
        Share of the running bias added to the output angles, in [0, 1]; 0 turns it off.
    """

    smoothing_tau_s: float = 0.03
    restart_gap_s: float = 0.1
    bias_tau_s: float = 10.0
    bias_gain: float = 0.5

    def __post_init__(self) -> None:
        for name, low, high, closed in (
            ("smoothing_tau_s", 0.0, 10.0, True),
            ("restart_gap_s", 0.0, 10.0, False),
            ("bias_tau_s", 0.0, 3600.0, False),
            ("bias_gain", 0.0, 1.0, True),
        ):
            value = getattr(self, name)
            ok = isinstance(value, int | float) and not isinstance(value, bool)
            ok = ok and math.isfinite(value) and value <= high
            ok = ok and (value >= low if closed else value > low)
            if not ok:
                bound = "[" if closed else "("
                raise ConfigError(
                    f"TemporalMergeParams.{name} must lie in {bound}{low:g}, {high:g}], "
                    f"got {value!r}"
                )

    def to_dict(self) -> dict[str, float]:
        """The settings by name (the learned-merge file's ``temporal`` table)."""
        return {k: float(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, table: Mapping[str, Any], where: str = "temporal") -> TemporalMergeParams:
        """Settings from a table; an unknown key or a bad value is a :class:`ConfigError`."""
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where} must be a table, got {type(table).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ConfigError(
                f"{where} has unknown key(s) {', '.join(unknown)}; "
                f"known: {', '.join(sorted(known))}"
            )
        try:
            return cls(**dict(table))
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


class TemporalMerge:
    """One take's memory of the local fusion (module docstring); fed frames in time order.

    A new take takes a new instance.

    Parameters
    ----------
    params : TemporalMergeParams, optional
    """

    def __init__(self, params: TemporalMergeParams | None = None) -> None:
        self._params = TemporalMergeParams() if params is None else params
        if not isinstance(self._params, TemporalMergeParams):
            raise TypeError(
                f"params must be TemporalMergeParams, got {type(self._params).__name__}"
            )
        self._t_ns: int | None = None
        self._t_merged_ns: int | None = None
        self._correction: FloatArray | None = None
        # Confidence-weighted sums of depth against the merged and the glove angles, and of
        # the weights.
        self._bias_merged = np.zeros(N_ANGLES)
        self._bias_glove = np.zeros(N_ANGLES)
        self._bias_weight = np.zeros(N_ANGLES)

    @property
    def offset(self) -> FloatArray:
        """(21,) rad: what is added to a glove-only pose now (``bias_gain`` x its running bias)."""
        return self._params.bias_gain * self._bias_mean(self._bias_glove)

    def _bias_mean(self, total: FloatArray) -> FloatArray:
        return total / (self._bias_weight + _BIAS_PRIOR_WEIGHT)

    def step(
        self,
        t_ns: int,
        glove: ArrayLike,
        merged: ArrayLike,
        depth: ArrayLike | None = None,
        depth_alpha: ArrayLike | None = None,
    ) -> FloatArray:
        """The output angles of one camera frame.

        Parameters
        ----------
        t_ns : int
            The frame's capture time, ns; not earlier than the previous frame's.
        glove : array_like, shape (21,), rad
            The (recalibrated) glove angles the merge started from.
        merged : array_like, shape (21,), rad
            The per-frame merge's angles (the glove's in a glove-only frame).
        depth : array_like, shape (21,), rad, optional
            The depth angles as the merge measured them; None for a glove-only frame.
        depth_alpha : array_like, shape (21,), optional
            Each depth angle's confidence in [0, 1]; required with ``depth``.

        Returns
        -------
        ndarray, shape (21,), rad
            Smoothed merged angles plus their bias (merged frame), or the glove's plus
            :attr:`offset` (glove-only frame).

        Raises
        ------
        ShapeError
            On wrong shapes or non-finite angles where they are used.
        ValueError
            Time going backwards, or depth without its α.
        """
        prm = self._params
        g = _row(glove, "glove")
        m = _row(merged, "merged")
        if self._t_ns is not None and t_ns < self._t_ns:
            raise ValueError(f"frames must come in time order: {t_ns} ns after {self._t_ns} ns")
        self._t_ns = t_ns
        if depth is None:
            return g + self.offset
        d = np.asarray(depth, dtype=np.float64)
        if depth_alpha is None:
            raise ValueError("depth_alpha is required with depth")
        a = np.asarray(depth_alpha, dtype=np.float64)
        if d.shape != (N_ANGLES,) or a.shape != (N_ANGLES,):
            raise ShapeError("depth and depth_alpha must both have shape (21,)")
        if np.any((a < 0.0) | (a > 1.0)) or not np.isfinite(d[a > 0]).all():
            raise ShapeError("depth_alpha must lie in [0, 1] and depth be finite where it is > 0")

        c = wrap_angle(m - g)
        gap = None if self._t_merged_ns is None else (t_ns - self._t_merged_ns) * _S_PER_NS
        self._t_merged_ns = t_ns
        if self._correction is None or gap is None or gap > prm.restart_gap_s:
            self._correction = c
        else:
            k = 1.0 - math.exp(-gap / prm.smoothing_tau_s) if prm.smoothing_tau_s > 0 else 1.0
            self._correction = self._correction + k * (c - self._correction)
        out = g + self._correction

        # Exponentially time-weighted means over the merged frames: the weights decay with the
        # time between merged frames, occlusions included, so after a long one the new frames
        # count for more (against the zero prior too).
        decay = 0.0 if gap is None else math.exp(-gap / prm.bias_tau_s)
        # An angle without confidence adds nothing (a = 0); its depth may be NaN.
        d0 = np.where(a > 0, d, 0.0)
        self._bias_merged = decay * self._bias_merged + a * wrap_angle(d0 - out)
        self._bias_glove = decay * self._bias_glove + a * wrap_angle(d0 - g)
        self._bias_weight = decay * self._bias_weight + a
        return out + prm.bias_gain * self._bias_mean(self._bias_merged)


def _row(x: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (N_ANGLES,) or not np.isfinite(arr).all():
        raise ShapeError(f"{name} must be finite with shape ({N_ANGLES},), got {arr.shape}")
    return arr


def temporal_merge_batch(
    t_ns: ArrayLike,
    glove: ArrayLike,
    merged: ArrayLike,
    depth: ArrayLike,
    depth_alpha: ArrayLike,
    is_merged: ArrayLike,
    params: TemporalMergeParams | None = None,
) -> FloatArray:
    """:meth:`TemporalMerge.step` over the N frames of one take, in time order.

    Parameters
    ----------
    t_ns : array_like, shape (N,), ns
        Capture times, non-decreasing.
    glove, merged : array_like, shape (N, 21), rad
    depth : array_like, shape (N, 21), rad
        Used on the rows where ``is_merged`` (NaN elsewhere is fine).
    depth_alpha : array_like, shape (N, 21)
    is_merged : array_like, shape (N,), bool
        Whether the frame was merged (else it is glove-only).
    params : TemporalMergeParams, optional

    Returns
    -------
    ndarray, shape (N, 21), rad
    """
    t = np.asarray(t_ns, dtype=np.int64)
    g = np.asarray(glove, dtype=np.float64)
    m = np.asarray(merged, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    a = np.asarray(depth_alpha, dtype=np.float64)
    mm = np.asarray(is_merged, dtype=bool)
    n = t.shape[0] if t.ndim == 1 else -1
    if t.shape != (n,) or mm.shape != (n,) or any(x.shape != (n, N_ANGLES) for x in (g, m, d, a)):
        raise ShapeError(
            f"t_ns and is_merged must have shape (N,), the angle arrays (N, {N_ANGLES}); got "
            f"{t.shape}, {mm.shape}, {g.shape}, {m.shape}, {d.shape}, {a.shape}"
        )
    filt = TemporalMerge(params)
    out = np.empty_like(g)
    for i in range(n):
        if mm[i]:
            out[i] = filt.step(int(t[i]), g[i], m[i], d[i], a[i])
        else:
            out[i] = filt.step(int(t[i]), g[i], m[i])
    return out
