//! Elementwise ops: unary maps, binary ops with NumPy broadcasting, scalar variants.
//!
//! Each unary op saves only what its derivative needs: its input `x` (abs, log, square, clamp,
//! elu, smooth-L1, …) or its output `y` (exp, sqrt, sigmoid, tanh, relu), never both.

use rayon::prelude::*;

use super::Op;
use crate::tensor::shape::{broadcast_shapes, broadcast_strides, for_each_offset2, strides};
use crate::tensor::{Element, Tensor};

const PAR_MIN: usize = 1 << 15;

/// `f` applied to every element, in parallel for large inputs.
pub(crate) fn map<T: Element>(x: &[T], f: impl Fn(T) -> T + Sync) -> Vec<T> {
    if x.len() >= PAR_MIN {
        x.par_iter().map(|&v| f(v)).collect()
    } else {
        x.iter().map(|&v| f(v)).collect()
    }
}

/// `f` applied to pairs of elements of equal-length slices, in parallel for large inputs.
pub(crate) fn zip_map<T: Element>(a: &[T], b: &[T], f: impl Fn(T, T) -> T + Sync) -> Vec<T> {
    debug_assert_eq!(a.len(), b.len());
    if a.len() >= PAR_MIN {
        a.par_iter()
            .zip(b.par_iter())
            .map(|(&x, &y)| f(x, y))
            .collect()
    } else {
        a.iter().zip(b.iter()).map(|(&x, &y)| f(x, y)).collect()
    }
}

/// The elementwise functions, with their parameters.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Unary<T> {
    Neg,
    Exp,
    Log,
    Sqrt,
    Abs,
    Square,
    Relu,
    /// `x` for x > 0, `a·x` otherwise (a > 0).
    LeakyRelu(T),
    /// `x` for x > 0, `α(eˣ − 1)` otherwise.
    Elu(T),
    Sigmoid,
    Tanh,
    Sin,
    Cos,
    /// `min(max(x, lo), hi)`; gradient passes on the closed interval `[lo, hi]` (as PyTorch).
    Clamp(T, T),
    AddScalar(T),
    MulScalar(T),
    /// `xᵖ` for a constant exponent.
    Powf(T),
    /// Smooth-L1 (Huber with β): `0.5x²/β` if |x| < β, else `|x| − 0.5β`.
    SmoothL1(T),
}

/// Evaluates `body` with `op` bound, in each match arm, to a closure that rebuilds that arm's
/// variant from its parameters: a loop that calls `op()` per element constructs the variant
/// inside the loop body, where the compiler sees it as a constant and specialises the
/// `match` away (one loop per function). Binding the variant itself as a value would not do:
/// captured by the per-element closure, it is a runtime field again (measured: `relu` over
/// 2.5 M values took 11 ms, a jump-table dispatch per element).
macro_rules! with_const_variant {
    ($self:expr, |$op:ident| $body:expr) => {
        with_const_variant!(@arms $self, $op, $body;
            Neg, Exp, Log, Sqrt, Abs, Square, Relu, LeakyRelu(a), Elu(a), Sigmoid, Tanh, Sin, Cos,
            Clamp(lo, hi), AddScalar(c), MulScalar(c), Powf(p), SmoothL1(b))
    };
    (@arms $self:expr, $op:ident, $body:expr; $($v:ident $(($($a:ident),*))?),*) => {
        match $self {
            $(Unary::$v $(($($a),*))? => {
                let $op = move || Unary::<T>::$v $(($($a),*))?;
                $body
            })*
        }
    };
}

