//! Frame dissimilarity between two skeleton motions.
//!
//! # The point-cloud metric (Kovar, Gleicher and Pighin 2002)
//!
//! The distance between frame `i` of clip A and frame `j` of clip B over a window of `k` frames
//! compares two point clouds: the world positions of every joint and End Site in A's frames
//! `i ..= i + k - 1` (the window *after* `i`, where a transition out of A starts) and in B's frames
//! `j - k + 1 ..= j` (the window *before* `j`, after which the motion continues in B), frame `i + t`
//! paired with frame `j - k + 1 + t`, as in the paper. Because a motion may be moved on the floor and
//! turned about the vertical without changing what it is, B's cloud is first moved by the rigid 2D
//! transform `T` (rotation `theta` about Y, then translation `(x0, z0)` in the floor plane) that
//! minimises the weighted sum of squared distances
//!
//! ```text
//! D = min_T  sum_n w_n |p_n - T p'_n|^2,   sum_n w_n = 1,
//! ```
//!
//! which has the paper's closed form: with weighted means `x̄, z̄` (A) and `x̄', z̄'` (B),
//! `theta = atan2(sum w (x z' - x' z) - (x̄ z̄' - x̄' z̄), sum w (x x' + z z') - (x̄ x̄' + z̄ z̄'))`,
//! `x0 = x̄ - x̄' cos theta - z̄' sin theta`, `z0 = z̄ + x̄' sin theta - z̄' cos theta`. The weights are
//! a per-point weight (joint importance) times a per-window-frame weight (e.g. a taper), normalised
//! to sum to 1, so `D` is a weighted mean squared distance in the clip's length unit squared and
//! `sqrt(D)` an RMS point distance. Y is up (the BVH convention; all reference files are Y-up).
//!
//! # The seed's metric
//!
//! [`dof_distance`]: the sum over the same window of the absolute differences of all degrees of
//! freedom (channel values; angle differences wrapped to (-180, 180] degrees). The root's floor-plane
//! position channels (`Xposition`, `Zposition` of the first root) are left out: where a clip is on the
//! floor is not what it is, and root alignment changes them anyway.

use std::ops::Range;

use crate::formats::bvh::{joint_world_positions, Bvh, Channel};

/// Why a distance cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricError {
    /// A window runs past a clip's frames.
    #[error(
        "window of {window} frames at frame {frame} does not fit clip {clip} of {frames} frames \
         (A's window starts at its frame, B's ends at it)"
    )]
    WindowOutOfRange {
        /// `"A"` or `"B"`.
        clip: &'static str,
        /// The frame asked for.
        frame: usize,
        /// The window length.
        window: usize,
        /// The clip's frame count.
        frames: usize,
    },
    /// The two clouds have different point counts, or the weights another length.
    #[error("{0}")]
    Mismatch(String),
    /// A window of zero frames, or weights that are negative, non-finite or all zero.
    #[error("{0}")]
    BadInput(String),
}

/// A rigid motion of the floor plane: rotation by `theta` (radians, right-handed about +Y, so +X turns
/// towards -Z) followed by the translation `(x, z)`. Heights are unchanged.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FloorTransform {
    /// Rotation about the vertical axis, radians.
    pub theta: f64,
    /// Translation along X after the rotation.
    pub x: f64,
    /// Translation along Z after the rotation.
    pub z: f64,
}

impl Default for FloorTransform {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl FloorTransform {
    /// The identity.
    pub const IDENTITY: FloorTransform = FloorTransform { theta: 0.0, x: 0.0, z: 0.0 };

    /// `T p`.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.theta.sin_cos();
        [c * p[0] + s * p[2] + self.x, p[1], -s * p[0] + c * p[2] + self.z]
    }

    /// The rotation part applied to a floor-plane vector `(x, z)`.
    pub fn rotate_xz(&self, x: f64, z: f64) -> (f64, f64) {
        let (s, c) = self.theta.sin_cos();
        (c * x + s * z, -s * x + c * z)
    }

    /// `self ∘ other`: first `other`, then `self`.
    pub fn compose(&self, other: &FloorTransform) -> FloorTransform {
        let p = self.apply([other.x, 0.0, other.z]);
        FloorTransform { theta: self.theta + other.theta, x: p[0], z: p[2] }
    }

    /// The inverse transform.
    pub fn inverse(&self) -> FloorTransform {
        let inv_rot = FloorTransform { theta: -self.theta, x: 0.0, z: 0.0 };
        let p = inv_rot.apply([self.x, 0.0, self.z]);
        FloorTransform { theta: -self.theta, x: -p[0], z: -p[2] }
    }
}

/// The point clouds of a clip: for every frame the world positions of every joint, then every End
/// Site (as [`joint_world_positions`]), computed once.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipCloud {
    /// Points in each frame.
    pub points_per_frame: usize,
    /// Frames in the clip.
    pub frames: usize,
    /// `frames * points_per_frame` positions, frame after frame.
    pub xyz: Vec<[f64; 3]>,
}

impl ClipCloud {
    /// Forward kinematics of every frame of `bvh`.
    pub fn from_bvh(bvh: &Bvh) -> ClipCloud {
        let mut xyz = Vec::new();
        let mut points_per_frame = 0;
        for f in 0..bvh.frames.len() {
            let p = joint_world_positions(bvh, f);
            points_per_frame = p.len();
            xyz.extend(p);
        }
        ClipCloud { points_per_frame, frames: bvh.frames.len(), xyz }
    }

