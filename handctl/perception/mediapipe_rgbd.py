"""MediaPipe Hands on a colour image registered to the depth, lifted to 3-D with the depth: an
optional estimator for RGB-D rigs (``handctl pose --estimator mediapipe``; issue 23).

MediaPipe Hands (Google, Apache-2.0; its models ship inside the ``mediapipe`` wheel and run
offline) finds a hand in the colour image and regresses its 21 landmarks in pixels; it was
trained on real photographs, which handctl's depth network has never seen. Each landmark is
lifted with the registered depth: the surface depth at its pixel is the median of the valid
depths of a :data:`WINDOW_PX` square window (holes, edges), and the joint is put
:data:`RAY_OFFSET_M` farther along the pixel's ray, because a landmark lies on the skin the
camera sees and a joint inside the finger (on the NYU frame this removes most of the fingers'
bias). The landmarks map onto ``H_D`` by :data:`handctl.perception.joint_maps.MEDIAPIPE`; the
three ``H_D`` nodes MediaPipe has no landmark for are derived from its wrist point and knuckles
with the proportions of handctl's default hand (:func:`complete_hand`).

Confidence (the role of α, not the paper's heatmap α, which needs heatmaps MediaPipe does not
give): each landmark's α is MediaPipe's hand score, multiplied by :data:`EDGE_FACTOR` when its
depth window straddles an edge (interquartile range over :data:`EDGE_IQR_M`) or holds fewer
than half valid pixels (the lifted depth may then be the background's); the derived nodes get
half the least α of the landmarks they come from. The paper's ambiguity rules then apply as to
the depth network's α.

The estimator needs the ``mediapipe`` package, which brings its own OpenCV (``cv2``) build: install
it in a separate environment (``docs/real_depth.md``), never beside ``opencv-python-headless``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from handctl.body.hand import JOINT_INDEX, JOINT_NAMES
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.crop import CROP_SIZE_M, DEPTH_WINDOW_M, HandCrop, check_frame, empty_crop
from handctl.perception.estimator import DepthPose
from handctl.perception.joint_maps import MEDIAPIPE
from handctl.perception.surface import JOINT_UNDER_SKIN_M, SURFACE_WINDOW_PX

#: Side of the window whose median valid depth is the surface at a landmark, px.
WINDOW_PX = SURFACE_WINDOW_PX
#: A lifted landmark is moved this far along its ray, from the skin into the finger, m.
RAY_OFFSET_M = JOINT_UNDER_SKIN_M
#: A depth window with an interquartile range above this straddles an edge, m.
EDGE_IQR_M = 0.015
#: α of a landmark whose depth is doubtful, as a share of the hand score.
EDGE_FACTOR = 0.3
# Proportions of handctl's default hand (handctl.body.hand.default_hand_shape): the palm centre
# lies 0.56 of the way from the wrist centre to the middle MCP, the wrist is 0.97 times as
# wide as the index-to-pinky knuckle span.
_PALM_RATIO = 0.56
_WRIST_WIDTH_RATIO = 0.97


def lift_landmarks(
    uv_px: np.ndarray,
    depth_mm: np.ndarray,
    intrinsics: CameraIntrinsics,
    *,
    ray_offset_m: float = RAY_OFFSET_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels to camera-frame points with the registered depth.

    Parameters
    ----------
    uv_px : ndarray, shape (K, 2)
        Landmark pixels (u, v) in the depth image.
    depth_mm : ndarray, shape (H, W), uint16
    intrinsics : CameraIntrinsics
    ray_offset_m : float
        Distance added along each pixel's ray beyond the surface, m.

    Returns
    -------
    points_Sc : ndarray, shape (K, 3), m
        NaN rows where the window holds no depth or the pixel is outside the image.
    sure : ndarray, shape (K,), bool
        Whether the depth is trustworthy (half the window valid, no edge in it).
    """
    uv = np.asarray(uv_px, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ShapeError(f"landmark pixels must have shape (K, 2), got {uv.shape}")
    h, w = depth_mm.shape
    r = WINDOW_PX // 2
    points = np.full((len(uv), 3), np.nan)
    sure = np.zeros(len(uv), dtype=bool)
    for k, (u, v) in enumerate(uv):
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        iu, iv = round(float(u)), round(float(v))
        if not (0 <= iu < w and 0 <= iv < h):
            continue
        win = depth_mm[max(iv - r, 0) : iv + r + 1, max(iu - r, 0) : iu + r + 1]
        valid = win[win > 0].astype(np.float64) * 1e-3
        if valid.size == 0:
            continue
        z = float(np.median(valid))
        ray = np.array(
            [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, 1.0]
        )
        surface = z * ray
        points[k] = surface + ray_offset_m * surface / np.linalg.norm(surface)
        q25, q75 = np.percentile(valid, [25, 75])
        sure[k] = 2 * valid.size >= WINDOW_PX**2 and (q75 - q25) <= EDGE_IQR_M
    return points, sure


def complete_hand(joints_Sc: np.ndarray, wrist_Sc: np.ndarray) -> np.ndarray:
    """Fill the palm and the two wrist nodes from the wrist point and the knuckles.

    Parameters
    ----------
    joints_Sc : ndarray, shape (23, 3), m
        ``H_D`` joints with the palm and wrist rows NaN (the MCPs must be set).
    wrist_Sc : ndarray, shape (3,), m
        The landmark wrist point (taken as the wrist centre).

    Returns
    -------
    ndarray, shape (23, 3), m
        A copy with ``palm`` on the wrist-to-middle-MCP line and ``wrist_radial`` /
        ``wrist_ulnar`` on either side of the wrist point, across the hand (index to pinky
        knuckle direction, made orthogonal to the hand's long axis); NaN when an input is.
    """
    out = np.array(joints_Sc, dtype=np.float64, copy=True)
    wrist = np.asarray(wrist_Sc, dtype=np.float64)
    mid = out[JOINT_INDEX["middle_base"]]
    span = out[JOINT_INDEX["index_base"]] - out[JOINT_INDEX["pinky_base"]]
    axis = mid - wrist
    out[JOINT_INDEX["palm"]] = wrist + _PALM_RATIO * axis
    with np.errstate(invalid="ignore", divide="ignore"):
        along = axis / np.linalg.norm(axis)
        across = span - np.dot(span, along) * along
        across = across / np.linalg.norm(across)
    half = 0.5 * _WRIST_WIDTH_RATIO * float(np.linalg.norm(span))
    out[JOINT_INDEX["wrist_radial"]] = wrist + half * across
    out[JOINT_INDEX["wrist_ulnar"]] = wrist - half * across
    return out


def landmarks_pose(
    uv_px: np.ndarray, score: float, depth_mm: np.ndarray, intrinsics: CameraIntrinsics
) -> DepthPose:
    """The ``H_D`` pose and α of 21 MediaPipe landmarks (see the module docstring).

    Parameters
    ----------
    uv_px : ndarray, shape (21, 2)
        Landmark pixels in MediaPipe's order.
    score : float
        MediaPipe's hand score, in [0, 1].
    depth_mm : ndarray, shape (H, W), uint16
    intrinsics : CameraIntrinsics

    Returns
    -------
    DepthPose
        ``heatmaps`` has shape (23, 0, 0) (MediaPipe gives none); ``crop`` is the landmarks'
        bounding square. ``found`` is False when the wrist or a knuckle has no depth.
    """
    from handctl.perception.confidence import ambiguity

    points, sure = lift_landmarks(uv_px, depth_mm, intrinsics)
    joints = complete_hand(MEDIAPIPE.to_hand(points), points[0])
    alpha_lm = np.where(sure, score, EDGE_FACTOR * score) * np.isfinite(points).all(axis=1)
    alpha = np.zeros(len(JOINT_NAMES))
    src = [i for i, j in enumerate(MEDIAPIPE.hand_joints) if j is not None]
    alpha[[JOINT_INDEX[MEDIAPIPE.hand_joints[i]] for i in src]] = alpha_lm[src]
    derived_from = [0, 5, 9, 13, 17]  # wrist and the four knuckles
    for name in ("palm", "wrist_radial", "wrist_ulnar"):
        alpha[JOINT_INDEX[name]] = 0.5 * float(alpha_lm[derived_from].min())
    found = bool(np.isfinite(joints).all())
    if not found:
        joints = np.full((len(JOINT_NAMES), 3), np.nan)
        alpha = np.zeros(len(JOINT_NAMES))
        crop = empty_crop(intrinsics)[0]
    else:
        uv = np.asarray(uv_px, dtype=np.float64)
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        (uc, vc), size = 0.5 * (lo + hi), 1.2 * float((hi - lo).max())
        crop = HandCrop(
            found=True,
            centre_uvz=np.array([uc, vc, float(np.median(joints[:, 2]))]),
            size_px=size,
            box=(
                int(np.floor(uc - size / 2)),
                int(np.floor(vc - size / 2)),
                int(np.ceil(uc + size / 2)),
                int(np.ceil(vc + size / 2)),
            ),
            depth_window_m=DEPTH_WINDOW_M,
            crop_size_m=CROP_SIZE_M,
            intrinsics=intrinsics,
        )
    return DepthPose(
        joints_Sc=joints,
        heatmaps=np.zeros((len(JOINT_NAMES), 0, 0), dtype=np.float32),
        alpha=alpha,
        ambiguity=ambiguity(alpha),
        crop=crop,
        found=found,
    )


class MediaPipeRGBDEstimator:
    """MediaPipe Hands on registered colour, lifted with depth; ``estimate`` as the depth
    estimator's, plus the colour image.

    Parameters
    ----------
    hands : object
        A ``mediapipe.solutions.hands.Hands`` instance.
    """

    def __init__(self, hands: Any) -> None:
        self._hands = hands

    @classmethod
    def load(
        cls, *, tracking: bool = False, min_detection_confidence: float = 0.5
    ) -> MediaPipeRGBDEstimator:
        """MediaPipe's full hand model (``model_complexity=1``), one hand.

        Parameters
        ----------
        tracking : bool
            Video mode: after the first detection the hand is tracked from frame to frame
            (faster; for consecutive frames of one take). False: every frame is detected anew.
        min_detection_confidence : float
            MediaPipe's detection threshold.

        Raises
        ------
        ConfigError
            ``mediapipe`` is not installed.
        """
        try:
            import mediapipe as mp
        except ImportError:
            raise ConfigError(
                "the mediapipe estimator needs the mediapipe package (0.10.14), which brings its "
                "own cv2: install it in a separate environment (docs/real_depth.md)"
            ) from None
        hands = mp.solutions.hands.Hands(
            static_image_mode=not tracking,
            max_num_hands=1,
            model_complexity=1,
            min_detection_confidence=min_detection_confidence,
        )
        return cls(hands)

    def estimate(
        self,
        depth_mm: np.ndarray,
        intrinsics: CameraIntrinsics,
        hint_Sc: np.ndarray | None = None,
        *,
        rgb: np.ndarray,
    ) -> DepthPose:
        """Find the hand in the colour image and lift it with the depth.

        Parameters
        ----------
        depth_mm : ndarray, shape (H, W), uint16
        intrinsics : CameraIntrinsics
        hint_Sc : ndarray, optional
            Ignored (MediaPipe searches the whole image).
        rgb : ndarray, shape (H, W, 3), uint8
            The colour image registered to the depth, in OpenCV's BGR order.

        Raises
        ------
        ShapeError
            A colour image that is not the depth's size or not 8-bit BGR.
        """
        check_frame(depth_mm, intrinsics)
        if rgb.shape != (*depth_mm.shape, 3) or rgb.dtype != np.uint8:
            raise ShapeError(
                f"colour image must be {depth_mm.shape[1]}x{depth_mm.shape[0]} 8-bit BGR "
                f"(registered to the depth), got {rgb.dtype} {rgb.shape}"
            )
        result = self._hands.process(np.ascontiguousarray(rgb[:, :, ::-1]))
        if not result.multi_hand_landmarks:
            return landmarks_pose(
                np.full((MEDIAPIPE.n_points, 2), np.nan), 0.0, depth_mm, intrinsics
            )
        h, w = depth_mm.shape
        lms = result.multi_hand_landmarks[0].landmark
        uv = np.array([[lm.x * w, lm.y * h] for lm in lms])
        score = float(result.multi_handedness[0].classification[0].score)
        return landmarks_pose(uv, score, depth_mm, intrinsics)


def read_rgb(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """A colour image registered to a depth image of ``shape`` (H, W), BGR uint8.

    Raises
    ------
    DatasetError
        Not readable, or not of that size.
    """
    import cv2

    from handctl.errors import DatasetError

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(f"{path}: not a readable colour image")
    if image.shape[:2] != shape:
        raise DatasetError(
            f"{path}: colour image is {image.shape[1]}x{image.shape[0]}, its depth "
            f"{shape[1]}x{shape[0]} (the colour must be registered to the depth)"
        )
    return image
