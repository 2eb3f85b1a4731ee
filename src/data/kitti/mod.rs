//! KITTI file formats and folder layouts (SPEC §10): codecs for flow, disparity, instance
//! maps, calibration and poses (each read and write), and readers for the three datasets the
//! crate uses — raw drives, scene flow 2015 and odometry.

pub mod calib;
pub mod disp;
pub mod flow;
pub mod obj_map;
pub mod odometry;
pub mod pose;
pub mod raw;
pub mod scene_flow;

use std::path::{Path, PathBuf};

pub use calib::{
    Calib, CxRule, KeyValueFile, read_calib_any, read_cam_to_cam, read_odometry_calib,
    read_raw_calib, write_cam_to_cam, write_odometry_calib,
};
pub use disp::{DispMap, read_disp_png, write_disp_png};
pub use flow::{FlowMap, read_flow_png, write_flow_png};
pub use obj_map::{ObjMap, read_obj_map_png, write_obj_map_png};
pub use odometry::{OdometrySequence, list_sequences};
pub use pose::{
    Pose, read_poses, read_poses_with_lines, read_times, relative_pose, write_poses, write_times,
};
pub use raw::{RawDrive, list_raw_drives};
pub use scene_flow::{DispKind, SceneFlowDataset, SceneFlowSample};

use super::error::{DataError, Result};
use super::image::ImageF32;

/// The four images of one training sample: left/right at `t` and `t+1`, same size.
#[derive(Clone, Debug, PartialEq)]
pub struct StereoQuad {
    /// Left image at t, `I^L_t`.
    pub left_t: ImageF32,
    /// Right image at t, `I^R_t`.
    pub right_t: ImageF32,
    /// Left image at t+1, `I^L_{t+1}`.
    pub left_t1: ImageF32,
    /// Right image at t+1, `I^R_{t+1}`.
    pub right_t1: ImageF32,
}

impl StereoQuad {
    /// Loads four images and checks that they all have the size of the first.
    pub fn load(paths: [&Path; 4]) -> Result<Self> {
        let imgs: Vec<ImageF32> = paths
            .iter()
            .map(ImageF32::load_png)
            .collect::<Result<_>>()?;
        let (w, h) = (imgs[0].width, imgs[0].height);
        for (img, p) in imgs.iter().zip(paths).skip(1) {
            check_size(
                p,
                &format!("{}", paths[0].display()),
                (w, h),
                (img.width, img.height),
            )?;
        }
        let mut it = imgs.into_iter();
        Ok(StereoQuad {
            left_t: it.next().expect("4 images"),
            right_t: it.next().expect("4 images"),
            left_t1: it.next().expect("4 images"),
            right_t1: it.next().expect("4 images"),
        })
    }

    /// Width and height (of every image).
    pub fn size(&self) -> (usize, usize) {
        (self.left_t.width, self.left_t.height)
    }
}

/// Fails with [`DataError::SizeMismatch`] when `found != expected`.
pub fn check_size(
    path: &Path,
    what: &str,
    expected: (usize, usize),
    found: (usize, usize),
) -> Result<()> {
    if expected != found {
        return Err(DataError::size(path, what, expected, found));
    }
    Ok(())
}

/// The stems (file names without `.png`) of the PNG files in `dir`, sorted.
pub fn list_png_stems(dir: &Path, what: &str) -> Result<Vec<String>> {
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, what, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| DataError::io(dir, what, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(stem) = name.strip_suffix(".png") {
            out.push(stem.to_string());
        }
    }
    out.sort();
    Ok(out)
}

/// The sub-folders of `dir` whose names satisfy `keep`, sorted.
pub(crate) fn list_dirs(
    dir: &Path,
    what: &str,
    keep: impl Fn(&str) -> bool,
) -> Result<Vec<(String, PathBuf)>> {
    let rd = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, what, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| DataError::io(dir, what, e))?;
        let path = entry.path();
        if !path.is_dir() {
            continue;
        }
        if let Some(name) = entry.file_name().to_str()
            && keep(name)
        {
            out.push((name.to_string(), path));
        }
    }
    out.sort();
    Ok(out)
}
