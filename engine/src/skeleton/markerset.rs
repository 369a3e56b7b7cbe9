//! Marker-set files: which markers a performer wears, on which segment each sits, the skeleton they
//! drive, and how every joint centre is found from the markers.
//!
//! # File format (TOML)
//!
//! ```toml
//! name = "mocapd-sim-41"                # the set's name (required)
//! description = "..."                   # free text (required, may be empty)
//! body-frame = ["LASI", "RASI", "LPSI", "RPSI"]
//!     # optional: the markers whose T-pose templates define the body frame of a static trial
//!     # (a rigid fit of their templates, levelled to the floor); default: the root segment's markers
//!
//! [measurements]                        # optional default subject measurements, metres
//! marker_diameter = 0.014               # (see centres::Measurements for the names the methods use)
//! knee_width = 0.14
//!
//! [[joint]]                             # one table per joint, parents before children
//! name = "l_knee"                       # joint (and segment) name, unique
//! parent = "l_hip"                      # omitted for the root (exactly one joint, the first)
//! kind = "hinge"                        # "root" | "ball" | "hinge" | "fixed"
//! axis = [0.0, 1.0, 0.0]                # hinge: rotation axis in the joint's own segment frame
//! min-deg = -5.0                        # hinge: limits (or min-rad / max-rad)
//! max-deg = 150.0
//! # max-deg = 120.0                     # ball: largest rotation away from rest (or max-rad)
//! template = [0.0, 0.09, 0.5]           # the joint centre in the T-pose body frame, m
//! naive-marker = "LKNE"                 # optional: where a naive solve puts the joint
//! centre = { method = "chord", marker = "LKNE", proximal = "l_hip", wand = "LTHI",
//!            distance = { knee_width = 0.5, marker_diameter = 0.5, marker_base = 1.0 }, side = 1.0 }
//!
//! [[marker]]                            # one table per marker
//! name = "LKNE"                         # unique, and distinct from every joint name
//! segment = "l_hip"                     # the joint whose segment carries it
//! weight = 1.0                          # IK weight (> 0), optional, default 1
//! template = [0.0, 0.169, 0.5]          # marker centre in the T-pose body frame, m
//! stand-in = "SACR"                     # optional: a file label read when the file lacks this one
//! ```
//!
//! The T-pose body frame: **x forward, y to the performer's left, z up**, metres, origin on the floor
//! under the pelvis; arms out sideways, palms down, legs straight (the rest pose of
//! [`crate::skeleton::model`]).
//!
//! ## Points
//! Wherever a method takes a *point* it is a string naming a marker or a joint (whose centre is then
//! found first; cycles are rejected). Marker and joint names must therefore differ.
//!
//! ## Distances
//! `distance` is a table `measurement name -> coefficient` (plus an optional `constant` in metres):
//! `{ knee_width = 0.5, marker_diameter = 0.5, marker_base = 1.0 }` is `knee_width / 2 +
//! marker_diameter / 2 + marker_base`, Plug-in Gait's joint offset plus the marker base.
//!
//! ## Centre methods (`centre = { method = ..., ... }`)
//! - `"marker"`, `marker`: the joint is placed straight on the marker (the naive method).
//! - `"midpoint"`, `a`, `b`: midpoint of two points across a joint (the wrist from its two markers).
//! - `"plane-offset"`, `marker`, `plane = [p0, p1, p2]`, `distance`, `side`: the marker moved by
//!   `distance` along `side * n`, `n` the unit normal `(p1 - p0) x (p2 - p0)` of the plane of three points.
//! - `"hinge"`, `marker`, `proximal`, `distal`, `distance`, `side`: the seed's plane of three
//!   consecutive joints. The marker sits on the hinge axis `distance` from the joint centre `c`; the
//!   plane through `proximal`, `c`, `distal` is perpendicular to that axis. Solved in closed form: the
//!   offset `u` (marker to centre) satisfies `u . (distal - proximal) = 0` and
//!   `u . (proximal - marker) = distance`; `side` (+1 or -1) picks which of the two solutions.
//! - `"chord"`, `marker`, `proximal`, `wand`, `distance`, `side`: Plug-in Gait's chord function: the
//!   centre is `distance` from the marker, in the plane of `proximal`, `marker`, `wand`, with the
//!   centre-to-proximal line perpendicular to the centre-to-marker line; `side` +1 puts it on the
//!   wand's side of the proximal-marker line, -1 on the other.
//!
//!   The three plane methods take two optional keys: `min-angle-deg` (default 5 for `plane-offset` and
//!   `chord`, the smallest angle of the triangle; 10 for `hinge`, the joint's flexion): below it a
//!   frame counts as nearly collinear and its offset direction is interpolated from the neighbouring
//!   good frames (see [`crate::skeleton::centres`]); and `frame = [p0, p1, p2]`, three points rigid on
//!   the segment carrying the marker, in whose frame the direction is interpolated (default: world).
//! - `"hip-regression"`, `model` (`"harrington"` or `"davis"`), `side` (`"left"` | `"right"`),
//!   `lasi`, `rasi`, `posterior = [..]` (the PSIS markers, or the sacrum marker): a published
//!   regression in the pelvis frame built from those markers.
//! - `"sphere-fit"`, `frame = [..]` (markers of the parent segment, at least 3), `moving = [..]`
//!   (markers of this joint's segment), `fallback = { ... }` (the method used when no functional
//!   fit was made), optional `swing = [pivot, point]` (see [`CentreMethod::SphereFit`]): the
//!   functional centre from a range-of-motion trial.
//! - `"cluster"`, `points = [..]` (at least 3, markers or joints, rigid with this joint), optional
//!   `scaled = true`: the joint's `template` carried by the least-squares rigid (or, scaled, similarity)
//!   fit of the points' templates to where they are. For joints no marker defines anatomically
//!   (spine, neck, an end site): the template's geometry, not a measurement.
//! - `"none"`: no method; the joint cannot be placed from markers.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::{Unit, Vector3};
use serde::{Deserialize, Serialize};

use super::model::JointKind;

/// A marker set: the markers, the skeleton they drive and how its joint centres are found.
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerSet {
    /// Name of the set (`mocapd-sim-41`).
    pub name: String,
    /// Free text.
    pub description: String,
    /// The markers, in the set's order.
    pub markers: Vec<MarkerSpec>,
    /// The joints, parents before children; the first is the root.
    pub joints: Vec<JointSpec>,
    /// Markers defining the body frame of a static trial (empty: the root segment's markers).
    pub body_frame: Vec<String>,
    /// Default subject measurements, metres.
    pub measurements: BTreeMap<String, f64>,
}

/// One marker of a [`MarkerSet`].
#[derive(Debug, Clone, PartialEq)]
pub struct MarkerSpec {
    /// Name (`LKNE`).
    pub name: String,
    /// The joint whose segment carries it.
    pub segment: String,
    /// Weight in the inverse-kinematics marker fit (> 0).
    pub weight: f64,
    /// Marker centre in the T-pose body frame, m.
    pub template_m: [f64; 3],
    /// A file label that stands in for this marker when the file has no label of its own
    /// ([`MarkerSet::match_labels`]): Plug-in Gait's single sacrum marker `SACR` for both `LPSI` and
    /// `RPSI`. Every marker that names the same stand-in reads the same point, so it must lie at their
    /// mean (SACR at the PSIS midpoint).
    pub stand_in: Option<String>,
}

