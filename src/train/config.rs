//! The training configuration: every setting of a run, and every **(choice)** of SPEC, in one
//! TOML file (serde), with presets `demo`, `cpu-small` and `paper`.

use serde::{Deserialize, Serialize};
use std::path::Path;

pub use crate::losses::{SmoothnessGuide, SmoothnessOrder, TotalMask};

/// Errors reading a configuration file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("config {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML is malformed, has an unknown key or a wrong type (the message names the key).
    #[error("config {path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// toml's message, naming the key and the line.
        message: String,
    },
    /// A value is out of range.
    #[error("config {path}: {key}: {message}")]
    Invalid {
        /// The file (or the preset name).
        path: String,
        /// The offending key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// No such preset.
    #[error("unknown preset {0:?} (expected demo, cpu-small or paper)")]
    UnknownPreset(String),
}

/// The stereo network's full-resolution refinement (`stereo_refinement`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StereoRefinement {
    /// PSMNet as released: the last hourglass's regression is the disparity (the paper).
    #[default]
    None,
    /// StereoNet's edge-aware refinement after it ([`crate::models::DisparityRefinement`],
    /// [`crate::models::RefinementConfig::edge`]). **(departure)**
    Edge,
}

impl StereoRefinement {
    /// The refinement's sizes, `None` for PSMNet as released.
    pub fn config(self) -> Option<crate::models::RefinementConfig> {
        match self {
            StereoRefinement::None => None,
            StereoRefinement::Edge => Some(crate::models::RefinementConfig::edge()),
        }
    }
}

/// Loss weights Λ = {λ_rig, λ_tot, λ_das} of one phase (SPEC Eq. 8).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LambdaConfig {
    /// Weight of the rigid warping loss L_rig.
    pub rig: f64,
    /// Weight of the total warping loss L_tot.
    pub tot: f64,
    /// Weight of the depth-aware smoothness L_das.
    pub das: f64,
}

/// One training phase.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhaseConfig {
    /// Loss weights.
    pub lambda: LambdaConfig,
    /// Adam learning rate at the start of the phase.
    pub lr: f64,
    /// Number of epochs (passes over the training split).
    pub epochs: usize,
    /// Optional cap on optimiser steps (0 = no cap); the demo uses it to fit its time budget.
    pub max_steps: usize,
    /// The synthetic rig's drive for this phase's training and validation pairs, overriding
    /// the top-level `synth_speed_profile` ([`TrainConfig::speed_profile`]). `cpu-small`
    /// trains PoseNet (phase 1) on varied speeds, which it needs to follow stops, and
    /// ResFlowNet (phases 2–3) on constant ones, on which it learns the cars (README, "One
    /// drive per phase"). Omitted: the top-level key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub synth_speed_profile: Option<crate::data::synth::SpeedProfile>,
    /// This phase's weight of the zero prior on the unobserved residual, overriding the
    /// top-level `residual_unobserved_prior` ([`TrainConfig::unobserved_prior`]). Omitted: the
    /// top-level key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_unobserved_prior: Option<f64>,
    /// This phase's region of that prior, overriding the top-level
    /// `residual_unobserved_mask` ([`TrainConfig::unobserved_mask`]). `cpu-small` uses
    /// `out-of-view` in phase 2 (with `M^rig` a crossing car's own pixels are unobserved) and
    /// `loss` = `1 − M^tot` in phase 3, where the cars' pixels pass the total flow's
    /// forward–backward test and what it rejects is mostly the background a car covers
    /// (README, "Phase 3"). Omitted: the top-level key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_unobserved_mask: Option<crate::losses::UnobservedMask>,
    /// This phase's `residual_occluded_prior`, overriding the top-level key
    /// ([`TrainConfig::occluded_prior`]). Omitted: the top-level key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub residual_occluded_prior: Option<f64>,
}

fn default_posenet_output_scale() -> f64 {
    0.01
}

fn default_pose_replay_capacity() -> usize {
    512
}

fn default_pose_rotation_weight() -> f64 {
    10.0
}

fn default_true() -> bool {
    true
}

/// How PoseNet's convolutions are initialised (`posenet_init`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseNetInit {
    /// Xavier-uniform, zero bias (SPEC §3, SfMLearner).
    #[default]
    Xavier,
    /// He uniform for ReLU, zero bias.
    Kaiming,
}

impl PoseNetInit {
    /// The layer initialisation it names.
    pub fn weight_init(self) -> crate::nn::WeightInit {
        match self {
            PoseNetInit::Xavier => crate::nn::WeightInit::XavierUniform,
            PoseNetInit::Kaiming => crate::nn::WeightInit::KaimingUniformRelu,
        }
    }
}

/// A network's input cost volume of radius `radius` at `level` (0 = none), softmin
/// temperature [`crate::geometry::CostVolumeConfig::TEMPERATURE`].
fn input_cost_volume(radius: usize, level: usize) -> Option<crate::geometry::CostVolumeConfig> {
    (radius > 0).then(|| crate::geometry::CostVolumeConfig::new(radius, level))
}

fn default_smoothness_order() -> SmoothnessOrder {
    SmoothnessOrder::Second
}

fn default_smoothness_guide() -> SmoothnessGuide {
    SmoothnessGuide::DepthMean
}

fn default_cost_level() -> usize {
    1
}

fn default_phase3_mask() -> TotalMask {
    TotalMask::Total
}

fn default_phase2_mask() -> TotalMask {
    TotalMask::Rigid
}

/// Where the direct alignment of the camera motion starts (`pose_refine_from`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseRefineFrom {
    /// From PoseNet's output alone. The default.
    #[default]
    Posenet,
    /// From PoseNet's output and from a stereo-PnP estimate (Lucas–Kanade tracks, the stereo
    /// depths, RANSAC; `train::pnp_start`), keeping per sample the alignment of lower
    /// photometric cost. Training only: the target PoseNet is taught no longer depends on
    /// PoseNet's own guess.
    PosenetAndStereoPnp,
}

/// What `best.safetensors` of phases 1–3 minimises over the validations of a phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CheckpointMetric {
    /// The end-point error of the flow against ground truth (all pixels, KITTI-pooled).
    Epe,
    /// The phase's own objective on the validation pairs: no labels needed, and it does not
    /// let the background's sub-pixel error outvote the moving objects' gain.
    Loss,
}

fn default_checkpoint_metric() -> CheckpointMetric {
    CheckpointMetric::Epe
}

