//! The inference path: running a trained system on stereo pairs and sequences, and the
//! KITTI-style scoring of what it (or anything else) predicts.
//!
//! Who calls it: the command line ([`crate::cli`]) — `resflow eval flow|stereo|odom|motion`,
//! `resflow score flow|stereo|odom`, `resflow infer` and `resflow demo` — and the tests. The
//! command line only parses arguments into the option structs here, calls these functions,
//! prints their reports (the `Display` impls below are the printed format) and writes `--json`.
//! Nothing here prints to stdout.
//!
//! Where things are:
//! - [`input`]: one input preparation — images as tensors at the network size (the loader's
//!   resize rule), ground-truth depth for the networks, the intrinsics' scaling.
//! - [`pair`]: one inference pass on a pair of stereo frames ([`pair::run_pair`] →
//!   [`pair::PairOutputs`]) with the loss settings derived from the run
//!   ([`pair::inference_settings`]).
//! - [`evaluate`]: `eval flow|stereo` ([`evaluate::evaluate_kitti2015`]), also the demo's
//!   held-out evaluation.
//! - [`kitti_dirs`]: `score flow|stereo` — KITTI folder matching and hole filling shared by both.
//! - [`odometry`]: `score odom` and `eval odom` (PoseNet, and with [`odom_pnp`] classical stereo
//!   PnP, refined and direct poses).
//! - [`motion`]: `eval motion`, the 3D motion of moving cars against the generator's truth.
//! - [`infer`]: `infer` on one pair or a folder of pairs.
//! - [`demo`]: `resflow demo` (training, then the held-out evaluation of [`evaluate`]).
//!
//! Layering: above [`crate::models`], beside [`crate::train`] (whose run loading, configuration
//! and phases it uses) and [`crate::eval`] (whose metrics it computes); `train` does not use it.
//! Training's validation ([`crate::train::phases::validate`]) runs the objective on loader
//! batches, not inference passes, so it shares no code with [`pair::run_pair`].
//!
//! What each command computes:
//!
//! - **`score flow --pred DIR --gt TRAINING`** ([`kitti_dirs::score_flow_dirs`]): every
//!   ground-truth file `TRAINING/flow_noc/NNNNNN_10.png` needs a prediction `DIR/NNNNNN_10.png`
//!   (a KITTI 16-bit flow PNG of the same size). End-point error and Fl (> 3 px and > 5 % of
//!   |GT|) against `flow_noc` and `flow_occ`, KITTI-pooled and per-image mean, for all pixels and
//!   — when `TRAINING/obj_map/` exists — background (id 0) and foreground (id > 0).
//! - **`score stereo`** ([`kitti_dirs::score_stereo_dirs`]): the same for disparity PNGs against
//!   `disp_noc_0` / `disp_occ_0`: EPE and D1.
//! - **`score odom --pred FILE --gt FILE`** ([`odometry::score_odom_files`]): KITTI pose files
//!   (camera-to-world, 12 numbers a line) → SfMLearner's 5-frame snippet ATE (with and without
//!   the per-snippet scale, mean ± std), full-trajectory ATE after SE3 and Sim3 (Umeyama)
//!   alignment, mean relative pose error, and the KITTI devkit's segment metric when the
//!   ground-truth path is longer than 100 m.
//! - **`eval odom`** ([`odometry::eval_odom`]): the camera motion between consecutive frames of
//!   an odometry sequence — by default PoseNet of a trained run on the left frames; with
//!   `--method stereo-pnp` classical stereo visual odometry (depth at t and t+1 + Lucas–Kanade
//!   tracks or a flow, RANSAC, Gauss–Newton; no PoseNet), with `--method refined` PoseNet's
//!   pose re-estimated that way from the static pixels ([`odom_pnp`]) — chained into a
//!   trajectory, written as `PRED/SS.txt`, scored as `score odom` against `poses/SS.txt`
//!   (plus the per-frame translation error in % of the true motion).
//! - **`eval motion`** ([`motion::eval_motion`]): on generator output
//!   (`training/motion/NNNNNN.json`), the 3D motion of every moving car (Eq. 9–10, one RANSAC
//!   motion per `obj_map` instance) from the predicted depths, total flow and camera motion,
//!   against the true motion (speed error %, direction error °); the same from ground-truth
//!   depth, flow and camera motion (an upper bound that checks the pipeline); and
//!   precision/recall of the segmentation of the predicted residual flow against `obj_map`.
//! - **`infer`** ([`infer::infer_files`]): disparity, rigid/residual/total flow (KITTI PNGs and
//!   colour pictures), the camera motion and the per-instance 3D motion of the moving regions
//!   found in the residual flow (JSON), and a picture of motion arrows over the left image.
//!
//! Every metric table can also be written as JSON (`--json FILE`), atomically
//! ([`write_json_atomic`]).
//!
//! Choices (documented here once):
//! - **Holes in predictions.** A predicted flow pixel with B = 0 (or a predicted disparity of
//!   0) is invalid. As the KITTI devkit does, such pixels are filled before scoring
//!   ([`kitti_dirs::fill_invalid_like_devkit`]); the number filled is printed and kept in the
//!   JSON (`filled_pixels`). A prediction without any valid pixel is an error.
//! - **Sizes.** A prediction must have exactly its ground truth's size (as in the devkit); it is
//!   never resized. The ground-truth folders of one image must agree in size too.
//! - **Files.** A missing prediction, an extra `*.png` in the prediction folder (no ground truth
//!   of that name), an 8-bit or wrongly-channelled PNG, a pose file with another number of poses
//!   than the ground truth, a malformed or non-finite pose line, a pose whose rotation is not a
//!   rotation: each is a [`PipelineError`] naming the file (and the line); nothing is scored
//!   then. Files that are not PNGs are ignored in prediction folders.
//! - **Odometry anchoring.** `eval odom` starts the predicted trajectory at the first
//!   ground-truth pose, G_0 = G_gt,0, and chains G_{t+1} = G_t·[R|T]_{t,t+1}⁻¹. The poses file's
//!   camera (KITTI cam 0) is compared as given with the left colour camera (cam 2); the
//!   generator makes them coincide, on real KITTI they are 6 cm apart, which every odometry
//!   evaluation of this kind ignores.
//! - **Resolutions.** Networks run at the run's `width × height`; inputs are resized with
//!   `ImageF32::resize_area` and the intrinsics scaled with `Calib::scaled(.., CxRule::Exact)`
//!   ([`input`]). `eval motion` evaluates at that resolution (obj_map resized by nearest
//!   neighbour); `infer` writes its KITTI PNGs and pictures at the input resolution (bilinear,
//!   values rescaled). ResFlowNet's input is built with phase 3's loss settings and the run's α,
//!   γ1, γ2, out-of-image rule and number of scales (as in training).
//! - **Depth.** From the run's stereo network. A run trained with ground-truth depth
//!   (`use_gt_depth`) gets, in `eval motion` and `eval flow`, `disp_occ_0` as D_t and
//!   `disp_occ_1` as D_{t+1} (nearest-neighbour resized); `infer` has no ground truth, so it
//!   uses the (untrained) stereo network, warns (on stderr), and says so in `motion.json`
//!   (`depth_source`).
//! - **Ground-truth motion.** KITTI 2015 has no depth map at t+1 on the t+1 grid, but it has
//!   `disp_occ_1`: the disparity at t+1 of each t pixel's point. The ground-truth upper bound
//!   therefore evaluates Eq. 10 with it directly, M(p) = [R|T]⁻¹·Ω(D¹(p), p + F(p)) − Ω(D_t, p),
//!   instead of sampling D_{t+1} at p + F(p); RANSAC, units and error measures are those of the
//!   prediction path. The truth is each car's `centre_motion`; for a turning car the motion of
//!   its surface points differs from that of its centre by ω × r, so its errors are reported
//!   but flagged (`turning`).