/// One joint of a [`MarkerSet`].
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpec {
    /// Name (also the segment's).
    pub name: String,
    /// Parent joint; `None` for the root.
    pub parent: Option<String>,
    /// How it rotates.
    pub kind: JointKind,
    /// How its centre is found from markers.
    pub centre: CentreMethod,
    /// The marker a naive solve puts this joint on (joints placed straight at markers), if any.
    pub naive_marker: Option<String>,
    /// Joint centre in the T-pose body frame, m (used by [`CentreMethod::Cluster`]).
    pub template_m: [f64; 3],
}

/// A point a method uses: a marker or an already-found joint centre.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PointRef {
    /// A marker, by name.
    Marker(String),
    /// A joint centre, by name.
    Joint(String),
}

impl PointRef {
    /// The name it refers to.
    pub fn name(&self) -> &str {
        match self {
            PointRef::Marker(n) | PointRef::Joint(n) => n,
        }
    }
}

/// A distance built from subject measurements: `constant_m + sum(coefficient * measurement)`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Distance {
    /// `(measurement name, coefficient)`.
    pub terms: Vec<(String, f64)>,
    /// Constant part, m.
    pub constant_m: f64,
}

/// Which side of the body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// The performer's left (+y).
    Left,
    /// The performer's right (-y).
    Right,
}

/// A published hip joint centre regression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HipModel {
    /// Harrington, Zavatsky, Lawson, Yuan, Theologis, J. Biomech. 40(3) 595-602, 2007: from pelvic
    /// depth, pelvic width and leg length (the MRI-validated regression).
    Harrington,
    /// Davis, Ounpuu, Tyburski, Gage, Hum. Mov. Sci. 10, 575-587, 1991, as in Vicon Plug-in Gait:
    /// from leg length, inter-ASIS distance and marker radius.
    Davis,
}

/// How a joint centre is found from markers (see the module docs for the file keys).
#[derive(Debug, Clone, PartialEq)]
pub enum CentreMethod {
    /// Straight on a marker (the naive method).
    Marker {
        /// The marker.
        marker: String,
    },
    /// Midpoint of two points across the joint.
    Midpoint {
        /// One point.
        a: PointRef,
        /// The other.
        b: PointRef,
    },
    /// The marker moved along the normal of the plane of three points by a measured distance.
    PlaneOffset {
        /// The marker.
        marker: String,
        /// The plane's points; normal `(p1 - p0) x (p2 - p0)`.
        plane: [PointRef; 3],
        /// Offset distance.
        distance: Distance,
        /// +1 or -1: along or against the normal.
        side: f64,
        /// Interpolation frame (three points rigid on the marker's segment), if any.
        frame: Option<[PointRef; 3]>,
        /// Below this smallest triangle angle a frame is nearly collinear, deg.
        min_angle_deg: f64,
    },
    /// The seed's plane of three consecutive joints (proximal, this, distal), the marker on the hinge
    /// axis.
    Hinge {
        /// The marker on the axis.
        marker: String,
        /// The proximal joint (or point).
        proximal: PointRef,
        /// The distal joint (or point).
        distal: PointRef,
        /// Marker-to-centre distance.
        distance: Distance,
        /// +1 or -1: which of the two solutions.
        side: f64,
        /// Interpolation frame, if any.
        frame: Option<[PointRef; 3]>,
        /// Below this flexion a frame is nearly straight, deg.
        min_angle_deg: f64,
    },
    /// Plug-in Gait's chord function.
    Chord {
        /// The marker.
        marker: String,
        /// The proximal joint centre.
        proximal: PointRef,
        /// The wand (third) point of the plane.
        wand: PointRef,
        /// Marker-to-centre distance.
        distance: Distance,
        /// +1: on the wand's side of the proximal-marker line; -1: the other.
        side: f64,
        /// Interpolation frame, if any.
        frame: Option<[PointRef; 3]>,
        /// Below this smallest triangle angle a frame is nearly collinear, deg.
        min_angle_deg: f64,
    },
    /// A hip regression from the pelvis markers.
    HipRegression {
        /// Which regression.
        model: HipModel,
        /// Which hip.
        side: Side,
        /// Left ASIS marker.
        lasi: String,
        /// Right ASIS marker.
        rasi: String,
        /// Posterior markers (both PSIS, or the sacrum); their mean is used.
        posterior: Vec<String>,
    },
    /// Functional centre (sphere fit over a range-of-motion trial).
    SphereFit {
        /// Markers of the parent segment (its technical frame), at least 3.
        frame: Vec<String>,
        /// Markers of this joint's segment, moving on spheres around the centre.
        moving: Vec<String>,
        /// Optional swing correction `[a, b]`: the segment between the frame's and this joint's (the
        /// clavicle between the thorax and the upper arm) swings about point `a`; after the frame's
        /// rigid fit, the frame is turned about `a` by the smallest rotation taking the template
        /// direction `a -> b` to the observed one (the clavicle's elevation and protraction; its twist
        /// is not observable from one marker).
        swing: Option<[PointRef; 2]>,
        /// Used when no functional fit is available.
        fallback: Box<CentreMethod>,
    },
    /// The joint's template carried by a rigid (or similarity) fit of points rigid with it.
    Cluster {
        /// The points (at least 3).
        points: Vec<PointRef>,
        /// Whether the fit also scales (Umeyama similarity) instead of rigid (Kabsch).
        scaled: bool,
    },
    /// No method: the joint cannot be placed.
    None,
}

