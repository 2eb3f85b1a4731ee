//! The synthetic stereo-video generator: a procedural street scene seen by a moving stereo
//! rig, rendered by exact per-pixel ray casting, with exact ground truth at pixel centres —
//! disparity and depth at t and t+1, optical flow t→t+1 (and t+1→t) with occluded/non-occluded
//! masks from a real visibility test, instance maps of the moving cars, camera poses, and each
//! car's true 3D motion (SPEC §8).
//!
//! - [`render_pair`] gives one [`SynthPair`] in memory (tests, the training demo);
//!   [`render_pair_skip`] the same scene rendered `k` frames apart.
//! - [`generate`] writes a KITTI-2015-layout folder of pairs (`training/…`) and a
//!   KITTI-odometry-layout folder of sequences (`sequences/SS/…`, `poses/SS.txt`).
//!
//! Everything is a deterministic function of [`SynthConfig::seed`]: pair `i` is drawn from the
//! ChaCha8 stream `i + 1` of the seed, sequence `s` from stream `2³² + s` (the rig's drive of
//! [`SpeedProfile::Varied`] from that stream number with bit 63 set); rendering is a pure
//! function per pixel (rayon over rows does not change any value) and PNG/JSON encodings are
//! fixed, so the same configuration gives byte-identical files.

pub mod raycast;
pub mod scene;
pub mod texture;
pub mod verify;
mod writer;

use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::data::error::{DataError, Result};
use crate::data::image::ImageF32;
use crate::data::kitti::pose::relative_pose;
use crate::data::kitti::{Calib, DispMap, FlowMap, ObjMap, Pose};
pub use raycast::{Eye, RenderOptions, Rig};
pub use scene::{MotionKind, Scene};
pub use writer::{MotionFile, read_motion_json, write_motion_json, write_pair};

/// Configuration of the generator. `Default` gives a small demo-size dataset.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SynthConfig {
    /// Image width in pixels (default 208). KITTI's colour intrinsics (fx ≈ 721.5 at width
    /// 1242, cx ≈ 609.6) are scaled to it with the exact pixel-centre rule.
    pub width: usize,
    /// Image height in pixels (default 64; KITTI fy ≈ 721.5, cy ≈ 172.9 at height 375).
    pub height: usize,
    /// Number of KITTI-2015-layout pairs written under `training/` by [`generate`] (default 20).
    pub pairs: usize,
    /// Number of odometry-layout sequences written under `sequences/` (default 1).
    pub sequences: usize,
    /// Frames per sequence (default 20).
    pub frames: usize,
    /// Seed of every random choice (default 0).
    pub seed: u64,
    /// Stereo baseline in metres (default 0.54, KITTI's).
    pub baseline: f64,
    /// Fewest independently moving cars per scene (default 1).
    pub min_moving: usize,
    /// Most independently moving cars per scene (default 3).
    pub max_moving: usize,
    /// Range of the rig's forward speed, metres per frame (default 0.6–1.3, i.e. 6–13 m/s at
    /// KITTI's 10 Hz), with [`SpeedProfile::Constant`] (one speed per scene drawn from it);
    /// [`SpeedProfile::Varied`] has its own speeds (0–1.98 m/frame).
    pub camera_speed: (f64, f64),
    /// Largest amplitude of the rig's yaw oscillation in radians (pitch gets half, roll 30 %);
    /// default 0.02.
    pub max_rotation: f64,
    /// Fade texture detail of 2–4 pixels and finer with the pixel footprint (default true).
    /// Off: colours are exactly view-independent but far textures alias.
    pub antialias_textures: bool,
    /// Colour each pixel as the mean of an `n × n` grid of rays inside it (default 3; 1 =
    /// the centre ray only). This anti-aliases silhouettes so that bilinear warping works at
    /// object edges; all ground truth stays that of the exact pixel-centre ray.
    pub supersample: usize,
    /// Also write per-frame disparity, flow, instance maps and motion JSON for sequences
    /// (default true).
    pub sequence_ground_truth: bool,
    /// Seconds between frames, for `times.txt` and speeds (default 0.1, KITTI's).
    pub frame_interval: f64,
    /// Give every car (moving and parked) detailed surface texture (default true): shaded body
    /// panels with gaps, sills, bumpers, door handles and mirrors, side windows between
    /// pillars, windscreen and rear window, head and tail lights, licence plates, and wheels
    /// with tyre, rim and hub — all fixed to the car's own frame, so colours move with it.
    /// Off: the flat look of earlier versions (paint with ±10 % noise, a trim band and two
    /// seams), bit for bit the same images. The scene's geometry is the same either way.
    #[serde(default = "default_true")]
    pub car_texture: bool,
    /// Factor on the speed of every independently moving car (default 1.0, i.e. the
    /// generator's own speed ranges; allowed (0, 4]). Cars driving ahead, oncoming and
    /// crossing move `mover_speed_scale` times as far per frame; turning cars keep their
    /// angular rate on an arc of `mover_speed_scale` times the radius, so every car's true
    /// 3D motion (`centre_motion`, `speed_mps`) is scaled by exactly this factor. Where the
    /// cars are at time t = 0 does not change.
    #[serde(default = "default_one")]
    pub mover_speed_scale: f64,
    /// Relative weights of the kinds of the moving cars (default `None`: each scene cycles
    /// through the four kinds in a random order, so kinds repeat only beyond 4 cars). With
    /// weights, each moving car's kind is drawn independently with these probabilities
    /// (normalised by their sum), e.g. `{ oncoming: 1, crossing: 2 }` for two crossing cars
    /// to one oncoming on average; crossing and turning cars share the scene's side streets
    /// when there are more of them than streets.
    #[serde(default)]
    pub mover_weights: Option<MoverWeights>,
    /// How the rig's forward speed changes along a sequence (default
    /// [`SpeedProfile::Constant`], the behaviour of earlier versions, bit for bit).
    #[serde(default)]
    pub speed_profile: SpeedProfile,
}

