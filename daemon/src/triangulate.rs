//! `mocap triangulate --calibration FILE --points2d FILE.csv --out FILE.csv`: 3D points from 2D points
//! detected elsewhere, with any calibration mocapd reads (its own TOML, OpenCV FileStorage, aniposelib
//! TOML), through the live pipeline's correspondence and triangulation
//! ([`mocap_engine::reconstruct::correspond::Reconstructor`]).
//!
//! Input CSV: the header `frame,camera,u,v`, then one row per 2D point: the frame number (an integer;
//! frames in any order, rows of a frame in any order, unlabelled), the camera's name in the
//! calibration, and the pixel as the camera produced it (distortion included; OpenCV's pixel-centre
//! convention). Output CSV: `frame,x,y,z,residual_px,cameras`: one row per reconstructed point, frames
//! ascending, in the calibration's world units; `residual_px` the RMS reprojection error of its rays,
//! `cameras` how many rays it has.
//!
//! Rows naming a camera the calibration lacks, and non-finite or out-of-image pixels, are counted and
//! reported, never fatal: the rest of the frame is still reconstructed.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;

use mocap_engine::camera::CameraModel;
use mocap_engine::reconstruct::correspond::{ReconstructionParams, Reconstructor};
use nalgebra::{Matrix3, Point2, Point3, Vector3};
use serde::Serialize;

/// Options of `mocap triangulate`.
#[derive(Debug, Clone, Copy, Default)]
pub struct TriangulateOptions {
    /// Largest distance between two rays of one point, world units (default: see
    /// [`default_ray_distance`]).
    pub max_ray_distance: Option<f64>,
    /// Largest reprojection error of a ray, pixels (default 1.5).
    pub max_reprojection_px: Option<f64>,
    /// Fewest rays per point (default 2).
    pub min_cameras: Option<usize>,
}

/// What `mocap triangulate` did (printed with `--json`).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TriangulateReport {
    /// Frames in the input.
    pub frames: usize,
    /// 2D rows read.
    pub points2d: usize,
    /// 3D points written.
    pub points3d: usize,
    /// Rows whose camera the calibration lacks, by camera name.
    pub unknown_camera_rows: BTreeMap<String, usize>,
    /// Rows with a non-finite or out-of-image pixel.
    pub invalid_rows: usize,
    /// Valid 2D points no 3D point used.
    pub unused_2d: usize,
    /// Points written by number of rays (`"2"`, `"3"`, ...).
    pub by_cameras: BTreeMap<String, usize>,
    /// Median residual of the written points, pixels.
    pub median_residual_px: f64,
    /// The ray-distance gate used, world units.
    pub max_ray_distance: f64,
    /// The reprojection gate used, pixels.
    pub max_reprojection_px: f64,
}

/// The default ray-distance gate: two rays of one point pass as far apart as their reprojection errors
/// allow at the stage's depth, `2 x max_reprojection_px x depth / focal`, with `depth` the median
/// distance from the cameras to the point nearest all optical axes (the volume they look at) and
/// `focal` the median focal length in pixels. For the simulated stage (cameras 4-6 m away, f 1000 px)
/// that is about 15 mm; for a 0.5 m rig of 500 px cameras about 3 mm.
pub fn default_ray_distance(cameras: &[CameraModel], max_reprojection_px: f64) -> f64 {
    let fallback = 0.008;
    if cameras.len() < 2 {
        return fallback;
    }
    let Some(centre) = stage_centre(cameras) else { return fallback };
    let mut depths: Vec<f64> = cameras.iter().map(|c| (c.center() - centre).norm()).collect();
    let mut focals: Vec<f64> = cameras.iter().map(|c| 0.5 * (c.intrinsics.fx + c.intrinsics.fy)).collect();
    let (depth, focal) = (median(&mut depths), median(&mut focals));
    let gate = 2.0 * max_reprojection_px * depth / focal;
    if gate.is_finite() && gate > 0.0 {
        gate
    } else {
        fallback
    }
}

