"""The simulated depth camera: exact geometry, z-buffer and labels, and the D435 error model."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import realsense_d435_depth
from handctl.sim.depth_render import (
    Box,
    DepthNoise,
    Scene,
    Surface,
    depth_to_points,
    render_depth,
    save_depth_png,
)

INTR = realsense_d435_depth()
RAYS = INTR.pixel_rays().astype(np.float64)
EXACT = DepthNoise.off()
WALL_2M = np.array([[0.0, 0.0, -1.0, -2.0]])  # z = 2 m


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def sphere_depth(centre: np.ndarray, radius: float) -> np.ndarray:
    """Analytic first-hit depth of a sphere per pixel, float64 metres, inf = miss."""
    c = np.asarray(centre, dtype=np.float64)
    a = np.einsum("hwi,hwi->hw", RAYS, RAYS)
    b = RAYS @ c
    disc = b * b - a * (c @ c - radius * radius)
    with np.errstate(invalid="ignore"):
        t = (b - np.sqrt(disc)) / a
    return np.where(disc >= 0, t, np.inf)


def capsule_mask(a: np.ndarray, b: np.ndarray, radius: float) -> np.ndarray:
    """Pixels whose forward ray passes within ``radius`` of segment AB, bool (H, W).

    Brute force, independent of the renderer's quadratics: the squared distance from P(s) =
    A + s (B - A) to a ray, |P|^2 - max(P . d, 0)^2, is convex in s, so a ternary search over
    s in [0, 1] finds its minimum.
    """
    d = RAYS / np.linalg.norm(RAYS, axis=-1, keepdims=True)
    ba = b - a
    ad, bad = d @ a, d @ ba

    def dist2(s: np.ndarray) -> np.ndarray:
        p2 = a @ a + 2 * s * (a @ ba) + s * s * (ba @ ba)
        return p2 - np.maximum(ad + s * bad, 0.0) ** 2

    lo, hi = np.zeros(d.shape[:2]), np.ones(d.shape[:2])
    for _ in range(60):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        left = dist2(m1) < dist2(m2)
        hi = np.where(left, m2, hi)
        lo = np.where(left, lo, m1)
    return dist2(0.5 * (lo + hi)) <= radius * radius


def distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ba = b - a
    s = np.clip(((p - a) @ ba) / (ba @ ba), 0.0, 1.0)
    return np.linalg.norm(p - a - s[..., None] * ba, axis=-1)


# ---------------------------------------------------------------------------------------------
# geometry


def test_sphere_renders_at_its_analytic_depth() -> None:
    centre, radius = np.array([0.05, -0.03, 0.45]), 0.04
    scene = Scene(spheres=[centre], sphere_radii=[radius], sphere_labels=[Surface.HAND])
    out = render_depth(scene, INTR, rng(), EXACT)
    truth = sphere_depth(centre, radius)
    hit = np.isfinite(truth)
    assert np.array_equal(out.labels == Surface.HAND, hit)
    assert out.hand_pixels == int(hit.sum()) == out.hand_valid_pixels
    err = out.depth_mm[hit] - truth[hit] * 1e3
    assert np.abs(err).max() <= 0.5 + 1e-3  # nothing but the 1 mm quantisation
    assert out.depth_mm[~hit].max() == 0  # no background: no data


def test_sphere_with_sensor_noise_stays_within_noise() -> None:
    centre, radius = np.array([0.0, 0.0, 0.6]), 0.05
    scene = Scene(spheres=[centre], sphere_radii=[radius], sphere_labels=[Surface.HAND])
    noise = replace(DepthNoise(), hole_fraction=0.0, flying_pixel_prob=0.0, stereo_shadow=False)
    out = render_depth(scene, INTR, rng(3), noise)
    truth = sphere_depth(centre, radius) * 1e3
    hit = np.isfinite(truth)
    sigma_mm = 1e3 * float(noise.sigma_m(0.6, INTR.fx))
    err = out.depth_mm[hit].astype(float) - truth[hit]
    assert np.abs(err).max() < 5 * sigma_mm + 0.5
    assert err.std() > 0.5 * sigma_mm  # the noise is really there


def test_capsule_silhouette_and_surface_are_exact() -> None:
    a, b, radius = np.array([-0.08, 0.02, 0.40]), np.array([0.06, -0.05, 0.55]), 0.012
    scene = Scene(
        capsules_a=[a], capsules_b=[b], capsule_radii=[radius], capsule_labels=[Surface.HAND]
    )
    out = render_depth(scene, INTR, rng(), EXACT)
    mask = capsule_mask(a, b, radius)
    hand = out.labels == Surface.HAND
    # float32 ray casting may disagree with the float64 closest approach on grazing rays only.
    assert np.count_nonzero(hand != mask) <= 3
    pts = depth_to_points(out.depth_mm, INTR).astype(np.float64)[hand]
    dist = distance_to_segment(pts, a, b)
    assert np.abs(dist - radius).max() < 1.5e-3  # on the surface, to the 1 mm quantisation


def test_capsule_pointing_at_the_camera_shows_its_cap() -> None:
    # The axis runs along the principal ray: the camera is inside the infinite cylinder.
    a, b, radius = np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.3]), 0.02
    scene = Scene(
        capsules_a=[a], capsules_b=[b], capsule_radii=[radius], capsule_labels=[Surface.HAND]
    )
    out = render_depth(scene, INTR, rng(), EXACT)
    truth = sphere_depth(b, radius)  # the near cap is all that can be seen
    hit = np.isfinite(truth)
    assert np.count_nonzero((out.labels == Surface.HAND) != hit) <= 2
    both = hit & (out.depth_mm > 0)
    assert np.abs(out.depth_mm[both] - truth[both] * 1e3).max() <= 0.5 + 1e-3


def test_primitive_crossing_the_camera_plane_renders_its_front_part() -> None:
    a, b, radius = np.array([0.12, 0.05, -0.3]), np.array([0.12, 0.05, 0.6]), 0.03
    scene = Scene(
        capsules_a=[a], capsules_b=[b], capsule_radii=[radius], capsule_labels=[Surface.HAND]
    )
    out = render_depth(scene, INTR, rng(), EXACT)
    mask = capsule_mask(a, b, radius)
    assert mask.sum() > 1000
    assert np.count_nonzero((out.labels == Surface.HAND) != mask) <= 5


def test_box_face_depth_and_plane_depth_are_exact() -> None:
    box = Box(
        centre=np.array([0.0, 0.0, 0.6]),
        R_Sc_box=np.eye(3),
        half_extents=np.array([0.1, 0.08, 0.05]),
        label=Surface.OCCLUDER,
    )
    floor = [0.0, -1.0, 0.0, -0.5]  # y = 0.5 m (y points down)
    out = render_depth(Scene(boxes=[box], planes=[WALL_2M[0], floor]), INTR, rng(), EXACT)
    occ = out.labels == Surface.OCCLUDER
    # The front face z = 0.55 spans |x| <= 0.1, |y| <= 0.08 at that depth.
    front = (np.abs(RAYS[..., 0] * 0.55) < 0.099) & (np.abs(RAYS[..., 1] * 0.55) < 0.079)
    assert np.all(occ[front]) and np.all(out.depth_mm[front] == 550)
    bg = out.labels == Surface.BACKGROUND
    assert np.all(bg | occ)
    z_floor = np.where(RAYS[..., 1] > 0, 0.5 / np.maximum(RAYS[..., 1], 1e-12), np.inf)
    z_true = np.minimum(2.0, z_floor) * 1e3
    assert np.abs(out.depth_mm[bg] - z_true[bg]).max() <= 0.5 + 1e-3


def test_box_between_camera_and_hand_hides_the_hand() -> None:
    hand = {"spheres": [[0.0, 0.0, 0.5]], "sphere_radii": [0.05], "sphere_labels": [Surface.HAND]}
    visible = render_depth(Scene(**hand, planes=WALL_2M), INTR, rng(), EXACT)
    assert visible.hand_pixels > 3000

    book = Box(np.array([0.0, 0.0, 0.3]), np.eye(3), np.array([0.08, 0.1, 0.01]))
    hidden = render_depth(Scene(**hand, boxes=[book], planes=WALL_2M), INTR, rng(), EXACT)
    assert hidden.hand_pixels == 0
    assert np.all(hidden.labels[visible.labels == Surface.HAND] == Surface.OCCLUDER)
    assert np.all(hidden.depth_mm[hidden.labels == Surface.OCCLUDER] <= 0.32e3)

    # Moved aside, the box hides only part of the hand.
    aside = Box(np.array([0.05, 0.0, 0.3]), np.eye(3), np.array([0.03, 0.1, 0.01]))
    partial = render_depth(Scene(**hand, boxes=[aside], planes=WALL_2M), INTR, rng(), EXACT)
    assert 0 < partial.hand_pixels < visible.hand_pixels
    # The box covers the right of the sphere (x/z > 0.067): what remains lies left of centre.
    cols = np.nonzero(partial.labels == Surface.HAND)[1]
    assert cols.max() < INTR.cx + INTR.fx * 0.067 + 1


def test_hand_outside_the_field_of_view_gives_no_hand_pixels() -> None:
    for centre in ([0.6, 0.0, 0.4], [0.0, -0.5, 0.4], [0.0, 0.0, -0.4]):
        scene = Scene(
            spheres=[centre], sphere_radii=[0.05], sphere_labels=[Surface.HAND], planes=WALL_2M
        )
        out = render_depth(scene, INTR, rng(), DepthNoise())
        assert out.hand_pixels == 0 and out.hand_valid_pixels == 0
        assert not np.any(out.labels == Surface.HAND)
    # Half out of view: some hand pixels, touching the border.
    scene = Scene(spheres=[[0.33, 0.0, 0.4]], sphere_radii=[0.05], sphere_labels=[Surface.HAND])
    out = render_depth(scene, INTR, rng(), EXACT)
    assert out.hand_pixels > 0 and np.any(out.labels[:, -1] == Surface.HAND)


def test_labels_of_distinct_planes_follow_the_nearest_plane() -> None:
    floor = [0.0, -1.0, 0.0, -0.5]
    planes = np.array([WALL_2M[0], floor])
    scene = Scene(planes=planes, plane_labels=[Surface.BACKGROUND, Surface.OCCLUDER])
    out = render_depth(scene, INTR, rng(), EXACT)
    floor_nearer = (RAYS[..., 1] > 0) & (0.5 / np.maximum(RAYS[..., 1], 1e-12) < 2.0)
    assert np.array_equal(out.labels == Surface.OCCLUDER, floor_nearer)


def test_camera_inside_a_primitive_skips_it() -> None:
    scene = Scene(
        spheres=[[0.0, 0.0, 0.01]],
        sphere_radii=[0.05],
        sphere_labels=[Surface.HAND],
        boxes=[Box(np.zeros(3), np.eye(3), np.array([0.1, 0.1, 0.1]))],
        planes=WALL_2M,
    )
    out = render_depth(scene, INTR, rng(), EXACT)
    assert out.hand_pixels == 0 and np.all(out.depth_mm == 2000)


# ---------------------------------------------------------------------------------------------
# sensor model


def wall_noise(z: float, seed: int) -> np.ndarray:
    noise = replace(DepthNoise(), hole_fraction=0.0, stereo_shadow=False)
    out = render_depth(Scene(planes=[[0.0, 0.0, -1.0, -z]]), INTR, rng(seed), noise)
    return out.depth_mm.astype(float) - z * 1e3


def test_axial_noise_grows_with_z_squared() -> None:
    sigmas = {z: wall_noise(z, 7).std() for z in (0.7, 1.4, 2.8)}
    model = DepthNoise()
    for z, s in sigmas.items():
        expected = 1e3 * float(model.sigma_m(z, INTR.fx))
        # Quantisation to 1 mm adds 1/12 mm^2 of variance.
        assert np.sqrt(max(s**2 - 1 / 12, 0)) == pytest.approx(expected, rel=0.1)
    assert sigmas[1.4] / sigmas[0.7] == pytest.approx(4.0, rel=0.15)
    assert sigmas[2.8] / sigmas[1.4] == pytest.approx(4.0, rel=0.1)


def test_render_is_deterministic_for_the_same_seed() -> None:
    scene = Scene(
        spheres=[[0.02, 0.0, 0.4]],
        sphere_radii=[0.04],
        sphere_labels=[Surface.HAND],
        boxes=[Box(np.array([0.1, 0.05, 0.3]), np.eye(3), np.array([0.02, 0.02, 0.02]))],
        planes=WALL_2M,
    )
    one = render_depth(scene, INTR, rng(11))
    two = render_depth(scene, INTR, rng(11))
    other = render_depth(scene, INTR, rng(12))
    assert np.array_equal(one.depth_mm, two.depth_mm)
    assert np.array_equal(one.labels, two.labels)
    assert not np.array_equal(one.depth_mm, other.depth_mm)
    assert np.array_equal(one.labels, other.labels)  # truth does not depend on the noise


def test_range_limits_read_zero() -> None:
    near = render_depth(Scene(planes=[[0.0, 0.0, -1.0, -0.15]]), INTR, rng(), DepthNoise())
    assert np.all(near.depth_mm == 0)
    far = render_depth(Scene(planes=[[0.0, 0.0, -1.0, -12.0]]), INTR, rng(), DepthNoise())
    assert np.all(far.depth_mm == 0)
    assert np.all(far.labels == Surface.BACKGROUND)  # labels are the truth, before range limits


def test_stereo_shadow_lies_left_of_near_objects() -> None:
    # A box face parallel to the image: its left edge is at exactly z_f.
    z_f, z_b = 0.4, 2.0
    noise = replace(DepthNoise.off(), stereo_shadow=True)
    box = Box(np.array([0.0, 0.0, z_f + 0.02]), np.eye(3), np.array([0.05, 0.05, 0.02]))
    out = render_depth(Scene(boxes=[box], planes=WALL_2M), INTR, rng(), noise)
    row = round(INTR.cy)
    box_cols = np.nonzero(out.labels[row] == Surface.OCCLUDER)[0]
    invalid = np.nonzero(out.depth_mm[row] == 0)[0]
    left, right = box_cols.min(), box_cols.max()
    shadow = invalid[(invalid > 40) & (invalid < left)]
    assert not np.any(invalid > right)  # nothing on the right side
    assert shadow.max() == left - 1  # the shadow touches the object
    assert np.all(np.diff(shadow) == 1)
    # Width: the disparity difference f b (1/z_f - 1/z_b) pixels, plus the half pixel the
    # object's footprint reaches into the right image.
    width = INTR.fx * noise.baseline_m * (1 / z_f - 1 / z_b) + 0.5
    assert shadow.size == pytest.approx(width, abs=1.0)
    # The band at the left border is as wide as the disparity of the wall.
    band = invalid[invalid < 40]
    assert band.size == pytest.approx(INTR.fx * noise.baseline_m / z_b, abs=1.0)
    assert np.all(band == np.arange(band.size))


def test_flying_pixels_sit_between_foreground_and_background() -> None:
    scene = Scene(
        spheres=[[0.0, 0.0, 0.5]], sphere_radii=[0.06], sphere_labels=[Surface.HAND], planes=WALL_2M
    )
    clean = render_depth(scene, INTR, rng(1), EXACT)
    flying = render_depth(scene, INTR, rng(1), replace(EXACT, flying_pixel_prob=1.0))
    changed = flying.depth_mm != clean.depth_mm
    assert 100 < changed.sum() < 2000
    # Every changed pixel was background next to the sphere and now lies between both surfaces.
    assert np.all(flying.labels[changed] == Surface.BACKGROUND)
    d = flying.depth_mm[changed]
    assert np.all((d >= 440) & (d <= 2000))
    assert np.mean((d > 460) & (d < 1990)) > 0.8


def test_holes_cover_about_the_requested_fraction() -> None:
    noise = replace(DepthNoise.off(), hole_fraction=0.02)
    out = render_depth(Scene(planes=WALL_2M), INTR, rng(4), noise)
    assert np.mean(out.depth_mm == 0) == pytest.approx(0.02, rel=0.3)
    assert np.all(out.labels == Surface.BACKGROUND)  # labels are before holes


def test_depth_to_points_round_trip() -> None:
    scene = Scene(
        spheres=[[0.03, 0.02, 0.5]],
        sphere_radii=[0.08],
        sphere_labels=[Surface.HAND],
        planes=WALL_2M,
    )
    out = render_depth(scene, INTR, rng(2))
    pts = depth_to_points(out.depth_mm, INTR)
    assert pts.shape == (480, 640, 3) and pts.dtype == np.float32
    valid = out.depth_mm > 0
    assert np.all(pts[~valid] == 0)
    uv = INTR.project(pts[valid].astype(np.float64))
    vv, uu = np.nonzero(valid)
    assert np.allclose(uv[:, 0], uu, atol=1e-3) and np.allclose(uv[:, 1], vv, atol=1e-3)
    assert np.allclose(pts[valid][:, 2] * 1e3, out.depth_mm[valid], atol=1e-3)
    with pytest.raises(ShapeError):
        depth_to_points(out.depth_mm[:10], INTR)


def test_save_depth_png_writes_a_viewable_image(tmp_path: Path) -> None:
    import cv2

    scene = Scene(
        spheres=[[0.0, 0.0, 0.5]], sphere_radii=[0.08], sphere_labels=[Surface.HAND], planes=WALL_2M
    )
    out = render_depth(scene, INTR, rng())
    path = save_depth_png(tmp_path / "frame", out.depth_mm, out.labels)
    assert path.suffix == ".png" and path.exists()
    img = cv2.imread(str(path))
    assert img.shape == (480, 1280, 3)
    assert np.all(img[:, :640][out.depth_mm == 0] == 0)  # no data is black
    assert img[240, 320].tolist() != img[10, 600].tolist()  # near and far differ in colour
    only_depth = cv2.imread(str(save_depth_png(tmp_path / "d.png", out.depth_mm)))
    assert only_depth.shape == (480, 640, 3)


def test_bad_inputs_raise() -> None:
    with pytest.raises(ShapeError):
        Scene(spheres=[[0.0, 0.0]], sphere_radii=[0.1], sphere_labels=[1])
    with pytest.raises(ShapeError):
        Scene(spheres=[[0.0, 0.0, 1.0]], sphere_radii=[-0.1], sphere_labels=[1])
    with pytest.raises(ShapeError):
        Scene(spheres=[[0.0, 0.0, 1.0]], sphere_radii=[0.1], sphere_labels=[7])
    with pytest.raises(ShapeError):
        Scene(planes=[[0.0, 0.0, 2.0, 1.0]])
    with pytest.raises(ShapeError):
        Box(np.zeros(3), np.diag([1.0, 1.0, -1.0]), np.ones(3))
    with pytest.raises(ConfigError):
        DepthNoise(min_range_m=2.0, max_range_m=1.0)
    with pytest.raises(TypeError):
        render_depth("not a scene", INTR, rng())  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# triangle meshes and camera presets


def _quad(z_near: float, z_far: float, half: float) -> np.ndarray:
    """Two triangles of a square tilted about x: top edge at z_near, bottom at z_far."""
    tl, tr = [-half, -half, z_near], [half, -half, z_near]
    bl, br = [-half, half, z_far], [half, half, z_far]
    return np.array([[tl, tr, br], [tl, br, bl]], dtype=float)


def test_triangles_render_their_exact_plane_and_outline() -> None:
    tris = _quad(0.45, 0.55, 0.1)
    scene = Scene(triangles=tris, triangle_labels=[Surface.HAND, Surface.HAND], planes=WALL_2M)
    out = render_depth(scene, INTR, rng(), EXACT)
    # The plane through the quad: z = 0.5 + 0.5 * y (y in metres): 1/z affine in the ray.
    n = np.cross(tris[0, 1] - tris[0, 0], tris[0, 2] - tris[0, 0])
    t = (n @ tris[0, 0]) / (RAYS @ n)
    hit = RAYS * t[..., None]
    inside = (np.abs(hit[..., 0]) < 0.1 - 1e-4) & (np.abs(hit[..., 1]) < 0.1 - 1e-4)
    outside = (np.abs(hit[..., 0]) > 0.1 + 1e-4) | (np.abs(hit[..., 1]) > 0.1 + 1e-4)
    expected = np.round(t * 1e3)
    assert np.all(np.abs(out.depth_mm[inside].astype(float) - expected[inside]) <= 1)
    assert np.all(out.labels[inside] == Surface.HAND)
    assert np.all(out.depth_mm[outside] == 2000)
    assert out.hand_pixels == int(np.count_nonzero(out.labels == Surface.HAND))


def test_nearer_triangle_wins_the_z_buffer() -> None:
    far = _quad(0.6, 0.6, 0.1)
    near = _quad(0.4, 0.4, 0.03)
    scene = Scene(
        triangles=np.concatenate([far, near]),
        triangle_labels=[Surface.BACKGROUND] * 2 + [Surface.OCCLUDER] * 2,
    )
    out = render_depth(scene, INTR, rng(), EXACT)
    centre = out.depth_mm[int(INTR.cy), int(INTR.cx)]
    assert centre == 400 and out.labels[int(INTR.cy), int(INTR.cx)] == Surface.OCCLUDER
    assert out.depth_mm[int(INTR.cy), int(INTR.cx) + 40] == 600


def test_bad_triangles_raise_shape_error() -> None:
    with pytest.raises(ShapeError, match="triangles"):
        Scene(triangles=np.zeros((2, 3)), triangle_labels=[1, 1])
    with pytest.raises(ShapeError, match="triangle_labels"):
        Scene(triangles=_quad(0.4, 0.5, 0.1), triangle_labels=[1])


def test_kinect_reports_depth_in_disparity_steps() -> None:
    noise = replace(DepthNoise.kinect_v1(), subpixel=0.0, hole_fraction=0.0, stereo_shadow=False)
    out = render_depth(Scene(planes=[[0.0, -0.6, -0.8, -1.0]]), INTR, rng(), noise)
    values = np.unique(out.depth_mm[out.depth_mm > 0]).astype(float)
    fb = INTR.fx * noise.baseline_m
    near = values[(values > 1400) & (values < 1600)]
    # At 1.5 m a 1/8 px disparity step is z^2 step / fb, about 6 mm: readings between are absent.
    step_mm = 1e3 * 1.5**2 * noise.disparity_step_px / fb
    assert np.median(np.diff(near)) == pytest.approx(step_mm, rel=0.15)
    # Each reading is a disparity level's depth, rounded to the millimetre.
    k = np.round(fb / (values * 1e-3) / noise.disparity_step_px)
    assert np.all(np.abs(values - np.round(1e3 * fb / (k * noise.disparity_step_px))) <= 1)


def test_edge_fattening_spreads_the_near_side_over_the_far_side() -> None:
    box = Box(np.array([0.0, 0.0, 0.5]), np.eye(3), np.array([0.05, 0.05, 0.02]))
    scene = Scene(boxes=[box], planes=WALL_2M)
    base = replace(DepthNoise.off(), edge_jump_m=0.03)
    plain = render_depth(scene, INTR, rng(), base).depth_mm
    fat = render_depth(scene, INTR, rng(3), replace(base, edge_fattening_px=3)).depth_mm
    near_plain = np.count_nonzero(plain < 1000)
    near_fat = np.count_nonzero(fat < 1000)
    assert near_fat > near_plain
    # Fattening only moves pixels next to the box (within 3 px), never far from it.
    ys, xs = np.nonzero((fat < 1000) & (plain >= 1000))
    box_ys, box_xs = np.nonzero(plain < 1000)
    assert xs.min() >= box_xs.min() - 3 and xs.max() <= box_xs.max() + 3
    assert ys.min() >= box_ys.min() - 3 and ys.max() <= box_ys.max() + 3


@pytest.mark.parametrize(
    ("camera", "spreads"), [("kinect_v1", True), ("d4xx", True), ("sr300", False)]
)
def test_window_matching_cameras_widen_near_silhouettes(camera: str, spreads: bool) -> None:
    # Structured light (Kinect v1) and active stereo (D4xx) both correlate windows of the
    # pattern: a finger in front of the room reads wider than it is. Coded light does not.
    box = Box(np.array([0.0, 0.0, 0.6]), np.eye(3), np.array([0.02, 0.08, 0.02]))
    scene = Scene(boxes=[box], planes=WALL_2M)
    quiet = dict(subpixel=0.0, hole_fraction=0.0, stereo_shadow=False, flying_pixel_prob=0.0)
    preset = replace(DepthNoise.preset(camera), speckle_fraction=0.0, multipath_m=0.0, **quiet)
    plain = np.count_nonzero(
        render_depth(scene, INTR, rng(), replace(preset, edge_fattening_px=0)).depth_mm < 1000
    )
    widest = max(
        np.count_nonzero(render_depth(scene, INTR, rng(seed), preset).depth_mm < 1000)
        for seed in range(4)
    )
    assert (widest > plain) == spreads


def test_multipath_pushes_silhouettes_back_but_not_the_inside() -> None:
    box = Box(np.array([0.0, 0.0, 0.5]), np.eye(3), np.array([0.06, 0.06, 0.02]))
    scene = Scene(boxes=[box], planes=WALL_2M)
    base = DepthNoise.off()
    plain = render_depth(scene, INTR, rng(), base).depth_mm.astype(float)
    multi = render_depth(scene, INTR, rng(), replace(base, multipath_m=0.008)).depth_mm
    diff = multi.astype(float) - plain
    front = plain < 1000
    assert diff[front].max() > 2 and diff[front].max() <= 8
    assert np.all(diff >= 0)
    c = int(INTR.cy), int(INTR.cx)
    assert diff[c] == 0  # the middle of the face is far from any edge


def test_camera_presets_by_name() -> None:
    assert DepthNoise.preset("d435") == DepthNoise()
    assert DepthNoise.preset("kinect_v1").min_range_m == pytest.approx(0.45)
    for name in ("d4xx", "sr300"):
        out = render_depth(
            Scene(planes=WALL_2M * [1, 1, 1, 0.5]), INTR, rng(), DepthNoise.preset(name)
        )
        assert np.count_nonzero(out.depth_mm) > 0.9 * out.depth_mm.size
    with pytest.raises(ConfigError, match="unknown camera noise"):
        DepthNoise.preset("kinect_v3")
    with pytest.raises(ConfigError, match="speckle"):
        DepthNoise(speckle_fraction=0.7)
