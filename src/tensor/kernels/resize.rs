//! Slice kernels for resizing the last three axes `[d, h, w]` of a `planes × d × h × w`
//! buffer (a 2-D resize is `d = 1 → 1`). Every resize here is linear in its input: the
//! backward kernels are the exact adjoints (scatter-add with the forward weights).

use crate::tensor::Element;
use crate::tensor::kernels::par::for_each_plane;

/// One output index of a linear resize along one axis: `y[o] = w0·x[i0] + w1·x[i1]`.
/// When both taps fall on the same element it is stored once (`w1 = 0`, `i1 = i0`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tap<T> {
    pub i0: usize,
    pub i1: usize,
    pub w0: T,
    pub w1: T,
}

/// PyTorch's source coordinate for linear modes (`area_pixel_compute_source_index`):
/// `align_corners = true`: `src = dst·(in−1)/(out−1)` (0 when `out = 1`);
/// `align_corners = false`: `src = max((dst + ½)·in/out − ½, 0)`.
pub fn linear_source(dst: usize, n_in: usize, n_out: usize, align_corners: bool) -> f64 {
    if align_corners {
        if n_out > 1 {
            dst as f64 * (n_in as f64 - 1.0) / (n_out as f64 - 1.0)
        } else {
            0.0
        }
    } else {
        ((dst as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).max(0.0)
    }
}

/// The taps of a linear (bilinear/trilinear) resize along one axis, `n_in → n_out`:
/// `i0 = min(⌊src⌋, n_in − 1)`, `i1 = min(i0 + 1, n_in − 1)`, `w1 = clamp(src − i0, 0, 1)`,
/// `w0 = 1 − w1` ([`linear_source`]). Computed in `T` with PyTorch's operation order
/// (`upsample_*` CPU kernels: the scale in `T`, the `+ ½` shift in double), so f32 weights
/// are those PyTorch uses.
pub fn linear_taps<T: Element>(n_in: usize, n_out: usize, align_corners: bool) -> Vec<Tap<T>> {
    assert!(n_in > 0, "linear_taps: empty input axis");
    let scale: T = if align_corners {
        if n_out > 1 {
            T::of((n_in - 1) as f64) / T::of((n_out - 1) as f64)
        } else {
            T::zero()
        }
    } else {
        T::of(n_in as f64) / T::of(n_out as f64)
    };
    (0..n_out)
        .map(|o| {
            let src: T = if align_corners {
                scale * T::of(o as f64)
            } else {
                T::of(scale.as_f64() * (o as f64 + 0.5) - 0.5).max(T::zero())
            };
            let i0 = (src.floor().to_usize().unwrap_or(0)).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            let l1 = (src - T::of(i0 as f64)).max(T::zero()).min(T::one());
            if i1 == i0 || l1 == T::zero() {
                Tap {
                    i0,
                    i1: i0,
                    w0: T::one(),
                    w1: T::zero(),
                }
            } else {
                Tap {
                    i0,
                    i1,
                    w0: T::one() - l1,
                    w1: l1,
                }
            }
        })
        .collect()
}

/// PyTorch `'nearest'` source index (`nearest_idx` in `UpSample.h`): `dst` when `out = in`,
/// `dst/2` when `out = 2·in`, else `min(⌊dst·s⌋, in − 1)` with `s = in/out`, evaluated in
/// **f32** as PyTorch does (whatever the tensor type). This is `⌊dst·in/out⌋` except for rare
/// size pairs where the f32 product falls just below an integer (e.g. 2 → 82 maps
/// `dst = 41` to 0, not 1; no such pair has `in < 1600` with `out ∈ {2in ± 1, 4in, 4in − 1}`).
pub fn nearest_source(dst: usize, n_in: usize, n_out: usize) -> usize {
    if n_out == n_in {
        dst
    } else if n_out == 2 * n_in {
        dst >> 1
    } else {
        let scale = n_in as f32 / n_out as f32;
        (((dst as f32) * scale).floor() as usize).min(n_in - 1)
    }
}

/// The nearest-resize taps along one axis (weight 1 on one element).
pub fn nearest_taps<T: Element>(n_in: usize, n_out: usize) -> Vec<Tap<T>> {
    assert!(n_in > 0, "nearest_taps: empty input axis");
    (0..n_out)
        .map(|o| {
            let i = nearest_source(o, n_in, n_out);
            Tap {
                i0: i,
                i1: i,
                w0: T::one(),
                w1: T::zero(),
            }
        })
        .collect()
}

/// Per-axis taps of a separable resize of the last three axes.
#[derive(Clone, Debug, PartialEq)]
pub struct ResizeTaps<T> {
    pub in_dhw: [usize; 3],
    pub out_dhw: [usize; 3],
    pub taps: [Vec<Tap<T>>; 3],
}

#[inline]
fn axis_taps<T: Element>(t: &Tap<T>) -> ([usize; 2], [T; 2], usize) {
    if t.w1 == T::zero() {
        ([t.i0, t.i0], [t.w0, T::zero()], 1)
    } else {
        ([t.i0, t.i1], [t.w0, t.w1], 2)
    }
}

/// Resize forward: `y[p, a, b, c] = Σ_{u,v,t} wd_u(a)·wh_v(b)·ww_t(c)·x[p, id_u(a), ih_v(b), iw_t(c)]`
/// with the per-axis taps of `r`; `x` is `planes × d × h × w`, the result
/// `planes × do × ho × wo`.
pub fn resize_forward<T: Element>(x: &[T], planes: usize, r: &ResizeTaps<T>) -> Vec<T> {
    let [d, h, w] = r.in_dhw;
    let [od, oh, ow] = r.out_dhw;
    assert_eq!(x.len(), planes * d * h * w, "resize_forward: buffer length");
    let plane_out = od * oh * ow;
    let single_w = r.taps[2].iter().all(|t| t.w1 == T::zero());
    let mut y = vec![T::zero(); planes * plane_out];
    for_each_plane(&mut y, plane_out, planes * plane_out * 4, |p, yp| {
        let xp = &x[p * d * h * w..(p + 1) * d * h * w];
        for (a, ta) in r.taps[0].iter().enumerate() {
            let (ia, wa, na) = axis_taps(ta);
            for (b, tb) in r.taps[1].iter().enumerate() {
                let (ib, wb, nb) = axis_taps(tb);
                let row = &mut yp[(a * oh + b) * ow..(a * oh + b + 1) * ow];
                for u in 0..na {
                    for v in 0..nb {
                        let wuv = wa[u] * wb[v];
                        let src = &xp[(ia[u] * h + ib[v]) * w..(ia[u] * h + ib[v] + 1) * w];
                        if single_w {
                            // one tap per output column (nearest, or no resize along w):
                            // a plain gather, so ±∞ inputs stay ±∞
                            for (o, tc) in row.iter_mut().zip(&r.taps[2]) {
                                *o += wuv * tc.w0 * src[tc.i0];
                            }
                        } else {
                            for (o, tc) in row.iter_mut().zip(&r.taps[2]) {
                                *o += wuv * (tc.w0 * src[tc.i0] + tc.w1 * src[tc.i1]);
                            }
                        }
                    }
                }
            }
        }
    });
    y
}

/// Resize backward, the exact adjoint of [`resize_forward`]: every output gradient is
/// scattered back to its taps with the same weights.
pub fn resize_backward<T: Element>(grad_out: &[T], planes: usize, r: &ResizeTaps<T>) -> Vec<T> {
    let [d, h, w] = r.in_dhw;
    let [od, oh, ow] = r.out_dhw;
    assert_eq!(
        grad_out.len(),
        planes * od * oh * ow,
        "resize_backward: buffer length"
    );
    let plane_in = d * h * w;
    let mut gx = vec![T::zero(); planes * plane_in];
    for_each_plane(&mut gx, plane_in, planes * od * oh * ow * 4, |p, gp| {
        let go = &grad_out[p * od * oh * ow..(p + 1) * od * oh * ow];
        for (a, ta) in r.taps[0].iter().enumerate() {
            let (ia, wa, na) = axis_taps(ta);
            for (b, tb) in r.taps[1].iter().enumerate() {
                let (ib, wb, nb) = axis_taps(tb);
                let row = &go[(a * oh + b) * ow..(a * oh + b + 1) * ow];
                for u in 0..na {
                    for v in 0..nb {
                        let wuv = wa[u] * wb[v];
                        let base = (ia[u] * h + ib[v]) * w;
                        let dst = &mut gp[base..base + w];
                        for (g, tc) in row.iter().zip(&r.taps[2]) {
                            let gv = wuv * *g;
                            dst[tc.i0] += tc.w0 * gv;
                            dst[tc.i1] += tc.w1 * gv;
                        }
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

    /// A naive bilinear interpolation of a single `h × w` plane at source coords.
    fn naive_bilinear(x: &[f64], h: usize, w: usize, sy: f64, sx: f64) -> f64 {
        let y0 = (sy.floor() as usize).min(h - 1);
        let x0 = (sx.floor() as usize).min(w - 1);
        let y1 = (y0 + 1).min(h - 1);
        let x1 = (x0 + 1).min(w - 1);
        let ly = sy - y0 as f64;
        let lx = sx - x0 as f64;
        (1.0 - ly) * ((1.0 - lx) * x[y0 * w + x0] + lx * x[y0 * w + x1])
            + ly * ((1.0 - lx) * x[y1 * w + x0] + lx * x[y1 * w + x1])
    }

    #[test]
    fn bilinear_matches_naive_both_conventions() {
        for &ac in &[true, false] {
            for &(h, w, oh, ow) in &[(3, 4, 7, 9), (5, 6, 2, 3), (4, 4, 1, 1), (2, 5, 2, 5)] {
                let x = lcg(2 * h * w, 11);
                let r = ResizeTaps {
                    in_dhw: [1, h, w],
                    out_dhw: [1, oh, ow],
                    taps: [
                        linear_taps(1, 1, ac),
                        linear_taps(h, oh, ac),
                        linear_taps(w, ow, ac),
                    ],
                };
                let y = resize_forward(&x, 2, &r);
                for p in 0..2 {
                    for i in 0..oh {
                        for j in 0..ow {
                            let e = naive_bilinear(
                                &x[p * h * w..],
                                h,
                                w,
                                linear_source(i, h, oh, ac),
                                linear_source(j, w, ow, ac),
                            );
                            assert!(
                                (y[p * oh * ow + i * ow + j] - e).abs() < 1e-13,
                                "ac={ac} {h}x{w}->{oh}x{ow}"
                            );
                        }
                    }
                }
                let gy = lcg(y.len(), 12);
                let gx = resize_backward(&gy, 2, &r);
                let lhs: f64 = y.iter().zip(&gy).map(|(a, b)| a * b).sum();
                let rhs: f64 = x.iter().zip(&gx).map(|(a, b)| a * b).sum();
                assert!((lhs - rhs).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn nearest_is_repeat_then_crop() {
        // PyTorch 'nearest' 4 -> 7: floor(o*4/7) = 0 0 1 1 2 2 3
        let idx: Vec<usize> = (0..7).map(|o| nearest_source(o, 4, 7)).collect();
        assert_eq!(idx, vec![0, 0, 1, 1, 2, 2, 3]);
        let idx: Vec<usize> = (0..8).map(|o| nearest_source(o, 4, 8)).collect();
        assert_eq!(idx, vec![0, 0, 1, 1, 2, 2, 3, 3]);
        // downsampling 7 -> 3: floor(o*7/3) = 0 2 4
        let idx: Vec<usize> = (0..3).map(|o| nearest_source(o, 7, 3)).collect();
        assert_eq!(idx, vec![0, 2, 4]);
        // PyTorch's f32 arithmetic (checked against torch 2.15): 2 → 82 maps 41 to 0 and
        // 3 → 123 maps 41 and 82 to 0 and 1
        assert_eq!(nearest_source(41, 2, 82), 0);
        assert_eq!(
            (nearest_source(41, 3, 123), nearest_source(82, 3, 123)),
            (0, 1)
        );
        assert_eq!(nearest_source(42, 2, 82), 1);
    }

    #[test]
    fn align_corners_hits_the_corners() {
        let t: Vec<Tap<f64>> = linear_taps(3, 5, true);
        assert_eq!(
            t[0],
            Tap {
                i0: 0,
                i1: 0,
                w0: 1.0,
                w1: 0.0
            }
        );
        assert_eq!(
            t[2],
            Tap {
                i0: 1,
                i1: 1,
                w0: 1.0,
                w1: 0.0
            }
        );
        assert_eq!(
            t[4],
            Tap {
                i0: 2,
                i1: 2,
                w0: 1.0,
                w1: 0.0
            }
        );
        assert_eq!(
            t[1],
            Tap {
                i0: 0,
                i1: 1,
                w0: 0.5,
                w1: 0.5
            }
        );
    }
}
