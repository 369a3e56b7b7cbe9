//! The live skeleton: every reconstructed frame labelled and solved while the daemon runs.
//!
//! ```text
//! Frame3D (tracks) -> Labeller (marker-set template; labels found in a T-pose, kept on track ids)
//!   -> waiting for a still T-pose held `static-s` seconds -> calibrate_subject (bone lengths, marker
//!      offsets) -> IkSolver, warm-started from the last frame, floor at z = 0 -> SkeletonPose per frame
//! ```
//!
//! Off unless `[skeleton] markerset` is set. The performer starts each run in a T-pose (as with the
//! commercial systems' "labelling pose"); until the subject is calibrated, frames go out without a
//! skeleton. The live solve has no future frames, so it does not lock feet (`mocap solve` does, on the
//! take); it keeps every end effector above the floor.

use std::sync::Arc;

use mocap_engine::skeleton::centres::Measurements;
use mocap_engine::skeleton::ik::{IkOptions, IkSolver};
use mocap_engine::skeleton::markerset::MarkerSet;
use mocap_engine::skeleton::subject::calibrate_subject;
use mocap_engine::skeleton::{SkeletonPose, Subject};
use mocap_engine::track::label::{LabelParams, Labeller};
use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use crate::take::Frame3D;

/// `[skeleton]`: the live skeleton solve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct SkeletonConfig {
    /// Marker set: a built-in name (`mocapd-sim-41`, `plug-in-gait-39`, `seed-14`) or a marker-set
    /// file; empty = no live skeleton.
    pub markerset: String,
    /// Seconds of still T-pose to calibrate the subject from (0.2..=10).
    pub static_s: f64,
    /// Subject measurements, metres (`knee_width = 0.105`, ...), over the marker set's defaults.
    pub measurements: std::collections::BTreeMap<String, f64>,
}

impl Default for SkeletonConfig {
    fn default() -> Self {
        SkeletonConfig { markerset: String::new(), static_s: 0.5, measurements: Default::default() }
    }
}

/// One frame's skeleton, as the streams send it.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveSkeletonFrame {
    /// The skeleton's name (the marker set's: `mocapd-sim-41`), shared by every frame of the run.
    pub name: Arc<String>,
    /// Joint names, skeleton order (shared by every frame of the run).
    pub joint_names: Arc<Vec<String>>,
    /// Parent of each joint.
    pub parents: Arc<Vec<Option<usize>>>,
    /// Each joint's rest offset in its parent's segment frame, m (its bone; zero for the root).
    pub offsets_m: Arc<Vec<[f64; 3]>>,
    /// The pose (local rotations relative to the parents).
    pub pose: SkeletonPose,
    /// World position of every joint, m.
    pub joints_m: Vec<[f64; 3]>,
    /// World orientation of every joint's segment, quaternion `[w, x, y, z]`.
    pub orientations_wxyz: Vec<[f64; 4]>,
    /// RMS marker fit, m.
    pub rms_m: f64,
}

impl LiveSkeletonFrame {
    /// Joint `j`'s pose relative to its parent's segment: position `R_parent^T (p_j - p_parent)`, m,
    /// and rotation `q_parent^-1 q_j` (`[w, x, y, z]`); the root's (and a joint whose parent is out of
    /// range) is its world pose. `None` when `j` is out of range.
    pub fn local_pose(&self, j: usize) -> Option<([f64; 3], [f64; 4])> {
        let p = *self.joints_m.get(j)?;
        let q = *self.orientations_wxyz.get(j)?;
        let parent = self.parents.get(j).copied().flatten();
        let Some((pp, pq)) = parent.and_then(|i| Some((*self.joints_m.get(i)?, *self.orientations_wxyz.get(i)?)))
        else {
            return Some((p, q));
        };
        let unit =
            |q: [f64; 4]| nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
        let parent_inv = unit(pq).inverse();
        let d = parent_inv * nalgebra::Vector3::new(p[0] - pp[0], p[1] - pp[1], p[2] - pp[2]);
        let r = (parent_inv * unit(q)).into_inner();
        Some(([d.x, d.y, d.z], [r.w, r.i, r.j, r.k]))
    }

    /// Every joint's position in the rest pose (the T-pose the subject was calibrated in: every
    /// segment's rotation the identity), with the root at the origin: the rest offsets summed along
    /// each chain, m.
    pub fn rest_positions_m(&self) -> Vec<[f64; 3]> {
        let mut out: Vec<[f64; 3]> = Vec::with_capacity(self.offsets_m.len());
        for (j, o) in self.offsets_m.iter().enumerate() {
            let base = self.parents.get(j).copied().flatten().filter(|p| *p < j).and_then(|p| out.get(p).copied());
            let b = base.unwrap_or([0.0; 3]);
            out.push([b[0] + o[0], b[1] + o[1], b[2] + o[2]]);
        }
        out
    }
}

/// Where the live solve is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LiveSkeletonState {
    /// Looking for a T-pose to label.
    Labelling,
    /// Labelled; waiting for the T-pose to be held long enough.
    Calibrating,
    /// Solving every frame.
    Solving,
}

