//! The training phases on a tiny synthetic set: what each phase trains, that losses fall,
//! exact resume, crash-safe checkpoints, the non-finite guard.

use std::path::Path;

use resflow::data::loader::{Batch, BatchTensors, Loader};
use resflow::models::system::ResidualFlowSystem;
use resflow::nn::{Module, load_module};
use resflow::tensor::Tensor;
use resflow::train::phases::{
    PhaseReport, RunOptions, Validation, batch_depths, batch_pose, latest_checkpoint,
    phase_objective, run_phase, set_trainable,
};
use resflow::train::runner::{DataSource, build_system, loaders};
use resflow::train::{RunError, TrainConfig};

/// 64×32, batch 2, tiny networks, ground-truth depth (no stereo pre-training), few pairs.
fn tiny_config() -> TrainConfig {
    let mut c = super::train_common::tiny_training();
    c.use_gt_depth = true;
    // PoseNet's own pose (the paper), unless a test turns the refinement on
    c.pose_refine_iterations = 0;
    c.pose_distill = 0.0;
    c.pose_replay_steps = 0;
    c.checkpoint_metric = resflow::train::config::CheckpointMetric::Epe;
    c
}

fn params(m: &mut dyn Module<f32>) -> Vec<(String, Vec<f32>)> {
    m.named_parameters()
        .into_iter()
        .map(|(n, t)| (n, t.to_vec()))
        .collect()
}

fn quiet(max_steps: usize) -> RunOptions {
    RunOptions {
        quiet: true,
        max_steps,
        no_validation: true,
        ..RunOptions::default()
    }
}

#[test]
fn phase2_trains_only_resflownet_and_phase3_sends_total_loss_gradient_into_posenet() {
    let cfg = tiny_config();
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let pose_before = params(&mut sys.posenet);
    let stereo_before = params(&mut sys.stereo);
    let res_before = params(&mut sys.resflownet);
    run_phase(&mut sys, 2, &cfg, &train, None, dir.path(), &quiet(2)).unwrap();
    assert_eq!(
        params(&mut sys.posenet),
        pose_before,
        "phase 2 must not change PoseNet"
    );
    assert_eq!(
        params(&mut sys.stereo),
        stereo_before,
        "the stereo network is frozen"
    );
    assert_ne!(
        params(&mut sys.resflownet),
        res_before,
        "phase 2 trains ResFlowNet"
    );

    // Gradient reaching PoseNet from L_tot alone: none in phase 2, some in phase 3.
    let b = train.batch(0, 0).unwrap();
    let t = b.to_tensors();
    let (z0, z1) = resflow::train::phases::batch_depths(&mut sys, &b, &t, &cfg);
    let mut only_tot = cfg.clone();
    for p in [&mut only_tot.phase2, &mut only_tot.phase3] {
        p.lambda.rig = 0.0;
        p.lambda.das = 0.0;
    }
    only_tot.detach_input = true; // only the loss path, not ResFlowNet's input
    for (phase, expect) in [(2u8, false), (3u8, true)] {
        set_trainable(&mut sys, phase, &cfg);
        sys.posenet.zero_grad();
        let (loss, _) = phase_objective(&mut sys, phase, &t, (&z0, &z1), &only_tot);
        loss.backward();
        let g: f64 = sys
            .posenet
            .named_parameters()
            .iter()
            .filter_map(|(_, p)| p.grad())
            .map(|g| g.data().iter().map(|v| (*v as f64).abs()).sum::<f64>())
            .sum();
        assert_eq!(g > 0.0, expect, "phase {phase}: |∂L_tot/∂PoseNet| = {g}");
    }
}

