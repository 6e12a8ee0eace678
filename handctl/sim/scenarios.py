"""Scenario scripts of the simulated rig: what the subject does during a take, phase by phase.

Each script turns a subject, a take duration and a seed into a :class:`~handctl.sim.motion.Motion`
built only from the C² primitives of :mod:`handctl.sim.motion`:

``npose``
    The whole take in the N-pose (Fig. 7b) with the subject's natural deviation, sway and tremor.
``free``
    Free head, arm and finger motion with the hand in front of the chest, in the camera's view.
``occlusion``
    Like ``free``, while a book-sized box passes between the camera and the hand every few seconds.
``apriltag``
    The subject holds the AprilTag board (with its IMU) 0.3-0.7 m in front of the camera and turns
    it through varied orientations (up to 40°), showing a new still view about every 2 s, and
    turns and nods the head (±12° yaw and roll, ±10° pitch) to a new pose for each view.
``protocol``
    N-pose hold -> free motion with fists and self-occluding poses -> occluder passes -> the hand
    leaves the field of view -> back in view; phase lengths scale with the take duration.

Arm poses are placed by inverse kinematics: a wrist target is drawn inside the camera's view at
the head pose of that moment, and the shoulder and elbow angles that reach it are solved for
with the skeleton's forward kinematics. The keyframes are then joined by B-splines or eased
move-and-hold profiles. Finger motion comes from the built-in hand-motion library
(:mod:`handctl.sim.hand_motion`: everyday sequences, taxonomy grasps, synergies, per-subject
style) unless ``fingers="icvl:DIR"`` asks for real ICVL trajectories (held-out real motion);
both get fist and self-occluding poses mixed in.
"""

from __future__ import annotations

import functools
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from handctl.body.hand import ANGLE_LIMITS, N_ANGLES
from handctl.body.skeleton import (
    elbow_rotation,
    head_rotation,
    segment_vectors,
    upper_arm_rotation,
)
from handctl.errors import ConfigError
from handctl.geometry.rotations import rotation_angle, rotation_from_rotvec, rotvec_from_rotation
from handctl.sim.hand_motion import FingerSpec, HandMotionStyle, library_track
from handctl.sim.hand_postures import HAND_LIMITS, HAND_POSES, SELF_OCCLUDING_POSES
from handctl.sim.motion import (
    N_BODY_ANGLES,
    Concat,
    Constant,
    Crossfade,
    HeldBoard,
    Motion,
    MoveHold,
    Phase,
    PhaseWindow,
    Pulses,
    SightLineOccluder,
    Sum,
    SumOfSines,
    Trajectory,
    UniformBSpline,
    in_view,
    wrist_rotation,
)

if TYPE_CHECKING:
    from handctl.geometry.camera import CameraIntrinsics
    from handctl.sim.apriltag_board import AprilTagBoard
    from handctl.sim.subject import Subject

FloatArray = NDArray[np.float64]

# Depth range in which the hand counts as "in view" (the brief of the simulated camera).
IN_VIEW_Z_M: tuple[float, float] = (0.25, 0.8)

# ---------------------------------------------------------------------------------------------
# Arm inverse kinematics
# ---------------------------------------------------------------------------------------------

# Shoulder flexion, abduction, internal rotation, elbow flexion (rad): the range the IK may use
# (a comfortable subset of the anatomical range) and the posture it prefers among the many arm
# poses that reach one wrist position (the elbow hangs low and a little out to the side).
_ARM_LOWER = np.array([-0.5, -0.4, -0.6, 0.05])
_ARM_UPPER = np.array([2.0, 1.6, 1.4, 2.45])
_ARM_PREFERRED = np.array([0.45, 0.25, 0.45, 1.5])
# Residual weights: 1 per 5 mm of wrist error, 0.05 per rad off the preferred posture, so the
# posture only decides among poses that reach the target to well under a millimetre.
_IK_POSITION_SCALE_M = 0.005
_IK_POSTURE_WEIGHT = 0.05
_IK_TOLERANCE_M = 0.01
# The torso as a box about the trunk's mid-plane (trunk frame: x lateral, z forward), m; the
# simulated depth scene draws the chest about this size.
_TORSO_HALF_WIDTH_M = 0.17
_CHEST_DEPTH_M = 0.11


