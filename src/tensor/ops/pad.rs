//! (pad ops: being written. LEAD-FIXED SIGNATURES below: keep them exactly, other modules code against them.)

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

/// How padding fills.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadMode {
    Zeros,
    Reflect,
}
impl<T: Element> Tensor<T> {
    /// Pads the last two dims of (N,C,H,W) by [top, bottom, left, right].
    pub fn pad2d(&self, _pads: [usize; 4], _mode: PadMode) -> Tensor<T> {
        unimplemented!("pad2d: being written")
    }
}
