//! Joint rotations of a BVH motion: Euler angles in any channel order <-> unit quaternions, a joint's
//! local rotation read from and written to one frame row, and forward kinematics of a row.
//!
//! BVH semantics (see [`crate::formats::bvh`]): a joint's rotation channels, in the order written, give
//! `R = R(a0, t0) * R(a1, t1) * R(a2, t2)` (degrees, right-handed, about the parent-frame axes of the
//! joint), interleaved position channels do not take part. Writing a rotation back picks, of the two
//! Euler solutions and their whole-turn shifts, the one nearest the values already in the row, so a
//! signal edited frame by frame stays continuous (no 360-degree jumps, no flips to the twin solution).

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::formats::bvh::{world_transforms_of_row, Bvh, BvhJoint};

/// Why a rotation cannot be written into a joint's channels.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RotationError {
    /// The joint index is past the hierarchy's end.
    #[error("joint {joint} does not exist (the hierarchy has {joints} joints)")]
    NoSuchJoint {
        /// The index asked for.
        joint: usize,
        /// How many joints there are.
        joints: usize,
    },
    /// The joint cannot hold an arbitrary rotation.
    #[error(
        "joint `{name}` has rotation channels {axes:?} (0 = x, 1 = y, 2 = z): an arbitrary rotation needs \
         three about distinct axes; edit its channels one by one instead"
    )]
    NotThreeAxes {
        /// The joint's name.
        name: String,
        /// Its rotation axes, in channel order.
        axes: Vec<usize>,
    },
    /// The frame row is shorter than the joint's channels.
    #[error("the frame row has {len} values, joint `{name}` needs column {column}")]
    RowTooShort {
        /// The joint's name.
        name: String,
        /// The column that is missing.
        column: usize,
        /// The row's length.
        len: usize,
    },
}

/// A joint's channels split into rotation and position: their columns in a frame row and their axes
/// (0 = x, 1 = y, 2 = z), each in channel order.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct JointChannels {
    /// Columns of the rotation channels.
    pub rotation_columns: Vec<usize>,
    /// Axes of the rotation channels.
    pub rotation_axes: Vec<usize>,
    /// Columns of the position channels.
    pub position_columns: Vec<usize>,
    /// Axes of the position channels.
    pub position_axes: Vec<usize>,
}

impl JointChannels {
    /// The three distinct rotation axes, when the joint has exactly those.
    pub fn three_axes(&self) -> Option<[usize; 3]> {
        match self.rotation_axes.as_slice() {
            &[a, b, c] if a != b && b != c && a != c && a < 3 && b < 3 && c < 3 => Some([a, b, c]),
            _ => None,
        }
    }
}

/// A joint's channels, split.
pub fn joint_channels(joint: &BvhJoint) -> JointChannels {
    let mut out = JointChannels::default();
    for (k, c) in joint.channels.iter().enumerate() {
        let column = joint.channel_offset + k;
        if c.is_position() {
            out.position_columns.push(column);
            out.position_axes.push(c.axis());
        } else {
            out.rotation_columns.push(column);
            out.rotation_axes.push(c.axis());
        }
    }
    out
}

fn axis_unit(axis: usize) -> nalgebra::Unit<Vector3<f64>> {
    match axis {
        0 => Vector3::x_axis(),
        1 => Vector3::y_axis(),
        _ => Vector3::z_axis(),
    }
}

/// `q = R(axes[0], degrees[0]) * R(axes[1], degrees[1]) * ...` (rotations applied in the order written,
/// as BVH does; axes 0 x, 1 y, 2 z). Extra entries of the longer slice are ignored.
pub fn euler_to_quat(axes: &[usize], degrees: &[f64]) -> UnitQuaternion<f64> {
    axes.iter().zip(degrees).fold(UnitQuaternion::identity(), |q, (&a, &d)| {
        q * UnitQuaternion::from_axis_angle(&axis_unit(a), d.to_radians())
    })
}

/// `x` shifted by whole turns (360 degrees) to lie within half a turn of `near`.
pub fn nearest_turn(x: f64, near: f64) -> f64 {
    if !x.is_finite() || !near.is_finite() {
        return x;
    }
    x + 360.0 * ((near - x) / 360.0).round()
}

