"""Rust -> PyTorch: checkpoints the crate wrote (`cargo test --test all
torch_handoff::export_for_pytorch -- --ignored`, into $RESFLOW_TORCH_EXPORT or
<repo>/target/torch_parity) load into this package's networks, built from the file's own
`config` metadata, and give the crate's outputs within 1e-4 relative. Skipped where the
files are missing."""
import os

import pytest
import torch

from resflow_torch import TrainConfig, load_checkpoint, load_system, model_state

from common import outputs, read_io, rel
from conftest import REPO

TOL = 1e-4
EXPORT = os.environ.get("RESFLOW_TORCH_EXPORT", os.path.join(REPO, "target", "torch_parity"))
CASES = ["cpu_small_tiny", "switches_tiny", "refine_tiny", "cost_at_level_tiny"]


def files(case):
    ckpt = os.path.join(EXPORT, f"{case}.safetensors")
    io = os.path.join(EXPORT, f"{case}_io.safetensors")
    if not (os.path.exists(ckpt) and os.path.exists(io)):
        pytest.skip(f"no crate export in {EXPORT} (run: cargo test --test all "
                    f"torch_handoff::export_for_pytorch -- --ignored)")
    return ckpt, io


@pytest.mark.parametrize("case", CASES)
def test_names_shapes_and_metadata(case):
    ckpt, _ = files(case)
    state, meta = load_checkpoint(ckpt)
    assert meta["case"] == case
    cfg = TrainConfig.from_toml(meta["config"], ckpt)
    sys, _ = load_system(ckpt)  # strict: every name of the file is a module name and back
    ours = sys.state_dict()
    assert set(ours) == set(state)
    for k, v in state.items():
        assert tuple(v.shape) == tuple(ours[k].shape), k
        if k.endswith("num_batches_tracked"):
            assert v.dtype == torch.int64 and v.dim() == 0
        else:
            assert v.dtype == torch.float32
    # the BatchNorm statistics are the calibrated ones, not the initial 0 / 1
    rm = state["resflownet.conv1.1.running_mean"]
    assert float(rm.abs().max()) > 0
    assert int(state["resflownet.conv1.1.num_batches_tracked"]) == 2
    assert cfg.resflownet_preset == "tiny" and cfg.posenet_preset == "tiny"
    refined = cfg.stereo_refinement == "edge"
    assert (case == "refine_tiny") == refined
    ref = [k for k in state if k.startswith("stereo.refinement.")]
    assert bool(ref) == refined
    if refined:  # the crate's names: conv0, six dilated blocks, a biased head (perturbed, so not zero)
        for k in ("stereo.refinement.conv0.0.weight", "stereo.refinement.blocks.5.conv2.1.running_var",
                  "stereo.refinement.head.weight", "stereo.refinement.head.bias"):
            assert k in state, k
        assert float(state["stereo.refinement.head.weight"].abs().max()) > 0
        assert int(state["stereo.refinement.conv0.1.num_batches_tracked"]) == 2


@pytest.mark.parametrize("case", CASES)
def test_outputs_match_the_crate(case):
    ckpt, io_path = files(case)
    sys, meta = load_system(ckpt)
    io, _ = read_io(io_path)
    got = outputs(sys, io, stereo=True, cost_volume=TrainConfig.from_toml(meta["config"]).cost_volume())
    recorded = [k for k in io if not k.startswith("input.")]
    assert sorted(got) == sorted(recorded)
    if case == "refine_tiny":
        # the case is there for the stereo refinement: its PoseNet / ResFlowNet are cpu_small_tiny's
        # networks with other weights (the refinement draws from the same seeded stream), and
        # this PoseNet draw is ill-conditioned in f32 (eval.pose: PyTorch f32 vs f64 7e-5, the
        # crate's f32 vs f64 3e-4), so only the stereo outputs are compared
        recorded = [k for k in recorded if "disp" in k or k.startswith("after.stereo.")]
        assert any(k.startswith("after.stereo.refinement.") for k in recorded)
    worst = max((rel(got[k], io[k]), k) for k in recorded)
    for k in recorded:
        r = rel(got[k], io[k])
        assert r <= TOL, f"{case} {k}: relative error {r:.3e}"
    for group in ("eval.pose", "eval.flow", "eval.disp", "train.disp", "train.flow", "after."):
        keys = [k for k in recorded if k.startswith(group)]
        if not keys:
            continue
        print(f"{case} {group}*: {len(keys)} tensors, max relative error "
              f"{max(rel(got[k], io[k]) for k in keys):.2e}")
    print(f"{case}: {len(recorded)} outputs, worst relative error {worst[0]:.2e} ({worst[1]})")


