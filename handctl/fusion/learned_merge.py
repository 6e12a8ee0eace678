"""A learned local merge: a cross-user recalibration of the glove and a linear depth correction.

Two linear maps, both fitted on *training* subjects only (written by ``handctl fit merge``,
:mod:`handctl.fitting.merge`; the shipped one is ``error_models/learned_merge.json``,
:func:`load_learned_merge`, with its manifest beside it):

* **Glove recalibration** ``g' = g + [g, 1] A`` (A: 22 × 21). A personalised glove is trained on
  the user's depth labels, so it inherits what those labels get wrong for every user alike (the
  depth network's pose-dependent bias, the label prior's pull to the mean pose); an affine map of
  all 21 angles fitted across users against truth removes the common part. It is part of the
  glove path (:class:`RecalibratedGlove`): every glove estimate, in view or not, and the
  ``local.*.glove`` figures of ``handctl eval`` are the recalibrated ones, so the merge below is
  judged against the better glove (the eval's ``glove`` section scores the model as it comes).
  It applies to the glove model kinds it was fitted on (:attr:`LearnedMerge.glove_kinds`,
  personalised ``side`` models) and to no others.
* **Merge** ``theta = g' + c`` with ``c = F M`` (M: 129 × 21) and the features ``F``:

  - per angle j, ``a_j wrap(theta_d,j - g'_j)``, ``a_j``, ``a_j g'_j`` and ``a_j^2 theta_d,j``,
    gated by the angle's confidence ``a_j`` (:func:`handctl.fusion.local.angle_alpha` of the
    joints it depends on; :func:`merge_features`);
  - per finger and chain joint k (j1, j2, tip), where the depth joint lies against the glove's
    relative to the finger's base, in the merged hand frame, gated by the smaller α of the joint
    and the base (:func:`chain_disagreement`). Angles measured on noisy joints lose what the
    positions still say: a short distal bone turns millimetres of depth noise into large angle
    errors, while the tip's offset keeps its size.

  A joint without confidence contributes nothing; an angle whose own confidence is 0 keeps the
  glove's value (the paper's α = 0 limit). Whether an ambiguous finger (Sec. 4.1) is the
  glove's (the paper: its α set to 0) or is merged by its own, low, α is the merge's
  :attr:`LearnedMerge.ambiguous_finger`, the rule it was fitted with. The shipped merge uses
  ``"alpha"``: with the fine-tuned depth network a finger flagged ambiguous still holds joints
  the fitted weights can use (on the held-out users with the shipped network, merged joint MAE
  0.835× the recalibrated glove against 0.864× with the paper's rule, both with the ``"mean"``
  α reduction), and the α gating of every feature already discounts it. Each angle's
  correction may use the whole hand's disagreement: the depth errors are correlated across
  joints (a finger's DIP error follows its PIP's), which a per-angle weight cannot use.

Both are fitted (:func:`fit_glove_recalibration`, then :func:`fit_merge_weights` on the
recalibrated glove) by least absolute deviations, smoothed (``sqrt(r^2 + eps^2)``) and
ridge-regularised, from the least-squares solution. Each frame's loss is the sum of its angles'
absolute errors (the evaluation's joint MAE) plus ``mean_weight`` times 21 times the absolute
error of its mean angle (the paper's Table 4 metric): the angles' errors are skewed and
correlated, so a fit of each angle's median alone leaves the frame's mean angle off by what the
medians miss of the mean. The shipped merge's fit has weight 3 and its recalibration's 0
(the file's provenance says which; :mod:`handctl.fitting.merge` says why: the
recalibrated glove is the engine's output wherever depth has no pose, so it is fitted for each
angle). Both were fitted on training users the depth network was not trained on: on its own
training subjects its depth is better than on a new user's, and a merge fitted there trusts it
too much.
The shipped fit's ridges were chosen on motion it had not seen
(:func:`handctl.fitting.merge.select_ridges`; the values per fitted frame are in the file's
provenance): every simulated user's
fingers play excerpts of the same two ICVL sequences, so a map checked only on held-out users
is checked on poses it was fitted on, and a weakly regularised recalibration that helps there
makes the glove worse on the other sequence.

A correction is capped at :data:`MAX_CORRECTION_RAD` per angle: a linear map fitted on training
users is not trusted far outside what it saw.

A merge may carry the settings of a temporal stage (:attr:`LearnedMerge.temporal`,
:mod:`handctl.fusion.temporal`), chosen with it on training users: the fusion engine passes
every frame's merged angles through it (the correction smoothed over consecutive merged frames,
a slow per-angle bias from depth added to every pose).
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import ArrayLike

from handctl.body.hand import FINGER_CHAINS, N_ANGLES, N_JOINTS
from handctl.checkpoint import load_json_file, parse_json
from handctl.errors import ConfigError, ShapeError
from handctl.fusion.temporal import TemporalMergeParams
from handctl.geometry.checks import FloatArray, check_shape
from handctl.geometry.rotations import wrap_angle

__all__ = [
    "DEFAULT_LEARNED_MERGE",
    "LEARNED_MERGE_FORMAT",
    "MAX_CORRECTION_RAD",
    "N_CHAIN_FEATURES",
    "N_MERGE_FEATURES",
    "LearnedMerge",
    "RecalibratedGlove",
    "chain_disagreement",
    "fit_glove_recalibration",
    "fit_merge_weights",
    "load_learned_merge",
    "merge_features",
]

LEARNED_MERGE_FORMAT = "handctl learned_merge v2"
MAX_CORRECTION_RAD = 0.5
N_CHAIN_FEATURES = 3 * FINGER_CHAINS.shape[0] * 3
"""Width of :func:`chain_disagreement`: 3 joints past the base, 5 fingers, 3 coordinates."""
_CHAIN_UNIT_M = 0.1
"""Chain offsets enter the merge in decimetres, near the angles' scale (fitting is unscaled)."""
_N_GLOVE_FEATURES = N_ANGLES + 1
N_MERGE_FEATURES = 4 * N_ANGLES + N_CHAIN_FEATURES
"""Rows of :attr:`LearnedMerge.merge_weights`: the angle features, then the chain block."""
_SHIPPED = "learned_merge.json"
DEFAULT_LEARNED_MERGE = Path(__file__).resolve().parent / "error_models" / _SHIPPED
"""The shipped file (its manifest lies beside it, :func:`handctl.provenance.manifest_path`)."""
_EPS_RAD = 0.01


