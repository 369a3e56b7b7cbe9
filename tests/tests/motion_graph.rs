#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]
//! Blending and motion graphs (issue 9 items 4 and 5) on the reference walk clips: the blend's seam
//! test, the fast graph build against the full matrix, walking a path, and the `mocap blend` /
//! `mocap graph` commands, with every output opened by bvhio.
//!
//! Units: the Bandai clips are in cm (data README), so the 0.3 m path tolerance is 30 units.
//! The CMU cgspeed clip keeps the CMU ASF unit, 1/0.45 inch = 5.64 cm (its thigh, 7.3 units, is
//! then 41 cm), so 0.3 m would be 5.3 units; the path test runs on the Bandai clips.

use std::collections::HashSet;
use std::path::Path;
use std::process::Command;

use mocap_engine::formats::bvh::{joint_world_positions, read_bvh, write_bvh, Bvh};
use mocap_engine::formats::require_reference_data;
use mocap_engine::motion::blend::{
    blend, check_seam, max_frame_step, max_limits, max_velocity_change, move_on_floor, BlendMetric, BlendOptions,
};
use mocap_engine::motion::graph::{
    brute_force_transitions, build_graph, find_transitions, variants, walk, FloorPath, GraphOptions, WalkOptions,
};
use mocap_engine::motion::metric::{body_points, ClipCloud, FloorTransform};
use mocap_tests::{binary, python_script, reference_python};

fn reference(name: &str) -> Option<Bvh> {
    let dir = require_reference_data()?;
    Some(read_bvh(&std::fs::read_to_string(dir.join("bvh").join(name)).unwrap()).unwrap())
}

fn height(b: &Bvh) -> f64 {
    let p = joint_world_positions(b, 0);
    p.iter().map(|q| q[1]).fold(f64::NEG_INFINITY, f64::max) - p.iter().map(|q| q[1]).fold(f64::INFINITY, f64::min)
}

fn write(b: &Bvh, path: &Path) {
    let mut bytes = Vec::new();
    write_bvh(&mut bytes, b, 6).unwrap();
    std::fs::write(path, bytes).unwrap();
}

/// bvhio opens `path` with the same joints and frame count (skipped without bvhio, except in CI).
fn bvhio_opens(path: &Path, b: &Bvh) {
    let Some(py) = reference_python("bvhio") else { return };
    let n = b.frames.len();
    let out = Command::new(py)
        .arg(python_script("check_bvh.py"))
        .arg(path)
        .args([0, n / 2, n - 1].iter().map(ToString::to_string))
        .output()
        .unwrap();
    assert!(out.status.success(), "bvhio cannot open {}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"].as_u64(), Some(n as u64));
    assert_eq!(v["joints"].as_array().unwrap().len(), b.joints.len());
}

/// The seam test over `seam` (output frames): every point's frame-to-frame velocity change
/// there against (lax) the largest frame-to-frame position step of that point in the source clips and
/// (strict) the largest frame-to-frame velocity change of that point in the source clips.
fn seam_ratios(out: &Bvh, seam: std::ops::Range<usize>, sources: &[&Bvh]) -> (f64, f64) {
    let mut step = max_frame_step(sources[0]);
    let mut accel = max_velocity_change(sources[0]);
    for s in &sources[1..] {
        step = max_limits(&step, &max_frame_step(s));
        accel = max_limits(&accel, &max_velocity_change(s));
    }
    let strict = check_seam(out, seam.clone(), &accel);
    println!(
        "  seam {seam:?}: strict worst {:.4} (ratio - 1 = {:.2e}) at {} frame {}",
        strict.worst_ratio,
        strict.worst_ratio - 1.0,
        strict.worst_point,
        strict.worst_frame
    );
    (check_seam(out, seam, &step).worst_ratio, strict.worst_ratio)
}

