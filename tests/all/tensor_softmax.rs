//! Softmax family: f64 gradient checks (proptest) of softmax, log-softmax and the fused
//! disparity regression on every axis; agreement of the fused op with its composition;
//! numerical stability; the PyTorch reference vector in f32 (`misc.json`
//! `disparity_regression`); misuse panics.
#![allow(dead_code)]

use proptest::prelude::*;

// ---- shared test helpers: tests/tensor_common/mod.rs ----------------------------------------

use super::tensor_common;
use tensor_common::*;
/// `(shape, axis, x)` for ranks 1..=4; softmax is smooth, any values do (scaled to ±4 so the
/// probabilities are far from uniform).
fn sm_case() -> impl Strategy<Value = (Vec<usize>, usize, Vec<f64>)> {
    prop::collection::vec(1usize..5, 1..5).prop_flat_map(|shape| {
        let r = shape.len();
        let n: usize = shape.iter().product();
        (Just(shape), 0..r, prop::collection::vec(-4.0f64..4.0, n))
    })
}

/// `Σ_d d·softmax(x)_d` composed from the primitive ops (softmax, mul, sum).
fn composed_regression(x: &Tensor<f64>, axis: usize) -> Tensor<f64> {
    let d = x.shape()[axis];
    let mut ishape = vec![1; x.rank()];
    ishape[axis] = d;
    let idx = Tensor::from_vec((0..d).map(|v| v as f64).collect(), &ishape);
    x.softmax(axis).mul(&idx).sum_axes(&[axis], true)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn softmax_gradcheck((shape, axis, x) in sm_case()) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("softmax", std::slice::from_ref(&x), |t| t[0].softmax(axis));
        // log-probabilities reach −10 here and a step moves every output of its row, so the
        // round-off of the central differences (∝ Σ_row |cot|·ulp(y)/ε) needs the larger
        // step ε = 1e-5 (the truncation error, ε² times the third derivative over 6, about
        // 1e-11, stays negligible); the tolerance is still 1e-6
        let opts = GradcheckOptions { eps: 1e-5, ..GradcheckOptions::default() };
        if let Err(e) = gradcheck(|t| t[0].log_softmax(axis), &[x], &opts) {
            panic!("log_softmax: {e}");
        }
    }

    // A step moves one output r ∈ [0, D − 1], whose round-off in the central differences is
    // about ulp(r)/ε: the check centres r on (D − 1)/2 (a constant shift, same gradient), so
    // that round-off stays well under the 1e-9 that the 1e-6 tolerance allows on entries
    // below the 1e-3 floor.
    #[test]
    fn disparity_regression_gradcheck_and_composition((shape, axis, x) in sm_case()) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        let half = (shape[axis] as f64 - 1.0) / 2.0;
        check_grad("disparity_regression", std::slice::from_ref(&x), |t| t[0].disparity_regression(axis).add_scalar(-half));
        let fused = x.disparity_regression(axis);
        let comp = composed_regression(&x, axis);
        prop_assert_eq!(fused.shape(), comp.shape());
        for (a, b) in fused.data().iter().zip(comp.data()) {
            prop_assert!((a - b).abs() < 1e-12);
        }
        // the fused backward equals the composed one
        let cot = Tensor::from_vec(values(fused.numel(), 9), fused.shape());
        let grad_of = |f: &dyn Fn(&Tensor<f64>) -> Tensor<f64>| {
            let xl = x.detach().requires_grad();
            f(&xl).backward_with(cot.clone());
            xl.grad().unwrap().to_vec()
        };
        let gf = grad_of(&|t| t.disparity_regression(axis));
        let gc = grad_of(&|t| composed_regression(t, axis));
        for (a, b) in gf.iter().zip(&gc) {
            prop_assert!((a - b).abs() < 1e-13, "fused {} vs composed {}", a, b);
        }
        // rows sum to one
        let s = x.softmax(axis).sum_axes(&[axis], false);
        prop_assert!(s.data().iter().all(|v| (v - 1.0).abs() < 1e-12));
    }
}

