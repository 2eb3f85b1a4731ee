//! Batch norm: f64 gradient checks (proptest) in training mode (through the batch statistics)
//! and eval mode, for 4-D and 5-D inputs; the running-statistics update; the PyTorch reference
//! vectors in f32 (`batchnorm.json`); misuse panics.
#![allow(dead_code)]

use proptest::prelude::*;

// ---- shared test helpers: tests/tensor_common/mod.rs ----------------------------------------

use super::tensor_common;
use tensor_common::*;
/// Training-mode batch norm with fresh running buffers (rm 0, rv 1), momentum 0.1, eps 1e-5.
fn bn_train(x: &Tensor<f64>, g: &Tensor<f64>, b: &Tensor<f64>) -> Tensor<f64> {
    let c = x.shape()[1];
    let (mut rm, mut rv) = (Tensor::zeros(&[c]), Tensor::ones(&[c]));
    x.batch_norm(g, b, &mut rm, &mut rv, true, 0.1, 1e-5)
}

/// Per-channel biased variances of an `(N, C, …)` buffer.
fn channel_vars(x: &[f64], shape: &[usize]) -> Vec<f64> {
    let (n, c, s) = (shape[0], shape[1], shape[2..].iter().product::<usize>());
    (0..c)
        .map(|ch| {
            let v: Vec<f64> = (0..n)
                .flat_map(|b| x[(b * c + ch) * s..(b * c + ch + 1) * s].to_vec())
                .collect();
            let m = v.iter().sum::<f64>() / v.len() as f64;
            v.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / v.len() as f64
        })
        .collect()
}

/// `(shape, x, γ, β)` for a 4-D or 5-D input with at least 2 values per channel.
fn bn_case() -> impl Strategy<Value = (Vec<usize>, Vec<f64>, Vec<f64>, Vec<f64>)> {
    (
        1usize..4,
        1usize..4,
        1usize..4,
        1usize..4,
        prop_oneof![Just(0usize), 1usize..3],
    )
        .prop_filter("need ≥ 2 values per channel", |(n, _, h, w, d)| {
            *n * *h * *w * (*d).max(1) >= 2
        })
        .prop_flat_map(|(n, c, h, w, d)| {
            let shape = if d == 0 {
                vec![n, c, h, w]
            } else {
                vec![n, c, d, h, w]
            };
            let len: usize = shape.iter().product();
            (
                Just(shape),
                prop::collection::vec(-1.0f64..1.0, len),
                prop::collection::vec(0.5f64..1.5, c),
                prop::collection::vec(-0.5f64..0.5, c),
            )
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, failure_persistence: None, ..ProptestConfig::default() })]

    // Batch norm is smooth (no kinks); channels with a tiny variance are skipped because the
    // Jacobian grows like 1/σ³ there and central differences lose digits (conditioning).
    #[test]
    fn training_gradcheck((shape, x, g, b) in bn_case()) {
        prop_assume!(channel_vars(&x, &shape).iter().all(|&v| v > 0.02));
        let c = shape[1];
        let inputs = [Tensor::from_vec(x, &shape), Tensor::from_vec(g, &[c]), Tensor::from_vec(b, &[c])];
        check_grad("batch_norm (training)", &inputs, |t| bn_train(&t[0], &t[1], &t[2]));
    }

    #[test]
    fn eval_gradcheck_and_buffers_untouched((shape, x, g, b) in bn_case(), rm in -0.5f64..0.5, rv in 0.2f64..2.0) {
        let c = shape[1];
        let inputs = [Tensor::from_vec(x, &shape), Tensor::from_vec(g, &[c]), Tensor::from_vec(b, &[c])];
        let run = |t: &[Tensor<f64>]| {
            let (mut m, mut v) = (Tensor::full(&[c], rm), Tensor::full(&[c], rv));
            let y = t[0].batch_norm(&t[1], &t[2], &mut m, &mut v, false, 0.1, 1e-5);
            assert_eq!((m.to_vec(), v.to_vec()), (vec![rm; c], vec![rv; c]), "eval mode changed the running stats");
            y
        };
        check_grad("batch_norm (eval)", &inputs, run);
        // eval output is the affine map with the running statistics
        let y = run(&inputs);
        let s: usize = shape[2..].iter().product();
        for (i, (&yv, &xv)) in y.data().iter().zip(inputs[0].data()).enumerate() {
            let ch = (i / s) % c;
            let e = (xv - rm) / (rv + 1e-5).sqrt() * inputs[1].data()[ch] + inputs[2].data()[ch];
            prop_assert!((yv - e).abs() < 1e-12);
        }
    }
}

