#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `mocap triangulate` on the real 12-camera aniposelib calibration in the shared data, with 2D points
//! that OpenCV's own `projectPoints` made from known 3D points (tests/python/project_points.py: its
//! rvec/tvec and distortion conventions, not ours). The rows of each frame are unlabelled and shuffled,
//! so correspondence is tested as well as triangulation.
//!
//! Runs `$MOCAPD_PYTHON` (needs numpy and opencv-python-headless); without them the test says why and
//! passes, except under `CI=true`, where it fails.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::process::Command;

use mocap_engine::calib::anipose::parse_calibration_toml;
use mocap_engine::formats::require_reference_data;
use mocap_tests::{binary, python_script, reference_python};
use nalgebra::{Point3, Vector3};
use rand::{Rng, SeedableRng};
use serde_json::Value;

/// Frames in the synthetic take, and markers per frame.
const FRAMES: usize = 300;
const MARKERS: usize = 12;
/// Markers lie within this fraction of the median camera distance of the volume centre: far enough
/// out that many are seen by only two or three cameras.
const RADIUS_OF_MEDIAN_DISTANCE: f64 = 0.8;

struct Outcome {
    /// Truth points seen by 2+ cameras.
    expected: usize,
    /// Of those, the ones with an output point within `tolerance`.
    recovered: usize,
    /// Output points farther than `tolerance` from every truth point of their frame.
    ghosts: usize,
    /// RMS error of the recovered points, world units (metres).
    rms: f64,
    /// Largest error of the recovered points.
    worst: f64,
    /// Output rows.
    rows: usize,
}

fn run(noise_px: f64, tolerance: f64, seed: u64) -> Option<Outcome> {
    let data = require_reference_data()?;
    let python = reference_python("cv2")?;
    let cal_path = data.join("calib/aniposelib_mouse-outdoor_12cam/calibration_right_4_10_2026_adjusted.toml");
    let cal = parse_calibration_toml(&std::fs::read_to_string(&cal_path).unwrap()).unwrap();
    // The volume the cameras look at: the point nearest every optical axis; markers within
    // RADIUS_OF_MEDIAN_DISTANCE of the median camera distance of it.
    let centre = mocapd::triangulate::stage_centre(&cal.cameras).unwrap();
    let mut dists: Vec<f64> = cal.cameras.iter().map(|c| (c.center() - centre).norm()).collect();
    dists.sort_by(f64::total_cmp);
    let radius = dists[dists.len() / 2] * RADIUS_OF_MEDIAN_DISTANCE;
    println!("rig: median camera distance {:.3} m, markers within {radius:.3} m", dists[dists.len() / 2]);
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let mut truth: HashMap<(usize, usize), Point3<f64>> = HashMap::new();
    let mut csv = String::from("frame,point,x,y,z\n");
    for f in 0..FRAMES {
        for p in 0..MARKERS {
            let v = loop {
                let v = Vector3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0));
                if v.norm() <= 1.0 {
                    break v;
                }
            };
            let x = centre + v * radius;
            truth.insert((f, p), x);
            writeln!(csv, "{f},{p},{},{},{}", x.x, x.y, x.z).unwrap();
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let p3 = dir.path().join("points3d.csv");
    let p2 = dir.path().join("points2d.csv");
    let out = dir.path().join("out.csv");
    std::fs::write(&p3, csv).unwrap();
    let proj = Command::new(&python)
        .arg(python_script("project_points.py"))
        .arg(&cal_path)
        .arg(&p3)
        .arg(&p2)
        .arg(seed.to_string())
        .arg(noise_px.to_string())
        .output()
        .unwrap();
    assert!(proj.status.success(), "project_points.py: {}", String::from_utf8_lossy(&proj.stderr));
    let seen: Value = serde_json::from_slice(&proj.stdout).unwrap();
    let seen = seen["seen"].as_object().unwrap();
    let tri = Command::new(binary("mocap"))
        .args(["triangulate", "--calibration"])
        .arg(&cal_path)
        .arg("--points2d")
        .arg(&p2)
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .output()
        .unwrap();
    assert!(tri.status.success(), "mocap triangulate: {}", String::from_utf8_lossy(&tri.stderr));
    let report: Value = serde_json::from_slice(&tri.stdout).unwrap();
    println!("report: {report}");
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("frame,x,y,z,residual_px,cameras"));
    let mut by_frame: HashMap<usize, Vec<Point3<f64>>> = HashMap::new();
    let mut rows = 0;
    for l in lines {
        let v: Vec<&str> = l.split(',').collect();
        assert_eq!(v.len(), 6, "{l}");
        let p = Point3::new(v[1].parse().unwrap(), v[2].parse().unwrap(), v[3].parse().unwrap());
        let cams: usize = v[5].parse().unwrap();
        assert!(cams >= 2);
        by_frame.entry(v[0].parse().unwrap()).or_default().push(p);
        rows += 1;
    }
    let (mut expected, mut recovered, mut ghosts, mut sq, mut worst) = (0, 0, 0, 0.0, 0.0f64);
    for f in 0..FRAMES {
        let outs = by_frame.get(&f).cloned().unwrap_or_default();
        for p in 0..MARKERS {
            if seen.get(&format!("{f}:{p}")).and_then(Value::as_u64).unwrap_or(0) < 2 {
                continue;
            }
            expected += 1;
            let t = truth[&(f, p)];
            let d = outs.iter().map(|o| (o - t).norm()).fold(f64::INFINITY, f64::min);
            if d <= tolerance {
                recovered += 1;
                sq += d * d;
                worst = worst.max(d);
            }
        }
        for o in &outs {
            let d = (0..MARKERS).map(|p| (o - truth[&(f, p)]).norm()).fold(f64::INFINITY, f64::min);
            if d > tolerance {
                ghosts += 1;
            }
        }
    }
    let rms = (sq / recovered.max(1) as f64).sqrt();
    Some(Outcome { expected, recovered, ghosts, rms, worst, rows })
}

