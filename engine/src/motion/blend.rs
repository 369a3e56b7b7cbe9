//! Blending and stitching: the end of clip A blended into the start of clip B over a window of `k`
//! frames, at their least dissimilar point.
//!
//! # Method
//!
//! 1. **Transition point.** Every pair (`i` in A's last half, `j` in B's first half) is scored by the
//!    chosen [`BlendMetric`] over the windows A `i ..= i + k - 1` and B `j - k + 1 ..= j` (see
//!    [`super::metric`]); the pair with the least dissimilarity wins. The point-cloud metric (the
//!    default) is computed for the whole search grid at once by [`super::metric::distance_grid`].
//! 2. **Root alignment.** B is moved on the floor by the rigid 2D transform (rotation about the
//!    vertical, translation in the floor plane) that best aligns B's window onto A's (the metric's
//!    closed form): every root's world transform is premultiplied by it ([`move_on_floor`]). Its
//!    root then meets A's at the seam up to what the two motions' windows differ by.
//! 3. **Time registration: a matched window.** Frame `i + t` of A is blended with frame
//!    `j - k + 1 + t` of B (`t = 0 .. k`), one to one, as in Kovar and Gleicher's motion graphs, not
//!    their dynamic-time-warping registration: both clips come from one capture rate (the frame times
//!    must match) and the transition search already picked the windows that match best frame by frame.
//! 4. **Interpolation.** With `s = (t + 1) / k` and the C1 weight `w(s) = 3 s^2 - 2 s^3` (zero slope at
//!    both ends, so velocities carry across both seams), joint rotations are interpolated by slerp and
//!    position channels linearly. The joints from the first root down to the pelvis (the chain of
//!    single-child joints, e.g. Bandai's static `joint_Root` and its `Hips`) are blended as *world*
//!    transforms (slerp of world rotations, lerp of world positions) and written back as local
//!    channels, so the body is blended in the aligned frame even where the file's root is not the
//!    pelvis. The last blended frame equals B's aligned frame `j`; the output is A's frames
//!    `0 .. i`, the `k` blended frames, then B's aligned frames `j + 1 ..`.
//! 5. Euler channels are finally made continuous (each rotation rewritten nearest the previous frame's
//!    values), so no 360-degree jumps appear at the seams.

use std::ops::Range;

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::metric::{
    distance_grid, dof_distance, window_distance, wrap_degrees, ClipCloud, CloudWeights, FloorTransform, MetricError,
};
use super::rotation::{joint_channels, local_rotation, set_local_rotation, world_transforms, RotationError};
use crate::formats::bvh::{joint_world_positions, Bvh};

/// What cannot be blended.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BlendError {
    /// The clips are not of one skeleton.
    #[error("the clips are not of the same skeleton: {0}")]
    Skeleton(String),
    /// A clip too short for the window, a zero window, mismatched frame times.
    #[error("{0}")]
    BadInput(String),
    /// The metric failed.
    #[error(transparent)]
    Metric(#[from] MetricError),
    /// A rotation could not be written.
    #[error(transparent)]
    Rotation(#[from] RotationError),
}

/// Which dissimilarity picks the transition point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum BlendMetric {
    /// Kovar and Gleicher's point-cloud distance with optimal 2D alignment.
    #[default]
    PointCloud,
    /// The seed's sum of absolute DOF differences over the window.
    Dof,
}

/// Options of [`blend`].
#[derive(Debug, Clone, PartialEq)]
pub struct BlendOptions {
    /// Frames in the blend window (`k`).
    pub window: usize,
    /// The metric that picks the transition point.
    pub metric: BlendMetric,
    /// Fraction of A's end and of B's start searched for the transition (0 < f <= 1; 0.5 = halves).
    pub search_fraction: f64,
    /// Per-point weights of the point-cloud metric (empty = uniform).
    pub point_weights: Vec<f64>,
}

impl BlendOptions {
    /// A window of `window` frames, the point-cloud metric, halves searched, uniform weights.
    pub fn new(window: usize) -> BlendOptions {
        BlendOptions { window, metric: BlendMetric::PointCloud, search_fraction: 0.5, point_weights: Vec::new() }
    }
}