#[test]
fn each_phase_loss_falls_on_a_tiny_set() {
    let mut cfg = tiny_config();
    cfg.flip = false;
    cfg.time_reversal = false;
    cfg.synth_sequences = 1;
    cfg.synth_frames = 3; // one training batch, seen again and again
    cfg.val_fraction = 0.0;
    cfg.phase1.lr = 2e-3;
    cfg.phase2.lr = 2e-3;
    cfg.phase3.lr = 1e-3;
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for phase in [1u8, 2, 3] {
        let r = run_phase(&mut sys, phase, &cfg, &train, None, dir.path(), &quiet(30)).unwrap();
        assert!(
            r.last_loss < r.first_loss,
            "phase {phase}: loss {:.5} → {:.5}",
            r.first_loss,
            r.last_loss
        );
    }
}

#[test]
fn resume_continues_bit_for_bit() {
    let cfg = tiny_config();
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let n = 4;
    let mut straight = build_system(&cfg).unwrap();
    run_phase(&mut straight, 1, &cfg, &train, None, a.path(), &quiet(n)).unwrap();

    let mut first = build_system(&cfg).unwrap();
    run_phase(&mut first, 1, &cfg, &train, None, b.path(), &quiet(n / 2)).unwrap();
    drop(first);
    let mut resumed = build_system(&cfg).unwrap();
    let opts = RunOptions {
        resume: true,
        ..quiet(n)
    };
    let r = run_phase(&mut resumed, 1, &cfg, &train, None, b.path(), &opts).unwrap();
    assert_eq!(r.steps, n);
    assert_eq!(
        params(&mut resumed),
        params(&mut straight),
        "resumed weights differ from an uninterrupted run"
    );
}

/// Phase 1 of [`tiny_config`] for `steps` steps into a fresh run folder: the settings, the
/// training loader, the folder (with the phase's checkpoints) and the trained system.
fn phase1_for(steps: usize) -> (TrainConfig, Loader, tempfile::TempDir, ResidualFlowSystem) {
    let cfg = tiny_config();
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut sys = build_system(&cfg).unwrap();
    run_phase(&mut sys, 1, &cfg, &train, None, dir.path(), &quiet(steps)).unwrap();
    (cfg, train, dir, sys)
}

#[test]
fn an_interrupted_checkpoint_write_leaves_the_previous_checkpoint_loadable() {
    let (cfg, train, dir, mut sys) = phase1_for(1);
    let latest = latest_checkpoint(dir.path(), 1);
    let good = std::fs::read(&latest).unwrap();
    // A crash in the middle of the next write: the writer only ever writes the temporary
    // sibling, so a torn file can only be there.
    let tmp = resflow::train::atomic::tmp_path(&latest);
    std::fs::write(&tmp, &good[..good.len() / 3]).unwrap();
    let mut other = build_system(&cfg).unwrap();
    load_module(&mut other, &latest).expect("the previous checkpoint still loads");
    assert_eq!(params(&mut other), params(&mut sys));
    // and the next save replaces the torn temporary file
    run_phase(
        &mut sys,
        1,
        &cfg,
        &train,
        None,
        dir.path(),
        &RunOptions {
            resume: true,
            ..quiet(2)
        },
    )
    .unwrap();
    load_module(&mut other, &latest).unwrap();
}

