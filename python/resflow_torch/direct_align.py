"""The crate's direct photometric alignment of the camera motion (`src/geometry/direct_align.rs`),
step for step: robust Gauss-Newton (Levenberg-Marquardt) on the pixel residuals

    E(xi) = sum_p sum_c huber_delta(I_t(p)_c - I_t+1(p + F_rig(p; D_t, xi))_c)

over xi = [tx, ty, tz, rx, ry, rz] (R = Rx Ry Rz), coarse to fine over `levels` area-averaged
pyramid levels (K divided by 2^s), `iterations` LM iterations per level, the Jacobian by
forward differences of the warp (0.01 m, 0.001 rad), IRLS weights of the Huber penalty, the
damping lambda (1e-3 at each level, /3 after an accepted step with floor 1e-6, x4 after a
rejected one), a step accepted only when the mean cost falls by more than 1e-10, and a sample
whose final cost is not below its initial one keeps its initial pose. No gradient anywhere
(the crate's `no_grad`); each sample is solved on its own.

As the crate, the sample positions are computed in f64 and rounded to f32, the bilinear
sampling (zeros outside, the crate's tap order and weights) and the residuals are f32, the
normal equations and the costs f64.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import torch
import torch.nn.functional as F

from .geometry import Z_MIN, euler2mat

# the least decrease of the mean cost that counts as an improvement (MIN_GAIN)
MIN_GAIN = 1e-10


@dataclass(frozen=True)
class DirectAlignConfig:
    """`geometry::DirectAlignConfig` (the defaults are the crate's)."""

    levels: int = 3
    iterations: int = 5
    huber: float = 0.01
    fd_step: Tuple[float, float] = (0.01, 0.001)
    border: float = 1.0
    max_depth: float = float("inf")


def config_of(cfg) -> "DirectAlignConfig | None":
    """`TrainConfig::pose_refinement`: None when `pose_refine_iterations` is 0."""
    if cfg.pose_refine_iterations <= 0:
        return None
    md = cfg.pose_refine_max_depth
    return DirectAlignConfig(levels=cfg.num_scales, iterations=cfg.pose_refine_iterations,
                             max_depth=md if md > 0.0 else float("inf"))


def bilinear_zeros(img: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The crate's sampling kernel (`tensor::kernels::sample::sample_forward`, zeros padding),
    in the image's dtype: img (N,C,H,W) at pixel positions x, y (N,H*W) -> (N,C,H*W)."""
    n, c, h, w = img.shape
    xc = x.clamp(-2.0, (w - 1) + 2.0)
    yc = y.clamp(-2.0, (h - 1) + 2.0)
    fx, fy = xc.floor(), yc.floor()
    lx, ly = xc - fx, yc - fy
    x0, y0 = fx.long(), fy.long()
    one = torch.ones((), dtype=img.dtype)
    wts = ((one - lx) * (one - ly), lx * (one - ly), (one - lx) * ly, lx * ly)
    flat = img.reshape(n, c, h * w)
    out = None
    for t, (dy, dx) in enumerate(((0, 0), (0, 1), (1, 0), (1, 1))):
        yy, xx = y0 + dy, x0 + dx
        inside = (yy >= 0) & (xx >= 0) & (yy < h) & (xx < w)
        idx = (yy.clamp(0, h - 1) * w + xx.clamp(0, w - 1)).unsqueeze(1).expand(n, c, -1)
        v = torch.gather(flat, 2, idx) * inside.unsqueeze(1).to(img.dtype)
        term = wts[t].unsqueeze(1) * v
        out = term if out is None else out + term
    nan = torch.isnan(x) | torch.isnan(y)
    if nan.any():
        out = out.masked_fill(nan.unsqueeze(1), float("nan"))
    return out


def warp_residual(tgt, src, depth, K, pose: torch.Tensor, border: float, max_depth: float):
    """`warp_residual`: the residual I_t - I_t+1(p + F_rig(p; D_t, xi)) (N,C,H*W) in the
    images' dtype and the mask (N,H*W) of the pixels that count (depth <= max_depth, the warp
    at least `border` pixels inside). `pose` (N,6) f64."""
    n, c, h, w = tgt.shape
    Kd = K.double()
    R = euler2mat(pose[:, 3:])
    rk = R @ torch.linalg.inv(Kd)
    yy, xx = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64),
                            indexing="ij")
    pix = torch.stack([xx.reshape(-1), yy.reshape(-1), torch.ones(h * w, dtype=torch.float64)], 0)  # (3,P)
    d = depth.double().reshape(n, 1, h * w)
    q = (rk @ pix) * d + pose[:, :3].unsqueeze(-1)
    zc = q[:, 2].clamp(min=Z_MIN)
    xn, yn = q[:, 0] / zc, q[:, 1] / zc
    k = lambda r, s: Kd[:, r, s].unsqueeze(-1)  # noqa: E731
    u = k(0, 0) * xn + k(0, 1) * yn + k(0, 2)
    v = k(1, 0) * xn + k(1, 1) * yn + k(1, 2)
    ok = (d[:, 0] <= max_depth) & (u >= border) & (v >= border) & (u <= (w - 1) - border) & (v <= (h - 1) - border)
    warped = bilinear_zeros(src, u.to(src.dtype), v.to(src.dtype))
    return tgt.reshape(n, c, h * w) - warped, ok


def _huber(r: torch.Tensor, d: float):
    a = r.abs()
    quad = a <= d
    pen = torch.where(quad, 0.5 * r * r, d * (a - 0.5 * d))
    wgt = torch.where(quad, torch.ones_like(r), d / a)
    return pen, wgt


