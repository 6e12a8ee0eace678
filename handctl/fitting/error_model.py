"""Fitting the per-angle error model (:mod:`handctl.fusion.error_model`) on training users'
folders: ``handctl fit error-model``.

On every training user's test take (:func:`~handctl.fitting.inputs.training_inputs`, the same
users a merge may see), the paper's α rule is run on the glove as it comes (ambiguous fingers
merged by their α too, so that every bin has frames), and the error model is fitted on its merged
frames: the glove's and the depth angles' errors against truth, binned by the per-angle α
(``mean`` of the joints'), minimum-variance weights. Written with its manifest.

The paper's Eq. 8 weighs by α alone; this is the per-angle minimum-variance form of it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from handctl.errors import ConfigError
from handctl.fitting.inputs import common_artifacts, fuse, training_inputs
from handctl.fusion.error_model import fit_error_model
from handctl.fusion.local import LocalFusionParams, angle_alpha
from handctl.fusion.merges import AlphaMerge
from handctl.provenance import require_clean_tree, write_manifest

__all__ = ["fit_error_model_from_folders"]


def fit_error_model_from_folders(
    folders: list[Path],
    out: Path,
    *,
    command: str,
    cache: bool = True,
    allow_dirty: bool = False,
) -> dict[str, Any]:
    """Fit the per-angle error model on training users' folders; write it and its manifest.

    Parameters
    ----------
    folders : list of Path
        Training users' folders (``handctl fit data``).
    out : Path
        The model's ``.json`` (its manifest goes beside it).
    command : str
        The command line, for the manifest.
    cache : bool
        Read and write the folders' caches.
    allow_dirty : bool
        Fit from a tree with uncommitted changes (the manifest says so).

    Returns
    -------
    dict
        ``written``, ``subjects``, ``frames``, ``mean_weight`` (the mean depth weight).

    Raises
    ------
    ConfigError
        A dirty tree, a user a fit may not see, folders made through different artifacts.
    """
    source = require_clean_tree(allow_dirty)
    if not folders:
        raise ConfigError("no training users' folders to fit on")
    through = common_artifacts(folders)
    inputs = training_inputs(folders, cache)
    glove, depth, truth, alpha = [], [], [], []
    reduction = "mean"
    for inp in inputs:
        # Ambiguous fingers are fitted by their α too, so that every bin has frames.
        fused = fuse(
            inp, LocalFusionParams(merge=AlphaMerge(ambiguous_finger="alpha")), "glove_raw"
        )
        m = fused.hand_mode == "merged"
        track = inp["track"]
        a = np.where(np.isfinite(track.joints_Sc).all(axis=-1), track.alpha, 0.0)[m]
        glove.append(inp["glove_raw"][m])
        depth.append(fused.depth_angles[m])
        truth.append(inp["truth"][m])
        alpha.append(angle_alpha(a, reduction))
    subjects = [inp["subject"] for inp in inputs]
    model = fit_error_model(
        np.concatenate(glove),
        np.concatenate(depth),
        np.concatenate(truth),
        np.concatenate(alpha),
        alpha_reduction=reduction,
        objective="variance",
        provenance={
            "subjects": subjects,
            "takes": "handctl fit data per subject: calibration (protocol, seed 1), side-tuned "
            "glove on its depth labels, test take (protocol, seed 3); merged frames only",
            "fitted_by": "handctl fit error-model",
        },
    )
    model.save(out)
    write_manifest(
        out,
        kind="error_model",
        command=command,
        config={
            "alpha_reduction": reduction,
            "objective": "variance",
            "frames": int(model.provenance["frames"]),
        },
        users=subjects,
        through=through,
        source=source,
    )
    return {
        "written": str(out),
        "subjects": subjects,
        "frames": int(model.provenance["frames"]),
        "mean_weight": float(model.weight.mean()),
    }
