//! The command line of `resflow`, as clap derive structs. Every option is documented here and
//! shows in `--help`.

use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

/// Learning residual flow as dynamic motion from stereo videos (Lee et al., IROS 2019), on a CPU.
#[derive(Parser, Debug)]
#[command(name = "resflow", version, about, long_about = None)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// Generate KITTI-layout synthetic stereo videos with exact ground truth.
    Synth(SynthArgs),
    /// Pre-train the stereo network (PSMNet) on data with ground-truth disparity.
    TrainStereo(TrainStereoArgs),
    /// Train PoseNet and ResFlowNet without labels, in the paper's phases.
    Train(TrainArgs),
    /// Evaluate a trained run on a dataset, KITTI-style.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Score KITTI-format predictions made by anything (like the KITTI devkit).
    #[command(subcommand)]
    Score(ScoreCommand),
    /// Run a trained system on a pair of stereo frames (t, t+1), or on every pair of a folder.
    Infer(InferArgs),
    /// Time the standard workloads (same names as the PyTorch reference's bench.py).
    #[command(after_help = crate::train::bench::WORKLOADS_HELP)]
    Bench(BenchArgs),
    /// The main job: synthetic data → stereo → phases 1–3 → evaluation → a report folder.
    Demo(DemoArgs),
    /// Ask the objective: every term of the phase-2/3 losses, per scale and region, at
    /// F^res = 0 and at the oracle F_gt − F^rig, on generated pairs with exact ground truth
    /// (and phase 1's L_rig against the translation's scale).
    ProbeLoss(ProbeLossArgs),
}

/// `resflow probe-loss`.
#[derive(Args, Debug, Clone)]
pub struct ProbeLossArgs {
    /// Preset whose loss settings and resolution to probe: demo, cpu-small or paper.
    #[arg(long, default_value = "demo")]
    pub preset: String,
    /// A TOML configuration file (overrides --preset).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Number of generated pairs.
    #[arg(long, default_value_t = 8)]
    pub pairs: usize,
    /// Seed of the generated pairs (choose one no training run used).
    #[arg(long, default_value_t = 9_000_001)]
    pub seed: u64,
    /// Also write the whole report as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Also run the landscape test: optimise a free residual field (one value per pixel) on
    /// the phase-2 objective of each of the first pairs for this many Adam steps, from zero,
    /// and report the moving cars' EPE before and after (0 = skip).
    #[arg(long, default_value_t = 0)]
    pub free_form_steps: usize,
    /// Compare zero with this run's trained ResFlowNet (phase 2's best checkpoint, or
    /// `--phase`'s) instead of the oracle: where does its loss come from?
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// With `--run`: the phase whose checkpoint to load (2 or 3).
    #[arg(long, default_value_t = 2)]
    pub phase: u8,
    /// Adam's step of the landscape test, pixels.
    #[arg(long, default_value_t = 0.05)]
    pub free_form_lr: f64,
    /// How the generated pairs' rig drives (as `resflow synth --speed-profile`); default: the
    /// configuration's phase-2 drive.
    #[arg(long, value_enum)]
    pub speed_profile: Option<SpeedProfileArg>,
}

/// `resflow synth`.
#[derive(Args, Debug, Clone)]
pub struct SynthArgs {
    /// Output folder (created); gets `training/` (KITTI-2015 layout: the pairs) and
    /// `sequences/` + `poses/` (KITTI odometry layout: the sequences).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of KITTI-2015-layout pairs.
    #[arg(long, default_value_t = 20)]
    pub pairs: usize,
    /// Number of odometry-layout sequences.
    #[arg(long, default_value_t = 2)]
    pub sequences: usize,
    /// Frames per sequence.
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Image width in pixels.
    #[arg(long, default_value_t = 208)]
    pub width: usize,
    /// Image height in pixels.
    #[arg(long, default_value_t = 64)]
    pub height: usize,
    /// Seed: the same seed writes byte-identical files.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Cars with the old, nearly flat paint instead of the detailed body texture.
    #[arg(long)]
    pub flat_cars: bool,
    /// Factor on every moving car's speed (in (0, 4]; 1 = the generator's speeds).
    #[arg(long, default_value_t = 1.0)]
    pub mover_speed_scale: f64,
    /// How the camera rig drives: `constant` (one speed per scene, 0.6–1.3 m/frame; the
    /// original data, byte for byte) or `varied` (the speed changes within a sequence:
    /// cruising at 0.1–1.98 m/frame, accelerating and braking at up to 0.15 m/frame², a stop
    /// of 3–8 frames in about a third of the sequences, and a gently wandering heading of up
    /// to ±5.5°, the rig staying in its lane; every ground truth follows the drive).
    #[arg(long, value_enum, default_value_t = SpeedProfileArg::Constant)]
    pub speed_profile: SpeedProfileArg,
}

