//! `mocap calibrate`: a whole stage from a wand take (and an L-frame take for the floor), one camera from
//! checkerboard photos, or one camera from known 3D-2D points.
//!
//! `mocap calibrate wand TAKE_DIR --wand-length METRES [--lframe TAKE_DIR] --out STAGE.toml --report DIR`
//! writes the stage calibration (mocapd's TOML, which `[stage] calibration` loads) and, in the report
//! folder, `report.json` (per camera: image error px RMS, world error mm, observations used and
//! rejected, image coverage; the wand; the floor; warnings) and `report.png` (per-camera residual bars
//! and a coverage map per camera).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use mocap_drivers::Payload;
use mocap_engine::calib::bundle::{geometric_thresholds, BundleOptions, BundleProgress, CameraFlags, RobustLoss};
use mocap_engine::calib::floor::{self, LFrame, LFrameFit, Warning};
use mocap_engine::calib::wand::{
    frames_per_camera, identify_wand, solve_wand, triangulate_wand, WandFrame, WandOptions,
};
use mocap_engine::camera::calibration::Calibration;
use mocap_engine::camera::{CameraFromWorld, CameraModel, Distortion, Intrinsics};
use mocap_engine::reconstruct::{ReconstructionParams, Reconstructor};
use nalgebra::{Isometry3, Point2, Point3, Vector3};
use serde::Serialize;

use crate::plot::{self, Canvas};
use crate::take::{TakeContents, TakeError};

/// Errors of `mocap calibrate`.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// A take could not be read.
    #[error("{0}")]
    Take(#[from] TakeError),
    /// The take has no usable camera data.
    #[error("{0}")]
    Input(String),
    /// The wand calibration failed.
    #[error("{0}")]
    Wand(#[from] mocap_engine::calib::wand::WandError),
    /// The floor could not be set or the result is refused.
    #[error("{0}")]
    Floor(#[from] floor::FloorError),
    /// An output could not be written.
    #[error("cannot write {path}: {detail}")]
    Write {
        /// The output.
        path: String,
        /// Why.
        detail: String,
    },
}

/// What `mocap calibrate wand` was asked to do.
#[derive(Debug, Clone)]
pub struct WandArgs {
    /// The wand take.
    pub take_dir: PathBuf,
    /// End-to-end wand length, m.
    pub wand_length_m: f64,
    /// The L-frame take, if any.
    pub lframe: Option<PathBuf>,
    /// A take of markers lying on the floor (no L-frame): sets the floor only.
    pub floor: Option<PathBuf>,
    /// Output stage calibration.
    pub out: PathBuf,
    /// Report folder.
    pub report: PathBuf,
    /// Nominal focal length of the lenses, px (the starting guess); default: the sensor width.
    pub focal_px: Option<f64>,
    /// A starting calibration for the intrinsics (poses are ignored).
    pub initial: Option<PathBuf>,
    /// L-frame marker centre height above the floor, m.
    pub lframe_marker_height_m: f64,
    /// Most wand frames in the adjustment.
    pub max_frames: usize,
}

/// One camera in the report.
#[derive(Debug, Clone, Serialize)]
pub struct CameraReport {
    /// Camera name.
    pub name: String,
    /// Wand frames the camera saw the wand in.
    pub wand_frames: usize,
    /// RMS reprojection error of its used observations, px.
    pub image_error_px: f64,
    /// RMS distance of its rays from the reconstructed wand markers, mm.
    pub world_error_mm: f64,
    /// Observations used in the final pass.
    pub observations_used: usize,
    /// Observations rejected (outliers).
    pub observations_rejected: usize,
    /// Fraction of the image (a 16 x 12 grid) with at least one used observation.
    pub coverage: f64,
    /// The lens: `fx`, `fy`, `cx`, `cy`, `dist` in the JSON.
    #[serde(flatten)]
    pub lens: LensFigures,
    /// Camera centre in the world, m.
    pub centre_m: [f64; 3],
    #[serde(skip)]
    coverage_cells: Vec<f64>,
}

/// The wand's figures.
#[derive(Debug, Clone, Serialize)]
pub struct WandFigures {
    /// Frames in the take with the wand seen by 2+ cameras.
    pub frames_seen: usize,
    /// Frames in the adjustment.
    pub frames_used: usize,
    /// Nominal length, m.
    pub length_m: f64,
    /// Mean reconstructed length, mm.
    pub length_mean_mm: f64,
    /// RMS deviation from the nominal of the length triangulated afresh in each frame with the final
    /// cameras (no length constraint), mm.
    pub length_rms_error_mm: f64,
}

/// `report.json` of `mocap calibrate wand`.
#[derive(Debug, Clone, Serialize)]
pub struct WandReport {
    /// The calibration written.
    pub out: String,
    /// Cameras.
    pub cameras: Vec<CameraReport>,
    /// Overall RMS reprojection error of the used observations, px.
    pub rms_px: f64,
    /// Median reprojection error of the used observations, px.
    pub median_px: f64,
    /// Median reprojection error before adjustment (initial poses), px.
    pub median_px_before: f64,
    /// The wand.
    pub wand: WandFigures,
    /// The L-frame fit (absent without `--lframe`).
    pub floor: Option<LFrameFit>,
    /// The floor-plane fit (with `--floor`).
    pub floor_plane: Option<floor::PlaneFit>,
    /// Warnings: usable but suspicious.
    pub warnings: Vec<Warning>,
    /// Bundle-adjustment iterations.
    pub iterations: usize,
    /// Wall time, s.
    pub elapsed_s: f64,
}

/// A lens as the reports give it: `fx`, `fy`, `cx`, `cy` (px) and `dist` (k1, k2, p1, p2, k3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LensFigures {
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// Distortion, OpenCV order: k1, k2, p1, p2, k3.
    pub dist: [f64; 5],
}

impl LensFigures {
    /// The figures of a lens.
    pub fn of(k: &Intrinsics, d: &Distortion) -> LensFigures {
        LensFigures { fx: k.fx, fy: k.fy, cx: k.cx, cy: k.cy, dist: [d.k1, d.k2, d.p1, d.p2, d.k3] }
    }

    /// Back to a lens (skew 0).
    pub fn lens(&self) -> mocap_engine::calib::zhang::Lens {
        let d = self.dist;
        mocap_engine::calib::zhang::Lens {
            intrinsics: Intrinsics { fx: self.fx, fy: self.fy, cx: self.cx, cy: self.cy, skew: 0.0 },
            distortion: Distortion { k1: d[0], k2: d[1], p1: d[2], p2: d[3], k3: d[4] },
        }
    }
}

/// Per camera slot of a take: its name and sensor size, and per genlock tick the blobs of each slot.
struct TakeViews {
    names: Vec<String>,
    sizes: Vec<Option<(u32, u32)>>,
    ticks: BTreeMap<u64, Vec<Option<Vec<Point2<f64>>>>>,
}

fn take_views(take: &TakeContents) -> Result<TakeViews, CalibrateError> {
    let names = take.meta.camera_slots.clone();
    if names.is_empty() {
        return Err(CalibrateError::Input(format!("take {} has no cameras", take.meta.take)));
    }
    let slot_of: BTreeMap<u16, usize> = take
        .meta
        .devices
        .iter()
        .filter_map(|d| Some((d.index, names.iter().position(|n| *n == d.info.name)?)))
        .collect();
    let mut sizes = vec![None; names.len()];
    let mut ticks: BTreeMap<u64, Vec<Option<Vec<Point2<f64>>>>> = BTreeMap::new();
    for s in &take.samples {
        let Payload::Centroids(f) = &s.payload else { continue };
        let (Some(&slot), Some(tick)) = (slot_of.get(&s.device.0), f.tick) else { continue };
        sizes[slot] = Some((f.width, f.height));
        let row = ticks.entry(tick).or_insert_with(|| vec![None; names.len()]);
        row[slot] = Some(f.centroids.iter().map(|c| Point2::new(c.x, c.y)).collect());
    }
    Ok(TakeViews { names, sizes, ticks })
}

/// The starting cameras: sensor sizes from the take, intrinsics from `initial` or nominal.
fn starting_cameras(views: &TakeViews, args: &WandArgs) -> Result<Vec<CameraModel>, CalibrateError> {
    let initial = match &args.initial {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| CalibrateError::Input(format!("cannot read {}: {e}", p.display())))?;
            Some(Calibration::from_toml(&text).map_err(|e| CalibrateError::Input(format!("{}: {e}", p.display())))?)
        }
        None => None,
    };
    views
        .names
        .iter()
        .zip(&views.sizes)
        .map(|(name, size)| {
            let Some((w, h)) = *size else {
                return Err(CalibrateError::Input(format!(
                    "camera {name} sent no frames in the wand take: check that it is connected"
                )));
            };
            if let Some(c) = initial.as_ref().and_then(|cal| cal.cameras.iter().find(|c| c.name == *name)) {
                return Ok(CameraModel { camera_from_world: CameraFromWorld(Isometry3::identity()), ..c.clone() });
            }
            let f = args.focal_px.unwrap_or(w as f64);
            Ok(CameraModel {
                name: name.clone(),
                width: w,
                height: h,
                intrinsics: Intrinsics {
                    fx: f,
                    fy: f,
                    cx: (w as f64 - 1.0) / 2.0,
                    cy: (h as f64 - 1.0) / 2.0,
                    skew: 0.0,
                },
                distortion: Distortion::default(),
                camera_from_world: CameraFromWorld(Isometry3::identity()),
            })
        })
        .collect()
}

