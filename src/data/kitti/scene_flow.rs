//! KITTI scene flow 2015 layout: `training/image_2|3/NNNNNN_1{0,1}.png`, `flow_occ/`,
//! `flow_noc/`, `disp_occ_0|1/`, `disp_noc_0|1/`, `obj_map/` (all `NNNNNN_10.png`) and
//! `calib_cam_to_cam/NNNNNN.txt`. The synthetic generator writes the same layout.

use std::path::{Path, PathBuf};

use super::calib::{Calib, read_cam_to_cam};
use super::disp::{DispMap, read_disp_png};
use super::flow::{FlowMap, read_flow_png};
use super::obj_map::{ObjMap, read_obj_map_png};
use super::{StereoQuad, check_size, list_png_stems};
use crate::data::error::{DataError, Result};

/// Which disparity ground truth (KITTI 2015 folder names).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DispKind {
    /// `disp_occ_0`: disparity at t, all pixels with ground truth.
    Occ0,
    /// `disp_noc_0`: disparity at t, pixels also visible in the right image.
    Noc0,
    /// `disp_occ_1`: disparity at t+1 of each t pixel's point, on the t pixel grid.
    Occ1,
    /// `disp_noc_1`: as `Occ1`, non-occluded pixels only.
    Noc1,
}

impl DispKind {
    /// The folder name.
    pub fn folder(self) -> &'static str {
        match self {
            DispKind::Occ0 => "disp_occ_0",
            DispKind::Noc0 => "disp_noc_0",
            DispKind::Occ1 => "disp_occ_1",
            DispKind::Noc1 => "disp_noc_1",
        }
    }
}

/// A KITTI-2015-layout split folder (`…/training`).
#[derive(Clone, Debug)]
pub struct SceneFlowDataset {
    /// The split folder holding `image_2`, `image_3`, …
    pub dir: PathBuf,
    /// The pair indices found in `image_2` (from `NNNNNN_10.png`), ascending.
    pub indices: Vec<usize>,
}

/// One pair with whatever ground truth the folder has.
#[derive(Clone, Debug)]
pub struct SceneFlowSample {
    /// Pair index.
    pub index: usize,
    /// The four images.
    pub images: StereoQuad,
    /// Calibration.
    pub calib: Calib,
    /// `flow_occ`, if the folder exists.
    pub flow_occ: Option<FlowMap>,
    /// `flow_noc`, if the folder exists.
    pub flow_noc: Option<FlowMap>,
    /// `disp_occ_0`, if the folder exists.
    pub disp_occ_0: Option<DispMap>,
    /// `disp_noc_0`, if the folder exists.
    pub disp_noc_0: Option<DispMap>,
    /// `disp_occ_1`, if the folder exists.
    pub disp_occ_1: Option<DispMap>,
    /// `disp_noc_1`, if the folder exists.
    pub disp_noc_1: Option<DispMap>,
    /// `obj_map`, if the folder exists.
    pub obj_map: Option<ObjMap>,
}

