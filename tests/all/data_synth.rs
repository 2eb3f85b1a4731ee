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
        SynthConfig {
            mover_speed_scale: 0.0,
            ..SynthConfig::default()
        },
        SynthConfig {
            mover_speed_scale: f64::NAN,
            ..SynthConfig::default()
        },
        SynthConfig {
            mover_weights: Some(resflow::data::synth::MoverWeights::default()),
            ..SynthConfig::default()
        },
        SynthConfig {
            mover_weights: Some(resflow::data::synth::MoverWeights {
                ahead: -1.0,
                crossing: 2.0,
                ..Default::default()
            }),
            ..SynthConfig::default()
        },
    ] {
        assert!(matches!(
            render_pair(&cfg, 0),
            Err(resflow::data::DataError::Config(_))
        ));
    }
}

/// Luminance statistics of the moving cars in the left images at t and t+1 of pairs
/// `0..pairs`: pooled standard deviation over all car pixels, the mean of each car's own
/// standard deviation (cars of ≥ 30 pixels, weighted by pixels), and the mean absolute
/// luminance difference to the right and lower neighbours over interior car pixels.
fn car_luma_stats(cfg: &SynthConfig, pairs: u64) -> (f64, f64, f64) {
    let (mut all, mut per_car, mut per_n, mut grad, mut grad_n) = (Vec::new(), 0.0, 0.0, 0.0, 0.0);
    for i in 0..pairs {
        let p = render_pair(cfg, i).unwrap();
        let (w, h) = (p.width, p.height);
        for v in &p.left {
            let n = w * h;
            let d = &v.image.data;
            let luma: Vec<f64> = (0..n)
                .map(|k| {
                    0.299 * d[k] as f64 + 0.587 * d[n + k] as f64 + 0.114 * d[2 * n + k] as f64
                })
                .collect();
            let ids = &v.obj_map.ids;
            let mut cars: BTreeMap<u16, Vec<f64>> = BTreeMap::new();
            for k in 0..n {
                if ids[k] > 0 {
                    cars.entry(ids[k]).or_default().push(luma[k]);
                    all.push(luma[k]);
                }
            }
            for (_, l) in cars {
                if l.len() >= 30 {
                    per_car += std(&l) * l.len() as f64;
                    per_n += l.len() as f64;
                }
            }
            for y in 1..h - 1 {
                for x in 1..w - 1 {
                    let k = y * w + x;
                    let id = ids[k];
                    if id > 0 && [k - 1, k + 1, k - w, k + w].iter().all(|&j| ids[j] == id) {
                        grad +=
                            0.5 * ((luma[k + 1] - luma[k]).abs() + (luma[k + w] - luma[k]).abs());
                        grad_n += 1.0;
                    }
                }
            }
        }
    }
    (std(&all), per_car / per_n, grad / grad_n)
}

fn std(x: &[f64]) -> f64 {
    let m = x.iter().sum::<f64>() / x.len() as f64;
    (x.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / x.len() as f64).sqrt()
}

