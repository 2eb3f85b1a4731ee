//! A custom training objective assembled from the public pieces of `resflow::losses`, with
//! its gradient checked by the public `gradcheck`.
//!
//! The objective keeps the paper's structure (rigid + total warping losses over scales, both
//! directions, forward–backward masks) but swaps two terms: the photometric error uses
//! α = 0.85 (monodepth's weight instead of the paper's 0.7), and the smoothness is the
//! first-order edge-aware prior instead of the depth-aware second-order one of Eq. 7.
//!
//! Run with `cargo run --example custom_loss`; exits with status 1 if the check fails.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::geometry::Intrinsics;
use resflow::losses::{
    FramePair, Lambda, LossConfig, MultiScaleLoss, TotalMask, first_order_smoothness,
    multi_scale_loss, photometric_error,
};
use resflow::tensor::{GradcheckOptions, Tensor, gradcheck};

const H: usize = 16;
const W: usize = 24;

/// A smooth synthetic frame: a few sinusoids per channel, shifted by `dx` pixels.
fn frame(dx: f64) -> Tensor<f64> {
    let mut v = vec![0.0; 3 * H * W];
    for c in 0..3 {
        for y in 0..H {
            for x in 0..W {
                let (xf, yf) = (x as f64 + dx, y as f64);
                v[(c * H + y) * W + x] = 0.5
                    + 0.2 * (0.45 * xf + 0.3 * yf + c as f64).sin()
                    + 0.1 * (0.2 * xf - 0.5 * yf).cos();
            }
        }
    }
    Tensor::from_vec(v, &[1, 3, H, W])
}

/// The custom objective: the multi-scale structure of Eq. 8 with swapped terms.
fn custom_loss(pair: &FramePair<'_, f64>, residual: &[Tensor<f64>]) -> MultiScaleLoss<f64> {
    let cfg = LossConfig {
        lambda: Lambda {
            rig: 0.1,
            tot: 1.0,
            das: 0.05,
        },
        total_mask: TotalMask::Total,
        num_scales: 2,
        ..LossConfig::phase3()
    };
    let photometric =
        |tgt: &Tensor<f64>, warped: &Tensor<f64>| photometric_error(tgt, warped, 0.85);
    let smoothness = |flow: &Tensor<f64>, _depth: &Tensor<f64>, image: &Tensor<f64>| {
        first_order_smoothness(flow, image)
    };
    multi_scale_loss(pair, Some(residual), None, &cfg, &photometric, &smoothness)
}

fn main() {
    let mut rng = ChaCha8Rng::seed_from_u64(2019);
    let tgt = frame(0.0);
    let src = frame(0.7);
    let depth_t = Tensor::<f64>::rand_uniform(&[1, 1, H, W], 8.0, 12.0, &mut rng);
    let depth_s = Tensor::<f64>::rand_uniform(&[1, 1, H, W], 8.0, 12.0, &mut rng);
    let k = Intrinsics::new(14.0, 14.0, 11.5, 7.5).to_tensor::<f64>();
    let pose = Tensor::<f64>::from_f64s(&[0.3, 0.02, 0.1, 0.001, -0.01, 0.002], &[1, 6]);
    // residual flows at scales 1 and 1/2, forward rows then backward rows
    let residual: Vec<Tensor<f64>> = (0..2)
        .map(|s| Tensor::rand_uniform(&[2, 2, H >> s, W >> s], -0.4, 0.4, &mut rng))
        .collect();

    let f = |x: &[Tensor<f64>]| {
        let pair = FramePair {
            tgt: &tgt,
            src: &src,
            depth_t: &depth_t,
            depth_s: &depth_s,
            pose: &x[0],
            k: &k,
        };
        custom_loss(&pair, &x[1..])
    };
    let inputs = vec![pose, residual[0].clone(), residual[1].clone()];
    let terms = resflow::tensor::no_grad(|| f(&inputs));
    for (name, v) in terms.values() {
        print!("{name} {v:.5}  ");
    }
    println!();
    let loss = |x: &[Tensor<f64>]| f(x).loss;
    // 4 random directions per input (the directional variant; the full check would need
    // 2 evaluations per element), central differences in f64, tolerance 1e-6
    let opts = GradcheckOptions::directional(4);
    match gradcheck(loss, &inputs, &opts) {
        Ok(report) => {
            println!(
                "gradcheck passed: {} directions, max relative error {:.3e} (tol {:.0e})",
                report.checked, report.max_rel_error, opts.tol
            );
        }
        Err(e) => {
            eprintln!("{e}");
            std::process::exit(1);
        }
    }
}
