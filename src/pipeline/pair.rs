//! One inference pass on a pair of stereo frames: [`predict_pair`] (the system's
//! [`Prediction`], used by `eval flow` and the demo) and [`run_pair`] (the same as plain arrays,
//! [`PairOutputs`], used by `eval motion`, `eval odom` and `infer`).

use super::input::{
    gt_depth_tensor, images_tensor, intrinsics_tensor, network_calib, to_network_size,
};
use super::{Result, failed};
use crate::data::image::ImageF32;
use crate::data::kitti::{Calib, DispMap, StereoQuad};
use crate::eval::{MotionScene, WarpErrors};
use crate::geometry::{Padding, flow_warp, pose_vec_to_isometry};
use crate::losses::{LossConfig, Photometric};
use crate::models::system::{Prediction, ResidualFlowSystem};
use crate::tensor::{Tensor, no_grad};
use crate::train::TrainConfig;

/// A predicted disparity of the network size `w × h` at the input's size `w0 × h0`, as `eval`
/// scores it and `eval` and `infer` write it: bilinear, in the input's pixels
/// ([`resize_disparity`](crate::eval::resize_disparity)), negative values set to 0.
pub(crate) fn disparity_at_input_size(
    disp: &[f32],
    (w, h): (usize, usize),
    (w0, h0): (usize, usize),
) -> std::result::Result<DispMap, crate::eval::EvalError> {
    let mut map = crate::eval::resize_disparity(
        &crate::eval::DispView::dense(w, h, disp),
        w0,
        h0,
        crate::eval::ResizeMode::default(),
    )?;
    for d in &mut map.disp {
        *d = d.max(0.0);
    }
    Ok(map)
}

/// What one inference pass gives, as plain row-major arrays at the network resolution.
pub struct PairOutputs {
    /// Network width.
    pub width: usize,
    /// Network height.
    pub height: usize,
    /// The calibration scaled to the network size.
    pub calib: Calib,
    /// Disparity of the left image at t, pixels.
    pub disp_t: Vec<f32>,
    /// Depth at t, metres.
    pub depth_t: Vec<f32>,
    /// Depth at t+1, metres.
    pub depth_t1: Vec<f32>,
    /// PoseNet's `[tx, ty, tz, rx, ry, rz]` of `[R|T]_{t,t+1}` (finite).
    pub pose_vec: [f64; 6],
    /// Rigid flow `(u, v)`.
    pub rigid: [Vec<f32>; 2],
    /// Residual flow `(u, v)`.
    pub residual: [Vec<f32>; 2],
    /// Total flow `(u, v)`.
    pub total: [Vec<f32>; 2],
    /// `|I_t − I_{t+1}(p + F^rig)|`, channel mean, at the network size (border padding).
    pub warp_error_rigid: Vec<f32>,
    /// The same with the total flow.
    pub warp_error_total: Vec<f32>,
}

impl PairOutputs {
    /// The two warp errors, for the segmentation's photometric evidence.
    pub fn warp_errors(&self) -> WarpErrors<'_> {
        WarpErrors {
            rigid: &self.warp_error_rigid,
            total: &self.warp_error_total,
        }
    }

    /// The inputs of the 3D-motion estimate (Eq. 10): depths, total flow, intrinsics, camera
    /// motion.
    pub fn scene(&self) -> MotionScene<'_> {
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
pub fn inference_settings(cfg: &TrainConfig) -> (LossConfig, Photometric) {
    (
        crate::train::phases::loss_config(cfg, 3),
        crate::train::phases::photometric(cfg),
    )
}

