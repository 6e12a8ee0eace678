"""What the head-mounted depth camera sees: a z-buffered ray caster with a D435 noise model.

A :class:`Scene` holds analytic primitives in the camera frame ``Sc`` (x right, y down, z forward,
metres): capsules and spheres (the hand's geometric model), oriented boxes (occluders, the torso)
and infinite planes (floor, table, wall). :func:`render_depth` intersects the ray of every pixel
centre exactly with them, keeps the nearest hit, and turns the true depth into what a D435 reports
(:class:`DepthNoise`): axial noise growing with z^2, 1 mm quantisation, minimum and maximum range,
the stereo shadow beside near objects, random holes and flying pixels at depth edges. Triangle
meshes (the skinned hand of :mod:`handctl.sim.hand_mesh`) are intersected exactly too, and
:meth:`DepthNoise.preset` gives the mechanisms of other cameras: Kinect v1 (disparity steps, the
projector's shadow), RealSense D4xx close up (edge fattening, speckle) and SR300/SR305 (flying
pixels, multipath).

Speed is the design constraint (the recorder renders 30 frames/s and must run several times faster
than real time), so

- planes are evaluated as inverse depth, which is affine in the ray coordinates, with one OpenCV
  ``addWeighted`` per plane over precomputed ray grids;
- finite primitives are rasterised only inside their exact projected bounding boxes, and the
  pixels of all primitives of one kind are processed in one vectorised pass, z-buffered with
  ``np.minimum.at``;
- noise comes from fields generated once (per image size and field seed) and sampled each frame at
  offsets drawn from the caller's ``rng``, so a frame is a deterministic function of the scene and
  the generator state, at no per-pixel random-number cost.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from functools import lru_cache
from pathlib import Path

import numpy as np

from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import CameraIntrinsics

_NEAR_EPS_M = 1e-4
"""Primitives reaching closer than this to the camera plane are rasterised over the whole image."""

_SHADOW_TOLERANCE_PX = 0.5
"""A pixel is occluded in the right imager when a nearer pixel lands within half a pixel of it."""


class Surface(IntEnum):
    """What a pixel shows (the ``labels`` image of :class:`DepthRender`)."""

    NOTHING = 0
    """No surface along the ray."""
    HAND = 1
    """The tracked hand (and forearm, if the caller labels it so)."""
    OCCLUDER = 2
    """An object between the camera and the hand."""
    BACKGROUND = 3
    """Floor, table, wall, the user's own body."""


@dataclass(frozen=True)
class Box:
    """An oriented box.

    Attributes
    ----------
    centre : (3,) array
        Centre in the camera frame Sc, metres.
    R_Sc_box : (3, 3) array
        Rotation from the box frame to Sc (columns are the box axes in Sc).
    half_extents : (3,) array
        Half side lengths along the box axes, metres (all > 0).
    label : int
        A :class:`Surface` value.
    """

    centre: np.ndarray
    R_Sc_box: np.ndarray
    half_extents: np.ndarray
    label: int = int(Surface.OCCLUDER)

    def __post_init__(self) -> None:
        centre = np.asarray(self.centre, dtype=np.float64)
        rot = np.asarray(self.R_Sc_box, dtype=np.float64)
        half = np.asarray(self.half_extents, dtype=np.float64)
        if centre.shape != (3,) or rot.shape != (3, 3) or half.shape != (3,):
            raise ShapeError(
                "box needs centre (3,), R_Sc_box (3, 3), half_extents (3,); got "
                f"{centre.shape}, {rot.shape}, {half.shape}"
            )
        if not (np.all(np.isfinite(centre)) and np.all(np.isfinite(rot))):
            raise ShapeError("box centre and rotation must be finite")
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
            raise ShapeError("box R_Sc_box must be a rotation matrix")
        if not np.all(half > 0):
            raise ValueError(f"box half extents must be positive, got {half}")
        object.__setattr__(self, "centre", centre)
        object.__setattr__(self, "R_Sc_box", rot)
        object.__setattr__(self, "half_extents", half)
        object.__setattr__(self, "label", _check_label(self.label))


def _check_label(label: int) -> int:
    value = int(label)
    if value not in (Surface.HAND, Surface.OCCLUDER, Surface.BACKGROUND):
        raise ValueError(f"surface label must be one of 1, 2, 3 (Surface), got {label}")
    return value


def _empty3() -> np.ndarray:
    return np.zeros((0, 3))


def _empty1() -> np.ndarray:
    return np.zeros((0,))


def _empty_int() -> np.ndarray:
    return np.zeros((0,), dtype=np.int64)


@dataclass
class Scene:
    """Everything in front of the camera, in the camera frame Sc (metres).

    Attributes
    ----------
    capsules_a, capsules_b : (N, 3) arrays
        Segment end points of the capsules.
    capsule_radii : (N,) array
        Capsule radii, metres (> 0).
    capsule_labels : (N,) int array
        :class:`Surface` value of each capsule.
    spheres : (M, 3) array
        Sphere centres.
    sphere_radii : (M,) array
        Sphere radii, metres (> 0).
    sphere_labels : (M,) int array
    boxes : list of Box
        Oriented boxes (occluders, torso).
    planes : (K, 4) array
        Infinite planes ``n . x = d`` with unit normal ``n = planes[:, :3]`` and offset
        ``d = planes[:, 3]`` (metres); each is seen from whichever side the camera is on.
    plane_labels : (K,) int array or None
        :class:`Surface` value of each plane; ``None`` labels every plane BACKGROUND.
    triangles : (T, 3, 3) array
        Triangle meshes (the skinned hand of :mod:`handctl.sim.hand_mesh`): the three corners of
        every triangle, metres; seen from both sides.
    triangle_labels : (T,) int array
        :class:`Surface` value of each triangle.

    Notes
    -----
    The camera must be outside every finite primitive; one that contains the camera centre is
    skipped (a real camera cannot be inside the user's hand).
    """

    capsules_a: np.ndarray = field(default_factory=_empty3)
    capsules_b: np.ndarray = field(default_factory=_empty3)
    capsule_radii: np.ndarray = field(default_factory=_empty1)
    capsule_labels: np.ndarray = field(default_factory=_empty_int)
    spheres: np.ndarray = field(default_factory=_empty3)
    sphere_radii: np.ndarray = field(default_factory=_empty1)
    sphere_labels: np.ndarray = field(default_factory=_empty_int)
    boxes: list[Box] = field(default_factory=list)
    planes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    plane_labels: np.ndarray | None = None
    triangles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    triangle_labels: np.ndarray = field(default_factory=_empty_int)

    def __post_init__(self) -> None:
        self.capsules_a = _points(self.capsules_a, "capsules_a")
        self.capsules_b = _points(self.capsules_b, "capsules_b")
        n = len(self.capsules_a)
        if len(self.capsules_b) != n:
            raise ShapeError(f"capsules_b has {len(self.capsules_b)} rows, capsules_a has {n}")
        self.capsule_radii = _radii(self.capsule_radii, n, "capsule_radii")
        self.capsule_labels = _labels(self.capsule_labels, n, "capsule_labels")
        self.spheres = _points(self.spheres, "spheres")
        m = len(self.spheres)
        self.sphere_radii = _radii(self.sphere_radii, m, "sphere_radii")
        self.sphere_labels = _labels(self.sphere_labels, m, "sphere_labels")
        for box in self.boxes:
            if not isinstance(box, Box):
                raise TypeError(f"boxes must hold Box instances, got {type(box).__name__}")
        planes = np.asarray(self.planes, dtype=np.float64).reshape(-1, 4)
        if not np.all(np.isfinite(planes)):
            raise ShapeError("planes must be finite")
        norms = np.linalg.norm(planes[:, :3], axis=1)
        if not np.allclose(norms, 1.0, atol=1e-6):
            raise ShapeError(f"plane normals must be unit vectors, got norms {norms}")
        self.planes = planes
        k = len(planes)
        if self.plane_labels is None:
            self.plane_labels = np.full(k, int(Surface.BACKGROUND), dtype=np.int64)
        else:
            self.plane_labels = _labels(self.plane_labels, k, "plane_labels")
        tris = np.asarray(self.triangles, dtype=np.float64)
        if tris.size == 0:
            tris = np.zeros((0, 3, 3))
        if tris.ndim != 3 or tris.shape[1:] != (3, 3) or not np.all(np.isfinite(tris)):
            raise ShapeError(f"triangles must be finite with shape (T, 3, 3), got {tris.shape}")
        self.triangles = tris
        self.triangle_labels = _labels(self.triangle_labels, len(tris), "triangle_labels")


