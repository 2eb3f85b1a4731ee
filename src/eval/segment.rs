//! Instance masks from the residual flow (the paper's future work: "dynamic region
//! segmentation"), and their precision/recall against an object map.
//!
//! Segmentation rule:
//! 1. **3D motion implied by the residual flow.** Each pixel is back-projected at its own depth
//!    before and after the residual displacement: m(p) = Ω(D, p + F^res(p)) − Ω(D, p)
//!    = D(p)·K⁻¹·(Δu, Δv, 0)ᵀ (same depth twice). This is the lateral part of the object's
//!    motion in metres per frame; motion along the viewing ray (which barely moves the pixel)
//!    is not seen. It needs only F^res, D_t and K — no D_{t+1} or camera motion.
//! 2. **Significant given the depth.** p is moving when ‖m(p)‖ ≥ `min_motion_m` and
//!    ‖F^res(p)‖ ≥ `min_flow_px` (so that a far pixel needs a larger flow than a near one to
//!    count as moving, and sub-pixel noise never does). Pixels with depth ≤ 0 or invalid flow are
//!    not moving.
//! 3. **Connected components** of the moving pixels (4- or 8-connected), then, with
//!    `depth_band_rel` > 0, **one depth per object**: in each component the reference depth
//!    d₀ is the median depth of its pixels with the largest residual (the top 30 % by
//!    ‖F^res‖), pixels with |D − d₀| > `depth_band_rel`·d₀ stop being moving, and the
//!    components are taken again. A learned residual is smooth across an object's outline,
//!    so it spills onto the background beside and behind the object; the depth there differs.
//!    **Photometric evidence** (when the warp errors are given): a pixel stays moving only where
//!    the total flow explains its neighbourhood better than the rigid flow,
//!    g(p) = mean over a `evidence_window`² box of e_rig − e_tot > `evidence_min`, with
//!    e(p) = |I_t(p) − I_{t+1}(p + F(p))| (channel mean). On background the residual spilled
//!    onto, the rigid warp is the right one and g < 0; inside a uniform object both errors are
//!    small and the box picks up the object's edges and texture. Then **hysteresis**: each
//!    component grows into its neighbours (the rule's connectivity) with ‖F^res‖ ≥ `grow_min_flow_px` (the weak threshold;
//!    `min_flow_px` is the strong one) that lie in its depth band and pass the evidence test —
//!    the learned residual fades towards an object's outline, and the depth band, not the
//!    residual, says where the object ends.
//! 4. **Merge** two components when some pixels of each lie within `merge_radius_px`
//!    (Chebyshev distance) of each other and their mean motions agree:
//!    ‖m̄_a − m̄_b‖ ≤ max(`merge_abs_m`, `merge_rel`·max(‖m̄_a‖, ‖m̄_b‖)) (union-find, means of
//!    the original components).
//! 5. **Drop** merged regions smaller than `min_region_px`; number the rest 1, 2, … in raster
//!    order of their first pixel (0 = background).

use std::collections::HashMap;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use super::flow::FlowView;
use super::pinhole::{depth_ok, inverse_intrinsics};
use super::{EvalError, Result, check};

/// Pixel neighbourhood of the connected components.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Connectivity {
    /// Left, right, up, down.
    Four,
    /// The 4 neighbours and the diagonals. The default.
    #[default]
    Eight,
}

impl Connectivity {
    /// The `(dx, dy)` of a pixel's neighbours.
    fn offsets(self) -> &'static [(isize, isize)] {
        match self {
            Connectivity::Four => &[(-1, 0), (1, 0), (0, -1), (0, 1)],
            Connectivity::Eight => &[
                (-1, -1),
                (0, -1),
                (1, -1),
                (-1, 0),
                (1, 0),
                (-1, 1),
                (0, 1),
                (1, 1),
            ],
        }
    }
}

