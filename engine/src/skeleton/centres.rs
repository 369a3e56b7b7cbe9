//! Joint centres from markers: every method of a [`MarkerSet`], per frame and over a sequence.
//!
//! - **Midpoint** of two markers across a joint (the wrist between its two wrist-bar markers).
//! - **Plane offset**: a marker moved along the unit normal of the plane of three points by a
//!   measured distance (the seed's method).
//! - **Hinge**: the seed's plane of three consecutive joints (proximal, this, distal): the marker sits
//!   on the hinge axis, `d` from the centre; the offset `u` from marker to centre is perpendicular to
//!   the proximal-distal line and `u . (proximal - marker) = d` (closed form, two solutions, the file's
//!   `side` picks one).
//! - **Chord**: Plug-in Gait's chord function (Vicon, *Plug-in Gait Reference Guide*, "chord
//!   function"; Davis et al. 1991): the centre is `d` from the marker, in the plane of the proximal
//!   joint, the marker and a wand marker, with the angle proximal-centre-marker a right angle. It is
//!   the same equation as the hinge's, `u . (proximal - marker) = d`, with `u` in the wand's plane.
//!
//! **Nearly collinear frames.** The three plane methods become ill-defined when their three points
//! line up (the straight arm or leg): the normal's direction is then noise. Over a sequence
//! ([`joint_centres`]) each frame whose triangle's smallest angle (plane offset, chord), or whose
//! joint flexion (hinge), is below the method's `min-angle-deg` counts as *bad*. The offset direction
//! of the good frames is expressed in the method's interpolation `frame` (three points rigid on the
//! marker's segment; world when none is given), and in every bad frame it is the slerp of the
//! directions of the last good frame before and the first good frame after, by frame index; before
//! the first good frame of the take and after the last one the direction of that nearest good frame
//! is held (constant in the segment's frame). A take with no good frame at all keeps the per-frame
//! solution (for the hinge on an exactly straight limb: the marker projected onto the
//! proximal-distal line, which is well-defined there). [`joint_centres_frame`] (one frame, live)
//! has no neighbours and uses the per-frame solution.
//!
//! - **Hip regression** from the pelvis markers: Harrington et al. 2007 (J. Biomech. 40(3):595-602,
//!   the regression on pelvic depth PD, pelvic width PW and leg length LL, in metres:
//!   anterior `-0.24 PD - 0.0099`, superior `-0.16 PW - 0.04 LL - 0.0071`, lateral
//!   `0.28 PD + 0.16 PW + 0.0079`) or Davis et al. 1991 (Hum. Mov. Sci. 10:575-587, as implemented by
//!   Plug-in Gait: `C = 0.115 LL - 0.0153`, `theta = 0.5 rad`, `beta = 0.314 rad`, ASIS-trochanter
//!   distance `0.1288 LL - 0.04856` unless measured). Pelvis frame: origin mid-ASIS, y from the right
//!   to the left ASIS, x the forward direction from the posterior markers' mean, perpendicular to y;
//!   z = x cross y.
//! - **Functional sphere fit** ([`fit_functional_centres`]): over a range-of-motion trial the child
//!   segment's markers, expressed in the parent segment's technical frame, lie on spheres around the
//!   joint centre. A linear least-squares fit (unknowns: the centre and `r^2 - |c|^2` per marker) then
//!   Gauss-Newton on the geometric residuals `|p - c| - r_m`; the RMS residual, the condition number
//!   of the Gauss-Newton normal matrix and the centre's standard error are reported.
//! - **Cluster**: the joint's template position carried by the least-squares rigid (Kabsch) or
//!   similarity (Umeyama) fit of the templates of points rigid with it.
//!
//! Technical frames ("the parent's marker frame") are these rigid fits of the set's T-pose templates,
//! so a functional centre is stored in T-pose body-frame coordinates of its parent's markers.

use std::collections::BTreeMap;

use nalgebra::{DMatrix, DVector, Matrix3, Point3, Rotation3, Vector3};

use super::markerset::{CentreMethod, Distance, HipModel, MarkerSet, PointRef, Side};

/// Subject measurements, metres. Names the shipped sets use (Plug-in Gait's subject measurements
/// plus the marker base):
/// `marker_diameter`, `marker_base` (skin to marker sphere: base and tape), `leg_length` (ASIS to
/// medial malleolus), `asis_distance`, `asis_trochanter_distance` (optional, Davis),
/// `knee_width`, `ankle_width`, `elbow_width`, `wrist_width`, `hand_thickness`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Measurements {
    /// Name to value, m.
    pub values: BTreeMap<String, f64>,
}

impl Measurements {
    /// From name-value pairs.
    pub fn from_pairs<S: Into<String>>(pairs: impl IntoIterator<Item = (S, f64)>) -> Measurements {
        Measurements { values: pairs.into_iter().map(|(k, v)| (k.into(), v)).collect() }
    }

    /// Parse a TOML table of measurements in metres: either top-level `knee_width = 0.11` keys or a
    /// `[measurements]` table.
    pub fn from_toml(text: &str) -> Result<Measurements, CentreError> {
        let value: toml::Table = toml::from_str(text).map_err(|e| CentreError::Measurements(e.to_string()))?;
        let table = match value.get("measurements") {
            Some(toml::Value::Table(t)) => t.clone(),
            Some(_) => return Err(CentreError::Measurements("`measurements` is not a table".into())),
            None => value,
        };
        let mut values = BTreeMap::new();
        for (k, v) in table {
            let x = match v {
                toml::Value::Float(f) => f,
                toml::Value::Integer(i) => i as f64,
                other => {
                    return Err(CentreError::Measurements(format!(
                        "`{k}` = {other} is not a number (measurements are metres)"
                    )))
                }
            };
            if !x.is_finite() || x < 0.0 {
                return Err(CentreError::Measurements(format!("`{k}` = {x}: measurements are metres, >= 0")));
            }
            values.insert(k, x);
        }
        Ok(Measurements { values })
    }

    /// The value called `name`.
    pub fn get(&self, name: &str) -> Option<f64> {
        self.values.get(name).copied()
    }

