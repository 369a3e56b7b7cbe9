//! Cameras: pinhole projection x Brown-Conrady lens distortion, with typed poses.
//!
//! Conventions (as OpenCV, so numbers are interchangeable):
//! - Camera frame: X right, Y down, Z forward (optical axis).
//! - Pixel coordinates: integer values are pixel *centres*; the image spans
//!   `[-0.5, w - 0.5] x [-0.5, h - 0.5]`.
//! - Distortion coefficients in OpenCV order `k1, k2, p1, p2, k3`, applied to normalised image
//!   coordinates `(x, y) = (X/Z, Y/Z)`:
//!   `r2 = x^2 + y^2`, `radial = 1 + k1 r2 + k2 r2^2 + k3 r2^3`,
//!   `x' = x radial + 2 p1 x y + p2 (r2 + 2 x^2)`, `y' = y radial + p1 (r2 + 2 y^2) + 2 p2 x y`,
//!   then `u = fx x' + skew y' + cx`, `v = fy y' + cy`.
//! - Poses are named `a_from_b`: `camera_from_world * p_world = p_camera`.

pub mod calibration;
pub mod jacobian;

use nalgebra::{Isometry3, Point2, Point3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (pixel-centre convention).
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Skew (OpenCV's `K[0][1]`), usually 0.
    #[serde(default)]
    pub skew: f64,
}

/// Brown-Conrady distortion, OpenCV's 5-coefficient model.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Distortion {
    /// Radial r^2.
    pub k1: f64,
    /// Radial r^4.
    pub k2: f64,
    /// Tangential 1.
    pub p1: f64,
    /// Tangential 2.
    pub p2: f64,
    /// Radial r^6.
    #[serde(default)]
    pub k3: f64,
}

/// Tolerance of [`Distortion::undistort`]: iterate until the distorted re-projection of the estimate
/// is within this many normalised units of the input (1e-12 ~ 1e-9 px at f = 1000 px).
pub const UNDISTORT_TOLERANCE: f64 = 1e-12;

impl Distortion {
    /// Apply distortion to normalised coordinates.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
        (xd, yd)
    }

    /// Invert [`Distortion::distort`] by Newton iteration on the 2x2 Jacobian (falls back to the
    /// fixed-point scheme OpenCV uses when the Jacobian is singular). Converges to
    /// [`UNDISTORT_TOLERANCE`] within a few iterations for lens distortion of real cameras.
    pub fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let (fx, fy) = self.distort(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex * ex + ey * ey < UNDISTORT_TOLERANCE * UNDISTORT_TOLERANCE {
                break;
            }
            let j = self.jacobian(x, y);
            let det = j[0][0] * j[1][1] - j[0][1] * j[1][0];
            if det.abs() < 1e-12 {
                x -= ex;
                y -= ey;
            } else {
                x -= (j[1][1] * ex - j[0][1] * ey) / det;
                y -= (-j[1][0] * ex + j[0][0] * ey) / det;
            }
        }
        (x, y)
    }

    /// d(distorted)/d(normalised), row-major `[[dxd/dx, dxd/dy], [dyd/dx, dyd/dy]]`.
    pub fn jacobian(&self, x: f64, y: f64) -> [[f64; 2]; 2] {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let dradial_dr2 = self.k1 + r2 * (2.0 * self.k2 + 3.0 * self.k3 * r2);
        let dxd_dx = radial + x * dradial_dr2 * 2.0 * x + 2.0 * self.p1 * y + self.p2 * 6.0 * x;
        let dxd_dy = x * dradial_dr2 * 2.0 * y + 2.0 * self.p1 * x + self.p2 * 2.0 * y;
        let dyd_dx = y * dradial_dr2 * 2.0 * x + self.p1 * 2.0 * x + 2.0 * self.p2 * y;
        let dyd_dy = radial + y * dradial_dr2 * 2.0 * y + self.p1 * 6.0 * y + 2.0 * self.p2 * x;
        [[dxd_dx, dxd_dy], [dyd_dx, dyd_dy]]
    }
}

/// The rigid transform taking world points into a camera's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraFromWorld(pub Isometry3<f64>);

