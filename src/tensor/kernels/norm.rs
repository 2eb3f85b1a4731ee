//! Slice kernels for batch normalisation over a contiguous `N × C × S` buffer (`S` = the
//! product of the spatial axes: `H·W` for 4-D, `D·H·W` for 5-D). Channel statistics are
//! accumulated in `f64` (two passes: mean, then squared deviations) so that f32 training gets
//! the same statistics as an f64 reference up to the final rounding.

use rayon::prelude::*;

use crate::tensor::Element;
use crate::tensor::kernels::par::{PAR_MIN_WORK, for_each_plane, map_planes};

/// The `N × C × S` view of a batch-norm input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NormDims {
    pub n: usize,
    pub c: usize,
    pub s: usize,
}

impl NormDims {
    /// Number of values per channel, `M = N·S`.
    pub fn per_channel(&self) -> usize {
        self.n * self.s
    }
}

fn per_channel_f64<R: Send>(dims: NormDims, f: impl Fn(usize) -> R + Sync + Send) -> Vec<R> {
    if dims.n * dims.c * dims.s >= PAR_MIN_WORK && dims.c > 1 {
        (0..dims.c).into_par_iter().map(f).collect()
    } else {
        (0..dims.c).map(f).collect()
    }
}

/// Lanes of independent f64 partial sums in [`sum_pairs_f64`]: a single running sum is one long
/// chain of dependent additions the compiler may not reorder, so it neither vectorises nor
/// pipelines; eight partial sums do both, and the result is as accurate (still f64).
const LANES: usize = 8;

/// `Σ_i f(a_i)` in f64, in [`LANES`] partial sums.
#[inline]
fn sum_f64<T: Element>(a: &[T], f: impl Fn(f64) -> f64) -> f64 {
    sum_pairs_f64(a, a, |v, _| f(v))
}

/// `Σ_i f(a_i, b_i)` in f64 over two equal-length slices, in [`LANES`] partial sums.
#[inline]
fn sum_pairs_f64<T: Element>(a: &[T], b: &[T], f: impl Fn(f64, f64) -> f64) -> f64 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f64; LANES];
    let (ac, bc) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ar, br) = (ac.remainder(), bc.remainder());
    for (ca, cb) in ac.zip(bc) {
        for l in 0..LANES {
            acc[l] += f(ca[l].as_f64(), cb[l].as_f64());
        }
    }
    let mut tail = 0.0f64;
    for (x, y) in ar.iter().zip(br) {
        tail += f(x.as_f64(), y.as_f64());
    }
    acc.iter().sum::<f64>() + tail
}

/// Per-channel mean and **biased** variance: `μ_c = (1/M) Σ_{n,s} x[n,c,s]`,
/// `σ²_c = (1/M) Σ (x − μ_c)²`, `M = N·S`, accumulated in f64.
pub fn channel_mean_var<T: Element>(x: &[T], dims: NormDims) -> (Vec<f64>, Vec<f64>) {
    let NormDims { n, c, s } = dims;
    assert_eq!(x.len(), n * c * s, "channel_mean_var: buffer length");
    let m = (n * s) as f64;
    let stats = per_channel_f64(dims, |ch| {
        let plane = |b: usize| &x[(b * c + ch) * s..(b * c + ch + 1) * s];
        let sum: f64 = (0..n).map(|b| sum_f64(plane(b), |v| v)).sum();
        let mean = sum / m;
        let sq: f64 = (0..n)
            .map(|b| {
                sum_f64(plane(b), |v| {
                    let d = v - mean;
                    d * d
                })
            })
            .sum();
        (mean, sq / m)
    });
    stats.into_iter().unzip()
}

/// Per-channel affine map `y[n,c,s] = scale[c]·(x[n,c,s] − center[c]) + shift[c]`.
pub fn channel_affine<T: Element>(
    x: &[T],
    dims: NormDims,
    center: &[T],
    scale: &[T],
    shift: &[T],
) -> Vec<T> {
    let NormDims { n, c, s } = dims;
    assert_eq!(x.len(), n * c * s, "channel_affine: buffer length");
    assert!(
        center.len() == c && scale.len() == c && shift.len() == c,
        "channel_affine: per-channel lengths"
    );
    map_planes(x, s, |p| {
        let ch = p % c;
        let (m, a, b) = (center[ch], scale[ch], shift[ch]);
        move |v| a * (v - m) + b
    })
}

