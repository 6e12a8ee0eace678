"""``handctl eval`` in one call: replay a session, score it, write the report folder.

Outputs in ``out``: ``metrics.json`` (the sections that ran, merged with any sections already
there), ``config.toml`` (the resolved options and the git revision), ``plots/`` and, when the
fusion ran, ``fused.mcap`` (the session's streams plus ``/fusion/*``).

Sections (``EvalConfig.sections``, the CLI's ``--sections``): ``perception`` (depth frames
through the network, Fig. 3), ``calibration`` (the subject's profile against the truth; needs
``--subject``), ``glove`` (each glove model against the truth, Fig. 12-13), ``fusion`` (the
engine over the whole take: the ``local``, ``global`` and ``timing`` sections). Without
``sections`` (auto): perception; calibration with a subject; glove when the session has glove
readings; fusion when the session has the IMU, glove and depth streams and neither ``frames`` nor
``every`` asked for a quick subsampled look (they select the perception frames only; fusion
always replays every frame).

Test hook: :func:`run_eval` and :func:`prepare_eval` take an ``estimator``; without one they call
the module-level :func:`load_estimator`, which tests may replace (``monkeypatch.setattr``) to
drive the whole command with a stand-in estimator.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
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
EVAL_SECTIONS: tuple[str, ...] = ("perception", "calibration", "glove", "fusion")
"""What ``--sections`` may name (``fusion`` writes the ``local``, ``global`` and ``timing``
sections of ``metrics.json``)."""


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
    sections: str | None = doc_field(
        None,
        "comma-separated sections to run: perception, calibration, glove, fusion "
        "(default: what the session and options allow)",
    )
    glove_model: str | None = doc_field(
        None, "glove model (.pt) for fusion; default: the subject's personal model, else the base"
    )
    depth_batch: int = doc_field(16, "depth frames per network call in the fusion replay")
    depth_ahead: bool = doc_field(
        True,
        "fusion replay on a CPU with 2+ cores: the depth poses are computed ahead in a worker "
        "process (same results)",
    )
    write_fused: bool = doc_field(True, "write fused.mcap (input streams plus /fusion/*)")
    merge: str = doc_field(
        "learned",
        "local merge of depth and glove: learned (fitted on simulated training subjects, glove "
        "recalibration and temporal stage included), error-model, alpha (the paper's Eq. 8 rule) "
        "or a learned-merge .json",
    )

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
        if self.depth_batch <= 0:
            raise ConfigError(f"depth_batch must be positive, got {self.depth_batch}")
        if self.sections is not None:
            names = self.section_list()
            unknown = [n for n in names if n not in EVAL_SECTIONS]
            if unknown or not names:
                raise ConfigError(
                    f"--sections: unknown section(s) {unknown or [self.sections]}; known: "
                    f"{', '.join(EVAL_SECTIONS)}"
                )
            if "calibration" in names and self.subject is None:
                raise ConfigError("--sections calibration needs --subject")

    def section_list(self) -> list[str]:
        """The sections named by :attr:`sections` (empty when auto)."""
        if self.sections is None:
            return []
        return [n.strip() for n in self.sections.split(",") if n.strip()]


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
    sections: tuple[str, ...] = ("perception",)
    merge_check: Mapping[str, Any] | None = None
    """Whether the merge was fitted through the loaded depth weights
    (:func:`handctl.fitting.artifacts.merge_check`; ``local.merge_check`` in ``metrics.json``)."""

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
        Not a session, no depth frames, an unwritable report folder, weights that do not load,
        a ``merge`` that :func:`~handctl.fusion.local.local_params_for` does not know.
    """
    from handctl.evaluation.replay import check_depth_session
    from handctl.evaluation.report import prepare_out_dir
    from handctl.fusion.local import local_params_for

    session = Path(config.session)
    check_depth_session(session)
    local_params_for(config.merge)  # a bad --merge fails before any work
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
        profile.check()  # a malformed profile is refused here, as `track` refuses it
    from handctl.fitting.artifacts import merge_check

    check = merge_check(config.merge, config.model)
    return PreparedEval(config, session, out, estimator, profile, _resolve_sections(config), check)


def _resolve_sections(config: EvalConfig) -> tuple[str, ...]:
    """The sections to run (see the module docstring); fusion's inputs are checked here, so that
    an explicit ``--sections fusion`` on a session without IMUs fails before any work."""
    from handctl.errors import HandctlError
    from handctl.evaluation.fusion import check_fusion_session

    named = config.section_list()
    if named:
        if "fusion" in named:
            check_fusion_session(config.session)
        return tuple(n for n in EVAL_SECTIONS if n in named)
    out = ["perception"]
    if config.subject is not None:
        out.append("calibration")
    if _has_glove(config.session):
        out.append("glove")
    if config.frames is None and config.every is None:
        try:
            check_fusion_session(config.session)
            out.append("fusion")
        except HandctlError:
            pass  # e.g. a depth-only recording: perception alone
    return tuple(out)


