"""A small KITTI-2015-layout folder written without the crate (for the data-parallel test,
which must not need the crate's binary): a smooth random texture seen by a stereo rig
with a constant disparity, moving sideways between t and t+1."""
import os

import numpy as np
import png


def _rgb8(path, img):
    h, w, _ = img.shape
    with open(path, "wb") as f:
        png.Writer(w, h, greyscale=False, bitdepth=8).write(f, (np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
                                                               .reshape(h, w * 3)).tolist())


def _u16(path, a, planes):
    h, w = a.shape[:2]
    with open(path, "wb") as f:
        png.Writer(w, h, greyscale=planes == 1, bitdepth=16).write(f, a.astype(np.uint16).reshape(h, w * planes).tolist())


def write_tiny_kitti(root, pairs=8, width=64, height=32, seed=0, disparity=4, shift=2):
    d = os.path.join(root, "training")
    for sub in ("image_2", "image_3", "calib_cam_to_cam", "disp_occ_0", "disp_occ_1", "flow_occ", "obj_map"):
        os.makedirs(os.path.join(d, sub), exist_ok=True)
    rng = np.random.default_rng(seed)
    fx, B = 0.8 * width, 0.5
    for i in range(pairs):
        pad = disparity + shift + 2
        t = rng.random((height // 4 + 2, (width + 2 * pad) // 4 + 2, 3))
        t = np.kron(t, np.ones((4, 4, 1)))[:height, : width + 2 * pad]
        t = (t + np.roll(t, 1, 0) + np.roll(t, 1, 1) + np.roll(t, (1, 1), (0, 1))) / 4
        crop = lambda o: t[:, pad + o: pad + o + width]  # noqa: E731
        _rgb8(os.path.join(d, "image_2", f"{i:06d}_10.png"), crop(0))
        _rgb8(os.path.join(d, "image_3", f"{i:06d}_10.png"), crop(disparity))
        _rgb8(os.path.join(d, "image_2", f"{i:06d}_11.png"), crop(shift))
        _rgb8(os.path.join(d, "image_3", f"{i:06d}_11.png"), crop(shift + disparity))
        p2 = [fx, 0, width / 2, 0, 0, fx, height / 2, 0, 0, 0, 1, 0]
        p3 = list(p2)
        p3[3] = -fx * B
        with open(os.path.join(d, "calib_cam_to_cam", f"{i:06d}.txt"), "w") as f:
            f.write("P_rect_02: " + " ".join(map(repr, map(float, p2))) + "\n")
            f.write("P_rect_03: " + " ".join(map(repr, map(float, p3))) + "\n")
        disp = np.full((height, width), disparity * 256, dtype=np.uint16)
        _u16(os.path.join(d, "disp_occ_0", f"{i:06d}_10.png"), disp, 1)
        _u16(os.path.join(d, "disp_occ_1", f"{i:06d}_10.png"), disp, 1)
        flow = np.zeros((height, width, 3), dtype=np.uint16)
        flow[..., 0] = 32768 - 64 * shift
        flow[..., 1] = 32768
        flow[..., 2] = 1
        _u16(os.path.join(d, "flow_occ", f"{i:06d}_10.png"), flow, 3)
        obj = np.zeros((height, width), dtype=np.uint16)
        obj[height // 4: height // 2, width // 4: width // 2] = 1
        with open(os.path.join(d, "obj_map", f"{i:06d}_10.png"), "wb") as f:
            png.Writer(width, height, greyscale=True, bitdepth=8).write(f, obj.astype(np.uint8).tolist())
    return root
