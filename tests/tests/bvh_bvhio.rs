#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Cross-check of mocapd's BVH writer and forward kinematics against an independent reader, bvhio.
//!
//! Runs `$MOCAPD_PYTHON tests/python/check_bvh.py FILE FRAME...` (default interpreter `python3`;
//! needs `pip install bvhio`). Without the interpreter or bvhio the test prints why and passes, except
//! under `CI=true`, where it fails. To run it locally:
//!
//! ```text
//! MOCAPD_PYTHON=/tmp/venv-stream/bin/python cargo test --release -p mocap-tests --test bvh_bvhio
//! ```
//!
//! For each reference BVH file we read it, write it back with `write_bvh(.., 6)` to a temporary file,
//! and check that bvhio opens it (same joints, frame count and frame time). For the positions:
//!
//! * Our forward kinematics, like bvhio (`Parser._deserializeMotion`) and Blender, lets position
//!   channels *replace* the OFFSET components they name; bvhio's world positions of our rewrite are
//!   compared with our forward kinematics of the original file.
//! * Tolerance 1e-4 relative to the skeleton's extent in that frame: bvhio computes in single
//!   precision (PyGLM `vec3`/`quat`/`mat4`, about 6e-8 relative per operation, accumulated over
//!   chains of up to ~10 joints and Euler-to-quaternion conversions), and our writer rounds to 6
//!   decimals, so agreement to ~1e-6 of the extent is the best to expect; 1e-4 leaves margin while
//!   still catching any wrong rotation order or axis (which moves points by a large fraction of a bone).

use std::path::Path;
use std::process::Command;

use mocap_engine::formats::bvh::{joint_world_positions, read_bvh, write_bvh, Bvh};
use mocap_engine::formats::require_reference_data;
use mocap_tests::{python_script, reference_python};
use serde_json::Value;

/// What bvhio reads from `path` at `frames`, or `None` when bvhio is unavailable (reason printed).
fn bvhio(path: &Path, frames: &[usize]) -> Option<Value> {
    let python = reference_python("bvhio")?;
    let script = python_script("check_bvh.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(path)
        .args(frames.iter().map(ToString::to_string))
        .output()
        .unwrap_or_else(|e| panic!("cannot run {}: {e}", python.display()));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "bvhio on {} failed ({}): {stderr}", path.display(), out.status);
    Some(serde_json::from_slice(&out.stdout).expect("check_bvh.py prints JSON"))
}

fn write(bvh: &Bvh, path: &Path) {
    let mut bytes = Vec::new();
    write_bvh(&mut bytes, bvh, 6).unwrap();
    std::fs::write(path, bytes).unwrap();
}

fn vec3(v: &Value) -> [f64; 3] {
    let a = v.as_array().expect("[x, y, z]");
    [a[0].as_f64().unwrap(), a[1].as_f64().unwrap(), a[2].as_f64().unwrap()]
}

#[test]
fn reference_files_through_bvhio() {
    let Some(data) = require_reference_data() else { return };
    let mut paths: Vec<_> = std::fs::read_dir(data.join("bvh"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "bvh"))
        .collect();
    paths.sort();
    assert_eq!(paths.len(), 6, "the six reference BVH files");
    let dir = tempfile::tempdir().unwrap();
    for path in &paths {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let bvh = read_bvh(&std::fs::read_to_string(path).unwrap()).unwrap_or_else(|e| panic!("{name}: {e}"));
        let n = bvh.frames.len();
        let frames: Vec<usize> = {
            let mut f = vec![0, n / 3, n / 2, n - 1];
            f.dedup();
            f
        };

        // 1. bvhio opens our rewrite of the file as it is.
        let direct = dir.path().join(format!("direct_{name}"));
        write(&bvh, &direct);
        let Some(got) = bvhio(&direct, &frames) else { return };
        let names: Vec<&str> = got["joints"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        let ours: Vec<&str> = bvh.joints.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, ours, "{name}: joint names and order");
        assert_eq!(got["frames"].as_u64(), Some(n as u64), "{name}: frame count");
        assert!((got["frame_time"].as_f64().unwrap() - bvh.frame_time_s).abs() < 1e-12, "{name}: frame time");

        // 2. Positions: bvhio's of our rewrite against our forward kinematics of the original.
        let mut worst = 0.0f64;
        for &f in &frames {
            let ours = joint_world_positions(&bvh, f);
            let theirs: Vec<[f64; 3]> = got["positions"][f.to_string()].as_array().unwrap().iter().map(vec3).collect();
            assert_eq!(theirs.len(), bvh.joints.len(), "{name}: bvhio joint count");
            let extent = ours.iter().flatten().fold(1.0f64, |m, v| m.max(v.abs()));
            for (j, (a, b)) in ours.iter().zip(&theirs).enumerate() {
                for k in 0..3 {
                    let rel = (a[k] - b[k]).abs() / extent;
                    worst = worst.max(rel);
                    assert!(
                        rel <= 1e-4,
                        "{name} frame {f} joint {} ({j}): ours {a:?}, bvhio {b:?}",
                        bvh.joints[j].name
                    );
                }
            }
        }
        println!(
            "{name}: {} joints, {n} frames, frames {frames:?}: max |ours - bvhio| / extent = {worst:.2e}",
            bvh.joints.len()
        );
    }
}

