"""The training data of the fits: training users' demo folders read as the local fusion's
inputs, with the rules on which users a fit may see.

A **user folder** is what ``handctl fit data`` (or ``handctl demo --subject NAME --out DIR``)
writes for one simulated user: ``sessions/test.mcap`` (the test take), ``subjects/NAME/``
(calibration profile, side-tuned glove) and ``demo.json``, whose ``artifacts`` names the depth
weights, glove base and label prior its run went through (a fit's manifest names them in turn).
:func:`demo_inputs` reads the test take as the fusion engine sees it: the depth track (cached as
``test.track.npz``), the side-tuned glove interpolated at the camera frames' capture times, the
profile's hand shape, and the truth (cached with the glove as ``test.inputs.npz``).

Which users a fit may use (:func:`training_inputs`):

* only training subjects (``train-NNNN``): their truth may be used for fitting (the no-leak
  rule, :mod:`handctl.session.strip`);
* not the depth network's own training subjects (:func:`depth_training_subjects`): on those
  hands its depth is better than on a new user's (depth joint-angle MAE 0.096 rad on
  ``train-0300`` to ``train-0347`` against 0.103 on six held-out users), so a merge fitted there
  trusts depth too much and every selection checked there promises more than new users get.

The selections check on motion a fit has not seen: :func:`motion_sequence` tells which
sequence of :func:`motion_library` a frame plays (ICVL-driven takes, whose users all replay
the same few sequences), or which region of :func:`pose_regions` its pose lies in (the motion
library's takes).

Not from the paper, which fits its models once on its own captures.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from handctl.body.hand import HandShape
from handctl.errors import ConfigError, SessionFormatError
from handctl.fusion.local import LocalFusionParams, fuse_local_batch
from handctl.fusion.temporal import TemporalMergeParams, temporal_merge_batch
from handctl.perception.track import DepthTrack, estimate_depth_track

__all__ = [
    "CAMERA_LATENCY_NS",
    "GLOVE_LATENCY_NS",
    "MOTION_MATCH_RAD",
    "POSE_REGIONS",
    "TRAINING_PREFIX",
    "check_training_subject",
    "common_artifacts",
    "demo_inputs",
    "depth_training_subjects",
    "fuse",
    "fuse_track",
    "label_motion",
    "load_track",
    "motion_library",
    "motion_sequence",
    "pose_regions",
    "read_artifacts",
    "through_time",
    "training_inputs",
    "truth_at_log_time",
]

CAMERA_LATENCY_NS = 25_000_000
GLOVE_LATENCY_NS = 4_000_000
TRAINING_PREFIX = "train-"
MOTION_MATCH_RAD = 0.15
"""A frame plays a library sequence when its true pose lies this near one of its poses (rad,
over the 21 angles; poses of one sequence lie about 0.01 rad apart, a cross-fade moves away)."""
_TRACK_KEYS = ("t", "found", "joints", "alpha", "amb", "fing")


def load_track(take: Path, cached: Path | None) -> DepthTrack:
    """The depth track of ``take`` (sensor topics only), from ``cached`` (.npz) when it is
    there, else estimated with the shipped weights and written to ``cached``."""
    if cached is not None and cached.is_file():
        z = np.load(cached)
        return DepthTrack(*(z[k] for k in _TRACK_KEYS))
    track = estimate_depth_track(take)
    if cached is not None:
        np.savez(
            cached,
            t=track.log_time_ns,
            found=track.found,
            joints=track.joints_Sc,
            alpha=track.alpha,
            amb=track.hand_ambiguous,
            fing=track.finger_ambiguous,
        )
    return track


def _demo_subject(folder: Path) -> str:
    root = folder / "subjects"
    subjects = sorted(p.name for p in root.iterdir() if p.is_dir()) if root.is_dir() else []
    if len(subjects) != 1:
        raise ConfigError(f"{folder}: expected one subject under subjects/, found {subjects}")
    return subjects[0]


def read_artifacts(folder: Path) -> dict[str, dict[str, str]]:
    """The artifacts a user folder's run went through (``demo.json``'s ``artifacts``).

    Raises
    ------
    ConfigError
        No ``demo.json`` or one that does not say (a demo made before it recorded them: make the
        folder again with ``handctl fit data``).
    """
    try:
        meta = json.loads((folder / "demo.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{folder}: no readable demo.json ({exc})") from None
    artifacts = meta.get("artifacts") if isinstance(meta, dict) else None
    if not isinstance(artifacts, dict) or "depth_weights" not in artifacts:
        raise ConfigError(
            f"{folder}: demo.json does not name the artifacts its run went through (an older "
            "demo); make it again with handctl fit data"
        )
    return artifacts


def _interp_rows(t_query: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Linear interpolation of the columns of ``values`` (M, K) at ``t_query``, held at the ends."""
    x, tt = t_query.astype(np.float64), t.astype(np.float64)
    return np.stack([np.interp(x, tt, values[:, k]) for k in range(values.shape[1])], axis=-1)


