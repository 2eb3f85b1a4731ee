//! Training batches of consecutive stereo pairs `(I^L_t, I^R_t, I^L_{t+1}, I^R_{t+1})` with K
//! and the baseline, from KITTI raw drives, odometry sequences, KITTI-2015-layout folders
//! (real or synthetic) or synthetic pairs rendered on the fly.
//!
//! - Resizing to the training resolution scales the intrinsics: `fx' = sx·fx`, `fy' = sy·fy`
//!   and, by default, the exact pixel-centre rule `cx' = sx·(cx + 0.5) − 0.5`
//!   ([`CxRule::Exact`]; [`CxRule::SfmLearner`] gives SfMLearner's `cx' = sx·cx`). Images are
//!   area-averaged when shrinking and bilinearly interpolated otherwise.
//! - Augmentation (SPEC §1): a stereo-aware horizontal flip (both images mirrored, left and
//!   right swapped so disparities stay positive, `cx → W − 1 − cx`), time reversal (t and t+1
//!   swapped), and an optional colour jitter applied identically to all four images (so
//!   brightness constancy between them is kept).
//! - Determinism: the epoch's order is a ChaCha8 shuffle of `(seed, epoch)`; each item's
//!   augmentation is drawn from its own ChaCha8 stream of `(seed, epoch, item)`, so batches do
//!   not depend on thread timing. Batches are assembled on a background thread and handed over
//!   through a bounded channel (`prefetch` batches ahead).
//! - Frame skipping (`LoaderConfig::frame_skip_max = K > 1`, training only): each sample's
//!   pair is `(t, t+k)` with `k` drawn uniformly from `1..=K` from a ChaCha8 stream of its own
//!   `(seed, epoch, item)` (so batches stay a pure function of `(seed, epoch, batch)`, and
//!   `K = 1` draws nothing: the same batches as without the option). Synthetic pairs render
//!   their own scene at 0 and `k` with all ground truth exact over the span (flow, disparity
//!   at both times, the camera motion `[R|T]_{t,t+k}`, the composition of the `k` per-frame
//!   motions); frame sources (raw drives, odometry sequences) join `k` consecutive pairs of
//!   one sequence (`k` is shortened near a sequence's end); KITTI-2015-layout pairs have no
//!   further frames and always give `k = 1`. [`SampleMeta::frame_skip`] records the `k` used.
//! - [`Dataset::split`] assigns whole groups (a raw drive, an odometry sequence, a scene-flow
//!   pair, a synthetic pair) to either train or validation, never both.
//! - [`Batch`] holds plain `Vec<f32>` arrays with their shapes; [`Batch::to_tensors`] gives
//!   the same as [`Tensor`]s.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, sync_channel};
use std::sync::{Arc, Mutex, OnceLock};
use std::thread::JoinHandle;

use nalgebra::Matrix4;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::error::{DataError, Result};
use super::image::ImageF32;
use super::kitti::{
    Calib, CxRule, DispKind, DispMap, FlowMap, ObjMap, OdometrySequence, SceneFlowDataset,
    StereoQuad, check_size, list_raw_drives, list_sequences,
};
use super::synth::{MAX_PAIR_SKIP, SynthConfig, render_pair, render_pair_skip};
use crate::tensor::Tensor;

/// Where training pairs come from.
#[derive(Clone, Debug, PartialEq)]
pub enum Source {
    /// KITTI raw: `root/DATE/DATE_drive_NNNN_sync/…`; every consecutive frame pair of every
    /// drive. Group = drive.
    RawDrives {
        /// The folder holding the `DATE` folders.
        root: PathBuf,
    },
    /// KITTI odometry (or the generator's sequences): `root/sequences/SS/…`; consecutive
    /// frame pairs. Group = sequence.
    Odometry {
        /// The folder holding `sequences/` (and `poses/`).
        root: PathBuf,
        /// Sequence ids to use; empty = all.
        sequences: Vec<String>,
    },
    /// A KITTI-2015-layout split (`root/training` or `root` itself): pairs `_10` → `_11`,
    /// with `disp_occ_0` / `flow_occ` ground truth when present. Group = pair.
    SceneFlow {
        /// The KITTI 2015 root or its split folder.
        root: PathBuf,
    },
    /// Synthetic pairs `0..pairs` of `config`, rendered on the fly (all ground truth for both
    /// eyes and both directions, so flips and reversals keep it). Group = pair.
    Synthetic {
        /// Generator configuration (its size is the source resolution).
        config: SynthConfig,
        /// Number of pairs.
        pairs: usize,
        /// Keep each rendered pair in memory after its first use (about 1 MB per pair at
        /// 208×64) instead of rendering it again every epoch; with frame skipping, also each
        /// `(pair, k)` rendered (one more such copy per distinct `k` a pair is drawn with).
        cache: bool,
    },
}

#[derive(Clone, Debug)]
enum ItemKind {
    Frames {
        paths: [PathBuf; 4],
        expected: Option<(usize, usize)>,
        calib: Calib,
    },
    SceneFlow {
        ds: Arc<SceneFlowDataset>,
        index: usize,
    },
    Synth {
        config: Arc<SynthConfig>,
        index: u64,
        cache: Option<Arc<SynthCache>>,
    },
}

/// The rendered samples of one synthetic pair: `(0, 1)`, and `(0, k)` by `k ≥ 2`.
#[derive(Debug, Default)]
struct SynthCache {
    pair: OnceLock<RawSample>,
    skipped: Mutex<BTreeMap<usize, Arc<OnceLock<RawSample>>>>,
}

/// One consecutive stereo pair of a source.
#[derive(Clone, Debug)]
pub struct Item {
    /// The split group (drive, sequence or pair) it belongs to.
    pub group: String,
    kind: ItemKind,
}

