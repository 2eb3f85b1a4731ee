"""Photometric error, masked means and the depth-aware smoothness L_das as the crate's
`src/losses/` computes them at the paper's settings (SPEC sections 6-7): SSIM weight
alpha (the TOML's `alpha`, 0.7), second-order smoothness guided by D / mean(D)
(`smoothness_order = "second"`, `smoothness_guide = "depth-mean"`), and the multi-scale
objective of each phase (SPEC Eq. 8) with the TOML's masks (`phase2_mask`, `phase3_mask`),
lambdas, `num_scales`, `gamma1/2`, `mask_out_of_image`, `smoothness_scale_decay`, and the
residual priors `residual_sparsity` and `residual_unobserved_prior` / `_mask` — what the
crate's `losses::multi_scale_loss` computes. Not here: `photometric_pre_smooth` and the other
smoothness orders / guides (refused, not approximated), and the terms the crate's training
step adds outside that objective (`pose_distill`, `pose_supervision`, the pose replay).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from . import geometry as G
from .models import local_cost_volume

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


class BatchPool:
    """How the batch-pooled counts of a loss are summed when the batch is split over
    processes (`train.py` under DistributedDataParallel): `count(t)` returns the sum of the
    constant `t` over the ranks, `world` their number. A masked mean pooled over the whole
    batch, sum(M e) / max(sum(M), 1), is then computed on each rank as
    world * sum_local(M e) / max(sum_all(M), 1): the mean of the ranks' values is the loss of
    the whole batch, and DDP's gradient average is its gradient. The plain means of the
    objective (L_das, the residual priors) need nothing: the ranks hold equal shares."""

    def __init__(self, count, world: int):
        self.count, self.world = count, world


_POOL: "BatchPool | None" = None


class pooled_over:
    """`with pooled_over(pool):` the masked means of this module use `pool`."""

    def __init__(self, pool: "BatchPool | None"):
        self.pool = pool

    def __enter__(self):
        global _POOL
        self.prev, _POOL = _POOL, self.pool
        return self.pool

    def __exit__(self, *exc):
        global _POOL
        _POOL = self.prev
        return False


def masked_mean(err: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum(mask err) / max(sum(mask), 1), the mask a constant (pooled over the ranks inside
    `pooled_over`)."""
    if _POOL is not None:
        n = _POOL.count(mask.detach().sum())
        return (err * mask).sum() * _POOL.world / n.clamp(min=1.0)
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


def resflownet_input(tgt, src, depth_t, depth_s, pose, K, alpha=0.7, cost_volume=None, z_min=G.Z_MIN):
    """SPEC section 5 (`losses::resflownet_input`): rows [I_t, I_s, warp(I_s, F_rig), F_rig,
    E_rig] forward and the same backward (inverse pose, depth_s), stacked [fwd; bwd] on the
    batch axis, with the cost volume of the target against the warped source appended when the
    configuration has one. Returns (input (2B, C, H, W), dict of the rigid flows / errors)."""
    fr = G.rigid_flow(depth_t, pose, K, False, z_min)
    br = G.rigid_flow(depth_s, pose, K, True, z_min)
    fw, bw = G.flow_warp(src, fr), G.flow_warp(tgt, br)
    fe, be = photometric_map(tgt, fw, alpha), photometric_map(src, bw, alpha)
    xf = [tgt, src, fw, fr, fe]
    xb = [src, tgt, bw, br, be]
    if cost_volume is not None:
        xf.append(local_cost_volume(tgt, fw, cost_volume))
        xb.append(local_cost_volume(src, bw, cost_volume))
    x = torch.cat([torch.cat(xf, 1), torch.cat(xb, 1)], 0)
    return x, {"fr": fr, "br": br, "fe": fe, "be": be}


_UNSUPPORTED = {"photometric_pre_smooth": False, "smoothness_order": "second", "smoothness_guide": "depth-mean"}

SPARSITY_EPS = 0.01


def _magnitude(flow: torch.Tensor) -> torch.Tensor:
    """|R|_eps = sqrt(u^2 + v^2 + eps^2), (N,1,H,W)."""
    return (flow.square().sum(1, keepdim=True) + SPARSITY_EPS ** 2).sqrt()


def residual_sparsity(flow: torch.Tensor) -> torch.Tensor:
    """`losses::residual_sparsity`: mean 2 m sqrt(1 + |R|_eps / m), m = sg(mean |R|_eps) per image."""
    mag = _magnitude(flow)
    m = mag.detach().mean(dim=(1, 2, 3), keepdim=True)
    return ((mag / m + 1.0).sqrt() * m).mean() * 2.0


