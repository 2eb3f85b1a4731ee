//! `resflow infer`, `eval motion` and `eval odom` on tiny generated data with an untrained run
//! (files written and well-formed), the 3D motion from ground truth against the generator's
//! true motion, and the line rasteriser.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix4, Vector3};
use resflow::cli::CliError;
use resflow::cli::args::{
    EvalArgs, EvalMotionArgs, EvalOdomArgs, InferArgs, OdomMatches, OdomMethod,
};
use resflow::cli::eval_cmd::{eval_motion, eval_odom, infer_files, infer_folder, read_calib_any};
use resflow::data::image::ImageF32;
use resflow::data::kitti::{
    SceneFlowDataset, read_cam_to_cam, read_disp_png, read_flow_png, read_obj_map_png, read_poses,
    write_odometry_calib,
};
use resflow::data::synth::{SynthConfig, generate, read_motion_json};
use resflow::eval::{MotionConfig, motion_error};
use resflow::pipeline::ground_truth_instance_motions;
use resflow::vis::{draw_arrow, draw_line};

fn message(e: CliError) -> String {
    match e {
        CliError::Usage(m) | CliError::Failed(m) => m,
    }
}

/// A run folder with the tiny networks at `w × h`, untrained, saved as phase 3's best checkpoint
/// (also used by `eval_stereo_pnp`).
pub(crate) fn make_run(dir: &Path, w: usize, h: usize) -> PathBuf {
    let cfg = super::train_common::tiny_networks(w, h);
    let run = dir.join("run");
    std::fs::create_dir_all(run.join("phase3")).unwrap();
    std::fs::write(run.join("config.toml"), cfg.to_toml()).unwrap();
    // Built as the runner builds it, so the networks match every setting of the config
    // (e.g. the demo preset's cost-volume input channels).
    let mut sys = resflow::train::runner::build_system(&cfg).unwrap();
    resflow::nn::save_module(&mut sys, run.join("phase3").join("best.safetensors")).unwrap();
    run
}

fn synth(
    dir: &Path,
    w: usize,
    h: usize,
    pairs: usize,
    sequences: usize,
    frames: usize,
) -> SynthConfig {
    let cfg = SynthConfig {
        width: w,
        height: h,
        pairs,
        sequences,
        frames,
        supersample: 1,
        sequence_ground_truth: false,
        ..SynthConfig::default()
    };
    generate(&cfg, dir, false).unwrap();
    cfg
}

