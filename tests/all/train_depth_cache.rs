//! The cache of the frozen stereo network's depths (issue 15): exact (bit for bit the
//! recomputed depths, whatever the batch a frame comes in), keyed on what the network sees
//! (a flipped sample is another entry, a time-reversed one finds its two frames swapped),
//! invalidated by the stereo weights, capped; a phase-1 run logs the same numbers with and
//! without it; one-pass validation gives the figures of the former two-pass computation;
//! the bench's phase-step workloads.

use resflow::data::loader::{Augment, Batch, BatchTensors, Loader};
use resflow::eval::flow::{FlowAccumulator, FlowEvalConfig, FlowView};
use resflow::models::system::ResidualFlowSystem;
use resflow::nn::Module;
use resflow::tensor::{Tensor, no_grad};
use resflow::train::depth_cache::{
    CacheStats, DepthCache, stereo_depths_uncached, with_thread_cache,
};
use resflow::train::phases::{
    Phase, RunOptions, Validation, batch_depths, focal_baseline, loss_config, phase_objective,
    photometric, run_phase, set_trainable, validate,
};
use resflow::train::runner::{DataSource, build_system, loaders};
use resflow::train::{RunError, TrainConfig};

/// 64×32, batch 2, tiny networks, the (untrained, deterministic) stereo network's depths.
fn config() -> TrainConfig {
    let mut c = super::train_common::tiny_training();
    c.resflownet_cost_radius = 0;
    c.use_gt_depth = false;
    c
}

/// PSMNet `small()` instead of `tiny()`: its batched forward is not batch-invariant (merged
/// GEMMs of the small SPP levels), which is what the cache must not depend on.
fn small_stereo_config() -> TrainConfig {
    let mut c = config();
    c.stereo_preset = "small".into();
    c
}

fn bits(t: &Tensor<f32>) -> Vec<u32> {
    t.data().iter().map(|v| v.to_bits()).collect()
}

/// A batch of items `items` of `loader` with augmentation `a` each.
fn batch_of(loader: &Loader, items: &[(usize, Augment)]) -> Batch {
    let samples: Vec<_> = items
        .iter()
        .map(|(i, a)| loader.load_with(*i, a).unwrap())
        .collect();
    Batch::from_samples(&samples, true)
}

fn depths(
    cache: &mut DepthCache,
    sys: &mut ResidualFlowSystem,
    b: &Batch,
) -> (Tensor<f32>, Tensor<f32>, BatchTensors) {
    let t = b.to_tensors();
    let (z0, z1) = cache.depths(sys, &t, &focal_baseline(b));
    (z0, z1, t)
}

fn delta(after: CacheStats, before: CacheStats) -> (u64, u64) {
    (after.hits - before.hits, after.misses - before.misses)
}

