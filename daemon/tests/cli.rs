//! The command-line contract: bad arguments, configs and paths give one line saying what and where,
//! and a non-zero exit, before any device starts.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn mocapd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mocapd"))
}

fn one_error_line(out: &std::process::Output) -> String {
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one line, got:\n{err}");
    lines[0].to_string()
}

#[test]
fn unknown_config_key_names_key_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[stage]\nkind = \"sim\"\n\n[sim]\nseed = 4\ncamera-count = 8\n").unwrap();
    let out = mocapd().args(["run", "--duration", "1", "--config"]).arg(&cfg).output().unwrap();
    let line = one_error_line(&out);
    assert!(line.contains("camera-count"), "{line}");
    assert!(line.contains("bad.toml:6:"), "{line}");
    assert_eq!(out.status.code(), Some(78));
}

#[test]
fn unwritable_takes_folder_is_reported_before_devices_start() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("not-a-dir");
    std::fs::write(&file, "x").unwrap();
    let t0 = std::time::Instant::now();
    let out =
        mocapd().args(["run", "--duration", "5", "--record", "--takes"]).arg(file.join("takes")).output().unwrap();
    let line = one_error_line(&out);
    assert!(line.contains("cannot record") && line.contains("not-a-dir"), "{line}");
    assert!(t0.elapsed().as_secs_f64() < 4.0, "it must fail at once, not after running");
}

#[test]
fn bad_arguments_are_one_line() {
    for args in
        [vec!["run", "--duration", "-3"], vec!["run", "--duration", "soon"], vec!["run", "--bogus"], vec!["fly"]]
    {
        let out = mocapd().args(&args).output().unwrap();
        let line = one_error_line(&out);
        assert!(line.starts_with("mocapd: error:"), "{args:?}: {line}");
    }
    let out = mocapd().args(["run", "--config", "/nonexistent/mocapd.toml"]).output().unwrap();
    let line = one_error_line(&out);
    assert!(line.contains("/nonexistent/mocapd.toml"), "{line}");
}

#[test]
fn export_of_a_missing_take_is_one_line() {
    let out = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .args(["export", "/nonexistent/take", "--c3d", "/tmp/x.c3d"])
        .output()
        .unwrap();
    let line = one_error_line(&out);
    assert!(line.contains("/nonexistent/take"), "{line}");
}

/// `mocap inspect --json` keeps its key contract; values from the c3d.org sample's README facts.
#[test]
fn inspect_json_keys_and_values() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let out = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .args(["inspect", "--json"])
        .arg(data.join("c3d/sample01_Eb015pr.c3d"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "format",
        "frames",
        "rate_hz",
        "points",
        "labels",
        "units",
        "analog_channels",
        "analog_rate_hz",
        "events",
        "joints",
        "processor",
    ] {
        assert!(v.get(key).is_some(), "missing key {key}");
    }
    assert_eq!(v["format"], "c3d");
    assert_eq!(v["frames"], 450);
    assert_eq!(v["points"], 26);
    assert_eq!(v["analog_channels"], 16);
    assert_eq!(v["processor"], "intel");
    assert_eq!(v["labels"][0], "RFT1");
    assert!((v["rate_hz"].as_f64().unwrap() - 50.0).abs() < 1e-9);
    assert!((v["analog_rate_hz"].as_f64().unwrap() - 200.0).abs() < 1e-9);
    // A file that is not C3D is one clear line, not a panic.
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.c3d");
    std::fs::write(&junk, vec![7u8; 2000]).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_mocap")).args(["inspect"]).arg(&junk).output().unwrap();
    let line = one_error_line(&out);
    assert!(line.contains("junk.c3d"), "{line}");
}

/// `mocap inspect --json` on the skeleton formats: frames, rate and joints as the files' headers say.
#[test]
fn inspect_skeleton_formats() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let json = |rel: &str| -> serde_json::Value {
        let out =
            Command::new(env!("CARGO_BIN_EXE_mocap")).args(["inspect", "--json"]).arg(data.join(rel)).output().unwrap();
        assert!(out.status.success(), "{rel}: {}", String::from_utf8_lossy(&out.stderr));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let b = json("bvh/cmu_131_01.bvh");
    assert_eq!(b["format"], "bvh");
    assert_eq!(b["frames"], 994);
    assert_eq!(b["joints"].as_array().unwrap().len(), 31);
    assert!((b["rate_hz"].as_f64().unwrap() - 120.0).abs() < 0.01, "Frame Time 0.0083333");
    let a = json("asf-amc/cmu_02.asf");
    assert_eq!(a["format"], "asf");
    assert_eq!(a["joints"][0], "root");
    let m = json("asf-amc/cmu_02_01.amc");
    assert_eq!(m["format"], "amc");
    assert_eq!(m["frames"], 343);
}

