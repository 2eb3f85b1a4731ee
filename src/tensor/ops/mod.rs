//! Every differentiable op, grouped by family. Each family file holds its forwards and one
//! `backward` with an exhaustive `match` over its variants, side by side; `Op::backward`
//! dispatches with an exhaustive `match` over the families, so an op without a backward does
//! not compile.

pub mod conv;
pub mod custom;
pub mod elementwise;
pub mod matmul;
pub mod norm;
pub mod pad;
pub mod pool;
pub mod reduce;
pub mod resize;
pub mod sample;
pub mod shape_ops;
pub mod softmax;

use std::sync::Arc;

use super::autograd::Leaf;
use super::{Element, Tensor};

/// A recorded operation with what it saved for its backward.
#[allow(dead_code)] // families are filled in as their ops land
pub(crate) enum Op<T: Element> {
    /// A leaf that requires grad: its gradient goes into the leaf's cell.
    Leaf(Arc<Leaf<T>>),
    Unary(elementwise::UnaryOp<T>),
    Binary(elementwise::BinaryOp<T>),
    Reduce(reduce::ReduceOp),
    Shape(shape_ops::ShapeOp<T>),
    MatMul(matmul::MatMulOp<T>),
    Conv(conv::ConvOp<T>),
    Pool(pool::PoolOp<T>),
    Resize(resize::ResizeOp<T>),
    Norm(norm::NormOp<T>),
    Softmax(softmax::SoftmaxOp<T>),
    Sample(sample::SampleOp<T>),
    Pad(pad::PadOp<T>),
    Custom(Box<dyn custom::CustomOp<T>>),
}

impl<T: Element> Op<T> {
    /// Gradients for each input (in the order given to `from_op`), `None` where not needed.
    pub(crate) fn backward(self, grad: &Tensor<T>, needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            Op::Leaf(_) => unreachable!("leaves are handled by the tape walk"),
            Op::Unary(op) => op.backward(grad, needs),
            Op::Binary(op) => op.backward(grad, needs),
            Op::Reduce(op) => op.backward(grad, needs),
            Op::Shape(op) => op.backward(grad, needs),
            Op::MatMul(op) => op.backward(grad, needs),
            Op::Conv(op) => op.backward(grad, needs),
            Op::Pool(op) => op.backward(grad, needs),
            Op::Resize(op) => op.backward(grad, needs),
            Op::Norm(op) => op.backward(grad, needs),
            Op::Softmax(op) => op.backward(grad, needs),
            Op::Sample(op) => op.backward(grad, needs),
            Op::Pad(op) => op.backward(grad, needs),
            Op::Custom(op) => op.backward(grad, needs),
        }
    }
}
