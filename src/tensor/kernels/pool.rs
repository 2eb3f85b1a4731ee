//! Slice kernels for pooling over contiguous `planes × spatial` buffers (NCHW / NCDHW with the
//! batch and channel axes flattened into `planes`).
//!
//! Every kernel here is a pure function of its slices; the tensor-level ops in
//! [`crate::tensor::ops::pool`] call them and record the tape. Work is split over planes with
//! rayon once a call is big enough to pay for it ([`PAR_MIN_WORK`]).

use rayon::prelude::*;

use crate::tensor::Element;
use crate::tensor::kernels::par::{PAR_MIN_WORK, for_each_plane};

/// Geometry of a 2-D max pool: window `kernel = [kh, kw]`, `stride`, symmetric implicit
/// `padding` (filled with −∞, so padding never wins).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MaxPool2dGeom {
    pub kernel: [usize; 2],
    pub stride: [usize; 2],
    pub padding: [usize; 2],
}

impl MaxPool2dGeom {
    /// `out = ⌊(in + 2p − k)/s⌋ + 1` per axis (PyTorch, `ceil_mode=False`); `None` when the
    /// window does not fit, a stride or kernel is 0, or `p > k/2` (PyTorch's limit, which also
    /// guarantees every window holds at least one real element).
    pub fn out_size(&self, in_hw: [usize; 2]) -> Option<[usize; 2]> {
        let mut o = [0; 2];
        for a in 0..2 {
            let (k, s, p, n) = (self.kernel[a], self.stride[a], self.padding[a], in_hw[a]);
            if k == 0 || s == 0 || 2 * p > k || n + 2 * p < k || n == 0 {
                return None;
            }
            o[a] = (n + 2 * p - k) / s + 1;
        }
        Some(o)
    }
}

/// Max pool forward. `x` is `planes × h × w`; returns `(y, argmax)` with `y` of
/// `planes × ho × wo` and `argmax[i]` the index inside its input plane (`r·w + c`) of the
/// element `y[i]` was taken from: `y[p, i, j] = max_{(r, c) ∈ window(i, j)} x[p, r, c]`,
/// first maximum on ties, NaN propagates (as PyTorch).
pub fn max_pool2d_forward<T: Element>(
    x: &[T],
    planes: usize,
    in_hw: [usize; 2],
    g: MaxPool2dGeom,
) -> (Vec<T>, Vec<u32>) {
    let [h, w] = in_hw;
    let [ho, wo] = g
        .out_size(in_hw)
        .expect("max_pool2d_forward: invalid geometry");
    assert_eq!(x.len(), planes * h * w, "max_pool2d_forward: buffer length");
    assert!(
        h * w <= u32::MAX as usize,
        "max_pool2d_forward: plane too large for u32 indices"
    );
    let plane_out = ho * wo;
    let mut y = vec![T::zero(); planes * plane_out];
    let mut idx = vec![0u32; planes * plane_out];
    let body = |p: usize, yp: &mut [T], ip: &mut [u32]| {
        let xp = &x[p * h * w..(p + 1) * h * w];
        for i in 0..ho {
            let r0 = (i * g.stride[0]) as isize - g.padding[0] as isize;
            let ra = r0.max(0) as usize;
            let rb = ((r0 + g.kernel[0] as isize) as usize).min(h);
            for j in 0..wo {
                let c0 = (j * g.stride[1]) as isize - g.padding[1] as isize;
                let ca = c0.max(0) as usize;
                let cb = ((c0 + g.kernel[1] as isize) as usize).min(w);
                let mut best = T::neg_infinity();
                let mut bi = ra * w + ca;
                for r in ra..rb {
                    for c in ca..cb {
                        let v = xp[r * w + c];
                        if v > best || v.is_nan() {
                            best = v;
                            bi = r * w + c;
                        }
                    }
                }
                yp[i * wo + j] = best;
                ip[i * wo + j] = bi as u32;
            }
        }
    };
    let work = planes * plane_out * g.kernel[0] * g.kernel[1];
    if plane_out > 0 {
        if work >= PAR_MIN_WORK && rayon::current_num_threads() > 1 {
            y.par_chunks_mut(plane_out)
                .zip(idx.par_chunks_mut(plane_out))
                .enumerate()
                .for_each(|(p, (yp, ip))| body(p, yp, ip));
        } else {
            y.chunks_mut(plane_out)
                .zip(idx.chunks_mut(plane_out))
                .enumerate()
                .for_each(|(p, (yp, ip))| body(p, yp, ip));
        }
    }
    (y, idx)
}

