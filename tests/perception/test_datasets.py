"""Readers of the public hand-pose datasets, on small fixtures written here in each format, the
joint maps onto H_D, and the shared NYU frame when present."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from handctl.body.hand import JOINT_INDEX, JOINT_NAMES
from handctl.errors import ConfigError, DatasetError
from handctl.perception.datasets import hands2017, icvl, msra, nyu
from handctl.perception.datasets.registry import open_dataset, parse_spec
from handctl.perception.joint_maps import (
    HANDS2017,
    ICVL,
    JOINT_MAPS,
    MSRA,
    NYU,
)

from helpers.dataset_fixtures import depth_frame, hand_points, line, to_uvd, write_nyu, write_png16
from helpers.perception import NYU_DIR


def check_mapped(joints_Sc: np.ndarray, points: np.ndarray, jmap, atol: float = 1e-5) -> None:
    """Each dataset point landed on its H_D joint; every other joint is NaN."""
    for i, name in enumerate(jmap.hand_joints):
        if name is not None:
            np.testing.assert_allclose(joints_Sc[JOINT_INDEX[name]], points[i], atol=atol)
    assert np.isfinite(joints_Sc).all(axis=1).sum() == sum(j is not None for j in jmap.hand_joints)


# --------------------------------------------------------------------------- joint maps


def test_joint_maps_name_distinct_hd_joints_and_round_trip() -> None:
    for kind, jmap in JOINT_MAPS.items():
        assert jmap.dataset == kind
        pts = np.arange(jmap.n_points * 3, dtype=float).reshape(-1, 3)
        hd = jmap.to_hand(pts)
        assert hd.shape == (23, 3)
        back = jmap.from_hand(hd)
        kept = np.array([j is not None for j in jmap.hand_joints])
        np.testing.assert_array_equal(back[kept], pts[kept])
        assert np.isnan(back[~kept]).all()
        assert jmap.labelled.sum() == kept.sum()
    assert NYU.n_points == 14 and ICVL.n_points == 16
    assert MSRA.n_points == HANDS2017.n_points == 21
    # Spot checks against each format's documented order.
    assert NYU.hand_joints[0] == "pinky_j3" and NYU.hand_joints[8] == "thumb_j3"
    assert ICVL.hand_joints[:4] == ("palm", "thumb_j1", "thumb_j2", "thumb_j3")
    assert MSRA.hand_joints[1:5] == ("index_base", "index_j1", "index_j2", "index_j3")
    assert MSRA.hand_joints[17:] == ("thumb_base", "thumb_j1", "thumb_j2", "thumb_j3")
    assert HANDS2017.hand_joints[1:6] == tuple(
        f"{f}_base" for f in ("thumb", "index", "middle", "ring", "pinky")
    )
    assert HANDS2017.hand_joints[6:9] == ("thumb_j1", "thumb_j2", "thumb_j3")
    with pytest.raises(Exception, match="shape"):
        NYU.to_hand(np.zeros((13, 3)))


# --------------------------------------------------------------------------- formats


@pytest.mark.parametrize("mat", [False, True])
def test_nyu_reader_decodes_packed_depth_and_maps_labels(tmp_path: Path, mat: bool) -> None:
    points = write_nyu(tmp_path, 2, mat=mat)
    ds = open_dataset("nyu", tmp_path)
    assert len(ds) == 2 and ds.kind == "nyu"
    for i in range(2):
        frame = ds[i]
        np.testing.assert_array_equal(frame.depth_mm, depth_frame(nyu.INTRINSICS, seed=i))
        assert frame.depth_mm.dtype == np.uint16
        check_mapped(frame.joints_Sc, points[i], NYU)
        assert frame.labelled.sum() == 14


def test_icvl_reader(tmp_path: Path) -> None:
    intr = icvl.INTRINSICS
    points = [hand_points(intr, 16, seed=i) for i in range(3)]
    rows = []
    for i, pts in enumerate(points):
        name = f"seq/image_{i:04d}.png"
        if i < 2:  # the third frame's image is missing: skipped, counted
            write_png16(tmp_path / "Depth" / name, depth_frame(intr, seed=i))
        rows.append(f"{name} {line(to_uvd(pts, intr))}")
    (tmp_path / "test_seq.txt").write_text("\n\n".join(rows) + "\n")
    (tmp_path / "notes.txt").write_text("not a label file\n")
    ds = open_dataset("icvl", tmp_path)
    assert len(ds) == 2 and ds.skipped == 1
    frame = ds[1]
    np.testing.assert_array_equal(frame.depth_mm, depth_frame(intr, seed=1))
    check_mapped(frame.joints_Sc, points[1], ICVL)


def write_msra_bin(path: Path, depth: np.ndarray, box: tuple[int, int, int, int]) -> None:
    left, top, right, bottom = box
    head = struct.pack("<6I", depth.shape[1], depth.shape[0], left, top, right, bottom)
    body = depth[top:bottom, left:right].astype("<f4").tobytes()
    path.write_bytes(head + body)


def test_msra_reader_fills_the_box_and_flips_y_and_z(tmp_path: Path) -> None:
    intr = msra.INTRINSICS
    gesture = tmp_path / "P0" / "1"
    gesture.mkdir(parents=True)
    points = [hand_points(intr, 21, seed=i) for i in range(2)]
    box = (100, 60, 220, 180)
    lines = [str(len(points))]
    for i, pts in enumerate(points):
        full = depth_frame(intr, seed=i)
        write_msra_bin(gesture / f"{i:06d}_depth.bin", full, box)
        lines.append(line(pts * np.array([1000.0, -1000.0, -1000.0])))  # y up, z negative
    (gesture / "joint.txt").write_text("\n".join(lines) + "\n")
    ds = open_dataset("msra", tmp_path)
    assert len(ds) == 2
    frame = ds[0]
    expected = np.zeros(intr.shape, dtype=np.uint16)
    left, top, right, bottom = box
    expected[top:bottom, left:right] = depth_frame(intr, seed=0)[top:bottom, left:right]
    np.testing.assert_array_equal(frame.depth_mm, expected)
    check_mapped(frame.joints_Sc, points[0], MSRA)
    assert frame.name == "P0/1/000000_depth.bin"


def test_hands2017_reader(tmp_path: Path) -> None:
    intr = hands2017.INTRINSICS
    points = [hand_points(intr, 21, seed=i) for i in range(2)]
    rows = []
    for i, pts in enumerate(points):
        name = f"image_D{i + 1:08d}.png"
        write_png16(tmp_path / "images" / name, depth_frame(intr, seed=i))
        rows.append(f"{name}\t{line(pts * 1000.0)}")
    (tmp_path / "Training_Annotation.txt").write_text("\n".join(rows) + "\n")
    ds = open_dataset("hands2017", tmp_path)
    assert len(ds) == 2
    frame = ds[1]
    np.testing.assert_array_equal(frame.depth_mm, depth_frame(intr, seed=1))
    check_mapped(frame.joints_Sc, points[1], HANDS2017)


# --------------------------------------------------------------------------- bad input


def test_bad_folders_and_files_are_dataset_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="not found"):
        open_dataset("nyu", tmp_path / "missing")
    with pytest.raises(DatasetError, match="no labelled depth frames"):
        open_dataset("hands2017", tmp_path)
    with pytest.raises(ConfigError, match="unknown dataset kind"):
        open_dataset("freihand", tmp_path)
    bad = tmp_path / "bad"
    write_nyu(bad, 1)
    (bad / "depth_1_0000001.joints_uvd.txt").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="expected 42"):
        open_dataset("nyu", bad)
    gesture = tmp_path / "msra" / "1"
    gesture.mkdir(parents=True)
    (gesture / "joint.txt").write_text("1\n" + line(np.ones(63)) + "\n")
    (gesture / "000000_depth.bin").write_bytes(struct.pack("<6I", 320, 240, 10, 10, 400, 20))
    ds = open_dataset("msra", tmp_path / "msra")
    with pytest.raises(DatasetError, match="box"):
        ds[0]
    png = tmp_path / "h17"
    write_png16(png / "images" / "a.png", np.zeros((240, 320), dtype=np.uint16))
    (png / "Training_Annotation.txt").write_text("a.png " + line(np.ones(63)) + "\n")
    with pytest.raises(DatasetError, match="640x480"):
        open_dataset("hands2017", png)[0]


def test_specs() -> None:
    assert parse_spec("nyu:/data/nyu/test") == ("nyu", "/data/nyu/test", 1.0)
    assert parse_spec("sim", weighted=True) == ("sim", "", 1.0)
    assert parse_spec("sim:0.7", weighted=True) == ("sim", "", 0.7)
    assert parse_spec("icvl:/d/Training:0.3", weighted=True) == ("icvl", "/d/Training", 0.3)
    for bad in ("sim:x", "nyu", "nyu:", "nyu:/d:0", "foo:/d"):
        with pytest.raises(ConfigError):
            parse_spec(bad, weighted=True)
    with pytest.raises(ConfigError):
        parse_spec("sim")


# --------------------------------------------------------------------------- shared frame


@pytest.mark.skipif(not NYU_DIR.is_dir(), reason="shared NYU frame absent (../shared/data/nyu)")
def test_shared_nyu_frame_reads_with_its_labels_on_the_hand() -> None:
    from helpers.perception import nyu_frame

    ds = open_dataset("nyu", NYU_DIR)
    frame = ds[0]
    depth, uvd = nyu_frame()
    np.testing.assert_array_equal(frame.depth_mm, depth)
    names = [n for n, kept in zip(JOINT_NAMES, frame.labelled, strict=True) if kept]
    rows = [NYU.hand_joints.index(n) for n in names]
    uv = frame.intrinsics.project(frame.joints_Sc[frame.labelled])
    np.testing.assert_allclose(uv, uvd[rows, :2], atol=1e-6)
    # The labelled thumb lies on the thumb side: the radial wrist point is nearer the thumb
    # root than the ulnar one (the map's wrist assignment).
    j = frame.joints_Sc
    thumb = j[JOINT_INDEX["thumb_j1"]]
    assert np.linalg.norm(j[JOINT_INDEX["wrist_radial"]] - thumb) < np.linalg.norm(
        j[JOINT_INDEX["wrist_ulnar"]] - thumb
    )


ICVL_SHARED = NYU_DIR.parent / "icvl" / "test_seq_1.txt"


@pytest.mark.skipif(not ICVL_SHARED.is_file(), reason="shared ICVL labels absent (../shared)")
def test_the_real_icvl_label_format_reads(tmp_path: Path) -> None:
    # The shared ICVL sequence labels come without their images: give the first one an image.
    import shutil

    shutil.copy(ICVL_SHARED, tmp_path / "test_seq_1.txt")
    first = ICVL_SHARED.read_text().split(maxsplit=1)[0]
    write_png16(tmp_path / "Depth" / first, depth_frame(icvl.INTRINSICS))
    ds = open_dataset("icvl", tmp_path)
    n_lines = sum(1 for ln in ICVL_SHARED.read_text().splitlines() if ln.strip())
    assert len(ds) == 1 and ds.skipped == n_lines - 1
    uvd = np.array(ICVL_SHARED.read_text().split()[1:49], dtype=float).reshape(16, 3)
    joints = ds[0].joints_Sc
    back = np.concatenate([icvl.INTRINSICS.project(joints), joints[:, 2:] * 1000.0], axis=1)
    rows = [JOINT_INDEX[n] for n in ICVL.hand_joints if n is not None]
    np.testing.assert_allclose(back[rows], uvd, atol=1e-6)