/// What [`blend`] chose and made.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BlendReport {
    /// A's frame where the blend starts (`i`).
    pub a_frame: usize,
    /// B's frame where the blend ends (`j`); the output continues with B's frame `j + 1`.
    pub b_frame: usize,
    /// Window length `k`.
    pub window: usize,
    /// The metric used to choose.
    pub metric: BlendMetric,
    /// The chosen metric's value at the transition.
    pub dissimilarity: f64,
    /// The point-cloud RMS distance at the transition (length unit), whichever metric chose.
    pub point_cloud_rms: f64,
    /// The seed's DOF distance at the transition.
    pub dof_distance: f64,
    /// The floor transform applied to B.
    pub transform: FloorTransform,
    /// Output frames `seam.start .. seam.end` are the blended ones.
    pub seam: Range<usize>,
}

/// A blended motion and its report.
#[derive(Debug, Clone, PartialEq)]
pub struct Blended {
    /// The output motion (A's hierarchy).
    pub motion: Bvh,
    /// What was chosen.
    pub report: BlendReport,
}

/// `Ok` when `a` and `b` have the same joints (names, parents, channels, End Sites), else the first
/// difference.
///
/// # Errors
///
/// [`BlendError::Skeleton`] naming the first difference.
pub fn same_skeleton(a: &Bvh, b: &Bvh) -> Result<(), BlendError> {
    for (n, (x, y)) in a.joints.iter().zip(&b.joints).enumerate() {
        let parent =
            |bvh: &Bvh, p: Option<usize>| p.map_or("none (a root)".to_string(), |p| bvh.joints[p].name.clone());
        if x.name != y.name {
            return Err(BlendError::Skeleton(format!("joint {n} is `{}` in A but `{}` in B", x.name, y.name)));
        }
        if x.parent != y.parent {
            return Err(BlendError::Skeleton(format!(
                "joint `{}` has parent {} in A but {} in B",
                x.name,
                parent(a, x.parent),
                parent(b, y.parent)
            )));
        }
        if x.channels != y.channels {
            let names = |c: &[crate::formats::bvh::Channel]| c.iter().map(|c| c.name()).collect::<Vec<_>>().join(" ");
            return Err(BlendError::Skeleton(format!(
                "joint `{}` has channels [{}] in A but [{}] in B",
                x.name,
                names(&x.channels),
                names(&y.channels)
            )));
        }
        if x.end_site.is_some() != y.end_site.is_some() {
            return Err(BlendError::Skeleton(format!("joint `{}` has an End Site in only one clip", x.name)));
        }
    }
    if a.joints.len() != b.joints.len() {
        let (longer, which) = if a.joints.len() > b.joints.len() { (a, "A") } else { (b, "B") };
        let extra = &longer.joints[a.joints.len().min(b.joints.len())].name;
        return Err(BlendError::Skeleton(format!(
            "A has {} joints and B {}; `{extra}` is only in {which}",
            a.joints.len(),
            b.joints.len()
        )));
    }
    Ok(())
}

pub use super::metric::{pelvis, trunk_chain};

fn column_of(columns: &[usize], axes: &[usize], axis: usize) -> Option<usize> {
    axes.iter().position(|&a| a == axis).map(|k| columns[k])
}

/// The joint whose world transform a floor move changes: the pelvis when it is below the root and
/// has three position and three rotation channels (so joints above it, such as Bandai's static
/// `joint_Root`, stay where they are and only the body moves), else the first root.
pub fn mover(bvh: &Bvh) -> usize {
    let p = pelvis(bvh);
    if p != 0 {
        let ch = joint_channels(&bvh.joints[p]);
        let axes: std::collections::BTreeSet<usize> = ch.position_axes.iter().copied().collect();
        if axes.len() == 3 && ch.three_axes().is_some() {
            return p;
        }
    }
    0
}