/// Everything about a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Preset this configuration started from (informational).
    pub preset: String,
    /// Seed of every random choice (data order, augmentation, initialisation).
    pub seed: u64,
    /// Training width in pixels (multiple of 8 recommended; ResFlowNet pads to 64).
    pub width: usize,
    /// Training height in pixels.
    pub height: usize,
    /// Batch size (the paper: 4).
    pub batch_size: usize,
    /// Number of pyramid scales of the losses (the paper: 4).
    pub num_scales: usize,
    /// Halve the learning rate every this many epochs (the paper: 30).
    pub lr_halve_every: usize,
    /// Adam β1.
    pub beta1: f64,
    /// Adam β2.
    pub beta2: f64,
    /// Photometric SSIM weight α (the paper: 0.7; references use 0.85). (choice)
    pub alpha: f64,
    /// Forward-backward mask γ1 (UnFlow: 0.01).
    pub gamma1: f64,
    /// Forward-backward mask γ2 (UnFlow: 0.5).
    pub gamma2: f64,
    /// Also mask pixels whose flow leaves the image. (choice)
    pub mask_out_of_image: bool,
    /// Cut PoseNet's gradient through ResFlowNet's rigid inputs in phase 3. (choice)
    pub detach_input: bool,
    /// Use ground-truth depth instead of the stereo network (when the budget does not allow
    /// stereo pre-training; reported as such).
    pub use_gt_depth: bool,
    /// PoseNet preset: `full` (the paper's 1.59 M parameters), `small` or `tiny`.
    pub posenet_preset: String,
    /// Factor on PoseNet's averaged prediction (SPEC §3: 0.01, as SfMLearner). **(choice)**
    /// With metric stereo depth the camera moves ~1 m per frame, so at ×0.01 the raw output
    /// must reach ~100: Adam (≈ lr per step per weight) gets there only after tens of
    /// thousands of steps — the paper's schedule, not a CPU run of a few thousand steps. The
    /// `demo` and `cpu-small` presets therefore use ×1. Omitted in a file: 0.01.
    #[serde(default = "default_posenet_output_scale")]
    pub posenet_output_scale: f64,
    /// Feed PoseNet its images in [−1, 1] (`2x − 1`, SfMLearner's and GeoNet's input range)
    /// instead of [0, 1] (`models::PoseNetConfig::input_centering`). **(choice)** Omitted in a
    /// file: false.
    #[serde(default)]
    pub posenet_input_centering: bool,
    /// PoseNet as `(f(I_t, I_{t+1}) − f(I_{t+1}, I_t)) / 2` (`models::PoseNetConfig::
    /// antisymmetric`): a reversed pair gets the negated motion by construction. **(choice)**
    /// Omitted in a file: false.
    #[serde(default)]
    pub posenet_antisymmetric: bool,
    /// Two normalised pixel-coordinate channels appended to PoseNet's input (CoordConv,
    /// `models::PoseNetConfig::coord_channels`). **(choice)** Omitted in a file: false.
    #[serde(default)]
    pub posenet_coord_channels: bool,
    /// PoseNet's initialisation: `xavier` (SPEC §3) or `kaiming` ([`PoseNetInit`]).
    /// **(choice)** Omitted in a file: `xavier`.
    #[serde(default)]
    pub posenet_init: PoseNetInit,
    /// Negative slope of PoseNet's activations: 0 = ReLU (SPEC §3), e.g. 0.1 = leaky ReLU
    /// (`models::PoseNetConfig::leaky_slope`). **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub posenet_leaky_slope: f64,
    /// Groups of a group normalisation after each of PoseNet's convolutions (0 = none, SPEC
    /// §3; `models::PoseNetConfig::group_norm`). **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub posenet_group_norm: usize,
    /// Radius of a local cost volume of `I_t` against `I_{t+1}` appended to PoseNet's input
    /// (0 = off, SPEC §3; `models::PoseNetConfig::cost_volume`, the same volume as
    /// `resflownet_cost_radius`'s, temperature 0.02). **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub posenet_cost_radius: usize,
    /// Level of that cost volume (images matched at `1/2^level`). Omitted in a file: 1.
    #[serde(default = "default_cost_level")]
    pub posenet_cost_level: usize,
    /// Join that cost volume to the features of PoseNet's first `posenet_cost_level`
    /// convolutions, at the volume's own resolution, instead of to the input images
    /// (`models::PoseNetConfig::cost_volume_at_level`): the 7×7 first convolution sees 6
    /// channels instead of 55, and a pose replay step costs a fraction (README, "What a pose
    /// step costs"). **(choice)** Omitted in a file: `false` (the input).
    #[serde(default)]
    pub posenet_cost_at_level: bool,
    /// What phases 1–3 keep as `best.safetensors`: `epe` (validation flow EPE against ground
    /// truth) or `loss` (the validation objective). Measured in the demo: EPE-all picked phase
    /// 2's first epoch, whose held-out Fl-fg was 27.1 % against the last weights' 14.7 %
    /// (README). **(choice)** Omitted in a file: `epe`.
    #[serde(default = "default_checkpoint_metric")]
    pub checkpoint_metric: CheckpointMetric,
    /// Refine PoseNet's camera motion by direct photometric alignment
    /// (`geometry::direct_align`: robust Gauss–Newton on the rigid warp with the stereo
    /// depth, coarse to fine over `num_scales` levels) with this many iterations per level;
    /// 0 = off, the paper (PoseNet's output is the camera motion). When on, the refined pose
    /// is the one the losses, the rigid flow, validation and inference use; in training it
    /// enters as `refined + (PoseNet − sg(PoseNet))`, so the value is the refined pose and
    /// PoseNet still receives the losses' gradient. **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub pose_refine_iterations: usize,
    /// Pixels deeper than this (metres) are left out of that alignment; 0 = none are.
    /// **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub pose_refine_max_depth: f64,
    /// Weight of a self-distillation term `|PoseNet − sg(refined)|₁` (mean over the 6
    /// components, translation in metres, rotation in radians × 10) added to the objective of the
    /// phases that train PoseNet (1 and 3); needs `pose_refine_iterations > 0`. No labels: the
    /// target is the direct alignment of the same images. **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub pose_distill: f64,
    /// Experiment switch: weight of a *supervised* term `|PoseNet − pose_gt|₁` (needs a source
    /// with ground-truth motion). Not unsupervised learning — it measures what PoseNet can
    /// learn in a budget when the signal is perfect, to separate the network from the
    /// objective. Omitted in a file: 0.
    #[serde(default)]
    pub pose_supervision: f64,
    /// PoseNet-only replay steps after each optimiser step of the phases that train PoseNet
    /// (1 and 3): each draws `batch_size` pairs from the ones earlier steps saw (a ring buffer
    /// of `pose_replay_capacity`) and takes one Adam step on `|PoseNet − sg(refined)|₁` alone
    /// (the L1 of `pose_distill`'s term, with its component weights), the refined motion being
    /// the direct alignment that step computed for the pair. It amortises the per-pair alignment into PoseNet for the
    /// cost of PoseNet's forward and backward (the warps, the stereo depths and the alignment are
    /// not recomputed); needs `pose_refine_iterations > 0`. No labels. The buffer is not part of
    /// a checkpoint: a resumed phase starts it empty. **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub pose_replay_steps: usize,
    /// Pairs the replay remembers (6·H·W floats each). Omitted in a file: 512.
    #[serde(default = "default_pose_replay_capacity")]
    pub pose_replay_capacity: usize,
    /// Whether the replay also shows pairs reversed (frames swapped, the target the inverse
    /// motion — exact for the rigid motion, unlike the loader's `time_reversal`, whose target
    /// PoseNet must infer from the photometric loss). **(choice)** Omitted in a file: false.
    #[serde(default)]
    pub pose_replay_reverse: bool,
    /// Pairs per replay step; 0 = `batch_size`. Half the batch at twice the steps costs about
    /// the same PoseNet passes and makes twice the updates (README, "More PoseNet steps for the
    /// same minutes"). **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub pose_replay_batch: usize,
    /// Weight of each rotation component (per radian) in the pose terms `|PoseNet − target|₁`
    /// (`pose_distill`, `pose_supervision`, the replay); the translation's weigh 1 per metre.
    /// At 10, 0.1° weighs as 1.7 cm of translation. **(choice)** Omitted in a
    /// file: 10.
    #[serde(default = "default_pose_rotation_weight")]
    pub pose_rotation_weight: f64,
    /// Whether phase 3 trains PoseNet (the paper: PoseNet and ResFlowNet jointly on
    /// `λ_rig·L_rig + L_tot`). `false` keeps phase 1's PoseNet (and skips the pose replay) so
    /// that phase 3 trains ResFlowNet alone under `M^tot`. **(choice)** Omitted in a file: true.
    #[serde(default = "default_true")]
    pub phase3_train_posenet: bool,
    /// Whether the pose replay (`pose_replay_steps`) also runs in the phases whose objective
    /// does not train PoseNet (2, and 3 with `phase3_train_posenet = false`): PoseNet keeps
    /// learning the refined motion of the pairs those phases see, from the replay's term alone
    /// (the objective's gradient still does not reach it). No labels. **(choice)** Omitted in a
    /// file: false (the paper trains PoseNet in phases 1 and 3 only).
    #[serde(default)]
    pub pose_replay_frozen: bool,
    /// Where the direct alignment (`pose_refine_iterations > 0`) starts during training:
    /// `posenet`, or `posenet-and-stereo-pnp` (also from a classical stereo-PnP estimate, the
    /// lower-cost result kept per sample; [`PoseRefineFrom`]). **(choice)** Omitted in a file:
    /// `posenet`.
    #[serde(default)]
    pub pose_refine_from: PoseRefineFrom,
    /// ResFlowNet preset: `full` (58.5 M, GeoNet-style ResNet-50), `small` (widths / 4) or `tiny`.
    pub resflownet_preset: String,
    /// Whether every ResFlowNet block has a 1×1 projection shortcut (GeoNet; the reference).
    pub always_project: bool,
    /// StereoNet preset: `full`, `small` or `tiny`.
    pub stereo_preset: String,
    /// Override of the stereo preset's largest disparity `maxdisp` (a multiple of 16;
    /// 0 = the preset's: 192 full, 48 small, 16 tiny). A range shorter than the scene's
    /// disparities compresses the near ones, and a soft-argmin over few levels biases the
    /// far ones up (depths short). **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub stereo_maxdisp: usize,
    /// A full-resolution refinement after PSMNet's regression: `none` (the paper) or `edge`
    /// (StereoNet's edge-aware refinement, [`StereoRefinement::Edge`]; README, "Stereo
    /// refinement"). **(departure when not `none`)** Omitted in a file: `none`.
    #[serde(default)]
    pub stereo_refinement: StereoRefinement,
    /// Stereo pre-training epochs.
    pub stereo_epochs: usize,
    /// Stereo pre-training step cap (0 = none).
    pub stereo_max_steps: usize,
    /// Stereo learning rate.
    pub stereo_lr: f64,
    /// Cap of the cache of the frozen stereo network's depths in phases 1–3, megabytes
    /// (10^6 bytes; 0 = no cache). An entry is one frame's depth, `4·H·W` bytes: 1000 samples ×
    /// 2 frames at 208×64 ≈ 106 MB (twice that with flips). Cached depths are bit for bit the
    /// computed ones (`train::depth_cache`). Not used with `use_gt_depth`. Omitted in a file:
    /// 1024.
    #[serde(default = "crate::train::depth_cache::default_stereo_cache_mb")]
    pub stereo_cache_mb: usize,
    /// Keep the frozen PoseNet's camera motion of every pair it has computed (phase 2, and
    /// phase 3 when PoseNet is not trained), instead of running PoseNet and the refinement
    /// again each time the pair comes back (`train::pose_cache`; a motion is six f32, exact:
    /// cached motions are bit for bit the computed ones). Omitted in a file: true.
    #[serde(default = "default_true")]
    pub pose_cache: bool,
    /// Synthetic data: number of sequences to generate when no dataset is given.
    pub synth_sequences: usize,
    /// Synthetic data: frames per sequence.
    pub synth_frames: usize,
    /// Fraction of sequences held back for validation.
    pub val_fraction: f64,
    /// Augment with stereo-aware horizontal flips.
    pub flip: bool,
    /// Augment with time reversal.
    pub time_reversal: bool,
    /// Smooth both images with a 3×3 box before the photometric error (`losses::Photometric::
    /// pre_smooth`): without it the error on pixel-scale texture rewards flows that avoid the
    /// bilinear warp's blur. **(choice)** Omitted in a file: false (Eq. 3 as printed).
    #[serde(default)]
    pub photometric_pre_smooth: bool,
    /// Order of the residual flow's smoothness prior L_das: `second` (Eq. 7, the paper) or
    /// `first` (GeoNet). **(choice)** Omitted in a file: `second`.
    #[serde(default = "default_smoothness_order")]
    pub smoothness_order: SmoothnessOrder,
    /// Edge guide of L_das's weight `exp(−|∇ᵏ g|)`: `depth-mean` (D / mean D, SPEC §6's
    /// choice), `depth-raw` (metres, Eq. 7 as printed), `inverse-depth` (10/D), `image`
    /// (GeoNet's edge-aware weight) or `none`. **(choice)** Omitted in a file: `depth-mean`.
    #[serde(default = "default_smoothness_guide")]
    pub smoothness_guide: SmoothnessGuide,
    /// Divide L_das at scale `s` by `2^s` (GeoNet). Omitted in a file: true.
    #[serde(default = "default_true")]
    pub smoothness_scale_decay: bool,
    /// Phases 2–3: evaluate the residual flow's photometric term and zero priors of every
    /// scale at full resolution, with the scale's residual upsampled (Monodepth2's
    /// full-resolution multi-scale; `losses::LossConfig::residual_loss_full_resolution`).
    /// **(departure)** Omitted in a file: false (the paper's per-scale losses).
    #[serde(default)]
    pub residual_loss_full_resolution: bool,
    /// Mask of L_tot in phase 2: `rigid` (M^rig, the paper), `total` (M^tot) or `in-image`
    /// (only the out-of-image test). **(choice)** Omitted in a file: `rigid`.
    #[serde(default = "default_phase2_mask")]
    pub phase2_mask: TotalMask,
    /// Mask of L_tot in phase 3, the same choices: `total` (M^tot, the paper) by default.
    /// **(departure when not `total`)** Omitted in a file: `total`.
    #[serde(default = "default_phase3_mask")]
    pub phase3_mask: TotalMask,
    /// How `eval motion` and `infer` estimate each object's 3D motion: `vectors` (Eq. 10, the
    /// paper: D_t and D_{t+1}) or `reprojection` (D_t and the flow only,
    /// [`crate::eval::MotionEstimator`]). Not used in training. **(departure when not
    /// `vectors`)** Omitted in a file: `vectors`.
    #[serde(default)]
    pub motion_estimator: crate::eval::MotionEstimator,
    /// Initialise ResFlowNet's four flow heads at zero (weights and bias), so training starts
    /// from F^res = 0 = the rigid flow, instead of PyTorch's default (a residual of several
    /// pixels at the first step). **(choice)** Omitted in a file: false.
    #[serde(default)]
    pub resflownet_zero_init: bool,
    /// Feed ResFlowNet its rigid-flow channels in units of 0.1·width/height (the heads'
    /// own units, ±1 for ±10 % of the image) and its rigid error ×10, so that the cue of where
    /// the rigid flow fails is not ~100× weaker than the flow. **(choice)** Omitted: false.
    #[serde(default)]
    pub resflownet_input_norm: bool,
    /// ResFlowNet's finer flow heads refine the coarser prediction upsampled
    /// (`p_s = head_s + up(p_{s+1})`) instead of predicting their scale's flow on their own.
    /// **(choice)** Omitted in a file: false.
    #[serde(default)]
    pub resflownet_coarse_to_fine: bool,
    /// Radius `r` of the local cost volume appended to ResFlowNet's input (`(2r+1)²` more
    /// channels: how well `I_t` matches `Î^rig_t` shifted by each displacement, see
    /// `geometry::local_cost_volume`); 0 = off, the paper's 12 channels. **(choice)**
    /// Omitted in a file: 0.
    #[serde(default)]
    pub resflownet_cost_radius: usize,
    /// Weight `λ_sp` of a sparsity prior on the residual flow in phases 2 and 3
    /// (`losses::residual_sparsity`, the normalised `L_{1/2}` of Li et al. 2020, at every
    /// scale): pulls the small, diffuse residual the smoothness spreads over the static scene
    /// to zero. 0 = the paper's objective. **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub residual_sparsity: f64,
    /// Weight `λ_uo` of a zero prior on the residual flow where the photometric loss does not
    /// see it (`losses::unobserved_residual`: `mean (1 − M)·|R|`, `M` the mask of `L_tot`) in
    /// phases 2 and 3: out-of-view and occluded pixels keep the rigid flow instead of whatever
    /// the network drifts to. 0 = the paper's objective. **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub residual_unobserved_prior: f64,
    /// Where that prior applies: `loss` (every pixel `L_tot`'s mask leaves out) or
    /// `out-of-view` (only where the rigid flow leaves the image; `losses::UnobservedMask`).
    /// **(choice)** Omitted in a file: `loss`.
    #[serde(default)]
    pub residual_unobserved_mask: crate::losses::UnobservedMask,
    /// Weight of a zero prior on the residual of the pixels inside the view that `L_tot`'s
    /// mask rejects (`losses::LossConfig::residual_occluded_prior`; phases 2–3; per phase in
    /// the phase sections). 0 = off, the paper. **(choice)** Omitted in a file: 0.
    #[serde(default)]
    pub residual_occluded_prior: f64,
    /// Level of that cost volume: the images are matched at `1/2^level` of the training
    /// resolution, so the window spans `±radius·2^level` pixels. Omitted in a file: 1.
    #[serde(default = "default_cost_level")]
    pub resflownet_cost_level: usize,
    /// Use the ground-truth camera motion instead of PoseNet in phases 2 and validation (an
    /// experiment switch that isolates ResFlowNet, beside `use_gt_depth`; needs a source with
    /// poses). Omitted in a file: false.
    #[serde(default)]
    pub use_gt_pose: bool,
    /// Synthetic data: how the generated rig drives, `constant` (one speed per scene, the
    /// original generator) or `varied` (speeds changing within a drive, with stops and a
    /// wandering heading: `data::synth::SpeedProfile`). Applies to the in-memory synthetic
    /// pairs (no `--data`). Omitted in a file: `constant`.
    #[serde(default)]
    pub synth_speed_profile: crate::data::synth::SpeedProfile,
    /// Training pairs are `(t, t+k)` with `k` drawn uniformly from `1..=frame_skip_max` per
    /// sample and epoch (`data::loader::LoaderConfig::frame_skip_max`; at most 16); the
    /// ground-truth motion, disparity and (synthetic) flow are those of the span. 1 =
    /// consecutive frames. The validation loader always uses consecutive frames. Omitted in a
    /// file: 1.
    #[serde(default = "crate::data::loader::default_frame_skip_max")]
    pub frame_skip_max: usize,
    /// Phase 1: PoseNet alone, Λ1 = {0.2, 0, 0}.
    pub phase1: PhaseConfig,
    /// Phase 2: ResFlowNet with PoseNet frozen, Λ2 = {0, 1.0, 0.2}, L_tot masked by M^rig.
    pub phase2: PhaseConfig,
    /// Phase 3: both, Λ3 = {0.1, 1.0, 0.2}, L_tot masked by M^tot.
    pub phase3: PhaseConfig,
}

