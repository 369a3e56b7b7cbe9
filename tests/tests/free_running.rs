//! Cameras without genlock (issue 4 item 7), against the simulator's truth.
//!
//! - Engine/sim level (no real time): the default 8-camera walk reconstructed from genlocked
//!   cameras, from free-running cameras (offsets up to one frame, drift up to 100 ppm, 50 us stamp
//!   jitter) resampled to a common clock, and from the same free-running frames taken at the nearest
//!   frame without interpolation. 3D RMS against truth at each set's time.
//! - Stamps that lie (each camera's late by an unknown constant up to a frame): the offsets are
//!   estimated from the images (epipolar residual of the 2D trajectories; a flash) and, corrected,
//!   the walk reconstructs within 10 % of the genlocked RMS.
//! - The daemon in free-running mode (`[stage] sync = "timestamps"`), a few seconds in real time,
//!   reconstructs within bounds; a camera configured off its rate is warned about.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use mocap_engine::reconstruct::resample::{resample_camera, CameraFrame2D, Interpolation, ResampleParams};
use mocap_engine::reconstruct::sync::{
    estimate_offsets_epipolar, estimate_offsets_flash, EpipolarSyncParams, FlashFrame, FlashParams,
};
use mocap_engine::reconstruct::{ReconstructionParams, Reconstructor};
use mocap_sim::{Stage, StageConfig};
use nalgebra::{Point2, Point3};

/// The daemon runs take turns (two real-time stages at once on 2 cores starve each other).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// A reconstructed point further than this from every truth marker is no match (as the daemon's
/// evaluator: markers are >= 50 mm apart, errors ~1 mm).
const MATCH_M: f64 = 0.02;

/// Walk from 1 s to 6 s of stage time: 600 sets at 120 Hz.
const FIRST_SET: u64 = 120;
const SETS: u64 = 600;

#[derive(Debug, Default, Clone, Copy)]
struct Score {
    sum_sq: f64,
    matched: u64,
    points: u64,
}

