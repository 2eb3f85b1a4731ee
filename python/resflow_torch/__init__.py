"""resflow_torch: the resflow crate's networks, checkpoints and configuration in PyTorch.

Not part of the Rust build; the crate never needs Python. See `python/README.md`.
"""
from .checkpoint import (METADATA_KEY, load_checkpoint, load_into, model_state, module_state,
                         save_checkpoint)
from .config import ConfigError, TrainConfig, config_from_metadata, load_run_config
from .models import (CostVolumeConfig, PoseNet, PoseNetConfig, PSMNet, PSMNetConfig, ResFlowNet,
                     ResFlowNetConfig, ResidualFlowSystem, StereoNet, SystemConfig, local_cost_volume)

__version__ = "0.1.0"


def build_system(cfg: TrainConfig) -> ResidualFlowSystem:
    """The three networks of a configuration (`train::runner::build_system`; PyTorch's
    initialisation, not the crate's seeded one)."""
    return ResidualFlowSystem(cfg.system_config())


def load_system(path, cfg: TrainConfig | None = None, strict: bool = True):
    """A whole-system crate checkpoint (`RUN/phaseN/best.safetensors`) as a
    `ResidualFlowSystem`, built from the file's own `config` metadata unless `cfg` is given.
    Returns `(system, metadata)`."""
    state, meta = load_checkpoint(path)
    if cfg is None:
        cfg = config_from_metadata(meta, str(path))
        if cfg is None:
            raise ValueError(f"{path}: no `config` metadata; pass the run's TrainConfig")
    sys = build_system(cfg)
    load_into(sys, state, strict=strict)
    return sys, meta


__all__ = [
    "METADATA_KEY", "load_checkpoint", "save_checkpoint", "load_into", "model_state", "module_state",
    "ConfigError", "TrainConfig", "config_from_metadata", "load_run_config", "CostVolumeConfig",
    "PoseNet", "PoseNetConfig", "PSMNet", "PSMNetConfig", "StereoNet", "ResFlowNet", "ResFlowNetConfig",
    "ResidualFlowSystem", "SystemConfig", "local_cost_volume", "build_system", "load_system",
]