#[test]
fn a_nan_in_the_input_stops_the_run_naming_the_step_and_keeps_the_last_checkpoint() {
    let (cfg, train, dir, mut sys) = phase1_for(2);
    let before = std::fs::read(latest_checkpoint(dir.path(), 1)).unwrap();
    let opts = RunOptions {
        resume: true,
        inject_nan_at_step: Some(3),
        ..quiet(5)
    };
    let err = run_phase(&mut sys, 1, &cfg, &train, None, dir.path(), &opts).unwrap_err();
    match &err {
        RunError::NonFinite { phase, step, .. } => assert_eq!((*phase, *step), (1, 3)),
        other => panic!("expected a non-finite error, got {other}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains("step 3") && msg.contains("not finite") && msg.contains("latest.safetensors"),
        "{msg}"
    );
    assert_eq!(
        std::fs::read(latest_checkpoint(dir.path(), 1)).unwrap(),
        before,
        "the last good checkpoint is kept"
    );
}

#[allow(dead_code)]
fn _uses(_: &Path, _: &ResidualFlowSystem, _: &Tensor<f32>) {}

/// Validation reports the camera-motion error against the generator's true motion: an
/// untrained PoseNet predicts almost no motion, so its translation error is about the rig's
/// speed (0.6–1.3 m per frame by default). (That training lowers it is shown by the demo's
/// and `cpu-small`'s figures; at this test's 64×32 a few hundred steps are not enough.)
#[test]
fn validation_reports_the_camera_motion_error() {
    let mut cfg = tiny_config();
    cfg.flip = false;
    cfg.time_reversal = false;
    let (_, val) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    let v = resflow::train::phases::validate(&mut sys, 1, &val, &cfg).unwrap();
    let t = v.pose_t_err.expect("the generator gives the true motion");
    assert!((0.4..1.5).contains(&t), "untrained: {t} m per frame");
    let r = v.pose_r_err_deg.unwrap();
    assert!(r.is_finite() && r >= 0.0, "rotation error {r}");
    // stereo pre-training has no camera motion to score
    let v0 = resflow::train::phases::validate(&mut sys, 0, &val, &cfg).unwrap();
    assert!(v0.pose_t_err.is_none());
}

/// Phases 1 (2 steps) and 2 (6 steps at lr 1e-2) of `cfg` in a fresh run folder, quietly:
/// the settings run, the folder and the phases' reports.
fn phases_1_and_2(mut cfg: TrainConfig) -> (TrainConfig, tempfile::TempDir, Vec<PhaseReport>) {
    cfg.phase1.max_steps = 2;
    cfg.phase2.max_steps = 6;
    cfg.phase2.lr = 1e-2;
    let dir = tempfile::tempdir().unwrap();
    let opts = RunOptions {
        quiet: true,
        ..RunOptions::default()
    };
    let reports = resflow::train::runner::run_phases(
        &cfg,
        &DataSource::Synthetic,
        dir.path(),
        &[1, 2],
        &opts,
    )
    .unwrap();
    (cfg, dir, reports)
}

/// Phase 2's validations of the run in `run` as `metrics.jsonl` logged them (their `key`:
/// "epe", "loss"; at least two), the lowest of them, and phase 2's `best.safetensors`
/// validated again.
fn phase2_validations(cfg: &TrainConfig, run: &Path, key: &str) -> (Vec<f64>, f64, Validation) {
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let values: Vec<f64> = log
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["phase"] == 2 && v.get("validation").is_some())
        .map(|v| v["validation"][key].as_f64().unwrap())
        .collect();
    assert!(
        values.len() >= 2,
        "phase 2 validated {} times",
        values.len()
    );
    let min = values.iter().cloned().fold(f64::INFINITY, f64::min);
    let (_, val) = loaders(cfg, &DataSource::Synthetic, true, 1).unwrap();
    let mut sys = build_system(cfg).unwrap();
    resflow::train::runner::load_phase_checkpoint(&mut sys, run, 2).unwrap();
    let vb = resflow::train::phases::validate(&mut sys, 2, &val, cfg).unwrap();
    (values, min, vb)
}
/// Phase 2 starts from phase 1's checkpoint (which holds an untrained ResFlowNet, so loading
/// it clears `use_residual`); its validation must still measure the total flow
/// `F^rig + F^res` — once ResFlowNet has trained, the validation EPE differs from the rigid
/// EPE — and `best.safetensors` must be the weights of the best *total*-flow EPE.
#[test]
fn phase2_validates_the_total_flow_after_starting_from_phase1() {
    let (cfg, dir, reports) = phases_1_and_2(tiny_config());
    let v1 = reports[0].validation.as_ref().expect("phase 1 validated");
    assert_eq!(v1.epe, v1.epe_rigid, "phase 1's flow is the rigid flow");
    let v2 = reports[1].validation.as_ref().expect("phase 2 validated");
    assert!(
        (v2.epe - v2.epe_rigid).abs() > 1e-4,
        "phase 2 validated the rigid flow: total {} vs rigid {}",
        v2.epe,
        v2.epe_rigid
    );
    // the best checkpoint is the one whose total-flow EPE was lowest of phase 2's
    // validations (metrics.jsonl): re-validate it
    let (epes, min, vb) = phase2_validations(&cfg, dir.path(), "epe");
    assert!(
        (vb.epe - min).abs() < 1e-6,
        "best.safetensors of phase 2 re-validates at {} px; the best validation was {min} px (all: {epes:?})",
        vb.epe
    );
    // and resuming the finished phase changes nothing
    let again = resflow::train::runner::run_phases(
        &cfg,
        &DataSource::Synthetic,
        dir.path(),
        &[2],
        &RunOptions {
            resume: true,
            quiet: true,
            ..RunOptions::default()
        },
    )
    .unwrap();
    assert!(again[0].already_finished, "resume of a finished phase");
    assert_eq!(again[0].steps, 6);
}

