//! Padding: f64 gradient checks and adjointness (proptest) of zero and reflection padding of
//! the last two axes and of per-axis zero padding; PyTorch's `'reflect'` convention by hand;
//! misuse panics.
#![allow(dead_code)]

use proptest::prelude::*;
use resflow::tensor::PadMode;

// ---- shared test helpers (each test file is its own crate, so they are repeated) ----------

use resflow::tensor::{Element, GradcheckOptions, Tensor, gradcheck};
use serde_json::Value;

/// A PyTorch reference file from `tests/fixtures/torch/` (see its README for conventions).
fn fixture(file: &str) -> Value {
    let path = format!("{}/tests/fixtures/torch/{file}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// The case called `name` of a fixture.
fn case<'a>(fx: &'a Value, name: &str) -> &'a Value {
    fx["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no case {name}"))
}

/// A `{"shape", "data"}` entry as a tensor (inputs are exact f32 values written as decimals).
fn tensor<T: Element>(v: &Value) -> Tensor<T> {
    let shape: Vec<usize> = v["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_u64().unwrap() as usize)
        .collect();
    let data: Vec<f64> = v["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Tensor::from_f64s(&data, &shape)
}

/// `allclose` with a scale-relative absolute floor: every `|got − want| ≤ rtol·(|want| + max|want|·1e-1)`.
/// Returns the largest `|got − want| / (|want| + max|want|·1e-1)` for the report.
fn assert_close(what: &str, got: &[f64], want: &[f64], rtol: f64) -> f64 {
    assert_eq!(
        got.len(),
        want.len(),
        "{what}: {} values vs {} expected",
        got.len(),
        want.len()
    );
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs())) * 1e-1;
    let mut worst = 0.0f64;
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let e = (g - w).abs() / (w.abs() + scale).max(f64::MIN_POSITIVE);
        assert!(
            e <= rtol,
            "{what}[{i}]: got {g}, want {w} (relative error {e:.3e} > {rtol:.0e})"
        );
        worst = worst.max(e);
    }
    worst
}

/// f32 forward and vector-Jacobian product of `f` at the fixture's inputs: returns
/// `(output, grads)` where `grads[i]` is `d/d input_i Σ cot · f(inputs)`.
fn f32_vjp(
    inputs: &[Tensor<f32>],
    cot: &Tensor<f32>,
    f: impl Fn(&[Tensor<f32>]) -> Tensor<f32>,
) -> (Vec<f64>, Vec<Vec<f64>>) {
    let leaves: Vec<Tensor<f32>> = inputs.iter().map(|t| t.detach().requires_grad()).collect();
    let y = f(&leaves);
    let out = y.to_f64_vec();
    y.backward_with(cot.clone());
    (
        out,
        leaves
            .iter()
            .map(|l| l.grad().expect("no gradient reached an input").to_f64_vec())
            .collect(),
    )
}

/// Gradient check in f64 (relative error ≤ 1e-6) of `f` at `inputs`.
fn check_grad(what: &str, inputs: &[Tensor<f64>], f: impl Fn(&[Tensor<f64>]) -> Tensor<f64>) {
    let opts = GradcheckOptions::default();
    if let Err(e) = gradcheck(f, inputs, &opts) {
        panic!("{what}: {e}");
    }
}

/// `⟨A x, y⟩ = ⟨x, Aᵀ y⟩` in f64 for a linear `a`, with `Aᵀ y` from the tape.
fn check_adjoint(
    what: &str,
    x: &Tensor<f64>,
    y: &Tensor<f64>,
    a: impl Fn(&Tensor<f64>) -> Tensor<f64>,
) {
    let xl = x.detach().requires_grad();
    let ax = a(&xl);
    assert_eq!(
        ax.shape(),
        y.shape(),
        "{what}: A x and y have different shapes"
    );
    ax.backward_with(y.clone());
    let aty = xl.grad().expect("no gradient");
    let lhs: f64 = ax.data().iter().zip(y.data()).map(|(p, q)| p * q).sum();
    let rhs: f64 = x.data().iter().zip(aty.data()).map(|(p, q)| p * q).sum();
    let scale = ax
        .data()
        .iter()
        .zip(y.data())
        .map(|(p, q)| (p * q).abs())
        .sum::<f64>()
        .max(1e-300);
    assert!(
        (lhs - rhs).abs() <= 1e-12 * scale,
        "{what}: <Ax, y> = {lhs} but <x, A^T y> = {rhs}"
    );
}

/// Deterministic values in [-1, 1) (a splitmix walk), for tests outside proptest.
fn values(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
        })
        .collect()
}

