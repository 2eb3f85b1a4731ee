"""PoseNet, ResFlowNet and StereoNet (PSMNet) as the resflow crate builds them.

Every module mirrors `src/models/{posenet,resflownet,stereo}.rs` line for line, including
the configuration switches the crate's presets turn on (`cpu-small`: PoseNet group norm and
input cost volume, output scale 1; ResFlowNet zero-initialised coarse-to-fine heads and
cost-volume input channels; ...), so a `state_dict()` has exactly the crate's safetensors
names (`encoder.0.weight`, `layer1.0.proj.1.running_mean`, `up6.conv.0.weight`,
`pred1.bias`, `feature_extraction.firstconv.0.0.weight`, ...).

The networks are built from config dataclasses (`PoseNetConfig`, `ResFlowNetConfig`,
`psmnet.PSMNetConfig`) with the crate's `full` / `small` / `tiny` presets;
`resflow_torch.config.TrainConfig.system_config()` applies a run's TOML keys to them the way
`train::runner::build_system` does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import List, Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from . import psmnet
from .psmnet import DisparityRefinement, PSMNet, PSMNetConfig, RefinementConfig

StereoNet = PSMNet


# --------------------------------------------------------------------------
# the local matching-cost volume (src/geometry/cost_volume.rs)
# --------------------------------------------------------------------------
@dataclass(frozen=True)
class CostVolumeConfig:
    """`geometry::CostVolumeConfig`: window radius r, matching level l, softmin temperature."""

    radius: int
    level: int
    temperature: float = 0.02

    @property
    def channels(self) -> int:
        return (2 * self.radius + 1) ** 2


def input_cost_volume(radius: int, level: int) -> Optional[CostVolumeConfig]:
    """A network's input cost volume (`train::config::input_cost_volume`): none for radius 0."""
    return CostVolumeConfig(radius, level, 0.02) if radius > 0 else None


@torch.no_grad()
def local_cost_volume(a: torch.Tensor, b: torch.Tensor, cfg: CostVolumeConfig) -> torch.Tensor:
    """`geometry::local_cost_volume`: for a, b (N,C,H,W) with H, W divisible by 2^level,
    area-downsample both by 2^level, c_d(p) = box3(mean_c |a(p) - b(p+d)|) (zeros outside b,
    3x3 box mean with reflection at the border) for d = (dy, dx) in [-r, r]^2 row-major,
    softmax(-c/tau) over d, nearest-upsampled to H x W. (N, (2r+1)^2, H, W), no gradient."""
    h, w = a.shape[-2:]
    p = local_cost_volume_coarse(a, b, cfg)
    return p if cfg.level == 0 else F.interpolate(p, size=(h, w), mode="nearest")


@torch.no_grad()
def local_cost_volume_coarse(a: torch.Tensor, b: torch.Tensor, cfg: CostVolumeConfig) -> torch.Tensor:
    """`geometry::local_cost_volume_coarse`: `local_cost_volume` at its matching level, before
    the upsampling: (N, (2r+1)^2, H/2^level, W/2^level), no gradient."""
    if a.shape != b.shape:
        raise ValueError(f"local_cost_volume: images {tuple(a.shape)} and {tuple(b.shape)} differ in shape")
    a, b = a.detach(), b.detach()
    if cfg.level > 0:
        f = 1 << cfg.level
        a, b = F.avg_pool2d(a, f, f), F.avg_pool2d(b, f, f)
    hl, wl = a.shape[-2:]
    r = cfg.radius
    bp = F.pad(b, (r, r, r, r))
    costs = []
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            e = (a - bp[:, :, dy:dy + hl, dx:dx + wl]).abs().mean(dim=1, keepdim=True)
            if hl > 1 and wl > 1:
                e = F.avg_pool2d(F.pad(e, (1, 1, 1, 1), mode="reflect"), 3, 1)
            costs.append(e)
    return torch.softmax(torch.cat(costs, dim=1) * (-1.0 / cfg.temperature), dim=1)


