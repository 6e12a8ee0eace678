"""Motion model of the simulated rig: smooth joint trajectories and the poses they give.

A :class:`Motion` is a deterministic function of time. It holds one joint-space trajectory
(head, shoulder, elbow and wrist angles, then the 21 hand angles, see :data:`CHANNEL_NAMES`),
optionally an occluder and an AprilTag board path, and the labelled phase windows of the take.
:meth:`Motion.at` evaluates everything at any times, vectorised, and composes the joint angles
through :mod:`handctl.body.skeleton` into the body frames of the paper's Fig. 7.

The trajectories are built from C²-continuous primitives only (uniform cubic B-splines,
quintic move-and-hold profiles, sums of sinusoids and quintic cross-fades), so the IMU model
can differentiate orientations twice without meeting a jump or a kink. Angle trajectories mix
their key values with non-negative weights that sum to one (B-spline bases, eased blends), so
they never leave the box spanned by their keys: hand angles stay inside ``ANGLE_LIMITS``
without clipping.

The scenario scripts that build motions live in :mod:`handctl.sim.scenarios`.

Frames and names follow docs/conventions.md §3 and §5: ``R_a_b`` maps frame-b coordinates to frame
a; G is the global frame (x east, y north, z up, origin on the floor below the neck joint C).
"""

from __future__ import annotations

import enum
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from handctl.body.hand import ANGLE_NAMES, N_ANGLES, forward_kinematics
from handctl.body.skeleton import (
    elbow_rotation,
    head_rotation,
    segment_vectors,
    upper_arm_rotation,
)
from handctl.errors import ShapeError
from handctl.geometry.rotations import rotation_from_rotvec, rotation_x, rotation_z

if TYPE_CHECKING:
    from handctl.body.hand import HandShape
    from handctl.geometry.camera import CameraIntrinsics
    from handctl.sim.subject import Subject

FloatArray = NDArray[np.float64]

BODY_ANGLE_NAMES: tuple[str, ...] = (
    "head_yaw",
    "head_pitch",
    "head_roll",
    "shoulder_flexion",
    "shoulder_abduction",
    "shoulder_internal_rotation",
    "elbow_flexion",
    "forearm_pronation",
    "wrist_flexion",
    "wrist_deviation",
)
"""Body joint angles of a motion (rad), in channel order.

Head angles feed :func:`~handctl.body.skeleton.head_rotation`, the shoulder angles
:func:`~handctl.body.skeleton.upper_arm_rotation`, elbow flexion and forearm pronation
:func:`~handctl.body.skeleton.elbow_rotation`, the wrist angles :func:`wrist_rotation`; every
sign is the one documented there. All zero is the exact N-pose."""

N_BODY_ANGLES = len(BODY_ANGLE_NAMES)
CHANNEL_NAMES: tuple[str, ...] = BODY_ANGLE_NAMES + tuple(ANGLE_NAMES)
"""All channels of a joint-space trajectory: body angles, then the hand angles (ANGLE_NAMES)."""
N_CHANNELS = len(CHANNEL_NAMES)
BODY_SLICE = slice(0, N_BODY_ANGLES)
HAND_SLICE = slice(N_BODY_ANGLES, N_BODY_ANGLES + N_ANGLES)


class Phase(enum.IntEnum):
    """What the simulated subject is doing; stored per sample as ``MotionState.phase``."""

    NPOSE = 0
    """Standing still in the N-pose (Fig. 7b): upright, arms hanging, thumbs forward."""
    TRANSITION = 1
    """An eased change from one phase's motion to the next one's."""
    FREE = 2
    """Free arm, head and finger motion with the hand in front of the chest, in view."""
    OCCLUSION = 3
    """Like FREE, while an object passes between the camera and the hand."""
    OUT_OF_VIEW = 4
    """The hand is outside the camera's field of view."""
    BACK_IN_VIEW = 5
    """Free motion again after the hand has come back into view."""
    APRILTAG = 6
    """Holding the AprilTag board in front of the camera and turning it."""


@dataclass(frozen=True)
class PhaseWindow:
    """One labelled interval of a take.

    Attributes
    ----------
    phase : Phase
    start_s, end_s : float
        Interval ``[start_s, end_s)`` in seconds from the start of the take.
    """

    phase: Phase
    start_s: float
    end_s: float

    @property
    def duration_s(self) -> float:
        """Length of the window in seconds."""
        return self.end_s - self.start_s


