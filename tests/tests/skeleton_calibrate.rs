//! Marker sets, joint centres and subject calibration against the simulator's truth.
//!
//! The simulator's marker set file (`mocapd-sim-41`) must match the simulated performer; every
//! joint-centre method is measured against the simulator's true joint centres on the T-pose, the walk
//! and the range-of-motion trial; the nearly collinear (straight arm) interpolation on a synthetic arm;
//! and a subject calibrated from the simulated T-pose (noise-free, then with 0.5 mm of seeded noise)
//! against the simulator's skeleton and marker offsets.

use mocap_engine::skeleton::centres::{
    self, fit_functional_centres, joint_centres, joint_centres_detailed, FunctionalCentres, Measurements,
};
use mocap_engine::skeleton::markerset::MarkerSet;
use mocap_engine::skeleton::subject::{calibrate_subject, SubjectError};
use mocap_sim::performer::{Performer, Pose, JOINT_NAMES};
use nalgebra::{Point3, Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};

type Frames = Vec<Vec<Option<Point3<f64>>>>;

fn performer() -> Performer {
    Performer::new(0.007, 1.2)
}

fn sim_set() -> MarkerSet {
    match MarkerSet::builtin("mocapd-sim-41") {
        Some(set) => set,
        None => panic!("the shipped simulator set does not parse"),
    }
}

fn frames(p: &Performer, poses: &[Pose]) -> Frames {
    poses.iter().map(|pose| p.marker_positions(pose).into_iter().map(Some).collect()).collect()
}

fn noisy(frames: &Frames, sigma: f64, seed: u64) -> Frames {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    // Box-Muller: one standard normal from two uniforms.
    let mut gauss = move || -> f64 {
        let (u1, u2): (f64, f64) = (rng.gen_range(f64::EPSILON..1.0), rng.gen());
        sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    };
    frames.iter().map(|f| f.iter().map(|p| p.map(|p| p + Vector3::new(gauss(), gauss(), gauss()))).collect()).collect()
}

fn measurements(p: &Performer) -> Measurements {
    Measurements { values: mocap_sim::measure::measurements(p) }
}

/// Walk poses: 10 s at 30 Hz (more than a stride cycle several times over).
fn walk(p: &Performer) -> Vec<Pose> {
    (0..300).map(|k| p.pose(k as f64 / 30.0)).collect()
}

/// Range-of-motion poses: 20 s at 30 Hz (every joint's period is 1.6 to 6.7 s).
fn rom(p: &Performer) -> Vec<Pose> {
    (0..600).map(|k| p.rom_pose(k as f64 / 30.0)).collect()
}

/// Per joint RMS distance of the centres from the truth, m (NaN where never placed).
fn rms_per_joint(centres: &Frames, poses: &[Pose]) -> Vec<f64> {
    (0..JOINT_NAMES.len())
        .map(|j| {
            let (mut s, mut n) = (0.0, 0usize);
            for (c, pose) in centres.iter().zip(poses) {
                if let Some(c) = c[j] {
                    s += (c - pose.joint_position(j)).norm_squared();
                    n += 1;
                }
            }
            if n == 0 {
                f64::NAN
            } else {
                (s / n as f64).sqrt()
            }
        })
        .collect()
}

/// The shipped file is the simulator's set: same joints (names, parents, T-pose centres), same
/// markers (names, segments, T-pose centres, in the simulator's order), same measurements. 1e-6 m:
/// the file stores the templates rounded to 1e-9 m.
#[test]
fn sim_set_file_matches_the_simulator() {
    let p = performer();
    let set = sim_set();
    let t = p.t_pose();
    assert_eq!(set.joints.len(), p.joints().len());
    for (i, (spec, joint)) in set.joints.iter().zip(p.joints()).enumerate() {
        assert_eq!(spec.name, joint.name);
        assert_eq!(spec.parent.as_deref(), joint.parent.map(|q| JOINT_NAMES[q]), "{}", spec.name);
        let d = (Vector3::from(spec.template_m) - t.joint_position(i).coords).norm();
        assert!(d < 1e-6, "joint {} template off by {d}", spec.name);
    }
    assert_eq!(set.markers.len(), p.markers().len());
    for (spec, (m, pos)) in set.markers.iter().zip(p.markers().iter().zip(p.marker_positions(&t))) {
        assert_eq!(spec.name, m.name);
        assert_eq!(spec.segment, JOINT_NAMES[m.segment], "{}", m.name);
        let d = (Vector3::from(spec.template_m) - pos.coords).norm();
        assert!(d < 1e-6, "marker {} template off by {d} m: regenerate the file from the simulator", m.name);
    }
    for (k, v) in mocap_sim::measure::measurements(&p) {
        let file = set.measurements.get(&k).copied().unwrap_or(f64::NAN);
        assert!((file - v).abs() < 1e-6, "measurement {k}: file {file}, simulator {v}");
    }
}

