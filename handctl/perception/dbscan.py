"""Exact DBSCAN for points on a pixel grid, batched over images.

DBSCAN (Ester et al. 1996) on the pixels of a boolean mask, with Euclidean distances between
pixel centres, gives exactly the clusters that :class:`sklearn.cluster.DBSCAN` gives on
``np.argwhere(mask)`` (points in raster order) — not only the same partition and noise set,
the same label numbers too. On a grid the neighbourhood of every point is the same footprint
(the integer offsets with ``hypot(dr, dc) <= eps``), so:

1. **Core points** are the mask pixels whose footprint holds at least ``min_samples`` mask pixels
   (the point itself included, as in scikit-learn): a sum of shifted copies of the mask.
2. **Clusters** are the connected components of the core points, two core points being connected
   when they lie within ``eps`` of each other. For ``eps < 2`` the footprint fits in 3×3 and
   :func:`scipy.ndimage.label` with the footprint as structure does it; larger ``eps`` builds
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

The only work per pixel is a few shifted sums over the mask; the rest runs on the (few) mask
points. ``method="sklearn"`` runs scikit-learn per image instead, as the reference.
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
        raise ShapeError(f"DBSCAN eps must be a positive number of pixels, got {eps!r}")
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
        raise ShapeError(f"DBSCAN min_samples must be a positive integer, got {min_samples!r}")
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
    if B * H * W == 0 or not m.any():
        return empty, empty, np.zeros(B, dtype=np.intp)

    # Pad by the footprint radius so that every shifted view stays inside the array.
    Hp, Wp = H + 2 * r, W + 2 * r
    padded = np.zeros((B, Hp, Wp), dtype=np.uint8)
    padded[:, r : r + H, r : r + W] = m
    counts = _footprint_sum(padded, offsets, r, H, W)
    core = m & (counts >= min_samples)

    core_idx = np.flatnonzero(core)
    if core_idx.size == 0:
        return empty, empty, np.zeros(B, dtype=np.intp)
    comp = _components(core, core_idx, offsets, r)

    # Number clusters by their first core point in raster order (scikit-learn's creation order).
    # core_idx is ascending, so a component's first occurrence in comp is its first point.
    _, first_pos, comp = np.unique(comp, return_index=True, return_inverse=True)
    order = np.argsort(first_pos, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    core_cluster = rank[comp.ravel()]
    cluster_image = core_idx[first_pos[order]] // (H * W)
    clusters_per_image = np.bincount(cluster_image, minlength=B).astype(np.intp)

    # Border points: non-core mask pixels; each takes the lowest cluster number in its footprint.
    other_idx = np.flatnonzero(m & ~core)
    if other_idx.size:
        rank_img = np.full((B, Hp, Wp), _NO_CLUSTER, dtype=np.int32)
        b, rem = np.divmod(core_idx, H * W)
        rr, cc = np.divmod(rem, W)
        rank_img[b, rr + r, cc + r] = core_cluster
        b, rem = np.divmod(other_idx, H * W)
        rr, cc = np.divmod(rem, W)
        base = (b * Hp + rr + r) * Wp + (cc + r)
        flat_off = offsets[:, 0] * Wp + offsets[:, 1]
        reach = rank_img.ravel()[base[:, None] + flat_off[None, :]].min(axis=1)
        is_border = reach != _NO_CLUSTER
        border_idx = other_idx[is_border]
        border_cluster = reach[is_border].astype(np.intp)
        point_index = np.concatenate([core_idx, border_idx])
        point_cluster = np.concatenate([core_cluster, border_cluster])
        sort = np.argsort(point_index, kind="stable")
        point_index, point_cluster = point_index[sort], point_cluster[sort]
    else:
        point_index, point_cluster = core_idx, core_cluster
    return point_index.astype(np.intp), point_cluster.astype(np.intp), clusters_per_image


def _footprint_sum(
    padded: NDArray[np.uint8], offsets: NDArray[np.intp], r: int, H: int, W: int
) -> NDArray[np.int32]:
    """Number of mask pixels in each pixel's footprint; shape (B, H, W)."""
    B = padded.shape[0]
    if len(offsets) == (2 * r + 1) ** 2:
        # A full square footprint is separable: two passes of running sums.
        rows = padded[:, 0:H, :].astype(np.int32)
        for d in range(1, 2 * r + 1):
            rows += padded[:, d : d + H, :]
        out = rows[:, :, 0:W].copy()
        for d in range(1, 2 * r + 1):
            out += rows[:, :, d : d + W]
        return out
    out = np.zeros((B, H, W), dtype=np.int32)
    for dr, dc in offsets:
        out += padded[:, r + dr : r + dr + H, r + dc : r + dc + W]
    return out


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
        raise ShapeError(f"unknown DBSCAN method {method!r} (use 'grid' or 'sklearn')")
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
