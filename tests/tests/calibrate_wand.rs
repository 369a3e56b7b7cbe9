//! Issue 3's stage acceptance: a simulated wand take (8 cameras, ~2000 frames, 0.3 px noise) and an
//! L-frame take recorded by the real daemon, calibrated by `mocap calibrate wand` from nominal lenses,
//! compared with the simulator's true cameras; then the daemon runs the walking performer on the new
//! calibration file.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use mocap_engine::camera::calibration::Calibration;
use mocap_tests::{binary, record_take};
use nalgebra::{Matrix3, Vector3};
use serde_json::Value;

const STAGE: &str = "[stage]\nkind = \"sim\"\n\n[sim]\nseed = 7\nrate-hz = 240.0\nnoise-px = 0.3\n";

fn record(dir: &Path, name: &str, scenario: &str, seconds: &str) -> PathBuf {
    let config = format!("{STAGE}scenario = \"{scenario}\"\n\n[sim.tracker]\nenabled = false\n");
    record_take(dir, name, &config, seconds)
}

fn truth() -> Calibration {
    let cfg: mocap_sim::StageConfig = toml::from_str("seed = 7\nrate-hz = 240.0\nnoise-px = 0.3\n").unwrap();
    mocap_sim::Stage::new(cfg).unwrap().calibration()
}