/// The system of `cfg` set up to train `phase`, the first batch of that phase's training
/// loader (also as tensors) and its depths at t and t+1.
fn first_batch(
    cfg: &TrainConfig,
    phase: u8,
) -> (
    ResidualFlowSystem,
    Batch,
    BatchTensors,
    Tensor<f32>,
    Tensor<f32>,
) {
    let (train, _) = loaders(cfg, &DataSource::Synthetic, true, phase).unwrap();
    let mut sys = build_system(cfg).unwrap();
    set_trainable(&mut sys, phase, cfg);
    let b = train.batch(0, 0).unwrap();
    let t = b.to_tensors();
    let (z0, z1) = batch_depths(&mut sys, &b, &t, cfg);
    (sys, b, t, z0, z1)
}

/// With `pose_refine_iterations > 0` the pose the losses see is the direct photometric
/// alignment started from PoseNet's output (value), while PoseNet still gets the gradient
/// (straight-through) and, with `pose_distill`, a term pulling it towards that alignment.
#[test]
fn the_refined_pose_enters_the_losses_and_posenet_still_trains() {
    let mut cfg = tiny_config();
    cfg.pose_refine_iterations = 3;
    cfg.pose_distill = 1.0;
    let (mut sys, _, t, z0, z1) = first_batch(&cfg, 1);
    let (pose, net) = batch_pose(&mut sys, &t, (&z0, &z1), &cfg, false);
    let net = net.expect("PoseNet ran");
    let refined = resflow::geometry::direct_align(
        &t.left_t,
        &t.left_t1,
        &z0,
        &t.k,
        &net.detach(),
        &cfg.pose_refinement().unwrap(),
    );
    for (a, r) in pose.data().iter().zip(refined.pose.data()) {
        assert!((a - r).abs() < 1e-5, "{a} vs refined {r}");
    }
    // the alignment moved the pose (an untrained PoseNet is far from the truth)
    let moved: f32 = pose
        .data()
        .iter()
        .zip(net.data())
        .map(|(a, b)| (a - b).abs())
        .sum();
    assert!(moved > 1e-3, "alignment did not move the pose ({moved})");
    let (loss, terms) = phase_objective(&mut sys, 1, &t, (&z0, &z1), &cfg);
    assert!(
        terms.iter().any(|(n, v)| n == "pose_distill" && *v > 0.0),
        "{terms:?}"
    );
    loss.backward();
    let mut grad = 0.0f64;
    sys.posenet.visit_params(&mut |_, p| {
        if let Some(g) = p.grad() {
            grad += g.data().iter().map(|v| v.abs() as f64).sum::<f64>();
        }
    });
    assert!(grad > 0.0, "PoseNet received no gradient");
}