#[test]
fn cached_depths_equal_recomputed_ones_bit_for_bit_in_any_batch() {
    let cfg = small_stereo_config();
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, false, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    let mut cache = DepthCache::with_cap_mb(16);
    let none = Augment::NONE;
    let ab = batch_of(&train, &[(0, none), (1, none)]);
    let (z0, z1, t) = depths(&mut cache, &mut sys, &ab);
    assert_eq!(cache.stats().misses, 4);
    assert_eq!(cache.len(), 4);
    // the definition: each frame computed alone, and the uncached path
    let (u0, u1) = stereo_depths_uncached(&mut sys, &t, &focal_baseline(&ab));
    assert_eq!((bits(&z0), bits(&z1)), (bits(&u0), bits(&u1)));
    let fb = focal_baseline(&ab);
    let alone = sys
        .stereo_depth(
            &t.left_t1.narrow(0, 1, 1),
            &t.right_t1.narrow(0, 1, 1),
            &fb[1..],
        )
        .1;
    assert_eq!(bits(&alone), bits(&z1.narrow(0, 1, 1)));
    // warm: every frame a hit, the same bits
    let (w0, w1, _) = depths(&mut cache, &mut sys, &ab);
    assert_eq!(cache.stats().hits, 4);
    assert_eq!((bits(&w0), bits(&w1)), (bits(&z0), bits(&z1)));
    // item 1 in another batch, at another position: its entries hit and serve the same bits,
    // and the newcomer's depths are those of an uncached computation
    let bc = batch_of(&train, &[(2, none), (1, none)]);
    let before = cache.stats();
    let (c0, c1, tc) = depths(&mut cache, &mut sys, &bc);
    assert_eq!(delta(cache.stats(), before), (2, 2));
    assert_eq!(bits(&c0.narrow(0, 1, 1)), bits(&z0.narrow(0, 1, 1)));
    assert_eq!(bits(&c1.narrow(0, 1, 1)), bits(&z1.narrow(0, 1, 1)));
    let (v0, v1) = stereo_depths_uncached(&mut sys, &tc, &focal_baseline(&bc));
    assert_eq!((bits(&c0), bits(&c1)), (bits(&v0), bits(&v1)));
    // (why one frame at a time: the same frames as one batch of 3 give other bits)
    let three = Tensor::cat(&[&t.left_t, &tc.left_t.narrow(0, 0, 1)], 0);
    let three_r = Tensor::cat(&[&t.right_t, &tc.right_t.narrow(0, 0, 1)], 0);
    let fb3 = [fb[0], fb[1], focal_baseline(&bc)[0]];
    let batched = sys.stereo_depth(&three, &three_r, &fb3).1;
    let differs = bits(&batched.narrow(0, 0, 2)) != bits(&z0);
    println!("PSMNet small(): batch-of-3 depths differ from one-frame depths: {differs}");
}

#[test]
fn a_flipped_sample_misses_the_unflipped_entry_and_a_reversed_one_finds_both_frames() {
    let cfg = config();
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, false, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    let mut cache = DepthCache::with_cap_mb(16);
    let plain = batch_of(&train, &[(0, Augment::NONE)]);
    let (p0, p1, _) = depths(&mut cache, &mut sys, &plain);
    assert_eq!(cache.stats().misses, 2);

    let flip = Augment {
        flip: true,
        ..Augment::NONE
    };
    let flipped = batch_of(&train, &[(0, flip)]);
    let before = cache.stats();
    let (f0, f1, tf) = depths(&mut cache, &mut sys, &flipped);
    assert_eq!(
        delta(cache.stats(), before),
        (0, 2),
        "a flipped frame is another input to the stereo network"
    );
    assert_ne!(bits(&f0), bits(&p0));
    let (u0, u1) = stereo_depths_uncached(&mut sys, &tf, &focal_baseline(&flipped));
    assert_eq!((bits(&f0), bits(&f1)), (bits(&u0), bits(&u1)));

    let reverse = Augment {
        reverse: true,
        ..Augment::NONE
    };
    let reversed = batch_of(&train, &[(0, reverse)]);
    let before = cache.stats();
    let (r0, r1, _) = depths(&mut cache, &mut sys, &reversed);
    assert_eq!(
        delta(cache.stats(), before),
        (2, 0),
        "time reversal shows the same two frames, swapped"
    );
    assert_eq!((bits(&r0), bits(&r1)), (bits(&p1), bits(&p0)));

    // and flipped + reversed: the flipped entries, swapped
    let both = batch_of(
        &train,
        &[(
            0,
            Augment {
                flip: true,
                reverse: true,
                jitter: None,
            },
        )],
    );
    let before = cache.stats();
    let (b0, b1, _) = depths(&mut cache, &mut sys, &both);
    assert_eq!(delta(cache.stats(), before), (2, 0));
    assert_eq!((bits(&b0), bits(&b1)), (bits(&f1), bits(&f0)));
}

