//! Visual-odometry metrics (SPEC §9).
//!
//! Pose conventions:
//! - a **trajectory** is a list of camera-to-world poses G_k (as KITTI's poses files:
//!   X_world = G_k·X_cam_k);
//! - a **relative pose** T_k = [R|T]_{k→k+1} maps a point in camera coordinates at frame k to
//!   camera coordinates at frame k+1 (X_{k+1} = R·X_k + T, SPEC §0), i.e. T_k = G_{k+1}⁻¹·G_k.
//!   PoseNet predicts these.
//!
//! Metrics:
//! - [`snippet_ate`]: SfMLearner's ATE on 5-frame snippets, with and without the per-snippet
//!   least-squares scale;
//! - [`trajectory_ate`]: RMSE of positions after SE3 or Sim3 alignment ([`umeyama`]);
//! - [`relative_pose_errors`]: per-frame translation (m and % of the true motion) and rotation
//!   (deg) errors;
//! - [`kitti_odometry_metrics`]: the KITTI devkit's segment metric (translation %, rotation
//!   deg/100 m over 100…800 m).
//!
//! A classical reference that needs no PoseNet: [`stereo_pnp`] (the camera motion from two
//! depth maps and pixel correspondences, RANSAC + Umeyama/Kabsch + Gauss–Newton on the
//! reprojection error) with correspondences from [`lk`] (pyramidal Lucas–Kanade tracks).

mod align;
mod kitti;
pub mod lk;
mod poses;
mod rpe;
mod snippet;
pub mod stereo_pnp;

pub use align::{Alignment, Sim3, TrajectoryAte, trajectory_ate, umeyama};
pub use kitti::{
    KittiLengthStats, KittiOdometryConfig, KittiOdometryMetrics, KittiSegmentError,
    kitti_odometry_metrics, kitti_segment_errors, last_frame_from_segment_length, rotation_error,
    trajectory_distances, translation_error,
};
pub use lk::{
    FeatureConfig, LkConfig, LkPyramid, Track, gray_from_rgb, select_points, track_points,
};
pub use poses::{
    chain_relative_poses, isometry_from_kitti_row, isometry_from_matrix, relative_poses,
};
pub use rpe::{MIN_MOTION_M, RelativePoseErrors, motion_scale, relative_pose_errors};
pub use snippet::{
    MeanStd, SnippetAte, SnippetAteConfig, snippet_ate, snippet_ate_positions, snippet_positions,
};
pub use stereo_pnp::{
    Correspondence, MatchSource, PnpFrame, PoseRansacConfig, RigidMotionFit, StereoPnpConfig,
    StereoPnpEstimate, back_project_matches, estimate_stereo_motion, ransac_rigid_motion,
    refine_motion, reprojection_residuals, rigid_transform_3d, sample_depth_inverse,
};