/// The bundle adjustment `mocap calibrate wand` runs: every camera's pose, fx fy cx cy, k1 k2 and the
/// tangential p1 p2 free (they trade off against the principal point: fixing them at 0 biases cx, cy by
/// a pixel or two on real lenses), k3 held at 0; Huber loss at 1.5 px; outliers dropped above a
/// threshold falling from 15 to 1 px over 6 passes; wand ends tied to the wand length within 0.1 mm.
pub fn wand_bundle_options() -> BundleOptions {
    BundleOptions {
        flags: vec![CameraFlags { distortion: [true, true, true, true, false], ..CameraFlags::STANDARD }],
        loss: RobustLoss::Huber { scale_px: 1.5 },
        thresholds_px: geometric_thresholds(15.0, 1.0, 6),
        max_iterations: 40,
        distance_sigma_m: 1e-4,
        threads: 2,
        ..BundleOptions::default()
    }
}

/// `mocap calibrate wand`. `say` receives progress lines.
pub fn calibrate_wand(args: &WandArgs, say: &mut dyn FnMut(&str)) -> Result<WandReport, CalibrateError> {
    let started = Instant::now();
    let take = TakeContents::read(&args.take_dir)?;
    let views = take_views(&take)?;
    let start = starting_cameras(&views, args)?;
    let opts = WandOptions { wand_length_m: args.wand_length_m, ..WandOptions::default() };
    let frames: Vec<WandFrame> = views
        .ticks
        .iter()
        .map(|(&tick, row)| WandFrame {
            tick,
            views: row.iter().map(|b| b.as_ref().and_then(|b| identify_wand(b, opts.collinearity_px))).collect(),
        })
        .filter(|f| f.views.iter().filter(|v| v.is_some()).count() >= 2)
        .collect();
    say(&format!("{} frames with the wand seen by 2+ of {} cameras", frames.len(), start.len()));
    let bundle = wand_bundle_options();
    let mut last_pass = usize::MAX;
    let mut progress = |p: &BundleProgress| {
        if p.iteration == 0 || p.pass != last_pass {
            say(&format!(
                "bundle adjustment pass {}/{} (outliers above {:.1} px dropped): median {:.3} px over {} observations",
                p.pass + 1,
                p.passes,
                p.threshold_px,
                p.median_error_px,
                p.observations_used
            ));
            last_pass = p.pass;
        }
    };
    let sol = solve_wand(&start, &frames, &opts, &bundle, args.max_frames, &mut progress)?;
    let mut cameras = sol.cameras.clone();
    let mut points = sol.points.clone();

    // The floor.
    let mut warnings = Vec::new();
    let mut fit = None;
    let mut plane = None;
    if args.lframe.is_some() && args.floor.is_some() {
        return Err(CalibrateError::Input("give --lframe or --floor, not both".into()));
    }
    let new_from_old = match (&args.lframe, &args.floor) {
        (None, Some(dir)) => {
            let ftake = TakeContents::read(dir)?;
            let markers = lframe_points(&ftake, &cameras)?;
            let centres: Vec<Point3<f64>> = cameras.iter().map(|c| c.center()).collect();
            let (t, f) = floor::plane_world(&markers, args.lframe_marker_height_m, &centres)?;
            say(&format!("floor plane from {} markers, {:.2} mm RMS off the plane", f.markers, f.plane_rms_m * 1e3));
            if f.plane_rms_m > 0.003 {
                warnings.push(Warning {
                    camera: None,
                    message: format!(
                        "the floor markers are {:.1} mm RMS off a plane: are they all on the floor?",
                        f.plane_rms_m * 1e3
                    ),
                });
            }
            warnings.push(Warning {
                camera: None,
                message: "--floor sets the floor only: the origin (under the markers' centroid) and the x axis are \
                          arbitrary; use an L-frame to set them"
                    .into(),
            });
            plane = Some(f);
            t
        }
        (Some(dir), _) => {
            let ltake = TakeContents::read(dir)?;
            let markers = lframe_points(&ltake, &cameras)?;
            let frame = LFrame { marker_height_m: args.lframe_marker_height_m, ..LFrame::default() };
            let found = floor::identify_lframe(&markers, &frame)?;
            let centres: Vec<Point3<f64>> = cameras.iter().map(|c| c.center()).collect();
            let (t, f) = floor::lframe_world(&found, &frame, &centres)?;
            say(&format!(
                "L-frame: arms at {:.3} degrees, {:.2} mm off plane, scale {:.5}",
                f.arm_angle_deg,
                f.plane_rms_m * 1e3,
                f.scale_ratio
            ));
            fit = Some(f);
            t
        }
        (None, None) => {
            warnings.push(Warning {
                camera: None,
                message: "no --lframe: the floor and origin are a guess (z up from the cameras' mounting, \
                          floor under the lowest wand marker); capture an L-frame take to set them"
                    .into(),
            });
            guessed_world(&cameras, &points)
        }
    };
    floor::move_cameras(&mut cameras, &new_from_old);
    for p in &mut points {
        *p = new_from_old * *p;
    }
    warnings.extend(floor::check_world(&cameras, &points, fit.as_ref())?);

    // The report.
    let reports = camera_reports(&cameras, &points, &sol, &frames);
    // The wand's length from each used frame triangulated afresh with the final cameras (no length
    // constraint): an independent check of scale and accuracy.
    let lengths: Vec<f64> = sol
        .frames_used
        .iter()
        .filter_map(|&fi| {
            let w = triangulate_wand(&cameras, frames.get(fi)?);
            Some((w[2]? - w[0]?).norm())
        })
        .collect();
    let nl = lengths.len().max(1) as f64;
    let wand = WandFigures {
        frames_seen: frames.len(),
        frames_used: sol.frames_used.len(),
        length_m: args.wand_length_m,
        length_mean_mm: lengths.iter().sum::<f64>() / nl * 1e3,
        length_rms_error_mm: (lengths.iter().map(|l| (l - args.wand_length_m).powi(2)).sum::<f64>() / nl).sqrt() * 1e3,
    };
    let report = WandReport {
        out: args.out.display().to_string(),
        cameras: reports,
        rms_px: sol.bundle.after_used.rms_px,
        median_px: sol.bundle.after_used.median_px,
        median_px_before: sol.bundle.before.median_px,
        wand,
        floor: fit,
        floor_plane: plane,
        warnings,
        iterations: sol.bundle.iterations,
        elapsed_s: started.elapsed().as_secs_f64(),
    };
    write_file(&args.out, Calibration { cameras }.to_toml().as_bytes())?;
    std::fs::create_dir_all(&args.report)
        .map_err(|e| CalibrateError::Write { path: args.report.display().to_string(), detail: e.to_string() })?;
    let json = serde_json::to_string_pretty(&report).unwrap_or_default();
    write_file(&args.report.join("report.json"), json.as_bytes())?;
    let png = report_png(&report);
    png.save_png(&args.report.join("report.png")).map_err(|detail| CalibrateError::Write {
        path: args.report.join("report.png").display().to_string(),
        detail,
    })?;
    Ok(report)
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), CalibrateError> {
    std::fs::write(path, bytes)
        .map_err(|e| CalibrateError::Write { path: path.display().to_string(), detail: e.to_string() })
}

