//! The three training phases of the paper (SPEC §7) and stereo pre-training, with validation,
//! checkpoints, resume, logging and guards.
//!
//! | phase | trains | Λ = {λ_rig, λ_tot, λ_das} | L_tot masked by |
//! |---|---|---|---|
//! | 1 | PoseNet | {0.2, 0, 0} | — |
//! | 2 | ResFlowNet (PoseNet frozen) | {0, 1.0, 0.2} | M^rig |
//! | 3 | PoseNet + ResFlowNet | {0.1, 1.0, 0.2} | M^tot |
//!
//! The stereo network is frozen in all three. A step is addressed by `(epoch, batch)`; the
//! loader's batches are a pure function of `(seed, epoch, batch)`, and a checkpoint holds the
//! weights, BatchNorm statistics, Adam's state and the step counter, so `--resume` continues
//! bit for bit.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use super::config::{CheckpointMetric, PoseRefineFrom, TrainConfig};
use super::guard::{self, RunError};
use super::log::{MetricsLog, PhaseProgress};
use super::pose_cache::PairInputs;
use super::pose_replay::PoseReplay;
use crate::data::loader::{Batch, BatchTensors, Loader};
use crate::eval::flow::{FlowAccumulator, FlowEvalConfig, FlowView};
use crate::geometry::{DEFAULT_MAX_DEPTH, MaskConfig, disparity_to_depth};
use crate::losses::{
    FramePair, Lambda, LossConfig, Photometric, Smoothness, multi_scale_loss, resflownet_input,
};
use crate::models::system::ResidualFlowSystem;
use crate::nn::{Adam, AdamConfig, Module, Optimizer, StepLr, load_checkpoint, save_checkpoint};
use crate::tensor::{Tensor, no_grad};

/// The training phases: 0 is stereo pre-training.
pub type Phase = u8;

/// Options of one run of a phase that are not part of the configuration.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Continue from the phase's last checkpoint.
    pub resume: bool,
    /// Hide the progress bar.
    pub quiet: bool,
    /// Stop (with a checkpoint) when this instant passes.
    pub deadline: Option<Instant>,
    /// With a `deadline`: train until it, whatever the configuration's epochs and step cap
    /// (the demo's budget); the progress bar then measures time.
    pub until_deadline: bool,
    /// Override of the phase's step cap (0 = use the configuration's).
    pub max_steps: usize,
    /// Skip validation (tests).
    pub no_validation: bool,
    /// Fault injection for testing the guards: the step (0-based) whose input image gets a
    /// NaN.
    pub inject_nan_at_step: Option<usize>,
}

/// How a phase ended.
#[derive(Clone, Debug, Serialize)]
pub struct PhaseReport {
    /// Which phase.
    pub phase: Phase,
    /// Optimiser steps done in total (including before a resume).
    pub steps: usize,
    /// Mean loss over the first and the last tenth of the steps run now.
    pub first_loss: f64,
    /// See `first_loss`.
    pub last_loss: f64,
    /// Loss per step run now.
    pub losses: Vec<f64>,
    /// Validation metrics after the last epoch, if validated.
    pub validation: Option<Validation>,
    /// Wall time of this run, seconds.
    pub seconds: f64,
    /// Stopped by Ctrl-C or the deadline before the planned end.
    pub interrupted: bool,
    /// The phase's latest checkpoint.
    pub checkpoint: PathBuf,
    /// `--resume` found the phase already finished (its step count reached the plan): nothing
    /// was trained or written.
    pub already_finished: bool,
}

/// Validation numbers (flow against the ground truth the loader provides; pose against the
/// generator's camera motion when it is known).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Validation {
    /// End-point error of the total flow (rigid flow in phase 1), KITTI-pooled, px.
    pub epe: f64,
    /// Fl (EPE > 3 px and > 5%), KITTI-pooled, percent.
    pub fl: f64,
    /// EPE of the rigid flow alone, px.
    pub epe_rigid: f64,
    /// Fl of the validated flow (as `fl`) on the moving objects (`obj_map > 0`) and on the
    /// static scene, where the source has object maps (the generator, KITTI scene flow):
    /// the residual flow's whole job is the first number.
    pub fl_fg: Option<f64>,
    /// Fl on the static scene, as `fl_fg`.
    pub fl_bg: Option<f64>,
    /// Fl of the rigid flow alone on the moving objects: phase 2's `fl_fg` against this is
    /// what the residual flow adds.
    pub fl_fg_rigid: Option<f64>,
    /// Validation loss (the phase's objective).
    pub loss: f64,
    /// Disparity EPE of the stereo network against ground truth, px (phase 0).
    pub disp_epe: f64,
    /// Camera motion error, mean over samples of `‖T_pred − T_gt‖` in metres per frame,
    /// where the source has ground-truth motion (phases 1–3; `None` otherwise).
    pub pose_t_err: Option<f64>,
    /// Mean rotation error `angle(R_gtᵀ·R_pred)` in degrees per frame, as `pose_t_err`.
    pub pose_r_err_deg: Option<f64>,
    /// Per held-out sequence (the loader's `group`), the least-squares scale
    /// `s* = Σ t_gt·t_pred / Σ ‖t_pred‖²` that would align PoseNet's translations with the
    /// truth ([`crate::eval::motion_scale`]): 1 is metric, > 1 too slow, < 1 too fast. A
    /// network that learned one average speed shows a spread around 1 across sequences.
    /// Empty where the source has no ground-truth motion.
    pub pose_scale_per_sequence: BTreeMap<String, f64>,
}

