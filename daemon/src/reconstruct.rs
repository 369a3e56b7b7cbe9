//! `mocap reconstruct TAKE_DIR [--calibration FILE] --out DIR`: re-run the live pipeline offline on a
//! take's raw samples, with the take's own settings (its `take.json` keeps the configuration in force)
//! and its own calibration or another one.
//!
//! The raw samples are replayed in file order through the same acquisition core (frame assembly by
//! genlock tick, or by timestamps for free-running cameras) and the same [`LivePipeline`]
//! (correspondence, triangulation, tracking, marker rigid bodies) that `mocapd run` uses, built by
//! the same functions ([`processing`]). Time is the samples' own: after each sample the core is told
//! that the clock reads that sample's host stamp, so an incomplete frame set is given up exactly when
//! its assembly window has passed in stage time. Nothing depends on the wall clock, the machine or
//! thread timing, so the same take and settings give the same bytes (the test checks it).
//!
//! The output is a take folder of its own (`raw.mcap`, `calibration.toml`, `take.json`), readable by
//! every tool that reads takes (`mocap export`, `mocap solve`, `mocap view`): the raw samples are
//! copied unchanged, the frames are the new reconstruction, `calibration.toml` is the calibration
//! used, and `take.json` is the source's with its totals and a `reconstructed_from` note. Cameras in
//! the take that the calibration lacks are left out of the reconstruction and listed; cameras the new
//! calibration adds (a hardware camera recorded before the stage was calibrated) take part.

use std::path::{Path, PathBuf};

use mocap_drivers::{DeviceClass, DeviceIndex, HostTime};
use mocap_engine::camera::calibration::Calibration;
use serde::Serialize;

use crate::config::Config;
use crate::core::{AcquisitionCore, CoreSettings, Event};
use crate::pipeline::LivePipeline;
use crate::take::{TakeContents, TakeError, TakeWriter};