/// The rigid transform taking camera-frame points into the world (the camera's pose in the world).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldFromCamera(pub Isometry3<f64>);

impl CameraFromWorld {
    /// The inverse transform.
    pub fn inverse(&self) -> WorldFromCamera {
        WorldFromCamera(self.0.inverse())
    }
    /// A camera at `eye` looking at `target`, with world `up` appearing up in the image (-Y camera).
    pub fn look_at(eye: &Point3<f64>, target: &Point3<f64>, up: &Vector3<f64>) -> Self {
        let z = (target - eye).normalize();
        let x = z.cross(up).normalize(); // right
        let y = z.cross(&x); // down
        let r = nalgebra::Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
        // Exact conversion: `UnitQuaternion::from_matrix` iterates from the identity and stays there
        // for rotations near 180 degrees (a camera looking along -x).
        let rot = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(r));
        let t = -(rot * eye.coords);
        CameraFromWorld(Isometry3::from_parts(Translation3::from(t), rot))
    }
}

impl WorldFromCamera {
    /// The inverse transform.
    pub fn inverse(&self) -> CameraFromWorld {
        CameraFromWorld(self.0.inverse())
    }
}

/// A ray in the world: `origin + s * direction`, `s >= 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Start (the camera centre).
    pub origin: Point3<f64>,
    /// Unit direction.
    pub direction: Unit<Vector3<f64>>,
}

/// A calibrated camera: intrinsics, distortion, pose, sensor size and name.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// Name used in calibration files and CSVs (`cam0`).
    pub name: String,
    /// Sensor width, pixels.
    pub width: u32,
    /// Sensor height, pixels.
    pub height: u32,
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Lens distortion.
    pub distortion: Distortion,
    /// Extrinsics.
    pub camera_from_world: CameraFromWorld,
}

impl CameraModel {
    /// The camera centre in world coordinates.
    pub fn center(&self) -> Point3<f64> {
        self.camera_from_world.inverse().0 * Point3::origin()
    }

    /// Project a camera-frame point to normalised coordinates; `None` at or behind the camera.
    pub fn normalise(p_camera: &Point3<f64>) -> Option<(f64, f64)> {
        if p_camera.z <= 1e-9 {
            return None;
        }
        Some((p_camera.x / p_camera.z, p_camera.y / p_camera.z))
    }

    /// Project a world point to pixels (distortion applied); `None` behind the camera. The result may
    /// lie outside the sensor: check with [`CameraModel::in_image`].
    pub fn project(&self, p_world: &Point3<f64>) -> Option<Point2<f64>> {
        let pc = self.camera_from_world.0 * p_world;
        let (x, y) = Self::normalise(&pc)?;
        let (xd, yd) = self.distortion.distort(x, y);
        Some(self.to_pixel(xd, yd))
    }

    /// Apply the pinhole matrix to distorted normalised coordinates.
    pub fn to_pixel(&self, xd: f64, yd: f64) -> Point2<f64> {
        let k = &self.intrinsics;
        Point2::new(k.fx * xd + k.skew * yd + k.cx, k.fy * yd + k.cy)
    }

    /// Undistorted normalised coordinates of a pixel (inverse of [`CameraModel::project`] up to depth).
    pub fn pixel_to_normalised(&self, pixel: &Point2<f64>) -> (f64, f64) {
        let k = &self.intrinsics;
        let yd = (pixel.y - k.cy) / k.fy;
        let xd = (pixel.x - k.cx - k.skew * yd) / k.fx;
        self.distortion.undistort(xd, yd)
    }

    /// The world ray through a pixel.
    pub fn ray(&self, pixel: &Point2<f64>) -> Ray {
        let (x, y) = self.pixel_to_normalised(pixel);
        let world_from_camera = self.camera_from_world.inverse().0;
        let dir = world_from_camera.rotation * Vector3::new(x, y, 1.0);
        Ray { origin: world_from_camera * Point3::origin(), direction: Unit::new_normalize(dir) }
    }