/// An indexed list of stereo pairs.
#[derive(Clone, Debug, Default)]
pub struct Dataset {
    items: Vec<Item>,
}

impl Dataset {
    /// Indexes every pair of every source (reading calibrations and listing frames now, images
    /// later). Errors from the KITTI readers (missing files, malformed calibration, …).
    pub fn open(sources: &[Source]) -> Result<Dataset> {
        let mut items = Vec::new();
        for s in sources {
            match s {
                Source::RawDrives { root } => {
                    for d in list_raw_drives(root)? {
                        for i in 0..d.frames.len().saturating_sub(1) {
                            items.push(Item {
                                group: format!("raw:{}", d.name),
                                kind: ItemKind::Frames {
                                    paths: [
                                        d.left_path(i),
                                        d.right_path(i),
                                        d.left_path(i + 1),
                                        d.right_path(i + 1),
                                    ],
                                    expected: Some(d.image_size),
                                    calib: d.calib,
                                },
                            });
                        }
                    }
                }
                Source::Odometry { root, sequences } => {
                    let ids = if sequences.is_empty() {
                        list_sequences(root)?
                    } else {
                        sequences.clone()
                    };
                    for id in ids {
                        let q = OdometrySequence::open(root, &id)?;
                        for i in 0..q.frames.len().saturating_sub(1) {
                            items.push(Item {
                                group: format!("odometry:{}:{id}", root.display()),
                                kind: ItemKind::Frames {
                                    paths: [
                                        q.left_path(i),
                                        q.right_path(i),
                                        q.left_path(i + 1),
                                        q.right_path(i + 1),
                                    ],
                                    expected: None,
                                    calib: q.calib,
                                },
                            });
                        }
                    }
                }
                Source::SceneFlow { root } => {
                    let ds = Arc::new(SceneFlowDataset::open(root)?);
                    for &index in &ds.indices {
                        items.push(Item {
                            group: format!("sceneflow:{}:{index:06}", ds.dir.display()),
                            kind: ItemKind::SceneFlow {
                                ds: Arc::clone(&ds),
                                index,
                            },
                        });
                    }
                }
                Source::Synthetic {
                    config,
                    pairs,
                    cache,
                } => {
                    config.validate()?;
                    let config = Arc::new(config.clone());
                    for index in 0..*pairs as u64 {
                        items.push(Item {
                            group: format!("synth:{}:{index}", config.seed),
                            kind: ItemKind::Synth {
                                config: Arc::clone(&config),
                                index,
                                cache: cache.then(|| Arc::new(SynthCache::default())),
                            },
                        });
                    }
                }
            }
        }
        Ok(Dataset { items })
    }

    /// Number of pairs.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// The pairs.
    pub fn items(&self) -> &[Item] {
        &self.items
    }

    /// The distinct groups, sorted.
    pub fn groups(&self) -> Vec<String> {
        let mut g: Vec<String> = self.items.iter().map(|i| i.group.clone()).collect();
        g.sort();
        g.dedup();
        g
    }

    /// `(train, validation)`: the items of the groups in `val_groups` go to validation, the
    /// rest to train.
    pub fn split_by_groups(&self, val_groups: &[String]) -> (Dataset, Dataset) {
        let (val, train): (Vec<Item>, Vec<Item>) = self
            .items
            .iter()
            .cloned()
            .partition(|i| val_groups.contains(&i.group));
        (Dataset { items: train }, Dataset { items: val })
    }

    /// `(train, validation)` with about `val_fraction` of the groups (at least one, at most
    /// all but one) drawn by a ChaCha8 shuffle of `seed`. No group is in both.
    /// Errors when `val_fraction` is outside (0, 1) or there are fewer than two groups.
    pub fn split(&self, val_fraction: f64, seed: u64) -> Result<(Dataset, Dataset)> {
        if !(val_fraction > 0.0 && val_fraction < 1.0) {
            return Err(DataError::Config(format!(
                "validation fraction {val_fraction} not in (0, 1)"
            )));
        }
        let mut groups = self.groups();
        if groups.len() < 2 {
            return Err(DataError::Config(format!(
                "cannot split {} group(s) into train and validation without sharing one",
                groups.len()
            )));
        }
        groups.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let n = ((groups.len() as f64 * val_fraction).round() as usize).clamp(1, groups.len() - 1);
        Ok(self.split_by_groups(&groups[..n]))
    }

    /// Loads item `i` at its source resolution with the ground truth it has.
    pub fn load_raw(&self, i: usize, with_gt: bool) -> Result<RawSample> {
        let item = self.items.get(i).ok_or_else(|| {
            DataError::Config(format!(
                "item {i} out of range (dataset has {})",
                self.items.len()
            ))
        })?;
        match &item.kind {
            ItemKind::Frames {
                paths,
                expected,
                calib,
            } => {
                let q = StereoQuad::load([&paths[0], &paths[1], &paths[2], &paths[3]])?;
                if let Some(e) = expected {
                    check_size(&paths[0], "S_rect_02 of calib_cam_to_cam.txt", *e, q.size())?;
                }
                Ok(RawSample::from_quad(q, *calib))
            }
            ItemKind::SceneFlow { ds, index } => {
                let q = ds.load_images(*index)?;
                let size = Some(q.size());
                let calib = ds.load_calib(*index)?;
                let mut s = RawSample::from_quad(q, calib);
                if with_gt {
                    if ds.dir.join(DispKind::Occ0.folder()).is_dir() {
                        s.disp[0][0] = Some(ds.load_disp(*index, DispKind::Occ0, size)?);
                    }
                    if ds.dir.join(DispKind::Occ1.folder()).is_dir() {
                        s.disp[0][1] = Some(ds.load_disp(*index, DispKind::Occ1, size)?);
                    }
                    if ds.dir.join("flow_occ").is_dir() {
                        s.flow[0][0] = Some(ds.load_flow(*index, true, size)?);
                    }
                    if ds.dir.join("obj_map").is_dir() {
                        s.obj_map[0][0] = Some(ds.load_obj_map(*index, size)?);
                    }
                }
                Ok(s)
            }
            ItemKind::Synth {
                config,
                index,
                cache,
            } => match cache {
                Some(c) => {
                    let cell = &c.pair;
                    if let Some(s) = cell.get() {
                        return Ok(s.clone());
                    }
                    let s = synth_raw(config, *index, 1)?;
                    Ok(cell.get_or_init(|| s).clone())
                }
                None => synth_raw(config, *index, 1),
            },
        }
    }

