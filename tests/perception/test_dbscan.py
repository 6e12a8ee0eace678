"""The grid DBSCAN gives exactly scikit-learn's clusters (same labels, same noise)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import ndimage

from handctl.errors import ShapeError
from handctl.perception.dbscan import dbscan_grid_points, dbscan_mask, footprint_offsets

EPS_VALUES = (0.5, 1.0, 1.2, 1.5, 2.0, 2.5, 3.0)
MIN_SAMPLES = (1, 2, 4, 5, 9)


def _both(mask: np.ndarray, eps: float, min_samples: int) -> None:
    ours, n_ours = dbscan_mask(mask, eps=eps, min_samples=min_samples)
    ref, n_ref = dbscan_mask(mask, eps=eps, min_samples=min_samples, method="sklearn")
    np.testing.assert_array_equal(ours, ref, err_msg=f"eps={eps} min_samples={min_samples}")
    np.testing.assert_array_equal(n_ours, n_ref)


def _random_masks(seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(6):
        h, w = (int(v) for v in rng.integers(6, 36, 2))
        smooth = ndimage.gaussian_filter(rng.random((h, w)), rng.uniform(0.6, 2.5))
        m = smooth > np.quantile(smooth, rng.uniform(0.3, 0.9))
        m |= rng.random((h, w)) < rng.uniform(0.0, 0.15)  # specks: noise and border points
        out.append(m)
        out.append(rng.random((h, w)) < rng.uniform(0.05, 0.6))
    return out


def _structured_masks() -> list[np.ndarray]:
    yy, xx = np.mgrid[:30, :30]
    r = np.hypot(yy - 14.5, xx - 14.5)
    line = np.zeros((20, 20), bool)
    line[10, 2:18] = True
    diag = np.eye(20, dtype=bool)
    checker = (yy + xx) % 2 == 0
    two_blobs = (np.hypot(yy - 8, xx - 8) < 5) | (np.hypot(yy - 20, xx - 21) < 6)
    return [
        np.zeros((10, 12), bool),
        np.ones((9, 7), bool),
        (r > 6) & (r < 9),  # ring
        (r > 6) & (r < 7.5),  # thin ring
        line,
        diag,
        checker,
        two_blobs,
        two_blobs & (yy % 3 != 0),  # striped blobs: many border points
        np.ones((1, 15), bool),
        np.ones((15, 1), bool),
    ]


@pytest.mark.parametrize("seed", range(4))
def test_same_labels_as_sklearn_on_random_masks(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    for mask in _random_masks(seed):
        eps = float(rng.choice(EPS_VALUES))
        for min_samples in MIN_SAMPLES:
            _both(mask, eps, min_samples)


def test_same_labels_as_sklearn_on_structured_masks() -> None:
    for mask in _structured_masks():
        for eps in EPS_VALUES:
            for min_samples in (1, 3, 5, 9):
                _both(mask, eps, min_samples)


@settings(max_examples=150, deadline=None)
@given(
    mask=arrays(np.bool_, st.tuples(st.integers(1, 12), st.integers(1, 12))),
    eps=st.sampled_from((*EPS_VALUES, 1.4142135623730951, 2.8284271247461903)),
    min_samples=st.integers(1, 7),
)
def test_same_labels_as_sklearn_property(mask: np.ndarray, eps: float, min_samples: int) -> None:
    _both(mask, eps, min_samples)


def _bridge(first_cluster_on_left: bool) -> tuple[np.ndarray, tuple[int, int]]:
    """Two 3-wide blocks ending on row 5, one pixel below the gap between them.

    The bridge pixel (6, 3) has 3 points in its 3×3 neighbourhood, so it is not a core point,
    but (5, 2) and (5, 4) are core points of the two blocks: it is a border point of both
    clusters (eps = 1.5, min_samples = 5). The block that starts on the higher row holds the
    first core point in raster order.
    """
    m = np.zeros((8, 9), bool)
    left_top = 2 if first_cluster_on_left else 3
    right_top = 3 if first_cluster_on_left else 2
    m[left_top:6, 0:3] = True
    m[right_top:6, 4:7] = True
    bridge = (6, 3)
    m[bridge] = True
    return m, bridge


@pytest.mark.parametrize("left_first", [True, False])
def test_border_point_reachable_from_two_clusters_joins_the_first_created(
    left_first: bool,
) -> None:
    mask, bridge = _bridge(left_first)
    labels, n = dbscan_mask(mask, eps=1.5, min_samples=5)
    ref, _ = dbscan_mask(mask, eps=1.5, min_samples=5, method="sklearn")
    np.testing.assert_array_equal(labels, ref)
    assert n == 2
    # Both squares' corner pixels next to the bridge are core points, the bridge is not.
    left = labels[mask & (np.arange(9)[None, :] < 3)]
    right = labels[mask & (np.arange(9)[None, :] > 3) & (np.arange(9)[None, :] < 7)]
    assert len(set(left.tolist())) == 1 and len(set(right.tolist())) == 1
    # Cluster 0 is the one whose first core point comes first in raster order; the bridge joins it.
    first = left[0] if left_first else right[0]
    assert first == 0
    assert labels[bridge] == 0


def test_batch_images_are_independent() -> None:
    # Masks touching across the image boundary of the stack must not merge.
    a = np.zeros((6, 6), bool)
    a[3:, :] = True
    b = np.zeros((6, 6), bool)
    b[:3, :] = True
    stack = np.stack([a, b, a])
    labels, n = dbscan_mask(stack, eps=1.5, min_samples=3)
    for i, m in enumerate(stack):
        single, n_single = dbscan_mask(m, eps=1.5, min_samples=3)
        np.testing.assert_array_equal(labels[i], single)
        assert n[i] == n_single == 1


def test_point_lists_match_label_images() -> None:
    mask = np.stack(_random_masks(7)[:1] * 3)
    idx, cluster, n = dbscan_grid_points(mask, eps=2.0, min_samples=4)
    labels, n2 = dbscan_mask(mask, eps=2.0, min_samples=4)
    np.testing.assert_array_equal(n, n2)
    np.testing.assert_array_equal(idx, np.flatnonzero(labels >= 0))
    # Global cluster numbers: image b's clusters follow those of the images before it.
    start = np.concatenate([[0], np.cumsum(n)[:-1]])
    img = idx // mask[0].size
    np.testing.assert_array_equal(cluster, labels.ravel()[idx] + start[img])


def test_footprint() -> None:
    assert len(footprint_offsets(0.5)) == 1
    assert len(footprint_offsets(1.0)) == 5
    assert len(footprint_offsets(1.5)) == 9
    assert len(footprint_offsets(2.0)) == 13
    # A distance equal to eps is inside (scikit-learn's radius query is inclusive).
    assert len(footprint_offsets(float(np.hypot(1, 1)))) == 9


@pytest.mark.parametrize(
    ("mask", "kwargs", "error"),
    [
        (np.zeros((4, 4), dtype=np.uint8), {}, ShapeError),
        (np.zeros((2, 2, 2, 2), dtype=bool), {}, ShapeError),
        (np.zeros((4, 4), dtype=bool), {"eps": 0.0}, ValueError),
        (np.zeros((4, 4), dtype=bool), {"eps": float("nan")}, ValueError),
        (np.zeros((4, 4), dtype=bool), {"min_samples": 0}, ValueError),
        (np.zeros((4, 4), dtype=bool), {"method": "kmeans"}, ValueError),
    ],
)
def test_bad_input(mask: np.ndarray, kwargs: dict, error: type[Exception]) -> None:
    """A mask of the wrong kind is a ShapeError; a setting out of range a ValueError (and not
    a ShapeError: the array was right)."""
    with pytest.raises(error) as raised:
        dbscan_mask(mask, **kwargs)
    assert (raised.type is ShapeError) == (error is ShapeError)