/// The angle of a rotation about `axis` alone, from its matrix (radians).
fn angle_about(m: &Rotation3<f64>, axis: usize) -> f64 {
    let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
    m[(v, u)].atan2(m[(u, u)])
}

/// The Euler angles (degrees) about three distinct `axes` that give `q`
/// (`euler_to_quat(&axes, &result) == q`): of the two solutions, each shifted by whole turns to lie
/// nearest `near`, the one nearest `near` (largest per-angle difference smallest). At gimbal lock (the
/// middle angle at +-90 degrees) the first angle is taken from `near` and the last solves the rest.
/// Axes that are not three distinct values in 0..3 give `near` back unchanged.
pub fn quat_to_euler(axes: [usize; 3], q: &UnitQuaternion<f64>, near: [f64; 3]) -> [f64; 3] {
    let [i, j, k] = axes;
    if i == j || j == k || i == k || i > 2 || j > 2 || k > 2 {
        return near;
    }
    let r = q.to_rotation_matrix();
    // Even permutations (xyz, yzx, zxy) have s = +1.
    let s = if (j + 3 - i) % 3 == 1 { 1.0 } else { -1.0 };
    let sin_b = (s * r[(i, k)]).clamp(-1.0, 1.0);
    let b0 = sin_b.asin();
    let cos_b = b0.cos();
    let mut candidates: Vec<[f64; 3]> = Vec::with_capacity(2);
    for (b, sign) in [(b0, 1.0), (std::f64::consts::PI - b0, -1.0)] {
        // First angle: from the matrix when well conditioned, else (gimbal lock) the caller's. The
        // twin solution has cos b of the other sign, which flips both atan2 arguments.
        let a = if cos_b > 1e-7 { (-s * r[(j, k)] * sign).atan2(r[(k, k)] * sign) } else { near[0].to_radians() };
        // Last angle from what remains: R_k(c) = R_j(b)^-1 R_i(a)^-1 R.
        let rest = Rotation3::from_axis_angle(&axis_unit(j), -b) * Rotation3::from_axis_angle(&axis_unit(i), -a) * r;
        let c = angle_about(&rest, k);
        candidates.push([a.to_degrees(), b.to_degrees(), c.to_degrees()]);
    }
    let mut best = near;
    let mut best_cost = f64::INFINITY;
    for cand in candidates {
        let shifted = [nearest_turn(cand[0], near[0]), nearest_turn(cand[1], near[1]), nearest_turn(cand[2], near[2])];
        let cost = (0..3).map(|m| (shifted[m] - near[m]).abs()).fold(0.0, f64::max);
        if cost < best_cost || !best_cost.is_finite() {
            best_cost = cost;
            best = shifted;
        }
    }
    best
}

/// The joint's local rotation in one frame row (identity for a joint without rotation channels or a
/// joint index past the end; missing values read as 0).
pub fn local_rotation(bvh: &Bvh, row: &[f64], joint: usize) -> UnitQuaternion<f64> {
    let Some(j) = bvh.joints.get(joint) else { return UnitQuaternion::identity() };
    let ch = joint_channels(j);
    let values: Vec<f64> = ch.rotation_columns.iter().map(|&c| row.get(c).copied().unwrap_or(0.0)).collect();
    euler_to_quat(&ch.rotation_axes, &values)
}

/// Write `q` into the joint's rotation channels of `row`, nearest the values already there.
pub fn set_local_rotation(
    bvh: &Bvh,
    row: &mut [f64],
    joint: usize,
    q: &UnitQuaternion<f64>,
) -> Result<(), RotationError> {
    let j = bvh.joints.get(joint).ok_or(RotationError::NoSuchJoint { joint, joints: bvh.joints.len() })?;
    let ch = joint_channels(j);
    let axes = ch
        .three_axes()
        .ok_or_else(|| RotationError::NotThreeAxes { name: j.name.clone(), axes: ch.rotation_axes.clone() })?;
    let mut near = [0.0; 3];
    for (n, &c) in near.iter_mut().zip(&ch.rotation_columns) {
        *n = *row.get(c).ok_or(RotationError::RowTooShort { name: j.name.clone(), column: c, len: row.len() })?;
    }
    let angles = quat_to_euler(axes, q, near);
    for (&c, a) in ch.rotation_columns.iter().zip(angles) {
        if let Some(v) = row.get_mut(c) {
            *v = a;
        }
    }
    Ok(())
}

