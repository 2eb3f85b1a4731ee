//! The training curves of a run, drawn from its `RUN/metrics.jsonl` ([`super::log`]):
//! - `RUN/phaseN/loss_curve.png` (`RUN/stereo/` for the stereo pre-training): the phase's
//!   training loss per step (and its running mean over 5 % of the steps) above, its
//!   validation per epoch below — EPE of the total and of the rigid flow (px) in phases 1–3,
//!   the disparity EPE (px) in the pre-training — then Fl (%) on the moving objects and on
//!   the static scene when the validation pairs have object maps, and the camera motion's
//!   error (m per frame) when they have the true motion;
//! - `RUN/curves.png`: every phase of the run side by side on one step axis (each phase's
//!   steps after the previous phase's), one colour per phase, the loss above and the
//!   validation EPE below.
//!
//! The loss axes are logarithmic when the values span more than a decade
//! ([`crate::vis::YScale::Auto`]). Both pictures are redrawn from the whole log, so a resumed
//! phase shows its earlier steps too.

use std::collections::BTreeMap;
use std::path::Path;

use crate::vis::{Panel, Series, YScale, save_panels};

/// What the log holds for one phase: `(step, loss)` per step and `(step, metrics)` per
/// validation, in log order.
#[derive(Clone, Debug, Default)]
pub struct PhaseCurves {
    /// Training loss per step.
    pub loss: Vec<(f64, f64)>,
    /// EPE of the validation flow (total from phase 2 on, rigid in phase 1), px.
    pub val_epe: Vec<(f64, f64)>,
    /// EPE of the validation rigid flow, px.
    pub val_epe_rigid: Vec<(f64, f64)>,
    /// Disparity EPE of the stereo pre-training's validation, px.
    pub val_disp_epe: Vec<(f64, f64)>,
    /// Camera-motion translation error of the validation, m per frame.
    pub val_pose_t: Vec<(f64, f64)>,
    /// Fl (%) of the validation flow on the moving objects (`obj_map`), when known.
    pub val_fl_fg: Vec<(f64, f64)>,
    /// Fl (%) of the validation flow on the static scene, when known.
    pub val_fl_bg: Vec<(f64, f64)>,
}

/// Reads `RUN/metrics.jsonl` into curves per phase (0 = stereo). Lines that are not JSON
/// objects of the log's two kinds are skipped (a log cut short by a crash ends mid-line).
pub fn read_curves(run: &Path) -> std::io::Result<BTreeMap<u8, PhaseCurves>> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl"))?;
    let mut out: BTreeMap<u8, PhaseCurves> = BTreeMap::new();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let (Some(phase), Some(step)) = (v["phase"].as_u64(), v["step"].as_f64()) else {
            continue;
        };
        let c = out.entry(phase as u8).or_default();
        if let Some(val) = v.get("validation") {
            let push = |dst: &mut Vec<(f64, f64)>, key: &str| {
                if let Some(x) = val[key].as_f64() {
                    dst.push((step, x));
                }
            };
            if phase == 0 {
                push(&mut c.val_disp_epe, "disp_epe");
            } else {
                push(&mut c.val_epe, "epe");
                push(&mut c.val_epe_rigid, "epe_rigid");
                push(&mut c.val_pose_t, "pose_t_err");
                push(&mut c.val_fl_fg, "fl_fg");
                push(&mut c.val_fl_bg, "fl_bg");
            }
        } else if let Some(l) = v["loss"].as_f64() {
            c.loss.push((step, l));
        }
    }
    Ok(out)
}

/// The running mean of `points`' y over a window of `window` points (centred at the end).
fn running_mean(points: &[(f64, f64)], window: usize) -> Vec<(f64, f64)> {
    let w = window.max(1);
    let mut sum = 0.0;
    let mut out = Vec::with_capacity(points.len());
    for (i, &(x, y)) in points.iter().enumerate() {
        sum += y;
        if i >= w {
            sum -= points[i - w].1;
        }
        out.push((x, sum / (i + 1).min(w) as f64));
    }
    out
}

fn phase_name(phase: u8) -> String {
    if phase == 0 {
        "stereo".into()
    } else {
        format!("phase {phase}")
    }
}

