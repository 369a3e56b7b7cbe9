//! Foot contacts and foot locking, and the solve of a whole take (the seed's section 6.6).
//!
//! # Contacts
//!
//! A foot joint (ankle, toe) is in contact while it is low and slow: its height above its own floor level
//! (the 2nd percentile of its height over the take, so an ankle 8 cm above the sole and a toe 4 cm above
//! it are both judged against where they rest) at most [`FootOptions::max_height_m`], and its speed
//! (central differences of the solved poses, averaged over three frames against marker noise) at most
//! [`FootOptions::max_speed_m_s`]. Hysteresis: a contact begins when both are under their thresholds and
//! ends only when one exceeds [`FootOptions::hysteresis`] times its threshold, so noise near a threshold
//! does not chop a stance into pieces; contacts shorter than [`FootOptions::min_frames`] are dropped.
//! Each contact's pin is the mean position of the joint over its frames under the entry speed (the
//! frames the hysteresis keeps at the end are already lifting off), its height clamped to the floor.
//!
//! # Locking
//!
//! [`solve_sequence`]: a first pass solves every frame warm-started from the previous one; contacts are
//! detected on those poses; a second pass re-solves every frame inside a contact with the foot joint
//! pinned ([`JointTarget`]) to the contact's position. The global IK moves knee, hip and pelvis to
//! reach the pin while still fitting the markers (the seed: "adjust knee and hip"). The pin weight rises
//! from zero to [`FootOptions::pin_weight`] over the contact's first [`FootOptions::fade_frames`] frames
//! and falls back over its last (raised cosine), so the foot eases onto its pin and off it rather than
//! jumping. (Fading outside the contact instead would pull a foot that is already moving towards a pin
//! it has left, against its markers.)
//! The floor of the IK options (end effectors above it) holds in both passes.

use nalgebra::Point3;

use super::ik::{IkError, IkOptions, IkSolver, JointTarget};
use super::model::{SkeletonPose, Subject};

/// Contact detection and locking options.
#[derive(Debug, Clone, PartialEq)]
pub struct FootOptions {
    /// Largest height above the joint's own floor level for a contact, m.
    pub max_height_m: f64,
    /// Largest speed for a contact, m/s.
    pub max_speed_m_s: f64,
    /// Shortest contact kept, frames.
    pub min_frames: usize,
    /// Frames over which the pin weight fades in at a contact's start and out at its end.
    pub fade_frames: usize,
    /// A contact ends when height or speed exceeds this multiple of its threshold (>= 1).
    pub hysteresis: f64,
    /// Weight of the pin at full strength, relative to a marker's 1.0.
    pub pin_weight: f64,
    /// Floor height the pins are clamped to (never below it), m; [`solve_sequence`] also clamps to the
    /// IK's floor.
    pub floor_z_m: Option<f64>,
}

impl Default for FootOptions {
    fn default() -> Self {
        FootOptions {
            max_height_m: 0.03,
            max_speed_m_s: 0.1,
            min_frames: 6,
            fade_frames: 4,
            hysteresis: 1.5,
            pin_weight: 100.0,
            floor_z_m: Some(0.0),
        }
    }
}

/// One foot joint's contact with the floor.
#[derive(Debug, Clone, PartialEq)]
pub struct Contact {
    /// Joint index.
    pub joint: usize,
    /// First frame.
    pub start: usize,
    /// One past the last frame.
    pub end: usize,
    /// The pin: mean joint position over the contact, height clamped to the floor, world, m.
    pub position_m: Point3<f64>,
}

/// Options of [`solve_sequence`].
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceOptions {
    /// Per-frame IK (its floor also clamps the pins).
    pub ik: IkOptions,
    /// Contact detection and pins.
    pub foot: FootOptions,
    /// Joints whose contacts are detected and locked (ankles and toes; see [`default_foot_joints`]).
    pub foot_joints: Vec<usize>,
    /// Run the locking pass.
    pub lock_feet: bool,
}

impl SequenceOptions {
    /// Default options for `subject`: default IK with the floor at z = 0, default contacts, the
    /// subject's ankles and toes, locking on.
    pub fn for_subject(subject: &Subject) -> SequenceOptions {
        SequenceOptions {
            ik: IkOptions { floor_z_m: Some(0.0), ..IkOptions::default() },
            foot: FootOptions::default(),
            foot_joints: default_foot_joints(subject),
            lock_feet: true,
        }
    }
}

