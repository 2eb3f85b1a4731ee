//! Softmax family: `softmax(axis)`, `log_softmax(axis)` and the fused PSMNet
//! `disparity_regression(axis)` (soft-argmax `Σ_d d·softmax(x)_d`).
//!
//! A tensor is viewed as `outer × len × inner` around the reduced axis. Kernels run in two
//! phases so that every memory access is contiguous whatever the axis: phase A computes
//! per-`(outer, inner)` statistics (max, sum of exponentials, …) walking `len` rows of `inner`
//! contiguous values; phase B maps every element with its statistic, in parallel over rows.
//! All are numerically stable (`x − max` before `exp`).
//!
//! Saved for backward: softmax and log-softmax keep their output only; the fused
//! disparity regression keeps its input (storage shared with the caller), its output and the
//! max and exp-sum per output element, and recomputes the probabilities in backward.
//!
//! Why a fused disparity regression: composed as `softmax → mul(d) → sum`, one PSMNet head
//! allocates two extra `B·D·H·W` volumes in forward (the probabilities and `d·p`) and three in
//! backward (the expanded sum gradient, the product gradient, the softmax gradient); the fused
//! op allocates only its `B·H·W` output in forward and one volume (the logits' gradient) in
//! backward. Both keep one volume for backward (composed: the probabilities; fused: the
//! logits). For `psmnet::full()` at 256×512, D = 192, one volume is 100 MB per image, so the
//! fused op saves about 200 MB of allocation in each pass, per head (three heads in training).

use rayon::prelude::*;

use super::Op;
use crate::tensor::kernels::par::PAR_MIN_WORK;
use crate::tensor::{Element, Tensor};

/// Flattened `outer × len × inner` view of a tensor around one axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct AxisView {
    pub outer: usize,
    pub len: usize,
    pub inner: usize,
}

impl AxisView {
    pub(crate) fn of(shape: &[usize], axis: usize) -> Self {
        AxisView {
            outer: shape[..axis].iter().product(),
            len: shape[axis],
            inner: shape[axis + 1..].iter().product(),
        }
    }
    fn numel(&self) -> usize {
        self.outer * self.len * self.inner
    }
}

/// Chunk of statistics handled by one task in phase A.
const STAT_CHUNK: usize = 512;

/// Phase A: `stat[o·inner + i] = f(&x[o, ·, i])` for a vector-at-a-time statistic. `f` gets the
/// input rows of one `(o, i-range)` segment: `f(o, i0, out)` fills `out[k]` for `i = i0 + k`.
fn phase_a<T: Element, const K: usize>(
    v: AxisView,
    f: impl Fn(usize, usize, &mut [[T; K]]) + Sync + Send,
) -> Vec<[T; K]> {
    let mut stat = vec![[T::zero(); K]; v.outer * v.inner];
    let seg = |base: usize, chunk: &mut [[T; K]]| {
        // a chunk may cross outer boundaries: split it there
        let mut k = 0;
        while k < chunk.len() {
            let flat = base + k;
            let (o, i0) = (flat / v.inner, flat % v.inner);
            let n = (v.inner - i0).min(chunk.len() - k);
            f(o, i0, &mut chunk[k..k + n]);
            k += n;
        }
    };
    if v.numel() >= PAR_MIN_WORK && stat.len() > 1 {
        stat.par_chunks_mut(STAT_CHUNK)
            .enumerate()
            .for_each(|(j, c)| seg(j * STAT_CHUNK, c));
    } else if !stat.is_empty() {
        seg(0, &mut stat);
    }
    stat
}

/// Phase B: `out[o, d, i] = f(o, d, i0.., row)` over the `outer·len` rows of `inner` values.
fn phase_b<T: Element>(v: AxisView, f: impl Fn(usize, usize, &mut [T]) + Sync + Send) -> Vec<T> {
    let mut out = vec![T::zero(); v.numel()];
    if v.inner == 0 || out.is_empty() {
        return out;
    }
    // rows are `inner` long; group short rows so a task has enough work
    let rows_per_task = (STAT_CHUNK / v.inner).max(1);
    let body = |t: usize, block: &mut [T]| {
        for (r, row) in block.chunks_mut(v.inner).enumerate() {
            let flat = t * rows_per_task + r;
            f(flat / v.len, flat % v.len, row);
        }
    };
    if v.numel() >= PAR_MIN_WORK {
        out.par_chunks_mut(rows_per_task * v.inner)
            .enumerate()
            .for_each(|(t, b)| body(t, b));
    } else {
        out.chunks_mut(rows_per_task * v.inner)
            .enumerate()
            .for_each(|(t, b)| body(t, b));
    }
    out
}