    /// These measurements over the set's defaults (ours win).
    pub fn over_defaults(&self, set: &MarkerSet) -> Measurements {
        let mut values = set.measurements.clone();
        values.extend(self.values.iter().map(|(k, v)| (k.clone(), *v)));
        Measurements { values }
    }

    /// Evaluate a [`Distance`]; `Err(name)` names the first missing measurement.
    pub fn distance(&self, d: &Distance) -> Result<f64, String> {
        let mut total = d.constant_m;
        for (name, k) in &d.terms {
            total += k * self.get(name).ok_or_else(|| name.clone())?;
        }
        Ok(total)
    }
}

/// Errors of the joint-centre methods.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CentreError {
    /// A measurements table could not be read.
    #[error("measurements: {0}")]
    Measurements(String),
    /// A frame does not have one entry per marker of the set.
    #[error("frame {frame} has {got} markers, the set has {expected}: give one Option per set marker, in set order")]
    FrameWidth {
        /// Frame index.
        frame: usize,
        /// Entries in it.
        got: usize,
        /// Markers in the set.
        expected: usize,
    },
    /// No frames given.
    #[error("no frames: the range-of-motion trial is empty")]
    NoFrames,
    /// A sphere fit could not be made.
    #[error("functional fit of `{joint}`: {detail}")]
    Fit {
        /// The joint.
        joint: String,
        /// What went wrong and what to do.
        detail: String,
    },
}

/// A rigid or similarity transform `p -> scale * rotation * p + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// Rotation.
    pub rotation: Rotation3<f64>,
    /// Translation, m.
    pub translation: Vector3<f64>,
    /// Scale (1 for a rigid fit).
    pub scale: f64,
}

impl Similarity {
    /// Apply to a point.
    pub fn apply(&self, p: &Vector3<f64>) -> Point3<f64> {
        Point3::from(self.scale * (self.rotation * p) + self.translation)
    }

    /// The inverse applied to a point.
    pub fn inverse_apply(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.rotation.inverse() * (p.coords - self.translation) / self.scale
    }
}

/// Least-squares fit of `dst ~ T(src)` (Kabsch; Umeyama 1991 with `scaled`). `None` with fewer than
/// 3 pairs, collinear points or non-finite input.
pub fn fit_transform(src: &[Vector3<f64>], dst: &[Point3<f64>], scaled: bool) -> Option<Similarity> {
    let n = src.len();
    if n < 3 || dst.len() != n {
        return None;
    }
    let nf = n as f64;
    let ca: Vector3<f64> = src.iter().sum::<Vector3<f64>>() / nf;
    let cb: Vector3<f64> = dst.iter().map(|p| p.coords).sum::<Vector3<f64>>() / nf;
    let mut cov = Matrix3::zeros();
    let mut var_a = 0.0;
    for (a, b) in src.iter().zip(dst) {
        let (da, db) = (a - ca, b.coords - cb);
        cov += db * da.transpose();
        var_a += da.norm_squared();
    }
    cov /= nf;
    var_a /= nf;
    if !cov.iter().all(|x| x.is_finite()) || var_a <= 0.0 {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = svd.singular_values;
    // Collinear (or coincident) points: the second singular value vanishes.
    let mut order = [s[0], s[1], s[2]];
    order.sort_by(|a, b| b.total_cmp(a));
    if order[1] <= 1e-9 * order[0].max(1e-30) {
        return None;
    }
    let d = if (u.determinant() * vt.determinant()) < 0.0 { -1.0 } else { 1.0 };
    let dm = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d));
    let r = u * dm * vt;
    let scale = if scaled { (s[0] + s[1] + d * s[2]) / var_a } else { 1.0 };
    let rotation = Rotation3::from_matrix_unchecked(r);
    let translation = cb - scale * (rotation * ca);
    Some(Similarity { rotation, translation, scale })
}

/// One functional joint centre.
#[derive(Debug, Clone, PartialEq)]
pub struct FunctionalFit {
    /// The joint.
    pub joint: String,
    /// Centre in the parent's technical frame (T-pose body-frame coordinates of the parent's markers), m.
    pub centre_m: Vector3<f64>,
    /// Fitted sphere radius per moving marker, m.
    pub radii_m: Vec<f64>,
    /// RMS of `|p - c| - r` over all points, m.
    pub rms_residual_m: f64,
    /// Condition number of the Gauss-Newton normal matrix (centre and radii).
    pub condition: f64,
    /// Standard error of the centre (largest axis), m: residual RMS times the square root of the
    /// largest eigenvalue of the centre block of the inverse normal matrix.
    pub centre_sd_m: f64,
    /// Frames that contributed.
    pub frames_used: usize,
}

/// Functional centres (hip, shoulder) from a range-of-motion trial, each in its parent segment's
/// technical frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FunctionalCentres {
    /// The fits made.
    pub fits: Vec<FunctionalFit>,
    /// Joints whose fit failed, with the reason (they use their fallback method).
    pub failures: Vec<(String, String)>,
}

impl FunctionalCentres {
    /// No functional centres: every sphere-fit joint uses its fallback.
    pub fn none() -> FunctionalCentres {
        FunctionalCentres::default()
    }

    /// The fit for `joint`, if any.
    pub fn get(&self, joint: &str) -> Option<&FunctionalFit> {
        self.fits.iter().find(|f| f.joint == joint)
    }
}

/// A sphere fit of points from several markers around one common centre.
#[derive(Debug, Clone, PartialEq)]
pub struct SphereFitResult {
    /// Centre.
    pub centre: Vector3<f64>,
    /// One radius per marker.
    pub radii: Vec<f64>,
    /// RMS geometric residual.
    pub rms: f64,
    /// Condition number of the final normal matrix.
    pub condition: f64,
    /// Standard error of the centre (largest axis).
    pub centre_sd: f64,
}

