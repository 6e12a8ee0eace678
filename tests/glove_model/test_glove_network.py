"""The networks of Fig. 4: shapes, bad input, gradients, the frozen base of side-tuning."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handctl.body import N_ANGLES
from handctl.errors import ShapeError
from handctl.glove_model.network import (
    GloveNetConfig,
    build_base,
    build_side_tuned,
    count_parameters,
)
from handctl.glove_model.reference import simulated_layout

SMALL = GloveNetConfig(conv1=4, conv2=8, fc1=32, fc2=32, fc3=16, side_conv=2, side_fc=8)


def _readings(n: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.tensor(rng.normal(42.0, 8.0, (n, 44)), dtype=torch.float32)


def _base(cfg: GloveNetConfig = SMALL) -> torch.nn.Module:
    torch.manual_seed(0)
    mean, std = np.full(44, 42.0), np.full(44, 8.0)
    return build_base(cfg, simulated_layout(), mean, std)


def test_shapes_layers_and_size() -> None:
    base = _base()
    assert base(_readings(5)).shape == (5, N_ANGLES)
    convs = [m for m in base.modules() if isinstance(m, torch.nn.Conv2d)]
    fcs = [m for m in base.modules() if isinstance(m, torch.nn.Linear)]
    assert len(convs) == 2 and len(fcs) == 4  # Fig. 4a
    side = build_side_tuned(SMALL, base)
    assert side(_readings(3)).shape == (3, N_ANGLES)
    assert sum(isinstance(m, torch.nn.Conv2d) for m in side.side.modules()) == 1
    assert sum(isinstance(m, torch.nn.Linear) for m in side.side.modules()) == 2
    assert sum(isinstance(m, torch.nn.Conv1d) for m in side.post.modules()) == 2
    # The default base stays small enough to ship (a few MB of float32).
    n = count_parameters(_base(GloveNetConfig()))
    assert 1e5 < n < 1.5e6


def test_input_goes_onto_the_glove_grid_normalised() -> None:
    base = _base()
    x = _readings(2)
    grid = base.input(x)
    assert grid.shape == (2, 1, 6, 10)
    cells = simulated_layout().flat_cells()
    np.testing.assert_allclose(
        grid.reshape(2, -1)[:, cells].numpy(), ((x - 42.0) / 8.0).numpy(), rtol=1e-6
    )
    empty = np.setdiff1d(np.arange(60), cells)
    assert float(grid.reshape(2, -1)[:, empty].abs().max()) == 0.0


@pytest.mark.parametrize(
    "x",
    [
        torch.zeros(2, 43),
        torch.zeros(2, 44, 1),
        torch.zeros(2, 44, dtype=torch.int64),
    ],
)
def test_bad_input_raises_shape_error(x: object) -> None:
    with pytest.raises(ShapeError):
        _base()(x)


def test_an_array_instead_of_a_tensor_is_a_type_error() -> None:
    with pytest.raises(TypeError, match="float tensor"):
        _base()(np.zeros((2, 44), dtype=np.float32))


def test_nan_readings_are_rejected_not_propagated() -> None:
    x = _readings(4)
    x[2, 7] = float("nan")
    with pytest.raises(ShapeError, match="non-finite readings in 1 of 4 rows"):
        _base()(x)
    with pytest.raises(ShapeError, match="non-finite"):
        build_side_tuned(SMALL, _base())(x)


def test_bad_normalisation_and_sizes() -> None:
    with pytest.raises(ShapeError):
        build_base(SMALL, simulated_layout(), np.zeros(44), np.zeros(44))
    with pytest.raises(ShapeError):
        build_base(SMALL, simulated_layout(), np.zeros(40), np.ones(40))
    with pytest.raises(ValueError, match="post_kernel"):
        GloveNetConfig(post_kernel=2)


def test_gradients_reach_every_base_parameter() -> None:
    base = _base()
    loss = (base(_readings(8)) ** 2).mean()
    loss.backward()
    for name, p in base.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name


def test_side_tuned_starts_at_the_base_and_trains_only_side_and_post() -> None:
    base = _base()
    side = build_side_tuned(SMALL, base)
    x = _readings(6)
    with torch.no_grad():
        torch.testing.assert_close(side(x), base(x))  # zero-initialised last post layer
    assert all(not p.requires_grad for p in side.base.parameters())
    trainable = {id(p) for p in side.trainable_parameters()}
    assert trainable == {id(p) for p in side.parameters() if p.requires_grad}
    opt = torch.optim.Adam(side.trainable_parameters(), lr=1e-2)
    side.train()
    for _ in range(3):
        loss = ((side(x) - 0.3) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    for name, p in side.named_parameters():
        if name.startswith("base."):
            assert p.grad is None, name
        else:
            assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    assert not side.base.training  # the base stays in eval mode
