"""Pinhole model of the simulated camera: projection convention, view test, rays, scaling."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.errors import ShapeError
from handctl.geometry.camera import CameraIntrinsics, realsense_d435_depth

INTR = CameraIntrinsics(width=64, height=48, fx=50.0, fy=55.0, cx=31.0, cy=24.5)


def test_camera_matrix_and_projection_follow_opencv() -> None:
    k = INTR.K
    assert k.shape == (3, 3)
    assert np.array_equal(k, [[50.0, 0.0, 31.0], [0.0, 55.0, 24.5], [0.0, 0.0, 1.0]])
    p = np.array([0.1, -0.2, 2.0])
    uv = INTR.project(p)
    assert uv == pytest.approx([50.0 * 0.05 + 31.0, 55.0 * -0.1 + 24.5])
    # The principal ray lands on the principal point; same as K @ p / z.
    assert INTR.project([0.0, 0.0, 1.0]) == pytest.approx([31.0, 24.5])
    hom = k @ p
    assert uv == pytest.approx(hom[:2] / hom[2])


def test_project_keeps_leading_shape_and_rejects_bad_input() -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5, 7, 3)) + np.array([0.0, 0.0, 3.0])
    assert INTR.project(pts).shape == (5, 7, 2)
    assert np.all(np.isnan(INTR.project([0.0, 0.0, -1.0])))
    assert np.all(np.isnan(INTR.project([0.1, 0.0, 0.0])))
    with pytest.raises(ShapeError):
        INTR.project(np.zeros((4, 2)))


def test_in_view_uses_pixel_edges_and_margin() -> None:
    z = 2.0

    # u = -0.5 is the left edge of pixel 0; just outside it is out of view.
    def at(u: float, v: float) -> np.ndarray:
        return np.array([(u - INTR.cx) / INTR.fx * z, (v - INTR.cy) / INTR.fy * z, z])

    pts = np.stack([at(-0.5, 10), at(-0.51, 10), at(63.5, 47.5), at(63.6, 10), at(10, 47.6)])
    assert INTR.in_view(pts).tolist() == [True, False, True, False, False]
    assert INTR.in_view(at(2.0, 10.0), margin_px=3.0) == np.False_
    assert INTR.in_view(at(3.0, 10.0), margin_px=3.0) == np.True_
    behind = at(10.0, 10.0) * -1.0
    assert not INTR.in_view(behind)


def test_pixel_rays_project_back_to_their_pixel() -> None:
    rays = INTR.pixel_rays()
    assert rays.shape == (48, 64, 3) and rays.dtype == np.float32
    assert np.all(rays[..., 2] == 1.0)
    assert INTR.pixel_rays() is rays  # cached
    assert not rays.flags.writeable
    rng = np.random.default_rng(1)
    z = rng.uniform(0.2, 5.0, size=rays.shape[:2])
    uv = INTR.project(rays.astype(np.float64) * z[..., None])
    vv, uu = np.mgrid[0:48, 0:64]
    assert np.allclose(uv[..., 0], uu, atol=1e-4)
    assert np.allclose(uv[..., 1], vv, atol=1e-4)


def test_scaled_keeps_pixel_edges_aligned() -> None:
    fine = INTR.scaled(3.0)
    assert (fine.width, fine.height) == (192, 144)
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(20, 3)) * 0.3 + [0.0, 0.0, 2.0]
    uv, uv_fine = INTR.project(pts), fine.project(pts)
    assert np.allclose(uv_fine, 3.0 * (uv + 0.5) - 0.5)
    # The image border maps to the image border.
    assert fine.in_view(pts).tolist() == INTR.in_view(pts).tolist()


def test_realsense_d435_depth_nominal() -> None:
    intr = realsense_d435_depth()
    assert (intr.width, intr.height) == (640, 480)
    assert intr.fx == intr.fy and 380.0 < intr.fx < 390.0
    # ~80 x 64 degree field of view, as the D435 reports at 640x480.
    hfov = np.degrees(2 * np.arctan(intr.width / 2 / intr.fx))
    vfov = np.degrees(2 * np.arctan(intr.height / 2 / intr.fy))
    assert hfov == pytest.approx(79.6, abs=0.5) and vfov == pytest.approx(64.0, abs=0.5)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 0},
        {"fx": 0.0},
        {"fy": -1.0},
        {"cx": float("nan")},
    ],
)
def test_invalid_intrinsics_raise(kwargs: dict[str, float]) -> None:
    base = {"width": 10, "height": 10, "fx": 5.0, "fy": 5.0, "cx": 4.5, "cy": 4.5}
    base.update(kwargs)
    with pytest.raises(ValueError):
        CameraIntrinsics(**base)  # type: ignore[arg-type]