/// The result of [`solve_sequence`].
#[derive(Debug, Clone, PartialEq)]
pub struct SequenceResult {
    /// One pose per frame.
    pub poses: Vec<SkeletonPose>,
    /// Contacts found (on the first pass).
    pub contacts: Vec<Contact>,
    /// RMS marker fit per frame, m (0 for a held frame).
    pub rms_m: Vec<f64>,
    /// Per contact: the largest distance of the foot joint from its pin over the contact, m (after
    /// locking, or of the first pass when locking is off).
    pub slide_m: Vec<f64>,
    /// Per contact: the same on the first pass (before locking), m.
    pub slide_before_m: Vec<f64>,
    /// Frames that kept the previous pose because no marker was present (or none could place the
    /// skeleton before the first solved frame: those take the first solved pose).
    pub held_frames: Vec<usize>,
}

/// Joints whose names say they are a foot joint (`ankle`, `toe`, `foot`, `heel`, `ball`), in index order.
pub fn default_foot_joints(subject: &Subject) -> Vec<usize> {
    subject
        .skeleton
        .joints
        .iter()
        .enumerate()
        .filter(|(_, j)| {
            let n = j.name.to_ascii_lowercase();
            ["ankle", "toe", "foot", "heel", "ball"].iter().any(|k| n.contains(k))
        })
        .map(|(i, _)| i)
        .collect()
}

/// Contacts of `foot_joints` in `poses` (sampled at `rate_hz`), by height and speed with hysteresis (see
/// the module documentation), ordered by joint then start. Joints out of range are skipped; fewer than
/// three poses or a non-positive rate give none.
pub fn detect_contacts(
    subject: &Subject,
    poses: &[SkeletonPose],
    rate_hz: f64,
    foot_joints: &[usize],
    options: &FootOptions,
) -> Vec<Contact> {
    let n = poses.len();
    let mut out = Vec::new();
    if n < 3 || !(rate_hz.is_finite() && rate_hz > 0.0) {
        return out;
    }
    let positions: Vec<Vec<Point3<f64>>> = poses.iter().map(|p| subject.skeleton.joint_positions(p)).collect();
    let k = options.hysteresis.max(1.0);
    for &j in foot_joints {
        if j >= subject.skeleton.len() {
            continue;
        }
        let track: Vec<Point3<f64>> = positions.iter().map(|p| p[j]).collect();
        let mut heights: Vec<f64> = track.iter().map(|p| p.z).filter(|z| z.is_finite()).collect();
        if heights.is_empty() {
            continue;
        }
        heights.sort_by(f64::total_cmp);
        let level = heights[(heights.len() - 1) * 2 / 100];
        // Central-difference speed, then a 3-frame mean.
        let raw: Vec<f64> = (0..n)
            .map(|i| {
                let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
                (track[b] - track[a]).norm() * rate_hz / (b - a) as f64
            })
            .collect();
        let speed: Vec<f64> = (0..n)
            .map(|i| {
                let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
                raw[a..=b].iter().sum::<f64>() / (b - a + 1) as f64
            })
            .collect();
        let mut start: Option<usize> = None;
        let close = |s: usize, e: usize, out: &mut Vec<Contact>| {
            if e - s >= options.min_frames.max(1) {
                // The pin: mean over the contact's frames that are under the entry speed (the frames the
                // hysteresis let in on the way out are already lifting off), all of them if none is.
                let core: Vec<&Point3<f64>> =
                    (s..e).filter(|&i| speed[i] <= options.max_speed_m_s).map(|i| &track[i]).collect();
                let pts: Vec<&Point3<f64>> = if core.is_empty() { track[s..e].iter().collect() } else { core };
                let mean = pts.iter().fold(nalgebra::Vector3::zeros(), |acc, p| acc + p.coords) / pts.len() as f64;
                let mut pin = Point3::from(mean);
                if let Some(f) = options.floor_z_m {
                    pin.z = pin.z.max(f);
                }
                out.push(Contact { joint: j, start: s, end: e, position_m: pin });
            }
        };
        for i in 0..n {
            let h = track[i].z - level;
            let v = speed[i];
            match start {
                None => {
                    if h <= options.max_height_m && v <= options.max_speed_m_s {
                        start = Some(i);
                    }
                }
                Some(s) => {
                    if h > k * options.max_height_m || v > k * options.max_speed_m_s {
                        close(s, i, &mut out);
                        start = None;
                    }
                }
            }
        }
        if let Some(s) = start {
            close(s, n, &mut out);
        }
    }
    out
}

