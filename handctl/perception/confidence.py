"""Heatmap confidence of the depth-to-pose network (paper Sec. 4.1, Eq. 1-7, Fig. 3, Table 2).

Each joint's 2-D heatmap is reduced to five features whose product is the ambiguity κ
(Eq. 6), mapped to a confidence α in [0, 1] (Eq. 7, k = 1000):

``f_bbg`` (Eq. 1)
    natural log of the mean of the raw heatmap min-max rescaled to [0, 65535].
``n_c``
    number of DBSCAN clusters of the filtered heatmap.
``f_cov`` (Eq. 2)
    sum over clusters of the trace of the 2×2 covariance of the cluster's pixel coordinates.
``f_lm`` (Eq. 3-4)
    ``m ** (1 + ρ)`` with ``ρ = 10**(m-1) * prod(I_i / sum_j I_j)`` over the m local maxima.
``f_d`` (Eq. 5)
    ``log((1/m) * sum_{i<j} |p_i - p_j|)`` for m > 1, else 1.

The paper leaves the image processing around these formulas open; our choices (all in
:class:`ConfidenceParams`) and why:

**Analysis grid and units.** Heatmaps may come at any size (e.g. 32-96 px). Every map is
resampled (linear interpolation, area averaging when shrinking) to a ``grid_px`` square grid
before filtering, so that clustering and maxima see the same relative scale whatever the network
emits. Pixel-valued features (f_cov in px², f_d through distances in px) are then expressed in
pixels of a ``reference_px`` = 128 px heatmap of the same crop. Why 128: k = 1000 was tuned on
the paper's heatmaps, and Table 2's values imply a map of about that size (row (a): f_d = 5.62
means ``sum_{i<j} |p_i - p_j| = e^5.62 · m ≈ 276 m`` px, i.e. for 3 to 10 maxima 280 to 60 px
between maxima on average; row (d), a confident map, has a cluster of ≈ 8.5 px standard
deviation). f_bbg needs no grid: it is a mean of the rescaled raw map, taken at the input size
as the paper does ("the raw input heatmap ... is directly used to compute the background
colour").

**Filter** ("repeatedly blurring and re-scaling the input", Fig. 3). ``blur_iterations`` = 3
rounds of a Gaussian blur of ``blur_sigma_px`` = 1 grid px (reflecting borders) each followed by
a min-max rescale to [0, 1]. It removes pixel-scale noise and checkerboard ripple of upsampling
layers, so that local maxima are peaks rather than specks, while two peaks of width σ (grid px)
stay separate when more than about 2·sqrt(σ² + 3) px apart. Because a normalised blur commutes
with an affine rescale, the rounds compose exactly into one linear map: resampling and all blurs
are applied as a single pair of precomputed matrices (rows × map × columns) and one final
rescale, which equals the round-by-round result (tested).

**DBSCAN points.** The pixels of the filtered map at or above ``point_threshold`` = 0.2 of its
range are the points (pixel centres, grid px); ``eps_px`` = 1.5 (the 8-neighbourhood) and
``min_samples`` = 5 (the point included), so a core point has at least 4 of its 8 neighbours
above the threshold: regions wider than a line, not isolated specks, count as clusters. The
threshold 0.2 keeps a secondary blob that holds a fifth of the main peak's height (a real second
candidate for the joint) and drops the low background ripple typical of network heatmaps.
The exact grid DBSCAN of :mod:`handctl.perception.dbscan` gives scikit-learn's clusters.

**Local maxima.** Pixels of the filtered map equal to the maximum of their
``(2·maxima_radius_px + 1)``² neighbourhood (3×3) and at or above ``maxima_threshold`` = 0.2 (as
for the points, so each maximum lies in the thresholded region). A plateau (equal neighbouring
maxima, e.g. a peak centred between two pixels) counts once, at its first pixel in raster order.
Intensities ``I_i`` for Eq. 3 are those of the filtered map; ρ only uses their ratios.

**Degenerate maps.** A map with a non-finite value, a flat map (all equal, e.g. all zero) or a map
whose filtered version has no cluster gives κ = inf and α = 0, with zero features. Two guards keep
the formulas inside their domain: the mean in f_bbg is clamped to ≥ 1 (so f_bbg ≥ 0; only maps of
more than 65535 px could go below) and f_d is clamped to ≥ 1, so that two maxima very close
together are never rated more confident than a single one (log of a summed distance below e;
with the defaults the maxima of a blurred map are too far apart for this to happen).
As in the paper, the rescaling discards the heatmap's absolute amplitude: a weak but clean peak
scores like a strong one; only its shape counts.

Ambiguity (paper Sec. 4.1, last paragraph): a finger is ambiguous when at least 2 of its 4 joints
have α < 0.4 or its mean α is below 0.6; the hand when more than 4 fingers are ambiguous or more
than 14 of the 23 joints have α < 0.4.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from handctl.body.hand import FINGER_CHAINS, JOINT_NAMES
from handctl.errors import ShapeError
from handctl.perception.dbscan import Method, dbscan_grid_points

#: The paper's normalisation constant of Eq. 7.
DEFAULT_K = 1000.0
#: A joint is "low" below this α (finger and hand rules).
LOW_ALPHA = 0.4
#: A finger is ambiguous when its mean α is below this.
FINGER_MEAN_ALPHA = 0.6
#: A finger is ambiguous when at least this many of its 4 joints are low.
FINGER_LOW_JOINTS = 2
#: The hand is ambiguous when more than this many fingers are ambiguous.
HAND_MAX_AMBIGUOUS_FINGERS = 4
#: The hand is ambiguous when more than this many of the 23 joints are low.
HAND_MAX_LOW_JOINTS = 14
#: Range of the rescaled raw heatmap in Eq. 1.
_RESCALE_MAX = 65535.0
#: Maps per vectorised pass of :func:`heatmap_alphas` (four frames of 23 joints).
_ALPHA_BLOCK_MAPS = 92


@dataclass(frozen=True)
class ConfidenceParams:
    """Image-processing choices around the paper's formulas (see the module docstring).

    Attributes
    ----------
    grid_px : int
        Side of the square analysis grid every heatmap is resampled to, px.
    reference_px : float
        Side, px, of the heatmap in whose pixels f_cov (px²) and f_d (log px) are expressed.
    blur_sigma_px : float
        Standard deviation of each Gaussian blur round, grid px.
    blur_iterations : int
        Rounds of blur + min-max rescale.
    point_threshold : float
        Filtered-map level (fraction of its range) at or above which a pixel is a DBSCAN point.
    eps_px : float
        DBSCAN neighbourhood radius, grid px.
    min_samples : int
        DBSCAN points (itself included) within ``eps_px`` that make a core point.
    maxima_radius_px : int
        Half-side of the square neighbourhood of a local maximum, grid px.
    maxima_threshold : float
        Filtered-map level (fraction of its range) at or above which a local maximum counts.
    """

    grid_px: int = 64
    reference_px: float = 128.0
    blur_sigma_px: float = 1.0
    blur_iterations: int = 3
    point_threshold: float = 0.2
    eps_px: float = 1.5
    min_samples: int = 5
    maxima_radius_px: int = 1
    maxima_threshold: float = 0.2

    def __post_init__(self) -> None:
        checks = [
            (self.grid_px >= 4, "grid_px must be at least 4"),
            (self.reference_px > 0, "reference_px must be positive"),
            (self.blur_sigma_px >= 0, "blur_sigma_px must be non-negative"),
            (self.blur_iterations >= 0, "blur_iterations must be non-negative"),
            (0 < self.point_threshold < 1, "point_threshold must lie in (0, 1)"),
            (self.eps_px > 0, "eps_px must be positive"),
            (self.min_samples >= 1, "min_samples must be at least 1"),
            (self.maxima_radius_px >= 1, "maxima_radius_px must be at least 1"),
            (0 < self.maxima_threshold <= 1, "maxima_threshold must lie in (0, 1]"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"ConfidenceParams: {msg}")


@dataclass(frozen=True)
class HeatmapFeatures:
    """The confidence features of one heatmap (a row of the paper's Table 2) and intermediates.

    Attributes
    ----------
    f_bbg : float
        Background colour, Eq. 1 (log of a mean intensity in [0, 65535]).
    n_c : int
        Number of DBSCAN clusters of the filtered map.
    f_cov : float
        Cluster covariance, Eq. 2, reference px².
    f_lm : float
        Weighted local-maxima count, Eq. 4.
    f_d : float
        Average local-maxima distance, Eq. 5 (log of reference px; 1 for a single maximum).
    kappa : float
        Ambiguity, Eq. 6 (inf for a degenerate map).
    alpha : float
        Confidence in [0, 1], Eq. 7 (0 for a degenerate map).
    filtered : ndarray, shape (G, G), float
        The filtered map on the analysis grid (G = ``grid_px``), rescaled to [0, 1].
    cluster_labels : ndarray, shape (G, G), int
        DBSCAN cluster of each grid pixel, 0..n_c-1, -1 for noise and background.
    maxima : ndarray, shape (m, 2), int
        Local maxima (row, col) on the analysis grid.
    degenerate : bool
        True when the map was non-finite, flat or had no cluster (α forced to 0).
    """

    f_bbg: float
    n_c: int
    f_cov: float
    f_lm: float
    f_d: float
    kappa: float
    alpha: float
    filtered: NDArray[np.floating] = field(repr=False)
    cluster_labels: NDArray[np.int32] = field(repr=False)
    maxima: NDArray[np.intp] = field(repr=False)
    degenerate: bool = False

    def as_dict(self) -> dict[str, float | int]:
        """The scalar features, Table 2's columns plus κ (``kappa`` is inf when degenerate)."""
        return {
            "f_bbg": self.f_bbg,
            "n_c": self.n_c,
            "f_cov": self.f_cov,
            "f_lm": self.f_lm,
            "f_d": self.f_d,
            "kappa": self.kappa,
            "alpha": self.alpha,
        }


@dataclass(frozen=True)
class Ambiguity:
    """Which fingers, and whether the whole hand, of a depth pose are ambiguous.

    Attributes
    ----------
    finger_ambiguous : ndarray, shape (5,), bool
        Per finger in :data:`handctl.body.hand.FINGERS` order.
    hand_ambiguous : bool
        The whole depth pose is to be discarded.
    n_low : int
        Joints with α < 0.4.
    """

    finger_ambiguous: NDArray[np.bool_]
    hand_ambiguous: bool
    n_low: int


def alpha_from_kappa(kappa: float, k: float = DEFAULT_K) -> float:
    """Eq. 7: ``1 / sqrt(κ / k)`` if κ > k, else 1 (0 for κ = inf or NaN).

    Parameters
    ----------
    kappa : float
        Ambiguity κ (Eq. 6).
    k : float
        Normalisation threshold (the paper's 1000).
    """
    if not k > 0:
        raise ValueError(f"k must be positive, got {k!r}")
    if not math.isfinite(kappa):
        return 0.0
    return 1.0 / math.sqrt(kappa / k) if kappa > k else 1.0


def kappa_alpha(
    f_bbg: float, n_c: float, f_cov: float, f_lm: float, f_d: float, k: float = DEFAULT_K
) -> tuple[float, float]:
    """Eq. 6 and 7 from the five features: ``(κ, α)``.

    Parameters
    ----------
    f_bbg, n_c, f_cov, f_lm, f_d : float
        The features (Table 2's columns).
    k : float
        Normalisation threshold of Eq. 7.
    """
    kappa = float(f_bbg) * float(n_c) * float(f_cov) * float(f_lm) * float(f_d)
    return kappa, alpha_from_kappa(kappa, k)


# --------------------------------------------------------------------------- linear maps


@lru_cache(maxsize=64)
def _resample_matrix(n_in: int, n_out: int) -> NDArray[np.float64]:
    """(n_out, n_in) row-stochastic resampling: linear when enlarging, area when shrinking."""
    if n_in == n_out:
        return np.eye(n_out)
    scale = n_in / n_out
    if n_out > n_in:
        # Pixel-centre aligned linear interpolation, clamped at the borders.
        x = (np.arange(n_out) + 0.5) * scale - 0.5
        x = np.clip(x, 0.0, n_in - 1.0)
        i0 = np.floor(x).astype(int)
        i1 = np.minimum(i0 + 1, n_in - 1)
        w1 = x - i0
        out = np.zeros((n_out, n_in))
        rows = np.arange(n_out)
        np.add.at(out, (rows, i0), 1.0 - w1)
        np.add.at(out, (rows, i1), w1)
        return out
    # Area averaging: each output pixel is the mean of the input over its footprint.
    edges = np.arange(n_out + 1) * scale
    lo, hi = edges[:-1, None], edges[1:, None]
    k = np.arange(n_in)[None, :]
    overlap = np.clip(np.minimum(hi, k + 1) - np.maximum(lo, k), 0.0, None)
    return overlap / scale


@lru_cache(maxsize=64)
def _filter_matrix(n_in: int, params: ConfidenceParams) -> NDArray[np.float32]:
    """(G, n_in): resample to the grid, then ``blur_iterations`` Gaussian blurs (one axis)."""
    from scipy.ndimage import gaussian_filter1d

    G = params.grid_px
    m = _resample_matrix(n_in, G)
    if params.blur_sigma_px > 0 and params.blur_iterations > 0:
        # Column j of the blur matrix is the blurred unit impulse at j, so blur @ x equals
        # gaussian_filter1d(x) (scipy's kernel, truncation and reflecting border exactly).
        blur = gaussian_filter1d(np.eye(G), params.blur_sigma_px, axis=0, mode="reflect")
        m = np.linalg.matrix_power(blur, params.blur_iterations) @ m
    out = m.astype(np.float32)
    out.flags.writeable = False
    return out


# --------------------------------------------------------------------------- features


def _check_heatmaps(heatmaps: np.ndarray, ndim: int) -> NDArray[np.floating]:
    h = np.asarray(heatmaps)
    if h.ndim != ndim:
        want = "(H, W)" if ndim == 2 else "(J, H, W)"
        raise ShapeError(f"heatmaps must have shape {want}, got {h.shape}")
    if h.dtype.kind not in "biuf":
        raise ShapeError(f"heatmaps must be real numbers, got dtype {h.dtype}")
    if min(h.shape[-2:]) < 2:
        raise ShapeError(f"heatmaps must be at least 2×2 px, got {h.shape[-2:]}")
    # float32 maps (the network's) stay float32; anything else is rescaled in float64.
    return h if h.dtype == np.float32 else h.astype(np.float64, copy=False)


class _Filtered(NamedTuple):
    """The common first stage of a (N, H, W) stack: Eq. 1, the filtered maps, clusters, maxima."""

    f_bbg: NDArray[np.float64]  # (N,)
    filtered: NDArray[np.float32]  # (N, G, G), each rescaled to [0, 1]
    valid: NDArray[np.bool_]  # (N,) not degenerate
    labels: NDArray[np.int32] | None  # (N, G, G) cluster labels (when asked for)
    n_c: NDArray[np.intp]  # (N,)
    f_cov: NDArray[np.float64]  # (N,) reference px^2
    max_rc: NDArray[np.intp]  # (M, 2) local maxima, grid px
    max_img: NDArray[np.intp]  # (M,) their map, ascending
    max_val: NDArray[np.float64]  # (M,) their filtered intensity


def _filter_stack(
    heatmaps: NDArray[np.floating],
    k: float,
    params: ConfidenceParams,
    method: Method,
    *,
    with_labels: bool,
) -> _Filtered:
    """Everything but Eq. 3-7 for a (N, H, W) stack, vectorised over the stack."""
    if not k > 0:
        raise ValueError(f"k must be positive, got {k!r}")
    N, H, W = heatmaps.shape
    G = params.grid_px
    s = params.reference_px / G  # reference px per grid px

    flat = heatmaps.reshape(N, H * W)
    finite = np.isfinite(flat).all(axis=1)
    if not finite.all():
        flat = np.where(finite[:, None], flat, 0).astype(flat.dtype)
    lo = flat.min(axis=1)
    span = flat.max(axis=1) - lo
    # Flat up to the rounding of the input's own precision: nothing to rescale.
    scale = np.maximum(np.abs(lo), np.abs(lo + span))
    valid = finite & (span > 16 * np.finfo(flat.dtype).eps * scale) & (span > 0)
    inv_span = np.where(valid, 1.0 / np.where(span > 0, span, 1.0), 0.0).astype(flat.dtype)
    xn = flat - lo[:, None]
    xn *= inv_span[:, None]  # the raw map rescaled to [0, 1] (0 where degenerate)
    xn = xn.astype(np.float32, copy=False)

    # Eq. 1 on the raw map at its own size.
    mean = xn.mean(axis=1, dtype=np.float64) * _RESCALE_MAX
    f_bbg = np.log(np.maximum(mean, 1.0))

    # Filtered map on the grid: resampling and all blur rounds as one matrix per axis. Both
    # products are stacked (one small GEMM per map) rather than one tall GEMM: OpenBLAS would
    # spread a tall one over threads, which costs far more than it gains on maps this small
    # (and much more still when the other cores are busy).
    mr = _filter_matrix(H, params)
    mc = _filter_matrix(W, params)
    f = np.matmul(mr, np.matmul(xn.reshape(N, H, W), mc.T))
    flo = f.reshape(N, -1).min(axis=1)
    fspan = f.reshape(N, -1).max(axis=1) - flo
    # A blur that flattens the map (e.g. a one-pixel checkerboard) leaves only rounding noise.
    valid &= fspan > 1e-5
    f -= flo[:, None, None]
    f *= np.where(valid, 1.0 / np.where(fspan > 0, fspan, 1.0), 0.0).astype(np.float32)[
        :, None, None
    ]

    # DBSCAN clusters of the thresholded filtered map (degenerate maps are all zero: no points).
    points = f >= params.point_threshold
    labels, n_c, f_cov = _clusters(points, params, method, s, with_labels=with_labels)

    # Local maxima of the filtered map.
    max_rc, max_img, max_val = _local_maxima(f, params)
    valid &= n_c > 0
    return _Filtered(f_bbg, f, valid, labels, n_c, f_cov, max_rc, max_img, max_val)


def _features_batch(
    heatmaps: NDArray[np.floating], k: float, params: ConfidenceParams, method: Method
) -> list[HeatmapFeatures]:
    """Features of a (J, H, W) stack, vectorised over the stack."""
    J = heatmaps.shape[0]
    G = params.grid_px
    s = params.reference_px / G  # reference px per grid px
    st = _filter_stack(heatmaps, k, params, method, with_labels=True)
    assert st.labels is not None
    bounds = np.searchsorted(st.max_img, np.arange(J + 1))
    out: list[HeatmapFeatures] = []
    for j in range(J):
        if not st.valid[j]:
            out.append(_degenerate(G))
            continue
        rc = st.max_rc[bounds[j] : bounds[j + 1]]
        f_lm, f_d = _maxima_features(rc * s, st.max_val[bounds[j] : bounds[j + 1]])
        kappa, alpha = kappa_alpha(st.f_bbg[j], st.n_c[j], st.f_cov[j], f_lm, f_d, k)
        out.append(
            HeatmapFeatures(
                f_bbg=float(st.f_bbg[j]),
                n_c=int(st.n_c[j]),
                f_cov=float(st.f_cov[j]),
                f_lm=f_lm,
                f_d=f_d,
                kappa=kappa,
                alpha=alpha,
                filtered=st.filtered[j],
                cluster_labels=st.labels[j],
                maxima=rc,
            )
        )
    return out


def _alphas_batch(
    heatmaps: NDArray[np.floating], k: float, params: ConfidenceParams, method: Method
) -> NDArray[np.float64]:
    """α of each map of a (N, H, W) stack: :func:`_features_batch` without the per-map objects
    (the same values: Eq. 3-5 run per map only where there are several maxima)."""
    N = heatmaps.shape[0]
    s = params.reference_px / params.grid_px
    st = _filter_stack(heatmaps, k, params, method, with_labels=False)
    m = np.bincount(st.max_img, minlength=N)
    f_lm = np.minimum(m, 1).astype(np.float64)  # 0 maxima: 0, one maximum: 1 (Eq. 4, 5)
    f_d = f_lm.copy()
    multi = np.flatnonzero((m > 1) & st.valid)
    if multi.size:
        bounds = np.searchsorted(st.max_img, np.arange(N + 1))
        for j in multi.tolist():
            lo, hi = bounds[j], bounds[j + 1]
            f_lm[j], f_d[j] = _maxima_features(st.max_rc[lo:hi] * s, st.max_val[lo:hi])
    # Eq. 6 in the order of kappa_alpha, Eq. 7 as alpha_from_kappa (both exactly rounded).
    kappa = st.f_bbg * st.n_c * st.f_cov * f_lm * f_d
    ok = st.valid & np.isfinite(kappa)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        alpha = np.where(kappa > k, 1.0 / np.sqrt(kappa / k), 1.0)
    return np.where(ok, alpha, 0.0)


def _local_maxima(
    f: NDArray[np.float32], params: ConfidenceParams
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """Local maxima of a (J, G, G) stack: (row, col) (M, 2), map index (M,), value (M,).

    Sorted by map, then raster order. Of maxima within each other's window (necessarily equal:
    a plateau) only the first in raster order is kept. Only the pixels at or above the
    threshold are examined (a few per cent of a heatmap), each against its neighbours (-inf
    outside the map), dropping a pixel at its first larger neighbour: the same pixels as
    comparing the map with its maximum filter.
    """
    J, G, _ = f.shape
    r = params.maxima_radius_px
    Gp = G + 2 * r
    pad = np.full((J, Gp, Gp), -np.inf, dtype=f.dtype)
    pad[:, r : r + G, r : r + G] = f
    flat = pad.reshape(-1)
    cand = np.flatnonzero(f.reshape(-1) >= params.maxima_threshold)
    b, rem = np.divmod(cand, G * G)
    rr, cc = np.divmod(rem, G)
    base = (b * Gp + rr + r) * Gp + (cc + r)
    value = flat[base]
    # Nearest neighbours first: they reject most pixels, so later checks see few.
    window = [(dr, dc) for dr in range(-r, r + 1) for dc in range(-r, r + 1) if (dr, dc) != (0, 0)]
    window.sort(key=lambda o: o[0] ** 2 + o[1] ** 2)
    for dr, dc in window:
        ok = value >= flat[base + (dr * Gp + dc)]
        base, value = base[ok], value[ok]
    if base.size > 1:
        # Plateaus: drop a maximum when another one lies in its window earlier in raster order
        # (the padding keeps the lookups of maxima at a map's edge inside that map's frame).
        earlier = np.zeros(base.size, dtype=bool)
        for dr in range(-r, 1):
            for dc in range(-r, r + 1):
                if dr == 0 and dc >= 0:
                    break
                target = base + (dr * Gp + dc)
                pos = np.minimum(np.searchsorted(base, target), base.size - 1)
                earlier |= base[pos] == target
        base, value = base[~earlier], value[~earlier]
    b, rem = np.divmod(base, Gp * Gp)
    rr, cc = np.divmod(rem, Gp)
    rc = np.stack([rr - r, cc - r], axis=1)
    return rc, b, value.astype(np.float64)


def _clusters(
    points: NDArray[np.bool_],
    params: ConfidenceParams,
    method: Method,
    s: float,
    *,
    with_labels: bool = True,
) -> tuple[NDArray[np.int32] | None, NDArray[np.intp], NDArray[np.float64]]:
    """Label images (None unless ``with_labels``), cluster counts and Eq. 2 (reference px²) of
    a (J, G, G) point stack."""
    J, G, _ = points.shape
    labels: NDArray[np.int32] | None = None
    if method == "grid":
        idx, cluster, n_c = dbscan_grid_points(
            points, eps=params.eps_px, min_samples=params.min_samples
        )
        if with_labels:
            start = np.concatenate([[0], np.cumsum(n_c)[:-1]]).astype(np.intp)
            labels = np.full(points.shape, -1, dtype=np.int32)
            labels.ravel()[idx] = cluster - start[idx // (G * G)]
    elif method == "sklearn":
        from handctl.perception.dbscan import dbscan_mask

        sk_labels, n_c = dbscan_mask(
            points, eps=params.eps_px, min_samples=params.min_samples, method="sklearn"
        )
        labels = sk_labels.astype(np.int32)
        idx = np.flatnonzero(labels >= 0)
        start = np.concatenate([[0], np.cumsum(n_c)[:-1]]).astype(np.intp)
        cluster = labels.ravel()[idx] + start[idx // (G * G)]
    else:
        raise ValueError(f"unknown DBSCAN method {method!r} (use 'grid' or 'sklearn')")

    n_total = int(n_c.sum())
    f_cov = np.zeros(J)
    if n_total:
        rr, cc = np.divmod(idx % (G * G), G)
        rr = rr * s
        cc = cc * s
        cnt = np.bincount(cluster, minlength=n_total).astype(np.float64)
        # Population covariance (ddof = 0): defined for a single-point cluster too.
        trace = np.zeros(n_total)
        for v in (rr, cc):
            m1 = np.bincount(cluster, weights=v, minlength=n_total) / cnt
            m2 = np.bincount(cluster, weights=v * v, minlength=n_total) / cnt
            trace += np.maximum(m2 - m1 * m1, 0.0)
        cluster_img = np.repeat(np.arange(J), n_c)
        f_cov = np.bincount(cluster_img, weights=trace, minlength=J)
    return labels, n_c.astype(np.intp), f_cov


def _maxima_features(p: NDArray[np.float64], intensity: NDArray[np.float64]) -> tuple[float, float]:
    """Eq. 3-5 from maxima positions (m, 2) in reference px and their (positive) intensities."""
    m = len(p)
    if m == 0:
        return 0.0, 0.0
    if m == 1:
        return 1.0, 1.0
    # Eq. 3 in logs: for many maxima 10^(m-1) overflows and the product of m ratios underflows.
    log_rho = (
        (m - 1) * math.log(10.0)
        + float(np.log(intensity).sum())
        - m * math.log(float(intensity.sum()))
    )
    rho = math.exp(log_rho)
    f_lm = math.exp((1.0 + rho) * math.log(m))
    from scipy.spatial.distance import pdist

    total = float(pdist(p).sum())
    f_d = max(math.log(total / m), 1.0) if total > 0 else 1.0
    return f_lm, f_d


def _degenerate(G: int) -> HeatmapFeatures:
    return HeatmapFeatures(
        f_bbg=0.0,
        n_c=0,
        f_cov=0.0,
        f_lm=0.0,
        f_d=0.0,
        kappa=math.inf,
        alpha=0.0,
        filtered=np.zeros((G, G), dtype=np.float32),
        cluster_labels=np.full((G, G), -1, dtype=np.int32),
        maxima=np.zeros((0, 2), dtype=np.intp),
        degenerate=True,
    )


def heatmap_features(
    heatmap: np.ndarray,
    *,
    k: float = DEFAULT_K,
    params: ConfidenceParams | None = None,
    method: Method = "grid",
) -> HeatmapFeatures:
    """The confidence features, κ and α of one heatmap (Sec. 4.1).

    Parameters
    ----------
    heatmap : ndarray, shape (H, W), float
        One joint's 2-D heatmap, any size (≥ 2×2) and any value range; rescaled internally.
    k : float
        Normalisation threshold of Eq. 7 (the paper's 1000).
    params : ConfidenceParams, optional
        Image-processing settings; the defaults when None.
    method : {"grid", "sklearn"}
        DBSCAN implementation; both give the same clusters, "sklearn" is the slow reference.

    Returns
    -------
    HeatmapFeatures
        Never raises for a degenerate map (non-finite, flat, no cluster): α = 0 then.
    """
    h = _check_heatmaps(heatmap, 2)
    return _features_batch(h[None], k, params or ConfidenceParams(), method)[0]


def joint_confidences(
    heatmaps: np.ndarray,
    *,
    k: float = DEFAULT_K,
    params: ConfidenceParams | None = None,
    method: Method = "grid",
) -> tuple[NDArray[np.float64], list[HeatmapFeatures]]:
    """α and features of every joint's heatmap, computed together (vectorised over joints).

    Parameters
    ----------
    heatmaps : ndarray, shape (J, H, W), float
        The 2-D heatmaps, one per joint (J = 23 for the hand, in JOINT_NAMES order).
    k : float
        Normalisation threshold of Eq. 7.
    params : ConfidenceParams, optional
        Image-processing settings; the defaults when None.
    method : {"grid", "sklearn"}
        DBSCAN implementation.

    Returns
    -------
    alpha : ndarray, shape (J,), float
        Confidence of each joint in [0, 1].
    features : list of HeatmapFeatures
        One per joint.
    """
    h = _check_heatmaps(heatmaps, 3)
    if h.shape[0] == 0:
        raise ValueError("heatmaps must hold at least one joint")
    feats = _features_batch(h, k, params or ConfidenceParams(), method)
    return np.array([f.alpha for f in feats], dtype=np.float64), feats


def heatmap_alphas(
    heatmaps: np.ndarray,
    *,
    k: float = DEFAULT_K,
    params: ConfidenceParams | None = None,
    method: Method = "grid",
) -> NDArray[np.float64]:
    """α of many heatmaps at once, without the per-map features (the inference path).

    The same confidences as :func:`joint_confidences`, for any number of maps in one vectorised
    pass: batch the 23 maps of several frames together.

    Parameters
    ----------
    heatmaps : ndarray, shape (..., H, W), float
        2-D heatmaps, any leading shape (e.g. (B, 23, H, W)), each ≥ 2×2.
    k : float
        Normalisation threshold of Eq. 7.
    params : ConfidenceParams, optional
        Image-processing settings; the defaults when None.
    method : {"grid", "sklearn"}
        DBSCAN implementation.

    Returns
    -------
    ndarray, shape (...), float
        Confidence of each map in [0, 1] (0 for a degenerate map).
    """
    h = np.asarray(heatmaps)
    if h.ndim < 2:
        raise ShapeError(f"heatmaps must have shape (..., H, W), got {h.shape}")
    lead = h.shape[:-2]
    stack = _check_heatmaps(h.reshape(-1, *h.shape[-2:]), 3)
    if stack.shape[0] == 0:
        return np.zeros(lead)
    params = params or ConfidenceParams()
    # A few frames' maps at a time: the intermediates of a larger stack fall out of the cache
    # and each pass over them gets slower than the Python overhead that batching saves.
    step = _ALPHA_BLOCK_MAPS
    parts = [
        _alphas_batch(stack[i : i + step], k, params, method)
        for i in range(0, stack.shape[0], step)
    ]
    return np.concatenate(parts).reshape(lead)


# --------------------------------------------------------------------------- ambiguity


def ambiguity(alpha: np.ndarray) -> Ambiguity:
    """The paper's finger and hand ambiguity rules applied to 23 joint confidences.

    A finger is ambiguous when at least 2 of its 4 joints have α < 0.4 or the mean α of its 4
    joints is below 0.6; the hand is ambiguous when more than 4 fingers are ambiguous or more than
    14 of the 23 joints have α < 0.4. (So all-zero α — no hand found — is ambiguous everywhere.)

    Parameters
    ----------
    alpha : ndarray, shape (23,), float
        Confidence per joint in JOINT_NAMES order, in [0, 1].
    """
    a = np.asarray(alpha, dtype=np.float64)
    if a.shape != (len(JOINT_NAMES),):
        raise ShapeError(f"alpha must have shape ({len(JOINT_NAMES)},), got {a.shape}")
    if not np.isfinite(a).all():
        raise ShapeError("alpha must be finite")
    low = a < LOW_ALPHA
    chains = a[FINGER_CHAINS]  # (5, 4)
    finger = (low[FINGER_CHAINS].sum(axis=1) >= FINGER_LOW_JOINTS) | (
        chains.mean(axis=1) < FINGER_MEAN_ALPHA
    )
    n_low = int(low.sum())
    hand = bool(finger.sum() > HAND_MAX_AMBIGUOUS_FINGERS or n_low > HAND_MAX_LOW_JOINTS)
    return Ambiguity(finger_ambiguous=finger, hand_ambiguous=hand, n_low=n_low)


# --------------------------------------------------------------------------- figure


def plot_confidence_figure(
    heatmaps: np.ndarray | Sequence[np.ndarray],
    features: Sequence[HeatmapFeatures],
    joint_names: Sequence[str],
    path: str | Path,
    *,
    sort: bool = True,
) -> Path:
    """Write the paper's Fig. 3 for a few joints as a PNG.

    Rows: raw heatmap, filtered heatmap, DBSCAN clusters (noise and background dark), local
    maxima (circles on the filtered map); the joint name and α above each column. Columns are in
    decreasing α, as in the paper, unless ``sort`` is False.

    Parameters
    ----------
    heatmaps : ndarray, shape (n, H, W), or sequence of (H, W) arrays
        The raw heatmaps shown in the first row.
    features : sequence of HeatmapFeatures
        Their features (from :func:`heatmap_features` or :func:`joint_confidences`), same order.
    joint_names : sequence of str
        Column titles, same order.
    path : str or Path
        Output PNG; parent folders are created.
    sort : bool
        Order columns by decreasing α.

    Returns
    -------
    Path
        The written file.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = [np.asarray(h, dtype=np.float64) for h in heatmaps]
    n = len(maps)
    if n == 0 or len(features) != n or len(joint_names) != n:
        raise ShapeError(
            f"plot_confidence_figure needs as many heatmaps, features and names (≥ 1), got "
            f"{n}, {len(features)}, {len(joint_names)}"
        )
    if any(m.ndim != 2 for m in maps):
        raise ShapeError("each heatmap must be a 2-D array")
    order = sorted(range(n), key=lambda i: -features[i].alpha) if sort else list(range(n))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)

    fig, axes = plt.subplots(4, n, figsize=(1.9 * n + 0.9, 8.0), squeeze=False)
    rows = ("raw", "filtered", "DBSCAN", "local maxima")
    cmap = plt.get_cmap("tab10")
    for col, i in enumerate(order):
        feat, raw = features[i], maps[i]
        axes[0, col].imshow(np.nan_to_num(raw), cmap="gray")
        axes[0, col].set_title(f"{joint_names[i]}\nα = {feat.alpha:.3f}", fontsize=9)
        axes[1, col].imshow(feat.filtered, cmap="gray", vmin=0.0, vmax=1.0)
        lab = feat.cluster_labels
        rgb = np.zeros((*lab.shape, 3))
        for c in range(feat.n_c):
            rgb[lab == c] = cmap(c % 10)[:3]
        axes[2, col].imshow(rgb)
        axes[2, col].set_xlabel(f"n_c = {feat.n_c}", fontsize=8)
        axes[3, col].imshow(feat.filtered, cmap="gray", vmin=0.0, vmax=1.0)
        if len(feat.maxima):
            axes[3, col].scatter(
                feat.maxima[:, 1],
                feat.maxima[:, 0],
                s=60,
                facecolors="none",
                edgecolors="yellow",
                linewidths=1.5,
            )
        axes[3, col].set_xlabel(f"m = {len(feat.maxima)}", fontsize=8)
        for r in range(4):
            axes[r, col].set_xticks([])
            axes[r, col].set_yticks([])
    for r, name in enumerate(rows):
        axes[r, 0].set_ylabel(name, fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