/// One JSONL record per step.
#[derive(Serialize)]
struct StepRecord<'a> {
    phase: Phase,
    epoch: usize,
    step: usize,
    lr: f64,
    loss: f64,
    terms: &'a [(String, f64)],
    seconds: f64,
}

/// Where a phase keeps its files inside the run folder.
pub fn phase_dir(run: &Path, phase: Phase) -> PathBuf {
    if phase == 0 {
        run.join("stereo")
    } else {
        run.join(format!("phase{phase}"))
    }
}

/// The latest checkpoint of a phase.
pub fn latest_checkpoint(run: &Path, phase: Phase) -> PathBuf {
    phase_dir(run, phase).join("latest.safetensors")
}

/// The best-by-validation checkpoint of a phase.
pub fn best_checkpoint(run: &Path, phase: Phase) -> PathBuf {
    phase_dir(run, phase).join("best.safetensors")
}

/// The loss settings of a phase from the configuration.
pub fn loss_config(cfg: &TrainConfig, phase: Phase) -> LossConfig {
    let p = cfg.phase(phase);
    LossConfig {
        lambda: Lambda {
            rig: p.lambda.rig,
            tot: p.lambda.tot,
            das: p.lambda.das,
        },
        total_mask: if phase == 3 {
            cfg.phase3_mask
        } else {
            cfg.phase2_mask
        },
        smoothness_scale_decay: cfg.smoothness_scale_decay,
        residual_loss_full_resolution: cfg.residual_loss_full_resolution,
        // the residual priors act only where there are residual flows (phases 2 and 3)
        residual_sparsity: cfg.residual_sparsity,
        residual_unobserved_prior: cfg.unobserved_prior(phase),
        residual_unobserved_mask: cfg.unobserved_mask(phase),
        residual_occluded_prior: cfg.occluded_prior(phase),
        input_cost_volume: cfg.cost_volume(),
        num_scales: cfg.num_scales,
        mask: MaskConfig {
            gamma1: cfg.gamma1,
            gamma2: cfg.gamma2,
            out_of_image: cfg.mask_out_of_image,
        },
        ..LossConfig::phase3()
    }
}

/// The smoothness prior of the configuration (`smoothness_order`, `smoothness_guide`).
pub fn smoothness(cfg: &TrainConfig) -> Smoothness {
    Smoothness {
        order: cfg.smoothness_order,
        guide: cfg.smoothness_guide,
    }
}

/// The camera motion of a step, `(N,6)`, and PoseNet's own output when PoseNet ran with a
/// gradient:
/// - with `use_gt_pose`, the batch's true motion (a constant; no PoseNet output);
/// - with `frozen` (PoseNet is not trained in this phase), [`posenet_motion`] of each pair
///   alone, a constant, through the calling thread's [`super::pose_cache`] when the
///   configuration's `pose_cache` is on (the same values either way; no PoseNet output);
/// - otherwise PoseNet on `cat(I_t, I_{t+1})`; with `pose_refine_iterations > 0` the motion
///   is then the direct photometric alignment started from it
///   ([`crate::geometry::direct_align`](fn@crate::geometry::direct_align) on `depth_t`), entering as
///   `refined + (PoseNet − sg(PoseNet))`: its value is the refined pose and PoseNet still
///   receives every gradient the losses send to the pose (straight-through).
pub fn batch_pose(
    sys: &mut ResidualFlowSystem,
    t: &BatchTensors,
    depth: (&Tensor<f32>, &Tensor<f32>),
    cfg: &TrainConfig,
    frozen: bool,
) -> (Tensor<f32>, Option<Tensor<f32>>) {
    if cfg.use_gt_pose {
        let gt = t
            .pose
            .clone()
            .expect("use_gt_pose: the loader gave no ground-truth camera motion");
        return (gt, None);
    }
    let pairs = PairInputs {
        left_t: &t.left_t,
        left_t1: &t.left_t1,
        depth_t: depth.0,
        depth_t1: depth.1,
        k: &t.k,
    };
    if frozen {
        let mut one = |sys: &mut ResidualFlowSystem, p: &PairInputs<'_>| {
            let (net, refined) = posenet_motion(sys, p, cfg);
            let v = refined.unwrap_or(net).to_vec();
            [v[0], v[1], v[2], v[3], v[4], v[5]]
        };
        let pose =
            no_grad(|| super::pose_cache::frozen_poses(sys, &pairs, cfg, cfg.pose_cache, &mut one));
        return (pose, None);
    }
    match posenet_motion(sys, &pairs, cfg) {
        // value exactly `refined`, gradient that of PoseNet's output (straight-through)
        (net, Some(refined)) => (refined.add(&net.sub(&net.detach())), Some(net)),
        (net, None) => (net.clone(), Some(net)),
    }
}

