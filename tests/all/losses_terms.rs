//! The loss terms one by one: SSIM, photometric error, masked mean, depth-aware and
//! first-order smoothness, smooth-L1 and the disparity loss — central-difference gradients in
//! f64, independent per-pixel oracles, and the PyTorch vectors of `ssim.json`,
//! `photometric.json` and `smoothness.json`.

use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::losses::{
    DEFAULT_ALPHA, DisparityLossConfig, SsimConfig, box_mean3, depth_aware_smoothness,
    disparity_loss, dssim, first_order_smoothness, masked_mean, photometric_error, reflect_pad1,
    second_difference, ssim,
};
use resflow::tensor::{GradcheckOptions, Tensor, gradcheck};

// ----- fixture helpers -------------------------------------------------------------------

use super::tensor_common;
use tensor_common::{allclose as assert_close, data_of as values, fixture_case, t32};

/// f64 central differences, tolerance 1e-6 (relative, floor 1e-3). ε = 3e-6 rather than the
/// default 1e-6: SSIM-based terms have gradient entries below the floor, where the check is
/// absolute at 1e-9, and their error is rounding `≈ 2e-15/ε` plus truncation `≈ 14·ε²`
/// (measured over 300 random cases at ε = 1e-6 and 1e-5); ε = 3e-6 minimises the sum. Every
/// kink margin below is chosen for steps up to 1e-5.
fn opts() -> GradcheckOptions {
    GradcheckOptions {
        eps: 3e-6,
        ..GradcheckOptions::default()
    }
}

fn rand(shape: &[usize], lo: f64, hi: f64, seed: u64) -> Tensor<f64> {
    Tensor::rand_uniform(shape, lo, hi, &mut ChaCha8Rng::seed_from_u64(seed))
}

// ----- SSIM ------------------------------------------------------------------------------

/// Per-pixel SSIM written out with explicit loops (reflect index, 3×3 window).
fn ssim_oracle(x: &[f64], y: &[f64], nc: usize, h: usize, w: usize) -> Vec<f64> {
    let refl = |i: isize, n: usize| -> usize {
        if i < 0 {
            (-i) as usize
        } else if i as usize >= n {
            2 * n - 2 - i as usize
        } else {
            i as usize
        }
    };
    let (c1, c2) = (1e-4, 9e-4);
    let mut out = vec![0.0; nc * h * w];
    for p in 0..nc {
        for v in 0..h {
            for u in 0..w {
                let (mut mx, mut my, mut xx, mut yy, mut xy) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for dv in -1..=1isize {
                    for du in -1..=1isize {
                        let i = p * h * w + refl(v as isize + dv, h) * w + refl(u as isize + du, w);
                        mx += x[i] / 9.0;
                        my += y[i] / 9.0;
                        xx += x[i] * x[i] / 9.0;
                        yy += y[i] * y[i] / 9.0;
                        xy += x[i] * y[i] / 9.0;
                    }
                }
                let (sx, sy, sxy) = (xx - mx * mx, yy - my * my, xy - mx * my);
                out[p * h * w + v * w + u] = (2.0 * mx * my + c1) * (2.0 * sxy + c2)
                    / ((mx * mx + my * my + c1) * (sx + sy + c2));
            }
        }
    }
    out
}

