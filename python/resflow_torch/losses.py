"""Photometric error, masked means and the depth-aware smoothness L_das as the crate's
`src/losses/` computes them at the paper's settings (SPEC sections 6-7): SSIM weight
alpha (the TOML's `alpha`, 0.7), second-order smoothness guided by D / mean(D)
(`smoothness_order = "second"`, `smoothness_guide = "depth-mean"`). The multi-scale phase
objectives are not here yet (issue 17, next slice).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-channel SSIM map, reflection-pad 1, 3x3 mean, biased variances."""
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sxx = F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x
    syy = F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y
    sxy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    n = (2 * mu_x * mu_y + SSIM_C1) * (2 * sxy + SSIM_C2)
    d = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sxx + syy + SSIM_C2)
    return n / d


def dssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.clamp((1 - ssim(x, y)) / 2, 0, 1)


def photometric_map(tgt: torch.Tensor, warped: torch.Tensor, alpha: float = 0.7) -> torch.Tensor:
    """SPEC Eq. 3, (B,1,H,W): (1 - alpha) mean_c |tgt - warped| + alpha mean_c DSSIM."""
    l1 = (tgt - warped).abs().mean(1, keepdim=True)
    return (1 - alpha) * l1 + alpha * dssim(tgt, warped).mean(1, keepdim=True)


def masked_mean(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum(mask err) / max(sum(mask), 1), the mask a constant."""
    return (err * mask).sum() / mask.sum().clamp(min=1.0)


def depth_aware_smoothness(flow: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """SPEC Eq. 7, L_das at one scale (no 1/2^s factor): sum over x and y of
    mean |lap F|_1 exp(-|lap Dn|), lap the valid 3-tap second difference, Dn = D / mean(D)
    per image (a constant)."""
    dn = (depth / depth.mean(dim=(1, 2, 3), keepdim=True)).detach()
    fxx = flow[..., :, 2:] - 2 * flow[..., :, 1:-1] + flow[..., :, :-2]
    fyy = flow[..., 2:, :] - 2 * flow[..., 1:-1, :] + flow[..., :-2, :]
    wx = torch.exp(-(dn[..., :, 2:] - 2 * dn[..., :, 1:-1] + dn[..., :, :-2]).abs())
    wy = torch.exp(-(dn[..., 2:, :] - 2 * dn[..., 1:-1, :] + dn[..., :-2, :]).abs())
    return (fxx.abs().sum(1, keepdim=True) * wx).mean() + (fyy.abs().sum(1, keepdim=True) * wy).mean()
