//! Pooling ops: f64 gradient checks (proptest), adjointness of the average pools, the PyTorch
//! reference vectors in f32 (`misc.json`), PSMNet's clamped SPP pool, and misuse panics.
#![allow(dead_code)]

use proptest::prelude::*;

// ---- shared test helpers: tests/tensor_common/mod.rs ----------------------------------------

use super::tensor_common;
use tensor_common::*;
// ---- generators ---------------------------------------------------------------------------

/// A distinct value per element with gaps of `2/numel` (≫ the finite-difference step 1e-6),
/// so no max-pool window has a tie and the max never switches inside a central difference.
fn distinct(n: usize) -> impl Strategy<Value = Vec<f64>> {
    Just((0..n).collect::<Vec<usize>>())
        .prop_shuffle()
        .prop_map(move |p| p.iter().map(|&i| 2.0 * i as f64 / n as f64 - 1.0).collect())
}

/// `(shape, kernel, stride, padding)` of a max pool that fits (`p ≤ k/2`, `H, W + 2p ≥ k`).
fn max_pool_geom() -> impl Strategy<Value = (Vec<usize>, usize, usize, usize)> {
    (1usize..3, 1usize..3, 1usize..4, 1usize..3)
        .prop_flat_map(|(n, c, k, s)| (Just(n), Just(c), Just(k), Just(s), 0..=k / 2))
        .prop_flat_map(|(n, c, k, s, p)| {
            let lo = k.saturating_sub(2 * p).max(1);
            (
                Just(n),
                Just(c),
                Just(k),
                Just(s),
                Just(p),
                lo..lo + 6,
                lo..lo + 6,
            )
        })
        .prop_map(|(n, c, k, s, p, h, w)| (vec![n, c, h, w], k, s, p))
}

fn smooth(n: usize) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(-1.0f64..1.0, n)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn max_pool2d_gradcheck((shape, k, s, p, x) in max_pool_geom().prop_flat_map(|(shape, k, s, p)| {
        let n: usize = shape.iter().product();
        (Just(shape), Just(k), Just(s), Just(p), distinct(n))
    })) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("max_pool2d", &[x], |t| t[0].max_pool2d(k, s, p));
    }

    #[test]
    fn avg_pool2d_gradcheck_and_adjoint(
        (shape, k, s, x, y) in (1usize..3, 1usize..3, 1usize..4, 1usize..4, 0usize..5, 0usize..5)
            .prop_flat_map(|(n, c, k, s, eh, ew)| {
                let shape = vec![n, c, k + eh, k + ew];
                let out = n * c * ((eh / s) + 1) * ((ew / s) + 1);
                (Just(shape.clone()), Just(k), Just(s), smooth(shape.iter().product()), smooth(out))
            })
    ) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("avg_pool2d", std::slice::from_ref(&x), |t| t[0].avg_pool2d(k, s));
        let yshape = x.avg_pool2d(k, s).shape().to_vec();
        check_adjoint("avg_pool2d", &x, &Tensor::from_vec(y, &yshape), |t| t.avg_pool2d(k, s));
    }

    #[test]
    fn avg_pool3d_gradcheck_and_adjoint(
        (shape, k, s, x) in (1usize..3, 1usize..3, 1usize..3, 1usize..3, 0usize..3, 0usize..3, 0usize..4)
            .prop_flat_map(|(n, c, k, s, ed, eh, ew)| {
                let shape = vec![n, c, k + ed, k + eh, k + ew];
                (Just(shape.clone()), Just(k), Just(s), smooth(shape.iter().product()))
            })
    ) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("avg_pool3d", std::slice::from_ref(&x), |t| t[0].avg_pool3d(k, s));
        let ys = x.avg_pool3d(k, s).shape().to_vec();
        let y = Tensor::from_vec(values(ys.iter().product(), 7), &ys);
        check_adjoint("avg_pool3d", &x, &y, |t| t.avg_pool3d(k, s));
    }

    #[test]
    fn adaptive_avg_pool2d_gradcheck_and_adjoint(
        (shape, oh, ow, x) in (1usize..3, 1usize..3, 1usize..8, 1usize..8, 1usize..5, 1usize..5)
            .prop_flat_map(|(n, c, h, w, oh, ow)| {
                let shape = vec![n, c, h, w];
                (Just(shape.clone()), Just(oh), Just(ow), smooth(shape.iter().product()))
            })
    ) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("adaptive_avg_pool2d", std::slice::from_ref(&x), |t| t[0].adaptive_avg_pool2d(oh, ow));
        let y = Tensor::from_vec(values(shape[0] * shape[1] * oh * ow, 3), &[shape[0], shape[1], oh, ow]);
        check_adjoint("adaptive_avg_pool2d", &x, &y, |t| t.adaptive_avg_pool2d(oh, ow));
    }

    #[test]
    fn clamped_spp_pool_gradcheck_and_adjoint(
        (shape, k, x) in (1usize..3, 1usize..3, 1usize..9, 1usize..9, 1usize..10)
            .prop_flat_map(|(n, c, h, w, k)| {
                let shape = vec![n, c, h, w];
                (Just(shape.clone()), Just(k), smooth(shape.iter().product()))
            })
    ) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("avg_pool2d_clamped", std::slice::from_ref(&x), |t| t[0].avg_pool2d_clamped(k));
        let ys = x.avg_pool2d_clamped(k).shape().to_vec();
        let y = Tensor::from_vec(values(ys.iter().product(), 5), &ys);
        check_adjoint("avg_pool2d_clamped", &x, &y, |t| t.avg_pool2d_clamped(k));
    }
}