impl Score {
    fn rms_mm(&self) -> f64 {
        (self.sum_sq / self.matched.max(1) as f64).sqrt() * 1e3
    }
    /// Add one frame: greedy one-to-one matching, closest pairs first.
    fn add(&mut self, truth: &[Point3<f64>], points: &[Point3<f64>]) {
        let mut pairs = Vec::new();
        for (ti, t) in truth.iter().enumerate() {
            for (pi, p) in points.iter().enumerate() {
                let d = (p - t).norm();
                if d <= MATCH_M {
                    pairs.push((d, ti, pi));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (mut tu, mut pu) = (vec![false; truth.len()], vec![false; points.len()]);
        for (d, ti, pi) in pairs {
            if tu[ti] || pu[pi] {
                continue;
            }
            tu[ti] = true;
            pu[pi] = true;
            self.sum_sq += d * d;
            self.matched += 1;
        }
        self.points += points.len() as u64;
    }
}

fn config(free: bool) -> StageConfig {
    StageConfig { free_running: free, camera_drift_ppm: 100.0, camera_jitter_us: 50.0, ..StageConfig::default() }
}

/// Every free-running camera's frames over the window (plus a few on each side), stamped with the
/// mid-exposure time plus the stamp latency and jitter, as the simulated driver stamps them.
fn free_frames(stage: &Stage) -> Vec<Vec<CameraFrame2D>> {
    free_frames_with_areas(stage).into_iter().map(|c| c.into_iter().map(|(f, _)| f).collect()).collect()
}

/// As [`free_frames`], with each frame's largest blob area.
fn free_frames_with_areas(stage: &Stage) -> Vec<Vec<(CameraFrame2D, f64)>> {
    let cfg = stage.config();
    let (t0, t1) = (stage.tick_time_s(FIRST_SET) - 0.1, stage.tick_time_s(FIRST_SET + SETS) + 0.1);
    (0..cfg.cameras as usize)
        .map(|cam| {
            let clock = stage.camera_clock(cam).unwrap();
            let k0 = clock.frame_at_or_before(t0).unwrap();
            let k1 = clock.frame_at_or_before(t1).unwrap();
            (k0..=k1)
                .filter_map(|k| {
                    let f = stage.render_free(cam, k);
                    let largest = f.centroids.iter().map(|c| f64::from(c.area)).fold(0.0, f64::max);
                    (!f.dropped).then(|| {
                        let frame = CameraFrame2D {
                            seq: k,
                            time_s: clock.frame_time_s(k)
                                + clock.stamp_latency_s
                                + mocap_sim::camera::timestamp_jitter_s(cfg, cam, k),
                            points: f.centroids.iter().map(|c| Point2::new(c.x, c.y)).collect(),
                        };
                        (frame, largest)
                    })
                })
                .collect()
        })
        .collect()
}

fn reconstruct_genlocked(stage: &Stage) -> Score {
    let mut recon = Reconstructor::new(stage.cameras().to_vec(), ReconstructionParams::default());
    let mut score = Score::default();
    for n in FIRST_SET..FIRST_SET + SETS {
        let pts: Vec<Vec<Point2<f64>>> = (0..stage.cameras().len())
            .map(|c| stage.render(c, n).centroids.iter().map(|p| Point2::new(p.x, p.y)).collect())
            .collect();
        let (points, _) = recon.reconstruct(&pts);
        let pos: Vec<Point3<f64>> = points.iter().map(|p| p.position).collect();
        score.add(&stage.truth(n).markers, &pos);
    }
    score
}

fn reconstruct_free(stage: &Stage, frames: &[Vec<CameraFrame2D>], interpolation: Interpolation) -> Score {
    let times: Vec<f64> = (FIRST_SET..FIRST_SET + SETS).map(|n| stage.tick_time_s(n)).collect();
    let params = ResampleParams { interpolation, ..ResampleParams::default() };
    let per_camera: Vec<_> = frames.iter().map(|f| resample_camera(f, &times, params)).collect();
    let mut recon = Reconstructor::new(stage.cameras().to_vec(), ReconstructionParams::default());
    let mut score = Score::default();
    for (i, &t) in times.iter().enumerate() {
        let pts: Vec<Vec<Point2<f64>>> =
            per_camera.iter().map(|c| c[i].as_ref().map(|r| r.points.clone()).unwrap_or_default()).collect();
        let (points, _) = recon.reconstruct(&pts);
        let pos: Vec<Point3<f64>> = points.iter().map(|p| p.position).collect();
        score.add(&stage.markers_at_time(t), &pos);
    }
    score
}

/// Acceptance: free-running cameras resampled to the set's time reconstruct within 10 % of the
/// genlocked RMS; taking the nearest frame instead is clearly worse (the margin asserted is the
/// measured one with room: see the printout).
#[test]
fn free_running_with_interpolation_matches_genlock() {
    let genlocked = Stage::new(config(false)).unwrap();
    let free = Stage::new(config(true)).unwrap();
    for c in 0..8 {
        let clk = free.camera_clock(c).unwrap();
        println!("cam{c}: offset {:.3} frames, drift {:+.1} ppm", clk.offset_s * 120.0, clk.drift_ppm);
    }
    let frames = free_frames(&free);
    let g = reconstruct_genlocked(&genlocked);
    let q = reconstruct_free(&free, &frames, Interpolation::Quadratic);
    let l = reconstruct_free(&free, &frames, Interpolation::Linear);
    let n = reconstruct_free(&free, &frames, Interpolation::Nearest);
    for (name, s) in [("genlocked", g), ("free, quadratic", q), ("free, linear", l), ("free, nearest frame", n)] {
        println!(
            "{name:>20}: RMS {:.3} mm over {} matched points ({:.1} per set, {:.1} points per set)",
            s.rms_mm(),
            s.matched,
            s.matched as f64 / SETS as f64,
            s.points as f64 / SETS as f64
        );
    }
    assert!(q.rms_mm() <= 1.10 * g.rms_mm(), "quadratic {:.3} mm vs genlocked {:.3} mm", q.rms_mm(), g.rms_mm());
    assert!(
        q.matched as f64 >= 0.98 * g.matched as f64,
        "quadratic reconstructs {} vs genlocked {}",
        q.matched,
        g.matched
    );
    assert!(n.rms_mm() >= 2.0 * g.rms_mm(), "nearest {:.3} mm vs genlocked {:.3} mm", n.rms_mm(), g.rms_mm());
}

/// Stamps that lie: every camera but the reference (camera 0) stamps late by its own constant,
/// uniform in [0, one frame) (`camera-stamp-latency-max-s`), on top of exposure offsets up to a
/// frame, 100 ppm drift and 50 us jitter.
fn lying_config() -> StageConfig {
    let mut c = config(true);
    c.camera_stamp_latency_max_s = 1.0 / 120.0;
    c.camera_clocks.push(mocap_sim::config::CameraClockConfig {
        camera: 0,
        offset_s: None,
        drift_ppm: None,
        stamp_latency_s: Some(0.0),
    });
    c
}

/// Shift each camera's stamps back by its offset.
fn corrected(frames: &[Vec<CameraFrame2D>], offsets_s: &[f64]) -> Vec<Vec<CameraFrame2D>> {
    frames
        .iter()
        .zip(offsets_s)
        .map(|(f, d)| f.iter().map(|x| CameraFrame2D { time_s: x.time_s - d, ..x.clone() }).collect())
        .collect()
}

/// Offsets estimated from the epipolar residual of the 2D trajectories, over the first 2 s of the
/// window (the daemon's default `window-s`), with the stage's calibration: each camera's latency
/// relative to camera 0 recovered within 0.2 ms (0.024 frame), and the walk reconstructed from the
/// corrected stamps within 10 % of the genlocked RMS (while the lying stamps, uncorrected, are
/// clearly worse).
///
/// Why 0.2 ms: an offset error `e` moves a marker's resampled image by `v e`; 1 mm at 4 m is 0.29 px
/// in these cameras (f = 1150 px), so the walk's fastest markers (a swinging foot, ~4 m/s) move by
/// 0.23 px at most and the mean marker (~1.2 m/s) by 0.07 px, which adds about 3 % in quadrature to
/// the 0.3 px noise: inside the 10 % RMS budget, which is asserted on its own. Measured (seed 1):
/// worst 117 us (0.014 frame), 3D RMS in the printout.
#[test]
fn offsets_are_estimated_from_the_epipolar_residual() {
    let genlocked = Stage::new(config(false)).unwrap();
    let free = Stage::new(lying_config()).unwrap();
    let frames = free_frames(&free);
    let window: Vec<Vec<CameraFrame2D>> =
        frames.iter().map(|f| f.iter().filter(|x| x.time_s < f[0].time_s + 2.0).cloned().collect()).collect();
    let started = std::time::Instant::now();
    let est = estimate_offsets_epipolar(free.cameras(), &window, 120.0, &EpipolarSyncParams::default()).unwrap();
    println!("estimate over {} frames per camera took {:.2} s", window[0].len(), started.elapsed().as_secs_f64());
    let mut worst = 0.0f64;
    let mut offsets = Vec::new();
    for (c, o) in est.offsets.iter().enumerate() {
        let clk = free.camera_clock(c).unwrap();
        let truth = clk.stamp_latency_s - free.camera_clock(0).unwrap().stamp_latency_s;
        println!(
            "cam{c}: exposure offset {:.3} frames; stamp latency {:+.3} ms, estimated {:+.3} ms ({} pairs, spread {:.3} ms)",
            clk.offset_s * 120.0,
            truth * 1e3,
            o.offset_s * 1e3,
            o.support,
            o.spread_s * 1e3
        );
        worst = worst.max((o.offset_s - truth).abs());
        offsets.push(o.offset_s);
    }
    println!("worst offset error {:.1} us ({:.4} frame)", worst * 1e6, worst * 120.0);
    let g = reconstruct_genlocked(&genlocked);
    let fixed = reconstruct_free(&free, &corrected(&frames, &offsets), Interpolation::Quadratic);
    let lying = reconstruct_free(&free, &frames, Interpolation::Quadratic);
    for (name, s) in [("genlocked", g), ("estimated offsets", fixed), ("stamps as they are", lying)] {
        println!("{name:>20}: RMS {:.3} mm over {} matched points", s.rms_mm(), s.matched);
    }
    assert!(worst <= 2e-4, "{worst}");
    assert!(fixed.rms_mm() <= 1.10 * g.rms_mm(), "{:.3} mm vs genlocked {:.3} mm", fixed.rms_mm(), g.rms_mm());
    assert!(fixed.matched as f64 >= 0.98 * g.matched as f64, "{} vs {}", fixed.matched, g.matched);
    assert!(lying.rms_mm() >= 1.5 * g.rms_mm(), "the lying stamps must matter: {:.3} mm", lying.rms_mm());
}

/// Offsets from five flashes (`flash-at-s`, 50 ms each) seen by every camera with its 1 ms exposure
/// at 120 Hz: an onset inside no exposure is known only within the 7.3 ms dark gap between two
/// exposures, so each flash bounds the offset to an interval up to two gaps wide, and flashes at
/// other phases of the frame clock narrow it: the offset is asserted within half a frame (4.2 ms:
/// the resolution of "to a frame") and the truth inside the reported interval (half-width
/// `spread_s`) give or take 0.2 ms for the 50 us stamp jitter of the frames that bound it.
#[test]
fn offsets_are_estimated_from_a_flash() {
    let mut cfg = lying_config();
    cfg.flash_at_s = vec![1.5013, 2.3071, 3.1007, 3.9042, 4.7029];
    let free = Stage::new(cfg).unwrap();
    let frames: Vec<Vec<FlashFrame>> = free_frames_with_areas(&free)
        .into_iter()
        .map(|c| c.into_iter().map(|(f, a)| FlashFrame { seq: f.seq, time_s: f.time_s, largest_area_px: a }).collect())
        .collect();
    let est = estimate_offsets_flash(&frames, 120.0, &FlashParams::default()).unwrap();
    let mut worst = 0.0f64;
    for (c, o) in est.iter().enumerate() {
        let truth = free.camera_clock(c).unwrap().stamp_latency_s;
        let err = o.offset_s - truth;
        println!(
            "cam{c}: latency {:+.3} ms, flash estimate {:+.3} ms +- {:.3} ms ({} flashes)",
            truth * 1e3,
            o.offset_s * 1e3,
            o.spread_s * 1e3,
            o.support
        );
        assert_eq!(o.support, 5, "cam{c}");
        assert!(err.abs() <= o.spread_s + 2e-4, "cam{c}: truth outside the interval: {err}");
        worst = worst.max(err.abs());
    }
    println!("worst flash offset error {:.3} ms", worst * 1e3);
    assert!(worst <= 0.5 / 120.0, "{worst}");
}

fn run_daemon(extra_sim: &str, seconds: &str) -> (serde_json::Value, String) {
    run_daemon_sync("timestamps", extra_sim, seconds)
}

fn run_daemon_sync(sync: &str, extra_sim: &str, seconds: &str) -> (serde_json::Value, String) {
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("c.toml");
    let text = format!(
        "[stage]\nkind = \"sim\"\nsync = \"{sync}\"\n\n[sim]\nseed = 1\nfree-running = true\n\
         camera-drift-ppm = 100.0\ncamera-jitter-us = 50.0\n{extra_sim}\n[sim.tracker]\nenabled = false\n"
    );
    std::fs::write(&config, text).unwrap();
    let summary = tmp.path().join("s.json");
    let out = std::process::Command::new(mocap_tests::binary("mocapd"))
        .args(["run", "--duration", seconds, "--config"])
        .arg(&config)
        .arg("--summary-json")
        .arg(&summary)
        .arg("--takes")
        .arg(tmp.path().join("takes"))
        // The estimate's figures are logged at info.
        .env("MOCAPD_LOG", if sync == "estimate" { "info" } else { "warn" })
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{stderr}");
    (serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap(), stderr)
}

/// The daemon with free-running simulated cameras for 4 s: frame sets at the stage rate, markers
/// reconstructed within 1.5 mm RMS (genlocked runs give ~0.5 mm; the bound leaves room for a loaded
/// machine, where late samples cost sets, not accuracy), at least 90 % of the reconstructable markers,
/// no rate warning.
#[test]
fn daemon_reconstructs_free_running_cameras() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let (s, _) = run_daemon("", "4");
    println!("{}", serde_json::to_string_pretty(&s["core"]).unwrap());
    println!("rms {} m, fraction {}", s["rms_error_m"], s["reconstructed_fraction_mean"]);
    let frames = s["frames"].as_u64().unwrap();
    assert!(frames >= 300, "{frames} sets in 4 s at 120 Hz");
    assert!(s["rms_error_m"].as_f64().unwrap() <= 0.0015, "{}", s["rms_error_m"]);
    assert!(s["reconstructed_fraction_mean"].as_f64().unwrap() >= 0.9, "{}", s["reconstructed_fraction_mean"]);
    assert_eq!(s["core"]["rate_warnings"].as_u64().unwrap(), 0);
    assert_eq!(s["core"]["unassignable_samples"].as_u64().unwrap(), 0);
}

/// A camera running 3 % fast (drift 30 000 ppm) in a 1 % band: warned about and counted; the others
/// not.
#[test]
fn a_camera_off_its_rate_is_warned_about() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let (s, stderr) = run_daemon("[[sim.camera-clocks]]\ncamera = 2\ndrift-ppm = 30000.0\n", "3");
    assert_eq!(s["core"]["rate_warnings"].as_u64().unwrap(), 1, "{}", s["core"]);
    assert!(stderr.contains("outside its configured band"), "{stderr}");
}

/// The sim keys of [`lying_config`], as the daemon's TOML.
const LYING_SIM: &str = "camera-stamp-latency-max-s = 0.008333333333333333\n\
                         [[sim.camera-clocks]]\ncamera = 0\nstamp-latency-s = 0.0\n";

/// The daemon with `sync = "estimate"` and stamps that lie by up to a frame, 6 s: one estimate over
/// the first 2 s (the default window), each camera's offset within 0.2 ms of its latency (the
/// tolerance of [`offsets_are_estimated_from_the_epipolar_residual`]), the kept frames assembled
/// too (at least 80 % of the 720 sets of 6 s: the others are lost to a loaded machine, as in the
/// timestamps runs), and the run's RMS within the 1.5 mm of the timestamps run with true stamps,
/// while the same lying stamps under `sync = "timestamps"` are clearly worse.
#[test]
fn daemon_estimates_offsets_the_stamps_do_not_show() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let truth = Stage::new(lying_config()).unwrap();
    let (s, stderr) = run_daemon_sync("estimate", LYING_SIM, "6");
    println!("{}", serde_json::to_string_pretty(&s["free_run"]).unwrap());
    let fr = &s["free_run"];
    assert_eq!(fr["estimates"].as_u64().unwrap(), 1, "{fr}");
    assert_eq!(fr["estimate_failures"].as_u64().unwrap(), 0, "{fr}");
    assert!(stderr.contains("camera time offset estimated"), "{stderr}");
    let cams = fr["cameras"].as_array().unwrap();
    assert_eq!(cams.len(), 8);
    let mut worst = 0.0f64;
    for (c, cam) in cams.iter().enumerate() {
        let want = truth.camera_clock(c).unwrap().stamp_latency_s;
        let got = cam["offset"]["offset_s"].as_f64().unwrap();
        println!("cam{c}: latency {:+.3} ms, daemon estimate {:+.3} ms", want * 1e3, got * 1e3);
        worst = worst.max((got - want).abs());
        assert!((cam["measured_hz"].as_f64().unwrap() - 120.0).abs() < 0.1, "{cam}");
    }
    println!("worst {:.1} us; rms {} m; {} sets", worst * 1e6, s["rms_error_m"], s["frames"]);
    assert!(worst <= 2e-4, "{worst}");
    assert!(s["frames"].as_u64().unwrap() >= 576, "{} sets in 6 s at 120 Hz", s["frames"]);
    let rms = s["rms_error_m"].as_f64().unwrap();
    assert!(rms <= 0.0015, "{rms}");
    assert!(s["reconstructed_fraction_mean"].as_f64().unwrap() >= 0.9, "{}", s["reconstructed_fraction_mean"]);
    let (lying, _) = run_daemon_sync("timestamps", LYING_SIM, "3");
    let lying_rms = lying["rms_error_m"].as_f64().unwrap();
    println!("the same stamps without the estimate: rms {lying_rms} m");
    assert!(lying_rms >= 2.0 * rms, "{lying_rms} vs {rms}");
}
