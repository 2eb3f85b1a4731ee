//! `eval motion`: the 3D motion of every moving car of generator output from the run's
//! predictions and from ground truth, against the true motion, and the residual-flow
//! segmentation against `obj_map`.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix4, Point3, Vector3};
use serde::Serialize;

use super::pair::{inference_settings, run_pair};
use super::{PipelineError, Result, failed, write_json_atomic};
use crate::data::kitti::{ObjMap, SceneFlowDataset, SceneFlowSample, write_obj_map_png};
use crate::data::synth::{MotionFile, read_motion_json};
use crate::eval::odometry::isometry_from_matrix;
use crate::eval::{
    FlowView, InstanceMotion, MotionConfig, MotionError, MotionEstimate, PrecisionRecall,
    SegmentConfig, instance_motions, mean, median, motion_error, precision_recall,
    segment_residual_flow,
};
use crate::train::runner::load_trained_phase;

/// What `eval motion` runs on (the command line's `eval motion` options).
#[derive(Clone, Debug)]
pub struct MotionOptions {
    /// KITTI-2015-layout root written by the generator (with `training/motion/`).
    pub data: PathBuf,
    /// Trained run folder.
    pub run: PathBuf,
    /// Which phase's best checkpoint; default the latest.
    pub phase: Option<u8>,
    /// Where to write the per-image reports and segmentations.
    pub out: Option<PathBuf>,
    /// Ground-truth depth instead of the stereo network.
    pub gt_depth: bool,
    /// The residual-flow segmentation rule's settings (both the run's and the oracle's).
    pub segment: SegmentConfig,
    /// RANSAC of one motion per instance (its seed is offset by the instance id).
    pub ransac: crate::eval::RansacConfig,
    /// The motion estimator; `None` = the run's `motion_estimator` key.
    pub estimator: Option<crate::eval::MotionEstimator>,
    /// The reprojection estimator's inlier radius, pixels.
    pub reprojection_inlier_px: f64,
}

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
    /// The estimator of the predicted row (the ground-truth row always uses Eq. 10's vectors).
    pub estimator: crate::eval::MotionEstimator,
    /// Images evaluated.
    pub images: usize,
    /// Errors of the motion from the predictions.
    pub predicted: MotionSummary,
    /// Errors of the motion from ground-truth depth, flow and camera motion.
    pub ground_truth_inputs: MotionSummary,
    /// Residual-flow segmentation against `obj_map`.
    pub segmentation: SegmentationSummary,
    /// The same rule on the true residual flow F_gt − F^rig (true depth and camera motion, at
    /// the data's resolution): what the segmentation rule gives when the residual is perfect.
    pub oracle_segmentation: SegmentationSummary,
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
            "eval motion: {} images of {}, networks of {} at {}x{}, depth from the {}, motion by {}",
            self.images,
            self.data.display(),
            self.checkpoint.display(),
            self.network_size[0],
            self.network_size[1],
            self.depth_source,
            match self.estimator {
                crate::eval::MotionEstimator::Vectors => "Eq. 10's vectors (D_t, D_t+1)",
                crate::eval::MotionEstimator::Reprojection => "reprojection (D_t and the flow)",
            }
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
        )?;
        let s = &self.oracle_segmentation;
        write!(
            f,
            "\nthe same rule on the true residual (F_gt − F^rig, true depth and motion): pixels \
             precision {} recall {}; instances {} predicted, {} matched: precision {} recall {}",
            fmt_opt(s.pixel_precision, 3),
            fmt_opt(s.pixel_recall, 3),
            s.predicted_instances,
            s.matched_instances,
            fmt_opt(s.instance_precision, 3),
            fmt_opt(s.instance_recall, 3)
        )
    }
}