/// How the stereo rig moves forward, for [`SynthConfig::speed_profile`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SpeedProfile {
    /// One forward speed per scene, drawn from [`SynthConfig::camera_speed`], with a small
    /// lateral sway and small yaw, pitch, roll and bounce oscillations over time (the
    /// generator's original behaviour; the same files, byte for byte).
    #[default]
    Constant,
    /// A drive whose speed changes within the sequence ([`scene::VariedDrive`]): cruising
    /// segments of 3–10 frames at speeds drawn from 0.1–1.98 m/frame, joined by
    /// accelerating and braking ramps (per scene, acceleration limit 0.04–0.15 m/frame² and
    /// braking limit 0.05–0.15 m/frame²), and with probability 0.35 a stop (speed exactly 0
    /// for 3–8 frame pairs; a third of the stops at frame 0, i.e. the rig starts at rest and
    /// sets off). The heading wanders gently: lateral offset `a·sin(f·s + φ)` along the
    /// distance `s`, heading amplitude 0.5°–5.5°, lateral amplitude ≤ 0.9 m (the rig stays in
    /// its lane), yaw rate from the wander ≤ 0.6° per metre (≤ 1.2°/frame at the top speed);
    /// the small yaw, pitch, roll and bounce oscillations of `Constant` become functions of
    /// the distance (one `Constant` frame per 2 m), so a stopped rig is exactly still.
    /// [`SynthConfig::camera_speed`] does not bound these speeds. The random choices come
    /// from a stream of their own (derived from the pair's or sequence's stream), so the rest
    /// of the scene draws the same numbers as with `Constant`; the scene differs only where
    /// it depends on the rig's path (its extent, the speed of the cars driving ahead, which
    /// is at least the rig's top speed). A 3-D camera displacement per frame never exceeds
    /// 2 m.
    Varied,
}

