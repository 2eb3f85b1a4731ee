//! Optical-flow EPE / Fl on hand-made fields with known answers.

use resflow::eval::flow::{flow_errors, resize_flow};
use resflow::eval::{
    EvalError, FlowAccumulator, FlowEvalConfig, FlowView, ImageErrors, OutlierRule, ResizeMode,
};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// [`flow_errors`] of the dense prediction `[u, v]` against the dense ground truth, both
/// `w × h`.
fn dense_errors(
    (w, h): (usize, usize),
    [up, vp]: [&[f32]; 2],
    [ug, vg]: [&[f32]; 2],
    obj_map: Option<&[u32]>,
    rule: &OutlierRule,
) -> ImageErrors {
    flow_errors(
        &FlowView::dense(w, h, up, vp),
        &FlowView::dense(w, h, ug, vg),
        obj_map,
        rule,
    )
    .unwrap()
}

/// GT u = 10, v = 0 everywhere; prediction off by (3, 4): EPE = 5 at every pixel.
/// 5 > 3 px and 5 > 0.05·10 = 0.5 → every pixel is an Fl outlier.
#[test]
fn constant_error_field_gives_that_epe_and_all_outliers() {
    let (w, h) = (4, 3);
    let ug = vec![10.0f32; w * h];
    let vg = vec![0.0f32; w * h];
    let up = vec![13.0f32; w * h];
    let vp = vec![4.0f32; w * h];
    let e = dense_errors(
        (w, h),
        [&up, &vp],
        [&ug, &vg],
        None,
        &OutlierRule::default(),
    );
    assert_eq!(e.all.pixels, 12);
    assert!(close(e.all.epe().unwrap(), 5.0, 1e-6));
    assert_eq!(e.all.outliers, 12);
    assert!(e.background.is_none() && e.foreground.is_none());
}

/// EPE 2 (< 3 px) → no outlier; EPE 5 against |GT| = 200 (5 < 0.05·200 = 10) → no outlier
/// either: both conditions of the rule are needed.
#[test]
fn fl_needs_both_thresholds() {
    let (w, h) = (3, 2);
    let ug = vec![10.0f32; w * h];
    let vg = vec![0.0f32; w * h];
    let up = vec![11.2f32; w * h]; // error (1.2, 1.6) → 2
    let vp = vec![1.6f32; w * h];
    let rule = OutlierRule::default();
    let e = dense_errors((w, h), [&up, &vp], [&ug, &vg], None, &rule);
    assert!(close(e.all.epe().unwrap(), 2.0, 1e-5));
    assert_eq!(e.all.outliers, 0);

    let ug = vec![200.0f32; w * h];
    let up = vec![203.0f32; w * h]; // error (3, 4) → 5
    let vp = vec![4.0f32; w * h];
    let e = dense_errors((w, h), [&up, &vp], [&ug, &vg], None, &rule);
    assert!(close(e.all.epe().unwrap(), 5.0, 1e-5));
    assert_eq!(e.all.outliers, 0);
}

/// Image A (4×3): 10 valid pixels, 2 with error 10 (outliers), 8 exact; 2 invalid pixels
/// carry huge errors and NaN ground truth that must be ignored.
/// → EPE_A = 20/10 = 2, Fl_A = 2/10.
/// Image B (2×2): 2 valid pixels, errors 4 (outlier: 4 > 3, 4 > 0.05) and 2 (not).
/// → EPE_B = 6/2 = 3, Fl_B = 1/2.
/// Pooled (KITTI): EPE = 26/12 = 2.1667, Fl = 3/12 = 25%.
/// Per image (GeoNet): EPE = (2 + 3)/2 = 2.5, Fl = (20% + 50%)/2 = 35%.
struct Image {
    w: usize,
    h: usize,
    up: Vec<f32>,
    vp: Vec<f32>,
    ug: Vec<f32>,
    vg: Vec<f32>,
    valid: Vec<bool>,
}

