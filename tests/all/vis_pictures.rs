//! Pictures: the flow colour wheel, colour maps, KITTI error colours, panels and the line plot
//! render what they claim. Set `RESFLOW_LOOK_DIR=/some/dir` to also save a synthetic frame
//! (416×128) with its flow, disparity and instance pictures there.

use std::path::Path;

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
    if let Some(look) = std::env::var_os("RESFLOW_LOOK_DIR") {
        std::fs::copy(&p, Path::new(&look).join("line_plot.png")).unwrap();
    }
    assert_eq!((img.width, img.height), (640, 400));
    let rgb = img.to_rgb8();
    let has = |c: [u8; 3]| {
        rgb.chunks(3)
            .any(|p| (0..3).all(|k| (p[k] as i32 - c[k] as i32).abs() <= 2))
    };
    // both series' colours (tab10 blue and orange) and the axes' and labels' black
    assert!(has([31, 119, 180]) && has([255, 127, 14]) && has([0, 0, 0]));
    // the axis titles and tick labels leave ink in the left margin, the plot area stays
    // mostly white
    let dark_in = |x0: usize, x1: usize| {
        (0..img.height)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .filter(|&(x, y)| img.pixel(x, y).iter().sum::<f32>() < 1.8)
            .count()
    };
    assert!(dark_in(0, 40) > 10, "no y-axis title");
    assert!(dark_in(40, 64) > 40, "no tick labels");
    let white = (0..img.pixels())
        .filter(|&i| rgb[3 * i..3 * i + 3].iter().all(|&v| v > 240))
        .count();
    assert!(white > img.pixels() / 2, "{white} white pixels");
    // a log scale, options, and a series with NaN and non-positive values render too
    let opts = PlotOptions {
        log_y: true,
        title: Some("loss".into()),
        ..PlotOptions::default()
    };
    let mut c = a.clone();
    c.push((50.0, f64::NAN));
    c.push((51.0, 0.0));
    vis::line_plot_with(&[("train", c)], dir.path().join("log.png"), &opts).unwrap();
    assert!(dir.path().join("log.png").exists());
}

/// The curves of a run are drawn from its metrics log: one figure per phase (loss, then the
/// validation per epoch) and one for the run. With `RESFLOW_LOOK_RUN=RUN` the test draws that
/// run's log instead, and with `RESFLOW_LOOK_DIR` it keeps the pictures there.
#[test]
fn training_curves_are_drawn_from_the_metrics_log() {
    use resflow::train::curves::{phase_panels, read_curves, write_curves};
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path();
    match std::env::var_os("RESFLOW_LOOK_RUN") {
        Some(r) => {
            std::fs::copy(
                Path::new(&r).join("metrics.jsonl"),
                run.join("metrics.jsonl"),
            )
            .unwrap();
        }
        None => {
            let mut log = String::new();
            for phase in 0..3u32 {
                for step in 1..=120u32 {
                    let loss = (5.0 - phase as f64) / step as f64 + 0.01;
                    log += &format!(
                        "{{\"phase\":{phase},\"epoch\":0,\"step\":{step},\"loss\":{loss},\"seconds\":1.0}}\n"
                    );
                    if step % 40 == 0 {
                        let v = if phase == 0 {
                            format!("{{\"disp_epe\":{}}}", 1.0 / step as f64)
                        } else {
                            format!(
                                "{{\"epe\":{},\"epe_rigid\":0.7,\"pose_t_err\":0.05}}",
                                1.0 / step as f64
                            )
                        };
                        log += &format!(
                            "{{\"phase\":{phase},\"epoch\":0,\"step\":{step},\"validation\":{v}}}\n"
                        );
                    }
                }
            }
            log += "{\"phase\":2,\"step\":"; // cut short by a crash
            std::fs::write(run.join("metrics.jsonl"), log).unwrap();
        }
    }
    let curves = read_curves(run).unwrap();
    if std::env::var_os("RESFLOW_LOOK_RUN").is_none() {
        assert_eq!(curves.len(), 3);
        assert_eq!(curves[&2].loss.len(), 120);
        assert_eq!(curves[&0].val_disp_epe.len(), 3);
        assert_eq!(curves[&1].val_epe.len(), 3);
        // stereo: loss and validation; phase 1: loss, flow EPE, camera motion
        assert_eq!(phase_panels(0, &curves[&0]).len(), 2);
        assert_eq!(phase_panels(1, &curves[&1]).len(), 3);
        assert!(curves[&1].val_fl_fg.is_empty());
    }
    for phase in curves.keys().copied() {
        write_curves(run, phase).unwrap();
        let dir = resflow::train::phases::phase_dir(run, phase);
        let img = ImageF32::load_png(dir.join("loss_curve.png")).unwrap();
        assert_eq!(img.width, 720);
        if let Some(look) = std::env::var_os("RESFLOW_LOOK_DIR") {
            std::fs::copy(
                dir.join("loss_curve.png"),
                Path::new(&look).join(format!("curve_phase{phase}.png")),
            )
            .unwrap();
        }
    }
    let img = ImageF32::load_png(run.join("curves.png")).unwrap();
    assert_eq!((img.width, img.height), (900, 640));
    if let Some(look) = std::env::var_os("RESFLOW_LOOK_DIR") {
        std::fs::copy(run.join("curves.png"), Path::new(&look).join("curves.png")).unwrap();
    }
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
