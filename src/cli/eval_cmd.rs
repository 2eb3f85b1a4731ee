//! `resflow score …`, `resflow eval odom|motion` and `resflow infer`: KITTI-style scoring of
//! prediction files made by anything, evaluation of a trained run, and inference on one pair
//! of stereo frames.
//!
//! What each command computes:
//!
//! - **`score flow --pred DIR --gt TRAINING`** ([`score_flow_dirs`]): every ground-truth file
//!   `TRAINING/flow_noc/NNNNNN_10.png` needs a prediction `DIR/NNNNNN_10.png` (a KITTI 16-bit
//!   flow PNG of the same size). End-point error and Fl (> 3 px and > 5 % of |GT|) against
//!   `flow_noc` and `flow_occ`, KITTI-pooled and per-image mean, for all pixels and — when
//!   `TRAINING/obj_map/` exists — background (id 0) and foreground (id > 0).
//! - **`score stereo`** ([`score_stereo_dirs`]): the same for disparity PNGs against
//!   `disp_noc_0` / `disp_occ_0`: EPE and D1.
//! - **`score odom --pred FILE --gt FILE`** ([`score_odom_files`]): KITTI pose files
//!   (camera-to-world, 12 numbers a line) → SfMLearner's 5-frame snippet ATE (with and without
//!   the per-snippet scale, mean ± std), full-trajectory ATE after SE3 and Sim3 (Umeyama)
//!   alignment, mean relative pose error, and the KITTI devkit's segment metric when the
//!   ground-truth path is longer than 100 m.
//! - **`eval odom`** ([`eval_odom`]): the camera motion between consecutive frames of an
//!   odometry sequence — by default PoseNet of a trained run on the left frames; with
//!   `--method stereo-pnp` classical stereo visual odometry (depth at t and t+1 + Lucas–Kanade
//!   tracks or a flow, RANSAC, Gauss–Newton; no PoseNet), with `--method refined` PoseNet's
//!   pose re-estimated that way from the static pixels ([`odom_pnp`]) — chained into a
//!   trajectory, written as `PRED/SS.txt`, scored as `score odom` against `poses/SS.txt`
//!   (plus the per-frame translation error in % of the true motion).
//! - **`eval motion`** ([`eval_motion`]): on generator output (`training/motion/NNNNNN.json`),
//!   the 3D motion of every moving car (Eq. 9–10, one RANSAC motion per `obj_map` instance)
//!   from the predicted depths, total flow and camera motion, against the true motion (speed
//!   error %, direction error °); the same from ground-truth depth, flow and camera motion (an
//!   upper bound that checks the pipeline); and precision/recall of the segmentation of the
//!   predicted residual flow against `obj_map`.
//! - **`infer`** ([`infer_files`]): disparity, rigid/residual/total flow (KITTI PNGs and colour
//!   pictures), the camera motion and the per-instance 3D motion of the moving regions found in
//!   the residual flow (JSON), and a picture of motion arrows over the left image.
//!
//! Every metric table can also be written as JSON (`--json FILE`), atomically
//! ([`write_json_atomic`]).
//!
//! Choices (documented here once):
//! - **Holes in predictions.** A predicted flow pixel with B = 0 (or a predicted disparity of
//!   0) is invalid. As the KITTI devkit does, such pixels are filled before scoring
//!   ([`fill_invalid_like_devkit`]); the number filled is printed and kept in the JSON
//!   (`filled_pixels`). A prediction without any valid pixel is an error.
//! - **Sizes.** A prediction must have exactly its ground truth's size (as in the devkit); it is
//!   never resized. The ground-truth folders of one image must agree in size too.
//! - **Files.** A missing prediction, an extra `*.png` in the prediction folder (no ground truth
//!   of that name), an 8-bit or wrongly-channelled PNG, a pose file with another number of poses
//!   than the ground truth, a malformed or non-finite pose line, a pose whose rotation is not a
//!   rotation: each is a [`CliError`] naming the file (and the line); nothing is scored then.
//!   Files that are not PNGs are ignored in prediction folders.
//! - **Odometry anchoring.** `eval odom` starts the predicted trajectory at the first
//!   ground-truth pose, G_0 = G_gt,0, and chains G_{t+1} = G_t·[R|T]_{t,t+1}⁻¹. The poses file's
//!   camera (KITTI cam 0) is compared as given with the left colour camera (cam 2); the
//!   generator makes them coincide, on real KITTI they are 6 cm apart, which every odometry
//!   evaluation of this kind ignores.
//! - **Resolutions.** Networks run at the run's `width × height`; inputs are resized with
//!   `ImageF32::resize_area` and the intrinsics scaled with `Calib::scaled(.., CxRule::Exact)`.
//!   `eval motion` evaluates at that resolution (obj_map resized by nearest neighbour); `infer`
//!   writes its KITTI PNGs and pictures at the input resolution (bilinear, values rescaled).
//!   ResFlowNet's input is built with phase 3's loss settings and the run's α, γ1, γ2,
//!   out-of-image rule and number of scales (as in training).
//! - **Depth.** From the run's stereo network. A run trained with ground-truth depth
//!   (`use_gt_depth`) gets, in `eval motion`, `disp_occ_0` as D_t and `disp_occ_1` as D_{t+1}
//!   (nearest-neighbour resized); `infer` has no ground truth, so it uses the (untrained) stereo
//!   network, warns, and says so in `motion.json` (`depth_source`).
//! - **Ground-truth motion.** KITTI 2015 has no depth map at t+1 on the t+1 grid, but it has
//!   `disp_occ_1`: the disparity at t+1 of each t pixel's point. The ground-truth upper bound
//!   therefore evaluates Eq. 10 with it directly, M(p) = [R|T]⁻¹·Ω(D¹(p), p + F(p)) − Ω(D_t, p),
//!   instead of sampling D_{t+1} at p + F(p); RANSAC, units and error measures are those of the
//!   prediction path. The truth is each car's `centre_motion`; for a turning car the motion of
//!   its surface points differs from that of its centre by ω × r, so its errors are reported
//!   but flagged (`turning`).

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix4, Point3, Vector3};
use serde::Serialize;

use super::CliError;
use super::args::{
    EvalCommand, EvalMotionArgs, EvalOdomArgs, InferArgs, OdomMatches, OdomMethod, ScoreCommand,
};
use crate::data::DataError;
use crate::data::image::ImageF32;
use crate::data::kitti::{
    Calib, CxRule, DispMap, FlowMap, KeyValueFile, ObjMap, OdometrySequence, SceneFlowDataset,
    SceneFlowSample, StereoQuad, list_png_stems, read_cam_to_cam, read_disp_png, read_flow_png,
    read_obj_map_png, read_odometry_calib, read_poses, write_disp_png, write_flow_png,
    write_obj_map_png, write_poses,
};
use crate::data::synth::{MotionFile, read_motion_json};
use crate::eval::odometry::isometry_from_matrix;
use crate::eval::{
    DispAccumulator, DispEvalConfig, DispMetrics, DispView, EvalError, FlowAccumulator,
    FlowEvalConfig, FlowMetrics, FlowView, ImageErrors, InstanceMotion, KittiOdometryConfig,
    KittiOdometryMetrics, MotionConfig, MotionError, MotionEstimate, MotionScene, PrecisionRecall,
    RelativePoseErrors, ResizeMode, SegmentConfig, SnippetAte, SnippetAteConfig, TrajectoryAte,
    chain_relative_poses, instance_motions, kitti_odometry_metrics, motion_error, precision_recall,
    relative_pose_errors, relative_poses, resize_disparity, resize_flow, segment_residual_flow,
    snippet_ate, trajectory_ate,
};
use crate::geometry::{DEFAULT_MAX_DEPTH, disparity_to_depth, pose_vec_to_isometry};
use crate::losses::{LossConfig, Photometric};
use crate::models::system::{Prediction, ResidualFlowSystem};
use crate::nn::Module;
use crate::tensor::{Tensor, no_grad};
use crate::train::runner::load_trained_phase;
use crate::train::{RunError, TrainConfig};

pub mod odom_pnp;
pub use odom_pnp::{PnpFallback, PnpPairStats, PnpSummary};

// ---------------------------------------------------------------------------------------------
// Entry points
// ---------------------------------------------------------------------------------------------

/// `resflow eval …`: runs `odom` and `motion`, prints their tables and writes `--json`.
/// `flow` and `stereo` are handled elsewhere and give a usage error here.
pub fn eval(c: EvalCommand) -> Result<(), CliError> {
    match c {
        EvalCommand::Odom(a) => {
            let report = eval_odom(&a)?;
            println!("{report}");
            if let Some(path) = &a.json {
                write_json_atomic(path, &report)?;
            }
            Ok(())
        }
        EvalCommand::Motion(a) => {
            let report = eval_motion(&a)?;
            println!("{report}");
            if let Some(path) = &a.eval.json {
                write_json_atomic(path, &report)?;
            }
            Ok(())
        }
        EvalCommand::Flow(_) | EvalCommand::Stereo(_) => {
            Err(CliError::Usage("handled by the lead".into()))
        }
    }
}

/// `resflow score …`: scores prediction files, prints the tables and writes `--json`.
pub fn score(c: ScoreCommand) -> Result<(), CliError> {
    match c {
        ScoreCommand::Flow(a) => {
            let s = score_flow_dirs(&a.pred, &a.gt)?;
            println!("{s}");
            if let Some(path) = &a.json {
                write_json_atomic(path, &s)?;
            }
        }
        ScoreCommand::Stereo(a) => {
            let s = score_stereo_dirs(&a.pred, &a.gt)?;
            println!("{s}");
            if let Some(path) = &a.json {
                write_json_atomic(path, &s)?;
            }
        }
        ScoreCommand::Odom(a) => {
            let s = score_odom_files(&a.pred, &a.gt)?;
            println!("{s}");
            if let Some(path) = &a.json {
                write_json_atomic(path, &s)?;
            }
        }
    }
    Ok(())
}

/// `resflow infer`: runs the trained system on one pair of stereo frames and writes every
/// output into `--out` (see [`infer_files`]); prints the camera and object motions.
pub fn infer(a: &InferArgs) -> Result<(), CliError> {
    match &a.pairs {
        Some(dir) => {
            let reports = infer_folder(a, dir)?;
            eprintln!(
                "{} pairs: outputs in {}/NNNNNN/, KITTI flow and disparity in {}/flow and {}/disp_0",
                reports.len(),
                a.out.display(),
                a.out.display(),
                a.out.display()
            );
        }
        None => println!("{}", infer_files(a)?),
    }
    Ok(())
}