/// Settings of [`segment_residual_flow`] (see the module doc for the rule).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SegmentConfig {
    /// Smallest 3D motion ‖m(p)‖ of a moving pixel, metres per frame (default 0.05, i.e.
    /// 0.5 m/s at KITTI's 10 Hz). m(p) is the lateral part only, so a car driving along the
    /// viewing ray shows a fraction of its speed: on 24 generated pairs at 208×64, the rule on
    /// the true residual found 24 of 43 cars at IoU 0.5 with 0.1 and 27 with 0.05, and on a
    /// trained run's residual pixel precision / recall went from 0.17 / 0.10 to 0.24 / 0.24
    /// (README, "Segmentation").
    pub min_motion_m: f64,
    /// Smallest residual flow ‖F^res(p)‖ of a moving pixel, pixels (default 0.5).
    pub min_flow_px: f64,
    /// Neighbourhood of the components (default 8-connected).
    pub connectivity: Connectivity,
    /// Smallest region kept, pixels (default 30).
    pub min_region_px: usize,
    /// Components closer than this (Chebyshev distance, pixels) are merge candidates
    /// (default 2; 0 disables merging).
    pub merge_radius_px: usize,
    /// Absolute agreement of mean motions for a merge, metres per frame (default 0.1).
    pub merge_abs_m: f64,
    /// Relative agreement of mean motions for a merge (default 0.2).
    pub merge_rel: f64,
    /// Depth band of one object, relative to its reference depth (step 3; default 0.1, 0 =
    /// off). On 24 generated pairs at 208×64 with a trained `cpu-small`-style residual it
    /// raised the cars found at IoU 0.5 from 2 to 12 of 43 (pixel precision 0.20 → 0.35)
    /// (README, "The smoothness weight at 208×64"); 0.15 with the evidence test and the
    /// growth (README, "Segmentation").
    pub depth_band_rel: f64,
    /// Weak threshold of step 3's growth, pixels (default 0.2; 0 = no growth).
    pub grow_min_flow_px: f64,
    /// Side of the box of the photometric evidence g(p), pixels (default 5; 0 = the evidence
    /// test is off even when warp errors are given). Odd sizes centre the box.
    pub evidence_window: usize,
    /// Smallest g(p) of a moving pixel, in the images' units (default 0: the total flow must
    /// do strictly better than the rigid flow).
    pub evidence_min: f64,
}

impl Default for SegmentConfig {
    fn default() -> Self {
        Self {
            min_motion_m: 0.05,
            min_flow_px: 0.5,
            connectivity: Connectivity::Eight,
            min_region_px: 50,
            merge_radius_px: 2,
            merge_abs_m: 0.1,
            merge_rel: 0.2,
            depth_band_rel: 0.15,
            grow_min_flow_px: 0.2,
            evidence_window: 5,
            evidence_min: 0.0,
        }
    }
}

impl SegmentConfig {
    fn validate(&self) -> Result<()> {
        check::non_negative("min_motion_m", self.min_motion_m)?;
        check::non_negative("min_flow_px", self.min_flow_px)?;
        check::non_negative("merge_abs_m", self.merge_abs_m)?;
        check::non_negative("merge_rel", self.merge_rel)?;
        check::non_negative("depth_band_rel", self.depth_band_rel)?;
        check::non_negative("grow_min_flow_px", self.grow_min_flow_px)?;
        check::finite_f64("evidence_min", [self.evidence_min])
    }
}

/// One segmented moving region.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SegmentInstance {
    /// Label in [`Segmentation::labels`] (1, 2, …).
    pub id: u32,
    /// Pixels of the region.
    pub pixels: usize,
    /// Mean of m(p) over the region, metres per frame (camera coordinates).
    pub mean_motion_m: [f64; 3],
    /// Bounding box [x_min, y_min, x_max, y_max], inclusive.
    pub bbox: [usize; 4],
}