    /// Whether items `a` and `b` are consecutive pairs of one frame sequence (`b` starts at
    /// the frame where `a` ends).
    fn chained(&self, a: usize, b: usize) -> bool {
        let (Some(x), Some(y)) = (self.items.get(a), self.items.get(b)) else {
            return false;
        };
        match (&x.kind, &y.kind) {
            (ItemKind::Frames { paths: p, .. }, ItemKind::Frames { paths: q, .. }) => {
                x.group == y.group && p[2] == q[0] && p[3] == q[1]
            }
            _ => false,
        }
    }

    /// The largest frame skip `k' ≤ k` item `i` can give (at least 1): `k` for a synthetic
    /// pair (its scene rendered at 0 and `k`); for raw drives and odometry sequences the
    /// number of consecutive pairs of the item's sequence, from it on, up to `k`; 1 for a
    /// KITTI-2015-layout pair (no further frames) or an index out of range.
    pub fn available_skip(&self, i: usize, k: usize) -> usize {
        match self.items.get(i).map(|it| &it.kind) {
            Some(ItemKind::Synth { .. }) => k.max(1),
            Some(ItemKind::Frames { .. }) => {
                let mut j = 1;
                while j < k && self.chained(i + j - 1, i + j) {
                    j += 1;
                }
                j
            }
            _ => 1,
        }
    }

    /// Loads item `i` as the pair `(t, t+k)` at its source resolution, with the ground truth
    /// the source has for that span: a synthetic pair rendered at 0 and `k` (flow over the
    /// span, disparity at both times, the camera motion `[R|T]_{t,t+k}`, all exact); for a
    /// frame sequence the images at `t` of item `i` and at `t+1` of item `i + k − 1` (no
    /// ground truth, as for `k = 1`). `k = 1` is [`Dataset::load_raw`]. Errors when the item
    /// cannot skip `k` frames ([`Dataset::available_skip`]) or `k` exceeds
    /// [`MAX_PAIR_SKIP`], and with the readers' errors.
    pub fn load_raw_skip(&self, i: usize, k: usize, with_gt: bool) -> Result<RawSample> {
        if k <= 1 {
            return self.load_raw(i, with_gt);
        }
        let avail = self.available_skip(i, k);
        if k > MAX_PAIR_SKIP || avail < k {
            return Err(DataError::Config(format!(
                "item {i} cannot skip {k} frames (at most {})",
                avail.min(MAX_PAIR_SKIP)
            )));
        }
        match &self.items[i].kind {
            ItemKind::Frames {
                paths,
                expected,
                calib,
            } => {
                let ItemKind::Frames { paths: last, .. } = &self.items[i + k - 1].kind else {
                    unreachable!("available_skip chains frame items only");
                };
                let q = StereoQuad::load([&paths[0], &paths[1], &last[2], &last[3]])?;
                if let Some(e) = expected {
                    check_size(&paths[0], "S_rect_02 of calib_cam_to_cam.txt", *e, q.size())?;
                }
                Ok(RawSample::from_quad(q, *calib))
            }
            ItemKind::Synth {
                config,
                index,
                cache,
            } => match cache {
                Some(c) => {
                    let cell = {
                        let mut m = c.skipped.lock().unwrap_or_else(|e| e.into_inner());
                        Arc::clone(m.entry(k).or_default())
                    };
                    if let Some(s) = cell.get() {
                        return Ok(s.clone());
                    }
                    let s = synth_raw(config, *index, k)?;
                    Ok(cell.get_or_init(|| s).clone())
                }
                None => synth_raw(config, *index, k),
            },
            ItemKind::SceneFlow { .. } => unreachable!("available_skip is 1 for scene-flow pairs"),
        }
    }
}

/// Renders synthetic pair `index` at 0 and `k` with the ground truth of both eyes and both
/// directions.
fn synth_raw(config: &SynthConfig, index: u64, k: usize) -> Result<RawSample> {
    let p = if k == 1 {
        render_pair(config, index)?
    } else {
        render_pair_skip(config, index, k)?
    };
    let [l0, l1] = p.left;
    let [r0, r1] = p.right;
    Ok(RawSample {
        images: [[l0.image, l1.image], [r0.image, r1.image]],
        calib: p.calib,
        disp: [
            [Some(l0.disp_occ), Some(l1.disp_occ)],
            [Some(r0.disp_occ), Some(r1.disp_occ)],
        ],
        flow: [
            [Some(l0.flow_occ), Some(l1.flow_occ)],
            [Some(r0.flow_occ), Some(r1.flow_occ)],
        ],
        obj_map: [
            [Some(l0.obj_map), Some(l1.obj_map)],
            [Some(r0.obj_map), Some(r1.obj_map)],
        ],
        pose: Some(p.pose_t_to_t1),
    })
}