#[test]
fn infer_writes_every_promised_file() {
    let tmp = tempfile::tempdir().unwrap();
    // Inputs at 96×48, networks at 64×32: everything is resized both ways.
    synth(tmp.path(), 96, 48, 1, 0, 2);
    let run = make_run(tmp.path(), 64, 32);
    let t = tmp.path().join("training");
    let out = tmp.path().join("infer");
    let args = InferArgs {
        left_t: Some(t.join("image_2/000000_10.png")),
        right_t: Some(t.join("image_3/000000_10.png")),
        left_t1: Some(t.join("image_2/000000_11.png")),
        right_t1: Some(t.join("image_3/000000_11.png")),
        calib: Some(t.join("calib_cam_to_cam/000000.txt")),
        pairs: None,
        run,
        out: out.clone(),
        dt: 0.1,
        phase: None,
    };
    let report = infer_files(&args).unwrap();
    let names = [
        "disparity.png",
        "disparity_color.png",
        "flow_rigid.png",
        "flow_rigid_color.png",
        "flow_residual.png",
        "flow_residual_color.png",
        "flow_total.png",
        "flow_total_color.png",
        "camera_motion.json",
        "segmentation.png",
        "motion.json",
        "motion_arrows.png",
    ];
    for n in names {
        assert!(out.join(n).is_file(), "{n} missing");
        assert!(report.files.contains(&out.join(n)), "{n} not reported");
    }
    assert_eq!(report.files.len(), names.len());
    // KITTI PNGs at the input size.
    let d = read_disp_png(out.join("disparity.png")).unwrap();
    assert_eq!((d.width, d.height), (96, 48));
    for n in ["flow_rigid.png", "flow_residual.png", "flow_total.png"] {
        let f = read_flow_png(out.join(n)).unwrap();
        assert_eq!((f.width, f.height), (96, 48));
        assert_eq!(f.valid_count(), 96 * 48);
    }
    let seg = read_obj_map_png(out.join("segmentation.png")).unwrap();
    assert_eq!((seg.width, seg.height), (96, 48));
    let arrows = ImageF32::load_png(out.join("motion_arrows.png")).unwrap();
    assert_eq!((arrows.width, arrows.height), (96, 48));
    // The camera motion: the matrix and its inverse agree with the 6-vector.
    let cam: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("camera_motion.json")).unwrap())
            .unwrap();
    let pose: Vec<f64> = cam["pose_vec"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(pose.len(), 6);
    let m = |key: &str| Matrix4::from_fn(|r, c| cam[key][r][c].as_f64().unwrap());
    let (a, b) = (m("matrix_t_to_t1"), m("camera_t1_in_t"));
    assert!((a * b - Matrix4::identity()).abs().max() < 1e-9);
    for k in 0..3 {
        assert!((a[(k, 3)] - pose[k]).abs() < 1e-12);
    }
    let motion: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("motion.json")).unwrap()).unwrap();
    assert_eq!(motion["frame_interval_s"].as_f64(), Some(0.1));
    for inst in motion["instances"].as_array().unwrap() {
        assert!(inst["id"].as_u64().unwrap() > 0);
        assert!(inst["pixels"].as_u64().unwrap() > 0);
    }

    // The same with an odometry calib.txt: detected by content, same camera.
    let odo = tmp.path().join("calib.txt");
    let c = read_cam_to_cam(args.calib.as_ref().unwrap()).unwrap();
    write_odometry_calib(&odo, &c).unwrap();
    assert_eq!(read_calib_any(&odo).unwrap(), c);
    assert_eq!(read_calib_any(args.calib.as_ref().unwrap()).unwrap(), c);
    let bad = tmp.path().join("bad.txt");
    std::fs::write(&bad, "K: 1 0 0 0 1 0 0 0 1\n").unwrap();
    let m = message(read_calib_any(&bad).unwrap_err());
    assert!(m.contains("bad.txt") && m.contains("P_rect_02"), "{m}");
    let e = infer_files(&InferArgs {
        calib: Some(bad),
        ..args.clone()
    })
    .unwrap_err();
    assert!(message(e).contains("bad.txt"));
    // A missing run is an error, not a panic.
    let e = infer_files(&InferArgs {
        run: tmp.path().join("nowhere"),
        ..args
    })
    .unwrap_err();
    assert!(message(e).contains("config.toml"));
}

#[test]
fn motion_from_ground_truth_matches_the_generators_truth() {
    let tmp = tempfile::tempdir().unwrap();
    synth(tmp.path(), 128, 48, 4, 0, 2);
    let ds = SceneFlowDataset::open(tmp.path()).unwrap();
    let mut checked = 0;
    for &i in &ds.indices {
        let sample = ds.load_sample(i).unwrap();
        let mf = read_motion_json(ds.dir.join("motion").join(format!("{i:06}.json"))).unwrap();
        let pose = resflow::geometry::matrix4_to_isometry(&mf.pose_t_to_t1());
        let config = MotionConfig {
            frame_interval_s: mf.frame_interval_s,
            ..MotionConfig::default()
        };
        let motions = ground_truth_instance_motions(&sample, &pose, &config).unwrap();
        for o in &mf.objects {
            let turning = o.rotation_angle.abs() > 1e-9;
            let Some(m) = motions.iter().find(|m| m.id == u32::from(o.id)) else {
                continue;
            };
            if turning || m.vectors < 40 {
                continue;
            }
            let est = m.estimate.expect("enough vectors give an estimate");
            let e = motion_error(
                &Vector3::from(est.motion_m_per_frame),
                &Vector3::from(o.centre_motion),
            )
            .unwrap();
            assert!(
                e.speed_error_percent < 2.0 && e.direction_error_deg.unwrap() < 1.0,
                "pair {i} object {}: {e:?} ({} vectors)",
                o.id,
                m.vectors
            );
            checked += 1;
        }
    }
    assert!(checked >= 2, "only {checked} objects checked");
}

