//! Moving-object segmentation from the residual flow, and precision/recall.

use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use resflow::eval::segment::{
    connected_components, precision_recall, residual_motion_3d, segment_residual_flow,
};
use resflow::eval::{Connectivity, EvalError, FlowView, SegmentConfig};

const W: usize = 120;
const H: usize = 80;

fn intrinsics() -> Matrix3<f64> {
    Matrix3::new(100.0, 0.0, 59.5, 0.0, 100.0, 39.5, 0.0, 0.0, 1.0)
}

/// m(p) = D·K⁻¹·(Δu, Δv, 0): 4 px at 10 m with f = 100 is 0.4 m.
#[test]
fn residual_motion_is_depth_times_normalised_flow() {
    let (u, v, d) = ([4.0f32, 0.0], [0.0f32, -2.0], [10.0f32, 0.0]);
    let m = residual_motion_3d(&FlowView::dense(2, 1, &u, &v), &d, &intrinsics()).unwrap();
    let m0 = m[0].unwrap();
    assert!((m0.x - 0.4).abs() < 1e-12 && m0.y == 0.0 && m0.z == 0.0);
    assert!(m[1].is_none(), "depth 0 is invalid");
}

/// Blob 1: a disc of radius 12 at (30, 30), F^res = (4, 0.5) px at ≈ 10 m (≈ 0.4 m/frame).
/// Blob 2: a 30×25 rectangle, F^res = (−3, 1) px at ≈ 15 m (≈ 0.47 m/frame).
/// Everywhere ±0.3 px of noise (up to 0.13 m at 30 m, but below 0.5 px), plus 25 isolated
/// impulses of (6, 6) px that the minimum region size removes.
#[test]
fn two_moving_blobs_are_found() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut u: Vec<f32> = (0..W * H).map(|_| rng.gen_range(-0.3..0.3)).collect();
    let mut v: Vec<f32> = (0..W * H).map(|_| rng.gen_range(-0.3..0.3)).collect();
    let mut depth: Vec<f32> = (0..W * H).map(|_| rng.gen_range(8.0..30.0)).collect();
    let mut gt = vec![0u32; W * H];
    for y in 0..H {
        for x in 0..W {
            let i = y * W + x;
            let (dx, dy) = (x as f64 - 30.0, y as f64 - 30.0);
            if dx * dx + dy * dy <= 144.0 {
                gt[i] = 1;
                u[i] += 4.0;
                v[i] += 0.5;
                depth[i] = rng.gen_range(9.5..10.5);
            } else if (70..100).contains(&x) && (40..65).contains(&y) {
                gt[i] = 2;
                u[i] -= 3.0;
                v[i] += 1.0;
                depth[i] = rng.gen_range(14.5..15.5);
            }
        }
    }
    for _ in 0..25 {
        let i = rng.gen_range(0..W * H);
        if gt[i] == 0 {
            u[i] = 6.0;
            v[i] = 6.0;
        }
    }
    let seg = segment_residual_flow(
        &FlowView::dense(W, H, &u, &v),
        &depth,
        &intrinsics(),
        &SegmentConfig::default(),
    )
    .unwrap();
    assert_eq!(seg.instances.len(), 2, "{:?}", seg.instances);
    // Raster order: the disc starts at row 18, the rectangle at row 40.
    let (a, b) = (seg.instances[0], seg.instances[1]);
    assert!((a.mean_motion_m[0] - 0.4).abs() < 0.02, "{a:?}");
    assert!((b.mean_motion_m[0] + 0.45).abs() < 0.03, "{b:?}");
    assert_eq!(b.bbox, [70, 40, 99, 64]);

    let pr = precision_recall(&seg.labels, &gt, W, H, None, 0.5).unwrap();
    assert!(
        pr.pixel.precision.unwrap() >= 0.9 && pr.pixel.recall.unwrap() >= 0.9,
        "{pr:?}"
    );
    assert_eq!(
        (
            pr.instance.predicted,
            pr.instance.ground_truth,
            pr.instance.matched
        ),
        (2, 2, 2)
    );
    assert_eq!(pr.instance.precision, Some(1.0));
    assert_eq!(pr.instance.recall, Some(1.0));
    assert!(pr.instance.mean_matched_iou.unwrap() > 0.9);
    assert!(
        serde_json::to_string(&seg)
            .unwrap()
            .contains("mean_motion_m")
    );
}

