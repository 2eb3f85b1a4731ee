//! Frame-skip sampling: with `frame_skip_max = K` the loader's pairs are `(t, t+k)`, `k`
//! uniform in `1..=K` and a pure function of `(seed, epoch, item)`; a synthetic pair's ground
//! truth is that of the span (the camera motion is the composition of the `k` per-frame
//! motions, the flow warps `I_{t+k}` onto `I_t`, the disparity at `t+k` is the frame's own);
//! frame sequences join consecutive pairs; `K = 1` gives exactly the old batches; the
//! training configuration's keys reach the training loader only.

use std::collections::BTreeSet;

use resflow::data::kitti::relative_pose;
use resflow::data::loader::{
    Augment, Batch, Dataset, Loader, LoaderConfig, Source, augmented_pose,
};
use resflow::data::synth::{Scene, SpeedProfile, SynthConfig, generate, render_pair_skip, verify};
use resflow::data::{DataError, Pose};

fn synth_cfg(profile: SpeedProfile) -> SynthConfig {
    SynthConfig {
        width: 96,
        height: 32,
        seed: 4,
        speed_profile: profile,
        ..SynthConfig::default()
    }
}

fn synth_loader(profile: SpeedProfile, pairs: usize, k: usize, cache: bool) -> Loader {
    let ds = Dataset::open(&[Source::Synthetic {
        config: synth_cfg(profile),
        pairs,
        cache,
    }])
    .unwrap();
    Loader::new(
        ds,
        LoaderConfig {
            width: 96,
            height: 32,
            batch_size: 2,
            seed: 9,
            with_gt: true,
            frame_skip_max: k,
            ..LoaderConfig::default()
        },
    )
    .unwrap()
}

/// `T_{k−1,k}·…·T_{0,1}` of pair `index`'s scene (the per-frame camera motions, composed).
fn composed_motion(cfg: &SynthConfig, index: u64, k: usize) -> Pose {
    let scene = Scene::random(cfg, &mut cfg.pair_rng(index), 2);
    let c = |n: usize| scene.camera.pose(n as f64).to_homogeneous();
    (0..k).fold(Pose::identity(), |acc, n| {
        relative_pose(&c(n), &c(n + 1)) * acc
    })
}

#[test]
fn skipped_pairs_cover_1_to_k_and_carry_the_composed_motion() {
    let cfg = synth_cfg(SpeedProfile::Varied);
    let l = synth_loader(SpeedProfile::Varied, 6, 3, false);
    let mut seen = BTreeSet::new();
    let mut checked = 0;
    for epoch in 0..2 {
        for b in 0..l.batches_per_epoch() {
            let batch = l.batch(epoch, b).unwrap();
            assert_eq!(batch, l.batch(epoch, b).unwrap(), "not a pure function");
            let poses = batch.pose.as_ref().expect("synthetic pairs have poses");
            for (s, m) in batch.meta.iter().enumerate() {
                let k = m.frame_skip;
                assert!((1..=3).contains(&k), "k = {k}");
                assert_eq!(k, l.frame_skip_for(epoch, m.item));
                seen.insert(k);
                let want = augmented_pose(
                    &composed_motion(&cfg, m.item as u64, k),
                    cfg.baseline,
                    &m.augment,
                );
                let err = (poses[s] - want).abs().max();
                println!(
                    "epoch {epoch} batch {b} item {} k {k} {:?}: |ΔT| {err:.1e}, forward {:.3} m",
                    m.item,
                    (m.augment.flip, m.augment.reverse),
                    want.fixed_view::<3, 1>(0, 3).norm()
                );
                assert!(err < 1e-5, "item {} k {k}: {err}", m.item);
                checked += 1;
            }
        }
    }
    assert_eq!(seen, BTreeSet::from([1, 2, 3]), "drawn k values {seen:?}");
    assert_eq!(checked, 12);
}

