"""Find the hand in a full depth frame and cut a fixed metric window around it (no truth).

Large planes (a table top, a wall, the floor within reach) are removed first: a RANSAC fit over
the foreground samples (plane hypotheses through local triples of samples) takes out up to two
planes that each cover more than ``_PLANE_AREA_M2``,
with an inlier band that grows with the sensor's axial noise (z^2), so a hand resting on a table
stays and a noisy wall at 1 m does not pass for a non-planar blob. The hand is the far end of the
nearest non-planar depth blob: in a head-mounted view the
forearm enters from an image edge and the hand ends it, occluders are flat boxes, and the room
(wall, floor, the user's body) lies farther away. When an occluder cuts the arm, two near blobs
mislead: the forearm stub at the border (too short to hold a forearm and a hand) and the
occluder's edge face (a thin, narrow strip split from its front face); they are taken only when
no other blob is hand-like. A caller-given position hint (e.g. the fusion's prediction)
replaces the search. The crop is a square window of ``CROP_SIZE_M`` at the hand's
depth, resampled to the network input, with depth normalised to [-1, 1] within
``DEPTH_WINDOW_M`` of the centre (denseReg's normalisation; no data and background read +1).

Crop-normalised coordinates ``(U, V, Z)`` (used by the network's targets and outputs) are
``U = (u - u_c) / (size_px / 2)``, ``V = (v - v_c) / (size_px / 2)`` and
``Z = (z - z_c) / (CROP_SIZE_M / 2)``: roughly isotropic, one unit is half the window (125 mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from handctl.errors import ShapeError
from handctl.geometry.camera import CameraIntrinsics

#: Side of the metric crop window, m.
CROP_SIZE_M = 0.25
#: Half-width of the depth window around the crop centre mapped to [-1, 1], m.
DEPTH_WINDOW_M = 0.15
#: Side of the network input, px.
INPUT_SIZE = 64
#: In training, a located crop centre this far from the labelled joints' mean has missed the
#: hand, m (:func:`training_crop`).
MAX_LOCATOR_MISS_M = 0.06

# Search parameters of the hand locator (tuned on simulated frames and the NYU frame).
_STEP = 4  # downsampling of the frame for the blob search
_NEAR_M, _FAR_M = 0.12, 1.15  # depth range where a hand can be
_EDGE_M = 0.03  # neighbouring samples farther apart than this in depth split blobs
_MIN_AREA_M2 = 0.002  # smallest blob that can hold a visible hand (20 cm^2)
_PLANAR_RMS_M = 0.0025  # blobs flatter than this (out-of-plane rms) are walls or boards
_BOARD_AREA_M2 = 0.025  # larger than a hand seen alone (250 cm^2) ...
_BOARD_ASPECT = 0.6  # ... and squarish (second / first principal spread), not an arm ...
_BOARD_RMS_M = 0.010  # ... and thin: an occluding board seen at an angle
_HAND_RADIUS_M = 0.14  # radius of the mean-shift step that moves from fingertip to palm
_MEAN_SHIFT_STEPS = 1
_HINT_RADIUS_M = 0.10  # surface within this distance of a hint is the hand
_BORDER_SAMPLES = 6  # an arm ending this close to the border enters the view there
_STUB_REACH_M = 0.22  # a border blob reaching less far holds no forearm and hand
_STRIP_RMS_M = 0.005  # a free blob thinner than this ...
_STRIP_WIDTH_M = 0.035  # ... and narrower than this is an occluder's edge face
_PLANE_AREA_M2 = 0.06  # a plane covering more than this (600 cm^2, several hands) is scenery
_PLANE_TOL_M = 0.006  # inlier band of a plane at 0 m ...
_PLANE_TOL_Z2 = 0.008  # ... plus this times z^2 (m^-1): about 3 sigma of D435/Kinect noise
_PLANE_HYPOTHESES = 32
_PLANE_REACH = 4  # the other two samples of a plane hypothesis lie within this many samples
_PLANE_SCORE_SAMPLES = 800
_PLANE_REMOVALS = 2
_PLANE_PART_M2 = 0.01  # a connected piece of a plane smaller than this (100 cm^2) stays


@dataclass(frozen=True)
class HandCrop:
    """Where the crop window lies in the frame; maps crop coordinates to the camera frame.

    Attributes
    ----------
    found : bool
        Whether a hand-like blob was found; when False the other fields describe an empty crop.
    centre_uvz : ndarray, shape (3,)
        Pixel u, v (px) and depth (m) of the crop centre.
    size_px : float
        Side of the square window in frame pixels.
    box : tuple of 4 int
        Window ``(u0, v0, u1, v1)`` in frame pixels (may extend past the image).
    depth_window_m : float
        Half-width of the depth normalisation window, m.
    crop_size_m : float
        Metric side of the window at the centre depth, m.
    intrinsics : CameraIntrinsics
        The camera the frame came from.
    """

    found: bool
    centre_uvz: np.ndarray
    size_px: float
    box: tuple[int, int, int, int]
    depth_window_m: float
    crop_size_m: float
    intrinsics: CameraIntrinsics

    @property
    def centre_Sc(self) -> np.ndarray:
        """The crop centre in the camera frame, shape (3,), m."""
        return self.to_camera(np.zeros((1, 3)))[0]

    def to_camera(self, uvz_n: np.ndarray) -> np.ndarray:
        """Crop-normalised ``(U, V, Z)`` points to the camera frame Sc.

        Parameters
        ----------
        uvz_n : ndarray, shape (N, 3)

        Returns
        -------
        ndarray, shape (N, 3), m
        """
        p = np.asarray(uvz_n, dtype=np.float64).reshape(-1, 3)
        uc, vc, zc = self.centre_uvz
        half = 0.5 * self.size_px
        u = uc + p[:, 0] * half
        v = vc + p[:, 1] * half
        z = zc + p[:, 2] * 0.5 * self.crop_size_m
        intr = self.intrinsics
        return np.stack([(u - intr.cx) * z / intr.fx, (v - intr.cy) * z / intr.fy, z], axis=1)

    def from_camera(self, p_Sc: np.ndarray) -> np.ndarray:
        """Camera-frame points to crop-normalised ``(U, V, Z)``.

        Parameters
        ----------
        p_Sc : ndarray, shape (N, 3), m

        Returns
        -------
        ndarray, shape (N, 3)
        """
        p = np.asarray(p_Sc, dtype=np.float64).reshape(-1, 3)
        intr = self.intrinsics
        z = np.where(np.abs(p[:, 2]) > 1e-6, p[:, 2], 1e-6)
        u = intr.fx * p[:, 0] / z + intr.cx
        v = intr.fy * p[:, 1] / z + intr.cy
        uc, vc, zc = self.centre_uvz
        half = 0.5 * self.size_px
        return np.stack(
            [(u - uc) / half, (v - vc) / half, (p[:, 2] - zc) / (0.5 * self.crop_size_m)], axis=1
        )


def check_frame(depth_mm: np.ndarray, intrinsics: CameraIntrinsics) -> None:
    """Raise :class:`ShapeError` unless ``depth_mm`` is a uint16 frame of the camera's size."""
    if not isinstance(intrinsics, CameraIntrinsics):
        raise TypeError(f"intrinsics must be CameraIntrinsics, got {type(intrinsics).__name__}")
    if not isinstance(depth_mm, np.ndarray) or depth_mm.dtype != np.uint16:
        dtype = getattr(depth_mm, "dtype", type(depth_mm).__name__)
        raise ShapeError(f"depth image must be a uint16 array in mm, got {dtype}")
    if depth_mm.shape != intrinsics.shape:
        raise ShapeError(
            f"depth image is {depth_mm.shape}, the camera's intrinsics say {intrinsics.shape}"
        )