impl Image {
    fn pred(&self) -> FlowView<'_> {
        FlowView::dense(self.w, self.h, &self.up, &self.vp)
    }

    fn gt(&self) -> FlowView<'_> {
        FlowView {
            width: self.w,
            height: self.h,
            u: &self.ug,
            v: &self.vg,
            valid: Some(&self.valid),
        }
    }
}

fn two_images() -> [Image; 2] {
    // A
    let (w, h) = (4, 3);
    let mut ug = vec![1.0f32; w * h];
    let mut up = ug.clone();
    let mut valid = vec![true; w * h];
    up[0] += 10.0;
    up[5] += 10.0;
    valid[10] = false;
    valid[11] = false;
    up[10] = 1000.0;
    ug[11] = f32::NAN;
    let a = Image {
        w,
        h,
        up,
        vp: vec![0.0; w * h],
        ug,
        vg: vec![0.0; w * h],
        valid,
    };
    // B
    let b = Image {
        w: 2,
        h: 2,
        up: vec![5.0, 1.0, 500.0, 500.0],
        vp: vec![0.0, 2.0, 0.0, 0.0],
        ug: vec![1.0; 4],
        vg: vec![0.0; 4],
        valid: vec![true, true, false, false],
    };
    [a, b]
}

#[test]
fn pooled_and_per_image_means_differ_as_computed_by_hand() {
    let mut acc = FlowAccumulator::new("flow noc", FlowEvalConfig::default());
    let imgs = two_images();
    for img in &imgs {
        acc.add(&img.pred(), &img.gt(), None).unwrap();
    }
    let m = acc.metrics();
    assert_eq!(m.images, 2);
    let all = m.all.unwrap();
    assert_eq!(all.pixels, 12);
    assert_eq!(all.images, 2);
    assert!(close(all.kitti_pooled.epe, 26.0 / 12.0, 1e-9));
    assert!(close(all.kitti_pooled.outlier_percent, 25.0, 1e-9));
    assert!(close(all.per_image_mean.epe, 2.5, 1e-9));
    assert!(close(all.per_image_mean.outlier_percent, 35.0, 1e-9));
    assert!(m.background.is_none() && m.foreground.is_none());

    let table = m.to_string();
    assert!(table.contains("flow noc") && table.contains("Fl [%]"));
    assert!(table.contains("KITTI devkit") && table.contains("GeoNet"));
    assert!(table.contains("25.000") && table.contains("35.000"));
    let json = serde_json::to_value(&m).unwrap();
    assert_eq!(json["all"]["kitti_pooled"]["outlier_percent"], 25.0);
    assert_eq!(json["metric"], "Fl");
}

/// Image A of [`two_images`] with an object map: object 1 on the two outlier pixels
/// (0 and 5), object 2 on pixels 1, 2, 3 and on the invalid pixel 10.
/// Foreground: 5 valid pixels, 2 outliers, EPE 20/5 = 4, Fl 40%.
/// Background: 5 valid pixels, no error.
#[test]
fn background_foreground_split() {
    let [a, _] = two_images();
    let mut obj = vec![0u32; a.w * a.h];
    obj[0] = 1;
    obj[5] = 1;
    for i in [1, 2, 3, 10] {
        obj[i] = 2;
    }
    let mut acc = FlowAccumulator::new("flow occ", FlowEvalConfig::default());
    let e = acc.add(&a.pred(), &a.gt(), Some(&obj)).unwrap();
    let (bg, fg) = (e.background.unwrap(), e.foreground.unwrap());
    assert_eq!((fg.pixels, fg.outliers), (5, 2));
    assert!(close(fg.epe().unwrap(), 4.0, 1e-9));
    assert_eq!((bg.pixels, bg.outliers), (5, 0));
    assert_eq!(bg.epe().unwrap(), 0.0);
    let m = acc.metrics();
    assert_eq!(m.images_with_object_map, 1);
    assert!(close(
        m.foreground.unwrap().kitti_pooled.outlier_percent,
        40.0,
        1e-9
    ));
    assert_eq!(m.background.unwrap().kitti_pooled.outlier_percent, 0.0);
}

