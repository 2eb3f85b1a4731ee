//! The configurable parts of the objective and of ResFlowNet's input added for the
//! residual-flow experiments: the smoothness prior's order and guide (gradients in f64, and
//! equal to the paper's Eq. 7 / GeoNet's term where they should be), the pre-smoothed
//! photometric error, the local cost volume, zero-initialised and coarse-to-fine flow heads,
//! the residual flow's sparsity prior, and `probe-loss` on generated data.

use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::geometry::{CostVolumeConfig, local_cost_volume};
use resflow::losses::{
    Photometric, PhotometricFn, SPARSITY_EPS, Smoothness, SmoothnessFn, SmoothnessGuide,
    SmoothnessOrder, depth_aware_smoothness, first_difference, first_order_smoothness,
    residual_sparsity, residual_sparsity_given_mean, second_difference, unobserved_residual,
};
use resflow::models::{ResFlowNet, ResFlowNetConfig};
use resflow::tensor::{GradcheckOptions, Tensor, gradcheck};
use resflow::train::TrainConfig;
use resflow::train::probe::{ProbeOptions, free_form_probe, probe_loss};

fn rand(shape: &[usize], lo: f64, hi: f64, seed: u64) -> Tensor<f64> {
    Tensor::rand_uniform(shape, lo, hi, &mut ChaCha8Rng::seed_from_u64(seed))
}

