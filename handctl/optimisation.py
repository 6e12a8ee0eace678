"""What every training run of handctl sets up the same way: initial weights, the Adam optimiser
with a one-cycle schedule, and resuming both from a checkpoint.

The depth-to-pose network (:mod:`handctl.perception.training`) and the glove base model
(:mod:`handctl.glove_model.training`) train through this, so a resumed run of either continues
exactly where it stopped. torch is imported inside the functions.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from handctl.errors import ConfigError

if TYPE_CHECKING:
    import torch

__all__ = ["Optimisation", "load_initial_weights", "start_optimisation"]


def load_initial_weights(model: torch.nn.Module, path: str | Path, device: str) -> None:
    """Load a state dict (``weights_only``) into ``model``.

    Raises
    ------
    ConfigError
        No file, not a state dict, or one that does not fit the model (first line of why).
    """
    from handctl.checkpoint import load_state_dict_into

    load_state_dict_into(model, path, device=device, what="init_weights state dict")


@dataclass
class Optimisation:
    """An optimiser and its schedule, positioned at ``epoch``/``step`` (0 for a fresh run).

    Attributes
    ----------
    optimizer : torch.optim.Adam
    scheduler : torch.optim.lr_scheduler.OneCycleLR
    steps_per_epoch : int
        Batches in one pass over the training data.
    total_steps : int
        Steps the run is planned for.
    epoch, step : int
        Where a resumed run continues (both 0 otherwise).
    """

    optimizer: Any
    scheduler: Any
    steps_per_epoch: int
    total_steps: int
    epoch: int
    step: int


def start_optimisation(
    model: torch.nn.Module,
    *,
    lr: float,
    weight_decay: float,
    n_train: int,
    batch_size: int,
    epochs: int,
    max_steps: int,
    pct_start: float,
    device: str,
    checkpoint: Path | None = None,
    log: Callable[[str], None] | None = None,
) -> Optimisation:
    """Adam with a one-cycle schedule over ``epochs`` (capped at ``max_steps`` when > 0),
    resumed from ``checkpoint`` (``model``, ``optimizer``, ``epoch``, ``step``) when given.

    The schedule is rebuilt at the resumed step, so that a resumed run may extend its epochs.
    """
    import torch

    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    steps_per_epoch = -(-n_train // batch_size)
    total_steps = steps_per_epoch * epochs
    if max_steps > 0:
        total_steps = min(total_steps, max_steps)
    epoch, step = 0, 0
    if checkpoint is not None:
        from handctl.checkpoint import load_torch_file

        state = load_torch_file(checkpoint, device=device, what="training checkpoint")
        try:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            epoch, step = int(state["epoch"]), int(state["step"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ConfigError(
                f"cannot resume from {checkpoint}: not a handctl training checkpoint ({exc})"
            ) from None
        if log is not None:
            log(f"resumed after epoch {epoch} (step {step})")
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt,
        max_lr=lr,
        total_steps=max(total_steps, step + 1, 2),
        pct_start=pct_start,
        last_epoch=step - 1 if step > 0 else -1,
    )
    return Optimisation(opt, sched, steps_per_epoch, total_steps, epoch, step)