// ---- exact values -------------------------------------------------------------------------

#[test]
fn max_pool2d_pads_with_minus_infinity_and_routes_to_argmax() {
    // all-negative input: zero padding would win the border windows, −∞ padding never does
    let x = Tensor::<f64>::from_vec(
        vec![-5.0, -1.0, -3.0, -2.0, -4.0, -6.0, -9.0, -8.0, -7.0],
        &[1, 1, 3, 3],
    )
    .requires_grad();
    let y = x.max_pool2d(3, 2, 1);
    assert_eq!(y.shape(), &[1, 1, 2, 2]);
    assert_eq!(y.to_vec(), vec![-1.0, -1.0, -2.0, -4.0]);
    y.sum().backward();
    assert_eq!(
        x.grad().unwrap().to_vec(),
        vec![0.0, 2.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    );
}

#[test]
fn adaptive_pool_uses_pytorch_bins() {
    // 5 → 3 bins: rows [0,2), [1,4), [3,5)
    let x = Tensor::<f64>::from_vec((0..5).map(|v| v as f64).collect(), &[1, 1, 5, 1]);
    assert_eq!(x.adaptive_avg_pool2d(3, 1).to_vec(), vec![0.5, 2.0, 3.5]);
}

#[test]
fn clamped_pool_is_psmnets_spp_pool() {
    let x = Tensor::<f64>::from_vec(values(2 * 3 * 16 * 52, 1), &[2, 3, 16, 52]);
    // fits: identical to the released AvgPool2d(k, k)
    assert_eq!(
        x.avg_pool2d_clamped(8).to_vec(),
        x.avg_pool2d(8, 8).to_vec()
    );
    assert_eq!(x.avg_pool2d_clamped(8).shape(), &[2, 3, 2, 6]);
    // larger than the map: the whole axis (64 and 32 both give 1×1 here)
    assert_eq!(x.avg_pool2d_clamped(64).shape(), &[2, 3, 1, 1]);
    assert_eq!(x.avg_pool2d_clamped(32).shape(), &[2, 3, 1, 1]);
    let m = x.mean_axes(&[2, 3], true);
    for (a, b) in x.avg_pool2d_clamped(64).to_vec().iter().zip(m.data()) {
        assert!((a - b).abs() < 1e-14);
    }
    // PSMNET.md, tiny() on a 4×8 map: pool 8 → 1×1, 4 → 1×2, 3 → 1×2 (1 row, 2 columns ignored), 2 → 2×4
    let f = Tensor::<f64>::zeros(&[1, 4, 4, 8]);
    let sizes: Vec<Vec<usize>> = [8, 4, 3, 2]
        .iter()
        .map(|&k| f.avg_pool2d_clamped(k).shape()[2..].to_vec())
        .collect();
    assert_eq!(sizes, vec![vec![1, 1], vec![1, 2], vec![1, 2], vec![2, 4]]);
    // and the 8×16 map with pool 3: 2×5, ignoring 2 rows and 1 column
    assert_eq!(
        Tensor::<f64>::zeros(&[1, 4, 8, 16])
            .avg_pool2d_clamped(3)
            .shape(),
        &[1, 4, 2, 5]
    );
}

#[test]
fn large_inputs_take_the_parallel_path_correctly() {
    // big enough for the rayon branches of every kernel; checked along random directions
    let x = Tensor::<f64>::from_vec(values(2 * 8 * 40 * 48, 9), &[2, 8, 40, 48]);
    let opts = GradcheckOptions::directional(3);
    gradcheck(|t| t[0].avg_pool2d(3, 1), std::slice::from_ref(&x), &opts).unwrap();
    gradcheck(
        |t| t[0].adaptive_avg_pool2d(7, 5),
        std::slice::from_ref(&x),
        &opts,
    )
    .unwrap();
    // max pool on distinct values (the ranks of `x`, gaps 6.5e-5 ≫ the step), so no window
    // has a near-tie that a central difference could flip
    let v = x.data();
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut ranked = vec![0.0; v.len()];
    for (r, &i) in order.iter().enumerate() {
        ranked[i] = 2.0 * r as f64 / v.len() as f64 - 1.0;
    }
    let xr = Tensor::from_vec(ranked, x.shape());
    gradcheck(|t| t[0].max_pool2d(3, 2, 1), &[xr], &opts).unwrap();
}

// ---- PyTorch reference vectors (f32) ------------------------------------------------------

#[test]
fn misc_json_pools_match_pytorch_in_f32() {
    let fx = fixture("misc.json");
    for (name, op) in [
        ("max_pool2d_k3_s2_p1", 0),
        ("avg_pool2d_k2", 2),
        ("avg_pool2d_k4", 4),
    ] {
        let c = case(&fx, name);
        let x: Tensor<f32> = tensor(&c["inputs"]["x"]);
        let cot: Tensor<f32> = tensor(&c["inputs"]["cot_y"]);
        let (y, g) = f32_vjp(&[x], &cot, |t| {
            if op == 0 {
                t[0].max_pool2d(3, 2, 1)
            } else {
                t[0].avg_pool2d(op, op)
            }
        });
        check_f32_vjp(name, c, &y, &g, &["grad_x"]);
    }
}

// ---- misuse ---------------------------------------------------------------------------------

#[test]
#[should_panic(expected = "max_pool2d: expected a 4-d tensor, got shape [3, 7, 9]")]
fn max_pool2d_rejects_rank_3() {
    Tensor::<f32>::zeros(&[3, 7, 9]).max_pool2d(3, 2, 1);
}

#[test]
#[should_panic(
    expected = "avg_pool2d: kernel [4, 4], stride [4, 4] does not fit input shape [1, 2, 3, 8]"
)]
fn avg_pool2d_rejects_a_kernel_larger_than_the_map() {
    Tensor::<f32>::zeros(&[1, 2, 3, 8]).avg_pool2d(4, 4);
}

#[test]
#[should_panic(expected = "avg_pool3d: expected a 5-d tensor")]
fn avg_pool3d_rejects_rank_4() {
    Tensor::<f32>::zeros(&[1, 2, 3, 8]).avg_pool3d(2, 2);
}