/// Pin weight at frame `i` of a contact `[start, end)`: a raised cosine rising over its first `fade`
/// frames and falling over its last `fade`, full in between.
fn pin_weight(c: &Contact, i: usize, fade: usize, full: f64) -> f64 {
    let d = (i - c.start).min(c.end - 1 - i);
    if d >= fade {
        return full;
    }
    let x = (d + 1) as f64 / (fade + 1) as f64;
    full * 0.5 * (1.0 - (std::f64::consts::PI * x).cos())
}

fn wrap(frame: usize, e: IkError) -> IkError {
    IkError::InFrame { frame, error: Box::new(e) }
}

/// Solve a whole take: every frame (warm-started from the previous), contacts, then the locked pass.
/// `progress(done, total)` is called every few hundred frames. A frame whose markers are all missing
/// keeps the previous pose ([`SequenceResult::held_frames`]); a warm start that ends far from the markers
/// (RMS over 3 cm: a jump the previous pose cannot follow) is retried from a cold start and the better
/// kept.
pub fn solve_sequence(
    subject: &Subject,
    frames: &[Vec<Option<Point3<f64>>>],
    rate_hz: f64,
    options: &SequenceOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<SequenceResult, IkError> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(IkError::BadOptions(format!("rate {rate_hz} Hz must be finite and > 0")));
    }
    let mut solver = IkSolver::new(subject, options.ik.clone())?;
    let n = frames.len();
    let total = if options.lock_feet { 2 * n } else { n };
    const EVERY: usize = 256;
    const RESET_RMS_M: f64 = 0.03;
    let floor = options.ik.floor_z_m;

    // Pass 1.
    let mut poses: Vec<Option<SkeletonPose>> = Vec::with_capacity(n);
    let mut rms_m = vec![0.0; n];
    let mut held_frames = Vec::new();
    let mut prev: Option<SkeletonPose> = None;
    for (i, obs) in frames.iter().enumerate() {
        if i % EVERY == 0 {
            progress(i, total);
        }
        let result = match solver.solve(obs, None, prev.as_ref(), &[]) {
            Ok(r) if prev.is_some() && r.rms_m > RESET_RMS_M => match solver.solve(obs, None, None, &[]) {
                Ok(cold) if cold.rms_m < r.rms_m => Some(cold),
                _ => Some(r),
            },
            Ok(r) => Some(r),
            Err(IkError::NoMarkers | IkError::CannotInitialise { .. }) => None,
            Err(e) => return Err(wrap(i, e)),
        };
        match result {
            Some(r) => {
                rms_m[i] = r.rms_m;
                prev = Some(r.pose.clone());
                poses.push(Some(r.pose));
            }
            None => {
                held_frames.push(i);
                poses.push(prev.clone());
            }
        }
    }
    // Frames before the first solved one take its pose.
    let Some(first) = poses.iter().flatten().next().cloned() else {
        return Err(IkError::NoMarkers);
    };
    let mut poses: Vec<SkeletonPose> = poses.into_iter().map(|p| p.unwrap_or_else(|| first.clone())).collect();

    let mut contacts = detect_contacts(subject, &poses, rate_hz, &options.foot_joints, &options.foot);
    if let Some(f) = floor {
        for c in &mut contacts {
            c.position_m.z = c.position_m.z.max(f);
        }
    }
    let slide = |poses: &[SkeletonPose], c: &Contact| -> f64 {
        (c.start..c.end)
            .map(|i| (subject.skeleton.joint_positions(&poses[i])[c.joint] - c.position_m).norm())
            .fold(0.0, f64::max)
    };
    let slide_before_m: Vec<f64> = contacts.iter().map(|c| slide(&poses, c)).collect();

    if options.lock_feet && !contacts.is_empty() {
        // Per frame, the contacts covering it.
        let fade = options.foot.fade_frames;
        let mut by_frame: Vec<Vec<usize>> = vec![Vec::new(); n];
        for (ci, c) in contacts.iter().enumerate() {
            for list in &mut by_frame[c.start..c.end] {
                list.push(ci);
            }
        }
        let held: std::collections::HashSet<usize> = held_frames.iter().copied().collect();
        let mut targets: Vec<JointTarget> = Vec::new();
        for i in 0..n {
            if i % EVERY == 0 {
                progress(n + i, total);
            }
            if by_frame[i].is_empty() || held.contains(&i) {
                continue;
            }
            targets.clear();
            for &ci in &by_frame[i] {
                let c = &contacts[ci];
                targets.push(JointTarget {
                    joint: c.joint,
                    position_m: c.position_m,
                    weight: pin_weight(c, i, fade, options.foot.pin_weight),
                });
            }
            match solver.solve(&frames[i], None, Some(&poses[i]), &targets) {
                Ok(r) => {
                    rms_m[i] = r.rms_m;
                    poses[i] = r.pose;
                }
                Err(e) => return Err(wrap(i, e)),
            }
        }
    }
    // Held frames copy their neighbour again (it may have been re-solved by the locking pass).
    if let Some(first_solved) = (0..n).find(|i| held_frames.binary_search(i).is_err()) {
        for &i in &held_frames {
            poses[i] = if i < first_solved { poses[first_solved].clone() } else { poses[i - 1].clone() };
        }
    }
    progress(total, total);
    let slide_m: Vec<f64> = contacts.iter().map(|c| slide(&poses, c)).collect();
    Ok(SequenceResult { poses, contacts, rms_m, slide_m, slide_before_m, held_frames })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skeleton::model::{JointKind, MarkerAttachment, Skeleton, SkeletonJoint};
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// Pelvis and one leg (hip ball, knee hinge, ankle ball, toe fixed), three markers per segment.
    fn subject() -> Subject {
        let j = |name: &str, parent: Option<usize>, offset: [f64; 3], kind: JointKind| SkeletonJoint {
            name: name.into(),
            parent,
            offset_m: Vector3::from(offset),
            kind,
        };
        let ball = JointKind::Ball { max_angle_rad: 2.5 };
        let m = |name: &str, segment: usize, o: [f64; 3]| MarkerAttachment {
            name: name.into(),
            segment,
            offset_m: Vector3::from(o),
        };
        Subject {
            skeleton: Skeleton {
                joints: vec![
                    j("pelvis", None, [0.0; 3], JointKind::Root),
                    j("hip", Some(0), [0.0, 0.1, -0.05], ball.clone()),
                    j(
                        "knee",
                        Some(1),
                        [0.0, 0.0, -0.43],
                        JointKind::Hinge { axis: Vector3::y_axis(), min_rad: 0.0, max_rad: 2.6 },
                    ),
                    j("ankle", Some(2), [0.0, 0.0, -0.42], ball),
                    j("toe", Some(3), [0.15, 0.0, -0.04], JointKind::Fixed),
                ],
            },
            markers: vec![
                m("P1", 0, [0.1, 0.1, 0.0]),
                m("P2", 0, [0.1, -0.1, 0.0]),
                m("P3", 0, [-0.1, 0.0, 0.05]),
                m("T1", 1, [0.0, 0.08, -0.2]),
                m("T2", 1, [0.07, 0.0, -0.3]),
                m("K1", 2, [0.0, 0.06, -0.2]),
                m("K2", 2, [0.05, 0.0, -0.3]),
                m("F1", 3, [-0.05, 0.0, -0.05]),
                m("F2", 3, [0.13, 0.03, -0.04]),
                m("F3", 3, [0.1, -0.04, -0.04]),
            ],
        }
    }

    /// A leg on a bobbing pelvis: stance for frames 0..60, swing 60..100, stance 100..160 at 120 Hz. In
    /// stance the hip and knee angles are solved in closed form (law of cosines) so the ankle stays
    /// exactly where it is while the pelvis moves up and down; in swing the hip and knee flex more.
    fn take() -> (Subject, Vec<SkeletonPose>) {
        let s = subject();
        let (l1, l2) = (0.43, 0.42);
        let z0 = 1.0; // ankle 10.5 cm up, toe 6.5 cm: the floor at 0 never acts
        let ankle_z = z0 - 0.05 - 0.845;
        let poses = (0..160)
            .map(|i| {
                let t = i as f64 / 120.0;
                let swing =
                    if (60..100).contains(&i) { ((i - 60) as f64 / 40.0 * std::f64::consts::PI).sin() } else { 0.0 };
                let root_z = z0 - 0.03 * (0.5 - 0.5 * (std::f64::consts::TAU * t / 0.6).cos());
                let d: f64 = root_z - 0.05 - ankle_z;
                let kappa = ((d * d - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0).acos();
                let alpha = -(l2 * kappa.sin()).atan2(l1 + l2 * kappa.cos());
                let mut p = s.skeleton.rest_pose(Vector3::new(0.0, 0.0, root_z));
                let hip = alpha - 0.5 * swing;
                let knee = kappa + 0.8 * swing;
                p.rotations[1] = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), hip);
                p.rotations[2] = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), knee);
                p.rotations[3] = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -(hip + knee) - 0.3 * swing);
                p
            })
            .collect();
        (s, poses)
    }

    /// Two stance phases of the ankle are found, their ends within 3 frames of the truth (the 3-frame
    /// speed average and the hysteresis shift them by a frame or two), pinned within 1 mm of the true
    /// ankle position (noise 0.5 mm averaged over ~60 frames).
    #[test]
    fn contacts_found_and_locked() {
        let (s, truth) = take();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        let noise = Normal::new(0.0, 0.0005).unwrap();
        let frames: Vec<Vec<Option<Point3<f64>>>> = truth
            .iter()
            .map(|p| {
                s.marker_positions(p)
                    .into_iter()
                    .map(|m| Some(m + Vector3::from_fn(|_, _| noise.sample(&mut rng))))
                    .collect()
            })
            .collect();
        // The ankle only (the toe moves when the ankle rotates in swing).
        let mut opts = SequenceOptions::for_subject(&s);
        opts.foot_joints = vec![3];
        let r = solve_sequence(&s, &frames, 120.0, &opts, &mut |_, _| {}).unwrap();
        let c: Vec<&Contact> = r.contacts.iter().collect();
        assert_eq!(c.len(), 2, "{:?}", r.contacts);
        assert!(c[0].start == 0 && c[0].end.abs_diff(60) <= 3, "{:?}", c[0]);
        assert!(c[1].start.abs_diff(100) <= 3 && c[1].end == 160, "{:?}", c[1]);
        let ankle = s.skeleton.joint_positions(&truth[0])[3];
        assert!((c[0].position_m - ankle).norm() < 1e-3, "pin {:?} ankle {ankle:?}", c[0].position_m);
        println!("slide before {:?}, after {:?}", r.slide_before_m, r.slide_m);
        for (b, a) in r.slide_before_m.iter().zip(&r.slide_m) {
            // After: the pin holds within 0.3 mm (weight 100 against ~10 markers of 0.5 mm noise).
            assert!(*a < 3e-4 && a < b, "before {b} after {a}");
        }
        // Fit stays at the noise level (0.5 mm x sqrt(3) per marker ~ 0.87 mm, minus the fitted DOF).
        assert!(r.rms_m.iter().all(|&e| e < 1.5e-3), "{:?}", r.rms_m.iter().fold(0.0f64, |a, &b| a.max(b)));
    }

    /// A frame with every marker missing keeps the previous pose and is reported; a NaN marker is an
    /// error naming the frame.
    #[test]
    fn held_frames_and_errors() {
        let (s, truth) = take();
        let mut frames: Vec<Vec<Option<Point3<f64>>>> =
            truth.iter().take(20).map(|p| s.marker_positions(p).into_iter().map(Some).collect()).collect();
        frames[5] = vec![None; s.markers.len()];
        frames[0] = vec![None; s.markers.len()];
        let opts = SequenceOptions::for_subject(&s);
        let mut calls = 0;
        let r = solve_sequence(&s, &frames, 120.0, &opts, &mut |_, _| calls += 1).unwrap();
        assert_eq!(r.held_frames, vec![0, 5]);
        assert_eq!(r.poses[5], r.poses[4]);
        assert_eq!(r.poses[0], r.poses[1]);
        assert!(calls >= 2);
        frames[7][2] = Some(Point3::new(f64::NAN, 0.0, 0.0));
        let e = solve_sequence(&s, &frames, 120.0, &opts, &mut |_, _| {});
        assert!(matches!(e, Err(IkError::InFrame { frame: 7, .. })), "{e:?}");
        assert!(solve_sequence(&s, &frames, 0.0, &opts, &mut |_, _| {}).is_err());
        assert!(detect_contacts(&s, &truth[..2], 120.0, &[3], &FootOptions::default()).is_empty());
    }
}
