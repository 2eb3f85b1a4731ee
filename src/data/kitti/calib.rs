//! KITTI calibration files (SPEC §10) and the camera model [`Calib`] every consumer uses.
//!
//! - Odometry `calib.txt`: lines `P0:` … `P3:` with 12 floats (3×4 row-major).
//! - Scene flow 2015 `calib_cam_to_cam/NNNNNN.txt` and raw `DATE/calib_cam_to_cam.txt`:
//!   `P_rect_02`, `P_rect_03` (and, in raw, `S_rect_02` = image size).
//!
//! In every case `K = P2[:, :3]` and the colour baseline `B = (P2[0,3] − P3[0,3]) / P2[0,0]`.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::Path;

use nalgebra::Matrix3;

use crate::data::error::{DataError, Result};

/// How the principal point follows a resize by factor `s` (SPEC §0).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum CxRule {
    /// `cx' = s·(cx + 0.5) − 0.5`: exact for pixel centres at integer coordinates (default).
    #[default]
    Exact,
    /// `cx' = s·cx`, as SfMLearner / GeoNet do (off by `(s − 1)/2` px).
    SfmLearner,
}

/// Intrinsics of the left colour camera (KITTI cam 2) and the stereo baseline.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Calib {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (pixel centres at integers).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Distance between the left and right colour cameras, metres (> 0).
    pub baseline: f64,
}

impl Calib {
    /// KITTI's typical colour-camera calibration (drive 2011_09_26) at 1242×375.
    pub const KITTI_1242X375: Calib = Calib {
        fx: 721.5377,
        fy: 721.5377,
        cx: 609.5593,
        cy: 172.854,
        baseline: 0.54,
    };

    /// The 3×3 intrinsic matrix `[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// K as 9 row-major f32 values (the batch layout).
    pub fn k_row_major_f32(&self) -> [f32; 9] {
        [
            self.fx as f32,
            0.0,
            self.cx as f32,
            0.0,
            self.fy as f32,
            self.cy as f32,
            0.0,
            0.0,
            1.0,
        ]
    }

    /// The calibration after resizing the image by `sx` along x and `sy` along y.
    pub fn scaled(&self, sx: f64, sy: f64, rule: CxRule) -> Calib {
        let (cx, cy) = match rule {
            CxRule::Exact => (sx * (self.cx + 0.5) - 0.5, sy * (self.cy + 0.5) - 0.5),
            CxRule::SfmLearner => (sx * self.cx, sy * self.cy),
        };
        Calib {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx,
            cy,
            baseline: self.baseline,
        }
    }

    /// The calibration of the mirrored image of width `width`: `cx → W − 1 − cx` (SPEC §1).
    pub fn flipped(&self, width: usize) -> Calib {
        Calib {
            cx: (width as f64 - 1.0) - self.cx,
            ..*self
        }
    }

    /// Disparity of a point at `depth` metres: `fx·B / depth`.
    pub fn disparity_of_depth(&self, depth: f64) -> f64 {
        self.fx * self.baseline / depth
    }

    /// Builds a calibration from the rectified colour projections P2 and P3 (3×4 row-major),
    /// checking zero skew, positive focal lengths, finite values and a positive baseline.
    pub fn from_projections(p2: &[f64; 12], p3: &[f64; 12], path: &Path) -> Result<Calib> {
        if p2.iter().chain(p3).any(|v| !v.is_finite()) {
            return Err(DataError::invalid(
                path,
                "non-finite projection matrix entry",
            ));
        }
        let (fx, fy) = (p2[0], p2[5]);
        if fx <= 0.0 || fy <= 0.0 {
            return Err(DataError::invalid(
                path,
                format!("focal lengths fx = {fx}, fy = {fy} must be positive"),
            ));
        }
        if p2[1] != 0.0 || p2[4] != 0.0 || p2[8] != 0.0 || p2[9] != 0.0 || p2[10] != 1.0 {
            return Err(DataError::invalid(
                path,
                "P2[:, :3] is not a zero-skew pinhole K ([fx 0 cx; 0 fy cy; 0 0 1])",
            ));
        }
        let baseline = (p2[3] - p3[3]) / fx;
        if baseline <= 0.0 || !baseline.is_finite() {
            return Err(DataError::invalid(
                path,
                format!("baseline (P2[0,3] − P3[0,3]) / fx = {baseline} m must be positive"),
            ));
        }
        Ok(Calib {
            fx,
            fy,
            cx: p2[2],
            cy: p2[6],
            baseline,
        })
    }

