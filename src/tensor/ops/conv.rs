//! Convolutions on NCHW / NCDHW tensors: `conv2d`, `conv3d`, `conv_transpose2d`,
//! `conv_transpose3d` (PyTorch semantics: cross-correlation, zero padding, transposed weights
//! `(Cin, Cout, k..)`). Kernels: [`crate::tensor::kernels::conv`] — one tiled im2col + GEMM
//! lowering for all four, 2-D being 3-D with depth 1.
//!
//! What each recorded op keeps for its backward: the input `x` and the weight `w` (detached
//! views sharing their storage, no copy) and the geometry; never the column buffer, which the
//! backward recomputes tile by tile. The bias is not kept (its gradient needs only `dy`).

use super::Op;
use crate::tensor::kernels::conv::{
    ConvGeom, ConvOptions, bias_backward, conv_backward_input, conv_backward_weight, conv_forward,
    conv_transpose_forward,
};
use crate::tensor::{Element, Tensor};

/// A recorded convolution and what its backward needs. Inputs are `[x, w]` or `[x, w, bias]`.
pub(crate) enum ConvOp<T: Element> {
    /// `y = conv(x; w) + b`, geometry of that convolution.
    Conv {
        x: Tensor<T>,
        w: Tensor<T>,
        geom: ConvGeom,
        out_shape: Vec<usize>,
    },
    /// `y = convᵀ(x; w) + b`, the geometry of the convolution it is the adjoint of
    /// (`geom.input` = the transposed output, `geom.output` = the transposed input).
    ConvTranspose {
        x: Tensor<T>,
        w: Tensor<T>,
        geom: ConvGeom,
        out_shape: Vec<usize>,
    },
}

impl<T: Element> ConvOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        let opts = ConvOptions::default();
        let gy = grad.data();
        let need = |i: usize| needs.get(i).copied().unwrap_or(false);
        match self {
            // dx = convᵀ(dy; w), dw = Σ dy·colᵀ(x), db = Σ dy
            ConvOp::Conv {
                x,
                w,
                geom: g,
                out_shape,
            } => {
                debug_assert_eq!(grad.shape(), &out_shape[..]);
                let gx = need(0).then(|| {
                    let mut gx = vec![T::zero(); g.x_len()];
                    conv_backward_input(gy, w.data(), &mut gx, &g, false, &opts);
                    Tensor::from_vec(gx, x.shape())
                });
                let gw = need(1).then(|| {
                    let mut gw = vec![T::zero(); g.w_len()];
                    conv_backward_weight(x.data(), gy, &mut gw, &g, false, &opts);
                    Tensor::from_vec(gw, w.shape())
                });
                let mut out = vec![gx, gw];
                if needs.len() > 2 {
                    out.push(need(2).then(|| {
                        let mut gb = vec![T::zero(); g.c_out];
                        bias_backward(gy, &mut gb, g.batch, g.c_out, g.out_spatial(), false);
                        Tensor::from_vec(gb, &[g.c_out])
                    }));
                }
                out
            }
            // y = convᵀ(x): dx = conv(dy; w), dw = Σ x·colᵀ(dy) (dW of the conv with the roles
            // of input and output gradient swapped), db = Σ dy
            ConvOp::ConvTranspose {
                x,
                w,
                geom: g,
                out_shape,
            } => {
                debug_assert_eq!(grad.shape(), &out_shape[..]);
                let gx = need(0).then(|| {
                    let mut gx = vec![T::zero(); g.y_len()];
                    conv_forward(gy, w.data(), None, &mut gx, &g, &opts);
                    Tensor::from_vec(gx, x.shape())
                });
                let gw = need(1).then(|| {
                    let mut gw = vec![T::zero(); g.w_len()];
                    conv_backward_weight(gy, x.data(), &mut gw, &g, false, &opts);
                    Tensor::from_vec(gw, w.shape())
                });
                let mut out = vec![gx, gw];
                if needs.len() > 2 {
                    out.push(need(2).then(|| {
                        let mut gb = vec![T::zero(); g.c_in];
                        bias_backward(gy, &mut gb, g.batch, g.c_in, g.in_spatial(), false);
                        Tensor::from_vec(gb, &[g.c_in])
                    }));
                }
                out
            }
        }
    }
}