#[test]
fn eval_motion_and_eval_odom_run_with_an_untrained_run() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data, 64, 32, 2, 1, 6);
    let run = make_run(tmp.path(), 64, 32);

    let out = tmp.path().join("motion");
    let json = tmp.path().join("motion.json");
    let args_with = |gt_depth, motion_estimator| EvalMotionArgs {
        eval: EvalArgs {
            data: data.clone(),
            run: run.clone(),
            out: Some(out.clone()),
            json: Some(json.clone()),
            phase: None,
        },
        gt_depth,
        seg_min_motion: 0.05,
        seg_min_flow: 0.5,
        seg_min_region: 30,
        seg_depth_band: 0.1,
        seg_grow: 0.2,
        seg_evidence_window: 5,
        ransac_inlier_m: 0.1,
        ransac_inlier_rel: 0.1,
        ransac_refine: resflow::eval::Refinement::Mean,
        motion_estimator,
        reprojection_inlier_px: 1.0,
    };
    let args = |gt_depth| args_with(gt_depth, None);
    let report = eval_motion(&args(false)).unwrap();
    // the run's key (the paper's Eq. 10 by default), or the switch
    assert_eq!(report.estimator, resflow::eval::MotionEstimator::Vectors);
    let reproj = eval_motion(&args_with(
        false,
        Some(resflow::eval::MotionEstimator::Reprojection),
    ))
    .unwrap();
    assert_eq!(
        reproj.estimator,
        resflow::eval::MotionEstimator::Reprojection
    );
    assert!(reproj.to_string().contains("motion by reprojection"));
    assert_eq!(reproj.predicted.objects, report.predicted.objects);
    // the rule on the true residual marks no static pixel (the true residual is 0 there, up to
    // the PNGs' quantisation)
    assert_eq!(report.oracle_segmentation.false_positives, 0);
    // --gt-depth: the same networks' flow with the true depth — another depth source, other
    // predicted motions, the same ground-truth-input row
    let with_gt = eval_motion(&args(true)).unwrap();
    assert!(
        with_gt.depth_source.contains("--gt-depth"),
        "{}",
        with_gt.depth_source
    );
    assert!(!report.depth_source.contains("ground truth"));
    assert_eq!(
        format!("{:?}", with_gt.ground_truth_inputs),
        format!("{:?}", report.ground_truth_inputs)
    );
    assert_ne!(
        format!("{:?}", with_gt.predicted),
        format!("{:?}", report.predicted)
    );
    assert_eq!(report.images, 2);
    assert!(report.ground_truth_inputs.objects > 0);
    assert_eq!(report.predicted.objects, report.ground_truth_inputs.objects);
    for i in 0..2 {
        assert!(out.join(format!("{i:06}.json")).is_file());
        let seg = read_obj_map_png(out.join(format!("segmentation/{i:06}_10.png"))).unwrap();
        assert_eq!((seg.width, seg.height), (64, 32));
    }
    assert!(report.to_string().contains("ground-truth inputs"));

    let pred = tmp.path().join("odom");
    let o = eval_odom(&EvalOdomArgs {
        data: data.clone(),
        seq: "00".into(),
        run: Some(run),
        out: Some(pred.clone()),
        json: None,
        phase: None,
        method: OdomMethod::Posenet,
        matches: OdomMatches::Lk,
        gt_depth: false,
        inlier_px: 1.0,
        static_residual_px: 1.0,
        refine_iterations: None,
        refine_max_depth: None,
    })
    .unwrap();
    let written = read_poses(pred.join("00.txt")).unwrap();
    let gt = read_poses(data.join("poses/00.txt")).unwrap();
    assert_eq!(written.len(), 6);
    assert!(
        (written[0] - gt[0]).abs().max() < 1e-12,
        "anchored at the first GT pose"
    );
    assert_eq!(o.score.frames, 6);
    assert!(o.score.snippet_ate.is_some());
    assert!(o.score.ate_se3.rmse.is_finite());
}