/// Every method against the simulator's true joint centres, noise-free.
///
/// Exact by construction (1e-6 m, rounding of the templates): the cluster joints (rigid with their
/// markers: pelvis, spine, chest, neck, head, head_end, toes; clavicles in the walk, where they do not
/// move), the wrists (midpoint of markers placed symmetrically about the joint) and, given exact hips,
/// the knees and ankles (the chord's right angle and plane hold exactly for the simulator's markers).
/// Not exact, with the reason for each tolerance in the assertions below.
#[test]
fn joint_centres_against_the_simulator() {
    let p = performer();
    let set = sim_set();
    let meas = measurements(&p);
    let rom_poses = rom(&p);
    let functional = fit_functional_centres(&set, &frames(&p, &rom_poses)).unwrap();
    assert!(functional.failures.is_empty(), "{:?}", functional.failures);
    for f in &functional.fits {
        println!(
            "functional {:<11} residual {:.3} mm  centre s.e. {:.4} mm  condition {:.1e}  frames {}",
            f.joint,
            f.rms_residual_m * 1e3,
            f.centre_sd_m * 1e3,
            f.condition,
            f.frames_used
        );
    }
    let walk_poses = walk(&p);
    let t_poses = vec![p.t_pose()];
    let t_rms = rms_per_joint(&joint_centres(&set, &meas, &functional, &frames(&p, &t_poses)), &t_poses);
    let walk_frames = frames(&p, &walk_poses);
    let started = std::time::Instant::now();
    let seq = joint_centres_detailed(&set, &meas, &functional, &walk_frames);
    println!(
        "joint centres of the walk: {:.1} us per frame (release)",
        started.elapsed().as_secs_f64() * 1e6 / walk_frames.len() as f64
    );
    let w_rms = rms_per_joint(&seq.centres, &walk_poses);
    let r_rms = rms_per_joint(&joint_centres(&set, &meas, &functional, &frames(&p, &rom_poses)), &rom_poses);
    println!("joint          method        T-pose mm   walk mm    ROM mm");
    for j in 0..JOINT_NAMES.len() {
        println!(
            "{:<14} {:<12} {:>9.3} {:>9.3} {:>9.3}",
            JOINT_NAMES[j],
            seq.info[j].method,
            t_rms[j] * 1e3,
            w_rms[j] * 1e3,
            r_rms[j] * 1e3
        );
    }
    for (j, name) in JOINT_NAMES.iter().enumerate() {
        assert!(seq.info[j].placed == walk_poses.len(), "{name} not placed in every walk frame");
        let side = |n: &str| n.trim_start_matches("l_").trim_start_matches("r_").to_string();
        let (t_tol, w_tol, r_tol) = match side(name).as_str() {
            // Rigid clusters and midpoints: exact up to the 1e-9 m template rounding.
            "pelvis" | "spine" | "chest" | "neck" | "head" | "head_end" | "toe" | "wrist" => (1e-6, 1e-6, 1e-6),
            // The clavicles are rigid on the chest in the T-pose and the walk; the range of motion
            // turns them +-6 deg, which moves the joint (3 cm from the chest's origin) by up to 3 mm.
            "clavicle" => (1e-6, 1e-6, 4e-3),
            // Functional hips: the thigh markers move exactly on spheres in the pelvis frame, so the
            // fit is exact up to Gauss-Newton convergence (0.1 mm is generous).
            "hip" => (1e-4, 1e-4, 1e-4),
            // Chord from the functional hip: exact, inheriting the hip's error.
            "knee" | "ankle" => (2e-4, 2e-4, 2e-4),
            // The elbow marker sits 5 mm proximal of the elbow's joint line on the flexion axis:
            // a marker-based centre lands 5 mm proximal (the hinge plane itself is exact); 6 mm
            // allows for the shoulder's functional error carried into the hinge plane.
            "elbow" => (6e-3, 6e-3, 7e-3),
            // Functional shoulders, fitted in the chest's frame turned by the clavicle marker's swing
            // (the range of motion turns the clavicles +-6 deg): the clavicle's twist about its own
            // marker direction is not observable, which leaves a 0.5 mm fit residual and a centre
            // 1.2 to 1.5 mm off; 2.5 mm, and 3 mm in the ROM where the clavicles move.
            "shoulder" => (2.5e-3, 2.5e-3, 3e-3),
            // The hand's end site rides on a cluster of the wrist centre, the finger marker and the
            // two wrist-bar markers (which are on the forearm): when the wrist turns (5 deg in the
            // walk, +-20 in the ROM) the rigid fit is a compromise between the two segments.
            "hand" => (1e-6, 8e-3, 25e-3),
            other => panic!("no tolerance for {other}"),
        };
        assert!(t_rms[j] <= t_tol, "{name}: T-pose RMS {} mm > {} mm", t_rms[j] * 1e3, t_tol * 1e3);
        assert!(w_rms[j] <= w_tol, "{name}: walk RMS {} mm > {} mm", w_rms[j] * 1e3, w_tol * 1e3);
        assert!(r_rms[j] <= r_tol, "{name}: ROM RMS {} mm > {} mm", r_rms[j] * 1e3, r_tol * 1e3);
    }
    let all: f64 = (w_rms.iter().map(|r| r * r).sum::<f64>() / w_rms.len() as f64).sqrt();
    println!("all joints, walk: RMS {:.3} mm", all * 1e3);
    // The goal downstream: joint centres within 5 mm RMS of the truth.
    assert!(all < 5e-3, "{all}");
}

