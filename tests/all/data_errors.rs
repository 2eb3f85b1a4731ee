//! Every bad input gets its typed `DataError`, naming the file — never a panic or a silently
//! wrong value.

use std::path::Path;

use resflow::data::kitti::{
    DispMap, FlowMap, OdometrySequence, SceneFlowDataset, list_raw_drives, read_cam_to_cam,
    read_disp_png, read_flow_png, read_obj_map_png, read_odometry_calib, read_poses,
    read_raw_calib, read_times, write_disp_png, write_flow_png, write_poses,
};
use resflow::data::png_io::{write_png_u8, write_png_u16};
use resflow::data::{DataError, ImageF32};

fn grey8(p: &Path, w: usize, h: usize) {
    write_png_u8(p, w, h, 1, &vec![7u8; w * h]).unwrap();
}

fn names(err: &DataError, p: &Path) {
    let msg = err.to_string();
    assert!(
        msg.contains(&p.display().to_string()),
        "message `{msg}` does not name {}",
        p.display()
    );
}

#[test]
fn missing_files() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nope.png");
    for e in [
        read_flow_png(&p).unwrap_err(),
        read_disp_png(&p).unwrap_err(),
        read_obj_map_png(&p).unwrap_err(),
        ImageF32::load_png(&p).unwrap_err(),
        read_poses(&p).unwrap_err(),
        read_odometry_calib(&p).unwrap_err(),
    ] {
        assert!(matches!(e, DataError::Missing { .. }), "{e:?}");
        names(&e, &p);
    }
}

#[test]
fn eight_bit_where_sixteen_is_required() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("flow8.png");
    write_png_u8(&f, 4, 3, 3, &[9u8; 36]).unwrap();
    let e = read_flow_png(&f).unwrap_err();
    assert!(matches!(e, DataError::BitDepth { found: 8, .. }), "{e:?}");
    names(&e, &f);
    let d = dir.path().join("disp8.png");
    grey8(&d, 4, 3);
    assert!(matches!(
        read_disp_png(&d).unwrap_err(),
        DataError::BitDepth { found: 8, .. }
    ));
}

#[test]
fn wrong_channel_counts() {
    let dir = tempfile::tempdir().unwrap();
    let grey16 = dir.path().join("g16.png");
    write_png_u16(&grey16, 4, 3, 1, &[1u16; 12]).unwrap();
    let e = read_flow_png(&grey16).unwrap_err();
    assert!(matches!(e, DataError::Channels { found: 1, .. }), "{e:?}");
    let rgb16 = dir.path().join("rgb16.png");
    write_png_u16(&rgb16, 4, 3, 3, &[1u16; 36]).unwrap();
    assert!(matches!(
        read_disp_png(&rgb16).unwrap_err(),
        DataError::Channels { found: 3, .. }
    ));
    assert!(matches!(
        read_obj_map_png(&rgb16).unwrap_err(),
        DataError::Channels { found: 3, .. }
    ));
    let rgba = dir.path().join("rgba.png");
    write_png_u8(&rgba, 4, 3, 4, &[1u8; 48]).unwrap();
    let e = ImageF32::load_png(&rgba).unwrap_err();
    assert!(matches!(e, DataError::Channels { found: 4, .. }), "{e:?}");
    let grey = dir.path().join("grey.png");
    grey8(&grey, 4, 3);
    assert!(matches!(
        ImageF32::load_png(&grey).unwrap_err(),
        DataError::Channels { found: 1, .. }
    ));
}

#[test]
fn corrupt_png() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.png");
    std::fs::write(&p, b"\x89PNG\r\n\x1a\nthis is not a png").unwrap();
    let e = read_flow_png(&p).unwrap_err();
    assert!(matches!(e, DataError::Png { .. }), "{e:?}");
    names(&e, &p);
}

/// The calibration of the small KITTI layouts below (8 px wide images).
fn calib() -> resflow::data::Calib {
    resflow::data::Calib {
        fx: 10.0,
        fy: 10.0,
        cx: 4.0,
        cy: 2.0,
        baseline: 0.5,
    }
}

fn sceneflow_fixture(root: &Path, right_w: usize, flow_w: usize) {
    let t = root.join("training");
    let img = |w: usize| ImageF32::from_fn(w, 4, |x, y| [x as f32 / 10.0, y as f32 / 4.0, 0.5]);
    img(8).save_png(t.join("image_2/000000_10.png")).unwrap();
    img(8).save_png(t.join("image_2/000000_11.png")).unwrap();
    img(right_w)
        .save_png(t.join("image_3/000000_10.png"))
        .unwrap();
    img(8).save_png(t.join("image_3/000000_11.png")).unwrap();
    let mut f = FlowMap::new(flow_w, 4);
    f.valid[0] = true;
    write_flow_png(t.join("flow_occ/000000_10.png"), &f).unwrap();
    let c = calib();
    resflow::data::kitti::write_cam_to_cam(t.join("calib_cam_to_cam/000000.txt"), &c, (8, 4))
        .unwrap();
}

