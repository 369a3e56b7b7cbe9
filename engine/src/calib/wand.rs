//! Wand calibration of a whole stage: find the wand in every camera's blobs, initialise every camera's
//! pose from pairwise essential matrices, chain them into one frame, and scale by the wand length.
//! [`super::bundle`] then refines everything and [`super::floor`] puts the world on the floor.
//!
//! # The wand
//! Three markers on a straight line, end A, a middle marker nearer end A than end B, and end B (the
//! middle marker must be off-centre, as on commercial wands, so the ends can be told apart in an image:
//! the middle divides the wand at a fraction below 0.46). Only the end-to-end length is needed
//! (`--wand-length`); the middle marker's position is estimated with the rest.
//!
//! # Initialisation
//! 1. In each camera, each frame: the wand is the one triple of blobs that is collinear (within
//!    [`WandOptions::collinearity_px`] plus 2 % of its length, to allow for lens distortion) with its
//!    middle blob dividing it at a fraction in `0.15..0.46`; frames with no such triple, or more than one,
//!    are skipped in that camera.
//! 2. For each camera pair sharing at least [`WandOptions::min_shared_frames`] frames: the essential
//!    matrix by the normalised 8-point algorithm inside RANSAC (Sampson error, seeded), refitted on its
//!    inliers, decomposed into the 4 poses and chosen by cheirality; the baseline is scaled so that the
//!    median triangulated wand length equals the given length.
//! 3. A maximum spanning tree over the pairs (weight: inlier frames) chains every camera to the
//!    reference camera (the one with the most wand frames), whose frame is the initial world.

use nalgebra::{Isometry3, Matrix3, Point2, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};

use crate::camera::{CameraFromWorld, CameraModel};
use crate::reconstruct::triangulate::triangulate_rays;

/// The smallest and largest fraction of the wand at which the middle marker may sit (from the nearer end).
const MIDDLE_FRACTION_RANGE: (f64, f64) = (0.15, 0.46);

/// One genlock tick of a wand take: for every camera, the wand's three blobs (end A, middle, end B)
/// when that camera saw it unambiguously.
#[derive(Debug, Clone, PartialEq)]
pub struct WandFrame {
    /// The genlock tick.
    pub tick: u64,
    /// Per camera (calibration order): the wand's pixels `[a, middle, b]`, or `None`.
    pub views: Vec<Option<[Point2<f64>; 3]>>,
}

/// Settings of the wand initialisation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WandOptions {
    /// Wand length, end marker centre to end marker centre, m.
    pub wand_length_m: f64,
    /// How far the middle blob may sit off the line through the ends, px (plus 2 % of the wand's length
    /// in the image, for lens distortion).
    pub collinearity_px: f64,
    /// Camera pairs need this many shared wand frames to be used for initialisation.
    pub min_shared_frames: usize,
    /// A camera needs this many wand frames to be calibrated at all.
    pub min_frames_per_camera: usize,
    /// RANSAC inlier threshold (Sampson distance), px at the nominal focal length.
    pub ransac_threshold_px: f64,
    /// RANSAC iterations per pair.
    pub ransac_iterations: usize,
    /// Seed of the RANSAC sampler.
    pub seed: u64,
}

impl Default for WandOptions {
    fn default() -> Self {
        WandOptions {
            wand_length_m: 0.5,
            collinearity_px: 2.0,
            min_shared_frames: 30,
            min_frames_per_camera: 100,
            ransac_threshold_px: 3.0,
            ransac_iterations: 400,
            seed: 0x5741_4e44,
        }
    }
}

/// Why a wand initialisation failed. Each names the camera and what to do.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WandError {
    /// A camera never saw the wand.
    #[error("camera {camera} never saw the wand: check that it is connected and not masked, and wave the wand where it can see it")]
    NeverSaw {
        /// The camera.
        camera: String,
    },
    /// A camera saw the wand too rarely.
    #[error("camera {camera} saw the wand in only {frames} frames (at least {needed} needed): wave the wand longer in its view")]
    TooFewViews {
        /// The camera.
        camera: String,
        /// Frames it saw the wand in.
        frames: usize,
        /// Frames needed.
        needed: usize,
    },
    /// The wand never moved in a camera's view (a static prop, or an L-frame take given as a wand take).
    #[error("camera {camera} saw a wand that never moved (it stayed within {extent_px:.0} px): wave the wand through the whole volume; is this an L-frame take?")]
    Static {
        /// The camera.
        camera: String,
        /// How far the wand's end moved in the image, px.
        extent_px: f64,
    },
    /// A camera shares too few wand frames with any other camera.
    #[error("camera {camera} shares too few wand frames with the other cameras to be placed: wave the wand where it and its neighbours see it together")]
    Unconnected {
        /// The camera.
        camera: String,
    },
    /// The input is inconsistent.
    #[error("wand calibration: {0}")]
    Input(String),
}