/// Hip regressions (Harrington 2007, Davis 1991) against the functional fit on the simulator's T-pose.
/// The simulated pelvis is capsules, not bone, so a regression made on MRI of real pelves is only
/// expected to land within a few cm (Harrington reports 5 mm per axis on real pelves); the functional
/// fit is exact (0.1 mm).
#[test]
fn hip_regression_versus_functional() {
    let p = performer();
    let meas = measurements(&p);
    let t_poses = vec![p.t_pose()];
    let t_frames = frames(&p, &t_poses);
    let sim = sim_set();
    let pig = MarkerSet::builtin("plug-in-gait-39").unwrap();
    let functional = fit_functional_centres(&sim, &frames(&p, &rom(&p))).unwrap();
    let (lh, rh) = (
        JOINT_NAMES.iter().position(|n| *n == "l_hip").unwrap(),
        JOINT_NAMES.iter().position(|n| *n == "r_hip").unwrap(),
    );
    let err = |c: &Frames, j: usize| (c[0][j].unwrap() - t_poses[0].joint_position(j)).norm();
    let harrington = joint_centres(&sim, &meas, &FunctionalCentres::none(), &t_frames);
    // The PiG set falls back to Davis; its markers are the simulator's minus LMT5/RMT5.
    let pig_frames: Frames =
        t_frames.iter().map(|f| pig.markers.iter().map(|m| f[sim.marker_index(&m.name).unwrap()]).collect()).collect();
    let davis = joint_centres(&pig, &meas, &FunctionalCentres::none(), &pig_frames);
    let func = joint_centres(&sim, &meas, &functional, &t_frames);
    for (name, j) in [("l_hip", lh), ("r_hip", rh)] {
        let (h, d, f) = (err(&harrington, j), err(&davis, j), err(&func, j));
        println!("{name}: Harrington {:.1} mm, Davis {:.1} mm, functional {:.4} mm", h * 1e3, d * 1e3, f * 1e3);
        assert!(h < 0.04 && d < 0.04, "regressions beyond a few cm");
        assert!(f < 1e-4);
    }
}

