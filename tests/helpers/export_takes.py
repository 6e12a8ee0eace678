"""The export tests' subject and its hand (imported by name: a conftest is not a module to
import from, and another folder's conftest may answer to that name first)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

SUBJECT = "ci-export"
HAND_LENGTH_M = 0.205  # the default hand is 0.19 m


def bones_step(hand_length_m: float) -> dict[str, object]:
    """A profile ``bones`` table holding the anthropometric hand of ``hand_length_m``."""
    from handctl.body.hand import hand_shape_from_anthropometry
    from handctl.calibration.bones import BONE_NAMES, BoneCalibration

    shape = hand_shape_from_anthropometry(hand_length_m)
    n = len(BONE_NAMES)
    return BoneCalibration(
        lengths_m=shape.bone_lengths_m.reshape(-1),
        std_m=np.full(n, 1e-3),
        frames_used=np.full(n, 50),
        frames_seen=np.full(n, 50),
        bone_names=BONE_NAMES,
        shape=shape,
        palm_estimated=False,
        palm_frames=0,
        frames_total=50,
        min_alpha=0.6,
    ).to_dict()


@contextlib.contextmanager
def subjects_env(root: Path) -> Iterator[None]:
    """``$HANDCTL_SUBJECTS_DIR`` = ``root`` inside the block only (a wider-scoped fixture that
    reads the profile uses it; no other folder's test may see it)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HANDCTL_SUBJECTS_DIR", str(root))
        yield