impl CentreMethod {
    /// Short name of the method, as in the file.
    pub fn method_name(&self) -> &'static str {
        match self {
            CentreMethod::Marker { .. } => "marker",
            CentreMethod::Midpoint { .. } => "midpoint",
            CentreMethod::PlaneOffset { .. } => "plane-offset",
            CentreMethod::Hinge { .. } => "hinge",
            CentreMethod::Chord { .. } => "chord",
            CentreMethod::HipRegression { .. } => "hip-regression",
            CentreMethod::SphereFit { .. } => "sphere-fit",
            CentreMethod::Cluster { .. } => "cluster",
            CentreMethod::None => "none",
        }
    }

    /// Every point this method reads (including its fallback's and interpolation frame's).
    pub fn points(&self) -> Vec<PointRef> {
        let m = |s: &String| PointRef::Marker(s.clone());
        match self {
            CentreMethod::Marker { marker } => vec![m(marker)],
            CentreMethod::Midpoint { a, b } => vec![a.clone(), b.clone()],
            CentreMethod::PlaneOffset { marker, plane, frame, .. } => {
                let mut v = vec![m(marker)];
                v.extend(plane.iter().cloned());
                v.extend(frame.iter().flatten().cloned());
                v
            }
            CentreMethod::Hinge { marker, proximal, distal, frame, .. } => {
                let mut v = vec![m(marker), proximal.clone(), distal.clone()];
                v.extend(frame.iter().flatten().cloned());
                v
            }
            CentreMethod::Chord { marker, proximal, wand, frame, .. } => {
                let mut v = vec![m(marker), proximal.clone(), wand.clone()];
                v.extend(frame.iter().flatten().cloned());
                v
            }
            CentreMethod::HipRegression { lasi, rasi, posterior, .. } => {
                let mut v = vec![m(lasi), m(rasi)];
                v.extend(posterior.iter().map(m));
                v
            }
            CentreMethod::SphereFit { frame, moving, swing, fallback } => {
                let mut v: Vec<PointRef> = frame.iter().chain(moving).map(m).collect();
                v.extend(swing.iter().flatten().cloned());
                v.extend(fallback.points());
                v
            }
            CentreMethod::Cluster { points, .. } => points.clone(),
            CentreMethod::None => vec![],
        }
    }

    /// Every measurement name this method reads.
    pub fn measurement_names(&self) -> Vec<String> {
        match self {
            CentreMethod::PlaneOffset { distance, .. }
            | CentreMethod::Hinge { distance, .. }
            | CentreMethod::Chord { distance, .. } => distance.terms.iter().map(|(n, _)| n.clone()).collect(),
            CentreMethod::HipRegression { model: HipModel::Harrington, .. } => vec!["leg_length".into()],
            CentreMethod::HipRegression { model: HipModel::Davis, .. } => {
                vec!["leg_length".into(), "marker_diameter".into()]
            }
            CentreMethod::SphereFit { fallback, .. } => fallback.measurement_names(),
            _ => vec![],
        }
    }
}

/// Errors reading a marker-set file.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MarkerSetError {
    /// The text is not valid TOML or does not have the file's shape.
    #[error("marker set: {0} (see the format in the markerset module docs)")]
    Toml(String),
    /// A semantic error.
    #[error("marker set `{set}`, line {line}: {what}; {fix}")]
    Invalid {
        /// The set's name.
        set: String,
        /// Line of the offending entry (1-based; 0 when unknown).
        line: usize,
        /// What is wrong.
        what: String,
        /// How to fix it.
        fix: String,
    },
}

// ---------------------------------------------------------------------------------------------------
// File representation.

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct FileRepr {
    name: String,
    description: String,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    body_frame: Vec<String>,
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    measurements: BTreeMap<String, f64>,
    #[serde(default)]
    joint: Vec<JointRepr>,
    #[serde(default)]
    marker: Vec<MarkerRepr>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct JointRepr {
    name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    parent: Option<String>,
    kind: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    axis: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    min_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    max_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    min_rad: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    max_rad: Option<f64>,
    template: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    naive_marker: Option<String>,
    centre: CentreRepr,
}

#[derive(Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct CentreRepr {
    method: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    marker: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    a: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    b: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    plane: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    proximal: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    distal: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    wand: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    distance: Option<BTreeMap<String, f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    side: Option<toml::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    frame: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    min_angle_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    model: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    lasi: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rasi: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    posterior: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    moving: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    swing: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    fallback: Option<Box<CentreRepr>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    points: Option<Vec<String>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    scaled: Option<bool>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
struct MarkerRepr {
    name: String,
    segment: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    weight: Option<f64>,
    template: [f64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    stand_in: Option<String>,
}

const SIM_41: &str = include_str!("../../markersets/mocapd-sim-41.toml");
const PIG_39: &str = include_str!("../../markersets/plug-in-gait-39.toml");
const SEED_14: &str = include_str!("../../markersets/seed-14.toml");
const PIG_LOWER_16: &str = include_str!("../../markersets/plug-in-gait-lower-16.toml");
const BUILTIN_NAMES: [&str; 4] = ["mocapd-sim-41", "plug-in-gait-39", "seed-14", "plug-in-gait-lower-16"];

/// Line (1-based) of the first line of `text` containing `needle`, 0 if none.
fn line_of(text: &str, needle: &str) -> usize {
    text.lines().position(|l| l.contains(needle)).map_or(0, |i| i + 1)
}

/// Degrees when they round-trip exactly to the radians, else radians (so `to_toml` is lossless).
fn angle_repr(rad: f64) -> (Option<f64>, Option<f64>) {
    let d = rad.to_degrees();
    #[allow(clippy::float_cmp)] // exact: we want the bit-identical value back after parsing
    let exact = d.to_radians() == rad;
    if exact {
        (Some(d), None)
    } else {
        (None, Some(rad))
    }
}

struct Ctx<'a> {
    set: String,
    text: &'a str,
    joints: BTreeSet<String>,
}

impl Ctx<'_> {
    fn err(&self, needle: &str, what: impl Into<String>, fix: impl Into<String>) -> MarkerSetError {
        MarkerSetError::Invalid {
            set: self.set.clone(),
            line: line_of(self.text, needle),
            what: what.into(),
            fix: fix.into(),
        }
    }
}

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

