//! The generator's ground truth checked against its own images and geometry: GT flow warps
//! I_{t+1} onto I_t (far better than zero flow), disparity warps the right image onto the
//! left, static pixels' flow is the rigid flow of GT depth and pose, every moving car's JSON
//! motion agrees with its flow and depth, output is byte-identical for a seed.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::Vector3;
use resflow::data::kitti::pose::{rigid_inverse, transform_point};
use resflow::data::kitti::{SceneFlowDataset, read_poses, relative_pose};
use resflow::data::synth::{SynthConfig, generate, read_motion_json, render_pair, verify};

fn tiny(seed: u64) -> SynthConfig {
    SynthConfig {
        width: 96,
        height: 32,
        pairs: 3,
        sequences: 1,
        frames: 3,
        seed,
        ..SynthConfig::default()
    }
}

fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().display().to_string();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

#[test]
fn same_seed_gives_byte_identical_files() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let cfg = SynthConfig {
        pairs: 2,
        frames: 3,
        ..tiny(11)
    };
    let sa = generate(&cfg, a.path(), false).unwrap();
    generate(&cfg, b.path(), false).unwrap();
    generate(
        &SynthConfig {
            seed: 12,
            ..cfg.clone()
        },
        c.path(),
        false,
    )
    .unwrap();
    let (fa, fb, fc) = (files(a.path()), files(b.path()), files(c.path()));
    assert_eq!(fa.len(), sa.files);
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(
            fb[k] == *v,
            "{k} differs between two runs with the same seed"
        );
    }
    assert!(
        fa.iter().any(|(k, v)| fc.get(k) != Some(v)),
        "another seed gave the same files"
    );
    for k in [
        "training/image_2/000001_11.png",
        "training/flow_noc/000000_10.png",
        "training/disp_occ_1/000001_10.png",
        "training/obj_map/000000_10.png",
        "training/calib_cam_to_cam/000001.txt",
        "training/motion/000000.json",
        "sequences/00/image_3/000002.png",
        "sequences/00/calib.txt",
        "sequences/00/times.txt",
        "sequences/00/flow_occ/000001.png",
        "poses/00.txt",
    ] {
        assert!(fa.contains_key(k), "missing {k}");
    }
}

#[test]
fn gt_flow_and_disparity_warp_images() {
    let cfg = SynthConfig {
        width: 128,
        height: 40,
        ..tiny(3)
    };
    let (mut gt, mut zero, mut sgt, mut szero, mut noc, mut moving) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    let n_pairs = 4;
    for i in 0..n_pairs {
        let p = render_pair(&cfg, i).unwrap();
        let n = (p.width * p.height) as f64;
        // After the 8-bit / 1/64-px round trip, as a consumer of the files sees it.
        let c = verify::flow_warp_check(
            &p.left_t().quantized_u8(),
            &p.left_t1().quantized_u8(),
            &p.flow_noc().quantized(),
        );
        let s = verify::stereo_warp_check(
            &p.left_t().quantized_u8(),
            &p.right_t().quantized_u8(),
            &p.left[0].disp_noc.quantized(),
        );
        println!(
            "pair {i}: flow MAE gt {:.4} zero {:.4} (|F| {:.2} px, noc {:.1}%), stereo MAE gt {:.4} zero {:.4}",
            c.mae_gt,
            c.mae_zero,
            c.mean_flow,
            100.0 * c.pixels as f64 / n,
            s.mae_gt,
            s.mae_zero
        );
        // Per pair, and below on average: one-pixel silhouettes (mixed colours no warp can
        // reproduce) are a large share of a 128×40 image.
        assert!(c.mae_gt < 0.5 * c.mae_zero, "pair {i}: {c:?}");
        assert!(s.mae_gt < 0.5 * s.mae_zero, "pair {i}: {s:?}");
        gt += c.mae_gt;
        zero += c.mae_zero;
        sgt += s.mae_gt;
        szero += s.mae_zero;
        noc += c.pixels as f64 / n;
        moving += p.obj_map().ids.iter().filter(|&&k| k > 0).count() as f64 / n;
        // Masks: noc ⊂ occ, disp_noc ⊂ disp_occ, both directions.
        for v in p.left.iter().chain(&p.right) {
            assert!(
                v.flow_noc
                    .valid
                    .iter()
                    .zip(&v.flow_occ.valid)
                    .all(|(a, b)| !a || *b)
            );
            assert!(
                v.disp_noc
                    .valid
                    .iter()
                    .zip(&v.disp_occ.valid)
                    .all(|(a, b)| !a || *b)
            );
        }
    }
    let k = n_pairs as f64;
    println!(
        "mean over {n_pairs} pairs: flow MAE gt {:.4} vs zero {:.4}; stereo {:.4} vs {:.4}; noc {:.1}%, moving {:.1}%",
        gt / k,
        zero / k,
        sgt / k,
        szero / k,
        100.0 * noc / k,
        100.0 * moving / k
    );
    assert!(gt < 0.35 * zero, "flow: GT warp {gt} vs zero flow {zero}");
    assert!(
        sgt < 0.35 * szero,
        "stereo: GT warp {sgt} vs zero disparity {szero}"
    );
    assert!(noc / k > 0.5, "too few non-occluded pixels");
    assert!(moving / k > 0.005, "moving cars are (nearly) invisible");
}

