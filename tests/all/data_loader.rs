//! Loader: stereo-aware flips keep disparities positive and consistent, time reversal swaps
//! the flow's direction, batches are deterministic per seed, splits never share a group.

use resflow::data::loader::{Augment, Batch, ColorJitter, Dataset, Loader, LoaderConfig, Source};
use resflow::data::synth::{SynthConfig, generate, verify};
use resflow::data::{CxRule, DataError, ImageF32};

fn synth_source(pairs: usize) -> Source {
    synth_source_cached(pairs, false)
}

fn synth_source_cached(pairs: usize, cache: bool) -> Source {
    Source::Synthetic {
        cache,
        config: SynthConfig {
            width: 96,
            height: 32,
            seed: 4,
            ..SynthConfig::default()
        },
        pairs,
    }
}

fn loader(w: usize, h: usize, seed: u64) -> Loader {
    let ds = Dataset::open(&[synth_source(6)]).unwrap();
    let cfg = LoaderConfig {
        width: w,
        height: h,
        batch_size: 2,
        seed,
        with_gt: true,
        ..LoaderConfig::default()
    };
    Loader::new(ds, cfg).unwrap()
}

#[test]
fn flipped_and_swapped_pair_keeps_positive_matching_disparity() {
    for (w, h) in [(96, 32), (48, 16)] {
        let l = loader(w, h, 0);
        let plain = l.load_with(1, &Augment::NONE).unwrap();
        let flip = Augment {
            flip: true,
            ..Augment::NONE
        };
        let s = l.load_with(1, &flip).unwrap();
        // New left = mirrored old right, and vice versa; cx → W − 1 − cx.
        assert_eq!(s.left_t, plain.right_t.flip_horizontal());
        assert_eq!(s.right_t1, plain.left_t1.flip_horizontal());
        assert!((s.calib.cx - ((w - 1) as f64 - plain.calib.cx)).abs() < 1e-12);
        let d = s.disp.as_ref().unwrap();
        assert!(d.valid_count() > w * h / 2);
        assert!(
            d.disp.iter().zip(&d.valid).all(|(v, ok)| !ok || *v > 0.0),
            "non-positive disparity"
        );
        let c = verify::stereo_warp_check(&s.left_t, &s.right_t, d);
        let c0 =
            verify::stereo_warp_check(&plain.left_t, &plain.right_t, plain.disp.as_ref().unwrap());
        println!(
            "{w}x{h}: flipped stereo MAE gt {:.4} zero {:.4}; unflipped {:.4} {:.4}",
            c.mae_gt, c.mae_zero, c0.mae_gt, c0.mae_zero
        );
        // Far better than zero disparity, flipped or not.
        assert!(c.mae_gt < 0.5 * c.mae_zero, "{c:?}");
        assert!(c0.mae_gt < 0.5 * c0.mae_zero, "{c0:?}");
        // Left-right consistency across the flip: new-left pixel x' is old-right pixel
        // x_R = W−1−x'; its point is at x_L = x_R + d in the old left image, whose own
        // disparity there must be d again (except where the point is hidden from the left).
        let d0 = plain.disp.as_ref().unwrap();
        let (mut agree, mut total) = (0, 0);
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                if !d.valid[i] {
                    continue;
                }
                let xl = ((w - 1 - x) as f32 + d.disp[i]).round() as usize;
                if xl >= w || !d0.valid[y * w + xl] {
                    continue;
                }
                total += 1;
                if (d0.disp[y * w + xl] - d.disp[i]).abs() < 0.5 {
                    agree += 1;
                }
            }
        }
        println!("{w}x{h}: left-right consistent {agree}/{total}");
        assert!(agree as f64 > 0.8 * total as f64 && total > w * h / 2);
        // The flipped sample's flow (the right camera's, mirrored; occluded pixels included)
        // also warps its images.
        let f = verify::flow_warp_check(&s.left_t, &s.left_t1, s.flow.as_ref().unwrap());
        assert!(f.mae_gt < 0.6 * f.mae_zero, "{f:?}");
    }
}

