//! Automatic marker labelling: which marker of the marker set each tracked 3D point is.
//!
//! # Static labelling ([`label_static`])
//!
//! The performer stands in the T-pose somewhere on the floor, facing any way. The template (the marker
//! set's T-pose positions, body frame, origin on the floor under the pelvis) is fitted to the frame's
//! unlabelled points with a similarity restricted to what a person standing on a floor can do: a
//! rotation about the vertical, a translation and one scale (body height within
//! [`LabelParams::min_scale`]..[`LabelParams::max_scale`] of the template's).
//!
//! 1. Hypotheses: [`LabelParams::heading_steps`] headings times three scales (the ends and the middle
//!    of the scale range), each started with the template's coordinate-wise median over the points'
//!    (medians ignore a few false points) and refined by trimmed ICP: nearest point per marker, gates
//!    shrinking from 0.25 m to 0.10 m, the closed-form yaw + scale + translation fit of the pairs;
//!    the 12 best (and the best one more than 45 degrees from the leader) go on down to
//!    [`LabelParams::static_gate_m`].
//! 2. The best hypothesis (truncated squared nearest-point distance per marker) is polished by
//!    alternating a global assignment (the Hungarian method, with a "no marker" option costing
//!    the gate squared for every point, so false points and missing markers cost the same everywhere)
//!    and the fit, until the assignment stops changing.
//! 3. Refusals, each with what was wrong: too few points, too few markers found within the gate (not
//!    a T-pose, or the wrong marker set), the fit too loose (RMS), the scale out of range, or a second
//!    heading more than 45 degrees away that fits as well (a symmetric set or pose: ambiguous).
//!
//! # Labelling through a take ([`Labeller`])
//!
//! Until initialised, each frame is tried with [`label_static`]. The first frame that labels binds
//! labels to the tracker's ids and gives the subject's own marker positions (a snapshot of the static
//! frame: the markers of one segment keep these mutual distances for the rest of the take; markers
//! missing from it take the fitted template's position until seen with three markers of their segment).
//! Then, per frame:
//!
//! - labels stay on track ids;
//! - a track back after a gap (its marker missing in the frame before) keeps its label only if its
//!   point fits the present mates within half the rigid tolerance: the tracker reacquired it through
//!   a gate widened by the gap, and near a crossing that can be the neighbour's point
//!   ([`LabelStats::returns_rejected`]);
//! - consistency: each labelled marker's distances to the labelled markers of its own segment are
//!   checked against the learned ones ([`LabelParams::rigid_tolerance_m`]);
//! - swaps: when two inconsistent labels become consistent by exchanging them (the tracker swapped two
//!   markers that passed close), they are exchanged ([`LabelStats::swaps_fixed`]);
//! - a label its segment contradicts (the other markers of the segment agree among themselves, and
//!   any of them not with it) is dropped at once; a pair of markers that disagree with each other,
//!   with no third to tell which is wrong, for [`LabelParams::drop_after_frames`] frames loses both
//!   labels;
//! - re-labelling: every marker without a point this frame gets a predicted position: with three or
//!   more labelled markers on its segment, their learned positions moved onto the current ones by
//!   Kabsch's rigid fit; otherwise, its own last position moved with the rigid motion of the markers
//!   most rigidly tied to it since it was last seen (the [`LabelParams::neighbours`] with the smallest
//!   spread of their distance to it, learned while both were labelled, within the last
//!   [`HISTORY_FRAMES`]: Kabsch with 3+ that moved rigidly, the shortest arc with 2); a segment with
//!   every marker missing is looked for as a shape (a unique triangle of unlabelled points with three
//!   of its learned distances, near its last sighting). Unlabelled
//!   tracks are assigned to the predictions globally (Hungarian), inside the gate of each prediction
//!   and only when every distance to the labelled markers of the segment matches the learned one.
//!   A missing marker with two or more mates present is also pinned by them: the one unlabelled point
//!   at all of their learned distances (within half the rigid tolerance) is its point even with no
//!   prediction (a sighting too old for the history, or a last sighting that was a neighbour's point
//!   after a tracker swap), unless a second point fits as well or another missing marker pins it too.
//!   A new track that no prediction explains (a reflection, a ghost point) stays unlabelled: that is
//!   how a reappearing marker is told apart from a new point.

use std::collections::HashMap;
use std::f64::consts::TAU;

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// What the labeller knows of the marker set.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelTemplate {
    /// Marker names, in marker-index order.
    pub names: Vec<String>,
    /// Per marker, the rigid segment carrying it (markers with the same id move rigidly together).
    pub segments: Vec<usize>,
    /// Per marker, its position in the T-pose, body frame (x forward, y left, z up, origin on the floor
    /// under the pelvis), m.
    pub positions_m: Vec<Vector3<f64>>,
}

impl LabelTemplate {
    /// Number of markers.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// Whether the template has no markers.
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Index of the marker called `name`.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// Checks the template: the three lists of the same length, at least [`MIN_TEMPLATE_MARKERS`]
    /// markers, unique names, finite positions, no two markers within 1 mm of each other.
    pub fn validate(&self) -> Result<(), LabelError> {
        let n = self.names.len();
        if self.segments.len() != n || self.positions_m.len() != n {
            return Err(LabelError::InvalidTemplate(format!(
                "{} names, {} segments and {} positions: give one of each per marker",
                n,
                self.segments.len(),
                self.positions_m.len()
            )));
        }
        if n < MIN_TEMPLATE_MARKERS {
            return Err(LabelError::InvalidTemplate(format!(
                "{n} markers: a marker set needs at least {MIN_TEMPLATE_MARKERS} to fix a pose and a scale"
            )));
        }
        for (i, name) in self.names.iter().enumerate() {
            if name.trim().is_empty() {
                return Err(LabelError::InvalidTemplate(format!("marker {i} has an empty name")));
            }
            if self.names[..i].contains(name) {
                return Err(LabelError::InvalidTemplate(format!("marker name `{name}` appears twice")));
            }
            let p = &self.positions_m[i];
            if !p.iter().all(|v| v.is_finite()) {
                return Err(LabelError::InvalidTemplate(format!("marker `{name}` has a non-finite position {p:?}")));
            }
            for (j, q) in self.positions_m[..i].iter().enumerate() {
                if (p - q).norm() < 1e-3 {
                    return Err(LabelError::InvalidTemplate(format!(
                        "markers `{}` and `{name}` are within 1 mm of each other in the T-pose: they cannot be told apart",
                        self.names[j]
                    )));
                }
            }
        }
        Ok(())
    }
}

/// Fewest markers a template may have (a similarity has 5 parameters here; 4 markers give a check).
pub const MIN_TEMPLATE_MARKERS: usize = 4;

/// Tuning of [`label_static`] and [`Labeller`]. Distances in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct LabelParams {
    /// Headings tried by the static fit, evenly spaced over the full turn (the ICP from each converges
    /// over roughly +-20 degrees, so 24 or more leave no gap).
    pub heading_steps: u32,
    /// Smallest subject scale (height relative to the template's) the static fit accepts.
    pub min_scale: f64,
    /// Largest subject scale the static fit accepts.
    pub max_scale: f64,
    /// A point is a candidate for a template marker in the static fit when within this distance of the
    /// fitted position, m. Must stay below half the smallest spacing between markers of the set.
    pub static_gate_m: f64,
    /// The static fit's RMS residual over the assigned markers may be at most this, m.
    pub max_static_rms_m: f64,
    /// Fraction of the template's markers the static fit must find (0..=1).
    pub min_matched_fraction: f64,
    /// Two markers of one segment are consistent when their distance is within this of the learned
    /// one, m (reconstruction noise plus skin motion).
    pub rigid_tolerance_m: f64,
    /// Gate around a missing marker's position predicted from 3+ labelled markers of its segment, m.
    pub relabel_gate_m: f64,
    /// Gate around a missing marker's position predicted from its neighbours' motion (across joints),
    /// m.
    pub local_gate_m: f64,
    /// A swap is made when it lowers the two markers' summed squared distance errors by at least this
    /// squared, m.
    pub swap_margin_m: f64,
    /// Most markers (those whose distance to it varied least while both were labelled, its segment's
    /// first) whose motion predicts a missing marker without 3 labelled markers on its segment.
    pub neighbours: usize,
    /// Two markers of one segment inconsistent with each other (no third to say which is wrong) for this
    /// many consecutive frames both lose their labels.
    pub drop_after_frames: u32,
}

impl Default for LabelParams {
    fn default() -> Self {
        Self {
            heading_steps: 36,
            min_scale: 0.8,
            max_scale: 1.2,
            static_gate_m: 0.03,
            max_static_rms_m: 0.015,
            min_matched_fraction: 0.85,
            rigid_tolerance_m: 0.012,
            relabel_gate_m: 0.015,
            local_gate_m: 0.03,
            swap_margin_m: 0.01,
            neighbours: 6,
            drop_after_frames: 3,
        }
    }
}