/// `resflow infer --pairs DIR`: [`infer_files`] on every pair of a KITTI-2015-layout folder,
/// each into `OUT/NNNNNN/`, with `flow_total.png` and `disparity.png` also copied to
/// `OUT/flow/NNNNNN_10.png` and `OUT/disp_0/NNNNNN_10.png` (the layout `resflow score` reads).
pub fn infer_folder(a: &InferArgs, dir: &Path) -> Result<Vec<InferReport>, CliError> {
    let ds = SceneFlowDataset::open(dir).map_err(data_err)?;
    if ds.indices.is_empty() {
        return Err(failed(format!(
            "{}: no pairs (image_2/NNNNNN_10.png)",
            dir.display()
        )));
    }
    let (flow_dir, disp_dir) = (a.out.join("flow"), a.out.join("disp_0"));
    for d in [&flow_dir, &disp_dir] {
        std::fs::create_dir_all(d).map_err(|e| failed(format!("{}: {e}", d.display())))?;
    }
    let mut reports = Vec::with_capacity(ds.indices.len());
    for &i in &ds.indices {
        let one = InferArgs {
            left_t: Some(ds.image_path(i, 2, 10)),
            right_t: Some(ds.image_path(i, 3, 10)),
            left_t1: Some(ds.image_path(i, 2, 11)),
            right_t1: Some(ds.image_path(i, 3, 11)),
            calib: Some(ds.calib_path(i)),
            pairs: None,
            out: a.out.join(format!("{i:06}")),
            ..a.clone()
        };
        let report = infer_files(&one)?;
        for (file, to) in [("flow_total.png", &flow_dir), ("disparity.png", &disp_dir)] {
            let (src, dst) = (one.out.join(file), to.join(format!("{i:06}_10.png")));
            std::fs::copy(&src, &dst)
                .map_err(|e| failed(format!("{} → {}: {e}", src.display(), dst.display())))?;
        }
        reports.push(report);
    }
    Ok(reports)
}

// ---------------------------------------------------------------------------------------------
// Small helpers: errors, JSON, paths
// ---------------------------------------------------------------------------------------------

fn failed(message: impl Into<String>) -> CliError {
    CliError::Failed(message.into())
}

fn data_err(e: DataError) -> CliError {
    CliError::Failed(e.to_string())
}

fn eval_err(context: &Path, e: EvalError) -> CliError {
    CliError::Failed(format!("{}: {e}", context.display()))
}

fn run_err(e: RunError) -> CliError {
    CliError::Failed(e.to_string())
}

/// Writes `value` as pretty JSON to `path` atomically with [`crate::train::atomic::atomic_write`]
/// (a temporary sibling, synced, renamed over `path`), so a reader sees the old file or the
/// new one, never a torn one. Parent folders are created. Errors name the path.
pub fn write_json_atomic<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<(), CliError> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| failed(format!("{}: JSON: {e}", path.display())))?;
    if path.file_name().is_none() {
        return Err(CliError::Usage(format!(
            "{}: not a file name",
            path.display()
        )));
    }
    let io = |p: &Path, e: std::io::Error| failed(format!("{}: {e}", p.display()));
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
    }
    crate::train::atomic::atomic_write(path, format!("{text}\n").as_bytes())
        .map_err(|e| io(path, e))
}

/// The KITTI-2015 split folder holding `folder`: `gt` itself, or `gt/training`.
fn split_dir(gt: &Path, folder: &str) -> Result<PathBuf, CliError> {
    if gt.join(folder).is_dir() {
        Ok(gt.to_path_buf())
    } else if gt.join("training").join(folder).is_dir() {
        Ok(gt.join("training"))
    } else {
        Err(failed(format!(
            "{}: no `{folder}/` folder (expected a KITTI-2015 `training/` folder)",
            gt.display()
        )))
    }
}

fn list_up_to(names: &[String], n: usize) -> String {
    let mut s = names.iter().take(n).cloned().collect::<Vec<_>>().join(", ");
    if names.len() > n {
        s.push_str(&format!(" and {} more", names.len() - n));
    }
    s
}

/// The prediction files of a KITTI-layout score: `pred/S.png` for every ground-truth file
/// `gt_dir/folder/S.png`. A missing prediction or an extra `*.png` in `pred` is an error naming
/// the file(s); other files in `pred` are ignored.
fn match_predictions(
    pred: &Path,
    gt_dir: &Path,
    folder: &str,
) -> Result<Vec<(String, PathBuf)>, CliError> {
    let gt_folder = gt_dir.join(folder);
    let gt = list_png_stems(&gt_folder, "ground truth").map_err(data_err)?;
    if gt.is_empty() {
        return Err(failed(format!(
            "{}: no ground-truth PNG files",
            gt_folder.display()
        )));
    }
    if !pred.is_dir() {
        return Err(failed(format!(
            "{}: prediction folder missing",
            pred.display()
        )));
    }
    let have = list_png_stems(pred, "predictions").map_err(data_err)?;
    let missing: Vec<String> = gt
        .iter()
        .filter(|s| have.binary_search(s).is_err())
        .map(|s| format!("{s}.png"))
        .collect();
    if let Some(first) = missing.first() {
        return Err(failed(format!(
            "{}: missing prediction for ground truth {} ({} of {} missing: {})",
            pred.join(first).display(),
            gt_folder.join(first).display(),
            missing.len(),
            gt.len(),
            list_up_to(&missing, 5)
        )));
    }
    let extra: Vec<String> = have
        .iter()
        .filter(|s| gt.binary_search(s).is_err())
        .map(|s| format!("{s}.png"))
        .collect();
    if let Some(first) = extra.first() {
        return Err(failed(format!(
            "{}: extra prediction file, there is no ground truth {} ({} extra: {})",
            pred.join(first).display(),
            gt_folder.join(first).display(),
            extra.len(),
            list_up_to(&extra, 5)
        )));
    }
    Ok(gt
        .into_iter()
        .map(|s| (s.clone(), pred.join(format!("{s}.png"))))
        .collect())
}

fn check_same_size(
    path: &Path,
    found: (usize, usize),
    reference: &Path,
    expected: (usize, usize),
) -> Result<(), CliError> {
    if found != expected {
        return Err(failed(format!(
            "{}: size {}x{} does not match {} ({}x{})",
            path.display(),
            found.0,
            found.1,
            reference.display(),
            expected.0,
            expected.1
        )));
    }
    Ok(())
}

/// `obj_map/S.png` as `u32` ids when the split has an `obj_map/` folder, checked against `size`.
fn load_obj_ids(
    gt_dir: &Path,
    stem: &str,
    size: (usize, usize),
    reference: &Path,
) -> Result<Option<Vec<u32>>, CliError> {
    let dir = gt_dir.join("obj_map");
    if !dir.is_dir() {
        return Ok(None);
    }
    let path = dir.join(format!("{stem}.png"));
    let m = read_obj_map_png(&path).map_err(data_err)?;
    check_same_size(&path, (m.width, m.height), reference, size)?;
    Ok(Some(m.ids.iter().map(|&i| u32::from(i)).collect()))
}

// ---------------------------------------------------------------------------------------------
// Hole filling (KITTI devkit)
// ---------------------------------------------------------------------------------------------

/// Fills the invalid pixels of a prediction as the KITTI devkit's `interpolateBackground`
/// (`io_flow.h`, `io_disp.h`) does, marks them valid and returns how many were filled.
///
/// Row by row: a run of invalid pixels with a valid pixel on each side takes, channel by
/// channel, the smaller of those two neighbours' values (for disparity: the background);
/// invalid pixels before the first or after the last valid pixel of the row copy that pixel.
/// Then rows without any valid pixel copy the nearest such row above them, or below them when
/// there is none above. (The devkit only extrapolates towards the top and bottom borders; the
/// two agree unless an all-invalid row lies between rows with valid pixels.) With no valid pixel
/// at all nothing changes.
///
/// `channels` are row-major `width × height` planes (flow: u and v; disparity: one).
pub fn fill_invalid_like_devkit(
    width: usize,
    height: usize,
    channels: &mut [&mut [f32]],
    valid: &mut [bool],
) -> usize {
    let invalid_before = valid.iter().filter(|v| !**v).count();
    for y in 0..height {
        let row = y * width;
        let mut count = 0;
        for x in 0..width {
            if !valid[row + x] {
                count += 1;
                continue;
            }
            if count > 0 && x > count {
                let (x1, x2) = (x - count, x - 1);
                for c in channels.iter_mut() {
                    let fill = c[row + x1 - 1].min(c[row + x2 + 1]);
                    c[row + x1..=row + x2].fill(fill);
                }
                valid[row + x1..=row + x2].fill(true);
            }
            count = 0;
        }
        let Some(first) = (0..width).find(|&x| valid[row + x]) else {
            continue;
        };
        let last = (0..width)
            .rev()
            .find(|&x| valid[row + x])
            .expect("a valid pixel exists");
        for c in channels.iter_mut() {
            let (a, b) = (c[row + first], c[row + last]);
            c[row..row + first].fill(a);
            c[row + last + 1..row + width].fill(b);
        }
        valid[row..row + width].fill(true);
    }
    let full: Vec<usize> = (0..height)
        .filter(|&y| width > 0 && valid[y * width])
        .collect();
    if !full.is_empty() {
        for y in 0..height {
            if valid[y * width] {
                continue;
            }
            let src = full
                .iter()
                .rev()
                .find(|&&r| r < y)
                .or_else(|| full.iter().find(|&&r| r > y))
                .copied()
                .expect("some row is valid");
            for c in channels.iter_mut() {
                c.copy_within(src * width..(src + 1) * width, y * width);
            }
            valid[y * width..(y + 1) * width].fill(true);
        }
    }
    invalid_before - valid.iter().filter(|v| !**v).count()
}

fn flow_gt_view(g: &FlowMap) -> FlowView<'_> {
    FlowView {
        width: g.width,
        height: g.height,
        u: &g.u,
        v: &g.v,
        valid: Some(&g.valid),
    }
}

fn disp_gt_view(g: &DispMap) -> DispView<'_> {
    DispView {
        width: g.width,
        height: g.height,
        disp: &g.disp,
        valid: Some(&g.valid),
    }
}

// ---------------------------------------------------------------------------------------------
// score flow
// ---------------------------------------------------------------------------------------------

/// The errors of one scored flow image.
#[derive(Clone, Debug, Serialize)]
pub struct FlowImageScore {
    /// File name, e.g. `000000_10.png`.
    pub name: String,
    /// Predicted pixels that were invalid (B = 0) and filled.
    pub filled_pixels: usize,
    /// Counts against `flow_noc`.
    pub noc: ImageErrors,
    /// Counts against `flow_occ`.
    pub occ: ImageErrors,
}

/// The result of `score flow`: the KITTI flow tables for non-occluded and all pixels.
#[derive(Clone, Debug, Serialize)]
pub struct FlowScore {
    /// Prediction folder.
    pub pred: PathBuf,
    /// Ground-truth split folder.
    pub gt: PathBuf,
    /// Images scored.
    pub images: usize,
    /// Whether `obj_map/` gave the background/foreground split.
    pub object_maps: bool,
    /// Predicted pixels filled over all images (see [`fill_invalid_like_devkit`]).
    pub filled_pixels: usize,
    /// EPE and Fl against `flow_noc`.
    pub noc: FlowMetrics,
    /// EPE and Fl against `flow_occ`.
    pub occ: FlowMetrics,
    /// Per image.
    pub per_image: Vec<FlowImageScore>,
}

impl fmt::Display for FlowScore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "score flow: {} images of {} against {}{}",
            self.images,
            self.pred.display(),
            self.gt.display(),
            if self.object_maps {
                " (obj_map: background/foreground)"
            } else {
                " (no obj_map/)"
            }
        )?;
        writeln!(
            f,
            "invalid predicted pixels filled as the KITTI devkit: {}",
            self.filled_pixels
        )?;
        writeln!(f)?;
        writeln!(f, "{}", self.noc)?;
        writeln!(f)?;
        write!(f, "{}", self.occ)
    }
}

