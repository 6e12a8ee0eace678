"""The glove layout read from the session's metadata record, and the 2-D grid input."""

from __future__ import annotations

import numpy as np
import pytest

from handctl.errors import SessionFormatError, ShapeError
from handctl.glove_model.layout import GloveLayout
from handctl.sim import glove_model as sim_glove


def _record() -> dict[str, object]:
    return {
        "channel_names": list(sim_glove.CHANNEL_NAMES),
        "grid_shape": list(sim_glove.GRID_SHAPE),
        "grid_index": sim_glove.channel_grid_index().tolist(),
    }


def test_layout_from_the_record_maps_like_the_glove_itself() -> None:
    layout = GloveLayout.from_record(_record())
    assert layout.n_channels == 44 and layout.grid_shape == (6, 10)
    rng = np.random.default_rng(0)
    r = rng.normal(40, 5, (7, 44)).astype(np.float32)
    np.testing.assert_array_equal(layout.to_grid(r), sim_glove.readings_to_grid(r))
    assert GloveLayout.from_record(layout.as_record()) == layout
    # The flat cells index the same cells as the 2-D grid.
    flat = layout.to_grid(r).reshape(7, -1)
    np.testing.assert_array_equal(flat[:, layout.flat_cells()], r)


def test_reorder_takes_other_channel_orders_into_the_layout() -> None:
    layout = GloveLayout.from_record(_record())
    names = list(reversed(layout.channel_names))
    idx = layout.reorder_from(names)
    assert [names[i] for i in idx] == list(layout.channel_names)
    with pytest.raises(SessionFormatError, match="missing"):
        layout.reorder_from(names[1:])


def test_bad_layouts_and_readings_are_rejected() -> None:
    rec = _record()
    with pytest.raises(SessionFormatError, match="grid_index"):
        GloveLayout.from_record({"channel_names": rec["channel_names"]})
    idx = np.array(rec["grid_index"])
    idx[1] = idx[0]
    with pytest.raises(ValueError, match="share"):
        GloveLayout(tuple(rec["channel_names"]), (6, 10), idx)
    with pytest.raises(ValueError, match="outside"):
        GloveLayout(tuple(rec["channel_names"]), (5, 10), np.array(rec["grid_index"]))
    layout = GloveLayout.from_record(rec)
    with pytest.raises(ShapeError, match="44"):
        layout.check_readings(np.zeros((3, 43)))
    with pytest.raises(ShapeError, match="numeric"):
        layout.check_readings([["a"] * 44])
    assert layout.check_readings(np.zeros(44)).shape == (1, 44)
