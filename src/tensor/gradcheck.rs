//! Gradient checking against central finite differences in `f64` — part of the product, for
//! checking your own ops and losses (as `torch.autograd.gradcheck`).
//!
//! For `y = f(x₁, …, xₙ)` and a fixed random cotangent `c` (seeded), the scalar
//! `s(x) = Σ c ⊙ f(x)` is differentiated twice: by the tape (`backward`) and by central
//! differences `(s(x + εeᵢ) − s(x − εeᵢ)) / 2ε`, summed as `Σ c ⊙ (f(x + εeᵢ) − f(x − εeᵢ)) / 2ε`
//! so that unmoved outputs add no round-off, for every input element `i` (or, in the
//! directional variant, along `k` random directions `v`: `⟨∇s, v⟩` against
//! `(s(x + εv) − s(x − εv)) / 2ε`, which costs 2k evaluations whatever the input size).
//! [`Stencil::FivePoint`] takes the fourth-order central difference instead.
//! The error of an entry is `|analytic − numeric| / max(|analytic|, |numeric|, floor)`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::Tensor;
use super::autograd::no_grad;

/// Settings of [`gradcheck`].
#[derive(Clone, Debug)]
pub struct GradcheckOptions {
    /// Finite-difference step.
    pub eps: f64,
    /// Largest accepted relative error.
    pub tol: f64,
    /// Denominator floor of the relative error (so that tiny gradients compare absolutely).
    pub floor: f64,
    /// Seed of the cotangent and of the random directions.
    pub seed: u64,
    /// `None`: every element of every input. `Some(k)`: `k` random directions per input.
    pub directions: Option<usize>,
    /// Which central difference estimates the derivative.
    pub stencil: Stencil,
}

/// The central-difference formula of [`gradcheck`], for a step `h = eps` along `v`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stencil {
    /// `(s(x + hv) − s(x − hv)) / 2h`: truncation error `h²·s‴/6`, 2 evaluations (the
    /// default).
    ThreePoint,
    /// `(8(s(x + hv) − s(x − hv)) − (s(x + 2hv) − s(x − 2hv))) / 12h`: truncation error
    /// `h⁴·s⁽⁵⁾/30`, 4 evaluations. For functions whose outputs carry more round-off than
    /// `ulp` (ill-conditioned ones, such as SSIM's variances `E[x²] − μ²`): the step can then
    /// be 10–100× larger, and the round-off, `∝ 1/h`, that much smaller. The samples must
    /// stay `2h` away from kinks.
    FivePoint,
}

impl Default for GradcheckOptions {
    fn default() -> Self {
        GradcheckOptions {
            eps: 1e-6,
            tol: 1e-6,
            floor: 1e-3,
            seed: 0,
            directions: None,
            stencil: Stencil::ThreePoint,
        }
    }
}

impl GradcheckOptions {
    /// The directional variant with `k` random directions per input (for large inputs).
    pub fn directional(k: usize) -> Self {
        GradcheckOptions {
            directions: Some(k),
            ..Self::default()
        }
    }

    /// The five-point stencil ([`Stencil::FivePoint`]) with step `eps`, for ill-conditioned
    /// functions (see there).
    pub fn five_point(eps: f64) -> Self {
        GradcheckOptions {
            eps,
            stencil: Stencil::FivePoint,
            ..Self::default()
        }
    }
}

/// The outcome of a passing check.
#[derive(Clone, Debug)]
pub struct GradcheckReport {
    /// Largest relative error seen.
    pub max_rel_error: f64,
    /// Number of compared entries (elements or directions).
    pub checked: usize,
}

/// A failing check: where the largest disagreement is.
#[derive(Clone, Debug, thiserror::Error)]
#[error(
    "gradcheck failed: input {input}, entry {entry}: analytic {analytic:.12e} vs numeric {numeric:.12e} \
     (relative error {rel_error:.3e} > tol {tol:.1e})"
)]
pub struct GradcheckError {
    /// Which input.
    pub input: usize,
    /// Which element (or direction).
    pub entry: usize,
    /// The tape's value.
    pub analytic: f64,
    /// The finite-difference value.
    pub numeric: f64,
    /// Their relative error.
    pub rel_error: f64,
    /// The tolerance.
    pub tol: f64,
}