impl std::str::FromStr for SpeedProfile {
    type Err = DataError;

    /// `constant` or `varied`.
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "constant" => Ok(SpeedProfile::Constant),
            "varied" => Ok(SpeedProfile::Varied),
            other => Err(DataError::Config(format!(
                "speed profile {other:?}: expected constant or varied"
            ))),
        }
    }
}

/// Relative weights (≥ 0, not all 0) of the kinds of moving cars, for
/// [`SynthConfig::mover_weights`]. A missing field is 0.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MoverWeights {
    /// Weight of [`MotionKind::Ahead`] (driving ahead of the camera in its lane).
    pub ahead: f64,
    /// Weight of [`MotionKind::Oncoming`] (coming towards the camera in the other lane).
    pub oncoming: f64,
    /// Weight of [`MotionKind::Crossing`] (crossing the street at a side street).
    pub crossing: f64,
    /// Weight of [`MotionKind::Turning`] (turning on a circular arc).
    pub turning: f64,
}

impl MoverWeights {
    /// The weights in the order of [`MotionKind`]: ahead, oncoming, crossing, turning.
    pub fn as_array(&self) -> [f64; 4] {
        [self.ahead, self.oncoming, self.crossing, self.turning]
    }
}

fn default_true() -> bool {
    true
}

fn default_one() -> f64 {
    1.0
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            width: 208,
            height: 64,
            pairs: 20,
            sequences: 1,
            frames: 20,
            seed: 0,
            baseline: 0.54,
            min_moving: 1,
            max_moving: 3,
            camera_speed: (0.6, 1.3),
            max_rotation: 0.02,
            antialias_textures: true,
            supersample: 3,
            sequence_ground_truth: true,
            frame_interval: 0.1,
            car_texture: true,
            mover_speed_scale: 1.0,
            mover_weights: None,
            speed_profile: SpeedProfile::Constant,
        }
    }
}

impl SynthConfig {
    /// KITTI's colour calibration scaled to `width × height` (`fx·W/1242`, `fy·H/375`,
    /// `cx' = s·(cx + 0.5) − 0.5`) with this baseline.
    pub fn calib(&self) -> Calib {
        let k = Calib::KITTI_1242X375;
        let (sx, sy) = (self.width as f64 / 1242.0, self.height as f64 / 375.0);
        Calib {
            baseline: self.baseline,
            ..k.scaled(sx, sy, crate::data::kitti::CxRule::Exact)
        }
    }

    /// The rig (calibration and size).
    pub fn rig(&self) -> Rig {
        Rig {
            calib: self.calib(),
            width: self.width,
            height: self.height,
        }
    }

    /// The renderer's options.
    pub fn render_options(&self) -> RenderOptions {
        RenderOptions {
            antialias_textures: self.antialias_textures,
            supersample: self.supersample,
        }
    }

    /// Tangent of the smaller horizontal half field of view.
    pub fn fov_half_tan(&self) -> f64 {
        let c = self.calib();
        (c.cx + 0.5).min(self.width as f64 - 0.5 - c.cx) / c.fx
    }