class Trajectory(Protocol):
    """A smooth vector signal: ``traj(t_s (T,)) -> (T, D)``, evaluable at any time."""

    def __call__(self, t_s: FloatArray) -> FloatArray: ...


def _times(t_s: ArrayLike, name: str = "t_s") -> FloatArray:
    t = np.asarray(t_s, dtype=np.float64)
    if t.ndim != 1:
        raise ShapeError(f"{name} must have shape (T,), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ShapeError(f"{name} must be finite")
    return t


def smootherstep(x: ArrayLike) -> FloatArray:
    """Quintic ease ``6x⁵ − 15x⁴ + 10x³`` on ``x`` clipped to [0, 1].

    Its first and second derivatives vanish at both ends, so a signal eased with it stays C².

    Parameters
    ----------
    x : array_like, any shape, dimensionless

    Returns
    -------
    ndarray, same shape, in [0, 1]
    """
    u = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)


@dataclass(frozen=True, eq=False)
class Constant:
    """A constant signal.

    Attributes
    ----------
    value : ndarray, shape (D,)
    """

    value: FloatArray

    def __call__(self, t_s: FloatArray) -> FloatArray:
        t = _times(t_s)
        return np.broadcast_to(self.value, (t.shape[0], self.value.shape[0])).copy()


@dataclass(frozen=True, eq=False)
class UniformBSpline:
    """Uniform cubic B-spline with control points every ``step_s`` seconds.

    Control point k sits at ``t0_s + k * step_s``. The curve is C² everywhere, stays inside the
    per-component range of the control points (the basis weights are non-negative and sum to
    one) and holds the first/last control point before/after the knot range (the control
    sequence is extended by repeating its end values).

    Attributes
    ----------
    t0_s : float
        Time of control point 0, s.
    step_s : float
        Control point spacing, s (> 0).
    control : ndarray, shape (K, D)
        Control points, K >= 1.
    """

    t0_s: float
    step_s: float
    control: FloatArray

    def __post_init__(self) -> None:
        c = np.asarray(self.control, dtype=np.float64)
        if c.ndim != 2 or c.shape[0] < 1:
            raise ShapeError(f"control must have shape (K, D) with K >= 1, got {c.shape}")
        if not self.step_s > 0:
            raise ValueError(f"step_s must be positive, got {self.step_s}")
        object.__setattr__(self, "control", c)

    @property
    def end_s(self) -> float:
        """Time of the last control point, s."""
        return self.t0_s + (self.control.shape[0] - 1) * self.step_s

    def __call__(self, t_s: FloatArray) -> FloatArray:
        t = _times(t_s)
        s = (t - self.t0_s) / self.step_s
        i = np.floor(s)
        u = (s - i)[:, None]
        i = i.astype(np.int64)
        last = self.control.shape[0] - 1
        u2 = u * u
        u3 = u2 * u
        weights = (
            (1.0 - u) ** 3 / 6.0,
            (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0,
            (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0,
            u3 / 6.0,
        )
        out = np.zeros((t.shape[0], self.control.shape[1]))
        for offset, w in zip((-1, 0, 1, 2), weights, strict=True):
            out += w * self.control[np.clip(i + offset, 0, last)]
        return out


@dataclass(frozen=True, eq=False)
class MoveHold:
    """Point-to-point motion: arrive at each key, hold it, then ease to the next one.

    Key k is reached at ``times_s[k]`` and held until ``times_s[k] + hold_s[k]``; from there a
    quintic ease (zero velocity and acceleration at both ends, so C²) carries the value to key
    k + 1. Before the first key and after the last the value is held.

    Attributes
    ----------
    times_s : ndarray, shape (K,)
        Arrival times, strictly increasing, s.
    values : ndarray, shape (K, D)
        Key values.
    hold_s : ndarray, shape (K,)
        Hold after each arrival, s; ``times_s[k] + hold_s[k] < times_s[k + 1]``.
    """

    times_s: FloatArray
    values: FloatArray
    hold_s: FloatArray

    def __post_init__(self) -> None:
        times = np.asarray(self.times_s, dtype=np.float64)
        values = np.asarray(self.values, dtype=np.float64)
        hold = np.broadcast_to(np.asarray(self.hold_s, dtype=np.float64), times.shape).copy()
        if times.ndim != 1 or values.ndim != 2 or values.shape[0] != times.shape[0]:
            raise ShapeError(
                f"times_s (K,) and values (K, D) must match, got {times.shape}, {values.shape}"
            )
        if times.shape[0] < 1 or np.any(np.diff(times) <= 0) or np.any(hold < 0):
            raise ValueError("times_s must be strictly increasing and hold_s non-negative")
        if np.any(times[:-1] + hold[:-1] >= times[1:]):
            raise ValueError("each hold must end before the next key's arrival time")
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "hold_s", hold)

    def __call__(self, t_s: FloatArray) -> FloatArray:
        t = _times(t_s)
        k = np.clip(np.searchsorted(self.times_s, t, side="right") - 1, 0, None)
        last = self.times_s.shape[0] - 1
        nxt = np.minimum(k + 1, last)
        move_start = self.times_s[k] + self.hold_s[k]
        move_len = np.where(nxt > k, self.times_s[nxt] - move_start, 1.0)
        w = smootherstep((t - move_start) / move_len)[:, None]
        w = np.where((nxt > k)[:, None], w, 0.0)
        a = self.values[k]
        return a + w * (self.values[nxt] - a)


@dataclass(frozen=True, eq=False)
class SumOfSines:
    """Sum of sinusoids per component: ``Σ_m a_m sin(2π f_m t + φ_m)`` (sway, tremor).

    Attributes
    ----------
    amplitudes : ndarray, shape (M, D)
        Amplitude of each term, in the unit of the signal.
    frequencies_hz : ndarray, shape (M, D)
    phases : ndarray, shape (M, D), rad
    """

    amplitudes: FloatArray
    frequencies_hz: FloatArray
    phases: FloatArray

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        amplitude: ArrayLike,
        band_hz: tuple[float, float],
        n_terms: int = 3,
    ) -> SumOfSines:
        """Random terms whose amplitudes add up to ``amplitude`` per component.

        Parameters
        ----------
        rng : numpy.random.Generator
        amplitude : array_like, shape (D,)
            Bound on the absolute value of the sum, per component.
        band_hz : (float, float)
            Frequencies are drawn uniformly from this band, Hz.
        n_terms : int
        """
        amp = np.asarray(amplitude, dtype=np.float64)
        share = rng.dirichlet(np.ones(n_terms), size=amp.shape[0]).T  # (M, D), columns sum to 1
        return cls(
            amplitudes=share * amp[None, :],
            frequencies_hz=rng.uniform(band_hz[0], band_hz[1], size=(n_terms, amp.shape[0])),
            phases=rng.uniform(0.0, 2.0 * np.pi, size=(n_terms, amp.shape[0])),
        )

    def __call__(self, t_s: FloatArray) -> FloatArray:
        t = _times(t_s)[:, None, None]
        arg = 2.0 * np.pi * self.frequencies_hz[None] * t + self.phases[None]
        return np.sum(self.amplitudes[None] * np.sin(arg), axis=1)