/// `[D, H, W]` from a 2-D (`D = 1`) or 3-D spatial triple.
fn spatial<const R: usize>(s: &[usize]) -> [usize; 3] {
    match R {
        2 => [1, s[0], s[1]],
        _ => [s[0], s[1], s[2]],
    }
}

/// A 2-D parameter `[h, w]` as `[1 (or `depth`), h, w]`; a 3-D one as is.
fn lift<const R: usize>(p: [usize; R], depth: usize) -> [usize; 3] {
    match R {
        2 => [depth, p[0], p[1]],
        _ => [p[0], p[1], p[2]],
    }
}

/// Checks ranks, channels and bias of a (transposed) convolution, and returns
/// `(N, C_x, spatial(x), w.shape[0], w.shape[1], spatial(w))`.
fn check_shapes<T: Element, const R: usize>(
    op: &str,
    x: &Tensor<T>,
    w: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    bias_len_from_w1: bool,
) -> (usize, usize, [usize; 3], usize, usize, [usize; 3]) {
    let rank = R + 2;
    let shapes = || {
        format!(
            "x shape {:?}, w shape {:?}{}",
            x.shape(),
            w.shape(),
            bias.map(|b| format!(", bias shape {:?}", b.shape()))
                .unwrap_or_default()
        )
    };
    assert!(
        x.rank() == rank,
        "{op}: expected a {rank}-d input, got {}",
        shapes()
    );
    assert!(
        w.rank() == rank,
        "{op}: expected a {rank}-d weight, got {}",
        shapes()
    );
    let (xs, ws) = (x.shape(), w.shape());
    let (w0, w1) = (ws[0], ws[1]);
    let (cx, cw) = if bias_len_from_w1 {
        (xs[1], w0)
    } else {
        (xs[1], w1)
    };
    assert!(
        cx == cw,
        "{op}: input has {cx} channels but the weight expects {cw} ({}; weight layout {})",
        shapes(),
        if bias_len_from_w1 {
            "(Cin, Cout, k..)"
        } else {
            "(Cout, Cin, k..)"
        }
    );
    let cb = if bias_len_from_w1 { w1 } else { w0 };
    if let Some(b) = bias {
        assert!(
            b.shape() == [cb],
            "{op}: bias must have shape [{cb}], got {}",
            shapes()
        );
    }
    (
        xs[0],
        xs[1],
        spatial::<R>(&xs[2..]),
        w0,
        w1,
        spatial::<R>(&ws[2..]),
    )
}

fn conv_nd<T: Element, const R: usize>(
    op: &str,
    x: &Tensor<T>,
    w: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    stride: [usize; R],
    padding: [usize; R],
    dilation: [usize; R],
) -> Tensor<T> {
    let (n, cin, input, cout, _, kernel) = check_shapes::<T, R>(op, x, w, bias, false);
    let g = ConvGeom::new(n, cin, cout, input, kernel, lift(stride, 1), lift(padding, 0), lift(dilation, 1)).unwrap_or_else(|e| {
        panic!("{op}: {e}: x shape {:?}, w shape {:?}, stride {stride:?}, padding {padding:?}, dilation {dilation:?}", x.shape(), w.shape())
    });
    let mut y = vec![T::zero(); g.y_len()];
    conv_forward(
        x.data(),
        w.data(),
        bias.map(|b| b.data()),
        &mut y,
        &g,
        &ConvOptions::default(),
    );
    let mut shape = vec![n, cout];
    shape.extend_from_slice(&g.output[3 - R..]);
    let out_shape = shape.clone();
    let inputs: Vec<&Tensor<T>> = [Some(x), Some(w), bias].into_iter().flatten().collect();
    Tensor::from_op(y, shape, &inputs, || {
        Op::Conv(ConvOp::Conv {
            x: x.detach(),
            w: w.detach(),
            geom: g,
            out_shape,
        })
    })
}