/// The static markers of an L-frame (or floor-marker) take: every frame reconstructed with the new cameras, points
/// clustered (within 1 cm), clusters seen in at least a third of the frames averaged.
fn lframe_points(take: &TakeContents, cameras: &[CameraModel]) -> Result<Vec<Point3<f64>>, CalibrateError> {
    let views = take_views(take)?;
    if views.names.len() != cameras.len() || views.names.iter().zip(cameras).any(|(n, c)| *n != c.name) {
        return Err(CalibrateError::Input(format!(
            "the L-frame take's cameras ({}) are not the wand take's ({})",
            views.names.join(", "),
            cameras.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")
        )));
    }
    let mut recon = Reconstructor::new(cameras.to_vec(), ReconstructionParams::default());
    let mut clusters: Vec<(Vector3<f64>, usize)> = Vec::new();
    let mut frames = 0usize;
    for row in views.ticks.values() {
        let input: Vec<Vec<Point2<f64>>> = row.iter().map(|b| b.clone().unwrap_or_default()).collect();
        let (pts, _) = recon.reconstruct(&input);
        frames += 1;
        for p in pts {
            match clusters.iter_mut().find(|(sum, n)| (sum / *n as f64 - p.position.coords).norm() < 0.01) {
                Some((sum, n)) => {
                    *sum += p.position.coords;
                    *n += 1;
                }
                None => clusters.push((p.position.coords, 1)),
            }
        }
    }
    let out: Vec<Point3<f64>> =
        clusters.iter().filter(|(_, n)| *n * 3 >= frames).map(|(s, n)| Point3::from(s / *n as f64)).collect();
    if frames == 0 {
        return Err(CalibrateError::Input(format!("L-frame take {} holds no camera frames", take.meta.take)));
    }
    Ok(out)
}

