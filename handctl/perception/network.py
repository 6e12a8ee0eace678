"""denseReg-style depth-to-pose network: dense per-joint maps and their aggregation into joints.

For each of the 23 joints the network predicts, at half the input resolution,

- a 2-D heatmap (a Gaussian around the joint's image position; flat where the joint is hidden),
  returned for the heatmap confidence;
- a 3-D heatmap: the closeness ``max(0, 1 - d / r)`` of each pixel's 3-D point to the joint;
- a 3-D unit offset field: the direction from each pixel's 3-D point to the joint.

As in denseReg (Wan et al., CVPR 2018), each pixel near a joint votes for
``p + r (1 - h) o`` (its point ``p``, closeness ``h``, direction ``o``) and the joint is the
closeness-weighted mean of the votes of the ``top_k`` closest pixels. All coordinates are the
crop-normalised ``(U, V, Z)`` of :mod:`handctl.perception.crop`.

torch is imported inside the functions; :func:`build_network` returns the module.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.errors import ShapeError

if TYPE_CHECKING:
    import torch

N_JOINTS = 23


@dataclass(frozen=True)
class NetworkConfig:
    """Size of the network and the geometry of its targets.

    Attributes
    ----------
    input_size : int
        Side of the square input crop, px (outputs are ``input_size // 2``).
    width : int
        Channels of the first stage (the stages use 1x, 2x, 4x, 4x).
    radius : float
        Radius ``r`` of the 3-D heatmap and of the votes, crop-normalised units.
    depth_scale : float
        Crop-normalised Z of an input value of 1 (``depth_window_m / (crop_size_m / 2)``).
    top_k : int
        Pixels voting for each joint.
    """

    input_size: int = 64
    width: int = 16
    radius: float = 0.5
    depth_scale: float = 1.2
    top_k: int = 24


def _modules() -> Any:
    import torch
    from torch import nn

    def block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    class Residual(nn.Module):
        def __init__(self, c: int) -> None:
            super().__init__()
            self.a = block(c, c)
            self.b = nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.relu(x + self.b(self.a(x)))

    class DepthPoseNet(nn.Module):
        """A small U-Net: stride-2 stem, three downsampling stages, skip-connected decoder."""

        def __init__(self, config: NetworkConfig) -> None:
            super().__init__()
            w = config.width
            self.config = config
            self.stem = nn.Sequential(block(1, w, stride=2), block(w, w))  # 1/2
            self.down1 = nn.Sequential(block(w, 2 * w, stride=2), Residual(2 * w))  # 1/4
            self.down2 = nn.Sequential(block(2 * w, 4 * w, stride=2), Residual(4 * w))  # 1/8
            self.down3 = nn.Sequential(block(4 * w, 4 * w, stride=2), Residual(4 * w))  # 1/16
            self.up2 = block(8 * w, 4 * w)
            self.up1 = block(6 * w, 2 * w)
            self.up0 = nn.Sequential(block(3 * w, 2 * w), block(2 * w, 2 * w))
            self.head = nn.Conv2d(2 * w, 5 * N_JOINTS, 1)

        def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
            check_input(x, self.config.input_size)
            up = nn.functional.interpolate
            s0 = self.stem(x)
            s1 = self.down1(s0)
            s2 = self.down2(s1)
            s3 = self.down3(s2)
            y = self.up2(torch.cat([up(s3, scale_factor=2.0), s2], 1))
            y = self.up1(torch.cat([up(y, scale_factor=2.0), s1], 1))
            y = self.up0(torch.cat([up(y, scale_factor=2.0), s0], 1))
            out = self.head(y)
            b, _, h, w = out.shape
            j = N_JOINTS
            return {
                "heat2d": out[:, :j],
                "heat3d": out[:, j : 2 * j],
                "offset": out[:, 2 * j :].reshape(b, j, 3, h, w),
            }

    return DepthPoseNet


def build_network(config: NetworkConfig | None = None) -> torch.nn.Module:
    """A freshly initialised depth-to-pose network.

    Its ``forward(x)`` takes crops ``x`` (B, 1, S, S) float in [-1, 1] and returns a dict:
    ``heat2d`` (B, 23, S/2, S/2), ``heat3d`` (B, 23, S/2, S/2), ``offset`` (B, 23, 3, S/2, S/2).
    """
    return _modules()(config or NetworkConfig())


def check_input(x: Any, input_size: int) -> None:
    """Raise :class:`ShapeError` unless ``x`` is a float tensor (B, 1, S, S)."""
    import torch

    if not isinstance(x, torch.Tensor):
        raise TypeError(f"network input must be a float tensor, got {type(x).__name__}")
    if not torch.is_floating_point(x):
        raise ShapeError(f"network input must be a float tensor, got dtype {x.dtype}")
    if x.ndim != 4 or x.shape[1] != 1 or x.shape[2] != input_size or x.shape[3] != input_size:
        raise ShapeError(
            f"network input must have shape (B, 1, {input_size}, {input_size}), "
            f"got {tuple(x.shape)}"
        )


def pixel_points(crops: torch.Tensor, config: NetworkConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Crop-normalised 3-D points of the output pixels and which of them carry a surface.

    Parameters
    ----------
    crops : Tensor, shape (B, 1, S, S)
        Normalised input crops.
    config : NetworkConfig

    Returns
    -------
    points : Tensor, shape (B, 3, S/2, S/2)
        ``(U, V, Z)`` of each output pixel (sampled at the input pixel ``2i``).
    valid : Tensor, shape (B, 1, S/2, S/2), bool
        Pixels with depth inside the window (no background, no clipped occluder).
    """
    import torch

    s = config.input_size
    d = crops[:, :, ::2, ::2]
    b, _, h, w = d.shape
    coords = (torch.arange(0, s, 2, dtype=crops.dtype, device=crops.device) + 0.5) * (2.0 / s) - 1
    vv, uu = torch.meshgrid(coords, coords, indexing="ij")
    points = torch.cat(
        [uu.expand(b, 1, h, w), vv.expand(b, 1, h, w), d * config.depth_scale], dim=1
    )
    valid = d.abs() < 0.999
    return points, valid


def aggregate(
    outputs: dict[str, torch.Tensor], crops: torch.Tensor, config: NetworkConfig
) -> torch.Tensor:
    """Joints from the dense maps by closeness-weighted voting of the top pixels (denseReg).

    Parameters
    ----------
    outputs : dict
        The network's outputs for ``crops``.
    crops : Tensor, shape (B, 1, S, S)
    config : NetworkConfig

    Returns
    -------
    Tensor, shape (B, 23, 3)
        Joints in crop-normalised ``(U, V, Z)``.
    """
    import torch

    points, valid = pixel_points(crops, config)
    b = crops.shape[0]
    heat = outputs["heat3d"].clamp(0.0, 1.0)
    heat = torch.where(valid, heat, torch.zeros_like(heat)).reshape(b, N_JOINTS, -1)
    offset = outputs["offset"].reshape(b, N_JOINTS, 3, -1)
    n_px = heat.shape[-1]
    k = min(config.top_k, n_px)
    top, idx = heat.topk(k, dim=-1)
    # Only the top-k pixels vote: gather them before normalising the offsets (the same votes
    # as over all pixels, at a fraction of the cost).
    gather = idx.unsqueeze(2).expand(b, N_JOINTS, 3, k)
    off = offset.gather(3, gather)
    off = off / off.norm(dim=2, keepdim=True).clamp_min(1e-6)
    pts = points.reshape(b, 1, 3, n_px).expand(b, N_JOINTS, 3, n_px).gather(3, gather)
    chosen = pts + config.radius * (1.0 - top).unsqueeze(2) * off  # (B, J, 3, k)
    weights = top + 1e-6
    return (chosen * weights.unsqueeze(2)).sum(-1) / weights.sum(-1, keepdim=True)


def count_parameters(model: torch.nn.Module) -> int:
    """Number of trainable parameters."""
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad))