impl LabelParams {
    /// Checks the ranges: positive finite distances, `0 < min_scale <= 1 <= max_scale`, a fraction in
    /// 0..=1, at least 4 headings.
    pub fn validate(&self) -> Result<(), LabelError> {
        let bad = |what: &str| Err(LabelError::InvalidParams(what.to_string()));
        for (name, v) in [
            ("static-gate-m", self.static_gate_m),
            ("max-static-rms-m", self.max_static_rms_m),
            ("rigid-tolerance-m", self.rigid_tolerance_m),
            ("relabel-gate-m", self.relabel_gate_m),
            ("local-gate-m", self.local_gate_m),
            ("swap-margin-m", self.swap_margin_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(&format!("`{name}` = {v}: must be a positive number of metres"));
            }
        }
        if !(self.min_scale.is_finite() && self.max_scale.is_finite())
            || self.min_scale <= 0.0
            || self.min_scale > 1.0
            || self.max_scale < 1.0
        {
            return bad(&format!(
                "scale range {}..{}: needs 0 < min-scale <= 1 <= max-scale",
                self.min_scale, self.max_scale
            ));
        }
        if !(0.0..=1.0).contains(&self.min_matched_fraction) {
            return bad(&format!("`min-matched-fraction` = {}: must be within 0..=1", self.min_matched_fraction));
        }
        if self.heading_steps < 4 {
            return bad(&format!("`heading-steps` = {}: at least 4 (better 24 or more)", self.heading_steps));
        }
        Ok(())
    }
}

/// The result of [`label_static`].
#[derive(Debug, Clone, PartialEq)]
pub struct StaticLabelling {
    /// Per input point, its marker (`None`: a false point, or one far from every marker).
    pub assignment: Vec<Option<usize>>,
    /// RMS distance between the assigned points and their fitted template positions, m.
    pub rms_m: f64,
    /// Where the template stands: `world = world_from_template * (scale * template)`. A rotation about
    /// the vertical and a translation.
    pub world_from_template: Isometry3<f64>,
    /// The subject's size relative to the template.
    pub scale: f64,
    /// Markers found (assigned a point).
    pub matched: usize,
}

/// Why a frame could not be labelled, or the inputs are unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LabelError {
    /// The template is malformed.
    #[error("label template: {0}")]
    InvalidTemplate(String),
    /// A parameter is out of range.
    #[error("label parameters: {0}")]
    InvalidParams(String),
    /// Not enough finite points for the marker set.
    #[error("{points} usable points for a {markers}-marker set, need at least {needed}: is the whole performer in view, and the right marker set chosen?")]
    TooFewPoints {
        /// Finite points given.
        points: usize,
        /// Markers in the template.
        markers: usize,
        /// Fewest that can pass.
        needed: usize,
    },
    /// The best fit found too few markers near the template: not a T-pose (or another marker set).
    #[error("only {matched} of {markers} markers have a point within {gate_m} m of the best T-pose fit (need {needed}): stand the performer in the T-pose (arms out sideways, feet under the hips), or check the marker set")]
    NotATPose {
        /// Markers found.
        matched: usize,
        /// Markers in the template.
        markers: usize,
        /// Fewest needed.
        needed: usize,
        /// The gate used, m.
        gate_m: f64,
    },
    /// The fit's residual is too large for the labels to be trusted.
    #[error("the T-pose fit leaves {rms_m:.4} m RMS (at most {max_m} m allowed): the subject's proportions differ from the template, or the pose is off; hold the T-pose still, or loosen max-static-rms-m")]
    PoorFit {
        /// RMS residual, m.
        rms_m: f64,
        /// The limit, m.
        max_m: f64,
    },
    /// The subject's size is outside the range.
    #[error("the subject is {scale:.3} times the template's size, outside {min}..{max}: use a template of the right size, or widen min-scale/max-scale")]
    ScaleOutOfRange {
        /// Fitted scale.
        scale: f64,
        /// Smallest allowed.
        min: f64,
        /// Largest allowed.
        max: f64,
    },
    /// Two clearly different headings fit the frame equally well.
    #[error("ambiguous: headings {best_deg:.0} and {other_deg:.0} degrees both fit (RMS {best_rms_m:.4} and {other_rms_m:.4} m): the marker set or the pose is too symmetric; add asymmetric markers or stand in a T-pose")]
    Ambiguous {
        /// Heading of the best fit, degrees.
        best_deg: f64,
        /// Heading of the competing fit, degrees.
        other_deg: f64,
        /// RMS of the best fit, m.
        best_rms_m: f64,
        /// RMS of the competing fit, m.
        other_rms_m: f64,
    },
}

/// A similarity restricted to a standing subject: `world = R_z(yaw) * (scale * p) + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Placement {
    yaw: f64,
    scale: f64,
    t: Vector3<f64>,
}

impl Placement {
    fn apply(&self, p: &Vector3<f64>) -> Point3<f64> {
        let (s, c) = self.yaw.sin_cos();
        let q = p * self.scale;
        Point3::new(c * q.x - s * q.y + self.t.x, s * q.x + c * q.y + self.t.y, q.z + self.t.z)
    }

    fn isometry(&self) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::from(self.t), UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.yaw))
    }
}

/// Least-squares yaw + scale + translation taking `a` (template) onto `b` (world): the yaw in closed
/// form from the horizontal cross and dot sums of the centred pairs, then the scale, then the
/// translation (Umeyama's method with the rotation restricted to the vertical axis). `None` with
/// fewer than 2 pairs or a degenerate spread. The scale is clamped to `scale_range`.
fn fit_placement(pairs: &[(Vector3<f64>, Point3<f64>)], scale_range: (f64, f64)) -> Option<Placement> {
    if pairs.len() < 2 {
        return None;
    }
    let n = pairs.len() as f64;
    let ma = pairs.iter().map(|(a, _)| *a).sum::<Vector3<f64>>() / n;
    let mb = pairs.iter().map(|(_, b)| b.coords).sum::<Vector3<f64>>() / n;
    let (mut cross, mut dot, mut aa) = (0.0, 0.0, 0.0);
    for (a, b) in pairs {
        let (a, b) = (a - ma, b.coords - mb);
        cross += a.x * b.y - a.y * b.x;
        dot += a.x * b.x + a.y * b.y;
        aa += a.norm_squared();
    }
    if aa <= 1e-12 || (cross == 0.0 && dot == 0.0) {
        return None;
    }
    let yaw = cross.atan2(dot);
    let (s, c) = yaw.sin_cos();
    let mut ab = 0.0;
    for (a, b) in pairs {
        let (a, b) = (a - ma, b.coords - mb);
        let ra = Vector3::new(c * a.x - s * a.y, s * a.x + c * a.y, a.z);
        ab += ra.dot(&b);
    }
    let scale = (ab / aa).clamp(scale_range.0, scale_range.1);
    let rma = Vector3::new(c * ma.x - s * ma.y, s * ma.x + c * ma.y, ma.z) * scale;
    Some(Placement { yaw, scale, t: mb - rma })
}

