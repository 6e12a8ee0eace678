"""Hand bone lengths and palm layout from confident depth poses (paper Sec. 4.2 (i)).

The depth-to-pose network gives 23 joints per frame, each with its heatmap confidence α. A
bone's length is measured in every frame where the hand is found and not ambiguous, the digit
is not ambiguous and both of the bone's end joints are confident. Of those, the frames in which
the digit is nearly straight are preferred: the network shortens curled fingers. The per-bone
samples are cleaned of outliers (a median-absolute-deviation gate) and their median is taken.

Only the depth track is used: no truth, no subject record (the no-leak rule).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from handctl.body.hand import (
    ALIGNMENT_NODES,
    ANGLE_INDEX,
    BASE_JOINTS,
    FINGER_CHAINS,
    FINGERS,
    PALM_NODE,
    WRIST_NODES,
    HandShape,
    alignment_template,
    bone_lengths_from_joints,
    default_hand_shape,
    inverse_kinematics,
    joints_in_hand_frame,
)
from handctl.errors import CalibrationError, ShapeError
from handctl.geometry.checks import FloatArray
from handctl.perception.track import DepthTrack

__all__ = [
    "BONE_JOINTS",
    "BONE_NAMES",
    "DEFAULT_MIN_ALPHA",
    "DEFAULT_MIN_FRAMES",
    "STRAIGHT_FLEX_RAD",
    "BoneCalibration",
    "bone_frame_counts",
    "calibrate_bones",
]

_BONE_KINDS: dict[str, tuple[str, str, str]] = {
    "thumb": ("metacarpal", "proximal", "distal"),
    **{f: ("proximal", "middle", "distal") for f in FINGERS[1:]},
}
BONE_NAMES: tuple[str, ...] = tuple(f"{f}_{k}" for f in FINGERS for k in _BONE_KINDS[f])
"""The 15 chain bones, in the row-major order of :attr:`HandShape.bone_lengths_m` (5, 3)."""

BONE_JOINTS: np.ndarray = np.stack(
    [FINGER_CHAINS[:, :-1].reshape(-1), FINGER_CHAINS[:, 1:].reshape(-1)], axis=1
)
"""(15, 2) indices of the proximal and distal end joint of every bone in :data:`BONE_NAMES`."""
BONE_JOINTS.setflags(write=False)
_BONE_FINGER = np.repeat(np.arange(len(FINGERS)), 3)  # the digit of each bone

DEFAULT_MIN_ALPHA = 0.6
DEFAULT_MIN_FRAMES = 20
# The network shortens the phalanges of a curled finger (it regresses a fist towards the mean
# hand): by 1-4 mm beyond about 1.5 rad of total flexion on held-out simulated subjects. Frames
# whose digit is this straight (sum of its flexions, from the same depth pose) measure the
# lengths best (mean error 1.55 -> 1.48 mm over five subjects). Digits seen straight in fewer
# than min_frames frames use all their confident frames.
STRAIGHT_FLEX_RAD = 1.0
_DIGIT_FLEX = tuple(
    tuple(ANGLE_INDEX[n] for n in names)
    for names in (
        ("thumb_mcp_flex", "thumb_ip_flex"),
        *((f"{f}_mcp_flex", f"{f}_pip_flex", f"{f}_dip_flex") for f in FINGERS[1:]),
    )
)
# Samples further than this many robust standard deviations (1.4826 MAD) from the median are
# outliers: a joint snapped to a neighbouring finger or to the background.
_OUTLIER_SIGMAS = 3.0
# Asymptotic efficiency of the median: its standard error is sqrt(pi/2) times the mean's.
_MEDIAN_SE_FACTOR = float(np.sqrt(np.pi / 2.0))
# An estimated palm layout replaces the template only when every coordinate's standard error is
# below this, a fraction of the few-millimetre person-to-person spread of the palm.
_PALM_MAX_SE_M = 1.0e-3
_PALM_ITERATIONS = 3


@dataclass(frozen=True, eq=False)
class BoneCalibration:
    """Hand bone lengths calibrated from a depth track.

    Attributes
    ----------
    lengths_m : ndarray, shape (15,), m
        Robust average length of each bone of :attr:`bone_names`.
    std_m : ndarray, shape (15,), m
        Standard error of each length.
    frames_used : ndarray, shape (15,), int
        Frames that measured each bone: the straight-digit frames when there were enough
        (see :func:`calibrate_bones`), less the outliers.
    frames_seen : ndarray, shape (15,), int
        Frames in which each bone was confidently seen (before the outlier gate).
    bone_names : tuple of str
        :data:`BONE_NAMES`.
    shape : HandShape
        The personalised hand: these bone lengths and the palm layout (estimated, or the
        scaled template's when ``palm_estimated`` is False).
    palm_estimated : bool
        Whether the palm layout (base joints, wrist width, palm centre) was estimated from the
        track (only with ``estimate_palm=True``); otherwise it is the template's scaled to the
        measured finger length.
    palm_frames : int
        Frames the palm layout was averaged over (0 when not estimated).
    frames_total : int
        Frames in the track.
    min_alpha : float
        Confidence threshold the joints had to reach.
    """

    lengths_m: FloatArray
    std_m: FloatArray
    frames_used: np.ndarray
    frames_seen: np.ndarray
    bone_names: tuple[str, ...]
    shape: HandShape
    palm_estimated: bool
    palm_frames: int
    frames_total: int
    min_alpha: float

    def __post_init__(self) -> None:
        n = len(self.bone_names)
        for name in ("lengths_m", "std_m", "frames_used", "frames_seen"):
            if np.shape(getattr(self, name)) != (n,):
                raise ShapeError(f"BoneCalibration.{name} must have shape ({n},)")

    @property
    def bone_lengths_m(self) -> FloatArray:
        """The lengths as :attr:`HandShape.bone_lengths_m`, shape (5, 3), m."""
        return np.asarray(self.lengths_m, float).reshape(5, 3)

    def to_dict(self) -> dict[str, Any]:
        """Plain-value form for TOML/JSON profiles; inverse of :meth:`from_dict`."""
        return {
            "bone_names": list(self.bone_names),
            "lengths_m": np.asarray(self.lengths_m, float).tolist(),
            "std_m": np.asarray(self.std_m, float).tolist(),
            "frames_used": np.asarray(self.frames_used, int).tolist(),
            "frames_seen": np.asarray(self.frames_seen, int).tolist(),
            "shape": self.shape.as_dict(),
            "palm_estimated": bool(self.palm_estimated),
            "palm_frames": int(self.palm_frames),
            "frames_total": int(self.frames_total),
            "min_alpha": float(self.min_alpha),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BoneCalibration:
        """Build from :meth:`to_dict` output.

        Raises
        ------
        CalibrationError
            A missing key or a value of the wrong shape or type.
        """
        keys = (
            "bone_names",
            "lengths_m",
            "std_m",
            "frames_used",
            "frames_seen",
            "shape",
            "palm_estimated",
            "palm_frames",
            "frames_total",
            "min_alpha",
        )
        missing = [k for k in keys if k not in d]
        if missing:
            raise CalibrationError(f"bone calibration is missing {', '.join(missing)}")
        try:
            names = tuple(str(n) for n in d["bone_names"])
            if names != BONE_NAMES:
                raise CalibrationError(f"bone calibration names {names} are not {BONE_NAMES}")
            return cls(
                lengths_m=np.asarray(d["lengths_m"], float),
                std_m=np.asarray(d["std_m"], float),
                frames_used=np.asarray(d["frames_used"], int),
                frames_seen=np.asarray(d["frames_seen"], int),
                bone_names=names,
                shape=HandShape.from_dict(d["shape"]),
                palm_estimated=bool(d["palm_estimated"]),
                palm_frames=int(d["palm_frames"]),
                frames_total=int(d["frames_total"]),
                min_alpha=float(d["min_alpha"]),
            )
        except (TypeError, ValueError) as exc:  # ShapeError is a ValueError
            raise CalibrationError(f"bad bone calibration: {exc}") from None


def _robust_mean(samples: FloatArray) -> tuple[float, float, int]:
    """Median after a MAD outlier gate; its standard error and the inlier count.

    samples : (K,) finite values, K >= 1.
    """
    med = float(np.median(samples))
    mad = 1.4826 * float(np.median(np.abs(samples - med)))
    inliers = samples if mad == 0.0 else samples[np.abs(samples - med) <= _OUTLIER_SIGMAS * mad]
    centre = float(np.median(inliers))
    spread = float(np.std(inliers, ddof=1)) if inliers.size > 1 else 0.0
    return centre, _MEDIAN_SE_FACTOR * spread / np.sqrt(inliers.size), int(inliers.size)


def _usable_frames(track: DepthTrack) -> np.ndarray:
    finite = np.isfinite(track.joints_Sc).all(axis=(1, 2))
    return np.asarray(track.found, bool) & ~np.asarray(track.hand_ambiguous, bool) & finite


def _seen(track: DepthTrack, usable: np.ndarray, min_alpha: float) -> np.ndarray:
    """(K, 15) bool over the ``usable`` frames: each bone's end joints confident, its digit not
    ambiguous."""
    confident = np.asarray(track.alpha, float)[usable] >= min_alpha
    finger_ok = ~np.asarray(track.finger_ambiguous, bool)[usable]
    return (
        confident[:, BONE_JOINTS[:, 0]]
        & confident[:, BONE_JOINTS[:, 1]]
        & finger_ok[:, _BONE_FINGER]
    )


def bone_frame_counts(track: DepthTrack, *, min_alpha: float = DEFAULT_MIN_ALPHA) -> np.ndarray:
    """Frames in which each bone of :data:`BONE_NAMES` is confidently seen, shape (15,), int:
    the counts :func:`calibrate_bones` needs ``min_frames`` of (before its straight-digit choice
    and outlier gate)."""
    return _seen(track, _usable_frames(track), min_alpha).sum(axis=0)


def calibrate_bones(
    track: DepthTrack,
    *,
    min_alpha: float = DEFAULT_MIN_ALPHA,
    min_frames: int = DEFAULT_MIN_FRAMES,
    template: HandShape | None = None,
    straight_flex_rad: float | None = STRAIGHT_FLEX_RAD,
    estimate_palm: bool = False,
) -> BoneCalibration:
    """Hand bone lengths (and, when asked and well measured, the palm layout) from a depth track.

    The palm layout (base joints, wrist width, palm centre) defaults to the template scaled by
    the measured finger length: measured on held-out simulated subjects, the shipped network's
    per-joint bias (1-5 mm on the base and wrist nodes) is larger than the person-to-person
    spread of the palm, so the median palm of the depth poses was further from the truth
    (0.7-1.1 mm mean over the seven alignment nodes) than the scaled template (0.4-0.7 mm).
    ``estimate_palm=True`` uses the estimate when its standard error is small (for a less
    biased network, or a real one whose bias is unknown).

    Parameters
    ----------
    track : DepthTrack
        The depth network's estimates over one or more takes (N frames).
    min_alpha : float
        Both end joints of a bone must have α at least this in a frame for it to count.
    min_frames : int
        Fewest frames every bone must be measured in.
    template : HandShape, optional
        Hand whose palm layout is used when it cannot be estimated, and the starting template
        of the hand-frame alignment; :func:`default_hand_shape` if omitted.
    straight_flex_rad : float or None
        Use, per digit, only frames whose flexions (of this depth pose) sum to less than this,
        rad, when there are at least ``min_frames`` of them (see :data:`STRAIGHT_FLEX_RAD`);
        None: every confident frame.
    estimate_palm : bool
        Estimate the palm layout from the depth poses (used only when precise: every base and
        palm coordinate known to 1 mm); otherwise scale the template's.

    Returns
    -------
    BoneCalibration

    Raises
    ------
    CalibrationError
        A bone measured in fewer than ``min_frames`` confident frames (the count found and the
        count needed are in the message).
    ValueError
        ``min_alpha`` outside [0, 1] or ``min_frames`` below 1.
    """
    if not 0.0 <= min_alpha <= 1.0:
        raise ValueError(f"min_alpha must be in [0, 1], got {min_alpha}")
    if min_frames < 1:
        raise ValueError(f"min_frames must be at least 1, got {min_frames}")
    base = default_hand_shape() if template is None else template
    usable = _usable_frames(track)
    joints = np.asarray(track.joints_Sc, float)[usable]
    confident = np.asarray(track.alpha, float)[usable] >= min_alpha
    ok = _seen(track, usable, min_alpha)
    counts = ok.sum(axis=0)
    if counts.min() < min_frames:
        worst = int(np.argmin(counts))
        raise CalibrationError(
            f"too few confident depth frames for the hand bones: {BONE_NAMES[worst]} was seen "
            f"in {int(counts[worst])} of {len(track)} frames (alpha >= {min_alpha}), "
            f"need {min_frames}"
        )
    per_frame = bone_lengths_from_joints(joints).reshape(-1, len(BONE_NAMES))
    straight = _straight_digits(joints, base, straight_flex_rad)[:, _BONE_FINGER]
    chosen = ok & straight
    few = chosen.sum(axis=0) < min_frames
    chosen[:, few] = ok[:, few]
    lengths = np.empty(len(BONE_NAMES))
    std = np.empty(len(BONE_NAMES))
    used = np.empty(len(BONE_NAMES), dtype=np.int64)
    for b in range(len(BONE_NAMES)):
        lengths[b], std[b], used[b] = _robust_mean(per_frame[chosen[:, b], b])

    shape, palm_frames = (
        _palm_layout(joints, confident, base, min_frames) if estimate_palm else (None, 0)
    )
    estimated = shape is not None
    if shape is None:
        shape = _scaled_template(base, lengths.reshape(5, 3))
    return BoneCalibration(
        lengths_m=lengths,
        std_m=std,
        frames_used=used,
        frames_seen=counts.astype(np.int64),
        bone_names=BONE_NAMES,
        shape=shape.with_bone_lengths(lengths.reshape(5, 3)),
        palm_estimated=estimated,
        palm_frames=palm_frames if estimated else 0,
        frames_total=len(track),
        min_alpha=float(min_alpha),
    )


def _straight_digits(
    joints: FloatArray, template: HandShape, limit_rad: float | None
) -> np.ndarray:
    """(K, 5) bool: digits whose flexions sum (in absolute value) to less than ``limit_rad``."""
    if limit_rad is None:
        return np.ones((joints.shape[0], len(FINGERS)), bool)
    if joints.shape[0] == 0:
        return np.zeros((0, len(FINGERS)), bool)
    angles = np.abs(inverse_kinematics(joints, template))
    flex = np.stack([angles[:, list(idx)].sum(axis=1) for idx in _DIGIT_FLEX], axis=1)
    return flex < limit_rad


def _scaled_template(base: HandShape, bones: FloatArray) -> HandShape:
    # Palm dimensions scale with the hand (the anthropometric ratios are fractions of hand
    # length), and the long fingers' phalanges measure the hand's size best.
    scale = float(bones[1:].sum() / base.bone_lengths_m[1:].sum())
    return HandShape(
        bone_lengths_m=bones,
        base_offsets_m=base.base_offsets_m * scale,
        wrist_width_m=base.wrist_width_m * scale,
        palm_centre_m=base.palm_centre_m * scale,
    )


def _palm_layout(
    joints: FloatArray, confident: np.ndarray, base: HandShape, min_frames: int
) -> tuple[HandShape | None, int]:
    """Median palm layout in the hand frame over frames whose palm nodes are all confident.

    The hand frame is defined by the template it is aligned to, so the template is refined a
    few times with the estimate (a fixed point: the layout expressed in its own frame).
    Returns (None, frames) when too few frames or the estimate is not precise enough.
    """
    palm_nodes = [*ALIGNMENT_NODES, PALM_NODE]
    sel = confident[:, palm_nodes].all(axis=1)
    n = int(sel.sum())
    if n < max(min_frames, 3):
        return None, n
    pts = joints[sel]
    shape = base
    for _ in range(_PALM_ITERATIONS):
        p_H = joints_in_hand_frame(pts, shape)
        offsets = np.median(p_H[:, list(BASE_JOINTS)], axis=0)
        width = float(
            np.median(np.linalg.norm(p_H[:, WRIST_NODES[0]] - p_H[:, WRIST_NODES[1]], axis=-1))
        )
        palm = np.median(p_H[:, PALM_NODE], axis=0)
        shape = HandShape(base.bone_lengths_m, offsets, width, palm)
    se = _MEDIAN_SE_FACTOR * np.std(p_H[:, [*BASE_JOINTS, PALM_NODE]], axis=0, ddof=1) / np.sqrt(n)
    if not np.all(se <= _PALM_MAX_SE_M) or not np.all(np.isfinite(alignment_template(shape))):
        return None, n
    return shape, n
