//! KITTI raw drives: `DATE/DATE_drive_NNNN_sync/image_02|03/data/*.png` with
//! `DATE/calib_cam_to_cam.txt` (`P_rect_02`, `P_rect_03`, `S_rect_02`).

use std::path::{Path, PathBuf};

use super::calib::{Calib, read_raw_calib};
use super::{check_size, list_dirs, list_png_stems};
use crate::data::error::{DataError, Result};
use crate::data::image::ImageF32;

/// One synchronised, rectified raw drive.
#[derive(Clone, Debug)]
pub struct RawDrive {
    /// The date folder name, e.g. `2011_09_26`.
    pub date: String,
    /// The drive folder name, e.g. `2011_09_26_drive_0001_sync`.
    pub name: String,
    /// The drive folder.
    pub dir: PathBuf,
    /// Rectified colour calibration of the date.
    pub calib: Calib,
    /// `S_rect_02`: the rectified image size (width, height).
    pub image_size: (usize, usize),
    /// Frame stems (`0000000000`, …), sorted, present in both `image_02` and `image_03`.
    pub frames: Vec<String>,
}

fn is_date(name: &str) -> bool {
    let b = name.as_bytes();
    b.len() == 10
        && b[4] == b'_'
        && b[7] == b'_'
        && b.iter()
            .enumerate()
            .all(|(i, c)| i == 4 || i == 7 || c.is_ascii_digit())
}

/// Every drive under `root` (which holds the `DATE` folders), sorted by name.
pub fn list_raw_drives(root: impl AsRef<Path>) -> Result<Vec<RawDrive>> {
    let root = root.as_ref();
    let mut drives = Vec::new();
    for (date, date_dir) in list_dirs(root, "KITTI raw root", is_date)? {
        let prefix = format!("{date}_drive_");
        for (name, _) in list_dirs(&date_dir, "KITTI raw date folder", |n| {
            n.starts_with(&prefix) && n.ends_with("_sync")
        })? {
            drives.push(RawDrive::open(&date_dir, &name)?);
        }
    }
    if drives.is_empty() {
        return Err(DataError::Layout {
            path: root.to_path_buf(),
            message: "no DATE/DATE_drive_NNNN_sync folders".into(),
        });
    }
    Ok(drives)
}

impl RawDrive {
    /// Opens drive `name` in `date_dir`, reading the date's calibration and listing frames.
    /// Errors: missing calibration, no frames, a left frame without its right frame.
    pub fn open(date_dir: &Path, name: &str) -> Result<RawDrive> {
        let date = date_dir
            .file_name()
            .and_then(|s| s.to_str())
            .unwrap_or_default()
            .to_string();
        let (calib, image_size) = read_raw_calib(date_dir.join("calib_cam_to_cam.txt"))?;
        let dir = date_dir.join(name);
        let left = list_png_stems(
            &dir.join("image_02/data"),
            "left colour frames (image_02/data)",
        )?;
        let right = list_png_stems(
            &dir.join("image_03/data"),
            "right colour frames (image_03/data)",
        )?;
        if left.is_empty() {
            return Err(DataError::Layout {
                path: dir.join("image_02/data"),
                message: "no PNG frames".into(),
            });
        }
        if let Some(missing) = left.iter().find(|s| right.binary_search(s).is_err()) {
            return Err(DataError::Missing {
                path: dir.join("image_03/data").join(format!("{missing}.png")),
                what: "right frame of a left frame".into(),
            });
        }
        Ok(RawDrive {
            date,
            name: name.to_string(),
            dir,
            calib,
            image_size,
            frames: left,
        })
    }

    /// Path of left (`image_02`) frame `i`.
    pub fn left_path(&self, i: usize) -> PathBuf {
        self.dir
            .join("image_02/data")
            .join(format!("{}.png", self.frames[i]))
    }

    /// Path of right (`image_03`) frame `i`.
    pub fn right_path(&self, i: usize) -> PathBuf {
        self.dir
            .join("image_03/data")
            .join(format!("{}.png", self.frames[i]))
    }

    /// Loads the stereo pair of frame `i`, checking both against `S_rect_02`.
    pub fn load_stereo(&self, i: usize) -> Result<(ImageF32, ImageF32)> {
        let (lp, rp) = (self.left_path(i), self.right_path(i));
        let l = ImageF32::load_png(&lp)?;
        check_size(
            &lp,
            "S_rect_02 of calib_cam_to_cam.txt",
            self.image_size,
            (l.width, l.height),
        )?;
        let r = ImageF32::load_png(&rp)?;
        check_size(
            &rp,
            "the left image",
            (l.width, l.height),
            (r.width, r.height),
        )?;
        Ok((l, r))
    }
}
