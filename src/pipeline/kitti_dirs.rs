//! `score flow|stereo`: KITTI-2015 folder matching (a prediction `PRED/S.png` for every
//! ground-truth `TRAINING/folder/S.png`, sizes checked, `obj_map/` for the background /
//! foreground split), the devkit's hole filling, and the flow and disparity tables.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{PipelineError, Result, failed};
use crate::data::kitti::{
    DispMap, FlowMap, list_png_stems, read_disp_png, read_flow_png, read_obj_map_png,
};
use crate::eval::disparity::Disparity;
use crate::eval::flow::Flow;
use crate::eval::stats::{Accumulator, EvalConfig, Scored};
use crate::eval::{DispView, FlowView, ImageErrors, OutlierMetrics};

/// The KITTI-2015 split folder holding `folder`: `gt` itself, or `gt/training`.
pub fn split_dir(gt: &Path, folder: &str) -> Result<PathBuf> {
    if gt.join(folder).is_dir() {
        Ok(gt.to_path_buf())
    } else if gt.join("training").join(folder).is_dir() {
        Ok(gt.join("training"))
    } else {
        Err(failed(format!(
            "{}: no `{folder}/` folder (expected a KITTI-2015 `training/` folder)",
            gt.display()
        )))
    }
}

fn list_up_to(names: &[String], n: usize) -> String {
    let mut s = names.iter().take(n).cloned().collect::<Vec<_>>().join(", ");
    if names.len() > n {
        s.push_str(&format!(" and {} more", names.len() - n));
    }
    s
}

/// The prediction files of a KITTI-layout score: `pred/S.png` for every ground-truth file
/// `gt_dir/folder/S.png`. A missing prediction or an extra `*.png` in `pred` is an error naming
/// the file(s); other files in `pred` are ignored.
pub fn match_predictions(
    pred: &Path,
    gt_dir: &Path,
    folder: &str,
) -> Result<Vec<(String, PathBuf)>> {
    let gt_folder = gt_dir.join(folder);
    let gt = list_png_stems(&gt_folder, "ground truth")?;
    if gt.is_empty() {
        return Err(failed(format!(
            "{}: no ground-truth PNG files",
            gt_folder.display()
        )));
    }
    if !pred.is_dir() {
        return Err(failed(format!(
            "{}: prediction folder missing",
            pred.display()
        )));
    }
    let have = list_png_stems(pred, "predictions")?;
    let missing: Vec<String> = gt
        .iter()
        .filter(|s| have.binary_search(s).is_err())
        .map(|s| format!("{s}.png"))
        .collect();
    if let Some(first) = missing.first() {
        return Err(failed(format!(
            "{}: missing prediction for ground truth {} ({} of {} missing: {})",
            pred.join(first).display(),
            gt_folder.join(first).display(),
            missing.len(),
            gt.len(),
            list_up_to(&missing, 5)
        )));
    }
    let extra: Vec<String> = have
        .iter()
        .filter(|s| gt.binary_search(s).is_err())
        .map(|s| format!("{s}.png"))
        .collect();
    if let Some(first) = extra.first() {
        return Err(failed(format!(
            "{}: extra prediction file, there is no ground truth {} ({} extra: {})",
            pred.join(first).display(),
            gt_folder.join(first).display(),
            extra.len(),
            list_up_to(&extra, 5)
        )));
    }
    Ok(gt
        .into_iter()
        .map(|s| (s.clone(), pred.join(format!("{s}.png"))))
        .collect())
}

/// Errors (naming both files) unless `found`, the size of `path`, is `expected`, the size of
/// `reference`.
pub fn check_same_size(
    path: &Path,
    found: (usize, usize),
    reference: &Path,
    expected: (usize, usize),
) -> Result<()> {
    if found != expected {
        return Err(failed(format!(
            "{}: size {}x{} does not match {} ({}x{})",
            path.display(),
            found.0,
            found.1,
            reference.display(),
            expected.0,
            expected.1
        )));
    }
    Ok(())
}

