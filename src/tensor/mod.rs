//! The tensor engine: storage, the tape, the ops, and `gradcheck`.

pub mod autograd;
pub mod element;
pub mod gemm;
pub mod kernels;

pub use element::Element;