/// Errors of `mocap reconstruct`.
#[derive(Debug, thiserror::Error)]
pub enum ReconstructError {
    /// The source take could not be read.
    #[error("{0}")]
    Take(#[from] TakeError),
    /// The output folder is not usable.
    #[error("--out {path}: {detail}")]
    Output {
        /// The folder.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// The calibration file could not be read.
    #[error("--calibration: {0}")]
    Calibration(String),
    /// The take's configuration does not parse or the pipeline cannot be built from it.
    #[error("the take's configuration: {0}")]
    Config(String),
    /// No camera of the take is in the calibration.
    #[error("none of the take's cameras ({cameras}) is in the calibration (its cameras: {calibrated}); give the calibration of this stage with --calibration")]
    NoCameras {
        /// The take's cameras.
        cameras: String,
        /// The calibration's cameras.
        calibrated: String,
    },
}

/// What `mocap reconstruct` did (`--json` prints this).
#[derive(Debug, Clone, Serialize)]
pub struct ReconstructSummary {
    /// The source take.
    pub take: PathBuf,
    /// The output take folder.
    pub out: PathBuf,
    /// Raw samples replayed (and copied).
    pub samples: u64,
    /// Frames reconstructed now.
    pub frames: u64,
    /// Frames the source take held.
    pub frames_before: u64,
    /// 3D points over all new frames.
    pub points: u64,
    /// Mean 3D points per new frame.
    pub points_per_frame: f64,
    /// Mean 3D points per frame in the source take.
    pub points_per_frame_before: f64,
    /// Cameras reconstructed, in slot order.
    pub cameras: Vec<String>,
    /// Cameras of the take that the calibration lacks (recorded, not reconstructed).
    pub uncalibrated: Vec<String>,
    /// Where the calibration came from (`take` or the file given).
    pub calibration: String,
    /// Frame sets given up with cameras missing, and with views out of sync.
    pub incomplete_sets: u64,
    /// Frame sets with views out of sync.
    pub out_of_sync_sets: u64,
    /// Why the source take was read only in part, if it was.
    pub truncated: Option<String>,
}

/// The acquisition core and the live pipeline of a run, built from its configuration: the one
/// place `mocapd run` and `mocap reconstruct` get them from, so both process samples alike.
///
/// `cameras` are the camera devices in slot order (the calibration's cameras, same order), `rate_hz`
/// the stage rate, `start` stage time 0 on the host clock, and `bodies` the marker rigid bodies
/// ([`crate::pipeline::load_rigid_bodies`] of `cfg.rigid_body`). Returns the core, the pipeline and
/// the rigid-body definitions' warnings (for the log).
pub fn processing(
    cfg: &Config,
    calibration: &Calibration,
    cameras: &[DeviceIndex],
    rate_hz: f64,
    start: HostTime,
    bodies: Vec<mocap_engine::track::rigid::RigidBodyDef>,
) -> Result<(AcquisitionCore, LivePipeline, Vec<String>), String> {
    let settings = CoreSettings {
        assembly_window_ns: (cfg.acquisition.assembly_window_ms * 1e6) as i64,
        sync_tolerance_ns: (cfg.acquisition.sync_tolerance_ms * 1e6) as i64,
    };
    let mut core = AcquisitionCore::new(cameras, settings);
    if matches!(cfg.stage.sync, crate::config::SyncMode::Timestamps | crate::config::SyncMode::Estimate) {
        let estimate = (cfg.stage.sync == crate::config::SyncMode::Estimate).then(|| crate::freerun::EstimateSetup {
            config: cfg.acquisition.estimate,
            cameras: calibration.cameras.clone(),
        });
        core = core.with_free_running(crate::freerun::FreeRunSettings {
            rate_hz,
            origin: start,
            wait_ns: (cfg.acquisition.assembly_window_ms * 1e6) as i64,
            rate_band_pct: cfg.acquisition.rate_band_pct,
            resample: cfg.acquisition.resample,
            estimate,
        });
    }
    let mut pipeline = LivePipeline::new(calibration, cfg.reconstruction, cfg.tracking, rate_hz);
    let mut warnings = Vec::new();
    if !bodies.is_empty() {
        let solver = mocap_engine::track::rigid::RigidBodySolver::new(bodies, cfg.rigid_tracking, rate_hz)
            .map_err(|e| e.to_string())?;
        warnings = solver.warnings().iter().map(|w| w.to_string()).collect();
        pipeline.set_rigid_bodies(Some(solver));
    }
    pipeline.set_active_markers(crate::active_markers::ActiveLabeller::from_config(cfg)?);
    Ok((core, pipeline, warnings))
}

/// Re-run the pipeline on the take in `take_dir` and write the result to the take folder `out`
/// (created; it must not exist or be empty). `calibration`: another calibration file (any format
/// `mocap calibrate` reads); default the take's own. `progress(done, total)` is called as samples are
/// replayed.
pub fn reconstruct(
    take_dir: &Path,
    calibration: Option<&Path>,
    out: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ReconstructSummary, ReconstructError> {
    let contents = TakeContents::read(take_dir)?;
    prepare_output(take_dir, out)?;
    let meta = &contents.meta;
    let cfg = Config::parse(&meta.config_toml, &format!("{}/take.json config_toml", take_dir.display()))
        .map_err(|e| ReconstructError::Config(e.to_string()))?;
    let (stage_cal, calibration_source) = match calibration {
        Some(path) => (
            crate::calibrate::read_calibration(path, None).map_err(|e| ReconstructError::Calibration(e.to_string()))?,
            path.display().to_string(),
        ),
        None => (contents.calibration.clone(), "take".to_string()),
    };

    // Camera slots: the take's cameras in device order, each that the calibration has.
    let mut devices = Vec::new();
    let mut models = Vec::new();
    let (mut cameras, mut uncalibrated) = (Vec::new(), Vec::new());
    for d in meta.devices.iter().filter(|d| d.info.class == DeviceClass::Camera) {
        match stage_cal.cameras.iter().find(|c| c.name == d.info.name) {
            Some(model) => {
                devices.push(DeviceIndex(d.index));
                models.push(model.clone());
                cameras.push(d.info.name.clone());
            }
            None => uncalibrated.push(d.info.name.clone()),
        }
    }
    if devices.is_empty() {
        let names = |v: Vec<String>| if v.is_empty() { "none".to_string() } else { v.join(", ") };
        return Err(ReconstructError::NoCameras {
            cameras: names(uncalibrated),
            calibrated: names(stage_cal.cameras.iter().map(|c| c.name.clone()).collect()),
        });
    }
    let slot_cal = Calibration { cameras: models };
    let rate = meta.frame_rate_hz;
    let bodies = crate::pipeline::load_rigid_bodies(&cfg.rigid_body).map_err(ReconstructError::Config)?;
    let (mut core, mut pipeline, _warnings) =
        processing(&cfg, &slot_cal, &devices, rate, HostTime(meta.start_monotonic_ns), bodies)
            .map_err(ReconstructError::Config)?;

    let mut out_meta = meta.clone();
    out_meta.software = format!("mocapd {}", env!("CARGO_PKG_VERSION"));
    out_meta.camera_slots = cameras.clone();
    out_meta.reconstructed_from = Some(crate::take::ReconstructedFrom {
        take: take_dir.display().to_string(),
        calibration: calibration_source.clone(),
    });
    let out_err = |e: TakeError| ReconstructError::Output { path: out.to_path_buf(), detail: e.to_string() };
    let mut writer = TakeWriter::create(out, out_meta, &slot_cal).map_err(out_err)?;

    let total = contents.samples.len();
    let (mut frames, mut points, mut incomplete, mut out_of_sync) = (0u64, 0u64, 0u64, 0u64);
    let mut events = Vec::new();
    let mut last_time = HostTime(meta.start_monotonic_ns);
    let mut emit = |events: &mut Vec<Event>,
                    writer: &mut TakeWriter,
                    pipeline: &mut LivePipeline|
     -> Result<(), ReconstructError> {
        for ev in events.drain(..) {
            if let Event::FrameSet(set) = ev {
                incomplete += u64::from(set.missing > 0);
                out_of_sync += u64::from(set.out_of_sync > 0);
                let frame = pipeline.process(&set);
                frames += 1;
                points += frame.points.len() as u64;
                writer.write_frame(&frame).map_err(out_err)?;
            }
        }
        Ok(())
    };
    for (k, s) in contents.samples.iter().enumerate() {
        writer.write_sample(s).map_err(out_err)?;
        core.on_sample(s, &mut events);
        last_time = last_time.max(s.host_time);
        core.on_time(last_time, &mut events);
        emit(&mut events, &mut writer, &mut pipeline)?;
        if k % 4096 == 0 {
            progress(k, total);
        }
    }
    core.flush(&mut events);
    emit(&mut events, &mut writer, &mut pipeline)?;
    progress(total, total);
    let end = meta.totals.as_ref().map_or(last_time, |t| HostTime(t.end_monotonic_ns));
    writer.finish(end).map_err(out_err)?;

    let frames_before = contents.frames.len() as u64;
    let points_before: usize = contents.frames.iter().map(|f| f.points.len()).sum();
    let per = |p: u64, f: u64| if f == 0 { 0.0 } else { p as f64 / f as f64 };
    Ok(ReconstructSummary {
        take: take_dir.to_path_buf(),
        out: out.to_path_buf(),
        samples: total as u64,
        frames,
        frames_before,
        points,
        points_per_frame: per(points, frames),
        points_per_frame_before: per(points_before as u64, frames_before),
        cameras,
        uncalibrated,
        calibration: calibration_source,
        incomplete_sets: incomplete,
        out_of_sync_sets: out_of_sync,
        truncated: contents.truncated.clone(),
    })
}

/// Create `out` (or accept an empty existing folder); refuse the source take itself, a folder inside
/// it, and a folder with files in it (nothing is overwritten).
fn prepare_output(take_dir: &Path, out: &Path) -> Result<(), ReconstructError> {
    let bad = |detail: String| ReconstructError::Output { path: out.to_path_buf(), detail };
    if let (Ok(src), Ok(dst)) = (take_dir.canonicalize(), out.canonicalize()) {
        if dst.starts_with(&src) {
            return Err(bad("is the source take (or inside it): give a new folder".into()));
        }
    }
    match std::fs::read_dir(out) {
        Ok(mut entries) => {
            if entries.next().is_some() {
                return Err(bad("exists and is not empty: give a new folder (nothing is overwritten)".into()));
            }
            Ok(())
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(out).map_err(|e| bad(format!("cannot create it: {e}")))
        }
        Err(e) => Err(bad(format!("cannot read it: {e}"))),
    }
}
