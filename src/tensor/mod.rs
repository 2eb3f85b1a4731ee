//! The tensor engine: storage, the tape, the ops, and `gradcheck`.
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
