//! `phase3_step`, the training-step workload of `resflow bench` (the reference's
//! `bench.py` name): PoseNet + ResFlowNet forward for both directions, rigid and total warps
//! at 4 scales, the Λ3 losses, backward, and an Adam step — on random images with a smooth
//! synthetic depth and KITTI-like intrinsics, exactly as the PyTorch reference builds them.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::TrainConfig;
use super::phases::photometric;
use crate::losses::{
    DepthAwareSmoothness, FramePair, LossConfig, multi_scale_loss, resflownet_input,
};
use crate::models::bench::{BenchOptions, BenchRow, peak_rss_mb, reset_peak_rss, time_ms};
use crate::models::{PoseNet, ResFlowNet};
use crate::nn::{Adam, AdamConfig, Join, Optimizer};
use crate::tensor::Tensor;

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
