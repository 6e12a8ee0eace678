"""Shared helpers of the perception tests: simulated frames, the NYU frame, tiny weights."""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from handctl.geometry.camera import CameraIntrinsics

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
NYU_DIR = DATA / "nyu"
NYU_INTRINSICS = CameraIntrinsics(640, 480, 588.03, 587.07, 320.0, 240.0)


def nyu_frame() -> tuple[np.ndarray, np.ndarray]:
    """The NYU depth frame (480, 640) uint16 mm and its 14 labelled joints (u, v, d mm)."""
    import cv2

    image = cv2.imread(str(NYU_DIR / "depth_1_0000001.png"), cv2.IMREAD_UNCHANGED)
    depth = ((image[:, :, 1].astype(np.uint16) << 8) | image[:, :, 0]).astype(np.uint16)
    uvd = np.loadtxt(NYU_DIR / "depth_1_0000001.joints_uvd.txt").reshape(-1, 3)
    return depth, uvd


def sim_frames(
    subject: str,
    scenario: str,
    times_s: np.ndarray,
    *,
    duration_s: float = 30.0,
    seed: int = 5,
    fingers: str = "library",
) -> list[tuple[np.ndarray, np.ndarray, int, CameraIntrinsics]]:
    """Rendered frames of a simulated take: (depth_mm, true joints_Sc, view state, intrinsics);
    ``fingers`` is the take's ``sim.fingers``."""
    from handctl.config.rig import SimConfig
    from handctl.sim.depth_render import render_depth
    from handctl.sim.world import SimWorld, joint_visibility

    sim = SimConfig(subject=subject, scenario=scenario, seed=seed, fingers=fingers)
    world = SimWorld(sim, duration_s)
    states = world.motion.at(np.asarray(times_s, dtype=float))
    joints = states.to_camera(states.hand_joints_G(world.subject.hand))
    rng = np.random.default_rng(seed)
    out = []
    for i in range(len(times_s)):
        frame = render_depth(world.scene(states[i], joints[i]), world.intrinsics, rng)
        _, view = joint_visibility(joints[i], frame.depth_mm, frame.labels, world.intrinsics)
        out.append((frame.depth_mm, joints[i], int(view), world.intrinsics))
    return out


def write_tiny_weights(folder: Path, *, input_size: int = 32, width: int = 4) -> Path:
    """A randomly initialised network saved as weights + sidecar; returns the ``.pt`` path."""
    import torch

    from handctl.perception.network import NetworkConfig, build_network

    torch.manual_seed(0)
    config = NetworkConfig(input_size=input_size, width=width, top_k=8)
    model = build_network(config)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "tiny.pt"
    torch.save(model.state_dict(), path)
    path.with_suffix(".json").write_text(json.dumps({"network": asdict(config)}))
    return path