#[test]
fn size_mismatches() {
    // A scene-flow sample whose right image is `right_w` and flow `flow_w` wide (the left
    // image: 8) is a size mismatch of width `found_w`, naming `folder`.
    let sceneflow = |right_w: usize, flow_w: usize, found: usize, folder: &str| {
        let dir = tempfile::tempdir().unwrap();
        sceneflow_fixture(dir.path(), right_w, flow_w);
        let ds = SceneFlowDataset::open(dir.path()).unwrap();
        let e = ds.load_sample(0).unwrap_err();
        assert!(
            matches!(
                e,
                DataError::SizeMismatch {
                    expected_w: 8,
                    found_w,
                    ..
                } if found_w == found
            ),
            "{e:?}"
        );
        assert!(e.to_string().contains(folder));
    };
    // Left vs right.
    sceneflow(9, 8, 9, "image_3");
    // Image vs ground truth.
    sceneflow(8, 7, 7, "flow_occ");
    // Raw image vs S_rect_02.
    let c = tempfile::tempdir().unwrap();
    let date = c.path().join("2011_09_26");
    let calib = calib();
    resflow::data::kitti::write_cam_to_cam(date.join("calib_cam_to_cam.txt"), &calib, (8, 5))
        .unwrap();
    let img = ImageF32::new(8, 4);
    for cam in ["image_02", "image_03"] {
        img.save_png(date.join(format!(
            "2011_09_26_drive_0001_sync/{cam}/data/0000000000.png"
        )))
        .unwrap();
    }
    let drives = list_raw_drives(c.path()).unwrap();
    let e = drives[0].load_stereo(0).unwrap_err();
    assert!(
        matches!(
            e,
            DataError::SizeMismatch {
                expected_h: 5,
                found_h: 4,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn missing_right_frame_and_empty_layouts() {
    let c = tempfile::tempdir().unwrap();
    let date = c.path().join("2011_09_26");
    let calib = calib();
    resflow::data::kitti::write_cam_to_cam(date.join("calib_cam_to_cam.txt"), &calib, (8, 4))
        .unwrap();
    let drive = date.join("2011_09_26_drive_0002_sync");
    let img = ImageF32::new(8, 4);
    img.save_png(drive.join("image_02/data/0000000000.png"))
        .unwrap();
    img.save_png(drive.join("image_02/data/0000000001.png"))
        .unwrap();
    img.save_png(drive.join("image_03/data/0000000000.png"))
        .unwrap();
    let e = list_raw_drives(c.path()).unwrap_err();
    assert!(matches!(e, DataError::Missing { .. }), "{e:?}");
    assert!(e.to_string().contains("0000000001.png"));
    let empty = tempfile::tempdir().unwrap();
    assert!(matches!(
        list_raw_drives(empty.path()).unwrap_err(),
        DataError::Layout { .. }
    ));
    std::fs::create_dir_all(empty.path().join("training/image_2")).unwrap();
    assert!(matches!(
        SceneFlowDataset::open(empty.path()).unwrap_err(),
        DataError::Layout { .. }
    ));
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

const P: &str = "1e2 0 5e1 0 0 1e2 2e1 0 0 0 1 0";
const P3: &str = "1e2 0 5e1 -5e1 0 1e2 2e1 0 0 0 1 0";

#[test]
fn malformed_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ok = write(
        d,
        "ok.txt",
        &format!("P0: {P}\nP1: {P3}\nP2: {P}\nP3: {P3}\n"),
    );
    assert_eq!(read_odometry_calib(&ok).unwrap().baseline, 0.5);
    // Missing key.
    let p = write(d, "nokey.txt", &format!("P0: {P}\nP2: {P}\n"));
    let e = read_odometry_calib(&p).unwrap_err();
    assert!(
        matches!(&e, DataError::MissingKey { key, .. } if key == "P3"),
        "{e:?}"
    );
    // Wrong count, with the line number.
    let p = write(d, "count.txt", &format!("P2: {P}\nP3: 1 2 3\n"));
    let e = read_odometry_calib(&p).unwrap_err();
    assert!(matches!(e, DataError::Parse { line: 2, .. }), "{e:?}");
    names(&e, &p);
    // Not a number; non-finite.
    let p = write(
        d,
        "nan.txt",
        &format!("P2: {P}\nP3: {}\n", P3.replace("-5e1", "abc")),
    );
    assert!(matches!(
        read_odometry_calib(&p).unwrap_err(),
        DataError::Parse { line: 2, .. }
    ));
    let p = write(
        d,
        "inf.txt",
        &format!("P2: {}\nP3: {P3}\n", P.replace("5e1", "inf")),
    );
    assert!(matches!(
        read_odometry_calib(&p).unwrap_err(),
        DataError::Parse { line: 1, .. }
    ));
    // A line without `key:`.
    let p = write(d, "colon.txt", &format!("P2 {P}\n"));
    assert!(matches!(
        read_odometry_calib(&p).unwrap_err(),
        DataError::Parse { line: 1, .. }
    ));
    // Left and right swapped: negative baseline.
    let p = write(d, "swap.txt", &format!("P_rect_02: {P3}\nP_rect_03: {P}\n"));
    assert!(matches!(
        read_cam_to_cam(&p).unwrap_err(),
        DataError::InvalidValue { .. }
    ));
    // Raw calibration without S_rect_02, or with a non-integer size.
    let p = write(d, "raw.txt", &format!("P_rect_02: {P}\nP_rect_03: {P3}\n"));
    assert!(matches!(
        read_raw_calib(&p).unwrap_err(),
        DataError::MissingKey { .. }
    ));
    let p = write(
        d,
        "raw2.txt",
        &format!("S_rect_02: 12.5 4\nP_rect_02: {P}\nP_rect_03: {P3}\n"),
    );
    assert!(matches!(
        read_raw_calib(&p).unwrap_err(),
        DataError::InvalidValue { .. }
    ));
}

#[test]
fn malformed_poses_and_times() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let p = write(
        d,
        "p.txt",
        "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n",
    );
    let e = read_poses(&p).unwrap_err();
    assert!(matches!(e, DataError::Parse { line: 2, .. }), "{e:?}");
    assert!(e.to_string().contains("expected 12 numbers, found 11"));
    let p = write(d, "p2.txt", "1 0 0 NaN 0 1 0 0 0 0 1 0\n");
    assert!(matches!(
        read_poses(&p).unwrap_err(),
        DataError::Parse { line: 1, .. }
    ));
    let t = write(d, "t.txt", "0.0\n0.1 0.2\n");
    assert!(matches!(
        read_times(&t).unwrap_err(),
        DataError::Parse { line: 2, .. }
    ));
    // Writing a non-rigid bottom row or a non-finite entry is refused.
    let mut m = nalgebra::Matrix4::<f64>::identity();
    m[(3, 0)] = 1.0;
    assert!(matches!(
        write_poses(d.join("w.txt"), &[m]).unwrap_err(),
        DataError::InvalidValue { .. }
    ));
    m[(3, 0)] = 0.0;
    m[(0, 3)] = f64::NAN;
    assert!(matches!(
        write_poses(d.join("w.txt"), &[m]).unwrap_err(),
        DataError::InvalidValue { .. }
    ));
}

#[test]
fn odometry_count_mismatch() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("sequences/00");
    std::fs::create_dir_all(&seq).unwrap();
    write(&seq, "calib.txt", &format!("P2: {P}\nP3: {P3}\n"));
    for k in 0..2 {
        for cam in ["image_2", "image_3"] {
            ImageF32::new(4, 4)
                .save_png(seq.join(format!("{cam}/{k:06}.png")))
                .unwrap();
        }
    }
    write(&seq, "times.txt", "0\n0.1\n0.2\n");
    let e = OdometrySequence::open(dir.path(), "00").unwrap_err();
    assert!(matches!(e, DataError::Parse { line: 0, .. }), "{e:?}");
    assert!(e.to_string().contains("3 timestamps for 2 frames"));
}

#[test]
fn non_finite_or_negative_values_are_not_written() {
    let dir = tempfile::tempdir().unwrap();
    let mut f = FlowMap::new(3, 1);
    f.valid[1] = true;
    f.u[1] = f32::INFINITY;
    let e = write_flow_png(dir.path().join("f.png"), &f).unwrap_err();
    assert!(matches!(e, DataError::InvalidValue { .. }), "{e:?}");
    assert!(e.to_string().contains("(1, 0)"));
    let mut d = DispMap::new(3, 1);
    d.valid[2] = true;
    d.disp[2] = -1.0;
    assert!(matches!(
        write_disp_png(dir.path().join("d.png"), &d).unwrap_err(),
        DataError::InvalidValue { .. }
    ));
    d.disp[2] = f32::NAN;
    assert!(matches!(
        write_disp_png(dir.path().join("d.png"), &d).unwrap_err(),
        DataError::InvalidValue { .. }
    ));
    // Inconsistent lengths.
    let mut f = FlowMap::new(3, 1);
    f.u.pop();
    assert!(matches!(
        write_flow_png(dir.path().join("f.png"), &f).unwrap_err(),
        DataError::InvalidValue { .. }
    ));
}
