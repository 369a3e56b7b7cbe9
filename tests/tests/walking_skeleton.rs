//! The walking skeleton end to end: the default simulated stage through `mocapd run --record`, the take
//! on disk, `mocap export` to C3D and CSV, checked against the simulator's truth and by ezc3d.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mocap_drivers::Payload;
use mocap_engine::formats::c3d::read_c3d;
use mocap_tests::{binary, python_script, reference_python, StallWatch};
use mocapd::take::TakeContents;
use serde_json::Value;

/// Each test runs the 8-camera default stage in real time; two at once on a 2-core machine hold camera
/// threads back past the assembly window (late samples, counted as dropped), which is not what the
/// zero-drop check below measures. They take turns.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Acceptance of issue 2, on the default stage for 10 s:
/// - `rms_error_m <= 0.001` over reconstructed points matched to truth;
/// - in every frame at least 95 % of the truth markers seen by 2+ cameras are reconstructed;
/// - `frames_dropped == 0` (queue drops plus camera frames too late for their set), on a machine
///   that did not stall during the run ([`StallWatch`]: no wake-up 15 ms late). A stall holds every
///   process back, the cameras' threads too; then at most one frame per camera for each frame period
///   the stalls span, plus one, may be late (a VM descheduled by its host did this in one of four
///   local runs);
/// - the run takes at most 1.5x real time (a real-time system: falling behind is a functional failure,
///   which is why this one timing is asserted in a test);
/// - the exported C3D opens in ezc3d with the right point count, frame count, rate and labels.
#[test]
fn default_stage_records_reconstructs_and_exports() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let tmp = tempfile::tempdir().unwrap();
    let takes = tmp.path().join("takes");
    let summary_path = tmp.path().join("summary.json");
    let t0 = Instant::now();
    let watch = StallWatch::start();
    let out = Command::new(binary("mocapd"))
        .args(["run", "--duration", "10", "--record", "--takes"])
        .arg(&takes)
        .arg("--summary-json")
        .arg(&summary_path)
        .output()
        .unwrap();
    let stalls = watch.stop();
    let wall = t0.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "mocapd run failed\nstdout:\n{stdout}\nstderr:\n{stderr}");
    println!("{stdout}");
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary_path).unwrap()).unwrap();
    for key in [
        "frames",
        "frame_rate_hz",
        "cameras",
        "markers_truth",
        "frames_dropped",
        "points_per_frame_mean",
        "rms_error_m",
        "take_dir",
    ] {
        assert!(s.get(key).is_some(), "summary lacks {key}: {s}");
    }
    assert_eq!(s["frame_rate_hz"].as_f64(), Some(120.0));
    assert_eq!(s["cameras"].as_u64(), Some(8));
    assert!(s["markers_truth"].as_u64().unwrap() >= 41);
    let frames = s["frames"].as_u64().unwrap();
    // 10 s at 120 Hz; the first and last tick may fall either side of the boundary.
    assert!((1198..=1201).contains(&frames), "frames {frames}");
    let dropped = s["frames_dropped"].as_u64().unwrap();
    if stalls.is_empty() {
        assert_eq!(dropped, 0, "frames dropped on a machine that did not stall: {s}");
    } else {
        let cameras = s["cameras"].as_u64().unwrap();
        let bound: u64 = stalls.iter().map(|d| cameras * ((d.as_secs_f64() * 120.0).ceil() as u64 + 1)).sum();
        println!("the machine stalled {} times ({stalls:?}): {dropped} frames dropped, at most {bound}", stalls.len());
        assert!(dropped <= bound, "{dropped} frames dropped, more than the stalls {stalls:?} explain: {s}");
    }
    let rms = s["rms_error_m"].as_f64().unwrap();
    assert!(rms <= 0.001, "rms_error_m {rms}");
    let min_fraction = s["reconstructed_fraction_min"].as_f64().unwrap();
    assert!(min_fraction >= 0.95, "worst frame reconstructed only {min_fraction} of markers seen by 2+ cameras");
    assert!(wall <= 15.0, "10 s run took {wall:.2} s (> 1.5x real time)");

    // The take on disk.
    let take_dir = std::path::PathBuf::from(s["take_dir"].as_str().unwrap());
    let take = TakeContents::read(&take_dir).unwrap();
    assert!(take.meta.complete);
    assert!(take.truncated.is_none(), "{:?}", take.truncated);
    assert_eq!(take.frames.len() as u64, frames);
    assert_eq!(take.meta.sim_seed, Some(1));
    assert_eq!(take.calibration.cameras.len(), 8);
    // Every sample as acquired: 8 cameras x ~1200 frames plus the 240 Hz tracker.
    let camera_samples = take.samples.iter().filter(|x| matches!(x.payload, Payload::Centroids(_))).count();
    assert!(camera_samples as u64 >= 8 * (frames - 1), "camera samples {camera_samples}");
    let poses = take.samples.iter().filter(|x| matches!(x.payload, Payload::Pose(_))).count();
    assert!((2350..=2450).contains(&poses), "tracker poses {poses} (240 Hz for 10 s)");

    // Foxglove's Python MCAP reader opens the raw stream and counts the same messages (CRCs checked).
    if let Some(py) = reference_python("mcap") {
        let out =
            Command::new(py).arg(python_script("check_take_mcap.py")).arg(take_dir.join("raw.mcap")).output().unwrap();
        assert!(out.status.success(), "python mcap failed: {}", String::from_utf8_lossy(&out.stderr));
        let m: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(m["profile"].as_str(), Some("mocapd"));
        assert_eq!(m["summary_present"].as_bool(), Some(true));
        assert_eq!(m["channels"]["/reconstruction/frames"]["messages"].as_u64(), Some(take.frames.len() as u64));
        for d in &take.meta.devices {
            let ours = take.samples.iter().filter(|x| x.device.0 == d.index).count() as u64;
            assert_eq!(m["channels"][&d.topic]["messages"].as_u64(), Some(ours), "{}", d.topic);
            assert_eq!(m["channels"][&d.topic]["encoding"].as_str(), Some("cbor"));
        }
    }

    // Export.
    let c3d = tmp.path().join("take.c3d");
    let csv = tmp.path().join("take.csv");
    let out = Command::new(binary("mocap"))
        .arg("export")
        .arg(&take_dir)
        .arg("--c3d")
        .arg(&c3d)
        .arg("--csv")
        .arg(&csv)
        .output()
        .unwrap();
    assert!(out.status.success(), "export failed: {}", String::from_utf8_lossy(&out.stderr));
    let file = read_c3d(&std::fs::read(&c3d).unwrap()).unwrap();
    assert!((file.point_rate_hz - 120.0).abs() < 1e-6);
    let first_tick = take.frames.iter().map(|f| f.tick).min().unwrap();
    let last_tick = take.frames.iter().map(|f| f.tick).max().unwrap();
    assert_eq!(file.frames.len() as u64, last_tick - first_tick + 1);
    // The C3D holds the take's points, in mm, in the right frame and column.
    let f0 = take.frames.iter().find(|f| f.tick == first_tick).unwrap();
    for p in &f0.points {
        let col = file.point_labels.iter().position(|l| l.trim() == format!("T{:04}", p.track)).unwrap();
        let got = file.frames[0][col].expect("point valid in its frame");
        for k in 0..3 {
            assert!((f64::from(got.xyz[k]) - p.position_m[k] * 1e3).abs() < 1e-3, "float32 mm");
        }
    }
    let csv_text = std::fs::read_to_string(&csv).unwrap();
    assert!(csv_text.starts_with("frame,time_s,track,label,x_m,y_m,z_m,residual_px,camera_mask,cameras\n"));
    let rows = csv_text.lines().count() - 1;
    let points: usize = take.frames.iter().map(|f| f.points.len()).sum();
    assert_eq!(rows, points);

    // ezc3d, a reader nobody here wrote.
    if let Some(py) = reference_python("ezc3d") {
        let out = Command::new(py).arg(python_script("check_c3d.py")).arg(&c3d).output().unwrap();
        assert!(out.status.success(), "ezc3d failed: {}", String::from_utf8_lossy(&out.stderr));
        let e: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(e["points"].as_u64(), Some(file.point_labels.len() as u64));
        assert_eq!(e["frames"].as_u64(), Some(file.frames.len() as u64));
        assert!((e["rate_hz"].as_f64().unwrap() - 120.0).abs() < 1e-6);
        let labels: Vec<String> =
            e["labels"].as_array().unwrap().iter().map(|l| l.as_str().unwrap().trim().to_string()).collect();
        let ours: Vec<String> = file.point_labels.iter().map(|l| l.trim().to_string()).collect();
        assert_eq!(labels, ours);
    }
}

