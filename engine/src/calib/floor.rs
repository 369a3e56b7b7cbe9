//! The floor and the origin: an L-frame lying on the floor defines the world (origin at its corner on
//! the floor, +x along its long arm, +z up); and the checks that refuse a calibration that is wrong in
//! ways a small reprojection error does not show (a mirrored world, cameras below the floor, gravity
//! along the wrong axis, the volume under the floor).
//!
//! # The L-frame
//! Four markers resting on the floor: the corner, two along the long arm (+x) and one along the short
//! arm (+y); [`LFrame::default`] is mocapd's (and the simulator's): long-arm markers at 0.2 m and 0.5 m,
//! the short-arm marker at 0.35 m, 14 mm markers (centres 7 mm above the floor). The four reconstructed
//! markers are told apart by shape alone: the three collinear ones are the long arm, and its end nearer
//! the fourth marker is the corner.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::camera::{CameraFromWorld, CameraModel};

/// The geometry of an L-frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LFrame {
    /// Distances of the two long-arm markers from the corner, m.
    pub x_arm_m: [f64; 2],
    /// Distance of the short-arm marker from the corner, m.
    pub y_arm_m: f64,
    /// Height of the marker centres above the floor (the marker radius for markers lying on it), m.
    pub marker_height_m: f64,
}

impl Default for LFrame {
    fn default() -> Self {
        LFrame { x_arm_m: [0.2, 0.5], y_arm_m: 0.35, marker_height_m: 0.007 }
    }
}

/// Why the floor could not be set, or why a calibration is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FloorError {
    /// The L-frame was not found among the reconstructed markers.
    #[error("L-frame not found: {0}")]
    NotFound(String),
    /// The L-frame's handedness contradicts the cameras: a mirrored world.
    #[error("the L-frame appears mirrored (its +z = x arm x y arm points away from the cameras): check that it lies face up with the arms as documented, or the calibration is mirrored")]
    Mirrored,
    /// A camera ended up below the floor.
    #[error("camera {camera} is {depth_m:.3} m below the floor: the floor is wrong (L-frame seen from below, or upside down); re-run the L-frame capture")]
    CameraBelowFloor {
        /// The camera.
        camera: String,
        /// How far below, m.
        depth_m: f64,
    },
}

/// How the L-frame was found: the fit residuals that tell whether to trust it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LFrameFit {
    /// RMS distance of the four markers from their plane, m.
    pub plane_rms_m: f64,
    /// Angle between the arms, degrees (90 for a good frame).
    pub arm_angle_deg: f64,
    /// Measured long-arm length (corner to far marker) divided by the nominal: 1 when the scale is right.
    pub scale_ratio: f64,
    /// Corner, long-arm, long-arm, short-arm marker, in the calibration's frame before the floor was set.
    #[serde(skip)]
    pub markers: [Point3<f64>; 4],
}

/// Find the L-frame's four markers (corner, x near, x far, y) among reconstructed points.
pub fn identify_lframe(points: &[Point3<f64>], frame: &LFrame) -> Result<[Point3<f64>; 4], FloorError> {
    if points.len() < 4 {
        return Err(FloorError::NotFound(format!(
            "{} marker(s) reconstructed, the L-frame has 4: check that every marker is visible to 2+ cameras",
            points.len()
        )));
    }
    let long = frame.x_arm_m[1];
    let mut best: Option<(f64, [Point3<f64>; 4])> = None;
    let n = points.len();
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                for l in 0..n {
                    if i == j || i == k || i == l || j == k || j == l || k == l || j > k {
                        continue;
                    }
                    let (o, x1, x2, y) = (points[i], points[j], points[k], points[l]);
                    let (x1, x2) = if (x1 - o).norm() <= (x2 - o).norm() { (x1, x2) } else { (x2, x1) };
                    let err = ((x1 - o).norm() - frame.x_arm_m[0]).powi(2)
                        + ((x2 - o).norm() - long).powi(2)
                        + ((y - o).norm() - frame.y_arm_m).powi(2)
                        + ((y - x2).norm() - (long * long + frame.y_arm_m * frame.y_arm_m).sqrt()).powi(2)
                        + ((x2 - x1).norm() - (long - frame.x_arm_m[0])).powi(2);
                    if best.as_ref().is_none_or(|(e, _)| err < *e) {
                        best = Some((err, [o, x1, x2, y]));
                    }
                }
            }
        }
    }
    match best {
        // 5 distances each within ~2 cm (a wand length 4 % off still passes; the scale ratio reports it).
        Some((err, m)) if err.sqrt() < 0.05 => Ok(m),
        Some((err, _)) => Err(FloorError::NotFound(format!(
            "no 4 markers match the L-frame's shape (best misfit {:.1} mm): check the L-frame dimensions and the wand length",
            err.sqrt() * 1e3
        ))),
        None => Err(FloorError::NotFound("no candidate markers".into())),
    }
}

