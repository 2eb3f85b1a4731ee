//! (norm ops: being written. LEAD-FIXED SIGNATURES below: keep them exactly, other modules code against them.)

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

impl<T: Element> Tensor<T> {
    /// Batch normalisation over all dims but C of (N,C,...) with affine gamma/beta (C), updating
    /// the running statistics in training mode.
    #[allow(clippy::too_many_arguments)]
    pub fn batch_norm(
        &self,
        _gamma: &Tensor<T>,
        _beta: &Tensor<T>,
        _running_mean: &mut Tensor<T>,
        _running_var: &mut Tensor<T>,
        _training: bool,
        _momentum: f64,
        _eps: f64,
    ) -> Tensor<T> {
        unimplemented!("batch_norm: being written")
    }
}
