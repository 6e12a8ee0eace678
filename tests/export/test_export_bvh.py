"""BVH export read back by bvhio (an independent parser with its own forward kinematics): every
hand joint at frames across the take equals handctl's fused joint within 1 mm; the hierarchy's
offsets are the calibrated lengths in centimetres; the frame time is the chosen rate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.cli.main import main
from handctl.export.skeleton import ExportMotion

from helpers.export import rigid_residual_m

bvhio = pytest.importorskip("bvhio", reason="bvhio (dev extra) reads the BVH back")
glm = pytest.importorskip("glm", reason="PyGLM comes with bvhio")

TOLERANCE_M = 1e-3


def _bvh_joints(path: Path, frames: list[int]) -> dict[int, dict[str, np.ndarray]]:
    """World position (m) of every joint and End Site, as bvhio computes it, at ``frames``."""
    container = bvhio.readAsBvh(str(path))
    end_sites: dict[str, object] = {}

    def collect(joint: object) -> None:
        if not joint.Children:
            end_sites[joint.Name] = glm.vec3(joint.EndSite)
        for child in joint.Children:
            collect(child)

    collect(container.Root)
    root = bvhio.readAsHierarchy(str(path))
    out = {}
    for f in frames:
        root.loadPose(f)
        pos = {}
        for joint, _, _ in root.layout():
            pos[joint.Name] = np.array(joint.PositionWorld) / 100.0
            if joint.Name in end_sites:
                # bvhio's joint frame is the BVH frame turned by its rest rotation.
                local = glm.inverse(joint.RestPose.Rotation) * end_sites[joint.Name]
                pos[joint.Name + "/end"] = np.array(joint.pointToWorld(local)) / 100.0
        out[f] = pos
    return out


def test_bvh_read_by_bvhio_matches_fused_joints(
    fused_dir: Path, motion: ExportMotion, fused_streams: dict[str, np.ndarray], tmp_path: Path
) -> None:
    from handctl.body.hand import JOINT_NAMES
    from handctl.export.bvh import frame_indices
    from handctl.geometry import matrix_from_quaternion

    out = tmp_path / "take.bvh"
    assert main(["export", str(fused_dir), "--format", "bvh", "--out", str(out), "-q"]) == 0
    container = bvhio.readAsBvh(str(out))
    estimate, rate = frame_indices(motion.t_ns, None)
    assert container.FrameCount == len(estimate)
    assert container.FrameTime == pytest.approx(1.0 / rate, rel=1e-6)
    # The fused stream runs at about 90 Hz (60 Hz glove plus 30 Hz camera estimates).
    assert 80 <= rate <= 100

    frames = [0, 1, len(estimate) // 3, len(estimate) // 2, len(estimate) - 1]
    parsed = _bvh_joints(out, frames)
    tip_parent = {f"{d}_j3": f"{d}_j2/end" for d in ("thumb", "index", "middle", "ring", "pinky")}
    worst = 0.0
    for f in frames:
        k = estimate[f]
        got = np.array([parsed[f][tip_parent.get(n, n)] for n in JOINT_NAMES])
        # handctl's fused joints in the export frame...
        worst = max(worst, float(np.linalg.norm(got - motion.joints_W[k], axis=1).max()))
        # ...are the fused joints of fused.mcap (camera frame), moved rigidly, in metres,
        residual, R_W_Sc = rigid_residual_m(got, fused_streams["joints_Sc"][k])
        assert residual < TOLERANCE_M
        # with W's +Y the global up as the head IMU saw it (camera frame by the nominal rig).
        from handctl.fusion.setup import NOMINAL_R_SH_SC

        j = int(np.argmin(np.abs(fused_streams["head_t_ns"] - fused_streams["t_ns"][k])))
        R_G_Sc = matrix_from_quaternion(fused_streams["head_q"][j]) @ NOMINAL_R_SH_SC
        up_Sc = R_G_Sc.T @ np.array([0.0, 0.0, 1.0])
        assert np.degrees(np.arccos(np.clip(R_W_Sc[1] @ up_Sc, -1, 1))) < 2.0
    assert worst < TOLERANCE_M


def test_bvh_hierarchy_is_the_calibrated_skeleton_in_cm(fused_dir: Path, tmp_path: Path) -> None:
    from handctl.export.take import load_fused_take

    out = tmp_path / "take.bvh"
    assert main(["export", str(fused_dir), "-f", "bvh", "--out", str(out), "-q"]) == 0
    take = load_fused_take(fused_dir)
    container = bvhio.readAsBvh(str(out))
    joints = {j.Name: j for j in _walk(container.Root)}
    seg = take.calibration.segments
    assert np.allclose(joints["forearm"].Offset, (0.0, 100 * seg.l5, 0.0), atol=1e-5)
    assert np.allclose(joints["upper_arm"].Offset, (100 * seg.l4, 100 * seg.l3, 0.0), atol=1e-5)
    # The profile's hand (0.205 m long), not the default one: its index phalanges.
    bones = take.hand_shape.bone_lengths_m
    assert take.sources.hand_shape == "profile"
    assert joints["index_j1"].Offset[1] == pytest.approx(100 * bones[1, 0], abs=1e-5)
    assert list(joints["index_j1"].Channels) == ["Zrotation", "Xrotation", "Yrotation"]
    assert list(joints["hand"].Channels)[:3] == ["Xposition", "Yposition", "Zposition"]
    # trunk, head, upper arm, forearm, hand; three joints per digit; wrist nodes and palm.
    assert len(joints) == 5 + 5 * 3 + 3


def _walk(joint: object) -> list[object]:
    out = [joint]
    for child in joint.Children:
        out += _walk(child)
    return out


def test_bvh_frame_rate_option(fused_dir: Path, motion: ExportMotion, tmp_path: Path) -> None:
    out = tmp_path / "slow.bvh"
    assert main(["export", str(fused_dir), "--out", str(out), "--fps", "30", "-q"]) == 0
    container = bvhio.readAsBvh(str(out))
    duration = (motion.t_ns[-1] - motion.t_ns[0]) / 1e9
    assert container.FrameTime == pytest.approx(1 / 30, rel=1e-6)
    assert container.FrameCount == int(np.floor(duration * 30 + 1e-9)) + 1


def test_frames_show_the_nearest_estimate() -> None:
    from handctl.errors import ConfigError
    from handctl.export.bvh import frame_indices

    ms = 1_000_000
    t = np.array([0, 10, 11, 30], dtype=np.int64) * ms
    idx, rate = frame_indices(t, 100.0)
    assert rate == 100.0 and idx.tolist() == [0, 1, 2, 3]  # 20 ms: 11 is nearer than 30
    idx, rate = frame_indices(t, None)  # 3 intervals in 30 ms: 100 Hz
    assert rate == 100.0 and idx.tolist() == [0, 1, 2, 3]
    assert frame_indices(t, 50.0)[0].tolist() == [0, 2]  # 0 and 20 ms
    with pytest.raises(ConfigError, match="positive"):
        frame_indices(t, 0.0)
