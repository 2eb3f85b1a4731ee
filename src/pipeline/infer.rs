//! `infer`: the trained system on one pair of stereo frames ([`infer_files`]) or on every pair of
//! a KITTI-2015-layout folder ([`infer_folder`]): disparity, flows, camera motion, moving
//! regions and their 3D motion, and a picture of motion arrows.

use std::fmt;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix4, Vector3};
use serde::Serialize;

use super::input::resize_labels;
use super::motion::write_labels_png;
use super::pair::{depth_source_note, disparity_at_input_size, inference_settings, run_pair};
use super::{PipelineError, Result, failed, write_json_atomic};
use crate::data::kitti::{
    FlowMap, SceneFlowDataset, StereoQuad, read_calib_any, write_disp_png, write_flow_png,
};
use crate::eval::{
    FlowView, MotionConfig, MotionEstimate, ResizeMode, SegmentConfig, instance_motions, median,
    resize_flow, segment_residual_flow,
};
use crate::geometry::pose_vec_to_isometry;
use crate::train::runner::load_trained_phase;
use crate::vis::{INSTANCE_COLOURS, draw_arrow};

/// The four images and the calibration of one pair.
#[derive(Clone, Debug)]
pub struct PairFiles {
    /// Left image at t.
    pub left_t: PathBuf,
    /// Right image at t.
    pub right_t: PathBuf,
    /// Left image at t+1.
    pub left_t1: PathBuf,
    /// Right image at t+1.
    pub right_t1: PathBuf,
    /// Calibration file (KITTI calib_cam_to_cam or odometry calib.txt).
    pub calib: PathBuf,
}

/// How `infer` runs (the command line's `infer` options other than the inputs).
#[derive(Clone, Debug)]
pub struct InferOptions {
    /// Trained run folder.
    pub run: PathBuf,
    /// Which phase's best checkpoint; default the latest.
    pub phase: Option<u8>,
    /// Output folder.
    pub out: PathBuf,
    /// Frame interval in seconds, for speeds in m/s.
    pub dt: f64,
}

impl InferOptions {
    /// Errors (a usage error) unless the frame interval is a positive number.
    pub fn check(&self) -> Result<()> {
        if !(self.dt > 0.0 && self.dt.is_finite()) {
            return Err(PipelineError::Usage(format!(
                "--dt must be a positive number of seconds, got {}",
                self.dt
            )));
        }
        Ok(())
    }
}

/// `resflow infer --pairs DIR`: [`infer_files`] on every pair of a KITTI-2015-layout folder,
/// each into `OUT/NNNNNN/`, with `flow_total.png` and `disparity.png` also copied to
/// `OUT/flow/NNNNNN_10.png` and `OUT/disp_0/NNNNNN_10.png` (the layout `resflow score` reads).
pub fn infer_folder(dir: &Path, a: &InferOptions) -> Result<Vec<InferReport>> {
    let ds = SceneFlowDataset::open(dir)?;
    if ds.indices.is_empty() {
        return Err(failed(format!(
            "{}: no pairs (image_2/NNNNNN_10.png)",
            dir.display()
        )));
    }
    let (flow_dir, disp_dir) = (a.out.join("flow"), a.out.join("disp_0"));
    for d in [&flow_dir, &disp_dir] {
        std::fs::create_dir_all(d).map_err(PipelineError::io_at(d))?;
    }
    let mut reports = Vec::with_capacity(ds.indices.len());
    for &i in &ds.indices {
        let files = PairFiles {
            left_t: ds.image_path(i, 2, 10),
            right_t: ds.image_path(i, 3, 10),
            left_t1: ds.image_path(i, 2, 11),
            right_t1: ds.image_path(i, 3, 11),
            calib: ds.calib_path(i),
        };
        let one = InferOptions {
            out: a.out.join(format!("{i:06}")),
            ..a.clone()
        };
        let report = infer_files(&files, &one)?;
        for (file, to) in [("flow_total.png", &flow_dir), ("disparity.png", &disp_dir)] {
            let (src, dst) = (one.out.join(file), to.join(format!("{i:06}_10.png")));
            std::fs::copy(&src, &dst)
                .map_err(|e| failed(format!("{} → {}: {e}", src.display(), dst.display())))?;
        }
        reports.push(report);
    }
    Ok(reports)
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
pub fn infer_files(files: &PairFiles, a: &InferOptions) -> Result<InferReport> {
    a.check()?;
    let left_t = files.left_t.clone();
    let quad = StereoQuad::load([
        left_t.as_path(),
        files.right_t.as_path(),
        files.left_t1.as_path(),
        files.right_t1.as_path(),
    ])?;
    let calib = read_calib_any(&files.calib)?;
    let (cfg, mut sys, _checkpoint) = load_trained_phase(&a.run, a.phase)?;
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
    std::fs::create_dir_all(&a.out).map_err(PipelineError::io_at(&a.out))?;
    let mut files = Vec::new();
    let file = |name: &str| a.out.join(name);

    // Disparity.
    let disp_map = disparity_at_input_size(&out.disp_t, (w, h), (w0, h0))
        .map_err(PipelineError::eval_at(&left_t))?;
    write_disp_png(file("disparity.png"), &disp_map)?;
    crate::vis::disparity_to_image(&disp_map, None).save_png(file("disparity_color.png"))?;
    files.extend([file("disparity.png"), file("disparity_color.png")]);

    // Flows, at the input resolution, coloured on one scale.
    let to_input = |f: &[Vec<f32>; 2]| -> Result<FlowMap> {
        resize_flow(
            &FlowView::dense(w, h, &f[0], &f[1]),
            w0,
            h0,
            ResizeMode::default(),
        )
        .map_err(PipelineError::eval_at(&left_t))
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
        write_flow_png(&png, f)?;
        crate::vis::flow_to_image(f, Some(max_mag.max(1e-3))).save_png(&colour)?;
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
    let seg = segment_residual_flow(
        &residual,
        &out.depth_t,
        &out.calib.k(),
        Some(&out.warp_errors()),
        &seg_config,
    )
    .map_err(PipelineError::eval_at(&left_t))?;
    let config = MotionConfig {
        frame_interval_s: a.dt,
        estimator: cfg.motion_estimator,
        ..MotionConfig::default()
    };
    let motions = instance_motions(&out.scene(), &seg.labels, &config)
        .map_err(PipelineError::eval_at(&left_t))?;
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
    picture.save_png(file("motion_arrows.png"))?;
    files.push(file("motion_arrows.png"));

    Ok(InferReport {
        out: a.out.clone(),
        files,
        camera,
        motion,
    })
}
