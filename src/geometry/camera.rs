//! Pinhole intrinsics, the stereo camera, their scaling under resizing and pyramids, and the
//! disparity ↔ depth conversion.
//!
//! `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]` in pixels with integer coordinates at pixel
//! centres (SPEC §0). The tensor form is `K (N,3,3)`, one matrix per batch element.

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use crate::tensor::{Element, Tensor};

/// Depth beyond which disparities are clamped (SPEC §2 choice: the disparity of 80 m or more
/// counts as 80 m).
pub const DEFAULT_MAX_DEPTH: f64 = 80.0;

/// How the principal point moves when an image is resized by a factor `s`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum PrincipalPointRule {
    /// `cx' = s·cx` (SfMLearner / GeoNet, and the PyTorch reference and its fixtures).
    /// Exact for a coordinate system whose origin is the corner of pixel (0,0) shifted by half
    /// a pixel, i.e. off by `(s − 1)/2` px from the exact rule. The default.
    #[default]
    Proportional,
    /// `cx' = s·(cx + 0.5) − 0.5`: exact when pixel centres sit at integer coordinates and the
    /// resize maps the image's outer edges onto each other (area averaging does).
    PixelCentre,
}

/// Pinhole intrinsics in pixels (zero skew).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along x (pixels).
    pub fx: f64,
    /// Focal length along y (pixels).
    pub fy: f64,
    /// Principal point x (pixels, 0 = centre of the first column).
    pub cx: f64,
    /// Principal point y (pixels, 0 = centre of the first row).
    pub cy: f64,
}

impl Intrinsics {
    /// From the four numbers.
    pub fn new(fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Intrinsics { fx, fy, cx, cy }
    }

    /// From a 3×3 `K` (reads `K₀₀, K₁₁, K₀₂, K₁₂`; skew is ignored).
    pub fn from_matrix(k: &Matrix3<f64>) -> Self {
        Intrinsics::new(k[(0, 0)], k[(1, 1)], k[(0, 2)], k[(1, 2)])
    }

    /// `K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// The intrinsics of the image resized by `sx` along x and `sy` along y:
    /// `fx' = sx·fx`, `fy' = sy·fy`, and `cx' = sx·cx` or `sx·(cx + 0.5) − 0.5` by `rule`.
    pub fn scaled(&self, sx: f64, sy: f64, rule: PrincipalPointRule) -> Self {
        let c = |c: f64, s: f64| match rule {
            PrincipalPointRule::Proportional => s * c,
            PrincipalPointRule::PixelCentre => s * (c + 0.5) - 0.5,
        };
        Intrinsics::new(self.fx * sx, self.fy * sy, c(self.cx, sx), c(self.cy, sy))
    }

    /// The intrinsics after resizing from `from = [H, W]` to `to = [H', W']`
    /// (`sx = W'/W`, `sy = H'/H`).
    pub fn resized(&self, from: [usize; 2], to: [usize; 2], rule: PrincipalPointRule) -> Self {
        self.scaled(
            to[1] as f64 / from[1] as f64,
            to[0] as f64 / from[0] as f64,
            rule,
        )
    }

    /// The intrinsics at pyramid level `s` (images area-downsampled by `2^s`):
    /// [`scaled`](Self::scaled) by `2^−s`. With [`PrincipalPointRule::Proportional`] all four
    /// numbers are divided by `2^s` (GeoNet; what the reference uses).
    pub fn at_level(&self, s: usize, rule: PrincipalPointRule) -> Self {
        let f = 0.5f64.powi(s as i32);
        self.scaled(f, f, rule)
    }

    /// After a horizontal flip of an image `width` pixels wide: `cx' = W − 1 − cx`.
    pub fn flipped_horizontally(&self, width: usize) -> Self {
        Intrinsics {
            cx: width as f64 - 1.0 - self.cx,
            ..*self
        }
    }

    /// `K` as a constant `(1,3,3)` tensor.
    pub fn to_tensor<T: Element>(&self) -> Tensor<T> {
        k_tensor(std::slice::from_ref(self))
    }
}

/// `K (N,3,3)` from one set of intrinsics per batch element (a constant).
pub fn k_tensor<T: Element>(intrinsics: &[Intrinsics]) -> Tensor<T> {
    let v: Vec<f64> = intrinsics
        .iter()
        .flat_map(|i| {
            let m = i.matrix();
            (0..9).map(move |e| m[(e / 3, e % 3)])
        })
        .collect();
    Tensor::from_f64s(&v, &[intrinsics.len(), 3, 3])
}

/// The intrinsics of each matrix of `K (N,3,3)` (values only).
pub fn intrinsics_from_k<T: Element>(k: &Tensor<T>) -> Vec<Intrinsics> {
    let [n, _, _] = k.dims::<3>("intrinsics_from_k");
    let v = k.to_f64_vec();
    (0..n)
        .map(|b| Intrinsics::new(v[b * 9], v[b * 9 + 4], v[b * 9 + 2], v[b * 9 + 5]))
        .collect()
}

