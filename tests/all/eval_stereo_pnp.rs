//! The classical stereo visual-odometry reference (`resflow::eval::odometry::stereo_pnp`) on
//! generated synthetic sequences with exact ground truth: exact recovery from ground-truth
//! depth and flow, robustness to noisy flow with gross outliers, Lucas–Kanade tracks, and the
//! `eval odom --method stereo-pnp` command on written data.

use std::path::Path;

use nalgebra::Isometry3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use resflow::cli::CliError;
use resflow::cli::args::{EvalOdomArgs, OdomMatches, OdomMethod};
use resflow::cli::eval_cmd::eval_odom;
use resflow::data::kitti::read_poses;
use resflow::data::synth::{SynthConfig, SynthPair, generate, render_sequence_pairs};
use resflow::eval::odometry::{
    LkPyramid, MatchSource, PnpFrame, StereoPnpConfig, chain_relative_poses,
    estimate_stereo_motion, gray_from_rgb, isometry_from_matrix, rotation_error,
};

/// A 208×64 odometry sequence of `frames` frames from `seed`, supersampled 2× (also the
/// sequences of `geometry_direct_align`).
pub(crate) fn config(frames: usize, seed: u64) -> SynthConfig {
    SynthConfig {
        width: 208,
        height: 64,
        frames,
        seed,
        supersample: 2,
        ..SynthConfig::default()
    }
}

fn gt_motion(p: &SynthPair) -> Isometry3<f64> {
    isometry_from_matrix(&p.pose_t_to_t1).unwrap()
}

fn frame(p: &SynthPair) -> PnpFrame<'_> {
    PnpFrame {
        width: p.width,
        height: p.height,
        intrinsics: p.calib.k(),
        depth_t: &p.left[0].depth,
        depth_t1: &p.left[1].depth,
    }
}

/// (‖t − t_gt‖ / ‖t_gt‖, angle(R_gtᵀ·R) in radians).
fn errors(est: &Isometry3<f64>, gt: &Isometry3<f64>) -> (f64, f64) {
    let t = (est.translation.vector - gt.translation.vector).norm() / gt.translation.vector.norm();
    (t, rotation_error(&(gt.inverse() * est)))
}

/// (a) Ground-truth depth and ground-truth flow (`flow_occ`: occluded pixels and moving cars
/// included, RANSAC rejects them) recover every frame's motion to 1e-3 relative in translation
/// and 1e-3 rad in rotation, and the chained trajectory to 1e-3 of the path length.
#[test]
fn ground_truth_depth_and_flow_recover_the_true_motion() {
    let cfg = config(7, 21);
    let pairs = render_sequence_pairs(&cfg, 0).unwrap();
    let pnp = StereoPnpConfig {
        flow_stride: 1,
        ..StereoPnpConfig::default()
    };
    let mut est = Vec::new();
    let mut gts = Vec::new();
    let mut moving_seen = 0;
    for (n, p) in pairs.iter().enumerate() {
        let f = p.flow_occ();
        let e = estimate_stereo_motion(
            &frame(p),
            MatchSource::Flow {
                u: &f.u,
                v: &f.v,
                valid: Some(&f.valid),
            },
            None,
            &pnp,
        )
        .unwrap();
        let gt = gt_motion(p);
        let (te, re) = errors(&e.motion, &gt);
        eprintln!(
            "frame {n}: |t| {:.3} m, translation error {te:.2e}, rotation {re:.2e} rad, {} of {} inliers, rmse {:.4} px",
            gt.translation.vector.norm(),
            e.fit.inliers,
            e.fit.correspondences,
            e.fit.rmse_px
        );
        assert!(te <= 1e-3 && re <= 1e-3, "frame {n}: {te:e}, {re:e} rad");
        moving_seen += p.obj_map().ids.iter().filter(|&&i| i > 0).count();
        est.push(e.motion);
        gts.push(gt);
    }
    assert!(moving_seen > 0, "the sequence has moving cars (outliers)");
    let (ce, cg) = (chain_relative_poses(&est), chain_relative_poses(&gts));
    let mut path = 0.0;
    for k in 1..cg.len() {
        path += (cg[k].translation.vector - cg[k - 1].translation.vector).norm();
        let d = (ce[k].translation.vector - cg[k].translation.vector).norm();
        assert!(d <= 1e-3 * path, "pose {k}: {d} m off after {path} m");
        assert!(rotation_error(&(cg[k].inverse() * ce[k])) <= 1e-3);
    }
}

/// A standard normal sample (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
    let u2: f64 = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// (b) Flow with Gaussian noise σ = 0.5 px on every pixel and 20 % gross outliers (uniform