/// Check that `bvh` can be moved on the floor: its [`mover`] has `Xposition`, `Zposition` and three
/// rotation channels.
///
/// # Errors
///
/// [`BlendError::BadInput`] naming the joint.
pub fn check_movable(bvh: &Bvh) -> Result<(), BlendError> {
    let Some(joint) = bvh.joints.get(mover(bvh)) else {
        return Err(BlendError::BadInput("the skeleton has no joints".into()));
    };
    let ch = joint_channels(joint);
    if column_of(&ch.position_columns, &ch.position_axes, 0).is_none()
        || column_of(&ch.position_columns, &ch.position_axes, 2).is_none()
    {
        return Err(BlendError::BadInput(format!(
            "root `{}` has no Xposition and Zposition channels: it cannot be moved on the floor",
            joint.name
        )));
    }
    if ch.three_axes().is_none() {
        return Err(BlendError::BadInput(format!(
            "root `{}` needs three rotation channels to be turned about the vertical",
            joint.name
        )));
    }
    Ok(())
}

/// One frame row moved on the floor by `t`: the [`mover`]'s world transform premultiplied by `t`,
/// written back as its local channels (joints above it unchanged).
///
/// # Errors
///
/// As [`check_movable`], or a row shorter than the hierarchy's channels.
pub fn move_row_on_floor(bvh: &Bvh, row: &[f64], t: &FloorTransform) -> Result<Vec<f64>, BlendError> {
    check_movable(bvh)?;
    let n = bvh.channel_count();
    if row.len() < n {
        return Err(BlendError::BadInput(format!("a frame row of {} values, {n} expected", row.len())));
    }
    let m = mover(bvh);
    let joint = &bvh.joints[m];
    let ch = joint_channels(joint);
    let mut out = row.to_vec();
    let world = world_transforms(bvh, row);
    let tiso = Isometry3::from_parts(
        Translation3::new(t.x, 0.0, t.z),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), t.theta),
    );
    let parent = joint.parent.and_then(|p| world.get(p).copied()).unwrap_or_else(Isometry3::identity);
    let local = parent.inverse() * tiso * world[m];
    set_local_rotation(bvh, &mut out, m, &local.rotation)?;
    for (&c, &axis) in ch.position_columns.iter().zip(&ch.position_axes) {
        out[c] = local.translation.vector[axis];
    }
    Ok(out)
}

/// `bvh` moved on the floor by `t`: every root joint's world transform premultiplied by `t` (its
/// position channels and rotation channels rewritten).
///
/// # Errors
///
/// A root without `Xposition` and `Zposition` channels or without three rotation channels.
pub fn move_on_floor(bvh: &Bvh, t: &FloorTransform) -> Result<Bvh, BlendError> {
    check_movable(bvh)?;
    let mut out = bvh.clone();
    for row in &mut out.frames {
        *row = move_row_on_floor(bvh, row, t)?;
    }
    Ok(out)
}