/// PoseNet's motion of a batch of pairs, `(N,6)`, and with `pose_refine_iterations > 0` its
/// refinement by direct photometric alignment on `D_t` (started from PoseNet, or from the
/// better of PoseNet and the stereo-PnP pose per pair, `pose_refine_from`), `(N,6)`.
pub fn posenet_motion(
    sys: &mut ResidualFlowSystem,
    p: &PairInputs<'_>,
    cfg: &TrainConfig,
) -> (Tensor<f32>, Option<Tensor<f32>>) {
    let net = sys.posenet.forward(&Tensor::cat(&[p.left_t, p.left_t1], 1));
    let refined = cfg.pose_refinement().map(|rc| match cfg.pose_refine_from {
        PoseRefineFrom::Posenet => {
            crate::geometry::direct_align(p.left_t, p.left_t1, p.depth_t, p.k, &net, &rc).pose
        }
        PoseRefineFrom::PosenetAndStereoPnp => {
            let pnp = super::pnp_start::stereo_pnp_poses(
                p.left_t, p.left_t1, p.depth_t, p.depth_t1, p.k, cfg.seed,
            );
            better_of_two_starts(p, &net, &pnp, &rc)
        }
    });
    (net, refined)
}

/// Per sample, the direct alignment of lower final cost: started from PoseNet's `net`
/// (`(N,6)`) or from the stereo-PnP pose where that fit succeeded. Both alignments run as one
/// batch of `2N` (each sample's alignment is independent of the others'; one call costs far
/// less than two at these sizes).
fn better_of_two_starts(
    p: &PairInputs<'_>,
    net: &Tensor<f32>,
    pnp: &[Option<[f32; 6]>],
    rc: &crate::geometry::DirectAlignConfig,
) -> Tensor<f32> {
    if pnp.iter().all(Option::is_none) {
        return crate::geometry::direct_align(p.left_t, p.left_t1, p.depth_t, p.k, net, rc).pose;
    }
    let n = net.shape()[0];
    let mut start = net.to_vec();
    start.extend_from_within(..);
    for (i, q) in pnp.iter().enumerate() {
        if let Some(q) = q {
            start[6 * (n + i)..6 * (n + i) + 6].copy_from_slice(q);
        }
    }
    let twice = |x: &Tensor<f32>| Tensor::cat(&[x, x], 0);
    let both = crate::geometry::direct_align(
        &twice(p.left_t),
        &twice(p.left_t1),
        &twice(p.depth_t),
        &twice(p.k),
        &Tensor::from_vec(start, &[2 * n, 6]),
        rc,
    );
    let all = both.pose.to_vec();
    let mut out = all[..6 * n].to_vec();
    for (i, q) in pnp.iter().enumerate() {
        if q.is_some() && both.cost_final[n + i] < both.cost_final[i] {
            out[6 * i..6 * i + 6].copy_from_slice(&all[6 * (n + i)..6 * (n + i) + 6]);
        }
    }
    Tensor::from_vec(out, net.shape())
}

/// The photometric error of the configuration (Eq. 3 with α).
pub fn photometric(cfg: &TrainConfig) -> Photometric {
    Photometric {
        alpha: cfg.alpha,
        pre_smooth: cfg.photometric_pre_smooth,
        ..Photometric::default()
    }
}

/// `B·fx` per sample of a batch (pixels·metres), for depth ↔ disparity.
pub fn focal_baseline(b: &Batch) -> Vec<f64> {
    (0..b.batch_size)
        .map(|i| b.baseline[i] as f64 * b.k[9 * i] as f64)
        .collect()
}

/// Depths `(D_t, D_{t+1})` for a batch: from the frozen stereo network, or from ground-truth
/// disparity when the configuration says so. The stereo network runs on each frame alone,
/// through the calling thread's cache of its depths (`stereo_cache_mb`; exact, keyed on the
/// images and the weights, [`super::depth_cache`]).
pub fn batch_depths(
    sys: &mut ResidualFlowSystem,
    b: &Batch,
    t: &BatchTensors,
    cfg: &TrainConfig,
) -> (Tensor<f32>, Tensor<f32>) {
    if cfg.use_gt_depth {
        let shape = [b.batch_size, 1, b.height, b.width];
        let (d0, d1) = match (&b.disp, &b.disp_t1) {
            (Some(d0), Some(d1)) => (d0.clone(), d1.clone()),
            _ => panic!("use_gt_depth: the loader gave no ground-truth disparity for t and t+1"),
        };
        let d0 = Tensor::from_vec(d0, &shape);
        let d1 = Tensor::from_vec(d1, &shape);
        (
            disparity_to_depth(&d0, &focal_baseline(b), DEFAULT_MAX_DEPTH),
            disparity_to_depth(&d1, &focal_baseline(b), DEFAULT_MAX_DEPTH),
        )
    } else {
        let fb = focal_baseline(b);
        super::depth_cache::stereo_depths(sys, t, &fb, cfg.stereo_cache_mb)
    }
}

