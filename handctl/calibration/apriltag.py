"""AprilTag board for the camera-to-IMU calibration: board geometry, tag detection, board pose.

The board (paper Sec. 5.3.2) is a printed grid of tag36h11 tags on a stiff plate that carries its
own IMU, aligned with the grid. :class:`BoardSpec` states its geometry (a fact of the real rig,
later read from the rig config); :func:`detect_tags` finds tags in a grey image with OpenCV's
``cv2.aruco.ArucoDetector``; :func:`board_pose` solves a view's board pose by PnP.

Board frame ``Sp`` (OpenCV ``GridBoard`` convention, OpenCV >= 4.7): origin at the outer
top-left corner of the black border of tag ``first_id`` (top-left on the print), X along a row
of tags (right on the print), Y down a column, Z = X x Y into the paper. Tags are numbered row
by row from ``first_id``.

Pixel conventions. Corners returned here follow OpenCV: the centre of pixel (row v, column u) is
the integer point (u, v), as ``cv2.solvePnP`` and :class:`~handctl.geometry.camera.CameraIntrinsics`
use. OpenCV's ``CORNER_REFINE_APRILTAG`` (the AprilTag library's quad fit, the most accurate
refinement on small tags) reports corners with pixel centres at ``i + 0.5``; they are shifted
by -0.5 px here. Corner order per tag is ``detectMarkers``' order: top-left, top-right,
bottom-right, bottom-left of the tag as printed (clockwise in the image for a tag seen from
the front).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import CameraIntrinsics

if TYPE_CHECKING:
    import cv2

__all__ = [
    "APRILTAG_PIXEL_OFFSET",
    "BoardSpec",
    "BoardView",
    "TagDetections",
    "board_pose",
    "detect_tags",
]

APRILTAG_PIXEL_OFFSET = 0.5
"""How far (px, in x and y) ``CORNER_REFINE_APRILTAG`` corners lie right of / below OpenCV's
pixel convention: the AprilTag library puts pixel centres at ``i + 0.5``."""

_FAMILIES = {"tag36h11": 587}
"""Supported tag families and their number of ids."""


@dataclass(frozen=True)
class BoardSpec:
    """Geometry of the printed calibration board.

    Attributes
    ----------
    family : str
        Tag family; only ``"tag36h11"`` (OpenCV's ``DICT_APRILTAG_36h11``).
    rows, cols : int
        Tags per column and per row.
    tag_size_m : float
        Edge of a tag's black border square, metres (OpenCV's ``markerLength``).
    gap_m : float
        White space between neighbouring tags, metres (OpenCV's ``markerSeparation``).
    first_id : int
        Id of the top-left tag; ids increase along rows.

    The defaults describe the simulated rig's board: 4 x 5 tags of 40 mm with 10 mm gaps.
    """

    family: str = "tag36h11"
    rows: int = 4
    cols: int = 5
    tag_size_m: float = 0.04
    gap_m: float = 0.01
    first_id: int = 0

    def __post_init__(self) -> None:
        if self.family not in _FAMILIES:
            raise ConfigError(
                f"unsupported tag family {self.family!r}; use one of {list(_FAMILIES)}"
            )
        if self.rows < 1 or self.cols < 1:
            raise ConfigError(f"a board needs at least one tag, got {self.rows}x{self.cols}")
        if not (self.tag_size_m > 0 and self.gap_m >= 0):
            raise ConfigError(
                f"board needs tag_size_m > 0 and gap_m >= 0, got {self.tag_size_m}, {self.gap_m}"
            )
        last = self.first_id + self.rows * self.cols - 1
        if self.first_id < 0 or last >= _FAMILIES[self.family]:
            raise ConfigError(
                f"tag ids {self.first_id}..{last} exceed {self.family}'s "
                f"0..{_FAMILIES[self.family] - 1}"
            )

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> BoardSpec:
        """Build from a mapping of the field names (e.g. a rig-config table).

        Raises
        ------
        ConfigError
            Unknown keys or bad values.
        """
        unknown = set(d) - {f for f in cls.__dataclass_fields__}
        if unknown:
            raise ConfigError(f"unknown board setting(s) {sorted(unknown)}")
        try:
            return cls(**d)
        except TypeError as exc:
            raise ConfigError(f"bad board settings: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON/TOML-able mapping."""
        return {f: getattr(self, f) for f in self.__dataclass_fields__}

    @property
    def n_tags(self) -> int:
        """Number of tags."""
        return self.rows * self.cols

    @property
    def pitch_m(self) -> float:
        """Distance between the corresponding corners of neighbouring tags, metres."""
        return self.tag_size_m + self.gap_m

    def tag_ids(self) -> np.ndarray:
        """Ids of the tags, (n,) int64, row by row from the top-left."""
        return np.arange(self.first_id, self.first_id + self.n_tags, dtype=np.int64)

    def tag_corners_Sp(self) -> np.ndarray:
        """Corners of every tag's black square in Sp.

        Returns
        -------
        (n, 4, 3) float64, metres
            Per tag (in :meth:`tag_ids` order) top-left, top-right, bottom-right, bottom-left
            as printed; Z = 0.
        """
        r, c = np.divmod(np.arange(self.n_tags), self.cols)
        s = self.tag_size_m
        corners = np.zeros((self.n_tags, 4, 3))
        corners[:, :, 0] = (c * self.pitch_m)[:, None] + np.array([0.0, s, s, 0.0])
        corners[:, :, 1] = (r * self.pitch_m)[:, None] + np.array([0.0, 0.0, s, s])
        return corners

    def tag_centres_Sp(self) -> np.ndarray:
        """Centres of the tags in Sp, (n, 3) float64, metres."""
        return self.tag_corners_Sp().mean(axis=1)


@dataclass(frozen=True, eq=False)
class TagDetections:
    """Tags found in one image.

    Attributes
    ----------
    ids : (K,) int64
        Tag ids.
    corners_px : (K, 4, 2) float64
        Corners (u, v) in pixels, OpenCV convention (pixel centres at integers), in
        ``detectMarkers`` order: top-left, top-right, bottom-right, bottom-left as printed.
    """

    ids: np.ndarray
    corners_px: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        corners = np.asarray(self.corners_px, dtype=np.float64)
        if corners.shape != (ids.shape[0], 4, 2):
            raise ShapeError(
                f"corners_px must have shape ({ids.shape[0]}, 4, 2), got {corners.shape}"
            )
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "corners_px", corners)

    def __len__(self) -> int:
        return int(self.ids.shape[0])


