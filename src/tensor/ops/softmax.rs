//! (softmax ops: being written.)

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