def _truth_capture(session: Path, t_ns: np.ndarray) -> np.ndarray:
    """Truth angles (N, 21) rad on the capture clock at ``t_ns`` (as ``handctl eval`` puts
    them); training subjects only."""
    from handctl.session import topics
    from handctl.session.reader import SessionReader

    with SessionReader(session) as reader:
        offset = None
        for s in reader.samples_of(topics.TRUTH_HAND_POSITION):
            offset = s.log_time_ns - s.value.stamp_ns
            break
        rows = [
            (s.value.stamp_ns, s.value.angles) for s in reader.samples_of(topics.TRUTH_HAND_ANGLES)
        ]
    if offset is None or not rows:
        raise SessionFormatError(f"{session}: no truth topics (a simulated take is needed)")
    tt = np.array([r[0] for r in rows], dtype=np.int64) + offset
    return _interp_rows(t_ns, tt, np.array([r[1] for r in rows]))


def truth_at_log_time(take: Path, t_ns: np.ndarray) -> np.ndarray:
    """True angles (N, 21) rad nearest in log time to ``t_ns`` (N,) ns; training subjects and
    measurement only."""
    from handctl.session.reader import SessionReader
    from handctl.session.topics import TRUTH_HAND_ANGLES

    with SessionReader(take) as reader:
        pairs = [(s.log_time_ns, s.value.angles) for s in reader.samples_of(TRUTH_HAND_ANGLES)]
    if not pairs:
        raise SessionFormatError(f"{take}: no {TRUTH_HAND_ANGLES} (a simulated take?)")
    t = np.array([p[0] for p in pairs])
    a = np.array([p[1] for p in pairs])
    idx = np.clip(np.searchsorted(t, t_ns), 0, len(t) - 1)
    prev = np.clip(idx - 1, 0, len(t) - 1)
    idx = np.where(np.abs(t[prev] - t_ns) < np.abs(t[idx] - t_ns), prev, idx)
    return a[idx]


def _glove_truth_shape(
    folder: Path, take: Path, track: DepthTrack
) -> tuple[str, np.ndarray, np.ndarray, HandShape]:
    """The side-tuned glove and the truth at the camera frames' capture times, the hand shape."""
    from handctl.calibration.profile import CalibrationProfile
    from handctl.glove_model.labels import read_glove
    from handctl.glove_model.model import load_glove_model

    subject = _demo_subject(folder)
    profile = CalibrationProfile.load(folder / "subjects" / subject / "calibration.toml")
    glove_model = load_glove_model(folder / "subjects" / subject / "glove" / "side.pt")
    t_glove, readings, names = read_glove(take)
    if tuple(names) != glove_model.layout.channel_names:
        readings = readings[:, glove_model.layout.reorder_from(names)]
    t_cap = track.log_time_ns - CAMERA_LATENCY_NS
    glove = _interp_rows(t_cap, t_glove - GLOVE_LATENCY_NS, glove_model.predict(readings))
    return subject, glove, _truth_capture(take, t_cap), profile.bones().shape


def _nearest_fill(rows: np.ndarray) -> np.ndarray:
    """Rows (N, K) with a non-finite value replaced by the nearest finite row."""
    bad = ~np.isfinite(rows).all(axis=1)
    if not bad.any() or bad.all():
        return rows
    good = np.flatnonzero(~bad)
    near = good[np.abs(good[None, :] - np.flatnonzero(bad)[:, None]).argmin(axis=1)]
    out = rows.copy()
    out[bad] = rows[near]
    return out


def demo_inputs(folder: Path, cache: bool = True, learned: Any = None) -> dict[str, Any]:
    """The local fusion's inputs on a user folder's test take, with truth (module docstring).

    Returns
    -------
    dict
        ``subject``; ``track`` (:class:`DepthTrack`); ``shape`` (:class:`HandShape`);
        ``glove_raw`` (N, 21) rad, the side-tuned glove at the N camera frames; ``glove``
        (N, 21) rad, what the fusion engine merges (``glove_raw`` recalibrated by ``learned``,
        a :class:`~handctl.fusion.learned_merge.LearnedMerge`, when given); ``truth`` (N, 21)
        rad.
    """
    take = folder / "sessions" / "test.mcap"
    track = load_track(take, folder / "test.track.npz" if cache else None)
    side = folder / "test.inputs.npz"
    if cache and side.is_file():
        z = np.load(side)
        subject, glove, truth = str(z["subject"]), z["glove"], z["truth"]
        shape = HandShape(z["bones"], z["offsets"], float(z["width"]), z["palm"])
    else:
        subject, glove, truth, shape = _glove_truth_shape(folder, take, track)
        if cache:
            np.savez(
                side,
                subject=subject,
                glove=glove,
                truth=truth,
                bones=shape.bone_lengths_m,
                offsets=shape.base_offsets_m,
                width=shape.wrist_width_m,
                palm=shape.palm_centre_m,
            )
    # A frame without a glove pose (a reading lost) takes the nearest one, as the engine does;
    # truth is held at the ends, as _truth_capture does.
    glove, truth = _nearest_fill(glove), _nearest_fill(truth)
    return {
        "subject": subject,
        "track": track,
        "shape": shape,
        "glove_raw": glove,
        "glove": glove if learned is None else learned.recalibrate_glove(glove),
        "truth": truth,
    }


