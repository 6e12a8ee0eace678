"""The observed surface and the free-space carving of estimated joints
(:mod:`handctl.perception.surface`)."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.errors import ShapeError
from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.surface import (
    JOINT_UNDER_SKIN_M,
    carve_free_space,
    surface_depth_m,
)

INTR = CameraIntrinsics(640, 480, 600.0, 600.0, 320.0, 240.0)
SLAB_MM = 500  # a finger-like slab at 0.5 m: rows 200-279, columns 300-339
BACKGROUND_MM = 1500


def _scene() -> np.ndarray:
    depth = np.full(INTR.shape, BACKGROUND_MM, dtype=np.uint16)
    depth[200:280, 300:340] = SLAB_MM
    return depth


def _at(u: float, v: float, z: float) -> np.ndarray:
    """The camera-frame point at pixel (u, v) and depth z, m."""
    return np.array([(u - INTR.cx) / INTR.fx * z, (v - INTR.cy) / INTR.fy * z, z])


def test_surface_is_the_median_of_the_valid_depths_around_a_pixel() -> None:
    rng = np.random.default_rng(3)
    depth = rng.integers(300, 2000, INTR.shape).astype(np.uint16)
    depth[rng.random(INTR.shape) < 0.4] = 0
    depth[:6, :6] = 0
    uv = np.stack([rng.integers(-4, 644, 400), rng.integers(-4, 484, 400)], axis=1).astype(float)
    uv = np.vstack([uv, [[2.0, 2.0], [np.nan, 5.0]]])
    got = surface_depth_m(depth, uv)
    for (u, v), s in zip(uv, got, strict=True):
        if not (np.isfinite(u) and 0 <= u < 640 and 0 <= v < 480):
            assert np.isnan(s)
            continue
        iu, iv = int(u), int(v)
        win = depth[max(iv - 2, 0) : iv + 3, max(iu - 2, 0) : iu + 3]
        valid = win[win > 0]
        assert (np.isnan(s) and valid.size == 0) or s == pytest.approx(np.median(valid) * 1e-3)
    assert np.isnan(got[-2]) and np.isnan(got[-1])  # a window of holes; a NaN pixel
    with pytest.raises(ShapeError):
        surface_depth_m(depth, np.zeros((3, 3)))


def test_joints_in_the_free_space_are_moved_to_the_surface_and_no_others() -> None:
    depth = _scene()
    s = SLAB_MM * 1e-3
    joints = np.stack(
        [
            _at(320, 240, s + 0.010),  # inside the slab: stays
            _at(320, 240, s + 0.200),  # far behind it (occluded): stays
            _at(320, 240, s - 0.015),  # in front of it: back along its ray
            _at(346, 240, s + 0.010),  # 7 px beside the slab, over the background: sideways
            _at(320, 150, s + 0.010),  # 50 px (42 mm) off it: out of reach, stays
            _at(320, 240, s - 0.004),  # within the sensor's tolerance in front: stays
            [np.nan, np.nan, np.nan],  # no estimate: stays
        ]
    )
    out, moved, stranded = carve_free_space(joints, depth, INTR)
    for j in (0, 1, 4, 5):
        np.testing.assert_array_equal(out[j], joints[j])
        assert moved[j] == 0.0
    assert np.isnan(out[6]).all() and moved[6] == 0.0
    # Only the joint out of reach is left in the free space.
    np.testing.assert_array_equal(stranded, [False, False, False, False, True, False, False])
    # Back along the ray, to a joint's depth under the surface.
    assert out[2, 2] == pytest.approx(s + JOINT_UNDER_SKIN_M)
    np.testing.assert_allclose(np.cross(out[2], joints[2]), 0.0, atol=1e-12)
    # Sideways onto the nearest pixel whose surface it lies on (the slab's window reaches
    # two pixels past its edge), at its own depth (which is under that surface already).
    u, v = INTR.project(out[3][None])[0]
    assert 339 <= u <= 342 and v == pytest.approx(240.0)
    assert out[3, 2] == pytest.approx(joints[3, 2])
    assert moved[3] == pytest.approx(np.linalg.norm(out[3] - joints[3]))
    assert 0.0 < moved[3] < 0.01
    # Every moved joint now lies on the observed surface at its pixel.
    surface = surface_depth_m(depth, INTR.project(out[[2, 3]]))
    assert np.all((out[[2, 3], 2] >= surface) & (out[[2, 3], 2] <= surface + 0.015))


def test_a_joint_over_a_hole_goes_to_the_surface_beside_it() -> None:
    depth = _scene()
    depth[230:250, 310:330] = 0  # a hole in the slab (a Kinect's missing finger pixels)
    s = SLAB_MM * 1e-3
    out, moved, stranded = carve_free_space(_at(320, 240, s + 0.012)[None], depth, INTR)
    assert moved[0] > 0 and not stranded[0]
    (surface,) = surface_depth_m(depth, INTR.project(out))
    assert surface == pytest.approx(s) and out[0, 2] == pytest.approx(s + 0.012)


def test_carving_refuses_bad_shapes() -> None:
    depth = _scene()
    with pytest.raises(ShapeError):
        carve_free_space(np.zeros((23, 2)), depth, INTR)
    with pytest.raises(ShapeError):
        carve_free_space(np.zeros((23, 3)), depth[:-1], INTR)