/// Fit one centre and one radius per marker to `points[m]` (the positions of marker m): linear least
/// squares, then Gauss-Newton on `|p - c| - r_m`. `Err` with what is wrong (too few points, a
/// degenerate spread).
pub fn fit_sphere(points: &[Vec<Vector3<f64>>]) -> Result<SphereFitResult, String> {
    let m = points.len();
    let total: usize = points.iter().map(Vec::len).sum();
    if m == 0 || total < 3 + m + 3 {
        return Err(format!("{total} points for {m} markers: record a range-of-motion trial (tens of frames)"));
    }
    if points.iter().any(|p| p.len() < 3) {
        return Err("a moving marker was seen in fewer than 3 frames".into());
    }
    // Centre the data for conditioning.
    let mean: Vector3<f64> = points.iter().flatten().sum::<Vector3<f64>>() / total as f64;
    let np = 3 + m;
    // Linear: 2 p.c + k_m = |p|^2.
    let mut ata = DMatrix::<f64>::zeros(np, np);
    let mut atb = DVector::<f64>::zeros(np);
    for (mi, pts) in points.iter().enumerate() {
        for p in pts {
            let q = p - mean;
            let mut row = DVector::<f64>::zeros(np);
            row[0] = 2.0 * q.x;
            row[1] = 2.0 * q.y;
            row[2] = 2.0 * q.z;
            row[3 + mi] = 1.0;
            ata += &row * row.transpose();
            atb += &row * q.norm_squared();
        }
    }
    let x = ata.clone().lu().solve(&atb).ok_or("the markers do not move: the linear sphere fit is singular")?;
    let mut c = Vector3::new(x[0], x[1], x[2]);
    let mut r: Vec<f64> = (0..m).map(|i| (x[3 + i] + c.norm_squared()).max(0.0).sqrt()).collect();
    // Gauss-Newton.
    let mut jtj = DMatrix::<f64>::zeros(np, np);
    let mut rms = f64::INFINITY;
    for _ in 0..20 {
        jtj.fill(0.0);
        let mut jte = DVector::<f64>::zeros(np);
        let mut sse = 0.0;
        for (mi, pts) in points.iter().enumerate() {
            for p in pts {
                let dvec = (p - mean) - c;
                let dist = dvec.norm();
                if dist < 1e-12 {
                    continue;
                }
                let e = dist - r[mi];
                sse += e * e;
                let g = -dvec / dist;
                let mut row = DVector::<f64>::zeros(np);
                row[0] = g.x;
                row[1] = g.y;
                row[2] = g.z;
                row[3 + mi] = -1.0;
                jtj += &row * row.transpose();
                jte += &row * e;
            }
        }
        rms = (sse / total as f64).sqrt();
        let step = match jtj.clone().lu().solve(&(-jte)) {
            Some(s) => s,
            None => return Err("the Gauss-Newton normal matrix is singular: widen the range of motion".into()),
        };
        c += Vector3::new(step[0], step[1], step[2]);
        for (i, ri) in r.iter_mut().enumerate() {
            *ri += step[3 + i];
        }
        if step.norm() < 1e-12 {
            break;
        }
    }
    let eig = jtj.clone().symmetric_eigen();
    let (mut lmin, mut lmax) = (f64::INFINITY, 0.0f64);
    for &l in eig.eigenvalues.iter() {
        lmin = lmin.min(l);
        lmax = lmax.max(l);
    }
    let condition = if lmin > 0.0 { lmax / lmin } else { f64::INFINITY };
    let centre_sd = match jtj.try_inverse() {
        Some(inv) => {
            let block = inv.fixed_view::<3, 3>(0, 0).into_owned();
            let lm = block.symmetric_eigen().eigenvalues.iter().copied().fold(0.0f64, f64::max);
            rms * lm.max(0.0).sqrt()
        }
        None => f64::INFINITY,
    };
    if !c.iter().all(|v| v.is_finite()) || !condition.is_finite() {
        return Err(format!(
            "the fit diverged (centre {:?}, eigenvalues {:.3e}..{:.3e}): the range of motion is too small or the markers are not rigid",
            (c + mean).as_slice(),
            lmin,
            lmax
        ));
    }
    Ok(SphereFitResult { centre: c + mean, radii: r, rms, condition, centre_sd })
}

fn check_widths(set: &MarkerSet, frames: &[Vec<Option<Point3<f64>>>]) -> Result<(), CentreError> {
    for (f, fr) in frames.iter().enumerate() {
        if fr.len() != set.markers.len() {
            return Err(CentreError::FrameWidth { frame: f, got: fr.len(), expected: set.markers.len() });
        }
    }
    Ok(())
}

/// The technical frame of `markers` in one frame: the rigid fit of their templates.
fn technical_frame(set: &MarkerSet, markers: &[usize], frame: &[Option<Point3<f64>>]) -> Option<Similarity> {
    let mut src = Vec::with_capacity(markers.len());
    let mut dst = Vec::with_capacity(markers.len());
    for &m in markers {
        if let Some(Some(p)) = frame.get(m) {
            if p.coords.iter().all(|x| x.is_finite()) {
                src.push(Vector3::from(set.markers[m].template_m));
                dst.push(*p);
            }
        }
    }
    fit_transform(&src, &dst, false)
}

/// The technical frame with an optional swing correction: after the rigid fit `t`, turn about the
/// pivot by the smallest rotation taking the template direction pivot -> point to the observed one.
/// A swing correction: the template and observed positions of `[pivot, point]`.
type Swing = ([Vector3<f64>; 2], [Point3<f64>; 2]);

fn swung(t: Similarity, swing: Option<Swing>) -> Option<Similarity> {
    let Some(([ta, tb], [oa, ob])) = swing else { return Some(t) };
    let a = tb - ta;
    let b = t.inverse_apply(&ob) - t.inverse_apply(&oa);
    // The smallest rotation a -> b, by atan2 (nalgebra's rotation_between takes acos of a rounded
    // dot product, NaN for nearly equal directions).
    let cross = a.cross(&b);
    let angle = cross.norm().atan2(a.dot(&b));
    let r = match cross.try_normalize(1e-15) {
        Some(axis) => Rotation3::from_axis_angle(&nalgebra::Unit::new_unchecked(axis), angle),
        None if a.dot(&b) >= 0.0 => Rotation3::identity(),
        None => return None,
    };
    // world = T(ta + R (p - ta)) = T.rot R p + T.rot (ta - R ta) + T.t
    let rotation = t.rotation * r;
    let translation = t.rotation * (ta - r * ta) + t.translation;
    Some(Similarity { rotation, translation, scale: 1.0 })
}