/// With `checkpoint_metric = "loss"` phase 2's `best.safetensors` is the validation with the
/// lowest objective (`metrics.jsonl`), not the lowest EPE.
#[test]
fn the_loss_metric_keeps_the_validation_with_the_lowest_objective() {
    let mut cfg = tiny_config();
    cfg.checkpoint_metric = resflow::train::config::CheckpointMetric::Loss;
    let (cfg, dir, _) = phases_1_and_2(cfg);
    let (losses, min, vb) = phase2_validations(&cfg, dir.path(), "loss");
    assert!(
        (vb.loss - min).abs() < 1e-7,
        "best re-validates at loss {}; the lowest validation loss was {min} (all: {losses:?})",
        vb.loss
    );
}

/// `pose_replay_steps`: after each phase-1 step PoseNet takes that many extra steps on pairs
/// remembered with their refined motion; the log has their mean loss, the run is repeatable,
/// and the replay changes PoseNet beyond what the phase's own steps do. Phase 2 (PoseNet
/// frozen) never replays.
#[test]
fn pose_replay_adds_posenet_steps_towards_the_refined_motion() {
    let mut cfg = tiny_config();
    cfg.pose_refine_iterations = 2;
    cfg.pose_distill = 1.0;
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let run = |cfg: &TrainConfig, phase| {
        let mut sys = build_system(cfg).unwrap();
        let dir = tempfile::tempdir().unwrap();
        run_phase(&mut sys, phase, cfg, &train, None, dir.path(), &quiet(3)).unwrap();
        let log = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
        (params(&mut sys.posenet), log)
    };
    let (plain, plain_log) = run(&cfg, 1);
    assert!(!plain_log.contains("pose_replay"));
    cfg.pose_replay_steps = 2;
    cfg.pose_replay_capacity = 4;
    cfg.pose_replay_reverse = true;
    let (replayed, log) = run(&cfg, 1);
    let records: Vec<&str> = log.lines().filter(|l| l.contains("\"phase\":1")).collect();
    assert_eq!(records.len(), 3);
    assert!(
        records.iter().all(|l| l.contains("\"pose_replay\"")),
        "{log}"
    );
    assert_ne!(replayed, plain, "the replay steps changed PoseNet");
    assert_eq!(run(&cfg, 1).0, replayed, "same seed, same run");
    let (_, log2) = run(&cfg, 2);
    assert!(
        !log2.contains("pose_replay"),
        "phase 2 does not train PoseNet"
    );
}

/// `pose_replay_batch`: the replay's steps draw that many pairs instead of the step's batch —
/// a different PoseNet from the same seed, and still a repeatable one; a capacity below it is
/// refused naming the key.
#[test]
fn pose_replay_batch_sets_the_pairs_per_replay_step() {
    let mut cfg = tiny_config();
    cfg.pose_refine_iterations = 2;
    cfg.pose_distill = 1.0;
    cfg.pose_replay_steps = 2;
    cfg.pose_replay_capacity = 4;
    assert!(cfg.batch_size >= 2, "the test needs a batch of at least 2");
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let run = |cfg: &TrainConfig| {
        let mut sys = build_system(cfg).unwrap();
        let dir = tempfile::tempdir().unwrap();
        run_phase(&mut sys, 1, cfg, &train, None, dir.path(), &quiet(2)).unwrap();
        params(&mut sys.posenet)
    };
    let full = run(&cfg);
    cfg.pose_replay_batch = 1;
    let single = run(&cfg);
    assert_ne!(single, full, "one pair per replay step is another PoseNet");
    assert_eq!(run(&cfg), single, "same seed, same run");
    cfg.pose_replay_batch = 5;
    let err = cfg.validate("x.toml").unwrap_err().to_string();
    assert!(
        err.contains("pose_replay_capacity") && err.contains("x.toml"),
        "{err}"
    );
}