/// The world the L-frame defines, as `new_world_from_old`, and its fit. `camera_centres` (old frame)
/// tell up from down: the cameras must be on the side +z points to, or the world is mirrored.
pub fn lframe_world(
    markers: &[Point3<f64>; 4],
    frame: &LFrame,
    camera_centres: &[Point3<f64>],
) -> Result<(Isometry3<f64>, LFrameFit), FloorError> {
    let [o, x1, x2, y] = *markers;
    // The long arm's direction from a line fit of its three markers; z from the arms' cross product.
    let x_dir = ((x2 - o) + (x1 - o) * (frame.x_arm_m[0] / frame.x_arm_m[1])).normalize();
    let y_raw = y - o;
    let z_dir = x_dir.cross(&y_raw).normalize();
    let mean_cam =
        camera_centres.iter().fold(Vector3::zeros(), |a, c| a + c.coords) / camera_centres.len().max(1) as f64;
    if (mean_cam - o.coords).dot(&z_dir) < 0.0 {
        return Err(FloorError::Mirrored);
    }
    let y_dir = z_dir.cross(&x_dir);
    let origin = o - z_dir * frame.marker_height_m;
    let new_from_old = world_from_axes([x_dir, y_dir, z_dir], &origin);
    let centroid = markers.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / 4.0;
    let plane_rms_m = (markers.iter().map(|p| (p.coords - centroid).dot(&z_dir).powi(2)).sum::<f64>() / 4.0).sqrt();
    let arm_angle_deg = (x2 - o).angle(&y_raw).to_degrees();
    let fit =
        LFrameFit { plane_rms_m, arm_angle_deg, scale_ratio: (x2 - o).norm() / frame.x_arm_m[1], markers: *markers };
    Ok((new_from_old, fit))
}

/// `new_from_old` for a world whose axes, given in the old frame, are `axes` (orthonormal, right-handed)
/// and whose origin is `origin` (old frame).
fn world_from_axes(axes: [Vector3<f64>; 3], origin: &Point3<f64>) -> Isometry3<f64> {
    // old_from_new: columns are the new axes in the old frame.
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(&axes)));
    Isometry3::from_parts(Translation3::from(origin.coords), rot).inverse()
}

/// `new_from_old` for a world with +z along `up` (unit, old frame), the origin at `origin` (old frame)
/// and +x the old x axis projected onto the floor (the old y axis when `up` is within 26 degrees of x).
pub fn world_from_up(up: &Vector3<f64>, origin: &Point3<f64>) -> Isometry3<f64> {
    let x0 = if up.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let x = (x0 - up * up.dot(&x0)).normalize();
    world_from_axes([x, up.cross(&x), *up], origin)
}

/// How a floor plane was fitted to markers lying on the floor.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PlaneFit {
    /// Markers used.
    pub markers: usize,
    /// RMS distance of the markers from the plane, m.
    pub plane_rms_m: f64,
}