/// Kabsch's least-squares rigid motion taking `src` onto `dst` (SVD of the cross-covariance, with the
/// reflection fixed). `None` with fewer than 3 pairs or when they are (nearly) collinear.
pub fn rigid_fit(src: &[Point3<f64>], dst: &[Point3<f64>]) -> Option<Isometry3<f64>> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let cs = src.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
    let cd = dst.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
    let mut h = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        h += (s.coords - cs) * (d.coords - cd).transpose();
    }
    if !h.iter().all(|v| v.is_finite()) {
        return None;
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut sv: Vec<f64> = svd.singular_values.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    // Collinear (or coincident) points leave the rotation about their line free: the second singular
    // value is then zero. 1e-8 m^2 is a spread of ~0.1 mm across the line.
    if sv[1] <= 1e-8 {
        return None;
    }
    let v = v_t.transpose();
    let mut d = Matrix3::identity();
    if (v * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = Rotation3::from_matrix_unchecked(v * d * u.transpose());
    let q = UnitQuaternion::from_rotation_matrix(&r);
    let t = cd - q * cs;
    Some(Isometry3::from_parts(Translation3::from(t), q))
}

pub use super::assign::hungarian;

/// Assign `items` (rows) to `targets` (columns) with an optional "none" per item: `cost(i, t)` is the
/// cost of pairing item `i` with target `t` (`None`: not allowed), `none_cost` that of leaving an item
/// unpaired. Minimises the total; returns per item its target.
fn assign_with_none(
    items: usize,
    targets: usize,
    none_cost: f64,
    mut cost: impl FnMut(usize, usize) -> Option<f64>,
) -> Vec<Option<usize>> {
    if items == 0 {
        return Vec::new();
    }
    let cols = targets + items;
    // A forbidden pair costs more than leaving the item out and its target free.
    let forbidden = 1e3 * none_cost.max(1e-12);
    let mut m = vec![none_cost; items * cols];
    for i in 0..items {
        for t in 0..targets {
            m[i * cols + t] = cost(i, t).filter(|c| c.is_finite() && *c < forbidden).unwrap_or(forbidden);
        }
    }
    hungarian(&m, items, cols)
        .into_iter()
        .enumerate()
        .map(|(i, j)| (j < targets && m[i * cols + j] < none_cost).then_some(j))
        .collect()
}

/// Coordinate-wise median of the horizontal coordinates.
fn median_xy(points: impl Iterator<Item = Point3<f64>>) -> (f64, f64) {
    let (mut xs, mut ys): (Vec<f64>, Vec<f64>) = points.map(|p| (p.x, p.y)).unzip();
    (median(&mut xs), median(&mut ys))
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Nearest point to `q`: (index, squared distance).
fn nearest(points: &[Point3<f64>], q: &Point3<f64>) -> (usize, f64) {
    let mut best = (usize::MAX, f64::INFINITY);
    for (i, p) in points.iter().enumerate() {
        let d = (p - q).norm_squared();
        if d < best.1 {
            best = (i, d);
        }
    }
    best
}

/// Gates of the coarse ICP from every hypothesis, m: wide enough for a start 10 degrees and 10 % of
/// scale off (an arm's end is then ~15 cm from its marker).
const COARSE_GATES_M: [f64; 3] = [0.25, 0.15, 0.10];
/// Hypotheses refined further after the coarse ICP (plus the best one more than 45 degrees from the
/// leader, which the ambiguity check needs).
const FINE_HYPOTHESES: usize = 12;

/// Trimmed ICP from `start`: per marker its nearest point within a shrinking gate, refit. Returns the
/// placement and its cost (mean over markers of the squared nearest distance, truncated at `gate^2`).
fn icp(
    template: &[Vector3<f64>],
    points: &[Point3<f64>],
    start: Placement,
    gates: &[f64],
    gate: f64,
    range: (f64, f64),
) -> (Placement, f64) {
    let mut pl = start;
    let mut pairs = Vec::with_capacity(template.len());
    for &g in gates {
        pairs.clear();
        for a in template {
            let (i, d2) = nearest(points, &pl.apply(a));
            if d2 <= g * g {
                pairs.push((*a, points[i]));
            }
        }
        match fit_placement(&pairs, range) {
            Some(next) if pairs.len() >= 3 => pl = next,
            _ => break,
        }
    }
    let cost =
        template.iter().map(|a| nearest(points, &pl.apply(a)).1.min(gate * gate)).sum::<f64>() / template.len() as f64;
    (pl, cost)
}

/// Global assignment polish of a placement: Hungarian assignment, refit, until the assignment stops
/// changing. Returns (placement, per point its marker, rms over assigned, matched).
fn polish(
    template: &[Vector3<f64>],
    points: &[Point3<f64>],
    start: Placement,
    gate: f64,
) -> (Placement, Vec<Option<usize>>, f64, usize) {
    let mut pl = start;
    let mut assignment: Vec<Option<usize>> = Vec::new();
    let free = (0.0, f64::INFINITY);
    for _ in 0..10 {
        let fitted: Vec<Point3<f64>> = template.iter().map(|a| pl.apply(a)).collect();
        let next = assign_with_none(points.len(), template.len(), gate * gate, |i, k| {
            let d2 = (points[i] - fitted[k]).norm_squared();
            (d2 <= gate * gate).then_some(d2)
        });
        let changed = next != assignment;
        assignment = next;
        let pairs: Vec<(Vector3<f64>, Point3<f64>)> =
            assignment.iter().enumerate().filter_map(|(i, k)| k.map(|k| (template[k], points[i]))).collect();
        match fit_placement(&pairs, free) {
            Some(next) if pairs.len() >= 3 => pl = next,
            _ => break,
        }
        if !changed {
            break;
        }
    }
    // Final assignment against the final placement.
    let fitted: Vec<Point3<f64>> = template.iter().map(|a| pl.apply(a)).collect();
    assignment = assign_with_none(points.len(), template.len(), gate * gate, |i, k| {
        let d2 = (points[i] - fitted[k]).norm_squared();
        (d2 <= gate * gate).then_some(d2)
    });
    let (mut sq, mut n) = (0.0, 0usize);
    for (i, k) in assignment.iter().enumerate() {
        if let Some(k) = k {
            sq += (points[i] - fitted[*k]).norm_squared();
            n += 1;
        }
    }
    let rms = if n > 0 { (sq / n as f64).sqrt() } else { f64::INFINITY };
    (pl, assignment, rms, n)
}

fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(TAU);
    d.min(TAU - d)
}

/// Label one static frame (the performer in a T-pose, anywhere on the floor, facing any way, any height
/// within +-20 % of the template's): fit the template (rotation about z searched, scale, then ICP-like
/// refinement with a global assignment: Hungarian), refuse when the fit is poor (say why).
/// Non-finite points are never labelled.
pub fn label_static(
    template: &LabelTemplate,
    points: &[Point3<f64>],
    params: &LabelParams,
) -> Result<StaticLabelling, LabelError> {
    template.validate()?;
    params.validate()?;
    let m = template.len();
    let needed = ((params.min_matched_fraction * m as f64).ceil() as usize).clamp(MIN_TEMPLATE_MARKERS, m);
    let valid: Vec<usize> = (0..points.len()).filter(|&i| points[i].coords.iter().all(|v| v.is_finite())).collect();
    if valid.len() < needed {
        return Err(LabelError::TooFewPoints { points: valid.len(), markers: m, needed });
    }
    let pts: Vec<Point3<f64>> = valid.iter().map(|&i| points[i]).collect();
    let tpl = &template.positions_m;
    let range = (params.min_scale, params.max_scale);
    let gate = params.static_gate_m;
    let (cx, cy) = median_xy(pts.iter().copied());

    // Coarse search: headings x scales, each refined by trimmed ICP.
    let mut hyps: Vec<(f64, Placement)> = Vec::new();
    let scales = [params.min_scale, 0.5 * (params.min_scale + params.max_scale), params.max_scale];
    for k in 0..params.heading_steps {
        let yaw = TAU * f64::from(k) / f64::from(params.heading_steps);
        for &scale in &scales {
            let mut pl = Placement { yaw, scale, t: Vector3::zeros() };
            let (tx, ty) = median_xy(tpl.iter().map(|a| pl.apply(a)));
            pl.t = Vector3::new(cx - tx, cy - ty, 0.0);
            let (pl, cost) = icp(tpl, &pts, pl, &COARSE_GATES_M, gate, range);
            hyps.push((cost, pl));
        }
    }
    // The best few go on with tighter gates (the rest are far off: pruning them saves most of the time).
    hyps.sort_by(|a, b| a.0.total_cmp(&b.0));
    // ... and the best one far from the leader, for the ambiguity check.
    if let Some(far) = hyps.first().map(|h| h.1.yaw).and_then(|lead| {
        hyps.iter().skip(FINE_HYPOTHESES).find(|h| angle_diff(h.1.yaw, lead) > 45f64.to_radians()).copied()
    }) {
        hyps.truncate(FINE_HYPOTHESES);
        hyps.push(far);
    }
    hyps.truncate(FINE_HYPOTHESES + 1);
    let fine = [0.07, 0.05, gate.max(0.03), gate, gate];
    for h in &mut hyps {
        let (pl, cost) = icp(tpl, &pts, h.1, &fine, gate, range);
        *h = (cost, pl);
    }
    hyps.sort_by(|a, b| a.0.total_cmp(&b.0));
    let Some(&(_, best0)) = hyps.first() else {
        return Err(LabelError::NotATPose { matched: 0, markers: m, needed, gate_m: gate });
    };
    let (best, assignment, rms, matched) = polish(tpl, &pts, best0, gate);
    if matched < needed {
        return Err(LabelError::NotATPose { matched, markers: m, needed, gate_m: gate });
    }
    if rms > params.max_static_rms_m {
        return Err(LabelError::PoorFit { rms_m: rms, max_m: params.max_static_rms_m });
    }
    if !(params.min_scale..=params.max_scale).contains(&best.scale) {
        return Err(LabelError::ScaleOutOfRange { scale: best.scale, min: params.min_scale, max: params.max_scale });
    }
    // Ambiguity: the best hypothesis more than 45 degrees away from the winner, polished the same way.
    if let Some(&(_, other0)) = hyps.iter().find(|(_, pl)| angle_diff(pl.yaw, best.yaw) > 45f64.to_radians()) {
        let (other, _, orms, omatched) = polish(tpl, &pts, other0, gate);
        if omatched >= needed && orms <= params.max_static_rms_m && angle_diff(other.yaw, best.yaw) > 45f64.to_radians()
        {
            return Err(LabelError::Ambiguous {
                best_deg: best.yaw.to_degrees().rem_euclid(360.0),
                other_deg: other.yaw.to_degrees().rem_euclid(360.0),
                best_rms_m: rms,
                other_rms_m: orms,
            });
        }
    }
    let mut out = vec![None; points.len()];
    for (vi, k) in assignment.into_iter().enumerate() {
        out[valid[vi]] = k;
    }
    Ok(StaticLabelling {
        assignment: out,
        rms_m: rms,
        world_from_template: best.isometry(),
        scale: best.scale,
        matched,
    })
}

/// Frames of labelled positions a [`Labeller`] keeps: a missing marker is predicted from its
/// neighbours' motion since it was last seen only within this many frames (2 s at 120 Hz).
pub const HISTORY_FRAMES: usize = 240;
/// Frames two markers must have been labelled together before their distance's spread counts.
const MIN_PAIR_FRAMES: u32 = 24;

/// Tolerance of a pinned point ([`Labeller::pins`]), as a fraction of
/// [`LabelParams::rigid_tolerance_m`]: tighter than the consistency check, since a pin has no
/// prediction behind it.
const PIN_TOLERANCE_OF_RIGID: f64 = 0.5;

/// Cost of a pinned pair in the relabelling assignment, as a fraction of the widest prediction gate
/// (leaving a marker unlabelled costs the whole gate).
const PIN_COST_OF_GATE: f64 = 0.9;

/// Counters of a [`Labeller`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LabelStats {
    /// Frames given to [`Labeller::update`].
    pub frames: u64,
    /// Frames labelled (from the initialising static frame on).
    pub frames_labelled: u64,
    /// Frames tried with [`label_static`] before one labelled.
    pub static_attempts: u64,
    /// Labels given to new tracks after the initialising frame (re-labelling after gaps).
    pub relabels: u64,
    /// Pairs of labels exchanged because they fit their segments better swapped.
    pub swaps_fixed: u64,
    /// Labels taken off a track because its segment contradicted it.
    pub labels_dropped: u64,
    /// Of those, labels taken off a track that came back after a gap and did not fit its segment
    /// within the pin tolerance (the tracker's widened gate may have given it a neighbour's point).
    pub returns_rejected: u64,
    /// Finite points left unlabelled, summed over the labelled frames.
    pub unlabelled_points: u64,
}

