//! Writing the generator's output in the KITTI layouts, and the motion JSON files.

use std::path::Path;

use super::raycast::{Eye, Snapshot, correspond, render_view};
use super::scene::Scene;
use super::{ObjectMotion, SynthConfig, SynthPair, disp_map, flow_map, object_motions};
use crate::data::error::{DataError, Result};
use crate::data::kitti::calib::write_text;
use crate::data::kitti::pose::{pose_to_vec, relative_pose};
use crate::data::kitti::{
    Calib, ObjMap, Pose, write_cam_to_cam, write_disp_png, write_flow_png, write_obj_map_png,
    write_odometry_calib, write_poses, write_times,
};

/// The contents of `motion/NNNNNN.json`: camera motion and the moving cars' true 3D motion
/// between t and t+1.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MotionFile {
    /// Human-readable statement of the conventions below.
    pub conventions: String,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Left colour camera intrinsics and baseline.
    pub calib: Calib,
    /// Seconds between t and t+1.
    pub frame_interval_s: f64,
    /// `[R|T]_{t,t+1}` (4×4 row-major): maps camera-t points to camera-(t+1) points.
    pub pose_t_to_t1: [[f64; 4]; 4],
    /// The same as `[tx, ty, tz, rx, ry, rz]`, `R = Rx·Ry·Rz`.
    pub pose_vec_t_to_t1: [f64; 6],
    /// Left camera to world at t (world = the scene's frame).
    pub cam_to_world_t: [[f64; 4]; 4],
    /// Left camera to world at t+1.
    pub cam_to_world_t1: [[f64; 4]; 4],
    /// Per moving car (ids as in `obj_map`).
    pub objects: Vec<ObjectMotion>,
}

const CONVENTIONS: &str = "KITTI camera frame (x right, y down, z forward), metres, per frame. \
pose_t_to_t1 maps camera-t points to camera-(t+1) points. For a car point X (camera t), \
M(X) = rotation*(X - centre_t) + centre_t + centre_motion - X = [R|T]^-1 X_{t+1} - X_t (SPEC 8).";

fn rows(p: &Pose) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = p[(r, c)];
        }
    }
    out
}

impl MotionFile {
    /// The record of a rendered pair.
    pub fn new(pair: &SynthPair) -> Self {
        Self::from_parts(
            &pair.calib,
            (pair.width, pair.height),
            pair.frame_interval,
            &pair.cam_to_world,
            pair.objects.clone(),
        )
    }

    /// The record from its parts (`c2w` = left camera to world at t and t+1).
    pub fn from_parts(
        calib: &Calib,
        size: (usize, usize),
        frame_interval: f64,
        c2w: &[Pose; 2],
        objects: Vec<ObjectMotion>,
    ) -> Self {
        let rel = relative_pose(&c2w[0], &c2w[1]);
        MotionFile {
            conventions: CONVENTIONS.to_string(),
            width: size.0,
            height: size.1,
            calib: *calib,
            frame_interval_s: frame_interval,
            pose_t_to_t1: rows(&rel),
            pose_vec_t_to_t1: pose_to_vec(&rel),
            cam_to_world_t: rows(&c2w[0]),
            cam_to_world_t1: rows(&c2w[1]),
            objects,
        }
    }

    /// `[R|T]_{t,t+1}` as a matrix.
    pub fn pose_t_to_t1(&self) -> Pose {
        Pose::from_fn(|r, c| self.pose_t_to_t1[r][c])
    }
}

