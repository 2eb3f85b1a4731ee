"""The data folders the crate trains and evaluates on (`src/data/`), read as the crate reads
them, for `train.py` and `evaluate.py`.

Layouts (`train::runner::detect_source`, in this order):
- `ROOT/sequences/SS/` (KITTI odometry, and the sequences `resflow synth` writes):
  `image_2|3/NNNNNN.png`, `calib.txt` (`P2`, `P3`); every consecutive frame pair; no ground
  truth (the crate's odometry reader gives none to training). Group = sequence.
- `ROOT/training/` or `ROOT/image_2` (KITTI scene flow 2015, and the pairs `resflow synth`
  writes): `image_2|3/NNNNNN_1{0,1}.png`, `calib_cam_to_cam/NNNNNN.txt` (`P_rect_02`,
  `P_rect_03`), with `disp_occ_0`, `disp_occ_1`, `flow_occ`, `obj_map` where present.
  Group = pair.
- otherwise KITTI raw: `ROOT/DATE/DATE_drive_NNNN_sync/image_02|03/data/*.png` with
  `ROOT/DATE/calib_cam_to_cam.txt` (`P_rect_02`, `P_rect_03`, `S_rect_02` = the image
  size, checked). Group = drive.

Per sample (`data::loader::augment_and_resize`): images area-averaged to the network size
when shrinking, bilinear (pixel-centre rule, border clamp) otherwise; K scaled with the
exact pixel-centre rule `c' = s (c + 0.5) - 0.5`; the stereo-aware flip (both images
mirrored, left and right swapped, `cx -> W - 1 - cx`; ground truth of the right eye, which
KITTI folders do not have, so none) and time reversal (t and t+1 swapped; the ground truth
of t+1: `disp_occ_1` only); ground truth resized by nearest neighbour (`floor((o + 0.5) n /
m)`), disparity and flow values scaled by the size ratio. Colour jitter is off in the
crate's training (`LoaderConfig::color_jitter = None`) and absent here.

What differs from the crate, by design: the epoch order, the validation split and the
per-item augmentation draws come from numpy / torch generators of the same seed, not the
crate's ChaCha8 streams (so the same run config trains on the same pairs, in another
order); the crate's on-the-fly generator (`DataSource::Synthetic`) is not here: write the
data with `resflow synth --out DIR` and train on DIR.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

try:
    import png  # pypng
except ImportError:  # pragma: no cover - reported where a PNG is read
    png = None


class DataError(ValueError):
    """A data folder or file the crate would also reject; the message names the path."""


# --------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------
def read_png(path: str) -> Tuple[np.ndarray, int]:
    """(H, W, planes) array of the samples and the bit depth."""
    if png is None:
        raise DataError(f"{path}: reading PNGs needs pypng (pip install pypng)")
    try:
        w, h, rows, info = png.Reader(filename=path).asDirect()
        arr = np.vstack([np.asarray(r, dtype=np.uint16) for r in rows])
    except FileNotFoundError:
        raise DataError(f"{path}: no such file") from None
    except Exception as e:  # pypng's errors name no path
        raise DataError(f"{path}: not a readable PNG ({e})") from None
    return arr.reshape(h, w, info["planes"]), info["bitdepth"]


def read_image(path: str) -> np.ndarray:
    """(3, H, W) float32 in [0, 1] (`ImageF32::load_png`: 8-bit / 255, 16-bit / 65535)."""
    a, depth = read_png(path)
    if a.shape[2] != 3:
        raise DataError(f"{path}: expected an RGB image, found {a.shape[2]} channel(s)")
    scale = 1.0 / 65535.0 if depth == 16 else 1.0 / 255.0
    return np.ascontiguousarray(a.transpose(2, 0, 1).astype(np.float32) * np.float32(scale))


def read_disp(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """KITTI disparity PNG: (disp (H, W) float32 = v / 256, valid v > 0)."""
    a, depth = read_png(path)
    if a.shape[2] != 1 or depth != 16:
        raise DataError(f"{path}: expected a 16-bit grey KITTI disparity PNG")
    v = a[:, :, 0]
    return (v.astype(np.float32) / np.float32(256.0)) * (v > 0), v > 0


def read_flow(path: str) -> Tuple[np.ndarray, np.ndarray]:
    """KITTI flow PNG: (flow (2, H, W) float32 = (R, G) - 2^15) / 64, zero where invalid;
    valid where B > 0)."""
    a, depth = read_png(path)
    if a.shape[2] != 3 or depth != 16:
        raise DataError(f"{path}: expected a 16-bit RGB KITTI flow PNG")
    valid = a[:, :, 2] > 0
    uv = (a[:, :, :2].astype(np.float32) - np.float32(32768.0)) / np.float32(64.0)
    return np.ascontiguousarray(uv.transpose(2, 0, 1) * valid), valid


def read_obj_map(path: str) -> np.ndarray:
    a, _ = read_png(path)
    if a.shape[2] != 1:
        raise DataError(f"{path}: expected a one-channel obj_map PNG")
    return a[:, :, 0].astype(np.int64)


def _key_values(path: str) -> Dict[str, Tuple[int, str]]:
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except OSError as e:
        raise DataError(f"{path}: calibration file: {e.strerror}") from None
    out = {}
    for i, line in enumerate(text.splitlines()):
        line = line.strip()
        if not line:
            continue
        if ":" not in line:
            raise DataError(f"{path}:{i + 1}: no `key:` in line `{line}`")
        k, rest = line.split(":", 1)
        out[k.strip()] = (i + 1, rest.strip())
    return out


def _floats(kv, key: str, n: int, path: str) -> List[float]:
    if key not in kv:
        raise DataError(f"{path}: missing key `{key}`")
    line, rest = kv[key]
    toks = rest.split()
    if len(toks) != n:
        raise DataError(f"{path}:{line}: {key}: expected {n} numbers, found {len(toks)}")
    try:
        vals = [float(t) for t in toks]
    except ValueError:
        raise DataError(f"{path}:{line}: {key}: not a number") from None
    if not all(np.isfinite(vals)):
        raise DataError(f"{path}:{line}: {key}: non-finite value")
    return vals


@dataclass(frozen=True)
class Calib:
    """`data::kitti::Calib`: K of the left colour camera and the baseline (metres)."""

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float

    @staticmethod
    def from_projections(p2, p3, path: str) -> "Calib":
        fx, fy = p2[0], p2[5]
        if fx <= 0 or fy <= 0:
            raise DataError(f"{path}: focal lengths fx = {fx}, fy = {fy} must be positive")
        if p2[1] != 0 or p2[4] != 0 or p2[8] != 0 or p2[9] != 0 or p2[10] != 1:
            raise DataError(f"{path}: P2[:, :3] is not a zero-skew pinhole K ([fx 0 cx; 0 fy cy; 0 0 1])")
        b = (p2[3] - p3[3]) / fx
        if not (b > 0 and np.isfinite(b)):
            raise DataError(f"{path}: baseline (P2[0,3] - P3[0,3]) / fx = {b} m must be positive")
        return Calib(fx, fy, p2[2], p2[6], b)

    def scaled(self, sx: float, sy: float) -> "Calib":
        """`Calib::scaled` with `CxRule::Exact`."""
        return Calib(self.fx * sx, self.fy * sy, sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5,
                     self.baseline)

    def flipped(self, width: int) -> "Calib":
        return Calib(self.fx, self.fy, (width - 1.0) - self.cx, self.cy, self.baseline)

    def k(self) -> np.ndarray:
        """K row-major as f32 (`k_row_major_f32`)."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64).astype(np.float32)


