//! The live pipeline: a frame set in, tracked 3D points and solved rigid bodies out (correspondence +
//! triangulation + tracking + marker rigid bodies in the engine). Deterministic: the same frame sets
//! and settings give the same frames, so a take's raw samples can be reconstructed again offline.
//!
//! # Marker rigid bodies (`[[rigid-body]]`)
//!
//! Each `[[rigid-body]]` table of the configuration ([`RigidBodyConfig`]) names a body and gives its
//! markers in the body frame (`markers`, metres), or a capture to learn them from (`markers-from`: a
//! C3D file, its points chosen by `labels`, or a take folder, whose steady tracks are the body's
//! markers; [`mocap_engine::track::rigid::learn_body`]). The bodies are solved after tracking on every
//! frame ([`mocap_engine::track::rigid::RigidBodySolver`], tuned by `[rigid-tracking]`) and carried in
//! [`Frame3D::rigid_bodies`] to the take and the live streams.

use std::path::{Path, PathBuf};

use mocap_engine::camera::calibration::Calibration;
use mocap_engine::formats::c3d::read_c3d;
use mocap_engine::reconstruct::{ReconstructionParams, Reconstructor};
use mocap_engine::track::rigid::{learn_body, RigidBodyDef, RigidBodySolver, RigidParams, RigidStats};
use mocap_engine::track::{Tracker, TrackerParams};
use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::core::FrameSet;
use crate::take::{Frame3D, RigidBodyRecord, TakeContents, TrackedPoint};

/// `[[rigid-body]]`: one marker rigid body.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct RigidBodyConfig {
    /// Name (unique; streamed in the model definitions: NatNet, QTM, VRPN device name).
    pub name: String,
    /// Streamed id (unique, at least 1). Absent: numbered after the electromagnetic trackers and the
    /// bodies with ids, in file order.
    #[serde(default)]
    pub id: Option<u32>,
    /// Marker positions in the body frame, m (3 to 24 markers, not collinear; every inter-marker
    /// distance unique to 5 mm, or a warning at start).
    #[serde(default)]
    pub markers: Vec<[f64; 3]>,
    /// Learn the markers from a capture instead: a C3D file (with `labels`: those points; without:
    /// every point) or a take folder (every track seen in at least 90 % of its frames). The body frame
    /// is then centred on the markers with the world's axes in the capture's first complete frame. A
    /// relative path is taken from the configuration file's folder.
    #[serde(default)]
    pub markers_from: Option<PathBuf>,
    /// Point labels to take from the `markers-from` C3D file, in marker order.
    #[serde(default)]
    pub labels: Vec<String>,
}

/// Largest RMS motion of a learned marker relative to the others before a warning, m.
const LEARN_TOLERANCE_M: f64 = 0.002;

/// Check the `[[rigid-body]]` tables and `[rigid-tracking]` (without reading any `markers-from` file).
pub fn check_rigid_bodies(bodies: &[RigidBodyConfig], params: &RigidParams) -> Result<(), String> {
    params.validate().map_err(|e| format!("[rigid-tracking] {e}"))?;
    for (i, b) in bodies.iter().enumerate() {
        let what = format!("[[rigid-body]] {:?}", b.name);
        if b.name.trim().is_empty() {
            return Err(format!("[[rigid-body]] number {}: name is empty", i + 1));
        }
        if bodies[..i].iter().any(|o| o.name == b.name) {
            return Err(format!("{what}: the name is used twice"));
        }
        if let Some(id) = b.id {
            if id == 0 {
                return Err(format!("{what}: id must be at least 1"));
            }
            if bodies[..i].iter().any(|o| o.id == Some(id)) {
                return Err(format!("{what}: id {id} is used twice"));
            }
        }
        match (b.markers.is_empty(), &b.markers_from) {
            (true, None) => return Err(format!("{what}: give markers = [[x, y, z], ...] or markers-from = FILE")),
            (false, Some(_)) => return Err(format!("{what}: give markers or markers-from, not both")),
            (false, None) => {
                if !b.labels.is_empty() {
                    return Err(format!("{what}: labels only go with markers-from"));
                }
                inline_def(b).validate().map_err(|e| format!("{what}: {e}"))?;
            }
            (true, Some(_)) => {}
        }
    }
    Ok(())
}