/// Tolerances are the issue's: camera centres within 1 mm of truth, orientations within 0.05 deg, focal
/// lengths within 0.1 %; the floor (the calibrated world's z = 0 plane against the true one, from the
/// rigid fit of the calibrated camera centres onto the true ones) within 1 mm and 0.05 deg.
#[test]
fn wand_and_lframe_calibrate_the_stage_to_truth() {
    let tmp = tempfile::tempdir().unwrap();
    // 8.4 s at 240 Hz = 2016 wand frames.
    let wand = record(tmp.path(), "wand", "wand", "8.4");
    let lframe = record(tmp.path(), "lframe", "lframe", "1");
    let out_toml = tmp.path().join("stage.toml");
    let report = tmp.path().join("report");
    let out = Command::new(binary("mocap"))
        .args(["calibrate", "wand"])
        .arg(&wand)
        .args(["--wand-length", "0.5", "--focal-px", "1150", "--json", "--lframe"])
        .arg(&lframe)
        .arg("--out")
        .arg(&out_toml)
        .arg("--report")
        .arg(&report)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "mocap calibrate wand failed:\n{stderr}");
    assert!(stderr.contains("bundle adjustment pass 1/"), "progress is shown: {stderr}");
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{}", serde_json::to_string_pretty(&r).unwrap());
    assert_eq!(r["cameras"].as_array().unwrap().len(), 8);
    assert!(r["wand"]["frames_used"].as_u64().unwrap() >= 1900, "{}", r["wand"]);
    // 0.3 px radial RMS noise; the residual of a fitted model is a little below it.
    let rms = r["rms_px"].as_f64().unwrap();
    assert!(rms > 0.2 && rms < 0.35, "rms {rms}");
    for c in r["cameras"].as_array().unwrap() {
        for key in ["image_error_px", "world_error_mm", "observations_used", "observations_rejected", "coverage"] {
            assert!(c.get(key).is_some(), "camera report lacks {key}");
        }
    }
    assert!(r["warnings"].as_array().unwrap().is_empty(), "{}", r["warnings"]);
    let png = std::fs::read(report.join("report.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    assert!(report.join("report.json").exists());

    let got = Calibration::from_toml(&std::fs::read_to_string(&out_toml).unwrap()).unwrap();
    let want = truth();
    assert_eq!(got.cameras.len(), want.cameras.len());
    let (mut worst_c, mut worst_r, mut worst_f) = (0.0f64, 0.0f64, 0.0f64);
    for (g, w) in got.cameras.iter().zip(&want.cameras) {
        assert_eq!(g.name, w.name);
        let dc = (g.center() - w.center()).norm();
        let dr = (g.camera_from_world.0.rotation.inverse() * w.camera_from_world.0.rotation).angle().to_degrees();
        let df = (g.intrinsics.fx / w.intrinsics.fx - 1.0).abs().max((g.intrinsics.fy / w.intrinsics.fy - 1.0).abs());
        println!("{}: centre {:.3} mm, orientation {:.4} deg, focal {:.4} %", g.name, dc * 1e3, dr, df * 100.0);
        worst_c = worst_c.max(dc);
        worst_r = worst_r.max(dr);
        worst_f = worst_f.max(df);
    }
    assert!(worst_c < 1e-3, "camera centre off by {:.3} mm", worst_c * 1e3);
    assert!(worst_r < 0.05, "camera orientation off by {worst_r:.4} deg");
    assert!(worst_f < 1e-3, "focal length off by {:.4} %", worst_f * 100.0);

    // The floor: rigid fit (Kabsch) of calibrated centres onto true ones.
    let p: Vec<Vector3<f64>> = got.cameras.iter().map(|c| c.center().coords).collect();
    let q: Vec<Vector3<f64>> = want.cameras.iter().map(|c| c.center().coords).collect();
    let (pc, qc) = (p.iter().sum::<Vector3<f64>>() / 8.0, q.iter().sum::<Vector3<f64>>() / 8.0);
    let h: Matrix3<f64> = p.iter().zip(&q).map(|(a, b)| (a - pc) * (b - qc).transpose()).sum();
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    d[(2, 2)] = (vt.transpose() * u.transpose()).determinant().signum();
    let rot = vt.transpose() * d * u.transpose(); // true = rot * calibrated + t
    let t = qc - rot * pc;
    let tilt = (rot * Vector3::z()).angle(&Vector3::z()).to_degrees();
    let height = t.z.abs(); // where the calibrated origin lands above or below the true floor
    println!("floor: tilt {tilt:.4} deg, origin height {:.3} mm, origin offset {:.3} mm", height * 1e3, t.norm() * 1e3);
    assert!(tilt < 0.05, "floor tilted by {tilt:.4} deg");
    assert!(height < 1e-3 && t.norm() < 1e-3, "origin off by {:.3} mm", t.norm() * 1e3);

    // --floor instead of --lframe: the L-frame's four markers as plain floor markers set the floor
    // (tilt and height, same tolerances); the origin and heading are arbitrary, so only the plane is
    // compared: every true camera's height above the floor is kept within 1 mm.
    let plane_toml = tmp.path().join("plane.toml");
    let out = Command::new(binary("mocap"))
        .args(["calibrate", "wand"])
        .arg(&wand)
        .args(["--wand-length", "0.5", "--focal-px", "1150", "--json", "--floor"])
        .arg(&lframe)
        .arg("--out")
        .arg(&plane_toml)
        .arg("--report")
        .arg(tmp.path().join("report-plane"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["floor_plane"]["markers"].as_u64(), Some(4), "{}", r["floor_plane"]);
    let plane = Calibration::from_toml(&std::fs::read_to_string(&plane_toml).unwrap()).unwrap();
    for (g, w) in plane.cameras.iter().zip(&want.cameras) {
        let dz = (g.center().z - w.center().z).abs();
        assert!(dz < 1e-3, "{}: height above the floor off by {:.3} mm", g.name, dz * 1e3);
        let tilt = (g.camera_from_world.0.rotation.inverse() * Vector3::z()).z.acos().to_degrees()
            - (w.camera_from_world.0.rotation.inverse() * Vector3::z()).z.acos().to_degrees();
        assert!(tilt.abs() < 0.05, "{}: optical axis elevation off by {tilt:.4} deg", g.name);
    }

    // The daemon loads the stage file: the walking performer reconstructs as well as with the truth
    // (0.8 mm RMS with the true cameras; 1.2 mm allows the calibration's sub-millimetre errors).
    let config = tmp.path().join("walk.toml");
    std::fs::write(&config, "[stage]\nkind = \"sim\"\ncalibration = \"stage.toml\"\n\n[sim]\nseed = 7\n").unwrap();
    let summary = tmp.path().join("summary.json");
    let out = Command::new(binary("mocapd"))
        .args(["run", "--duration", "2", "--config"])
        .arg(&config)
        .arg("--summary-json")
        .arg(&summary)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s: Value = serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    let rms = s["rms_error_m"].as_f64().unwrap();
    println!("walking performer on the wand calibration: {:.3} mm RMS", rms * 1e3);
    assert!(rms < 1.2e-3, "rms {rms}");
}

/// Takes that cannot calibrate are refused with the camera named and nothing written: one in which no
/// camera saw a wand (the walking performer), and an L-frame take given as the wand take (its long arm
/// looks like a wand, but never moves).
#[test]
fn takes_without_a_waved_wand_are_refused_with_the_camera_named() {
    let tmp = tempfile::tempdir().unwrap();
    let walk = record(tmp.path(), "walk", "walk", "1");
    let lframe = record(tmp.path(), "lframe", "lframe", "1");
    for (take, expect) in [(walk, "never saw the wand"), (lframe, "never moved")] {
        let out = Command::new(binary("mocap"))
            .args(["calibrate", "wand"])
            .arg(&take)
            .args(["--wand-length", "0.5", "--out"])
            .arg(tmp.path().join("s.toml"))
            .arg("--report")
            .arg(tmp.path().join("r"))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{stderr}");
        assert!(stderr.contains(expect) && stderr.contains("cam0"), "{stderr}");
        assert!(!tmp.path().join("s.toml").exists(), "no calibration is written");
    }
}