/// An instance label map (0 = static background) and its regions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Segmentation {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Label per pixel, row-major: 0 = background, k = `instances[k − 1]`.
    pub labels: Vec<u32>,
    /// The regions, by id.
    pub instances: Vec<SegmentInstance>,
}

/// Step 1 of the rule: m(p) = D(p)·K⁻¹·(Δu, Δv, 0)ᵀ per pixel, `None` where the flow is
/// invalid or D(p) ≤ 0.
///
/// Errors: mis-sized or non-finite inputs, invalid K.
pub fn residual_motion_3d(
    residual_flow: &FlowView<'_>,
    depth: &[f32],
    intrinsics: &Matrix3<f64>,
) -> Result<Vec<Option<Vector3<f64>>>> {
    let n = residual_flow.check("residual flow")?;
    check::len("depth", depth.len(), n)?;
    check::finite("depth", depth)?;
    let k_inv = inverse_intrinsics(intrinsics)?;
    Ok((0..n)
        .map(|i| {
            (residual_flow.is_valid(i) && depth_ok(depth[i])).then(|| {
                let d = Vector3::new(
                    f64::from(residual_flow.u[i]),
                    f64::from(residual_flow.v[i]),
                    0.0,
                );
                f64::from(depth[i]) * (k_inv * d)
            })
        })
        .collect())
}

/// Connected components of `mask` (`width × height`, row-major): labels 1…count in raster
/// order of each component's first pixel, 0 outside the mask. Returns (labels, count).
///
/// Errors: an empty image, `mask.len() ≠ width·height`.
pub fn connected_components(
    mask: &[bool],
    width: usize,
    height: usize,
    connectivity: Connectivity,
) -> Result<(Vec<u32>, u32)> {
    let n = check::pixel_count("mask", width, height)?;
    check::len("mask", mask.len(), n)?;
    let offsets = connectivity.offsets();
    let mut labels = vec![0u32; mask.len()];
    let mut count = 0;
    let mut stack = Vec::new();
    for start in 0..mask.len() {
        if !mask[start] || labels[start] != 0 {
            continue;
        }
        count += 1;
        labels[start] = count;
        stack.push(start);
        while let Some(i) = stack.pop() {
            let (x, y) = ((i % width) as isize, (i / width) as isize);
            for &(dx, dy) in offsets {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= width as isize || ny >= height as isize {
                    continue;
                }
                let j = ny as usize * width + nx as usize;
                if mask[j] && labels[j] == 0 {
                    labels[j] = count;
                    stack.push(j);
                }
            }
        }
    }
    Ok((labels, count))
}

fn find(parent: &mut [usize], mut a: usize) -> usize {
    while parent[a] != a {
        parent[a] = parent[parent[a]];
        a = parent[a];
    }
    a
}

/// The pixel indices of each label 1…`count` of `components` (index 0 stays empty).
fn members_by_label(components: &[u32], count: u32) -> Vec<Vec<usize>> {
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); count as usize + 1];
    for (i, &l) in components.iter().enumerate().filter(|(_, l)| **l > 0) {
        members[l as usize].push(i);
    }
    members
}

/// Step 3's depth band: the pixels of each component (labels 1…`count`, 0 = none) whose depth
/// lies within `band`·d₀ of the component's reference depth d₀ (the median depth of its pixels
/// in the top 30 % by `flow[i]` = ‖F^res‖).
fn one_depth_per_object(
    components: &[u32],
    count: u32,
    depth: &[f32],
    flow: &[f64],
    band: f64,
) -> Vec<bool> {
    let members = members_by_label(components, count);
    let mut kept = vec![false; components.len()];
    for pixels in members.iter().filter(|m| !m.is_empty()) {
        let mut mags: Vec<f64> = pixels.iter().map(|&i| flow[i]).collect();
        mags.sort_by(f64::total_cmp);
        let threshold = mags[(0.7 * (mags.len() - 1) as f64).floor() as usize];
        let mut top: Vec<f64> = pixels
            .iter()
            .filter(|&&i| flow[i] >= threshold)
            .map(|&i| f64::from(depth[i]))
            .collect();
        top.sort_by(f64::total_cmp);
        let d0 = top[top.len() / 2];
        for &i in pixels {
            kept[i] = (f64::from(depth[i]) - d0).abs() <= band * d0;
        }
    }
    kept
}