#[test]
fn static_flow_is_rigid_and_object_motion_agrees_after_png_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        pairs: 3,
        sequences: 0,
        ..tiny(5)
    };
    generate(&cfg, dir.path(), false).unwrap();
    let ds = SceneFlowDataset::open(dir.path()).unwrap();
    let (mut n_static, mut n_obj) = (0usize, 0usize);
    for &i in &ds.indices {
        let s = ds.load_sample(i).unwrap();
        let m = read_motion_json(dir.path().join(format!("training/motion/{i:06}.json"))).unwrap();
        let pose = m.pose_t_to_t1();
        let (flow, d0, d1, obj) = (
            s.flow_noc.unwrap(),
            s.disp_occ_0.unwrap(),
            s.disp_occ_1.unwrap(),
            s.obj_map.unwrap(),
        );
        let c = s.calib;
        let (w, h) = (flow.width, flow.height);
        let mut obj_err: BTreeMap<u16, Vec<f64>> = BTreeMap::new();
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                if !(flow.valid[k] && d0.valid[k]) {
                    continue;
                }
                let z = c.fx * c.baseline / d0.disp[k] as f64;
                if obj.ids[k] == 0 {
                    let (u, v) = verify::rigid_flow(x as f64, y as f64, z, &c, &pose).unwrap();
                    let e = (u - flow.u[k] as f64)
                        .abs()
                        .max((v - flow.v[k] as f64).abs());
                    // 1/128 from the flow PNG plus the depth's 1/256-px disparity quantisation.
                    assert!(e <= 1.0 / 64.0, "pair {i} static pixel ({x}, {y}): {e} px");
                    n_static += 1;
                } else if d1.valid[k] {
                    // SPEC §8: M = [R|T]⁻¹·Ω(D_{t+1}, p̂) − Ω(D_t, p), D_{t+1} read on the t grid.
                    let xt = verify::back_project(x as f64, y as f64, z, &c);
                    let z1 = c.fx * c.baseline / d1.disp[k] as f64;
                    let x1 = verify::back_project(
                        x as f64 + flow.u[k] as f64,
                        y as f64 + flow.v[k] as f64,
                        z1,
                        &c,
                    );
                    let measured = transform_point(&rigid_inverse(&pose), &x1) - xt;
                    let o = m
                        .objects
                        .iter()
                        .find(|o| o.id == obj.ids[k])
                        .expect("object in JSON");
                    let err: Vector3<f64> = measured - o.motion_of_point(&xt);
                    obj_err
                        .entry(o.id)
                        .or_default()
                        .push(err.norm() / z.max(1.0));
                    n_obj += 1;
                }
            }
        }
        for (id, mut e) in obj_err {
            e.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let median = e[e.len() / 2];
            println!(
                "pair {i} object {id}: {} px, median |ΔM|/depth {median:.2e}",
                e.len()
            );
            assert!(
                median < 2e-3,
                "pair {i} object {id}: motion disagrees ({median})"
            );
        }
    }
    assert!(
        n_static > 1000 && n_obj > 20,
        "static {n_static}, object {n_obj}"
    );
}