/// Max pool backward: `∂x[p, argmax[p, i]] += ∂y[p, i]` (the gradient goes to the element each
/// output was taken from). `grad_out` and `argmax` are `planes × plane_out`; returns
/// `planes × plane_in`.
pub fn max_pool2d_backward<T: Element>(
    grad_out: &[T],
    argmax: &[u32],
    planes: usize,
    plane_in: usize,
) -> Vec<T> {
    assert_eq!(
        grad_out.len(),
        argmax.len(),
        "max_pool2d_backward: grad/argmax lengths"
    );
    let plane_out = grad_out.len().checked_div(planes).unwrap_or(0);
    let mut gx = vec![T::zero(); planes * plane_in];
    for_each_plane(&mut gx, plane_in, grad_out.len(), |p, gp| {
        let go = &grad_out[p * plane_out..(p + 1) * plane_out];
        let ip = &argmax[p * plane_out..(p + 1) * plane_out];
        for (g, &i) in go.iter().zip(ip) {
            gp[i as usize] += *g;
        }
    });
    gx
}

/// Geometry of an average pool over the last three axes `[d, h, w]` (a 2-D pool is `d = 1`,
/// `kernel[0] = stride[0] = 1`): window `kernel`, `stride`, no padding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AvgPoolGeom {
    pub kernel: [usize; 3],
    pub stride: [usize; 3],
}

impl AvgPoolGeom {
    /// `out = ⌊(in − k)/s⌋ + 1` per axis; `None` when a kernel is larger than its axis or a
    /// kernel/stride is 0.
    pub fn out_size(&self, in_dhw: [usize; 3]) -> Option<[usize; 3]> {
        let mut o = [0; 3];
        for a in 0..3 {
            let (k, s, n) = (self.kernel[a], self.stride[a], in_dhw[a]);
            if k == 0 || s == 0 || n < k {
                return None;
            }
            o[a] = (n - k) / s + 1;
        }
        Some(o)
    }
}

/// Average pool forward: `y[p, i, j, l] = (1/(kd·kh·kw)) Σ_{window} x[p, ·]`, `x` is
/// `planes × d × h × w`, the result `planes × do × ho × wo`.
pub fn avg_pool_forward<T: Element>(
    x: &[T],
    planes: usize,
    in_dhw: [usize; 3],
    g: AvgPoolGeom,
) -> Vec<T> {
    let [d, h, w] = in_dhw;
    let [od, oh, ow] = g
        .out_size(in_dhw)
        .expect("avg_pool_forward: invalid geometry");
    assert_eq!(
        x.len(),
        planes * d * h * w,
        "avg_pool_forward: buffer length"
    );
    let [kd, kh, kw] = g.kernel;
    let [sd, sh, sw] = g.stride;
    let inv = T::of(1.0 / (kd * kh * kw) as f64);
    let plane_out = od * oh * ow;
    let mut y = vec![T::zero(); planes * plane_out];
    for_each_plane(
        &mut y,
        plane_out,
        planes * plane_out * kd * kh * kw,
        |p, yp| {
            let xp = &x[p * d * h * w..(p + 1) * d * h * w];
            for a in 0..od {
                for b in 0..oh {
                    for c in 0..ow {
                        let mut s = T::zero();
                        for u in a * sd..a * sd + kd {
                            for v in b * sh..b * sh + kh {
                                let row =
                                    &xp[(u * h + v) * w + c * sw..(u * h + v) * w + c * sw + kw];
                                for &e in row {
                                    s += e;
                                }
                            }
                        }
                        yp[(a * oh + b) * ow + c] = s * inv;
                    }
                }
            }
        },
    );
    y
}

