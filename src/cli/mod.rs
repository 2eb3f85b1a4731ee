//! The `resflow` command line: argument parsing and one handler per subcommand.

pub mod args;
pub mod eval_cmd;

use std::path::Path;

use args::*;
pub use args::{Cli, Command};

use crate::pipeline::PipelineError;
use crate::pipeline::demo::{DemoOptions, report_table, run_demo};
use crate::train::phases::RunOptions;
use crate::train::runner::{DataSource, run_phases};
use crate::train::{TrainConfig, guard};

/// Any failure of a command, with a message for the user.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// A bad argument value.
    #[error("{0}")]
    Usage(String),
    /// Anything else, already described.
    #[error("{0}")]
    Failed(String),
}

impl From<crate::train::RunError> for CliError {
    fn from(e: crate::train::RunError) -> Self {
        CliError::Failed(e.to_string())
    }
}

/// A pipeline error keeps its message; a bad option found by the pipeline stays a usage error.
impl From<PipelineError> for CliError {
    fn from(e: PipelineError) -> Self {
        match e {
            PipelineError::Usage(m) => CliError::Usage(m),
            other => CliError::Failed(other.to_string()),
        }
    }
}

impl From<crate::train::ConfigError> for CliError {
    fn from(e: crate::train::ConfigError) -> Self {
        CliError::Usage(e.to_string())
    }
}

fn config(preset: &str, file: Option<&Path>) -> Result<TrainConfig, CliError> {
    Ok(match file {
        Some(p) => TrainConfig::load(p)?,
        None => TrainConfig::preset(preset)?,
    })
}

fn resflow_probe_options(pairs: usize, seed: u64) -> crate::train::probe::ProbeOptions {
    crate::train::probe::ProbeOptions {
        pairs,
        seed,
        ..Default::default()
    }
}

fn source(d: &DataArgs) -> DataSource {
    match &d.data {
        Some(p) => DataSource::Folder(p.clone()),
        None => DataSource::Synthetic,
    }
}