/// Relative luminance spread (std / mean) of the body panels of the moving cars between the
/// wheel tops and the body's top edge (car-frame height 0.68–1.12 m, all four neighbours
/// there too), per car and face of the body box (so that the faces' different lighting does
/// not count), averaged over faces with ≥ 12 such pixels (weighted by pixels), left image at
/// t of pairs `0..pairs`. The pixel set depends on the geometry only, so it is the same with
/// and without `car_texture`.
fn body_panel_spread(cfg: &SynthConfig, pairs: u64) -> f64 {
    use resflow::data::synth::raycast::{Snapshot, render_view};
    use resflow::data::synth::{Eye, Scene};
    let (mut acc, mut n_acc) = (0.0, 0.0);
    for i in 0..pairs {
        let scene = Scene::random(cfg, &mut cfg.pair_rng(i), 2);
        let snap = Snapshot::new(&scene, 0.0);
        let v = render_view(&snap, Eye::Left, &cfg.rig(), cfg.render_options());
        let (w, h) = (cfg.width, cfg.height);
        let n = w * h;
        let d = &v.image.data;
        let band = |k: usize| v.owner[k] > 0 && v.point[k].y > -1.12 && v.point[k].y < -0.68;
        let mut cars: BTreeMap<(u16, usize), Vec<f64>> = BTreeMap::new();
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let k = y * w + x;
                let id = v.owner[k];
                if band(k)
                    && [k - 1, k + 1, k - w, k + w]
                        .iter()
                        .all(|&j| band(j) && v.owner[j] == id)
                {
                    // The face of the body box (the car's first box) the point lies on.
                    let body = scene.boxes.iter().find(|b| b.owner == id).unwrap();
                    let q = body
                        .box_to_owner
                        .inverse_transform_point(&nalgebra::Point3::from(v.point[k]));
                    let axis = (0..3)
                        .max_by(|&a, &b| {
                            let ra = q[a].abs() / body.half[a];
                            ra.partial_cmp(&(q[b].abs() / body.half[b])).unwrap()
                        })
                        .unwrap();
                    let face = 2 * axis + usize::from(q[axis] > 0.0);
                    let l =
                        0.299 * d[k] as f64 + 0.587 * d[n + k] as f64 + 0.114 * d[2 * n + k] as f64;
                    cars.entry((id, face)).or_default().push(l);
                }
            }
        }
        for (_, l) in cars {
            if l.len() >= 12 {
                let m = l.iter().sum::<f64>() / l.len() as f64;
                acc += std(&l) / m * l.len() as f64;
                n_acc += l.len() as f64;
            }
        }
    }
    acc / n_acc
}

/// Photometric error `|I_t(p) − I_{t+1}(p + F(p) + shift)|` (mean over channels, bilinear) on
/// the interior pixels of moving cars: `flow_noc` valid, the 3×3 neighbourhood of `p` at t
/// and the 2×2 bilinear support at t+1 (grown by one pixel) all on the same car. Returns the
/// sorted errors.
fn car_warp_errors(p: &resflow::data::synth::SynthPair, shift: (f64, f64)) -> Vec<f64> {
    let (w, h) = (p.width, p.height);
    let (ids0, ids1) = (&p.left[0].obj_map.ids, &p.left[1].obj_map.ids);
    let f = p.flow_noc();
    let mut out = Vec::new();
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let k = y * w + x;
            let id = ids0[k];
            if id == 0 || !f.valid[k] {
                continue;
            }
            if !(-1..=1).all(|dy: i64| {
                (-1..=1).all(|dx: i64| {
                    ids0[(y as i64 + dy) as usize * w + (x as i64 + dx) as usize] == id
                })
            }) {
                continue;
            }
            let (tx, ty) = (
                x as f64 + f.u[k] as f64 + shift.0,
                y as f64 + f.v[k] as f64 + shift.1,
            );
            let (x0, y0): (i64, i64) = (tx.floor() as i64, ty.floor() as i64);
            if x0 < 1 || y0 < 1 || x0 + 2 >= w as i64 || y0 + 2 >= h as i64 {
                continue;
            }
            if !(y0 - 1..=y0 + 2).all(|yy: i64| {
                (x0 - 1..=x0 + 2).all(|xx: i64| ids1[yy as usize * w + xx as usize] == id)
            }) {
                continue;
            }
            let a = p.left_t().pixel(x, y);
            let b = verify::bilinear(p.left_t1(), tx, ty).unwrap();
            out.push((0..3).map(|c| (a[c] - b[c]).abs() as f64).sum::<f64>() / 3.0);
        }
    }
    out.sort_by(|a, b| a.partial_cmp(b).unwrap());
    out
}

#[test]
fn car_texture_gives_moving_cars_real_texture() {
    // Measured over these 12 pairs (same scenes, only the cars' patterns differ): body-panel
    // spread 0.054 → 0.164 at 128×64 and 0.066 → 0.200 at 208×64 (3.0×), interior |ΔL|
    // 0.022 → 0.040 and 0.024 → 0.043 (1.8×); the pooled std barely moves (0.172 → 0.156,
    // 0.173 → 0.166): glass, tyres and face lighting dominate it already in the flat look.
    for (width, height) in [(128, 64), (208, 64)] {
        let stats = |tex: bool| {
            let cfg = SynthConfig {
                width,
                height,
                car_texture: tex,
                ..SynthConfig::default()
            };
            (car_luma_stats(&cfg, 12), body_panel_spread(&cfg, 12))
        };
        let ((flat, flat_body), (tex, tex_body)) = (stats(false), stats(true));
        for (name, s, b) in [("flat", flat, flat_body), ("textured", tex, tex_body)] {
            println!(
                "{width}x{height} {name}: pooled std {:.4}, per-car std {:.4}, interior |dL| {:.4}, body std/mean {b:.4}",
                s.0, s.1, s.2
            );
        }
        assert!(
            tex_body > 2.2 * flat_body && tex_body > 0.14,
            "{width}x{height} body panels: {tex_body} vs flat {flat_body}"
        );
        assert!(
            tex.2 > 1.4 * flat.2,
            "{width}x{height} interior luminance steps: {} vs flat {}",
            tex.2,
            flat.2
        );
    }
}

