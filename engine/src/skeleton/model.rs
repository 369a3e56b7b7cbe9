//! The skeleton model every solver shares: joints in a tree with fixed rest offsets (so bone lengths
//! are constant by construction), a pose (root position plus one local rotation per joint), forward
//! kinematics, and a *subject*: one performer's skeleton with the markers attached to its segments.
//!
//! # Frames
//!
//! Every joint carries a segment frame (the bone from this joint to its children). In the rest pose
//! every local rotation is the identity and every segment frame is parallel to the body frame of the
//! static trial the subject was calibrated from: **x forward, y to the performer's left, z up**
//! (right-handed), the simulator's convention. Forward kinematics composes
//! `world_from_joint = world_from_parent * translation(offset_m) * local_rotation`; the root's
//! `world_from_joint` is `translation(root_position_m) * rotation[root]`.
//!
//! Units: metres and radians.

use nalgebra::{Isometry3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

/// How a joint may rotate relative to its parent.
#[derive(Debug, Clone, PartialEq)]
pub enum JointKind {
    /// The root: free translation and rotation (6 DOF).
    Root,
    /// Three rotational DOF; the rotation angle away from rest is at most `max_angle_rad`.
    Ball {
        /// Largest angle of the local rotation, rad (pi: unlimited).
        max_angle_rad: f64,
    },
    /// One rotational DOF about `axis` (in the joint's own segment frame), angle within
    /// `min_rad..=max_rad` (the knee and the elbow).
    Hinge {
        /// Rotation axis, segment frame.
        axis: Unit<Vector3<f64>>,
        /// Smallest angle, rad.
        min_rad: f64,
        /// Largest angle, rad.
        max_rad: f64,
    },
    /// No DOF: rigidly attached to its parent (an end site such as `head_end`, or a segment the
    /// marker set cannot resolve).
    Fixed,
}

/// One joint of a [`Skeleton`].
#[derive(Debug, Clone, PartialEq)]
pub struct SkeletonJoint {
    /// Name (the simulator's names: `pelvis`, `l_knee`, ...).
    pub name: String,
    /// Index of the parent joint; `None` for the root. Parents come before their children.
    pub parent: Option<usize>,
    /// Position of this joint in the parent's segment frame in the rest pose, m (zero for the root).
    /// Its length is the bone length from the parent, constant in every pose.
    pub offset_m: Vector3<f64>,
    /// How it rotates.
    pub kind: JointKind,
}

/// A tree of joints. Invariant: joint 0 is the only root and every parent index is smaller than its
/// child's.
#[derive(Debug, Clone, PartialEq)]
pub struct Skeleton {
    /// The joints, parents before children.
    pub joints: Vec<SkeletonJoint>,
}

/// The state of a [`Skeleton`] at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct SkeletonPose {
    /// World position of the root joint, m.
    pub root_position_m: Vector3<f64>,
    /// Per joint, its rotation relative to its parent's segment frame (the root's: relative to the
    /// world); identity is the rest pose.
    pub rotations: Vec<UnitQuaternion<f64>>,
}

/// A marker attached to a segment of a [`Skeleton`].
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerAttachment {
    /// Marker name (`LKNE`), as in the marker set.
    pub name: String,
    /// Index of the joint whose segment carries it.
    pub segment: usize,
    /// Marker centre in that segment's frame, m.
    pub offset_m: Vector3<f64>,
}

/// One performer, calibrated: the skeleton with its bone lengths and the markers on its segments.
#[derive(Debug, Clone, PartialEq)]
pub struct Subject {
    /// The skeleton.
    pub skeleton: Skeleton,
    /// The markers, in the marker set's order.
    pub markers: Vec<MarkerAttachment>,
}

impl Skeleton {
    /// Number of joints.
    pub fn len(&self) -> usize {
        self.joints.len()
    }

    /// Whether it has no joints.
    pub fn is_empty(&self) -> bool {
        self.joints.is_empty()
    }

    /// Index of the joint called `name`.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Whether the tree invariant holds: one root at 0, every parent before its child.
    pub fn is_valid(&self) -> bool {
        self.joints.iter().enumerate().all(|(i, j)| match j.parent {
            None => i == 0,
            Some(p) => p < i,
        }) && !self.joints.is_empty()
    }

    /// The rest pose with the root at `root_position_m`.
    pub fn rest_pose(&self, root_position_m: Vector3<f64>) -> SkeletonPose {
        SkeletonPose { root_position_m, rotations: vec![UnitQuaternion::identity(); self.joints.len()] }
    }