/// Freezes and unfreezes the networks for `phase` (PoseNet by [`TrainConfig::trains_posenet`]),
/// sets train/eval modes, and sets
/// `sys.use_residual` to what the phase trains: from phase 2 on, the system's flow (and so
/// validation and the best checkpoint) is the total flow `F^rig + F^res`. (Loading phase 1's
/// checkpoint to start phase 2 clears `use_residual`; without this, phase 2 validated the
/// rigid flow alone and kept its first epoch as "best".)
pub fn set_trainable(sys: &mut ResidualFlowSystem, phase: Phase, cfg: &TrainConfig) {
    if phase > 0 {
        sys.use_residual = phase >= 2;
    }
    let pose = cfg.trains_posenet(phase);
    sys.stereo.set_requires_grad(phase == 0);
    sys.posenet.set_requires_grad(pose);
    sys.resflownet.set_requires_grad(phase == 2 || phase == 3);
    sys.stereo.set_training(phase == 0);
    sys.posenet.set_training(pose);
    sys.resflownet.set_training(phase == 2 || phase == 3);
}

/// The objective of one step of phase 1–3 on a batch, with the graph recorded (the loss and
/// its named terms per scale).
pub fn phase_objective(
    sys: &mut ResidualFlowSystem,
    phase: Phase,
    t: &BatchTensors,
    depth: (&Tensor<f32>, &Tensor<f32>),
    cfg: &TrainConfig,
) -> (Tensor<f32>, Vec<(String, f64)>) {
    let o = phase_objective_parts(sys, phase, t, depth, cfg);
    (o.loss, o.terms)
}

/// What [`phase_objective_parts`] computes on the way to the loss: [`validate`] takes its
/// flows and camera motion from them instead of running PoseNet and the rigid stage again.
pub struct PhaseParts {
    /// The loss, with the graph recorded.
    pub loss: Tensor<f32>,
    /// Its named terms per scale.
    pub terms: Vec<(String, f64)>,
    /// The camera motion the losses used, `(N,6)` ([`batch_pose`]).
    pub pose: Tensor<f32>,
    /// The scale-0 rigid stage, ResFlowNet's input (phases 2 and 3).
    pub stage: Option<crate::losses::RigidStage<f32>>,
    /// ResFlowNet's residual flows per scale, `(2N,2,H/2^s,W/2^s)`, forward rows first
    /// (phases 2 and 3).
    pub residual: Option<Vec<Tensor<f32>>>,
}

/// [`phase_objective`] with what it computed on the way ([`PhaseParts`]).
pub fn phase_objective_parts(
    sys: &mut ResidualFlowSystem,
    phase: Phase,
    t: &BatchTensors,
    depth: (&Tensor<f32>, &Tensor<f32>),
    cfg: &TrainConfig,
) -> PhaseParts {
    let lc = loss_config(cfg, phase);
    let photo = photometric(cfg);
    let smooth = smoothness(cfg);
    let (pose, net) = batch_pose(sys, t, depth, cfg, !cfg.trains_posenet(phase));
    let pair = FramePair {
        tgt: &t.left_t,
        src: &t.left_t1,
        depth_t: depth.0,
        depth_s: depth.1,
        pose: &pose,
        k: &t.k,
    };
    let (stage, res) = if phase == 1 {
        (None, None)
    } else {
        let stage = resflownet_input(&pair, &photo, &lc, cfg.detach_input || phase == 2);
        let res = sys.resflownet.forward(&stage.input);
        (Some(stage), Some(res))
    };
    let out = multi_scale_loss(&pair, res.as_deref(), stage.as_ref(), &lc, &photo, &smooth);
    let mut terms = out.values();
    let mut loss = out.loss;
    let trains_pose = cfg.trains_posenet(phase);
    if let (true, Some(net)) = (trains_pose, &net) {
        // the two pose terms: self-distillation towards the refined pose (no labels) and the
        // supervised experiment switch (ground truth)
        if cfg.pose_distill > 0.0 {
            let d = net
                .sub(&pose.detach())
                .mul(&pose_term_weights(net.shape()[0], cfg.pose_rotation_weight))
                .abs()
                .mean();
            terms.push(("pose_distill".into(), d.item() as f64));
            loss = loss.add(&d.mul_scalar(cfg.pose_distill));
        }
        if cfg.pose_supervision > 0.0 {
            let gt = t
                .pose
                .as_ref()
                .expect("pose_supervision: the loader gave no ground-truth camera motion");
            let d = net
                .sub(gt)
                .mul(&pose_term_weights(net.shape()[0], cfg.pose_rotation_weight))
                .abs()
                .mean();
            terms.push(("pose_supervised".into(), d.item() as f64));
            loss = loss.add(&d.mul_scalar(cfg.pose_supervision));
        }
    }
    PhaseParts {
        loss,
        terms,
        pose,
        stage,
        residual: res,
    }
}

/// `steps` PoseNet-only Adam steps, each on `n` pairs drawn from the replay buffer, on
/// `|PoseNet − target|₁` with the pose terms' weights ([`pose_term_weights`]); returns the
/// mean of their losses. Only PoseNet receives gradients (the other networks' parameters have
/// none, so Adam leaves them and their moments untouched).
fn replay_steps(
    sys: &mut ResidualFlowSystem,
    adam: &mut Adam<f32>,
    replay: &mut PoseReplay,
    steps: usize,
    n: usize,
    rotation_weight: f64,
) -> f64 {
    let mut sum = 0.0;
    for _ in 0..steps {
        let (x, target) = replay.sample(n);
        adam.zero_grad(sys);
        let net = sys.posenet.forward(&x);
        let d = net
            .sub(&target)
            .mul(&pose_term_weights(n, rotation_weight))
            .abs()
            .mean();
        sum += d.item() as f64;
        d.backward();
        adam.step(sys);
    }
    adam.zero_grad(sys);
    sum / steps.max(1) as f64
}