class _Kinematics:
    """One subject's skeleton in the trunk frame, relative to the neck joint C (for scripting)."""

    def __init__(self, subject: Subject, intrinsics: CameraIntrinsics) -> None:
        self.subject = subject
        self.intrinsics = intrinsics
        self.vec = segment_vectors(subject.segments)
        self.R_Bh_Sc = np.asarray(subject.R_Bh_Sc, dtype=np.float64)
        self.hand_length_m = float(subject.hand.hand_length_m)

    def camera_in_trunk(self, head: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(R_Bt_Sc (..., 3, 3), p_Bt_A (..., 3))`` for head angles (..., 3); p relative to C."""
        R_Bt_Bh = head_rotation(head[..., 0], head[..., 1], head[..., 2])
        return R_Bt_Bh @ self.R_Bh_Sc, -(R_Bt_Bh @ self.vec.AC_Bh)

    def to_camera(self, head: FloatArray, p_Bt: FloatArray) -> FloatArray:
        """Trunk-frame points (N, 3) (relative to C) into the camera frame at one head pose."""
        R_Bt_Sc, p_A = self.camera_in_trunk(head)
        return (np.asarray(p_Bt) - p_A) @ R_Bt_Sc

    def from_camera(self, head: FloatArray, p_Sc: FloatArray) -> FloatArray:
        """Camera-frame points (..., 3) into the trunk frame (relative to C) at one head pose."""
        R_Bt_Sc, p_A = self.camera_in_trunk(head)
        return p_A + np.asarray(p_Sc) @ R_Bt_Sc.T

    def arm_points(self, arm: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Elbow, wrist and a mid-hand point (relative to C, trunk frame) for arm angles (..., 7).

        ``arm`` holds shoulder flexion, abduction, internal rotation, elbow flexion, forearm
        pronation, wrist flexion and wrist deviation; the first four alone fix the wrist.
        """
        arm = np.asarray(arm, dtype=np.float64)
        R_Bt_Bu = upper_arm_rotation(arm[..., 0], arm[..., 1], arm[..., 2])
        pron = arm[..., 4] if arm.shape[-1] > 4 else np.zeros(arm.shape[:-1])
        R_Bt_Bf = R_Bt_Bu @ elbow_rotation(arm[..., 3], pron)
        vec = self.vec
        elbow = vec.CE_Bt + R_Bt_Bu @ vec.EF_Bu
        wrist = elbow + R_Bt_Bf @ vec.FG_Bf
        if arm.shape[-1] > 6:
            R_Bt_H = R_Bt_Bf @ wrist_rotation(arm[..., 5], arm[..., 6])
        else:
            R_Bt_H = R_Bt_Bf
        mid_hand = wrist + R_Bt_H @ np.array([0.0, 0.6 * self.hand_length_m, 0.0])
        return elbow, wrist, mid_hand

    def solve_arm(
        self, target_Bt: FloatArray, initial: FloatArray | None = None
    ) -> tuple[FloatArray, float]:
        """Shoulder and elbow angles (4,) that put the wrist at ``target_Bt`` (relative to C).

        Returns the angles and the remaining wrist error in metres. Among the poses that reach
        the target the one closest to a relaxed posture wins (small posture term).
        """
        from scipy.optimize import least_squares

        target = np.asarray(target_Bt, dtype=np.float64)
        x0 = np.clip(
            _ARM_PREFERRED if initial is None else np.asarray(initial, dtype=np.float64)[:4],
            _ARM_LOWER + 1e-6,
            _ARM_UPPER - 1e-6,
        )
        eye4 = np.eye(4)
        step = 1e-6

        def residual_batch(xs: FloatArray) -> FloatArray:
            _, wrist, _ = self.arm_points(xs)
            pos = (wrist - target) / _IK_POSITION_SCALE_M
            return np.concatenate([pos, _IK_POSTURE_WEIGHT * (xs - _ARM_PREFERRED)], axis=-1)

        def fun(x: FloatArray) -> FloatArray:
            return residual_batch(x[None])[0]

        def jac(x: FloatArray) -> FloatArray:
            # One vectorised call for all forward differences.
            r = residual_batch(np.concatenate([x[None], x[None] + step * eye4]))
            return ((r[1:] - r[0]) / step).T

        sol = least_squares(fun, x0, jac=jac, bounds=(_ARM_LOWER, _ARM_UPPER), xtol=1e-10)
        _, wrist, _ = self.arm_points(sol.x)
        return sol.x, float(np.linalg.norm(wrist - target))

    def look_at(self, target_Bt: FloatArray, roll: float = 0.0) -> FloatArray:
        """Head angles (yaw, pitch, roll) that put ``target_Bt`` on the camera's optical axis."""
        from scipy.optimize import least_squares

        def fun(yp: FloatArray) -> FloatArray:
            p = self.to_camera(np.array([yp[0], yp[1], roll]), target_Bt[None])[0]
            return p[:2] / max(p[2], 1e-3)

        sol = least_squares(fun, np.array([0.0, 0.3]), bounds=([-1.2, -0.6], [1.2, 1.2]))
        return np.array([sol.x[0], sol.x[1], roll])

    def arm_in_view(self, head: FloatArray, arm: FloatArray, margin_px: float) -> bool:
        """Whether wrist and mid-hand are in view at depth ``IN_VIEW_Z_M`` for one pose."""
        _, wrist, mid = self.arm_points(arm)
        p = self.to_camera(head, np.stack([wrist, mid]))
        return bool(np.all(in_view(p, self.intrinsics, z_range_m=IN_VIEW_Z_M, margin_px=margin_px)))

    def arm_plausible(self, arm: FloatArray) -> bool:
        """Reject poses that would put the hand or the elbow into the torso."""
        elbow, wrist, mid = self.arm_points(arm)
        elbow_inside = abs(elbow[0]) < _TORSO_HALF_WIDTH_M and elbow[2] < _CHEST_DEPTH_M + 0.03
        hand_clear = wrist[2] > _CHEST_DEPTH_M + 0.07 and mid[2] > _CHEST_DEPTH_M + 0.07
        return bool(hand_clear and not elbow_inside)


# ---------------------------------------------------------------------------------------------
# Hand poses
# ---------------------------------------------------------------------------------------------


def _squeeze_into_margin(angles: FloatArray) -> FloatArray:
    """Map angles inside ANGLE_LIMITS affinely into the margin-shrunk limits (keeps smoothness)."""
    lo, hi = ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1]
    clipped = np.clip(angles, lo, hi)
    inner_lo, inner_hi = HAND_LIMITS[:, 0], HAND_LIMITS[:, 1]
    return inner_lo + (clipped - lo) * (inner_hi - inner_lo) / (hi - lo)


@dataclass(frozen=True)
class _FingerSource:
    """Real finger trajectories (ICVL), each (T, 21) rad after :func:`smooth_finger_frames`,
    and their frame rate in Hz."""

    sequences: tuple[FloatArray, ...]
    fps: float


def _load_icvl(fingers: FingerSpec) -> _FingerSource | None:
    """The ICVL trajectories ``fingers`` asks for (None for the motion library)."""
    if fingers.source != "icvl" or fingers.icvl_dir is None:
        return None
    path = Path(fingers.icvl_dir).resolve()
    if not path.is_dir():
        raise ConfigError(f"sim.fingers: ICVL folder {path} does not exist")
    return _read_icvl(str(path))


