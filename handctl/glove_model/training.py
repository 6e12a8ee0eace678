"""Training of the glove models: the base network on many users, and its personalisation.

**Base training** (``handctl train glove-base DATA --out DIR``, :func:`train_base`) fits the base
network of Fig. 4a to a reference dataset of many users (:mod:`handctl.glove_model.reference`).
Whole subjects are held out for validation. The output folder holds

- ``config.toml``: the resolved :class:`BaseTrainConfig` (git revision in its header);
- ``checkpoint.pt``: model and optimiser state after the last finished epoch (``--resume``);
- ``metrics.jsonl``: a line every ``eval_every`` steps and at each epoch's end: step, epoch,
  training loss, validation loss and validation mean absolute error in rad;
- ``model.pt`` + ``model.json``: the state dict and its sidecar (:mod:`handctl.glove_model.model`).

**Personalisation** (``handctl train glove --subject NAME --method side|fine SESSION...``,
:func:`personalise`) adapts the base model to one user from depth-labelled glove data
(:func:`handctl.glove_model.collect.sessions_data` with ``labels="depth"``): about 500
samples train (whole blocks of ``split_block_s`` seconds, so that validation frames are not
the training frames' neighbours), the rest validate, as in the paper. ``side`` trains the
side and post-processing networks with the base frozen; ``fine`` trains every base weight (the
comparison method). The validation loss is logged at every step (Fig. 13) and the model of the
best validation loss is kept. Outputs: ``PATH.pt`` + ``PATH.json`` (sidecar) +
``PATH.metrics.jsonl`` + ``PATH.config.toml``, by default under the subject's profile
(:func:`handctl.glove_model.model.personal_model_path`).

Loss: the label-weight-masked smooth-L1 (or L1) of the angles, rad.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from handctl import __version__
from handctl.config.fields import doc_field
from handctl.errors import ConfigError, HandctlError
from handctl.glove_model.dataset import GloveData
from handctl.glove_model.network import GloveNetConfig
from handctl.optimisation import load_initial_weights, start_optimisation

__all__ = [
    "BASE_PRESETS",
    "PERSONAL_PRESETS",
    "BaseTrainConfig",
    "PersonalConfig",
    "PersonalResult",
    "TrainResult",
    "masked_loss",
    "personalise",
    "resolve_base_config",
    "resolve_personal_config",
    "split_blocks",
    "split_subjects",
    "tiny_base_config",
    "tiny_personal_config",
    "train_base",
]

_LOSSES = ("smooth_l1", "l1")


def _check_common(cfg: Any) -> None:
    if cfg.loss not in _LOSSES:
        raise ConfigError(f"loss must be one of {', '.join(_LOSSES)}, got {cfg.loss!r}")
    if cfg.batch_size <= 0 or cfg.lr < 0 or cfg.smooth_l1_beta <= 0:
        raise ConfigError("batch_size and smooth_l1_beta must be positive, lr >= 0")


@dataclasses.dataclass
class BaseTrainConfig:
    """Training of the base glove network (``handctl train glove-base``)."""

    epochs: int = doc_field(12, "passes over the training samples")
    batch_size: int = doc_field(256, "samples per step")
    lr: float = doc_field(2e-3, "peak learning rate (Adam, one-cycle schedule)")
    weight_decay: float = doc_field(1e-5, "Adam weight decay")
    max_steps: int = doc_field(0, "stop after this many steps in all (0: no limit)")
    val_fraction: float = doc_field(0.1, "share of the subjects held out for validation")
    eval_every: int = doc_field(250, "validate every this many steps (and after each epoch)")
    loss: str = doc_field("smooth_l1", "smooth_l1 or l1 on the angles, masked by label weights")
    smooth_l1_beta: float = doc_field(0.05, "smooth-L1 transition from squared to linear, rad")
    threads: int = doc_field(0, "torch CPU threads (0: torch's default)")
    seed: int = doc_field(0, "seed of the initialisation, the split and the batch order")
    init_weights: str = doc_field("", "state dict (model.pt) to start from ('': random)")
    network: GloveNetConfig = doc_field(GloveNetConfig(), "network sizes")

    def __post_init__(self) -> None:
        _check_common(self)
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.epochs <= 0 or self.eval_every <= 0:
            raise ConfigError("epochs and eval_every must be positive")


def tiny_base_config() -> BaseTrainConfig:
    """The ``tiny`` preset: a small network and two steps (tests)."""
    return BaseTrainConfig(
        epochs=1,
        batch_size=16,
        max_steps=2,
        eval_every=1,
        network=GloveNetConfig(
            conv1=4, conv2=4, fc1=16, fc2=16, fc3=16, side_conv=2, side_fc=8, post_channels=4
        ),
    )


@dataclasses.dataclass
class PersonalConfig:
    """Personalisation of the glove model (``handctl train glove``)."""

    train_samples: int = doc_field(500, "labelled samples to train on; the rest validate")
    split_block_s: float = doc_field(2.0, "the split takes whole blocks of this length, s")
    steps: int = doc_field(300, "training steps")
    batch_size: int = doc_field(64, "samples per step")
    side_lr: float = doc_field(2e-3, "learning rate of side-tuning (Adam)")
    fine_lr: float = doc_field(3e-4, "learning rate of fine-tuning (Adam)")
    lr: float = doc_field(0.0, "learning rate for either method (0: side_lr or fine_lr)")
    weight_decay: float = doc_field(1e-4, "Adam weight decay")
    eval_every: int = doc_field(1, "validate every this many steps")
    loss: str = doc_field("smooth_l1", "smooth_l1 or l1 on the angles, masked by label weights")
    smooth_l1_beta: float = doc_field(0.05, "smooth-L1 transition from squared to linear, rad")
    threads: int = doc_field(0, "torch CPU threads (0: torch's default)")
    seed: int = doc_field(0, "seed of the split, the side network's initialisation and batches")
    side_conv: int = doc_field(0, "side network conv channels (0: the base sidecar's)")
    side_fc: int = doc_field(0, "side network hidden width (0: the base sidecar's)")
    post_channels: int = doc_field(0, "post-processing channels (0: the base sidecar's)")

    def __post_init__(self) -> None:
        _check_common(self)
        if self.train_samples <= 0 or self.steps <= 0 or self.eval_every <= 0:
            raise ConfigError("train_samples, steps and eval_every must be positive")
        if self.split_block_s <= 0:
            raise ConfigError(f"split_block_s must be positive, got {self.split_block_s}")

    def learning_rate(self, method: str) -> float:
        """The learning rate of ``method``."""
        if self.lr > 0:
            return self.lr
        return self.side_lr if method == "side" else self.fine_lr


def tiny_personal_config() -> PersonalConfig:
    """The ``tiny`` preset: two steps (tests)."""
    return PersonalConfig(train_samples=40, steps=2, batch_size=16, split_block_s=0.5)


BASE_PRESETS: dict[str, Callable[[], BaseTrainConfig]] = {
    "default": BaseTrainConfig,
    "tiny": tiny_base_config,
}
PERSONAL_PRESETS: dict[str, Callable[[], PersonalConfig]] = {
    "default": PersonalConfig,
    "tiny": tiny_personal_config,
}


def _merge(base: dict[str, Any], update: dict[str, Any]) -> None:
    for k, v in update.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v


def _resolve(
    cls: type, presets: dict[str, Callable[[], Any]], preset: str, path: Any, overrides: Any
) -> Any:
    from handctl.config.loader import apply_overrides, from_mapping, load_toml

    if preset not in presets:
        raise ConfigError(f"unknown training preset {preset!r} (choose {', '.join(presets)})")
    data: dict[str, Any] = dataclasses.asdict(presets[preset]())
    if path is not None:
        _merge(data, load_toml(path))
    data = apply_overrides(data, list(overrides or []))
    return from_mapping(cls, data)


def resolve_base_config(
    preset: str = "default", path: str | Path | None = None, overrides: list[str] | None = None
) -> BaseTrainConfig:
    """The base training config: a preset, updated by a TOML file and ``k=v`` overrides.

    Raises
    ------
    ConfigError
        Unknown preset, file problems, unknown keys (named with their full path) or bad values.
    """
    return _resolve(BaseTrainConfig, BASE_PRESETS, preset, path, overrides)


def resolve_personal_config(
    preset: str = "default", path: str | Path | None = None, overrides: list[str] | None = None
) -> PersonalConfig:
    """The personalisation config: a preset, a TOML file and ``k=v`` overrides (see above)."""
    return _resolve(PersonalConfig, PERSONAL_PRESETS, preset, path, overrides)


# --------------------------------------------------------------------------------------------
# Splits and loss
# --------------------------------------------------------------------------------------------


def split_subjects(data: GloveData, val_fraction: float, seed: int) -> tuple[np.ndarray, ...]:
    """Training and validation rows, holding out whole subjects.

    A dataset of a single subject falls back to holding out its last ``val_fraction`` of rows.

    Returns
    -------
    (train_rows, val_rows) : int arrays
    """
    subjects = np.array([str(s.get("subject", i)) for i, s in enumerate(data.sessions)])
    row_subject = subjects[data.session_index] if len(data) else subjects[:0]
    names = np.unique(row_subject)
    if names.size < 2:
        n_val = max(1, round(val_fraction * len(data)))
        rows = np.arange(len(data))
        return rows[: len(data) - n_val], rows[len(data) - n_val :]
    rng = np.random.default_rng(seed)
    n_val = min(max(1, round(val_fraction * names.size)), names.size - 1)
    held = set(rng.permutation(names)[:n_val].tolist())
    is_val = np.isin(row_subject, list(held))
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def split_blocks(
    data: GloveData, train_samples: int, block_s: float, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """About ``train_samples`` training rows in whole time blocks; every other row validates.

    Rows are grouped into blocks of ``block_s`` seconds of log time per session; blocks are
    drawn in a seeded random order until ``train_samples`` rows are reached, so training
    and validation frames come from different moments of the take.

    Returns
    -------
    (train_rows, val_rows) : int arrays, sorted

    Raises
    ------
    HandctlError
        Too few labelled rows for a split (fewer than ``train_samples`` + 20).
    """
    n = len(data)
    if n < train_samples + 20:
        raise HandctlError(
            f"only {n} depth-labelled glove samples; personalisation needs at least "
            f"{train_samples + 20} ({train_samples} to train, the rest to validate): record a "
            "longer take with the hand in view"
        )
    t0 = np.zeros(len(data.sessions), dtype=np.int64)
    for k in np.unique(data.session_index):
        t0[k] = data.log_time_ns[data.session_index == k].min()
    block = ((data.log_time_ns - t0[data.session_index]) // int(block_s * 1e9)).astype(np.int64)
    key = data.session_index.astype(np.int64) * (1 << 40) + block
    ids, inverse = np.unique(key, return_inverse=True)
    order = np.random.default_rng(seed).permutation(ids.size)
    counts = np.bincount(inverse, minlength=ids.size)
    taken = np.zeros(ids.size, dtype=bool)
    total = 0
    for b in order:
        if total >= train_samples:
            break
        taken[b] = True
        total += int(counts[b])
    is_train = taken[inverse]
    return np.flatnonzero(is_train), np.flatnonzero(~is_train)


def masked_loss(pred: Any, target: Any, weight: Any, kind: str, beta: float) -> Any:
    """Weighted mean of the per-angle loss over labelled angles (a torch scalar).

    Parameters
    ----------
    pred, target : torch.Tensor, shape (B, 21), rad
    weight : torch.Tensor, shape (B, 21)
        Label weights; 0 leaves an angle out.
    kind : str
        ``smooth_l1`` or ``l1``.
    beta : float
        Smooth-L1 transition, rad.
    """
    from torch.nn import functional

    if kind == "l1":
        per = (pred - target).abs()
    else:
        per = functional.smooth_l1_loss(pred, target, reduction="none", beta=beta)
    return (per * weight).sum() / weight.sum().clamp_min(1e-6)


def _evaluate(
    model: Any, x: Any, y: Any, w: Any, cfg: Any, run: Callable[[Any], Any] | None = None
) -> dict[str, float]:
    import torch

    run = run or model
    model.eval()
    with torch.inference_mode():
        preds = [run(x[s : s + 8192]) for s in range(0, len(x), 8192)]
        pred = torch.cat(preds) if preds else y[:0]
        loss = float(masked_loss(pred, y, w, cfg.loss, cfg.smooth_l1_beta))
        mae = float(((pred - y).abs() * w).sum() / w.sum().clamp_min(1e-6))
    model.train()
    return {"val_loss": loss, "val_mae_rad": mae}


def _tensors(data: GloveData, rows: np.ndarray, device: str) -> tuple[Any, Any, Any]:
    import torch

    return (
        torch.from_numpy(data.readings[rows]).to(device),
        torch.from_numpy(data.angles[rows]).to(device),
        torch.from_numpy(data.weights[rows]).to(device),
    )


def _check_device(device: str) -> None:
    import torch

    if device not in ("cpu", "cuda"):
        raise ConfigError(f"device must be cpu or cuda, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device cuda asked for, but torch sees no CUDA device")


def _data_provenance(data: GloveData, path: str | None) -> dict[str, Any]:
    return {
        "file": path or "",
        "label_source": data.label_source,
        "samples": len(data),
        "subjects": data.subjects,
        "sessions": [s.get("name", "") for s in data.sessions],
        "created": data.created,
        "provenance": data.provenance,
    }


def _write_config(path: Path, config: Any, header: str) -> None:
    from handctl.config.dump import dump_toml

    path.write_text(dump_toml(config, header=header))


# --------------------------------------------------------------------------------------------
# Base training
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What a base training run produced."""

    out_dir: Path
    model_path: Path
    epochs_done: int
    steps_done: int
    metrics: dict[str, float]