/// A pair at its source resolution, indexed `[eye][time]` (eye 0 = left, 1 = right; time 0 =
/// t, 1 = t+1, or t+k for a pair `k` frames apart: [`Dataset::load_raw_skip`]). `flow[e][k]` goes from time `k` to the other time, in eye `e`; a right-eye
/// disparity is right-aligned.
#[derive(Clone, Debug)]
pub struct RawSample {
    /// Images `[eye][time]`.
    pub images: [[ImageF32; 2]; 2],
    /// Left-camera calibration.
    pub calib: Calib,
    /// Disparity ground truth `[eye][time]`, where available.
    pub disp: [[Option<DispMap>; 2]; 2],
    /// Flow ground truth `[eye][time]` (to the other time), where available.
    pub flow: [[Option<FlowMap>; 2]; 2],
    /// Moving-object instance ids `[eye][time]` (KITTI `obj_map`, 0 = static), where
    /// available: they split flow errors into background and foreground.
    pub obj_map: [[Option<ObjMap>; 2]; 2],
    /// Ground-truth camera motion `[R|T]_{t,t+1}` of the left camera (maps left-camera-t
    /// points to left-camera-(t+1) points; for a pair `k` frames apart `[R|T]_{t,t+k}`, the
    /// composition of the `k` per-frame motions), where the source has it (the generator).
    pub pose: Option<Matrix4<f64>>,
}

impl RawSample {
    /// Drops the per-pixel ground truth (disparity, flow, object maps), which a loader
    /// without `with_gt` would otherwise resize for every sample; the camera motion stays
    /// (it is 16 numbers, and pose metrics use it).
    pub fn clear_ground_truth_maps(&mut self) {
        self.disp = Default::default();
        self.flow = Default::default();
        self.obj_map = Default::default();
    }

    fn from_quad(q: StereoQuad, calib: Calib) -> Self {
        RawSample {
            images: [[q.left_t, q.left_t1], [q.right_t, q.right_t1]],
            calib,
            disp: [[None, None], [None, None]],
            flow: [[None, None], [None, None]],
            obj_map: [[None, None], [None, None]],
            pose: None,
        }
    }
}

/// The camera motion `[R|T]_{t,t+1}` of the sample's left camera after augmentation `a`,
/// from the original left camera's `pose` and the baseline `b` (metres). A flip makes the
/// old right camera the new left one, mirrored: with `B` the change of coordinates from the
/// left camera to the right one (`x_R = x_L − b`) and `S = diag(−1, 1, 1, 1)` the mirror,
/// the motion becomes `S·B·T·B⁻¹·S`; a time reversal inverts it.
pub fn augmented_pose(pose: &Matrix4<f64>, baseline: f64, a: &Augment) -> Matrix4<f64> {
    let mut t = *pose;
    if a.flip {
        let mut bm = Matrix4::identity();
        bm[(0, 3)] = -baseline;
        let mut bi = Matrix4::identity();
        bi[(0, 3)] = baseline;
        let s = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, 1.0, 1.0, 1.0));
        t = s * bm * t * bi * s;
    }
    if a.reverse {
        t = t.try_inverse().expect("a rigid transform is invertible");
    }
    t
}

/// Photometric jitter ranges, applied identically to the four images of a sample.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ColorJitter {
    /// Brightness factor drawn from `[1 − b, 1 + b]`.
    pub brightness: f64,
    /// Contrast factor (around the mean grey) from `[1 − c, 1 + c]`.
    pub contrast: f64,
    /// Saturation factor (around the per-pixel grey) from `[1 − s, 1 + s]`.
    pub saturation: f64,
    /// Gamma from `[1 − g, 1 + g]`.
    pub gamma: f64,
}

impl Default for ColorJitter {
    fn default() -> Self {
        ColorJitter {
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            gamma: 0.1,
        }
    }
}

/// The drawn jitter factors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JitterParams {
    /// Brightness factor.
    pub brightness: f32,
    /// Contrast factor.
    pub contrast: f32,
    /// Saturation factor.
    pub saturation: f32,
    /// Gamma.
    pub gamma: f32,
}

/// The augmentation of one sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Augment {
    /// Stereo-aware horizontal flip.
    pub flip: bool,
    /// Swap t and t+1.
    pub reverse: bool,
    /// Colour jitter, if any.
    pub jitter: Option<JitterParams>,
}

impl Augment {
    /// No augmentation.
    pub const NONE: Augment = Augment {
        flip: false,
        reverse: false,
        jitter: None,
    };
}

/// Loader configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct LoaderConfig {
    /// Training width (default 416).
    pub width: usize,
    /// Training height (default 128).
    pub height: usize,
    /// Samples per batch (default 4, SPEC §7).
    pub batch_size: usize,
    /// Seed of order and augmentation (default 0).
    pub seed: u64,
    /// Shuffle each epoch (default true).
    pub shuffle: bool,
    /// Drop a last incomplete batch (default true).
    pub drop_last: bool,
    /// Probability of the stereo-aware flip (default 0.5).
    pub flip_prob: f64,
    /// Probability of time reversal (default 0.5).
    pub reverse_prob: f64,
    /// Optional colour jitter (default none).
    pub color_jitter: Option<ColorJitter>,
    /// Principal-point rule when resizing (default exact).
    pub cx_rule: CxRule,
    /// Batches prepared ahead by the background thread (default 2).
    pub prefetch: usize,
    /// Put ground-truth disparity and flow (where the source has them) into batches
    /// (default false).
    pub with_gt: bool,
    /// Largest frame skip `K` (default 1 = consecutive frames, as without the option; at
    /// most [`MAX_PAIR_SKIP`], checked by [`Loader::new`]): each sample's pair is `(t, t+k)`
    /// with `k` uniform in `1..=K` (see the module docs; for training — a validation loader
    /// keeps 1, so that its metrics are on consecutive frames).
    pub frame_skip_max: usize,
}

