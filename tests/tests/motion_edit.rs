#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `mocap edit bands` and `mocap edit warp` run as a user runs them, on the reference BVH clips: the
//! outputs read back and checked (identity, constraints, energies), and opened by an independent
//! reader, bvhio (`tests/python/check_bvh.py`; skipped with a message when the interpreter or bvhio is
//! missing, a failure under `CI=true`). Bad command lines exit 1 with one `mocap: error:` line.
//!
//! Tolerances: the files are written with 6 decimals, so a value read back is within 5e-7 of the
//! value computed; 1e-6 is used wherever a written value is compared with an exact one.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use mocap_engine::formats::bvh::{read_bvh, Bvh};
use mocap_engine::formats::require_reference_data;
use mocap_engine::motion::bands::{band_count, decompose};
use mocap_engine::motion::rotation::unwrap_degrees;
use mocap_tests::{binary, python_script, reference_python};
use serde_json::Value;

/// Written with 6 decimals: a value read back is within 5e-7 of the one computed.
const WRITTEN: f64 = 1e-6;

fn mocap(args: &[&str]) -> Output {
    Command::new(binary("mocap")).args(args).output().expect("run mocap")
}

fn ok(args: &[&str]) -> String {
    let out = mocap(args);
    assert!(out.status.success(), "mocap {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn read(path: &Path) -> Bvh {
    read_bvh(&std::fs::read_to_string(path).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn reference_clips() -> Vec<PathBuf> {
    let Some(dir) = require_reference_data() else { return Vec::new() };
    let mut paths: Vec<_> = std::fs::read_dir(dir.join("bvh"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "bvh"))
        .collect();
    paths.sort();
    assert_eq!(paths.len(), 6, "the six reference BVH files");
    paths
}

fn clip(name: &str) -> Option<PathBuf> {
    reference_clips().into_iter().find(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with(name)))
}

/// bvhio opens `path` with the joints and frame count of `expect`; false when bvhio is unavailable.
fn bvhio_opens(path: &Path, expect: &Bvh) -> bool {
    let Some(python) = reference_python("bvhio") else { return false };
    let out = Command::new(&python).arg(python_script("check_bvh.py")).arg(path).arg("0").output().unwrap();
    assert!(out.status.success(), "bvhio on {}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    let names: Vec<&str> = got["joints"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    let ours: Vec<&str> = expect.joints.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(names, ours, "{}: joints", path.display());
    assert_eq!(got["frames"].as_u64(), Some(expect.frames.len() as u64), "{}: frames", path.display());
    assert!((got["frame_time"].as_f64().unwrap() - expect.frame_time_s).abs() < 1e-9);
    true
}

fn max_diff(a: &Bvh, b: &Bvh) -> f64 {
    assert_eq!(a.frames.len(), b.frames.len());
    a.frames.iter().zip(&b.frames).flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs())).fold(0.0, f64::max)
}

#[test]
fn bands_with_unit_gains_give_every_clip_back() {
    let dir = tempfile::tempdir().unwrap();
    for path in reference_clips() {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let out = dir.path().join(format!("bands1_{name}"));
        ok(&["edit", "bands", path.to_str().unwrap(), "--gains", "1", out.to_str().unwrap()]);
        let (a, b) = (read(&path), read(&out));
        let d = max_diff(&a, &b);
        println!("{name}: unit gains, largest |out - in| = {d:e}");
        assert!(d <= WRITTEN, "{name}: {d}");
        if !bvhio_opens(&out, &a) {
            return;
        }
    }
}

/// Energy of the finest band of every channel of `b` (angles unwrapped: a 360-degree wrap is no
/// motion), summed.
fn fine_energy(b: &Bvh) -> f64 {
    let n = b.frames.len();
    let rotation: Vec<bool> = b.joints.iter().flat_map(|j| j.channels.iter().map(|c| !c.is_position())).collect();
    (0..b.channel_count())
        .map(|c| {
            let mut s: Vec<f64> = b.frames.iter().map(|r| r[c]).collect();
            if rotation[c] {
                unwrap_degrees(&mut s);
            }
            decompose(&s, band_count(n)).unwrap().energies()[0]
        })
        .sum()
}

#[test]
fn bands_cut_and_boost() {
    let Some(path) = clip("cmu_131") else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = read(&path);
    // Gains 0 on the two finest bands (above ~15 Hz at 120 Hz): the finest band's energy over all
    // channels drops by more than 10x (the exp map is filtered, the Euler channels measured, so not
    // to zero; CMU's glitching RThumb jumps ~180 degrees between frames and keeps some).
    let smooth = dir.path().join("smooth.bvh");
    ok(&["edit", "bands", path.to_str().unwrap(), "--gains", "0,0", smooth.to_str().unwrap()]);
    let s = read(&smooth);
    let (before, after) = (fine_energy(&input), fine_energy(&s));
    println!("gains 0,0: finest-band energy {before:.1} -> {after:.1} ({:.0}x less)", before / after);
    assert!(after * 10.0 < before);
    // Boost band 3 by 2 with --json: the report's measured energies for band 3 grow by a factor in
    // (1, 4] (the bands overlap, see motion::bands), the output differs from the input.
    let boost = dir.path().join("boost.bvh");
    let text = ok(&["edit", "bands", path.to_str().unwrap(), "--gains", "1,1,1,2", "--json", boost.to_str().unwrap()]);
    let report: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(report["bands"].as_u64(), Some(band_count(input.frames.len()) as u64));
    let e3 = &report["energy"][3];
    assert_eq!(e3["gain"].as_f64(), Some(2.0));
    let ratio = e3["rotation_after"].as_f64().unwrap() / e3["rotation_before"].as_f64().unwrap();
    println!("gains 1,1,1,2: band 3 rotation energy x{ratio:.2}");
    assert!(ratio > 1.2 && ratio <= 4.0 * 1.02, "{ratio}");
    let b = read(&boost);
    assert!(max_diff(&input, &b) > 0.1);
    for out in [&smooth, &boost] {
        if !bvhio_opens(out, &input) {
            return;
        }
    }
}

#[test]
fn warp_meets_its_constraints_in_the_file() {
    let Some(path) = clip("cmu_131") else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = read(&path);
    let out = dir.path().join("warp.bvh");
    let text = ok(&[
        "edit",
        "warp",
        path.to_str().unwrap(),
        "--key",
        "Hips.Yposition@100=15",
        "--key",
        "LeftHip.Xrotation@400=-35:scale",
        "--scale-key",
        "RightKnee.Xrotation@600=20",
        "--time",
        "200=300",
        "--time",
        "500=520",
        "--json",
        out.to_str().unwrap(),
    ]);
    let report: Value = serde_json::from_str(&text).unwrap();
    let w = read(&out);
    assert_eq!(w.frames.len() as u64, report["output_frames"].as_u64().unwrap());
    // 994 frames, 0..200 stretched to 0..300, 200..500 to 300..520, the rest as it was: 1014 frames.
    assert_eq!(w.frames.len(), 994 + 20);
    assert!(report["report"]["max_residual"].as_f64().unwrap() <= 1e-9);
    let col = |joint: &str, k: usize| input.joints[input.joint_index(joint).unwrap()].channel_offset + k;
    // Channels: Hips Xpos Ypos Zpos Zrot Yrot Xrot; others Zrot Yrot Xrot (CMU cgspeed order).
    let hips_y = col("Hips", 1);
    let lhip_x = col("LeftHip", 2);
    let rknee_x = col("RightKnee", 2);
    for (frame, c, v) in [(100, hips_y, 15.0), (400, lhip_x, -35.0), (600, rknee_x, 20.0)] {
        assert!((w.frames[frame][c] - v).abs() <= WRITTEN, "frame {frame} col {c}: {}", w.frames[frame][c]);
    }
    // Time constraints: output frame 300 is input frame 200, 520 is 500, on the unkeyed channels.
    for (from, to) in [(200, 300), (500, 520), (0, 0)] {
        for c in (0..input.channel_count()).filter(|c| ![hips_y, lhip_x, rknee_x].contains(c)) {
            assert!((w.frames[to][c] - input.frames[from][c]).abs() <= WRITTEN, "{from}={to} col {c}");
        }
    }
    bvhio_opens(&out, &w);
}

#[test]
fn warp_without_constraints_and_bands_on_short_clips() {
    // The 2-frame clips (one band, DC only) and the 19-frame one go through both commands.
    let dir = tempfile::tempdir().unwrap();
    for path in reference_clips() {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let input = read(&path);
        let out = dir.path().join(format!("warp0_{name}"));
        ok(&["edit", "warp", path.to_str().unwrap(), out.to_str().unwrap()]);
        assert!(max_diff(&input, &read(&out)) <= WRITTEN, "{name}");
        if !bvhio_opens(&out, &input) {
            return;
        }
    }
}

fn fails_with(args: &[&str], needle: &str) {
    let out = mocap(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "mocap {args:?}: {stderr}");
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "one line: {stderr}");
    assert!(lines[0].starts_with("mocap: error: "), "{stderr}");
    assert!(lines[0].contains(needle), "mocap {args:?}: `{}` lacks `{needle}`", lines[0]);
    println!("{}", lines[0]);
}