/// Find the wand among one camera's blobs: the unique collinear triple with an off-centre middle.
/// Returns `[end A (nearer the middle), middle, end B]`. Frames with more than 12 blobs are skipped
/// (220 triples; a wand capture with so many reflections needs masking first).
pub fn identify_wand(blobs: &[Point2<f64>], collinearity_px: f64) -> Option<[Point2<f64>; 3]> {
    if blobs.len() < 3 || blobs.len() > 12 {
        return None;
    }
    let mut found: Option<[Point2<f64>; 3]> = None;
    let n = blobs.len();
    for i in 0..n {
        for j in i + 1..n {
            for k in j + 1..n {
                let t = [blobs[i], blobs[j], blobs[k]];
                // The ends are the farthest-apart pair.
                let d = [(t[1] - t[2]).norm(), (t[0] - t[2]).norm(), (t[0] - t[1]).norm()];
                let mid = (0..3).max_by(|&a, &b| d[a].total_cmp(&d[b])).unwrap_or(0);
                let (e1, e2) = (t[(mid + 1) % 3], t[(mid + 2) % 3]);
                let m = t[mid];
                let len = (e2 - e1).norm();
                if len < 10.0 {
                    continue;
                }
                let dir = (e2 - e1) / len;
                let off = ((m - e1).x * dir.y - (m - e1).y * dir.x).abs();
                if off > collinearity_px + 0.02 * len {
                    continue;
                }
                let s = (m - e1).dot(&dir) / len;
                let (a, b, frac) = if s < 0.5 { (e1, e2, s) } else { (e2, e1, 1.0 - s) };
                if !(MIDDLE_FRACTION_RANGE.0..MIDDLE_FRACTION_RANGE.1).contains(&frac) {
                    continue;
                }
                if found.is_some() {
                    return None; // ambiguous
                }
                found = Some([a, m, b]);
            }
        }
    }
    found
}

/// A small deterministic generator for RANSAC samples (splitmix64).
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

/// The essential matrix from >= 8 correspondences of normalised (undistorted) image points with
/// `x2^T E x1 = 0`, by least squares on the 9 entries (smallest eigenvector of `A^T A`), projected
/// onto the essential manifold (two equal singular values, one zero).
pub fn essential_8point(x1: &[Vector2<f64>], x2: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    if x1.len() < 8 || x1.len() != x2.len() {
        return None;
    }
    let mut ata = nalgebra::SMatrix::<f64, 9, 9>::zeros();
    for (a, b) in x1.iter().zip(x2) {
        let row = nalgebra::SVector::<f64, 9>::from_column_slice(&[
            b.x * a.x,
            b.x * a.y,
            b.x,
            b.y * a.x,
            b.y * a.y,
            b.y,
            a.x,
            a.y,
            1.0,
        ]);
        ata += row * row.transpose();
    }
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig.eigenvalues.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    let v = eig.eigenvectors.column(imin);
    let e = Matrix3::new(v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8]);
    let svd = e.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = (svd.singular_values[0] + svd.singular_values[1]) / 2.0;
    Some(u * Matrix3::from_diagonal(&Vector3::new(s, s, 0.0)) * vt)
}

/// Sampson distance of a correspondence to the epipolar constraint, squared normalised units.
pub fn sampson_sq(e: &Matrix3<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    let x1 = Vector3::new(a.x, a.y, 1.0);
    let x2 = Vector3::new(b.x, b.y, 1.0);
    let ex1 = e * x1;
    let etx2 = e.transpose() * x2;
    let num = x2.dot(&ex1);
    let den = ex1.x * ex1.x + ex1.y * ex1.y + etx2.x * etx2.x + etx2.y * etx2.y;
    if den <= 0.0 {
        f64::INFINITY
    } else {
        num * num / den
    }
}