#[test]
fn ssim_matches_a_per_pixel_oracle() {
    let x = rand(&[2, 3, 5, 7], 0.0, 1.0, 1);
    let y = rand(&[2, 3, 5, 7], 0.0, 1.0, 2);
    let s = ssim(&x, &y, &SsimConfig::default()).to_vec();
    let want = ssim_oracle(x.data(), y.data(), 6, 5, 7);
    for (a, b) in s.iter().zip(&want) {
        assert!((a - b).abs() < 1e-12);
    }
    // identical images: SSIM = 1, DSSIM = 0
    let one = ssim(&x, &x, &SsimConfig::default());
    assert!(one.data().iter().all(|v| (v - 1.0).abs() < 1e-12));
    assert!(
        dssim(&x, &x, &SsimConfig::default())
            .data()
            .iter()
            .all(|v| v.abs() < 1e-12)
    );
    // the padding is PyTorch's 'reflect' ([a b c] → b a b c b) and the box mean is ÷9
    let r = Tensor::<f64>::from_f64s(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[1, 1, 2, 3]);
    assert_eq!(
        reflect_pad1(&r).to_vec(),
        vec![
            5.0, 4.0, 5.0, 6.0, 5.0, 2.0, 1.0, 2.0, 3.0, 2.0, 5.0, 4.0, 5.0, 6.0, 5.0, 2.0, 1.0,
            2.0, 3.0, 2.0
        ]
    );
    let b = box_mean3(&Tensor::<f64>::ones(&[1, 1, 4, 5]));
    assert_eq!(b.shape(), &[1, 1, 2, 3]);
    assert!(b.data().iter().all(|v| (v - 1.0).abs() < 1e-15));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn ssim_gradient(seed in 0u64..10_000) {
        // SSIM is smooth (the denominators are ≥ C1·C2 > 0): no kinks to avoid. Its variances
        // E[x²] − μ² cancel, so its outputs carry more round-off than ulp: with the three-point
        // difference no step suits every seed (ε = 3e-6: 4 of the 10 000 seeds over 1e-6 by
        // round-off; ε = 3e-5: 200 over by truncation). The five-point difference at ε = 3e-4
        // passes all 10 000 with the largest error 2.1e-8 (scratch sweep over the whole range).
        let x = rand(&[1, 2, 4, 5], 0.0, 1.0, seed);
        let y = rand(&[1, 2, 4, 5], 0.0, 1.0, seed + 1);
        gradcheck(|i| ssim(&i[0], &i[1], &SsimConfig::default()), &[x, y], &GradcheckOptions::five_point(3e-4)).unwrap();
    }

    #[test]
    fn photometric_error_gradient(seed in 0u64..10_000, alpha in 0.1f64..0.9) {
        // Kept away from the kinks: |tgt − warped| ≥ 0.05 everywhere (|x| is not
        // differentiable at 0), and the check below asserts that every DSSIM value is at
        // least 5e-3 inside (0, 1), away from the clamp edges, which the five-point stencil's
        // reach of 2ε = 2e-4 cannot cross. Five-point for SSIM's round-off (see ssim_gradient):
        // the three-point one at ε = 3e-6 went over 1e-6 on 2 of 40 000 (seed, α) samples.
        let tgt = rand(&[2, 3, 4, 5], 0.2, 0.8, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 7);
        let d = Tensor::<f64>::rand_uniform(&[2, 3, 4, 5], 0.05, 0.2, &mut rng);
        let sign = Tensor::<f64>::rand_uniform(&[2, 3, 4, 5], -1.0, 1.0, &mut rng);
        let dd: Vec<f64> = d.data().iter().zip(sign.data()).map(|(a, s)| if *s < 0.0 { -a } else { *a }).collect();
        let warped = tgt.add(&Tensor::from_vec(dd, &[2, 3, 4, 5]));
        let ds = dssim(&tgt, &warped, &SsimConfig::default());
        prop_assume!(ds.data().iter().all(|v| *v > 5e-3 && *v < 1.0 - 5e-3));
        gradcheck(|i| photometric_error(&i[0], &i[1], alpha), &[tgt, warped], &GradcheckOptions::five_point(1e-4)).unwrap();
    }

    #[test]
    fn masked_mean_gradient(seed in 0u64..10_000) {
        let err = rand(&[2, 1, 3, 4], -1.0, 1.0, seed);
        let m: Vec<f64> = rand(&[2, 1, 3, 4], 0.0, 1.0, seed + 1).data().iter().map(|v| if *v < 0.4 { 0.0 } else { 1.0 }).collect();
        let mask = Tensor::from_vec(m, &[2, 1, 3, 4]);
        gradcheck(|i| masked_mean(&i[0], &mask), &[err], &opts()).unwrap();
    }

    #[test]
    fn depth_aware_smoothness_gradient(seed in 0u64..10_000) {
        // |∇²F| is not differentiable where a second difference is 0: assume every one is
        // at least 1e-3 away from 0 (ε perturbs it by at most 4ε).
        let flow = rand(&[2, 2, 5, 6], -2.0, 2.0, seed);
        let depth = rand(&[2, 1, 5, 6], 2.0, 40.0, seed + 1);
        for axis in [2, 3] {
            prop_assume!(second_difference(&flow, axis).data().iter().all(|v| v.abs() > 1e-3));
        }
        // the depth is a constant of the term: only the flow is checked
        gradcheck(|i| depth_aware_smoothness(&i[0], &depth), &[flow], &opts()).unwrap();
    }

    #[test]
    fn depth_aware_smoothness_ignores_depth_scale(seed in 0u64..10_000, s in 0.1f64..10.0) {
        // D / mean(D) is invariant to the unit of depth
        let flow = rand(&[1, 2, 5, 6], -2.0, 2.0, seed);
        let depth = rand(&[1, 1, 5, 6], 2.0, 40.0, seed + 1);
        let a = depth_aware_smoothness(&flow, &depth).item();
        let b = depth_aware_smoothness(&flow, &(&depth * s)).item();
        prop_assert!((a - b).abs() < 1e-12 * a.abs().max(1.0));
    }

    #[test]
    fn first_order_smoothness_gradient(seed in 0u64..10_000) {
        let flow = rand(&[1, 2, 4, 5], -2.0, 2.0, seed);
        let img = rand(&[1, 3, 4, 5], 0.0, 1.0, seed + 1);
        for axis in [2, 3] {
            let d = flow.narrow(axis, 1, flow.shape()[axis] - 1).sub(&flow.narrow(axis, 0, flow.shape()[axis] - 1));
            // |∇F| kinks at 0: every first difference ≥ 1e-3 from 0 (ε moves it ≤ 2ε)
            prop_assume!(d.data().iter().all(|v| v.abs() > 1e-3));
        }
        gradcheck(|i| first_order_smoothness(&i[0], &img), &[flow], &opts()).unwrap();
    }

    #[test]
    fn smooth_l1_gradient(x in proptest::collection::vec(-3.0f64..3.0, 12), beta in 0.5f64..1.5) {
        // The second derivative jumps at |x| = β: keep every entry 1e-3 away from ±β.
        prop_assume!(x.iter().all(|v| (v.abs() - beta).abs() > 1e-3));
        let x = Tensor::from_vec(x, &[3, 4]);
        gradcheck(|i| i[0].smooth_l1(beta), &[x], &opts()).unwrap();
    }
}

