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
use crate::eval::{
    DispAccumulator, DispEvalConfig, DispMetrics, DispView, FlowAccumulator, FlowEvalConfig,
    FlowMetrics, FlowView, ImageErrors,
};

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

fn flow_gt_view(g: &FlowMap) -> FlowView<'_> {
    FlowView {
        width: g.width,
        height: g.height,
        u: &g.u,
        v: &g.v,
        valid: Some(&g.valid),
    }
}

fn disp_gt_view(g: &DispMap) -> DispView<'_> {
    DispView {
        width: g.width,
        height: g.height,
        disp: &g.disp,
        valid: Some(&g.valid),
    }
}

// ---------------------------------------------------------------------------------------------
// score flow
// ---------------------------------------------------------------------------------------------

/// The errors of one scored flow image.
#[derive(Clone, Debug, Serialize)]
pub struct FlowImageScore {
    /// File name, e.g. `000000_10.png`.
    pub name: String,
    /// Predicted pixels that were invalid (B = 0) and filled.
    pub filled_pixels: usize,
    /// Counts against `flow_noc`.
    pub noc: ImageErrors,
    /// Counts against `flow_occ`.
    pub occ: ImageErrors,
}

/// The result of `score flow`: the KITTI flow tables for non-occluded and all pixels.
#[derive(Clone, Debug, Serialize)]
pub struct FlowScore {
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
    /// EPE and Fl against `flow_noc`.
    pub noc: FlowMetrics,
    /// EPE and Fl against `flow_occ`.
    pub occ: FlowMetrics,
    /// Per image.
    pub per_image: Vec<FlowImageScore>,
}

impl fmt::Display for FlowScore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let header = (
            self.images,
            self.pred.as_path(),
            self.gt.as_path(),
            self.object_maps,
        );
        fmt_dir_score(f, "flow", header, self.filled_pixels, &self.noc, &self.occ)
    }
}

/// The printed table of `score flow|stereo`: a header line, the filled pixels, then the
/// non-occluded and the all-pixel tables.
fn fmt_dir_score(
    f: &mut fmt::Formatter<'_>,
    kind: &str,
    (images, pred, gt, object_maps): (usize, &Path, &Path, bool),
    filled_pixels: usize,
    noc: &dyn fmt::Display,
    occ: &dyn fmt::Display,
) -> fmt::Result {
    writeln!(
        f,
        "score {kind}: {} images of {} against {}{}",
        images,
        pred.display(),
        gt.display(),
        if object_maps {
            " (obj_map: background/foreground)"
        } else {
            " (no obj_map/)"
        }
    )?;
    writeln!(
        f,
        "invalid predicted pixels filled as the KITTI devkit: {}",
        filled_pixels
    )?;
    writeln!(f)?;
    writeln!(f, "{}", noc)?;
    writeln!(f)?;
    write!(f, "{}", occ)
}

