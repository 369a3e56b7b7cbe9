//! Skeleton fitting: a real skeleton solved from labelled markers, so bone lengths stay constant and
//! feet do not skate (the seed's sections 6.5 and 6.6).
//!
//! - [`model`]: the shared skeleton, pose, forward kinematics and calibrated subject.
//! - [`markerset`]: marker-set files (markers, segments, joint-centre methods, T-pose template).
//! - [`centres`]: joint centres from markers (midpoints, plane-normal offsets with collinear
//!   interpolation, hip regression, functional sphere fits).
//! - [`subject`]: subject calibration from a static T-pose (and a range-of-motion trial).
//! - [`ik`]: per-frame global inverse kinematics (Levenberg-Marquardt, weighted marker fit, limits).
//! - [`export`]: solved skeletons out as BVH (Y up, centimetres).
//! - [`foot`]: foot contact detection and foot locking with the floor kept.

pub mod centres;
pub mod export;
pub mod foot;
pub mod ik;
pub mod markerset;
pub mod model;
pub mod subject;

pub use model::{JointKind, MarkerAttachment, Skeleton, SkeletonJoint, SkeletonPose, Subject};