/// Without an L-frame: +z opposite the cameras' mean image-down direction, origin under the wand
/// volume's centre at the height of its lowest marker.
fn guessed_world(cameras: &[CameraModel], points: &[Point3<f64>]) -> Isometry3<f64> {
    let up = cameras
        .iter()
        .map(|c| c.camera_from_world.0.rotation.inverse() * Vector3::new(0.0, -1.0, 0.0))
        .fold(Vector3::zeros(), |a, u| a + u);
    let z = if up.norm() > 1e-9 { up.normalize() } else { Vector3::z() };
    let n = points.len().max(1) as f64;
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let low = points.iter().map(|p| p.coords.dot(&z)).fold(f64::INFINITY, f64::min);
    let low = if low.is_finite() { low } else { 0.0 };
    floor::world_from_up(&z, &Point3::from(c - z * (c.dot(&z) - low)))
}

const GRID: (usize, usize) = (16, 12);

fn camera_reports(
    cameras: &[CameraModel],
    points_world: &[Point3<f64>],
    sol: &mocap_engine::calib::wand::WandSolution,
    frames: &[WandFrame],
) -> Vec<CameraReport> {
    let wand_frames = frames_per_camera(frames, cameras.len());
    let mut world_sq = vec![(0.0f64, 0usize); cameras.len()];
    let mut cells = vec![vec![0.0f64; GRID.0 * GRID.1]; cameras.len()];
    for (o, used) in sol.observations.iter().zip(&sol.bundle.used) {
        if !*used {
            continue;
        }
        let (Some(cam), Some(p)) = (cameras.get(o.camera), points_world.get(o.point)) else { continue };
        let ray = cam.ray(&o.pixel);
        let v = p - ray.origin;
        let d = (v - ray.direction.into_inner() * v.dot(&ray.direction)).norm();
        world_sq[o.camera].0 += d * d;
        world_sq[o.camera].1 += 1;
        let gx =
            ((o.pixel.x + 0.5) / cam.width as f64 * GRID.0 as f64).floor().clamp(0.0, GRID.0 as f64 - 1.0) as usize;
        let gy =
            ((o.pixel.y + 0.5) / cam.height as f64 * GRID.1 as f64).floor().clamp(0.0, GRID.1 as f64 - 1.0) as usize;
        cells[o.camera][gy * GRID.0 + gx] += 1.0;
    }
    cameras
        .iter()
        .enumerate()
        .map(|(c, cam)| {
            let stats = sol.bundle.per_camera.get(c).copied().unwrap_or_default();
            let (sq, n) = world_sq[c];
            let k = cam.intrinsics;
            let d = cam.distortion;
            let centre = cam.center();
            CameraReport {
                name: cam.name.clone(),
                wand_frames: wand_frames[c],
                image_error_px: stats.rms_px,
                world_error_mm: if n > 0 { (sq / n as f64).sqrt() * 1e3 } else { f64::NAN },
                observations_used: stats.used,
                observations_rejected: stats.rejected,
                coverage: cells[c].iter().filter(|v| **v > 0.0).count() as f64 / cells[c].len() as f64,
                lens: LensFigures::of(&k, &d),
                centre_m: [centre.x, centre.y, centre.z],
                coverage_cells: cells[c].clone(),
            }
        })
        .collect()
}

/// The report's plot: image and world error bars per camera, then one coverage map per camera.
fn report_png(r: &WandReport) -> Canvas {
    let n = r.cameras.len();
    let cols = 4usize;
    let map_rows = n.div_ceil(cols);
    let (w, chart_h, map_h) = (1200i64, 320i64, 200i64);
    let h = 40 + 2 * chart_h + map_rows as i64 * map_h + 20;
    let mut c = Canvas::new(w as u32, h as u32, plot::WHITE);
    c.text(
        20,
        10,
        &format!("WAND CALIBRATION: {n} CAMERAS, RMS {:.3} PX, {} WAND FRAMES", r.rms_px, r.wand.frames_used),
        2,
        plot::BLACK,
    );
    let labels: Vec<String> = r.cameras.iter().map(|c| c.name.to_uppercase()).collect();
    let img: Vec<f64> = r.cameras.iter().map(|c| c.image_error_px).collect();
    let world: Vec<f64> = r.cameras.iter().map(|c| c.world_error_mm).collect();
    let median = |v: &[f64]| {
        let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        s.sort_by(f64::total_cmp);
        s.get(s.len() / 2).copied().unwrap_or(0.0)
    };
    plot::bar_chart(
        &mut c,
        (20, 40, w - 20, 40 + chart_h),
        "IMAGE ERROR PER CAMERA (PX RMS)",
        &labels,
        &img,
        Some(2.0 * median(&img)),
    );
    plot::bar_chart(
        &mut c,
        (20, 40 + chart_h, w - 20, 40 + 2 * chart_h),
        "WORLD ERROR PER CAMERA (MM RMS, RAY TO MARKER)",
        &labels,
        &world,
        Some(2.0 * median(&world)),
    );
    let top = 40 + 2 * chart_h;
    let cell_w = (w - 40) / cols as i64;
    for (i, cam) in r.cameras.iter().enumerate() {
        let (row, col) = ((i / cols) as i64, (i % cols) as i64);
        let x0 = 20 + col * cell_w;
        let y0 = top + row * map_h;
        let title = format!("{} COVERAGE {:.0}%", cam.name.to_uppercase(), cam.coverage * 100.0);
        let mw = (cell_w - 20).min((map_h - 30) * GRID.0 as i64 / GRID.1 as i64);
        plot::heat_map(
            &mut c,
            (x0, y0 + 5, x0 + mw, y0 + 17 + mw * GRID.1 as i64 / GRID.0 as i64),
            &title,
            &cam.coverage_cells,
            GRID.0,
        );
    }
    c
}

