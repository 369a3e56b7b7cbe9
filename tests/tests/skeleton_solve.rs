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
    let Scores { rms_mm, rms_deg, per_joint, worst_joint, lengths, lowest, .. } =
        score(&stage, &bvh, |f| stage.tick_time_s(first_tick + f as u64));
    for (name, (sq, n)) in &per_joint {
        println!("  {name:>12}: {:.2} mm RMS", (sq / *n as f64).sqrt() * 1e3);
    }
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

/// `mocap solve` of a take: the report (JSON) and the BVH read back.
/// A solved BVH scored against the simulator's truth, BVH frame `f` at stage time `time_of(f)`.
struct Scores {
    /// Joint centres against the true joints, RMS, mm.
    rms_mm: f64,
    /// Local joint rotations against the truth's parent^-1 * child, RMS, degrees.
    rms_deg: f64,
    /// Per joint: sum of squared position errors (m^2) and count.
    per_joint: std::collections::BTreeMap<String, (f64, usize)>,
    /// The largest position error (m) and where.
    worst_joint: (f64, String),
    /// Per BVH joint, the bone length to its parent in each frame, m.
    lengths: Vec<Vec<f64>>,
    /// Lowest ankle or toe joint, m.
    lowest: f64,
    /// Per BVH joint, its solved world position in each frame.
    solved: Vec<Vec<Point3<f64>>>,
}

fn score(stage: &mocap_sim::Stage, bvh: &mocap_engine::formats::bvh::Bvh, time_of: impl Fn(usize) -> f64) -> Scores {
    // BVH axes (y up) -> world axes (z up).
    let c = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2);
    let (mut sq_pos, mut n_pos, mut sq_ang, mut n_ang) = (0.0, 0usize, 0.0, 0usize);
    let mut s = Scores {
        rms_mm: 0.0,
        rms_deg: 0.0,
        per_joint: Default::default(),
        worst_joint: (0.0, String::new()),
        lengths: vec![Vec::new(); bvh.joints.len()],
        lowest: f64::INFINITY,
        solved: vec![Vec::new(); bvh.joints.len()],
    };
    for (f, row) in bvh.frames.iter().enumerate() {
        let truth = stage.pose(time_of(f));
        let world = world_transforms_of_row(bvh, row);
        for (k, joint) in bvh.joints.iter().enumerate() {
            let p = world_of_bvh(&world[k].1);
            s.solved[k].push(p);
            let Some(j) = JOINT_NAMES.iter().position(|n| *n == joint.name) else { continue };
            let e = (p - truth.joint_position(j)).norm();
            sq_pos += e * e;
            n_pos += 1;
            let pj = s.per_joint.entry(joint.name.clone()).or_default();
            pj.0 += e * e;
            pj.1 += 1;
            if e > s.worst_joint.0 {
                s.worst_joint = (e, format!("{} at frame {f}", joint.name));
            }
            if let Some(parent) = joint.parent {
                s.lengths[k].push((world[k].1 - world[parent].1).norm() / 100.0);
            }
            if ["l_ankle", "r_ankle", "l_toe", "r_toe"].contains(&joint.name.as_str()) {
                s.lowest = s.lowest.min(p.z);
            }
            // Local rotation (BVH axes -> world axes) against the truth's parent^-1 * child.
            let parent_world = match joint.parent {
                Some(pk) => UnitQuaternion::from_rotation_matrix(&world[pk].0),
                None => UnitQuaternion::identity(),
            };
            let local = c.inverse() * parent_world.inverse() * UnitQuaternion::from_rotation_matrix(&world[k].0) * c;
            let true_local = match stage.performer().joints()[j].parent {
                Some(tp) => truth.world_from_segment[tp].rotation.inverse() * truth.world_from_segment[j].rotation,
                None => truth.world_from_segment[j].rotation,
            };
            let a = (local.inverse() * true_local).angle();
            sq_ang += a * a;
            n_ang += 1;
        }
    }
    s.rms_mm = (sq_pos / n_pos as f64).sqrt() * 1e3;
    s.rms_deg = (sq_ang / n_ang as f64).sqrt().to_degrees();
    s
}