/// One object cut in two by a 2-column gap (a pole) merges back (same motion, within 3 px);
/// a neighbour 3 px away moving the other way does not merge. Without merging: 3 regions.
#[test]
fn nearby_regions_with_agreeing_motion_merge() {
    let (mut u, v, depth) = (
        vec![0.0f32; W * H],
        vec![0.0f32; W * H],
        vec![10.0f32; W * H],
    );
    for y in 20..40 {
        for x in 20..80 {
            let i = y * W + x;
            u[i] = match x {
                39 | 40 | 60 | 61 => 0.0,
                62.. => -4.0,
                _ => 4.0,
            };
        }
    }
    let config = SegmentConfig {
        merge_radius_px: 3,
        ..SegmentConfig::default()
    };
    let flow = FlowView::dense(W, H, &u, &v);
    let seg = segment_residual_flow(&flow, &depth, &intrinsics(), &config).unwrap();
    let sizes: Vec<usize> = seg.instances.iter().map(|r| r.pixels).collect();
    // Columns 20…59 without 39, 40: 38 × 20 = 760; columns 62…79: 18 × 20 = 360.
    assert_eq!(sizes, vec![760, 360]);
    let none = SegmentConfig {
        merge_radius_px: 0,
        ..config
    };
    let seg = segment_residual_flow(&flow, &depth, &intrinsics(), &none).unwrap();
    assert_eq!(seg.instances.len(), 3);
}

#[test]
fn connectivity() {
    let mask = [true, false, false, false, true, false, false, false, true];
    assert_eq!(
        connected_components(&mask, 3, 3, Connectivity::Eight)
            .unwrap()
            .1,
        1
    );
    let (labels, n) = connected_components(&mask, 3, 3, Connectivity::Four).unwrap();
    assert_eq!(n, 3);
    assert_eq!(labels, vec![1, 0, 0, 0, 2, 0, 0, 0, 3]);
    let r = connected_components(&mask, 4, 3, Connectivity::Four);
    assert!(
        matches!(r, Err(EvalError::SizeMismatch { what: "mask", .. })),
        "{r:?}"
    );
}

/// pred [1 1 0 0 / 2 2 0 3], gt [1 1 1 0 / 0 2 0 0].
/// Pixels: TP {0, 1, 5} = 3, FP {4, 7} = 2, FN {2} = 1 → precision 3/5, recall 3/4.
/// IoU(p1, g1) = 2/3, IoU(p2, g2) = 1/2 → both match at 0.5; p3 is unmatched →
/// instance precision 2/3, recall 1, mean IoU 7/12. At threshold 0.6 only p1–g1 matches.
#[test]
fn precision_recall_by_hand() {
    let pred = [1, 1, 0, 0, 2, 2, 0, 3];
    let gt = [1, 1, 1, 0, 0, 2, 0, 0];
    let pr = precision_recall(&pred, &gt, 4, 2, None, 0.5).unwrap();
    assert_eq!(
        (
            pr.pixel.true_positives,
            pr.pixel.false_positives,
            pr.pixel.false_negatives
        ),
        (3, 2, 1)
    );
    assert_eq!(pr.pixel.precision, Some(0.6));
    assert_eq!(pr.pixel.recall, Some(0.75));
    assert_eq!(
        (
            pr.instance.predicted,
            pr.instance.ground_truth,
            pr.instance.matched
        ),
        (3, 2, 2)
    );
    assert!((pr.instance.precision.unwrap() - 2.0 / 3.0).abs() < 1e-12);
    assert_eq!(pr.instance.recall, Some(1.0));
    assert!((pr.instance.mean_matched_iou.unwrap() - 7.0 / 12.0).abs() < 1e-12);
    let strict = precision_recall(&pred, &gt, 4, 2, None, 0.6).unwrap();
    assert_eq!(strict.instance.matched, 1);
    // Excluding pixel 4 from the evaluation: p2 = {5} = g2 → IoU 1; one FP fewer.
    let valid = [true, true, true, true, false, true, true, true];
    let masked = precision_recall(&pred, &gt, 4, 2, Some(&valid), 0.6).unwrap();
    assert_eq!(masked.pixel.false_positives, 1);
    assert_eq!(masked.instance.matched, 2);
    // Nothing predicted: precision undefined, recall 0.
    let empty = precision_recall(&[0; 8], &gt, 4, 2, None, 0.5).unwrap();
    assert_eq!(empty.pixel.precision, None);
    assert_eq!(empty.pixel.recall, Some(0.0));
    assert_eq!(empty.instance.precision, None);
}

