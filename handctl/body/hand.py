"""Hand models of the paper's Sec. 4.3 and Fig. 5-6: ``H_D`` (23 joint positions) and ``H_G``
(21 joint angles plus per-user bone lengths), the forward map H_G -> H_D and its inverse.

One table, :data:`JOINTS`, names every H_D node; one table, :data:`ANGLES`, names every H_G
angle with its joint, kind and anatomical limits. Every other name here is derived from them.

Hand frame ``H`` (right hand): origin at the wrist centre (mean of the two wrist nodes); at a
neutral wrist it is aligned with the forearm frame ``Bf``: x dorsal (back of the hand; lateral in
N-pose), y distal (along the fingers), z radial (thumb side; forward in N-pose).

Finger kinematics (index..pinky): the base joint (MCP) first abducts about the hand's dorsal
axis x, then flexes about the finger's radial axis; PIP and DIP flex about that same axis, so a
finger's joints lie in one plane that contains the dorsal axis (the collinearity of Fig. 6).
Flexion is positive towards the palm (-x). Abduction is positive away from the middle finger
(radial for index and middle, ulnar for ring and pinky).

Thumb kinematics: in a fixed rest frame ``T0`` at the CMC joint (x nail side, y along the
thumb, z palmar), the CMC abducts about x (positive = palmar abduction, towards +z), flexes
about z (positive = across the palm, towards the pad side -x), and rotates about the metacarpal
axis (positive = pronation towards opposition, the nail turning towards the palm). MCP and IP
flex about the rotated z axis.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from handctl.errors import ShapeError
from handctl.geometry.alignment import rotation_from_centered
from handctl.geometry.checks import FloatArray, check_finite, check_points, check_shape
from handctl.geometry.rotations import rotation_x, rotation_y, rotation_z

FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "pinky")
JOINT_KINDS: tuple[str, ...] = ("base", "j1", "j2", "j3", "wrist", "palm")
ANGLE_KINDS: tuple[str, ...] = ("flex", "abd", "rot")


@dataclass(frozen=True)
class JointSpec:
    """One node of the H_D model.

    Attributes
    ----------
    name : str
        Unique joint name, e.g. ``"index_j1"``.
    finger : str or None
        One of :data:`FINGERS`, or None for the wrist nodes and the palm centre.
    kind : str
        One of :data:`JOINT_KINDS`. ``base`` is the MCP (CMC for the thumb), ``j1`` the PIP
        (thumb MCP), ``j2`` the DIP (thumb IP), ``j3`` the fingertip.
    parent : str or None
        Name of the node this one hangs from (for drawing bones); None for the root, the palm.
    """

    name: str
    finger: str | None
    kind: str
    parent: str | None


def _joint_table() -> tuple[JointSpec, ...]:
    rows: list[JointSpec] = []
    for finger in FINGERS:
        rows.append(JointSpec(f"{finger}_base", finger, "base", "palm"))
        rows.append(JointSpec(f"{finger}_j1", finger, "j1", f"{finger}_base"))
        rows.append(JointSpec(f"{finger}_j2", finger, "j2", f"{finger}_j1"))
        rows.append(JointSpec(f"{finger}_j3", finger, "j3", f"{finger}_j2"))
    rows.append(JointSpec("wrist_radial", None, "wrist", "palm"))
    rows.append(JointSpec("wrist_ulnar", None, "wrist", "palm"))
    rows.append(JointSpec("palm", None, "palm", None))
    return tuple(rows)


JOINTS: tuple[JointSpec, ...] = _joint_table()
"""The H_D joint table, in the order of every (..., 23, 3) array in handctl."""

JOINT_NAMES: tuple[str, ...] = tuple(j.name for j in JOINTS)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINT_NAMES)}
N_JOINTS: int = len(JOINTS)
JOINT_PARENTS: tuple[int, ...] = tuple(
    -1 if j.parent is None else JOINT_INDEX[j.parent] for j in JOINTS
)
"""Parent index of every joint, -1 for the root (the palm)."""

FINGER_CHAINS: NDArray[np.intp] = np.array(
    [[JOINT_INDEX[f"{f}_{k}"] for k in ("base", "j1", "j2", "j3")] for f in FINGERS], dtype=np.intp
)
"""(5, 4) joint indices of each digit's chain base, j1, j2, j3, thumb first."""

