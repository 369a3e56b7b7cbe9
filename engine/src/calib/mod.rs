//! Calibration: cameras from known points (DLT), from a planar board (Zhang), a whole stage from a
//! waved wand (bundle adjustment), and the floor; plus the file formats other tools use.
//!
//! - [`dlt`]: normalised DLT from >= 6 known 3D-2D pairs, K R t decomposition, nonlinear refinement.
//! - [`board`]: checkerboard inner-corner detection with sub-pixel refinement.
//! - [`zhang`]: homographies, Zhang's closed form, Levenberg-Marquardt over intrinsics, distortion and
//!   view poses; stereo relative pose.
//! - [`floor`]: the L-frame world (origin, floor, axes) and the checks that refuse a wrong world.
//! - [`bundle`]: sparse bundle adjustment (Schur complement on the point blocks), robust loss.
//! - [`opencv_storage`]: OpenCV FileStorage YAML/XML camera files.
//! - [`wand`]: the wand in each camera, pairwise essential matrices, chained initial poses.
//! - [`anipose`]: aniposelib's calibration TOML and its `.npz` point files.

pub mod anipose;
pub mod board;
pub mod bundle;
pub mod dlt;
pub mod floor;
pub mod opencv_storage;
pub mod wand;
pub mod zhang;
