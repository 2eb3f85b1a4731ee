//! (pad ops: being written.)

use crate::tensor::{Element, Tensor};

/// Recorded pad ops (none yet).
pub(crate) enum PadOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> PadOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            PadOp::Never(n, _) => match n {},
        }
    }
}
