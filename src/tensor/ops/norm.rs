//! (norm ops: being written.)

use crate::tensor::{Element, Tensor};

/// Recorded norm ops (none yet).
pub(crate) enum NormOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> NormOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            NormOp::Never(n, _) => match n {},
        }
    }
}