const ORDERS: [SmoothnessOrder; 2] = [SmoothnessOrder::Second, SmoothnessOrder::First];
const GUIDES: [SmoothnessGuide; 5] = [
    SmoothnessGuide::DepthMean,
    SmoothnessGuide::DepthRaw,
    SmoothnessGuide::InverseDepth,
    SmoothnessGuide::Image,
    SmoothnessGuide::None,
];

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, ..ProptestConfig::default() })]

    #[test]
    fn every_smoothness_choice_has_the_gradient_of_central_differences(seed in 0u64..10_000) {
        let flow = rand(&[1, 2, 5, 6], -2.0, 2.0, seed);
        let depth = rand(&[1, 1, 5, 6], 2.0, 40.0, seed + 1);
        let img = rand(&[1, 3, 5, 6], 0.0, 1.0, seed + 2);
        // |∇ᵏF| kinks where a difference is 0: every one ≥ 1e-3 from 0 (ε moves it ≤ 4ε)
        for axis in [2, 3] {
            prop_assume!(second_difference(&flow, axis).data().iter().all(|v| v.abs() > 1e-3));
            prop_assume!(first_difference(&flow, axis).data().iter().all(|v| v.abs() > 1e-3));
        }
        let opts = GradcheckOptions { eps: 3e-6, ..GradcheckOptions::default() };
        for order in ORDERS {
            for guide in GUIDES {
                let s = Smoothness { order, guide };
                gradcheck(|i| s.smoothness(&i[0], &depth, &img), std::slice::from_ref(&flow), &opts)
                    .unwrap_or_else(|e| panic!("{order:?} {guide:?}: {e:?}"));
            }
        }
    }

    /// The zero prior where the photometric loss does not see the residual: smooth (ε > 0),
    /// so any flow is away from kinks; the mask is a constant (a random 0/1 map).
    #[test]
    fn the_unobserved_residual_prior_has_the_gradient_of_central_differences(seed in 0u64..10_000) {
        let flow = rand(&[2, 2, 4, 5], -1.5, 1.5, seed);
        let coin = rand(&[2, 1, 4, 5], 0.0, 1.0, seed + 1);
        let mask = Tensor::from_vec(
            coin.data().iter().map(|v| if *v > 0.5 { 1.0 } else { 0.0 }).collect(),
            &[2, 1, 4, 5],
        );
        let opts = GradcheckOptions { eps: 1e-6, ..GradcheckOptions::default() };
        gradcheck(|i| unobserved_residual(&i[0], &mask), std::slice::from_ref(&flow), &opts)
            .unwrap_or_else(|e| panic!("{e:?}"));
        // no gradient where the photometric loss sees the pixel
        let a = flow.detach().requires_grad();
        unobserved_residual(&a, &mask).backward();
        let g = a.grad().unwrap();
        let (hw, m) = (20, mask.data());
        for (k, gk) in g.data().iter().enumerate() {
            let (n, pix) = (k / (2 * hw), k % hw);
            if m[n * hw + pix] > 0.5 {
                prop_assert!(*gk == 0.0, "observed pixel {k} has gradient {gk}");
            }
        }
    }

    /// `|R|_ε` is smooth everywhere (ε > 0), so any flow is away from kinks. The image mean
    /// `m` is a stop-gradient: the check differentiates the prior at a fixed `m`, and
    /// `residual_sparsity` must have that value and that gradient.
    #[test]
    fn the_residual_sparsity_has_the_gradient_of_central_differences(seed in 0u64..10_000) {
        let flow = rand(&[2, 2, 4, 5], -1.5, 1.5, seed);
        let m = rand(&[2, 1, 1, 1], 0.2, 2.0, seed + 1);
        let opts = GradcheckOptions { eps: 1e-6, ..GradcheckOptions::default() };
        gradcheck(|i| residual_sparsity_given_mean(&i[0], &m), std::slice::from_ref(&flow), &opts)
            .unwrap_or_else(|e| panic!("{e:?}"));
        // the same value and gradient as the stop-gradient form at m = mean |R|_ε
        let mean = flow.square().sum_axes(&[1], true).add_scalar(SPARSITY_EPS * SPARSITY_EPS)
            .sqrt().mean_axes(&[1, 2, 3], true);
        let a = flow.detach().requires_grad();
        let la = residual_sparsity(&a);
        la.backward();
        let b = flow.detach().requires_grad();
        let lb = residual_sparsity_given_mean(&b, &mean);
        lb.backward();
        prop_assert!((la.item() - lb.item()).abs() < 1e-12);
        let (ga, gb) = (a.grad().unwrap(), b.grad().unwrap());
        for (x, y) in ga.data().iter().zip(gb.data().iter()) {
            prop_assert!((x - y).abs() < 1e-12, "{x} vs {y}");
        }
    }

    #[test]
    fn the_default_smoothness_is_eq7_and_first_order_image_is_geonets(seed in 0u64..10_000) {
        let flow = rand(&[2, 2, 5, 7], -2.0, 2.0, seed);
        let depth = rand(&[2, 1, 5, 7], 2.0, 40.0, seed + 1);
        let img = rand(&[2, 3, 5, 7], 0.0, 1.0, seed + 2);
        let a = Smoothness::default().smoothness(&flow, &depth, &img).item();
        let b = depth_aware_smoothness(&flow, &depth).item();
        prop_assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{a} vs {b}");
        let s = Smoothness { order: SmoothnessOrder::First, guide: SmoothnessGuide::Image };
        let a = s.smoothness(&flow, &depth, &img).item();
        let b = first_order_smoothness(&flow, &img).item();
        prop_assert!((a - b).abs() <= 1e-12 * b.abs().max(1.0), "{a} vs {b}");
    }
}

#[test]
fn first_order_smoothness_is_free_on_a_constant_flow_and_second_order_on_an_affine_one() {
    let (h, w) = (6, 8);
    let depth = rand(&[1, 1, h, w], 2.0, 40.0, 3);
    let img = rand(&[1, 3, h, w], 0.0, 1.0, 4);
    let mut affine = vec![0.0; 2 * h * w];
    for y in 0..h {
        for x in 0..w {
            affine[y * w + x] = 0.5 * x as f64 - 0.25 * y as f64;
            affine[h * w + y * w + x] = 0.1 * x as f64;
        }
    }
    let affine = Tensor::from_vec(affine, &[1, 2, h, w]);
    let constant = Tensor::full(&[1, 2, h, w], 1.7);
    for guide in GUIDES {
        let second = Smoothness {
            order: SmoothnessOrder::Second,
            guide,
        };
        let first = Smoothness {
            order: SmoothnessOrder::First,
            guide,
        };
        assert!(second.smoothness(&affine, &depth, &img).item().abs() < 1e-12);
        assert!(first.smoothness(&constant, &depth, &img).item().abs() < 1e-12);
        assert!(first.smoothness(&affine, &depth, &img).item() > 0.01);
    }
}