    /// The body's clouds: only the pelvis ([`pelvis`]) and the joints and End Sites below it, so that
    /// a static or unrelated joint above the pelvis (Bandai's `joint_Root`, which stays at the origin
    /// while the body walks) does not count as part of the pose.
    pub fn body(bvh: &Bvh) -> ClipCloud {
        let keep = body_points(bvh);
        let mut xyz = Vec::with_capacity(bvh.frames.len() * keep.len());
        for f in 0..bvh.frames.len() {
            let p = joint_world_positions(bvh, f);
            xyz.extend(keep.iter().filter_map(|&n| p.get(n).copied()));
        }
        ClipCloud { points_per_frame: keep.len(), frames: bvh.frames.len(), xyz }
    }

    /// The points of one frame (empty past the end).
    pub fn frame(&self, f: usize) -> &[[f64; 3]] {
        let n = self.points_per_frame;
        self.xyz.get(f * n..(f + 1) * n).unwrap_or(&[])
    }
}

/// The joints from the first root down the chain of single-child joints: the last one is the pelvis
/// (the first joint with several children, or a leaf). Empty for an empty hierarchy.
pub fn trunk_chain(bvh: &Bvh) -> Vec<usize> {
    let mut chain = Vec::new();
    if bvh.joints.is_empty() {
        return chain;
    }
    let mut c = 0;
    loop {
        chain.push(c);
        let children: Vec<usize> = (c + 1..bvh.joints.len()).filter(|&k| bvh.joints[k].parent == Some(c)).collect();
        match children.as_slice() {
            &[only] => c = only,
            _ => return chain,
        }
    }
}

/// The pelvis joint ([`trunk_chain`]'s last joint): the one whose floor position is "where the body is".
pub fn pelvis(bvh: &Bvh) -> usize {
    trunk_chain(bvh).last().copied().unwrap_or(0)
}

/// Indices into [`joint_world_positions`]'s output of the pelvis, every joint below it, and their
/// End Sites.
pub fn body_points(bvh: &Bvh) -> Vec<usize> {
    let root = pelvis(bvh);
    let mut inside = vec![false; bvh.joints.len()];
    for (j, joint) in bvh.joints.iter().enumerate() {
        inside[j] = j == root || joint.parent.is_some_and(|p| p < j && inside[p]);
    }
    let mut out: Vec<usize> = (0..bvh.joints.len()).filter(|&j| inside[j]).collect();
    let mut end = bvh.joints.len();
    for (j, joint) in bvh.joints.iter().enumerate() {
        if joint.end_site.is_some() {
            if inside[j] {
                out.push(end);
            }
            end += 1;
        }
    }
    out
}

/// Weights of the point-cloud metric: per point of a frame (joint importance) and per frame of the
/// window (e.g. a taper). Empty vectors mean uniform weights.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CloudWeights {
    /// One weight per point of a frame, or empty.
    pub point: Vec<f64>,
    /// One weight per frame of the window, or empty.
    pub window: Vec<f64>,
}

/// The result of aligning B's window onto A's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    /// The transform that moves B's cloud onto A's.
    pub transform: FloorTransform,
    /// The weighted mean squared distance after alignment (length unit squared).
    pub distance: f64,
}

impl Alignment {
    /// `sqrt(distance)`: the RMS point distance, in the clip's length unit.
    pub fn rms(&self) -> f64 {
        self.distance.max(0.0).sqrt()
    }
}

fn check_weights(w: &[f64], what: &str) -> Result<(), MetricError> {
    if w.iter().any(|v| !v.is_finite() || *v < 0.0) {
        return Err(MetricError::BadInput(format!("{what} weights must be finite and non-negative")));
    }
    Ok(())
}

/// The optimal floor transform `T` moving cloud `b` onto cloud `a` (pairs `a[n]`, `b[n]`, weights `w`
/// normalised inside; empty `w` = uniform) and the weighted mean squared distance after it.
///
/// # Errors
///
/// Different lengths, empty clouds, or weights that are negative, non-finite or sum to zero.
pub fn align_clouds(a: &[[f64; 3]], b: &[[f64; 3]], w: &[f64]) -> Result<Alignment, MetricError> {
    if a.len() != b.len() {
        return Err(MetricError::Mismatch(format!("clouds of {} and {} points", a.len(), b.len())));
    }
    if a.is_empty() {
        return Err(MetricError::BadInput("empty point clouds".into()));
    }
    if !w.is_empty() && w.len() != a.len() {
        return Err(MetricError::Mismatch(format!("{} weights for {} points", w.len(), a.len())));
    }
    check_weights(w, "point")?;
    let weight = |n: usize| if w.is_empty() { 1.0 } else { w[n] };
    let total: f64 = (0..a.len()).map(weight).sum();
    if total <= 0.0 || !total.is_finite() {
        return Err(MetricError::BadInput("the weights sum to zero".into()));
    }
    let (mut xa, mut za, mut xb, mut zb) = (0.0, 0.0, 0.0, 0.0);
    for n in 0..a.len() {
        let wn = weight(n) / total;
        xa += wn * a[n][0];
        za += wn * a[n][2];
        xb += wn * b[n][0];
        zb += wn * b[n][2];
    }
    // Cross terms of the centred clouds (centring first keeps them exact for far-away clouds).
    let (mut dot, mut cross) = (0.0, 0.0);
    for n in 0..a.len() {
        let wn = weight(n) / total;
        let (x, z) = (a[n][0] - xa, a[n][2] - za);
        let (xp, zp) = (b[n][0] - xb, b[n][2] - zb);
        dot += wn * (x * xp + z * zp);
        cross += wn * (x * zp - z * xp);
    }
    let theta = if dot == 0.0 && cross == 0.0 { 0.0 } else { cross.atan2(dot) };
    let (s, c) = theta.sin_cos();
    let transform = FloorTransform { theta, x: xa - xb * c - zb * s, z: za + xb * s - zb * c };
    let mut distance = 0.0;
    for n in 0..a.len() {
        let wn = weight(n) / total;
        let q = transform.apply(b[n]);
        distance += wn * ((a[n][0] - q[0]).powi(2) + (a[n][1] - q[1]).powi(2) + (a[n][2] - q[2]).powi(2));
    }
    Ok(Alignment { transform, distance })
}

