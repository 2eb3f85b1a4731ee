//! The element types a [`Tensor`](super::Tensor) can hold: `f32` for training and `f64` for
//! gradient checks, through one generic code path.

use std::fmt::{Debug, Display};
use std::iter::Sum;
use std::ops::{AddAssign, DivAssign, MulAssign, SubAssign};

use super::autograd::Tape;
use super::gemm::Gemm;

/// A floating-point scalar the engine computes with (`f32` or `f64`).
///
/// Each element type has its own thread-local tape ([`Element::with_tape`]), so `f32` training
/// and `f64` gradient checks never share a graph.
pub trait Element:
    num_traits::Float
    + Copy
    + Send
    + Sync
    + Default
    + Debug
    + Display
    + Sum
    + AddAssign
    + SubAssign
    + MulAssign
    + DivAssign
    + Gemm
    + 'static
{
    /// `"f32"` or `"f64"`, for messages and file formats.
    const NAME: &'static str;
    /// Converts from `f64`, rounding to nearest.
    fn of(v: f64) -> Self;
    /// Converts to `f64` exactly.
    fn as_f64(self) -> f64;
    /// Runs `f` with this element type's thread-local tape.
    fn with_tape<R>(f: impl FnOnce(&mut Tape<Self>) -> R) -> R;
    /// `eˣ` in a form loops vectorise: [`fastmath::exp_f32`](super::fastmath::exp_f32)
    /// (≤ 2 ulp, no libm call) for `f32`; libm's `exp` for `f64`, so gradient checks see the
    /// correctly rounded function.
    fn fast_exp(self) -> Self;
}

thread_local! {
    static TAPE_F32: std::cell::RefCell<Tape<f32>> = std::cell::RefCell::new(Tape::new());
    static TAPE_F64: std::cell::RefCell<Tape<f64>> = std::cell::RefCell::new(Tape::new());
}

impl Element for f32 {
    const NAME: &'static str = "f32";
    #[inline]
    fn of(v: f64) -> Self {
        v as f32
    }
    #[inline]
    fn as_f64(self) -> f64 {
        self as f64
    }
    fn with_tape<R>(f: impl FnOnce(&mut Tape<Self>) -> R) -> R {
        TAPE_F32.with(|t| f(&mut t.borrow_mut()))
    }
    #[inline(always)]
    fn fast_exp(self) -> Self {
        super::fastmath::exp_f32(self)
    }
}

impl Element for f64 {
    const NAME: &'static str = "f64";
    #[inline]
    fn of(v: f64) -> Self {
        v
    }
    #[inline]
    fn as_f64(self) -> f64 {
        self
    }
    fn with_tape<R>(f: impl FnOnce(&mut Tape<Self>) -> R) -> R {
        TAPE_F64.with(|t| f(&mut t.borrow_mut()))
    }
    #[inline(always)]
    fn fast_exp(self) -> Self {
        self.exp()
    }
}
