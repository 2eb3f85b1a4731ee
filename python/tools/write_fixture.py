"""PyTorch -> Rust: writes `tests/fixtures/torch_handoff/` once, for the Rust test
`tests/all/torch_handoff.rs` (which needs no Python).

Three tiny configurations, the same as that test's `case_config`:
  cpu_small_tiny  the `cpu-small` preset with tiny networks: PoseNet with group norm (4) and a
                  local cost volume (r 3, level 1) as input, output scale 1; ResFlowNet with
                  zero-initialised coarse-to-fine heads and 12 + 49 input channels; PSMNet tiny.
  cost_at_level_tiny  cpu_small_tiny with PoseNet's cost volume joined to the features of its
                  first convolution (`posenet_cost_at_level`) instead of to the input images.
  switches_tiny   the `paper` preset with tiny networks and the other switches: an
                  antisymmetric, CoordConv, leaky (0.1), centred, kaiming PoseNet; an
                  input-normalised ResFlowNet with identity shortcuts; stereo maxdisp 32
PoseNet and ResFlowNet only (< 1 MB; PSMNet's parity is python/tests/test_parity.py's).
Per case: `<case>.safetensors` (a crate checkpoint: weights, BatchNorm statistics after two
training-mode passes, metadata `config` = the TOML, `case`) and `<case>_io.safetensors`
(inputs and every output of `resflow_torch.parity.outputs`). Seeded: the same bytes each run.

    /tmp/torchenv/bin/python python/tools/write_fixture.py [--out tests/fixtures/torch_handoff]
"""
import argparse
import os
import sys

import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
REPO = os.path.dirname(os.path.dirname(HERE))

from resflow_torch import TrainConfig, build_system, module_state, save_checkpoint  # noqa: E402
from resflow_torch.parity import outputs, resflownet_input  # noqa: E402

CASES = ("cpu_small_tiny", "switches_tiny", "cost_at_level_tiny")


def case_config(case: str) -> TrainConfig:
    if case == "cpu_small_tiny":
        cfg = TrainConfig.preset("cpu-small")
        # as the committed fixture was written (the crate's case pins it the same way)
        cfg.stereo_refinement = "none"
        cfg.posenet_cost_at_level = False
    elif case == "cost_at_level_tiny":
        cfg = TrainConfig.preset("cpu-small")
        cfg.stereo_refinement = "none"
        cfg.posenet_cost_at_level = True
    elif case == "switches_tiny":
        cfg = TrainConfig.preset("paper")
        cfg.posenet_antisymmetric = True
        cfg.posenet_coord_channels = True
        cfg.posenet_leaky_slope = 0.1
        cfg.posenet_input_centering = True
        cfg.posenet_init = "kaiming"
        cfg.resflownet_input_norm = True
        cfg.always_project = False
        cfg.stereo_maxdisp = 32
    else:
        raise ValueError(case)
    cfg.posenet_preset = "tiny"
    cfg.resflownet_preset = "tiny"
    cfg.stereo_preset = "tiny"
    cfg.validate(case)
    return cfg


def write_case(case: str, out: str, seed: int = 17) -> None:
    cfg = case_config(case)
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    sys_ = build_system(cfg)
    with torch.no_grad():
        for p in sys_.parameters():  # no zero head or unit BN scale makes an output trivial
            p.add_(torch.rand(p.shape, generator=g) * 0.1 - 0.05)
    io = {
        "input.posenet": torch.rand(2, 6, 24, 32, generator=g),
        "input.resflownet_lowres": torch.rand(2, 12, 7, 11, generator=g),
        "input.left": torch.rand(1, 3, 32, 64, generator=g),
        "input.right": torch.rand(1, 3, 32, 64, generator=g),
    }
    stereo = False  # PSMNet's parity is the Rust -> PyTorch check's (python/tests/test_parity.py); < 1 MB here
    with torch.no_grad():
        sys_.train()
        for _ in range(2):
            x = resflownet_input(io, cfg.cost_volume())
            sys_.resflownet(torch.cat([x, 1.0 - x], dim=0))
            if stereo:
                sys_.stereo(io["input.left"], io["input.right"])
    meta = {"config": cfg.to_toml(), "case": case}
    state = module_state(sys_.posenet, "posenet.") | module_state(sys_.resflownet, "resflownet.")
    if stereo:
        state |= module_state(sys_.stereo, "stereo.")
    save_checkpoint(os.path.join(out, f"{case}.safetensors"), state, meta)
    if not stereo:
        del io["input.left"], io["input.right"]
    io |= outputs(sys_, io, stereo, cfg.cost_volume())
    save_checkpoint(os.path.join(out, f"{case}_io.safetensors"), io, meta)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(REPO, "tests", "fixtures", "torch_handoff"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    for case in CASES:
        write_case(case, args.out)
    total = 0
    for f in sorted(os.listdir(args.out)):
        n = os.path.getsize(os.path.join(args.out, f))
        total += n
        print(f"{f}: {n} bytes")
    print(f"total {total} bytes in {args.out}")


if __name__ == "__main__":
    main()