/// displacements up to ±20 px): translation error ≤ 2 % of the motion, rotation ≤ 0.1°,
/// every frame (measured: worst 0.69 %, 0.028° over the 4 pairs).
#[test]
fn noisy_flow_with_gross_outliers_stays_within_bounds() {
    let cfg = config(5, 7);
    let pairs = render_sequence_pairs(&cfg, 1).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut worst = (0.0f64, 0.0f64);
    for (n, p) in pairs.iter().enumerate() {
        let f = p.flow_occ();
        let (mut u, mut v) = (f.u.clone(), f.v.clone());
        for i in 0..u.len() {
            if rng.gen_bool(0.2) {
                u[i] += rng.gen_range(-20.0..20.0);
                v[i] += rng.gen_range(-20.0..20.0);
            } else {
                u[i] += (0.5 * gaussian(&mut rng)) as f32;
                v[i] += (0.5 * gaussian(&mut rng)) as f32;
            }
        }
        let e = estimate_stereo_motion(
            &frame(p),
            MatchSource::Flow {
                u: &u,
                v: &v,
                valid: Some(&f.valid),
            },
            None,
            &StereoPnpConfig::default(),
        )
        .unwrap();
        let (te, re) = errors(&e.motion, &gt_motion(p));
        eprintln!(
            "noisy frame {n}: translation error {:.2} %, rotation {:.4}°, {} of {} inliers",
            100.0 * te,
            re.to_degrees(),
            e.fit.inliers,
            e.fit.correspondences
        );
        worst = (worst.0.max(te), worst.1.max(re.to_degrees()));
    }
    eprintln!(
        "noisy flow: worst translation {:.2} %, rotation {:.4}°",
        100.0 * worst.0,
        worst.1
    );
    assert!(worst.0 <= 0.02 && worst.1 <= 0.1, "{worst:?}");
}

/// (c) Lucas–Kanade tracks between the two left images, with ground-truth depth: translation
/// error ≤ 5 % of the motion and rotation ≤ 0.2° every frame (measured: worst 2.36 %, 0.051°
/// over the 5 pairs; the bound leaves room for changes of the generator's textures).
#[test]
fn lucas_kanade_tracks_with_ground_truth_depth() {
    let cfg = config(6, 3);
    let pairs = render_sequence_pairs(&cfg, 0).unwrap();
    let pnp = StereoPnpConfig::default();
    let mut worst = (0.0f64, 0.0f64);
    for (n, p) in pairs.iter().enumerate() {
        let pyr = |img| LkPyramid::new(&gray_from_rgb(img), p.width, p.height, pnp.lk.levels);
        let (a, b) = (pyr(p.left_t()), pyr(p.left_t1()));
        let e = estimate_stereo_motion(
            &frame(p),
            MatchSource::Lk {
                prev: &a,
                next: &b,
                initial_flow: None,
            },
            None,
            &pnp,
        )
        .unwrap();
        let (te, re) = errors(&e.motion, &gt_motion(p));
        eprintln!(
            "LK frame {n}: translation error {:.2} %, rotation {:.4}°, {} tracks, {} of {} inliers",
            100.0 * te,
            re.to_degrees(),
            e.matches,
            e.fit.inliers,
            e.fit.correspondences
        );
        worst = (worst.0.max(te), worst.1.max(re.to_degrees()));
    }
    eprintln!(
        "LK: worst translation {:.2} %, rotation {:.4}°",
        100.0 * worst.0,
        worst.1
    );
    assert!(worst.0 <= 0.03 && worst.1 <= 0.2, "{worst:?}");
}

fn odom_args(data: &Path, out: &Path, method: OdomMethod, matches: OdomMatches) -> EvalOdomArgs {
    EvalOdomArgs {
        data: data.to_path_buf(),
        seq: "00".into(),
        run: None,
        out: Some(out.to_path_buf()),
        json: None,
        phase: None,
        method,
        matches,
        gt_depth: true,
        inlier_px: 1.0,
        static_residual_px: 1.0,
        refine_iterations: None,
        refine_max_depth: None,
    }
}

fn usage(e: CliError) -> String {
    match e {
        CliError::Usage(m) => m,
        CliError::Failed(m) => panic!("expected a usage error, got: {m}"),
    }
}

