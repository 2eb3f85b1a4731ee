//! Padding family: zero padding of any axes ([`Tensor::pad_zeros`]) and zero or reflection
//! padding of the last two axes ([`Tensor::pad2d`]). Both are linear; the recorded ops keep
//! only shapes and pad widths.

use super::Op;
use crate::tensor::kernels::par::for_each_plane;
use crate::tensor::{Element, Tensor};

/// How [`Tensor::pad2d`] fills the border.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PadMode {
    /// Zeros (PyTorch `F.pad(mode='constant', value=0)`).
    Zeros,
    /// Mirror without repeating the edge (PyTorch `'reflect'`): `[a b c]` padded by 1 on
    /// each side is `b a b c b`. Each pad must be smaller than its axis.
    Reflect,
}

/// Output shape of a per-axis padding: `out[a] = in[a] + before[a] + after[a]`.
pub(crate) fn padded_shape(shape: &[usize], pads: &[(usize, usize)]) -> Vec<usize> {
    shape
        .iter()
        .zip(pads)
        .map(|(&n, &(b, a))| n + b + a)
        .collect()
}

/// Calls `f(compact_offset, padded_offset, len)` for every last-axis row of the `shape` block
/// inside its padded buffer (`padded[i + before] ↔ compact[i]`).
fn for_each_row(shape: &[usize], pads: &[(usize, usize)], mut f: impl FnMut(usize, usize, usize)) {
    let nd = shape.len();
    if nd == 0 {
        f(0, 0, 1);
        return;
    }
    let out_shape = padded_shape(shape, pads);
    let mut ostr = vec![1usize; nd];
    for a in (0..nd - 1).rev() {
        ostr[a] = ostr[a + 1] * out_shape[a + 1];
    }
    let row = shape[nd - 1];
    let rows: usize = shape[..nd - 1].iter().product();
    if row == 0 {
        return;
    }
    let mut idx = vec![0usize; nd - 1];
    for r in 0..rows {
        let mut off = pads[nd - 1].0;
        for a in 0..nd - 1 {
            off += (idx[a] + pads[a].0) * ostr[a];
        }
        f(r * row, off, row);
        // odometer increment of the row index
        for a in (0..nd - 1).rev() {
            idx[a] += 1;
            if idx[a] < shape[a] {
                break;
            }
            idx[a] = 0;
        }
    }
}

/// Zero padding forward: `y[i + before] = x[i]`, zero elsewhere.
pub(crate) fn zero_pad_forward<T: Element>(
    x: &[T],
    shape: &[usize],
    pads: &[(usize, usize)],
) -> Vec<T> {
    let out_n: usize = padded_shape(shape, pads).iter().product();
    let mut y = vec![T::zero(); out_n];
    for_each_row(shape, pads, |c, p, n| {
        y[p..p + n].copy_from_slice(&x[c..c + n])
    });
    y
}

/// Zero padding backward (adjoint): the crop `∂x[i] = ∂y[i + before]`.
pub(crate) fn zero_pad_backward<T: Element>(
    g: &[T],
    shape: &[usize],
    pads: &[(usize, usize)],
) -> Vec<T> {
    let mut gx = vec![T::zero(); shape.iter().product()];
    for_each_row(shape, pads, |c, p, n| {
        gx[c..c + n].copy_from_slice(&g[p..p + n])
    });
    gx
}

/// PyTorch `'reflect'` source index of padded position `i − before` on an axis of `n`
/// elements: the edge is not repeated, `[a b c]` padded by 2 on each side reads
/// `c b | a b c | b a`. Valid for `before, after < n`.
#[inline]
pub(crate) fn reflect_index(i: isize, n: usize) -> usize {
    let n = n as isize;
    let j = if i < 0 {
        -i
    } else if i >= n {
        2 * (n - 1) - i
    } else {
        i
    };
    j as usize
}