/// A synthetic arm that straightens (flexion 40 -> 0 deg, held straight, then 0 -> 40) while the upper
/// arm swings, with 0.5 mm of seeded marker noise. Per frame, the hinge's normal is noise near the
/// straight arm; over the sequence it is interpolated in the upper arm's frame, so the elbow centre
/// stays within 2 mm (4 noise sigmas) and its direction is continuous.
#[test]
fn collinear_interpolation_through_a_straight_arm() {
    let text = r#"
name = "arm"
description = "synthetic arm"
[[joint]]
name = "sh"
kind = "root"
template = [0.0, 0.0, 1.4]
centre = { method = "marker", marker = "SH" }
[[joint]]
name = "el"
parent = "sh"
kind = "hinge"
axis = [0.0, 0.0, 1.0]
template = [0.0, 0.3, 1.4]
centre = { method = "hinge", marker = "ELB", proximal = "sh", distal = "wr", distance = { elbow_width = 0.5 }, side = -1.0, frame = ["sh", "ELB", "UPA"] }
[[joint]]
name = "wr"
parent = "el"
kind = "fixed"
template = [0.0, 0.55, 1.4]
centre = { method = "marker", marker = "WR" }
[[marker]]
name = "SH"
segment = "sh"
template = [0.0, 0.0, 1.4]
[[marker]]
name = "UPA"
segment = "sh"
template = [-0.05, 0.15, 1.45]
[[marker]]
name = "ELB"
segment = "sh"
template = [0.0, 0.3, 1.46]
[[marker]]
name = "WR"
segment = "el"
template = [0.0, 0.55, 1.4]
"#;
    let set = MarkerSet::parse(text).unwrap();
    let meas = Measurements::from_pairs([("elbow_width", 0.12)]);
    let n = 240;
    let mut truth = Vec::new();
    let mut clean: Frames = Vec::new();
    for k in 0..n {
        let s = k as f64 / (n - 1) as f64;
        // 40 deg -> 0 over the first third, straight through the middle third, back to 40.
        let ramp = if s < 1.0 / 3.0 {
            1.0 - 3.0 * s
        } else if s < 2.0 / 3.0 {
            0.0
        } else {
            3.0 * s - 2.0
        };
        let flex = 40f64.to_radians() * ramp;
        let upper = Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(1.0, 0.2, 0.3)), 0.8 * s);
        let sh = Point3::new(0.1 * s, 0.0, 1.4);
        let el = sh + upper * Vector3::new(0.0, 0.3, 0.0);
        let fore = upper * Rotation3::from_axis_angle(&Vector3::z_axis(), flex);
        let wr = el + fore * Vector3::new(0.0, 0.25, 0.0);
        let elb = el + upper * Vector3::new(0.0, 0.0, 0.06);
        let upa = sh + upper * Vector3::new(-0.05, 0.15, 0.05);
        truth.push(el);
        clean.push(vec![Some(sh), Some(upa), Some(elb), Some(wr)]);
    }
    let noisy = noisy(&clean, 0.0005, 7);
    let seq = joint_centres_detailed(&set, &meas, &FunctionalCentres::none(), &noisy);
    let per_frame: Vec<Option<Point3<f64>>> =
        noisy.iter().map(|f| centres::joint_centres_frame(&set, &meas, &FunctionalCentres::none(), f)[1]).collect();
    let errs = |c: &dyn Fn(usize) -> Option<Point3<f64>>| -> (f64, f64) {
        let e: Vec<f64> = (0..n).map(|k| (c(k).unwrap() - truth[k]).norm()).collect();
        ((e.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt(), e.iter().copied().fold(0.0, f64::max))
    };
    let (seq_rms, seq_max) = errs(&|k| seq.centres[k][1]);
    let (raw_rms, raw_max) = errs(&|k| per_frame[k]);
    let info = &seq.info[1];
    println!(
        "straightening arm: per-frame RMS {:.2} mm max {:.2} mm; interpolated RMS {:.2} mm max {:.2} mm ({} frames interpolated, {} held)",
        raw_rms * 1e3,
        raw_max * 1e3,
        seq_rms * 1e3,
        seq_max * 1e3,
        info.interpolated,
        info.held
    );
    // The middle third (80 frames) is straight, plus the frames below 10 deg on either side.
    assert!(info.interpolated >= 80, "{}", info.interpolated);
    assert_eq!(info.held, 0, "the take starts and ends bent");
    // RMS 1.5 mm: the interpolated frames carry the noise of the upper arm's frame (0.5 mm over
    // 5 cm: 0.01 rad, 0.6 mm at the 6 cm offset); the bent frames just above the 10 deg threshold keep
    // their own solution, whose noise is about 1 mm there, so the largest error (3 sigma over 240
    // frames) is allowed 4 mm.
    assert!(seq_rms < 1.5e-3, "interpolated centre RMS {seq_rms}");
    assert!(seq_max < 4e-3, "interpolated centre off by {seq_max}");
    // What was fixed: the per-frame normal near the straight arm is far worse.
    assert!(raw_max > 3.0 * seq_max && raw_rms > 2.0 * seq_rms, "per-frame {raw_max} vs interpolated {seq_max}");
    // Continuity: the offset direction (centre - marker) turns by at most 2 deg between frames
    // (the arm itself turns 0.8 rad over 240 frames: 0.2 deg per frame; the rest is noise).
    let turn = |c: &dyn Fn(usize) -> Point3<f64>| -> f64 {
        let dir = |k: usize| (c(k) - noisy[k][2].unwrap()).normalize();
        (1..n).map(|k| dir(k).angle(&dir(k - 1)).to_degrees()).fold(0.0, f64::max)
    };
    let worst = turn(&|k| seq.centres[k][1].unwrap());
    let worst_raw = turn(&|k| per_frame[k].unwrap());
    println!("largest frame-to-frame turn of the normal: interpolated {worst:.2} deg, per frame {worst_raw:.2} deg");
    // The bent frames just above the threshold have about 1 deg of noise in their own normal (1 mm
    // over the 6 cm offset), so the step onto the interpolated interval can be a few of those: 6 deg.
    // Per frame, near the straight arm, it jumps by tens of degrees.
    assert!(worst < 6.0, "{worst}");
    assert!(worst_raw > 3.0 * worst, "{worst_raw}");
    // A take that starts straight holds the first good direction back to its start.
    let late = joint_centres_detailed(&set, &meas, &FunctionalCentres::none(), &noisy[100..]);
    assert!(late.info[1].held > 0);
    let late_max = (100..n).map(|k| (late.centres[k - 100][1].unwrap() - truth[k]).norm()).fold(0.0, f64::max);
    assert!(late_max < 4e-3, "held direction off by {late_max}");
}

