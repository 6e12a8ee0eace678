"""The surface a depth camera observes, and joints kept out of the free space in front of it.

A depth pixel says two things: something is at depth ``s`` along its ray, and nothing is nearer
(the camera sees through the free space in front of the surface). A hand joint lies inside its
finger or palm, a few mm under the skin the camera sees, or behind another surface when it is
occluded, but never in the free space. The network does not know this: its joints on real frames
fall a few pixels beside a finger (a fingertip over the background) or float in front of the hand.

:func:`carve_free_space` moves each joint that lies in the free space to the nearest place the
observation allows. A joint in front of a near surface at its pixel (within ``reach_m``: its own
finger) goes back along its ray to :data:`JOINT_UNDER_SKIN_M` under that surface; a joint over
the background, a far surface or a hole goes sideways, at its depth, to the nearest pixel whose
surface it lies on (from ``front_m`` in front of it to :data:`JOINT_UNDER_SKIN_M` + ``front_m``
behind), then to :data:`JOINT_UNDER_SKIN_M` under it; a joint with no such pixel within
``reach_m`` stays, *stranded*: the observation contradicts it (the estimator gives it no
confidence). Joints on or behind the observed surface are never moved: they may be occluded.

Not from the paper: denseReg's joints come from the offset votes alone. The free-space constraint
is the one that model-based depth trackers put on their hand models (e.g. Tagliasacchi et al.
2015: model points must project inside the sensor's silhouette and not in front of its points).

The observed surface at a pixel is the median of the valid depths in a
:data:`SURFACE_WINDOW_PX`-square window around it (holes and edges): the definition the
label-free checks of :mod:`handctl.evaluation.depth_dataset` use too.
"""

from __future__ import annotations

import numpy as np

from handctl.errors import ShapeError
from handctl.geometry.camera import CameraIntrinsics

__all__ = [
    "JOINT_UNDER_SKIN_M",
    "SURFACE_WINDOW_PX",
    "carve_free_space",
    "surface_depth_m",
]

#: Side of the window whose median valid depth is the observed surface at a pixel, px.
SURFACE_WINDOW_PX = 5
#: How far a joint lies under the skin the camera sees (a finger's radius, about), m.
JOINT_UNDER_SKIN_M = 0.008
#: A joint this far in front of the observed surface is still on it (sensor noise), m.
FRONT_TOLERANCE_M = 0.005
#: How far a joint in the free space may be moved to the surface, m.
REACH_M = 0.03
# Candidate pixels whose windows are judged at once, nearest first.
_BLOCK = 64