/// The point the cameras look at: the least-squares point nearest every optical axis
/// (`sum (I - d d^T) (p - c) = 0`); `None` when the axes are all parallel.
pub fn stage_centre(cameras: &[CameraModel]) -> Option<Point3<f64>> {
    let mut a = Matrix3::zeros();
    let mut b = Vector3::zeros();
    for cam in cameras {
        let d = cam.camera_from_world.inverse().0.rotation * Vector3::z();
        let m = Matrix3::identity() - d * d.transpose();
        a += m;
        b += m * cam.center().coords;
    }
    a.try_inverse().map(|inv| Point3::from(inv * b))
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

/// One frame's 2D points per camera, in calibration order.
type Frames = BTreeMap<i64, Vec<Vec<Point2<f64>>>>;

/// Parse the 2D points CSV. Errors name the line.
fn read_points(text: &str, cameras: &[CameraModel], report: &mut TriangulateReport) -> Result<Frames, String> {
    let index: HashMap<&str, usize> = cameras.iter().enumerate().map(|(i, c)| (c.name.as_str(), i)).collect();
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
    let header: Vec<String> = match lines.next() {
        Some((_, h)) => h.split(',').map(|s| s.trim().trim_start_matches('\u{feff}').to_ascii_lowercase()).collect(),
        None => return Err("the file is empty: expected the header frame,camera,u,v".into()),
    };
    if header != ["frame", "camera", "u", "v"] {
        return Err(format!("line 1: the header must be frame,camera,u,v (got {})", header.join(",")));
    }
    let mut frames: Frames = BTreeMap::new();
    for (i, line) in lines {
        let n = i + 1;
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let [frame, camera, u, v] = fields.as_slice() else {
            return Err(format!("line {n}: expected 4 fields frame,camera,u,v, got {}", fields.len()));
        };
        let frame: i64 = frame.parse().map_err(|_| format!("line {n}: frame `{frame}` is not an integer"))?;
        let number = |s: &str, what: &str| -> Result<f64, String> {
            match s.to_ascii_lowercase().as_str() {
                "" | "nan" => Ok(f64::NAN),
                _ => s.parse::<f64>().map_err(|_| format!("line {n}: {what} `{s}` is not a number")),
            }
        };
        let (u, v) = (number(u, "u")?, number(v, "v")?);
        report.points2d += 1;
        let Some(&c) = index.get(camera) else {
            *report.unknown_camera_rows.entry((*camera).to_string()).or_default() += 1;
            continue;
        };
        let cam = &cameras[c];
        let inside = u.is_finite()
            && v.is_finite()
            && u >= -0.5
            && v >= -0.5
            && u <= f64::from(cam.width) - 0.5
            && v <= f64::from(cam.height) - 0.5;
        if !inside {
            report.invalid_rows += 1;
            continue;
        }
        let slot = frames.entry(frame).or_insert_with(|| vec![Vec::new(); cameras.len()]);
        slot[c].push(Point2::new(u, v));
    }
    Ok(frames)
}

/// Run `mocap triangulate`; `progress` gets (frames done, frames).
pub fn triangulate_file(
    calibration: &Path,
    points2d: &Path,
    out: &Path,
    options: TriangulateOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<TriangulateReport, String> {
    let cal = crate::calibrate::read_calibration(calibration, None).map_err(|e| e.to_string())?;
    if cal.cameras.len() < 2 {
        return Err(format!(
            "{}: {} camera(s): triangulation needs at least two",
            calibration.display(),
            cal.cameras.len()
        ));
    }
    let text = std::fs::read_to_string(points2d).map_err(|e| format!("cannot read {}: {e}", points2d.display()))?;
    let max_reprojection_px = options.max_reprojection_px.unwrap_or(1.5);
    if !(max_reprojection_px.is_finite() && max_reprojection_px > 0.0) {
        return Err(format!("--max-reprojection-px must be a positive number of pixels (got {max_reprojection_px})"));
    }
    let max_ray_distance =
        options.max_ray_distance.unwrap_or_else(|| default_ray_distance(&cal.cameras, max_reprojection_px));
    if !(max_ray_distance.is_finite() && max_ray_distance > 0.0) {
        return Err(format!("--max-ray-distance must be a positive length (got {max_ray_distance})"));
    }
    let mut report = TriangulateReport {
        frames: 0,
        points2d: 0,
        points3d: 0,
        unknown_camera_rows: BTreeMap::new(),
        invalid_rows: 0,
        unused_2d: 0,
        by_cameras: BTreeMap::new(),
        median_residual_px: f64::NAN,
        max_ray_distance,
        max_reprojection_px,
    };
    let frames = read_points(&text, &cal.cameras, &mut report).map_err(|e| format!("{}: {e}", points2d.display()))?;
    report.frames = frames.len();
    let params = ReconstructionParams {
        max_ray_distance_m: max_ray_distance,
        max_reprojection_px,
        min_cameras: options.min_cameras.unwrap_or(2).max(2),
        // In front of the cameras by a hair of the stage's scale.
        min_depth_m: max_ray_distance,
        // Frames of a file are independent: no tracks to seed from.
        seed_from_tracks: false,
    };
    let mut recon = Reconstructor::new(cal.cameras.clone(), params);
    let mut csv: Vec<u8> = Vec::with_capacity(frames.len() * 64);
    let _ = writeln!(csv, "frame,x,y,z,residual_px,cameras");
    let mut residuals = Vec::new();
    let total = frames.len();
    for (k, (frame, per_camera)) in frames.iter().enumerate() {
        let (points, stats) = recon.reconstruct(per_camera);
        report.unused_2d += stats.unused_2d;
        for p in points {
            let rays = p.observations.len();
            let _ =
                writeln!(csv, "{frame},{},{},{},{:.6},{rays}", p.position.x, p.position.y, p.position.z, p.residual_px);
            *report.by_cameras.entry(rays.to_string()).or_default() += 1;
            residuals.push(p.residual_px);
            report.points3d += 1;
        }
        progress(k + 1, total);
    }
    report.median_residual_px = median(&mut residuals);
    crate::motion_io::write_atomically(out, &csv)?;
    Ok(report)
}
