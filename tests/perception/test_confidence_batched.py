"""The inference path of the heatmap confidence: :func:`heatmap_alphas` (many maps in one
vectorised pass) gives the α of :func:`joint_confidences`, and the sparse local-maxima search
finds the pixels a dense maximum filter finds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from handctl.errors import ShapeError
from handctl.perception.confidence import (
    ConfidenceParams,
    _local_maxima,
    heatmap_alphas,
    joint_confidences,
)


def _maps(rng: np.random.Generator, n: int, size: int = 32) -> np.ndarray:
    """Network-like heatmaps: one to four blobs of varied width and height, plus ripple."""
    yy, xx = np.mgrid[:size, :size].astype(np.float64)
    out = np.zeros((n, size, size))
    for i in range(n):
        for _ in range(int(rng.integers(1, 5))):
            c = rng.uniform(0, size, 2)
            s = rng.uniform(0.8, 6.0)
            out[i] += rng.uniform(0.1, 1.0) * np.exp(-((yy - c[0]) ** 2 + (xx - c[1]) ** 2) / s**2)
        out[i] += rng.uniform(0, 0.08) * rng.random((size, size))
    return out.astype(np.float32)


def test_same_alpha_as_joint_confidences() -> None:
    rng = np.random.default_rng(11)
    maps = _maps(rng, 230)  # more than one block of the vectorised pass
    maps[5] = 0.0  # flat: degenerate
    maps[6] = (np.add.outer(np.arange(32), np.arange(32)) % 2).astype(np.float32)  # ripple
    maps[7, 3, 4] = np.nan
    ref = np.concatenate([joint_confidences(maps[i : i + 23])[0] for i in range(0, 230, 23)])
    got = heatmap_alphas(maps)
    np.testing.assert_array_equal(got, ref)
    assert got[5] == 0.0 and got[7] == 0.0 and got[6] < 0.1
    # A real spread of confidences, not all 0 or 1.
    assert 0.2 < np.mean(ref > 0.5) < 0.95
    # Leading dimensions are kept; a float64 stack and other sizes work the same.
    np.testing.assert_allclose(
        heatmap_alphas(maps[:46].reshape(2, 23, 32, 32)), got[:46].reshape(2, 23), atol=1e-12
    )
    big = _maps(rng, 23, size=48).astype(np.float64)
    np.testing.assert_allclose(heatmap_alphas(big), joint_confidences(big)[0], atol=1e-12)
    assert heatmap_alphas(np.zeros((0, 23, 32, 32))).shape == (0, 23)


def test_bad_input() -> None:
    with pytest.raises(ShapeError):
        heatmap_alphas(np.zeros(5))
    with pytest.raises(ShapeError):
        heatmap_alphas(np.zeros((3, 1, 8)))


def _dense_maxima(f: np.ndarray, params: ConfidenceParams) -> np.ndarray:
    """Reference: equal to the maximum filter (-inf outside) and above the threshold, a plateau
    kept at its first pixel in raster order; flat indices."""
    r = params.maxima_radius_px
    size = (1, 2 * r + 1, 2 * r + 1)
    peak = (f == ndimage.maximum_filter(f, size=size, mode="constant", cval=-np.inf)) & (
        f >= params.maxima_threshold
    )
    keep = peak.copy()
    G = f.shape[1]
    for j, y, x in np.argwhere(peak):
        for dy in range(-r, 1):
            for dx in range(-r, r + 1):
                if (dy, dx) >= (0, 0):
                    continue
                yy, xx = y + dy, x + dx
                if 0 <= yy < G and 0 <= xx < G and peak[j, yy, xx]:
                    keep[j, y, x] = False
    return np.flatnonzero(keep)


@pytest.mark.parametrize("radius", [1, 2])
def test_sparse_maxima_match_a_dense_maximum_filter(radius: int) -> None:
    rng = np.random.default_rng(radius)
    params = ConfidenceParams(maxima_radius_px=radius)
    f = rng.random((6, 20, 20)).astype(np.float32)
    f[0, 4:6, 7:9] = 1.0  # a plateau
    f[1, 0, :] = 1.0  # a plateau along the border
    f[2] = np.round(f[2] * 4) / 4  # many ties
    rc, img, val = _local_maxima(f, params)
    G = f.shape[1]
    flat = img * G * G + rc[:, 0] * G + rc[:, 1]
    np.testing.assert_array_equal(flat, _dense_maxima(f, params))
    np.testing.assert_array_equal(val, f.reshape(-1)[flat])
