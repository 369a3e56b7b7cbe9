//! The tracking scenarios of issue 4: hands and feet crossing, two performers, a marker knocked off.
//!
//! Each is a pure function of stage time, like the rest of the stage.
//!
//! - **Crossing hands** ([`crossing_hands_pose`]): the performer stands at the origin facing +x, the
//!   torso upright and still, and steps in place (one foot lifted every [`STEP_PERIOD_S`] / 2, the
//!   lifted foot crossed in front of the other on alternate steps: hip flexion 40 deg, knee 50 deg,
//!   hip adduction up to 30 deg: the lifted ankle passes 12.7 cm beyond the standing one, in front
//!   of and above it). The arms alternate every [`ARM_CYCLE_S`] / 2 between a clap (palms
//!   facing, the hands meeting at the midline) and a crossing: the left hand palm up and 4.3 cm higher,
//!   the right palm down 4.3 cm lower, sliding past each other until each wrist is 17 cm beyond the
//!   midline, so the markers on the back of the forearms and hands (`LFRM`, `LFIN` under the left
//!   arm; `RFRM`, `RFIN` on top of the right one) pass within 3.3 cm (measured: `LFIN`-`RFIN`).
//!   The wrist positions are scripted (in front of the chest); the elbows follow by
//!   two-link inverse kinematics with the elbows pointing down and out; each segment's frame is built
//!   from its bone direction and the direction its back (rest +z) should face. Every switch between
//!   clap and crossing happens while the hands are apart (smoothstep blends), so the motion is C1.
//! - **Two performers** ([`two_performers_poses`]): the walk of [`crate::performer`] on two circles of
//!   radius [`crate::performer::PATH_RADIUS_M`] centred at `(-TWO_PERFORMER_OFFSET_M, 0)` and
//!   `(+TWO_PERFORMER_OFFSET_M, 0)`; the second performer is the first turned half a turn about the
//!   origin and started [`SECOND_PERFORMER_DELAY_S`] later in its gait cycle (the same place on its
//!   circle), so the two pass face to face 0.8 m apart (pelvis to pelvis) once per lap. The second
//!   performer's markers are named with the prefix [`SECOND_PERFORMER_PREFIX`].
//! - **Marker knocked off** ([`knocked_off_marker`]): the walk (with its T-pose start), and at
//!   [`KNOCK_OFF_AT_S`] the marker [`KNOCKED_OFF_MARKER`] leaves its segment with the velocity it had,
//!   falls under gravity and lies still on the floor (its centre one marker radius up) from the
//!   moment it lands.

use std::f64::consts::TAU;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::performer::{
    Performer, Pose, JOINT_NAMES, L_ANKLE, L_ELBOW, L_HIP, L_KNEE, L_SHOULDER, L_WRIST, PELVIS, R_ANKLE, R_ELBOW,
    R_HIP, R_KNEE, R_SHOULDER, R_WRIST, T_POSE_BLEND_S, T_POSE_PELVIS_HEIGHT_M,
};

/// Period of the arms' clap + crossing cycle, s (the clap in the first half, the crossing in the
/// second).
pub const ARM_CYCLE_S: f64 = 4.0;
/// Period of the stepping in place, s (each foot lifted once).
pub const STEP_PERIOD_S: f64 = 1.2;
/// Vertical offset of the two hands while they cross, m.
pub const CROSSING_HEIGHT_OFFSET_M: f64 = 0.086;
/// Half the distance between the centres of the two performers' circles, m.
pub const TWO_PERFORMER_OFFSET_M: f64 = 0.8;
/// The second performer's gait runs this much ahead of the first's, s.
pub const SECOND_PERFORMER_DELAY_S: f64 = 0.37;
/// Prefix of the second performer's marker names.
pub const SECOND_PERFORMER_PREFIX: &str = "p2_";
/// Stage time at which [`KNOCKED_OFF_MARKER`] falls off, s.
pub const KNOCK_OFF_AT_S: f64 = 4.0;
/// The marker that falls off in the marker-knocked-off scenario.
pub const KNOCKED_OFF_MARKER: &str = "RWRA";
/// Gravity, m/s^2.
pub const GRAVITY_M_S2: f64 = 9.81;

