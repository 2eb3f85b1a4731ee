"""Geometry as the crate's `src/geometry/` (SPEC sections 4-5), from the project's PyTorch
reference: pose vector <-> matrix, back-projection, projection, rigid flow, warping, the
forward-backward validity mask, pyramids.

Conventions (tests/fixtures/torch/README of the vectors): pose = [tx, ty, tz, rx, ry, rz]
target -> source, R = Rx Ry Rz, X_src = R X_tgt + t; pixel centres at integer (u, v); flow
channel 0 = dx, 1 = dy in pixels; warping = grid_sample(bilinear, align_corners=True),
zeros padding in training.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

# the crate's DEFAULT z_min of the rigid flow (LossConfig::z_min)
Z_MIN = 1e-3


def euler2mat(angles: torch.Tensor) -> torch.Tensor:
    """(N,3) = [rx, ry, rz] radians -> R = Rx @ Ry @ Rz, (N,3,3)."""
    rx, ry, rz = angles[:, 0], angles[:, 1], angles[:, 2]
    o, z = torch.ones_like(rx), torch.zeros_like(rx)
    cx, sx, cy, sy, cz, sz = rx.cos(), rx.sin(), ry.cos(), ry.sin(), rz.cos(), rz.sin()
    Rx = torch.stack([o, z, z, z, cx, -sx, z, sx, cx], 1).view(-1, 3, 3)
    Ry = torch.stack([cy, z, sy, z, o, z, -sy, z, cy], 1).view(-1, 3, 3)
    Rz = torch.stack([cz, -sz, z, sz, cz, z, z, z, o], 1).view(-1, 3, 3)
    return Rx @ Ry @ Rz


def pose_vec2mat(vec: torch.Tensor, reverse: bool = False):
    """(N,6) -> (R (N,3,3), t (N,3)); `reverse` gives the inverse [R^T | -R^T t]."""
    R = euler2mat(vec[:, 3:])
    t = vec[:, :3]
    if reverse:
        Rt = R.transpose(1, 2)
        return Rt, -(Rt @ t.unsqueeze(-1)).squeeze(-1)
    return R, t


def pose_vec2mat34(vec: torch.Tensor, reverse: bool = False) -> torch.Tensor:
    """(N,6) -> P = [R | t] (N,3,4)."""
    R, t = pose_vec2mat(vec, reverse)
    return torch.cat([R, t.unsqueeze(-1)], dim=2)


def mat2pose_vec(P: torch.Tensor) -> torch.Tensor:
    """[R | t] (N,3,4) -> [tx, ty, tz, rx, ry, rz] with R = Rx Ry Rz (ry in [-pi/2, pi/2])."""
    R, t = P[:, :, :3], P[:, :, 3]
    ry = torch.asin(R[:, 0, 2].clamp(-1.0, 1.0))
    rx = torch.atan2(-R[:, 1, 2], R[:, 2, 2])
    rz = torch.atan2(-R[:, 0, 1], R[:, 0, 0])
    return torch.cat([t, torch.stack([rx, ry, rz], 1)], 1)


def pixel_grid(H: int, W: int, dtype, device=None):
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype, device=device),
                          torch.arange(W, dtype=dtype, device=device), indexing="ij")
    return u, v


def intrinsics(K: torch.Tensor):
    B = K.shape[0]
    return (K[:, 0, 0].view(B, 1, 1), K[:, 1, 1].view(B, 1, 1), K[:, 0, 2].view(B, 1, 1), K[:, 1, 2].view(B, 1, 1))


def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """depth (B,1,H,W) -> camera points X = D [(u-cx)/fx, (v-cy)/fy, 1], (B,3,H,W)."""
    B, _, H, W = depth.shape
    fx, fy, cx, cy = intrinsics(K)
    u, v = pixel_grid(H, W, depth.dtype, depth.device)
    d = depth[:, 0]
    return torch.stack([d * (u - cx) / fx, d * (v - cy) / fy, d], 1)


def project(X: torch.Tensor, K: torch.Tensor, zmin: float = Z_MIN) -> torch.Tensor:
    """camera points (B,3,H,W) -> pixel positions (B,2,H,W), depth clamped at `zmin`."""
    fx, fy, cx, cy = intrinsics(K)
    z = X[:, 2].clamp(min=zmin)
    return torch.stack([fx * X[:, 0] / z + cx, fy * X[:, 1] / z + cy], 1)


def transform(X: torch.Tensor, pose: torch.Tensor, reverse: bool = False) -> torch.Tensor:
    B, _, H, W = X.shape
    R, t = pose_vec2mat(pose, reverse)
    return (R @ X.reshape(B, 3, -1) + t.unsqueeze(-1)).view(B, 3, H, W)


def rigid_flow(depth: torch.Tensor, pose: torch.Tensor, K: torch.Tensor, reverse: bool = False,
               zmin: float = Z_MIN) -> torch.Tensor:
    """SPEC Eq. 2: the flow the camera motion induces, (B,2,H,W) pixels, from the depth of the
    frame it starts at; `reverse` uses the inverse pose (the backward flow)."""
    B, _, H, W = depth.shape
    p = project(transform(backproject(depth, K), pose, reverse), K, zmin)
    u, v = pixel_grid(H, W, depth.dtype, depth.device)
    return torch.stack([p[:, 0] - u, p[:, 1] - v], 1)


def scale_intrinsics(K: torch.Tensor, s: int) -> torch.Tensor:
    """GeoNet pyramid intrinsics: fx, fy, cx, cy divided by 2^s."""
    Ks = K.clone()
    Ks[:, :2, :] = Ks[:, :2, :] / (2 ** s)
    return Ks


def flow_warp(img: torch.Tensor, flow: torch.Tensor, padding_mode: str = "zeros") -> torch.Tensor:
    """Backward warp out(p) = img(p + flow(p)), bilinear, align_corners=True."""
    B, C, H, W = img.shape
    u, v = pixel_grid(H, W, img.dtype, img.device)
    gx = 2.0 * (u + flow[:, 0]) / (W - 1) - 1.0
    gy = 2.0 * (v + flow[:, 1]) / (H - 1) - 1.0
    return F.grid_sample(img, torch.stack([gx, gy], -1), mode="bilinear", padding_mode=padding_mode,
                         align_corners=True)


@torch.no_grad()
def fb_mask(fwd: torch.Tensor, bwd: torch.Tensor, gamma1: float = 0.01, gamma2: float = 0.5,
            out_of_image: bool = True, padding_mode: str = "zeros"):
    """SPEC Eq. 4 (UnFlow): valid where |f + b^|^2 <= g1 (|f|^2 + |b^|^2) + g2 with
    b^ = warp(bwd, fwd), and (if `out_of_image`) p + f(p) inside [0, W-1] x [0, H-1].
    Returns (mask (B,1,H,W) 0/1, lhs, rhs, inside)."""
    B, _, H, W = fwd.shape
    bw = flow_warp(bwd, fwd, padding_mode)
    lhs = ((fwd + bw) ** 2).sum(1, keepdim=True)
    rhs = gamma1 * ((fwd ** 2).sum(1, keepdim=True) + (bw ** 2).sum(1, keepdim=True)) + gamma2
    u, v = pixel_grid(H, W, fwd.dtype, fwd.device)
    x, y = u + fwd[:, 0], v + fwd[:, 1]
    inside = ((x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1)).unsqueeze(1)
    ok = (lhs <= rhs) & inside if out_of_image else (lhs <= rhs)
    return ok.to(fwd.dtype), lhs, rhs, inside.to(fwd.dtype)


def pyramid(x: torch.Tensor, num_scales: int):
    """Level s = 2^s x 2^s average of level 0 (`geometry::pyramid`)."""
    return [x] + [F.avg_pool2d(x, 2 ** s, 2 ** s) for s in range(1, num_scales)]