/// `--speed-profile` of `resflow synth` (the generator's `SpeedProfile`).
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SpeedProfileArg {
    /// One forward speed per scene (the original generator).
    Constant,
    /// Speeds changing within a sequence: cruising, accelerating, braking, stops, and gentle
    /// heading changes.
    Varied,
}

impl From<SpeedProfileArg> for crate::data::synth::SpeedProfile {
    fn from(a: SpeedProfileArg) -> Self {
        match a {
            SpeedProfileArg::Constant => crate::data::synth::SpeedProfile::Constant,
            SpeedProfileArg::Varied => crate::data::synth::SpeedProfile::Varied,
        }
    }
}

/// Where training data comes from.
#[derive(Args, Debug, Clone)]
pub struct DataArgs {
    /// Dataset root: a KITTI raw folder, a KITTI odometry folder or `resflow synth` output.
    /// Without it, synthetic sequences are generated in memory from the config's seed.
    #[arg(long)]
    pub data: Option<PathBuf>,
}

/// `resflow train-stereo`.
#[derive(Args, Debug, Clone)]
pub struct TrainStereoArgs {
    /// Run folder (checkpoints, logs, curves).
    #[arg(long)]
    pub run: PathBuf,
    /// Preset: demo, cpu-small or paper.
    #[arg(long, default_value = "demo")]
    pub preset: String,
    /// A TOML configuration file (overrides --preset).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Data source.
    #[command(flatten)]
    pub data: DataArgs,
    /// Continue from the run's last checkpoint.
    #[arg(long)]
    pub resume: bool,
}

/// `resflow train`.
#[derive(Args, Debug, Clone)]
pub struct TrainArgs {
    /// Phase to run: 1, 2, 3 or all (1 → 2 → 3, each from the previous checkpoint).
    #[arg(long, default_value = "all")]
    pub phase: String,
    /// Run folder (checkpoints, logs, curves); must hold a stereo checkpoint unless the config
    /// uses ground-truth depth.
    #[arg(long)]
    pub run: PathBuf,
    /// Preset: demo, cpu-small or paper.
    #[arg(long, default_value = "demo")]
    pub preset: String,
    /// A TOML configuration file (overrides --preset).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Data source.
    #[command(flatten)]
    pub data: DataArgs,
    /// Continue the phase from its last checkpoint, exactly.
    #[arg(long)]
    pub resume: bool,
}

/// `resflow eval …`.
#[derive(Subcommand, Debug, Clone)]
pub enum EvalCommand {
    /// Optical flow on a KITTI-2015-layout folder: writes PRED/flow/NNNNNN_10.png, prints EPE/Fl.
    Flow(EvalArgs),
    /// Visual odometry on a KITTI-odometry sequence: writes PRED/SS.txt, prints ATE.
    Odom(EvalOdomArgs),
    /// Stereo disparity on a KITTI-2015-layout folder: writes PRED/disp_0/, prints EPE/D1.
    Stereo(EvalArgs),
    /// 3D motion of moving objects on generator output with known object motion.
    Motion(EvalMotionArgs),
}

/// `resflow eval flow|stereo|motion`.
#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// KITTI-2015-layout root (the folder holding `training/`).
    #[arg(long)]
    pub data: PathBuf,
    /// Trained run folder.
    #[arg(long)]
    pub run: PathBuf,
    /// Where to write predictions in KITTI format.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the metric table as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Use this phase's best checkpoint (0 = stereo, 1, 2 or 3); default: the latest phase
    /// the run has.
    #[arg(long)]
    pub phase: Option<u8>,
}

