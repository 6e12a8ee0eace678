"""Training renders from skinned-mesh scenes and hand-free (negative) crops."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from handctl.errors import ConfigError
from handctl.perception.dataset import (
    NEGATIVE_JOINT_N,
    DataConfig,
    build_dataset,
    render_take,
)
from handctl.session.samples import ViewState

MESH = DataConfig(
    n_takes=1,
    frames_per_take=12,
    takes_per_chunk=1,
    take_duration_s=20.0,
    mesh_fraction=0.5,
    negative_fraction=0.25,
)


@pytest.fixture(scope="module")
def samples() -> object:
    out = render_take(MESH, 0, 32)
    assert out is not None
    return out


def test_mesh_and_negative_frames_are_mixed_with_the_takes_frames(samples: object) -> None:
    neg = samples.view_state == int(ViewState.OUT_OF_VIEW)
    neg &= np.all(samples.heat_weight == 0, axis=1)
    # 3 hand-free frames are asked for; each always yields a crop (the locator's or a random one).
    assert neg.sum() >= 3
    pos = ~neg
    assert pos.sum() >= 5  # most of the 3 world and 6 mesh frames find the hand
    assert np.all(np.isin(np.unique(samples.heat_weight[pos]), [0.0, 0.5, 1.0]))
    assert samples.heat_weight[pos].mean() > 0.3
    assert samples.crops.shape[1:] == (32, 32)
    assert np.all(np.abs(samples.crops.astype(np.float32)) <= 1.0)


def test_negative_samples_carry_no_hand(samples: object) -> None:
    neg = np.all(samples.heat_weight == 0, axis=1) & np.all(
        np.isnan(samples.joints_Sc), axis=(1, 2)
    )
    assert neg.any()
    np.testing.assert_array_equal(samples.joints_n[neg], NEGATIVE_JOINT_N)
    assert np.all(samples.view_state[neg] == int(ViewState.OUT_OF_VIEW))
    # Their crops show a surface, not an empty window.
    assert np.all((samples.crops[neg] < 0.99).mean(axis=(1, 2)) > 0.02)


def test_negative_targets_are_empty(samples: object) -> None:
    import torch

    from handctl.perception.network import NetworkConfig, targets

    neg = np.flatnonzero(np.all(samples.heat_weight == 0, axis=1))
    x = torch.from_numpy(samples.crops[neg].astype(np.float32))[:, None]
    t = targets(
        x,
        torch.from_numpy(samples.joints_n[neg]),
        torch.from_numpy(samples.heat_weight[neg]),
        NetworkConfig(input_size=32),
    )
    assert float(t["heat2d"].abs().max()) == 0.0
    assert float(t["heat3d"].abs().max()) == 0.0


def test_mesh_renders_are_deterministic_and_cached_apart(tmp_path: Path) -> None:
    a = render_take(MESH, 1, 32)
    b = render_take(MESH, 1, 32)
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.crops, b.crops)
    np.testing.assert_array_equal(a.joints_n, b.joints_n)
    cfg = DataConfig(**{**MESH.__dict__, "frames_per_take": 4})
    build_dataset(cfg, tmp_path, input_size=32)
    plain = DataConfig(n_takes=1, frames_per_take=4, takes_per_chunk=1, take_duration_s=20.0)
    names = [p.name for p in tmp_path.glob("*.npz")]
    assert len(names) == 1 and "_m0.5a_q0.25_" in names[0]
    # Without mesh or negative frames the chunk keeps the name (and renders) it always had.
    build_dataset(plain, tmp_path, input_size=32)
    assert any(p.name.endswith("_d20_takes0000-0000.npz") for p in tmp_path.glob("*.npz"))


def test_right_hands_only_is_its_own_cache(tmp_path: Path) -> None:
    """``mesh_left_fraction=0`` (a right-hand network; left hands by mirroring the frame at
    inference) renders other frames than the default 20 % mirrored hands, cached apart."""
    right = DataConfig(**{**MESH.__dict__, "frames_per_take": 8, "mesh_left_fraction": 0.0})
    mixed = DataConfig(**{**MESH.__dict__, "frames_per_take": 8, "mesh_left_fraction": 1.0})
    a, b = render_take(right, 0, 32), render_take(mixed, 0, 32)
    assert a is not None and b is not None
    # The take's own frames come first and are the same; the first mesh frame is the same draw
    # with x -> -x (later ones differ: the renders' noise draws depend on what they show).
    n = min(len(a), len(b))  # a frame the camera did not see is left out of one of them
    same = np.all(a.joints_Sc[:n] == b.joints_Sc[:n], axis=(1, 2))
    first = int(np.argmin(same))
    assert same[:first].all() and not same[first]
    np.testing.assert_allclose(a.joints_Sc[first, :, 0], -b.joints_Sc[first, :, 0], atol=1e-6)
    np.testing.assert_allclose(a.joints_Sc[first, :, 1:], b.joints_Sc[first, :, 1:], atol=1e-6)
    build_dataset(right, tmp_path, input_size=32)
    (name,) = [p.name for p in tmp_path.glob("*.npz")]
    assert "_l0_" in name


def test_every_hand_sample_shows_the_hand_it_is_labelled_with() -> None:
    # Head-mounted views (hands 0.22-0.6 m away) through a D435 and a Kinect v1, which reads
    # nothing nearer than 0.45 m: no sample may pair an empty crop with a hand in its labels
    # (the network would learn to draw a confident hand where the camera saw none).
    cfg = DataConfig(
        **{
            **MESH.__dict__,
            "frames_per_take": 30,
            "mesh_fraction": 1.0,
            "negative_fraction": 0.0,
            "mesh_view": "egocentric",
            "noise_models": "d435,kinect_v1",
        }
    )
    out = render_take(cfg, 0, 32)
    assert out is not None and len(out) >= 20
    seen = (out.crops.astype(np.float32) < 0.99).mean(axis=(1, 2))
    assert np.all(seen > 0.02), np.sort(seen)[:5]


def test_a_scene_is_seen_through_a_camera_whose_range_holds_the_hand() -> None:
    from handctl.perception.dataset import _camera_for
    from handctl.sim.depth_render import DepthNoise

    noises = [DepthNoise.preset(n) for n in ("d435", "kinect_v1", "sr300")]
    rng = np.random.default_rng(0)
    near, far = np.full((23, 3), 0.3), np.full((23, 3), 2.0)
    assert all(_camera_for(near, noises, rng).min_range_m < 0.3 for _ in range(50))
    assert all(_camera_for(far, noises, rng).max_range_m > 2.0 for _ in range(50))
    picks = {_camera_for(np.full((23, 3), 0.7), noises, rng).field_seed for _ in range(200)}
    assert len(picks) == 3  # at arm's length every camera sees the hand
    # No camera sees it: any of them (the frame is then left out if it shows nothing).
    assert _camera_for(np.full((23, 3), 20.0), noises, rng) in noises


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("mesh_fraction", 1.5, "mesh_fraction"),
        ("negative_fraction", 0.8, "exceed"),
        ("mesh_view", "overhead", "mesh_view"),
        ("noise_models", "d435,kinect_v9", "unknown presets"),
        ("mesh_left_fraction", -0.1, "mesh_left_fraction"),
        ("mesh_open_prob", 1.1, "mesh_open_prob"),
    ],
)
def test_bad_scene_options_raise_config_error(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        DataConfig(**{**MESH.__dict__, field: value})
