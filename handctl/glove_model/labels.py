"""Personalisation labels from the depth camera (paper Sec. 4.2 (i), Fig. 6) and their pairing
with the glove's readings.

The user's confident depth poses become ``H_G`` angle labels by inverse kinematics
(:func:`handctl.body.hand.inverse_kinematics`); each angle gets a weight from the heatmap
confidence α of the joints that define it, zero where a finger is ambiguous. The labels are
then paired with the glove readings of the same instant.

Timing: a sample's log time is its host arrival time, i.e. capture time plus the device's
latency. The depth camera arrives about 25 ms after exposure and the glove about 4 ms after
its reading, so the glove reading taken at a depth frame's exposure has a log time about
21 ms before the frame's (:data:`DEFAULT_LAG_S`; :func:`estimate_glove_lag` measures it from
the data instead).

Only sensor topics (``/camera/*`` through the depth track, ``/glove/raw``) and the ``glove``
metadata record are read here (the no-leak rule).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from handctl.body.hand import (
    ANGLE_INDEX,
    ANGLES,
    FINGERS,
    JOINT_INDEX,
    N_ANGLES,
    HandShape,
    inverse_kinematics,
)
from handctl.errors import CalibrationError, SessionFormatError, ShapeError
from handctl.geometry.checks import FloatArray
from handctl.perception.track import DepthTrack
from handctl.session.reader import SessionReader
from handctl.session.samples import GloveSample
from handctl.session.topics import GLOVE_RAW

__all__ = [
    "ANGLE_JOINTS",
    "DEFAULT_LAG_S",
    "DEFAULT_MAX_DT_S",
    "DEFAULT_MIN_ALPHA",
    "LAG_ANGLES",
    "AngleLabels",
    "depth_angle_labels",
    "estimate_glove_lag",
    "pair_with_glove",
    "read_glove",
]

DEFAULT_MIN_ALPHA = 0.6
# Camera latency (25 ms, exposure to host) minus glove latency (4 ms, reading to host), the
# nominal figures of the rig (configs/rig/sim.toml); estimate_glove_lag measures it instead.
DEFAULT_LAG_S = 0.021
# A glove reading counts for a label only if the readings around the label's instant are at
# most this far from it: 1.5 periods at 60 Hz, so one dropped reading is bridged, two are not.
DEFAULT_MAX_DT_S = 0.025


def _angle_joint_table() -> tuple[tuple[int, ...], ...]:
    """Joints whose positions define each angle (its weight is their smallest α)."""
    rows: list[tuple[int, ...]] = []
    for spec in ANGLES:
        f = spec.finger
        chain = [JOINT_INDEX[f"{f}_{k}"] for k in ("base", "j1", "j2", "j3")]
        at = chain.index(JOINT_INDEX[spec.joint])
        if spec.kind == "flex":
            # Flexion at joint k: the segments k-1 -> k and k -> k+1 (the palm for the base).
            rows.append(tuple(chain[max(at - 1, 0) : at + 2]))
        elif spec.finger == "thumb" and spec.kind == "abd":
            rows.append(tuple(chain[:2]))
        else:
            # Long-finger abduction and thumb rotation: the plane fitted to the whole digit.
            rows.append(tuple(chain))
    return tuple(rows)


ANGLE_JOINTS: tuple[tuple[int, ...], ...] = _angle_joint_table()
"""Per angle of :data:`handctl.body.hand.ANGLE_NAMES`, the joint indices it is measured from."""

_ANGLE_FINGER = np.array([FINGERS.index(a.finger) for a in ANGLES], dtype=np.intp)


@dataclass(frozen=True, eq=False)
class AngleLabels:
    """``H_G`` angle labels over a take.

    Attributes
    ----------
    log_time_ns : ndarray, shape (N,), int64
        Host log time of each label's source frame, ns.
    angles : ndarray, shape (N, 21), rad
        Joint angles in :data:`handctl.body.hand.ANGLE_NAMES` order (finite everywhere; an
        angle with weight 0 carries no information).
    weight : ndarray, shape (N, 21)
        Confidence of each angle in [0, 1]; 0 = not a label (ambiguous finger, unconfident
        joint).
    source : str
        Where the labels come from: ``"depth"``.
    """

    log_time_ns: np.ndarray
    angles: FloatArray
    weight: FloatArray
    source: str

    def __post_init__(self) -> None:
        t = np.asarray(self.log_time_ns)
        if t.ndim != 1 or not (t.size == 0 or np.issubdtype(t.dtype, np.integer)):
            raise ShapeError(
                f"log_time_ns must be 1-D integer nanoseconds, got {t.dtype} shape {t.shape}"
            )
        object.__setattr__(self, "log_time_ns", t.astype(np.int64))
        for name in ("angles", "weight"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (t.size, N_ANGLES):
                raise ShapeError(
                    f"AngleLabels.{name} must have shape ({t.size}, {N_ANGLES}), got {value.shape}"
                )
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(np.shape(self.log_time_ns)[0])

    @property
    def valid(self) -> np.ndarray:
        """Which angles are labels, shape (N, 21) bool."""
        return np.asarray(self.weight) > 0.0

    def select(self, mask: ArrayLike) -> AngleLabels:
        """The labels where ``mask`` (N,) bool is True (or at the given indices)."""
        m = np.asarray(mask)
        return AngleLabels(self.log_time_ns[m], self.angles[m], self.weight[m], self.source)


def depth_angle_labels(
    track: DepthTrack,
    shape: HandShape,
    *,
    min_alpha: float = DEFAULT_MIN_ALPHA,
    clip: bool = True,
) -> AngleLabels:
    """Angle labels from the confident frames of a depth track (Fig. 6).

    Frames where the hand is not found or is ambiguous are dropped. In the others every angle
    is weighted by the smallest α of the joints that define it (:data:`ANGLE_JOINTS`); the
    weight is 0 where that α is below ``min_alpha`` or where the angle's finger is ambiguous.
    (The hand frame is not gated on the α of its seven alignment nodes: the SVD alignment
    tolerates one poor node, the ulnar wrist node is often unconfident, and gating on it
    dropped two thirds of the labels without making the rest more accurate.)

    Parameters
    ----------
    track : DepthTrack
        N frames of depth estimates.
    shape : HandShape
        The user's hand (e.g. :attr:`BoneCalibration.shape`): the template of the hand-frame
        alignment.
    min_alpha : float
        Confidence below which a joint does not label anything.
    clip : bool
        Clip the angles to :data:`handctl.body.hand.ANGLE_LIMITS` (a depth pose can bend a
        joint further than a hand does).

    Returns
    -------
    AngleLabels
        ``source="depth"``, one row per usable frame (possibly none).

    Raises
    ------
    ValueError
        ``min_alpha`` outside [0, 1].
    """
    if not 0.0 <= min_alpha <= 1.0:
        raise ValueError(f"min_alpha must be in [0, 1], got {min_alpha}")
    joints_all = np.asarray(track.joints_Sc, float)
    finite = np.isfinite(joints_all).all(axis=(1, 2))
    usable = np.asarray(track.found, bool) & ~np.asarray(track.hand_ambiguous, bool) & finite
    joints = joints_all[usable]
    alpha = np.asarray(track.alpha, float)[usable]
    fingers_ok = ~np.asarray(track.finger_ambiguous, bool)[usable]
    times = np.asarray(track.log_time_ns, np.int64)[usable]
    if joints.shape[0] == 0:
        empty = np.zeros((0, N_ANGLES))
        return AngleLabels(times, empty, empty.copy(), "depth")

    angles = inverse_kinematics(joints, shape, clip=clip)
    weight = np.stack([alpha[:, list(js)].min(axis=1) for js in ANGLE_JOINTS], axis=1)
    keep = (weight >= min_alpha) & fingers_ok[:, _ANGLE_FINGER]
    return AngleLabels(times, angles, np.where(keep, weight, 0.0), "depth")


def read_glove(session: str | Path) -> tuple[np.ndarray, FloatArray, tuple[str, ...]]:
    """The glove's readings of a session, from ``/glove/raw``.

    Parameters
    ----------
    session : str or Path
        The session file.

    Returns
    -------
    t_ns : ndarray, shape (M,), int64
        Host log times, ns, increasing.
    readings : ndarray, shape (M, C), float64
        Raw channels, device units (C = 44 for the rig's glove).
    channel_names : tuple of str
        From the session's ``glove`` metadata record, or ``ch00``... when it has none.

    Raises
    ------
    SessionFormatError
        No ``/glove/raw`` readings, readings with differing channel counts, or no reading
        whose channels are all finite.
    """
    path = Path(session)
    with SessionReader(path) as reader:
        info = reader.topics().get(GLOVE_RAW)
        if info is None or info.count == 0:
            raise SessionFormatError(
                f"{path.name} has no glove readings (topic {GLOVE_RAW}); record the take with "
                "the glove connected"
            )
        t_ns: list[int] = []
        rows: list[np.ndarray] = []
        for sample in reader.samples_of(GLOVE_RAW):
            if isinstance(sample.value, GloveSample):
                t_ns.append(sample.log_time_ns)
                rows.append(np.asarray(sample.value.channels, np.float64))
        names: list[str] | None = None
        if "glove" in reader.metadata():
            record = reader.json_metadata("glove").get("channel_names")
            if isinstance(record, list):
                names = [str(n) for n in record]
    if not rows:
        raise SessionFormatError(f"{path.name}: topic {GLOVE_RAW} holds no glove readings")
    widths = {r.shape[0] for r in rows}
    if len(widths) != 1:
        raise SessionFormatError(
            f"{path.name}: glove readings with differing channel counts {sorted(widths)}"
        )
    readings = np.stack(rows)
    if not np.isfinite(readings).all(axis=1).any():
        # Single non-finite readings are masked downstream; none finite leaves nothing to use.
        raise SessionFormatError(
            f"{path.name}: every glove reading on {GLOVE_RAW} holds NaN or infinite channels"
        )
    if names is None or len(names) != readings.shape[1]:
        names = [f"ch{i:02d}" for i in range(readings.shape[1])]
    t = np.asarray(t_ns, np.int64)
    order = np.argsort(t, kind="stable")
    return t[order], readings[order], tuple(names)


def _interpolate_glove(
    query_ns: np.ndarray, glove_t_ns: np.ndarray, glove: FloatArray, max_dt_ns: float
) -> tuple[FloatArray, np.ndarray]:
    """Linear interpolation of glove rows at ``query_ns``; (values (K, C), ok (K,) bool).

    A query is ok when it hits a reading's time exactly, or lies between two readings that
    are both at most ``max_dt_ns`` away from it.
    """
    m = glove_t_ns.size
    # lo: the last reading at or before the query; hi: the one after it.
    lo = np.searchsorted(glove_t_ns, query_ns, side="right") - 1
    lo_c = np.clip(lo, 0, m - 1)
    hi_c = np.clip(lo + 1, 0, m - 1)
    exact = (lo >= 0) & (glove_t_ns[lo_c] == query_ns)
    t0 = glove_t_ns[lo_c].astype(np.float64)
    t1 = glove_t_ns[hi_c].astype(np.float64)
    q = query_ns.astype(np.float64)
    w = np.where(t1 > t0, (q - t0) / np.maximum(t1 - t0, 1.0), 0.0)
    w = np.where(exact, 0.0, np.clip(w, 0.0, 1.0))
    values = glove[lo_c] * (1.0 - w)[:, None] + glove[hi_c] * w[:, None]
    between = (lo >= 0) & (lo + 1 < m) & (q - t0 <= max_dt_ns) & (t1 - q <= max_dt_ns)
    return values, exact | between


def _check_glove(glove_t_ns: ArrayLike, glove: ArrayLike) -> tuple[np.ndarray, FloatArray]:
    t = np.asarray(glove_t_ns)
    g = np.asarray(glove, dtype=np.float64)
    if t.ndim != 1 or g.ndim != 2 or g.shape[0] != t.shape[0]:
        raise ShapeError(
            f"glove_t_ns (M,) and glove (M, C) do not fit: shapes {t.shape} and {g.shape}"
        )
    if not np.issubdtype(t.dtype, np.integer):
        raise ShapeError(f"glove_t_ns must be integer nanoseconds, got dtype {t.dtype}")
    t = t.astype(np.int64)
    if t.size and np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, g = t[order], g[order]
    return t, g


def pair_with_glove(
    labels: AngleLabels,
    glove_t_ns: ArrayLike,
    glove: ArrayLike,
    *,
    max_dt_s: float = DEFAULT_MAX_DT_S,
    lag_s: float = DEFAULT_LAG_S,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Glove readings at the labels' instants: the training pairs of personalisation.

    The glove is read (linearly interpolated between its two neighbouring readings) at log
    time ``t_label - lag_s``, the instant of the depth frame's exposure on the glove's log
    clock. Labels without two glove readings within ``max_dt_s`` of that instant (outside the
    glove's span, in a dropout) and labels with no valid angle are left out; so are glove
    rows with a non-finite channel.

    Parameters
    ----------
    labels : AngleLabels
        N labels.
    glove_t_ns : array_like, shape (M,), int64
        Glove log times, ns.
    glove : array_like, shape (M, C)
        Glove readings (C = 44 for the rig's glove).
    max_dt_s : float
        Largest distance of a used glove reading from the label's instant, s.
    lag_s : float
        Camera latency minus glove latency, s (see :data:`DEFAULT_LAG_S`).

    Returns
    -------
    X : ndarray, shape (K, C)
        Glove readings, K <= N.
    Y : ndarray, shape (K, 21), rad
        The labels' angles.
    W : ndarray, shape (K, 21)
        The labels' weights.

    Raises
    ------
    ShapeError
        Arrays that do not fit.
    ValueError
        A non-positive ``max_dt_s``.
    """
    if not max_dt_s > 0:
        raise ValueError(f"max_dt_s must be positive, got {max_dt_s}")
    t, g = _check_glove(glove_t_ns, glove)
    n_ch = g.shape[1]
    if t.size == 0 or len(labels) == 0:
        return np.zeros((0, n_ch)), np.zeros((0, N_ANGLES)), np.zeros((0, N_ANGLES))
    query = np.asarray(labels.log_time_ns, np.int64) - round(lag_s * 1e9)
    values, ok = _interpolate_glove(query, t, g, max_dt_s * 1e9)
    ok &= np.isfinite(values).all(axis=1) & (np.asarray(labels.weight) > 0).any(axis=1)
    return values[ok], np.asarray(labels.angles)[ok], np.asarray(labels.weight)[ok]


LAG_ANGLES: tuple[str, ...] = (
    "thumb_cmc_flex",
    "thumb_cmc_abd",
    *(f"{f}_{j}_flex" for f in FINGERS[1:] for j in ("mcp", "pip")),
)
"""The angles :func:`estimate_glove_lag` fits by default: those measured on the long proximal
bones (finger MCP and PIP flexion, thumb CMC), the depth labels with the least noise (about
0.05-0.13 rad against 0.2-0.3 rad for DIP flexion and thumb rotation)."""

# The regression has 2 C + 1 = 89 coefficients for the rig's glove; fewer rows than a few times
# that cannot tell one lag from another.
_MIN_LAG_FRAMES = 300


def _ridge_residual(X: FloatArray, Y: FloatArray, W: FloatArray, ridge: float) -> float:
    """Weighted mean squared residual of a ridge fit Y ~ [1, x, x^2] (x standardised), by
    2-fold cross-validation over the first and second half of the rows.

    One fit for all angles (rows weighted by their mean label weight) keeps a scan over many
    lags cheap; the residual of each angle counts with its own weights.
    """
    z = (X - X.mean(axis=0)) / np.maximum(X.std(axis=0), 1e-12)
    F = np.concatenate([np.ones((z.shape[0], 1)), z, z * z], axis=1)
    row_w = W.mean(axis=1)
    half = F.shape[0] // 2
    folds = np.arange(F.shape[0]) >= half
    total, weight = 0.0, 0.0
    for k in (False, True):
        tr, te = folds != k, folds == k
        Fw = F[tr] * row_w[tr, None]
        A = F[tr].T @ Fw + ridge * np.eye(F.shape[1])
        coef = np.linalg.solve(A, Fw.T @ Y[tr])
        r = Y[te] - F[te] @ coef
        total += float(np.sum(W[te] * r * r))
        weight += float(np.sum(W[te]))
    if weight == 0.0:
        raise CalibrationError("too few glove-labelled frames to estimate the glove lag")
    return total / weight


def estimate_glove_lag(
    labels: AngleLabels,
    glove_t_ns: ArrayLike,
    glove: ArrayLike,
    *,
    lags_s: ArrayLike | None = None,
    max_dt_s: float = DEFAULT_MAX_DT_S,
    ridge: float = 30.0,
    angles: tuple[str, ...] | None = LAG_ANGLES,
) -> float:
    """The camera-minus-glove latency that best explains the labels from the glove, s.

    For each candidate lag the labels are paired with the glove (:func:`pair_with_glove`) and
    a quadratic ridge regression from the readings to each angle is scored by cross-validation;
    the lag of the smallest residual, refined by a parabola through its neighbours, is
    returned. The glove responds to the pose at the instant of its reading, so the true lag
    gives the tightest fit whatever the user's glove function.

    Parameters
    ----------
    labels : AngleLabels
    glove_t_ns : array_like, shape (M,), int64
    glove : array_like, shape (M, C)
    lags_s : array_like, optional
        Candidate lags, s, evenly spaced; default -0.02 ... 0.07 s in 2 ms steps.
    max_dt_s : float
        As for :func:`pair_with_glove`.
    ridge : float
        Ridge penalty on the standardised features.
    angles : tuple of str, optional
        The angles to fit (default :data:`LAG_ANGLES`); None: all 21.

    Notes
    -----
    With exact labels the estimate is within a millisecond or two. With depth labels of one
    60 s protocol take of a held-out simulated subject it scattered by about +-10 ms around
    the true 21 ms (17-32 ms over five subjects), so :func:`pair_with_glove` defaults to the
    rig's nominal :data:`DEFAULT_LAG_S`; use this for a rig whose latencies are unknown, on
    as much data as there is.

    Raises
    ------
    CalibrationError
        Too few paired labels to fit.
    """
    cands = np.arange(-0.02, 0.0701, 0.002) if lags_s is None else np.asarray(lags_s, float)
    if angles is not None:
        unknown = [a for a in angles if a not in ANGLE_INDEX]
        if unknown:
            raise ValueError(f"unknown angle names {unknown}")
        keep = np.zeros(N_ANGLES, bool)
        keep[[ANGLE_INDEX[a] for a in angles]] = True
        labels = AngleLabels(
            labels.log_time_ns, labels.angles, np.where(keep, labels.weight, 0.0), labels.source
        )
    if cands.ndim != 1 or cands.size < 3:
        raise ValueError("lags_s must hold at least 3 evenly spaced candidate lags")
    scores = np.empty(cands.size)
    for i, lag in enumerate(cands):
        X, Y, W = pair_with_glove(labels, glove_t_ns, glove, max_dt_s=max_dt_s, lag_s=lag)
        if X.shape[0] < _MIN_LAG_FRAMES:
            raise CalibrationError(
                "too few glove-labelled frames to estimate the glove lag: "
                f"{X.shape[0]}, need {_MIN_LAG_FRAMES}"
            )
        scores[i] = _ridge_residual(X, Y, W, ridge)
    best = int(np.argmin(scores))
    if 0 < best < cands.size - 1:
        s0, s1, s2 = scores[best - 1 : best + 2]
        denom = s0 - 2.0 * s1 + s2
        if denom > 0:
            step = cands[best + 1] - cands[best]
            return float(cands[best] + 0.5 * step * (s0 - s2) / denom)
    return float(cands[best])
