//! Backward warping with a flow field — the engine's fused bilinear op, re-exported here with
//! the SPEC's default padding. (There is deliberately no second implementation.)

pub use crate::tensor::Padding;
use crate::tensor::{Element, Tensor};

/// Out-of-image rule used for every warp of the losses (SPEC §0 choice: zero outside the
/// image, as `grid_sample(padding_mode='zeros')`).
pub const WARP_PADDING: Padding = Padding::Zeros;

/// Backward warp `Î_a(p) = I_b(p + F_{a,b}(p))`: bilinear, `align_corners = True` (integer
/// coordinates at pixel centres), out-of-image taps by `padding`. `img (N,C,H,W)`,
/// `flow (N,2,H,W)` in pixels (channel 0 = dx, 1 = dy) → `(N,C,H,W)`. Differentiable in the
/// image and in the flow. This is [`Tensor::flow_warp`].
pub fn flow_warp<T: Element>(img: &Tensor<T>, flow: &Tensor<T>, padding: Padding) -> Tensor<T> {
    img.flow_warp(flow, padding)
}

/// [`flow_warp`] with [`WARP_PADDING`] (zeros).
pub fn warp<T: Element>(img: &Tensor<T>, flow: &Tensor<T>) -> Tensor<T> {
    flow_warp(img, flow, WARP_PADDING)
}