fn phases(arg: &str) -> Result<Vec<u8>, CliError> {
    match arg {
        "1" => Ok(vec![1]),
        "2" => Ok(vec![2]),
        "3" => Ok(vec![3]),
        "all" => Ok(vec![1, 2, 3]),
        other => Err(CliError::Usage(format!(
            "--phase {other:?}: expected 1, 2, 3 or all"
        ))),
    }
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Synth(a) => {
            let cfg = crate::data::synth::SynthConfig {
                width: a.width,
                height: a.height,
                pairs: a.pairs,
                sequences: a.sequences,
                frames: a.frames,
                seed: a.seed,
                car_texture: !a.flat_cars,
                mover_speed_scale: a.mover_speed_scale,
                speed_profile: a.speed_profile.into(),
                ..Default::default()
            };
            let s = crate::data::synth::generate(&cfg, &a.out, true)
                .map_err(|e| CliError::Failed(e.to_string()))?;
            println!(
                "{}",
                serde_json::to_string_pretty(&s).map_err(|e| CliError::Failed(e.to_string()))?
            );
            Ok(())
        }
        Command::TrainStereo(a) => {
            guard::install_ctrlc_handler();
            let cfg = config(&a.preset, a.config.as_deref())?;
            let opts = RunOptions {
                resume: a.resume,
                ..Default::default()
            };
            for r in run_phases(&cfg, &source(&a.data), &a.run, &[0], &opts)? {
                println!(
                    "stereo: {} steps, loss {:.4} → {:.4}, checkpoint {}",
                    r.steps,
                    r.first_loss,
                    r.last_loss,
                    r.checkpoint.display()
                );
            }
            Ok(())
        }
        Command::Train(a) => {
            guard::install_ctrlc_handler();
            let cfg = config(&a.preset, a.config.as_deref())?;
            let opts = RunOptions {
                resume: a.resume,
                ..Default::default()
            };
            for r in run_phases(&cfg, &source(&a.data), &a.run, &phases(&a.phase)?, &opts)? {
                if r.already_finished {
                    println!(
                        "phase {}: already finished ({} steps); --resume changed nothing ({})",
                        r.phase,
                        r.steps,
                        r.checkpoint.display()
                    );
                    continue;
                }
                let v = r
                    .validation
                    .as_ref()
                    .map(|v| format!(", val EPE {:.3} px, Fl {:.2}%", v.epe, v.fl))
                    .unwrap_or_default();
                println!(
                    "phase {}: {} steps in {:.0} s, loss {:.4} → {:.4}{v}{}",
                    r.phase,
                    r.steps,
                    r.seconds,
                    r.first_loss,
                    r.last_loss,
                    if r.interrupted {
                        " (interrupted; --resume continues)"
                    } else {
                        ""
                    }
                );
            }
            Ok(())
        }
        Command::ProbeLoss(a) => {
            let mut cfg = config(&a.preset, a.config.as_deref())?;
            let mut opts = resflow_probe_options(a.pairs, a.seed);
            let drive = |cfg: &TrainConfig| match a.speed_profile {
                Some(p) => p.into(),
                None => cfg.speed_profile(2),
            };
            let r = match &a.run {
                Some(run) => {
                    let (run_cfg, mut sys, path) =
                        crate::train::runner::load_trained_phase(run, Some(a.phase))?;
                    if a.config.is_none() {
                        cfg = run_cfg;
                    }
                    opts.synth.speed_profile = drive(&cfg);
                    eprintln!("comparing with the residual of {}", path.display());
                    crate::train::probe::probe_loss_against(&cfg, &opts, Some(&mut sys.resflownet))?
                }
                None => {
                    opts.synth.speed_profile = drive(&cfg);
                    crate::train::probe::probe_loss(&cfg, &opts)?
                }
            };
            print!("{}", crate::train::probe::format_report(&r));
            if a.free_form_steps > 0 {
                for i in 0..a.pairs.min(4) {
                    let f = crate::train::probe::free_form_probe(
                        &cfg,
                        &opts,
                        i,
                        2,
                        a.free_form_steps,
                        a.free_form_lr,
                    )?;
                    println!(
                        "free-form residual, pair {i}: moving-car EPE {:.3} px at F^res = 0 → {:.3} px after {} steps (static {:.3} px); loss {:.5} → {:.5}",
                        f.moving_epe_zero,
                        f.moving_epe,
                        f.steps,
                        f.static_epe,
                        f.loss_before,
                        f.loss_after
                    );
                }
            }
            if let Some(path) = &a.json {
                let json = serde_json::to_string_pretty(&r)
                    .map_err(|e| CliError::Failed(e.to_string()))?;
                crate::train::atomic::atomic_write(path, json.as_bytes())
                    .map_err(|e| CliError::Failed(format!("{}: {e}", path.display())))?;
            }
            Ok(())
        }
        Command::Demo(a) => {
            guard::install_ctrlc_handler();
            if a.minutes.is_nan() || a.minutes <= 0.0 {
                return Err(CliError::Usage(format!(
                    "--minutes {}: must be positive",
                    a.minutes
                )));
            }
            let r = run_demo(&DemoOptions {
                out: a.out,
                minutes: a.minutes,
                seed: a.seed,
                quiet: false,
            })?;
            println!("{}", report_table(&r.rows));
            println!("report: {}", r.report.display());
            Ok(())
        }
        Command::Eval(EvalCommand::Flow(a)) => eval_kitti(&a, false),
        Command::Eval(EvalCommand::Stereo(a)) => eval_kitti(&a, true),
        Command::Bench(a) => bench(&a),
        Command::Eval(c) => eval_cmd::eval(c),
        Command::Score(c) => eval_cmd::score(c),
        Command::Infer(a) => eval_cmd::infer(&a),
    }
}