/// Resizing a 2×1 ramp u = [0, 10] to width 4 (height 1 → 2):
/// half-pixel sample positions x = (x' + 0.5)/2 − 0.5 = −0.25→0, 0.25, 0.75, 1.25→1 give
/// [0, 2.5, 7.5, 10], then ×W_gt/W = 2 → [0, 5, 15, 20];
/// align-corners positions x'/3 give [0, 10/3, 20/3, 10] ×2. v = 1 is scaled by H_gt/H = 2.
#[test]
fn resize_scales_flow_to_ground_truth_pixels() {
    let (u, v) = ([0.0f32, 10.0], [1.0f32, 1.0]);
    let pred = FlowView::dense(2, 1, &u, &v);
    let half = resize_flow(&pred, 4, 2, ResizeMode::HalfPixel).unwrap();
    let expect = [0.0, 5.0, 15.0, 20.0];
    for (row, chunk) in half.u.chunks(4).enumerate() {
        for (a, b) in chunk.iter().zip(expect) {
            assert!(close(f64::from(*a), b, 1e-5), "row {row}: {chunk:?}");
        }
    }
    assert!(half.v.iter().all(|&x| close(f64::from(x), 2.0, 1e-6)));
    let corners = resize_flow(&pred, 4, 2, ResizeMode::AlignCorners).unwrap();
    let expect = [0.0, 20.0 / 3.0, 40.0 / 3.0, 20.0];
    for (a, b) in corners.u[..4].iter().zip(expect) {
        assert!(close(f64::from(*a), b, 1e-5), "{:?}", corners.u);
    }
}

/// A prediction at half resolution with constant (1, 0.5) is a GT-size flow of (2, 1): against
/// GT (2, 1) the accumulator must report EPE 0.
#[test]
fn accumulator_resizes_predictions_of_another_size() {
    let (up, vp) = (vec![1.0f32; 6], vec![0.5f32; 6]);
    let (ug, vg) = (vec![2.0f32; 24], vec![1.0f32; 24]);
    let mut acc = FlowAccumulator::new("resized", FlowEvalConfig::default());
    let e = acc
        .add(
            &FlowView::dense(3, 2, &up, &vp),
            &FlowView::dense(6, 4, &ug, &vg),
            None,
        )
        .unwrap();
    assert_eq!(e.all.pixels, 24);
    assert!(e.all.epe().unwrap() < 1e-6);
}

#[test]
fn bad_inputs_are_typed_errors_and_leave_the_accumulator_untouched() {
    let ok = vec![0.0f32; 6];
    let short = vec![0.0f32; 5];
    let mut nan = vec![0.0f32; 6];
    nan[4] = f32::NAN;
    let gt = FlowView::dense(3, 2, &ok, &ok);
    let mut acc = FlowAccumulator::new("errors", FlowEvalConfig::default());

    let r = acc.add(&FlowView::dense(3, 2, &short, &ok), &gt, None);
    assert_eq!(
        r.unwrap_err(),
        EvalError::SizeMismatch {
            what: "predicted flow",
            expected: 6,
            got: 5
        }
    );
    let r = acc.add(&FlowView::dense(3, 2, &ok, &nan), &gt, None);
    assert_eq!(
        r.unwrap_err(),
        EvalError::NonFinite {
            what: "predicted flow",
            index: 4
        }
    );
    let r = acc.add(&FlowView::dense(0, 2, &[], &[]), &gt, None);
    assert!(matches!(r, Err(EvalError::Empty { .. })), "{r:?}");
    let r = acc.add(
        &FlowView::dense(3, 2, &ok, &ok),
        &FlowView::dense(3, 0, &[], &[]),
        None,
    );
    assert!(matches!(r, Err(EvalError::Empty { .. })), "{r:?}");
    let holes = [true, true, false, true, true, true];
    let pred = FlowView {
        valid: Some(&holes),
        ..FlowView::dense(3, 2, &ok, &ok)
    };
    assert!(matches!(
        acc.add(&pred, &gt, None),
        Err(EvalError::Invalid { .. })
    ));
    let r = acc.add(&FlowView::dense(3, 2, &ok, &ok), &gt, Some(&[0, 1]));
    assert!(
        matches!(
            r,
            Err(EvalError::SizeMismatch {
                what: "object map",
                ..
            })
        ),
        "{r:?}"
    );
    // Prediction of another size with a NaN: caught before resizing.
    let r = acc.add(&FlowView::dense(2, 3, &ok, &nan), &gt, None);
    assert!(matches!(r, Err(EvalError::NonFinite { .. })), "{r:?}");
    let bad_rule = OutlierRule {
        abs_px: -1.0,
        rel: 0.05,
    };
    let r = flow_errors(&gt, &gt, None, &bad_rule);
    assert!(matches!(r, Err(EvalError::Invalid { .. })), "{r:?}");

    assert_eq!(acc.images(), 0);
    assert!(acc.metrics().all.is_none());
    assert!(acc.to_string().contains('-'));
}