#[test]
fn time_reversal_swaps_flow_direction() {
    let l = loader(96, 32, 0);
    let fwd = l.load_with(2, &Augment::NONE).unwrap();
    let rev = l
        .load_with(
            2,
            &Augment {
                reverse: true,
                ..Augment::NONE
            },
        )
        .unwrap();
    assert_eq!(rev.left_t, fwd.left_t1);
    assert_eq!(rev.right_t1, fwd.right_t);
    let (f, b) = (fwd.flow.as_ref().unwrap(), rev.flow.as_ref().unwrap());
    // Forward–backward: F_fwd(p) + F_bwd(p + F_fwd(p)) ≈ 0 where both are defined.
    let w = f.width;
    let (mut resid, mut mags) = (Vec::new(), Vec::new());
    for y in 0..f.height {
        for x in 0..w {
            let i = y * w + x;
            if !f.valid[i] {
                continue;
            }
            let (qx, qy) = ((x as f32 + f.u[i]).round(), (y as f32 + f.v[i]).round());
            if qx < 0.0 || qy < 0.0 || qx >= w as f32 || qy >= f.height as f32 {
                continue;
            }
            let j = qy as usize * w + qx as usize;
            if b.valid[j] {
                resid.push(((f.u[i] + b.u[j]).powi(2) + (f.v[i] + b.v[j]).powi(2)).sqrt());
                mags.push((f.u[i].powi(2) + f.v[i].powi(2)).sqrt());
            }
        }
    }
    resid.sort_by(|a, b| a.partial_cmp(b).unwrap());
    mags.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let (mr, mm) = (resid[resid.len() / 2], mags[mags.len() / 2]);
    println!("median |F_fwd + F_bwd| {mr:.3} px vs median |F_fwd| {mm:.3} px");
    assert!(mr < 0.25 * mm && mr < 0.3, "{mr} vs {mm}");
    // The reversed flow (occluded pixels included) warps the reversed images.
    let c = verify::flow_warp_check(&rev.left_t, &rev.left_t1, b);
    assert!(c.mae_gt < 0.6 * c.mae_zero, "{c:?}");
}

#[test]
fn same_seed_same_batches() {
    let collect = |seed: u64, epoch: u64| -> Vec<Batch> {
        loader(48, 16, seed)
            .epoch(epoch)
            .collect::<Result<Vec<_>, _>>()
            .unwrap()
    };
    let a = collect(7, 0);
    assert_eq!(a.len(), 3);
    assert_eq!(a, collect(7, 0));
    assert_ne!(a, collect(8, 0));
    let e1 = collect(7, 1);
    assert_ne!(
        a.iter().map(|b| b.meta.clone()).collect::<Vec<_>>(),
        e1.iter().map(|b| b.meta.clone()).collect::<Vec<_>>()
    );
    // Background batches equal the ones built on the calling thread, and a cached source
    // gives the same batches in every epoch as rendering afresh.
    assert_eq!(a[1], loader(48, 16, 7).batch(0, 1).unwrap());
    let ds = Dataset::open(&[synth_source_cached(6, true)]).unwrap();
    let cfg = LoaderConfig {
        width: 48,
        height: 16,
        batch_size: 2,
        seed: 7,
        with_gt: true,
        ..LoaderConfig::default()
    };
    let cached = Loader::new(ds, cfg).unwrap();
    for epoch in [0, 1, 0] {
        let b: Vec<Batch> = cached.epoch(epoch).collect::<Result<_, _>>().unwrap();
        assert_eq!(b, collect(7, epoch));
    }
}

#[test]
fn batch_layout_and_intrinsics_scaling() {
    let l = loader(48, 16, 3);
    let b = l.batch(0, 0).unwrap();
    assert_eq!(b.image_shape(), [2, 3, 16, 48]);
    assert_eq!(b.left_t.len(), 2 * 3 * 16 * 48);
    assert_eq!(b.k.len(), 18);
    assert_eq!(b.disp.as_ref().unwrap().len(), 2 * 16 * 48);
    assert_eq!(b.flow.as_ref().unwrap().len(), 2 * 2 * 16 * 48);
    let t = b.to_tensors();
    assert_eq!(t.left_t.shape(), &[2, 3, 16, 48]);
    assert_eq!(t.right_t1.to_vec(), b.right_t1);
    assert_eq!(t.k.shape(), &[2, 3, 3]);
    assert_eq!(t.baseline.shape(), &[2]);
    assert_eq!(t.flow.as_ref().unwrap().shape(), &[2, 2, 16, 48]);
    assert_eq!(t.disp_valid.as_ref().unwrap().shape(), &[2, 1, 16, 48]);
    let src = SynthConfig {
        width: 96,
        height: 32,
        ..SynthConfig::default()
    }
    .calib();
    for (s, m) in b.meta.iter().enumerate() {
        let k = &b.k[9 * s..9 * s + 9];
        assert_eq!(k[0], (src.fx * 0.5) as f32);
        let cx = 0.5 * (src.cx + 0.5) - 0.5;
        let cx = if m.augment.flip { 47.0 - cx } else { cx };
        assert!((k[2] as f64 - cx).abs() < 1e-4, "{} vs {cx}", k[2]);
        assert_eq!(k[8], 1.0);
        assert_eq!(b.baseline[s], 0.54);
    }
    // SfMLearner's rule is available.
    let ds = Dataset::open(&[synth_source(2)]).unwrap();
    let cfg = LoaderConfig {
        width: 48,
        height: 16,
        cx_rule: CxRule::SfmLearner,
        batch_size: 1,
        ..LoaderConfig::default()
    };
    let s = Loader::new(ds, cfg)
        .unwrap()
        .load_with(0, &Augment::NONE)
        .unwrap();
    assert!((s.calib.cx - 0.5 * src.cx).abs() < 1e-12);
}