def read_cam_to_cam(path: str) -> Calib:
    kv = _key_values(path)
    return Calib.from_projections(_floats(kv, "P_rect_02", 12, path), _floats(kv, "P_rect_03", 12, path), path)


def read_odometry_calib(path: str) -> Calib:
    kv = _key_values(path)
    return Calib.from_projections(_floats(kv, "P2", 12, path), _floats(kv, "P3", 12, path), path)


def read_raw_calib(path: str) -> Tuple[Calib, Tuple[int, int]]:
    kv = _key_values(path)
    s = _floats(kv, "S_rect_02", 2, path)
    if not all(v >= 1 and float(v).is_integer() and v < 1e6 for v in s):
        raise DataError(f"{path}: S_rect_02 = {s} is not a positive integer size")
    return read_cam_to_cam(path), (int(s[0]), int(s[1]))


def _png_stems(d: str, what: str) -> List[str]:
    try:
        names = os.listdir(d)
    except OSError as e:
        raise DataError(f"{d}: {what}: {e.strerror}") from None
    return sorted(n[:-4] for n in names if n.endswith(".png"))


def _dirs(d: str, what: str, keep=lambda n: True) -> List[str]:
    try:
        names = os.listdir(d)
    except OSError as e:
        raise DataError(f"{d}: {what}: {e.strerror}") from None
    return sorted(n for n in names if os.path.isdir(os.path.join(d, n)) and keep(n))