/// `mocap convert X.amc X.bvh` on the three CMU pairs: bvhio opens the BVH, and its joint positions are
/// our ASF forward kinematics' bone starts (tolerance 1e-4 of the extent, as above: bvhio is single
/// precision, the BVH has 6 decimals). Then `mocap convert X.bvh Y.amc` writes the pair back (Y.asf
/// beside it), whose forward kinematics puts every bone end where the original's is, within 1e-6 of
/// the longest bone (the issue's bound: 6 written decimals of degrees and lengths).
#[test]
fn amc_converted_to_bvh_through_bvhio_and_back() {
    use mocap_engine::formats::acclaim_bvh::asf_points_of_bvh;
    use mocap_engine::formats::asf_amc::{bone_world_positions_with, read_amc, read_asf};
    let Some(data) = require_reference_data() else { return };
    let dir = tempfile::tempdir().unwrap();
    for (asf_name, amc_name) in
        [("cmu_02.asf", "cmu_02_01.amc"), ("pirouette.asf", "pirouette.amc"), ("charleston.asf", "charleston1.amc")]
    {
        let asf_path = data.join("asf-amc").join(asf_name);
        let amc_path = data.join("asf-amc").join(amc_name);
        let asf = read_asf(&std::fs::read_to_string(&asf_path).unwrap()).unwrap();
        let amc = read_amc(&std::fs::read_to_string(&amc_path).unwrap()).unwrap();
        let out = dir.path().join(format!("{amc_name}.bvh"));
        let status = Command::new(mocap_tests::binary("mocap"))
            .arg("convert")
            .arg(&amc_path)
            .arg(&out)
            .arg("--asf")
            .arg(&asf_path)
            .status()
            .unwrap();
        assert!(status.success(), "mocap convert {amc_name}");
        let bvh = read_bvh(&std::fs::read_to_string(&out).unwrap()).unwrap();
        assert_eq!(bvh.frames.len(), amc.frames.len());
        assert!((bvh.frame_time_s - 1.0 / 120.0).abs() < 1e-6, "CMU's 120 Hz by default");
        let n = amc.frames.len();
        let frames = [0, n / 2, n - 1];
        let map = asf_points_of_bvh(&asf, &bvh);
        if let Some(got) = bvhio(&out, &frames) {
            for &f in &frames {
                let ours = bone_world_positions_with(&asf, &amc.frames[f], amc.degrees);
                let theirs: Vec<[f64; 3]> =
                    got["positions"][f.to_string()].as_array().unwrap().iter().map(vec3).collect();
                assert_eq!(theirs.len(), bvh.joints.len());
                let extent = ours.iter().flatten().fold(1.0f64, |m, v| m.max(v.abs()));
                for (j, b) in theirs.iter().enumerate() {
                    let a = ours[map[j]];
                    for k in 0..3 {
                        assert!(
                            (a[k] - b[k]).abs() <= 1e-4 * extent,
                            "{amc_name} frame {f} joint {}: ASF {a:?}, bvhio {b:?}",
                            bvh.joints[j].name
                        );
                    }
                }
            }
        }
        // And back to ASF/AMC.
        let back = dir.path().join(format!("back_{amc_name}"));
        let status = Command::new(mocap_tests::binary("mocap")).arg("convert").arg(&out).arg(&back).status().unwrap();
        assert!(status.success(), "mocap convert back {amc_name}");
        let asf2 = read_asf(&std::fs::read_to_string(back.with_extension("asf")).unwrap()).unwrap();
        let amc2 = read_amc(&std::fs::read_to_string(&back).unwrap()).unwrap();
        let longest = asf.bones.iter().map(|b| b.length).fold(0.0, f64::max);
        let mut worst = 0.0f64;
        for (a, b) in amc.frames.iter().zip(&amc2.frames) {
            let pa = bone_world_positions_with(&asf, a, amc.degrees);
            let pb = bone_world_positions_with(&asf2, b, amc2.degrees);
            for (i, bone) in asf.bones.iter().enumerate() {
                let k = asf2.bone_index(&bone.name).unwrap();
                let d = (0..3).map(|c| (pa[i + 1][c] - pb[k + 1][c]).powi(2)).sum::<f64>().sqrt();
                worst = worst.max(d);
            }
        }
        assert!(worst <= 1e-6 * longest, "{amc_name}: ASF -> BVH -> ASF moved a bone end by {worst}");
        println!(
            "{amc_name}: ASF -> BVH (bvhio agrees) -> ASF: worst bone end {:.2e} of the longest bone",
            worst / longest
        );
    }
}
