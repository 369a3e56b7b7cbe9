//! Issue 5's skeleton acceptance on the simulated stage: a walk take that starts in a T-pose, recorded
//! by the real daemon (8 cameras, 0.3 px noise, reflections), solved by `mocap solve` with the
//! simulator's marker set, and the BVH it writes compared with the simulator's true joints and joint
//! rotations. Beside it the naive result (joints straight on markers) the report measures.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use mocap_engine::formats::bvh::{read_bvh, world_transforms_of_row};
use mocap_sim::performer::JOINT_NAMES;
use mocap_tests::{binary, python_script, record_take, reference_python};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use serde_json::Value;

const SIM: &str = "seed = 3\nrate-hz = 120.0\nnoise-px = 0.3\nt-pose-s = 1.5\n";

fn record(dir: &Path, name: &str, extra: &str, seconds: &str) -> PathBuf {
    let config = format!("[stage]\nkind = \"sim\"\n\n[sim]\n{SIM}{extra}\n[sim.tracker]\nenabled = false\n");
    record_take(dir, name, &config, seconds)
}

/// BVH (Y up, cm) back to the world (Z up, m): `(x, y, z) -> (x, -z, y) / 100`.
fn world_of_bvh(v: &Vector3<f64>) -> Point3<f64> {
    Point3::new(v.x, -v.z, v.y) / 100.0
}