#[test]
fn a_skipped_synthetic_pair_has_the_ground_truth_of_its_span() {
    for profile in [SpeedProfile::Constant, SpeedProfile::Varied] {
        let cfg = synth_cfg(profile);
        let l = synth_loader(profile, 2, 3, true);
        let s = l.load_skip(1, &Augment::NONE, 3).unwrap();
        assert_eq!(s.meta.frame_skip, 3);
        let p = render_pair_skip(&cfg, 1, 3).unwrap();
        // Images and disparity at 0 and 3 are the frames' own (the loader's size is the
        // source size here, so nothing is resampled).
        assert_eq!(s.left_t, p.left[0].image);
        assert_eq!(s.right_t1, p.right[1].image);
        assert_eq!(s.disp_t1.as_ref().unwrap().disp, p.left[1].disp_occ.disp);
        assert!((p.frame_interval - 0.3).abs() < 1e-12);
        let t = s.pose.unwrap();
        assert!((t - composed_motion(&cfg, 1, 3)).abs().max() < 1e-9);
        // The flow over the span warps I_{t+3} onto I_t far better than zero flow, and
        // better than the one-frame flow does.
        let f = s.flow.as_ref().unwrap();
        let c = verify::flow_warp_check(&s.left_t, &s.left_t1, f);
        let one = l.load_skip(1, &Augment::NONE, 1).unwrap();
        let c1 = verify::flow_warp_check(&s.left_t, &s.left_t1, one.flow.as_ref().unwrap());
        println!("{profile:?}: k = 3 flow MAE {c:?}; the k = 1 flow on it: {c1:?}");
        assert!(c.mae_gt < 0.5 * c.mae_zero, "{c:?}");
        assert!(c.mean_flow > c1.mean_flow || c.mae_gt < c1.mae_gt);
        // The cache keeps (pair, k) apart, and its copies equal fresh renders.
        let again = l.load_skip(1, &Augment::NONE, 3).unwrap();
        assert_eq!(again.left_t1, s.left_t1);
        assert_eq!(
            one.left_t1,
            render_pair_skip(&cfg, 1, 1).unwrap().left[1].image
        );
        assert_ne!(one.left_t1, s.left_t1);
    }
}

#[test]
fn frame_skip_1_gives_the_batches_of_a_loader_without_it() {
    let plain = {
        let ds = Dataset::open(&[Source::Synthetic {
            config: synth_cfg(SpeedProfile::Constant),
            pairs: 6,
            cache: false,
        }])
        .unwrap();
        // Built without naming the option (its default).
        Loader::new(
            ds,
            LoaderConfig {
                width: 48,
                height: 16,
                batch_size: 2,
                seed: 9,
                with_gt: true,
                ..LoaderConfig::default()
            },
        )
        .unwrap()
    };
    assert_eq!(plain.config().frame_skip_max, 1);
    let one = synth_loader(SpeedProfile::Constant, 6, 1, false);
    let three = synth_loader(SpeedProfile::Constant, 6, 3, false);
    for epoch in 0..2 {
        for b in 0..plain.batches_per_epoch() {
            let batch = plain.batch(epoch, b).unwrap();
            // The batch as the loader assembled it before frame skipping existed.
            let items = &plain.order(epoch)[2 * b..2 * b + 2];
            let old: Vec<_> = items
                .iter()
                .map(|&i| plain.load_with(i, &plain.augment_for(epoch, i)).unwrap())
                .collect();
            assert_eq!(batch, Batch::from_samples(&old, true));
            assert!(batch.meta.iter().all(|m| m.frame_skip == 1));
            // K = 1 named explicitly, at the other size: the same items and augmentations; with
            // K = 3 too (skipping draws from a stream of its own), and its k = 1 samples are
            // the K = 1 ones.
            let (b1, b3) = (one.batch(epoch, b).unwrap(), three.batch(epoch, b).unwrap());
            assert!(b1.meta.iter().all(|m| m.frame_skip == 1));
            for s in 0..2 {
                assert_eq!(
                    (b1.meta[s].item, b1.meta[s].augment),
                    (batch.meta[s].item, batch.meta[s].augment)
                );
                assert_eq!(
                    (b3.meta[s].item, b3.meta[s].augment),
                    (b1.meta[s].item, b1.meta[s].augment)
                );
                if b3.meta[s].frame_skip == 1 {
                    let n = 3 * 32 * 96;
                    assert_eq!(
                        b3.left_t1[s * n..(s + 1) * n],
                        b1.left_t1[s * n..(s + 1) * n]
                    );
                    assert_eq!(b3.pose.as_ref().unwrap()[s], b1.pose.as_ref().unwrap()[s]);
                }
            }
        }
    }
}