/// Scores KITTI flow PNGs `pred/NNNNNN_10.png` against `gt/flow_noc` and `gt/flow_occ`
/// (`gt` = a KITTI-2015 `training/` folder, or its parent), with `gt/obj_map` for the
/// background/foreground split when that folder exists. See the module doc for the rules on
/// holes, sizes and files.
pub fn score_flow_dirs(pred: &Path, gt: &Path) -> Result<FlowScore, CliError> {
    let gt_dir = split_dir(gt, "flow_noc")?;
    if !gt_dir.join("flow_occ").is_dir() {
        return Err(failed(format!(
            "{}: no `flow_occ/` folder",
            gt_dir.display()
        )));
    }
    let files = match_predictions(pred, &gt_dir, "flow_noc")?;
    let config = FlowEvalConfig::default();
    let mut noc = FlowAccumulator::new("flow noc", config);
    let mut occ = FlowAccumulator::new("flow occ", config);
    let mut per_image = Vec::with_capacity(files.len());
    let mut object_maps = false;
    for (stem, path) in &files {
        let mut p = read_flow_png(path).map_err(data_err)?;
        let noc_path = gt_dir.join("flow_noc").join(format!("{stem}.png"));
        let occ_path = gt_dir.join("flow_occ").join(format!("{stem}.png"));
        let g_noc = read_flow_png(&noc_path).map_err(data_err)?;
        let g_occ = read_flow_png(&occ_path).map_err(data_err)?;
        let size = (g_noc.width, g_noc.height);
        check_same_size(path, (p.width, p.height), &noc_path, size)?;
        check_same_size(&occ_path, (g_occ.width, g_occ.height), &noc_path, size)?;
        let obj = load_obj_ids(&gt_dir, stem, size, &noc_path)?;
        object_maps |= obj.is_some();
        if p.valid_count() == 0 {
            return Err(failed(format!(
                "{}: no valid pixel (the B channel is 0 everywhere)",
                path.display()
            )));
        }
        let filled = {
            let FlowMap { u, v, valid, .. } = &mut p;
            fill_invalid_like_devkit(
                size.0,
                size.1,
                &mut [u.as_mut_slice(), v.as_mut_slice()],
                valid,
            )
        };
        let view = FlowView::dense(p.width, p.height, &p.u, &p.v);
        let e_noc = noc
            .add(&view, &flow_gt_view(&g_noc), obj.as_deref())
            .map_err(|e| eval_err(path, e))?;
        let e_occ = occ
            .add(&view, &flow_gt_view(&g_occ), obj.as_deref())
            .map_err(|e| eval_err(path, e))?;
        per_image.push(FlowImageScore {
            name: format!("{stem}.png"),
            filled_pixels: filled,
            noc: e_noc,
            occ: e_occ,
        });
    }
    Ok(FlowScore {
        pred: pred.to_path_buf(),
        gt: gt_dir,
        images: files.len(),
        object_maps,
        filled_pixels: per_image.iter().map(|i| i.filled_pixels).sum(),
        noc: noc.metrics(),
        occ: occ.metrics(),
        per_image,
    })
}

// ---------------------------------------------------------------------------------------------
// score stereo
// ---------------------------------------------------------------------------------------------

/// The errors of one scored disparity image.
#[derive(Clone, Debug, Serialize)]
pub struct StereoImageScore {
    /// File name.
    pub name: String,
    /// Predicted pixels that were 0 (invalid) and filled.
    pub filled_pixels: usize,
    /// Counts against `disp_noc_0`.
    pub noc: ImageErrors,
    /// Counts against `disp_occ_0`.
    pub occ: ImageErrors,
}

/// The result of `score stereo`: EPE and D1 for non-occluded and all pixels.
#[derive(Clone, Debug, Serialize)]
pub struct StereoScore {
    /// Prediction folder.
    pub pred: PathBuf,
    /// Ground-truth split folder.
    pub gt: PathBuf,
    /// Images scored.
    pub images: usize,
    /// Whether `obj_map/` gave the background/foreground split.
    pub object_maps: bool,
    /// Predicted pixels filled over all images.
    pub filled_pixels: usize,
    /// Against `disp_noc_0`.
    pub noc: DispMetrics,
    /// Against `disp_occ_0`.
    pub occ: DispMetrics,
    /// Per image.
    pub per_image: Vec<StereoImageScore>,
}

impl fmt::Display for StereoScore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "score stereo: {} images of {} against {}{}",
            self.images,
            self.pred.display(),
            self.gt.display(),
            if self.object_maps {
                " (obj_map: background/foreground)"
            } else {
                " (no obj_map/)"
            }
        )?;
        writeln!(
            f,
            "invalid predicted pixels filled as the KITTI devkit: {}",
            self.filled_pixels
        )?;
        writeln!(f)?;
        writeln!(f, "{}", self.noc)?;
        writeln!(f)?;
        write!(f, "{}", self.occ)
    }
}

/// Scores KITTI disparity PNGs `pred/NNNNNN_10.png` against `gt/disp_noc_0` and
/// `gt/disp_occ_0` (same rules as [`score_flow_dirs`]).
pub fn score_stereo_dirs(pred: &Path, gt: &Path) -> Result<StereoScore, CliError> {
    let gt_dir = split_dir(gt, "disp_noc_0")?;
    if !gt_dir.join("disp_occ_0").is_dir() {
        return Err(failed(format!(
            "{}: no `disp_occ_0/` folder",
            gt_dir.display()
        )));
    }
    let files = match_predictions(pred, &gt_dir, "disp_noc_0")?;
    let config = DispEvalConfig::default();
    let mut noc = DispAccumulator::new("disp noc 0", config);
    let mut occ = DispAccumulator::new("disp occ 0", config);
    let mut per_image = Vec::with_capacity(files.len());
    let mut object_maps = false;
    for (stem, path) in &files {
        let mut p = read_disp_png(path).map_err(data_err)?;
        let noc_path = gt_dir.join("disp_noc_0").join(format!("{stem}.png"));
        let occ_path = gt_dir.join("disp_occ_0").join(format!("{stem}.png"));
        let g_noc = read_disp_png(&noc_path).map_err(data_err)?;
        let g_occ = read_disp_png(&occ_path).map_err(data_err)?;
        let size = (g_noc.width, g_noc.height);
        check_same_size(path, (p.width, p.height), &noc_path, size)?;
        check_same_size(&occ_path, (g_occ.width, g_occ.height), &noc_path, size)?;
        let obj = load_obj_ids(&gt_dir, stem, size, &noc_path)?;
        object_maps |= obj.is_some();
        if p.valid_count() == 0 {
            return Err(failed(format!(
                "{}: no valid pixel (every disparity is 0)",
                path.display()
            )));
        }
        let filled = {
            let DispMap { disp, valid, .. } = &mut p;
            fill_invalid_like_devkit(size.0, size.1, &mut [disp.as_mut_slice()], valid)
        };
        let view = DispView::dense(p.width, p.height, &p.disp);
        let e_noc = noc
            .add(&view, &disp_gt_view(&g_noc), obj.as_deref())
            .map_err(|e| eval_err(path, e))?;
        let e_occ = occ
            .add(&view, &disp_gt_view(&g_occ), obj.as_deref())
            .map_err(|e| eval_err(path, e))?;
        per_image.push(StereoImageScore {
            name: format!("{stem}.png"),
            filled_pixels: filled,
            noc: e_noc,
            occ: e_occ,
        });
    }
    Ok(StereoScore {
        pred: pred.to_path_buf(),
        gt: gt_dir,
        images: files.len(),
        object_maps,
        filled_pixels: per_image.iter().map(|i| i.filled_pixels).sum(),
        noc: noc.metrics(),
        occ: occ.metrics(),
        per_image,
    })
}

// ---------------------------------------------------------------------------------------------
// score odom
// ---------------------------------------------------------------------------------------------

/// The odometry table: snippet ATE, full-trajectory ATE, relative pose error and, for paths
/// longer than 100 m, the KITTI segment metric.
#[derive(Clone, Debug, Serialize)]
pub struct OdomScore {
    /// Poses in each trajectory.
    pub frames: usize,
    /// Ground-truth path length (m).
    pub path_length_m: f64,
    /// SfMLearner's 5-frame snippet ATE (scaled and unscaled); `None` with fewer than 5 frames.
    pub snippet_ate: Option<SnippetAte>,
    /// ATE after a rigid (SE3) alignment.
    pub ate_se3: TrajectoryAte,
    /// ATE after a similarity (Sim3) alignment; `None` when the predicted positions all
    /// coincide (the scale is undefined).
    pub ate_sim3: Option<TrajectoryAte>,
    /// Relative pose error of each frame-to-frame motion.
    pub relative_pose_error: RelativePoseErrors,
    /// KITTI's segment metric (100…800 m); `None` unless the path is longer than 100 m.
    pub kitti: Option<KittiOdometryMetrics>,
    /// Why a row is missing, if one is.
    pub notes: Vec<String>,
}

impl fmt::Display for OdomScore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "odometry: {} frames, ground-truth path {:.2} m",
            self.frames, self.path_length_m
        )?;
        match &self.snippet_ate {
            Some(s) => {
                writeln!(
                    f,
                    "snippet ATE ({}-frame, {} snippets), scaled:   {:.4} ± {:.4} m",
                    s.config.snippet_len, s.snippets, s.scaled.mean, s.scaled.std
                )?;
                writeln!(
                    f,
                    "snippet ATE ({}-frame, {} snippets), unscaled: {:.4} ± {:.4} m",
                    s.config.snippet_len, s.snippets, s.unscaled.mean, s.unscaled.std
                )?;
            }
            None => writeln!(f, "snippet ATE: n/a")?,
        }
        let ate = |f: &mut fmt::Formatter<'_>, name: &str, a: &TrajectoryAte| {
            writeln!(
                f,
                "trajectory ATE after {name}: rmse {:.4} m, mean {:.4}, median {:.4}, max {:.4} (scale {:.4})",
                a.rmse, a.mean, a.median, a.max, a.scale
            )
        };
        ate(f, "SE3 ", &self.ate_se3)?;
        match &self.ate_sim3 {
            Some(a) => ate(f, "Sim3", a)?,
            None => writeln!(f, "trajectory ATE after Sim3: n/a")?,
        }
        let r = &self.relative_pose_error;
        writeln!(
            f,
            "relative pose error: translation mean {:.4} m (rmse {:.4}), rotation mean {:.4}° (rmse {:.4})",
            r.mean_translation_m, r.rmse_translation_m, r.mean_rotation_deg, r.rmse_rotation_deg
        )?;
        writeln!(
            f,
            "per-frame motion error: translation {} of the motion ({} frames moving ≥ 1 cm), rotation {:.4}°/frame; Sim3 scale {}",
            r.mean_translation_percent
                .map_or("n/a".to_string(), |p| format!("{p:.2} %")),
            r.translation_percent_frames,
            r.mean_rotation_deg,
            self.ate_sim3
                .as_ref()
                .map_or("n/a".to_string(), |a| format!("{:.4}", a.scale))
        )?;
        match &self.kitti {
            Some(k) => writeln!(
                f,
                "KITTI segments ({} of 100…800 m): translation {:.3} %, rotation {:.4} deg/100 m",
                k.segments, k.translation_percent, k.rotation_deg_per_100m
            )?,
            None => writeln!(f, "KITTI segments: n/a")?,
        }
        for n in &self.notes {
            writeln!(f, "note: {n}")?;
        }
        Ok(())
    }
}

