//! Pictures: the flow colour wheel, colour maps, KITTI error colours, panels and the line plot
//! render what they claim. Set `RESFLOW_LOOK_DIR=/some/dir` to also save a synthetic frame
//! (416×128) with its flow, disparity and instance pictures there.

use resflow::data::kitti::FlowMap;
use resflow::data::synth::{SynthConfig, render_pair};
use resflow::data::{DispMap, ImageF32};
use resflow::vis::{self, Colormap, PlotOptions};

fn luma(c: [f32; 3]) -> f32 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

#[test]
fn flow_picture_follows_the_middlebury_wheel() {
    // (u, v) per pixel: zero, right, left, down, up, half-right, invalid.
    let uv = [
        (0.0, 0.0),
        (2.0, 0.0),
        (-2.0, 0.0),
        (0.0, 2.0),
        (0.0, -2.0),
        (1.0, 0.0),
        (9.0, 9.0),
    ];
    let mut f = FlowMap::new(uv.len(), 1);
    for (i, &(u, v)) in uv.iter().enumerate() {
        f.u[i] = u;
        f.v[i] = v;
        f.valid[i] = i < 6;
    }
    let img = vis::flow_to_image(&f, None);
    let px = |i: usize| img.pixel(i, 0);
    assert_eq!(px(0), [1.0, 1.0, 1.0], "zero flow is white");
    let right = px(1);
    assert!(
        right[0] > 0.99 && right[1] < 0.01 && right[2] < 0.2,
        "right is red: {right:?}"
    );
    let left = px(2);
    assert!(
        left[0] < 0.01 && left[1] > 0.8 && left[2] > 0.99,
        "left is cyan-blue: {left:?}"
    );
    let down = px(3);
    assert!(
        down[0] > 0.99 && down[1] > 0.7 && down[2] < 0.01,
        "down is yellow-orange: {down:?}"
    );
    let up = px(4);
    assert!(up[2] > 0.99 && up[1] < 0.01, "up is blue-violet: {up:?}");
    // Half the maximum: the same hue, half-way to white.
    let half = px(5);
    assert!(
        (half[0] - 1.0).abs() < 1e-6 && (half[1] - 0.5).abs() < 0.01,
        "{half:?}"
    );
    assert_eq!(px(6), [0.0; 3], "invalid is black");
    // A given maximum smaller than the flow darkens it (out of range).
    let dark = vis::flow_to_image(&f, Some(1.0)).pixel(1, 0);
    assert!(dark[0] <= 0.75 + 1e-6);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("flow.png");
    vis::save_flow_png(&p, &f, None).unwrap();
    let back = ImageF32::load_png(&p).unwrap();
    assert_eq!((back.width, back.height), (7, 1));
    assert_eq!(back.to_rgb8(), img.to_rgb8());
}

#[test]
fn colour_maps_are_monotonic_in_brightness() {
    for map in [Colormap::Magma, Colormap::Turbo] {
        let l: Vec<f32> = (0..=10).map(|k| luma(map.map(k as f32 / 20.0))).collect();
        assert!(l.windows(2).all(|w| w[1] > w[0]), "{map:?}: {l:?}");
    }
    let mut d = DispMap::new(4, 1);
    d.disp = vec![0.0, 1.0, 2.0, 4.0];
    d.valid = vec![false, true, true, true];
    let img = vis::disparity_to_image(&d, None);
    assert_eq!(img.pixel(0, 0), [0.0; 3]);
    assert!(
        luma(img.pixel(1, 0)) < luma(img.pixel(2, 0))
            && luma(img.pixel(2, 0)) < luma(img.pixel(3, 0))
    );
}

