//! `mocap export`: a take's reconstructed frames as C3D (Intel, float, millimetres) and CSV.
//!
//! Points are named by their active marker where the take decoded one (`[active-markers]`), else by
//! track (`T0001` = track 1): see [`Trajectories`]. Every genlock tick from the first to the last
//! reconstructed frame is a C3D frame, with the points not seen in it marked invalid. The residual is
//! the RMS distance of the point from its camera rays in mm; the camera mask has bit c set when camera
//! slot c (calibration order) contributed, for the first 7 cameras (C3D stores 7 bits).

use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::path::Path;

use mocap_engine::formats::c3d::{write_c3d, C3dFile, PointSample, Processor};
use mocap_engine::formats::csv::{write_trajectories_csv, TrajectoryRow};

use crate::take::{Frame3D, TakeContents, TakeError};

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
    let mut frames: Vec<&Frame3D> = take.frames.iter().collect();
    frames.sort_by_key(|f| f.tick);
    let (Some(first), Some(last)) = (frames.first(), frames.last()) else {
        return Err(ExportError::Empty(take.meta.take.clone()));
    };
    let (t0, t1) = (first.tick, last.tick);
    let columns = Trajectories::of(&frames);
    let n = columns.names.len();
    let mut data = vec![vec![None; n]; (t1 - t0 + 1) as usize];
    for f in &frames {
        let row = &mut data[(f.tick - t0) as usize];
        for (p, col) in f.points.iter().zip(columns.of_points(f)) {
            row[col] = Some(PointSample {
                xyz: [(p.position_m[0] * 1e3) as f32, (p.position_m[1] * 1e3) as f32, (p.position_m[2] * 1e3) as f32],
                residual: (p.residual_m * 1e3) as f32,
                camera_mask: (p.camera_mask & 0x7f) as u8,
            });
        }
    }
    Ok(C3dFile {
        point_labels: columns.names.clone(),
        point_descriptions: columns.descriptions.clone(),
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

/// The trajectories of a take: one per active-marker label (`Frame3D::labels`), named by the marker,
/// in code-id order, holding whichever track carries the label in each frame; then one per track,
/// `T0001` for track 1, for the frames in which its point carries no label (every point of a take
/// without active markers). The columns of `mocap export`'s C3D and the labels of `mocap inspect`.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectories {
    /// Column names.
    pub names: Vec<String>,
    /// Column descriptions (`active marker id 7`, `mocapd track 12`).
    pub descriptions: Vec<String>,
    by_label: HashMap<String, usize>,
    by_track: HashMap<u32, usize>,
}

impl Trajectories {
    /// The trajectories of `frames`.
    pub fn of(frames: &[&Frame3D]) -> Self {
        let mut labelled: Vec<(u32, &str)> =
            frames.iter().flat_map(|f| f.labels.iter().map(|l| (l.id, l.name.as_str()))).collect();
        labelled.sort_unstable();
        labelled.dedup();
        let mut tracks: Vec<u32> = frames
            .iter()
            .flat_map(|f| {
                let carried: HashSet<u32> = f.labels.iter().map(|l| l.track).collect();
                f.points.iter().map(|p| p.track).filter(move |t| !carried.contains(t))
            })
            .collect();
        tracks.sort_unstable();
        tracks.dedup();
        let mut t = Trajectories {
            names: Vec::new(),
            descriptions: Vec::new(),
            by_label: HashMap::new(),
            by_track: HashMap::new(),
        };
        for (id, name) in labelled {
            if !t.by_label.contains_key(name) {
                t.by_label.insert(name.to_string(), t.names.len());
                t.names.push(name.to_string());
                t.descriptions.push(format!("active marker id {id}"));
            }
        }
        for track in tracks {
            t.by_track.insert(track, t.names.len());
            t.names.push(format!("T{track:04}"));
            t.descriptions.push(format!("mocapd track {track}"));
        }
        t
    }

    /// The column of each point of `f` (a frame of those this was built from).
    pub fn of_points(&self, f: &Frame3D) -> Vec<usize> {
        let label: HashMap<u32, &str> = f.labels.iter().map(|l| (l.track, l.name.as_str())).collect();
        f.points
            .iter()
            .map(|p| match label.get(&p.track).and_then(|n| self.by_label.get(*n)) {
                Some(&col) => col,
                None => self.by_track.get(&p.track).copied().unwrap_or(0),
            })
            .collect()
    }
}

/// The trajectories of every frame of `take`.
pub fn columns_of(take: &TakeContents) -> Trajectories {
    Trajectories::of(&take.frames.iter().collect::<Vec<_>>())
}

/// Export a take folder to C3D and optionally CSV.
pub fn export(take_dir: &Path, c3d: &Path, csv: Option<&Path>) -> Result<ExportSummary, ExportError> {
    let take = TakeContents::read(take_dir)?;
    let file = take_to_c3d(&take)?;
    write_atomic(c3d, |w| write_c3d(w, &file).map_err(|e| e.to_string()))?;
    if let Some(csv) = csv {
        let rate = take.meta.frame_rate_hz;
        let columns = &columns_of(&take);
        let rows = take.frames.iter().flat_map(|f| {
            f.points.iter().zip(columns.of_points(f)).map(move |(p, col)| TrajectoryRow {
                frame: f.tick,
                time_s: f.tick as f64 / rate,
                track: p.track,
                label: columns.names[col].clone(),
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::take::{TrackLabel, TrackedPoint};
    use mocap_drivers::time::HostTime;

    fn frame(tick: u64, tracks: &[u32], labels: &[(u32, u32, &str)]) -> Frame3D {
        Frame3D {
            tick,
            host_time: HostTime(0),
            points: tracks
                .iter()
                .map(|&track| TrackedPoint {
                    track,
                    position_m: [f64::from(track), 0.0, 0.0],
                    residual_px: 0.1,
                    residual_m: 1e-4,
                    camera_mask: 3,
                    cameras: 2,
                })
                .collect(),
            cameras_missing: 0,
            out_of_sync: 0,
            rigid_bodies: Vec::new(),
            labels: labels.iter().map(|&(track, id, name)| TrackLabel { track, id, name: name.to_string() }).collect(),
        }
    }

    /// A label is one trajectory whichever track carries it (here track 4, then track 9 after a
    /// re-decode); a track's unlabelled frames are its own trajectory; labels come in code-id order.
    #[test]
    fn labels_are_trajectories_and_tracks_fill_the_rest() {
        let frames = [
            frame(0, &[4, 5], &[(4, 7, "LWRA")]),
            frame(1, &[4, 5], &[(5, 2, "RWRA")]),
            frame(2, &[9, 5], &[(9, 7, "LWRA"), (5, 2, "RWRA")]),
        ];
        let refs: Vec<&Frame3D> = frames.iter().collect();
        let t = Trajectories::of(&refs);
        assert_eq!(t.names, ["RWRA", "LWRA", "T0004", "T0005"]);
        assert_eq!(t.descriptions[0], "active marker id 2");
        assert_eq!(t.of_points(&frames[0]), [1, 3]);
        assert_eq!(t.of_points(&frames[1]), [2, 0]);
        assert_eq!(t.of_points(&frames[2]), [1, 0]);
        // Without labels: one trajectory per track, as before.
        let plain = [frame(0, &[3, 1], &[])];
        let t = Trajectories::of(&plain.iter().collect::<Vec<_>>());
        assert_eq!(t.names, ["T0001", "T0003"]);
        assert_eq!(t.of_points(&plain[0]), [1, 0]);
    }
}
