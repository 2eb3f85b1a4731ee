//! The training-step workloads of `resflow bench`:
//!
//! - `phase3_step` (the reference's `bench.py` name): PoseNet + ResFlowNet forward for both
//!   directions, rigid and total warps at 4 scales, the Λ3 losses, backward, and an Adam
//!   step — on random images with a smooth synthetic depth and KITTI-like intrinsics, exactly
//!   as the PyTorch reference builds them (no stereo network);
//! - `phase1_step`, `phase2_step`: one optimiser step of phase 1 / phase 2 as
//!   [`super::phases::run_phase`] runs it, stereo depths included — through a warm depth
//!   cache ([`super::depth_cache`], every frame a hit; in phase 2 the frozen PoseNet's motion
//!   through a warm [`super::pose_cache`] too), and `phase1_step_nocache` /
//!   `phase2_step_nocache` without the caches. [`WORKLOADS_HELP`] (the
//!   text of `resflow bench --help`) says what each row times.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::TrainConfig;
use super::phases::{batch_depths, phase_objective, photometric, set_trainable};
use crate::data::loader::{Batch, Dataset, Loader, LoaderConfig, Source};
use crate::data::synth::SynthConfig;
use crate::losses::{
    DepthAwareSmoothness, FramePair, LossConfig, multi_scale_loss, resflownet_input,
};
use crate::models::bench::{BenchOptions, BenchRow, peak_rss_mb, reset_peak_rss, time_ms};
use crate::models::system::{ResidualFlowSystem, SystemConfig};
use crate::models::{PoseNet, ResFlowNet};
use crate::nn::{Adam, AdamConfig, Join, Module, Optimizer};
use crate::tensor::{Tensor, no_grad};

/// Every workload of `resflow bench`, in the order it runs them: the networks'
/// ([`crate::models::bench::WORKLOADS`]) and then the training steps of this module.
pub fn workload_names() -> Vec<&'static str> {
    let mut names = crate::models::bench::WORKLOADS.to_vec();
    names.extend([
        "phase1_step",
        "phase1_step_nocache",
        "phase2_step",
        "phase2_step_nocache",
        "phase3_step",
        "gemm_1024",
    ]);
    names
}

