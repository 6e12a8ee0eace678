"""``handctl eval`` in one call: replay a session, score it, write the report folder.

Outputs in ``out``: ``metrics.json`` (the ``perception`` section, merged with any sections already
there), ``config.toml`` (the resolved options and the git revision) and ``plots/`` (the paper's
Fig. 3 for a few frames, α against joint error).

Test hook: :func:`run_eval` and :func:`prepare_eval` take an ``estimator``; without one they call
the module-level :func:`load_estimator`, which tests may replace (``monkeypatch.setattr``) to
drive the whole command with a stand-in estimator.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any

from handctl.config.fields import doc_field
from handctl.errors import ConfigError
from handctl.evaluation.replay import PoseEstimator

if TYPE_CHECKING:
    from handctl.calibration.profile import CalibrationProfile

__all__ = [
    "EvalConfig",
    "EvalResult",
    "PreparedEval",
    "load_estimator",
    "model_provenance",
    "prepare_eval",
    "run_eval",
]

_DEVICE = re.compile(r"cpu|cuda(:\d+)?")


@dataclass(frozen=True)
class EvalConfig:
    """Options of ``handctl eval`` (written to ``config.toml`` in the report folder)."""

    session: str = doc_field("", "session file that was evaluated (.mcap)")
    out: str = doc_field("", "report folder")
    subject: str | None = doc_field(
        None, "subject profile (used by calibration and fusion; perception needs none)"
    )
    device: str = doc_field("cpu", "torch device of the depth-to-pose network: cpu or cuda[:N]")
    frames: int | None = doc_field(
        None, "replay this many depth frames, spread evenly over the take (default: all)"
    )
    every: int | None = doc_field(None, "replay every k-th depth frame (default: all)")
    model: str | None = doc_field(
        None, "depth-to-pose weights (.pt with its JSON sidecar); default: the shipped weights"
    )
    figure_frames: int = doc_field(3, "frames drawn as confidence figures (paper Fig. 3)")
    figure_joints: int = doc_field(4, "joints per confidence figure, spread over the alpha range")

    def __post_init__(self) -> None:
        if not _DEVICE.fullmatch(self.device):
            raise ConfigError(f"--device must be cpu or cuda[:N], got {self.device!r}")
        if self.frames is not None and self.every is not None:
            raise ConfigError("give --frames or --every, not both")
        for name in ("frames", "every"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ConfigError(f"--{name} must be positive, got {value}")
        if self.figure_frames < 0 or self.figure_joints <= 0:
            raise ConfigError("figure_frames must be >= 0 and figure_joints > 0")


@dataclass(frozen=True)
class EvalResult:
    """What :func:`run_eval` wrote.

    Attributes
    ----------
    metrics : dict
        The whole ``metrics.json``.
    metrics_path, config_path : Path
    plots : list of Path
    """

    metrics: dict[str, Any]
    metrics_path: Path
    config_path: Path
    plots: list[Path]


def load_estimator(model: str | None, device: str) -> PoseEstimator:
    """The depth-to-pose estimator of ``handctl.perception`` (``None``: the shipped weights)."""
    from handctl.perception.estimator import DepthPoseEstimator

    return DepthPoseEstimator.load(model, device=device)


def model_provenance(estimator: Any, model: str | None) -> dict[str, Any]:
    """Which weights ran, and what their sidecar says about how they were made.

    Parameters
    ----------
    estimator
        The estimator that ran; its ``metadata`` mapping (the weights' JSON sidecar, as
        ``DepthPoseEstimator`` keeps it) is copied when it has one.
    model : str or None
        The ``--model`` option (None: the shipped weights).
    """
    if model is None:
        from handctl.perception.estimator import DEFAULT_WEIGHTS

        path = DEFAULT_WEIGHTS
    else:
        path = Path(model)
    sidecar = getattr(estimator, "metadata", None)
    return {
        "requested": "default" if model is None else model,
        "path": str(path.resolve()),
        "sidecar": dict(sidecar) if isinstance(sidecar, dict) else None,
    }


def _session_meta(session: Path) -> dict[str, Any]:
    from handctl.session.reader import SessionReader

    with SessionReader(session) as reader:
        record = reader.metadata().get("session", {})
    keep = ("rig", "subject", "scenario", "seed", "handctl_version", "start_time")
    out: dict[str, Any] = {}
    for key in keep:
        if key in record:
            try:
                out[key] = json.loads(record[key])
            except json.JSONDecodeError:
                out[key] = record[key]
    return out


@dataclass(frozen=True)
class PreparedEval:
    """A checked evaluation, ready to run: the session reads, the folder is writable, the
    estimator is loaded (so that a bad input fails before any progress is shown)."""

    config: EvalConfig
    session: Path
    out: Path
    estimator: PoseEstimator
    profile: CalibrationProfile | None = None

    def run(self, progress: Callable[[float, float], None] | None = None) -> EvalResult:
        """Replay, score and write the report (see :func:`run_eval`)."""
        return _run(self, progress)


def prepare_eval(config: EvalConfig, *, estimator: PoseEstimator | None = None) -> PreparedEval:
    """Check the session and the report folder, and load the estimator.

    Parameters
    ----------
    config : EvalConfig
    estimator : PoseEstimator, optional
        Default: :func:`load_estimator` ``(config.model, config.device)``.

    Raises
    ------
    HandctlError
        Not a session, no depth frames, an unwritable report folder, weights that do not load.
    """
    from handctl.evaluation.replay import check_depth_session
    from handctl.evaluation.report import prepare_out_dir

    session = Path(config.session)
    check_depth_session(session)
    out = prepare_out_dir(config.out)
    if estimator is None:
        if config.device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise ConfigError(f"--device {config.device}: torch sees no CUDA device")
        estimator = load_estimator(config.model, config.device)
    profile = None
    if config.subject is not None:
        from handctl.calibration.profile import CalibrationProfile

        profile = CalibrationProfile.for_subject(config.subject, missing_ok=True)
    return PreparedEval(config, session, out, estimator, profile)


def run_eval(
    config: EvalConfig,
    *,
    estimator: PoseEstimator | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> EvalResult:
    """Evaluate a session into a report folder: :func:`prepare_eval`, then run it.

    Parameters
    ----------
    config : EvalConfig
    estimator : PoseEstimator, optional
        Default: :func:`load_estimator` ``(config.model, config.device)``.
    progress : callable, optional
        ``progress(done_s, total_s)`` over seconds of the take.

    Raises
    ------
    HandctlError
        Not a session, no depth frames, an unwritable report folder, weights that do not load.
    """
    return prepare_eval(config, estimator=estimator).run(progress)


def _run(job: PreparedEval, progress: Callable[[float, float], None] | None) -> EvalResult:
    from handctl import __version__
    from handctl.evaluation.figures import plot_alpha_vs_error, plot_confidence_frames
    from handctl.evaluation.perception import perception_section
    from handctl.evaluation.replay import replay_perception
    from handctl.evaluation.report import git_revision, update_metrics, write_config

    config, session, out, estimator = job.config, job.session, job.out, job.estimator
    result = replay_perception(
        session, estimator, frames=config.frames, every=config.every, progress=progress
    )
    section = perception_section(result.records)
    section["timing"]["wall_s"] = result.wall_s
    section["frames_total"] = result.total_frames
    section["selection"] = {"frames": config.frames, "every": config.every}
    section["model"] = model_provenance(estimator, config.model)
    section["device"] = config.device

    plots_dir = out / "plots"
    plots = plot_confidence_frames(
        session,
        estimator,
        result.records,
        plots_dir,
        frames=config.figure_frames,
        joints=config.figure_joints,
    )
    scatter = plot_alpha_vs_error(result.records, plots_dir / "alpha_vs_error.png")
    if scatter is not None:
        plots.append(scatter)
    section["plots"] = [str(p.relative_to(out)) for p in plots]

    revision = git_revision()
    meta = {
        "session": str(session.resolve()),
        "session_record": _session_meta(session),
        "subject": config.subject,
        "handctl_version": __version__,
        "git_revision": revision,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    sections: dict[str, Any] = {"perception": section}
    if job.profile is not None:
        from handctl.evaluation.calibration import evaluate_calibration

        sections["calibration"] = evaluate_calibration(session, job.profile, plots_dir, out)
    metrics = update_metrics(out, sections, meta)
    header = (
        "Resolved options of `handctl eval` for this report.\n"
        f"handctl {__version__}, git revision {revision or 'unknown'}."
    )
    config_path = write_config(out, config, header)
    return EvalResult(metrics, out / "metrics.json", config_path, plots)