/// The C1 blend weight: `3 s^2 - 2 s^3` for `s` clamped to [0, 1].
pub fn smooth_weight(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

/// Slerp along the shorter arc; nearly equal (or exactly opposite) rotations fall back to a
/// normalised linear interpolation.
pub fn slerp(a: &UnitQuaternion<f64>, b: &UnitQuaternion<f64>, t: f64) -> UnitQuaternion<f64> {
    a.try_slerp(b, t, 1e-12).unwrap_or_else(|| {
        let bq = if a.coords.dot(&b.coords) < 0.0 { -b.into_inner() } else { b.into_inner() };
        let q = a.into_inner() * (1.0 - t) + bq * t;
        if q.norm() > 1e-12 {
            UnitQuaternion::from_quaternion(q)
        } else {
            *a
        }
    })
}

/// One frame row between `row_a` (weight `1 - w`) and `row_b` (weight `w`) of the same skeleton, as
/// described in the module docs (`chain` = [`trunk_chain`], blended in world space).
///
/// # Errors
///
/// Only for rows shorter than the hierarchy's channels.
pub fn blend_rows(bvh: &Bvh, chain: &[usize], row_a: &[f64], row_b: &[f64], w: f64) -> Result<Vec<f64>, BlendError> {
    let n = bvh.channel_count();
    if row_a.len() < n || row_b.len() < n {
        return Err(BlendError::BadInput(format!(
            "frame rows of {} and {} values, {n} expected",
            row_a.len(),
            row_b.len()
        )));
    }
    let mut out = row_a.to_vec();
    let (wa, wb) = (world_transforms(bvh, row_a), world_transforms(bvh, row_b));
    let mut world: Vec<Option<Isometry3<f64>>> = vec![None; bvh.joints.len()];
    for (j, joint) in bvh.joints.iter().enumerate() {
        let ch = joint_channels(joint);
        let in_chain = chain.contains(&j);
        if in_chain && ch.three_axes().is_some() {
            let r = slerp(&wa[j].rotation, &wb[j].rotation, w);
            let p = wa[j].translation.vector.lerp(&wb[j].translation.vector, w);
            let blended = Isometry3::from_parts(Translation3::from(p), r);
            let parent = joint.parent.and_then(|p| world[p]).unwrap_or_else(Isometry3::identity);
            let local = parent.inverse() * blended;
            set_local_rotation(bvh, &mut out, j, &local.rotation)?;
            for (&c, &axis) in ch.position_columns.iter().zip(&ch.position_axes) {
                out[c] = local.translation.vector[axis];
            }
            // What the channels realise (a component without a position channel keeps its OFFSET).
            world[j] = Some(parent * local_transform(bvh, &out, j));
            continue;
        }
        if ch.three_axes().is_some() {
            let q = slerp(&local_rotation(bvh, row_a, j), &local_rotation(bvh, row_b, j), w);
            set_local_rotation(bvh, &mut out, j, &q)?;
        } else {
            for &c in &ch.rotation_columns {
                out[c] = row_a[c] + w * wrap_degrees(row_b[c] - row_a[c]);
            }
        }
        for &c in &ch.position_columns {
            out[c] = (1.0 - w) * row_a[c] + w * row_b[c];
        }
        if in_chain {
            let parent = joint.parent.and_then(|p| world[p]).unwrap_or_else(Isometry3::identity);
            world[j] = Some(parent * local_transform(bvh, &out, j));
        }
    }
    Ok(out)
}

/// A joint's local transform in a row: the OFFSET with each position channel's component replaced,
/// then its rotation channels.
fn local_transform(bvh: &Bvh, row: &[f64], j: usize) -> Isometry3<f64> {
    let Some(joint) = bvh.joints.get(j) else { return Isometry3::identity() };
    let ch = joint_channels(joint);
    let mut t = Vector3::from(joint.offset);
    for (&c, &axis) in ch.position_columns.iter().zip(&ch.position_axes) {
        if let Some(v) = row.get(c) {
            t[axis] = *v;
        }
    }
    Isometry3::from_parts(Translation3::from(t), local_rotation(bvh, row, j))
}

/// Rewrite every three-axis joint's rotation nearest the previous frame's values (no 360-degree jumps,
/// no flips to the twin Euler solution), from frame `from` on. Rotations are unchanged.
///
/// # Errors
///
/// Only for rows shorter than the hierarchy's channels.
pub fn make_rotations_continuous(bvh: &mut Bvh, from: usize) -> Result<(), BlendError> {
    let joints: Vec<(usize, Vec<usize>)> = bvh
        .joints
        .iter()
        .enumerate()
        .filter_map(|(j, joint)| {
            let ch = joint_channels(joint);
            ch.three_axes().map(|_| (j, ch.rotation_columns))
        })
        .collect();
    let skeleton = Bvh { joints: bvh.joints.clone(), frame_time_s: bvh.frame_time_s, frames: Vec::new() };
    for f in from.max(1)..bvh.frames.len() {
        let (before, after) = bvh.frames.split_at_mut(f);
        let (prev, row) = (&before[f - 1], &mut after[0]);
        for (j, cols) in &joints {
            let q = local_rotation(&skeleton, row, *j);
            for &c in cols {
                row[c] = prev[c];
            }
            set_local_rotation(&skeleton, row, *j, &q)?;
        }
    }
    Ok(())
}

/// Blend A's frames `i .. i + k` into B's frames `j + 1 - k ..= j` (B already moved on the floor as it
/// should be) and return the output rows (A before, blended, B after) and the blended range.
///
/// # Errors
///
/// Windows out of range, mismatched skeletons (rows).
pub fn stitch(a: &Bvh, i: usize, b: &Bvh, j: usize, k: usize) -> Result<(Vec<Vec<f64>>, Range<usize>), BlendError> {
    let (ra, rb) = super::metric::window_ranges(a.frames.len(), i, b.frames.len(), j, k)?;
    let chain = trunk_chain(a);
    let mut rows: Vec<Vec<f64>> = a.frames[..i].to_vec();
    let start = rows.len();
    for (t, (fa, fb)) in ra.zip(rb).enumerate() {
        let w = smooth_weight((t + 1) as f64 / k as f64);
        rows.push(blend_rows(a, &chain, &a.frames[fa], &b.frames[fb], w)?);
    }
    let end = rows.len();
    rows.extend_from_slice(&b.frames[j + 1..]);
    Ok((rows, start..end))
}

/// Blend the end of `a` into the start of `b` (see the module docs).
///
/// # Errors
///
/// Different skeletons (naming the first difference), different frame times, clips shorter than the
/// window, a zero window, a root that cannot be moved on the floor.
pub fn blend(a: &Bvh, b: &Bvh, opts: &BlendOptions) -> Result<Blended, BlendError> {
    same_skeleton(a, b)?;
    let k = opts.window;
    if k < 2 {
        return Err(BlendError::BadInput(format!("the blend window must be at least 2 frames (got {k})")));
    }
    for (name, c) in [("A", a), ("B", b)] {
        if c.frames.len() < k {
            return Err(BlendError::BadInput(format!(
                "clip {name} has {} frames, fewer than the {k}-frame window: use a smaller --window",
                c.frames.len()
            )));
        }
    }
    let rel = (a.frame_time_s - b.frame_time_s).abs() / a.frame_time_s.max(b.frame_time_s);
    // Frame times are written with ~6 significant digits: 1e-4 relative tells one rate from another.
    if rel > 1e-4 {
        return Err(BlendError::BadInput(format!(
            "the clips' frame times differ ({} s and {} s): resample one first",
            a.frame_time_s, b.frame_time_s
        )));
    }
    if !(opts.search_fraction > 0.0 && opts.search_fraction <= 1.0) {
        return Err(BlendError::BadInput(format!("search fraction {} is not in (0, 1]", opts.search_fraction)));
    }
    let (na, nb) = (a.frames.len(), b.frames.len());
    let span = |n: usize| (((n - k) as f64 * opts.search_fraction).round() as usize).min(n - k);
    let i_range = na - k - span(na)..na - k + 1;
    let j_range = k - 1..k + span(nb);
    let (ca, cb) = (ClipCloud::body(a), ClipCloud::body(b));
    let (i, j, dissimilarity) = match opts.metric {
        BlendMetric::PointCloud => {
            let grid = distance_grid(&ca, i_range, &cb, j_range, k, &opts.point_weights)?;
            let (i, j, d) = grid.argmin().ok_or_else(|| BlendError::BadInput("empty search range".into()))?;
            (i, j, d.max(0.0).sqrt())
        }
        BlendMetric::Dof => {
            let mut best = (0, 0, f64::INFINITY);
            for i in i_range.clone() {
                for j in j_range.clone() {
                    let d = dof_distance(a, i, b, j, k)?;
                    if d < best.2 {
                        best = (i, j, d);
                    }
                }
            }
            best
        }
    };
    let weights = CloudWeights { point: opts.point_weights.clone(), window: Vec::new() };
    let al = window_distance(&ca, i, &cb, j, k, &weights)?;
    let moved = move_on_floor(b, &al.transform)?;
    let (rows, seam) = stitch(a, i, &moved, j, k)?;
    let mut motion = Bvh { joints: a.joints.clone(), frame_time_s: a.frame_time_s, frames: rows };
    make_rotations_continuous(&mut motion, seam.start)?;
    let report = BlendReport {
        a_frame: i,
        b_frame: j,
        window: k,
        metric: opts.metric,
        dissimilarity,
        point_cloud_rms: al.rms(),
        dof_distance: dof_distance(a, i, b, j, k)?,
        transform: al.transform,
        seam,
    };
    Ok(Blended { motion, report })
}

/// Per point (joints, then End Sites) the largest frame-to-frame change of velocity over a motion,
/// `max_f |p(f + 1) - 2 p(f) + p(f - 1)|` (length unit per frame).
pub fn max_velocity_change(bvh: &Bvh) -> Vec<f64> {
    let pos: Vec<Vec<[f64; 3]>> = (0..bvh.frames.len()).map(|f| joint_world_positions(bvh, f)).collect();
    let n = pos.first().map_or(0, Vec::len);
    let mut out = vec![0.0f64; n];
    for f in 1..pos.len().saturating_sub(1) {
        for (p, o) in out.iter_mut().enumerate() {
            *o = o.max(second_difference(&pos[f - 1][p], &pos[f][p], &pos[f + 1][p]));
        }
    }
    out
}

fn second_difference(a: &[f64; 3], b: &[f64; 3], c: &[f64; 3]) -> f64 {
    ((c[0] - 2.0 * b[0] + a[0]).powi(2) + (c[1] - 2.0 * b[1] + a[1]).powi(2) + (c[2] - 2.0 * b[2] + a[2]).powi(2))
        .sqrt()
}

/// Per point (joints, then End Sites) the largest frame-to-frame change of position over a motion,
/// `max_f |p(f + 1) - p(f)|` (length unit per frame).
pub fn max_frame_step(bvh: &Bvh) -> Vec<f64> {
    let mut out: Vec<f64> = Vec::new();
    let mut prev: Option<Vec<[f64; 3]>> = None;
    for f in 0..bvh.frames.len() {
        let p = joint_world_positions(bvh, f);
        if let Some(q) = &prev {
            out.resize(p.len(), 0.0);
            for (n, o) in out.iter_mut().enumerate() {
                let d =
                    ((p[n][0] - q[n][0]).powi(2) + (p[n][1] - q[n][1]).powi(2) + (p[n][2] - q[n][2]).powi(2)).sqrt();
                *o = o.max(d);
            }
        }
        prev = Some(p);
    }
    out
}

/// The velocity-continuity check at a seam.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SeamCheck {
    /// Largest (velocity change at the seam) / (the source clips' largest velocity change), over
    /// points and frames; at most 1 passes.
    pub worst_ratio: f64,
    /// The point (joint or End Site name) where it is largest.
    pub worst_point: String,
    /// The output frame where it is largest.
    pub worst_frame: usize,
    /// That velocity change (length unit per frame).
    pub worst_change: f64,
}

