//! `resflow demo`: the whole method on built-in synthetic data, within a time budget.
//!
//! 1. Generates a held-out KITTI-2015-layout evaluation set with exact ground truth; training
//!    pairs are rendered on the fly from the seed (no download).
//! 2. Pre-trains the stereo network on ground-truth disparity — or, if the budget is too small
//!    (under 4 minutes), uses ground-truth depth and says so on screen and in the report.
//! 3. Runs phases 1 → 2 → 3, each from the previous phase's best checkpoint, each within its
//!    share of the budget.
//! 4. Evaluates after each phase on the held-out pairs (EPE-noc, EPE-all, Fl-all, Fl-fg, pose
//!    error) and writes a report folder: `report.md`, `report.json`, pictures of flow,
//!    residual flow, mask and depth, and the loss curves.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;

use super::evaluate::{EvalReport, PairOutput, evaluate_kitti2015, flow_map};
use super::{PipelineError, Result};
use crate::data::ImageF32;
use crate::data::kitti::FlowMap;
use crate::data::synth::{SynthConfig, generate};
use crate::geometry::validity_mask;
use crate::train::config::TrainConfig;
use crate::train::phases::{Phase, RunOptions, run_phase};
use crate::train::runner::{
    DataSource, PhaseData, build_system, load_phase_checkpoint, load_previous,
};
use crate::vis;

/// Settings of the demo.
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// Report folder.
    pub out: PathBuf,
    /// Time budget in minutes.
    pub minutes: f64,
    /// Seed of data and training.
    pub seed: u64,
    /// Hide the progress (bars and messages on stderr). The caller prints the table.
    pub quiet: bool,
}

/// One row of the report table.
#[derive(Clone, Debug, Serialize)]
pub struct DemoRow {
    /// "stereo", "phase 1", …
    pub stage: String,
    /// Optimiser steps.
    pub steps: usize,
    /// Wall time of the training stage, seconds.
    pub train_seconds: f64,
    /// First and last tenth mean losses.
    pub loss_first: f64,
    /// See `loss_first`.
    pub loss_last: f64,
    /// Held-out evaluation after the stage (phases only).
    pub eval: Option<EvalReport>,
}

/// The demo's result.
#[derive(Clone, Debug, Serialize)]
pub struct DemoReport {
    /// Whether ground-truth depth replaced the stereo network.
    pub gt_depth: bool,
    /// One row per stage.
    pub rows: Vec<DemoRow>,
    /// The configuration used.
    pub config: String,
    /// Total seconds.
    pub seconds: f64,
    /// Where the report is.
    pub report: PathBuf,
}

fn pooled(m: &crate::eval::flow::FlowMetrics, fg: bool) -> (f64, f64) {
    let r = if fg {
        m.foreground.as_ref()
    } else {
        m.all.as_ref()
    };
    r.map(|r| (r.kitti_pooled.epe, r.kitti_pooled.outlier_percent))
        .unwrap_or((f64::NAN, f64::NAN))
}

/// The markdown table of the report.
pub fn report_table(rows: &[DemoRow]) -> String {
    let mut s = String::from(
        "| stage | steps | train s | loss first → last | EPE-noc | EPE-all | Fl-all % | Fl-fg % | rigid EPE-all | pose err (m, °) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let (cells, pose) = match &r.eval {
            Some(e) => {
                let (noc, _) = pooled(&e.flow_noc, false);
                let (all, fl) = pooled(&e.flow_occ, false);
                let (_, flfg) = pooled(&e.flow_occ, true);
                let (rig, _) = pooled(&e.rigid_occ, false);
                let pose = match (e.pose_translation_error_m, e.pose_rotation_error_deg) {
                    (Some(t), Some(rr)) => format!("{t:.4}, {rr:.3}"),
                    _ => "—".into(),
                };
                (
                    format!("{noc:.3} | {all:.3} | {fl:.2} | {flfg:.2} | {rig:.3}"),
                    pose,
                )
            }
            None => ("— | — | — | — | —".into(), "—".into()),
        };
        s += &format!(
            "| {} | {} | {:.0} | {:.4} → {:.4} | {} | {} |\n",
            r.stage, r.steps, r.train_seconds, r.loss_first, r.loss_last, cells, pose
        );
    }
    s
}

