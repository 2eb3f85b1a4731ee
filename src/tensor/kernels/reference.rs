//! Reference convolutions: the textbook nested loops, in `f64`, with no lowering, tiling,
//! SIMD or threads — the oracle that the fast paths are tested against
//! (`tests/all/tensor_conv.rs`): [`super::conv`]'s im2col + faer GEMM lowering (forward,
//! input gradient, weight gradient, transposed convolution) and [`super::direct_conv`]'s
//! SIMD kernel (every instruction set). Nothing in the crate calls them; they are public so
//! the oracle is written once, next to what it checks, and can be read as the definition.
//!
//! Layouts are those of [`super::conv`] (row-major, PyTorch), described by a [`ConvGeom`]:
//! input `x: (N, Cin, D, H, W)`, weight `w: (Cout, Cin, kD, kH, kW)`, output
//! `y: (N, Cout, Do, Ho, Wo)`; a 2-D convolution has `D = kD = 1` (stride 1, padding 0 on
//! that axis). With stride `s`, padding `p` and dilation `d` per axis, in 2-D:
//!
//! ```text
//! y[n,o,i,j] = b[o] + Σ_c Σ_u Σ_v x[n, c, i·s+u·d−p, j·s+v·d−p] · w[o,c,u,v]
//! ```
//!
//! (3-D: one more index and one more sum), where a term whose input index falls in the zero
//! padding is dropped. The gradients are the same terms summed the other way:
//! `dx[n,c,i·s+u·d−p, …] += w[o,c,u,…]·dy[n,o,i,…]` and `dw[o,c,u,…] += dy[n,o,i,…]·x[n,c,i·s+u·d−p, …]`.
//!
//! The transposed convolution ([`TransposedGeom`]) is written as PyTorch's scatter, not as the
//! adjoint of a convolution (which is how [`super::conv`] computes it), so the test of one
//! against the other means something.

use super::conv::{ConvGeom, conv_transpose_out_size};

/// Flat index `(d·H + h)·W + w` (within one image and channel) of the input read by output
/// position `o = [od, oh, ow]` through kernel tap `k = [a, b, e]`: per axis
/// `o·stride + k·dilation − padding`, or `None` when that falls in the zero padding.
pub fn tap(g: &ConvGeom, o: [usize; 3], k: [usize; 3]) -> Option<usize> {
    let mut idx = 0usize;
    for ax in 0..3 {
        let i = (o[ax] * g.stride[ax] + k[ax] * g.dilation[ax]) as isize - g.padding[ax] as isize;
        if i < 0 || i >= g.input[ax] as isize {
            return None;
        }
        idx = idx * g.input[ax] + i as usize;
    }
    Some(idx)
}