/// The default of [`LoaderConfig::frame_skip_max`] (and of the training configuration's
/// `frame_skip_max` key): 1.
pub(crate) fn default_frame_skip_max() -> usize {
    1
}

impl Default for LoaderConfig {
    fn default() -> Self {
        LoaderConfig {
            width: 416,
            height: 128,
            batch_size: 4,
            seed: 0,
            shuffle: true,
            drop_last: true,
            flip_prob: 0.5,
            reverse_prob: 0.5,
            color_jitter: None,
            cx_rule: CxRule::Exact,
            prefetch: 2,
            with_gt: false,
            frame_skip_max: default_frame_skip_max(),
        }
    }
}

/// Where a sample came from and how it was augmented.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleMeta {
    /// Dataset item index.
    pub item: usize,
    /// Its group.
    pub group: String,
    /// The augmentation applied.
    pub augment: Augment,
    /// Frames between the pair's two images (1 = consecutive frames; `k` for `(t, t+k)`).
    pub frame_skip: usize,
}

/// One training sample at the training resolution.
#[derive(Clone, Debug)]
pub struct Sample {
    /// `I^L_t`.
    pub left_t: ImageF32,
    /// `I^R_t`.
    pub right_t: ImageF32,
    /// `I^L_{t+1}`.
    pub left_t1: ImageF32,
    /// `I^R_{t+1}`.
    pub right_t1: ImageF32,
    /// Intrinsics at this resolution (after the flip, if any) and baseline.
    pub calib: Calib,
    /// Ground-truth disparity of `left_t` (values in pixels of this resolution), if requested
    /// and available.
    pub disp: Option<DispMap>,
    /// Ground-truth disparity of `left_t1`, if requested and available (depth at t+1 for
    /// training with ground-truth depth).
    pub disp_t1: Option<DispMap>,
    /// Ground-truth flow `left_t → left_t1`, if requested and available.
    pub flow: Option<FlowMap>,
    /// Moving-object instance ids of `left_t` (0 = static), row-major `H·W`, if requested
    /// and available.
    pub obj_map: Option<Vec<u32>>,
    /// Ground-truth camera motion `[R|T]_{t,t+1}` of this sample's left camera (after the
    /// augmentation, [`augmented_pose`]), where the source has it. `left_t1` is the image
    /// [`SampleMeta::frame_skip`] frames after `left_t` (before a time reversal).
    pub pose: Option<Matrix4<f64>>,
    /// Provenance.
    pub meta: SampleMeta,
}

fn resize_image(img: &ImageF32, w: usize, h: usize) -> ImageF32 {
    if img.width == w && img.height == h {
        img.clone()
    } else if w <= img.width && h <= img.height {
        img.resize_area(w, h)
    } else {
        img.resize_bilinear(w, h)
    }
}

fn apply_jitter(img: &mut ImageF32, j: &JitterParams, mean: f32) {
    let n = img.pixels();
    for i in 0..n {
        let mut rgb = [img.data[i], img.data[n + i], img.data[2 * n + i]];
        let grey = 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2];
        for v in rgb.iter_mut() {
            let mut x = grey + (*v - grey) * j.saturation;
            x = mean + (x - mean) * j.contrast;
            x *= j.brightness;
            *v = x.clamp(0.0, 1.0).powf(j.gamma);
        }
        img.data[i] = rgb[0];
        img.data[n + i] = rgb[1];
        img.data[2 * n + i] = rgb[2];
    }
}

/// Applies augmentation `a` to `raw` and resizes to `w × h` (see the module docs).
pub fn augment_and_resize(
    raw: &RawSample,
    a: &Augment,
    w: usize,
    h: usize,
    rule: CxRule,
) -> Sample {
    // New left = old right when flipped; new t = old t+1 when reversed.
    let eye_l = usize::from(a.flip);
    let eye_r = 1 - eye_l;
    let (t0, t1) = if a.reverse { (1, 0) } else { (0, 1) };
    let prep = |img: &ImageF32| {
        let r = resize_image(img, w, h);
        if a.flip { r.flip_horizontal() } else { r }
    };
    let mut imgs = [
        prep(&raw.images[eye_l][t0]),
        prep(&raw.images[eye_r][t0]),
        prep(&raw.images[eye_l][t1]),
        prep(&raw.images[eye_r][t1]),
    ];
    if let Some(j) = &a.jitter {
        // One contrast pivot for all four images (the mean of I^L_t), so the same colour
        // maps to the same colour in every image.
        let first = &imgs[0].data;
        let mean = first.iter().sum::<f32>() / first.len().max(1) as f32;
        for img in imgs.iter_mut() {
            apply_jitter(img, j, mean);
        }
    }
    let (w0, h0) = (raw.images[0][0].width, raw.images[0][0].height);
    let mut calib = raw
        .calib
        .scaled(w as f64 / w0 as f64, h as f64 / h0 as f64, rule);
    if a.flip {
        calib = calib.flipped(w);
    }
    let disp = raw.disp[eye_l][t0]
        .as_ref()
        .map(|d| d.resize_nearest(w, h, a.flip));
    let disp_t1 = raw.disp[eye_l][t1]
        .as_ref()
        .map(|d| d.resize_nearest(w, h, a.flip));
    let flow = raw.flow[eye_l][t0]
        .as_ref()
        .map(|f| f.resize_nearest(w, h, a.flip));
    let obj_map = raw.obj_map[eye_l][t0].as_ref().map(|m| {
        let mut ids = m.resize_ids_nearest(w, h);
        if a.flip {
            ids.chunks_mut(w).for_each(|row| row.reverse());
        }
        ids
    });
    let [left_t, right_t, left_t1, right_t1] = imgs;
    let pose = raw
        .pose
        .as_ref()
        .map(|p| augmented_pose(p, raw.calib.baseline, a));
    Sample {
        left_t,
        right_t,
        left_t1,
        right_t1,
        calib,
        disp,
        disp_t1,
        flow,
        obj_map,
        pose,
        meta: SampleMeta {
            item: usize::MAX,
            group: String::new(),
            augment: *a,
            frame_skip: 1,
        },
    }
}

