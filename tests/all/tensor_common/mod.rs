//! Helpers shared by the tests/tensor_*.rs op tests: PyTorch fixture loading, tolerance
//! checks and deterministic generators.
#![allow(dead_code)]

pub use resflow::tensor::{Element, GradcheckOptions, Tensor, gradcheck};
pub use serde_json::Value;

/// A PyTorch reference file from `tests/fixtures/torch/` (see its README for conventions).
pub fn fixture(file: &str) -> Value {
    let path = format!("{}/tests/fixtures/torch/{file}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// The case called `name` of a fixture.
pub fn case<'a>(fx: &'a Value, name: &str) -> &'a Value {
    fx["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .unwrap_or_else(|| panic!("no case {name}"))
}

/// A `{"shape", "data"}` entry as a tensor (inputs are exact f32 values written as decimals).
pub fn tensor<T: Element>(v: &Value) -> Tensor<T> {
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
pub fn assert_close(what: &str, got: &[f64], want: &[f64], rtol: f64) -> f64 {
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

/// Checks an [`f32_vjp`] result against fixture case `c`: the output `y` against
/// `outputs.y` (rtol 1e-5) and `grads[i]` against `grads.<names[i]>` (rtol 1e-4); prints the
/// largest relative errors under `name`.
pub fn check_f32_vjp(name: &str, c: &Value, y: &[f64], grads: &[Vec<f64>], names: &[&str]) {
    assert_eq!(grads.len(), names.len(), "{name}: gradients vs names");
    let want = |v: &Value| tensor::<f64>(v).to_vec();
    let ey = assert_close(&format!("{name} y"), y, &want(&c["outputs"]["y"]), 1e-5);
    let mut report = format!("{name}: max rel err y {ey:.2e}");
    for (g, n) in grads.iter().zip(names) {
        let e = assert_close(&format!("{name} {n}"), g, &want(&c["grads"][*n]), 1e-4);
        report.push_str(&format!(", {n} {e:.2e}"));
    }
    eprintln!("{report}");
}

/// f32 forward and vector-Jacobian product of `f` at the fixture's inputs: returns
/// `(output, grads)` where `grads[i]` is `d/d input_i Σ cot · f(inputs)`.
pub fn f32_vjp(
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
pub fn check_grad(what: &str, inputs: &[Tensor<f64>], f: impl Fn(&[Tensor<f64>]) -> Tensor<f64>) {
    let opts = GradcheckOptions::default();
    if let Err(e) = gradcheck(f, inputs, &opts) {
        panic!("{what}: {e}");
    }
}

/// `⟨A x, y⟩ = ⟨x, Aᵀ y⟩` in f64 for a linear `a`, with `Aᵀ y` from the tape.
pub fn check_adjoint(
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
pub fn values(n: usize, seed: u64) -> Vec<f64> {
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

/// The case `name` of the fixture `file` (an owned copy).
pub fn fixture_case(file: &str, name: &str) -> Value {
    case(&fixture(file), name).clone()
}

/// The `data` of a `{"shape", "data"}` fixture entry.
pub fn data_of(t: &Value) -> Vec<f64> {
    t["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// The f32 tensor of a fixture entry (decimals parsed as f64, then cast to f32 exactly).
pub fn t32(t: &Value) -> Tensor<f32> {
    tensor::<f32>(t)
}

/// NumPy's `allclose`: every `|got − want| ≤ atol + rtol·|want|`; prints the worst fraction
/// of the tolerance used.
pub fn allclose(what: &str, got: &[f64], want: &[f64], rtol: f64, atol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let mut worst = 0.0f64;
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= atol + rtol * w.abs(),
            "{what}[{i}]: got {g}, want {w} (rtol {rtol}, atol {atol})"
        );
        worst = worst.max((g - w).abs() / (atol + rtol * w.abs()));
    }
    eprintln!("{what}: worst error {worst:.3} of tolerance");
}
