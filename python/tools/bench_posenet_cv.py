"""The two `resflow bench` rows the reference's `bench.py` has no counterpart for, in PyTorch.

`posenet_cv_gn_fwd_bwd` and `posenet_cv1_gn_fwd_bwd` (`src/models/bench.rs`): the full PoseNet
with group norm (4 groups) and the local cost volume of I_t against I_t+1 (radius 3 at 1/2),
joined to the input images or (`cv1`) to the first convolution's features; batch 4 of random
frames in [0, 1]; one timed iteration = zero the gradients, a train-mode forward, sum(pose^2),
backward. Median and minimum of `--iters` iterations after `--warmup`, in ms, with
`torch.set_num_threads(--threads)` — the same protocol as `resflow bench --iters N --warmup W`.
The PyTorch side computes the volume's first convolution the long way (the volume upsampled to
H x W, then the 7x7 stride-2 convolution on 55 channels); the crate folds it
(`Tensor::conv2d_nearest_up`). Same network, same outputs up to rounding.

    python python/tools/bench_posenet_cv.py --width 208 --height 64 --iters 15
"""

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from resflow_torch.models import CostVolumeConfig, PoseNet, PoseNetConfig  # noqa: E402


def time_ms(warmup, iters, f):
    for _ in range(warmup):
        f()
    t = []
    for _ in range(iters):
        t0 = time.perf_counter()
        f()
        t.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(t), min(t)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--width", type=int, default=208)
    ap.add_argument("--height", type=int, default=64)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    x = torch.rand(a.batch, 6, a.height, a.width)
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    print(f"torch {torch.__version__} | threads {torch.get_num_threads()} | {cpu} | "
          f"{torch.backends.cpu.get_cpu_capability()}")
    for name, at_level in (("posenet_cv_gn_fwd_bwd", False), ("posenet_cv1_gn_fwd_bwd", True)):
        cfg = PoseNetConfig(group_norm=4, cost_volume=CostVolumeConfig(3, 1), cost_volume_at_level=at_level)
        net = PoseNet(cfg).train()

        def step():
            net.zero_grad(set_to_none=True)
            net(x).square().sum().backward()

        med, best = time_ms(a.warmup, a.iters, step)
        print(f"{name:24s} {a.width}x{a.height}  {med:9.1f} {best:9.1f}")


if __name__ == "__main__":
    main()