    /// `world_from_segment` of every joint in `pose` (its translation is the joint centre). A pose with
    /// fewer rotations than joints uses the identity for the missing ones.
    pub fn forward(&self, pose: &SkeletonPose) -> Vec<Isometry3<f64>> {
        let mut out: Vec<Isometry3<f64>> = Vec::with_capacity(self.joints.len());
        for (i, j) in self.joints.iter().enumerate() {
            let r = pose.rotations.get(i).copied().unwrap_or_else(UnitQuaternion::identity);
            let iso = match j.parent.and_then(|p| out.get(p).copied()) {
                None => Isometry3::from_parts(Translation3::from(pose.root_position_m), r),
                Some(parent) => parent * Isometry3::from_parts(Translation3::from(j.offset_m), r),
            };
            out.push(iso);
        }
        out
    }

    /// World joint centres in `pose`, m.
    pub fn joint_positions(&self, pose: &SkeletonPose) -> Vec<Point3<f64>> {
        self.forward(pose).iter().map(|iso| Point3::from(iso.translation.vector)).collect()
    }

    /// Bone length of every joint (distance to its parent), m; 0 for the root.
    pub fn bone_lengths(&self) -> Vec<f64> {
        self.joints.iter().map(|j| j.offset_m.norm()).collect()
    }
}

impl Subject {
    /// World marker positions in `pose`, in [`Subject::markers`] order, m.
    pub fn marker_positions(&self, pose: &SkeletonPose) -> Vec<Point3<f64>> {
        let world = self.skeleton.forward(pose);
        self.markers
            .iter()
            .map(|m| world.get(m.segment).map_or_else(Point3::origin, |iso| iso * Point3::from(m.offset_m)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chain() -> Skeleton {
        let j = |name: &str, parent: Option<usize>, offset: [f64; 3], kind: JointKind| SkeletonJoint {
            name: name.to_string(),
            parent,
            offset_m: Vector3::from(offset),
            kind,
        };
        Skeleton {
            joints: vec![
                j("root", None, [0.0; 3], JointKind::Root),
                j("hip", Some(0), [0.0, 0.1, 0.0], JointKind::Ball { max_angle_rad: 2.0 }),
                j(
                    "knee",
                    Some(1),
                    [0.0, 0.0, -0.4],
                    JointKind::Hinge { axis: Vector3::y_axis(), min_rad: 0.0, max_rad: 2.5 },
                ),
                j("ankle", Some(2), [0.0, 0.0, -0.4], JointKind::Fixed),
            ],
        }
    }

    #[test]
    fn forward_kinematics_keeps_bone_lengths_and_bends_the_knee() {
        let s = chain();
        assert!(s.is_valid());
        let mut pose = s.rest_pose(Vector3::new(1.0, 2.0, 1.0));
        let rest = s.joint_positions(&pose);
        assert!((rest[3] - Point3::new(1.0, 2.1, 0.2)).norm() < 1e-12);
        // Knee bent 90 degrees about +y: the shank points along -x... rotating -z about +y by 90 deg
        // gives -x.
        pose.rotations[2] = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::FRAC_PI_2);
        let bent = s.joint_positions(&pose);
        assert!((bent[3] - Point3::new(0.6, 2.1, 0.6)).norm() < 1e-12, "{:?}", bent[3]);
        for (k, len) in s.bone_lengths().iter().enumerate().skip(1) {
            let p = s.joints[k].parent.unwrap_or(0);
            assert!(((bent[k] - bent[p]).norm() - len).abs() < 1e-12);
        }
    }

    #[test]
    fn markers_ride_on_their_segments() {
        let s = chain();
        let subject = Subject {
            skeleton: s.clone(),
            markers: vec![MarkerAttachment { name: "KNE".into(), segment: 2, offset_m: Vector3::new(0.0, 0.05, 0.0) }],
        };
        let mut pose = s.rest_pose(Vector3::zeros());
        pose.rotations[0] = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2);
        // Root turned 90 deg left: +y becomes -x.
        let m = subject.marker_positions(&pose);
        assert!((m[0] - Point3::new(-0.15, 0.0, -0.4)).norm() < 1e-12, "{:?}", m[0]);
    }

    #[test]
    fn invalid_trees_are_seen() {
        let mut s = chain();
        s.joints[1].parent = Some(3);
        assert!(!s.is_valid());
        assert!(!Skeleton { joints: vec![] }.is_valid());
    }
}