/// Scores KITTI flow PNGs `pred/NNNNNN_10.png` against `gt/flow_noc` and `gt/flow_occ`
/// (`gt` = a KITTI-2015 `training/` folder, or its parent), with `gt/obj_map` for the
/// background/foreground split when that folder exists. See the module doc for the rules on
/// holes, sizes and files.
pub fn score_flow_dirs(pred: &Path, gt: &Path) -> Result<FlowScore> {
    let gt_dir = split_dir(gt, "flow_noc")?;
    if !gt_dir.join("flow_occ").is_dir() {
        return Err(failed(format!(
            "{}: no `flow_occ/` folder",
            gt_dir.display()
        )));
    }
    let files = match_predictions(pred, &gt_dir, "flow_noc")?;
    let config = FlowEvalConfig::default();
    let mut noc = FlowAccumulator::new("flow noc", config);
    let mut occ = FlowAccumulator::new("flow occ", config);
    let mut per_image = Vec::with_capacity(files.len());
    let mut object_maps = false;
    for (stem, path) in &files {
        let mut p = read_flow_png(path)?;
        let noc_path = gt_dir.join("flow_noc").join(format!("{stem}.png"));
        let occ_path = gt_dir.join("flow_occ").join(format!("{stem}.png"));
        let g_noc = read_flow_png(&noc_path)?;
        let g_occ = read_flow_png(&occ_path)?;
        let size = (g_noc.width, g_noc.height);
        check_same_size(path, (p.width, p.height), &noc_path, size)?;
        check_same_size(&occ_path, (g_occ.width, g_occ.height), &noc_path, size)?;
        let obj = load_obj_ids(&gt_dir, stem, size, &noc_path)?;
        object_maps |= obj.is_some();
        if p.valid_count() == 0 {
            return Err(failed(format!(
                "{}: no valid pixel (the B channel is 0 everywhere)",
                path.display()
            )));
        }
        let filled = {
            let FlowMap { u, v, valid, .. } = &mut p;
            fill_invalid_like_devkit(
                size.0,
                size.1,
                &mut [u.as_mut_slice(), v.as_mut_slice()],
                valid,
            )
        };
        let view = FlowView::dense(p.width, p.height, &p.u, &p.v);
        let e_noc = noc
            .add(&view, &flow_gt_view(&g_noc), obj.as_deref())
            .map_err(PipelineError::eval_at(path))?;
        let e_occ = occ
            .add(&view, &flow_gt_view(&g_occ), obj.as_deref())
            .map_err(PipelineError::eval_at(path))?;
        per_image.push(FlowImageScore {
            name: format!("{stem}.png"),
            filled_pixels: filled,
            noc: e_noc,
            occ: e_occ,
        });
    }
    Ok(FlowScore {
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

// ---------------------------------------------------------------------------------------------
// score stereo
// ---------------------------------------------------------------------------------------------

/// The errors of one scored disparity image.
#[derive(Clone, Debug, Serialize)]
pub struct StereoImageScore {
    /// File name.
    pub name: String,
    /// Predicted pixels that were 0 (invalid) and filled.
    pub filled_pixels: usize,
    /// Counts against `disp_noc_0`.
    pub noc: ImageErrors,
    /// Counts against `disp_occ_0`.
    pub occ: ImageErrors,
}

/// The result of `score stereo`: EPE and D1 for non-occluded and all pixels.
#[derive(Clone, Debug, Serialize)]
pub struct StereoScore {
    /// Prediction folder.
    pub pred: PathBuf,
    /// Ground-truth split folder.
    pub gt: PathBuf,
    /// Images scored.
    pub images: usize,
    /// Whether `obj_map/` gave the background/foreground split.
    pub object_maps: bool,
    /// Predicted pixels filled over all images.
    pub filled_pixels: usize,
    /// Against `disp_noc_0`.
    pub noc: DispMetrics,
    /// Against `disp_occ_0`.
    pub occ: DispMetrics,
    /// Per image.
    pub per_image: Vec<StereoImageScore>,
}

impl fmt::Display for StereoScore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let header = (
            self.images,
            self.pred.as_path(),
            self.gt.as_path(),
            self.object_maps,
        );
        fmt_dir_score(
            f,
            "stereo",
            header,
            self.filled_pixels,
            &self.noc,
            &self.occ,
        )
    }
}

/// Scores KITTI disparity PNGs `pred/NNNNNN_10.png` against `gt/disp_noc_0` and
/// `gt/disp_occ_0` (same rules as [`score_flow_dirs`]).
pub fn score_stereo_dirs(pred: &Path, gt: &Path) -> Result<StereoScore> {
    let gt_dir = split_dir(gt, "disp_noc_0")?;
    if !gt_dir.join("disp_occ_0").is_dir() {
        return Err(failed(format!(
            "{}: no `disp_occ_0/` folder",
            gt_dir.display()
        )));
    }
    let files = match_predictions(pred, &gt_dir, "disp_noc_0")?;
    let config = DispEvalConfig::default();
    let mut noc = DispAccumulator::new("disp noc 0", config);
    let mut occ = DispAccumulator::new("disp occ 0", config);
    let mut per_image = Vec::with_capacity(files.len());
    let mut object_maps = false;
    for (stem, path) in &files {
        let mut p = read_disp_png(path)?;
        let noc_path = gt_dir.join("disp_noc_0").join(format!("{stem}.png"));
        let occ_path = gt_dir.join("disp_occ_0").join(format!("{stem}.png"));
        let g_noc = read_disp_png(&noc_path)?;
        let g_occ = read_disp_png(&occ_path)?;
        let size = (g_noc.width, g_noc.height);
        check_same_size(path, (p.width, p.height), &noc_path, size)?;
        check_same_size(&occ_path, (g_occ.width, g_occ.height), &noc_path, size)?;
        let obj = load_obj_ids(&gt_dir, stem, size, &noc_path)?;
        object_maps |= obj.is_some();
        if p.valid_count() == 0 {
            return Err(failed(format!(
                "{}: no valid pixel (every disparity is 0)",
                path.display()
            )));
        }
        let filled = {
            let DispMap { disp, valid, .. } = &mut p;
            fill_invalid_like_devkit(size.0, size.1, &mut [disp.as_mut_slice()], valid)
        };
        let view = DispView::dense(p.width, p.height, &p.disp);
        let e_noc = noc
            .add(&view, &disp_gt_view(&g_noc), obj.as_deref())
            .map_err(PipelineError::eval_at(path))?;
        let e_occ = occ
            .add(&view, &disp_gt_view(&g_occ), obj.as_deref())
            .map_err(PipelineError::eval_at(path))?;
        per_image.push(StereoImageScore {
            name: format!("{stem}.png"),
            filled_pixels: filled,
            noc: e_noc,
            occ: e_occ,
        });
    }
    Ok(StereoScore {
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
