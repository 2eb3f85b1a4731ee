//! KITTI codecs (flow, disparity, instance maps, poses, times, calibration): bit-exact round
//! trips, the invalid-pixel and clamping rules, and hand-made fixtures in the real KITTI
//! layouts read back to the expected numbers.

use std::path::Path;

use nalgebra::Matrix4;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use resflow::data::ImageF32;
use resflow::data::kitti::{
    Calib, DispKind, DispMap, FlowMap, ObjMap, OdometrySequence, SceneFlowDataset, list_raw_drives,
    read_cam_to_cam, read_disp_png, read_flow_png, read_obj_map_png, read_odometry_calib,
    read_poses, read_raw_calib, read_times, write_cam_to_cam, write_disp_png, write_flow_png,
    write_obj_map_png, write_odometry_calib, write_poses, write_times,
};
use resflow::data::png_io::{read_png, write_png_u8, write_png_u16};

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(7)
}

#[test]
fn flow_png_to_map_to_png_is_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (13, 7);
    let mut r = rng();
    let mut samples = vec![0u16; 3 * w * h];
    for i in 0..w * h {
        if r.gen_bool(0.7) {
            samples[3 * i] = r.r#gen();
            samples[3 * i + 1] = r.r#gen();
            samples[3 * i + 2] = 1;
        }
    }
    // Extremes must survive too.
    samples[0..3].copy_from_slice(&[0, 65535, 1]);
    let a = dir.path().join("a.png");
    write_png_u16(&a, w, h, 3, &samples).unwrap();
    let flow = read_flow_png(&a).unwrap();
    assert_eq!(flow.u[0], -512.0);
    assert_eq!(flow.v[0], (65535.0 - 32768.0) / 64.0);
    let b = dir.path().join("b.png");
    write_flow_png(&b, &flow).unwrap();
    let back = read_png(&b, "test").unwrap();
    assert_eq!(back.bit_depth, 16);
    assert_eq!(back.samples, samples);
}

#[test]
fn flow_map_to_png_to_map_is_bit_exact_and_quantises() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (9, 5);
    let mut r = rng();
    let mut f = FlowMap::new(w, h);
    for i in 0..w * h {
        f.valid[i] = r.gen_bool(0.8);
        if f.valid[i] {
            f.u[i] = r.gen_range(-500.0..500.0);
            f.v[i] = r.gen_range(-500.0..500.0);
        } else {
            // Invalid pixels may hold anything (even NaN); they are written as (0, 0, 0).
            f.u[i] = f32::NAN;
            f.v[i] = 3.0;
        }
    }
    let q = f.quantized();
    let p = dir.path().join("f.png");
    write_flow_png(&p, &f).unwrap();
    let back = read_flow_png(&p).unwrap();
    assert_eq!(back, q);
    // A quantised map round-trips exactly.
    write_flow_png(&p, &q).unwrap();
    assert_eq!(read_flow_png(&p).unwrap(), q);
    for i in 0..w * h {
        if f.valid[i] {
            assert!((q.u[i] - f.u[i]).abs() <= 1.0 / 128.0 + 1e-4);
            assert_eq!((q.u[i] * 64.0).fract(), 0.0);
        } else {
            assert_eq!((q.u[i], q.v[i]), (0.0, 0.0));
        }
    }
}

#[test]
fn flow_clamping_and_rounding_rules() {
    let dir = tempfile::tempdir().unwrap();
    let vals = [
        600.0f32,
        -600.0,
        511.99,
        -512.0,
        0.5 / 64.0,
        -0.49 / 64.0,
        1.0 / 64.0,
        0.0,
    ];
    let mut f = FlowMap::new(vals.len(), 1);
    for (i, &v) in vals.iter().enumerate() {
        f.u[i] = v;
        f.v[i] = -v;
        f.valid[i] = true;
    }
    let p = dir.path().join("c.png");
    write_flow_png(&p, &f).unwrap();
    let raw = read_png(&p, "test").unwrap();
    let r: Vec<u16> = (0..vals.len()).map(|i| raw.samples[3 * i]).collect();
    let g: Vec<u16> = (0..vals.len()).map(|i| raw.samples[3 * i + 1]).collect();
    assert_eq!(r, vec![65535, 0, 65535, 0, 32769, 32768, 32769, 32768]);
    assert_eq!(g, vec![0, 65535, 1, 65535, 32768, 32768, 32767, 32768]);
    assert!((0..vals.len()).all(|i| raw.samples[3 * i + 2] == 1));
}