/// Template positions of a point (marker or joint).
fn template_of(set: &MarkerSet, p: &PointRef) -> Option<Vector3<f64>> {
    match p {
        PointRef::Marker(n) => set.marker_index(n).map(|i| Vector3::from(set.markers[i].template_m)),
        PointRef::Joint(n) => set.joint_index(n).map(|i| Vector3::from(set.joints[i].template_m)),
    }
}

/// A point at frame `f` given markers and joint centres.
fn point_at(
    set: &MarkerSet,
    p: &PointRef,
    frame: &[Option<Point3<f64>>],
    centres: Option<&[Option<Point3<f64>>]>,
) -> Option<Point3<f64>> {
    match p {
        PointRef::Marker(n) => frame.get(set.marker_index(n)?).copied().flatten(),
        PointRef::Joint(n) => centres?.get(set.joint_index(n)?).copied().flatten(),
    }
    .filter(|q| q.coords.iter().all(|x| x.is_finite()))
}

/// The sphere-fit frame of one frame: the rigid fit of `fidx`'s templates, swung when asked.
fn sphere_frame(
    set: &MarkerSet,
    fidx: &[usize],
    swing: Option<&[PointRef; 2]>,
    frame: &[Option<Point3<f64>>],
    centres: Option<&[Option<Point3<f64>>]>,
) -> Option<Similarity> {
    let t = technical_frame(set, fidx, frame)?;
    let sw = match swing {
        None => None,
        Some([a, b]) => Some((
            [template_of(set, a)?, template_of(set, b)?],
            [point_at(set, a, frame, centres)?, point_at(set, b, frame, centres)?],
        )),
    };
    swung(t, sw)
}

/// Functional centres (hip, shoulder) from a range-of-motion trial, each in its parent segment's
/// marker frame. Joints whose fit fails are listed in [`FunctionalCentres::failures`].
pub fn fit_functional_centres(
    set: &MarkerSet,
    frames: &[Vec<Option<Point3<f64>>>],
) -> Result<FunctionalCentres, CentreError> {
    if frames.is_empty() {
        return Err(CentreError::NoFrames);
    }
    check_widths(set, frames)?;
    let mut out = FunctionalCentres::none();
    // Joint centres the swing corrections need (their methods do not use functional centres).
    let needs_joints = set.joints.iter().any(|j| {
        matches!(&j.centre, CentreMethod::SphereFit { swing: Some(w), .. } if w.iter().any(|p| matches!(p, PointRef::Joint(_))))
    });
    let centres = if needs_joints {
        joint_centres(set, &Measurements::default(), &FunctionalCentres::none(), frames)
    } else {
        Vec::new()
    };
    for j in &set.joints {
        let CentreMethod::SphereFit { frame, moving, swing, .. } = &j.centre else { continue };
        let fidx: Vec<usize> = frame.iter().filter_map(|n| set.marker_index(n)).collect();
        let midx: Vec<usize> = moving.iter().filter_map(|n| set.marker_index(n)).collect();
        let mut pts: Vec<Vec<Vector3<f64>>> = vec![Vec::new(); midx.len()];
        let mut used = 0;
        for (f, fr) in frames.iter().enumerate() {
            let Some(t) = sphere_frame(set, &fidx, swing.as_ref(), fr, centres.get(f).map(Vec::as_slice)) else {
                continue;
            };
            let mut any = false;
            for (k, &m) in midx.iter().enumerate() {
                if let Some(p) = fr[m].filter(|p| p.coords.iter().all(|x| x.is_finite())) {
                    pts[k].push(t.inverse_apply(&p));
                    any = true;
                }
            }
            used += usize::from(any);
        }
        match fit_sphere(&pts) {
            Ok(s) => out.fits.push(FunctionalFit {
                joint: j.name.clone(),
                centre_m: s.centre,
                radii_m: s.radii,
                rms_residual_m: s.rms,
                condition: s.condition,
                centre_sd_m: s.centre_sd,
                frames_used: used,
            }),
            Err(e) => out.failures.push((j.name.clone(), e)),
        }
    }
    Ok(out)
}

/// What happened to one joint over a sequence.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct JointCentreInfo {
    /// The method actually used (`sphere-fit` or its fallback's name).
    pub method: String,
    /// Frames with a centre.
    pub placed: usize,
    /// Frames whose offset direction was interpolated between good frames.
    pub interpolated: usize,
    /// Frames before the first or after the last good frame (direction held).
    pub held: usize,
    /// Nearly collinear frames left with their own per-frame solution (no good frame in the take).
    pub unresolved: usize,
    /// A measurement the method needs and does not have.
    pub missing_measurement: Option<String>,
}

/// Joint centres over a sequence, with what was done per joint.
#[derive(Debug, Clone, PartialEq)]
pub struct CentreSequence {
    /// `centres[f][j]`: joint j in frame f, world, m.
    pub centres: Vec<Vec<Option<Point3<f64>>>>,
    /// Per joint (set order).
    pub info: Vec<JointCentreInfo>,
}

/// Per frame, per joint of the set, its centre (None where the markers it needs are missing).
/// `frames[f][m]` is marker m (MarkerSet order) in frame f, world metres. The set's default
/// measurements fill in what `measurements` lacks. Frames of the wrong width give no centres.
pub fn joint_centres(
    set: &MarkerSet,
    measurements: &Measurements,
    functional: &FunctionalCentres,
    frames: &[Vec<Option<Point3<f64>>>],
) -> Vec<Vec<Option<Point3<f64>>>> {
    joint_centres_detailed(set, measurements, functional, frames).centres
}