#[test]
fn lines_and_arrows_are_rasterised_and_clipped() {
    let red = [1.0, 0.0, 0.0];
    let lit = |img: &ImageF32| -> Vec<(usize, usize)> {
        let mut v = Vec::new();
        for y in 0..img.height {
            for x in 0..img.width {
                if img.pixel(x, y)[0] > 0.5 {
                    v.push((x, y));
                }
            }
        }
        v
    };
    let mut img = ImageF32::new(10, 6);
    draw_line(&mut img, 2.0, 3.0, 7.0, 3.0, red);
    assert_eq!(lit(&img), (2..=7).map(|x| (x, 3)).collect::<Vec<_>>());
    // A diagonal: one pixel per column.
    let mut img = ImageF32::new(10, 6);
    draw_line(&mut img, 0.0, 0.0, 5.0, 5.0, red);
    assert_eq!(lit(&img), (0..=5).map(|k| (k, k)).collect::<Vec<_>>());
    // Far outside on both ends: clipped to the visible part, no huge loop.
    let mut img = ImageF32::new(10, 6);
    draw_line(&mut img, -1e9, 2.0, 1e9, 2.0, red);
    assert_eq!(lit(&img), (0..10).map(|x| (x, 2)).collect::<Vec<_>>());
    // Entirely outside, or not finite: nothing.
    let mut img = ImageF32::new(10, 6);
    draw_line(&mut img, -5.0, -5.0, 20.0, -1.0, red);
    draw_line(&mut img, f64::NAN, 0.0, 3.0, 3.0, red);
    assert!(lit(&img).is_empty());
    // An arrow to the right: the shaft and a head behind its tip, above and below the shaft.
    let mut img = ImageF32::new(20, 11);
    draw_arrow(&mut img, (2.0, 5.0), (15.0, 5.0), 4.0, red);
    let px = lit(&img);
    assert!(px.contains(&(2, 5)) && px.contains(&(15, 5)));
    assert!(px.iter().any(|&(x, y)| (11..15).contains(&x) && y < 5));
    assert!(px.iter().any(|&(x, y)| (11..15).contains(&x) && y > 5));
    assert!(px.iter().all(|&(x, _)| x <= 15));
}

/// The region rows of two metric tables, compared to `tol` (labels may differ).
fn assert_same_metrics(
    a: &resflow::eval::flow::FlowMetrics,
    b: &resflow::eval::flow::FlowMetrics,
    tol: f64,
    what: &str,
) {
    for (ra, rb, region) in [
        (&a.all, &b.all, "all"),
        (&a.background, &b.background, "bg"),
        (&a.foreground, &b.foreground, "fg"),
    ] {
        let (ra, rb) = match (ra, rb) {
            (Some(x), Some(y)) => (x, y),
            (None, None) => continue,
            _ => panic!("{what} {region}: present in one table only"),
        };
        assert_eq!(ra.pixels, rb.pixels, "{what} {region}: pixel counts");
        for (x, y, m) in [
            (ra.kitti_pooled.epe, rb.kitti_pooled.epe, "pooled EPE"),
            (
                ra.kitti_pooled.outlier_percent,
                rb.kitti_pooled.outlier_percent,
                "pooled Fl",
            ),
            (
                ra.per_image_mean.epe,
                rb.per_image_mean.epe,
                "per-image EPE",
            ),
            (
                ra.per_image_mean.outlier_percent,
                rb.per_image_mean.outlier_percent,
                "per-image Fl",
            ),
        ] {
            assert!((x - y).abs() <= tol, "{what} {region} {m}: {x} vs {y}");
        }
    }
}

