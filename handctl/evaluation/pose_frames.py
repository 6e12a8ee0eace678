"""One depth image or a folder of them, for a person checking their own camera (``handctl pose``).

:func:`pose_frames` reads each image (:func:`read_depth_image`), runs the depth estimator on it
with the given intrinsics (from the depth alone, exactly as at inference), applies the
label-free surface check of :mod:`handctl.evaluation.depth_dataset` to the answer, and writes an
overlay PNG per frame (:func:`draw_overlay`): the depth in grey, the skeleton's bones coloured
by finger, confident joints (α ≥ 0.4) as filled dots, the others as rings, the crop window as
a box. What a person reads off it in a minute: whether the hand was found, whether the fingers
lie on the fingers in the right order, and whether the confident joints are the right ones.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.body.hand import FINGERS, JOINT_NAMES, JOINT_PARENTS, JOINTS
from handctl.errors import ConfigError, DatasetError
from handctl.evaluation.depth_dataset import CONFIDENT_ALPHA, surface_checks, surface_summary
from handctl.geometry.camera import CameraIntrinsics

if TYPE_CHECKING:
    from handctl.perception.estimator import DepthPose, DepthPoseEstimator
    from handctl.perception.mediapipe_rgbd import MediaPipeRGBDEstimator

#: BGR colour of each finger's bones and joints (thumb red, index orange, middle yellow, ring
#: green, pinky blue); the palm and wrist nodes are white.
FINGER_BGR: dict[str | None, tuple[int, int, int]] = {
    "thumb": (60, 60, 230),
    "index": (40, 150, 250),
    "middle": (40, 220, 230),
    "ring": (80, 200, 60),
    "pinky": (230, 130, 40),
    None: (255, 255, 255),
}
_IMAGE_SUFFIXES = (".png", ".tif", ".tiff")


def depth_images(path: Path) -> list[Path]:
    """The depth image ``path``, or the images (PNG, TIFF) of the folder ``path``, sorted.

    Raises
    ------
    DatasetError
        Nothing there, or a folder without images.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES)
        if files:
            return files
        raise DatasetError(f"{path}: no depth images (PNG or TIFF) in the folder")
    raise DatasetError(f"depth image or folder not found: {path}")


def colour_image_for(depth_path: Path, rgb: Path, *, single: bool) -> Path:
    """The colour image registered to ``depth_path``: ``rgb`` itself when it is a file (one
    depth image only), else the file of ``rgb``'s folder named like the depth image with
    ``depth`` read as ``rgb`` or ``color`` (NYU's ``depth_1_0000001.png`` ->
    ``rgb_1_0000001.png``), or with the depth image's own name (never the depth image itself).

    Raises
    ------
    DatasetError
        No such colour image.
    """
    rgb = Path(rgb)
    if rgb.is_file():
        if not single:
            raise DatasetError(f"{rgb}: one colour image for several depth images")
        return rgb
    name = depth_path.name
    for candidate in (name.replace("depth", "rgb", 1), name.replace("depth", "color", 1), name):
        path = rgb / candidate
        if path.is_file() and path.resolve() != depth_path.resolve():
            return path
    raise DatasetError(f"no colour image for {depth_path} in {rgb}")


def read_depth_image(path: Path, depth_scale: float = 1.0) -> np.ndarray:
    """A depth image as uint16 mm.

    Parameters
    ----------
    path : Path
        A single-channel 16-bit image of raw depth units (most cameras' PNGs), or NYU's
        three-channel packing (mm = (G << 8) | B).
    depth_scale : float
        Millimetres per raw unit of a single-channel image (1 for mm; 0.125 for an SR305's
        1/8 mm; 1000 for an image in metres would need a float TIFF).

    Returns
    -------
    ndarray, shape (H, W), uint16, mm

    Raises
    ------
    DatasetError
        Not an image, or not one of those layouts.
    """
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DatasetError(f"{path}: not a readable image")
    if image.ndim == 3 and image.dtype == np.uint8 and image.shape[2] >= 3:
        from handctl.perception.datasets.nyu import unpack_depth

        return unpack_depth(image)
    if image.ndim != 2 or image.dtype not in (np.uint16, np.float32):
        raise DatasetError(
            f"{path}: expected a single-channel 16-bit (or float) depth image, got {image.dtype} "
            f"with shape {image.shape}"
        )
    mm = np.nan_to_num(image.astype(np.float64) * depth_scale, nan=0.0)
    return np.clip(np.rint(mm), 0, 65535).astype(np.uint16)


def parse_intrinsics(text: str, shape: tuple[int, int]) -> CameraIntrinsics:
    """``fx,fy,cx,cy`` (px) for an image of ``shape`` (H, W).

    Raises
    ------
    ConfigError
        Not four numbers, or focal lengths that are not positive.
    """
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"intrinsics must be fx,fy,cx,cy in px, got {text!r}") from None
    try:
        return CameraIntrinsics(shape[1], shape[0], fx, fy, cx, cy)
    except ValueError as exc:
        raise ConfigError(f"intrinsics {text!r}: {exc}") from None