/// Two-view linear triangulation in normalised coordinates; camera 1 at the origin, camera 2 at
/// `x2 ~ r x1 + t`. Returns the point in camera 1's frame.
fn triangulate_pair(r: &Rotation3<f64>, t: &Vector3<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> Option<Point3<f64>> {
    // Midpoint of the closest points of the two rays.
    let d1 = Vector3::new(a.x, a.y, 1.0);
    let c2 = -(r.inverse() * t);
    let d2 = r.inverse() * Vector3::new(b.x, b.y, 1.0);
    let w0 = -c2;
    let (aa, bb, cc) = (d1.dot(&d1), d1.dot(&d2), d2.dot(&d2));
    let (dd, ee) = (d1.dot(&w0), d2.dot(&w0));
    let den = aa * cc - bb * bb;
    if den.abs() < 1e-12 {
        return None;
    }
    let s = (bb * ee - cc * dd) / den;
    let u = (aa * ee - bb * dd) / den;
    Some(Point3::from((d1 * s + (c2 + d2 * u)) / 2.0))
}

/// Decompose an essential matrix into the relative pose (`x2 ~ r x1 + t`, `|t| = 1`) that puts the
/// most correspondences in front of both cameras.
pub fn decompose_essential(
    e: &Matrix3<f64>,
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
) -> Option<(Rotation3<f64>, Vector3<f64>)> {
    let svd = e.svd(true, true);
    let (mut u, mut vt) = (svd.u?, svd.v_t?);
    if u.determinant() < 0.0 {
        u = -u;
    }
    if vt.determinant() < 0.0 {
        vt = -vt;
    }
    let w = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
    let t0: Vector3<f64> = u.column(2).into();
    let candidates = [(u * w * vt, t0), (u * w * vt, -t0), (u * w.transpose() * vt, t0), (u * w.transpose() * vt, -t0)];
    let mut best: Option<(usize, Rotation3<f64>, Vector3<f64>)> = None;
    for (rm, t) in candidates {
        let r = Rotation3::from_matrix_unchecked(rm);
        let front = x1
            .iter()
            .zip(x2)
            .filter(|(a, b)| triangulate_pair(&r, &t, a, b).is_some_and(|p| p.z > 0.0 && (r * p.coords + t).z > 0.0))
            .count();
        if best.as_ref().is_none_or(|(n, _, _)| front > *n) {
            best = Some((front, r, t));
        }
    }
    best.map(|(_, r, t)| (r, t))
}

/// RANSAC over the 8-point essential matrix: the inlier mask of the best model (Sampson distance below
/// `threshold` normalised units) and the model refitted on its inliers.
pub fn essential_ransac(
    x1: &[Vector2<f64>],
    x2: &[Vector2<f64>],
    threshold: f64,
    iterations: usize,
    seed: u64,
) -> Option<(Matrix3<f64>, Vec<bool>)> {
    let n = x1.len();
    if n < 8 || n != x2.len() {
        return None;
    }
    let mut rng = SplitMix(seed);
    let th2 = threshold * threshold;
    let mut best: Option<(usize, Matrix3<f64>)> = None;
    let (mut s1, mut s2) = (Vec::with_capacity(8), Vec::with_capacity(8));
    for _ in 0..iterations {
        s1.clear();
        s2.clear();
        let mut picked = [usize::MAX; 8];
        let mut k = 0;
        while k < 8 {
            let i = rng.below(n);
            if !picked[..k].contains(&i) {
                picked[k] = i;
                s1.push(x1[i]);
                s2.push(x2[i]);
                k += 1;
            }
        }
        let Some(e) = essential_8point(&s1, &s2) else { continue };
        let count = x1.iter().zip(x2).filter(|(a, b)| sampson_sq(&e, a, b) < th2).count();
        if best.as_ref().is_none_or(|(c, _)| count > *c) {
            best = Some((count, e));
        }
    }
    let (_, e) = best?;
    let mask: Vec<bool> = x1.iter().zip(x2).map(|(a, b)| sampson_sq(&e, a, b) < th2).collect();
    let (i1, i2): (Vec<_>, Vec<_>) =
        x1.iter().zip(x2).zip(&mask).filter(|(_, m)| **m).map(|((a, b), _)| (*a, *b)).unzip();
    let refit = essential_8point(&i1, &i2).unwrap_or(e);
    let mask: Vec<bool> = x1.iter().zip(x2).map(|(a, b)| sampson_sq(&refit, a, b) < th2).collect();
    Some((refit, mask))
}

/// A camera pair's relative pose from the wand: `j_from_i`, metric (scaled by the wand length).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairPose {
    /// First camera.
    pub i: usize,
    /// Second camera.
    pub j: usize,
    /// Camera j's frame from camera i's.
    pub j_from_i: Isometry3<f64>,
    /// Wand frames consistent with the pose.
    pub inlier_frames: usize,
}