/// The world a plane of floor markers defines (no L-frame): +z the plane's normal towards the cameras,
/// origin under the markers' centroid on the floor (marker centres `marker_height_m` above it), +x the
/// old frame's x axis projected onto the floor (the reference camera's image right, on a fresh
/// calibration). Needs 3+ markers not all on one line.
pub fn plane_world(
    markers: &[Point3<f64>],
    marker_height_m: f64,
    camera_centres: &[Point3<f64>],
) -> Result<(Isometry3<f64>, PlaneFit), FloorError> {
    if markers.len() < 3 {
        return Err(FloorError::NotFound(format!(
            "{} floor marker(s) reconstructed, a plane needs 3 or more: place more markers on the floor",
            markers.len()
        )));
    }
    let n = markers.len() as f64;
    let c = markers.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let cov: Matrix3<f64> = markers.iter().map(|p| (p.coords - c) * (p.coords - c).transpose()).sum();
    let eig = cov.symmetric_eigen();
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let (smallest, middle) = (eig.eigenvalues[idx[0]], eig.eigenvalues[idx[1]]);
    // Their spread across the best line through them (standard deviation) must be 5 cm or more, or the
    // plane's tilt about that line is undetermined.
    if (middle.max(0.0) / n).sqrt() < 0.05 {
        return Err(FloorError::NotFound(
            "the floor markers lie (nearly) on one line: spread them over the floor, 10 cm or more off any line".into(),
        ));
    }
    let mut z: Vector3<f64> = eig.eigenvectors.column(idx[0]).into();
    let mean_cam =
        camera_centres.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / camera_centres.len().max(1) as f64;
    if (mean_cam - c).dot(&z) < 0.0 {
        z = -z;
    }
    let fit = PlaneFit { markers: markers.len(), plane_rms_m: (smallest.max(0.0) / n).sqrt() };
    Ok((world_from_up(&z, &Point3::from(c - z * marker_height_m)), fit))
}

/// Move cameras into a new world: `camera_from_new = camera_from_old * old_from_new`.
pub fn move_cameras(cameras: &mut [CameraModel], new_from_old: &Isometry3<f64>) {
    let old_from_new = new_from_old.inverse();
    for c in cameras {
        c.camera_from_world = CameraFromWorld(c.camera_from_world.0 * old_from_new);
    }
}

/// A warning about a calibration that is usable but suspicious.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Warning {
    /// The camera concerned, if one.
    pub camera: Option<String>,
    /// What is wrong and what to do.
    pub message: String,
}

