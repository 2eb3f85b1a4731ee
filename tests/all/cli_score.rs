//! `resflow score flow|stereo|odom` on hand-made KITTI layouts and trajectories with known
//! errors, the bad-input errors, and a round trip through the synthetic generator.

use std::path::{Path, PathBuf};

use resflow::cli::CliError;
use resflow::cli::args::{ScoreCommand, ScoreDirArgs};
use resflow::cli::eval_cmd::{score, score_flow_dirs, score_odom_files, score_stereo_dirs};
use resflow::data::kitti::{
    DispMap, FlowMap, ObjMap, write_disp_png, write_flow_png, write_obj_map_png,
};
use resflow::data::png_io::write_png_u8;
use resflow::pipeline::fill_invalid_like_devkit;

const W: usize = 16;
const H: usize = 8;

fn message(e: CliError) -> String {
    match e {
        CliError::Usage(m) | CliError::Failed(m) => m,
    }
}

/// A ground-truth flow with values on the 1/64 grid; `noc` leaves out the right quarter.
fn gt_flow(seed: usize, noc: bool) -> FlowMap {
    let mut f = FlowMap::new(W, H);
    for y in 0..H {
        for x in 0..W {
            let i = y * W + x;
            f.u[i] = ((x * 7 + y * 3 + seed) % 40) as f32 / 8.0 - 2.0;
            f.v[i] = ((x + 5 * y + seed) % 24) as f32 / 16.0 - 0.5;
            f.valid[i] = !((noc && x >= 3 * W / 4) || (x == 0 && y == 0));
        }
    }
    f
}

/// Objects: a 4×4 block at x 4..8, y 2..6 (id 1).
fn obj_map() -> ObjMap {
    let ids = (0..W * H)
        .map(|i| {
            let (x, y) = (i % W, i / W);
            u16::from((4..8).contains(&x) && (2..6).contains(&y))
        })
        .collect();
    ObjMap {
        width: W,
        height: H,
        ids,
    }
}

/// `training/` with flow_noc, flow_occ and obj_map for `n` images; returns its path.
fn flow_gt_dir(root: &Path, n: usize) -> PathBuf {
    let t = root.join("training");
    for k in 0..n {
        let name = format!("{k:06}_10.png");
        write_flow_png(t.join("flow_noc").join(&name), &gt_flow(k, true)).unwrap();
        write_flow_png(t.join("flow_occ").join(&name), &gt_flow(k, false)).unwrap();
        write_obj_map_png(t.join("obj_map").join(&name), &obj_map()).unwrap();
    }
    t
}

/// Predictions = occ ground truth + (du, dv), all pixels valid.
fn write_flow_predictions(dir: &Path, n: usize, du: f32, dv: f32) {
    for k in 0..n {
        let mut p = gt_flow(k, false);
        for i in 0..W * H {
            p.u[i] += du;
            p.v[i] += dv;
            p.valid[i] = true;
        }
        write_flow_png(dir.join(format!("{k:06}_10.png")), &p).unwrap();
    }
}

#[test]
fn constant_flow_error_gives_known_epe_and_fl() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = flow_gt_dir(tmp.path(), 2);
    // (3, 4): EPE 5 px everywhere, > 3 px and > 5 % of |GT| (|GT| < 6): every pixel an outlier.
    let pred = tmp.path().join("pred5");
    write_flow_predictions(&pred, 2, 3.0, 4.0);
    let s = score_flow_dirs(&pred, &gt).unwrap();
    assert_eq!(s.images, 2);
    assert!(s.object_maps);
    assert_eq!(s.filled_pixels, 0);
    let noc_pixels = 2 * (H * (3 * W / 4) - 1) as u64;
    let all = s.noc.all.unwrap();
    assert_eq!(all.pixels, noc_pixels);
    assert!((all.kitti_pooled.epe - 5.0).abs() < 1e-9, "{all:?}");
    assert!((all.per_image_mean.epe - 5.0).abs() < 1e-9);
    assert!((all.kitti_pooled.outlier_percent - 100.0).abs() < 1e-9);
    let occ = s.occ.all.unwrap();
    assert_eq!(occ.pixels, 2 * (W * H - 1) as u64);
    assert!((occ.kitti_pooled.epe - 5.0).abs() < 1e-9);
    let fg = s.occ.foreground.unwrap();
    assert_eq!(fg.pixels, 2 * 16);
    assert!((fg.kitti_pooled.epe - 5.0).abs() < 1e-9);
    assert_eq!(
        s.occ.background.unwrap().pixels,
        2 * (W * H - 1 - 16) as u64
    );

    // (0.6, 0.8) → EPE 1 (on the 1/64 grid: 0.59375, 0.796875 → ≈ 0.99), no outliers.
    let pred1 = tmp.path().join("pred1");
    write_flow_predictions(&pred1, 2, 0.6, 0.8);
    let s = score_flow_dirs(&pred1, &gt).unwrap();
    let all = s.occ.all.unwrap();
    let q = (38.0f64 / 64.0).hypot(51.0 / 64.0);
    assert!(
        (all.kitti_pooled.epe - q).abs() < 1e-6,
        "{}",
        all.kitti_pooled.epe
    );
    assert_eq!(all.kitti_pooled.outlier_percent, 0.0);
    // The text table names both ground truths and the regions.
    let text = s.to_string();
    assert!(text.contains("flow noc") && text.contains("flow occ") && text.contains("foreground"));
}

