"""A skinned triangle mesh of the hand, posed by the H_D / H_G hand model.

The mesh is the WebXR generic right hand (``assets/generic_hand/right.glb``, MIT licence, from
the ``@webxr-input-profiles/assets`` 1.0.20 package): 1,360 vertices, 2,314 triangles, each vertex
bound to up to four of the 25 joints of the WebXR hand skeleton. :func:`load_hand_mesh` reads the
binary glTF with a small reader of its own (no glTF dependency).

Posing (:func:`pose_hand_mesh`) is linear-blend skinning with one affine transform per WebXR joint
that moves its bone from the mesh's rest pose onto the bones of ``H_D`` (Sec. 4.3 of the paper,
:mod:`handctl.body.hand`):

- a phalanx of ``H_D`` (``base -> j1 -> j2 -> j3`` of every digit, thumb CMC first) takes the
  rotation forward kinematics gives it (:func:`handctl.body.hand.phalanx_rotations`), its start
  point, and a scale ``diag(girth, length ratio, girth)`` in the bone's own axes, so the subject's
  bone lengths hold exactly and the finger girth is a per-subject factor;
- the palm (the WebXR ``wrist`` joint) is scaled per axis of the hand frame ``H``: length to the
  subject's knuckles, width to their knuckle spread, thickness by a per-subject factor;
- each long finger's metacarpal (WebXR ``*-metacarpal``) spans from its carpal end, carried by the
  palm's transform, to the subject's knuckle, so palm and finger meet at the H_D base joint.

The WebXR joint axes are +Y out of the back of the hand and -Z along the bone (WebXR Hand Input);
in handctl's bone axes (x towards the nail, y along the bone, z = x × y) that is
``(x, y, z) = (Y, -Z, -X)``. Departure from a biomechanical hand: no tissue bulging or contact,
and the WebXR rest mesh's proportions are stretched onto each subject, not modelled per subject.
Left hands are the right mesh mirrored by the caller (x -> -x in the camera frame).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from handctl.body.hand import (
    BASE_JOINTS,
    FINGER_CHAINS,
    FINGERS,
    HandShape,
    forward_kinematics,
    phalanx_rotations,
)
from handctl.errors import ConfigError
from handctl.geometry.checks import FloatArray
from handctl.geometry.quaternions import matrix_from_quaternion

#: The shipped mesh file (WebXR generic right hand).
MESH_PATH = Path(__file__).parent / "assets" / "generic_hand" / "right.glb"

# WebXR joint names per digit, in chain order (the last is the tip, which no vertex follows).
_THUMB_JOINTS = ("thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip")
_FINGER_JOINTS = (
    "metacarpal",
    "phalanx-proximal",
    "phalanx-intermediate",
    "phalanx-distal",
    "tip",
)
# H_D's fingertip node j3 sits this far inside the end of the fingertip (the simulator's capsule
# hand puts the skin a distal-phalanx radius, about 8 mm, beyond it), in the rest mesh's metres.
_TIP_PAD_M = 0.007
# (x, y, z) of handctl's bone axes in WebXR joint axes: x = Y, y = -Z, z = -X.
_WEBXR_TO_BONE = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class HandMesh:
    """The rest mesh and its skeleton, in the mesh's hand frame (origin at the WebXR wrist).

    Attributes
    ----------
    vertices : (V, 3) float64, m
        Rest vertices in the mesh hand frame (x dorsal, y distal, z radial, as ``H``).
    faces : (F, 3) int32
        Vertex indices of every triangle.
    joint_index : (V, 4) int64
        WebXR joints each vertex follows.
    joint_weight : (V, 4) float64
        Skinning weights (rows sum to 1).
    joint_names : tuple of str
        The 25 WebXR joint names, in the order ``joint_index`` refers to.
    joint_pos : (25, 3) float64, m
        Rest joint positions in the mesh hand frame.
    joint_rot : (25, 3, 3) float64
        Rest bone axes (columns x nail, y along, z = x × y) in the mesh hand frame.
    distal_length : (5,) float64, m
        Per digit (thumb first), the rest length that H_D's distal bone (j2 -> j3) maps onto: from
        the distal joint to ``_TIP_PAD_M`` short of the fingertip's end. The WebXR ``tip`` joint
        lies about 12 mm inside the end, so the joint-to-joint length would stretch the fingertip.
    """

    vertices: FloatArray
    faces: np.ndarray
    joint_index: np.ndarray
    joint_weight: FloatArray
    joint_names: tuple[str, ...]
    joint_pos: FloatArray
    joint_rot: FloatArray
    distal_length: FloatArray

    def index(self, name: str) -> int:
        """Position of a WebXR joint in :attr:`joint_names`."""
        return self.joint_names.index(name)


_COMPONENTS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
_DTYPES = {5121: np.uint8, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}


def _read_glb(path: Path) -> tuple[dict, bytes]:
    """JSON and binary chunk of a binary glTF 2.0 file."""
    data = path.read_bytes()
    magic, version, _length = struct.unpack_from("<4sII", data, 0)
    if magic != b"glTF" or version != 2:
        raise ConfigError(f"{path} is not a binary glTF 2.0 file")
    json_len, _ = struct.unpack_from("<II", data, 12)
    doc = json.loads(data[20 : 20 + json_len])
    at = 20 + json_len
    bin_len, _ = struct.unpack_from("<II", data, at)
    return doc, data[at + 8 : at + 8 + bin_len]


def _accessor(doc: dict, blob: bytes, index: int) -> np.ndarray:
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    n = _COMPONENTS[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    flat = np.frombuffer(blob, _DTYPES[acc["componentType"]], acc["count"] * n, start)
    return flat.reshape(acc["count"], n)


@lru_cache(maxsize=2)
def load_hand_mesh(path: Path = MESH_PATH) -> HandMesh:
    """Read a WebXR hand (binary glTF with one skinned mesh and 25 flat joints).

    Parameters
    ----------
    path : Path
        The ``.glb`` file; the shipped generic right hand by default.

    Returns
    -------
    HandMesh
        Rest mesh and skeleton in the mesh's hand frame.
    """
    doc, blob = _read_glb(path)
    prim = doc["meshes"][0]["primitives"][0]
    attrs = prim["attributes"]
    skin = doc["skins"][0]
    nodes = [doc["nodes"][k] for k in skin["joints"]]
    names = tuple(n["name"] for n in nodes)
    pos = np.array([n["translation"] for n in nodes], dtype=np.float64)
    # glTF quaternions are (x, y, z, w); handctl's are (w, x, y, z).
    quat = np.array([n["rotation"] for n in nodes], dtype=np.float64)[:, [3, 0, 1, 2]]
    rot = matrix_from_quaternion(quat) @ _WEBXR_TO_BONE
    vertices = _accessor(doc, blob, attrs["POSITION"]).astype(np.float64)
    faces = _accessor(doc, blob, prim["indices"]).reshape(-1, 3).astype(np.int32)
    joint_index = _accessor(doc, blob, attrs["JOINTS_0"]).astype(np.int64)
    weight = _accessor(doc, blob, attrs["WEIGHTS_0"]).astype(np.float64)
    weight /= weight.sum(axis=1, keepdims=True)
    # Move everything into the mesh hand frame: origin at the wrist joint, axes the wrist's.
    wrist = names.index("wrist")
    R_mesh_H = rot[wrist]
    origin = pos[wrist]
    vertices_H = (vertices - origin) @ R_mesh_H
    pos_H = (pos - origin) @ R_mesh_H
    # The fingertip's end: the farthest reach, along the distal bone, of the vertices that
    # follow the distal joint most.
    main_joint = joint_index[np.arange(len(weight)), np.argmax(weight, axis=1)]
    distal = []
    for d, finger in enumerate(FINGERS):
        names_d = _THUMB_JOINTS if d == 0 else tuple(f"{finger}-finger-{k}" for k in _FINGER_JOINTS)
        j, tip = names.index(names_d[-2]), names.index(names_d[-1])
        axis = (pos_H[tip] - pos_H[j]) / np.linalg.norm(pos_H[tip] - pos_H[j])
        reach = float(np.max((vertices_H[main_joint == j] - pos_H[j]) @ axis))
        distal.append(reach - _TIP_PAD_M)
    return HandMesh(
        vertices=vertices_H,
        faces=faces,
        joint_index=joint_index,
        joint_weight=weight,
        joint_names=names,
        joint_pos=pos_H,
        joint_rot=np.einsum("ji,njk->nik", R_mesh_H, rot),
        distal_length=np.array(distal),
    )


@dataclass(frozen=True)
class MeshShape:
    """Per-subject factors the bone lengths do not set.

    Attributes
    ----------
    girth : float
        Finger thickness relative to the mesh's, after scaling the mesh to the subject's hand
        size (1 = the mesh's proportions).
    palm_thickness : float
        Palm thickness (dorsal-palmar) relative to the scaled mesh's.
    """

    girth: float = 1.0
    palm_thickness: float = 1.0

    def __post_init__(self) -> None:
        if not (0.3 < self.girth < 3.0 and 0.3 < self.palm_thickness < 3.0):
            raise ValueError(
                f"mesh girth and palm thickness must be in (0.3, 3), got "
                f"{self.girth}, {self.palm_thickness}"
            )


def _bone_frame(direction: FloatArray, dorsal: FloatArray) -> FloatArray:
    """Axes (columns x, y, z) of a bone pointing along ``direction`` with x towards ``dorsal``.

    ``direction``, ``dorsal`` (..., 3); returns (..., 3, 3).
    """
    y = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    x = dorsal - np.sum(dorsal * y, axis=-1, keepdims=True) * y
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def _affine(
    R_to: FloatArray, o_to: FloatArray, scale: FloatArray, R_from: FloatArray, o_from: FloatArray
) -> FloatArray:
    """(..., 3, 4) maps ``p -> o_to + R_to diag(scale) R_from^T (p - o_from)``."""
    lin = R_to * scale[..., None, :] @ np.swapaxes(R_from, -1, -2)
    trans = o_to - np.einsum("...ij,...j->...i", lin, o_from)
    return np.concatenate([lin, trans[..., None]], axis=-1)


def joint_transforms(
    mesh: HandMesh, angles: FloatArray, shape: HandShape, mesh_shape: MeshShape
) -> FloatArray:
    """The skinning transform of every WebXR joint, mesh hand frame -> H.

    Parameters
    ----------
    mesh : HandMesh
    angles : (21,) array, rad
        H_G angles (:data:`handctl.body.hand.ANGLE_NAMES`).
    shape : HandShape
        The subject's bone lengths and palm layout.
    mesh_shape : MeshShape
        The subject's finger girth and palm thickness.

    Returns
    -------
    (25, 3, 4) float64
        Affine transforms in the order of ``mesh.joint_names``.
    """
    joints_H = forward_kinematics(angles, shape)  # (23, 3)
    bones_R = phalanx_rotations(angles)  # (5, 3, 3, 3)
    # Palm: scale the mesh per axis of H so its knuckles span the subject's.
    idx = {n: i for i, n in enumerate(mesh.joint_names)}
    long_mcp = [idx[f"{f}-finger-phalanx-proximal"] for f in FINGERS[1:]]
    mesh_mcp = mesh.joint_pos[long_mcp]
    subj_mcp = joints_H[list(BASE_JOINTS[1:])]
    length = float(np.mean(subj_mcp[:, 1]) / np.mean(mesh_mcp[:, 1]))
    width = float((subj_mcp[0, 2] - subj_mcp[-1, 2]) / (mesh_mcp[0, 2] - mesh_mcp[-1, 2]))
    size = 0.5 * (length + width)
    palm_scale = np.array([size * mesh_shape.palm_thickness, length, width])
    eye = np.eye(3)
    out = np.empty((len(mesh.joint_names), 3, 4))
    out[idx["wrist"]] = _affine(eye, np.zeros(3), palm_scale, eye, np.zeros(3))
    girth = size * mesh_shape.girth
    for d, finger in enumerate(FINGERS):
        names = _THUMB_JOINTS if d == 0 else tuple(f"{finger}-finger-{k}" for k in _FINGER_JOINTS)
        chain = FINGER_CHAINS[d]
        phalanges = names[-4:]  # the three bones of H_D's chain, then the tip
        for k in range(3):
            j = idx[phalanges[k]]
            if k == 2:
                rest_len = mesh.distal_length[d]
            else:
                rest_len = np.linalg.norm(mesh.joint_pos[idx[phalanges[k + 1]]] - mesh.joint_pos[j])
            scale = np.array([girth, shape.bone_lengths_m[d, k] / rest_len, girth])
            out[j] = _affine(
                bones_R[d, k], joints_H[chain[k]], scale, mesh.joint_rot[j], mesh.joint_pos[j]
            )
        out[idx[phalanges[3]]] = out[idx[phalanges[2]]]
        if d > 0:  # the metacarpal: carpal end carried by the palm, distal end at the knuckle
            j = idx[names[0]]
            start_rest = mesh.joint_pos[j]
            end_rest = mesh.joint_pos[idx[names[1]]]
            start = palm_scale * start_rest
            end = joints_H[chain[0]]
            dorsal = np.array([1.0, 0.0, 0.0])
            R_rest = _bone_frame(end_rest - start_rest, dorsal)
            R_now = _bone_frame(end - start, dorsal)
            ratio = np.linalg.norm(end - start) / np.linalg.norm(end_rest - start_rest)
            scale = np.array([size * mesh_shape.palm_thickness, ratio, girth])
            out[j] = _affine(R_now, start, scale, R_rest, start_rest)
    return out


def pose_hand_mesh(
    angles: FloatArray,
    shape: HandShape,
    R_Sc_H: FloatArray,
    p_Sc_H: FloatArray,
    mesh_shape: MeshShape | None = None,
    mesh: HandMesh | None = None,
) -> FloatArray:
    """Vertices of the posed hand in the camera frame (linear-blend skinning).

    Parameters
    ----------
    angles : (21,) array, rad
        H_G angles.
    shape : HandShape
        Bone lengths and palm layout of the subject.
    R_Sc_H : (3, 3) array
        Hand frame orientation in the camera frame.
    p_Sc_H : (3,) array, m
        Wrist centre (origin of H) in the camera frame.
    mesh_shape : MeshShape, optional
        Finger girth and palm thickness (default: the mesh's).
    mesh : HandMesh, optional
        The rest mesh (default: :func:`load_hand_mesh`).

    Returns
    -------
    (V, 3) float64, m
        Posed vertices in Sc; ``mesh.faces`` indexes them.
    """
    mesh = mesh or load_hand_mesh()
    transforms = joint_transforms(mesh, np.asarray(angles, float), shape, mesh_shape or MeshShape())
    per_vertex = np.einsum("vk,vkij->vij", mesh.joint_weight, transforms[mesh.joint_index])
    posed_H = np.einsum("vij,vj->vi", per_vertex[:, :, :3], mesh.vertices) + per_vertex[:, :, 3]
    return posed_H @ np.asarray(R_Sc_H, float).T + np.asarray(p_Sc_H, float)
