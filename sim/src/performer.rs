//! The simulated performer: a 24-joint skeleton of a 1.75 m adult, a procedural walk around a circle,
//! a 41-marker Plug-in-Gait-style marker set on the skin, and 20 capsules that stand in for the body
//! when the cameras test occlusion.
//!
//! # Frames
//!
//! Every joint has a frame (its *segment* frame: the bone from this joint to its children). In the rest
//! pose (the T-pose: arms out sideways, palms down) every segment frame is parallel to the body frame:
//! **x forward, y to the performer's left, z up**, right-handed. Joint offsets, capsule end points and
//! marker offsets are all written in the segment frame of the rest pose. Forward kinematics composes
//! `world_from_joint = world_from_parent * translation(offset) * local_rotation(t)`.
//!
//! # Motion
//!
//! The pelvis walks counter-clockwise around a circle of radius [`PATH_RADIUS_M`] centred on the world
//! origin at the configured speed, heading along the tangent (so it is always turning left, facing every
//! direction once per lap). The gait is a function of the distance walked (one stride = two steps;
//! a whole number of strides per lap, so the motion is exactly periodic), built from smooth periodic
//! terms (cosines and von Mises bumps), so every joint angle is C-infinity in time:
//! hip flexion/extension with a little abduction and toe-out, knee flexion with loading response and
//! swing peaks, ankle plantar/dorsiflexion, pelvic rotation, obliquity, tilt and lateral sway, a lean
//! into the turn, counter-rotation of the thorax, counter-phase arm swing with elbow flexion, and a head
//! that cancels the trunk's rotation and looks ahead, slightly into the turn.
//!
//! The pelvis height is not scripted: it is solved each instant so that the lowest point of either foot
//! capsule touches the floor, through a smooth minimum (log-sum-exp, temperature [`CONTACT_SOFTNESS_M`])
//! over the four foot-capsule end spheres. The smooth minimum is never above the true minimum, so the
//! feet never go below z = 0 and hover at most `CONTACT_SOFTNESS_M * ln 4` (about 8 mm) above it; the
//! vertical bob of the pelvis comes out of the leg geometry.
//!
//! # The planted gait
//!
//! The circle gait's stance foot slides (the pelvis glides at constant speed and nothing holds the foot),
//! so it has no true contacts. [`Gait::Planted`] (`[sim] gait = "planted"`) walks the same circle at
//! the same speed with footprints: each foot is flat and still on the floor for [`PLANTED_DUTY`] of the
//! stride (a 10 % double support at each hand-over), then swings to its next footprint. Footprints lie
//! under the path where the pelvis is at that stance's middle, half a hip width to the side, along the
//! path's heading turned out 5 degrees; the swing foot travels between them around the circle (cubic
//! smoothstep: it leaves and lands at zero speed) lifted by up to [`PLANTED_SWING_LIFT_M`]. The pelvis
//! and upper body are the circle gait's at the same phase (a time-based cadence, stride
//! [`PLANTED_NOMINAL_STRIDE_M`] rounded to a whole number per lap); the pelvis height is the highest
//! that keeps both feet within 99 % of the leg's reach (a smooth minimum of the two legs' limits), and
//! each leg is solved in closed form from the hip to its foot target: knee flexion by the law of
//! cosines, the thigh turned so the knee's axis follows the foot's lateral axis, the ankle's rotation
//! whatever puts the foot flat on its heading. So the stance ankle and toe stand still to rounding, the
//! motion is C1 (the footprints' hand-overs included), and [`Performer::stance_intervals`] gives the
//! true contacts. The legs' solution is the textbook two-link one (e.g. Tolani, Goswami and Badler,
//! "Real-time inverse kinematics techniques for anthropomorphic limbs", Graphical Models 62, 2000).
//!
//! # Markers
//!
//! Each marker is defined by an anchor inside the body and an outward direction in its segment frame;
//! at construction it is pushed out along that direction to where its sphere (radius
//! `marker_radius_m`) sits [`MARKER_BASE_M`] (2 mm, the marker's base) off the skin, the surface of the
//! union of the capsules in the T-pose. So a marker sits at its own segment's radius plus the marker
//! radius plus 2 mm from the bone, never on a joint centre. Names follow Vicon Plug-in Gait full body
//! (plus LMT5/RMT5); RBAK, and the different heights of the left and right UPA, FRM, THI and TIB
//! markers, are the asymmetries Plug-in Gait uses to tell left from right.

use std::f64::consts::{FRAC_PI_2, TAU};

use mocap_engine::skeleton::{JointKind, MarkerAttachment, Skeleton, SkeletonJoint, SkeletonPose, Subject};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Radius of the circle the pelvis walks around, m (centred on the world origin).
pub const PATH_RADIUS_M: f64 = 1.2;
/// Stride length (two steps) the gait aims for at 1.2 m/s, m; the actual stride is adjusted so a lap
/// holds a whole number of strides.
pub const NOMINAL_STRIDE_M: f64 = 1.3;
/// Temperature of the smooth minimum that puts the lowest foot on the floor, m.
pub const CONTACT_SOFTNESS_M: f64 = 0.006;
/// Gap between the skin and a marker's sphere (the marker's base and tape), m. It also leaves room
/// for the small relative rotations of neighbouring segments while walking, so a marker does not sink
/// into the capsule next to its own.
pub const MARKER_BASE_M: f64 = 0.002;
/// Height of the pelvis joint in the T-pose (both feet flat on the floor), m.
pub const T_POSE_PELVIS_HEIGHT_M: f64 = 0.99;
/// Time the walk takes to blend from its starting T-pose into the gait, s ([`Performer::walk_pose`]).
pub const T_POSE_BLEND_S: f64 = 1.0;
/// Fraction of a stride each foot is on the floor in the planted gait (normal walking: about 60 %, so
/// each step starts with a 10 % double support).
pub const PLANTED_DUTY: f64 = 0.6;
/// Stride length (two steps) the planted gait aims for, m; the actual stride is adjusted so a lap holds a
/// whole number of strides (8: 0.94 m). Shorter than the circle gait's: a foot that stays flat on the
/// floor through its whole stance (no heel strike, no heel rise) reaches less far under the hip.
pub const PLANTED_NOMINAL_STRIDE_M: f64 = 1.0;
/// Height the planted gait's swing foot is lifted at mid-swing, m.
pub const PLANTED_SWING_LIFT_M: f64 = 0.06;
/// Largest hip-to-ankle distance of the planted gait, as a fraction of the leg's length (hip to knee
/// plus knee to ankle): the knee never straightens past about 16 degrees, so the leg inverse kinematics
/// stays away from the singular straight knee.
const PLANTED_REACH: f64 = 0.99;
/// Gait phase (fraction of a stride from the left heel strike) that the planted walk holds during its
/// starting T-pose: half-way through the double support, both feet down.
const PLANTED_HOLD_PHASE: f64 = 0.05;
/// Temperature of the smooth minimum that sets the planted gait's pelvis height from its two legs'
/// reach, m.
const PLANTED_HEIGHT_SOFTNESS_M: f64 = 0.005;
/// Toe-out of both feet (and both gaits), rad.
const TOE_OUT_RAD: f64 = 5.0 * std::f64::consts::PI / 180.0;

/// Names of the joints (and of their segments), in skeleton order: every parent comes before its
/// children.
pub const JOINT_NAMES: [&str; 24] = [
    "pelvis",
    "spine",
    "chest",
    "neck",
    "head",
    "head_end",
    "l_clavicle",
    "l_shoulder",
    "l_elbow",
    "l_wrist",
    "l_hand",
    "r_clavicle",
    "r_shoulder",
    "r_elbow",
    "r_wrist",
    "r_hand",
    "l_hip",
    "l_knee",
    "l_ankle",
    "l_toe",
    "r_hip",
    "r_knee",
    "r_ankle",
    "r_toe",
];

// Joint indices (positions in JOINT_NAMES).
/// Index of joint `pelvis` in [`JOINT_NAMES`].
pub const PELVIS: usize = 0;
/// Index of joint `spine` in [`JOINT_NAMES`].
pub const SPINE: usize = 1;
/// Index of joint `chest` in [`JOINT_NAMES`].
pub const CHEST: usize = 2;
/// Index of joint `neck` in [`JOINT_NAMES`].
pub const NECK: usize = 3;
/// Index of joint `head` in [`JOINT_NAMES`].
pub const HEAD: usize = 4;
/// Index of joint `head_end` in [`JOINT_NAMES`].
pub const HEAD_END: usize = 5;
/// Index of joint `l_clavicle` in [`JOINT_NAMES`].
pub const L_CLAVICLE: usize = 6;
/// Index of joint `l_shoulder` in [`JOINT_NAMES`].
pub const L_SHOULDER: usize = 7;
/// Index of joint `l_elbow` in [`JOINT_NAMES`].
pub const L_ELBOW: usize = 8;
/// Index of joint `l_wrist` in [`JOINT_NAMES`].
pub const L_WRIST: usize = 9;
/// Index of joint `l_hand` in [`JOINT_NAMES`].
pub const L_HAND: usize = 10;
/// Index of joint `r_clavicle` in [`JOINT_NAMES`].
pub const R_CLAVICLE: usize = 11;
/// Index of joint `r_shoulder` in [`JOINT_NAMES`].
pub const R_SHOULDER: usize = 12;
/// Index of joint `r_elbow` in [`JOINT_NAMES`].
pub const R_ELBOW: usize = 13;
/// Index of joint `r_wrist` in [`JOINT_NAMES`].
pub const R_WRIST: usize = 14;
/// Index of joint `r_hand` in [`JOINT_NAMES`].
pub const R_HAND: usize = 15;
/// Index of joint `l_hip` in [`JOINT_NAMES`].
pub const L_HIP: usize = 16;
/// Index of joint `l_knee` in [`JOINT_NAMES`].
pub const L_KNEE: usize = 17;
/// Index of joint `l_ankle` in [`JOINT_NAMES`].
pub const L_ANKLE: usize = 18;
/// Index of joint `l_toe` in [`JOINT_NAMES`].
pub const L_TOE: usize = 19;
/// Index of joint `r_hip` in [`JOINT_NAMES`].
pub const R_HIP: usize = 20;
/// Index of joint `r_knee` in [`JOINT_NAMES`].
pub const R_KNEE: usize = 21;
/// Index of joint `r_ankle` in [`JOINT_NAMES`].
pub const R_ANKLE: usize = 22;
/// Index of joint `r_toe` in [`JOINT_NAMES`].
pub const R_TOE: usize = 23;
const JOINT_COUNT: usize = JOINT_NAMES.len();

/// Foot capsule radius, m (also the sole's distance below the foot axis).
const FOOT_RADIUS_M: f64 = 0.04;
/// Foot capsule end points in the ankle frame (heel, ball of the foot).
const FOOT_HEEL: [f64; 3] = [-0.05, 0.0, -0.04];
const FOOT_BALL: [f64; 3] = [0.15, 0.0, -0.04];
/// Height of the ankle joint above the floor when the foot is flat on it (sole on the floor), m.
const ANKLE_FLAT_Z_M: f64 = FOOT_RADIUS_M - FOOT_HEEL[2];

/// One joint of the skeleton.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// Name (one of [`JOINT_NAMES`]).
    pub name: &'static str,
    /// Index of the parent joint; `None` for the root (the pelvis).
    pub parent: Option<usize>,
    /// Position of this joint in the parent's segment frame, rest pose, m.
    pub offset_m: Vector3<f64>,
}

/// A body part for occlusion: the points within `radius_m` of the segment `a`-`b`, both end points
/// given in the frame of joint `segment`.
#[derive(Debug, Clone, PartialEq)]
pub struct Capsule {
    /// Name of the body part (`pelvis`, `l_thigh`).
    pub name: &'static str,
    /// Index of the joint whose segment frame carries it.
    pub segment: usize,
    /// One end of the axis, segment frame, m.
    pub a: Point3<f64>,
    /// The other end of the axis, segment frame, m.
    pub b: Point3<f64>,
    /// Radius, m.
    pub radius_m: f64,
}