/// A batch: four NCHW image tensors `B×3×H×W` (row-major f32), `K` as `B×3×3`, the baseline
/// per sample, optional ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// B.
    pub batch_size: usize,
    /// H.
    pub height: usize,
    /// W.
    pub width: usize,
    /// `I^L_t`, `B×3×H×W`.
    pub left_t: Vec<f32>,
    /// `I^R_t`, `B×3×H×W`.
    pub right_t: Vec<f32>,
    /// `I^L_{t+1}`, `B×3×H×W`.
    pub left_t1: Vec<f32>,
    /// `I^R_{t+1}`, `B×3×H×W`.
    pub right_t1: Vec<f32>,
    /// Intrinsics, `B×3×3` row-major.
    pub k: Vec<f32>,
    /// Baselines in metres, `B`.
    pub baseline: Vec<f32>,
    /// Ground-truth disparity of `left_t`, `B×1×H×W` (0 where invalid), when requested.
    pub disp: Option<Vec<f32>>,
    /// Its validity, `B×1×H×W` of 0/1, when requested.
    pub disp_valid: Option<Vec<f32>>,
    /// Ground-truth disparity of `left_t1`, `B×1×H×W` (0 where invalid), when requested.
    pub disp_t1: Option<Vec<f32>>,
    /// Its validity, `B×1×H×W` of 0/1, when requested.
    pub disp_t1_valid: Option<Vec<f32>>,
    /// Ground-truth camera motions `[R|T]_{t,t+1}` (`[R|T]_{t,t+k}` for a sample `k` frames
    /// apart, [`SampleMeta::frame_skip`]), one per sample, when every sample has one.
    pub pose: Option<Vec<Matrix4<f64>>>,
    /// Ground-truth flow `left_t → left_t1`, `B×2×H×W` (0 where invalid), when requested.
    pub flow: Option<Vec<f32>>,
    /// Its validity, `B×1×H×W` of 0/1, when requested.
    pub flow_valid: Option<Vec<f32>>,
    /// Moving-object instance ids of `left_t` (0 = static), `B×H×W`, when requested and
    /// every sample has them.
    pub obj_map: Option<Vec<u32>>,
    /// Per-sample provenance.
    pub meta: Vec<SampleMeta>,
}

impl Batch {
    /// `[B, 3, H, W]`.
    pub fn image_shape(&self) -> [usize; 4] {
        [self.batch_size, 3, self.height, self.width]
    }

    /// `[B, 3, 3]`.
    pub fn k_shape(&self) -> [usize; 3] {
        [self.batch_size, 3, 3]
    }

    /// Stacks samples of equal size; `with_gt` adds the ground-truth arrays (a sample without
    /// ground truth contributes zeros with validity 0). Panics on an empty slice or samples of
    /// different sizes (the loader never builds those).
    pub fn from_samples(samples: &[Sample], with_gt: bool) -> Batch {
        assert!(!samples.is_empty(), "Batch::from_samples: no samples");
        let size = (samples[0].left_t.width, samples[0].left_t.height);
        assert!(
            samples
                .iter()
                .all(|s| (s.left_t.width, s.left_t.height) == size),
            "Batch::from_samples: samples of different sizes"
        );
        let (w, h) = (samples[0].left_t.width, samples[0].left_t.height);
        let cat = |f: &dyn Fn(&Sample) -> &ImageF32| -> Vec<f32> {
            samples
                .iter()
                .flat_map(|s| f(s).data.iter().copied())
                .collect()
        };
        let n = w * h;
        let (mut disp, mut disp_valid, mut flow, mut flow_valid) = (None, None, None, None);
        let (mut disp_t1, mut disp_t1_valid, mut obj_map) = (None, None, None);
        if with_gt {
            let mut d1 = vec![0.0; samples.len() * n];
            let mut dv1 = vec![0.0; samples.len() * n];
            for (b, s) in samples.iter().enumerate() {
                if let Some(m) = &s.disp_t1 {
                    for i in 0..n {
                        if m.valid[i] {
                            d1[b * n + i] = m.disp[i];
                            dv1[b * n + i] = 1.0;
                        }
                    }
                }
            }
            (disp_t1, disp_t1_valid) = (Some(d1), Some(dv1));
            let mut d = vec![0.0; samples.len() * n];
            let mut dv = vec![0.0; samples.len() * n];
            let mut f = vec![0.0; samples.len() * 2 * n];
            let mut fv = vec![0.0; samples.len() * n];
            for (b, s) in samples.iter().enumerate() {
                if let Some(m) = &s.disp {
                    for i in 0..n {
                        if m.valid[i] {
                            d[b * n + i] = m.disp[i];
                            dv[b * n + i] = 1.0;
                        }
                    }
                }
                if let Some(m) = &s.flow {
                    for i in 0..n {
                        if m.valid[i] {
                            f[b * 2 * n + i] = m.u[i];
                            f[b * 2 * n + n + i] = m.v[i];
                            fv[b * n + i] = 1.0;
                        }
                    }
                }
            }
            (disp, disp_valid, flow, flow_valid) = (Some(d), Some(dv), Some(f), Some(fv));
            if samples.iter().all(|s| s.obj_map.is_some()) {
                obj_map = Some(
                    samples
                        .iter()
                        .flat_map(|s| s.obj_map.iter().flatten().copied())
                        .collect(),
                );
            }
        }
        Batch {
            batch_size: samples.len(),
            height: h,
            width: w,
            left_t: cat(&|s| &s.left_t),
            right_t: cat(&|s| &s.right_t),
            left_t1: cat(&|s| &s.left_t1),
            right_t1: cat(&|s| &s.right_t1),
            k: samples
                .iter()
                .flat_map(|s| s.calib.k_row_major_f32())
                .collect(),
            baseline: samples.iter().map(|s| s.calib.baseline as f32).collect(),
            disp,
            disp_valid,
            disp_t1,
            disp_t1_valid,
            flow,
            flow_valid,
            obj_map,
            pose: samples.iter().map(|s| s.pose).collect(),
            meta: samples.iter().map(|s| s.meta.clone()).collect(),
        }
    }
}

