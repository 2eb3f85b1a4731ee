//! Disparity EPE / D1 on hand-made maps with known answers.

use resflow::eval::disparity::{disparity_errors, resize_disparity};
use resflow::eval::{
    DispAccumulator, DispEvalConfig, DispView, EvalError, OutlierRule, ResizeMode,
};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// d_gt = 40, d = 42: EPE 2 < 3 px → D1 = 0. d = 44 (error 4 > 3 and > 0.05·40 = 2) → D1 = 100%.
/// d_gt = 100, d = 104: error 4 > 3 but < 0.05·100 = 5 → not an outlier.
#[test]
fn constant_errors_and_the_five_percent_rule() {
    let rule = OutlierRule::default();
    let run = |pred: f32, gt: f32| {
        let (p, g) = (vec![pred; 6], vec![gt; 6]);
        disparity_errors(
            &DispView::dense(3, 2, &p),
            &DispView::dense(3, 2, &g),
            None,
            &rule,
        )
        .unwrap()
    };
    let e = run(42.0, 40.0);
    assert!(close(e.all.epe().unwrap(), 2.0, 1e-9));
    assert_eq!(e.all.outliers, 0);
    let e = run(44.0, 40.0);
    assert!(close(e.all.epe().unwrap(), 4.0, 1e-9));
    assert_eq!(e.all.outliers, 6);
    let e = run(104.0, 100.0);
    assert_eq!(e.all.outliers, 0);
}

/// Image A (3×2, all valid, d_gt = 20): errors [10, 0, 0, 0, 0, 0] → EPE 10/6, D1 1/6.
/// Image B (2×1, pixel 1 invalid): error 6 on pixel 0 → EPE 6, D1 1/1.
/// Pooled: EPE 16/7, D1 2/7 = 28.571%. Per image: EPE (10/6 + 6)/2 = 3.8333, D1 (16.667 + 100)/2
/// = 58.333%.
/// Object map on A: pixel 0 in object 3 → fg 1 pixel EPE 10 D1 100%, bg 5 pixels EPE 0.
#[test]
fn pooled_per_image_and_split() {
    let mut acc = DispAccumulator::new("disp occ 0", DispEvalConfig::default());
    let (ga, mut pa) = (vec![20.0f32; 6], vec![20.0f32; 6]);
    pa[0] = 30.0;
    let mut obj = vec![0u32; 6];
    obj[0] = 3;
    let e = acc
        .add(
            &DispView::dense(3, 2, &pa),
            &DispView::dense(3, 2, &ga),
            Some(&obj),
        )
        .unwrap();
    assert_eq!(e.foreground.unwrap().outliers, 1);
    let (gb, pb, vb) = ([20.0f32, 0.0], [26.0f32, 99.0], [true, false]);
    let gt_b = DispView {
        valid: Some(&vb),
        ..DispView::dense(2, 1, &gb)
    };
    acc.add(&DispView::dense(2, 1, &pb), &gt_b, None).unwrap();

    let m = acc.metrics();
    assert_eq!(m.metric, "D1");
    let all = m.all.unwrap();
    assert_eq!(all.pixels, 7);
    assert!(close(all.kitti_pooled.epe, 16.0 / 7.0, 1e-9));
    assert!(close(all.kitti_pooled.outlier_percent, 200.0 / 7.0, 1e-9));
    assert!(close(
        all.per_image_mean.epe,
        (10.0 / 6.0 + 6.0) / 2.0,
        1e-9
    ));
    assert!(close(
        all.per_image_mean.outlier_percent,
        (100.0 / 6.0 + 100.0) / 2.0,
        1e-9
    ));
    // Only image A had an object map.
    assert_eq!(m.images_with_object_map, 1);
    let (bg, fg) = (m.background.unwrap(), m.foreground.unwrap());
    assert_eq!((fg.pixels, bg.pixels), (1, 5));
    assert!(close(fg.kitti_pooled.epe, 10.0, 1e-9));
    assert_eq!(fg.kitti_pooled.outlier_percent, 100.0);
    assert_eq!(bg.kitti_pooled.epe, 0.0);
    assert!(m.to_string().contains("D1 [%]"));
}

/// A 2×1 disparity [10, 10] resized to 4×1 is 10·4/2 = 20 everywhere.
#[test]
fn resize_scales_disparity_by_the_width_ratio() {
    let d = [10.0f32, 10.0];
    let r = resize_disparity(&DispView::dense(2, 1, &d), 4, 1, ResizeMode::HalfPixel).unwrap();
    assert_eq!(r.disp, vec![20.0; 4]);
}

#[test]
fn bad_disparity_inputs_are_typed_errors() {
    let ok = vec![1.0f32; 4];
    let mut inf = ok.clone();
    inf[2] = f32::INFINITY;
    let rule = OutlierRule::default();
    let gt = DispView::dense(2, 2, &ok);
    let r = disparity_errors(&DispView::dense(2, 2, &inf), &gt, None, &rule);
    assert_eq!(
        r.unwrap_err(),
        EvalError::NonFinite {
            what: "predicted disparity",
            index: 2
        }
    );
    let r = disparity_errors(&DispView::dense(2, 2, &ok[..3]), &gt, None, &rule);
    assert!(
        matches!(
            r,
            Err(EvalError::SizeMismatch {
                expected: 4,
                got: 3,
                ..
            })
        ),
        "{r:?}"
    );
    let r = disparity_errors(&DispView::dense(4, 1, &ok), &gt, None, &rule);
    assert!(matches!(r, Err(EvalError::SizeMismatch { .. })), "{r:?}");
    let r = disparity_errors(&gt, &DispView::dense(0, 0, &[]), None, &rule);
    assert!(matches!(r, Err(EvalError::Empty { .. })), "{r:?}");
    // NaN in the ground truth is fine where it is invalid, an error where it is valid.
    let valid = [true, true, false, true];
    let gt_nan_invalid = DispView {
        valid: Some(&valid),
        ..DispView::dense(2, 2, &inf)
    };
    assert!(disparity_errors(&gt, &gt_nan_invalid, None, &rule).is_ok());
    let r = disparity_errors(&gt, &DispView::dense(2, 2, &inf), None, &rule);
    assert!(
        matches!(r, Err(EvalError::NonFinite { index: 2, .. })),
        "{r:?}"
    );
}