/// How a missing marker's position was predicted.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Prediction {
    position: Point3<f64>,
    gate: f64,
}

/// Labels tracked points through a take. See the module documentation.
#[derive(Debug, Clone)]
pub struct Labeller {
    template: LabelTemplate,
    params: LabelParams,
    /// The template or the parameters are unusable: every update labels nothing.
    error: Option<LabelError>,
    initialised: bool,
    /// Per marker, the subject's position in the initialising static frame (or the fitted template's).
    reference: Vec<Point3<f64>>,
    /// Per marker, whether `reference` was measured (not taken from the template).
    measured: Vec<bool>,
    /// Per marker, the other markers of its segment.
    mates: Vec<Vec<usize>>,
    /// Per pair `a * n + b` (`a < b`), the distance's running statistics while both were labelled:
    /// (frames, mean, sum of squared deviations) (Welford).
    pair_stats: Vec<(u32, f64, f64)>,
    /// The last [`HISTORY_FRAMES`] frames' labelled positions, by `frame % HISTORY_FRAMES`.
    history: Vec<(u64, Vec<Option<Point3<f64>>>)>,
    label_of_track: HashMap<u32, usize>,
    track_of_label: Vec<Option<u32>>,
    /// Per marker, the frame and position it was last seen at.
    last_seen: Vec<Option<(u64, Point3<f64>)>>,
    /// Per marker, consecutive frames inconsistent with its only labelled mate.
    inconsistent: Vec<u32>,
    stats: LabelStats,
    /// Per marker, this frame's point index.
    current: Vec<Option<usize>>,
}

impl Labeller {
    /// A labeller for `template`. An invalid template or parameters leave it labelling nothing
    /// ([`Labeller::error`] says why).
    pub fn new(template: LabelTemplate, params: LabelParams) -> Labeller {
        let error = template.validate().err().or_else(|| params.validate().err());
        let n = if error.is_some() { 0 } else { template.len() };
        let mates: Vec<Vec<usize>> = (0..n)
            .map(|k| (0..n).filter(|&j| j != k && template.segments[j] == template.segments[k]).collect())
            .collect();
        Labeller {
            template,
            params,
            error,
            initialised: false,
            reference: vec![Point3::origin(); n],
            measured: vec![false; n],
            mates,
            pair_stats: vec![(0, 0.0, 0.0); n * n],
            history: vec![(u64::MAX, vec![None; n]); if n > 0 { HISTORY_FRAMES } else { 0 }],
            label_of_track: HashMap::new(),
            track_of_label: vec![None; n],
            last_seen: vec![None; n],
            inconsistent: vec![0; n],
            stats: LabelStats::default(),
            current: vec![None; n],
        }
    }

    /// The template.
    pub fn template(&self) -> &LabelTemplate {
        &self.template
    }

    /// The tuning.
    pub fn params(&self) -> &LabelParams {
        &self.params
    }

    /// Why the labeller cannot work (an invalid template or parameters), if so.
    pub fn error(&self) -> Option<&LabelError> {
        self.error.as_ref()
    }

    /// Whether a static frame has been labelled.
    pub fn is_initialised(&self) -> bool {
        self.initialised
    }

    /// The counters.
    pub fn stats(&self) -> LabelStats {
        self.stats
    }

    /// The track currently carrying marker `marker`'s label.
    pub fn track_of(&self, marker: usize) -> Option<u32> {
        self.track_of_label.get(marker).copied().flatten()
    }

    /// The subject's marker positions learned from the initialising static frame (world frame of that
    /// frame), with whether each was measured (`false`: the fitted template's position, the marker was
    /// missing). Empty before initialisation.
    pub fn subject_positions(&self) -> Vec<(Point3<f64>, bool)> {
        if !self.initialised {
            return Vec::new();
        }
        self.reference.iter().copied().zip(self.measured.iter().copied()).collect()
    }

    /// One frame of tracked points (track id, position). Until initialised, tries `label_static` on each
    /// frame; once a static frame labels, learns the subject's own marker positions per segment from it
    /// (its inter-marker distances), then keeps labels on track ids, re-labels new tracks after gaps
    /// (predicting each missing marker from the labelled markers of its segment: Kabsch with 3+, fewer
    /// with the learned distances), and detects swaps (two labelled tracks that fit their segments
    /// better exchanged). Returns, per input point, its marker index. Points with a non-finite
    /// coordinate, or the tracker's invalid id (`u32::MAX`), are never labelled; a track id given twice
    /// in one frame labels its first point only.
    pub fn update(&mut self, frame: u64, points: &[(u32, Point3<f64>)]) -> Vec<Option<usize>> {
        self.stats.frames += 1;
        let mut out = vec![None; points.len()];
        if self.error.is_some() {
            return out;
        }
        let usable: Vec<bool> = {
            let mut seen = std::collections::HashSet::new();
            points
                .iter()
                .map(|(id, p)| *id != u32::MAX && p.coords.iter().all(|v| v.is_finite()) && seen.insert(*id))
                .collect()
        };
        let n = self.template.len();
        self.current.iter_mut().for_each(|c| *c = None);
        if !self.initialised {
            self.stats.static_attempts += 1;
            let pts: Vec<Point3<f64>> = points
                .iter()
                .zip(&usable)
                .map(|((_, p), &u)| if u { *p } else { Point3::new(f64::NAN, 0.0, 0.0) })
                .collect();
            let Ok(sl) = label_static(&self.template, &pts, &self.params) else {
                return out;
            };
            self.initialise(points, &sl);
        } else {
            for (i, (id, _)) in points.iter().enumerate() {
                if !usable[i] {
                    continue;
                }
                if let Some(&k) = self.label_of_track.get(id) {
                    if self.current[k].is_none() {
                        self.current[k] = Some(i);
                    }
                }
            }
            let rejected = self.verify_returning(frame, points);
            self.check_consistency(points);
            self.relabel(frame, points, &usable, &rejected);
        }
        // Bookkeeping: last sightings, the history, the learned distances.
        let slot = (frame % HISTORY_FRAMES as u64) as usize;
        self.history[slot].0 = frame;
        for k in 0..n {
            let p = self.current[k].map(|i| points[i].1);
            self.history[slot].1[k] = p;
            if let (Some(i), Some(p)) = (self.current[k], p) {
                out[i] = Some(k);
                self.last_seen[k] = Some((frame, p));
                for j in (k + 1)..n {
                    if let Some(q) = self.current[j].map(|pi| points[pi].1) {
                        let d = (p - q).norm();
                        let st = &mut self.pair_stats[k * n + j];
                        st.0 = st.0.saturating_add(1);
                        let delta = d - st.1;
                        st.1 += delta / f64::from(st.0);
                        st.2 += delta * (d - st.1);
                    }
                }
            }
        }
        self.stats.frames_labelled += 1;
        self.stats.unlabelled_points += out.iter().zip(&usable).filter(|(o, &u)| u && o.is_none()).count() as u64;
        out
    }