@dataclass(frozen=True, eq=False)
class Sum:
    """Component-wise sum of trajectories of the same width."""

    parts: tuple[Trajectory, ...]

    def __call__(self, t_s: FloatArray) -> FloatArray:
        t = _times(t_s)
        out = self.parts[0](t)
        for part in self.parts[1:]:
            out = out + part(t)
        return out


@dataclass(frozen=True, eq=False)
class Concat:
    """Trajectories side by side: ``(T,) -> (T, D1 + D2 + ...)``."""

    parts: tuple[Trajectory, ...]

    def __call__(self, t_s: FloatArray) -> FloatArray:
        t = _times(t_s)
        return np.concatenate([part(t) for part in self.parts], axis=1)


@dataclass(frozen=True, eq=False)
class Pulses:
    """A base trajectory eased towards fixed poses for a while, one pose at a time.

    Pulse e ramps in over ``[times_s[e, 0], times_s[e, 1]]``, holds ``poses[e]`` until
    ``times_s[e, 2]`` and ramps out by ``times_s[e, 3]``, with quintic ramps (C²). The result is
    a convex combination of the base and the pose, so it stays inside their range.

    Attributes
    ----------
    base : Trajectory
        (T,) -> (T, D).
    times_s : ndarray, shape (E, 4), s
        Ramp-in start, hold start, hold end, ramp-out end of each pulse; pulses do not overlap.
    poses : ndarray, shape (E, D)
    """

    base: Trajectory
    times_s: FloatArray
    poses: FloatArray

    def __post_init__(self) -> None:
        times = np.asarray(self.times_s, dtype=np.float64).reshape(-1, 4)
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[0] != times.shape[0]:
            raise ShapeError(f"poses must have shape ({times.shape[0]}, D), got {poses.shape}")
        if np.any(np.diff(times, axis=1) <= 0) or np.any(times[1:, 0] < times[:-1, 3]):
            raise ValueError("pulse times must increase within and between pulses")
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "poses", poses)

    def weights(self, t_s: FloatArray) -> FloatArray:
        """Weight of each pulse's pose, shape (T, E), in [0, 1], at most one non-zero per row."""
        t = _times(t_s)[:, None]
        a, b, c, d = (self.times_s[None, :, k] for k in range(4))
        return smootherstep((t - a) / (b - a)) * (1.0 - smootherstep((t - c) / (d - c)))

    def __call__(self, t_s: FloatArray) -> FloatArray:
        t = _times(t_s)
        w = self.weights(t)
        base = self.base(t)
        return base * (1.0 - w.sum(axis=1, keepdims=True)) + w @ self.poses