#[inline]
fn row<T>(x: &[T], v: AxisView, o: usize, d: usize) -> &[T] {
    let b = (o * v.len + d) * v.inner;
    &x[b..b + v.inner]
}

/// Per-`(o, i)` statistics `[m, s, r]`: `m = max_d x_d`, `s = Σ_d exp(x_d − m)` and, with
/// `with_mean`, `r = Σ_d d·exp(x_d − m) / s` (the soft-argmax). `m` and `s` are kept apart
/// (not folded into a log-sum-exp) so that `x − m` is formed before anything is rounded to
/// the magnitude of `x`: with f32 logits near 1000 a folded `x − lse` would lose ~5 digits.
fn exp_stats<T: Element>(x: &[T], v: AxisView, with_mean: bool) -> Vec<[T; 3]> {
    phase_a::<T, 3>(v, |o, i0, out| {
        // the statistics as three contiguous arrays while they accumulate, so that each pass
        // over a row is a loop over plain slices and vectorises
        let n = out.len();
        let mut m = [T::neg_infinity(); STAT_CHUNK];
        let mut s = [T::zero(); STAT_CHUNK];
        let mut r = [T::zero(); STAT_CHUNK];
        let (m, s, r) = (&mut m[..n], &mut s[..n], &mut r[..n]);
        for d in 0..v.len {
            for (mv, &e) in m.iter_mut().zip(&row(x, v, o, d)[i0..i0 + n]) {
                *mv = if e > *mv || e.is_nan() { e } else { *mv };
            }
        }
        // sum of exp (and of d·exp) relative to the max
        for d in 0..v.len {
            let xs = &row(x, v, o, d)[i0..i0 + n];
            if with_mean {
                let dd = T::of(d as f64);
                for (((sv, rv), &e), &mv) in s.iter_mut().zip(r.iter_mut()).zip(xs).zip(&*m) {
                    let p = (e - mv).fast_exp();
                    *sv += p;
                    *rv += dd * p;
                }
            } else {
                for ((sv, &e), &mv) in s.iter_mut().zip(xs).zip(&*m) {
                    *sv += (e - mv).fast_exp();
                }
            }
        }
        for (k, st) in out.iter_mut().enumerate() {
            *st = [m[k], s[k], if with_mean { r[k] / s[k] } else { T::zero() }];
        }
    })
}

/// `y = softmax(x)` (or `log_softmax` when `log`) along the middle axis of `v`:
/// `y_d = exp(x_d − m) / s`, `log y_d = (x_d − m) − ln s` ([`exp_stats`]).
pub(crate) fn softmax_forward<T: Element>(x: &[T], v: AxisView, log: bool) -> Vec<T> {
    assert_eq!(x.len(), v.numel(), "softmax_forward: buffer length");
    let st = exp_stats(x, v, false);
    // per output position: the max, and 1/s (softmax) or ln s (log-softmax), as plain arrays
    let m: Vec<T> = st.iter().map(|s| s[0]).collect();
    let k: Vec<T> = if log {
        st.iter().map(|s| s[1].ln()).collect()
    } else {
        st.iter().map(|s| T::one() / s[1]).collect()
    };
    phase_b(v, |o, d, out| {
        let xs = row(x, v, o, d);
        let (ms, ks) = (
            &m[o * v.inner..(o + 1) * v.inner],
            &k[o * v.inner..(o + 1) * v.inner],
        );
        if log {
            for (((y, &e), &mv), &lv) in out.iter_mut().zip(xs).zip(ms).zip(ks) {
                *y = (e - mv) - lv;
            }
        } else {
            for (((y, &e), &mv), &iv) in out.iter_mut().zip(xs).zip(ms).zip(ks) {
                *y = (e - mv).fast_exp() * iv;
            }
        }
    })
}

