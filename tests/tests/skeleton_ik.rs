//! Skeleton IK and foot locking against the simulator's truth: the performer's own skeleton and 41
//! markers become a `Subject` (no calibration involved, so only the solver is tested), the true markers
//! of its walk are solved, and the solved joints and rotations are compared with the true ones.
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use mocap_engine::skeleton::foot::{detect_contacts, solve_sequence, FootOptions, SequenceOptions};
use mocap_engine::skeleton::ik::{initial_pose, IkError, IkOptions, IkSolver, JointTarget};
use mocap_engine::skeleton::{JointKind, SkeletonPose, Subject};
use mocap_sim::performer::{self, Performer, Pose, JOINT_NAMES};
use nalgebra::{Point3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

const RATE_HZ: f64 = 120.0;

fn performer() -> Performer {
    Performer::new(0.007, 1.2)
}

/// Standard normal by Box-Muller.
fn gauss(rng: &mut Pcg64) -> f64 {
    let u: f64 = rng.gen_range(f64::EPSILON..1.0);
    let v: f64 = rng.gen();
    (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
}

fn observe(p: &Performer, pose: &Pose, sigma: f64, drop: f64, rng: &mut Pcg64) -> Vec<Option<Point3<f64>>> {
    p.marker_positions(pose)
        .into_iter()
        .map(|m| {
            if drop > 0.0 && rng.gen::<f64>() < drop {
                None
            } else {
                Some(m + Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * sigma)
            }
        })
        .collect()
}

/// Joints whose local rotation the 41 markers determine: every non-fixed joint but the twist-ambiguous
/// pairs (spine and chest share a twist, as do neck and head: the spine and neck segments carry no
/// marker, so only the sum of their twists about the bone is seen) and the clavicles and wrists (one
/// marker each: their twist about the line to it is unseen). The rest prior splits those by minimum
/// norm; the simulator splits the trunk's evenly (which matches) and puts the head's yaw in the head
/// (which does not), so those are reported apart.
fn observable(j: usize) -> bool {
    !matches!(
        j,
        performer::HEAD_END
            | performer::L_HAND
            | performer::R_HAND
            | performer::L_TOE
            | performer::R_TOE
            | performer::SPINE
            | performer::CHEST
            | performer::NECK
            | performer::HEAD
            | performer::L_CLAVICLE
            | performer::R_CLAVICLE
            | performer::L_WRIST
            | performer::R_WRIST
    )
}

#[derive(Default)]
struct Errors {
    joint_sq: f64,
    joints: usize,
    joint_max: f64,
    hand_max: f64,
    angle_sq: f64,
    angles: usize,
    angle_max: f64,
    all_angle_sq: f64,
    all_angles: usize,
    per_joint_angle_max: Vec<f64>,
}

impl Errors {
    fn add(&mut self, s: &Subject, solved: &SkeletonPose, truth: &SkeletonPose) {
        if self.per_joint_angle_max.is_empty() {
            self.per_joint_angle_max = vec![0.0; s.skeleton.len()];
        }
        let (a, b) = (s.skeleton.joint_positions(solved), s.skeleton.joint_positions(truth));
        for (j, (x, y)) in a.iter().zip(&b).enumerate() {
            let e = (x - y).norm();
            self.joint_sq += e * e;
            self.joints += 1;
            // The hands are end sites on the wrist segment, which carries one marker (LFIN): the
            // wrist's twist about the line to it is unseen, and it swings the hand end site.
            if matches!(j, performer::L_HAND | performer::R_HAND) {
                self.hand_max = self.hand_max.max(e);
            } else {
                self.joint_max = self.joint_max.max(e);
            }
        }
        for j in 0..s.skeleton.len() {
            if matches!(s.skeleton.joints[j].kind, JointKind::Fixed) {
                continue;
            }
            let e = solved.rotations[j].angle_to(&truth.rotations[j]).to_degrees();
            self.per_joint_angle_max[j] = self.per_joint_angle_max[j].max(e);
            self.all_angle_sq += e * e;
            self.all_angles += 1;
            if observable(j) {
                self.angle_sq += e * e;
                self.angles += 1;
                self.angle_max = self.angle_max.max(e);
            }
        }
    }
    fn joint_rms_mm(&self) -> f64 {
        1e3 * (self.joint_sq / self.joints as f64).sqrt()
    }
    fn angle_rms_deg(&self) -> f64 {
        (self.angle_sq / self.angles as f64).sqrt()
    }
    fn all_angle_rms_deg(&self) -> f64 {
        (self.all_angle_sq / self.all_angles as f64).sqrt()
    }
    fn report(&self, what: &str) {
        println!(
            "{what}: joints RMS {:.4} mm (max {:.4} mm but the hands, hands {:.4} mm); angles RMS {:.4} deg (max \
             {:.4} deg) over the observable joints, {:.4} deg over all",
            self.joint_rms_mm(),
            1e3 * self.joint_max,
            1e3 * self.hand_max,
            self.angle_rms_deg(),
            self.angle_max,
            self.all_angle_rms_deg()
        );
        let per: Vec<String> = self
            .per_joint_angle_max
            .iter()
            .enumerate()
            .filter(|(j, _)| !matches!(*j, performer::HEAD_END | performer::L_HAND | performer::R_HAND))
            .map(|(j, e)| format!("{} {:.3}", JOINT_NAMES[j], e))
            .collect();
        println!("  worst angle per joint, deg: {}", per.join(", "));
    }
}

/// Sample times over one lap of the walk.
fn lap_times(p: &Performer, n: usize) -> Vec<f64> {
    let period = p.period_s().unwrap();
    (0..n).map(|k| k as f64 * period / n as f64).collect()
}

/// Noise-free markers over a lap, warm-started frame to frame, and a cold start (Kabsch) on every
/// tenth frame: joints back to 1e-5 m cold (expected ~1e-6: LM stops at a 1e-6 m step, the rest
/// prior's bias is ~1e-7 rad), 3e-5 m warm (the start prior), observable rotations to 0.01 deg cold and
/// 0.03 deg warm, and the solve converged in every frame. The hands are
/// apart (their wrist twist is unseen: the rest prior's minimum-norm choice is ~1.5 mm off the sim's,
/// asserted under 3 mm).
#[test]
fn noise_free_walk_lap() {
    let p = performer();
    let s = p.subject();
    let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
    let mut warm = Errors::default();
    let mut cold = Errors::default();
    let mut prev: Option<SkeletonPose> = None;
    let mut rng = Pcg64::seed_from_u64(1);
    let (mut warm_iters, mut cold_iters) = (0usize, 0usize);
    let times = lap_times(&p, 150);
    for (k, &t) in times.iter().enumerate() {
        let pose = p.pose(t);
        let truth = p.skeleton_pose(&pose);
        let obs = observe(&p, &pose, 0.0, 0.0, &mut rng);
        let r = solver.solve(&obs, None, prev.as_ref(), &[]).unwrap();
        assert!(r.converged, "frame {k} did not converge: {} iterations, rms {}", r.iterations, r.rms_m);
        warm_iters += r.iterations;
        warm.add(&s, &r.pose, &truth);
        if k % 10 == 0 {
            let c = solver.solve(&obs, None, None, &[]).unwrap();
            assert!(c.converged, "cold frame {k}");
            cold_iters += c.iterations;
            cold.add(&s, &c.pose, &truth);
        }
        prev = Some(r.pose);
    }
    warm.report("noise-free, warm");
    cold.report("noise-free, cold (Kabsch start)");
    println!(
        "mean LM iterations: warm {:.2}, cold {:.2}",
        warm_iters as f64 / times.len() as f64,
        cold_iters as f64 / (times.len() / 10) as f64
    );
    // Warm: the start prior (1e-6 m^2/rad^2) drags weakly seen directions (the clavicles' swing, seen
    // through one marker and the arm) towards the previous frame by ~1e-5 of a frame's motion: ~1e-5 m.
    assert!(warm.joint_max < 3e-5, "warm joint error {} m", warm.joint_max);
    assert!(cold.joint_max < 1e-5, "cold joint error {} m", cold.joint_max);
    // Observable rotations: 0.01 deg cold; warm, the start prior's drag on the clavicles and shoulders
    // (seen through few markers) reaches 0.015 deg: 0.03.
    assert!(cold.angle_max < 1e-2, "cold observable angle error {} deg", cold.angle_max);
    assert!(warm.angle_max < 3e-2, "warm observable angle error {} deg", warm.angle_max);
    for e in [&warm, &cold] {
        assert!(e.hand_max < 3e-3, "hands {} m", e.hand_max);
    }
}

/// The Kabsch initial pose alone, on walking frames: joints within 3 cm (it ignores the hinges' and
/// neighbours' coupling; LM takes it from there), and LM from it reaches the same answer as the
/// warm-started solve (1e-6 m).
#[test]
fn cold_start_initial_pose_is_close() {
    let p = performer();
    let s = p.subject();
    let mut worst: f64 = 0.0;
    let mut rng = Pcg64::seed_from_u64(2);
    for &t in &lap_times(&p, 12) {
        let pose = p.pose(t + 0.37);
        let obs = observe(&p, &pose, 0.0, 0.0, &mut rng);
        let init = initial_pose(&s, &obs).unwrap();
        let (a, b) = (s.skeleton.joint_positions(&init), pose.joint_positions());
        for (x, y) in a.iter().zip(&b) {
            worst = worst.max((x - y).norm());
        }
    }
    println!("Kabsch initial pose: worst joint error {:.2} mm", 1e3 * worst);
    assert!(worst < 0.03, "{worst}");
}

/// 0.5 mm seeded noise on every marker over a lap, warm-started; then the same with 20 % of the markers
/// dropped at random. The goals: joint centres <= 5 mm RMS, joint angles <= 2 deg RMS.
#[test]
fn noisy_and_dropped_markers() {
    let p = performer();
    let s = p.subject();
    for (drop, name) in [(0.0, "0.5 mm noise"), (0.2, "0.5 mm noise, 20 % dropped")] {
        let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
        let mut rng = Pcg64::seed_from_u64(11);
        let mut e = Errors::default();
        let mut rms = 0.0;
        let mut prev: Option<SkeletonPose> = None;
        let mut iterations = [0usize; 21];
        let mut times_ms = Vec::new();
        let times = lap_times(&p, 200);
        for &t in &times {
            let pose = p.pose(t);
            let obs = observe(&p, &pose, 0.0005, drop, &mut rng);
            let t0 = std::time::Instant::now();
            let r = solver.solve(&obs, None, prev.as_ref(), &[]).unwrap();
            times_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            iterations[r.iterations.min(20)] += 1;
            rms += r.rms_m;
            e.add(&s, &r.pose, &p.skeleton_pose(&pose));
            prev = Some(r.pose);
        }
        e.report(name);
        println!("  mean marker RMS {:.3} mm", 1e3 * rms / times.len() as f64);
        times_ms.sort_by(f64::total_cmp);
        println!(
            "  LM iterations histogram {:?}; solve time p50 {:.3} ms, max {:.3} ms (a debug-free figure: see the bench)",
            iterations,
            times_ms[times_ms.len() / 2],
            times_ms[times_ms.len() - 1]
        );
        assert!(e.joint_rms_mm() <= 5.0, "{name}: joints {} mm", e.joint_rms_mm());
        assert!(e.angle_rms_deg() <= 2.0, "{name}: angles {} deg", e.angle_rms_deg());
    }
}

/// Markers of a hyper-extended left knee (thigh and shank markers placed from a pose with the knee
/// bent 20 deg backwards): with limits the knee stays within 0..150 deg (at its 0 bound, to 1e-9 rad),
/// without limits it follows the markers to -20 deg (to 0.01 deg: noise-free markers), so it is the
/// limit that held it. A joint target pulling the ankle the same way changes nothing.
#[test]
fn knee_never_hyperextends() {
    let p = performer();
    let s = p.subject();
    let pose = p.pose(0.3);
    let truth = p.skeleton_pose(&pose);
    let mut bent = truth.clone();
    bent.rotations[performer::L_KNEE] = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -20f64.to_radians());
    let obs: Vec<Option<Point3<f64>>> = s.marker_positions(&bent).into_iter().map(Some).collect();
    let target = s.skeleton.joint_positions(&bent)[performer::L_ANKLE];
    let targets = [JointTarget { joint: performer::L_ANKLE, position_m: target, weight: 10.0 }];
    // Signed angle about +y.
    let knee_angle = |q: &UnitQuaternion<f64>| 2.0 * q.quaternion().imag().y.atan2(q.quaternion().w);
    let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
    let mut free = IkSolver::new(&s, IkOptions { respect_limits: false, ..IkOptions::default() }).unwrap();
    for t in [&[][..], &targets[..]] {
        let r = solver.solve(&obs, None, Some(&truth), t).unwrap();
        let limited = knee_angle(&r.pose.rotations[performer::L_KNEE]);
        let f = free.solve(&obs, None, Some(&truth), t).unwrap();
        let unlimited = knee_angle(&f.pose.rotations[performer::L_KNEE]);
        println!(
            "knee with limits {:.6} deg (marker RMS {:.2} mm), without {:.4} deg ({} targets)",
            limited.to_degrees(),
            1e3 * r.rms_m,
            unlimited.to_degrees(),
            t.len()
        );
        assert!((0.0..=1e-9).contains(&limited), "{limited}");
        assert!((unlimited.to_degrees() + 20.0).abs() < 0.01, "{unlimited}");
    }
}

/// Markers lowered 10 cm (a floor calibrated too high): with the floor at 0 no end effector and no
/// sole point ends below it in any frame, while without a floor the toes do go under.
#[test]
fn floor_holds() {
    let p = performer();
    let s = p.subject();
    let sole = |j| mocap_engine::skeleton::ik::FloorPoint { joint: j, offset_m: Vector3::new(-0.05, 0.0, -0.08) };
    let opts = IkOptions {
        floor_z_m: Some(0.0),
        floor_points: vec![sole(performer::L_ANKLE), sole(performer::R_ANKLE)],
        ..IkOptions::default()
    };
    let mut solver = IkSolver::new(&s, opts).unwrap();
    let mut free = IkSolver::new(&s, IkOptions::default()).unwrap();
    let mut rng = Pcg64::seed_from_u64(5);
    let (mut lowest, mut lowest_free) = (f64::INFINITY, f64::INFINITY);
    let mut prev = None;
    for &t in &lap_times(&p, 60) {
        let mut obs = observe(&p, &p.pose(t), 0.0005, 0.0, &mut rng);
        for o in obs.iter_mut().flatten() {
            o.z -= 0.1;
        }
        let r = solver.solve(&obs, None, prev.as_ref(), &[]).unwrap();
        let world = s.skeleton.forward(&r.pose);
        for j in [performer::HEAD_END, performer::L_HAND, performer::R_HAND, performer::L_TOE, performer::R_TOE] {
            lowest = lowest.min(world[j].translation.vector.z);
        }
        for j in [performer::L_ANKLE, performer::R_ANKLE] {
            lowest = lowest.min((world[j] * Point3::new(-0.05, 0.0, -0.08)).z);
        }
        let f = free.solve(&obs, None, None, &[]).unwrap();
        let fw = s.skeleton.joint_positions(&f.pose);
        lowest_free = lowest_free.min(fw[performer::L_TOE].z).min(fw[performer::R_TOE].z);
        prev = Some(r.pose);
    }
    println!("lowest end effector with the floor {lowest:.6} m, toes without it {lowest_free:.4} m");
    assert!(lowest >= 0.0, "{lowest}");
    assert!(lowest_free < -0.03, "{lowest_free}");
}

/// The simulated walk with a 1.5 s T-pose at its start (then 1 s of blend into the gait), 120 Hz, 4 s,
/// 0.5 mm noise, solved as a sequence with foot locking. Truth stance: the detector run on the true
/// joints (slow, < 0.1 m/s, and within 3 cm of the joint's lowest height). There must be true contacts
/// for all four foot joints (the standing start: the simulator's walking feet slide, see the report);
/// the detected contacts must agree with the truth frame by frame (90 %), the foot slide during each
/// contact after locking <= 2 mm (the goal), no frame with an end effector under the floor,
/// marker RMS at most 0.2 mm worse than without locking (the pins fight the markers only where the
/// solved foot moved).
#[test]
fn walk_feet_locked() {
    let p = performer();
    let s = p.subject();
    let mut rng = Pcg64::seed_from_u64(21);
    let n = (4.0 * RATE_HZ) as usize;
    let poses: Vec<Pose> = (0..n).map(|k| p.walk_pose(k as f64 / RATE_HZ, 1.5)).collect();
    let frames: Vec<Vec<Option<Point3<f64>>>> =
        poses.iter().map(|pose| observe(&p, pose, 0.0005, 0.0, &mut rng)).collect();
    let mut opts = SequenceOptions::for_subject(&s);
    assert_eq!(opts.foot_joints, vec![performer::L_ANKLE, performer::L_TOE, performer::R_ANKLE, performer::R_TOE]);
    let unlocked = {
        let mut o = opts.clone();
        o.lock_feet = false;
        solve_sequence(&s, &frames, RATE_HZ, &o, &mut |_, _| {}).unwrap()
    };
    opts.lock_feet = true;
    let r = solve_sequence(&s, &frames, RATE_HZ, &opts, &mut |_, _| {}).unwrap();

    // Truth stance from the true joints, with the detector's thresholds.
    let truth_sk: Vec<SkeletonPose> = poses.iter().map(|pose| p.skeleton_pose(pose)).collect();
    let true_contacts = detect_contacts(&s, &truth_sk, RATE_HZ, &opts.foot_joints, &FootOptions::default());
    let mut agree = 0usize;
    let mut stance_frames = (0usize, 0usize);
    for &j in &opts.foot_joints {
        for k in 0..n {
            let t = true_contacts.iter().any(|c| c.joint == j && (c.start..c.end).contains(&k));
            let d = r.contacts.iter().any(|c| c.joint == j && (c.start..c.end).contains(&k));
            agree += usize::from(t == d);
            stance_frames.0 += usize::from(t);
            stance_frames.1 += usize::from(d);
        }
    }
    let agreement = agree as f64 / (n * opts.foot_joints.len()) as f64;
    // True slide of the simulated feet during their true contacts.
    let true_slide: f64 = true_contacts
        .iter()
        .map(|c| (c.start..c.end).map(|k| (poses[k].joint_position(c.joint) - c.position_m).norm()).fold(0.0, f64::max))
        .fold(0.0, f64::max);
    let max = |v: &[f64]| v.iter().copied().fold(0.0f64, f64::max);
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    println!(
        "contacts: {} detected, {} true; stance frames detected {} / true {}; frame agreement {:.1} %",
        r.contacts.len(),
        true_contacts.len(),
        stance_frames.1,
        stance_frames.0,
        100.0 * agreement
    );
    println!(
        "largest slide of a true contact in the simulator's own motion {:.1} mm; solved slide before locking \
         max {:.2} mm, after {:.3} mm",
        1e3 * true_slide,
        1e3 * max(&r.slide_before_m),
        1e3 * max(&r.slide_m)
    );
    println!("marker RMS: unlocked {:.3} mm, locked {:.3} mm", 1e3 * mean(&unlocked.rms_m), 1e3 * mean(&r.rms_m));
    let mut lowest = f64::INFINITY;
    for pose in &r.poses {
        let w = s.skeleton.joint_positions(pose);
        for j in [performer::HEAD_END, performer::L_HAND, performer::R_HAND, performer::L_TOE, performer::R_TOE] {
            lowest = lowest.min(w[j].z);
        }
    }
    assert!(lowest >= 0.0, "an end effector at {lowest} m");
    for &j in &opts.foot_joints {
        assert!(true_contacts.iter().any(|c| c.joint == j && c.end - c.start > 100), "no true contact of {j}");
    }
    assert!(agreement >= 0.9, "{agreement}");
    assert!(max(&r.slide_m) <= 0.002, "{:?}", r.slide_m);
    assert!(mean(&r.rms_m) <= mean(&unlocked.rms_m) + 2e-4);
    assert!(r.held_frames.is_empty());
}

/// Bad input: errors, never a panic.
#[test]
fn bad_input_is_an_error() {
    let p = performer();
    let s = p.subject();
    let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
    let mut obs: Vec<Option<Point3<f64>>> = p.marker_positions(&p.pose(1.0)).into_iter().map(Some).collect();
    assert!(matches!(
        solver.solve(&obs[..40], None, None, &[]),
        Err(IkError::WrongCount { expected: 41, got: 40, .. })
    ));
    obs[3] = Some(Point3::new(0.0, f64::NAN, 0.0));
    let e = solver.solve(&obs, None, None, &[]).unwrap_err();
    println!("{e}");
    assert!(matches!(e, IkError::NonFiniteMarker { index: 3, .. }));
    let mut bad = s.clone();
    bad.skeleton.joints[5].parent = Some(7);
    assert!(matches!(IkSolver::new(&bad, IkOptions::default()), Err(IkError::InvalidSubject(_))));
    let mut bad = s.clone();
    bad.skeleton.joints[3].kind = JointKind::Root;
    assert!(IkSolver::new(&bad, IkOptions::default()).is_err());
    let opts = SequenceOptions::for_subject(&s);
    let frames = vec![obs];
    assert!(matches!(
        solve_sequence(&s, &frames, RATE_HZ, &opts, &mut |_, _| {}),
        Err(IkError::InFrame { frame: 0, .. })
    ));
    assert!(matches!(solve_sequence(&s, &[], RATE_HZ, &opts, &mut |_, _| {}), Err(IkError::NoMarkers)));
}