/// Calibration file formats `mocap calibrate convert` reads and writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum CalFormat {
    /// mocapd's stage TOML (`[[camera]]` tables).
    Mocapd,
    /// aniposelib's calibration TOML (`[cam_N]` tables, Rodrigues rotations).
    Anipose,
    /// OpenCV FileStorage YAML (one camera, or a stereo pair as `M1 D1 M2 D2 R T`).
    OpencvYaml,
    /// OpenCV FileStorage XML.
    OpencvXml,
}

impl CalFormat {
    /// The format of `path`: by extension, and for `.toml` by its tables.
    pub fn detect(path: &Path, text: Option<&str>) -> Option<CalFormat> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "yml" | "yaml" => Some(CalFormat::OpencvYaml),
            "xml" => Some(CalFormat::OpencvXml),
            "toml" => match text {
                Some(t) if t.contains("[cam_") && !t.contains("[[camera]]") => Some(CalFormat::Anipose),
                _ => Some(CalFormat::Mocapd),
            },
            _ => None,
        }
    }
}

/// Read a calibration file in any [`CalFormat`] (detected when `format` is `None`).
pub fn read_calibration(path: &Path, format: Option<CalFormat>) -> Result<Calibration, CalibrateError> {
    use mocap_engine::calib::{anipose, opencv_storage};
    let text = std::fs::read_to_string(path)
        .map_err(|e| CalibrateError::Input(format!("cannot read {}: {e}", path.display())))?;
    let source = path.display().to_string();
    let format = format.or_else(|| CalFormat::detect(path, Some(&text))).ok_or_else(|| {
        CalibrateError::Input(format!("{source}: unknown calibration format (give --from, or use .toml, .yml or .xml)"))
    })?;
    let bad = |e: String| CalibrateError::Input(format!("{source}: {e}"));
    match format {
        CalFormat::Mocapd => Calibration::from_toml(&text).map_err(|e| bad(e.to_string())),
        CalFormat::Anipose => anipose::parse_calibration_toml(&text).map_err(|e| bad(e.to_string())),
        CalFormat::OpencvYaml | CalFormat::OpencvXml => {
            let storage = opencv_storage::read_storage(&text).map_err(|e| bad(e.to_string()))?;
            if storage.get("M1").is_some() || storage.get("K1").is_some() {
                let pair =
                    opencv_storage::stereo_from_storage(&storage, &source, None).map_err(|e| bad(e.to_string()))?;
                Ok(Calibration { cameras: vec![pair.left, pair.right] })
            } else {
                let cam =
                    opencv_storage::camera_from_storage(&storage, &source, None).map_err(|e| bad(e.to_string()))?;
                Ok(Calibration { cameras: vec![cam] })
            }
        }
    }
}

/// The text of `cal` in `format`. OpenCV files hold one camera or a stereo pair.
pub fn calibration_text(cal: &Calibration, format: CalFormat) -> Result<String, CalibrateError> {
    use mocap_engine::calib::{anipose, opencv_storage};
    let fmt = if format == CalFormat::OpencvXml { opencv_storage::Format::Xml } else { opencv_storage::Format::Yaml };
    match (format, cal.cameras.as_slice()) {
        (CalFormat::Mocapd, _) => Ok(cal.to_toml()),
        (CalFormat::Anipose, _) => Ok(anipose::write_calibration_toml(cal)),
        (_, [one]) => Ok(opencv_storage::write_camera(one, fmt)),
        (_, [left, right]) => Ok(opencv_storage::write_stereo(
            &opencv_storage::StereoPair { left: left.clone(), right: right.clone() },
            fmt,
        )),
        (_, cams) => Err(CalibrateError::Input(format!(
            "an OpenCV file holds one camera or a stereo pair, this calibration has {}: write mocapd or anipose TOML",
            cams.len()
        ))),
    }
}

/// Write `cal` to `out` in the format its extension names (`.yml`/`.yaml`, `.xml`: OpenCV; otherwise
/// mocapd's TOML).
pub fn write_calibration(out: &Path, cal: &Calibration) -> Result<(), CalibrateError> {
    let format = CalFormat::detect(out, None).unwrap_or(CalFormat::Mocapd);
    write_file(out, calibration_text(cal, format)?.as_bytes())
}

/// `mocap calibrate convert`: read `input`, write `output`; returns the number of cameras.
pub fn convert_calibration(
    input: &Path,
    output: &Path,
    from: Option<CalFormat>,
    to: Option<CalFormat>,
) -> Result<usize, CalibrateError> {
    let cal = read_calibration(input, from)?;
    let to = to.or_else(|| CalFormat::detect(output, None)).ok_or_else(|| {
        CalibrateError::Input(format!(
            "{}: unknown output format (give --to, or use .toml, .yml or .xml)",
            output.display()
        ))
    })?;
    let text = calibration_text(&cal, to)?;
    write_file(output, text.as_bytes())?;
    Ok(cal.cameras.len())
}

/// One view of `mocap calibrate board`'s report.
#[derive(Debug, Clone, Serialize)]
pub struct BoardViewReport {
    /// The image.
    pub image: String,
    /// Whether it was used.
    pub used: bool,
    /// Its RMS reprojection error, px (used views).
    pub rms_px: Option<f64>,
    /// Why it was rejected.
    pub reason: Option<String>,
}

/// A rejected view.
#[derive(Debug, Clone, Serialize)]
pub struct RejectedView {
    /// The image.
    pub image: String,
    /// Why.
    pub reason: String,
}