/// A KITTI poses file as isometries, with the 1-based line of each pose. Errors (naming the file
/// and line): missing file, a line without exactly 12 numbers, a non-finite number, a rotation
/// block that is not a rotation.
pub fn read_trajectory(path: &Path) -> Result<(Vec<Isometry3<f64>>, Vec<usize>), CliError> {
    let poses = read_poses(path).map_err(data_err)?;
    let text =
        std::fs::read_to_string(path).map_err(|e| failed(format!("{}: {e}", path.display())))?;
    let lines: Vec<usize> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, _)| i + 1)
        .collect();
    let isos = poses
        .iter()
        .zip(&lines)
        .map(|(m, &line)| {
            isometry_from_matrix(m).map_err(|e| failed(format!("{}:{line}: {e}", path.display())))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((isos, lines))
}

/// Scores a predicted KITTI poses file against the ground-truth one (see [`score_trajectories`]).
/// A different number of poses is an error naming the prediction file and the line where the
/// two part.
pub fn score_odom_files(pred: &Path, gt: &Path) -> Result<OdomScore, CliError> {
    let (g, g_lines) = read_trajectory(gt)?;
    let (p, p_lines) = read_trajectory(pred)?;
    if p.len() > g.len() {
        return Err(failed(format!(
            "{}:{}: pose {} is one more than the ground truth {} has ({} poses, {} lines in the prediction)",
            pred.display(),
            p_lines[g.len()],
            g.len() + 1,
            gt.display(),
            g.len(),
            p.len()
        )));
    }
    if p.len() < g.len() {
        let last = p_lines.last().copied().unwrap_or(0);
        return Err(failed(format!(
            "{}:{}: file ends after {} poses, the ground truth {} has {} (its pose {} is at line {})",
            pred.display(),
            last + 1,
            p.len(),
            gt.display(),
            g.len(),
            p.len() + 1,
            g_lines[p.len()]
        )));
    }
    score_trajectories(&g, &p).map_err(|e| match e {
        CliError::Failed(m) => failed(format!("{} vs {}: {m}", pred.display(), gt.display())),
        other => other,
    })
}

/// The odometry table of two camera-to-world trajectories of equal length (at least 2 poses):
/// snippet ATE on the relative poses T_k = G_{k+1}⁻¹·G_k, ATE after SE3 and Sim3 alignment,
/// relative pose error, and the KITTI segment metric if the ground-truth path exceeds 100 m.
pub fn score_trajectories(
    gt: &[Isometry3<f64>],
    pred: &[Isometry3<f64>],
) -> Result<OdomScore, CliError> {
    if gt.len() != pred.len() {
        return Err(failed(format!(
            "{} predicted poses for {} ground-truth poses",
            pred.len(),
            gt.len()
        )));
    }
    if gt.len() < 2 {
        return Err(failed(format!(
            "{} pose(s): odometry needs at least 2",
            gt.len()
        )));
    }
    let err = |e: EvalError| failed(e.to_string());
    let (gt_rel, pred_rel) = (relative_poses(gt), relative_poses(pred));
    let mut notes = Vec::new();
    let snippet = SnippetAteConfig::default();
    let snippet_ate = if gt.len() >= snippet.snippet_len {
        Some(snippet_ate(&gt_rel, &pred_rel, &snippet).map_err(err)?)
    } else {
        notes.push(format!(
            "snippet ATE needs at least {} frames",
            snippet.snippet_len
        ));
        None
    };
    let ate_se3 = trajectory_ate(gt, pred, crate::eval::Alignment::Se3).map_err(err)?;
    let ate_sim3 = match trajectory_ate(gt, pred, crate::eval::Alignment::Sim3) {
        Ok(a) => Some(a),
        Err(EvalError::Invalid { what, reason }) => {
            notes.push(format!("Sim3 alignment undefined: {what}: {reason}"));
            None
        }
        Err(e) => return Err(err(e)),
    };
    let relative_pose_error = relative_pose_errors(&gt_rel, &pred_rel).map_err(err)?;
    let path_length_m: f64 = gt
        .windows(2)
        .map(|w| (w[1].translation.vector - w[0].translation.vector).norm())
        .sum();
    let kitti_config = KittiOdometryConfig::default();
    let kitti = if path_length_m > 100.0 {
        match kitti_odometry_metrics(gt, pred, &kitti_config) {
            Ok(k) => Some(k),
            Err(EvalError::TrajectoryTooShort { length_m, needed_m }) => {
                notes.push(format!(
                    "KITTI segments: path {length_m:.1} m has no segment longer than {needed_m:.0} m"
                ));
                None
            }
            Err(e) => return Err(err(e)),
        }
    } else {
        notes.push(format!(
            "KITTI segments need a path longer than 100 m, this one is {path_length_m:.1} m"
        ));
        None
    };
    Ok(OdomScore {
        frames: gt.len(),
        path_length_m,
        snippet_ate,
        ate_se3,
        ate_sim3,
        relative_pose_error,
        kitti,
        notes,
    })
}

// ---------------------------------------------------------------------------------------------
// Running the networks
// ---------------------------------------------------------------------------------------------

/// Planar images of one size as one `(N,3,H,W)` tensor.
fn images_tensor(images: &[&ImageF32]) -> Tensor<f32> {
    let (w, h) = (images[0].width, images[0].height);
    let mut data = Vec::with_capacity(images.len() * 3 * w * h);
    for img in images {
        data.extend_from_slice(&img.data);
    }
    Tensor::from_vec(data, &[images.len(), 3, h, w])
}

/// `img` at `w × h` (area resampling), or a copy when it already has that size.
fn to_network_size(img: &ImageF32, w: usize, h: usize) -> ImageF32 {
    if (img.width, img.height) == (w, h) {
        img.clone()
    } else {
        img.resize_area(w, h)
    }
}

/// What one inference pass gives, as plain row-major arrays at the network resolution.
struct PairOutputs {
    width: usize,
    height: usize,
    calib: Calib,
    disp_t: Vec<f32>,
    depth_t: Vec<f32>,
    depth_t1: Vec<f32>,
    pose_vec: [f64; 6],
    rigid: [Vec<f32>; 2],
    residual: [Vec<f32>; 2],
    total: [Vec<f32>; 2],
}

impl PairOutputs {
    fn scene(&self) -> MotionScene<'_> {
        MotionScene {
            width: self.width,
            height: self.height,
            depth_t: &self.depth_t,
            depth_t1: &self.depth_t1,
            flow_u: &self.total[0],
            flow_v: &self.total[1],
            intrinsics: self.calib.k(),
            camera_motion: pose_vec_to_isometry(&self.pose_vec),
        }
    }
}

/// The loss settings the inference pass needs (ResFlowNet's input uses the photometric error
/// and the forward-backward mask): phase 3's, with the run's α, γ1, γ2, out-of-image rule and
/// number of scales — what training fed ResFlowNet.
fn inference_settings(cfg: &TrainConfig) -> (LossConfig, Photometric) {
    (
        crate::train::phases::loss_config(cfg, 3),
        crate::train::phases::photometric(cfg),
    )
}

/// Ground-truth depth `(1,1,h,w)` for the network from a KITTI disparity map of the data's
/// size: nearest-neighbour resized, disparity rescaled by `w / W`, converted with the scaled
/// `B·fx`; invalid pixels get the largest depth (as `disparity_to_depth` clamps 0).
fn gt_depth_tensor(d: &DispMap, calib: &Calib, w: usize, h: usize) -> Tensor<f32> {
    let sx = w as f32 / d.width as f32;
    let ids = |dst: usize, n_dst: usize, n_src: usize| -> usize {
        let x = ((dst as f64 + 0.5) * n_src as f64 / n_dst as f64 - 0.5).round();
        (x.max(0.0) as usize).min(n_src - 1)
    };
    let mut v = vec![0.0f32; w * h];
    for y in 0..h {
        let sy = ids(y, h, d.height);
        for x in 0..w {
            let i = sy * d.width + ids(x, w, d.width);
            v[y * w + x] = if d.valid[i] { d.disp[i] * sx } else { 0.0 };
        }
    }
    let t = Tensor::from_vec(v, &[1, 1, h, w]);
    disparity_to_depth(&t, &[calib.fx * calib.baseline], DEFAULT_MAX_DEPTH)
}

/// Runs the whole system on one quad of images with calibration `calib` (of the images' size),
/// at the network size `w × h`. `gt_disp` = `(disp_t, disp_t1)` replaces the stereo network
/// (runs trained with ground-truth depth).
fn run_pair(
    sys: &mut ResidualFlowSystem,
    quad: &StereoQuad,
    calib: &Calib,
    (w, h): (usize, usize),
    settings: &(LossConfig, Photometric),
    gt_disp: Option<(&DispMap, &DispMap)>,
) -> Result<PairOutputs, CliError> {
    let (w0, h0) = quad.size();
    let calib = calib.scaled(w as f64 / w0 as f64, h as f64 / h0 as f64, CxRule::Exact);
    let depth = gt_disp.map(|(d0, d1)| {
        (
            gt_depth_tensor(d0, &calib, w, h),
            gt_depth_tensor(d1, &calib, w, h),
        )
    });
    let t = |img: &ImageF32| images_tensor(&[&to_network_size(img, w, h)]);
    let k = Tensor::from_vec(calib.k_row_major_f32().to_vec(), &[1, 3, 3]);
    let p: Prediction = sys.predict(
        &t(&quad.left_t),
        &t(&quad.right_t),
        &t(&quad.left_t1),
        &t(&quad.right_t1),
        &k,
        &[calib.fx * calib.baseline],
        depth.as_ref().map(|(a, b)| (a, b)),
        &settings.0,
        &settings.1,
    );
    let n = w * h;
    let plane = |x: &Tensor<f32>, c: usize| x.data()[c * n..(c + 1) * n].to_vec();
    let pose = p.pose.to_f64_vec();
    if pose.len() != 6 || pose.iter().any(|v| !v.is_finite()) {
        return Err(failed(format!(
            "PoseNet gave a non-finite or mis-sized pose {pose:?}"
        )));
    }
    Ok(PairOutputs {
        width: w,
        height: h,
        calib,
        disp_t: plane(&p.disp_t, 0),
        depth_t: plane(&p.depth_t, 0),
        depth_t1: plane(&p.depth_t1, 0),
        pose_vec: [pose[0], pose[1], pose[2], pose[3], pose[4], pose[5]],
        rigid: [plane(&p.rigid_flow, 0), plane(&p.rigid_flow, 1)],
        residual: [plane(&p.residual_flow, 0), plane(&p.residual_flow, 1)],
        total: [plane(&p.total_flow, 0), plane(&p.total_flow, 1)],
    })
}

/// Where `infer` takes depth from, with a warning when that is an untrained stereo network.
fn depth_source_note(cfg: &TrainConfig) -> String {
    if cfg.use_gt_depth {
        eprintln!(
            "warning: this run was trained with ground-truth depth (use_gt_depth = true); its stereo \
             network was not trained, so depth and everything computed from it is not meaningful"
        );
        "stereo network (untrained: the run used ground-truth depth)".into()
    } else {
        "stereo network".into()
    }
}

// ---------------------------------------------------------------------------------------------
// eval odom
// ---------------------------------------------------------------------------------------------

