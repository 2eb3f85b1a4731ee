"""`resflow eval flow` in PyTorch: a run folder's networks on a KITTI-2015-layout folder,
scored with the crate's KITTI metrics (`src/pipeline/evaluate.rs`, `src/eval/flow.rs`,
`src/eval/stats.rs`), so a checkpoint's numbers can be had on either side.

Per pair, as `pipeline::pair::predict_pair`: the four images area-resized to the run's
width x height (`to_network_size`, area also when enlarging), K scaled by the exact
pixel-centre rule; depth from the stereo network in evaluation mode (or the ground-truth
disparity with `use_gt_depth`), `B fx / max(d, B fx / 80)`; PoseNet's pose; the rigid flow
and ResFlowNet's residual (from phase 2 on) on the detached input; the total flow
bilinearly resized to the ground truth's size (half-pixel rule, u and v scaled by the size
ratios) and quantised as a KITTI PNG stores it (1/64 px).

Metrics (`FlowAccumulator`): EPE = |F - F_gt|_2 over the valid ground-truth pixels; an
outlier (Fl) where EPE > 3 px and EPE > 5 % of |F_gt|; per region (all, background =
obj_map 0, foreground = obj_map > 0): `kitti_pooled` (sums over all images / all pixels)
and `per_image_mean` (the mean of the images' own values, over images with a pixel in the
region); for `flow_noc`, `flow_occ` (total flow) and `rigid_occ` (the rigid flow).

    python -m resflow_torch.evaluate --data DIR --run RUN [--phase P] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Dict, List, Optional

import numpy as np
import torch

from . import geometry as G
from . import direct_align as DA
from . import losses as L
from .checkpoint import load_checkpoint, load_into
from .config import ConfigError, load_run_config
from .data import (DataError, area_matrix, bilinear_matrix, read_cam_to_cam, read_disp, read_flow, read_image,
                   read_obj_map, resize_nearest, scene_flow_dir, scene_flow_indices)
from .models import ResidualFlowSystem

MAX_DEPTH = 80.0


class RegionAcc:
    def __init__(self):
        self.pixels = 0
        self.outliers = 0
        self.epe_sum = 0.0
        self.images = 0
        self.img_epe = 0.0
        self.img_out = 0.0

    def add(self, e: np.ndarray, out: np.ndarray) -> None:
        if e.size == 0:
            return
        self.pixels += e.size
        self.outliers += int(out.sum())
        self.epe_sum += float(e.sum())
        self.images += 1
        self.img_epe += float(e.sum()) / e.size
        self.img_out += float(out.sum()) / e.size

    def metrics(self) -> Optional[dict]:
        if self.pixels == 0:
            return None
        return {"pixels": self.pixels, "images": self.images,
                "kitti_pooled": {"epe": self.epe_sum / self.pixels, "outlier_percent": 100.0 * self.outliers / self.pixels},
                "per_image_mean": {"epe": self.img_epe / self.images, "outlier_percent": 100.0 * self.img_out / self.images}}


class FlowAcc:
    """`FlowAccumulator` with the KITTI outlier rule (3 px and 5 %)."""

    def __init__(self):
        self.all, self.bg, self.fg = RegionAcc(), RegionAcc(), RegionAcc()
        self.images = 0

    def add(self, u: np.ndarray, v: np.ndarray, gt: np.ndarray, valid: np.ndarray, obj: Optional[np.ndarray]) -> None:
        ug, vg = gt[0].astype(np.float64)[valid], gt[1].astype(np.float64)[valid]
        e = np.hypot(u.astype(np.float64)[valid] - ug, v.astype(np.float64)[valid] - vg)
        out = (e > 3.0) & (e > 0.05 * np.hypot(ug, vg))
        self.images += 1
        self.all.add(e, out)
        if obj is not None:
            o = obj[valid]
            self.bg.add(e[o == 0], out[o == 0])
            self.fg.add(e[o > 0], out[o > 0])

    def metrics(self) -> dict:
        return {"images": self.images, "all": self.all.metrics(), "background": self.bg.metrics(),
                "foreground": self.fg.metrics()}


def kitti_quantize(x: np.ndarray) -> np.ndarray:
    """A flow value after a KITTI PNG write and read: clamp(round(x 64 + 2^15)) / 64."""
    s = np.clip(np.floor(x.astype(np.float64) * 64.0 + 32768.0 + 0.5), 0, 65535)
    return ((s.astype(np.float32) - np.float32(32768.0)) / np.float32(64.0)).astype(np.float32)


def resize_flow(u: np.ndarray, v: np.ndarray, w: int, h: int):
    """`eval::flow::resize_flow` (bilinear, half-pixel, values times the size ratio)."""
    h0, w0 = u.shape
    if (w0, h0) == (w, h):
        return u, v
    ax, ay = bilinear_matrix(w0, w), bilinear_matrix(h0, h)
    r = lambda p: (ay @ p.astype(np.float64) @ ax.T).astype(np.float32)  # noqa: E731
    return ((r(u).astype(np.float64) * (w / w0)).astype(np.float32),
            (r(v).astype(np.float64) * (h / h0)).astype(np.float32))


def to_network_size(img: np.ndarray, w: int, h: int) -> np.ndarray:
    _, h0, w0 = img.shape
    if (w0, h0) == (w, h):
        return img
    return np.einsum("yi,cij,xj->cyx", area_matrix(h0, h), img.astype(np.float64), area_matrix(w0, w)).astype(np.float32)


def latest_phase(run: str) -> int:
    for p in (3, 2, 1, 0):
        if os.path.exists(os.path.join(run, "stereo" if p == 0 else f"phase{p}", "best.safetensors")):
            return p
    raise DataError(f"{run}: no checkpoint")


def load_run(run: str, phase: Optional[int]):
    cfg = load_run_config(run)
    if cfg.use_gt_pose:
        raise ConfigError(f"{run}/config.toml: use_gt_pose = true is not implemented here")
    phase = latest_phase(run) if phase is None else phase
    if phase == 0:
        raise ConfigError(f"{run}: phase 0 gives the stereo network only; the crate evaluates it with its own seeded "
                          "PoseNet / ResFlowNet, which PyTorch does not reproduce: evaluate phase 1, 2 or 3")
    path = os.path.join(run, f"phase{phase}", "best.safetensors")
    if not os.path.exists(path):
        raise DataError(f"{path}: no checkpoint of phase {phase}")
    sys_ = ResidualFlowSystem(cfg.system_config())
    state, _ = load_checkpoint(path)
    load_into(sys_, state)
    sys_.eval()
    return cfg, sys_, phase, path


@torch.no_grad()
def evaluate_flow(run: str, data: str, phase: Optional[int] = None) -> dict:
    cfg, sys_, phase, path = load_run(run, phase)
    split = scene_flow_dir(data)
    w, h = cfg.width, cfg.height
    acc = {"flow_noc": FlowAcc(), "flow_occ": FlowAcc(), "rigid_occ": FlowAcc()}
    for index in scene_flow_indices(split):
        p = lambda folder, t=10: os.path.join(split, folder, f"{index:06d}_{t}.png")  # noqa: E731
        imgs = [read_image(p(f"image_{c}", t)) for t in (10, 11) for c in (2, 3)]
        gh, gw = imgs[0].shape[1:]
        calib = read_cam_to_cam(os.path.join(split, "calib_cam_to_cam", f"{index:06d}.txt")).scaled(w / gw, h / gh)
        lt, rt, lt1, rt1 = (torch.from_numpy(to_network_size(i, w, h))[None] for i in imgs)
        K = torch.from_numpy(calib.k())[None]
        fb = calib.fx * calib.baseline
        if cfg.use_gt_depth:
            ds = []
            for folder in ("disp_occ_0", "disp_occ_1"):
                d, ok = read_disp(p(folder))
                d = torch.from_numpy(np.ascontiguousarray(resize_nearest(d * ok, w, h) * np.float32(w / gw)))[None, None]
                ds.append(d)
        else:
            ds = [sys_.stereo(a, b).reshape(1, 1, h, w) for a, b in ((lt, rt), (lt1, rt1))]
        fbt = torch.tensor(fb, dtype=torch.float64).float()
        d_t, d_s = (fbt / torch.maximum(d, fbt * (1.0 / MAX_DEPTH)) for d in ds)
        pose = sys_.posenet(torch.cat([lt, lt1], 1))
        rc = DA.config_of(cfg)
        if rc is not None:  # `ResidualFlowSystem::predict` with `pose_refine`
            pose = DA.direct_align(lt, lt1, d_t, K, pose, rc).pose
        inp, rig = L.resflownet_input(lt, lt1, d_t, d_s, pose, K, cfg.alpha, cfg.cost_volume())
        rigid = rig["fr"]
        total = rigid + sys_.resflownet(inp)[0][:1] if phase >= 2 else rigid
        obj = read_obj_map(p("obj_map")) if os.path.isdir(os.path.join(split, "obj_map")) else None
        for name, flow, folder in (("flow_noc", total, "flow_noc"), ("flow_occ", total, "flow_occ"),
                                   ("rigid_occ", rigid, "flow_occ")):
            if not os.path.isdir(os.path.join(split, folder)):
                continue
            gt, valid = read_flow(p(folder))
            u, v = resize_flow(flow[0, 0].numpy(), flow[0, 1].numpy(), gw, gh)
            acc[name].add(kitti_quantize(u), kitti_quantize(v), gt, valid, obj)
    return {"checkpoint": path, "phase": phase, "pairs": len(scene_flow_indices(split)),
            **{k: a.metrics() for k, a in acc.items()}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m resflow_torch.evaluate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--run", required=True)
    ap.add_argument("--phase", type=int, default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    try:
        r = evaluate_flow(a.run, a.data, a.phase)
    except (ConfigError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for k in ("flow_noc", "flow_occ", "rigid_occ"):
        m = r[k]
        for region in ("all", "background", "foreground"):
            x = m.get(region) if m else None
            if x:
                print(f"{k:10s} {region:10s} {x['pixels']:8d} px  EPE {x['kitti_pooled']['epe']:.4f}  "
                      f"Fl {x['kitti_pooled']['outlier_percent']:.3f} %")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump(r, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