@dataclass(frozen=True, eq=False)
class Crossfade:
    """Sequence of trajectories joined by quintic cross-fades.

    Segment 0 is used until ``fades_s[0, 0]``, blended into segment 1 over
    ``[fades_s[0, 0], fades_s[0, 1]]``, and so on. A blend is a convex combination, so joint
    angles stay inside the range of the two segments; each segment is only evaluated where its
    weight is non-zero.

    Attributes
    ----------
    segments : tuple of Trajectory
        n trajectories of the same width.
    fades_s : ndarray, shape (n - 1, 2)
        Start and end of each cross-fade, s, non-overlapping and increasing.
    """

    segments: tuple[Trajectory, ...]
    fades_s: FloatArray

    def __post_init__(self) -> None:
        fades = np.asarray(self.fades_s, dtype=np.float64).reshape(-1, 2)
        if fades.shape[0] != len(self.segments) - 1:
            raise ShapeError(
                f"{len(self.segments)} segments need {len(self.segments) - 1} fades, "
                f"got {fades.shape[0]}"
            )
        flat = fades.ravel()
        if np.any(fades[:, 1] <= fades[:, 0]) or np.any(np.diff(flat) < 0):
            raise ValueError("fades_s must be increasing, non-overlapping intervals")
        object.__setattr__(self, "fades_s", fades)

    def weights(self, t_s: FloatArray) -> FloatArray:
        """Blend weight of each segment.

        Parameters
        ----------
        t_s : ndarray, shape (T,), s

        Returns
        -------
        ndarray, shape (T, n), non-negative, rows sum to 1
        """
        t = _times(t_s)
        rise = [
            smootherstep((t - a) / (b - a)) for a, b in self.fades_s
        ]  # weight of the later segment in each fade
        n = len(self.segments)
        w = np.ones((t.shape[0], n))
        for i in range(n):
            if i > 0:
                w[:, i] *= rise[i - 1]
            if i < n - 1:
                w[:, i] *= 1.0 - rise[i]
        return w

    def __call__(self, t_s: FloatArray) -> FloatArray:
        t = _times(t_s)
        if t.shape[0] == 0:
            return self.segments[0](t)
        w = self.weights(t)
        out: FloatArray | None = None
        for i, segment in enumerate(self.segments):
            mask = w[:, i] > 0.0
            if not np.any(mask):
                continue
            values = segment(t[mask])
            if out is None:
                out = np.zeros((t.shape[0], values.shape[1]))
            out[mask] += w[mask, i, None] * values
        assert out is not None  # every time has a segment with positive weight
        return out


def wrist_rotation(flexion: ArrayLike, deviation: ArrayLike) -> FloatArray:
    """Hand relative to forearm, ``R_Bf_H = Rz(flexion) @ Rx(deviation)``.

    At a neutral wrist the hand frame H equals the forearm frame (x dorsal, y distal, z radial).
    Positive ``flexion`` turns the fingers (+y) towards the palm (-x); positive ``deviation``
    turns them towards the thumb side (+z), i.e. radial deviation.

    Parameters
    ----------
    flexion, deviation : array_like, shape (...), rad

    Returns
    -------
    ndarray, shape (..., 3, 3)
    """
    return rotation_z(flexion) @ rotation_x(deviation)