#[test]
fn training_normalises_and_updates_running_stats() {
    let shape = [3, 2, 4, 5];
    let x = Tensor::<f64>::from_vec(
        values(120, 1)
            .iter()
            .enumerate()
            .map(|(i, v)| v * 2.0 + (i / 20 % 2) as f64 * 3.0)
            .collect(),
        &shape,
    );
    let (g, b) = (
        Tensor::from_vec(vec![1.0, 1.0], &[2]),
        Tensor::from_vec(vec![0.0, 0.0], &[2]),
    );
    let (mut rm, mut rv) = (
        Tensor::from_vec(vec![0.5, -0.5], &[2]),
        Tensor::from_vec(vec![2.0, 0.5], &[2]),
    );
    let y = x.batch_norm(&g, &b, &mut rm, &mut rv, true, 0.1, 0.0);
    let yv = y.to_vec();
    let var = channel_vars(x.data(), &shape);
    for (ch, var_ch) in var.iter().enumerate() {
        let vals: Vec<f64> = (0..3)
            .flat_map(|n| yv[(n * 2 + ch) * 20..(n * 2 + ch + 1) * 20].to_vec())
            .collect();
        let xs: Vec<f64> = (0..3)
            .flat_map(|n| x.data()[(n * 2 + ch) * 20..(n * 2 + ch + 1) * 20].to_vec())
            .collect();
        let mean = xs.iter().sum::<f64>() / 60.0;
        assert!(
            vals.iter().sum::<f64>().abs() < 1e-12,
            "normalised mean is not 0"
        );
        assert!(
            (vals.iter().map(|v| v * v).sum::<f64>() / 60.0 - 1.0).abs() < 1e-12,
            "normalised variance is not 1"
        );
        let rm0 = [0.5, -0.5][ch];
        let rv0 = [2.0, 0.5][ch];
        assert!((rm.data()[ch] - (0.9 * rm0 + 0.1 * mean)).abs() < 1e-14);
        assert!(
            (rv.data()[ch] - (0.9 * rv0 + 0.1 * var_ch * 60.0 / 59.0)).abs() < 1e-14,
            "running var must use the unbiased variance"
        );
    }
}

#[test]
fn large_inputs_take_the_parallel_path_correctly() {
    let shape = [2, 6, 3, 30, 40];
    let x = Tensor::<f64>::from_vec(values(shape.iter().product(), 3), &shape);
    let g = Tensor::from_vec(values(6, 4).iter().map(|v| 1.0 + 0.3 * v).collect(), &[6]);
    let b = Tensor::from_vec(values(6, 5), &[6]);
    gradcheck(
        |t| bn_train(&t[0], &t[1], &t[2]),
        &[x, g, b],
        &GradcheckOptions::directional(3),
    )
    .unwrap();
}

// ---- PyTorch reference vectors (f32) ------------------------------------------------------

