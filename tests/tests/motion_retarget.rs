#![allow(clippy::unwrap_used, clippy::expect_used)]
//! `mocap retarget` end to end (the real binary) on the reference walks: CMU 131_01 (cgspeed BVH,
//! 120 Hz, unit 0.0254 / 0.45 m as the CMU ASF's `length 0.45`) and Bandai Namco walk_normal_001 (cm,
//! 30 Hz), each to three characters made by scaling the motion's own OFFSETs and End Sites: 20% taller,
//! 20% shorter, and legs +20% with arms -10%; and CMU 131_01 to the CMU subject-02 ASF skeleton.
//!
//! Everything is measured again here from the written file, with the BVH module's own forward
//! kinematics (`joint_world_positions`, not the retargeter's): per reported contact, the largest distance
//! of the foot joint from its plant point (<= 1 mm, the bound), and the lowest point of the body
//! against the floor (no point below it). The naive retarget (the source channels unchanged on the new
//! skeleton) is printed next to it to show what was fixed. The output must open in bvhio (skipped when
//! bvhio is not installed, except under CI=true).

use std::path::{Path, PathBuf};
use std::process::Command;

use mocap_engine::formats::bvh::{joint_world_positions, read_bvh, write_bvh, Bvh};
use mocap_engine::formats::require_reference_data;
use mocap_tests::{binary, python_script, reference_python};
use serde_json::Value;

/// Metres per unit of the CMU cgspeed BVHs (their offsets are the ASF's, `length 0.45`: 0.0254 / 0.45).
const CMU_UNIT_M: f64 = 0.0254 / 0.45;
/// Bandai Namco files are in centimetres.
const BANDAI_UNIT_M: f64 = 0.01;
/// The bound on foot slide during contacts.
const MAX_SLIDE_M: f64 = 1e-3;
/// "No frame below the floor": the retargeter holds points half its tolerance (1e-5 leg lengths) above
/// the floor; 6-decimal output moves a point by < 1e-5 units. 1e-6 m (a micrometre) allows for that
/// rounding and nothing more.
const FLOOR_SLACK_M: f64 = 1e-6;

fn is_leg(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    ["leg", "hip", "knee", "ankle", "foot", "toe", "femur", "tibia"].iter().any(|p| n.contains(p))
}

fn is_arm(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    ["arm", "shoulder", "elbow", "wrist", "hand", "finger", "thumb", "collar", "humerus", "radius", "clavicle"]
        .iter()
        .any(|p| n.contains(p))
}

/// The motion's skeleton with each joint's OFFSET and End Site scaled: legs by `legs`, arms by `arms`,
/// the rest by `other`.
fn character(source: &Bvh, legs: f64, arms: f64, other: f64) -> Bvh {
    let mut c = source.clone();
    for j in c.joints.iter_mut() {
        let f = if is_leg(&j.name) {
            legs
        } else if is_arm(&j.name) {
            arms
        } else {
            other
        };
        j.offset = j.offset.map(|v| v * f);
        j.end_site = j.end_site.map(|e| e.map(|v| v * f));
    }
    c.frames.truncate(1);
    c
}

fn write(bvh: &Bvh, path: &Path) {
    let mut bytes = Vec::new();
    write_bvh(&mut bytes, bvh, 6).unwrap();
    std::fs::write(path, bytes).unwrap();
}

fn run_retarget(input: &Path, character: &Path, output: &Path, unit_m: Option<f64>) -> Value {
    let mut cmd = Command::new(binary("mocap"));
    cmd.arg("retarget").arg(input).arg("--to").arg(character).arg(output).arg("--json");
    if let Some(u) = unit_m {
        cmd.arg("--unit-m").arg(u.to_string());
    }
    let started = std::time::Instant::now();
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "mocap retarget failed: {stderr}");
    let v: Value = serde_json::from_slice(&out.stdout).expect("--json prints JSON");
    println!("  ran in {:.2} s", started.elapsed().as_secs_f64());
    v
}