/// `resflow eval motion`.
#[derive(Args, Debug, Clone)]
pub struct EvalMotionArgs {
    #[command(flatten)]
    pub eval: EvalArgs,
    /// Use the ground-truth depth (`disp_occ_0`, and `disp_occ_1` as D_t+1) instead of the
    /// stereo network, with the run's PoseNet and ResFlowNet: isolates the flow's share of the
    /// 3D-motion error from the depth's.
    #[arg(long)]
    pub gt_depth: bool,
    /// Segmentation rule: smallest lateral 3D motion of a moving pixel, metres per frame.
    #[arg(long, default_value_t = crate::eval::SegmentConfig::default().min_motion_m)]
    pub seg_min_motion: f64,
    /// Segmentation rule: smallest residual flow of a moving pixel, pixels.
    #[arg(long, default_value_t = crate::eval::SegmentConfig::default().min_flow_px)]
    pub seg_min_flow: f64,
    /// Segmentation rule: smallest region kept, pixels.
    #[arg(long, default_value_t = crate::eval::SegmentConfig::default().min_region_px)]
    pub seg_min_region: usize,
    /// Segmentation rule: depth band of one object, relative to its depth (0 = off).
    #[arg(long, default_value_t = crate::eval::SegmentConfig::default().depth_band_rel)]
    pub seg_depth_band: f64,
    /// Segmentation rule: weak threshold of the growth in the depth band, pixels (0 = off).
    #[arg(long, default_value_t = crate::eval::SegmentConfig::default().grow_min_flow_px)]
    pub seg_grow: f64,
    /// Segmentation rule: box of the photometric evidence (rigid minus total warp error),
    /// pixels (0 = off).
    #[arg(long, default_value_t = crate::eval::SegmentConfig::default().evidence_window)]
    pub seg_evidence_window: usize,
    /// RANSAC of each object's motion: absolute inlier radius, metres per frame.
    #[arg(long, default_value_t = crate::eval::RansacConfig::default().inlier_abs_m)]
    pub ransac_inlier_m: f64,
    /// RANSAC of each object's motion: inlier radius relative to the hypothesis' length.
    #[arg(long, default_value_t = crate::eval::RansacConfig::default().inlier_rel)]
    pub ransac_inlier_rel: f64,
    /// RANSAC of each object's motion: how the winner's inliers are combined.
    #[arg(long, value_enum, default_value_t = crate::eval::RansacConfig::default().refinement)]
    pub ransac_refine: crate::eval::Refinement,
    /// Each object's motion: `vectors` (Eq. 10, D_t and D_t+1) or `reprojection` (D_t and the
    /// flow only); default: the run's `motion_estimator` key.
    #[arg(long, value_enum)]
    pub motion_estimator: Option<crate::eval::MotionEstimator>,
    /// The reprojection estimator's inlier radius, pixels.
    #[arg(long, default_value_t = crate::eval::MotionConfig::default().reprojection_inlier_px)]
    pub reprojection_inlier_px: f64,
}

/// `resflow eval odom`.
#[derive(Args, Debug, Clone)]
pub struct EvalOdomArgs {
    /// KITTI-odometry-layout root (the folder holding `sequences/` and `poses/`).
    #[arg(long)]
    pub data: PathBuf,
    /// Sequence id, e.g. 09.
    #[arg(long)]
    pub seq: String,
    /// Trained run folder. Needed by every method except `--method stereo-pnp --gt-depth`
    /// with `--matches lk` or `gt-flow` (which uses no network and then runs at the data's
    /// resolution; with a run, every method runs at the run's network size).
    #[arg(long)]
    pub run: Option<PathBuf>,
    /// Where to write SS.txt (KITTI pose format); default RUN/eval/odom (required without
    /// --run).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also write the metric table as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Use this phase's best checkpoint (0 = stereo, 1, 2 or 3); default: the latest phase
    /// the run has.
    #[arg(long)]
    pub phase: Option<u8>,
    /// How the frame-to-frame camera motion is estimated. `posenet`: the run's PoseNet on
    /// consecutive left frames. `stereo-pnp`: classical stereo visual odometry, no PoseNet —
    /// depth at t and t+1 (the run's stereo network, or --gt-depth) and pixel matches
    /// (--matches), RANSAC over 3-point rigid fits scored by reprojection error, Gauss–Newton
    /// refinement. `refined`: PoseNet + ResFlowNet first, then the pose re-estimated as in
    /// stereo-pnp from the static pixels only (those where the residual flow is at most
    /// --static-residual-px), falling back to PoseNet's pose when that fit fails. `direct`:
    /// PoseNet's pose refined by direct photometric alignment of I_{t+1} to I_t through the
    /// rigid warp of the depth at t (the run's stereo network, or --gt-depth): robust
    /// Gauss–Newton, coarse to fine (`geometry::direct_align`; --refine-iterations per level).
    /// `posenet` always reports PoseNet's raw output, even for a run trained with
    /// `pose_refine_iterations > 0`; `direct` is what such a run's system uses.
    #[arg(long, value_enum, default_value_t = OdomMethod::Posenet)]
    pub method: OdomMethod,
    /// Pixel matches t → t+1 of stereo-pnp / refined. `lk`: pyramidal Lucas–Kanade tracks of
    /// Shi–Tomasi points with a forward–backward check (for `refined`, seeded with the
    /// system's total flow). `flow`: the trained system's total flow F^tot at every 2nd
    /// pixel. `gt-flow`: the sequence's ground-truth flow (`flow_occ/`, written by
    /// `resflow synth`), an upper bound that checks the pipeline.
    #[arg(long, value_enum, default_value_t = OdomMatches::Lk)]
    pub matches: OdomMatches,
    /// Use ground-truth depth (`sequences/SS/disp_occ_0/`, written by `resflow synth`) instead
    /// of the stereo network for stereo-pnp / refined / direct.
    #[arg(long)]
    pub gt_depth: bool,
    /// RANSAC inlier threshold of stereo-pnp / refined: reprojection error in pixels at the
    /// resolution the method runs at (both directions, t → t+1 and t+1 → t).
    #[arg(long, default_value_t = 1.0)]
    pub inlier_px: f64,
    /// `refined`: a pixel counts as static (allowed as a match) when ‖F^res‖ is at most this
    /// many pixels.
    #[arg(long, default_value_t = 1.0)]
    pub static_residual_px: f64,
    /// `direct`: Gauss–Newton iterations per pyramid level (default: the run's
    /// `pose_refine_iterations`, or 5 when the run has none).
    #[arg(long)]
    pub refine_iterations: Option<usize>,
    /// `direct`: leave out pixels deeper than this many metres (default: the run's
    /// `pose_refine_max_depth`; 0 = no limit).
    #[arg(long)]
    pub refine_max_depth: Option<f64>,
}