    /// Checks the ranges. Errors with [`DataError::Config`].
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(DataError::Config(m));
        if self.width < 8 || self.height < 8 {
            return bad(format!(
                "image {}x{} is smaller than 8x8",
                self.width, self.height
            ));
        }
        if self.frames < 2 && self.sequences > 0 {
            return bad(format!(
                "sequences need at least 2 frames, got {}",
                self.frames
            ));
        }
        if !(self.baseline > 0.0 && self.baseline.is_finite()) {
            return bad(format!("baseline {} must be positive", self.baseline));
        }
        if self.min_moving > self.max_moving || self.max_moving > 8 {
            return bad(format!(
                "moving cars {}..={} (need min ≤ max ≤ 8)",
                self.min_moving, self.max_moving
            ));
        }
        let (a, b) = self.camera_speed;
        if !(a > 0.0 && a <= b && b < 5.0) {
            return bad(format!("camera speed range {a}..{b} m/frame"));
        }
        if !(self.max_rotation > 0.0 && self.max_rotation < 0.2) {
            return bad(format!(
                "max_rotation {} rad out of (0, 0.2)",
                self.max_rotation
            ));
        }
        if !(1..=8).contains(&self.supersample) {
            return bad(format!("supersample {} not in 1..=8", self.supersample));
        }
        if !(self.frame_interval > 0.0 && self.frame_interval.is_finite()) {
            return bad(format!("frame interval {}", self.frame_interval));
        }
        if !(self.mover_speed_scale > 0.0 && self.mover_speed_scale <= 4.0) {
            return bad(format!(
                "mover_speed_scale {} out of (0, 4]",
                self.mover_speed_scale
            ));
        }
        if let Some(w) = &self.mover_weights {
            let a = w.as_array();
            if a.iter().any(|x| !(x.is_finite() && *x >= 0.0)) || a.iter().sum::<f64>() <= 0.0 {
                return bad(format!(
                    "mover_weights {w:?}: need finite weights ≥ 0, not all 0"
                ));
            }
        }
        Ok(())
    }

    /// The random stream of pair `index`.
    pub fn pair_rng(&self, index: u64) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream(index + 1);
        rng
    }

    /// The random stream of sequence `s`.
    pub fn sequence_rng(&self, s: u64) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        rng.set_stream((1u64 << 32) + s);
        rng
    }
}

/// One camera (eye) at one time of a pair, with its exact ground truth on its own pixel grid.
#[derive(Clone, Debug)]
pub struct SynthView {
    /// The colour image, `3×H×W`, [0, 1].
    pub image: ImageF32,
    /// Depth (z along this eye's optical axis), metres, row-major `H·W`; `INFINITY` = sky.
    pub depth: Vec<f32>,
    /// Disparity `fx·B/depth` wherever the depth is finite. For a right view this is the
    /// right-aligned disparity (the point is at `x + d` in the left image).
    pub disp_occ: DispMap,
    /// `disp_occ` where the point is also visible in the other eye (non-occluded).
    pub disp_noc: DispMap,
    /// Instance ids of the moving cars (0 = static scene or sky).
    pub obj_map: ObjMap,
    /// Flow to the same eye at the pair's other time (t→t+1 for views at t, t+1→t for views
    /// at t+1); valid wherever the point is in front of that camera (also outside its image).
    pub flow_occ: FlowMap,
    /// `flow_occ` where the target lands inside `[0, W−1]×[0, H−1]` and is visible there.
    pub flow_noc: FlowMap,
    /// Disparity, at the other time, of the point seen here, on this grid (KITTI's
    /// `disp_occ_1` for the left view at t); valid where the point has finite depth then.
    pub disp_other_occ: DispMap,
    /// `disp_other_occ` where the flow is non-occluded and the point is visible in the other
    /// eye at the other time (KITTI's `disp_noc_1`).
    pub disp_other_noc: DispMap,
}

/// True motion of one moving car between t and t+1, in camera-t coordinates (SPEC §8):
/// a point `X` of the car (camera t) moves by
/// `M(X) = rotation·(X − centre_t) + centre_t + centre_motion − X`, which equals
/// `[R|T]⁻¹·X_{t+1} − X_t` with `[R|T]` the camera motion t→t+1.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObjectMotion {
    /// Instance id in `obj_map`.
    pub id: u16,
    /// How the car moves.
    pub kind: MotionKind,
    /// Centre of the car body at t, camera-t coordinates, metres.
    pub centre_t: [f64; 3],
    /// Motion of that centre, metres per frame, camera-t coordinates.
    pub centre_motion: [f64; 3],
    /// The car's rotation from t to t+1 in camera-t coordinates (row-major 3×3; identity
    /// unless turning).
    pub rotation: [[f64; 3]; 3],
    /// Angle of that rotation, radians per frame.
    pub rotation_angle: f64,
    /// `|centre_motion| / frame_interval`, metres per second.
    pub speed_mps: f64,
    /// Number of pixels of the car in the left image at t.
    pub pixels: usize,
}