#[test]
fn json_is_written_and_parses() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = flow_gt_dir(tmp.path(), 1);
    let pred = tmp.path().join("pred");
    write_flow_predictions(&pred, 1, 3.0, 4.0);
    let json = tmp.path().join("out").join("flow.json");
    score(ScoreCommand::Flow(ScoreDirArgs {
        pred,
        gt,
        json: Some(json.clone()),
    }))
    .unwrap();
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let epe = v["noc"]["all"]["kitti_pooled"]["epe"].as_f64().unwrap();
    assert!((epe - 5.0).abs() < 1e-9);
    assert_eq!(v["per_image"].as_array().unwrap().len(), 1);
    // No temporary file is left beside it.
    let names: Vec<_> = std::fs::read_dir(json.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
}

#[test]
fn eight_bit_prediction_is_an_error_naming_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = flow_gt_dir(tmp.path(), 2);
    let pred = tmp.path().join("pred");
    write_flow_predictions(&pred, 2, 0.0, 0.0);
    let bad = pred.join("000001_10.png");
    write_png_u8(&bad, W, H, 3, &vec![128u8; 3 * W * H]).unwrap();
    let m = message(score_flow_dirs(&pred, &gt).unwrap_err());
    assert!(m.contains("000001_10.png") && m.contains("8-bit"), "{m}");
}

#[test]
fn missing_extra_and_mis_sized_predictions_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = flow_gt_dir(tmp.path(), 3);
    let pred = tmp.path().join("pred");
    write_flow_predictions(&pred, 3, 0.0, 0.0);

    std::fs::remove_file(pred.join("000002_10.png")).unwrap();
    let m = message(score_flow_dirs(&pred, &gt).unwrap_err());
    assert!(m.contains("000002_10.png") && m.contains("missing"), "{m}");
    write_flow_predictions(&pred, 3, 0.0, 0.0);

    write_flow_png(pred.join("000007_10.png"), &gt_flow(0, false)).unwrap();
    let m = message(score_flow_dirs(&pred, &gt).unwrap_err());
    assert!(m.contains("000007_10.png") && m.contains("extra"), "{m}");
    std::fs::remove_file(pred.join("000007_10.png")).unwrap();
    // A file that is not a PNG is ignored.
    std::fs::write(pred.join("README.txt"), "notes").unwrap();
    assert!(score_flow_dirs(&pred, &gt).is_ok());

    let mut small = FlowMap::new(W / 2, H);
    small.valid.fill(true);
    write_flow_png(pred.join("000001_10.png"), &small).unwrap();
    let m = message(score_flow_dirs(&pred, &gt).unwrap_err());
    assert!(
        m.contains("000001_10.png") && m.contains("8x8") && m.contains("16x8"),
        "{m}"
    );
}