#[test]
fn changing_the_stereo_weights_misses_the_cache() {
    let cfg = config();
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, false, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    let mut cache = DepthCache::with_cap_mb(16);
    let b = batch_of(&train, &[(0, Augment::NONE), (1, Augment::NONE)]);
    let (z0, _, t) = depths(&mut cache, &mut sys, &b);
    let fp = cache.weights().unwrap();

    // a parameter changes
    let mut first = true;
    sys.stereo.visit_params(&mut |_, p| {
        if first {
            p.data_mut()[0] += 0.25;
            first = false;
        }
    });
    let before = cache.stats();
    let (y0, y1, _) = depths(&mut cache, &mut sys, &b);
    assert_eq!(delta(cache.stats(), before), (0, 4));
    assert_eq!(cache.stats().invalidations, 1);
    assert_ne!(cache.weights().unwrap(), fp);
    assert_eq!(cache.len(), 4, "only the new weights' entries are left");
    assert_ne!(bits(&y0), bits(&z0), "other weights, other depths");
    let (u0, u1) = stereo_depths_uncached(&mut sys, &t, &focal_baseline(&b));
    assert_eq!((bits(&y0), bits(&y1)), (bits(&u0), bits(&u1)));

    // a BatchNorm statistic changes (eval mode reads it)
    let mut first = true;
    sys.stereo.visit_buffers(&mut |_, s| {
        if first {
            s.data_mut()[0] += 0.5;
            first = false;
        }
    });
    let before = cache.stats();
    depths(&mut cache, &mut sys, &b);
    assert_eq!(delta(cache.stats(), before), (0, 4));
    assert_eq!(cache.stats().invalidations, 2);

    // another system with the same weights (a reloaded checkpoint) hits
    let mut twin = build_system(&cfg).unwrap();
    let mut fresh = DepthCache::with_cap_mb(16);
    depths(&mut fresh, &mut twin, &b);
    let mut again = build_system(&cfg).unwrap();
    let before = fresh.stats();
    depths(&mut fresh, &mut again, &b);
    assert_eq!(delta(fresh.stats(), before), (4, 0));
}

#[test]
fn the_cap_is_respected_and_frames_past_it_are_still_served_exactly() {
    let cfg = config();
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, false, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    let eb = DepthCache::entry_bytes(cfg.height, cfg.width);
    assert_eq!(eb, 4 * 64 * 32 + 96);
    let mut cache = DepthCache::new(3 * eb + eb / 2);
    let none = Augment::NONE;
    let b = batch_of(&train, &[(0, none), (1, none)]);
    let (z0, z1, t) = depths(&mut cache, &mut sys, &b);
    assert_eq!(cache.len(), 3);
    assert_eq!(cache.bytes(), 3 * eb);
    assert!(cache.bytes() <= cache.cap_bytes());
    let s = cache.stats();
    assert_eq!((s.misses, s.stored, s.not_stored), (4, 3, 1));
    let (u0, u1) = stereo_depths_uncached(&mut sys, &t, &focal_baseline(&b));
    assert_eq!((bits(&z0), bits(&z1)), (bits(&u0), bits(&u1)));
    // more frames: nothing more is stored, the first ones keep being served
    let c = batch_of(&train, &[(2, none), (3, none)]);
    depths(&mut cache, &mut sys, &c);
    assert_eq!(cache.len(), 3);
    assert!(cache.bytes() <= cache.cap_bytes());
    let before = cache.stats();
    depths(&mut cache, &mut sys, &b);
    assert_eq!(delta(cache.stats(), before), (3, 1));
    // a smaller cap drops what no longer fits
    cache.set_cap_bytes(eb);
    assert!(cache.is_empty() && cache.bytes() == 0);

    // through training's path: the thread's cache follows stereo_cache_mb; 0 turns it off
    let mut c1 = cfg.clone();
    c1.stereo_cache_mb = 1;
    let t = b.to_tensors();
    with_thread_cache(|c| c.clear());
    batch_depths(&mut sys, &b, &t, &c1);
    with_thread_cache(|c| {
        assert_eq!(c.cap_bytes(), 1_000_000);
        assert_eq!(c.len(), 4);
        assert!(c.bytes() <= c.cap_bytes());
    });
    let mut off = cfg.clone();
    off.stereo_cache_mb = 0;
    let (o0, _) = batch_depths(&mut sys, &b, &t, &off);
    assert_eq!(bits(&o0), bits(&z0));
    with_thread_cache(|c| assert!(c.is_empty() && c.cap_bytes() == 0));
}

