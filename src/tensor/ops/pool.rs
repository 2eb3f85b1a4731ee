//! (pool ops: being written.)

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
