"""Exact DBSCAN for points on a pixel grid, batched over images.

DBSCAN (Ester et al. 1996) on the pixels of a boolean mask, with Euclidean distances between
pixel centres, gives exactly the clusters that :class:`sklearn.cluster.DBSCAN` gives on
``np.argwhere(mask)`` (points in raster order) — not only the same partition and noise set,
the same label numbers too. On a grid the neighbourhood of every point is the same footprint
(the integer offsets with ``hypot(dr, dc) <= eps``), so:

1. **Core points** are the mask pixels whose footprint holds at least ``min_samples`` mask pixels
   (the point itself included, as in scikit-learn): counted at the points only, by looking up
   each footprint offset in a padded copy of the mask.
2. **Clusters** are the connected components of the core points, two core points being connected
   when they lie within ``eps`` of each other. When the footprint is the 3×3 square (``sqrt(2) <=
   eps < 2``) or the plus (``1 <= eps < sqrt(2)``), it is 8- or 4-connectivity and OpenCV's
   ``connectedComponents`` labels the padded images stacked into one; other footprints that fit
   in 3×3 use :func:`scipy.ndimage.label` with the footprint as structure, larger ``eps`` builds
   the edge list over the footprint's offsets and uses
   :func:`scipy.sparse.csgraph.connected_components`.
3. **Cluster numbers** follow the raster order of each cluster's first core point. scikit-learn's
   ``dbscan_inner`` walks the points in input order and starts a new cluster at the first core
   point not yet labelled, then labels its whole component (core points and the border points
   they reach) before it moves on; with points given in raster order, clusters are therefore
   created, and numbered, in the raster order of their first core point.
4. **Border points** (non-core mask pixels within ``eps`` of a core point) join a cluster without
   extending it. A border point within reach of several clusters stays with the first cluster
   that reached it in scikit-learn's walk, i.e. the one created first: the lowest cluster number
   among the core points in its footprint. That is what we assign.
5. Everything else is noise (label -1).

The only work per pixel is the labelling; the rest runs on the (few) mask points.
``method="sklearn"`` runs scikit-learn per image instead, as the reference.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from handctl.errors import ShapeError

Method = Literal["grid", "sklearn"]

# Larger than any cluster number: marks "no core point here" in the rank image.
_NO_CLUSTER = np.iinfo(np.int32).max


@lru_cache(maxsize=32)
def footprint_offsets(eps: float) -> NDArray[np.intp]:
    """Integer pixel offsets within ``eps`` of the origin (the origin included).

    Parameters
    ----------
    eps : float
        Neighbourhood radius, px (> 0).

    Returns
    -------
    ndarray, shape (n, 2), int
        Offsets ``(dr, dc)`` with ``hypot(dr, dc) <= eps``, in raster order.
    """
    if not np.isfinite(eps) or eps <= 0:
        raise ValueError(f"DBSCAN eps must be a positive number of pixels, got {eps!r}")
    r = int(np.floor(eps))
    dr, dc = np.mgrid[-r : r + 1, -r : r + 1]
    # hypot, as the distance scikit-learn's neighbour search computes (sqrt of a sum of squares).
    keep = np.hypot(dr, dc) <= eps
    out = np.stack([dr[keep], dc[keep]], axis=1).astype(np.intp)
    out.flags.writeable = False
    return out


def _check_args(mask: np.ndarray, eps: float, min_samples: int) -> NDArray[np.bool_]:
    m = np.asarray(mask)
    if m.ndim not in (2, 3):
        raise ShapeError(f"DBSCAN mask must be (H, W) or (B, H, W), got shape {m.shape}")
    if m.dtype != np.bool_:
        raise ShapeError(f"DBSCAN mask must be boolean, got dtype {m.dtype}")
    if int(min_samples) != min_samples or min_samples < 1:
        raise ValueError(f"DBSCAN min_samples must be a positive integer, got {min_samples!r}")
    footprint_offsets(eps)  # validates eps
    return m


def dbscan_grid_points(
    mask: np.ndarray, *, eps: float = 1.5, min_samples: int = 5
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]:
    """DBSCAN on the pixels of a batch of masks, as flat point lists (the fast path's core).

    Parameters
    ----------
    mask : ndarray, shape (B, H, W), bool
        Points are the True pixels; images are clustered independently.
    eps : float
        Neighbourhood radius, px.
    min_samples : int
        Points (the point itself included) within ``eps`` for a core point.

    Returns
    -------
    point_index : ndarray, shape (n,), int
        Flat indices into ``mask`` of the clustered (core and border) points, ascending.
    point_cluster : ndarray, shape (n,), int
        Cluster of each of those points, numbered 0.. over the whole batch in raster order of the
        clusters' first core points (so the clusters of image b are a contiguous range).
    clusters_per_image : ndarray, shape (B,), int
        Number of clusters in each image.
    """
    m = _check_args(mask, eps, min_samples)
    if m.ndim != 3:
        raise ShapeError(f"dbscan_grid_points needs a (B, H, W) mask, got shape {m.shape}")
    B, H, W = m.shape
    offsets = footprint_offsets(eps)
    r = int(np.abs(offsets).max()) if len(offsets) else 0
    empty = np.zeros(0, dtype=np.intp)
    if B * H * W == 0:
        return empty, empty, np.zeros(B, dtype=np.intp)
    # Everything below runs on the points (a few per cent of the pixels of a heatmap), in a
    # frame padded by the footprint radius so that every neighbour lookup stays inside it.
    idx = np.flatnonzero(m)
    if idx.size == 0:
        return empty, empty, np.zeros(B, dtype=np.intp)
    Hp, Wp = H + 2 * r, W + 2 * r
    b, rem = np.divmod(idx, H * W)
    rr, cc = np.divmod(rem, W)
    base = (b * Hp + rr + r) * Wp + (cc + r)
    flat_off = (offsets[:, 0] * Wp + offsets[:, 1]).tolist()
    padded = np.zeros(B * Hp * Wp, dtype=np.uint8)
    padded[base] = 1
    counts = np.zeros(idx.size, dtype=np.int32)
    for off in flat_off:
        counts += padded[base + off]
    core = counts >= min_samples
    if not core.any():
        return empty, empty, np.zeros(B, dtype=np.intp)
    core_base = base[core]
    labels, n_labels = _component_image(padded, core_base, offsets, r, (B, Hp, Wp))
    comp = labels[core_base]

    # Number clusters by their first core point in raster order (scikit-learn's creation order).
    # Points are in raster order, so a component's first occurrence in comp is its first point.
    first = np.full(n_labels, comp.size, dtype=np.intp)
    np.minimum.at(first, comp, np.arange(comp.size))
    present = np.flatnonzero(first < comp.size)
    order = present[np.argsort(first[present], kind="stable")]
    rank = np.full(n_labels, _NO_CLUSTER, dtype=np.intp)
    rank[order] = np.arange(order.size)
    cluster = np.full(idx.size, _NO_CLUSTER, dtype=np.intp)
    cluster[core] = rank[comp]
    cluster_image = idx[core][first[order]] // (H * W)
    clusters_per_image = np.bincount(cluster_image, minlength=B).astype(np.intp)

    # Border points: non-core points; each takes the lowest cluster number in its footprint
    # (no core point there: the label image holds 0, whose rank is "none").
    other = np.flatnonzero(~core)
    if other.size:
        other_base = base[other]
        reach = np.full(other.size, _NO_CLUSTER, dtype=np.intp)
        for off in flat_off:
            np.minimum(reach, rank[labels[other_base + off]], out=reach)
        cluster[other] = reach
    keep = cluster != _NO_CLUSTER
    return idx[keep].astype(np.intp), cluster[keep], clusters_per_image


def _component_image(
    padded: NDArray[np.uint8],
    core_base: NDArray[np.intp],
    offsets: NDArray[np.intp],
    r: int,
    shape: tuple[int, int, int],
) -> tuple[NDArray[np.int32], int]:
    """Connected components of the core points, as a label image of the padded frame.

    Parameters
    ----------
    padded : ndarray, shape (B * Hp * Wp,), uint8
        Scratch buffer of the padded frame (overwritten).
    core_base : ndarray, shape (n,), int
        Flat padded positions of the core points.
    offsets : ndarray, shape (k, 2), int
        The footprint.
    r : int
        Its radius (the padding).
    shape : (B, Hp, Wp)
        The padded frame.

    Returns
    -------
    labels : ndarray, shape (B * Hp * Wp,), int32
        Component of each position, 1.. (ids arbitrary); 0 where there is no core point.
    n_labels : int
        One more than the largest id.
    """
    B, Hp, Wp = shape
    padded[:] = 0
    padded[core_base] = 1
    full = len(offsets) == 9 and r == 1
    plus = len(offsets) == 5 and r == 1
    if full or plus:
        import cv2

        # The images, stacked vertically, stay apart: each has r >= 1 empty rows above and below.
        n, labels = cv2.connectedComponents(
            padded.reshape(B * Hp, Wp), connectivity=8 if full else 4, ltype=cv2.CV_32S
        )
        return labels.reshape(-1), int(n)
    H, W = Hp - 2 * r, Wp - 2 * r
    core = padded.reshape(B, Hp, Wp)[:, r : Hp - r, r : Wp - r].astype(bool)
    b, rem = np.divmod(core_base, Hp * Wp)
    rr, cc = np.divmod(rem, Wp)
    core_idx = (b * H + rr - r) * W + (cc - r)
    comp = _components(core, core_idx, offsets, r)
    labels = np.zeros(B * Hp * Wp, dtype=np.int32)
    labels[core_base] = comp + 1
    return labels, int(comp.max()) + 2


def _components(
    core: NDArray[np.bool_], core_idx: NDArray[np.intp], offsets: NDArray[np.intp], r: int
) -> NDArray[np.intp]:
    """Connected-component id of each core point (ids arbitrary), core points within eps linked."""
    from scipy import ndimage

    if r <= 1:
        # The footprint fits in 3×3: it is the connectivity structure itself (images kept apart
        # by an empty structure along the batch axis).
        structure = np.zeros((3, 3, 3), dtype=bool)
        structure[1, offsets[:, 0] + 1, offsets[:, 1] + 1] = True
        labels, _ = ndimage.label(core, structure=structure)
        return labels.ravel()[core_idx].astype(np.intp)

    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    B, H, W = core.shape
    Hp, Wp = H + 2 * r, W + 2 * r
    # Index image: position of each core point in core_idx, -1 elsewhere (padding included).
    node = np.full((B, Hp, Wp), -1, dtype=np.int64)
    b, rem = np.divmod(core_idx, H * W)
    rr, cc = np.divmod(rem, W)
    base = (b * Hp + rr + r) * Wp + (cc + r)
    node.ravel()[base] = np.arange(core_idx.size)
    flat = node.ravel()
    src_parts, dst_parts = [], []
    for dr, dc in offsets:
        # Half of the footprint suffices for an undirected graph.
        if (dr, dc) <= (0, 0):
            continue
        nb = flat[base + dr * Wp + dc]
        hit = nb >= 0
        src_parts.append(np.flatnonzero(hit))
        dst_parts.append(nb[hit])
    src = np.concatenate(src_parts) if src_parts else np.zeros(0, dtype=np.int64)
    dst = np.concatenate(dst_parts) if dst_parts else np.zeros(0, dtype=np.int64)
    n = core_idx.size
    graph = coo_matrix((np.ones(src.size, dtype=np.int8), (src, dst)), shape=(n, n)).tocsr()
    _, comp = connected_components(graph, directed=False)
    return comp.astype(np.intp)


def dbscan_mask(
    mask: np.ndarray,
    *,
    eps: float = 1.5,
    min_samples: int = 5,
    method: Method = "grid",
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """DBSCAN on the True pixels of one mask or a batch of masks, as label images.

    Parameters
    ----------
    mask : ndarray, shape (H, W) or (B, H, W), bool
        Points are the True pixels (their (row, col) centres, px); images are independent.
    eps : float
        Neighbourhood radius, px (scikit-learn's ``eps``; a distance equal to eps is inside).
    min_samples : int
        Points within ``eps``, the point itself included, that make a core point.
    method : {"grid", "sklearn"}
        ``"grid"``: the exact grid algorithm of this module; ``"sklearn"``: scikit-learn's DBSCAN on
        ``np.argwhere`` of each image (the reference; much slower).

    Returns
    -------
    labels : ndarray, same shape as ``mask``, int
        Cluster of each pixel, 0.. per image, -1 for noise and background. Identical for both
        methods.
    n_clusters : ndarray, shape () or (B,), int
        Number of clusters per image.
    """
    m = _check_args(mask, eps, min_samples)
    single = m.ndim == 2
    batch = m[None] if single else m
    if method == "grid":
        labels, n = _labels_grid(batch, eps, min_samples)
    elif method == "sklearn":
        labels, n = _labels_sklearn(batch, eps, min_samples)
    else:
        raise ValueError(f"unknown DBSCAN method {method!r} (use 'grid' or 'sklearn')")
    if single:
        return labels[0], n[0]
    return labels, n


def _labels_grid(
    batch: NDArray[np.bool_], eps: float, min_samples: int
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    idx, cluster, n = dbscan_grid_points(batch, eps=eps, min_samples=min_samples)
    _, H, W = batch.shape
    start = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.intp)
    labels = np.full(batch.shape, -1, dtype=np.intp)
    labels.ravel()[idx] = cluster - start[idx // (H * W)]
    return labels, n


def _labels_sklearn(
    batch: NDArray[np.bool_], eps: float, min_samples: int
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    from sklearn.cluster import DBSCAN

    labels = np.full(batch.shape, -1, dtype=np.intp)
    n = np.zeros(batch.shape[0], dtype=np.intp)
    for b, image in enumerate(batch):
        points = np.argwhere(image)
        if len(points) == 0:
            continue
        lab = DBSCAN(eps=eps, min_samples=min_samples).fit(points.astype(np.float64)).labels_
        labels[b][image] = lab  # boolean indexing walks the pixels in raster order, as argwhere
        n[b] = int(lab.max()) + 1 if lab.size else 0
    return labels, n