/// Per-channel gradient sums `(Σ_{n,s} g, Σ_{n,s} g·x̂)` with `x̂ = (x − μ_c)·inv_std_c`,
/// accumulated in f64: the gradients of β and γ.
pub fn channel_grad_sums<T: Element>(
    g: &[T],
    x: &[T],
    dims: NormDims,
    mean: &[T],
    inv_std: &[T],
) -> (Vec<f64>, Vec<f64>) {
    let NormDims { n, c, s } = dims;
    assert!(
        g.len() == n * c * s && x.len() == g.len(),
        "channel_grad_sums: buffer lengths"
    );
    let sums = per_channel_f64(dims, |ch| {
        let (mu, is) = (mean[ch].as_f64(), inv_std[ch].as_f64());
        let (mut sg, mut sgx) = (0.0f64, 0.0f64);
        for b in 0..n {
            let r = (b * c + ch) * s..(b * c + ch + 1) * s;
            let (gp, xp) = (&g[r.clone()], &x[r]);
            sg += sum_f64(gp, |gv| gv);
            sgx += sum_pairs_f64(gp, xp, |gv, xv| gv * (xv - mu));
        }
        (sg, sgx * is)
    });
    sums.into_iter().unzip()
}

/// Batch-norm input gradient in the form
/// `∂x[n,c,s] = cg[c]·g[n,c,s] + c0[c] + cx[c]·(x[n,c,s] − μ[c])`.
///
/// Training mode (batch statistics, `M = N·S`, `a = γ·inv_std`):
/// `∂x = a·(g − Σg/M − x̂·Σ(g·x̂)/M)`, i.e. `cg = a`, `c0 = −a·Σg/M`,
/// `cx = −a·inv_std·Σ(g·x̂)/M`. Eval mode (constant running statistics): `cg = a`, `c0 = cx = 0`.
pub fn batch_norm_input_grad<T: Element>(
    g: &[T],
    x: &[T],
    dims: NormDims,
    mean: &[T],
    cg: &[T],
    c0: &[T],
    cx: &[T],
) -> Vec<T> {
    let NormDims { n, c, s } = dims;
    assert!(
        g.len() == n * c * s && x.len() == g.len(),
        "batch_norm_input_grad: buffer lengths"
    );
    let mut dx = vec![T::zero(); g.len()];
    for_each_plane(&mut dx, s, g.len(), |p, dp| {
        let ch = p % c;
        let (mu, a, b, k) = (mean[ch], cg[ch], c0[ch], cx[ch]);
        let r = p * s..(p + 1) * s;
        for ((o, &gv), &xv) in dp.iter_mut().zip(&g[r.clone()]).zip(&x[r]) {
            *o = a * gv + b + k * (xv - mu);
        }
    });
    dx
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_and_gradient_identities() {
        let dims = NormDims { n: 3, c: 2, s: 5 };
        let x: Vec<f64> = (0..30)
            .map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.3 + (i / 5 % 2) as f64 * 10.0)
            .collect();
        let (mean, var) = channel_mean_var(&x, dims);
        for ch in 0..2 {
            let vals: Vec<f64> = (0..3)
                .flat_map(|b| x[(b * 2 + ch) * 5..(b * 2 + ch + 1) * 5].to_vec())
                .collect();
            let m = vals.iter().sum::<f64>() / 15.0;
            let v = vals.iter().map(|a| (a - m) * (a - m)).sum::<f64>() / 15.0;
            assert!((mean[ch] - m).abs() < 1e-12 && (var[ch] - v).abs() < 1e-12);
        }
        // the training-mode input gradient is orthogonal to constants and to x̂ per channel
        let g: Vec<f64> = (0..30).map(|i| ((i * 13 % 7) as f64) - 3.0).collect();
        // eps = 0 here: with eps > 0 the x̂-orthogonality holds only up to var/(var+eps)
        let inv: Vec<f64> = var.iter().map(|v| 1.0 / v.sqrt()).collect();
        let gamma = [1.5, -0.5];
        let (sg, sgx) = channel_grad_sums(&g, &x, dims, &mean, &inv);
        let m = 15.0;
        let cg: Vec<f64> = (0..2).map(|c| gamma[c] * inv[c]).collect();
        let c0: Vec<f64> = (0..2).map(|c| -cg[c] * sg[c] / m).collect();
        let cx: Vec<f64> = (0..2).map(|c| -cg[c] * inv[c] * sgx[c] / m).collect();
        let dx = batch_norm_input_grad(&g, &x, dims, &mean, &cg, &c0, &cx);
        #[allow(clippy::needless_range_loop)] // ch indexes dx's layout, not just mean
        for ch in 0..2 {
            let mut s0 = 0.0;
            let mut s1 = 0.0;
            for b in 0..3 {
                for k in 0..5 {
                    let i = (b * 2 + ch) * 5 + k;
                    s0 += dx[i];
                    s1 += dx[i] * (x[i] - mean[ch]);
                }
            }
            assert!(s0.abs() < 1e-10 && s1.abs() < 1e-9, "{s0} {s1}");
        }
    }
}