#[test]
fn blend_with_a_time_shifted_moved_copy_is_exact() {
    // B is frames 60.. of the same walk, moved 1.5 m and turned 40 degrees: the least dissimilar
    // point is where both show the same original frame, the alignment undoes the move, and the output
    // is the original walk.
    let Some(walk) = reference("bandai1_walk_normal_001.bvh") else { return };
    let a = variants::split(&walk, 0..130);
    let moved = FloorTransform { theta: 40f64.to_radians(), x: 150.0, z: -80.0 };
    let b = move_on_floor(&variants::split(&walk, 60..195), &moved).unwrap();
    let out = blend(&a, &b, &BlendOptions::new(10)).unwrap();
    let r = &out.report;
    println!("{r:?}");
    let h = height(&walk);
    // Zero up to rounding (Euler round trips, 1e-13 relative): 1e-6 of the body's height.
    assert!(r.point_cloud_rms < 1e-6 * h, "dissimilarity {}", r.point_cloud_rms);
    assert_eq!(r.b_frame + 1 - r.window + 60, r.a_frame, "the same original frame");
    assert_eq!(out.motion.frames.len(), walk.frames.len());
    let keep = body_points(&walk);
    let mut worst = 0.0f64;
    for f in 0..walk.frames.len() {
        let (p, q) = (joint_world_positions(&walk, f), joint_world_positions(&out.motion, f));
        for &n in &keep {
            worst = worst.max((0..3).map(|m| (p[n][m] - q[n][m]).abs()).fold(0.0, f64::max));
        }
    }
    // Same bound: the blend of two identical poses is that pose.
    assert!(worst < 1e-6 * h, "output differs from the original walk by {worst}");
}

#[test]
fn blend_seams_are_continuous_on_reference_clips() {
    let dir = tempfile::tempdir().unwrap();
    for (name, a_range, b_range, k) in
        // Windows: CMU 40 frames (1/3 s at 120 fps); Bandai 15 frames (1/2 s at 30 fps). At 10 Bandai
        // frames the blend's own acceleration (the weight's second difference times the aligned
        // clips' difference, plus twice its slope times their velocity difference) adds up to 7 % to
        // the clips' largest velocity change; at 15 it stays within it.
        [("cmu_131_01.bvh", 0..560, 600..994, 40), ("bandai1_walk_normal_001.bvh", 0..110, 125..195, 15)]
    {
        let Some(clip) = reference(name) else { return };
        let a = variants::split(&clip, a_range);
        let b = move_on_floor(&variants::split(&clip, b_range), &FloorTransform { theta: -1.1, x: -40.0, z: 25.0 })
            .unwrap();
        for metric in [BlendMetric::PointCloud, BlendMetric::Dof] {
            let mut opts = BlendOptions::new(k);
            opts.metric = metric;
            let out = blend(&a, &b, &opts).unwrap();
            let (ratio, strict) = seam_ratios(&out.motion, out.report.seam.clone(), &[&a, &b]);
            println!(
                "{name} {metric:?}: A {} -> B {}, rms {:.3}, dof {:.1}: seam velocity change / largest step {ratio:.3}, \
                 / largest velocity change {strict:.3}",
                out.report.a_frame, out.report.b_frame, out.report.point_cloud_rms, out.report.dof_distance
            );
            assert!(ratio <= 1.0, "{name} {metric:?}: velocity discontinuity {ratio} of the clips' largest step");
            // The criterion: no velocity change at the seam larger than the clips' own largest
            // frame-to-frame velocity change, per point. The convex part of the blend ((1 - w) A'' +
            // w B'') is within it by construction; what the blend adds must keep it there. 1e-9 of
            // slack only for rounding: the frames after the seam are B's, rewritten by the Euler
            // continuity pass (1e-13 relative round trips), and B's own largest change can be there.
            assert!(strict <= 1.0 + 1e-9, "{name} {metric:?}: seam velocity change {strict} of the clips' largest");
            assert_eq!(out.motion.frames.len(), out.report.a_frame + k + (b.frames.len() - out.report.b_frame - 1));
            let path = dir.path().join(format!("blend_{metric:?}_{name}"));
            write(&out.motion, &path);
            bvhio_opens(&path, &out.motion);
        }
    }
}

fn bandai_variants(walk: &Bvh) -> Vec<Bvh> {
    let mut v = vec![walk.clone()];
    for turn in [20.0, -20.0, 40.0, -40.0] {
        v.push(variants::curved(walk, turn).unwrap());
    }
    v.push(variants::time_scaled(walk, 0.9).unwrap());
    v.push(variants::time_scaled(walk, 1.1).unwrap());
    v
}

fn key(t: &mocap_engine::motion::graph::Transition) -> (usize, usize, usize, usize) {
    (t.from_clip, t.from_frame, t.to_clip, t.to_frame)
}