# --------------------------------------------------------------------------
# PoseNet (src/models/posenet.rs)
# --------------------------------------------------------------------------
@dataclass
class PoseNetConfig:
    """`models::PoseNetConfig`. `init` is `xavier` or `kaiming` (the crate's `posenet_init`)."""

    in_channels: int = 6
    channels: Tuple[int, ...] = (16, 32, 64, 128, 256, 256, 256)
    kernels: Tuple[int, ...] = (7, 5, 3, 3, 3, 3, 3)
    num_source: int = 1
    output_scale: float = 0.01
    input_centering: bool = False
    antisymmetric: bool = False
    coord_channels: bool = False
    init: str = "xavier"
    leaky_slope: float = 0.0
    group_norm: int = 0
    cost_volume: Optional[CostVolumeConfig] = None
    # join the volume to the features of the first `level` convolutions (`cost_volume_at_level`)
    cost_volume_at_level: bool = False

    def cost_volume_join(self) -> int:
        """`PoseNetConfig::cost_volume_join`: the convolution whose input the volume joins."""
        return self.cost_volume.level if self.cost_volume is not None and self.cost_volume_at_level else 0

    @staticmethod
    def full() -> "PoseNetConfig":
        return PoseNetConfig()

    @staticmethod
    def small() -> "PoseNetConfig":
        return PoseNetConfig(channels=(4, 8, 16, 32, 64, 64, 64))

    @staticmethod
    def tiny() -> "PoseNetConfig":
        return PoseNetConfig(channels=(4, 4, 8, 8, 8, 8, 8))

    @staticmethod
    def preset(name: str) -> "PoseNetConfig":
        try:
            return {"full": PoseNetConfig.full, "small": PoseNetConfig.small, "tiny": PoseNetConfig.tiny}[name]()
        except KeyError:
            raise ValueError(f"unknown PoseNet preset {name!r} (expected full, small or tiny)") from None