def _detector(family: str, small_tags: bool) -> cv2.aruco.ArucoDetector:
    import cv2

    if family not in _FAMILIES:
        raise ConfigError(f"unsupported tag family {family!r}; use one of {list(_FAMILIES)}")
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    if small_tags:
        # Thresholding windows from 3 px in 2 px steps (31 passes, about 4x slower than
        # OpenCV's 3 passes): small (10-20 px), low-contrast tags need a window that fits.
        params.adaptiveThreshWinSizeMin = 3
        params.adaptiveThreshWinSizeMax = 63
        params.adaptiveThreshWinSizeStep = 2
    # Accept small, slightly blurred or foreshortened quads; tag36h11's Hamming distance of 11
    # keeps the id decoding safe with full error correction.
    params.minMarkerPerimeterRate = 0.01
    params.polygonalApproxAccuracyRate = 0.06
    params.minCornerDistanceRate = 0.02
    params.perspectiveRemovePixelPerCell = 8
    params.perspectiveRemoveIgnoredMarginPerCell = 0.2
    params.maxErroneousBitsInBorderRate = 0.5
    params.errorCorrectionRate = 1.0
    params.minOtsuStdDev = 2.0
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    return cv2.aruco.ArucoDetector(dictionary, params)


_DETECTORS: dict[tuple[str, bool], Any] = {}


def _detect_once(gray: np.ndarray, family: str, small_tags: bool) -> tuple[np.ndarray, np.ndarray]:
    key = (family, small_tags)
    detector = _DETECTORS.get(key)
    if detector is None:
        detector = _DETECTORS.setdefault(key, _detector(family, small_tags))
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None or len(ids) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 2))
    c = np.stack([np.asarray(x, dtype=np.float64).reshape(4, 2) for x in corners])
    return np.asarray(ids, dtype=np.int64).reshape(-1), c - APRILTAG_PIXEL_OFFSET


def detect_tags(
    gray: np.ndarray,
    *,
    family: str = "tag36h11",
    small_tags: bool = False,
    upscale: float | None = None,
) -> TagDetections:
    """Find AprilTags in a grey image, with sub-pixel corners in OpenCV's pixel convention.

    Parameters
    ----------
    gray : (H, W) uint8
        Grey image (convert colour first, e.g. ``cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)``).
    family : str
        Tag family (``"tag36h11"``).
    small_tags : bool
        Sweep the adaptive-threshold window from 3 to 63 px in 2 px steps instead of OpenCV's
        three windows: finds small, low-contrast tags (real photos), about 4x slower.
    upscale : float, optional
        If given (> 1), a second pass on the image enlarged by this factor (bicubic) finds tags
        too small for the first (below ~15 px); its corners are mapped back with
        ``u = (u' + 0.5) / s - 0.5`` and only tags the first pass missed are added. 1.75 finds
        every tag of the real photographs in ``data/apriltag`` (with ``small_tags``);
        calibration frames with tags of 20 px and more need neither.

    Returns
    -------
    TagDetections
        Ids and corners (top-left, top-right, bottom-right, bottom-left as printed), px.

    Raises
    ------
    ShapeError
        ``gray`` is not a 2-D uint8 image.
    """
    img = np.asarray(gray)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ShapeError(f"gray must be a (H, W) uint8 image, got {img.dtype} {img.shape}")
    ids, corners = _detect_once(np.ascontiguousarray(img), family, small_tags)
    if upscale is not None:
        if not upscale > 1.0:
            raise ConfigError(f"upscale must be > 1, got {upscale}")
        import cv2

        big = cv2.resize(img, None, fx=upscale, fy=upscale, interpolation=cv2.INTER_CUBIC)
        ids2, corners2 = _detect_once(big, family, small_tags)
        # Pixel edges stay aligned under resizing, so centres map through the +-0.5 shift.
        corners2 = (corners2 + 0.5) / upscale - 0.5
        centres = corners.mean(axis=1)
        keep = [
            k
            for k in range(len(ids2))
            if centres.shape[0] == 0
            or np.min(np.linalg.norm(centres - corners2[k].mean(axis=0), axis=1)) > 3.0
        ]
        ids = np.concatenate([ids, ids2[keep]])
        corners = np.concatenate([corners, corners2[keep]])
    return TagDetections(ids=ids, corners_px=corners)