fn solve_take(dir: &Path, take: &Path, rom: &Path, name: &str) -> (Value, mocap_engine::formats::bvh::Bvh) {
    let bvh_path = dir.join(format!("{name}.bvh"));
    let out = Command::new(binary("mocap"))
        .arg("solve")
        .arg(take)
        .arg("--rom")
        .arg(rom)
        .args(["--markerset", "mocapd-sim-41", "--bvh"])
        .arg(&bvh_path)
        .arg("--json")
        .output()
        .unwrap();
    assert!(out.status.success(), "mocap solve failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    let bvh = read_bvh(&std::fs::read_to_string(&bvh_path).unwrap()).unwrap();
    assert_eq!(bvh.frames.len() as u64, report["frames"].as_u64().unwrap());
    (report, bvh)
}

/// Largest distance of a point from the mean of the points, m (0 for none).
fn spread(points: &[Point3<f64>]) -> f64 {
    if points.is_empty() {
        return 0.0;
    }
    let mean = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / points.len() as f64;
    points.iter().map(|p| (p.coords - mean).norm()).fold(0.0, f64::max)
}

/// Issue 5's acceptance on a walk with real contacts: the planted gait (`[sim] gait = "planted"`: each
/// stance foot flat and still on the floor), recorded by the daemon from a starting T-pose, with the
/// ROM take, solved by `mocap solve`. Against the simulator's truth: joint centres <= 5 mm RMS, local
/// joint rotations <= 2 deg RMS, bone lengths constant (1e-6 m: the BVH's decimals), foot slide
/// <= 2 mm during the contacts the solve found and during the true ones
/// (`Performer::stance_intervals`), the contacts found agreeing with the true ones frame by frame
/// (>= 90 % of foot-joint frames: the detector's speed average and hysteresis move each edge by a
/// frame or two, 2 of ~25 frames per stance), and no foot joint under the floor. The naive result
/// (joints straight on markers) is printed beside it and must be worse on both counts.
#[test]
fn planted_walk_solves_with_locked_feet() {
    const HOLD_S: f64 = 1.5;
    let tmp = tempfile::tempdir().unwrap();
    let rom = record(tmp.path(), "rom", "scenario = \"rom\"\n", "12");
    let take = record(tmp.path(), "planted", "gait = \"planted\"\n", "8");
    let (report, bvh) = solve_take(tmp.path(), &take, &rom, "planted");
    let config: mocap_sim::StageConfig = toml::from_str(&format!("{SIM}gait = \"planted\"\n")).unwrap();
    assert!((config.t_pose_s - HOLD_S).abs() < 1e-12);
    let stage = mocap_sim::Stage::new(config).unwrap();
    let first_tick = report["first_tick"].as_u64().unwrap();
    let time_of = |f: usize| stage.tick_time_s(first_tick + f as u64);
    let Scores { rms_mm, rms_deg, lengths, lowest, solved, .. } = score(&stage, &bvh, time_of);
    let bone_range = lengths
        .iter()
        .filter_map(|l| Some(l.iter().copied().reduce(f64::max)? - l.iter().copied().reduce(f64::min)?))
        .fold(0.0, f64::max);

    // True contacts in frames: a stance covers the frames whose time is inside it.
    let frames = bvh.frames.len();
    let stances = stage.performer().stance_intervals(HOLD_S, time_of(frames));
    // Foot joints the BVH has as joints (a fixed toe may be written as an End Site, which has no name).
    let joint_k = |name: &str| bvh.joints.iter().position(|j| j.name == name);
    let foot = [
        ("l_ankle", "l_toe", mocap_sim::performer::Side::Left),
        ("r_ankle", "r_toe", mocap_sim::performer::Side::Right),
    ];
    let mut true_contact = std::collections::BTreeMap::<&str, Vec<bool>>::new();
    let mut true_slide = 0.0f64;
    for (ankle, toe, side) in foot {
        let mut mask = vec![false; frames];
        for s in stances.iter().filter(|s| s.side == side) {
            let range: Vec<usize> = (0..frames).filter(|&f| time_of(f) >= s.start_s && time_of(f) <= s.end_s).collect();
            for &f in &range {
                mask[f] = true;
            }
            for k in [ankle, toe].into_iter().filter_map(joint_k) {
                let pts: Vec<Point3<f64>> = range.iter().map(|&f| solved[k][f]).collect();
                true_slide = true_slide.max(spread(&pts));
            }
        }
        for name in [ankle, toe].into_iter().filter(|n| joint_k(n).is_some()) {
            true_contact.insert(name, mask.clone());
        }
    }
    // Contacts the solve found, and their agreement with the truth per foot joint and frame.
    let mut found = std::collections::BTreeMap::<String, Vec<bool>>::new();
    let mut found_slide = 0.0f64;
    for c in report["contact_intervals"].as_array().unwrap() {
        let (name, start, end) =
            (c["joint"].as_str().unwrap(), c["start"].as_u64().unwrap() as usize, c["end"].as_u64().unwrap() as usize);
        let mask = found.entry(name.to_string()).or_insert_with(|| vec![false; frames]);
        for m in &mut mask[start..end.min(frames)] {
            *m = true;
        }
        if let Some(k) = joint_k(name) {
            let pts: Vec<Point3<f64>> = (start..end.min(frames)).map(|f| solved[k][f]).collect();
            found_slide = found_slide.max(spread(&pts));
        }
    }
    assert!(
        true_contact.len() >= 2,
        "the BVH lacks the ankles: {:?}",
        bvh.joints.iter().map(|j| &j.name).collect::<Vec<_>>()
    );
    let (mut agree, mut total, mut true_frames, mut found_frames) = (0usize, 0usize, 0usize, 0usize);
    for (name, truth) in &true_contact {
        let none = vec![false; frames];
        let got = found.get(*name).unwrap_or(&none);
        for (t, g) in truth.iter().zip(got) {
            agree += usize::from(t == g);
            total += 1;
            true_frames += usize::from(*t);
            found_frames += usize::from(*g);
        }
    }
    let agreement = agree as f64 / total as f64;
    let naive = &report["naive"];
    let naive_range = naive["bone_length_range_mm_max"].as_f64().unwrap();
    let naive_slide = naive["foot_slide_mm_max"].as_f64().unwrap();
    let solved_q = &report["solved"];
    println!(
        "planted walk, {frames} frames: joint centres {rms_mm:.2} mm RMS, rotations {rms_deg:.2} deg RMS, bone \
         range {:.2e} mm; {} true stances, {} contacts found; contact frames agree {:.1} % ({true_frames} true, \
         {found_frames} found); foot slide {:.2} mm in the found contacts ({:.2} mm by the report), {:.2} mm in \
         the true ones; lowest foot joint {lowest:.4} m",
        bone_range * 1e3,
        stances.len(),
        report["contacts"],
        100.0 * agreement,
        found_slide * 1e3,
        solved_q["foot_slide_mm_max"].as_f64().unwrap(),
        true_slide * 1e3
    );
    println!(
        "naive (joints on markers): bone length range {naive_range:.1} mm, foot slide {naive_slide:.1} mm; solved: \
         {:.2e} mm, {:.2} mm",
        solved_q["bone_length_range_mm_max"].as_f64().unwrap(),
        solved_q["foot_slide_mm_max"].as_f64().unwrap()
    );
    assert!(rms_mm <= 5.0, "joint centres {rms_mm:.2} mm RMS from truth");
    assert!(rms_deg <= 2.0, "joint rotations {rms_deg:.2} deg RMS from truth");
    assert!(bone_range < 1e-6, "a bone varies by {bone_range} m");
    assert!(lowest > -1e-3, "a foot joint at z = {lowest} m");
    assert_eq!(solved_q["frames_below_floor"].as_u64(), Some(0));
    assert!(found_slide <= 2e-3, "foot slide {found_slide} m during the contacts found");
    assert!(solved_q["foot_slide_mm_max"].as_f64().unwrap() <= 2.0);
    assert!(true_slide <= 2e-3, "foot slide {true_slide} m during the true contacts");
    assert!(agreement >= 0.9, "contacts found agree with the true ones in {agreement} of foot-joint frames");
    // Every true stance has a contact found for both its joints.
    assert!(report["contacts"].as_u64().unwrap() as usize >= 2 * stances.len(), "{} contacts", report["contacts"]);
    assert!(naive_range > 10.0 * solved_q["bone_length_range_mm_max"].as_f64().unwrap().max(0.1));
    assert!(naive_slide > found_slide * 1e3, "naive slide {naive_slide} mm not worse");
}

/// Issue 5 on real data: the lower-body Plug-in Gait walk `sample03_gait-pig.c3d` (SACR instead of
/// LPSI/RPSI, no heel markers, 50 Hz) and the pyCGM2 CGM2.4 walk
/// `sample00_Vicon_pyCGM2_CGM24_Walking01.c3d` (100 Hz), solved by `mocap solve` with the
/// plug-in-gait-lower-16 set (neither has upper-body markers; the heels the first lacks are left out of
/// the set, its SACR stands in for both PSIS). Neither file has a static trial, and neither walk starts still (the pelvis
/// moves at 1.3 m/s in its first frame), so the subject is calibrated from the walk itself
/// (`--static` naming the same file: every frame averaged in the body frame, see `mocap solve
/// --help`). What must hold: the solve succeeds; bones constant in the BVH (1e-6 m); thigh and shank
/// each 0.3-0.5 m and the leg (hip to ankle) 0.65-1.0 m, adult ranges (Winter, Biomechanics and Motor
/// Control of Human Movement, 4th ed., table 4.1: thigh 0.245 H, shank 0.246 H for statures
/// 1.4-2.0 m); and every heel strike of the file's EVENT group (Vicon's own gait events) begins a
/// contact of that foot found by the solve: one starting between 2 frames before the strike and
/// 0.2 s after it (the foot is flat, and so still, a tenth of a second or so after the heel lands).
#[test]
fn real_walks_solve_with_contacts_at_the_heel_strikes() {
    let Some(data) = mocap_engine::formats::require_reference_data() else { return };
    let tmp = tempfile::tempdir().unwrap();
    for name in ["sample03_gait-pig.c3d", "sample00_Vicon_pyCGM2_CGM24_Walking01.c3d"] {
        let path = data.join("c3d").join(name);
        let bvh_path = tmp.path().join(format!("{name}.bvh"));
        let out = Command::new(binary("mocap"))
            .arg("solve")
            .arg(&path)
            .arg("--static")
            .arg(&path)
            .args(["--markerset", "plug-in-gait-lower-16", "--bvh"])
            .arg(&bvh_path)
            .arg("--json")
            .output()
            .unwrap();
        assert!(out.status.success(), "{name}: mocap solve failed: {}", String::from_utf8_lossy(&out.stderr));
        let report: Value = serde_json::from_slice(&out.stdout).unwrap();
        let bvh = read_bvh(&std::fs::read_to_string(&bvh_path).unwrap()).unwrap();
        let rate = report["rate_hz"].as_f64().unwrap();
        // Bone lengths: constant, and the legs an adult's.
        let mut lengths: std::collections::BTreeMap<String, (f64, f64)> = Default::default();
        for row in &bvh.frames {
            let world = world_transforms_of_row(&bvh, row);
            for (k, joint) in bvh.joints.iter().enumerate() {
                if let Some(parent) = joint.parent {
                    let l = (world[k].1 - world[parent].1).norm() / 100.0;
                    let e = lengths.entry(joint.name.clone()).or_insert((f64::INFINITY, f64::NEG_INFINITY));
                    *e = (e.0.min(l), e.1.max(l));
                }
            }
        }
        for (joint, (lo, hi)) in &lengths {
            assert!(hi - lo < 1e-6, "{name}: bone to {joint} varies by {} m", hi - lo);
        }
        let len = |j: &str| lengths[j].0;
        for side in ["l", "r"] {
            let (thigh, shank) = (len(&format!("{side}_knee")), len(&format!("{side}_ankle")));
            println!("{name}: {side} thigh {thigh:.3} m, shank {shank:.3} m, leg {:.3} m", thigh + shank);
            assert!((0.3..0.5).contains(&thigh) && (0.3..0.5).contains(&shank), "{name}: {side} leg {thigh} {shank}");
            assert!((0.65..1.0).contains(&(thigh + shank)), "{name}: {side} leg {}", thigh + shank);
        }
        // Heel strikes from the file's events (`mocap inspect --json`: "Left Foot Strike @ 0.570 s"),
        // frames counted from the file's first frame.
        let inspect = Command::new(binary("mocap")).args(["inspect", "--json"]).arg(&path).output().unwrap();
        let info: Value = serde_json::from_slice(&inspect.stdout).unwrap();
        let c3d = mocap_engine::formats::c3d::read_c3d(&std::fs::read(&path).unwrap()).unwrap();
        let first = f64::from(c3d.first_frame);
        let contacts = report["contact_intervals"].as_array().unwrap();
        let mut strikes = 0;
        for e in info["events"].as_array().unwrap() {
            let e = e.as_str().unwrap();
            let Some((what, at)) = e.split_once(" @ ") else { continue };
            let Some(side) = what.strip_suffix(" Foot Strike") else { continue };
            let t: f64 = at.trim_end_matches(" s").parse().unwrap();
            let frame = (t * rate).round() - (first - 1.0);
            if frame < 2.0 || frame > bvh.frames.len() as f64 - 0.2 * rate {
                continue; // too near an end of the take to judge
            }
            strikes += 1;
            let prefix = if side == "Left" { "l_" } else { "r_" };
            let hit = contacts.iter().find(|c| {
                let start = c["start"].as_f64().unwrap();
                c["joint"].as_str().unwrap().starts_with(prefix) && start >= frame - 2.0 && start <= frame + 0.2 * rate
            });
            println!("{name}: {e} (frame {frame}): contact {hit:?}");
            assert!(hit.is_some(), "{name}: no {side} contact begins at the heel strike at frame {frame}");
        }
        assert!(strikes >= 3, "{name}: only {strikes} heel strikes to check");
    }
}