/// Weights of the pose terms' components `[tx, ty, tz, rx, ry, rz]`: 1 per metre,
/// `rotation` per radian (`pose_rotation_weight`; at 10, 0.1° weighs as 1.7 cm, so the
/// rotation is not left to drift), `(N,6)`.
fn pose_term_weights(n: usize, rotation: f64) -> Tensor<f32> {
    let r = rotation as f32;
    let w: Vec<f32> = (0..n).flat_map(|_| [1.0, 1.0, 1.0, r, r, r]).collect();
    Tensor::from_vec(w, &[n, 6])
}

fn first_non_finite_grad(module: &mut dyn Module<f32>) -> Option<(String, f64)> {
    let mut bad = None;
    module.visit_params(&mut |name, p| {
        if bad.is_none()
            && let Some(g) = p.grad()
            && let Some(v) = g.data().iter().find(|v| !v.is_finite())
        {
            bad = Some((name.to_string(), *v as f64));
        }
    });
    bad
}

fn meta(
    cfg: &TrainConfig,
    phase: Phase,
    step: usize,
    epoch: usize,
    batch: usize,
    best: f64,
) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    m.insert("phase".into(), phase.to_string());
    m.insert("step".into(), step.to_string());
    m.insert("epoch".into(), epoch.to_string());
    m.insert("batch".into(), batch.to_string());
    m.insert("seed".into(), cfg.seed.to_string());
    m.insert("best_val_epe".into(), best.to_string());
    m.insert("config".into(), cfg.to_toml());
    m
}

/// Validation of phase `phase` over a loader's epoch 0 (no augmentation is applied by a
/// validation loader).
pub fn validate(
    sys: &mut ResidualFlowSystem,
    phase: Phase,
    val: &Loader,
    cfg: &TrainConfig,
) -> Result<Validation, RunError> {
    let mut acc = FlowAccumulator::new("val flow", FlowEvalConfig::default());
    let mut acc_rig = FlowAccumulator::new("val rigid flow", FlowEvalConfig::default());
    let (mut loss_sum, mut n_batches, mut disp_err, mut disp_n) = (0.0, 0usize, 0.0, 0usize);
    let (mut pose_t_sum, mut pose_r_sum, mut pose_n) = (0.0, 0.0, 0usize);
    type Translations = (Vec<nalgebra::Vector3<f64>>, Vec<nalgebra::Vector3<f64>>);
    let mut per_sequence: BTreeMap<String, Translations> = BTreeMap::new();
    let lc = loss_config(cfg, phase.max(1));
    for bi in 0..val.batches_per_epoch() {
        let b = val.batch(0, bi).map_err(|e| RunError::Io(e.to_string()))?;
        let t = b.to_tensors();
        let (h, w) = (b.height, b.width);
        if phase == 0 {
            let (disp, _) = sys.stereo_depth(&t.left_t, &t.right_t, &focal_baseline(&b));
            if let (Some(gt), Some(valid)) = (&b.disp, &b.disp_valid) {
                for ((p, g), v) in disp.data().iter().zip(gt).zip(valid) {
                    if *v > 0.5 {
                        disp_err += (p - g).abs() as f64;
                        disp_n += 1;
                    }
                }
            }
            continue;
        }
        let (z0, z1) = batch_depths(sys, &b, &t, cfg);
        // One pass: the objective's own camera motion, rigid stage and residual flow give the
        // flows (as `predict_with_pose` computed them, without running PoseNet, the rigid
        // stage and ResFlowNet a second time). With pose refinement the motion is the losses'
        // `refined + (PoseNet − sg(PoseNet))`, whose value is the refined pose.
        let (l, pose, rigid_flow, total_flow) = no_grad(|| {
            sys.posenet.eval();
            sys.resflownet.eval();
            let o = phase_objective_parts(sys, phase, &t, (&z0, &z1), cfg);
            let rigid = match &o.stage {
                Some(s) => s.fwd_flow.clone(),
                None => crate::geometry::rigid_flow_from_transform(
                    &z0,
                    &crate::geometry::RigidTransform::from_pose_vec(&o.pose),
                    &t.k,
                    lc.z_min,
                ),
            };
            let total = match (&o.residual, phase >= 2 && sys.use_residual) {
                (Some(res), true) => rigid.add(&res[0].narrow(0, 0, b.batch_size)),
                _ if phase >= 2 => rigid.add(&Tensor::zeros(rigid.shape())),
                _ => rigid.clone(),
            };
            (o.loss.item() as f64, o.pose, rigid, total)
        });
        loss_sum += l;
        n_batches += 1;
        if let Some(gt) = &b.pose {
            let est = crate::geometry::pose_vecs_to_isometries(&pose);
            for ((e, g), meta) in est.iter().zip(gt).zip(&b.meta) {
                let g = crate::geometry::matrix4_to_isometry(g);
                let seq = per_sequence.entry(meta.group.clone()).or_default();
                seq.0.push(g.translation.vector);
                seq.1.push(e.translation.vector);
                pose_t_sum += (e.translation.vector - g.translation.vector).norm();
                pose_r_sum += (g.rotation.inverse() * e.rotation).angle().to_degrees();
                pose_n += 1;
            }
        }
        if let (Some(gt), Some(valid)) = (&b.flow, &b.flow_valid) {
            let n = h * w;
            for i in 0..b.batch_size {
                let flow = if phase == 1 { &rigid_flow } else { &total_flow };
                let f = &flow.data()[i * 2 * n..(i + 1) * 2 * n];
                let r = &rigid_flow.data()[i * 2 * n..(i + 1) * 2 * n];
                let g = &gt[i * 2 * n..(i + 1) * 2 * n];
                let vm: Vec<bool> = valid[i * n..(i + 1) * n].iter().map(|v| *v > 0.5).collect();
                let obj = b.obj_map.as_ref().map(|o| &o[i * n..(i + 1) * n]);
                let gv = FlowView {
                    width: w,
                    height: h,
                    u: &g[..n],
                    v: &g[n..],
                    valid: Some(&vm),
                };
                acc.add(&FlowView::dense(w, h, &f[..n], &f[n..]), &gv, obj)
                    .map_err(|e| RunError::Io(e.to_string()))?;
                acc_rig
                    .add(&FlowView::dense(w, h, &r[..n], &r[n..]), &gv, obj)
                    .map_err(|e| RunError::Io(e.to_string()))?;
            }
        }
    }
    set_trainable(sys, phase, cfg);
    let m = acc.metrics();
    let mr = acc_rig.metrics();
    // (EPE, Fl) of a region, KITTI-pooled
    let pooled = |r: &Option<crate::eval::stats::RegionMetrics>| {
        r.as_ref()
            .map(|r| (r.kitti_pooled.epe, r.kitti_pooled.outlier_percent))
    };
    let (epe, fl) = pooled(&m.all).unwrap_or((f64::NAN, f64::NAN));
    let (epe_rigid, _) = pooled(&mr.all).unwrap_or((f64::NAN, f64::NAN));
    let fl_of = |r| pooled(r).map(|(_, fl)| fl);
    Ok(Validation {
        epe,
        fl,
        epe_rigid,
        fl_fg: fl_of(&m.foreground),
        fl_bg: fl_of(&m.background),
        fl_fg_rigid: fl_of(&mr.foreground),
        loss: if n_batches > 0 {
            loss_sum / n_batches as f64
        } else {
            0.0
        },
        disp_epe: if disp_n > 0 {
            disp_err / disp_n as f64
        } else {
            0.0
        },
        pose_t_err: (pose_n > 0).then(|| pose_t_sum / pose_n as f64),
        pose_r_err_deg: (pose_n > 0).then(|| pose_r_sum / pose_n as f64),
        pose_scale_per_sequence: per_sequence
            .into_iter()
            .filter_map(|(k, (g, p))| crate::eval::motion_scale(&g, &p).map(|s| (k, s)))
            .collect(),
    })
}

