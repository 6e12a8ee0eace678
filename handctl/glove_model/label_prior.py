"""How hands move and how the depth labels err: the posterior mean of a frame's depth labels.

A depth label's angle is one bone's direction relative to the next, from joints the network
places to within about a centimetre, so the short distal bones give poor angles (the DIP and IP
flexions err by 0.2-0.3 rad, the thumb's axial rotation by 0.25-0.3 rad) while the MCP and PIP
flexions are good to 0.05-0.1 rad. Hands do not move their joints independently: a DIP follows
its PIP, neighbouring fingers flex together, the thumb's rotation hardly changes. A
:class:`LabelPrior` holds that as a Gaussian over the 21 true angles (``mean``, ``cov``) and the
depth labels' error as another (``bias``, ``noise``), so the labels of one frame, ``z`` on the
set ``v`` of its confident angles, become the posterior mean

``a = mean + cov[:, v] (cov[v, v] + noise[v, v])^-1 (z - bias[v] - mean[v])``,

which keeps what the good angles say and pulls the poor ones towards what the good ones imply.
On held-out users this takes the labels' error from 0.12-0.14 rad to 0.09-0.10 rad, and the
personalised glove models with them.

Where the statistics come from (the no-leak rule): :func:`fit_label_prior` is fitted on
*training* subjects only (``train-NNNN``, whose truth a lab capture would give), from their depth
tracks and true angles; the truth of a user being personalised is never read. The shipped prior
is ``weights/label_prior.json`` (:func:`load_label_prior`), fitted by ``handctl fit
label-prior`` (:mod:`handctl.fitting.label_prior`); its manifest (``label_prior.manifest.json``)
names the users, the command and the depth weights it was fitted through.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from handctl.body.hand import ANGLE_NAMES, N_ANGLES
from handctl.errors import ConfigError, ShapeError
from handctl.geometry.checks import FloatArray

__all__ = [
    "DEFAULT_LABEL_PRIOR",
    "LABEL_PRIOR_FORMAT",
    "LabelPrior",
    "fit_label_prior",
    "load_label_prior",
]

LABEL_PRIOR_FORMAT = "handctl label_prior v1"
DEFAULT_LABEL_PRIOR = Path(__file__).resolve().parent / "weights" / "label_prior.json"
_MIN_PAIRS = 50  # frames in which two angles are both labels, for their error covariance
_MIN_EIG = 1e-6  # rad², floor of the covariances' eigenvalues (a fitted one may be singular)


def _matrix(value: ArrayLike, name: str) -> FloatArray:
    m = np.asarray(value, dtype=np.float64)
    if m.shape != (N_ANGLES, N_ANGLES):
        raise ShapeError(f"LabelPrior.{name} must have shape (21, 21), got {m.shape}")
    if not np.isfinite(m).all() or not np.allclose(m, m.T, atol=1e-9):
        raise ShapeError(f"LabelPrior.{name} must be a finite symmetric matrix")
    if np.linalg.eigvalsh(m).min() <= 0.0:
        raise ValueError(f"LabelPrior.{name} must be positive definite")
    return m


def _vector(value: ArrayLike, name: str) -> FloatArray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (N_ANGLES,) or not np.isfinite(v).all():
        raise ShapeError(f"LabelPrior.{name} must be 21 finite values, got shape {v.shape}")
    return v


@dataclass(frozen=True)
class LabelPrior:
    """Gaussian prior over the 21 true angles and the depth labels' error.

    Attributes
    ----------
    mean : ndarray, shape (21,), rad
        Mean true angle (:data:`handctl.body.hand.ANGLE_NAMES` order).
    cov : ndarray, shape (21, 21), rad²
        Covariance of the true angles.
    bias : ndarray, shape (21,), rad
        Mean error of a depth label (label - truth).
    noise : ndarray, shape (21, 21), rad²
        Covariance of the depth labels' error about ``bias``.
    provenance : dict
        Where the statistics come from (subjects, takes, frame counts).
    """

    mean: FloatArray
    cov: FloatArray
    bias: FloatArray
    noise: FloatArray
    provenance: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", _vector(self.mean, "mean"))
        object.__setattr__(self, "bias", _vector(self.bias, "bias"))
        object.__setattr__(self, "cov", _matrix(self.cov, "cov"))
        object.__setattr__(self, "noise", _matrix(self.noise, "noise"))

    def posterior(self, angles: ArrayLike, valid: ArrayLike) -> FloatArray:
        """The posterior mean of each frame's true angles given its valid labels.

        Parameters
        ----------
        angles : ndarray, shape (N, 21), rad
            Depth labels (values where ``valid`` is False are ignored).
        valid : ndarray, shape (N, 21), bool
            Which angles of each frame are labels.

        Returns
        -------
        ndarray, shape (N, 21), rad
            The posterior mean at the valid angles; the input elsewhere (those stay non-labels).
        """
        z = np.asarray(angles, dtype=np.float64)
        ok = np.asarray(valid, dtype=bool)
        if z.ndim != 2 or z.shape[1] != N_ANGLES or ok.shape != z.shape:
            raise ShapeError(
                f"angles and valid must both have shape (N, 21), got {z.shape} and {ok.shape}"
            )
        out = z.copy()
        # Frames share few patterns of valid angles: one solve per pattern.
        patterns, inverse = np.unique(ok, axis=0, return_inverse=True)
        for p, pattern in enumerate(patterns):
            v = np.flatnonzero(pattern)
            if v.size == 0:
                continue
            rows = np.flatnonzero(inverse.ravel() == p)
            if not np.isfinite(z[np.ix_(rows, v)]).all():
                raise ShapeError("valid depth labels must be finite")
            innovation = z[np.ix_(rows, v)] - self.bias[v] - self.mean[v]
            gain = np.linalg.solve(self.cov[np.ix_(v, v)] + self.noise[np.ix_(v, v)], innovation.T)
            post = self.mean + (self.cov[:, v] @ gain).T
            out[np.ix_(rows, v)] = post[:, v]
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (the file format of :func:`load_label_prior`)."""
        return {
            "format": LABEL_PRIOR_FORMAT,
            "angles": list(ANGLE_NAMES),
            "mean": self.mean.tolist(),
            "cov": self.cov.tolist(),
            "bias": self.bias.tolist(),
            "noise": self.noise.tolist(),
            "provenance": self.provenance,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "label prior") -> LabelPrior:
        """Inverse of :meth:`to_dict`.

        Raises
        ------
        ConfigError
            Another format, other angles, or values of the wrong shape (the message names
            ``source``).
        """
        if not isinstance(data, Mapping) or data.get("format") != LABEL_PRIOR_FORMAT:
            raise ConfigError(f"{source}: not a {LABEL_PRIOR_FORMAT!r} file")
        if list(data.get("angles", [])) != list(ANGLE_NAMES):
            raise ConfigError(f"{source}: its angles are not handctl's 21 angles in order")
        try:
            return cls(
                mean=data["mean"],
                cov=data["cov"],
                bias=data["bias"],
                noise=data["noise"],
                provenance=dict(data.get("provenance", {})),
            )
        except KeyError as exc:
            raise ConfigError(f"{source}: missing {exc.args[0]!r}") from None
        except (TypeError, ValueError) as exc:  # ShapeError is a ValueError
            raise ConfigError(f"{source}: {exc}") from None

    def save(self, path: str | Path) -> Path:
        """Write the prior as JSON."""
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(self.to_dict(), indent=1) + "\n")
        return p


