//! Bilinear sampling: the backward flow warp and PyTorch's `grid_sample`, one fused op each
//! over one shared kernel ([`crate::tensor::kernels::sample`]), with gradients for the image
//! and for the flow / grid. Pixel convention `align_corners = True`: pixel `(v, u)` has its
//! centre at `(x = u, y = v)`.
//!
//! Saved for backward: the image and the flow (or grid), both sharing storage with the
//! caller's tensors. Nothing per sample is stored: taps and weights are recomputed.

use super::Op;
pub use crate::tensor::kernels::sample::Padding;
use crate::tensor::kernels::sample::{
    SampleDims, sample_backward_img, sample_backward_pos, sample_forward,
};
use crate::tensor::{Element, Tensor};

/// A recorded sampling op. Inputs, in order: the image and the flow (or grid).
pub(crate) enum SampleOp<T: Element> {
    FlowWarp {
        img: Tensor<T>,
        flow: Tensor<T>,
        padding: Padding,
    },
    GridSample {
        img: Tensor<T>,
        grid: Tensor<T>,
        padding: Padding,
    },
}

/// Sample positions of a flow warp: `(u + dx, v + dy)` for pixel `p = v·W + u`.
fn flow_positions<T: Element>(
    flow: &[T],
    h: usize,
    w: usize,
) -> impl Fn(usize, usize) -> (T, T) + Sync + '_ {
    move |n, p| {
        let (u, v) = (p % w, p / w);
        let base = n * 2 * h * w;
        (
            T::of(u as f64) + flow[base + p],
            T::of(v as f64) + flow[base + h * w + p],
        )
    }
}

/// Sample positions of `grid_sample(align_corners=True)`: `x = (g_x + 1)/2·(W − 1)`,
/// `y = (g_y + 1)/2·(H − 1)` (PyTorch's operation order).
fn grid_positions<T: Element>(
    grid: &[T],
    p_per: usize,
    h: usize,
    w: usize,
) -> impl Fn(usize, usize) -> (T, T) + Sync + '_ {
    let (sx, sy) = (T::of((w - 1) as f64), T::of((h - 1) as f64));
    let (one, two) = (T::one(), T::of(2.0));
    move |n, p| {
        let k = 2 * (n * p_per + p);
        (
            ((grid[k] + one) / two) * sx,
            ((grid[k + 1] + one) / two) * sy,
        )
    }
}

impl<T: Element> SampleOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            SampleOp::FlowWarp { img, flow, padding } => {
                let [n, c, h, w] = img.dims::<4>("flow_warp");
                let d = SampleDims {
                    n,
                    c,
                    h,
                    w,
                    p: h * w,
                };
                let pos = flow_positions(flow.data(), h, w);
                let gi = needs[0].then(|| {
                    Tensor::from_vec(
                        sample_backward_img(grad.data(), d, padding, &pos),
                        img.shape(),
                    )
                });
                let gf = needs[1].then(|| {
                    let (gx, gy) = sample_backward_pos(img.data(), grad.data(), d, padding, &pos);
                    // (N, 2, H, W): channel 0 = ∂/∂dx, channel 1 = ∂/∂dy (d pos / d flow = 1)
                    let mut g = Vec::with_capacity(2 * n * h * w);
                    for b in 0..n {
                        g.extend_from_slice(&gx[b * h * w..(b + 1) * h * w]);
                        g.extend_from_slice(&gy[b * h * w..(b + 1) * h * w]);
                    }
                    Tensor::from_vec(g, flow.shape())
                });
                vec![gi, gf]
            }
            SampleOp::GridSample { img, grid, padding } => {
                let [n, c, h, w] = img.dims::<4>("grid_sample");
                let [_, ho, wo, _] = grid.dims::<4>("grid_sample");
                let d = SampleDims {
                    n,
                    c,
                    h,
                    w,
                    p: ho * wo,
                };
                let pos = grid_positions(grid.data(), ho * wo, h, w);
                let gi = needs[0].then(|| {
                    Tensor::from_vec(
                        sample_backward_img(grad.data(), d, padding, &pos),
                        img.shape(),
                    )
                });
                let gg = needs[1].then(|| {
                    let (gx, gy) = sample_backward_pos(img.data(), grad.data(), d, padding, &pos);
                    // d x / d g_x = (W − 1)/2, d y / d g_y = (H − 1)/2
                    let (sx, sy) = (T::of((w - 1) as f64 / 2.0), T::of((h - 1) as f64 / 2.0));
                    let g: Vec<T> = gx
                        .iter()
                        .zip(&gy)
                        .flat_map(|(&a, &b)| [a * sx, b * sy])
                        .collect();
                    Tensor::from_vec(g, grid.shape())
                });
                vec![gi, gg]
            }
        }
    }
}