impl TrainConfig {
    /// The paper's schedule at 832×256 (for users with time).
    pub fn paper() -> Self {
        TrainConfig {
            preset: "paper".into(),
            seed: 0,
            width: 832,
            height: 256,
            batch_size: 4,
            num_scales: 4,
            lr_halve_every: 30,
            beta1: 0.9,
            beta2: 0.999,
            alpha: 0.7,
            gamma1: 0.01,
            gamma2: 0.5,
            mask_out_of_image: true,
            detach_input: false,
            use_gt_depth: false,
            posenet_preset: "full".into(),
            posenet_output_scale: 0.01,
            posenet_input_centering: false,
            posenet_antisymmetric: false,
            posenet_coord_channels: false,
            posenet_init: PoseNetInit::Xavier,
            posenet_leaky_slope: 0.0,
            posenet_group_norm: 0,
            posenet_cost_radius: 0,
            posenet_cost_level: 1,
            posenet_cost_at_level: false,
            checkpoint_metric: CheckpointMetric::Epe,
            pose_refine_iterations: 0,
            pose_refine_max_depth: 0.0,
            pose_distill: 0.0,
            pose_supervision: 0.0,
            pose_replay_steps: 0,
            pose_replay_capacity: 512,
            pose_replay_reverse: false,
            pose_replay_batch: 0,
            pose_rotation_weight: 10.0,
            phase3_train_posenet: true,
            pose_replay_frozen: false,
            pose_refine_from: PoseRefineFrom::Posenet,
            resflownet_preset: "full".into(),
            always_project: true,
            stereo_preset: "full".into(),
            stereo_maxdisp: 0,
            stereo_refinement: StereoRefinement::None,
            stereo_epochs: 300,
            stereo_max_steps: 0,
            stereo_lr: 1e-3,
            stereo_cache_mb: crate::train::depth_cache::DEFAULT_STEREO_CACHE_MB,
            pose_cache: true,
            synth_sequences: 20,
            synth_frames: 100,
            val_fraction: 0.1,
            flip: true,
            time_reversal: true,
            photometric_pre_smooth: false,
            smoothness_order: SmoothnessOrder::Second,
            smoothness_guide: SmoothnessGuide::DepthMean,
            smoothness_scale_decay: true,
            residual_loss_full_resolution: false,
            phase2_mask: TotalMask::Rigid,
            phase3_mask: TotalMask::Total,
            motion_estimator: crate::eval::MotionEstimator::Vectors,
            resflownet_zero_init: false,
            resflownet_input_norm: false,
            resflownet_coarse_to_fine: false,
            resflownet_cost_radius: 0,
            residual_sparsity: 0.0,
            residual_unobserved_prior: 0.0,
            residual_unobserved_mask: crate::losses::UnobservedMask::Loss,
            residual_occluded_prior: 0.0,
            resflownet_cost_level: 1,
            use_gt_pose: false,
            synth_speed_profile: crate::data::synth::SpeedProfile::Constant,
            frame_skip_max: 1,
            phase1: PhaseConfig {
                lambda: LambdaConfig {
                    rig: 0.2,
                    tot: 0.0,
                    das: 0.0,
                },
                lr: 2e-4,
                epochs: 70,
                max_steps: 0,
                synth_speed_profile: None,
                residual_unobserved_prior: None,
                residual_unobserved_mask: None,
                residual_occluded_prior: None,
            },
            phase2: PhaseConfig {
                lambda: LambdaConfig {
                    rig: 0.0,
                    tot: 1.0,
                    das: 0.2,
                },
                lr: 2e-4,
                epochs: 40,
                max_steps: 0,
                synth_speed_profile: None,
                residual_unobserved_prior: None,
                residual_unobserved_mask: None,
                residual_occluded_prior: None,
            },
            phase3: PhaseConfig {
                lambda: LambdaConfig {
                    rig: 0.1,
                    tot: 1.0,
                    das: 0.2,
                },
                lr: 1e-4,
                epochs: 30,
                max_steps: 0,
                synth_speed_profile: None,
                residual_unobserved_prior: None,
                residual_unobserved_mask: None,
                residual_occluded_prior: None,
            },
        }
    }