/// A used view's error.
#[derive(Debug, Clone, Serialize)]
pub struct ViewRms {
    /// The image.
    pub image: String,
    /// RMS reprojection error, px.
    pub rms_px: f64,
}

/// The report of `mocap calibrate board` (`--json REPORT.json`).
#[derive(Debug, Clone, Serialize)]
pub struct BoardReport {
    /// RMS reprojection error over all used corners, px (as OpenCV's calibrateCamera returns it).
    pub rms_px: f64,
    /// The lens: `fx`, `fy`, `cx`, `cy`, `dist` in the JSON.
    #[serde(flatten)]
    pub lens: LensFigures,
    /// Image size, px.
    pub image_size: [u32; 2],
    /// Number of views used.
    pub views_used: usize,
    /// The views left out, each with its reason.
    pub views_rejected: Vec<RejectedView>,
    /// RMS of each used view.
    pub per_view_rms_px: Vec<ViewRms>,
    /// Every view in input order.
    pub views: Vec<BoardViewReport>,
    /// Wall time, s.
    pub elapsed_s: f64,
}

/// Parse `COLSxROWS`.
pub fn parse_pattern(s: &str) -> Result<(usize, usize), String> {
    let (c, r) = s.split_once(['x', 'X']).ok_or_else(|| format!("`{s}` is not COLSxROWS (inner corners, e.g. 9x6)"))?;
    let (c, r): (usize, usize) = match (c.trim().parse(), r.trim().parse()) {
        (Ok(c), Ok(r)) => (c, r),
        _ => return Err(format!("`{s}` is not COLSxROWS (inner corners, e.g. 9x6)")),
    };
    if c < 2 || r < 2 || c > 64 || r > 64 {
        return Err(format!("`{s}`: a board has 2..64 inner corners per side"));
    }
    Ok((c, r))
}

/// Detect the board in each image, saying how each went.
fn board_views(
    images: &[PathBuf],
    pattern: (usize, usize),
    opts: &mocap_engine::calib::board::BoardOptions,
    say: &mut dyn FnMut(&str),
) -> Result<Vec<mocap_engine::calib::zhang::BoardView>, CalibrateError> {
    use mocap_engine::image::GrayImage;
    let mut views = Vec::with_capacity(images.len());
    for (i, path) in images.iter().enumerate() {
        let bytes =
            std::fs::read(path).map_err(|e| CalibrateError::Input(format!("cannot read {}: {e}", path.display())))?;
        let img = GrayImage::decode(&bytes).map_err(|e| CalibrateError::Input(format!("{}: {e}", path.display())))?;
        let v = mocap_engine::calib::zhang::observe_with(&img, pattern, opts);
        match &v {
            Ok(_) => say(&format!("[{}/{}] {}: board found", i + 1, images.len(), path.display())),
            Err(e) => say(&format!("[{}/{}] {}: {e}", i + 1, images.len(), path.display())),
        }
        views.push(v);
    }
    Ok(views)
}

/// Board detection options. `None`: OpenCV's calibration sample (`cornerSubPix(winSize = (11, 11))`, a
/// 23 x 23 window), so the numbers match what OpenCV users get. `Some(0)`: the detector's tight window
/// (11 x 11, shrunk on small squares), which on OpenCV's own sample images halves the RMS (0.195 against
/// 0.409 px: the 23 px window reaches the neighbouring corners' edges on small squares and moves corners
/// by up to 6 px inside OpenCV too). `Some(h)`: a `2h + 1` window, never shrunk.
fn board_options(subpix_half_window: Option<usize>) -> mocap_engine::calib::board::BoardOptions {
    use mocap_engine::calib::board::BoardOptions;
    match subpix_half_window {
        None => BoardOptions::opencv_tutorial(),
        Some(0) => BoardOptions::default(),
        Some(hw) => BoardOptions { subpix_half_window: hw, clamp_window_to_squares: false },
    }
}

/// Detected corners of one image, as `--corners` writes them.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct DetectedCorners {
    /// The image.
    pub image: String,
    /// Image size, px.
    pub image_size: [u32; 2],
    /// The inner corners in the detector's order (rows of COLS), px, pixel-centre convention.
    pub corners: Vec<[f64; 2]>,
}

/// `mocap calibrate board`: one camera's intrinsics from checkerboard photos. Writes `out` (a mocapd
/// calibration with the one camera at the identity pose), and the detected corners to `corners` when
/// given, and returns the report.
#[allow(clippy::too_many_arguments)] // the command line's options, one each
pub fn calibrate_board(
    images: &[PathBuf],
    pattern: (usize, usize),
    square_m: f64,
    subpix_half_window: Option<usize>,
    fix_aspect_ratio: bool,
    out: &Path,
    corners: Option<&Path>,
    say: &mut dyn FnMut(&str),
) -> Result<BoardReport, CalibrateError> {
    let started = Instant::now();
    if images.is_empty() {
        return Err(CalibrateError::Input("no --images given".into()));
    }
    let views = board_views(images, pattern, &board_options(subpix_half_window), say)?;
    if let Some(path) = corners {
        let found: Vec<DetectedCorners> = views
            .iter()
            .zip(images)
            .filter_map(|(v, p)| {
                let v = v.as_ref().ok()?;
                Some(DetectedCorners {
                    image: p.display().to_string(),
                    image_size: [v.image_size.0, v.image_size.1],
                    corners: v.corners.iter().map(|c| [c.x, c.y]).collect(),
                })
            })
            .collect();
        write_file(path, serde_json::to_string(&found).unwrap_or_default().as_bytes())?;
    }
    let (cal, report) = solve_board(images, &views, pattern, square_m, fix_aspect_ratio, started)?;
    write_calibration(out, &Calibration { cameras: vec![board_camera("cam0", &cal, Isometry3::identity())] })?;
    Ok(report)
}

/// The camera of a board calibration at `camera_from_world`.
fn board_camera(
    name: &str,
    cal: &mocap_engine::calib::zhang::BoardCalibration,
    camera_from_world: Isometry3<f64>,
) -> CameraModel {
    CameraModel {
        name: name.into(),
        width: cal.image_size.0,
        height: cal.image_size.1,
        intrinsics: cal.intrinsics,
        distortion: cal.distortion,
        camera_from_world: CameraFromWorld(camera_from_world),
    }
}

