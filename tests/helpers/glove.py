"""Helpers of the glove model tests: small reference data, tiny trained models, fake labels."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from handctl.glove_model.dataset import GloveData
from handctl.glove_model.reference import ReferenceConfig, generate_reference
from handctl.glove_model.training import tiny_base_config, train_base


def small_reference(
    n_subjects: int = 3, seconds: float = 6.0, first: int = 0, fingers: str = "library"
) -> GloveData:
    """A few seconds of the simulated reference capture of a few users."""
    return generate_reference(
        ReferenceConfig(
            n_subjects=n_subjects, seconds=seconds, first_subject=first, every=2, fingers=fingers
        )
    )


def as_depth_labels(data: GloveData, seed: int = 0, noise_rad: float = 0.05) -> GloveData:
    """Reference data relabelled as a user's depth labels (noisy angles, some weights 0), for
    tests that exercise personalisation without running the depth network."""
    rng = np.random.default_rng(seed)
    weights = (rng.random(data.weights.shape) > 0.1).astype(np.float32)
    return GloveData(
        readings=data.readings,
        angles=data.angles + noise_rad * rng.standard_normal(data.angles.shape),
        weights=weights,
        log_time_ns=data.log_time_ns,
        session_index=data.session_index,
        layout=data.layout,
        label_source="depth",
        sessions=data.sessions,
    )


def tiny_base(out: Path, data: GloveData | None = None) -> Path:
    """A base model trained with the tiny preset; returns its model.pt."""
    result = train_base(tiny_base_config(), data or small_reference(), out)
    return result.model_path
