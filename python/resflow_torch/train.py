"""Stereo pre-training (phase 0) and the paper's phases 1-3 with torch.distributed
DistributedDataParallel, on the crate's data folders, writing the crate's run folder
(`RUN/config.toml`, `RUN/stereo|phaseN/{latest,best}.safetensors`, `RUN/metrics.jsonl`) that
`resflow eval` / `infer` read unchanged.

    python -m resflow_torch.train --preset demo --data DIR --run RUN --phase 0,1,2,3
    python -m resflow_torch.train --config my.toml --data DIR --run RUN --phase all --nproc 2
    torchrun --nproc_per_node 8 -m resflow_torch.train --config my.toml --data DIR --run RUN

As `src/train/phases.rs` and `runner.rs`:
- phase 0 trains the stereo network (PSMNet's smooth-L1 on ground-truth disparity); phase 1
  PoseNet ({0.2, 0, 0}); phase 2 ResFlowNet, PoseNet frozen (its pose a constant, the
  ResFlowNet input detached); phase 3 both (PoseNet only with `phase3_train_posenet`). The
  stereo network is frozen (evaluation mode) in phases 1-3; its depth, or the ground-truth
  disparity's with `use_gt_depth`, is `B fx / max(d, B fx / 80)`.
- Each phase starts from the best checkpoint of the latest earlier phase that has one (the
  stereo pre-training: its `stereo.` weights only), with a fresh Adam (beta1, beta2 of the
  config, eps 1e-8) whose learning rate is `lr * 0.5^(epoch // lr_halve_every)`
  (`StepLr::halving`); the phase's `epochs` x (pairs // batch_size) steps, capped by
  `max_steps` (or `--max-steps`).
- After every epoch (and at the cap) validation on the held-out groups (`val_fraction`):
  pooled flow EPE / Fl against the ground truth (the stereo EPE in phase 0) and the phase's
  loss; the best by `checkpoint_metric` is `best.safetensors`; `latest.safetensors` every
  time. Checkpoints: all three networks, Adam's state under `adam.` (step, m, v of every
  trained parameter), metadata phase / step / epoch / batch / seed / best_val_epe / config.
- `--resume`: a phase with a `latest.safetensors` continues from it (weights, BatchNorm
  statistics, Adam's state, step, epoch / batch position, best score so far) instead of the
  previous phase's best, and gives the uninterrupted run's weights bit for bit (each epoch's
  order is a function of the seed and the epoch); the replay buffer is not saved, so a
  resumed phase with the replay starts it empty (its draws seeded with the step too, as the
  crate). A finished phase prints `phase N: already finished (S steps)` and writes nothing;
  without a checkpoint the phase starts fresh.

Data parallelism: `batch_size` is the global batch; each of the `world` processes takes
`batch_size / world` pairs of it (a DistributedSampler over the same seeded order). So that
the result is the crate's objective on the global batch, not a mean of per-process
objectives, the batch-pooled parts are pooled over the processes: the masked means
(`losses.pooled_over`), the stereo loss's pixel count, and the BatchNorm statistics of the
trained networks (`PooledBatchNorm`, a synchronised BatchNorm that also runs on CPU/gloo);
`python/tests/test_train.py` checks that 2 processes give the single-process losses and
weights.

The direct alignment of the pose (`pose_refine_iterations > 0`, `direct_align.py`, the
crate's `geometry::direct_align` step for step, no gradient): the losses see the refined pose
with PoseNet's gradient (`refined + (PoseNet - sg(PoseNet))`), a frozen PoseNet's motion is
refined too, `pose_distill` adds |PoseNet - refined| (weights 1 per metre, `pose_rotation_weight` = 10 per radian), and
the PoseNet replay (`pose_replay_steps / capacity / reverse`, `PoseReplay`) makes that many
PoseNet-only Adam steps after each training step on pairs drawn from the buffer of the pairs
seen and their refined motion (gathered over the processes; its draws come from torch's
generator of the crate's seed, not from the crate's ChaCha8 stream). With `pose_replay_frozen`
the replay also runs in phases 2 and 3 when they leave PoseNet frozen: PoseNet is in the
phase's Adam but gets gradients only from the replay steps (the objective's pose stays a
constant), fitted to the aligned motion of the frozen PoseNet.

`pose_refine_from = "posenet-and-stereo-pnp"` (`train::pnp_start`, `stereo_pnp.py`): per
pair the alignment also starts from a stereo-PnP pose (Lucas-Kanade tracks of the left images,
D_t and D_t+1, the crate's seeded RANSAC: sample i of the global batch seeded `seed + i`, each
pair of a frozen PoseNet on its own, so `seed + 0`) and the result of lower photometric cost
wins (`better_of_two_starts`), in training and validation as the crate's `batch_pose`.

Not implemented, refused with an error naming the key (never ignored): the keys that need
ground-truth camera motion, which the crate's folder readers do not give (`use_gt_pose`,
`pose_supervision`); `photometric_pre_smooth` and the other smoothness orders / guides (see
losses.py). `stereo_cache_mb` / `pose_cache` are exact caches of the crate and change no
value; the synth_* keys concern the crate's on-the-fly
generator (train on `resflow synth --out DIR` output here).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import socket
import sys
import time
import types
from typing import Dict, List, Optional, Sequence, Tuple

import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F

from . import direct_align as DA
from . import geometry as G
from . import losses as L
from . import stereo_pnp as SP
from .checkpoint import load_checkpoint, load_into, save_checkpoint
from .config import ConfigError, TrainConfig
from .data import DataError, FolderDataset, PairSet, collate
from .models import ResidualFlowSystem

MAX_DEPTH = 80.0
def pose_term_weights(cfg) -> tuple:
    """`phases::pose_term_weights`: 1 per metre, `pose_rotation_weight` (10) per radian."""
    r = float(cfg.pose_rotation_weight)
    return (1.0, 1.0, 1.0, r, r, r)


# --------------------------------------------------------------------------
# what is not implemented
# --------------------------------------------------------------------------
def check_supported(cfg: TrainConfig, phases: Sequence[int], origin: str = "config") -> None:
    """Refuses, naming the key, every setting whose effect train.py does not reproduce."""
    def no(key, why):
        raise ConfigError(f"{origin}: {key} = {cfg[key]!r}: {why}")
    if cfg.pose_refine_from not in ("posenet", "posenet-and-stereo-pnp"):
        no("pose_refine_from", "must be \"posenet\" or \"posenet-and-stereo-pnp\"")
    if cfg.pose_refine_from != "posenet" and cfg.pose_refine_iterations <= 0:
        no("pose_refine_from", "needs pose_refine_iterations > 0 (it chooses where the alignment starts)")
    if cfg.use_gt_pose:
        no("use_gt_pose", "the crate's folder readers give no ground-truth camera motion (only its on-the-fly "
           "generator does), so the crate would stop too")
    if cfg.pose_supervision != 0.0 and any(cfg.trains_posenet(p) for p in phases if p > 0):
        no("pose_supervision", "needs ground-truth camera motion, which the folder readers do not give")
    if cfg.photometric_pre_smooth:
        no("photometric_pre_smooth", "not implemented in losses.py")
    if cfg.smoothness_order != "second":
        no("smoothness_order", "only \"second\" is implemented in losses.py")
    if cfg.smoothness_guide != "depth-mean":
        no("smoothness_guide", "only \"depth-mean\" is implemented in losses.py")


# --------------------------------------------------------------------------
# processes
# --------------------------------------------------------------------------
class Dist:
    """The process group of a run (world 1: no torch.distributed at all)."""

    def __init__(self, rank: int = 0, world: int = 1, device: torch.device = torch.device("cpu"), group=None):
        self.rank, self.world, self.device, self.group = rank, world, device, group
        # plain DDP (each rank's own objective and BatchNorm statistics): only to show the checks see it
        self.per_rank = False

    @property
    def active(self) -> bool:
        return self.world > 1

    def sum(self, t: torch.Tensor) -> torch.Tensor:
        """Sum over the ranks of a constant (no gradient)."""
        if not self.active:
            return t
        t = t.detach().clone()
        dist.all_reduce(t, group=self.group)
        return t

    def sum_grad(self, t: torch.Tensor) -> torch.Tensor:
        """Sum over the ranks, differentiable (the gradient is summed back)."""
        if not self.active:
            return t
        import warnings
        from torch.distributed.nn.functional import all_reduce
        with warnings.catch_warnings():  # deprecated, but the differentiable one of every torch 2.x
            warnings.simplefilter("ignore", FutureWarning)
            return all_reduce(t, group=self.group)

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def pool(self) -> Optional[L.BatchPool]:
        return L.BatchPool(self.sum, self.world) if self.active and not self.per_rank else None


def _pooled_bn_forward(self, x: torch.Tensor) -> torch.Tensor:
    """BatchNorm over the whole batch of all ranks (training mode; evaluation as before)."""
    d: Dist = self._resflow_dist
    if not (self.training and d.active and not d.per_rank):
        return type(self).forward(self, x)
    dims = [0] + list(range(2, x.dim()))
    c = x.shape[1]
    shape = [1, c] + [1] * (x.dim() - 2)
    s = d.sum_grad(torch.cat([x.sum(dims), x.new_tensor([x.numel() // c])]))
    n = s[c].detach()
    mean = s[:c] / n
    xc = x - mean.view(shape)
    var = d.sum_grad((xc * xc).sum(dims)) / n
    y = xc * torch.rsqrt(var + self.eps).view(shape)
    if self.affine:
        y = y * self.weight.view(shape) + self.bias.view(shape)
    if self.track_running_stats:
        with torch.no_grad():
            self.num_batches_tracked.add_(1)
            f = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
            self.running_mean.mul_(1 - f).add_(mean.detach() * f)
            self.running_var.mul_(1 - f).add_(var.detach() * (n / max(float(n) - 1, 1.0)) * f)
    return y


def pool_batch_norm(module: nn.Module, d: Dist) -> int:
    """Makes every BatchNorm of `module` a pooled one over `d` (same parameters, buffers and
    names; the state dict is unchanged). Returns how many."""
    k = 0
    for m in module.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m._resflow_dist = d
            m.forward = types.MethodType(_pooled_bn_forward, m)
            k += 1
    return k


# --------------------------------------------------------------------------
# one step
# --------------------------------------------------------------------------
def set_trainable(sys_: ResidualFlowSystem, phase: int, cfg: TrainConfig) -> None:
    """`train::phases::set_trainable`."""
    pose = cfg.trains_posenet(phase) if phase > 0 else False
    res = phase in (2, 3)
    for net, on in ((sys_.stereo, phase == 0), (sys_.posenet, pose), (sys_.resflownet, res)):
        net.requires_grad_(on)
        net.train(on)


def depths(sys_: ResidualFlowSystem, b: Dict[str, torch.Tensor], cfg: TrainConfig) -> Tuple[torch.Tensor, torch.Tensor]:
    """`batch_depths`: D_t, D_t+1 from the frozen stereo network, or ground-truth disparity."""
    fb = (b["baseline"] * b["k"][:, 0, 0]).view(-1, 1, 1, 1)
    dmin = fb * (1.0 / MAX_DEPTH)
    if cfg.use_gt_depth:
        return fb / torch.maximum(b["disp"], dmin), fb / torch.maximum(b["disp_t1"], dmin)
    with torch.no_grad():
        was = sys_.stereo.training
        sys_.stereo.eval()
        out = []
        for left, right in ((b["left_t"], b["right_t"]), (b["left_t1"], b["right_t1"])):
            disp = sys_.stereo(left, right).reshape(left.shape[0], 1, *left.shape[-2:])
            out.append(fb / torch.maximum(disp, dmin))
        sys_.stereo.train(was)
    return out[0], out[1]


def better_of_two_starts(tgt, src, d_t, K, net: torch.Tensor, pnp: Sequence[Optional[object]],
                         rc: DA.DirectAlignConfig) -> torch.Tensor:
    """`phases::better_of_two_starts`: per sample, the direct alignment of lower final cost,
    started from PoseNet's `net` (N,6) or from the stereo-PnP pose where that fit succeeded
    (both alignments as one batch of 2N; each sample's alignment is independent of the
    others')."""
    if all(q is None for q in pnp):
        return DA.direct_align(tgt, src, d_t, K, net, rc).pose
    n = net.shape[0]
    start = torch.cat([net, net], 0).clone()
    for i, q in enumerate(pnp):
        if q is not None:
            start[n + i] = torch.as_tensor(q, dtype=torch.float32).to(net.dtype)
    two = lambda x: torch.cat([x, x], 0)  # noqa: E731
    both = DA.direct_align(two(tgt), two(src), two(d_t), two(K), start, rc)
    out = both.pose[:n].clone()
    for i, q in enumerate(pnp):
        if q is not None and bool(both.cost_final[n + i] < both.cost_final[i]):
            out[i] = both.pose[n + i]
    return out


def refine_motion(tgt, src, d_t, d_s, K, net: torch.Tensor, rc: DA.DirectAlignConfig, cfg: TrainConfig,
                  sample_index: Optional[Sequence[int]] = None) -> torch.Tensor:
    """`phases::posenet_motion`'s refinement of PoseNet's `net` (N,6, detached): the direct
    alignment from PoseNet, or with `pose_refine_from = "posenet-and-stereo-pnp"` the better
    of the alignments from PoseNet and from the stereo-PnP pose (`stereo_pnp.stereo_pnp_poses`
    on D_t, D_t+1, RANSAC of sample i seeded `seed + sample_index[i]`)."""
    if cfg.pose_refine_from != "posenet-and-stereo-pnp":
        return DA.direct_align(tgt, src, d_t, K, net, rc).pose
    pnp = SP.stereo_pnp_poses(tgt, src, d_t, d_s, K, cfg.seed, sample_index)
    return better_of_two_starts(tgt, src, d_t, K, net, pnp, rc)


def phase_parts(sys_: ResidualFlowSystem, cfg: TrainConfig, phase: int, b, d_t, d_s,
                sample_index: Optional[Sequence[int]] = None):
    """`phase_objective_parts`: (loss, parts, pose, rigid stage, residual flows).
    `sample_index`: the positions of the batch's samples in the global batch (a rank's share;
    default 0..N), which seed the stereo-PnP start as the crate's batch position does."""
    tgt, src, K = b["left_t"], b["left_t1"], b["k"]
    x = torch.cat([tgt, src], 1)
    trains_pose = cfg.trains_posenet(phase)
    rc = DA.config_of(cfg)
    if trains_pose:
        net = sys_.posenet(x)
        if rc is None:
            pose = net
        else:
            # `batch_pose`: the value is the refined pose, the gradient PoseNet's (straight-through)
            refined = refine_motion(tgt, src, d_t, d_s, K, net.detach(), rc, cfg, sample_index)
            pose = refined + (net - net.detach())
    else:
        with torch.no_grad():
            pose = sys_.posenet(x).detach()
            if rc is not None:
                # the frozen PoseNet's refined motion, each pair on its own (`pose_cache::frozen_poses`
                # calls `posenet_motion` per sample: a batch of one, so every stereo-PnP start is
                # seeded `seed + 0`)
                pose = torch.cat([refine_motion(tgt[i:i + 1], src[i:i + 1], d_t[i:i + 1], d_s[i:i + 1],
                                                K[i:i + 1], pose[i:i + 1], rc, cfg)
                                  for i in range(pose.shape[0])], 0) \
                    if cfg.pose_refine_from != "posenet" else DA.direct_align(tgt, src, d_t, K, pose, rc).pose
        net = None
    rig0, res = None, None
    if phase >= 2:
        inp, rig0 = L.resflownet_input(tgt, src, d_t, d_s, pose, K, cfg.alpha, cfg.cost_volume())
        if cfg.detach_input or phase == 2:
            inp = inp.detach()
        res = sys_.resflownet(inp)
    loss, parts = L.phase_objective(cfg, phase, tgt, src, d_t, d_s, pose, K, res, rig0)
    if trains_pose and net is not None and cfg.pose_distill > 0.0:
        w = net.new_tensor(pose_term_weights(cfg)).view(1, 6)
        dd = ((net - pose.detach()) * w).abs().mean()
        parts["pose_distill"] = dd
        loss = loss + cfg.pose_distill * dd
    return loss, parts, pose, rig0, res


def stereo_loss(sys_: ResidualFlowSystem, b, d: Dist):
    """PSMNet's loss (`losses::disparity_loss`): sum_k w_k sum_mask smoothL1(pred_k - gt) /
    |mask|, mask = valid & gt < maxdisp, |mask| pooled over the ranks."""
    if "disp" not in b:
        raise DataError("stereo pre-training needs ground-truth disparity (disp_occ_0)")
    preds = sys_.stereo(b["left_t"], b["right_t"])
    cfg = sys_.stereo.cfg
    gt, valid = b["disp"], b["disp_valid"]
    mask = ((valid != 0) & (gt < cfg.maxdisp)).to(gt.dtype)
    pooled = d.active and not d.per_rank
    count = d.sum(mask.sum()) if pooled else mask.sum()
    scale = d.world if pooled else 1
    terms = []
    for p in preds:
        p = p.reshape(gt.shape)
        if float(count) > 0:
            terms.append(F.smooth_l1_loss(p, gt, reduction="none", beta=1.0).mul(mask).sum() * scale / count)
        else:
            terms.append(p.sum() * 0.0)
    loss = sum(w * t for w, t in zip(cfg.weights, terms))
    return loss, {f"disp{i}": t for i, t in enumerate(terms)}


class PoseReplay:
    """`train::pose_replay::PoseReplay`: a ring buffer of (PoseNet input cat(I_t, I_t+1) (6,H,W),
    the pose the losses used (the refined motion)) of `capacity` pairs, the oldest replaced when
    full; `draws(n)` picks n entries uniformly with replacement and, with `reverse`, reverses
    each with probability 1/2 (frames swapped, target the inverse motion). The draws come from a
    torch generator of the crate's seed (`seed ^ (0x5eed0000 + phase)`), not its ChaCha8 stream:
    the same rule, not the same picks."""

    def __init__(self, capacity: int, reverse: bool, seed: int):
        if capacity <= 0:
            raise ConfigError("pose_replay_capacity: must be > 0")
        self.capacity, self.reverse = capacity, reverse
        self.inputs: List[torch.Tensor] = []
        self.targets: List[torch.Tensor] = []
        self.next = 0
        self.gen = torch.Generator().manual_seed(seed & ((1 << 63) - 1))

    def __len__(self) -> int:
        return len(self.inputs)

    def push(self, left_t: torch.Tensor, left_t1: torch.Tensor, pose: torch.Tensor) -> None:
        x = torch.cat([left_t, left_t1], 1).detach().cpu()
        pose = pose.detach().cpu()
        if x.shape[1] != 6 or tuple(pose.shape) != (x.shape[0], 6):
            raise ValueError(f"PoseReplay.push: frames {tuple(left_t.shape)} / {tuple(left_t1.shape)}, pose {tuple(pose.shape)}")
        if self.inputs and self.inputs[0].shape != x.shape[1:]:
            raise ValueError(f"PoseReplay.push: pairs of {tuple(x.shape[2:])} after pairs of {tuple(self.inputs[0].shape[1:])}")
        for i in range(x.shape[0]):
            if len(self.inputs) < self.capacity:
                self.inputs.append(x[i].clone())
                self.targets.append(pose[i].clone())
            else:
                self.inputs[self.next] = x[i].clone()
                self.targets[self.next] = pose[i].clone()
            self.next = (self.next + 1) % self.capacity

    def draws(self, n: int) -> List[Tuple[int, bool]]:
        if not self.inputs:
            raise ValueError("PoseReplay.draws: the buffer is empty")
        out = []
        for _ in range(n):
            i = int(torch.randint(len(self.inputs), (1,), generator=self.gen))
            rev = self.reverse and bool(torch.rand(1, generator=self.gen) < 0.5)
            out.append((i, rev))
        return out

    def batch(self, draws: Sequence[Tuple[int, bool]]) -> Tuple[torch.Tensor, torch.Tensor]:
        xs, ys = [], []
        for i, rev in draws:
            x, y = self.inputs[i], self.targets[i]
            if rev:
                x = torch.cat([x[3:], x[:3]], 0)
                y = DA.reverse_motion(y.view(1, 6)).view(6)
            xs.append(x)
            ys.append(y)
        return torch.stack(xs), torch.stack(ys)


def gather_batch(d: "Dist", *tensors: torch.Tensor) -> List[torch.Tensor]:
    """The global batch in the single process's order from each rank's share
    (DistributedSampler: rank r holds global positions r, r + world, ...)."""
    if not d.active:
        return list(tensors)
    out = []
    for t in tensors:
        parts = [torch.empty_like(t) for _ in range(d.world)]
        dist.all_gather(parts, t.detach().contiguous(), group=d.group)
        out.append(torch.stack(parts, 1).reshape(-1, *t.shape[1:]))
    return out


def replay_steps(sys_: ResidualFlowSystem, opt: torch.optim.Optimizer, replay: PoseReplay, steps: int, n: int,
                 d: "Dist", weights: tuple) -> float:
    """`phases::replay_steps`: `steps` PoseNet-only Adam steps, each on n pairs drawn from the
    buffer, on |PoseNet - target| weighted `weights` (1, 1, 1, 10, 10, 10), mean; returns the mean of the
    losses. Only PoseNet gets gradients (the others' stay None, so Adam leaves them and their
    moments alone). With several processes every rank holds the whole buffer and the same draws,
    takes its n / world of them, and the gradients are averaged (the mean over the n draws)."""
    total = 0.0
    dtype = next(sys_.posenet.parameters()).dtype
    w = torch.tensor(weights, dtype=dtype, device=d.device).view(1, 6)
    for _ in range(steps):
        draws = replay.draws(n)
        share = n // d.world
        x, target = replay.batch(draws[d.rank * share:(d.rank + 1) * share])
        x, target = x.to(d.device, dtype), target.to(d.device, dtype)
        opt.zero_grad(set_to_none=True)
        loss = ((sys_.posenet(x) - target) * w).abs().mean()
        loss.backward()
        if d.active:
            for p in sys_.posenet.parameters():
                if p.grad is not None:
                    dist.all_reduce(p.grad, group=d.group)
                    p.grad.div_(d.world)
        opt.step()
        total += float(d.sum(loss.detach())) / d.world
    opt.zero_grad(set_to_none=True)
    return total / max(steps, 1)


class PhaseStep(nn.Module):
    """The step's forward, for DistributedDataParallel: the loss of a (local) batch."""

    def __init__(self, system: ResidualFlowSystem, cfg: TrainConfig, phase: int, d: Dist):
        super().__init__()
        self.system, self.cfg, self.phase, self.d = system, cfg, phase, d

    def forward(self, b, d_t=None, d_s=None):
        with L.pooled_over(self.d.pool()):
            if self.phase == 0:
                loss, parts = stereo_loss(self.system, b, self.d)
            else:
                # rank r's sample j is sample world*j + r of the global batch (DistributedSampler)
                n = b["left_t"].shape[0]
                index = [self.d.world * j + self.d.rank for j in range(n)]
                loss, parts, pose, *_ = phase_parts(self.system, self.cfg, self.phase, b, d_t, d_s, index)
                self.last_pose = pose.detach()   # what the replay remembers (`parts.pose`)
        return loss, parts


# --------------------------------------------------------------------------
# run folder
# --------------------------------------------------------------------------
def phase_dir(run: str, phase: int) -> str:
    return os.path.join(run, "stereo" if phase == 0 else f"phase{phase}")


def best_checkpoint(run: str, phase: int) -> str:
    return os.path.join(phase_dir(run, phase), "best.safetensors")


def latest_checkpoint(run: str, phase: int) -> str:
    return os.path.join(phase_dir(run, phase), "latest.safetensors")


def load_phase_checkpoint(sys_: ResidualFlowSystem, run: str, phase: int) -> str:
    """`runner::load_phase_checkpoint`: phase 0 gives the stereo weights only."""
    path = best_checkpoint(run, phase)
    state, _ = load_checkpoint(path)
    if phase == 0:
        load_into(sys_.stereo, state, prefix="stereo.")
    else:
        load_into(sys_, state)
    return path


def load_previous(sys_: ResidualFlowSystem, run: str, phase: int) -> Optional[str]:
    for prev in range(phase - 1, -1, -1):
        if os.path.exists(best_checkpoint(run, prev)):
            return load_phase_checkpoint(sys_, run, prev)
    return None


def _f64(x: float) -> str:
    """A float as the crate's metadata holds it (`f64::to_string`; Rust's parser reads
    Python's repr too)."""
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return "NaN" if math.isnan(x) else repr(float(x))


def checkpoint_state(sys_: ResidualFlowSystem, opt: torch.optim.Optimizer, names: Dict[int, str]):
    state = dict(sys_.state_dict())
    for group in opt.param_groups:
        for p in group["params"]:
            s = opt.state.get(p)
            if not s:
                continue
            n = names[id(p)]
            state[f"adam.step.{n}"] = torch.tensor(int(float(s["step"])), dtype=torch.int64)
            state[f"adam.m.{n}"] = s["exp_avg"]
            state[f"adam.v.{n}"] = s["exp_avg_sq"]
    return state


def save(path, sys_, opt, names, cfg_text, phase, step, epoch, batch, best, seed):
    meta = {"phase": str(phase), "step": str(step), "epoch": str(epoch), "batch": str(batch), "seed": str(seed),
            "best_val_epe": _f64(best), "config": cfg_text}
    save_checkpoint(path, checkpoint_state(sys_, opt, names), meta)


# --------------------------------------------------------------------------
# validation (`train::phases::validate`)
# --------------------------------------------------------------------------
def _to(b, device, dtype):
    return {k: (v.to(device, dtype) if v.is_floating_point() else v.to(device)) for k, v in b.items()}


@torch.no_grad()
def validate(sys_: ResidualFlowSystem, cfg: TrainConfig, phase: int, val: PairSet, device) -> Dict[str, float]:
    B = cfg.batch_size
    n = len(val)
    dtype = next(sys_.parameters()).dtype
    epe_sum = out_n = pix = 0.0
    rig_sum = 0.0
    disp_err, disp_n = 0.0, 0
    loss_sum, batches = 0.0, 0
    for s in range(0, n, B):
        b = _to(collate([val[i] for i in range(s, min(s + B, n))]), device, dtype)
        if phase == 0:
            sys_.stereo.eval()
            disp = sys_.stereo(b["left_t"], b["right_t"]).reshape(b["disp"].shape) if "disp" in b else None
            if disp is not None:
                m = b["disp_valid"] > 0.5
                disp_err += float((disp - b["disp"]).abs()[m].double().sum())
                disp_n += int(m.sum())
            continue
        d_t, d_s = depths(sys_, b, cfg)
        sys_.posenet.eval()
        sys_.resflownet.eval()
        loss, _, pose, rig0, res = phase_parts(sys_, cfg, phase, b, d_t, d_s)
        rigid = rig0["fr"] if rig0 is not None else G.rigid_flow(d_t, pose, b["k"])
        total = rigid + res[0][: rigid.shape[0]] if phase >= 2 else rigid
        loss_sum += float(loss)
        batches += 1
        if "flow" in b:
            m = b["flow_valid"][:, 0] > 0.5
            gt = b["flow"].double()
            for f, acc in ((total, "tot"), (rigid, "rig")):
                e = (f.double() - gt).norm(dim=1)[m]
                if acc == "tot":
                    mag = gt.norm(dim=1)[m]
                    epe_sum += float(e.sum())
                    out_n += float(((e > 3.0) & (e > 0.05 * mag)).sum())
                    pix += float(m.sum())
                else:
                    rig_sum += float(e.sum())
    if phase == 0:
        return {"disp_epe": disp_err / disp_n if disp_n else 0.0}
    return {"epe": epe_sum / pix if pix else float("nan"), "fl": 100.0 * out_n / pix if pix else float("nan"),
            "epe_rigid": rig_sum / pix if pix else float("nan"), "loss": loss_sum / batches if batches else 0.0}


# --------------------------------------------------------------------------
# a phase
# --------------------------------------------------------------------------
def _log(run: str, rec: dict) -> None:
    with open(os.path.join(run, "metrics.jsonl"), "a", encoding="utf-8") as f:
        f.write(json.dumps(rec) + "\n")


def load_resume(sys_: ResidualFlowSystem, opt: torch.optim.Optimizer, names: Dict[int, str], path: str
                ) -> Tuple[int, int, int, float]:
    """`load_checkpoint(latest, sys, Some(adam))` of `phases::run_phase` with `--resume`: every
    tensor of the system (weights, BatchNorm statistics and counters), Adam's step / m / v of
    each parameter of `opt` that the file has (a parameter without entries starts fresh, as in
    the crate, whose Adam state is replaced by the file's), and (step, epoch, batch,
    best_val_epe) of the metadata (0, 0, 0, inf when absent)."""
    state, meta = load_checkpoint(path)
    load_into(sys_, state)
    for group in opt.param_groups:
        for p in group["params"]:
            n = names[id(p)]
            if f"adam.step.{n}" not in state:
                opt.state.pop(p, None)
                continue
            m, v = state[f"adam.m.{n}"], state[f"adam.v.{n}"]
            if m.shape != p.shape or v.shape != p.shape:
                raise DataError(f"{path}: adam.m/v.{n} of shape {tuple(m.shape)} / {tuple(v.shape)}, "
                                f"the parameter's is {tuple(p.shape)}")
            # torch's Adam reads the step with .item() (non-capturable): exact as a float up to 2^24
            opt.state[p] = {"step": torch.tensor(float(int(state[f"adam.step.{n}"])), dtype=torch.float32),
                            "exp_avg": m.to(p.device, p.dtype).clone(),
                            "exp_avg_sq": v.to(p.device, p.dtype).clone()}

    def num(k: str) -> float:
        try:
            return float(meta[k])
        except (KeyError, ValueError):
            return 0.0
    try:
        best = float(meta["best_val_epe"])
    except (KeyError, ValueError):
        best = float("inf")
    return int(num("step")), int(num("epoch")), int(num("batch")), best


def run_phase(sys_: ResidualFlowSystem, cfg: TrainConfig, cfg_text: str, phase: int, train: PairSet,
              val: Optional[PairSet], run: str, d: Dist, max_steps: int = 0, quiet: bool = False,
              resume: bool = False) -> dict:
    """`phases::run_phase`. With `resume` and the phase's `latest.safetensors`, continues from it
    (weights, BatchNorm statistics, Adam's state, the step, the epoch and batch position in the
    seeded order, the best score so far); a phase already at its step count trains nothing and
    writes nothing (`already_finished` in the report)."""
    os.makedirs(phase_dir(run, phase), exist_ok=True)
    if phase == 0:
        lr0, epochs, cap = cfg.stereo_lr, cfg.stereo_epochs, cfg.stereo_max_steps
    else:
        p = cfg.phase(phase)
        lr0, epochs, cap = p["lr"], p["epochs"], p["max_steps"]
    cap = max_steps if max_steps > 0 else cap
    B = cfg.batch_size
    if B % d.world:
        raise ConfigError(f"batch_size = {B} is the global batch and must be divisible by the {d.world} processes")
    per_epoch = len(train) // B
    if per_epoch == 0:
        raise DataError(f"{train.ds.root}: {len(train)} training pairs make no batch of {B}")
    total = epochs * per_epoch
    total = min(total, cap) if cap > 0 else total
    set_trainable(sys_, phase, cfg)
    names = {id(p): n for n, p in sys_.named_parameters()}
    params = [p for p in sys_.parameters() if p.requires_grad]
    frozen_replay = phase > 0 and not cfg.trains_posenet(phase) and cfg.replays_pose(phase, DA.config_of(cfg) is not None)
    if frozen_replay:  # `pose_replay_frozen`: the replay's own steps train the otherwise frozen PoseNet
        params += list(sys_.posenet.parameters())
    opt = torch.optim.Adam(params, lr=lr0, betas=(cfg.beta1, cfg.beta2), eps=1e-8, foreach=False)
    step, start_epoch, start_batch, best, losses = 0, 0, 0, float("inf"), []
    latest, bestp = latest_checkpoint(run, phase), best_checkpoint(run, phase)
    label = "stereo" if phase == 0 else f"phase {phase}"
    if resume and os.path.exists(latest):
        step, start_epoch, start_batch, best = load_resume(sys_, opt, names, latest)
    if resume and step > 0 and step >= total:
        # a finished phase: resuming it trains nothing and writes nothing
        if d.rank == 0:
            print(f"{label}: already finished ({step} steps); --resume changed nothing ({latest})", flush=True)
        return {"phase": phase, "steps": step, "losses": [], "checkpoint": latest, "already_finished": True}
    step_module = PhaseStep(sys_, cfg, phase, d)
    if d.active:
        kw = {"device_ids": [d.device.index]} if d.device.type == "cuda" else {}
        try:  # the BatchNorm statistics are pooled, so equal on every rank: no buffer sync needed
            model = nn.parallel.DistributedDataParallel(step_module, forward_sync_buffers=False, **kw)
        except TypeError:  # torch before forward_sync_buffers
            model = nn.parallel.DistributedDataParallel(step_module, broadcast_buffers=False, **kw)
    else:
        model = step_module
    # each epoch's order is a function of (seed, epoch) (the sampler's permutation, PairSet's
    # draws), so a resumed phase sees the batches the uninterrupted one would have
    sampler = torch.utils.data.distributed.DistributedSampler(
        train, num_replicas=d.world, rank=d.rank, shuffle=True, seed=cfg.seed, drop_last=True)
    local = B // d.world
    replay = None
    if phase > 0 and cfg.replays_pose(phase, DA.config_of(cfg) is not None):
        # the buffer is not in the checkpoint: a resumed phase starts it empty, its draws seeded
        # with the step too (as the crate)
        replay = PoseReplay(cfg.pose_replay_capacity, cfg.pose_replay_reverse,
                            cfg.seed ^ (0x5EED0000 + phase) ^ step)
    t0 = time.time()
    dtype = next(sys_.parameters()).dtype
    for epoch in range(start_epoch, epochs):
        if step >= total:
            break
        lr = lr0 * 0.5 ** (epoch // max(cfg.lr_halve_every, 1))
        for g in opt.param_groups:
            g["lr"] = lr
        sampler.set_epoch(epoch)
        train.set_epoch(epoch)
        order = list(sampler)
        for bi in range(start_batch if epoch == start_epoch else 0, per_epoch):
            if step >= total:
                break
            b = _to(collate([train[i] for i in order[bi * local:(bi + 1) * local]]), d.device, dtype)
            d_t = d_s = None
            if phase > 0:
                d_t, d_s = depths(sys_, b, cfg)
            loss, parts = model(b, d_t, d_s)
            value = float(d.sum(loss.detach())) / d.world
            if not math.isfinite(value):
                bad = [k for k, v in parts.items() if v.dim() == 0 and not math.isfinite(float(v))]
                raise FloatingPointError(f"{label} step {step}: non-finite loss term {bad[0] if bad else 'loss'} "
                                         f"({value}); last checkpoint {latest}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            for n_, p in sys_.named_parameters():
                if p.grad is not None and not torch.isfinite(p.grad).all():
                    raise FloatingPointError(f"{label} step {step}: non-finite gradient of {n_}; last checkpoint {latest}")
            opt.step()
            terms = [[k, float(d.sum(v.detach())) / d.world] for k, v in parts.items() if v.dim() == 0]
            if replay is not None:
                replay.push(*gather_batch(d, b["left_t"], b["left_t1"], step_module.last_pose))
                if frozen_replay:
                    sys_.posenet.requires_grad_(True)
                mean = replay_steps(sys_, opt, replay, cfg.pose_replay_steps, cfg.replay_batch(B), d,
                                    pose_term_weights(cfg))
                if frozen_replay:
                    sys_.posenet.requires_grad_(False)
                if not math.isfinite(mean):
                    raise FloatingPointError(f"{label} step {step}: non-finite loss term pose_replay ({mean}); "
                                             f"last checkpoint {latest}")
                terms.append(["pose_replay", mean])
            step += 1
            losses.append(value)
            if d.rank == 0:
                _log(run, {"phase": phase, "epoch": epoch, "step": step, "lr": lr, "loss": value, "terms": terms,
                           "seconds": time.time() - t0, "world": d.world})
                if not quiet:
                    print(f"{label} epoch {epoch} step {step}/{total}: loss {value:.6f}", flush=True)
            last_of_epoch = bi + 1 == per_epoch
            nxt = (epoch + 1, 0) if last_of_epoch else (epoch, bi + 1)
            if step >= total or last_of_epoch:
                if d.rank == 0:
                    if val is not None:
                        v = validate(sys_, cfg, phase, val, d.device)
                        set_trainable(sys_, phase, cfg)
                        score = v["disp_epe"] if phase == 0 else (v["epe"] if cfg.checkpoint_metric == "epe" else v["loss"])
                        _log(run, {"phase": phase, "epoch": epoch, "step": step, "validation": v})
                        if not quiet:
                            print(f"{label} epoch {epoch}: validation " + ", ".join(f"{k} {x:.4f}" for k, x in v.items()),
                                  flush=True)
                        if score < best:
                            best = score
                            save(bestp, sys_, opt, names, cfg_text, phase, step, *nxt, best, cfg.seed)
                    save(latest, sys_, opt, names, cfg_text, phase, step, *nxt, best, cfg.seed)
                d.barrier()
    if d.rank == 0 and not os.path.exists(bestp) and os.path.exists(latest):
        shutil.copyfile(latest, bestp)
    d.barrier()
    return {"phase": phase, "steps": step, "losses": losses, "checkpoint": latest, "already_finished": False}


def run_phases(cfg: TrainConfig, cfg_text: str, data: str, run: str, phases: Sequence[int], d: Dist,
               max_steps: int = 0, no_validation: bool = False, dtype=torch.float32, quiet: bool = False,
               resume: bool = False) -> List[dict]:
    """`runner::run_phases`: each phase from the best checkpoint of the latest earlier phase that
    has one or, with `resume` and its own `latest.safetensors`, from that."""
    check_supported(cfg, phases)
    if d.rank == 0:
        os.makedirs(run, exist_ok=True)
        cpath = os.path.join(run, "config.toml")
        old = None
        if os.path.exists(cpath):
            with open(cpath, encoding="utf-8") as f:
                old = f.read()
        if old != cfg_text:  # the same text is not rewritten: a resume that trains nothing touches no file
            with open(cpath, "w", encoding="utf-8") as f:
                f.write(cfg_text)
    d.barrier()
    ds = FolderDataset(data)
    tr, va = ds.split(cfg.val_fraction, cfg.seed) if cfg.val_fraction > 0 else (ds, ds)
    train = PairSet(tr, cfg.width, cfg.height, cfg.seed, 0.5 if cfg.flip else 0.0, 0.5 if cfg.time_reversal else 0.0,
                    cfg.frame_skip_max)
    val = None if no_validation else PairSet(va, cfg.width, cfg.height, cfg.seed)
    torch.manual_seed(cfg.seed)
    sys_ = ResidualFlowSystem(cfg.system_config()).to(d.device, dtype)
    pool_batch_norm(sys_, d)
    reports = []
    for phase in phases:
        if not (resume and os.path.exists(latest_checkpoint(run, phase))):
            load_previous(sys_, run, phase)
            if phase > 0 and not cfg.use_gt_depth and not os.path.exists(best_checkpoint(run, 0)):
                raise DataError(f"{run}: no stereo checkpoint (train phase 0 first, or set use_gt_depth = true)")
        reports.append(run_phase(sys_, cfg, cfg_text, phase, train, val, run, d, max_steps, quiet, resume))
    return reports


# --------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------
def parse_phases(s: str) -> List[int]:
    if s == "all":
        return [1, 2, 3]
    try:
        out = [int(x) for x in s.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--phase {s!r}: expected all or a list like 0,1,2,3") from None
    if any(p not in (0, 1, 2, 3) for p in out):
        raise argparse.ArgumentTypeError(f"--phase {s!r}: phases are 0 (stereo), 1, 2, 3")
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m resflow_torch.train", description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", help="a run configuration (the crate's TOML keys)")
    src.add_argument("--preset", help="demo, cpu-small or paper")
    ap.add_argument("--data", required=True, help="data folder (KITTI raw, odometry `sequences/`, KITTI-2015 layout, "
                                                  "or `resflow synth --out` output)")
    ap.add_argument("--run", required=True, help="run folder (created)")
    ap.add_argument("--phase", type=parse_phases, default=[1, 2, 3], help="all (= 1,2,3) or a list, 0 = stereo")
    ap.add_argument("--max-steps", type=int, default=0, help="cap every phase at this many steps (0: the config's)")
    ap.add_argument("--no-validation", action="store_true")
    ap.add_argument("--resume", action="store_true",
                    help="continue each phase from its latest.safetensors (weights, BatchNorm statistics, Adam, "
                         "step and data position, best so far); a finished phase trains and writes nothing")
    ap.add_argument("--nproc", type=int, default=1, help="spawn this many local processes (loopback; "
                                                          "under torchrun leave it at 1)")
    ap.add_argument("--backend", default="auto", choices=["auto", "gloo", "nccl"])
    ap.add_argument("--threads", type=int, default=0, help="torch threads per process (0: torch's default)")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"],
                    help="float64 only for checks: the crate's checkpoints are f32")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--per-rank-objective", action="store_true",
                    help="for checks only: plain DDP, each rank's own batch-pooled terms and BatchNorm statistics "
                         "(not the crate's objective of the global batch)")
    return ap


def load_config(args) -> Tuple[TrainConfig, str]:
    if args.config:
        cfg = TrainConfig.load(args.config)
        return cfg, cfg.to_toml()
    cfg = TrainConfig.preset(args.preset)
    return cfg, cfg.to_toml()


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def worker(rank: int, world: int, args, local_rank: Optional[int] = None) -> List[dict]:
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    backend = args.backend if args.backend != "auto" else ("nccl" if torch.cuda.is_available() else "gloo")
    lr = rank if local_rank is None else local_rank
    device = torch.device(f"cuda:{lr}") if backend == "nccl" else torch.device("cpu")
    if backend == "nccl":
        torch.cuda.set_device(device)
    group = None
    if world > 1:
        dist.init_process_group(backend, rank=rank, world_size=world)
        group = dist.new_group(backend=backend)  # the loss / BatchNorm pooling, apart from DDP's buckets
    d = Dist(rank, world, device, group)
    d.per_rank = args.per_rank_objective
    try:
        cfg, text = load_config(args)
        return run_phases(cfg, text, args.data, args.run, args.phase, d, args.max_steps, args.no_validation,
                          getattr(torch, args.dtype), args.quiet, args.resume)
    finally:
        if world > 1:
            dist.destroy_process_group()


def _spawned(rank: int, world: int, args) -> None:
    worker(rank, world, args)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cfg, _ = load_config(args)  # errors before any process starts
        check_supported(cfg, args.phase, args.config or f"preset {args.preset}")
        if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:  # torchrun
            worker(int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), args, int(os.environ.get("LOCAL_RANK", 0)))
        elif args.nproc > 1:
            os.environ["MASTER_ADDR"] = "127.0.0.1"
            if os.path.exists("/sys/class/net/lo"):
                os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")  # loopback only
            os.environ["MASTER_PORT"] = str(free_port())
            torch.multiprocessing.spawn(_spawned, args=(args.nproc, args), nprocs=args.nproc, join=True)
        else:
            worker(0, 1, args)
    except (ConfigError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