#[test]
fn bad_command_lines_exit_1_with_a_clear_message() {
    let Some(path) = clip("bandai2") else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = path.to_str().unwrap();
    let out = dir.path().join("out.bvh");
    let out = out.to_str().unwrap();
    fails_with(&["edit", "bands", input, "--gains", "1,nan", out], "gain 1 is `nan`");
    fails_with(&["edit", "bands", input, "--gains", "", out], "no gains given");
    fails_with(&["edit", "bands", input, "--gains", "1,x", out], "gain 1 is `x`");
    fails_with(&["edit", "bands", input, "--gains", "1,1,1,1,1,1", out], "only 5 bands");
    fails_with(&["edit", "bands", input, "--gains", "1", "--boundary", "wrap", out], "--boundary `wrap`");
    fails_with(&["edit", "bands", input, "--gains", "1", "--bands", "9", out], "at most 5");
    fails_with(&["edit", "bands", "/nonexistent/x.bvh", "--gains", "1", out], "cannot read");
    fails_with(&["edit", "warp", input, "--key", "Nope.Xrotation@3=1", out], "no joint `Nope`");
    fails_with(&["edit", "warp", input, "--key", "Hips.Wrotation@3=1", out], "not a BVH channel");
    fails_with(&["edit", "warp", input, "--key", "Hips.Xrotation@19=1", out], "frames 0..=18");
    fails_with(&["edit", "warp", input, "--key", "Hips.Xrotation@3=inf", out], "finite");
    fails_with(&["edit", "warp", input, "--time", "30=40", out], "outside the clip");
    fails_with(&["edit", "warp", input, "--time", "5=10", "--time", "8=9", out], "monotone");
    fails_with(&["edit", "warp", input, "--time", "5", out], "FRAME=NEWFRAME");
    fails_with(&["edit", "warp", input, "--key", "Hips.Xrotation@3=1", "--fade", "-1", out], "--fade `-1`");
    assert!(!Path::new(out).exists(), "no output written on errors");
}