def load_label_prior(path: str | Path | None = None) -> LabelPrior:
    """A label prior from JSON (None: the shipped one, cached).

    Raises
    ------
    ConfigError
        A missing, unreadable or malformed file.
    """
    if path is None:
        return _shipped()
    return _read(Path(path))


@functools.cache
def _shipped() -> LabelPrior:
    return _read(DEFAULT_LABEL_PRIOR)


def _read(path: Path) -> LabelPrior:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"cannot read label prior {path}: {exc}") from None
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{path}: not JSON ({exc})") from None
    return LabelPrior.from_dict(data, str(path))


def _psd(m: FloatArray) -> FloatArray:
    m = 0.5 * (m + m.T)
    w, V = np.linalg.eigh(m)
    return (V * np.maximum(w, _MIN_EIG)) @ V.T


def fit_label_prior(
    true_angles: Sequence[ArrayLike],
    label_errors: Sequence[ArrayLike],
    provenance: Mapping[str, Any] | None = None,
) -> LabelPrior:
    """Fit a prior on training subjects.

    Parameters
    ----------
    true_angles : sequence of ndarray, each shape (M_i, 21), rad
        True angles of each training take (every glove frame, say).
    label_errors : sequence of ndarray, each shape (N_i, 21), rad
        Depth label minus truth at each labelled frame; NaN where the angle is not a label.
    provenance : mapping, optional
        Stored with the prior (subjects, takes).

    Raises
    ------
    ShapeError
        Wrong shapes, or too few labels of some angle.
    ValueError
        No data.
    """
    if not true_angles or not label_errors:
        raise ValueError("fit_label_prior needs true angles and label errors")
    A = np.concatenate([np.asarray(a, dtype=np.float64).reshape(-1, N_ANGLES) for a in true_angles])
    E = np.concatenate(
        [np.asarray(e, dtype=np.float64).reshape(-1, N_ANGLES) for e in label_errors]
    )
    have = np.isfinite(E)
    if (have.sum(axis=0) < _MIN_PAIRS).any() or not np.isfinite(A).all():
        raise ShapeError(
            f"fit_label_prior needs finite true angles and >= {_MIN_PAIRS} labels of each angle"
        )
    bias = np.nanmean(E, axis=0)
    centred = np.where(have, E - bias, 0.0)
    pairs = have.T.astype(np.float64) @ have.astype(np.float64)
    noise = np.where(pairs >= _MIN_PAIRS, (centred.T @ centred) / np.maximum(pairs, 1.0), 0.0)
    return LabelPrior(
        mean=A.mean(axis=0),
        cov=_psd(np.cov(A.T)),
        bias=bias,
        noise=_psd(noise),
        provenance={
            **dict(provenance or {}),
            "true_frames": int(A.shape[0]),
            "label_frames": int(E.shape[0]),
            "labels_per_angle": have.sum(axis=0).astype(int).tolist(),
        },
    )
