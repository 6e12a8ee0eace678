"""Pinhole camera intrinsics (the head-mounted depth/colour camera, real or simulated).

The camera frame ``Sc`` is x right, y down, z along the optical axis. Pixel coordinates follow
OpenCV: the centre of pixel ``(row v, column u)`` sits at the integer coordinate ``(u, v)``, so the
image covers ``[-0.5, width - 0.5] x [-0.5, height - 0.5]``. No lens distortion is modelled: a
RealSense D435 reports its rectified depth stream with zero distortion coefficients.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from handctl.errors import ShapeError


def _as_points(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 0 or pts.shape[-1] != 3:
        raise ShapeError(f"points must have shape (..., 3), got {pts.shape}")
    return pts


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole camera without distortion.

    Attributes
    ----------
    width, height : int
        Image size in pixels.
    fx, fy : float
        Focal lengths in pixels.
    cx, cy : float
        Principal point in pixels (OpenCV convention: pixel centres at integer coordinates).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if not (np.isfinite(self.cx) and np.isfinite(self.cy)):
            raise ShapeError(f"principal point must be finite, got ({self.cx}, {self.cy})")

    @property
    def K(self) -> np.ndarray:
        """Camera matrix, (3, 3) float64, pixels."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape as ``(height, width)``."""
        return (self.height, self.width)

    def project(self, points_Sc: np.ndarray) -> np.ndarray:
        """Project camera-frame points to pixel coordinates.

        Parameters
        ----------
        points_Sc : (..., 3) array
            Points in the camera frame, metres.

        Returns
        -------
        (..., 2) float64 array
            ``(u, v) = (fx x / z + cx, fy y / z + cy)`` in pixels; NaN for points with ``z <= 0``
            (behind the camera they have no meaningful image).
        """
        pts = _as_points(points_Sc)
        z = pts[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv_z = np.where(z > 0.0, 1.0 / np.where(z > 0.0, z, 1.0), np.nan)
        uv = np.empty((*pts.shape[:-1], 2), dtype=np.float64)
        uv[..., 0] = self.fx * pts[..., 0] * inv_z + self.cx
        uv[..., 1] = self.fy * pts[..., 1] * inv_z + self.cy
        return uv

    def in_view(self, points_Sc: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Which points are in front of the camera and project inside the image.

        Parameters
        ----------
        points_Sc : (..., 3) array
            Points in the camera frame, metres.
        margin_px : float
            Distance in pixels a projection must keep from the image border (negative values
            accept points slightly outside).

        Returns
        -------
        (...,) bool array
        """
        pts = _as_points(points_Sc)
        uv = self.project(pts)
        lo = -0.5 + margin_px
        with np.errstate(invalid="ignore"):
            return (
                (pts[..., 2] > 0.0)
                & (uv[..., 0] >= lo)
                & (uv[..., 0] <= self.width - 0.5 - margin_px)
                & (uv[..., 1] >= lo)
                & (uv[..., 1] <= self.height - 0.5 - margin_px)
            )

    def pixel_rays(self) -> np.ndarray:
        """Ray through every pixel centre, scaled to unit z.

        Returns
        -------
        (H, W, 3) float32 array, read-only
            ``((u - cx) / fx, (v - cy) / fy, 1)``; a pixel at depth ``z`` metres shows the point
            ``z * rays[v, u]``. Computed once per intrinsics and cached.
        """
        return self._rays

    @cached_property
    def _rays(self) -> np.ndarray:
        x = (np.arange(self.width, dtype=np.float64) - self.cx) / self.fx
        y = (np.arange(self.height, dtype=np.float64) - self.cy) / self.fy
        rays = np.empty((self.height, self.width, 3), dtype=np.float32)
        rays[..., 0] = x[None, :]
        rays[..., 1] = y[:, None]
        rays[..., 2] = 1.0
        rays.setflags(write=False)
        return rays

    def scaled(self, factor: float) -> CameraIntrinsics:
        """The same camera sampled ``factor`` times finer (e.g. 2.0 doubles width and height).

        Pixel edges, not centres, are kept aligned, so ``cx' = factor (cx + 0.5) - 0.5``.
        """
        if factor <= 0:
            raise ValueError(f"scale factor must be positive, got {factor}")
        return CameraIntrinsics(
            width=round(self.width * factor),
            height=round(self.height * factor),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=factor * (self.cx + 0.5) - 0.5,
            cy=factor * (self.cy + 0.5) - 0.5,
        )


def realsense_d435_depth() -> CameraIntrinsics:
    """Nominal Intel RealSense D435 depth stream at 640x480.

    Source: ``rs-enumerate-devices -c`` of a D435 (realsense-ros issue #2788) reports for
    "Depth / 640x480 / Z16" fx = fy = 384.21 px, ppx = 319.48, ppy = 236.35, zero Brown-Conrady
    coefficients, FOV 79.6 x 64.0 deg. Focal lengths scatter by about a pixel between units; the
    principal point is put at the exact image centre (319.5, 239.5) here because the offset of a
    particular unit carries no information for simulation.

    Returns
    -------
    CameraIntrinsics
    """
    return CameraIntrinsics(width=640, height=480, fx=384.2, fy=384.2, cx=319.5, cy=239.5)