def _points(value: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, 3))
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ShapeError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ShapeError(f"{name} must be finite")
    return arr


def _radii(value: np.ndarray, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise ShapeError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.all(arr > 0) or not np.all(np.isfinite(arr)):
        raise ShapeError(f"{name} must be positive and finite")
    return arr


def _labels(value: np.ndarray, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value).reshape(-1)
    if arr.shape != (n,):
        raise ShapeError(f"{name} must have shape ({n},), got {arr.shape}")
    out = arr.astype(np.int64)
    if n and not np.all(np.isin(out, [Surface.HAND, Surface.OCCLUDER, Surface.BACKGROUND])):
        raise ShapeError(f"{name} must hold Surface values 1, 2 or 3, got {np.unique(out)}")
    return out


@dataclass(frozen=True)
class DepthNoise:
    """Error model of an Intel RealSense D435 depth stream (active IR stereo).

    Attributes
    ----------
    baseline_m : float
        Stereo baseline, metres (D435: 50 mm). Sets the axial noise and the stereo-shadow width.
    subpixel : float
        RMS sub-pixel disparity error, pixels. Axial noise is
        ``sigma_z = z^2 * subpixel / (fx * baseline)`` (Intel's depth RMS-error formula; 0.08 is
        Intel's typical figure for a well-textured scene). 0 disables the noise.
    noise_correlation_px : float
        Gaussian correlation length of the noise field, pixels: block matching correlates
        neighbouring errors. 0 gives white noise.
    min_range_m, max_range_m : float
        Depth outside ``[min_range_m, max_range_m]`` reads 0. The D435's Min-Z at 640x480 is about
        0.2 m (the disparity search range); beyond ~10 m the error exceeds the reading's use.
    stereo_shadow : bool
        Invalidate pixels the right imager cannot see: a band to the left of near objects, and the
        band at the left image border whose match falls outside the right image. Depth is
        referenced to the left imager, as on a D435.
    hole_fraction : float
        Fraction of pixels lost to random small dropouts (low IR texture, specular spots).
    hole_size_px : int
        Side of a dropout blob, pixels.
    flying_pixel_prob : float
        Probability that a pixel on the far side of a depth edge takes a depth between the two
        surfaces (a "flying pixel").
    edge_jump_m : float
        Depth difference between neighbouring pixels that counts as an edge, metres.
    field_seed : int
        Seed of the pre-generated noise and hole fields (fixed per model, not per frame; each frame
        samples them at offsets drawn from the caller's ``rng``).
    disparity_step_px : float
        Disparity quantisation, pixels (Kinect v1: 1/8 px): depth is reported at
        ``fb / (step * round(fb / (z * step)))``, so its steps grow with z^2. 0: no quantisation
        beyond the 1 mm of the output.
    edge_fattening_px : int
        Largest width, pixels, by which the near side of a depth edge spreads over the far side
        (active stereo's block matching, RealSense D4xx); each frame draws a width in
        ``[0, edge_fattening_px]``.
    speckle_fraction : float
        Fraction of pixels in small blobs (``hole_size_px``) whose depth is off by up to
        ``speckle_m`` (false stereo matches).
    speckle_m : float
        Largest depth error of a speckle blob, metres.
    multipath_m : float
        Coded light / time of flight: light bounced off a farther surface next to a pixel adds to
        its return and biases it away, by up to this many metres at the silhouette of a near
        object over a far background, fading inwards over ``multipath_px``.
    multipath_px : int
        Reach of the multipath bias from a depth edge, pixels.

    Camera presets: :meth:`kinect_v1`, :meth:`d4xx`, :meth:`sr300` (and the D435 default). They
    model each camera's mechanism at handctl's render geometry; the figures are typical
    published ones, not a calibration of any unit.

    Notes
    -----
    The noise field is twice the image size in each direction, so a frame's noise is one of
    about H * W * 2 shifted (and sign-flipped) windows of it; two frames share noise only in the
    rare case that their random offsets nearly coincide.
    """

    baseline_m: float = 0.050
    subpixel: float = 0.08
    noise_correlation_px: float = 1.0
    min_range_m: float = 0.2
    max_range_m: float = 10.0
    stereo_shadow: bool = True
    hole_fraction: float = 0.005
    hole_size_px: int = 2
    flying_pixel_prob: float = 0.3
    edge_jump_m: float = 0.03
    field_seed: int = 20210
    disparity_step_px: float = 0.0
    edge_fattening_px: int = 0
    speckle_fraction: float = 0.0
    speckle_m: float = 0.03
    multipath_m: float = 0.0
    multipath_px: int = 4

    def __post_init__(self) -> None:
        if not self.baseline_m > 0:
            raise ConfigError(f"depth noise baseline_m must be > 0, got {self.baseline_m}")
        if self.subpixel < 0 or self.noise_correlation_px < 0:
            raise ConfigError("depth noise subpixel and noise_correlation_px must be >= 0")
        if not 0 <= self.min_range_m < self.max_range_m:
            raise ConfigError(
                f"depth range needs 0 <= min < max, got [{self.min_range_m}, {self.max_range_m}]"
            )
        if not 0 <= self.hole_fraction < 0.5:
            raise ConfigError(f"hole_fraction must be in [0, 0.5), got {self.hole_fraction}")
        if self.hole_size_px < 1:
            raise ConfigError(f"hole_size_px must be >= 1, got {self.hole_size_px}")
        if not 0 <= self.flying_pixel_prob <= 1:
            raise ConfigError(f"flying_pixel_prob must be in [0, 1], got {self.flying_pixel_prob}")
        if not self.edge_jump_m > 0:
            raise ConfigError(f"edge_jump_m must be > 0, got {self.edge_jump_m}")
        if self.disparity_step_px < 0 or self.edge_fattening_px < 0 or self.multipath_m < 0:
            raise ConfigError(
                "disparity_step_px, edge_fattening_px and multipath_m must be >= 0, got "
                f"{self.disparity_step_px}, {self.edge_fattening_px}, {self.multipath_m}"
            )
        if not 0 <= self.speckle_fraction < 0.5 or self.speckle_m < 0:
            raise ConfigError(
                f"speckle_fraction must be in [0, 0.5) and speckle_m >= 0, got "
                f"{self.speckle_fraction}, {self.speckle_m}"
            )
        if self.multipath_px < 1:
            raise ConfigError(f"multipath_px must be >= 1, got {self.multipath_px}")

    @classmethod
    def kinect_v1(cls) -> DepthNoise:
        """Microsoft Kinect v1 (structured light, PrimeSense; NYU's camera).

        Projector-camera baseline 75 mm at fx 580 px: fb = 43.5 px m, given here at handctl's
        render focal length (384.2 px, the D435 depth stream) as an equivalent baseline of
        0.113 m so that shadows and steps have the Kinect's width in metres. Axial noise
        1.4 mm z^2 (Khoshelham & Elberink 2012), disparity in 1/8 px steps, range 0.5-4 m, the
        projector's shadow beside every near edge, flying pixels rare. Its depth comes from
        correlating a window of the speckle pattern, which spreads the near side of an edge over
        the far side as stereo block matching does: up to 2 px at the render geometry (about
        3 px of the Kinect's own 580 px focal length, 2-4 mm at arm's length).
        """
        return cls(
            baseline_m=0.113,
            subpixel=0.062,
            noise_correlation_px=1.5,
            min_range_m=0.45,
            max_range_m=4.0,
            stereo_shadow=True,
            hole_fraction=0.004,
            hole_size_px=3,
            flying_pixel_prob=0.1,
            disparity_step_px=0.125,
            edge_fattening_px=2,
            field_seed=20211,
        )

    @classmethod
    def d4xx(cls) -> DepthNoise:
        """Intel RealSense D4xx used close up (active IR stereo, D415/D435 at short range).

        The D435 default plus block-matching artefacts: the near side of an edge fattened by up
        to 3 px, speckle of false matches, more dropouts on the low-texture skin.
        """
        return cls(
            subpixel=0.1,
            hole_fraction=0.01,
            edge_fattening_px=3,
            speckle_fraction=0.004,
            flying_pixel_prob=0.3,
            field_seed=20212,
        )

    @classmethod
    def sr300(cls) -> DepthNoise:
        """Intel RealSense SR300 / SR305 (coded light, short range).

        Small projector-camera baseline (shadows a few px), low axial noise, range 0.2-1.5 m,
        flying pixels at most edges and a multipath bias of up to 8 mm at silhouettes.
        """
        return cls(
            baseline_m=0.025,
            subpixel=0.05,
            noise_correlation_px=1.0,
            min_range_m=0.2,
            max_range_m=1.5,
            stereo_shadow=True,
            hole_fraction=0.003,
            flying_pixel_prob=0.6,
            multipath_m=0.008,
            multipath_px=4,
            field_seed=20213,
        )

    @classmethod
    def off(cls, *, min_range_m: float = 0.0, max_range_m: float = 100.0) -> DepthNoise:
        """An ideal sensor: exact depth, quantised to 1 mm, no holes, no shadow."""
        return cls(
            subpixel=0.0,
            min_range_m=min_range_m,
            max_range_m=max_range_m,
            stereo_shadow=False,
            hole_fraction=0.0,
            flying_pixel_prob=0.0,
        )

    @classmethod
    def preset(cls, name: str) -> DepthNoise:
        """The noise model of a camera by name: one of :data:`CAMERA_NOISE_PRESETS`.

        Raises
        ------
        ConfigError
            An unknown name.
        """
        makers = {"d435": cls, "kinect_v1": cls.kinect_v1, "d4xx": cls.d4xx, "sr300": cls.sr300}
        if name not in makers:
            raise ConfigError(f"unknown camera noise {name!r}; choose from {sorted(makers)}")
        return makers[name]()

    def sigma_m(self, z_m: np.ndarray | float, fx_px: float) -> np.ndarray:
        """Axial noise standard deviation at depth ``z_m`` (metres) for focal length ``fx_px``."""
        z = np.asarray(z_m, dtype=np.float64)
        return z * z * self.subpixel / (fx_px * self.baseline_m)


_DEFAULT_NOISE = DepthNoise()

#: Names :meth:`DepthNoise.preset` knows.
CAMERA_NOISE_PRESETS: tuple[str, ...] = ("d435", "kinect_v1", "d4xx", "sr300")


@dataclass(frozen=True)
class DepthRender:
    """One rendered depth frame.

    Attributes
    ----------
    depth_mm : (H, W) uint16
        Depth in millimetres as the sensor reports it; 0 = no data.
    labels : (H, W) uint8
        True :class:`Surface` per pixel, before holes, shadows and range limits. Simulation truth
        for visibility; never published as a sensor stream.
    hand_pixels : int
        Pixels whose true surface is the hand.
    hand_valid_pixels : int
        Hand pixels that also carry depth (not lost to holes, shadow or range).
    """

    depth_mm: np.ndarray
    labels: np.ndarray
    hand_pixels: int
    hand_valid_pixels: int


# ---------------------------------------------------------------------------------------------
# cached per-camera and per-noise-model data


@dataclass(frozen=True)
class _Grids:
    x_grid: np.ndarray  # (H, W) float32 ray x
    y_grid: np.ndarray  # (H, W) float32 ray y
    u_grid: np.ndarray  # (H, W) float32 column index


@lru_cache(maxsize=8)
def _grids(intrinsics: CameraIntrinsics) -> _Grids:
    rays = intrinsics.pixel_rays()
    x_grid = np.ascontiguousarray(rays[..., 0])
    y_grid = np.ascontiguousarray(rays[..., 1])
    u_grid = np.broadcast_to(np.arange(intrinsics.width, dtype=np.float32), intrinsics.shape)
    u_grid = u_grid.copy()
    for arr in (x_grid, y_grid, u_grid):
        arr.setflags(write=False)
    return _Grids(x_grid, y_grid, u_grid)


@lru_cache(maxsize=12)
def _noise_field(height: int, width: int, correlation_px: float, seed: int) -> np.ndarray:
    """Unit-variance Gaussian field of shape (2H, 2W), float32, spatially correlated."""
    import cv2

    rng = np.random.default_rng(seed)
    f = rng.standard_normal((2 * height, 2 * width), dtype=np.float32)
    if correlation_px > 0:
        f = cv2.GaussianBlur(f, (0, 0), correlation_px, borderType=cv2.BORDER_REFLECT)
        f /= f.std()
    f.setflags(write=False)
    return f


@lru_cache(maxsize=12)
def _hole_field(height: int, width: int, fraction: float, size_px: int, seed: int) -> np.ndarray:
    """Mask of shape (2H, 2W), uint16: 0 in dropout blobs, 0xFFFF elsewhere."""
    import cv2

    rng = np.random.default_rng(seed + 1)
    # A blob of side s grows each seed pixel to about s*s pixels; overlap is negligible here.
    seeds = rng.random((2 * height, 2 * width)) < fraction / (size_px * size_px)
    holes = seeds.astype(np.uint8)
    if size_px > 1:
        holes = cv2.dilate(holes, np.ones((size_px, size_px), np.uint8))
    mask = np.where(holes > 0, 0, 0xFFFF).astype(np.uint16)
    mask.setflags(write=False)
    return mask


# ---------------------------------------------------------------------------------------------
# projected bounding boxes


def _axis_extent(
    lateral: np.ndarray, depth: np.ndarray, radius: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact range of ``lateral/depth`` over spheres (tangents from the camera centre).

    Returns ``(lo, hi, bounded)``; where ``bounded`` is False the sphere crosses the camera plane
    and its projection is unbounded.
    """
    bounded = depth - radius > _NEAR_EPS_M
    d2 = np.where(bounded, depth * depth - radius * radius, 1.0)
    root = radius * np.sqrt(np.maximum(lateral * lateral + depth * depth - radius * radius, 0.0))
    lo = (lateral * depth - root) / d2
    hi = (lateral * depth + root) / d2
    return lo, hi, bounded


def _sphere_bounds(
    centres: np.ndarray, radii: np.ndarray, intr: CameraIntrinsics
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel-coordinate extents of spheres: ``(uv_lo (M,2), uv_hi (M,2), bounded (M,))``."""
    x_lo, x_hi, bounded = _axis_extent(centres[:, 0], centres[:, 2], radii)
    y_lo, y_hi, _ = _axis_extent(centres[:, 1], centres[:, 2], radii)
    lo = np.stack([intr.fx * x_lo + intr.cx, intr.fy * y_lo + intr.cy], axis=1)
    hi = np.stack([intr.fx * x_hi + intr.cx, intr.fy * y_hi + intr.cy], axis=1)
    return lo, hi, bounded


def _to_pixel_boxes(
    lo: np.ndarray, hi: np.ndarray, bounded: np.ndarray, behind: np.ndarray, intr: CameraIntrinsics
) -> np.ndarray:
    """Integer half-open pixel boxes ``(u0, u1, v0, v1)`` (P, 4), clipped; empty rows are zeros.

    ``lo``/``hi`` (P, 2) are the pixel extents (finite where ``bounded``); ``bounded`` False means
    the whole image; ``behind`` True means nothing.
    """
    w, h = intr.width, intr.height
    lo = np.where(bounded[:, None], lo, 0.0)
    hi = np.where(bounded[:, None], hi, 0.0)
    boxes = np.empty((len(lo), 4), dtype=np.int64)
    boxes[:, 0] = np.clip(np.floor(lo[:, 0]), 0, w)
    boxes[:, 1] = np.clip(np.ceil(hi[:, 0]) + 1, 0, w)
    boxes[:, 2] = np.clip(np.floor(lo[:, 1]), 0, h)
    boxes[:, 3] = np.clip(np.ceil(hi[:, 1]) + 1, 0, h)
    boxes[~bounded] = (0, w, 0, h)
    empty = behind | (boxes[:, 0] >= boxes[:, 1]) | (boxes[:, 2] >= boxes[:, 3])
    boxes[empty] = 0
    return boxes


# ---------------------------------------------------------------------------------------------
# per-primitive-kind hit computation
#
# Each kind has a setup (per primitive, float64: pixel box, per-pixel coefficient rows cast to
# float32, labels) and a hit function evaluated on all pixels of all primitives of that kind at
# once. Every ray is r = (x, y, 1) with depth z = t, so any dot product r . c is affine in (x, y).
# Spheres are capsules with coincident end points.


@dataclass
class _Kind:
    """Setup of one primitive kind.

    boxes (P, 4) int64 pixel boxes, params (R, P) float32 coefficient rows, labels (P,) uint8,
    hits: function (x, y, rr, p) -> t with p the rows expanded to every pixel (+inf = miss).
    """

    boxes: np.ndarray
    params: np.ndarray
    labels: np.ndarray
    hits: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def _expand(
    boxes: np.ndarray, intr: CameraIntrinsics, roi: tuple[int, int, int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels inside each box, grouped by primitive.

    Returns ``(idx, x, y, counts)``: int32 flat index into the ``roi`` (u0, u1, v0, v1), float32
    ray coordinates and the number of pixels per primitive.
    """
    widths = boxes[:, 1] - boxes[:, 0]
    heights = boxes[:, 3] - boxes[:, 2]
    counts = widths * heights
    # One run per bounding-box row; a run's pixels are consecutive columns.
    run_prim = np.repeat(np.arange(len(boxes)), heights)
    run_start_row = np.cumsum(heights) - heights
    run_v = boxes[run_prim, 2] + (np.arange(len(run_prim)) - run_start_row[run_prim])
    run_w = widths[run_prim]
    run_u0 = boxes[run_prim, 0]
    n = int(run_w.sum())
    run_first = np.cumsum(run_w) - run_w
    ramp = np.arange(n, dtype=np.int32)
    u = np.repeat((run_u0 - run_first).astype(np.int32), run_w)
    u += ramp
    x = np.multiply(u, 1.0 / intr.fx, dtype=np.float32)
    x -= np.float32(intr.cx / intr.fx)
    y = np.repeat(((run_v - intr.cy) / intr.fy).astype(np.float32), run_w)
    u0, u1, v0, _ = roi
    row_base = (run_v - v0) * (u1 - u0) + (run_u0 - u0) - run_first
    idx = np.repeat(row_base.astype(np.int32), run_w)
    idx += ramp
    return idx, x, y, counts


def _affine(coef: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``coef[0] x + coef[1] y + coef[2]`` per element (coef rows already expanded)."""
    out = coef[0] * x
    out += coef[1] * y
    out += coef[2]
    return out


def _keep(t: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """In place: ``t`` where ``ok``, +inf elsewhere (``t`` must be >= 0 where ``ok``).

    Dividing by the mask is an order of magnitude faster than masked assignment: ``t / 1 = t``
    and ``|t / 0| = inf``.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(t, ok, out=t)
    return np.abs(t, out=t)


def _sphere_t(b: np.ndarray, c: np.ndarray, rr: np.ndarray) -> np.ndarray:
    """Nearest positive root of ``rr t^2 + 2 b t + c = 0`` for c > 0; +inf where none.

    Written as ``c / (sqrt(b^2 - rr c) - b)``, which does not cancel when the roots are close.
    """
    h = b * b
    h -= rr * c
    with np.errstate(divide="ignore", invalid="ignore"):
        np.sqrt(h, out=h)  # NaN where the ray misses
        h -= b
        np.fmax(h, 0.0, out=h)  # a miss (NaN) or both roots behind the camera: denominator 0
        return np.divide(c, h, out=h)


def _capsule_hits(x: np.ndarray, y: np.ndarray, rr: np.ndarray, p: np.ndarray) -> np.ndarray:
    bard = _affine(p[0:3], x, y)  # (B - A) . r
    rdoa = _affine(p[3:6], x, y)  # -A . r
    bq = _affine(p[6:9], x, y)
    # Lateral surface: (baba rr - bard^2) t^2 + 2 bq t + c_cyl = 0, near root as in _sphere_t.
    qa = p[9] * rr
    qa -= bard * bard
    h = bq * bq
    h -= qa * p[11]
    with np.errstate(divide="ignore", invalid="ignore"):
        np.sqrt(h, out=h)
        h -= bq
        np.fmax(h, 0.0, out=h)
        t_cyl = np.divide(p[11], h, out=h)
        y_axis = t_cyl * bard  # position along the axis, times |B - A|
        y_axis += p[10]
        _keep(t_cyl, (y_axis >= 0) & (y_axis <= p[14]))
    # fmin, not minimum: a NaN (degenerate lateral hit, e.g. a sphere) must not hide the caps.
    t = np.fmin(t_cyl, _sphere_t(rdoa, p[12], rr))
    rdoa -= bard  # now -B . r, the b coefficient of the sphere at end point B
    return np.fmin(t, _sphere_t(rdoa, p[13], rr), out=t)


def _capsule_kind(scene: Scene, intr: CameraIntrinsics) -> _Kind:
    a = np.concatenate([scene.capsules_a, scene.spheres])
    b = np.concatenate([scene.capsules_b, scene.spheres])
    r = np.concatenate([scene.capsule_radii, scene.sphere_radii])
    labels = np.concatenate([scene.capsule_labels, scene.sphere_labels]).astype(np.uint8)
    ba = b - a
    baba = np.einsum("ij,ij->i", ba, ba)
    baoa = -np.einsum("ij,ij->i", ba, a)
    oaoa = np.einsum("ij,ij->i", a, a)
    c_cyl = baba * oaoa - baoa * baoa - r * r * baba
    c_a = oaoa - r * r
    c_b = np.einsum("ij,ij->i", b, b) - r * r
    # Distance from the camera centre to the segment; inside a capsule nothing is rendered.
    s = np.clip(baoa / np.where(baba > 0, baba, 1.0), 0.0, 1.0)
    inside = np.linalg.norm(a + s[:, None] * ba, axis=1) <= r
    lo_a, hi_a, bd_a = _sphere_bounds(a, r, intr)
    lo_b, hi_b, bd_b = _sphere_bounds(b, r, intr)
    behind = (((a[:, 2] + r) <= 0) & ((b[:, 2] + r) <= 0)) | inside
    boxes = _to_pixel_boxes(
        np.minimum(lo_a, lo_b), np.maximum(hi_a, hi_b), bd_a & bd_b, behind, intr
    )
    # When the camera lies inside the infinite cylinder (or the capsule is a sphere) the lateral
    # surface is never entered first; an impossible slab (length -1) disables it.
    slab = np.where(c_cyl > 0, baba, -1.0)
    bq_coef = baba[:, None] * (-a) - baoa[:, None] * ba
    params = np.concatenate(
        [ba.T, -a.T, bq_coef.T, [baba, baoa, c_cyl, c_a, c_b, slab]], axis=0
    ).astype(np.float32)
    return _Kind(boxes, params, labels, _capsule_hits)


_BOX_CORNERS = np.array(
    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
)


def _box_hits(x: np.ndarray, y: np.ndarray, rr: np.ndarray, p: np.ndarray) -> np.ndarray:
    # Slab method in box coordinates; along axis k the ray direction is R[:, k] . r.
    t_near = np.full(len(x), -np.inf, dtype=np.float32)
    t_far = np.full(len(x), np.inf, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            d = _affine(p[3 * k : 3 * k + 3], x, y)
            t1 = p[9 + k] / d
            t2 = p[12 + k] / d
            np.fmax(t_near, np.fmin(t1, t2), out=t_near)
            np.fmin(t_far, np.fmax(t1, t2), out=t_far)
        ok = (t_near <= t_far) & (t_near > 0)
    return _keep(t_near, ok)


def _box_kind(scene: Scene, intr: CameraIntrinsics) -> _Kind:
    centres = np.array([b.centre for b in scene.boxes])
    rots = np.array([b.R_Sc_box for b in scene.boxes])
    halves = np.array([b.half_extents for b in scene.boxes])
    corners = centres[:, None, :] + np.einsum("bij,bkj->bki", rots, _BOX_CORNERS * halves[:, None])
    z = corners[..., 2]
    bounded = np.all(z > _NEAR_EPS_M, axis=1)
    z_safe = np.where(z > _NEAR_EPS_M, z, 1.0)
    uv = np.stack(
        [
            intr.fx * corners[..., 0] / z_safe + intr.cx,
            intr.fy * corners[..., 1] / z_safe + intr.cy,
        ],
        axis=-1,
    )
    origin_box = -np.einsum("bji,bj->bi", rots, centres)  # camera centre in box coordinates
    inside = np.all(np.abs(origin_box) <= halves, axis=1)
    behind = np.all(z <= 0, axis=1) | inside
    boxes = _to_pixel_boxes(uv.min(axis=1), uv.max(axis=1), bounded, behind, intr)
    params = np.concatenate(
        [
            rots[:, :, 0].T,
            rots[:, :, 1].T,
            rots[:, :, 2].T,
            (-halves - origin_box).T,
            (halves - origin_box).T,
        ],
        axis=0,
    ).astype(np.float32)
    labels = np.array([b.label for b in scene.boxes], dtype=np.uint8)
    return _Kind(boxes, params, labels, _box_hits)


def _triangle_hits(x: np.ndarray, y: np.ndarray, rr: np.ndarray, p: np.ndarray) -> np.ndarray:
    # The ray r passes through the triangle when the three edge functions (a x b) . r share a
    # sign; it meets the triangle's plane n . (t r) = n . a at t = (n . a) / (n . r).
    e0 = _affine(p[0:3], x, y)
    e1 = _affine(p[3:6], x, y)
    e2 = _affine(p[6:9], x, y)
    den = _affine(p[9:12], x, y)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.divide(p[12], den, out=den)
        ok = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
        ok &= t > 0
    return _keep(t, ok)


def _triangle_kind(scene: Scene, intr: CameraIntrinsics) -> _Kind:
    tri = scene.triangles
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b - a, c - a)
    z = tri[..., 2]
    bounded = np.all(z > _NEAR_EPS_M, axis=1)
    z_safe = np.where(z > _NEAR_EPS_M, z, 1.0)
    uv = np.stack(
        [intr.fx * tri[..., 0] / z_safe + intr.cx, intr.fy * tri[..., 1] / z_safe + intr.cy],
        axis=-1,
    )
    behind = np.all(z <= 0, axis=1)
    boxes = _to_pixel_boxes(uv.min(axis=1), uv.max(axis=1), bounded, behind, intr)
    params = np.concatenate(
        [
            np.cross(a, b).T,
            np.cross(b, c).T,
            np.cross(c, a).T,
            normal.T,
            np.einsum("ij,ij->i", normal, a)[None],
        ],
        axis=0,
    ).astype(np.float32)
    return _Kind(boxes, params, scene.triangle_labels.astype(np.uint8), _triangle_hits)


# ---------------------------------------------------------------------------------------------
# the renderer


def _render_planes(
    scene: Scene, grids: _Grids, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """True depth (H, W) float32 (inf = no plane) and labels (H, W) uint8 of the planes."""
    import cv2

    planes = scene.planes
    labels_of = scene.plane_labels
    assert labels_of is not None
    inv_z = np.zeros(shape, dtype=np.float32)
    labels = np.zeros(shape, dtype=np.uint8)
    if len(planes) == 0:
        return np.full(shape, np.inf, dtype=np.float32), labels
    track_labels = len(np.unique(labels_of)) > 1
    term = np.empty(shape, dtype=np.float32)
    for (nx, ny, nz, d), lab in zip(planes, labels_of, strict=True):
        if abs(d) < _NEAR_EPS_M:
            continue  # the plane passes through the camera centre: seen edge-on, shows nothing
        # A point z * (x, y, 1) on the plane has 1/z = (nx x + ny y + nz) / d: affine in the ray.
        cv2.addWeighted(grids.x_grid, nx / d, grids.y_grid, ny / d, nz / d, dst=term)
        if track_labels:
            nearer = cv2.compare(term, inv_z, cv2.CMP_GT)
            labels[nearer > 0] = lab
        cv2.max(inv_z, term, dst=inv_z)
    if not track_labels:
        hit = cv2.compare(inv_z, 0.0, cv2.CMP_GT)
        cv2.bitwise_and(hit, int(labels_of[0]), dst=labels)
    z = cv2.divide(1.0, inv_z)  # inv_z = 0 (no plane in front) gives +inf
    return z, labels


_LABEL_BITS = np.int32(3)
_DEPTH_BITS = np.int32(0x7FFFFFFC)


def _merge_primitives(
    scene: Scene, intr: CameraIntrinsics, z: np.ndarray, labels: np.ndarray
) -> tuple[int, int, int, int] | None:
    """Z-buffer the finite primitives into ``z``/``labels`` in place.

    Returns the pixel box ``(u0, u1, v0, v1)`` (half-open) that holds every primitive pixel, with
    a margin of two pixels so that edges against the background lie inside it; None if no
    primitive can be seen.

    Notes
    -----
    The label rides in the two lowest mantissa bits of the depth (3 ulp, under a micrometre at
    10 m): positive floats order like their int32 bit patterns, so one integer ``minimum.at``
    z-buffers depth and label together, and misses (+inf, NaN) never win.
    """
    kinds = []
    if len(scene.capsules_a) or len(scene.spheres):
        kinds.append(_capsule_kind(scene, intr))
    if scene.boxes:
        kinds.append(_box_kind(scene, intr))
    if len(scene.triangles):
        kinds.append(_triangle_kind(scene, intr))
    if not kinds:
        return None
    all_boxes = np.concatenate([k.boxes for k in kinds])
    all_boxes = all_boxes[all_boxes[:, 1] > all_boxes[:, 0]]
    if len(all_boxes) == 0:
        return None
    u0 = max(int(all_boxes[:, 0].min()) - 2, 0)
    u1 = min(int(all_boxes[:, 1].max()) + 2, intr.width)
    v0 = max(int(all_boxes[:, 2].min()) - 2, 0)
    v1 = min(int(all_boxes[:, 3].max()) + 2, intr.height)
    roi = (u0, u1, v0, v1)
    z_roi = z[v0:v1, u0:u1].copy()
    bits = z_roi.view(np.int32)
    bits &= _DEPTH_BITS
    bits |= labels[v0:v1, u0:u1]
    bits_flat = bits.reshape(-1)
    for kind in kinds:
        idx, x, y, counts = _expand(kind.boxes, intr, roi)
        if len(idx) == 0:
            continue
        rr = x * x
        rr += y * y
        rr += 1.0
        t = kind.hits(x, y, rr, np.repeat(kind.params, counts, axis=1))
        t_bits = t.view(np.int32)
        t_bits &= _DEPTH_BITS
        if np.all(kind.labels == kind.labels[0]):
            t_bits |= np.int32(kind.labels[0])
        else:
            t_bits |= np.repeat(kind.labels.astype(np.int32), counts)
        np.minimum.at(bits_flat, idx, t_bits)
    labels[v0:v1, u0:u1] = bits & _LABEL_BITS
    bits &= ~_LABEL_BITS
    z[v0:v1, u0:u1] = z_roi
    return roi


def _shadow_mask(z_true: np.ndarray, u_grid: np.ndarray, fb: float, reach: int) -> np.ndarray:
    """Pixels of a region that the right imager cannot see.

    Parameters
    ----------
    z_true : (h, w) float32
        True depth, metres (inf = nothing).
    u_grid : (h, w) float32
        Column index of every pixel.
    fb : float
        Focal length times baseline, pixel metres.
    reach : int
        Largest disparity difference in the region, pixels: nothing further right can occlude.

    Returns
    -------
    (h, w) bool
        The right imager sees a point at column ``x_R = u - fb / z``; a pixel is hidden when a
        pixel to its right lands within half a pixel of it or further left.
    """
    import cv2

    h, w = z_true.shape
    window = 1
    while window < reach + 1:
        window *= 2
    # Windowed minimum over the next `window` columns by doubling: the minimum over (u, u + 2k]
    # is that of the windows (u, u + k] and (u + k, u + 2k]. Two buffers avoid aliasing.
    cur = np.full((h, w + window), np.inf, dtype=np.float32)
    x_r = cv2.subtract(u_grid, cv2.divide(fb, z_true))
    cur[:, : w - 1] = x_r[:, 1:]
    other = np.full_like(cur, np.inf)
    k = 1
    while k < window:
        cv2.min(cur[:, :-k], cur[:, k:], dst=other[:, :-k])
        cur, other = other, cur
        k *= 2
    limit = cv2.subtract(cur[:, :w], _SHADOW_TOLERANCE_PX)
    return x_r > limit


def render_depth(
    scene: Scene,
    intrinsics: CameraIntrinsics,
    rng: np.random.Generator,
    noise: DepthNoise = _DEFAULT_NOISE,
) -> DepthRender:
    """Render what the depth camera reports for a scene.

    Parameters
    ----------
    scene : Scene
        Primitives in the camera frame Sc, metres.
    intrinsics : CameraIntrinsics
        The depth camera (e.g. :func:`handctl.geometry.camera.realsense_d435_depth`).
    rng : numpy.random.Generator
        Source of all per-frame randomness; the same generator state gives the same frame.
    noise : DepthNoise
        Sensor error model; ``DepthNoise.off()`` for exact depth.

    Returns
    -------
    DepthRender
        ``depth_mm`` (H, W) uint16 millimetres with 0 = no data, ``labels`` (H, W) uint8 true
        surfaces, and hand pixel counts.
    """
    import cv2

    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
    grids = _grids(intrinsics)
    shape = intrinsics.shape
    h, w = shape
    fb = intrinsics.fx * noise.baseline_m

    z, labels = _render_planes(scene, grids, shape)
    roi = _merge_primitives(scene, intrinsics, z, labels)

    hidden_roi = None
    band = 0
    hidden_band = None
    if noise.stereo_shadow:
        band = min(w, math.ceil(fb / max(noise.min_range_m, 1e-3)) + 1)
        x_r = grids.u_grid[:, :band] - fb / z[:, :band]
        hidden_band = x_r < -0.5  # the match would fall left of the right image
        if roi is not None:
            u0, u1, v0, v1 = roi
            z_near = float(np.min(z[v0:v1, u0:u1]))
            reach = min(math.ceil(fb / z_near), w) if z_near > 0 else w
            s0 = max(u0 - reach, 0)
            hidden_roi = _shadow_mask(z[v0:v1, s0:u1], grids.u_grid[v0:v1, s0:u1], fb, reach)

    # Range limits: inf (no surface) exceeds max_range and reads 0 too.
    cv2.threshold(z, noise.max_range_m, 0.0, cv2.THRESH_TOZERO_INV, dst=z)
    cv2.threshold(z, noise.min_range_m, 0.0, cv2.THRESH_TOZERO, dst=z)

    if noise.subpixel > 0:
        field_ = _noise_field(h, w, noise.noise_correlation_px, noise.field_seed)
        oy, ox = rng.integers(0, h + 1), rng.integers(0, w + 1)
        sign = 1.0 if rng.random() < 0.5 else -1.0
        # z += z * (k z n) with k = subpixel / (f b): sigma_z = k z^2, no data (0) stays 0.
        rel = cv2.multiply(z, field_[oy : oy + h, ox : ox + w], scale=sign * noise.subpixel / fb)
        cv2.accumulateProduct(z, rel, z)

    if roi is not None and noise.flying_pixel_prob > 0:
        _add_flying_pixels(z, roi, noise, rng)
    if roi is not None and (noise.edge_fattening_px > 0 or noise.multipath_m > 0):
        _edge_effects(z, roi, noise, rng)
    if noise.disparity_step_px > 0:
        # z -> fb / (step * round(fb / (z step))); no data (0) has an infinite level and stays 0.
        step_fb = np.float32(noise.disparity_step_px / fb)
        with np.errstate(divide="ignore"):
            levels = np.rint(1.0 / (z * step_fb))
        np.divide(1.0, levels * step_fb, out=z)
    if noise.speckle_fraction > 0:
        speckle = _hole_field(
            h, w, noise.speckle_fraction, noise.hole_size_px, noise.field_seed + 7
        )
        sy, sx = rng.integers(0, h + 1), rng.integers(0, w + 1)
        blobs = speckle[sy : sy + h, sx : sx + w] == 0
        offsets = _noise_field(h, w, 3.0, noise.field_seed + 7)
        oy, ox = rng.integers(0, h + 1), rng.integers(0, w + 1)
        shift = np.clip(offsets[oy : oy + h, ox : ox + w], -1.0, 1.0) * np.float32(noise.speckle_m)
        z[blobs & (z > 0)] += shift[blobs & (z > 0)]

    if hidden_band is not None:
        z[:, :band][hidden_band] = 0.0
    if hidden_roi is not None and roi is not None:
        u0, u1, v0, v1 = roi
        s0 = u1 - hidden_roi.shape[1]
        z[v0:v1, s0:u1][hidden_roi] = 0.0

    # Noise can push a valid reading just outside the range; the sensor reports those as 0 too.
    cv2.threshold(z, noise.max_range_m, 0.0, cv2.THRESH_TOZERO_INV, dst=z)
    cv2.threshold(z, noise.min_range_m, 0.0, cv2.THRESH_TOZERO, dst=z)
    depth_mm = cv2.multiply(z, 1000.0, dtype=cv2.CV_16U)  # rounds and saturates
    if noise.hole_fraction > 0:
        holes = _hole_field(h, w, noise.hole_fraction, noise.hole_size_px, noise.field_seed)
        hy, hx = rng.integers(0, h + 1), rng.integers(0, w + 1)
        cv2.bitwise_and(depth_mm, holes[hy : hy + h, hx : hx + w], dst=depth_mm)

    hand_pixels, hand_valid = _count_hand(labels, depth_mm, roi, scene)
    return DepthRender(depth_mm, labels, hand_pixels, hand_valid)


def _add_flying_pixels(
    z: np.ndarray, roi: tuple[int, int, int, int], noise: DepthNoise, rng: np.random.Generator
) -> None:
    """Move a random share of far-side edge pixels to a depth between both sides, in place.

    ``z`` (H, W) float32 depth in metres with 0 = no data. Only the primitives' pixel box ``roi``
    can hold depth edges (planes meet without a jump).
    """
    import cv2

    u0, u1, v0, v1 = roi
    zr = z[v0:v1, u0:u1]
    far_rc, near_rc = [], []
    for dv, du in ((0, 1), (1, 0)):
        hh, ww = zr.shape[0] - dv, zr.shape[1] - du
        if hh < 1 or ww < 1:
            continue
        a, b = zr[:hh, :ww], zr[dv:, du:]
        found = cv2.findNonZero(cv2.compare(cv2.absdiff(a, b), noise.edge_jump_m, cv2.CMP_GT))
        if found is None:
            continue
        found = found.reshape(-1, 2)  # (x, y) pairs; OpenCV versions differ in the shape
        cols, rows = found[:, 0], found[:, 1]
        za, zb = a[rows, cols], b[rows, cols]
        both = (za > 0) & (zb > 0)  # an edge against "no data" does not fly
        rows, cols, za, zb = rows[both], cols[both], za[both], zb[both]
        b_far = zb > za
        far_rc.append((rows + dv * b_far, cols + du * b_far))
        near_rc.append((rows + dv * ~b_far, cols + du * ~b_far))
    if not far_rc:
        return
    far_r = np.concatenate([r for r, _ in far_rc])
    far_c = np.concatenate([c for _, c in far_rc])
    near_r = np.concatenate([r for r, _ in near_rc])
    near_c = np.concatenate([c for _, c in near_rc])
    chosen = rng.random(len(far_r)) < noise.flying_pixel_prob
    far_r, far_c, near_r, near_c = far_r[chosen], far_c[chosen], near_r[chosen], near_c[chosen]
    mix = rng.random(len(far_r)).astype(np.float32)
    far_z = zr[far_r, far_c]
    near_z = zr[near_r, near_c]
    zr[far_r, far_c] = far_z + mix * (near_z - far_z)


def _edge_effects(
    z: np.ndarray, roi: tuple[int, int, int, int], noise: DepthNoise, rng: np.random.Generator
) -> None:
    """Edge fattening (near depth spreads over the far side) and multipath bias, in place.

    ``z`` (H, W) float32 depth in metres with 0 = no data; only the primitives' pixel box
    ``roi`` (grown by the effects' reach) can hold depth edges.
    """
    import cv2

    reach = max(noise.edge_fattening_px, noise.multipath_px) + 1
    u0, u1, v0, v1 = roi
    h, w = z.shape
    u0, u1, v0, v1 = max(u0 - reach, 0), min(u1 + reach, w), max(v0 - reach, 0), min(v1 + reach, h)
    zr = z[v0:v1, u0:u1]
    big = np.float32(1e6)
    near = np.where(zr > 0, zr, big)
    if noise.edge_fattening_px > 0:
        width = int(rng.integers(0, noise.edge_fattening_px + 1))
        if width > 0:
            kernel = np.ones((2 * width + 1, 2 * width + 1), np.uint8)
            nearest = cv2.erode(near, kernel)
            spread = (nearest < big) & (near - nearest > noise.edge_jump_m)
            zr[spread] = nearest[spread]
    if noise.multipath_m > 0:
        k = 2 * noise.multipath_px + 1
        farthest = cv2.dilate(
            np.where(zr > 0, zr, 0.0).astype(np.float32), np.ones((k, k), np.uint8)
        )
        gap = farthest - zr
        bias = np.float32(noise.multipath_m) * np.clip(gap / np.float32(0.2), 0.0, 1.0)
        has = (zr > 0) & (gap > noise.edge_jump_m)
        # Strongest at the silhouette, fading over multipath_px inwards.
        fade = cv2.blur(has.astype(np.float32), (k, k))
        zr += np.where(zr > 0, bias * fade, 0.0).astype(np.float32)


def _count_hand(
    labels: np.ndarray,
    depth_mm: np.ndarray,
    roi: tuple[int, int, int, int] | None,
    scene: Scene,
) -> tuple[int, int]:
    """Hand pixels (true) and those with depth; only the primitives' box can hold them unless a
    plane is labelled as hand."""
    import cv2

    assert scene.plane_labels is not None
    if np.any(scene.plane_labels == Surface.HAND):
        lab, dep = labels, depth_mm
    elif roi is None:
        return 0, 0
    else:
        u0, u1, v0, v1 = roi
        lab, dep = labels[v0:v1, u0:u1], depth_mm[v0:v1, u0:u1]
    is_hand = cv2.compare(lab, int(Surface.HAND), cv2.CMP_EQ)
    valid = cv2.compare(dep, 0, cv2.CMP_GT)
    return cv2.countNonZero(is_hand), cv2.countNonZero(cv2.bitwise_and(is_hand, valid))


# ---------------------------------------------------------------------------------------------
# helpers for consumers of depth images


def depth_to_points(depth_mm: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Back-project a depth image to camera-frame points.

    Parameters
    ----------
    depth_mm : (H, W) integer or float array
        Depth in millimetres; 0 = no data.
    intrinsics : CameraIntrinsics
        Intrinsics of the depth image.

    Returns
    -------
    (H, W, 3) float32 array
        Points in Sc, metres; pixels without data give (0, 0, 0).
    """
    depth = np.asarray(depth_mm)
    if depth.shape != intrinsics.shape:
        raise ShapeError(f"depth image has shape {depth.shape}, intrinsics {intrinsics.shape}")
    z = depth.astype(np.float32) * np.float32(1e-3)
    return intrinsics.pixel_rays() * z[..., None]


_LABEL_COLOURS_BGR = np.array(
    [[0, 0, 0], [80, 180, 255], [60, 60, 220], [160, 160, 160]], dtype=np.uint8
)


def save_depth_png(
    path: str | Path, depth_mm: np.ndarray, labels: np.ndarray | None = None
) -> Path:
    """Write a depth image as a colour-mapped PNG for people to look at.

    Valid depth is mapped near-to-far with OpenCV's TURBO colour map over its 1st-99th
    percentile; pixels without data are black. With ``labels`` the label image is placed to the
    right (hand orange, occluder red, background grey, nothing black).

    Parameters
    ----------
    path : str or Path
        Output file; the extension is forced to ``.png``.
    depth_mm : (H, W) uint16 array
        Depth in millimetres, 0 = no data.
    labels : (H, W) uint8 array, optional
        :class:`Surface` per pixel.

    Returns
    -------
    Path
        The file written.
    """
    from handctl.session.preview import depth_to_bgr, write_png

    depth = np.asarray(depth_mm)
    image = depth_to_bgr(depth)
    if labels is not None:
        lab = np.asarray(labels)
        if lab.shape != depth.shape:
            raise ShapeError(f"labels have shape {lab.shape}, depth {depth.shape}")
        lab_img = _LABEL_COLOURS_BGR[np.clip(lab, 0, len(_LABEL_COLOURS_BGR) - 1)]
        image = np.concatenate([image, lab_img], axis=1)
    return write_png(Path(path).with_suffix(".png"), image)
