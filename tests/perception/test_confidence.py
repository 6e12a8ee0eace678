"""Heatmap confidence (paper Sec. 4.1): Table 2, constructed heatmaps, ambiguity rules, Fig. 3."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from handctl.body.hand import FINGER_CHAINS, JOINT_NAMES
from handctl.errors import ShapeError
from handctl.perception.confidence import (
    ConfidenceParams,
    HeatmapFeatures,
    _local_maxima,
    _maxima_features,
    _resample_matrix,
    alpha_from_kappa,
    ambiguity,
    heatmap_features,
    joint_confidences,
    kappa_alpha,
    plot_confidence_figure,
)
from handctl.perception.dbscan import dbscan_mask


def gaussian(n: int, centre: tuple[float, float], sigma: float, amp: float = 1.0) -> np.ndarray:
    """An (n, n) Gaussian blob; centre (row, col) and sigma in px."""
    yy, xx = np.mgrid[:n, :n].astype(np.float64)
    return amp * np.exp(-((yy - centre[0]) ** 2 + (xx - centre[1]) ** 2) / (2.0 * sigma**2))


# ----------------------------------------------------------------------------- Eq. 6-7, Table 2


@pytest.mark.parametrize(
    ("row", "alpha"),
    [
        ((10.53, 4, 1028.45, 12.31, 5.62), 0.018),
        ((8.97, 1, 482.367, 8.11, 2.85), 0.100),
        ((8.40, 1, 204.43, 1.0, 1.0), 0.763),
        ((8.19, 1, 145.21, 1.0, 1.0), 0.917),
    ],
)
def test_table2_rows(row: tuple[float, ...], alpha: float) -> None:
    kappa, a = kappa_alpha(*row, k=1000)
    assert kappa == pytest.approx(math.prod(row))
    assert round(a, 3) == alpha


def test_alpha_from_kappa() -> None:
    assert alpha_from_kappa(999.0) == 1.0
    assert alpha_from_kappa(1000.0) == 1.0
    assert alpha_from_kappa(4000.0) == pytest.approx(0.5)
    assert alpha_from_kappa(400.0, k=100.0) == pytest.approx(0.5)
    assert alpha_from_kappa(math.inf) == 0.0
    assert alpha_from_kappa(math.nan) == 0.0
    with pytest.raises(ValueError):
        alpha_from_kappa(10.0, k=0.0)


# ----------------------------------------------------------------------------- Eq. 3-5


def test_single_maximum_gives_one() -> None:
    assert _maxima_features(np.array([[3.0, 4.0]]), np.array([0.7])) == (1.0, 1.0)


def test_two_equal_maxima() -> None:
    f_lm, f_d = _maxima_features(np.array([[0.0, 0.0], [6.0, 8.0]]), np.array([0.5, 0.5]))
    rho = 10.0 * 0.5 * 0.5
    assert f_lm == pytest.approx(2.0 ** (1.0 + rho))
    assert f_d == pytest.approx(math.log(10.0 / 2.0))


def test_dominant_maximum_weighs_less_than_equal_ones() -> None:
    p = np.array([[0.0, 0.0], [0.0, 30.0]])
    f_lm, _ = _maxima_features(p, np.array([1.0, 0.01]))
    rho = 10.0 * (1.0 / 1.01) * (0.01 / 1.01)
    assert f_lm == pytest.approx(2.0 ** (1.0 + rho))
    assert f_lm < _maxima_features(p, np.array([1.0, 1.0]))[0]


def test_three_maxima() -> None:
    p = np.array([[0.0, 0.0], [0.0, 40.0], [30.0, 0.0]])
    f_lm, f_d = _maxima_features(p, np.array([1.0, 1.0, 1.0]))
    assert f_lm == pytest.approx(3.0 ** (1.0 + 100.0 / 27.0))
    assert f_d == pytest.approx(math.log((40.0 + 30.0 + 50.0) / 3.0))


def test_f_d_is_never_below_one_for_several_maxima() -> None:
    # log(2 / 2) = 0 would rate two touching maxima more confident than one.
    _, f_d = _maxima_features(np.array([[0.0, 0.0], [0.0, 2.0]]), np.array([1.0, 1.0]))
    assert f_d == 1.0


# ----------------------------------------------------------------------------- constructed maps


def test_sharp_peak_is_confident() -> None:
    f = heatmap_features(gaussian(64, (30.0, 37.0), 2.0))
    assert f.alpha >= 0.9
    assert (f.n_c, len(f.maxima), f.f_lm, f.f_d) == (1, 1, 1.0, 1.0)
    np.testing.assert_array_equal(f.maxima[0], [30, 37])


def test_sharp_peak_with_network_noise_is_confident() -> None:
    rng = np.random.default_rng(0)
    h = gaussian(48, (20.0, 27.0), 1.8) + rng.normal(0.0, 0.03, (48, 48))
    assert heatmap_features(h).alpha >= 0.9


def test_several_spread_clusters_are_ambiguous() -> None:
    h = (
        gaussian(64, (10, 10), 5.0)
        + gaussian(64, (50, 50), 5.0)
        + gaussian(64, (12, 52), 5.0, 0.8)
        + gaussian(64, (50, 12), 5.0, 0.7)
    )
    f = heatmap_features(h)
    assert f.alpha <= 0.1
    assert f.n_c == 4
    assert len(f.maxima) == 4


def test_uniform_noise_is_ambiguous() -> None:
    h = np.random.default_rng(1).random((64, 64))
    assert heatmap_features(h).alpha <= 0.1


def test_two_far_peaks_less_confident_than_two_close_ones() -> None:
    close = gaussian(64, (32, 26), 2.0) + gaussian(64, (32, 38), 2.0)
    far = gaussian(64, (32, 6), 2.0) + gaussian(64, (32, 58), 2.0)
    f_close, f_far = heatmap_features(close), heatmap_features(far)
    assert len(f_close.maxima) == len(f_far.maxima) == 2
    assert f_far.f_d > f_close.f_d
    assert f_far.alpha < f_close.alpha


def test_wider_peak_less_confident_than_narrow_one() -> None:
    feats = [heatmap_features(gaussian(64, (31.0, 33.0), s)) for s in (2.0, 4.0, 6.0, 9.0, 13.0)]
    kappas = [f.kappa for f in feats]
    alphas = [f.alpha for f in feats]
    assert all(a < b for a, b in itertools.pairwise(kappas))
    assert all(a >= b for a, b in itertools.pairwise(alphas))
    assert alphas[-1] < alphas[0]
    assert feats[-1].f_cov > feats[0].f_cov
    assert feats[-1].f_bbg > feats[0].f_bbg


def test_weak_second_peak_less_ambiguous_than_equal_one() -> None:
    base = gaussian(64, (20, 20), 2.5)
    weak = heatmap_features(base + gaussian(64, (44, 44), 2.5, 0.3))
    equal = heatmap_features(base + gaussian(64, (44, 44), 2.5, 1.0))
    assert len(weak.maxima) == len(equal.maxima) == 2
    assert weak.f_lm < equal.f_lm
    assert weak.alpha > equal.alpha


@pytest.mark.parametrize(
    "h",
    [
        np.zeros((64, 64)),
        np.full((48, 48), 3.5),
        np.full((32, 32), np.nan),
        np.where(np.eye(40, dtype=bool), np.inf, 0.0),
        np.zeros((2, 2)),
    ],
    ids=["zero", "constant", "nan", "inf", "tiny-zero"],
)
def test_degenerate_maps_have_zero_confidence(h: np.ndarray) -> None:
    f = heatmap_features(h)
    assert f.alpha == 0.0
    assert f.kappa == math.inf
    assert f.degenerate
    assert f.n_c == 0 and len(f.maxima) == 0
    values = [v for key, v in f.as_dict().items() if key != "kappa"]
    assert all(math.isfinite(v) for v in values)


def test_nan_in_a_peaked_map_is_degenerate_not_a_crash() -> None:
    h = gaussian(64, (30, 30), 2.0)
    h[5, 5] = np.nan
    assert heatmap_features(h).alpha == 0.0


def test_invariant_to_value_scale_and_offset() -> None:
    h = gaussian(64, (22, 40), 4.0) + gaussian(64, (45, 15), 3.0, 0.5)
    ref = heatmap_features(h)
    for a, b in ((1e-3, 0.0), (250.0, -7.0), (1.0, 1e3)):
        other = heatmap_features(a * h + b)
        assert other.alpha == pytest.approx(ref.alpha, rel=1e-4)
        assert other.n_c == ref.n_c
        np.testing.assert_array_equal(other.maxima, ref.maxima)


@pytest.mark.parametrize("rel_sigma", [0.04, 0.1, 0.16])
def test_independent_of_heatmap_size(rel_sigma: float) -> None:
    alphas = [
        heatmap_features(gaussian(n, (0.45 * n, 0.55 * n), rel_sigma * n)).alpha
        for n in (32, 48, 64, 96)
    ]
    assert max(alphas) - min(alphas) <= 0.05


def test_background_colour_is_eq1() -> None:
    # Half of the map at the maximum, half at the minimum: mean 65535 / 2 once rescaled.
    h = np.zeros((40, 40))
    h[:, :20] = 5.0
    f = heatmap_features(h)
    assert f.f_bbg == pytest.approx(math.log(65535.0 / 2.0))


def test_clusters_are_sklearn_dbscan_of_the_thresholded_filtered_map() -> None:
    p = ConfidenceParams()
    h = (
        gaussian(64, (15, 15), 3.0)
        + gaussian(64, (45, 40), 6.0, 0.7)
        + np.random.default_rng(3).normal(0.0, 0.05, (64, 64))
    )
    f = heatmap_features(h, params=p)
    ref, n_ref = dbscan_mask(
        f.filtered >= p.point_threshold,
        eps=p.eps_px,
        min_samples=p.min_samples,
        method="sklearn",
    )
    np.testing.assert_array_equal(f.cluster_labels, ref)
    assert f.n_c == n_ref >= 2
    # Eq. 2 from the labels: sum of covariance traces, grid px scaled to reference px.
    s2 = (p.reference_px / p.grid_px) ** 2
    expected = sum(
        np.trace(np.cov(np.argwhere(f.cluster_labels == c).T, ddof=0)) * s2 for c in range(f.n_c)
    )
    assert f.f_cov == pytest.approx(expected)


def test_sklearn_path_gives_the_same_features() -> None:
    rng = np.random.default_rng(5)
    maps = np.stack(
        [
            gaussian(48, rng.uniform(5, 43, 2), rng.uniform(1.5, 6))
            + gaussian(48, rng.uniform(5, 43, 2), rng.uniform(1.5, 6), rng.uniform(0, 1))
            + rng.normal(0, 0.03, (48, 48))
            for _ in range(6)
        ]
    )
    a, fa = joint_confidences(maps)
    b, fb = joint_confidences(maps, method="sklearn")
    np.testing.assert_array_equal(a, b)
    for x, y in zip(fa, fb, strict=True):
        assert x.as_dict() == y.as_dict()
        np.testing.assert_array_equal(x.cluster_labels, y.cluster_labels)


def test_filter_equals_repeated_blur_and_rescale() -> None:
    p = ConfidenceParams()
    rng = np.random.default_rng(2)
    h = gaussian(64, (20, 30), 3.0) + 0.4 * gaussian(64, (44, 14), 5.0) + rng.random((64, 64)) * 0.2
    x = h.copy()
    for _ in range(p.blur_iterations):
        x = ndimage.gaussian_filter(x, p.blur_sigma_px, mode="reflect")
        x = (x - x.min()) / (x.max() - x.min())
    np.testing.assert_allclose(heatmap_features(h, params=p).filtered, x, atol=2e-6)


@pytest.mark.parametrize(("n_in", "n_out"), [(32, 64), (48, 64), (96, 64), (64, 64), (7, 5)])
def test_resample_matrix(n_in: int, n_out: int) -> None:
    m = _resample_matrix(n_in, n_out)
    assert m.shape == (n_out, n_in)
    assert (m >= 0).all()
    np.testing.assert_allclose(m.sum(axis=1), 1.0)
    # A linear ramp stays a ramp over the same extent (pixel-centre aligned both ways).
    ramp = (np.arange(n_in) + 0.5) / n_in
    out = m @ ramp
    expected = (np.arange(n_out) + 0.5) / n_out
    if n_out >= n_in:
        # Linear interpolation is exact on a ramp, except where it clamps at the borders.
        inner = slice(1, -1) if n_out > n_in else slice(None)
        np.testing.assert_allclose(out[inner], expected[inner], atol=1e-12)
    else:
        # Area averaging: within the quantisation of a piecewise-constant input, and it keeps
        # the mean (every input pixel contributes its full area).
        np.testing.assert_allclose(out, expected, atol=0.5 / n_in)
        np.testing.assert_allclose(m.sum(axis=0), n_out / n_in)


def test_local_maxima_plateau_counts_once_at_its_first_pixel() -> None:
    f = np.zeros((2, 16, 16), dtype=np.float32)
    f[0, 4:6, 3:6] = 1.0  # a 2×3 plateau
    f[0, 12, 12] = 0.5  # a lower, separate peak
    f[0, 12, 2] = 0.1  # below the threshold
    f[1, 8, 8:12] = 0.7  # a 1×4 ridge
    rc, img, val = _local_maxima(f, ConfidenceParams())
    np.testing.assert_array_equal(img, [0, 0, 1])
    np.testing.assert_array_equal(rc, [[4, 3], [12, 12], [8, 8]])
    np.testing.assert_allclose(val, [1.0, 0.5, 0.7])


def test_plateau_counts_once() -> None:
    # Centred between four pixels: four equal maxima in value, one peak.
    f = heatmap_features(gaussian(64, (31.5, 31.5), 2.0))
    assert len(f.maxima) == 1
    assert f.f_lm == 1.0


def test_joint_confidences_matches_single_maps_and_any_size() -> None:
    rng = np.random.default_rng(4)
    maps = np.stack(
        [gaussian(40, rng.uniform(5, 35, 2), rng.uniform(1.0, 10.0)) for _ in range(23)]
    )
    maps[3] = 0.0
    alpha, feats = joint_confidences(maps)
    assert alpha.shape == (23,) and len(feats) == 23
    assert ((alpha >= 0) & (alpha <= 1)).all()
    assert alpha[3] == 0.0
    for j in (0, 3, 11, 22):
        single = heatmap_features(maps[j])
        assert single.as_dict() == feats[j].as_dict()
        assert isinstance(feats[j], HeatmapFeatures)
    assert feats[0].filtered.shape == feats[0].cluster_labels.shape == (64, 64)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((4, 4, 4, 4)), np.zeros(10), np.zeros((1, 8)), np.zeros((4, 4), dtype=complex)],
)
def test_bad_heatmap_shapes(bad: np.ndarray) -> None:
    with pytest.raises(ShapeError):
        heatmap_features(bad)


def test_bad_batch_shapes() -> None:
    with pytest.raises(ShapeError):
        joint_confidences(np.zeros((8, 8)))
    with pytest.raises(ValueError):
        joint_confidences(np.zeros((0, 8, 8)))
    with pytest.raises(ValueError):
        ConfidenceParams(point_threshold=1.5)


# ----------------------------------------------------------------------------- ambiguity


def _alpha_with(per_finger: dict[int, list[float]], rest: float = 1.0) -> np.ndarray:
    a = np.full(len(JOINT_NAMES), rest)
    for finger, values in per_finger.items():
        a[FINGER_CHAINS[finger]] = values
    return a


def test_confident_hand_is_not_ambiguous() -> None:
    amb = ambiguity(np.ones(23))
    assert not amb.finger_ambiguous.any()
    assert not amb.hand_ambiguous
    assert amb.n_low == 0
    assert amb.finger_ambiguous.shape == (5,)


def test_no_hand_is_ambiguous_everywhere() -> None:
    amb = ambiguity(np.zeros(23))
    assert amb.finger_ambiguous.all() and amb.hand_ambiguous and amb.n_low == 23


def test_finger_rule_two_low_joints() -> None:
    # Two joints just below 0.4 (mean 0.695 ≥ 0.6): ambiguous by the count rule alone.
    amb = ambiguity(_alpha_with({1: [0.39, 0.39, 1.0, 1.0]}))
    np.testing.assert_array_equal(amb.finger_ambiguous, [False, True, False, False, False])
    # One low joint is not enough.
    assert not ambiguity(_alpha_with({1: [0.39, 1.0, 1.0, 1.0]})).finger_ambiguous.any()
    # Exactly 0.4 is not low.
    assert not ambiguity(_alpha_with({1: [0.4, 0.4, 1.0, 1.0]})).finger_ambiguous.any()


def test_finger_rule_mean() -> None:
    at = [0.6, 0.6, 0.6, 0.6]
    assert np.mean(at) == 0.6
    assert not ambiguity(_alpha_with({4: at})).finger_ambiguous.any()
    below = [0.59, 0.59, 0.59, 0.59]  # no joint below 0.4, mean below 0.6
    np.testing.assert_array_equal(
        ambiguity(_alpha_with({4: below})).finger_ambiguous, [False, False, False, False, True]
    )


def test_hand_rule_fingers() -> None:
    low_finger = [0.3, 0.3, 1.0, 1.0]
    four = ambiguity(_alpha_with(dict.fromkeys(range(4), low_finger)))
    assert four.finger_ambiguous.sum() == 4 and not four.hand_ambiguous
    five = ambiguity(_alpha_with(dict.fromkeys(range(5), low_finger)))
    assert five.finger_ambiguous.sum() == 5 and five.hand_ambiguous


def test_hand_rule_low_joints() -> None:
    lo = 0.39
    non_finger = [i for i in range(23) if i not in FINGER_CHAINS]
    # 14 low joints, 4 ambiguous fingers: not ambiguous.
    a = _alpha_with(
        {
            0: [lo, lo, lo, 1.0],
            1: [lo, lo, lo, 1.0],
            2: [lo, lo, 1.0, 1.0],
            3: [lo, lo, 1.0, 1.0],
            4: [lo, 1.0, 1.0, 1.0],
        }
    )
    a[non_finger] = lo
    amb = ambiguity(a)
    assert amb.n_low == 14 and amb.finger_ambiguous.sum() == 4 and not amb.hand_ambiguous
    # 15 low joints, still 4 ambiguous fingers: ambiguous.
    b = _alpha_with({f: [lo, lo, lo, 1.0] for f in range(4)})
    b[non_finger] = lo
    amb = ambiguity(b)
    assert amb.n_low == 15 and amb.finger_ambiguous.sum() == 4 and amb.hand_ambiguous


def test_ambiguity_bad_input() -> None:
    with pytest.raises(ShapeError):
        ambiguity(np.ones(22))
    with pytest.raises(ShapeError):
        ambiguity(np.full(23, np.nan))


# ----------------------------------------------------------------------------- Fig. 3


def test_figure_writes_four_rows(tmp_path: Path) -> None:
    import matplotlib.image as mpimg

    maps = [
        gaussian(48, (20, 24), 2.0),
        gaussian(48, (10, 10), 3.0) + gaussian(48, (36, 38), 4.0, 0.8),
        np.random.default_rng(0).random((48, 48)),
    ]
    feats = [heatmap_features(m) for m in maps]
    out = plot_confidence_figure(
        maps, feats, ["index_j3", "thumb_j2", "palm"], tmp_path / "f/fig3.png"
    )
    assert out == tmp_path / "f" / "fig3.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(out)[..., :3]
    assert img.shape[0] > img.shape[1]  # 4 rows of 3 square panels
    # Each of the four row bands holds drawn content (not just the white page).
    bands = np.array_split(img, 4, axis=0)
    assert all((band < 0.9).mean() > 0.05 for band in bands)
    with pytest.raises(ShapeError):
        plot_confidence_figure(maps, feats[:2], ["a", "b", "c"], tmp_path / "bad.png")
