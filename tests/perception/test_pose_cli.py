"""``handctl pose``: depth images in the layouts cameras write, overlays, JSON, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handctl.cli.main import main
from handctl.errors import ConfigError, DatasetError
from handctl.evaluation.pose_frames import depth_images, parse_intrinsics, read_depth_image

from helpers.dataset_fixtures import depth_frame, write_nyu, write_png16
from helpers.perception import sim_frames, write_tiny_weights


def test_depth_images_in_each_layout(tmp_path: Path) -> None:
    from handctl.perception.datasets import nyu

    mm = depth_frame(nyu.INTRINSICS)
    write_png16(tmp_path / "eighth.png", (mm * 8).astype(np.uint16))  # 1/8 mm units
    np.testing.assert_array_equal(read_depth_image(tmp_path / "eighth.png", 0.125), mm)
    write_nyu(tmp_path / "nyu", 1)
    packed = read_depth_image(tmp_path / "nyu" / "depth_1_0000001.png")
    np.testing.assert_array_equal(packed, mm)
    (tmp_path / "junk.png").write_text("no image")
    with pytest.raises(DatasetError, match="not a readable image"):
        read_depth_image(tmp_path / "junk.png")
    with pytest.raises(DatasetError, match="not found"):
        depth_images(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no depth images"):
        depth_images(tmp_path / "empty")
    intr = parse_intrinsics("588.03, 587.07,320,240", (480, 640))
    assert (intr.fx, intr.cy, intr.width) == (588.03, 240.0, 640)
    for bad in ("1,2,3", "a,b,c,d", "0,1,1,1"):
        with pytest.raises(ConfigError):
            parse_intrinsics(bad, (480, 640))


def test_pose_cli_writes_overlays_and_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import cv2

    from handctl.perception.datasets import icvl

    weights = write_tiny_weights(tmp_path / "w")
    folder = tmp_path / "frames"
    write_png16(folder / "a.png", depth_frame(icvl.INTRINSICS))
    write_png16(folder / "b.png", np.zeros(icvl.INTRINSICS.shape, dtype=np.uint16))  # nothing
    out = tmp_path / "out"
    args = ["pose", str(folder), "--intrinsics", "240.99,240.96,160,120", "--out", str(out)]
    assert main([*args, "--model", str(weights), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert [Path(r["file"]).name for r in printed] == ["a.png", "b.png"]
    assert printed[1]["found"] is False and printed[1]["joints_on_surface"] is None
    assert len(printed[0]["joints"]) == 23
    assert json.loads((out / "poses.json").read_text()) == printed
    for r in printed:
        image = cv2.imread(r["overlay"])
        assert image is not None and image.shape == (480, 640, 3)  # 320x240 drawn at 2x
    assert main([*args, "--model", str(weights), "-q"]) == 0
    assert "overlay" in capsys.readouterr().err
    assert main(["pose", str(folder), "--intrinsics", "1,2"]) == ConfigError.exit_code
    assert main(["pose", str(tmp_path / "none.png"), "--intrinsics", "1,1,1,1"]) == 7


def test_no_free_space_gives_the_networks_joints(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--no-free-space``: the network's joints as they are, which the untrained one floats
    off the surface; by default they are carved onto it."""
    weights = write_tiny_weights(tmp_path / "w")
    depth, _, _, intr = sim_frames("ci-pose-free-space", "free", np.array([6.0]))[0]
    write_png16(tmp_path / "f.png", depth)
    args = ["pose", str(tmp_path / "f.png"), "--model", str(weights), "--json", "-q"]
    args += ["--intrinsics", f"{intr.fx},{intr.fy},{intr.cx},{intr.cy}"]
    args += ["--out", str(tmp_path / "out")]
    assert main(args) == 0
    (carved,) = json.loads(capsys.readouterr().out)
    assert main([*args, "--no-free-space"]) == 0
    (raw,) = json.loads(capsys.readouterr().out)
    assert carved["found"] and raw["found"]
    assert raw["joints_on_surface"] < carved["joints_on_surface"]


def test_colour_images_pair_with_their_depth(tmp_path: Path) -> None:
    from handctl.evaluation.pose_frames import colour_image_for

    depth = tmp_path / "depth_1_0000001.png"
    for name in (depth.name, "rgb_1_0000001.png", "other.png"):
        (tmp_path / name).write_bytes(b"x")
    # NYU's naming in one folder: the rgb file, never the depth image itself.
    assert colour_image_for(depth, tmp_path, single=False).name == "rgb_1_0000001.png"
    colour = tmp_path / "colour"
    colour.mkdir()
    (colour / depth.name).write_bytes(b"x")
    assert colour_image_for(depth, colour, single=False) == colour / depth.name
    assert colour_image_for(depth, tmp_path / "other.png", single=True).name == "other.png"
    with pytest.raises(DatasetError, match="several"):
        colour_image_for(depth, tmp_path / "other.png", single=False)
    with pytest.raises(DatasetError, match="no colour image"):
        colour_image_for(tmp_path / "depth_9.png", colour, single=False)
    assert main(["pose", str(depth), "--intrinsics", "1,1,1,1", "--estimator", "mediapipe"]) == 2
