"""AprilTag board geometry, tag detection (corner order, pixel convention), board pose by PnP."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from handctl.calibration.apriltag import BoardSpec, TagDetections, board_pose, detect_tags
from handctl.errors import ConfigError, ShapeError
from handctl.geometry import rotation_angle, rotation_from_centered
from handctl.geometry.camera import realsense_d435_depth
from handctl.sim.apriltag_board import default_board, render_board_view

cv2 = pytest.importorskip("cv2")

INTR = realsense_d435_depth()
SPEC = BoardSpec()
DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "apriltag"


def _pose(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A board 0.3-0.5 m ahead, centred on the optical axis, tilted by 5-35°."""
    axis = rng.normal(size=3)
    tilt = math.radians(rng.uniform(5.0, 35.0))
    R = cv2.Rodrigues(axis / np.linalg.norm(axis) * tilt)[0]
    centre = SPEC.tag_centres_Sp().mean(axis=0)
    t = np.array([*rng.normal(0.0, 0.02, 2), rng.uniform(0.3, 0.5)]) - R @ centre
    return R, t


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def test_board_spec_matches_the_simulated_board() -> None:
    sim = default_board()
    assert (SPEC.rows, SPEC.cols, SPEC.first_id) == (sim.rows, sim.cols, sim.first_id)
    assert np.array_equal(SPEC.tag_ids(), sim.tag_ids())
    assert np.allclose(SPEC.tag_corners_Sp(), sim.tag_corners_Sp(), atol=1e-12)
    assert np.allclose(np.array(sim.cv_board().getObjPoints()), SPEC.tag_corners_Sp(), atol=1e-7)
    assert BoardSpec.from_dict(SPEC.to_dict()) == SPEC
    with pytest.raises(ConfigError):
        BoardSpec(rows=0)
    with pytest.raises(ConfigError):
        BoardSpec(first_id=580)
    with pytest.raises(ConfigError, match="unknown board setting"):
        BoardSpec.from_dict({"size": 3})


def test_corners_on_renders_are_in_opencv_convention() -> None:
    rng = np.random.default_rng(5)
    errors = []
    for k in range(5):
        R, t = _pose(rng)
        image = render_board_view(default_board(), R, t, INTR, np.random.default_rng(k))
        corners_Sc = SPEC.tag_corners_Sp() @ R.T + t
        truth = INTR.project(corners_Sc)
        in_view = INTR.in_view(corners_Sc, margin_px=2.0).all(axis=1)
        det = detect_tags(_gray(image))
        assert set(det.ids.tolist()) == set(SPEC.tag_ids()[in_view].tolist())
        errors.append((det.corners_px - truth[det.ids - SPEC.first_id]).reshape(-1, 2))
    err = np.concatenate(errors)
    assert np.median(np.linalg.norm(err, axis=1)) <= 0.3
    # No half-pixel offset left (the AprilTag refinement's is removed), no corner-order mix-up.
    assert np.abs(err.mean(axis=0)).max() < 0.1


def test_bad_images_are_refused() -> None:
    with pytest.raises(ShapeError):
        detect_tags(np.zeros((10, 10, 3), dtype=np.uint8))
    with pytest.raises(ShapeError):
        detect_tags(np.zeros((10, 10), dtype=np.float32))
    assert len(detect_tags(np.full((120, 160), 128, dtype=np.uint8))) == 0


def test_pnp_on_a_render_and_eq14_point_sets() -> None:
    rng = np.random.default_rng(6)
    for k in range(3):
        R, t = _pose(rng)
        image = render_board_view(default_board(), R, t, INTR, np.random.default_rng(10 + k))
        view = board_pose(detect_tags(_gray(image)), SPEC, INTR)
        assert view is not None and view.n_tags >= 15 and view.rms_px < 0.5
        assert math.degrees(rotation_angle(view.R_Sc_Sp, R)) < 0.2
        assert np.linalg.norm(view.t_Sc_Sp - t) < 3e-3
        # Eq. 14: Arun's SVD on the centred tag centres gives R_Sp_Sc.
        assert np.allclose(view.centres_Sp.mean(axis=0), 0.0, atol=1e-12)
        R_Sp_Sc = rotation_from_centered(view.centres_Sp, view.centres_Sc)
        assert np.allclose(R_Sp_Sc, view.R_Sc_Sp.T, atol=1e-9)


def test_pnp_rejects_too_few_or_foreign_tags() -> None:
    rng = np.random.default_rng(7)
    R, t = _pose(rng)
    image = render_board_view(default_board(), R, t, INTR, np.random.default_rng(0))
    det = detect_tags(_gray(image))
    few = TagDetections(det.ids[:3], det.corners_px[:3])
    assert board_pose(few, SPEC, INTR) is None
    assert board_pose(few, SPEC, INTR, min_tags=3) is not None
    foreign = TagDetections(det.ids + 100, det.corners_px)
    assert board_pose(foreign, SPEC, INTR) is None
    # A corrupted corner set: large reprojection error, rejected.
    bad = TagDetections(det.ids, det.corners_px + rng.normal(0.0, 5.0, det.corners_px.shape))
    assert board_pose(bad, SPEC, INTR) is None


def _expected(path: Path) -> list[tuple[int, np.ndarray]]:
    """Tags of an ``id, (x y) x 4`` file (AprilTag library output) in our convention.

    The library lists corners counter-clockwise from the tag's bottom-left in its own frame,
    which is OpenCV's top-right: ours (top-left, top-right, bottom-right, bottom-left) are file
    corners 1, 0, 3, 2. Its pixel centres are at i + 0.5, so ours are 0.5 px smaller.
    """
    tags = []
    for line in path.read_text().splitlines():
        numbers = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", line)]
        if len(numbers) == 9:
            tags.append((int(numbers[0]), np.array(numbers[1:]).reshape(4, 2)[[1, 0, 3, 2]] - 0.5))
    return tags


def test_real_photos_every_expected_tag_at_its_corners() -> None:
    photos = sorted(DATA.glob("*.jpg"))
    if not photos:
        pytest.skip(f"real AprilTag photos not found under {DATA}")
    errors, total = [], 0
    for photo in photos:
        expected = _expected(photo.with_suffix(".txt"))
        assert expected, f"no tags parsed from {photo.with_suffix('.txt')}"
        total += len(expected)
        det = detect_tags(
            cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE), small_tags=True, upscale=1.75
        )
        centres = det.corners_px.mean(axis=1)
        for tag_id, want in expected:
            d = np.linalg.norm(centres - want.mean(axis=0), axis=1)
            match = np.flatnonzero((det.ids == tag_id) & (d < 3.0))
            assert match.size, f"{photo.name}: tag {tag_id} at {want.mean(axis=0)} not found"
            errors.append(np.linalg.norm(det.corners_px[match[0]] - want, axis=1))
    err = np.concatenate(errors)
    assert len(errors) == total == 47
    # Same corner order and convention as the AprilTag library: hundredths of a pixel typically;
    # a wrong order would be a tag size (>10 px) off, a missing shift 0.7 px.
    assert np.median(err) < 0.05
    assert np.mean(err < 1.0) > 0.95
    # The worst: a tag seen almost edge-on (10 px tall), found only in the upscaled pass.
    assert err.max() < 3.0