/// (e) `eval odom --method stereo-pnp --gt-depth` on a written sequence needs no run: with the
/// ground-truth flow (PNG-quantised: 1/64 px flow, 1/256 px disparity) every frame's
/// translation is within 1 % and the trajectory within 1 cm; with LK tracks within 5 %;
/// output files, JSON, anchoring and usage errors.
#[test]
fn eval_odom_stereo_pnp_runs_without_a_run_on_ground_truth_depth() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let cfg = SynthConfig {
        pairs: 0,
        sequences: 1,
        frames: 8,
        seed: 5,
        supersample: 2,
        ..SynthConfig::default()
    };
    generate(&cfg, &data, false).unwrap();
    let gt = read_poses(data.join("poses/00.txt")).unwrap();

    let out = tmp.path().join("gtflow");
    let a = odom_args(&data, &out, OdomMethod::StereoPnp, OdomMatches::GtFlow);
    let o = eval_odom(&a).unwrap();
    eprintln!("{o}");
    let written = read_poses(out.join("00.txt")).unwrap();
    assert_eq!(written.len(), 8);
    assert!(
        (written[0] - gt[0]).abs().max() < 1e-12,
        "anchored at the first GT pose"
    );
    let p = o.pnp.as_ref().unwrap();
    assert_eq!((p.pairs, p.fitted), (7, 7));
    assert!(p.fallbacks.is_empty());
    let r = &o.score.relative_pose_error;
    assert_eq!(r.translation_percent_frames, 7);
    assert!(r.mean_translation_percent.unwrap() < 1.0, "{r:?}");
    assert!(
        r.translation_percent.iter().all(|t| t.unwrap() < 1.0),
        "{r:?}"
    );
    assert!(r.mean_rotation_deg < 0.05, "{r:?}");
    assert!(o.score.ate_se3.max < 0.01, "{:?}", o.score.ate_se3);
    let json = serde_json::to_value(&o).unwrap();
    assert_eq!(json["method"], "stereo-pnp");
    assert_eq!(json["pnp"]["matches"], "gt-flow");
    assert!(json["score"]["relative_pose_error"]["mean_translation_percent"].is_number());
    assert!(o.to_string().contains("per-frame motion error"));

    let out = tmp.path().join("lk");
    let o = eval_odom(&odom_args(
        &data,
        &out,
        OdomMethod::StereoPnp,
        OdomMatches::Lk,
    ))
    .unwrap();
    eprintln!("{o}");
    let r = &o.score.relative_pose_error;
    assert!(r.mean_translation_percent.unwrap() < 5.0, "{r:?}");
    assert!(r.mean_rotation_deg < 0.2, "{r:?}");
    assert_eq!(o.pnp.as_ref().unwrap().fitted, 7);

    // What needs a run says so.
    for (method, matches, gt_depth) in [
        (OdomMethod::Posenet, OdomMatches::Lk, false),
        (OdomMethod::StereoPnp, OdomMatches::Lk, false),
        (OdomMethod::StereoPnp, OdomMatches::Flow, true),
        (OdomMethod::Refined, OdomMatches::Lk, true),
    ] {
        let mut a = odom_args(&data, &out, method, matches);
        a.gt_depth = gt_depth;
        assert!(usage(eval_odom(&a).unwrap_err()).contains("--run"));
    }
    let mut a = odom_args(&data, &out, OdomMethod::Posenet, OdomMatches::Lk);
    a.run = Some(tmp.path().join("no-run"));
    assert!(usage(eval_odom(&a).unwrap_err()).contains("--gt-depth"));
}

use super::cli_infer::make_run;

/// (f) With a (tiny, untrained) run, every method and match source runs end to end at the
/// network size (inputs at 96×48, networks at 64×32): one pose per frame, every pair either
/// fitted or listed as a fallback; `posenet` gives the same trajectory as before (no `pnp`).
#[test]
fn eval_odom_methods_run_with_a_run() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let cfg = SynthConfig {
        width: 96,
        height: 48,
        pairs: 0,
        sequences: 1,
        frames: 4,
        seed: 2,
        supersample: 1,
        ..SynthConfig::default()
    };
    generate(&cfg, &data, false).unwrap();
    let run = make_run(tmp.path(), 64, 32);
    for (method, matches, gt_depth) in [
        (OdomMethod::Posenet, OdomMatches::Lk, false),
        (OdomMethod::StereoPnp, OdomMatches::Lk, false),
        (OdomMethod::StereoPnp, OdomMatches::Flow, false),
        (OdomMethod::StereoPnp, OdomMatches::GtFlow, true),
        (OdomMethod::Refined, OdomMatches::Lk, false),
        (OdomMethod::Refined, OdomMatches::GtFlow, true),
    ] {
        let out = tmp
            .path()
            .join(format!("{method:?}-{matches:?}-{gt_depth}"));
        let mut a = odom_args(&data, &out, method, matches);
        a.gt_depth = gt_depth;
        a.run = Some(run.clone());
        let o = eval_odom(&a).unwrap();
        assert_eq!(read_poses(out.join("00.txt")).unwrap().len(), 4);
        assert_eq!(o.network_size, [64, 32]);
        assert_eq!(o.score.frames, 4);
        match &o.pnp {
            None => assert_eq!(method, OdomMethod::Posenet),
            Some(p) => {
                assert_eq!(p.pairs, 3);
                assert_eq!(p.fitted + p.fallbacks.len(), 3, "{method:?} {matches:?}");
                if method == OdomMethod::Refined {
                    assert!(p.fallbacks.iter().all(|f| f.used == "PoseNet's pose"));
                }
            }
        }
        if (method, gt_depth) == (OdomMethod::StereoPnp, true) {
            // Ground truth at the network size (nearest-neighbour resized): still a close fit.
            let r = &o.score.relative_pose_error;
            assert!(r.mean_translation_percent.unwrap() < 5.0, "{r:?}");
        }
    }
}