@dataclass(frozen=True, eq=False)
class BoardView:
    """The board's pose in one camera frame, optionally with the IMU orientations at that time.

    Attributes
    ----------
    R_Sc_Sp : (3, 3) float64
        Board to camera rotation.
    t_Sc_Sp : (3,) float64, metres
        Board origin in the camera frame.
    rms_px : float
        RMS reprojection error of the tag corners, px.
    n_tags : int
        Tags used.
    ids : (n_tags,) int64
        Their ids.
    centres_Sp, centres_Sc : (n_tags, 3) float64, metres
        Tag centres in the board frame and in the camera frame (from the pose), each centred
        on its own mean: the point sets of the paper's Eq. 14, so that
        ``rotation_from_centered(centres_Sp, centres_Sc)`` is ``R_Sp_Sc``.
    t_ns : int
        Host log time of the image, ns (0 when not from a session).
    R_G_Sh, R_G_Sp : (3, 3) float64 or None
        Head-IMU and board-IMU orientations at the image's capture time (filled in by
        :func:`handctl.calibration.camera_imu.collect_board_views`).
    extra : dict
        Free-form per-view diagnostics (e.g. gyro rates).
    """

    R_Sc_Sp: np.ndarray
    t_Sc_Sp: np.ndarray
    rms_px: float
    n_tags: int
    ids: np.ndarray
    centres_Sp: np.ndarray
    centres_Sc: np.ndarray
    t_ns: int = 0
    R_G_Sh: np.ndarray | None = None
    R_G_Sp: np.ndarray | None = None
    extra: dict[str, float] = field(default_factory=dict)


def board_pose(
    detections: TagDetections,
    spec: BoardSpec,
    intrinsics: CameraIntrinsics,
    *,
    distortion: np.ndarray | None = None,
    min_tags: int = 4,
    max_rms_px: float = 1.0,
) -> BoardView | None:
    """Solve the board's pose from the detected tags (planar PnP on all corners, refined).

    IPPE (the exact planar solution) gives the start, Levenberg-Marquardt refines it over every
    corner of every board tag. Ids that are not on the board, or occur twice, are ignored.

    Parameters
    ----------
    detections : TagDetections
        Tags found in the image (OpenCV pixel convention).
    spec : BoardSpec
        The board.
    intrinsics : CameraIntrinsics
        The camera that took the image.
    distortion : (N,) float64, optional
        OpenCV distortion coefficients; None = none (rectified images).
    min_tags : int
        Fewer board tags than this: no view.
    max_rms_px : float
        A larger RMS reprojection error (a wrong detection, a bent board, motion blur): no view.

    Returns
    -------
    BoardView or None
        The pose, or None when the view is rejected.
    """
    import cv2

    board_ids = spec.tag_ids()
    ids, counts = np.unique(detections.ids, return_counts=True)
    good = ids[(counts == 1) & np.isin(ids, board_ids)]
    if good.shape[0] < max(1, min_tags):
        return None
    rows = [int(np.flatnonzero(detections.ids == i)[0]) for i in good]
    img = detections.corners_px[rows].reshape(-1, 2)
    obj_tags = spec.tag_corners_Sp()[good - spec.first_id]
    obj = obj_tags.reshape(-1, 3)
    K = intrinsics.K
    dist = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return None
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    if not (np.isfinite(rms) and rms <= max_rms_px):
        return None
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3)
    if t[2] <= 0:
        return None
    centres_Sp = obj_tags.mean(axis=1)
    centres_Sc = centres_Sp @ R.T + t
    return BoardView(
        R_Sc_Sp=R,
        t_Sc_Sp=t,
        rms_px=rms,
        n_tags=int(good.shape[0]),
        ids=good.astype(np.int64),
        centres_Sp=centres_Sp - centres_Sp.mean(axis=0),
        centres_Sc=centres_Sc - centres_Sc.mean(axis=0),
    )
