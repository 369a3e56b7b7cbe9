//! Subject calibration: one performer's skeleton (fixed bone lengths) and marker offsets from a
//! static T-pose trial, plus optionally a range-of-motion trial for the functional joint centres.
//!
//! 1. With a range-of-motion trial, the functional centres (hips, shoulders) are fitted first
//!    ([`centres::fit_functional_centres`]); joints whose fit fails fall back to their file method.
//! 2. The joint centres of every static frame ([`centres::joint_centres`]).
//! 3. Each static frame's **body frame**: the rigid fit of the body-frame markers' T-pose templates
//!    to where they are, levelled (only its heading about the world z is kept, so "up" stays the
//!    floor normal) and placed so the markers' centroid maps onto theirs. The template is x forward,
//!    y left, z up, so a performer standing as the template (the simulator's T-pose) gets exactly the
//!    template's frame.
//! 4. Joint centres and markers are expressed in each frame's body frame and averaged over the
//!    static frames where they were seen. The rest pose is the static pose with every segment frame
//!    parallel to the body frame: the rest offset of a joint is the difference of its averaged centre
//!    and its parent's; a marker's offset is its averaged position minus its segment's centre.
//!
//! The report gives the bone lengths, the static marker residual (RMS distance of every marker from
//! its averaged body-frame position: the static trial's noise and sway), which method placed each
//! joint and notes on anything unusual.

use nalgebra::{Point3, Rotation3, Vector3};

use super::centres::{self, CentreError, FunctionalCentres, Measurements, Similarity};
use super::markerset::MarkerSet;
use super::model::{MarkerAttachment, Skeleton, SkeletonJoint, Subject};

/// What the calibration found.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationReport {
    /// Per joint (set order, root excluded): name and bone length to the parent, m.
    pub bone_lengths_m: Vec<(String, f64)>,
    /// RMS distance of the static markers from their averaged body-frame positions, m.
    pub marker_residual_m: f64,
    /// Anything the operator should know (fallbacks, joints placed by template, missing markers).
    pub notes: Vec<String>,
    /// Per joint: name and the method that placed it.
    pub joint_methods: Vec<(String, String)>,
    /// Rest-pose joint centres in the body frame (origin on the floor under the pelvis), m.
    pub rest_joints_m: Vec<Point3<f64>>,
    /// The functional fits used.
    pub functional: FunctionalCentres,
    /// Static frames used (those with a body frame).
    pub static_frames_used: usize,
}

/// Errors of subject calibration.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SubjectError {
    /// No static frames.
    #[error("no static frames: record a static T-pose trial (a second or more)")]
    NoStaticFrames,
    /// A frame has the wrong width.
    #[error(
        "{trial} frame {frame} has {got} markers, the set has {expected}: give one Option per set marker, in set order"
    )]
    FrameWidth {
        /// `static` or `range-of-motion`.
        trial: &'static str,
        /// Frame index.
        frame: usize,
        /// Entries.
        got: usize,
        /// Set markers.
        expected: usize,
    },
    /// A marker position is NaN or infinite.
    #[error("{trial} frame {frame}: marker `{marker}` is not finite; give None for a missing marker")]
    NotFinite {
        /// `static` or `range-of-motion`.
        trial: &'static str,
        /// Frame index.
        frame: usize,
        /// Marker.
        marker: String,
    },
    /// No static frame had a body frame.
    #[error("no static frame shows 3 or more of the body-frame markers {markers:?}: check the labels")]
    NoBodyFrame {
        /// The body-frame markers.
        markers: Vec<String>,
    },
    /// A joint could not be placed in any static frame.
    #[error("joint `{joint}` could not be placed by its method `{method}` in any static frame{detail}")]
    JointUnplaced {
        /// The joint.
        joint: String,
        /// Its method.
        method: String,
        /// Why, when known.
        detail: String,
    },
    /// A marker was never seen in the static trial.
    #[error("marker `{marker}` is missing from every static frame: it cannot be attached to its segment")]
    MarkerUnseen {
        /// The marker.
        marker: String,
    },
    /// The marker set is unusable (no joints).
    #[error("marker set `{0}` has no joints")]
    EmptySet(String),
    /// A joint-centre error.
    #[error(transparent)]
    Centre(#[from] CentreError),
}