@dataclass(frozen=True)
class OccluderState:
    """A box-shaped object (e.g. a book) in the scene, per sample.

    Attributes
    ----------
    centre_G : ndarray, shape (T, 3), m
        Box centre in G.
    R_G_O : ndarray, shape (T, 3, 3)
        Box axes to G; the box spans ``±half_extents`` along its own x, y, z.
    half_extents : ndarray, shape (3,), m
    active : ndarray, shape (T,), bool
        Whether the object is in the scene; the pose of an inactive object is meaningless.
    """

    centre_G: FloatArray
    R_G_O: FloatArray
    half_extents: FloatArray
    active: NDArray[np.bool_]


@dataclass(frozen=True)
class BoardState:
    """The AprilTag board with its IMU (frame Sp), per sample.

    Attributes
    ----------
    R_G_Sp : ndarray, shape (T, 3, 3)
        Board frame to G.
    p_G_Sp : ndarray, shape (T, 3), m
        Origin of the board frame in G.
    active : ndarray, shape (T,), bool
        Whether the board is held up; the pose of an inactive board is meaningless.
    """

    R_G_Sp: FloatArray
    p_G_Sp: FloatArray
    active: NDArray[np.bool_]


@dataclass(frozen=True)
class MotionState:
    """True state of the simulated subject and scene at T times (docs/conventions.md).

    Attributes
    ----------
    t_s : ndarray, shape (T,), s
    phase : ndarray, shape (T,), int8
        :class:`Phase` values.
    body_angles : ndarray, shape (T, 10), rad
        Joint angles in :data:`BODY_ANGLE_NAMES` order.
    hand_angles : ndarray, shape (T, 21), rad
        Hand angles in ``ANGLE_NAMES`` order, inside ``ANGLE_LIMITS``.
    R_G_Bt, R_G_Bh, R_G_Bu, R_G_Bf : ndarray, shape (T, 3, 3)
        Trunk (static), head, upper-arm and forearm frames to G.
    R_Bf_H : ndarray, shape (T, 3, 3)
        Hand frame to forearm frame (the wrist joint).
    R_G_Sc : ndarray, shape (T, 3, 3)
        Camera frame to G (``R_G_Bh @ R_Bh_Sc``).
    p_G_A : ndarray, shape (T, 3), m
        Camera centre A in G; the trunk stands still, the head turns about the neck C.
    p_G_wrist : ndarray, shape (T, 3), m
        Wrist G (skeleton point G = origin of the hand frame H) in G.
    occluder : OccluderState
    board : BoardState
    """

    t_s: FloatArray
    phase: NDArray[np.int8]
    body_angles: FloatArray
    hand_angles: FloatArray
    R_G_Bt: FloatArray
    R_G_Bh: FloatArray
    R_G_Bu: FloatArray
    R_G_Bf: FloatArray
    R_Bf_H: FloatArray
    R_G_Sc: FloatArray
    p_G_A: FloatArray
    p_G_wrist: FloatArray
    occluder: OccluderState
    board: BoardState

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def __getitem__(
        self, index: int | slice | NDArray[np.integer] | NDArray[np.bool_]
    ) -> MotionState:
        """The state at a subset of the samples (an int keeps a length-1 leading axis)."""
        idx: slice | NDArray[np.integer] | NDArray[np.bool_]
        if isinstance(index, (int, np.integer)):
            i = int(index) % len(self)
            idx = slice(i, i + 1)
        else:
            idx = index
        return MotionState(
            t_s=self.t_s[idx],
            phase=self.phase[idx],
            body_angles=self.body_angles[idx],
            hand_angles=self.hand_angles[idx],
            R_G_Bt=self.R_G_Bt[idx],
            R_G_Bh=self.R_G_Bh[idx],
            R_G_Bu=self.R_G_Bu[idx],
            R_G_Bf=self.R_G_Bf[idx],
            R_Bf_H=self.R_Bf_H[idx],
            R_G_Sc=self.R_G_Sc[idx],
            p_G_A=self.p_G_A[idx],
            p_G_wrist=self.p_G_wrist[idx],
            occluder=OccluderState(
                centre_G=self.occluder.centre_G[idx],
                R_G_O=self.occluder.R_G_O[idx],
                half_extents=self.occluder.half_extents,
                active=self.occluder.active[idx],
            ),
            board=BoardState(
                R_G_Sp=self.board.R_G_Sp[idx],
                p_G_Sp=self.board.p_G_Sp[idx],
                active=self.board.active[idx],
            ),
        )

    @property
    def R_G_H(self) -> FloatArray:
        """Hand frame to G, shape (T, 3, 3)."""
        return self.R_G_Bf @ self.R_Bf_H

    def to_camera(self, p_G: ArrayLike) -> FloatArray:
        """Express points given in G in the camera frame Sc at each sample.

        Parameters
        ----------
        p_G : array_like, shape (T, N, 3) or (T, 3), m

        Returns
        -------
        ndarray, same shape, m
        """
        p = np.asarray(p_G, dtype=np.float64)
        squeeze = p.ndim == 2
        if squeeze:
            p = p[:, None, :]
        if p.ndim != 3 or p.shape[0] != len(self) or p.shape[2] != 3:
            raise ShapeError(f"p_G must have shape ({len(self)}, N, 3) or ({len(self)}, 3)")
        rel = p - self.p_G_A[:, None, :]
        out = np.einsum("tji,tnj->tni", self.R_G_Sc, rel)  # R_Sc_G = R_G_Sc^T
        return out[:, 0, :] if squeeze else out

    def hand_joints_G(self, shape: HandShape) -> FloatArray:
        """The 23 hand joints (H_D) in G.

        Parameters
        ----------
        shape : HandShape
            The subject's hand geometry.

        Returns
        -------
        ndarray, shape (T, 23, 3), m
        """
        p_H = forward_kinematics(self.hand_angles, shape)
        return self.p_G_wrist[:, None, :] + np.einsum("tij,tnj->tni", self.R_G_H, p_H)


