"""The denseReg-style network: shapes, bad input, gradients, targets and their aggregation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handctl.errors import ShapeError
from handctl.perception.network import (
    N_JOINTS,
    NetworkConfig,
    aggregate,
    build_network,
    count_parameters,
    pixel_points,
    targets,
)

TINY = NetworkConfig(input_size=32, width=4, top_k=8)


def _crops(b: int, size: int, seed: int = 0) -> torch.Tensor:
    """A tilted plane with a bump (a surface everywhere) plus background corners."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:size, 0:size] / size * 2 - 1
    out = []
    for _ in range(b):
        a, c = rng.uniform(-0.3, 0.3, 2)
        d = a * u + c * v + 0.3 * np.exp(-4 * (u**2 + v**2)) - 0.2
        d[:3, :3] = 1.0
        out.append(d)
    return torch.tensor(np.array(out), dtype=torch.float32)[:, None]


def test_output_shapes_and_size() -> None:
    model = build_network(TINY)
    out = model(_crops(2, 32))
    assert out["heat2d"].shape == (2, N_JOINTS, 16, 16)
    assert out["heat3d"].shape == (2, N_JOINTS, 16, 16)
    assert out["offset"].shape == (2, N_JOINTS, 3, 16, 16)
    joints = aggregate(out, _crops(2, 32), TINY)
    assert joints.shape == (2, N_JOINTS, 3) and torch.isfinite(joints).all()
    # The default network is sized for one CPU core (a few hundred k parameters).
    assert 1e5 < count_parameters(build_network(NetworkConfig())) < 1e6


@pytest.mark.parametrize(
    "x",
    [
        torch.zeros(2, 1, 30, 30),
        torch.zeros(2, 32, 32),
        torch.zeros(2, 2, 32, 32),
        torch.zeros(2, 1, 32, 32, dtype=torch.int64),
    ],
)
def test_bad_input_raises_shape_error(x: object) -> None:
    with pytest.raises(ShapeError):
        build_network(TINY)(x)


def test_an_array_instead_of_a_tensor_is_a_type_error() -> None:
    with pytest.raises(TypeError, match="float tensor"):
        build_network(TINY)(np.zeros((2, 1, 32, 32), dtype=np.float32))


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    model = build_network(TINY)
    x = _crops(3, 32)
    out = model(x)
    loss = sum((v**2).mean() for v in out.values())
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert float(p.grad.abs().sum()) > 0, name


def test_pixel_points_follow_the_crop() -> None:
    x = _crops(1, 32)
    points, valid = pixel_points(x, TINY)
    assert points.shape == (1, 3, 16, 16)
    assert not valid[0, 0, 0, 0] and valid[0, 0, 8, 8]
    np.testing.assert_allclose(points[0, 2].numpy(), x[0, 0, ::2, ::2].numpy() * TINY.depth_scale)
    assert float(points[0, 0].min()) > -1 and float(points[0, 0].max()) < 1


def test_aggregating_perfect_maps_recovers_the_joints() -> None:
    x = _crops(2, 32, seed=3)
    points, _ = pixel_points(x, TINY)
    # Joints a little behind surface points (as joints lie under the skin).
    rng = np.random.default_rng(4)
    idx = rng.integers(3, 16, (2, N_JOINTS, 2))
    j = np.empty((2, N_JOINTS, 3), dtype=np.float32)
    under_skin = np.array([0.01, -0.02, 0.08])
    for b in range(2):
        for k in range(N_JOINTS):
            j[b, k] = points[b, :, idx[b, k, 0], idx[b, k, 1]].numpy() + under_skin
    joints = torch.from_numpy(j)
    tgt = targets(x, joints, torch.ones(2, N_JOINTS), TINY)
    est = aggregate(tgt, x, TINY)
    np.testing.assert_allclose(est.numpy(), j, atol=1e-4)
    # The 2-D target peaks at the joint's pixel, and a zero weight flattens it.
    peak = tgt["heat2d"][0, 0].argmax()
    assert abs(int(peak // 16) - int(idx[0, 0, 0])) <= 1
    assert abs(int(peak % 16) - int(idx[0, 0, 1])) <= 1
    flat = targets(x, joints, torch.zeros(2, N_JOINTS), TINY)["heat2d"]
    assert float(flat.abs().max()) == 0.0
    assert float(tgt["heat3d"].max()) <= 1.0 and float(tgt["heat3d"].min()) >= 0.0
