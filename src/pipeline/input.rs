//! One input preparation for every inference pass: images as tensors at the network size (the
//! loader's resize rule), ground-truth depth for the networks, the intrinsics' scaling, and
//! nearest-neighbour label resizes.

use crate::data::image::{ImageF32, resize_nearest};
use crate::data::kitti::{Calib, CxRule, DispMap};
use crate::geometry::{DEFAULT_MAX_DEPTH, disparity_to_depth};
use crate::tensor::Tensor;

/// Planar images of one size as one `(N,3,H,W)` tensor.
pub fn images_tensor(images: &[&ImageF32]) -> Tensor<f32> {
    let (w, h) = (images[0].width, images[0].height);
    let mut data = Vec::with_capacity(images.len() * 3 * w * h);
    for img in images {
        data.extend_from_slice(&img.data);
    }
    Tensor::from_vec(data, &[images.len(), 3, h, w])
}

/// `img` at `w × h` (area resampling), or a copy when it already has that size.
pub fn to_network_size(img: &ImageF32, w: usize, h: usize) -> ImageF32 {
    if (img.width, img.height) == (w, h) {
        img.clone()
    } else {
        img.resize_area(w, h)
    }
}

/// `calib` of images of size `w0 × h0` scaled to the network size `w × h`
/// (`Calib::scaled(.., CxRule::Exact)`).
pub fn network_calib(calib: &Calib, (w0, h0): (usize, usize), (w, h): (usize, usize)) -> Calib {
    calib.scaled(w as f64 / w0 as f64, h as f64 / h0 as f64, CxRule::Exact)
}

/// The intrinsics of `calib` as the `(1,3,3)` tensor the system takes.
pub fn intrinsics_tensor(calib: &Calib) -> Tensor<f32> {
    Tensor::from_vec(calib.k_row_major_f32().to_vec(), &[1, 3, 3])
}

/// Ground-truth depth `(1,1,h,w)` for the network from a KITTI disparity map of the data's
/// size: nearest-neighbour resized ([`DispMap::resize_nearest`]), disparity rescaled by
/// `w / W`, converted with the scaled `B·fx`; invalid pixels get the largest depth (as
/// `disparity_to_depth` clamps 0).
pub fn gt_depth_tensor(d: &DispMap, calib: &Calib, w: usize, h: usize) -> Tensor<f32> {
    let r = d.resize_nearest(w, h, false);
    let v: Vec<f32> = r
        .disp
        .iter()
        .zip(&r.valid)
        .map(|(&d, &ok)| if ok { d } else { 0.0 })
        .collect();
    let t = Tensor::from_vec(v, &[1, 1, h, w]);
    disparity_to_depth(&t, &[calib.fx * calib.baseline], DEFAULT_MAX_DEPTH)
}

/// Nearest-neighbour resize of a `w × h` label map to `nw × nh`, labels clamped to 16 bits
/// first (as the obj_map PNG stores them).
pub fn resize_labels(labels: &[u32], w: usize, h: usize, nw: usize, nh: usize) -> Vec<u32> {
    let clamped: Vec<u32> = labels.iter().map(|&l| l.min(u32::from(u16::MAX))).collect();
    resize_nearest(&clamped, w, h, nw, nh)
}

#[cfg(test)]
mod tests {
    use crate::data::image::nearest_index;

    /// The rules the inference path used before sharing [`nearest_index`]: the pixel-centre
    /// rounding of `eval motion` / `infer` / `eval odom`, and `eval flow`'s f32 floor. Both
    /// must give the same source pixel for every size pair the crate meets.
    #[test]
    fn the_old_nearest_rules_agree_with_the_shared_one() {
        for n_src in 1..=160usize {
            for n_dst in 1..=160usize {
                let shared = nearest_index(n_src, n_dst);
                for (dst, &s) in shared.iter().enumerate() {
                    let x = ((dst as f64 + 0.5) * n_src as f64 / n_dst as f64 - 0.5).round();
                    let rounded = (x.max(0.0) as usize).min(n_src - 1);
                    let floor32 = (((dst as f32 + 0.5) * n_src as f32 / n_dst as f32) as usize)
                        .min(n_src - 1);
                    assert_eq!(s, rounded, "{n_src} → {n_dst}, pixel {dst}");
                    assert_eq!(s, floor32, "{n_src} → {n_dst}, pixel {dst} (f32)");
                }
            }
        }
        // the sizes of KITTI and the presets
        for (n_src, n_dst) in [
            (1242, 416),
            (375, 128),
            (1242, 832),
            (375, 256),
            (1241, 416),
        ] {
            for (a, b) in [(n_src, n_dst), (n_dst, n_src)] {
                let shared = nearest_index(a, b);
                for (dst, &s) in shared.iter().enumerate() {
                    let x = ((dst as f64 + 0.5) * a as f64 / b as f64 - 0.5).round();
                    assert_eq!(s, (x.max(0.0) as usize).min(a - 1));
                    let f = (((dst as f32 + 0.5) * a as f32 / b as f32) as usize).min(a - 1);
                    assert_eq!(s, f);
                }
            }
        }
    }
}