/// `obj_map/S.png` as `u32` ids when the split has an `obj_map/` folder, checked against `size`.
pub fn load_obj_ids(
    gt_dir: &Path,
    stem: &str,
    size: (usize, usize),
    reference: &Path,
) -> Result<Option<Vec<u32>>> {
    let dir = gt_dir.join("obj_map");
    if !dir.is_dir() {
        return Ok(None);
    }
    let path = dir.join(format!("{stem}.png"));
    let m = read_obj_map_png(&path)?;
    check_same_size(&path, (m.width, m.height), reference, size)?;
    Ok(Some(m.ids.iter().map(|&i| u32::from(i)).collect()))
}

// ---------------------------------------------------------------------------------------------
// Hole filling (KITTI devkit)
// ---------------------------------------------------------------------------------------------

/// Fills the invalid pixels of a prediction as the KITTI devkit's `interpolateBackground`
/// (`io_flow.h`, `io_disp.h`) does, marks them valid and returns how many were filled.
///
/// Row by row: a run of invalid pixels with a valid pixel on each side takes, channel by
/// channel, the smaller of those two neighbours' values (for disparity: the background);
/// invalid pixels before the first or after the last valid pixel of the row copy that pixel.
/// Then rows without any valid pixel copy the nearest such row above them, or below them when
/// there is none above. (The devkit only extrapolates towards the top and bottom borders; the
/// two agree unless an all-invalid row lies between rows with valid pixels.) With no valid pixel
/// at all nothing changes.
///
/// `channels` are row-major `width × height` planes (flow: u and v; disparity: one).
pub fn fill_invalid_like_devkit(
    width: usize,
    height: usize,
    channels: &mut [&mut [f32]],
    valid: &mut [bool],
) -> usize {
    let invalid_before = valid.iter().filter(|v| !**v).count();
    for y in 0..height {
        let row = y * width;
        let mut count = 0;
        for x in 0..width {
            if !valid[row + x] {
                count += 1;
                continue;
            }
            if count > 0 && x > count {
                let (x1, x2) = (x - count, x - 1);
                for c in channels.iter_mut() {
                    let fill = c[row + x1 - 1].min(c[row + x2 + 1]);
                    c[row + x1..=row + x2].fill(fill);
                }
                valid[row + x1..=row + x2].fill(true);
            }
            count = 0;
        }
        let Some(first) = (0..width).find(|&x| valid[row + x]) else {
            continue;
        };
        let last = (0..width)
            .rev()
            .find(|&x| valid[row + x])
            .expect("a valid pixel exists");
        for c in channels.iter_mut() {
            let (a, b) = (c[row + first], c[row + last]);
            c[row..row + first].fill(a);
            c[row + last + 1..row + width].fill(b);
        }
        valid[row..row + width].fill(true);
    }
    let full: Vec<usize> = (0..height)
        .filter(|&y| width > 0 && valid[y * width])
        .collect();
    if !full.is_empty() {
        for y in 0..height {
            if valid[y * width] {
                continue;
            }
            let src = full
                .iter()
                .rev()
                .find(|&&r| r < y)
                .or_else(|| full.iter().find(|&&r| r > y))
                .copied()
                .expect("some row is valid");
            for c in channels.iter_mut() {
                c.copy_within(src * width..(src + 1) * width, y * width);
            }
            valid[y * width..(y + 1) * width].fill(true);
        }
    }
    invalid_before - valid.iter().filter(|v| !**v).count()
}