#[test]
fn disparity_round_trip_and_devkit_rules() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = DispMap::new(6, 2);
    let vals = [0.001f32, 1.0, 255.99, 300.0, 12.3456, 0.0];
    for (i, &v) in vals.iter().enumerate() {
        d.disp[i] = v;
        d.valid[i] = true;
    }
    // Row 2: invalid pixels, whatever their values.
    d.disp[6] = 5.0;
    let p = dir.path().join("d.png");
    write_disp_png(&p, &d).unwrap();
    let raw = read_png(&p, "test").unwrap();
    assert_eq!((raw.channels, raw.bit_depth), (1, 16));
    // Valid values are round(d·256) clamped to [1, 65535]; invalid ones 0.
    assert_eq!(&raw.samples[..6], &[1, 256, 65533, 65535, 3160, 1]);
    assert!(raw.samples[6..].iter().all(|&s| s == 0));
    let back = read_disp_png(&p).unwrap();
    assert_eq!(back, d.quantized());
    assert_eq!(back.disp[1], 1.0);
    assert_eq!(back.disp[0], 1.0 / 256.0);
    assert_eq!(back.valid_count(), 6);
    // Quantised maps round-trip exactly, and so do PNG samples.
    write_disp_png(&p, &back).unwrap();
    assert_eq!(read_png(&p, "test").unwrap().samples, raw.samples);
}

#[test]
fn obj_map_8_and_16_bit() {
    let dir = tempfile::tempdir().unwrap();
    let small = ObjMap {
        width: 4,
        height: 2,
        ids: vec![0, 1, 2, 3, 0, 0, 255, 7],
    };
    let p = dir.path().join("o8.png");
    write_obj_map_png(&p, &small).unwrap();
    assert_eq!(read_png(&p, "t").unwrap().bit_depth, 8);
    assert_eq!(read_obj_map_png(&p).unwrap(), small);
    assert_eq!(small.instance_ids(), vec![1, 2, 3, 7, 255]);
    let big = ObjMap {
        width: 3,
        height: 1,
        ids: vec![0, 300, 65535],
    };
    let p = dir.path().join("o16.png");
    write_obj_map_png(&p, &big).unwrap();
    assert_eq!(read_png(&p, "t").unwrap().bit_depth, 16);
    assert_eq!(read_obj_map_png(&p).unwrap(), big);
}

#[test]
fn poses_and_times_round_trip_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let mut r = rng();
    let poses: Vec<Matrix4<f64>> = (0..5)
        .map(|_| {
            let mut m = Matrix4::identity();
            for row in 0..3 {
                for c in 0..4 {
                    m[(row, c)] = r.gen_range(-1e3..1e3) * 10f64.powi(r.gen_range(-12..3));
                }
            }
            m
        })
        .collect();
    let p = dir.path().join("poses.txt");
    write_poses(&p, &poses).unwrap();
    assert_eq!(read_poses(&p).unwrap(), poses);
    let times: Vec<f64> = (0..7)
        .map(|k| k as f64 * 0.1 + r.gen_range(0.0..1e-3))
        .collect();
    let t = dir.path().join("times.txt");
    write_times(&t, &times).unwrap();
    assert_eq!(read_times(&t).unwrap(), times);
}

#[test]
fn calibration_round_trips_bit_exact() {
    let dir = tempfile::tempdir().unwrap();
    let mut r = rng();
    for k in 0..20 {
        let fx = r.gen_range(50.0..1000.0);
        let c = Calib {
            fx,
            fy: fx * r.gen_range(0.9..1.1),
            cx: r.gen_range(10.0..600.0),
            cy: r.gen_range(10.0..200.0),
            baseline: r.gen_range(0.1..1.0),
        };
        let o = dir.path().join(format!("calib{k}.txt"));
        write_odometry_calib(&o, &c).unwrap();
        let back = read_odometry_calib(&o).unwrap();
        // K is exact; B is stored as P3[0,3] = −fx·B and comes back as (0 − P3[0,3])/fx:
        // exact when some double gives it, else within one ulp — and a second trip is exact.
        assert_eq!(
            (back.fx, back.fy, back.cx, back.cy),
            (c.fx, c.fy, c.cx, c.cy)
        );
        assert!((back.baseline - c.baseline).abs() <= f64::EPSILON * c.baseline);
        write_odometry_calib(&o, &back).unwrap();
        assert_eq!(read_odometry_calib(&o).unwrap(), back);
        let s = dir.path().join(format!("cam{k}.txt"));
        write_cam_to_cam(&s, &back, (1242, 375)).unwrap();
        assert_eq!(read_cam_to_cam(&s).unwrap(), back);
        assert_eq!(read_raw_calib(&s).unwrap(), (back, (1242, 375)));
    }
    // KITTI-like values are exact in one trip.
    let kitti = Calib::KITTI_1242X375;
    let o = dir.path().join("kitti.txt");
    write_odometry_calib(&o, &kitti).unwrap();
    assert_eq!(read_odometry_calib(&o).unwrap(), kitti);
}

