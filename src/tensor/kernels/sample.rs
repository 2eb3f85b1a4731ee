//! The bilinear sampling kernel shared by `flow_warp` and `grid_sample`.
//!
//! An image batch `img (N, C, H, W)` is sampled at `P` pixel positions per image,
//! `(x, y) = pos(n, p)` with pixel centres at integers (`align_corners = True`):
//!
//! `out[n, c, p] = Σ_{taps} w · img[n, c, y_t, x_t]`, taps `(⌊y⌋ + {0,1}, ⌊x⌋ + {0,1})`,
//! `w = (1 − |x − x_t|)(1 − |y − y_t|)`.
//!
//! [`Padding::Zeros`]: each tap outside `[0, W−1] × [0, H−1]` reads 0 (weights are not
//! renormalised). [`Padding::Border`]: the coordinate is clamped to `[0, W−1]` (`[0, H−1]`)
//! first, with `d(clamp)/dx = 1` strictly inside and 0 at or beyond the borders (PyTorch
//! `clip_coordinates_set_grad`). A NaN coordinate gives a NaN output.
//!
//! The kernels compute the output, the gradient w.r.t. the image (the exact adjoint of the
//! forward in the image) and the gradient w.r.t. the pixel positions; the ops map the latter
//! to flows or normalised grids.

use rayon::prelude::*;

use crate::tensor::Element;
use crate::tensor::kernels::par::{PAR_MIN_WORK, for_each_plane};

/// How samples outside the image are read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Padding {
    /// Taps outside the image read 0 (PyTorch `padding_mode='zeros'`; the training default).
    #[default]
    Zeros,
    /// Coordinates are clamped to the image before interpolating (PyTorch `'border'`).
    Border,
}

/// Sizes of one sampling call: `img (n, c, h, w)` sampled at `p` positions per image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleDims {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub p: usize,
}

/// Where one sample falls: 4 taps (nw, ne, sw, se), their weights, which are inside, the
/// fractional parts and the clamp derivatives.
#[derive(Clone, Copy, Debug)]
struct Loc<T> {
    idx: [usize; 4],
    inside: [bool; 4],
    w: [T; 4],
    lx: T,
    ly: T,
    dcx: T,
    dcy: T,
    nan: bool,
}

#[inline]
fn coord<T: Element>(v: T, n: usize, pad: Padding) -> (T, T) {
    let max = T::of((n - 1) as f64);
    match pad {
        Padding::Border => {
            if v <= T::zero() {
                (T::zero(), T::zero())
            } else if v >= max {
                (max, T::zero())
            } else {
                (v, T::one())
            }
        }
        // beyond one pixel outside every tap is outside: clamping there changes neither the
        // value nor the gradient, and keeps the integer conversion in range
        Padding::Zeros => (v.max(T::of(-2.0)).min(max + T::of(2.0)), T::one()),
    }
}

#[inline]
fn locate<T: Element>(x: T, y: T, h: usize, w: usize, pad: Padding) -> Loc<T> {
    let zero = T::zero();
    if x.is_nan() || y.is_nan() {
        return Loc {
            idx: [0; 4],
            inside: [false; 4],
            w: [zero; 4],
            lx: zero,
            ly: zero,
            dcx: zero,
            dcy: zero,
            nan: true,
        };
    }
    let (xc, dcx) = coord(x, w, pad);
    let (yc, dcy) = coord(y, h, pad);
    let (fx, fy) = (xc.floor(), yc.floor());
    let (lx, ly) = (xc - fx, yc - fy);
    let x0 = fx.to_isize().unwrap_or(-3);
    let y0 = fy.to_isize().unwrap_or(-3);
    let one = T::one();
    let mut idx = [0usize; 4];
    let mut inside = [false; 4];
    for (t, (dy, dx)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
        let (yy, xx) = (y0 + dy, x0 + dx);
        if yy >= 0 && xx >= 0 && (yy as usize) < h && (xx as usize) < w {
            inside[t] = true;
            idx[t] = yy as usize * w + xx as usize;
        }
    }
    let wts = [
        (one - lx) * (one - ly),
        lx * (one - ly),
        (one - lx) * ly,
        lx * ly,
    ];
    Loc {
        idx,
        inside,
        w: wts,
        lx,
        ly,
        dcx,
        dcy,
        nan: false,
    }
}

#[inline]
fn tap_values<T: Element>(plane: &[T], l: &Loc<T>) -> [T; 4] {
    let mut v = [T::zero(); 4];
    for t in 0..4 {
        if l.inside[t] {
            v[t] = plane[l.idx[t]];
        }
    }
    v
}