pub use crate::pipeline::{OdomMatches, OdomMethod};

/// `resflow score …`.
#[derive(Subcommand, Debug, Clone)]
pub enum ScoreCommand {
    /// Flow PNGs (PRED/NNNNNN_10.png) against flow_noc/flow_occ (GT root = the `training/` folder).
    Flow(ScoreDirArgs),
    /// A KITTI pose file against ground truth.
    Odom(ScoreOdomArgs),
    /// Disparity PNGs against disp_noc_0/disp_occ_0.
    Stereo(ScoreDirArgs),
}

/// `resflow score flow|stereo`.
#[derive(Args, Debug, Clone)]
pub struct ScoreDirArgs {
    /// Folder of predictions.
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground-truth `training/` folder.
    #[arg(long)]
    pub gt: PathBuf,
    /// Also write the metric table as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `resflow score odom`.
#[derive(Args, Debug, Clone)]
pub struct ScoreOdomArgs {
    /// Predicted poses (KITTI format, 12 numbers a line).
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground-truth poses.
    #[arg(long)]
    pub gt: PathBuf,
    /// Also write the metric table as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `resflow infer`.
#[derive(Args, Debug, Clone)]
pub struct InferArgs {
    /// Left image at t.
    #[arg(long, required_unless_present = "pairs")]
    pub left_t: Option<PathBuf>,
    /// Right image at t.
    #[arg(long, required_unless_present = "pairs")]
    pub right_t: Option<PathBuf>,
    /// Left image at t+1.
    #[arg(long, required_unless_present = "pairs")]
    pub left_t1: Option<PathBuf>,
    /// Right image at t+1.
    #[arg(long, required_unless_present = "pairs")]
    pub right_t1: Option<PathBuf>,
    /// Calibration file (KITTI calib_cam_to_cam or odometry calib.txt).
    #[arg(long, required_unless_present = "pairs")]
    pub calib: Option<PathBuf>,
    /// Instead of one pair: every pair of a KITTI-2015-layout folder (the folder holding
    /// `training/`, or that folder). Each pair's outputs go to `OUT/NNNNNN/`, and the total
    /// flows and disparities are also gathered as `OUT/flow/NNNNNN_10.png` and
    /// `OUT/disp_0/NNNNNN_10.png`, ready for `resflow score`.
    #[arg(long, conflicts_with_all = ["left_t", "right_t", "left_t1", "right_t1", "calib"])]
    pub pairs: Option<PathBuf>,
    /// Trained run folder.
    #[arg(long)]
    pub run: PathBuf,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Frame interval in seconds (KITTI: 0.1) for speeds in m/s.
    #[arg(long, default_value_t = 0.1)]
    pub dt: f64,
    /// Use this phase's best checkpoint (0 = stereo, 1, 2 or 3); default: the latest phase
    /// the run has.
    #[arg(long)]
    pub phase: Option<u8>,
}

/// `resflow bench`.
#[derive(Args, Debug, Clone)]
pub struct BenchArgs {
    /// Only these workloads (comma-separated names); default all.
    #[arg(long)]
    pub only: Option<String>,
    /// Iterations per workload (median reported).
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Only the 208×64 resolution.
    #[arg(long)]
    pub quick: bool,
    /// Write the table as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `resflow demo`.
#[derive(Args, Debug, Clone)]
pub struct DemoArgs {
    /// Report folder.
    #[arg(long, default_value = "demo-report")]
    pub out: PathBuf,
    /// Time budget in minutes for the whole demo on this machine.
    #[arg(long, default_value_t = 15.0)]
    pub minutes: f64,
    /// Seed of the data and the training.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}