#[test]
fn fast_build_finds_every_minimum_of_the_full_matrix() {
    let Some(walk) = reference("bandai1_walk_normal_001.bvh") else { return };
    let Some(cmu) = reference("cmu_131_01.bvh") else { return };
    let cmu_set =
        vec![variants::split(&cmu, 250..800), variants::time_scaled(&variants::split(&cmu, 500..900), 1.15).unwrap()];
    for (what, clips, k, threshold) in [
        ("bandai", bandai_variants(&walk), 10, 2.0),
        ("bandai", bandai_variants(&walk), 10, 4.0),
        ("cmu", cmu_set, 40, 0.03 * height(&cmu)),
    ] {
        let clouds: Vec<ClipCloud> = clips.iter().map(ClipCloud::body).collect();
        let opts = GraphOptions::new(k, threshold);
        let (fast, stats) = find_transitions(&clouds, &opts, &mut |_| {}).unwrap();
        let brute = brute_force_transitions(&clouds, &opts).unwrap();
        let f: HashSet<_> = fast.iter().map(key).collect();
        let b: HashSet<_> = brute.iter().map(key).collect();
        println!(
            "{what} threshold {threshold:.3}: {} minima by the full matrix, {} by the fast build; exact cells {:.3} of the full matrix",
            b.len(),
            f.len(),
            stats.fine_cells as f64 / stats.full_cells as f64
        );
        // Recall 1 (every minimum found) and precision 1 (every one found is a true minimum).
        assert!(b.len() > 10, "a test with real transitions");
        assert_eq!(b.difference(&f).count(), 0, "missed: {:?}", b.difference(&f).take(5).collect::<Vec<_>>());
        assert_eq!(f.difference(&b).count(), 0, "extra: {:?}", f.difference(&b).take(5).collect::<Vec<_>>());
        for t in &fast {
            assert!(t.cost < threshold);
        }
    }
}

#[test]
fn graph_walk_follows_a_path_with_continuous_transitions() {
    let Some(walk_clip) = reference("bandai1_walk_normal_001.bvh") else { return };
    let clips = bandai_variants(&walk_clip);
    // A 15-frame (1/2 s) blend window, as in the Bandai blend test above: at 10 frames the strict
    // seam ratio below reaches 1.21.
    let graph = build_graph(&clips, &[], &GraphOptions::new(15, 3.0), &mut |_| {}).unwrap();
    println!("{:?}", graph.stats);
    assert!(graph.stats.transition_edges > 0);
    // 4 m straight, a 90-degree arc of radius 4 m, 3 m straight (cm).
    let mut pts = vec![[0.0, 0.0], [0.0, 400.0]];
    for s in 1..=18 {
        let a = (s as f64 * 5.0).to_radians();
        pts.push([400.0 - 400.0 * a.cos(), 400.0 + 400.0 * a.sin()]);
    }
    pts.push([700.0, 800.0]);
    let path = FloorPath::new(pts).unwrap();
    let w = walk(&graph, &clips, &path, &WalkOptions::default()).unwrap();
    let r = &w.report;
    println!(
        "walk: {} frames, {} transitions, max deviation {:.1} cm, mean {:.1} cm, travelled {:.0} of {:.0}",
        r.frames, r.transitions, r.max_deviation, r.mean_deviation, r.travelled, r.path_length
    );
    assert!(r.reached_end);
    assert!(r.transitions > 0);
    // 0.3 m in the Bandai clips' cm.
    assert!(r.max_deviation <= 30.0, "deviation {} cm", r.max_deviation);
    let sources: Vec<&Bvh> = clips.iter().collect();
    let mut worst = (0.0f64, 0.0f64);
    for s in &r.seams {
        let (ratio, strict) = seam_ratios(&w.motion, s.0..s.1, &sources);
        worst = (worst.0.max(ratio), worst.1.max(strict));
    }
    println!("seams: worst velocity change / largest step {:.3}, / largest velocity change {:.3}", worst.0, worst.1);
    assert!(worst.0 <= 1.0, "a transition with a velocity discontinuity: {}", worst.0);
    // The criterion, as in the blend test (1e-9 for rounding: the walk's clip frames are moved
    // on the floor, the sources are not).
    assert!(worst.1 <= 1.0 + 1e-9, "a transition with a velocity change {} of the clips' largest", worst.1);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("walk.bvh");
    write(&w.motion, &out);
    bvhio_opens(&out, &w.motion);
}

fn mocap(args: &[std::ffi::OsString]) -> std::process::Output {
    Command::new(binary("mocap")).args(args).output().unwrap()
}

fn os(v: &[&dyn AsRef<std::ffi::OsStr>]) -> Vec<std::ffi::OsString> {
    v.iter().map(|s| s.as_ref().to_os_string()).collect()
}