def test_refinement_outputs_and_init():
    """Without the export: the refinement adds one training output (weight 1.0) and is the
    only eval output; PyTorch's init follows the crate (head weight and bias zero), so the
    refined disparity starts as ReLU of PSMNet's."""
    from dataclasses import replace
    from resflow_torch import psmnet
    cfg = replace(psmnet.tiny(), refinement=psmnet.RefinementConfig(channels=4, dilations=(1, 2)))
    assert cfg.weights == (0.5, 0.7, 1.0, 1.0) and cfg.num_outputs == 4
    torch.manual_seed(0)
    net = psmnet.PSMNet(cfg)
    assert float(net.refinement.head.weight.abs().max()) == 0 and float(net.refinement.head.bias.abs().max()) == 0
    left, right = torch.rand(2, 3, 32, 64), torch.rand(2, 3, 32, 64)
    with torch.no_grad():
        net.train()
        d = net(left, right)
        assert len(d) == 4 and torch.equal(d[3], d[2].relu())
        net.eval()
        assert net(left, right).shape == (2, 1, 32, 64)
    with pytest.raises(ValueError, match="one loss weight per output"):
        replace(cfg, loss_weights=(0.5, 0.7, 1.0))
    c = TrainConfig.preset("cpu-small")
    c.stereo_refinement = "edge"
    c.validate()
    assert c.system_config().stereo.refinement == psmnet.RefinementConfig.edge()
    c.stereo_refinement = "sharp"
    with pytest.raises(Exception, match="stereo_refinement"):
        c.validate()


def test_cpu_small_switches_are_on():
    ckpt, _ = files("cpu_small_tiny")
    sys, _ = load_system(ckpt)
    p, r = sys.posenet.cfg, sys.resflownet.cfg
    assert p.group_norm == 4 and p.cost_volume is not None and p.cost_volume.channels == 49
    assert p.output_scale == 1.0
    assert r.zero_init_heads and r.coarse_to_fine and r.in_channels == 12 + 49


@pytest.mark.parametrize("name,preset,keys", [
    ("paper", "paper", {}), ("cpu-small", "cpu-small", {}), ("demo", "demo", {}),
    ("cpu-small-full-res", "cpu-small", {"residual_loss_full_resolution": True}),
])
def test_phase_losses_match_the_crate(name, preset, keys):
    """The crate's phase-1/2/3 objectives (`losses::multi_scale_loss` with the preset's
    settings, or a variant with `keys` changed) on one pair (written by the same ignored export
    test) against `losses.phase_objective`: every term and the loss within 1e-5 relative."""
    from resflow_torch import losses as L
    path = os.path.join(EXPORT, f"losses_{name}.safetensors")
    if not os.path.exists(path):
        pytest.skip(f"no {path}")
    io, meta = load_checkpoint(path)
    cfg = TrainConfig.from_toml(meta["config"], path)
    want = TrainConfig.preset(preset)
    for k, v in keys.items():
        want[k] = v
    assert cfg == want
    x = {k[len("input."):]: v for k, v in io.items() if k.startswith("input.")}
    res = [x[f"res_flow_s{s}"] for s in range(cfg.num_scales)]
    worst = 0.0
    for phase in (1, 2, 3):
        loss, parts = L.phase_objective(cfg, phase, x["tgt"], x["src"], x["depth_t"], x["depth_s"], x["pose"],
                                        x["K"], res if phase > 1 else None)
        parts["loss"] = loss
        names = [k for k in io if k.startswith(f"loss.phase{phase}.")]
        extra = (phase > 1) * ((cfg.unobserved_prior(phase) != 0) + (cfg.residual_sparsity != 0)
                               + (cfg.occluded_prior(phase) != 0))
        assert len(names) == 1 + cfg.num_scales * (1 if phase == 1 else 3 + extra)
        for k in names:
            term = k.split(".")[-1]
            r = rel(parts[term].reshape(()), io[k].float())
            assert r <= 1e-5, f"phase {phase} {term}: crate {float(io[k]):.8f}, package {float(parts[term]):.8f}"
            worst = max(worst, r)
        print(f"{preset} phase {phase}: crate {float(io[f'loss.phase{phase}']):.8f} package {loss.item():.8f}")
    print(f"{preset} phase losses: worst relative error {worst:.2e}")
