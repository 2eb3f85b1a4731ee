//! (resize ops: being written.)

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