BASE_JOINTS: tuple[int, ...] = tuple(int(i) for i in FINGER_CHAINS[:, 0])
WRIST_NODES: tuple[int, ...] = (JOINT_INDEX["wrist_radial"], JOINT_INDEX["wrist_ulnar"])
PALM_NODE: int = JOINT_INDEX["palm"]
ALIGNMENT_NODES: tuple[int, ...] = BASE_JOINTS + WRIST_NODES
"""The seven nodes the paper aligns H_D and H_G on (Sec. 4.3.1): five bases, two wrist nodes."""


@dataclass(frozen=True)
class AngleSpec:
    """One angle of the H_G model.

    Attributes
    ----------
    name : str
        Unique angle name, e.g. ``"index_pip_flex"``.
    finger : str
        One of :data:`FINGERS`.
    joint : str
        The H_D joint the rotation happens at (its centre of rotation).
    kind : str
        ``"flex"``, ``"abd"`` or ``"rot"`` (thumb axial rotation).
    lower, upper : float
        Anatomically plausible range, rad.
    """

    name: str
    finger: str
    joint: str
    kind: str
    lower: float
    upper: float


# Ranges follow the usual active ranges of motion (hyperextension negative), kept a little
# generous so that real depth poses are not clipped.
ANGLES: tuple[AngleSpec, ...] = (
    AngleSpec("thumb_cmc_flex", "thumb", "thumb_base", "flex", -0.35, 0.90),
    AngleSpec("thumb_cmc_abd", "thumb", "thumb_base", "abd", -0.20, 1.00),
    AngleSpec("thumb_rot", "thumb", "thumb_base", "rot", -0.35, 0.70),
    AngleSpec("thumb_mcp_flex", "thumb", "thumb_j1", "flex", -0.20, 1.00),
    AngleSpec("thumb_ip_flex", "thumb", "thumb_j2", "flex", -0.35, 1.40),
    AngleSpec("index_mcp_flex", "index", "index_base", "flex", -0.35, 1.60),
    AngleSpec("index_mcp_abd", "index", "index_base", "abd", -0.30, 0.40),
    AngleSpec("index_pip_flex", "index", "index_j1", "flex", -0.10, 1.90),
    AngleSpec("index_dip_flex", "index", "index_j2", "flex", -0.20, 1.40),
    AngleSpec("middle_mcp_flex", "middle", "middle_base", "flex", -0.35, 1.60),
    AngleSpec("middle_mcp_abd", "middle", "middle_base", "abd", -0.25, 0.25),
    AngleSpec("middle_pip_flex", "middle", "middle_j1", "flex", -0.10, 1.90),
    AngleSpec("middle_dip_flex", "middle", "middle_j2", "flex", -0.20, 1.40),
    AngleSpec("ring_mcp_flex", "ring", "ring_base", "flex", -0.35, 1.60),
    AngleSpec("ring_mcp_abd", "ring", "ring_base", "abd", -0.25, 0.35),
    AngleSpec("ring_pip_flex", "ring", "ring_j1", "flex", -0.10, 1.90),
    AngleSpec("ring_dip_flex", "ring", "ring_j2", "flex", -0.20, 1.40),
    AngleSpec("pinky_mcp_flex", "pinky", "pinky_base", "flex", -0.35, 1.60),
    AngleSpec("pinky_mcp_abd", "pinky", "pinky_base", "abd", -0.30, 0.50),
    AngleSpec("pinky_pip_flex", "pinky", "pinky_j1", "flex", -0.10, 1.90),
    AngleSpec("pinky_dip_flex", "pinky", "pinky_j2", "flex", -0.20, 1.40),
)
"""The H_G angle table, in the order of every (..., 21) angle array in handctl."""

ANGLE_NAMES: tuple[str, ...] = tuple(a.name for a in ANGLES)
ANGLE_INDEX: dict[str, int] = {name: i for i, name in enumerate(ANGLE_NAMES)}
N_ANGLES: int = len(ANGLES)
ANGLE_LIMITS: FloatArray = np.array([[a.lower, a.upper] for a in ANGLES])
"""(21, 2) lower and upper limit of every angle, rad."""
ANGLE_LIMITS.setflags(write=False)

