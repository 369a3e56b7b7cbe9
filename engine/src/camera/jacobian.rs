//! Analytic Jacobians of the camera projection, for calibration and bundle adjustment.
//!
//! The pose is perturbed on the left: `R <- so3_exp(dw) * R`, `t <- t + dt`, so
//! `d p_camera / d dw = -[R p_world]x` and `d p_camera / d dt = I`. Intrinsics are `fx, fy, cx, cy` (skew is
//! held fixed); distortion is OpenCV's `k1, k2, p1, p2, k3`. The tests check every block against central
//! differences.

use nalgebra::{Isometry3, Matrix2, Matrix2x3, Matrix3, Point2, Point3, Rotation3, SMatrix, Vector3};

use super::{Distortion, Intrinsics};

/// Rotation vector (axis x angle, Rodrigues) to rotation.
pub fn so3_exp(w: &Vector3<f64>) -> Rotation3<f64> {
    Rotation3::new(*w)
}

/// Rotation to rotation vector (angle in `[0, pi]`).
pub fn so3_log(r: &Rotation3<f64>) -> Vector3<f64> {
    r.scaled_axis()
}

/// The projected pixel of a world point with the derivatives of the pixel by every parameter block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectionJacobian {
    /// The projected pixel (as [`super::CameraModel::project`]).
    pub pixel: Point2<f64>,
    /// By `[dw, dt]` with the left update `R <- so3_exp(dw) R`, `t <- t + dt`.
    pub d_pose: SMatrix<f64, 2, 6>,
    /// By `fx, fy, cx, cy`.
    pub d_intrinsics: SMatrix<f64, 2, 4>,
    /// By `k1, k2, p1, p2, k3`.
    pub d_distortion: SMatrix<f64, 2, 5>,
    /// By the world point.
    pub d_point: SMatrix<f64, 2, 3>,
}