#[test]
fn ground_truth_depth_does_not_touch_the_cache_and_old_files_get_the_default_cap() {
    let mut cfg = config();
    cfg.use_gt_depth = true;
    let (train, _) = loaders(&cfg, &DataSource::Synthetic, true, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    let b = train.batch(0, 0).unwrap();
    let before = with_thread_cache(|c| c.stats());
    batch_depths(&mut sys, &b, &b.to_tensors(), &cfg);
    assert_eq!(with_thread_cache(|c| c.stats()), before);

    // a configuration file written before the key existed reads with the default
    let text: String = cfg
        .to_toml()
        .lines()
        .filter(|l| !l.starts_with("stereo_cache_mb"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert!(!text.contains("stereo_cache_mb"));
    let back = TrainConfig::from_toml(&text, "old.toml").unwrap();
    assert_eq!(
        back.stereo_cache_mb,
        resflow::train::depth_cache::DEFAULT_STEREO_CACHE_MB
    );
    assert_eq!(TrainConfig::paper().stereo_cache_mb, 1024);
}

/// The metrics log without its wall-clock fields.
fn log_without_seconds(run: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            if let Some(o) = v.as_object_mut() {
                o.remove("seconds");
            }
            v
        })
        .collect()
}

#[test]
fn a_phase1_run_with_the_cache_logs_exactly_the_losses_of_a_run_without_it() {
    let cfg = config(); // flips on: flipped and plain frames both come back over the epochs
    let (train, val) = loaders(&cfg, &DataSource::Synthetic, false, 1).unwrap();
    let opts = RunOptions {
        quiet: true,
        max_steps: 6,
        ..RunOptions::default()
    };
    let mut runs = Vec::new();
    for cap_mb in [0usize, 64] {
        let mut c = cfg.clone();
        c.stereo_cache_mb = cap_mb;
        let dir = tempfile::tempdir().unwrap();
        let mut sys = build_system(&c).unwrap();
        with_thread_cache(|c| *c = DepthCache::new(0));
        let r = run_phase(&mut sys, 1, &c, &train, Some(&val), dir.path(), &opts).unwrap();
        let stats = with_thread_cache(|c| c.stats());
        runs.push((r, log_without_seconds(dir.path()), stats, dir));
    }
    let (uncached, cached) = (&runs[0], &runs[1]);
    assert_eq!(uncached.2, CacheStats::default(), "cap 0: no cache");
    assert!(
        cached.2.hits > 0 && cached.2.misses > 0,
        "the cached run hit: {:?}",
        cached.2
    );
    assert_eq!(cached.0.steps, 6);
    assert_eq!(cached.0.losses, uncached.0.losses);
    assert_eq!(cached.1, uncached.1, "metrics.jsonl differs");
    assert!(
        cached
            .1
            .iter()
            .filter(|v| v.get("validation").is_some())
            .count()
            >= 2,
        "validated after each epoch"
    );
}

/// The validation of phase `phase` as computed before it became one pass:
/// `predict_with_pose` for the flows and the camera motion, then `phase_objective` again for
/// the loss.
fn validate_two_pass(
    sys: &mut ResidualFlowSystem,
    phase: Phase,
    val: &Loader,
    cfg: &TrainConfig,
) -> Result<Validation, RunError> {
    let mut acc = FlowAccumulator::new("val flow", FlowEvalConfig::default());
    let mut acc_rig = FlowAccumulator::new("val rigid flow", FlowEvalConfig::default());
    let (mut loss_sum, mut n_batches) = (0.0, 0usize);
    let (mut pose_t_sum, mut pose_r_sum, mut pose_n) = (0.0, 0.0, 0usize);
    // per sequence: (Σ t_gt·t_pred, Σ ‖t_pred‖²)
    let mut scale_sums: std::collections::BTreeMap<String, (f64, f64)> = Default::default();
    let lc = loss_config(cfg, phase.max(1));
    let photo = photometric(cfg);
    for bi in 0..val.batches_per_epoch() {
        let b = val.batch(0, bi).unwrap();
        let t = b.to_tensors();
        let (h, w) = (b.height, b.width);
        let (z0, z1) = batch_depths(sys, &b, &t, cfg);
        let pred = sys.predict_with_pose(
            &t.left_t,
            &t.right_t,
            &t.left_t1,
            &t.right_t1,
            &t.k,
            &focal_baseline(&b),
            Some((&z0, &z1)),
            if cfg.use_gt_pose {
                t.pose.as_ref()
            } else {
                None
            },
            &lc,
            &photo,
        );
        let l = no_grad(|| {
            sys.posenet.eval();
            sys.resflownet.eval();
            phase_objective(sys, phase, &t, (&z0, &z1), cfg).0.item() as f64
        });
        loss_sum += l;
        n_batches += 1;
        if let Some(gt) = &b.pose {
            let est = resflow::geometry::pose_vecs_to_isometries(&pred.pose);
            for ((e, g), meta) in est.iter().zip(gt).zip(&b.meta) {
                let g = resflow::geometry::matrix4_to_isometry(g);
                let s = scale_sums.entry(meta.group.clone()).or_default();
                s.0 += g.translation.vector.dot(&e.translation.vector);
                s.1 += e.translation.vector.norm_squared();
                pose_t_sum += (e.translation.vector - g.translation.vector).norm();
                pose_r_sum += (g.rotation.inverse() * e.rotation).angle().to_degrees();
                pose_n += 1;
            }
        }
        let (gt, valid) = (b.flow.as_ref().unwrap(), b.flow_valid.as_ref().unwrap());
        let n = h * w;
        for i in 0..b.batch_size {
            let flow = if phase == 1 {
                &pred.rigid_flow
            } else {
                &pred.total_flow
            };
            let f = &flow.data()[i * 2 * n..(i + 1) * 2 * n];
            let r = &pred.rigid_flow.data()[i * 2 * n..(i + 1) * 2 * n];
            let g = &gt[i * 2 * n..(i + 1) * 2 * n];
            let vm: Vec<bool> = valid[i * n..(i + 1) * n].iter().map(|v| *v > 0.5).collect();
            let obj = b.obj_map.as_ref().map(|o| &o[i * n..(i + 1) * n]);
            let gv = FlowView {
                width: w,
                height: h,
                u: &g[..n],
                v: &g[n..],
                valid: Some(&vm),
            };
            acc.add(&FlowView::dense(w, h, &f[..n], &f[n..]), &gv, obj)
                .unwrap();
            acc_rig
                .add(&FlowView::dense(w, h, &r[..n], &r[n..]), &gv, obj)
                .unwrap();
        }
    }
    set_trainable(sys, phase, cfg);
    let pooled = |m: &resflow::eval::flow::FlowMetrics| {
        let r = m.all.as_ref().unwrap();
        (r.kitti_pooled.epe, r.kitti_pooled.outlier_percent)
    };
    let (epe, fl) = pooled(&acc.metrics());
    let (epe_rigid, _) = pooled(&acc_rig.metrics());
    let fl_of = |r: &Option<resflow::eval::stats::RegionMetrics>| {
        r.as_ref().map(|r| r.kitti_pooled.outlier_percent)
    };
    Ok(Validation {
        epe,
        fl,
        epe_rigid,
        fl_fg: fl_of(&acc.metrics().foreground),
        fl_bg: fl_of(&acc.metrics().background),
        fl_fg_rigid: fl_of(&acc_rig.metrics().foreground),
        loss: loss_sum / n_batches as f64,
        disp_epe: 0.0,
        pose_t_err: (pose_n > 0).then(|| pose_t_sum / pose_n as f64),
        pose_r_err_deg: (pose_n > 0).then(|| pose_r_sum / pose_n as f64),
        pose_scale_per_sequence: scale_sums
            .into_iter()
            .map(|(k, (gp, pp))| (k, gp / pp))
            .collect(),
    })
}

/// The per-sequence motion scales of two validations: the same sequences, one scale each
/// (there is ground-truth motion in the synthetic validation split), equal to rounding.
fn same_scales(new: &Validation, old: &Validation) {
    assert!(!new.pose_scale_per_sequence.is_empty(), "{new:?}");
    assert_eq!(
        new.pose_scale_per_sequence.keys().collect::<Vec<_>>(),
        old.pose_scale_per_sequence.keys().collect::<Vec<_>>()
    );
    for (k, a) in &new.pose_scale_per_sequence {
        let b = old.pose_scale_per_sequence[k];
        assert!(
            a.is_finite() && (a - b).abs() <= 1e-6 * b.abs().max(1.0),
            "sequence {k}: scale {a} vs {b}"
        );
    }
}

fn figures(v: &Validation) -> [Option<u64>; 10] {
    [
        v.fl_fg.map(f64::to_bits),
        v.fl_bg.map(f64::to_bits),
        v.fl_fg_rigid.map(f64::to_bits),
        Some(v.epe.to_bits()),
        Some(v.fl.to_bits()),
        Some(v.epe_rigid.to_bits()),
        Some(v.loss.to_bits()),
        Some(v.disp_epe.to_bits()),
        v.pose_t_err.map(f64::to_bits),
        v.pose_r_err_deg.map(f64::to_bits),
    ]
}

/// Without pose refinement (the paper), bit for bit the figures of the former two-pass
/// validation where PoseNet trains (phases 1 and 3) or the true motion is used; to rounding
/// where PoseNet is frozen (phase 2: each pair's motion computed alone, as the pose cache
/// does). With it (the `demo` and `cpu-small` presets), the loss is still bit for bit;
/// the camera motion of the flows and pose errors is now the losses' own
/// `PoseNet + sg(refined − PoseNet)`, whose value is the refined pose up to f32 rounding
/// (the former second pass used the refined pose itself), so those agree to rounding.
#[test]
fn one_pass_validation_gives_the_figures_of_the_two_pass_computation() {
    let mut refined = config();
    refined.val_fraction = 0.5; // 3 validation pairs: a full batch and a last one of 1
    refined.resflownet_zero_init = false; // a residual flow that is not zero
    assert!(refined.pose_refinement().is_some(), "the demo's refinement");
    let mut cfg = refined.clone();
    cfg.pose_refine_iterations = 0;
    cfg.pose_distill = 0.0;
    let (train, val) = loaders(&cfg, &DataSource::Synthetic, false, 1).unwrap();
    let mut sys = build_system(&cfg).unwrap();
    // PoseNet and ResFlowNet a few steps away from their initialisation
    let dir = tempfile::tempdir().unwrap();
    let quiet = |n| RunOptions {
        quiet: true,
        max_steps: n,
        no_validation: true,
        ..RunOptions::default()
    };
    run_phase(&mut sys, 1, &cfg, &train, None, dir.path(), &quiet(2)).unwrap();
    run_phase(&mut sys, 2, &cfg, &train, None, dir.path(), &quiet(2)).unwrap();
    let mut gt_pose = cfg.clone();
    gt_pose.use_gt_pose = true;
    for (phase, use_residual, c) in [
        (1u8, false, &cfg),
        (2, true, &cfg),
        (2, false, &cfg), // a phase-1 system validated as phase 2: F^res = 0
        (3, true, &cfg),
        (3, true, &gt_pose),
    ] {
        set_trainable(&mut sys, phase, c);
        sys.use_residual = use_residual;
        let old = validate_two_pass(&mut sys, phase, &val, c).unwrap();
        set_trainable(&mut sys, phase, c);
        sys.use_residual = use_residual;
        let new = validate(&mut sys, phase, &val, c).unwrap();
        if c.trains_posenet(phase) || c.use_gt_pose {
            assert_eq!(
                figures(&new),
                figures(&old),
                "phase {phase} (use_residual {use_residual}, gt pose {}): {new:?} vs {old:?}",
                c.use_gt_pose
            );
        } else {
            // a frozen PoseNet runs on each pair alone (`train::pose_cache`), the former
            // second pass on the batch: the same motion up to the kernels' batch-size rounding
            for (a, b) in figures(&new).iter().zip(figures(&old)) {
                let (a, b) = (a.map(f64::from_bits), b.map(f64::from_bits));
                assert_eq!(a.is_some(), b.is_some());
                if let (Some(a), Some(b)) = (a, b) {
                    assert!(
                        (a - b).abs() <= 1e-6 * a.abs().max(1.0),
                        "phase {phase} (frozen PoseNet, use_residual {use_residual}): {new:?} vs {old:?}"
                    );
                }
            }
        }
        assert!(new.epe.is_finite() && new.loss.is_finite());
        // the generator's object maps split Fl into the moving cars and the static scene; in
        // phase 1 (and with F^res = 0) the validated flow is the rigid flow
        let (fg, bg, fg_rigid) = (
            new.fl_fg.unwrap(),
            new.fl_bg.unwrap(),
            new.fl_fg_rigid.unwrap(),
        );
        assert!(
            fg.is_finite() && bg.is_finite() && fg_rigid.is_finite(),
            "{new:?}"
        );
        if phase == 1 || !use_residual {
            assert_eq!(fg.to_bits(), fg_rigid.to_bits());
        }
        same_scales(&new, &old);
        if phase >= 2 && use_residual {
            assert!(
                (new.epe - new.epe_rigid).abs() > 1e-6,
                "the residual flow is in the figures"
            );
        }
    }
    // with pose refinement
    let mut sys = build_system(&refined).unwrap();
    for phase in [1u8, 3] {
        set_trainable(&mut sys, phase, &refined);
        let old = validate_two_pass(&mut sys, phase, &val, &refined).unwrap();
        set_trainable(&mut sys, phase, &refined);
        let new = validate(&mut sys, phase, &val, &refined).unwrap();
        assert_eq!(new.loss.to_bits(), old.loss.to_bits(), "phase {phase} loss");
        same_scales(&new, &old);
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(1.0);
        for (what, a, b) in [
            ("epe", new.epe, old.epe),
            ("fl", new.fl, old.fl),
            ("epe_rigid", new.epe_rigid, old.epe_rigid),
            (
                "pose_t_err",
                new.pose_t_err.unwrap(),
                old.pose_t_err.unwrap(),
            ),
            (
                "pose_r_err_deg",
                new.pose_r_err_deg.unwrap(),
                old.pose_r_err_deg.unwrap(),
            ),
        ] {
            assert!(
                close(a, b),
                "phase {phase} with refinement: {what} {a} vs {b}"
            );
        }
    }
}

#[test]
fn bench_phase_steps_give_one_row_each_and_the_help_names_them() {
    use resflow::models::bench::{BenchNets, BenchOptions};
    let opts = BenchOptions {
        resolutions: vec![(64, 32)],
        batch: 2,
        warmup: 0,
        iters: 1,
        only: None,
        nets: BenchNets::tiny(),
        seed: 0,
    };
    let rows = resflow::train::bench::phase_step_rows(&opts);
    let names: Vec<&str> = rows.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "phase1_step",
            "phase1_step_nocache",
            "phase2_step",
            "phase2_step_nocache"
        ]
    );
    assert!(
        rows.iter()
            .all(|r| r.resolution == "64x32" && r.median_ms > 0.0 && r.min_ms <= r.median_ms)
    );
    assert_eq!(resflow::tensor::tape_len::<f32>(), 0, "a step left a graph");
    let only = BenchOptions {
        only: Some(vec!["phase2_step_nocache".into()]),
        ..opts
    };
    let rows = resflow::train::bench::phase_step_rows(&only);
    assert_eq!(rows.len(), 1);
    assert_eq!(rows[0].name, "phase2_step_nocache");

    use clap::CommandFactory;
    let mut cli = resflow::cli::args::Cli::command();
    let help = cli
        .find_subcommand_mut("bench")
        .unwrap()
        .render_help()
        .to_string();
    for w in [
        "posenet_fwd",
        "stereo_fwd",
        "phase1_step",
        "phase1_step_nocache",
        "phase2_step",
        "phase2_step_nocache",
        "phase3_step",
    ] {
        assert!(help.contains(w), "bench --help does not name {w}:\n{help}");
    }
}