impl MarkerSet {
    /// Parse and validate a marker-set file: unique names, parents exist and come first, markers'
    /// segments exist, methods name existing markers and joints (no cycles), numbers finite.
    pub fn parse(text: &str) -> Result<MarkerSet, MarkerSetError> {
        let repr: FileRepr = toml::from_str(text).map_err(|e| MarkerSetError::Toml(e.to_string()))?;
        let cx = Ctx { set: repr.name.clone(), text, joints: repr.joint.iter().map(|j| j.name.clone()).collect() };
        if repr.name.trim().is_empty() {
            return Err(cx.err("name", "the set has no name", "give `name = \"...\"`"));
        }
        if repr.joint.is_empty() {
            return Err(cx.err("", "the set has no joints", "add [[joint]] tables, the root first"));
        }
        let marker_names: BTreeSet<&str> = repr.marker.iter().map(|m| m.name.as_str()).collect();
        let joint_names: BTreeSet<&str> = repr.joint.iter().map(|j| j.name.as_str()).collect();
        // Markers.
        let mut markers = Vec::with_capacity(repr.marker.len());
        let mut seen = BTreeSet::new();
        for m in &repr.marker {
            let needle = format!("\"{}\"", m.name);
            if !seen.insert(m.name.as_str()) {
                return Err(cx.err(&needle, format!("marker `{}` is defined twice", m.name), "rename or remove one"));
            }
            if joint_names.contains(m.name.as_str()) {
                return Err(cx.err(
                    &needle,
                    format!("marker `{}` has the name of a joint", m.name),
                    "marker and joint names must differ (points are looked up by name)",
                ));
            }
            if !joint_names.contains(m.segment.as_str()) {
                return Err(cx.err(
                    &needle,
                    format!("marker `{}` is on segment `{}`, which is no joint of the set", m.name, m.segment),
                    "set `segment` to one of the [[joint]] names",
                ));
            }
            let weight = m.weight.unwrap_or(1.0);
            if !weight.is_finite() || weight <= 0.0 {
                return Err(cx.err(&needle, format!("marker `{}` has weight {weight}", m.name), "use a weight > 0"));
            }
            if !finite3(&m.template) {
                return Err(cx.err(&needle, format!("marker `{}` has a non-finite template", m.name), "give metres"));
            }
            if let Some(si) = &m.stand_in {
                if si.trim().is_empty() || repr.marker.iter().any(|o| o.name == *si) {
                    return Err(cx.err(
                        &needle,
                        format!("marker `{}` has stand-in `{si}`, which is empty or a marker of the set", m.name),
                        "name a label the set does not have (e.g. \"SACR\" for LPSI and RPSI)",
                    ));
                }
            }
            markers.push(MarkerSpec {
                name: m.name.clone(),
                segment: m.segment.clone(),
                weight,
                template_m: m.template,
                stand_in: m.stand_in.clone(),
            });
        }
        // Joints.
        let mut joints = Vec::with_capacity(repr.joint.len());
        let mut before: BTreeSet<&str> = BTreeSet::new();
        for (i, j) in repr.joint.iter().enumerate() {
            let needle = format!("\"{}\"", j.name);
            if before.contains(j.name.as_str()) {
                return Err(cx.err(&needle, format!("joint `{}` is defined twice", j.name), "rename or remove one"));
            }
            match (&j.parent, i) {
                (None, 0) => {}
                (None, _) => {
                    return Err(cx.err(
                        &needle,
                        format!("joint `{}` has no parent but is not the first joint", j.name),
                        "only the root (the first [[joint]]) has no parent",
                    ))
                }
                (Some(_), 0) => {
                    return Err(cx.err(&needle, "the first joint has a parent", "put the root joint first"))
                }
                (Some(p), _) if !before.contains(p.as_str()) => {
                    let fix = if joint_names.contains(p.as_str()) {
                        format!("move joint `{p}` before `{}` (parents come before children)", j.name)
                    } else {
                        "name an existing joint".to_string()
                    };
                    return Err(cx.err(
                        &needle,
                        format!("joint `{}` has parent `{p}` not defined before it", j.name),
                        fix,
                    ));
                }
                _ => {}
            }
            before.insert(j.name.as_str());
            if !finite3(&j.template) {
                return Err(cx.err(&needle, format!("joint `{}` has a non-finite template", j.name), "give metres"));
            }
            let kind = parse_kind(&cx, j, &needle)?;
            if (i == 0) != (kind == JointKind::Root) {
                return Err(cx.err(
                    &needle,
                    format!("joint `{}`: only the first joint is kind \"root\"", j.name),
                    "fix `kind`",
                ));
            }
            let centre = parse_centre(&cx, &j.name, &needle, &j.centre)?;
            if let Some(nm) = &j.naive_marker {
                if !marker_names.contains(nm.as_str()) {
                    return Err(cx.err(
                        &needle,
                        format!("joint `{}`: naive-marker `{nm}` is no marker of the set", j.name),
                        "name a [[marker]] or remove the key",
                    ));
                }
            }
            joints.push(JointSpec {
                name: j.name.clone(),
                parent: j.parent.clone(),
                kind,
                centre,
                naive_marker: j.naive_marker.clone(),
                template_m: j.template,
            });
        }
        for b in &repr.body_frame {
            if !marker_names.contains(b.as_str()) {
                return Err(cx.err("body-frame", format!("body-frame marker `{b}` is no marker"), "name [[marker]]s"));
            }
        }
        for (k, v) in &repr.measurements {
            if !v.is_finite() || *v < 0.0 {
                return Err(cx.err(k, format!("measurement `{k}` = {v}"), "measurements are metres, >= 0"));
            }
        }
        let set = MarkerSet {
            name: repr.name,
            description: repr.description,
            markers,
            joints,
            body_frame: repr.body_frame,
            measurements: repr.measurements,
        };
        set.check_points(&cx)?;
        Ok(set)
    }

    /// Every point named by a method exists, cluster points are at least 3, and the joint
    /// dependencies have no cycle.
    fn check_points(&self, cx: &Ctx) -> Result<(), MarkerSetError> {
        for j in &self.joints {
            let needle = format!("\"{}\"", j.name);
            for p in j.centre.points() {
                let ok = match &p {
                    PointRef::Marker(n) => self.marker_index(n).is_some(),
                    PointRef::Joint(n) => self.joint_index(n).is_some() && *n != j.name,
                };
                if !ok {
                    return Err(cx.err(
                        &needle,
                        format!(
                            "joint `{}`: method {} names `{}`, which is no marker or other joint",
                            j.name,
                            j.centre.method_name(),
                            p.name()
                        ),
                        "name an existing [[marker]] or [[joint]]",
                    ));
                }
            }
            let cluster_count = |m: &CentreMethod| -> Option<usize> {
                match m {
                    CentreMethod::Cluster { points, .. } => Some(points.len()),
                    _ => None,
                }
            };
            let fb = match &j.centre {
                CentreMethod::SphereFit { fallback, frame, moving, .. } => {
                    if frame.len() < 3 || moving.is_empty() {
                        return Err(cx.err(
                            &needle,
                            format!("joint `{}`: sphere-fit needs >= 3 frame markers and >= 1 moving", j.name),
                            "list more markers",
                        ));
                    }
                    cluster_count(fallback)
                }
                m => cluster_count(m),
            };
            if fb.is_some_and(|n| n < 3) {
                return Err(cx.err(
                    &needle,
                    format!("joint `{}`: cluster needs at least 3 points", j.name),
                    "list 3 or more rigid points",
                ));
            }
        }
        if self.dependency_order().is_none() {
            return Err(cx.err(
                "",
                "the joint-centre methods depend on each other in a cycle",
                "break the cycle: a joint cannot need a joint that needs it",
            ));
        }
        Ok(())
    }

    /// Joint indices in an order where every joint comes after the joints its method reads; `None`
    /// on a cycle.
    pub fn dependency_order(&self) -> Option<Vec<usize>> {
        let n = self.joints.len();
        let deps: Vec<Vec<usize>> = self
            .joints
            .iter()
            .map(|j| {
                j.centre
                    .points()
                    .iter()
                    .filter_map(|p| match p {
                        PointRef::Joint(nm) => self.joint_index(nm),
                        PointRef::Marker(_) => None,
                    })
                    .collect()
            })
            .collect();
        let mut state = vec![0u8; n]; // 0 new, 1 on stack, 2 done
        let mut order = Vec::with_capacity(n);
        fn visit(i: usize, deps: &[Vec<usize>], state: &mut [u8], order: &mut Vec<usize>) -> bool {
            match state[i] {
                2 => return true,
                1 => return false,
                _ => {}
            }
            state[i] = 1;
            for &d in &deps[i] {
                if !visit(d, deps, state, order) {
                    return false;
                }
            }
            state[i] = 2;
            order.push(i);
            true
        }
        for i in 0..n {
            if !visit(i, &deps, &mut state, &mut order) {
                return None;
            }
        }
        Some(order)
    }

    /// The set as a file; `MarkerSet::parse(&s.to_toml()) == Ok(s)`.
    pub fn to_toml(&self) -> String {
        let repr = FileRepr {
            name: self.name.clone(),
            description: self.description.clone(),
            body_frame: self.body_frame.clone(),
            measurements: self.measurements.clone(),
            joint: self.joints.iter().map(joint_repr).collect(),
            marker: self
                .markers
                .iter()
                .map(|m| MarkerRepr {
                    name: m.name.clone(),
                    segment: m.segment.clone(),
                    weight: Some(m.weight),
                    template: m.template_m,
                    stand_in: m.stand_in.clone(),
                })
                .collect(),
        };
        toml::to_string(&repr).unwrap_or_default()
    }