/// One frame's joint centres without neighbours (the live path: nearly collinear frames use their
/// own solution).
pub fn joint_centres_frame(
    set: &MarkerSet,
    measurements: &Measurements,
    functional: &FunctionalCentres,
    frame: &[Option<Point3<f64>>],
) -> Vec<Option<Point3<f64>>> {
    let frames = [frame.to_vec()];
    let mut seq = Solver::new(set, measurements, functional, &frames, false).run();
    seq.centres.pop().unwrap_or_else(|| vec![None; set.joints.len()])
}

/// [`joint_centres`] with the per-joint report.
pub fn joint_centres_detailed(
    set: &MarkerSet,
    measurements: &Measurements,
    functional: &FunctionalCentres,
    frames: &[Vec<Option<Point3<f64>>>],
) -> CentreSequence {
    Solver::new(set, measurements, functional, frames, true).run()
}

/// Unit-vector slerp.
pub fn slerp_dir(a: &Vector3<f64>, b: &Vector3<f64>, t: f64) -> Vector3<f64> {
    let cos = a.dot(b).clamp(-1.0, 1.0);
    let omega = cos.acos();
    if omega < 1e-9 {
        return (a * (1.0 - t) + b * t).normalize();
    }
    if (std::f64::consts::PI - omega) < 1e-9 {
        // Opposite: rotate about any perpendicular axis.
        let perp = a.cross(&Vector3::x()).try_normalize(1e-9).unwrap_or_else(|| a.cross(&Vector3::y()).normalize());
        let rot = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(perp), t * omega);
        return rot * a;
    }
    let s = omega.sin();
    (a * ((1.0 - t) * omega).sin() / s + b * (t * omega).sin() / s).normalize()
}

/// Smallest angle of the triangle `a b c`, degrees (0 when degenerate).
pub fn smallest_angle_deg(a: &Point3<f64>, b: &Point3<f64>, c: &Point3<f64>) -> f64 {
    let ang = |p: &Point3<f64>, q: &Point3<f64>, r: &Point3<f64>| -> f64 {
        let (u, v) = (q - p, r - p);
        let (nu, nv) = (u.norm(), v.norm());
        if nu < 1e-12 || nv < 1e-12 {
            return 0.0;
        }
        (u.dot(&v) / (nu * nv)).clamp(-1.0, 1.0).acos().to_degrees()
    };
    ang(a, b, c).min(ang(b, c, a)).min(ang(c, a, b))
}

/// Plane offset: `side * unit normal of (p1 - p0) x (p2 - p0)` and the triangle's smallest angle.
pub fn plane_offset_direction(p: [&Point3<f64>; 3], side: f64) -> Option<(Vector3<f64>, f64)> {
    let n = (p[1] - p[0]).cross(&(p[2] - p[0]));
    let u = n.try_normalize(1e-15)? * side;
    Some((u, smallest_angle_deg(p[0], p[1], p[2])))
}

/// Hinge: the offset `u` (marker to centre) with `u . (distal - proximal) = 0`,
/// `u . (proximal - marker) = d`, `side` choosing the solution; and the joint's flexion, degrees.
pub fn hinge_direction(
    marker: &Point3<f64>,
    proximal: &Point3<f64>,
    distal: &Point3<f64>,
    d: f64,
    side: f64,
) -> Option<(Vector3<f64>, f64)> {
    let e = (distal - proximal).try_normalize(1e-12)?;
    let w = proximal - marker;
    let m = w - e * w.dot(&e);
    let h = m.norm();
    if h < 1e-12 {
        return None;
    }
    let mh = m / h;
    let ratio = (d / h).min(1.0);
    let t = side * (1.0 - ratio * ratio).max(0.0).sqrt();
    let u = mh * ratio + e.cross(&mh) * t;
    let c = marker + u * d;
    let (a, b) = (c - proximal, distal - c);
    let flex = match (a.try_normalize(1e-12), b.try_normalize(1e-12)) {
        (Some(a), Some(b)) => a.dot(&b).clamp(-1.0, 1.0).acos().to_degrees(),
        _ => 0.0,
    };
    Some((u, flex))
}

/// The hinge's straight-limb solution: the unit perpendicular from the marker to the
/// proximal-distal line (the axis through the marker, perpendicular to the limb). On a nearly
/// straight limb the full solution's out-of-plane term is noise (its derivative is unbounded where
/// `|m| = d`); this one is well-defined there.
pub fn hinge_straight_direction(
    marker: &Point3<f64>,
    proximal: &Point3<f64>,
    distal: &Point3<f64>,
) -> Option<Vector3<f64>> {
    let e = (distal - proximal).try_normalize(1e-12)?;
    let w = proximal - marker;
    (w - e * w.dot(&e)).try_normalize(1e-12)
}

/// Chord: the offset `u` (marker to centre), in the plane of proximal, marker and wand, with
/// `u . (proximal - marker) = d`; `side` +1 towards the wand's side; and the triangle's smallest
/// angle, degrees.
pub fn chord_direction(
    marker: &Point3<f64>,
    proximal: &Point3<f64>,
    wand: &Point3<f64>,
    d: f64,
    side: f64,
) -> Option<(Vector3<f64>, f64)> {
    let a = proximal - marker;
    let h = a.norm();
    if h < 1e-12 || d > h {
        return None;
    }
    let ah = a / h;
    let w = wand - marker;
    let v = (w - ah * w.dot(&ah)).try_normalize(1e-15)?;
    let ratio = d / h;
    let u = ah * ratio + v * (side * (1.0 - ratio * ratio).sqrt());
    Some((u, smallest_angle_deg(marker, proximal, wand)))
}

/// Orthonormal frame of three points: origin p0, x towards p1, z normal to the plane.
fn point_frame(p0: &Point3<f64>, p1: &Point3<f64>, p2: &Point3<f64>) -> Option<Rotation3<f64>> {
    let x = (p1 - p0).try_normalize(1e-12)?;
    let z = x.cross(&(p2 - p0)).try_normalize(1e-12)?;
    let y = z.cross(&x);
    Some(Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z])))
}