/// Upper arm and forearm lengths of the performer (shoulder -> elbow, elbow -> wrist), m.
const UPPER_ARM_M: f64 = 0.29;
const FOREARM_M: f64 = 0.25;

fn smoothstep(x: f64) -> f64 {
    let u = x.clamp(0.0, 1.0);
    u * u * (3.0 - 2.0 * u)
}

fn rx(a: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a)
}

fn ry(a: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::y_axis(), a)
}

/// The rotation of a segment whose rest bone direction is `side * y` (left +1, right -1) pointing
/// along `bone` in the world, its rest +z turned as near `up` as the bone allows. `None` when `up` is
/// parallel to the bone.
fn segment_rotation(side: f64, bone: &Vector3<f64>, up: &Vector3<f64>) -> Option<UnitQuaternion<f64>> {
    let y = bone.try_normalize(1e-12)? * side;
    let z = (up - y * up.dot(&y)).try_normalize(1e-9)?;
    let x = y.cross(&z);
    let m = Matrix3::from_columns(&[x, y, z]);
    Some(UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m)))
}

/// Two-link inverse kinematics: the elbow for a wrist at `w` from a shoulder at `s`, bending towards
/// `pole`. The reach is clamped just short of a straight arm.
fn elbow_position(s: &Point3<f64>, w: &Point3<f64>, pole: &Vector3<f64>) -> Point3<f64> {
    let sw = w - s;
    let d = sw.norm().clamp(0.05, UPPER_ARM_M + FOREARM_M - 1e-3);
    let axis = sw.try_normalize(1e-12).unwrap_or_else(Vector3::x);
    let a = (UPPER_ARM_M * UPPER_ARM_M - FOREARM_M * FOREARM_M + d * d) / (2.0 * d);
    let h = (UPPER_ARM_M * UPPER_ARM_M - a * a).max(0.0).sqrt();
    let perp = (pole - axis * pole.dot(&axis)).try_normalize(1e-9).unwrap_or_else(|| -Vector3::z());
    s + axis * a + perp * h
}

/// Arms: 0 while clapping, 1 while crossing (changes only while the hands are apart).
fn crossing_mode(t: f64) -> f64 {
    let w = (t - 0.425 * ARM_CYCLE_S).rem_euclid(ARM_CYCLE_S);
    let blend = 0.15 * ARM_CYCLE_S;
    smoothstep(w / blend) * (1.0 - smoothstep((w - 0.5 * ARM_CYCLE_S) / blend))
}

/// Arms: 0 apart, 1 together (clap) or crossed.
fn hands_closeness(t: f64) -> f64 {
    0.5 * (1.0 - (TAU * t / (0.5 * ARM_CYCLE_S)).cos())
}

/// The crossing-hands trial at stage time `t` (see the module documentation), after `t_pose_s`
/// seconds of T-pose (as the walk's: the T-pose held, then every local rotation blended in over
/// [`T_POSE_BLEND_S`] with a smoothstep weight on its fractional power; the motion's own clock starts
/// at the end of the hold). `t_pose_s <= 0` starts the trial at once.
pub fn crossing_hands_pose(perf: &Performer, t: f64, t_pose_s: f64) -> Pose {
    if t_pose_s <= 0.0 {
        return crossing_hands_motion(perf, t);
    }
    let tm = (t - t_pose_s).max(0.0);
    let w = smoothstep((t - t_pose_s) / T_POSE_BLEND_S);
    let (root, mut local) = crossing_hands_local(perf, tm);
    for q in &mut local {
        *q = UnitQuaternion::from_scaled_axis(q.scaled_axis() * w);
    }
    perf.pose_from_local(root, &local, t)
}

