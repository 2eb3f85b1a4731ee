//! Resizing ops: nearest and bilinear on `(N, C, H, W)`, trilinear on `(N, C, D, H, W)`, with
//! PyTorch's `F.interpolate(size=…)` conventions. All are separable and linear in the input;
//! the recorded op keeps only the per-axis taps (index pairs and weights, `O(out size)`).
//! Kernels: [`crate::tensor::kernels::resize`].

use super::Op;
use crate::tensor::kernels::resize::{
    ResizeTaps, linear_taps, nearest_taps, resize_backward, resize_forward,
};
use crate::tensor::{Element, Tensor};

/// A recorded resize: the separable taps (nearest, bilinear and trilinear differ only in them).
pub(crate) enum ResizeOp<T: Element> {
    Separable {
        taps: ResizeTaps<T>,
        in_shape: Vec<usize>,
    },
}

impl<T: Element> ResizeOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            ResizeOp::Separable { taps, in_shape } => {
                let planes = in_shape[0] * in_shape[1];
                let gx = resize_backward(grad.data(), planes, &taps);
                vec![Some(Tensor::from_vec(gx, &in_shape))]
            }
        }
    }
}

impl<T: Element> Tensor<T> {
    fn resize_with(&self, op: &str, taps: ResizeTaps<T>) -> Tensor<T> {
        assert!(
            taps.in_dhw.iter().chain(&taps.out_dhw).all(|&s| s > 0),
            "{op}: cannot resize input shape {:?} to size {:?} (empty axis)",
            self.shape(),
            &taps.out_dhw[5 - self.rank()..]
        );
        let planes = self.shape()[0] * self.shape()[1];
        let y = resize_forward(self.data(), planes, &taps);
        let mut shape = self.shape()[..2].to_vec();
        shape.extend_from_slice(&taps.out_dhw[5 - self.rank()..]);
        Tensor::from_op(y, shape, &[self], || {
            Op::Resize(ResizeOp::Separable {
                taps,
                in_shape: self.shape().to_vec(),
            })
        })
    }

    /// Nearest resize of `(N, C, H, W)` to `size = [H', W']`, PyTorch `'nearest'`:
    /// `y[n,c,i,j] = x[n,c, ⌊i·H/H'⌋, ⌊j·W/W'⌋]` (integer arithmetic; for `H' = 2H` or
    /// `2H − 1` this is "repeat ×2, crop"). The gradient sums over the copies.
    pub fn resize_nearest(&self, size: [usize; 2]) -> Tensor<T> {
        let [_, _, h, w] = self.dims::<4>("resize_nearest");
        assert!(
            h > 0 && w > 0,
            "resize_nearest: empty input shape {:?}",
            self.shape()
        );
        let taps = ResizeTaps {
            in_dhw: [1, h, w],
            out_dhw: [1, size[0], size[1]],
            taps: [
                nearest_taps(1, 1),
                nearest_taps(h, size[0]),
                nearest_taps(w, size[1]),
            ],
        };
        self.resize_with("resize_nearest", taps)
    }

    /// Bilinear resize of `(N, C, H, W)` to `size = [H', W']` (PyTorch `'bilinear'`):
    /// `y[i, j] = Σ (1 − |sy − r|)(1 − |sx − c|)·x[r, c]` over the 2×2 neighbours of the source
    /// point, with `s = dst·(in − 1)/(out − 1)` when `align_corners`, else
    /// `s = max((dst + ½)·in/out − ½, 0)`; indices past the last row/column clamp to it.
    pub fn resize_bilinear(&self, size: [usize; 2], align_corners: bool) -> Tensor<T> {
        let [_, _, h, w] = self.dims::<4>("resize_bilinear");
        assert!(
            h > 0 && w > 0,
            "resize_bilinear: empty input shape {:?}",
            self.shape()
        );
        let taps = ResizeTaps {
            in_dhw: [1, h, w],
            out_dhw: [1, size[0], size[1]],
            taps: [
                linear_taps(1, 1, align_corners),
                linear_taps(h, size[0], align_corners),
                linear_taps(w, size[1], align_corners),
            ],
        };
        self.resize_with("resize_bilinear", taps)
    }

    /// Trilinear resize of `(N, C, D, H, W)` to `size = [D', H', W']` (PyTorch `'trilinear'`),
    /// the 3-axis version of [`Tensor::resize_bilinear`] (PSMNet upsamples its cost volume
    /// with `align_corners = true`).
    pub fn resize_trilinear(&self, size: [usize; 3], align_corners: bool) -> Tensor<T> {
        let [_, _, d, h, w] = self.dims::<5>("resize_trilinear");
        assert!(
            d > 0 && h > 0 && w > 0,
            "resize_trilinear: empty input shape {:?}",
            self.shape()
        );
        let taps = ResizeTaps {
            in_dhw: [d, h, w],
            out_dhw: size,
            taps: [
                linear_taps(d, size[0], align_corners),
                linear_taps(h, size[1], align_corners),
                linear_taps(w, size[2], align_corners),
            ],
        };
        self.resize_with("resize_trilinear", taps)
    }
}