    /// 208×64, narrow ResFlowNet, small StereoNet with the stereo refinement: under an hour on
    /// the 2-core development VM (65.4 min measured as one run with 1 000 phase-1 steps, about
    /// 8 min less with the 700 of this preset; README, "The `cpu-small` run").
    pub fn cpu_small() -> Self {
        let mut c = Self::paper();
        c.preset = "cpu-small".into();
        c.posenet_output_scale = 1.0;
        c.width = 208;
        c.height = 64;
        c.resflownet_preset = "small".into();
        c.stereo_preset = "small".into();
        // (departure) StereoNet's refinement after PSMNet at full resolution: at 208×64 the
        // cost volume is 52×16 cells; the cars' disparity error 0.55 → 0.45 px and their 3D
        // speed error 37 → 19 % (README, "Stereo refinement")
        c.stereo_refinement = StereoRefinement::Edge;
        c.stereo_epochs = 20;
        // (choice) a longer stereo pre-training: the cars' 3D motion and the refined camera
        // motion are limited by the depth (README, "The `cpu-small` run")
        c.stereo_max_steps = 1400;
        c.synth_sequences = 8;
        c.synth_frames = 24;
        c.lr_halve_every = 10;
        // (choices, as the demo's and for the same reasons) the 1/8 scale would be 26×8
        // pixels; time-reversed pairs would keep PoseNet at zero motion for this many steps
        c.num_scales = 3;
        c.time_reversal = false;
        c.phase1.lr = 5e-4;
        c.phase1.epochs = 15;
        c.phase2.epochs = 10;
        c.phase3.epochs = 10;
        // (choice) step caps for under an hour on 2 cores with the refinement's and the pose
        // replay's cost (README: the measured minutes per stage; phase 2 at 1 000 steps is the
        // run that measured "One drive per phase"). Phase 1 at 700 steps: its validation flow
        // and refined camera motion are flat from the 225th step (0.0258 m/frame there, 0.0262
        // at 1 000 in `cs10`); only PoseNet's own motion learns on, from the replay. 1 000
        // steps made the run 65.4 min. (500 steps with 16 replay steps, at about the same
        // minutes, taught PoseNet more but its one full run ended phase 2 with the background
        // 1.12 points worse and 0.49 / 0.47 segmentation recall: README, "More PoseNet steps
        // for the same minutes")
        c.phase1.max_steps = 700;
        // (choice) phase 2 at 1 500 steps: at 1 000 its validation outliers on the cars were
        // still falling by 3–5 points an epoch; 500 more steps took the held-out Fl-fg from
        // 0.53× to 0.49× of the rigid flow's and let phase 3 end below phase 2's Fl-all on all
        // four held-out sets, for ~8 more minutes (README, "The `cpu-small` run")
        c.phase2.max_steps = 1500;
        c.phase3.max_steps = 400;
        c.small_scale_residual_flow();
        // (choices) at 208×64 the cars move up to ~12 px: the cost volume at 1/4 (±12 px), and
        // phase 2's and 3's learning rates of the demo (README, "Making the residual flow learn")
        c.resflownet_cost_level = 2;
        c.phase2.lr = 5e-4;
        c.phase3.lr = 2.5e-4;
        // (choice) the unobserved-residual prior only where the rigid flow leaves the image: with
        // `M^rig`'s complement it also held the fast cars' residual at 0 (their rigid flow fails
        // the forward–backward test); held-out Fl-fg after 900 phase-2 steps 40.6 → 33.3 %,
        // Fl-bg 1.87 → 2.09 % (README)
        c.residual_unobserved_mask = crate::losses::UnobservedMask::OutOfView;
        // (choice) L_das at 0.05 in phases 2 and 3 (the paper: 0.2): at 208×64 `probe-loss`
        // finds that the paper's weight prefers F^res = 0 to the true residual (smoothness cost /
        // the cars' photometric gain 1.50; 0.37 at 0.05), and after 900 phase-2 steps the
        // held-out Fl-fg is 33.3 → 22.6 % (README, "The smoothness weight at 208×64")
        c.phase2.lambda.das = 0.05;
        c.phase3.lambda.das = 0.05;
        // (choice) phase 3 keeps phase 1's PoseNet: trained jointly on L_tot it moved the rigid
        // flow's held-out background Fl from 1.87 to 2.47 %, and phase 3's Fl-all above phase
        // 2's; frozen, phase 3 lowers Fl-all 3.54 → 3.40 % (README)
        c.phase3_train_posenet = false;
        // (choice) in phase 3, a zero prior (0.01) on the residual of the pixels inside the view
        // that M^tot rejects — mostly background a car covers or uncovers, onto which the
        // smooth residual spilled the car's flow (of phase 3's extra background outliers, 57 %
        // lay within 4 px of a car): 400 steps from the same phase 2, held-out Fl-all 3.72 →
        // 3.54 % (varied drives 3.63 → 3.43 %), Fl-bg 2.89 → 2.61 % (README, "Phase 3")
        c.phase3.residual_occluded_prior = Some(0.01);
        // (choices) a PoseNet that follows the rig's speed instead of predicting its average:
        // a local cost volume of I_t against I_t+1 (radius 3 at 1/2) as extra input and group
        // norm (4 groups) in its convolutions, trained in phase 1 on drives with stops, braking
        // and accelerating and with the replay also on time-reversed pairs. On held-out varied
        // drives its error per frame 28.8 / 99.2 / 48.1 % → 18.2 / 13.9 / 7.2 % (README, "Why
        // PoseNet predicts a constant")
        c.posenet_group_norm = 4;
        c.posenet_cost_radius = 3;
        c.posenet_cost_level = 1;
        c.pose_replay_reverse = true;
        c.phase1.synth_speed_profile = Some(crate::data::synth::SpeedProfile::Varied);
        // (choice) phases 2 and 3 on constant-speed drives: on the varied ones ResFlowNet
        // learned no residual even with the true camera motion (held-out Fl-fg 53.4 → 53.4 %);
        // on constant ones, from the same phase 1, 44.8 → 19.0 % (README, "One drive per phase")
        c.phase2.synth_speed_profile = Some(crate::data::synth::SpeedProfile::Constant);
        c.phase3.synth_speed_profile = Some(crate::data::synth::SpeedProfile::Constant);
        c
    }