/// A capsule placed in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldCapsule {
    /// One end of the axis, world, m.
    pub a: Point3<f64>,
    /// The other end of the axis, world, m.
    pub b: Point3<f64>,
    /// Radius, m.
    pub radius_m: f64,
}

impl WorldCapsule {
    /// Distance from `p` to the capsule's surface, m (negative inside).
    pub fn signed_distance(&self, p: &Point3<f64>) -> f64 {
        point_segment_distance_sq(p, &self.a, &self.b).sqrt() - self.radius_m
    }
}

/// One marker of the marker set.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerDef {
    /// Plug-in Gait name (`LFHD`).
    pub name: &'static str,
    /// Index of the joint whose segment carries it.
    pub segment: usize,
    /// Position of the marker centre in the segment frame, m.
    pub offset_m: Vector3<f64>,
}

/// The skeleton's state at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Pose {
    /// Stage time, s.
    pub time_s: f64,
    /// Pose of every segment in the world (`world_from_segment`), indexed like [`JOINT_NAMES`]; the
    /// translation is the joint centre.
    pub world_from_segment: Vec<Isometry3<f64>>,
}

impl Pose {
    /// World position of joint `j`, m.
    pub fn joint_position(&self, j: usize) -> Point3<f64> {
        self.world_from_segment.get(j).map_or_else(Point3::origin, |iso| Point3::from(iso.translation.vector))
    }

    /// World positions of every joint, m.
    pub fn joint_positions(&self) -> Vec<Point3<f64>> {
        self.world_from_segment.iter().map(|iso| Point3::from(iso.translation.vector)).collect()
    }
}

/// The performer: skeleton, marker set, capsules and gait.
#[derive(Debug, Clone)]
pub struct Performer {
    joints: Vec<Joint>,
    capsules: Vec<Capsule>,
    markers: Vec<MarkerDef>,
    marker_radius_m: f64,
    speed_m_s: f64,
    stride_m: f64,
    gait: Gait,
    planted: Option<Planted>,
}

/// Which walk [`Performer::pose`] and [`Performer::walk_pose`] do (`[sim] gait`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Gait {
    /// Joint angles scripted as functions of the distance walked, the pelvis gliding around the circle
    /// and the body lowered onto its lowest foot: smooth, but the stance foot slides (0.5-1 m/s).
    #[default]
    Circle,
    /// Footprints: each foot stays flat and still on the floor through its stance, the legs solved by
    /// inverse kinematics from the pelvis to the feet (see the module documentation).
    Planted,
}

/// A foot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The left foot.
    Left,
    /// The right foot.
    Right,
}

impl Side {
    /// Both sides, left first.
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    /// Index of this side's ankle joint.
    pub fn ankle(self) -> usize {
        match self {
            Side::Left => L_ANKLE,
            Side::Right => R_ANKLE,
        }
    }

    /// Index of this side's toe joint.
    pub fn toe(self) -> usize {
        match self {
            Side::Left => L_TOE,
            Side::Right => R_TOE,
        }
    }

    fn hip(self) -> usize {
        match self {
            Side::Left => L_HIP,
            Side::Right => R_HIP,
        }
    }

    fn knee(self) -> usize {
        match self {
            Side::Left => L_KNEE,
            Side::Right => R_KNEE,
        }
    }

    /// +1 on the left (the performer's +y), -1 on the right.
    fn sign(self) -> f64 {
        match self {
            Side::Left => 1.0,
            Side::Right => -1.0,
        }
    }

    /// Gait phase of this foot's heel strike (the right one half a stride after the left).
    fn phase_offset(self) -> f64 {
        match self {
            Side::Left => 0.0,
            Side::Right => 0.5,
        }
    }
}

/// One true foot contact of the planted gait: from `start_s` to `end_s` (stage time, s) the foot's
/// ankle and toe joints do not move.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stance {
    /// Which foot.
    pub side: Side,
    /// Stage time the foot lands (0 for a stance that the take starts in), s.
    pub start_s: f64,
    /// Stage time it lifts, s.
    pub end_s: f64,
}

/// The planted gait's timing (from [`Performer::with_gait`]).
#[derive(Debug, Clone, PartialEq)]
struct Planted {
    /// Stride length, m.
    stride_m: f64,
    /// Stride duration, s.
    stride_s: f64,
}

/// Where the planted gait is after a time: gait phase, distance walked and the blend weights out of the
/// starting T-pose.
#[derive(Debug, Clone, Copy)]
struct PlantedClock {
    /// Strides since a left heel strike.
    phase: f64,
    /// Distance along the path, m.
    d: f64,
    /// Weight of the upper body's gait rotations (smoothstep of the blend).
    w: f64,
    /// Weight of the pelvis's oscillations, its height and the toe-out (the quintic smootherstep, flat
    /// to second order at the blend's start: see [`Performer::walk_pose`]).
    w_p: f64,
}

/// Where a foot is put down: polar angle and radius of its ankle around the circle's centre, heading
/// of the foot (rad, world z).
#[derive(Debug, Clone, Copy)]
struct Footprint {
    angle: f64,
    radius: f64,
    heading: f64,
}

impl Footprint {
    fn ankle(&self) -> Point3<f64> {
        p(self.radius * self.angle.cos(), self.radius * self.angle.sin(), ANKLE_FLAT_Z_M)
    }
}

/// A foot's target: the ankle's world position and the foot's world rotation; whether it is in stance.
#[derive(Debug, Clone, Copy)]
struct FootTarget {
    ankle: Point3<f64>,
    rotation: UnitQuaternion<f64>,
}

/// The gait's local rotations and pelvis terms at one gait phase ([`Performer::gait_pose`]).
struct GaitTerms {
    local: [UnitQuaternion<f64>; JOINT_COUNT],
    pelvis_yaw: f64,
    pelvis_roll: f64,
    lean: f64,
    tilt: f64,
    sway: f64,
}

fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
    Vector3::new(x, y, z)
}

fn p(x: f64, y: f64, z: f64) -> Point3<f64> {
    Point3::new(x, y, z)
}

fn rx(a: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a)
}

fn ry(a: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::y_axis(), a)
}

fn rz(a: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a)
}

fn deg(d: f64) -> f64 {
    d.to_radians()
}

/// A smooth periodic bump of the gait phase angle `th` (radians, one stride = 2 pi): 1 at phase
/// `centre` (fraction of the stride), falling off with standard deviation about `width` strides.
fn bump(th: f64, centre: f64, width: f64) -> f64 {
    let k = 1.0 / (TAU * width).powi(2);
    (k * ((th - TAU * centre).cos() - 1.0)).exp()
}

/// Sagittal and frontal angles of one leg at gait phase angle `th` (0 = this leg's heel strike), rad:
/// (hip flexion, hip abduction, knee flexion, ankle dorsiflexion). Shapes follow normal adult gait:
/// hip ~30 deg flexed at heel strike and ~10 deg extended at toe-off; knee with a ~18 deg loading
/// response and a ~60 deg swing peak; ankle plantarflexing after heel strike, dorsiflexing through
/// stance, plantarflexing ~20 deg at push-off.
fn leg_angles(th: f64) -> (f64, f64, f64, f64) {
    // Two-harmonic fit to normal hip flexion (30 at heel strike, -8 at 52 %, 32 at 90 %).
    let hip = 13.4 + 19.1 * th.cos() - 2.14 * th.sin() - 2.09 * (2.0 * th).cos() - 2.99 * (2.0 * th).sin();
    let abd = 2.0 + 2.0 * (th - TAU * 0.65).cos();
    let knee = 2.0 + 15.0 * bump(th, 0.15, 0.06) + 58.0 * bump(th, 0.70, 0.11);
    let ankle = 2.0 - 8.0 * bump(th, 0.06, 0.035) + 10.0 * bump(th, 0.42, 0.10) - 22.0 * bump(th, 0.63, 0.05)
        + 12.0 * bump(th, 0.78, 0.08);
    (deg(hip), deg(abd), deg(knee), deg(ankle))
}