/// The result of `eval odom`.
#[derive(Clone, Debug, Serialize)]
pub struct OdomEval {
    /// Sequence id.
    pub sequence: String,
    /// How the camera motion was estimated (`posenet`, `stereo-pnp`, `refined`).
    pub method: OdomMethod,
    /// Run folder (`None` for `stereo-pnp --gt-depth` without a run).
    pub run: Option<PathBuf>,
    /// Checkpoint the networks came from (`None` without a run).
    pub checkpoint: Option<PathBuf>,
    /// The size `[width, height]` the method ran at: the run's network input size, or the
    /// data's size without a run.
    pub network_size: [usize; 2],
    /// The predicted trajectory file written.
    pub trajectory_file: PathBuf,
    /// The table against `poses/SS.txt`.
    pub score: OdomScore,
    /// `stereo-pnp` / `refined`: the fits (matches, inliers, fallbacks, settings).
    pub pnp: Option<PnpSummary>,
}

impl fmt::Display for OdomEval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let source = match (&self.pnp, &self.checkpoint) {
            (None, Some(c)) => format!("PoseNet of {}", c.display()),
            (None, None) => "PoseNet".to_string(),
            (Some(p), c) => format!(
                "{} (matches {}, depth {}{})",
                match p.method {
                    OdomMethod::Refined => "PoseNet refined by stereo PnP on static pixels",
                    OdomMethod::Direct => "PoseNet refined by direct photometric alignment",
                    _ => "stereo PnP",
                },
                match p.matches {
                    OdomMatches::Lk => "LK tracks",
                    OdomMatches::Flow => "total flow",
                    OdomMatches::GtFlow => "ground-truth flow",
                },
                p.depth_source,
                c.as_ref()
                    .map(|c| format!(", networks of {}", c.display()))
                    .unwrap_or_default()
            ),
        };
        writeln!(
            f,
            "eval odom: sequence {}, {} at {}x{}; trajectory written to {}",
            self.sequence,
            source,
            self.network_size[0],
            self.network_size[1],
            self.trajectory_file.display()
        )?;
        if let Some(p) = &self.pnp {
            writeln!(
                f,
                "stereo PnP: {} of {} pairs fitted; mean {:.0} matches, {:.0} with depth, {:.0} inliers, reprojection rmse {:.3} px",
                p.fitted,
                p.pairs,
                p.mean_matches,
                p.mean_correspondences,
                p.mean_inliers,
                p.mean_rmse_px
            )?;
            for b in &p.fallbacks {
                writeln!(
                    f,
                    "note: pair {}: fit failed ({}); used {}",
                    b.pair, b.reason, b.used
                )?;
            }
        }
        write!(f, "{}", self.score)
    }
}

/// PoseNet's `[R|T]_{k,k+1}` for every pair of consecutive left frames of `seq`, at `w × h`,
/// in batches of `batch` pairs.
pub fn predict_sequence_motion(
    sys: &mut ResidualFlowSystem,
    seq: &OdometrySequence,
    w: usize,
    h: usize,
    batch: usize,
) -> Result<Vec<Isometry3<f64>>, CliError> {
    let load = |i: usize| -> Result<ImageF32, CliError> {
        let img = ImageF32::load_png(seq.left_path(i)).map_err(data_err)?;
        Ok(to_network_size(&img, w, h))
    };
    let pairs = seq.frames.len().saturating_sub(1);
    let mut out = Vec::with_capacity(pairs);
    let mut prev = load(0)?;
    let mut start = 0;
    sys.posenet.eval();
    while start < pairs {
        let end = (start + batch.max(1)).min(pairs);
        let mut frames = vec![prev];
        for i in start + 1..=end {
            frames.push(load(i)?);
        }
        let refs: Vec<&ImageF32> = frames.iter().collect();
        let x_t = images_tensor(&refs[..refs.len() - 1]);
        let x_t1 = images_tensor(&refs[1..]);
        let pose = no_grad(|| sys.posenet.forward(&Tensor::cat(&[&x_t, &x_t1], 1)));
        let v = pose.to_f64_vec();
        for (k, p) in v.chunks(6).enumerate() {
            if p.len() != 6 || p.iter().any(|x| !x.is_finite()) {
                return Err(failed(format!(
                    "PoseNet gave a non-finite pose {p:?} for frames {} → {}",
                    start + k,
                    start + k + 1
                )));
            }
            out.push(pose_vec_to_isometry(&[p[0], p[1], p[2], p[3], p[4], p[5]]));
        }
        prev = frames.pop().expect("at least two frames");
        start = end;
    }
    Ok(out)
}

/// `resflow eval odom`: estimates the camera motion of every pair of consecutive frames of
/// sequence `--seq` of `--data` by `--method` (the run's PoseNet; classical stereo PnP, see
/// [`odom_pnp`]; or PoseNet refined by stereo PnP on the static pixels), chains it into a
/// trajectory written to `--out/SS.txt` (default `RUN/eval/odom/SS.txt`) and scores it against
/// `poses/SS.txt` (see [`score_trajectories`] and the module doc for the anchoring).
pub fn eval_odom(a: &EvalOdomArgs) -> Result<OdomEval, CliError> {
    let pnp_only = a.matches != OdomMatches::Lk || a.gt_depth;
    if a.method == OdomMethod::Posenet && pnp_only {
        return Err(CliError::Usage(
            "--matches and --gt-depth apply to --method stereo-pnp or refined".into(),
        ));
    }
    let needs_run = match a.method {
        OdomMethod::StereoPnp => !a.gt_depth || a.matches == OdomMatches::Flow,
        _ => true,
    };
    if needs_run && a.run.is_none() {
        return Err(CliError::Usage(format!(
            "--run is needed for --method {} (only `--method stereo-pnp --gt-depth` with \
             --matches lk or gt-flow runs without networks)",
            match a.method {
                OdomMethod::Posenet => "posenet",
                OdomMethod::StereoPnp => "stereo-pnp without --gt-depth or with --matches flow",
                OdomMethod::Refined => "refined",
                OdomMethod::Direct => "direct",
            }
        )));
    }
    let seq = OdometrySequence::open(&a.data, &a.seq).map_err(data_err)?;
    let gt_path = a.data.join("poses").join(format!("{}.txt", a.seq));
    if seq.poses.is_none() {
        return Err(failed(format!(
            "{}: missing (ground-truth poses are needed to evaluate)",
            gt_path.display()
        )));
    }
    let (gt, _) = read_trajectory(&gt_path)?;
    if gt.len() < 2 {
        return Err(failed(format!(
            "{}: {} frame(s), odometry needs at least 2",
            seq.dir.display(),
            gt.len()
        )));
    }
    let out_dir = match (&a.out, &a.run) {
        (Some(o), _) => o.clone(),
        (None, Some(r)) => r.join("eval").join("odom"),
        (None, None) => {
            return Err(CliError::Usage(
                "--out is needed without --run (where to write SS.txt)".into(),
            ));
        }
    };
    let mut loaded = match &a.run {
        Some(run) => Some(load_trained_phase(run, a.phase).map_err(run_err)?),
        None => None,
    };
    let (rel, size, pnp) = match (a.method, loaded.as_mut()) {
        (OdomMethod::Posenet, Some((cfg, sys, _))) => (
            predict_sequence_motion(sys, &seq, cfg.width, cfg.height, cfg.batch_size)?,
            [cfg.width, cfg.height],
            None,
        ),
        (_, Some((cfg, sys, _))) => {
            let size = (cfg.width, cfg.height);
            let nets = odom_pnp::Networks { cfg, sys };
            let (rel, summary) = odom_pnp::pnp_sequence_motion(a, &seq, Some(nets), size)?;
            // `direct` fits no PnP: no PnP summary to print
            (
                rel,
                [size.0, size.1],
                (a.method != OdomMethod::Direct).then_some(summary),
            )
        }
        (_, None) => {
            let img = ImageF32::load_png(seq.left_path(0)).map_err(data_err)?;
            let size = (img.width, img.height);
            let (rel, summary) = odom_pnp::pnp_sequence_motion(a, &seq, None, size)?;
            (rel, [size.0, size.1], Some(summary))
        }
    };
    let g0 = gt[0];
    let pred: Vec<Isometry3<f64>> = chain_relative_poses(&rel).iter().map(|g| g0 * g).collect();
    let trajectory_file = out_dir.join(format!("{}.txt", a.seq));
    let matrices: Vec<Matrix4<f64>> = pred.iter().map(|g| g.to_homogeneous()).collect();
    write_poses(&trajectory_file, &matrices).map_err(data_err)?;
    let score = score_trajectories(&gt, &pred)?;
    Ok(OdomEval {
        sequence: a.seq.clone(),
        method: a.method,
        run: a.run.clone(),
        checkpoint: loaded.map(|(_, _, c)| c),
        network_size: size,
        trajectory_file,
        score,
        pnp,
    })
}

// ---------------------------------------------------------------------------------------------
// eval motion
// ---------------------------------------------------------------------------------------------

/// One moving car of one image: its true motion and the two estimates.
#[derive(Clone, Debug, Serialize)]
pub struct ObjectMotionScore {
    /// Instance id in `obj_map`.
    pub id: u32,
    /// How it moves (`Ahead`, `Oncoming`, `Crossing`, `Turning`).
    pub kind: String,
    /// Whether it rotates (its surface points move differently from its centre).
    pub turning: bool,
    /// Its pixels in `obj_map` at the data resolution.
    pub pixels: usize,
    /// The true motion of its centre, metres per frame, camera-t coordinates.
    pub truth_m_per_frame: [f64; 3],
    /// The true speed, m/s.
    pub truth_speed_m_s: f64,
    /// From the predicted depths, total flow and camera motion.
    pub predicted: Option<MotionEstimate>,
    /// Its error against the truth.
    pub predicted_error: Option<MotionError>,
    /// From ground-truth depth, flow and camera motion.
    pub ground_truth_inputs: Option<MotionEstimate>,
    /// Its error against the truth.
    pub ground_truth_inputs_error: Option<MotionError>,
}

/// The per-image part of `eval motion`.
#[derive(Clone, Debug, Serialize)]
pub struct MotionImageReport {
    /// Pair index.
    pub index: usize,
    /// The moving cars of the motion file.
    pub objects: Vec<ObjectMotionScore>,
    /// Segmentation of the predicted residual flow against `obj_map` (network resolution).
    pub segmentation: PrecisionRecall,
    /// The 3D motion of each segmented region (ids as in the written segmentation).
    pub segmented_instances: Vec<InstanceMotion>,
}

/// Speed and direction errors over objects.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MotionSummary {
    /// Moving objects in the motion files.
    pub objects: usize,
    /// Objects that got an estimate (enough valid motion vectors).
    pub estimated: usize,
    /// Mean speed error over estimated objects, %.
    pub mean_speed_error_percent: Option<f64>,
    /// Median speed error, %.
    pub median_speed_error_percent: Option<f64>,
    /// Mean direction error over estimated objects with a non-zero estimate, degrees.
    pub mean_direction_error_deg: Option<f64>,
    /// Median direction error, degrees.
    pub median_direction_error_deg: Option<f64>,
    /// The same four numbers over non-turning objects only:
    /// `[mean speed %, median speed %, mean direction °, median direction °]`.
    pub non_turning: [Option<f64>; 4],
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let m = s.len() / 2;
    Some(if s.len() % 2 == 1 {
        s[m]
    } else {
        0.5 * (s[m - 1] + s[m])
    })
}