fn one_error_line(o: &std::process::Output, what: &str) {
    assert_eq!(o.status.code(), Some(1), "{what}: exit status");
    let err = String::from_utf8_lossy(&o.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("mocap: error: ")).collect();
    assert_eq!(lines.len(), 1, "{what}: {err}");
    println!("{what}: {}", lines[0]);
}

#[test]
fn cli_blend_graph_build_and_walk() {
    let Some(walk_clip) = reference("bandai1_walk_normal_001.bvh") else { return };
    let Some(cmu) = reference("cmu_131_01.bvh") else { return };
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    write(&variants::split(&walk_clip, 0..110), &p("a.bvh"));
    write(&variants::split(&walk_clip, 125..195), &p("b.bvh"));
    write(&cmu, &p("cmu.bvh"));

    let o = mocap(&os(&[&"blend", &p("a.bvh"), &p("b.bvh"), &p("ab.bvh"), &"--window", &"10", &"--json"]));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    println!("blend report: {v}");
    assert_eq!(v["window"], 10);
    assert_eq!(v["seam_continuous"], true);
    let out = read_bvh(&std::fs::read_to_string(p("ab.bvh")).unwrap()).unwrap();
    assert_eq!(out.frames.len() as u64, v["output_frames"].as_u64().unwrap());
    bvhio_opens(&p("ab.bvh"), &out);

    // Errors: one line each, exit 1.
    one_error_line(&mocap(&os(&[&"blend", &p("a.bvh"), &p("cmu.bvh"), &p("x.bvh")])), "different skeletons");
    one_error_line(
        &mocap(&os(&[&"blend", &p("a.bvh"), &p("b.bvh"), &p("x.bvh"), &"--window", &"500"])),
        "window too long",
    );
    one_error_line(&mocap(&os(&[&"blend", &p("a.bvh"), &p("missing.bvh"), &p("x.bvh")])), "missing file");

    let clips = bandai_variants(&walk_clip);
    let mut args: Vec<std::ffi::OsString> = os(&[&"graph", &"build"]);
    for (n, c) in clips.iter().enumerate() {
        let path = p(&format!("clip{n}.bvh"));
        write(c, &path);
        args.push(path.into_os_string());
    }
    args.extend(os(&[&"--out", &p("g.json"), &"--threshold", &"3", &"--window", &"10", &"--json"]));
    let o = mocap(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["stats"]["transition_edges"].as_u64().unwrap() > 0);
    let g: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p("g.json")).unwrap()).unwrap();
    assert_eq!(g["window"], 10);
    assert_eq!(g["threshold"], 3.0);
    assert_eq!(g["clips"].as_array().unwrap().len(), clips.len());
    assert!(g["edges"].as_array().unwrap().iter().any(|e| e["kind"] == "transition"));

    std::fs::write(p("path.csv"), "x,z\n0,0\n0,400\n200,700\n").unwrap();
    let o = mocap(&os(&[&"graph", &"walk", &p("g.json"), &"--path", &p("path.csv"), &p("walk.bvh"), &"--json"]));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    println!("walk report: {v}");
    assert_eq!(v["reached_end"], true);
    // 0.3 m in cm.
    assert!(v["max_deviation"].as_f64().unwrap() <= 30.0);
    let out = read_bvh(&std::fs::read_to_string(p("walk.bvh")).unwrap()).unwrap();
    bvhio_opens(&p("walk.bvh"), &out);

    std::fs::write(p("bad.csv"), "x,z\n0,0\n1,zz\n").unwrap();
    one_error_line(&mocap(&os(&[&"graph", &"walk", &p("g.json"), &"--path", &p("bad.csv"), &p("w.bvh")])), "bad CSV");
    std::fs::write(p("nohead.csv"), "0,0\n1,1\n").unwrap();
    one_error_line(
        &mocap(&os(&[&"graph", &"walk", &p("g.json"), &"--path", &p("nohead.csv"), &p("w.bvh")])),
        "no header",
    );
    one_error_line(
        &mocap(&os(&[&"graph", &"walk", &p("a.bvh"), &"--path", &p("path.csv"), &p("w.bvh")])),
        "not a graph",
    );
    one_error_line(
        &mocap(&os(&[&"graph", &"build", &p("a.bvh"), &p("cmu.bvh"), &"--out", &p("g2.json")])),
        "mixed skeletons",
    );
}
