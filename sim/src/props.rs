//! Calibration props: a wand waved through the volume and an L-frame lying on the floor.
//!
//! # Wand (`scenario = "wand"`)
//!
//! Three markers on a straight wand, at `0`, [`WAND_MIDDLE_FRACTION`] `* L` and `L` along it from end A
//! (`L = wand-length-m`, end to end, marker centre to marker centre). The middle marker is off-centre so
//! that the two ends can be told apart in every image, as on commercial wands. The wand's centre follows
//! a smooth path through the volume (incommensurate sinusoids, x and y within +-1.7 m, z from 0.2 to 1.9 m)
//! while it turns about the vertical and tilts up to 60 degrees: a pure function of stage time.
//!
//! # L-frame (`scenario = "lframe"`)
//!
//! Four markers resting on the floor (centres one marker radius above it): the corner at the world
//! origin, two more along +x at [`LFRAME_X_ARM_M`], and one along +y at [`LFRAME_Y_ARM_M`]. It defines
//! the world: origin at the corner on the floor, +x along the long arm, +z up.

use nalgebra::{Point3, Vector3};

/// Where the middle wand marker sits, as a fraction of the wand length from end A.
pub const WAND_MIDDLE_FRACTION: f64 = 0.36;
/// L-frame: distances of the long-arm markers from the corner along +x, m (corner, then two).
pub const LFRAME_X_ARM_M: [f64; 2] = [0.2, 0.5];
/// L-frame: distance of the short-arm marker from the corner along +y, m.
pub const LFRAME_Y_ARM_M: f64 = 0.35;

/// Marker names of the wand, end A first.
pub const WAND_MARKER_NAMES: [&str; 3] = ["wand_a", "wand_mid", "wand_b"];
/// Marker names of the L-frame.
pub const LFRAME_MARKER_NAMES: [&str; 4] = ["lframe_origin", "lframe_x1", "lframe_x2", "lframe_y"];

/// The three wand marker centres at stage time `t` (s), end A first.
pub fn wand_markers(t: f64, length_m: f64) -> Vec<Point3<f64>> {
    use std::f64::consts::TAU;
    let s = |f: f64, phase: f64| (TAU * f * t + phase).sin();
    let centre = Point3::new(
        1.5 * s(0.131, 0.3) + 0.2 * s(0.83, 1.1),
        1.5 * s(0.173, 2.0) + 0.2 * s(0.71, 0.4),
        1.05 + 0.75 * s(0.219, 0.9) + 0.12 * s(0.97, 2.5),
    );
    let azimuth = TAU * 0.29 * t + 0.8 * s(0.11, 0.0);
    let elevation = (60f64).to_radians() * s(0.37, 1.7);
    let dir = Vector3::new(elevation.cos() * azimuth.cos(), elevation.cos() * azimuth.sin(), elevation.sin());
    [0.0, WAND_MIDDLE_FRACTION, 1.0].iter().map(|f| centre + dir * (length_m * (f - 0.5))).collect()
}

/// The four L-frame marker centres (corner, +x near, +x far, +y) for markers of radius `radius_m`.
pub fn lframe_markers(radius_m: f64) -> Vec<Point3<f64>> {
    vec![
        Point3::new(0.0, 0.0, radius_m),
        Point3::new(LFRAME_X_ARM_M[0], 0.0, radius_m),
        Point3::new(LFRAME_X_ARM_M[1], 0.0, radius_m),
        Point3::new(0.0, LFRAME_Y_ARM_M, radius_m),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The wand stays rigid (end to end = L exactly, middle at its fraction) and inside the volume.
    #[test]
    fn wand_is_rigid_and_inside_the_volume() {
        for k in 0..2000 {
            let t = k as f64 / 120.0;
            let m = wand_markers(t, 0.5);
            assert!(((m[2] - m[0]).norm() - 0.5).abs() < 1e-12);
            assert!(((m[1] - m[0]).norm() - 0.18).abs() < 1e-12);
            for p in &m {
                assert!(p.x.abs() < 2.0 && p.y.abs() < 2.0 && p.z > 0.0 && p.z < 2.2, "{p} at {t}");
            }
        }
    }
}