/// Names of the points [`joint_world_positions`] returns: joints, then `<joint> End Site`.
pub fn point_names(bvh: &Bvh) -> Vec<String> {
    let mut names: Vec<String> = bvh.joints.iter().map(|j| j.name.clone()).collect();
    names.extend(bvh.joints.iter().filter(|j| j.end_site.is_some()).map(|j| format!("{} End Site", j.name)));
    names
}

/// The acceptance test of a seam: over output frames `frames` (widened by one on each side, so the
/// steps into and out of the blend count), every point's velocity change against `limit` (per point,
/// e.g. the largest of the source clips' [`max_velocity_change`]).
pub fn check_seam(out: &Bvh, frames: Range<usize>, limit: &[f64]) -> SeamCheck {
    let names = point_names(out);
    let mut check = SeamCheck { worst_ratio: 0.0, worst_point: String::new(), worst_frame: 0, worst_change: 0.0 };
    let lo = frames.start.saturating_sub(1).max(1);
    let hi = (frames.end + 1).min(out.frames.len().saturating_sub(1));
    for f in lo..hi {
        let (a, b, c) =
            (joint_world_positions(out, f - 1), joint_world_positions(out, f), joint_world_positions(out, f + 1));
        for p in 0..a.len().min(limit.len()) {
            let change = second_difference(&a[p], &b[p], &c[p]);
            let ratio = if limit[p] > 0.0 {
                change / limit[p]
            } else if change > 0.0 {
                f64::INFINITY
            } else {
                0.0
            };
            if ratio > check.worst_ratio {
                check = SeamCheck {
                    worst_ratio: ratio,
                    worst_point: names.get(p).cloned().unwrap_or_default(),
                    worst_frame: f,
                    worst_change: change,
                };
            }
        }
    }
    check
}

/// The largest of two per-point limits.
pub fn max_limits(a: &[f64], b: &[f64]) -> Vec<f64> {
    a.iter().zip(b).map(|(x, y)| x.max(*y)).collect()
}
