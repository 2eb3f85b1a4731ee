//! (conv ops: being written.)

use crate::tensor::{Element, Tensor};

/// Recorded conv ops (none yet).
pub(crate) enum ConvOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> ConvOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            ConvOp::Never(n, _) => match n {},
        }
    }
}