/// Points of the body that move: a joint or End Site whose position changes over the clip (a static
/// world-origin root, as Bandai Namco files have, is no part of the body and sits at y = 0).
fn moving_points(bvh: &Bvh) -> Vec<usize> {
    let first = joint_world_positions(bvh, 0);
    let last = joint_world_positions(bvh, bvh.frames.len() - 1);
    (0..first.len())
        .filter(|&i| (0..3).any(|k| (first[i][k] - last[i][k]).abs() > 1e-9) || bvh.frames.len() == 1)
        .collect()
}

struct Measured {
    max_slide_m: f64,
    lowest_m: f64,
    contacts: usize,
}

/// Foot slide and floor clearance of the written file, from the report's contacts and floor.
fn measure(out: &Bvh, report: &Value, unit_m: f64) -> Measured {
    let r = &report["report"];
    let floor = r["floor"].as_f64().unwrap();
    let positions: Vec<Vec<[f64; 3]>> = (0..out.frames.len()).map(|f| joint_world_positions(out, f)).collect();
    let mut max_slide: f64 = 0.0;
    let contacts = r["contacts"].as_array().unwrap();
    for c in contacts {
        let joint = out.joint_index(c["point"].as_str().unwrap()).expect("contact point is a joint");
        let plant: Vec<f64> = c["plant"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let (s, e) = (c["start"].as_u64().unwrap() as usize, c["end"].as_u64().unwrap() as usize);
        for p in &positions[s..e] {
            let d = ((p[joint][0] - plant[0]).powi(2)
                + (p[joint][1] - plant[1]).powi(2)
                + (p[joint][2] - plant[2]).powi(2))
            .sqrt();
            max_slide = max_slide.max(d);
        }
    }
    let body = moving_points(out);
    let lowest =
        positions.iter().flat_map(|p| body.iter().map(move |&i| p[i][1] - floor)).fold(f64::INFINITY, f64::min);
    Measured { max_slide_m: max_slide * unit_m, lowest_m: lowest * unit_m, contacts: contacts.len() }
}

fn check_bvhio(path: &Path, expect: &Bvh) {
    let Some(python) = reference_python("bvhio") else { return };
    let out = Command::new(&python).arg(python_script("check_bvh.py")).arg(path).arg("0").output().unwrap();
    assert!(out.status.success(), "bvhio cannot read {}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"].as_u64().unwrap() as usize, expect.frames.len(), "bvhio frame count");
    assert_eq!(v["joints"].as_array().unwrap().len(), expect.joints.len(), "bvhio joint count");
}

fn retarget_case(dir: &Path, source_path: &Path, character_path: &Path, label: &str, unit_m: Option<f64>) {
    let output = dir.join(format!("{label}.bvh"));
    println!("{label}:");
    let report = run_retarget(source_path, character_path, &output, unit_m);
    let unit = report["unit_m"].as_f64().unwrap();
    let out = read_bvh(&std::fs::read_to_string(&output).unwrap()).unwrap();
    let m = measure(&out, &report, unit);
    let r = &report["report"];
    println!(
        "  leg ratio {:.3}; {} contacts; foot slide {:.5} mm (naive {:.1} mm); lowest point {:+.5} mm from the \
         floor (naive: {:.1} mm below); rotations changed RMS {:.2} deg, root RMS {:.1} mm",
        r["leg_ratio"].as_f64().unwrap(),
        m.contacts,
        m.max_slide_m * 1e3,
        report["naive_max_slide_m"].as_f64().unwrap() * 1e3,
        m.lowest_m * 1e3,
        report["naive_max_penetration_m"].as_f64().unwrap() * 1e3,
        r["rms_rotation_change_deg"].as_f64().unwrap(),
        r["rms_root_change"].as_f64().unwrap() * unit * 1e3,
    );
    // A walk of several seconds has at least a few steps on each foot point.
    assert!(m.contacts >= 8, "{label}: only {} contacts found", m.contacts);
    assert!(m.max_slide_m <= MAX_SLIDE_M, "{label}: foot slide {} m", m.max_slide_m);
    assert!(m.lowest_m >= -FLOOR_SLACK_M, "{label}: a point {} m below the floor", -m.lowest_m);
    // What was fixed: the naive retarget slides by centimetres (its own capture's slide plus the stride
    // mismatch), far above the bound.
    assert!(report["naive_max_slide_m"].as_f64().unwrap() > 10.0 * MAX_SLIDE_M, "{label}: naive already fine?");
    check_bvhio(&output, &out);
}

