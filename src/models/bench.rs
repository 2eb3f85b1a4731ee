//! The standard network workloads of the PyTorch reference `bench.py`, built and timed.
//!
//! | name | what is timed (batch 4, f32) |
//! |---|---|
//! | `posenet_fwd` | PoseNet forward, eval, no grad |
//! | `posenet_fwd_bwd` | zero grads, forward, `Σ pose²`, backward |
//! | `resflownet_fwd` | ResFlowNet forward on a (4, 12, H, W) input, eval, no grad |
//! | `resflownet_fwd_bwd` | zero grads, train-mode forward, `Σ_s mean(F_s²)`, backward |
//! | `stereo_fwd` | StereoNet (PSMNet `small()`) forward, eval, no grad |
//!
//! at 416×128 and 208×64 (width × height), as the reference. Each row reports the median and
//! minimum of `iters` timed runs after `warmup` untimed ones, and the peak resident memory of
//! that workload: the kernel's high-water mark (`VmHWM` of `/proc/self/status`) is reset
//! before each workload (writing `5` to `/proc/self/clear_refs`), so the figure is the peak
//! while that workload ran, networks and inputs included. Where the reset is refused the
//! figure falls back to the process-wide peak so far, and the row says so.

use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{PoseNet, PoseNetConfig, PsmNet, PsmNetConfig, ResFlowNet, ResFlowNetConfig};
use crate::nn::Module;
use crate::tensor::{Tensor, no_grad};

/// The workload names, in the order they run.
pub const WORKLOADS: &[&str] = &[
    "posenet_fwd",
    "posenet_fwd_bwd",
    "posenet_cv_gn_fwd_bwd",
    "posenet_cv1_gn_fwd_bwd",
    "resflownet_fwd",
    "resflownet_fwd_bwd",
    "stereo_fwd",
];

/// The machine's own speed in the same sitting: `gemm_1024` times one 1024×1024 by
/// 1024×1024 f32 matrix product (`Tensor::matmul`, faer), 2·1024³ flops; the PyTorch
/// reference's `bench.py` times its own (`gemm`) — a slow minute of the VM shows on both.
pub fn gemm_row(opts: &BenchOptions) -> BenchRow {
    reset_peak_rss();
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let a = Tensor::<f32>::rand_uniform(&[1024, 1024], -1.0, 1.0, &mut rng);
    let b = Tensor::<f32>::rand_uniform(&[1024, 1024], -1.0, 1.0, &mut rng);
    let (median_ms, min_ms) = time_ms(opts.warmup, opts.iters, || {
        no_grad(|| a.matmul(&b));
    });
    BenchRow {
        name: "gemm_1024".into(),
        resolution: "1024^3".into(),
        median_ms,
        min_ms,
        iters: opts.iters,
        peak_rss_mb: peak_rss_mb().unwrap_or(0.0),
    }
}

/// The reference resolutions, (width, height).
pub const RESOLUTIONS: &[(usize, usize)] = &[(416, 128), (208, 64)];

/// One timed workload.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BenchRow {
    /// Workload name (see [`WORKLOADS`]).
    pub name: String,
    /// `"WxH"`.
    pub resolution: String,
    /// Median time of one run, ms.
    pub median_ms: f64,
    /// Fastest run, ms.
    pub min_ms: f64,
    /// Timed runs.
    pub iters: usize,
    /// Peak resident memory while this workload ran (built and timed), MB (`VmHWM` after a
    /// [`reset_peak_rss`]; the process-wide peak if the reset was refused; 0 if unavailable).
    pub peak_rss_mb: f64,
}

/// Network sizes used by the workloads.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchNets {
    /// PoseNet configuration.
    pub posenet: PoseNetConfig,
    /// ResFlowNet configuration.
    pub resflownet: ResFlowNetConfig,
    /// StereoNet configuration.
    pub stereo: PsmNetConfig,
}

impl BenchNets {
    /// The reference's networks: full PoseNet, full ResFlowNet, PSMNet `small()`.
    pub fn reference() -> Self {
        BenchNets {
            posenet: PoseNetConfig::full(),
            resflownet: ResFlowNetConfig::full(),
            stereo: PsmNetConfig::small(),
        }
    }

    /// Tiny presets (for smoke tests of the harness).
    pub fn tiny() -> Self {
        BenchNets {
            posenet: PoseNetConfig::tiny(),
            resflownet: ResFlowNetConfig::tiny(),
            stereo: PsmNetConfig::tiny(),
        }
    }
}

/// What to run.
#[derive(Clone, Debug, PartialEq)]
pub struct BenchOptions {
    /// Resolutions, (width, height).
    pub resolutions: Vec<(usize, usize)>,
    /// Batch size (4).
    pub batch: usize,
    /// Untimed runs first.
    pub warmup: usize,
    /// Timed runs.
    pub iters: usize,
    /// Only these workloads (`None`: all of [`WORKLOADS`]).
    pub only: Option<Vec<String>>,
    /// Network sizes.
    pub nets: BenchNets,
    /// Seed of the weights and inputs.
    pub seed: u64,
}

impl Default for BenchOptions {
    /// The reference suite: both resolutions, batch 4, 1 warm-up, 5 timed runs.
    fn default() -> Self {
        BenchOptions {
            resolutions: RESOLUTIONS.to_vec(),
            batch: 4,
            warmup: 1,
            iters: 5,
            only: None,
            nets: BenchNets::reference(),
            seed: 0,
        }
    }
}