#[test]
fn textured_cars_keep_their_colours_along_the_gt_flow() {
    // Measured over these 12 pairs (5229 interior car pixels): MAE 0.0090, p90 0.020, p99
    // 0.066, and 0.026 with the flow off by one pixel.
    let cfg = SynthConfig::default();
    assert!(cfg.car_texture);
    let (mut gt, mut off) = (Vec::new(), Vec::new());
    for i in 0..12 {
        let p = render_pair(&cfg, i).unwrap();
        gt.extend(car_warp_errors(&p, (0.0, 0.0)));
        off.extend(car_warp_errors(&p, (1.0, 0.0)));
    }
    gt.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (m, p90, m_off) = (mean(&gt), gt[gt.len() * 9 / 10], mean(&off));
    println!(
        "{} interior car pixels: |I_t(p) − I_t+1(p + F)| mean {m:.4}, p90 {p90:.4}; flow off by 1 px: {m_off:.4}",
        gt.len()
    );
    assert!(gt.len() > 2000, "only {} pixels", gt.len());
    assert!(m < 0.015 && p90 < 0.035, "mean {m}, p90 {p90}");
    // The texture is strong enough that a one-pixel error in the flow shows.
    assert!(m < 0.5 * m_off, "GT {m} vs off by one pixel {m_off}");
}

#[test]
fn mover_speed_scale_scales_true_motion() {
    let mut n = 0;
    for i in 0..4 {
        let base = SynthConfig {
            min_moving: 3,
            max_moving: 4,
            ..tiny(31)
        };
        let fast = SynthConfig {
            mover_speed_scale: 2.0,
            ..base.clone()
        };
        let (a, b) = (
            render_pair(&base, i).unwrap(),
            render_pair(&fast, i).unwrap(),
        );
        // The cars stand where they stood at t; only their motion changes.
        assert_eq!(a.objects.len(), b.objects.len(), "pair {i}");
        assert_eq!(a.pose_t_to_t1, b.pose_t_to_t1);
        for (oa, ob) in a.objects.iter().zip(&b.objects) {
            assert_eq!((oa.id, oa.kind), (ob.id, ob.kind));
            let dc = Vector3::from(oa.centre_t) - Vector3::from(ob.centre_t);
            assert!(dc.norm() < 1e-9, "pair {i}: centre moved by {dc:?}");
            let (ma, mb) = (
                Vector3::from(oa.centre_motion).norm(),
                Vector3::from(ob.centre_motion).norm(),
            );
            println!("pair {i} {:?}: |M| {ma:.4} → {mb:.4} m/frame", oa.kind);
            assert!(ma > 0.05, "{oa:?}");
            assert!(
                (mb / ma - 2.0).abs() < 1e-9,
                "pair {i} {:?}: {ma} → {mb}",
                oa.kind
            );
            assert!((ob.speed_mps / oa.speed_mps - 2.0).abs() < 1e-9);
            assert!((ob.rotation_angle - oa.rotation_angle).abs() < 1e-12);
            n += 1;
        }
    }
    assert!(n >= 8, "only {n} cars compared");
}