    /// A shipped set by name (see [`MarkerSet::builtin_names`]).
    pub fn builtin(name: &str) -> Option<MarkerSet> {
        let text = match name {
            "mocapd-sim-41" => SIM_41,
            "plug-in-gait-39" => PIG_39,
            "seed-14" => SEED_14,
            "plug-in-gait-lower-16" => PIG_LOWER_16,
            _ => return None,
        };
        MarkerSet::parse(text).ok()
    }

    /// Names of the shipped sets.
    pub fn builtin_names() -> &'static [&'static str] {
        &BUILTIN_NAMES
    }

    /// The text of a shipped set.
    pub fn builtin_text(name: &str) -> Option<&'static str> {
        match name {
            "mocapd-sim-41" => Some(SIM_41),
            "plug-in-gait-39" => Some(PIG_39),
            "seed-14" => Some(SEED_14),
            "plug-in-gait-lower-16" => Some(PIG_LOWER_16),
            _ => None,
        }
    }

    /// Index of the marker called `name`.
    pub fn marker_index(&self, name: &str) -> Option<usize> {
        self.markers.iter().position(|m| m.name == name)
    }

    /// Index of the joint called `name`.
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joints.iter().position(|j| j.name == name)
    }

    /// Index of the parent of joint `j`.
    pub fn parent_index(&self, j: usize) -> Option<usize> {
        self.joints.get(j)?.parent.as_deref().and_then(|p| self.joint_index(p))
    }

    /// Marker indices of the body frame (the declared ones, else the root segment's markers).
    pub fn body_frame_markers(&self) -> Vec<usize> {
        if self.body_frame.is_empty() {
            let root = self.joints.first().map(|j| j.name.as_str()).unwrap_or("");
            self.markers.iter().enumerate().filter(|(_, m)| m.segment == root).map(|(i, _)| i).collect()
        } else {
            self.body_frame.iter().filter_map(|n| self.marker_index(n)).collect()
        }
    }

    /// This set without the markers at `indices` (a file that lacks them, e.g. a lower-body walk without
    /// heel markers), or `None` when a joint's centre method or the body frame reads one of them.
    pub fn without_markers(&self, indices: &[usize]) -> Option<MarkerSet> {
        let names: BTreeSet<&str> =
            indices.iter().filter_map(|&i| self.markers.get(i)).map(|m| m.name.as_str()).collect();
        let read = self.joints.iter().flat_map(|j| j.centre.points()).any(|p| match p {
            PointRef::Marker(n) => names.contains(n.as_str()),
            PointRef::Joint(_) => false,
        });
        if read || self.body_frame.iter().any(|n| names.contains(n.as_str())) {
            return None;
        }
        let mut out = self.clone();
        out.markers.retain(|m| !names.contains(m.name.as_str()));
        Some(out)
    }

    /// Map the labels of a file (C3D point labels, possibly prefixed `Subject:`) to this set's
    /// markers: for each set marker, the index of the label that names it, if any; else that of its
    /// [`MarkerSpec::stand_in`] label (exact case first, then any case, both times).
    ///
    /// A stand-in read by several markers gives each of them the same point. For Plug-in Gait's SACR
    /// (at the midpoint of the two PSIS) standing in for LPSI and RPSI, that is exact for everything the
    /// skeleton does with them: a mean of the markers (cluster centres, the hip regression's posterior
    /// point) gets (LASI + RASI + 2 SACR) / 4, the same as with both PSIS; a least-squares fit of
    /// templates (body frame, cluster rotation, IK) gets the midpoint with weight 2, as
    /// `|a - s|^2 + |b - s|^2 = 2 |(a + b) / 2 - s|^2 + |a - b|^2 / 2` and the last term does not move.
    pub fn match_labels<S: AsRef<str>>(&self, labels: &[S]) -> Vec<Option<usize>> {
        let stripped: Vec<&str> = labels
            .iter()
            .map(|l| {
                let l = l.as_ref().trim();
                l.rsplit_once(':').map_or(l, |(_, n)| n)
            })
            .collect();
        let find = |name: &str| {
            stripped
                .iter()
                .position(|l| *l == name)
                .or_else(|| stripped.iter().position(|l| l.eq_ignore_ascii_case(name)))
        };
        self.markers.iter().map(|m| find(&m.name).or_else(|| m.stand_in.as_deref().and_then(find))).collect()
    }
}

fn parse_kind(cx: &Ctx, j: &JointRepr, needle: &str) -> Result<JointKind, MarkerSetError> {
    let angle = |deg: Option<f64>, rad: Option<f64>, what: &str| -> Result<Option<f64>, MarkerSetError> {
        match (deg, rad) {
            (Some(_), Some(_)) => {
                Err(cx.err(needle, format!("joint `{}` gives {what} in degrees and radians", j.name), "keep one"))
            }
            (Some(d), None) if d.is_finite() => Ok(Some(d.to_radians())),
            (None, Some(r)) if r.is_finite() => Ok(Some(r)),
            (None, None) => Ok(None),
            _ => Err(cx.err(needle, format!("joint `{}`: {what} is not finite", j.name), "give a number")),
        }
    };
    let min = angle(j.min_deg, j.min_rad, "min")?;
    let max = angle(j.max_deg, j.max_rad, "max")?;
    let extra = |ok: bool, what: &str| -> Result<(), MarkerSetError> {
        if ok {
            Ok(())
        } else {
            Err(cx.err(needle, format!("joint `{}` of kind \"{}\" has `{what}`", j.name, j.kind), "remove it"))
        }
    };
    match j.kind.as_str() {
        "root" | "fixed" => {
            extra(j.axis.is_none(), "axis")?;
            extra(min.is_none() && max.is_none(), "limits")?;
            Ok(if j.kind == "root" { JointKind::Root } else { JointKind::Fixed })
        }
        "ball" => {
            extra(j.axis.is_none(), "axis")?;
            extra(min.is_none(), "min")?;
            let m = max.unwrap_or(std::f64::consts::PI);
            if m.is_nan() || m <= 0.0 {
                return Err(cx.err(needle, format!("joint `{}`: ball max angle {m} rad", j.name), "use max-deg > 0"));
            }
            Ok(JointKind::Ball { max_angle_rad: m })
        }
        "hinge" => {
            let axis = j
                .axis
                .ok_or_else(|| cx.err(needle, format!("hinge `{}` has no axis", j.name), "add `axis = [x, y, z]`"))?;
            let v = Vector3::from(axis);
            if !finite3(&axis) || v.norm() < 1e-9 {
                return Err(cx.err(
                    needle,
                    format!("hinge `{}` has axis {axis:?}", j.name),
                    "give a non-zero finite axis",
                ));
            }
            let (lo, hi) = (min.unwrap_or(-std::f64::consts::PI), max.unwrap_or(std::f64::consts::PI));
            if lo > hi {
                return Err(cx.err(needle, format!("hinge `{}`: min {lo} > max {hi} rad", j.name), "swap the limits"));
            }
            Ok(JointKind::Hinge { axis: Unit::new_normalize(v), min_rad: lo, max_rad: hi })
        }
        other => {
            Err(cx.err(needle, format!("joint `{}` has kind \"{other}\"", j.name), "use root, ball, hinge or fixed"))
        }
    }
}