/// Per-pixel photometric errors of the two warps of I_{t+1} onto I_t, row-major like the flow:
/// `rigid[p] = |I_t(p) − I_{t+1}(p + F^rig(p))|` and `total[p]` the same with F^tot (channel
/// means; any photometric error works as long as both use the same one).
#[derive(Clone, Copy, Debug)]
pub struct WarpErrors<'a> {
    /// Error of the rigid warp.
    pub rigid: &'a [f32],
    /// Error of the total warp.
    pub total: &'a [f32],
}

/// The photometric evidence of step 3: g(p) = the mean of `rigid − total` over the
/// `window × window` box around p (clipped to the image: the mean of the pixels inside),
/// `width × height` row-major. Positive where the total flow explains p's neighbourhood better
/// than the rigid flow.
///
/// Errors: mis-sized or non-finite errors, an empty image, `window` 0.
pub fn photometric_evidence(
    errors: &WarpErrors<'_>,
    width: usize,
    height: usize,
    window: usize,
) -> Result<Vec<f64>> {
    let n = check::pixel_count("warp errors", width, height)?;
    check::len("rigid warp error", errors.rigid.len(), n)?;
    check::len("total warp error", errors.total.len(), n)?;
    check::finite("rigid warp error", errors.rigid)?;
    check::finite("total warp error", errors.total)?;
    check::positive("evidence_window", window as f64)?;
    // Summed-area table of the difference, (W+1) × (H+1).
    let stride = width + 1;
    let mut sat = vec![0.0f64; stride * (height + 1)];
    for y in 0..height {
        let mut row = 0.0;
        for x in 0..width {
            let i = y * width + x;
            row += f64::from(errors.rigid[i]) - f64::from(errors.total[i]);
            sat[(y + 1) * stride + x + 1] = sat[y * stride + x + 1] + row;
        }
    }
    let (before, after) = ((window - 1) / 2, window / 2);
    Ok((0..n)
        .map(|i| {
            let (x, y) = (i % width, i / width);
            let (x0, y0) = (x.saturating_sub(before), y.saturating_sub(before));
            let (x1, y1) = ((x + after + 1).min(width), (y + after + 1).min(height));
            let sum = sat[y1 * stride + x1] - sat[y0 * stride + x1] - sat[y1 * stride + x0]
                + sat[y0 * stride + x0];
            sum / ((x1 - x0) * (y1 - y0)) as f64
        })
        .collect())
}

/// Step 3's hysteresis: grows each component of `components` (labels 1…, 0 = none) into
/// neighbours (`connectivity`) where `weak` holds and whose depth lies within `band` of the component's
/// reference depth (the median depth of its pixels, the depth band already applied). A pixel
/// two components reach goes to the first; returns the grown mask.
fn grow_in_depth_band(
    components: &[u32],
    count: u32,
    (width, height): (usize, usize),
    connectivity: Connectivity,
    depth: &[f32],
    weak: &[bool],
    band: f64,
) -> Vec<bool> {
    let pixels = members_by_label(components, count);
    let mut owner = components.to_vec();
    for (label, members) in pixels.iter().enumerate().skip(1) {
        if members.is_empty() {
            continue;
        }
        let mut d: Vec<f64> = members.iter().map(|&i| f64::from(depth[i])).collect();
        d.sort_by(f64::total_cmp);
        let d0 = d[d.len() / 2];
        let mut stack = members.clone();
        while let Some(i) = stack.pop() {
            let (x, y) = ((i % width) as isize, (i / width) as isize);
            for &(dx, dy) in connectivity.offsets() {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= width as isize || ny >= height as isize {
                    continue;
                }
                let j = ny as usize * width + nx as usize;
                if owner[j] == 0 && weak[j] && (f64::from(depth[j]) - d0).abs() <= band * d0 {
                    owner[j] = label as u32;
                    stack.push(j);
                }
            }
        }
    }
    owner.iter().map(|&l| l > 0).collect()
}