def in_view(
    p_Sc: ArrayLike,
    intrinsics: CameraIntrinsics,
    *,
    z_range_m: tuple[float, float] = (0.25, 0.8),
    margin_px: float = 0.0,
) -> NDArray[np.bool_]:
    """Whether camera-frame points project inside the image within a depth range.

    Parameters
    ----------
    p_Sc : array_like, shape (..., 3), m
        Points in the camera frame Sc.
    intrinsics : CameraIntrinsics
    z_range_m : (float, float)
        Accepted depth along the optical axis, m.
    margin_px : float
        Required distance from the image border, px.

    Returns
    -------
    ndarray, shape (...), bool
    """
    p = np.asarray(p_Sc, dtype=np.float64)
    z = p[..., 2]
    return intrinsics.in_view(p, margin_px=margin_px) & (z >= z_range_m[0]) & (z <= z_range_m[1])


class OccluderPath(Protocol):
    """Pose of an occluding object, given the body's camera and wrist at the same times."""

    half_extents: FloatArray

    def __call__(
        self, t_s: FloatArray, p_G_A: FloatArray, p_G_wrist: FloatArray, R_G_Sc: FloatArray
    ) -> OccluderState: ...


class BoardPath(Protocol):
    """Pose of the AprilTag board over time."""

    def __call__(self, t_s: FloatArray) -> BoardState: ...


_PARKED_OCCLUDER_HALF_EXTENTS = np.array([0.125, 0.10, 0.015])


@dataclass(frozen=True, eq=False)
class SightLineOccluder:
    """A box carried across the line of sight from the camera to the wrist.

    At each time the box sits on the segment camera A -> wrist at ``fraction`` of its length,
    shifted sideways by ``offset`` along a crossing direction that lies in the image plane at
    angle ``tilt`` from the camera's x axis (then made perpendicular to the sight line). Its
    thin axis (z) points along the sight line, its long axis (x) along the crossing direction.
    Anchoring the path to the sight line is what makes every pass really hide the hand however
    the head and arm move meanwhile; ``offset`` large enough puts it outside the image.

    Attributes
    ----------
    half_extents : ndarray, shape (3,), m
        Half size of the box along its x (crossing), y and z (sight line) axes.
    offset : Trajectory
        (T,) -> (T, 1), sideways offset from the sight line, m.
    fraction : Trajectory
        (T,) -> (T, 1), distance along the sight line as a fraction of camera-to-wrist.
    tilt : Trajectory
        (T,) -> (T, 1), angle of the crossing direction from the camera x axis, rad.
    windows_s : ndarray, shape (P, 2), s
        Start and end of each pass; the object is active inside them.
    """

    half_extents: FloatArray
    offset: Trajectory
    fraction: Trajectory
    tilt: Trajectory
    windows_s: FloatArray

    def __call__(
        self, t_s: FloatArray, p_G_A: FloatArray, p_G_wrist: FloatArray, R_G_Sc: FloatArray
    ) -> OccluderState:
        t = _times(t_s)
        sight = p_G_wrist - p_G_A
        dist = np.linalg.norm(sight, axis=1, keepdims=True)
        u = sight / np.maximum(dist, 1e-9)
        angle = self.tilt(t)
        crossing = np.cos(angle) * R_G_Sc[:, :, 0] + np.sin(angle) * R_G_Sc[:, :, 1]
        e = crossing - np.sum(crossing * u, axis=1, keepdims=True) * u
        e = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-9)
        v = np.cross(u, e)
        centre = p_G_A + self.fraction(t) * dist * u + self.offset(t) * e
        windows = np.asarray(self.windows_s, dtype=np.float64).reshape(-1, 2)
        active = np.any(
            (t[:, None] >= windows[None, :, 0]) & (t[:, None] <= windows[None, :, 1]), axis=1
        )
        return OccluderState(
            centre_G=centre,
            R_G_O=np.stack([e, v, u], axis=-1),
            half_extents=np.asarray(self.half_extents, dtype=np.float64).copy(),
            active=active,
        )


