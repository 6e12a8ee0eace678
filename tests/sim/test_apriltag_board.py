"""The AprilTag calibration board: geometry, OpenCV board, rendered views and real photos.

Two facts about OpenCV's ArUco detector (5.x) that these tests rely on and pin down:

- ``CORNER_REFINE_APRILTAG`` reports corners in the AprilTag library's pixel convention, where
  the top-left corner of the image is (0, 0) and pixel centres sit at (i + 0.5): half a pixel right
  of and below OpenCV's own convention (pixel centres at integers, as ``CameraIntrinsics.project``
  and ``cv2.solvePnP`` use). Subtracting 0.5 gives unbiased corners.
- ``CORNER_REFINE_SUBPIX`` (``cornerSubPix``) is in OpenCV's convention but is biased towards the
  inside of each tag on L-shaped corners by a few tenths of a pixel, more for small tags; the bias
  cancels in the mean over the four corners of a tag.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import CameraIntrinsics, realsense_d435_depth
from handctl.sim.apriltag_board import (
    TAG_CELLS,
    AprilTagBoard,
    Lighting,
    default_board,
    render_board_view,
)

cv2 = pytest.importorskip("cv2")

INTR = realsense_d435_depth()
BOARD = default_board()
DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "apriltag"
NEUTRAL = Lighting(gain=1.0, offset=0.0, gradient=0.0, gain_jitter=0.0, tint=0.0)
APRILTAG_OFFSET_PX = 0.5


def detector(method: int) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = method
    params.cornerRefinementMinAccuracy = 0.01
    params.cornerRefinementMaxIterations = 100
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.aruco.ArucoDetector(dictionary, params)


def detect(image: np.ndarray, method: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Corners (4, 2) per tag in OpenCV's pixel convention, and ids."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    corners, ids, _ = detector(method).detectMarkers(grey)
    shift = APRILTAG_OFFSET_PX if method == cv2.aruco.CORNER_REFINE_APRILTAG else 0.0
    if ids is None:
        return [], np.zeros(0, dtype=int)
    return [c.reshape(4, 2).astype(np.float64) - shift for c in corners], ids.ravel()


def rotation(rotvec: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64))[0]


def facing_pose(distance: float, rotvec: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Board centred on the optical axis at ``distance``, turned by ``rotvec`` about its centre."""
    r = rotation(np.zeros(3) if rotvec is None else rotvec)
    centre = BOARD.slab()[0] * np.array([1.0, 1.0, 0.0])
    return r, np.array([0.0, 0.0, distance]) - r @ centre