def targets(
    crops: torch.Tensor,
    joints_n: torch.Tensor,
    heat_weight: torch.Tensor,
    config: NetworkConfig,
    *,
    sigma_px: float = 1.5,
) -> dict[str, torch.Tensor]:
    """Training targets of the dense maps for a batch.

    Parameters
    ----------
    crops : Tensor, shape (B, 1, S, S)
    joints_n : Tensor, shape (B, 23, 3)
        True joints, crop-normalised.
    heat_weight : Tensor, shape (B, 23)
        Peak of each joint's 2-D heatmap target: 1 for seen joints, lower for joints hidden
        by the hand itself, 0 for joints behind an occluder or outside the image, so that the
        network learns flat (untrustworthy) heatmaps for joints it cannot see.
    config : NetworkConfig
    sigma_px : float
        Standard deviation of the 2-D Gaussian, output pixels.

    Returns
    -------
    dict with ``heat2d`` (B, 23, h, w), ``heat3d`` (B, 23, h, w), ``offset`` (B, 23, 3, h, w)
    and ``valid`` (B, 1, h, w) bool.
    """
    import torch

    points, valid = pixel_points(crops, config)
    h = points.shape[-1]
    # 2-D: Gaussian in output pixels around the projected joint.
    uu = points[:, 0:1]  # (B, 1, h, w)
    vv = points[:, 1:2]
    ju = joints_n[:, :, 0, None, None]
    jv = joints_n[:, :, 1, None, None]
    px = h / 2.0  # output pixels per crop-normalised unit
    d2 = ((uu - ju) ** 2 + (vv - jv) ** 2) * px**2
    heat2d = heat_weight[:, :, None, None] * torch.exp(-0.5 * d2 / sigma_px**2)
    # 3-D: closeness and unit direction from every surface pixel to the joint.
    diff = joints_n[:, :, :, None, None] - points[:, None]  # (B, J, 3, h, w)
    dist = diff.norm(dim=2)
    heat3d = (1.0 - dist / config.radius).clamp_min(0.0) * valid
    offset = diff / dist.unsqueeze(2).clamp_min(1e-6)
    return {"heat2d": heat2d, "heat3d": heat3d, "offset": offset, "valid": valid}


def to_numpy_maps(outputs: dict[str, torch.Tensor]) -> np.ndarray:
    """The 2-D heatmaps as numpy, shape (B, 23, h, w) float32."""
    return outputs["heat2d"].detach().float().cpu().numpy()