fn parse_centre(cx: &Ctx, joint: &str, needle: &str, c: &CentreRepr) -> Result<CentreMethod, MarkerSetError> {
    let classify = |n: &str| -> PointRef {
        if cx.joints.contains(n) {
            PointRef::Joint(n.to_string())
        } else {
            PointRef::Marker(n.to_string())
        }
    };
    let need = |v: &Option<String>, key: &str| -> Result<String, MarkerSetError> {
        v.clone().ok_or_else(|| {
            cx.err(
                needle,
                format!("joint `{joint}`: method \"{}\" needs `{key}`", c.method),
                format!("add `{key} = ...` to its centre"),
            )
        })
    };
    let distance = || -> Result<Distance, MarkerSetError> {
        let d = c.distance.as_ref().ok_or_else(|| {
            cx.err(
                needle,
                format!("joint `{joint}`: method \"{}\" needs `distance`", c.method),
                "add `distance = { knee_width = 0.5, ... }`",
            )
        })?;
        let mut out = Distance::default();
        for (k, v) in d {
            if !v.is_finite() {
                return Err(cx.err(
                    needle,
                    format!("joint `{joint}`: distance term `{k}` is not finite"),
                    "give a number",
                ));
            }
            if k == "constant" {
                out.constant_m = *v;
            } else {
                out.terms.push((k.clone(), *v));
            }
        }
        Ok(out)
    };
    let side_num = || -> Result<f64, MarkerSetError> {
        match &c.side {
            Some(toml::Value::Float(f)) if (f.abs() - 1.0).abs() < 1e-12 => Ok(f.signum()),
            Some(toml::Value::Integer(i)) if *i == 1 || *i == -1 => Ok(*i as f64),
            None => Ok(1.0),
            Some(v) => Err(cx.err(needle, format!("joint `{joint}`: side = {v}"), "use side = 1.0 or -1.0")),
        }
    };
    let frame = |dflt: f64| -> Result<(Option<[PointRef; 3]>, f64), MarkerSetError> {
        let f = match &c.frame {
            None => None,
            Some(v) if v.len() == 3 => Some([classify(&v[0]), classify(&v[1]), classify(&v[2])]),
            Some(v) => {
                return Err(cx.err(
                    needle,
                    format!("joint `{joint}`: frame has {} points", v.len()),
                    "give exactly 3 points",
                ))
            }
        };
        let a = c.min_angle_deg.unwrap_or(dflt);
        if !(a.is_finite() && (0.0..90.0).contains(&a)) {
            return Err(cx.err(needle, format!("joint `{joint}`: min-angle-deg = {a}"), "use 0 <= min-angle-deg < 90"));
        }
        Ok((f, a))
    };
    // Keys a method does not use are an error: they are likely a typo of the method.
    let allowed: &[&str] = match c.method.as_str() {
        "marker" => &["marker"],
        "midpoint" => &["a", "b"],
        "plane-offset" => &["marker", "plane", "distance", "side", "frame", "min-angle-deg"],
        "hinge" => &["marker", "proximal", "distal", "distance", "side", "frame", "min-angle-deg"],
        "chord" => &["marker", "proximal", "wand", "distance", "side", "frame", "min-angle-deg"],
        "hip-regression" => &["model", "side", "lasi", "rasi", "posterior"],
        "sphere-fit" => &["frame", "moving", "swing", "fallback"],
        "cluster" => &["points", "scaled"],
        "none" => &[],
        other => {
            return Err(cx.err(
                needle,
                format!("joint `{joint}`: unknown centre method \"{other}\""),
                "use marker, midpoint, plane-offset, hinge, chord, hip-regression, sphere-fit, cluster or none",
            ))
        }
    };
    let present: Vec<&str> = [
        ("marker", c.marker.is_some()),
        ("a", c.a.is_some()),
        ("b", c.b.is_some()),
        ("plane", c.plane.is_some()),
        ("proximal", c.proximal.is_some()),
        ("distal", c.distal.is_some()),
        ("wand", c.wand.is_some()),
        ("distance", c.distance.is_some()),
        ("side", c.side.is_some()),
        ("frame", c.frame.is_some()),
        ("min-angle-deg", c.min_angle_deg.is_some()),
        ("model", c.model.is_some()),
        ("lasi", c.lasi.is_some()),
        ("rasi", c.rasi.is_some()),
        ("posterior", c.posterior.is_some()),
        ("moving", c.moving.is_some()),
        ("swing", c.swing.is_some()),
        ("fallback", c.fallback.is_some()),
        ("points", c.points.is_some()),
        ("scaled", c.scaled.is_some()),
    ]
    .iter()
    .filter(|(_, p)| *p)
    .map(|(k, _)| *k)
    .collect();
    if let Some(bad) = present.iter().find(|k| !allowed.contains(k)) {
        return Err(cx.err(
            needle,
            format!("joint `{joint}`: method \"{}\" takes no `{bad}`", c.method),
            format!("remove `{bad}` (it takes {allowed:?})"),
        ));
    }
    Ok(match c.method.as_str() {
        "marker" => CentreMethod::Marker { marker: need(&c.marker, "marker")? },
        "midpoint" => CentreMethod::Midpoint { a: classify(&need(&c.a, "a")?), b: classify(&need(&c.b, "b")?) },
        "plane-offset" => {
            let plane = c.plane.clone().unwrap_or_default();
            if plane.len() != 3 {
                return Err(cx.err(
                    needle,
                    format!("joint `{joint}`: plane-offset needs 3 plane points"),
                    "give `plane = [p0, p1, p2]`",
                ));
            }
            let (frame, min_angle_deg) = frame(5.0)?;
            CentreMethod::PlaneOffset {
                marker: need(&c.marker, "marker")?,
                plane: [classify(&plane[0]), classify(&plane[1]), classify(&plane[2])],
                distance: distance()?,
                side: side_num()?,
                frame,
                min_angle_deg,
            }
        }
        "hinge" => {
            let (frame, min_angle_deg) = frame(10.0)?;
            CentreMethod::Hinge {
                marker: need(&c.marker, "marker")?,
                proximal: classify(&need(&c.proximal, "proximal")?),
                distal: classify(&need(&c.distal, "distal")?),
                distance: distance()?,
                side: side_num()?,
                frame,
                min_angle_deg,
            }
        }
        "chord" => {
            let (frame, min_angle_deg) = frame(5.0)?;
            CentreMethod::Chord {
                marker: need(&c.marker, "marker")?,
                proximal: classify(&need(&c.proximal, "proximal")?),
                wand: classify(&need(&c.wand, "wand")?),
                distance: distance()?,
                side: side_num()?,
                frame,
                min_angle_deg,
            }
        }
        "hip-regression" => {
            let model = match c.model.as_deref() {
                Some("harrington") | None => HipModel::Harrington,
                Some("davis") => HipModel::Davis,
                Some(m) => {
                    return Err(cx.err(
                        needle,
                        format!("joint `{joint}`: hip model \"{m}\""),
                        "use \"harrington\" or \"davis\"",
                    ))
                }
            };
            let side = match &c.side {
                Some(toml::Value::String(s)) if s == "left" => Side::Left,
                Some(toml::Value::String(s)) if s == "right" => Side::Right,
                _ => {
                    return Err(cx.err(
                        needle,
                        format!("joint `{joint}`: hip-regression needs side = \"left\" or \"right\""),
                        "add it",
                    ))
                }
            };
            let posterior = c.posterior.clone().unwrap_or_default();
            if posterior.is_empty() {
                return Err(cx.err(
                    needle,
                    format!("joint `{joint}`: hip-regression needs posterior markers"),
                    "add `posterior = [\"LPSI\", \"RPSI\"]` (or the sacrum)",
                ));
            }
            CentreMethod::HipRegression {
                model,
                side,
                lasi: need(&c.lasi, "lasi")?,
                rasi: need(&c.rasi, "rasi")?,
                posterior,
            }
        }
        "sphere-fit" => {
            let fb = c.fallback.as_ref().ok_or_else(|| {
                cx.err(
                    needle,
                    format!("joint `{joint}`: sphere-fit needs a fallback"),
                    "add `fallback = { method = ... }` (\"none\" if there is none)",
                )
            })?;
            if fb.method == "sphere-fit" {
                return Err(cx.err(
                    needle,
                    format!("joint `{joint}`: a sphere-fit's fallback is a sphere-fit"),
                    "use another method",
                ));
            }
            let swing = match &c.swing {
                None => None,
                Some(v) if v.len() == 2 => Some([classify(&v[0]), classify(&v[1])]),
                Some(v) => {
                    return Err(cx.err(
                        needle,
                        format!("joint `{joint}`: swing has {} points", v.len()),
                        "give `swing = [pivot, point]`",
                    ))
                }
            };
            CentreMethod::SphereFit {
                frame: c.frame.clone().unwrap_or_default(),
                moving: c.moving.clone().unwrap_or_default(),
                swing,
                fallback: Box::new(parse_centre(cx, joint, needle, fb)?),
            }
        }
        "cluster" => CentreMethod::Cluster {
            points: c.points.clone().unwrap_or_default().iter().map(|p| classify(p)).collect(),
            scaled: c.scaled.unwrap_or(false),
        },
        _ => CentreMethod::None,
    })
}