/// The acceptance: joint centres <= 5 mm RMS from the true joints; local joint rotations <= 2 deg
/// RMS; bone lengths constant (to the BVH's 6 decimals of a cm); foot slide during contact <= 2 mm; no
/// frame with a foot joint under the floor. The naive result is printed and must be worse on both
/// counts (that is what the skeleton fixes).
#[test]
fn walk_take_solves_to_the_true_skeleton() {
    let tmp = tempfile::tempdir().unwrap();
    // A range-of-motion trial for the functional hip and shoulder centres, then the walk.
    let rom = record(tmp.path(), "rom", "scenario = \"rom\"\n", "12");
    let take = record(tmp.path(), "walk", "", "7");
    let bvh_path = tmp.path().join("walk.bvh");
    let out = Command::new(binary("mocap"))
        .arg("solve")
        .arg(&take)
        .arg("--rom")
        .arg(&rom)
        .args(["--markerset", "mocapd-sim-41", "--bvh"])
        .arg(&bvh_path)
        .arg("--asf")
        .arg(tmp.path().join("walk.asf"))
        .arg("--amc")
        .arg(tmp.path().join("walk.amc"))
        .arg("--c3d")
        .arg(tmp.path().join("labelled.c3d"))
        .arg("--json")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "mocap solve failed: {stderr}");
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    println!("{}", serde_json::to_string_pretty(&report).unwrap());
    for key in ["frames", "rate_hz", "first_tick", "labelled_fraction", "marker_rms_mm", "solved", "naive", "contacts"]
    {
        assert!(report.get(key).is_some(), "report lacks {key}");
    }
    let first_tick = report["first_tick"].as_u64().unwrap();
    let stage = mocap_sim::Stage::new(toml::from_str(SIM).unwrap()).unwrap();
    let bvh = read_bvh(&std::fs::read_to_string(&bvh_path).unwrap()).unwrap();
    assert_eq!(bvh.frames.len() as u64, report["frames"].as_u64().unwrap());
    let c = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2);

    let (mut sq_pos, mut n_pos, mut sq_ang, mut n_ang) = (0.0, 0usize, 0.0, 0usize);
    let mut worst_joint = (0.0f64, String::new());
    let mut per_joint: std::collections::BTreeMap<String, (f64, usize)> = Default::default();
    let mut lengths: Vec<Vec<f64>> = vec![Vec::new(); bvh.joints.len()];
    let mut lowest = f64::INFINITY;
    for (f, row) in bvh.frames.iter().enumerate() {
        let tick = first_tick + f as u64;
        let t = stage.tick_time_s(tick);
        let truth = stage.pose(t);
        let world = world_transforms_of_row(&bvh, row);
        for (k, joint) in bvh.joints.iter().enumerate() {
            let Some(j) = JOINT_NAMES.iter().position(|n| *n == joint.name) else { continue };
            let p = world_of_bvh(&world[k].1);
            let e = (p - truth.joint_position(j)).norm();
            sq_pos += e * e;
            n_pos += 1;
            let pj = per_joint.entry(joint.name.clone()).or_default();
            pj.0 += e * e;
            pj.1 += 1;
            if e > worst_joint.0 {
                worst_joint = (e, format!("{} at frame {f}", joint.name));
            }
            if let Some(parent) = joint.parent {
                lengths[k].push((world[k].1 - world[parent].1).norm() / 100.0);
            }
            if ["l_ankle", "r_ankle", "l_toe", "r_toe"].contains(&joint.name.as_str()) {
                lowest = lowest.min(p.z);
            }
            // Local rotation (BVH axes -> world axes) against the truth's parent^-1 * child.
            let parent_world = match joint.parent {
                Some(pk) => UnitQuaternion::from_rotation_matrix(&world[pk].0),
                None => UnitQuaternion::identity(),
            };
            let local_bvh = parent_world.inverse() * UnitQuaternion::from_rotation_matrix(&world[k].0);
            let local = c.inverse() * local_bvh * c;
            let true_local = match mocap_sim::performer::Performer::segment_index(&joint.name)
                .and_then(|i| stage.performer().joints()[i].parent)
            {
                Some(tp) => truth.world_from_segment[tp].rotation.inverse() * truth.world_from_segment[j].rotation,
                None => truth.world_from_segment[j].rotation,
            };
            let a = (local.inverse() * true_local).angle();
            sq_ang += a * a;
            n_ang += 1;
        }
    }
    for (name, (sq, n)) in &per_joint {
        println!("  {name:>12}: {:.2} mm RMS", (sq / *n as f64).sqrt() * 1e3);
    }
    let rms_mm = (sq_pos / n_pos as f64).sqrt() * 1e3;
    let rms_deg = (sq_ang / n_ang as f64).sqrt().to_degrees();
    println!(
        "joint centres RMS {rms_mm:.2} mm (worst {:.2} mm: {}), local rotations RMS {rms_deg:.2} deg",
        worst_joint.0 * 1e3,
        worst_joint.1
    );
    assert!(rms_mm <= 5.0, "joint centres {rms_mm:.2} mm RMS from truth");
    assert!(rms_deg <= 2.0, "joint rotations {rms_deg:.2} deg RMS from truth");
    // Constant bones: the BVH holds offsets to 6 decimals of a cm (1e-8 m); 1e-6 m leaves room.
    for (k, l) in lengths.iter().enumerate() {
        if let (Some(lo), Some(hi)) = (l.iter().copied().reduce(f64::min), l.iter().copied().reduce(f64::max)) {
            assert!(hi - lo < 1e-6, "bone to {} varies by {} m", bvh.joints[k].name, hi - lo);
        }
    }
    // No foot under the floor: the ankle and toe joints sit a foot's thickness above it (1 mm: noise).
    assert!(lowest > -1e-3, "a foot joint at z = {lowest} m");
    let solved = &report["solved"];
    let naive = &report["naive"];
    let slide = solved["foot_slide_mm_max"].as_f64().unwrap();
    assert!(slide <= 2.0, "foot slide {slide} mm during contacts");
    assert!(report["contacts"].as_u64().unwrap() >= 4, "a 5 s walk has at least 4 foot contacts");
    assert_eq!(solved["frames_below_floor"].as_u64(), Some(0));
    let naive_range = naive["bone_length_range_mm_max"].as_f64().unwrap();
    let naive_slide = naive["foot_slide_mm_max"].as_f64().unwrap();
    println!("naive: bone length range {naive_range:.1} mm, foot slide {naive_slide:.1} mm; solved: {:.2e} mm, {slide:.2} mm",
        solved["bone_length_range_mm_max"].as_f64().unwrap());
    assert!(naive_range > 10.0 * solved["bone_length_range_mm_max"].as_f64().unwrap().max(0.1));

    // bvhio opens the BVH with the same joints and frames.
    if let Some(python) = reference_python("bvhio") {
        let out = Command::new(python).arg(python_script("check_bvh.py")).arg(&bvh_path).arg("0").output().unwrap();
        assert!(out.status.success(), "bvhio: {}", String::from_utf8_lossy(&out.stderr));
        let v: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["frames"].as_u64(), Some(bvh.frames.len() as u64));
    }
}
