//! Motion editing on skeleton motions (the seed's section 6.7): every operation works on a
//! [`crate::formats::bvh::Bvh`] (ASF/AMC motions are converted to it and back).
//!
//! - [`rotation`]: Euler angles in any channel order <-> quaternions, a joint's local rotation read
//!   from and written to a frame row, forward kinematics of one row.
//! - [`bands`]: motion signal processing (Bruderlin and Williams): frequency bands with gains.
//! - [`warp`]: motion warping (Witkin and Popovic): key-frame and time-warp constraints.
//! - [`metric`]: the point-cloud frame distance with optimal rigid 2D alignment (Kovar and Gleicher).
//! - [`blend`]: blending and stitching two clips over a window at the least dissimilar point.
//! - [`graph`]: motion graphs (Kovar, Gleicher and Pighin): build, prune, walk a path.
//! - [`retarget`]: retargeting to other proportions (Gleicher): a B-spline displacement map that keeps
//!   foot plants and the floor.

pub mod bands;
pub mod blend;
pub mod graph;
pub mod metric;
pub mod retarget;
pub mod rotation;
pub mod warp;

/// The first frame row of `bvh` that an edit cannot work on: `(frame, what is wrong)` for a row whose
/// width is not the hierarchy's channel count or that holds a non-finite value.
pub(crate) fn bad_frame(bvh: &crate::formats::bvh::Bvh) -> Option<(usize, String)> {
    let width = bvh.channel_count();
    bvh.frames.iter().enumerate().find_map(|(frame, row)| {
        if row.len() != width {
            return Some((frame, format!("{} values, the hierarchy has {width}", row.len())));
        }
        row.iter().find(|v| !v.is_finite()).map(|v| (frame, format!("value {v} is not finite")))
    })
}