def unobserved_residual(flow: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """`losses::unobserved_residual`: mean (1 - M) |R|_eps, M a constant."""
    return (_magnitude(flow) * (1.0 - mask.detach())).mean()


def phase_objective(cfg, phase, tgt, src, depth_t, depth_s, pose, K, res_flows=None, rig0=None,
                    z_min=G.Z_MIN):
    """SPEC Eq. 8 for phase 1, 2 or 3 of `cfg` (a `TrainConfig`): per scale s of `num_scales`
    (images and depths 2^s-averaged, K / 2^s) the rigid flows both ways, L_rig masked by M_rig,
    and with residual flows (`res_flows[s]` (2B, 2, H_s, W_s) pixels, rows [fwd; bwd])
    L_tot masked by the phase's mask (`rigid` M_rig, `total` M_tot, `in-image`) and
    L_das / 2^s (if `smoothness_scale_decay`); loss = sum_s lambda . (L_rig, L_tot, L_das).
    Returns (loss, parts {rig<s>, tot<s>, das<s>, mask_* (s)})."""
    for k, ok in _UNSUPPORTED.items():
        if cfg[k] != ok:
            raise NotImplementedError(f"phase_objective: {k} = {cfg[k]!r} (only {ok!r} is implemented)")
    luo = cfg.unobserved_prior(phase) if phase in (2, 3) else 0.0
    uo_mask = cfg.unobserved_mask(phase) if phase in (2, 3) else None
    loc = cfg.occluded_prior(phase) if phase in (2, 3) else 0.0
    lam = cfg.phase(phase)["lambda"]
    mask_kind = {1: None, 2: cfg.phase2_mask, 3: cfg.phase3_mask}[phase]
    B = tgt.shape[0]
    n = cfg.num_scales
    tp, sp, dtp, dsp = (G.pyramid(x, n) for x in (tgt, src, depth_t, depth_s))
    fb = dict(gamma1=cfg.gamma1, gamma2=cfg.gamma2, out_of_image=cfg.mask_out_of_image)
    total = tgt.new_zeros(())
    parts = {}
    for s in range(n):
        if s == 0 and rig0 is not None:
            fr, br, fe, be = rig0["fr"], rig0["br"], rig0["fe"], rig0["be"]
        else:
            Ks = G.scale_intrinsics(K, s)
            fr = G.rigid_flow(dtp[s], pose, Ks, False, z_min)
            br = G.rigid_flow(dsp[s], pose, Ks, True, z_min)
            fe = photometric_map(tp[s], G.flow_warp(sp[s], fr), cfg.alpha)
            be = photometric_map(sp[s], G.flow_warp(tp[s], br), cfg.alpha)
        fbf, fbb = G.fb_mask(fr, br, **fb), G.fb_mask(br, fr, **fb)
        mrf, mrb = fbf[0], fbb[0]
        l_rig = 0.5 * (masked_mean(fe, mrf) + masked_mean(be, mrb))
        parts[f"rig{s}"], parts[f"mask_rig_fwd{s}"], parts[f"mask_rig_bwd{s}"] = l_rig, mrf, mrb
        total = total + lam["rig"] * l_rig
        if res_flows is None:
            continue
        rf_s, rb_s = res_flows[s][:B], res_flows[s][B:]
        if s == 0:
            full = (tp[0], sp[0], fr, br, fbf, fbb)
        if cfg.residual_loss_full_resolution and s > 0:
            # `residual_loss_full_resolution`: L_tot and the zero priors of scale s at full
            # resolution, with F_rig_0 + up(R_s) 2^s (bilinear, half-pixel centres) and scale
            # 0's masks; L_das and L_sp stay on R_s at its own scale
            ti, si, fr, br, fbf, fbb = full
            mrf, mrb = fbf[0], fbb[0]
            up = lambda x: F.interpolate(x, size=ti.shape[-2:], mode="bilinear", align_corners=False) * 2 ** s
            rf, rb = up(rf_s), up(rb_s)
        else:
            ti, si, rf, rb = tp[s], sp[s], rf_s, rb_s
        ff, bf = fr + rf, br + rb
        if mask_kind == "rigid":
            mf, mb = mrf, mrb
        elif mask_kind == "total":
            mf, mb = G.fb_mask(ff, bf, **fb)[0], G.fb_mask(bf, ff, **fb)[0]
        elif mask_kind == "in-image":
            mf, mb = G.fb_mask(ff, bf, **fb)[3], G.fb_mask(bf, ff, **fb)[3]
        else:
            raise ValueError(f"phase {phase}: unknown mask {mask_kind!r}")
        if luo != 0.0:
            if uo_mask == "loss":
                u = 0.5 * (unobserved_residual(rf, mf) + unobserved_residual(rb, mb))
            elif uo_mask == "out-of-view":
                u = 0.5 * (unobserved_residual(rf, fbf[3]) + unobserved_residual(rb, fbb[3]))
            else:
                raise ValueError(f"unknown residual_unobserved_mask {uo_mask!r}")
            parts[f"uo{s}"] = u
            total = total + luo * u
        if loc != 0.0:
            # `residual_occluded_prior`: the pixels inside the view (by the rigid flow) that the
            # mask of L_tot rejects; seen-or-out-of-view = clamp(M + 1 - inside, 0, 1)
            cf = (mf.detach() + 1.0 - fbf[3].detach()).clamp(0.0, 1.0)
            cb = (mb.detach() + 1.0 - fbb[3].detach()).clamp(0.0, 1.0)
            o = 0.5 * (unobserved_residual(rf, cf) + unobserved_residual(rb, cb))
            parts[f"occ{s}"] = o
            total = total + loc * o
        pf = photometric_map(ti, G.flow_warp(si, ff), cfg.alpha)
        pb = photometric_map(si, G.flow_warp(ti, bf), cfg.alpha)
        l_tot = 0.5 * (masked_mean(pf, mf) + masked_mean(pb, mb))
        l_das = 0.5 * (depth_aware_smoothness(rf_s, dtp[s]) + depth_aware_smoothness(rb_s, dsp[s]))
        if cfg.smoothness_scale_decay:
            l_das = l_das / (2 ** s)
        parts[f"tot{s}"], parts[f"das{s}"] = l_tot, l_das
        parts[f"mask_tot_fwd{s}"], parts[f"mask_tot_bwd{s}"] = mf, mb
        total = total + lam["tot"] * l_tot + lam["das"] * l_das
        if cfg.residual_sparsity != 0.0:
            p = 0.5 * (residual_sparsity(rf_s) + residual_sparsity(rb_s))
            parts[f"sp{s}"] = p
            total = total + cfg.residual_sparsity * p
    return total, parts