impl<T: Element> Unary<T> {
    #[inline(always)]
    fn apply(self, x: T) -> T {
        let half = T::of(0.5);
        match self {
            Unary::Neg => -x,
            Unary::Exp => x.fast_exp(),
            Unary::Log => x.ln(),
            Unary::Sqrt => x.sqrt(),
            Unary::Abs => x.abs(),
            Unary::Square => x * x,
            Unary::Relu => {
                if x > T::zero() {
                    x
                } else {
                    T::zero()
                }
            }
            Unary::LeakyRelu(a) => {
                if x > T::zero() {
                    x
                } else {
                    a * x
                }
            }
            Unary::Elu(a) => {
                if x > T::zero() {
                    x
                } else {
                    a * (x.fast_exp() - T::one())
                }
            }
            Unary::Sigmoid => T::one() / (T::one() + (-x).fast_exp()),
            Unary::Tanh => x.tanh(),
            Unary::Sin => x.sin(),
            Unary::Cos => x.cos(),
            Unary::Clamp(lo, hi) => x.max(lo).min(hi),
            Unary::AddScalar(c) => x + c,
            Unary::MulScalar(c) => x * c,
            Unary::Powf(p) => x.powf(p),
            Unary::SmoothL1(b) => {
                if x.abs() < b {
                    half * x * x / b
                } else {
                    x.abs() - half * b
                }
            }
        }
    }

    /// `apply` over a slice: the variant is matched once, outside the loop, so each loop is
    /// specialised to one function and vectorises (a match per element compiled to a jump
    /// table per element: 6 % of the stereo network's forward).
    fn apply_all(self, x: &[T]) -> Vec<T> {
        with_const_variant!(self, |op| map(x, move |v| op().apply(v)))
    }

    /// `g · derivative(s)` over slices, the variant matched once outside the loop.
    fn chain_all(self, g: &[T], s: &[T]) -> Vec<T> {
        with_const_variant!(self, |op| zip_map(g, s, move |g, s| g * op().derivative(s)))
    }

    /// Whether the derivative is computed from the output (true) or the input (false).
    fn saves_output(self) -> bool {
        matches!(
            self,
            Unary::Exp
                | Unary::Sqrt
                | Unary::Sigmoid
                | Unary::Tanh
                | Unary::Relu
                | Unary::LeakyRelu(_)
        )
    }

    /// Whether the derivative needs no saved tensor.
    fn saves_nothing(self) -> bool {
        matches!(self, Unary::Neg | Unary::AddScalar(_) | Unary::MulScalar(_))
    }

    /// dy/dx, from the saved value `s` (x or y as `saves_output` says).
    #[inline(always)]
    fn derivative(self, s: T) -> T {
        let zero = T::zero();
        let one = T::one();
        match self {
            Unary::Neg => -one,
            Unary::Exp => s,
            Unary::Log => one / s,
            Unary::Sqrt => T::of(0.5) / s,
            Unary::Abs => {
                if s > zero {
                    one
                } else if s < zero {
                    -one
                } else {
                    zero
                }
            }
            Unary::Square => T::of(2.0) * s,
            Unary::Relu => {
                if s > zero {
                    one
                } else {
                    zero
                }
            }
            // from the output, which has the input's sign (a > 0)
            Unary::LeakyRelu(a) => {
                if s > zero {
                    one
                } else {
                    a
                }
            }
            Unary::Elu(a) => {
                if s > zero {
                    one
                } else {
                    a * s.fast_exp()
                }
            }
            Unary::Sigmoid => s * (one - s),
            Unary::Tanh => one - s * s,
            Unary::Sin => s.cos(),
            Unary::Cos => -s.sin(),
            Unary::Clamp(lo, hi) => {
                if s >= lo && s <= hi {
                    one
                } else {
                    zero
                }
            }
            Unary::AddScalar(_) => one,
            Unary::MulScalar(c) => c,
            Unary::Powf(p) => p * s.powf(p - one),
            Unary::SmoothL1(b) => {
                if s.abs() < b {
                    s / b
                } else if s > zero {
                    one
                } else if s < zero {
                    -one
                } else {
                    zero
                }
            }
        }
    }
}

/// A recorded unary op and the one tensor its derivative needs.
pub(crate) struct UnaryOp<T: Element> {
    f: Unary<T>,
    saved: Option<Tensor<T>>,
}