#[test]
fn colour_jitter_is_shared_by_the_four_images() {
    let ds = Dataset::open(&[synth_source(2)]).unwrap();
    let cfg = LoaderConfig {
        width: 96,
        height: 32,
        batch_size: 1,
        color_jitter: Some(ColorJitter::default()),
        ..LoaderConfig::default()
    };
    let l = Loader::new(ds, cfg).unwrap();
    let a = l.augment_for(0, 0);
    let j = a.jitter.expect("jitter drawn");
    assert!((0.8..=1.2).contains(&j.brightness));
    let s = l
        .load_with(
            0,
            &Augment {
                flip: false,
                reverse: false,
                jitter: Some(j),
            },
        )
        .unwrap();
    let p = l.load_with(0, &Augment::NONE).unwrap();
    // One colour transform for all four: equal input pixels stay equal across images.
    let mut pairs = 0;
    for i in 0..p.left_t.data.len() {
        if p.left_t.data[i] == p.left_t1.data[i] {
            assert_eq!(s.left_t.data[i], s.left_t1.data[i]);
            pairs += 1;
        }
    }
    assert!(pairs > 0);
    assert_ne!(s.left_t, p.left_t);
}

#[test]
fn split_never_shares_a_group() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        width: 64,
        height: 32,
        pairs: 4,
        sequences: 2,
        frames: 3,
        ..SynthConfig::default()
    };
    generate(&cfg, dir.path(), false).unwrap();
    let ds = Dataset::open(&[
        Source::SceneFlow {
            root: dir.path().to_path_buf(),
        },
        Source::Odometry {
            root: dir.path().to_path_buf(),
            sequences: vec![],
        },
    ])
    .unwrap();
    assert_eq!(ds.len(), 4 + 2 * 2);
    assert_eq!(ds.groups().len(), 6);
    for seed in 0..5 {
        let (train, val) = ds.split(0.34, seed).unwrap();
        assert_eq!(train.len() + val.len(), ds.len());
        let (tg, vg) = (train.groups(), val.groups());
        assert!(!vg.is_empty() && !tg.is_empty());
        assert!(
            tg.iter().all(|g| !vg.contains(g)),
            "seed {seed}: shared group"
        );
    }
    // Same seed, same split; both odometry pairs of a sequence travel together.
    let (a, _) = ds.split(0.5, 1).unwrap();
    let (b, _) = ds.split(0.5, 1).unwrap();
    assert_eq!(a.groups(), b.groups());
    let one = Dataset::open(&[Source::Odometry {
        root: dir.path().to_path_buf(),
        sequences: vec!["00".into()],
    }])
    .unwrap();
    assert!(matches!(one.split(0.5, 0), Err(DataError::Config(_))));
    // The on-disk sources load through the loader (scene-flow GT only for unflipped left).
    let cfg = LoaderConfig {
        width: 32,
        height: 16,
        batch_size: 4,
        with_gt: true,
        ..LoaderConfig::default()
    };
    let batches: Vec<Batch> = Loader::new(ds, cfg)
        .unwrap()
        .epoch(0)
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(batches.len(), 2);
}