#[test]
fn exact_opencv_projections_are_recovered() {
    // Exact projections: the points come back to numerical precision. 1e-6 m (1 micrometre) bounds
    // OpenCV's double-precision projection plus our Newton undistortion (1e-12 normalised) and
    // Gauss-Newton, in a volume ~0.3 m across.
    let Some(o) = run(0.0, 1e-6, 17) else { return };
    println!(
        "exact: {} of {} points seen by 2+ cameras recovered, {} ghosts, rms {:.2e} m, worst {:.2e} m, {} rows",
        o.recovered, o.expected, o.ghosts, o.rms, o.worst, o.rows
    );
    assert!(o.expected > FRAMES * MARKERS / 2, "the synthetic volume is seen: {}", o.expected);
    // Every point seen by two or more cameras, and nothing else.
    assert_eq!(o.recovered, o.expected);
    assert_eq!(o.ghosts, 0);
}

#[test]
fn noisy_opencv_projections_are_recovered_to_the_noise() {
    // 0.3 px of noise: a ray's error at the rig's median camera distance (0.85 m) with f ~ 527 px is
    // 0.3 x 0.85 / 527 ~ 0.5 mm. Points triangulate from 2-12 rays: many rays shrink the error, two rays
    // at a narrow angle stretch it along the rays by several times. So: "recovered" within 5 mm (ten
    // ray errors), and an RMS under 1 mm (twice a single ray's error).
    let Some(o) = run(0.3, 5e-3, 18) else { return };
    println!(
        "0.3 px: {} of {} points seen by 2+ cameras recovered, {} ghosts, rms {:.2e} m, worst {:.2e} m, {} rows",
        o.recovered, o.expected, o.ghosts, o.rms, o.worst, o.rows
    );
    assert!(o.rms < 1e-3, "rms {}", o.rms);
    // Two-camera points with noise can be lost to the ray gate or taken by a chance crossing; allow 1%.
    assert!(o.recovered as f64 >= 0.99 * o.expected as f64, "{} of {}", o.recovered, o.expected);
    assert!(o.ghosts as f64 <= 0.01 * o.expected as f64, "{} ghosts", o.ghosts);
}