#[test]
fn mover_weights_choose_the_kinds() {
    use resflow::data::synth::{MotionKind, MoverWeights};
    let cfg = SynthConfig {
        min_moving: 4,
        max_moving: 4,
        mover_weights: Some(MoverWeights {
            oncoming: 1.0,
            crossing: 2.0,
            ..MoverWeights::default()
        }),
        ..tiny(41)
    };
    let (mut crossing, mut oncoming) = (0, 0);
    for i in 0..6 {
        let p = render_pair(&cfg, i).unwrap();
        for o in &p.objects {
            match o.kind {
                MotionKind::Crossing => crossing += 1,
                MotionKind::Oncoming => oncoming += 1,
                k => panic!("pair {i}: kind {k:?} has weight 0"),
            }
        }
    }
    println!("6 pairs of 4 movers: {crossing} crossing, {oncoming} oncoming");
    // The default cycles through the four kinds: at most one crossing car per scene.
    assert!(crossing > 6, "{crossing} crossing cars");
    assert!(
        oncoming > 0 && crossing > oncoming,
        "{crossing} vs {oncoming}"
    );
}

#[test]
fn configs_without_the_new_fields_still_parse() {
    let mut v = serde_json::to_value(SynthConfig::default()).unwrap();
    let m = v.as_object_mut().unwrap();
    for k in [
        "car_texture",
        "mover_speed_scale",
        "mover_weights",
        "speed_profile",
    ] {
        assert!(m.remove(k).is_some(), "{k}");
    }
    let c: SynthConfig = serde_json::from_value(v).unwrap();
    assert_eq!(c, SynthConfig::default());
    assert!(c.car_texture && c.mover_speed_scale == 1.0 && c.mover_weights.is_none());
    assert_eq!(
        c.speed_profile,
        resflow::data::synth::SpeedProfile::Constant
    );
    let c: SynthConfig = serde_json::from_str(
        &serde_json::to_string(&SynthConfig {
            mover_weights: Some(resflow::data::synth::MoverWeights {
                crossing: 1.0,
                ..Default::default()
            }),
            ..SynthConfig::default()
        })
        .unwrap()
        .replace(r#""ahead":0.0,"#, ""),
    )
    .unwrap();
    assert_eq!(c.mover_weights.unwrap().crossing, 1.0);
}

/// Per-frame 3-D displacement of the left camera (metres per frame) and heading (radians,
/// about y) of sequence `q` of `cfg`, from the poses the generator writes to `poses/QQ.txt`
/// (the scene's camera path at the integer frames).
fn sequence_motion(cfg: &SynthConfig, q: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let scene = resflow::data::synth::Scene::random(cfg, &mut cfg.sequence_rng(q), cfg.frames);
    let c: Vec<_> = (0..cfg.frames)
        .map(|n| scene.camera.pose(n as f64).to_homogeneous())
        .collect();
    let speeds = (0..cfg.frames - 1)
        .map(|n| {
            let rel = relative_pose(&c[n], &c[n + 1]);
            Vector3::new(rel[(0, 3)], rel[(1, 3)], rel[(2, 3)]).norm()
        })
        .collect();
    let heading = c.iter().map(|p| p[(0, 2)].atan2(p[(2, 2)])).collect();
    let lateral = c.iter().map(|p| p[(0, 3)]).collect();
    (speeds, heading, lateral)
}

fn varied(seed: u64, frames: usize) -> SynthConfig {
    SynthConfig {
        frames,
        speed_profile: resflow::data::synth::SpeedProfile::Varied,
        ..tiny(seed)
    }
}

#[test]
fn varied_speed_profile_changes_speed_stops_and_stays_on_the_road() {
    let cfg = varied(17, 20);
    let (mut spreads, mut stops, mut lo, mut hi) = (Vec::new(), 0, f64::INFINITY, 0.0f64);
    for q in 0..12 {
        let (v, yaw, x) = sequence_motion(&cfg, q);
        let (min, max) = v
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &s| (a.min(s), b.max(s)));
        let turn = yaw
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        let accel = v
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        let heading = yaw.iter().fold(0.0f64, |a, y| a.max(y.abs()));
        let side = x.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        println!(
            "sequence {q}: speed {min:.3}–{max:.3} m/frame, |Δv| ≤ {accel:.3}, heading ≤ {:.2}°, turn ≤ {:.2}°/frame, |x| ≤ {side:.2} m: {:?}",
            heading.to_degrees(),
            turn.to_degrees(),
            v.iter()
                .map(|s| (s * 100.0).round() / 100.0)
                .collect::<Vec<_>>()
        );
        assert!(max <= 2.0, "sequence {q}: {max} m/frame");
        // Smooth: the displacement per frame changes by at most the acceleration limit (plus
        // the wander's and the bounce's share).
        assert!(accel <= 0.16, "sequence {q}: speed jumps by {accel}");
        assert!(
            heading < 8f64.to_radians(),
            "sequence {q}: heading {heading}"
        );
        assert!(turn < 1.6f64.to_radians(), "sequence {q}: turn {turn}");
        assert!(side < 1.25, "sequence {q}: {side} m off the lane's centre");
        spreads.push(max - min);
        stops += usize::from(v.iter().any(|&s| s < 0.01));
        lo = lo.min(min);
        hi = hi.max(max);
    }
    let varying = spreads.iter().filter(|&&s| s > 0.5).count();
    println!(
        "{varying}/12 sequences vary by > 0.5 m/frame, {stops} have a stop; speeds {lo:.3}–{hi:.3}"
    );
    assert!(varying >= 4, "{spreads:?}");
    assert!(stops >= 1, "no sequence stops");
    assert!(lo < 0.01 && hi > 1.5, "speeds only span {lo}–{hi}");
    // The constant profile keeps one speed per sequence (what the test above tells apart).
    let constant = SynthConfig {
        frames: 20,
        ..tiny(17)
    };
    for q in 0..12 {
        let (v, _, _) = sequence_motion(&constant, q);
        let spread =
            v.iter().fold(0.0f64, |a, s| a.max(*s)) - v.iter().fold(9.0f64, |a, s| a.min(*s));
        assert!(spread < 0.05, "constant sequence {q}: {v:?}");
    }
}