#[test]
fn frame_sequences_join_consecutive_pairs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        width: 64,
        height: 32,
        pairs: 1,
        sequences: 1,
        frames: 5,
        sequence_ground_truth: false,
        ..SynthConfig::default()
    };
    generate(&cfg, dir.path(), false).unwrap();
    let odo = Dataset::open(&[Source::Odometry {
        root: dir.path().to_path_buf(),
        sequences: vec![],
    }])
    .unwrap();
    assert_eq!(odo.len(), 4);
    // Item i (frames i → i+1) reaches frame 4 at most.
    let avail: Vec<usize> = (0..4).map(|i| odo.available_skip(i, 3)).collect();
    assert_eq!(avail, [3, 3, 2, 1]);
    let l = Loader::new(
        odo,
        LoaderConfig {
            width: 64,
            height: 32,
            batch_size: 1,
            frame_skip_max: 3,
            ..LoaderConfig::default()
        },
    )
    .unwrap();
    let s = l.load_skip(0, &Augment::NONE, 3).unwrap();
    assert_eq!(s.left_t, l.load_with(0, &Augment::NONE).unwrap().left_t);
    let last = l.load_with(2, &Augment::NONE).unwrap();
    assert_eq!((s.left_t1, s.right_t1), (last.left_t1, last.right_t1));
    assert!(s.pose.is_none() && s.flow.is_none());
    assert!(matches!(
        l.dataset().load_raw_skip(3, 2, false),
        Err(DataError::Config(_))
    ));
    // The loader shortens k near the sequence's end; every k it gives is loadable.
    for epoch in 0..4 {
        for item in 0..4 {
            let k = l.frame_skip_for(epoch, item);
            assert!(k >= 1 && k <= 4 - item, "item {item}: k {k}");
        }
        assert!(l.epoch(epoch).all(|b| b.is_ok()));
    }
    // A KITTI-2015-layout pair has no further frames.
    let sf = Dataset::open(&[Source::SceneFlow {
        root: dir.path().to_path_buf(),
    }])
    .unwrap();
    assert_eq!(sf.available_skip(0, 3), 1);
    assert!(matches!(
        sf.load_raw_skip(0, 2, true),
        Err(DataError::Config(_))
    ));
}

#[test]
fn bad_frame_skips_are_typed_errors() {
    for k in [0, 17] {
        let ds = Dataset::open(&[Source::Synthetic {
            config: synth_cfg(SpeedProfile::Constant),
            pairs: 2,
            cache: false,
        }])
        .unwrap();
        let r = Loader::new(
            ds,
            LoaderConfig {
                frame_skip_max: k,
                ..LoaderConfig::default()
            },
        );
        assert!(matches!(r, Err(DataError::Config(_))), "frame_skip_max {k}");
    }
    let cfg = synth_cfg(SpeedProfile::Constant);
    for k in [0, 17] {
        assert!(matches!(
            render_pair_skip(&cfg, 0, k),
            Err(DataError::Config(_))
        ));
    }
}