@lru_cache(maxsize=8)
def _search_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel coordinates (u, v) of the (h, w) search samples and its border band (read-only)."""
    off = _STEP // 2
    vs, us = np.mgrid[0:h, 0:w].astype(np.float32) * _STEP + off
    m = _BORDER_SAMPLES
    border = np.zeros((h, w), dtype=bool)
    border[:m, :] = border[-m:, :] = border[:, :m] = border[:, -m:] = True
    for a in (us, vs, border):
        a.flags.writeable = False
    return us, vs, border


def _points(z: np.ndarray, us: np.ndarray, vs: np.ndarray, intr: CameraIntrinsics) -> np.ndarray:
    return np.stack([(us - intr.cx) * z / intr.fx, (vs - intr.cy) * z / intr.fy, z], axis=-1)


def _plane_samples(grid: np.ndarray, fg: np.ndarray, area: np.ndarray) -> np.ndarray:
    """Which foreground samples lie on a large plane (True: scenery to remove).

    Parameters
    ----------
    grid : ndarray, shape (h, w, 3), m
        The search samples in the camera frame.
    fg : ndarray, shape (h, w), bool
        Samples within the hand's depth range.
    area : ndarray, shape (h, w), m^2
        Surface area each sample stands for (its footprint at its depth).

    Notes
    -----
    RANSAC with a fixed seed (the result is a function of the frame). Each of
    ``_PLANE_HYPOTHESES`` planes passes through a random foreground sample and two foreground
    samples near it on the grid (local triples hit a plane that covers a fraction f of the
    foreground with probability about f, not f^3); they are scored on a subsample by the area
    of their inliers, and the best is refitted by least squares on its inliers and taken when it
    covers more than ``_PLANE_AREA_M2``; then once more on what is left.
    """
    h, w = fg.shape
    rng = np.random.default_rng(0)
    tol = _PLANE_TOL_M + _PLANE_TOL_Z2 * grid[..., 2] ** 2
    left = fg.copy()
    on_plane = np.zeros_like(fg)
    for _ in range(_PLANE_REMOVALS):
        rows, cols = np.nonzero(left)
        if len(rows) < 3 or float(area[rows, cols].sum()) < _PLANE_AREA_M2:
            break
        seed = rng.integers(0, len(rows), _PLANE_HYPOTHESES)
        r = np.clip(
            rows[seed, None] + rng.integers(-_PLANE_REACH, _PLANE_REACH + 1, (len(seed), 2)),
            0,
            h - 1,
        )
        c = np.clip(
            cols[seed, None] + rng.integers(-_PLANE_REACH, _PLANE_REACH + 1, (len(seed), 2)),
            0,
            w - 1,
        )
        usable = np.all(left[r, c], axis=1)
        p0 = grid[rows[seed[usable]], cols[seed[usable]]]
        p1, p2 = grid[r[usable, 0], c[usable, 0]], grid[r[usable, 1], c[usable, 1]]
        normal = np.cross(p1 - p0, p2 - p0)
        norm = np.linalg.norm(normal, axis=1)
        ok = norm > 1e-9
        if not ok.any():
            break
        normal = normal[ok] / norm[ok, None]
        offset = np.einsum("ij,ij->i", normal, p0[ok])
        sub = rng.integers(0, len(rows), min(_PLANE_SCORE_SAMPLES, len(rows)))
        pts_sub = grid[rows[sub], cols[sub]]
        inside = np.abs(pts_sub @ normal.T - offset) < tol[rows[sub], cols[sub], None]
        best = int(np.argmax(area[rows[sub], cols[sub]] @ inside))
        pts = grid[rows, cols]
        on = np.abs(pts @ normal[best] - offset[best]) < tol[rows, cols]
        if on.sum() >= 3:
            # Refit on the inliers: the normal is the scatter matrix's least eigenvector.
            centre = pts[on].mean(axis=0)
            n = np.linalg.eigh(np.cov(pts[on], rowvar=False))[1][:, 0]
            on = np.abs(pts @ n - centre @ n) < tol[rows, cols]
        if float(area[rows[on], cols[on]].sum()) < _PLANE_AREA_M2:
            break
        on_plane[rows[on], cols[on]] = True
        left[rows[on], cols[on]] = False
    return on_plane


def _mean_shift(points: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
    centre = seed
    for _ in range(_MEAN_SHIFT_STEPS):
        near = np.sum((points - centre) ** 2, axis=1) < _HAND_RADIUS_M**2
        if not near.any():
            return None
        centre = points[near].mean(axis=0)
    return centre


def locate_hand(
    depth_mm: np.ndarray, intrinsics: CameraIntrinsics, hint_Sc: np.ndarray | None = None
) -> np.ndarray | None:
    """The hand's centre of mass in the camera frame, or None when no hand is in the frame.

    Parameters
    ----------
    depth_mm : ndarray, shape (H, W), uint16
        Depth frame, mm (0 = no data).
    intrinsics : CameraIntrinsics
    hint_Sc : ndarray, shape (3,), m, optional
        A predicted hand position; the hand is then the surface within reach of it.

    Returns
    -------
    ndarray, shape (3,), m, or None
    """
    import cv2

    check_frame(depth_mm, intrinsics)
    off = _STEP // 2
    z = depth_mm[off::_STEP, off::_STEP].astype(np.float32) * 1e-3
    h, w = z.shape
    us, vs, border = _search_grid(h, w)
    fg = (z > _NEAR_M) & (z < _FAR_M)
    pixel_area = (_STEP / intrinsics.fx) ** 2  # m^2 per sample at 1 m depth

    if hint_Sc is not None:
        hint = np.asarray(hint_Sc, dtype=np.float64).reshape(-1)
        if hint.shape != (3,) or not np.all(np.isfinite(hint)):
            raise ShapeError(f"hint_Sc must be a finite (3,) point in m, got shape {hint.shape}")
        pts = _points(z[fg], us[fg], vs[fg], intrinsics)
        near = np.sum((pts - hint) ** 2, axis=1) < _HINT_RADIUS_M**2
        if float(np.sum(pts[near, 2] ** 2)) * pixel_area < _MIN_AREA_M2:
            return None
        # No mean-shift from a hint: the dense forearm next to the hand would pull it away.
        return pts[near].mean(axis=0)

    # Take out tables and walls, then split the foreground at depth jumps so that an occluder,
    # the arm and the body separate.
    on_plane = _plane_samples(_points(z, us, vs, intrinsics), fg, z * z * pixel_area)
    # Only large connected pieces of a plane are scenery; an arm or hand crossing it keeps the
    # few samples that happen to lie within its band.
    n_parts, parts = cv2.connectedComponents(on_plane.astype(np.uint8), connectivity=4)
    if n_parts > 1:
        part_area = np.bincount(parts.ravel(), weights=np.square(z, dtype=np.float64).ravel())
        small = part_area * pixel_area < _PLANE_PART_M2
        small[0] = True
        on_plane &= ~small[parts]
    fg &= ~on_plane
    jump = np.zeros_like(fg)
    dzx = np.abs(np.diff(z, axis=1)) > _EDGE_M
    dzy = np.abs(np.diff(z, axis=0)) > _EDGE_M
    jump[:, 1:] |= dzx
    jump[:, :-1] |= dzx
    jump[1:, :] |= dzy
    jump[:-1, :] |= dzy
    _, labels = cv2.connectedComponents((fg & ~jump).astype(np.uint8), connectivity=4)
    # A cheap bound on every blob's area in one pass: blobs far too small for a hand are not
    # looked at one by one (the exact area below decides for the others).
    rough_area = np.bincount(labels.ravel(), weights=np.square(z, dtype=np.float64).ravel())
    rough_area *= pixel_area
    # (demoted, nearness, points, seed): the nearest hand-like blob wins, but a forearm stub
    # or a strip of an occluder's edge only when no other blob is hand-like.
    best: tuple[bool, float, np.ndarray, np.ndarray] | None = None
    for k in np.flatnonzero(rough_area[1:] >= 0.5 * _MIN_AREA_M2).tolist():
        k += 1
        mask = labels == k
        zk = z[mask]
        area = float(np.sum(zk**2)) * pixel_area
        if area < _MIN_AREA_M2:
            continue
        pts = _points(zk, us[mask], vs[mask], intrinsics)
        sub = pts[:: max(1, len(pts) // 400)]
        sv = np.linalg.svd(sub - sub.mean(axis=0), compute_uv=False) / np.sqrt(len(sub))
        # A flat blob is a wall or a board; a large, squarish, thin one is a board seen at an
        # angle (two faces). Arms are long and round, a hand alone is small.
        board = area > _BOARD_AREA_M2 and sv[1] > _BOARD_ASPECT * sv[0] and sv[2] < _BOARD_RMS_M
        if sv[2] < _PLANAR_RMS_M or board:
            continue
        contact = pts[(border & mask)[mask]]
        if len(contact):
            # The arm enters at the border: the hand is the blob's far end from the entry.
            root = contact.mean(axis=0)
            reach2 = np.sum((pts - root) ** 2, axis=1)
            seed = pts[np.argmax(reach2)]
            # Too short for a forearm and a hand: the forearm cut off by an occluder.
            demoted = float(np.sqrt(reach2.max())) < _STUB_REACH_M
        else:
            seed = pts.mean(axis=0)
            # Thin and narrow: the edge face of an occluder, split from its front face.
            demoted = bool(sv[2] < _STRIP_RMS_M and sv[1] < _STRIP_WIDTH_M)
        nearness = float(np.percentile(zk, 10))
        if best is None or (demoted, nearness) < (best[0], best[1]):
            best = (demoted, nearness, pts, seed)
    if best is None:
        return None
    _, _, pts, seed = best
    return _mean_shift(pts, seed)


def crop_at(
    depth_mm: np.ndarray,
    intrinsics: CameraIntrinsics,
    centre_Sc: np.ndarray,
    *,
    input_size: int = INPUT_SIZE,
    crop_size_m: float = CROP_SIZE_M,
    depth_window_m: float = DEPTH_WINDOW_M,
) -> tuple[HandCrop, np.ndarray]:
    """Cut the metric window centred on ``centre_Sc`` and normalise its depth.

    Parameters
    ----------
    depth_mm : ndarray, shape (H, W), uint16
    intrinsics : CameraIntrinsics
    centre_Sc : ndarray, shape (3,), m
        Crop centre in the camera frame (its depth must be positive).
    input_size : int
        Side of the returned image, px.
    crop_size_m, depth_window_m : float
        Window side and depth half-window, m.

    Returns
    -------
    HandCrop
    ndarray, shape (input_size, input_size), float32
        Depth relative to the centre over ``depth_window_m``, clipped to [-1, 1]; no data +1.
    """
    import cv2

    c = np.asarray(centre_Sc, dtype=np.float64).reshape(-1)
    if c.shape != (3,) or not np.all(np.isfinite(c)) or c[2] <= 0.05:
        raise ShapeError(f"crop centre must be a finite (3,) point in front of the camera: {c}")
    uc = intrinsics.fx * c[0] / c[2] + intrinsics.cx
    vc = intrinsics.fy * c[1] / c[2] + intrinsics.cy
    size = crop_size_m * intrinsics.fx / c[2]
    scale = size / input_size
    u0, v0 = uc - 0.5 * size, vc - 0.5 * size
    # dst(x, y) = src(u0 + (x + 0.5) * scale - 0.5, ...): pixel centres map to pixel centres.
    M = np.array([[scale, 0.0, u0 + 0.5 * scale - 0.5], [0.0, scale, v0 + 0.5 * scale - 0.5]])
    window = cv2.warpAffine(
        depth_mm,
        M,
        (input_size, input_size),
        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    rel = (window.astype(np.float32) - np.float32(c[2] * 1000.0)) / np.float32(
        depth_window_m * 1000.0
    )
    image = np.where(window == 0, np.float32(1.0), np.clip(rel, -1.0, 1.0)).astype(np.float32)
    crop = HandCrop(
        found=True,
        centre_uvz=np.array([uc, vc, c[2]]),
        size_px=float(size),
        box=(
            int(np.floor(u0)),
            int(np.floor(v0)),
            int(np.ceil(u0 + size)),
            int(np.ceil(v0 + size)),
        ),
        depth_window_m=depth_window_m,
        crop_size_m=crop_size_m,
        intrinsics=intrinsics,
    )
    return crop, image


def empty_crop(
    intrinsics: CameraIntrinsics, *, input_size: int = INPUT_SIZE
) -> tuple[HandCrop, np.ndarray]:
    """The crop returned when no hand is found (``found=False``, an all-background image)."""
    crop = HandCrop(
        found=False,
        centre_uvz=np.full(3, np.nan),
        size_px=0.0,
        box=(0, 0, 0, 0),
        depth_window_m=DEPTH_WINDOW_M,
        crop_size_m=CROP_SIZE_M,
        intrinsics=intrinsics,
    )
    return crop, np.ones((input_size, input_size), dtype=np.float32)


def crop_hand(
    depth_mm: np.ndarray,
    intrinsics: CameraIntrinsics,
    hint_Sc: np.ndarray | None = None,
    *,
    input_size: int = INPUT_SIZE,
    jitter_Sc: np.ndarray | None = None,
) -> tuple[HandCrop, np.ndarray]:
    """Locate the hand and crop it (the inference path; training adds ``jitter_Sc``).

    Parameters
    ----------
    depth_mm : ndarray, shape (H, W), uint16
    intrinsics : CameraIntrinsics
    hint_Sc : ndarray, shape (3,), m, optional
        Predicted hand position.
    input_size : int
        Side of the network input, px.
    jitter_Sc : ndarray, shape (3,), m, optional
        Offset added to the located centre (training augmentation).

    Returns
    -------
    HandCrop
    ndarray, shape (input_size, input_size), float32
    """
    centre = locate_hand(depth_mm, intrinsics, hint_Sc)
    if centre is None:
        return empty_crop(intrinsics, input_size=input_size)
    if jitter_Sc is not None:
        centre = centre + np.asarray(jitter_Sc, dtype=np.float64)
    return crop_at(depth_mm, intrinsics, centre, input_size=input_size)


def training_crop(
    depth_mm: np.ndarray,
    intrinsics: CameraIntrinsics,
    labelled_centre_Sc: np.ndarray,
    jitter_Sc: np.ndarray,
    *,
    input_size: int = INPUT_SIZE,
) -> tuple[HandCrop, np.ndarray]:
    """The crop of a training sample whose joints are known (a render or a labelled real frame).

    The window is where inference would put it (:func:`locate_hand` from the depth alone) plus
    ``jitter_Sc``, unless the locator finds no hand or a centre farther than
    :data:`MAX_LOCATOR_MISS_M` from ``labelled_centre_Sc``: then it is cut around that centre
    (with the same jitter), since a sample whose window misses the hand teaches nothing. At
    inference a first estimate re-centres such a window (:mod:`handctl.perception.estimator`).

    Parameters
    ----------
    depth_mm : ndarray, shape (H, W), uint16
    intrinsics : CameraIntrinsics
    labelled_centre_Sc : ndarray, shape (3,), m
        Mean of the labelled joints in the camera frame.
    jitter_Sc : ndarray, shape (3,), m
        Offset added to the centre (augmentation).
    input_size : int
        Side of the network input, px.

    Returns
    -------
    HandCrop
    ndarray, shape (input_size, input_size), float32
    """
    centre = np.asarray(labelled_centre_Sc, dtype=np.float64).reshape(3)
    located = locate_hand(depth_mm, intrinsics)
    if located is None or np.linalg.norm(located - centre) > MAX_LOCATOR_MISS_M:
        located = centre
    return crop_at(
        depth_mm,
        intrinsics,
        located + np.asarray(jitter_Sc, dtype=np.float64),
        input_size=input_size,
    )