/// Segments moving objects from the residual flow F^res_{t,t+1} and the depth D_t (module doc:
/// steps 1–5); with `warp_errors`, step 3's photometric evidence restricts the moving pixels and
/// the growth (without them, or with `evidence_window` 0, no pixel is tested).
///
/// Errors: mis-sized or non-finite inputs, invalid K or config.
pub fn segment_residual_flow(
    residual_flow: &FlowView<'_>,
    depth: &[f32],
    intrinsics: &Matrix3<f64>,
    warp_errors: Option<&WarpErrors<'_>>,
    config: &SegmentConfig,
) -> Result<Segmentation> {
    config.validate()?;
    let motion = residual_motion_3d(residual_flow, depth, intrinsics)?;
    let (width, height) = (residual_flow.width, residual_flow.height);
    let evidence = match warp_errors {
        Some(e) if config.evidence_window > 0 => Some(photometric_evidence(
            e,
            width,
            height,
            config.evidence_window,
        )?),
        _ => None,
    };
    let explained = |i: usize| evidence.as_ref().is_none_or(|g| g[i] > config.evidence_min);
    // ‖F^res(p)‖, used by steps 2 and 3
    let flow: Vec<f64> = (0..motion.len())
        .map(|i| f64::from(residual_flow.u[i]).hypot(f64::from(residual_flow.v[i])))
        .collect();
    let moving: Vec<bool> = motion
        .iter()
        .zip(&flow)
        .enumerate()
        .map(|(i, (m, &f))| {
            m.is_some_and(|m| m.norm() >= config.min_motion_m && f >= config.min_flow_px)
                && explained(i)
        })
        .collect();
    let (components, count) = connected_components(&moving, width, height, config.connectivity)?;
    let (components, count) = if config.depth_band_rel > 0.0 {
        let kept = one_depth_per_object(&components, count, depth, &flow, config.depth_band_rel);
        let (kept_components, kept_count) =
            connected_components(&kept, width, height, config.connectivity)?;
        if config.grow_min_flow_px > 0.0 {
            let weak: Vec<bool> = (0..flow.len())
                .map(|i| motion[i].is_some() && flow[i] >= config.grow_min_flow_px && explained(i))
                .collect();
            let grown = grow_in_depth_band(
                &kept_components,
                kept_count,
                (width, height),
                config.connectivity,
                depth,
                &weak,
                config.depth_band_rel,
            );
            connected_components(&grown, width, height, config.connectivity)?
        } else {
            (kept_components, kept_count)
        }
    } else {
        (components, count)
    };
    let count = count as usize;

    // Mean motion and size of each component (index = label).
    let mut sums = vec![Vector3::zeros(); count + 1];
    let mut sizes = vec![0usize; count + 1];
    for (i, &l) in components.iter().enumerate().filter(|(_, l)| **l > 0) {
        sums[l as usize] += motion[i].expect("moving pixels have motion");
        sizes[l as usize] += 1;
    }
    let means: Vec<Vector3<f64>> = sums
        .iter()
        .zip(&sizes)
        .map(|(s, &n)| if n > 0 { s / n as f64 } else { *s })
        .collect();
    let agree = |a: usize, b: usize| {
        let (ma, mb) = (means[a], means[b]);
        (ma - mb).norm()
            <= config
                .merge_abs_m
                .max(config.merge_rel * ma.norm().max(mb.norm()))
    };

    // Merge nearby components with agreeing motions.
    let mut parent: Vec<usize> = (0..=count).collect();
    let r = config.merge_radius_px as isize;
    if r > 0 {
        for (i, &a) in components.iter().enumerate().filter(|(_, l)| **l > 0) {
            let (x, y) = ((i % width) as isize, (i / width) as isize);
            for ny in (y - r).max(0)..=(y + r).min(height as isize - 1) {
                for nx in (x - r).max(0)..=(x + r).min(width as isize - 1) {
                    let b = components[ny as usize * width + nx as usize];
                    if b > a && agree(a as usize, b as usize) {
                        let (ra, rb) =
                            (find(&mut parent, a as usize), find(&mut parent, b as usize));
                        if ra != rb {
                            parent[ra.max(rb)] = ra.min(rb);
                        }
                    }
                }
            }
        }
    }

    // Sizes of merged groups, then renumber the large ones in raster order.
    let mut group_size = vec![0usize; count + 1];
    for (l, &size) in sizes.iter().enumerate().skip(1) {
        let root = find(&mut parent, l);
        group_size[root] += size;
    }
    let mut new_id: HashMap<usize, u32> = HashMap::new();
    let mut labels = vec![0u32; components.len()];
    let mut acc: Vec<(usize, Vector3<f64>, [usize; 4])> = Vec::new();
    for (i, &l) in components.iter().enumerate() {
        if l == 0 {
            continue;
        }
        let root = find(&mut parent, l as usize);
        if group_size[root] < config.min_region_px {
            continue;
        }
        let next = new_id.len() as u32 + 1;
        let id = *new_id.entry(root).or_insert(next);
        if id as usize > acc.len() {
            acc.push((0, Vector3::zeros(), [usize::MAX, usize::MAX, 0, 0]));
        }
        let (x, y) = (i % width, i / width);
        let entry = &mut acc[id as usize - 1];
        entry.0 += 1;
        entry.1 += motion[i].expect("moving pixels have motion");
        entry.2 = [
            entry.2[0].min(x),
            entry.2[1].min(y),
            entry.2[2].max(x),
            entry.2[3].max(y),
        ];
        labels[i] = id;
    }
    let instances = acc
        .into_iter()
        .enumerate()
        .map(|(k, (pixels, sum, bbox))| {
            let m = sum / pixels as f64;
            SegmentInstance {
                id: k as u32 + 1,
                pixels,
                mean_motion_m: [m.x, m.y, m.z],
                bbox,
            }
        })
        .collect();
    Ok(Segmentation {
        width,
        height,
        labels,
        instances,
    })
}

