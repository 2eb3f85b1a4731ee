//! Ops that move elements without arithmetic: reshape, permute/transpose, narrow/slice,
//! concatenation and stacking, broadcasting to a shape, mask selection.

use super::Op;
use crate::tensor::shape::{broadcast_shapes, for_each_offset2, numel, strides};
use crate::tensor::{Element, Tensor};

/// A recorded layout op and what its adjoint needs (shapes and indices only — never data).
pub(crate) enum ShapeOp<T: Element> {
    Reshape {
        in_shape: Vec<usize>,
    },
    Permute {
        perm: Vec<usize>,
    },
    Narrow {
        axis: usize,
        start: usize,
        in_shape: Vec<usize>,
    },
    Cat {
        axis: usize,
        sizes: Vec<usize>,
    },
    Expand {
        in_shape: Vec<usize>,
    },
    MaskSelect {
        indices: Vec<usize>,
        in_shape: Vec<usize>,
    },
    #[allow(dead_code)]
    _Type(std::marker::PhantomData<T>),
}

fn permute_values<T: Element>(x: &Tensor<T>, perm: &[usize]) -> (Vec<T>, Vec<usize>) {
    let s = strides(x.shape());
    let out_shape: Vec<usize> = perm.iter().map(|&p| x.shape()[p]).collect();
    let src_strides: Vec<usize> = perm.iter().map(|&p| s[p]).collect();
    let mut out = vec![T::zero(); x.numel()];
    let xd = x.data();
    let zero = vec![0; perm.len()];
    for_each_offset2(&out_shape, &src_strides, &zero, |o, i, _| out[o] = xd[i]);
    (out, out_shape)
}

/// Copies `src` (shape `src_shape`) into `dst` (shape `dst_shape`) at offset `start` along `axis`.
fn place_along<T: Element>(
    dst: &mut [T],
    dst_shape: &[usize],
    src: &[T],
    src_shape: &[usize],
    axis: usize,
    start: usize,
) {
    let outer: usize = src_shape[..axis].iter().product();
    let inner: usize = src_shape[axis + 1..].iter().product();
    let (ls, ld) = (src_shape[axis], dst_shape[axis]);
    for o in 0..outer {
        let s0 = o * ls * inner;
        let d0 = (o * ld + start) * inner;
        dst[d0..d0 + ls * inner].copy_from_slice(&src[s0..s0 + ls * inner]);
    }
}

/// Reads the block `[start, start+len)` along `axis` of `src`.
fn take_along<T: Element>(
    src: &[T],
    shape: &[usize],
    axis: usize,
    start: usize,
    len: usize,
) -> Vec<T> {
    let outer: usize = shape[..axis].iter().product();
    let inner: usize = shape[axis + 1..].iter().product();
    let l = shape[axis];
    let mut out = Vec::with_capacity(outer * len * inner);
    for o in 0..outer {
        let s0 = (o * l + start) * inner;
        out.extend_from_slice(&src[s0..s0 + len * inner]);
    }
    out
}

impl<T: Element> ShapeOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            ShapeOp::Reshape { in_shape } => vec![Some(grad.reshape(&in_shape))],
            ShapeOp::Permute { perm } => {
                let mut inv = vec![0; perm.len()];
                for (i, &p) in perm.iter().enumerate() {
                    inv[p] = i;
                }
                vec![Some(grad.permute(&inv))]
            }
            ShapeOp::Narrow {
                axis,
                start,
                in_shape,
            } => {
                let mut g = vec![T::zero(); numel(&in_shape)];
                place_along(&mut g, &in_shape, grad.data(), grad.shape(), axis, start);
                vec![Some(Tensor::from_vec(g, &in_shape))]
            }
            ShapeOp::Cat { axis, sizes } => {
                let mut start = 0;
                sizes
                    .iter()
                    .map(|&len| {
                        let mut shape = grad.shape().to_vec();
                        shape[axis] = len;
                        let v = take_along(grad.data(), grad.shape(), axis, start, len);
                        start += len;
                        Some(Tensor::from_vec(v, &shape))
                    })
                    .collect()
            }
            ShapeOp::Expand { in_shape } => {
                vec![Some(super::elementwise::reduce_to(
                    grad.detach(),
                    &in_shape,
                ))]
            }
            ShapeOp::MaskSelect { indices, in_shape } => {
                let mut g = vec![T::zero(); numel(&in_shape)];
                for (k, &i) in indices.iter().enumerate() {
                    g[i] = grad.data()[k];
                }
                vec![Some(Tensor::from_vec(g, &in_shape))]
            }
            ShapeOp::_Type(_) => unreachable!(),
        }
    }
}

impl<T: Element> Tensor<T> {
    /// The same elements in a new shape with the same element count.
    pub fn reshape(&self, shape: &[usize]) -> Tensor<T> {
        assert_eq!(
            numel(shape),
            self.numel(),
            "reshape: cannot view shape {:?} as {:?}",
            self.shape(),
            shape
        );
        if shape == self.shape() {
            return self.clone();
        }
        // a view: the storage is shared, not copied
        self.view_op(shape.to_vec(), || {
            Op::Shape(ShapeOp::Reshape {
                in_shape: self.shape().to_vec(),
            })
        })
    }

    /// Inserts a size-1 axis at `axis`.
    pub fn unsqueeze(&self, axis: usize) -> Tensor<T> {
        assert!(
            axis <= self.rank(),
            "unsqueeze: axis {axis} out of range for shape {:?}",
            self.shape()
        );
        let mut s = self.shape().to_vec();
        s.insert(axis, 1);
        self.reshape(&s)
    }

