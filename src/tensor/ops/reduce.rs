//! Reductions: sum and mean over all elements or over given axes, with `keepdim`.

use super::Op;
use crate::tensor::shape::{broadcast_strides, for_each_offset2, numel, strides};
use crate::tensor::{Element, Tensor};

/// A recorded reduction: the input shape and the axes reduced.
pub(crate) struct ReduceOp {
    in_shape: Vec<usize>,
    /// The output shape with reduced axes kept as size 1.
    keep_shape: Vec<usize>,
    /// `1/count` for a mean, 1 for a sum.
    scale: f64,
}

/// Copies `g` (shape broadcastable to `shape`) out to `shape` — the adjoint of a sum.
pub(crate) fn expand_values<T: Element>(g: &Tensor<T>, shape: &[usize]) -> Vec<T> {
    let sg = broadcast_strides(g.shape(), shape);
    let s0 = strides(shape);
    let mut out = vec![T::zero(); numel(shape)];
    let gd = g.data();
    for_each_offset2(shape, &s0, &sg, |_, i, j| out[i] = gd[j]);
    out
}

impl ReduceOp {
    pub(crate) fn backward<T: Element>(
        self,
        grad: &Tensor<T>,
        _needs: &[bool],
    ) -> Vec<Option<Tensor<T>>> {
        let g = grad.reshape(&self.keep_shape);
        let mut v = expand_values(&g, &self.in_shape);
        if self.scale != 1.0 {
            let s = T::of(self.scale);
            v.iter_mut().for_each(|x| *x *= s);
        }
        vec![Some(Tensor::from_vec(v, &self.in_shape))]
    }
}

impl<T: Element> Tensor<T> {
    fn reduce(&self, op: &str, axes: &[usize], keepdim: bool, mean: bool) -> Tensor<T> {
        let rank = self.rank();
        let mut reduced = vec![false; rank];
        for &a in axes {
            assert!(
                a < rank,
                "{op}: axis {a} out of range for shape {:?}",
                self.shape()
            );
            assert!(!reduced[a], "{op}: axis {a} given twice");
            reduced[a] = true;
        }
        let keep_shape: Vec<usize> = self
            .shape()
            .iter()
            .zip(&reduced)
            .map(|(&d, &r)| if r { 1 } else { d })
            .collect();
        let count: usize = self
            .shape()
            .iter()
            .zip(&reduced)
            .filter(|(_, r)| **r)
            .map(|(d, _)| *d)
            .product();
        let mut out = vec![T::zero(); numel(&keep_shape)];
        let si = strides(self.shape());
        let so = broadcast_strides(&keep_shape, self.shape());
        let x = self.data();
        for_each_offset2(self.shape(), &si, &so, |_, i, o| out[o] += x[i]);
        let scale = if mean { 1.0 / count.max(1) as f64 } else { 1.0 };
        if mean {
            let s = T::of(scale);
            out.iter_mut().for_each(|v| *v *= s);
        }
        let out_shape: Vec<usize> = if keepdim {
            keep_shape.clone()
        } else {
            self.shape()
                .iter()
                .zip(&reduced)
                .filter(|(_, r)| !**r)
                .map(|(d, _)| *d)
                .collect()
        };
        Tensor::from_op(out, out_shape, &[self], || {
            Op::Reduce(ReduceOp {
                in_shape: self.shape().to_vec(),
                keep_shape,
                scale,
            })
        })
    }

    /// Sum of all elements (a scalar `[]`).
    pub fn sum(&self) -> Tensor<T> {
        let axes: Vec<usize> = (0..self.rank()).collect();
        self.reduce("sum", &axes, false, false)
    }

    /// Mean of all elements (a scalar `[]`).
    pub fn mean(&self) -> Tensor<T> {
        let axes: Vec<usize> = (0..self.rank()).collect();
        self.reduce("mean", &axes, false, true)
    }

    /// Sum over `axes`; reduced axes are kept as size 1 if `keepdim`.
    pub fn sum_axes(&self, axes: &[usize], keepdim: bool) -> Tensor<T> {
        self.reduce("sum_axes", axes, keepdim, false)
    }

    /// Mean over `axes`; reduced axes are kept as size 1 if `keepdim`.
    pub fn mean_axes(&self, axes: &[usize], keepdim: bool) -> Tensor<T> {
        self.reduce("mean_axes", axes, keepdim, true)
    }
}