impl MotionSummary {
    fn of<'a>(
        objects: impl Iterator<Item = (&'a ObjectMotionScore, Option<&'a MotionError>)> + Clone,
    ) -> Self {
        let collect = |non_turning_only: bool| {
            let mut speed = Vec::new();
            let mut dir = Vec::new();
            for (o, e) in objects.clone() {
                if non_turning_only && o.turning {
                    continue;
                }
                if let Some(e) = e {
                    speed.push(e.speed_error_percent);
                    if let Some(d) = e.direction_error_deg {
                        dir.push(d);
                    }
                }
            }
            (speed, dir)
        };
        let (speed, dir) = collect(false);
        let (s2, d2) = collect(true);
        MotionSummary {
            objects: objects.clone().count(),
            estimated: speed.len(),
            mean_speed_error_percent: mean(&speed),
            median_speed_error_percent: median(&speed),
            mean_direction_error_deg: mean(&dir),
            median_direction_error_deg: median(&dir),
            non_turning: [mean(&s2), median(&s2), mean(&d2), median(&d2)],
        }
    }
}

/// Segmentation scores summed over images.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SegmentationSummary {
    /// Σ true-positive pixels (predicted moving, object in `obj_map`).
    pub true_positives: u64,
    /// Σ false-positive pixels.
    pub false_positives: u64,
    /// Σ false-negative pixels.
    pub false_negatives: u64,
    /// Pixel precision TP / (TP + FP).
    pub pixel_precision: Option<f64>,
    /// Pixel recall TP / (TP + FN).
    pub pixel_recall: Option<f64>,
    /// Σ predicted instances.
    pub predicted_instances: usize,
    /// Σ ground-truth instances.
    pub ground_truth_instances: usize,
    /// Σ matches with IoU ≥ 0.5.
    pub matched_instances: usize,
    /// matched / predicted.
    pub instance_precision: Option<f64>,
    /// matched / ground truth.
    pub instance_recall: Option<f64>,
}

impl SegmentationSummary {
    fn add(&mut self, pr: &PrecisionRecall) {
        self.true_positives += pr.pixel.true_positives;
        self.false_positives += pr.pixel.false_positives;
        self.false_negatives += pr.pixel.false_negatives;
        self.predicted_instances += pr.instance.predicted;
        self.ground_truth_instances += pr.instance.ground_truth;
        self.matched_instances += pr.instance.matched;
        let ratio = |a: u64, b: u64| (b > 0).then(|| a as f64 / b as f64);
        let tp = self.true_positives;
        self.pixel_precision = ratio(tp, tp + self.false_positives);
        self.pixel_recall = ratio(tp, tp + self.false_negatives);
        self.instance_precision = ratio(
            self.matched_instances as u64,
            self.predicted_instances as u64,
        );
        self.instance_recall = ratio(
            self.matched_instances as u64,
            self.ground_truth_instances as u64,
        );
    }
}

/// The result of `eval motion`.
#[derive(Clone, Debug, Serialize)]
pub struct MotionEval {
    /// The KITTI-2015-layout split folder.
    pub data: PathBuf,
    /// Checkpoint of the networks.
    pub checkpoint: PathBuf,
    /// Network input size `[width, height]` (where the predicted path is evaluated).
    pub network_size: [usize; 2],
    /// Where the predicted depth comes from.
    pub depth_source: String,
    /// Images evaluated.
    pub images: usize,
    /// Errors of the motion from the predictions.
    pub predicted: MotionSummary,
    /// Errors of the motion from ground-truth depth, flow and camera motion.
    pub ground_truth_inputs: MotionSummary,
    /// Residual-flow segmentation against `obj_map`.
    pub segmentation: SegmentationSummary,
    /// Per image.
    pub per_image: Vec<MotionImageReport>,
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_string(), |x| format!("{x:.digits$}"))
}

impl fmt::Display for MotionEval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "eval motion: {} images of {}, networks of {} at {}x{}, depth from the {}",
            self.images,
            self.data.display(),
            self.checkpoint.display(),
            self.network_size[0],
            self.network_size[1],
            self.depth_source
        )?;
        writeln!(
            f,
            "{:<22} {:>7} {:>9} | {:>21} | {:>21} | {:>21}",
            "3D motion of objects",
            "objects",
            "estimated",
            "speed err % mean/med",
            "dir err ° mean/med",
            "non-turning spd/dir"
        )?;
        for (name, s) in [
            ("predicted", &self.predicted),
            ("ground-truth inputs", &self.ground_truth_inputs),
        ] {
            writeln!(
                f,
                "{:<22} {:>7} {:>9} | {:>10} {:>10} | {:>10} {:>10} | {:>10} {:>10}",
                name,
                s.objects,
                s.estimated,
                fmt_opt(s.mean_speed_error_percent, 2),
                fmt_opt(s.median_speed_error_percent, 2),
                fmt_opt(s.mean_direction_error_deg, 2),
                fmt_opt(s.median_direction_error_deg, 2),
                fmt_opt(s.non_turning[0], 2),
                fmt_opt(s.non_turning[2], 2),
            )?;
        }
        let s = &self.segmentation;
        write!(
            f,
            "segmentation of the residual flow: pixels precision {} recall {}; instances (IoU ≥ 0.5) \
             {} predicted, {} true, {} matched: precision {} recall {}",
            fmt_opt(s.pixel_precision, 3),
            fmt_opt(s.pixel_recall, 3),
            s.predicted_instances,
            s.ground_truth_instances,
            s.matched_instances,
            fmt_opt(s.instance_precision, 3),
            fmt_opt(s.instance_recall, 3)
        )
    }
}

/// Object ids of `map` resized to `w × h` by nearest neighbour (pixel-centre rule).
pub fn resize_ids_nearest(map: &ObjMap, w: usize, h: usize) -> Vec<u32> {
    let src = |dst: usize, n_dst: usize, n_src: usize| -> usize {
        let x = ((dst as f64 + 0.5) * n_src as f64 / n_dst as f64 - 0.5).round();
        (x.max(0.0) as usize).min(n_src - 1)
    };
    let mut out = vec![0u32; w * h];
    for y in 0..h {
        let sy = src(y, h, map.height);
        for x in 0..w {
            out[y * w + x] = u32::from(map.ids[sy * map.width + src(x, w, map.width)]);
        }
    }
    out
}

/// The 3D motion of every `obj_map` instance of a KITTI-2015 sample from ground truth:
/// D_t from `disp_occ_0`, the t+1 depth of each pixel's point from `disp_occ_1`, the flow
/// `flow_occ` and the camera motion `pose` = [R|T]_{t,t+1}:
/// M(p) = [R|T]⁻¹·Ω(D¹(p), p + F(p)) − Ω(D_t(p), p), one RANSAC motion per instance (as
/// [`instance_motions`]). Pixels where any of the three maps is invalid give no vector.
pub fn ground_truth_instance_motions(
    sample: &SceneFlowSample,
    pose: &Isometry3<f64>,
    config: &MotionConfig,
) -> Result<Vec<InstanceMotion>, CliError> {
    let need = |what: &str| {
        failed(format!(
            "pair {:06}: no `{what}/` ground truth",
            sample.index
        ))
    };
    let d0 = sample
        .disp_occ_0
        .as_ref()
        .ok_or_else(|| need("disp_occ_0"))?;
    let d1 = sample
        .disp_occ_1
        .as_ref()
        .ok_or_else(|| need("disp_occ_1"))?;
    let flow = sample.flow_occ.as_ref().ok_or_else(|| need("flow_occ"))?;
    let obj = sample.obj_map.as_ref().ok_or_else(|| need("obj_map"))?;
    let k_inv = sample
        .calib
        .k()
        .try_inverse()
        .ok_or_else(|| failed("singular intrinsics"))?;
    let fb = sample.calib.fx * sample.calib.baseline;
    let inverse = pose.inverse();
    let w = obj.width;
    let mut groups: BTreeMap<u32, (usize, Vec<Vector3<f64>>)> = BTreeMap::new();
    for (i, &id) in obj.ids.iter().enumerate().filter(|(_, id)| **id > 0) {
        let entry = groups.entry(u32::from(id)).or_default();
        entry.0 += 1;
        let ok =
            d0.valid[i] && d1.valid[i] && flow.valid[i] && d0.disp[i] > 0.0 && d1.disp[i] > 0.0;
        if !ok {
            continue;
        }
        let (x, y) = ((i % w) as f64, (i / w) as f64);
        let z0 = fb / f64::from(d0.disp[i]);
        let z1 = fb / f64::from(d1.disp[i]);
        let (xh, yh) = (x + f64::from(flow.u[i]), y + f64::from(flow.v[i]));
        let x_t = z0 * (k_inv * Vector3::new(x, y, 1.0));
        let x_t1 = z1 * (k_inv * Vector3::new(xh, yh, 1.0));
        entry
            .1
            .push(inverse.transform_point(&Point3::from(x_t1)).coords - x_t);
    }
    groups
        .into_iter()
        .map(|(id, (pixels, vectors))| {
            crate::eval::motion::estimate_instance(id, pixels, &vectors, config)
                .map_err(|e| failed(format!("pair {:06}, object {id}: {e}", sample.index)))
        })
        .collect()
}

fn isometry_of_rows(m: &[[f64; 4]; 4], what: &Path) -> Result<Isometry3<f64>, CliError> {
    let mat = Matrix4::from_fn(|r, c| m[r][c]);
    isometry_from_matrix(&mat).map_err(|e| eval_err(what, e))
}

fn score_objects(
    motion: &MotionFile,
    obj: &ObjMap,
    predicted: &[InstanceMotion],
    from_gt: &[InstanceMotion],
) -> Vec<ObjectMotionScore> {
    let find = |list: &[InstanceMotion], id: u32| {
        list.iter().find(|m| m.id == id).and_then(|m| m.estimate)
    };
    motion
        .objects
        .iter()
        .map(|o| {
            let id = u32::from(o.id);
            let truth = Vector3::from(o.centre_motion);
            let err = |e: &Option<MotionEstimate>| {
                e.as_ref()
                    .and_then(|e| motion_error(&Vector3::from(e.motion_m_per_frame), &truth).ok())
            };
            let predicted = find(predicted, id);
            let ground_truth_inputs = find(from_gt, id);
            ObjectMotionScore {
                id,
                kind: format!("{:?}", o.kind),
                turning: o.rotation_angle.abs() > 1e-9,
                pixels: obj.ids.iter().filter(|&&i| i == o.id).count(),
                truth_m_per_frame: o.centre_motion,
                truth_speed_m_s: truth.norm() / motion.frame_interval_s,
                predicted_error: err(&predicted),
                predicted,
                ground_truth_inputs_error: err(&ground_truth_inputs),
                ground_truth_inputs,
            }
        })
        .collect()
}