/// `pose_rotation_weight` weighs the rotation components of `|PoseNet − sg(refined)|₁`: the
/// first step's distillation term (same seed, same refined target, so only the weight
/// differs) is affine in the weight, `a + b·w`, with `a > 0` the translation's part.
#[test]
fn pose_rotation_weight_weighs_the_rotation_of_the_pose_terms() {
    let mut cfg = tiny_config();
    cfg.pose_refine_iterations = 2;
    cfg.pose_distill = 1.0;
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let distill_at = |w: f64| {
        let mut cfg = cfg.clone();
        cfg.pose_rotation_weight = w;
        let mut sys = build_system(&cfg).unwrap();
        let dir = tempfile::tempdir().unwrap();
        run_phase(&mut sys, 1, &cfg, &train, None, dir.path(), &quiet(1)).unwrap();
        let log = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
        let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
        let terms = first["terms"].as_array().unwrap();
        let d = terms
            .iter()
            .find(|t| t[0] == "pose_distill")
            .expect("a pose_distill term");
        d[1].as_f64().unwrap()
    };
    let (d0, d10, d20, d30) = (
        distill_at(1e-9),
        distill_at(10.0),
        distill_at(20.0),
        distill_at(30.0),
    );
    assert!(d0 > 0.0, "the translation's part: {d0}");
    assert!(d10 > d0, "the rotation's part adds: {d0} → {d10}");
    let b = (d20 - d10) / 10.0;
    for (w, d) in [(1e-9, d0), (30.0, d30)] {
        let affine = d10 + b * (w - 10.0);
        assert!(
            (d - affine).abs() <= 1e-4 * d.abs().max(1e-6),
            "weight {w}: {d} against a + b·w = {affine}"
        );
    }
}

type NetParams = Vec<(String, Vec<f32>)>;

/// Two steps of `phase` from fresh networks: (PoseNet, ResFlowNet, StereoNet) parameters
/// before and after, and the run's `metrics.jsonl`.
fn two_steps_of_phase(
    cfg: &TrainConfig,
    phase: u8,
    train: &resflow::data::loader::Loader,
) -> (
    (NetParams, NetParams, NetParams),
    (NetParams, NetParams, NetParams),
    String,
) {
    let mut sys = build_system(cfg).unwrap();
    let nets = |sys: &mut ResidualFlowSystem| {
        (
            params(&mut sys.posenet),
            params(&mut sys.resflownet),
            params(&mut sys.stereo),
        )
    };
    let before = nets(&mut sys);
    let dir = tempfile::tempdir().unwrap();
    run_phase(&mut sys, phase, cfg, train, None, dir.path(), &quiet(2)).unwrap();
    let log = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
    (before, nets(&mut sys), log)
}

/// `phase3_train_posenet = false`: phase 3 trains ResFlowNet and leaves PoseNet exactly as
/// phase 1 left it (no pose replay either); the default (the paper) changes PoseNet.
#[test]
fn phase3_can_keep_posenet_frozen() {
    let mut cfg = tiny_config();
    cfg.pose_refine_iterations = 2;
    cfg.pose_distill = 1.0;
    cfg.pose_replay_steps = 1;
    cfg.pose_replay_capacity = 4;
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let run = |cfg: &TrainConfig| two_steps_of_phase(cfg, 3, &train);
    let (before, after, log) = run(&cfg);
    assert_ne!(after.0, before.0, "the paper's phase 3 trains PoseNet");
    assert!(log.contains("pose_replay"), "{log}");
    cfg.phase3_train_posenet = false;
    let (before, after, log) = run(&cfg);
    assert_eq!(
        after.0, before.0,
        "phase3_train_posenet = false keeps PoseNet"
    );
    assert_ne!(after.1, before.1, "phase 3 still trains ResFlowNet");
    assert!(!log.contains("pose_replay"), "{log}");
}