@dataclass(frozen=True, eq=False)
class HeldBoard:
    """The AprilTag board moved by hand: a 6-DoF path about a reference orientation.

    Attributes
    ----------
    R_G_ref : ndarray, shape (3, 3)
        Reference orientation in G (the board facing the camera at the nominal head pose).
    path : Trajectory
        (T,) -> (T, 6): rotation vector of ``R_ref_Sp`` (rad, norm < pi) and the board centre
        in G (m).
    centre_Sp : ndarray, shape (3,), m
        The board centre in the board frame Sp (where the path's position refers to).
    active_s : (float, float)
        When the board is held up, s.
    """

    R_G_ref: FloatArray
    path: Trajectory
    centre_Sp: FloatArray
    active_s: tuple[float, float]

    def __call__(self, t_s: FloatArray) -> BoardState:

        t = _times(t_s)
        values = self.path(t)
        R_ref_Sp = rotation_from_rotvec(values[:, :3])
        R_G_Sp = np.asarray(self.R_G_ref, dtype=np.float64) @ R_ref_Sp
        p_G_Sp = values[:, 3:] - R_G_Sp @ np.asarray(self.centre_Sp, dtype=np.float64)
        active = (t >= self.active_s[0]) & (t <= self.active_s[1])
        return BoardState(R_G_Sp=R_G_Sp, p_G_Sp=p_G_Sp, active=active)