#[test]
fn pre_smoothing_blurs_both_images_before_eq3() {
    let a = rand(&[1, 3, 6, 7], 0.0, 1.0, 5);
    let b = rand(&[1, 3, 6, 7], 0.0, 1.0, 6);
    let plain = Photometric::default();
    let smooth = Photometric {
        pre_smooth: true,
        ..plain
    };
    let blur = |x: &Tensor<f64>| resflow::losses::box_mean3(&resflow::losses::reflect_pad1(x));
    let e1 = smooth.error(&a, &b);
    let e2 = plain.error(&blur(&a), &blur(&b));
    let d = e1.sub(&e2).abs().data().iter().cloned().fold(0.0, f64::max);
    assert!(d < 1e-12, "pre-smoothed error differs by {d}");
    // identical images: zero either way
    assert!(smooth.error(&a, &a).data().iter().all(|v| v.abs() < 1e-9));
}

#[test]
fn the_cost_volume_peaks_at_the_displacement_between_the_images() {
    // b(p) = a(p − δ): a(p) matches b(p + δ)
    let (h, w) = (24, 32);
    let a = rand(&[1, 3, h, w], 0.0, 1.0, 7);
    let (dy, dx) = (1isize, -2isize);
    let mut b = vec![0.0; 3 * h * w];
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                let (sy, sx) = (y as isize - dy, x as isize - dx);
                if sy >= 0 && sx >= 0 && (sy as usize) < h && (sx as usize) < w {
                    b[c * h * w + y * w + x] = a.data()[c * h * w + sy as usize * w + sx as usize];
                }
            }
        }
    }
    let b = Tensor::from_vec(b, &[1, 3, h, w]);
    let cfg = CostVolumeConfig {
        radius: 3,
        level: 0,
        temperature: 0.02,
    };
    let p = local_cost_volume(&a, &b, &cfg);
    assert_eq!(p.shape(), &[1, 49, h, w]);
    let k = ((dy + 3) * 7 + (dx + 3)) as usize;
    // away from the borders every pixel's distribution peaks at δ
    let mut right = 0;
    let mut total = 0;
    for y in 5..h - 5 {
        for x in 5..w - 5 {
            let col: Vec<f64> = (0..49).map(|c| p.data()[c * h * w + y * w + x]).collect();
            let sum: f64 = col.iter().sum();
            assert!(
                (sum - 1.0).abs() < 1e-9,
                "a distribution over δ sums to 1: {sum}"
            );
            let best = (0..49).max_by(|&i, &j| col[i].total_cmp(&col[j])).unwrap();
            right += usize::from(best == k);
            total += 1;
        }
    }
    assert_eq!(
        right, total,
        "{right} of {total} interior pixels peak at δ = ({dy}, {dx})"
    );
    // at level 1 the output has the input's size
    let p1 = local_cost_volume(&a, &b, &CostVolumeConfig { level: 1, ..cfg });
    assert_eq!(p1.shape(), &[1, 49, h, w]);
}