fn joint_repr(j: &JointSpec) -> JointRepr {
    let (mut axis, mut min_deg, mut max_deg, mut min_rad, mut max_rad) = (None, None, None, None, None);
    let kind = match &j.kind {
        JointKind::Root => "root",
        JointKind::Fixed => "fixed",
        JointKind::Ball { max_angle_rad } => {
            (max_deg, max_rad) = angle_repr(*max_angle_rad);
            "ball"
        }
        JointKind::Hinge { axis: a, min_rad: lo, max_rad: hi } => {
            axis = Some([a.x, a.y, a.z]);
            (min_deg, min_rad) = angle_repr(*lo);
            (max_deg, max_rad) = angle_repr(*hi);
            "hinge"
        }
    };
    JointRepr {
        name: j.name.clone(),
        parent: j.parent.clone(),
        kind: kind.to_string(),
        axis,
        min_deg,
        max_deg,
        min_rad,
        max_rad,
        template: j.template_m,
        naive_marker: j.naive_marker.clone(),
        centre: centre_repr(&j.centre),
    }
}

fn centre_repr(c: &CentreMethod) -> CentreRepr {
    let s = |p: &PointRef| p.name().to_string();
    let dist = |d: &Distance| {
        let mut m: BTreeMap<String, f64> = d.terms.iter().cloned().collect();
        if d.constant_m != 0.0 {
            m.insert("constant".into(), d.constant_m);
        }
        Some(m)
    };
    let fr = |f: &Option<[PointRef; 3]>| f.as_ref().map(|f| f.iter().map(s).collect());
    let mut r = CentreRepr { method: c.method_name().to_string(), ..CentreRepr::default() };
    match c {
        CentreMethod::Marker { marker } => r.marker = Some(marker.clone()),
        CentreMethod::Midpoint { a, b } => {
            r.a = Some(s(a));
            r.b = Some(s(b));
        }
        CentreMethod::PlaneOffset { marker, plane, distance, side, frame, min_angle_deg } => {
            r.marker = Some(marker.clone());
            r.plane = Some(plane.iter().map(s).collect());
            r.distance = dist(distance);
            r.side = Some(toml::Value::Float(*side));
            r.frame = fr(frame);
            r.min_angle_deg = Some(*min_angle_deg);
        }
        CentreMethod::Hinge { marker, proximal, distal, distance, side, frame, min_angle_deg } => {
            r.marker = Some(marker.clone());
            r.proximal = Some(s(proximal));
            r.distal = Some(s(distal));
            r.distance = dist(distance);
            r.side = Some(toml::Value::Float(*side));
            r.frame = fr(frame);
            r.min_angle_deg = Some(*min_angle_deg);
        }
        CentreMethod::Chord { marker, proximal, wand, distance, side, frame, min_angle_deg } => {
            r.marker = Some(marker.clone());
            r.proximal = Some(s(proximal));
            r.wand = Some(s(wand));
            r.distance = dist(distance);
            r.side = Some(toml::Value::Float(*side));
            r.frame = fr(frame);
            r.min_angle_deg = Some(*min_angle_deg);
        }
        CentreMethod::HipRegression { model, side, lasi, rasi, posterior } => {
            r.model = Some(match model {
                HipModel::Harrington => "harrington".into(),
                HipModel::Davis => "davis".into(),
            });
            r.side = Some(toml::Value::String(match side {
                Side::Left => "left".into(),
                Side::Right => "right".into(),
            }));
            r.lasi = Some(lasi.clone());
            r.rasi = Some(rasi.clone());
            r.posterior = Some(posterior.clone());
        }
        CentreMethod::SphereFit { frame, moving, swing, fallback } => {
            r.frame = Some(frame.clone());
            r.moving = Some(moving.clone());
            r.swing = swing.as_ref().map(|w| w.iter().map(s).collect());
            r.fallback = Some(Box::new(centre_repr(fallback)));
        }
        CentreMethod::Cluster { points, scaled } => {
            r.points = Some(points.iter().map(s).collect());
            r.scaled = Some(*scaled);
        }
        CentreMethod::None => {}
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_sets_parse_and_round_trip() {
        for name in MarkerSet::builtin_names() {
            let text = MarkerSet::builtin_text(name).unwrap();
            let set = MarkerSet::parse(text).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(set.name, *name);
            let again = MarkerSet::parse(&set.to_toml()).unwrap_or_else(|e| panic!("{name} round trip: {e}"));
            assert_eq!(again, set, "{name}");
            assert_eq!(MarkerSet::builtin(name), Some(set.clone()));
            assert!(set.dependency_order().is_some());
        }
        assert_eq!(MarkerSet::builtin("mocapd-sim-41").unwrap().markers.len(), 41);
        assert_eq!(MarkerSet::builtin("mocapd-sim-41").unwrap().joints.len(), 24);
        assert_eq!(MarkerSet::builtin("plug-in-gait-39").unwrap().markers.len(), 39);
        assert_eq!(MarkerSet::builtin("seed-14").unwrap().markers.len(), 14);
        assert!(MarkerSet::builtin("nope").is_none());
    }

    const BASE: &str = r#"
name = "t"
description = ""

[[joint]]
name = "root"
kind = "root"
template = [0.0, 0.0, 1.0]
centre = { method = "cluster", points = ["A", "B", "C"] }

[[joint]]
name = "knee"
parent = "root"
kind = "hinge"
axis = [0.0, 1.0, 0.0]
min-deg = 0.0
max-deg = 150.0
template = [0.0, 0.0, 0.5]
centre = { method = "chord", marker = "K", proximal = "root", wand = "A", distance = { knee_width = 0.5 }, side = -1.0 }

[[marker]]
name = "A"
segment = "root"
template = [0.1, 0.0, 1.0]

[[marker]]
name = "B"
segment = "root"
template = [0.0, 0.1, 1.0]

[[marker]]
name = "C"
segment = "root"
template = [0.0, 0.0, 1.1]

[[marker]]
name = "K"
segment = "knee"
template = [0.0, 0.1, 0.5]
"#;

    fn invalid(text: &str) -> (usize, String) {
        match MarkerSet::parse(text) {
            Err(MarkerSetError::Invalid { line, what, .. }) => (line, what),
            other => panic!("expected Invalid, got {other:?}"),
        }
    }

    #[test]
    fn base_parses() {
        let set = MarkerSet::parse(BASE).unwrap();
        assert_eq!(set.joints.len(), 2);
        assert!((set.markers[0].weight - 1.0).abs() < 1e-15, "the default weight");
        assert!(
            matches!(&set.joints[1].centre, CentreMethod::Chord { proximal: PointRef::Joint(j), .. } if j == "root")
        );
        assert_eq!(MarkerSet::parse(&set.to_toml()).unwrap(), set);
    }

    #[test]
    fn unknown_segment_is_reported_with_its_line() {
        let (line, what) =
            invalid(&BASE.replace("name = \"K\"\nsegment = \"knee\"", "name = \"K\"\nsegment = \"shin\""));
        assert!(what.contains("segment `shin`"), "{what}");
        assert!(line > 0);
    }

    #[test]
    fn duplicate_marker_is_reported() {
        let (_, what) = invalid(&BASE.replace("name = \"C\"", "name = \"B\""));
        assert!(what.contains("defined twice"), "{what}");
    }

    #[test]
    fn parent_after_child_is_reported() {
        let text = BASE.replace("parent = \"root\"", "parent = \"ankle\"")
            + "\n[[joint]]\nname = \"ankle\"\nparent = \"root\"\nkind = \"fixed\"\ntemplate = [0.0, 0.0, 0.1]\ncentre = { method = \"none\" }\n";
        let err = MarkerSet::parse(&text).unwrap_err();
        let MarkerSetError::Invalid { what, fix, .. } = err else { panic!("{err:?}") };
        assert!(what.contains("not defined before it"), "{what}");
        assert!(fix.contains("move joint `ankle`"), "{fix}");
    }

    #[test]
    fn method_naming_a_missing_marker_is_reported() {
        let (_, what) = invalid(&BASE.replace("wand = \"A\"", "wand = \"THI\""));
        assert!(what.contains("`THI`"), "{what}");
        let (_, what) = invalid(&BASE.replace("points = [\"A\", \"B\", \"C\"]", "points = [\"A\", \"B\"]"));
        assert!(what.contains("at least 3"), "{what}");
        let (_, what) = invalid(&BASE.replace("method = \"chord\"", "method = \"cord\""));
        assert!(what.contains("unknown centre method"), "{what}");
        let (_, what) = invalid(&BASE.replace("side = -1.0", "side = 2.0"));
        assert!(what.contains("side"), "{what}");
    }

    #[test]
    fn bad_toml_and_unknown_keys_are_reported() {
        assert!(matches!(MarkerSet::parse("name = \"x\"\n[[joint]\n"), Err(MarkerSetError::Toml(_))));
        let e = MarkerSet::parse(&BASE.replace("kind = \"root\"", "kind = \"root\"\ncolour = 3")).unwrap_err();
        assert!(matches!(&e, MarkerSetError::Toml(m) if m.contains("colour")), "{e}");
    }

    #[test]
    fn cycles_are_reported() {
        // The root's cluster needs the knee, whose chord needs the root.
        let text = BASE.replace("points = [\"A\", \"B\", \"C\"]", "points = [\"A\", \"B\", \"knee\"]");
        let (_, what) = invalid(&text);
        assert!(what.contains("cycle"), "{what}");
    }

    #[test]
    fn labels_match_with_subject_prefixes() {
        let set = MarkerSet::parse(BASE).unwrap();
        let m = set.match_labels(&["A22:K", "A22:A", "x", "c"]);
        assert_eq!(m, vec![Some(1), None, Some(3), Some(0)]);
    }

    /// Plug-in Gait's SACR stands in for LPSI and RPSI when a file has neither (the labels of the
    /// lower-body file sample03_gait-pig.c3d), never when it has its own; a stand-in that is a marker
    /// of the set is refused; the stand-in survives `to_toml`.
    #[test]
    fn sacrum_stands_in_for_both_psis() {
        let set = MarkerSet::builtin("plug-in-gait-39").unwrap();
        let (l, r, ls) =
            (set.marker_index("LPSI").unwrap(), set.marker_index("RPSI").unwrap(), set.marker_index("LASI").unwrap());
        let lower = ["A22:RKNE", "A22:LASI", "A22:RASI", "A22:sacr", "A22:LTOE"];
        let m = set.match_labels(&lower);
        assert_eq!((m[l], m[r], m[ls]), (Some(3), Some(3), Some(1)));
        let full = ["LPSI", "SACR", "RPSI", "LASI"];
        let m = set.match_labels(&full);
        assert_eq!((m[l], m[r], m[ls]), (Some(0), Some(2), Some(3)));
        assert_eq!(MarkerSet::parse(&set.to_toml()).unwrap(), set);
        // Lower body without heels: the heels can go (no method reads them), the ASIS cannot.
        let lower = MarkerSet::builtin("plug-in-gait-lower-16").unwrap();
        let heels = [lower.marker_index("LHEE").unwrap(), lower.marker_index("RHEE").unwrap()];
        let without = lower.without_markers(&heels).unwrap();
        assert_eq!(without.markers.len(), 14);
        assert!(without.marker_index("LHEE").is_none() && without.marker_index("LTOE").is_some());
        assert!(lower.without_markers(&[lower.marker_index("LASI").unwrap()]).is_none());
        let bad = set.to_toml().replacen("stand-in = \"SACR\"", "stand-in = \"LASI\"", 1);
        let e = MarkerSet::parse(&bad).unwrap_err().to_string();
        assert!(e.contains("stand-in"), "{e}");
    }
}
