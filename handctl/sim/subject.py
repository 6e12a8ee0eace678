"""Simulated subjects: body and hand geometry, sensor mounting and glove fit, from a name.

A subject is drawn deterministically from its name (the seed is a SHA-256 digest, so it is the
same on every machine and Python run) from anthropometric ratios as biomechanics texts tabulate
them (body segments as fractions of standing height: Drillis and Contini, as tabulated by Winter,
*Biomechanics and Motor Control of Human Movement*; phalanges as fractions of hand length:
Buchholz et al. 1992), with a few per cent of person-to-person spread on each.

Skeleton segments (docs/conventions.md §6, paper Fig. 7) from the table's heights, H = standing
height:

* camera height = eye height 0.936 H + 0.025 m (the camera sits on the forehead, above the eyes);
* neck joint C, the head's pivot, midway between chin (0.870 H) and shoulder (0.818 H) heights:
  0.844 H;
* shoulder joint centres (E) 0.02 H below the shoulder (acromion) height: 0.798 H;
* head depth (glabella to back of the head) = 0.85 × head height (0.130 H); the neck axis runs
  through its middle.

Hence, each ratio multiplied by its own factor ``1 + 0.03 N(0, 1)``:

* ``l1`` (A→B, camera to the head's vertical axis) = 0.5 · 0.85 · 0.130 H + 0.015 m camera
  stand-off = 0.05525 H + 0.015 m (0.10-0.12 m);
* ``l2`` (B→C, down to the neck joint) = camera height - 0.844 H = 0.092 H + 0.025 m;
* ``l3`` (C→D, down to the shoulder line) = 0.844 H - 0.798 H = 0.046 H;
* ``l4`` (D→E, across to the shoulder joint centre) = 0.85 · shoulder width / 2 = 0.110 H
  (the joint centre lies about 15 % of the half-width medial of the acromion's edge);
* ``l5`` upper arm = 0.186 H; ``l6`` forearm = 0.146 H.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from handctl.body import (
    R_G_BT_FACING_NORTH,
    HandShape,
    SegmentLengths,
    hand_shape_from_anthropometry,
)
from handctl.errors import ConfigError
from handctl.geometry import (
    matrix_from_quaternion,
    quaternion_canonical,
    quaternion_from_axis_angle,
    quaternion_from_matrix,
    rotation_from_rotvec,
    rotation_x,
    rotation_z,
)
from handctl.sim.glove_model import GloveFit, draw_glove_fit

# Body ratios (fractions of standing height H; Drillis and Contini, as tabulated by Winter).
UPPER_ARM_RATIO = 0.186
FOREARM_RATIO = 0.146
HAND_LENGTH_RATIO = 0.108
SHOULDER_WIDTH_RATIO = 0.259
HEAD_HEIGHT_RATIO = 0.130
SHOULDER_HEIGHT_RATIO = 0.818
CHIN_HEIGHT_RATIO = 0.870
EYE_HEIGHT_RATIO = 0.936

# Derived geometry (see the module docstring).
HEAD_DEPTH_PER_HEIGHT = 0.85
CAMERA_STANDOFF_M = 0.015
CAMERA_ABOVE_EYES_M = 0.025
NECK_HEIGHT_RATIO = 0.5 * (CHIN_HEIGHT_RATIO + SHOULDER_HEIGHT_RATIO)
SHOULDER_JOINT_BELOW_ACROMION_RATIO = 0.02
SHOULDER_JOINT_MEDIAL_FRACTION = 0.85

HEIGHT_MEAN_M = 1.75
HEIGHT_STD_M = 0.07
HEIGHT_RANGE_M = (1.60, 1.90)
BODY_SPREAD = 0.03
HAND_SPREAD = 0.03

# Nominal strap-on mountings, sensor axes expressed in the body / camera frame (columns).
# Head IMU on top of the camera: x along the camera's x, y along its optical axis, z up (-y_c).
R_SC_SH_NOMINAL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
# Upper-arm IMU on the lateral side: face normal (z) lateral (+x_Bu), x up the arm (-y_Bu).
R_BU_SU_NOMINAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# Forearm IMU lateral and flat near the wrist: z lateral (+x_Bf), x towards the hand (+y_Bf).
R_BF_SF_NOMINAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
for _R in (R_SC_SH_NOMINAL, R_BU_SU_NOMINAL, R_BF_SF_NOMINAL):
    _R.setflags(write=False)

CAMERA_PITCH_RANGE_RAD = (math.radians(30.0), math.radians(45.0))
STRAP_ERROR_RANGE_RAD = (math.radians(5.0), math.radians(20.0))


def seed_from_name(name: str) -> int:
    """Deterministic 63-bit seed of a subject name (SHA-256, platform independent)."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:8], "little") >> 1


