//! A sparsity prior of the residual flow (a departure from the paper, which has none).
//!
//! The residual flow should be zero on the static scene and concentrated on the moving
//! objects. The photometric objective alone does not say so where the image carries no signal
//! (texture-less road and sky, occlusions) or where a sub-pixel shift lowers the error of
//! low-contrast texture: there the smoothness prior spreads the cars' residual into their
//! surroundings and the network's output drifts. The normalised `L_{1/2}` penalty of Li et al.
//! (2020, *Unsupervised monocular depth learning in dynamic scenes*) pulls small, diffuse
//! residuals to zero much harder than the large, concentrated ones of a moving object.

use crate::tensor::{Element, Tensor};

/// The smoothing of the flow magnitude, `|R|_ε = sqrt(u² + v² + ε²)` in pixels: keeps the
/// prior differentiable at `R = 0` (no kink for the gradient checks or the optimiser).
pub const SPARSITY_EPS: f64 = 0.01;

/// The normalised sparsity prior of a residual flow at one scale:
///
/// `L_sp = mean_{n,x} 2·m_n·sqrt(1 + |R_n(x)|_ε / m_n)`, `m_n = sg(mean_x |R_n(x)|_ε)`,
///
/// with `|R|_ε = sqrt(u² + v² + ε²)` ([`SPARSITY_EPS`]) and `sg` the stop-gradient. Its
/// gradient with respect to `|R(x)|` is `1/sqrt(1 + |R(x)|/m)`: about 1 (an L1 penalty) for a
/// residual at or below the image's mean magnitude, falling as `sqrt(m/|R|)` for the large
/// residual of a moving object that covers a small part of the image. `flow (N,2,H,W)` →
/// scalar. The combiner weights it by `residual_sparsity` (0 in the paper).
pub fn residual_sparsity<T: Element>(flow: &Tensor<T>) -> Tensor<T> {
    let m = smoothed_magnitude(flow, "residual_sparsity")
        .detach()
        .mean_axes(&[1, 2, 3], true);
    residual_sparsity_given_mean(flow, &m)
}

/// [`residual_sparsity`] with the per-image normaliser `m (N,1,1,1)` given (a constant):
/// `mean_{n,x} 2·m_n·sqrt(1 + |R_n(x)|_ε / m_n)`. The gradient checks hold the prior to this
/// form, since central differences of [`residual_sparsity`] would also move `m`.
pub fn residual_sparsity_given_mean<T: Element>(flow: &Tensor<T>, m: &Tensor<T>) -> Tensor<T> {
    let mag = smoothed_magnitude(flow, "residual_sparsity_given_mean");
    let [n, _, _, _] = flow.dims::<4>("residual_sparsity_given_mean");
    assert_eq!(
        m.shape(),
        &[n, 1, 1, 1],
        "residual_sparsity_given_mean: the mean {:?} must be (N,1,1,1) for the flow {:?}",
        m.shape(),
        flow.shape()
    );
    mag.div(m).add_scalar(1.0).sqrt().mul(m).mean() * 2.0
}

/// `|R|_ε = sqrt(u² + v² + ε²)`, `(N,2,H,W)` → `(N,1,H,W)`.
fn smoothed_magnitude<T: Element>(flow: &Tensor<T>, op: &str) -> Tensor<T> {
    let [_, c, _, _] = flow.dims::<4>(op);
    assert_eq!(
        c,
        2,
        "{op}: the flow {:?} must have 2 channels",
        flow.shape()
    );
    flow.square()
        .sum_axes(&[1], true)
        .add_scalar(SPARSITY_EPS * SPARSITY_EPS)
        .sqrt()
}

/// The zero prior of the residual flow where the photometric loss does not see it:
///
/// `L_uo = mean_{n,x} (1 − M_n(x))·|R_n(x)|_ε`,
///
/// with `M` the validity mask `L_tot` uses at this scale (`M^rig` in phase 2, `M^tot` in
/// phase 3; constant, no gradient) and `|R|_ε = sqrt(u² + v² + ε²)` ([`SPARSITY_EPS`]).
/// Where `M = 0` — pixels whose flow leaves the image, occlusions — nothing in the paper's
/// objective but the smoothness constrains the residual, so the network's output drifts there
/// (the rigid flow is the best estimate of a static pixel nobody sees). With `M^tot` it also
/// makes dropping a pixel from the photometric loss cost what its residual is.
/// `flow (N,2,H,W)`, `mask (N,1,H,W)` → scalar. The combiner weights it by
/// `residual_unobserved_prior` (0 in the paper).
pub fn unobserved_residual<T: Element>(flow: &Tensor<T>, mask: &Tensor<T>) -> Tensor<T> {
    let mag = smoothed_magnitude(flow, "unobserved_residual");
    assert_eq!(
        mask.shape(),
        mag.shape(),
        "unobserved_residual: the mask {:?} must be (N,1,H,W) for the flow {:?}",
        mask.shape(),
        flow.shape()
    );
    let unseen = mask.detach().neg().add_scalar(1.0);
    mag.mul(&unseen).mean()
}