/// The two windows' frame ranges: A's `i ..= i + k - 1`, B's `j - k + 1 ..= j`.
///
/// # Errors
///
/// [`MetricError::WindowOutOfRange`] or a zero window.
pub fn window_ranges(
    a_frames: usize,
    i: usize,
    b_frames: usize,
    j: usize,
    k: usize,
) -> Result<(std::ops::Range<usize>, std::ops::Range<usize>), MetricError> {
    if k == 0 {
        return Err(MetricError::BadInput("the window must be at least one frame".into()));
    }
    if i + k > a_frames {
        return Err(MetricError::WindowOutOfRange { clip: "A", frame: i, window: k, frames: a_frames });
    }
    if j + 1 < k || j >= b_frames {
        return Err(MetricError::WindowOutOfRange { clip: "B", frame: j, window: k, frames: b_frames });
    }
    Ok((i..i + k, j + 1 - k..j + 1))
}

/// The point-cloud distance between frame `i` of A and frame `j` of B over `k` frames (see the module
/// docs), with the transform that aligns B's window onto A's.
///
/// # Errors
///
/// Windows out of range, clouds of different skeletons (point counts), bad weights.
pub fn window_distance(
    a: &ClipCloud,
    i: usize,
    b: &ClipCloud,
    j: usize,
    k: usize,
    weights: &CloudWeights,
) -> Result<Alignment, MetricError> {
    if a.points_per_frame != b.points_per_frame {
        return Err(MetricError::Mismatch(format!(
            "clips with {} and {} points per frame (not the same skeleton)",
            a.points_per_frame, b.points_per_frame
        )));
    }
    let (ra, rb) = window_ranges(a.frames, i, b.frames, j, k)?;
    let n = a.points_per_frame;
    if !weights.point.is_empty() && weights.point.len() != n {
        return Err(MetricError::Mismatch(format!("{} point weights for {n} points", weights.point.len())));
    }
    if !weights.window.is_empty() && weights.window.len() != k {
        return Err(MetricError::Mismatch(format!("{} window weights for a window of {k}", weights.window.len())));
    }
    check_weights(&weights.point, "point")?;
    check_weights(&weights.window, "window")?;
    let mut pa = Vec::with_capacity(n * k);
    let mut pb = Vec::with_capacity(n * k);
    let mut w = Vec::new();
    let uniform = weights.point.is_empty() && weights.window.is_empty();
    for (t, (fa, fb)) in ra.zip(rb).enumerate() {
        pa.extend_from_slice(a.frame(fa));
        pb.extend_from_slice(b.frame(fb));
        if !uniform {
            let wt = weights.window.get(t).copied().unwrap_or(1.0);
            w.extend((0..n).map(|p| wt * weights.point.get(p).copied().unwrap_or(1.0)));
        }
    }
    align_clouds(&pa, &pb, &w)
}

/// Point-cloud distances (weighted mean squared, as [`window_distance`]) for every `i` in `i` and `j`
/// in `j`, computed together.
#[derive(Debug, Clone, PartialEq)]
pub struct DistanceGrid {
    /// A's frames (rows).
    pub i: Range<usize>,
    /// B's frames (columns).
    pub j: Range<usize>,
    /// `d[(i - i.start) * j.len() + (j - j.start)]`.
    pub d: Vec<f64>,
}

impl DistanceGrid {
    /// The distance at `(i, j)`, if inside the grid.
    pub fn get(&self, i: usize, j: usize) -> Option<f64> {
        if self.i.contains(&i) && self.j.contains(&j) {
            self.d.get((i - self.i.start) * self.j.len() + (j - self.j.start)).copied()
        } else {
            None
        }
    }

    /// The least distance and where (first in row-major order on ties).
    pub fn argmin(&self) -> Option<(usize, usize, f64)> {
        let cols = self.j.len();
        let (at, d) =
            self.d.iter().enumerate().fold(
                (None, f64::INFINITY),
                |(at, best), (n, &d)| {
                    if d < best {
                        (Some(n), d)
                    } else {
                        (at, best)
                    }
                },
            );
        at.map(|n| (self.i.start + n / cols, self.j.start + n % cols, d))
    }
}

