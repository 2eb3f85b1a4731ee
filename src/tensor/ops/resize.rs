//! (resize ops: being written. LEAD-FIXED SIGNATURES below: keep them exactly, other modules code against them.)

use crate::tensor::{Element, Tensor};

/// Recorded resize ops (none yet).
pub(crate) enum ResizeOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> ResizeOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            ResizeOp::Never(n, _) => match n {},
        }
    }
}

impl<T: Element> Tensor<T> {
    /// Nearest resize of (N,C,H,W) to `size` = [H', W'] (PyTorch: src = floor(dst·in/out)).
    pub fn resize_nearest(&self, _size: [usize; 2]) -> Tensor<T> {
        unimplemented!("resize_nearest: being written")
    }
    /// Bilinear resize of (N,C,H,W) to [H', W'].
    pub fn resize_bilinear(&self, _size: [usize; 2], _align_corners: bool) -> Tensor<T> {
        unimplemented!("resize_bilinear: being written")
    }
    /// Trilinear resize of (N,C,D,H,W) to [D', H', W'].
    pub fn resize_trilinear(&self, _size: [usize; 3], _align_corners: bool) -> Tensor<T> {
        unimplemented!("resize_trilinear: being written")
    }
}