    fn initialise(&mut self, points: &[(u32, Point3<f64>)], sl: &StaticLabelling) {
        let n = self.template.len();
        for k in 0..n {
            let q = sl.world_from_template * Point3::from(self.template.positions_m[k] * sl.scale);
            self.reference[k] = q;
            self.measured[k] = false;
        }
        for (i, k) in sl.assignment.iter().enumerate() {
            if let Some(k) = *k {
                let (id, p) = points[i];
                self.reference[k] = p;
                self.measured[k] = true;
                self.bind(k, id);
                self.current[k] = Some(i);
            }
        }
        self.initialised = true;
    }

    fn bind(&mut self, k: usize, id: u32) {
        if let Some(old) = self.track_of_label[k].take() {
            self.label_of_track.remove(&old);
        }
        if let Some(other) = self.label_of_track.insert(id, k) {
            if other != k {
                self.track_of_label[other] = None;
            }
        }
        self.track_of_label[k] = Some(id);
    }

    fn unbind(&mut self, k: usize) {
        if let Some(old) = self.track_of_label[k].take() {
            self.label_of_track.remove(&old);
        }
        self.current[k] = None;
    }

    fn ref_distance(&self, a: usize, b: usize) -> f64 {
        (self.reference[a] - self.reference[b]).norm()
    }

    /// Deviations of marker `k` placed at `p` from its learned distances to the present mates, with
    /// the position of each mate from `pos`.
    fn deviations(&self, k: usize, p: &Point3<f64>, pos: impl Fn(usize) -> Option<Point3<f64>>) -> Vec<f64> {
        self.mates[k]
            .iter()
            .filter_map(|&q| pos(q).map(|pq| ((p - pq).norm() - self.ref_distance(k, q)).abs()))
            .collect()
    }

    /// Labels whose track was missing in the frame before and is back: the tracker gave it a point
    /// through a gate widened by the gap, which near a crossing can be a neighbour's. Such a label stays
    /// only if its point fits the present mates that did not come back with it within the pin
    /// tolerance (as a point labelled without a prediction must); otherwise it is taken off, and the
    /// pair (marker, point) is returned so the re-labelling of this frame does not give it back.
    fn verify_returning(&mut self, frame: u64, points: &[(u32, Point3<f64>)]) -> Vec<(usize, usize)> {
        let n = self.template.len();
        let back = |k: usize| self.last_seen[k].is_some_and(|(f, _)| f.saturating_add(1) < frame);
        let returning: Vec<usize> = (0..n).filter(|&k| self.current[k].is_some() && back(k)).collect();
        if returning.is_empty() {
            return Vec::new();
        }
        let tol = PIN_TOLERANCE_OF_RIGID * self.params.rigid_tolerance_m;
        let cur = self.current.clone();
        let steady = |q: usize| if returning.contains(&q) { None } else { cur[q].map(|i| points[i].1) };
        let mut rejected = Vec::new();
        for &k in &returning {
            let Some(i) = cur[k] else { continue };
            if self.deviations(k, &points[i].1, steady).iter().any(|d| *d > tol) {
                self.unbind(k);
                self.inconsistent[k] = 0;
                self.stats.labels_dropped += 1;
                self.stats.returns_rejected += 1;
                rejected.push((k, i));
            }
        }
        rejected
    }

    fn check_consistency(&mut self, points: &[(u32, Point3<f64>)]) {
        let tol = self.params.rigid_tolerance_m;
        let n = self.template.len();
        let cur = self.current.clone();
        let pos = |q: usize| cur[q].map(|i| points[i].1);
        // Suspects: labelled markers that the majority of their present mates contradict.
        let mut suspects: Vec<usize> = Vec::new();
        for k in 0..n {
            let Some(p) = pos(k) else { continue };
            let dev = self.deviations(k, &p, pos);
            let bad = dev.iter().filter(|d| **d > tol).count();
            if bad > 0 && bad * 2 >= dev.len() {
                suspects.push(k);
            }
        }
        if suspects.is_empty() {
            self.inconsistent.iter_mut().for_each(|c| *c = 0);
            return;
        }
        // Swaps: pairs of a suspect and any labelled marker (the other of a swapped pair may still look
        // consistent while the two are close) whose exchange leaves both consistent with every present
        // mate and lowers the squared error, best first.
        let cap = 0.1f64;
        let err = |dev: &[f64]| dev.iter().map(|d| d.min(cap).powi(2)).sum::<f64>();
        let mut swaps: Vec<(f64, usize, usize)> = Vec::new();
        let is_suspect = {
            let mut v = vec![false; n];
            suspects.iter().for_each(|&k| v[k] = true);
            v
        };
        for &a in &suspects {
            // The partner: any labelled marker (a suspect pair counted once).
            for (b, &b_suspect) in is_suspect.iter().enumerate() {
                if b == a || (b_suspect && b < a) {
                    continue;
                }
                let (Some(pa), Some(pb)) = (pos(a), pos(b)) else { continue };
                let swapped = |q: usize| {
                    if q == a {
                        Some(pb)
                    } else if q == b {
                        Some(pa)
                    } else {
                        pos(q)
                    }
                };
                let before = err(&self.deviations(a, &pa, pos)) + err(&self.deviations(b, &pb, pos));
                let da = self.deviations(a, &pb, swapped);
                let db = self.deviations(b, &pa, swapped);
                if da.is_empty() || db.is_empty() || da.iter().chain(&db).any(|d| *d > tol) {
                    continue;
                }
                let gain = before - err(&da) - err(&db);
                if gain >= self.params.swap_margin_m.powi(2) {
                    swaps.push((gain, a, b));
                }
            }
        }
        swaps.sort_by(|x, y| y.0.total_cmp(&x.0));
        let mut done = vec![false; n];
        for (_, a, b) in swaps {
            if done[a] || done[b] {
                continue;
            }
            done[a] = true;
            done[b] = true;
            let (ia, ib) = (self.current[a], self.current[b]);
            let (Some(ia), Some(ib)) = (ia, ib) else { continue };
            let (ida, idb) = (points[ia].0, points[ib].0);
            self.label_of_track.insert(ida, b);
            self.label_of_track.insert(idb, a);
            self.track_of_label[a] = Some(idb);
            self.track_of_label[b] = Some(ida);
            self.current[a] = Some(ib);
            self.current[b] = Some(ia);
            self.stats.swaps_fixed += 1;
        }
        // What is still inconsistent.
        let cur = self.current.clone();
        let pos = |q: usize| cur[q].map(|i| points[i].1);
        let mut drop = Vec::new();
        for k in 0..n {
            let Some(p) = pos(k) else {
                self.inconsistent[k] = 0;
                continue;
            };
            let dev = self.deviations(k, &p, pos);
            let bad = dev.iter().filter(|d| **d > tol).count();
            if bad == 0 {
                self.inconsistent[k] = 0;
                continue;
            }
            // The mates that contradict k: do they agree among themselves?
            let present: Vec<usize> = self.mates[k].iter().copied().filter(|&q| cur[q].is_some()).collect();
            let mates_agree = present.len() >= 2
                && present.iter().all(|&q| {
                    let pq = pos(q).unwrap_or(p);
                    self.deviations(q, &pq, |r| if r == k { None } else { pos(r) }).iter().all(|d| *d <= tol)
                });
            if mates_agree {
                drop.push(k);
            } else {
                self.inconsistent[k] += 1;
                if self.inconsistent[k] >= self.params.drop_after_frames {
                    drop.push(k);
                }
            }
        }
        for k in drop {
            self.unbind(k);
            self.inconsistent[k] = 0;
            self.stats.labels_dropped += 1;
        }
    }