/// `(shape (N,C,H,W), [top, bottom, left, right], x)` with reflection-valid pads (< H, W).
fn pad_case() -> impl Strategy<Value = (Vec<usize>, [usize; 4], Vec<f64>)> {
    (1usize..3, 1usize..3, 1usize..6, 1usize..6)
        .prop_flat_map(|(n, c, h, w)| (Just(vec![n, c, h, w]), [0..h, 0..h, 0..w, 0..w]))
        .prop_flat_map(|(shape, pads)| {
            let n: usize = shape.iter().product();
            (
                Just(shape),
                Just(pads),
                prop::collection::vec(-1.0f64..1.0, n),
            )
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, failure_persistence: None, ..ProptestConfig::default() })]

    // Padding is linear (no kinks): any values do.
    #[test]
    fn pad2d_gradcheck_and_adjoint((shape, pads, x) in pad_case(), reflect in any::<bool>()) {
        let mode = if reflect { PadMode::Reflect } else { PadMode::Zeros };
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("pad2d", std::slice::from_ref(&x), |t| t[0].pad2d(pads, mode));
        let ys = x.pad2d(pads, mode).shape().to_vec();
        prop_assert_eq!(&ys, &vec![shape[0], shape[1], shape[2] + pads[0] + pads[1], shape[3] + pads[2] + pads[3]]);
        let y = Tensor::from_vec(values(ys.iter().product(), 1), &ys);
        check_adjoint("pad2d", &x, &y, |t| t.pad2d(pads, mode));
    }

    #[test]
    fn pad_zeros_gradcheck_and_adjoint(
        (shape, pads, x) in prop::collection::vec(1usize..4, 1..5).prop_flat_map(|shape| {
            let r = shape.len();
            let n: usize = shape.iter().product();
            (Just(shape), prop::collection::vec((0usize..3, 0usize..3), r), prop::collection::vec(-1.0f64..1.0, n))
        })
    ) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("pad_zeros", std::slice::from_ref(&x), |t| t[0].pad_zeros(&pads));
        let y0 = x.pad_zeros(&pads);
        let y = Tensor::from_vec(values(y0.numel(), 2), y0.shape());
        check_adjoint("pad_zeros", &x, &y, |t| t.pad_zeros(&pads));
        // the crop of the padded tensor is the input
        let mut back = y0.clone();
        for (a, &(b, _)) in pads.iter().enumerate() {
            back = back.narrow(a, b, shape[a]);
        }
        prop_assert_eq!(back.to_vec(), x.to_vec());
    }
}

#[test]
fn reflect_does_not_repeat_the_edge() {
    // [a b c] → b a b c b (pad 1) and c b a b c b a (pad 2), as PyTorch 'reflect'
    let x = Tensor::<f64>::from_vec(vec![1.0, 2.0, 3.0], &[1, 1, 1, 3]);
    assert_eq!(
        x.pad2d([0, 0, 1, 1], PadMode::Reflect).to_vec(),
        vec![2.0, 1.0, 2.0, 3.0, 2.0]
    );
    assert_eq!(
        x.pad2d([0, 0, 2, 2], PadMode::Reflect).to_vec(),
        vec![3.0, 2.0, 1.0, 2.0, 3.0, 2.0, 1.0]
    );
    // rows too, and the corners mirror both ways
    let x = Tensor::<f64>::from_vec(vec![1.0, 2.0, 3.0, 4.0], &[1, 1, 2, 2]);
    let y = x.pad2d([1, 1, 1, 1], PadMode::Reflect);
    assert_eq!(y.shape(), &[1, 1, 4, 4]);
    assert_eq!(
        y.to_vec(),
        vec![
            4., 3., 4., 3., 2., 1., 2., 1., 4., 3., 4., 3., 2., 1., 2., 1.
        ]
    );
    // zeros mode
    let z = x.pad2d([1, 0, 0, 2], PadMode::Zeros);
    assert_eq!(
        z.to_vec(),
        vec![0., 0., 0., 0., 1., 2., 0., 0., 3., 4., 0., 0.]
    );
    // gradient of the reflection: interior pixels collect their mirror images
    let xl = x.detach().requires_grad();
    xl.pad2d([1, 1, 1, 1], PadMode::Reflect).sum().backward();
    assert_eq!(xl.grad().unwrap().to_vec(), vec![4.0, 4.0, 4.0, 4.0]);
}

#[test]
fn large_inputs_take_the_parallel_path_correctly() {
    let x = Tensor::<f64>::from_vec(values(2 * 8 * 30 * 40, 3), &[2, 8, 30, 40]);
    let opts = GradcheckOptions::directional(3);
    gradcheck(
        |t| t[0].pad2d([1, 1, 1, 1], PadMode::Reflect),
        std::slice::from_ref(&x),
        &opts,
    )
    .unwrap();
    gradcheck(|t| t[0].pad2d([2, 0, 3, 1], PadMode::Zeros), &[x], &opts).unwrap();
}

// ---- misuse ---------------------------------------------------------------------------------

#[test]
#[should_panic(
    expected = "pad2d: reflection pads [top, bottom, left, right] = [0, 0, 3, 0] must be smaller than the padded axes of shape [1, 1, 4, 3]"
)]
fn reflect_pad_must_be_smaller_than_the_axis() {
    Tensor::<f32>::zeros(&[1, 1, 4, 3]).pad2d([0, 0, 3, 0], PadMode::Reflect);
}

#[test]
#[should_panic(expected = "pad_zeros: 2 (before, after) pairs given for shape [1, 2, 3]")]
fn pad_zeros_needs_one_pair_per_axis() {
    Tensor::<f32>::zeros(&[1, 2, 3]).pad_zeros(&[(1, 1), (0, 0)]);
}