@dataclass(frozen=True, eq=False)
class Motion:
    """A simulated take's motion: evaluate it at any times with :meth:`at`.

    Attributes
    ----------
    scenario : str
        Name of the scenario script that built it.
    subject : Subject
        Whose body moves (segment lengths, trunk orientation, camera mount).
    duration_s : float
        Length of the take, s; the motion is defined (and stays smooth) beyond it.
    seed : int
        Seed of the scenario script.
    channels : Trajectory
        Joint-space trajectory, (T,) -> (T, 31) in :data:`CHANNEL_NAMES` order, rad.
    phases : tuple of PhaseWindow
        Consecutive labelled windows covering ``[0, duration_s)``.
    p_G_C : ndarray, shape (3,), m
        Neck joint C in G (the trunk does not move).
    occluder : OccluderPath or None
    board : BoardPath or None
    finger_source : str
        Where the finger motion comes from: ``"library"`` (the built-in hand-motion library)
        or ``"icvl"`` (real ICVL trajectories).
    """

    scenario: str
    subject: Subject
    duration_s: float
    seed: int
    channels: Trajectory
    phases: tuple[PhaseWindow, ...]
    p_G_C: FloatArray
    occluder: OccluderPath | None = None
    board: BoardPath | None = None
    finger_source: str = "library"
    _phase_starts: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.phases:
            raise ValueError("a motion needs at least one phase window")
        starts = np.array([w.start_s for w in self.phases])
        object.__setattr__(self, "_phase_starts", starts)

    def phase_at(self, t_s: ArrayLike) -> NDArray[np.int8]:
        """Phase label at each time (the first/last window's label outside the take).

        Parameters
        ----------
        t_s : array_like, shape (T,), s

        Returns
        -------
        ndarray, shape (T,), int8 :class:`Phase` values
        """
        t = _times(t_s)
        k = np.clip(np.searchsorted(self._phase_starts, t, side="right") - 1, 0, None)
        labels = np.array([int(w.phase) for w in self.phases], dtype=np.int8)
        return labels[k]

    def windows(self, phase: Phase) -> list[PhaseWindow]:
        """The windows labelled ``phase``, in time order."""
        return [w for w in self.phases if w.phase == phase]

    def sample_times(self, rate_hz: float) -> FloatArray:
        """Uniform sample times ``k / rate_hz`` covering ``[0, duration_s)``.

        Returns
        -------
        ndarray, shape (T,), s
        """
        n = int(np.ceil(self.duration_s * rate_hz - 1e-9))
        return np.arange(n, dtype=np.float64) / rate_hz

    def at(self, t_s: ArrayLike) -> MotionState:
        """Evaluate the motion.

        Parameters
        ----------
        t_s : array_like, shape (T,), s
            Any times (need not be sorted or uniform); sample i of the result depends only
            on ``t_s[i]``.

        Returns
        -------
        MotionState
        """
        t = _times(t_s)
        n = t.shape[0]
        q = self.channels(t)
        body = q[:, BODY_SLICE]
        hand = q[:, HAND_SLICE]
        yaw, pitch, roll, sh_flex, sh_abd, sh_rot, el_flex, pron, wr_flex, wr_dev = body.T

        R_G_Bt = np.broadcast_to(np.asarray(self.subject.R_G_Bt, dtype=np.float64), (n, 3, 3))
        R_G_Bh = R_G_Bt @ head_rotation(yaw, pitch, roll)
        R_G_Bu = R_G_Bt @ upper_arm_rotation(sh_flex, sh_abd, sh_rot)
        R_G_Bf = R_G_Bu @ elbow_rotation(el_flex, pron)
        R_Bf_H = wrist_rotation(wr_flex, wr_dev)
        R_G_Sc = R_G_Bh @ np.asarray(self.subject.R_Bh_Sc, dtype=np.float64)

        vec = segment_vectors(self.subject.segments)
        p_G_A = self.p_G_C[None, :] - R_G_Bh @ vec.AC_Bh
        p_G_wrist = (
            self.p_G_C[None, :] + R_G_Bt @ vec.CE_Bt + R_G_Bu @ vec.EF_Bu + R_G_Bf @ vec.FG_Bf
        )

        if self.occluder is not None:
            occluder = self.occluder(t, p_G_A, p_G_wrist, R_G_Sc)
        else:
            occluder = OccluderState(
                centre_G=np.zeros((n, 3)),
                R_G_O=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
                half_extents=_PARKED_OCCLUDER_HALF_EXTENTS.copy(),
                active=np.zeros(n, dtype=bool),
            )
        if self.board is not None:
            board = self.board(t)
        else:
            board = BoardState(
                R_G_Sp=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
                p_G_Sp=np.zeros((n, 3)),
                active=np.zeros(n, dtype=bool),
            )
        return MotionState(
            t_s=t,
            phase=self.phase_at(t),
            body_angles=np.ascontiguousarray(body),
            hand_angles=np.ascontiguousarray(hand),
            R_G_Bt=np.ascontiguousarray(R_G_Bt),
            R_G_Bh=R_G_Bh,
            R_G_Bu=R_G_Bu,
            R_G_Bf=R_G_Bf,
            R_Bf_H=R_Bf_H,
            R_G_Sc=R_G_Sc,
            p_G_A=p_G_A,
            p_G_wrist=p_G_wrist,
            occluder=occluder,
            board=board,
        )


def make_motion(
    scenario: str,
    subject: Subject,
    duration_s: float,
    seed: int,
    **options: Any,
) -> Motion:
    """Build the motion of one simulated take; see :func:`handctl.sim.scenarios.make_motion`.

    The scenario scripts live in :mod:`handctl.sim.scenarios` (they need this module's
    primitives, hence the late import).
    """
    from handctl.sim.scenarios import make_motion as build

    return build(scenario, subject, duration_s, seed, **options)


__all__: Sequence[str] = (
    "BODY_ANGLE_NAMES",
    "CHANNEL_NAMES",
    "N_BODY_ANGLES",
    "N_CHANNELS",
    "BoardPath",
    "BoardState",
    "Concat",
    "Constant",
    "Crossfade",
    "HeldBoard",
    "Motion",
    "MotionState",
    "MoveHold",
    "OccluderPath",
    "OccluderState",
    "Phase",
    "PhaseWindow",
    "Pulses",
    "SightLineOccluder",
    "Sum",
    "SumOfSines",
    "Trajectory",
    "UniformBSpline",
    "in_view",
    "smootherstep",
    "wrist_rotation",
)