/// The cost volume by its definition, one tensor op at a time (the form the crate computed it
/// in before its one-pass loop): shifts of the zero-padded `b`, `mean_c |a − b_δ|`, a
/// reflect-padded 3×3 box mean, the softmin over δ.
fn cost_volume_by_definition(
    a: &Tensor<f64>,
    b: &Tensor<f64>,
    cfg: &CostVolumeConfig,
) -> Tensor<f64> {
    use resflow::tensor::PadMode;
    let (al, bl) = if cfg.level == 0 {
        (a.clone(), b.clone())
    } else {
        (
            resflow::geometry::pyramid(a, cfg.level + 1).swap_remove(cfg.level),
            resflow::geometry::pyramid(b, cfg.level + 1).swap_remove(cfg.level),
        )
    };
    let [_, _, hl, wl] = al.dims::<4>("test");
    let r = cfg.radius;
    let bp = bl.pad2d([r, r, r, r], PadMode::Zeros);
    let mut costs = Vec::new();
    for dy in 0..=2 * r {
        for dx in 0..=2 * r {
            let shifted = bp.narrow(2, dy, hl).narrow(3, dx, wl);
            let e = al.sub(&shifted).abs().mean_axes(&[1], true);
            costs.push(if hl > 1 && wl > 1 {
                e.pad2d([1, 1, 1, 1], PadMode::Reflect).avg_pool2d(3, 1)
            } else {
                e
            });
        }
    }
    let refs: Vec<&Tensor<f64>> = costs.iter().collect();
    Tensor::cat(&refs, 1)
        .mul_scalar(-1.0 / cfg.temperature)
        .softmax(1)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    /// The one-pass cost volume is its definition (f64, within rounding), at every level and
    /// radius, on images down to 1 and 2 pixels at the matching level (the box mean's
    /// reflection has one neighbour there).
    #[test]
    fn the_one_pass_cost_volume_is_its_definition(
        radius in 1usize..4,
        level in 0usize..3,
        hl in 1usize..6,
        wl in 1usize..9,
        n in 1usize..3,
        seed in 0u64..1000,
    ) {
        let (h, w) = (hl << level, wl << level);
        let a = rand(&[n, 3, h, w], 0.0, 1.0, seed);
        let b = rand(&[n, 3, h, w], 0.0, 1.0, seed + 1);
        let cfg = CostVolumeConfig { radius, level, temperature: 0.1 };
        let fast = resflow::geometry::local_cost_volume_coarse(&a, &b, &cfg);
        let slow = cost_volume_by_definition(&a, &b, &cfg);
        prop_assert_eq!(fast.shape(), slow.shape());
        for (f, s) in fast.data().iter().zip(slow.data()) {
            prop_assert!((f - s).abs() < 1e-12, "{} vs {}", f, s);
        }
    }
}

#[test]
fn zero_initialised_heads_predict_no_residual_and_coarse_to_fine_adds_the_coarser_flow() {
    let mut cfg = ResFlowNetConfig::tiny();
    cfg.zero_init_heads = true;
    let mut net = ResFlowNet::<f64>::new(cfg.clone(), &mut ChaCha8Rng::seed_from_u64(1));
    let x = rand(&[2, 12, 64, 64], 0.0, 1.0, 2);
    for f in net.forward(&x) {
        assert!(
            f.data().iter().all(|v| *v == 0.0),
            "a zero-initialised head predicts 0"
        );
    }
    // coarse-to-fine with a nonzero coarsest head: the finest flow carries it
    cfg.coarse_to_fine = true;
    let mut net = ResFlowNet::<f64>::new(cfg, &mut ChaCha8Rng::seed_from_u64(1));
    if let Some(b) = net.preds[0].bias.as_mut() {
        b.assign_values(&[0.1, -0.05]);
    }
    let out = net.forward(&x);
    // p4 = 0.1·(0.1, −0.05) normalised; every scale's flow in pixels = that × its width/height
    for f in &out {
        let [_, _, hs, ws] = f.dims::<4>("test");
        let n = hs * ws;
        let u = f.data()[0];
        let v = f.data()[n];
        assert!((u - 0.01 * ws as f64).abs() < 1e-9, "u {u} at {ws}");
        assert!((v + 0.005 * hs as f64).abs() < 1e-9, "v {v} at {hs}");
    }
}

