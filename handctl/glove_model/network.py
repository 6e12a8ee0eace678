"""The glove's sensor-to-pose networks of paper Fig. 4.

- **Base network** (Fig. 4a): the C channels, normalised and scattered onto the glove's 2-D
  pattern (a 1-channel image of ``grid_shape``), through 2 convolutional and 4 fully connected
  layers to the 21 H_G angles, rad. The input normalisation (per-channel mean and standard
  deviation of the base training readings) and the channel-to-cell map are buffers of the
  module, so they travel with its state dict.
- **Side network** (Fig. 4b, green): 1 convolutional and 2 fully connected layers on the same
  grid, trained from scratch on the new user.
- **Post-processing network** (Fig. 4b, grey): 2 one-dimensional convolutions over the angle
  axis that merge the frozen base output and the side output (2 input channels, 21 positions,
  angles in :data:`handctl.body.ANGLE_NAMES` order, so neighbours are the joints of one finger)
  into the final angles. Its output is added to the base output and its last layer starts at
  zero: a fresh side-tuned model predicts exactly what the base model does, and training only
  has to learn the user's correction (as side-tuning's blend of base and side, Zhang et al.
  2019, starts from the base).

:func:`build_base` and :func:`build_side_tuned` return the torch modules (torch is imported
inside the functions). Fine-tuning (the comparison method) trains every weight of a copy of
the base network.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from handctl.body import N_ANGLES
from handctl.config.fields import doc_field
from handctl.errors import ShapeError

if TYPE_CHECKING:
    import torch

    from handctl.glove_model.layout import GloveLayout

__all__ = [
    "GloveNetConfig",
    "build_base",
    "build_side_tuned",
    "check_input",
    "count_parameters",
]


MAX_WIDTH = 4096
"""Largest channel count or layer width a glove network config may ask for."""


@dataclasses.dataclass
class GloveNetConfig:
    """Sizes of the base, side and post-processing networks."""

    conv1: int = doc_field(16, "base: channels of the first 3x3 convolution")
    conv2: int = doc_field(32, "base: channels of the second 3x3 convolution")
    fc1: int = doc_field(256, "base: width of the first fully connected layer")
    fc2: int = doc_field(256, "base: width of the second fully connected layer")
    fc3: int = doc_field(128, "base: width of the third fully connected layer (4th: 21 angles)")
    side_conv: int = doc_field(8, "side: channels of its 3x3 convolution")
    side_fc: int = doc_field(64, "side: width of its first fully connected layer (2nd: 21)")
    post_channels: int = doc_field(16, "post-processing: channels between its two convolutions")
    post_kernel: int = doc_field(3, "post-processing: kernel size along the angle axis (odd)")

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            # The upper bound keeps a damaged sidecar from asking for gigabytes of weights.
            if not isinstance(v, int) or isinstance(v, bool) or not 0 < v <= MAX_WIDTH:
                raise ValueError(f"network.{f.name} must be an int in [1, {MAX_WIDTH}], got {v!r}")
        if self.post_kernel % 2 != 1:
            raise ValueError(f"network.post_kernel must be odd, got {self.post_kernel}")


def check_input(x: Any, n_channels: int) -> torch.Tensor:
    """Validate a batch of readings for the networks.

    Parameters
    ----------
    x : torch.Tensor, shape (N, C), floating point
        Raw glove readings, device units.
    n_channels : int
        C.

    Raises
    ------
    ShapeError
        Not a floating-point tensor of shape (N, C), or a non-finite reading (a NaN from a
        dropped channel would otherwise spread silently through every output angle).
    TypeError
        Not a torch tensor.
    """
    import torch

    if not isinstance(x, torch.Tensor):
        raise TypeError(f"glove network input must be a float tensor, got {type(x).__name__}")
    if not torch.is_floating_point(x):
        raise ShapeError(f"glove network input must be a float tensor, got dtype {x.dtype}")
    if x.ndim != 2 or x.shape[1] != n_channels:
        raise ShapeError(f"glove network input must be (N, {n_channels}), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).any(dim=1).sum())
        raise ShapeError(f"glove network input has non-finite readings in {bad} of {len(x)} rows")
    return x


def _modules() -> dict[str, type]:
    import torch
    from torch import nn

    class GridInput(nn.Module):
        """Normalise the C readings and scatter them onto the (rows, cols) pattern."""

        def __init__(self, layout: GloveLayout, mean: np.ndarray, std: np.ndarray) -> None:
            super().__init__()
            self.n_channels = layout.n_channels
            self.grid_shape = layout.grid_shape
            self.register_buffer("cells", torch.as_tensor(layout.flat_cells(), dtype=torch.long))
            self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
            self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            check_input(x, self.n_channels)
            z = (x - self.mean) / self.std
            rows, cols = self.grid_shape
            grid = z.new_zeros((x.shape[0], rows * cols))
            grid[:, self.cells] = z
            return grid.view(x.shape[0], 1, rows, cols)

    class BaseNet(nn.Module):
        """Fig. 4a: 2 conv + 4 FC from the mapped readings to the 21 angles."""

        def __init__(
            self, cfg: GloveNetConfig, layout: GloveLayout, mean: np.ndarray, std: np.ndarray
        ) -> None:
            super().__init__()
            self.input = GridInput(layout, mean, std)
            rows, cols = layout.grid_shape
            self.conv = nn.Sequential(
                nn.Conv2d(1, cfg.conv1, 3, padding=1),
                nn.ReLU(),
                nn.Conv2d(cfg.conv1, cfg.conv2, 3, padding=1),
                nn.ReLU(),
            )
            self.fc = nn.Sequential(
                nn.Linear(cfg.conv2 * rows * cols, cfg.fc1),
                nn.ReLU(),
                nn.Linear(cfg.fc1, cfg.fc2),
                nn.ReLU(),
                nn.Linear(cfg.fc2, cfg.fc3),
                nn.ReLU(),
                nn.Linear(cfg.fc3, N_ANGLES),
            )

        def from_grid(self, grid: torch.Tensor) -> torch.Tensor:
            """Angles (N, 21) rad from the mapped input (N, 1, rows, cols)."""
            return self.fc(self.conv(grid).flatten(1))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.from_grid(self.input(x))

    class SideTunedNet(nn.Module):
        """Fig. 4b: frozen base + side network, merged by the post-processing network."""

        def __init__(self, cfg: GloveNetConfig, base: nn.Module) -> None:
            super().__init__()
            self.base = base
            rows, cols = base.input.grid_shape
            self.side = nn.Sequential(
                nn.Conv2d(1, cfg.side_conv, 3, padding=1),
                nn.ReLU(),
                nn.Flatten(1),
                nn.Linear(cfg.side_conv * rows * cols, cfg.side_fc),
                nn.ReLU(),
                nn.Linear(cfg.side_fc, N_ANGLES),
            )
            pad = cfg.post_kernel // 2
            self.post = nn.Sequential(
                nn.Conv1d(2, cfg.post_channels, cfg.post_kernel, padding=pad),
                nn.ReLU(),
                nn.Conv1d(cfg.post_channels, 1, cfg.post_kernel, padding=pad),
            )
            nn.init.zeros_(self.post[2].weight)
            nn.init.zeros_(self.post[2].bias)
            self.freeze_base()

        def freeze_base(self) -> None:
            """Fix the base: no gradients, and eval mode whatever mode the rest is in."""
            for p in self.base.parameters():
                p.requires_grad_(False)
            self.base.eval()

        def train(self, mode: bool = True) -> SideTunedNet:
            super().train(mode)
            self.base.eval()
            return self

        def trainable_parameters(self) -> list[nn.Parameter]:
            """The side and post-processing parameters (the base stays fixed)."""
            return [*self.side.parameters(), *self.post.parameters()]

        def frozen_features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """The fixed part of the computation: mapped input (N, 1, rows, cols) and base
            angles (N, 21). Side-tuning computes them once for all its steps."""
            with torch.no_grad():
                grid = self.base.input(x)
                return grid, self.base.from_grid(grid)

        def merge(self, grid: torch.Tensor, base_out: torch.Tensor) -> torch.Tensor:
            """Final angles (N, 21) from the frozen features."""
            s = self.side(grid)
            return base_out + self.post(torch.stack([base_out, s], dim=1)).squeeze(1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.merge(*self.frozen_features(x))

    return {"BaseNet": BaseNet, "SideTunedNet": SideTunedNet}


def build_base(
    config: GloveNetConfig,
    layout: GloveLayout,
    mean: np.ndarray | None = None,
    std: np.ndarray | None = None,
) -> Any:
    """The base network (a ``torch.nn.Module``).

    Parameters
    ----------
    config : GloveNetConfig
    layout : GloveLayout
        The glove's channels and pattern grid.
    mean, std : (C,) float, optional
        Input normalisation, device units; 0 and 1 when omitted (a state dict loaded later
        brings the trained values).

    Raises
    ------
    ShapeError
        Normalisation of the wrong size, not finite, or a non-positive ``std``.
    """
    c = layout.n_channels
    m = np.zeros(c) if mean is None else np.asarray(mean, dtype=float)
    s = np.ones(c) if std is None else np.asarray(std, dtype=float)
    if m.shape != (c,) or s.shape != (c,):
        raise ShapeError(f"input normalisation must be ({c},) each, got {m.shape} and {s.shape}")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(s)) and np.all(s > 0)):
        raise ShapeError("input normalisation must be finite with a positive std")
    return _modules()["BaseNet"](config, layout, m, s)


def build_side_tuned(config: GloveNetConfig, base: Any) -> Any:
    """The side-tuned network around a (trained) base network, whose weights it freezes."""
    return _modules()["SideTunedNet"](config, base)


def count_parameters(model: Any, trainable_only: bool = False) -> int:
    """Number of (trainable) parameters of a module."""
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only))