    /// The departures that let ResFlowNet learn the moving cars in a CPU budget (measured in
    /// the README's "Making the residual flow learn"): zero-initialised, coarse-to-fine flow
    /// heads; a local cost volume of `I_t` against `Î^rig_t` (radius 3 at 1/2 resolution) as
    /// extra input channels; a zero prior on the residual where `L_tot`'s mask is 0
    /// (`residual_unobserved_prior = 0.1`); and a thousand generated scenes rather than about a
    /// hundred, so the network learns to match rather than memorise.
    fn small_scale_residual_flow(&mut self) {
        self.small_scale_camera_motion();
        // keep the phase's best by its own objective: EPE-all kept phase 2's first epoch
        self.checkpoint_metric = CheckpointMetric::Loss;
        self.resflownet_zero_init = true;
        self.resflownet_coarse_to_fine = true;
        self.resflownet_cost_radius = 3;
        self.resflownet_cost_level = 1;
        // the residual drifted where the photometric loss does not see it (out of view,
        // occluded): held-out Fl-bg 2.0 → 5.7 % without this prior, 2.1 % with it (README)
        self.residual_unobserved_prior = 0.1;
        self.synth_sequences = 50;
        self.synth_frames = 20;
    }

    /// The departures that get the camera motion right in a CPU budget (README, "Getting the
    /// camera motion right"): PoseNet's output refined by direct photometric alignment with
    /// the stereo depth (5 Gauss–Newton iterations per level), and PoseNet trained towards
    /// that refinement (self-distillation, weight 1, and 8 replay steps per step on the last
    /// 1 024 pairs) beside the paper's `L_rig`.
    fn small_scale_camera_motion(&mut self) {
        self.pose_refine_iterations = 5;
        self.pose_distill = 1.0;
        // PoseNet-only steps towards remembered pairs' refined motion: on held-out
        // constant-speed sequences PoseNet's own error 20 / 2.7 / 21 % → 4.9 / 5.9 / 4.9 %
        // after 800 phase-1 steps of `cpu-small` (README, "the pose replay")
        self.pose_replay_steps = 8;
        self.pose_replay_capacity = 1024;
    }