#[test]
fn masked_mean_values() {
    let err = Tensor::<f64>::from_f64s(&[1.0, 2.0, 3.0, 4.0], &[1, 1, 2, 2]);
    let mask = Tensor::<f64>::from_f64s(&[1.0, 0.0, 1.0, 0.0], &[1, 1, 2, 2]);
    assert_eq!(masked_mean(&err, &mask).item(), 2.0);
    // an empty mask divides by max(Σ M, 1) = 1
    assert_eq!(masked_mean(&err, &Tensor::zeros(&[1, 1, 2, 2])).item(), 0.0);
    // no gradient flows into the mask
    let m = mask.detach().requires_grad();
    let e = err.detach().requires_grad();
    masked_mean(&e, &m).backward();
    assert!(m.grad().is_none());
    assert_eq!(e.grad().unwrap().to_vec(), vec![0.5, 0.0, 0.5, 0.0]);
}

#[test]
fn photometric_error_is_the_weighted_sum() {
    let tgt = rand(&[1, 3, 4, 5], 0.0, 1.0, 11);
    let warped = rand(&[1, 3, 4, 5], 0.0, 1.0, 12);
    let pe = photometric_error(&tgt, &warped, DEFAULT_ALPHA);
    assert_eq!(pe.shape(), &[1, 1, 4, 5]);
    let ds = dssim(&tgt, &warped, &SsimConfig::default());
    for p in 0..20 {
        let mut l1 = 0.0;
        let mut d = 0.0;
        for c in 0..3 {
            l1 += (tgt.data()[c * 20 + p] - warped.data()[c * 20 + p]).abs() / 3.0;
            d += ds.data()[c * 20 + p] / 3.0;
        }
        assert!((pe.data()[p] - (0.3 * l1 + 0.7 * d)).abs() < 1e-12);
    }
}