    /// Predicted position of missing marker `k` this frame.
    fn predict(&self, k: usize, points: &[(u32, Point3<f64>)]) -> Option<Prediction> {
        let pos = |q: usize| self.current[q].map(|i| points[i].1);
        // Rigid: 3+ measured mates present.
        let (src, dst): (Vec<Point3<f64>>, Vec<Point3<f64>>) = self.mates[k]
            .iter()
            .filter(|&&q| self.measured[q])
            .filter_map(|&q| pos(q).map(|p| (self.reference[q], p)))
            .unzip();
        if src.len() >= 3 {
            if let Some(t) = rigid_fit(&src, &dst) {
                return Some(Prediction { position: t * self.reference[k], gate: self.params.relabel_gate_m });
            }
        }
        // Local: its own last position moved with the markers most rigidly tied to it (learned
        // distances), from the frame it was last seen to now.
        let (seen, last) = self.last_seen[k]?;
        let (then_frame, then) = self.history.get((seen % HISTORY_FRAMES as u64) as usize)?;
        if *then_frame != seen {
            return None;
        }
        let n = self.template.len();
        let tol = self.params.rigid_tolerance_m;
        let mut ties: Vec<(f64, usize)> = (0..n)
            .filter(|&j| j != k)
            .filter_map(|j| {
                let (a, b) = if j < k { (j, k) } else { (k, j) };
                let (count, _, m2) = self.pair_stats[a * n + b];
                let sd = (m2 / f64::from(count.max(1))).sqrt();
                (count >= MIN_PAIR_FRAMES && sd <= 2.0 * tol && then[j].is_some() && pos(j).is_some())
                    .then_some((sd, j))
            })
            .collect();
        ties.sort_by(|a, b| a.0.total_cmp(&b.0));
        ties.truncate(self.params.neighbours);
        let (mut src, mut dst): (Vec<Point3<f64>>, Vec<Point3<f64>>) =
            ties.iter().filter_map(|&(_, j)| Some((then[j]?, pos(j)?))).unzip();
        // Kabsch over the ties, dropping the least rigid while the neighbourhood did not move rigidly
        // (its motion then says little about the marker's).
        while src.len() >= 3 {
            if let Some(t) = rigid_fit(&src, &dst) {
                let rms = (src.iter().zip(&dst).map(|(s, d)| (t * s - d).norm_squared()).sum::<f64>()
                    / src.len() as f64)
                    .sqrt();
                if rms <= tol {
                    return Some(Prediction { position: t * last, gate: self.params.local_gate_m });
                }
            }
            src.pop();
            dst.pop();
        }
        if src.len() == 2 {
            // Two ties: the rotation is known but for the roll about their axis; take the shortest arc
            // (the distances to the mates, checked by the caller, constrain the roll).
            let (u, v) = (src[1] - src[0], dst[1] - dst[0]);
            if ((u.norm() - v.norm()).abs() > tol) || u.norm() < 1e-3 {
                return None;
            }
            let r = UnitQuaternion::rotation_between(&u, &v).unwrap_or_else(UnitQuaternion::identity);
            let position = dst[0] + r * (last - src[0]);
            return Some(Prediction { position, gate: self.params.local_gate_m });
        }
        None
    }

    /// Segments with no marker labelled this frame and 3+ measured markers: look for their shape (the
    /// learned distances of three of their markers) among the unlabelled points near where the
    /// segment was last seen; a unique match predicts every marker of the segment (Kabsch).
    fn find_missing_segments(
        &self,
        frame: u64,
        points: &[(u32, Point3<f64>)],
        missing: &[usize],
        unlabelled: &[usize],
        preds: &mut [Option<Prediction>],
    ) {
        let tol = self.params.rigid_tolerance_m;
        let mut done: Vec<usize> = Vec::new();
        for &k in missing {
            let seg = self.template.segments[k];
            if done.contains(&seg) {
                continue;
            }
            done.push(seg);
            if self.mates[k].iter().any(|&q| self.current[q].is_some()) {
                continue;
            }
            let members: Vec<usize> =
                std::iter::once(k).chain(self.mates[k].iter().copied()).filter(|&q| self.measured[q]).collect();
            if members.len() < 3 {
                continue;
            }
            let (a, b, c) = (members[0], members[1], members[2]);
            let Some((seen, last)) = self.last_seen[a] else { continue };
            // Where the segment can be: within 0.5 m of its last sighting, plus 2 cm per frame since
            // (2.4 m/s at 120 Hz).
            let reach = 0.5 + 0.02 * frame.saturating_sub(seen) as f64;
            let (dab, dac, dbc) = (self.ref_distance(a, b), self.ref_distance(a, c), self.ref_distance(b, c));
            let mut found: Option<[usize; 3]> = None;
            let mut matches = 0usize;
            for &ia in unlabelled {
                let pa = points[ia].1;
                if (pa - last).norm() > reach {
                    continue;
                }
                for &ib in unlabelled {
                    let pb = points[ib].1;
                    if ib == ia || ((pa - pb).norm() - dab).abs() > tol {
                        continue;
                    }
                    for &ic in unlabelled {
                        let pc = points[ic].1;
                        if ic == ia
                            || ic == ib
                            || ((pa - pc).norm() - dac).abs() > tol
                            || ((pb - pc).norm() - dbc).abs() > tol
                        {
                            continue;
                        }
                        matches += 1;
                        found = Some([ia, ib, ic]);
                    }
                }
            }
            // Only a unique match: a second one (a symmetric triangle, ghost points) is no evidence.
            let (1, Some(idx)) = (matches, found) else { continue };
            let src = [self.reference[a], self.reference[b], self.reference[c]];
            let dst = idx.map(|i| points[i].1);
            let Some(t) = rigid_fit(&src, &dst) else { continue };
            for (mi, &m) in missing.iter().enumerate() {
                if self.template.segments[m] == seg {
                    preds[mi] = Some(Prediction { position: t * self.reference[m], gate: self.params.relabel_gate_m });
                }
            }
        }
    }

    /// Per missing marker, the unlabelled point its segment pins down, if one does: the only
    /// unlabelled point at the learned distance (within half [`LabelParams::rigid_tolerance_m`]) from
    /// each of two or more present mates, and no other missing marker's pinned point. Two mates leave
    /// a circle of places, so this is evidence only when unique; it needs no prediction, so it labels
    /// a marker whose last sighting is stale or was a wrongly labelled point (after a tracker swap).
    fn pins(
        &self,
        missing: &[usize],
        unlabelled: &[usize],
        points: &[(u32, Point3<f64>)],
        pos: impl Fn(usize) -> Option<Point3<f64>> + Copy,
    ) -> Vec<Option<usize>> {
        let tol = PIN_TOLERANCE_OF_RIGID * self.params.rigid_tolerance_m;
        let mut per_point = vec![0u32; unlabelled.len()];
        let mut pins: Vec<Option<usize>> = missing
            .iter()
            .map(|&k| {
                if self.mates[k].iter().filter(|&&q| pos(q).is_some()).count() < 2 {
                    return None;
                }
                let mut found = None;
                for (ui, &i) in unlabelled.iter().enumerate() {
                    if self.deviations(k, &points[i].1, pos).iter().all(|d| *d <= tol) {
                        if found.is_some() {
                            return None;
                        }
                        found = Some(ui);
                    }
                }
                if let Some(ui) = found {
                    per_point[ui] += 1;
                }
                found
            })
            .collect();
        for pin in &mut pins {
            if pin.is_some_and(|ui| per_point[ui] > 1) {
                *pin = None;
            }
        }
        pins
    }