    /// Minutes on 2 cores: 128×64, small PoseNet, tiny ResFlowNet and StereoNet, few steps
    /// (`resflow demo` trains each stage until its share of the time budget instead).
    pub fn demo() -> Self {
        let mut c = Self::paper();
        c.preset = "demo".into();
        c.posenet_output_scale = 1.0;
        c.width = 128;
        c.height = 64;
        c.batch_size = 2;
        c.posenet_preset = "small".into();
        c.resflownet_preset = "tiny".into();
        c.stereo_preset = "tiny".into();
        c.stereo_epochs = 4;
        c.stereo_max_steps = 150;
        c.synth_sequences = 8;
        c.synth_frames = 16;
        c.val_fraction = 0.25;
        // (choice) At 128×64 the fourth scale is 16×8 pixels, too coarse to warp: its loss
        // pulls the camera motion ~10% short (tests/train_pose_fit.rs measures the bias).
        c.num_scales = 3;
        // (choice) With time reversal half the pairs move backwards, and PoseNet must first
        // learn to tell the two apart from the images; in a few hundred steps it does not,
        // and predicts the average, zero motion. The demo trains on forward pairs only.
        c.time_reversal = false;
        c.lr_halve_every = 1000;
        c.phase1.epochs = 8;
        c.phase1.max_steps = 150;
        c.phase1.lr = 1e-3;
        c.phase2.epochs = 8;
        c.phase2.max_steps = 120;
        c.phase2.lr = 5e-4;
        c.phase3.epochs = 8;
        c.phase3.max_steps = 80;
        c.phase3.lr = 2.5e-4;
        c.small_scale_residual_flow();
        // (choices) the full PoseNet (1.6 M parameters, ~5 ms a pair at this size) and the
        // small ResFlowNet: the fixture-size `tiny` networks did not learn in 600 steps
        // (README), and 5 % of a thousand scenes are enough to validate on
        c.posenet_preset = "full".into();
        c.resflownet_preset = "small".into();
        c.val_fraction = 0.05;
        c
    }

