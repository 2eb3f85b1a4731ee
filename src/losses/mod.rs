//! The paper's losses, composed from public pieces so any one can be swapped.
//!
//! - [`ssim`](mod@ssim): SSIM with a 3×3 box window and reflection padding; `dssim`.
//! - [`photometric`]: the photometric error of Eq. 3, the [`PhotometricFn`] trait, and
//!   [`masked_mean`] (the normalisation of Eq. 5–6).
//! - [`warping`]: total flow (Eq. 1), `L_rig` (Eq. 5), `L_tot` (Eq. 6).
//! - [`smoothness`]: the depth-aware second-order smoothness of Eq. 7, a first-order
//!   edge-aware alternative, and the [`SmoothnessFn`] trait.
//! - [`sparsity`]: a sparsity prior of the residual flow (a departure; not in the paper).
//! - [`disparity`]: PSMNet's supervised smooth-L1 loss (SPEC §2).
//! - [`multiscale`]: the 12-channel ResFlowNet input and the multi-scale, bidirectional
//!   objective of Eq. 8 with the per-phase weights `Λ`.
//!
//! Each equation is written once; everything else calls it. A custom objective passes its own
//! [`PhotometricFn`] / [`SmoothnessFn`] (closures work) to [`multi_scale_loss`], or assembles
//! the pieces itself (see `examples/custom_loss.rs`).

pub mod disparity;
pub mod multiscale;
pub mod photometric;
pub mod smoothness;
pub mod sparsity;
pub mod ssim;
pub mod warping;

pub use disparity::{
    DisparityLossConfig, PSMNET_LOSS_WEIGHTS, disparity_loss, valid_disparity_mask,
};
pub use multiscale::{
    FramePair, Lambda, LossConfig, MultiScaleLoss, RigidStage, ScaleTerms, TotalMask,
    UnobservedMask, multi_scale_loss, phase3_loss, resflownet_input,
};
pub use photometric::{
    DEFAULT_ALPHA, Photometric, PhotometricFn, masked_mean, photometric_error,
    photometric_error_with,
};
pub use smoothness::{
    DepthAwareSmoothness, FirstOrderSmoothness, Smoothness, SmoothnessFn, SmoothnessGuide,
    SmoothnessOrder, depth_aware_smoothness, first_difference, first_order_smoothness,
    mean_normalised_depth, second_difference,
};
pub use sparsity::{
    SPARSITY_EPS, residual_sparsity, residual_sparsity_given_mean, unobserved_residual,
};
pub use ssim::{SsimConfig, box_mean3, dssim, reflect_pad1, ssim};
pub use warping::{rigid_warping_loss, total_flow, total_warping_loss, warp_error, warping_loss};
