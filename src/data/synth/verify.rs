//! Self-checks of ground truth against images: a small bilinear sampler, backward warping by a
//! flow or a disparity, and the rigid flow of a depth map under a camera motion.

use nalgebra::Vector3;

use crate::data::image::ImageF32;
use crate::data::kitti::pose::transform_point;
use crate::data::kitti::{Calib, DispMap, FlowMap, Pose};

/// Bilinear sample of `img` at continuous `(x, y)` (pixel centres at integers); `None` when
/// the point is outside `[0, W−1]×[0, H−1]`.
pub fn bilinear(img: &ImageF32, x: f64, y: f64) -> Option<[f32; 3]> {
    let (w, h) = (img.width, img.height);
    if !(x >= 0.0 && y >= 0.0 && x <= (w - 1) as f64 && y <= (h - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let n = w * h;
    let mut out = [0.0f32; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let p = &img.data[c * n..(c + 1) * n];
        let top = p[y0 * w + x0] * (1.0 - fx) + p[y0 * w + x1] * fx;
        let bot = p[y1 * w + x0] * (1.0 - fx) + p[y1 * w + x1] * fx;
        *o = top * (1.0 - fy) + bot * fy;
    }
    Some(out)
}

/// Photometric agreement of a warp, over the pixels it was measured on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WarpCheck {
    /// Pixels measured (valid ground truth landing inside the other image).
    pub pixels: usize,
    /// Mean absolute error (over pixels and channels) with the ground-truth correspondence.
    pub mae_gt: f64,
    /// The same with zero motion (identity correspondence), on the same pixels.
    pub mae_zero: f64,
    /// Mean length of the correspondence vector, pixels.
    pub mean_flow: f64,
}

fn mae(a: [f32; 3], b: [f32; 3]) -> f64 {
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs() as f64)
        .sum::<f64>()
        / 3.0
}

fn check(
    src: &ImageF32,
    dst: &ImageF32,
    offset: impl Fn(usize) -> Option<(f64, f64)>,
) -> WarpCheck {
    let (mut n, mut e_gt, mut e_zero, mut len) = (0usize, 0.0, 0.0, 0.0);
    for y in 0..src.height {
        for x in 0..src.width {
            let i = y * src.width + x;
            let Some((du, dv)) = offset(i) else { continue };
            let Some(warped) = bilinear(dst, x as f64 + du, y as f64 + dv) else {
                continue;
            };
            let p = src.pixel(x, y);
            n += 1;
            e_gt += mae(p, warped);
            e_zero += mae(p, dst.pixel(x, y));
            len += (du * du + dv * dv).sqrt();
        }
    }
    let k = n.max(1) as f64;
    WarpCheck {
        pixels: n,
        mae_gt: e_gt / k,
        mae_zero: e_zero / k,
        mean_flow: len / k,
    }
}

/// `Î_t(p) = I_{t+1}(p + F(p))` vs `I_t(p)` on the flow's valid pixels (SPEC §0 backward warp).
pub fn flow_warp_check(img_t: &ImageF32, img_t1: &ImageF32, flow: &FlowMap) -> WarpCheck {
    check(img_t, img_t1, |i| {
        flow.valid[i].then(|| (flow.u[i] as f64, flow.v[i] as f64))
    })
}

/// `Î_L(p) = I_R(p − (d(p), 0))` vs `I_L(p)` on the disparity's valid pixels.
pub fn stereo_warp_check(left: &ImageF32, right: &ImageF32, disp: &DispMap) -> WarpCheck {
    check(left, right, |i| {
        disp.valid[i].then(|| (-(disp.disp[i] as f64), 0.0))
    })
}

/// Rigid flow (SPEC §3, Eq. 2) of pixel `(x, y)` with depth `z`: back-project with K, move by
/// `pose` (camera t → camera t+1), project; `None` when the point ends behind the camera.
pub fn rigid_flow(x: f64, y: f64, z: f64, calib: &Calib, pose: &Pose) -> Option<(f64, f64)> {
    let p = Vector3::new(
        (x - calib.cx) / calib.fx * z,
        (y - calib.cy) / calib.fy * z,
        z,
    );
    let q = transform_point(pose, &p);
    if q.z <= 1e-3 {
        return None;
    }
    Some((
        calib.fx * q.x / q.z + calib.cx - x,
        calib.fy * q.y / q.z + calib.cy - y,
    ))
}

/// Back-projection `Ω(D, p) = D(p)·K⁻¹·p̃` (SPEC §8).
pub fn back_project(x: f64, y: f64, z: f64, calib: &Calib) -> Vector3<f64> {
    Vector3::new(
        (x - calib.cx) / calib.fx * z,
        (y - calib.cy) / calib.fy * z,
        z,
    )
}