def _has_glove(session: str | Path) -> bool:
    from handctl.session.reader import SessionReader
    from handctl.session.topics import GLOVE_RAW

    with SessionReader(session) as reader:
        info = reader.topics().get(GLOVE_RAW)
    return bool(info and info.count > 0)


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
    from handctl.evaluation.report import git_revision, update_metrics, write_config

    config, session, out = job.config, job.session, job.out
    sections: dict[str, Any] = {}
    plots: list[Path] = []
    plots_dir = out / "plots"
    if "perception" in job.sections:
        section, plots = _perception(job, progress)
        sections["perception"] = section
    if "fusion" in job.sections:
        sections.update(_fusion(job, progress))
    revision = git_revision()
    meta = {
        "session": str(session.resolve()),
        "session_record": _session_meta(session),
        "subject": config.subject,
        "sections_run": list(job.sections),
        "handctl_version": __version__,
        "git_revision": revision,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if "calibration" in job.sections and job.profile is not None:
        from handctl.evaluation.calibration import evaluate_calibration

        sections["calibration"] = evaluate_calibration(session, job.profile, plots_dir, out)
    if "glove" in job.sections:
        from handctl.evaluation.glove import glove_section

        sections["glove"] = glove_section(
            session, config.subject, plots_dir, out, device=config.device
        )
    metrics = update_metrics(out, sections, meta)
    header = (
        "Resolved options of `handctl eval` for this report.\n"
        f"handctl {__version__}, git revision {revision or 'unknown'}."
    )
    config_path = write_config(out, config, header)
    return EvalResult(metrics, out / "metrics.json", config_path, plots)


def _fusion(
    job: PreparedEval, progress: Callable[[float, float], None] | None
) -> dict[str, dict[str, Any]]:
    """The engine over the whole take: ``local``, ``global`` and ``timing``; ``fused.mcap``."""
    from handctl.evaluation.fusion import FUSED_FILE, fusion_sections, replay_fusion
    from handctl.fusion.engine import FusionParams
    from handctl.fusion.local import local_params_for
    from handctl.fusion.setup import build_setup

    config = job.config
    on_cpu = not config.device.startswith("cuda")
    with contextlib.ExitStack() as stack:
        estimator = job.estimator
        if _ahead_applies(config, estimator):
            from handctl.perception.ahead import DepthPosesAhead

            # Started before build_setup loads the glove model, so that its start overlaps it.
            estimator = stack.enter_context(
                DepthPosesAhead(job.session, job.estimator, batch=config.depth_batch)
            )
        setup, sources = build_setup(
            job.session,
            job.profile,
            depth_estimator=estimator,
            glove_model_path=config.glove_model,
            device="cuda" if config.device.startswith("cuda") else "cpu",
            params=FusionParams(
                depth_batch=config.depth_batch, local=local_params_for(config.merge)
            ),
        )
        fused = job.out / FUSED_FILE if config.write_fused else None
        with _leave_a_core(on_cpu and config.depth_batch > 1):
            replay = replay_fusion(job.session, setup, fused_path=fused, progress=progress)
    result = fusion_sections(
        job.session, replay, setup, sources.as_dict(), job.out / "plots", job.out
    )
    result["timing"]["device"] = config.device
    result["local"]["merge"] = config.merge
    if job.merge_check is not None:
        result["local"]["merge_check"] = dict(job.merge_check)
    temporal = setup.params.local.merge.temporal
    result["local"]["temporal"] = None if temporal is None else temporal.to_dict()
    return result


def _ahead_applies(config: EvalConfig, estimator: Any) -> bool:
    """Whether the fusion replay computes the depth poses ahead in a worker process: the
    shipped kind of estimator, batches, a CPU and a second core for the worker."""
    from handctl.perception.estimator import DepthPoseEstimator

    return (
        config.depth_ahead
        and config.depth_batch > 1
        and not config.device.startswith("cuda")
        and (os.cpu_count() or 1) > 1
        and isinstance(estimator, DepthPoseEstimator)
    )


@contextmanager
def _leave_a_core(active: bool) -> Iterator[None]:
    """One torch thread fewer while it lasts: with batches, the engine runs the networks in a
    helper thread and the filters in the caller's, and an intra-op thread of torch spinning on
    the filters' core slows both down."""
    if not active:
        yield
        return
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads - 1))
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _perception(
    job: PreparedEval, progress: Callable[[float, float], None] | None
) -> tuple[dict[str, Any], list[Path]]:
    from handctl.evaluation.figures import plot_alpha_vs_error, plot_confidence_frames
    from handctl.evaluation.perception import perception_section
    from handctl.evaluation.replay import replay_perception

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
    return section, plots
