//! `resflow demo` end to end with the smallest budget: synthetic data, phases 1–3 (on
//! ground-truth depth, as the demo does when the budget is under 4 minutes), held-out
//! evaluation, pictures and the report.

use resflow::pipeline::demo::{DemoOptions, run_demo};

#[test]
fn demo_writes_a_report_with_every_phase_evaluated() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    let r = run_demo(&DemoOptions {
        out: out.clone(),
        minutes: 0.5,
        seed: 3,
        quiet: true,
    })
    .unwrap();
    assert!(r.gt_depth, "a 30 s budget uses ground-truth depth");
    let stages: Vec<&str> = r.rows.iter().map(|r| r.stage.as_str()).collect();
    assert_eq!(stages, ["phase 1", "phase 2", "phase 3"]);
    for row in &r.rows {
        assert!(row.steps >= 1, "{}: no step", row.stage);
        let e = row.eval.as_ref().expect("each phase is evaluated");
        assert_eq!(e.pairs, 8);
        let epe = e.flow_occ.all.as_ref().unwrap().kitti_pooled.epe;
        assert!(epe.is_finite() && epe >= 0.0, "{}: EPE {epe}", row.stage);
        assert!(
            e.pose_translation_error_m.is_some(),
            "the generator's motion files give a pose error"
        );
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("| phase 3 |") && md.contains("ground truth"),
        "{md}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(json["rows"].as_array().unwrap().len(), 3);
    let pictures: Vec<_> = std::fs::read_dir(out.join("pictures")).unwrap().collect();
    assert!(
        pictures.len() >= 5,
        "flow, residual, depth, mask and panel pictures"
    );
    assert!(out.join("loss_curve_phase3.png").exists());
    // the report renders as a page: every picture it embeds exists, the curves and a
    // labelled panel per phase among them
    let embedded: Vec<&str> = md
        .split("](")
        .skip(1)
        .filter_map(|s| s.split(')').next())
        .collect();
    assert!(embedded.contains(&"curves.png"), "{embedded:?}");
    for phase in 1..=3 {
        assert!(
            embedded
                .iter()
                .any(|e| e.starts_with(&format!("pictures/phase{phase}_"))
                    && e.ends_with("_panel.png")),
            "no panel of phase {phase}: {embedded:?}"
        );
    }
    for e in &embedded {
        assert!(
            out.join(e).exists(),
            "report.md embeds {e}, which is missing"
        );
    }
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("<img src=\"curves.png\"") && html.contains("<table>"));
    // the labelled panel is larger than the tiles it shows (upscaled, titles, legend)
    let panel = embedded.iter().find(|e| e.ends_with("_panel.png")).unwrap();
    let img = resflow::data::ImageF32::load_png(out.join(panel)).unwrap();
    assert!(
        img.width >= 2 * 320 && img.height > 4 * 64 * 2,
        "{}×{}",
        img.width,
        img.height
    );
    // the run folder can be evaluated and used for inference like any other
    let (cfg, _, ckpt) = resflow::train::runner::load_trained(&out.join("run")).unwrap();
    assert!(cfg.use_gt_depth);
    assert!(
        ckpt.ends_with("phase3/best.safetensors"),
        "{}",
        ckpt.display()
    );
}