impl<T: Element> UnaryOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        let f = self.f;
        let g = match self.saved {
            None => {
                let d = f.derivative(T::zero());
                map(grad.data(), |g| g * d)
            }
            Some(s) => f.chain_all(grad.data(), s.data()),
        };
        vec![Some(Tensor::from_vec(g, grad.shape()))]
    }
}

impl<T: Element> Tensor<T> {
    pub(crate) fn unary(&self, f: Unary<T>) -> Tensor<T> {
        let out = f.apply_all(self.data());
        Tensor::from_op_with_output(out, self.shape().to_vec(), &[self], |y| {
            let saved = if f.saves_nothing() {
                None
            } else if f.saves_output() {
                Some(y)
            } else {
                Some(self.detach())
            };
            Op::Unary(UnaryOp { f, saved })
        })
    }

    /// `−x`.
    pub fn neg(&self) -> Tensor<T> {
        self.unary(Unary::Neg)
    }
    /// `eˣ`.
    pub fn exp(&self) -> Tensor<T> {
        self.unary(Unary::Exp)
    }
    /// `ln x`.
    pub fn log(&self) -> Tensor<T> {
        self.unary(Unary::Log)
    }
    /// `√x`.
    pub fn sqrt(&self) -> Tensor<T> {
        self.unary(Unary::Sqrt)
    }
    /// `|x|` (subgradient 0 at 0).
    pub fn abs(&self) -> Tensor<T> {
        self.unary(Unary::Abs)
    }
    /// `x²`.
    pub fn square(&self) -> Tensor<T> {
        self.unary(Unary::Square)
    }
    /// `max(x, 0)` (subgradient 0 at 0).
    pub fn relu(&self) -> Tensor<T> {
        self.unary(Unary::Relu)
    }
    /// `x` for x > 0, `slope·x` otherwise (PyTorch's `leaky_relu`; `slope` in (0, 1);
    /// subgradient `slope` at 0).
    pub fn leaky_relu(&self, slope: f64) -> Tensor<T> {
        assert!(
            slope > 0.0 && slope < 1.0,
            "leaky_relu: slope must be in (0, 1), got {slope}"
        );
        self.unary(Unary::LeakyRelu(T::of(slope)))
    }
    /// ELU with parameter `alpha`.
    pub fn elu(&self, alpha: f64) -> Tensor<T> {
        self.unary(Unary::Elu(T::of(alpha)))
    }
    /// `1 / (1 + e⁻ˣ)`.
    pub fn sigmoid(&self) -> Tensor<T> {
        self.unary(Unary::Sigmoid)
    }
    /// `tanh x`.
    pub fn tanh(&self) -> Tensor<T> {
        self.unary(Unary::Tanh)
    }
    /// `sin x`.
    pub fn sin(&self) -> Tensor<T> {
        self.unary(Unary::Sin)
    }
    /// `cos x`.
    pub fn cos(&self) -> Tensor<T> {
        self.unary(Unary::Cos)
    }
    /// `min(max(x, lo), hi)`; gradient 1 on the closed interval, as PyTorch.
    pub fn clamp(&self, lo: f64, hi: f64) -> Tensor<T> {
        assert!(lo <= hi, "clamp: lo {lo} > hi {hi}");
        self.unary(Unary::Clamp(T::of(lo), T::of(hi)))
    }
    /// `x + c`.
    pub fn add_scalar(&self, c: f64) -> Tensor<T> {
        self.unary(Unary::AddScalar(T::of(c)))
    }
    /// `x · c`.
    pub fn mul_scalar(&self, c: f64) -> Tensor<T> {
        self.unary(Unary::MulScalar(T::of(c)))
    }
    /// `xᵖ`.
    pub fn powf(&self, p: f64) -> Tensor<T> {
        self.unary(Unary::Powf(T::of(p)))
    }
    /// Smooth-L1 of each element (PyTorch's `smooth_l1_loss` with `reduction='none'` applied to
    /// a difference): `0.5x²/β` if |x| < β, else `|x| − 0.5β`.
    pub fn smooth_l1(&self, beta: f64) -> Tensor<T> {
        assert!(beta > 0.0, "smooth_l1: beta must be positive, got {beta}");
        self.unary(Unary::SmoothL1(T::of(beta)))
    }
}

