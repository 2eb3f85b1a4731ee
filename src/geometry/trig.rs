//! `sin` and `cos` as differentiable ops.
//!
//! The engine has no trigonometric unary ops; the Euler-angle rotation of a pose vector needs
//! them, so they are written here as [`CustomOp`]s on top of the public tensor API
//! (d sin x / dx = cos x, d cos x / dx = −sin x). Each saves only its (detached) input.

use crate::tensor::{CustomOp, Element, Tensor};

/// Backward of `sin` / `cos`: the saved input and which function it was.
struct TrigBackward<T: Element> {
    x: Tensor<T>,
    cos: bool,
}

impl<T: Element> CustomOp<T> for TrigBackward<T> {
    fn name(&self) -> &str {
        if self.cos { "cos" } else { "sin" }
    }

    fn backward(self: Box<Self>, grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        let g: Vec<T> = grad
            .data()
            .iter()
            .zip(self.x.data())
            .map(|(&g, &x)| if self.cos { -g * x.sin() } else { g * x.cos() })
            .collect();
        vec![Some(Tensor::from_vec(g, grad.shape()))]
    }
}

fn trig<T: Element>(x: &Tensor<T>, cos: bool) -> Tensor<T> {
    let data: Vec<T> = x
        .data()
        .iter()
        .map(|&v| if cos { v.cos() } else { v.sin() })
        .collect();
    Tensor::custom_op(data, x.shape(), &[x], TrigBackward { x: x.detach(), cos })
}

/// `sin x` elementwise (any shape), differentiable: ∂/∂x = cos x.
pub fn sin<T: Element>(x: &Tensor<T>) -> Tensor<T> {
    trig(x, false)
}

/// `cos x` elementwise (any shape), differentiable: ∂/∂x = −sin x.
pub fn cos<T: Element>(x: &Tensor<T>) -> Tensor<T> {
    trig(x, true)
}