pub mod demo;
pub mod evaluate;
pub mod infer;
pub mod input;
pub mod kitti_dirs;
pub mod motion;
pub mod odom_pnp;
pub mod odometry;
pub mod pair;

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::data::DataError;
use crate::eval::EvalError;
use crate::train::RunError;

pub use evaluate::{EvalReport, PairOutput, evaluate_kitti2015};
pub use infer::{InferOptions, InferReport, PairFiles, infer_files, infer_folder};
pub use kitti_dirs::{
    DirScore, FlowScore, StereoScore, fill_invalid_like_devkit, score_flow_dirs, score_stereo_dirs,
};
pub use motion::{MotionEval, MotionOptions, eval_motion, ground_truth_instance_motions};
pub use odom_pnp::{PnpFallback, PnpPairStats, PnpSummary};
pub use odometry::{
    OdomEval, OdomMatches, OdomMethod, OdomOptions, OdomScore, eval_odom, read_trajectory,
    score_odom_files, score_trajectories,
};
pub use pair::{PairOutputs, run_pair};

/// Why an inference or scoring step failed. Every variant's message names the file (or the
/// pair, or the option) and what was wrong with it.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// Reading or writing a file of the data layer failed.
    #[error(transparent)]
    Data(#[from] DataError),
    /// Loading a trained run (or a training stage of the demo) failed.
    #[error(transparent)]
    Run(#[from] RunError),
    /// A metric rejected its input, computed for `path`.
    #[error("{}: {source}", path.display())]
    Eval {
        /// The file or image the metric was computed for.
        path: PathBuf,
        /// What the metric said.
        source: EvalError,
    },
    /// A metric of two trajectories rejected them.
    #[error(transparent)]
    Metric(#[from] EvalError),
    /// An operating-system error on `path`.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A bad option value or combination, found where it is used (the command line reports
    /// it as a usage error).
    #[error("{0}")]
    Usage(String),
    /// Anything else, already described.
    #[error("{0}")]
    Failed(String),
}

impl PipelineError {
    /// A metric error computed for `path`, as a closure for `map_err`.
    pub(crate) fn eval_at(path: &Path) -> impl FnOnce(EvalError) -> PipelineError + '_ {
        move |source| PipelineError::Eval {
            path: path.to_path_buf(),
            source,
        }
    }

    /// An I/O error on `path`, as a closure for `map_err`.
    pub(crate) fn io_at(path: &Path) -> impl FnOnce(std::io::Error) -> PipelineError + '_ {
        move |source| PipelineError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// A described failure.
pub(crate) fn failed(message: impl Into<String>) -> PipelineError {
    PipelineError::Failed(message.into())
}

/// The result of the pipeline's functions.
pub type Result<T, E = PipelineError> = std::result::Result<T, E>;

/// Writes `value` as pretty JSON to `path` atomically with [`crate::train::atomic::atomic_write`]
/// (a temporary sibling, synced, renamed over `path`), so a reader sees the old file or the
/// new one, never a torn one. Parent folders are created. Errors name the path.
pub fn write_json_atomic<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| failed(format!("{}: JSON: {e}", path.display())))?;
    if path.file_name().is_none() {
        return Err(PipelineError::Usage(format!(
            "{}: not a file name",
            path.display()
        )));
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(PipelineError::io_at(parent))?;
    }
    crate::train::atomic::atomic_write(path, format!("{text}\n").as_bytes())
        .map_err(PipelineError::io_at(path))
}