/// Writes a motion JSON file (pretty, deterministic).
pub fn write_motion_json(path: impl AsRef<Path>, m: &MotionFile) -> Result<()> {
    let path = path.as_ref();
    let text = serde_json::to_string_pretty(m).map_err(|e| DataError::Json {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    write_text(path, &(text + "\n"))
}

/// Reads a motion JSON file.
pub fn read_motion_json(path: impl AsRef<Path>) -> Result<MotionFile> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, "motion JSON", e))?;
    serde_json::from_str(&text).map_err(|e| DataError::Json {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Writes pair `index` into the KITTI 2015 split folder `dir` (`…/training`); returns the
/// number of files written (13).
pub fn write_pair(dir: &Path, index: usize, pair: &SynthPair) -> Result<usize> {
    let name = |folder: &str| dir.join(folder).join(format!("{index:06}_10.png"));
    let l = &pair.left[0];
    pair.left_t().save_png(name("image_2"))?;
    pair.left_t1()
        .save_png(dir.join("image_2").join(format!("{index:06}_11.png")))?;
    pair.right_t().save_png(name("image_3"))?;
    pair.right_t1()
        .save_png(dir.join("image_3").join(format!("{index:06}_11.png")))?;
    write_flow_png(name("flow_occ"), &l.flow_occ)?;
    write_flow_png(name("flow_noc"), &l.flow_noc)?;
    write_disp_png(name("disp_occ_0"), &l.disp_occ)?;
    write_disp_png(name("disp_noc_0"), &l.disp_noc)?;
    write_disp_png(name("disp_occ_1"), &l.disp_other_occ)?;
    write_disp_png(name("disp_noc_1"), &l.disp_other_noc)?;
    write_obj_map_png(name("obj_map"), &l.obj_map)?;
    write_cam_to_cam(
        dir.join("calib_cam_to_cam").join(format!("{index:06}.txt")),
        &pair.calib,
        (pair.width, pair.height),
    )?;
    write_motion_json(
        dir.join("motion").join(format!("{index:06}.json")),
        &pair.motion_file(),
    )?;
    Ok(13)
}

/// Renders and writes odometry sequence `q` (`sequences/QQ/…`, `poses/QQ.txt`); returns the
/// number of files written.
pub(super) fn write_sequence(
    cfg: &SynthConfig,
    out: &Path,
    q: usize,
    progress: bool,
) -> Result<usize> {
    let mut rng = cfg.sequence_rng(q as u64);
    let scene = Scene::random(cfg, &mut rng, cfg.frames);
    let rig = cfg.rig();
    let id = format!("{q:02}");
    let dir = out.join("sequences").join(&id);
    let mut files = 0;
    write_odometry_calib(dir.join("calib.txt"), &rig.calib)?;
    let times: Vec<f64> = (0..cfg.frames)
        .map(|n| n as f64 * cfg.frame_interval)
        .collect();
    write_times(dir.join("times.txt"), &times)?;
    let c0 = scene.camera.pose(0.0).to_homogeneous();
    let poses: Vec<Pose> = (0..cfg.frames)
        .map(|n| relative_pose(&scene.camera.pose(n as f64).to_homogeneous(), &c0))
        .collect();
    write_poses(out.join("poses").join(format!("{id}.txt")), &poses)?;
    files += 3;
    for n in 0..cfg.frames {
        let stem = format!("{n:06}");
        let png = |folder: &str| dir.join(folder).join(format!("{stem}.png"));
        let snap = Snapshot::new(&scene, n as f64);
        let l = render_view(&snap, Eye::Left, &rig, cfg.render_options());
        let r = render_view(&snap, Eye::Right, &rig, cfg.render_options());
        l.image.save_png(png("image_2"))?;
        r.image.save_png(png("image_3"))?;
        files += 2;
        if cfg.sequence_ground_truth {
            let stereo = correspond(&l, &snap, Eye::Right, &rig);
            write_disp_png(png("disp_occ_0"), &disp_map(&rig, &l.depth, None))?;
            write_disp_png(
                png("disp_noc_0"),
                &disp_map(&rig, &l.depth, Some(&stereo.noc)),
            )?;
            let obj = ObjMap {
                width: rig.width,
                height: rig.height,
                ids: l.owner.clone(),
            };
            write_obj_map_png(png("obj_map"), &obj)?;
            files += 3;
            if n + 1 < cfg.frames {
                let t1 = (n + 1) as f64;
                let snap1 = Snapshot::new(&scene, t1);
                let flow = correspond(&l, &snap1, Eye::Left, &rig);
                write_flow_png(png("flow_occ"), &flow_map(&rig, &flow, false))?;
                write_flow_png(png("flow_noc"), &flow_map(&rig, &flow, true))?;
                let objects = object_motions(&scene, n as f64, t1, cfg.frame_interval, &obj);
                let c2w = [
                    snap.cam_to_world.to_homogeneous(),
                    snap1.cam_to_world.to_homogeneous(),
                ];
                let m = MotionFile::from_parts(
                    &rig.calib,
                    (rig.width, rig.height),
                    cfg.frame_interval,
                    &c2w,
                    objects,
                );
                write_motion_json(dir.join("motion").join(format!("{stem}.json")), &m)?;
                files += 3;
            }
        }
        if progress {
            eprintln!("synth: sequence {id} frame {}/{}", n + 1, cfg.frames);
        }
    }
    Ok(files)
}