/// What `score flow|stereo` needs to know of a KITTI map type: its folders and table labels,
/// how to read it, fill its holes and view it (as a dense prediction or as ground truth with
/// its validity), so that one [`score_dirs`] serves both.
trait KittiMap: Sized {
    /// How the map is scored ([`Flow`], [`Disparity`]).
    type Scored: Scored;
    /// The command's word (`score flow`, `score stereo`).
    const KIND: &'static str;
    /// The ground-truth folders, non-occluded and all pixels.
    const FOLDERS: [&'static str; 2];
    /// The accumulators' labels, in the order of `FOLDERS`.
    const LABELS: [&'static str; 2];
    /// Why a prediction with no valid pixel is one.
    const NO_VALID: &'static str;
    fn read(path: &Path) -> Result<Self>;
    fn size(&self) -> (usize, usize);
    fn valid_count(&self) -> usize;
    /// [`fill_invalid_like_devkit`] on every channel; the pixels filled.
    fn fill_invalid(&mut self) -> usize;
    /// The map as a prediction (every pixel valid, after the filling).
    fn dense(&self) -> <Self::Scored as Scored>::View<'_>;
    /// The map as ground truth, with its validity.
    fn gt_view(&self) -> <Self::Scored as Scored>::View<'_>;
}

impl KittiMap for FlowMap {
    type Scored = Flow;
    const KIND: &'static str = "flow";
    const FOLDERS: [&'static str; 2] = ["flow_noc", "flow_occ"];
    const LABELS: [&'static str; 2] = ["flow noc", "flow occ"];
    const NO_VALID: &'static str = "the B channel is 0 everywhere";
    fn read(path: &Path) -> Result<Self> {
        Ok(read_flow_png(path)?)
    }
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
    fn valid_count(&self) -> usize {
        FlowMap::valid_count(self)
    }
    fn fill_invalid(&mut self) -> usize {
        let (w, h) = self.size();
        let FlowMap { u, v, valid, .. } = self;
        fill_invalid_like_devkit(w, h, &mut [u.as_mut_slice(), v.as_mut_slice()], valid)
    }
    fn dense(&self) -> FlowView<'_> {
        FlowView::dense_map(self)
    }
    fn gt_view(&self) -> FlowView<'_> {
        FlowView::of_map(self)
    }
}

impl KittiMap for DispMap {
    type Scored = Disparity;
    const KIND: &'static str = "stereo";
    const FOLDERS: [&'static str; 2] = ["disp_noc_0", "disp_occ_0"];
    const LABELS: [&'static str; 2] = ["disp noc 0", "disp occ 0"];
    const NO_VALID: &'static str = "every disparity is 0";
    fn read(path: &Path) -> Result<Self> {
        Ok(read_disp_png(path)?)
    }
    fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
    fn valid_count(&self) -> usize {
        DispMap::valid_count(self)
    }
    fn fill_invalid(&mut self) -> usize {
        let (w, h) = self.size();
        let DispMap { disp, valid, .. } = self;
        fill_invalid_like_devkit(w, h, &mut [disp.as_mut_slice()], valid)
    }
    fn dense(&self) -> DispView<'_> {
        DispView::dense_map(self)
    }
    fn gt_view(&self) -> DispView<'_> {
        DispView::of_map(self)
    }
}

/// The errors of one scored image.
#[derive(Clone, Debug, Serialize)]
pub struct ImageScore {
    /// File name, e.g. `000000_10.png`.
    pub name: String,
    /// Predicted pixels that were invalid (flow: B = 0; disparity: 0) and filled.
    pub filled_pixels: usize,
    /// Counts against the non-occluded ground truth (`flow_noc`, `disp_noc_0`).
    pub noc: ImageErrors,
    /// Counts against the all-pixel ground truth (`flow_occ`, `disp_occ_0`).
    pub occ: ImageErrors,
}

/// The errors of one scored flow image.
pub type FlowImageScore = ImageScore;
/// The errors of one scored disparity image.
pub type StereoImageScore = ImageScore;

/// The result of `score flow|stereo`: the KITTI tables (EPE and Fl, or EPE and D1) for
/// non-occluded and all pixels.
#[derive(Clone, Debug, Serialize)]
pub struct DirScore {
    /// `flow` or `stereo`, for the printed header.
    #[serde(skip)]
    kind: &'static str,
    /// Prediction folder.
    pub pred: PathBuf,
    /// Ground-truth split folder.
    pub gt: PathBuf,
    /// Images scored.
    pub images: usize,
    /// Whether `obj_map/` gave the background/foreground split.
    pub object_maps: bool,
    /// Predicted pixels filled over all images (see [`fill_invalid_like_devkit`]).
    pub filled_pixels: usize,
    /// Against the non-occluded ground truth (`flow_noc`, `disp_noc_0`).
    pub noc: OutlierMetrics,
    /// Against the all-pixel ground truth (`flow_occ`, `disp_occ_0`).
    pub occ: OutlierMetrics,
    /// Per image.
    pub per_image: Vec<ImageScore>,
}

/// The result of `score flow`: EPE and Fl.
pub type FlowScore = DirScore;
/// The result of `score stereo`: EPE and D1.
pub type StereoScore = DirScore;

/// The printed table of `score flow|stereo`: a header line, the filled pixels, then the
/// non-occluded and the all-pixel tables.
impl fmt::Display for DirScore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "score {}: {} images of {} against {}{}",
            self.kind,
            self.images,
            self.pred.display(),
            self.gt.display(),
            if self.object_maps {
                " (obj_map: background/foreground)"
            } else {
                " (no obj_map/)"
            }
        )?;
        writeln!(
            f,
            "invalid predicted pixels filled as the KITTI devkit: {}",
            self.filled_pixels
        )?;
        writeln!(f)?;
        writeln!(f, "{}", self.noc)?;
        writeln!(f)?;
        write!(f, "{}", self.occ)
    }
}