/// A subject calibrated from the simulated T-pose (120 static frames) and the range-of-motion trial.
#[test]
fn subject_from_the_simulated_t_pose() {
    let p = performer();
    let set = sim_set();
    let meas = measurements(&p);
    let statics: Vec<Pose> = (0..120).map(|k| p.static_pose(k as f64 / 120.0)).collect();
    let static_frames = frames(&p, &statics);
    let rom_frames = frames(&p, &rom(&p));
    let (subject, report) = calibrate_subject(&set, &meas, &static_frames, &rom_frames).unwrap();
    for n in &report.notes {
        println!("note: {n}");
    }
    let t = p.t_pose();
    println!("joint          bone mm   truth mm   diff mm   rest-joint err mm");
    let mut worst_marker: f64 = 0.0;
    for (j, (sj, truth)) in subject.skeleton.joints.iter().zip(p.joints()).enumerate() {
        let len = sj.offset_m.norm();
        let tl = truth.offset_m.norm();
        let rest_err = (report.rest_joints_m[j] - t.joint_position(j)).norm();
        println!(
            "{:<14} {:>8.2} {:>9.2} {:>9.3} {:>9.3}",
            sj.name,
            len * 1e3,
            tl * 1e3,
            (len - tl) * 1e3,
            rest_err * 1e3
        );
        // 2 mm where the centres are exact (clusters, midpoints, chords, functional hips). The
        // functional shoulders are within 1.5 mm (the clavicle's twist is not observable from its one
        // marker): 3 mm. The elbow is 5 mm proximal (the elbow marker's own offset along the bone,
        // see the joint-centre test) plus the shoulder's error along the upper arm, so the upper arm
        // is up to 6.5 mm short and the forearm 5 mm long: 8 mm.
        let tol = match sj.name.as_str() {
            "l_elbow" | "r_elbow" | "l_wrist" | "r_wrist" => 8e-3,
            "l_shoulder" | "r_shoulder" => 3e-3,
            _ => 2e-3,
        };
        assert!((len - tl).abs() <= tol, "{}: bone {len} vs {tl}", sj.name);
        assert!(rest_err <= tol, "{}: rest joint off by {rest_err}", sj.name);
        // The rest pose is the T-pose: the rest offset is the simulator's offset vector itself.
        assert!((sj.offset_m - truth.offset_m).norm() <= 2.0 * tol, "{}", sj.name);
    }
    for (m, def) in subject.markers.iter().zip(p.markers()) {
        assert_eq!(m.segment, def.segment);
        let e = (m.offset_m - def.offset_m).norm();
        worst_marker = worst_marker.max(e);
        let seg = JOINT_NAMES[m.segment];
        // A marker offset inherits its segment's joint-centre error (the elbow's 5 mm, the
        // shoulders' few mm); elsewhere 2 mm.
        let tol = if seg.ends_with("elbow") || seg.ends_with("shoulder") { 8e-3 } else { 2e-3 };
        assert!(e <= tol, "marker {}: offset off by {e}", m.name);
    }
    println!(
        "worst marker offset error {:.3} mm; static residual {:.2e} m",
        worst_marker * 1e3,
        report.marker_residual_m
    );
    // Noise-free static trial: the markers do not move in the body frame (1e-9 m).
    assert!(report.marker_residual_m < 1e-9);

    // 0.5 mm seeded noise on every static and ROM marker: bone lengths within 1 mm of the noise-free
    // calibration (120 frames average the noise down to 0.05 mm; the functional fits and the
    // hinge/chord offsets amplify it a few times).
    let (noisy_subject, noisy_report) =
        calibrate_subject(&set, &meas, &noisy(&static_frames, 0.0005, 1), &noisy(&rom_frames, 0.0005, 2)).unwrap();
    let mut worst: f64 = 0.0;
    for (a, b) in noisy_subject.skeleton.joints.iter().zip(&subject.skeleton.joints) {
        let d = (a.offset_m.norm() - b.offset_m.norm()).abs();
        worst = worst.max(d);
        assert!(d < 1e-3, "{}: noisy bone differs by {d}", a.name);
    }
    println!(
        "noisy calibration: worst bone change {:.3} mm, static residual {:.3} mm",
        worst * 1e3,
        noisy_report.marker_residual_m * 1e3
    );
    // The residual is at least the markers' own noise (sqrt(3) * 0.5 mm = 0.87 mm); on top comes each
    // frame's body frame, fitted to four noisy pelvis markers about 0.1 m from their centroid (a few
    // mrad, so up to a few mm at the hands): below 2 mm overall.
    let floor = 0.0005 * 3f64.sqrt();
    assert!((0.95 * floor..2e-3).contains(&noisy_report.marker_residual_m), "{}", noisy_report.marker_residual_m);
}