#[test]
fn infer_then_score_gives_the_numbers_of_eval() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    // inputs at 96×48, networks at 64×32: both paths resize in and out
    synth(&data, 96, 48, 3, 0, 2);
    let run = make_run(tmp.path(), 64, 32);

    // 1. eval flow: metrics, and the predictions it writes
    let (cfg, mut sys, _) = resflow::train::runner::load_trained(&run).unwrap();
    let eval_pred = tmp.path().join("eval_pred");
    let (report, _) =
        resflow::pipeline::evaluate::evaluate_kitti2015(&mut sys, &data, &cfg, Some(&eval_pred), 0)
            .unwrap();
    assert_eq!(report.pairs, 3);
    // the generator's motion files give the rigid flow of the same depth with the true motion
    let epe = |m: &resflow::eval::flow::FlowMetrics| m.all.as_ref().unwrap().kitti_pooled.epe;
    let floor = report
        .rigid_occ_true_motion
        .as_ref()
        .expect("generated pairs carry the camera motion");
    assert_ne!(
        epe(floor),
        epe(&report.rigid_occ),
        "an untrained PoseNet is not the truth"
    );

    // 2. infer on the folder: every pair, gathered into KITTI prediction folders
    let infer_out = tmp.path().join("infer");
    let reports = infer_folder(
        &InferArgs {
            left_t: None,
            right_t: None,
            left_t1: None,
            right_t1: None,
            calib: None,
            pairs: Some(data.clone()),
            run: run.clone(),
            out: infer_out.clone(),
            dt: 0.1,
            phase: None,
        },
        &data,
    )
    .unwrap();
    assert_eq!(reports.len(), 3);
    assert!(infer_out.join("000002/motion.json").is_file());
    let infer_pred = infer_out;

    // 3. score both folders like the devkit
    let scored_eval = resflow::pipeline::score_flow_dirs(&eval_pred.join("flow"), &data).unwrap();
    let scored_infer = resflow::pipeline::score_flow_dirs(&infer_pred.join("flow"), &data).unwrap();
    assert_eq!(scored_infer.images, 3);
    assert_eq!(scored_infer.filled_pixels, 0, "dense predictions");
    // eval scores exactly what it writes (flow quantised to 1/64 px as the PNG stores it)
    assert_same_metrics(
        &report.flow_occ,
        &scored_eval.occ,
        1e-9,
        "eval vs score(eval's PNGs), occ",
    );
    assert_same_metrics(
        &report.flow_noc,
        &scored_eval.noc,
        1e-9,
        "eval vs score(eval's PNGs), noc",
    );
    // infer computes the same flow as eval
    assert_same_metrics(
        &report.flow_occ,
        &scored_infer.occ,
        1e-6,
        "eval vs score(infer's PNGs), occ",
    );
    assert_same_metrics(
        &report.flow_noc,
        &scored_infer.noc,
        1e-6,
        "eval vs score(infer's PNGs), noc",
    );
    // and the same disparity (eval's table is against disp_occ_0)
    let disp = report
        .disparity
        .as_ref()
        .expect("the generator writes disp_occ_0");
    let stereo_eval =
        resflow::pipeline::score_stereo_dirs(&eval_pred.join("disp_0"), &data).unwrap();
    let stereo_infer =
        resflow::pipeline::score_stereo_dirs(&infer_pred.join("disp_0"), &data).unwrap();
    assert_same_metrics(
        disp,
        &stereo_eval.occ,
        1e-9,
        "eval vs score(eval's PNGs), disparity",
    );
    assert_same_metrics(
        disp,
        &stereo_infer.occ,
        1e-6,
        "eval vs score(infer's PNGs), disparity",
    );
}