#[test]
fn training_config_keys_reach_the_training_loader_only() {
    use resflow::train::TrainConfig;
    use resflow::train::runner::{DataSource, loaders, synth_config};
    for name in ["demo", "cpu-small", "paper"] {
        let c = TrainConfig::preset(name).unwrap();
        assert_eq!(c.synth_speed_profile, SpeedProfile::Constant, "{name}");
        assert_eq!(c.frame_skip_max, 1, "{name}");
        // A file written before these keys existed reads the same.
        // (the top-level keys only: a phase section's own drive is a later key of its own)
        let mut top = true;
        let text: String = c
            .to_toml()
            .lines()
            .filter(|l| {
                top &= !l.starts_with('[');
                let key = l.split('=').next().unwrap_or("").trim();
                !top || (key != "synth_speed_profile" && key != "frame_skip_max")
            })
            .map(|l| format!("{l}\n"))
            .collect();
        let top_level = text.split("\n[").next().unwrap();
        assert!(
            !top_level.contains("frame_skip_max") && !top_level.contains("synth_speed_profile")
        );
        assert_eq!(TrainConfig::from_toml(&text, "old.toml").unwrap(), c);
    }
    let text = TrainConfig::demo()
        .to_toml()
        .replace(
            "synth_speed_profile = \"constant\"",
            "synth_speed_profile = \"varied\"",
        )
        .replace("frame_skip_max = 1", "frame_skip_max = 3");
    let c = TrainConfig::from_toml(&text, "new.toml").unwrap();
    assert_eq!(c.synth_speed_profile, SpeedProfile::Varied);
    assert_eq!(synth_config(&c, 1).speed_profile, SpeedProfile::Varied);
    let (train, val) = loaders(&c, &DataSource::Synthetic, false, 1).unwrap();
    assert_eq!(train.config().frame_skip_max, 3);
    assert_eq!(val.config().frame_skip_max, 1);
    let bad = TrainConfig {
        frame_skip_max: 0,
        ..c
    };
    assert!(loaders(&bad, &DataSource::Synthetic, false, 1).is_err());
}

/// A phase section's `synth_speed_profile` overrides the top-level one for that phase only
/// (the stereo pre-training, phase 0, has no section and follows the top level), survives the
/// TOML round trip, and gives that phase loaders of its own drive: other camera motions for
/// the same seed and pair indices.
#[test]
fn a_phase_trains_on_its_own_drive() {
    use resflow::train::TrainConfig;
    use resflow::train::runner::{DataSource, PhaseData, synth_config};
    let mut c = TrainConfig::demo();
    c.synth_sequences = 2;
    c.synth_frames = 4;
    c.phase1.synth_speed_profile = Some(SpeedProfile::Varied);
    let back = TrainConfig::from_toml(&c.to_toml(), "phases.toml").unwrap();
    assert_eq!(back, c);
    assert!(c.to_toml().contains("synth_speed_profile = \"varied\""));
    for (phase, want) in [
        (0, SpeedProfile::Constant),
        (1, SpeedProfile::Varied),
        (2, SpeedProfile::Constant),
        (3, SpeedProfile::Constant),
    ] {
        assert_eq!(c.speed_profile(phase), want, "phase {phase}");
        assert_eq!(synth_config(&c, phase).speed_profile, want, "phase {phase}");
    }
    let mut data = PhaseData::new(DataSource::Synthetic, true);
    let first_motions = |l: &Loader| -> Vec<nalgebra::Matrix4<f64>> {
        (0..l.dataset().len().min(4))
            .map(|i| l.load_with(i, &Augment::NONE).unwrap().pose.unwrap())
            .collect()
    };
    let p1 = first_motions(data.get(&c, 1).unwrap().0);
    let p2 = first_motions(data.get(&c, 2).unwrap().0);
    let p3 = first_motions(data.get(&c, 3).unwrap().0);
    assert_eq!(p2, p3, "phases 2 and 3 share the constant drive");
    assert_ne!(p1, p2, "phase 1's varied drive moves the rig differently");
}