/// Average pool backward (the adjoint of [`avg_pool_forward`]): every input element of a
/// window gets `∂y/(kd·kh·kw)`; overlapping windows add up.
pub fn avg_pool_backward<T: Element>(
    grad_out: &[T],
    planes: usize,
    in_dhw: [usize; 3],
    g: AvgPoolGeom,
) -> Vec<T> {
    let [d, h, w] = in_dhw;
    let [od, oh, ow] = g
        .out_size(in_dhw)
        .expect("avg_pool_backward: invalid geometry");
    let plane_out = od * oh * ow;
    assert_eq!(
        grad_out.len(),
        planes * plane_out,
        "avg_pool_backward: buffer length"
    );
    let [kd, kh, kw] = g.kernel;
    let [sd, sh, sw] = g.stride;
    let inv = T::of(1.0 / (kd * kh * kw) as f64);
    let plane_in = d * h * w;
    let mut gx = vec![T::zero(); planes * plane_in];
    for_each_plane(
        &mut gx,
        plane_in,
        planes * plane_out * kd * kh * kw,
        |p, gp| {
            let go = &grad_out[p * plane_out..(p + 1) * plane_out];
            for a in 0..od {
                for b in 0..oh {
                    for c in 0..ow {
                        let gv = go[(a * oh + b) * ow + c] * inv;
                        for u in a * sd..a * sd + kd {
                            for v in b * sh..b * sh + kh {
                                let base = (u * h + v) * w + c * sw;
                                for e in &mut gp[base..base + kw] {
                                    *e += gv;
                                }
                            }
                        }
                    }
                }
            }
        },
    );
    gx
}

/// PyTorch's adaptive-pool bin `i` of `out` bins over `n` elements:
/// `[⌊i·n/out⌋, ⌈(i+1)·n/out⌉)`.
#[inline]
pub fn adaptive_bin(i: usize, n: usize, out: usize) -> (usize, usize) {
    ((i * n) / out, ((i + 1) * n).div_ceil(out))
}

/// Adaptive average pool forward over `planes × h × w` to `planes × oh × ow`:
/// `y[p, i, j] = mean of x[p, r, c]` over `r ∈ bin(i, h, oh)`, `c ∈ bin(j, w, ow)`
/// ([`adaptive_bin`]).
pub fn adaptive_avg_pool2d_forward<T: Element>(
    x: &[T],
    planes: usize,
    in_hw: [usize; 2],
    out_hw: [usize; 2],
) -> Vec<T> {
    let [h, w] = in_hw;
    let [oh, ow] = out_hw;
    assert!(
        oh > 0 && ow > 0 && h > 0 && w > 0,
        "adaptive_avg_pool2d_forward: empty size"
    );
    assert_eq!(
        x.len(),
        planes * h * w,
        "adaptive_avg_pool2d_forward: buffer length"
    );
    let plane_out = oh * ow;
    let mut y = vec![T::zero(); planes * plane_out];
    for_each_plane(&mut y, plane_out, planes * h * w, |p, yp| {
        let xp = &x[p * h * w..(p + 1) * h * w];
        for i in 0..oh {
            let (ra, rb) = adaptive_bin(i, h, oh);
            for j in 0..ow {
                let (ca, cb) = adaptive_bin(j, w, ow);
                let mut s = T::zero();
                for r in ra..rb {
                    for &e in &xp[r * w + ca..r * w + cb] {
                        s += e;
                    }
                }
                yp[i * ow + j] = s / T::of(((rb - ra) * (cb - ca)) as f64);
            }
        }
    });
    y
}