fn crossing_hands_motion(perf: &Performer, t: f64) -> Pose {
    let (root, local) = crossing_hands_local(perf, t);
    perf.pose_from_local(root, &local, t)
}

/// Root pose and local rotations of the crossing-hands trial at motion time `t`.
fn crossing_hands_local(perf: &Performer, t: f64) -> (Isometry3<f64>, [UnitQuaternion<f64>; JOINT_NAMES.len()]) {
    let mut local = [UnitQuaternion::identity(); JOINT_NAMES.len()];
    let rest = perf.t_pose();
    let root = Isometry3::translation(0.0, 0.0, T_POSE_PELVIS_HEIGHT_M);
    // Shoulders in the root's frame (the torso stays as in the T-pose).
    let pelvis = rest.joint_position(PELVIS);
    let shoulder = |j: usize| Point3::from(rest.joint_position(j) - pelvis);

    // Arms.
    let m = crossing_mode(t);
    let c = hands_closeness(t);
    let (apart, clap, crossed) = (0.32, 0.055, -0.17);
    let y_l = apart - c * (apart - ((1.0 - m) * clap + m * crossed));
    let dz = 0.5 * m * CROSSING_HEIGHT_OFFSET_M;
    let (forward, height) = (0.40, 0.30);
    for (side, sho, elb, wri, y, z) in
        [(1.0, L_SHOULDER, L_ELBOW, L_WRIST, y_l, height + dz), (-1.0, R_SHOULDER, R_ELBOW, R_WRIST, -y_l, height - dz)]
    {
        let s = shoulder(sho);
        let w = Point3::new(forward, y, z);
        let e = elbow_position(&s, &w, &Vector3::new(-0.2, 0.5 * side, -1.0));
        // The back of the hand: lateral while clapping, down (left) / up (right) while crossing.
        let back = Vector3::new(0.0, side * (1.0 - m), -side * m);
        let upper = segment_rotation(side, &(e - s), &Vector3::z()).unwrap_or_else(UnitQuaternion::identity);
        let fore = segment_rotation(side, &(w - e), &back).unwrap_or(upper);
        local[sho] = upper;
        local[elb] = upper.inverse() * fore;
        local[wri] = UnitQuaternion::identity();
    }

    // Legs: step in place, the lifted foot crossed in front of the other on alternate steps.
    let ph = TAU * t / STEP_PERIOD_S;
    let lift_l = ph.sin().max(0.0).powi(2);
    let lift_r = (-ph).sin().max(0.0).powi(2);
    let cross = 0.5 * (1.0 - (0.5 * ph).cos());
    for (side, hip, knee, ankle, lift) in
        [(1.0, L_HIP, L_KNEE, L_ANKLE, lift_l), (-1.0, R_HIP, R_KNEE, R_ANKLE, lift_r)]
    {
        let adduct = 30f64.to_radians() * lift * cross;
        local[hip] = ry(-40f64.to_radians() * lift) * rx(-side * adduct);
        local[knee] = ry(50f64.to_radians() * lift);
        local[ankle] = ry(10f64.to_radians() * lift);
    }
    (root, local)
}

/// The two performers' poses at stage time `t` (see the module documentation).
pub fn two_performers_poses(perf: &Performer, t: f64, t_pose_s: f64) -> (Pose, Pose) {
    let mut first = perf.walk_pose(t, t_pose_s);
    let mut second = perf.walk_pose(t + SECOND_PERFORMER_DELAY_S, t_pose_s);
    // The second performer's gait is ahead: turn it back to the first one's place on the circle.
    let lead = perf.speed_m_s() * SECOND_PERFORMER_DELAY_S / crate::performer::PATH_RADIUS_M;
    let move_first = Isometry3::translation(-TWO_PERFORMER_OFFSET_M, 0.0, 0.0);
    let move_second = Isometry3::from_parts(
        Translation3::new(TWO_PERFORMER_OFFSET_M, 0.0, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI - lead),
    );
    for iso in &mut first.world_from_segment {
        *iso = move_first * *iso;
    }
    for iso in &mut second.world_from_segment {
        *iso = move_second * *iso;
    }
    (first, second)
}