_LONG_FINGERS: tuple[str, ...] = FINGERS[1:]
# (4, 4) angle indices of mcp_flex, mcp_abd, pip_flex, dip_flex for index..pinky.
_FINGER_ANGLES = np.array(
    [
        [ANGLE_INDEX[f"{f}_{k}"] for k in ("mcp_flex", "mcp_abd", "pip_flex", "dip_flex")]
        for f in _LONG_FINGERS
    ],
    dtype=np.intp,
)
_THUMB_ANGLES = np.array(
    [
        ANGLE_INDEX[n]
        for n in ("thumb_cmc_flex", "thumb_cmc_abd", "thumb_rot", "thumb_mcp_flex", "thumb_ip_flex")
    ],
    dtype=np.intp,
)
# +1: positive abduction turns the finger radially (+z); -1: ulnarly.
_ABD_SIGN = np.array([1.0, 1.0, -1.0, -1.0])
# Resting splay of index..pinky about the dorsal axis at zero abduction, rad (+ = radial).
_FINGER_SPLAY_RAD = np.array([0.06, 0.0, -0.06, -0.14])

# Thumb rest frame T0 in H: the thumb's axes (nail, along, palmar) = (z, y, -x) of H, then
# splayed radially by 0.5 rad and tilted palmarly by 0.35 rad: a relaxed neutral thumb.
_THUMB_SPLAY_RAD = 0.5
_THUMB_PALMAR_TILT_RAD = 0.35
R_H_T0: FloatArray = (
    rotation_z(_THUMB_PALMAR_TILT_RAD)
    @ rotation_x(_THUMB_SPLAY_RAD)
    @ np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
)
R_H_T0.setflags(write=False)

# Anthropometric table (Buchholz et al. 1992): bone lengths as fractions of hand length HL
# (wrist crease to middle fingertip). The thumb has no middle phalanx; its chain is metacarpal
# (CMC->MCP), proximal (MCP->IP), distal (IP->tip).
HAND_BONE_RATIOS: dict[str, dict[str, float]] = {
    "thumb": {"metacarpal": 0.251, "proximal": 0.196, "distal": 0.158},
    "index": {"metacarpal": 0.374, "proximal": 0.265, "middle": 0.143, "distal": 0.097},
    "middle": {"metacarpal": 0.373, "proximal": 0.277, "middle": 0.170, "distal": 0.108},
    "ring": {"metacarpal": 0.336, "proximal": 0.259, "middle": 0.165, "distal": 0.107},
    "pinky": {"metacarpal": 0.295, "proximal": 0.206, "middle": 0.117, "distal": 0.093},
}
# The middle finger's bones sum to 0.928 HL; the remaining 0.072 HL is the carpus between the
# wrist crease and the carpometacarpal joints, so each finger MCP sits (0.072 + metacarpal) HL
# distal of the wrist and the straight middle finger ends exactly at HL.
CARPAL_RATIO: float = 1.0 - sum(
    HAND_BONE_RATIOS["middle"][k] for k in ("metacarpal", "proximal", "middle", "distal")
)
# Palm layout in H as fractions of HL (not in the source table): knuckle spacing of about
# 0.1 HL and a wrist breadth of 0.30 HL match a typical 85 mm hand breadth at HL = 0.19 m.
# The thumb CMC sits radially, a little distal and palmar of the wrist centre.
_BASE_RADIAL_RATIO = {"index": 0.11, "middle": 0.0, "ring": -0.10, "pinky": -0.19}
_THUMB_CMC_RATIO = (-0.03, 0.10, 0.11)
WRIST_WIDTH_RATIO: float = 0.30
_PALM_CENTRE_RATIO = (0.0, 0.25, 0.0)