@functools.lru_cache(maxsize=4)
def _read_icvl(path: str) -> _FingerSource:
    # Converting the labels to angles fits every frame; do it once per folder and process.
    from handctl.sim import icvl

    seqs = icvl.icvl_sequences(path)
    ordered = tuple(smooth_finger_frames(seqs[name]) for name in sorted(seqs))
    for seq in ordered:
        seq.setflags(write=False)
    return _FingerSource(sequences=ordered, fps=float(icvl.ICVL_FRAME_RATE_HZ))


# The per-frame angle fits of the ICVL labels jitter by up to ~0.3 rad frame to frame (PIP and
# DIP most); a Gaussian of 2.5 frames (83 ms at 30 Hz) leaves the slower real finger motion.
_ICVL_SMOOTHING_FRAMES = 2.5


def smooth_finger_frames(
    frames: FloatArray, sigma_frames: float = _ICVL_SMOOTHING_FRAMES
) -> FloatArray:
    """The finger poses a motion follows for ICVL frames (T, 21) rad: moved a hair inside the
    angle limits and smoothed along time with a Gaussian (non-negative weights, so it stays
    inside the range)."""
    from scipy.ndimage import gaussian_filter1d

    inside = _squeeze_into_margin(np.asarray(frames, dtype=np.float64))
    return np.asarray(gaussian_filter1d(inside, sigma_frames, axis=0, mode="nearest"))


def _icvl_track(src: _FingerSource, rng: np.random.Generator, t0: float, t1: float) -> Trajectory:
    """Real finger motion: random ICVL excerpts played at 0.8-1.2x speed, cross-faded."""
    fade = 0.8
    segments: list[Trajectory] = []
    fades: list[tuple[float, float]] = []
    start = t0 - 1.0
    while True:
        length = float(rng.uniform(6.0, 10.0))
        seq = src.sequences[int(rng.integers(len(src.sequences)))]
        step = 1.0 / (src.fps * float(rng.uniform(0.8, 1.2)))
        needed = int(np.ceil((length + fade) / step)) + 4
        first = int(rng.integers(0, max(1, seq.shape[0] - needed)))
        frames = seq[first : first + needed]
        segments.append(UniformBSpline(start - step, step, frames))
        end = start + length
        if end >= t1 + 1.0:
            break
        fades.append((end - fade, end))
        start = end - fade
    if len(segments) == 1:
        return segments[0]
    return Crossfade(tuple(segments), np.array(fades))


def _pose_events(
    rng: np.random.Generator, windows: list[tuple[float, float]]
) -> tuple[FloatArray, FloatArray]:
    """Fist and self-occluding pulses inside ``windows``: the first of every window is a fist."""
    times: list[list[float]] = []
    poses: list[FloatArray] = []
    for w0, w1 in windows:
        t = w0 + float(rng.uniform(0.3, 1.0))
        first = True
        while True:
            ramp = float(rng.uniform(0.35, 0.5))
            hold = float(rng.uniform(0.5, 1.0))
            if t + 2 * ramp + hold > w1 - 0.1:
                break
            name = "fist" if first else str(rng.choice(SELF_OCCLUDING_POSES))
            first = False
            times.append([t, t + ramp, t + ramp + hold, t + 2 * ramp + hold])
            poses.append(HAND_POSES[name])
            t += 2 * ramp + hold + float(rng.uniform(2.0, 4.0))
    if not times:
        return np.zeros((0, 4)), np.zeros((0, N_ANGLES))
    return np.array(times), np.array(poses)


def finger_motion(
    fingers: FingerSpec | str,
    subject: Subject,
    rng: np.random.Generator,
    t0: float,
    t1: float,
    event_windows: list[tuple[float, float]],
) -> Trajectory:
    """The finger script of the ``free`` phases: library or ICVL motion plus scripted pulses.

    Parameters
    ----------
    fingers : FingerSpec or str
        The ``sim.fingers`` setting (library, library:NAME,... or icvl:DIR).
    subject : Subject
        Whose hand moves (the library's style derives from the subject's seed).
    rng : numpy.random.Generator
    t0, t1 : float
        Time span to cover, s.
    event_windows : list of (float, float)
        Windows that get a fist first, then self-occluding poses every few seconds, s.

    Returns
    -------
    Trajectory
        (T,) -> (T, 21) hand angles, rad, inside ``ANGLE_LIMITS``.
    """
    spec = fingers if isinstance(fingers, FingerSpec) else FingerSpec.parse(fingers)
    icvl = _load_icvl(spec)
    if icvl is not None:
        base = _icvl_track(icvl, rng, t0, t1)
    else:
        style = HandMotionStyle.for_subject(subject.seed)
        base = library_track(rng, t0, t1, style, spec.sequences)
    times, poses = _pose_events(rng, event_windows)
    if times.shape[0] == 0:
        return base
    return Pulses(base, times, poses)


def _relaxed_hand(rng: np.random.Generator) -> Trajectory:
    """A still, relaxed hand with slight slow finger sway (N-pose)."""
    sway = SumOfSines.random(rng, np.full(N_ANGLES, 0.01), (0.1, 0.4))
    return Sum((Constant(HAND_POSES["relaxed"]), sway))


# ---------------------------------------------------------------------------------------------
# Body motion generators (10 body channels)
# ---------------------------------------------------------------------------------------------

# Natural stance sway and physiological tremor on top of the N-pose, rad per body channel.
_SWAY_RAD = np.array([0.004, 0.004, 0.003, 0.004, 0.004, 0.004, 0.003, 0.006, 0.005, 0.004])
_TREMOR_RAD = np.full(N_BODY_ANGLES, 0.0006)


