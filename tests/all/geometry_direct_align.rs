//! Direct photometric alignment of the camera motion (`resflow::geometry::direct_align`) on
//! generated pairs with exact ground truth: from a wrong start (translation 30 % short, a
//! rotation error of ~0.6°) it recovers the true motion; a pair without texture keeps its
//! start; misuse panics naming the op.

use nalgebra::Isometry3;
use resflow::data::synth::{SynthPair, render_sequence_pairs};
use resflow::eval::odometry::{isometry_from_matrix, rotation_error};
use resflow::geometry::{
    DirectAlignConfig, direct_align, isometry_to_pose_vec, pose_vec_to_isometry,
};
use resflow::tensor::Tensor;

fn pairs(frames: usize, seed: u64) -> Vec<SynthPair> {
    render_sequence_pairs(&super::eval_stereo_pnp::config(frames, seed), 0).unwrap()
}

fn image(p: &SynthPair, k: usize) -> Tensor<f32> {
    let img = &p.left[k].image;
    Tensor::from_vec(img.data.clone(), &[1, 3, img.height, img.width])
}

fn k_tensor(p: &SynthPair) -> Tensor<f32> {
    Tensor::from_vec(p.calib.k_row_major_f32().to_vec(), &[1, 3, 3])
}

fn depth(p: &SynthPair) -> Tensor<f32> {
    Tensor::from_vec(p.left[0].depth.clone(), &[1, 1, p.height, p.width])
}

fn pose_tensor(iso: &Isometry3<f64>) -> Tensor<f32> {
    let v = isometry_to_pose_vec(iso);
    Tensor::from_vec(v.iter().map(|x| *x as f32).collect(), &[1, 6])
}

/// From a start 30 % short in translation and 0.01 rad off in yaw, ground-truth depth and
/// images recover every pair's motion to 3 % of the translation and 0.1° of rotation, and the
/// robust cost goes down.
#[test]
fn ground_truth_depth_recovers_the_motion_from_a_wrong_start() {
    for p in pairs(4, 5) {
        let gt = isometry_from_matrix(&p.pose_t_to_t1).unwrap();
        let mut start = isometry_to_pose_vec(&gt);
        for v in &mut start[..3] {
            *v *= 0.7;
        }
        start[4] += 0.01;
        let init = pose_tensor(&pose_vec_to_isometry(&start));
        let out = direct_align(
            &image(&p, 0),
            &image(&p, 1),
            &depth(&p),
            &k_tensor(&p),
            &init,
            &DirectAlignConfig::default(),
        );
        let v: Vec<f64> = out.pose.data().iter().map(|x| *x as f64).collect();
        let est = pose_vec_to_isometry(&[v[0], v[1], v[2], v[3], v[4], v[5]]);
        let t_err =
            (est.translation.vector - gt.translation.vector).norm() / gt.translation.vector.norm();
        let r_err = rotation_error(&(gt.inverse() * est)).to_degrees();
        assert!(t_err < 0.03, "translation error {:.2} %", 100.0 * t_err);
        assert!(r_err < 0.1, "rotation error {r_err:.3}°");
        assert!(out.cost_final[0] < out.cost_init[0], "{out:?}");
    }
}

/// An image without texture gives the alignment nothing to go on: the start is kept exactly.
#[test]
fn a_pair_without_texture_keeps_its_start() {
    let p = &pairs(2, 9)[0];
    let flat = Tensor::<f32>::full(&[1, 3, p.height, p.width], 0.5);
    let init = Tensor::from_vec(vec![0.1, 0.0, 0.9, 0.0, 0.01, 0.0], &[1, 6]);
    let out = direct_align(
        &flat,
        &flat,
        &depth(p),
        &k_tensor(p),
        &init,
        &DirectAlignConfig::default(),
    );
    assert_eq!(out.pose.data(), init.data());
}

/// A start pose of the wrong shape is a programming error: the panic names the op and shapes.
#[test]
#[should_panic(expected = "direct_align: init pose must be (1,6)")]
fn a_wrong_pose_shape_panics_naming_the_op() {
    let p = &pairs(2, 9)[0];
    let init = Tensor::<f32>::zeros(&[2, 6]);
    direct_align(
        &image(p, 0),
        &image(p, 1),
        &depth(p),
        &k_tensor(p),
        &init,
        &DirectAlignConfig::default(),
    );
}