/// KITTI odometry sequence 00's `calib.txt`, as distributed.
const ODOMETRY_CALIB_00: &str = "\
P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
";

/// Head of a KITTI raw `calib_cam_to_cam.txt` (2011_09_26), cameras 02 and 03.
const RAW_CALIB_2011_09_26: &str = "\
calib_time: 09-Jan-2012 13:57:47
corner_dist: 9.950000e-02
S_02: 1.392000e+03 5.120000e+02
K_02: 9.597910e+02 0.000000e+00 6.960217e+02 0.000000e+00 9.569251e+02 2.241806e+02 0.000000e+00 0.000000e+00 1.000000e+00
S_rect_02: 1.242000e+03 3.750000e+02
R_rect_02: 9.998817e-01 1.511453e-02 -2.841595e-03 -1.511724e-02 9.998853e-01 -9.338510e-04 2.827154e-03 9.766976e-04 9.999955e-01
P_rect_02: 7.215377e+02 0.000000e+00 6.095593e+02 4.485728e+01 0.000000e+00 7.215377e+02 1.728540e+02 2.163791e-01 0.000000e+00 0.000000e+00 1.000000e+00 2.745884e-03
S_rect_03: 1.242000e+03 3.750000e+02
P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02 -3.395242e+02 0.000000e+00 7.215377e+02 1.728540e+02 2.199936e+00 0.000000e+00 0.000000e+00 1.000000e+00 2.729905e-03
";

#[test]
fn real_kitti_calibration_text_gives_k_and_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("calib.txt");
    std::fs::write(&p, ODOMETRY_CALIB_00).unwrap();
    let c = read_odometry_calib(&p).unwrap();
    assert_eq!(
        (c.fx, c.fy, c.cx, c.cy),
        (718.856, 718.856, 607.1928, 185.2157)
    );
    assert_eq!(c.baseline, (45.38225 - -337.2877) / 718.856);
    assert!((c.baseline - 0.5323).abs() < 1e-4);
    let raw = dir.path().join("calib_cam_to_cam.txt");
    std::fs::write(&raw, RAW_CALIB_2011_09_26).unwrap();
    let (c, size) = read_raw_calib(&raw).unwrap();
    assert_eq!(size, (1242, 375));
    assert_eq!((c.fx, c.cx, c.cy), (721.5377, 609.5593, 172.854));
    assert_eq!(c.baseline, (44.85728 - -339.5242) / 721.5377);
}

/// A pattern image whose values are known exactly after 8-bit quantisation.
fn pattern(w: usize, h: usize, salt: usize) -> ImageF32 {
    ImageF32::from_fn(w, h, |x, y| {
        let v = |k: usize| ((x * 7 + y * 13 + k * 31 + salt * 17) % 256) as f32 / 255.0;
        [v(0), v(1), v(2)]
    })
}

#[test]
fn scene_flow_fixture_reads_back() {
    let root = tempfile::tempdir().unwrap();
    let t = root.path().join("training");
    let (w, h) = (12, 6);
    for (eye, salt0) in [(2, 0), (3, 1)] {
        for (frame, salt1) in [(10, 0), (11, 2)] {
            pattern(w, h, salt0 + salt1)
                .save_png(t.join(format!("image_{eye}/000004_{frame}.png")))
                .unwrap();
        }
    }
    // Flow: pixel (x, y) has u = x/4 − 1, v = −y/64, valid except the first column.
    let mut s = vec![0u16; 3 * w * h];
    for y in 0..h {
        for x in 1..w {
            let i = y * w + x;
            s[3 * i] = (32768 + 16 * x - 64) as u16;
            s[3 * i + 1] = (32768 - y) as u16;
            s[3 * i + 2] = 1;
        }
    }
    write_png_u16(&t.join("flow_occ/000004_10.png"), w, h, 3, &s).unwrap();
    // Disparity: 256·(x + 1) → d = x + 1, invalid on row 0.
    let d: Vec<u16> = (0..w * h)
        .map(|i| if i < w { 0 } else { (256 * (i % w + 1)) as u16 })
        .collect();
    write_png_u16(&t.join("disp_occ_0/000004_10.png"), w, h, 1, &d).unwrap();
    let ids: Vec<u8> = (0..w * h).map(|i| if i % w > 8 { 2 } else { 0 }).collect();
    write_png_u8(&t.join("obj_map/000004_10.png"), w, h, 1, &ids).unwrap();
    std::fs::create_dir_all(t.join("calib_cam_to_cam")).unwrap();
    std::fs::write(t.join("calib_cam_to_cam/000004.txt"), RAW_CALIB_2011_09_26).unwrap();

    let ds = SceneFlowDataset::open(root.path()).unwrap();
    assert_eq!(ds.indices, vec![4]);
    let sample = ds.load_sample(4).unwrap();
    assert_eq!(sample.images.left_t.to_rgb8(), pattern(w, h, 0).to_rgb8());
    assert_eq!(sample.images.right_t1.to_rgb8(), pattern(w, h, 3).to_rgb8());
    let f = sample.flow_occ.unwrap();
    assert!(sample.flow_noc.is_none() && sample.disp_occ_1.is_none());
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            assert_eq!(f.valid[i], x > 0);
            if x > 0 {
                assert_eq!(f.u[i], x as f32 / 4.0 - 1.0);
                assert_eq!(f.v[i], -(y as f32) / 64.0);
            }
        }
    }
    let disp = sample.disp_occ_0.unwrap();
    assert!(!disp.valid[3] && disp.valid[w + 3]);
    assert_eq!(disp.disp[w + 3], 4.0);
    assert_eq!(sample.obj_map.unwrap().instance_ids(), vec![2]);
    assert!((sample.calib.fx - 721.5377).abs() < 1e-12);
    assert!(ds.load_disp(4, DispKind::Noc0, None).is_err());
}