    /// The rectified projections `(P2, P3)` of this calibration, with `P2[0,3] = 0` and
    /// `P3[0,3] ≈ −fx·B` chosen (within ±32 ulps) so that [`Calib::from_projections`] gives back
    /// exactly this baseline when any double does; otherwise the baseline comes back within
    /// one ulp, and a second write/read trip is exact.
    pub fn projections(&self) -> ([f64; 12], [f64; 12]) {
        let p2 = [
            self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ];
        let mut p3 = p2;
        p3[3] = exact_offset(self.fx, self.baseline);
        (p2, p3)
    }
}

/// A value `t` with `(0 − t)/fx == b` bit for bit when one exists near `−fx·b`.
fn exact_offset(fx: f64, b: f64) -> f64 {
    let start = -(fx * b);
    // Walk outwards ulp by ulp: 0, +1, −1, +2, −2, …
    for k in 0..64i64 {
        let step = if k % 2 == 0 { k / 2 } else { -(k / 2 + 1) };
        let cand = f64::from_bits((start.to_bits() as i64 + step) as u64);
        if (0.0 - cand) / fx == b {
            return cand;
        }
    }
    start
}

/// A `key: values…` calibration text file, as KITTI writes them.
#[derive(Clone, Debug)]
pub struct KeyValueFile {
    entries: HashMap<String, (usize, String)>,
    path: std::path::PathBuf,
}

impl KeyValueFile {
    /// Reads and splits `path` into `key: rest` entries (blank lines ignored).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| DataError::io(path, "calibration file", e))?;
        Self::parse(&text, path)
    }

    /// Splits `text` (read from `path`, used in messages).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut entries = HashMap::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let Some((key, rest)) = line.split_once(':') else {
                return Err(DataError::parse(
                    path,
                    i + 1,
                    format!("no `key:` in line `{line}`"),
                ));
            };
            entries.insert(key.trim().to_string(), (i + 1, rest.trim().to_string()));
        }
        Ok(KeyValueFile {
            entries,
            path: path.to_path_buf(),
        })
    }

    /// Whether `key` is present.
    pub fn contains(&self, key: &str) -> bool {
        self.entries.contains_key(key)
    }

    /// Exactly `N` finite floats under `key`.
    pub fn floats<const N: usize>(&self, key: &str) -> Result<[f64; N]> {
        let (line, rest) = self.entries.get(key).ok_or_else(|| DataError::MissingKey {
            path: self.path.clone(),
            key: key.to_string(),
        })?;
        parse_floats::<N>(rest, &self.path, *line, key)
    }
}

/// Parses exactly `N` whitespace-separated finite floats.
pub(crate) fn parse_floats<const N: usize>(
    text: &str,
    path: &Path,
    line: usize,
    what: &str,
) -> Result<[f64; N]> {
    let tokens: Vec<&str> = text.split_whitespace().collect();
    if tokens.len() != N {
        return Err(DataError::parse(
            path,
            line,
            format!("{what}: expected {N} numbers, found {}", tokens.len()),
        ));
    }
    let mut out = [0.0; N];
    for (o, t) in out.iter_mut().zip(tokens) {
        let v: f64 = t
            .parse()
            .map_err(|_| DataError::parse(path, line, format!("{what}: `{t}` is not a number")))?;
        if !v.is_finite() {
            return Err(DataError::parse(
                path,
                line,
                format!("{what}: non-finite value `{t}`"),
            ));
        }
        *o = v;
    }
    Ok(out)
}

/// Formats floats with Rust's shortest round-trip exponent form (`7.215377e2`).
pub(crate) fn format_floats(values: &[f64]) -> String {
    let mut s = String::new();
    for (i, v) in values.iter().enumerate() {
        if i > 0 {
            s.push(' ');
        }
        write!(s, "{v:e}").expect("writing to a String");
    }
    s
}

/// Reads an odometry `calib.txt` (`P2:` and `P3:` are used).
pub fn read_odometry_calib(path: impl AsRef<Path>) -> Result<Calib> {
    let path = path.as_ref();
    let kv = KeyValueFile::read(path)?;
    let p2 = kv.floats::<12>("P2")?;
    let p3 = kv.floats::<12>("P3")?;
    Calib::from_projections(&p2, &p3, path)
}

/// Writes an odometry `calib.txt` with `P0 = P2` and `P1 = P3` (the grey cameras coincide with
/// the colour ones, so `poses/SS.txt` is exactly the left colour camera's trajectory).
pub fn write_odometry_calib(path: impl AsRef<Path>, calib: &Calib) -> Result<()> {
    let path = path.as_ref();
    let (p2, p3) = calib.projections();
    let text = format!(
        "P0: {}\nP1: {}\nP2: {}\nP3: {}\n",
        format_floats(&p2),
        format_floats(&p3),
        format_floats(&p2),
        format_floats(&p3)
    );
    write_text(path, &text)
}