def _cost(res: torch.Tensor, ok: torch.Tensor, huber: float) -> torch.Tensor:
    """Mean Huber penalty per used residual, per sample (inf where none is used), f64."""
    pen, _ = _huber(res.double(), huber)
    m = ok.unsqueeze(1).expand_as(pen)
    s = torch.stack([(pen[i] * m[i]).sum() for i in range(pen.shape[0])])
    cnt = m.sum((1, 2))
    return torch.where(cnt > 0, s / cnt.clamp(min=1), torch.full_like(s, float("inf")))


@dataclass
class DirectAlignment:
    pose: torch.Tensor          # (N,6) in the images' dtype
    cost_init: torch.Tensor     # (N,) f64, finest level, initial pose
    cost_final: torch.Tensor    # (N,) f64, finest level, returned pose


@torch.no_grad()
def direct_align(tgt: torch.Tensor, src: torch.Tensor, depth_t: torch.Tensor, K: torch.Tensor,
                 init: torch.Tensor, cfg: DirectAlignConfig) -> DirectAlignment:
    """`geometry::direct_align`: tgt = I_t, src = I_t+1 (N,C,H,W), depth_t (N,1,H,W) metres, K
    (N,3,3) at the input size, init (N,6). Returns the aligned poses, detached."""
    n, _, H, W = tgt.shape
    if tuple(init.shape) != (n, 6):
        raise ValueError(f"direct_align: init pose must be ({n},6), got {tuple(init.shape)}")
    if cfg.levels < 1:
        raise ValueError("direct_align: levels must be >= 1")
    f = 1 << (cfg.levels - 1)
    if H % f or W % f:
        raise ValueError(f"direct_align: {H}x{W} is not divisible by {f} ({cfg.levels} levels)")
    tgt, src, depth_t, K = tgt.detach(), src.detach(), depth_t.detach(), K.detach()
    dev = tgt.device
    tgt, src, depth_t, K, init = (x.cpu() for x in (tgt, src, depth_t, K, init.detach()))
    pyr = lambda x, s: x if s == 0 else F.avg_pool2d(x, 1 << s, 1 << s)  # noqa: E731
    pose = init.double().clone()
    init_pose = pose.clone()
    steps = torch.tensor([cfg.fd_step[0]] * 3 + [cfg.fd_step[1]] * 3, dtype=torch.float64)
    cost_init = torch.full((n,), float("nan"), dtype=torch.float64)
    cost_final = cost_init.clone()
    args = (cfg.border, cfg.max_depth)
    for level in range(cfg.levels - 1, -1, -1):
        t, s, d = pyr(tgt, level), pyr(src, level), pyr(depth_t, level)
        kk = K.clone()
        kk[:, :2, :] = kk[:, :2, :] / (2 ** level)
        lam = torch.full((n,), 1e-3, dtype=torch.float64)
        if level == 0:
            r0, ok0 = warp_residual(t, s, d, kk, init_pose, *args)
            cost_init = _cost(r0, ok0, cfg.huber)
        for _ in range(cfg.iterations):
            r, ok = warp_residual(t, s, d, kk, pose, *args)
            jac = []
            for j in range(6):
                p = pose.clone()
                p[:, j] += steps[j]
                rp, _ = warp_residual(t, s, d, kk, p, *args)
                inv = torch.ones((), dtype=rp.dtype) / torch.tensor(float(steps[j]), dtype=rp.dtype)
                jac.append((rp - r) * inv)
            J = torch.stack(jac, -1).double()                 # (N,C,P,6)
            rv = r.double()
            _, wgt = _huber(rv, cfg.huber)
            wm = wgt * ok.unsqueeze(1).double()               # (N,C,P)
            # each sample's normal equations on its own (the same sums whatever the batch)
            Hm = torch.stack([torch.einsum("cp,cpa,cpb->ab", wm[i], J[i], J[i]) for i in range(n)])
            g = torch.stack([torch.einsum("cp,cpa->a", wm[i] * rv[i], J[i]) for i in range(n)])
            diag = torch.diagonal(Hm, dim1=1, dim2=2)
            damped = Hm + torch.diag_embed(lam.unsqueeze(1) * diag.clamp(min=1e-12))
            L, info = torch.linalg.cholesky_ex(damped)
            solved = info == 0
            delta = torch.cholesky_solve(-g.unsqueeze(-1), torch.where(solved.view(n, 1, 1), L, torch.eye(6, dtype=L.dtype)))
            candidate = torch.where(solved.unsqueeze(1), pose + delta[..., 0], pose)
            rc, okc = warp_residual(t, s, d, kk, candidate, *args)
            before = _cost(r, ok, cfg.huber)
            after = _cost(rc, okc, cfg.huber)
            accept = solved & (after < before - MIN_GAIN)
            pose = torch.where(accept.unsqueeze(1), candidate, pose)
            lam = torch.where(accept, (lam / 3.0).clamp(min=1e-6), lam * 4.0)
        if level == 0:
            r1, ok1 = warp_residual(t, s, d, kk, pose, *args)
            cost_final = _cost(r1, ok1, cfg.huber)
    keep = ~(cost_final < cost_init - MIN_GAIN)
    pose = torch.where(keep.unsqueeze(1), init_pose, pose)
    cost_final = torch.where(keep, cost_init, cost_final)
    return DirectAlignment(pose.to(init.dtype).to(dev), cost_init, cost_final)


def reverse_motion(pose: torch.Tensor) -> torch.Tensor:
    """`pose_replay::reverse_motion`: the pose vectors (N,6) of the inverse rigid motions."""
    from .geometry import mat2pose_vec, pose_vec2mat34
    return mat2pose_vec(pose_vec2mat34(pose.double(), reverse=True)).to(pose.dtype)


__all__ = ["DirectAlignConfig", "DirectAlignment", "config_of", "direct_align", "warp_residual", "bilinear_zeros",
           "reverse_motion", "MIN_GAIN"]
