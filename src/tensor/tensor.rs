//! The tensor type: a shape, contiguous row-major storage shared by reference count, and its
//! place in the autodiff graph.

use std::fmt;
use std::sync::Arc;

use rand::Rng;

use super::Element;
use super::autograd::{self, GradState, Leaf};
use super::ops::Op;
use super::shape;

/// An n-dimensional array of `T` (row-major, contiguous) that can take part in reverse-mode
/// autodiff. Cloning is cheap (the storage is shared); ops never mutate their inputs.
#[derive(Clone)]
pub struct Tensor<T: Element = f32> {
    data: Arc<Vec<T>>,
    shape: Vec<usize>,
    pub(crate) grad: GradState<T>,
}

impl<T: Element> fmt::Debug for Tensor<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.numel().min(8);
        write!(
            f,
            "Tensor<{}>{:?}{:?}",
            T::NAME,
            self.shape,
            &self.data[..n]
        )?;
        if self.numel() > n {
            write!(f, "…")?;
        }
        match self.grad {
            GradState::None => Ok(()),
            GradState::Leaf(_) => write!(f, " (leaf, requires_grad)"),
            GradState::Node { .. } => write!(f, " (grad_fn)"),
        }
    }
}

impl<T: Element> Tensor<T> {
    // ----- construction -------------------------------------------------------------------

    /// A constant tensor of `shape` holding `data` in row-major order.
    /// Panics if `data.len()` is not the product of `shape`.
    pub fn from_vec(data: Vec<T>, shape: &[usize]) -> Self {
        assert_eq!(
            data.len(),
            shape::numel(shape),
            "Tensor::from_vec: {} values do not fill shape {:?}",
            data.len(),
            shape
        );
        Tensor {
            data: Arc::new(data),
            shape: shape.to_vec(),
            grad: GradState::None,
        }
    }

    /// A constant built from `f64` values (handy in tests and fixtures).
    pub fn from_f64s(data: &[f64], shape: &[usize]) -> Self {
        Self::from_vec(data.iter().map(|&v| T::of(v)).collect(), shape)
    }

    /// A rank-0 tensor.
    pub fn scalar(v: T) -> Self {
        Self::from_vec(vec![v], &[])
    }

    /// All elements equal to `v`.
    pub fn full(shape: &[usize], v: T) -> Self {
        Self::from_vec(vec![v; shape::numel(shape)], shape)
    }

    /// All zeros.
    pub fn zeros(shape: &[usize]) -> Self {
        Self::full(shape, T::zero())
    }

    /// All ones.
    pub fn ones(shape: &[usize]) -> Self {
        Self::full(shape, T::one())
    }

    /// Uniform samples in `[lo, hi)` from `rng` (seed it for determinism).
    pub fn rand_uniform(shape: &[usize], lo: f64, hi: f64, rng: &mut impl Rng) -> Self {
        let n = shape::numel(shape);
        Self::from_vec(
            (0..n).map(|_| T::of(rng.gen_range(lo..hi))).collect(),
            shape,
        )
    }

    /// Standard normal samples (Box–Muller) from `rng`, times `std`.
    pub fn randn(shape: &[usize], std: f64, rng: &mut impl Rng) -> Self {
        let n = shape::numel(shape);
        let mut v = Vec::with_capacity(n);
        while v.len() < n {
            let u1: f64 = rng.gen_range(f64::MIN_POSITIVE..1.0);
            let u2: f64 = rng.r#gen();
            let r = (-2.0 * u1.ln()).sqrt();
            v.push(T::of(std * r * (std::f64::consts::TAU * u2).cos()));
            if v.len() < n {
                v.push(T::of(std * r * (std::f64::consts::TAU * u2).sin()));
            }
        }
        Self::from_vec(v, shape)
    }

    /// The output of an op: `data` of `shape`, recorded on the tape with `inputs` if any of
    /// them needs gradient. `op` is built only when the node is recorded.
    pub(crate) fn from_op(
        data: Vec<T>,
        shape: Vec<usize>,
        inputs: &[&Tensor<T>],
        op: impl FnOnce() -> Op<T>,
    ) -> Self {
        debug_assert_eq!(data.len(), shape::numel(&shape));
        let grad = autograd::record(inputs, &shape, op);
        Tensor {
            data: Arc::new(data),
            shape,
            grad,
        }
    }

    /// The output of a view op (reshape, squeeze, …): `self`'s storage, shared, under a new
    /// `shape` with the same number of elements, recorded on the tape like [`Tensor::from_op`].
    /// No copy: ops never write to their inputs, and [`Tensor::data_mut`] copies on write.
    pub(crate) fn view_op(&self, shape: Vec<usize>, op: impl FnOnce() -> Op<T>) -> Self {
        debug_assert_eq!(self.numel(), shape::numel(&shape));
        let grad = autograd::record(&[self], &shape, op);
        Tensor {
            data: Arc::clone(&self.data),
            shape,
            grad,
        }
    }

    /// Like [`Tensor::from_op`], for ops whose backward needs their own output: `op` receives
    /// a detached view of the output (sharing its storage, no copy).
    pub(crate) fn from_op_with_output(
        data: Vec<T>,
        shape: Vec<usize>,
        inputs: &[&Tensor<T>],
        op: impl FnOnce(Tensor<T>) -> Op<T>,
    ) -> Self {
        debug_assert_eq!(data.len(), shape::numel(&shape));
        let mut out = Tensor {
            data: Arc::new(data),
            shape,
            grad: GradState::None,
        };
        let view = out.detach();
        let shape = view.shape.clone();
        out.grad = autograd::record(inputs, &shape, || op(view));
        out
    }

    // ----- inspection ---------------------------------------------------------------------