/// `", scale ×0.78–×1.31 over 2 sequences"`: the spread of the per-sequence motion scales of a
/// validation, or nothing when there are none.
fn scale_range(scales: &BTreeMap<String, f64>) -> String {
    let lo = scales.values().copied().fold(f64::INFINITY, f64::min);
    let hi = scales.values().copied().fold(f64::NEG_INFINITY, f64::max);
    match scales.len() {
        0 => String::new(),
        1 => format!(", scale ×{lo:.2}"),
        n => format!(", scale ×{lo:.2}–×{hi:.2} over {n} sequences"),
    }
}

/// Trains phase `phase` (0 = stereo pre-training, 1–3 the paper's phases) of `sys` on `train`,
/// validating on `val` after every epoch. Phase `p > 1` starts from the best checkpoint of
/// phase `p − 1` if the run folder has one (the caller loads it; see [`run_phases`](super::runner::run_phases)).
pub fn run_phase(
    sys: &mut ResidualFlowSystem,
    phase: Phase,
    cfg: &TrainConfig,
    train: &Loader,
    val: Option<&Loader>,
    run: &Path,
    opts: &RunOptions,
) -> Result<PhaseReport, RunError> {
    let io = |e: &dyn std::fmt::Display| RunError::Io(e.to_string());
    let dir = phase_dir(run, phase);
    std::fs::create_dir_all(&dir).map_err(|e| io(&format!("{}: {e}", dir.display())))?;
    let latest = latest_checkpoint(run, phase);
    let (lr0, epochs, cap) = if phase == 0 {
        (cfg.stereo_lr, cfg.stereo_epochs, cfg.stereo_max_steps)
    } else {
        let p = cfg.phase(phase);
        (p.lr, p.epochs, p.max_steps)
    };
    let cap = if opts.max_steps > 0 {
        opts.max_steps
    } else {
        cap
    };
    // until the deadline: as many epochs as it allows (the step cap of the options still holds)
    let (epochs, cap) = if opts.until_deadline && opts.deadline.is_some() {
        (usize::MAX / 2, opts.max_steps)
    } else {
        (epochs, cap)
    };
    let schedule = StepLr::halving(lr0, cfg.lr_halve_every.max(1));
    let mut adam = Adam::<f32>::new(AdamConfig {
        beta1: cfg.beta1,
        beta2: cfg.beta2,
        ..AdamConfig::new(lr0)
    });
    let (mut step, mut start_epoch, mut start_batch, mut best) =
        (0usize, 0usize, 0usize, f64::INFINITY);
    if opts.resume && latest.exists() {
        let m = load_checkpoint(&latest, sys, Some(&mut adam)).map_err(|e| io(&e))?;
        let get = |k: &str| m.get(k).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        step = get("step") as usize;
        start_epoch = get("epoch") as usize;
        start_batch = get("batch") as usize;
        best = m
            .get("best_val_epe")
            .and_then(|v| v.parse().ok())
            .unwrap_or(f64::INFINITY);
    }
    set_trainable(sys, phase, cfg);
    let per_epoch = train.batches_per_epoch();
    let total_steps = {
        let planned = epochs.saturating_mul(per_epoch);
        if cap > 0 { planned.min(cap) } else { planned }
    };
    let mut log = MetricsLog::open(run).map_err(|e| io(&e))?;
    let label = if phase == 0 {
        "stereo".to_string()
    } else {
        format!("phase {phase}")
    };
    let mut bar = match opts.deadline {
        // the demo: the phase runs until its share of the budget is spent
        Some(d) if opts.until_deadline => PhaseProgress::until(
            &label,
            d.saturating_duration_since(Instant::now()).as_secs_f64(),
            opts.quiet,
        ),
        _ => PhaseProgress::new(&label, total_steps, opts.quiet),
    };
    bar.step_to(step);
    if opts.resume && step > 0 && step >= total_steps {
        // a finished phase: resuming it trains nothing and writes nothing
        bar.finish();
        return Ok(PhaseReport {
            phase,
            steps: step,
            first_loss: f64::NAN,
            last_loss: f64::NAN,
            losses: Vec::new(),
            validation: None,
            seconds: 0.0,
            interrupted: false,
            checkpoint: latest,
            already_finished: true,
        });
    }
    // PoseNet-only replay steps towards the refined motion of pairs seen before
    let mut replay = cfg.replays_pose(phase).then(|| {
        PoseReplay::new(
            cfg.pose_replay_capacity,
            cfg.pose_replay_reverse,
            cfg.seed ^ (0x5eed_0000 + u64::from(phase)) ^ step as u64,
        )
    });
    let start = Instant::now();
    let mut losses = Vec::new();
    let mut interrupted = false;
    let mut validation = None;
    let save =
        |sys: &mut ResidualFlowSystem, adam: &Adam<f32>, path: &Path, step, epoch, batch, best| {
            save_checkpoint(
                path,
                sys,
                Some(adam),
                &meta(cfg, phase, step, epoch, batch, best),
            )
            .map_err(|e| io(&e))
        };
    'epochs: for epoch in start_epoch..epochs {
        adam.set_lr(schedule.lr_at(epoch));
        let first = if epoch == start_epoch { start_batch } else { 0 };
        for bi in first..per_epoch {
            if step >= total_steps {
                break 'epochs;
            }
            let mut b = train.batch(epoch as u64, bi).map_err(|e| io(&e))?;
            if opts.inject_nan_at_step == Some(step) {
                b.left_t[0] = f32::NAN;
            }
            let t = b.to_tensors();
            let (loss, terms) = if phase == 0 {
                let gt = b
                    .disp
                    .as_ref()
                    .ok_or_else(|| io(&"stereo pre-training needs ground-truth disparity"))?;
                let valid = b
                    .disp_valid
                    .as_ref()
                    .expect("disparity validity comes with disparity");
                let shape = [b.batch_size, 1, b.height, b.width];
                let gt = Tensor::from_vec(gt.clone(), &shape);
                let valid = Tensor::from_vec(valid.clone(), &shape);
                let preds = sys.stereo.forward(&t.left_t, &t.right_t);
                let (l, parts) = crate::losses::disparity_loss(
                    &preds,
                    &gt,
                    &sys.stereo.config.loss_config(),
                    Some(&valid),
                );
                let terms = parts
                    .iter()
                    .enumerate()
                    .map(|(i, p)| (format!("disp{i}"), p.item() as f64))
                    .collect();
                (l, terms)
            } else {
                let (z0, z1) = batch_depths(sys, &b, &t, cfg);
                let parts = phase_objective_parts(sys, phase, &t, (&z0, &z1), cfg);
                if let Some(r) = replay.as_mut() {
                    r.push(&t.left_t, &t.left_t1, &parts.pose);
                }
                (parts.loss, parts.terms)
            };
            let lv = loss.item() as f64;
            if !lv.is_finite() {
                let bad = terms
                    .iter()
                    .find(|(_, v)| !v.is_finite())
                    .map(|(n, _)| n.clone())
                    .unwrap_or_else(|| "loss".into());
                return Err(RunError::NonFinite {
                    phase,
                    step,
                    what: format!("loss term {bad}"),
                    value: lv,
                    checkpoint: latest.display().to_string(),
                });
            }
            adam.zero_grad(sys);
            loss.backward();
            if let Some((name, v)) = first_non_finite_grad(sys) {
                return Err(RunError::NonFinite {
                    phase,
                    step,
                    what: format!("gradient of {name}"),
                    value: v,
                    checkpoint: latest.display().to_string(),
                });
            }
            adam.step(sys);
            let mut terms = terms;
            if let Some(r) = replay.as_mut() {
                // in a phase whose objective leaves PoseNet frozen (`pose_replay_frozen`), only
                // the replay's own steps see its gradient
                let frozen = !cfg.trains_posenet(phase);
                if frozen {
                    sys.posenet.set_requires_grad(true);
                }
                let mean = replay_steps(
                    sys,
                    &mut adam,
                    r,
                    cfg.pose_replay_steps,
                    cfg.replay_batch(b.batch_size),
                    cfg.pose_rotation_weight,
                );
                if frozen {
                    sys.posenet.set_requires_grad(false);
                }
                if !mean.is_finite() {
                    return Err(RunError::NonFinite {
                        phase,
                        step,
                        what: "loss term pose_replay".into(),
                        value: mean,
                        checkpoint: latest.display().to_string(),
                    });
                }
                terms.push(("pose_replay".into(), mean));
            }
            step += 1;
            losses.push(lv);
            let short: String = format!("loss {lv:.4}");
            bar.step(b.batch_size, &short);
            log.write(&StepRecord {
                phase,
                epoch,
                step,
                lr: adam.lr(),
                loss: lv,
                terms: &terms,
                seconds: start.elapsed().as_secs_f64(),
            })
            .map_err(|e| io(&e))?;
            let (next_epoch, next_batch) = if bi + 1 == per_epoch {
                (epoch + 1, 0)
            } else {
                (epoch, bi + 1)
            };
            let out_of_time = opts.deadline.is_some_and(|d| Instant::now() >= d);
            if guard::interrupted() {
                save(sys, &adam, &latest, step, next_epoch, next_batch, best)?;
                interrupted = true;
                break 'epochs;
            }
            if step >= total_steps || bi + 1 == per_epoch || out_of_time {
                // end of an epoch, of the capped run or of the time budget: validate, keep the
                // best, checkpoint (so a budgeted stage's last weights compete for "best" too)
                if let (Some(val), false) = (val, opts.no_validation) {
                    let v = validate(sys, phase, val, cfg)?;
                    let score = if phase == 0 {
                        v.disp_epe
                    } else {
                        match cfg.checkpoint_metric {
                            CheckpointMetric::Epe => v.epe,
                            CheckpointMetric::Loss => v.loss,
                        }
                    };
                    bar.println(&if phase == 0 {
                        format!("{label} epoch {epoch}: val disparity EPE {:.3} px", v.disp_epe)
                    } else {
                        format!(
                            "{label} epoch {epoch}: val EPE {:.3} px (rigid {:.3}), Fl {:.2}%{}, loss {:.4}{}",
                            v.epe,
                            v.epe_rigid,
                            v.fl,
                            match (v.fl_fg, v.fl_bg, v.fl_fg_rigid) {
                                (Some(fg), Some(bg), Some(fr)) if phase >= 2 => {
                                    format!(" (moving {fg:.2}%, rigid {fr:.2}%; static {bg:.2}%)")
                                }
                                (Some(fg), Some(bg), _) => format!(" (moving {fg:.2}%, static {bg:.2}%)"),
                                _ => String::new(),
                            },
                            v.loss,
                            match (v.pose_t_err, v.pose_r_err_deg) {
                                (Some(t), Some(r)) => format!(", pose error {t:.3} m {r:.3}°"),
                                _ => String::new(),
                            } + &scale_range(&v.pose_scale_per_sequence)
                        )
                    });
                    #[derive(Serialize)]
                    struct ValRecord<'a> {
                        phase: Phase,
                        epoch: usize,
                        step: usize,
                        validation: &'a Validation,
                    }
                    log.write(&ValRecord {
                        phase,
                        epoch,
                        step,
                        validation: &v,
                    })
                    .map_err(|e| io(&e))?;
                    if score < best {
                        best = score;
                        save(
                            sys,
                            &adam,
                            &best_checkpoint(run, phase),
                            step,
                            next_epoch,
                            next_batch,
                            best,
                        )?;
                    }
                    validation = Some(v);
                }
                save(sys, &adam, &latest, step, next_epoch, next_batch, best)?;
                if out_of_time {
                    interrupted = true;
                    break 'epochs;
                }
            }
        }
    }
    bar.finish();
    if !best_checkpoint(run, phase).exists() && latest.exists() {
        std::fs::copy(&latest, best_checkpoint(run, phase)).map_err(|e| io(&e))?;
    }
    let tenth = (losses.len() / 10).max(1);
    let mean = |s: &[f64]| {
        if s.is_empty() {
            f64::NAN
        } else {
            s.iter().sum::<f64>() / s.len() as f64
        }
    };
    // the phase's figure and the run's (pictures only: a failure to draw is not the run's)
    let _ = super::curves::write_curves(run, phase);
    Ok(PhaseReport {
        phase,
        steps: step,
        first_loss: mean(&losses[..tenth.min(losses.len())]),
        last_loss: mean(&losses[losses.len().saturating_sub(tenth)..]),
        losses,
        validation,
        seconds: start.elapsed().as_secs_f64(),
        interrupted,
        checkpoint: latest,
        already_finished: false,
    })
}