/// Runs the whole system on one quad of images with calibration `calib` (of the images' size)
/// at the network size `w × h`: the images resized ([`to_network_size`]), the intrinsics
/// scaled ([`network_calib`]). `gt_disp` = `(disp_t, disp_t1)` replaces the stereo network
/// ([`gt_depth_tensor`]; runs trained with ground-truth depth), `gt_pose` (a `(1,6)` pose
/// vector) PoseNet. Returns the prediction and the scaled calibration.
pub fn predict_pair(
    sys: &mut ResidualFlowSystem,
    quad: &StereoQuad,
    calib: &Calib,
    (w, h): (usize, usize),
    settings: &(LossConfig, Photometric),
    gt_disp: Option<(&DispMap, &DispMap)>,
    gt_pose: Option<&Tensor<f32>>,
) -> (Prediction, Calib) {
    let (p, calib, _) =
        predict_pair_with_images(sys, quad, calib, (w, h), settings, gt_disp, gt_pose);
    (p, calib)
}

/// The four images of `quad` at the network size, `(1,3,h,w)` each, in the order
/// left t, right t, left t+1, right t+1 (the loader's resize rule, [`to_network_size`]).
fn network_images(quad: &StereoQuad, w: usize, h: usize) -> [Tensor<f32>; 4] {
    let t = |img: &ImageF32| images_tensor(&[&to_network_size(img, w, h)]);
    [
        t(&quad.left_t),
        t(&quad.right_t),
        t(&quad.left_t1),
        t(&quad.right_t1),
    ]
}

/// [`predict_pair`], also returning the four images at the network size (`(1,3,h,w)` each:
/// left t, right t, left t+1, right t+1).
fn predict_pair_with_images(
    sys: &mut ResidualFlowSystem,
    quad: &StereoQuad,
    calib: &Calib,
    (w, h): (usize, usize),
    settings: &(LossConfig, Photometric),
    gt_disp: Option<(&DispMap, &DispMap)>,
    gt_pose: Option<&Tensor<f32>>,
) -> (Prediction, Calib, [Tensor<f32>; 4]) {
    let calib = network_calib(calib, quad.size(), (w, h));
    let depth = gt_disp.map(|(d0, d1)| {
        (
            gt_depth_tensor(d0, &calib, w, h),
            gt_depth_tensor(d1, &calib, w, h),
        )
    });
    let [left_t, right_t, left_t1, right_t1] = network_images(quad, w, h);
    let p = sys.predict_with_pose(
        &left_t,
        &right_t,
        &left_t1,
        &right_t1,
        &intrinsics_tensor(&calib),
        &[calib.fx * calib.baseline],
        depth.as_ref().map(|(a, b)| (a, b)),
        gt_pose,
        &settings.0,
        &settings.1,
    );
    (p, calib, [left_t, right_t, left_t1, right_t1])
}

/// [`predict_pair`] (with PoseNet's pose) as plain arrays. Errors when PoseNet's pose is not
/// six finite numbers.
pub fn run_pair(
    sys: &mut ResidualFlowSystem,
    quad: &StereoQuad,
    calib: &Calib,
    (w, h): (usize, usize),
    settings: &(LossConfig, Photometric),
    gt_disp: Option<(&DispMap, &DispMap)>,
) -> Result<PairOutputs> {
    let (p, calib, [left_t, _, left_t1, _]) =
        predict_pair_with_images(sys, quad, calib, (w, h), settings, gt_disp, None);
    let n = w * h;
    let warp_error = |flow: &Tensor<f32>| {
        let warped = no_grad(|| flow_warp(&left_t1, flow, Padding::Border));
        let (a, b) = (left_t.data(), warped.data());
        (0..n)
            .map(|i| {
                (0..3)
                    .map(|c| (a[c * n + i] - b[c * n + i]).abs())
                    .sum::<f32>()
                    / 3.0
            })
            .collect::<Vec<f32>>()
    };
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
        warp_error_rigid: warp_error(&p.rigid_flow),
        warp_error_total: warp_error(&p.total_flow),
    })
}

/// Where `infer` (and `eval odom`'s network depth) takes depth from; warns on stderr when that
/// is an untrained stereo network (a run trained with ground-truth depth).
pub fn depth_source_note(cfg: &TrainConfig) -> String {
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