#[test]
fn kitti_error_colours() {
    let mut gt = FlowMap::new(3, 1);
    gt.u = vec![10.0, 10.0, 10.0];
    gt.valid = vec![true, true, false];
    let mut pred = gt.clone();
    pred.u[1] = 70.0; // EPE 60: min(60/3, 60/(0.05·10)) = 20 ≥ 16, the last bin
    let img = vis::flow_error_image(&pred, &gt);
    let c = |i: usize| img.to_rgb8()[3 * i..3 * i + 3].to_vec();
    assert_eq!(c(0), vec![49, 54, 149]);
    assert_eq!(c(1), vec![165, 0, 38]);
    assert_eq!(c(2), vec![0, 0, 0]);
}

#[test]
fn line_plot_draws_axes_and_series() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("loss.png");
    let a: Vec<(f64, f64)> = (0..50)
        .map(|k| (k as f64, 1.0 / (1.0 + k as f64)))
        .collect();
    let b: Vec<(f64, f64)> = (0..50)
        .map(|k| (k as f64, 0.5 + 0.001 * k as f64))
        .collect();
    vis::line_plot(&[("train", a.clone()), ("val", b.clone())], &p).unwrap();
    let img = ImageF32::load_png(&p).unwrap();
    assert_eq!((img.width, img.height), (640, 400));
    // The y axis: a black column at x = 64 from the top margin to the x axis (y = 360).
    assert!((40..350).all(|y| img.pixel(64, y) == [0.0; 3]));
    assert!((70..620).all(|x| img.pixel(x, 360) == [0.0; 3]));
    // Both series' colours appear (tab10 blue and orange).
    let rgb = img.to_rgb8();
    let has = |c: [u8; 3]| {
        rgb.chunks(3)
            .any(|p| (0..3).all(|k| (p[k] as i32 - c[k] as i32).abs() <= 2))
    };
    assert!(has([31, 119, 180]) && has([255, 127, 14]));
    // Log scale and options render too, and a series with NaN does not break it.
    let opts = PlotOptions {
        log_y: true,
        title: Some("LOSS".into()),
        ..PlotOptions::default()
    };
    let mut c = a.clone();
    c.push((50.0, f64::NAN));
    vis::line_plot_with(&[("train", c)], dir.path().join("log.png"), &opts).unwrap();
}

#[test]
fn panels_and_synthetic_pictures() {
    let look = std::env::var_os("RESFLOW_LOOK_DIR");
    let (w, h) = if look.is_some() { (416, 128) } else { (96, 32) };
    let cfg = SynthConfig {
        width: w,
        height: h,
        ..SynthConfig::default()
    };
    let p = render_pair(&cfg, 0).unwrap();
    let flow = vis::flow_to_image(p.flow_noc(), None);
    let disp = vis::disparity_to_image(&p.left[0].disp_occ, None);
    let moving: Vec<bool> = p.obj_map().ids.iter().map(|&i| i > 0).collect();
    let obj = vis::overlay_mask(p.left_t(), &moving, [1.0, 0.1, 0.1], 0.6);
    let panel = vis::vstack(&[p.left_t(), p.left_t1(), &flow, &disp, &obj], 2);
    assert_eq!((panel.width, panel.height), (w, 5 * h + 8));
    // Valid flow pixels are coloured, invalid ones black.
    let f = p.flow_noc();
    for i in (0..w * h).step_by(7) {
        let (x, y) = (i % w, i / w);
        assert_eq!(
            flow.pixel(x, y) == [0.0; 3],
            !f.valid[i],
            "pixel ({x}, {y})"
        );
    }
    if let Some(dir) = look {
        let dir = std::path::Path::new(&dir);
        p.left_t()
            .save_png(dir.join("frame_000000_10.png"))
            .unwrap();
        p.left_t1()
            .save_png(dir.join("frame_000000_11.png"))
            .unwrap();
        flow.save_png(dir.join("flow_000000.png")).unwrap();
        disp.save_png(dir.join("disp_000000.png")).unwrap();
        obj.save_png(dir.join("moving_000000.png")).unwrap();
        panel.save_png(dir.join("panel_000000.png")).unwrap();
    }
}