/// Peak resident set size of this process in MB (`VmHWM`), if `/proc` has it.
pub fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Resets the kernel's peak-RSS counter of this process (`VmHWM`) to the current RSS, after
/// returning the heap's free memory to the system.
/// Returns `false` where `/proc/self/clear_refs` is missing or refuses the write.
pub fn reset_peak_rss() -> bool {
    // first hand the heap's free memory back, or the retained heap counts as resident
    crate::tensor::memory::release_freed_memory();
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Runs `f` `warmup` times untimed, then `iters` times timed; returns (median, min) in ms.
pub fn time_ms(warmup: usize, iters: usize, mut f: impl FnMut()) -> (f64, f64) {
    assert!(iters >= 1, "time_ms: need at least one timed run");
    for _ in 0..warmup {
        f();
    }
    let mut ts: Vec<f64> = (0..iters)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ts.sort_by(|a, b| a.total_cmp(b));
    let median = if iters % 2 == 1 {
        ts[iters / 2]
    } else {
        0.5 * (ts[iters / 2 - 1] + ts[iters / 2])
    };
    (median, ts[0])
}

/// The inputs of one resolution.
struct Inputs {
    tgt: Tensor<f32>,
    src: Tensor<f32>,
    pose_in: Tensor<f32>,
    flow_in: Tensor<f32>,
}

fn inputs(batch: usize, w: usize, h: usize, rng: &mut ChaCha8Rng) -> Inputs {
    let tgt = Tensor::rand_uniform(&[batch, 3, h, w], 0.0, 1.0, rng);
    let src = Tensor::rand_uniform(&[batch, 3, h, w], 0.0, 1.0, rng);
    let pose_in = Tensor::cat(&[&tgt, &src], 1);
    let flow_in = Tensor::randn(&[batch, 12, h, w], 1.0, rng);
    Inputs {
        tgt,
        src,
        pose_in,
        flow_in,
    }
}

/// Runs the selected workloads at every resolution and returns one row per (workload,
/// resolution). Networks are built once per resolution (not timed).
pub fn run_benchmarks(opts: &BenchOptions) -> Vec<BenchRow> {
    let wanted = |n: &str| opts.only.as_ref().is_none_or(|o| o.iter().any(|x| x == n));
    let mut rows = Vec::new();
    for &(w, h) in &opts.resolutions {
        reset_peak_rss();
        let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
        let x = inputs(opts.batch, w, h, &mut rng);
        let res = format!("{w}x{h}");
        let mut row = |name: &str, (median_ms, min_ms): (f64, f64)| {
            rows.push(BenchRow {
                name: name.to_string(),
                resolution: res.clone(),
                median_ms,
                min_ms,
                iters: opts.iters,
                peak_rss_mb: peak_rss_mb().unwrap_or(0.0),
            });
            // the next workload's peak starts from here
            reset_peak_rss();
        };
        let (wu, it) = (opts.warmup, opts.iters);
        // zero grads, train-mode forward, sum(pose²), backward
        let pose_step = |pose: &mut PoseNet<f32>| {
            pose.train();
            time_ms(wu, it, || {
                pose.zero_grad();
                pose.forward(&x.pose_in).square().sum().backward();
            })
        };
        if wanted("posenet_fwd") || wanted("posenet_fwd_bwd") {
            let mut pose = PoseNet::<f32>::new(opts.nets.posenet.clone(), &mut rng);
            if wanted("posenet_fwd") {
                pose.eval();
                row(
                    "posenet_fwd",
                    time_ms(wu, it, || {
                        no_grad(|| pose.forward(&x.pose_in));
                    }),
                );
            }
            if wanted("posenet_fwd_bwd") {
                row("posenet_fwd_bwd", pose_step(&mut pose));
            }
        }
        // the `cpu-small` preset's PoseNet: group norm (4 groups) and the local cost volume of
        // I_t against I_t+1 (radius 3 at 1/2) joined to the input images (49 more channels for
        // the 7×7 first convolution) or to the features of the first convolution — what each
        // pose replay step runs, before its Adam step
        for (name, at_level) in [
            ("posenet_cv_gn_fwd_bwd", false),
            ("posenet_cv1_gn_fwd_bwd", true),
        ] {
            if wanted(name) {
                let cfg = PoseNetConfig {
                    group_norm: 4,
                    cost_volume: Some(crate::geometry::CostVolumeConfig::new(3, 1)),
                    cost_volume_at_level: at_level,
                    ..opts.nets.posenet.clone()
                };
                row(name, pose_step(&mut PoseNet::<f32>::new(cfg, &mut rng)));
            }
        }
        if wanted("resflownet_fwd") || wanted("resflownet_fwd_bwd") {
            let mut rf = ResFlowNet::<f32>::new(opts.nets.resflownet.clone(), &mut rng);
            if wanted("resflownet_fwd") {
                rf.eval();
                row(
                    "resflownet_fwd",
                    time_ms(wu, it, || {
                        no_grad(|| rf.forward(&x.flow_in));
                    }),
                );
            }
            if wanted("resflownet_fwd_bwd") {
                rf.train();
                row(
                    "resflownet_fwd_bwd",
                    time_ms(wu, it, || {
                        rf.zero_grad();
                        let outs = rf.forward(&x.flow_in);
                        let mut loss = outs[0].square().mean();
                        for o in &outs[1..] {
                            loss = loss.add(&o.square().mean());
                        }
                        loss.backward();
                    }),
                );
            }
        }
        if wanted("stereo_fwd") {
            let mut st = PsmNet::<f32>::new(opts.nets.stereo.clone(), &mut rng);
            st.eval();
            row(
                "stereo_fwd",
                time_ms(wu, it, || {
                    no_grad(|| st.forward(&x.tgt, &x.src));
                }),
            );
        }
    }
    rows
}