def npose_body_angles(subject: Subject) -> FloatArray:
    """The subject's N-pose as body angles (10,) rad: zero plus the natural deviation.

    ``subject.npose_deviation`` gives the held orientation of the head, upper arm and forearm
    relative to the trunk as rotation vectors. The head and the upper arm have 3-DoF joints and
    get exactly that orientation; the elbow's two degrees of freedom (flexion, pronation) take
    the closest fit to the forearm's, which drops the forearm's small sideways (carrying-angle)
    component. The wrist stays neutral.
    """
    from scipy.optimize import least_squares

    dev = subject.npose_deviation

    def target(key: str) -> FloatArray:
        v = np.asarray(dev.get(key, np.zeros(3)), dtype=np.float64)
        return rotation_from_rotvec(v)

    def fit(build: Callable[[FloatArray], FloatArray], R: FloatArray, n: int) -> FloatArray:
        sol = least_squares(lambda x: (build(x) - R).ravel(), np.zeros(n), xtol=1e-12)
        return np.asarray(sol.x)

    q = np.zeros(N_BODY_ANGLES)
    q[0:3] = fit(lambda x: head_rotation(x[0], x[1], x[2]), target("head"), 3)
    q[3:6] = fit(lambda x: upper_arm_rotation(x[0], x[1], x[2]), target("upper_arm"), 3)
    R_Bu_Bf = upper_arm_rotation(q[3], q[4], q[5]).T @ target("forearm")
    q[6:8] = fit(lambda x: elbow_rotation(x[0], x[1]), R_Bu_Bf, 2)
    return q


def _npose_body(ctx: _Context, rng: np.random.Generator) -> Trajectory:
    sway = SumOfSines.random(rng, _SWAY_RAD, (0.1, 0.5))
    tremor = SumOfSines.random(rng, _TREMOR_RAD, (6.0, 11.0))
    return Sum((Constant(npose_body_angles(ctx.subject)), sway, tremor))


@dataclass(frozen=True)
class _FreeStyle:
    """How lively free motion is."""

    head_amp_rad: tuple[float, float, float] = (0.14, 0.09, 0.05)
    head_step_s: float = 1.3
    arm_step_s: float = 0.9
    depth_m: tuple[float, float] = (0.3, 0.6)
    box_fraction: float = 0.65
    pronation_rad: tuple[float, float] = (-0.2, 1.4)
    wrist_amp_rad: tuple[float, float] = (0.35, 0.15)


_LIVELY = _FreeStyle()
_CALM = _FreeStyle(
    head_amp_rad=(0.06, 0.05, 0.03),
    head_step_s=1.6,
    arm_step_s=1.3,
    depth_m=(0.4, 0.6),
    box_fraction=0.5,
)


def _home_pose(ctx: _Context) -> tuple[FloatArray, FloatArray]:
    """Head (3,) and arm (7,) of the hand resting in front of the chest, looked at."""
    arm = np.array([0.45, 0.2, 0.5, 1.6, 0.6, 0.0, 0.0])
    _, wrist, mid = ctx.kin.arm_points(arm)
    head = ctx.kin.look_at(0.5 * (wrist + mid))
    return head, arm


def _free_body(
    ctx: _Context, rng: np.random.Generator, t0: float, t1: float, style: _FreeStyle
) -> Trajectory:
    """Head wandering about the home pose; wrist targets drawn in view of the head's camera."""
    head_home, arm_home = _home_pose(ctx)
    h = style.head_step_s
    n_head = int(np.ceil((t1 - t0) / h)) + 5
    head_ctrl = head_home + rng.uniform(-1.0, 1.0, (n_head, 3)) * np.array(style.head_amp_rad)
    head = UniformBSpline(t0 - 2.0 * h, h, head_ctrl)

    ha = style.arm_step_s
    n_arm = int(np.ceil((t1 - t0) / ha)) + 5
    arm_t = t0 - 2.0 * ha + ha * np.arange(n_arm)
    heads = head(arm_t)
    intr = ctx.intrinsics
    half_w = style.box_fraction * intr.width / 2.0
    half_h = style.box_fraction * intr.height / 2.0
    arm_ctrl = np.zeros((n_arm, 7))
    previous = arm_home
    for k in range(n_arm):
        chosen = previous
        for _ in range(60):
            z = rng.uniform(*style.depth_m)
            u = intr.cx + rng.uniform(-half_w, half_w)
            v = intr.cy + rng.uniform(-half_h, half_h)
            p_Sc = np.array([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z])
            target = ctx.kin.from_camera(heads[k], p_Sc)
            shoulder_elbow, err = ctx.kin.solve_arm(target, previous)
            extra = np.array(
                [
                    rng.uniform(*style.pronation_rad),
                    rng.uniform(-1.0, 1.0) * style.wrist_amp_rad[0],
                    rng.uniform(-1.0, 1.0) * style.wrist_amp_rad[1],
                ]
            )
            candidate = np.concatenate([shoulder_elbow, extra])
            if (
                err < _IK_TOLERANCE_M
                and ctx.kin.arm_plausible(candidate)
                and ctx.kin.arm_in_view(heads[k], candidate, margin_px=10.0)
            ):
                chosen = candidate
                break
        arm_ctrl[k] = chosen
        previous = chosen
    arm = UniformBSpline(arm_t[0], ha, arm_ctrl)
    return Concat((head, arm))


def _out_of_view_body(
    ctx: _Context, rng: np.random.Generator, t0: float, t1: float, variant: str
) -> Trajectory:
    """The hand out of the camera's view: arm lowered, arm swung aside or head turned away."""
    _, arm_home = _home_pose(ctx)
    if variant == "lowered":
        head = np.array([0.0, -0.1, 0.0])
        arm = np.array([0.1, 0.12, 0.1, 0.3, 0.2, 0.0, 0.0])
    elif variant == "aside":
        head = np.array([-0.25, 0.0, 0.0])
        arm = np.array([0.15, 1.35, 0.0, 0.35, 0.3, 0.0, 0.0])
    elif variant == "head_away":
        head = np.array([-0.95, -0.15, 0.0])
        arm = arm_home
    else:
        raise ConfigError(f"unknown out-of-view variant {variant!r}")
    base = np.concatenate([head, arm])
    step = 0.8
    n = int(np.ceil((t1 - t0) / step)) + 5
    jitter = rng.uniform(-1.0, 1.0, (n, N_BODY_ANGLES)) * np.array(
        [0.05, 0.04, 0.03, 0.06, 0.06, 0.06, 0.08, 0.15, 0.1, 0.05]
    )
    return UniformBSpline(t0 - 2.0 * step, step, base + jitter)