/// `K (N,3,3)` scaled for an image resized by `sx`, `sy`: `K' = A·K` with
/// `A = [[sx, 0, ox], [0, sy, oy], [0, 0, 1]]`, `o = 0` ([`PrincipalPointRule::Proportional`])
/// or `o = (s − 1)/2` ([`PrincipalPointRule::PixelCentre`]) — the tensor form of
/// [`Intrinsics::scaled`].
pub fn scale_k<T: Element>(k: &Tensor<T>, sx: f64, sy: f64, rule: PrincipalPointRule) -> Tensor<T> {
    let [n, _, _] = k.dims::<3>("scale_k");
    let (ox, oy) = match rule {
        PrincipalPointRule::Proportional => (0.0, 0.0),
        PrincipalPointRule::PixelCentre => (0.5 * (sx - 1.0), 0.5 * (sy - 1.0)),
    };
    let a = Tensor::<T>::from_f64s(&[sx, 0.0, ox, 0.0, sy, oy, 0.0, 0.0, 1.0], &[1, 3, 3])
        .expand(&[n, 3, 3]);
    a.matmul(k)
}

/// `K_s` at pyramid level `s` as the reference (GeoNet): fx, fy, cx, cy all divided by `2^s`.
pub fn scale_intrinsics<T: Element>(k: &Tensor<T>, s: usize) -> Tensor<T> {
    let f = 0.5f64.powi(s as i32);
    scale_k(k, f, f, PrincipalPointRule::Proportional)
}

/// A rectified stereo rig: the left camera's intrinsics and the baseline `B` in metres.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StereoCamera {
    /// Intrinsics of the (left) reference camera.
    pub intrinsics: Intrinsics,
    /// Baseline `B` (metres).
    pub baseline: f64,
}

impl StereoCamera {
    /// From intrinsics and baseline.
    pub fn new(intrinsics: Intrinsics, baseline: f64) -> Self {
        StereoCamera {
            intrinsics,
            baseline,
        }
    }

    /// `B·fx`, the constant of `D = B·fx / d`.
    pub fn focal_baseline(&self) -> f64 {
        self.baseline * self.intrinsics.fx
    }

    /// The rig after resizing its images (the baseline is unchanged; `fx` and therefore
    /// disparities scale with the width).
    pub fn scaled(&self, sx: f64, sy: f64, rule: PrincipalPointRule) -> Self {
        StereoCamera::new(self.intrinsics.scaled(sx, sy, rule), self.baseline)
    }

    /// Depth of a disparity map of this rig, [`disparity_to_depth`] with `B·fx` of this camera
    /// for every batch element.
    pub fn disparity_to_depth<T: Element>(&self, disp: &Tensor<T>, max_depth: f64) -> Tensor<T> {
        disparity_to_depth(disp, &[self.focal_baseline()], max_depth)
    }

    /// Disparity of a depth map of this rig, [`depth_to_disparity`].
    pub fn depth_to_disparity<T: Element>(&self, depth: &Tensor<T>, max_depth: f64) -> Tensor<T> {
        depth_to_disparity(depth, &[self.focal_baseline()], max_depth)
    }
}

/// `(N,1,1,1)` constant of per-batch values (or `(1,1,1,1)` for one value).
fn per_batch<T: Element>(v: &[f64], n: usize, op: &str) -> Tensor<T> {
    assert!(
        v.len() == 1 || v.len() == n,
        "{op}: {} values of B·fx for a batch of {n}",
        v.len()
    );
    Tensor::from_f64s(v, &[v.len(), 1, 1, 1])
}

/// Depth from disparity (SPEC §2): `D = B·fx / max(d, B·fx / max_depth)` — disparities below
/// that of `max_depth` metres count as `max_depth`. `disp (N,1,H,W)` in pixels of the image the
/// intrinsics belong to; `focal_baseline` is `B·fx` per batch element (or one value for all).
/// Differentiable in `disp` (zero gradient where clamped).
pub fn disparity_to_depth<T: Element>(
    disp: &Tensor<T>,
    focal_baseline: &[f64],
    max_depth: f64,
) -> Tensor<T> {
    assert!(max_depth > 0.0, "disparity_to_depth: max_depth must be > 0");
    let n = disp.shape()[0];
    let fb = per_batch::<T>(focal_baseline, n, "disparity_to_depth");
    let dmin = &fb * (1.0 / max_depth);
    fb.div(&disp.maximum(&dmin))
}

/// Disparity from depth: `d = B·fx / min(D, max_depth)` (the inverse of
/// [`disparity_to_depth`] on its range). `depth (N,1,H,W)`, `focal_baseline` as there.
pub fn depth_to_disparity<T: Element>(
    depth: &Tensor<T>,
    focal_baseline: &[f64],
    max_depth: f64,
) -> Tensor<T> {
    let n = depth.shape()[0];
    let fb = per_batch::<T>(focal_baseline, n, "depth_to_disparity");
    fb.div(&depth.clamp(f64::NEG_INFINITY, max_depth))
}