def depth_training_subjects(weights: Path | None = None) -> frozenset[str]:
    """The subjects whose hands the depth network's training renders show.

    Read from the weights' sidecar (``train_config.data``; the shipped network's by default).
    Only the last training run is recorded there; every earlier run of the shipped chain
    (each started from the one before) rendered fewer or the same subjects. Empty when the
    sidecar does not say.
    """
    from handctl.perception.dataset import DataConfig, rendered_subjects
    from handctl.perception.estimator import DEFAULT_WEIGHTS

    sidecar = (DEFAULT_WEIGHTS if weights is None else weights).with_suffix(".json")
    data = json.loads(sidecar.read_text()).get("train_config", {}).get("data", {})
    if "subject_prefix" not in data or "n_takes" not in data:
        return frozenset()
    config = DataConfig(subject_prefix=data["subject_prefix"], n_takes=int(data["n_takes"]))
    return rendered_subjects(config)


def check_training_subject(subject: str, where: Path, seen: frozenset[str]) -> None:
    """Refuse a subject a fit may not see (module docstring).

    Raises
    ------
    ConfigError
        Not a training subject, or one of ``seen`` (:func:`depth_training_subjects`).
    """
    if not subject.startswith(TRAINING_PREFIX):
        raise ConfigError(
            f"{where}: subject {subject!r} is not a training subject "
            f"({TRAINING_PREFIX}NNNN); its truth may not be used for fitting"
        )
    if subject in seen:
        raise ConfigError(
            f"{where}: the depth network was trained on renders of {subject!r} "
            f"(its {len(seen)} training subjects: the weights' sidecar, train_config.data); its "
            "depth there is better than a new user's, so a fit on it would trust depth too "
            "much: fit on other subjects (e.g. train-0480 on)"
        )


def training_inputs(folders: list[Path], cache: bool) -> list[dict[str, Any]]:
    """:func:`demo_inputs` of training users' folders, each checked by
    :func:`check_training_subject` before anything is read from its take."""
    seen = depth_training_subjects()
    for folder in folders:
        check_training_subject(_demo_subject(folder), folder, seen)
    return [demo_inputs(folder, cache) for folder in folders]


def common_artifacts(folders: list[Path]) -> dict[str, dict[str, str]]:
    """The artifacts every folder's run went through (:func:`read_artifacts`), which a fit on
    them is fitted through.

    Raises
    ------
    ConfigError
        Folders made through different artifacts (a fit on them would be fitted through no one
        depth network): make them again with ``handctl fit data``.
    """
    first = read_artifacts(folders[0])
    for folder in folders[1:]:
        other = read_artifacts(folder)
        if other != first:
            kinds = sorted(k for k in set(first) | set(other) if first.get(k) != other.get(k))
            raise ConfigError(
                f"{folder} was made through other {', '.join(kinds)} than {folders[0]}: make "
                "them again with handctl fit data"
            )
    return first


def fuse_track(
    glove: np.ndarray, shape: HandShape, track: Any, params: LocalFusionParams | None = None
) -> Any:
    """``fuse_local_batch`` of a glove pose series (N, 21) rad with a depth track's N frames."""
    return fuse_local_batch(
        glove,
        shape,
        joints_Sc=track.joints_Sc,
        alpha=track.alpha,
        finger_ambiguous=track.finger_ambiguous,
        hand_ambiguous=track.hand_ambiguous,
        found=track.found,
        params=params,
    )


def fuse(inp: dict[str, Any], params: LocalFusionParams, glove: str = "glove") -> Any:
    """:func:`fuse_track` of a :func:`demo_inputs` record, merging its ``glove`` series."""
    return fuse_track(inp[glove], inp["shape"], inp["track"], params)