#[test]
fn holes_in_a_prediction_are_filled_like_the_devkit() {
    // One row: invalid, 5, invalid, invalid, 2, invalid → 5, 5, 2, 2, 2, 2.
    let mut u = vec![9.0, 5.0, 9.0, 9.0, 2.0, 9.0];
    let mut valid = vec![false, true, false, false, true, false];
    let n = fill_invalid_like_devkit(6, 1, &mut [u.as_mut_slice()], &mut valid);
    assert_eq!(n, 4);
    assert_eq!(u, vec![5.0, 5.0, 2.0, 2.0, 2.0, 2.0]);
    assert!(valid.iter().all(|&v| v));
    // Rows without a valid pixel copy the nearest row above (below for the top rows).
    let mut d = vec![0.0, 0.0, 1.0, 3.0, 0.0, 0.0, 7.0, 8.0];
    let mut valid = vec![false, false, true, true, false, false, true, true];
    let n = fill_invalid_like_devkit(2, 4, &mut [d.as_mut_slice()], &mut valid);
    assert_eq!(n, 4);
    assert_eq!(d, vec![1.0, 3.0, 1.0, 3.0, 1.0, 3.0, 7.0, 8.0]);

    // Through `score flow`: a prediction whose right half is invalid is filled from its left
    // neighbours and counted.
    let tmp = tempfile::tempdir().unwrap();
    let gt = flow_gt_dir(tmp.path(), 1);
    let pred = tmp.path().join("pred");
    let mut p = gt_flow(0, false);
    for i in 0..W * H {
        p.valid[i] = i % W < W / 2;
    }
    write_flow_png(pred.join("000000_10.png"), &p).unwrap();
    let s = score_flow_dirs(&pred, &gt).unwrap();
    assert_eq!(s.filled_pixels, W * H / 2);
    // All-invalid is an error.
    write_flow_png(pred.join("000000_10.png"), &FlowMap::new(W, H)).unwrap();
    let m = message(score_flow_dirs(&pred, &gt).unwrap_err());
    assert!(
        m.contains("000000_10.png") && m.contains("no valid pixel"),
        "{m}"
    );
}

fn gt_disp(k: usize) -> DispMap {
    let mut d = DispMap::new(W, H);
    for i in 0..W * H {
        d.disp[i] = 10.0 + ((i + k) % 16) as f32;
        d.valid[i] = i % 5 != 0;
    }
    d
}

#[test]
fn stereo_scores_known_offsets_and_rejects_bad_files() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path().join("training");
    for k in 0..2 {
        let name = format!("{k:06}_10.png");
        write_disp_png(t.join("disp_noc_0").join(&name), &gt_disp(k)).unwrap();
        write_disp_png(t.join("disp_occ_0").join(&name), &gt_disp(k)).unwrap();
    }
    let pred = tmp.path().join("pred");
    let write = |offset: f32| {
        for k in 0..2 {
            let mut p = gt_disp(k);
            p.disp.iter_mut().for_each(|d| *d += offset);
            p.valid.fill(true);
            write_disp_png(pred.join(format!("{k:06}_10.png")), &p).unwrap();
        }
    };
    // +2 px: EPE 2, below 3 px: no D1 outliers.
    write(2.0);
    let s = score_stereo_dirs(&pred, tmp.path()).unwrap();
    let all = s.occ.all.unwrap();
    assert!((all.kitti_pooled.epe - 2.0).abs() < 1e-9);
    assert_eq!(all.kitti_pooled.outlier_percent, 0.0);
    assert!(s.noc.foreground.is_none(), "no obj_map, no split");
    // +4 px: 4 > 3 and 4 > 5 % of ≤ 25 px: all outliers.
    write(4.0);
    let s = score_stereo_dirs(&pred, &t).unwrap();
    let all = s.noc.all.unwrap();
    assert!((all.kitti_pooled.epe - 4.0).abs() < 1e-9);
    assert!((all.kitti_pooled.outlier_percent - 100.0).abs() < 1e-9);

    std::fs::remove_file(pred.join("000000_10.png")).unwrap();
    let m = message(score_stereo_dirs(&pred, &t).unwrap_err());
    assert!(m.contains("000000_10.png") && m.contains("missing"), "{m}");
    // An 8-bit disparity PNG.
    write_png_u8(&pred.join("000000_10.png"), W, H, 1, &[3u8; W * H]).unwrap();
    let m = message(score_stereo_dirs(&pred, &t).unwrap_err());
    assert!(m.contains("000000_10.png") && m.contains("8-bit"), "{m}");
}

/// Camera-to-world poses: straight ahead along z, `step` metres a frame.
fn straight_line(n: usize, step: f64) -> String {
    let mut s = String::new();
    for k in 0..n {
        let z = step * k as f64;
        s.push_str(&format!("1 0 0 0 0 1 0 0 0 0 1 {z}\n"));
    }
    s
}