/// Project `p_world` and differentiate. `None` when the point is at or behind the camera (z <= 1e-9).
pub fn project_with_jacobian(
    intrinsics: &Intrinsics,
    distortion: &Distortion,
    camera_from_world: &Isometry3<f64>,
    p_world: &Point3<f64>,
) -> Option<ProjectionJacobian> {
    let rp = camera_from_world.rotation * p_world.coords;
    let pc = rp + camera_from_world.translation.vector;
    if pc.z <= 1e-9 {
        return None;
    }
    let iz = 1.0 / pc.z;
    let (x, y) = (pc.x * iz, pc.y * iz);
    let (xd, yd) = distortion.distort(x, y);
    let k = intrinsics;
    let pixel = Point2::new(k.fx * xd + k.skew * yd + k.cx, k.fy * yd + k.cy);

    // pixel by distorted normalised coordinates
    let a = Matrix2::new(k.fx, k.skew, 0.0, k.fy);
    let jd = distortion.jacobian(x, y);
    let jd = Matrix2::new(jd[0][0], jd[0][1], jd[1][0], jd[1][1]);
    let jn = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz);
    let d_pc = a * jd * jn; // pixel by camera-frame point

    let d_point = d_pc * camera_from_world.rotation.to_rotation_matrix().matrix();
    let mut d_pose = SMatrix::<f64, 2, 6>::zeros();
    d_pose.fixed_view_mut::<2, 3>(0, 0).copy_from(&(d_pc * -skew(&rp)));
    d_pose.fixed_view_mut::<2, 3>(0, 3).copy_from(&d_pc);

    let d_intrinsics = SMatrix::<f64, 2, 4>::new(xd, 0.0, 1.0, 0.0, 0.0, yd, 0.0, 1.0);

    let r2 = x * x + y * y;
    let (r4, r6) = (r2 * r2, r2 * r2 * r2);
    // distorted normalised coordinates by k1, k2, p1, p2, k3
    let dn = SMatrix::<f64, 2, 5>::new(
        x * r2,
        x * r4,
        2.0 * x * y,
        r2 + 2.0 * x * x,
        x * r6,
        y * r2,
        y * r4,
        r2 + 2.0 * y * y,
        2.0 * x * y,
        y * r6,
    );
    let d_distortion = a * dn;
    Some(ProjectionJacobian { pixel, d_pose, d_intrinsics, d_distortion, d_point })
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{CameraFromWorld, CameraModel};
    use nalgebra::{Translation3, UnitQuaternion};

    fn setup() -> (Intrinsics, Distortion, Isometry3<f64>) {
        let k = Intrinsics { fx: 1150.0, fy: 1148.0, cx: 641.0, cy: 509.0, skew: 0.3 };
        let d = Distortion { k1: -0.12, k2: 0.05, p1: 8e-4, p2: -5e-4, k3: -0.01 };
        let pose = CameraFromWorld::look_at(&Point3::new(3.5, -1.2, 2.4), &Point3::new(0.1, 0.2, 1.0), &Vector3::z()).0;
        (k, d, pose)
    }

    fn pixel(k: &Intrinsics, d: &Distortion, pose: &Isometry3<f64>, p: &Point3<f64>) -> Point2<f64> {
        let cam = CameraModel {
            name: String::new(),
            width: 1280,
            height: 1024,
            intrinsics: *k,
            distortion: *d,
            camera_from_world: CameraFromWorld(*pose),
        };
        cam.project(p).unwrap()
    }

    /// Every block against central differences. h = 1e-6 in parameters of order 1 (1e-3 for pixel-sized
    /// intrinsics); agreement to 1e-5 px per unit, far below the 1e-1 a wrong term would give.
    #[test]
    fn jacobians_match_central_differences() {
        let (k, d, pose) = setup();
        for p in [Point3::new(0.3, 0.4, 1.2), Point3::new(-0.8, 1.1, 0.1), Point3::new(1.5, -0.9, 1.9)] {
            let j = project_with_jacobian(&k, &d, &pose, &p).unwrap();
            assert!((j.pixel - pixel(&k, &d, &pose, &p)).norm() < 1e-12);
            let check = |analytic: [f64; 2], plus: Point2<f64>, minus: Point2<f64>, h: f64, what: &str| {
                let num = (plus - minus) / (2.0 * h);
                assert!(
                    (num.x - analytic[0]).abs() < 1e-5 * (1.0 + num.x.abs())
                        && (num.y - analytic[1]).abs() < 1e-5 * (1.0 + num.y.abs()),
                    "{what}: numeric {num:?} analytic {analytic:?}"
                );
            };
            let h = 1e-6;
            for i in 0..3 {
                let mut e = Vector3::zeros();
                e[i] = h;
                let rot = |s: f64| {
                    let r = UnitQuaternion::from_scaled_axis(e * s) * pose.rotation;
                    Isometry3::from_parts(pose.translation, r)
                };
                check(
                    [j.d_pose[(0, i)], j.d_pose[(1, i)]],
                    pixel(&k, &d, &rot(1.0), &p),
                    pixel(&k, &d, &rot(-1.0), &p),
                    h,
                    "dw",
                );
                let tr =
                    |s: f64| Isometry3::from_parts(Translation3::from(pose.translation.vector + e * s), pose.rotation);
                check(
                    [j.d_pose[(0, 3 + i)], j.d_pose[(1, 3 + i)]],
                    pixel(&k, &d, &tr(1.0), &p),
                    pixel(&k, &d, &tr(-1.0), &p),
                    h,
                    "dt",
                );
                let pt = |s: f64| p + e * s;
                check(
                    [j.d_point[(0, i)], j.d_point[(1, i)]],
                    pixel(&k, &d, &pose, &pt(1.0)),
                    pixel(&k, &d, &pose, &pt(-1.0)),
                    h,
                    "dp",
                );
            }
            let hk = 1e-3;
            for i in 0..4 {
                let kk = |s: f64| {
                    let mut k2 = k;
                    match i {
                        0 => k2.fx += s,
                        1 => k2.fy += s,
                        2 => k2.cx += s,
                        _ => k2.cy += s,
                    }
                    k2
                };
                check(
                    [j.d_intrinsics[(0, i)], j.d_intrinsics[(1, i)]],
                    pixel(&kk(hk), &d, &pose, &p),
                    pixel(&kk(-hk), &d, &pose, &p),
                    hk,
                    "dk",
                );
            }
            for i in 0..5 {
                let dd = |s: f64| {
                    let mut d2 = d;
                    match i {
                        0 => d2.k1 += s,
                        1 => d2.k2 += s,
                        2 => d2.p1 += s,
                        3 => d2.p2 += s,
                        _ => d2.k3 += s,
                    }
                    d2
                };
                check(
                    [j.d_distortion[(0, i)], j.d_distortion[(1, i)]],
                    pixel(&k, &dd(h), &pose, &p),
                    pixel(&k, &dd(-h), &pose, &p),
                    h,
                    "dd",
                );
            }
        }
    }

    #[test]
    fn so3_round_trip_and_behind_camera() {
        let w = Vector3::new(0.3, -1.2, 2.0);
        assert!((so3_log(&so3_exp(&w)) - w).norm() < 1e-12);
        let (k, d, pose) = setup();
        let behind = pose.inverse() * Point3::new(0.0, 0.0, -1.0);
        assert!(project_with_jacobian(&k, &d, &pose, &behind).is_none());
    }
}
