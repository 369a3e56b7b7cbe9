//! Solved skeletons out as BVH: the hierarchy from a [`Skeleton`], one frame row per [`SkeletonPose`].
//!
//! BVH readers expect **Y up** and, by habit, centimetres (Blender, MotionBuilder, bvhio): the world
//! (Z up, metres) is turned by -90 degrees about x, `(x, y, z) -> (x, z, -y)`, and scaled by 100. The
//! root gets `Xposition Yposition Zposition Zrotation Xrotation Yrotation`, every other joint
//! `Zrotation Xrotation Yrotation` (the order most BVH tools write). A leaf joint that is its parent's
//! only child becomes the parent's `End Site` (it has no rotation that moves any point). Euler angles
//! are chosen nearest the previous frame's, so every channel is continuous.

use nalgebra::{UnitQuaternion, Vector3};

use super::model::{Skeleton, SkeletonPose};
use crate::formats::bvh::{Bvh, BvhJoint, Channel};
use crate::motion::rotation::quat_to_euler;

/// Centimetres per metre: the BVH length unit.
pub const BVH_UNITS_PER_M: f64 = 100.0;

/// What can stop an export.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExportError {
    /// The skeleton breaks the tree invariant.
    #[error("the skeleton is not a tree with its root first and parents before children")]
    InvalidSkeleton,
    /// A pose has the wrong number of rotations.
    #[error("pose {frame} has {got} rotations for {want} joints")]
    PoseSize {
        /// Frame index.
        frame: usize,
        /// Rotations in it.
        got: usize,
        /// Joints in the skeleton.
        want: usize,
    },
    /// The frame rate is not a positive finite number.
    #[error("frame rate {0} Hz is not positive")]
    Rate(f64),
}

/// The world-to-BVH axis change: -90 degrees about x.
fn to_y_up() -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2)
}

/// A vector in the BVH's axes and units.
fn bvh_vector(v: &Vector3<f64>) -> [f64; 3] {
    let w = to_y_up() * v * BVH_UNITS_PER_M;
    [w.x, w.y, w.z]
}

