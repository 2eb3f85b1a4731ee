"""data.py: the three folder layouts the crate's trainer detects, the loader's resize and
augmentation rules (no crate binary needed)."""
import os
import shutil

import numpy as np
import pytest
import torch

from resflow_torch.data import (DataError, FolderDataset, PairSet, area_matrix, augment_and_resize, collate,
                                detect_layout, read_cam_to_cam)

from tinydata import write_tiny_kitti


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("layouts")
    kitti = write_tiny_kitti(str(root / "kitti"), pairs=4, width=64, height=32)
    tr = os.path.join(kitti, "training")
    calib = read_cam_to_cam(os.path.join(tr, "calib_cam_to_cam", "000000.txt"))
    p2 = f"{calib.fx!r} 0 {calib.cx!r} 0 0 {calib.fy!r} {calib.cy!r} 0 0 0 1 0"
    p3 = f"{calib.fx!r} 0 {calib.cx!r} {-calib.fx * calib.baseline!r} 0 {calib.fy!r} {calib.cy!r} 0 0 0 1 0"
    # odometry: two sequences of 3 frames (the pairs' _10 images as frames)
    odo = root / "odo"
    for s in ("00", "01"):
        for cam in ("2", "3"):
            os.makedirs(odo / "sequences" / s / f"image_{cam}")
            for f in range(3):
                shutil.copy(os.path.join(tr, f"image_{cam}", f"{f:06d}_10.png"), odo / "sequences" / s / f"image_{cam}" / f"{f:06d}.png")
        (odo / "sequences" / s / "calib.txt").write_text(f"P0: {p2}\nP1: {p3}\nP2: {p2}\nP3: {p3}\n")
    # raw: one date, one drive of 4 frames
    raw = root / "raw"
    drive = raw / "2011_09_26" / "2011_09_26_drive_0001_sync"
    for cam in ("02", "03"):
        os.makedirs(drive / f"image_{cam}" / "data")
        for f in range(4):
            shutil.copy(os.path.join(tr, f"image_{int(cam)}", f"{f:06d}_10.png"), drive / f"image_{cam}" / "data" / f"{f:010d}.png")
    (raw / "2011_09_26" / "calib_cam_to_cam.txt").write_text(
        f"calib_time: 09-Jan-2012 13:57:47\nS_rect_02: 6.4e1 3.2e1\nP_rect_02: {p2}\nP_rect_03: {p3}\n")
    return kitti, str(odo), str(raw), calib


def test_layouts_are_detected_and_indexed(folders):
    kitti, odo, raw, calib = folders
    for root, layout, pairs, groups in ((kitti, "sceneflow", 4, 4), (odo, "odometry", 4, 2), (raw, "raw", 3, 1)):
        ds = FolderDataset(root)
        assert detect_layout(root) == layout == ds.layout
        assert len(ds) == pairs and len(ds.groups()) == groups
        s = ds.load_raw(0)
        assert s.calib.fx == pytest.approx(calib.fx) and s.calib.baseline == pytest.approx(calib.baseline)
        assert s.images[0][0].shape == (3, 32, 64)
        # ground truth only from the KITTI-2015 layout, as the crate's readers
        assert (s.disp[0][0] is not None) == (layout == "sceneflow")
    # a frame pair is two consecutive frames of one sequence
    ds = FolderDataset(odo)
    assert ds.items[1].paths[0] == ds.items[0].paths[2] and ds.available_skip(0, 3) == 2 and ds.available_skip(1, 3) == 1


def test_raw_size_is_checked_against_s_rect(folders, tmp_path):
    _, _, raw, _ = folders
    bad = tmp_path / "raw"
    shutil.copytree(raw, bad)
    c = bad / "2011_09_26" / "calib_cam_to_cam.txt"
    c.write_text(c.read_text().replace("S_rect_02: 6.4e1 3.2e1", "S_rect_02: 6.6e1 3.2e1"))
    with pytest.raises(DataError, match="S_rect_02"):
        FolderDataset(str(bad)).load_raw(0)
    c.write_text(c.read_text().replace("P_rect_03", "P_rect_3"))
    with pytest.raises(DataError, match=r"calib_cam_to_cam.txt: missing key `P_rect_03`"):
        FolderDataset(str(bad))


def test_split_keeps_groups_apart(folders):
    ds = FolderDataset(folders[1])
    tr, va = ds.split(0.5, seed=3)
    assert len(tr) + len(va) == len(ds) and not set(tr.groups()) & set(va.groups())
    with pytest.raises(DataError, match="1 group"):
        FolderDataset(folders[2]).split(0.5, 0)


def test_resize_scales_k_and_ground_truth(folders):
    kitti, _, _, calib = folders
    raw = FolderDataset(kitti).load_raw(0)
    s = augment_and_resize(raw, False, False, 32, 16)
    k = s["k"].double()
    assert float(k[0, 0]) == pytest.approx(calib.fx / 2, rel=1e-6)
    assert float(k[0, 2]) == pytest.approx(0.5 * (calib.cx + 0.5) - 0.5, rel=1e-6)
    assert float(s["disp"].max()) == pytest.approx(2.0)            # 4 px at 64 wide -> 2 px at 32
    assert float(s["flow"][0].min()) == pytest.approx(-1.0)        # -2 px -> -1 px
    # the area resize by 2 is the 2x2 block mean
    img = torch.from_numpy(raw.images[0][0]).double()
    blocks = img.reshape(3, 16, 2, 32, 2).mean(dim=(2, 4))
    assert torch.allclose(s["left_t"].double(), blocks, atol=1e-6)
    assert np.allclose(area_matrix(7, 3).sum(1), 1.0)


def test_flip_and_reversal(folders):
    kitti, _, _, calib = folders
    raw = FolderDataset(kitti).load_raw(1)
    s = augment_and_resize(raw, True, True, 64, 32)
    assert torch.equal(s["left_t"], torch.from_numpy(raw.images[1][1][:, :, ::-1].copy()))   # right eye, t+1, mirrored
    assert torch.equal(s["right_t1"], torch.from_numpy(raw.images[0][0][:, :, ::-1].copy()))
    assert float(s["k"][0, 2]) == pytest.approx(63 - calib.cx, rel=1e-6)
    assert "disp" not in s and "flow" not in s        # no right-eye ground truth in a KITTI folder
    b = collate([dict(s, item=torch.tensor(0))])
    assert float(b["disp_valid"].sum()) == 0 and b["disp"].shape == (1, 1, 32, 64)


def test_draws_are_a_function_of_seed_epoch_item(folders):
    ds = FolderDataset(folders[0])
    a = PairSet(ds, 64, 32, seed=1, flip_prob=0.5)
    b = PairSet(ds, 64, 32, seed=1, flip_prob=0.5)
    flips = []
    for e in range(4):
        a.set_epoch(e)
        b.set_epoch(e)
        for i in range(len(ds)):
            x, y = a[i], b[i]
            assert torch.equal(x["left_t"], y["left_t"])
            flips.append(float(x["k"][0, 2]) != float(augment_and_resize(ds.load_raw(i), False, False, 64, 32)["k"][0, 2]))
    assert any(flips) and not all(flips)