impl SceneFlowDataset {
    /// Opens `root`, which is either the split folder itself or a KITTI 2015 root holding
    /// `training/`. Errors: no `image_2` folder, no `NNNNNN_10.png` frames.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref();
        let dir = if root.join("image_2").is_dir() {
            root.to_path_buf()
        } else {
            root.join("training")
        };
        let stems = list_png_stems(&dir.join("image_2"), "KITTI 2015 left images (image_2)")?;
        let mut indices: Vec<usize> = stems
            .iter()
            .filter_map(|s| s.strip_suffix("_10"))
            .filter_map(|s| s.parse().ok())
            .collect();
        indices.sort_unstable();
        if indices.is_empty() {
            return Err(DataError::Layout {
                path: dir.join("image_2"),
                message: "no NNNNNN_10.png frames".into(),
            });
        }
        Ok(SceneFlowDataset { dir, indices })
    }

    /// Path of an image: `eye` 2 (left) or 3 (right), `frame` 10 (t) or 11 (t+1).
    pub fn image_path(&self, index: usize, eye: u8, frame: u8) -> PathBuf {
        self.dir
            .join(format!("image_{eye}"))
            .join(format!("{index:06}_{frame}.png"))
    }

    /// Path of a ground-truth file `folder/NNNNNN_10.png`.
    pub fn gt_path(&self, folder: &str, index: usize) -> PathBuf {
        self.dir.join(folder).join(format!("{index:06}_10.png"))
    }

    /// Path of `calib_cam_to_cam/NNNNNN.txt`.
    pub fn calib_path(&self, index: usize) -> PathBuf {
        self.dir
            .join("calib_cam_to_cam")
            .join(format!("{index:06}.txt"))
    }

    /// The four images of pair `index`, all of the same size.
    pub fn load_images(&self, index: usize) -> Result<StereoQuad> {
        let p = [
            self.image_path(index, 2, 10),
            self.image_path(index, 3, 10),
            self.image_path(index, 2, 11),
            self.image_path(index, 3, 11),
        ];
        StereoQuad::load([&p[0], &p[1], &p[2], &p[3]])
    }

    /// The calibration of pair `index`.
    pub fn load_calib(&self, index: usize) -> Result<Calib> {
        read_cam_to_cam(self.calib_path(index))
    }

    /// `flow_occ` (`occ = true`) or `flow_noc`, checked against `size` when given.
    pub fn load_flow(
        &self,
        index: usize,
        occ: bool,
        size: Option<(usize, usize)>,
    ) -> Result<FlowMap> {
        let path = self.gt_path(if occ { "flow_occ" } else { "flow_noc" }, index);
        let f = read_flow_png(&path)?;
        if let Some(s) = size {
            check_size(&path, "the left image", s, (f.width, f.height))?;
        }
        Ok(f)
    }

    /// A disparity map, checked against `size` when given.
    pub fn load_disp(
        &self,
        index: usize,
        kind: DispKind,
        size: Option<(usize, usize)>,
    ) -> Result<DispMap> {
        let path = self.gt_path(kind.folder(), index);
        let d = read_disp_png(&path)?;
        if let Some(s) = size {
            check_size(&path, "the left image", s, (d.width, d.height))?;
        }
        Ok(d)
    }

    /// The instance map, checked against `size` when given.
    pub fn load_obj_map(&self, index: usize, size: Option<(usize, usize)>) -> Result<ObjMap> {
        let path = self.gt_path("obj_map", index);
        let m = read_obj_map_png(&path)?;
        if let Some(s) = size {
            check_size(&path, "the left image", s, (m.width, m.height))?;
        }
        Ok(m)
    }

    fn has(&self, folder: &str) -> bool {
        self.dir.join(folder).is_dir()
    }

    /// Images, calibration and every ground truth whose folder exists (a folder that exists
    /// but lacks this pair's file is an error), all checked against the left image's size.
    pub fn load_sample(&self, index: usize) -> Result<SceneFlowSample> {
        let images = self.load_images(index)?;
        let size = Some(images.size());
        let calib = self.load_calib(index)?;
        let flow = |occ: bool, folder: &str| -> Result<Option<FlowMap>> {
            if self.has(folder) {
                self.load_flow(index, occ, size).map(Some)
            } else {
                Ok(None)
            }
        };
        let disp = |kind: DispKind| -> Result<Option<DispMap>> {
            if self.has(kind.folder()) {
                self.load_disp(index, kind, size).map(Some)
            } else {
                Ok(None)
            }
        };
        Ok(SceneFlowSample {
            index,
            flow_occ: flow(true, "flow_occ")?,
            flow_noc: flow(false, "flow_noc")?,
            disp_occ_0: disp(DispKind::Occ0)?,
            disp_noc_0: disp(DispKind::Noc0)?,
            disp_occ_1: disp(DispKind::Occ1)?,
            disp_noc_1: disp(DispKind::Noc1)?,
            obj_map: if self.has("obj_map") {
                Some(self.load_obj_map(index, size)?)
            } else {
                None
            },
            images,
            calib,
        })
    }
}
