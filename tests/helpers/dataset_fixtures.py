"""Small fixtures of the public hand-pose dataset formats, written by the tests themselves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.datasets import nyu
from handctl.perception.joint_maps import NYU_SUBSET_OF_36


def hand_points(intr: CameraIntrinsics, k: int, seed: int = 0) -> np.ndarray:
    """k distinct points (m) in front of the camera, inside its view, around 0.6 m."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.55, 0.65, k)
    u = rng.uniform(0.3, 0.7, k) * intr.width
    v = rng.uniform(0.3, 0.7, k) * intr.height
    return np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=1)


def depth_frame(intr: CameraIntrinsics, seed: int = 0) -> np.ndarray:
    """A frame with a wall at 1.5 m, a near blob at 0.6 m and a hole: uint16 mm."""
    rng = np.random.default_rng(seed)
    d = np.full(intr.shape, 1500, dtype=np.uint16)
    h, w = intr.shape
    blob = d[h // 3 : 2 * h // 3, w // 3 : 2 * w // 3]
    blob[:] = 600 + rng.integers(0, 20, blob.shape)
    d[:5, :5] = 0
    return d


def to_uvd(points: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    uv = intr.project(points)
    return np.concatenate([uv, points[:, 2:] * 1000.0], axis=1)


def write_png16(path: Path, depth: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), depth)


def line(values: np.ndarray) -> str:
    return " ".join(f"{v:.6f}" for v in values.ravel())


def write_nyu(
    folder: Path, n: int = 2, *, mat: bool = False, colour: bool = False
) -> list[np.ndarray]:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    points = [hand_points(nyu.INTRINSICS, 14, seed=i) for i in range(n)]
    table = np.zeros((1, n, 36, 3))
    for i, pts in enumerate(points):
        depth = depth_frame(nyu.INTRINSICS, seed=i)
        bgr = np.zeros((*depth.shape, 3), dtype=np.uint8)
        bgr[:, :, 0] = depth & 0xFF
        bgr[:, :, 1] = depth >> 8
        bgr[:, :, 2] = 7  # the red channel carries nothing
        name = f"depth_1_{i + 1:07d}"
        assert cv2.imwrite(str(folder / f"{name}.png"), bgr)
        if colour:
            rgb = np.full_like(bgr, 90)
            assert cv2.imwrite(str(folder / f"rgb_1_{i + 1:07d}.png"), rgb)
        uvd = to_uvd(pts, nyu.INTRINSICS)
        if mat:
            table[0, i, list(NYU_SUBSET_OF_36)] = uvd
        else:
            (folder / f"{name}.joints_uvd.txt").write_text(line(uvd) + "\n")
    if mat:
        from scipy.io import savemat

        savemat(str(folder / "joint_data.mat"), {"joint_uvd": table})
    return points