/// Wand frames per camera.
pub fn frames_per_camera(frames: &[WandFrame], cameras: usize) -> Vec<usize> {
    let mut n = vec![0; cameras];
    for f in frames {
        for (c, v) in f.views.iter().enumerate().take(cameras) {
            if v.is_some() {
                n[c] += 1;
            }
        }
    }
    n
}

/// Relative pose of cameras `i` and `j` from the frames both saw the wand in, or `None` when they share
/// too few or the geometry is degenerate.
pub fn pair_pose(
    cameras: &[CameraModel],
    frames: &[WandFrame],
    i: usize,
    j: usize,
    opts: &WandOptions,
) -> Option<PairPose> {
    let norm = |c: usize, p: &Point2<f64>| {
        let (x, y) = cameras[c].pixel_to_normalised(p);
        Vector2::new(x, y)
    };
    type Pair<'a> = (&'a [Point2<f64>; 3], &'a [Point2<f64>; 3]);
    let shared: Vec<Pair> =
        frames.iter().filter_map(|f| Some((f.views.get(i)?.as_ref()?, f.views.get(j)?.as_ref()?))).collect();
    if shared.len() < opts.min_shared_frames {
        return None;
    }
    let (mut x1, mut x2) = (Vec::with_capacity(shared.len() * 3), Vec::with_capacity(shared.len() * 3));
    for (a, b) in &shared {
        for k in 0..3 {
            x1.push(norm(i, &a[k]));
            x2.push(norm(j, &b[k]));
        }
    }
    let f = 0.5 * (cameras[i].intrinsics.fx + cameras[j].intrinsics.fx);
    let (e, mask) = essential_ransac(
        &x1,
        &x2,
        opts.ransac_threshold_px / f,
        opts.ransac_iterations,
        opts.seed ^ (i * 64 + j) as u64,
    )?;
    let (i1, i2): (Vec<_>, Vec<_>) =
        x1.iter().zip(&x2).zip(&mask).filter(|(_, m)| **m).map(|((a, b), _)| (*a, *b)).unzip();
    let (r, t) = decompose_essential(&e, &i1, &i2)?;
    // Scale: median wand length over frames whose six points are all inliers.
    let mut lengths = Vec::new();
    let mut inlier_frames = 0;
    for k in 0..shared.len() {
        if mask[3 * k] && mask[3 * k + 1] && mask[3 * k + 2] {
            inlier_frames += 1;
            let a = triangulate_pair(&r, &t, &x1[3 * k], &x2[3 * k]);
            let b = triangulate_pair(&r, &t, &x1[3 * k + 2], &x2[3 * k + 2]);
            if let (Some(a), Some(b)) = (a, b) {
                lengths.push((a - b).norm());
            }
        }
    }
    if lengths.len() < opts.min_shared_frames / 2 {
        return None;
    }
    lengths.sort_by(f64::total_cmp);
    let median = lengths[lengths.len() / 2];
    if !(median.is_finite() && median > 0.0) {
        return None;
    }
    let scale = opts.wand_length_m / median;
    let q = UnitQuaternion::from_rotation_matrix(&r);
    Some(PairPose { i, j, j_from_i: Isometry3::from_parts(Translation3::from(t * scale), q), inlier_frames })
}