/// The ground-truth residual `F_gt − F^rig` of a pair (the oracle ResFlowNet should learn),
/// at the prediction's size, invalid where the ground truth is; `None` without ground truth
/// at that size.
fn gt_residual(
    ds: Option<&crate::data::kitti::SceneFlowDataset>,
    index: usize,
    rigid: &FlowMap,
) -> Option<FlowMap> {
    let gt = ds?.load_sample(index).ok()?.flow_occ?;
    if (gt.width, gt.height) != (rigid.width, rigid.height) {
        return None;
    }
    let mut r = gt.clone();
    for i in 0..r.u.len() {
        r.u[i] -= rigid.u[i];
        r.v[i] -= rigid.v[i];
    }
    Some(r)
}

/// Writes the pictures of `outs` into `dir` and returns the labelled panels' file names.
fn pictures(dir: &Path, data: &Path, outs: &[PairOutput], stage: &str) -> Result<Vec<String>> {
    let io = |e: &dyn std::fmt::Display| PipelineError::Failed(e.to_string());
    std::fs::create_dir_all(dir).map_err(|e| io(&e))?;
    let mut panels = Vec::new();
    let ds = crate::data::kitti::SceneFlowDataset::open(data).ok();
    for o in outs {
        let p = &o.prediction;
        let max_of = |f: &FlowMap| {
            f.u.iter()
                .zip(&f.v)
                .zip(&f.valid)
                .filter(|(_, ok)| **ok)
                .map(|((u, v), _)| (u * u + v * v).sqrt())
                .fold(0.0f32, f32::max)
        };
        // the rigid and the total flow on one colour scale, the learned and the true residual
        // on another (the larger of each two maxima)
        let total_map = flow_map(&p.total_flow, 0);
        let rigid_map = flow_map(&p.rigid_flow, 0);
        let fmax = max_of(&total_map).max(max_of(&rigid_map)).max(1.0);
        let total = vis::flow_color::flow_to_image(&total_map, Some(fmax));
        let rigid = vis::flow_color::flow_to_image(&rigid_map, Some(fmax));
        let res_map = flow_map(&p.residual_flow, 0);
        let gt_res = gt_residual(ds.as_ref(), o.index, &rigid_map);
        let rmax = gt_res
            .as_ref()
            .map_or(max_of(&res_map), |g| max_of(g).max(max_of(&res_map)))
            .max(1.0);
        let residual = vis::flow_color::flow_to_image(&res_map, Some(rmax));
        let gt_residual_img = gt_res
            .as_ref()
            .map(|g| vis::flow_color::flow_to_image(g, Some(rmax)));
        let [_, _, h, w] = p.depth_t.dims::<4>("pictures");
        let finite: Vec<f32> = p
            .depth_t
            .data()
            .iter()
            .copied()
            .filter(|z| z.is_finite() && *z > 0.0)
            .collect();
        let (zlo, zhi) = finite
            .iter()
            .fold((f32::INFINITY, 0.0f32), |(a, b), &z| (a.min(z), b.max(z)));
        let (zlo, zhi) = if zlo < zhi { (zlo, zhi) } else { (0.0, 1.0) };
        let depth = vis::colormap::colorize(
            p.depth_t.data(),
            &vec![true; w * h],
            w,
            h,
            vis::colormap::Colormap::Magma,
            Some((zlo, zhi)),
        );
        let mask = validity_mask(&p.total_flow, &p.total_flow_bwd, &Default::default());
        let m: Vec<bool> = mask.data().iter().map(|v| *v < 0.5).collect();
        let masked = vis::panel::overlay_mask(&o.image, &m, [1.0, 0.0, 0.0], 0.5);
        let mut tiles = vec![
            (&o.image, "image I_t".to_string()),
            (&depth, format!("depth D_t (stereo), {zlo:.0}-{zhi:.0} m")),
            (&rigid, format!("rigid flow F^rig (rim {fmax:.1} px)")),
            (
                &total,
                format!("total flow F^rig + F^res (rim {fmax:.1} px)"),
            ),
            (
                &residual,
                format!("learned residual F^res (rim {rmax:.1} px)"),
            ),
        ];
        if let Some(g) = &gt_residual_img {
            tiles.push((g, format!("true residual F_gt - F^rig (rim {rmax:.1} px)")));
        }
        tiles.push((
            &masked,
            "red: M^tot = 0 (forward-backward rejects)".to_string(),
        ));
        let factor = 320usize.div_ceil(w).max(1);
        let tile_w = w * factor;
        let legend = vis::hstack(
            &[
                &vis::text::flow_wheel_legend(
                    64,
                    "flow colours",
                    "rim: the px in the tile's title; white: 0",
                ),
                &vis::text::colour_bar(
                    vis::colormap::Colormap::Magma,
                    zlo,
                    zhi,
                    "m",
                    "depth",
                    tile_w.min(360),
                ),
            ],
            16,
        );
        let labelled: Vec<ImageF32> = tiles
            .iter()
            .map(|(t, title)| vis::titled(&vis::upscale_nearest(t, factor), title, 14))
            .collect();
        let refs: Vec<&ImageF32> = labelled.iter().collect();
        let heading = vis::text::titled(
            &vis::vstack(&[&vis::grid(&refs, 2, 6), &legend], 10),
            &format!("{stage}, held-out pair {:06}", o.index),
            16,
        );
        let panel = heading;
        let name = format!("{stage}_{:06}", o.index);
        panel
            .save_png(dir.join(format!("{name}_panel.png")))
            .map_err(|e| io(&e))?;
        panels.push(format!("{name}_panel.png"));
        total
            .save_png(dir.join(format!("{name}_total_flow.png")))
            .map_err(|e| io(&e))?;
        residual
            .save_png(dir.join(format!("{name}_residual_flow.png")))
            .map_err(|e| io(&e))?;
        if let Some(g) = &gt_residual_img {
            g.save_png(dir.join(format!("{name}_residual_flow_gt.png")))
                .map_err(|e| io(&e))?;
        }
        depth
            .save_png(dir.join(format!("{name}_depth.png")))
            .map_err(|e| io(&e))?;
        masked
            .save_png(dir.join(format!("{name}_mask_tot.png")))
            .map_err(|e| io(&e))?;
    }
    Ok(panels)
}

