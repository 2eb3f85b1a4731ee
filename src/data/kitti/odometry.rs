//! KITTI odometry layout: `sequences/SS/image_2|3/NNNNNN.png`, `sequences/SS/calib.txt`,
//! `sequences/SS/times.txt`, and `poses/SS.txt` (camera-to-world of KITTI's cam 0; the
//! synthetic generator writes cam 0 = cam 2, see [`super::calib::write_odometry_calib`]).

use std::path::{Path, PathBuf};

use super::calib::{Calib, read_odometry_calib};
use super::pose::{Pose, read_poses, read_times};
use super::{list_dirs, list_png_stems};
use crate::data::error::{DataError, Result};

/// One odometry sequence.
#[derive(Clone, Debug)]
pub struct OdometrySequence {
    /// Sequence id, e.g. `09`.
    pub id: String,
    /// `sequences/SS`.
    pub dir: PathBuf,
    /// From `calib.txt` (P2, P3).
    pub calib: Calib,
    /// Frame stems present in both `image_2` and `image_3`, sorted.
    pub frames: Vec<String>,
    /// `times.txt`, if present (one per frame).
    pub times: Option<Vec<f64>>,
    /// `poses/SS.txt`, if present (one per frame).
    pub poses: Option<Vec<Pose>>,
}

/// The sequence ids under `root/sequences`, sorted.
pub fn list_sequences(root: impl AsRef<Path>) -> Result<Vec<String>> {
    let dir = root.as_ref().join("sequences");
    Ok(
        list_dirs(&dir, "KITTI odometry sequences folder", |_| true)?
            .into_iter()
            .map(|(n, _)| n)
            .collect(),
    )
}

impl OdometrySequence {
    /// Opens sequence `id` of the dataset at `root` (the folder holding `sequences/` and
    /// `poses/`). Errors: missing calibration or images, a left frame without its right frame,
    /// times or poses whose count differs from the frame count, malformed lines.
    pub fn open(root: impl AsRef<Path>, id: &str) -> Result<Self> {
        let root = root.as_ref();
        let dir = root.join("sequences").join(id);
        let calib = read_odometry_calib(dir.join("calib.txt"))?;
        let left = list_png_stems(&dir.join("image_2"), "left colour frames (image_2)")?;
        let right = list_png_stems(&dir.join("image_3"), "right colour frames (image_3)")?;
        if left.is_empty() {
            return Err(DataError::Layout {
                path: dir.join("image_2"),
                message: "no PNG frames".into(),
            });
        }
        if let Some(m) = left.iter().find(|s| right.binary_search(s).is_err()) {
            return Err(DataError::Missing {
                path: dir.join("image_3").join(format!("{m}.png")),
                what: "right frame of a left frame".into(),
            });
        }
        let times_path = dir.join("times.txt");
        let times = if times_path.exists() {
            let t = read_times(&times_path)?;
            count_check(&times_path, t.len(), left.len(), "timestamps")?;
            Some(t)
        } else {
            None
        };
        let poses_path = root.join("poses").join(format!("{id}.txt"));
        let poses = if poses_path.exists() {
            let p = read_poses(&poses_path)?;
            count_check(&poses_path, p.len(), left.len(), "poses")?;
            Some(p)
        } else {
            None
        };
        Ok(OdometrySequence {
            id: id.to_string(),
            dir,
            calib,
            frames: left,
            times,
            poses,
        })
    }

    /// Path of left frame `i`.
    pub fn left_path(&self, i: usize) -> PathBuf {
        self.dir
            .join("image_2")
            .join(format!("{}.png", self.frames[i]))
    }

    /// Path of right frame `i`.
    pub fn right_path(&self, i: usize) -> PathBuf {
        self.dir
            .join("image_3")
            .join(format!("{}.png", self.frames[i]))
    }
}

fn count_check(path: &Path, found: usize, frames: usize, what: &str) -> Result<()> {
    if found != frames {
        return Err(DataError::Parse {
            path: path.to_path_buf(),
            line: 0,
            message: format!("{found} {what} for {frames} frames"),
        });
    }
    Ok(())
}