/// Without a range-of-motion trial the hips fall back to the regression and the report says so; bad
/// input gives errors, not panics.
#[test]
fn calibration_without_rom_and_bad_input() {
    let p = performer();
    let set = sim_set();
    let meas = measurements(&p);
    let static_frames = frames(&p, &[p.static_pose(0.0)]);
    let (_, report) = calibrate_subject(&set, &meas, &static_frames, &[]).unwrap();
    assert!(report.notes.iter().any(|n| n.contains("l_hip") && n.contains("hip-regression")), "{:?}", report.notes);
    assert_eq!(calibrate_subject(&set, &meas, &[], &[]).unwrap_err(), SubjectError::NoStaticFrames);
    let short = vec![static_frames[0][..10].to_vec()];
    assert!(matches!(calibrate_subject(&set, &meas, &short, &[]), Err(SubjectError::FrameWidth { got: 10, .. })));
    let mut nan = static_frames.clone();
    nan[0][3] = Some(Point3::new(f64::NAN, 0.0, 0.0));
    assert!(matches!(calibrate_subject(&set, &meas, &nan, &[]), Err(SubjectError::NotFinite { .. })));
    // Every pelvis marker missing: no body frame.
    let mut blind = static_frames.clone();
    for name in ["LASI", "RASI", "LPSI", "RPSI"] {
        blind[0][set.marker_index(name).unwrap()] = None;
    }
    assert!(matches!(calibrate_subject(&set, &meas, &blind, &[]), Err(SubjectError::NoBodyFrame { .. })));
    // A missing measurement names itself.
    let (_, rep) = calibrate_subject(&set, &Measurements::default(), &static_frames, &[]).unwrap();
    assert!(rep.static_frames_used == 1);
    let empty_set = MarkerSet { measurements: Default::default(), ..set.clone() };
    let err = calibrate_subject(&empty_set, &Measurements::default(), &static_frames, &[]).unwrap_err();
    assert!(err.to_string().contains("measurement"), "{err}");
}