    fn relabel(&mut self, frame: u64, points: &[(u32, Point3<f64>)], usable: &[bool], rejected: &[(usize, usize)]) {
        let n = self.template.len();
        let missing: Vec<usize> = (0..n).filter(|&k| self.current[k].is_none()).collect();
        if missing.is_empty() {
            return;
        }
        let unlabelled: Vec<usize> =
            (0..points.len()).filter(|&i| usable[i] && !self.label_of_track.contains_key(&points[i].0)).collect();
        if unlabelled.is_empty() {
            return;
        }
        let mut preds: Vec<Option<Prediction>> = missing.iter().map(|&k| self.predict(k, points)).collect();
        self.find_missing_segments(frame, points, &missing, &unlabelled, &mut preds);
        let tol = self.params.rigid_tolerance_m;
        let cur = self.current.clone();
        let pos = |q: usize| cur[q].map(|i| points[i].1);
        let worst_gate = self.params.relabel_gate_m.max(self.params.local_gate_m);
        let pins = self.pins(&missing, &unlabelled, points, pos);
        // A pinned pair costs as much as a prediction's near miss: a prediction that agrees wins.
        let pin_cost = (PIN_COST_OF_GATE * worst_gate).powi(2);
        let choice = assign_with_none(missing.len(), unlabelled.len(), worst_gate * worst_gate, |mi, ui| {
            let p = points[unlabelled[ui]].1;
            let k = missing[mi];
            if rejected.contains(&(k, unlabelled[ui])) || self.deviations(k, &p, pos).iter().any(|d| *d > tol) {
                return None;
            }
            if let Some(pred) = preds[mi] {
                let d2 = (p - pred.position).norm_squared();
                if d2 <= pred.gate * pred.gate {
                    return Some(d2);
                }
            }
            (pins[mi] == Some(ui)).then_some(pin_cost)
        });
        for (mi, c) in choice.into_iter().enumerate() {
            let Some(ui) = c else { continue };
            let k = missing[mi];
            let i = unlabelled[ui];
            self.bind(k, points[i].0);
            self.current[k] = Some(i);
            self.stats.relabels += 1;
        }
        // Markers only known from the template: measure them once 3+ measured mates are present.
        for &k in &missing {
            if self.measured[k] || self.current[k].is_none() {
                continue;
            }
            let cur = self.current.clone();
            let (src, dst): (Vec<Point3<f64>>, Vec<Point3<f64>>) = self.mates[k]
                .iter()
                .filter(|&&q| self.measured[q])
                .filter_map(|&q| cur[q].map(|i| (self.reference[q], points[i].1)))
                .unzip();
            if let (Some(t), Some(i)) = (rigid_fit(&src, &dst), cur[k]) {
                self.reference[k] = t.inverse() * points[i].1;
                self.measured[k] = true;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::{Tracker, TrackerParams};
    use rand::seq::SliceRandom;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};
    use rand_pcg::Pcg64;

    /// A 24-marker stick figure in a T-pose (origin on the floor under the pelvis): pelvis, chest and
    /// head with 4 markers each, arms and legs with 3, left/right asymmetries (RBAK-like, different
    /// heights) so no heading but one fits.
    fn figure() -> LabelTemplate {
        let segs: [(usize, [f64; 3]); 24] = [
            (0, [0.06, 0.12, 1.0]),
            (0, [0.06, -0.12, 1.0]),
            (0, [-0.08, 0.05, 1.05]),
            (0, [-0.08, -0.05, 1.05]),
            (1, [-0.1, 0.0, 1.45]),
            (1, [0.1, 0.0, 1.4]),
            (1, [-0.1, -0.08, 1.3]),
            (1, [0.1, 0.0, 1.25]),
            (2, [0.08, 0.06, 1.65]),
            (2, [0.08, -0.06, 1.65]),
            (2, [-0.08, 0.06, 1.65]),
            (2, [-0.08, -0.06, 1.62]),
            (3, [0.0, 0.4, 1.5]),
            (3, [0.0, 0.6, 1.5]),
            (3, [0.03, 0.7, 1.45]),
            (4, [0.0, -0.38, 1.5]),
            (4, [0.0, -0.6, 1.5]),
            (4, [-0.03, -0.7, 1.45]),
            (5, [0.0, 0.1, 0.5]),
            (5, [0.02, 0.12, 0.3]),
            (5, [0.15, 0.1, 0.03]),
            (6, [0.0, -0.1, 0.55]),
            (6, [0.02, -0.12, 0.3]),
            (6, [0.15, -0.1, 0.03]),
        ];
        LabelTemplate {
            names: (0..segs.len()).map(|i| format!("M{i}")).collect(),
            segments: segs.iter().map(|s| s.0).collect(),
            positions_m: segs.iter().map(|s| Vector3::new(s.1[0], s.1[1], s.1[2])).collect(),
        }
    }

    fn place(a: &Vector3<f64>, yaw: f64, scale: f64, t: Vector3<f64>) -> Point3<f64> {
        Placement { yaw, scale, t }.apply(a)
    }

    /// Kabsch recovers a rigid motion exactly (1e-12 m: double round-off) and refuses collinear points.
    #[test]
    fn rigid_fit_recovers_motion() {
        let src = [Point3::new(0.0, 0.0, 0.0), Point3::new(0.1, 0.0, 0.0), Point3::new(0.0, 0.2, 0.05)];
        let motion =
            Isometry3::from_parts(Translation3::new(1.0, -2.0, 0.5), UnitQuaternion::from_euler_angles(0.3, -1.2, 2.5));
        let dst: Vec<Point3<f64>> = src.iter().map(|p| motion * p).collect();
        let got = rigid_fit(&src, &dst).unwrap();
        for p in &src {
            assert!((got * p - motion * p).norm() < 1e-12);
        }
        let line = [Point3::new(0.0, 0.0, 0.0), Point3::new(0.1, 0.0, 0.0), Point3::new(0.2, 0.0, 0.0)];
        assert!(rigid_fit(&line, &line).is_none());
        assert!(rigid_fit(&src[..2], &dst[..2]).is_none());
    }

    /// The yaw + scale + translation fit is exact on exact data (1e-12).
    #[test]
    fn placement_fit_is_exact() {
        let tpl = figure();
        let truth = Placement { yaw: 2.2, scale: 1.13, t: Vector3::new(0.7, -1.1, 0.004) };
        let pairs: Vec<(Vector3<f64>, Point3<f64>)> = tpl.positions_m.iter().map(|a| (*a, truth.apply(a))).collect();
        let got = fit_placement(&pairs, (0.0, f64::INFINITY)).unwrap();
        assert!((got.yaw - truth.yaw).abs() < 1e-12 && (got.scale - truth.scale).abs() < 1e-12);
        assert!((got.t - truth.t).norm() < 1e-12);
    }

    /// The stick figure anywhere, any heading, scale 0.82..1.18, 0.5 mm noise per axis, 0-2 missing,
    /// 0-2 false points: all 100 seeded trials label every point right.
    #[test]
    fn static_labelling_of_the_figure() {
        let tpl = figure();
        let params = LabelParams::default();
        let mut rng = Pcg64::seed_from_u64(2);
        let noise = Normal::new(0.0, 0.0005).unwrap();
        for trial in 0..100 {
            let (yaw, scale) = (rng.gen_range(0.0..TAU), rng.gen_range(0.82..1.18));
            let t = Vector3::new(rng.gen_range(-2.0..2.0), rng.gen_range(-2.0..2.0), 0.0);
            let mut pts: Vec<(Point3<f64>, Option<usize>)> = tpl
                .positions_m
                .iter()
                .enumerate()
                .map(|(k, a)| {
                    let n = Vector3::new(noise.sample(&mut rng), noise.sample(&mut rng), noise.sample(&mut rng));
                    (place(a, yaw, scale, t) + n, Some(k))
                })
                .collect();
            for _ in 0..rng.gen_range(0..=2) {
                let i = rng.gen_range(0..pts.len());
                pts.remove(i);
            }
            for _ in 0..rng.gen_range(0..=2) {
                let p = Point3::new(
                    t.x + rng.gen_range(-1.0..1.0),
                    t.y + rng.gen_range(-1.0..1.0),
                    rng.gen_range(0.0..2.0),
                );
                pts.push((p, None));
            }
            pts.shuffle(&mut rng);
            let points: Vec<Point3<f64>> = pts.iter().map(|p| p.0).collect();
            let got = label_static(&tpl, &points, &params).unwrap_or_else(|e| panic!("trial {trial}: {e}"));
            let truth: Vec<Option<usize>> = pts.iter().map(|p| p.1).collect();
            assert_eq!(got.assignment, truth, "trial {trial}");
            // 0.5 mm per axis through a 5-parameter fit of ~23 points: scale error far below 1 %.
            assert!((got.scale - scale).abs() < 0.005, "trial {trial}: scale {} vs {scale}", got.scale);
        }
    }

    /// A set symmetric under a half turn (a single rigid body with every marker's mirror image through
    /// the vertical axis present) fits two headings equally: refused as ambiguous. Bad inputs are
    /// refused with their own errors.
    #[test]
    fn ambiguity_and_bad_inputs_are_refused() {
        let half: [[f64; 3]; 4] = [[0.1, 0.2, 1.0], [0.3, -0.1, 1.2], [0.05, 0.35, 0.4], [0.2, 0.1, 1.6]];
        let mut positions: Vec<Vector3<f64>> = half.iter().map(|p| Vector3::new(p[0], p[1], p[2])).collect();
        positions.extend(half.iter().map(|p| Vector3::new(-p[0], -p[1], p[2])));
        let sym = LabelTemplate {
            names: (0..8).map(|i| format!("S{i}")).collect(),
            segments: vec![0; 8],
            positions_m: positions.clone(),
        };
        let points: Vec<Point3<f64>> =
            positions.iter().map(|a| place(a, 0.4, 1.0, Vector3::new(0.5, 0.2, 0.0))).collect();
        let err = label_static(&sym, &points, &LabelParams::default()).unwrap_err();
        assert!(matches!(err, LabelError::Ambiguous { .. }), "{err}");

        let tpl = figure();
        let pts: Vec<Point3<f64>> = tpl.positions_m.iter().map(|a| Point3::from(*a)).collect();
        let bad_params = LabelParams { static_gate_m: -1.0, ..Default::default() };
        assert!(matches!(label_static(&tpl, &pts, &bad_params), Err(LabelError::InvalidParams(_))));
        let bad_scale = LabelParams { min_scale: 1.1, ..Default::default() };
        assert!(matches!(label_static(&tpl, &pts, &bad_scale), Err(LabelError::InvalidParams(_))));
        let mut dup = tpl.clone();
        dup.names[3] = "M0".into();
        assert!(matches!(label_static(&dup, &pts, &LabelParams::default()), Err(LabelError::InvalidTemplate(_))));
        let mut nan = tpl.clone();
        nan.positions_m[2].x = f64::NAN;
        assert!(matches!(label_static(&nan, &pts, &LabelParams::default()), Err(LabelError::InvalidTemplate(_))));
        // Random points in a box are no T-pose.
        let mut rng = Pcg64::seed_from_u64(3);
        let junk: Vec<Point3<f64>> = (0..30)
            .map(|_| Point3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), rng.gen_range(0.0..2.0)))
            .collect();
        let err = label_static(&tpl, &junk, &LabelParams::default()).unwrap_err();
        assert!(matches!(err, LabelError::NotATPose { .. }), "{err}");
        // Twice the size is out of the scale range.
        let big: Vec<Point3<f64>> = tpl.positions_m.iter().map(|a| place(a, 0.0, 2.0, Vector3::zeros())).collect();
        assert!(label_static(&tpl, &big, &LabelParams::default()).is_err());
        // A labeller with a bad template labels nothing and says why.
        let mut l = Labeller::new(dup, LabelParams::default());
        assert!(l.error().is_some());
        assert_eq!(l.update(0, &[(0, Point3::origin())]), vec![None]);
    }