/// A clip's clouds laid out for fast cross terms: per frame the weighted and plain coordinates
/// (x and z centred on the clip's mean, which the alignment ignores, to keep sums small), and per frame
/// the weighted means and mean squared norm.
#[derive(Debug, Clone)]
pub(crate) struct FrameTable {
    pub(crate) n: usize,
    /// Per frame, per point: `w x`, `w y`, `w z`.
    pub(crate) wx: Vec<f64>,
    pub(crate) wy: Vec<f64>,
    pub(crate) wz: Vec<f64>,
    /// Per frame, per point: `x`, `y`, `z`.
    pub(crate) x: Vec<f64>,
    pub(crate) y: Vec<f64>,
    pub(crate) z: Vec<f64>,
    /// Per frame: `sum w x`, `sum w z`, `sum w |p|^2`.
    pub(crate) mx: Vec<f64>,
    pub(crate) mz: Vec<f64>,
    pub(crate) sq: Vec<f64>,
}

impl FrameTable {
    /// `w` normalised point weights (sum 1, length `cloud.points_per_frame`).
    pub(crate) fn new(cloud: &ClipCloud, w: &[f64]) -> FrameTable {
        let n = cloud.points_per_frame;
        let count = cloud.xyz.len().max(1) as f64;
        let (cx, cz) = cloud.xyz.iter().fold((0.0, 0.0), |(a, b), p| (a + p[0] / count, b + p[2] / count));
        let total = cloud.frames * n;
        let mut t = FrameTable {
            n,
            wx: Vec::with_capacity(total),
            wy: Vec::with_capacity(total),
            wz: Vec::with_capacity(total),
            x: Vec::with_capacity(total),
            y: Vec::with_capacity(total),
            z: Vec::with_capacity(total),
            mx: Vec::with_capacity(cloud.frames),
            mz: Vec::with_capacity(cloud.frames),
            sq: Vec::with_capacity(cloud.frames),
        };
        for f in 0..cloud.frames {
            let (mut mx, mut mz, mut sq) = (0.0, 0.0, 0.0);
            for (p, q) in cloud.frame(f).iter().enumerate() {
                let (x, y, z) = (q[0] - cx, q[1], q[2] - cz);
                let wp = w[p];
                t.x.push(x);
                t.y.push(y);
                t.z.push(z);
                t.wx.push(wp * x);
                t.wy.push(wp * y);
                t.wz.push(wp * z);
                mx += wp * x;
                mz += wp * z;
                sq += wp * (x * x + y * y + z * z);
            }
            t.mx.push(mx);
            t.mz.push(mz);
            t.sq.push(sq);
        }
        t
    }

    /// Cross terms of frame `fa` of `self` (weighted) with frame `fb` of `b`:
    /// `(sum w (x x' + z z'), sum w (x z' - z x'), sum w y y')`.
    #[inline]
    pub(crate) fn cross(&self, fa: usize, b: &FrameTable, fb: usize) -> (f64, f64, f64) {
        let n = self.n;
        let (ra, rb) = (fa * n..fa * n + n, fb * n..fb * n + n);
        let (wx, wy, wz) = (&self.wx[ra.clone()], &self.wy[ra.clone()], &self.wz[ra]);
        let (x, y, z) = (&b.x[rb.clone()], &b.y[rb.clone()], &b.z[rb]);
        let (mut dot, mut crs, mut yy) = (0.0, 0.0, 0.0);
        for p in 0..n {
            dot += wx[p] * x[p] + wz[p] * z[p];
            crs += wx[p] * z[p] - wz[p] * x[p];
            yy += wy[p] * y[p];
        }
        (dot, crs, yy)
    }
}

/// Window sums of A's and B's per-frame stats and the cross terms -> the aligned distance.
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) fn distance_from_sums(
    k: f64,
    (mxa, mza, sqa): (f64, f64, f64),
    (mxb, mzb, sqb): (f64, f64, f64),
    (dot, crs, yy): (f64, f64, f64),
) -> f64 {
    let (xa, za, xb, zb) = (mxa / k, mza / k, mxb / k, mzb / k);
    let a = dot / k - (xa * xb + za * zb);
    let b = crs / k - (xa * zb - za * xb);
    let d = sqa / k + sqb / k - 2.0 * yy / k - (xa * xa + za * za) - (xb * xb + zb * zb) - 2.0 * (a * a + b * b).sqrt();
    d.max(0.0)
}

/// Normalised point weights (sum 1) for `n` points; empty = uniform.
pub(crate) fn normalised_weights(w: &[f64], n: usize) -> Result<Vec<f64>, MetricError> {
    if w.is_empty() {
        return Ok(vec![1.0 / n.max(1) as f64; n]);
    }
    if w.len() != n {
        return Err(MetricError::Mismatch(format!("{} point weights for {n} points", w.len())));
    }
    check_weights(w, "point")?;
    let total: f64 = w.iter().sum();
    if total <= 0.0 {
        return Err(MetricError::BadInput("the point weights sum to zero".into()));
    }
    Ok(w.iter().map(|v| v / total).collect())
}