fn locations<T: Element, F>(d: SampleDims, pad: Padding, pos: &F, n: usize) -> Vec<Loc<T>>
where
    F: Fn(usize, usize) -> (T, T) + Sync,
{
    let f = |p: usize| {
        let (x, y) = pos(n, p);
        locate(x, y, d.h, d.w, pad)
    };
    if d.p * d.c >= PAR_MIN_WORK {
        (0..d.p).into_par_iter().with_min_len(256).map(f).collect()
    } else {
        (0..d.p).map(f).collect()
    }
}

fn check(d: SampleDims, img: usize, other: usize, what: &str) {
    assert!(d.h >= 1 && d.w >= 1, "bilinear sampling: empty image {d:?}");
    assert_eq!(
        img,
        d.n * d.c * d.h * d.w,
        "bilinear sampling: image buffer length {d:?}"
    );
    assert_eq!(
        other,
        d.n * d.c * d.p,
        "bilinear sampling: {what} buffer length {d:?}"
    );
}

/// Bilinear sampling forward: returns `out (N, C, P)` (see the module doc).
pub fn sample_forward<T: Element, F>(img: &[T], d: SampleDims, pad: Padding, pos: F) -> Vec<T>
where
    F: Fn(usize, usize) -> (T, T) + Sync,
{
    check(d, img.len(), d.n * d.c * d.p, "output");
    let mut out = vec![T::zero(); d.n * d.c * d.p];
    let plane_in = d.h * d.w;
    for n in 0..d.n {
        let locs = locations(d, pad, &pos, n);
        let block = &mut out[n * d.c * d.p..(n + 1) * d.c * d.p];
        for_each_plane(block, d.p, d.c * d.p, |c, op| {
            let ip = &img[(n * d.c + c) * plane_in..(n * d.c + c + 1) * plane_in];
            for (o, l) in op.iter_mut().zip(&locs) {
                if l.nan {
                    *o = T::nan();
                    continue;
                }
                let v = tap_values(ip, l);
                *o = l.w[0] * v[0] + l.w[1] * v[1] + l.w[2] * v[2] + l.w[3] * v[3];
            }
        });
    }
    out
}

/// Gradient w.r.t. the image, the adjoint of [`sample_forward`] in `img`:
/// `∂img[n, c, tap] += w · ∂out[n, c, p]` for every inside tap.
pub fn sample_backward_img<T: Element, F>(
    grad_out: &[T],
    d: SampleDims,
    pad: Padding,
    pos: F,
) -> Vec<T>
where
    F: Fn(usize, usize) -> (T, T) + Sync,
{
    check(d, d.n * d.c * d.h * d.w, grad_out.len(), "gradient");
    let plane_in = d.h * d.w;
    let mut gimg = vec![T::zero(); d.n * d.c * plane_in];
    for n in 0..d.n {
        let locs = locations(d, pad, &pos, n);
        let block = &mut gimg[n * d.c * plane_in..(n + 1) * d.c * plane_in];
        for_each_plane(block, plane_in, d.c * d.p, |c, gp| {
            let go = &grad_out[(n * d.c + c) * d.p..(n * d.c + c + 1) * d.p];
            for (&g, l) in go.iter().zip(&locs) {
                if l.nan {
                    continue;
                }
                for t in 0..4 {
                    if l.inside[t] {
                        gp[l.idx[t]] += l.w[t] * g;
                    }
                }
            }
        });
    }
    gimg
}