/// Calls `f(y_index, w_index, x_index)` for every non-padding term `x[x_index]·w[w_index]` of
/// the sum giving `y[y_index]` (flat indices into `x`, `w`, `y` of `g`'s shapes), in the order
/// `n, o, od, oh, ow, c, a, b, e` (the reference functions accumulate in that order).
pub fn for_each_term(g: &ConvGeom, mut f: impl FnMut(usize, usize, usize)) {
    let [dout, hout, wout] = g.output;
    let [kd, kh, kw] = g.kernel;
    let (s_in, p, ks) = (
        g.input.iter().product::<usize>(),
        g.output.iter().product::<usize>(),
        kd * kh * kw,
    );
    for n in 0..g.batch {
        for o in 0..g.c_out {
            for od in 0..dout {
                for oh in 0..hout {
                    for ow in 0..wout {
                        let q = (od * hout + oh) * wout + ow;
                        for c in 0..g.c_in {
                            for a in 0..kd {
                                for b in 0..kh {
                                    for e in 0..kw {
                                        if let Some(i) = tap(g, [od, oh, ow], [a, b, e]) {
                                            let wi =
                                                ((o * g.c_in + c) * kd + a) * kh * kw + b * kw + e;
                                            debug_assert!(wi < g.c_out * g.c_in * ks);
                                            f(
                                                (n * g.c_out + o) * p + q,
                                                wi,
                                                (n * g.c_in + c) * s_in + i,
                                            );
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The convolution `y = b + conv(x; w)` by the definition (see the module docs):
/// `x` of length [`ConvGeom::x_len`], `w` of [`ConvGeom::w_len`], `bias` of `Cout` → `y` of
/// [`ConvGeom::y_len`]. The oracle of [`super::conv::conv_forward`] and
/// [`super::direct_conv`]'s forward.
pub fn conv_forward(x: &[f64], w: &[f64], bias: Option<&[f64]>, g: &ConvGeom) -> Vec<f64> {
    let p = g.out_spatial();
    let mut y = vec![0.0; g.y_len()];
    if let Some(b) = bias {
        for (i, v) in y.iter_mut().enumerate() {
            *v = b[(i / p) % g.c_out];
        }
    }
    for_each_term(g, |yi, wi, xi| y[yi] += w[wi] * x[xi]);
    y
}

/// The input gradient `dx[xi] = Σ w[wi]·dy[yi]` over the terms of [`for_each_term`]
/// (`dy` of [`ConvGeom::y_len`] → `dx` of [`ConvGeom::x_len`]). The oracle of
/// [`super::conv::conv_backward_input`].
pub fn conv_backward_input(dy: &[f64], w: &[f64], g: &ConvGeom) -> Vec<f64> {
    let mut dx = vec![0.0; g.x_len()];
    for_each_term(g, |yi, wi, xi| dx[xi] += w[wi] * dy[yi]);
    dx
}

/// The weight gradient `dw[wi] = Σ dy[yi]·x[xi]` over the terms of [`for_each_term`]
/// (→ `dw` of [`ConvGeom::w_len`]). The oracle of [`super::conv::conv_backward_weight`].
pub fn conv_backward_weight(x: &[f64], dy: &[f64], g: &ConvGeom) -> Vec<f64> {
    let mut dw = vec![0.0; g.w_len()];
    for_each_term(g, |yi, wi, xi| dw[wi] += dy[yi] * x[xi]);
    dw
}

/// PyTorch's transposed convolution (`ConvTranspose2d/3d`) written directly, independently of
/// [`ConvGeom::transposed`]: input `x: (N, Cin, in..)`, weight `w: (Cin, Cout, k..)` (note the
/// order), output `y: (N, Cout, out..)` with, per axis,
/// `out = (in − 1)·s − 2p + d·(k − 1) + output_padding + 1`, and
///
/// ```text
/// y[n, o, i·s − p + u·d] += x[n, c, i] · w[c, o, u]   (per spatial axis; terms outside y dropped)
/// ```
///
/// Spatial arrays are `[depth, height, width]`; 2-D is depth 1, kernel depth 1, stride 1,
/// padding 0. The caller picks a geometry with a positive output size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TransposedGeom {
    /// Batch size `N`.
    pub batch: usize,
    /// Input channels `Cin` of the transposed convolution.
    pub c_in: usize,
    /// Output channels `Cout` of the transposed convolution.
    pub c_out: usize,
    /// Input size.
    pub input: [usize; 3],
    /// Kernel size.
    pub kernel: [usize; 3],
    /// Stride per axis (≥ 1).
    pub stride: [usize; 3],
    /// Padding per axis, cropped from both sides of the output.
    pub padding: [usize; 3],
    /// Extra rows at the end of each output axis (`< max(stride, dilation)` in PyTorch).
    pub output_padding: [usize; 3],
    /// Dilation per axis (≥ 1).
    pub dilation: [usize; 3],
}

impl TransposedGeom {
    /// Output size `(in − 1)·s − 2p + d·(k − 1) + output_padding + 1` per axis (the kernels'
    /// own [`conv_transpose_out_size`]; the oracle is independent of the fast paths in its
    /// loops, not in PyTorch's size formula). Panics on a geometry with no valid output.
    pub fn output(&self) -> [usize; 3] {
        std::array::from_fn(|a| {
            conv_transpose_out_size(
                self.input[a],
                self.kernel[a],
                self.stride[a],
                self.padding[a],
                self.output_padding[a],
                self.dilation[a],
            )
            .unwrap_or_else(|| panic!("reference conv_transpose: no valid output for {self:?}"))
        })
    }

    /// Lengths of `x`, `w` and `y`.
    pub fn lens(&self) -> (usize, usize, usize) {
        let s = |a: [usize; 3]| a.iter().product::<usize>();
        (
            self.batch * self.c_in * s(self.input),
            self.c_in * self.c_out * s(self.kernel),
            self.batch * self.c_out * s(self.output()),
        )
    }

    /// Calls `f(x_index, w_index, y_index)` for every term `x[x_index]·w[w_index]` scattered
    /// into `y[y_index]` that lands inside the output, in the order `n, c, id, ih, iw, o, a, b, e`.
    pub fn for_each_term(&self, mut f: impl FnMut(usize, usize, usize)) {
        let t = *self;
        let out = t.output();
        let so: usize = out.iter().product();
        let si: usize = t.input.iter().product();
        let ks: usize = t.kernel.iter().product();
        let (inp, k, s, d) = (t.input, t.kernel, t.stride, t.dilation);
        for n in 0..t.batch {
            for ci in 0..t.c_in {
                for id in 0..inp[0] {
                    for ih in 0..inp[1] {
                        for iw in 0..inp[2] {
                            let xi = (n * t.c_in + ci) * si + (id * inp[1] + ih) * inp[2] + iw;
                            for co in 0..t.c_out {
                                for a in 0..k[0] {
                                    for b in 0..k[1] {
                                        for e in 0..k[2] {
                                            let pos = [
                                                id * s[0] + a * d[0],
                                                ih * s[1] + b * d[1],
                                                iw * s[2] + e * d[2],
                                            ];
                                            let mut ok = true;
                                            let mut idx = 0usize;
                                            for ax in 0..3 {
                                                let v = pos[ax] as isize - t.padding[ax] as isize;
                                                if v < 0 || v >= out[ax] as isize {
                                                    ok = false;
                                                } else {
                                                    idx = idx * out[ax] + v as usize;
                                                }
                                            }
                                            if ok {
                                                let wi = (ci * t.c_out + co) * ks
                                                    + (a * k[1] + b) * k[2]
                                                    + e;
                                                f(xi, wi, (n * t.c_out + co) * so + idx);
                                            }
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The transposed convolution `y = b + convᵀ(x; w)` by the scatter formula of
/// [`TransposedGeom`]. The oracle of [`super::conv::conv_transpose_forward`].
pub fn conv_transpose_forward(
    x: &[f64],
    w: &[f64],
    bias: Option<&[f64]>,
    t: &TransposedGeom,
) -> Vec<f64> {
    let (_, _, ylen) = t.lens();
    let so: usize = t.output().iter().product();
    let mut y: Vec<f64> = (0..ylen)
        .map(|i| bias.map_or(0.0, |b| b[(i / so) % t.c_out]))
        .collect();
    t.for_each_term(|xi, wi, yi| y[yi] += x[xi] * w[wi]);
    y
}

/// The input gradient of [`conv_transpose_forward`]: `dx[xi] = Σ dy[yi]·w[wi]`.
pub fn conv_transpose_backward_input(dy: &[f64], w: &[f64], t: &TransposedGeom) -> Vec<f64> {
    let mut dx = vec![0.0; t.lens().0];
    t.for_each_term(|xi, wi, yi| dx[xi] += dy[yi] * w[wi]);
    dx
}

/// The weight gradient of [`conv_transpose_forward`]: `dw[wi] = Σ dy[yi]·x[xi]`.
pub fn conv_transpose_backward_weight(x: &[f64], dy: &[f64], t: &TransposedGeom) -> Vec<f64> {
    let mut dw = vec![0.0; t.lens().1];
    t.for_each_term(|xi, wi, yi| dw[wi] += dy[yi] * x[xi]);
    dw
}