/// The near-object region: background pixels within `NEAR_OBJECT_PX` (Chebyshev) of an
/// object pixel, clipped at the image border, never the object itself.
#[test]
fn near_object_mask_is_the_chebyshev_ring_around_objects() {
    use resflow::eval::{NEAR_OBJECT_PX, near_object_mask};
    let r = NEAR_OBJECT_PX as i64;
    let (w, h) = (15usize, 12usize);
    let mut obj = vec![0u32; w * h];
    obj[5 * w + 7] = 3; // an interior object pixel
    obj[11 * w] = 1; // one in the bottom-left corner
    let mask = near_object_mask(&obj, w);
    for y in 0..h as i64 {
        for x in 0..w as i64 {
            let i = (y as usize) * w + x as usize;
            let cheb = |(ox, oy): (i64, i64)| (x - ox).abs().max((y - oy).abs());
            let expect = obj[i] == 0 && (cheb((7, 5)) <= r || cheb((0, 11)) <= r);
            assert_eq!(mask[i], expect, "pixel ({x}, {y})");
        }
    }
    assert!(near_object_mask(&[0; 6], 3).iter().all(|&m| !m));
}

/// The flow table's near-object row counts exactly the background pixels of the mask, and
/// their outliers, as a subset of the background row.
#[test]
fn near_object_row_is_the_masked_part_of_the_background() {
    use resflow::eval::near_object_mask;
    let (w, h) = (20usize, 10usize);
    let mut obj = vec![0u32; w * h];
    for y in 3..6 {
        for x in 8..11 {
            obj[y * w + x] = 1;
        }
    }
    let near = near_object_mask(&obj, w);
    let ug = vec![10.0f32; w * h];
    let vg = vec![0.0f32; w * h];
    // outliers exactly on the even columns
    let up: Vec<f32> = (0..w * h)
        .map(|i| if i % 2 == 0 { 20.0 } else { 10.0 })
        .collect();
    let e = dense_errors(
        (w, h),
        [&up, &vg],
        [&ug, &vg],
        Some(&obj),
        &OutlierRule::default(),
    );
    let n = e.near_objects.unwrap();
    let expect_px = near.iter().filter(|&&m| m).count() as u64;
    let expect_out = (0..w * h).filter(|&i| near[i] && i % 2 == 0).count() as u64;
    assert_eq!((n.pixels, n.outliers), (expect_px, expect_out));
    assert!(n.pixels > 0 && n.pixels < e.background.unwrap().pixels);
    let mut acc = FlowAccumulator::new("flow", FlowEvalConfig::default());
    acc.add(
        &FlowView::dense(w, h, &up, &vg),
        &FlowView::dense(w, h, &ug, &vg),
        Some(&obj),
    )
    .unwrap();
    let m = acc.metrics();
    let row = m.near_objects.unwrap();
    assert_eq!(row.pixels, expect_px);
    assert!(close(
        row.kitti_pooled.outlier_percent,
        100.0 * expect_out as f64 / expect_px as f64,
        1e-9
    ));
    assert!(m.to_string().contains("near-object"));
}