/// The calibrated subject and its solver.
struct Solving {
    name: Arc<String>,
    solver: IkSolver,
    subject: Subject,
    names: Arc<Vec<String>>,
    parents: Arc<Vec<Option<usize>>>,
    offsets: Arc<Vec<[f64; 3]>>,
}

/// The live solve of one run.
pub struct LiveSkeleton {
    set: MarkerSet,
    measurements: Measurements,
    static_frames_needed: usize,
    static_attempt_every: u64,
    labeller: Labeller,
    static_frames: Vec<Vec<Option<Point3<f64>>>>,
    solver: Option<Solving>,
    last: Option<SkeletonPose>,
    state: LiveSkeletonState,
    /// Frames solved.
    pub frames_solved: u64,
    /// Why calibration failed last (kept for the run summary).
    pub last_error: Option<String>,
}

impl LiveSkeleton {
    /// The live solve for `config` at `rate_hz`; `None` when `config.markerset` is empty.
    pub fn new(config: &SkeletonConfig, rate_hz: f64) -> Result<Option<LiveSkeleton>, String> {
        if config.markerset.trim().is_empty() {
            return Ok(None);
        }
        if !(0.2..=10.0).contains(&config.static_s) {
            return Err(format!("[skeleton] static-s = {}: allowed 0.2..=10 s", config.static_s));
        }
        let set = crate::solve::load_markerset(&config.markerset)?;
        let measurements =
            Measurements { values: config.measurements.clone().into_iter().collect() }.over_defaults(&set);
        let labeller = Labeller::new(crate::solve::label_template(&set), LabelParams::default());
        Ok(Some(LiveSkeleton {
            set,
            measurements,
            static_frames_needed: ((config.static_s * rate_hz).round() as usize).max(5),
            static_attempt_every: ((rate_hz / 10.0).round() as u64).max(1),
            labeller,
            static_frames: Vec::new(),
            solver: None,
            last: None,
            state: LiveSkeletonState::Labelling,
            frames_solved: 0,
            last_error: None,
        }))
    }

    /// Where the solve is.
    pub fn state(&self) -> LiveSkeletonState {
        self.state
    }

    /// The marker set.
    pub fn markerset(&self) -> &MarkerSet {
        &self.set
    }

    /// Label and (once calibrated) solve one frame. Returns per point of `frame` its marker index,
    /// and the skeleton when solved.
    pub fn process(&mut self, frame: &Frame3D) -> (Vec<Option<usize>>, Option<LiveSkeletonFrame>) {
        // Until labelled, a static fit is tried ten times a second rather than on every frame: each
        // try costs 5-14 ms (the labeller's figures), more than a 120 Hz frame's budget.
        if !self.labeller.is_initialised() && frame.tick % self.static_attempt_every != 0 {
            return (vec![None; frame.points.len()], None);
        }
        let points: Vec<(u32, Point3<f64>)> =
            frame.points.iter().map(|p| (p.track, Point3::from(p.position_m))).collect();
        let mut labels = self.labeller.update(frame.tick, &points);
        // Active markers' decoded labels take precedence for the markers they name.
        if !frame.labels.is_empty() {
            let names: Vec<&str> = self.set.markers.iter().map(|m| m.name.as_str()).collect();
            crate::active_markers::override_labels(&mut labels, frame, &names);
        }
        if !self.labeller.is_initialised() {
            return (labels, None);
        }
        let mut observed = vec![None; self.set.markers.len()];
        for ((_, p), label) in points.iter().zip(&labels) {
            if let Some(slot) = label.and_then(|m| observed.get_mut(m)) {
                *slot = Some(*p);
            }
        }
        if self.solver.is_none() {
            self.state = LiveSkeletonState::Calibrating;
            self.collect_static(observed);
            return (labels, None);
        }
        let Some(Solving { name, solver, subject, names, parents, offsets }) = self.solver.as_mut() else {
            return (labels, None);
        };
        match solver.solve(&observed, None, self.last.as_ref(), &[]) {
            Ok(result) => {
                let world = subject.skeleton.forward(&result.pose);
                self.frames_solved += 1;
                let frame = LiveSkeletonFrame {
                    name: name.clone(),
                    joint_names: names.clone(),
                    parents: parents.clone(),
                    offsets_m: offsets.clone(),
                    joints_m: world.iter().map(|w| [w.translation.x, w.translation.y, w.translation.z]).collect(),
                    orientations_wxyz: world
                        .iter()
                        .map(|w| {
                            let q = w.rotation.into_inner();
                            [q.w, q.i, q.j, q.k]
                        })
                        .collect(),
                    rms_m: result.rms_m,
                    pose: result.pose.clone(),
                };
                self.last = Some(result.pose);
                (labels, Some(frame))
            }
            Err(e) => {
                self.last_error = Some(e.to_string());
                (labels, None)
            }
        }
    }