def through_time(
    inp: dict[str, Any], fused: Any, temporal: TemporalMergeParams | None
) -> np.ndarray:
    """The merged angles (N, 21) rad of a take after the temporal stage (as the engine gives
    them)."""
    if temporal is None:
        return fused.angles
    return temporal_merge_batch(
        inp["track"].log_time_ns - CAMERA_LATENCY_NS,
        inp["glove"],
        fused.angles,
        fused.depth_angles,
        fused.depth_alpha,
        fused.hand_mode == "merged",
        temporal,
    )


def motion_library(icvl_dir: Path | None) -> list[np.ndarray]:
    """The ICVL finger motions, one (T, 21) rad array per sequence.

    The trajectories the simulated rig follows with ``sim.fingers=icvl:DIR``
    (:func:`handctl.sim.scenarios.smooth_finger_frames` of
    :func:`handctl.sim.icvl.icvl_sequences`), from ``icvl_dir``. In ICVL-driven takes every
    simulated subject, training or held out, moves its
    fingers through excerpts of these few sequences, so a model fitted on training subjects has
    seen the held-out subjects' poses: :func:`motion_sequence` lets a fit be checked on motion
    it has not seen. There is no default folder: nothing the product does looks beside the
    checkout.

    Raises
    ------
    ConfigError
        No motion folder to tell the motions apart.
    """
    from handctl.sim.icvl import icvl_sequences
    from handctl.sim.scenarios import smooth_finger_frames

    if icvl_dir is None or not Path(icvl_dir).is_dir():
        raise ConfigError(
            "no ICVL folder to tell the motions apart: select the ridges and mean weight "
            "with --ridges and --mean-weight, or give the ICVL folder with --motion-icvl DIR"
        )
    seqs = icvl_sequences(Path(icvl_dir))
    return [smooth_finger_frames(seqs[name]) for name in sorted(seqs)]


POSE_REGIONS = 2
"""Regions of pose space :func:`pose_regions` splits the training poses into."""


def pose_regions(
    inputs: list[dict[str, Any]], k: int = POSE_REGIONS, seed: int = 0
) -> list[np.ndarray]:
    """The training users' true hand poses split into ``k`` regions of pose space, each region's
    poses in the place of one sequence of :func:`motion_library`.

    For takes whose fingers do not replay a few fixed sequences (the in-package motion library,
    ``sim.fingers=library``: each user strings its own draws of the library's sequences
    together), the selections' "motion the fit has not seen" is a region of pose space the fit
    has not seen: k-means (k-means++ start, ``seed``) over the 21 angles of every finite true
    pose, so :func:`motion_sequence` puts each frame in its own pose's region. Leaving one region
    out asks more of a fit than new users on the same library would; the real held-out motion
    is ICVL's (``sim.fingers=icvl:DIR``; the held-out users' benchmark runs both).

    Raises
    ------
    ConfigError
        Fewer than ``k`` distinct poses.
    """
    from scipy.cluster.vq import kmeans2

    poses = np.concatenate([inp["truth"][np.isfinite(inp["truth"]).all(axis=1)] for inp in inputs])
    if len(np.unique(poses, axis=0)) < k:
        raise ConfigError(f"the pose regions need {k} distinct true poses at least")
    _, label = kmeans2(poses, k, minit="++", seed=np.random.default_rng(seed))
    return [poses[label == r] for r in range(k) if np.any(label == r)]


def motion_sequence(truth: np.ndarray, library: list[np.ndarray]) -> np.ndarray:
    """Which library sequence each frame's true pose comes from.

    Parameters
    ----------
    truth : ndarray, shape (N, 21), rad
        True angles (NaN rows allowed).
    library : list of ndarray, each (T_k, 21), rad
        :func:`motion_library`.

    Returns
    -------
    ndarray, shape (N,), int
        Index of the sequence holding the nearest library pose (Euclidean over the 21 angles),
        or -1 where none lies within :data:`MOTION_MATCH_RAD` (cross-fades, the protocol's held
        poses, non-finite rows): such frames belong to no motion and are left out of the check.
    """
    from scipy.spatial import cKDTree

    poses = np.concatenate(library)
    owner = np.concatenate([np.full(len(seq), k) for k, seq in enumerate(library)])
    out = np.full(len(truth), -1)
    ok = np.isfinite(truth).all(axis=1)
    if ok.any():
        dist, idx = cKDTree(poses).query(truth[ok])
        out[ok] = np.where(dist <= MOTION_MATCH_RAD, owner[idx], -1)
    return out


def label_motion(inputs: list[dict[str, Any]], library: list[np.ndarray]) -> list[dict[str, Any]]:
    """``inputs``, each given ``motion``: :func:`motion_sequence` of its truth."""
    for inp in inputs:
        inp["motion"] = motion_sequence(inp["truth"], library)
    return inputs