def _random_rotation(rng: np.random.Generator, angle: float) -> np.ndarray:
    """Rotation (3, 3) by ``angle`` rad about a uniformly random axis."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return matrix_from_quaternion(quaternion_from_axis_angle(axis, angle))


def _small_rotation(rng: np.random.Generator, std_rad: float) -> np.ndarray:
    """Rotation (3, 3) with rotation-vector components N(0, std_rad²)."""
    return rotation_from_rotvec(std_rad * rng.standard_normal(3))


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _wxyz(R: np.ndarray) -> list[float]:
    return [float(v) for v in quaternion_canonical(quaternion_from_matrix(R))]


@dataclass(frozen=True, eq=False)
class Subject:
    """One simulated person wearing the rig. Build with :meth:`from_name`.

    Only :meth:`to_input_dict` is what a real user would know; everything else is ground truth
    for the simulator and for evaluation (docs/conventions.md §7, the no-leak rule).

    Attributes
    ----------
    name : str
        Subject id; everything below follows from it.
    seed : int
        Seed derived from ``name`` (SHA-256).
    height_m : float
        Standing height, m (1.60-1.90).
    segments : SegmentLengths
        True skeleton segments l1..l6, m (derivation in the module docstring).
    hand : HandShape
        True hand geometry (hand length 0.108 H with spread, bones per Buchholz et al.).
    R_Bh_Sh, R_Bu_Su, R_Bf_Sf : (3, 3)
        True IMU mounting rotations (sensor to body frame): head IMU via the camera, upper-arm
        IMU on the lateral side, forearm IMU lateral and flat near the wrist. The arm IMUs are
        the nominal strap-on mounting turned by a random 5-20° about a random axis.
    R_Bh_Sc : (3, 3)
        Camera to head frame: pitched down by ``camera_pitch_rad`` (so the hand in front of
        the chest is in view), plus a small yaw/roll of the headset (σ 2°).
    camera_pitch_rad : float
        Downward pitch of the camera's optical axis, rad (30-45°).
    p_Bh_C_A : (3,)
        Camera centre A relative to the neck joint C in the head frame, m: ``[0, -l2, l1]``.
    R_Sh_Sc : (3, 3)
        Camera to head-IMU rotation of the rig (IMU on top of the camera, with a 1-4° assembly
        error); ``R_Bh_Sh = R_Bh_Sc @ R_Sh_Sc.T``.
    glove_fit : GloveFit
        How the hand fits the glove (consumed by :mod:`handctl.sim.glove_model`).
    manual_measurements : SegmentLengths
        What a helper with a tape measure gets, m: errors of a few cm, biased on the segments
        whose end points are hidden inside the body (l1..l4), unbiased 1 cm on the arm.
    R_G_Bt : (3, 3)
        True trunk orientation: standing on level ground facing a random heading, with a
        slight lean (σ 2° forward and sideways).
    heading_rad : float
        Facing direction, rad counter-clockwise about G's z from north (0 = north, π/2 = west).
    R_G_Bt_measured : (3, 3)
        Trunk orientation as measured offline with an IMU aligned to the trunk (about 1° error).
    npose_deviation : dict of str to (3,)
        Natural deviation of each segment from the ideal N-pose while the subject holds it,
        as rotation vectors in the trunk frame, rad (a few degrees per axis): keys ``"head"``,
        ``"upper_arm"``, ``"forearm"``; the held pose is ``R_Bt_B = exp([v]x)``.
    """

    name: str
    seed: int
    height_m: float
    segments: SegmentLengths
    hand: HandShape
    R_Bh_Sh: np.ndarray
    R_Bu_Su: np.ndarray
    R_Bf_Sf: np.ndarray
    R_Bh_Sc: np.ndarray
    camera_pitch_rad: float
    p_Bh_C_A: np.ndarray
    R_Sh_Sc: np.ndarray
    glove_fit: GloveFit
    manual_measurements: SegmentLengths
    R_G_Bt: np.ndarray
    heading_rad: float
    R_G_Bt_measured: np.ndarray
    npose_deviation: dict[str, np.ndarray] = field(default_factory=dict)

    @classmethod
    def from_name(cls, name: str) -> Subject:
        """Draw the subject called ``name`` (same name → same subject, everywhere).

        Raises
        ------
        ConfigError
            If ``name`` is empty or not a string.
        """
        if not isinstance(name, str) or not name.strip():
            raise ConfigError(f"subject name must be a non-empty string, got {name!r}")
        seed = seed_from_name(name)
        # One child stream per aspect, so adding a field later leaves the others unchanged.
        body_rng, hand_rng, mount_rng, glove_rng, manual_rng, trunk_rng, npose_rng = (
            np.random.default_rng(seed).spawn(7)
        )

        height = float(
            np.clip(HEIGHT_MEAN_M + HEIGHT_STD_M * body_rng.standard_normal(), *HEIGHT_RANGE_M)
        )

        def spread() -> float:
            return float(np.clip(1.0 + BODY_SPREAD * body_rng.standard_normal(), 0.91, 1.09))

        head_height = HEAD_HEIGHT_RATIO * height
        l1 = (0.5 * HEAD_DEPTH_PER_HEIGHT * head_height) * spread() + CAMERA_STANDOFF_M
        l2 = (EYE_HEIGHT_RATIO - NECK_HEIGHT_RATIO) * height * spread() + CAMERA_ABOVE_EYES_M
        l3 = (
            (NECK_HEIGHT_RATIO - SHOULDER_HEIGHT_RATIO + SHOULDER_JOINT_BELOW_ACROMION_RATIO)
            * height
            * spread()
        )
        l4 = SHOULDER_JOINT_MEDIAL_FRACTION * 0.5 * SHOULDER_WIDTH_RATIO * height * spread()
        l5 = UPPER_ARM_RATIO * height * spread()
        l6 = FOREARM_RATIO * height * spread()
        segments = SegmentLengths(l1, l2, l3, l4, l5, l6)

        hand_length = (
            HAND_LENGTH_RATIO
            * height
            * float(np.clip(1.0 + HAND_SPREAD * hand_rng.standard_normal(), 0.91, 1.09))
        )
        hand = hand_shape_from_anthropometry(hand_length, hand_rng, spread=HAND_SPREAD)

        pitch = float(mount_rng.uniform(*CAMERA_PITCH_RANGE_RAD))
        headset = _small_rotation(mount_rng, math.radians(2.0))
        # Positive rotation about x turns the optical axis up; the camera looks down.
        R_Bh_Sc = rotation_x(-pitch) @ headset
        assembly = _random_rotation(
            mount_rng, float(mount_rng.uniform(math.radians(1.0), math.radians(4.0)))
        )
        R_Sc_Sh = R_SC_SH_NOMINAL @ assembly
        strap_u = float(mount_rng.uniform(*STRAP_ERROR_RANGE_RAD))
        R_Bu_Su = _random_rotation(mount_rng, strap_u) @ R_BU_SU_NOMINAL
        strap_f = float(mount_rng.uniform(*STRAP_ERROR_RANGE_RAD))
        R_Bf_Sf = _random_rotation(mount_rng, strap_f) @ R_BF_SF_NOMINAL

        glove_fit = draw_glove_fit(hand, glove_rng)

        # Tape-measure errors (m): l1 to the back of the head and l2 from an invisible neck
        # joint are guessed; l3 and l4 are taken to the acromion instead of the joint centre.
        bias = np.array([0.025, -0.03, 0.03, 0.035, 0.0, 0.0])
        std = np.array([0.015, 0.02, 0.015, 0.01, 0.01, 0.01])
        manual = np.maximum(segments.as_array() + bias + std * manual_rng.standard_normal(6), 0.01)
        manual_measurements = SegmentLengths.from_array(manual)

        heading = float(trunk_rng.uniform(0.0, 2.0 * math.pi))
        lean_fwd, lean_side = math.radians(2.0) * trunk_rng.standard_normal(2)
        # A slight lean: small tilts about the trunk's lateral (x) and forward (z) axes.
        R_G_Bt = (
            rotation_z(heading)
            @ R_G_BT_FACING_NORTH
            @ rotation_x(float(lean_fwd))
            @ rotation_z(float(lean_side))
        )
        R_G_Bt_measured = R_G_Bt @ _small_rotation(trunk_rng, math.radians(1.0) / math.sqrt(3.0))

        npose = {
            k: _frozen(math.radians(2.0) * npose_rng.standard_normal(3))
            for k in ("head", "upper_arm", "forearm")
        }

        return cls(
            name=name,
            seed=seed,
            height_m=height,
            segments=segments,
            hand=hand,
            R_Bh_Sh=_frozen(R_Bh_Sc @ R_Sc_Sh),
            R_Bu_Su=_frozen(R_Bu_Su),
            R_Bf_Sf=_frozen(R_Bf_Sf),
            R_Bh_Sc=_frozen(R_Bh_Sc),
            camera_pitch_rad=pitch,
            p_Bh_C_A=_frozen([0.0, -l2, l1]),
            R_Sh_Sc=_frozen(R_Sc_Sh.T),
            glove_fit=glove_fit,
            manual_measurements=manual_measurements,
            R_G_Bt=_frozen(R_G_Bt),
            heading_rad=heading,
            R_G_Bt_measured=_frozen(R_G_Bt_measured),
            npose_deviation=npose,
        )

    @property
    def hand_length_m(self) -> float:
        """Wrist centre to the straight middle fingertip, m."""
        return self.hand.hand_length_m

    def to_truth_dict(self) -> dict[str, Any]:
        """Ground truth, JSON-able: geometry, mountings (quaternions w, x, y, z), glove fit.

        Only the simulator, :mod:`handctl.evaluation` and tests may use it.
        """
        return {
            "name": self.name,
            "seed": self.seed,
            "height_m": self.height_m,
            "segments_m": self.segments.as_dict(),
            "bone_lengths_m": self.hand.bone_lengths_m.tolist(),
            "hand_length_m": self.hand_length_m,
            "hand_shape": self.hand.as_dict(),
            "q_Bh_Sh": _wxyz(self.R_Bh_Sh),
            "q_Bu_Su": _wxyz(self.R_Bu_Su),
            "q_Bf_Sf": _wxyz(self.R_Bf_Sf),
            "q_Bh_Sc": _wxyz(self.R_Bh_Sc),
            "q_Sh_Sc": _wxyz(self.R_Sh_Sc),
            "camera_pitch_rad": self.camera_pitch_rad,
            "p_Bh_C_A_m": self.p_Bh_C_A.tolist(),
            "q_G_Bt": _wxyz(self.R_G_Bt),
            "heading_rad": self.heading_rad,
            "npose_deviation_rad": {k: v.tolist() for k, v in self.npose_deviation.items()},
            "glove_fit": self.glove_fit.as_dict(),
        }

    def to_input_dict(self) -> dict[str, Any]:
        """What a real user knows before calibration, JSON-able: name, height, the trunk
        orientation measured offline (quaternion w, x, y, z) and tape-measured segments."""
        return {
            "name": self.name,
            "height_m": self.height_m,
            "q_G_Bt_measured": _wxyz(self.R_G_Bt_measured),
            "manual_measurements_m": self.manual_measurements.as_dict(),
        }