#[test]
fn object_motion_is_exact_in_memory() {
    let cfg = tiny(9);
    let mut checked = 0;
    for i in 0..3 {
        let p = render_pair(&cfg, i).unwrap();
        let (l0, c) = (&p.left[0], p.calib);
        let inv = rigid_inverse(&p.pose_t_to_t1);
        for o in &p.objects {
            let expected_pixels = l0.obj_map.ids.iter().filter(|&&k| k == o.id).count();
            assert_eq!(o.pixels, expected_pixels);
            for y in 0..p.height {
                for x in 0..p.width {
                    let k = y * p.width + x;
                    if l0.obj_map.ids[k] != o.id || !l0.flow_occ.valid[k] {
                        continue;
                    }
                    let z = l0.depth[k] as f64;
                    let z1 = c.fx * c.baseline / l0.disp_other_occ.disp[k] as f64;
                    let xt = verify::back_project(x as f64, y as f64, z, &c);
                    let x1 = verify::back_project(
                        x as f64 + l0.flow_occ.u[k] as f64,
                        y as f64 + l0.flow_occ.v[k] as f64,
                        z1,
                        &c,
                    );
                    let m = transform_point(&inv, &x1) - xt;
                    let err = (m - o.motion_of_point(&xt)).norm();
                    assert!(
                        err < 1e-4 * z,
                        "pair {i} object {} pixel ({x},{y}): {err}",
                        o.id
                    );
                    checked += 1;
                }
            }
            if o.kind != resflow::data::synth::MotionKind::Turning {
                assert!(o.rotation_angle < 1e-9, "{o:?}");
            }
            assert!((o.speed_mps - Vector3::from(o.centre_motion).norm() / 0.1).abs() < 1e-9);
        }
    }
    assert!(checked > 50, "only {checked} object pixels");
}

#[test]
fn sequences_have_consistent_poses_and_motion() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        pairs: 0,
        sequences: 1,
        frames: 4,
        ..tiny(21)
    };
    generate(&cfg, dir.path(), false).unwrap();
    let poses = read_poses(dir.path().join("poses/00.txt")).unwrap();
    assert_eq!(poses.len(), 4);
    assert!((poses[0] - nalgebra::Matrix4::identity()).abs().max() < 1e-12);
    for n in 0..3 {
        let m =
            read_motion_json(dir.path().join(format!("sequences/00/motion/{n:06}.json"))).unwrap();
        let rel = relative_pose(&poses[n], &poses[n + 1]);
        assert!((rel - m.pose_t_to_t1()).abs().max() < 1e-9, "frame {n}");
        // Camera n+1 sits ahead of camera n by about the configured speed.
        let fwd = rigid_inverse(&rel)[(2, 3)];
        assert!(fwd > 0.5 && fwd < 1.4, "frame {n}: forward {fwd}");
    }
    let q = resflow::data::kitti::OdometrySequence::open(dir.path(), "00").unwrap();
    assert_eq!(q.frames.len(), 4);
    assert_eq!(q.times.unwrap()[3], 3.0 * 0.1);
}

#[test]
fn odd_and_training_sizes_render() {
    for (w, h) in [(97, 33), (416, 128)] {
        let cfg = SynthConfig {
            width: w,
            height: h,
            ..tiny(2)
        };
        let p = render_pair(&cfg, 0).unwrap();
        assert_eq!((p.left_t().width, p.left_t().height), (w, h));
        assert_eq!(p.flow_noc().u.len(), w * h);
        let c = verify::flow_warp_check(p.left_t(), p.left_t1(), p.flow_noc());
        println!(
            "{w}x{h}: flow MAE gt {:.4} zero {:.4}",
            c.mae_gt, c.mae_zero
        );
        assert!(c.mae_gt < 0.5 * c.mae_zero, "{c:?}");
    }
}

#[test]
fn bad_config_is_rejected() {
    for cfg in [
        SynthConfig {
            width: 4,
            ..SynthConfig::default()
        },
        SynthConfig {
            min_moving: 3,
            max_moving: 1,
            ..SynthConfig::default()
        },
        SynthConfig {
            baseline: -0.5,
            ..SynthConfig::default()
        },
        SynthConfig {
            camera_speed: (1.0, 0.5),
            ..SynthConfig::default()
        },
    ] {
        assert!(matches!(
            render_pair(&cfg, 0),
            Err(resflow::data::DataError::Config(_))
        ));
    }
}
