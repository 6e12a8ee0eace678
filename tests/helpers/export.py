"""Helpers shared by the export tests."""

from __future__ import annotations

import numpy as np


def rigid_residual_m(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    """Largest distance (m) between points ``a`` (K, 3) and ``b`` (K, 3) after the best rigid
    motion of ``b`` onto ``a`` (SciPy's alignment), and that rotation (3, 3)."""
    from scipy.spatial.transform import Rotation

    ca, cb = a.mean(axis=0), b.mean(axis=0)
    rot, _ = Rotation.align_vectors(a - ca, b - cb)
    moved = rot.apply(b - cb) + ca
    return float(np.linalg.norm(moved - a, axis=1).max()), rot.as_matrix()