    /// Whether a pixel lies on the sensor.
    pub fn in_image(&self, pixel: &Point2<f64>) -> bool {
        pixel.x >= -0.5 && pixel.y >= -0.5 && pixel.x <= self.width as f64 - 0.5 && pixel.y <= self.height as f64 - 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> CameraModel {
        CameraModel {
            name: "c".into(),
            width: 1280,
            height: 1024,
            intrinsics: Intrinsics { fx: 1100.0, fy: 1100.0, cx: 639.5, cy: 511.5, skew: 0.0 },
            distortion: Distortion { k1: -0.08, k2: 0.02, p1: 0.0005, p2: -0.0003, k3: 0.0 },
            camera_from_world: CameraFromWorld::look_at(
                &Point3::new(4.0, 0.0, 2.5),
                &Point3::new(0.0, 0.0, 1.0),
                &Vector3::z(),
            ),
        }
    }

    /// Every pixel of a 32-px grid over the sensor, at depths 0.1-15 m: project(ray point) returns to
    /// the pixel within 1e-6 px (undistortion tolerance 1e-12 normalised ~ 1e-9 px; 1e-6 leaves room
    /// for round-off at 15 m).
    #[test]
    fn project_unproject_round_trip_whole_image() {
        let c = cam();
        for v in (0..c.height).step_by(32) {
            for u in (0..c.width).step_by(32) {
                let px = Point2::new(u as f64, v as f64);
                let ray = c.ray(&px);
                for depth in [0.1, 1.0, 4.0, 15.0] {
                    let p = ray.origin + ray.direction.into_inner() * depth;
                    let back = c.project(&p).unwrap();
                    assert!((back - px).norm() < 1e-6, "{px} -> {back} at {depth}");
                }
            }
        }
    }

    /// Cameras all around a ring, including those rotated ~180 degrees from the identity, look at the
    /// target and keep world up as image up.
    #[test]
    fn look_at_works_from_every_azimuth() {
        for k in 0..36 {
            let a = f64::from(k) * std::f64::consts::PI / 18.0;
            let eye = Point3::new(4.0 * a.cos(), 4.0 * a.sin(), 2.5);
            let target = Point3::new(0.0, 0.0, 1.0);
            let pose = CameraFromWorld::look_at(&eye, &target, &Vector3::z());
            let pc = pose.0 * target;
            assert!(pc.x.abs() < 1e-9 && pc.y.abs() < 1e-9 && pc.z > 0.0, "azimuth {k}: {pc}");
            let above = pose.0 * Point3::new(0.0, 0.0, 2.0);
            assert!(above.y < 0.0, "world up must be image up (camera -y)");
        }
    }

    #[test]
    fn behind_camera_is_none() {
        let c = cam();
        assert!(c.project(&Point3::new(8.0, 0.0, 2.5)).is_none());
        assert!(c.project(&Point3::new(0.0, 0.0, 1.0)).is_some());
    }

    #[test]
    fn look_at_puts_target_on_principal_point_and_up_up() {
        let c = cam();
        let p = c.project(&Point3::new(0.0, 0.0, 1.0)).unwrap();
        assert!((p - Point2::new(639.5, 511.5)).norm() < 1e-9);
        let above = c.project(&Point3::new(0.0, 0.0, 1.5)).unwrap();
        assert!(above.y < p.y, "world up must be image up");
        assert!((c.center() - Point3::new(4.0, 0.0, 2.5)).norm() < 1e-12);
    }

    /// Analytic distortion Jacobian against central differences (h = 1e-6; agreement to 1e-7).
    #[test]
    fn distortion_jacobian_matches_numeric() {
        let d = cam().distortion;
        for &(x, y) in &[(0.1, -0.2), (0.5, 0.4), (-0.3, 0.05)] {
            let j = d.jacobian(x, y);
            let h = 1e-6;
            let (a, b) = (d.distort(x + h, y), d.distort(x - h, y));
            let (c2, e) = (d.distort(x, y + h), d.distort(x, y - h));
            let num = [
                [(a.0 - b.0) / (2.0 * h), (c2.0 - e.0) / (2.0 * h)],
                [(a.1 - b.1) / (2.0 * h), (c2.1 - e.1) / (2.0 * h)],
            ];
            for r in 0..2 {
                for col in 0..2 {
                    assert!((j[r][col] - num[r][col]).abs() < 1e-7);
                }
            }
        }
    }
}