/// Adaptive average pool backward (adjoint of [`adaptive_avg_pool2d_forward`]).
pub fn adaptive_avg_pool2d_backward<T: Element>(
    grad_out: &[T],
    planes: usize,
    in_hw: [usize; 2],
    out_hw: [usize; 2],
) -> Vec<T> {
    let [h, w] = in_hw;
    let [oh, ow] = out_hw;
    assert_eq!(
        grad_out.len(),
        planes * oh * ow,
        "adaptive_avg_pool2d_backward: buffer length"
    );
    let mut gx = vec![T::zero(); planes * h * w];
    for_each_plane(&mut gx, h * w, planes * h * w, |p, gp| {
        let go = &grad_out[p * oh * ow..(p + 1) * oh * ow];
        for i in 0..oh {
            let (ra, rb) = adaptive_bin(i, h, oh);
            for j in 0..ow {
                let (ca, cb) = adaptive_bin(j, w, ow);
                let gv = go[i * ow + j] / T::of(((rb - ra) * (cb - ca)) as f64);
                for r in ra..rb {
                    for e in &mut gp[r * w + ca..r * w + cb] {
                        *e += gv;
                    }
                }
            }
        }
    });
    gx
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(n: usize, seed: u64) -> Vec<f64> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn max_pool_matches_naive() {
        let (planes, h, w) = (3, 7, 9);
        let x = lcg(planes * h * w, 1);
        let g = MaxPool2dGeom {
            kernel: [3, 3],
            stride: [2, 2],
            padding: [1, 1],
        };
        let (y, idx) = max_pool2d_forward(&x, planes, [h, w], g);
        let [ho, wo] = g.out_size([h, w]).unwrap();
        assert_eq!([ho, wo], [4, 5]);
        for p in 0..planes {
            for i in 0..ho {
                for j in 0..wo {
                    let mut best = f64::NEG_INFINITY;
                    for di in 0..3 {
                        for dj in 0..3 {
                            let r = (2 * i + di) as isize - 1;
                            let c = (2 * j + dj) as isize - 1;
                            if r >= 0 && c >= 0 && (r as usize) < h && (c as usize) < w {
                                best = best.max(x[p * h * w + r as usize * w + c as usize]);
                            }
                        }
                    }
                    let k = p * ho * wo + i * wo + j;
                    assert_eq!(y[k], best);
                    assert_eq!(x[p * h * w + idx[k] as usize], best);
                }
            }
        }
        let gy = lcg(y.len(), 2);
        let gx = max_pool2d_backward(&gy, &idx, planes, h * w);
        let total: f64 = gx.iter().sum();
        let expect: f64 = gy.iter().sum();
        assert!((total - expect).abs() < 1e-12);
    }

    #[test]
    fn avg_pool_matches_naive_and_is_adjoint() {
        let (planes, d, h, w) = (2, 3, 7, 8);
        let x = lcg(planes * d * h * w, 3);
        let g = AvgPoolGeom {
            kernel: [2, 3, 2],
            stride: [1, 2, 3],
        };
        let y = avg_pool_forward(&x, planes, [d, h, w], g);
        let [od, oh, ow] = g.out_size([d, h, w]).unwrap();
        for p in 0..planes {
            for a in 0..od {
                for b in 0..oh {
                    for c in 0..ow {
                        let mut s = 0.0;
                        for u in 0..2 {
                            for v in 0..3 {
                                for t in 0..2 {
                                    s += x
                                        [p * d * h * w + ((a + u) * h + 2 * b + v) * w + 3 * c + t];
                                }
                            }
                        }
                        let got = y[p * od * oh * ow + (a * oh + b) * ow + c];
                        assert!((got - s / 12.0).abs() < 1e-14);
                    }
                }
            }
        }
        let gy = lcg(y.len(), 4);
        let gx = avg_pool_backward(&gy, planes, [d, h, w], g);
        let lhs: f64 = y.iter().zip(&gy).map(|(a, b)| a * b).sum();
        let rhs: f64 = x.iter().zip(&gx).map(|(a, b)| a * b).sum();
        assert!((lhs - rhs).abs() < 1e-12);
    }

    #[test]
    fn adaptive_bins_cover_and_match_pytorch() {
        // 5 -> 3: [0,2), [1,4), [3,5)
        assert_eq!(adaptive_bin(0, 5, 3), (0, 2));
        assert_eq!(adaptive_bin(1, 5, 3), (1, 4));
        assert_eq!(adaptive_bin(2, 5, 3), (3, 5));
        let x = lcg(2 * 5 * 7, 5);
        let y = adaptive_avg_pool2d_forward(&x, 2, [5, 7], [3, 2]);
        let gy = lcg(y.len(), 6);
        let gx = adaptive_avg_pool2d_backward(&gy, 2, [5, 7], [3, 2]);
        let lhs: f64 = y.iter().zip(&gy).map(|(a, b)| a * b).sum();
        let rhs: f64 = x.iter().zip(&gx).map(|(a, b)| a * b).sum();
        assert!((lhs - rhs).abs() < 1e-12);
        // divisible case equals the plain average pool
        let x = lcg(6 * 8, 7);
        let a = adaptive_avg_pool2d_forward(&x, 1, [6, 8], [3, 2]);
        let b = avg_pool_forward(
            &x,
            1,
            [1, 6, 8],
            AvgPoolGeom {
                kernel: [1, 2, 4],
                stride: [1, 2, 4],
            },
        );
        for (u, v) in a.iter().zip(&b) {
            assert!((u - v).abs() < 1e-14);
        }
    }
}
