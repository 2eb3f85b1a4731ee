//! Optimisers against PyTorch: Adam's three reference steps (misc.json) and its recurrence with
//! weight decay on a parameter large enough for the parallel update, SGD with momentum,
//! step decay, frozen parameters.

use super::models_common;

use resflow::nn::{Adam, AdamConfig, Module, Optimizer, Sgd, SgdConfig, StepLr, Visitor};
use resflow::tensor::Tensor;

/// A module holding one parameter vector named `p`.
struct One(Tensor<f64>);
impl Module<f64> for One {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<f64>) {
        v.param(&format!("{prefix}p"), &mut self.0);
    }
}

/// Sets p's gradient to `g` by back-propagating Σ g·p.
fn set_grad(m: &mut One, g: &[f64]) {
    m.zero_grad();
    let gt = Tensor::<f64>::from_vec(g.to_vec(), m.0.shape());
    m.0.mul(&gt).sum().backward();
}

fn vals(v: &serde_json::Value) -> Vec<f64> {
    v["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn adam_matches_pytorchs_three_reference_steps() {
    let fx = models_common::read_json("adam.json");
    let case = &fx["case"];
    let p = &case["params"];
    assert_eq!(p["beta1"].as_f64().unwrap(), 0.9);
    let cfg = AdamConfig::new(p["lr"].as_f64().unwrap());
    assert_eq!(
        (cfg.beta2, cfg.eps),
        (p["beta2"].as_f64().unwrap(), p["eps"].as_f64().unwrap())
    );
    let x0 = vals(&case["inputs"]["param"]);
    let mut m = One(Tensor::from_vec(x0.clone(), &[x0.len()]).requires_grad());
    let mut opt = Adam::new(cfg);
    for s in 1..=3 {
        set_grad(&mut m, &vals(&case["inputs"][format!("grad_step{s}")]));
        opt.step(&mut m);
        let want = vals(&case["outputs"][format!("param_after_step{s}")]);
        for (i, (a, b)) in m.0.data().iter().zip(&want).enumerate() {
            assert!(
                (a - b).abs() <= 1e-15 + 1e-12 * b.abs(),
                "step {s} [{i}]: {a} vs {b}"
            );
        }
    }
    let (mm, vv) = opt.moments("p").unwrap();
    for (a, b) in mm.iter().zip(vals(&case["outputs"]["exp_avg"])) {
        assert!((a - b).abs() < 1e-15, "exp_avg {a} vs {b}");
    }
    for (a, b) in vv.iter().zip(vals(&case["outputs"]["exp_avg_sq"])) {
        assert!((a - b).abs() < 1e-16, "exp_avg_sq {a} vs {b}");
    }
    assert_eq!(opt.step_count("p"), 3);
}

/// A parameter large enough for the update's parallel chunks (100 003 values: not a multiple
/// of the chunk), with weight decay, over three steps, against PyTorch's Adam recurrence
/// written out per element in f64: `g += wd·p; m = β1·m + (1−β1)·g; v = β2·v + (1−β2)·g²;
/// p −= lr/(1−β1ᵗ) · m / (√v/√(1−β2ᵗ) + ε)`.
#[test]
fn adam_with_weight_decay_matches_the_recurrence_on_a_large_parameter() {
    let n = 100_003;
    let x0: Vec<f64> = (0..n)
        .map(|i| ((i * 37 % 101) as f64 - 50.0) / 40.0)
        .collect();
    let mut m = One(Tensor::from_vec(x0.clone(), &[n]).requires_grad());
    let mut cfg = AdamConfig::new(1e-2);
    cfg.weight_decay = 0.05;
    let mut opt = Adam::new(cfg);
    let (mut p, mut m1, mut v1) = (x0, vec![0.0; n], vec![0.0; n]);
    for t in 1..=3 {
        let g: Vec<f64> = (0..n)
            .map(|i| (((i * 13 + t * 7) % 29) as f64 - 14.0) / 9.0)
            .collect();
        set_grad(&mut m, &g);
        opt.step(&mut m);
        let (bc1, bc2) = (1.0 - 0.9f64.powi(t as i32), 1.0 - 0.999f64.powi(t as i32));
        for i in 0..n {
            let gi = g[i] + 0.05 * p[i];
            m1[i] += (1.0 - 0.9) * (gi - m1[i]);
            v1[i] = 0.999 * v1[i] + (1.0 - 0.999) * gi * gi;
            p[i] -= 1e-2 / bc1 * (m1[i] / (v1[i].sqrt() / bc2.sqrt() + 1e-8));
        }
        for (i, (a, b)) in m.0.data().iter().zip(&p).enumerate() {
            assert!((a - b).abs() <= 1e-14, "step {t} [{i}]: {a} vs {b}");
        }
    }
}

#[test]
fn adam_first_step_moves_each_weight_by_about_lr() {
    // bias correction: the first step is lr·g/(|g| + ε') ≈ lr·sign(g)
    let mut m = One(Tensor::from_vec(vec![1.0, -2.0, 3.0], &[3]).requires_grad());
    let mut opt = Adam::new(AdamConfig::new(0.1));
    set_grad(&mut m, &[5.0, -0.01, 1e-3]);
    opt.step(&mut m);
    let d: Vec<f64> =
        m.0.data()
            .iter()
            .zip([1.0, -2.0, 3.0])
            .map(|(a, b)| a - b)
            .collect();
    assert!(
        (d[0] + 0.1).abs() < 1e-6 && (d[1] - 0.1).abs() < 1e-5 && (d[2] + 0.1).abs() < 1e-4,
        "{d:?}"
    );
}

#[test]
fn sgd_with_momentum_matches_the_pytorch_recurrence() {
    let mut m = One(Tensor::from_vec(vec![1.0, 2.0], &[2]).requires_grad());
    let mut opt = Sgd::new(SgdConfig::new(0.1, 0.9));
    let gs = [[1.0, -1.0], [0.5, 2.0], [-1.0, 0.0]];
    let (mut p, mut b) = ([1.0f64, 2.0], [0.0f64; 2]);
    for (s, g) in gs.iter().enumerate() {
        set_grad(&mut m, g);
        opt.step(&mut m);
        for i in 0..2 {
            b[i] = if s == 0 { g[i] } else { 0.9 * b[i] + g[i] };
            p[i] -= 0.1 * b[i];
        }
        assert_eq!(m.0.data(), &p[..], "step {s}");
    }
}

#[test]
fn frozen_parameters_are_skipped() {
    let mut m = One(Tensor::from_vec(vec![1.0, 2.0], &[2]).requires_grad());
    let mut opt = Adam::new(AdamConfig::new(0.1));
    set_grad(&mut m, &[1.0, 1.0]);
    m.set_requires_grad(false);
    opt.step(&mut m);
    assert_eq!(m.0.data(), &[1.0, 2.0]);
    assert_eq!(opt.step_count("p"), 0);
}

#[test]
fn step_decay_halves_every_n_epochs() {
    let s = StepLr::halving(2e-4, 30);
    assert_eq!(s.lr_at(0), 2e-4);
    assert_eq!(s.lr_at(29), 2e-4);
    assert_eq!(s.lr_at(30), 1e-4);
    assert_eq!(s.lr_at(65), 5e-5);
    let mut opt = Adam::<f64>::new(AdamConfig::new(1.0));
    s.apply(&mut opt, 60);
    assert_eq!(opt.lr(), 5e-5);
}
