//! `resflow score …`, `resflow eval odom|motion` and `resflow infer`: the command line's side —
//! the argument structs turned into the options of [`crate::pipeline`], its results printed
//! (their `Display` is the report format) and written as `--json`. What each command computes,
//! and the choices behind it, is documented in [`crate::pipeline`].
//!
//! The functions here keep the command-line shape (argument structs in, [`CliError`] out) for
//! callers that hold parsed arguments, such as the tests.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::CliError;
use super::args::{EvalCommand, EvalMotionArgs, EvalOdomArgs, InferArgs, ScoreCommand};
use crate::data::kitti::Calib;
use crate::pipeline::{
    self, FlowScore, InferOptions, InferReport, MotionEval, MotionOptions, OdomEval, OdomOptions,
    OdomScore, PairFiles, StereoScore,
};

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
        ScoreCommand::Flow(a) => print_and_write(&score_flow_dirs(&a.pred, &a.gt)?, &a.json),
        ScoreCommand::Stereo(a) => print_and_write(&score_stereo_dirs(&a.pred, &a.gt)?, &a.json),
        ScoreCommand::Odom(a) => print_and_write(&score_odom_files(&a.pred, &a.gt)?, &a.json),
    }
}

/// Prints `report` and writes it to `json` if given.
fn print_and_write<T: std::fmt::Display + Serialize>(
    report: &T,
    json: &Option<PathBuf>,
) -> Result<(), CliError> {
    println!("{report}");
    if let Some(path) = json {
        write_json_atomic(path, report)?;
    }
    Ok(())
}

/// `resflow infer`: runs the trained system on one pair of stereo frames and writes every
/// output into `--out` (see [`pipeline::infer_files`]); prints the camera and object motions.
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

/// The options of `infer` other than its inputs.
fn infer_options(a: &InferArgs) -> InferOptions {
    InferOptions {
        run: a.run.clone(),
        phase: a.phase,
        out: a.out.clone(),
        dt: a.dt,
    }
}

/// `resflow infer` on the four images and the calibration of `a` ([`pipeline::infer_files`]).
/// A missing input is a usage error.
pub fn infer_files(a: &InferArgs) -> Result<InferReport, CliError> {
    let opts = infer_options(a);
    opts.check()?;
    let need = |p: &Option<PathBuf>, flag: &str| {
        p.clone()
            .ok_or_else(|| CliError::Usage(format!("infer: --{flag} is required (or --pairs DIR)")))
    };
    let files = PairFiles {
        left_t: need(&a.left_t, "left-t")?,
        right_t: need(&a.right_t, "right-t")?,
        left_t1: need(&a.left_t1, "left-t1")?,
        right_t1: need(&a.right_t1, "right-t1")?,
        calib: need(&a.calib, "calib")?,
    };
    Ok(pipeline::infer_files(&files, &opts)?)
}

/// `resflow infer --pairs DIR` ([`pipeline::infer_folder`]).
pub fn infer_folder(a: &InferArgs, dir: &Path) -> Result<Vec<InferReport>, CliError> {
    Ok(pipeline::infer_folder(dir, &infer_options(a))?)
}

/// `resflow eval odom` ([`pipeline::eval_odom`]).
pub fn eval_odom(a: &EvalOdomArgs) -> Result<OdomEval, CliError> {
    Ok(pipeline::eval_odom(&OdomOptions {
        data: a.data.clone(),
        seq: a.seq.clone(),
        run: a.run.clone(),
        out: a.out.clone(),
        phase: a.phase,
        method: a.method,
        matches: a.matches,
        gt_depth: a.gt_depth,
        inlier_px: a.inlier_px,
        static_residual_px: a.static_residual_px,
        refine_iterations: a.refine_iterations,
        refine_max_depth: a.refine_max_depth,
    })?)
}

/// `resflow eval motion` ([`pipeline::eval_motion`]).
pub fn eval_motion(m: &EvalMotionArgs) -> Result<MotionEval, CliError> {
    Ok(pipeline::eval_motion(&MotionOptions {
        data: m.eval.data.clone(),
        run: m.eval.run.clone(),
        phase: m.eval.phase,
        out: m.eval.out.clone(),
        gt_depth: m.gt_depth,
        segment: crate::eval::SegmentConfig {
            min_motion_m: m.seg_min_motion,
            min_flow_px: m.seg_min_flow,
            min_region_px: m.seg_min_region,
            depth_band_rel: m.seg_depth_band,
            grow_min_flow_px: m.seg_grow,
            evidence_window: m.seg_evidence_window,
            ..crate::eval::SegmentConfig::default()
        },
        ransac: crate::eval::RansacConfig {
            inlier_abs_m: m.ransac_inlier_m,
            inlier_rel: m.ransac_inlier_rel,
            refinement: m.ransac_refine,
            ..crate::eval::RansacConfig::default()
        },
        estimator: m.motion_estimator,
        reprojection_inlier_px: m.reprojection_inlier_px,
    })?)
}

/// `resflow score flow` ([`pipeline::score_flow_dirs`]).
pub fn score_flow_dirs(pred: &Path, gt: &Path) -> Result<FlowScore, CliError> {
    Ok(pipeline::score_flow_dirs(pred, gt)?)
}

/// `resflow score stereo` ([`pipeline::score_stereo_dirs`]).
pub fn score_stereo_dirs(pred: &Path, gt: &Path) -> Result<StereoScore, CliError> {
    Ok(pipeline::score_stereo_dirs(pred, gt)?)
}

/// `resflow score odom` ([`pipeline::score_odom_files`]).
pub fn score_odom_files(pred: &Path, gt: &Path) -> Result<OdomScore, CliError> {
    Ok(pipeline::score_odom_files(pred, gt)?)
}

/// `infer --calib`: a calibration file of either KITTI kind
/// ([`crate::data::kitti::read_calib_any`]).
pub fn read_calib_any(path: &Path) -> Result<Calib, CliError> {
    Ok(crate::data::kitti::read_calib_any(path).map_err(pipeline::PipelineError::from)?)
}

/// `--json FILE`: [`pipeline::write_json_atomic`].
pub fn write_json_atomic<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<(), CliError> {
    Ok(pipeline::write_json_atomic(path, value)?)
}