/// Reads a `calib_cam_to_cam` file (scene flow 2015 or raw) via `P_rect_02` / `P_rect_03`.
pub fn read_cam_to_cam(path: impl AsRef<Path>) -> Result<Calib> {
    let path = path.as_ref();
    let kv = KeyValueFile::read(path)?;
    let p2 = kv.floats::<12>("P_rect_02")?;
    let p3 = kv.floats::<12>("P_rect_03")?;
    Calib::from_projections(&p2, &p3, path)
}

/// Reads a raw-drive `calib_cam_to_cam.txt`: the calibration and `S_rect_02` (width, height).
pub fn read_raw_calib(path: impl AsRef<Path>) -> Result<(Calib, (usize, usize))> {
    let path = path.as_ref();
    let kv = KeyValueFile::read(path)?;
    let p2 = kv.floats::<12>("P_rect_02")?;
    let p3 = kv.floats::<12>("P_rect_03")?;
    let s = kv.floats::<2>("S_rect_02")?;
    let size_ok = s.iter().all(|&v| v >= 1.0 && v.fract() == 0.0 && v < 1e6);
    if !size_ok {
        return Err(DataError::invalid(
            path,
            format!("S_rect_02 = {s:?} is not a positive integer size"),
        ));
    }
    Ok((
        Calib::from_projections(&p2, &p3, path)?,
        (s[0] as usize, s[1] as usize),
    ))
}

/// Writes a `calib_cam_to_cam` file readable as scene-flow or raw calibration:
/// `S_rect_02/03` (the size), `R_rect_02/03` (identity), `P_rect_02/03`.
pub fn write_cam_to_cam(path: impl AsRef<Path>, calib: &Calib, size: (usize, usize)) -> Result<()> {
    let path = path.as_ref();
    let (p2, p3) = calib.projections();
    let s = format_floats(&[size.0 as f64, size.1 as f64]);
    let r = format_floats(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    let text = format!(
        "S_rect_02: {s}\nR_rect_02: {r}\nP_rect_02: {}\nS_rect_03: {s}\nR_rect_03: {r}\nP_rect_03: {}\n",
        format_floats(&p2),
        format_floats(&p3)
    );
    write_text(path, &text)
}

/// Writes `text` to `path`, creating parent folders.
pub(crate) fn write_text(path: &Path, text: &str) -> Result<()> {
    if let Some(parent) = path.parent()
        && !parent.as_os_str().is_empty()
    {
        std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, "output folder", e))?;
    }
    std::fs::write(path, text).map_err(|e| DataError::io(path, "output file", e))
}

/// Reads a calibration file of either KITTI kind, recognised by its keys: `P_rect_02` (a raw or
/// scene-flow `calib_cam_to_cam` file) or `P2` (an odometry `calib.txt`).
pub fn read_calib_any(path: impl AsRef<Path>) -> Result<Calib> {
    let path = path.as_ref();
    let kv = KeyValueFile::read(path)?;
    if kv.contains("P_rect_02") {
        read_cam_to_cam(path)
    } else if kv.contains("P2") {
        read_odometry_calib(path)
    } else {
        Err(DataError::Layout {
            path: path.to_path_buf(),
            message: "not a KITTI calibration file: neither `P_rect_02` (calib_cam_to_cam) nor \
                      `P2` (odometry calib.txt) is there"
                .into(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_baseline_offset_round_trips() {
        // KITTI's calibration scaled to the sizes the crate uses.
        for w in [64.0, 96.0, 97.0, 128.0, 208.0, 416.0, 832.0, 1242.0] {
            let fx = Calib::KITTI_1242X375.fx * w / 1242.0;
            let c = Calib {
                fx,
                fy: fx,
                cx: 1.0,
                cy: 2.0,
                baseline: 0.54,
            };
            let (p2, p3) = c.projections();
            let back = Calib::from_projections(&p2, &p3, Path::new("x")).unwrap();
            assert_eq!(back, c);
        }
    }

    #[test]
    fn scaling_rules() {
        let c = Calib {
            fx: 100.0,
            fy: 50.0,
            cx: 9.5,
            cy: 3.5,
            baseline: 0.5,
        };
        let e = c.scaled(0.5, 0.5, CxRule::Exact);
        assert_eq!((e.fx, e.fy, e.cx, e.cy), (50.0, 25.0, 4.5, 1.5));
        let s = c.scaled(0.5, 0.5, CxRule::SfmLearner);
        assert_eq!((s.cx, s.cy), (4.75, 1.75));
        assert_eq!(c.flipped(20).cx, 9.5);
        assert_eq!(c.flipped(30).cx, 19.5);
    }
}