#[test]
fn batchnorm_json_matches_pytorch_in_f32() {
    let fx = fixture("batchnorm.json");
    for name in ["bn2d_train", "bn3d_train"] {
        let c = case(&fx, name);
        let i = &c["inputs"];
        let (x, g, b): (Tensor<f32>, Tensor<f32>, Tensor<f32>) =
            (tensor(&i["x"]), tensor(&i["gamma"]), tensor(&i["beta"]));
        let (mut rm, mut rv): (Tensor<f32>, Tensor<f32>) =
            (tensor(&i["running_mean"]), tensor(&i["running_var"]));
        let cot: Tensor<f32> = tensor(&i["cot_y"]);
        let (y, grads) = f32_vjp(&[x, g, b], &cot, |t| {
            t[0].batch_norm(
                &t[1],
                &t[2],
                &mut rm.clone(),
                &mut rv.clone(),
                true,
                0.1,
                1e-5,
            )
        });
        let o = &c["outputs"];
        let ey = assert_close(
            &format!("{name} y"),
            &y,
            &tensor::<f64>(&o["y"]).to_vec(),
            1e-5,
        );
        // the running update, once
        let _ = no_grad_bn(
            &tensor(&i["x"]),
            &tensor(&i["gamma"]),
            &tensor(&i["beta"]),
            &mut rm,
            &mut rv,
        );
        let erm = assert_close(
            &format!("{name} running_mean"),
            &rm.to_f64_vec(),
            &tensor::<f64>(&o["new_running_mean"]).to_vec(),
            1e-5,
        );
        let erv = assert_close(
            &format!("{name} running_var"),
            &rv.to_f64_vec(),
            &tensor::<f64>(&o["new_running_var"]).to_vec(),
            1e-5,
        );
        let gr = &c["grads"];
        let mut eg = 0.0f64;
        for (k, key) in ["grad_x", "grad_gamma", "grad_beta"].iter().enumerate() {
            eg = eg.max(assert_close(
                &format!("{name} {key}"),
                &grads[k],
                &tensor::<f64>(&gr[*key]).to_vec(),
                1e-4,
            ));
        }
        eprintln!(
            "{name}: max rel err y {ey:.2e}, running {:.2e}, grads {eg:.2e}",
            erm.max(erv)
        );
    }
}

fn no_grad_bn(
    x: &Tensor<f32>,
    g: &Tensor<f32>,
    b: &Tensor<f32>,
    rm: &mut Tensor<f32>,
    rv: &mut Tensor<f32>,
) -> Tensor<f32> {
    resflow::tensor::no_grad(|| x.batch_norm(g, b, rm, rv, true, 0.1, 1e-5))
}

// ---- misuse ---------------------------------------------------------------------------------

/// A training step of batch norm on zeros of `shape` with `gamma_channels` scales and β and the
/// running buffers of 3 channels (what the misuse tests vary).
fn train_batch_norm_of_zeros(shape: &[usize], gamma_channels: usize) {
    let x = Tensor::<f32>::zeros(shape);
    let (mut rm, mut rv) = (Tensor::zeros(&[3]), Tensor::ones(&[3]));
    x.batch_norm(
        &Tensor::ones(&[gamma_channels]),
        &Tensor::zeros(&[3]),
        &mut rm,
        &mut rv,
        true,
        0.1,
        1e-5,
    );
}

#[test]
#[should_panic(
    expected = "batch_norm: gamma has shape [4], expected [3] for input shape [2, 3, 4, 5]"
)]
fn gamma_must_match_the_channels() {
    train_batch_norm_of_zeros(&[2, 3, 4, 5], 4);
}

#[test]
#[should_panic(
    expected = "batch_norm: expected more than 1 value per channel when training, got input shape [1, 3, 1, 1]"
)]
fn training_needs_two_values_per_channel() {
    train_batch_norm_of_zeros(&[1, 3, 1, 1], 3);
}

#[test]
#[should_panic(
    expected = "batch_norm: expected a 4-d (N,C,H,W) or 5-d (N,C,D,H,W) tensor, got shape [2, 3]"
)]
fn batch_norm_rejects_rank_2() {
    train_batch_norm_of_zeros(&[2, 3], 3);
}