/// Checks the tape's gradient of `f` at `inputs` against central differences (see the module
/// docs). Inputs are used as constants (their own `requires_grad` is ignored).
pub fn gradcheck<F>(
    f: F,
    inputs: &[Tensor<f64>],
    opts: &GradcheckOptions,
) -> Result<GradcheckReport, GradcheckError>
where
    F: Fn(&[Tensor<f64>]) -> Tensor<f64>,
{
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let consts: Vec<Tensor<f64>> = inputs.iter().map(|t| t.detach()).collect();
    let shape = no_grad(|| f(&consts)).shape().to_vec();
    let cot = Tensor::<f64>::rand_uniform(&shape, -1.0, 1.0, &mut rng);
    // `s(x + εv) − s(x − εv)` as `Σ c ⊙ (f(x + εv) − f(x − εv))`: outputs that the step
    // leaves unchanged then contribute exactly zero, so the round-off is that of the outputs
    // that move, not `ulp(s)` — which, over 2ε, can reach 1e-9 when `s` sums many outputs.
    let ds = |plus: &[Tensor<f64>], minus: &[Tensor<f64>]| -> f64 {
        no_grad(|| {
            let (yp, ym) = (f(plus), f(minus));
            yp.data()
                .iter()
                .zip(ym.data())
                .zip(cot.data())
                .map(|((p, m), c)| c * (p - m))
                .sum()
        })
    };

    // analytic
    let leaves: Vec<Tensor<f64>> = consts.iter().map(|t| t.detach().requires_grad()).collect();
    let y = f(&leaves);
    assert_eq!(
        y.shape(),
        &shape[..],
        "gradcheck: f returned shapes that differ between calls"
    );
    if y.needs_grad() {
        y.backward_with(cot.clone());
    }
    let analytic: Vec<Vec<f64>> = leaves
        .iter()
        .map(|l| {
            l.grad()
                .map(|g| g.to_vec())
                .unwrap_or_else(|| vec![0.0; l.numel()])
        })
        .collect();

    let rel = |a: f64, n: f64| (a - n).abs() / a.abs().max(n.abs()).max(opts.floor);
    let mut worst = GradcheckReport {
        max_rel_error: 0.0,
        checked: 0,
    };
    let fail = |input, entry, a: f64, n: f64| GradcheckError {
        input,
        entry,
        analytic: a,
        numeric: n,
        rel_error: rel(a, n),
        tol: opts.tol,
    };
    for (i, x) in consts.iter().enumerate() {
        let entries = match opts.directions {
            None => x.numel(),
            Some(k) => k,
        };
        for e in 0..entries {
            let dir: Vec<f64> = match opts.directions {
                None => (0..x.numel())
                    .map(|j| if j == e { 1.0 } else { 0.0 })
                    .collect(),
                Some(_) => (0..x.numel()).map(|_| rng.gen_range(-1.0..1.0)).collect(),
            };
            let shifted = |step: f64| -> Vec<Tensor<f64>> {
                let mut xs = consts.clone();
                let v: Vec<f64> = x
                    .data()
                    .iter()
                    .zip(&dir)
                    .map(|(a, d)| a + step * d)
                    .collect();
                xs[i] = Tensor::from_vec(v, x.shape());
                xs
            };
            let h = opts.eps;
            let numeric = match opts.stencil {
                Stencil::ThreePoint => ds(&shifted(h), &shifted(-h)) / (2.0 * h),
                Stencil::FivePoint => {
                    (8.0 * ds(&shifted(h), &shifted(-h))
                        - ds(&shifted(2.0 * h), &shifted(-2.0 * h)))
                        / (12.0 * h)
                }
            };
            let a: f64 = analytic[i].iter().zip(&dir).map(|(g, d)| g * d).sum();
            let r = rel(a, numeric);
            worst.checked += 1;
            if r.is_nan() || r > opts.tol {
                return Err(fail(i, e, a, numeric));
            }
            worst.max_rel_error = worst.max_rel_error.max(r);
        }
    }
    Ok(worst)
}
