"""The printed AprilTag board of the camera-to-IMU calibration (paper Sec. 5.3.2, Eq. 14-15).

A grid of tag36h11 tags (OpenCV's ``cv2.aruco.DICT_APRILTAG_36h11``) printed on white paper
glued to a stiff backing plate that also carries the board's IMU. :class:`AprilTagBoard` gives
the tag geometry in the board frame ``Sp`` and a matching ``cv2.aruco.GridBoard``;
:func:`render_board_view` renders what the (depth-aligned) colour camera sees of it.

Board frame ``Sp`` (the paper: "X^p, Y^p aligned with the grid and Z^p vertical to the paper"):

- origin at the outer top-left corner of the black border of tag ``first_id``, the tag printed in
  the top-left of the grid;
- X along a row of tags (to the right on the print), Y along a column (down the print);
- Z = X x Y is normal to the paper and points into it, away from a viewer who looks at the
  printed side. A camera facing the print squarely has ``R_Sc_Sp = I``.

This is the frame of OpenCV's ``GridBoard`` (OpenCV >= 4.7), so ``cv_board().matchImagePoints``
and ``cv2.solvePnP`` return ``R_Sc_Sp``, ``t_Sc_Sp`` directly. Tags are numbered row by row from
``first_id``. The printed surface lies in Z = 0; the backing plate fills Z in [0, thickness].

Detecting the tags with OpenCV (5.x, ``cv2.aruco.ArucoDetector``): with
``CORNER_REFINE_APRILTAG`` the corners come out in the AprilTag library's pixel convention (pixel
centres at i + 0.5), half a pixel right of and below OpenCV's; subtract 0.5 before
``cv2.solvePnP``. ``CORNER_REFINE_SUBPIX`` uses OpenCV's convention but pulls the L-shaped tag
corners a few tenths of a pixel inwards on small tags. ``tests/sim/test_apriltag_board.py``
measures both on rendered views and on real photographs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from handctl.calibration.apriltag import BoardSpec
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import CameraIntrinsics

if TYPE_CHECKING:
    import cv2

TAG_CELLS = 8
"""A tag36h11 tag is 8 x 8 cells edge to edge of its black border (6 x 6 data bits + border)."""

_INK_ALBEDO = 0.04
"""Reflectance of the printed black relative to the paper white."""
_BACKING_ALBEDO = 0.55
"""Reflectance of the bare back of the plate (seen when the board faces away)."""
_NEAR_M = 1e-3


@dataclass(frozen=True)
class AprilTagBoard:
    """A printed grid of tag36h11 tags.

    Attributes
    ----------
    rows, cols : int
        Tags per column and per row.
    tag_size_m : float
        Edge length of a tag's black border square, metres (OpenCV's ``markerLength``).
    gap_m : float
        White space between neighbouring tags, metres (OpenCV's ``markerSeparation``).
    first_id : int
        Id of the top-left tag; ids increase along rows.
    margin_m : float
        White paper around the grid, metres (the quiet zone the detector needs).
    thickness_m : float
        Thickness of the backing plate, metres (the board's body in depth images).
    """

    rows: int
    cols: int
    tag_size_m: float
    gap_m: float
    first_id: int = 0
    margin_m: float = 0.01
    thickness_m: float = 0.005

    def __post_init__(self) -> None:
        _ = self.spec  # validates the grid and the tag ids (ConfigError)
        if self.margin_m < 0:
            raise ConfigError(f"board margin_m must be >= 0, got {self.margin_m}")
        if not self.thickness_m > 0:
            raise ConfigError(f"board thickness_m must be > 0, got {self.thickness_m}")

    @property
    def spec(self) -> BoardSpec:
        """The board's geometry as calibration describes a printed board."""
        return BoardSpec(
            rows=self.rows,
            cols=self.cols,
            tag_size_m=self.tag_size_m,
            gap_m=self.gap_m,
            first_id=self.first_id,
        )

    @property
    def n_tags(self) -> int:
        """Number of tags."""
        return self.spec.n_tags

    @property
    def pitch_m(self) -> float:
        """Distance between the corners of neighbouring tags, metres."""
        return self.spec.pitch_m

    @property
    def grid_size_m(self) -> tuple[float, float]:
        """Width (along X) and height (along Y) of the tag grid, metres."""
        return (
            self.cols * self.tag_size_m + (self.cols - 1) * self.gap_m,
            self.rows * self.tag_size_m + (self.rows - 1) * self.gap_m,
        )

    def paper_bounds_Sp(self) -> tuple[float, float, float, float]:
        """Extent of the printed sheet in Sp: ``(x_min, x_max, y_min, y_max)``, metres."""
        w, h = self.grid_size_m
        return (-self.margin_m, w + self.margin_m, -self.margin_m, h + self.margin_m)

    def tag_ids(self) -> np.ndarray:
        """Ids of the tags, (n,) int64, row by row from the top-left."""
        return self.spec.tag_ids()

    def tag_corners_Sp(self) -> np.ndarray:
        """Corners of every tag's black square in Sp, (n, 4, 3) m, in ``detectMarkers`` order
        (see :meth:`handctl.calibration.apriltag.BoardSpec.tag_corners_Sp`)."""
        return self.spec.tag_corners_Sp()

    def tag_centres_Sp(self) -> np.ndarray:
        """Centres of the tags in Sp, (n, 3) float64, metres."""
        return self.spec.tag_centres_Sp()

    def slab(self) -> tuple[np.ndarray, np.ndarray]:
        """The board's body (paper on its backing plate) as a box in Sp.

        Returns
        -------
        centre : (3,) float64, metres
        half_extents : (3,) float64, metres
            The box's axes are those of Sp; its front face is the printed surface (Z = 0).
        """
        x0, x1, y0, y1 = self.paper_bounds_Sp()
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, self.thickness_m / 2])
        half = np.array([(x1 - x0) / 2, (y1 - y0) / 2, self.thickness_m / 2])
        return centre, half

    def tag_bits(self) -> np.ndarray:
        """Cells of every tag as printed, (n, 8, 8) bool, True = white (rows top to bottom)."""
        return _tag_bits(self.first_id, self.n_tags).copy()

    def cv_board(self) -> cv2.aruco.GridBoard:
        """The matching ``cv2.aruco.GridBoard`` (same ids, same corners in the same frame)."""
        import cv2

        dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
        return cv2.aruco.GridBoard(
            (self.cols, self.rows),
            self.tag_size_m,
            self.gap_m,
            dictionary,
            self.tag_ids().astype(np.int32),
        )