/// `kill -9` of `mocapd run --record` 3 s after the take starts leaves a take that `mocap export`
/// reads, with at least 2.5 s of frames (the recorder flushes every 50 ms; the stage starts 0.2 s after
/// the take folder is made).
#[test]
fn kill_9_mid_take_leaves_a_readable_take() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let tmp = tempfile::tempdir().unwrap();
    let takes = tmp.path().join("takes");
    let mut child = Command::new(binary("mocapd"))
        .args(["run", "--record", "--takes"])
        .arg(&takes)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut lines = BufReader::new(stdout).lines();
    let first = lines.next().unwrap().unwrap();
    let take_dir = std::path::PathBuf::from(first.strip_prefix("recording take ").expect("first line names the take"));
    std::thread::sleep(Duration::from_secs(3));
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    let take = TakeContents::read(&take_dir).unwrap();
    assert!(!take.meta.complete);
    assert!(take.truncated.is_some());
    let c3d = tmp.path().join("killed.c3d");
    let out = Command::new(binary("mocap")).arg("export").arg(&take_dir).arg("--c3d").arg(&c3d).output().unwrap();
    assert!(out.status.success(), "export of a killed take failed: {}", String::from_utf8_lossy(&out.stderr));
    let file = read_c3d(&std::fs::read(&c3d).unwrap()).unwrap();
    let seconds = file.frames.len() as f64 / f64::from(file.point_rate_hz);
    assert!(seconds >= 2.5, "only {seconds:.2} s of frames survived");
}