def draw_overlay(depth_mm: np.ndarray, pose: DepthPose, intrinsics: CameraIntrinsics) -> np.ndarray:
    """The depth image with the estimated skeleton drawn on it.

    Parameters
    ----------
    depth_mm : ndarray, shape (H, W), uint16
    pose : DepthPose
    intrinsics : CameraIntrinsics

    Returns
    -------
    ndarray, shape (S H, S W, 3), uint8, BGR
        S = 2 for images narrower than 400 px, else 1. Depth in grey (near bright, within
        ±25 cm of the hand; no data black), bones by finger, confident joints filled.
    """
    import cv2

    scale = 2 if depth_mm.shape[1] < 400 else 1
    z = depth_mm.astype(np.float64)
    seen = z[z > 0]
    if pose.found:
        centre = pose.crop.centre_uvz[2] * 1000.0
    else:
        centre = float(np.median(seen)) if seen.size else 1000.0
    grey = np.clip(1.0 - (z - (centre - 250.0)) / 500.0, 0.0, 1.0) * 230.0 + 25.0
    grey[z == 0] = 0.0
    image = cv2.cvtColor(grey.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    if scale != 1:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    if not pose.found:
        cv2.putText(image, "no hand found", (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (0, 0, 255), 2)
        return image
    u0, v0, u1, v1 = pose.crop.box
    cv2.rectangle(image, (u0 * scale, v0 * scale), (u1 * scale, v1 * scale), (160, 160, 160), 1)
    uv = intrinsics.project(pose.joints_Sc) * scale
    pts = [(round(float(u)), round(float(v))) for u, v in np.nan_to_num(uv, nan=-1e4)]
    for j, parent in enumerate(JOINT_PARENTS):
        if parent >= 0:
            cv2.line(image, pts[j], pts[parent], FINGER_BGR[JOINTS[j].finger], 2, cv2.LINE_AA)
    for j, spec in enumerate(JOINTS):
        confident = pose.alpha[j] >= CONFIDENT_ALPHA
        cv2.circle(image, pts[j], 4, FINGER_BGR[spec.finger], -1 if confident else 1, cv2.LINE_AA)
    state = "ambiguous" if pose.ambiguity.hand_ambiguous else "confident"
    n_conf = int((pose.alpha >= CONFIDENT_ALPHA).sum())
    label = f"hand {state}, {n_conf}/23 joints with alpha >= {CONFIDENT_ALPHA}"
    cv2.putText(image, label, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 255, 255), 1)
    return image


def pose_frames(
    paths: Sequence[Path],
    intrinsics_text: str,
    estimator: DepthPoseEstimator | MediaPipeRGBDEstimator,
    *,
    depth_scale: float = 1.0,
    rgb: Path | None = None,
    out_dir: Path | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> list[dict[str, Any]]:
    """Estimate the hand in each depth image; write an overlay of each when ``out_dir`` is given.

    Parameters
    ----------
    paths : sequence of Path
        Depth images (:func:`read_depth_image`), all of one camera.
    intrinsics_text : str
        ``fx,fy,cx,cy`` in px of that camera's depth stream.
    estimator : DepthPoseEstimator or MediaPipeRGBDEstimator
        The second needs ``rgb``.
    depth_scale : float
        Millimetres per raw unit.
    rgb : Path, optional
        The colour image, or folder of colour images, registered to the depth
        (:func:`colour_image_for`), for an estimator that reads colour.
    out_dir : Path, optional
        Folder of the overlays (``<image stem>.pose.png``; created).
    progress : callable, optional
        ``progress(done, total)``.

    Returns
    -------
    list of dict
        Per frame, JSON-ready: ``file``, ``found``, ``hand_ambiguous``, ``finger_ambiguous``
        (by finger), ``joints`` (by ``H_D`` name: ``xyz_m`` in the camera frame, ``uv_px``,
        ``alpha``, ``on_surface``), the shares ``joints_on_surface``, ``joints_confident``,
        ``confident_joints_off_surface`` and ``overlay`` (path or None).
    """
    import cv2

    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    results = []
    for k, path in enumerate(paths):
        depth = read_depth_image(path, depth_scale)
        intr = parse_intrinsics(intrinsics_text, depth.shape)
        if rgb is None:
            pose = estimator.estimate(depth, intr)
        else:
            from handctl.perception.mediapipe_rgbd import read_rgb

            colour = read_rgb(colour_image_for(path, rgb, single=len(paths) == 1), depth.shape)
            pose = estimator.estimate(depth, intr, rgb=colour)
        on = surface_checks(pose.joints_Sc, depth, intr) if pose.found else np.zeros(23, bool)
        uv = intr.project(pose.joints_Sc)
        overlay = None
        if out_dir is not None:
            overlay = out_dir / f"{path.stem}.pose.png"
            if not cv2.imwrite(str(overlay), draw_overlay(depth, pose, intr)):
                raise DatasetError(f"cannot write {overlay}")
        joints = {
            name: {
                "xyz_m": _floats(pose.joints_Sc[j]),
                "uv_px": _floats(uv[j]),
                "alpha": float(pose.alpha[j]),
                "on_surface": bool(on[j]),
            }
            for j, name in enumerate(JOINT_NAMES)
        }
        results.append(
            {
                "file": str(path),
                "found": bool(pose.found),
                "hand_ambiguous": bool(pose.ambiguity.hand_ambiguous),
                "finger_ambiguous": dict(
                    zip(FINGERS, map(bool, pose.ambiguity.finger_ambiguous), strict=True)
                ),
                **surface_summary(on[None], pose.alpha[None], np.array([pose.found])),
                "joints": joints,
                "overlay": None if overlay is None else str(overlay),
            }
        )
        if progress:
            progress(float(k + 1), float(len(paths)))
    return results


def _floats(a: np.ndarray) -> list[float | None]:
    return [None if not np.isfinite(v) else float(v) for v in a]