/// Where the knocked-off marker is at `t` once it has fallen (`None` before [`KNOCK_OFF_AT_S`]):
/// `attached(t)` is the marker's position were it still on its segment.
pub fn knocked_off_marker(attached: impl Fn(f64) -> Point3<f64>, t: f64, marker_radius_m: f64) -> Option<Point3<f64>> {
    let t0 = KNOCK_OFF_AT_S;
    if t < t0 {
        return None;
    }
    let h = 1e-4;
    let p0 = attached(t0);
    let v0 = (attached(t0 + h) - attached(t0 - h)) / (2.0 * h);
    // Landing: z0 + vz tau - g tau^2 / 2 = radius.
    let (z0, vz, g) = (p0.z - marker_radius_m, v0.z, GRAVITY_M_S2);
    let land = if z0 <= 0.0 { 0.0 } else { (vz + (vz * vz + 2.0 * g * z0).sqrt()) / g };
    let tau = (t - t0).min(land);
    let mut p = p0 + v0 * tau;
    p.z = (p0.z + vz * tau - 0.5 * g * tau * tau).max(marker_radius_m);
    Some(p)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::performer::MARKER_ORDER;

    fn idx(name: &str) -> usize {
        MARKER_ORDER.iter().position(|n| *n == name).unwrap_or(usize::MAX)
    }

    /// The crossing-hands trial, 8 s at 240 Hz: the closest approach between a left-hand/wrist marker
    /// and a right-hand/wrist marker is 1.4..3.5 cm (spheres of 14 mm never overlap, and they do pass
    /// within 3.5 cm; measured 33.0 mm, LFIN-RFIN), the hands pass each other (each wrist > 10 cm
    /// beyond the midline), the lifted foot crosses in front of the other (the ankles pass each other
    /// side to side by more than 10 cm, staying more than 6 cm apart in 3D, with foot markers of the
    /// two feet within 6 cm of each other), and the lower foot stays on the floor.
    #[test]
    fn crossing_hands_cross_and_come_close() {
        let perf = Performer::new(0.007, 1.2);
        let left = ["LWRA", "LWRB", "LFIN", "LFRM"].map(idx);
        let right = ["RWRA", "RWRB", "RFIN", "RFRM"].map(idx);
        let (mut closest, mut pair) = (f64::INFINITY, (0, 0));
        let (mut min_y_l, mut feet_gap) = (f64::INFINITY, f64::INFINITY);
        let (left_foot, right_foot) =
            (["LANK", "LHEE", "LTOE", "LMT5"].map(idx), ["RANK", "RHEE", "RTOE", "RMT5"].map(idx));
        let (mut feet_closest, mut ankles_3d) = (f64::INFINITY, f64::INFINITY);
        let mut low_max = 0.0f64;
        for k in 0..(8 * 240) {
            let t = f64::from(k) / 240.0;
            let pose = crossing_hands_pose(&perf, t, 0.0);
            let mk = perf.marker_positions(&pose);
            for &a in &left {
                for &b in &right {
                    let d = (mk[a] - mk[b]).norm();
                    if d < closest {
                        closest = d;
                        pair = (a, b);
                    }
                }
            }
            min_y_l = min_y_l.min(pose.joint_position(L_WRIST).y);
            for &a in &left_foot {
                for &b in &right_foot {
                    feet_closest = feet_closest.min((mk[a] - mk[b]).norm());
                }
            }
            ankles_3d = ankles_3d.min((pose.joint_position(L_ANKLE) - pose.joint_position(R_ANKLE)).norm());
            feet_gap = feet_gap.min(pose.joint_position(L_ANKLE).y - pose.joint_position(R_ANKLE).y);
            let low =
                perf.world_capsules(&pose).iter().map(|c| c.a.z.min(c.b.z) - c.radius_m).fold(f64::INFINITY, f64::min);
            assert!(low > -1e-9, "below the floor at {t}");
            low_max = low_max.max(low);
        }
        println!(
            "closest hand markers: {} - {} at {:.1} mm; left wrist reaches y = {min_y_l:.3} m",
            MARKER_ORDER[pair.0],
            MARKER_ORDER[pair.1],
            closest * 1e3
        );
        assert!((0.014..0.035).contains(&closest), "{closest}");
        assert!(min_y_l < -0.10);
        // The lifted foot crosses in front of the other (hip adduction up to 30 deg): standing, the
        // ankles are the hip width (18 cm) apart side to side; crossed, the left one is 12.7 cm to
        // the right of the right one (measured), in front and above, so the feet never meet.
        println!(
            "closest ankles side to side: {feet_gap:.3} m; in 3D {ankles_3d:.3} m; closest foot markers {feet_closest:.3} m"
        );
        assert!(feet_gap < -0.10, "the ankles pass each other by {feet_gap} m only");
        assert!(ankles_3d > 0.06, "the ankles come {ankles_3d} m close");
        assert!(feet_closest < 0.06, "the feet's markers stay {feet_closest} m apart");
        assert!(low_max < 0.01, "the performer floats {low_max}");
    }

    /// Two performers: the second is the first turned and delayed, so their pelvises come 0.8 m
    /// (+-5 cm: the lateral sway) close once per lap and never closer; the two stay inside the volume
    /// (|x|, |y| < 2.5 m).
    #[test]
    fn two_performers_pass_near_each_other() {
        let perf = Performer::new(0.007, 1.2);
        let period = perf.period_s().unwrap_or(10.0);
        let mut closest = f64::INFINITY;
        for k in 0..((period * 60.0) as usize) {
            let t = k as f64 / 60.0;
            let (a, b) = two_performers_poses(&perf, t, 0.0);
            closest = closest.min((a.joint_position(PELVIS) - b.joint_position(PELVIS)).norm());
            for q in perf.marker_positions(&a).iter().chain(perf.marker_positions(&b).iter()) {
                assert!(q.x.abs() < 2.5 && q.y.abs() < 2.5, "{q} at {t}");
            }
        }
        println!("closest pelvis distance {closest:.3} m");
        assert!((closest - 0.8).abs() < 0.05, "{closest}");
    }

    /// The knocked-off marker: attached before the time, then a free fall from its position and velocity
    /// (closed form checked at one instant), then still on the floor.
    #[test]
    fn knocked_off_marker_falls_and_lies_still() {
        let attached = |t: f64| Point3::new(t, 0.0, 1.0);
        assert!(knocked_off_marker(attached, KNOCK_OFF_AT_S - 0.01, 0.007).is_none());
        let p = knocked_off_marker(attached, KNOCK_OFF_AT_S + 0.2, 0.007).unwrap();
        let want = Point3::new(KNOCK_OFF_AT_S + 0.2, 0.0, 1.0 - 0.5 * GRAVITY_M_S2 * 0.04);
        assert!((p - want).norm() < 1e-6, "{p} vs {want}");
        let a = knocked_off_marker(attached, KNOCK_OFF_AT_S + 2.0, 0.007).unwrap();
        let b = knocked_off_marker(attached, KNOCK_OFF_AT_S + 9.0, 0.007).unwrap();
        assert!((a - b).norm() < 1e-12 && (a.z - 0.007).abs() < 1e-12);
        // Landing time: sqrt(2 * 0.993 / g) = 0.45 s, travelling at 1 m/s meanwhile.
        assert!((a.x - KNOCK_OFF_AT_S - (2.0 * 0.993 / GRAVITY_M_S2).sqrt()).abs() < 1e-6);
    }
}