fn check_frames(set: &MarkerSet, frames: &[Vec<Option<Point3<f64>>>], trial: &'static str) -> Result<(), SubjectError> {
    for (f, fr) in frames.iter().enumerate() {
        if fr.len() != set.markers.len() {
            return Err(SubjectError::FrameWidth { trial, frame: f, got: fr.len(), expected: set.markers.len() });
        }
        for (m, p) in fr.iter().enumerate() {
            if p.is_some_and(|p| !p.coords.iter().all(|x| x.is_finite())) {
                return Err(SubjectError::NotFinite { trial, frame: f, marker: set.markers[m].name.clone() });
            }
        }
    }
    Ok(())
}

/// The levelled body frame of one static frame: world = R_z(heading) * body + t.
pub fn body_frame(set: &MarkerSet, frame: &[Option<Point3<f64>>]) -> Option<Similarity> {
    let idx = set.body_frame_markers();
    let mut src = Vec::new();
    let mut dst = Vec::new();
    for &m in &idx {
        if let Some(Some(p)) = frame.get(m) {
            src.push(Vector3::from(set.markers[m].template_m));
            dst.push(*p);
        }
    }
    let fit = centres::fit_transform(&src, &dst, false)?;
    let x = fit.rotation * Vector3::x();
    let heading = x.y.atan2(x.x);
    if x.xy().norm() < 1e-6 {
        return None;
    }
    let rotation = Rotation3::from_axis_angle(&Vector3::z_axis(), heading);
    let n = src.len() as f64;
    let cs: Vector3<f64> = src.iter().sum::<Vector3<f64>>() / n;
    let cd: Vector3<f64> = dst.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
    Some(Similarity { rotation, translation: cd - rotation * cs, scale: 1.0 })
}