fn inline_def(b: &RigidBodyConfig) -> RigidBodyDef {
    RigidBodyDef { name: b.name.clone(), markers_m: b.markers.iter().map(|m| Point3::new(m[0], m[1], m[2])).collect() }
}

/// Frames of a capture for [`learn_body`]: `frames[f][k]`, world metres.
fn capture_frames(b: &RigidBodyConfig, path: &Path) -> Result<Vec<Vec<Option<Point3<f64>>>>, String> {
    if path.is_dir() {
        if !b.labels.is_empty() {
            return Err("labels only go with a C3D file (a take's points are unlabelled)".into());
        }
        let take = TakeContents::read(path).map_err(|e| e.to_string())?;
        let n = take.frames.len();
        let mut seen: std::collections::BTreeMap<u32, usize> = std::collections::BTreeMap::new();
        for f in &take.frames {
            for p in &f.points {
                *seen.entry(p.track).or_default() += 1;
            }
        }
        let steady: Vec<u32> = seen.iter().filter(|(_, &c)| c * 10 >= n * 9).map(|(&t, _)| t).collect();
        if steady.len() < 3 {
            return Err(format!(
                "{} has {} track(s) seen in 90 % of its frames, 3 or more needed: record the body alone in the volume",
                path.display(),
                steady.len()
            ));
        }
        Ok(take
            .frames
            .iter()
            .map(|f| {
                steady
                    .iter()
                    .map(|t| f.points.iter().find(|p| p.track == *t).map(|p| Point3::from(p.position_m)))
                    .collect()
            })
            .collect())
    } else {
        let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        let c3d = read_c3d(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        let scale = c3d
            .metres_per_unit()
            .ok_or_else(|| format!("{}: unknown POINT:UNITS {:?}", path.display(), c3d.point_units))?;
        let columns: Vec<usize> = if b.labels.is_empty() {
            (0..c3d.point_labels.len()).collect()
        } else {
            b.labels
                .iter()
                .map(|l| {
                    c3d.point_labels.iter().position(|x| x.trim() == l.trim()).ok_or_else(|| {
                        format!(
                            "{} has no point labelled {l:?} (it has {})",
                            path.display(),
                            c3d.point_labels.join(", ")
                        )
                    })
                })
                .collect::<Result<_, _>>()?
        };
        Ok(c3d
            .frames
            .iter()
            .map(|f| {
                columns
                    .iter()
                    .map(|&c| {
                        f.get(c)
                            .copied()
                            .flatten()
                            .map(|s| Point3::new(f64::from(s.xyz[0]), f64::from(s.xyz[1]), f64::from(s.xyz[2])) * scale)
                    })
                    .collect()
            })
            .collect())
    }
}

/// The body definitions of the `[[rigid-body]]` tables, learning those with `markers-from` from their
/// files. Warnings (ambiguous distances, symmetric bodies, markers that moved while learned) are logged.
pub fn load_rigid_bodies(bodies: &[RigidBodyConfig]) -> Result<Vec<RigidBodyDef>, String> {
    let mut defs = Vec::with_capacity(bodies.len());
    for b in bodies {
        let what = format!("[[rigid-body]] {:?}", b.name);
        let def = match &b.markers_from {
            None => inline_def(b),
            Some(path) => {
                let frames = capture_frames(b, path).map_err(|e| format!("{what}: markers-from: {e}"))?;
                let (def, warnings) =
                    learn_body(&b.name, &frames, LEARN_TOLERANCE_M).map_err(|e| format!("{what}: {e}"))?;
                for w in warnings {
                    tracing::warn!("{w}");
                }
                let m: Vec<String> =
                    def.markers_m.iter().map(|p| format!("[{:.4}, {:.4}, {:.4}]", p.x, p.y, p.z)).collect();
                tracing::info!(body = %b.name, from = %path.display(), "rigid body learned: markers = [{}]", m.join(", "));
                def
            }
        };
        defs.push(def);
    }
    Ok(defs)
}

/// Reconstruction and tracking state of one run.
pub struct LivePipeline {
    recon: Reconstructor,
    tracker: Tracker,
    rigid: Option<RigidBodySolver>,
    points2d: Vec<Vec<Point2<f64>>>,
    /// The tracks' predictions for this frame ([`Reconstructor::reconstruct_seeded`]).
    seeds: Vec<Point3<f64>>,
    /// Labels from active markers' codes (`[active-markers]`), when on.
    active: Option<crate::active_markers::ActiveLabeller>,
}

impl LivePipeline {
    /// A pipeline over the cameras of `calibration` (slot order), at `frame_rate_hz`.
    pub fn new(
        calibration: &Calibration,
        recon: ReconstructionParams,
        tracking: TrackerParams,
        frame_rate_hz: f64,
    ) -> Self {
        let n = calibration.cameras.len();
        LivePipeline {
            recon: Reconstructor::new(calibration.cameras.clone(), recon),
            tracker: Tracker::new(tracking, frame_rate_hz),
            rigid: None,
            points2d: vec![Vec::new(); n],
            seeds: Vec::new(),
            active: None,
        }
    }

    /// Solve these marker rigid bodies after tracking, from the next frame on (`None`: none).
    pub fn set_rigid_bodies(&mut self, solver: Option<RigidBodySolver>) {
        self.rigid = solver.filter(|s| !s.bodies().is_empty());
    }

    /// Label tracks from active markers' codes, from the next frame on (`None`: no active markers).
    pub fn set_active_markers(&mut self, labeller: Option<crate::active_markers::ActiveLabeller>) {
        self.active = labeller;
    }

    /// The active-marker decoder's counts, when on.
    pub fn active_stats(&self) -> Option<mocap_engine::track::active::DecoderStats> {
        self.active.as_ref().map(crate::active_markers::ActiveLabeller::stats)
    }

    /// The rigid-body solver's counts, when bodies are solved.
    pub fn rigid_stats(&self) -> Option<RigidStats> {
        self.rigid.as_ref().map(RigidBodySolver::stats)
    }

    /// Reconstruct with another calibration (cameras added or re-calibrated), keeping the tracks.
    pub fn set_calibration(&mut self, calibration: &Calibration, recon: ReconstructionParams) {
        self.recon = Reconstructor::new(calibration.cameras.clone(), recon);
        self.points2d = vec![Vec::new(); calibration.cameras.len()];
    }

    /// Reconstruct and track one frame set, and solve the rigid bodies in it.
    pub fn process(&mut self, set: &FrameSet) -> Frame3D {
        for (slot, pts) in self.points2d.iter_mut().enumerate() {
            pts.clear();
            if let Some(Some(view)) = set.views.get(slot) {
                pts.extend(view.frame.centroids.iter().map(|c| Point2::new(c.x, c.y)));
            }
        }
        self.seeds.clear();
        if self.recon.params().seed_from_tracks {
            self.tracker.live_predictions(set.tick, &mut self.seeds);
        }
        let (points, _stats) = self.recon.reconstruct_seeded(&self.points2d, &self.seeds);
        let positions: Vec<_> = points.iter().map(|p| p.position).collect();
        let update = self.tracker.update_with(set.tick, &positions);
        let ids = update.ids;
        let labels = match self.active.as_mut() {
            None => Vec::new(),
            Some(a) => a.update(set.tick, &ids, self.tracker.tracks().map(|t| t.id), &update.ambiguous),
        };
        let rigid_bodies = match self.rigid.as_mut() {
            None => Vec::new(),
            Some(solver) => {
                let poses = solver.solve(set.tick, &positions);
                solver
                    .bodies()
                    .iter()
                    .zip(poses)
                    .map(|(def, p)| {
                        let t = p.world_from_body.translation.vector;
                        let q = p.world_from_body.rotation;
                        RigidBodyRecord {
                            name: def.name.clone(),
                            position_m: [t.x, t.y, t.z],
                            orientation_wxyz: [q.w, q.i, q.j, q.k],
                            residual_m: p.residual_m,
                            markers_used: p.markers_used as u32,
                            tracked: p.tracked,
                            marker_tracks: p
                                .marker_points
                                .iter()
                                .map(|i| i.and_then(|i| ids.get(i).copied()))
                                .collect(),
                        }
                    })
                    .collect()
            }
        };
        let cameras = self.recon.cameras();
        let tracked = points
            .iter()
            .zip(ids)
            .map(|(p, track)| {
                let mut sq = 0.0;
                for &(cam, idx) in &p.observations {
                    let (Some(model), Some(px)) = (
                        cameras.get(usize::from(cam)),
                        self.points2d.get(usize::from(cam)).and_then(|v| v.get(idx as usize)),
                    ) else {
                        continue;
                    };
                    let ray = model.ray(px);
                    sq += (p.position - ray.origin).cross(&ray.direction).norm_squared();
                }
                let n = p.observations.len().max(1) as f64;
                TrackedPoint {
                    track,
                    position_m: [p.position.x, p.position.y, p.position.z],
                    residual_px: p.residual_px,
                    residual_m: (sq / n).sqrt(),
                    camera_mask: p.camera_mask,
                    cameras: p.observations.len() as u32,
                }
            })
            .collect();
        Frame3D {
            tick: set.tick,
            host_time: set.host_time,
            points: tracked,
            cameras_missing: set.missing,
            out_of_sync: set.out_of_sync,
            rigid_bodies,
            labels,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(name: &str) -> RigidBodyConfig {
        RigidBodyConfig {
            name: name.into(),
            id: None,
            markers: vec![[0.0, 0.0, 0.0], [0.024, 0.064, 0.007], [-0.005, -0.041, 0.035], [0.012, -0.078, 0.014]],
            markers_from: None,
            labels: Vec::new(),
        }
    }

    #[test]
    fn rigid_body_tables_are_checked() {
        let p = RigidParams::default();
        check_rigid_bodies(&[body("a"), body("b")], &p).unwrap();
        let e = check_rigid_bodies(&[body("a"), body("a")], &p).unwrap_err();
        assert!(e.contains("used twice"), "{e}");
        let mut b = body("a");
        b.markers.truncate(2);
        let e = check_rigid_bodies(&[b], &p).unwrap_err();
        assert!(e.contains("2 markers"), "{e}");
        let mut b = body("a");
        b.markers.clear();
        let e = check_rigid_bodies(&[b], &p).unwrap_err();
        assert!(e.contains("markers-from"), "{e}");
        let mut b = body("a");
        b.markers_from = Some("x.c3d".into());
        assert!(check_rigid_bodies(&[b], &p).unwrap_err().contains("not both"));
        let (mut a, mut b) = (body("a"), body("b"));
        a.id = Some(4);
        b.id = Some(4);
        assert!(check_rigid_bodies(&[a, b], &p).unwrap_err().contains("id 4"));
        let bad = RigidParams { min_markers: 1, ..RigidParams::default() };
        assert!(check_rigid_bodies(&[], &bad).unwrap_err().contains("min-markers"));
    }

    /// `markers-from` a C3D written here: the learned body has the shape of the points given.
    #[test]
    fn learns_from_a_c3d() {
        use mocap_engine::formats::c3d::{write_c3d, C3dFile, PointSample};
        let shape = body("x").markers;
        let mut file = C3dFile {
            point_labels: vec!["other".into(), "p1".into(), "p2".into(), "p3".into(), "p4".into()],
            point_rate_hz: 100.0,
            point_units: "mm".into(),
            ..C3dFile::default()
        };
        for f in 0..20 {
            let mut row = vec![Some(PointSample { xyz: [2000.0, 0.0, f as f32], residual: 0.5, camera_mask: 3 })];
            for m in &shape {
                row.push(Some(PointSample {
                    xyz: [(m[0] * 1000.0 + 500.0) as f32, (m[1] * 1000.0) as f32, (m[2] * 1000.0 + 1000.0) as f32],
                    residual: 0.5,
                    camera_mask: 3,
                }));
            }
            file.frames.push(row);
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("static.c3d");
        let mut bytes = Vec::new();
        write_c3d(&mut bytes, &file).unwrap();
        std::fs::write(&path, bytes).unwrap();
        let mut b = body("learned");
        b.markers.clear();
        b.markers_from = Some(path);
        b.labels = vec!["p1".into(), "p2".into(), "p3".into(), "p4".into()];
        check_rigid_bodies(std::slice::from_ref(&b), &RigidParams::default()).unwrap();
        let defs = load_rigid_bodies(&[b.clone()]).unwrap();
        let d = &defs[0].markers_m;
        for i in 0..4 {
            for j in 0..4 {
                let want = nalgebra::Vector3::from(shape[i]) - nalgebra::Vector3::from(shape[j]);
                // f32 millimetres: ~0.1 um.
                assert!(((d[i] - d[j]) - want).norm() < 1e-5, "{i} {j}");
            }
        }
        b.labels = vec!["p1".into(), "nope".into(), "p3".into()];
        let e = load_rigid_bodies(&[b]).unwrap_err();
        assert!(e.contains("no point labelled \"nope\""), "{e}");
    }
}