/// Scores the KITTI PNGs `pred/NNNNNN_10.png` of `M` against the two ground-truth folders
/// `M::FOLDERS` of `gt` (a KITTI-2015 `training/` folder, or its parent), with `gt/obj_map`
/// for the background/foreground split when that folder exists.
fn score_dirs<M: KittiMap>(pred: &Path, gt: &Path) -> Result<DirScore> {
    let [noc_folder, occ_folder] = M::FOLDERS;
    let gt_dir = split_dir(gt, noc_folder)?;
    if !gt_dir.join(occ_folder).is_dir() {
        return Err(failed(format!(
            "{}: no `{occ_folder}/` folder",
            gt_dir.display()
        )));
    }
    let files = match_predictions(pred, &gt_dir, noc_folder)?;
    let config = EvalConfig::default();
    let mut noc = Accumulator::<M::Scored>::new(M::LABELS[0], config);
    let mut occ = Accumulator::<M::Scored>::new(M::LABELS[1], config);
    let mut per_image = Vec::with_capacity(files.len());
    let mut object_maps = false;
    for (stem, path) in &files {
        let mut p = M::read(path)?;
        let noc_path = gt_dir.join(noc_folder).join(format!("{stem}.png"));
        let occ_path = gt_dir.join(occ_folder).join(format!("{stem}.png"));
        let g_noc = M::read(&noc_path)?;
        let g_occ = M::read(&occ_path)?;
        let size = g_noc.size();
        check_same_size(path, p.size(), &noc_path, size)?;
        check_same_size(&occ_path, g_occ.size(), &noc_path, size)?;
        let obj = load_obj_ids(&gt_dir, stem, size, &noc_path)?;
        object_maps |= obj.is_some();
        if p.valid_count() == 0 {
            return Err(failed(format!(
                "{}: no valid pixel ({})",
                path.display(),
                M::NO_VALID
            )));
        }
        let filled = p.fill_invalid();
        let view = p.dense();
        let e_noc = noc
            .add(&view, &g_noc.gt_view(), obj.as_deref())
            .map_err(PipelineError::eval_at(path))?;
        let e_occ = occ
            .add(&view, &g_occ.gt_view(), obj.as_deref())
            .map_err(PipelineError::eval_at(path))?;
        per_image.push(ImageScore {
            name: format!("{stem}.png"),
            filled_pixels: filled,
            noc: e_noc,
            occ: e_occ,
        });
    }
    Ok(DirScore {
        kind: M::KIND,
        pred: pred.to_path_buf(),
        gt: gt_dir,
        images: files.len(),
        object_maps,
        filled_pixels: per_image.iter().map(|i| i.filled_pixels).sum(),
        noc: noc.metrics(),
        occ: occ.metrics(),
        per_image,
    })
}

/// Scores KITTI flow PNGs `pred/NNNNNN_10.png` against `gt/flow_noc` and `gt/flow_occ`
/// (`gt` = a KITTI-2015 `training/` folder, or its parent), with `gt/obj_map` for the
/// background/foreground split when that folder exists. See the module doc for the rules on
/// holes, sizes and files.
pub fn score_flow_dirs(pred: &Path, gt: &Path) -> Result<FlowScore> {
    score_dirs::<FlowMap>(pred, gt)
}

/// Scores KITTI disparity PNGs `pred/NNNNNN_10.png` against `gt/disp_noc_0` and
/// `gt/disp_occ_0` (same rules as [`score_flow_dirs`]).
pub fn score_stereo_dirs(pred: &Path, gt: &Path) -> Result<StereoScore> {
    score_dirs::<DispMap>(pred, gt)
}