/// `resflow eval motion`: on a KITTI-2015-layout folder written by the generator (with
/// `training/motion/NNNNNN.json`), the 3D motion of every moving car from the run's predictions
/// and from ground truth, against the true motion; and the residual-flow segmentation against
/// `obj_map`. With `--out DIR`: `DIR/NNNNNN.json` (the per-image report) and
/// `DIR/segmentation/NNNNNN_10.png` (instance labels, obj_map format, network resolution).
///
/// With `--gt-depth` (or a run trained on true depth) the depth at t and t+1 is the ground
/// truth: the remaining error is the flow's and the camera motion's.
pub fn eval_motion(m: &EvalMotionArgs) -> Result<MotionEval, CliError> {
    let a = &m.eval;
    let ds = SceneFlowDataset::open(&a.data).map_err(data_err)?;
    let motion_dir = ds.dir.join("motion");
    if !motion_dir.is_dir() {
        return Err(failed(format!(
            "{}: missing (`eval motion` needs generator output with the true object motion)",
            motion_dir.display()
        )));
    }
    let (cfg, mut sys, checkpoint) = load_trained_phase(&a.run, a.phase).map_err(run_err)?;
    let use_gt_depth = cfg.use_gt_depth || m.gt_depth;
    let depth_source = if cfg.use_gt_depth {
        "ground truth (disp_occ_0, and disp_occ_1 as D_t+1), as the run was trained".to_string()
    } else if m.gt_depth {
        "ground truth (disp_occ_0, and disp_occ_1 as D_t+1), --gt-depth".to_string()
    } else {
        "stereo network".to_string()
    };
    let settings = inference_settings(&cfg);
    let (w, h) = (cfg.width, cfg.height);
    let mut per_image = Vec::with_capacity(ds.indices.len());
    let mut segmentation = SegmentationSummary::default();
    for &index in &ds.indices {
        let motion_path = motion_dir.join(format!("{index:06}.json"));
        let motion = read_motion_json(&motion_path).map_err(data_err)?;
        let sample = ds.load_sample(index).map_err(data_err)?;
        let obj = sample.obj_map.as_ref().ok_or_else(|| {
            failed(format!(
                "{}: missing (instance masks come from obj_map)",
                ds.gt_path("obj_map", index).display()
            ))
        })?;
        let config = MotionConfig {
            frame_interval_s: motion.frame_interval_s,
            ..MotionConfig::default()
        };
        let gt_disp = if use_gt_depth {
            let need = |what: &str| {
                failed(format!(
                    "{}: missing (ground-truth depth was asked for)",
                    ds.gt_path(what, index).display()
                ))
            };
            Some((
                sample
                    .disp_occ_0
                    .as_ref()
                    .ok_or_else(|| need("disp_occ_0"))?,
                sample
                    .disp_occ_1
                    .as_ref()
                    .ok_or_else(|| need("disp_occ_1"))?,
            ))
        } else {
            None
        };
        let out = run_pair(
            &mut sys,
            &sample.images,
            &sample.calib,
            (w, h),
            &settings,
            gt_disp,
        )?;
        let ids = resize_ids_nearest(obj, w, h);
        let image_path = ds.image_path(index, 2, 10);
        let predicted =
            instance_motions(&out.scene(), &ids, &config).map_err(|e| eval_err(&image_path, e))?;
        let gt_pose = isometry_of_rows(&motion.pose_t_to_t1, &motion_path)?;
        let from_gt = ground_truth_instance_motions(&sample, &gt_pose, &config)?;
        let residual = FlowView::dense(w, h, &out.residual[0], &out.residual[1]);
        let seg = segment_residual_flow(
            &residual,
            &out.depth_t,
            &out.calib.k(),
            &SegmentConfig::default(),
        )
        .map_err(|e| eval_err(&image_path, e))?;
        let pr = precision_recall(&seg.labels, &ids, w, h, None, 0.5)
            .map_err(|e| eval_err(&image_path, e))?;
        segmentation.add(&pr);
        let segmented_instances = instance_motions(&out.scene(), &seg.labels, &config)
            .map_err(|e| eval_err(&image_path, e))?;
        let report = MotionImageReport {
            index,
            objects: score_objects(&motion, obj, &predicted, &from_gt),
            segmentation: pr,
            segmented_instances,
        };
        if let Some(dir) = &a.out {
            write_json_atomic(&dir.join(format!("{index:06}.json")), &report)?;
            write_labels_png(
                &dir.join("segmentation").join(format!("{index:06}_10.png")),
                &seg.labels,
                w,
                h,
            )?;
        }
        per_image.push(report);
    }
    let objects = || per_image.iter().flat_map(|r| r.objects.iter());
    Ok(MotionEval {
        data: ds.dir.clone(),
        checkpoint,
        network_size: [w, h],
        depth_source,
        images: per_image.len(),
        predicted: MotionSummary::of(objects().map(|o| (o, o.predicted_error.as_ref()))),
        ground_truth_inputs: MotionSummary::of(
            objects().map(|o| (o, o.ground_truth_inputs_error.as_ref())),
        ),
        segmentation,
        per_image,
    })
}

fn write_labels_png(path: &Path, labels: &[u32], w: usize, h: usize) -> Result<(), CliError> {
    let map = ObjMap {
        width: w,
        height: h,
        ids: labels
            .iter()
            .map(|&l| l.min(u32::from(u16::MAX)) as u16)
            .collect(),
    };
    write_obj_map_png(path, &map).map_err(data_err)
}

// ---------------------------------------------------------------------------------------------
// infer
// ---------------------------------------------------------------------------------------------

/// Reads a calibration file of either KITTI kind, recognised by its keys: `P_rect_02` (a raw or
/// scene-flow `calib_cam_to_cam` file) or `P2` (an odometry `calib.txt`).
pub fn read_calib_any(path: &Path) -> Result<Calib, CliError> {
    let kv = KeyValueFile::read(path).map_err(data_err)?;
    if kv.contains("P_rect_02") {
        read_cam_to_cam(path).map_err(data_err)
    } else if kv.contains("P2") {
        read_odometry_calib(path).map_err(data_err)
    } else {
        Err(failed(format!(
            "{}: not a KITTI calibration file: neither `P_rect_02` (calib_cam_to_cam) nor `P2` \
             (odometry calib.txt) is there",
            path.display()
        )))
    }
}

/// The camera motion written by `infer` (`camera_motion.json`).
#[derive(Clone, Debug, Serialize)]
pub struct CameraMotionJson {
    /// What the numbers mean.
    pub convention: String,
    /// PoseNet's `[tx, ty, tz, rx, ry, rz]` (metres, radians; R = Rx·Ry·Rz).
    pub pose_vec: [f64; 6],
    /// `[R|T]_{t,t+1}` as a 4×4 matrix (rows): camera-t points to camera-(t+1) points.
    pub matrix_t_to_t1: [[f64; 4]; 4],
    /// Its inverse: the pose of camera t+1 in camera-t coordinates.
    pub camera_t1_in_t: [[f64; 4]; 4],
    /// Distance the camera moved, metres.
    pub translation_m: f64,
    /// Angle it turned, degrees.
    pub rotation_deg: f64,
    /// Camera speed, m/s.
    pub speed_m_s: f64,
}

/// One moving region found by `infer` (`motion.json`).
#[derive(Clone, Debug, Serialize)]
pub struct InferInstance {
    /// Label in `segmentation.png`.
    pub id: u32,
    /// Pixels of the region (network resolution).
    pub pixels: usize,
    /// Bounding box `[x_min, y_min, x_max, y_max]` at the input resolution.
    pub bbox: [usize; 4],
    /// Motion vectors RANSAC saw, and its inliers.
    pub vectors: usize,
    /// RANSAC inliers.
    pub inliers: usize,
    /// The motion (metres per frame, velocity, speed in m/s, direction); `None` with too few
    /// valid vectors.
    pub motion: Option<MotionEstimate>,
}

/// `motion.json` of `infer`.
#[derive(Clone, Debug, Serialize)]
pub struct InferMotionJson {
    /// What the numbers mean.
    pub convention: String,
    /// Δt, seconds.
    pub frame_interval_s: f64,
    /// Network size `[width, height]` at which the regions were segmented.
    pub network_size: [usize; 2],
    /// Where the depth came from.
    pub depth_source: String,
    /// The segmentation rule's settings.
    pub segmentation: SegmentConfig,
    /// The moving regions.
    pub instances: Vec<InferInstance>,
}

/// What `infer` wrote.
#[derive(Clone, Debug, Serialize)]
pub struct InferReport {
    /// Output folder.
    pub out: PathBuf,
    /// Every file written.
    pub files: Vec<PathBuf>,
    /// The camera motion.
    pub camera: CameraMotionJson,
    /// The moving regions.
    pub motion: InferMotionJson,
}

impl fmt::Display for InferReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.camera;
        writeln!(
            f,
            "infer: {} files in {}",
            self.files.len(),
            self.out.display()
        )?;
        writeln!(
            f,
            "camera: moved {:.3} m ({:.2} m/s), turned {:.3}°; pose [{:.4}, {:.4}, {:.4}, {:.5}, {:.5}, {:.5}]",
            c.translation_m,
            c.speed_m_s,
            c.rotation_deg,
            c.pose_vec[0],
            c.pose_vec[1],
            c.pose_vec[2],
            c.pose_vec[3],
            c.pose_vec[4],
            c.pose_vec[5]
        )?;
        if self.motion.instances.is_empty() {
            return write!(f, "no moving region found in the residual flow");
        }
        for i in &self.motion.instances {
            match &i.motion {
                Some(m) => writeln!(
                    f,
                    "region {}: {} px, {:.2} m/s, m = [{:.3}, {:.3}, {:.3}] m/frame{}",
                    i.id,
                    i.pixels,
                    m.speed_m_s,
                    m.motion_m_per_frame[0],
                    m.motion_m_per_frame[1],
                    m.motion_m_per_frame[2],
                    m.direction
                        .map(|d| format!(", heading {:.1}°", d.heading_deg))
                        .unwrap_or_default()
                )?,
                None => writeln!(f, "region {}: {} px, too few valid vectors", i.id, i.pixels)?,
            }
        }
        Ok(())
    }
}

fn rows4(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut r = [[0.0; 4]; 4];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    r
}

const INSTANCE_COLOURS: [[f32; 3]; 6] = [
    [1.0, 0.2, 0.2],
    [0.2, 0.6, 1.0],
    [1.0, 0.85, 0.1],
    [0.2, 1.0, 0.4],
    [1.0, 0.3, 1.0],
    [0.1, 1.0, 1.0],
];

/// Draws the segment (x0, y0)–(x1, y1) (pixel centres at integer coordinates) into `img`: the
/// segment is clipped to the image (Liang–Barsky) and sampled once per pixel step along its
/// longer axis (a DDA), each sample rounded to the nearest pixel.
pub fn draw_line(img: &mut ImageF32, x0: f64, y0: f64, x1: f64, y1: f64, colour: [f32; 3]) {
    if img.width == 0 || img.height == 0 || ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
        return;
    }
    let (dx, dy) = (x1 - x0, y1 - y0);
    let (lo_x, hi_x) = (-0.5, img.width as f64 - 0.5);
    let (lo_y, hi_y) = (-0.5, img.height as f64 - 0.5);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, x0 - lo_x),
        (dx, hi_x - x0),
        (-dy, y0 - lo_y),
        (dy, hi_y - y0),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    if t0 > t1 {
        return;
    }
    let (ax, ay) = (x0 + t0 * dx, y0 + t0 * dy);
    let (bx, by) = (x0 + t1 * dx, y0 + t1 * dy);
    let steps = (bx - ax).abs().max((by - ay).abs()).ceil().max(1.0) as usize;
    for k in 0..=steps {
        let t = k as f64 / steps as f64;
        let x = (ax + t * (bx - ax)).round();
        let y = (ay + t * (by - ay)).round();
        if x >= 0.0 && y >= 0.0 && (x as usize) < img.width && (y as usize) < img.height {
            img.set_pixel(x as usize, y as usize, colour);
        }
    }
}

