"""The skinned hand mesh and the random training scenes built on it."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.body.hand import (
    ANGLE_INDEX,
    ANGLE_LIMITS,
    FINGER_CHAINS,
    JOINT_INDEX,
    N_ANGLES,
    WRIST_NODES,
    default_hand_shape,
    forward_kinematics,
    hand_shape_from_anthropometry,
    phalanx_rotations,
    sample_angles,
)
from handctl.errors import ConfigError
from handctl.geometry.camera import CameraIntrinsics, realsense_d435_depth
from handctl.sim.depth_render import DepthNoise, Scene, Surface, render_depth
from handctl.sim.hand_mesh import MeshShape, load_hand_mesh, pose_hand_mesh
from handctl.sim.hand_postures import GRASPS, HAND_POSES
from handctl.sim.hand_scenes import (
    EMPTY_KINDS,
    GIRTH_RANGE,
    SceneOptions,
    grasp_angles,
    library_angles,
    open_hand_angles,
    sample_empty_scene,
    sample_hand_scene,
)

INTR = realsense_d435_depth()
# Palm towards the camera, fingers up: H's dorsal axis x along +z, distal y along -y, radial z
# along +x (a right hand seen from its palm side has the thumb on the image's right).
R_PALM = np.stack([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)


def _render(vertices: np.ndarray) -> np.ndarray:
    mesh = load_hand_mesh()
    scene = Scene(triangles=vertices[mesh.faces], triangle_labels=np.ones(len(mesh.faces)))
    return render_depth(scene, INTR, np.random.default_rng(0), DepthNoise.off()).depth_mm


def test_mesh_file_reads_as_a_skinned_hand() -> None:
    mesh = load_hand_mesh()
    assert mesh.vertices.shape == (1360, 3) and mesh.faces.shape == (2314, 3)
    assert len(mesh.joint_names) == 25 and mesh.joint_names[0] == "wrist"
    np.testing.assert_allclose(mesh.joint_weight.sum(axis=1), 1.0, atol=1e-6)
    # The mesh hand frame is H's: fingers along +y, the thumb radial (+z) of the little finger.
    tip = mesh.joint_pos[mesh.index("middle-finger-tip")]
    assert tip[1] > 0.15 and abs(tip[0]) < 0.03
    assert (
        mesh.joint_pos[mesh.index("thumb-tip"), 2]
        > mesh.joint_pos[mesh.index("pinky-finger-tip"), 2]
    )
    for rot in mesh.joint_rot:
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-5)


def test_phalanx_rotations_walk_the_bones_of_forward_kinematics() -> None:
    shape = default_hand_shape()
    angles = sample_angles(np.random.default_rng(4), 5)
    joints = forward_kinematics(angles, shape)
    rots = phalanx_rotations(angles)
    for d in range(5):
        for k in range(3):
            bone = joints[:, FINGER_CHAINS[d, k + 1]] - joints[:, FINGER_CHAINS[d, k]]
            np.testing.assert_allclose(bone, shape.bone_lengths_m[d, k] * rots[:, d, k, :, 1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_joint_lies_just_under_the_skin_seen_by_the_camera(seed: int) -> None:
    # An open hand, palm to the camera: the skin in front of each joint is 1-30 mm nearer
    # than the joint (bones inside the flesh), for subjects of different sizes and girths.
    rng = np.random.default_rng(seed)
    shape = hand_shape_from_anthropometry(rng.uniform(0.16, 0.21), rng)
    angles = np.zeros(N_ANGLES)
    p = np.array([0.0, 0.08, 0.45])
    verts = pose_hand_mesh(angles, shape, R_PALM, p, MeshShape(girth=rng.uniform(*GIRTH_RANGE)))
    depth = _render(verts).astype(float) * 1e-3
    joints = p + forward_kinematics(angles, shape) @ R_PALM.T
    # The wrist nodes sit on the wrist's sides, where the forearm (not the mesh) covers them.
    inner = np.setdiff1d(np.arange(len(joints)), WRIST_NODES)
    uv = np.round(INTR.project(joints[inner])).astype(int)
    skin = depth[uv[:, 1], uv[:, 0]]
    gap = joints[inner, 2] - skin
    assert np.all(skin > 0), "a joint projects outside the rendered hand"
    assert np.all((gap > 0.001) & (gap < 0.03)), np.round(gap * 1e3, 1)


def _pip_breadth_mm(hand_length_m: float, girth: float) -> float:
    """Breadth of the rendered middle finger across its PIP joint, open hand palm on, mm."""
    fine = CameraIntrinsics(1280, 960, 2000.0, 2000.0, 640.0, 480.0)  # 0.25 mm a pixel at 0.5 m
    mesh = load_hand_mesh()
    shape = hand_shape_from_anthropometry(hand_length_m)
    p = np.array([0.0, 0.06, 0.5])
    verts = pose_hand_mesh(np.zeros(N_ANGLES), shape, R_PALM, p, MeshShape(girth=girth), mesh)
    scene = Scene(triangles=verts[mesh.faces], triangle_labels=np.ones(len(mesh.faces)))
    depth = render_depth(scene, fine, np.random.default_rng(0), DepthNoise.off()).depth_mm
    pip = p + forward_kinematics(np.zeros(N_ANGLES), shape)[JOINT_INDEX["middle_j1"]] @ R_PALM.T
    u, v = np.round(fine.project(pip[None])[0]).astype(int)
    row = depth[v] > 0
    assert row[u], "the PIP joint projects outside the rendered finger"
    left = u - np.argmin(row[u::-1])  # first background pixel to either side
    right = u + np.argmin(row[u:])
    return (right - left - 1) * 1e3 * pip[2] / fine.fx


def test_scene_fingers_are_as_broad_as_real_ones() -> None:
    # Hand anthropometry puts the middle finger's PIP breadth at about 18-21 mm (women to men):
    # the training scenes' girths must draw fingers of that breadth, not thinner ones (the
    # network trained on thin fingers read two real ones touching as one).
    lo, hi = GIRTH_RANGE
    typical = _pip_breadth_mm(0.19, 0.5 * (lo + hi))
    assert 18.0 <= typical <= 21.5, typical
    assert 14.0 <= _pip_breadth_mm(0.17, lo) < typical < _pip_breadth_mm(0.205, hi) <= 25.0


def test_posed_mesh_keeps_the_subjects_bone_lengths() -> None:
    # Finger length along a straight finger follows the subject's bones, not the mesh's.
    for hand_length in (0.16, 0.21):
        shape = hand_shape_from_anthropometry(hand_length)
        verts = pose_hand_mesh(np.zeros(N_ANGLES), shape, np.eye(3), np.zeros(3))
        tip = forward_kinematics(np.zeros(N_ANGLES), shape)[JOINT_INDEX["middle_j3"], 1]
        assert 0.004 < verts[:, 1].max() - tip < 0.012


def test_mesh_shape_rejects_absurd_factors() -> None:
    with pytest.raises(ValueError, match="girth"):
        MeshShape(girth=5.0)


def test_left_hand_is_the_mirrored_right_hand() -> None:
    shape = default_hand_shape()
    right = sample_hand_scene(np.random.default_rng(7), shape, SceneOptions(left_fraction=0.0))
    left = sample_hand_scene(np.random.default_rng(7), shape, SceneOptions(left_fraction=1.0))
    assert left.left and not right.left
    np.testing.assert_allclose(left.joints_Sc, right.joints_Sc * [-1.0, 1.0, 1.0])
    # The principal point is the image centre, so the mirror image is the flipped render.
    d_left = render_depth(left.scene, INTR, np.random.default_rng(0), DepthNoise.off()).depth_mm
    d_right = render_depth(right.scene, INTR, np.random.default_rng(0), DepthNoise.off()).depth_mm
    differ = np.abs(d_left.astype(int) - np.fliplr(d_right).astype(int)) > 1
    assert differ.mean() < 0.002


@pytest.mark.parametrize("view", ["egocentric", "frontal"])
def test_scenes_put_the_hand_in_view_at_the_viewpoints_distance(view: str) -> None:
    rng = np.random.default_rng(3)
    shape = default_hand_shape()
    near, far = (0.2, 0.7) if view == "egocentric" else (0.25, 1.0)
    seen = 0
    for _ in range(12):
        drawn = sample_hand_scene(rng, shape, SceneOptions(view=view))
        palm = drawn.joints_Sc[JOINT_INDEX["palm"]]
        assert near < palm[2] < far
        frame = render_depth(drawn.scene, INTR, rng, DepthNoise.off())
        seen += frame.hand_pixels > 300
    assert seen >= 10


def test_grasp_angles_flex_the_fingers_within_limits() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = grasp_angles(rng)
        assert np.all((a >= ANGLE_LIMITS[:, 0]) & (a <= ANGLE_LIMITS[:, 1]))
        for finger in ("index", "middle", "ring", "pinky"):
            assert a[ANGLE_INDEX[f"{finger}_pip_flex"]] > 0.3


def test_library_angles_lie_near_the_library_postures_within_limits() -> None:
    library = np.stack([*HAND_POSES.values(), *(g.angles for g in GRASPS)])

    def nearest(a: np.ndarray) -> tuple[int, float]:
        rms = np.sqrt(np.mean((library - a) ** 2, axis=1))
        return int(np.argmin(rms)), float(rms.min())

    rng = np.random.default_rng(3)
    drawn = [library_angles(rng) for _ in range(60)]
    assert all(np.all((a >= ANGLE_LIMITS[:, 0]) & (a <= ANGLE_LIMITS[:, 1])) for a in drawn)
    near = [nearest(a) for a in drawn]
    assert np.median([d for _, d in near]) < 0.2
    assert len({k for k, _ in near}) >= 15  # many postures, not one
    # Uniform angles are not near any posture: the check above can fail.
    assert np.median([nearest(sample_angles(rng))[1] for _ in range(60)]) > 0.3


def test_open_hands_reach_out_and_spread_within_limits() -> None:
    """Open hands: every long finger's tip near its full reach from the wrist far more often
    than among uniform angles, with the abductions still over their whole range."""
    shape = default_hand_shape()
    rng = np.random.default_rng(4)
    opened = np.stack([open_hand_angles(rng) for _ in range(200)])
    uniform = sample_angles(rng, 200)
    assert np.all((opened >= ANGLE_LIMITS[:, 0]) & (opened <= ANGLE_LIMITS[:, 1]))
    full = forward_kinematics(np.zeros(N_ANGLES), shape)
    tips = [JOINT_INDEX[f"{f}_j3"] for f in ("index", "middle", "ring", "pinky")]

    def all_reach(angles: np.ndarray) -> float:
        j = forward_kinematics(angles, shape)
        w = j[:, list(WRIST_NODES)].mean(axis=1, keepdims=True)
        reach = np.linalg.norm(j[:, tips] - w, axis=2)
        rest = np.linalg.norm(full[tips] - full[list(WRIST_NODES)].mean(axis=0), axis=1)
        return float(np.mean(np.all(reach > 0.9 * rest, axis=1)))

    assert all_reach(opened) > 0.3
    assert all_reach(uniform) < 0.05
    for name in ("index_mcp_abd", "pinky_mcp_abd", "thumb_cmc_abd"):
        k = ANGLE_INDEX[name]
        span = np.ptp(opened[:, k]) / (ANGLE_LIMITS[k, 1] - ANGLE_LIMITS[k, 0])
        assert span > 0.9


@pytest.mark.parametrize("kind", EMPTY_KINDS)
def test_empty_scenes_hold_no_hand(kind: str) -> None:
    rng = np.random.default_rng(5)
    scene = sample_empty_scene(rng, kind)
    frame = render_depth(scene, INTR, rng, DepthNoise())
    assert frame.hand_pixels == 0
    assert np.count_nonzero(frame.depth_mm) > 1000
    assert not np.any(frame.labels == Surface.HAND)


def test_scene_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="view"):
        SceneOptions(view="overhead")
    with pytest.raises(ConfigError, match="probabilities"):
        SceneOptions(torso_prob=1.5)
    with pytest.raises(ConfigError, match="probabilities"):
        SceneOptions(open_prob=-0.5)
    with pytest.raises(ConfigError, match="kind"):
        sample_empty_scene(np.random.default_rng(0), "sofa")


def test_held_objects_appear_as_often_as_asked() -> None:
    # object_prob is the share of frames with a held object (and a grasp pose, mostly).
    rng = np.random.default_rng(2)
    shape = default_hand_shape()
    opts = SceneOptions(object_prob=0.5, torso_prob=0.0, other_hand_prob=0.0)
    held = 0
    for _ in range(80):
        scene = sample_hand_scene(rng, shape, opts).scene
        held += len(scene.spheres) + len(scene.boxes)
    assert 28 <= held <= 52
    none = SceneOptions(object_prob=0.0, torso_prob=0.0)
    assert all(len(sample_hand_scene(rng, shape, none).scene.spheres) == 0 for _ in range(5))