#[allow(clippy::too_many_arguments)]
fn conv_transpose_nd<T: Element, const R: usize>(
    op: &str,
    x: &Tensor<T>,
    w: &Tensor<T>,
    bias: Option<&Tensor<T>>,
    stride: [usize; R],
    padding: [usize; R],
    output_padding: [usize; R],
    dilation: [usize; R],
) -> Tensor<T> {
    let (n, cin, input, _, cout, kernel) = check_shapes::<T, R>(op, x, w, bias, true);
    let g = ConvGeom::transposed(n, cin, cout, input, kernel, lift(stride, 1), lift(padding, 0), lift(output_padding, 0), lift(dilation, 1)).unwrap_or_else(|e| {
        panic!(
            "{op}: {e}: x shape {:?}, w shape {:?}, stride {stride:?}, padding {padding:?}, output_padding {output_padding:?}, dilation {dilation:?}",
            x.shape(),
            w.shape()
        )
    });
    let mut y = vec![T::zero(); g.x_len()];
    conv_transpose_forward(
        x.data(),
        w.data(),
        bias.map(|b| b.data()),
        &mut y,
        &g,
        &ConvOptions::default(),
    );
    let mut shape = vec![n, cout];
    shape.extend_from_slice(&g.input[3 - R..]);
    let out_shape = shape.clone();
    let inputs: Vec<&Tensor<T>> = [Some(x), Some(w), bias].into_iter().flatten().collect();
    Tensor::from_op(y, shape, &inputs, || {
        Op::Conv(ConvOp::ConvTranspose {
            x: x.detach(),
            w: w.detach(),
            geom: g,
            out_shape,
        })
    })
}

impl<T: Element> Tensor<T> {
    /// 2-D convolution (cross-correlation, zero padding), PyTorch `F.conv2d`:
    /// `y[n,o,i,j] = b[o] + Σ_{c,a,e} w[o,c,a,e] · x[n,c, i·s_h − p_h + a·d_h, j·s_w − p_w + e·d_w]`.
    ///
    /// `x: (N, Cin, H, W)`, `w: (Cout, Cin, kH, kW)`, `bias: (Cout)`, pairs are `[h, w]`;
    /// `y: (N, Cout, Ho, Wo)`, `out = floor((in + 2p − d(k−1) − 1)/s) + 1`. Panics naming the
    /// op and the shapes on a wrong rank, a channel mismatch, a bias of the wrong shape, or a
    /// dilated kernel larger than the padded input.
    pub fn conv2d(
        &self,
        w: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        stride: [usize; 2],
        padding: [usize; 2],
        dilation: [usize; 2],
    ) -> Tensor<T> {
        conv_nd("conv2d", self, w, bias, stride, padding, dilation)
    }

    /// A square convolution of stride `f` over `self` upsampled ×`f` by nearest neighbour,
    /// computed on `self` itself: equal (up to rounding) to
    /// `self.resize_nearest([f·H, f·W]).conv2d(w, bias, [f, f], [p, p], [1, 1])`.
    ///
    /// Why: with stride = upsampling factor, output `o` reads the fine rows `f·o − p + t`
    /// (`t < k`), which are the coarse rows `o + j(t)`, `j(t) = ⌊(t − p)/f⌋`; so the fine
    /// convolution is a stride-1 convolution of the coarse input with the folded kernel
    /// `w'[·,·,a,b] = Σ_{j(t)=a+j₀} Σ_{j(u)=b+j₀} w[·,·,t,u]` (`j₀ = −⌈p/f⌉`, `⌈(k+q)/f⌉` taps per
    /// axis, `q = f⌈p/f⌉ − p`), zero-padded by `⌈p/f⌉` before and whatever the output size needs
    /// after — `k²` taps on `f²`-times more positions become `⌈(k+q)/f⌉²` taps on the coarse
    /// ones (PoseNet's 7×7 first convolution on its ×2 cost volume: 16 taps instead of 49,
    /// and no upsampled copy). The fold is a pad, a reshape and a sum of `w`, so the gradients
    /// of `self`, `w` and `bias` are those of the composition.
    ///
    /// `self: (N, C, H, W)`, `w: (Cout, C, k, k)`, `bias: (Cout)`; output
    /// `(N, Cout, ⌊(fH + 2p − k)/f⌋ + 1, ⌊(fW + 2p − k)/f⌋ + 1)`. Panics naming the op and the
    /// shapes on a channel mismatch, a non-square kernel, `f = 0`, or a kernel larger than the
    /// padded upsampled input.
    pub fn conv2d_nearest_up(
        &self,
        w: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        factor: usize,
        padding: usize,
    ) -> Tensor<T> {
        let [_, c, h, wd] = self.dims::<4>("conv2d_nearest_up");
        let [co, ci, kh, kw] = w.dims::<4>("conv2d_nearest_up");
        let (f, p, k) = (factor, padding, kh);
        assert!(
            ci == c && kh == kw && f > 0 && f * h + 2 * p >= k && f * wd + 2 * p >= k,
            "conv2d_nearest_up: input {:?}, weight {:?}, factor {f}, padding {p}: needs matching channels, a square kernel, factor ≥ 1 and a kernel within the padded upsampled input",
            self.shape(),
            w.shape()
        );
        let before = p.div_ceil(f);
        let q = f * before - p;
        let kc = (k + q).div_ceil(f);
        let folded = w
            .pad_zeros(&[(0, 0), (0, 0), (q, kc * f - k - q), (q, kc * f - k - q)])
            .reshape(&[co, c, kc, f, kc, f])
            .sum_axes(&[3, 5], false);
        // the padded coarse length is `out + kc − 1`: `before` zeros, then the rows some output
        // reads (all of them, or fewer), then zeros after; one crop at most and one padded copy
        let mut x = self.clone();
        let mut pads = [(0, 0); 4];
        for (axis, len) in [(2, h), (3, wd)] {
            let need = (f * len + 2 * p - k) / f + kc;
            let kept = len.min(need - before);
            if kept < len {
                x = x.narrow(axis, 0, kept);
            }
            pads[axis] = (before, need - before - kept);
        }
        let x = x.pad_zeros(&pads);
        x.conv2d(&folded, bias, [1, 1], [0, 0], [1, 1])
    }

