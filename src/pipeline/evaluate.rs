//! Evaluating a trained system on a KITTI-2015-layout folder (KITTI's own or the generator's),
//! the way the paper and KITTI measure it: flow EPE / Fl on `flow_noc` and `flow_occ` with the
//! `obj_map` background/foreground split, disparity EPE / D1 on `disp_occ_0`, and — when the
//! generator's `motion/NNNNNN.json` is present — the camera-motion error.

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::input::{intrinsics_tensor, to_network_size};
use super::pair::{disparity_at_input_size, inference_settings, predict_pair};
use super::{PipelineError, Result};
use crate::data::image::ImageF32;
use crate::data::kitti::scene_flow::SceneFlowDataset;
use crate::data::kitti::{Calib, FlowMap, write_disp_png, write_flow_png};
use crate::data::synth::MotionFile;
use crate::eval::disparity::{DispAccumulator, DispView};
use crate::eval::flow::{FlowAccumulator, FlowEvalConfig, FlowMetrics, FlowView};
use crate::geometry::rigid_flow;
use crate::models::system::{Prediction, ResidualFlowSystem};
use crate::tensor::{Tensor, no_grad};
use crate::train::TrainConfig;

/// Everything [`evaluate_kitti2015`] measures.
#[derive(Clone, Debug, Serialize)]
pub struct EvalReport {
    /// Pairs evaluated.
    pub pairs: usize,
    /// Total flow against `flow_noc`.
    pub flow_noc: FlowMetrics,
    /// Total flow against `flow_occ` (all pixels).
    pub flow_occ: FlowMetrics,
    /// Rigid flow alone against `flow_occ` (what phase 1 gives).
    pub rigid_occ: FlowMetrics,
    /// The rigid flow of the same (stereo) depth with the *true* camera motion, against
    /// `flow_occ`, when the generator's motion files are present (and the run does not use
    /// the true motion already): the floor the camera motion can reach with this depth. Its
    /// background EPE beside `rigid_occ`'s is how much the estimated motion adds.
    pub rigid_occ_true_motion: Option<FlowMetrics>,
    /// Disparity against `disp_occ_0`.
    pub disparity: Option<crate::eval::disparity::DispMetrics>,
    /// Camera motion error: mean translation error (m/frame) and rotation error (degrees),
    /// when the generator's motion files are present.
    pub pose_translation_error_m: Option<f64>,
    /// See `pose_translation_error_m`.
    pub pose_rotation_error_deg: Option<f64>,
}

/// Per-pair outputs kept for pictures and 3D motion.
pub struct PairOutput {
    /// Pair index.
    pub index: usize,
    /// The inference result at the evaluation resolution.
    pub prediction: Prediction,
    /// The left image at t at that resolution.
    pub image: ImageF32,
    /// Scaled calibration.
    pub calib: Calib,
}

/// Row `i` of an `(N,2,H,W)` flow tensor as a KITTI flow map (all valid).
pub fn flow_map(flow: &Tensor<f32>, i: usize) -> FlowMap {
    let [_, _, h, w] = flow.dims::<4>("flow_map");
    let n = h * w;
    let d = &flow.data()[i * 2 * n..(i + 1) * 2 * n];
    FlowMap {
        width: w,
        height: h,
        u: d[..n].to_vec(),
        v: d[n..].to_vec(),
        valid: vec![true; n],
    }
}

/// Resizes a flow map's field to `w × h` (bilinear through the metric code's resize) —
/// used to write predictions at the ground truth's size, as KITTI's devkit expects.
fn upscale_flow(f: &FlowMap, w: usize, h: usize) -> Result<FlowMap> {
    if (f.width, f.height) == (w, h) {
        return Ok(f.clone());
    }
    crate::eval::flow::resize_flow(&FlowView::dense_map(f), w, h, Default::default())
        .map_err(|e| PipelineError::Failed(e.to_string()))
}

