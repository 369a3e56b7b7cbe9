#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]
//! Cross-check of mocapd's OpenCV FileStorage reader and writer against OpenCV's own `cv2.FileStorage`.
//!
//! Runs `$MOCAPD_PYTHON tests/python/check_opencv_storage.py FILE...` (default interpreter `python3`;
//! needs `pip install opencv-python-headless`). Without the interpreter or cv2 the test prints why and
//! passes, except under `CI=true`, where it fails. To run it locally:
//!
//! ```text
//! MOCAPD_PYTHON=target/venv/bin/python cargo test --release -p mocap-tests --test opencv_storage
//! ```
//!
//! 1. We write a single camera and a stereo pair, YAML and XML, to a temporary folder; OpenCV must read
//!    every key with exactly the numbers we wrote (17 significant digits make the decimal text
//!    round-trip to the same `f64`; the script prints Python reprs, which also round-trip exactly).
//! 2. OpenCV's reading of the real sample files (`left_intrinsics.yml`, `stereo_calib.xml`) and of our
//!    written files must agree with our generic reader, key by key: integers, reals, strings,
//!    sequences, matrices (`dt: f` matrices compared in single precision, as OpenCV stores them).

use std::path::Path;
use std::process::Command;

use mocap_engine::calib::opencv_storage::{
    read_camera, read_stereo, read_storage, write_camera, write_stereo, Format, Node, StereoPair,
};
use mocap_engine::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};
use mocap_engine::formats::require_reference_data;
use mocap_tests::{python_script, reference_python};
use nalgebra::{Point3, Vector3};
use serde_json::Value;

/// What OpenCV reads from `paths`, or `None` when cv2 is unavailable (reason printed).
fn opencv(paths: &[&Path]) -> Option<Value> {
    let python = reference_python("cv2")?;
    let out = Command::new(&python)
        .arg(python_script("check_opencv_storage.py"))
        .args(paths)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python.display()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "check_opencv_storage.py failed ({}): {stderr}", out.status);
    Some(serde_json::from_slice(&out.stdout).expect("check_opencv_storage.py prints JSON"))
}

fn num(v: &Value) -> f64 {
    v.as_str().expect("numbers are repr strings").parse().expect("a Python float repr")
}

/// Our node and OpenCV's reading of it are the same value.
fn same(ours: &Node, cv: &Value, what: &str) {
    let ty = cv["type"].as_str().unwrap();
    match ours {
        Node::Int(i) => {
            assert_eq!(ty, "int", "{what}");
            assert_eq!(cv["value"].as_str().unwrap().parse::<i64>().unwrap(), *i, "{what}");
        }
        Node::Real(r) => {
            assert_eq!(ty, "real", "{what}");
            let theirs = num(&cv["value"]);
            assert!(theirs == *r || (theirs.is_nan() && r.is_nan()), "{what}: {theirs} vs {r}");
        }
        Node::Str(s) => {
            assert_eq!(ty, "string", "{what}");
            assert_eq!(cv["value"].as_str().unwrap(), s, "{what}");
        }
        Node::Seq(items) => {
            assert_eq!(ty, "seq", "{what}");
            let theirs = cv["items"].as_array().unwrap();
            assert_eq!(theirs.len(), items.len(), "{what}");
            for (i, (a, b)) in items.iter().zip(theirs).enumerate() {
                same(a, b, &format!("{what}[{i}]"));
            }
        }
        Node::Map(_) => assert_eq!(ty, "map", "{what}"),
        Node::Mat(m) => {
            assert_eq!(ty, "matrix", "{what}");
            assert_eq!(cv["rows"].as_u64().unwrap() as usize, m.rows, "{what}");
            assert_eq!(cv["cols"].as_u64().unwrap() as usize, m.cols, "{what}");
            let theirs: Vec<f64> = cv["data"].as_array().unwrap().iter().map(num).collect();
            assert_eq!(theirs.len(), m.data.len(), "{what}");
            for (i, (&a, &b)) in m.data.iter().zip(&theirs).enumerate() {
                // OpenCV keeps `dt: f` data as f32: compare our f64 rounded to f32.
                let a = if m.dt == "f" { f64::from(a as f32) } else { a };
                assert_eq!(a, b, "{what}: element {i}");
            }
        }
    }
}

/// Every top-level key of `text` (read by us) against OpenCV's reading of the same file.
fn same_file(text: &str, cv: &Value, name: &str) {
    let ours = read_storage(text).unwrap_or_else(|e| panic!("{name}: {e}"));
    let theirs = cv.as_object().unwrap();
    assert_eq!(theirs.len(), ours.entries.len(), "{name}: key count (OpenCV: {:?})", theirs.keys());
    for e in &ours.entries {
        let v = theirs.get(&e.key).unwrap_or_else(|| panic!("{name}: OpenCV has no key {}", e.key));
        same(&e.node, v, &format!("{name}: {}", e.key));
    }
}

fn matrix(cv: &Value, key: &str) -> Vec<f64> {
    assert_eq!(cv[key]["type"], "matrix", "{key}");
    cv[key]["data"].as_array().unwrap().iter().map(num).collect()
}

