"""Per-angle error models of the depth and glove hand angles, and their minimum-variance merge.

The paper merges each joint angle as ``theta = alpha theta_depth + (1 - alpha) theta_glove``
(Sec. 4.3): a confident depth angle is trusted almost fully. That is right when a confident depth
angle is better than the glove's, and wrong when it is not: the shipped depth network's angles
are about 2.5 times worse than a personalised glove's even where α is high (the distal flexions
most, being one short bone's direction), and the personalised glove, trained on the user's own
depth poses, shares part of the depth pose's error. Weighting by α then cannot beat the glove.

An :class:`AngleErrorModel` holds, per angle k and per bin b of the angle's confidence
(:func:`handctl.fusion.local.angle_alpha` of the joints the angle depends on), the statistics of
both sources' errors against truth: variances ``v_g``, ``v_d``, their covariance ``c``, means,
frame counts, and the depth weight

``w = clip((v_g - c) / (v_g + v_d - 2 c), 0, 1)``,

the minimum-variance (best linear unbiased) combination of two correlated estimates of one
quantity. The merged angle is ``theta_glove + w(alpha) wrap(theta_depth - theta_glove)``, where
``w(alpha)`` interpolates the bins' weights linearly between the bin centres and is 0 at α = 0 (a
joint with no confidence contributes nothing, the paper's α = 0 limit). Optionally the sources'
relative mean error per bin is removed from the difference first (``use_bias``):
``theta_glove + w (wrap(theta_depth - theta_glove) - (mu_d - mu_g))``.

Where the statistics come from (the no-leak rule): they are fitted with :func:`fit_error_model`
on *training* subjects only (the ``train-NNNN`` users the depth network and the base glove model
were trained on), taking each user through the same pipeline as a new user (calibration take,
glove personalised on depth labels, separate test take); truth of a user being fused is never
read. The shipped table is ``error_models/default.json`` (:func:`load_error_model`), fitted by
``handctl fit error-model`` (:mod:`handctl.fitting.error_model`); its manifest
(``default.manifest.json``) names the users, the command and what it was fitted through.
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

from handctl.body.hand import ANGLE_NAMES, N_ANGLES
from handctl.checkpoint import parse_json
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.checks import FloatArray, check_shape
from handctl.geometry.rotations import wrap_angle

__all__ = [
    "DEFAULT_ALPHA_EDGES",
    "DEFAULT_ERROR_MODEL",
    "ERROR_MODEL_FORMAT",
    "AngleErrorModel",
    "fit_error_model",
    "load_error_model",
    "min_variance_weight",
]

ERROR_MODEL_FORMAT = "handctl angle_error_model v1"
DEFAULT_ALPHA_EDGES: tuple[float, ...] = (0.0, 0.3, 0.6, 0.75, 0.85, 0.9, 0.95, 1.0)
"""Bin edges over the per-angle α; the shipped depth network's α sits mostly below 0.3 or above
0.8, so the bins are fine there."""
_SHIPPED = "default.json"
DEFAULT_ERROR_MODEL = Path(__file__).resolve().parent / "error_models" / _SHIPPED
"""The shipped file (its manifest lies beside it, :func:`handctl.provenance.manifest_path`)."""
# A bin with this many frames has its weight half its own, half the pooled one.
_PRIOR_FRAMES = 50.0


def min_variance_weight(var_glove: ArrayLike, var_depth: ArrayLike, cov: ArrayLike) -> FloatArray:
    """Weight of the depth estimate in the minimum-variance combination of two estimates.

    ``w = (v_g - c) / (v_g + v_d - 2 c)`` minimises the variance of ``(1 - w) e_g + w e_d``
    for errors with variances ``v_g``, ``v_d`` and covariance ``c``; clipped to [0, 1] (a
    negative weight would extrapolate beyond the glove, which a table fitted on other users
    should not be trusted to do). Equal errors (``v_g + v_d - 2 c = 0``) give 0.5.

    Parameters
    ----------
    var_glove, var_depth : array_like, rad^2
        Error variances (any broadcastable shapes), >= 0.
    cov : array_like, rad^2
        Error covariance.

    Returns
    -------
    ndarray
        Depth weights in [0, 1].
    """
    vg = np.asarray(var_glove, dtype=np.float64)
    vd = np.asarray(var_depth, dtype=np.float64)
    c = np.asarray(cov, dtype=np.float64)
    den = vg + vd - 2.0 * c
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(den > 1e-12, (vg - c) / den, 0.5)
    return np.clip(w, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class AngleErrorModel:
    """Error statistics of the depth and glove angles per angle and confidence bin.

    Attributes
    ----------
    alpha_edges : ndarray, shape (B + 1,)
        Increasing bin edges over the per-angle α, from 0 to 1.
    alpha_reduction : {"min", "mean", "product"}
        How the joint α an angle depends on become its α (as in
        :func:`handctl.fusion.local.angle_alpha`).
    glove_var, depth_var, cov : ndarray, shape (21, B), rad^2
        Error variances and covariance of glove and depth angles in each bin.
    glove_bias, depth_bias : ndarray, shape (21, B), rad
        Mean errors (estimate minus truth).
    counts : ndarray, shape (21, B)
        Frames the statistics of each bin come from.
    weight : ndarray, shape (21, B)
        Depth weight of each bin, in [0, 1] (:func:`min_variance_weight` unless fitted with
        another objective).
    use_bias : bool
        Whether :meth:`merge` removes the sources' relative mean error (``depth_bias -
        glove_bias``) from their difference.
    provenance : dict
        Where the statistics come from (subjects, takes, objective, revision).
    ambiguous_finger : {"glove", "alpha"}
        The rule for a finger the confidence rules mark ambiguous
        (:class:`~handctl.fusion.merges.Merge`; not stored in the file: ``"glove"``, the
        paper's, unless set).
    """

    alpha_edges: FloatArray
    alpha_reduction: Literal["min", "mean", "product"]
    glove_var: FloatArray
    depth_var: FloatArray
    cov: FloatArray
    glove_bias: FloatArray
    depth_bias: FloatArray
    counts: FloatArray
    weight: FloatArray
    use_bias: bool = False
    provenance: Mapping[str, Any] = field(default_factory=dict)
    ambiguous_finger: Literal["glove", "alpha"] = "glove"
    # The Merge protocol (handctl.fusion.merges): no chain features, no memory across frames.
    uses_chain: ClassVar[bool] = False
    temporal: ClassVar[None] = None

    def __post_init__(self) -> None:
        edges = np.asarray(self.alpha_edges, dtype=np.float64)
        if (
            edges.ndim != 1
            or edges.size < 2
            or not np.all(np.diff(edges) > 0)
            or edges[0] != 0.0
            or edges[-1] != 1.0
        ):
            raise ValueError("alpha_edges must increase strictly from 0 to 1")
        n_bins = edges.size - 1
        for name in (
            "glove_var",
            "depth_var",
            "cov",
            "glove_bias",
            "depth_bias",
            "counts",
            "weight",
        ):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != (N_ANGLES, n_bins) or not np.isfinite(arr).all():
                raise ShapeError(
                    f"{name} must be finite with shape ({N_ANGLES}, {n_bins}), got {arr.shape}"
                )
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        edges.setflags(write=False)
        object.__setattr__(self, "alpha_edges", edges)
        if self.alpha_reduction not in ("min", "mean", "product"):
            raise ValueError(
                f"alpha_reduction must be 'min', 'mean' or 'product', got {self.alpha_reduction!r}"
            )
        if self.ambiguous_finger not in ("glove", "alpha"):
            raise ValueError(
                f"ambiguous_finger must be 'glove' or 'alpha', got {self.ambiguous_finger!r}"
            )
        if np.any((self.weight < 0.0) | (self.weight > 1.0)):
            raise ValueError("weight must lie in [0, 1]")
        if np.any(self.glove_var < 0.0) or np.any(self.depth_var < 0.0):
            raise ValueError("variances must be >= 0")

    @property
    def n_bins(self) -> int:
        """Number of α bins."""
        return int(self.alpha_edges.size - 1)

    def depth_weight(self, alpha_angle: ArrayLike) -> FloatArray:
        """Depth weight of each angle at its confidence.

        Linear in α between knots at (0, 0) and at the bin centres (the bins' weights), held
        beyond the last centre: 0 at α = 0 exactly.

        Parameters
        ----------
        alpha_angle : array_like, shape (..., 21)
            Per-angle α in [0, 1].

        Returns
        -------
        ndarray, shape (..., 21)
            Weights in [0, 1].
        """
        a = check_shape(alpha_angle, (N_ANGLES,), "alpha_angle")
        if np.any((a < 0.0) | (a > 1.0)):
            raise ValueError("alpha_angle must lie in [0, 1]")
        # Knots at (0, 0) and at the bin centres: an angle whose joints have no confidence is
        # the glove's; beyond the last centre the weight is held.
        xs = np.concatenate(([0.0], 0.5 * (self.alpha_edges[:-1] + self.alpha_edges[1:])))
        ys = np.concatenate((np.zeros((N_ANGLES, 1)), self.weight), axis=1)
        x = np.minimum(a, xs[-1])
        i = np.clip(np.searchsorted(xs, x, side="right"), 1, xs.size - 1)
        t = (x - xs[i - 1]) / (xs[i] - xs[i - 1])
        cols = np.arange(N_ANGLES)
        return ys[cols, i - 1] + t * (ys[cols, i] - ys[cols, i - 1])

    def merge(
        self,
        glove: ArrayLike,
        depth: ArrayLike,
        alpha_angle: ArrayLike,
        chain: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Merged angles and the depth weights used (``chain`` is not read).

        Parameters
        ----------
        glove : array_like, shape (N, 21), rad
            Glove angles.
        depth : array_like, shape (N, 21), rad
            Depth angles (finite).
        alpha_angle : array_like, shape (N, 21)
            Per-angle confidence in [0, 1].

        Returns
        -------
        angles : ndarray, shape (N, 21), rad
        weight : ndarray, shape (N, 21)
            Weight of the depth angle, in [0, 1].
        """
        g = check_shape(glove, (N_ANGLES,), "glove")
        d = check_shape(depth, (N_ANGLES,), "depth")
        if g.shape != d.shape:
            raise ShapeError(f"glove and depth must have one shape, got {g.shape}, {d.shape}")
        w = self.depth_weight(alpha_angle)
        if w.shape != g.shape:
            raise ShapeError(f"alpha_angle must have shape {g.shape}, got {w.shape}")
        diff = wrap_angle(d - g)
        if self.use_bias:
            # Only the sources' relative bias is removed, through the weighted difference, so
            # that a weight of 0 still gives the glove angle itself (the α = 0 limit).
            b = self._bin(alpha_angle)
            rows = np.arange(N_ANGLES)
            diff = diff - (self.depth_bias[rows, b] - self.glove_bias[rows, b])
        return g + w * diff, w

    def glove_input(self, model: Any) -> Any:
        """``model`` itself (the error model takes the glove as it comes)."""
        return model

    def _bin(self, alpha_angle: ArrayLike) -> np.ndarray:
        a = np.asarray(alpha_angle, dtype=np.float64)
        return np.clip(np.searchsorted(self.alpha_edges, a, side="right") - 1, 0, self.n_bins - 1)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (see :meth:`from_dict`)."""

        def rows(x: FloatArray) -> list[list[float]]:
            return [[round(float(v), 6) for v in r] for r in x]

        return {
            "format": ERROR_MODEL_FORMAT,
            "angle_names": list(ANGLE_NAMES),
            "units": {"var": "rad^2", "bias": "rad", "weight": "depth weight in [0, 1]"},
            "alpha_edges": [float(e) for e in self.alpha_edges],
            "alpha_reduction": self.alpha_reduction,
            "use_bias": bool(self.use_bias),
            "glove_var": rows(self.glove_var),
            "depth_var": rows(self.depth_var),
            "cov": rows(self.cov),
            "glove_bias": rows(self.glove_bias),
            "depth_bias": rows(self.depth_bias),
            "counts": rows(self.counts),
            "weight": rows(self.weight),
            "provenance": dict(self.provenance),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> AngleErrorModel:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ConfigError
            Not an error model of this format, or for other angles, or tables of the wrong
            shape or with bad values.
        """
        if data.get("format") != ERROR_MODEL_FORMAT:
            raise ConfigError(f"not a {ERROR_MODEL_FORMAT!r} table (format {data.get('format')!r})")
        if list(data.get("angle_names", [])) != list(ANGLE_NAMES):
            raise ConfigError("error model angle_names differ from handctl.body.ANGLE_NAMES")
        try:
            return cls(
                alpha_edges=np.asarray(data["alpha_edges"], dtype=np.float64),
                alpha_reduction=data["alpha_reduction"],
                glove_var=np.asarray(data["glove_var"], dtype=np.float64),
                depth_var=np.asarray(data["depth_var"], dtype=np.float64),
                cov=np.asarray(data["cov"], dtype=np.float64),
                glove_bias=np.asarray(data["glove_bias"], dtype=np.float64),
                depth_bias=np.asarray(data["depth_bias"], dtype=np.float64),
                counts=np.asarray(data["counts"], dtype=np.float64),
                weight=np.asarray(data["weight"], dtype=np.float64),
                use_bias=bool(data.get("use_bias", False)),
                provenance=dict(data.get("provenance", {})),
            )
        except KeyError as exc:
            raise ConfigError(f"error model lacks {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:  # ShapeError too: a file's tables, not a bug
            raise ConfigError(f"error model tables are malformed: {exc}") from None

    def save(self, path: str | Path) -> Path:
        """Write the model as JSON; returns the path."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")
        return p


def load_error_model(path: str | Path | None = None) -> AngleErrorModel:
    """Load an error model; the shipped one (fitted on training subjects) when ``path`` is None.

    The shipped table is read once per process (models are immutable).

    Raises
    ------
    ConfigError
        Missing or unreadable file, or not an error model.
    """
    if path is None:
        return _shipped_model()
    return _read_model(path)


@functools.lru_cache(maxsize=1)
def _shipped_model() -> AngleErrorModel:
    return _read_model(None)


def _read_model(path: str | Path | None) -> AngleErrorModel:
    try:
        if path is None:
            text = (
                resources.files("handctl.fusion")
                .joinpath("error_models", _SHIPPED)
                .read_text(encoding="utf-8")
            )
            where = f"handctl/fusion/error_models/{_SHIPPED}"
        else:
            text = Path(path).read_bytes()
            where = str(path)
        data = parse_json(text, what=f"error model {where}")
    except OSError as exc:
        raise ConfigError(f"cannot read error model {path or _SHIPPED}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{where} does not hold a JSON object")
    return AngleErrorModel.from_dict(data)


def _binned_stats(
    eg: FloatArray, ed: FloatArray, b: np.ndarray, n_bins: int
) -> dict[str, FloatArray]:
    """Per (angle, bin) counts, means, variances and covariance; eg, ed, b are (N, 21)."""
    cell = (np.arange(N_ANGLES) * n_bins + b).ravel()
    size = N_ANGLES * n_bins

    def total(x: FloatArray) -> FloatArray:
        return np.bincount(cell, weights=x.ravel(), minlength=size).reshape(N_ANGLES, n_bins)

    n = np.bincount(cell, minlength=size).reshape(N_ANGLES, n_bins).astype(np.float64)
    safe = np.maximum(n, 1.0)
    mg, md = total(eg) / safe, total(ed) / safe
    # E[x y] - E[x] E[y], on centred-per-angle data to keep the subtraction well conditioned.
    cg, cd = eg - eg.mean(axis=0), ed - ed.mean(axis=0)
    mcg, mcd = total(cg) / safe, total(cd) / safe
    return {
        "n": n,
        "mg": mg,
        "md": md,
        "vg": np.maximum(total(cg * cg) / safe - mcg**2, 0.0),
        "vd": np.maximum(total(cd * cd) / safe - mcd**2, 0.0),
        "c": total(cg * cd) / safe - mcg * mcd,
    }


def _absolute_weights(
    eg: FloatArray, ed: FloatArray, b: np.ndarray, n_bins: int
) -> tuple[FloatArray, FloatArray]:
    """Per (angle, bin) and per angle pooled: the weight on a 0.01 grid minimising the MAE."""
    grid = np.linspace(0.0, 1.0, 101)
    w_bin = np.zeros((N_ANGLES, n_bins))
    w_all = np.zeros((N_ANGLES, 1))

    def best(g: FloatArray, d: FloatArray) -> float:
        cost = np.mean(np.abs(g[:, None] + grid * (d - g)[:, None]), axis=0)
        return float(grid[np.argmin(cost)])

    for k in range(N_ANGLES):
        w_all[k, 0] = best(eg[:, k], ed[:, k])
        for j in range(n_bins):
            sel = b[:, k] == j
            w_bin[k, j] = best(eg[sel, k], ed[sel, k]) if sel.any() else w_all[k, 0]
    return w_bin, w_all


def fit_error_model(
    glove: ArrayLike,
    depth: ArrayLike,
    truth: ArrayLike,
    alpha_angle: ArrayLike,
    *,
    alpha_edges: Sequence[float] = DEFAULT_ALPHA_EDGES,
    alpha_reduction: Literal["min", "mean", "product"] = "mean",
    objective: Literal["variance", "absolute"] = "variance",
    use_bias: bool = False,
    provenance: Mapping[str, Any] | None = None,
) -> AngleErrorModel:
    """Fit the error statistics on training frames (never on a user being evaluated).

    A bin with few frames has its weight pulled towards the weight of the angle's statistics
    over all bins (a count-weighted blend with a prior of 50 frames), so that a sparse bin does
    not get an extreme weight; an empty bin stores the pooled statistics.

    Parameters
    ----------
    glove, depth, truth : array_like, shape (N, 21), rad
        Glove angles, depth angles (as the local fusion measures them) and reference angles of
        frames in which both sources were merged; rows with a non-finite value are skipped.
    alpha_angle : array_like, shape (N, 21)
        Per-angle confidence of those frames, in [0, 1], reduced by ``alpha_reduction``.
    alpha_edges : sequence of float
        Bin edges from 0 to 1.
    alpha_reduction : {"min", "mean", "product"}
        The reduction ``alpha_angle`` was computed with (stored, so that the fusion reduces the
        same way).
    objective : {"variance", "absolute"}
        ``"variance"``: :func:`min_variance_weight` of each bin's statistics. ``"absolute"``:
        the weight in [0, 1] minimising the bin's mean absolute error of the merge (on a grid of
        0.01), for heavy-tailed errors.
    use_bias : bool
        Store ``use_bias`` (the means are always fitted).
    provenance : mapping, optional
        Stored with the model.

    Returns
    -------
    AngleErrorModel

    Raises
    ------
    ShapeError
        Mismatched shapes or no usable frame.
    ValueError
        α outside [0, 1] or an unknown objective.
    """
    g = check_shape(glove, (N_ANGLES,), "glove").reshape(-1, N_ANGLES)
    d = np.asarray(depth, dtype=np.float64).reshape(-1, N_ANGLES)
    t = check_shape(truth, (N_ANGLES,), "truth").reshape(-1, N_ANGLES)
    a = np.asarray(alpha_angle, dtype=np.float64).reshape(-1, N_ANGLES)
    if not (g.shape == d.shape == t.shape == a.shape):
        raise ShapeError(
            f"glove, depth, truth and alpha_angle must have one shape (N, 21), got "
            f"{g.shape}, {d.shape}, {t.shape}, {a.shape}"
        )
    keep = np.isfinite(d).all(axis=1) & np.isfinite(a).all(axis=1)
    if not keep.any():
        raise ShapeError("no frame with finite depth angles and α to fit an error model on")
    g, d, t, a = g[keep], d[keep], t[keep], a[keep]
    if np.any((a < 0.0) | (a > 1.0)):
        raise ValueError("alpha_angle must lie in [0, 1]")
    if objective not in ("variance", "absolute"):
        raise ValueError(f"objective must be 'variance' or 'absolute', got {objective!r}")
    edges = np.asarray(alpha_edges, dtype=np.float64)
    n_bins = edges.size - 1
    eg, ed = wrap_angle(g - t), wrap_angle(d - t)
    b = np.clip(np.searchsorted(edges, a, side="right") - 1, 0, max(n_bins - 1, 0))
    s = _binned_stats(eg, ed, b, n_bins)
    pooled = _binned_stats(eg, ed, np.zeros_like(b), 1)
    # An empty bin takes the angle's pooled statistics; a sparse one's weight is pulled towards
    # the pooled weight (lam = n / (n + prior)). The statistics themselves are not blended: the
    # bins differ by an order of magnitude in depth variance.
    empty = s["n"] == 0
    stats = {k: np.where(empty, pooled[k], s[k]) for k in ("mg", "md", "vg", "vd", "c")}
    lam = s["n"] / (s["n"] + _PRIOR_FRAMES)
    if objective == "variance":
        w_bin = min_variance_weight(stats["vg"], stats["vd"], stats["c"])
        w_all = min_variance_weight(pooled["vg"], pooled["vd"], pooled["c"])
    else:
        w_bin, w_all = _absolute_weights(eg, ed, b, n_bins)
    weight = lam * w_bin + (1.0 - lam) * w_all
    prov = dict(provenance or {})
    prov.setdefault("objective", objective)
    prov.setdefault("frames", int(g.shape[0]))
    return AngleErrorModel(
        alpha_edges=edges,
        alpha_reduction=alpha_reduction,
        glove_var=stats["vg"],
        depth_var=stats["vd"],
        cov=stats["c"],
        glove_bias=stats["mg"],
        depth_bias=stats["md"],
        counts=s["n"],
        weight=weight,
        use_bias=use_bias,
        provenance=prov,
    )