#[test]
fn odometry_with_a_known_scale_drift() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt.txt");
    let pred = tmp.path().join("pred.txt");
    // 20 frames, 1 m a frame; the prediction overshoots by 10 %.
    std::fs::write(&gt, straight_line(20, 1.0)).unwrap();
    std::fs::write(&pred, straight_line(20, 1.1)).unwrap();
    let s = score_odom_files(&pred, &gt).unwrap();
    assert_eq!(s.frames, 20);
    assert!((s.path_length_m - 19.0).abs() < 1e-9);
    let snip = s.snippet_ate.as_ref().unwrap();
    assert_eq!(snip.snippets, 16);
    // Snippet j = 0…4: positions differ by 0.1·j; ATE = 0.1·√30 / 5 unscaled, 0 scaled.
    let expected = 0.1 * 30f64.sqrt() / 5.0;
    assert!((snip.unscaled.mean - expected).abs() < 1e-9, "{snip:?}");
    assert!(snip.unscaled.std < 1e-9);
    assert!(snip.scaled.mean < 1e-9);
    // Sim3 removes the drift exactly, SE3 cannot.
    let sim3 = s.ate_sim3.as_ref().unwrap();
    assert!(sim3.rmse < 1e-9 && (sim3.scale - 1.0 / 1.1).abs() < 1e-9);
    assert!(s.ate_se3.rmse > 0.1);
    assert!((s.relative_pose_error.mean_translation_m - 0.1).abs() < 1e-9);
    assert!(s.relative_pose_error.mean_rotation_deg < 1e-6);
    assert!(s.kitti.is_none(), "19 m is too short for KITTI's segments");

    // 150 m: the KITTI segment metric sees the 10 % drift. Segments end at the first frame
    // *beyond* 100 m, i.e. after 101 m, so the error is 10.1 m per nominal 100 m.
    std::fs::write(&gt, straight_line(151, 1.0)).unwrap();
    std::fs::write(&pred, straight_line(151, 1.1)).unwrap();
    let s = score_odom_files(&pred, &gt).unwrap();
    let k = s.kitti.as_ref().unwrap();
    assert!((k.translation_percent - 10.1).abs() < 1e-6, "{k:?}");
    assert_eq!(k.segments, 5);
    assert!(k.rotation_deg_per_100m < 1e-6);
    assert!(s.to_string().contains("KITTI segments"));
}

#[test]
fn odometry_bad_files_name_the_file_and_line() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = tmp.path().join("gt.txt");
    let pred = tmp.path().join("pred.txt");
    std::fs::write(&gt, straight_line(10, 1.0)).unwrap();

    std::fs::write(&pred, straight_line(11, 1.0)).unwrap();
    let m = message(score_odom_files(&pred, &gt).unwrap_err());
    assert!(m.contains("pred.txt:11"), "{m}");

    std::fs::write(&pred, straight_line(8, 1.0)).unwrap();
    let m = message(score_odom_files(&pred, &gt).unwrap_err());
    assert!(m.contains("pred.txt:9") && m.contains("8 poses"), "{m}");

    let mut text = straight_line(10, 1.0);
    text = text.replacen("0 0 1 3\n", "0 0 1 NaN\n", 1);
    std::fs::write(&pred, text).unwrap();
    let m = message(score_odom_files(&pred, &gt).unwrap_err());
    assert!(m.contains("pred.txt:4"), "{m}");

    std::fs::write(&pred, "1 0 0 0 0 1 0 0 0 0 1\n").unwrap();
    let m = message(score_odom_files(&pred, &gt).unwrap_err());
    assert!(m.contains("pred.txt:1") && m.contains("12"), "{m}");

    // Not a rotation.
    std::fs::write(
        &pred,
        straight_line(10, 1.0).replacen("1 0 0 0", "2 0 0 0", 1),
    )
    .unwrap();
    let m = message(score_odom_files(&pred, &gt).unwrap_err());
    assert!(m.contains("pred.txt:1") && m.contains("rotation"), "{m}");
}

#[test]
fn generator_ground_truth_as_predictions_scores_zero() {
    use resflow::data::synth::{SynthConfig, generate, render_pair};
    let tmp = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        width: 64,
        height: 32,
        pairs: 2,
        sequences: 0,
        supersample: 1,
        ..SynthConfig::default()
    };
    generate(&cfg, tmp.path(), false).unwrap();
    let pred = tmp.path().join("pred");
    for i in 0..cfg.pairs {
        // The generator's in-memory (unquantised) flow, written as a KITTI PNG.
        let pair = render_pair(&cfg, i as u64).unwrap();
        write_flow_png(pred.join(format!("{i:06}_10.png")), pair.flow_occ()).unwrap();
    }
    let s = score_flow_dirs(&pred, &tmp.path().join("training")).unwrap();
    assert_eq!(s.images, 2);
    for m in [&s.noc, &s.occ] {
        let all = m.all.unwrap();
        assert!(all.pixels > 0);
        assert!(all.kitti_pooled.epe < 1e-9, "{m}");
        assert_eq!(all.kitti_pooled.outlier_percent, 0.0);
    }
}