/// Squared distance from point `p` to segment `a`-`b`.
pub(crate) fn point_segment_distance_sq(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>) -> f64 {
    let ab = b - a;
    let ap = p - a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 { (ap.dot(&ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (ap - ab * t).norm_squared()
}

/// Squared distance between segments `p1`-`q1` and `p2`-`q2` (Ericson, Real-Time Collision
/// Detection, 5.1.9).
pub(crate) fn segment_segment_distance_sq(
    p1: &Point3<f64>,
    q1: &Point3<f64>,
    p2: &Point3<f64>,
    q2: &Point3<f64>,
) -> f64 {
    const EPS: f64 = 1e-18;
    let d1 = q1 - p1;
    let d2 = q2 - p2;
    let r = p1 - p2;
    let a = d1.norm_squared();
    let e = d2.norm_squared();
    let f = d2.dot(&r);
    let (s, t);
    if a <= EPS && e <= EPS {
        return r.norm_squared();
    }
    if a <= EPS {
        s = 0.0;
        t = (f / e).clamp(0.0, 1.0);
    } else {
        let c = d1.dot(&r);
        if e <= EPS {
            t = 0.0;
            s = (-c / a).clamp(0.0, 1.0);
        } else {
            let b = d1.dot(&d2);
            let denom = a * e - b * b;
            let mut s0 = if denom > EPS * a * e { ((b * f - c * e) / denom).clamp(0.0, 1.0) } else { 0.0 };
            let mut t0 = (b * s0 + f) / e;
            if t0 < 0.0 {
                t0 = 0.0;
                s0 = (-c / a).clamp(0.0, 1.0);
            } else if t0 > 1.0 {
                t0 = 1.0;
                s0 = ((b - c) / a).clamp(0.0, 1.0);
            }
            s = s0;
            t = t0;
        }
    }
    let c1 = p1 + d1 * s;
    let c2 = p2 + d2 * t;
    (c1 - c2).norm_squared()
}

fn skeleton() -> Vec<Joint> {
    let j = |name: &'static str, parent: Option<usize>, offset_m: Vector3<f64>| Joint { name, parent, offset_m };
    let mut out = vec![
        j("pelvis", None, v(0.0, 0.0, 0.0)),
        j("spine", Some(PELVIS), v(0.0, 0.0, 0.10)),
        j("chest", Some(SPINE), v(0.0, 0.0, 0.20)),
        j("neck", Some(CHEST), v(0.0, 0.0, 0.22)),
        j("head", Some(NECK), v(0.01, 0.0, 0.10)),
        j("head_end", Some(HEAD), v(0.0, 0.0, 0.14)),
    ];
    for side in [1.0, -1.0] {
        let base = out.len();
        let names: [&'static str; 5] = if side > 0.0 {
            ["l_clavicle", "l_shoulder", "l_elbow", "l_wrist", "l_hand"]
        } else {
            ["r_clavicle", "r_shoulder", "r_elbow", "r_wrist", "r_hand"]
        };
        out.push(j(names[0], Some(CHEST), v(0.0, 0.03 * side, 0.17)));
        out.push(j(names[1], Some(base), v(-0.01, 0.16 * side, 0.0)));
        out.push(j(names[2], Some(base + 1), v(0.0, 0.29 * side, 0.0)));
        out.push(j(names[3], Some(base + 2), v(0.0, 0.25 * side, 0.0)));
        out.push(j(names[4], Some(base + 3), v(0.0, 0.09 * side, 0.0)));
    }
    for side in [1.0, -1.0] {
        let base = out.len();
        let names: [&'static str; 4] =
            if side > 0.0 { ["l_hip", "l_knee", "l_ankle", "l_toe"] } else { ["r_hip", "r_knee", "r_ankle", "r_toe"] };
        out.push(j(names[0], Some(PELVIS), v(0.0, 0.09 * side, -0.06)));
        out.push(j(names[1], Some(base), v(0.0, 0.0, -0.43)));
        out.push(j(names[2], Some(base + 1), v(0.0, 0.0, -0.42)));
        out.push(j(names[3], Some(base + 2), v(FOOT_BALL[0], FOOT_BALL[1], FOOT_BALL[2])));
    }
    out
}

fn capsules() -> Vec<Capsule> {
    let c = |name: &'static str, segment: usize, a: Point3<f64>, b: Point3<f64>, radius_m: f64| Capsule {
        name,
        segment,
        a,
        b,
        radius_m,
    };
    let mut out = vec![
        c("pelvis", PELVIS, p(-0.02, 0.065, -0.01), p(-0.02, -0.065, -0.01), 0.11),
        c("abdomen", SPINE, p(0.0, 0.0, 0.0), p(0.0, 0.0, 0.17), 0.12),
        c("l_chest", CHEST, p(0.0, 0.06, 0.03), p(0.0, 0.06, 0.12), 0.11),
        c("r_chest", CHEST, p(0.0, -0.06, 0.03), p(0.0, -0.06, 0.12), 0.11),
        c("neck", NECK, p(0.0, 0.0, 0.0), p(0.01, 0.0, 0.10), 0.05),
        c("head", HEAD, p(0.015, 0.0, 0.04), p(0.015, 0.0, 0.055), 0.095),
    ];
    let heel = p(FOOT_HEEL[0], FOOT_HEEL[1], FOOT_HEEL[2]);
    let ball = p(FOOT_BALL[0], FOOT_BALL[1], FOOT_BALL[2]);
    for (s, names, clav, sho, elb, wri, hip, knee, ankle) in [
        (
            1.0,
            ["l_clavicle", "l_upper_arm", "l_forearm", "l_hand", "l_thigh", "l_shank", "l_foot"],
            L_CLAVICLE,
            L_SHOULDER,
            L_ELBOW,
            L_WRIST,
            L_HIP,
            L_KNEE,
            L_ANKLE,
        ),
        (
            -1.0,
            ["r_clavicle", "r_upper_arm", "r_forearm", "r_hand", "r_thigh", "r_shank", "r_foot"],
            R_CLAVICLE,
            R_SHOULDER,
            R_ELBOW,
            R_WRIST,
            R_HIP,
            R_KNEE,
            R_ANKLE,
        ),
    ] {
        out.push(c(names[0], clav, p(0.0, 0.0, 0.0), p(-0.01, 0.16 * s, 0.0), 0.045));
        out.push(c(names[1], sho, p(0.0, 0.0, 0.0), p(0.0, 0.29 * s, 0.0), 0.05));
        out.push(c(names[2], elb, p(0.0, 0.0, 0.0), p(0.0, 0.25 * s, 0.0), 0.04));
        out.push(c(names[3], wri, p(0.0, 0.0, 0.0), p(0.0, 0.09 * s, 0.0), 0.03));
        out.push(c(names[4], hip, p(0.0, 0.0, 0.0), p(0.0, 0.0, -0.43), 0.07));
        out.push(c(names[5], knee, p(0.0, 0.0, 0.0), p(0.0, 0.0, -0.42), 0.05));
        out.push(c(names[6], ankle, heel, ball, FOOT_RADIUS_M));
    }
    out
}

/// A marker before placement: segment, an anchor inside the body and the direction to push it out
/// along, both in the segment frame.
struct MarkerSeed {
    name: &'static str,
    segment: usize,
    anchor: Vector3<f64>,
    outward: Vector3<f64>,
}

/// A left/right marker pair: names, segments, left anchor, right anchor as if on the left, left outward.
type PairSeed = (&'static str, &'static str, [usize; 2], Vector3<f64>, Vector3<f64>, Vector3<f64>);

fn marker_seeds() -> Vec<MarkerSeed> {
    let m = |name: &'static str, segment: usize, anchor: Vector3<f64>, outward: Vector3<f64>| MarkerSeed {
        name,
        segment,
        anchor,
        outward,
    };
    // Mirror a left-side definition to the right: y -> -y.
    let mir = |a: Vector3<f64>| v(a.x, -a.y, a.z);
    let mut out = Vec::with_capacity(41);
    // Head.
    for (name, anchor, dir) in [
        ("LFHD", v(0.05, 0.04, 0.07), v(0.7, 0.6, 0.4)),
        ("RFHD", mir(v(0.05, 0.04, 0.07)), mir(v(0.7, 0.6, 0.4))),
        ("LBHD", v(-0.03, 0.04, 0.07), v(-0.7, 0.5, 0.4)),
        ("RBHD", mir(v(-0.03, 0.04, 0.07)), mir(v(-0.7, 0.5, 0.4))),
    ] {
        out.push(m(name, HEAD, anchor, dir));
    }
    // Torso.
    out.push(m("C7", CHEST, v(-0.04, 0.0, 0.21), v(-1.0, 0.0, 0.2)));
    out.push(m("T10", CHEST, v(-0.05, 0.0, -0.04), v(-1.0, 0.0, 0.0)));
    out.push(m("CLAV", CHEST, v(0.05, 0.0, 0.17), v(1.0, 0.0, 0.3)));
    out.push(m("STRN", CHEST, v(0.05, 0.0, 0.0), v(1.0, 0.0, 0.0)));
    out.push(m("RBAK", CHEST, v(-0.05, -0.08, 0.06), v(-1.0, -0.3, 0.0)));
    // Arms: (left name, right name, segments, left anchor, right anchor written as if on the left,
    // outward direction on the left); the right side is mirrored. UPA and FRM sit at different distances
    // on the two sides (Plug-in Gait's left/right asymmetry).
    let arms: [PairSeed; 7] = [
        ("LSHO", "RSHO", [L_CLAVICLE, R_CLAVICLE], v(-0.01, 0.155, 0.0), v(-0.01, 0.155, 0.0), v(0.0, 0.2, 1.0)),
        ("LUPA", "RUPA", [L_SHOULDER, R_SHOULDER], v(0.0, 0.14, 0.0), v(0.0, 0.17, 0.0), v(-0.5, 0.0, 1.0)),
        ("LELB", "RELB", [L_SHOULDER, R_SHOULDER], v(0.0, 0.285, 0.0), v(0.0, 0.285, 0.0), v(0.0, 0.0, 1.0)),
        ("LFRM", "RFRM", [L_ELBOW, R_ELBOW], v(0.0, 0.15, 0.0), v(0.0, 0.12, 0.0), v(-0.3, 0.0, 1.0)),
        ("LWRA", "RWRA", [L_ELBOW, R_ELBOW], v(0.02, 0.25, 0.0), v(0.02, 0.25, 0.0), v(1.0, 0.0, 0.0)),
        ("LWRB", "RWRB", [L_ELBOW, R_ELBOW], v(-0.02, 0.25, 0.0), v(-0.02, 0.25, 0.0), v(-1.0, 0.0, 0.0)),
        ("LFIN", "RFIN", [L_WRIST, R_WRIST], v(0.0, 0.08, 0.0), v(0.0, 0.08, 0.0), v(0.0, 0.0, 1.0)),
    ];
    for (l, r, seg, anchor_l, anchor_r_as_left, dir) in arms {
        out.push(m(l, seg[0], anchor_l, dir));
        out.push(m(r, seg[1], mir(anchor_r_as_left), mir(dir)));
    }
    // Pelvis.
    out.push(m("LASI", PELVIS, v(0.06, 0.12, 0.03), v(1.0, 0.3, 0.0)));
    out.push(m("RASI", PELVIS, mir(v(0.06, 0.12, 0.03)), mir(v(1.0, 0.3, 0.0))));
    out.push(m("LPSI", PELVIS, v(-0.08, 0.045, 0.05), v(-1.0, 0.1, 0.2)));
    out.push(m("RPSI", PELVIS, mir(v(-0.08, 0.045, 0.05)), mir(v(-1.0, 0.1, 0.2))));
    // Legs; THI and TIB at different heights on the two sides.
    let legs: [PairSeed; 7] = [
        ("LTHI", "RTHI", [L_HIP, R_HIP], v(0.0, 0.0, -0.25), v(0.0, 0.0, -0.20), v(0.0, 1.0, 0.0)),
        ("LKNE", "RKNE", [L_HIP, R_HIP], v(0.0, 0.0, -0.43), v(0.0, 0.0, -0.43), v(0.0, 1.0, 0.0)),
        ("LTIB", "RTIB", [L_KNEE, R_KNEE], v(0.0, 0.0, -0.22), v(0.0, 0.0, -0.18), v(0.0, 1.0, 0.0)),
        ("LANK", "RANK", [L_KNEE, R_KNEE], v(0.0, 0.0, -0.42), v(0.0, 0.0, -0.42), v(0.0, 1.0, 0.0)),
        ("LHEE", "RHEE", [L_ANKLE, R_ANKLE], v(-0.05, 0.0, -0.04), v(-0.05, 0.0, -0.04), v(-1.0, 0.0, 0.0)),
        ("LTOE", "RTOE", [L_ANKLE, R_ANKLE], v(0.13, 0.0, -0.04), v(0.13, 0.0, -0.04), v(0.0, 0.0, 1.0)),
        ("LMT5", "RMT5", [L_ANKLE, R_ANKLE], v(0.10, 0.0, -0.04), v(0.10, 0.0, -0.04), v(0.0, 1.0, -0.3)),
    ];
    for (l, r, seg, anchor_l, anchor_r_as_left, dir) in legs {
        out.push(m(l, seg[0], anchor_l, dir));
        out.push(m(r, seg[1], mir(anchor_r_as_left), mir(dir)));
    }
    out
}

/// Canonical Plug-in Gait order of the marker set (the order [`Performer::markers`] uses).
pub const MARKER_ORDER: [&str; 41] = [
    "LFHD", "RFHD", "LBHD", "RBHD", "C7", "T10", "CLAV", "STRN", "RBAK", "LSHO", "RSHO", "LUPA", "RUPA", "LELB",
    "RELB", "LFRM", "RFRM", "LWRA", "RWRA", "LWRB", "RWRB", "LFIN", "RFIN", "LASI", "RASI", "LPSI", "RPSI", "LTHI",
    "RTHI", "LKNE", "RKNE", "LTIB", "RTIB", "LANK", "RANK", "LHEE", "RHEE", "LTOE", "RTOE", "LMT5", "RMT5",
];

impl Performer {
    /// The performer with markers of radius `marker_radius_m` walking at `walk_speed_m_s`.
    pub fn new(marker_radius_m: f64, walk_speed_m_s: f64) -> Performer {
        let lap = TAU * PATH_RADIUS_M;
        let strides = (lap / NOMINAL_STRIDE_M).round().max(1.0);
        let mut performer = Performer {
            joints: skeleton(),
            capsules: capsules(),
            markers: Vec::new(),
            marker_radius_m,
            speed_m_s: walk_speed_m_s.max(0.0),
            stride_m: lap / strides,
            gait: Gait::Circle,
            planted: None,
        };
        performer.markers = performer.place_markers();
        performer
    }

    /// The joints, in skeleton order (indices as [`JOINT_NAMES`]).
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// The body capsules.
    pub fn capsules(&self) -> &[Capsule] {
        &self.capsules
    }

    /// The markers, in [`MARKER_ORDER`].
    pub fn markers(&self) -> &[MarkerDef] {
        &self.markers
    }

    /// Marker radius, m.
    pub fn marker_radius_m(&self) -> f64 {
        self.marker_radius_m
    }

    /// Walking speed, m/s.
    pub fn speed_m_s(&self) -> f64 {
        self.speed_m_s
    }

    /// Stride length (two steps) of the gait walked, m.
    pub fn stride_m(&self) -> f64 {
        self.planted.as_ref().map_or(self.stride_m, |pl| pl.stride_m)
    }

    /// The same performer walking `gait`. The planted gait needs a speed above zero: standing still,
    /// both gaits are the same standing pose.
    pub fn with_gait(mut self, gait: Gait) -> Performer {
        self.gait = gait;
        self.planted = None;
        if gait == Gait::Planted && self.speed_m_s > 0.0 {
            let lap = TAU * PATH_RADIUS_M;
            let stride_m = lap / (lap / PLANTED_NOMINAL_STRIDE_M).round().max(1.0);
            self.planted = Some(Planted { stride_m, stride_s: stride_m / self.speed_m_s });
        }
        self
    }

    /// The gait walked.
    pub fn gait(&self) -> Gait {
        self.gait
    }

    /// The true foot contacts of the planted gait walked from stage time 0 with a starting T-pose of
    /// `t_pose_s` seconds (as [`Performer::walk_pose`]; 0 for [`Performer::pose`]), every stance that
    /// begins before `until_s`, ordered by start. A stance the walk starts in begins at 0; the last may
    /// end after `until_s`. Empty for the circle gait, whose feet never stand still while walking.
    pub fn stance_intervals(&self, t_pose_s: f64, until_s: f64) -> Vec<Stance> {
        let Some(pl) = &self.planted else { return Vec::new() };
        let hold = t_pose_s.max(0.0);
        let first_phase = if hold > 0.0 { PLANTED_HOLD_PHASE } else { 0.0 };
        let last_phase = self.planted_clock(pl, until_s, hold).phase;
        let mut out = Vec::new();
        for side in Side::BOTH {
            let mut k = (first_phase - side.phase_offset()).floor() - 1.0;
            loop {
                let land = k + side.phase_offset();
                if land >= last_phase {
                    break;
                }
                k += 1.0;
                let end_s = self.phase_time(pl, land + PLANTED_DUTY, hold);
                if end_s <= 0.0 || land + PLANTED_DUTY <= first_phase {
                    continue;
                }
                let start_s = if hold > 0.0 && land <= PLANTED_HOLD_PHASE {
                    0.0
                } else {
                    self.phase_time(pl, land, hold).max(0.0)
                };
                out.push(Stance { side, start_s, end_s });
            }
        }
        out.sort_by(|a, b| a.start_s.total_cmp(&b.start_s));
        out
    }

    /// Time of one lap of the circle, s (`None` when standing still). The motion repeats with it.
    pub fn period_s(&self) -> Option<f64> {
        (self.speed_m_s > 0.0).then(|| TAU * PATH_RADIUS_M / self.speed_m_s)
    }

    /// Index of the joint (segment) called `name`.
    pub fn segment_index(name: &str) -> Option<usize> {
        JOINT_NAMES.iter().position(|n| *n == name)
    }

    fn forward_kinematics(
        &self,
        root: Isometry3<f64>,
        local: &[UnitQuaternion<f64>; JOINT_COUNT],
    ) -> Vec<Isometry3<f64>> {
        let mut out: Vec<Isometry3<f64>> = Vec::with_capacity(JOINT_COUNT);
        for (i, j) in self.joints.iter().enumerate() {
            let iso = match j.parent {
                None => root,
                Some(parent) => out[parent] * Isometry3::from_parts(Translation3::from(j.offset_m), local[i]),
            };
            out.push(iso);
        }
        out
    }

    /// The rest pose (T-pose): every local rotation the identity, the body facing +x with the pelvis
    /// above the world origin and both feet flat on the floor.
    pub fn t_pose(&self) -> Pose {
        let root = Isometry3::translation(0.0, 0.0, T_POSE_PELVIS_HEIGHT_M);
        Pose {
            time_s: 0.0,
            world_from_segment: self.forward_kinematics(root, &[UnitQuaternion::identity(); JOINT_COUNT]),
        }
    }

    /// The pose at stage time `t` (seconds): walking from `t = 0`.
    pub fn pose(&self, t: f64) -> Pose {
        if let Some(pl) = &self.planted {
            return self.planted_pose(pl, t, 0.0).0;
        }
        self.gait_pose(self.speed_m_s * t, 1.0, t)
    }

    /// The walk with a T-pose at its start: the performer stands in the T-pose (at the walk's start
    /// point, facing along the path) for `t_pose_s` seconds, then blends into the walk over
    /// [`T_POSE_BLEND_S`] (every local rotation slerped from the identity to the gait's with a smoothstep
    /// weight, and the distance walked the integral of that weight times the speed, so the motion stays
    /// C1). `t_pose_s <= 0` is [`Performer::pose`].
    ///
    /// The planted gait holds its T-pose with the feet flat on the floor and starts from it the same
    /// way, except that the pelvis's height, its oscillations and the toe-out blend in with the quintic
    /// smootherstep (flat to second order, so the straight knees of the T-pose start bending smoothly)
    /// and the steps keep their cadence from the start: the first steps are short, as the pelvis is slow.
    pub fn walk_pose(&self, t: f64, t_pose_s: f64) -> Pose {
        if let Some(pl) = &self.planted {
            return self.planted_pose(pl, t, t_pose_s.max(0.0)).0;
        }
        if t_pose_s <= 0.0 {
            return self.pose(t);
        }
        let u = ((t - t_pose_s) / T_POSE_BLEND_S).clamp(0.0, 1.0);
        let w = u * u * (3.0 - 2.0 * u);
        // Integral of the smoothstep over the blend: (u^3 - u^4 / 2) * blend.
        let walked_s = if t >= t_pose_s + T_POSE_BLEND_S {
            t - t_pose_s - 0.5 * T_POSE_BLEND_S
        } else {
            (u.powi(3) - 0.5 * u.powi(4)) * T_POSE_BLEND_S
        };
        self.gait_pose(self.speed_m_s * walked_s, w, t)
    }

    /// A static trial: the T-pose at the origin facing +x, feet on the floor (the same floor contact as
    /// every other pose), for every `t`.
    pub fn static_pose(&self, t: f64) -> Pose {
        let local = [UnitQuaternion::identity(); JOINT_COUNT];
        self.grounded(Isometry3::translation(0.0, 0.0, T_POSE_PELVIS_HEIGHT_M), &local, t)
    }

    /// Forward kinematics from a root pose and per-joint local rotations (indexed like [`JOINT_NAMES`]),
    /// then the whole body lifted so its lowest foot touches the floor (as every other pose): the
    /// building block of the scripted trials in [`crate::scenarios`].
    pub fn pose_from_local(&self, root: Isometry3<f64>, local: &[UnitQuaternion<f64>; JOINT_COUNT], t: f64) -> Pose {
        self.grounded(root, local, t)
    }

    /// A range-of-motion trial at the origin, facing +x: starting from the T-pose, every joint a
    /// skeleton solver calibrates moves through a wide range at its own frequency (no two the same, so
    /// the trial covers combinations): hips (flexion -15..55 deg, abduction +-25, rotation +-20), knees
    /// (0..70 flexion), ankles (+-20), shoulders (+-45 on each axis about the T-pose), elbows (0..90),
    /// wrists (+-20), spine, chest and neck (+-12 each axis), head (+-25 yaw). The amplitudes ramp in
    /// over the first second. The pelvis stays over the origin; the lower foot stays on the floor.
    pub fn rom_pose(&self, t: f64) -> Pose {
        let u = t.clamp(0.0, 1.0);
        let ramp = u * u * (3.0 - 2.0 * u);
        let s = |period_s: f64, phase: f64| ramp * (TAU * t / period_s + phase).sin();
        let mut local = [UnitQuaternion::identity(); JOINT_COUNT];
        let ball = |x: f64, y: f64, z: f64| UnitQuaternion::from_scaled_axis(v(x, y, z));
        local[SPINE] = ball(deg(12.0) * s(5.3, 0.0), deg(12.0) * s(6.1, 1.0), deg(12.0) * s(4.7, 2.0));
        local[CHEST] = ball(deg(10.0) * s(5.9, 0.5), deg(10.0) * s(4.3, 1.5), deg(10.0) * s(6.7, 2.5));
        local[NECK] = ball(deg(12.0) * s(3.7, 0.3), deg(12.0) * s(4.1, 1.3), deg(12.0) * s(3.3, 2.3));
        local[HEAD] = ball(deg(10.0) * s(2.9, 0.7), deg(10.0) * s(3.1, 1.7), deg(25.0) * s(3.9, 2.7));
        local[L_CLAVICLE] = ball(deg(6.0) * s(4.9, 0.2), 0.0, deg(6.0) * s(5.7, 1.2));
        local[R_CLAVICLE] = ball(deg(6.0) * s(5.1, 0.4), 0.0, deg(6.0) * s(4.5, 1.4));
        local[L_SHOULDER] = ball(deg(45.0) * s(3.1, 0.0), deg(45.0) * s(3.7, 1.1), deg(45.0) * s(4.3, 2.2));
        local[R_SHOULDER] = ball(deg(45.0) * s(3.3, 0.6), deg(45.0) * s(3.9, 1.7), deg(45.0) * s(4.1, 2.8));
        local[L_ELBOW] = rz(-deg(45.0) * (ramp - s(2.3, 0.0)));
        local[R_ELBOW] = rz(deg(45.0) * (ramp - s(2.5, 0.9)));
        local[L_WRIST] = ball(deg(20.0) * s(1.9, 0.0), deg(20.0) * s(2.1, 1.0), deg(20.0) * s(1.7, 2.0));
        local[R_WRIST] = ball(deg(20.0) * s(2.0, 0.5), deg(20.0) * s(1.8, 1.5), deg(20.0) * s(2.2, 2.5));
        let hip = |p_flex: f64, p_abd: f64, p_rot: f64, phase: f64, side: f64| {
            ry(-(deg(20.0) * ramp + deg(35.0) * s(p_flex, phase)))
                * rx(side * deg(25.0) * s(p_abd, phase + 1.0))
                * rz(side * deg(20.0) * s(p_rot, phase + 2.0))
        };
        local[L_HIP] = hip(3.5, 4.5, 5.5, 0.0, 1.0);
        local[R_HIP] = hip(3.8, 4.9, 5.1, 1.6, -1.0);
        local[L_KNEE] = ry(deg(35.0) * (ramp - s(2.7, 0.4)));
        local[R_KNEE] = ry(deg(35.0) * (ramp - s(2.9, 2.0)));
        local[L_ANKLE] = ry(deg(20.0) * s(1.6, 0.0)) * rx(deg(12.0) * s(2.4, 1.0));
        local[R_ANKLE] = ry(deg(20.0) * s(1.7, 0.8)) * rx(deg(12.0) * s(2.6, 1.8));
        self.grounded(Isometry3::translation(0.0, 0.0, T_POSE_PELVIS_HEIGHT_M), &local, t)
    }

    /// The walking pose after distance `d` (m) along the path, with the gait's local rotations and the
    /// pelvis's own rotation relative to the heading weighted by `w` (0: the T-pose facing along the path;
    /// 1: the gait).
    fn gait_pose(&self, d: f64, w: f64, t: f64) -> Pose {
        let alpha = d / PATH_RADIUS_M; // angle around the circle
        let heading = alpha + FRAC_PI_2;
        let th = TAU * d / self.stride_m; // gait phase angle: 0 = left heel strike
        let GaitTerms { mut local, pelvis_yaw, pelvis_roll, lean, tilt, sway } = self.gait_terms(th);

        let centre = v(PATH_RADIUS_M * alpha.cos(), PATH_RADIUS_M * alpha.sin(), 0.0);
        let root = if w >= 1.0 {
            let sideways = rz(heading) * v(0.0, sway, 0.0);
            let rotation = rz(heading + pelvis_yaw) * rx(pelvis_roll - lean) * ry(tilt);
            Isometry3::from_parts(Translation3::from(centre + sideways), rotation)
        } else {
            // Fractional powers of rotations (exact and defined for every angle, unlike slerp near pi).
            let frac = |q: UnitQuaternion<f64>| UnitQuaternion::from_scaled_axis(q.scaled_axis() * w);
            for q in &mut local {
                *q = frac(*q);
            }
            let sideways = rz(heading) * v(0.0, w * sway, 0.0);
            let rotation = rz(heading) * frac(rz(pelvis_yaw) * rx(pelvis_roll - lean) * ry(tilt));
            Isometry3::from_parts(Translation3::from(centre + sideways), rotation)
        };
        self.grounded(root, &local, t)
    }

    /// The gait's local rotations and pelvis terms at gait phase angle `th` (rad; 0 = left heel strike).
    fn gait_terms(&self, th: f64) -> GaitTerms {
        let (c, s) = (th.cos(), th.sin());
        // Lean into the (left) turn: half of the angle that balances the centripetal acceleration.
        let lean = 0.5 * (self.speed_m_s * self.speed_m_s / (PATH_RADIUS_M * 9.81)).atan();

        // Pelvis: rotation (left side forward at left heel strike), obliquity (swing side drops),
        // anterior tilt with a double-frequency wobble, lateral sway over the stance foot.
        let pelvis_yaw = deg(-4.0) * c;
        let pelvis_roll = deg(4.0) * (th + TAU * 0.05).sin();
        let tilt = deg(6.0) + deg(1.5) * (2.0 * th).cos();
        let sway = 0.02 * s;
        let thorax_yaw = deg(3.0) * c; // thorax counter-rotates against the pelvis
        let yaw_c = thorax_yaw - pelvis_yaw;

        let mut local = [UnitQuaternion::identity(); JOINT_COUNT];
        local[SPINE] = rz(0.5 * yaw_c) * rx(-0.6 * pelvis_roll) * ry(-tilt + deg(2.0));
        local[CHEST] = rz(0.5 * yaw_c) * ry(deg(2.0));
        local[NECK] = ry(deg(5.0));
        local[HEAD] = rz(-thorax_yaw + deg(6.0)) * rx(0.7 * lean - 0.4 * pelvis_roll) * ry(deg(6.0));

        // Arms hang 8 deg abducted and swing against the same-side leg; the elbow flexes more forward.
        let hang = deg(90.0 - 8.0);
        let flex_l = deg(4.0 - 16.0 * c);
        let flex_r = deg(4.0 + 16.0 * c);
        local[L_SHOULDER] = ry(-flex_l) * rx(-hang);
        local[R_SHOULDER] = ry(-flex_r) * rx(hang);
        local[L_ELBOW] = rz(-deg(22.0 - 10.0 * c));
        local[R_ELBOW] = rz(deg(22.0 + 10.0 * c));
        local[L_WRIST] = rz(-deg(5.0));
        local[R_WRIST] = rz(deg(5.0));

        // Legs; the right leg runs half a stride behind the left.
        let toe_out = deg(5.0);
        let (hip_l, abd_l, knee_l, ankle_l) = leg_angles(th);
        let (hip_r, abd_r, knee_r, ankle_r) = leg_angles(th + std::f64::consts::PI);
        local[L_HIP] = ry(-hip_l) * rx(abd_l) * rz(toe_out);
        local[R_HIP] = ry(-hip_r) * rx(-abd_r) * rz(-toe_out);
        local[L_KNEE] = ry(knee_l);
        local[R_KNEE] = ry(knee_r);
        local[L_ANKLE] = ry(-ankle_l);
        local[R_ANKLE] = ry(-ankle_r);

        GaitTerms { local, pelvis_yaw, pelvis_roll, lean, tilt, sway }
    }

    /// The planted gait's clock at stage time `t` with a starting T-pose of `hold` seconds (0: none).
    /// The phase advances at the full cadence from the end of the hold; the distance walked is the
    /// smoothstep-weighted one of [`Performer::walk_pose`].
    fn planted_clock(&self, pl: &Planted, t: f64, hold: f64) -> PlantedClock {
        if hold <= 0.0 {
            return PlantedClock { phase: t / pl.stride_s, d: self.speed_m_s * t, w: 1.0, w_p: 1.0 };
        }
        let tau = t - hold;
        let u = (tau / T_POSE_BLEND_S).clamp(0.0, 1.0);
        let walked_s = if tau >= T_POSE_BLEND_S {
            tau - 0.5 * T_POSE_BLEND_S
        } else {
            (u.powi(3) - 0.5 * u.powi(4)) * T_POSE_BLEND_S
        };
        PlantedClock {
            phase: PLANTED_HOLD_PHASE + tau.max(0.0) / pl.stride_s,
            d: self.speed_m_s * walked_s,
            w: u * u * (3.0 - 2.0 * u),
            w_p: u.powi(3) * (10.0 - 15.0 * u + 6.0 * u * u),
        }
    }

    /// Stage time at which the planted gait reaches `phase` (the inverse of [`Performer::planted_clock`]
    /// after the hold; phases before the hold's map to times before its end).
    fn phase_time(&self, pl: &Planted, phase: f64, hold: f64) -> f64 {
        if hold <= 0.0 {
            phase * pl.stride_s
        } else {
            hold + (phase - PLANTED_HOLD_PHASE) * pl.stride_s
        }
    }

    /// Footprint of stance `k` of foot `side` (it lands at phase `k + phase_offset`): under the path
    /// where the pelvis is at mid-stance, the track half a hip width to its side, the foot along the
    /// path's heading turned out by the toe-out. Stances that have begun when the walk starts out of a
    /// T-pose stand where the T-pose put the feet.
    fn footprint(&self, pl: &Planted, side: Side, k: f64, hold: f64) -> Footprint {
        let land = k + side.phase_offset();
        let radius = PATH_RADIUS_M - side.sign() * self.joints[side.hip()].offset_m.y.abs();
        if hold > 0.0 && land <= PLANTED_HOLD_PHASE {
            return Footprint { angle: 0.0, radius, heading: FRAC_PI_2 };
        }
        let c = self.planted_clock(pl, self.phase_time(pl, land + 0.5 * PLANTED_DUTY, hold), hold);
        let angle = c.d / PATH_RADIUS_M;
        Footprint { angle, radius, heading: angle + FRAC_PI_2 + side.sign() * TOE_OUT_RAD * c.w_p }
    }

    /// Where foot `side` is at gait phase `phase`: on its footprint through the stance; in swing carried
    /// from one footprint to the next around the circle (polar angle, radius and heading by the cubic
    /// smoothstep, so it leaves and lands at zero speed), lifted by `PLANTED_SWING_LIFT_M sin^3(pi u)`
    /// (zero speed and acceleration at both ends: a foot lifted from under a straight leg, as the first
    /// step out of the T-pose is, bends the knee by the square root of the lift, which stays C1 only if
    /// the lift starts as u^3), flat.
    fn foot_target(&self, pl: &Planted, side: Side, phase: f64, hold: f64) -> FootTarget {
        let psi = phase - side.phase_offset();
        let k = psi.floor();
        let f = psi - k;
        let a = self.footprint(pl, side, k, hold);
        if f < PLANTED_DUTY {
            return FootTarget { ankle: a.ankle(), rotation: rz(a.heading) };
        }
        let b = self.footprint(pl, side, k + 1.0, hold);
        let u = (f - PLANTED_DUTY) / (1.0 - PLANTED_DUTY);
        let s = u * u * (3.0 - 2.0 * u);
        let lerp = |x: f64, y: f64| x + (y - x) * s;
        let (angle, radius) = (lerp(a.angle, b.angle), lerp(a.radius, b.radius));
        let lift = PLANTED_SWING_LIFT_M * (std::f64::consts::PI * u).sin().powi(3);
        FootTarget {
            ankle: p(radius * angle.cos(), radius * angle.sin(), ANKLE_FLAT_Z_M + lift),
            rotation: rz(lerp(a.heading, b.heading)),
        }
    }

    /// The planted gait's pelvis at clock `c` with its height left at 0, and the upper body's local
    /// rotations (the circle gait's at the same phase, weighted by the blend).
    fn planted_root(&self, c: &PlantedClock) -> (Isometry3<f64>, [UnitQuaternion<f64>; JOINT_COUNT]) {
        let th = TAU * c.phase;
        let GaitTerms { mut local, pelvis_yaw, pelvis_roll, lean, tilt, sway } = self.gait_terms(th);
        let frac = |q: UnitQuaternion<f64>, w: f64| UnitQuaternion::from_scaled_axis(q.scaled_axis() * w);
        for q in &mut local {
            *q = frac(*q, c.w);
        }
        let alpha = c.d / PATH_RADIUS_M;
        let heading = alpha + FRAC_PI_2;
        let centre = v(PATH_RADIUS_M * alpha.cos(), PATH_RADIUS_M * alpha.sin(), 0.0);
        let sideways = rz(heading) * v(0.0, c.w_p * sway, 0.0);
        let rotation = rz(heading) * frac(rz(pelvis_yaw) * rx(pelvis_roll - lean) * ry(tilt), c.w_p);
        (Isometry3::from_parts(Translation3::from(centre + sideways), rotation), local)
    }

    /// Analytic inverse kinematics of leg `side` from the pelvis pose `root` to the foot `target`:
    /// the knee's flexion from the hip-ankle distance (law of cosines), the thigh turned so the ankle
    /// lands on the target with the knee's hinge axis as close as it can be to the foot's lateral axis
    /// (the leg swings in the foot's plane, so the foot's heading is taken by the hip, not the ankle),
    /// the ankle's rotation whatever puts the foot in its target rotation. Returns the hip, knee and
    /// ankle local rotations and how far the target is beyond the leg's reach (m, <= 0 when reached).
    fn leg_ik(
        &self,
        root: &Isometry3<f64>,
        side: Side,
        target: &FootTarget,
    ) -> (UnitQuaternion<f64>, UnitQuaternion<f64>, UnitQuaternion<f64>, f64) {
        let l1 = self.joints[side.knee()].offset_m.norm();
        let l2 = self.joints[side.ankle()].offset_m.norm();
        let hip = root * Point3::from(self.joints[side.hip()].offset_m);
        let d = target.ankle - hip;
        let dist = d.norm();
        let excess = dist - (l1 + l2);
        let kappa = ((dist * dist - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)).clamp(-1.0, 1.0).acos();
        // The ankle in the thigh's frame (thigh along -z, the knee flexing about +y).
        let a = v(-l2 * kappa.sin(), 0.0, -l1 - l2 * kappa.cos()).normalize();
        let u = if dist > 1e-12 { d / dist } else { -Vector3::z() };
        let lateral = target.rotation * Vector3::y();
        let k = (lateral - u * lateral.dot(&u)).try_normalize(1e-12).unwrap_or_else(|| u.cross(&Vector3::x()));
        let from = Matrix3::from_columns(&[a, Vector3::y(), a.cross(&Vector3::y())]);
        let to = Matrix3::from_columns(&[u, k, u.cross(&k)]);
        let thigh = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(to * from.transpose()));
        let knee = ry(kappa);
        let ankle = (thigh * knee).inverse() * target.rotation;
        (root.rotation.inverse() * thigh, knee, ankle, excess)
    }

    /// The planted gait's pose at stage time `t` with a starting T-pose of `hold` seconds, and the
    /// largest amount by which a foot target was beyond its leg's reach (m; <= 0: both feet on target).
    ///
    /// The pelvis height: for each foot, the highest pelvis that keeps the foot's target within
    /// `PLANTED_REACH` of the leg's length (the hip on the sphere of that radius about the target, over
    /// the hip's horizontal place, which does not depend on the height); the smooth minimum of the two
    /// (log-sum-exp, [`PLANTED_HEIGHT_SOFTNESS_M`]: never above either, C-infinity in them), so the
    /// pelvis rides as high as the legs allow with the knees never straight. Out of the T-pose the
    /// reach fraction blends from 1 (straight legs) and the temperature from 0 (the exact minimum: the
    /// T-pose's own height) with the clock's `w_p`; both weights start flat, so the height stays C1.
    fn planted_pose(&self, pl: &Planted, t: f64, hold: f64) -> (Pose, f64) {
        let c = self.planted_clock(pl, t, hold);
        let (mut root, mut local) = self.planted_root(&c);
        let leg = self.joints[L_KNEE].offset_m.norm() + self.joints[L_ANKLE].offset_m.norm();
        let reach = leg * (1.0 - c.w_p * (1.0 - PLANTED_REACH));
        let targets = Side::BOTH.map(|side| self.foot_target(pl, side, c.phase, hold));
        let limits = Side::BOTH.map(|side| {
            let target = &targets[side as usize];
            let hip = root * Point3::from(self.joints[side.hip()].offset_m);
            let horizontal = (target.ankle - hip).xy().norm();
            target.ankle.z + (reach * reach - horizontal * horizontal).max(0.0).sqrt() - hip.z
        });
        root.translation.vector.z =
            if c.w_p > 0.0 { soft_min(&limits, c.w_p * PLANTED_HEIGHT_SOFTNESS_M) } else { limits[0].min(limits[1]) };
        let mut worst = f64::NEG_INFINITY;
        for side in Side::BOTH {
            let (hip, knee, ankle, excess) = self.leg_ik(&root, side, &targets[side as usize]);
            local[side.hip()] = hip;
            local[side.knee()] = knee;
            local[side.ankle()] = ankle;
            worst = worst.max(excess);
        }
        (Pose { time_s: t, world_from_segment: self.forward_kinematics(root, &local) }, worst)
    }

    /// Forward kinematics from `root` and `local`, then the whole body lifted so its lowest foot touches
    /// the floor.
    fn grounded(&self, root: Isometry3<f64>, local: &[UnitQuaternion<f64>; JOINT_COUNT], t: f64) -> Pose {
        let mut world = self.forward_kinematics(root, local);

        // Put the lowest foot on the floor (smooth minimum over the foot capsules' end spheres).
        let heel = p(FOOT_HEEL[0], FOOT_HEEL[1], FOOT_HEEL[2]);
        let ball = p(FOOT_BALL[0], FOOT_BALL[1], FOOT_BALL[2]);
        let lows = [
            (world[L_ANKLE] * heel).z - FOOT_RADIUS_M,
            (world[L_ANKLE] * ball).z - FOOT_RADIUS_M,
            (world[R_ANKLE] * heel).z - FOOT_RADIUS_M,
            (world[R_ANKLE] * ball).z - FOOT_RADIUS_M,
        ];
        let lift = -soft_min(&lows, CONTACT_SOFTNESS_M);
        for iso in &mut world {
            iso.translation.vector.z += lift;
        }
        Pose { time_s: t, world_from_segment: world }
    }

    /// The performer as the skeleton solver's subject: its true joints and bone offsets and its markers
    /// on their segments, i.e. what a perfect subject calibration would give. Joint kinds as its gait
    /// moves them: knees hinge about +y, elbows about +z (right) and -z (left, flexed with `rz(-a)`),
    /// 0-150 degrees; head_end, hands and toes never rotate (fixed); shoulders and hips are balls up to
    /// 150 degrees, every other joint a ball up to 90.
    pub fn subject(&self) -> Subject {
        let hinge = |axis| JointKind::Hinge { axis, min_rad: 0.0, max_rad: 150f64.to_radians() };
        let joints = self
            .joints
            .iter()
            .enumerate()
            .map(|(i, j)| {
                let kind = match i {
                    PELVIS => JointKind::Root,
                    L_KNEE | R_KNEE => hinge(Vector3::y_axis()),
                    L_ELBOW => hinge(-Vector3::z_axis()),
                    R_ELBOW => hinge(Vector3::z_axis()),
                    HEAD_END | L_HAND | R_HAND | L_TOE | R_TOE => JointKind::Fixed,
                    L_SHOULDER | R_SHOULDER | L_HIP | R_HIP => JointKind::Ball { max_angle_rad: 150f64.to_radians() },
                    _ => JointKind::Ball { max_angle_rad: 90f64.to_radians() },
                };
                SkeletonJoint { name: j.name.to_string(), parent: j.parent, offset_m: j.offset_m, kind }
            })
            .collect();
        let markers = self
            .markers
            .iter()
            .map(|m| MarkerAttachment { name: m.name.to_string(), segment: m.segment, offset_m: m.offset_m })
            .collect();
        Subject { skeleton: Skeleton { joints }, markers }
    }

    /// `pose` as the skeleton solver's pose of [`Performer::subject`] (local rotation = parent^-1 *
    /// child; the root's is its world rotation).
    pub fn skeleton_pose(&self, pose: &Pose) -> SkeletonPose {
        let w = &pose.world_from_segment;
        SkeletonPose {
            root_position_m: w.first().map_or_else(Vector3::zeros, |r| r.translation.vector),
            rotations: self
                .joints
                .iter()
                .enumerate()
                .map(|(i, j)| match j.parent {
                    None => w[i].rotation,
                    Some(par) => w[par].rotation.inverse() * w[i].rotation,
                })
                .collect(),
        }
    }

    /// World positions of every marker in `pose`, m.
    pub fn marker_positions(&self, pose: &Pose) -> Vec<Point3<f64>> {
        self.markers.iter().map(|m| pose.world_from_segment[m.segment] * Point3::from(m.offset_m)).collect()
    }

    /// Every capsule placed in the world for `pose`.
    pub fn world_capsules(&self, pose: &Pose) -> Vec<WorldCapsule> {
        self.capsules
            .iter()
            .map(|c| {
                let iso = &pose.world_from_segment[c.segment];
                WorldCapsule { a: iso * c.a, b: iso * c.b, radius_m: c.radius_m }
            })
            .collect()
    }

    /// Push every marker seed out to the skin (the union of the T-pose capsules grown by the marker
    /// radius and [`MARKER_BASE_M`]).
    fn place_markers(&self) -> Vec<MarkerDef> {
        let pose = self.t_pose();
        let caps = self.world_capsules(&pose);
        let clearance = self.marker_radius_m + MARKER_BASE_M;
        let inside = |q: &Point3<f64>| caps.iter().any(|c| c.signed_distance(q) < clearance);
        let mut seeds = marker_seeds();
        seeds.sort_by_key(|s| MARKER_ORDER.iter().position(|n| *n == s.name).unwrap_or(usize::MAX));
        seeds
            .into_iter()
            .map(|seed| {
                let iso = pose.world_from_segment[seed.segment];
                let anchor = iso * Point3::from(seed.anchor);
                let dir = iso.rotation * seed.outward.normalize();
                // March outward in 0.5 mm steps to 0.4 m, remember the last point still inside, then
                // bisect the crossing after it to 1e-9 m.
                const STEP: f64 = 0.0005;
                let mut last_inside = None;
                let mut s = 0.0;
                while s <= 0.4 {
                    if inside(&(anchor + dir * s)) {
                        last_inside = Some(s);
                    }
                    s += STEP;
                }
                let depth = match last_inside {
                    None => 0.0,
                    Some(s_in) => {
                        let (mut lo, mut hi) = (s_in, s_in + STEP);
                        while hi - lo > 1e-10 {
                            let mid = 0.5 * (lo + hi);
                            if inside(&(anchor + dir * mid)) {
                                lo = mid;
                            } else {
                                hi = mid;
                            }
                        }
                        hi + 1e-9
                    }
                };
                let world = anchor + dir * depth;
                MarkerDef { name: seed.name, segment: seed.segment, offset_m: (iso.inverse() * world).coords }
            })
            .collect()
    }
}

/// Smooth minimum `-tau ln sum exp(-x_i / tau)`: never above `min(x)`, at most `tau ln n` below it.
fn soft_min(x: &[f64], tau: f64) -> f64 {
    let m = x.iter().copied().fold(f64::INFINITY, f64::min);
    let sum: f64 = x.iter().map(|xi| (-(xi - m) / tau).exp()).sum();
    m - tau * sum.ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn performer() -> Performer {
        Performer::new(0.007, 1.2)
    }

    /// Sample times over two laps at 120 Hz.
    fn times(p: &Performer) -> impl Iterator<Item = f64> {
        let period = p.period_s().unwrap_or(10.0);
        let n = (2.0 * period * 120.0) as usize;
        (0..n).map(|k| k as f64 / 120.0)
    }

    #[test]
    fn counts_and_unique_names() {
        let p = performer();
        assert!(p.joints().len() >= 15, "{} joints", p.joints().len());
        assert_eq!(p.joints().len(), JOINT_NAMES.len());
        for (i, j) in p.joints().iter().enumerate() {
            assert_eq!(j.name, JOINT_NAMES[i]);
            assert!(j.parent.is_none_or(|par| par < i), "parents precede children");
        }
        assert!(p.markers().len() >= 41);
        let mut names: Vec<&str> = p.markers().iter().map(|m| m.name).collect();
        assert_eq!(names, MARKER_ORDER.to_vec());
        names.sort_unstable();
        names.dedup();
        assert_eq!(names.len(), p.markers().len(), "marker names unique");
        assert!(p.capsules().len() >= 20);
    }

    /// T-pose anatomy of a ~1.75 m adult (tolerances: a few cm, anthropometric tables vary that much).
    #[test]
    fn t_pose_proportions() {
        let p = performer();
        let pose = p.t_pose();
        let head_top = pose.joint_position(HEAD_END).z;
        assert!((head_top - 1.75).abs() < 0.02, "stature {head_top}");
        let span = pose.joint_position(L_HAND).y - pose.joint_position(R_HAND).y;
        assert!((1.5..1.8).contains(&span), "knuckle span {span}");
        assert!((pose.joint_position(L_HIP).z - 0.93).abs() < 0.02);
        assert!((pose.joint_position(L_SHOULDER).z - 1.46).abs() < 0.03);
        // Feet flat: the sole is on the floor.
        let caps = p.world_capsules(&pose);
        let foot = caps[p.capsules().iter().position(|c| c.name == "l_foot").unwrap()];
        assert!((foot.a.z - FOOT_RADIUS_M).abs() < 1e-12 && (foot.b.z - FOOT_RADIUS_M).abs() < 1e-12);
    }

    /// Every marker rests on the skin in the T-pose: its sphere is at least MARKER_BASE_M off every
    /// capsule (to 1e-6 m) and within 0.1 mm of that for one of them (placement bisects to 1e-9 m).
    #[test]
    fn markers_sit_on_the_skin_in_t_pose() {
        let p = performer();
        let pose = p.t_pose();
        let caps = p.world_capsules(&pose);
        for (m, pos) in p.markers().iter().zip(p.marker_positions(&pose)) {
            let gaps: Vec<f64> =
                caps.iter().map(|c| c.signed_distance(&pos) - p.marker_radius_m() - MARKER_BASE_M).collect();
            let min = gaps.iter().copied().fold(f64::INFINITY, f64::min);
            assert!(min > -1e-6, "{} penetrates a capsule by {min}", m.name);
            assert!(min < 1e-4, "{} floats {min} m above the skin", m.name);
            // Never on a joint centre.
            for (j, name) in JOINT_NAMES.iter().enumerate() {
                assert!((pose.joint_position(j) - pos).norm() > 0.03, "{} near joint {name}", m.name);
            }
        }
    }

    /// During the walk, limbs swing into other segments' capsules now and then; count how often a
    /// marker centre is inside a capsule, and how often its sphere dips into one. Requirement: in at
    /// least 99 % of (marker, frame) pairs the marker centre is outside every capsule, and in at least
    /// 99 % the sphere does not touch any (a sphere dipping into the capsule it rests on would hide the
    /// marker from the cameras facing it).
    #[test]
    fn markers_stay_outside_capsules_while_walking() {
        let p = performer();
        let (mut inside, mut total, mut sphere_overlaps) = (0usize, 0usize, 0usize);
        let mut worst: Vec<(f64, &str, &str)> = Vec::new();
        let mut sunk: Vec<(f64, &str, &str)> = Vec::new();
        for t in times(&p) {
            let pose = p.pose(t);
            let caps = p.world_capsules(&pose);
            for (m, pos) in p.markers().iter().zip(p.marker_positions(&pose)) {
                total += 1;
                let mut hit = false;
                let mut overlap = false;
                for (ci, c) in caps.iter().enumerate() {
                    let d = c.signed_distance(&pos);
                    if d < p.marker_radius_m() {
                        overlap = true;
                        sunk.push((d - p.marker_radius_m(), m.name, p.capsules()[ci].name));
                    }
                    if d < 0.0 {
                        hit = true;
                        worst.push((d, m.name, p.capsules()[ci].name));
                    }
                }
                inside += usize::from(hit);
                sphere_overlaps += usize::from(overlap);
            }
        }
        worst.sort_by(|a, b| a.0.total_cmp(&b.0));
        worst.dedup_by(|a, b| a.1 == b.1 && a.2 == b.2);
        let frac = inside as f64 / total as f64;
        println!("marker centres inside some capsule while walking: {inside}/{total} = {:.4} %", 100.0 * frac);
        println!(
            "marker spheres dipping into some capsule: {sphere_overlaps}/{total} = {:.4} %",
            100.0 * sphere_overlaps as f64 / total as f64
        );
        println!("deepest (marker, capsule) cases: {:?}", &worst[..worst.len().min(6)]);
        sunk.sort_by(|a, b| a.0.total_cmp(&b.0));
        sunk.dedup_by(|a, b| a.1 == b.1 && a.2 == b.2);
        println!("sunk spheres, deepest per (marker, capsule): {:?}", &sunk[..sunk.len().min(6)]);
        assert!(frac < 0.01, "{frac}");
        assert!((sphere_overlaps as f64) < 0.01 * total as f64, "{sphere_overlaps}");
    }

    /// FK sanity: every bone keeps its rest length at every instant (to 1e-9 m: rigid transforms only).
    #[test]
    fn bone_lengths_are_constant() {
        let p = performer();
        for t in times(&p).step_by(7) {
            let pose = p.pose(t);
            for (i, j) in p.joints().iter().enumerate() {
                if let Some(par) = j.parent {
                    let len = (pose.joint_position(i) - pose.joint_position(par)).norm();
                    assert!((len - j.offset_m.norm()).abs() < 1e-9, "{} at {t}", j.name);
                }
            }
        }
    }

    /// The feet never sink below the floor (1 mm) and one of them is always near it (within 1 cm).
    #[test]
    fn feet_stay_on_or_above_the_floor() {
        let p = performer();
        let foot_markers: Vec<usize> = p
            .markers()
            .iter()
            .enumerate()
            .filter(|(_, m)| ["LHEE", "RHEE", "LTOE", "RTOE", "LMT5", "RMT5", "LANK", "RANK"].contains(&m.name))
            .map(|(i, _)| i)
            .collect();
        let mut lowest_max: f64 = 0.0;
        for t in times(&p) {
            let pose = p.pose(t);
            for j in [L_ANKLE, L_TOE, R_ANKLE, R_TOE] {
                assert!(pose.joint_position(j).z >= -1e-3, "joint {} at {t}", JOINT_NAMES[j]);
            }
            let mk = p.marker_positions(&pose);
            for &i in &foot_markers {
                assert!(mk[i].z - p.marker_radius_m() >= -1e-3, "{} at {t}", p.markers()[i].name);
            }
            let low =
                p.world_capsules(&pose).iter().map(|c| c.a.z.min(c.b.z) - c.radius_m).fold(f64::INFINITY, f64::min);
            assert!(low >= -1e-9, "a capsule below the floor at {t}: {low}");
            lowest_max = lowest_max.max(low);
        }
        assert!(lowest_max < 0.01, "the performer floats: {lowest_max}");
    }

    /// Every marker stays inside the 4 x 4 m floor area and below 2.5 m.
    #[test]
    fn performer_stays_inside_the_volume() {
        let p = performer();
        let (mut max_xy, mut max_z): (f64, f64) = (0.0, 0.0);
        for t in times(&p) {
            let pose = p.pose(t);
            for m in p.marker_positions(&pose).iter().chain(pose.joint_positions().iter()) {
                max_xy = max_xy.max(m.x.abs()).max(m.y.abs());
                max_z = max_z.max(m.z);
            }
        }
        println!("extent: |x|,|y| <= {max_xy:.3} m, z <= {max_z:.3} m");
        assert!(max_xy < 2.0 && max_z < 2.5);
    }

    /// Smooth and periodic: the pose after one lap equals the pose now (1e-9 m), and marker velocity
    /// (central differences, h = 1 ms) changes by at most 2 m/s over 1 ms (no kinks: with a kink the
    /// velocity would jump by its full size).
    #[test]
    fn motion_is_periodic_and_smooth() {
        let p = performer();
        let period = p.period_s().unwrap();
        for t in [0.0, 1.3, 4.7] {
            let a = p.marker_positions(&p.pose(t));
            let b = p.marker_positions(&p.pose(t + period));
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).norm() < 1e-9);
            }
        }
        // Largest velocity change over h, from central differences with step h: proportional to h for
        // a C1 motion, but not shrinking with h across a kink.
        let max_dv = |h: f64| -> (f64, f64, usize) {
            let vel = |t: f64| -> Vec<Vector3<f64>> {
                let a = p.marker_positions(&p.pose(t - h));
                let b = p.marker_positions(&p.pose(t + h));
                a.iter().zip(&b).map(|(x, y)| (y - x) / (2.0 * h)).collect()
            };
            let (mut dv, mut vmax, mut which) = (0.0f64, 0.0f64, 0);
            for k in 0..3000 {
                let t = k as f64 * 0.0021;
                let (v0, v1) = (vel(t), vel(t + h));
                for (i, (a, b)) in v0.iter().zip(&v1).enumerate() {
                    if (a - b).norm() > dv {
                        dv = (a - b).norm();
                        which = i;
                    }
                    vmax = vmax.max(a.norm());
                }
            }
            (dv, vmax, which)
        };
        let (dv1, vmax, which) = max_dv(1e-3);
        let (dv2, _, _) = max_dv(0.5e-3);
        println!(
            "max marker speed {vmax:.2} m/s; max acceleration {:.1} m/s^2 ({}), at h/2: {:.1} m/s^2",
            dv1 / 1e-3,
            p.markers()[which].name,
            dv2 / 0.5e-3
        );
        assert!(vmax < 8.0, "{vmax}");
        assert!(dv2 < 0.6 * dv1, "velocity jumps: {dv1} over 1 ms, {dv2} over 0.5 ms");
    }

    /// The walk with a starting T-pose: T-pose shape during the hold, the plain walk (shifted by half
    /// the blend) after it, and C1 through the blend (the same velocity-change test as above).
    #[test]
    fn walk_starts_from_a_t_pose_and_blends_smoothly() {
        let p = performer();
        let hold = 1.0;
        let rest = p.t_pose();
        let rel = |pose: &Pose| -> Vec<Point3<f64>> {
            let inv = pose.world_from_segment[PELVIS].inverse();
            pose.joint_positions().iter().map(|q| inv * q).collect()
        };
        for t in [0.0, 0.4, 0.99] {
            for (a, b) in rel(&p.walk_pose(t, hold)).iter().zip(&rel(&rest)) {
                assert!((a - b).norm() < 1e-9, "not a T-pose at {t}");
            }
        }
        // After the blend the walk is the plain walk, started half a blend late (1e-9 m: rounding).
        for t in [hold + T_POSE_BLEND_S, 3.7, 9.1] {
            let a = p.marker_positions(&p.walk_pose(t, hold));
            let b = p.marker_positions(&p.pose(t - hold - 0.5 * T_POSE_BLEND_S));
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).norm() < 1e-9, "at {t}: {x} vs {y}");
            }
        }
        let vel = |t: f64, h: f64| -> Vec<Vector3<f64>> {
            let a = p.marker_positions(&p.walk_pose(t - h, hold));
            let b = p.marker_positions(&p.walk_pose(t + h, hold));
            a.iter().zip(&b).map(|(x, y)| (y - x) / (2.0 * h)).collect()
        };
        let max_dv = |h: f64| -> f64 {
            let mut dv = 0.0f64;
            for k in 0..700 {
                let t = 0.8 + k as f64 * 0.002;
                for (a, b) in vel(t, h).iter().zip(&vel(t + h, h)) {
                    dv = dv.max((a - b).norm());
                }
            }
            dv
        };
        let (dv1, dv2) = (max_dv(1e-3), max_dv(0.5e-3));
        // C1: halving h halves the velocity change (0.6 leaves room for rounding); a kink would not shrink.
        assert!(dv2 < 0.6 * dv1, "velocity jumps in the blend: {dv1} over 1 ms, {dv2} over 0.5 ms");
        for t in (0..400).map(|k| k as f64 * 0.01) {
            for j in [L_ANKLE, L_TOE, R_ANKLE, R_TOE] {
                assert!(p.walk_pose(t, hold).joint_position(j).z >= -1e-3, "{} under the floor at {t}", JOINT_NAMES[j]);
            }
        }
    }

    /// The static trial is still and on the floor; the range of motion moves the joints it promises
    /// through their ranges, keeps the lowest foot on the floor and the pelvis over the origin.
    #[test]
    fn static_and_range_of_motion_trials() {
        let p = performer();
        let (a, b) = (p.static_pose(0.0), p.static_pose(17.0));
        assert_eq!(a.joint_positions(), b.joint_positions());
        let lows = |pose: &Pose| {
            p.world_capsules(pose).iter().map(|c| c.a.z.min(c.b.z) - c.radius_m).fold(f64::INFINITY, f64::min)
        };
        assert!(lows(&a).abs() < 0.01, "static trial not on the floor: {}", lows(&a));
        let angle = |pose: &Pose, j: usize| {
            let parent = p.joints()[j].parent.unwrap_or(PELVIS);
            (pose.world_from_segment[parent].rotation.inverse() * pose.world_from_segment[j].rotation).angle()
        };
        let (mut knee, mut elbow, mut hip, mut shoulder) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for t in (0..3000).map(|k| k as f64 / 100.0) {
            let pose = p.rom_pose(t);
            let low = lows(&pose);
            assert!((-1e-9..0.01).contains(&low), "lowest point {low} m at {t}");
            let pelvis = pose.joint_position(PELVIS);
            assert!(pelvis.x.hypot(pelvis.y) < 1e-9, "the pelvis left the origin at {t}");
            knee = knee.max(angle(&pose, L_KNEE));
            elbow = elbow.max(angle(&pose, R_ELBOW));
            hip = hip.max(angle(&pose, R_HIP));
            shoulder = shoulder.max(angle(&pose, L_SHOULDER));
        }
        // Knee and elbow peak at 70 and 90 deg; hip and shoulder combine three axes (>= 55 and 60 deg).
        assert!(knee.to_degrees() > 65.0 && elbow.to_degrees() > 85.0, "knee {knee}, elbow {elbow}");
        assert!(hip.to_degrees() > 55.0 && shoulder.to_degrees() > 60.0, "hip {hip}, shoulder {shoulder}");
    }

    fn planted() -> Performer {
        Performer::new(0.007, 1.2).with_gait(Gait::Planted)
    }

    /// The planted gait's pelvis heights are an adult's walking (below the T-pose's 0.99 m, a bob of
    /// 2-8 cm: the stance leg's knee never straight), the stride 0.94 m (8 per lap); the circle gait is
    /// untouched by the choice; standing still both are the standing pose.
    #[test]
    fn planted_gait_heights_and_stride() {
        let p = planted();
        assert!((p.stride_m() - TAU * PATH_RADIUS_M / 8.0).abs() < 1e-12);
        let z: Vec<f64> = (0..400).map(|k| p.pose(k as f64 / 400.0).joint_position(PELVIS).z).collect();
        let (lo, hi) = (z.iter().copied().fold(f64::INFINITY, f64::min), z.iter().copied().fold(0.0, f64::max));
        println!("planted: stride {:.4} m; pelvis {lo:.4} .. {hi:.4} m", p.stride_m());
        assert!(hi < T_POSE_PELVIS_HEIGHT_M && hi > 0.93, "{hi}");
        assert!((0.02..0.08).contains(&(hi - lo)), "bob {}", hi - lo);
        assert_eq!(Performer::new(0.007, 1.2).with_gait(Gait::Circle).pose(2.3), performer().pose(2.3));
        let still = Performer::new(0.007, 0.0).with_gait(Gait::Planted);
        assert_eq!(still.pose(1.0), Performer::new(0.007, 0.0).pose(1.0));
        assert!(still.stance_intervals(1.0, 5.0).is_empty());
    }

    /// Sample times of the planted tests: 12 s at 240 Hz.
    fn planted_times() -> impl Iterator<Item = f64> {
        (0..12 * 240).map(|k| k as f64 / 240.0)
    }

    /// Every foot target is reached (the analytic leg IK is exact: no target beyond the leg), with and
    /// without the starting T-pose; joint angles stay within the subject's limits (knee 0..150, hip
    /// under 150, ankle under 90 degrees: `Performer::subject`) and the knee never straightens fully
    /// except in the T-pose itself.
    #[test]
    fn planted_feet_are_always_reached() {
        let p = planted();
        let pl = p.planted.clone().unwrap();
        for hold in [0.0, 1.5] {
            let (mut worst, mut knee_max, mut ankle_max, mut hip_max) = (f64::NEG_INFINITY, 0.0f64, 0.0f64, 0.0f64);
            for t in planted_times() {
                let (pose, excess) = p.planted_pose(&pl, t, hold);
                worst = worst.max(excess);
                let sp = p.skeleton_pose(&pose);
                for side in Side::BOTH {
                    knee_max = knee_max.max(sp.rotations[side.knee()].angle());
                    ankle_max = ankle_max.max(sp.rotations[side.ankle()].angle());
                    hip_max = hip_max.max(sp.rotations[side.hip()].angle());
                    // Flexion only: the hinge about +y, positive.
                    let k = sp.rotations[side.knee()].scaled_axis();
                    assert!(k.x.abs() < 1e-9 && k.z.abs() < 1e-9 && k.y >= 0.0, "knee {k:?} at {t}");
                }
            }
            println!(
                "hold {hold}: reach excess max {:.4} m; knee max {:.1}, ankle {:.1}, hip {:.1} deg",
                worst,
                knee_max.to_degrees(),
                ankle_max.to_degrees(),
                hip_max.to_degrees()
            );
            // The T-pose's straight legs reach exactly (excess 0, to rounding); walking, at least 0.5 %.
            assert!(worst < 1e-9, "a foot out of reach by {worst} m");
            assert!(knee_max.to_degrees() < 150.0 && ankle_max.to_degrees() < 90.0 && hip_max.to_degrees() < 150.0);
        }
    }

    /// The stance feet stay put: over every true stance (`stance_intervals`), ankle and toe joints stay
    /// within 1e-6 m of where they landed (the IK is exact to rounding; acos of a nearly straight knee
    /// loses about sqrt(eps) ~ 1e-8 rad, 1e-8 m at the foot), flat on the floor (ankle 8 cm up, the
    /// sole's lowest point at z = 0 to 1e-9). Between stances the foot moves: its speed is over 0.05 m/s
    /// in the middle 80 % of every swing, so the intervals are the true contacts and nothing else is.
    #[test]
    fn planted_stance_feet_do_not_move() {
        let p = planted();
        for hold in [0.0, 1.5] {
            let stances = p.stance_intervals(hold, 12.0);
            assert!(stances.len() >= 2 * 12, "{} stances in 12 s", stances.len());
            let mut worst = 0.0f64;
            for s in &stances {
                let at = |t: f64| p.walk_pose(t, hold);
                let (a0, t0) =
                    (at(s.start_s).joint_position(s.side.ankle()), at(s.start_s).joint_position(s.side.toe()));
                assert!((a0.z - ANKLE_FLAT_Z_M).abs() < 1e-9, "ankle at {} on landing at {}", a0.z, s.start_s);
                let n = ((s.end_s - s.start_s) * 240.0).ceil() as usize;
                for i in 0..=n {
                    let t = s.start_s + (s.end_s - s.start_s) * i as f64 / n as f64;
                    let pose = at(t);
                    worst = worst.max((pose.joint_position(s.side.ankle()) - a0).norm());
                    worst = worst.max((pose.joint_position(s.side.toe()) - t0).norm());
                    let caps = p.world_capsules(&pose);
                    let foot = caps
                        [p.capsules().iter().position(|c| c.name == ["l_foot", "r_foot"][s.side as usize]).unwrap()];
                    assert!(
                        (foot.a.z - foot.radius_m).abs() < 1e-9 && (foot.b.z - foot.radius_m).abs() < 1e-9,
                        "not flat at {t}"
                    );
                }
            }
            println!("hold {hold}: {} stances, stance foot moved at most {worst:.2e} m", stances.len());
            assert!(worst < 1e-6, "{worst}");
            // Swing: consecutive stances of one foot, the middle of the gap between them.
            for side in Side::BOTH {
                let own: Vec<&Stance> = stances.iter().filter(|s| s.side == side).collect();
                for pair in own.windows(2) {
                    let (a, b) = (pair[0].end_s, pair[1].start_s);
                    assert!(b > a + 0.2, "swing {a}..{b} too short");
                    for i in 1..10 {
                        let t = a + (b - a) * i as f64 / 10.0;
                        let h = 1e-3;
                        let v = (p.walk_pose(t + h, hold).joint_position(side.ankle())
                            - p.walk_pose(t - h, hold).joint_position(side.ankle()))
                        .norm()
                            / (2.0 * h);
                        assert!(v > 0.05, "{side:?} foot still ({v} m/s) in swing at {t}");
                    }
                }
            }
        }
    }

    /// Floor: no capsule under it ever (1e-9 m); the swing foot clears it (its lowest point at least
    /// 1 mm up in the middle 80 % of every swing and 2 cm in the middle half: the lift is 6 cm sin^3,
    /// 1.8 mm at a tenth of the swing, 2.1 cm at a quarter); one foot always on it.
    #[test]
    fn planted_feet_stay_on_or_above_the_floor() {
        let p = planted();
        let hold = 1.5;
        let stances = p.stance_intervals(hold, 12.0);
        let foot_idx =
            |side: Side| p.capsules().iter().position(|c| c.name == ["l_foot", "r_foot"][side as usize]).unwrap();
        let mut min_clear = f64::INFINITY;
        for t in planted_times() {
            let pose = p.walk_pose(t, hold);
            let caps = p.world_capsules(&pose);
            let low = caps.iter().map(|c| c.a.z.min(c.b.z) - c.radius_m).fold(f64::INFINITY, f64::min);
            assert!(low >= -1e-9, "under the floor at {t}: {low}");
            assert!(low < 1e-9, "nobody on the floor at {t}: {low}");
            for side in Side::BOTH {
                let own: Vec<&Stance> = stances.iter().filter(|s| s.side == side).collect();
                for pair in own.windows(2) {
                    let (a, b) = (pair[0].end_s, pair[1].start_s);
                    let c = caps[foot_idx(side)];
                    let clear = c.a.z.min(c.b.z) - c.radius_m;
                    if t > a + 0.1 * (b - a) && t < b - 0.1 * (b - a) {
                        min_clear = min_clear.min(clear);
                        assert!(clear > 0.001, "{side:?} swing foot {clear} m up at {t}");
                    }
                    if t > a + 0.25 * (b - a) && t < b - 0.25 * (b - a) {
                        assert!(clear > 0.02, "{side:?} swing foot {clear} m up at {t}");
                    }
                }
            }
        }
        println!("swing foot clearance (middle 80 % of swing) at least {:.1} mm", min_clear * 1e3);
    }

    /// C1 and on the circle at the speed: velocity changes shrink with the step (the test of
    /// `motion_is_periodic_and_smooth`) through the hold, the blend and the steps' hand-overs; the pelvis
    /// goes round the circle (1.2 m +- 3 cm) at 1.2 m/s (lap time +-0.1 %), periodic over a lap.
    #[test]
    fn planted_gait_is_smooth_periodic_and_on_the_circle() {
        let p = planted();
        let period = p.period_s().unwrap();
        for t in [0.3, 2.9] {
            let (a, b) = (p.marker_positions(&p.pose(t)), p.marker_positions(&p.pose(t + period)));
            for (x, y) in a.iter().zip(&b) {
                assert!((x - y).norm() < 1e-9, "not periodic at {t}");
            }
        }
        for hold in [0.0, 1.5] {
            let vel = |t: f64, h: f64| -> Vec<Vector3<f64>> {
                let a = p.marker_positions(&p.walk_pose(t - h, hold));
                let b = p.marker_positions(&p.walk_pose(t + h, hold));
                let mut v: Vec<Vector3<f64>> = a.iter().zip(&b).map(|(x, y)| (y - x) / (2.0 * h)).collect();
                let (ja, jb) = (p.walk_pose(t - h, hold).joint_positions(), p.walk_pose(t + h, hold).joint_positions());
                v.extend(ja.iter().zip(&jb).map(|(x, y)| (y - x) / (2.0 * h)));
                v
            };
            let max_dv = |h: f64| -> (f64, f64, f64, usize) {
                let (mut dv, mut vmax, mut when, mut which) = (0.0f64, 0.0f64, 0.0, 0);
                for k in 0..2500 {
                    let t = 1.2 + k as f64 * 0.0021;
                    let (v0, v1) = (vel(t, h), vel(t + h, h));
                    for (i, (a, b)) in v0.iter().zip(&v1).enumerate() {
                        if (a - b).norm() > dv {
                            (dv, when, which) = ((a - b).norm(), t, i);
                        }
                        vmax = vmax.max(a.norm());
                    }
                }
                (dv, vmax, when, which)
            };
            let ((dv1, vmax, when, which), (dv2, _, _, _)) = (max_dv(1e-3), max_dv(0.5e-3));
            println!(
                "hold {hold}: max speed {vmax:.2} m/s; velocity change {dv1:.4} over 1 ms (at {when:.4} s, point {which}), {dv2:.4} over 0.5 ms"
            );
            assert!(vmax < 8.0, "{vmax}");
            assert!(dv2 < 0.6 * dv1, "velocity jumps: {dv1} over 1 ms, {dv2} over 0.5 ms");
        }
        let mut length = 0.0;
        let mut last = p.pose(0.0).joint_position(PELVIS);
        for k in 1..=1200 {
            let q = p.pose(period * k as f64 / 1200.0).joint_position(PELVIS);
            assert!((q.x.hypot(q.y) - PATH_RADIUS_M).abs() < 0.03, "off the circle: {q}");
            length += (q.xy() - last.xy()).norm();
            last = q;
        }
        let along = length / period;
        println!("pelvis ground speed {along:.3} m/s (path with its sway)");
        assert!((along - 1.2).abs() < 0.06, "{along}");
    }

    /// The hold is the T-pose (joints relative to the pelvis equal the rest pose's to 1e-6 m: the leg
    /// IK reproduces the straight legs) with the feet flat on the floor.
    #[test]
    fn planted_walk_starts_from_a_t_pose() {
        let p = planted();
        let rest = p.t_pose();
        let rel = |pose: &Pose| -> Vec<Point3<f64>> {
            let inv = pose.world_from_segment[PELVIS].inverse();
            pose.joint_positions().iter().map(|q| inv * q).collect()
        };
        for t in [0.0, 0.7, 1.49] {
            let pose = p.walk_pose(t, 1.5);
            for (a, b) in rel(&pose).iter().zip(&rel(&rest)) {
                assert!((a - b).norm() < 1e-6, "not a T-pose at {t}: {a} vs {b}");
            }
            assert!((pose.joint_position(L_ANKLE).z - ANKLE_FLAT_Z_M).abs() < 1e-9);
        }
        let s = p.stance_intervals(1.5, 5.0);
        assert!(s[0].start_s.abs() < 1e-12 && s[1].start_s.abs() < 1e-12, "{s:?}");
        assert!(s.iter().all(|x| x.end_s > x.start_s + 0.3));
    }

    #[test]
    fn standing_still_is_static() {
        let p = Performer::new(0.007, 0.0);
        assert!(p.period_s().is_none());
        let a = p.marker_positions(&p.pose(0.0));
        let b = p.marker_positions(&p.pose(12.0));
        assert_eq!(a, b);
    }

    #[test]
    fn segment_distances() {
        let (a, b) = (p(0.0, 0.0, 0.0), p(1.0, 0.0, 0.0));
        assert!((segment_segment_distance_sq(&a, &b, &p(0.5, 1.0, -1.0), &p(0.5, 1.0, 1.0)) - 1.0).abs() < 1e-15);
        assert!((segment_segment_distance_sq(&a, &b, &p(2.0, 1.0, 0.0), &p(3.0, 1.0, 0.0)) - 2.0).abs() < 1e-15);
        assert!((segment_segment_distance_sq(&a, &b, &p(0.2, 0.5, 0.0), &p(0.8, 0.5, 0.0)) - 0.25).abs() < 1e-15);
        assert!((segment_segment_distance_sq(&a, &a, &p(0.0, 3.0, 0.0), &p(0.0, 3.0, 0.0)) - 9.0).abs() < 1e-15);
        assert!((point_segment_distance_sq(&p(-1.0, 1.0, 0.0), &a, &b) - 2.0).abs() < 1e-15);
    }
}