/// Calibrate one camera from its detected `views` (of `images`, in order) and build the report.
fn solve_board(
    images: &[PathBuf],
    views: &[mocap_engine::calib::zhang::BoardView],
    pattern: (usize, usize),
    square_m: f64,
    fix_aspect_ratio: bool,
    started: Instant,
) -> Result<(mocap_engine::calib::zhang::BoardCalibration, BoardReport), CalibrateError> {
    use mocap_engine::calib::zhang::{calibrate_board as solve, ZhangOptions};
    let opts = ZhangOptions { fix_aspect_ratio, ..ZhangOptions::default() };
    let cal = solve(views, pattern, square_m, &opts).map_err(|e| CalibrateError::Input(e.to_string()))?;
    let name = |i: usize| images.get(i).map(|p| p.display().to_string()).unwrap_or_default();
    let mut per_view = Vec::new();
    let mut all: Vec<BoardViewReport> = (0..images.len())
        .map(|i| BoardViewReport { image: name(i), used: false, rms_px: None, reason: None })
        .collect();
    for (&i, &rms) in cal.views_used.iter().zip(&cal.per_view_rms_px) {
        per_view.push(ViewRms { image: name(i), rms_px: rms });
        if let Some(v) = all.get_mut(i) {
            v.used = true;
            v.rms_px = Some(rms);
        }
    }
    let rejected: Vec<RejectedView> =
        cal.views_rejected.iter().map(|(i, r)| RejectedView { image: name(*i), reason: r.to_string() }).collect();
    for (i, r) in &cal.views_rejected {
        if let Some(v) = all.get_mut(*i) {
            v.reason = Some(r.to_string());
        }
    }
    let report = BoardReport {
        rms_px: cal.rms_px,
        lens: LensFigures::of(&cal.intrinsics, &cal.distortion),
        image_size: [cal.image_size.0, cal.image_size.1],
        views_used: cal.views_used.len(),
        views_rejected: rejected,
        per_view_rms_px: per_view,
        views: all,
        elapsed_s: started.elapsed().as_secs_f64(),
    };
    Ok((cal, report))
}

/// A per-view RMS bar chart of a board calibration.
pub fn board_plot(r: &BoardReport) -> Canvas {
    let mut c = Canvas::new(1000, 420, plot::WHITE);
    let labels: Vec<String> = r
        .per_view_rms_px
        .iter()
        .map(|v| Path::new(&v.image).file_stem().map(|s| s.to_string_lossy().to_uppercase()).unwrap_or_default())
        .collect();
    let values: Vec<f64> = r.per_view_rms_px.iter().map(|v| v.rms_px).collect();
    plot::bar_chart(
        &mut c,
        (10, 10, 990, 410),
        &format!("PER-VIEW RMS (PX); ALL {:.3} PX, FX {:.1} FY {:.1}", r.rms_px, r.lens.fx, r.lens.fy),
        &labels,
        &values,
        Some(3.0 * r.rms_px),
    );
    c
}

/// The result of `mocap calibrate stereo`.
#[derive(Debug, Clone, Serialize)]
pub struct StereoReport {
    /// The left camera's calibration.
    pub left: BoardReport,
    /// The right camera's calibration.
    pub right: BoardReport,
    /// RMS reprojection error of the stereo solve, px.
    pub rms_px: f64,
    /// Distance between the camera centres, m.
    pub baseline_m: f64,
    /// Right camera from left: rotation vector (Rodrigues), rad.
    pub rotation_rodrigues: [f64; 3],
    /// Right camera from left: translation, m.
    pub translation_m: [f64; 3],
    /// Pairs used.
    pub pairs_used: usize,
}

/// `mocap calibrate stereo`: both cameras' intrinsics from their own views, then their relative pose
/// from the simultaneous pairs with the intrinsics held (OpenCV's `CALIB_FIX_INTRINSIC`). Writes a
/// mocapd calibration with the left camera at the origin.
pub fn calibrate_stereo(
    left: &[PathBuf],
    right: &[PathBuf],
    pattern: (usize, usize),
    square_m: f64,
    subpix_half_window: Option<usize>,
    out: &Path,
    say: &mut dyn FnMut(&str),
) -> Result<StereoReport, CalibrateError> {
    use mocap_engine::calib::zhang::calibrate_stereo as solve;
    if left.len() != right.len() {
        return Err(CalibrateError::Input(format!(
            "{} left images but {} right images: give simultaneous pairs in the same order",
            left.len(),
            right.len()
        )));
    }
    let started = Instant::now();
    let opts = board_options(subpix_half_window);
    let lv = board_views(left, pattern, &opts, say)?;
    let rv = board_views(right, pattern, &opts, say)?;
    let (lcal, l) = solve_board(left, &lv, pattern, square_m, false, started)?;
    let (rcal, r) = solve_board(right, &rv, pattern, square_m, false, started)?;
    let st = solve(&lcal.lens(), &rcal.lens(), &lv, &rv, pattern, square_m)
        .map_err(|e| CalibrateError::Input(e.to_string()))?;
    let cameras =
        vec![board_camera("left", &lcal, Isometry3::identity()), board_camera("right", &rcal, st.right_from_left)];
    write_calibration(out, &Calibration { cameras })?;
    let rv = st.right_from_left.rotation.scaled_axis();
    let t = st.right_from_left.translation.vector;
    Ok(StereoReport {
        left: l,
        right: r,
        rms_px: st.rms_px,
        baseline_m: st.baseline_m,
        rotation_rodrigues: [rv.x, rv.y, rv.z],
        translation_m: [t.x, t.y, t.z],
        pairs_used: st.pairs_used.len(),
    })
}