_OUT_OF_VIEW_VARIANTS: tuple[str, ...] = ("lowered", "aside", "head_away")


@dataclass(frozen=True, eq=False)
class _Channels:
    """Body channels (10) and hand channels (21) side by side."""

    body: Trajectory
    hand: Trajectory

    def __call__(self, t_s: FloatArray) -> FloatArray:
        return np.concatenate([self.body(t_s), self.hand(t_s)], axis=1)


# ---------------------------------------------------------------------------------------------
# Context and checks
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Context:
    subject: Subject
    duration_s: float
    seed: int
    rng: np.random.Generator
    kin: _Kinematics
    intrinsics: CameraIntrinsics
    fingers: FingerSpec
    p_G_C: FloatArray
    board: AprilTagBoard | None

    def child_rng(self) -> np.random.Generator:
        """An independent generator for one part of the script (draw order stays stable)."""
        return np.random.default_rng(int(self.rng.integers(2**63)))

    def motion(
        self,
        scenario: str,
        body: Trajectory,
        hand: Trajectory,
        phases: list[PhaseWindow],
        occluder: SightLineOccluder | None = None,
        board: HeldBoard | None = None,
    ) -> Motion:
        return Motion(
            scenario=scenario,
            subject=self.subject,
            duration_s=self.duration_s,
            seed=self.seed,
            channels=_Channels(body, hand),
            phases=tuple(phases),
            p_G_C=self.p_G_C,
            occluder=occluder,
            board=board,
            finger_source=self.fingers.source,
        )


def neck_position_G(subject: Subject) -> FloatArray:
    """Where the neck joint C stands in G, shape (3,), m.

    G's origin is on the floor below C, at the neck height of :mod:`handctl.sim.subject`
    (midway between chin and shoulder heights).
    """
    from handctl.sim.subject import NECK_HEIGHT_RATIO

    return np.array([0.0, 0.0, NECK_HEIGHT_RATIO * float(subject.height_m)])


def _sample_grid(t0: float, t1: float, step: float = 0.05) -> FloatArray:
    n = max(2, int(np.ceil((t1 - t0) / step)) + 1)
    return np.linspace(t0, t1, n)


def _hand_out_of_view(motion: Motion, t: FloatArray, intrinsics: CameraIntrinsics) -> bool:
    state = motion.at(t)
    wrist = state.to_camera(state.p_G_wrist)
    joints = state.to_camera(state.hand_joints_G(motion.subject.hand))
    wrist_seen = intrinsics.in_view(wrist, margin_px=-20.0)
    joints_seen = intrinsics.in_view(joints).mean(axis=1)
    return bool(not np.any(wrist_seen) and np.all(joints_seen <= 0.2))


# ---------------------------------------------------------------------------------------------
# Occluder passes
# ---------------------------------------------------------------------------------------------

BOOK_HALF_EXTENTS_M = np.array([0.125, 0.10, 0.015])
"""A book of 0.25 x 0.20 x 0.03 m, the default occluder."""
BOOK_HALF_EXTENTS_M.setflags(write=False)


