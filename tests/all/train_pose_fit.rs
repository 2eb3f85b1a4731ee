//! The phase-1 objective (rigid warping loss, SPEC Eq. 3/8 with Λ1) minimised over a free
//! pose vector, with ground-truth depth, recovers the generator's true camera motion.
//!
//! This checks the whole geometric chain that PoseNet learns through — back-projection,
//! rigid transform, projection, bilinear warp, SSIM + L1 photometric error, the validity
//! mask and the 4-scale pyramid — on rendered data rather than on finite differences alone:
//! if any gradient pointed the wrong way or vanished, the fit would not converge.

use resflow::data::synth::{SynthConfig, render_pair};
use resflow::geometry::camera::{DEFAULT_MAX_DEPTH, disparity_to_depth};
use resflow::geometry::pose::isometry_to_pose_vec;
use resflow::geometry::pose::matrix4_to_isometry;
use resflow::losses::{DepthAwareSmoothness, FramePair, multi_scale_loss};
use resflow::nn::optim::{Adam, AdamConfig, Optimizer};
use resflow::nn::{Module, Visitor};
use resflow::tensor::Tensor;
use resflow::train::TrainConfig;
use resflow::train::phases::{loss_config, photometric};

/// The pose vector as the one parameter of a module, so the crate's optimizer can train it.
struct PoseParam(Tensor<f64>);

impl Module<f64> for PoseParam {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<f64>) {
        v.param(&format!("{prefix}pose"), &mut self.0);
    }
}

fn image(v: &resflow::data::image::ImageF32) -> Tensor<f64> {
    Tensor::from_vec(
        v.data.iter().map(|&x| x as f64).collect(),
        &[1, 3, v.height, v.width],
    )
}

#[test]
fn minimising_the_rigid_warping_loss_over_the_pose_recovers_the_true_camera_motion() {
    let (w, h) = (128, 64);
    let scfg = SynthConfig {
        width: w,
        height: h,
        pairs: 1,
        sequences: 0,
        seed: 7,
        ..SynthConfig::default()
    };
    let pair = render_pair(&scfg, 0).expect("render");
    let c = pair.calib;
    let depth = |v: &resflow::data::synth::SynthView| {
        // depth through the same disparity→depth conversion training uses (sky: max depth)
        let d: Vec<f64> = v.disp_occ.disp.iter().map(|&x| x as f64).collect();
        let d = Tensor::from_vec(d, &[1, 1, h, w]);
        disparity_to_depth(&d, &[c.fx * c.baseline], DEFAULT_MAX_DEPTH)
    };
    let (dt, ds) = (depth(&pair.left[0]), depth(&pair.left[1]));
    let k = Tensor::from_vec(
        vec![c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
        &[1, 3, 3],
    );
    let (tgt, src) = (image(&pair.left[0].image), image(&pair.left[1].image));
    let truth = isometry_to_pose_vec(&matrix4_to_isometry(&pair.pose_t_to_t1));
    let t_norm = (truth[0].powi(2) + truth[1].powi(2) + truth[2].powi(2)).sqrt();
    assert!(
        t_norm > 0.3,
        "the generator should move the camera: {truth:?}"
    );

    let cfg = TrainConfig::demo();
    let lc = loss_config(&cfg, 1);
    let photo = photometric(&cfg);
    // the crate's Adam on the 6 numbers, from zero motion
    let mut pose = PoseParam(Tensor::from_vec(vec![0.0; 6], &[1, 6]).requires_grad());
    let mut adam = Adam::<f64>::new(AdamConfig::new(0.02));
    let mut first = None;
    let mut last = 0.0;
    for step in 1..=400 {
        if step == 251 {
            adam.set_lr(0.002);
        }
        adam.zero_grad(&mut pose);
        let fp = FramePair {
            tgt: &tgt,
            src: &src,
            depth_t: &dt,
            depth_s: &ds,
            pose: &pose.0,
            k: &k,
        };
        let out = multi_scale_loss(&fp, None, None, &lc, &photo, &DepthAwareSmoothness);
        let l = out.loss.item();
        first.get_or_insert(l);
        last = l;
        out.loss.backward();
        adam.step(&mut pose);
    }
    let p = pose.0.to_vec();
    let first = first.unwrap();
    let err_t =
        ((p[0] - truth[0]).powi(2) + (p[1] - truth[1]).powi(2) + (p[2] - truth[2]).powi(2)).sqrt();
    let err_r =
        ((p[3] - truth[3]).powi(2) + (p[4] - truth[4]).powi(2) + (p[5] - truth[5]).powi(2)).sqrt();
    eprintln!(
        "loss {first:.5} -> {last:.5}; pose {p:?}; truth {truth:?}; |dt| {err_t:.4} m, |dr| {err_r:.5} rad"
    );
    assert!(last < 0.7 * first, "loss should fall: {first} -> {last}");
    assert!(
        err_t < 0.1 * t_norm,
        "translation error {err_t} m of a {t_norm} m motion: {p:?} vs {truth:?}"
    );
    assert!(
        err_r < 5e-3,
        "rotation error {err_r} rad: {p:?} vs {truth:?}"
    );
}
