//! Reconstruction: from the unlabelled 2D centroids of every camera to 3D points.
//!
//! - [`triangulate`]: closest points of two rays, N-view least squares, Gauss-Newton refinement on
//!   the pixel reprojection error.
//! - [`correspond`]: which 2D points across cameras see the same marker ([`Reconstructor`]).
//! - [`resample`]: free-running cameras: 2D points resampled to a common frame clock, offsets from
//!   cross-correlated image speeds.
//! - [`sync`]: free-running cameras' time offsets estimated from the images (epipolar residual of
//!   2D trajectories, a flash, cross-correlated speeds).

pub mod correspond;
pub mod resample;
pub mod sync;
pub mod triangulate;

pub use correspond::{FrameStats, Point3D, ReconstructionParams, Reconstructor};
pub use triangulate::{closest_points, refine_reprojection, reprojection_errors_px, triangulate_rays, ClosestPoints};

/// The synthetic stage shared by the reconstruction tests.
#[cfg(test)]
pub(crate) mod test_stage {
    use crate::camera::{CameraModel, Distortion};

    /// `n` cameras evenly spaced on a ring of radius 4.5 m at 2.5 m height, looking at (0, 0, 1):
    /// 1280 x 1024, f = 1100 px, mild barrel distortion (k1 = -0.05, k2 = 0.01).
    pub(crate) fn ring_cameras(n: usize) -> Vec<CameraModel> {
        crate::test_ring::Ring {
            radius_m: 4.5,
            heights_m: [2.5, 2.5],
            focal_px: 1100.0,
            distortion: Distortion { k1: -0.05, k2: 0.01, p1: 0.0, p2: 0.0, k3: 0.0 },
            target_z_m: 1.0,
        }
        .cameras(n)
    }
}
