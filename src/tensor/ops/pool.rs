//! Pooling ops on NCHW / NCDHW tensors: max pool (ResNet's 3×3 s2 p1), average pools (the
//! image pyramid, SSIM's 3×3 window, PSMNet's SPP branches) and PyTorch's adaptive average
//! pool. Kernels: [`crate::tensor::kernels::pool`].
//!
//! What each recorded op keeps for its backward: max pool the argmax indices (`u32` per
//! output, never the input); the average pools only their geometry (they are linear).

use super::Op;
use crate::tensor::kernels::pool::{
    AvgPoolGeom, MaxPool2dGeom, adaptive_avg_pool2d_backward, adaptive_avg_pool2d_forward,
    avg_pool_backward, avg_pool_forward, max_pool2d_backward, max_pool2d_forward,
};
use crate::tensor::{Element, Tensor};

/// A recorded pooling op and what its backward needs.
pub(crate) enum PoolOp<T: Element> {
    /// Max pool: where each output was taken from, per plane (`r·W + c`).
    MaxPool2d {
        argmax: Vec<u32>,
        in_shape: Vec<usize>,
    },
    /// Average pool over the last 2 (as `d = 1`) or 3 axes.
    AvgPool {
        geom: AvgPoolGeom,
        in_shape: Vec<usize>,
    },
    /// Adaptive average pool to `out_hw`.
    AdaptiveAvgPool2d {
        out_hw: [usize; 2],
        in_shape: Vec<usize>,
    },
    #[allow(dead_code)]
    _Type(std::convert::Infallible, std::marker::PhantomData<T>),
}

/// `(planes, [d, h, w])` of an NCHW (`d = 1`) or NCDHW shape.
fn planes_dhw(shape: &[usize]) -> (usize, [usize; 3]) {
    match *shape {
        [n, c, h, w] => (n * c, [1, h, w]),
        [n, c, d, h, w] => (n * c, [d, h, w]),
        _ => unreachable!("pooling shapes are checked by the forwards"),
    }
}

impl<T: Element> PoolOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            PoolOp::MaxPool2d { argmax, in_shape } => {
                let (planes, [_, h, w]) = planes_dhw(&in_shape);
                let gx = max_pool2d_backward(grad.data(), &argmax, planes, h * w);
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            }
            PoolOp::AvgPool { geom, in_shape } => {
                let (planes, dhw) = planes_dhw(&in_shape);
                let gx = avg_pool_backward(grad.data(), planes, dhw, geom);
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            }
            PoolOp::AdaptiveAvgPool2d { out_hw, in_shape } => {
                let (planes, [_, h, w]) = planes_dhw(&in_shape);
                let gx = adaptive_avg_pool2d_backward(grad.data(), planes, [h, w], out_hw);
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            }
            PoolOp::_Type(n, _) => match n {},
        }
    }
}

impl<T: Element> Tensor<T> {
    /// Max pooling of `(N, C, H, W)` with a square `kernel`, `stride` and symmetric zero-cost
    /// `padding` filled with −∞ (PyTorch `F.max_pool2d`, `ceil_mode=False`):
    /// `y[n,c,i,j] = max_{0≤a,b<k} x[n,c, i·s − p + a, j·s − p + b]`, output
    /// `(N, C, ⌊(H + 2p − k)/s⌋ + 1, ⌊(W + 2p − k)/s⌋ + 1)`. The gradient goes to the (first)
    /// maximum of each window. Requires `p ≤ k/2`.
    pub fn max_pool2d(&self, kernel: usize, stride: usize, padding: usize) -> Tensor<T> {
        let [n, c, h, w] = self.dims::<4>("max_pool2d");
        let geom = MaxPool2dGeom {
            kernel: [kernel; 2],
            stride: [stride; 2],
            padding: [padding; 2],
        };
        let Some([ho, wo]) = geom.out_size([h, w]) else {
            panic!(
                "max_pool2d: kernel {kernel}, stride {stride}, padding {padding} does not fit input shape {:?} \
                 (need k ≥ 1, s ≥ 1, p ≤ k/2, H + 2p ≥ k, W + 2p ≥ k)",
                self.shape()
            )
        };
        let (y, argmax) = max_pool2d_forward(self.data(), n * c, [h, w], geom);
        Tensor::from_op(y, vec![n, c, ho, wo], &[self], || {
            Op::Pool(PoolOp::MaxPool2d {
                argmax,
                in_shape: self.shape().to_vec(),
            })
        })
    }

