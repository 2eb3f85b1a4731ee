"""The outputs both sides of a parity check record (`tests/all/torch_handoff.rs`), and the
crate's relative error."""
import torch



def rel(a: torch.Tensor, b: torch.Tensor, floor: float = 1e-12) -> float:
    """max |a - b| / max(max |b|, floor), the crate's `models_common::max_rel_diff`."""
    assert tuple(a.shape) == tuple(b.shape), (tuple(a.shape), tuple(b.shape))
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).abs().max() / max(float(b.abs().max()), floor))


@torch.no_grad()
def outputs(sys, io, stereo: bool):
    """The same outputs as the Rust `torch_handoff::outputs`, in the same order of passes:
    eval pose / flows / disparity, training-mode disparities and flows (batch statistics),
    then the BatchNorm running statistics after them."""
    out = {}
    sys.eval()
    out["eval.pose"] = sys.posenet(io["input.posenet"])
    for s, f in enumerate(sys.resflownet(io["input.resflownet"])):
        out[f"eval.flow{s}"] = f
    if stereo:
        left, right = io["input.left"], io["input.right"]
        out["eval.disp"] = sys.stereo(left, right)
        sys.stereo.train()
        for k, d in enumerate(sys.stereo(left, right)):
            out[f"train.disp{k}"] = d
    sys.resflownet.train()
    for s, f in enumerate(sys.resflownet(io["input.resflownet"])):
        out[f"train.flow{s}"] = f
    nets = [("resflownet", sys.resflownet)] + ([("stereo", sys.stereo)] if stereo else [])
    for prefix, net in nets:
        for name, b in net.named_buffers():
            if not name.endswith("num_batches_tracked"):
                out[f"after.{prefix}.{name}"] = b.clone()
    return out