def random_poses(seed: int, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        axis = rng.normal(size=3)
        tilt = np.radians(rng.uniform(5.0, 30.0))
        r, t = facing_pose(rng.uniform(0.3, 0.5), axis / np.linalg.norm(axis) * tilt)
        poses.append((r, t + np.array([*rng.normal(0.0, 0.02, 2), 0.0])))
    return poses


# ---------------------------------------------------------------------------------------------
# geometry


def test_corners_follow_the_print_and_the_board_frame() -> None:
    corners = BOARD.tag_corners_Sp()
    assert corners.shape == (20, 4, 3) and np.all(corners[..., 2] == 0)
    assert np.array_equal(corners[0, 0], [0.0, 0.0, 0.0])  # origin: tag first_id, top-left
    s = BOARD.tag_size_m
    # top-left -> top-right along +X, top-right -> bottom-right along +Y (Y down the print)
    assert np.allclose(corners[:, 1] - corners[:, 0], [s, 0.0, 0.0])
    assert np.allclose(corners[:, 2] - corners[:, 1], [0.0, s, 0.0])
    assert np.allclose(corners[:, 3] - corners[:, 0], [0.0, s, 0.0])
    centres = BOARD.tag_centres_Sp().reshape(BOARD.rows, BOARD.cols, 3)
    assert np.allclose(np.diff(centres[..., 0], axis=1), BOARD.pitch_m)  # ids run along rows
    assert np.allclose(np.diff(centres[..., 1], axis=0), BOARD.pitch_m)
    assert np.array_equal(BOARD.tag_ids(), np.arange(20))


def test_cv_board_has_the_same_ids_and_corners() -> None:
    for board in (BOARD, AprilTagBoard(rows=2, cols=3, tag_size_m=0.05, gap_m=0.013, first_id=7)):
        cvb = board.cv_board()
        assert np.array_equal(cvb.getIds().ravel(), board.tag_ids())
        assert np.allclose(np.array(cvb.getObjPoints()), board.tag_corners_Sp(), atol=1e-7)


def test_tag_bits_are_opencvs_markers() -> None:
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    bits = BOARD.tag_bits()
    assert bits.shape == (20, TAG_CELLS, TAG_CELLS)
    assert not bits[:, [0, -1], :].any() and not bits[:, :, [0, -1]].any()  # black border
    marker = dictionary.generateImageMarker(13, 80, borderBits=1)
    assert np.array_equal(marker[5::10, 5::10] > 127, bits[13])
    assert len({b.tobytes() for b in bits}) == 20


def test_slab_is_the_sheet_with_its_plate_behind_the_print() -> None:
    centre, half = BOARD.slab()
    x0, x1, y0, y1 = BOARD.paper_bounds_Sp()
    assert centre - half == pytest.approx([x0, y0, 0.0])
    assert centre + half == pytest.approx([x1, y1, BOARD.thickness_m])
    corners = BOARD.tag_corners_Sp().reshape(-1, 3)
    assert np.all((corners >= centre - half - 1e-12) & (corners <= centre + half + 1e-12))
    assert (x1 - x0, y1 - y0) < (0.297, 0.210)  # fits an A4 sheet, landscape


def test_invalid_boards_and_poses_raise() -> None:
    with pytest.raises(ConfigError):
        AprilTagBoard(rows=0, cols=3, tag_size_m=0.04, gap_m=0.01)
    with pytest.raises(ConfigError):
        AprilTagBoard(rows=20, cols=30, tag_size_m=0.04, gap_m=0.01)  # beyond 587 ids
    with pytest.raises(ConfigError):
        AprilTagBoard(rows=2, cols=2, tag_size_m=-0.04, gap_m=0.01)
    rng = np.random.default_rng(0)
    with pytest.raises(ShapeError):
        render_board_view(BOARD, np.eye(3) * 2, np.array([0, 0, 0.4]), INTR, rng)
    with pytest.raises(ShapeError):
        render_board_view(BOARD, np.eye(3), np.zeros(2), INTR, rng)
    with pytest.raises(ShapeError):
        render_board_view(
            BOARD,
            np.eye(3),
            np.array([0, 0, 0.4]),
            INTR,
            rng,
            background=np.zeros((10, 10, 3), np.uint8),
        )


# ---------------------------------------------------------------------------------------------
# rendering


def reference_view(
    board: AprilTagBoard,
    rot: np.ndarray,
    t: np.ndarray,
    intr: CameraIntrinsics,
    box: tuple[int, int, int, int],
    samples: int = 8,
) -> np.ndarray:
    """Brute force: albedo averaged over samples x samples ray casts per pixel (float64)."""
    u0, u1, v0, v1 = box
    off = (np.arange(samples) + 0.5) / samples - 0.5
    uu = (np.arange(u0, u1)[:, None] + off).ravel()
    vv = (np.arange(v0, v1)[:, None] + off).ravel()
    u, v = np.meshgrid(uu, vv)
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    normal = rot[:, 2]
    depth = (normal @ t) / (rays @ normal)
    q = (rays * depth[..., None] - t) @ rot  # Sp coordinates of the hit
    x, y = q[..., 0], q[..., 1]
    px0, px1, py0, py1 = board.paper_bounds_Sp()
    on_sheet = (x >= px0) & (x < px1) & (y >= py0) & (y < py1) & (depth > 0)
    col, row = np.floor(x / board.pitch_m), np.floor(y / board.pitch_m)
    lx, ly = x - col * board.pitch_m, y - row * board.pitch_m
    in_tag = on_sheet & (col >= 0) & (col < board.cols) & (row >= 0) & (row < board.rows)
    in_tag &= (lx < board.tag_size_m) & (ly < board.tag_size_m)
    cell = board.tag_size_m / TAG_CELLS
    tag = np.clip(row, 0, board.rows - 1) * board.cols + np.clip(col, 0, board.cols - 1)
    cx = np.clip(lx // cell, 0, TAG_CELLS - 1).astype(int)
    cy = np.clip(ly // cell, 0, TAG_CELLS - 1).astype(int)
    white = board.tag_bits()[tag.astype(int), cy, cx]
    albedo = np.where(in_tag & ~white, 0.04, np.where(on_sheet, 1.0, 0.0))
    return albedo.reshape(v1 - v0, samples, u1 - u0, samples).mean(axis=(1, 3))


@pytest.mark.parametrize("rotvec", [np.zeros(3), np.array([0.35, -0.45, 0.2])])
def test_render_matches_a_supersampled_reference(rotvec: np.ndarray) -> None:
    rot, t = facing_pose(0.42, rotvec)
    black = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    image = render_board_view(
        BOARD,
        rot,
        t,
        INTR,
        np.random.default_rng(0),
        blur_px=0.0,
        noise=0.0,
        lighting=NEUTRAL,
        background=black,
    )
    # A window around the board centre with tags, edges and corners.
    cu, cv = (round(c) for c in INTR.project(rot @ BOARD.slab()[0] + t))
    box = (cu - 70, cu + 70, cv - 55, cv + 55)
    ref = reference_view(BOARD, rot, t, INTR, box)
    got = image[box[2] : box[3], box[0] : box[1], 0] / 255.0
    diff = got - ref
    assert np.abs(diff).mean() * 255 < 3.0
    # Lucas-Kanade: the shift that best explains the difference is the render's geometric error.
    gy, gx = np.gradient(ref)
    a = np.array([[np.sum(gx * gx), np.sum(gx * gy)], [np.sum(gx * gy), np.sum(gy * gy)]])
    shift = np.linalg.solve(a, -np.array([np.sum(diff * gx), np.sum(diff * gy)]))
    assert np.abs(shift).max() < 0.01


def test_board_crossing_the_camera_plane_renders_only_its_front() -> None:
    small = INTR.scaled(0.25)
    # The sheet lies like a table top 2 cm below the camera, printed side up, and reaches from
    # 15 cm behind the camera to 6 cm in front of it (Sp X -> Sc x, Sp Y -> -z, Sp Z -> +y).
    # Rays in the upper image meet its plane behind the camera, inside the sheet.
    rot = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    t = np.array([-0.12, 0.02, 0.05])
    sheet_z = t[2] - np.array(BOARD.paper_bounds_Sp()[2:])
    assert sheet_z.min() < 0 < sheet_z.max()
    black = np.zeros((small.height, small.width, 3), np.uint8)
    image = render_board_view(
        BOARD,
        rot,
        t,
        small,
        np.random.default_rng(0),
        blur_px=0.0,
        noise=0.0,
        lighting=NEUTRAL,
        background=black,
        supersample=4,
    )
    ref = reference_view(BOARD, rot, t, small, (0, small.width, 0, small.height), samples=6)
    assert (ref > 0.5).mean() > 0.05  # the bottom of the image shows the sheet
    assert np.abs(image[..., 0] / 255.0 - ref).mean() * 255 < 3.0
    assert np.all(image[: small.height // 2 - 2] == 0)  # nothing above the horizon


def test_back_of_the_board_shows_no_tags() -> None:
    rot, t = facing_pose(0.4, np.array([0.0, np.pi, 0.0]))
    black = np.zeros((INTR.height, INTR.width, 3), np.uint8)
    image = render_board_view(
        BOARD,
        rot,
        t,
        INTR,
        np.random.default_rng(0),
        blur_px=0.0,
        noise=0.0,
        lighting=NEUTRAL,
        background=black,
    )
    centre = INTR.project(rot @ BOARD.slab()[0] + t).round().astype(int)
    patch = image[centre[1] - 30 : centre[1] + 30, centre[0] - 40 : centre[0] + 40, 0]
    assert patch.std() < 1.0 and 100 < patch.mean() < 180  # plain backing plate


def test_render_is_deterministic_and_rgb() -> None:
    rot, t = facing_pose(0.4)
    one = render_board_view(BOARD, rot, t, INTR, np.random.default_rng(5))
    two = render_board_view(BOARD, rot, t, INTR, np.random.default_rng(5))
    other = render_board_view(BOARD, rot, t, INTR, np.random.default_rng(6))
    assert one.shape == (480, 640, 3) and one.dtype == np.uint8
    assert np.array_equal(one, two) and not np.array_equal(one, other)
    # A fixed background seed gives the same scene behind the board in every view.
    a = render_board_view(BOARD, rot, t, INTR, np.random.default_rng(1), background=3, noise=0)
    b = render_board_view(BOARD, rot, t, INTR, np.random.default_rng(1), background=3, noise=0)
    assert np.array_equal(a, b)


# ---------------------------------------------------------------------------------------------
# detection on rendered views


def test_detection_finds_every_tag_at_its_projected_corners() -> None:
    all_sub = []
    for k, (rot, t) in enumerate(random_poses(seed=2, n=6)):
        image = render_board_view(BOARD, rot, t, INTR, np.random.default_rng(k))
        truth = INTR.project(BOARD.tag_corners_Sp() @ rot.T + t)
        in_view = INTR.in_view(BOARD.tag_corners_Sp() @ rot.T + t, margin_px=2.0).all(axis=1)
        assert in_view.sum() >= 15

        corners, ids = detect(image, cv2.aruco.CORNER_REFINE_APRILTAG)
        assert set(ids.tolist()) == set(BOARD.tag_ids()[in_view].tolist())
        err = np.concatenate([c - truth[i] for c, i in zip(corners, ids, strict=True)])
        assert np.sqrt(np.mean(np.sum(err**2, axis=1))) < 0.3

        cvb = BOARD.cv_board()
        obj, img = cvb.matchImagePoints(tuple(c[None].astype(np.float32) for c in corners), ids)
        ok, rvec, tvec = cv2.solvePnP(obj, img, INTR.K, None)
        assert ok
        angle = np.degrees(np.linalg.norm(cv2.Rodrigues(rotation(rvec.ravel()) @ rot.T)[0]))
        assert angle < 0.1
        assert np.linalg.norm(tvec.ravel() - t) < 2e-3

        sub, sub_ids = detect(image, cv2.aruco.CORNER_REFINE_SUBPIX)
        assert set(sub_ids.tolist()) == set(ids.tolist())
        all_sub.append(np.concatenate([c - truth[i] for c, i in zip(sub, sub_ids, strict=True)]))
    sub_err = np.concatenate(all_sub)
    # cornerSubPix: no half-pixel offset (the inward bias cancels over a tag's corners).
    assert np.abs(sub_err.mean(axis=0)).max() < 0.1
    assert np.sqrt(np.mean(np.sum(sub_err**2, axis=1))) < 1.0


@pytest.mark.parametrize(
    "pose",
    ["behind", "left", "above", "back side", "far away"],
)
def test_board_out_of_view_finds_nothing(pose: str) -> None:
    rot, t = facing_pose(0.4)
    if pose == "behind":
        t = t * np.array([1.0, 1.0, -1.0])
    elif pose == "left":
        t = t + np.array([-0.8, 0.0, 0.0])
    elif pose == "above":
        t = t + np.array([0.0, -0.7, 0.0])
    elif pose == "back side":
        rot, t = facing_pose(0.4, np.array([0.0, np.pi, 0.0]))
    else:
        t = t + np.array([0.0, 0.0, 30.0])
    image = render_board_view(BOARD, rot, t, INTR, np.random.default_rng(9))
    for method in (cv2.aruco.CORNER_REFINE_SUBPIX, cv2.aruco.CORNER_REFINE_APRILTAG):
        assert detect(image, method)[1].size == 0


# ---------------------------------------------------------------------------------------------
# real photographs


def read_expected(path: Path) -> list[tuple[int, np.ndarray]]:
    """Tags of an ``id, (x y) x 4`` file, converted to OpenCV's corner order and convention.

    The files (AprilRobotics' test data, written by the AprilTag library) list each tag's
    corners starting at the top-right of the tag as OpenCV orients it and going counter-clockwise
    in the image: file corner k is OpenCV corner (1 - k) mod 4, i.e. OpenCV's top-left,
    top-right, bottom-right, bottom-left are file corners 1, 0, 3, 2. Coordinates have pixel
    centres at (i + 0.5), so OpenCV's are 0.5 px smaller.
    """
    tags = []
    for line in path.read_text().splitlines():
        numbers = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", line)]
        if len(numbers) != 9:
            continue
        corners = np.array(numbers[1:]).reshape(4, 2)
        tags.append((int(numbers[0]), corners[[1, 0, 3, 2]] - APRILTAG_OFFSET_PX))
    return tags


def test_real_photos_match_their_expected_tags() -> None:
    photos = sorted(DATA.glob("*.jpg"))
    if not photos:
        pytest.skip(f"real AprilTag photos not found under {DATA}")
    matched_sub, total, matched_april = 0, 0, 0
    sub_errors, april_errors, sub_centre_errors = [], [], []
    for photo in photos:
        expected = read_expected(photo.with_suffix(".txt"))
        assert expected, f"no tags parsed from {photo.with_suffix('.txt')}"
        total += len(expected)
        grey = cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE)
        for method in (cv2.aruco.CORNER_REFINE_SUBPIX, cv2.aruco.CORNER_REFINE_APRILTAG):
            corners, ids = detect(grey, method)
            assert set(ids.tolist()) <= {tag_id for tag_id, _ in expected}
            for tag_id, want in expected:
                near = [
                    c
                    for c, i in zip(corners, ids, strict=True)
                    if i == tag_id and np.linalg.norm(c.mean(0) - want.mean(0)) < 2.0
                ]
                if not near:
                    continue
                err = np.linalg.norm(near[0] - want, axis=1)
                if method == cv2.aruco.CORNER_REFINE_SUBPIX:
                    matched_sub += 1
                    sub_errors.append(err)
                    sub_centre_errors.append(np.linalg.norm(near[0].mean(0) - want.mean(0)))
                else:
                    matched_april += 1
                    april_errors.append(err)
    # OpenCV finds most of the tags the AprilTag library found (small, JPEG-compressed tags).
    assert matched_sub >= 0.6 * total
    assert matched_april >= 0.4 * total
    # With the order and offset above, OpenCV's AprilTag refinement reproduces the files.
    april = np.concatenate(april_errors)
    assert np.median(april) < 0.02 and april.max() < 0.25
    # cornerSubPix agrees to about a pixel (its inward bias on these 25-px tags); a wrong corner
    # order would be off by a tag size (> 15 px), a missing half-pixel shift moves the centres.
    sub = np.concatenate(sub_errors)
    assert np.median(sub) < 1.5 and sub.max() < 4.0
    assert np.median(sub_centre_errors) < 0.5