def _occluder_passes(
    rng: np.random.Generator,
    windows: list[tuple[float, float]],
    fx: float,
    width: int,
    slot_s: float = 1.6,
) -> SightLineOccluder:
    """Passes across the sight line: enter from one side, pause in front of the hand, leave.

    Each window is cut into slots of at least ``slot_s`` seconds, one pass (of at most 1.5 s)
    centred in each.
    """
    pass_windows: list[tuple[float, float]] = []
    off_t: list[float] = []
    off_v: list[float] = []
    off_h: list[float] = []
    frac_t: list[float] = []
    frac_h: list[float] = []
    frac_v: list[float] = []
    tilt_v: list[float] = []
    side = 1.0 if rng.uniform() < 0.5 else -1.0
    for w0, w1 in windows:
        n = max(1, int((w1 - w0) // slot_s))
        slot = (w1 - w0) / n
        for i in range(n):
            length = min(1.5, 0.9 * slot)
            start = w0 + i * slot + 0.5 * (slot - length)
            enter, pause = 0.3 * length, 0.4 * length
            fraction = float(rng.uniform(0.45, 0.65))
            # Far enough sideways to be outside the image: half the field of view at the
            # object's distance plus the book's half diagonal, for a sight line of <= 0.6 m.
            reach = fraction * 0.6 * (width / 2.0) / fx + 0.17
            pass_windows.append((start, start + length))
            off_t += [start, start + enter, start + length]
            # Paused a little off the sight line: it still hides the wrist, some fingers may
            # show past its edge (partial occlusion).
            pause_offset = float(rng.uniform(-0.09, 0.09))
            off_v += [side * reach, pause_offset, -side * reach]
            off_h += [0.0, pause, 0.0]
            frac_t.append(start)
            frac_h.append(length)
            frac_v.append(fraction)
            tilt_v.append(float(rng.uniform(-0.5, 0.5)))
            side = -side
    # Distance and crossing direction stay fixed during a pass and change between passes.
    frac_times, frac_hold = np.array(frac_t), np.array(frac_h)
    return SightLineOccluder(
        half_extents=BOOK_HALF_EXTENTS_M.copy(),
        offset=MoveHold(np.array(off_t), np.array(off_v)[:, None], np.array(off_h)),
        fraction=MoveHold(frac_times, np.array(frac_v)[:, None], frac_hold),
        tilt=MoveHold(frac_times, np.array(tilt_v)[:, None], frac_hold),
        windows_s=np.array(pass_windows),
    )


# ---------------------------------------------------------------------------------------------
# Scenario scripts
# ---------------------------------------------------------------------------------------------


def _npose_script(ctx: _Context) -> Motion:
    body = _npose_body(ctx, ctx.child_rng())
    hand = _relaxed_hand(ctx.child_rng())
    return ctx.motion("npose", body, hand, [PhaseWindow(Phase.NPOSE, 0.0, ctx.duration_s)])


def _free_script(ctx: _Context) -> Motion:
    d = ctx.duration_s
    body = _free_body(ctx, ctx.child_rng(), 0.0, d, _LIVELY)
    hand = finger_motion(ctx.fingers, ctx.subject, ctx.child_rng(), 0.0, d, [(0.0, d)])
    return ctx.motion("free", body, hand, [PhaseWindow(Phase.FREE, 0.0, d)])


def _occlusion_script(ctx: _Context) -> Motion:
    d = ctx.duration_s
    body = _free_body(ctx, ctx.child_rng(), 0.0, d, _CALM)
    hand = finger_motion(ctx.fingers, ctx.subject, ctx.child_rng(), 0.0, d, [(0.0, d)])
    intr = ctx.intrinsics
    occ = _occluder_passes(ctx.child_rng(), [(0.0, d)], intr.fx, intr.width, slot_s=3.0)
    return ctx.motion("occlusion", body, hand, [PhaseWindow(Phase.OCCLUSION, 0.0, d)], occluder=occ)


# Protocol phases: (weight at a 30 s take, minimum), s. The N-pose phase includes the eased
# transition out of it.
_PROTOCOL_PLAN: tuple[tuple[str, float, float], ...] = (
    ("npose", 6.0, 6.0),
    ("free", 11.0, 3.0),
    ("occlusion", 5.0, 2.5),
    ("out_of_view", 4.0, 3.0),
    ("back_in_view", 4.0, 2.5),
)
_NPOSE_FADE_S = 1.0
_OUT_FADE_S = 0.8


def protocol_durations(duration_s: float) -> dict[str, float]:
    """Length of each protocol phase for a take of ``duration_s``, s.

    Lengths scale with the take (30 s gives 6, 11, 5, 4, 4 s) but never drop below their
    minimums; a take shorter than the sum of the minimums (17 s) ends during a later phase.
    """
    weights = np.array([w for _, w, _ in _PROTOCOL_PLAN])
    minimums = np.array([m for _, _, m in _PROTOCOL_PLAN])
    if duration_s <= minimums.sum():
        lengths = minimums
    else:
        lo, hi = 0.0, duration_s / weights.min()
        for _ in range(80):
            s = 0.5 * (lo + hi)
            if np.maximum(minimums, weights * s).sum() > duration_s:
                hi = s
            else:
                lo = s
        lengths = np.maximum(minimums, weights * lo)
        lengths[-1] += duration_s - lengths.sum()  # bisection remainder
    return {name: float(v) for (name, _, _), v in zip(_PROTOCOL_PLAN, lengths, strict=True)}


def _protocol_script(ctx: _Context) -> Motion:
    lengths = protocol_durations(ctx.duration_s)
    a = lengths["npose"]
    b = a + lengths["free"]
    c = b + lengths["occlusion"]
    d = c + lengths["out_of_view"]
    e = d + lengths["back_in_view"]
    windows = [
        PhaseWindow(Phase.NPOSE, 0.0, a - _NPOSE_FADE_S),
        PhaseWindow(Phase.TRANSITION, a - _NPOSE_FADE_S, a),
        PhaseWindow(Phase.FREE, a, b),
        PhaseWindow(Phase.OCCLUSION, b, c),
        PhaseWindow(Phase.TRANSITION, c, c + _OUT_FADE_S),
        PhaseWindow(Phase.OUT_OF_VIEW, c + _OUT_FADE_S, d - _OUT_FADE_S),
        PhaseWindow(Phase.TRANSITION, d - _OUT_FADE_S, d),
        PhaseWindow(Phase.BACK_IN_VIEW, d, e),
    ]
    # A take shorter than the plan ends early: keep the windows it reaches.
    phases = [
        PhaseWindow(w.phase, w.start_s, min(w.end_s, ctx.duration_s))
        for w in windows
        if w.start_s < ctx.duration_s
    ]

    npose = _npose_body(ctx, ctx.child_rng())
    free = _free_body(ctx, ctx.child_rng(), a - _NPOSE_FADE_S, c + _OUT_FADE_S, _LIVELY)
    back = _free_body(ctx, ctx.child_rng(), d - _OUT_FADE_S, e, _LIVELY)
    fingers = finger_motion(
        ctx.fingers, ctx.subject, ctx.child_rng(), a - _NPOSE_FADE_S, e, [(a, c), (d, e)]
    )
    hand = Crossfade((_relaxed_hand(ctx.child_rng()), fingers), np.array([[a - _NPOSE_FADE_S, a]]))

    # Pick how the hand leaves the view; keep the first variant that really hides it.
    out_rng = ctx.child_rng()
    order = list(out_rng.permutation(len(_OUT_OF_VIEW_VARIANTS)))
    core = _sample_grid(c + _OUT_FADE_S, d - _OUT_FADE_S)
    out: Trajectory | None = None
    for attempt in range(3 * len(order)):
        variant = _OUT_OF_VIEW_VARIANTS[order[attempt % len(order)]]
        candidate = _out_of_view_body(ctx, out_rng, c, d, variant)
        preview = ctx.motion("check", candidate, fingers, windows)
        if _hand_out_of_view(preview, core, ctx.intrinsics):
            out = candidate
            break
    if out is None:
        raise ConfigError(
            f"protocol: no out-of-view pose hides the hand of subject {ctx.subject.name!r}"
        )

    body = Crossfade(
        (npose, free, out, back),
        np.array([[a - _NPOSE_FADE_S, a], [c, c + _OUT_FADE_S], [d - _OUT_FADE_S, d]]),
    )
    occ = _occluder_passes(ctx.child_rng(), [(b, c)], ctx.intrinsics.fx, ctx.intrinsics.width)
    return ctx.motion("protocol", body, hand, phases, occluder=occ)


# AprilTag views: the board centre 0.3-0.7 m in front of the camera, turned by up to 40°
# (plus up to 25° about its own normal), each view held still for about a second.
_BOARD_DEPTH_M = (0.3, 0.7)
_BOARD_TILT_RAD = np.radians(40.0)
_BOARD_ROLL_RAD = np.radians(25.0)
_BOARD_MIN_SEPARATION_RAD = np.radians(8.0)
_BOARD_MAX_OBLIQUITY_RAD = np.radians(60.0)
_BOARD_MARGIN_PX = 12.0
_HEAD_TURN_RAD = np.radians([12.0, 10.0, 12.0])  # head pose spread per view: yaw, pitch, roll


def _board_facing(board: AprilTagBoard) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Board geometry for scripting: all tag corners (N, 3) in Sp, the centre (3,) and the
    rotation ``R_Sc_Sp`` of a board held upright, printed side towards the camera.

    Upright means the tags' top edges run along the image's x and their left edges down its y,
    which the corner order (top-left, top-right, bottom-right, bottom-left as printed) fixes
    whatever way the board frame's axes are chosen.
    """
    corners = np.asarray(board.tag_corners_Sp(), dtype=np.float64)
    right = (corners[:, 1] - corners[:, 0]).mean(axis=0)
    down = (corners[:, 3] - corners[:, 0]).mean(axis=0)
    right /= np.linalg.norm(right)
    down -= (down @ right) * right
    down /= np.linalg.norm(down)
    M = np.stack([right, down, np.cross(right, down)], axis=1)  # (right, down, into the page)
    flat = corners.reshape(-1, 3)
    return flat, flat.mean(axis=0), M.T


def _apriltag_script(ctx: _Context) -> Motion:
    board = ctx.board
    if board is None:
        from handctl.sim.apriltag_board import default_board

        board = default_board()
    corners_Sp, centre_Sp, R_face = _board_facing(board)
    d = ctx.duration_s
    rng = ctx.child_rng()
    kin, intr = ctx.kin, ctx.intrinsics

    # Head: nearly level (the camera's own downward pitch frames the board). The user turns
    # and nods the head to a new pose for every view (the calibration instructions say so):
    # with the head still between views, its IMU rotates about different axes from view to
    # view, which is what separates the camera-to-IMU rotation from the two IMUs' relative
    # heading in the hand-eye solution (AX = YB needs rotations about non-parallel axes).
    head_home = np.array([0.05, 0.05, 0.0])
    R_G_Bt = np.asarray(ctx.subject.R_G_Bt, dtype=np.float64)
    R_G_Sc_nom = R_G_Bt @ kin.camera_in_trunk(head_home)[0]
    R_G_ref = R_G_Sc_nom @ R_face

    times: list[float] = []
    holds: list[float] = []
    keys: list[FloatArray] = []
    arms: list[FloatArray] = []
    orientations: list[FloatArray] = []
    arm = np.array([0.6, 0.3, 0.5, 1.6])
    t = 0.0
    heads: list[FloatArray] = []
    while True:
        hold = float(rng.uniform(0.7, 1.1))
        head_q = head_home + rng.uniform(-1.0, 1.0, 3) * _HEAD_TURN_RAD
        cams = [kin.camera_in_trunk(head_q)]
        R_G_Sc_view = R_G_Bt @ cams[0][0]
        p_G_A_view = ctx.p_G_C + R_G_Bt @ cams[0][1]
        best: tuple[FloatArray, FloatArray] | None = None
        for attempt in range(400):
            phi = rng.uniform(0.0, 2.0 * np.pi)
            tilt = _BOARD_TILT_RAD * np.sqrt(rng.uniform())
            roll = rng.uniform(-_BOARD_ROLL_RAD, _BOARD_ROLL_RAD)
            R_Sc_Sp = (
                rotation_from_rotvec(tilt * np.array([np.cos(phi), np.sin(phi), 0.0]))
                @ rotation_from_rotvec(np.array([0.0, 0.0, roll]))
                @ R_face
            )
            z = rng.uniform(*_BOARD_DEPTH_M)
            c_Sc = np.array(
                [
                    rng.uniform(-0.25, 0.25) * z * intr.width / (2.0 * intr.fx),
                    rng.uniform(-0.25, 0.25) * z * intr.height / (2.0 * intr.fy),
                    z,
                ]
            )
            R_G_Sp = R_G_Sc_view @ R_Sc_Sp
            c_G = p_G_A_view + R_G_Sc_view @ c_Sc
            corners_G = c_G + (corners_Sp - centre_Sp) @ R_G_Sp.T
            normal_G = R_G_Sp @ (R_face.T @ np.array([0.0, 0.0, 1.0]))
            ok = True
            for R_Bt_Sc, p_Bt_A in cams:
                R_G_Sc = R_G_Bt @ R_Bt_Sc
                p_G_A = ctx.p_G_C + R_G_Bt @ p_Bt_A
                pts = (corners_G - p_G_A) @ R_G_Sc
                ray = c_G - p_G_A
                oblique = np.arccos(np.clip(ray @ normal_G / np.linalg.norm(ray), -1.0, 1.0))
                if not (
                    np.all(intr.in_view(pts, margin_px=_BOARD_MARGIN_PX))
                    and oblique < _BOARD_MAX_OBLIQUITY_RAD
                ):
                    ok = False
                    break
            if not ok:
                continue
            relax = attempt >= 300  # crowded: accept a repeat rather than loop forever
            if relax or all(
                rotation_angle(R_G_Sp, other) >= _BOARD_MIN_SEPARATION_RAD for other in orientations
            ):
                best = (R_G_Sp, c_G)
                break
        if best is None:  # nothing fits from this head pose: hold the previous view
            R_G_Sp, c_G = (R_G_ref, p_G_A_view + R_G_Sc_view @ np.array([0.0, 0.0, 0.5]))
            if keys:
                R_G_Sp = R_G_ref @ rotation_from_rotvec(keys[-1][:3])
                c_G = keys[-1][3:]
        else:
            R_G_Sp, c_G = best
        orientations.append(R_G_Sp)
        heads.append(head_q)
        rv = rotvec_from_rotation(R_G_ref.T @ R_G_Sp)
        keys.append(np.concatenate([rv, c_G]))
        # The right hand holds the board's right edge: the wrist a hand's breadth beside and a
        # little behind it (the arm stretches towards it where the board is beyond reach).
        half_width = float(np.max((corners_Sp - centre_Sp) @ (R_face.T @ np.array([1.0, 0, 0]))))
        grip_Sp = centre_Sp + R_face.T @ np.array([half_width + 0.06, 0.0, 0.02])
        grip_G = c_G + R_G_Sp @ (grip_Sp - centre_Sp)
        grip_Bt = R_G_Bt.T @ (grip_G - ctx.p_G_C)
        arm, _ = kin.solve_arm(grip_Bt, arm)
        arms.append(np.concatenate([arm, [0.3, 0.0, 0.0]]))
        times.append(t)
        holds.append(hold)
        if t > d + 1.0:
            break
        t += hold + float(rng.uniform(0.8, 1.2))

    key_t, key_h = np.array(times), np.array(holds)
    board_path = HeldBoard(
        R_G_ref=R_G_ref,
        path=MoveHold(key_t, np.array(keys), key_h),
        centre_Sp=centre_Sp,
        active_s=(-np.inf, np.inf),
    )
    arm_path = MoveHold(key_t, np.array(arms), key_h)
    head = Sum(
        (
            MoveHold(key_t, np.array(heads), key_h),
            SumOfSines.random(rng, np.full(3, 0.003), (0.2, 0.8)),  # a still head still sways
        )
    )
    body = Concat((head, arm_path))
    grip = 0.6 * HAND_POSES["pinch"] + 0.4 * HAND_POSES["grasp"]
    hand = Sum((Constant(grip), SumOfSines.random(rng, np.full(N_ANGLES, 0.01), (0.1, 0.4))))
    phases = [PhaseWindow(Phase.APRILTAG, 0.0, d)]
    return ctx.motion("apriltag", body, hand, phases, board=board_path)


@dataclass(frozen=True)
class ScenarioSpec:
    """A registered scenario script.

    Attributes
    ----------
    name : str
    description : str
        One line for ``--help`` texts and session metadata.
    build : callable
        Internal script turning a build context into a :class:`Motion`.
    """

    name: str
    description: str
    build: Callable[[_Context], Motion]


SCENARIOS: Mapping[str, ScenarioSpec] = {
    spec.name: spec
    for spec in (
        ScenarioSpec("npose", "stand still in the N-pose for the whole take", _npose_script),
        ScenarioSpec(
            "free", "free head, arm and finger motion with the hand in view", _free_script
        ),
        ScenarioSpec(
            "occlusion",
            "free motion while an object passes between camera and hand",
            _occlusion_script,
        ),
        ScenarioSpec(
            "apriltag",
            "hold the AprilTag board in front of the camera and turn it",
            _apriltag_script,
        ),
        ScenarioSpec(
            "protocol",
            "N-pose, free motion, occlusion, hand out of view and back",
            _protocol_script,
        ),
    )
}
"""Scenario scripts by name (the values of ``sim.scenario`` in a rig config)."""


def _scenario_seed(scenario: str, subject: Subject, seed: int) -> np.random.SeedSequence:
    # crc32, not hash(): Python salts string hashes per process.
    return np.random.SeedSequence(
        [int(seed) & 0xFFFFFFFF, int(subject.seed) & 0xFFFFFFFF, zlib.crc32(scenario.encode())]
    )


def make_motion(
    scenario: str,
    subject: Subject,
    duration_s: float,
    seed: int,
    *,
    fingers: FingerSpec | str = "library",
    intrinsics: CameraIntrinsics | None = None,
    board: AprilTagBoard | None = None,
) -> Motion:
    """Build the motion of one simulated take.

    Parameters
    ----------
    scenario : str
        A key of :data:`SCENARIOS`.
    subject : Subject
        The simulated subject.
    duration_s : float
        Length of the take, s (> 0).
    seed : int
        Seed of the script; the same subject, scenario, duration and seed give the same motion.
    fingers : FingerSpec or str
        Where the finger motion comes from: ``"library"`` (the built-in hand-motion library,
        :mod:`handctl.sim.hand_motion`), ``"library:NAME,..."`` (only those sequences) or
        ``"icvl:DIR"`` (real ICVL trajectories from DIR).
    intrinsics : CameraIntrinsics, optional
        Camera used to place the hand in view; the simulated D435 depth camera by default.
    board : AprilTagBoard, optional
        Board held up in the ``apriltag`` scenario; the default board by default.

    Returns
    -------
    Motion

    Raises
    ------
    ConfigError
        Unknown scenario, non-positive duration, a bad ``fingers`` value or a missing ICVL
        folder.
    """
    spec = SCENARIOS.get(scenario)
    if spec is None:
        raise ConfigError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"duration_s must be positive, got {duration_s}")
    if intrinsics is None:
        from handctl.geometry.camera import realsense_d435_depth

        intrinsics = realsense_d435_depth()
    finger_spec = fingers if isinstance(fingers, FingerSpec) else FingerSpec.parse(fingers)
    _load_icvl(finger_spec)  # a missing folder fails here, whatever the script does
    rng = np.random.default_rng(_scenario_seed(scenario, subject, seed))
    ctx = _Context(
        subject=subject,
        duration_s=float(duration_s),
        seed=int(seed),
        rng=rng,
        kin=_Kinematics(subject, intrinsics),
        intrinsics=intrinsics,
        fingers=finger_spec,
        p_G_C=neck_position_G(subject),
        board=board,
    )
    return spec.build(ctx)