/// A clip's [`FrameTable`] with prefix sums of its per-frame stats: any window's distance in
/// `O(k * points)`, any grid of windows by sliding sums.
#[derive(Debug, Clone)]
pub(crate) struct Prepared {
    pub(crate) table: FrameTable,
    px: Vec<f64>,
    pz: Vec<f64>,
    ps: Vec<f64>,
}

impl Prepared {
    /// `w`: normalised point weights.
    pub(crate) fn new(cloud: &ClipCloud, w: &[f64]) -> Prepared {
        let table = FrameTable::new(cloud, w);
        let prefix = |v: &[f64]| {
            let mut p = vec![0.0; v.len() + 1];
            for (n, x) in v.iter().enumerate() {
                p[n + 1] = p[n] + x;
            }
            p
        };
        let (px, pz, ps) = (prefix(&table.mx), prefix(&table.mz), prefix(&table.sq));
        Prepared { table, px, pz, ps }
    }

    /// Frames.
    pub(crate) fn frames(&self) -> usize {
        self.px.len() - 1
    }

    fn stats(&self, start: usize, k: usize) -> (f64, f64, f64) {
        (self.px[start + k] - self.px[start], self.pz[start + k] - self.pz[start], self.ps[start + k] - self.ps[start])
    }

    /// The distance of the window starting at `i` here and ending at `j` in `b` (caller checks ranges).
    pub(crate) fn cell(&self, i: usize, b: &Prepared, j: usize, k: usize) -> f64 {
        let sb = j + 1 - k;
        let (mut dot, mut crs, mut yy) = (0.0, 0.0, 0.0);
        for t in 0..k {
            let (d, c, y) = self.table.cross(i + t, &b.table, sb + t);
            dot += d;
            crs += c;
            yy += y;
        }
        distance_from_sums(k as f64, self.stats(i, k), b.stats(sb, k), (dot, crs, yy))
    }

    /// Distances along one diagonal: B's window starts at `i + dd` for `i` in `i_range` (caller checks
    /// ranges), by sliding sums.
    pub(crate) fn diagonal(&self, i_range: Range<usize>, b: &Prepared, dd: i64, k: usize) -> Vec<f64> {
        let kf = k as f64;
        let mut out = Vec::with_capacity(i_range.len());
        let (mut dot, mut crs, mut yy) = (0.0, 0.0, 0.0);
        for (step, i) in i_range.enumerate() {
            let sb = (i as i64 + dd) as usize;
            if step % 64 == 0 {
                (dot, crs, yy) = (0.0, 0.0, 0.0);
                for t in 0..k {
                    let (x, c, y) = self.table.cross(i + t, &b.table, sb + t);
                    dot += x;
                    crs += c;
                    yy += y;
                }
            } else {
                let (d0, c0, y0) = self.table.cross(i - 1, &b.table, sb - 1);
                let (d1, c1, y1) = self.table.cross(i + k - 1, &b.table, sb + k - 1);
                dot += d1 - d0;
                crs += c1 - c0;
                yy += y1 - y0;
            }
            out.push(distance_from_sums(kf, self.stats(i, k), b.stats(sb, k), (dot, crs, yy)));
        }
        out
    }

    /// Distances of every window pair of the grid, row-major (caller checks ranges).
    pub(crate) fn grid(&self, i_range: Range<usize>, b: &Prepared, j_range: Range<usize>, k: usize) -> Vec<f64> {
        let cols = j_range.len();
        let mut d = vec![0.0; i_range.len() * cols];
        if d.is_empty() {
            return d;
        }
        // Diagonal: B's window start = i + off, off = j - k + 1 - i.
        let off_lo = j_range.start as i64 - k as i64 + 1 - (i_range.end as i64 - 1);
        let off_hi = j_range.end as i64 - 1 - k as i64 + 1 - i_range.start as i64;
        for off in off_lo..=off_hi {
            // i such that j = i + off + k - 1 lies in j_range.
            let lo = (i_range.start as i64).max(j_range.start as i64 - off - k as i64 + 1);
            let hi = (i_range.end as i64).min(j_range.end as i64 - off - k as i64 + 1);
            if lo >= hi {
                continue;
            }
            let (lo, hi) = (lo as usize, hi as usize);
            for (i, v) in (lo..hi).zip(self.diagonal(lo..hi, b, off, k)) {
                let j = (i as i64 + off) as usize + k - 1;
                d[(i - i_range.start) * cols + (j - j_range.start)] = v;
            }
        }
        d
    }
}

