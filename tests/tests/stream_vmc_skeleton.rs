#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The live skeleton over VMC, received by python-osc (`tests/python/osc_receiver.py`, a client nobody
//! here wrote): the daemon runs a simulated walk that starts in a T-pose, with `[skeleton] markerset =
//! "mocapd-sim-41"`, labels and calibrates the subject live from the T-pose, and sends the solved
//! skeleton every frame as `/VMC/Ext/Root/Pos` and `/VMC/Ext/Bone/Pos`. The root and the knee angles
//! are compared with the simulator's truth at each frame's stage time.
//!
//! Needs `pip install python-osc==1.10.2` in `$MOCAPD_PYTHON` (skipped with a message otherwise, a
//! failure under `CI=true`).

use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};

use mocap_sim::performer::{L_KNEE, PELVIS, R_KNEE};
use mocap_tests::{binary, python_script, reference_python};
use serde_json::Value;

const PORT: &str = "39641";
const SIM: &str = "seed = 5\nrate-hz = 120.0\nnoise-px = 0.3\nt-pose-s = 1.5\n";

struct Receiver(Child);

impl Drop for Receiver {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// Per frame that carried a skeleton: stage time, root position (VMC frame), bones (name -> px, py,
/// pz, qx, qy, qz, qw).
struct SkeletonFrame {
    stage_time: f64,
    root: [f64; 3],
    bones: Vec<(String, [f64; 7])>,
}

/// Root 5 mm RMS: the live solve has no range-of-motion trial, but the pelvis is fitted from its own
/// four markers (sub-millimetre) and IK keeps it there; 5 mm leaves room for the 0.3 px noise and a
/// regression hip pulling the pelvis a little. Knee flexion 3 deg RMS: the hinge angle is what a VMC
/// avatar's knee shows; the offline solve reaches 1.4 deg over all joints with a ROM trial.
#[test]
fn vmc_streams_the_live_skeleton() {
    let Some(py) = reference_python("pythonosc") else { return };
    let tmp = tempfile::tempdir().unwrap();
    let config = tmp.path().join("stage.toml");
    std::fs::write(
        &config,
        format!(
            "[stage]\nkind = \"sim\"\n\n[sim]\n{SIM}\n[sim.tracker]\nenabled = false\n\n[skeleton]\nmarkerset = \"mocapd-sim-41\"\n"
        ),
    )
    .unwrap();
    let mut rx = Receiver(
        Command::new(py)
            .arg(python_script("osc_receiver.py"))
            .args(["--port", PORT, "--seconds", "40", "--idle", "1.5"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut rx_out = BufReader::new(rx.0.stdout.take().unwrap());
    let mut line = String::new();
    rx_out.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "ready", "osc_receiver.py did not start");
    let out = Command::new(binary("mocapd"))
        .args(["run", "--duration", "5", "--config"])
        .arg(&config)
        .args(["--stream", &format!("vmc=127.0.0.1:{PORT}")])
        .output()
        .unwrap();
    assert!(out.status.success(), "mocapd run failed: {}", String::from_utf8_lossy(&out.stderr));
    let mut json = String::new();
    rx_out.read_to_string(&mut json).unwrap();
    assert!(rx.0.wait().unwrap().success());
    let got: Value = serde_json::from_str(json.trim()).unwrap();
    assert_eq!(got["unhandled"].as_u64(), Some(0));

    let mut frames: Vec<SkeletonFrame> = Vec::new();
    let mut all_frames = 0usize;
    let (mut time, mut root, mut bones) = (None, None, Vec::new());
    for p in got["packets"].as_array().unwrap() {
        for m in p["messages"].as_array().unwrap() {
            let m = m.as_array().unwrap();
            let args = &m[1..];
            match m[0].as_str().unwrap() {
                "/VMC/Ext/T" => time = Some(num(&args[0])),
                "/VMC/Ext/Root/Pos" => {
                    assert_eq!(args[0], "root");
                    root = Some([num(&args[1]), num(&args[2]), num(&args[3])]);
                }
                "/VMC/Ext/Bone/Pos" => {
                    let v: Vec<f64> = args[1..].iter().map(num).collect();
                    bones.push((args[0].as_str().unwrap().to_string(), v.try_into().unwrap()));
                }
                "/mocap/frame" => {
                    all_frames += 1;
                    if let (Some(t), Some(r)) = (time, root.take()) {
                        frames.push(SkeletonFrame { stage_time: t, root: r, bones: std::mem::take(&mut bones) });
                    }
                    bones.clear();
                }
                _ => {}
            }
        }
    }
    println!("{all_frames} frames received, {} with a skeleton", frames.len());
    // 5 s at 120 Hz; the skeleton starts once the T-pose is labelled and held 0.5 s (of 1.5 s).
    assert!(frames.len() * 10 >= all_frames * 7, "only {} of {all_frames} frames had a skeleton", frames.len());
    let stage = mocap_sim::Stage::new(toml::from_str(SIM).unwrap()).unwrap();
    let (mut sq_root, mut sq_knee, mut n) = (0.0, 0.0, 0usize);
    for f in &frames {
        let names: Vec<&str> = f.bones.iter().map(|(b, _)| b.as_str()).collect();
        assert_eq!(names.len(), 21, "humanoid bones: {names:?}");
        for must in ["Hips", "LeftUpperLeg", "LeftLowerLeg", "RightFoot", "Head", "LeftHand"] {
            assert!(names.contains(&must), "{must} missing");
        }
        // The stage time is the frame's float32; the truth at the same instant.
        let truth = stage.pose(f.stage_time);
        let pelvis = truth.joint_position(PELVIS);
        // VMC (x, y, z) = our (x, z, y).
        let ours = nalgebra::Point3::new(f.root[0], f.root[2], f.root[1]);
        sq_root += (ours - pelvis).norm_squared();
        for (bone, j) in [("LeftLowerLeg", L_KNEE), ("RightLowerLeg", R_KNEE)] {
            let (_, v) = f.bones.iter().find(|(b, _)| b == bone).unwrap();
            let angle = 2.0 * v[6].abs().min(1.0).acos();
            let parent = stage.performer().joints()[j].parent.unwrap();
            let true_angle =
                (truth.world_from_segment[parent].rotation.inverse() * truth.world_from_segment[j].rotation).angle();
            sq_knee += (angle - true_angle).powi(2);
        }
        n += 1;
    }
    let root_mm = (sq_root / n as f64).sqrt() * 1e3;
    let knee_deg = (sq_knee / (2 * n) as f64).sqrt().to_degrees();
    println!("live skeleton over VMC: root {root_mm:.2} mm RMS, knee flexion {knee_deg:.2} deg RMS over {n} frames");
    assert!(root_mm <= 5.0, "root {root_mm} mm RMS from the true pelvis");
    assert!(knee_deg <= 3.0, "knee flexion {knee_deg} deg RMS from truth");
}