# --------------------------------------------------------------------------
# resizing (src/data/image.rs, the ground truth's nearest rule)
# --------------------------------------------------------------------------
def area_matrix(n: int, m: int) -> np.ndarray:
    """(m, n) box-filter weights: output o covers [o n / m, (o + 1) n / m)."""
    a = np.zeros((m, n), dtype=np.float64)
    scale = n / m
    for o in range(m):
        lo_o, hi_o = o * scale, (o + 1) * scale
        for i in range(int(np.floor(lo_o)), min(int(np.ceil(hi_o)), n)):
            lo, hi = max(lo_o, i), min(hi_o, i + 1)
            if hi > lo:
                a[o, i] = (hi - lo) / scale
    return a


def bilinear_matrix(n: int, m: int) -> np.ndarray:
    """(m, n) bilinear taps, x = (o + 0.5) n / m - 0.5 clamped to [0, n - 1]."""
    a = np.zeros((m, n), dtype=np.float64)
    for o in range(m):
        x = min(max((o + 0.5) * n / m - 0.5, 0.0), n - 1.0)
        i0 = int(np.floor(x))
        i1 = min(i0 + 1, n - 1)
        f = np.float32(x - i0)
        a[o, i0] += 1.0 - f
        a[o, i1] += f
    return a


def resize_image(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """`resize_image` of the loader (`to_network_size` of inference shrinks the same way)."""
    _, h0, w0 = img.shape
    if (w0, h0) == (w, h):
        return img
    if w <= w0 and h <= h0:
        ax, ay = area_matrix(w0, w), area_matrix(h0, h)
    else:
        ax, ay = bilinear_matrix(w0, w), bilinear_matrix(h0, h)
    out = np.einsum("yi,cij,xj->cyx", ay, img.astype(np.float64), ax)
    return out.astype(np.float32)


def nearest_index(n: int, m: int) -> np.ndarray:
    return np.minimum(np.floor((np.arange(m) + 0.5) * n / m).astype(np.int64), n - 1)


def resize_nearest(a: np.ndarray, w: int, h: int, flip: bool = False) -> np.ndarray:
    """Nearest resize of the last two axes; `flip` mirrors the output columns."""
    h0, w0 = a.shape[-2:]
    xs, ys = nearest_index(w0, w), nearest_index(h0, h)
    if flip:
        xs = xs[::-1]
    return a[..., ys[:, None], xs[None, :]]


# --------------------------------------------------------------------------
# items of a folder
# --------------------------------------------------------------------------
@dataclass
class Item:
    group: str
    kind: str                      # "frames" | "sceneflow"
    paths: Tuple[str, str, str, str] = ("", "", "", "")  # left t, right t, left t+1, right t+1
    calib: Optional[Calib] = None
    expected: Optional[Tuple[int, int]] = None
    split_dir: str = ""
    index: int = 0


@dataclass
class RawSample:
    images: List[List[np.ndarray]]                 # [eye][time] (3, H, W)
    calib: Calib
    disp: List[List[Optional[Tuple[np.ndarray, np.ndarray]]]] = field(
        default_factory=lambda: [[None, None], [None, None]])
    flow: List[List[Optional[Tuple[np.ndarray, np.ndarray]]]] = field(
        default_factory=lambda: [[None, None], [None, None]])
    obj_map: List[List[Optional[np.ndarray]]] = field(default_factory=lambda: [[None, None], [None, None]])


def scene_flow_dir(root: str) -> str:
    return root if os.path.isdir(os.path.join(root, "image_2")) else os.path.join(root, "training")


def scene_flow_indices(split: str) -> List[int]:
    stems = _png_stems(os.path.join(split, "image_2"), "KITTI 2015 left images (image_2)")
    idx = sorted(int(s[:-3]) for s in stems if s.endswith("_10") and s[:-3].isdigit())
    if not idx:
        raise DataError(f"{os.path.join(split, 'image_2')}: no NNNNNN_10.png frames")
    return idx


def _scene_flow_items(root: str) -> List[Item]:
    split = scene_flow_dir(root)
    return [Item(group=f"sceneflow:{split}:{i:06d}", kind="sceneflow", split_dir=split, index=i)
            for i in scene_flow_indices(split)]


def _frame_items(group: str, frames_l: str, frames_r: str, calib: Calib, expected=None) -> List[Item]:
    left = _png_stems(frames_l, "left colour frames")
    right = set(_png_stems(frames_r, "right colour frames"))
    if not left:
        raise DataError(f"{frames_l}: no PNG frames")
    for s in left:
        if s not in right:
            raise DataError(f"{os.path.join(frames_r, s + '.png')}: missing right frame of a left frame")
    p = lambda d, s: os.path.join(d, s + ".png")  # noqa: E731
    return [Item(group=group, kind="frames", calib=calib, expected=expected,
                 paths=(p(frames_l, left[i]), p(frames_r, left[i]), p(frames_l, left[i + 1]), p(frames_r, left[i + 1])))
            for i in range(len(left) - 1)]


def _odometry_items(root: str) -> List[Item]:
    items = []
    seq_root = os.path.join(root, "sequences")
    for sid in _dirs(seq_root, "KITTI odometry sequences folder"):
        d = os.path.join(seq_root, sid)
        calib = read_odometry_calib(os.path.join(d, "calib.txt"))
        items += _frame_items(f"odometry:{root}:{sid}", os.path.join(d, "image_2"), os.path.join(d, "image_3"), calib)
    return items


_DATE = re.compile(r"^\d{4}_\d{2}_\d{2}$")


def _raw_items(root: str) -> List[Item]:
    items = []
    for date in _dirs(root, "KITTI raw root", lambda n: bool(_DATE.match(n))):
        dd = os.path.join(root, date)
        drives = _dirs(dd, "KITTI raw date folder", lambda n: n.startswith(f"{date}_drive_") and n.endswith("_sync"))
        if not drives:
            continue
        calib, size = read_raw_calib(os.path.join(dd, "calib_cam_to_cam.txt"))
        for name in drives:
            d = os.path.join(dd, name)
            items += _frame_items(f"raw:{name}", os.path.join(d, "image_02", "data"), os.path.join(d, "image_03", "data"),
                                  calib, size)
    if not items:
        raise DataError(f"{root}: no DATE/DATE_drive_NNNN_sync folders")
    return items


def detect_layout(root: str) -> str:
    """`train::runner::detect_source`: "odometry", "sceneflow" or "raw"."""
    if os.path.isdir(os.path.join(root, "sequences")):
        return "odometry"
    if os.path.isdir(os.path.join(root, "training")) or os.path.isdir(os.path.join(root, "image_2")):
        return "sceneflow"
    if os.path.isdir(root):
        return "raw"
    raise DataError(f"{root}: not a folder")


class FolderDataset:
    """Every pair of a data folder (`Dataset::open` of the detected source)."""

    def __init__(self, root: str, items: Optional[List[Item]] = None, layout: Optional[str] = None):
        self.root = os.fspath(root)
        self.layout = layout or detect_layout(self.root)
        if items is None:
            items = {"odometry": _odometry_items, "sceneflow": _scene_flow_items, "raw": _raw_items}[self.layout](self.root)
        if not items:
            raise DataError(f"{self.root}: the dataset has no pairs")
        self.items = items

    def __len__(self) -> int:
        return len(self.items)

    def groups(self) -> List[str]:
        return sorted(set(i.group for i in self.items))

    def split(self, val_fraction: float, seed: int) -> Tuple["FolderDataset", "FolderDataset"]:
        """(train, validation), whole groups to one side (`Dataset::split`; the groups are
        drawn by a numpy permutation of `seed`, not the crate's ChaCha8 shuffle)."""
        if not 0.0 < val_fraction < 1.0:
            raise DataError(f"validation fraction {val_fraction} not in (0, 1)")
        groups = self.groups()
        if len(groups) < 2:
            raise DataError(f"{self.root}: cannot split {len(groups)} group(s) into train and validation without sharing one")
        order = np.random.default_rng(seed).permutation(len(groups))
        n = min(max(int(round(len(groups) * val_fraction)), 1), len(groups) - 1)
        val = set(groups[i] for i in order[:n])
        tr = [i for i in self.items if i.group not in val]
        va = [i for i in self.items if i.group in val]
        return FolderDataset(self.root, tr, self.layout), FolderDataset(self.root, va, self.layout)

    def available_skip(self, i: int, k: int) -> int:
        """`Dataset::available_skip` for folder items: consecutive pairs of the sequence."""
        it = self.items[i]
        if it.kind != "frames":
            return 1
        j = 1
        while j < k and i + j < len(self.items):
            a, b = self.items[i + j - 1], self.items[i + j]
            if not (a.group == b.group and a.paths[2] == b.paths[0] and a.paths[3] == b.paths[1]):
                break
            j += 1
        return j

    def load_raw(self, i: int, skip: int = 1) -> RawSample:
        it = self.items[i]
        if it.kind == "frames":
            last = self.items[i + skip - 1]
            imgs = [read_image(p) for p in (it.paths[0], it.paths[1], last.paths[2], last.paths[3])]
            size = (imgs[0].shape[2], imgs[0].shape[1])
            for p, im in zip((it.paths[0], it.paths[1], last.paths[2], last.paths[3]), imgs):
                if (im.shape[2], im.shape[1]) != size:
                    raise DataError(f"{p}: size {im.shape[2]}x{im.shape[1]} differs from the pair's {size[0]}x{size[1]}")
            if it.expected is not None and size != it.expected:
                raise DataError(f"{it.paths[0]}: image is {size[0]}x{size[1]}, S_rect_02 of calib_cam_to_cam.txt says "
                                f"{it.expected[0]}x{it.expected[1]}")
            return RawSample([[imgs[0], imgs[2]], [imgs[1], imgs[3]]], it.calib)
        d, k = it.split_dir, it.index
        paths = [os.path.join(d, f"image_{c}", f"{k:06d}_{t}.png") for t in (10, 11) for c in (2, 3)]
        imgs = [read_image(p) for p in paths]
        calib = read_cam_to_cam(os.path.join(d, "calib_cam_to_cam", f"{k:06d}.txt"))
        s = RawSample([[imgs[0], imgs[2]], [imgs[1], imgs[3]]], calib)
        size = imgs[0].shape[1:]

        def gt(folder):
            p = os.path.join(d, folder, f"{k:06d}_10.png")
            return p if os.path.isdir(os.path.join(d, folder)) else None

        def check(p, a):
            if a.shape[-2:] != size:
                raise DataError(f"{p}: size {a.shape[-1]}x{a.shape[-2]} differs from the left image's {size[1]}x{size[0]}")
            return a

        if (p := gt("disp_occ_0")):
            dv = read_disp(p)
            s.disp[0][0] = (check(p, dv[0]), dv[1])
        if (p := gt("disp_occ_1")):
            dv = read_disp(p)
            s.disp[0][1] = (check(p, dv[0]), dv[1])
        if (p := gt("flow_occ")):
            fv = read_flow(p)
            s.flow[0][0] = (check(p, fv[0]), fv[1])
        if (p := gt("obj_map")):
            s.obj_map[0][0] = check(p, read_obj_map(p))
        return s


# --------------------------------------------------------------------------
# samples and batches
# --------------------------------------------------------------------------
def augment_and_resize(raw: RawSample, flip: bool, reverse: bool, w: int, h: int) -> Dict[str, torch.Tensor]:
    """`data::loader::augment_and_resize` (no colour jitter): one sample as tensors."""
    el, er = (1, 0) if flip else (0, 1)
    t0, t1 = (1, 0) if reverse else (0, 1)

    def prep(img):
        r = resize_image(img, w, h)
        return np.ascontiguousarray(r[:, :, ::-1]) if flip else r

    h0, w0 = raw.images[0][0].shape[1:]
    calib = raw.calib.scaled(w / w0, h / h0)
    if flip:
        calib = calib.flipped(w)
    out = {
        "left_t": prep(raw.images[el][t0]), "right_t": prep(raw.images[er][t0]),
        "left_t1": prep(raw.images[el][t1]), "right_t1": prep(raw.images[er][t1]),
        "k": calib.k(), "baseline": np.float32(calib.baseline),
    }
    s = w / w0
    for key, d in (("disp", raw.disp[el][t0]), ("disp_t1", raw.disp[el][t1])):
        if d is not None:
            out[key] = (resize_nearest(d[0], w, h, flip) * np.float32(s))[None]
            out[key + "_valid"] = resize_nearest(d[1], w, h, flip)[None].astype(np.float32)
    f = raw.flow[el][t0]
    if f is not None:
        uv = resize_nearest(f[0], w, h, flip).copy()
        uv[0] *= np.float32(w / w0) * (-1 if flip else 1)
        uv[1] *= np.float32(h / h0)
        out["flow"] = uv
        out["flow_valid"] = resize_nearest(f[1], w, h, flip)[None].astype(np.float32)
    o = raw.obj_map[el][t0]
    if o is not None:
        out["obj_map"] = resize_nearest(o, w, h, flip)
    return {k: torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else torch.tensor(v)
            for k, v in out.items()}


GT_KEYS = (("disp", 1), ("disp_t1", 1), ("flow", 2))


def collate(samples: Sequence[Dict[str, torch.Tensor]]) -> Dict[str, torch.Tensor]:
    """`Batch::from_samples` with ground truth: maps a sample lacks (a flipped KITTI pair has
    no right-eye ground truth, a frame sequence none at all) are zeros with validity 0, as
    in the crate (so `use_gt_depth` then sees the far clamp, 80 m); `obj_map` only when
    every sample has one."""
    out = {k: torch.stack([s[k] for s in samples]) for k in ("left_t", "right_t", "left_t1", "right_t1", "k", "baseline")}
    h, w = out["left_t"].shape[-2:]
    for key, c in GT_KEYS:
        out[key] = torch.stack([s.get(key, torch.zeros(c, h, w)) for s in samples])
        out[key + "_valid"] = torch.stack([s.get(key + "_valid", torch.zeros(1, h, w)) for s in samples])
    if all("obj_map" in s for s in samples):
        out["obj_map"] = torch.stack([s["obj_map"] for s in samples])
    out["item"] = torch.tensor([int(s["item"]) for s in samples])
    return out


class PairSet(torch.utils.data.Dataset):
    """A `FolderDataset` as a torch Dataset of augmented samples at the network size.
    `set_epoch(e)` makes each item's draws (flip, reversal, frame skip) a function of
    `(seed, e, item)` as the crate's loader: every rank and every run draws the same."""

    def __init__(self, ds: FolderDataset, width: int, height: int, seed: int, flip_prob: float = 0.0,
                 reverse_prob: float = 0.0, frame_skip_max: int = 1):
        if not 1 <= frame_skip_max <= 16:
            raise DataError(f"frame_skip_max {frame_skip_max} not in 1..=16")
        self.ds, self.w, self.h, self.seed = ds, width, height, seed
        self.flip_prob, self.reverse_prob, self.frame_skip_max = flip_prob, reverse_prob, frame_skip_max
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, i: int) -> Dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, i])
        flip = bool(rng.random() < self.flip_prob) if self.flip_prob > 0 else False
        reverse = bool(rng.random() < self.reverse_prob) if self.reverse_prob > 0 else False
        k = 1
        if self.frame_skip_max > 1:
            k = self.ds.available_skip(i, int(rng.integers(1, self.frame_skip_max + 1)))
        s = augment_and_resize(self.ds.load_raw(i, k), flip, reverse, self.w, self.h)
        s["item"] = torch.tensor(i)
        return s