    /// 2-D transposed convolution, PyTorch `F.conv_transpose2d` (dilation 1), the adjoint of
    /// `conv2d` in its input: `y[n,o, i·s − p + a, j·s − p + e] += x[n,c,i,j] · w[c,o,a,e]`,
    /// plus `b[o]`.
    ///
    /// `x: (N, Cin, H, W)`, `w: (Cin, Cout, kH, kW)`, `bias: (Cout)`;
    /// `y: (N, Cout, Ho, Wo)`, `out = (in − 1)s − 2p + k + output_padding`,
    /// `output_padding < stride`. Panics naming the op and the shapes on misuse.
    pub fn conv_transpose2d(
        &self,
        w: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        stride: [usize; 2],
        padding: [usize; 2],
        output_padding: [usize; 2],
    ) -> Tensor<T> {
        conv_transpose_nd(
            "conv_transpose2d",
            self,
            w,
            bias,
            stride,
            padding,
            output_padding,
            [1, 1],
        )
    }

    /// 3-D convolution, PyTorch `F.conv3d`: as [`Tensor::conv2d`] over `(D, H, W)`.
    ///
    /// `x: (N, Cin, D, H, W)`, `w: (Cout, Cin, kD, kH, kW)`, `bias: (Cout)`, triples are
    /// `[d, h, w]`; `y: (N, Cout, Do, Ho, Wo)`, `out = floor((in + 2p − d(k−1) − 1)/s) + 1`.
    pub fn conv3d(
        &self,
        w: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        stride: [usize; 3],
        padding: [usize; 3],
        dilation: [usize; 3],
    ) -> Tensor<T> {
        conv_nd("conv3d", self, w, bias, stride, padding, dilation)
    }

    /// 3-D transposed convolution, PyTorch `F.conv_transpose3d` (dilation 1): as
    /// [`Tensor::conv_transpose2d`] over `(D, H, W)`.
    ///
    /// `x: (N, Cin, D, H, W)`, `w: (Cin, Cout, kD, kH, kW)`, `bias: (Cout)`;
    /// `y: (N, Cout, Do, Ho, Wo)`, `out = (in − 1)s − 2p + k + output_padding` (PSMNet's
    /// hourglass: k3 s2 p1 op1 doubles each axis).
    pub fn conv_transpose3d(
        &self,
        w: &Tensor<T>,
        bias: Option<&Tensor<T>>,
        stride: [usize; 3],
        padding: [usize; 3],
        output_padding: [usize; 3],
    ) -> Tensor<T> {
        conv_transpose_nd(
            "conv_transpose3d",
            self,
            w,
            bias,
            stride,
            padding,
            output_padding,
            [1, 1, 1],
        )
    }
}
