"""HDF5 glove datasets: round trip, provenance, validation, concatenation."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from handctl.body import ANGLE_NAMES
from handctl.errors import SessionFormatError, ShapeError
from handctl.glove_model.dataset import (
    GloveData,
    concatenate,
    read_glove_data,
    write_glove_data,
)

from helpers.glove import as_depth_labels, small_reference


def test_hdf5_round_trip_keeps_every_array_and_attribute(tmp_path: Path) -> None:
    data = as_depth_labels(small_reference(2, 3.0))
    path = write_glove_data(tmp_path / "d.h5", data)
    back = read_glove_data(path)
    for name in ("readings", "angles", "weights", "log_time_ns", "session_index"):
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name), err_msg=name)
        assert getattr(back, name).dtype == getattr(data, name).dtype
    assert back.layout == data.layout and back.angle_names == ANGLE_NAMES
    assert back.sessions == data.sessions and back.label_source == "depth"
    assert back.created == data.created and back.handctl_version == data.handctl_version
    with h5py.File(path, "r") as f:
        assert f["readings"].shape == (len(data), 44) and f["readings"].dtype == np.float32
        assert tuple(f.attrs["channel_names"]) == data.layout.channel_names
        assert f.attrs["label_source"] == "depth"
        assert tuple(f.attrs["grid_shape"]) == (6, 10)


def test_reference_data_records_its_subjects_and_provenance() -> None:
    data = small_reference(3, 2.0)
    assert data.subjects == ["train-0000", "train-0001", "train-0002"]
    assert data.label_source == "reference"
    assert data.provenance["generator"] == "handctl.glove_model.reference"
    assert set(np.unique(data.session_index)) == {0, 1, 2}
    assert np.all(data.weights == 1.0)
    # Users differ: the same angles would not give the same readings.
    per = [data.readings[data.session_index == k].mean(axis=0) for k in range(3)]
    assert np.abs(per[0] - per[1]).mean() > 0.3


def test_bad_arrays_and_files_are_rejected(tmp_path: Path) -> None:
    data = small_reference(1, 1.0)
    with pytest.raises(ShapeError, match="readings"):
        GloveData(
            data.readings[:, :40],
            data.angles,
            data.weights,
            data.log_time_ns,
            data.session_index,
            data.layout,
            "reference",
            data.sessions,
        )
    bad = data.angles.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ShapeError, match="finite"):
        GloveData(
            data.readings,
            bad,
            data.weights,
            data.log_time_ns,
            data.session_index,
            data.layout,
            "reference",
            data.sessions,
        )
    # A NaN label with weight 0 is allowed (and stored as 0).
    w = data.weights.copy()
    w[0, 0] = 0.0
    ok = GloveData(
        data.readings,
        bad,
        w,
        data.log_time_ns,
        data.session_index,
        data.layout,
        "reference",
        data.sessions,
    )
    assert ok.angles[0, 0] == 0.0
    (tmp_path / "x.h5").write_bytes(b"not hdf5")
    with pytest.raises(SessionFormatError):
        read_glove_data(tmp_path / "x.h5")
    with pytest.raises(SessionFormatError, match="does not exist"):
        read_glove_data(tmp_path / "missing.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["readings"] = np.zeros((2, 44))
    with pytest.raises(SessionFormatError, match="not a handctl glove dataset"):
        read_glove_data(tmp_path / "other.h5")


def test_concatenate_renumbers_sessions_and_refuses_mixed_labels() -> None:
    a, b = small_reference(1, 1.0), small_reference(1, 1.0, first=5)
    ab = concatenate([a, b])
    assert len(ab) == len(a) + len(b) and ab.subjects == ["train-0000", "train-0005"]
    assert set(np.unique(ab.session_index)) == {0, 1}
    with pytest.raises(ValueError, match="labels"):
        concatenate([a, as_depth_labels(b)])