/// Softmax backward from the saved output: `∂x_d = y_d·(g_d − Σ_k g_k y_k)`; for
/// log-softmax (`y` = log-probabilities) `∂x_d = g_d − exp(y_d)·Σ_k g_k`.
pub(crate) fn softmax_backward<T: Element>(y: &[T], g: &[T], v: AxisView, log: bool) -> Vec<T> {
    assert!(
        y.len() == v.numel() && g.len() == y.len(),
        "softmax_backward: buffer lengths"
    );
    let st = phase_a::<T, 1>(v, |o, i0, out| {
        let n = out.len();
        for d in 0..v.len {
            let gs = &row(g, v, o, d)[i0..i0 + n];
            if log {
                for (s, &gv) in out.iter_mut().zip(gs) {
                    s[0] += gv;
                }
            } else {
                let ys = &row(y, v, o, d)[i0..i0 + n];
                for ((s, &gv), &yv) in out.iter_mut().zip(gs).zip(ys) {
                    s[0] += gv * yv;
                }
            }
        }
    });
    phase_b(v, |o, d, out| {
        let (ys, gs) = (row(y, v, o, d), row(g, v, o, d));
        let ss = &st[o * v.inner..(o + 1) * v.inner];
        if log {
            for (((dx, &yv), &gv), s) in out.iter_mut().zip(ys).zip(gs).zip(ss) {
                *dx = gv - yv.fast_exp() * s[0];
            }
        } else {
            for (((dx, &yv), &gv), s) in out.iter_mut().zip(ys).zip(gs).zip(ss) {
                *dx = yv * (gv - s[0]);
            }
        }
    })
}

/// Fused soft-argmax forward: `r = Σ_d d·softmax(x)_d` per `(o, i)`; returns `r` and the
/// `[m, s]` pair of [`exp_stats`] per output (`outer·inner` each), kept for the backward.
pub(crate) fn soft_argmax_forward<T: Element>(x: &[T], v: AxisView) -> (Vec<T>, Vec<[T; 2]>) {
    assert_eq!(x.len(), v.numel(), "soft_argmax_forward: buffer length");
    let st = exp_stats(x, v, true);
    (
        st.iter().map(|s| s[2]).collect(),
        st.iter().map(|s| [s[0], s[1]]).collect(),
    )
}

/// Fused soft-argmax backward: `∂x_d = g·p_d·(d − r)`, `p_d = exp(x_d − m)/s`, recomputed
/// from the saved input, `[m, s]` and output `r` (no probability volume is kept).
pub(crate) fn soft_argmax_backward<T: Element>(
    x: &[T],
    ms: &[[T; 2]],
    r: &[T],
    g: &[T],
    v: AxisView,
) -> Vec<T> {
    assert!(
        x.len() == v.numel()
            && ms.len() == v.outer * v.inner
            && r.len() == ms.len()
            && g.len() == ms.len(),
        "soft_argmax_backward: buffer lengths"
    );
    phase_b(v, |o, d, out| {
        let xs = row(x, v, o, d);
        let k = o * v.inner..(o + 1) * v.inner;
        let dd = T::of(d as f64);
        for ((((dx, &xv), st), &rv), &gv) in out
            .iter_mut()
            .zip(xs)
            .zip(&ms[k.clone()])
            .zip(&r[k.clone()])
            .zip(&g[k])
        {
            *dx = gv * ((xv - st[0]).fast_exp() / st[1]) * (dd - rv);
        }
    })
}

/// A recorded softmax-family op (input: the logits).
pub(crate) enum SoftmaxOp<T: Element> {
    /// `y = softmax(x)`; keeps `y`.
    Softmax { y: Tensor<T>, view: AxisView },
    /// `y = log_softmax(x)`; keeps `y`.
    LogSoftmax { y: Tensor<T>, view: AxisView },
    /// `r = Σ_d d·softmax(x)_d`; keeps `x`, `r` and the `[max, Σ exp]` pair per output.
    SoftArgmax {
        x: Tensor<T>,
        r: Tensor<T>,
        ms: Vec<[T; 2]>,
        view: AxisView,
    },
}

impl<T: Element> SoftmaxOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            SoftmaxOp::Softmax { y, view } => {
                let gx = softmax_backward(y.data(), grad.data(), view, false);
                vec![Some(Tensor::from_vec(gx, y.shape()))]
            }
            SoftmaxOp::LogSoftmax { y, view } => {
                let gx = softmax_backward(y.data(), grad.data(), view, true);
                vec![Some(Tensor::from_vec(gx, y.shape()))]
            }
            SoftmaxOp::SoftArgmax { x, r, ms, view } => {
                let gx = soft_argmax_backward(x.data(), &ms, r.data(), grad.data(), view);
                vec![Some(Tensor::from_vec(gx, x.shape()))]
            }
        }
    }
}