/// `resflow eval flow|stereo`: runs the trained system on a KITTI-2015-layout folder, writes
/// KITTI-format predictions if asked, prints the tables (and writes them as JSON).
fn eval_kitti(a: &EvalArgs, stereo: bool) -> Result<(), CliError> {
    let (cfg, mut sys, ckpt) = crate::train::runner::load_trained_phase(&a.run, a.phase)?;
    eprintln!("evaluating {} on {}", ckpt.display(), a.data.display());
    let (report, _) =
        crate::pipeline::evaluate_kitti2015(&mut sys, &a.data, &cfg, a.out.as_deref(), 0)?;
    if stereo {
        match &report.disparity {
            Some(d) => println!("{d}"),
            None => {
                return Err(CliError::Failed(format!(
                    "{}: no disp_occ_0 ground truth",
                    a.data.display()
                )));
            }
        }
    } else {
        println!(
            "{}\n{}\n{}",
            report.flow_noc, report.flow_occ, report.rigid_occ
        );
        if let Some(t) = &report.rigid_occ_true_motion {
            println!("{t}");
        }
        if let (Some(t), Some(r)) = (
            report.pose_translation_error_m,
            report.pose_rotation_error_deg,
        ) {
            println!(
                "camera motion error: {t:.4} m/frame, {r:.3} deg/frame (mean over {} pairs)",
                report.pairs
            );
        }
    }
    if let Some(j) = &a.json {
        let text =
            serde_json::to_string_pretty(&report).map_err(|e| CliError::Failed(e.to_string()))?;
        crate::train::atomic::atomic_write(j, text.as_bytes())
            .map_err(|e| CliError::Failed(format!("{}: {e}", j.display())))?;
    }
    Ok(())
}

/// `resflow bench`: the standard workloads of the PyTorch comparison script, same
/// names, batch 4, 416×128 and 208×64; a table and optionally JSON.
fn bench(a: &BenchArgs) -> Result<(), CliError> {
    use crate::models::bench::{BenchOptions, run_benchmarks};
    let names = crate::train::bench::workload_names();
    let only: Option<Vec<String>> = a
        .only
        .as_ref()
        .map(|s| s.split(',').map(|x| x.trim().to_string()).collect());
    if let Some(o) = &only {
        for n in o {
            if !names.contains(&n.as_str()) {
                return Err(CliError::Usage(format!(
                    "--only {n:?}: unknown workload (expected one of {})",
                    names.join(", ")
                )));
            }
        }
    }
    if a.iters == 0 {
        return Err(CliError::Usage("--iters must be at least 1".into()));
    }
    let mut opts = BenchOptions {
        iters: a.iters,
        only: only.clone(),
        ..BenchOptions::default()
    };
    if a.quick {
        opts.resolutions = vec![(208, 64)];
    }
    let mut rows = run_benchmarks(&opts);
    rows.extend(crate::train::bench::phase_step_rows(&opts));
    if only
        .as_ref()
        .is_none_or(|o| o.iter().any(|x| x == "phase3_step"))
    {
        rows.extend(crate::train::bench::phase3_step_rows(&opts));
    }
    if only
        .as_ref()
        .is_none_or(|o| o.iter().any(|x| x == "gemm_1024"))
    {
        rows.push(crate::models::bench::gemm_row(&opts));
    }
    println!(
        "{:<20} {:>9} {:>11} {:>9} {:>13}",
        "workload", "size", "median ms", "min ms", "peak RSS MB"
    );
    for r in &rows {
        println!(
            "{:<20} {:>9} {:>11.1} {:>9.1} {:>13.0}",
            r.name, r.resolution, r.median_ms, r.min_ms, r.peak_rss_mb
        );
    }
    if let Some(j) = &a.json {
        let text =
            serde_json::to_string_pretty(&rows).map_err(|e| CliError::Failed(e.to_string()))?;
        crate::train::atomic::atomic_write(j, text.as_bytes())
            .map_err(|e| CliError::Failed(format!("{}: {e}", j.display())))?;
    }
    Ok(())
}