// ----- binary ops with broadcasting --------------------------------------------------------

/// The binary elementwise functions.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Binary {
    Add,
    Sub,
    Mul,
    Div,
    /// Elementwise maximum; ties send the gradient to the first argument.
    Maximum,
    /// Elementwise minimum; ties send the gradient to the first argument.
    Minimum,
}

impl Binary {
    fn name(self) -> &'static str {
        match self {
            Binary::Add => "add",
            Binary::Sub => "sub",
            Binary::Mul => "mul",
            Binary::Div => "div",
            Binary::Maximum => "maximum",
            Binary::Minimum => "minimum",
        }
    }
    #[inline(always)]
    fn apply<T: Element>(self, a: T, b: T) -> T {
        match self {
            Binary::Add => a + b,
            Binary::Sub => a - b,
            Binary::Mul => a * b,
            Binary::Div => a / b,
            Binary::Maximum => {
                if a >= b {
                    a
                } else {
                    b
                }
            }
            Binary::Minimum => {
                if a <= b {
                    a
                } else {
                    b
                }
            }
        }
    }
}

/// A recorded binary op: the inputs it needs (only for mul, div, max, min) and their shapes.
pub(crate) struct BinaryOp<T: Element> {
    f: Binary,
    a: Option<Tensor<T>>,
    b: Option<Tensor<T>>,
    a_shape: Vec<usize>,
    b_shape: Vec<usize>,
}

/// Computes `f(a, b)` broadcast to the common shape.
fn broadcast_apply<T: Element>(
    f: impl Fn(T, T) -> T + Sync,
    a: &Tensor<T>,
    b: &Tensor<T>,
    out_shape: &[usize],
) -> Vec<T> {
    if a.shape() == b.shape() {
        return zip_map(a.data(), b.data(), f);
    }
    let n = crate::tensor::shape::numel(out_shape);
    let (ad, bd) = (a.data(), b.data());
    if b.numel() == 1 {
        let s = bd[0];
        if a.numel() == n {
            return map(ad, |x| f(x, s));
        }
    }
    if a.numel() == 1 && b.numel() == n {
        let s = ad[0];
        return map(bd, |y| f(s, y));
    }
    let sa = broadcast_strides(a.shape(), out_shape);
    let sb = broadcast_strides(b.shape(), out_shape);
    let mut out = vec![T::zero(); n];
    for_each_offset2(out_shape, &sa, &sb, |o, ia, ib| out[o] = f(ad[ia], bd[ib]));
    out
}

/// Sums `g` (of broadcast shape) down to `shape` — the adjoint of broadcasting.
pub(crate) fn reduce_to<T: Element>(g: Tensor<T>, shape: &[usize]) -> Tensor<T> {
    if g.shape() == shape {
        return g;
    }
    let out_shape = g.shape().to_vec();
    let s_src = strides(&out_shape);
    let s_dst = broadcast_strides(shape, &out_shape);
    let mut out = vec![T::zero(); crate::tensor::shape::numel(shape)];
    let gd = g.data();
    for_each_offset2(&out_shape, &s_src, &s_dst, |_, i, j| out[j] += gd[i]);
    Tensor::from_vec(out, shape)
}

