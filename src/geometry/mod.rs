//! The rigid projective geometry of the paper, differentiable on the engine's tensors.
//!
//! - [`pose`]: PoseNet's 6-vector `[tx, ty, tz, rx, ry, rz]` → `[R|T]` (`R = Rx·Ry·Rz`),
//!   inverse, composition, nalgebra conversions.
//! - [`camera`]: intrinsics, the stereo rig, scaling for resizes and pyramid levels,
//!   disparity ↔ depth.
//! - [`projection`]: back-projection `Ω(D, p) = D(p)·K⁻¹p̃`, projection `π`, and the rigid
//!   flow of Eq. 2.
//! - [`warp`](mod@warp): backward warping (the engine's fused bilinear `flow_warp`).
//! - [`mask`]: the forward–backward validity mask of Eq. 4.
//! - [`pyramid`](mod@pyramid): area-averaged image/depth pyramids and per-level intrinsics.
//! - [`direct_align`](mod@direct_align): the camera motion by direct photometric alignment
//!   (robust Gauss–Newton on the rigid warp), a refinement of PoseNet's.
//!
//! Conventions are SPEC §0: NCHW, integer pixel coordinates at pixel centres, x right, y down,
//! z forward; flows `(N,2,H,W)` with channel 0 = dx, in pixels of their resolution.

pub mod camera;
pub mod cost_volume;
pub mod direct_align;
pub mod mask;
pub mod pose;
pub mod projection;
pub mod pyramid;
pub mod warp;

pub use camera::{
    DEFAULT_MAX_DEPTH, Intrinsics, PrincipalPointRule, StereoCamera, depth_to_disparity,
    disparity_to_depth, intrinsics_from_k, k_tensor, scale_intrinsics, scale_k,
};
pub use cost_volume::{CostVolumeConfig, local_cost_volume, local_cost_volume_coarse};
pub use direct_align::{DirectAlignConfig, DirectAlignment, direct_align};
pub use mask::{ForwardBackward, MaskConfig, forward_backward_check, validity_mask};
pub use pose::{
    RigidTransform, euler_to_rotation, isometry_to_pose_vec, matrix4_to_isometry,
    pose_vec_to_isometry, pose_vec_to_mat, pose_vecs_to_isometries,
};
pub use projection::{
    Z_MIN, back_project, inverse_intrinsics, pixel_grid, project, rigid_flow,
    rigid_flow_from_transform,
};
pub use pyramid::{intrinsics_pyramid, pyramid};
pub use warp::{Padding, WARP_PADDING, flow_warp, warp};