/// `text` with `&`, `<`, `>` escaped and the report's inline markup as HTML: `**bold**`,
/// `` `code` ``.
fn inline_html(text: &str) -> String {
    let esc = text
        .replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;");
    let mut out = String::new();
    let (mut bold, mut code) = (false, false);
    let mut rest = esc.as_str();
    while let Some(i) = rest.find(['*', '`']) {
        out += &rest[..i];
        if rest[i..].starts_with("**") {
            out += if bold { "</b>" } else { "<b>" };
            bold = !bold;
            rest = &rest[i + 2..];
        } else if rest[i..].starts_with('`') {
            out += if code { "</code>" } else { "<code>" };
            code = !code;
            rest = &rest[i + 1..];
        } else {
            out.push('*');
            rest = &rest[i + 1..];
        }
    }
    out + rest
}

/// The report as a small HTML page: the markdown the demo writes (headings, paragraphs,
/// tables, pictures, bold and code) rendered for a browser, pictures by relative path.
pub fn markdown_html(md: &str) -> String {
    let mut html = String::from(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>resflow demo report</title>\n\
         <style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;line-height:1.4}\
         table{border-collapse:collapse}td,th{border:1px solid #bbb;padding:3px 8px}\
         img{max-width:100%;image-rendering:pixelated;margin:6px 0}</style></head><body>\n",
    );
    let mut para: Vec<&str> = Vec::new();
    let mut table: Vec<&str> = Vec::new();
    let flush_para = |para: &mut Vec<&str>, html: &mut String| {
        if !para.is_empty() {
            *html += &format!("<p>{}</p>\n", inline_html(&para.join(" ")));
            para.clear();
        }
    };
    let flush_table = |table: &mut Vec<&str>, html: &mut String| {
        if table.is_empty() {
            return;
        }
        *html += "<table>\n";
        for (k, row) in table.iter().enumerate() {
            let cells: Vec<&str> = row.trim().trim_matches('|').split('|').collect();
            if cells
                .iter()
                .all(|c| c.trim().chars().all(|ch| ch == '-' || ch == ':'))
            {
                continue; // the header separator
            }
            let tag = if k == 0 { "th" } else { "td" };
            html.push_str("<tr>");
            for c in cells {
                *html += &format!("<{tag}>{}</{tag}>", inline_html(c.trim()));
            }
            html.push_str("</tr>\n");
        }
        *html += "</table>\n";
        table.clear();
    };
    for line in md.lines() {
        let t = line.trim();
        if t.starts_with('|') {
            flush_para(&mut para, &mut html);
            table.push(t);
            continue;
        }
        flush_table(&mut table, &mut html);
        if t.is_empty() {
            flush_para(&mut para, &mut html);
        } else if let Some(h) = ["### ", "## ", "# "].iter().find(|h| t.starts_with(**h)) {
            flush_para(&mut para, &mut html);
            let level = h.len() - 1;
            html += &format!("<h{level}>{}</h{level}>\n", inline_html(&t[h.len()..]));
        } else if let (true, Some(mid)) = (t.starts_with("![") && t.ends_with(')'), t.find("](")) {
            flush_para(&mut para, &mut html);
            let (alt, src) = (&t[2..mid], &t[mid + 2..t.len() - 1]);
            html += &format!(
                "<img src=\"{}\" alt=\"{}\">\n",
                src.replace('"', "%22"),
                inline_html(alt)
            );
        } else {
            para.push(t);
        }
    }
    flush_table(&mut table, &mut html);
    flush_para(&mut para, &mut html);
    html + "</body></html>\n"
}