/// What reflection padding of an `h × w` plane by `[top, bottom, left, right]` reads: the
/// padded size `[oh, ow]`, and for each padded row and each padded column the source row and
/// column ([`reflect_index`]).
fn reflect_sources(hw: [usize; 2], pad: [usize; 4]) -> ([usize; 2], Vec<usize>, Vec<usize>) {
    let [h, w] = hw;
    let (oh, ow) = (h + pad[0] + pad[1], w + pad[2] + pad[3]);
    let sources = |n: usize, before: usize, len: usize| -> Vec<usize> {
        (0..len)
            .map(|i| reflect_index(i as isize - before as isize, n))
            .collect()
    };
    ([oh, ow], sources(h, pad[0], oh), sources(w, pad[2], ow))
}

/// Reflection padding of the last two axes (`planes × h × w`), `[top, bottom, left, right]`:
/// `y[p, i, j] = x[p, reflect(i − top), reflect(j − left)]`.
pub(crate) fn reflect_pad2d_forward<T: Element>(
    x: &[T],
    planes: usize,
    hw: [usize; 2],
    pad: [usize; 4],
) -> Vec<T> {
    let [h, w] = hw;
    let ([oh, ow], rows, cols) = reflect_sources(hw, pad);
    let mut y = vec![T::zero(); planes * oh * ow];
    for_each_plane(&mut y, oh * ow, planes * oh * ow, |p, yp| {
        let xp = &x[p * h * w..(p + 1) * h * w];
        for (i, &r) in rows.iter().enumerate() {
            let src = &xp[r * w..(r + 1) * w];
            for (o, &c) in yp[i * ow..(i + 1) * ow].iter_mut().zip(&cols) {
                *o = src[c];
            }
        }
    });
    y
}

/// Reflection padding backward (adjoint): every padded gradient is added back to the element
/// it was read from.
pub(crate) fn reflect_pad2d_backward<T: Element>(
    g: &[T],
    planes: usize,
    hw: [usize; 2],
    pad: [usize; 4],
) -> Vec<T> {
    let [h, w] = hw;
    let ([oh, ow], rows, cols) = reflect_sources(hw, pad);
    let mut gx = vec![T::zero(); planes * h * w];
    for_each_plane(&mut gx, h * w, planes * oh * ow, |p, gp| {
        let go = &g[p * oh * ow..(p + 1) * oh * ow];
        for (i, &r) in rows.iter().enumerate() {
            let dst = &mut gp[r * w..(r + 1) * w];
            for (&gv, &c) in go[i * ow..(i + 1) * ow].iter().zip(&cols) {
                dst[c] += gv;
            }
        }
    });
    gx
}

/// A recorded padding op.
pub(crate) enum PadOp<T: Element> {
    /// Zero padding with `pads[a] = (before, after)` per axis.
    Zeros {
        in_shape: Vec<usize>,
        pads: Vec<(usize, usize)>,
    },
    /// Reflection padding of the last two axes, `[top, bottom, left, right]`.
    Reflect2d {
        in_shape: Vec<usize>,
        pad: [usize; 4],
    },
    #[allow(dead_code)]
    _Type(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> PadOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            PadOp::Zeros { in_shape, pads } => {
                let gx = zero_pad_backward(grad.data(), &in_shape, &pads);
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            }
            PadOp::Reflect2d { in_shape, pad } => {
                let r = in_shape.len();
                let planes: usize = in_shape[..r - 2].iter().product();
                let gx = reflect_pad2d_backward(
                    grad.data(),
                    planes,
                    [in_shape[r - 2], in_shape[r - 1]],
                    pad,
                );
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            }
            PadOp::_Type(n, _) => match n {},
        }
    }
}