impl ObjectMotion {
    /// The motion vector `M(X)` of a car point `X` given in camera-t coordinates.
    pub fn motion_of_point(&self, x: &Vector3<f64>) -> Vector3<f64> {
        let r = Matrix3::from_row_slice(&self.rotation.concat());
        let c = Vector3::from(self.centre_t);
        r * (x - c) + c + Vector3::from(self.centre_motion) - x
    }
}

/// A rendered stereo pair at times t and t+1 with all ground truth ("t+1" is the pair's second
/// time: t + k frames for a pair of [`render_pair_skip`] or [`render_scene_span`]).
#[derive(Clone, Debug)]
pub struct SynthPair {
    /// Calibration of the left camera and baseline.
    pub calib: Calib,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Left views at `[t, t+1]`.
    pub left: [SynthView; 2],
    /// Right views at `[t, t+1]`.
    pub right: [SynthView; 2],
    /// Left-camera-to-world at `[t, t+1]` (world = left camera at the scene's time 0).
    pub cam_to_world: [Pose; 2],
    /// `[R|T]_{t,t+1}`: maps left-camera-t points to left-camera-(t+1) points.
    pub pose_t_to_t1: Pose,
    /// The moving cars' true motions.
    pub objects: Vec<ObjectMotion>,
    /// Seconds between t and t+1 (`k` frame intervals for a pair `k` frames apart).
    pub frame_interval: f64,
}

impl SynthPair {
    /// `I^L_t`.
    pub fn left_t(&self) -> &ImageF32 {
        &self.left[0].image
    }
    /// `I^R_t`.
    pub fn right_t(&self) -> &ImageF32 {
        &self.right[0].image
    }
    /// `I^L_{t+1}`.
    pub fn left_t1(&self) -> &ImageF32 {
        &self.left[1].image
    }
    /// `I^R_{t+1}`.
    pub fn right_t1(&self) -> &ImageF32 {
        &self.right[1].image
    }
    /// KITTI `flow_occ` (left, t→t+1).
    pub fn flow_occ(&self) -> &FlowMap {
        &self.left[0].flow_occ
    }
    /// KITTI `flow_noc` (left, t→t+1).
    pub fn flow_noc(&self) -> &FlowMap {
        &self.left[0].flow_noc
    }
    /// KITTI `obj_map` (left, t).
    pub fn obj_map(&self) -> &ObjMap {
        &self.left[0].obj_map
    }
    /// The motion-JSON record of this pair.
    pub fn motion_file(&self) -> MotionFile {
        MotionFile::new(self)
    }
}

fn to_pose(iso: &Isometry3<f64>) -> Pose {
    iso.to_homogeneous()
}

fn disp_map(rig: &Rig, depth: &[f64], mask: Option<&[bool]>) -> DispMap {
    let mut d = DispMap::new(rig.width, rig.height);
    for i in 0..depth.len() {
        let ok = depth[i].is_finite() && mask.is_none_or(|m| m[i]);
        if ok {
            d.disp[i] = rig.calib.disparity_of_depth(depth[i]) as f32;
            d.valid[i] = true;
        }
    }
    d
}

fn flow_map(rig: &Rig, c: &raycast::Correspondence, noc: bool) -> FlowMap {
    let mut f = FlowMap::new(rig.width, rig.height);
    for i in 0..c.u.len() {
        if if noc { c.noc[i] } else { c.occ[i] } {
            f.u[i] = c.u[i] as f32;
            f.v[i] = c.v[i] as f32;
            f.valid[i] = true;
        }
    }
    f
}