def coordinate_planes(n: int, h: int, w: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """(n, 2, h, w): x and y of every pixel centre normalised to [-1, 1] (0 for a length of 1)."""
    def norm(length):
        if length > 1:
            return torch.arange(length, dtype=torch.float64, device=device) * (2.0 / (length - 1)) - 1.0
        return torch.zeros(length, dtype=torch.float64, device=device)
    xs = norm(w).to(dtype).view(1, 1, 1, w).expand(n, 1, h, w)
    ys = norm(h).to(dtype).view(1, 1, h, 1).expand(n, 1, h, w)
    return torch.cat([xs, ys], dim=1)


class PoseNet(nn.Module):
    """(N, 6, H, W) = cat(I_t, I_{t+1}) in [0, 1] -> (N, 6 num_source) = [tx, ty, tz, rx, ry, rz]."""

    def __init__(self, cfg: PoseNetConfig = PoseNetConfig()):
        super().__init__()
        if len(cfg.channels) != len(cfg.kernels):
            raise ValueError("PoseNetConfig: one kernel size per conv")
        if cfg.antisymmetric and (cfg.num_source != 1 or cfg.in_channels != 6):
            raise ValueError("PoseNetConfig: antisymmetric needs one source frame (6 input channels)")
        if not 0.0 <= cfg.leaky_slope < 1.0:
            raise ValueError("PoseNetConfig: leaky_slope must be in [0, 1)")
        if cfg.cost_volume is not None and cfg.cost_volume_at_level and cfg.cost_volume.level >= len(cfg.channels):
            raise ValueError(f"PoseNetConfig: a cost volume at level {cfg.cost_volume.level} joins the features of "
                             f"convolution {cfg.cost_volume.level}, but there are {len(cfg.channels)} convolutions")
        self.cfg = cfg
        layers: List[nn.Module] = []
        c = cfg.in_channels + (2 if cfg.coord_channels else 0)
        for i, (co, k) in enumerate(zip(cfg.channels, cfg.kernels)):
            if i == cfg.cost_volume_join():
                c += cfg.cost_volume.channels if cfg.cost_volume else 0
            if cfg.group_norm > 0:
                layers += [nn.Conv2d(c, co, k, stride=2, padding=(k - 1) // 2, bias=False),
                           nn.GroupNorm(cfg.group_norm, co, eps=1e-5)]
            else:
                layers.append(nn.Conv2d(c, co, k, stride=2, padding=(k - 1) // 2))
            layers.append(nn.LeakyReLU(cfg.leaky_slope) if cfg.leaky_slope > 0 else nn.ReLU())
            c = co
        self.encoder = nn.Sequential(*layers)
        self.pred = nn.Conv2d(c, 6 * cfg.num_source, 1)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """SPEC section 3: Xavier-uniform (or He-uniform for `kaiming`), zero bias; the
        prediction layer starts at zero with group norm (unit-scale features)."""
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                if self.cfg.init == "kaiming":
                    nn.init.kaiming_uniform_(m.weight, nonlinearity="relu")
                else:
                    nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        if self.cfg.group_norm > 0:
            nn.init.zeros_(self.pred.weight)
            nn.init.zeros_(self.pred.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, c = x.shape[:2]
        if c != self.cfg.in_channels:
            raise ValueError(f"PoseNet.forward: expected {self.cfg.in_channels} input channels, got {c}")
        if not self.cfg.antisymmetric:
            return self.network(x)
        swapped = torch.cat([x[:, c - 3:], x[:, :c - 3]], dim=1)
        both = self.network(torch.cat([x, swapped], dim=0))
        return (both[:n] - both[n:]) * 0.5

    def network(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        tgt, src = x[:, :3], x[:, c - 3:]
        join = self.cfg.cost_volume_join()
        parts = [x * 2.0 - 1.0 if self.cfg.input_centering else x]
        if self.cfg.cost_volume is not None and join == 0:
            parts.append(local_cost_volume(tgt, src, self.cfg.cost_volume))
        if self.cfg.coord_channels:
            parts.append(coordinate_planes(n, h, w, x.dtype, x.device))
        y = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
        if join > 0:
            # the first `join` blocks, then the volume at their resolution
            per_block = 3 if self.cfg.group_norm > 0 else 2
            early = self.encoder[:join * per_block](y)
            y = torch.cat([early, local_cost_volume_coarse(tgt, src, self.cfg.cost_volume)], dim=1)
            y = self.encoder[join * per_block:](y)
        else:
            y = self.encoder(y)
        p = self.pred(y)
        return (p.mean(dim=(2, 3)) * self.cfg.output_scale).reshape(n, 6 * self.cfg.num_source)


# --------------------------------------------------------------------------
# ResFlowNet (src/models/resflownet.rs)
# --------------------------------------------------------------------------
@dataclass
class ResFlowNetConfig:
    """`models::ResFlowNetConfig`."""

    in_channels: int = 12
    stem_channels: int = 64
    stage_widths: Tuple[int, int, int, int] = (64, 128, 256, 512)
    stage_blocks: Tuple[int, int, int, int] = (3, 4, 6, 3)
    expansion: int = 4
    decoder_channels: Tuple[int, ...] = (512, 256, 128, 64, 32, 16)
    always_project: bool = True
    flow_scaling: float = 0.1
    bn_eps: float = 1e-5
    bn_momentum: float = 0.1
    zero_init_heads: bool = False
    input_norm: bool = False
    coarse_to_fine: bool = False

    @staticmethod
    def full() -> "ResFlowNetConfig":
        return ResFlowNetConfig()

    @staticmethod
    def small() -> "ResFlowNetConfig":
        return ResFlowNetConfig(stem_channels=16, stage_widths=(16, 32, 64, 128),
                                decoder_channels=(128, 64, 32, 16, 8, 4))

    @staticmethod
    def tiny() -> "ResFlowNetConfig":
        return ResFlowNetConfig(stem_channels=8, stage_widths=(4, 8, 8, 16), stage_blocks=(2, 1, 2, 1),
                                decoder_channels=(16, 16, 8, 8, 8, 4))

    @staticmethod
    def preset(name: str) -> "ResFlowNetConfig":
        try:
            return {"full": ResFlowNetConfig.full, "small": ResFlowNetConfig.small,
                    "tiny": ResFlowNetConfig.tiny}[name]()
        except KeyError:
            raise ValueError(f"unknown ResFlowNet preset {name!r} (expected full, small or tiny)") from None


def conv_bn(cfg: ResFlowNetConfig, cin: int, cout: int, k: int, stride: int, relu: bool) -> nn.Sequential:
    """conv(k, stride, padding (k-1)/2, no bias) + BN [+ ReLU]: names `0.weight`, `1.*`."""
    mods: List[nn.Module] = [nn.Conv2d(cin, cout, k, stride=stride, padding=(k - 1) // 2, bias=False),
                             nn.BatchNorm2d(cout, eps=cfg.bn_eps, momentum=cfg.bn_momentum)]
    if relu:
        mods.append(nn.ReLU())
    return nn.Sequential(*mods)


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride) -> 1x1 (x expansion), each conv + BN, plus a projection shortcut."""

    def __init__(self, cfg: ResFlowNetConfig, cin: int, width: int, stride: int):
        super().__init__()
        cout = cfg.expansion * width
        self.c1 = conv_bn(cfg, cin, width, 1, 1, True)
        self.c2 = conv_bn(cfg, width, width, 3, stride, True)
        self.c3 = conv_bn(cfg, width, cout, 1, 1, False)
        need = cin != cout or stride != 1 or cfg.always_project
        self.proj = conv_bn(cfg, cin, cout, 1, stride, False) if need else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        sc = self.proj(x) if self.proj is not None else x
        return F.relu(self.c3(self.c2(self.c1(x))) + sc)


def resize_nearest_to(x: torch.Tensor, size) -> torch.Tensor:
    """Nearest resize (src = floor(dst in / out)) to `size`, skipped when it already matches."""
    size = tuple(size)
    return x if tuple(x.shape[-2:]) == size else F.interpolate(x, size=size, mode="nearest")


class UpConv(nn.Module):
    def __init__(self, cfg: ResFlowNetConfig, cin: int, cout: int):
        super().__init__()
        self.conv = conv_bn(cfg, cin, cout, 3, 1, True)

    def forward(self, x: torch.Tensor, size) -> torch.Tensor:
        return self.conv(resize_nearest_to(x, size))


class ResFlowNet(nn.Module):
    """(N, in_channels, H, W) -> four residual flows in pixels, [scale 1, 1/2, 1/4, 1/8]."""

    def __init__(self, cfg: ResFlowNetConfig = ResFlowNetConfig()):
        super().__init__()
        self.cfg = cfg
        self.conv1 = conv_bn(cfg, cfg.in_channels, cfg.stem_channels, 7, 2, True)
        self.pool1 = nn.MaxPool2d(3, stride=2, padding=1)
        c = cfg.stem_channels
        for s in range(4):
            blocks = []
            n = cfg.stage_blocks[s]
            for i in range(n):
                blocks.append(Bottleneck(cfg, c, cfg.stage_widths[s], 2 if i == n - 1 else 1))
                c = cfg.expansion * cfg.stage_widths[s]
            self.add_module(f"layer{s + 1}", nn.Sequential(*blocks))
        e, w, d, stem = cfg.expansion, cfg.stage_widths, cfg.decoder_channels, cfg.stem_channels
        up_in = [e * w[3], d[0], d[1], d[2], d[3], d[4]]
        skip = [e * w[2], e * w[1], e * w[0], stem + 2, stem + 2, 2]
        for k in range(6):
            self.add_module(f"up{6 - k}", UpConv(cfg, up_in[k], d[k]))
            self.add_module(f"i{6 - k}", conv_bn(cfg, d[k] + skip[k], d[k], 3, 1, True))
        for j, ci in enumerate([d[2], d[3], d[4], d[5]]):
            head = nn.Conv2d(ci, 2, 3, padding=1)
            if cfg.zero_init_heads:
                nn.init.zeros_(head.weight)
                nn.init.zeros_(head.bias)
            self.add_module(f"pred{4 - j}", head)

    def forward(self, x: torch.Tensor) -> List[torch.Tensor]:
        _, c, h, w = x.shape
        if c != self.cfg.in_channels:
            raise ValueError(f"ResFlowNet.forward: expected {self.cfg.in_channels} input channels, got {c}")
        if self.cfg.input_norm and c == 12:
            f = torch.ones(12, dtype=x.dtype, device=x.device)
            f[9], f[10], f[11] = 1.0 / (0.1 * w), 1.0 / (0.1 * h), 10.0
            x = x * f.view(1, 12, 1, 1)
        s1 = self.conv1(x)
        s2 = self.pool1(s1)
        s3 = self.layer1(s2)
        s4 = self.layer2(s3)
        s5 = self.layer3(s4)
        e = self.layer4(s5)
        k = self.cfg.flow_scaling
        hw = lambda t: t.shape[-2:]  # noqa: E731

        def refine(p, coarse):
            if self.cfg.coarse_to_fine:
                return p + F.interpolate(coarse, size=tuple(hw(p)), mode="bilinear", align_corners=False)
            return p

        i6 = self.i6(torch.cat([self.up6(e, hw(s5)), s5], 1))
        i5 = self.i5(torch.cat([self.up5(i6, hw(s4)), s4], 1))
        i4 = self.i4(torch.cat([self.up4(i5, hw(s3)), s3], 1))
        p4 = self.pred4(i4) * k
        i3 = self.i3(torch.cat([self.up3(i4, hw(s2)), s2, resize_nearest_to(p4, hw(s2))], 1))
        p3 = refine(self.pred3(i3) * k, p4)
        i2 = self.i2(torch.cat([self.up2(i3, hw(s1)), s1, resize_nearest_to(p3, hw(s1))], 1))
        p2 = refine(self.pred2(i2) * k, p3)
        i1 = self.i1(torch.cat([self.up1(i2, (h, w)), resize_nearest_to(p2, (h, w))], 1))
        p1 = refine(self.pred1(i1) * k, p2)
        out = []
        for p in (p1, p2, p3, p4):
            hs, ws = p.shape[-2:]
            out.append(p * torch.tensor([ws, hs], dtype=p.dtype, device=p.device).view(1, 2, 1, 1))
        return out


# --------------------------------------------------------------------------
# the three together (src/models/system.rs): names `stereo.`, `posenet.`, `resflownet.`
# --------------------------------------------------------------------------
@dataclass
class SystemConfig:
    posenet: PoseNetConfig = field(default_factory=PoseNetConfig.full)
    resflownet: ResFlowNetConfig = field(default_factory=ResFlowNetConfig.full)
    stereo: PSMNetConfig = field(default_factory=PSMNetConfig.full)

    @staticmethod
    def from_presets(posenet: str, resflownet: str, stereo: str) -> "SystemConfig":
        stereo_cfg = {"full": psmnet.full, "small": psmnet.small, "tiny": psmnet.tiny}
        if stereo not in stereo_cfg:
            raise ValueError(f"unknown stereo preset {stereo!r} (expected full, small or tiny)")
        return SystemConfig(PoseNetConfig.preset(posenet), ResFlowNetConfig.preset(resflownet), stereo_cfg[stereo]())


class ResidualFlowSystem(nn.Module):
    """StereoNet + PoseNet + ResFlowNet; `state_dict()` keys are a whole-system checkpoint's."""

    def __init__(self, cfg: SystemConfig):
        super().__init__()
        self.cfg = cfg
        self.stereo = PSMNet(cfg.stereo)
        self.posenet = PoseNet(cfg.posenet)
        self.resflownet = ResFlowNet(cfg.resflownet)


def stereo_config_with_maxdisp(cfg: PSMNetConfig, maxdisp: int) -> PSMNetConfig:
    return replace(cfg, maxdisp=maxdisp)


def param_count(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


__all__ = [
    "CostVolumeConfig", "input_cost_volume", "local_cost_volume", "local_cost_volume_coarse", "coordinate_planes",
    "PoseNetConfig", "PoseNet", "ResFlowNetConfig", "ResFlowNet", "Bottleneck", "UpConv",
    "PSMNetConfig", "PSMNet", "StereoNet", "RefinementConfig", "DisparityRefinement", "SystemConfig", "ResidualFlowSystem", "param_count",
]
