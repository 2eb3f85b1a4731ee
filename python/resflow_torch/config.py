"""The crate's run configuration (`src/train/config.rs`, a run folder's `config.toml`, and
the `config` metadata of its checkpoints) with the same keys, rules and presets.

- Every key of the crate's `TrainConfig` is known; an unknown key is an error naming it, as
  is a missing required key. The keys the crate marks "Omitted in a file: X" default to X
  (the `paper` preset's value, which is what the crate's serde defaults are).
- The presets `demo`, `cpu-small` and `paper` are `presets/*.toml`, written by the crate
  (`TrainConfig::preset(name).to_toml()`; the Rust test `torch_handoff::
  python_presets_equal_the_crates` keeps them equal).
- `TrainConfig.system_config()` applies the network keys as `train::runner::build_system`.
"""
from __future__ import annotations

import copy
import math
import os
import tomllib
from dataclasses import replace
from typing import Any, Dict, Optional

from .models import (PoseNetConfig, RefinementConfig, ResFlowNetConfig, SystemConfig, input_cost_volume)

PRESETS = ("demo", "cpu-small", "paper")
_PRESET_DIR = os.path.join(os.path.dirname(__file__), "presets")

REQUIRED_KEYS = (
    "preset", "seed", "width", "height", "batch_size", "num_scales", "lr_halve_every", "beta1", "beta2",
    "alpha", "gamma1", "gamma2", "mask_out_of_image", "detach_input", "use_gt_depth", "posenet_preset",
    "resflownet_preset", "always_project", "stereo_preset", "stereo_epochs", "stereo_max_steps", "stereo_lr",
    "synth_sequences", "synth_frames", "val_fraction", "flip", "time_reversal", "phase1", "phase2", "phase3",
)
# keys with a serde default in the crate ("Omitted in a file: ..."); the default is the paper's value
OPTIONAL_KEYS = (
    "posenet_output_scale", "posenet_input_centering", "posenet_antisymmetric", "posenet_coord_channels",
    "posenet_init", "posenet_leaky_slope", "posenet_group_norm", "posenet_cost_radius", "posenet_cost_level",
    "posenet_cost_at_level",
    "checkpoint_metric", "pose_refine_iterations", "pose_refine_max_depth", "pose_distill", "pose_supervision",
    "pose_replay_steps", "pose_replay_capacity", "pose_replay_reverse", "pose_replay_batch", "pose_rotation_weight",
    "phase3_train_posenet",
    "pose_replay_frozen", "pose_refine_from", "stereo_maxdisp", "stereo_cache_mb", "pose_cache", "photometric_pre_smooth",
    "smoothness_order", "smoothness_guide", "smoothness_scale_decay", "residual_loss_full_resolution", "phase2_mask", "phase3_mask",
    "motion_estimator", "resflownet_zero_init", "resflownet_input_norm", "resflownet_coarse_to_fine",
    "resflownet_cost_radius", "residual_sparsity", "residual_unobserved_prior", "residual_unobserved_mask",
    "residual_occluded_prior", "resflownet_cost_level", "use_gt_pose", "synth_speed_profile", "frame_skip_max",
    "stereo_refinement",
)
PHASE_REQUIRED = ("lambda", "lr", "epochs", "max_steps")
PHASE_OPTIONAL = ("synth_speed_profile", "residual_unobserved_prior", "residual_unobserved_mask",
                  "residual_occluded_prior")
LAMBDA_KEYS = ("rig", "tot", "das")
# the crate's f64 fields: an integer in a file is read as a float
FLOAT_KEYS = {
    "beta1", "beta2", "alpha", "gamma1", "gamma2", "stereo_lr", "val_fraction", "posenet_output_scale",
    "posenet_leaky_slope", "pose_refine_max_depth", "pose_distill", "pose_supervision", "pose_rotation_weight",
    "residual_sparsity",
    "residual_unobserved_prior", "residual_occluded_prior", "lr", "rig", "tot", "das",
}


