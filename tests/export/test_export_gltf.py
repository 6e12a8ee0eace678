"""glTF export checked by readers we did not write: the Khronos glTF validator (npm
``gltf-validator``, run with node; installed by the ``validator`` fixture below into a cache
folder, skipped with the reason when node or npm is absent or the registry cannot be reached)
finds no error and no warning; pygltflib re-reads it, and the joints' world positions composed
from its nodes and animation at keyframes across the take equal handctl's fused joints within
1 mm."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from handctl.cli.main import main
from handctl.export.skeleton import ExportMotion

from helpers.export import rigid_residual_m
from helpers.export_takes import subjects_env

pygltflib = pytest.importorskip("pygltflib", reason="pygltflib (dev extra) reads the glTF back")

VALIDATOR_VERSION = "2.0.0-dev.3.10"
TOLERANCE_M = 1e-3
_VALIDATE_JS = """
const fs = require('fs');
const validator = require(process.argv[2]);
validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[3])), {maxIssues: 0})
  .then((r) => console.log(JSON.stringify(r)),
        (e) => { console.error(String(e)); process.exit(2); });
"""


@pytest.fixture(scope="session")
def validator() -> Path:
    """The Khronos validator's package folder, installed once into
    ``$HANDCTL_TEST_CACHE`` (default ``~/.cache/handctl-tests``)/gltf-validator."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node and npm are needed to run the Khronos glTF validator")
    cache = Path(os.environ.get("HANDCTL_TEST_CACHE", Path.home() / ".cache" / "handctl-tests"))
    prefix = cache / "gltf-validator"
    package = prefix / "node_modules" / "gltf-validator"
    if not (package / "package.json").is_file():
        prefix.mkdir(parents=True, exist_ok=True)
        cmd = [npm, "install", "--no-audit", "--no-fund", "--prefix", str(prefix)]
        try:
            done = subprocess.run(
                [*cmd, f"gltf-validator@{VALIDATOR_VERSION}"],
                capture_output=True,
                text=True,
                timeout=300,
            )
        except subprocess.TimeoutExpired:
            pytest.skip("npm could not install gltf-validator within 5 minutes")
        if done.returncode != 0 or not package.is_dir():
            pytest.skip(f"npm could not install gltf-validator: {done.stderr.strip()[-300:]}")
    return package


@pytest.fixture(scope="module")
def glb(fused_dir: Path, subjects_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("gltf") / "take.glb"
    with subjects_env(subjects_root):
        assert main(["export", str(fused_dir), "--format", "gltf", "--out", str(out), "-q"]) == 0
    return out


def test_khronos_validator_finds_no_issue(glb: Path, validator: Path, tmp_path: Path) -> None:
    script = tmp_path / "validate.js"
    script.write_text(_VALIDATE_JS)
    done = subprocess.run(
        ["node", str(script), str(validator), str(glb)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    issues = report["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]
    info = report["info"]
    assert info["hasSkins"] and info["animationCount"] == 1 and info["totalTriangleCount"] > 0


def _accessor(gltf: object, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}[acc.componentType]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    start = view.byteOffset + (acc.byteOffset or 0)
    data = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return data.reshape(acc.count, width) if width > 1 else data


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q).as_matrix()  # SciPy's order is glTF's: x, y, z, w


def test_pygltflib_rereads_joints_within_1mm(
    glb: Path, motion: ExportMotion, fused_streams: dict[str, np.ndarray]
) -> None:
    from handctl.body.hand import JOINT_NAMES

    gltf = pygltflib.GLTF2().load(str(glb))
    blob = gltf.binary_blob()
    names = [n.name for n in gltf.nodes]
    parent = {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}
    skin = gltf.skins[0]
    assert [names[j] for j in skin.joints][: len(skin.joints)] == names[: len(skin.joints)]
    anim = gltf.animations[0]
    times = _accessor(gltf, blob, anim.samplers[0].input)
    t_s = (motion.t_ns - motion.t_ns[0]) / 1e9
    assert len(times) == len(t_s) and np.allclose(times, t_s, atol=1e-5)
    tracks: dict[tuple[int, str], np.ndarray] = {}
    for ch in anim.channels:
        tracks[(ch.target.node, ch.target.path)] = _accessor(
            gltf, blob, anim.samplers[ch.sampler].output
        )

    def world(k: int) -> dict[str, np.ndarray]:
        R_W: dict[int, np.ndarray] = {}
        p_W: dict[int, np.ndarray] = {}
        for i, node in enumerate(gltf.nodes[: len(skin.joints)]):
            q = tracks.get((i, "rotation"), [node.rotation] * len(times))[k]
            t = tracks.get((i, "translation"), [node.translation] * len(times))[k]
            R, p = _quat_matrix(np.asarray(q, float)), np.asarray(t, float)
            if i in parent:
                R_W[i], p_W[i] = R_W[parent[i]] @ R, p_W[parent[i]] + R_W[parent[i]] @ p
            else:
                R_W[i], p_W[i] = R, p
        return {names[i]: p for i, p in p_W.items()}

    for k in (0, len(times) // 4, len(times) // 2, len(times) - 1):
        pos = world(k)
        got = np.array([pos[n] for n in JOINT_NAMES])
        assert np.linalg.norm(got - motion.joints_W[k], axis=1).max() < TOLERANCE_M
        residual, _ = rigid_residual_m(got, fused_streams["joints_Sc"][k])
        assert residual < TOLERANCE_M


def test_mesh_is_skinned_rigidly_in_metres(glb: Path) -> None:
    gltf = pygltflib.GLTF2().load(str(glb))
    blob = gltf.binary_blob()
    prim = gltf.meshes[0].primitives[0]
    weights = _accessor(gltf, blob, prim.attributes.WEIGHTS_0)
    joints = _accessor(gltf, blob, prim.attributes.JOINTS_0)
    positions = _accessor(gltf, blob, prim.attributes.POSITION)
    assert np.allclose(weights.sum(axis=1), 1.0) and np.all(weights[:, 0] == 1.0)
    assert joints[:, 0].max() < len(gltf.skins[0].joints)
    # An arm and hand in metres: the mesh spans tens of centimetres, not metres or millimetres.
    extent = positions.max(axis=0) - positions.min(axis=0)
    assert 0.3 < extent.max() < 2.0
    ibm = _accessor(gltf, blob, gltf.skins[0].inverseBindMatrices).reshape(-1, 4, 4)
    assert np.allclose(ibm[:, :, 3], [0, 0, 0, 1], atol=1e-6)  # column-major: last row
