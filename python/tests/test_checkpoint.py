"""save_checkpoint / load_checkpoint in the crate's layout."""
import json

import torch
from safetensors import safe_open

from resflow_torch import (PoseNet, PoseNetConfig, ResFlowNet, ResFlowNetConfig, load_checkpoint, load_into,
                           model_state, module_state, save_checkpoint)


def test_round_trip_with_counters_optimiser_state_and_metadata(tmp_path):
    net = ResFlowNet(ResFlowNetConfig.tiny()).train()
    net(torch.rand(2, 12, 28, 44))  # BN statistics and num_batches_tracked move
    state = module_state(net, "resflownet.")
    state["adam.step.resflownet.pred1.bias"] = torch.tensor(3)
    path = tmp_path / "best.safetensors"
    save_checkpoint(path, state, {"step": 7, "config": "seed = 0\n"})
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        assert f.get_tensor("resflownet.conv1.1.num_batches_tracked").dtype == torch.int64
        assert f.get_tensor("resflownet.conv1.1.num_batches_tracked").dim() == 0
    assert list(meta) == ["resflow"] and json.loads(meta["resflow"]) == {"config": "seed = 0\n", "step": "7"}
    back, m = load_checkpoint(path)
    assert m == {"config": "seed = 0\n", "step": "7"}
    assert set(model_state(back, "resflownet.")) == set(net.state_dict())
    other = load_into(ResFlowNet(ResFlowNetConfig.tiny()), back, "resflownet.")
    for k, v in net.state_dict().items():
        assert torch.equal(other.state_dict()[k], v), k


def test_missing_counter_keeps_the_modules():
    net = PoseNet(PoseNetConfig.tiny())
    load_into(net, module_state(net))  # PoseNet has no counters; strict names
