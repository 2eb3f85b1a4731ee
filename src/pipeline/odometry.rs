//! `score odom` (a predicted KITTI poses file against the ground truth) and `eval odom` (the
//! camera motion of a sequence by PoseNet, stereo PnP, refined or direct poses, chained into a
//! trajectory and scored).

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix4};
use serde::Serialize;

use super::input::{images_tensor, to_network_size};
use super::odom_pnp::{self, PnpSummary};
use super::{PipelineError, Result, failed};
use crate::data::image::ImageF32;
use crate::data::kitti::{OdometrySequence, read_poses_with_lines, write_poses};
use crate::eval::odometry::isometry_from_matrix;
use crate::eval::{
    EvalError, KittiOdometryConfig, KittiOdometryMetrics, RelativePoseErrors, SnippetAte,
    SnippetAteConfig, TrajectoryAte, chain_relative_poses, kitti_odometry_metrics,
    relative_pose_errors, relative_poses, snippet_ate, trajectory_ate,
};
use crate::geometry::pose_vec_to_isometry;
use crate::models::system::ResidualFlowSystem;
use crate::nn::Module;
use crate::tensor::{Tensor, no_grad};
use crate::train::runner::load_trained_phase;

/// `eval odom --method`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OdomMethod {
    /// The run's PoseNet.
    Posenet,
    /// Classical stereo visual odometry (no PoseNet).
    StereoPnp,
    /// PoseNet's pose re-estimated from the static pixels.
    Refined,
    /// PoseNet's pose refined by direct photometric alignment with the depth at t.
    Direct,
}

/// `eval odom --matches`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum OdomMatches {
    /// Lucas–Kanade tracks.
    Lk,
    /// The trained system's total flow.
    Flow,
    /// The ground-truth flow of a generated sequence.
    GtFlow,
}

/// What `eval odom` runs on and how (the command line's `eval odom` options; see
/// `resflow eval odom --help` for each).
#[derive(Clone, Debug)]
pub struct OdomOptions {
    /// KITTI-odometry-layout root (the folder holding `sequences/` and `poses/`).
    pub data: PathBuf,
    /// Sequence id, e.g. 09.
    pub seq: String,
    /// Trained run folder (needed by every method except stereo PnP on ground-truth depth
    /// with LK or ground-truth-flow matches).
    pub run: Option<PathBuf>,
    /// Where to write SS.txt; default RUN/eval/odom.
    pub out: Option<PathBuf>,
    /// Which phase's best checkpoint; default the latest.
    pub phase: Option<u8>,
    /// How the frame-to-frame camera motion is estimated.
    pub method: OdomMethod,
    /// Pixel matches of stereo-pnp / refined.
    pub matches: OdomMatches,
    /// Ground-truth depth instead of the stereo network.
    pub gt_depth: bool,
    /// RANSAC inlier threshold, pixels.
    pub inlier_px: f64,
    /// `refined`: the static-pixel threshold on ‖F^res‖, pixels.
    pub static_residual_px: f64,
    /// `direct`: Gauss–Newton iterations per pyramid level (default from the run).
    pub refine_iterations: Option<usize>,
    /// `direct`: the depth limit in metres (default from the run; 0 = none).
    pub refine_max_depth: Option<f64>,
}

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
            "per-frame translation length, std over the frames: estimate {:.4} m, truth {:.4} m",
            r.predicted_speed_std_m, r.true_speed_std_m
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
pub fn read_trajectory(path: &Path) -> Result<(Vec<Isometry3<f64>>, Vec<usize>)> {
    let (poses, lines) = read_poses_with_lines(path)?;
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
pub fn score_odom_files(pred: &Path, gt: &Path) -> Result<OdomScore> {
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
        PipelineError::Usage(_) => e,
        other => failed(format!("{} vs {}: {other}", pred.display(), gt.display())),
    })
}

/// The odometry table of two camera-to-world trajectories of equal length (at least 2 poses):
/// snippet ATE on the relative poses T_k = G_{k+1}⁻¹·G_k, ATE after SE3 and Sim3 alignment,
/// relative pose error, and the KITTI segment metric if the ground-truth path exceeds 100 m.
pub fn score_trajectories(gt: &[Isometry3<f64>], pred: &[Isometry3<f64>]) -> Result<OdomScore> {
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
    let (gt_rel, pred_rel) = (relative_poses(gt), relative_poses(pred));
    let mut notes = Vec::new();
    let snippet = SnippetAteConfig::default();
    let snippet_ate = if gt.len() >= snippet.snippet_len {
        Some(snippet_ate(&gt_rel, &pred_rel, &snippet)?)
    } else {
        notes.push(format!(
            "snippet ATE needs at least {} frames",
            snippet.snippet_len
        ));
        None
    };
    let ate_se3 = trajectory_ate(gt, pred, crate::eval::Alignment::Se3)?;
    let ate_sim3 = match trajectory_ate(gt, pred, crate::eval::Alignment::Sim3) {
        Ok(a) => Some(a),
        Err(EvalError::Invalid { what, reason }) => {
            notes.push(format!("Sim3 alignment undefined: {what}: {reason}"));
            None
        }
        Err(e) => return Err(e.into()),
    };
    let relative_pose_error = relative_pose_errors(&gt_rel, &pred_rel)?;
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
            Err(e) => return Err(e.into()),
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
) -> Result<Vec<Isometry3<f64>>> {
    let load = |i: usize| -> Result<ImageF32> {
        let img = ImageF32::load_png(seq.left_path(i))?;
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
pub fn eval_odom(a: &OdomOptions) -> Result<OdomEval> {
    let pnp_only = a.matches != OdomMatches::Lk || a.gt_depth;
    if a.method == OdomMethod::Posenet && pnp_only {
        return Err(PipelineError::Usage(
            "--matches and --gt-depth apply to --method stereo-pnp or refined".into(),
        ));
    }
    let needs_run = match a.method {
        OdomMethod::StereoPnp => !a.gt_depth || a.matches == OdomMatches::Flow,
        _ => true,
    };
    if needs_run && a.run.is_none() {
        return Err(PipelineError::Usage(format!(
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
    let seq = OdometrySequence::open(&a.data, &a.seq)?;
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
            return Err(PipelineError::Usage(
                "--out is needed without --run (where to write SS.txt)".into(),
            ));
        }
    };
    let mut loaded = match &a.run {
        Some(run) => Some(load_trained_phase(run, a.phase)?),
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
            let img = ImageF32::load_png(seq.left_path(0))?;
            let size = (img.width, img.height);
            let (rel, summary) = odom_pnp::pnp_sequence_motion(a, &seq, None, size)?;
            (rel, [size.0, size.1], Some(summary))
        }
    };
    let g0 = gt[0];
    let pred: Vec<Isometry3<f64>> = chain_relative_poses(&rel).iter().map(|g| g0 * g).collect();
    let trajectory_file = out_dir.join(format!("{}.txt", a.seq));
    let matrices: Vec<Matrix4<f64>> = pred.iter().map(|g| g.to_homogeneous()).collect();
    write_poses(&trajectory_file, &matrices)?;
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