#[test]
fn bad_segmentation_inputs_are_typed_errors() {
    let (u, v) = (vec![0.0f32; 6], vec![0.0f32; 6]);
    let mut depth = vec![1.0f32; 6];
    let flow = FlowView::dense(3, 2, &u, &v);
    let cfg = SegmentConfig::default();
    let r = segment_residual_flow(&flow, &depth[..5], &intrinsics(), &cfg);
    assert!(
        matches!(r, Err(EvalError::SizeMismatch { what: "depth", .. })),
        "{r:?}"
    );
    depth[3] = f32::NAN;
    let r = segment_residual_flow(&flow, &depth, &intrinsics(), &cfg);
    assert_eq!(
        r.unwrap_err(),
        EvalError::NonFinite {
            what: "depth",
            index: 3
        }
    );
    let bad = SegmentConfig {
        min_motion_m: -1.0,
        ..cfg
    };
    assert!(matches!(
        segment_residual_flow(&flow, &[1.0; 6], &intrinsics(), &bad),
        Err(EvalError::Invalid { .. })
    ));
    assert!(matches!(
        segment_residual_flow(&FlowView::dense(0, 0, &[], &[]), &[], &intrinsics(), &cfg),
        Err(EvalError::Empty { .. })
    ));
    assert!(matches!(
        precision_recall(&[0; 8], &[0; 7], 4, 2, None, 0.5),
        Err(EvalError::SizeMismatch { .. })
    ));
    assert!(matches!(
        precision_recall(&[0; 8], &[0; 8], 4, 2, None, 0.0),
        Err(EvalError::Invalid { .. })
    ));
}

/// Step 3's depth band: a 20×20 object at 10 m moves by 3 px, and the residual spills
/// (2 px) onto a 4-pixel ring of background at 25 m around it, as a smooth learned residual
/// does. Without the band the region is object + ring; with it, exactly the object.
#[test]
fn the_depth_band_trims_a_residual_that_spills_onto_the_background() {
    let (w, h) = (60usize, 40usize);
    let mut u = vec![0.0f32; w * h];
    let v = vec![0.0f32; w * h];
    let mut depth = vec![25.0f32; w * h];
    let mut object = vec![0u32; w * h];
    for y in 6..34 {
        for x in 16..44 {
            let i = y * w + x;
            let inside = (10..30).contains(&y) && (20..40).contains(&x);
            u[i] = if inside { 3.0 } else { 2.0 };
            if inside {
                depth[i] = 10.0;
                object[i] = 1;
            }
        }
    }
    let flow = FlowView::dense(w, h, &u, &v);
    let off = SegmentConfig {
        depth_band_rel: 0.0,
        ..SegmentConfig::default()
    };
    let seg = segment_residual_flow(&flow, &depth, &intrinsics(), &off).unwrap();
    assert_eq!(seg.instances.len(), 1);
    assert_eq!(seg.instances[0].pixels, 28 * 28, "object and ring");
    let seg =
        segment_residual_flow(&flow, &depth, &intrinsics(), &SegmentConfig::default()).unwrap();
    assert_eq!(seg.instances.len(), 1);
    assert_eq!(seg.instances[0].pixels, 400, "the object alone");
    let labelled: Vec<bool> = seg.labels.iter().map(|&l| l > 0).collect();
    let truth: Vec<bool> = object.iter().map(|&l| l > 0).collect();
    assert_eq!(labelled, truth);
}