/// The point-cloud distance (uniform window weights, `point_weights` per point or empty) for every
/// window pair `i` in `i_range` (A's window starts at `i`) and `j` in `j_range` (B's ends at `j`).
///
/// Each diagonal of the grid (fixed `j - i`) shares its frame pairs, so the window sums of the cross
/// terms slide along it: one new frame pair per cell instead of `k` (refreshed every 64 cells to
/// bound rounding drift). The per-cell result agrees with [`window_distance`] to rounding.
///
/// # Errors
///
/// Windows out of range, different point counts, bad weights.
pub fn distance_grid(
    a: &ClipCloud,
    i_range: Range<usize>,
    b: &ClipCloud,
    j_range: Range<usize>,
    k: usize,
    point_weights: &[f64],
) -> Result<DistanceGrid, MetricError> {
    if a.points_per_frame != b.points_per_frame {
        return Err(MetricError::Mismatch(format!(
            "clips with {} and {} points per frame (not the same skeleton)",
            a.points_per_frame, b.points_per_frame
        )));
    }
    if k == 0 {
        return Err(MetricError::BadInput("the window must be at least one frame".into()));
    }
    let mut grid = DistanceGrid { i: i_range.clone(), j: j_range.clone(), d: Vec::new() };
    if i_range.is_empty() || j_range.is_empty() {
        grid.i = i_range.start..i_range.start;
        grid.j = j_range.start..j_range.start;
        return Ok(grid);
    }
    window_ranges(a.frames, i_range.end - 1, b.frames, j_range.start, k)?;
    window_ranges(a.frames, i_range.start, b.frames, j_range.end - 1, k)?;
    let w = normalised_weights(point_weights, a.points_per_frame)?;
    let (pa, pb) = (Prepared::new(a, &w), Prepared::new(b, &w));
    grid.d = pa.grid(i_range, &pb, j_range, k);
    Ok(grid)
}

/// `d` wrapped into (-180, 180].
pub fn wrap_degrees(d: f64) -> f64 {
    let r = d - 360.0 * (d / 360.0).round();
    if r <= -180.0 {
        r + 360.0
    } else {
        r
    }
}

/// The seed's metric: the sum over the window (A's frames `i ..= i + k - 1` against B's
/// `j - k + 1 ..= j`) of the absolute differences of every channel, rotation differences wrapped to
/// (-180, 180] degrees, the root's `Xposition` and `Zposition` left out (see the module docs). Units
/// mix degrees and length, as in the seed.
///
/// # Errors
///
/// Windows out of range, or clips whose channel layouts differ.
pub fn dof_distance(a: &Bvh, i: usize, b: &Bvh, j: usize, k: usize) -> Result<f64, MetricError> {
    let columns = dof_columns(a, b)?;
    let (ra, rb) = window_ranges(a.frames.len(), i, b.frames.len(), j, k)?;
    let mut sum = 0.0;
    for (fa, fb) in ra.zip(rb) {
        let (ra, rb) = (&a.frames[fa], &b.frames[fb]);
        for &(c, rotation) in &columns {
            let (x, y) = (ra.get(c).copied().unwrap_or(0.0), rb.get(c).copied().unwrap_or(0.0));
            sum += if rotation { wrap_degrees(x - y).abs() } else { (x - y).abs() };
        }
    }
    Ok(sum)
}