/// A [`Batch`] as constant tensors (no gradient), shapes as in the field docs.
#[derive(Clone, Debug)]
pub struct BatchTensors {
    /// `I^L_t`, `[B, 3, H, W]`.
    pub left_t: Tensor<f32>,
    /// `I^R_t`, `[B, 3, H, W]`.
    pub right_t: Tensor<f32>,
    /// `I^L_{t+1}`, `[B, 3, H, W]`.
    pub left_t1: Tensor<f32>,
    /// `I^R_{t+1}`, `[B, 3, H, W]`.
    pub right_t1: Tensor<f32>,
    /// Intrinsics, `[B, 3, 3]`.
    pub k: Tensor<f32>,
    /// Baselines in metres, `[B]`.
    pub baseline: Tensor<f32>,
    /// Ground-truth disparity of `left_t`, `[B, 1, H, W]`, when the batch has it.
    pub disp: Option<Tensor<f32>>,
    /// Its 0/1 validity, `[B, 1, H, W]`.
    pub disp_valid: Option<Tensor<f32>>,
    /// Ground-truth flow `left_t → left_t1`, `[B, 2, H, W]`, when the batch has it.
    pub flow: Option<Tensor<f32>>,
    /// Its 0/1 validity, `[B, 1, H, W]`.
    pub flow_valid: Option<Tensor<f32>>,
    /// The true camera motion `[R|T]_{t,t+1}` as pose vectors `[tx, ty, tz, rx, ry, rz]`,
    /// `[B, 6]`, when the batch has it (the `use_gt_pose` switch).
    pub pose: Option<Tensor<f32>>,
}

impl Batch {
    /// The arrays as constant [`Tensor`]s (copies; the batch stays usable).
    pub fn to_tensors(&self) -> BatchTensors {
        let (b, h, w) = (self.batch_size, self.height, self.width);
        let img = |v: &Vec<f32>| Tensor::from_vec(v.clone(), &[b, 3, h, w]);
        let map = |v: &Option<Vec<f32>>, c: usize| {
            v.as_ref()
                .map(|v| Tensor::from_vec(v.clone(), &[b, c, h, w]))
        };
        BatchTensors {
            left_t: img(&self.left_t),
            right_t: img(&self.right_t),
            left_t1: img(&self.left_t1),
            right_t1: img(&self.right_t1),
            k: Tensor::from_vec(self.k.clone(), &[b, 3, 3]),
            baseline: Tensor::from_vec(self.baseline.clone(), &[b]),
            disp: map(&self.disp, 1),
            disp_valid: map(&self.disp_valid, 1),
            flow: map(&self.flow, 2),
            flow_valid: map(&self.flow_valid, 1),
            pose: self.pose.as_ref().map(|ps| {
                let v: Vec<f32> = ps
                    .iter()
                    .flat_map(|p| crate::data::kitti::pose::pose_to_vec(p).map(|x| x as f32))
                    .collect();
                Tensor::from_vec(v, &[b, 6])
            }),
        }
    }
}

