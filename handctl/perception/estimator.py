"""From a depth frame to 23 hand joints in the camera frame, each with its heatmap confidence.

:class:`DepthPoseEstimator` chains the hand crop (:mod:`handctl.perception.crop`), the
denseReg-style network (:mod:`handctl.perception.network`) and the heatmap confidence and
ambiguity rules of Sec. 4.1 (:mod:`handctl.perception.confidence`). It uses the depth image,
the intrinsics and an optional caller-given position hint only, never ground truth.
``torch.set_num_threads`` is left to the caller.

Departure from the paper: when the first estimate's joints centre lies more than
``recentre_m`` (sidecar key; off when absent or 0) from the window's centre, the frame is cropped
again around that estimate and the network runs once more on it (the locator's window can sit on
the forearm or catch only part of the hand, e.g. in third-person views where the arm does not
enter at the image border). The training renders are cut the same way
(:func:`handctl.perception.crop.training_crop`), so the second window is the kind the network
was trained on.

Departure from the paper: each estimate's joints (after the second pass, where there is one)
are kept out of the free space in front of the observed surface
(:func:`handctl.perception.surface.carve_free_space`; ``free_space=False`` leaves the network's
joints as they are): on real frames the network's fingertips fall a few pixels beside their
fingers, over the background. A joint in the free space with no surface near enough to move it
to is contradicted by the observation: its α is set to 0.

Handedness: the network is a right-hand network. A left hand is estimated by mirroring the frame
(``u -> W - 1 - u``, ``cx -> W - 1 - cx``, which is ``x -> -x`` in ``Sc``), estimating the right
hand it shows, and mirroring the result back (``hand="left"``); the joints keep the names of
``H_D`` (thumb, index, ...), now of the left hand.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.checkpoint import load_json_file, load_state_dict_into
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.camera import CameraIntrinsics
from handctl.perception.confidence import Ambiguity, ambiguity, heatmap_alphas
from handctl.perception.crop import HandCrop, check_frame, crop_at, crop_hand
from handctl.perception.network import N_JOINTS, NetworkConfig
from handctl.perception.surface import carve_free_space

if TYPE_CHECKING:
    import torch

#: The weights shipped with handctl.
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "depth_pose.pt"

#: The hands :class:`DepthPoseEstimator` estimates.
HANDS = ("right", "left")


@dataclass(frozen=True)
class DepthPose:
    """The depth camera's estimate of the hand in one frame.

    Attributes
    ----------
    joints_Sc : ndarray, shape (23, 3), m
        Joints in the camera frame (NaN rows only when ``found`` is False).
    heatmaps : ndarray, shape (23, h, w), float32
        The network's 2-D heatmaps (the input of the confidence).
    alpha : ndarray, shape (23,)
        Heatmap confidence per joint, in [0, 1] (all 0 without a hand).
    ambiguity : Ambiguity
        Finger and hand ambiguity from ``alpha``.
    crop : HandCrop
        Where the network looked.
    found : bool
        Whether a hand was found in the frame.
    """

    joints_Sc: np.ndarray
    heatmaps: np.ndarray
    alpha: np.ndarray
    ambiguity: Ambiguity
    crop: HandCrop
    found: bool


class DepthPoseEstimator:
    """Depth-to-pose network plus confidence, ready for inference.

    Parameters
    ----------
    model : torch.nn.Module
        A network from :func:`handctl.perception.network.build_network`.
    config : NetworkConfig
        Its configuration.
    device : str
        Torch device of the model.
    metadata : dict, optional
        The weights' sidecar (provenance, metrics).
    hand : str
        ``right`` or ``left`` (a left hand is estimated on the mirrored frame).
    free_space : bool
        Keep the joints out of the free space in front of the observed surface (module
        docstring).
    """

    def __init__(
        self,
        model: torch.nn.Module,
        config: NetworkConfig,
        *,
        device: str = "cpu",
        metadata: dict[str, Any] | None = None,
        hand: str = "right",
        free_space: bool = True,
    ) -> None:
        if hand not in HANDS:
            raise ConfigError(f"hand must be one of {HANDS}, got {hand!r}")
        self.hand = hand
        self.free_space = free_space
        self.model = model.to(device).eval()
        self.config = config
        self.device = device
        self.metadata = dict(metadata or {})
        #: Exponent applied to the clamped 2-D heatmaps before the confidence (sidecar key
        #: ``heatmap_power``, written by training from ``model.heatmap_power``; 1 when absent:
        #: the heatmaps as the network gives them).
        self.heatmap_power = float(self.metadata.get("heatmap_power", 1.0))
        #: A first estimate whose joints' centre lies farther than this from its window's
        #: centre is cropped again around that centre (sidecar key ``recentre_m``, from
        #: ``model.recentre_m``; 0 when absent: one pass), m.
        self.recentre_m = float(self.metadata.get("recentre_m", 0.0))

    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        *,
        device: str = "cpu",
        hand: str = "right",
        free_space: bool = True,
    ) -> DepthPoseEstimator:
        """Load weights (a state dict) and their JSON sidecar (same name, ``.json``).

        Parameters
        ----------
        path : str or Path, optional
            The ``.pt`` file; None: the weights shipped in the package.
        device : str
            ``cpu`` or ``cuda``.
        hand : str
            ``right`` or ``left``.
        free_space : bool
            See the class.

        Raises
        ------
        ConfigError
            Missing or unreadable weights or sidecar, weights that do not fit the sidecar, or
            an unknown hand.
        """
        from handctl.perception.network import build_network

        weights = Path(path) if path is not None else DEFAULT_WEIGHTS
        sidecar = weights.with_suffix(".json")
        if not weights.is_file():
            raise ConfigError(f"depth-pose weights not found: {weights}")
        if not sidecar.is_file():
            raise ConfigError(f"depth-pose weights {weights} have no sidecar {sidecar}")
        meta = load_json_file(sidecar, what="depth-pose sidecar")
        try:
            config = NetworkConfig(**meta["network"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"{sidecar}: not a depth-pose sidecar ({exc})") from None
        model = build_network(config)
        load_state_dict_into(model, weights, device=device, what="depth-pose weights")
        return cls(model, config, device=device, metadata=meta, hand=hand, free_space=free_space)

    @property
    def map_size(self) -> int:
        """Side of the output heatmaps, px."""
        return self.config.input_size // 2

    def _no_hand(self, crop: HandCrop) -> DepthPose:
        alpha = np.zeros(N_JOINTS)
        s = self.map_size
        return DepthPose(
            joints_Sc=np.full((N_JOINTS, 3), np.nan),
            heatmaps=np.zeros((N_JOINTS, s, s), dtype=np.float32),
            alpha=alpha,
            ambiguity=ambiguity(alpha),
            crop=crop,
            found=False,
        )

    def estimate(
        self,
        depth_mm: np.ndarray,
        intrinsics: CameraIntrinsics,
        hint_Sc: np.ndarray | None = None,
    ) -> DepthPose:
        """Estimate the hand in one frame.

        Parameters
        ----------
        depth_mm : ndarray, shape (H, W), uint16
            Depth in mm (0 = no data), the size the intrinsics give (480x640 for the D435).
        intrinsics : CameraIntrinsics
        hint_Sc : ndarray, shape (3,), m, optional
            Predicted hand position in the camera frame.

        Raises
        ------
        ShapeError
            Wrong dtype, shape, or intrinsics that do not match the image.
        """
        hints = None if hint_Sc is None else [hint_Sc]
        return self.estimate_batch([depth_mm], intrinsics, hints)[0]

    def estimate_batch(
        self,
        frames: list[np.ndarray],
        intrinsics: CameraIntrinsics,
        hints_Sc: list[np.ndarray | None] | None = None,
    ) -> list[DepthPose]:
        """Estimate the hand in several frames of one camera (one network call).

        Parameters
        ----------
        frames : list of ndarray, each shape (H, W), uint16
        intrinsics : CameraIntrinsics
        hints_Sc : list of (ndarray (3,) or None), optional
            One hint per frame.
        """
        if hints_Sc is not None and len(hints_Sc) != len(frames):
            raise ShapeError(f"{len(hints_Sc)} hints for {len(frames)} frames")
        for frame in frames:
            check_frame(frame, intrinsics)
        if self.hand == "right":
            return self._estimate_right(frames, intrinsics, hints_Sc)
        mirrored = _mirror_intrinsics(intrinsics)
        hints = None if hints_Sc is None else [None if h is None else _flip_x(h) for h in hints_Sc]
        poses = self._estimate_right([f[:, ::-1] for f in frames], mirrored, hints)
        return [_mirror_pose(p, intrinsics) for p in poses]

    def _estimate_right(
        self,
        frames: list[np.ndarray],
        intrinsics: CameraIntrinsics,
        hints_Sc: list[np.ndarray | None] | None,
    ) -> list[DepthPose]:
        """:meth:`estimate_batch` of a right hand, on frames already checked."""
        crops: list[tuple[HandCrop, np.ndarray]] = []
        for i, frame in enumerate(frames):
            hint = None if hints_Sc is None else hints_Sc[i]
            crops.append(crop_hand(frame, intrinsics, hint, input_size=self.config.input_size))
        found = [i for i, (c, _) in enumerate(crops) if c.found]
        poses = dict(zip(found, self._run([crops[i] for i in found]), strict=True))
        if self.recentre_m > 0:
            again = [
                i
                for i in found
                if np.linalg.norm(poses[i].joints_Sc.mean(axis=0) - poses[i].crop.centre_Sc)
                > self.recentre_m
                and poses[i].joints_Sc[:, 2].mean() > 0.1  # a window in front of the camera
            ]
            second = [
                crop_at(
                    frames[i],
                    intrinsics,
                    poses[i].joints_Sc.mean(axis=0),
                    input_size=self.config.input_size,
                )
                for i in again
            ]
            poses.update(zip(again, self._run(second), strict=True))
        if self.free_space:
            for i, pose in poses.items():
                carved, _, stranded = carve_free_space(pose.joints_Sc, frames[i], intrinsics)
                alpha = np.where(stranded, 0.0, pose.alpha)
                poses[i] = replace(pose, joints_Sc=carved, alpha=alpha, ambiguity=ambiguity(alpha))
        return [poses[i] if i in poses else self._no_hand(crops[i][0]) for i in range(len(frames))]

    def _run(self, crops: list[tuple[HandCrop, np.ndarray]]) -> list[DepthPose]:
        """The network and the confidence on found crops (one batch)."""
        import torch

        from handctl.perception.network import aggregate

        if not crops:
            return []
        x = torch.from_numpy(np.stack([image for _, image in crops]))[:, None].to(self.device)
        with torch.inference_mode():
            out = self.model(x)
            joints_n = aggregate(out, x, self.config).cpu().numpy()
            # Heatmaps are non-negative by construction (their targets are); the network's
            # small negative ripples would otherwise read as background clutter to f_bbg.
            heat = out["heat2d"].float().clamp_min(0.0)
            if self.heatmap_power != 1.0:
                heat = heat.pow(self.heatmap_power)
            heat = heat.cpu().numpy()
        # The confidences of all the batch's maps in one vectorised pass.
        alphas = heatmap_alphas(heat)
        return [
            DepthPose(
                joints_Sc=crop.to_camera(joints_n[k]),
                heatmaps=heat[k],
                alpha=alphas[k],
                ambiguity=ambiguity(alphas[k]),
                crop=crop,
                found=True,
            )
            for k, (crop, _) in enumerate(crops)
        ]


def _flip_x(p_Sc: np.ndarray) -> np.ndarray:
    """Points mirrored in the camera's y-z plane (``x -> -x``), shape kept, m."""
    out = np.array(p_Sc, dtype=np.float64)
    out[..., 0] *= -1.0
    return out


def _mirror_intrinsics(intr: CameraIntrinsics) -> CameraIntrinsics:
    """The intrinsics of the frame mirrored left to right (``u -> W - 1 - u``)."""
    return replace(intr, cx=intr.width - 1 - intr.cx)


def _mirror_pose(pose: DepthPose, intr: CameraIntrinsics) -> DepthPose:
    """A pose estimated on the mirrored frame, mirrored back into the frame of ``intr``."""
    c = pose.crop
    u0, v0, u1, v1 = c.box
    centre = np.array(c.centre_uvz, dtype=np.float64)
    centre[0] = intr.width - 1 - centre[0]
    crop = replace(
        c,
        centre_uvz=centre,
        box=(intr.width - 1 - u1, v0, intr.width - 1 - u0, v1),
        intrinsics=intr,
    )
    return replace(
        pose,
        joints_Sc=_flip_x(pose.joints_Sc),
        heatmaps=np.ascontiguousarray(pose.heatmaps[..., ::-1]),
        crop=crop,
    )