/// Ground truth of `view` (rendered at time a, eye e) towards time b (snapshot `b`) and the
/// other eye `e'` (snapshots `a`, `b`).
fn view_gt(
    rig: &Rig,
    view: raycast::ViewRender,
    snap_a: &raycast::Snapshot,
    snap_b: &raycast::Snapshot,
) -> SynthView {
    let other = match view.eye {
        Eye::Left => Eye::Right,
        Eye::Right => Eye::Left,
    };
    let flow = raycast::correspond(&view, snap_b, view.eye, rig);
    let stereo = raycast::correspond(&view, snap_a, other, rig);
    let cross = raycast::correspond(&view, snap_b, other, rig);
    let other_noc: Vec<bool> = flow
        .noc
        .iter()
        .zip(&cross.noc)
        .map(|(a, b)| *a && *b)
        .collect();
    SynthView {
        disp_occ: disp_map(rig, &view.depth, None),
        disp_noc: disp_map(rig, &view.depth, Some(&stereo.noc)),
        obj_map: ObjMap {
            width: rig.width,
            height: rig.height,
            ids: view.owner.clone(),
        },
        flow_occ: flow_map(rig, &flow, false),
        flow_noc: flow_map(rig, &flow, true),
        disp_other_occ: disp_map(rig, &flow.depth_b, Some(&flow.occ)),
        disp_other_noc: disp_map(rig, &flow.depth_b, Some(&other_noc)),
        depth: view.depth.iter().map(|&z| z as f32).collect(),
        image: view.image,
    }
}

/// The true motion of each moving car between `t0` and `t1`, camera-`t0` coordinates.
pub fn object_motions(
    scene: &Scene,
    t0: f64,
    t1: f64,
    frame_interval: f64,
    obj_map: &ObjMap,
) -> Vec<ObjectMotion> {
    let c0 = scene.camera.pose(t0);
    scene
        .objects
        .iter()
        .map(|o| {
            let (o0, o1) = (o.trajectory.pose(t0), o.trajectory.pose(t1));
            // A = C0⁻¹·O1·O0⁻¹·C0 maps the car's points at t0 to t1 (camera-t0 coordinates).
            let a = c0.inverse() * o1 * o0.inverse() * c0;
            let centre = c0
                .inverse_transform_point(&(o0 * Point3::from(o.centre)))
                .coords;
            let moved = a.transform_point(&Point3::from(centre)).coords;
            let m = moved - centre;
            let r = a.rotation.to_rotation_matrix();
            let rm = r.matrix();
            ObjectMotion {
                id: o.id,
                kind: o.kind,
                centre_t: centre.into(),
                centre_motion: m.into(),
                rotation: [
                    [rm[(0, 0)], rm[(0, 1)], rm[(0, 2)]],
                    [rm[(1, 0)], rm[(1, 1)], rm[(1, 2)]],
                    [rm[(2, 0)], rm[(2, 1)], rm[(2, 2)]],
                ],
                rotation_angle: a.rotation.angle(),
                speed_mps: m.norm() / frame_interval,
                pixels: obj_map.ids.iter().filter(|&&i| i == o.id).count(),
            }
        })
        .collect()
}

/// Renders `scene` at times `t0` and `t0 + 1` (frames) with all ground truth.
pub fn render_scene_pair(
    scene: &Scene,
    rig: &Rig,
    t0: f64,
    opts: RenderOptions,
    frame_interval: f64,
) -> SynthPair {
    render_scene_span(scene, rig, t0, t0 + 1.0, opts, frame_interval)
}