impl<T: Element> BinaryOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        let out_shape = grad.shape().to_vec();
        // values of a and b broadcast to the output shape, when the derivative needs them
        fn bcast<'a, T: Element>(
            t: &'a Option<Tensor<T>>,
            out_shape: &[usize],
        ) -> std::borrow::Cow<'a, [T]> {
            let t = t.as_ref().expect("binary backward: saved input missing");
            if t.shape() == out_shape {
                std::borrow::Cow::Borrowed(t.data())
            } else {
                std::borrow::Cow::Owned(super::reduce::expand_values(t, out_shape))
            }
        }
        let g = grad.data();
        let (ga, gb): (Option<Vec<T>>, Option<Vec<T>>) = match self.f {
            Binary::Add => (needs[0].then(|| g.to_vec()), needs[1].then(|| g.to_vec())),
            Binary::Sub => (
                needs[0].then(|| g.to_vec()),
                needs[1].then(|| map(g, |v| -v)),
            ),
            Binary::Mul => {
                let (av, bv) = (bcast(&self.a, &out_shape), bcast(&self.b, &out_shape));
                (
                    needs[0].then(|| zip_map(g, &bv, |g, b| g * b)),
                    needs[1].then(|| zip_map(g, &av, |g, a| g * a)),
                )
            }
            Binary::Div => {
                let (av, bv) = (bcast(&self.a, &out_shape), bcast(&self.b, &out_shape));
                let ga = needs[0].then(|| zip_map(g, &bv, |g, b| g / b));
                let gb = needs[1].then(|| {
                    let t = zip_map(g, &av, |g, a| g * a);
                    zip_map(&t, &bv, |ga, b| -ga / (b * b))
                });
                (ga, gb)
            }
            Binary::Maximum | Binary::Minimum => {
                let (av, bv) = (bcast(&self.a, &out_shape), bcast(&self.b, &out_shape));
                let is_max = self.f == Binary::Maximum;
                let first: Vec<bool> = av
                    .iter()
                    .zip(bv.iter())
                    .map(|(&a, &b)| if is_max { a >= b } else { a <= b })
                    .collect();
                let ga = needs[0].then(|| {
                    g.iter()
                        .zip(&first)
                        .map(|(&g, &f)| if f { g } else { T::zero() })
                        .collect()
                });
                let gb = needs[1].then(|| {
                    g.iter()
                        .zip(&first)
                        .map(|(&g, &f)| if f { T::zero() } else { g })
                        .collect()
                });
                (ga, gb)
            }
        };
        vec![
            ga.map(|v| reduce_to(Tensor::from_vec(v, &out_shape), &self.a_shape)),
            gb.map(|v| reduce_to(Tensor::from_vec(v, &out_shape), &self.b_shape)),
        ]
    }
}

impl<T: Element> Tensor<T> {
    pub(crate) fn binary(&self, other: &Tensor<T>, f: Binary) -> Tensor<T> {
        let out_shape = broadcast_shapes(f.name(), self.shape(), other.shape());
        // one specialised loop per function (see `Unary::apply_all`)
        let out = match f {
            Binary::Add => broadcast_apply(|a, b| Binary::Add.apply(a, b), self, other, &out_shape),
            Binary::Sub => broadcast_apply(|a, b| Binary::Sub.apply(a, b), self, other, &out_shape),
            Binary::Mul => broadcast_apply(|a, b| Binary::Mul.apply(a, b), self, other, &out_shape),
            Binary::Div => broadcast_apply(|a, b| Binary::Div.apply(a, b), self, other, &out_shape),
            Binary::Maximum => {
                broadcast_apply(|a, b| Binary::Maximum.apply(a, b), self, other, &out_shape)
            }
            Binary::Minimum => {
                broadcast_apply(|a, b| Binary::Minimum.apply(a, b), self, other, &out_shape)
            }
        };
        let keeps_inputs = !matches!(f, Binary::Add | Binary::Sub);
        Tensor::from_op(out, out_shape, &[self, other], || {
            Op::Binary(BinaryOp {
                f,
                a: keeps_inputs.then(|| self.detach()),
                b: keeps_inputs.then(|| other.detach()),
                a_shape: self.shape().to_vec(),
                b_shape: other.shape().to_vec(),
            })
        })
    }