/// What every workload of `resflow bench` times (its `--help`).
pub const WORKLOADS_HELP: &str = "\
Workloads (batch 4, f32, at 416x128 and 208x64 width x height; --quick: 208x64 only). Each row
is the median and minimum of --iters timed runs after one untimed run, and the peak resident
memory while the workload ran. Networks: PoseNet full (1.59 M parameters), ResFlowNet full
(58.5 M, 12 input channels), StereoNet = PSMNet small() (maxdisp 48), all freshly initialised.

  posenet_fwd          PoseNet forward on (4, 6, H, W), eval mode, no gradient
  posenet_fwd_bwd      zero grads, PoseNet forward (train mode), sum(pose^2), backward
  posenet_cv_gn_fwd_bwd  posenet_fwd_bwd for cpu-small's PoseNet: group norm (4 groups) after
                       every convolution and a local cost volume of I_t against I_t+1 (radius
                       3 at 1/2: 49 more input channels), as each pose replay step runs it (the
                       PyTorch reference's bench.py has no such row)
  posenet_cv1_gn_fwd_bwd  the same with the cost volume joined to the first convolution's
                       features at 1/2 (posenet_cost_at_level) instead of to the input images
  resflownet_fwd       ResFlowNet forward on a random (4, 12, H, W) input, eval, no gradient
  resflownet_fwd_bwd   zero grads, train-mode forward, sum over scales of mean(F_s^2), backward
  stereo_fwd           PSMNet small() forward on a (4, 3, H, W) left/right pair, eval, no grad
  phase3_step          the reference's training step (no stereo network): PoseNet on
                       (4, 6, H, W), rigid stage, ResFlowNet on (8, 12, H, W) (both directions),
                       the phase-3 losses (L_rig, L_tot with M^tot, L_das) at 4 scales,
                       backward, Adam; random images, a smooth synthetic depth
  phase1_step          one phase-1 optimiser step as training runs it (paper configuration, 4
                       scales): the depths D_t, D_t+1 of the batch's 8 frames from the frozen
                       PSMNet small() through a warm depth cache (every frame a hit), PoseNet
                       forward (train mode), L_rig, backward, the non-finite gradient check,
                       Adam on PoseNet; 4 generated stereo pairs (the loader is not timed)
  phase1_step_nocache  phase1_step with stereo_cache_mb = 0: PSMNet small() run on each of the
                       8 frames (batch 1 each, as training computes a frame the cache lacks)
  phase2_step          one phase-2 step as training runs it: depths through the warm cache,
                       the frozen PoseNet's motion through the warm pose cache, rigid stage,
                       ResFlowNet forward (train) on (8, 12, H, W), L_tot masked by M^rig and
                       L_das at 4 scales, backward, the non-finite check, Adam on ResFlowNet
  phase2_step_nocache  phase2_step without either cache: the stereo network on each of the 8
                       frames, PoseNet (eval, no gradient) on each of the 4 pairs
  gemm_1024            one 1024x1024 by 1024x1024 f32 matrix product (faer), the machine's own
                       speed in the same sitting (GFLOP/s = 2147.5 / ms)";

/// KITTI-like pinhole for a `W × H` image (fx ≈ 0.58 W, fy ≈ 1.92 H, centred), `(B,3,3)` —
/// the reference's `make_intrinsics`.
pub fn make_intrinsics(b: usize, w: usize, h: usize) -> Tensor<f32> {
    let mut k = Vec::with_capacity(9 * b);
    for _ in 0..b {
        k.extend_from_slice(&[
            0.58 * w as f32,
            0.0,
            0.5 * (w as f32 - 1.0),
            0.0,
            1.92 * h as f32,
            0.5 * (h as f32 - 1.0),
            0.0,
            0.0,
            1.0,
        ]);
    }
    Tensor::from_vec(k, &[b, 3, 3])
}

/// A smooth positive depth in roughly [3, 60] m: far at the top, near at the bottom, times
/// bilinearly upsampled random blobs (the reference's `synthetic_depth`), `(B,1,H,W)`.
pub fn synthetic_depth(b: usize, h: usize, w: usize, rng: &mut ChaCha8Rng) -> Tensor<f32> {
    let (bh, bw) = ((h / 16).max(2), (w / 16).max(2));
    let blobs =
        Tensor::<f32>::rand_uniform(&[b, 1, bh, bw], 0.0, 1.0, rng).resize_bilinear([h, w], true);
    let base: Vec<f32> = (0..h)
        .map(|y| 60.0 / (1.0 + 12.0 * y as f32 / (h as f32 - 1.0).max(1.0)))
        .collect();
    let base = Tensor::from_vec(base, &[1, 1, h, 1]);
    base.mul(&blobs.mul_scalar(0.8).add_scalar(0.6))
        .maximum_scalar(3.0)
}

/// Times `phase3_step` at every resolution of `opts` (networks from `opts.nets`).
pub fn phase3_step_rows(opts: &BenchOptions) -> Vec<BenchRow> {
    let mut rows = Vec::new();
    let cfg = TrainConfig::paper();
    let lc = LossConfig::phase3();
    let photo = photometric(&cfg);
    for &(w, h) in &opts.resolutions {
        reset_peak_rss();
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        let b = opts.batch;
        let tgt = Tensor::<f32>::rand_uniform(&[b, 3, h, w], 0.0, 1.0, &mut rng);
        let src = Tensor::<f32>::rand_uniform(&[b, 3, h, w], 0.0, 1.0, &mut rng);
        let dt = synthetic_depth(b, h, w, &mut rng);
        let ds = synthetic_depth(b, h, w, &mut rng);
        let k = make_intrinsics(b, w, h);
        let mut posenet = PoseNet::<f32>::new(opts.nets.posenet.clone(), &mut rng);
        let mut resflownet = ResFlowNet::<f32>::new(opts.nets.resflownet.clone(), &mut rng);
        let mut adam = Adam::<f32>::new(AdamConfig::new(1e-4));
        let t = time_ms(opts.warmup, opts.iters, || {
            let mut both = Join::new()
                .with("posenet", &mut posenet)
                .with("resflownet", &mut resflownet);
            adam.zero_grad(&mut both);
            drop(both);
            let pose = posenet.forward(&Tensor::cat(&[&tgt, &src], 1));
            let pair = FramePair {
                tgt: &tgt,
                src: &src,
                depth_t: &dt,
                depth_s: &ds,
                pose: &pose,
                k: &k,
            };
            let stage = resflownet_input(&pair, &photo, &lc, false);
            let res = resflownet.forward(&stage.input);
            let out = multi_scale_loss(
                &pair,
                Some(&res),
                Some(&stage),
                &lc,
                &photo,
                &DepthAwareSmoothness,
            );
            out.loss.backward();
            let mut both = Join::new()
                .with("posenet", &mut posenet)
                .with("resflownet", &mut resflownet);
            adam.step(&mut both);
        });
        rows.push(BenchRow {
            name: "phase3_step".into(),
            resolution: format!("{w}x{h}"),
            median_ms: t.0,
            min_ms: t.1,
            iters: opts.iters,
            peak_rss_mb: peak_rss_mb().unwrap_or(0.0),
        });
    }
    rows
}

/// The first batch of generated stereo pairs at `w × h` (no augmentation), as a training
/// loader gives it.
fn generated_batch(batch: usize, w: usize, h: usize, seed: u64) -> Batch {
    let config = SynthConfig {
        width: w,
        height: h,
        pairs: batch,
        seed,
        ..SynthConfig::default()
    };
    let ds = Dataset::open(&[Source::Synthetic {
        config,
        pairs: batch,
        cache: false,
    }])
    .expect("the generator's default scene at a bench resolution");
    let loader = Loader::new(
        ds,
        LoaderConfig {
            width: w,
            height: h,
            batch_size: batch,
            seed,
            shuffle: false,
            flip_prob: 0.0,
            reverse_prob: 0.0,
            ..LoaderConfig::default()
        },
    )
    .expect("a loader of the generated pairs");
    loader.batch(0, 0).expect("one batch of generated pairs")
}

/// Whether some gradient of `module` is not finite (the guard of every training step).
fn any_non_finite_grad(module: &mut dyn Module<f32>) -> bool {
    let mut bad = false;
    module.visit_params(&mut |_, p| {
        if !bad && let Some(g) = p.grad() {
            bad = g.data().iter().any(|v| !v.is_finite());
        }
    });
    bad
}

/// Times `phase1_step`, `phase1_step_nocache`, `phase2_step` and `phase2_step_nocache` (those
/// of them `opts.only` selects) at every resolution of `opts`: one optimiser step of the phase
/// as [`super::phases::run_phase`] runs it (see [`WORKLOADS_HELP`]), networks from
/// `opts.nets`, the paper's configuration at the bench resolution and batch.
pub fn phase_step_rows(opts: &BenchOptions) -> Vec<BenchRow> {
    let wanted = |n: &str| opts.only.as_ref().is_none_or(|o| o.iter().any(|x| x == n));
    let mut rows = Vec::new();
    for &(w, h) in &opts.resolutions {
        let names: Vec<(u8, bool, String)> = [1u8, 2]
            .into_iter()
            .flat_map(|p| {
                [true, false].map(|c| {
                    let suffix = if c { "" } else { "_nocache" };
                    (p, c, format!("phase{p}_step{suffix}"))
                })
            })
            .filter(|(_, _, n)| wanted(n))
            .collect();
        if names.is_empty() {
            continue;
        }
        reset_peak_rss();
        let mut cfg = TrainConfig::paper();
        cfg.width = w;
        cfg.height = h;
        cfg.batch_size = opts.batch;
        let b = generated_batch(opts.batch, w, h, opts.seed);
        let sc = SystemConfig {
            posenet: opts.nets.posenet.clone(),
            resflownet: opts.nets.resflownet.clone(),
            stereo: opts.nets.stereo.clone(),
        };
        let mut sys = ResidualFlowSystem::new(&sc, opts.seed);
        for (phase, cached, name) in names {
            let mut c = cfg.clone();
            if !cached {
                c.stereo_cache_mb = 0;
                c.pose_cache = false;
            }
            set_trainable(&mut sys, phase, &c);
            let mut adam = Adam::<f32>::new(AdamConfig {
                beta1: c.beta1,
                beta2: c.beta2,
                ..AdamConfig::new(c.phase(phase).lr)
            });
            if cached {
                // warm: every frame of the batch in the cache before the first timed run (and,
                // in phase 2, every pair's motion in the pose cache)
                let t = b.to_tensors();
                let (z0, z1) = batch_depths(&mut sys, &b, &t, &c);
                if phase == 2 {
                    let _ = no_grad(|| phase_objective(&mut sys, phase, &t, (&z0, &z1), &c));
                }
            }
            let t = time_ms(opts.warmup, opts.iters, || {
                let t = b.to_tensors();
                let (z0, z1) = batch_depths(&mut sys, &b, &t, &c);
                let (loss, _) = phase_objective(&mut sys, phase, &t, (&z0, &z1), &c);
                assert!(loss.item().is_finite(), "{name}: the loss is not finite");
                adam.zero_grad(&mut sys);
                loss.backward();
                assert!(
                    !any_non_finite_grad(&mut sys),
                    "{name}: a gradient is not finite"
                );
                adam.step(&mut sys);
            });
            rows.push(BenchRow {
                name,
                resolution: format!("{w}x{h}"),
                median_ms: t.0,
                min_ms: t.1,
                iters: opts.iters,
                peak_rss_mb: peak_rss_mb().unwrap_or(0.0),
            });
            super::depth_cache::with_thread_cache(|c| c.clear());
            super::pose_cache::with_thread_cache(|c| c.clear());
            reset_peak_rss();
        }
    }
    rows
}