def _padded(depth_mm: np.ndarray) -> np.ndarray:
    """The depth with a border of no data as wide as half a window, (H + S - 1, W + S - 1)."""
    return np.pad(depth_mm, SURFACE_WINDOW_PX // 2)


def _window_medians(padded: np.ndarray, iuv: np.ndarray) -> np.ndarray:
    """Median of the valid depths in the window around each pixel ``iuv`` (K, 2) of the image
    that ``padded`` holds, (K,), m (NaN for a window without any)."""
    offs = np.arange(SURFACE_WINDOW_PX)
    win = padded[
        iuv[:, 1, None, None] + offs[None, :, None], iuv[:, 0, None, None] + offs[None, None, :]
    ].reshape(len(iuv), -1)
    n = (win > 0).sum(axis=1)
    # No data sorts last: the k-th smallest valid depth is column k of the sorted window.
    ordered = np.sort(np.where(win > 0, win, np.iinfo(np.int64).max).astype(np.int64), axis=1)
    rows = np.arange(len(win))
    lo = ordered[rows, np.maximum(n - 1, 0) // 2]
    hi = ordered[rows, np.maximum(n, 1) // 2 - (n == 0)]
    return np.where(n > 0, (lo + hi) * 0.5e-3, np.nan)


def surface_depth_m(
    depth_mm: np.ndarray, uv_px: np.ndarray, *, padded: np.ndarray | None = None
) -> np.ndarray:
    """The observed surface's depth at pixels (module docstring).

    Parameters
    ----------
    depth_mm : ndarray, shape (H, W), uint16
        Depth, mm (0 = no data).
    uv_px : ndarray, shape (K, 2)
        Pixels (u, v); rounded to the nearest.
    padded : ndarray, optional
        ``depth_mm`` already padded by half a window (a caller that looks up more windows of
        the same frame pads it once).

    Returns
    -------
    ndarray, shape (K,), m
        NaN where the pixel lies outside the image or its window holds no depth.
    """
    uv = np.asarray(uv_px, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ShapeError(f"pixels must have shape (K, 2), got {uv.shape}")
    if depth_mm.ndim != 2:
        raise ShapeError(f"depth must have shape (H, W), got {depth_mm.shape}")
    h, w = depth_mm.shape
    out = np.full(len(uv), np.nan)
    ok = np.isfinite(uv).all(axis=1)
    iuv = np.zeros((len(uv), 2), dtype=np.intp)
    iuv[ok] = np.rint(uv[ok]).astype(np.intp)
    ok &= (iuv[:, 0] >= 0) & (iuv[:, 0] < w) & (iuv[:, 1] >= 0) & (iuv[:, 1] < h)
    if ok.any():
        out[ok] = _window_medians(padded if padded is not None else _padded(depth_mm), iuv[ok])
    return out


def _nearest_surface_pixel(
    depth_mm: np.ndarray,
    padded: np.ndarray,
    u: int,
    v: int,
    z: float,
    radius_px: int,
    front_m: float,
) -> tuple[int, int, float] | None:
    """The nearest pixel within ``radius_px`` of (u, v) whose observed surface a point at depth
    ``z`` lies on (``front_m`` in front of it to ``JOINT_UNDER_SKIN_M + front_m`` behind), with
    that surface's depth; None when there is none."""
    h, w = depth_mm.shape
    u0, u1 = max(u - radius_px, 0), min(u + radius_px + 1, w)
    v0, v1 = max(v - radius_px, 0), min(v + radius_px + 1, h)
    patch = depth_mm[v0:v1, u0:u1].astype(np.float64) * 1e-3
    lo, hi = z - JOINT_UNDER_SKIN_M - 2 * front_m, z + 2 * front_m
    vv, uu = np.nonzero((patch >= lo) & (patch <= hi))  # the window's median needs such pixels
    if vv.size == 0:
        return None
    cu, cv = uu + u0, vv + v0
    d2 = (cu - u) ** 2 + (cv - v) ** 2
    keep = d2 <= radius_px**2
    cu, cv, d2 = cu[keep], cv[keep], d2[keep]
    order = np.argsort(d2, kind="stable")
    cu, cv = cu[order], cv[order]
    for start in range(0, len(cu), _BLOCK):  # nearest first; the first block mostly decides
        bu, bv = cu[start : start + _BLOCK], cv[start : start + _BLOCK]
        s = _window_medians(padded, np.stack([bu, bv], axis=1))
        hits = np.flatnonzero((z >= s - front_m) & (z <= s + JOINT_UNDER_SKIN_M + front_m))
        if hits.size:
            k = hits[0]
            return int(bu[k]), int(bv[k]), float(s[k])
    return None


def carve_free_space(
    joints_Sc: np.ndarray,
    depth_mm: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    front_m: float = FRONT_TOLERANCE_M,
    reach_m: float = REACH_M,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joints moved out of the free space in front of the observed surface (module docstring).

    Parameters
    ----------
    joints_Sc : ndarray, shape (J, 3), m
        Estimated joints in the camera frame (rows with NaN or z <= 0 are left alone).
    depth_mm : ndarray, shape (H, W), uint16
        The frame's depth, mm (0 = no data), the size the intrinsics give.
    intrinsics : CameraIntrinsics
    front_m : float
        How far in front of the surface a joint still counts as on it, m.
    reach_m : float
        How far a joint may be moved, m.

    Returns
    -------
    joints_Sc : ndarray, shape (J, 3), m
    moved_m : ndarray, shape (J,), m
        How far each joint was moved (0 for those left alone).
    stranded : ndarray, shape (J,), bool
        Joints in the free space with no surface within reach (left where they were).
    """
    p = np.asarray(joints_Sc, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ShapeError(f"joints must have shape (J, 3), got {p.shape}")
    if depth_mm.shape != intrinsics.shape:
        raise ShapeError(f"depth image is {depth_mm.shape}, the intrinsics say {intrinsics.shape}")
    out = p.copy()
    usable = np.isfinite(p).all(axis=1) & (np.nan_to_num(p[:, 2]) > 0)
    uv = np.full((len(p), 2), np.nan)
    uv[usable] = intrinsics.project(p[usable])
    padded = _padded(depth_mm)
    surface = surface_depth_m(depth_mm, uv, padded=padded)
    stranded = np.zeros(len(p), dtype=bool)
    for j in np.flatnonzero(usable):
        z = p[j, 2]
        s = surface[j]
        if np.isfinite(s) and z >= s - front_m:
            continue  # on the surface, or behind it (perhaps occluded)
        if np.isfinite(s) and s - z <= reach_m:  # in front of its own finger: back along the ray
            out[j] = p[j] * ((s + JOINT_UNDER_SKIN_M) / z)
            continue
        u, v = np.rint(uv[j]).astype(int)
        radius = int(np.ceil(reach_m * max(intrinsics.fx, intrinsics.fy) / z))
        hit = _nearest_surface_pixel(depth_mm, padded, int(u), int(v), z, radius, front_m)
        if hit is None:
            stranded[j] = True
            continue
        hu, hv, hs = hit
        z_new = max(z, hs + JOINT_UNDER_SKIN_M)
        out[j] = [
            (hu - intrinsics.cx) / intrinsics.fx * z_new,
            (hv - intrinsics.cy) / intrinsics.fy * z_new,
            z_new,
        ]
    moved = np.where(usable, np.linalg.norm(np.nan_to_num(out - p), axis=1), 0.0)
    return out, moved, stranded