/// Mixes `(seed, a, b)` into one 64-bit seed (SplitMix64 finaliser).
fn mix_seed(seed: u64, a: u64, b: u64) -> u64 {
    let mut z = seed
        ^ a.wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ b.wrapping_mul(0xD1B5_4A32_D192_ED03).rotate_left(17);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Batches of a [`Dataset`] under a [`LoaderConfig`].
#[derive(Clone, Debug)]
pub struct Loader {
    dataset: Arc<Dataset>,
    cfg: LoaderConfig,
}

impl Loader {
    /// Errors when the dataset is empty or the configuration is out of range.
    pub fn new(dataset: Dataset, cfg: LoaderConfig) -> Result<Loader> {
        if dataset.is_empty() {
            return Err(DataError::Config("the dataset has no pairs".into()));
        }
        if cfg.width < 2 || cfg.height < 2 || cfg.batch_size == 0 {
            return Err(DataError::Config(format!(
                "loader size {}x{} batch {}",
                cfg.width, cfg.height, cfg.batch_size
            )));
        }
        if !(1..=MAX_PAIR_SKIP).contains(&cfg.frame_skip_max) {
            return Err(DataError::Config(format!(
                "frame_skip_max {} not in 1..={MAX_PAIR_SKIP}",
                cfg.frame_skip_max
            )));
        }
        let p_ok = |p: f64| (0.0..=1.0).contains(&p);
        if !p_ok(cfg.flip_prob) || !p_ok(cfg.reverse_prob) {
            return Err(DataError::Config(
                "augmentation probabilities must be in [0, 1]".into(),
            ));
        }
        Ok(Loader {
            dataset: Arc::new(dataset),
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &LoaderConfig {
        &self.cfg
    }

    /// The dataset.
    pub fn dataset(&self) -> &Dataset {
        &self.dataset
    }

    /// Batches per epoch.
    pub fn batches_per_epoch(&self) -> usize {
        let (n, b) = (self.dataset.len(), self.cfg.batch_size);
        if self.cfg.drop_last {
            n / b
        } else {
            n.div_ceil(b)
        }
    }

    /// The item order of `epoch`.
    pub fn order(&self, epoch: u64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.dataset.len()).collect();
        if self.cfg.shuffle {
            order.shuffle(&mut ChaCha8Rng::seed_from_u64(mix_seed(
                self.cfg.seed,
                epoch,
                u64::MAX,
            )));
        }
        order
    }

    /// The augmentation of `item` in `epoch` (its own random stream).
    pub fn augment_for(&self, epoch: u64, item: usize) -> Augment {
        let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(self.cfg.seed, epoch, item as u64));
        let flip = rng.gen_bool(self.cfg.flip_prob);
        let reverse = rng.gen_bool(self.cfg.reverse_prob);
        let jitter = self.cfg.color_jitter.map(|j| {
            let mut draw = |r: f64| 1.0 + rng.gen_range(-1.0..=1.0) * r;
            JitterParams {
                brightness: draw(j.brightness) as f32,
                contrast: draw(j.contrast) as f32,
                saturation: draw(j.saturation) as f32,
                gamma: draw(j.gamma) as f32,
            }
        });
        Augment {
            flip,
            reverse,
            jitter,
        }
    }

    /// The frame skip of `item` in `epoch`: 1 when `frame_skip_max` is 1 (nothing drawn);
    /// otherwise `k` uniform in `1..=frame_skip_max` from the item's own ChaCha8 stream of
    /// `(seed, epoch, item)` (separate from its augmentation's), shortened to what the item
    /// can give ([`Dataset::available_skip`]).
    pub fn frame_skip_for(&self, epoch: u64, item: usize) -> usize {
        if self.cfg.frame_skip_max <= 1 {
            return 1;
        }
        const SKIP_STREAM: u64 = 0x5EED_F4A3_E5C1_9000;
        let mut rng =
            ChaCha8Rng::seed_from_u64(mix_seed(self.cfg.seed ^ SKIP_STREAM, epoch, item as u64));
        let k = rng.gen_range(1..=self.cfg.frame_skip_max);
        self.dataset.available_skip(item, k)
    }

    /// Loads `item` with an explicit augmentation, at the training resolution.
    pub fn load_with(&self, item: usize, a: &Augment) -> Result<Sample> {
        self.load_skip(item, a, 1)
    }

    /// Loads `item` as the pair `(t, t+k)` ([`Dataset::load_raw_skip`]) with an explicit
    /// augmentation, at the training resolution; `k = 1` is [`Loader::load_with`].
    pub fn load_skip(&self, item: usize, a: &Augment, k: usize) -> Result<Sample> {
        let mut raw = self.dataset.load_raw_skip(item, k, self.cfg.with_gt)?;
        if !self.cfg.with_gt {
            raw.clear_ground_truth_maps();
        }
        let mut s = augment_and_resize(&raw, a, self.cfg.width, self.cfg.height, self.cfg.cx_rule);
        s.meta.item = item;
        s.meta.group = self.dataset.items[item].group.clone();
        s.meta.frame_skip = k.max(1);
        Ok(s)
    }

    /// Batch `b` of `epoch`, built on the calling thread.
    pub fn batch(&self, epoch: u64, b: usize) -> Result<Batch> {
        let order = self.order(epoch);
        let bs = self.cfg.batch_size;
        let items = order
            .get(b * bs..((b + 1) * bs).min(order.len()))
            .unwrap_or(&[]);
        if items.is_empty() || b >= self.batches_per_epoch() {
            return Err(DataError::Config(format!(
                "batch {b} out of range ({} per epoch)",
                self.batches_per_epoch()
            )));
        }
        let samples: Vec<Sample> = items
            .par_iter()
            .map(|&i| {
                let a = self.augment_for(epoch, i);
                self.load_skip(i, &a, self.frame_skip_for(epoch, i))
            })
            .collect::<Result<_>>()?;
        Ok(Batch::from_samples(&samples, self.cfg.with_gt))
    }

    /// All batches of `epoch`, prepared on a background thread at most `prefetch` ahead.
    /// The iterator stops after the first error (which it yields).
    pub fn epoch(&self, epoch: u64) -> BatchIter {
        let (tx, rx) = sync_channel(self.cfg.prefetch.max(1));
        let me = self.clone();
        let handle = std::thread::spawn(move || {
            for b in 0..me.batches_per_epoch() {
                let r = me.batch(epoch, b);
                let stop = r.is_err();
                if tx.send(r).is_err() || stop {
                    break;
                }
            }
        });
        BatchIter {
            rx: Some(rx),
            handle: Some(handle),
        }
    }
}

/// Iterator over an epoch's batches (see [`Loader::epoch`]); dropping it stops the producer.
pub struct BatchIter {
    rx: Option<Receiver<Result<Batch>>>,
    handle: Option<JoinHandle<()>>,
}

impl Iterator for BatchIter {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        self.rx.as_ref()?.recv().ok()
    }
}

impl Drop for BatchIter {
    fn drop(&mut self) {
        self.rx = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}