    /// `a + b` with broadcasting.
    pub fn add(&self, other: &Tensor<T>) -> Tensor<T> {
        self.binary(other, Binary::Add)
    }
    /// `a − b` with broadcasting.
    pub fn sub(&self, other: &Tensor<T>) -> Tensor<T> {
        self.binary(other, Binary::Sub)
    }
    /// `a · b` elementwise with broadcasting (also masking by a 0/1 tensor).
    pub fn mul(&self, other: &Tensor<T>) -> Tensor<T> {
        self.binary(other, Binary::Mul)
    }
    /// `a / b` with broadcasting.
    pub fn div(&self, other: &Tensor<T>) -> Tensor<T> {
        self.binary(other, Binary::Div)
    }
    /// Elementwise maximum with broadcasting (ties: gradient to `self`).
    pub fn maximum(&self, other: &Tensor<T>) -> Tensor<T> {
        self.binary(other, Binary::Maximum)
    }
    /// Elementwise minimum with broadcasting (ties: gradient to `self`).
    pub fn minimum(&self, other: &Tensor<T>) -> Tensor<T> {
        self.binary(other, Binary::Minimum)
    }
    /// `max(x, c)` for a constant.
    pub fn maximum_scalar(&self, c: f64) -> Tensor<T> {
        self.maximum(&Tensor::scalar(T::of(c)))
    }
    /// `min(x, c)` for a constant.
    pub fn minimum_scalar(&self, c: f64) -> Tensor<T> {
        self.minimum(&Tensor::scalar(T::of(c)))
    }
    /// `c − x`.
    pub fn rsub_scalar(&self, c: f64) -> Tensor<T> {
        self.neg().add_scalar(c)
    }
    /// `c / x`.
    pub fn rdiv_scalar(&self, c: f64) -> Tensor<T> {
        Tensor::scalar(T::of(c)).div(self)
    }
    /// Keeps elements where `mask` is nonzero and zeroes the rest (`x · mask`; the mask is a
    /// constant with the same or a broadcastable shape).
    pub fn mask(&self, mask: &Tensor<T>) -> Tensor<T> {
        self.mul(&mask.detach())
    }
}

macro_rules! impl_operator {
    ($trait:ident, $method:ident, $fn:ident, $scalar_fn:expr) => {
        impl<T: Element> std::ops::$trait<&Tensor<T>> for &Tensor<T> {
            type Output = Tensor<T>;
            fn $method(self, rhs: &Tensor<T>) -> Tensor<T> {
                self.$fn(rhs)
            }
        }
        impl<T: Element> std::ops::$trait<Tensor<T>> for Tensor<T> {
            type Output = Tensor<T>;
            fn $method(self, rhs: Tensor<T>) -> Tensor<T> {
                (&self).$fn(&rhs)
            }
        }
        impl<T: Element> std::ops::$trait<f64> for &Tensor<T> {
            type Output = Tensor<T>;
            fn $method(self, rhs: f64) -> Tensor<T> {
                $scalar_fn(self, rhs)
            }
        }
        impl<T: Element> std::ops::$trait<f64> for Tensor<T> {
            type Output = Tensor<T>;
            fn $method(self, rhs: f64) -> Tensor<T> {
                $scalar_fn(&self, rhs)
            }
        }
    };
}
impl_operator!(Add, add, add, |t: &Tensor<T>, c| t.add_scalar(c));
impl_operator!(Sub, sub, sub, |t: &Tensor<T>, c: f64| t.add_scalar(-c));
impl_operator!(Mul, mul, mul, |t: &Tensor<T>, c| t.mul_scalar(c));
impl_operator!(Div, div, div, |t: &Tensor<T>, c: f64| t.mul_scalar(1.0 / c));

impl<T: Element> std::ops::Neg for &Tensor<T> {
    type Output = Tensor<T>;
    fn neg(self) -> Tensor<T> {
        Tensor::neg(self)
    }
}
