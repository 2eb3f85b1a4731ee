"""The outputs both sides of a parity check record (`tests/all/torch_handoff.rs`), and the
crate's relative error."""
import torch
import torch.nn.functional as F

from .models import local_cost_volume



def rel(a: torch.Tensor, b: torch.Tensor, floor: float = 1e-12) -> float:
    """max |a - b| / max(max |b|, floor), the crate's `models_common::max_rel_diff`."""
    assert tuple(a.shape) == tuple(b.shape), (tuple(a.shape), tuple(b.shape))
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).abs().max() / max(float(b.abs().max()), floor))


def resflownet_input(io, cost_volume=None) -> torch.Tensor:
    """`input.resflownet_lowres` (N, 12, h, w) nearest-upsampled x4, then (if the
    configuration has one) the cost volume of I_t (channels 0-2) against the rigidly warped
    source (6-8) appended, as the crate's `losses::resflownet_input`."""
    low = io["input.resflownet_lowres"]
    h, w = low.shape[-2:]
    x = F.interpolate(low, size=(4 * h, 4 * w), mode="nearest")
    if cost_volume is None:
        return x
    return torch.cat([x, local_cost_volume(x[:, 0:3], x[:, 6:9], cost_volume)], dim=1)


@torch.no_grad()
def outputs(sys, io, stereo: bool, cost_volume=None):
    """The same outputs as the Rust `torch_handoff::outputs`, in the same order of passes:
    eval pose / flows / disparity, training-mode disparities and flows (batch statistics;
    ResFlowNet on [x, 1 - x]),
    then the BatchNorm running statistics after them."""
    out = {}
    xr = resflownet_input(io, cost_volume)
    sys.eval()
    out["eval.pose"] = sys.posenet(io["input.posenet"])
    for s, f in enumerate(sys.resflownet(xr)):
        out[f"eval.flow{s}"] = f
    if stereo:
        left, right = io["input.left"], io["input.right"]
        out["eval.disp"] = sys.stereo(left, right)
        sys.stereo.train()
        for k, d in enumerate(sys.stereo(left, right)):
            out[f"train.disp{k}"] = d
    # batch 4, [x, 1 - x]: with batch 2 the 1x1 deepest maps give BatchNorm two values per
    # channel, and f32 rounding alone moves the flows by 4e-4 (f32 vs f64)
    sys.resflownet.train()
    for s, f in enumerate(sys.resflownet(torch.cat([xr, 1.0 - xr], dim=0))):
        out[f"train.flow{s}"] = f
    nets = [("resflownet", sys.resflownet)] + ([("stereo", sys.stereo)] if stereo else [])
    for prefix, net in nets:
        for name, b in net.named_buffers():
            if not name.endswith("num_batches_tracked"):
                out[f"after.{prefix}.{name}"] = b.clone()
    return out