/// Pixel-level scores: moving (label > 0) against object (id > 0).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PixelScores {
    /// Predicted moving and ground-truth object.
    pub true_positives: u64,
    /// Predicted moving, ground-truth background.
    pub false_positives: u64,
    /// Predicted background, ground-truth object.
    pub false_negatives: u64,
    /// TP / (TP + FP); `None` without predicted pixels.
    pub precision: Option<f64>,
    /// TP / (TP + FN); `None` without ground-truth object pixels.
    pub recall: Option<f64>,
}

/// Instance-level scores: one-to-one matches with IoU ≥ the threshold.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct InstanceScores {
    /// Predicted instances (with at least one evaluated pixel).
    pub predicted: usize,
    /// Ground-truth instances (with at least one evaluated pixel).
    pub ground_truth: usize,
    /// Matched pairs.
    pub matched: usize,
    /// matched / predicted; `None` without predictions.
    pub precision: Option<f64>,
    /// matched / ground_truth; `None` without ground-truth instances.
    pub recall: Option<f64>,
    /// Mean IoU of the matched pairs; `None` without matches.
    pub mean_matched_iou: Option<f64>,
}

/// Pixel- and instance-level precision/recall of a segmentation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PrecisionRecall {
    /// IoU threshold of an instance match.
    pub iou_threshold: f64,
    /// Pixel level.
    pub pixel: PixelScores,
    /// Instance level.
    pub instance: InstanceScores,
}

