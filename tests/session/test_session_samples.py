"""Validation and value semantics of the typed samples."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from handctl.errors import ShapeError
from handctl.session.samples import (
    CameraInfoSample,
    ColorImage,
    DepthImage,
    GloveSample,
    HandJointsSample,
    ImuSample,
    TextSample,
    ViewState,
)


def test_imu_sample_keeps_values_and_is_read_only() -> None:
    q = np.array([0.5, 0.5, 0.5, 0.5])
    s = ImuSample(np.int64(10), "Sh", q, [1, 2, 3], (0.0, 0.0, 9.81))
    assert s.stamp_ns == 10 and type(s.stamp_ns) is int
    assert s.gyro_S.dtype == np.float64
    np.testing.assert_array_equal(s.q_G_S, q)
    with pytest.raises(ValueError):
        s.q_G_S[0] = 2.0
    # Freezing the sample must not freeze the caller's array.
    q[0] = 0.7
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.frame_id = "x"  # type: ignore[misc]


@pytest.mark.parametrize(
    "kwargs",
    [
        {"q_G_S": [1, 0, 0]},
        {"gyro_S": [[1, 2, 3]]},
        {"accel_S": ["a", "b", "c"]},
        {"stamp_ns": 1.5},
        {"stamp_ns": True},
    ],
)
def test_imu_sample_rejects_bad_fields(kwargs: dict) -> None:
    fields = {
        "stamp_ns": 1,
        "frame_id": "Sh",
        "q_G_S": [1, 0, 0, 0],
        "gyro_S": [0, 0, 0],
        "accel_S": [0, 0, 0],
    }
    fields.update(kwargs)
    with pytest.raises(ShapeError):
        ImuSample(**fields)


def test_imu_sample_frame_id_must_be_a_string() -> None:
    with pytest.raises(TypeError, match="frame_id must be a str"):
        ImuSample(stamp_ns=1, frame_id=3, q_G_S=[1, 0, 0, 0], gyro_S=[0, 0, 0], accel_S=[0, 0, 0])


def test_images_require_exact_dtype() -> None:
    with pytest.raises(ShapeError, match="uint16"):
        DepthImage(0, "Sc", np.zeros((4, 4), np.float32))
    with pytest.raises(ShapeError, match="shape"):
        DepthImage(0, "Sc", np.zeros((4, 4, 1), np.uint16))
    with pytest.raises(ShapeError, match="uint8"):
        ColorImage(0, "Sc", np.zeros((4, 4, 3), np.uint16))
    with pytest.raises(ShapeError, match="shape"):
        ColorImage(0, "Sc", np.zeros((4, 4, 4), np.uint8))


def test_glove_channels_become_float32_and_sequence_is_uint32() -> None:
    s = GloveSample(0, "glove", 5, np.arange(44))
    assert s.channels.dtype == np.float32 and s.channels.shape == (44,)
    with pytest.raises(ValueError):
        GloveSample(0, "glove", 2**32, np.zeros(44))
    with pytest.raises(ShapeError):
        GloveSample(0, "glove", 1, np.zeros((4, 11)))


def test_hand_joints_visibility_and_view_state() -> None:
    s = HandJointsSample(0, "G", np.zeros((23, 3)), np.arange(23) % 2, 3)
    assert s.visible.dtype == np.bool_ and s.visible.sum() == 11
    assert s.view_state is ViewState.VISIBLE
    with pytest.raises(ShapeError):
        HandJointsSample(0, "G", np.zeros((23, 3)), np.full(23, 2), 3)
    with pytest.raises(ShapeError):
        HandJointsSample(0, "G", np.zeros((23, 3)), np.ones(22, bool), 3)
    with pytest.raises(ValueError):
        HandJointsSample(0, "G", np.zeros((23, 3)), np.ones(23, bool), 7)


def test_camera_info_checks_matrix_shape() -> None:
    with pytest.raises(ShapeError):
        CameraInfoSample(0, "Sc", 640, 480, np.eye(4), np.zeros(5))
    with pytest.raises(ShapeError):
        CameraInfoSample(0, "Sc", -1, 480, np.eye(3), np.zeros(5))


def test_equality_compares_values_and_dtypes() -> None:
    a = DepthImage(1, "Sc", np.arange(12, dtype=np.uint16).reshape(3, 4))
    b = DepthImage(1, "Sc", np.arange(12, dtype=np.uint16).reshape(3, 4))
    c = DepthImage(1, "Sc", np.arange(1, 13, dtype=np.uint16).reshape(3, 4))
    assert a == b
    assert a != c
    assert a != TextSample(1, "x")
    with pytest.raises(TypeError):
        hash(a)