    /// Average pooling of `(N, C, H, W)` with a square `kernel` and `stride`, no padding:
    /// `y[n,c,i,j] = (1/k²) Σ_{0≤a,b<k} x[n,c, i·s + a, j·s + b]`, output
    /// `(N, C, ⌊(H − k)/s⌋ + 1, ⌊(W − k)/s⌋ + 1)`; trailing rows/columns that do not fill a
    /// window are ignored.
    pub fn avg_pool2d(&self, kernel: usize, stride: usize) -> Tensor<T> {
        self.avg_pool2d_hw([kernel, kernel], [stride, stride])
    }

    /// [`Tensor::avg_pool2d`] with a rectangular `kernel = [kh, kw]` and `stride = [sh, sw]`.
    pub fn avg_pool2d_hw(&self, kernel: [usize; 2], stride: [usize; 2]) -> Tensor<T> {
        let [_, _, h, w] = self.dims::<4>("avg_pool2d");
        let geom = AvgPoolGeom {
            kernel: [1, kernel[0], kernel[1]],
            stride: [1, stride[0], stride[1]],
        };
        self.avg_pool_with("avg_pool2d", geom, [1, h, w])
    }

    /// PSMNet's SPP pool (`ClampedAvgPool2d(k)` in `psmnet.py`): average pooling with kernel =
    /// stride = `(min(k, H), min(k, W))`. Equal to `avg_pool2d(k, k)` when the map is at least
    /// `k × k`; an axis shorter than `k` is pooled whole. Output
    /// `(N, C, ⌊H/k_h⌋, ⌊W/k_w⌋)`.
    pub fn avg_pool2d_clamped(&self, k: usize) -> Tensor<T> {
        let [_, _, h, w] = self.dims::<4>("avg_pool2d_clamped");
        let (kh, kw) = (k.min(h), k.min(w));
        self.avg_pool2d_hw([kh, kw], [kh, kw])
    }

    /// Average pooling of `(N, C, D, H, W)` with a cubic `kernel` and `stride`, no padding:
    /// `y[n,c,i,j,l] = (1/k³) Σ x[n,c, i·s + a, j·s + b, l·s + e]`, output
    /// `⌊(in − k)/s⌋ + 1` per spatial axis.
    pub fn avg_pool3d(&self, kernel: usize, stride: usize) -> Tensor<T> {
        let [_, _, d, h, w] = self.dims::<5>("avg_pool3d");
        let geom = AvgPoolGeom {
            kernel: [kernel; 3],
            stride: [stride; 3],
        };
        self.avg_pool_with("avg_pool3d", geom, [d, h, w])
    }

    fn avg_pool_with(&self, op: &str, geom: AvgPoolGeom, dhw: [usize; 3]) -> Tensor<T> {
        let Some(out) = geom.out_size(dhw) else {
            panic!(
                "{op}: kernel {:?}, stride {:?} does not fit input shape {:?} (need k ≥ 1, s ≥ 1, k ≤ size)",
                &geom.kernel[5 - self.rank()..],
                &geom.stride[5 - self.rank()..],
                self.shape()
            )
        };
        let (planes, _) = planes_dhw(self.shape());
        let y = avg_pool_forward(self.data(), planes, dhw, geom);
        let mut shape = self.shape()[..2].to_vec();
        shape.extend_from_slice(&out[5 - self.rank()..]);
        Tensor::from_op(y, shape, &[self], || {
            Op::Pool(PoolOp::AvgPool {
                geom,
                in_shape: self.shape().to_vec(),
            })
        })
    }

    /// Adaptive average pooling of `(N, C, H, W)` to `(N, C, out_h, out_w)` with PyTorch's
    /// bins: output row `i` averages input rows `⌊i·H/out_h⌋ .. ⌈(i+1)·H/out_h⌉` (same for
    /// columns); bins may overlap when the sizes do not divide.
    pub fn adaptive_avg_pool2d(&self, out_h: usize, out_w: usize) -> Tensor<T> {
        let [n, c, h, w] = self.dims::<4>("adaptive_avg_pool2d");
        assert!(
            out_h > 0 && out_w > 0 && h > 0 && w > 0,
            "adaptive_avg_pool2d: output size {:?} or input shape {:?} is empty",
            [out_h, out_w],
            self.shape()
        );
        let y = adaptive_avg_pool2d_forward(self.data(), n * c, [h, w], [out_h, out_w]);
        Tensor::from_op(y, vec![n, c, out_h, out_w], &[self], || {
            Op::Pool(PoolOp::AdaptiveAvgPool2d {
                out_hw: [out_h, out_w],
                in_shape: self.shape().to_vec(),
            })
        })
    }
}
