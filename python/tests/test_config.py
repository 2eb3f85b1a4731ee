"""The crate's TOML keys, presets and rules."""
import pytest

from resflow_torch import ConfigError, TrainConfig, build_system
from resflow_torch.models import param_count


@pytest.mark.parametrize("name", ["demo", "cpu-small", "paper"])
def test_presets_round_trip_and_validate(name):
    c = TrainConfig.preset(name)
    c.validate(name)
    assert TrainConfig.from_toml(c.to_toml(), name) == c


def test_cpu_small_network_switches():
    c = TrainConfig.preset("cpu-small")
    sc = c.system_config()
    assert (sc.posenet.group_norm, sc.posenet.cost_volume.radius, sc.posenet.cost_volume.level) == (4, 3, 1)
    assert sc.posenet.output_scale == 1.0
    r = sc.resflownet
    assert r.zero_init_heads and r.coarse_to_fine and not r.input_norm and r.in_channels == 12 + 49
    assert c.cost_volume().level == 2 and sc.stereo.maxdisp == 48
    assert (c.phase(2)["lambda"]["das"], c.unobserved_mask(2)) == (0.05, "out-of-view")


def test_paper_sizes():
    s = build_system(TrainConfig.preset("paper"))
    assert (param_count(s.posenet), param_count(s.resflownet), param_count(s.stereo)) == (1586774, 58520072, 5224768)


def test_omitted_optional_keys_read_as_the_papers_and_errors_name_the_key():
    text = TrainConfig.preset("paper").to_toml()
    old = "\n".join(l for l in text.splitlines() if not l.startswith(("resflownet_zero_init", "posenet_group_norm")))
    assert TrainConfig.from_toml(old) == TrainConfig.preset("paper")
    with pytest.raises(ConfigError, match="sede"):
        TrainConfig.from_toml(text.replace("seed = 0", "seed = 0\nsede = 3"))
    with pytest.raises(ConfigError, match="batch_size"):
        TrainConfig.from_toml("\n".join(l for l in text.splitlines() if not l.startswith("batch_size")))
    with pytest.raises(ConfigError, match="alpha"):
        TrainConfig.from_toml(text.replace("alpha = 0.7", "alpha = 1.5"))