fn ratio(num: u64, den: u64) -> Option<f64> {
    (den > 0).then(|| num as f64 / den as f64)
}

/// Precision and recall of predicted instance labels (0 = background) against a ground-truth
/// object map (KITTI `obj_map`: 0 = background, k > 0 = object k), over the pixels where
/// `valid` is true (all without a mask).
///
/// Pixel level: label > 0 vs id > 0. Instance level: IoU(a, b) = |a ∩ b| / |a ∪ b| over the
/// evaluated pixels; pairs with IoU ≥ `iou_threshold` (commonly 0.5) are matched one-to-one,
/// greedily by decreasing IoU.
///
/// Errors: mis-sized or empty inputs, a threshold outside (0, 1].
pub fn precision_recall(
    pred_labels: &[u32],
    gt_obj_map: &[u32],
    width: usize,
    height: usize,
    valid: Option<&[bool]>,
    iou_threshold: f64,
) -> Result<PrecisionRecall> {
    let n = check::pixel_count("segmentation", width, height)?;
    check::len("predicted labels", pred_labels.len(), n)?;
    check::len("ground-truth object map", gt_obj_map.len(), n)?;
    if let Some(valid) = valid {
        check::len("validity mask", valid.len(), n)?;
    }
    if !(iou_threshold > 0.0 && iou_threshold <= 1.0) {
        return Err(EvalError::Invalid {
            what: "IoU threshold",
            reason: format!("must be in (0, 1], got {iou_threshold}"),
        });
    }
    let (mut tp, mut fp, mut fn_) = (0u64, 0u64, 0u64);
    let mut pred_area: HashMap<u32, u64> = HashMap::new();
    let mut gt_area: HashMap<u32, u64> = HashMap::new();
    let mut overlap: HashMap<(u32, u32), u64> = HashMap::new();
    for i in (0..n).filter(|&i| valid.is_none_or(|v| v[i])) {
        let (p, g) = (pred_labels[i], gt_obj_map[i]);
        match (p > 0, g > 0) {
            (true, true) => tp += 1,
            (true, false) => fp += 1,
            (false, true) => fn_ += 1,
            (false, false) => {}
        }
        if p > 0 {
            *pred_area.entry(p).or_default() += 1;
        }
        if g > 0 {
            *gt_area.entry(g).or_default() += 1;
        }
        if p > 0 && g > 0 {
            *overlap.entry((p, g)).or_default() += 1;
        }
    }
    let mut pairs: Vec<(f64, u32, u32)> = overlap
        .iter()
        .map(|(&(p, g), &inter)| {
            let union = pred_area[&p] + gt_area[&g] - inter;
            (inter as f64 / union as f64, p, g)
        })
        .filter(|&(iou, _, _)| iou >= iou_threshold)
        .collect();
    pairs.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let (mut used_p, mut used_g) = (Vec::new(), Vec::new());
    let mut ious = Vec::new();
    for (iou, p, g) in pairs {
        if !used_p.contains(&p) && !used_g.contains(&g) {
            used_p.push(p);
            used_g.push(g);
            ious.push(iou);
        }
    }
    let matched = ious.len();
    let (predicted, ground_truth) = (pred_area.len(), gt_area.len());
    Ok(PrecisionRecall {
        iou_threshold,
        pixel: PixelScores {
            true_positives: tp,
            false_positives: fp,
            false_negatives: fn_,
            precision: ratio(tp, tp + fp),
            recall: ratio(tp, tp + fn_),
        },
        instance: InstanceScores {
            predicted,
            ground_truth,
            matched,
            precision: ratio(matched as u64, predicted as u64),
            recall: ratio(matched as u64, ground_truth as u64),
            mean_matched_iou: (matched > 0).then(|| ious.iter().sum::<f64>() / matched as f64),
        },
    })
}