/// Renders `scene` at times `t0` and `t1` (frames, any two times, e.g. `t1 = t0 + k` for a
/// pair `k` frames apart) with all ground truth between them: flow, disparity at both times,
/// the camera motion `[R|T]_{t0,t1}` and the cars' motions over the span. `interval` is the
/// seconds between `t0` and `t1` (the resulting [`SynthPair::frame_interval`]; the cars'
/// `speed_mps` divide by it).
pub fn render_scene_span(
    scene: &Scene,
    rig: &Rig,
    t0: f64,
    t1: f64,
    opts: RenderOptions,
    frame_interval: f64,
) -> SynthPair {
    let s0 = raycast::Snapshot::new(scene, t0);
    let s1 = raycast::Snapshot::new(scene, t1);
    let l0 = view_gt(
        rig,
        raycast::render_view(&s0, Eye::Left, rig, opts),
        &s0,
        &s1,
    );
    let r0 = view_gt(
        rig,
        raycast::render_view(&s0, Eye::Right, rig, opts),
        &s0,
        &s1,
    );
    let l1 = view_gt(
        rig,
        raycast::render_view(&s1, Eye::Left, rig, opts),
        &s1,
        &s0,
    );
    let r1 = view_gt(
        rig,
        raycast::render_view(&s1, Eye::Right, rig, opts),
        &s1,
        &s0,
    );
    let c0 = to_pose(&s0.cam_to_world);
    let c1 = to_pose(&s1.cam_to_world);
    let objects = object_motions(scene, t0, t1, frame_interval, &l0.obj_map);
    SynthPair {
        calib: rig.calib,
        width: rig.width,
        height: rig.height,
        left: [l0, l1],
        right: [r0, r1],
        cam_to_world: [c0, c1],
        pose_t_to_t1: relative_pose(&c0, &c1),
        objects,
        frame_interval,
    }
}

/// Pair `index` of the dataset `cfg` describes — the same pair [`generate`] writes as
/// `NNNNNN` (its own random scene, rendered at t = 0 and t+1 = 1).
pub fn render_pair(cfg: &SynthConfig, index: u64) -> Result<SynthPair> {
    cfg.validate()?;
    let mut rng = cfg.pair_rng(index);
    let scene = Scene::random(cfg, &mut rng, 2);
    Ok(render_scene_pair(
        &scene,
        &cfg.rig(),
        0.0,
        cfg.render_options(),
        cfg.frame_interval,
    ))
}

/// The frame pairs (n, n+1), n = 0 … frames − 2, of odometry sequence `q` of `cfg`: the scene
/// [`generate`] writes as `sequences/QQ/`, rendered in memory with exact ground truth.
pub fn render_sequence_pairs(cfg: &SynthConfig, q: u64) -> Result<Vec<SynthPair>> {
    cfg.validate()?;
    let mut rng = cfg.sequence_rng(q);
    let scene = Scene::random(cfg, &mut rng, cfg.frames);
    let rig = cfg.rig();
    Ok((0..cfg.frames.saturating_sub(1))
        .map(|n| {
            render_scene_pair(
                &scene,
                &rig,
                n as f64,
                cfg.render_options(),
                cfg.frame_interval,
            )
        })
        .collect())
}

/// Most frames [`render_pair_skip`] spans: the scene of a pair reaches 110 m beyond its
/// second frame, so even at 2 m/frame the view at t = 16 still has ≥ 78 m of street ahead.
pub const MAX_PAIR_SKIP: usize = 16;

/// Pair `index`'s scene (the same scene as [`render_pair`]'s) rendered at t = 0 and
/// t = `skip` (frames), with exact ground truth over the span: flow 0 → `skip` (both eyes,
/// both directions), disparity at both times, the camera motion `[R|T]_{0,skip}` (the
/// composition of the `skip` per-frame motions) and the cars' motions over the span
/// ([`SynthPair::frame_interval`] is `skip` frame intervals). `skip = 1` is [`render_pair`].
/// Errors with [`DataError::Config`] when `skip` is not in `1..=MAX_PAIR_SKIP`.
pub fn render_pair_skip(cfg: &SynthConfig, index: u64, skip: usize) -> Result<SynthPair> {
    if skip == 1 {
        return render_pair(cfg, index);
    }
    if !(1..=MAX_PAIR_SKIP).contains(&skip) {
        return Err(DataError::Config(format!(
            "frame skip {skip} not in 1..={MAX_PAIR_SKIP}"
        )));
    }
    cfg.validate()?;
    let mut rng = cfg.pair_rng(index);
    let scene = Scene::random(cfg, &mut rng, 2);
    Ok(render_scene_span(
        &scene,
        &cfg.rig(),
        0.0,
        skip as f64,
        cfg.render_options(),
        cfg.frame_interval * skip as f64,
    ))
}