/// The panels of one phase's figure.
pub fn phase_panels(phase: u8, c: &PhaseCurves) -> Vec<Panel> {
    let mut loss = vec![Series::new("loss per step", c.loss.clone())];
    if c.loss.len() >= 40 {
        loss.push(Series::new(
            "running mean",
            running_mean(&c.loss, c.loss.len() / 20),
        ));
    }
    let mut panels = vec![Panel {
        title: Some(format!("{}: training loss", phase_name(phase))),
        x_label: "step".into(),
        y_label: "loss".into(),
        y_scale: YScale::Auto,
        series: loss,
    }];
    let val = if phase == 0 {
        vec![Series::new("disparity EPE", c.val_disp_epe.clone())]
    } else {
        let flow = if phase == 1 {
            "rigid flow EPE"
        } else {
            "total flow EPE"
        };
        let mut s = vec![Series::new(flow, c.val_epe.clone())];
        if phase >= 2 {
            s.push(Series::new("rigid flow EPE", c.val_epe_rigid.clone()));
        }
        s
    };
    if val.iter().any(|s| !s.points.is_empty()) {
        panels.push(Panel {
            title: Some("validation per epoch".into()),
            x_label: "step".into(),
            y_label: "EPE (px)".into(),
            y_scale: YScale::Linear,
            series: val,
        });
    }
    if !c.val_fl_fg.is_empty() || !c.val_fl_bg.is_empty() {
        panels.push(Panel {
            title: Some("validation: outliers by region".into()),
            x_label: "step".into(),
            y_label: "Fl (%)".into(),
            y_scale: YScale::Linear,
            series: vec![
                Series::new("moving objects", c.val_fl_fg.clone()),
                Series::new("static scene", c.val_fl_bg.clone()),
            ],
        });
    }
    if !c.val_pose_t.is_empty() {
        panels.push(Panel {
            title: Some("validation: camera motion".into()),
            x_label: "step".into(),
            y_label: "translation error (m/frame)".into(),
            y_scale: YScale::Linear,
            series: vec![Series::new("PoseNet (refined)", c.val_pose_t.clone())],
        });
    }
    panels
}

/// The panels of the run's figure: every phase on one step axis.
pub fn run_panels(curves: &BTreeMap<u8, PhaseCurves>) -> Vec<Panel> {
    let mut offset = 0.0;
    let (mut loss, mut val) = (Vec::new(), Vec::new());
    for (&phase, c) in curves {
        let shift = |p: &[(f64, f64)]| p.iter().map(|&(x, y)| (x + offset, y)).collect();
        // each phase's running mean over 2 % of its steps: the raw per-step losses of a
        // thousand steps are a band, not a line
        let smooth = running_mean(&c.loss, (c.loss.len() / 50).max(1));
        loss.push(Series::new(phase_name(phase), shift(&smooth)));
        let v = if phase == 0 {
            &c.val_disp_epe
        } else {
            &c.val_epe
        };
        let what = if phase == 0 { "disparity" } else { "flow" };
        val.push(Series::new(
            format!("{} ({what})", phase_name(phase)),
            shift(v),
        ));
        offset += c.loss.iter().map(|p| p.0).fold(0.0, f64::max);
    }
    vec![
        Panel {
            title: Some("training loss (running mean), phase after phase".into()),
            x_label: "step of the run".into(),
            y_label: "loss".into(),
            y_scale: YScale::Auto,
            series: loss,
        },
        Panel {
            title: Some("validation EPE per epoch".into()),
            x_label: "step of the run".into(),
            y_label: "EPE (px)".into(),
            y_scale: YScale::Linear,
            series: val,
        },
    ]
}

/// Redraws `RUN/<phase dir>/loss_curve.png` for `phase` and `RUN/curves.png` from the log.
/// Pictures are a convenience: a log that cannot be read leaves them as they were.
pub fn write_curves(run: &Path, phase: u8) -> crate::data::error::Result<()> {
    let Ok(curves) = read_curves(run) else {
        return Ok(());
    };
    if let Some(c) = curves.get(&phase) {
        let panels = phase_panels(phase, c);
        let dir = super::phases::phase_dir(run, phase);
        save_panels(&panels, 720, 300, dir.join("loss_curve.png"))?;
    }
    save_panels(&run_panels(&curves), 900, 320, run.join("curves.png"))
}