impl<T: Element> Tensor<T> {
    /// Backward warp of `img (N, C, H, W)` by `flow (N, 2, H, W)` (channel 0 = dx along W,
    /// channel 1 = dy along H, in pixels): `out[n,c,v,u] = img[n,c](u + dx, v + dy)`, read
    /// bilinearly with pixel centres at integers (PyTorch `grid_sample(bilinear,
    /// align_corners=True)` at the normalised `2x/(W−1) − 1`, without the round trip).
    /// [`Padding::Zeros`]: taps outside the image read 0; [`Padding::Border`]: coordinates
    /// are clamped to `[0, W−1] × [0, H−1]` (zero gradient at and beyond the borders).
    /// Differentiable in both the image (a linear map) and the flow.
    pub fn flow_warp(&self, flow: &Tensor<T>, padding: Padding) -> Tensor<T> {
        let [n, c, h, w] = self.dims::<4>("flow_warp");
        let fs = flow.dims::<4>("flow_warp");
        assert!(
            fs == [n, 2, h, w],
            "flow_warp: flow of shape {:?} does not match image of shape {:?} (expected [{n}, 2, {h}, {w}])",
            flow.shape(),
            self.shape()
        );
        assert!(
            h > 0 && w > 0,
            "flow_warp: empty image of shape {:?}",
            self.shape()
        );
        let d = SampleDims {
            n,
            c,
            h,
            w,
            p: h * w,
        };
        let y = sample_forward(self.data(), d, padding, flow_positions(flow.data(), h, w));
        Tensor::from_op(y, vec![n, c, h, w], &[self, flow], || {
            Op::Sample(SampleOp::FlowWarp {
                img: self.detach(),
                flow: flow.detach(),
                padding,
            })
        })
    }

    /// PyTorch `F.grid_sample(img, grid, mode='bilinear', align_corners=True)`:
    /// `img (N, C, H, W)`, `grid (N, Ho, Wo, 2)` with `[…, 0] = g_x` (width) and
    /// `[…, 1] = g_y` in `[−1, 1]` (−1/+1 are the centres of the first/last pixel), output
    /// `(N, C, Ho, Wo)` sampled at `x = (g_x + 1)/2·(W − 1)`, `y = (g_y + 1)/2·(H − 1)`.
    /// Same kernel and padding rules as [`Tensor::flow_warp`]; differentiable in both inputs.
    pub fn grid_sample(&self, grid: &Tensor<T>, padding: Padding) -> Tensor<T> {
        let [n, c, h, w] = self.dims::<4>("grid_sample");
        let [gn, ho, wo, two] = grid.dims::<4>("grid_sample");
        assert!(
            gn == n && two == 2,
            "grid_sample: grid of shape {:?} does not match image of shape {:?} (expected [{n}, Ho, Wo, 2])",
            grid.shape(),
            self.shape()
        );
        assert!(
            h > 0 && w > 0,
            "grid_sample: empty image of shape {:?}",
            self.shape()
        );
        let d = SampleDims {
            n,
            c,
            h,
            w,
            p: ho * wo,
        };
        let y = sample_forward(
            self.data(),
            d,
            padding,
            grid_positions(grid.data(), ho * wo, h, w),
        );
        Tensor::from_op(y, vec![n, c, ho, wo], &[self, grid], || {
            Op::Sample(SampleOp::GridSample {
                img: self.detach(),
                grid: grid.detach(),
                padding,
            })
        })
    }
}