/// What [`generate`] wrote, with the generator's self-check numbers averaged over the pairs.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SynthSummary {
    /// The output folder.
    pub out: PathBuf,
    /// Pairs written under `training/`.
    pub pairs: usize,
    /// Sequences written under `sequences/`.
    pub sequences: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Image size.
    pub width: usize,
    /// Image size.
    pub height: usize,
    /// Files written.
    pub files: usize,
    /// Mean fraction of pixels with non-occluded flow (`flow_noc` valid).
    pub noc_fraction: f64,
    /// Mean fraction of pixels on moving cars (`obj_map > 0`).
    pub moving_fraction: f64,
    /// Mean |flow| over `flow_noc` pixels, pixels.
    pub mean_flow: f64,
    /// Mean absolute photometric error of `I_t` vs `I_{t+1}` warped by the GT flow, on
    /// `flow_noc` pixels (8-bit images, [0, 1] units).
    pub mae_gt_flow: f64,
    /// The same with zero flow (the baseline the GT flow must beat).
    pub mae_zero_flow: f64,
}

/// Writes the dataset `cfg` describes under `out`: `cfg.pairs` pairs in the KITTI 2015 layout
/// (`training/…`, plus `training/motion/NNNNNN.json`) and `cfg.sequences` sequences of
/// `cfg.frames` frames in the KITTI odometry layout. `progress` prints one line per item to
/// stderr.
pub fn generate(cfg: &SynthConfig, out: &Path, progress: bool) -> Result<SynthSummary> {
    cfg.validate()?;
    let mut s = SynthSummary {
        out: out.to_path_buf(),
        pairs: cfg.pairs,
        sequences: cfg.sequences,
        frames: cfg.frames,
        width: cfg.width,
        height: cfg.height,
        files: 0,
        noc_fraction: 0.0,
        moving_fraction: 0.0,
        mean_flow: 0.0,
        mae_gt_flow: 0.0,
        mae_zero_flow: 0.0,
    };
    for i in 0..cfg.pairs {
        let pair = render_pair(cfg, i as u64)?;
        s.files += write_pair(&out.join("training"), i, &pair)?;
        let check = verify::flow_warp_check(
            &pair.left_t().quantized_u8(),
            &pair.left_t1().quantized_u8(),
            &pair.flow_noc().quantized(),
        );
        let n = (pair.width * pair.height) as f64;
        s.noc_fraction += check.pixels as f64 / n;
        s.moving_fraction += pair.obj_map().ids.iter().filter(|&&i| i > 0).count() as f64 / n;
        s.mean_flow += check.mean_flow;
        s.mae_gt_flow += check.mae_gt;
        s.mae_zero_flow += check.mae_zero;
        if progress {
            eprintln!(
                "synth: pair {}/{}: noc {:.1}%, MAE gt {:.4} vs zero {:.4}",
                i + 1,
                cfg.pairs,
                100.0 * check.pixels as f64 / n,
                check.mae_gt,
                check.mae_zero
            );
        }
    }
    if cfg.pairs > 0 {
        let k = cfg.pairs as f64;
        s.noc_fraction /= k;
        s.moving_fraction /= k;
        s.mean_flow /= k;
        s.mae_gt_flow /= k;
        s.mae_zero_flow /= k;
    }
    for q in 0..cfg.sequences {
        s.files += writer::write_sequence(cfg, out, q, progress)?;
    }
    Ok(s)
}