/// `pose_replay_frozen`: in phase 2 (and in a phase 3 that keeps PoseNet) the replay's own
/// steps train PoseNet — which the objective leaves frozen — while the stereo network stays
/// as it was and ResFlowNet still learns; without the key PoseNet is bit for bit unchanged.
#[test]
fn the_pose_replay_can_train_posenet_in_the_frozen_phases() {
    let mut cfg = tiny_config();
    cfg.pose_refine_iterations = 2;
    cfg.pose_distill = 1.0;
    cfg.pose_replay_steps = 1;
    cfg.pose_replay_capacity = 4;
    cfg.phase3_train_posenet = false;
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let run = |cfg: &TrainConfig, phase| two_steps_of_phase(cfg, phase, &train);
    for phase in [2, 3] {
        cfg.pose_replay_frozen = false;
        let (before, after, log) = run(&cfg, phase);
        assert_eq!(after.0, before.0, "phase {phase} keeps PoseNet");
        assert!(!log.contains("pose_replay"), "{log}");
        cfg.pose_replay_frozen = true;
        let (before, after, log) = run(&cfg, phase);
        assert_ne!(
            after.0, before.0,
            "phase {phase}: the replay trains PoseNet"
        );
        assert_ne!(after.1, before.1, "phase {phase} trains ResFlowNet");
        assert_eq!(after.2, before.2, "phase {phase} keeps the stereo network");
        assert!(log.contains("pose_replay"), "{log}");
    }
}

/// `pose_refine_from = "posenet-and-stereo-pnp"`: the stereo-PnP start recovers the camera
/// motion from true depth without PoseNet, and the refined pose of each sample is one of the
/// two alignments — the PnP-started one wherever an untrained PoseNet's guess is far off.
#[test]
fn the_stereo_pnp_start_rescues_the_alignment_from_an_untrained_posenet() {
    use resflow::train::config::PoseRefineFrom;
    use resflow::train::pnp_start::stereo_pnp_poses;
    let mut cfg = tiny_config();
    cfg.width = 128;
    cfg.height = 64;
    cfg.batch_size = 4;
    cfg.pose_refine_iterations = 3;
    cfg.pose_refine_from = PoseRefineFrom::PosenetAndStereoPnp;
    let (mut sys, _, t, z0, z1) = first_batch(&cfg, 1);
    let gt = t
        .pose
        .as_ref()
        .expect("generated batches carry the motion")
        .to_vec();
    // the seed `batch_pose` uses
    let pnp = stereo_pnp_poses(&t.left_t, &t.left_t1, &z0, &z1, &t.k, cfg.seed);
    assert_eq!(
        pnp,
        stereo_pnp_poses(&t.left_t, &t.left_t1, &z0, &z1, &t.k, cfg.seed)
    );
    let err = |p: &[f32], i: usize| {
        (0..3)
            .map(|j| (p[j] - gt[6 * i + j]).powi(2))
            .sum::<f32>()
            .sqrt()
    };
    let fitted: Vec<usize> = (0..4).filter(|&i| pnp[i].is_some()).collect();
    assert!(
        fitted.len() >= 2,
        "stereo PnP fitted {fitted:?} of 4 samples"
    );
    for &i in &fitted {
        let speed = gt[6 * i..6 * i + 3]
            .iter()
            .map(|v| v * v)
            .sum::<f32>()
            .sqrt();
        let e = err(&pnp[i].unwrap(), i);
        assert!(
            e < 0.1 * speed.max(0.1),
            "sample {i}: PnP off by {e} m on {speed} m"
        );
    }
    let (pose, net) = batch_pose(&mut sys, &t, (&z0, &z1), &cfg, false);
    let net = net.expect("PoseNet ran").detach();
    let rc = cfg.pose_refinement().unwrap();
    let from_net = resflow::geometry::direct_align(&t.left_t, &t.left_t1, &z0, &t.k, &net, &rc);
    let mut start = net.to_vec();
    for &i in &fitted {
        start[6 * i..6 * i + 6].copy_from_slice(&pnp[i].unwrap());
    }
    let from_pnp = resflow::geometry::direct_align(
        &t.left_t,
        &t.left_t1,
        &z0,
        &t.k,
        &Tensor::from_vec(start, net.shape()),
        &rc,
    );
    let (p, a, c) = (
        pose.to_vec(),
        from_net.pose.to_vec(),
        from_pnp.pose.to_vec(),
    );
    // the alignment sums in parallel: equal to a few ulps, not bit for bit
    let near = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(x, y)| (x - y).abs() < 1e-5);
    let mut rescued = 0;
    for i in 0..4 {
        let row = &p[6 * i..6 * i + 6];
        let (a, c) = (&a[6 * i..6 * i + 6], &c[6 * i..6 * i + 6]);
        let pick_pnp = near(row, c) && !near(row, a);
        assert!(
            near(row, a) || pick_pnp,
            "sample {i}: the refined pose {row:?} is neither alignment ({a:?}, {c:?})"
        );
        if pick_pnp {
            assert!(from_pnp.cost_final[i] < from_net.cost_final[i]);
            assert!(err(row, i) < err(a, i), "sample {i}");
            rescued += 1;
        }
    }
    assert!(
        rescued >= 1,
        "no sample took the PnP start (costs {:?} vs {:?})",
        from_pnp.cost_final,
        from_net.cost_final
    );
}