#[test]
fn softmax_is_stable_for_huge_logits() {
    let x = Tensor::<f32>::from_vec(vec![1000.0, 1001.0, -1000.0, 88.0, 89.0, 90.0], &[2, 3]);
    let p = x.softmax(1).to_vec();
    let lp = x.log_softmax(1).to_vec();
    assert!(p.iter().chain(&lp).all(|v| v.is_finite()), "{p:?} {lp:?}");
    let e = 1.0 / (1.0 + (-1.0f32).exp());
    assert!((p[1] - e).abs() < 1e-6 && (lp[1] - e.ln()).abs() < 1e-6);
    let r = x.disparity_regression(1).to_vec();
    assert!(r.iter().all(|v| v.is_finite()));
}

#[test]
fn large_inputs_take_the_parallel_path_correctly() {
    // PSMNet-like: (B, D, H, W) regressed over D; also a softmax over the last axis
    let x = Tensor::<f64>::from_vec(
        values(2 * 12 * 24 * 40, 1)
            .iter()
            .map(|v| 3.0 * v)
            .collect(),
        &[2, 12, 24, 40],
    );
    let opts = GradcheckOptions::directional(3);
    gradcheck(
        |t| t[0].disparity_regression(1),
        std::slice::from_ref(&x),
        &opts,
    )
    .unwrap();
    gradcheck(|t| t[0].softmax(1), std::slice::from_ref(&x), &opts).unwrap();
    gradcheck(|t| t[0].log_softmax(3), std::slice::from_ref(&x), &opts).unwrap();
    let fused = x.disparity_regression(1);
    let comp = composed_regression(&x, 1);
    for (a, b) in fused.data().iter().zip(comp.data()) {
        assert!((a - b).abs() < 1e-12);
    }
}

// ---- PyTorch reference vectors (f32) ------------------------------------------------------

#[test]
fn misc_json_disparity_regression_matches_pytorch_in_f32() {
    let fx = fixture("misc.json");
    let c = case(&fx, "disparity_regression");
    let x: Tensor<f32> = tensor(&c["inputs"]["cost"]);
    let cot: Tensor<f32> = tensor(&c["inputs"]["cot_disp"]);
    let [b, _, h, w] = x.dims::<4>("fixture");
    // the reference returns (B, H, W); the fused op keeps the axis: (B, 1, H, W)
    let cot = cot.reshape(&[b, 1, h, w]);
    let want_y = tensor::<f64>(&c["outputs"]["disp"]).to_vec();
    let want_g = tensor::<f64>(&c["grads"]["grad_cost"]).to_vec();
    let (y, g) = f32_vjp(std::slice::from_ref(&x), &cot, |t| {
        t[0].disparity_regression(1)
    });
    let ey = assert_close("disparity_regression y", &y, &want_y, 1e-5);
    let eg = assert_close("disparity_regression grad", &g[0], &want_g, 1e-4);
    // the composed form (softmax, mul, sum) agrees too
    let idx = Tensor::<f32>::from_vec(
        (0..x.shape()[1]).map(|v| v as f32).collect(),
        &[1, x.shape()[1], 1, 1],
    );
    let (y2, g2) = f32_vjp(&[x], &cot, |t| {
        t[0].softmax(1).mul(&idx).sum_axes(&[1], true)
    });
    assert_close("composed y", &y2, &want_y, 1e-5);
    assert_close("composed grad", &g2[0], &want_g, 1e-4);
    eprintln!("disparity_regression: max rel err y {ey:.2e}, grad {eg:.2e}");
}

// ---- misuse ---------------------------------------------------------------------------------

#[test]
#[should_panic(expected = "softmax: axis 3 out of range for shape [2, 3, 4]")]
fn softmax_rejects_a_bad_axis() {
    Tensor::<f32>::zeros(&[2, 3, 4]).softmax(3);
}

#[test]
#[should_panic(expected = "disparity_regression: axis 2 out of range for shape [2, 3]")]
fn disparity_regression_rejects_a_bad_axis() {
    Tensor::<f32>::zeros(&[2, 3]).disparity_regression(2);
}
