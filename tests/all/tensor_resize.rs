//! Resizing ops: f64 gradient checks and adjointness (proptest) for nearest, bilinear and
//! trilinear in both `align_corners` conventions, hand-computed PyTorch values, the PyTorch
//! reference vectors in f32 (`misc.json`), and misuse panics.
#![allow(dead_code)]

use proptest::prelude::*;

// ---- shared test helpers: tests/tensor_common/mod.rs ----------------------------------------

use super::tensor_common;
use tensor_common::*;
fn smooth(n: usize) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec(-1.0f64..1.0, n)
}

/// `(shape (N,C,H,W), out [H', W'], x)`: up- and downsampling, including sizes 1.
fn case2d() -> impl Strategy<Value = (Vec<usize>, [usize; 2], Vec<f64>)> {
    (
        1usize..3,
        1usize..3,
        1usize..6,
        1usize..6,
        1usize..9,
        1usize..9,
    )
        .prop_flat_map(|(n, c, h, w, oh, ow)| {
            let shape = vec![n, c, h, w];
            (
                Just(shape.clone()),
                Just([oh, ow]),
                smooth(shape.iter().product()),
            )
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    // Every resize is linear in x (no kinks), so any values do.
    #[test]
    fn nearest_gradcheck_and_adjoint((shape, size, x) in case2d()) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("resize_nearest", std::slice::from_ref(&x), |t| t[0].resize_nearest(size));
        let y = Tensor::from_vec(values(shape[0] * shape[1] * size[0] * size[1], 1), &[shape[0], shape[1], size[0], size[1]]);
        check_adjoint("resize_nearest", &x, &y, |t| t.resize_nearest(size));
    }

    #[test]
    fn bilinear_gradcheck_and_adjoint((shape, size, x) in case2d(), ac in any::<bool>()) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("resize_bilinear", std::slice::from_ref(&x), |t| t[0].resize_bilinear(size, ac));
        let y = Tensor::from_vec(values(shape[0] * shape[1] * size[0] * size[1], 2), &[shape[0], shape[1], size[0], size[1]]);
        check_adjoint("resize_bilinear", &x, &y, |t| t.resize_bilinear(size, ac));
    }

    #[test]
    fn trilinear_gradcheck_and_adjoint(
        (shape, size, x) in (1usize..3, 1usize..3, 1usize..4, 1usize..4, 1usize..4, 1usize..7, 1usize..6, 1usize..6)
            .prop_flat_map(|(n, c, d, h, w, od, oh, ow)| {
                let shape = vec![n, c, d, h, w];
                (Just(shape.clone()), Just([od, oh, ow]), smooth(shape.iter().product()))
            }),
        ac in any::<bool>(),
    ) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("resize_trilinear", std::slice::from_ref(&x), |t| t[0].resize_trilinear(size, ac));
        let ys = [shape[0], shape[1], size[0], size[1], size[2]];
        let y = Tensor::from_vec(values(ys.iter().product(), 3), &ys);
        check_adjoint("resize_trilinear", &x, &y, |t| t.resize_trilinear(size, ac));
    }
}

// ---- exact values -------------------------------------------------------------------------