impl<T: Element> Tensor<T> {
    fn softmax_like(&self, op: &str, axis: usize, log: bool) -> Tensor<T> {
        assert!(
            axis < self.rank(),
            "{op}: axis {axis} out of range for shape {:?}",
            self.shape()
        );
        let view = AxisView::of(self.shape(), axis);
        let y = softmax_forward(self.data(), view, log);
        Tensor::from_op_with_output(y, self.shape().to_vec(), &[self], |y| {
            Op::Softmax(if log {
                SoftmaxOp::LogSoftmax { y, view }
            } else {
                SoftmaxOp::Softmax { y, view }
            })
        })
    }

    /// Softmax along `axis`: `y_i = exp(x_i − m) / Σ_j exp(x_j − m)`, `m = max_j x_j`
    /// (any shape; the output has the input's shape). Backward: `∂x = y ⊙ (g − Σ_j g_j y_j)`.
    pub fn softmax(&self, axis: usize) -> Tensor<T> {
        self.softmax_like("softmax", axis, false)
    }

    /// Log-softmax along `axis`: `y_i = x_i − m − ln Σ_j exp(x_j − m)`. Backward:
    /// `∂x = g − exp(y)·Σ_j g_j`.
    pub fn log_softmax(&self, axis: usize) -> Tensor<T> {
        self.softmax_like("log_softmax", axis, true)
    }

    /// PSMNet's disparity regression (soft-argmax), fused: `r = Σ_{d=0}^{D−1} d·softmax(x)_d`
    /// along `axis` (of size `D`), which is kept with size 1: `(B, D, H, W)` with `axis = 1`
    /// gives `(B, 1, H, W)`. Softmax of `+x`, as PSMNet (a soft-argmin is the same with
    /// negated logits). Backward: `∂x_d = g·p_d·(d − r)`. See the module doc for why it is
    /// fused.
    pub fn disparity_regression(&self, axis: usize) -> Tensor<T> {
        assert!(
            axis < self.rank(),
            "disparity_regression: axis {axis} out of range for shape {:?}",
            self.shape()
        );
        assert!(
            self.shape()[axis] > 0,
            "disparity_regression: axis {axis} of shape {:?} is empty",
            self.shape()
        );
        let view = AxisView::of(self.shape(), axis);
        let (r, ms) = soft_argmax_forward(self.data(), view);
        let mut shape = self.shape().to_vec();
        shape[axis] = 1;
        Tensor::from_op_with_output(r, shape, &[self], |r| {
            Op::Softmax(SoftmaxOp::SoftArgmax {
                x: self.detach(),
                r,
                ms,
                view,
            })
        })
    }
}

#[cfg(test)]
mod kernel_tests {
    use super::*;

    #[test]
    fn softmax_kernel_matches_naive_on_every_axis() {
        let shape = [2usize, 3, 4];
        let x: Vec<f64> = (0..24).map(|i| ((i * 7 % 13) as f64 - 6.0) * 0.7).collect();
        for axis in 0..3 {
            let v = AxisView::of(&shape, axis);
            let y = softmax_forward(&x, v, false);
            let ly = softmax_forward(&x, v, true);
            for o in 0..v.outer {
                for i in 0..v.inner {
                    let idx = |d: usize| (o * v.len + d) * v.inner + i;
                    let z: f64 = (0..v.len).map(|d| x[idx(d)].exp()).sum();
                    for d in 0..v.len {
                        assert!((y[idx(d)] - x[idx(d)].exp() / z).abs() < 1e-14);
                        assert!((ly[idx(d)] - (x[idx(d)] - z.ln())).abs() < 1e-13);
                    }
                }
            }
            let (r, _) = soft_argmax_forward(&x, v);
            for o in 0..v.outer {
                for i in 0..v.inner {
                    let e: f64 = (0..v.len)
                        .map(|d| d as f64 * y[(o * v.len + d) * v.inner + i])
                        .sum();
                    assert!((r[o * v.inner + i] - e).abs() < 1e-13);
                }
            }
        }
    }

    #[test]
    fn softmax_is_stable_for_huge_logits() {
        let x = [1000.0f32, 1001.0, -1000.0];
        let v = AxisView {
            outer: 1,
            len: 3,
            inner: 1,
        };
        let y = softmax_forward(&x, v, false);
        assert!(y.iter().all(|p| p.is_finite()));
        assert!((y[1] - 1.0 / (1.0 + (-1.0f32).exp())).abs() < 1e-6);
    }
}