// ---- group norm (nn::GroupNorm, composed of tensor ops) -----------------------------------

/// `GroupNorm(groups, C)` with the given affine parameters, applied to `x`.
fn group_norm<T: Element>(x: &Tensor<T>, w: &Tensor<T>, b: &Tensor<T>, groups: usize) -> Tensor<T> {
    use resflow::nn::{GroupNorm, Layer};
    let mut gn = GroupNorm::<T>::new(groups, w.shape()[0]);
    gn.weight = w.clone();
    gn.bias = b.clone();
    gn.forward(x)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    // Smooth (no kinks); as for batch norm, groups with a tiny variance are skipped
    // (the Jacobian grows like 1/σ³ and central differences lose digits).
    #[test]
    fn group_norm_gradcheck(n in 1usize..3, groups in 1usize..4, per in 1usize..3, h in 1usize..3, w in 1usize..4, seed in 0u64..1000) {
        let c = groups * per;
        let shape = [n, c, h, w];
        let len = n * c * h * w;
        let x = values(len, seed);
        let group_len = len / (n * groups);
        prop_assume!(group_len >= 2);
        let vars_ok = x.chunks(group_len).all(|g| {
            let m = g.iter().sum::<f64>() / g.len() as f64;
            g.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / g.len() as f64 > 0.02
        });
        prop_assume!(vars_ok);
        let wv: Vec<f64> = values(c, seed + 1).iter().map(|v| 1.0 + 0.5 * v).collect();
        let inputs = [Tensor::from_vec(x, &shape), Tensor::from_vec(wv, &[c]), Tensor::from_vec(values(c, seed + 2), &[c])];
        check_grad("group_norm", &inputs, |t| group_norm(&t[0], &t[1], &t[2], groups));
    }
}

#[test]
fn group_norm_normalises_each_group_of_each_sample() {
    let (n, c, h, w, groups) = (2, 6, 2, 3, 3);
    let x = Tensor::<f64>::from_vec(
        values(n * c * h * w, 7)
            .iter()
            .map(|v| 3.0 * v + 1.0)
            .collect(),
        &[n, c, h, w],
    );
    let y = group_norm(&x, &Tensor::ones(&[c]), &Tensor::zeros(&[c]), groups);
    for g in y.data().chunks(c / groups * h * w) {
        let m = g.iter().sum::<f64>() / g.len() as f64;
        let v = g.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / g.len() as f64;
        assert!(
            m.abs() < 1e-12 && (v - 1.0).abs() < 1e-3,
            "group mean {m}, variance {v}"
        );
    }
}

#[test]
fn group_norm_json_matches_pytorch_in_f32() {
    let fx = fixture("group_norm.json");
    for name in ["gn4_2d", "gn1_1x1", "gn2_3d"] {
        let c = case(&fx, name);
        let i = &c["inputs"];
        let groups = c["params"]["groups"].as_u64().unwrap() as usize;
        let ins: [Tensor<f32>; 3] = [tensor(&i["x"]), tensor(&i["weight"]), tensor(&i["bias"])];
        let (y, grads) = f32_vjp(&ins, &tensor(&i["cotangent"]), |t| {
            group_norm(&t[0], &t[1], &t[2], groups)
        });
        let o = &c["outputs"];
        assert_close(
            &format!("{name} y"),
            &y,
            &tensor::<f64>(&o["y"]).to_vec(),
            1e-5,
        );
        for (k, key) in ["grad_x", "grad_weight", "grad_bias"].iter().enumerate() {
            assert_close(
                &format!("{name} {key}"),
                &grads[k],
                &tensor::<f64>(&o[*key]).to_vec(),
                1e-4,
            );
        }
    }
}

#[test]
#[should_panic(expected = "GroupNorm::new: 4 groups do not divide 6 channels")]
fn group_norm_rejects_groups_that_do_not_divide_the_channels() {
    let _ = resflow::nn::GroupNorm::<f32>::new(4, 6);
}