    /// The shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The rank (number of dimensions).
    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// The number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The shape as a fixed-size array; panics naming `op` if the rank is not `N`.
    pub fn dims<const N: usize>(&self, op: &str) -> [usize; N] {
        assert_eq!(
            self.shape.len(),
            N,
            "{op}: expected a {N}-d tensor, got shape {:?}",
            self.shape
        );
        let mut d = [0; N];
        d.copy_from_slice(&self.shape);
        d
    }

    /// The elements in row-major order.
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// A copy of the elements.
    pub fn to_vec(&self) -> Vec<T> {
        self.data.to_vec()
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> T {
        assert_eq!(
            self.numel(),
            1,
            "item: tensor of shape {:?} has more than one element",
            self.shape
        );
        self.data[0]
    }

    /// The values converted to `f64`.
    pub fn to_f64_vec(&self) -> Vec<f64> {
        self.data.iter().map(|v| v.as_f64()).collect()
    }

    /// A constant copy in another element type (no gradient).
    pub fn cast<U: Element>(&self) -> Tensor<U> {
        Tensor::from_vec(
            self.data.iter().map(|v| U::of(v.as_f64())).collect(),
            &self.shape,
        )
    }

    /// Whether every element is finite.
    pub fn all_finite(&self) -> bool {
        self.data.iter().all(|v| v.is_finite())
    }

    // ----- autodiff -----------------------------------------------------------------------

    /// Makes this tensor a leaf that requires grad (PyTorch's `requires_grad_()`).
    /// Panics on the output of a recorded op (call `detach()` first).
    pub fn requires_grad(mut self) -> Self {
        match self.grad {
            GradState::Leaf(_) => {}
            GradState::None => self.grad = GradState::Leaf(Arc::new(Leaf::new())),
            GradState::Node { .. } => panic!(
                "requires_grad: tensor of shape {:?} is the output of an op; call detach() first",
                self.shape
            ),
        }
        self
    }

    /// Switches gradient tracking of a leaf on or off (freezing a parameter). Turning it off
    /// drops the accumulated gradient.
    pub fn set_requires_grad(&mut self, on: bool) {
        match (&self.grad, on) {
            (GradState::None, true) => self.grad = GradState::Leaf(Arc::new(Leaf::new())),
            (GradState::Leaf(_), false) => self.grad = GradState::None,
            (GradState::Node { .. }, _) => {
                panic!(
                    "set_requires_grad: tensor of shape {:?} is not a leaf",
                    self.shape
                )
            }
            _ => {}
        }
    }

    /// Whether gradient flows to this tensor (a requires-grad leaf or an op output on the tape).
    pub fn needs_grad(&self) -> bool {
        !matches!(self.grad, GradState::None)
    }

    /// Whether this is a leaf that requires grad.
    pub fn is_grad_leaf(&self) -> bool {
        matches!(self.grad, GradState::Leaf(_))
    }

    /// The same values as a constant, cut from the graph (shares storage).
    pub fn detach(&self) -> Self {
        Tensor {
            data: self.data.clone(),
            shape: self.shape.clone(),
            grad: GradState::None,
        }
    }

    /// The gradient accumulated into this leaf by `backward()` calls, if any.
    pub fn grad(&self) -> Option<Tensor<T>> {
        match &self.grad {
            GradState::Leaf(l) => l.grad(),
            _ => None,
        }
    }

    /// Clears the accumulated gradient of a leaf (PyTorch's `zero_grad(set_to_none=True)`).
    pub fn zero_grad(&self) {
        if let GradState::Leaf(l) = &self.grad {
            l.set_grad(None);
        }
    }

    /// Back-propagates from a one-element tensor (a loss), consuming the tape.
    pub fn backward(&self) {
        assert_eq!(
            self.numel(),
            1,
            "backward: called on a tensor of shape {:?}; use backward_with(grad) for non-scalars",
            self.shape
        );
        autograd::backward(self, Tensor::ones(&self.shape));
    }

    /// Back-propagates `grad` (∂L/∂self, same shape as self), consuming the tape.
    pub fn backward_with(&self, grad: Tensor<T>) {
        autograd::backward(self, grad);
    }

    // ----- in-place updates (no gradient; for optimisers, buffers and accumulation) -----------

    /// Mutable access to the storage (copy-on-write if shared). Only for tensors outside the
    /// graph's bookkeeping: optimiser updates of leaves and running statistics.
    pub fn data_mut(&mut self) -> &mut [T] {
        Arc::make_mut(&mut self.data).as_mut_slice()
    }

    /// `self += other` elementwise, in place (same shape).
    pub(crate) fn add_assign_(&mut self, other: &Tensor<T>) {
        assert_eq!(
            self.shape, other.shape,
            "add_assign_: shapes {:?} and {:?} differ",
            self.shape, other.shape
        );
        let dst = self.data_mut();
        for (d, s) in dst.iter_mut().zip(other.data.iter()) {
            *d += *s;
        }
    }

    /// Replaces the values (same number of elements), keeping the tensor's autodiff identity —
    /// how an optimiser writes a parameter.
    pub fn assign_values(&mut self, values: &[T]) {
        assert_eq!(
            values.len(),
            self.numel(),
            "assign_values: {} values for shape {:?}",
            values.len(),
            self.shape
        );
        self.data_mut().copy_from_slice(values);
    }

    /// Takes the storage out of a tensor (copies if it is shared).
    pub fn into_vec(self) -> Vec<T> {
        Arc::try_unwrap(self.data).unwrap_or_else(|a| (*a).clone())
    }

    /// Whether two tensors share storage (for tests of memory behaviour).
    pub fn shares_storage(&self, other: &Tensor<T>) -> bool {
        Arc::ptr_eq(&self.data, &other.data)
    }
}