fn reference(dir: &Path, name: &str) -> (PathBuf, Bvh) {
    let p = dir.join("bvh").join(name);
    let b = read_bvh(&std::fs::read_to_string(&p).unwrap()).unwrap();
    (p, b)
}

#[test]
fn reference_walks_to_taller_shorter_and_mixed_characters() {
    let Some(data) = require_reference_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    for (name, unit) in [("cmu_131_01.bvh", CMU_UNIT_M), ("bandai1_walk_normal_001.bvh", BANDAI_UNIT_M)] {
        let (path, source) = reference(&data, name);
        for (label, legs, arms, other) in
            [("taller", 1.2, 1.2, 1.2), ("shorter", 0.8, 0.8, 0.8), ("legs+20_arms-10", 1.2, 0.9, 1.0)]
        {
            let stem = name.trim_end_matches(".bvh");
            let cpath = tmp.path().join(format!("{stem}_{label}_character.bvh"));
            write(&character(&source, legs, arms, other), &cpath);
            retarget_case(tmp.path(), &path, &cpath, &format!("{stem}_{label}"), Some(unit));
        }
    }
}

#[test]
fn amc_walk_to_taller_shorter_and_mixed_characters() {
    let Some(data) = require_reference_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    // The AMC walk is read through the daemon's ASF/AMC -> BVH conversion (its cmu_02.asf beside it).
    let amc = data.join("asf-amc").join("cmu_02_01.amc");
    let source = mocapd::motion_io::read_motion(&amc).unwrap();
    for (label, legs, arms, other) in
        [("taller", 1.2, 1.2, 1.2), ("shorter", 0.8, 0.8, 0.8), ("legs+20_arms-10", 1.2, 0.9, 1.0)]
    {
        let cpath = tmp.path().join(format!("cmu_02_{label}_character.bvh"));
        write(&character(&source, legs, arms, other), &cpath);
        // CMU ASF lengths: 0.0254 / 0.45 m per unit (the ASF's `length 0.45`).
        retarget_case(tmp.path(), &amc, &cpath, &format!("cmu_02_01_amc_{label}"), Some(CMU_UNIT_M));
    }
}

#[test]
fn cmu_walk_to_an_asf_character() {
    let Some(data) = require_reference_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (path, _) = reference(&data, "cmu_131_01.bvh");
    let asf = data.join("asf-amc").join("cmu_02.asf");
    // No --unit-m: the unit is estimated from the skeleton's height (reported); the 1 mm bound is then
    // in those estimated metres.
    retarget_case(tmp.path(), &path, &asf, "cmu_131_01_to_cmu_02_asf", None);
}

#[test]
fn bad_inputs_give_one_line_errors() {
    let Some(data) = require_reference_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let (path, source) = reference(&data, "bandai1_walk_normal_001.bvh");
    let other = data.join("bvh").join("cmu_131_01.bvh");
    let out = tmp.path().join("out.bvh");
    let cpath = tmp.path().join("c.bvh");
    write(&character(&source, 1.1, 1.1, 1.1), &cpath);
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--to".into(), other.display().to_string()], "hierarchies must be the same"),
        (vec!["--to".into(), cpath.display().to_string(), "--feet".into(), "Nope".into()], "no joint `Nope`"),
        (vec!["--to".into(), cpath.display().to_string(), "--hand".into(), "Hand_L@9999=1,2,3".into()], "past"),
        (vec!["--to".into(), cpath.display().to_string(), "--hand".into(), "Hand_L@3=1,2".into()], "JOINT@FRAME"),
        (vec!["--to".into(), tmp.path().join("missing.bvh").display().to_string()], "cannot read"),
    ];
    for (extra, expect) in cases {
        let o = Command::new(binary("mocap")).arg("retarget").arg(&path).args(&extra).arg(&out).output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{extra:?}: {stderr}");
        let last = stderr.lines().last().unwrap_or("");
        assert!(last.starts_with("mocap: error: ") && last.contains(expect), "{extra:?}: {stderr}");
    }
}
