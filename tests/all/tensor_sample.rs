//! Bilinear sampling (`flow_warp`, `grid_sample`): f64 gradient checks for the image and the
//! flow/grid in both padding modes (proptest), adjointness in the image, agreement of the two
//! ops, the PyTorch reference vectors in f32 (`grid_sample.json`, `flow_warp.json`), misuse.
#![allow(dead_code)]

use proptest::prelude::*;
use resflow::tensor::Padding;

// ---- shared test helpers: tests/tensor_common/mod.rs ----------------------------------------

use super::tensor_common;
use tensor_common::*;
/// Sample coordinates along an axis of `n` pixels that stay clear of every kink: an integer
/// part in `-2..=n` and a fractional part in `[0.05, 0.95]`. The bilinear weights are only
/// non-smooth at integer coordinates, and the border clamp only at `0` and `n − 1` (also
/// integers), so every central difference stays inside one smooth piece.
fn coords(count: usize, n: usize) -> impl Strategy<Value = Vec<f64>> {
    prop::collection::vec((-2i64..=n as i64, 0.05f64..0.95), count)
        .prop_map(|v| v.into_iter().map(|(i, f)| i as f64 + f).collect())
}

/// `(img shape (N,C,H,W), img, xs, ys)` with one sample position per pixel (for a flow).
fn warp_case() -> impl Strategy<Value = (Vec<usize>, Vec<f64>, Vec<f64>, Vec<f64>)> {
    (1usize..3, 1usize..4, 2usize..6, 2usize..7).prop_flat_map(|(n, c, h, w)| {
        let p = n * h * w;
        (
            Just(vec![n, c, h, w]),
            prop::collection::vec(-1.0f64..1.0, n * c * h * w),
            coords(p, w),
            coords(p, h),
        )
    })
}

/// The flow `(N, 2, H, W)` that samples pixel `(v, u)` at `(xs, ys)`: `dx = x − u`, `dy = y − v`.
fn flow_from(xs: &[f64], ys: &[f64], n: usize, h: usize, w: usize) -> Tensor<f64> {
    let mut f = Vec::with_capacity(2 * n * h * w);
    for b in 0..n {
        f.extend((0..h * w).map(|p| xs[b * h * w + p] - (p % w) as f64));
        f.extend((0..h * w).map(|p| ys[b * h * w + p] - (p / w) as f64));
    }
    Tensor::from_vec(f, &[n, 2, h, w])
}

/// The normalised grid `(N, Ho, Wo, 2)` of pixel positions: `g = 2x/(W − 1) − 1`.
fn grid_from(
    xs: &[f64],
    ys: &[f64],
    n: usize,
    ho: usize,
    wo: usize,
    h: usize,
    w: usize,
) -> Tensor<f64> {
    let g: Vec<f64> = xs
        .iter()
        .zip(ys)
        .flat_map(|(&x, &y)| {
            [
                2.0 * x / (w - 1) as f64 - 1.0,
                2.0 * y / (h - 1) as f64 - 1.0,
            ]
        })
        .collect();
    Tensor::from_vec(g, &[n, ho, wo, 2])
}