#[test]
fn first_order_smoothness_of_a_linear_flow() {
    // F = (a·x, b·y): |∇_x F|₁ = |a|, |∇_y F|₁ = |b|; a flat image gives weight 1
    let (h, w) = (4, 6);
    let mut v = vec![0.0; 2 * h * w];
    for y in 0..h {
        for x in 0..w {
            v[y * w + x] = 0.5 * x as f64;
            v[h * w + y * w + x] = -2.0 * y as f64;
        }
    }
    let flow = Tensor::<f64>::from_vec(v, &[1, 2, h, w]);
    let s = first_order_smoothness(&flow, &Tensor::full(&[1, 3, h, w], 0.3)).item();
    assert!((s - 2.5).abs() < 1e-12);
    // a linear flow has zero second differences: L_das = 0
    let d = depth_aware_smoothness(&flow, &Tensor::full(&[1, 1, h, w], 10.0)).item();
    assert!(d.abs() < 1e-12);
}

#[test]
fn disparity_loss_over_valid_pixels() {
    let gt = Tensor::<f64>::from_f64s(&[1.0, 5.0, 0.0, 200.0], &[1, 2, 2]);
    let p1 = Tensor::<f64>::from_f64s(&[1.5, 2.0, 7.0, 3.0], &[1, 2, 2]).requires_grad();
    let p2 = Tensor::<f64>::from_f64s(&[1.0, 5.2, 9.0, 9.0], &[1, 2, 2]).requires_grad();
    let p3 = Tensor::<f64>::from_f64s(&[4.0, 5.0, 1.0, 1.0], &[1, 2, 2]).requires_grad();
    let cfg = DisparityLossConfig::psmnet(192.0);
    assert_eq!(cfg.weights, vec![0.5, 0.7, 1.0]);
    let l = disparity_loss(&[p1.clone(), p2.clone(), p3.clone()], &gt, &cfg, None).0;
    // valid: gt = 1 and gt = 5 (0 is invalid, 200 ≥ maxdisp)
    // smooth-L1 (β = 1): p1: 0.125, 2.5 → 1.3125; p2: 0, 0.02 → 0.01; p3: 2.5, 0 → 1.25
    let want = 0.5 * 1.3125 + 0.7 * 0.01 + 1.0 * 1.25;
    assert!((l.item() - want).abs() < 1e-12, "{} vs {want}", l.item());
    l.backward();
    for p in [&p1, &p2, &p3] {
        let g = p.grad().unwrap().to_vec();
        assert_eq!(g[2], 0.0, "invalid pixels get no gradient");
        assert_eq!(g[3], 0.0);
        assert!(g[0] != 0.0 || g[1] != 0.0);
    }
    let g1 = p1.grad().unwrap().to_vec();
    assert!((g1[0] - 0.5 * 0.5 / 2.0).abs() < 1e-12 && (g1[1] - -0.5 / 2.0).abs() < 1e-12);
    // gradient check in the predictions (away from |d̂ − d| = β)
    let preds = vec![p1.detach(), p2.detach(), p3.detach()];
    gradcheck(
        |i| disparity_loss(&[i[0].clone(), i[1].clone(), i[2].clone()], &gt, &cfg, None).0,
        &preds,
        &opts(),
    )
    .unwrap();
}