/// The true residual flow of a KITTI-2015 sample, F_gt − F^rig with F^rig from `disp_occ_0`
/// and the camera motion `pose` = [R|T]_{t,t+1} (x̂ = π(K·[R|T]·D_t(p)·K⁻¹·p̃)), and the true
/// depth D_t, at the data's resolution: `(u, v, valid, depth)`; valid where `flow_occ` and
/// `disp_occ_0` are.
pub fn ground_truth_residual(
    sample: &SceneFlowSample,
    pose: &Isometry3<f64>,
) -> Result<(Vec<f32>, Vec<f32>, Vec<bool>, Vec<f32>)> {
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
    let flow = sample.flow_occ.as_ref().ok_or_else(|| need("flow_occ"))?;
    let k = sample.calib.k();
    let k_inv = k
        .try_inverse()
        .ok_or_else(|| failed("singular intrinsics"))?;
    let fb = sample.calib.fx * sample.calib.baseline;
    let (w, n) = (flow.width, flow.u.len());
    let (mut u, mut v, mut valid, mut depth) =
        (vec![0f32; n], vec![0f32; n], vec![false; n], vec![0f32; n]);
    for i in 0..n {
        if !(flow.valid[i] && d0.valid[i] && d0.disp[i] > 0.0) {
            continue;
        }
        let (x, y) = ((i % w) as f64, (i / w) as f64);
        let z = fb / f64::from(d0.disp[i]);
        let moved = k * pose
            .transform_point(&Point3::from(z * (k_inv * Vector3::new(x, y, 1.0))))
            .coords;
        if moved.z <= 1e-9 {
            continue;
        }
        let (xr, yr) = (moved.x / moved.z - x, moved.y / moved.z - y);
        u[i] = (f64::from(flow.u[i]) - xr) as f32;
        v[i] = (f64::from(flow.v[i]) - yr) as f32;
        valid[i] = true;
        depth[i] = z as f32;
    }
    Ok((u, v, valid, depth))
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
) -> Result<Vec<InstanceMotion>> {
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

fn isometry_of_rows(m: &[[f64; 4]; 4], what: &Path) -> Result<Isometry3<f64>> {
    let mat = Matrix4::from_fn(|r, c| m[r][c]);
    isometry_from_matrix(&mat).map_err(PipelineError::eval_at(what))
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
pub fn eval_motion(m: &MotionOptions) -> Result<MotionEval> {
    let a = m;
    let ds = SceneFlowDataset::open(&a.data)?;
    let motion_dir = ds.dir.join("motion");
    if !motion_dir.is_dir() {
        return Err(failed(format!(
            "{}: missing (`eval motion` needs generator output with the true object motion)",
            motion_dir.display()
        )));
    }
    let (cfg, mut sys, checkpoint) = load_trained_phase(&a.run, a.phase)?;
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
    let mut oracle_segmentation = SegmentationSummary::default();
    for &index in &ds.indices {
        let motion_path = motion_dir.join(format!("{index:06}.json"));
        let motion = read_motion_json(&motion_path)?;
        let sample = ds.load_sample(index)?;
        let obj = sample.obj_map.as_ref().ok_or_else(|| {
            failed(format!(
                "{}: missing (instance masks come from obj_map)",
                ds.gt_path("obj_map", index).display()
            ))
        })?;
        let config = MotionConfig {
            frame_interval_s: motion.frame_interval_s,
            ransac: m.ransac,
            estimator: m.estimator.unwrap_or(cfg.motion_estimator),
            reprojection_inlier_px: m.reprojection_inlier_px,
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
        let ids = obj.resize_ids_nearest(w, h);
        let image_path = ds.image_path(index, 2, 10);
        let predicted = instance_motions(&out.scene(), &ids, &config)
            .map_err(PipelineError::eval_at(&image_path))?;
        let gt_pose = isometry_of_rows(&motion.pose_t_to_t1, &motion_path)?;
        let from_gt = ground_truth_instance_motions(&sample, &gt_pose, &config)?;
        {
            let (u, v, valid, depth) = ground_truth_residual(&sample, &gt_pose)?;
            let view = FlowView {
                width: obj.width,
                height: obj.height,
                u: &u,
                v: &v,
                valid: Some(&valid),
            };
            let seg = segment_residual_flow(&view, &depth, &sample.calib.k(), None, &m.segment)
                .map_err(PipelineError::eval_at(&image_path))?;
            let ids: Vec<u32> = obj.ids.iter().map(|&i| u32::from(i)).collect();
            let pr = precision_recall(&seg.labels, &ids, obj.width, obj.height, None, 0.5)
                .map_err(PipelineError::eval_at(&image_path))?;
            oracle_segmentation.add(&pr);
        }
        let residual = FlowView::dense(w, h, &out.residual[0], &out.residual[1]);
        let seg = segment_residual_flow(
            &residual,
            &out.depth_t,
            &out.calib.k(),
            Some(&out.warp_errors()),
            &m.segment,
        )
        .map_err(PipelineError::eval_at(&image_path))?;
        let pr = precision_recall(&seg.labels, &ids, w, h, None, 0.5)
            .map_err(PipelineError::eval_at(&image_path))?;
        segmentation.add(&pr);
        let segmented_instances = instance_motions(&out.scene(), &seg.labels, &config)
            .map_err(PipelineError::eval_at(&image_path))?;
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
        estimator: m.estimator.unwrap_or(cfg.motion_estimator),
        images: per_image.len(),
        predicted: MotionSummary::of(objects().map(|o| (o, o.predicted_error.as_ref()))),
        ground_truth_inputs: MotionSummary::of(
            objects().map(|o| (o, o.ground_truth_inputs_error.as_ref())),
        ),
        segmentation,
        oracle_segmentation,
        per_image,
    })
}

/// Writes a `w × h` label map as an obj_map PNG (labels clamped to 16 bits).
pub fn write_labels_png(path: &Path, labels: &[u32], w: usize, h: usize) -> Result<()> {
    Ok(write_obj_map_png(path, &ObjMap::from_labels(labels, w, h))?)
}
