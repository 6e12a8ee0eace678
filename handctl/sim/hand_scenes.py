"""Random depth scenes of a skinned hand for training the depth network (and scenes without one).

:func:`sample_hand_scene` draws one frame's worth of world: a viewpoint, a hand pose, the skinned
mesh of :mod:`handctl.sim.hand_mesh` with the subject's bone lengths and a random girth and palm
thickness, the forearm (two capsules side by side, for an oval cross-section), the upper arm and
often a sleeve, and distractors: the torso, a table top, a wall, a held object, the other hand.
It returns the :class:`~handctl.sim.depth_render.Scene` and the 23 true joints in the camera
frame ``Sc``.
:func:`sample_empty_scene` draws the same kinds of surroundings with no hand in view (a torso, a
forearm ending outside the image, a table, an object) for negative samples.

Viewpoints (``view``):

- ``egocentric``: the head-mounted rig's view: the hand 0.22-0.6 m ahead and below, the forearm
  coming from the shoulder below and behind the camera;
- ``frontal``: a camera 0.3-0.9 m in front of a person, as in NYU, ICVL, MSRA and HANDS2017:
  the forearm rises from the body below, the palm or the back of the hand towards the camera;
- ``any``: either, half the time each.

In both, the forearm roll (palm or back towards the camera), wrist flexion and deviation are
drawn over their whole range. Finger poses are uniform within ``ANGLE_LIMITS`` (the wide prior),
or a grasp around the held object, or (``posture_prob``) a perturbed posture of the motion
library (:func:`library_angles`: open and spread hands, pointing, fists, the 33 grasps), or
(``open_prob``) an open hand (:func:`open_hand_angles`: most digits near full extension, every
abduction over its whole range), the hand real datasets show most and uniform angles rarely give.
A left hand is the right one mirrored (x -> -x in Sc).

Simulator truth (the joints, the labels of the render) leaves this module only as training
labels; nothing here reads a sensor. Departure from the paper: its network (denseReg, Sec. 4.1)
is trained on NYU's real frames; here the training frames are simulated and made varied instead
(viewpoints, poses, shapes, clutter, camera noise), so that no real dataset is needed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from handctl.body.hand import (
    ANGLE_INDEX,
    ANGLE_LIMITS,
    ANGLES,
    FINGERS,
    PALM_NODE,
    HandShape,
    forward_kinematics,
    sample_angles,
)
from handctl.errors import ConfigError
from handctl.geometry.rotations import rotation_x, rotation_y, rotation_z
from handctl.sim.depth_render import Box, Scene, Surface
from handctl.sim.hand_mesh import MeshShape, load_hand_mesh, pose_hand_mesh
from handctl.sim.hand_postures import GRASPS, HAND_POSES, grasp_for_object

#: Viewpoint families :func:`sample_hand_scene` knows.
VIEWS: tuple[str, ...] = ("egocentric", "frontal", "any")

_FOREARM_LENGTH_M = 0.26
#: Range of the per-scene finger girth (:class:`~handctl.sim.hand_mesh.MeshShape`): at 1.0 the
#: scaled WebXR mesh's middle finger is 16-17 mm across its PIP joint for a 0.18-0.20 m hand, at
#: 1.35 about 22 mm; hand anthropometry puts the third digit's PIP breadth at about 18-21 mm
#: (women to men), and real depth cameras widen a finger further by their edge spread. The
#: earlier 0.85-1.2 drew fingers thinner than real ones, and the network trained on them read
#: two real fingers touching as one.
GIRTH_RANGE: tuple[float, float] = (1.0, 1.35)
_OCC = int(Surface.OCCLUDER)
_BG = int(Surface.BACKGROUND)


@dataclass(frozen=True)
class SceneOptions:
    """What :func:`sample_hand_scene` may put in a frame.

    Attributes
    ----------
    view : str
        One of :data:`VIEWS`.
    left_fraction : float
        Share of left hands (the right mesh mirrored).
    sleeve_prob, torso_prob, table_prob, object_prob, other_hand_prob : float
        Probability of each distractor in a frame.
    grasp_prob : float
        Probability that a held object comes with a grasp (fingers flexed around it) rather than
        a free pose.
    posture_prob : float
        Probability that a hand holding nothing takes a posture of the motion library
        (:func:`library_angles`) rather than angles drawn uniformly within the limits.
    open_prob : float
        Probability that a hand holding nothing and not taking a library posture is an open
        hand (:func:`open_hand_angles`) rather than uniform angles.
    """

    view: str = "any"
    left_fraction: float = 0.2
    sleeve_prob: float = 0.5
    torso_prob: float = 0.5
    table_prob: float = 0.3
    object_prob: float = 0.25
    other_hand_prob: float = 0.1
    grasp_prob: float = 0.6
    posture_prob: float = 0.0
    open_prob: float = 0.0

    def __post_init__(self) -> None:
        if self.view not in VIEWS:
            raise ConfigError(f"view must be one of {VIEWS}, got {self.view!r}")
        probs = (
            self.left_fraction,
            self.sleeve_prob,
            self.torso_prob,
            self.table_prob,
            self.object_prob,
            self.other_hand_prob,
            self.grasp_prob,
            self.posture_prob,
            self.open_prob,
        )
        if not all(0.0 <= p <= 1.0 for p in probs):
            raise ConfigError(f"scene probabilities must lie in [0, 1], got {probs}")


def _frame_from(y_axis: np.ndarray, roll: float) -> np.ndarray:
    """A rotation whose y column is ``y_axis`` (unit), rolled by ``roll`` rad about it."""
    y = y_axis / np.linalg.norm(y_axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(y[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(y, helper)
    x /= np.linalg.norm(x)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1) @ rotation_y(roll)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class HandPlacement:
    """Where the hand is: ``R_Sc_H`` (3, 3) and wrist centre ``p_Sc_H`` (3,) m, the forearm
    direction ``forearm_Sc`` (3,) (unit, elbow towards wrist) and the far end of the upper arm
    ``shoulder_Sc`` (3,) m (where the arm leaves the view or joins the body)."""

    R_Sc_H: np.ndarray
    p_Sc_H: np.ndarray
    forearm_Sc: np.ndarray
    shoulder_Sc: np.ndarray


def sample_placement(rng: np.random.Generator, view: str) -> HandPlacement:
    """A random hand placement for one of the :data:`VIEWS` (``any`` picks one)."""
    if view == "any":
        view = "egocentric" if rng.random() < 0.5 else "frontal"
    if view == "egocentric":
        # Palm 0.22-0.6 m ahead, anywhere in the central image; the elbow below-behind.
        z = rng.uniform(0.22, 0.6)
        palm = np.array([rng.uniform(-0.35, 0.35) * z, rng.uniform(-0.25, 0.3) * z, z])
        elbow = np.array(
            [rng.uniform(-0.25, 0.25), rng.uniform(0.25, 0.45), rng.uniform(-0.05, 0.2)]
        )
    else:
        z = rng.uniform(0.3, 0.9)
        palm = np.array([rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.25, 0.25) * z, z])
        # The forearm rises from the body below, tilted sideways and towards or away from the
        # camera.
        tilt = rng.uniform(-1.0, 1.0)
        lean = rng.uniform(-0.8, 0.6)
        down = np.array([np.sin(tilt), np.cos(tilt) * np.cos(lean), np.cos(tilt) * np.sin(lean)])
        elbow = palm + 0.3 * down
    forearm = _unit(palm - elbow)
    elbow = palm - (0.1 + _FOREARM_LENGTH_M) * forearm
    if view == "egocentric":
        # The shoulder is beside and below the head-mounted camera (x = +-0.18 m is the right
        # shoulder for a right hand; a mirrored left hand takes the other side).
        shoulder = np.array(
            [rng.uniform(0.1, 0.25), rng.uniform(0.18, 0.3), rng.uniform(-0.1, 0.0)]
        )
    else:
        # The upper arm runs down and back to the body, out of the view's lower edge.
        shoulder = elbow + 0.5 * _unit(
            np.array([rng.uniform(-0.4, 0.4), 1.0, rng.uniform(0.1, 0.8)])
        )
    R_Sc_Bf = _frame_from(forearm, rng.uniform(0.0, 2.0 * np.pi))
    # Wrist flexion about the radial axis, deviation about the dorsal axis (generous ranges).
    R_Sc_H = R_Sc_Bf @ rotation_z(rng.uniform(-1.0, 1.0)) @ rotation_x(rng.uniform(-0.35, 0.45))
    # Put the wrist so that a point 9 cm distal of it (about the palm centre) lands where drawn.
    p = palm - R_Sc_H @ np.array([0.0, 0.09, 0.0])
    return HandPlacement(R_Sc_H, p, forearm, shoulder)


def grasp_angles(rng: np.random.Generator) -> np.ndarray:
    """H_G angles of a power or precision grasp: fingers flexed, thumb opposed, within limits."""
    a = sample_angles(rng)
    curl = rng.uniform(0.3, 1.0)
    for finger in ("index", "middle", "ring", "pinky"):
        for joint, top in (("mcp_flex", 1.3), ("pip_flex", 1.6), ("dip_flex", 1.0)):
            a[ANGLE_INDEX[f"{finger}_{joint}"]] = curl * top * rng.uniform(0.7, 1.2)
    a[ANGLE_INDEX["thumb_cmc_abd"]] = rng.uniform(0.3, 0.9)
    a[ANGLE_INDEX["thumb_rot"]] = rng.uniform(0.2, 0.7)
    return np.clip(a, ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1])


#: Spread of the per-DOF perturbation of a library posture, rad (1 sigma).
POSTURE_NOISE_RAD = 0.12


def library_angles(rng: np.random.Generator) -> np.ndarray:
    """H_G angles near a posture of the motion library: one of its named hand poses (open,
    fist, point, pinch, counting, ...) or one of the 33 grasps closed around an object of a
    random size, each DOF perturbed by :data:`POSTURE_NOISE_RAD`, within the limits.

    The poses people hold most (an open or spread hand, pointing, a fist, grasps) are rare among
    angles drawn uniformly over every DOF's range; this makes them common without leaving that
    range.
    """
    names = sorted(HAND_POSES)
    k = int(rng.integers(len(names) + len(GRASPS)))
    if k < len(names):
        a = HAND_POSES[names[k]].copy()
    else:
        grasp = GRASPS[k - len(names)]
        a = grasp_for_object(grasp, grasp.object_size_m * rng.uniform(0.6, 1.6))
    a = a + rng.normal(0.0, POSTURE_NOISE_RAD, a.shape)
    return np.clip(a, ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1])


#: Share of each flexion's range, from its lower (extended) limit, that an extended digit of
#: :func:`open_hand_angles` takes its flexion from.
OPEN_FLEX_SHARE = 0.2
#: Probability that a digit of :func:`open_hand_angles` is extended (else: uniform angles).
OPEN_DIGIT_PROB = 0.8

_FLEX = np.array([a.kind == "flex" for a in ANGLES])
_DIGIT = np.array([FINGERS.index(a.finger) for a in ANGLES])  # 0..4: thumb..pinky


def open_hand_angles(rng: np.random.Generator) -> np.ndarray:
    """H_G angles (21,) rad of an open hand: each digit extended with probability
    :data:`OPEN_DIGIT_PROB` (its flexions within the first :data:`OPEN_FLEX_SHARE` of their
    range, from the hyperextended limit), else uniform; every abduction and the thumb's rotation
    uniform over their whole range (spread or together), so within the limits throughout.
    """
    lo, hi = ANGLE_LIMITS[:, 0], ANGLE_LIMITS[:, 1]
    a = rng.uniform(lo, hi)
    near = _FLEX & (rng.random(len(FINGERS)) < OPEN_DIGIT_PROB)[_DIGIT]
    a[near] = rng.uniform(lo[near], lo[near] + OPEN_FLEX_SHARE * (hi[near] - lo[near]))
    return a


def _mesh_triangles(
    angles: np.ndarray,
    shape: HandShape,
    placement: HandPlacement,
    mesh_shape: MeshShape,
    mirror: bool,
) -> np.ndarray:
    mesh = load_hand_mesh()
    verts = pose_hand_mesh(angles, shape, placement.R_Sc_H, placement.p_Sc_H, mesh_shape, mesh)
    if mirror:
        verts = verts * np.array([-1.0, 1.0, 1.0])
    return verts[mesh.faces]


def _arm(
    placement: HandPlacement, shape: HandShape, rng: np.random.Generator, sleeve_prob: float
) -> tuple[list[np.ndarray], list[np.ndarray], list[float]]:
    """Forearm capsules (two side by side), the upper arm and maybe a sleeve over both, as
    (starts, ends, radii)."""
    f = placement.forearm_Sc
    wrist = placement.p_Sc_H - 0.01 * f
    elbow = wrist - _FOREARM_LENGTH_M * f
    radial = placement.R_Sc_H[:, 2]
    radial = _unit(radial - (radial @ f) * f)
    half_w = 0.5 * shape.wrist_width_m
    r = rng.uniform(0.018, 0.024)
    side = max(half_w - r, 0.002)
    a = [wrist + side * radial, wrist - side * radial]
    b = [elbow + (side + 0.008) * radial, elbow - (side + 0.008) * radial]
    radii = [r, r + 0.004]
    upper = rng.uniform(0.04, 0.05)
    if rng.random() < sleeve_prob:
        start = wrist - rng.uniform(0.03, 0.15) * f
        a.append(start)
        b.append(elbow)
        upper = rng.uniform(0.04, 0.06)
        radii.append(upper)
    a.append(elbow)
    b.append(placement.shoulder_Sc)
    radii.append(upper)
    return a, b, radii


def _distractors(
    rng: np.random.Generator,
    anchor: np.ndarray,
    options: SceneOptions,
    placement: HandPlacement | None,
) -> tuple[list[Box], list[np.ndarray], list[float], list[list[float]]]:
    """Torso, table, held object and wall around ``anchor`` (3,) m: boxes, spheres, planes."""
    boxes: list[Box] = []
    spheres: list[np.ndarray] = []
    sphere_r: list[float] = []
    planes: list[list[float]] = []
    if rng.random() < options.torso_prob:
        centre = anchor + np.array(
            [rng.uniform(-0.15, 0.15), rng.uniform(0.0, 0.3), rng.uniform(0.15, 0.45)]
        )
        R = rotation_y(rng.uniform(-0.5, 0.5)) @ rotation_x(rng.uniform(-0.3, 0.3))
        half = np.array([rng.uniform(0.14, 0.2), rng.uniform(0.2, 0.35), rng.uniform(0.08, 0.12)])
        boxes.append(Box(centre, R, half, _BG))
    if rng.random() < options.table_prob:
        # A horizontal-ish plane below the anchor: normal about -y (up in the image).
        n = _unit(np.array([rng.uniform(-0.2, 0.2), -1.0, rng.uniform(-0.8, 0.2)]))
        point = anchor + np.array([0.0, rng.uniform(0.04, 0.3), 0.0])
        planes.append([*n, float(n @ point)])
    if placement is not None and rng.random() < options.object_prob:
        palmar = -placement.R_Sc_H[:, 0]
        palm = placement.p_Sc_H + placement.R_Sc_H @ np.array([0.0, 0.08, 0.0])
        size = rng.uniform(0.02, 0.045)
        centre = palm + (size + rng.uniform(0.0, 0.02)) * palmar
        if rng.random() < 0.5:
            spheres.append(centre)
            sphere_r.append(size)
        else:
            R = _frame_from(_unit(rng.standard_normal(3)), rng.uniform(0, 2 * np.pi))
            half = size * rng.uniform(0.6, 1.6, 3)
            boxes.append(Box(centre, R, half, _OCC))
    if rng.random() < 0.7:
        # A wall or the room behind everything.
        n = _unit(np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), -1.0]))
        depth = anchor[2] + rng.uniform(0.3, 2.0)
        planes.append([*n, float(n @ np.array([0.0, 0.0, depth]))])
    return boxes, spheres, sphere_r, planes


@dataclass(frozen=True)
class HandScene:
    """One sampled frame: ``scene`` (:class:`Scene`), ``joints_Sc`` (23, 3) m true joints (mirrored
    for a left hand), ``left`` (whether the hand is a mirrored right hand)."""

    scene: Scene
    joints_Sc: np.ndarray
    left: bool


def sample_hand_scene(
    rng: np.random.Generator, shape: HandShape, options: SceneOptions | None = None
) -> HandScene:
    """A random scene with the subject's hand in view.

    Parameters
    ----------
    rng : numpy.random.Generator
    shape : HandShape
        The subject's bone lengths and palm layout.
    options : SceneOptions, optional

    Returns
    -------
    HandScene
    """
    opts = options or SceneOptions()
    placement = sample_placement(rng, opts.view)
    holds = rng.random() < opts.object_prob
    if holds and rng.random() < opts.grasp_prob:
        angles = grasp_angles(rng)
    elif not holds and opts.posture_prob > 0 and rng.random() < opts.posture_prob:
        angles = library_angles(rng)
    elif not holds and opts.open_prob > 0 and rng.random() < opts.open_prob:
        angles = open_hand_angles(rng)
    else:
        angles = sample_angles(rng)
    mesh_shape = MeshShape(girth=rng.uniform(*GIRTH_RANGE), palm_thickness=rng.uniform(0.8, 1.25))
    mirror = bool(rng.random() < opts.left_fraction)
    tris = [_mesh_triangles(angles, shape, placement, mesh_shape, mirror)]
    labels = [np.full(len(tris[0]), int(Surface.HAND))]
    joints = placement.p_Sc_H + forward_kinematics(angles, shape) @ placement.R_Sc_H.T
    a, b, radii = _arm(placement, shape, rng, opts.sleeve_prob)
    if rng.random() < opts.other_hand_prob:
        other = sample_placement(rng, opts.view)
        shift = np.array([rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.25), 0.0, 0.0])
        other = HandPlacement(
            other.R_Sc_H, placement.p_Sc_H + shift, other.forearm_Sc, other.shoulder_Sc + shift
        )
        tris.append(_mesh_triangles(sample_angles(rng), shape, other, mesh_shape, not mirror))
        labels.append(np.full(len(tris[-1]), _OCC))
    scene_opts = replace(opts, object_prob=1.0 if holds else 0.0)
    boxes, spheres, sphere_r, planes = _distractors(rng, joints[PALM_NODE], scene_opts, placement)
    if mirror:
        joints = joints * np.array([-1.0, 1.0, 1.0])
        flip = np.array([-1.0, 1.0, 1.0])
        a, b = [p * flip for p in a], [p * flip for p in b]
        spheres = [p * flip for p in spheres]
        boxes = [_mirror_box(bx) for bx in boxes]
        planes = [[-p[0], p[1], p[2], p[3]] for p in planes]
    scene = _assemble(
        (a, b, radii),
        (spheres, sphere_r),
        boxes,
        planes,
        np.concatenate(tris),
        np.concatenate(labels),
    )
    return HandScene(scene, joints, mirror)


def _assemble(
    capsules: tuple[list[np.ndarray], list[np.ndarray], list[float]],
    spheres: tuple[list[np.ndarray], list[float]],
    boxes: list[Box],
    planes: list[list[float]],
    triangles: np.ndarray | None = None,
    triangle_labels: np.ndarray | None = None,
) -> Scene:
    """A Scene of the drawn parts: capsules (starts, ends, radii) and spheres (centres, radii) as
    occluders, planes as background, triangles with their own labels (metres, in Sc)."""
    a, b, radii = capsules
    centres, sphere_r = spheres
    return Scene(
        capsules_a=np.array(a).reshape(-1, 3),
        capsules_b=np.array(b).reshape(-1, 3),
        capsule_radii=np.array(radii),
        capsule_labels=np.full(len(a), _OCC),
        spheres=np.array(centres).reshape(-1, 3),
        sphere_radii=np.array(sphere_r),
        sphere_labels=np.full(len(centres), _OCC),
        boxes=boxes,
        planes=np.array(planes).reshape(-1, 4),
        plane_labels=np.full(len(planes), _BG),
        triangles=np.zeros((0, 3, 3)) if triangles is None else triangles,
        triangle_labels=np.zeros(0, dtype=np.int64) if triangle_labels is None else triangle_labels,
    )


def _mirror_box(box: Box) -> Box:
    flip = np.diag([-1.0, 1.0, 1.0])
    # Mirroring a box's axes flips its handedness; flipping its x axis back keeps a rotation.
    R = flip @ box.R_Sc_box @ flip
    return Box(flip @ box.centre, R, box.half_extents, box.label)


#: Kinds of hand-free scene :func:`sample_empty_scene` draws.
EMPTY_KINDS: tuple[str, ...] = ("torso", "forearm", "table", "object")


def sample_empty_scene(rng: np.random.Generator, kind: str | None = None) -> Scene:
    """A scene with no hand in view: a torso, a forearm whose hand is out of the image, a table
    top or a lone object, with the usual surroundings (``kind`` None: one at random)."""
    kind = kind or EMPTY_KINDS[int(rng.integers(len(EMPTY_KINDS)))]
    if kind not in EMPTY_KINDS:
        raise ConfigError(f"empty scene kind must be one of {EMPTY_KINDS}, got {kind!r}")
    z = rng.uniform(0.3, 0.9)
    anchor = np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.2, 0.2) * z, z])
    opts = SceneOptions(torso_prob=0.3, table_prob=1.0 if kind == "table" else 0.3, object_prob=0.0)
    boxes, spheres, sphere_r, planes = _distractors(rng, anchor, opts, None)
    a: list[np.ndarray] = []
    b: list[np.ndarray] = []
    radii: list[float] = []
    if kind == "torso":
        boxes.append(
            Box(
                anchor + np.array([0.0, 0.0, 0.02]),
                rotation_y(rng.uniform(-0.6, 0.6)),
                np.array([0.17, 0.3, 0.1]),
                _BG,
            )
        )
    elif kind == "forearm":
        # The arm crosses the view; its wrist lies beyond the image border, so no hand shows.
        theta = rng.uniform(0.0, 2.0 * np.pi)
        d = _unit(np.array([np.cos(theta), np.sin(theta), rng.uniform(-0.3, 0.3)]))
        a.append(anchor - 0.5 * d)
        b.append(anchor + 0.5 * d)
        radii.append(rng.uniform(0.025, 0.05))
    elif kind == "object" or rng.random() < 0.5:
        size = rng.uniform(0.02, 0.06)
        if rng.random() < 0.5:
            spheres.append(anchor)
            sphere_r.append(size)
        else:
            R = _frame_from(_unit(rng.standard_normal(3)), rng.uniform(0, 2 * np.pi))
            boxes.append(Box(anchor, R, size * rng.uniform(0.5, 2.0, 3), _OCC))
    return _assemble((a, b, radii), (spheres, sphere_r), boxes, planes)
