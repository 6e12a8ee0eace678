"""A short fused take for the export tests, made by the real commands: ``record`` (6 s
protocol take), ``calibrate npose`` and ``eval --sections fusion --subject ci-export`` with the
fusion tests' stand-in depth estimator and glove model (tests/evaluation/test_eval_fusion.py), and
a profile whose ``bones`` step is a hand larger than the default one, so that the exported
skeleton has to come from the profile to fit the fused joints."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from handctl.export.skeleton import ExportMotion

from helpers.export_takes import HAND_LENGTH_M, SUBJECT, bones_step, subjects_env


def _stand_ins() -> ModuleType:
    path = Path(__file__).parents[1] / "evaluation" / "test_eval_fusion.py"
    spec = importlib.util.spec_from_file_location("export_fusion_stand_ins", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def subjects_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The export tests' subject-profile folder (made once)."""
    return tmp_path_factory.mktemp("subjects")


@pytest.fixture(autouse=True)
def subjects_dir(subjects_root: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``subjects_root`` as ``$HANDCTL_SUBJECTS_DIR`` during each export test only (other
    folders' tests read the default profile folder)."""
    monkeypatch.setenv("HANDCTL_SUBJECTS_DIR", str(subjects_root))
    return subjects_root


@pytest.fixture(scope="session")
def fused_dir(tmp_path_factory: pytest.TempPathFactory, subjects_root: Path) -> Path:
    """An eval output folder (fused.mcap, metrics.json) of a 6 s take fused as SUBJECT."""
    with subjects_env(subjects_root):
        return _make_fused_dir(tmp_path_factory)


def _make_fused_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from handctl.calibration.profile import CalibrationProfile
    from handctl.cli.main import main

    base = tmp_path_factory.mktemp("export_take")
    take = base / "protocol.mcap"
    args = ["--scenario", "protocol", "--subject", SUBJECT, "--duration", "6", "--seed", "4"]
    assert main(["record", "--quiet", *args, "--out", str(take)]) == 0
    assert main(["calibrate", "npose", str(take), "--subject", SUBJECT]) == 0
    profile = CalibrationProfile.for_subject(SUBJECT)
    profile.with_sections({"bones": bones_step(HAND_LENGTH_M)}).save()
    stand_ins = _stand_ins()
    out = base / "report"
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(
            "handctl.evaluation.run.load_estimator", lambda model, device: stand_ins.BlobHand()
        )
        mp.setattr(
            "handctl.fusion.setup._glove_model",
            lambda subject, path, device: (stand_ins.LinearGlove(), "stand-in"),
        )
        argv = ["eval", str(take), "--out", str(out), "--sections", "fusion", "--quiet"]
        rc = main([*argv, "--subject", SUBJECT])
    assert rc == 0
    return out


@pytest.fixture(scope="session")
def motion(fused_dir: Path, subjects_root: Path) -> ExportMotion:
    """handctl's own export motion of the take (the joints every reader is compared with)."""
    from handctl.export.skeleton import build_motion
    from handctl.export.take import load_fused_take

    with subjects_env(subjects_root):
        return build_motion(load_fused_take(fused_dir))


@pytest.fixture(scope="session")
def fused_streams(fused_dir: Path) -> dict[str, np.ndarray]:
    """The /fusion/* streams and the head IMU read straight from fused.mcap."""
    from handctl.session.reader import SessionReader
    from handctl.session.topics import (
        FUSION_HAND_ALPHA,
        FUSION_HAND_ANGLES,
        FUSION_HAND_JOINTS,
        FUSION_HAND_POSITION,
        IMU_HEAD,
    )

    with SessionReader(fused_dir / "fused.mcap") as reader:
        joints = list(reader.samples_of(FUSION_HAND_JOINTS))
        return {
            "t_ns": np.array([s.log_time_ns for s in joints]),
            "joints_Sc": np.array([s.value.positions for s in joints]),
            "view": np.array([int(s.value.view_state) for s in joints]),
            "angles": np.array([s.value.angles for s in reader.samples_of(FUSION_HAND_ANGLES)]),
            "alpha": np.array([s.value.angles for s in reader.samples_of(FUSION_HAND_ALPHA)]),
            "p_Sc": np.array([s.value.p for s in reader.samples_of(FUSION_HAND_POSITION)]),
            "head_t_ns": np.array([s.log_time_ns for s in reader.samples_of(IMU_HEAD)]),
            "head_q": np.array([s.value.q_G_S for s in reader.samples_of(IMU_HEAD)]),
        }
