//! A ring of cameras for the engine's tests: evenly spaced in azimuth, alternating between two
//! heights, 1280 x 1024, looking at a point on the vertical axis with world +z up in the image.

use crate::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};
use nalgebra::{Point3, Vector3};

/// The ring's geometry and lens.
pub(crate) struct Ring {
    /// Radius, m.
    pub radius_m: f64,
    /// Heights of the even and the odd cameras, m.
    pub heights_m: [f64; 2],
    /// Focal length, px (principal point at the sensor centre).
    pub focal_px: f64,
    /// Lens distortion of every camera.
    pub distortion: Distortion,
    /// Every camera looks at (0, 0, target_z_m).
    pub target_z_m: f64,
}

impl Ring {
    /// `n` cameras named `cam0..`, camera `i` at azimuth `2 pi i / n` from +x.
    pub(crate) fn cameras(&self, n: usize) -> Vec<CameraModel> {
        (0..n)
            .map(|i| {
                let a = std::f64::consts::TAU * i as f64 / n as f64;
                let eye = Point3::new(self.radius_m * a.cos(), self.radius_m * a.sin(), self.heights_m[i % 2]);
                CameraModel {
                    name: format!("cam{i}"),
                    width: 1280,
                    height: 1024,
                    intrinsics: Intrinsics { fx: self.focal_px, fy: self.focal_px, cx: 639.5, cy: 511.5, skew: 0.0 },
                    distortion: self.distortion,
                    camera_from_world: CameraFromWorld::look_at(
                        &eye,
                        &Point3::new(0.0, 0.0, self.target_z_m),
                        &Vector3::z(),
                    ),
                }
            })
            .collect()
    }
}