/// With PoseNet frozen (phase 2) the camera motion is computed per pair and kept: a second
/// batch of the same pairs is served from the cache bit for bit, equal to the uncached
/// per-pair computation and (within the kernels' batch-size rounding) to the batched path; a
/// changed PoseNet weight drops the entries and changes the motion.
#[test]
fn the_frozen_posenet_motion_is_cached_exactly_and_invalidated_by_new_weights() {
    use resflow::train::pose_cache::with_thread_cache;
    let mut cfg = tiny_config();
    cfg.pose_refine_iterations = 2;
    let (mut sys, b, t, z0, z1) = first_batch(&cfg, 2);
    with_thread_cache(|c| c.clear());
    let before = with_thread_cache(|c| c.stats());
    let (first, net) = batch_pose(&mut sys, &t, (&z0, &z1), &cfg, true);
    assert!(net.is_none(), "a frozen PoseNet gives no output to train");
    let (second, _) = batch_pose(&mut sys, &t, (&z0, &z1), &cfg, true);
    let after = with_thread_cache(|c| c.stats());
    let n = b.batch_size as u64;
    assert_eq!(
        after.misses - before.misses,
        n,
        "the first batch is computed"
    );
    assert_eq!(after.hits - before.hits, n, "the second is served");
    assert_eq!(first.data(), second.data(), "served bit for bit");
    let mut uncached_cfg = cfg.clone();
    uncached_cfg.pose_cache = false;
    let (uncached, _) = batch_pose(&mut sys, &t, (&z0, &z1), &uncached_cfg, true);
    assert_eq!(first.data(), uncached.data(), "cached = computed");
    // the batched (training) path gives the same motion up to batch-size rounding
    let (batched, _) =
        resflow::tensor::no_grad(|| batch_pose(&mut sys, &t, (&z0, &z1), &cfg, false));
    for (a, c) in first.data().iter().zip(batched.data()) {
        assert!((a - c).abs() < 1e-4, "per pair {a} vs batched {c}");
    }
    // new weights: the cache is dropped and the motion follows them
    sys.posenet.visit_params(&mut |_, p| {
        for x in p.data_mut().iter_mut() {
            *x *= 1.5;
        }
    });
    let (changed, _) = batch_pose(&mut sys, &t, (&z0, &z1), &cfg, true);
    let stats = with_thread_cache(|c| c.stats());
    assert_eq!(stats.invalidations - after.invalidations, 1);
    assert_ne!(changed.data(), first.data(), "served stale motion");
}
