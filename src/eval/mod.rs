//! Evaluation metrics, as KITTI and the papers this crate compares against compute them
//! (SPEC §8–§9).
//!
//! Every metric takes plain inputs — slices with a width and height, `nalgebra` poses and
//! matrices — so that it can be fed from any reader or model. Inputs come from outside
//! (ground truth files, predictions made by anything), so every function that reads them
//! validates sizes and values and returns [`EvalError`] instead of panicking.
//!
//! - [`flow`]: optical-flow EPE and Fl (KITTI 2015), pooled and per image, background/foreground.
//! - [`disparity`]: disparity EPE and D1, likewise.
//! - [`odometry`]: snippet ATE (SfMLearner), full-trajectory ATE after SE3/Sim3 (Umeyama)
//!   alignment, relative pose error, and KITTI's segment metric (`evaluate_odometry.cpp`).
//! - [`motion`]: 3D motion of moving objects from total flow, depth and camera motion
//!   (Eq. 9–10), one RANSAC motion per instance, speed and direction.
//! - [`segment`]: instance masks from the residual flow, and their precision/recall.
//!
//! Conventions (SPEC §0): pixel (x, y) has its centre at integer coordinates, x in [0, W−1];
//! camera frame x right, y down, z forward; images are row-major, index `y·W + x`.

mod check;
pub mod disparity;
pub mod flow;
pub mod motion;
pub mod odometry;
mod pinhole;
pub mod resize;
pub mod segment;
pub mod stats;

pub use disparity::{
    DispAccumulator, DispEvalConfig, DispMetrics, DispView, disparity_errors, resize_disparity,
};
pub use flow::{FlowAccumulator, FlowEvalConfig, FlowMetrics, FlowView, flow_errors, resize_flow};
pub use motion::{
    InstanceMotion, MotionConfig, MotionDirection, MotionError, MotionEstimate, MotionEstimator,
    MotionScene, RansacConfig, RansacMotion, Refinement, ReprojectionConfig,
    ReprojectionObservation, instance_motion, instance_motions, motion_error, motion_vectors,
    ransac_motion, reprojection_motion,
};
pub use odometry::{
    Alignment, KittiOdometryConfig, KittiOdometryMetrics, MeanStd, RelativePoseErrors, Sim3,
    SnippetAte, SnippetAteConfig, TrajectoryAte, chain_relative_poses, kitti_odometry_metrics,
    motion_scale, relative_pose_errors, relative_poses, snippet_ate, trajectory_ate, umeyama,
};
pub use resize::ResizeMode;
pub use segment::{
    Connectivity, PrecisionRecall, SegmentConfig, SegmentInstance, Segmentation, WarpErrors,
    photometric_evidence, precision_recall, segment_residual_flow,
};
pub use stats::{
    ErrorCounts, ImageErrors, NEAR_OBJECT_PX, OutlierMetrics, OutlierRule, RegionMetrics, mean,
    median, near_object_mask,
};

/// Why a metric could not be computed from the inputs it was given.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    /// An input does not have the number of elements its width and height (or its partner
    /// input) require.
    #[error("{what}: expected {expected} elements, got {got}")]
    SizeMismatch {
        /// Which input.
        what: &'static str,
        /// Required length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// An input has no elements (zero width or height, no poses, no valid pixels…).
    #[error("{what}: empty input")]
    Empty {
        /// Which input.
        what: &'static str,
    },
    /// An input holds a NaN or an infinity.
    #[error("{what}: non-finite value at index {index}")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Index of the first non-finite element.
        index: usize,
    },
    /// A parameter or an input is outside its domain (negative threshold, singular K, a
    /// prediction with holes, a degenerate point set…).
    #[error("{what}: {reason}")]
    Invalid {
        /// Which parameter or input.
        what: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// The ground-truth path is too short for any of KITTI's segment lengths.
    #[error(
        "trajectory too short: {length_m:.1} m of path, the KITTI segment metric needs more than {needed_m:.1} m"
    )]
    TrajectoryTooShort {
        /// Length of the ground-truth path.
        length_m: f64,
        /// Shortest configured segment length.
        needed_m: f64,
    },
}

/// Result of an evaluation function.
pub type Result<T> = std::result::Result<T, EvalError>;
