"""The crate's checkpoint files (`src/nn/checkpoint.rs`) from PyTorch.

Layout: safetensors, one tensor per name. Parameters and float buffers (BatchNorm
`running_mean` / `running_var`) are F32 (F64 for f64 models); integer counters
(`num_batches_tracked`, Adam's `adam.step.<p>`) are I64 scalars, as PyTorch's `state_dict()`
holds them. Optimiser state lives under `adam.` / `sgd.`, which model loading ignores. The
metadata is ONE safetensors metadata key, `resflow`, whose value is a JSON object of strings
with sorted keys (training checkpoints: `phase`, `step`, `epoch`, `batch`, `seed`,
`best_val_epe`, and `config`, the run's TOML text).
"""
from __future__ import annotations

import json
import os
import tempfile
from typing import Dict, Mapping, Optional, Tuple

import torch
from safetensors import safe_open
from safetensors.torch import save as st_save

METADATA_KEY = "resflow"
OPTIMIZER_NAMESPACES = ("adam.", "sgd.")


def is_optimizer_entry(name: str) -> bool:
    return name.startswith(OPTIMIZER_NAMESPACES)


def load_checkpoint(path, device="cpu") -> Tuple[Dict[str, torch.Tensor], Dict[str, str]]:
    """`(state_dict, metadata)` of a crate file: every tensor by name (optimiser entries
    included; see `model_state`), and the `resflow` metadata object (`{}` if absent)."""
    state: Dict[str, torch.Tensor] = {}
    with safe_open(os.fspath(path), framework="pt", device=device) as f:
        for name in f.keys():
            state[name] = f.get_tensor(name)
        raw = (f.metadata() or {}).get(METADATA_KEY)
    meta: Dict[str, str] = {}
    if raw is not None:
        obj = json.loads(raw)
        if isinstance(obj, dict):
            meta = {str(k): str(v) for k, v in obj.items()}
    return state, meta


def _entry(name: str, t: torch.Tensor) -> torch.Tensor:
    t = t.detach().cpu()
    if t.dtype in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8, torch.bool):
        if t.numel() != 1:
            raise ValueError(f"checkpoint: integer tensor `{name}` must be a scalar (the crate's counters), "
                             f"got shape {tuple(t.shape)}")
        return t.reshape(()).to(torch.int64).contiguous()
    if t.dtype == torch.float64:
        return t.contiguous()
    if t.is_floating_point():
        return t.to(torch.float32).contiguous()
    raise ValueError(f"checkpoint: tensor `{name}` has dtype {t.dtype}")


def save_checkpoint(path, state_dict: Mapping[str, torch.Tensor], metadata: Optional[Mapping[str, str]] = None) -> None:
    """Writes `state_dict` (floats as F32 unless F64, integers as I64 scalars) and
    `metadata` (strings; stored as one sorted JSON object under `resflow`, compact as the
    crate's serde_json writes it) atomically: a temporary file in the same folder, renamed."""
    tensors = {k: _entry(k, v) for k, v in state_dict.items()}
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    blob = st_save(tensors, metadata={METADATA_KEY: json.dumps(meta, sort_keys=True, separators=(",", ":"),
                                                               ensure_ascii=False)})
    path = os.fspath(path)
    folder = os.path.dirname(path) or "."
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.tmp.", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def model_state(state: Mapping[str, torch.Tensor], prefix: str = "") -> Dict[str, torch.Tensor]:
    """The entries under `prefix` (e.g. `posenet.` of a whole-system file) with the prefix
    removed, optimiser entries left out."""
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix) and not is_optimizer_entry(k)}


def load_into(module: torch.nn.Module, state: Mapping[str, torch.Tensor], prefix: str = "", strict: bool = True):
    """Loads `state` (a `load_checkpoint` result) into `module` by name, strictly by
    default, as the crate's `load_module` / `load_module_prefixed`. A missing
    `num_batches_tracked` (old PyTorch files) keeps the module's counter."""
    sub = model_state(state, prefix)
    own = module.state_dict()
    for k, v in own.items():
        if k.endswith("num_batches_tracked") and k not in sub:
            sub[k] = v
    for k, v in list(sub.items()):
        if k in own and own[k].dtype != v.dtype:
            sub[k] = v.to(own[k].dtype)
    module.load_state_dict(sub, strict=strict)
    return module


def module_state(module: torch.nn.Module, prefix: str = "") -> Dict[str, torch.Tensor]:
    """`module.state_dict()` with `prefix` prepended (`stereo.` / `posenet.` / `resflownet.`)."""
    return {prefix + k: v for k, v in module.state_dict().items()}