#[test]
fn raw_drive_and_odometry_fixtures_read_back() {
    let root = tempfile::tempdir().unwrap();
    let date = root.path().join("2011_09_26");
    std::fs::create_dir_all(&date).unwrap();
    // S_rect_02 of the fixture: 12 × 6.
    let calib =
        RAW_CALIB_2011_09_26.replace("S_rect_02: 1.242000e+03 3.750000e+02", "S_rect_02: 1.2e1 6");
    std::fs::write(date.join("calib_cam_to_cam.txt"), calib).unwrap();
    let drive = date.join("2011_09_26_drive_0001_sync");
    for k in 0..3 {
        for (cam, salt) in [("image_02", 0), ("image_03", 10)] {
            pattern(12, 6, k + salt)
                .save_png(drive.join(format!("{cam}/data/{k:010}.png")))
                .unwrap();
        }
    }
    std::fs::create_dir_all(date.join("not_a_drive")).unwrap();
    let drives = list_raw_drives(root.path()).unwrap();
    assert_eq!(drives.len(), 1);
    assert_eq!(
        drives[0].frames,
        vec!["0000000000", "0000000001", "0000000002"]
    );
    assert_eq!(drives[0].image_size, (12, 6));
    let (l, r) = drives[0].load_stereo(2).unwrap();
    assert_eq!(l.to_rgb8(), pattern(12, 6, 2).to_rgb8());
    assert_eq!(r.to_rgb8(), pattern(12, 6, 12).to_rgb8());

    let odo = root.path().join("odometry");
    let seq = odo.join("sequences/07");
    std::fs::create_dir_all(&seq).unwrap();
    std::fs::write(seq.join("calib.txt"), ODOMETRY_CALIB_00).unwrap();
    std::fs::write(seq.join("times.txt"), "0.000000e+00\n1.036070e-01\n").unwrap();
    std::fs::create_dir_all(odo.join("poses")).unwrap();
    std::fs::write(
        odo.join("poses/07.txt"),
        "1 0 0 0 0 1 0 0 0 0 1 0\n9.999978e-01 5.272628e-04 -2.066935e-03 -4.690294e-02 -5.296506e-04 9.999992e-01 -1.154865e-03 -2.839928e-02 2.066324e-03 1.155958e-03 9.999971e-01 8.586941e-01\n",
    )
    .unwrap();
    for k in 0..2 {
        pattern(12, 6, k)
            .save_png(seq.join(format!("image_2/{k:06}.png")))
            .unwrap();
        pattern(12, 6, k + 5)
            .save_png(seq.join(format!("image_3/{k:06}.png")))
            .unwrap();
    }
    let q = OdometrySequence::open(&odo, "07").unwrap();
    assert_eq!(q.frames.len(), 2);
    assert_eq!(q.times.as_ref().unwrap()[1], 1.036070e-01);
    let p = &q.poses.as_ref().unwrap()[1];
    assert_eq!(
        (p[(0, 3)], p[(2, 3)], p[(3, 3)]),
        (-4.690294e-02, 8.586941e-01, 1.0)
    );
    assert_eq!(q.calib.fx, 718.856);
    assert!(Path::new(&q.left_path(1)).exists());
}