/// The sparsity prior prefers a residual concentrated on a few pixels over the same total
/// displacement spread thinly over the image, and its value at zero is its minimum.
#[test]
fn the_residual_sparsity_prefers_a_concentrated_residual_over_a_diffuse_one() {
    let (h, w) = (8, 8);
    let mut conc = vec![0.0; 2 * h * w];
    for i in 0..4 {
        conc[i] = 4.0; // u = 4 px on 4 pixels: total 16
    }
    let diffuse = vec![0.25; 2 * h * w]; // u = v = 0.25 px on all 64: total |R| ≈ 22.6
    let mut diffuse_u = vec![0.0; 2 * h * w];
    diffuse_u[..h * w].fill(0.25); // u = 0.25 px on all 64: total 16, as the concentrated one
    let t = |v: Vec<f64>| Tensor::from_vec(v, &[1, 2, h, w]);
    let zero = residual_sparsity(&t(vec![0.0; 2 * h * w])).item();
    let c = residual_sparsity(&t(conc)).item();
    let d = residual_sparsity(&t(diffuse_u)).item();
    let dd = residual_sparsity(&t(diffuse)).item();
    // at zero every |R|_ε = ε = m: the value is 2·ε·√2
    assert!(
        (zero - 2.0 * SPARSITY_EPS * 2f64.sqrt()).abs() < 1e-12,
        "{zero}"
    );
    assert!(
        zero < c && zero < d,
        "zero {zero}, concentrated {c}, diffuse {d}"
    );
    assert!(
        c < d,
        "same total displacement: concentrated {c} must cost less than diffuse {d}"
    );
    assert!(d < dd, "{d} vs {dd}");
}

/// The probe's verdict on generated pairs the presets never train on: under the settings the
/// `demo` and `cpu-small` presets ship, the oracle residual `F_gt − F^rig` scores better than
/// zero in phase 3 (the phase whose objective the shipped networks end on) — and for
/// `cpu-small`, at its own 208×64, in phase 2 as well (its `L_das` weight of 0.05 exists for
/// that: at the paper's 0.2 phase 2 prefers zero) — the moving cars' photometric term prefers
/// the oracle in both phases, and `L_rig` is lowest at the true translation (not at ×0.8 or
/// ×1.2).
#[test]
fn the_objective_prefers_the_oracle_residual_under_the_shipped_presets() {
    for name in ["demo", "cpu-small"] {
        let mut cfg = TrainConfig::preset(name).unwrap();
        if name == "demo" {
            cfg.width = 128;
            cfg.height = 64;
        }
        let opts = ProbeOptions {
            pairs: 4,
            ..ProbeOptions::default()
        };
        let r = probe_loss(&cfg, &opts).unwrap();
        for v in &r.verdicts {
            assert!(
                v.moving_photometric_gain > 0.0,
                "{name} phase {}: the oracle does not lower the moving cars' photometric error",
                v.phase
            );
        }
        let phases: &[u8] = if name == "cpu-small" { &[2, 3] } else { &[3] };
        for &phase in phases {
            let v = r.verdicts.iter().find(|v| v.phase == phase).unwrap();
            assert!(
                v.prefers_oracle,
                "{name}: phase {phase} prefers zero ({} vs oracle {})",
                v.loss_zero, v.loss_oracle
            );
        }
        let l = &r.pose_scale.loss;
        let at_one = l[2];
        assert!(
            l[0] > at_one && l[4] > at_one,
            "{name}: L_rig vs scale {l:?}"
        );
    }
}

/// The landscape test finds the moving cars by optimising a free residual field.
#[test]
fn free_form_optimisation_of_the_residual_finds_the_moving_cars() {
    let mut cfg = TrainConfig::demo();
    cfg.width = 128;
    cfg.height = 64;
    let f = free_form_probe(&cfg, &ProbeOptions::default(), 0, 2, 120, 0.05).unwrap();
    assert!(f.loss_after < f.loss_before, "{f:?}");
    assert!(
        f.moving_epe < 0.7 * f.moving_epe_zero,
        "moving-car EPE {} → {}",
        f.moving_epe_zero,
        f.moving_epe
    );
}