/// Draws an arrow from `from` to `to`: the shaft and two head strokes of length `head` pixels at
/// ±30° from the shaft; a shaft shorter than a pixel is drawn as a small cross.
pub fn draw_arrow(
    img: &mut ImageF32,
    from: (f64, f64),
    to: (f64, f64),
    head: f64,
    colour: [f32; 3],
) {
    let (dx, dy) = (to.0 - from.0, to.1 - from.1);
    let len = dx.hypot(dy);
    if len.is_nan() || len < 1.0 {
        draw_line(img, from.0 - 1.0, from.1, from.0 + 1.0, from.1, colour);
        draw_line(img, from.0, from.1 - 1.0, from.0, from.1 + 1.0, colour);
        return;
    }
    draw_line(img, from.0, from.1, to.0, to.1, colour);
    let (ux, uy) = (dx / len, dy / len);
    let head = head.min(0.5 * len).max(1.0);
    for angle in [30f64.to_radians(), -30f64.to_radians()] {
        let (s, c) = angle.sin_cos();
        let (bx, by) = (-(c * ux - s * uy), -(s * ux + c * uy));
        draw_line(img, to.0, to.1, to.0 + head * bx, to.1 + head * by, colour);
    }
}

/// Nearest-neighbour resize of a label map.
fn resize_labels(labels: &[u32], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u32> {
    let map = ObjMap {
        width: w,
        height: h,
        ids: labels
            .iter()
            .map(|&l| l.min(u32::from(u16::MAX)) as u16)
            .collect(),
    };
    resize_ids_nearest(&map, nw, nh)
}

/// `resflow infer`: runs the trained system of `--run` on the four images and writes into
/// `--out`, at the input resolution:
/// - `disparity.png` (KITTI 16-bit disparity of the left image at t) and `disparity_color.png`;
/// - `flow_rigid.png`, `flow_residual.png`, `flow_total.png` (KITTI 16-bit flow PNGs) and their
///   `*_color.png` pictures (Middlebury colours, one common scale);
/// - `camera_motion.json` ([`CameraMotionJson`]);
/// - `segmentation.png` (the moving regions of the residual flow, obj_map format) and
///   `motion.json` ([`InferMotionJson`]: per region id, pixels, motion in m/frame, speed in m/s
///   from `--dt`, direction);
/// - `motion_arrows.png`: the left image with each region tinted and an arrow from its centre to
///   where its 3D motion over 0.5 s takes it, projected into the image.
pub fn infer_files(a: &InferArgs) -> Result<InferReport, CliError> {
    if !(a.dt > 0.0 && a.dt.is_finite()) {
        return Err(CliError::Usage(format!(
            "--dt must be a positive number of seconds, got {}",
            a.dt
        )));
    }
    let need = |p: &Option<PathBuf>, flag: &str| {
        p.clone()
            .ok_or_else(|| CliError::Usage(format!("infer: --{flag} is required (or --pairs DIR)")))
    };
    let left_t = need(&a.left_t, "left-t")?;
    let quad = StereoQuad::load([
        left_t.as_path(),
        need(&a.right_t, "right-t")?.as_path(),
        need(&a.left_t1, "left-t1")?.as_path(),
        need(&a.right_t1, "right-t1")?.as_path(),
    ])
    .map_err(data_err)?;
    let calib = read_calib_any(&need(&a.calib, "calib")?)?;
    let (cfg, mut sys, _checkpoint) = load_trained_phase(&a.run, a.phase).map_err(run_err)?;
    let depth_source = depth_source_note(&cfg);
    let (w, h) = (cfg.width, cfg.height);
    let (w0, h0) = quad.size();
    let out = run_pair(
        &mut sys,
        &quad,
        &calib,
        (w, h),
        &inference_settings(&cfg),
        None,
    )?;
    std::fs::create_dir_all(&a.out).map_err(|e| failed(format!("{}: {e}", a.out.display())))?;
    let mut files = Vec::new();
    let file = |name: &str| a.out.join(name);

    // Disparity.
    let disp = resize_disparity(
        &DispView::dense(w, h, &out.disp_t),
        w0,
        h0,
        ResizeMode::default(),
    )
    .map_err(|e| eval_err(&left_t, e))?;
    let disp_map = DispMap {
        width: w0,
        height: h0,
        disp: disp.disp.iter().map(|&d| d.max(0.0)).collect(),
        valid: vec![true; w0 * h0],
    };
    write_disp_png(file("disparity.png"), &disp_map).map_err(data_err)?;
    crate::vis::disparity_to_image(&disp_map, None)
        .save_png(file("disparity_color.png"))
        .map_err(data_err)?;
    files.extend([file("disparity.png"), file("disparity_color.png")]);

    // Flows, at the input resolution, coloured on one scale.
    let to_input = |f: &[Vec<f32>; 2]| -> Result<FlowMap, CliError> {
        let r = resize_flow(
            &FlowView::dense(w, h, &f[0], &f[1]),
            w0,
            h0,
            ResizeMode::default(),
        )
        .map_err(|e| eval_err(&left_t, e))?;
        Ok(FlowMap {
            width: w0,
            height: h0,
            u: r.u,
            v: r.v,
            valid: vec![true; w0 * h0],
        })
    };
    let flows = [
        ("rigid", to_input(&out.rigid)?),
        ("residual", to_input(&out.residual)?),
        ("total", to_input(&out.total)?),
    ];
    let max_mag = flows
        .iter()
        .flat_map(|(_, f)| f.u.iter().zip(&f.v).map(|(u, v)| u.hypot(*v)))
        .fold(0.0f32, f32::max);
    for (name, f) in &flows {
        let png = file(&format!("flow_{name}.png"));
        let colour = file(&format!("flow_{name}_color.png"));
        write_flow_png(&png, f).map_err(data_err)?;
        crate::vis::flow_to_image(f, Some(max_mag.max(1e-3)))
            .save_png(&colour)
            .map_err(data_err)?;
        files.extend([png, colour]);
    }

    // Camera motion.
    let cam = pose_vec_to_isometry(&out.pose_vec);
    let m = cam.to_homogeneous();
    let camera = CameraMotionJson {
        convention: "KITTI camera frame (x right, y down, z forward), metres. pose_vec = \
                     [tx, ty, tz, rx, ry, rz] of [R|T]_{t,t+1} with R = Rx*Ry*Rz; it maps \
                     camera-t points to camera-(t+1) points."
            .into(),
        pose_vec: out.pose_vec,
        matrix_t_to_t1: rows4(&m),
        camera_t1_in_t: rows4(&cam.inverse().to_homogeneous()),
        translation_m: cam.translation.vector.norm(),
        rotation_deg: cam.rotation.angle().to_degrees(),
        speed_m_s: cam.translation.vector.norm() / a.dt,
    };
    write_json_atomic(&file("camera_motion.json"), &camera)?;
    files.push(file("camera_motion.json"));

    // Moving regions and their 3D motion.
    let seg_config = SegmentConfig::default();
    let residual = FlowView::dense(w, h, &out.residual[0], &out.residual[1]);
    let seg = segment_residual_flow(&residual, &out.depth_t, &out.calib.k(), &seg_config)
        .map_err(|e| eval_err(&left_t, e))?;
    let config = MotionConfig {
        frame_interval_s: a.dt,
        ..MotionConfig::default()
    };
    let motions =
        instance_motions(&out.scene(), &seg.labels, &config).map_err(|e| eval_err(&left_t, e))?;
    let labels_in = resize_labels(&seg.labels, w, h, w0, h0);
    write_labels_png(&file("segmentation.png"), &labels_in, w0, h0)?;
    files.push(file("segmentation.png"));
    let (sx, sy) = (w0 as f64 / w as f64, h0 as f64 / h as f64);
    let to_in = |x: f64, y: f64| ((x + 0.5) * sx - 0.5, (y + 0.5) * sy - 0.5);
    let instances: Vec<InferInstance> = motions
        .iter()
        .map(|m| {
            let bbox = seg
                .instances
                .iter()
                .find(|s| s.id == m.id)
                .map(|s| {
                    let (x0, y0) = to_in(s.bbox[0] as f64, s.bbox[1] as f64);
                    let (x1, y1) = to_in(s.bbox[2] as f64, s.bbox[3] as f64);
                    let c = |v: f64, n: usize| (v.round().max(0.0) as usize).min(n - 1);
                    [c(x0, w0), c(y0, h0), c(x1, w0), c(y1, h0)]
                })
                .unwrap_or([0; 4]);
            InferInstance {
                id: m.id,
                pixels: m.pixels,
                bbox,
                vectors: m.vectors,
                inliers: m.inliers,
                motion: m.estimate,
            }
        })
        .collect();
    let motion = InferMotionJson {
        convention: "Motion of each region in camera-t coordinates (x right, y down, z forward): \
                     metres per frame, velocity and speed in m/s for frame_interval_s; heading \
                     atan2(x, z) (0 = forward, +90 = right), elevation upwards."
            .into(),
        frame_interval_s: a.dt,
        network_size: [w, h],
        depth_source,
        segmentation: seg_config,
        instances,
    };
    write_json_atomic(&file("motion.json"), &motion)?;
    files.push(file("motion.json"));

    // The arrow picture.
    let mut picture = quad.left_t.clone();
    let k_inv = out
        .calib
        .k()
        .try_inverse()
        .ok_or_else(|| failed("singular intrinsics"))?;
    let k = out.calib.k();
    for (n, m) in motions.iter().enumerate() {
        let colour = INSTANCE_COLOURS[n % INSTANCE_COLOURS.len()];
        let mask: Vec<bool> = labels_in.iter().map(|&l| l == m.id).collect();
        picture = crate::vis::overlay_mask(&picture, &mask, colour, 0.35);
        let Some(est) = m.estimate else { continue };
        // Centre of the region and its median depth at the network resolution.
        let (mut sx_, mut sy_, mut depths) = (0.0, 0.0, Vec::new());
        for (i, _) in seg.labels.iter().enumerate().filter(|(_, l)| **l == m.id) {
            sx_ += (i % w) as f64;
            sy_ += (i / w) as f64;
            if out.depth_t[i] > 0.0 && out.depth_t[i].is_finite() {
                depths.push(f64::from(out.depth_t[i]));
            }
        }
        let count = m.pixels.max(1) as f64;
        let (cx, cy) = (sx_ / count, sy_ / count);
        let Some(z) = median(&depths) else { continue };
        let x = z * (k_inv * Vector3::new(cx, cy, 1.0));
        let mut moved = x + Vector3::from(est.motion_m_per_frame) * (0.5 / a.dt);
        if moved.z < 0.1 * x.z {
            // Keep the end point in front of the camera: shorten along the motion.
            let s = (x.z - 0.1 * x.z) / (x.z - moved.z).max(1e-9);
            moved = x + (moved - x) * s;
        }
        let end = k * moved;
        let (ex, ey) = (end.x / end.z, end.y / end.z);
        let from = to_in(cx, cy);
        let to = to_in(ex, ey);
        draw_arrow(&mut picture, from, to, 4.0, colour);
    }
    picture
        .save_png(file("motion_arrows.png"))
        .map_err(data_err)?;
    files.push(file("motion_arrows.png"));

    Ok(InferReport {
        out: a.out.clone(),
        files,
        camera,
        motion,
    })
}