class ConfigError(ValueError):
    """A configuration error; the message names the file and the key, as the crate's."""


def _check_table(table: Dict[str, Any], required, optional, where: str, origin: str) -> None:
    for k in table:
        if k not in required and k not in optional:
            raise ConfigError(f"config {origin}: unknown field `{k}`{where}")
    for k in required:
        if k not in table:
            raise ConfigError(f"config {origin}: missing field `{k}`{where}")


def _floats(table: Dict[str, Any]) -> None:
    for k, v in list(table.items()):
        if isinstance(v, dict):
            _floats(v)
        elif k in FLOAT_KEYS and isinstance(v, int) and not isinstance(v, bool):
            table[k] = float(v)


class TrainConfig:
    """A run's configuration: `cfg["key"]` or `cfg.key`; `cfg.phase(n)` is the `[phaseN]` table."""

    def __init__(self, values: Dict[str, Any]):
        object.__setattr__(self, "values", values)

    # access ---------------------------------------------------------------
    def __getattr__(self, k: str) -> Any:
        try:
            return self.values[k]
        except KeyError:
            raise AttributeError(k) from None

    def __setattr__(self, k: str, v: Any) -> None:
        if k not in REQUIRED_KEYS and k not in OPTIONAL_KEYS:
            raise ConfigError(f"unknown field `{k}`")
        self.values[k] = v

    def __getitem__(self, k: str) -> Any:
        return self.values[k]

    def __setitem__(self, k: str, v: Any) -> None:
        self.__setattr__(k, v)

    def __eq__(self, other) -> bool:
        return isinstance(other, TrainConfig) and self.values == other.values

    def copy(self) -> "TrainConfig":
        return TrainConfig(copy.deepcopy(self.values))

    # reading --------------------------------------------------------------
    @staticmethod
    def from_toml(text: str, origin: str = "<text>") -> "TrainConfig":
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config {origin}: {e}") from None
        _check_table(raw, REQUIRED_KEYS, OPTIONAL_KEYS, "", origin)
        for p in ("phase1", "phase2", "phase3"):
            _check_table(raw[p], PHASE_REQUIRED, PHASE_OPTIONAL, f" in [{p}]", origin)
            _check_table(raw[p]["lambda"], LAMBDA_KEYS, (), f" in [{p}.lambda]", origin)
        _floats(raw)
        values = dict(raw)
        if any(k not in raw for k in OPTIONAL_KEYS):
            paper = _preset_values("paper")
            for k in OPTIONAL_KEYS:
                values.setdefault(k, copy.deepcopy(paper[k]))
        cfg = TrainConfig(values)
        cfg.validate(origin)
        return cfg

    @staticmethod
    def load(path) -> "TrainConfig":
        path = os.fspath(path)
        with open(path, encoding="utf-8") as f:
            return TrainConfig.from_toml(f.read(), path)

    @staticmethod
    def preset(name: str) -> "TrainConfig":
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r} (expected demo, cpu-small or paper)")
        return TrainConfig(copy.deepcopy(_preset_values(name)))

    # writing --------------------------------------------------------------
    def to_toml(self) -> str:
        """TOML the crate reads back to the same configuration (plain keys, then the phase tables)."""
        lines = []
        tables = []
        for k, v in self.values.items():
            if isinstance(v, dict):
                tables.append((k, v))
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for name, t in tables:
            lines.append("")
            lines.append(f"[{name}]")
            sub = []
            for k, v in t.items():
                if isinstance(v, dict):
                    sub.append((k, v))
                elif v is not None:
                    lines.append(f"{k} = {_toml_value(v)}")
            for k, v in sub:
                lines.append("")
                lines.append(f"[{name}.{k}]")
                lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
        return "\n".join(lines) + "\n"

    # derived settings -----------------------------------------------------
    def phase(self, n: int) -> Dict[str, Any]:
        return self.values[f"phase{n}"]

    def posenet_cost_volume(self):
        return input_cost_volume(self.posenet_cost_radius, self.posenet_cost_level)

    def cost_volume(self):
        """ResFlowNet's input cost volume (`resflownet_cost_radius`, `resflownet_cost_level`)."""
        return input_cost_volume(self.resflownet_cost_radius, self.resflownet_cost_level)

    def replay_batch(self, step_batch: int) -> int:
        """`TrainConfig::replay_batch`: pairs per replay step after a step on `step_batch` pairs
        (`pose_replay_batch`, 0 = the step's batch)."""
        return self.pose_replay_batch or step_batch

    def trains_posenet(self, phase: int) -> bool:
        return phase == 1 or (phase == 3 and self.phase3_train_posenet)

    def replays_pose(self, phase: int, refinement_on: bool) -> bool:
        """`TrainConfig::replays_pose`: the pose replay runs in the phases that train PoseNet and,
        with `pose_replay_frozen`, in phases 2 and 3 as well (refinement on, no true pose)."""
        return (self.pose_replay_steps > 0 and refinement_on and not self.use_gt_pose
                and (self.trains_posenet(phase) or (self.pose_replay_frozen and phase >= 2)))

    def unobserved_prior(self, n: int) -> float:
        v = self.phase(n).get("residual_unobserved_prior") if n in (1, 2, 3) else None
        return self.residual_unobserved_prior if v is None else v

    def occluded_prior(self, n: int) -> float:
        v = self.phase(n).get("residual_occluded_prior") if n in (1, 2, 3) else None
        top = self.values.get("residual_occluded_prior", 0.0)
        return top if v is None else v

    def unobserved_mask(self, n: int) -> str:
        v = self.phase(n).get("residual_unobserved_mask") if n in (1, 2, 3) else None
        return self.residual_unobserved_mask if v is None else v

    def system_config(self) -> SystemConfig:
        """The three networks' configurations, as `train::runner::build_system`."""
        sc = SystemConfig.from_presets(self.posenet_preset, self.resflownet_preset, self.stereo_preset)
        p = sc.posenet
        p.output_scale = self.posenet_output_scale
        p.input_centering = self.posenet_input_centering
        p.antisymmetric = self.posenet_antisymmetric
        p.coord_channels = self.posenet_coord_channels
        p.init = self.posenet_init
        p.leaky_slope = self.posenet_leaky_slope
        p.group_norm = self.posenet_group_norm
        p.cost_volume = self.posenet_cost_volume()
        p.cost_volume_at_level = self.posenet_cost_at_level
        if self.stereo_maxdisp > 0:
            sc.stereo = replace(sc.stereo, maxdisp=self.stereo_maxdisp)
        sc.stereo = replace(sc.stereo, refinement=_REFINEMENTS[self.stereo_refinement]())
        r = sc.resflownet
        r.zero_init_heads = self.resflownet_zero_init
        r.input_norm = self.resflownet_input_norm
        r.coarse_to_fine = self.resflownet_coarse_to_fine
        r.always_project = self.always_project
        cv = self.cost_volume()
        r.in_channels = 12 + (cv.channels if cv else 0)
        return sc

    def validate(self, origin: str = "<config>") -> None:
        """The crate's range checks that concern what this package builds (the message names the key)."""
        def bad(key, msg):
            raise ConfigError(f"config {origin}: {key}: {msg}")
        if self.width < 16 or self.height < 16:
            bad("width/height", "must be at least 16 pixels")
        if self.batch_size == 0:
            bad("batch_size", "must be positive")
        if not 1 <= self.num_scales <= 6:
            bad("num_scales", "must be between 1 and 6")
        if not 0.0 <= self.posenet_leaky_slope < 1.0:
            bad("posenet_leaky_slope", "must be in [0, 1)")
        if not (self.posenet_output_scale > 0 and math.isfinite(self.posenet_output_scale)):
            bad("posenet_output_scale", "must be positive")
        if not (self.pose_rotation_weight > 0 and math.isfinite(self.pose_rotation_weight)):
            bad("pose_rotation_weight", "must be a finite weight > 0 (per radian)")
        if self.pose_replay_steps > 0 and self.pose_replay_capacity < self.replay_batch(self.batch_size):
            bad("pose_replay_capacity", "must hold at least one replay batch")
        if self.stereo_maxdisp % 16 != 0:
            bad("stereo_maxdisp", "must be a multiple of 16 (0 = the preset's)")
        if self.stereo_refinement not in _REFINEMENTS:
            bad("stereo_refinement", f"must be one of {', '.join(_REFINEMENTS)}, got {self.stereo_refinement!r}")
        for key in ("resflownet_cost_radius", "posenet_cost_radius"):
            if self[key] > 6:
                bad(key, "must be at most 6 (169 channels)")
        if self.posenet_cost_radius > 0:
            f = 1 << self.posenet_cost_level
            if self.width % f or self.height % f:
                bad("posenet_cost_level", "width and height must be divisible by 2^level")
            if (self.posenet_cost_at_level and self.posenet_preset in ("full", "small", "tiny")
                    and self.posenet_cost_level >= len(PoseNetConfig.preset(self.posenet_preset).channels)):
                bad("posenet_cost_level", "with posenet_cost_at_level, must be below PoseNet's number of convolutions")
        if self.posenet_group_norm > 0 and self.posenet_preset in ("full", "small", "tiny"):
            if any(c % self.posenet_group_norm for c in PoseNetConfig.preset(self.posenet_preset).channels):
                bad("posenet_group_norm", "must divide every channel count of the PoseNet preset")
        if self.resflownet_cost_radius > 0:
            f = 1 << max(self.resflownet_cost_level, self.num_scales - 1)
            if self.width % f or self.height % f:
                bad("resflownet_cost_level", "width and height must be divisible by 2^level")
        if not 0.0 <= self.alpha <= 1.0:
            bad("alpha", "must be in [0, 1]")
        for key in ("posenet_preset", "resflownet_preset", "stereo_preset"):
            if self[key] not in ("full", "small", "tiny"):
                bad(key, "must be full, small or tiny")
        if self.posenet_init not in ("xavier", "kaiming"):
            bad("posenet_init", "must be xavier or kaiming")
        for n in (1, 2, 3):
            lr = self.phase(n)["lr"]
            if not (lr > 0 and math.isfinite(lr)):
                bad(f"phase{n}.lr", "must be positive")


# `stereo_refinement` -> the stereo network's refinement (`StereoRefinement::config`)
_REFINEMENTS = {"none": lambda: None, "edge": RefinementConfig.edge}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if math.isnan(v):
            return "nan"
        r = repr(v)
        return r if any(c in r for c in ".en") else r + ".0"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    raise ConfigError(f"cannot write {v!r} as TOML")


_CACHE: Dict[str, Dict[str, Any]] = {}


def _preset_values(name: str) -> Dict[str, Any]:
    if name not in _CACHE:
        with open(os.path.join(_PRESET_DIR, f"{name}.toml"), "rb") as f:
            raw = tomllib.load(f)
        _floats(raw)
        _CACHE[name] = raw
    return _CACHE[name]


def load_run_config(run_folder) -> TrainConfig:
    """`RUN/config.toml`."""
    return TrainConfig.load(os.path.join(os.fspath(run_folder), "config.toml"))


def config_from_metadata(meta: Dict[str, str], origin: str = "<checkpoint>") -> Optional[TrainConfig]:
    """The configuration a crate checkpoint carries (`config` metadata), if any."""
    text = meta.get("config")
    return None if text is None else TrainConfig.from_toml(text, origin)