/// The BVH of `skeleton` moving through `poses` at `rate_hz`. Joint names are the skeleton's.
/// Returns the BVH and, per BVH joint, the skeleton joint it stands for.
pub fn to_bvh(skeleton: &Skeleton, poses: &[SkeletonPose], rate_hz: f64) -> Result<(Bvh, Vec<usize>), ExportError> {
    if !skeleton.is_valid() {
        return Err(ExportError::InvalidSkeleton);
    }
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(ExportError::Rate(rate_hz));
    }
    let n = skeleton.len();
    for (frame, pose) in poses.iter().enumerate() {
        if pose.rotations.len() != n {
            return Err(ExportError::PoseSize { frame, got: pose.rotations.len(), want: n });
        }
    }
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, j) in skeleton.joints.iter().enumerate() {
        if let Some(p) = j.parent {
            children[p].push(i);
        }
    }
    let is_end_site =
        |i: usize| skeleton.joints[i].parent.is_some_and(|p| children[p].len() == 1) && children[i].is_empty();
    // Depth-first order (BVH file order), end sites folded into their parents.
    let mut order: Vec<usize> = Vec::with_capacity(n);
    let mut stack = vec![0usize];
    while let Some(i) = stack.pop() {
        if is_end_site(i) {
            continue;
        }
        order.push(i);
        for &c in children[i].iter().rev() {
            stack.push(c);
        }
    }
    let mut bvh_index = vec![usize::MAX; n];
    for (k, &i) in order.iter().enumerate() {
        bvh_index[i] = k;
    }
    let mut joints = Vec::with_capacity(order.len());
    let mut column = 0usize;
    for &i in &order {
        let j = &skeleton.joints[i];
        let channels = if j.parent.is_none() {
            vec![
                Channel::Xposition,
                Channel::Yposition,
                Channel::Zposition,
                Channel::Zrotation,
                Channel::Xrotation,
                Channel::Yrotation,
            ]
        } else {
            vec![Channel::Zrotation, Channel::Xrotation, Channel::Yrotation]
        };
        let end_site = children[i].iter().find(|&&c| is_end_site(c)).map(|&c| bvh_vector(&skeleton.joints[c].offset_m));
        joints.push(BvhJoint {
            name: j.name.clone(),
            parent: j.parent.map(|p| bvh_index[p]),
            offset: if j.parent.is_none() { [0.0; 3] } else { bvh_vector(&j.offset_m) },
            channel_offset: column,
            channels,
            end_site,
        });
        column += joints.last().map_or(0, |b: &BvhJoint| b.channels.len());
    }
    let c = to_y_up();
    let mut frames = Vec::with_capacity(poses.len());
    let mut previous: Vec<[f64; 3]> = vec![[0.0; 3]; order.len()];
    for pose in poses {
        let mut row = Vec::with_capacity(column);
        for (k, &i) in order.iter().enumerate() {
            if skeleton.joints[i].parent.is_none() {
                row.extend_from_slice(&bvh_vector(&pose.root_position_m));
            }
            let q = c * pose.rotations[i] * c.inverse();
            let e = quat_to_euler([2, 0, 1], &q, previous[k]);
            previous[k] = e;
            row.extend_from_slice(&e);
        }
        frames.push(row);
    }
    Ok((Bvh { joints, frame_time_s: 1.0 / rate_hz, frames }, order))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::formats::bvh::{joint_world_positions, read_bvh, write_bvh};
    use crate::skeleton::model::{JointKind, SkeletonJoint};
    use nalgebra::Point3;

    fn skeleton() -> Skeleton {
        let j = |name: &str, parent: Option<usize>, offset: [f64; 3]| SkeletonJoint {
            name: name.into(),
            parent,
            offset_m: Vector3::from(offset),
            kind: JointKind::Ball { max_angle_rad: std::f64::consts::PI },
        };
        Skeleton {
            joints: vec![
                j("pelvis", None, [0.0; 3]),
                j("l_hip", Some(0), [0.0, 0.1, -0.05]),
                j("r_hip", Some(0), [0.0, -0.1, -0.05]),
                j("l_knee", Some(1), [0.0, 0.0, -0.45]),
                j("r_knee", Some(2), [0.0, 0.0, -0.45]),
                j("l_foot", Some(3), [0.0, 0.0, -0.43]),
                j("spine", Some(0), [0.0, 0.0, 0.2]),
            ],
        }
    }

    /// Every joint of the BVH (written to text and read back) sits where the skeleton's own forward
    /// kinematics puts it, after the axis change and cm: 1e-6 cm is the 9 written decimals' rounding
    /// through a 3-joint chain.
    #[test]
    fn bvh_joint_positions_match_the_skeleton() {
        let s = skeleton();
        let poses: Vec<SkeletonPose> = (0..200)
            .map(|k| {
                let t = k as f64 * 0.02;
                let mut p = s.rest_pose(Vector3::new(0.3 * t, -0.1 * t, 0.9));
                for (i, q) in p.rotations.iter_mut().enumerate() {
                    *q = UnitQuaternion::from_scaled_axis(Vector3::new(
                        (t + i as f64).sin() * 1.2,
                        (0.7 * t - i as f64).cos() * 0.8,
                        (1.3 * t).sin() * 2.9,
                    ));
                }
                p
            })
            .collect();
        let (bvh, order) = to_bvh(&s, &poses, 120.0).unwrap();
        // Depth-first; l_foot and r_knee (leaves, only children) fold into End Sites; spine (a leaf with
        // siblings) stays a joint.
        assert_eq!(order, vec![0, 1, 3, 2, 6]);
        let mut text = Vec::new();
        write_bvh(&mut text, &bvh, 9).unwrap();
        let back = read_bvh(std::str::from_utf8(&text).unwrap()).unwrap();
        for (f, pose) in poses.iter().enumerate() {
            let want = s.joint_positions(pose);
            let got = joint_world_positions(&back, f);
            let expect = |p: &Point3<f64>| bvh_vector(&p.coords);
            for (k, &i) in order.iter().enumerate() {
                let e = expect(&want[i]);
                let d = (Vector3::from(got[k]) - Vector3::from(e)).norm();
                assert!(d < 1e-6, "frame {f} joint {}: {d} cm", s.joints[i].name);
            }
            // The End Sites (after the joints, in joint order): l_foot (on l_knee), r_knee (on r_hip).
            for (k, leaf) in [5, 4].into_iter().enumerate() {
                let e = expect(&want[leaf]);
                assert!((Vector3::from(got[order.len() + k]) - Vector3::from(e)).norm() < 1e-6);
            }
        }
        // Continuity: the rotations turn by under 5 degrees per frame; an Euler channel may move faster
        // near gimbal lock, but a wrapped (+-360) or flipped (other solution) channel jumps by 100+.
        for w in bvh.frames.windows(2) {
            for (a, b) in w[0].iter().zip(&w[1]).skip(3) {
                assert!((a - b).abs() < 45.0, "{a} -> {b}");
            }
        }
    }

    #[test]
    fn bad_input_is_refused() {
        let s = skeleton();
        let bad_pose = SkeletonPose { root_position_m: Vector3::zeros(), rotations: vec![] };
        assert!(matches!(to_bvh(&s, &[bad_pose], 120.0), Err(ExportError::PoseSize { .. })));
        assert!(matches!(to_bvh(&s, &[], 0.0), Err(ExportError::Rate(_))));
        let mut broken = s.clone();
        broken.joints[1].parent = Some(5);
        assert!(matches!(to_bvh(&broken, &[], 120.0), Err(ExportError::InvalidSkeleton)));
    }
}