/// Runs `sys` on every pair of a KITTI-2015-layout folder at the configuration's resolution
/// and scores it. With `out`, writes `out/flow/NNNNNN_10.png` and `out/disp_0/NNNNNN_10.png`
/// in KITTI format at the ground truth's size. `keep` pairs' outputs are returned for
/// pictures.
pub fn evaluate_kitti2015(
    sys: &mut ResidualFlowSystem,
    root: &Path,
    cfg: &TrainConfig,
    out: Option<&Path>,
    keep: usize,
) -> Result<(EvalReport, Vec<PairOutput>)> {
    let io = |e: &dyn std::fmt::Display| PipelineError::Failed(e.to_string());
    let ds = SceneFlowDataset::open(root).map_err(|e| io(&e))?;
    let fcfg = FlowEvalConfig::default();
    let (mut noc, mut occ, mut rig) = (
        FlowAccumulator::new("flow noc", fcfg),
        FlowAccumulator::new("flow occ (all)", fcfg),
        FlowAccumulator::new("rigid flow occ", fcfg),
    );
    let mut rig_true = FlowAccumulator::new("rigid flow occ, true camera motion", fcfg);
    let mut any_true = false;
    let mut disp_acc = DispAccumulator::new("disparity occ", Default::default());
    let mut any_disp = false;
    let (mut terr, mut rerr, mut npose) = (0.0, 0.0, 0usize);
    let mut kept = Vec::new();
    if let Some(o) = out {
        for sub in ["flow", "disp_0"] {
            std::fs::create_dir_all(o.join(sub))
                .map_err(|e| io(&format!("{}: {e}", o.join(sub).display())))?;
        }
    }
    let settings = inference_settings(cfg);
    let (w, h) = (cfg.width, cfg.height);
    for &index in &ds.indices {
        let s = ds.load_sample(index).map_err(|e| io(&e))?;
        let (gw, gh) = s.images.size();
        let gt_disp = if cfg.use_gt_depth {
            let d0 = s
                .disp_occ_0
                .as_ref()
                .ok_or_else(|| io(&format!("pair {index}: use_gt_depth needs disp_occ_0")))?;
            let d1 = s
                .disp_occ_1
                .as_ref()
                .ok_or_else(|| io(&format!("pair {index}: use_gt_depth needs disp_occ_1")))?;
            Some((d0, d1))
        } else {
            None
        };
        let motion_path = root_split(root)
            .join("motion")
            .join(format!("{index:06}.json"));
        let motion = std::fs::read_to_string(&motion_path)
            .ok()
            .and_then(|text| serde_json::from_str::<MotionFile>(&text).ok());
        let true_pose = motion.as_ref().map(|m| {
            let v: Vec<f32> = m.pose_vec_t_to_t1.iter().map(|&x| x as f32).collect();
            Tensor::from_vec(v, &[1, 6])
        });
        if cfg.use_gt_pose && true_pose.is_none() {
            return Err(io(&format!(
                "{}: use_gt_pose needs the generator's motion file",
                motion_path.display()
            )));
        }
        let gt_pose = true_pose.as_ref().filter(|_| cfg.use_gt_pose);
        let (pred, calib) = predict_pair(
            sys,
            &s.images,
            &s.calib,
            (w, h),
            &settings,
            gt_disp,
            gt_pose,
        );
        let obj = s
            .obj_map
            .as_ref()
            .map(|m| m.ids.iter().map(|&v| v as u32).collect::<Vec<u32>>());
        // scored as written: quantised as the KITTI PNG stores it (what the devkit reads)
        let total = upscale_flow(&flow_map(&pred.total_flow, 0), gw, gh)?.quantized();
        let rigid = upscale_flow(&flow_map(&pred.rigid_flow, 0), gw, gh)?.quantized();
        let (view, gtv) = (FlowView::dense_map, FlowView::of_map);
        if let Some(g) = &s.flow_noc {
            noc.add(&view(&total), &gtv(g), obj.as_deref())
                .map_err(|e| io(&e))?;
        }
        if let Some(g) = &s.flow_occ {
            occ.add(&view(&total), &gtv(g), obj.as_deref())
                .map_err(|e| io(&e))?;
            rig.add(&view(&rigid), &gtv(g), obj.as_deref())
                .map_err(|e| io(&e))?;
            if let (Some(pose), false) = (&true_pose, cfg.use_gt_pose) {
                // Eq. 2 on the prediction's own depth: no second pass of the networks
                let f =
                    no_grad(|| rigid_flow(&pred.depth_t, pose, &intrinsics_tensor(&calib), false));
                let r = upscale_flow(&flow_map(&f, 0), gw, gh)?.quantized();
                rig_true
                    .add(&view(&r), &gtv(g), obj.as_deref())
                    .map_err(|e| io(&e))?;
                any_true = true;
            }
        }
        // disparity at the ground truth's size, values rescaled to its pixels
        let dm = disparity_at_input_size(&pred.disp_t.data()[..w * h], (w, h), (gw, gh))
            .map_err(|e| io(&e))?
            .quantized();
        if let Some(g) = &s.disp_occ_0 {
            any_disp = true;
            disp_acc
                .add(
                    &DispView::dense_map(&dm),
                    &DispView::of_map(g),
                    obj.as_deref(),
                )
                .map_err(|e| io(&e))?;
        }
        if let Some(o) = out {
            write_flow_png(o.join("flow").join(format!("{index:06}_10.png")), &total)
                .map_err(|e| io(&e))?;
            write_disp_png(o.join("disp_0").join(format!("{index:06}_10.png")), &dm)
                .map_err(|e| io(&e))?;
        }
        if let Some(m) = &motion {
            let p: Vec<f64> = pred.pose.data().iter().map(|&v| v as f64).collect();
            let gt = crate::geometry::pose_vec_to_isometry(&m.pose_vec_t_to_t1);
            let est = crate::geometry::pose_vec_to_isometry(&[p[0], p[1], p[2], p[3], p[4], p[5]]);
            let d = gt.inverse() * est;
            terr += d.translation.vector.norm();
            rerr += d.rotation.angle().to_degrees();
            npose += 1;
        }
        if kept.len() < keep {
            let img = to_network_size(&s.images.left_t, w, h);
            kept.push(PairOutput {
                index,
                prediction: pred,
                image: img,
                calib,
            });
        }
    }
    let report = EvalReport {
        pairs: ds.indices.len(),
        flow_noc: noc.metrics(),
        flow_occ: occ.metrics(),
        rigid_occ: rig.metrics(),
        rigid_occ_true_motion: any_true.then(|| rig_true.metrics()),
        disparity: any_disp.then(|| disp_acc.metrics()),
        pose_translation_error_m: (npose > 0).then(|| terr / npose as f64),
        pose_rotation_error_deg: (npose > 0).then(|| rerr / npose as f64),
    };
    Ok((report, kept))
}

/// `root/training` if it exists, else `root`.
pub fn root_split(root: &Path) -> PathBuf {
    let t = root.join("training");
    if t.is_dir() { t } else { root.to_path_buf() }
}