def _angles(x: ArrayLike, name: str) -> FloatArray:
    """``x`` as float64 of shape (..., 21); non-finite values allowed (the callers decide)."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be numeric angles") from None
    if arr.ndim < 1 or arr.shape[-1] != N_ANGLES:
        raise ShapeError(f"{name} must have shape (..., {N_ANGLES}), got {arr.shape}")
    return arr


def _glove_features(g: FloatArray) -> FloatArray:
    return np.concatenate([g, np.ones((g.shape[0], 1))], axis=1)


def merge_features(glove: ArrayLike, depth: ArrayLike, alpha_angle: ArrayLike) -> FloatArray:
    """The merge's features (module docstring), gated by each angle's confidence.

    Parameters
    ----------
    glove : array_like, shape (N, 21), rad
        Recalibrated glove angles, finite.
    depth : array_like, shape (N, 21), rad
        Depth angles; non-finite entries count only where their confidence is 0.
    alpha_angle : array_like, shape (N, 21)
        Per-angle confidence in [0, 1].

    Returns
    -------
    ndarray, shape (N, 84)
        ``[a wrap(d - g), a, a g, a^2 d]``, zero for every angle with ``a = 0``.
    """
    g = _angles(glove, "glove")
    d = _angles(depth, "depth")
    a = check_shape(alpha_angle, (N_ANGLES,), "alpha_angle")
    if g.ndim != 2 or d.shape != g.shape or a.shape != g.shape:
        raise ShapeError(
            f"glove, depth and alpha_angle must share a shape (N, {N_ANGLES}), got "
            f"{g.shape}, {d.shape}, {a.shape}"
        )
    if np.any((a < 0.0) | (a > 1.0)):
        raise ValueError("alpha_angle must lie in [0, 1]")
    if not np.isfinite(g).all():
        raise ShapeError("glove angles must be finite")
    if not np.isfinite(d[a > 0]).all():
        raise ShapeError("depth angles must be finite where their confidence is above 0")
    d = np.where(a > 0, d, 0.0)
    return np.concatenate([a * wrap_angle(d - g), a, a * g, a * a * d], axis=1)


def chain_disagreement(
    depth_H: ArrayLike, glove_H: ArrayLike, alpha_joint: ArrayLike
) -> FloatArray:
    """Where each depth finger joint lies against the glove's, relative to its finger's base.

    Per finger (thumb first) and chain joint k (j1, j2, tip):
    ``min(α_k, α_base) * ((d_k - d_base) - (g_k - g_base))`` in decimetres.

    Parameters
    ----------
    depth_H : array_like, shape (N, 23, 3), m
        Depth joints in the merged hand frame H; non-finite joints count only where their α is 0.
    glove_H : array_like, shape (N, 23, 3), m
        The recalibrated glove's joints (forward kinematics) in H, finite.
    alpha_joint : array_like, shape (N, 23)
        Per-joint confidence in [0, 1] as the merge uses it (0 on ambiguous fingers).

    Returns
    -------
    ndarray, shape (N, 45)
        Finger-major, then joint, then x, y, z; zero wherever the joint or its base has α = 0.
    """
    d = np.asarray(depth_H, dtype=np.float64)
    g = np.asarray(glove_H, dtype=np.float64)
    a = np.asarray(alpha_joint, dtype=np.float64)
    n = d.shape[0] if d.ndim == 3 else -1
    if d.shape != (n, N_JOINTS, 3) or g.shape != d.shape or a.shape != (n, N_JOINTS):
        raise ShapeError(
            f"depth_H and glove_H must have shape (N, {N_JOINTS}, 3) and alpha_joint (N, "
            f"{N_JOINTS}), got {d.shape}, {g.shape}, {a.shape}"
        )
    if np.any((a < 0.0) | (a > 1.0)):
        raise ValueError("alpha_joint must lie in [0, 1]")
    if not np.isfinite(g).all():
        raise ShapeError("glove joints must be finite")
    if not np.isfinite(d[a > 0]).all():
        raise ShapeError("depth joints must be finite where their confidence is above 0")
    base, chain = FINGER_CHAINS[:, :1], FINGER_CHAINS[:, 1:]
    gate = np.minimum(a[:, chain], a[:, base])[..., None]  # (N, 5, 3, 1)
    off = (d[:, chain] - d[:, base]) - (g[:, chain] - g[:, base])
    # A missing joint (NaN, α 0) makes its offsets NaN; the gate's where drops them.
    return np.where(gate > 0, gate * off / _CHAIN_UNIT_M, 0.0).reshape(n, N_CHAIN_FEATURES)


def _features(g: ArrayLike, d: ArrayLike, a: ArrayLike, chain: ArrayLike) -> FloatArray:
    angle = merge_features(g, d, a)
    c = np.asarray(chain, dtype=np.float64)
    if c.shape != (angle.shape[0], N_CHAIN_FEATURES) or not np.isfinite(c).all():
        raise ShapeError(
            f"chain must be finite with shape ({angle.shape[0]}, {N_CHAIN_FEATURES}), got {c.shape}"
        )
    return np.concatenate([angle, c], axis=1)


@dataclass(frozen=True, eq=False)
class LearnedMerge:
    """The fitted glove recalibration and merge (module docstring).

    Attributes
    ----------
    glove_weights : ndarray, shape (22, 21)
        ``A``: correction of the glove angles from ``[g, 1]``, rad per rad (last row rad).
    merge_weights : ndarray, shape (129, 21)
        ``M``: correction of the recalibrated glove angles from :func:`merge_features` and
        :func:`chain_disagreement`, side by side.
    glove_kinds : tuple of str
        Glove model kinds (``GloveModel.kind``) the recalibration was fitted on and applies to.
    alpha_reduction : {"min", "mean", "product"}
        How the joint α an angle depends on become its α.
    ambiguous_finger : {"glove", "alpha"}
        The local fusion's rule for an ambiguous finger the merge was fitted with
        (:class:`~handctl.fusion.local.LocalFusionParams`); the fusion applies it with this
        merge. Files without the key were fitted with ``"glove"``.
    provenance : dict
        Subjects, takes, frames, objective, revision.
    temporal : TemporalMergeParams, optional
        The memory across frames that goes with this merge (:mod:`handctl.fusion.temporal`:
        the correction smoothed over consecutive merged frames, a slow per-angle bias added to
        every pose); None (files without the key): each frame on its own.
    """

    glove_weights: FloatArray
    merge_weights: FloatArray
    glove_kinds: tuple[str, ...] = ("side",)
    alpha_reduction: Literal["min", "mean", "product"] = "min"
    ambiguous_finger: Literal["glove", "alpha"] = "glove"
    provenance: Mapping[str, Any] = field(default_factory=dict)
    temporal: TemporalMergeParams | None = None
    # The Merge protocol (handctl.fusion.merges): merge() reads the chain features.
    uses_chain: ClassVar[bool] = True

    def __post_init__(self) -> None:
        for name, want in (
            ("glove_weights", (_N_GLOVE_FEATURES, N_ANGLES)),
            ("merge_weights", (N_MERGE_FEATURES, N_ANGLES)),
        ):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if arr.shape != want or not np.isfinite(arr).all():
                raise ShapeError(f"{name} must be finite with shape {want}, got {arr.shape}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        kinds = tuple(self.glove_kinds)
        if not all(isinstance(k, str) and k for k in kinds):
            raise ShapeError(f"glove_kinds must be non-empty strings, got {self.glove_kinds!r}")
        object.__setattr__(self, "glove_kinds", kinds)
        if self.alpha_reduction not in ("min", "mean", "product"):
            raise ValueError(
                f"alpha_reduction must be 'min', 'mean' or 'product', got {self.alpha_reduction!r}"
            )
        if self.ambiguous_finger not in ("glove", "alpha"):
            raise ValueError(
                f"ambiguous_finger must be 'glove' or 'alpha', got {self.ambiguous_finger!r}"
            )
        if self.temporal is not None and not isinstance(self.temporal, TemporalMergeParams):
            raise TypeError(
                f"temporal must be TemporalMergeParams or None, got {type(self.temporal).__name__}"
            )

    def glove_input(self, model: Any) -> Any:
        """``model`` wrapped in a :class:`RecalibratedGlove` when this merge was fitted on its
        kind (:attr:`glove_kinds`), else ``model`` itself."""
        return RecalibratedGlove(model, self) if RecalibratedGlove.applies(model, self) else model

    def recalibrate_glove(self, glove: ArrayLike) -> FloatArray:
        """Recalibrated glove angles; rows with a non-finite angle stay as they are.

        Parameters
        ----------
        glove : array_like, shape (N, 21) or (21,), rad

        Returns
        -------
        ndarray, same shape, rad
        """
        g = _angles(glove, "glove")
        flat = g.reshape(-1, N_ANGLES)
        out = flat.copy()
        ok = np.isfinite(flat).all(axis=1)
        corr = _glove_features(flat[ok]) @ self.glove_weights
        out[ok] = flat[ok] + np.clip(corr, -MAX_CORRECTION_RAD, MAX_CORRECTION_RAD)
        return out.reshape(g.shape)

    def merge(
        self,
        glove: ArrayLike,
        depth: ArrayLike,
        alpha_angle: ArrayLike,
        chain: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Merged angles, and each angle's effective depth weight.

        Parameters
        ----------
        glove : array_like, shape (N, 21), rad
            Recalibrated glove angles (the fusion's glove input).
        depth : array_like, shape (N, 21), rad
            Depth angles.
        alpha_angle : array_like, shape (N, 21)
            Per-angle confidence in [0, 1].
        chain : array_like, shape (N, 45)
            :func:`chain_disagreement` of the same frames (required).

        Returns
        -------
        angles : ndarray, shape (N, 21), rad
        weight : ndarray, shape (N, 21)
            Where the merged angle lies between the glove's (0) and the depth angle (1),
            clipped to [0, 1]: the correction over the disagreement (0 where they agree to
            1e-6 rad or the angle has no confidence).
        """
        if chain is None:
            raise ValueError("a learned merge needs the chain features (chain_disagreement)")
        g = check_shape(glove, (N_ANGLES,), "glove")
        a = np.asarray(alpha_angle, dtype=np.float64)
        corr = _features(g, depth, a, chain) @ self.merge_weights
        corr = np.where(a > 0, np.clip(corr, -MAX_CORRECTION_RAD, MAX_CORRECTION_RAD), 0.0)
        # Checked above: depth is finite wherever a > 0.
        diff = np.where(a > 0, wrap_angle(np.where(a > 0, _angles(depth, "depth"), g) - g), 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(np.abs(diff) > 1e-6, corr / diff, 0.0)
        return g + corr, np.clip(w, 0.0, 1.0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record (``format``, weights, kinds, temporal settings, provenance)."""
        temporal = {} if self.temporal is None else {"temporal": self.temporal.to_dict()}
        return {
            "format": LEARNED_MERGE_FORMAT,
            "glove_kinds": list(self.glove_kinds),
            "alpha_reduction": self.alpha_reduction,
            "ambiguous_finger": self.ambiguous_finger,
            **temporal,
            "glove_weights": [[round(float(v), 7) for v in r] for r in self.glove_weights],
            "merge_weights": [[round(float(v), 7) for v in r] for r in self.merge_weights],
            "provenance": dict(self.provenance),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LearnedMerge:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ConfigError
            Another format, a missing key or bad values.
        """
        if data.get("format") != LEARNED_MERGE_FORMAT:
            raise ConfigError(
                f"not a learned merge (format {data.get('format')!r}, "
                f"expected {LEARNED_MERGE_FORMAT!r})"
            )
        temporal = data.get("temporal")
        try:
            return cls(
                temporal=None if temporal is None else TemporalMergeParams.from_dict(temporal),
                glove_weights=np.asarray(data["glove_weights"], dtype=np.float64),
                merge_weights=np.asarray(data["merge_weights"], dtype=np.float64),
                glove_kinds=tuple(data["glove_kinds"]),
                alpha_reduction=data["alpha_reduction"],
                ambiguous_finger=data.get("ambiguous_finger", "glove"),
                provenance=dict(data.get("provenance", {})),
            )
        except KeyError as exc:
            raise ConfigError(f"learned merge lacks the key {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:  # ShapeError is a ValueError
            raise ConfigError(f"learned merge: {exc}") from None

    def save(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON; returns the path."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        record = self.to_dict()
        rows = {k: record.pop(k) for k in ("glove_weights", "merge_weights")}
        text = json.dumps(record, indent=1)[:-2]
        for k, v in rows.items():
            # One row of weights a line: a readable diff when the merge is refitted.
            text += f',\n "{k}": [\n  ' + ",\n  ".join(json.dumps(r) for r in v) + "\n ]"
        p.write_text(text + "\n}\n")
        return p


class RecalibratedGlove:
    """A glove model whose angles pass through :meth:`LearnedMerge.recalibrate_glove`.

    Parameters
    ----------
    model : object
        A glove model with ``predict(readings) -> (N, 21)`` (and optionally ``kind``).
    merge : LearnedMerge
    """

    def __init__(self, model: Any, merge: LearnedMerge) -> None:
        if not hasattr(model, "predict"):
            raise ValueError("RecalibratedGlove needs a model with a predict(readings) method")
        self.model = model
        self.merge = merge

    def __repr__(self) -> str:
        return f"RecalibratedGlove({self.model!r})"

    def __getattr__(self, name: str) -> Any:
        # layout, kind, path, ... are the wrapped model's.
        if name in ("model", "merge"):
            raise AttributeError(name)
        return getattr(self.model, name)

    def predict(self, readings: Any, **kwargs: Any) -> FloatArray:
        """Recalibrated H_G angles (N, 21) rad for raw readings (N, C); see the model's."""
        return self.merge.recalibrate_glove(self.model.predict(readings, **kwargs))

    @staticmethod
    def applies(model: Any, merge: LearnedMerge | None) -> bool:
        """Whether ``merge`` recalibrates this model (its ``kind`` is one it was fitted on)."""
        return merge is not None and getattr(model, "kind", None) in merge.glove_kinds


def _lad(X: FloatArray, Y: FloatArray, ridge: float, mean_weight: float = 0.0) -> FloatArray:
    """Smoothed least absolute deviations with a ridge term, from the least-squares solution.

    With ``mean_weight`` w > 0 each row's loss also counts ``w * k * |mean(r)|`` (k the number
    of columns, r the row's residuals): the deviation of the row's mean, weighted like one more
    set of k residuals at w = 1.
    """
    from scipy.optimize import minimize

    n, p = X.shape
    W0 = np.linalg.solve(X.T @ X + ridge * np.eye(p), X.T @ Y)
    shape = W0.shape

    def loss(w: FloatArray) -> tuple[float, FloatArray]:
        W = w.reshape(shape)
        r = X @ W - Y
        s = np.sqrt(r * r + _EPS_RAD**2)
        m = r.mean(axis=1)
        sm = np.sqrt(m * m + _EPS_RAD**2)
        f = (s.sum() + mean_weight * shape[1] * sm.sum()) / n + ridge / n * float((W * W).sum())
        dr = r / s + mean_weight * (m / sm)[:, None]
        grad = X.T @ dr / n + 2.0 * ridge / n * W
        return float(f), grad.ravel()

    res = minimize(loss, W0.ravel(), jac=True, method="L-BFGS-B", options={"maxiter": 500})
    return np.asarray(res.x).reshape(shape)


def _check_weights(ridge: float, mean_weight: float) -> None:
    if not ridge > 0:
        raise ValueError(f"ridge must be > 0, got {ridge}")
    if not mean_weight >= 0:
        raise ValueError(f"mean_weight must be >= 0, got {mean_weight}")


def _fit_rows(*arrays: ArrayLike, names: Sequence[str]) -> list[FloatArray]:
    out = [_angles(x, n) for x, n in zip(arrays, names, strict=True)]
    if not (out[0].ndim == 2 and all(x.shape == out[0].shape for x in out)):
        raise ShapeError(
            f"{', '.join(names)} must share a shape (N, {N_ANGLES}), got "
            f"{', '.join(str(x.shape) for x in out)}"
        )
    return out


def fit_glove_recalibration(
    glove: ArrayLike, truth: ArrayLike, ridge: float = 1.0, mean_weight: float = 0.0
) -> FloatArray:
    """The recalibration ``A`` (22, 21) from training subjects' glove angles and truth.

    Parameters
    ----------
    glove : array_like, shape (N, 21), rad
        The glove model's angles; rows with a non-finite angle (here or in truth) are skipped.
    truth : array_like, shape (N, 21), rad
    ridge : float
        Ridge weight, > 0.
    mean_weight : float
        Weight, >= 0, of the frame's mean-angle deviation, as in :func:`fit_merge_weights`.

    Returns
    -------
    ndarray, shape (22, 21)

    Raises
    ------
    ShapeError
        Mismatched shapes, or too few usable frames.
    ValueError
        A ridge <= 0 or a negative ``mean_weight``.
    """
    g, t = _fit_rows(glove, truth, names=("glove", "truth"))
    _check_weights(ridge, mean_weight)
    rows = np.isfinite(g).all(axis=1) & np.isfinite(t).all(axis=1)
    if rows.sum() <= 2 * _N_GLOVE_FEATURES:
        raise ShapeError(f"{int(rows.sum())} usable frames; the recalibration needs more")
    return _lad(_glove_features(g[rows]), t[rows] - g[rows], ridge, mean_weight)


def fit_merge_weights(
    glove: ArrayLike,
    depth: ArrayLike,
    truth: ArrayLike,
    alpha_angle: ArrayLike,
    chain: ArrayLike,
    ridge: float = 1.0,
    mean_weight: float = 0.0,
) -> FloatArray:
    """The merge ``M`` (129, 21) from training subjects' merged frames.

    Parameters
    ----------
    glove : array_like, shape (N, 21), rad
        Recalibrated glove angles (:meth:`LearnedMerge.recalibrate_glove`), finite.
    depth : array_like, shape (N, 21), rad
        The local fusion's depth angles at those frames.
    truth : array_like, shape (N, 21), rad
    alpha_angle : array_like, shape (N, 21)
        Per-angle confidence as the local fusion gives it to the merge.
    chain : array_like, shape (N, 45)
        :func:`chain_disagreement` as the local fusion gives it to the merge.
    ridge : float
        Ridge weight, > 0.
    mean_weight : float
        Weight, >= 0, of the frame's mean-angle deviation (the Table 4 metric) beside the sum of
        its angles' absolute errors: each frame's loss is ``sum_j |e_j| + mean_weight * 21 *
        |mean_j e_j|``. With skewed, correlated errors, a fit of each angle's median alone
        leaves the mean angle off by what the medians miss of the mean.

    Returns
    -------
    ndarray, shape (129, 21)

    Raises
    ------
    ShapeError
        Mismatched shapes, bad values (as :func:`merge_features`), or too few frames.
    ValueError
        A ridge <= 0 or a negative ``mean_weight``.
    """
    g, _, t, _ = _fit_rows(
        glove, depth, truth, alpha_angle, names=("glove", "depth", "truth", "alpha_angle")
    )
    _check_weights(ridge, mean_weight)
    if not np.isfinite(t).all():
        raise ShapeError("truth must be finite")
    X = _features(g, depth, alpha_angle, chain)
    if X.shape[0] <= 2 * N_MERGE_FEATURES:
        raise ShapeError(f"{X.shape[0]} frames; the merge needs more")
    return _lad(X, t - g, ridge, mean_weight)


def load_learned_merge(path: str | Path | None = None) -> LearnedMerge:
    """The learned merge in ``path``, or the shipped one.

    Raises
    ------
    ConfigError
        An unreadable file or one that is not a learned merge.
    """
    if path is None:
        return _shipped()
    return _read(path)


@functools.cache
def _shipped() -> LearnedMerge:
    return _read(None)


def _read(path: str | Path | None) -> LearnedMerge:
    where = str(path) if path is not None else f"shipped {_SHIPPED}"
    if path is None:
        text = resources.files("handctl.fusion").joinpath("error_models", _SHIPPED).read_text()
        data = parse_json(text, what=f"the learned merge {where}")
    else:
        data = load_json_file(path, what="learned merge")
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: not a learned merge (a JSON object is expected)")
    try:
        return LearnedMerge.from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None