/// `mocap convert`: C3D to TRC keeps labels, rate and coordinates (README value of RFT1, frame 1);
/// C3D (integer) to C3D (float) keeps every valid point within float32 rounding.
#[test]
fn convert_c3d_to_trc_and_c3d() {
    use mocap_engine::formats::c3d::read_c3d;
    use mocap_engine::formats::trc::read_trc;
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let trc = dir.path().join("walk.trc");
    let out = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .arg("convert")
        .arg(data.join("c3d/sample01_Eb015pr.c3d"))
        .arg(&trc)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let t = read_trc(&std::fs::read_to_string(&trc).unwrap()).unwrap();
    assert_eq!(t.labels.len(), 26);
    assert_eq!(t.labels[0], "RFT1");
    assert_eq!(t.frames.len(), 450);
    assert!((t.rate_hz - 50.0).abs() < 1e-9);
    let p = t.frames[0][0].unwrap();
    for (got, want) in p.iter().zip([248.58334, 226.83334, 37.416668]) {
        assert!((got - want).abs() < 1e-4, "{p:?}");
    }
    let c3d = dir.path().join("float.c3d");
    let src = data.join("c3d/sample01_Eb015pi.c3d");
    let out = Command::new(env!("CARGO_BIN_EXE_mocap")).arg("convert").arg(&src).arg(&c3d).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let a = read_c3d(&std::fs::read(&src).unwrap()).unwrap();
    let b = read_c3d(&std::fs::read(&c3d).unwrap()).unwrap();
    assert_eq!(a.point_labels, b.point_labels);
    assert_eq!(a.frames.len(), b.frames.len());
    for (ra, rb) in a.frames.iter().zip(&b.frames) {
        for (pa, pb) in ra.iter().zip(rb) {
            assert_eq!(pa.is_some(), pb.is_some());
            if let (Some(pa), Some(pb)) = (pa, pb) {
                for k in 0..3 {
                    assert!((pa.xyz[k] - pb.xyz[k]).abs() <= 1e-3, "{pa:?} {pb:?}");
                }
            }
        }
    }
    // C3D to wide CSV: one row per frame, the README's RFT1 of frame 1 in its three columns.
    let csv = dir.path().join("walk.csv");
    let out = Command::new(env!("CARGO_BIN_EXE_mocap")).arg("convert").arg(&src).arg(&csv).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&csv).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 2 + 450);
    assert!(lines[0].contains("units: mm") && lines[0].contains("rate: 50 Hz"), "{}", lines[0]);
    assert!(lines[1].starts_with("frame,time_s,RFT1_x,RFT1_y,RFT1_z,RFT2_x"), "{}", lines[1]);
    let row: Vec<f64> = lines[2].split(',').take(5).map(|v| v.parse().unwrap()).collect();
    for (got, want) in row[2..].iter().zip([248.58334, 226.83334, 37.416668]) {
        assert!((got - want).abs() < 1e-4, "{row:?}");
    }
    let out = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .arg("convert")
        .arg(&src)
        .arg(dir.path().join("x.bvh"))
        .output()
        .unwrap();
    let line = one_error_line(&out);
    assert!(line.contains("not supported"), "{line}");
}