/// Gradient w.r.t. the pixel positions: returns `(∂x, ∂y)`, each `(N, P)`:
/// `∂x[n, p] = dcx · Σ_c ∂out[n,c,p] · ((1−ly)(v_ne − v_nw) + ly(v_se − v_sw))`,
/// `∂y[n, p] = dcy · Σ_c ∂out[n,c,p] · ((1−lx)(v_sw − v_nw) + lx(v_se − v_ne))`.
pub fn sample_backward_pos<T: Element, F>(
    img: &[T],
    grad_out: &[T],
    d: SampleDims,
    pad: Padding,
    pos: F,
) -> (Vec<T>, Vec<T>)
where
    F: Fn(usize, usize) -> (T, T) + Sync,
{
    check(d, img.len(), grad_out.len(), "gradient");
    let plane_in = d.h * d.w;
    let mut gx = vec![T::zero(); d.n * d.p];
    let mut gy = vec![T::zero(); d.n * d.p];
    const CHUNK: usize = 256;
    let body = |n: usize, p0: usize, gxc: &mut [T], gyc: &mut [T]| {
        let one = T::one();
        for (k, (ox, oy)) in gxc.iter_mut().zip(gyc.iter_mut()).enumerate() {
            let p = p0 + k;
            let (x, y) = pos(n, p);
            let l = locate(x, y, d.h, d.w, pad);
            if l.nan {
                *ox = T::nan();
                *oy = T::nan();
                continue;
            }
            let (mut sx, mut sy) = (T::zero(), T::zero());
            for c in 0..d.c {
                let g = grad_out[(n * d.c + c) * d.p + p];
                if g == T::zero() {
                    continue;
                }
                let ip = &img[(n * d.c + c) * plane_in..(n * d.c + c + 1) * plane_in];
                let v = tap_values(ip, &l);
                sx += g * ((one - l.ly) * (v[1] - v[0]) + l.ly * (v[3] - v[2]));
                sy += g * ((one - l.lx) * (v[2] - v[0]) + l.lx * (v[3] - v[1]));
            }
            *ox = sx * l.dcx;
            *oy = sy * l.dcy;
        }
    };
    if d.p == 0 {
        return (gx, gy);
    }
    let run = |(n, (gxn, gyn)): (usize, (&mut [T], &mut [T]))| {
        for (j, (gxc, gyc)) in gxn.chunks_mut(CHUNK).zip(gyn.chunks_mut(CHUNK)).enumerate() {
            body(n, j * CHUNK, gxc, gyc);
        }
    };
    if d.n * d.c * d.p >= PAR_MIN_WORK {
        gx.par_chunks_mut(d.p)
            .zip(gy.par_chunks_mut(d.p))
            .enumerate()
            .for_each(|(n, (gxn, gyn))| {
                gxn.par_chunks_mut(CHUNK)
                    .zip(gyn.par_chunks_mut(CHUNK))
                    .enumerate()
                    .for_each(|(j, (gxc, gyc))| body(n, j * CHUNK, gxc, gyc));
            });
    } else {
        gx.chunks_mut(d.p)
            .zip(gy.chunks_mut(d.p))
            .enumerate()
            .for_each(run);
    }
    (gx, gy)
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

    /// Naive per-sample bilinear read with either padding.
    fn naive(img: &[f64], h: usize, w: usize, x: f64, y: f64, pad: Padding) -> f64 {
        let (x, y) = match pad {
            Padding::Border => (x.clamp(0.0, (w - 1) as f64), y.clamp(0.0, (h - 1) as f64)),
            Padding::Zeros => (x, y),
        };
        let (x0, y0) = (x.floor(), y.floor());
        let mut s = 0.0;
        for (yy, xx) in [
            (y0, x0),
            (y0, x0 + 1.0),
            (y0 + 1.0, x0),
            (y0 + 1.0, x0 + 1.0),
        ] {
            let wt = (1.0 - (x - xx).abs()) * (1.0 - (y - yy).abs());
            if yy >= 0.0 && xx >= 0.0 && yy < h as f64 && xx < w as f64 {
                s += wt * img[yy as usize * w + xx as usize];
            }
        }
        s
    }

    #[test]
    fn forward_matches_naive_and_backward_is_adjoint() {
        let d = SampleDims {
            n: 2,
            c: 3,
            h: 5,
            w: 6,
            p: 17,
        };
        let img = lcg(d.n * d.c * d.h * d.w, 1);
        let xs: Vec<f64> = lcg(d.n * d.p, 2).iter().map(|v| v * 4.5 + 2.5).collect();
        let ys: Vec<f64> = lcg(d.n * d.p, 3).iter().map(|v| v * 4.0 + 2.0).collect();
        for pad in [Padding::Zeros, Padding::Border] {
            let pos = |n: usize, p: usize| (xs[n * d.p + p], ys[n * d.p + p]);
            let out = sample_forward(&img, d, pad, pos);
            for n in 0..d.n {
                for c in 0..d.c {
                    for p in 0..d.p {
                        let e = naive(
                            &img[(n * d.c + c) * 30..],
                            5,
                            6,
                            xs[n * d.p + p],
                            ys[n * d.p + p],
                            pad,
                        );
                        assert!((out[(n * d.c + c) * d.p + p] - e).abs() < 1e-13);
                    }
                }
            }
            let g = lcg(out.len(), 4);
            let gi = sample_backward_img(&g, d, pad, pos);
            let lhs: f64 = out.iter().zip(&g).map(|(a, b)| a * b).sum();
            let rhs: f64 = img.iter().zip(&gi).map(|(a, b)| a * b).sum();
            assert!((lhs - rhs).abs() < 1e-12);
        }
    }

    #[test]
    fn far_outside_and_nan() {
        let d = SampleDims {
            n: 1,
            c: 1,
            h: 3,
            w: 3,
            p: 4,
        };
        let img = vec![1.0f32; 9];
        let pts = [
            (-1e30f32, 0.5),
            (1e30, 1.0),
            (f32::INFINITY, 1.0),
            (f32::NAN, 1.0),
        ];
        let out = sample_forward(&img, d, Padding::Zeros, |_, p| pts[p]);
        assert_eq!(&out[..3], &[0.0, 0.0, 0.0]);
        assert!(out[3].is_nan());
        let out = sample_forward(&img, d, Padding::Border, |_, p| pts[p]);
        assert_eq!(&out[..3], &[1.0, 1.0, 1.0]);
    }
}