// ----- PyTorch vectors -------------------------------------------------------------------

#[test]
fn torch_ssim() {
    let c = fixture_case("ssim.json", "ssim_reflect3x3");
    let cfg = SsimConfig {
        c1: c["params"]["C1"].as_f64().unwrap(),
        c2: c["params"]["C2"].as_f64().unwrap(),
    };
    assert_eq!(cfg, SsimConfig::default());
    let x = t32(&c["inputs"]["x"]).requires_grad();
    let y = t32(&c["inputs"]["y"]).requires_grad();
    let s = ssim(&x, &y, &cfg);
    assert_close(
        "ssim",
        &s.to_f64_vec(),
        &values(&c["outputs"]["ssim"]),
        1e-5,
        1e-5,
    );
    let d = dssim(&x.detach(), &y.detach(), &cfg);
    assert_close(
        "dssim",
        &d.to_f64_vec(),
        &values(&c["outputs"]["dssim"]),
        1e-5,
        1e-5,
    );
    s.backward_with(t32(&c["inputs"]["cot_ssim"]));
    assert_close(
        "grad_x",
        &x.grad().unwrap().to_f64_vec(),
        &values(&c["grads"]["grad_x"]),
        1e-4,
        1e-4,
    );
    assert_close(
        "grad_y",
        &y.grad().unwrap().to_f64_vec(),
        &values(&c["grads"]["grad_y"]),
        1e-4,
        1e-4,
    );
}

#[test]
fn torch_photometric() {
    let c = fixture_case("photometric.json", "photometric_masked");
    // the fixture's weights are 0.3·L1 + 0.7·DSSIM, i.e. α = 0.7 (our default, set explicitly)
    let alpha = c["params"]["ssim_w"].as_f64().unwrap();
    assert!(
        (alpha - 0.7).abs() < 1e-12 && (c["params"]["l1_w"].as_f64().unwrap() - 0.3).abs() < 1e-12
    );
    let tgt = t32(&c["inputs"]["tgt"]).requires_grad();
    let warped = t32(&c["inputs"]["warped"]).requires_grad();
    let mask = t32(&c["inputs"]["mask"]);
    let pe = photometric_error(&tgt, &warped, alpha);
    assert_close(
        "pe_map",
        &pe.to_f64_vec(),
        &values(&c["outputs"]["pe_map"]),
        1e-5,
        1e-6,
    );
    let loss = masked_mean(&pe, &mask);
    assert_close(
        "loss",
        &[loss.item() as f64],
        &values(&c["outputs"]["loss"]),
        1e-5,
        0.0,
    );
    loss.backward();
    assert_close(
        "grad_tgt",
        &tgt.grad().unwrap().to_f64_vec(),
        &values(&c["grads"]["grad_tgt"]),
        1e-4,
        1e-6,
    );
    assert_close(
        "grad_warped",
        &warped.grad().unwrap().to_f64_vec(),
        &values(&c["grads"]["grad_warped"]),
        1e-4,
        1e-6,
    );
}

#[test]
fn torch_smoothness() {
    for name in ["random_depth", "smooth_depth"] {
        let c = fixture_case("smoothness.json", name);
        let flow = t32(&c["inputs"]["flow"]).requires_grad();
        let depth = t32(&c["inputs"]["depth"]);
        let l = depth_aware_smoothness(&flow, &depth);
        assert_close(
            name,
            &[l.item() as f64],
            &values(&c["outputs"]["loss"]),
            1e-5,
            0.0,
        );
        l.backward();
        assert_close(
            &format!("{name} grad_flow"),
            &flow.grad().unwrap().to_f64_vec(),
            &values(&c["grads"]["grad_flow"]),
            1e-4,
            1e-6,
        );
    }
}