/// The report of `mocap calibrate dlt`.
#[derive(Debug, Clone, Serialize)]
pub struct DltReport {
    /// RMS reprojection error, px.
    pub rms_px: f64,
    /// RMS of the linear DLT before refinement, px.
    pub linear_rms_px: f64,
    /// The lens: `fx`, `fy`, `cx`, `cy`, `dist` in the JSON.
    #[serde(flatten)]
    pub lens: LensFigures,
    /// Camera centre in the points' frame, m.
    pub centre_m: [f64; 3],
    /// Points used.
    pub points: usize,
    /// Per point (CSV order): the reprojection error, px.
    pub residuals_px: Vec<f64>,
    /// Image size written (given, or the points' extent rounded up).
    pub image_size: [u32; 2],
}

/// `mocap calibrate dlt`: one camera from known 3D points and their pixels (CSV `X,Y,Z,u,v`).
pub fn calibrate_dlt(
    points: &Path,
    size: Option<(u32, u32)>,
    name: &str,
    out: &Path,
) -> Result<DltReport, CalibrateError> {
    use mocap_engine::calib::dlt;
    let text = std::fs::read_to_string(points)
        .map_err(|e| CalibrateError::Input(format!("cannot read {}: {e}", points.display())))?;
    let pairs =
        dlt::parse_points_csv(&text).map_err(|e| CalibrateError::Input(format!("{}: {e}", points.display())))?;
    let (w, h) = size.unwrap_or_else(|| {
        let mu = pairs.iter().map(|p| p.pixel.x).fold(0.0f64, f64::max);
        let mv = pairs.iter().map(|p| p.pixel.y).fold(0.0f64, f64::max);
        ((mu + 1.0).ceil().max(1.0) as u32, (mv + 1.0).ceil().max(1.0) as u32)
    });
    let res = dlt::calibrate(&pairs, name, w, h, &dlt::DltOptions::for_point_count(pairs.len()))
        .map_err(|e| CalibrateError::Input(format!("{}: {e}", points.display())))?;
    let c = &res.camera;
    let (k, d, centre) = (c.intrinsics, c.distortion, c.center());
    write_calibration(out, &Calibration { cameras: vec![c.clone()] })?;
    Ok(DltReport {
        rms_px: res.rms_px,
        linear_rms_px: res.linear.rms_px,
        lens: LensFigures::of(&k, &d),
        centre_m: [centre.x, centre.y, centre.z],
        points: pairs.len(),
        residuals_px: res.residuals.iter().map(|r| r.norm()).collect(),
        image_size: [w, h],
    })
}

/// The report of `mocap calibrate refine`.
#[derive(Debug, Clone, Serialize)]
pub struct RefineReport {
    /// Points with 2+ views triangulated.
    pub points_triangulated: usize,
    /// Observations of those points.
    pub observations: usize,
    /// Median reprojection error before (robust triangulation with the starting calibration), px.
    pub median_px_before: f64,
    /// RMS before, px: over every observation, so dominated by gross outliers (on aniposelib's set,
    /// points that project through the distortion polynomial far outside the image); see the
    /// percentiles and `used_rms_px_after`.
    pub rms_px_before: f64,
    /// 90th percentile before, px.
    pub p90_px_before: f64,
    /// Median after (every point re-triangulated with the refined cameras), px.
    pub median_px_after: f64,
    /// RMS after, px.
    pub rms_px_after: f64,
    /// 90th percentile after, px.
    pub p90_px_after: f64,
    /// Observations the final pass kept (below its outlier threshold).
    pub used_observations: usize,
    /// RMS of the observations the final pass kept, after adjustment, px.
    pub used_rms_px_after: f64,
    /// Median of the observations the final pass kept, after adjustment, px.
    pub used_median_px_after: f64,
    /// Iterations.
    pub iterations: usize,
    /// Wall time, s.
    pub elapsed_s: f64,
}

/// `mocap calibrate refine`: bundle-adjust a calibration (any format) on 2D observations of unlabelled
/// points (aniposelib's `.npz` of `p2d`, shape cameras x points x 2, NaN = unseen).
pub fn refine_calibration(
    calibration: &Path,
    points: &Path,
    out: &Path,
    say: &mut dyn FnMut(&str),
) -> Result<RefineReport, CalibrateError> {
    use mocap_engine::calib::{anipose, bundle};
    let started = Instant::now();
    let cal = read_calibration(calibration, None)?;
    let bytes =
        std::fs::read(points).map_err(|e| CalibrateError::Input(format!("cannot read {}: {e}", points.display())))?;
    let obs =
        anipose::read_points_npz(&bytes).map_err(|e| CalibrateError::Input(format!("{}: {e}", points.display())))?;
    say(&format!("{} cameras, {} points, {} observations", obs.n_cams, obs.n_points, obs.count_seen()));
    let mut last_pass = usize::MAX;
    let mut progress = |p: &BundleProgress| {
        if p.pass != last_pass {
            say(&format!(
                "bundle adjustment pass {}/{} (outliers above {:.1} px dropped): median {:.2} px over {} observations",
                p.pass + 1,
                p.passes,
                p.threshold_px,
                p.median_error_px,
                p.observations_used
            ));
            last_pass = p.pass;
        }
    };
    let res = bundle::refine_from_observations(&cal.cameras, &obs, &bundle::RefineOptions::default(), &mut progress)
        .map_err(|e| CalibrateError::Input(e.to_string()))?;
    write_calibration(out, &Calibration { cameras: res.bundle.cameras.clone() })?;
    Ok(RefineReport {
        points_triangulated: res.points_triangulated,
        observations: res.before.count,
        median_px_before: res.before.median_px,
        rms_px_before: res.before.rms_px,
        p90_px_before: res.before.p90_px,
        median_px_after: res.after.median_px,
        rms_px_after: res.after.rms_px,
        p90_px_after: res.after.p90_px,
        used_observations: res.bundle.after_used.count,
        used_rms_px_after: res.bundle.after_used.rms_px,
        used_median_px_after: res.bundle.after_used.median_px,
        iterations: res.bundle.iterations,
        elapsed_s: started.elapsed().as_secs_f64(),
    })
}