/// The checks of a finished calibration in its final world (z up, floor at z = 0): errors for cameras
/// below the floor; warnings for cameras whose image "up" points down (gravity along the wrong axis: a
/// camera mounted upside down, or a world upside down), for volume points under the floor, and for an
/// L-frame whose fit is poor.
pub fn check_world(
    cameras: &[CameraModel],
    volume_points: &[Point3<f64>],
    fit: Option<&LFrameFit>,
) -> Result<Vec<Warning>, FloorError> {
    let mut warnings = Vec::new();
    for c in cameras {
        let centre = c.center();
        if centre.z < 0.0 {
            return Err(FloorError::CameraBelowFloor { camera: c.name.clone(), depth_m: -centre.z });
        }
        // The image's up direction (-y of the camera) in the world.
        let up = c.camera_from_world.0.rotation.inverse() * Vector3::new(0.0, -1.0, 0.0);
        if up.z < 0.0 {
            warnings.push(Warning {
                camera: Some(c.name.clone()),
                message: format!(
                    "camera {}'s image is upside down relative to the floor (image up points {:.0} degrees below horizontal): \
                     is the camera mounted upside down, or was the L-frame placed upside down?",
                    c.name,
                    (-up.z).asin().to_degrees()
                ),
            });
        }
    }
    if !volume_points.is_empty() {
        let below = volume_points.iter().filter(|p| p.z < -0.02).count();
        if below * 100 > volume_points.len() {
            warnings.push(Warning {
                camera: None,
                message: format!(
                    "{below} of {} wand markers ({:.1} %) are more than 2 cm under the floor: the floor is wrong \
                     (was the L-frame on the floor?)",
                    volume_points.len(),
                    100.0 * below as f64 / volume_points.len() as f64
                ),
            });
        }
    }
    if let Some(f) = fit {
        if (f.arm_angle_deg - 90.0).abs() > 1.0 {
            warnings.push(Warning {
                camera: None,
                message: format!(
                    "the L-frame's arms meet at {:.2} degrees, not 90: is a marker missing or moved?",
                    f.arm_angle_deg
                ),
            });
        }
        if (f.scale_ratio - 1.0).abs() > 0.005 {
            warnings.push(Warning {
                camera: None,
                message: format!(
                    "the L-frame measures {:.2} % {} than its nominal size: check --wand-length",
                    (f.scale_ratio - 1.0).abs() * 100.0,
                    if f.scale_ratio > 1.0 { "larger" } else { "smaller" }
                ),
            });
        }
        if f.plane_rms_m > 0.003 {
            warnings.push(Warning {
                camera: None,
                message: format!(
                    "the L-frame's markers are {:.1} mm RMS off a plane: is it lying flat?",
                    f.plane_rms_m * 1e3
                ),
            });
        }
    }
    Ok(warnings)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn truth_markers(f: &LFrame) -> [Point3<f64>; 4] {
        let h = f.marker_height_m;
        [
            Point3::new(0.0, 0.0, h),
            Point3::new(f.x_arm_m[0], 0.0, h),
            Point3::new(f.x_arm_m[1], 0.0, h),
            Point3::new(0.0, f.y_arm_m, h),
        ]
    }

    /// Markers seen in an arbitrary frame (rotated, moved) give back that frame exactly.
    #[test]
    fn lframe_recovers_the_world() {
        let f = LFrame::default();
        let old_from_world =
            Isometry3::from_parts(Translation3::new(0.3, -1.2, 2.0), UnitQuaternion::from_euler_angles(0.4, -1.1, 2.0));
        let seen: Vec<Point3<f64>> = truth_markers(&f).iter().map(|p| old_from_world * p).collect();
        let shuffled = [seen[2], seen[0], Point3::new(5.0, 5.0, 5.0), seen[3], seen[1]];
        let m = identify_lframe(&shuffled, &f).unwrap();
        let cams = [old_from_world * Point3::new(3.0, 3.0, 2.5)];
        let (new_from_old, fit) = lframe_world(&m, &f, &cams).unwrap();
        let err = new_from_old * old_from_world;
        assert!(err.translation.vector.norm() < 1e-12 && err.rotation.angle() < 1e-12, "{err:?}");
        assert!((fit.arm_angle_deg - 90.0).abs() < 1e-9 && (fit.scale_ratio - 1.0).abs() < 1e-12);
    }

    /// Floor markers seen in a tilted, moved frame give back the floor: z = 0 at the markers' base,
    /// +z towards the cameras; collinear markers are refused.
    #[test]
    fn plane_recovers_the_floor() {
        let old_from_world =
            Isometry3::from_parts(Translation3::new(0.3, -1.2, 2.0), UnitQuaternion::from_euler_angles(0.4, -1.1, 2.0));
        let floor = [(0.0, 0.0), (1.0, 0.2), (-0.5, 0.8), (0.3, -1.1)];
        let seen: Vec<Point3<f64>> = floor.iter().map(|&(x, y)| old_from_world * Point3::new(x, y, 0.007)).collect();
        let cams = [old_from_world * Point3::new(3.0, 3.0, 2.5)];
        let (new_from_old, fit) = plane_world(&seen, 0.007, &cams).unwrap();
        assert!(fit.plane_rms_m < 1e-7); // sqrt of an eigenvalue that is round-off (1e-16)
        for p in &seen {
            assert!(((new_from_old * p).z - 0.007).abs() < 1e-12);
        }
        assert!((new_from_old * cams[0]).z > 2.0);
        let line: Vec<Point3<f64>> = (0..4).map(|k| Point3::new(k as f64 * 0.3, 0.0, 0.0)).collect();
        assert!(plane_world(&line, 0.007, &cams).is_err());
    }

    /// Cameras on the -z side of the L-frame: refused as mirrored.
    #[test]
    fn mirrored_world_is_refused() {
        let f = LFrame::default();
        let m = truth_markers(&f);
        let e = lframe_world(&m, &f, &[Point3::new(1.0, 1.0, -2.0)]).unwrap_err();
        assert_eq!(e, FloorError::Mirrored);
    }
}