#[test]
fn bilinear_matches_pytorch_by_hand() {
    // F.interpolate([[0, 1]], size=4, mode='linear'):
    //   align_corners=False → src = max((j + ½)/2 − ½, 0) = 0, .25, .75, 1.25→clamped: [0, .25, .75, 1]
    //   align_corners=True  → src = j/3:                                             [0, ⅓, ⅔, 1]
    let x = Tensor::<f64>::from_vec(vec![0.0, 1.0], &[1, 1, 1, 2]);
    let f = x.resize_bilinear([1, 4], false).to_vec();
    let t = x.resize_bilinear([1, 4], true).to_vec();
    for (a, b) in f.iter().zip([0.0, 0.25, 0.75, 1.0]) {
        assert!((a - b).abs() < 1e-15, "{f:?}");
    }
    for (a, b) in t.iter().zip([0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0]) {
        assert!((a - b).abs() < 1e-15, "{t:?}");
    }
    // downsampling 4 → 2 without align_corners averages pairs: src = 0.5, 2.5
    let x = Tensor::<f64>::from_vec(vec![0.0, 1.0, 2.0, 3.0], &[1, 1, 1, 4]);
    assert_eq!(x.resize_bilinear([1, 2], false).to_vec(), vec![0.5, 2.5]);
    // a same-size resize is the identity in both conventions
    let x = Tensor::<f64>::from_vec(values(2 * 3 * 5 * 7, 4), &[2, 3, 5, 7]);
    assert_eq!(x.resize_bilinear([5, 7], true).to_vec(), x.to_vec());
    assert_eq!(x.resize_bilinear([5, 7], false).to_vec(), x.to_vec());
    assert_eq!(x.resize_nearest([5, 7]).to_vec(), x.to_vec());
}

#[test]
fn nearest_doubling_repeats_and_odd_sizes_crop() {
    let x = Tensor::<f64>::from_vec(vec![1.0, 2.0, 3.0, 4.0], &[1, 1, 2, 2]);
    assert_eq!(
        x.resize_nearest([4, 4]).to_vec(),
        vec![
            1., 1., 2., 2., 1., 1., 2., 2., 3., 3., 4., 4., 3., 3., 4., 4.
        ]
    );
    assert_eq!(
        x.resize_nearest([3, 3]).to_vec(),
        vec![1., 1., 2., 1., 1., 2., 3., 3., 4.]
    );
}

#[test]
fn large_inputs_take_the_parallel_path_correctly() {
    let opts = GradcheckOptions::directional(3);
    let x = Tensor::<f64>::from_vec(values(2 * 6 * 20 * 24, 5), &[2, 6, 20, 24]);
    gradcheck(
        |t| t[0].resize_bilinear([41, 47], true),
        std::slice::from_ref(&x),
        &opts,
    )
    .unwrap();
    gradcheck(|t| t[0].resize_nearest([40, 48]), &[x], &opts).unwrap();
    let v = Tensor::<f64>::from_vec(values(2 * 4 * 6 * 8, 6), &[1, 2, 4, 6, 8]);
    gradcheck(|t| t[0].resize_trilinear([16, 24, 32], true), &[v], &opts).unwrap();
}

// ---- PyTorch reference vectors (f32) ------------------------------------------------------

#[test]
fn misc_json_resizes_match_pytorch_in_f32() {
    let fx = fixture("misc.json");
    for name in [
        "nearest_to_8x14",
        "nearest_to_8x13",
        "nearest_to_7x13",
        "trilinear_align_corners",
    ] {
        let c = case(&fx, name);
        let size: Vec<usize> = c["params"]["size"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let x: Tensor<f32> = tensor(&c["inputs"]["x"]);
        let cot: Tensor<f32> = tensor(&c["inputs"]["cot_y"]);
        let (y, g) = f32_vjp(&[x], &cot, |t| match size.len() {
            2 => t[0].resize_nearest([size[0], size[1]]),
            _ => t[0].resize_trilinear([size[0], size[1], size[2]], true),
        });
        check_f32_vjp(name, c, &y, &g, &["grad_x"]);
    }
}

// ---- misuse ---------------------------------------------------------------------------------

#[test]
#[should_panic(expected = "resize_trilinear: expected a 5-d tensor, got shape [1, 2, 3, 4]")]
fn trilinear_rejects_rank_4() {
    Tensor::<f32>::zeros(&[1, 2, 3, 4]).resize_trilinear([2, 6, 8], true);
}

#[test]
#[should_panic(expected = "resize_bilinear: cannot resize input shape [1, 2, 3, 4] to size [0, 8]")]
fn bilinear_rejects_an_empty_size() {
    Tensor::<f32>::zeros(&[1, 2, 3, 4]).resize_bilinear([0, 8], false);
}
