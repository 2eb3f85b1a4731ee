//! (pool ops: being written. LEAD-FIXED SIGNATURES below: keep them exactly, other modules code against them.)

use crate::tensor::{Element, Tensor};

/// Recorded pool ops (none yet).
pub(crate) enum PoolOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> PoolOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            PoolOp::Never(n, _) => match n {},
        }
    }
}

impl<T: Element> Tensor<T> {
    /// Max pooling (N,C,H,W), −∞ padding.
    pub fn max_pool2d(&self, _kernel: usize, _stride: usize, _padding: usize) -> Tensor<T> {
        unimplemented!("max_pool2d: being written")
    }
    /// Average pooling (N,C,H,W), no padding.
    pub fn avg_pool2d(&self, _kernel: usize, _stride: usize) -> Tensor<T> {
        unimplemented!("avg_pool2d: being written")
    }
    /// Average pooling (N,C,D,H,W), no padding.
    pub fn avg_pool3d(&self, _kernel: usize, _stride: usize) -> Tensor<T> {
        unimplemented!("avg_pool3d: being written")
    }
    /// Adaptive average pooling to (out_h, out_w), PyTorch's bins.
    pub fn adaptive_avg_pool2d(&self, _out_h: usize, _out_w: usize) -> Tensor<T> {
        unimplemented!("adaptive_avg_pool2d: being written")
    }
}