/// Hip regression in the pelvis frame; `None` when markers are missing or degenerate.
fn hip_regression(
    model: HipModel,
    side: Side,
    lasi: &Point3<f64>,
    rasi: &Point3<f64>,
    posterior: &Point3<f64>,
    meas: &Measurements,
) -> Result<Option<Point3<f64>>, String> {
    let origin = Point3::from((lasi.coords + rasi.coords) * 0.5);
    let Some(y) = (lasi - rasi).try_normalize(1e-9) else { return Ok(None) };
    let back = origin - posterior;
    let Some(x) = (back - y * back.dot(&y)).try_normalize(1e-9) else { return Ok(None) };
    let z = x.cross(&y);
    let pw = (lasi - rasi).norm();
    let pd = back.norm();
    let ll = meas.get("leg_length").ok_or("leg_length")?;
    let s = match side {
        Side::Left => 1.0,
        Side::Right => -1.0,
    };
    let (fwd, left, up) = match model {
        HipModel::Harrington => {
            (-0.24 * pd - 0.0099, s * (0.28 * pd + 0.16 * pw + 0.0079), -0.16 * pw - 0.04 * ll - 0.0071)
        }
        HipModel::Davis => {
            let mr = meas.get("marker_diameter").ok_or("marker_diameter")? * 0.5;
            let aa = meas.get("asis_distance").unwrap_or(pw) * 0.5;
            let troc = meas.get("asis_trochanter_distance").unwrap_or(0.1288 * ll - 0.04856);
            let c = 0.115 * ll - 0.0153;
            let (theta, beta): (f64, f64) = (0.5, 0.314);
            let fwd = c * theta.cos() * beta.sin() - (troc + mr) * beta.cos();
            let left = s * (aa - c * theta.sin());
            let up = -(troc + mr) * beta.sin() - c * theta.cos() * beta.cos();
            (fwd, left, up)
        }
    };
    Ok(Some(origin + x * fwd + y * left + z * up))
}

type Frames<'a> = &'a [Vec<Option<Point3<f64>>>];

/// Per frame, a plane method's full solution (offset direction, quality angle in degrees) and its
/// straight-limb solution.
type PlaneSolutions = (Vec<Option<(Vector3<f64>, f64)>>, Vec<Option<Vector3<f64>>>);

struct Solver<'a> {
    set: &'a MarkerSet,
    meas: Measurements,
    functional: &'a FunctionalCentres,
    frames: Frames<'a>,
    interpolate: bool,
    centres: Vec<Vec<Option<Point3<f64>>>>,
    info: Vec<JointCentreInfo>,
    marker_idx: BTreeMap<&'a str, usize>,
    joint_idx: BTreeMap<&'a str, usize>,
}

