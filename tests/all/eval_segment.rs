//! Moving-object segmentation from the residual flow, and precision/recall.

use nalgebra::Matrix3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use resflow::eval::segment::{
    PrecisionRecall, connected_components, photometric_evidence, precision_recall,
    residual_motion_3d, segment_residual_flow,
};
use resflow::eval::{Connectivity, EvalError, FlowView, SegmentConfig, WarpErrors};

const W: usize = 120;
const H: usize = 80;

fn intrinsics() -> Matrix3<f64> {
    Matrix3::new(100.0, 0.0, 59.5, 0.0, 100.0, 39.5, 0.0, 0.0, 1.0)
}

/// (predicted, ground-truth, matched) instances of a score.
fn instance_counts(pr: &PrecisionRecall) -> (usize, usize, usize) {
    let i = &pr.instance;
    (i.predicted, i.ground_truth, i.matched)
}

/// (true-positive, false-positive, false-negative) pixels of a score.
fn pixel_counts(pr: &PrecisionRecall) -> (u64, u64, u64) {
    let p = &pr.pixel;
    (p.true_positives, p.false_positives, p.false_negatives)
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
/// Everywhere ±0.14 px of noise (below the growth's weak threshold of 0.2 px, and below 0.05 m
/// up to 30 m), plus 25 isolated impulses of (6, 6) px that the minimum region size removes.
#[test]
fn two_moving_blobs_are_found() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut u: Vec<f32> = (0..W * H).map(|_| rng.gen_range(-0.14..0.14)).collect();
    let mut v: Vec<f32> = (0..W * H).map(|_| rng.gen_range(-0.14..0.14)).collect();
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
        None,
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
    assert_eq!(instance_counts(&pr), (2, 2, 2));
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
    let seg = segment_residual_flow(&flow, &depth, &intrinsics(), None, &config).unwrap();
    let sizes: Vec<usize> = seg.instances.iter().map(|r| r.pixels).collect();
    // Columns 20…59 without 39, 40: 38 × 20 = 760; columns 62…79: 18 × 20 = 360.
    assert_eq!(sizes, vec![760, 360]);
    let none = SegmentConfig {
        merge_radius_px: 0,
        ..config
    };
    let seg = segment_residual_flow(&flow, &depth, &intrinsics(), None, &none).unwrap();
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
    assert_eq!(pixel_counts(&pr), (3, 2, 1));
    assert_eq!(pr.pixel.precision, Some(0.6));
    assert_eq!(pr.pixel.recall, Some(0.75));
    assert_eq!(instance_counts(&pr), (3, 2, 2));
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
    let r = segment_residual_flow(&flow, &depth[..5], &intrinsics(), None, &cfg);
    assert!(
        matches!(r, Err(EvalError::SizeMismatch { what: "depth", .. })),
        "{r:?}"
    );
    depth[3] = f32::NAN;
    let r = segment_residual_flow(&flow, &depth, &intrinsics(), None, &cfg);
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
        segment_residual_flow(&flow, &[1.0; 6], &intrinsics(), None, &bad),
        Err(EvalError::Invalid { .. })
    ));
    assert!(matches!(
        segment_residual_flow(
            &FlowView::dense(0, 0, &[], &[]),
            &[],
            &intrinsics(),
            None,
            &cfg
        ),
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

/// The scene of the depth band, photometric evidence and growth tests: on a 60×40 image, a
/// 20×20 object (rows 10..30, columns 20..40) at 10 m inside a region `margin` px wider on
/// every side; the background is at `background_m`. The residual `u(inside, y, x)` is set on
/// the region (object and ring), 0 elsewhere; `v` is 0.
struct ObjectScene {
    w: usize,
    h: usize,
    u: Vec<f32>,
    v: Vec<f32>,
    depth: Vec<f32>,
    /// The object's pixels.
    object: Vec<bool>,
    /// The object and the ring around it.
    region: Vec<bool>,
}

impl ObjectScene {
    fn new(margin: usize, background_m: f32, u_at: impl Fn(bool, usize, usize) -> f32) -> Self {
        let (w, h) = (60usize, 40usize);
        let mut scene = Self {
            w,
            h,
            u: vec![0.0; w * h],
            v: vec![0.0; w * h],
            depth: vec![background_m; w * h],
            object: vec![false; w * h],
            region: vec![false; w * h],
        };
        for y in 10 - margin..30 + margin {
            for x in 20 - margin..40 + margin {
                let i = y * w + x;
                let inside = (10..30).contains(&y) && (20..40).contains(&x);
                scene.u[i] = u_at(inside, y, x);
                scene.region[i] = true;
                scene.object[i] = inside;
                if inside {
                    scene.depth[i] = 10.0;
                }
            }
        }
        scene
    }
}

/// Step 3's depth band: a 20×20 object at 10 m moves by 3 px, and the residual spills
/// (2 px) onto a 4-pixel ring of background at 25 m around it, as a smooth learned residual
/// does. Without the band the region is object + ring; with it, exactly the object.
#[test]
fn the_depth_band_trims_a_residual_that_spills_onto_the_background() {
    let ObjectScene {
        w,
        h,
        u,
        v,
        depth,
        object,
        ..
    } = ObjectScene::new(4, 25.0, |inside, _, _| if inside { 3.0 } else { 2.0 });
    let flow = FlowView::dense(w, h, &u, &v);
    let off = SegmentConfig {
        depth_band_rel: 0.0,
        ..SegmentConfig::default()
    };
    let seg = segment_residual_flow(&flow, &depth, &intrinsics(), None, &off).unwrap();
    assert_eq!(seg.instances.len(), 1);
    assert_eq!(seg.instances[0].pixels, 28 * 28, "object and ring");
    let seg = segment_residual_flow(
        &flow,
        &depth,
        &intrinsics(),
        None,
        &SegmentConfig::default(),
    )
    .unwrap();
    assert_eq!(seg.instances.len(), 1);
    assert_eq!(seg.instances[0].pixels, 400, "the object alone");
    let labelled: Vec<bool> = seg.labels.iter().map(|&l| l > 0).collect();
    assert_eq!(labelled, object);
}

/// g(p) is the box mean of e_rig − e_tot, the box clipped to the image: on a 4×3 image with
/// the difference 1 at (0, 0) and 0 elsewhere, a 3×3 box gives 1/4 at the corners' 2×2
/// neighbourhood, 1/6 on the edge next to it, 0 beyond; the 1×1 box is the difference itself.
#[test]
fn photometric_evidence_is_a_clipped_box_mean() {
    let (w, h) = (4usize, 3usize);
    let mut rigid = vec![0.5f32; w * h];
    rigid[0] = 1.5;
    let total = vec![0.5f32; w * h];
    let errors = WarpErrors {
        rigid: &rigid,
        total: &total,
    };
    let g = photometric_evidence(&errors, w, h, 3).unwrap();
    let expected = [
        1.0 / 4.0,
        1.0 / 6.0,
        0.0,
        0.0,
        1.0 / 6.0,
        1.0 / 9.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    for (i, (a, b)) in g.iter().zip(expected).enumerate() {
        assert!((a - b).abs() < 1e-12, "pixel {i}: {a} vs {b}");
    }
    let one = photometric_evidence(&errors, w, h, 1).unwrap();
    assert_eq!(one[0], 1.0);
    assert!(one[1..].iter().all(|&x| x == 0.0));
    assert!(matches!(
        photometric_evidence(&errors, w, h, 0),
        Err(EvalError::Invalid { .. })
    ));
    assert!(matches!(
        photometric_evidence(&errors, w, h + 1, 3),
        Err(EvalError::SizeMismatch { .. })
    ));
}

/// The spill the depth band cannot trim: a 20×20 object at 10 m moves 3 px and the residual
/// spills (2 px) onto a 4-pixel ring of background *at the same depth* (the road at a car's
/// wheels). There the rigid warp is right (error 0) and the total warp wrong (error 0.3); on
/// the object the other way round. With the warp errors the region is the object; without
/// them, object and ring.
#[test]
fn the_photometric_evidence_trims_a_spill_at_the_objects_depth() {
    let ObjectScene {
        w,
        h,
        u,
        v,
        depth,
        object,
        region,
    } = ObjectScene::new(4, 10.0, |inside, _, _| if inside { 3.0 } else { 2.0 });
    // 0.3 on the object (`on`) or on the ring around it (`!on`), 0 elsewhere.
    let error_on = |on: bool| -> Vec<f32> {
        let at = |i: usize| region[i] && object[i] == on;
        (0..w * h).map(|i| if at(i) { 0.3 } else { 0.0 }).collect()
    };
    let (rigid, total) = (error_on(true), error_on(false));
    let flow = FlowView::dense(w, h, &u, &v);
    let config = SegmentConfig {
        evidence_window: 1,
        ..SegmentConfig::default()
    };
    let without = segment_residual_flow(&flow, &depth, &intrinsics(), None, &config).unwrap();
    assert_eq!(without.instances.len(), 1);
    assert_eq!(without.instances[0].pixels, 28 * 28, "object and ring");
    let errors = WarpErrors {
        rigid: &rigid,
        total: &total,
    };
    let with = segment_residual_flow(&flow, &depth, &intrinsics(), Some(&errors), &config).unwrap();
    let labelled: Vec<bool> = with.labels.iter().map(|&l| l > 0).collect();
    assert_eq!(labelled, object, "the object alone");
    // The default box of 5 × 5 blurs g across the outline by 2 px either way (the object's
    // corners see more ring than object): the region is still the object to IoU ≥ 0.9.
    let boxed = segment_residual_flow(
        &flow,
        &depth,
        &intrinsics(),
        Some(&errors),
        &SegmentConfig::default(),
    )
    .unwrap();
    let ids: Vec<u32> = object.iter().map(|&o| u32::from(o)).collect();
    let pr = precision_recall(&boxed.labels, &ids, w, h, None, 0.5).unwrap();
    assert_eq!(pr.instance.matched, 1, "{pr:?}");
    assert!(pr.instance.mean_matched_iou.unwrap() >= 0.9, "{pr:?}");
}

/// Step 3's growth: a 20×20 object at 10 m whose residual is 3 px in its central 10×10 and
/// fades to 0.3 px at its outline (between the weak 0.2 px and the strong 0.5 px), on a
/// background at 25 m where the residual also spills at 0.3 px. Without growth the region is
/// the core; with it, exactly the object (the background is outside the depth band).
#[test]
fn hysteresis_grows_a_faded_residual_to_the_objects_outline() {
    let ObjectScene {
        w,
        h,
        u,
        v,
        depth,
        object,
        ..
    } = ObjectScene::new(6, 25.0, |_, y, x| {
        let core = (15..25).contains(&y) && (25..35).contains(&x);
        if core { 3.0 } else { 0.3 }
    });
    let flow = FlowView::dense(w, h, &u, &v);
    let off = SegmentConfig {
        grow_min_flow_px: 0.0,
        ..SegmentConfig::default()
    };
    let core = segment_residual_flow(&flow, &depth, &intrinsics(), None, &off).unwrap();
    assert_eq!(core.instances.len(), 1);
    assert_eq!(core.instances[0].pixels, 100, "the core alone");
    let grown = segment_residual_flow(
        &flow,
        &depth,
        &intrinsics(),
        None,
        &SegmentConfig::default(),
    )
    .unwrap();
    let labelled: Vec<bool> = grown.labels.iter().map(|&l| l > 0).collect();
    assert_eq!(labelled, object, "the whole object, not the background");
}
