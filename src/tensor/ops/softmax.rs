//! (softmax ops: being written. LEAD-FIXED SIGNATURES below: keep them exactly, other modules code against them.)

use crate::tensor::{Element, Tensor};

/// Recorded softmax ops (none yet).
pub(crate) enum SoftmaxOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> SoftmaxOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            SoftmaxOp::Never(n, _) => match n {},
        }
    }
}

impl<T: Element> Tensor<T> {
    /// Softmax along `axis`.
    pub fn softmax(&self, _axis: usize) -> Tensor<T> {
        unimplemented!("softmax: being written")
    }
    /// Log-softmax along `axis`.
    pub fn log_softmax(&self, _axis: usize) -> Tensor<T> {
        unimplemented!("log_softmax: being written")
    }
}