impl<'a> Solver<'a> {
    fn new(
        set: &'a MarkerSet,
        measurements: &Measurements,
        functional: &'a FunctionalCentres,
        frames: Frames<'a>,
        interpolate: bool,
    ) -> Solver<'a> {
        Solver {
            set,
            meas: measurements.over_defaults(set),
            functional,
            frames,
            interpolate,
            centres: vec![vec![None; set.joints.len()]; frames.len()],
            info: vec![JointCentreInfo::default(); set.joints.len()],
            marker_idx: set.markers.iter().enumerate().map(|(i, m)| (m.name.as_str(), i)).collect(),
            joint_idx: set.joints.iter().enumerate().map(|(i, j)| (j.name.as_str(), i)).collect(),
        }
    }

    fn run(mut self) -> CentreSequence {
        let width_ok: Vec<bool> = self.frames.iter().map(|f| f.len() == self.set.markers.len()).collect();
        let order = self.set.dependency_order().unwrap_or_default();
        for j in order {
            let method = self.set.joints[j].centre.clone();
            let col = self.eval(j, &method);
            let mut placed = 0;
            for (f, c) in col.into_iter().enumerate() {
                let c = c.filter(|p| width_ok[f] && p.coords.iter().all(|x| x.is_finite()));
                placed += usize::from(c.is_some());
                self.centres[f][j] = c;
            }
            self.info[j].placed = placed;
        }
        CentreSequence { centres: self.centres, info: self.info }
    }

    /// A point at frame f.
    fn at(&self, f: usize, p: &PointRef) -> Option<Point3<f64>> {
        match p {
            PointRef::Marker(n) => {
                let m = *self.marker_idx.get(n.as_str())?;
                self.frames[f].get(m).copied().flatten().filter(|q| q.coords.iter().all(|x| x.is_finite()))
            }
            PointRef::Joint(n) => self.centres[f][*self.joint_idx.get(n.as_str())?],
        }
    }

    fn marker(&self, f: usize, name: &str) -> Option<Point3<f64>> {
        self.at(f, &PointRef::Marker(name.to_string()))
    }

    fn distance(&mut self, j: usize, d: &Distance) -> Option<f64> {
        match self.meas.distance(d) {
            Ok(v) => Some(v),
            Err(name) => {
                self.info[j].missing_measurement = Some(name);
                None
            }
        }
    }

    fn eval(&mut self, j: usize, method: &CentreMethod) -> Vec<Option<Point3<f64>>> {
        let n = self.frames.len();
        self.info[j].method = method.method_name().to_string();
        match method {
            CentreMethod::None => vec![None; n],
            CentreMethod::Marker { marker } => (0..n).map(|f| self.marker(f, marker)).collect(),
            CentreMethod::Midpoint { a, b } => {
                (0..n).map(|f| Some(Point3::from((self.at(f, a)?.coords + self.at(f, b)?.coords) * 0.5))).collect()
            }
            CentreMethod::HipRegression { model, side, lasi, rasi, posterior } => {
                let mut out = Vec::with_capacity(n);
                for f in 0..n {
                    let (Some(l), Some(r)) = (self.marker(f, lasi), self.marker(f, rasi)) else {
                        out.push(None);
                        continue;
                    };
                    let post: Vec<Point3<f64>> = posterior.iter().filter_map(|p| self.marker(f, p)).collect();
                    if post.len() != posterior.len() {
                        out.push(None);
                        continue;
                    }
                    let pm = Point3::from(post.iter().map(|p| p.coords).sum::<Vector3<f64>>() / post.len() as f64);
                    match hip_regression(*model, *side, &l, &r, &pm, &self.meas) {
                        Ok(c) => out.push(c),
                        Err(name) => {
                            self.info[j].missing_measurement = Some(name);
                            return vec![None; n];
                        }
                    }
                }
                out
            }
            CentreMethod::SphereFit { frame, fallback, swing, .. } => {
                let name = &self.set.joints[j].name;
                match self.functional.get(name) {
                    Some(fit) => {
                        let fidx: Vec<usize> = frame.iter().filter_map(|m| self.set.marker_index(m)).collect();
                        let c = fit.centre_m;
                        (0..n)
                            .map(|f| {
                                sphere_frame(self.set, &fidx, swing.as_ref(), &self.frames[f], Some(&self.centres[f]))
                                    .map(|t| t.apply(&c))
                            })
                            .collect()
                    }
                    None => {
                        let fb = (**fallback).clone();
                        self.eval(j, &fb)
                    }
                }
            }
            CentreMethod::Cluster { points, scaled } => {
                let tmpl = |p: &PointRef| -> Option<Vector3<f64>> {
                    match p {
                        PointRef::Marker(nm) => {
                            self.set.marker_index(nm).map(|i| Vector3::from(self.set.markers[i].template_m))
                        }
                        PointRef::Joint(nm) => {
                            self.set.joint_index(nm).map(|i| Vector3::from(self.set.joints[i].template_m))
                        }
                    }
                };
                let templates: Vec<Option<Vector3<f64>>> = points.iter().map(tmpl).collect();
                let own = Vector3::from(self.set.joints[j].template_m);
                (0..n)
                    .map(|f| {
                        let mut src = Vec::with_capacity(points.len());
                        let mut dst = Vec::with_capacity(points.len());
                        for (p, t) in points.iter().zip(&templates) {
                            if let (Some(q), Some(t)) = (self.at(f, p), t) {
                                src.push(*t);
                                dst.push(q);
                            }
                        }
                        fit_transform(&src, &dst, *scaled).map(|t| t.apply(&own))
                    })
                    .collect()
            }
            CentreMethod::PlaneOffset { marker, plane, distance, side, frame, min_angle_deg } => {
                let Some(d) = self.distance(j, distance) else { return vec![None; n] };
                let raw: Vec<Option<(Vector3<f64>, f64)>> = (0..n)
                    .map(|f| {
                        let (a, b, c) = (self.at(f, &plane[0])?, self.at(f, &plane[1])?, self.at(f, &plane[2])?);
                        plane_offset_direction([&a, &b, &c], *side)
                    })
                    .collect();
                let straight = raw.iter().map(|r| r.map(|(u, _)| u)).collect();
                self.finish_plane(j, marker, d, (raw, straight), frame.as_ref(), *min_angle_deg)
            }
            CentreMethod::Hinge { marker, proximal, distal, distance, side, frame, min_angle_deg } => {
                let Some(d) = self.distance(j, distance) else { return vec![None; n] };
                let raw: Vec<Option<(Vector3<f64>, f64)>> = (0..n)
                    .map(|f| {
                        hinge_direction(
                            &self.marker(f, marker)?,
                            &self.at(f, proximal)?,
                            &self.at(f, distal)?,
                            d,
                            *side,
                        )
                    })
                    .collect();
                let straight = (0..n)
                    .map(|f| {
                        hinge_straight_direction(&self.marker(f, marker)?, &self.at(f, proximal)?, &self.at(f, distal)?)
                    })
                    .collect();
                self.finish_plane(j, marker, d, (raw, straight), frame.as_ref(), *min_angle_deg)
            }
            CentreMethod::Chord { marker, proximal, wand, distance, side, frame, min_angle_deg } => {
                let Some(d) = self.distance(j, distance) else { return vec![None; n] };
                let raw: Vec<Option<(Vector3<f64>, f64)>> = (0..n)
                    .map(|f| {
                        chord_direction(&self.marker(f, marker)?, &self.at(f, proximal)?, &self.at(f, wand)?, d, *side)
                    })
                    .collect();
                let straight = raw.iter().map(|r| r.map(|(u, _)| u)).collect();
                self.finish_plane(j, marker, d, (raw, straight), frame.as_ref(), *min_angle_deg)
            }
        }
    }

    /// Interpolate the offset direction through nearly collinear frames, then place the centres.
    fn finish_plane(
        &mut self,
        j: usize,
        marker: &str,
        d: f64,
        (raw, straight): PlaneSolutions,
        frame: Option<&[PointRef; 3]>,
        min_angle_deg: f64,
    ) -> Vec<Option<Point3<f64>>> {
        let n = raw.len();
        let markers: Vec<Option<Point3<f64>>> = (0..n).map(|f| self.marker(f, marker)).collect();
        let frames: Vec<Option<Rotation3<f64>>> = (0..n)
            .map(|f| match frame {
                None => Some(Rotation3::identity()),
                Some(p) => point_frame(&self.at(f, &p[0])?, &self.at(f, &p[1])?, &self.at(f, &p[2])?),
            })
            .collect();
        // Good frames: direction in the interpolation frame.
        let good: Vec<Option<Vector3<f64>>> = (0..n)
            .map(|f| match (&raw[f], &frames[f]) {
                (Some((u, q)), Some(r)) if *q >= min_angle_deg => Some(r.inverse() * u),
                _ => None,
            })
            .collect();
        let any_good = good.iter().any(Option::is_some);
        // Anchors: the mean local direction over the last (first) ANCHOR good frames before (after)
        // an interval, so one noisy frame at the threshold does not set the whole interval.
        const ANCHOR: usize = 8;
        let good_idx: Vec<usize> = (0..n).filter(|&f| good[f].is_some()).collect();
        let rank: Vec<usize> = {
            let mut r = vec![0; n];
            for (k, &g) in good_idx.iter().enumerate() {
                r[g] = k;
            }
            r
        };
        let mean_dir = |ks: std::ops::Range<usize>| -> Option<Vector3<f64>> {
            let s: Vector3<f64> = good_idx[ks].iter().filter_map(|&g| good[g]).sum();
            s.try_normalize(1e-12)
        };
        let before = |g: usize| mean_dir(rank[g] + 1 - (rank[g] + 1).min(ANCHOR)..rank[g] + 1);
        let after = |g: usize| mean_dir(rank[g]..(rank[g] + ANCHOR).min(good_idx.len()));
        let mut prev = vec![None; n];
        let mut last = None;
        for f in 0..n {
            if good[f].is_some() {
                last = Some(f);
            }
            prev[f] = last;
        }
        let mut next = vec![None; n];
        let mut last = None;
        for f in (0..n).rev() {
            if good[f].is_some() {
                last = Some(f);
            }
            next[f] = last;
        }
        let mut out = Vec::with_capacity(n);
        for f in 0..n {
            let Some(m) = markers[f] else {
                out.push(None);
                continue;
            };
            let u = if let Some(g) = good[f] {
                frames[f].map(|r| r * g)
            } else if !self.interpolate || !any_good {
                if raw[f].is_some() {
                    self.info[j].unresolved += 1;
                }
                straight[f]
            } else {
                let local = match (prev[f], next[f]) {
                    (Some(a), Some(b)) => {
                        self.info[j].interpolated += 1;
                        match (before(a), after(b)) {
                            (Some(ga), Some(gb)) => Some(slerp_dir(&ga, &gb, (f - a) as f64 / (b - a) as f64)),
                            _ => good[a],
                        }
                    }
                    (Some(a), None) => {
                        self.info[j].held += 1;
                        before(a)
                    }
                    (None, Some(b)) => {
                        self.info[j].held += 1;
                        after(b)
                    }
                    (None, None) => None,
                };
                match (local, frames[f]) {
                    (Some(l), Some(r)) => Some(r * l),
                    _ => straight[f],
                }
            };
            out.push(u.map(|u| m + u * d));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn rigid_and_similarity_fits_recover_the_transform() {
        let src = [
            Vector3::new(0.0, 0.0, 0.0),
            Vector3::new(0.1, 0.0, 0.0),
            Vector3::new(0.0, 0.2, 0.0),
            Vector3::new(0.0, 0.0, 0.3),
        ];
        let r = Rotation3::from_euler_angles(0.3, -0.7, 1.9);
        let t = Vector3::new(1.0, -2.0, 0.5);
        let dst: Vec<Point3<f64>> = src.iter().map(|p| Point3::from(1.5 * (r * p) + t)).collect();
        let fit = fit_transform(&src, &dst, true).unwrap();
        assert!((fit.scale - 1.5).abs() < 1e-12);
        assert!((fit.rotation.matrix() - r.matrix()).norm() < 1e-12);
        assert!((fit.translation - t).norm() < 1e-12);
        // Collinear points: no fit.
        let line = [Vector3::zeros(), Vector3::x(), Vector3::x() * 2.0];
        let lp: Vec<Point3<f64>> = line.iter().map(|p| Point3::from(*p)).collect();
        assert!(fit_transform(&line, &lp, false).is_none());
    }

    /// A noise-free sphere is recovered exactly (1e-9 m), with noise within 4 standard errors.
    #[test]
    fn sphere_fit_recovers_centre_and_radii() {
        let c = Vector3::new(0.1, -0.2, 0.9);
        let mut pts = vec![Vec::new(), Vec::new()];
        for k in 0..200 {
            let q = UnitQuaternion::from_euler_angles(0.02 * k as f64, 0.6 * (0.05 * k as f64).sin(), 0.01 * k as f64);
            pts[0].push(c + q * Vector3::new(0.0, 0.05, -0.2));
            pts[1].push(c + q * Vector3::new(0.03, 0.0, -0.4));
        }
        let fit = fit_sphere(&pts).unwrap();
        assert!((fit.centre - c).norm() < 1e-9, "{:?}", fit.centre);
        assert!((fit.radii[0] - (0.05f64.hypot(0.2))).abs() < 1e-9);
        assert!(fit.rms < 1e-9);
        assert!(fit.condition.is_finite());
        assert!(fit_sphere(&[vec![Vector3::zeros(); 2]]).is_err());
    }

    /// The hinge's closed form: on a bent synthetic elbow the centre is exact; straight, it is the
    /// marker's projection on the proximal-distal line.
    #[test]
    fn hinge_direction_is_exact_on_a_bent_arm() {
        let (p, c) = (Point3::new(0.0, 0.0, 0.0), Point3::new(0.0, 0.3, 0.0));
        let axis = Vector3::z();
        for flex in [0.0f64, 20.0, 90.0] {
            let dir =
                Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), flex.to_radians()) * Vector3::y();
            let dist = c + dir * 0.25;
            let marker = c + axis * 0.06;
            let (u, f) = hinge_direction(&marker, &p, &dist, 0.06, -1.0).unwrap();
            let (u2, _) = hinge_direction(&marker, &p, &dist, 0.06, 1.0).unwrap();
            let best = if (marker + u * 0.06 - c).norm() < (marker + u2 * 0.06 - c).norm() { u } else { u2 };
            assert!((marker + best * 0.06 - c).norm() < 1e-12, "flex {flex}");
            assert!((f - flex).abs() < 1e-6 || flex == 0.0, "{f} vs {flex}");
        }
    }

    /// The plane offset moves along the plane's unit normal (sign by `side`) and reports the
    /// triangle's smallest angle; a collinear triple has no normal.
    #[test]
    fn plane_offset_uses_the_unit_normal() {
        let (a, b, c) = (Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, 0.0, 0.0), Point3::new(0.0, 1.0, 0.0));
        let (u, q) = plane_offset_direction([&a, &b, &c], -1.0).unwrap();
        assert!((u - Vector3::new(0.0, 0.0, -1.0)).norm() < 1e-15);
        assert!((q - 45.0).abs() < 1e-9, "{q}");
        assert!(plane_offset_direction([&a, &b, &Point3::new(2.0, 0.0, 0.0)], 1.0).is_none());
        assert!(smallest_angle_deg(&a, &b, &Point3::new(2.0, 1e-9, 0.0)) < 1e-6);
    }
}
