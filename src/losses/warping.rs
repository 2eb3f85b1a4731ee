//! The warping losses of Eq. 5 (rigid) and Eq. 6 (total), and the total flow of Eq. 1.

use super::photometric::{PhotometricFn, masked_mean};
use crate::geometry::{Padding, flow_warp};
use crate::tensor::{Element, Tensor};

/// Total flow (Eq. 1): `F^tot = F^rig + F^res`, `(N,2,H,W)` each.
pub fn total_flow<T: Element>(rigid: &Tensor<T>, residual: &Tensor<T>) -> Tensor<T> {
    assert_eq!(
        rigid.shape(),
        residual.shape(),
        "total_flow: rigid {:?} and residual {:?} flows differ in shape",
        rigid.shape(),
        residual.shape()
    );
    rigid.add(residual)
}

/// The warped image and its photometric error:
/// `Î_t(p) = I_s(p + F(p))` ([`flow_warp`] with `padding`) and `E = photometric(I_t, Î_t)`.
/// `tgt`, `src (N,C,H,W)`, `flow (N,2,H,W)` → `(Î (N,C,H,W), E (N,1,H,W))`.
pub fn warp_error<T: Element, P: PhotometricFn<T> + ?Sized>(
    tgt: &Tensor<T>,
    src: &Tensor<T>,
    flow: &Tensor<T>,
    photometric: &P,
    padding: Padding,
) -> (Tensor<T>, Tensor<T>) {
    let warped = flow_warp(src, flow, padding);
    let err = photometric.error(tgt, &warped);
    (warped, err)
}

/// A warping loss (Eq. 5–6): `Σ_x M(x)·E(x) / max(Σ_x M(x), 1)` with
/// `E = photometric(I_t, I_s(p + F(p)))`. `tgt`, `src (N,C,H,W)`, `flow (N,2,H,W)`,
/// `mask (N,1,H,W)` constant → scalar.
pub fn warping_loss<T: Element, P: PhotometricFn<T> + ?Sized>(
    tgt: &Tensor<T>,
    src: &Tensor<T>,
    flow: &Tensor<T>,
    mask: &Tensor<T>,
    photometric: &P,
    padding: Padding,
) -> Tensor<T> {
    masked_mean(&warp_error(tgt, src, flow, photometric, padding).1, mask)
}

/// Rigid warping loss `L_rig` (Eq. 5): [`warping_loss`] with the rigid flow `F^rig` and its
/// validity mask `M^rig`.
pub fn rigid_warping_loss<T: Element, P: PhotometricFn<T> + ?Sized>(
    tgt: &Tensor<T>,
    src: &Tensor<T>,
    rigid_flow: &Tensor<T>,
    mask_rig: &Tensor<T>,
    photometric: &P,
    padding: Padding,
) -> Tensor<T> {
    warping_loss(tgt, src, rigid_flow, mask_rig, photometric, padding)
}

/// Total warping loss `L_tot` (Eq. 6): [`warping_loss`] with `F^tot = F^rig + F^res`
/// ([`total_flow`]) and the mask `M^rig` (phase 2) or `M^tot` (phase 3).
pub fn total_warping_loss<T: Element, P: PhotometricFn<T> + ?Sized>(
    tgt: &Tensor<T>,
    src: &Tensor<T>,
    rigid_flow: &Tensor<T>,
    residual_flow: &Tensor<T>,
    mask: &Tensor<T>,
    photometric: &P,
    padding: Padding,
) -> Tensor<T> {
    let flow = total_flow(rigid_flow, residual_flow);
    warping_loss(tgt, src, &flow, mask, photometric, padding)
}
