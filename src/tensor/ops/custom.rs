//! User-defined differentiable ops: implement [`CustomOp`] and call [`Tensor::custom_op`].

use crate::tensor::{Element, Tensor};

/// The backward of a user-defined op. It receives ∂L/∂output and returns ∂L/∂input for each
/// input given to [`Tensor::custom_op`], in order (`None` where `needs[i]` is false). It runs
/// under `no_grad`, so it may use any tensor op.
pub trait CustomOp<T: Element> {
    /// A name for messages.
    fn name(&self) -> &str;
    /// The vector-Jacobian product.
    fn backward(self: Box<Self>, grad: &Tensor<T>, needs: &[bool]) -> Vec<Option<Tensor<T>>>;
}

impl<T: Element> Tensor<T> {
    /// Wraps a forward result computed by user code as a differentiable op with `backward`.
    pub fn custom_op(
        data: Vec<T>,
        shape: &[usize],
        inputs: &[&Tensor<T>],
        backward: impl CustomOp<T> + 'static,
    ) -> Tensor<T> {
        Tensor::from_op(data, shape.to_vec(), inputs, || {
            super::Op::Custom(Box::new(backward))
        })
    }
}