/// Calibrate a subject from a static T-pose trial (and, when `rom_frames` is not empty, a
/// range-of-motion trial for the functional centres). The subject's joints are in the set's joint
/// order and its markers in the set's marker order.
pub fn calibrate_subject(
    set: &MarkerSet,
    measurements: &Measurements,
    static_frames: &[Vec<Option<Point3<f64>>>],
    rom_frames: &[Vec<Option<Point3<f64>>>],
) -> Result<(Subject, CalibrationReport), SubjectError> {
    if set.joints.is_empty() {
        return Err(SubjectError::EmptySet(set.name.clone()));
    }
    if static_frames.is_empty() {
        return Err(SubjectError::NoStaticFrames);
    }
    check_frames(set, static_frames, "static")?;
    check_frames(set, rom_frames, "range-of-motion")?;
    let mut notes = Vec::new();
    let functional = if rom_frames.is_empty() {
        FunctionalCentres::none()
    } else {
        let f = centres::fit_functional_centres(set, rom_frames)?;
        for fit in &f.fits {
            notes.push(format!(
                "functional centre of {}: RMS residual {:.2} mm, centre standard error {:.2} mm, condition {:.1e}, {} frames",
                fit.joint,
                fit.rms_residual_m * 1e3,
                fit.centre_sd_m * 1e3,
                fit.condition,
                fit.frames_used
            ));
        }
        for (j, why) in &f.failures {
            notes.push(format!("functional fit of {j} failed ({why}); its fallback method is used"));
        }
        f
    };
    let seq = centres::joint_centres_detailed(set, measurements, &functional, static_frames);
    let bodies: Vec<Option<Similarity>> = static_frames.iter().map(|f| body_frame(set, f)).collect();
    let used = bodies.iter().filter(|b| b.is_some()).count();
    if used == 0 {
        let markers = set.body_frame_markers().iter().map(|&i| set.markers[i].name.clone()).collect();
        return Err(SubjectError::NoBodyFrame { markers });
    }
    if used < static_frames.len() {
        notes.push(format!("{} static frames had no body frame and were skipped", static_frames.len() - used));
    }
    // Average joint centres in the body frame.
    let nj = set.joints.len();
    let mut rest = Vec::with_capacity(nj);
    let mut joint_methods = Vec::with_capacity(nj);
    for j in 0..nj {
        let info = &seq.info[j];
        let mut sum = Vector3::zeros();
        let mut k = 0usize;
        for (f, b) in bodies.iter().enumerate() {
            if let (Some(b), Some(c)) = (b, seq.centres[f][j]) {
                sum += b.inverse_apply(&c);
                k += 1;
            }
        }
        let name = &set.joints[j].name;
        if k == 0 {
            let detail = match &info.missing_measurement {
                Some(m) => format!(": measurement `{m}` is missing (give it in the measurements)"),
                None => ": the markers it needs are missing".to_string(),
            };
            return Err(SubjectError::JointUnplaced { joint: name.clone(), method: info.method.clone(), detail });
        }
        let method = info.method.clone();
        if method == "cluster" {
            notes.push(format!("{name}: placed from the set's template (cluster), not measured"));
        }
        if set.joints[j].centre.method_name() == "sphere-fit" && method != "sphere-fit" {
            notes.push(format!("{name}: no functional fit; placed by its fallback `{method}`"));
        }
        if k < used {
            notes.push(format!("{name}: placed in {k} of {used} static frames"));
        }
        if info.unresolved > 0 {
            notes.push(format!(
                "{name}: {} static frames nearly collinear (a straight limb) with no bent frame to interpolate from; per-frame solution used",
                info.unresolved
            ));
        }
        joint_methods.push((name.clone(), method));
        rest.push(Point3::from(sum / k as f64));
    }
    // Skeleton.
    let mut joints = Vec::with_capacity(nj);
    for (j, spec) in set.joints.iter().enumerate() {
        let parent = set.parent_index(j);
        let offset_m = match parent {
            Some(p) => rest[j] - rest[p],
            None => Vector3::zeros(),
        };
        joints.push(SkeletonJoint { name: spec.name.clone(), parent, offset_m, kind: spec.kind.clone() });
    }
    let skeleton = Skeleton { joints };
    // Markers.
    let mut markers = Vec::with_capacity(set.markers.len());
    let mut sq = 0.0;
    let mut count = 0usize;
    for (m, spec) in set.markers.iter().enumerate() {
        let seg = set.joint_index(&spec.segment).unwrap_or(0);
        let local: Vec<Vector3<f64>> =
            bodies.iter().zip(static_frames).filter_map(|(b, fr)| Some(b.as_ref()?.inverse_apply(&fr[m]?))).collect();
        if local.is_empty() {
            return Err(SubjectError::MarkerUnseen { marker: spec.name.clone() });
        }
        let mean: Vector3<f64> = local.iter().sum::<Vector3<f64>>() / local.len() as f64;
        for l in &local {
            sq += (l - mean).norm_squared();
            count += 1;
        }
        markers.push(MarkerAttachment { name: spec.name.clone(), segment: seg, offset_m: mean - rest[seg].coords });
    }
    let marker_residual_m = if count > 0 { (sq / count as f64).sqrt() } else { 0.0 };
    let bone_lengths_m = skeleton.joints.iter().skip(1).map(|j| (j.name.clone(), j.offset_m.norm())).collect();
    let report = CalibrationReport {
        bone_lengths_m,
        marker_residual_m,
        notes,
        joint_methods,
        rest_joints_m: rest,
        functional,
        static_frames_used: used,
    };
    Ok((Subject { skeleton, markers }, report))
}