def default_board() -> AprilTagBoard:
    """The simulated rig's board: 4 x 5 tags of 40 mm with 10 mm gaps on A4 landscape."""
    return AprilTagBoard(rows=4, cols=5, tag_size_m=0.04, gap_m=0.01, margin_m=0.01)


@lru_cache(maxsize=16)
def _tag_bits(first_id: int, n: int) -> np.ndarray:
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    # One pixel per cell: exactly the cells OpenCV prints for this id.
    bits = np.stack(
        [
            dictionary.generateImageMarker(first_id + i, TAG_CELLS, borderBits=1) > 127
            for i in range(n)
        ]
    )
    bits.setflags(write=False)
    return bits


# ---------------------------------------------------------------------------------------------
# the board's texture


@dataclass(frozen=True)
class _Texture:
    """Premultiplied (albedo * coverage, coverage) texture of the sheet, (h, w, 2) float32.

    Texel ``(row i, col j)`` covers Sp ``[x0 + j s, x0 + (j + 1) s] x [y0 + i s, y0 + (i + 1) s]``.
    """

    image: np.ndarray
    x0: float
    y0: float
    texel_m: float


def _coverage(edges: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Fraction of each texel interval ``[edges[j], edges[j+1]]`` inside each ``[lo_k, hi_k]``.

    Returns (n_texels, n_intervals) float64.
    """
    left = np.maximum(edges[:-1, None], lo[None, :])
    right = np.minimum(edges[1:, None], hi[None, :])
    return np.clip(right - left, 0.0, None) / (edges[1:, None] - edges[:-1, None])


@lru_cache(maxsize=8)
def _texture(board: AprilTagBoard, level: int, back: bool) -> _Texture:
    """The sheet rasterised with exact area coverage at texel size ``2**level`` x 1/8 mm.

    Every cell edge lands where it belongs at any texel size: each texel holds the exact area
    fraction of paper and ink, computed separably because all cells are axis-aligned and share
    the grid's row and column boundaries (T = 1 - Cy B Cx^T).
    """
    s = 0.000125 * 2.0**level
    px0, px1, py0, py1 = board.paper_bounds_Sp()
    # One texel of empty border around the sheet lets bilinear sampling fade the edge to zero.
    nx = math.ceil((px1 - px0) / s) + 2
    ny = math.ceil((py1 - py0) / s) + 2
    x0, y0 = px0 - s, py0 - s
    ex = x0 + s * np.arange(nx + 1)
    ey = y0 + s * np.arange(ny + 1)
    paper_x = _coverage(ex, np.array([px0]), np.array([px1]))[:, 0]
    paper_y = _coverage(ey, np.array([py0]), np.array([py1]))[:, 0]
    alpha = np.outer(paper_y, paper_x)
    if back:
        albedo = np.full_like(alpha, _BACKING_ALBEDO)
    else:
        cell = board.tag_size_m / TAG_CELLS
        starts_x = (np.arange(board.cols) * board.pitch_m)[:, None] + cell * np.arange(TAG_CELLS)
        starts_y = (np.arange(board.rows) * board.pitch_m)[:, None] + cell * np.arange(TAG_CELLS)
        cov_x = _coverage(ex, starts_x.ravel(), starts_x.ravel() + cell)  # (nx, cols * 8)
        cov_y = _coverage(ey, starts_y.ravel(), starts_y.ravel() + cell)  # (ny, rows * 8)
        bits = _tag_bits(board.first_id, board.n_tags)
        black = ~bits.reshape(board.rows, board.cols, TAG_CELLS, TAG_CELLS)
        black = black.transpose(0, 2, 1, 3).reshape(board.rows * TAG_CELLS, -1)
        ink = cov_y @ black.astype(np.float64) @ cov_x.T
        albedo = 1.0 - (1.0 - _INK_ALBEDO) * ink
    # Albedo outside the sheet is irrelevant (alpha = 0); premultiplying keeps edges exact.
    image = np.stack([albedo * alpha, alpha], axis=-1).astype(np.float32)
    image.setflags(write=False)
    return _Texture(image, x0, y0, s)


# ---------------------------------------------------------------------------------------------
# imaging


@dataclass(frozen=True)
class Lighting:
    """Illumination and exposure of a colour view.

    Attributes
    ----------
    gain : float
        Grey level (0-255 scale, divided by 255) of white paper at the image centre.
    offset : float
        Black level, grey levels.
    gradient : float
        Relative change of illumination across the image, in a random direction per view.
    gain_jitter : float
        Relative standard deviation of the gain between views.
    tint : float
        Relative standard deviation of the per-channel white balance.
    """

    gain: float = 0.8
    offset: float = 12.0
    gradient: float = 0.3
    gain_jitter: float = 0.1
    tint: float = 0.03

    def __post_init__(self) -> None:
        if not self.gain > 0 or self.gradient < 0 or self.gain_jitter < 0 or self.tint < 0:
            raise ConfigError("lighting needs gain > 0 and non-negative gradient/jitter/tint")


_DEFAULT_LIGHTING = Lighting()


@lru_cache(maxsize=4)
def _noise_field(height: int, width: int) -> np.ndarray:
    """Standard normal sensor-noise field (2H, 2W, 3) float32, sampled at random offsets."""
    field = np.random.default_rng(36_11).standard_normal((2 * height, 2 * width, 3))
    field = field.astype(np.float32)
    field.setflags(write=False)
    return field


@lru_cache(maxsize=8)
def _clutter(height: int, width: int, seed: int) -> np.ndarray:
    """A cluttered scene behind the board: albedo (H, W, 3) float32 in [0, 1]."""
    import cv2

    rng = np.random.default_rng(seed)
    # A muted, slowly varying backdrop (walls, furniture) with objects of any colour on it.
    grey = rng.uniform(0.25, 0.75, (4, 5, 1))
    base = (grey + 0.35 * (rng.uniform(0.0, 1.0, (4, 5, 3)) - 0.5)).astype(np.float32)
    image = cv2.resize(base, (width, height), interpolation=cv2.INTER_CUBIC)
    scale = max(height, width)
    for _ in range(int(rng.integers(30, 60))):
        colour = tuple(float(c) for c in rng.uniform(0.0, 1.0, 3))
        kind = int(rng.integers(0, 4))
        cx, cy = int(rng.integers(0, width)), int(rng.integers(0, height))
        size = int(rng.integers(scale // 40, scale // 5))
        if kind == 0:
            pt2 = (cx + int(rng.integers(-size, size)), cy + int(rng.integers(-size, size)))
            cv2.rectangle(image, (cx, cy), pt2, colour, thickness=-1)
        elif kind == 1:
            cv2.circle(image, (cx, cy), size // 2, colour, thickness=-1, lineType=cv2.LINE_AA)
        elif kind == 2:
            pts = np.array([cx, cy]) + rng.integers(-size, size, (int(rng.integers(3, 7)), 2))
            cv2.fillPoly(image, [pts.astype(np.int32)], colour, lineType=cv2.LINE_AA)
        else:
            pt2 = (cx + int(rng.integers(-2 * size, 2 * size)), cy + int(rng.integers(-size, size)))
            cv2.line(image, (cx, cy), pt2, colour, int(rng.integers(1, 6)), cv2.LINE_AA)
    texture = rng.standard_normal((height, width, 1)).astype(np.float32)
    texture = cv2.GaussianBlur(texture, (0, 0), 1.5)[..., None]
    image = np.clip(image * (1.0 + 0.3 * texture), 0.0, 1.0).astype(np.float32)
    image.setflags(write=False)
    return image


def _check_pose(rot: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rot = np.asarray(rot, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if rot.shape != (3, 3) or t.shape != (3,):
        raise ShapeError(f"pose needs R_Sc_Sp (3, 3) and t_Sc_Sp (3,), got {rot.shape}, {t.shape}")
    if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(t))):
        raise ShapeError("board pose must be finite")
    if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
        raise ShapeError("R_Sc_Sp must be a rotation matrix")
    return rot, t


def _paste_board(
    albedo: np.ndarray,
    board: AprilTagBoard,
    rot: np.ndarray,
    t: np.ndarray,
    intr: CameraIntrinsics,
    supersample: int,
) -> None:
    """Composite the sheet into the albedo image (H, W, 3) float32, in place."""
    import cv2

    px0, px1, py0, py1 = board.paper_bounds_Sp()
    sheet = np.array([[px0, py0, 0.0], [px1, py0, 0.0], [px1, py1, 0.0], [px0, py1, 0.0]])
    corners_Sc = sheet @ rot.T + t
    z = corners_Sc[:, 2]
    if np.all(z <= _NEAR_M):
        return  # entirely behind the camera
    h, w = intr.shape
    if np.all(z > _NEAR_M):
        uv = intr.project(corners_Sc)
        u0 = max(math.floor(uv[:, 0].min()) - 1, 0)
        u1 = min(math.ceil(uv[:, 0].max()) + 2, w)
        v0 = max(math.floor(uv[:, 1].min()) - 1, 0)
        v1 = min(math.ceil(uv[:, 1].max()) + 2, h)
        if u0 >= u1 or v0 >= v1:
            return  # outside the field of view
        z_near = float(z.min())
    else:
        u0, u1, v0, v1 = 0, w, 0, h
        z_near = _NEAR_M
    normal = rot[:, 2]
    facing_camera = float(normal @ t) > 0  # Z points into the paper, away from the viewer
    # Mip level: texels no larger than a supersampled pixel at the nearest point of the sheet.
    footprint = z_near / (max(intr.fx, intr.fy) * supersample)
    level = int(np.clip(math.floor(math.log2(footprint / 0.000125)), 0, 6))
    tex = _texture(board, level, not facing_camera)

    s = tex.texel_m
    # texel (col c, row r) centre -> Sp (X, Y, 1) -> pixel (u, v) -> supersampled crop pixel.
    tex_to_sp = np.array([[s, 0.0, tex.x0 + 0.5 * s], [0.0, s, tex.y0 + 0.5 * s], [0.0, 0.0, 1.0]])
    sp_to_px = intr.K @ np.column_stack([rot[:, 0], rot[:, 1], t])
    k = supersample
    # Pixel edges stay aligned: u_hi = k (u + 1/2) - 1/2, then shifted to the crop's origin.
    px_to_crop = np.array(
        [[k, 0.0, (k - 1) / 2 - k * u0], [0.0, k, (k - 1) / 2 - k * v0], [0.0, 0.0, 1.0]]
    )
    hom = px_to_crop @ sp_to_px @ tex_to_sp
    size = (k * (u1 - u0), k * (v1 - v0))
    warped = cv2.warpPerspective(
        tex.image, hom, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )
    if not np.all(z > _NEAR_M):
        # Rays that meet the sheet's plane behind the camera map onto the sheet too: keep only
        # the image side where n . ray has the sign of n . t (hit at positive depth).
        uu = (np.arange(size[0]) + 0.5) / k - 0.5 + u0
        vv = (np.arange(size[1]) + 0.5) / k - 0.5 + v0
        ray_n = (
            normal[0] * ((uu - intr.cx) / intr.fx)[None, :]
            + normal[1] * ((vv - intr.cy) / intr.fy)[:, None]
            + normal[2]
        )
        warped *= ((ray_n * float(normal @ t)) > 0)[..., None]
    small = cv2.resize(warped, (u1 - u0, v1 - v0), interpolation=cv2.INTER_AREA)
    premult, alpha = small[..., :1], small[..., 1:]
    roi = albedo[v0:v1, u0:u1]
    roi *= 1.0 - alpha
    roi += premult


def render_board_view(
    board: AprilTagBoard,
    R_Sc_Sp: np.ndarray,
    t_Sc_Sp: np.ndarray,
    intrinsics: CameraIntrinsics,
    rng: np.random.Generator,
    *,
    blur_px: float = 0.7,
    noise: float = 2.0,
    lighting: Lighting = _DEFAULT_LIGHTING,
    background: np.ndarray | int | None = None,
    supersample: int = 2,
) -> np.ndarray:
    """Render the colour camera's view of the board.

    The sheet is drawn from an exact-coverage texture warped with the homography
    ``K [r1 r2 t]`` of the pose, on a grid ``supersample`` times finer than the image, and
    area-averaged down, so tag corners land where ``intrinsics.project`` puts them (OpenCV
    convention: pixel centres at integer coordinates). Then optical blur, illumination
    (gain, gradient, white balance, black level) and sensor noise are applied.

    Parameters
    ----------
    board : AprilTagBoard
    R_Sc_Sp : (3, 3) array
        Rotation from the board frame to the camera frame.
    t_Sc_Sp : (3,) array
        Board origin in the camera frame, metres.
    intrinsics : CameraIntrinsics
        The colour camera; aligned to depth it has the depth camera's intrinsics.
    rng : numpy.random.Generator
        Source of the view's randomness (lighting, noise, and the background if not given).
    blur_px : float
        Standard deviation of the Gaussian optical blur, pixels (0 = none).
    noise : float
        Standard deviation of the sensor noise, grey levels.
    lighting : Lighting
        Illumination and exposure model.
    background : (H, W, 3) uint8 array, int or None
        What is seen around the board: an RGB image, the seed of a generated cluttered scene
        (the same for every view, as in a video), or None for a clutter drawn from ``rng``.
    supersample : int
        Samples per pixel along each axis for anti-aliasing (>= 1).

    Returns
    -------
    (H, W, 3) uint8
        RGB image.
    """
    import cv2

    rot, t = _check_pose(R_Sc_Sp, t_Sc_Sp)
    if supersample < 1:
        raise ConfigError(f"supersample must be >= 1, got {supersample}")
    if blur_px < 0 or noise < 0:
        raise ConfigError(f"blur_px and noise must be >= 0, got {blur_px}, {noise}")
    h, w = intrinsics.shape
    if background is None or isinstance(background, int | np.integer):
        seed = int(rng.integers(2**31)) if background is None else int(background)
        albedo = _clutter(h, w, seed).copy()
    else:
        bg = np.asarray(background)
        if bg.shape != (h, w, 3):
            raise ShapeError(f"background must have shape {(h, w, 3)}, got {bg.shape}")
        albedo = bg.astype(np.float32) / 255.0

    _paste_board(albedo, board, rot, t, intrinsics, supersample)

    if blur_px > 0:
        albedo = cv2.GaussianBlur(albedo, (0, 0), blur_px)
    gain = lighting.gain * 255.0 * (1.0 + lighting.gain_jitter * float(rng.standard_normal()))
    tint = gain * (1.0 + lighting.tint * rng.standard_normal(3))
    angle = float(rng.uniform(0.0, 2.0 * math.pi))
    ramp_u, ramp_v = _ramps(h, w)
    illumination = cv2.addWeighted(
        ramp_u,
        lighting.gradient * math.cos(angle),
        ramp_v,
        lighting.gradient * math.sin(angle),
        1.0,
    )
    image = cv2.multiply(albedo, (float(tint[0]), float(tint[1]), float(tint[2]), 0.0))
    cv2.multiply(image, illumination, dst=image)
    if noise > 0:
        field = _noise_field(h, w)
        oy, ox = int(rng.integers(0, h + 1)), int(rng.integers(0, w + 1))
        cv2.scaleAdd(field[oy : oy + h, ox : ox + w], noise, image, dst=image)
    # Adding the black level with an 8-bit result rounds and saturates in one pass.
    offset = float(lighting.offset)
    return cv2.add(image, (offset, offset, offset, 0.0), dtype=cv2.CV_8U)


@lru_cache(maxsize=4)
def _ramps(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal and vertical ramps (H, W, 3) float32, zero at the centre, +-1/2 at the edges of
    the longer side (the illumination gradient is a blend of the two)."""
    scale = max(height, width)
    u = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / scale
    v = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / scale
    ramp_u = np.ascontiguousarray(np.broadcast_to(u[None, :, None], (height, width, 3)))
    ramp_v = np.ascontiguousarray(np.broadcast_to(v[:, None, None], (height, width, 3)))
    ramp_u.setflags(write=False)
    ramp_v.setflags(write=False)
    return ramp_u, ramp_v