/// The columns the seed's metric compares, each with whether it is a rotation.
fn dof_columns(a: &Bvh, b: &Bvh) -> Result<Vec<(usize, bool)>, MetricError> {
    if a.joints.len() != b.joints.len()
        || a.joints.iter().zip(&b.joints).any(|(x, y)| x.channels != y.channels || x.channel_offset != y.channel_offset)
    {
        return Err(MetricError::Mismatch("the clips' channel layouts differ (not the same skeleton)".into()));
    }
    let mut out = Vec::new();
    for (jn, joint) in a.joints.iter().enumerate() {
        for (m, ch) in joint.channels.iter().enumerate() {
            let root_floor = jn == 0 && matches!(ch, Channel::Xposition | Channel::Zposition);
            if !root_floor {
                out.push((joint.channel_offset + m, !ch.is_position()));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
// Exact comparisons are intended: values worked out by hand in binary-exact arithmetic.
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64;

    fn random_cloud(rng: &mut Pcg64, n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|_| [rng.gen_range(-100.0..100.0), rng.gen_range(0.0..180.0), rng.gen_range(-100.0..100.0)])
            .collect()
    }

    fn sq_dist(a: &[[f64; 3]], b: &[[f64; 3]], w: &[f64], t: &FloorTransform) -> f64 {
        let total: f64 = w.iter().sum();
        a.iter()
            .zip(b)
            .zip(w)
            .map(|((p, q), wn)| {
                let q = t.apply(*q);
                wn / total * ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
            })
            .sum()
    }

    #[test]
    fn transform_algebra() {
        let a = FloorTransform { theta: 0.7, x: 3.0, z: -2.0 };
        let b = FloorTransform { theta: -1.9, x: -5.0, z: 11.0 };
        let p = [1.5, 2.0, -4.0];
        let ab = a.compose(&b).apply(p);
        let direct = a.apply(b.apply(p));
        let back = a.inverse().apply(a.apply(p));
        for m in 0..3 {
            // Three rotations and translations of O(10) values: rounding ~1e-14.
            assert!((ab[m] - direct[m]).abs() < 1e-12);
            assert!((back[m] - p[m]).abs() < 1e-12);
        }
        // +X turns towards -Z for a positive angle (right-handed about +Y).
        let r = FloorTransform { theta: std::f64::consts::FRAC_PI_2, x: 0.0, z: 0.0 }.apply([1.0, 0.0, 0.0]);
        assert!((r[2] + 1.0).abs() < 1e-15 && r[0].abs() < 1e-15);
    }

    #[test]
    fn closed_form_recovers_a_rigid_floor_motion_exactly() {
        let mut rng = Pcg64::seed_from_u64(7);
        for _ in 0..50 {
            let a = random_cloud(&mut rng, 40);
            let t = FloorTransform {
                theta: rng.gen_range(-3.1..3.1),
                x: rng.gen_range(-500.0..500.0),
                z: rng.gen_range(-500.0..500.0),
            };
            // b = T^-1 a, so T moves b onto a.
            let inv = t.inverse();
            let b: Vec<[f64; 3]> = a.iter().map(|p| inv.apply(*p)).collect();
            let al = align_clouds(&a, &b, &[]).unwrap();
            let scale: f64 = a.iter().map(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sum::<f64>() / 40.0;
            // "Exact": the distance is rounding only, 1e-9 relative to the clouds' mean squared size.
            assert!(al.distance <= 1e-9 * scale, "distance {} (scale {scale})", al.distance);
            let dt = (al.transform.theta - t.theta + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            // Angle and translation to 1e-9 relative (translations up to 500 units).
            assert!(dt.abs() < 1e-9, "theta {} vs {}", al.transform.theta, t.theta);
            assert!((al.transform.x - t.x).abs() < 1e-9 * 500.0);
            assert!((al.transform.z - t.z).abs() < 1e-9 * 500.0);
        }
    }

    #[test]
    fn closed_form_matches_brute_force_over_angles_and_is_symmetric() {
        let mut rng = Pcg64::seed_from_u64(11);
        for trial in 0..20 {
            let n = 5 + trial;
            let a = random_cloud(&mut rng, n);
            let b = random_cloud(&mut rng, n);
            let w: Vec<f64> = (0..n).map(|_| rng.gen_range(0.1..2.0)).collect();
            let al = align_clouds(&a, &b, &w).unwrap();
            // Brute force: for each angle the best translation is the one matching the weighted means
            // (exact for fixed theta); 36,000 angles (0.01 degree steps), then the minimum.
            let total: f64 = w.iter().sum();
            let mean = |c: &[[f64; 3]], m: usize| c.iter().zip(&w).map(|(p, wn)| wn * p[m]).sum::<f64>() / total;
            let (xa, za, xb, zb) = (mean(&a, 0), mean(&a, 2), mean(&b, 0), mean(&b, 2));
            let mut best = f64::INFINITY;
            for s in 0..36_000 {
                let theta = (s as f64 / 100.0).to_radians();
                let rot = FloorTransform { theta, x: 0.0, z: 0.0 };
                let q = rot.apply([xb, 0.0, zb]);
                let t = FloorTransform { theta, x: xa - q[0], z: za - q[2] };
                best = best.min(sq_dist(&a, &b, &w, &t));
            }
            // The closed form is the true minimum: never above the grid's best; the grid is within a
            // 0.005-degree step of it, whose cost is second order: (8.7e-5 rad)^2 * |cloud|^2 ~ 1e-4.
            assert!(al.distance <= best + 1e-9 * best, "closed form {} > brute force {best}", al.distance);
            assert!(best - al.distance <= 1e-6 * best, "brute force {best} far below closed form {}", al.distance);
            // Its own distance formula agrees with applying the transform.
            let direct = sq_dist(&a, &b, &w, &al.transform);
            assert!((direct - al.distance).abs() <= 1e-12 * direct.max(1.0));
            // Symmetric: aligning a onto b gives the same distance and the inverse transform.
            let ba = align_clouds(&b, &a, &w).unwrap();
            assert!((ba.distance - al.distance).abs() <= 1e-9 * al.distance, "{} vs {}", ba.distance, al.distance);
            let inv = al.transform.inverse();
            let dt = (ba.transform.theta - inv.theta + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            assert!(dt.abs() < 1e-9);
        }
    }

    #[test]
    fn errors_not_panics() {
        assert!(matches!(align_clouds(&[[0.0; 3]], &[], &[]), Err(MetricError::Mismatch(_))));
        assert!(matches!(align_clouds(&[], &[], &[]), Err(MetricError::BadInput(_))));
        assert!(matches!(align_clouds(&[[0.0; 3]], &[[0.0; 3]], &[0.0]), Err(MetricError::BadInput(_))));
        assert!(matches!(align_clouds(&[[0.0; 3]], &[[0.0; 3]], &[f64::NAN]), Err(MetricError::BadInput(_))));
        let c = ClipCloud { points_per_frame: 1, frames: 3, xyz: vec![[0.0; 3]; 3] };
        let w = CloudWeights::default();
        assert!(window_distance(&c, 0, &c, 2, 3, &w).is_ok());
        assert!(matches!(window_distance(&c, 1, &c, 2, 3, &w), Err(MetricError::WindowOutOfRange { clip: "A", .. })));
        assert!(matches!(window_distance(&c, 0, &c, 1, 3, &w), Err(MetricError::WindowOutOfRange { clip: "B", .. })));
        assert!(matches!(window_distance(&c, 0, &c, 3, 1, &w), Err(MetricError::WindowOutOfRange { clip: "B", .. })));
        assert!(window_distance(&c, 0, &c, 0, 0, &w).is_err());
    }

    #[test]
    fn wrap() {
        assert_eq!(wrap_degrees(190.0), -170.0);
        assert_eq!(wrap_degrees(-180.0), 180.0);
        assert_eq!(wrap_degrees(540.0), 180.0);
        assert_eq!(wrap_degrees(-359.0), 1.0);
    }

    use crate::formats::reference_bvh as reference;

    /// The clip moved on the floor: the root's world transform premultiplied by `t`.
    fn moved(bvh: &Bvh, t: &FloorTransform) -> Bvh {
        use crate::motion::rotation::{joint_channels, local_rotation, set_local_rotation};
        use nalgebra::{UnitQuaternion, Vector3};
        let mut out = bvh.clone();
        let ch = joint_channels(&bvh.joints[0]);
        let col = |axis: usize| ch.position_columns[ch.position_axes.iter().position(|&a| a == axis).unwrap()];
        let ry = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), t.theta);
        for row in &mut out.frames {
            let q = ry * local_rotation(bvh, row, 0);
            let p = t.apply([row[col(0)], row[col(1)], row[col(2)]]);
            row[col(0)] = p[0];
            row[col(2)] = p[2];
            set_local_rotation(bvh, row, 0, &q).unwrap();
        }
        out
    }

    #[test]
    fn reference_clip_against_itself_moved_on_the_floor() {
        for (name, k) in [("cmu_131_01.bvh", 40), ("bandai1_walk_normal_001.bvh", 10)] {
            let Some(bvh) = reference(name) else { return };
            let t = FloorTransform { theta: 2.3, x: 137.0, z: -59.0 };
            let other = moved(&bvh, &t);
            let (ca, cb) = (ClipCloud::from_bvh(&bvh), ClipCloud::from_bvh(&other));
            let size =
                ca.xyz.iter().map(|p| p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sum::<f64>() / ca.xyz.len() as f64;
            for i in [0, ca.frames / 3, ca.frames - k] {
                let al = window_distance(&ca, i, &cb, i + k - 1, k, &CloudWeights::default()).unwrap();
                // Zero to 1e-9 relative to the clouds' mean squared size: the round trip through Euler
                // angles and forward kinematics is exact to ~1e-13 relative.
                assert!(al.distance <= 1e-9 * size, "{name} frame {i}: D {} (size {size})", al.distance);
                // B was moved by t, so the alignment is t's inverse.
                let inv = t.inverse();
                assert!((al.transform.theta - inv.theta).abs() < 1e-9, "{name}: {:?} vs {inv:?}", al.transform);
                assert!((al.transform.x - inv.x).abs() < 1e-9 * 500.0 && (al.transform.z - inv.z).abs() < 1e-9 * 500.0);
            }
            // The seed's metric: the moved copy differs only in root yaw/position, so within one frame it is
            // not zero, but a clip against itself is.
            assert_eq!(dof_distance(&bvh, 5, &bvh, 5 + k - 1, k).unwrap(), 0.0);
            // Symmetric in the sense of the paper's windows: D(A_i, B_j) with A, B swapped and the window
            // reversed gives the same value for a clip against itself at two places.
            let d1 = window_distance(&ca, 10, &ca, 100 + k - 1, k, &CloudWeights::default()).unwrap();
            let d2 = window_distance(&ca, 100, &ca, 10 + k - 1, k, &CloudWeights::default()).unwrap();
            assert!((d1.distance - d2.distance).abs() <= 1e-9 * d1.distance, "{name}: {d1:?} vs {d2:?}");
            assert!(d1.distance > 0.0);
        }
    }
    #[test]
    fn grid_matches_direct_windows() {
        let mut rng = Pcg64::seed_from_u64(5);
        let mk = |rng: &mut Pcg64, frames: usize| {
            let mut xyz = Vec::new();
            let mut base = random_cloud(rng, 9);
            for _ in 0..frames {
                for p in &mut base {
                    p[0] += rng.gen_range(-3.0..3.0) + 4.0;
                    p[1] += rng.gen_range(-3.0..3.0);
                    p[2] += rng.gen_range(-3.0..3.0) - 1.0;
                }
                xyz.extend(base.iter().copied());
            }
            ClipCloud { points_per_frame: 9, frames, xyz }
        };
        let (a, b) = (mk(&mut rng, 300), mk(&mut rng, 250));
        let w: Vec<f64> = (0..9).map(|_| rng.gen_range(0.5..2.0)).collect();
        let k = 12;
        let grid = distance_grid(&a, 20..288, &b, 11..200, k, &w).unwrap();
        let weights = CloudWeights { point: w.clone(), window: Vec::new() };
        let mut worst = 0.0f64;
        for i in (20..288).step_by(7) {
            for j in (11..200).step_by(5) {
                let direct = window_distance(&a, i, &b, j, k, &weights).unwrap().distance;
                let size = 1e4 + direct;
                worst = worst.max((grid.get(i, j).unwrap() - direct).abs() / size);
            }
        }
        // The sums form subtracts terms of the clouds' squared size (~1e4 after centring; the clips
        // drift ~1000 units): 1e-9 of that is far above f64 rounding and far below any real difference.
        assert!(worst < 1e-9, "worst relative difference {worst:e}");
        let (i, j, d) = grid.argmin().unwrap();
        assert!(grid.d.iter().all(|&x| x >= d));
        assert_eq!(grid.get(i, j), Some(d));
        assert!(distance_grid(&a, 0..290, &b, 11..20, k, &w).is_err());
        assert!(distance_grid(&a, 0..10, &b, 10..20, k, &w).is_err());
    }
}