    /// Keep the frames of a still T-pose; calibrate once enough are held.
    fn collect_static(&mut self, observed: Vec<Option<Point3<f64>>>) {
        let needed = crate::solve::static_markers_needed(self.set.markers.len());
        if observed.iter().flatten().count() < needed {
            self.static_frames.clear();
            return;
        }
        // The same stillness test as `mocap solve`'s.
        if self.static_frames.first().is_some_and(|first| !crate::solve::still_since(first, &observed, needed)) {
            self.static_frames.clear();
        }
        self.static_frames.push(observed);
        if self.static_frames.len() < self.static_frames_needed {
            return;
        }
        match calibrate_subject(&self.set, &self.measurements, &self.static_frames, &[]) {
            Ok((subject, _report)) => {
                let options = IkOptions { floor_z_m: Some(0.0), ..IkOptions::default() };
                match IkSolver::new(&subject, options) {
                    Ok(solver) => {
                        let names = Arc::new(subject.skeleton.joints.iter().map(|j| j.name.clone()).collect());
                        let parents = Arc::new(subject.skeleton.joints.iter().map(|j| j.parent).collect());
                        let offsets = Arc::new(subject.skeleton.joints.iter().map(|j| j.offset_m.into()).collect());
                        tracing::info!(
                            "live skeleton: subject calibrated from {} static frames ({} joints)",
                            self.static_frames.len(),
                            subject.skeleton.len()
                        );
                        let name = Arc::new(self.set.name.clone());
                        self.solver = Some(Solving { name, solver, subject, names, parents, offsets });
                        self.state = LiveSkeletonState::Solving;
                    }
                    Err(e) => self.last_error = Some(e.to_string()),
                }
            }
            Err(e) => {
                self.last_error = Some(e.to_string());
                tracing::warn!("live skeleton: subject calibration failed ({e}); holding the T-pose again retries");
            }
        }
        self.static_frames.clear();
    }
}

#[cfg(test)]
pub(crate) mod test_support {
    use super::*;

    /// A four-joint skeleton (pelvis -> spine -> head, and pelvis -> hip) in a pose: the pelvis yawed 90
    /// degrees about Z, the spine tilted 30 degrees about its X.
    pub(crate) fn sample_frame() -> LiveSkeletonFrame {
        use nalgebra::{UnitQuaternion, Vector3};
        use std::sync::Arc;
        let names = ["pelvis", "spine", "head", "l_hip"].map(String::from).to_vec();
        let parents = vec![None, Some(0), Some(1), Some(0)];
        let offsets = vec![[0.0; 3], [0.0, 0.0, 0.2], [0.0, 0.0, 0.3], [0.1, 0.0, -0.05]];
        let local = [
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 30f64.to_radians()),
            UnitQuaternion::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -0.2),
        ];
        let root = Vector3::new(0.5, -0.25, 1.0);
        let (mut world_q, mut world_p) = (Vec::new(), Vec::new());
        for j in 0..4 {
            let (q, p) = match parents[j] {
                None => (local[j], root),
                Some(pa) => {
                    let pq: UnitQuaternion<f64> = world_q[pa];
                    let pp: Vector3<f64> = world_p[pa];
                    (pq * local[j], pp + pq * Vector3::from(offsets[j]))
                }
            };
            world_q.push(q);
            world_p.push(p);
        }
        let pose = mocap_engine::skeleton::SkeletonPose { root_position_m: root, rotations: local.to_vec() };
        LiveSkeletonFrame {
            name: Arc::new("mocapd-sim-41".into()),
            joint_names: Arc::new(names),
            parents: Arc::new(parents),
            offsets_m: Arc::new(offsets),
            pose,
            joints_m: world_p.iter().map(|p| [p.x, p.y, p.z]).collect(),
            orientations_wxyz: world_q
                .iter()
                .map(|q| {
                    let q = q.into_inner();
                    [q.w, q.i, q.j, q.k]
                })
                .collect(),
            rms_m: 0.0015,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_poses_undo_the_forward_kinematics() {
        let f = test_support::sample_frame();
        // Non-root joints: the local position is the rest offset, the local rotation the pose's.
        for j in 0..f.joint_names.len() {
            let (p, q) = f.local_pose(j).unwrap();
            let want_p = if j == 0 { f.joints_m[0] } else { f.offsets_m[j] };
            let r = f.pose.rotations[j].into_inner();
            let want_q = [r.w, r.i, r.j, r.k];
            for k in 0..3 {
                assert!((p[k] - want_p[k]).abs() < 1e-12, "joint {j}: {p:?} vs {want_p:?}");
            }
            for k in 0..4 {
                assert!((q[k] - want_q[k]).abs() < 1e-12, "joint {j}: {q:?} vs {want_q:?}");
            }
        }
        assert!(f.local_pose(9).is_none());
        let rest = f.rest_positions_m();
        assert_eq!(rest, vec![[0.0; 3], [0.0, 0.0, 0.2], [0.0, 0.0, 0.5], [0.1, 0.0, -0.05]]);
    }
}