#[test]
fn speed_profile_parses_by_name() {
    use resflow::data::synth::SpeedProfile;
    let c: SynthConfig = serde_json::from_str(
        &serde_json::to_string(&SynthConfig::default())
            .unwrap()
            .replace(
                r#""speed_profile":"constant""#,
                r#""speed_profile":"varied""#,
            ),
    )
    .unwrap();
    assert_eq!(c.speed_profile, SpeedProfile::Varied);
    assert_eq!(
        "varied".parse::<SpeedProfile>().unwrap(),
        SpeedProfile::Varied
    );
    assert_eq!(
        "constant".parse::<SpeedProfile>().unwrap(),
        SpeedProfile::Constant
    );
    assert!(matches!(
        "fast".parse::<SpeedProfile>(),
        Err(resflow::data::DataError::Config(_))
    ));
}

/// A varied sequence's ground truth is exact: the written poses are the scene's camera path,
/// every motion JSON is the relative pose of consecutive written poses, the static pixels'
/// written flow is the rigid flow of the written depth and pose (standing still and setting
/// off again), the moving cars' flow and depth agree with their JSON motion, and the
/// ground-truth flow warps the images.
#[test]
fn varied_sequence_ground_truth_is_exact() {
    use resflow::data::kitti::{read_disp_png, read_flow_png, read_obj_map_png};
    use resflow::data::synth::{Scene, render_scene_pair};
    let frames = 10;
    // The first seed whose sequence 00 stands still for a frame pair and sets off again
    // (> 0.2 m/frame after the stop), so that the check covers both.
    let cfg = (0..200)
        .map(|seed| SynthConfig {
            pairs: 0,
            ..varied(seed, frames)
        })
        .find(|cfg| {
            let (v, _, _) = sequence_motion(cfg, 0);
            v.iter()
                .position(|&s| s < 1e-9)
                .is_some_and(|i| v[i..].iter().any(|&s| s > 0.2))
        })
        .expect("a seed with a stop and motion after it");
    let (v, _, _) = sequence_motion(&cfg, 0);
    println!("seed {}: speeds {v:.3?}", cfg.seed);
    let dir = tempfile::tempdir().unwrap();
    generate(&cfg, dir.path(), false).unwrap();
    let poses = read_poses(dir.path().join("poses/00.txt")).unwrap();
    let scene = Scene::random(&cfg, &mut cfg.sequence_rng(0), frames);
    let c0 = scene.camera.pose(0.0).to_homogeneous();
    let calib = cfg.calib();
    let (mut n_static, mut n_obj, mut n_stopped) = (0usize, 0usize, 0usize);
    assert_eq!(poses.len(), frames);
    for (n, p) in poses.iter().enumerate() {
        let truth = relative_pose(&scene.camera.pose(n as f64).to_homogeneous(), &c0);
        assert!((p - truth).abs().max() < 1e-9, "frame {n}");
    }
    for n in 0..frames - 1 {
        let seq = dir.path().join("sequences/00");
        let png = |folder: &str| seq.join(folder).join(format!("{n:06}.png"));
        let m = read_motion_json(seq.join(format!("motion/{n:06}.json"))).unwrap();
        let pose = relative_pose(&poses[n], &poses[n + 1]);
        assert!((pose - m.pose_t_to_t1()).abs().max() < 1e-9, "frame {n}");
        let moved = Vector3::new(pose[(0, 3)], pose[(1, 3)], pose[(2, 3)]).norm();
        if v[n] < 1e-9 {
            // Standing still: the camera does not move at all.
            assert!(
                (pose - nalgebra::Matrix4::identity()).abs().max() < 1e-12,
                "frame {n}"
            );
        }
        let (flow, d0, obj) = (
            read_flow_png(png("flow_occ")).unwrap(),
            read_disp_png(png("disp_occ_0")).unwrap(),
            read_obj_map_png(png("obj_map")).unwrap(),
        );
        let (w, h) = (flow.width, flow.height);
        for y in 0..h {
            for x in 0..w {
                let k = y * w + x;
                if !(flow.valid[k] && d0.valid[k]) || obj.ids[k] != 0 {
                    continue;
                }
                let rigid = |d: f64| {
                    let z = calib.fx * calib.baseline / d;
                    verify::rigid_flow(x as f64, y as f64, z, &calib, &pose).unwrap()
                };
                let d = d0.disp[k] as f64;
                let (u, vv) = rigid(d);
                let e = (u - flow.u[k] as f64)
                    .abs()
                    .max((vv - flow.v[k] as f64).abs());
                // The flow PNG's 1/128 px plus what the disparity PNG's ±1/512 px does to the
                // rigid flow (up to ~0.02 px on near points at 2 m/frame).
                let spread = [d - 1.0 / 512.0, d + 1.0 / 512.0]
                    .map(|dd| {
                        let (a, b) = rigid(dd);
                        (a - u).abs().max((b - vv).abs())
                    })
                    .into_iter()
                    .fold(0.0, f64::max);
                let tol = 1.0 / 128.0 + spread + 1e-4;
                assert!(
                    e <= tol,
                    "frame {n} static pixel ({x}, {y}): {e} px > {tol}"
                );
                n_static += 1;
                if moved < 1e-9 {
                    assert!(flow.u[k].abs() < 1e-2 && flow.v[k].abs() < 1e-2);
                    n_stopped += 1;
                }
            }
        }
        // In memory (disparity at t+1 on the t grid): the cars' motion, and the warp.
        let p = render_scene_pair(&scene, &cfg.rig(), n as f64, cfg.render_options(), 0.1);
        assert!((p.pose_t_to_t1 - pose).abs().max() < 1e-9, "frame {n}");
        let (l0, c) = (&p.left[0], p.calib);
        let inv = rigid_inverse(&p.pose_t_to_t1);
        for o in &p.objects {
            for k in 0..w * h {
                if l0.obj_map.ids[k] != o.id || !l0.flow_occ.valid[k] {
                    continue;
                }
                let (x, y) = ((k % w) as f64, (k / w) as f64);
                let z = l0.depth[k] as f64;
                let z1 = c.fx * c.baseline / l0.disp_other_occ.disp[k] as f64;
                let xt = verify::back_project(x, y, z, &c);
                let x1 = verify::back_project(
                    x + l0.flow_occ.u[k] as f64,
                    y + l0.flow_occ.v[k] as f64,
                    z1,
                    &c,
                );
                let err = (transform_point(&inv, &x1) - xt - o.motion_of_point(&xt)).norm();
                assert!(err < 1e-4 * z, "frame {n} object {}: {err}", o.id);
                n_obj += 1;
            }
        }
        if moved > 0.2 {
            let check = verify::flow_warp_check(p.left_t(), p.left_t1(), p.flow_noc());
            assert!(check.mae_gt < 0.5 * check.mae_zero, "frame {n}: {check:?}");
        }
    }
    println!("{n_static} static pixels ({n_stopped} while stopped), {n_obj} car pixels");
    assert!(n_static > 1000 && n_stopped > 100 && n_obj > 20);
}