/// Initial poses of every camera: pairwise poses chained along a maximum spanning tree from the
/// reference camera (the one with the most wand frames), whose frame becomes the world. The cameras'
/// intrinsics and distortion are the guesses they came with.
pub fn initial_poses(
    cameras: &[CameraModel],
    frames: &[WandFrame],
    opts: &WandOptions,
) -> Result<(Vec<CameraFromWorld>, Vec<PairPose>), WandError> {
    let n = cameras.len();
    if n < 2 {
        return Err(WandError::Input(format!("{n} camera(s): a wand calibration needs at least 2")));
    }
    let counts = frames_per_camera(frames, n);
    for (c, &k) in counts.iter().enumerate() {
        if k == 0 {
            return Err(WandError::NeverSaw { camera: cameras[c].name.clone() });
        }
        if k < opts.min_frames_per_camera {
            return Err(WandError::TooFewViews {
                camera: cameras[c].name.clone(),
                frames: k,
                needed: opts.min_frames_per_camera,
            });
        }
    }
    for (c, cam) in cameras.iter().enumerate() {
        let (mut lo, mut hi) = (Vector2::repeat(f64::INFINITY), Vector2::repeat(f64::NEG_INFINITY));
        for v in frames.iter().filter_map(|f| f.views.get(c)?.as_ref()) {
            lo = lo.inf(&v[0].coords);
            hi = hi.sup(&v[0].coords);
        }
        let extent_px = (hi - lo).max();
        if extent_px < 0.05 * cam.width as f64 {
            return Err(WandError::Static { camera: cam.name.clone(), extent_px });
        }
    }
    let mut pairs = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            if let Some(p) = pair_pose(cameras, frames, i, j, opts) {
                pairs.push(p);
            }
        }
    }
    let reference = (0..n).max_by_key(|&c| counts[c]).unwrap_or(0);
    let mut pose: Vec<Option<Isometry3<f64>>> = vec![None; n];
    pose[reference] = Some(Isometry3::identity());
    loop {
        // Prim: the strongest pair linking a placed camera to an unplaced one.
        let next = pairs.iter().filter(|p| pose[p.i].is_some() != pose[p.j].is_some()).max_by_key(|p| p.inlier_frames);
        let Some(p) = next else { break };
        if let Some(pi) = pose[p.i] {
            pose[p.j] = Some(p.j_from_i * pi);
        } else if let Some(pj) = pose[p.j] {
            pose[p.i] = Some(p.j_from_i.inverse() * pj);
        }
    }
    let mut out = Vec::with_capacity(n);
    for (c, p) in pose.into_iter().enumerate() {
        match p {
            Some(p) => out.push(CameraFromWorld(p)),
            None => return Err(WandError::Unconnected { camera: cameras[c].name.clone() }),
        }
    }
    Ok((out, pairs))
}

/// Triangulate each wand marker of each frame from every camera that saw it (least squares over rays).
/// `None` for markers seen by fewer than two cameras.
pub fn triangulate_wand(cameras: &[CameraModel], frame: &WandFrame) -> [Option<Point3<f64>>; 3] {
    let mut out = [None; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let rays: Vec<_> =
            frame.views.iter().enumerate().filter_map(|(c, v)| Some(cameras.get(c)?.ray(&v.as_ref()?[k]))).collect();
        if rays.len() >= 2 {
            *o = triangulate_rays(&rays);
        }
    }
    out
}

/// The result of [`solve_wand`].
#[derive(Debug, Clone)]
pub struct WandSolution {
    /// The calibrated cameras, in the reference camera's frame (metric; no floor yet).
    pub cameras: Vec<CameraModel>,
    /// Index of the reference camera (its frame is the solution's world).
    pub reference: usize,
    /// The pairwise initial poses that were used.
    pub pairs: Vec<PairPose>,
    /// The frames in the adjustment (indices into the input frames).
    pub frames_used: Vec<usize>,
    /// The refined wand markers, three per used frame (A, middle, B).
    pub points: Vec<Point3<f64>>,
    /// The bundle adjustment's result (observations in `problem` order).
    pub bundle: super::bundle::BundleResult,
    /// The observations adjusted (camera, point, pixel).
    pub observations: Vec<super::bundle::Observation>,
}