fn pad_of(border: bool) -> Padding {
    if border {
        Padding::Border
    } else {
        Padding::Zeros
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn flow_warp_gradcheck_and_adjoint((shape, img, xs, ys) in warp_case(), border in any::<bool>()) {
        let pad = pad_of(border);
        let [n, _, h, w] = [shape[0], shape[1], shape[2], shape[3]];
        let img = Tensor::from_vec(img, &shape);
        let flow = flow_from(&xs, &ys, n, h, w);
        check_grad("flow_warp", &[img.clone(), flow.clone()], |t| t[0].flow_warp(&t[1], pad));
        let y = Tensor::from_vec(values(img.numel(), 1), &shape);
        check_adjoint("flow_warp (image)", &img, &y, |t| t.flow_warp(&flow, pad));
    }

    #[test]
    fn grid_sample_gradcheck_and_agrees_with_flow_warp((shape, img, xs, ys) in warp_case(), border in any::<bool>()) {
        let pad = pad_of(border);
        let [n, _, h, w] = [shape[0], shape[1], shape[2], shape[3]];
        let img = Tensor::from_vec(img, &shape);
        // the same positions as an (N, H, W, 2) grid: grid_sample must equal the flow warp
        let grid = grid_from(&xs, &ys, n, h, w, h, w);
        check_grad("grid_sample", &[img.clone(), grid.clone()], |t| t[0].grid_sample(&t[1], pad));
        let a = img.grid_sample(&grid, pad);
        let b = img.flow_warp(&flow_from(&xs, &ys, n, h, w), pad);
        for (p, q) in a.data().iter().zip(b.data()) {
            prop_assert!((p - q).abs() < 1e-12);
        }
        let y = Tensor::from_vec(values(a.numel(), 2), a.shape());
        check_adjoint("grid_sample (image)", &img, &y, |t| t.grid_sample(&grid, pad));
    }
}

#[test]
fn zero_flow_is_the_identity_and_integer_flow_shifts() {
    let img = Tensor::<f64>::from_vec(values(2 * 3 * 4 * 5, 3), &[2, 3, 4, 5]);
    for pad in [Padding::Zeros, Padding::Border] {
        assert_eq!(
            img.flow_warp(&Tensor::zeros(&[2, 2, 4, 5]), pad).to_vec(),
            img.to_vec()
        );
    }
    // dx = +1: out[.., u] = img[.., u + 1]; the last column reads outside → 0 (zeros) or the edge (border)
    let mut f = vec![0.0; 2 * 2 * 20];
    for b in 0..2 {
        for p in 0..20 {
            f[b * 40 + p] = 1.0;
        }
    }
    let flow = Tensor::from_vec(f, &[2, 2, 4, 5]);
    let z = img.flow_warp(&flow, Padding::Zeros).to_vec();
    let e = img.flow_warp(&flow, Padding::Border).to_vec();
    let x = img.data();
    for r in 0..2 * 3 * 4 {
        for u in 0..5 {
            let i = r * 5 + u;
            if u < 4 {
                assert_eq!((z[i], e[i]), (x[i + 1], x[i + 1]));
            } else {
                assert_eq!((z[i], e[i]), (0.0, x[i]));
            }
        }
    }
}

#[test]
fn border_gradient_is_zero_at_and_beyond_the_border() {
    // PyTorch clip_coordinates_set_grad: d(clamp)/dx = 0 at x ≤ 0 and x ≥ W − 1
    let img = Tensor::<f64>::from_vec(values(12, 4), &[1, 1, 3, 4]);
    // pixel (0,0) sampled at x = 0 exactly (dx = 0, on the border), pixel (0,3) at x = 5 (beyond)
    let mut f = vec![0.0; 2 * 12];
    f[3] = 2.0;
    f[12 + 1] = 0.5; // pixel (0,1): y = 0.5, inside
    let flow = Tensor::from_vec(f, &[1, 2, 3, 4]).requires_grad();
    img.flow_warp(&flow, Padding::Border).sum().backward();
    let g = flow.grad().unwrap().to_vec();
    assert_eq!(g[0], 0.0, "∂/∂dx at x = 0 must be 0 in border mode");
    assert_eq!(g[12], 0.0, "∂/∂dy at y = 0 must be 0 in border mode");
    assert_eq!(g[3], 0.0, "∂/∂dx beyond the border must be 0");
    assert!(g[12 + 1] != 0.0, "∂/∂dy strictly inside must flow");
}

#[test]
fn large_inputs_take_the_parallel_path_correctly() {
    // 1×3×48×64: enough samples for the rayon branches; directional checks. Positions: a
    // smooth flow whose fractional parts are kept in [0.05, 0.95] (see `coords`).
    let (n, c, h, w) = (1, 3, 48, 64);
    let img = Tensor::<f64>::from_vec(values(n * c * h * w, 5), &[n, c, h, w]);
    let r = values(2 * n * h * w, 6);
    let frac = |v: f64| 0.05 + 0.9 * (v + 1.0) / 2.0;
    let xs: Vec<f64> = (0..h * w)
        .map(|p| (p % w) as f64 + (3.0 * r[p]).floor() + frac(r[p]))
        .collect();
    let ys: Vec<f64> = (0..h * w)
        .map(|p| (p / w) as f64 + (3.0 * r[h * w + p]).floor() + frac(r[h * w + p]))
        .collect();
    let flow = flow_from(&xs, &ys, n, h, w);
    let opts = GradcheckOptions::directional(3);
    for pad in [Padding::Zeros, Padding::Border] {
        gradcheck(
            |t| t[0].flow_warp(&t[1], pad),
            &[img.clone(), flow.clone()],
            &opts,
        )
        .unwrap();
    }
}

// ---- PyTorch reference vectors (f32) ------------------------------------------------------

fn padding_param(c: &Value) -> Padding {
    match c["params"]["padding_mode"].as_str().unwrap() {
        "zeros" => Padding::Zeros,
        "border" => Padding::Border,
        m => panic!("unknown padding {m}"),
    }
}

#[test]
fn grid_sample_json_matches_pytorch_in_f32() {
    let fx = fixture("grid_sample.json");
    for c in fx["cases"].as_array().unwrap() {
        let name = c["name"].as_str().unwrap();
        let pad = padding_param(c);
        let img: Tensor<f32> = tensor(&c["inputs"]["input"]);
        let grid: Tensor<f32> = tensor(&c["inputs"]["grid"]);
        let want = tensor::<f64>(&c["outputs"]["y"]).to_vec();
        if c.get("grads").is_none() {
            // forward only: exact pixel centres, the image edges (±1) and far-outside points
            let y = img.grid_sample(&grid, pad).to_f64_vec();
            let ey = assert_close(&format!("{name} y"), &y, &want, 1e-5);
            eprintln!("{name}: max rel err y {ey:.2e}");
            continue;
        }
        let cot: Tensor<f32> = tensor(&c["inputs"]["cot_y"]);
        let (y, g) = f32_vjp(&[img, grid], &cot, |t| t[0].grid_sample(&t[1], pad));
        let ey = assert_close(&format!("{name} y"), &y, &want, 1e-5);
        let ei = assert_close(
            &format!("{name} grad_input"),
            &g[0],
            &tensor::<f64>(&c["grads"]["grad_input"]).to_vec(),
            1e-4,
        );
        let eg = assert_close(
            &format!("{name} grad_grid"),
            &g[1],
            &tensor::<f64>(&c["grads"]["grad_grid"]).to_vec(),
            1e-4,
        );
        eprintln!("{name}: max rel err y {ey:.2e}, grad_input {ei:.2e}, grad_grid {eg:.2e}");
    }
}

#[test]
fn flow_warp_json_matches_pytorch_in_f32() {
    let fx = fixture("flow_warp.json");
    for c in fx["cases"].as_array().unwrap() {
        let name = c["name"].as_str().unwrap();
        let pad = padding_param(c);
        let img: Tensor<f32> = tensor(&c["inputs"]["img"]);
        let flow: Tensor<f32> = tensor(&c["inputs"]["flow"]);
        let cot: Tensor<f32> = tensor(&c["inputs"]["cot_y"]);
        let (y, g) = f32_vjp(&[img, flow], &cot, |t| t[0].flow_warp(&t[1], pad));
        check_f32_vjp(name, c, &y, &g, &["grad_img", "grad_flow"]);
    }
}

// ---- misuse ---------------------------------------------------------------------------------

#[test]
#[should_panic(
    expected = "flow_warp: flow of shape [2, 3, 4, 5] does not match image of shape [2, 3, 4, 5] (expected [2, 2, 4, 5])"
)]
fn flow_warp_needs_two_flow_channels() {
    Tensor::<f32>::zeros(&[2, 3, 4, 5]).flow_warp(&Tensor::zeros(&[2, 3, 4, 5]), Padding::Zeros);
}

#[test]
#[should_panic(
    expected = "flow_warp: flow of shape [1, 2, 4, 6] does not match image of shape [1, 3, 4, 5]"
)]
fn flow_warp_needs_matching_sizes() {
    Tensor::<f32>::zeros(&[1, 3, 4, 5]).flow_warp(&Tensor::zeros(&[1, 2, 4, 6]), Padding::Border);
}

#[test]
#[should_panic(
    expected = "grid_sample: grid of shape [2, 4, 4, 2] does not match image of shape [1, 3, 4, 5]"
)]
fn grid_sample_needs_the_batch_to_match() {
    Tensor::<f32>::zeros(&[1, 3, 4, 5]).grid_sample(&Tensor::zeros(&[2, 4, 4, 2]), Padding::Zeros);
}

#[test]
#[should_panic(expected = "flow_warp: expected a 4-d tensor, got shape [3, 4, 5]")]
fn flow_warp_rejects_rank_3() {
    Tensor::<f32>::zeros(&[3, 4, 5]).flow_warp(&Tensor::zeros(&[2, 4, 5]), Padding::Zeros);
}