#[test]
fn loader_reports_bad_files_as_errors() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        width: 64,
        height: 32,
        pairs: 2,
        sequences: 0,
        ..SynthConfig::default()
    };
    generate(&cfg, dir.path(), false).unwrap();
    let ds = Dataset::open(&[Source::SceneFlow {
        root: dir.path().to_path_buf(),
    }])
    .unwrap();
    // Corrupt one right image after indexing.
    ImageF32::new(10, 10)
        .save_png(dir.path().join("training/image_3/000001_11.png"))
        .unwrap();
    let lc = LoaderConfig {
        width: 32,
        height: 16,
        batch_size: 1,
        shuffle: false,
        ..LoaderConfig::default()
    };
    let results: Vec<_> = Loader::new(ds, lc).unwrap().epoch(0).collect();
    assert_eq!(results.len(), 2);
    assert!(results[0].is_ok());
    assert!(matches!(results[1], Err(DataError::SizeMismatch { .. })));
    assert!(matches!(
        Loader::new(Dataset::default(), LoaderConfig::default()),
        Err(DataError::Config(_))
    ));
}

/// The ground-truth camera motion of every augmented sample (flip, reversal, both) agrees
/// with that sample's own ground-truth disparity and flow: the rigid flow it implies,
/// `π(K·(T·D·K⁻¹p̃)) − p`, matches the true flow on most pixels (all but the moving cars and
/// the far, depth-clamped sky). A wrong conjugation by the baseline or mirror would not. The
/// sample's object map marks the pixels where it does not: off by > 2 px on almost no static
/// pixel (none here; a map left unmirrored under the flip puts 0.8–1.9 % of the static
/// pixels on the cars) and on a fifth or more of the moving ones.
#[test]
fn augmented_ground_truth_pose_agrees_with_the_samples_depth_and_flow() {
    // a turning rig, so that the mirror's sign flips of tx, ry, rz show in the flow (the
    // conjugation by the baseline changes the flow by ~b·angle, too little to test here)
    let ds = Dataset::open(&[Source::Synthetic {
        cache: false,
        config: SynthConfig {
            width: 96,
            height: 32,
            seed: 4,
            max_rotation: 0.19,
            ..SynthConfig::default()
        },
        pairs: 6,
    }])
    .unwrap();
    let l = Loader::new(
        ds,
        LoaderConfig {
            width: 96,
            height: 32,
            batch_size: 2,
            with_gt: true,
            ..LoaderConfig::default()
        },
    )
    .unwrap();
    for (flip, reverse) in [(false, false), (true, false), (false, true), (true, true)] {
        let a = Augment {
            flip,
            reverse,
            ..Augment::NONE
        };
        // [static, moving] × (pixels, pixels off by > 2 px), over all six pairs
        let mut region = [(0usize, 0usize); 2];
        for index in 0..6 {
            let s = l.load_with(index, &a).unwrap();
            let t = s.pose.expect("the generator gives the camera motion");
            let (d, f, c) = (s.disp.as_ref().unwrap(), s.flow.as_ref().unwrap(), s.calib);
            let (w, h) = (d.width, d.height);
            let obj = s.obj_map.as_ref().expect("the generator gives object maps");
            assert_eq!(obj.len(), w * h);
            let (mut close, mut n) = (0usize, 0usize);
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    if !(d.valid[i] && f.valid[i]) || d.disp[i] < 0.5 {
                        continue;
                    }
                    let z = c.fx * c.baseline / d.disp[i] as f64;
                    let p = nalgebra::Vector4::new(
                        (x as f64 - c.cx) / c.fx * z,
                        (y as f64 - c.cy) / c.fy * z,
                        z,
                        1.0,
                    );
                    let q = t * p;
                    let (u, v) = (
                        c.fx * q.x / q.z + c.cx - x as f64,
                        c.fy * q.y / q.z + c.cy - y as f64,
                    );
                    let e = (u - f.u[i] as f64).hypot(v - f.v[i] as f64);
                    if obj[i] == 0 {
                        n += 1;
                        close += usize::from(e < 0.5);
                    }
                    let r = &mut region[usize::from(obj[i] > 0)];
                    r.0 += 1;
                    r.1 += usize::from(e > 2.0);
                }
            }
            let frac = close as f64 / n as f64;
            assert!(
                n > w * h / 3 && frac > 0.85,
                "pair {index} flip {flip} reverse {reverse}: rigid flow of the GT pose matches the GT flow on {:.1}% of {n} static pixels",
                100.0 * frac
            );
        }
        let rate = |(n, off): (usize, usize)| off as f64 / n.max(1) as f64;
        let (stat, mov) = (rate(region[0]), rate(region[1]));
        assert!(
            region[1].0 > 200 && stat < 0.002 && mov > 0.2,
            "flip {flip} reverse {reverse}: off by > 2 px on {:.1}% of {} static and {:.1}% of {} moving pixels",
            100.0 * stat,
            region[0].0,
            100.0 * mov,
            region[1].0
        );
    }
}
