//! The tape and the core ops (elementwise, broadcasting, reductions, layout, matmul):
//! gradients against central differences in f64, and the tape's bookkeeping.

use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::tensor::{GradcheckOptions, Stencil, Tensor, gradcheck, no_grad, tape_len};

type T64 = Tensor<f64>;

fn rand_t(shape: &[usize], lo: f64, hi: f64, seed: u64) -> T64 {
    T64::rand_uniform(shape, lo, hi, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// Values whose magnitude is in [0.2, 2] with a random sign: away from the kink at 0 of
/// abs / relu / smooth-L1's sign, and from the max/min ties of two independent draws
/// only with probability 0 (we also check distinctness where it matters).
fn away_from_zero(shape: &[usize], seed: u64) -> T64 {
    let t = rand_t(shape, 0.2, 2.0, seed);
    let s = rand_t(shape, -1.0, 1.0, seed + 1000);
    let v: Vec<f64> = t
        .data()
        .iter()
        .zip(s.data())
        .map(|(a, b)| if *b < 0.0 { -a } else { *a })
        .collect();
    T64::from_vec(v, shape)
}

fn check1(f: impl Fn(&T64) -> T64, x: T64) {
    let r = gradcheck(|xs| f(&xs[0]), &[x], &GradcheckOptions::default());
    assert!(r.is_ok(), "{}", r.unwrap_err());
}

fn small_shape() -> impl Strategy<Value = Vec<usize>> {
    prop::collection::vec(1usize..4, 1..4)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn smooth_unary_ops_match_finite_differences(shape in small_shape(), seed in 0u64..1000) {
        // exp, tanh, sigmoid, square, neg, scalars, elu on positive and negative values: smooth
        check1(|x| x.exp(), rand_t(&shape, -2.0, 2.0, seed));
        check1(|x| x.tanh(), rand_t(&shape, -2.0, 2.0, seed));
        check1(|x| x.sin(), rand_t(&shape, -4.0, 4.0, seed));
        check1(|x| x.cos(), rand_t(&shape, -4.0, 4.0, seed));
        check1(|x| x.sigmoid(), rand_t(&shape, -3.0, 3.0, seed));
        check1(|x| x.square().neg().add_scalar(0.5).mul_scalar(-1.5), rand_t(&shape, -2.0, 2.0, seed));
        // log, sqrt and powf need positive inputs: keep them in [0.2, 3]
        check1(|x| x.log(), rand_t(&shape, 0.2, 3.0, seed));
        check1(|x| x.sqrt(), rand_t(&shape, 0.2, 3.0, seed));
        check1(|x| x.powf(1.7), rand_t(&shape, 0.2, 3.0, seed));
        check1(|x| x.rdiv_scalar(2.0), rand_t(&shape, 0.2, 3.0, seed));
    }

    #[test]
    fn kinked_unary_ops_match_finite_differences_away_from_kinks(shape in small_shape(), seed in 0u64..1000) {
        // abs, relu, elu and leaky_relu have a kink at 0: values are at least 0.2 away from it.
        check1(|x| x.abs(), away_from_zero(&shape, seed));
        check1(|x| x.relu(), away_from_zero(&shape, seed));
        check1(|x| x.elu(1.0), away_from_zero(&shape, seed));
        check1(|x| x.leaky_relu(0.1), away_from_zero(&shape, seed));
        // smooth-L1 (β = 1) has a kink in its second derivative at |x| = β and at 0 in its first
        // for the linear part; keep |x| in [0.2, 0.8] ∪ [1.2, 2]: magnitudes scaled away from 1.
        let x = away_from_zero(&shape, seed);
        let x = T64::from_vec(x.data().iter().map(|v| if v.abs() > 1.0 { v * 1.2 } else { v * 0.8 / 2.0 }).collect(), &shape);
        check1(|x| x.smooth_l1(1.0), x);
        // clamp: edges at ±0.5, values kept ≥ 0.1 from them
        let x = rand_t(&shape, -1.0, 1.0, seed);
        let x = T64::from_vec(x.data().iter().map(|&v| if (v.abs() - 0.5).abs() < 0.1 { v * 0.5 } else { v }).collect(), &shape);
        check1(|x| x.clamp(-0.5, 0.5), x);
    }

    #[test]
    fn broadcasting_binary_ops_match_finite_differences(
        shape in prop::collection::vec(1usize..4, 2..4), mask in 0u32..16, seed in 0u64..1000,
    ) {
        // b is `shape` with some dimensions set to 1 (and maybe a dropped leading axis)
        let mut bshape: Vec<usize> = shape.iter().enumerate().map(|(i, &d)| if mask & (1 << i) != 0 { 1 } else { d }).collect();
        if mask & 8 != 0 { bshape.remove(0); }
        let a = rand_t(&shape, -2.0, 2.0, seed);
        let b = rand_t(&bshape, 0.5, 2.0, seed + 1); // positive, away from 0 for div
        for f in [T64::add, T64::sub, T64::mul, T64::div] {
            let r = gradcheck(|xs| f(&xs[0], &xs[1]), &[a.clone(), b.clone()], &GradcheckOptions::default());
            prop_assert!(r.is_ok(), "{}", r.unwrap_err());
            // and with the operands swapped (broadcast on the left)
            let r = gradcheck(|xs| f(&xs[1], &xs[0].abs().add_scalar(0.5)), &[a.clone(), b.clone()], &GradcheckOptions::default());
            prop_assert!(r.is_ok(), "{}", r.unwrap_err());
        }
        // maximum/minimum: a in [-2,2], b in [0.5,2]; ties have probability 0 and differences
        // below 1e-3 are pushed apart so central differences never straddle a switch.
        let a2 = T64::from_vec(a.data().iter().map(|&v| if (v - 1.0).abs() < 0.6 { v - 1.2 } else { v }).collect(), &shape);
        for f in [T64::maximum, T64::minimum] {
            let b_ = b.clone();
            let ok = a2.data().iter().all(|x| b_.data().iter().all(|y| (x - y).abs() > 1e-3));
            if ok {
                let r = gradcheck(|xs| f(&xs[0], &xs[1]), &[a2.clone(), b.clone()], &GradcheckOptions::default());
                prop_assert!(r.is_ok(), "{}", r.unwrap_err());
            }
        }
    }

    #[test]
    fn reductions_match_finite_differences(shape in prop::collection::vec(1usize..4, 1..4), keep in any::<bool>(), seed in 0u64..1000) {
        let x = rand_t(&shape, -1.0, 1.0, seed);
        check1(|x| x.sum(), x.clone());
        check1(|x| x.mean(), x.clone());
        let axes: Vec<usize> = (0..shape.len()).filter(|i| (seed >> i) & 1 == 1).collect();
        check1(|x| x.sum_axes(&axes, keep), x.clone());
        check1(|x| x.mean_axes(&axes, keep), x);
    }

    #[test]
    fn layout_ops_match_finite_differences(shape in prop::collection::vec(1usize..4, 3..4), seed in 0u64..1000) {
        let x = rand_t(&shape, -1.0, 1.0, seed);
        let n: usize = shape.iter().product();
        check1(|x| x.reshape(&[n]), x.clone());
        check1(|x| x.permute(&[2, 0, 1]), x.clone());
        check1(|x| x.transpose(0, 2), x.clone());
        let len = shape[1];
        let start = (seed as usize) % len;
        check1(|x| x.narrow(1, start, len - start), x.clone());
        check1(|x| T64::cat(&[x, &x.mul_scalar(2.0), &x.narrow(2, 0, 1)], 2), x.clone());
        check1(|x| T64::stack(&[x, &x.square()], 1), x.clone());
        check1(|x| x.narrow(0, 0, 1).expand(&shape), x.clone());
        let mask = rand_t(&shape, -1.0, 1.0, seed + 7);
        let mask = T64::from_vec(mask.data().iter().map(|&v| if v > 0.0 { 1.0 } else { 0.0 }).collect(), &shape);
        check1(|x| x.mask_select(&mask), x.clone());
        check1(|x| x.mask(&mask), x);
    }

    #[test]
    fn matmul_matches_finite_differences(b in 1usize..3, m in 1usize..4, k in 1usize..4, n in 1usize..4, seed in 0u64..1000) {
        let a = rand_t(&[m, k], -1.0, 1.0, seed);
        let c = rand_t(&[k, n], -1.0, 1.0, seed + 1);
        let r = gradcheck(|xs| xs[0].matmul(&xs[1]), &[a, c.clone()], &GradcheckOptions::default());
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
        let a3 = rand_t(&[b, m, k], -1.0, 1.0, seed + 2);
        let c3 = rand_t(&[b, k, n], -1.0, 1.0, seed + 3);
        let r = gradcheck(|xs| xs[0].matmul(&xs[1]), &[a3.clone(), c3], &GradcheckOptions::default());
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
        let r = gradcheck(|xs| xs[0].matmul(&xs[1]), &[a3, c], &GradcheckOptions::default());
        prop_assert!(r.is_ok(), "{}", r.unwrap_err());
    }
}

#[test]
fn matmul_matches_hand_computation() {
    let a = T64::from_vec(vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[2, 3]);
    let b = T64::from_vec(vec![7.0, 8.0, 9.0, 10.0, 11.0, 12.0], &[3, 2]);
    assert_eq!(a.matmul(&b).to_vec(), vec![58.0, 64.0, 139.0, 154.0]);
}

#[test]
fn gradcheck_catches_a_wrong_gradient() {
    // A custom op whose backward is deliberately off by a factor 2 must be rejected.
    struct Wrong;
    impl resflow::tensor::CustomOp<f64> for Wrong {
        fn name(&self) -> &str {
            "wrong"
        }
        fn backward(self: Box<Self>, grad: &T64, _needs: &[bool]) -> Vec<Option<T64>> {
            vec![Some(grad.mul_scalar(2.0))]
        }
    }
    let f = |xs: &[T64]| T64::custom_op(xs[0].to_vec(), xs[0].shape(), &[&xs[0]], Wrong);
    let err = gradcheck(
        f,
        &[rand_t(&[3], -1.0, 1.0, 1)],
        &GradcheckOptions::default(),
    )
    .unwrap_err();
    assert!(err.rel_error > 0.4, "{err}");
    // the directional variant catches it too
    let err = gradcheck(
        f,
        &[rand_t(&[50], -1.0, 1.0, 1)],
        &GradcheckOptions::directional(3),
    )
    .unwrap_err();
    assert!(err.rel_error > 0.1, "{err}");
}

#[test]
fn gradcheck_round_off_comes_only_from_the_outputs_that_move() {
    // x² beside 1000 outputs of 1e8 that no input moves: summed as Σ c ⊙ f(x ± εe), the
    // unmoved outputs would put ulp(1e11) ≈ 1e-5 of round-off into each difference (≈ 10
    // after dividing by 2ε); summed as Σ c ⊙ (f(x + εe) − f(x − εe)) they add exactly zero.
    let big = T64::from_vec(vec![1e8; 1000], &[1000]);
    let x = rand_t(&[4], -1.0, 1.0, 3);
    let r = gradcheck(
        |xs| T64::cat(&[&xs[0].square(), &big], 0),
        &[x],
        &GradcheckOptions::default(),
    )
    .unwrap();
    assert!(r.max_rel_error < 1e-8, "{r:?}");
}

#[test]
fn the_five_point_stencil_is_fourth_order() {
    // exp at step h = 1e-3: the three-point difference is off by h²/6 ≈ 1.7e-7 (relative),
    // the five-point one by h⁴/30 ≈ 3e-14 (plus round-off ≈ 1e-13)
    let x = rand_t(&[6], -1.0, 1.0, 5);
    let at = |stencil| {
        let opts = GradcheckOptions {
            eps: 1e-3,
            tol: 1.0,
            stencil,
            ..GradcheckOptions::default()
        };
        gradcheck(|xs| xs[0].exp(), std::slice::from_ref(&x), &opts)
            .unwrap()
            .max_rel_error
    };
    let three = at(Stencil::ThreePoint);
    let five = at(Stencil::FivePoint);
    assert!((1.5e-7..1.8e-7).contains(&three), "three-point {three:e}");
    assert!(five < 1e-11, "five-point {five:e}");
}

#[test]
fn leaf_gradients_accumulate_across_backward_calls_and_reset() {
    let x = T64::from_vec(vec![1.0, -2.0], &[2]).requires_grad();
    x.mul_scalar(3.0).sum().backward();
    x.square().sum().backward();
    assert_eq!(x.grad().unwrap().to_vec(), vec![3.0 + 2.0, 3.0 - 4.0]);
    x.zero_grad();
    assert!(x.grad().is_none());
}

#[test]
fn a_tensor_used_twice_gets_both_gradients() {
    let x = T64::from_vec(vec![1.5], &[1]).requires_grad();
    let y = x.mul(&x).add(&x); // x² + x
    y.sum().backward();
    assert_eq!(x.grad().unwrap().to_vec(), vec![2.0 * 1.5 + 1.0]);
}

#[test]
fn no_grad_records_nothing_and_backward_consumes_the_tape() {
    let x = Tensor::<f32>::ones(&[4]).requires_grad();
    let before = tape_len::<f32>();
    let y = no_grad(|| x.exp().sum());
    assert!(!y.needs_grad());
    assert_eq!(tape_len::<f32>(), before);
    let z = x.exp().sum();
    assert!(tape_len::<f32>() > before);
    z.backward();
    assert_eq!(tape_len::<f32>(), 0, "backward must consume the tape");
}

#[test]
fn constants_record_nothing() {
    let a = Tensor::<f32>::ones(&[3]);
    let before = tape_len::<f32>();
    let _ = a.exp().add(&a).sum();
    assert_eq!(tape_len::<f32>(), before);
}

#[test]
#[should_panic(expected = "already consumed")]
fn reusing_a_consumed_graph_panics_clearly() {
    let x = T64::ones(&[2]).requires_grad();
    let y = x.exp();
    y.sum().backward();
    let _ = y.mul_scalar(2.0); // y's node belonged to the consumed tape
}

#[test]
fn detach_cuts_the_gradient() {
    let x = T64::from_vec(vec![2.0], &[1]).requires_grad();
    let y = x.mul(&x.detach()); // d/dx = x (the detached factor is a constant)
    y.sum().backward();
    assert_eq!(x.grad().unwrap().to_vec(), vec![2.0]);
}

#[test]
#[should_panic(expected = "add: shapes [2, 3] and [4] cannot be broadcast together")]
fn shape_mismatch_names_the_op_and_shapes() {
    let _ = T64::zeros(&[2, 3]).add(&T64::zeros(&[4]));
}

#[test]
#[should_panic(expected = "matmul: shapes [2, 3] and [2, 3] do not multiply")]
fn matmul_mismatch_names_shapes() {
    let _ = T64::zeros(&[2, 3]).matmul(&T64::zeros(&[2, 3]));
}

#[test]
fn f32_and_f64_agree() {
    let x64 = rand_t(&[5, 4], -1.0, 1.0, 3);
    let x32: Tensor<f32> = x64.cast();
    let y64 = x64.exp().mul(&x64).mean_axes(&[1], false);
    let y32 = x32.exp().mul(&x32).mean_axes(&[1], false);
    for (a, b) in y64.data().iter().zip(y32.data()) {
        assert!((a - *b as f64).abs() < 1e-6);
    }
}

#[test]
fn frozen_leaf_gets_no_gradient() {
    let mut w = T64::ones(&[2]).requires_grad();
    w.set_requires_grad(false);
    let x = T64::ones(&[2]).requires_grad();
    x.mul(&w).sum().backward();
    assert!(w.grad().is_none());
    assert_eq!(x.grad().unwrap().to_vec(), vec![1.0, 1.0]);
}

/// Every unary op and the softmax family in f32 (whose `exp` is the vectorising polynomial of
/// `tensor::fastmath`, not libm) agree with f64 to f32 precision, on values across the range
/// the networks see, and values and gradients stay finite at large logits.
#[test]
fn f32_unary_ops_and_softmax_agree_with_f64() {
    // the f64 reference sees the f32 values exactly
    let x32: Tensor<f32> = rand_t(&[3, 7, 40], -9.0, 9.0, 11).cast();
    let x64: T64 = x32.cast();
    let close = |name: &str, a: &T64, b: &Tensor<f32>, tol: f64| {
        for (i, (p, q)) in a.data().iter().zip(b.data()).enumerate() {
            let err = (p - *q as f64).abs() / p.abs().max(1.0);
            assert!(
                err < tol,
                "{name}[{i}]: f64 {p} vs f32 {q} (rel err {err:.2e})"
            );
        }
    };
    close("exp", &x64.exp(), &x32.exp(), 1e-6);
    close("sigmoid", &x64.sigmoid(), &x32.sigmoid(), 1e-6);
    close("elu", &x64.elu(0.7), &x32.elu(0.7), 1e-6);
    close("relu", &x64.relu(), &x32.relu(), f64::EPSILON);
    close(
        "leaky_relu",
        &x64.leaky_relu(0.1),
        &x32.leaky_relu(0.1),
        1e-7,
    );
    close("tanh", &x64.tanh(), &x32.tanh(), 1e-6);
    close("abs", &x64.abs(), &x32.abs(), f64::EPSILON);
    close("square", &x64.square(), &x32.square(), 1e-6);
    close(
        "clamp",
        &x64.clamp(-2.0, 3.0),
        &x32.clamp(-2.0, 3.0),
        f64::EPSILON,
    );
    for axis in 0..3 {
        close("softmax", &x64.softmax(axis), &x32.softmax(axis), 1e-6);
        close(
            "log_softmax",
            &x64.log_softmax(axis),
            &x32.log_softmax(axis),
            1e-6,
        );
        close(
            "disparity_regression",
            &x64.disparity_regression(axis),
            &x32.disparity_regression(axis),
            1e-5,
        );
    }
    // logits of ±1e3: softmax stays finite and sums to 1, exp saturates to +inf / 0
    let big = Tensor::<f32>::from_vec(vec![1000.0, 999.0, -1000.0, 0.0], &[1, 4]);
    let p = big.softmax(1);
    assert!(p.data().iter().all(|v| v.is_finite()));
    assert!((p.data().iter().sum::<f32>() - 1.0).abs() < 1e-6);
    assert_eq!(big.exp().data(), &[f32::INFINITY, f32::INFINITY, 0.0, 1.0]);
}

/// `reshape`, `squeeze` and `unsqueeze` are views: the output shares the input's storage
/// (no copy), and the gradient still comes back in the input's shape.
#[test]
fn reshape_is_a_view_sharing_storage() {
    let x = rand_t(&[2, 1, 3, 4], -1.0, 1.0, 5).requires_grad();
    let r = x.reshape(&[6, 4]);
    let s = x.squeeze(1);
    let u = s.unsqueeze(0);
    assert!(r.shares_storage(&x) && s.shares_storage(&x) && u.shares_storage(&x));
    assert_eq!(u.shape(), &[1, 2, 3, 4]);
    r.mul_scalar(2.0).sum().add(&u.sum()).backward();
    let g = x.grad().unwrap();
    assert_eq!(g.shape(), &[2, 1, 3, 4]);
    assert!(g.data().iter().all(|&v| v == 3.0));
}