/// `mocap calibrate convert`: OpenCV's published left camera survives YAML -> mocapd TOML -> XML ->
/// mocapd TOML exactly (17 significant digits everywhere); aniposelib's 12 cameras go to mocapd TOML
/// and back with every projection kept (to 1e-9 relative: the rotation passes through a quaternion); an
/// OpenCV file that holds no camera and a 12-camera rig written as OpenCV are one-line errors.
#[test]
#[allow(clippy::float_cmp)] // exact by design: 17 significant digits round-trip bit for bit
fn calibrate_convert_between_formats() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let mocap = || Command::new(env!("CARGO_BIN_EXE_mocap"));
    let run = |args: &[&std::path::Path]| {
        let out = mocap().args(["calibrate", "convert"]).args(args).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    let yml = data.join("calib/opencv_samples_data/left_intrinsics.yml");
    let (t1, x, t2) = (dir.path().join("a.toml"), dir.path().join("b.xml"), dir.path().join("c.toml"));
    run(&[&yml, &t1]);
    run(&[&t1, &x]);
    run(&[&x, &t2]);
    let read = |p: &std::path::Path| {
        mocap_engine::camera::calibration::Calibration::from_toml(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let (a, c) = (read(&t1), read(&t2));
    assert_eq!(a, c);
    let k = a.cameras[0].intrinsics;
    assert_eq!((k.fx, k.cx, k.cy), (535.915_733_961_632, 342.283_154_733_083_73, 235.570_829_097_881_73));
    assert_eq!(a.cameras[0].distortion.k1, -0.266_372_609_096_606_8);

    let ani = data.join("calib/aniposelib_mouse-outdoor_12cam/calibration_right_4_10_2026_adjusted.toml");
    let (m, back) = (dir.path().join("m.toml"), dir.path().join("back.toml"));
    run(&[&ani, &m]);
    let out = mocap().args(["calibrate", "convert", "--to", "anipose"]).arg(&m).arg(&back).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let original =
        mocap_engine::calib::anipose::parse_calibration_toml(&std::fs::read_to_string(&ani).unwrap()).unwrap();
    let again = mocap_engine::calib::anipose::parse_calibration_toml(&std::fs::read_to_string(&back).unwrap()).unwrap();
    assert_eq!(original.cameras.len(), 12);
    let p = nalgebra::Point3::new(0.02, -0.15, 0.5);
    for (o, g) in original.cameras.iter().zip(&again.cameras) {
        assert_eq!(o.name, g.name);
        let (po, pg) = (o.project(&p), g.project(&p));
        if let (Some(po), Some(pg)) = (po, pg) {
            assert!((po - pg).norm() < 1e-9 * (1.0 + po.coords.norm()), "{}: {po} vs {pg}", o.name);
        }
    }

    let out = mocap()
        .args(["calibrate", "convert"])
        .arg(data.join("calib/opencv_samples_data/stereo_calib.xml"))
        .arg(dir.path().join("x.toml"))
        .output()
        .unwrap();
    assert!(one_error_line(&out).contains("no camera_matrix"));
    let out = mocap().args(["calibrate", "convert"]).arg(&m).arg(dir.path().join("x.yml")).output().unwrap();
    assert!(one_error_line(&out).contains("one camera or a stereo pair"));
}

fn last_error_line(out: &std::process::Output) -> String {
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    let line = err.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or_default().to_string();
    assert!(line.starts_with("mocap: error:"), "{err}");
    line
}

/// `mocap calibrate board` on OpenCV's 13 left images reproduces OpenCV's numbers (shared/data's
/// README, OpenCV 5.1 and 4.14 with its calibration sample's 23 x 23 corner window): fx, fy within
/// 0.5 % of 536.07 / 536.02, cx, cy within 2 px of 342.37 / 235.54, RMS within 5 % of 0.4088 px; all 13
/// boards found; left02 the worst view (OpenCV: 1.22 px). Bad input: an image that is not an image, a
/// board searched at the wrong size, a picture with no board: each says which and why.
#[test]
fn calibrate_board_matches_opencv_and_explains_bad_input() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = data.join("calib/opencv_samples_data");
    let images: Vec<_> =
        [1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14].iter().map(|k| d.join(format!("left{k:02}.jpg"))).collect();
    let (out, json, png) = (dir.path().join("left.toml"), dir.path().join("left.json"), dir.path().join("left.png"));
    let o = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .args(["calibrate", "board", "--pattern", "9x6", "--square", "0.025", "--images"])
        .args(&images)
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .arg("--plot")
        .arg(&png)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let f = |k: &str| r[k].as_f64().unwrap();
    assert!((f("fx") / 536.0742 - 1.0).abs() < 0.005 && (f("fy") / 536.0171 - 1.0).abs() < 0.005, "{r}");
    assert!((f("cx") - 342.3700).abs() < 2.0 && (f("cy") - 235.5376).abs() < 2.0, "{r}");
    assert!((f("rms_px") / 0.408774 - 1.0).abs() < 0.05, "{r}");
    assert_eq!(r["views_used"].as_u64(), Some(13));
    assert_eq!(r["views_rejected"].as_array().unwrap().len(), 0);
    assert_eq!(r["dist"].as_array().unwrap().len(), 5);
    let per_view = r["per_view_rms_px"].as_array().unwrap();
    let worst =
        per_view.iter().max_by(|a, b| a["rms_px"].as_f64().unwrap().total_cmp(&b["rms_px"].as_f64().unwrap())).unwrap();
    assert!(worst["image"].as_str().unwrap().ends_with("left02.jpg"), "{worst}");
    assert!((worst["rms_px"].as_f64().unwrap() - 1.220).abs() < 0.05, "{worst}");
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    let cal =
        mocap_engine::camera::calibration::Calibration::from_toml(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!((cal.cameras[0].width, cal.cameras[0].height), (640, 480));

    let board = |imgs: &[std::path::PathBuf], pattern: &str| {
        Command::new(env!("CARGO_BIN_EXE_mocap"))
            .args(["calibrate", "board", "--square", "0.025", "--pattern", pattern, "--images"])
            .args(imgs)
            .arg("--out")
            .arg(dir.path().join("x.toml"))
            .output()
            .unwrap()
    };
    let not_image = dir.path().join("notes.jpg");
    std::fs::write(&not_image, "these are not pixels\n").unwrap();
    let line = last_error_line(&board(std::slice::from_ref(&not_image), "9x6"));
    assert!(line.contains("notes.jpg") && line.contains("not an image"), "{line}");
    let line = last_error_line(&board(&images[..3], "10x6"));
    assert!(line.contains("found a 9x6 grid") && line.contains("expected 10x6"), "{line}");
    let line = last_error_line(&board(&[d.join("detect_blob.png")], "9x6"));
    assert!(line.contains("no checkerboard visible"), "{line}");
    let line = last_error_line(&board(&images[..3], "9by6"));
    assert!(line.contains("COLSxROWS"), "{line}");
    assert!(!dir.path().join("x.toml").exists());
}

/// `mocap calibrate dlt` recovers a known camera from 40 exact 3D-2D pairs (to 1e-6 px RMS and
/// 1e-6 relative focal length: the data is exact to 1e-12 px as written), and a bad CSV row is named by
/// its line number.
#[test]
fn calibrate_dlt_recovers_a_camera_and_names_bad_rows() {
    use mocap_engine::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};
    use nalgebra::{Point3, Vector3};
    let cam = CameraModel {
        name: "c".into(),
        width: 1280,
        height: 1024,
        intrinsics: Intrinsics { fx: 1150.0, fy: 1148.0, cx: 641.0, cy: 509.0, skew: 0.0 },
        distortion: Distortion { k1: -0.06, k2: 0.015, p1: 0.0, p2: 0.0, k3: 0.0 },
        camera_from_world: CameraFromWorld::look_at(
            &Point3::new(4.0, 1.0, 2.5),
            &Point3::new(0.0, 0.0, 0.9),
            &Vector3::z(),
        ),
    };
    let mut csv = String::from("X,Y,Z,u,v\n");
    let mut k = 0u64;
    let mut next = || {
        k = k.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (k >> 11) as f64 / (1u64 << 53) as f64
    };
    for _ in 0..40 {
        let p = Point3::new(next() * 2.0 - 1.0, next() * 2.0 - 1.0, next() * 1.8);
        let px = cam.project(&p).unwrap();
        csv.push_str(&format!("{:.15},{:.15},{:.15},{:.12},{:.12}\n", p.x, p.y, p.z, px.x, px.y));
    }
    let dir = tempfile::tempdir().unwrap();
    let (points, out) = (dir.path().join("points.csv"), dir.path().join("cam.toml"));
    std::fs::write(&points, &csv).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .args(["calibrate", "dlt", "--size", "1280x1024", "--json", "--points"])
        .arg(&points)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(r["rms_px"].as_f64().unwrap() < 1e-6, "{r}");
    let got =
        mocap_engine::camera::calibration::Calibration::from_toml(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let g = &got.cameras[0];
    assert!((g.intrinsics.fx / 1150.0 - 1.0).abs() < 1e-6 && (g.intrinsics.fy / 1148.0 - 1.0).abs() < 1e-6);
    assert!((g.center() - cam.center()).norm() < 1e-6);

    let mut lines: Vec<&str> = csv.lines().collect();
    lines[7] = "0.1,0.2,abc,100,200";
    std::fs::write(&points, lines.join("\n")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .args(["calibrate", "dlt", "--points"])
        .arg(&points)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let line = one_error_line(&o);
    assert!(line.contains("line 8") && line.contains("abc"), "{line}");
}

/// `mocap view`: a BVH as an animated GIF (every 4th frame of a 120 Hz file, real-time delay, the figure
/// in bone colour and moving), an AMC as a PNG strip of 8 frames, one C3D frame with every valid marker
/// drawn; bad views, ranges and files are one-line errors.
#[test]
fn view_draws_gif_and_png_and_refuses_bad_options() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let view =
        |args: &[&std::ffi::OsStr]| Command::new(env!("CARGO_BIN_EXE_mocap")).arg("view").args(args).output().unwrap();
    let bvh = data.join("bvh/cmu_131_01.bvh");
    let gif_path = dir.path().join("walk.gif");
    let o = view(&[bvh.as_os_str(), "--out".as_ref(), gif_path.as_os_str()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let parsed = mocap_engine::formats::bvh::read_bvh(&std::fs::read_to_string(&bvh).unwrap()).unwrap();
    let step = ((1.0 / parsed.frame_time_s) / 25.0).floor().max(1.0) as usize;
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::Indexed);
    let mut dec = opts.read_info(std::fs::File::open(&gif_path).unwrap()).unwrap();
    let (mut frames, mut first, mut moved) = (0usize, None, false);
    while let Some(f) = dec.read_next_frame().unwrap() {
        frames += 1;
        // Palette index 3 is the bone colour.
        let bone_pixels = f.buffer.iter().filter(|&&i| i == 3).count();
        assert!(bone_pixels > 100, "frame {frames}: {bone_pixels} bone pixels");
        match &first {
            None => first = Some(f.buffer.to_vec()),
            Some(b) if *b != f.buffer.to_vec() => moved = true,
            _ => {}
        }
        assert_eq!(f.delay, ((100.0 * step as f64 * parsed.frame_time_s).round() as u16).max(2));
    }
    assert_eq!(frames, parsed.frames.len().div_ceil(step));
    assert!(moved, "the figure must move");

    let amc = data.join("asf-amc/cmu_02_01.amc");
    let png = dir.path().join("strip.png");
    let o = view(&[amc.as_os_str(), "--frames".as_ref(), "0:200".as_ref(), "--out".as_ref(), png.as_os_str()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let img = image::load_from_memory(&std::fs::read(&png).unwrap()).unwrap().to_rgb8();
    assert_eq!((img.width(), img.height()), (8 * 480, 360));
    for k in 0..8 {
        let bone = (0..480)
            .flat_map(|x| (0..360).map(move |y| (k * 480 + x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0 == [40, 70, 160])
            .count();
        assert!(bone > 100, "panel {k}: {bone} bone pixels");
    }

    let c3d = data.join("c3d/sample01_Eb015pi.c3d");
    let one = dir.path().join("one.png");
    let o = view(&[
        c3d.as_os_str(),
        "--frames".as_ref(),
        "10:11".as_ref(),
        "--view".as_ref(),
        "top".as_ref(),
        "--out".as_ref(),
        one.as_os_str(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let img = image::load_from_memory(&std::fs::read(&one).unwrap()).unwrap().to_rgb8();
    let marker_px = img.pixels().filter(|p| p.0 == [200, 30, 30]).count();
    let valid = mocap_engine::formats::c3d::read_c3d(&std::fs::read(&c3d).unwrap()).unwrap().frames[10]
        .iter()
        .flatten()
        .count();
    // 5 x 5 dots; overlapping dots in the top view share pixels, so between a few and all of 25 each.
    assert!(marker_px >= 5 * valid && marker_px <= 25 * valid, "{marker_px} marker pixels for {valid} markers");

    let out = dir.path().join("x.png");
    let readme = data.join("README.md");
    for (args, expect) in [
        (vec![bvh.as_os_str(), "--view".as_ref(), "cam9".as_ref()], "not front, side, top"),
        (vec![bvh.as_os_str(), "--frames".as_ref(), "9:3".as_ref()], "A must be below B"),
        (vec![readme.as_os_str()], "cannot view"),
    ] {
        let mut a = args.clone();
        a.extend(["--out".as_ref(), out.as_os_str()]);
        let line = one_error_line(&view(&a));
        assert!(line.contains(expect), "{line}");
    }
}

/// `mocap detect`: OpenCV's blob sample with an area filter only (threshold 50, 25 px and up) gives the
/// 17 blobs of shared/data's README, as JSON lines with the contract keys; a 16-bit PGM marker written
/// here is found at its true sub-pixel centre (0.05 px: the detector's tested bound for bright markers);
/// a file that is not an image is one line naming it.
#[test]
fn detect_finds_blobs_in_8_and_16_bit_images() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let img = data.join("calib/opencv_samples_data/detect_blob.png");
    let o = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .args([
            "detect",
            "--threshold",
            "50",
            "--min-area",
            "25",
            "--max-area",
            "1000000",
            "--no-split",
            "--json",
            "--images",
        ])
        .arg(&img)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    let v: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    assert!(v["image"].as_str().unwrap().ends_with("detect_blob.png"));
    let blobs = v["blobs"].as_array().unwrap();
    assert_eq!(blobs.len(), 17);
    for key in ["x", "y", "area", "peak", "roundness"] {
        assert!(blobs[0].get(key).is_some(), "blob lacks {key}");
    }

    let dir = tempfile::tempdir().unwrap();
    let (w, h, cx, cy, sigma) = (64usize, 48usize, 30.3, 20.7, 2.0);
    let mut pgm = format!("P5\n{w} {h}\n65535\n").into_bytes();
    for y in 0..h {
        for x in 0..w {
            let r2 = (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2);
            let v = (1000.0 + 60000.0 * (-r2 / (2.0 * sigma * sigma)).exp()) as u16;
            pgm.extend_from_slice(&v.to_be_bytes());
        }
    }
    let path = dir.path().join("marker.pgm");
    std::fs::write(&path, pgm).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_mocap"))
        .args(["detect", "--threshold", "2000", "--json", "--images"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let b = &v["blobs"].as_array().unwrap()[..];
    assert_eq!(b.len(), 1, "{v}");
    let (x, y) = (b[0]["x"].as_f64().unwrap(), b[0]["y"].as_f64().unwrap());
    assert!((x - cx).abs() < 0.05 && (y - cy).abs() < 0.05, "({x}, {y})");
    assert!(b[0]["peak"].as_u64().unwrap() > 50_000, "16-bit levels are kept");

    let bad = dir.path().join("notes.png");
    std::fs::write(&bad, "not pixels").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_mocap")).args(["detect", "--images"]).arg(&bad).output().unwrap();
    assert!(one_error_line(&o).contains("not an image"));
}

/// `mocap inspect --json` on calibration files: OpenCV's left camera and aniposelib's 12-camera rig.
#[test]
fn inspect_calibration_files() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let inspect = |p: std::path::PathBuf| {
        let o = Command::new(env!("CARGO_BIN_EXE_mocap")).arg("inspect").arg(&p).arg("--json").output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let v = inspect(data.join("calib/opencv_samples_data/left_intrinsics.yml"));
    assert_eq!(v["format"], "calibration");
    assert_eq!(v["calibration_format"], "opencv-yaml");
    let cam = &v["cameras"][0];
    assert!((cam["fx"].as_f64().unwrap() - 535.915_734).abs() < 1e-6, "{cam}");
    assert_eq!((cam["width"].as_u64(), cam["height"].as_u64()), (Some(640), Some(480)));
    assert!(v.get("frames").is_some(), "the contract keys stay, as null");
    let v = inspect(data.join("calib/aniposelib_mouse-outdoor_12cam/calibration_right_4_10_2026_adjusted.toml"));
    assert_eq!(v["calibration_format"], "anipose");
    assert_eq!(v["cameras"].as_array().unwrap().len(), 12);
    assert_eq!(v["cameras"][0]["name"], "10");
}

#[test]
fn convert_between_bvh_and_asf_amc_and_refuse_what_cannot_be() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let mocap = || Command::new(env!("CARGO_BIN_EXE_mocap"));
    let dir = tempfile::tempdir().unwrap();
    // AMC -> BVH with the ASF found beside it (02.asf-style prefix: cmu_02.asf starts cmu_02_01).
    let bvh = dir.path().join("walk.bvh");
    let out = mocap().arg("convert").arg(data.join("asf-amc/cmu_02_01.amc")).arg(&bvh).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    // 343 frame blocks in the file (the data README says 342; the file numbers its frames 1..=343).
    assert!(String::from_utf8_lossy(&out.stdout).contains("343 frames"), "{}", String::from_utf8_lossy(&out.stdout));
    // The BVH's rate follows --rate.
    let slow = dir.path().join("slow.bvh");
    let out = mocap()
        .arg("convert")
        .arg(data.join("asf-amc/cmu_02_01.amc"))
        .arg(&slow)
        .args(["--rate", "60"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let text = std::fs::read_to_string(&slow).unwrap();
    let frame_time: f64 = text.lines().find_map(|l| l.strip_prefix("Frame Time:")).unwrap().trim().parse().unwrap();
    assert!((frame_time - 1.0 / 60.0).abs() < 1e-12, "60 Hz frame time, got {frame_time}");
    // BVH -> AMC writes the ASF beside it; inspect reads both.
    let amc = dir.path().join("walk_back.amc");
    let out = mocap().arg("convert").arg(data.join("bvh/cmu_131_01.bvh")).arg(&amc).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = mocap().arg("inspect").arg(&amc).arg("--json").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "amc");
    assert_eq!(v["frames"], 994);
    let out = mocap().arg("inspect").arg(amc.with_extension("asf")).arg("--json").output().unwrap();
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "asf");
    // An AMC with no skeleton beside it, a bad rate, an unsupported pair: one line each.
    let lone = dir.path().join("zzz.amc");
    std::fs::copy(data.join("asf-amc/cmu_02_01.amc"), &lone).unwrap();
    let line = one_error_line(&mocap().arg("convert").arg(&lone).arg(dir.path().join("x.bvh")).output().unwrap());
    assert!(line.contains("--asf"), "{line}");
    let line = one_error_line(
        &mocap()
            .arg("convert")
            .arg(data.join("asf-amc/cmu_02_01.amc"))
            .arg(dir.path().join("x.bvh"))
            .arg("--rate=-3")
            .output()
            .unwrap(),
    );
    assert!(line.contains("rate"), "{line}");
    let line = one_error_line(&mocap().arg("convert").arg(&bvh).arg(dir.path().join("x.trc")).output().unwrap());
    assert!(line.contains("not supported"), "{line}");
}

#[test]
fn triangulate_counts_bad_rows_and_refuses_bad_files() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let cal = data.join("calib/aniposelib_mouse-outdoor_12cam/calibration_right_4_10_2026_adjusted.toml");
    let mocap = || Command::new(env!("CARGO_BIN_EXE_mocap"));
    let dir = tempfile::tempdir().unwrap();
    let run = |csv: &str| {
        let p = dir.path().join("p2d.csv");
        std::fs::write(&p, csv).unwrap();
        mocap()
            .arg("triangulate")
            .arg("--calibration")
            .arg(&cal)
            .arg("--points2d")
            .arg(&p)
            .arg("--out")
            .arg(dir.path().join("out.csv"))
            .arg("--json")
            .output()
            .unwrap()
    };
    // A camera the calibration lacks, NaN, an empty field and pixels outside the 640x512 image: counted,
    // the run succeeds, and an empty frame gives no points.
    let out =
        run("frame,camera,u,v\n0,nope,1,2\n0,nope,3,4\n0,10,nan,5\n0,11,,5\n1,12,-10,5\n1,13,100,900\n2,10,320,256\n");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["unknown_camera_rows"]["nope"], 2);
    assert_eq!(v["invalid_rows"], 4);
    assert_eq!(v["points2d"], 7);
    assert_eq!(v["points3d"], 0);
    assert_eq!(v["unused_2d"], 1);
    let text = std::fs::read_to_string(dir.path().join("out.csv")).unwrap();
    assert_eq!(text, "frame,x,y,z,residual_px,cameras\n");
    // Bad header, bad number, bad frame, wrong field count: one line naming the line.
    for (csv, want) in [
        ("frame,cam,u,v\n", "header"),
        ("frame,camera,u,v\n0,10,1,x\n", "line 2"),
        ("frame,camera,u,v\n0,10,1,2\nzz,10,1,2\n", "line 3"),
        ("frame,camera,u,v\n0,10,1\n", "4 fields"),
        ("", "empty"),
    ] {
        let line = one_error_line(&run(csv));
        assert!(line.contains(want), "{csv:?}: {line}");
    }
    // A missing calibration.
    let line = one_error_line(
        &mocap()
            .args(["triangulate", "--calibration", "/nonexistent/cal.toml", "--points2d", "x.csv", "--out", "y.csv"])
            .output()
            .unwrap(),
    );
    assert!(line.contains("/nonexistent/cal.toml"), "{line}");
}

#[test]
#[allow(clippy::float_cmp)] // the converted points must be the Intel twin's bit for bit
fn convert_dec_and_mips_c3d_to_intel() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let mocap = || Command::new(env!("CARGO_BIN_EXE_mocap"));
    let dir = tempfile::tempdir().unwrap();
    let intel =
        mocap_engine::formats::c3d::read_c3d(&std::fs::read(data.join("c3d/sample01_Eb015pr.c3d")).unwrap()).unwrap();
    for (name, processor) in [("sample01_Eb015vr.c3d", "dec"), ("sample01_Eb015sr.c3d", "mips")] {
        let out = mocap().arg("inspect").arg(data.join("c3d").join(name)).arg("--json").output().unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["processor"], processor, "{name}");
        let converted = dir.path().join(format!("{name}.intel.c3d"));
        let out = mocap().arg("convert").arg(data.join("c3d").join(name)).arg(&converted).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let back = mocap_engine::formats::c3d::read_c3d(&std::fs::read(&converted).unwrap()).unwrap();
        assert_eq!(back.processor, mocap_engine::formats::c3d::Processor::Intel);
        // The Intel twin's points, through our writer (float points; residuals on the writer's step).
        assert_eq!(back.frames.len(), intel.frames.len());
        for (a, b) in back.frames.iter().flatten().zip(intel.frames.iter().flatten()) {
            match (a, b) {
                (Some(a), Some(b)) => assert_eq!(a.xyz, b.xyz, "{name}"),
                (None, None) => {}
                _ => panic!("{name}: validity differs"),
            }
        }
    }
}

/// `mocap solve` refuses what it cannot solve with one line that says what to do: an unknown marker
/// set (the line lists the built-in ones), a C3D whose labels are not the set's, and a walking trial
/// with no still T-pose to calibrate from (the Vicon gait file: the line points to --static).
#[test]
fn solve_refuses_bad_input_in_one_line() {
    let mocap = || Command::new(env!("CARGO_BIN_EXE_mocap"));
    let out =
        mocap().args(["solve", "/nonexistent", "--markerset", "no-such-set", "--bvh", "/tmp/x.bvh"]).output().unwrap();
    let line = last_error_line(&out);
    assert!(line.contains("no-such-set") && line.contains("mocapd-sim-41"), "{line}");
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let bvh = dir.path().join("out.bvh");
    let out = mocap()
        .arg("solve")
        .arg(data.join("c3d/sample01_Eb015pi.c3d"))
        .args(["--markerset", "mocapd-sim-41", "--bvh"])
        .arg(&bvh)
        .output()
        .unwrap();
    let line = last_error_line(&out);
    assert!(line.contains("point labels are markers of set mocapd-sim-41"), "{line}");
    let out = mocap()
        .arg("solve")
        .arg(data.join("c3d/sample00_Vicon_pyCGM2_CGM24_Walking01.c3d"))
        .args(["--markerset", "plug-in-gait-39", "--bvh"])
        .arg(&bvh)
        .output()
        .unwrap();
    let line = last_error_line(&out);
    assert!(line.contains("--static"), "{line}");
    assert!(!bvh.exists(), "nothing is written when the solve fails");
}