    /// A preset by name.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        match name {
            "demo" => Ok(Self::demo()),
            "cpu-small" => Ok(Self::cpu_small()),
            "paper" => Ok(Self::paper()),
            other => Err(ConfigError::UnknownPreset(other.into())),
        }
    }

    /// A phase section's override of a top-level key: `pick` of phase `n`'s section for
    /// n = 1..3, `None` otherwise (0 = the stereo pre-training has no section).
    fn phase_override<V>(&self, n: u8, pick: impl Fn(&PhaseConfig) -> Option<V>) -> Option<V> {
        matches!(n, 1..=3).then(|| pick(self.phase(n))).flatten()
    }

    /// The synthetic rig's drive for phase `n` (0 = the stereo pre-training, which has no
    /// phase section): the phase's `synth_speed_profile` if set, else the top-level key.
    pub fn speed_profile(&self, n: u8) -> crate::data::synth::SpeedProfile {
        self.phase_override(n, |p| p.synth_speed_profile)
            .unwrap_or(self.synth_speed_profile)
    }

    /// The weight of the zero prior on the unobserved residual in phase `n`: the phase's
    /// `residual_unobserved_prior` if set, else the top-level key.
    pub fn unobserved_prior(&self, n: u8) -> f64 {
        self.phase_override(n, |p| p.residual_unobserved_prior)
            .unwrap_or(self.residual_unobserved_prior)
    }

    /// The region of that prior in phase `n`: the phase's `residual_unobserved_mask` if set,
    /// else the top-level key.
    pub fn unobserved_mask(&self, n: u8) -> crate::losses::UnobservedMask {
        self.phase_override(n, |p| p.residual_unobserved_mask)
            .unwrap_or(self.residual_unobserved_mask)
    }

    /// The weight of the zero prior on the occluded residual in phase `n`: the phase's
    /// `residual_occluded_prior` if set, else the top-level key.
    pub fn occluded_prior(&self, n: u8) -> f64 {
        self.phase_override(n, |p| p.residual_occluded_prior)
            .unwrap_or(self.residual_occluded_prior)
    }

    /// The phase settings (1, 2 or 3).
    pub fn phase(&self, n: u8) -> &PhaseConfig {
        match n {
            1 => &self.phase1,
            2 => &self.phase2,
            _ => &self.phase3,
        }
    }

    /// Parses TOML text (every key required, unknown keys rejected) and validates it.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let c: TrainConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.into(),
            message: e.to_string(),
        })?;
        c.validate(origin)?;
        Ok(c)
    }

    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a TrainConfig always serialises")
    }

    /// PoseNet's input cost volume, if `posenet_cost_radius > 0`.
    pub fn posenet_cost_volume(&self) -> Option<crate::geometry::CostVolumeConfig> {
        input_cost_volume(self.posenet_cost_radius, self.posenet_cost_level)
    }

    /// ResFlowNet's input cost volume, if `resflownet_cost_radius > 0`.
    pub fn cost_volume(&self) -> Option<crate::geometry::CostVolumeConfig> {
        input_cost_volume(self.resflownet_cost_radius, self.resflownet_cost_level)
    }

    /// Whether `phase` (0–3) trains PoseNet: phase 1, and phase 3 unless
    /// `phase3_train_posenet = false`.
    pub fn trains_posenet(&self, phase: u8) -> bool {
        phase == 1 || (phase == 3 && self.phase3_train_posenet)
    }

    /// Pairs per pose-replay step after a step on `step_batch` pairs: `pose_replay_batch`, or
    /// `step_batch` when it is 0 (the last batch of an epoch may be short).
    pub fn replay_batch(&self, step_batch: usize) -> usize {
        if self.pose_replay_batch == 0 {
            step_batch
        } else {
            self.pose_replay_batch
        }
    }

    /// Whether phase `phase` (0–3) runs the pose replay: `pose_replay_steps > 0` with the
    /// direct refinement on and PoseNet's own motion in use, in the phases that train PoseNet,
    /// and with `pose_replay_frozen` in phases 2 and 3 as well.
    pub fn replays_pose(&self, phase: u8) -> bool {
        self.pose_replay_steps > 0
            && (self.trains_posenet(phase) || (self.pose_replay_frozen && phase >= 2))
            && self.pose_refinement().is_some()
            && !self.use_gt_pose
    }

    /// The direct photometric refinement of PoseNet's motion, if enabled
    /// (`pose_refine_iterations > 0`): that many iterations on each of `num_scales` levels.
    pub fn pose_refinement(&self) -> Option<crate::geometry::DirectAlignConfig> {
        (self.pose_refine_iterations > 0).then_some(crate::geometry::DirectAlignConfig {
            levels: self.num_scales,
            iterations: self.pose_refine_iterations,
            max_depth: if self.pose_refine_max_depth > 0.0 {
                self.pose_refine_max_depth
            } else {
                f64::INFINITY
            },
            ..Default::default()
        })
    }

    /// Checks ranges; the error names the key.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |key: &str, message: &str| {
            Err(ConfigError::Invalid {
                path: origin.into(),
                key: key.into(),
                message: message.into(),
            })
        };
        if self.width < 16 || self.height < 16 {
            return bad("width/height", "must be at least 16 pixels");
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be positive");
        }
        if !(1..=6).contains(&self.num_scales) {
            return bad("num_scales", "must be between 1 and 6");
        }
        if !(0.0..1.0).contains(&self.posenet_leaky_slope) {
            return bad("posenet_leaky_slope", "must be in [0, 1)");
        }
        if !(self.posenet_output_scale > 0.0 && self.posenet_output_scale.is_finite()) {
            return bad("posenet_output_scale", "must be positive");
        }
        if self.residual_sparsity < 0.0 || !self.residual_sparsity.is_finite() {
            return bad("residual_sparsity", "must be a finite number ≥ 0");
        }
        if self.residual_unobserved_prior < 0.0 || !self.residual_unobserved_prior.is_finite() {
            return bad("residual_unobserved_prior", "must be a finite number ≥ 0");
        }
        if self.pose_distill < 0.0 || !self.pose_distill.is_finite() {
            return bad("pose_distill", "must be a finite weight ≥ 0");
        }
        if self.pose_distill > 0.0 && self.pose_refine_iterations == 0 {
            return bad(
                "pose_distill",
                "needs pose_refine_iterations > 0 (the distillation target is the refined pose)",
            );
        }
        if !(1..=crate::data::synth::MAX_PAIR_SKIP).contains(&self.frame_skip_max) {
            return bad(
                "frame_skip_max",
                &format!("must be in 1..={}", crate::data::synth::MAX_PAIR_SKIP),
            );
        }
        if self.stereo_maxdisp % 16 != 0 {
            return bad(
                "stereo_maxdisp",
                "must be a multiple of 16 (0 = the preset's)",
            );
        }
        if !(self.pose_refine_max_depth >= 0.0) {
            return bad("pose_refine_max_depth", "must be ≥ 0 metres (0 = no limit)");
        }
        if self.pose_supervision < 0.0 || !self.pose_supervision.is_finite() {
            return bad("pose_supervision", "must be a finite weight ≥ 0");
        }
        if self.pose_replay_steps > 0 && self.pose_refine_iterations == 0 {
            return bad(
                "pose_replay_steps",
                "needs pose_refine_iterations > 0 (the replay's targets are the refined motion)",
            );
        }
        if self.pose_refine_from != PoseRefineFrom::Posenet && self.pose_refine_iterations == 0 {
            return bad(
                "pose_refine_from",
                "needs pose_refine_iterations > 0 (it chooses where the alignment starts)",
            );
        }
        if self.pose_replay_steps > 0
            && self.pose_replay_capacity < self.replay_batch(self.batch_size)
        {
            return bad(
                "pose_replay_capacity",
                "must hold at least one replay batch",
            );
        }
        if !(self.pose_rotation_weight > 0.0 && self.pose_rotation_weight.is_finite()) {
            return bad(
                "pose_rotation_weight",
                "must be a finite weight > 0 (per radian)",
            );
        }
        if self.resflownet_cost_radius > 6 {
            return bad("resflownet_cost_radius", "must be at most 6 (169 channels)");
        }
        if self.posenet_cost_radius > 6 {
            return bad("posenet_cost_radius", "must be at most 6 (169 channels)");
        }
        if self.posenet_cost_radius > 0 {
            let f = 1usize << self.posenet_cost_level;
            if self.width % f != 0 || self.height % f != 0 {
                return bad(
                    "posenet_cost_level",
                    "width and height must be divisible by 2^level",
                );
            }
            let convs = crate::models::PoseNetConfig::preset(&self.posenet_preset)
                .map_or(usize::MAX, |p| p.channels.len());
            if self.posenet_cost_at_level && self.posenet_cost_level >= convs {
                return bad(
                    "posenet_cost_level",
                    "with posenet_cost_at_level, must be below PoseNet's number of convolutions",
                );
            }
        }
        if self.posenet_group_norm > 0 {
            // an unknown preset name is reported where the networks are built
            let channels = crate::models::PoseNetConfig::preset(&self.posenet_preset)
                .map_or_else(Vec::new, |p| p.channels);
            if channels.iter().any(|c| c % self.posenet_group_norm != 0) {
                return bad(
                    "posenet_group_norm",
                    "must divide every channel count of the PoseNet preset",
                );
            }
        }
        if self.resflownet_cost_radius > 0 {
            let f = 1usize
                << self
                    .resflownet_cost_level
                    .max(self.num_scales.saturating_sub(1));
            if self.width % f != 0 || self.height % f != 0 {
                return bad(
                    "resflownet_cost_level",
                    "width and height must be divisible by 2^level",
                );
            }
        }
        if !(0.0..=1.0).contains(&self.alpha) {
            return bad("alpha", "must be in [0, 1]");
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return bad("val_fraction", "must be in [0, 1)");
        }
        for (key, v) in [
            ("posenet_preset", &self.posenet_preset),
            ("resflownet_preset", &self.resflownet_preset),
            ("stereo_preset", &self.stereo_preset),
        ] {
            if !["full", "small", "tiny"].contains(&v.as_str()) {
                return bad(key, "must be full, small or tiny");
            }
        }
        for (k, p) in [
            ("phase1", &self.phase1),
            ("phase2", &self.phase2),
            ("phase3", &self.phase3),
        ] {
            if !(p.lr > 0.0 && p.lr.is_finite()) {
                return bad(&format!("{k}.lr"), "must be positive");
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_round_trip_through_toml() {
        for name in ["demo", "cpu-small", "paper"] {
            let c = TrainConfig::preset(name).unwrap();
            let back = TrainConfig::from_toml(&c.to_toml(), name).unwrap();
            assert_eq!(c, back);
        }
    }

    #[test]
    fn paper_preset_has_the_papers_lambdas_and_rates() {
        let c = TrainConfig::paper();
        assert_eq!(
            c.phase1.lambda,
            LambdaConfig {
                rig: 0.2,
                tot: 0.0,
                das: 0.0
            }
        );
        assert_eq!(
            c.phase2.lambda,
            LambdaConfig {
                rig: 0.0,
                tot: 1.0,
                das: 0.2
            }
        );
        assert_eq!(
            c.phase3.lambda,
            LambdaConfig {
                rig: 0.1,
                tot: 1.0,
                das: 0.2
            }
        );
        assert_eq!((c.phase1.lr, c.phase2.lr, c.phase3.lr), (2e-4, 2e-4, 1e-4));
        assert_eq!(
            (c.width, c.height, c.batch_size, c.lr_halve_every),
            (832, 256, 4, 30)
        );
    }

    #[test]
    fn paper_preset_keeps_the_papers_method_and_old_files_still_parse() {
        let c = TrainConfig::paper();
        assert_eq!(c.smoothness_order, SmoothnessOrder::Second);
        assert_eq!(c.smoothness_guide, SmoothnessGuide::DepthMean);
        assert!(c.smoothness_scale_decay);
        assert_eq!(c.phase2_mask, TotalMask::Rigid);
        assert!(!c.photometric_pre_smooth);
        assert!(!c.resflownet_zero_init && !c.resflownet_input_norm);
        assert!(!c.resflownet_coarse_to_fine && c.resflownet_cost_radius == 0);
        assert!(!c.use_gt_pose && c.cost_volume().is_none());
        assert!(c.pose_refinement().is_none() && c.pose_distill == 0.0);
        assert!(c.pose_supervision == 0.0 && c.stereo_maxdisp == 0);
        assert_eq!(c.checkpoint_metric, CheckpointMetric::Epe);
        assert!(c.residual_sparsity == 0.0 && c.residual_unobserved_prior == 0.0);
        // the small-scale presets carry the unobserved-residual prior
        for p in [TrainConfig::demo(), TrainConfig::cpu_small()] {
            assert_eq!(
                (p.residual_unobserved_prior, p.residual_sparsity),
                (0.1, 0.0)
            );
            // and the pose replay (the paper has none)
            assert!(p.pose_replay_steps >= 8);
            p.validate("preset").unwrap();
        }
        assert_eq!(c.pose_replay_steps, 0);
        assert!(c.phase3_train_posenet && c.trains_posenet(3) && !c.trains_posenet(2));
        assert_eq!(c.pose_refine_from, PoseRefineFrom::Posenet);
        assert_eq!((c.phase2.lambda.das, c.phase3.lambda.das), (0.2, 0.2));
        let cs = TrainConfig::cpu_small();
        assert_eq!((cs.phase2.lambda.das, cs.phase3.lambda.das), (0.05, 0.05));
        // the paper and the demo keep the SPEC's PoseNet; cpu-small trains the one with a
        // cost volume and group norm on varied drives in phase 1 only
        assert_eq!((cs.posenet_group_norm, cs.posenet_cost_radius), (4, 3));
        assert!(cs.pose_replay_reverse);
        assert_eq!(
            [1, 2, 3].map(|p| cs.speed_profile(p)),
            [
                crate::data::synth::SpeedProfile::Varied,
                crate::data::synth::SpeedProfile::Constant,
                crate::data::synth::SpeedProfile::Constant
            ]
        );
        for p in [&c, &TrainConfig::demo()] {
            assert_eq!((p.posenet_group_norm, p.posenet_cost_radius), (0, 0));
            assert!(!p.posenet_antisymmetric && !p.posenet_coord_channels);
            assert_eq!(p.posenet_leaky_slope, 0.0);
        }
        assert!(!cs.trains_posenet(3) && cs.trains_posenet(1));
        // the stereo refinement is cpu-small's departure; the paper and the demo keep PSMNet
        assert_eq!(cs.stereo_refinement, StereoRefinement::Edge);
        assert_eq!(c.stereo_refinement, StereoRefinement::None);
        assert_eq!(
            TrainConfig::demo().stereo_refinement,
            StereoRefinement::None
        );
        assert_eq!(
            c.residual_unobserved_mask,
            crate::losses::UnobservedMask::Loss
        );
        // a file written before these keys existed reads as the paper's method
        let mut text = String::new();
        for line in c.to_toml().lines() {
            let key = line.split('=').next().unwrap_or("").trim();
            let new = [
                "photometric_pre_smooth",
                "smoothness_order",
                "smoothness_guide",
                "smoothness_scale_decay",
                "residual_loss_full_resolution",
                "phase2_mask",
                "resflownet_zero_init",
                "resflownet_input_norm",
                "resflownet_coarse_to_fine",
                "resflownet_cost_radius",
                "resflownet_cost_level",
                "posenet_input_centering",
                "posenet_antisymmetric",
                "posenet_coord_channels",
                "posenet_init",
                "posenet_leaky_slope",
                "posenet_group_norm",
                "posenet_cost_radius",
                "posenet_cost_level",
                "posenet_cost_at_level",
                "use_gt_pose",
                "checkpoint_metric",
                "pose_refine_iterations",
                "pose_refine_max_depth",
                "stereo_maxdisp",
                "pose_distill",
                "pose_supervision",
                "pose_replay_steps",
                "pose_replay_capacity",
                "pose_replay_reverse",
                "pose_replay_batch",
                "pose_rotation_weight",
                "phase3_train_posenet",
                "pose_replay_frozen",
                "pose_refine_from",
                "residual_sparsity",
                "residual_unobserved_prior",
                "residual_unobserved_mask",
                "stereo_refinement",
            ];
            if !new.contains(&key) {
                text += line;
                text += "\n";
            }
        }
        assert!(!text.contains("phase2_mask"));
        let back = TrainConfig::from_toml(&text, "old.toml").unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn distillation_without_refinement_is_refused_naming_the_key() {
        let mut c = TrainConfig::paper();
        c.pose_distill = 1.0;
        let e = TrainConfig::from_toml(&c.to_toml(), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("pose_distill") && e.contains("pose_refine_iterations"),
            "{e}"
        );
        c.pose_refine_iterations = 5;
        let ok = TrainConfig::from_toml(&c.to_toml(), "x.toml").unwrap();
        assert_eq!(ok.pose_refinement().map(|r| r.iterations), Some(5));
    }

    #[test]
    fn a_cost_volume_joined_below_the_last_convolution_is_refused_naming_the_key() {
        let mut c = TrainConfig::cpu_small();
        c.posenet_cost_at_level = true;
        assert!(TrainConfig::from_toml(&c.to_toml(), "x.toml").is_ok());
        // PoseNet has 7 convolutions: level 7 would join after the last one
        c.posenet_cost_level = 7;
        let e = TrainConfig::from_toml(&c.to_toml(), "x.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("posenet_cost_level") && e.contains("x.toml"),
            "{e}"
        );
    }

    #[test]
    fn a_wrong_enum_value_names_the_key() {
        let text = TrainConfig::demo()
            .to_toml()
            .replace("phase2_mask = \"rigid\"", "phase2_mask = \"rigd\"");
        let e = TrainConfig::from_toml(&text, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("phase2_mask") || e.contains("rigd"), "{e}");
    }

    #[test]
    fn unknown_key_is_an_error_naming_the_key() {
        let text = TrainConfig::demo()
            .to_toml()
            .replace("seed = 0", "seed = 0\nsede = 3");
        let e = TrainConfig::from_toml(&text, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("sede"), "{e}");
        assert!(e.contains("x.toml"), "{e}");
    }

    #[test]
    fn wrong_type_is_an_error_naming_the_key() {
        let text = TrainConfig::demo()
            .to_toml()
            .replace("batch_size = 2", "batch_size = \"two\"");
        let e = TrainConfig::from_toml(&text, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("batch_size"), "{e}");
    }

    #[test]
    fn out_of_range_value_names_the_key() {
        let text = TrainConfig::demo()
            .to_toml()
            .replace("alpha = 0.7", "alpha = 1.5");
        let e = TrainConfig::from_toml(&text, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("alpha"), "{e}");
    }
}