/// Forward kinematics of one row: each joint's world transform, in joint order.
pub fn world_transforms(bvh: &Bvh, row: &[f64]) -> Vec<Isometry3<f64>> {
    world_transforms_of_row(bvh, row)
        .into_iter()
        .map(|(r, t)| Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_rotation_matrix(&r)))
        .collect()
}

/// World positions of one row: one per joint, then one per End Site (in the order of the joints that
/// have one), as [`crate::formats::bvh::joint_world_positions`].
pub fn world_positions(bvh: &Bvh, row: &[f64]) -> Vec<Point3<f64>> {
    let world = world_transforms_of_row(bvh, row);
    let mut out: Vec<Point3<f64>> = world.iter().map(|(_, t)| Point3::from(*t)).collect();
    for (joint, (r, t)) in bvh.joints.iter().zip(&world) {
        if let Some(e) = &joint.end_site {
            out.push(Point3::from(r * Vector3::from(*e) + t));
        }
    }
    out
}

/// Remove 360-degree jumps from an angle signal (degrees) in place: each value is shifted by whole
/// turns to lie within half a turn of the one before it. Non-finite values are left as they are and
/// do not move the reference.
pub fn unwrap_degrees(signal: &mut [f64]) {
    let mut prev: Option<f64> = None;
    for v in signal.iter_mut() {
        if !v.is_finite() {
            continue;
        }
        if let Some(p) = prev {
            *v = nearest_turn(*v, p);
        }
        prev = Some(*v);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::formats::bvh::{joint_world_positions, read_bvh};
    use rand::{Rng, SeedableRng};

    const ORDERS: [[usize; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];

    #[test]
    fn euler_round_trip_every_order() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        for axes in ORDERS {
            for _ in 0..2000 {
                let angles = [rng.gen_range(-540.0..540.0), rng.gen_range(-89.0..89.0), rng.gen_range(-540.0..540.0)];
                let q = euler_to_quat(&axes, &angles);
                // Near the angles themselves: the same angles back (1e-9 degrees: double precision
                // through one matrix and atan2, far below any file's 6 decimals).
                let back = quat_to_euler(axes, &q, angles);
                for m in 0..3 {
                    assert!((back[m] - angles[m]).abs() < 1e-9, "{axes:?} {angles:?} -> {back:?}");
                }
                // From any other starting guess: some angles that give the same rotation.
                let guess = [rng.gen_range(-180.0..180.0), rng.gen_range(-180.0..180.0), rng.gen_range(-180.0..180.0)];
                let other = quat_to_euler(axes, &q, guess);
                assert!(euler_to_quat(&axes, &other).angle_to(&q) < 1e-9, "{axes:?} {angles:?} {guess:?}");
            }
        }
    }

    #[test]
    fn the_twin_solution_is_chosen_when_nearer() {
        // (a, b, c) and (a+180, 180-b, c+180) are the same rotation; near the twin, the twin comes back.
        for axes in ORDERS {
            let angles = [30.0, 60.0, -45.0];
            let twin = [210.0, 120.0, 135.0];
            let q = euler_to_quat(&axes, &angles);
            assert!(euler_to_quat(&axes, &twin).angle_to(&q) < 1e-12, "twin identity {axes:?}");
            let back = quat_to_euler(axes, &q, [200.0, 110.0, 140.0]);
            for m in 0..3 {
                assert!((back[m] - twin[m]).abs() < 1e-9, "{axes:?}: {back:?}");
            }
        }
    }

    #[test]
    fn gimbal_lock_keeps_the_first_angle() {
        for axes in ORDERS {
            let q = euler_to_quat(&axes, &[25.0, 90.0, 10.0]);
            let back = quat_to_euler(axes, &q, [20.0, 90.0, 0.0]);
            assert!(euler_to_quat(&axes, &back).angle_to(&q) < 1e-7, "{axes:?} {back:?}");
            assert!((back[0] - 20.0).abs() < 1e-9);
        }
    }

    #[test]
    #[allow(clippy::float_cmp)] // whole turns of exact values are exact
    fn unwrap_removes_turns() {
        let mut s = vec![170.0, 179.0, -179.0, -170.0, 190.0 - 720.0, f64::NAN, 200.0];
        unwrap_degrees(&mut s);
        assert_eq!(&s[..5], &[170.0, 179.0, 181.0, 190.0, 190.0]);
        assert!(s[5].is_nan());
        assert_eq!(s[6], 200.0);
    }

    #[test]
    fn rows_read_and_write_through_the_channels() {
        // A 6-channel joint with positions interleaved among rotations, YXZ order.
        let text = "HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\nCHANNELS 6 Yrotation Xposition Xrotation Yposition Zposition Zrotation\nJOINT B\n{\nOFFSET 0 1 0\nCHANNELS 2 Xrotation Zrotation\nEnd Site\n{\nOFFSET 0 1 0\n}\n}\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n10 1 20 2 3 30 5 6\n";
        let bvh = read_bvh(text).unwrap();
        let row = bvh.frames[0].clone();
        let ch = joint_channels(&bvh.joints[0]);
        assert_eq!(ch.rotation_columns, vec![0, 2, 5]);
        assert_eq!(ch.rotation_axes, vec![1, 0, 2]);
        assert_eq!(ch.position_columns, vec![1, 3, 4]);
        let q = local_rotation(&bvh, &row, 0);
        assert!(q.angle_to(&euler_to_quat(&[1, 0, 2], &[10.0, 20.0, 30.0])) < 1e-12);
        // Write a new rotation and read it back; positions untouched.
        let mut edited = row.clone();
        let target = euler_to_quat(&[1, 0, 2], &[-15.0, 5.0, 100.0]);
        set_local_rotation(&bvh, &mut edited, 0, &target).unwrap();
        assert!(local_rotation(&bvh, &edited, 0).angle_to(&target) < 1e-12);
        assert_eq!((edited[1], edited[3], edited[4]), (1.0, 2.0, 3.0));
        // A 2-channel joint cannot take an arbitrary rotation.
        assert!(matches!(set_local_rotation(&bvh, &mut edited, 1, &target), Err(RotationError::NotThreeAxes { .. })));
        assert!(matches!(set_local_rotation(&bvh, &mut edited, 7, &target), Err(RotationError::NoSuchJoint { .. })));
        // Forward kinematics of a row agrees with the file's own.
        let mine = world_positions(&bvh, &row);
        let theirs = joint_world_positions(&bvh, 0);
        assert_eq!(mine.len(), theirs.len());
        for (a, b) in mine.iter().zip(&theirs) {
            assert!((a - Point3::from(*b)).norm() < 1e-12);
        }
        let iso = world_transforms(&bvh, &row);
        assert!((iso[1].translation.vector - Vector3::from(theirs[1])).norm() < 1e-12);
    }

    #[test]
    fn reference_files_rewrite_every_rotation_unchanged() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        for entry in std::fs::read_dir(dir.join("bvh")).unwrap() {
            let path = entry.unwrap().path();
            let bvh = read_bvh(&std::fs::read_to_string(&path).unwrap()).unwrap();
            for row in &bvh.frames {
                let mut copy = row.clone();
                for j in 0..bvh.joints.len() {
                    let q = local_rotation(&bvh, row, j);
                    if joint_channels(&bvh.joints[j]).three_axes().is_some() {
                        set_local_rotation(&bvh, &mut copy, j, &q).unwrap();
                    }
                }
                // Every angle comes back within 1e-9 degrees: double precision through one
                // quaternion, far below the files' 6 decimals.
                for (a, b) in copy.iter().zip(row) {
                    assert!((a - b).abs() < 1e-9, "{}: {a} vs {b}", path.display());
                }
            }
        }
    }
}
