//! `mocap export`: a take's reconstructed frames as C3D (Intel, float, millimetres) and CSV.
//!
//! Points are labelled by track (`T0001` = track 1); every genlock tick from the first to the last
//! reconstructed frame is a C3D frame, with the points not seen in it marked invalid. The residual is
//! the RMS distance of the point from its camera rays in mm; the camera mask has bit c set when camera
//! slot c (calibration order) contributed, for the first 7 cameras (C3D stores 7 bits).

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use mocap_engine::formats::c3d::{write_c3d, C3dFile, PointSample, Processor};
use mocap_engine::formats::csv::{write_trajectories_csv, TrajectoryRow};

use crate::take::{TakeContents, TakeError};

/// Errors of `mocap export`.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The take could not be read.
    #[error("{0}")]
    Take(#[from] TakeError),
    /// The take holds no reconstructed frames.
    #[error("take {0} holds no reconstructed frames (was it recorded with mocapd run --record?)")]
    Empty(String),
    /// Writing an output failed.
    #[error("cannot write {path}: {detail}")]
    Write {
        /// The output.
        path: String,
        /// Why.
        detail: String,
    },
}

/// What an export wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportSummary {
    /// Frames written.
    pub frames: usize,
    /// Points (tracks) written.
    pub points: usize,
    /// Frame rate, Hz.
    pub rate_hz: f64,
    /// Whether the take had been cut short (read up to its last whole chunk).
    pub truncated: Option<String>,
}

/// Build the C3D content of a take.
pub fn take_to_c3d(take: &TakeContents) -> Result<C3dFile, ExportError> {
    let mut frames: Vec<&crate::take::Frame3D> = take.frames.iter().collect();
    frames.sort_by_key(|f| f.tick);
    let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
        return Err(ExportError::Empty(take.meta.take.clone()));
    };
    let (t0, t1) = (first.tick, last.tick);
    let tracks: BTreeMap<u32, usize> = {
        let mut ids: Vec<u32> = frames.iter().flat_map(|f| f.points.iter().map(|p| p.track)).collect();
        ids.sort_unstable();
        ids.dedup();
        ids.into_iter().enumerate().map(|(i, t)| (t, i)).collect()
    };
    let n = tracks.len();
    let mut data = vec![vec![None; n]; (t1 - t0 + 1) as usize];
    for f in &frames {
        let row = &mut data[(f.tick - t0) as usize];
        for p in &f.points {
            if let Some(&col) = tracks.get(&p.track) {
                row[col] = Some(PointSample {
                    xyz: [
                        (p.position_m[0] * 1e3) as f32,
                        (p.position_m[1] * 1e3) as f32,
                        (p.position_m[2] * 1e3) as f32,
                    ],
                    residual: (p.residual_m * 1e3) as f32,
                    camera_mask: (p.camera_mask & 0x7f) as u8,
                });
            }
        }
    }
    Ok(C3dFile {
        point_labels: tracks.keys().map(|t| format!("T{t:04}")).collect(),
        point_descriptions: tracks.keys().map(|t| format!("mocapd track {t}")).collect(),
        point_rate_hz: take.meta.frame_rate_hz as f32,
        point_units: "mm".into(),
        first_frame: (t0 + 1).min(u64::from(u32::MAX)) as u32,
        frames: data,
        analog_labels: Vec::new(),
        analog_rate_hz: 0.0,
        analog: Vec::new(),
        processor: Processor::Intel,
        software: format!("mocapd {}", env!("CARGO_PKG_VERSION")),
        events: Vec::new(),
        header_events: Vec::new(),
        notes: Vec::new(),
        groups: Vec::new(),
    })
}

/// Export a take folder to C3D and optionally CSV.
pub fn export(take_dir: &Path, c3d: &Path, csv: Option<&Path>) -> Result<ExportSummary, ExportError> {
    let take = TakeContents::read(take_dir)?;
    let file = take_to_c3d(&take)?;
    write_atomic(c3d, |w| write_c3d(w, &file).map_err(|e| e.to_string()))?;
    if let Some(csv) = csv {
        let rate = take.meta.frame_rate_hz;
        let rows = take.frames.iter().flat_map(|f| {
            f.points.iter().map(move |p| TrajectoryRow {
                frame: f.tick,
                time_s: f.tick as f64 / rate,
                track: p.track,
                label: format!("T{:04}", p.track),
                xyz_m: p.position_m,
                residual_px: p.residual_px,
                camera_mask: p.camera_mask as u32,
                cameras: p.cameras,
            })
        });
        write_atomic(csv, |w| write_trajectories_csv(w, rows).map_err(|e| e.to_string()))?;
    }
    Ok(ExportSummary {
        frames: file.frames.len(),
        points: file.point_labels.len(),
        rate_hz: take.meta.frame_rate_hz,
        truncated: take.truncated,
    })
}

/// Write to a temporary file beside `path`, then rename: a failed export never leaves half a file.
fn write_atomic(path: &Path, f: impl FnOnce(&mut dyn Write) -> Result<(), String>) -> Result<(), ExportError> {
    let err = |detail: String| ExportError::Write { path: path.display().to_string(), detail };
    let tmp = path.with_extension("partial");
    let file = std::fs::File::create(&tmp).map_err(|e| err(e.to_string()))?;
    let mut w = std::io::BufWriter::new(file);
    let r = f(&mut w).and_then(|()| w.flush().map_err(|e| e.to_string()));
    if let Err(e) = r {
        let _ = std::fs::remove_file(&tmp);
        return Err(err(e));
    }
    std::fs::rename(&tmp, path).map_err(|e| err(e.to_string()))
}