/// Calibrate a stage from wand frames: [`initial_poses`], then one bundle adjustment over every
/// camera's pose, intrinsics and distortion (as `bundle.flags` say) and every wand marker, each frame's
/// end markers tied to the wand length. `cameras` carry the starting intrinsics (nominal lens) and the
/// sensor sizes; their poses are ignored. At most `max_frames` frames are used, evenly spread.
pub fn solve_wand(
    cameras: &[CameraModel],
    frames: &[WandFrame],
    opts: &WandOptions,
    bundle: &super::bundle::BundleOptions,
    max_frames: usize,
    progress: &mut dyn FnMut(&super::bundle::BundleProgress),
) -> Result<WandSolution, WandError> {
    use super::bundle::{bundle_adjust, BundleProblem, DistanceConstraint, Observation, RigidGroup};
    let (poses, pairs) = initial_poses(cameras, frames, opts)?;
    let counts = frames_per_camera(frames, cameras.len());
    let reference = (0..cameras.len()).max_by_key(|&c| counts[c]).unwrap_or(0);
    let mut start: Vec<CameraModel> = cameras.to_vec();
    for (c, p) in start.iter_mut().zip(&poses) {
        c.camera_from_world = *p;
    }
    // Put the reference camera first so the bundle's gauge (camera 0 fixed) is the reference frame.
    let mut order: Vec<usize> = (0..cameras.len()).collect();
    order.swap(0, reference);
    let reordered: Vec<CameraModel> = order.iter().map(|&c| start[c].clone()).collect();
    let step = frames.len().div_ceil(max_frames.max(1)).max(1);
    let mut problem = BundleProblem { cameras: reordered, ..BundleProblem::default() };
    let mut frames_used = Vec::new();
    for (fi, f) in frames.iter().enumerate().step_by(step) {
        if f.views.iter().filter(|v| v.is_some()).count() < 2 {
            continue;
        }
        let pts = triangulate_wand(&start, f);
        let (Some(a), Some(m), Some(b)) = (pts[0], pts[1], pts[2]) else { continue };
        // A frame far off the wand length at the start is a mislabelled wand: leave it out.
        if ((a - b).norm() - opts.wand_length_m).abs() > 0.2 * opts.wand_length_m {
            continue;
        }
        let base = problem.points.len();
        problem.points.extend([a, m, b]);
        for (slot, &c) in order.iter().enumerate() {
            if let Some(v) = f.views.get(c).and_then(|v| v.as_ref()) {
                for (k, px) in v.iter().enumerate() {
                    problem.observations.push(Observation { camera: slot, point: base + k, pixel: *px });
                }
            }
        }
        problem.groups.push(RigidGroup {
            points: vec![base, base + 1, base + 2],
            distances: vec![DistanceConstraint { a: 0, b: 2, length_m: opts.wand_length_m }],
        });
        frames_used.push(fi);
    }
    if frames_used.len() < 10 {
        return Err(WandError::Input(format!(
            "only {} wand frames could be triangulated from the initial poses: is --wand-length right?",
            frames_used.len()
        )));
    }
    let mut bopts = bundle.clone();
    bopts.fix_first_pose = true;
    if bopts.flags.len() == cameras.len() {
        bopts.flags = order.iter().map(|&c| bundle.flags[c]).collect();
    }
    let result = bundle_adjust(&problem, &bopts, progress).map_err(|e| WandError::Input(e.to_string()))?;
    // Back to the input camera order.
    let mut out = cameras.to_vec();
    for (slot, &c) in order.iter().enumerate() {
        out[c] = result.cameras[slot].clone();
    }
    let observations = problem.observations.iter().map(|o| Observation { camera: order[o.camera], ..*o }).collect();
    let mut per_camera = vec![super::bundle::CameraStats::default(); cameras.len()];
    for (slot, &c) in order.iter().enumerate() {
        per_camera[c] = result.per_camera[slot];
    }
    let points = result.points.clone();
    let bundle_result = super::bundle::BundleResult { cameras: out.clone(), per_camera, ..result };
    Ok(WandSolution { cameras: out, reference, pairs, frames_used, points, bundle: bundle_result, observations })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Distortion;

    fn ring(n: usize) -> Vec<CameraModel> {
        crate::test_ring::Ring {
            radius_m: 4.0,
            heights_m: [2.3, 2.7],
            focal_px: 1150.0,
            distortion: Distortion::default(),
            target_z_m: 0.9,
        }
        .cameras(n)
    }

    fn wand(k: usize) -> [Point3<f64>; 3] {
        let t = k as f64 * 0.05;
        let c = Point3::new(1.1 * (0.7 * t).sin(), 1.1 * (0.9 * t + 1.0).sin(), 1.0 + 0.6 * (1.3 * t).sin());
        let d = Vector3::new((2.0 * t).cos(), (2.0 * t).sin(), 0.5 * (1.7 * t).sin()).normalize();
        [c - d * 0.25, c + d * (0.36 * 0.5 - 0.25), c + d * 0.25]
    }

    fn frames(cams: &[CameraModel], n: usize) -> Vec<WandFrame> {
        (0..n)
            .map(|k| {
                let w = wand(k);
                WandFrame {
                    tick: k as u64,
                    views: cams
                        .iter()
                        .map(|c| {
                            let p = [c.project(&w[0])?, c.project(&w[1])?, c.project(&w[2])?];
                            p.iter().all(|q| c.in_image(q)).then_some(p)
                        })
                        .collect(),
                }
            })
            .collect()
    }

    /// Identification survives shuffling and a stray blob, and orders the ends by the middle marker.
    #[test]
    fn identifies_the_wand_among_blobs() {
        let a = Point2::new(100.0, 100.0);
        let b = Point2::new(400.0, 200.0);
        let m = a + (b - a) * 0.36;
        let stray = Point2::new(600.0, 50.0);
        let got = identify_wand(&[stray, b, m, a], 2.0).unwrap();
        assert_eq!(got, [a, m, b]);
        // A centred middle marker cannot tell the ends apart: refused.
        let centred = a + (b - a) * 0.5;
        assert!(identify_wand(&[a, centred, b], 2.0).is_none());
        // Not collinear: refused.
        assert!(identify_wand(&[a, m + Vector2::new(0.0, 30.0), b], 2.0).is_none());
    }

    /// Exact correspondences: the essential matrix gives the true relative pose (rotation to 1e-9 rad,
    /// direction of translation to 1e-9), and the wand scale makes it metric to 1e-9 m.
    #[test]
    fn pair_pose_is_exact_on_exact_data() {
        let cams = ring(8);
        let fr = frames(&cams, 400);
        let opts = WandOptions { wand_length_m: 0.5, ..WandOptions::default() };
        let p = pair_pose(&cams, &fr, 0, 1, &opts).unwrap();
        let truth = cams[1].camera_from_world.0 * cams[0].camera_from_world.0.inverse();
        let dr = (p.j_from_i.rotation.inverse() * truth.rotation).angle();
        let dt = (p.j_from_i.translation.vector - truth.translation.vector).norm();
        assert!(dr < 1e-9 && dt < 1e-9, "rotation {dr} rad, translation {dt} m");
    }

    /// Chained over the ring, every camera lands on its true pose relative to the reference camera;
    /// with 0.3 px noise, within 1 cm and 0.2 degrees: a start the bundle adjustment converges from.
    #[test]
    fn chained_poses_match_truth() {
        let cams = ring(8);
        let mut fr = frames(&cams, 600);
        let mut rng = SplitMix(7);
        let mut gauss = || {
            let u1 = (rng.next() >> 11) as f64 / (1u64 << 53) as f64 + 1e-300;
            let u2 = (rng.next() >> 11) as f64 / (1u64 << 53) as f64;
            (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
        };
        for f in &mut fr {
            for p in f.views.iter_mut().flatten() {
                for q in p.iter_mut() {
                    q.x += 0.3 / 2f64.sqrt() * gauss();
                    q.y += 0.3 / 2f64.sqrt() * gauss();
                }
            }
        }
        let (poses, _) = initial_poses(&cams, &fr, &WandOptions::default()).unwrap();
        let counts = frames_per_camera(&fr, cams.len());
        let reference = (0..cams.len()).max_by_key(|&c| counts[c]).unwrap();
        let world_from_ref = cams[reference].camera_from_world.0.inverse();
        for (c, p) in poses.iter().enumerate() {
            let est = p.0 * world_from_ref.inverse(); // camera from true world, via the reference frame
            let truth = cams[c].camera_from_world.0;
            let centre_err = (est.inverse().translation.vector - truth.inverse().translation.vector).norm();
            let rot_err = (est.rotation.inverse() * truth.rotation).angle().to_degrees();
            assert!(centre_err < 0.01 && rot_err < 0.2, "cam{c}: {centre_err} m, {rot_err} deg");
        }
    }

    #[test]
    fn a_camera_that_never_saw_the_wand_is_named() {
        let cams = ring(4);
        let mut fr = frames(&cams, 300);
        for f in &mut fr {
            f.views[2] = None;
        }
        let e = initial_poses(&cams, &fr, &WandOptions::default()).unwrap_err();
        assert!(e.to_string().contains("cam2 never saw the wand"), "{e}");
    }
}