    /// Removes a size-1 axis.
    pub fn squeeze(&self, axis: usize) -> Tensor<T> {
        assert!(
            axis < self.rank() && self.shape()[axis] == 1,
            "squeeze: axis {axis} of shape {:?} is not of size 1",
            self.shape()
        );
        let mut s = self.shape().to_vec();
        s.remove(axis);
        self.reshape(&s)
    }

    /// Reorders the axes: output axis `i` is input axis `perm[i]`.
    pub fn permute(&self, perm: &[usize]) -> Tensor<T> {
        let r = self.rank();
        let mut seen = vec![false; r];
        assert!(
            perm.len() == r
                && perm
                    .iter()
                    .all(|&p| p < r && !std::mem::replace(&mut seen[p], true)),
            "permute: {perm:?} is not a permutation of the axes of shape {:?}",
            self.shape()
        );
        let (out, shape) = permute_values(self, perm);
        Tensor::from_op(out, shape, &[self], || {
            Op::Shape(ShapeOp::Permute {
                perm: perm.to_vec(),
            })
        })
    }

    /// Swaps two axes.
    pub fn transpose(&self, a: usize, b: usize) -> Tensor<T> {
        let mut perm: Vec<usize> = (0..self.rank()).collect();
        assert!(
            a < self.rank() && b < self.rank(),
            "transpose: axes {a}, {b} out of range for shape {:?}",
            self.shape()
        );
        perm.swap(a, b);
        self.permute(&perm)
    }

    /// The `len` entries starting at `start` along `axis` (PyTorch's `narrow`).
    pub fn narrow(&self, axis: usize, start: usize, len: usize) -> Tensor<T> {
        assert!(
            axis < self.rank() && start + len <= self.shape()[axis],
            "narrow: [{start}, {}) along axis {axis} is outside shape {:?}",
            start + len,
            self.shape()
        );
        let mut shape = self.shape().to_vec();
        shape[axis] = len;
        let out = take_along(self.data(), self.shape(), axis, start, len);
        Tensor::from_op(out, shape, &[self], || {
            Op::Shape(ShapeOp::Narrow {
                axis,
                start,
                in_shape: self.shape().to_vec(),
            })
        })
    }

    /// Entries `start..end` along `axis` (a slice with step 1).
    pub fn slice(&self, axis: usize, start: usize, end: usize) -> Tensor<T> {
        assert!(start <= end, "slice: start {start} > end {end}");
        self.narrow(axis, start, end - start)
    }

    /// Concatenation along `axis`; all other dimensions must agree.
    pub fn cat(tensors: &[&Tensor<T>], axis: usize) -> Tensor<T> {
        assert!(!tensors.is_empty(), "cat: no tensors given");
        let first = tensors[0].shape();
        assert!(
            axis < first.len(),
            "cat: axis {axis} out of range for shape {first:?}"
        );
        for t in tensors {
            let ok = t.rank() == first.len()
                && t.shape()
                    .iter()
                    .zip(first)
                    .enumerate()
                    .all(|(i, (a, b))| i == axis || a == b);
            assert!(
                ok,
                "cat: shapes {:?} cannot be concatenated along axis {axis}",
                tensors
                    .iter()
                    .map(|t| t.shape().to_vec())
                    .collect::<Vec<_>>()
            );
        }
        let sizes: Vec<usize> = tensors.iter().map(|t| t.shape()[axis]).collect();
        let mut shape = first.to_vec();
        shape[axis] = sizes.iter().sum();
        let mut out = vec![T::zero(); numel(&shape)];
        let mut start = 0;
        for t in tensors {
            place_along(&mut out, &shape, t.data(), t.shape(), axis, start);
            start += t.shape()[axis];
        }
        Tensor::from_op(out, shape, tensors, || {
            Op::Shape(ShapeOp::Cat { axis, sizes })
        })
    }

    /// Stacks equal-shaped tensors along a new axis.
    pub fn stack(tensors: &[&Tensor<T>], axis: usize) -> Tensor<T> {
        assert!(!tensors.is_empty(), "stack: no tensors given");
        let expanded: Vec<Tensor<T>> = tensors.iter().map(|t| t.unsqueeze(axis)).collect();
        let refs: Vec<&Tensor<T>> = expanded.iter().collect();
        Tensor::cat(&refs, axis)
    }

    /// Broadcasts to `shape` (NumPy rules), materialising the copies.
    pub fn expand(&self, shape: &[usize]) -> Tensor<T> {
        let target = broadcast_shapes("expand", self.shape(), shape);
        assert_eq!(
            target,
            shape,
            "expand: shape {:?} cannot be broadcast to {:?}",
            self.shape(),
            shape
        );
        if shape == self.shape() {
            return self.clone();
        }
        let out = super::reduce::expand_values(self, shape);
        Tensor::from_op(out, shape.to_vec(), &[self], || {
            Op::Shape(ShapeOp::Expand {
                in_shape: self.shape().to_vec(),
            })
        })
    }

    /// The elements where `mask` (same shape, a constant) is nonzero, as a 1-D tensor in
    /// row-major order (PyTorch's `masked_select`).
    pub fn mask_select(&self, mask: &Tensor<T>) -> Tensor<T> {
        assert_eq!(
            self.shape(),
            mask.shape(),
            "mask_select: mask shape {:?} differs from {:?}",
            mask.shape(),
            self.shape()
        );
        let indices: Vec<usize> = mask
            .data()
            .iter()
            .enumerate()
            .filter(|(_, m)| **m != T::zero())
            .map(|(i, _)| i)
            .collect();
        let out: Vec<T> = indices.iter().map(|&i| self.data()[i]).collect();
        let n = out.len();
        Tensor::from_op(out, vec![n], &[self], || {
            Op::Shape(ShapeOp::MaskSelect {
                indices,
                in_shape: self.shape().to_vec(),
            })
        })
    }
}