/// The report's pictures section: the training curves, then each phase's labelled panels.
fn pictures_markdown(panels: &[(Phase, Vec<String>)]) -> String {
    let mut md = String::from(
        "\n## Training curves\n\nEvery stage's loss (running mean, log scale when it spans \
         decades) and validation EPE on one step axis; each stage's own figure, with Fl on the \
         moving objects and on the static scene, is `loss_curve_<stage>.png`.\n\n\
         ![training curves](curves.png)\n\n## Pictures\n\nOne panel per held-out pair and \
         phase (`pictures/`, enlarged with nearest neighbour): the image and its depth (colour \
         bar in metres); the rigid and the total flow on one colour scale; the learned residual \
         flow F^res beside the ground-truth residual F_gt − F^rig on another (the flow wheel \
         shows the colours, each title the length at the wheel's rim); the pixels M^tot \
         rejects in red. The tiles without labels are beside them at the network's resolution.\n",
    );
    for (phase, files) in panels {
        md += &format!("\n### After phase {phase}\n\n");
        if *phase == 1 {
            md += "ResFlowNet is not trained yet: the total flow is the rigid flow.\n\n";
        }
        for f in files {
            md += &format!("![phase {phase}: {f}](pictures/{f})\n\n");
        }
    }
    md
}

/// Runs the demo (see the module docs).
pub fn run_demo(opts: &DemoOptions) -> Result<DemoReport> {
    let io = |e: &dyn std::fmt::Display| PipelineError::Failed(e.to_string());
    let start = Instant::now();
    let budget = Duration::from_secs_f64((opts.minutes * 60.0).max(30.0));
    let mut cfg = TrainConfig::demo();
    cfg.seed = opts.seed;
    let gt_depth = opts.minutes < 4.0;
    cfg.use_gt_depth = gt_depth;
    let say = |s: &str| {
        if !opts.quiet {
            eprintln!("{s}");
        }
    };
    std::fs::create_dir_all(&opts.out).map_err(|e| io(&format!("{}: {e}", opts.out.display())))?;
    let run = opts.out.join("run");
    let eval_root = opts.out.join("data");
    say(&format!(
        "resflow demo: {}×{}, budget {:.1} min, report in {}",
        cfg.width,
        cfg.height,
        opts.minutes,
        opts.out.display()
    ));
    say("generating the held-out evaluation set (KITTI-2015 layout, exact ground truth)…");
    let scfg = SynthConfig {
        width: cfg.width,
        height: cfg.height,
        pairs: 8,
        sequences: 0,
        seed: opts.seed.wrapping_add(1_000_003),
        ..SynthConfig::default()
    };
    generate(&scfg, &eval_root, false).map_err(|e| io(&e))?;
    if gt_depth {
        say("NOTE: the time budget does not allow stereo pre-training: using ground-truth depth.");
    }
    // the run folder is a normal one: `resflow eval|infer --run DIR/run` work on it
    std::fs::create_dir_all(&run).map_err(|e| io(&format!("{}: {e}", run.display())))?;
    crate::train::atomic::atomic_write(&run.join("config.toml"), cfg.to_toml().as_bytes())
        .map_err(|e| io(&format!("{}: {e}", run.join("config.toml").display())))?;
    let mut data = PhaseData::new(DataSource::Synthetic, true);
    let mut sys = build_system(&cfg)?;
    let stages: Vec<(Phase, f64)> = if gt_depth {
        vec![(1, 0.25), (2, 0.30), (3, 0.30)]
    } else {
        // phase 2 is where ResFlowNet learns the moving cars: it gets the largest share
        vec![(0, 0.22), (1, 0.15), (2, 0.36), (3, 0.15)]
    };
    let mut rows = Vec::new();
    let mut panel_files: Vec<(Phase, Vec<String>)> = Vec::new();
    for (phase, share) in stages {
        let deadline = Instant::now() + budget.mul_f64(share);
        load_previous(&mut sys, &run, phase)?;
        let ro = RunOptions {
            quiet: opts.quiet,
            deadline: Some(deadline),
            until_deadline: true,
            ..RunOptions::default()
        };
        let (train, val) = data.get(&cfg, phase)?;
        let r = run_phase(&mut sys, phase, &cfg, train, Some(val), &run, &ro)?;
        let name = if phase == 0 {
            "stereo".to_string()
        } else {
            format!("phase {phase}")
        };
        say(&format!(
            "{name}: {} steps in {:.0} s, loss {:.4} → {:.4}",
            r.steps, r.seconds, r.first_loss, r.last_loss
        ));
        let eval = if phase > 0 {
            // after phase 1 the flow is the rigid flow: ResFlowNet is not trained yet
            load_phase_checkpoint(&mut sys, &run, phase)?;
            let (e, outs) = evaluate_kitti2015(&mut sys, &eval_root, &cfg, None, 2)?;
            panel_files.push((
                phase,
                pictures(
                    &opts.out.join("pictures"),
                    &eval_root,
                    &outs,
                    &format!("phase{phase}"),
                )?,
            ));
            Some(e)
        } else {
            None
        };
        if let Ok(bytes) =
            std::fs::read(crate::train::phases::phase_dir(&run, phase).join("loss_curve.png"))
        {
            let _ = std::fs::write(
                opts.out
                    .join(format!("loss_curve_{}.png", name.replace(' ', ""))),
                bytes,
            );
        }
        rows.push(DemoRow {
            stage: name,
            steps: r.steps,
            train_seconds: r.seconds,
            loss_first: r.first_loss,
            loss_last: r.last_loss,
            eval,
        });
    }
    // the run's curves (every phase on one step axis) beside the report
    let _ = std::fs::copy(run.join("curves.png"), opts.out.join("curves.png"));
    let table = report_table(&rows);
    let mut md = String::from("# resflow demo report\n\n");
    md += &format!(
        "Synthetic stereo videos at {}×{}; depth from {}. Evaluated on {} held-out pairs (`data/`), \
         KITTI-pooled EPE in pixels, Fl = EPE > 3 px and > 5 %.\n\n",
        cfg.width,
        cfg.height,
        if gt_depth {
            "**ground truth** (the budget did not allow stereo pre-training)"
        } else {
            "the pre-trained stereo network"
        },
        rows.iter()
            .rev()
            .find_map(|r| r.eval.as_ref().map(|e| e.pairs))
            .unwrap_or(0)
    );
    md += &table;
    md += &format!(
        "\nSettings chosen for a CPU budget (the `demo` preset; the `paper` preset has the \
         paper's): PoseNet output ×{} (paper ×0.01), {} loss scales (paper 4), time reversal \
         {}, each stage trained until its share of {:.1} minutes. After phase 1 the flow is the \
         rigid flow (ResFlowNet is not trained yet). The run folder `run/` works with \
         `resflow eval … --run {}` and `resflow infer`.\n",
        cfg.posenet_output_scale,
        cfg.num_scales,
        if cfg.time_reversal { "on" } else { "off" },
        opts.minutes,
        run.display()
    );
    md += &pictures_markdown(&panel_files);
    crate::train::atomic::atomic_write(&opts.out.join("report.md"), md.as_bytes())
        .map_err(|e| io(&e))?;
    crate::train::atomic::atomic_write(
        &opts.out.join("report.html"),
        markdown_html(&md).as_bytes(),
    )
    .map_err(|e| io(&e))?;
    let report = DemoReport {
        gt_depth,
        rows,
        config: cfg.to_toml(),
        seconds: start.elapsed().as_secs_f64(),
        report: opts.out.join("report.md"),
    };
    let json = serde_json::to_string_pretty(&report).map_err(|e| io(&e))?;
    crate::train::atomic::atomic_write(&opts.out.join("report.json"), json.as_bytes())
        .map_err(|e| io(&e))?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::markdown_html;

    #[test]
    fn the_report_markdown_renders_as_html() {
        let md = "# Report\n\nSome **bold** and `code <x>` text\non two lines.\n\n| a | b |\n|---|---|\n| 1 | **2** |\n\n## Pictures\n\n![phase 1: p.png](pictures/p.png)\n";
        let h = markdown_html(md);
        assert!(
            h.contains("<h1>Report</h1>") && h.contains("<h2>Pictures</h2>"),
            "{h}"
        );
        assert!(
            h.contains(
                "<p>Some <b>bold</b> and <code>code &lt;x&gt;</code> text on two lines.</p>"
            ),
            "{h}"
        );
        assert!(h.contains("<tr><th>a</th><th>b</th></tr>"), "{h}");
        assert!(h.contains("<tr><td>1</td><td><b>2</b></td></tr>"), "{h}");
        assert!(!h.contains("---"), "the separator row is not a row: {h}");
        assert!(
            h.contains("<img src=\"pictures/p.png\" alt=\"phase 1: p.png\">"),
            "{h}"
        );
    }
}
