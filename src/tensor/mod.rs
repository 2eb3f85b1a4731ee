//! The tensor engine: storage, the tape, the ops, and `gradcheck`.
//!
//! ## Reading order
//!
//! 1. **The tensor and the tape.** [`Tensor`] (`tensor.rs`) is a shape, shared row-major
//!    storage and its place in the graph; every op makes its output with `Tensor::from_op`,
//!    which calls `autograd::record`. The tape is [`autograd`] (`autograd.rs`): one
//!    [`autograd::Tape`] per element type and thread ([`Element::with_tape`]), a Wengert list
//!    walked once in reverse by [`Tensor::backward`] and then emptied.
//! 2. **The op families.** [`ops`] (`ops/mod.rs`) holds the recorded-op enum `Op`, one variant
//!    per family, and its exhaustive dispatch `Op::backward`. Each family is one file with its
//!    forwards and its backward side by side: [`ops::elementwise`], [`ops::reduce`],
//!    [`ops::shape_ops`], [`ops::matmul`], [`ops::conv`], [`ops::pool`], [`ops::norm`],
//!    [`ops::resize`], [`ops::softmax`], [`ops::sample`], [`ops::pad`], and [`ops::custom`]
//!    for ops of your own ([`CustomOp`]).
//! 3. **One op end to end: [`Tensor::conv2d`]** (`ops/conv.rs`). Forward: check the shapes,
//!    build a [`kernels::conv::ConvGeom`], run [`kernels::conv::conv_forward`], and record
//!    `ConvOp::Conv` (detached `x` and `w`, the geometry) through `Tensor::from_op`.
//!    Backward: the `ConvOp::Conv` arm of `ConvOp::backward`, in the same file:
//!    [`kernels::conv::conv_backward_input`], [`kernels::conv::conv_backward_weight`],
//!    [`kernels::conv::bias_backward`]. Tests: `conv2d_gradcheck` in
//!    `tests/all/tensor_conv_ops.rs` ([`gradcheck`](gradcheck()) against central differences
//!    in `f64`) and `conv2d_matches_pytorch` in `tests/all/tensor_conv_torch.rs`.
//! 4. **The kernels.** [`kernels`]: plain-slice code with no tape. [`kernels::conv`] lowers
//!    every convolution to im2col + [`gemm`] (the one place that calls faer),
//!    [`kernels::direct_conv`] is the SIMD `f32` path (AVX-512, AVX2 + FMA, NEON), and
//!    [`kernels::reference`] holds the naive loops both are tested against
//!    (`tests/all/tensor_conv.rs`).
//!
//! ```
//! use resflow::tensor::Tensor;
//! let x = Tensor::<f64>::from_vec(vec![1.0, 2.0, 3.0], &[3]).requires_grad();
//! let y = x.square().sum(); // y = Σ x²
//! y.backward();
//! assert_eq!(x.grad().unwrap().to_vec(), vec![2.0, 4.0, 6.0]);
//! ```

pub mod autograd;
pub mod element;
pub mod fastmath;
pub mod gemm;
pub mod gradcheck;
pub mod kernels;
pub mod memory;
pub mod ops;
pub mod shape;
#[allow(clippy::module_inception)]
mod tensor;

pub use autograd::{NoGradGuard, clear_tape, is_grad_enabled, no_grad, tape_len};
pub use element::Element;
pub use gradcheck::{GradcheckError, GradcheckOptions, GradcheckReport, Stencil, gradcheck};
pub use ops::custom::CustomOp;
pub use ops::pad::PadMode;
pub use ops::sample::Padding;
pub use tensor::Tensor;
