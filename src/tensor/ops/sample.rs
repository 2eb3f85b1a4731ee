//! (sample ops: being written.)

use crate::tensor::{Element, Tensor};

/// Recorded sample ops (none yet).
pub(crate) enum SampleOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> SampleOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            SampleOp::Never(n, _) => match n {},
        }
    }
}