    /// The figure stands in its T-pose, then the left arm (segment 3, rigid) sweeps down so that its
    /// marker M12 passes 3 mm from the left leg's M18 at 1 m/s; at the closest approach the track ids
    /// of the two points are exchanged (what a tracker does when two markers pass close). The labeller
    /// exchanges the labels back as soon as the two points are farther apart than the rigid tolerance
    /// allows to tell, and labels are right in every other frame.
    #[test]
    fn swapped_tracks_are_fixed() {
        let tpl = figure();
        let params = LabelParams::default();
        let mut labeller = Labeller::new(tpl.clone(), params);
        let rate = 120.0;
        // The arm's path: a rigid translation taking M12 from its T-pose place past M18 (+3 mm in x).
        let start = tpl.positions_m[12];
        let target = tpl.positions_m[18] + Vector3::new(0.003, 0.0, 0.0);
        let dir = (target - start).normalize();
        let len = (target - start).norm();
        let closest_frame = (len / 1.0 * rate).round() as u64 + 20;
        let mut wrong_frames = 0;
        let mut close_frames = 0;
        for f in 0..(closest_frame + 60) {
            let travel = if f < 20 { 0.0 } else { (f - 20) as f64 / rate };
            let shift = dir * travel;
            let pts: Vec<Point3<f64>> = tpl
                .positions_m
                .iter()
                .enumerate()
                .map(|(k, a)| Point3::from(if tpl.segments[k] == 3 { a + shift } else { *a }))
                .collect();
            let mut ids: Vec<u32> = (0..pts.len() as u32).collect();
            if f >= closest_frame {
                ids.swap(12, 18);
            }
            let input: Vec<(u32, Point3<f64>)> = ids.iter().copied().zip(pts.iter().copied()).collect();
            let labels = labeller.update(f, &input);
            let gap = (pts[12] - pts[18]).norm();
            if gap < 2.0 * params.rigid_tolerance_m {
                close_frames += 1;
            }
            let right = labels.iter().enumerate().all(|(i, l)| *l == Some(i));
            if !right {
                wrong_frames += 1;
                assert!(gap < 2.0 * params.rigid_tolerance_m, "frame {f}: wrong labels with the points {gap} m apart");
            }
        }
        println!("swap: {wrong_frames} frames with wrong labels, {close_frames} frames with the two within 24 mm");
        assert_eq!(labeller.stats().swaps_fixed, 1);
        assert!(wrong_frames <= close_frames, "{wrong_frames} wrong frames");
        assert_eq!(labeller.stats().labels_dropped, 0);
    }

    /// A marker hidden for longer than the history (300 frames: no local prediction is left) while its
    /// segment moves comes back on a new track: its two present mates pin it, so it is labelled the
    /// frame it reappears, unless a second unlabelled point (the marker's place turned 180 degrees about
    /// the mates' axis: the same two distances) makes the pin ambiguous, when neither is labelled.
    #[test]
    fn a_marker_pinned_by_two_mates_is_relabelled_after_a_long_gap() {
        let tpl = figure();
        let mut labeller = Labeller::new(tpl.clone(), LabelParams::default());
        let pivot = tpl.positions_m[12];
        for f in 0..400u64 {
            let t = f as f64 / 120.0;
            let arm = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -0.8 * t);
            let pos = |k: usize| {
                let a = tpl.positions_m[k];
                Point3::from(if tpl.segments[k] == 3 { pivot + arm * (a - pivot) } else { a })
            };
            let mut input: Vec<(u32, Point3<f64>)> = Vec::new();
            let mut truth = Vec::new();
            for k in 0..tpl.len() {
                if k == 13 && (30..330).contains(&f) {
                    continue;
                }
                input.push((if k == 13 && f >= 330 { 1000 } else { k as u32 }, pos(k)));
                truth.push(Some(k));
            }
            if (330..340).contains(&f) {
                let (a, b) = (pos(12), pos(14));
                let axis = nalgebra::Unit::new_normalize(b - a);
                let turned = a + UnitQuaternion::from_axis_angle(&axis, std::f64::consts::PI) * (pos(13) - a);
                input.push((1001, turned));
                truth.push(None);
            }
            let labels = labeller.update(f, &input);
            let at = |id: u32| input.iter().position(|(i, _)| *i == id).map(|i| labels[i]);
            match f {
                330..=339 => {
                    assert_eq!(at(1000), Some(None), "frame {f}: ambiguous pin");
                    assert_eq!(at(1001), Some(None), "frame {f}: ambiguous pin");
                }
                340.. => assert_eq!(labels, truth, "frame {f}"),
                _ => assert_eq!(labels, truth, "frame {f}"),
            }
        }
        assert_eq!(labeller.stats().relabels, 1);
    }

    /// A marker's track comes back after a 4-frame gap on a point 9 mm from the marker (a neighbour's
    /// point the tracker's widened gate took): its distances to both mates are off by 8-9 mm, inside
    /// the consistency tolerance (12 mm) but not the pin tolerance (6 mm), so the label comes off and
    /// is not given back to that point; the marker's own point, on a new track the next frame, is.
    #[test]
    fn a_track_back_from_a_gap_on_a_neighbours_point_loses_its_label() {
        let tpl = figure();
        let mut labeller = Labeller::new(tpl.clone(), LabelParams::default());
        let m13 = Point3::from(tpl.positions_m[13]);
        let off = m13 + (tpl.positions_m[13] - tpl.positions_m[12]).normalize() * 0.009;
        let ref_d = |p: &Point3<f64>, k: usize| {
            ((p - Point3::from(tpl.positions_m[k])).norm() - (m13.coords - tpl.positions_m[k]).norm()).abs()
        };
        for k in [12, 14] {
            assert!(ref_d(&off, k) > 0.006 && ref_d(&off, k) < 0.012, "{k}: {}", ref_d(&off, k));
        }
        for f in 0..40u64 {
            let mut input: Vec<(u32, Point3<f64>)> = Vec::new();
            for (k, a) in tpl.positions_m.iter().enumerate() {
                let p = Point3::from(*a);
                match (k, f) {
                    (13, 20..=23) => {}
                    (13, 24) => input.push((13, off)),
                    (13, 25..) => input.push((500, p)),
                    _ => input.push((k as u32, p)),
                }
            }
            let labels = labeller.update(f, &input);
            let at = |id: u32| input.iter().position(|(i, _)| *i == id).map(|i| labels[i]);
            match f {
                24 => assert_eq!(at(13), Some(None), "the returning track keeps no label"),
                25.. => assert_eq!(at(500), Some(Some(13)), "frame {f}"),
                _ => {}
            }
        }
        assert_eq!(labeller.stats().returns_rejected, 1);
        assert_eq!(labeller.stats().relabels, 1);
    }

    /// A marker hidden for 40 frames (its track retired by the real tracker) comes back on a new track
    /// and is re-labelled the frame it reappears; a false point appearing 10 cm from it never gets a
    /// label. The figure walks forward at 1 m/s and the arm segment rotates meanwhile.
    #[test]
    fn reappearing_marker_is_relabelled_and_a_new_point_is_not() {
        let tpl = figure();
        let mut labeller = Labeller::new(tpl.clone(), LabelParams::default());
        let mut tracker = Tracker::new(TrackerParams::default(), 120.0);
        let pivot = tpl.positions_m[12];
        for f in 0..200u64 {
            let t = f as f64 / 120.0;
            let fwd = Vector3::new(t, 0.0, 0.0);
            let arm = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -0.8 * t);
            let mut truth = Vec::new();
            let mut pts = Vec::new();
            for (k, a) in tpl.positions_m.iter().enumerate() {
                let p = if tpl.segments[k] == 3 { pivot + arm * (a - pivot) } else { *a } + fwd;
                if k == 13 && (60..100).contains(&f) {
                    continue;
                }
                truth.push(Some(k));
                pts.push(Point3::from(p));
            }
            if f >= 120 {
                // Moves with the body, 10 cm beside M20's place.
                truth.push(None);
                pts.push(Point3::from(tpl.positions_m[20] + fwd + Vector3::new(0.0, 0.1, 0.0)));
            }
            let ids = tracker.update(f, &pts);
            let input: Vec<(u32, Point3<f64>)> = ids.into_iter().zip(pts.iter().copied()).collect();
            let labels = labeller.update(f, &input);
            assert_eq!(labels, truth, "frame {f}");
        }
        assert_eq!(labeller.stats().relabels, 1);
        assert!(labeller.is_initialised());
        assert_eq!(labeller.stats().static_attempts, 1);
    }
}