fn camera(name: &str, eye: Point3<f64>) -> CameraModel {
    CameraModel {
        name: name.into(),
        width: 1280,
        height: 1024,
        intrinsics: Intrinsics {
            fx: 1100.0 + 1.0 / 3.0,
            fy: 1099.0 + 2.0 / 7.0,
            cx: 639.5 + 1e-9,
            cy: 511.123456789,
            skew: 0.0,
        },
        distortion: Distortion { k1: -0.08 - 1.0 / 3e5, k2: 0.021_987_654_321, p1: 1.0 / 7e4, p2: -2.5e-4, k3: 1e-17 },
        camera_from_world: CameraFromWorld::look_at(&eye, &Point3::new(0.0, 0.0, 1.0), &Vector3::z()),
    }
}

#[test]
fn opencv_reads_what_we_write() {
    let dir = tempfile::tempdir().unwrap();
    let cam = camera("cam 0", Point3::new(3.0, 1.0, 2.0));
    let pair = StereoPair { left: cam.clone(), right: camera("cam 1", Point3::new(3.0, -1.0, 2.5)) };
    let mut files = Vec::new();
    for (format, ext) in [(Format::Yaml, "yml"), (Format::Xml, "xml")] {
        let single = dir.path().join(format!("camera.{ext}"));
        std::fs::write(&single, write_camera(&cam, format)).unwrap();
        let stereo = dir.path().join(format!("stereo.{ext}"));
        std::fs::write(&stereo, write_stereo(&pair, format)).unwrap();
        files.push(single);
        files.push(stereo);
    }
    let paths: Vec<&Path> = files.iter().map(|p| p.as_path()).collect();
    let Some(cv) = opencv(&paths) else { return };
    eprintln!("OpenCV {}", cv["_opencv_version"]);

    let k = |c: &CameraModel| {
        let i = c.intrinsics;
        vec![i.fx, i.skew, i.cx, 0.0, i.fy, i.cy, 0.0, 0.0, 1.0]
    };
    let d = |c: &CameraModel| {
        let d = c.distortion;
        vec![d.k1, d.k2, d.p1, d.p2, d.k3]
    };
    let r_of = |iso: &nalgebra::Isometry3<f64>| {
        let r = iso.rotation.to_rotation_matrix().into_inner();
        (0..9).map(|i| r[(i / 3, i % 3)]).collect::<Vec<f64>>()
    };
    let t_of = |iso: &nalgebra::Isometry3<f64>| iso.translation.vector.iter().copied().collect::<Vec<f64>>();
    for path in &files {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let v = &cv[path.to_str().unwrap()];
        let text = std::fs::read_to_string(path).unwrap();
        // OpenCV and our reader agree on every key.
        same_file(&text, v, &name);
        if name.starts_with("camera") {
            // Exactly the numbers of the camera we wrote.
            assert_eq!(matrix(v, "camera_matrix"), k(&cam), "{name}");
            assert_eq!(matrix(v, "distortion_coefficients"), d(&cam), "{name}");
            assert_eq!(matrix(v, "R"), r_of(&cam.camera_from_world.0), "{name}");
            assert_eq!(matrix(v, "T"), t_of(&cam.camera_from_world.0), "{name}");
            assert_eq!(v["image_width"]["value"], "1280", "{name}");
            assert_eq!(v["image_height"]["value"], "1024", "{name}");
            assert_eq!(v["camera_name"]["value"], "cam 0", "{name}");
            let back = read_camera(&text, &name).unwrap();
            assert_eq!((back.intrinsics, back.distortion), (cam.intrinsics, cam.distortion), "{name}");
        } else {
            assert_eq!(matrix(v, "M1"), k(&pair.left), "{name}");
            assert_eq!(matrix(v, "D1"), d(&pair.left), "{name}");
            assert_eq!(matrix(v, "M2"), k(&pair.right), "{name}");
            assert_eq!(matrix(v, "D2"), d(&pair.right), "{name}");
            let rel = pair.right.camera_from_world.0 * pair.left.camera_from_world.0.inverse();
            assert_eq!(matrix(v, "R"), r_of(&rel), "{name}");
            assert_eq!(matrix(v, "T"), t_of(&rel), "{name}");
            assert_eq!(v["camera_name_2"]["value"], "cam 1", "{name}");
            let back = read_stereo(&text, &name).unwrap();
            assert_eq!(back.right.intrinsics, pair.right.intrinsics, "{name}");
        }
    }
}

#[test]
fn opencv_and_we_read_the_sample_files_alike() {
    let Some(data) = require_reference_data() else { return };
    let dir = data.join("calib/opencv_samples_data");
    let files = [dir.join("left_intrinsics.yml"), dir.join("stereo_calib.xml")];
    let paths: Vec<&Path> = files.iter().map(|p| p.as_path()).collect();
    let Some(cv) = opencv(&paths) else { return };
    for path in &files {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let text = std::fs::read_to_string(path).unwrap();
        same_file(&text, &cv[path.to_str().unwrap()], &name);
    }
    // And the camera itself, exactly as OpenCV reads it.
    let text = std::fs::read_to_string(&files[0]).unwrap();
    let cam = read_camera(&text, "left_intrinsics.yml").unwrap();
    let v = &cv[files[0].to_str().unwrap()];
    let k = matrix(v, "camera_matrix");
    assert_eq!([cam.intrinsics.fx, cam.intrinsics.cx, cam.intrinsics.fy, cam.intrinsics.cy], [k[0], k[2], k[4], k[5]]);
    assert_eq!(cam.distortion.k1, matrix(v, "distortion_coefficients")[0]);
}