def train_base(
    config: BaseTrainConfig,
    data: GloveData,
    out_dir: Path,
    *,
    data_path: str | None = None,
    device: str = "cpu",
    resume: bool = False,
    progress: Callable[[float, float], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> TrainResult:
    """Train the base network on reference data and write the run folder.

    Parameters
    ----------
    config : BaseTrainConfig
    data : GloveData
        Reference-labelled readings of many users.
    out_dir : Path
        Output folder (created).
    data_path : str, optional
        Where ``data`` was read from (recorded in the sidecar).
    device : str
        ``cpu`` or ``cuda``.
    resume : bool
        Continue from ``out_dir/checkpoint.pt``.
    progress : callable, optional
        ``progress(done_steps, total_steps)``.
    log : callable, optional
        Receives one line per epoch.

    Raises
    ------
    ConfigError
        Bad device, unwritable folder, resume without a checkpoint, bad init weights.
    HandctlError
        Data that is not reference-labelled or too small to split.
    """
    import torch

    from handctl.glove_model.model import save_glove_model
    from handctl.glove_model.network import build_base, count_parameters
    from handctl.provenance import git_revision

    _check_device(device)
    if data.label_source != "reference":
        raise HandctlError(
            f"base training needs reference labels (a capture of many users), got "
            f"{data.label_source} labels; personalise with 'handctl train glove' instead"
        )
    if len(data) < 4:
        raise HandctlError(f"base training needs more than {len(data)} samples")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"cannot create output folder {out_dir}: {exc.strerror}") from None
    ckpt_path = out_dir / "checkpoint.pt"
    if resume and not ckpt_path.is_file():
        raise ConfigError(f"--resume: no checkpoint in {out_dir}")
    if config.threads > 0:
        torch.set_num_threads(config.threads)
    revision = git_revision() or "unknown"
    _write_config(
        out_dir / "config.toml", config, f"handctl {__version__} train glove-base, git {revision}"
    )
    say = log or (lambda _m: None)

    train_rows, val_rows = split_subjects(data, config.val_fraction, config.seed)
    say(f"{train_rows.size} training and {val_rows.size} validation samples")
    x_tr, y_tr, w_tr = _tensors(data, train_rows, device)
    x_va, y_va, w_va = _tensors(data, val_rows, device)
    mean = data.readings[train_rows].astype(np.float64).mean(axis=0)
    std = np.maximum(data.readings[train_rows].astype(np.float64).std(axis=0), 1e-3)

    torch.manual_seed(config.seed)
    model = build_base(config.network, data.layout, mean, std).to(device)
    if config.init_weights and not resume:
        load_initial_weights(model, config.init_weights, device)
        say(f"initialised from {config.init_weights}")
    run = start_optimisation(
        model,
        lr=config.lr,
        weight_decay=config.weight_decay,
        n_train=int(train_rows.size),
        batch_size=config.batch_size,
        epochs=config.epochs,
        max_steps=config.max_steps,
        pct_start=0.1,
        device=device,
        checkpoint=ckpt_path if resume else None,
        log=say,
    )
    opt, sched, total_steps, epoch0, step = (
        run.optimizer,
        run.scheduler,
        run.total_steps,
        run.epoch,
        run.step,
    )
    metrics_path = out_dir / "metrics.jsonl"
    metrics: dict[str, float] = {}
    started = time.monotonic()
    model.train()

    def record(epoch: int, train_loss: float) -> dict[str, float]:
        m = {"step": step, "epoch": epoch, "loss": train_loss}
        m.update(_evaluate(model, x_va, y_va, w_va, config))
        m["elapsed_s"] = time.monotonic() - started
        with metrics_path.open("a") as fh:
            fh.write(json.dumps(m) + "\n")
        return m

    epoch = epoch0
    for epoch in range(epoch0, config.epochs):
        if step >= total_steps:
            break
        order = torch.randperm(
            train_rows.size, generator=torch.Generator().manual_seed(config.seed * 1000 + epoch)
        ).to(device)
        running, n_run = 0.0, 0
        for b in range(run.steps_per_epoch):
            if step >= total_steps:
                break
            idx = order[b * config.batch_size : (b + 1) * config.batch_size]
            loss = masked_loss(
                model(x_tr[idx]), y_tr[idx], w_tr[idx], config.loss, config.smooth_l1_beta
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            running += float(loss.detach())
            n_run += 1
            if progress:
                progress(float(step), float(total_steps))
            last_of_epoch = b == run.steps_per_epoch - 1 or step >= total_steps
            if step % config.eval_every == 0 and not last_of_epoch:
                record(epoch + 1, running / n_run)
        metrics = record(epoch + 1, running / max(n_run, 1))
        torch.save(
            {
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "epoch": epoch + 1,
                "step": step,
            },
            ckpt_path,
        )
        say(
            f"epoch {epoch + 1}/{config.epochs}: loss {metrics['loss']:.4f}, "
            f"validation MAE {metrics['val_mae_rad']:.4f} rad"
        )
    if not metrics:
        metrics = record(epoch0, float("nan"))

    val_subjects = sorted(
        {str(data.sessions[k].get("subject", "")) for k in np.unique(data.session_index[val_rows])}
    )
    model_path = save_glove_model(
        model,
        out_dir / "model.pt",
        kind="base",
        network=config.network,
        layout=data.layout,
        info={
            "parameters": count_parameters(model),
            "train_config": dataclasses.asdict(config),
            "data": _data_provenance(data, data_path),
            "training": {
                "samples": int(train_rows.size),
                "val_samples": int(val_rows.size),
                "val_subjects": val_subjects,
                "steps": step,
                "device": device,
                "elapsed_s": time.monotonic() - started,
            },
            "metrics": metrics,
        },
    )
    return TrainResult(out_dir, model_path, int(metrics.get("epoch", epoch0)), step, metrics)


# --------------------------------------------------------------------------------------------
# Personalisation
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Frozen:
    """The frozen base's features of a set of samples, indexable like a tensor."""

    grid: Any
    base_out: Any

    def __len__(self) -> int:
        return int(self.base_out.shape[0])

    def __getitem__(self, idx: Any) -> _Frozen:
        return _Frozen(self.grid[idx], self.base_out[idx])


@dataclasses.dataclass(frozen=True)
class PersonalResult:
    """What a personalisation produced.

    Attributes
    ----------
    model_path : Path
        The ``.pt`` file (sidecar, metrics log and config beside it).
    method : str
    best_step : int
        Step of the best validation loss (0: the starting model was best).
    best_val_loss, start_val_loss : float
    train_samples, val_samples : int
    elapsed_s : float
        Training time, s (not counting the depth labelling).
    """

    model_path: Path
    method: str
    best_step: int
    best_val_loss: float
    start_val_loss: float
    train_samples: int
    val_samples: int
    elapsed_s: float


def personalise(
    data: GloveData,
    method: str,
    out_path: Path,
    *,
    config: PersonalConfig | None = None,
    base_path: str | Path | None = None,
    subject: str = "",
    device: str = "cpu",
    progress: Callable[[float, float], None] | None = None,
    log: Callable[[str], None] | None = None,
) -> PersonalResult:
    """Fine-tune or side-tune the base model on one user's depth-labelled glove data.

    Parameters
    ----------
    data : GloveData
        The user's glove readings with depth labels (``label_source="depth"``).
    method : str
        ``side`` (frozen base + side and post-processing networks) or ``fine`` (all base
        weights trained).
    out_path : Path
        The model's ``.pt`` file.
    config : PersonalConfig, optional
    base_path : path, optional
        The base model (the shipped one when None).
    subject : str
        The user's name (recorded in the sidecar).
    device : str
    progress : callable, optional
        ``progress(done_steps, total_steps)``.
    log : callable, optional

    Raises
    ------
    ConfigError
        Unknown method or device, a base model that is not a base model.
    HandctlError
        Data with reference labels (personalisation must use the user's own sensor-derived
        labels), a different glove layout, or too few samples.
    """
    import torch

    from handctl.glove_model.model import load_glove_model, save_glove_model
    from handctl.glove_model.network import build_side_tuned, count_parameters

    cfg = config or PersonalConfig()
    if method not in ("side", "fine"):
        raise ConfigError(f"method must be side or fine, got {method!r}")
    _check_device(device)
    if data.label_source != "depth":
        raise HandctlError(
            f"personalisation trains on the user's depth labels, got {data.label_source} labels"
        )
    base_model = load_glove_model(base_path, device=device)
    if base_model.kind != "base":
        raise ConfigError(f"{base_model.path} is a {base_model.kind} model, not a base model")
    if base_model.layout != data.layout:
        raise HandctlError("the user's glove layout differs from the base model's")
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    say = log or (lambda _m: None)
    train_rows, val_rows = split_blocks(data, cfg.train_samples, cfg.split_block_s, cfg.seed)
    say(f"{method}: {train_rows.size} training and {val_rows.size} validation samples")
    x_tr, y_tr, w_tr = _tensors(data, train_rows, device)
    x_va, y_va, w_va = _tensors(data, val_rows, device)

    from handctl.config.loader import from_mapping

    net = from_mapping(GloveNetConfig, base_model.metadata["network"], prefix="network")
    net = dataclasses.replace(
        net,
        side_conv=cfg.side_conv or net.side_conv,
        side_fc=cfg.side_fc or net.side_fc,
        post_channels=cfg.post_channels or net.post_channels,
    )
    torch.manual_seed(cfg.seed)
    base = base_model.module
    if method == "side":
        model = build_side_tuned(net, base).to(device)
        params = model.trainable_parameters()
        # The base is frozen: its outputs (and the mapped input) are computed once, so a
        # side-tuning step costs only the side and post-processing networks.
        x_tr = _Frozen(*model.frozen_features(x_tr))
        x_va = _Frozen(*model.frozen_features(x_va))

        def run(x: Any) -> Any:
            return model.merge(x.grid, x.base_out)

    else:
        model = copy.deepcopy(base).to(device)
        for p in model.parameters():
            p.requires_grad_(True)
        params = list(model.parameters())
        run = model
    opt = torch.optim.Adam(params, lr=cfg.learning_rate(method), weight_decay=cfg.weight_decay)

    metrics_path = out_path.with_suffix(".metrics.jsonl")
    try:
        out_path.parent.mkdir(parents=True, exist_ok=True)
        metrics_path.write_text("")
    except OSError as exc:
        raise ConfigError(f"cannot write under {out_path.parent}: {exc.strerror}") from None
    started = time.monotonic()
    lines: list[str] = []

    def record(step: int, train_loss: float) -> float:
        m = {"step": step, "method": method, "loss": train_loss}
        m.update(_evaluate(model, x_va, y_va, w_va, cfg, run))
        m["elapsed_s"] = time.monotonic() - started
        lines.append(json.dumps(m))
        return m["val_loss"]

    gen = torch.Generator().manual_seed(cfg.seed)
    best_val = start_val = record(0, float("nan"))
    best_step, best_state = 0, copy.deepcopy(model.state_dict())
    model.train()
    n = len(x_tr)
    for step in range(1, cfg.steps + 1):
        idx = torch.randint(0, n, (min(cfg.batch_size, n),), generator=gen).to(device)
        loss = masked_loss(run(x_tr[idx]), y_tr[idx], w_tr[idx], cfg.loss, cfg.smooth_l1_beta)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % cfg.eval_every == 0 or step == cfg.steps:
            val = record(step, float(loss.detach()))
            if val < best_val:
                best_val, best_step = val, step
                best_state = copy.deepcopy(model.state_dict())
        if progress:
            progress(float(step), float(cfg.steps))
    elapsed = time.monotonic() - started
    metrics_path.write_text("\n".join(lines) + "\n")
    model.load_state_dict(best_state)

    _write_config(
        out_path.with_suffix(".config.toml"),
        cfg,
        f"handctl {__version__} train glove --method {method} --subject {subject}",
    )
    save_glove_model(
        model,
        out_path,
        kind=method,
        network=net,
        layout=data.layout,
        info={
            "subject": subject,
            "method": method,
            "parameters": count_parameters(model),
            "trainable_parameters": sum(p.numel() for p in params),
            "base_model": {
                "path": str(base_model.path),
                "created": base_model.metadata.get("created", ""),
                "git_revision": base_model.metadata.get("git_revision", ""),
            },
            "personal_config": dataclasses.asdict(cfg),
            "data": _data_provenance(data, None),
            "training": {
                "samples": int(train_rows.size),
                "val_samples": int(val_rows.size),
                "steps": cfg.steps,
                "device": device,
                "elapsed_s": elapsed,
            },
            "metrics": {
                "best_step": best_step,
                "best_val_loss": best_val,
                "start_val_loss": start_val,
                "metrics_log": metrics_path.name,
            },
        },
    )
    say(
        f"{method}: validation loss {start_val:.4f} -> {best_val:.4f} (best at step {best_step}) "
        f"in {elapsed:.1f} s"
    )
    return PersonalResult(
        out_path,
        method,
        best_step,
        best_val,
        start_val,
        int(train_rows.size),
        int(val_rows.size),
        elapsed,
    )