impl<T: Element> Tensor<T> {
    /// Pads the last two axes of `(…, H, W)` (rank ≥ 2; NCHW in practice) by
    /// `pads = [top, bottom, left, right]`, giving `(…, H + top + bottom, W + left + right)`:
    /// `y[…, i, j] = x[…, i − top, j − left]` inside, and outside either 0
    /// ([`PadMode::Zeros`]) or the mirrored `x[…, refl(i − top), refl(j − left)]` with
    /// `refl(−k) = k`, `refl(n − 1 + k) = n − 1 − k` ([`PadMode::Reflect`], which needs
    /// `top, bottom < H` and `left, right < W`). (PyTorch's `F.pad(x, (left, right, top,
    /// bottom))` takes the widths in another order.)
    pub fn pad2d(&self, pads: [usize; 4], mode: PadMode) -> Tensor<T> {
        let r = self.rank();
        assert!(
            r >= 2,
            "pad2d: expected a tensor with at least 2 dims, got shape {:?}",
            self.shape()
        );
        let (h, w) = (self.shape()[r - 2], self.shape()[r - 1]);
        match mode {
            PadMode::Zeros => {
                let mut per_axis = vec![(0, 0); r];
                per_axis[r - 2] = (pads[0], pads[1]);
                per_axis[r - 1] = (pads[2], pads[3]);
                self.pad_zeros(&per_axis)
            }
            PadMode::Reflect => {
                assert!(
                    pads[0] < h && pads[1] < h && pads[2] < w && pads[3] < w,
                    "pad2d: reflection pads [top, bottom, left, right] = {pads:?} must be smaller than the \
                     padded axes of shape {:?}",
                    self.shape()
                );
                let planes: usize = self.shape()[..r - 2].iter().product();
                let y = reflect_pad2d_forward(self.data(), planes, [h, w], pads);
                let mut shape = self.shape().to_vec();
                shape[r - 2] += pads[0] + pads[1];
                shape[r - 1] += pads[2] + pads[3];
                Tensor::from_op(y, shape, &[self], || {
                    Op::Pad(PadOp::Reflect2d {
                        in_shape: self.shape().to_vec(),
                        pad: pads,
                    })
                })
            }
        }
    }

    /// Zero padding of every axis: `pads[a] = (before, after)` (one pair per axis), output
    /// size `in[a] + before + after`, `y[i + before] = x[i]`, zero elsewhere. The gradient is
    /// the crop.
    pub fn pad_zeros(&self, pads: &[(usize, usize)]) -> Tensor<T> {
        assert_eq!(
            pads.len(),
            self.rank(),
            "pad_zeros: {} (before, after) pairs given for shape {:?}",
            pads.len(),
            self.shape()
        );
        let y = zero_pad_forward(self.data(), self.shape(), pads);
        Tensor::from_op(y, padded_shape(self.shape(), pads), &[self], || {
            Op::Pad(PadOp::Zeros {
                in_shape: self.shape().to_vec(),
                pads: pads.to_vec(),
            })
        })
    }
}

#[cfg(test)]
mod kernel_tests {
    use super::*;

    #[test]
    fn reflect_matches_pytorch_convention() {
        // [a b c] → b a b c b for pad 1; c b a b c b a for pad 2
        let idx: Vec<usize> = (-1..4).map(|i| reflect_index(i, 3)).collect();
        assert_eq!(idx, vec![1, 0, 1, 2, 1]);
        let idx: Vec<usize> = (-2..5).map(|i| reflect_index(i, 3)).collect();
        assert_eq!(idx, vec![2, 1, 0, 1, 2, 1, 0]);
    }

    #[test]
    fn zero_pad_roundtrip() {
        let x: Vec<f64> = (0..24).map(|i| i as f64 + 1.0).collect();
        let shape = [2, 3, 4];
        let pads = [(0, 1), (2, 0), (1, 3)];
        let y = zero_pad_forward(&x, &shape, &pads);
        assert_eq!(padded_shape(&shape, &pads), vec![3, 5, 8]);
        assert_eq!(y.iter().sum::<f64>(), x.iter().sum::<f64>());
        assert_eq!(y[2 * 8 + 1], 1.0);
        assert_eq!(zero_pad_backward(&y, &shape, &pads), x);
    }
}