@dataclass(frozen=True, eq=False)
class HandShape:
    """Per-user hand geometry (the H_G model's shape part), all in the hand frame H, metres.

    Attributes
    ----------
    bone_lengths_m : ndarray, shape (5, 3), metres
        Per digit (thumb first) the three chain bones base->j1, j1->j2, j2->j3: for the thumb
        metacarpal, proximal, distal; for the fingers proximal, middle, distal phalanx.
    base_offsets_m : ndarray, shape (5, 3), metres
        Base joint (thumb CMC, finger MCP) positions relative to the wrist centre, in H.
    wrist_width_m : float
        Distance between the two wrist nodes, which sit at z = +-width/2 on the H z axis.
    palm_centre_m : ndarray, shape (3,), metres
        Palm-centre node in H.
    """

    bone_lengths_m: FloatArray
    base_offsets_m: FloatArray
    wrist_width_m: float
    palm_centre_m: FloatArray

    def __post_init__(self) -> None:
        bones = check_shape(self.bone_lengths_m, (5, 3), "bone_lengths_m")
        if bones.shape != (5, 3) or np.any(bones <= 0.0):
            raise ShapeError(f"bone_lengths_m must be (5, 3) positive, got shape {bones.shape}")
        offsets = check_shape(self.base_offsets_m, (5, 3), "base_offsets_m")
        if offsets.shape != (5, 3):
            raise ShapeError(f"base_offsets_m must have shape (5, 3), got {offsets.shape}")
        palm = check_points(self.palm_centre_m, "palm_centre_m")
        if palm.shape != (3,):
            raise ShapeError(f"palm_centre_m must have shape (3,), got {palm.shape}")
        width = float(check_finite(self.wrist_width_m, "wrist_width_m"))
        if width <= 0.0:
            raise ValueError(f"wrist_width_m must be positive, got {width}")
        for name, arr in (
            ("bone_lengths_m", bones),
            ("base_offsets_m", offsets),
            ("palm_centre_m", palm),
        ):
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "wrist_width_m", width)

    @property
    def bone_lengths(self) -> FloatArray:
        """Chain bone lengths, shape (5, 3), metres (same as ``bone_lengths_m``)."""
        return self.bone_lengths_m

    @property
    def hand_length_m(self) -> float:
        """Wrist centre to the straight middle fingertip, metres."""
        tip = forward_kinematics(np.zeros(N_ANGLES), self)[JOINT_INDEX["middle_j3"]]
        return float(np.linalg.norm(tip))

    def with_bone_lengths(self, bone_lengths_m: ArrayLike) -> HandShape:
        """Return a copy with new chain bone lengths (e.g. calibrated from depth poses).

        Parameters
        ----------
        bone_lengths_m : array_like, shape (5, 3), metres
        """
        return dataclasses.replace(self, bone_lengths_m=np.asarray(bone_lengths_m, float))

    def as_dict(self) -> dict[str, object]:
        """Plain-list form for TOML/JSON files; inverse of :meth:`from_dict`."""
        return {
            "bone_lengths_m": self.bone_lengths_m.tolist(),
            "base_offsets_m": self.base_offsets_m.tolist(),
            "wrist_width_m": self.wrist_width_m,
            "palm_centre_m": self.palm_centre_m.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> HandShape:
        """Build from :meth:`as_dict` output.

        Raises
        ------
        ShapeError
            On a missing key or a bad value.
        """
        keys = ("bone_lengths_m", "base_offsets_m", "wrist_width_m", "palm_centre_m")
        missing = [k for k in keys if k not in d]
        if missing:
            raise ShapeError(f"hand shape is missing {', '.join(missing)}")
        return cls(
            bone_lengths_m=np.asarray(d["bone_lengths_m"], float),
            base_offsets_m=np.asarray(d["base_offsets_m"], float),
            wrist_width_m=float(d["wrist_width_m"]),  # type: ignore[arg-type]
            palm_centre_m=np.asarray(d["palm_centre_m"], float),
        )


def hand_shape_from_anthropometry(
    hand_length_m: float,
    rng: np.random.Generator | None = None,
    spread: float = 0.03,
) -> HandShape:
    """Hand geometry from the anthropometric ratios (:data:`HAND_BONE_RATIOS`).

    Without ``rng`` the straight middle finger ends exactly ``hand_length_m`` from the wrist
    centre. With ``rng`` every bone length, every base offset (scaled along itself) and the
    wrist width get an independent factor ``1 + spread * N(0, 1)``, clipped to +-3 spread.

    Parameters
    ----------
    hand_length_m : float
        Wrist crease to middle fingertip, metres (adults about 0.17-0.21).
    rng : numpy.random.Generator, optional
        Source of person-to-person variation.
    spread : float
        Relative standard deviation of each factor (0.03 = 3 %).

    Returns
    -------
    HandShape

    Raises
    ------
    ShapeError
        Arrays of the wrong shape or with non-finite values.
    ValueError
        ``hand_length_m`` not between 0.05 and 0.5 m (a millimetre value, say), or ``spread``
        negative or 0.3 and above.
    """
    hl = float(check_finite(hand_length_m, "hand_length_m"))
    if not 0.05 <= hl <= 0.5:
        raise ShapeError(f"hand_length_m must be in metres (0.05-0.5), got {hl}")
    if not 0.0 <= spread < 0.3:
        raise ValueError(f"spread must be in [0, 0.3), got {spread}")
    bones = (
        np.array(
            [[HAND_BONE_RATIOS["thumb"][k] for k in ("metacarpal", "proximal", "distal")]]
            + [
                [HAND_BONE_RATIOS[f][k] for k in ("proximal", "middle", "distal")]
                for f in _LONG_FINGERS
            ]
        )
        * hl
    )
    offsets = (
        np.array(
            [list(_THUMB_CMC_RATIO)]
            + [
                [0.0, CARPAL_RATIO + HAND_BONE_RATIOS[f]["metacarpal"], _BASE_RADIAL_RATIO[f]]
                for f in _LONG_FINGERS
            ]
        )
        * hl
    )
    width = WRIST_WIDTH_RATIO * hl
    if rng is not None and spread > 0.0:

        def factor(shape: tuple[int, ...]) -> FloatArray:
            return np.clip(
                1.0 + spread * rng.standard_normal(shape), 1 - 3 * spread, 1 + 3 * spread
            )

        bones = bones * factor((5, 3))
        offsets = offsets * factor((5, 1))
        width = width * float(factor(()))
    return HandShape(
        bone_lengths_m=bones,
        base_offsets_m=offsets,
        wrist_width_m=width,
        palm_centre_m=np.array(_PALM_CENTRE_RATIO) * hl,
    )


DEFAULT_HAND_LENGTH_M: float = 0.19


@functools.lru_cache(maxsize=1)
def default_hand_shape() -> HandShape:
    """The mean anthropometric hand of length :data:`DEFAULT_HAND_LENGTH_M` (immutable, cached)."""
    return hand_shape_from_anthropometry(DEFAULT_HAND_LENGTH_M)


def _check_angles(angles: ArrayLike) -> FloatArray:
    return check_shape(angles, (N_ANGLES,), "angles")


def _check_joints(positions: ArrayLike) -> FloatArray:
    return check_points(positions, "positions", n=N_JOINTS)


def alignment_template(shape: HandShape) -> FloatArray:
    """The seven alignment nodes (:data:`ALIGNMENT_NODES`) of ``shape`` in H.

    Parameters
    ----------
    shape : HandShape

    Returns
    -------
    ndarray, shape (7, 3), metres
    """
    half = shape.wrist_width_m / 2.0
    return np.concatenate([shape.base_offsets_m, [[0.0, 0.0, half], [0.0, 0.0, -half]]], axis=0)


def phalanx_rotations(angles: ArrayLike) -> FloatArray:
    """Orientation in H of every chain bone: the rotations forward kinematics walks along.

    Parameters
    ----------
    angles : array_like, shape (..., 21), rad
        In :data:`ANGLE_NAMES` order.

    Returns
    -------
    ndarray, shape (..., 5, 3, 3, 3)
        Per digit (thumb first) and chain bone (base->j1, j1->j2, j2->j3) the rotation whose
        columns are the bone's axes in H: x towards the nail (dorsal), y along the bone (distal),
        z the flexion axis (radial for the fingers, palmar for the thumb's T0).
    """
    a = _check_angles(angles)
    # Long fingers, all four at once: (..., 4, 3, 3) orientations of the three phalanges.
    fa = a[..., _FINGER_ANGLES]
    R1 = rotation_x(_FINGER_SPLAY_RAD + _ABD_SIGN * fa[..., 1]) @ rotation_z(fa[..., 0])
    R2 = R1 @ rotation_z(fa[..., 2])
    R3 = R2 @ rotation_z(fa[..., 3])
    ta = a[..., _THUMB_ANGLES]
    T1 = R_H_T0 @ rotation_x(ta[..., 1]) @ rotation_z(ta[..., 0]) @ rotation_y(-ta[..., 2])
    T2 = T1 @ rotation_z(ta[..., 3])
    T3 = T2 @ rotation_z(ta[..., 4])
    fingers = np.stack([R1, R2, R3], axis=-3)  # (..., 4, 3, 3, 3)
    thumb = np.stack([T1, T2, T3], axis=-3)[..., None, :, :, :]  # (..., 1, 3, 3, 3)
    return np.concatenate([thumb, fingers], axis=-4)


def forward_kinematics(angles: ArrayLike, shape: HandShape) -> FloatArray:
    """H_G -> H_D: joint positions in the hand frame from joint angles.

    Parameters
    ----------
    angles : array_like, shape (..., 21), rad
        In :data:`ANGLE_NAMES` order. Values outside :data:`ANGLE_LIMITS` are used as given.
    shape : HandShape

    Returns
    -------
    ndarray, shape (..., 23, 3), metres
        Positions in H, in :data:`JOINT_NAMES` order.
    """
    a = _check_angles(angles)
    lead = a.shape[:-1]
    out = np.zeros((*lead, N_JOINTS, 3))
    half = shape.wrist_width_m / 2.0
    out[..., WRIST_NODES[0], :] = (0.0, 0.0, half)
    out[..., WRIST_NODES[1], :] = (0.0, 0.0, -half)
    out[..., PALM_NODE, :] = shape.palm_centre_m
    out[..., list(BASE_JOINTS), :] = shape.base_offsets_m
    # Each bone points along its rotation's y axis (the second column).
    along = phalanx_rotations(a)[..., 1]  # (..., 5, 3, 3)
    for k in range(3):
        step = shape.bone_lengths_m[:, k, None] * along[..., k, :]
        out[..., FINGER_CHAINS[:, k + 1], :] = out[..., FINGER_CHAINS[:, k], :] + step
    return out


def hand_frame_from_joints(
    positions: ArrayLike, shape: HandShape | None = None
) -> tuple[FloatArray, FloatArray]:
    """Pose of the hand frame H in the frame X the joints are given in.

    The origin is the wrist centre (mean of the two wrist nodes, the paper's hand position,
    Sec. 5.2); the rotation is the SVD alignment (Eq. 14) of the seven alignment nodes about
    that centre onto the template of ``shape``. The rotation is unchanged when the observed
    nodes differ from the template only by a scale per node along its ray from the wrist centre
    (the cross-covariance stays R times a symmetric positive matrix), so the default template
    fits hands of any size and of the anthropometric spread of
    :func:`hand_shape_from_anthropometry`; other palm differences tilt the frame slightly.

    Parameters
    ----------
    positions : array_like, shape (..., 23, 3), metres
        H_D joints in any frame X (e.g. the camera frame).
    shape : HandShape, optional
        Template geometry; :func:`default_hand_shape` if omitted.

    Returns
    -------
    R_X_H : ndarray, shape (..., 3, 3)
    p_X_H : ndarray, shape (..., 3), metres
        ``positions ~ R_X_H @ p_H + p_X_H``.
    """
    p = _check_joints(positions)
    template = alignment_template(default_hand_shape() if shape is None else shape)
    p_X_H = p[..., list(WRIST_NODES), :].mean(axis=-2)
    observed = p[..., list(ALIGNMENT_NODES), :] - p_X_H[..., None, :]
    R_X_H = rotation_from_centered(observed, np.broadcast_to(template, observed.shape))
    return R_X_H, p_X_H


def joints_in_hand_frame(positions: ArrayLike, shape: HandShape | None = None) -> FloatArray:
    """Express H_D joints given in any frame X in the hand frame H.

    Parameters
    ----------
    positions : array_like, shape (..., 23, 3), metres
    shape : HandShape, optional
        Template for :func:`hand_frame_from_joints`.

    Returns
    -------
    ndarray, shape (..., 23, 3), metres
    """
    p = _check_joints(positions)
    R_X_H, p_X_H = hand_frame_from_joints(p, shape)
    return (p - p_X_H[..., None, :]) @ R_X_H


def bone_lengths_from_joints(positions: ArrayLike) -> FloatArray:
    """Chain bone lengths (base->j1, j1->j2, j2->j3 of each digit) measured on H_D joints.

    Parameters
    ----------
    positions : array_like, shape (..., 23, 3), metres

    Returns
    -------
    ndarray, shape (..., 5, 3), metres
        Thumb first, as :attr:`HandShape.bone_lengths_m`.
    """
    p = _check_joints(positions)
    chain = p[..., FINGER_CHAINS, :]
    return np.linalg.norm(np.diff(chain, axis=-2), axis=-1)


# Below this spread (m^2) of a digit's joints about its plane axis, the plane is undetermined
# (a straight thumb has no visible axial rotation) and the rest value is used instead.
_DEGENERATE_SPREAD_M2 = 1e-10


def _principal_angle(u: FloatArray, v: FloatArray, fallback: FloatArray | float) -> FloatArray:
    """Angle in (-pi/2, pi/2] of the line through the origin best fitting 2-D points (u, v).

    u, v : (..., K). The leading eigenvector of the 2x2 scatter matrix has angle
    0.5 * atan2(2 Suv, Suu - Svv); it is sign-free, so points on both sides of the origin
    (a curled finger folding back past its base) fit the same line.
    """
    suu = np.sum(u * u, axis=-1)
    svv = np.sum(v * v, axis=-1)
    suv = np.sum(u * v, axis=-1)
    lam = 0.5 * (suu + svv) + np.hypot(0.5 * (suu - svv), suv)
    angle = 0.5 * np.arctan2(2.0 * suv, suu - svv)
    return np.where(lam > _DEGENERATE_SPREAD_M2, angle, fallback)


def _relative_angle(u0: FloatArray, u1: FloatArray, v0: FloatArray, v1: FloatArray) -> FloatArray:
    # Signed angle from 2-D vector u to v; atan2(0, 0) = 0 keeps coincident joints NaN-free.
    return np.arctan2(u0 * v1 - u1 * v0, u0 * v0 + u1 * v1)


def _planar_flexions(seg_distal: FloatArray, seg_palmar: FloatArray) -> FloatArray:
    """Flexion at each joint from segment coordinates in a digit's flexion plane.

    seg_distal, seg_palmar : (..., K) in-plane coordinates of K segments along the plane's
    distal axis and its palmar axis. Returns (..., K): the first angle is measured from the
    distal axis, each next one from the previous segment.
    """
    prev_d = np.concatenate([np.ones_like(seg_distal[..., :1]), seg_distal[..., :-1]], axis=-1)
    prev_p = np.concatenate([np.zeros_like(seg_palmar[..., :1]), seg_palmar[..., :-1]], axis=-1)
    return _relative_angle(prev_d, prev_p, seg_distal, seg_palmar)


def inverse_kinematics(
    positions: ArrayLike, shape: HandShape | None = None, *, clip: bool = False
) -> FloatArray:
    """H_D -> H_G: joint angles from 23 joint positions that need not be kinematically valid.

    A depth network predicts every joint independently, so a finger's joints are not coplanar
    and plain dot products between phalanges mix abduction into flexion (Fig. 6). Instead:

    1. the joints are expressed in the hand frame H (:func:`hand_frame_from_joints`);
    2. each long finger's flexion plane is the plane through its base joint that contains the
       hand's dorsal axis (the abduction axis) and best fits all of the finger's joints; its
       angle about the dorsal axis is the abduction;
    3. each flexion is the signed angle between consecutive phalanges projected into that plane,
       so out-of-plane noise changes neither flexion nor abduction much;
    4. the thumb's CMC flexion and abduction come from the metacarpal direction in the thumb rest
       frame; its flexion plane contains the metacarpal and best fits the MCP, IP and tip; the
       plane's turn about the metacarpal is the thumb rotation, and MCP and IP flexion are
       measured in it.

    Parameters
    ----------
    positions : array_like, shape (..., 23, 3), metres
        H_D joints in any frame (camera frame, hand frame, ...).
    shape : HandShape, optional
        Template for the hand-frame alignment; :func:`default_hand_shape` if omitted. Bone
        lengths do not enter: angles come from directions only.
    clip : bool
        Clip the result to :data:`ANGLE_LIMITS`.

    Returns
    -------
    ndarray, shape (..., 21), rad
        In :data:`ANGLE_NAMES` order; always finite for finite input. Exact (to rounding) for
        positions made by :func:`forward_kinematics` with the same ``shape`` when no angle is
        at a singular configuration (a thumb with straight MCP and IP has no observable rotation
        and gets ``thumb_rot = 0``).
    """
    p_H = joints_in_hand_frame(positions, shape)
    lead = p_H.shape[:-2]
    out = np.zeros((*lead, N_ANGLES))

    # Long fingers: (..., 4, 4, 3) chains base, j1, j2, j3.
    chain = p_H[..., FINGER_CHAINS[1:], :]
    rel = chain[..., 1:, :] - chain[..., :1, :]
    total_abd = _principal_angle(rel[..., 1], rel[..., 2], _FINGER_SPLAY_RAD)
    seg = np.diff(chain, axis=-2)
    c, s = np.cos(total_abd)[..., None], np.sin(total_abd)[..., None]
    flex = _planar_flexions(seg[..., 1] * c + seg[..., 2] * s, -seg[..., 0])
    out[..., _FINGER_ANGLES[:, 0]] = flex[..., 0]
    out[..., _FINGER_ANGLES[:, 1]] = _ABD_SIGN * (total_abd - _FINGER_SPLAY_RAD)
    out[..., _FINGER_ANGLES[:, 2]] = flex[..., 1]
    out[..., _FINGER_ANGLES[:, 3]] = flex[..., 2]

    # Thumb, in its rest frame T0 with the CMC at the origin: (..., 3, 3) MCP, IP, tip.
    thumb = p_H[..., FINGER_CHAINS[0], :]
    q = (thumb[..., 1:, :] - thumb[..., :1, :]) @ R_H_T0
    d = q[..., 0, :]
    cmc_flex = np.arctan2(-d[..., 0], np.hypot(d[..., 1], d[..., 2]))
    cmc_abd = np.arctan2(d[..., 2], d[..., 1])
    R_af = rotation_x(cmc_abd) @ rotation_z(cmc_flex)
    # IP and tip relative to the MCP, in the metacarpal frame before axial rotation.
    r = (q[..., 1:, :] - q[..., :1, :]) @ R_af
    rot = _principal_angle(r[..., 0], r[..., 2], 0.0)
    thumb_seg = np.diff(np.concatenate([np.zeros_like(r[..., :1, :]), r], axis=-2), axis=-2)
    cr, sr = np.cos(rot)[..., None], np.sin(rot)[..., None]
    thumb_flex = _planar_flexions(
        thumb_seg[..., 1], -(thumb_seg[..., 0] * cr + thumb_seg[..., 2] * sr)
    )
    out[..., _THUMB_ANGLES] = np.stack(
        [cmc_flex, cmc_abd, rot, thumb_flex[..., 0], thumb_flex[..., 1]], axis=-1
    )
    return clip_angles(out) if clip else out


def clip_angles(angles: ArrayLike) -> FloatArray:
    """Clip H_G angles to :data:`ANGLE_LIMITS`.

    Parameters
    ----------
    angles : array_like, shape (..., 21), rad

    Returns
    -------
    ndarray, shape (..., 21), rad
    """
    a = _check_angles(angles)
    return np.clip(a, ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1])


def sample_angles(rng: np.random.Generator, size: int | tuple[int, ...] = ()) -> FloatArray:
    """Angles drawn uniformly within :data:`ANGLE_LIMITS` (for tests and simulated poses).

    Parameters
    ----------
    rng : numpy.random.Generator
    size : int or tuple of int
        Leading shape of the result.

    Returns
    -------
    ndarray, shape (*size, 21), rad
    """
    lead = (size,) if isinstance(size, int) else tuple(size)
    return rng.uniform(ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1], (*lead, N_ANGLES))
