//! Sparse bundle adjustment: cameras (pose, intrinsics, distortion) and 3D points refined together on
//! the reprojection error, with optional rigid point groups (a calibration wand: 2-4 points per frame
//! with known distances between them).
//!
//! Method: Levenberg-Marquardt on the robust cost
//! `sum_obs rho(|r_obs|^2) + sum_constraints ((|p_i - p_j| - L) / sigma)^2` with IRLS weights for
//! `rho`. Each point group's block (`3k x 3k`, `k` = points in the group, `k = 1` for a free point) is
//! eliminated by the Schur complement, leaving a dense reduced camera system (the free camera
//! parameters, at most `15 n_cams` square) solved by Cholesky. The work per iteration is linear in
//! the number of observations (the Schur update of a group costs the square of the number of cameras
//! that see it); the full `J^T J` is never formed.
//!
//! Outliers: an outer loop of passes with a shrinking threshold (like aniposelib: e.g. 15 px down to
//! 2 px over 6 passes). At the start of each pass, observations whose reprojection error exceeds
//! the pass threshold are dropped for that pass, and a point left with fewer than two observations
//! is held out of the pass altogether.
//!
//! Camera parameters, per camera, in this order (the flags of [`CameraFlags`] pick the free ones):
//! pose `[dw (3), dt (3)]` with the left update `R <- so3_exp(dw) R`, `t <- t + dt`; intrinsics
//! `fx, fy, cx, cy` (skew held fixed); distortion `k1, k2, p1, p2, k3`.
//!
//! [`refine_from_observations`] is the whole pipeline for aniposelib-style data (a camera x point
//! array of pixels, NaN = not seen): robust N-view triangulation with the starting calibration, the
//! bundle adjustment, and re-triangulation with the refined cameras.

use nalgebra::{DMatrix, DVector, Isometry3, Point2, Point3, Vector2, Vector3};

use crate::calib::anipose::PointObservations;
use crate::camera::jacobian::{project_with_jacobian, so3_exp, ProjectionJacobian};
use crate::camera::{CameraFromWorld, CameraModel, Ray};
use crate::reconstruct::triangulate::triangulate_rays;

/// Camera parameters per camera: pose 6, intrinsics 4, distortion 5.
pub const CAMERA_PARAMS: usize = 15;

/// Most points in one rigid group (a wand has 2-4 markers).
pub const MAX_GROUP_POINTS: usize = 4;

const MAX_GROUP_DIM: usize = 3 * MAX_GROUP_POINTS;

/// Which parameters of one camera are free.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CameraFlags {
    /// The 6 pose parameters (rotation and translation).
    pub pose: bool,
    /// `fx, fy, cx, cy`.
    pub intrinsics: [bool; 4],
    /// `k1, k2, p1, p2, k3`.
    pub distortion: [bool; 5],
    /// Keep `fy / fx` as it is: with `fx` free, `fy` moves with it (one focal parameter) and the
    /// `fy` flag is ignored.
    pub fixed_aspect: bool,
}

impl CameraFlags {
    /// Everything free.
    pub const ALL: CameraFlags =
        CameraFlags { pose: true, intrinsics: [true; 4], distortion: [true; 5], fixed_aspect: false };
    /// Only the pose free (intrinsics and distortion known).
    pub const POSE_ONLY: CameraFlags =
        CameraFlags { pose: true, intrinsics: [false; 4], distortion: [false; 5], fixed_aspect: false };
    /// Nothing free (a reference camera).
    pub const FIXED: CameraFlags =
        CameraFlags { pose: false, intrinsics: [false; 4], distortion: [false; 5], fixed_aspect: false };
    /// Pose, intrinsics and radial `k1, k2` free; tangential and `k3` fixed (the usual choice for
    /// moderate lenses).
    pub const STANDARD: CameraFlags = CameraFlags {
        pose: true,
        intrinsics: [true; 4],
        distortion: [true, true, false, false, false],
        fixed_aspect: false,
    };
    /// aniposelib's parameters: pose, one focal length (aspect kept) and `k1`; principal point and
    /// the other coefficients fixed.
    pub const ANIPOSE: CameraFlags = CameraFlags {
        pose: true,
        intrinsics: [true, false, false, false],
        distortion: [true, false, false, false, false],
        fixed_aspect: true,
    };

    /// The 15 flags in parameter order.
    pub fn mask(&self) -> [bool; CAMERA_PARAMS] {
        let mut m = [self.pose; CAMERA_PARAMS];
        m[6..10].copy_from_slice(&self.intrinsics);
        m[10..15].copy_from_slice(&self.distortion);
        if self.fixed_aspect {
            m[7] = false;
        }
        m
    }
}

/// The robust loss `rho(s)` of a squared reprojection error `s = |r|^2` (px^2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RobustLoss {
    /// Plain least squares, `rho(s) = s`.
    Squared,
    /// Huber: quadratic up to `scale_px`, linear beyond.
    Huber {
        /// Where the loss turns linear, pixels.
        scale_px: f64,
    },
    /// Soft L1: `2 c^2 (sqrt(1 + s / c^2) - 1)`.
    SoftL1 {
        /// `c`, pixels.
        scale_px: f64,
    },
    /// Cauchy: `c^2 ln(1 + s / c^2)`.
    Cauchy {
        /// `c`, pixels.
        scale_px: f64,
    },
}

impl RobustLoss {
    /// `rho(s)`.
    pub fn rho(&self, s: f64) -> f64 {
        match *self {
            RobustLoss::Squared => s,
            RobustLoss::Huber { scale_px: c } => {
                if s <= c * c {
                    s
                } else {
                    2.0 * c * s.sqrt() - c * c
                }
            }
            RobustLoss::SoftL1 { scale_px: c } => 2.0 * c * c * ((1.0 + s / (c * c)).sqrt() - 1.0),
            RobustLoss::Cauchy { scale_px: c } => c * c * (s / (c * c)).ln_1p(),
        }
    }

    /// The IRLS weight `rho'(s)`.
    pub fn weight(&self, s: f64) -> f64 {
        match *self {
            RobustLoss::Squared => 1.0,
            RobustLoss::Huber { scale_px: c } => {
                if s <= c * c {
                    1.0
                } else {
                    c / s.sqrt()
                }
            }
            RobustLoss::SoftL1 { scale_px: c } => 1.0 / (1.0 + s / (c * c)).sqrt(),
            RobustLoss::Cauchy { scale_px: c } => 1.0 / (1.0 + s / (c * c)),
        }
    }
}

/// One 2D observation of a point by a camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Index into the problem's cameras.
    pub camera: usize,
    /// Index into the problem's points.
    pub point: usize,
    /// The observed (distorted) pixel.
    pub pixel: Point2<f64>,
}

/// A known distance between two points of a [`RigidGroup`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DistanceConstraint {
    /// Index into the group's `points`.
    pub a: usize,
    /// Index into the group's `points`.
    pub b: usize,
    /// The distance, metres.
    pub length_m: f64,
}

/// Points that move together with known distances between them (the markers of a wand in one frame).
#[derive(Debug, Clone, PartialEq)]
pub struct RigidGroup {
    /// Indices into the problem's points (at most [`MAX_GROUP_POINTS`]).
    pub points: Vec<usize>,
    /// Known distances, each weighted as `(|p_a - p_b| - L) / sigma_m`.
    pub distances: Vec<DistanceConstraint>,
}

/// A bundle-adjustment problem: starting cameras and points, observations, optional rigid groups.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct BundleProblem {
    /// Starting cameras.
    pub cameras: Vec<CameraModel>,
    /// Starting points (world, metres).
    pub points: Vec<Point3<f64>>,
    /// Observations.
    pub observations: Vec<Observation>,
    /// Rigid groups; points in no group are free points.
    pub groups: Vec<RigidGroup>,
}

/// Options of [`bundle_adjust`].
#[derive(Debug, Clone, PartialEq)]
pub struct BundleOptions {
    /// Free parameters per camera: one entry for all cameras, or one per camera.
    pub flags: Vec<CameraFlags>,
    /// Hold camera 0's pose fixed (fixes 6 of the 7 gauge freedoms; the wand, or the damping, fixes
    /// the scale).
    pub fix_first_pose: bool,
    /// Loss on the reprojection residuals.
    pub loss: RobustLoss,
    /// One pass per entry: observations with a larger reprojection error at the start of the pass
    /// are dropped for that pass, pixels. Empty: one pass with every observation.
    pub thresholds_px: Vec<f64>,
    /// A pass's threshold is raised where needed so that every camera keeps at least this fraction
    /// of its observations (0 = thresholds as given). Keeps a badly started camera in the
    /// adjustment instead of rejecting all of its observations (aniposelib clips its thresholds by
    /// error percentiles for the same reason).
    pub min_keep_fraction: f64,
    /// Most Levenberg-Marquardt iterations (accepted or rejected steps) per pass.
    pub max_iterations: usize,
    /// A pass ends when an accepted step lowers the cost by less than this fraction.
    pub relative_tolerance: f64,
    /// Standard deviation of the wand distances, metres.
    pub distance_sigma_m: f64,
    /// Starting Levenberg-Marquardt damping (relative to the diagonal).
    pub initial_lambda: f64,
    /// Worker threads (1 = this thread only).
    pub threads: usize,
}

/// `n` thresholds falling geometrically from `start_px` to `end_px` (aniposelib's schedule).
pub fn geometric_thresholds(start_px: f64, end_px: f64, n: usize) -> Vec<f64> {
    match n {
        0 => Vec::new(),
        1 => vec![end_px],
        _ => (0..n).map(|i| start_px * (end_px / start_px).powf(i as f64 / (n - 1) as f64)).collect(),
    }
}

impl Default for BundleOptions {
    fn default() -> Self {
        BundleOptions {
            flags: vec![CameraFlags::STANDARD],
            fix_first_pose: true,
            loss: RobustLoss::Huber { scale_px: 2.0 },
            thresholds_px: geometric_thresholds(15.0, 2.0, 6),
            min_keep_fraction: 0.5,
            max_iterations: 30,
            relative_tolerance: 1e-6,
            distance_sigma_m: 0.5e-3,
            initial_lambda: 1e-3,
            threads: 1,
        }
    }
}

/// Reported after every iteration (and at the start of every pass, with `iteration` 0).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BundleProgress {
    /// Pass, from 0.
    pub pass: usize,
    /// Number of passes.
    pub passes: usize,
    /// The pass's outlier threshold, pixels (infinite without one), after raising it for
    /// [`BundleOptions::min_keep_fraction`].
    pub threshold_px: f64,
    /// Iteration within the pass (0 = before the first step).
    pub iteration: usize,
    /// Robust cost of the current solution.
    pub cost: f64,
    /// Median reprojection error of the observations in use, pixels.
    pub median_error_px: f64,
    /// Observations in use in this pass.
    pub observations_used: usize,
    /// Whether this iteration's step was accepted.
    pub accepted: bool,
    /// Current damping.
    pub lambda: f64,
}

/// Median, RMS and count of reprojection errors.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ErrorStats {
    /// Median, pixels.
    pub median_px: f64,
    /// Root mean square, pixels (dominated by outliers where there are any).
    pub rms_px: f64,
    /// 90th percentile, pixels.
    pub p90_px: f64,
    /// Number of errors (finite ones; unprojectable observations are counted in `unprojectable`).
    pub count: usize,
    /// Observations that could not be projected (point behind the camera).
    pub unprojectable: usize,
}

impl ErrorStats {
    /// Statistics of `errors` (non-finite entries counted as unprojectable). Reorders `errors`.
    pub fn from_errors(errors: &mut [f64]) -> ErrorStats {
        let mut n = 0;
        for i in 0..errors.len() {
            if errors[i].is_finite() {
                errors.swap(n, i);
                n += 1;
            }
        }
        let unprojectable = errors.len() - n;
        let finite = &mut errors[..n];
        if finite.is_empty() {
            return ErrorStats { median_px: f64::NAN, rms_px: f64::NAN, p90_px: f64::NAN, count: 0, unprojectable };
        }
        let rms = (finite.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
        let k90 = ((0.9 * n as f64).ceil() as usize).clamp(1, n) - 1;
        let p90 = *finite.select_nth_unstable_by(k90, f64::total_cmp).1;
        let mid = n / 2;
        let (_, m, _) = finite.select_nth_unstable_by(mid, f64::total_cmp);
        let mut median = *m;
        if n % 2 == 0 {
            let lower = finite[..mid].iter().copied().fold(f64::NEG_INFINITY, f64::max);
            median = 0.5 * (median + lower);
        }
        ErrorStats { median_px: median, rms_px: rms, p90_px: p90, count: n, unprojectable }
    }
}

/// Per-camera results.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CameraStats {
    /// Observations used in the last pass.
    pub used: usize,
    /// Observations not used in the last pass (above the threshold, or their point held out).
    pub rejected: usize,
    /// RMS reprojection error of the used observations after adjustment, pixels.
    pub rms_px: f64,
}

/// The result of [`bundle_adjust`].
#[derive(Debug, Clone, PartialEq)]
pub struct BundleResult {
    /// Refined cameras.
    pub cameras: Vec<CameraModel>,
    /// Refined points (points held out of every pass keep their starting position).
    pub points: Vec<Point3<f64>>,
    /// Reprojection residual (projected - observed, pixels) of every observation, in input order;
    /// NaN where the point is behind the camera.
    pub residuals: Vec<Vector2<f64>>,
    /// Whether each observation was used in the last pass.
    pub used: Vec<bool>,
    /// Per camera.
    pub per_camera: Vec<CameraStats>,
    /// Errors of every observation with the starting cameras and points.
    pub before: ErrorStats,
    /// Errors of every observation after adjustment (points held out of every pass keep their
    /// starting position).
    pub after: ErrorStats,
    /// Errors of the observations used in the last pass, after adjustment.
    pub after_used: ErrorStats,
    /// Levenberg-Marquardt iterations over all passes.
    pub iterations: usize,
}

/// Errors of [`bundle_adjust`] and [`refine_from_observations`]: malformed problems.
#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    /// The problem is inconsistent (indices out of range, bad groups, wrong number of flags).
    #[error("bundle adjustment: {0}")]
    Invalid(String),
    /// Nothing to adjust.
    #[error("bundle adjustment: {0}")]
    NotEnoughData(String),
}

/// A point group as the solver uses it (user groups plus one singleton per free point).
struct Group {
    points: Vec<usize>,
    constraints: Vec<(usize, usize, f64)>,
    /// Observation indices of the group's points.
    obs: Vec<usize>,
}

/// Where each camera's free parameters sit in the reduced system.
struct Layout {
    /// For each camera, its free parameter indices (0..15).
    free: Vec<Vec<usize>>,
    /// For each camera, the offset of its block in the reduced system.
    offset: Vec<usize>,
    /// Size of the reduced system.
    n: usize,
    /// For each camera with a tied focal length, `fy / fx`.
    aspect: Vec<Option<f64>>,
}

/// Column `pi` (0..15) of the camera Jacobian, row `row`; with `aspect`, the `fx` column moves `fy`
/// too.
fn camera_column(j: &ProjectionJacobian, pi: usize, row: usize, aspect: Option<f64>) -> f64 {
    match (pi, aspect) {
        (0..=5, _) => j.d_pose[(row, pi)],
        (6, Some(a)) => j.d_intrinsics[(row, 0)] + a * j.d_intrinsics[(row, 1)],
        (6..=9, _) => j.d_intrinsics[(row, pi - 6)],
        _ => j.d_distortion[(row, pi - 10)],
    }
}

/// Accumulators of one thread: the reduced system and the undamped camera diagonal.
struct Accum {
    s: Vec<f64>,
    g: Vec<f64>,
    /// The camera gradient before the reduction.
    graw: Vec<f64>,
    diag: Vec<f64>,
}

impl Accum {
    fn new(n: usize) -> Self {
        Accum { s: vec![0.0; n * n], g: vec![0.0; n], graw: vec![0.0; n], diag: vec![0.0; n] }
    }
}

/// Per-thread scratch for one group.
struct Scratch {
    slot_of: Vec<usize>,
    cams: Vec<usize>,
    /// Per camera slot: `W_c` rows (free camera params) x `MAX_GROUP_DIM` columns.
    w: Vec<[f64; CAMERA_PARAMS * MAX_GROUP_DIM]>,
    y: [f64; CAMERA_PARAMS * MAX_GROUP_DIM],
}

impl Scratch {
    fn new(n_cams: usize) -> Self {
        Scratch {
            slot_of: vec![usize::MAX; n_cams],
            cams: Vec::with_capacity(n_cams),
            w: vec![[0.0; CAMERA_PARAMS * MAX_GROUP_DIM]; n_cams],
            y: [0.0; CAMERA_PARAMS * MAX_GROUP_DIM],
        }
    }
}

/// In-place Cholesky (lower) of the leading `n x n` of a `MAX_GROUP_DIM`-strided matrix.
fn small_cholesky(a: &mut [f64; MAX_GROUP_DIM * MAX_GROUP_DIM], n: usize) -> bool {
    const S: usize = MAX_GROUP_DIM;
    for j in 0..n {
        let mut d = a[j * S + j];
        for k in 0..j {
            d -= a[j * S + k] * a[j * S + k];
        }
        if d.is_nan() || d <= 1e-300 {
            return false;
        }
        let l = d.sqrt();
        a[j * S + j] = l;
        for i in j + 1..n {
            let mut v = a[i * S + j];
            for k in 0..j {
                v -= a[i * S + k] * a[j * S + k];
            }
            a[i * S + j] = v / l;
        }
    }
    true
}

/// Solve `L L^T x = b` in place.
fn small_solve(l: &[f64; MAX_GROUP_DIM * MAX_GROUP_DIM], n: usize, b: &mut [f64]) {
    const S: usize = MAX_GROUP_DIM;
    for i in 0..n {
        let mut v = b[i];
        for k in 0..i {
            v -= l[i * S + k] * b[k];
        }
        b[i] = v / l[i * S + i];
    }
    for i in (0..n).rev() {
        let mut v = b[i];
        for k in i + 1..n {
            v -= l[k * S + i] * b[k];
        }
        b[i] = v / l[i * S + i];
    }
}

/// Steps of individual points: `(point index, step)`.
type PointSteps = Vec<(usize, Vector3<f64>)>;

/// What a group pass does with its linearisation.
enum Mode<'a> {
    /// Add the group's Schur contribution to the reduced system.
    Reduce(&'a mut Accum),
    /// Back-substitute the camera step, push the point steps and add the points' share of the
    /// predicted cost decrease (`-g.dp + lambda dp^T D dp`) to the `f64`.
    Back(&'a [f64], &'a mut Vec<(usize, Vector3<f64>)>, &'a mut f64),
}

/// The solver's working state.
struct Solver<'p> {
    problem: &'p BundleProblem,
    groups: Vec<Group>,
    layout: Layout,
    loss: RobustLoss,
    sigma: f64,
    threads: usize,
}

/// Which observations and points take part in a pass.
struct Active {
    obs: Vec<bool>,
    points: Vec<bool>,
}

fn project(camera: &CameraModel, p: &Point3<f64>) -> Option<Point2<f64>> {
    let v = camera.project(p)?;
    (v.x.is_finite() && v.y.is_finite()).then_some(v)
}

/// Join a scoped thread, re-raising its panic.
fn join<T>(h: std::thread::ScopedJoinHandle<'_, T>) -> T {
    match h.join() {
        Ok(v) => v,
        Err(e) => std::panic::resume_unwind(e),
    }
}

/// Split `0..n` into `parts` contiguous ranges.
fn chunks(n: usize, parts: usize) -> Vec<std::ops::Range<usize>> {
    let parts = parts.clamp(1, n.max(1));
    (0..parts).map(|i| (n * i / parts)..(n * (i + 1) / parts)).collect()
}

impl<'p> Solver<'p> {
    fn new(problem: &'p BundleProblem, options: &BundleOptions) -> Result<Self, BundleError> {
        let n_cams = problem.cameras.len();
        let n_points = problem.points.len();
        if n_cams == 0 {
            return Err(BundleError::NotEnoughData("no cameras".into()));
        }
        let flags: Vec<CameraFlags> = match options.flags.len() {
            1 => vec![options.flags[0]; n_cams],
            n if n == n_cams => options.flags.clone(),
            n => {
                return Err(BundleError::Invalid(format!(
                    "{n} camera flags for {n_cams} cameras; give one for all or one per camera"
                )))
            }
        };
        if options.distance_sigma_m.is_nan() || options.distance_sigma_m <= 0.0 {
            return Err(BundleError::Invalid("distance_sigma_m must be positive".into()));
        }
        let mut free = Vec::with_capacity(n_cams);
        let mut aspect = Vec::with_capacity(n_cams);
        let mut offset = Vec::with_capacity(n_cams);
        let mut n = 0;
        for (c, f) in flags.iter().enumerate() {
            let mut mask = f.mask();
            if c == 0 && options.fix_first_pose {
                mask[..6].fill(false);
            }
            let list: Vec<usize> = (0..CAMERA_PARAMS).filter(|&i| mask[i]).collect();
            let k = &problem.cameras[c].intrinsics;
            aspect.push((f.fixed_aspect && mask[6]).then(|| k.fy / k.fx));
            offset.push(n);
            n += list.len();
            free.push(list);
        }
        for (i, o) in problem.observations.iter().enumerate() {
            if o.camera >= n_cams || o.point >= n_points {
                return Err(BundleError::Invalid(format!(
                    "observation {i} refers to camera {} / point {} ({n_cams} cameras, {n_points} points)",
                    o.camera, o.point
                )));
            }
            if !(o.pixel.x.is_finite() && o.pixel.y.is_finite()) {
                return Err(BundleError::Invalid(format!("observation {i} has a non-finite pixel")));
            }
        }
        let mut group_of = vec![usize::MAX; n_points];
        let mut groups = Vec::with_capacity(problem.groups.len());
        for (gi, g) in problem.groups.iter().enumerate() {
            if g.points.is_empty() || g.points.len() > MAX_GROUP_POINTS {
                return Err(BundleError::Invalid(format!(
                    "group {gi} has {} points; 1 to {MAX_GROUP_POINTS} allowed",
                    g.points.len()
                )));
            }
            for &p in &g.points {
                if p >= n_points {
                    return Err(BundleError::Invalid(format!("group {gi} refers to point {p} of {n_points}")));
                }
                if group_of[p] != usize::MAX {
                    return Err(BundleError::Invalid(format!("point {p} is in groups {} and {gi}", group_of[p])));
                }
                group_of[p] = groups.len();
            }
            let mut constraints = Vec::with_capacity(g.distances.len());
            for d in &g.distances {
                if d.a >= g.points.len()
                    || d.b >= g.points.len()
                    || d.a == d.b
                    || d.length_m.is_nan()
                    || d.length_m <= 0.0
                {
                    return Err(BundleError::Invalid(format!(
                        "group {gi}: distance between members {} and {} of {} must join two different members with a positive length",
                        d.a,
                        d.b,
                        g.points.len()
                    )));
                }
                constraints.push((d.a, d.b, d.length_m));
            }
            groups.push(Group { points: g.points.clone(), constraints, obs: Vec::new() });
        }
        for (p, slot) in group_of.iter_mut().enumerate() {
            if *slot == usize::MAX {
                *slot = groups.len();
                groups.push(Group { points: vec![p], constraints: Vec::new(), obs: Vec::new() });
            }
        }
        for (i, o) in problem.observations.iter().enumerate() {
            groups[group_of[o.point]].obs.push(i);
        }
        groups.retain(|g| !g.obs.is_empty());
        Ok(Solver {
            problem,
            groups,
            layout: Layout { free, offset, n, aspect },
            loss: options.loss,
            sigma: options.distance_sigma_m,
            threads: options.threads.max(1),
        })
    }

    /// Reprojection error of every observation (INFINITY when unprojectable).
    fn errors(&self, cameras: &[CameraModel], points: &[Point3<f64>]) -> Vec<f64> {
        let obs = &self.problem.observations;
        let mut out = vec![0.0; obs.len()];
        let parts = chunks(obs.len(), self.threads);
        let mut rest: &mut [f64] = &mut out;
        let mut slices = Vec::new();
        for r in &parts {
            let (a, b) = rest.split_at_mut(r.len());
            slices.push((r.clone(), a));
            rest = b;
        }
        let work = |r: std::ops::Range<usize>, dst: &mut [f64]| {
            for (k, i) in r.enumerate() {
                let o = &obs[i];
                dst[k] =
                    project(&cameras[o.camera], &points[o.point]).map_or(f64::INFINITY, |px| (px - o.pixel).norm());
            }
        };
        if slices.len() == 1 {
            for (r, dst) in slices {
                work(r, dst);
            }
        } else {
            std::thread::scope(|s| {
                for (r, dst) in slices {
                    s.spawn(move || work(r, dst));
                }
            });
        }
        out
    }

    /// Robust cost of the active observations and constraints, and the active observations' errors.
    fn cost(&self, cameras: &[CameraModel], points: &[Point3<f64>], active: &Active) -> (f64, Vec<f64>) {
        let errors = self.errors(cameras, points);
        let mut cost = 0.0;
        let mut used = Vec::with_capacity(errors.len());
        for (i, e) in errors.iter().enumerate() {
            if active.obs[i] {
                cost += self.loss.rho(e * e);
                used.push(*e);
            }
        }
        for g in &self.groups {
            for &(a, b, l) in &g.constraints {
                let (pa, pb) = (g.points[a], g.points[b]);
                if active.points[pa] && active.points[pb] {
                    let r = ((points[pa] - points[pb]).norm() - l) / self.sigma;
                    cost += r * r;
                }
            }
        }
        (cost, used)
    }

    /// Linearise one group and reduce it (or back-substitute into it).
    #[allow(clippy::too_many_arguments)]
    fn group(
        &self,
        g: &Group,
        cameras: &[CameraModel],
        points: &[Point3<f64>],
        active: &Active,
        lambda: f64,
        sc: &mut Scratch,
        mut mode: Mode<'_>,
    ) {
        const S: usize = MAX_GROUP_DIM;
        let obs = &self.problem.observations;
        // Active points of the group, by local index.
        let mut local = [usize::MAX; MAX_GROUP_POINTS];
        let mut k = 0;
        for (li, &p) in g.points.iter().enumerate() {
            if active.points[p] {
                local[li] = k;
                k += 1;
            }
        }
        if k == 0 {
            return;
        }
        let n = 3 * k;
        let mut v = [0.0; S * S];
        let mut bp = [0.0; S];
        for &c in &sc.cams {
            sc.slot_of[c] = usize::MAX;
        }
        sc.cams.clear();
        for &oi in &g.obs {
            if !active.obs[oi] {
                continue;
            }
            let o = &obs[oi];
            let li = g.points.iter().position(|&p| p == o.point).unwrap_or(0);
            let a = local[li];
            if a == usize::MAX {
                continue;
            }
            let cam = &cameras[o.camera];
            let Some(j) =
                project_with_jacobian(&cam.intrinsics, &cam.distortion, &cam.camera_from_world.0, &points[o.point])
            else {
                continue;
            };
            let r = j.pixel - o.pixel;
            let w = self.loss.weight(r.norm_squared());
            if !(w.is_finite() && r.x.is_finite() && r.y.is_finite()) {
                continue;
            }
            // Point block.
            let jp = &j.d_point;
            for x in 0..3 {
                for y in 0..3 {
                    v[(3 * a + x) * S + 3 * a + y] += w * (jp[(0, x)] * jp[(0, y)] + jp[(1, x)] * jp[(1, y)]);
                }
                bp[3 * a + x] += w * (jp[(0, x)] * r.x + jp[(1, x)] * r.y);
            }
            // Camera columns (free ones only).
            let free = &self.layout.free[o.camera];
            let nf = free.len();
            if nf == 0 {
                continue;
            }
            let mut jc = [[0.0; CAMERA_PARAMS]; 2];
            let aspect = self.layout.aspect[o.camera];
            for (q, &pi) in free.iter().enumerate() {
                for (row, jrow) in jc.iter_mut().enumerate() {
                    jrow[q] = camera_column(&j, pi, row, aspect);
                }
            }
            let slot = if sc.slot_of[o.camera] == usize::MAX {
                let s = sc.cams.len();
                sc.slot_of[o.camera] = s;
                sc.cams.push(o.camera);
                sc.w[s][..nf * S].fill(0.0);
                s
            } else {
                sc.slot_of[o.camera]
            };
            let wc = &mut sc.w[slot];
            for q in 0..nf {
                for x in 0..3 {
                    wc[q * S + 3 * a + x] += w * (jc[0][q] * jp[(0, x)] + jc[1][q] * jp[(1, x)]);
                }
            }
            if let Mode::Reduce(acc) = &mut mode {
                let off = self.layout.offset[o.camera];
                let nr = self.layout.n;
                for q in 0..nf {
                    let row = (off + q) * nr + off;
                    for q2 in q..nf {
                        acc.s[row + q2] += w * (jc[0][q] * jc[0][q2] + jc[1][q] * jc[1][q2]);
                    }
                    let gq = w * (jc[0][q] * r.x + jc[1][q] * r.y);
                    acc.g[off + q] += gq;
                    acc.graw[off + q] += gq;
                    acc.diag[off + q] += w * (jc[0][q] * jc[0][q] + jc[1][q] * jc[1][q]);
                }
            }
        }
        // Distance constraints.
        for &(ca, cb, l) in &g.constraints {
            let (a, b) = (local[ca], local[cb]);
            if a == usize::MAX || b == usize::MAX {
                continue;
            }
            let d = points[g.points[ca]] - points[g.points[cb]];
            let dist = d.norm();
            if dist.is_nan() || dist <= 1e-12 {
                continue;
            }
            let r = (dist - l) / self.sigma;
            let ja = d / (dist * self.sigma);
            for x in 0..3 {
                for y in 0..3 {
                    let h = ja[x] * ja[y];
                    v[(3 * a + x) * S + 3 * a + y] += h;
                    v[(3 * b + x) * S + 3 * b + y] += h;
                    v[(3 * a + x) * S + 3 * b + y] -= h;
                    v[(3 * b + x) * S + 3 * a + y] -= h;
                }
                bp[3 * a + x] += ja[x] * r;
                bp[3 * b + x] -= ja[x] * r;
            }
        }
        // Levenberg-Marquardt damping of the point block.
        let mut damping = [0.0; S];
        for i in 0..n {
            damping[i] = lambda * v[i * S + i].max(1e-12);
            v[i * S + i] += damping[i];
        }
        if !small_cholesky(&mut v, n) {
            return;
        }
        match mode {
            Mode::Reduce(acc) => {
                let nr = self.layout.n;
                // Y_c = W_c V^-1 (row by row), reduced gradient g_c -= Y_c b_p, S_cd -= Y_c W_d^T.
                for (si, &c) in sc.cams.iter().enumerate() {
                    let nf = self.layout.free[c].len();
                    let off = self.layout.offset[c];
                    for q in 0..nf {
                        let row = &mut sc.y[q * S..q * S + n];
                        row.copy_from_slice(&sc.w[si][q * S..q * S + n]);
                        small_solve(&v, n, row);
                        let mut dot = 0.0;
                        for x in 0..n {
                            dot += row[x] * bp[x];
                        }
                        acc.g[off + q] -= dot;
                    }
                    for (sj, &d) in sc.cams.iter().enumerate() {
                        // Upper blocks only: block (c, d) with offset(c) <= offset(d).
                        if self.layout.offset[d] < off || (d != c && self.layout.offset[d] == off) {
                            continue;
                        }
                        let nfd = self.layout.free[d].len();
                        let offd = self.layout.offset[d];
                        let wd = &sc.w[sj];
                        for q in 0..nf {
                            let yrow = &sc.y[q * S..q * S + n];
                            let base = (off + q) * nr + offd;
                            let start = if d == c { q } else { 0 };
                            for q2 in start..nfd {
                                let wrow = &wd[q2 * S..q2 * S + n];
                                let mut dot = 0.0;
                                for x in 0..n {
                                    dot += yrow[x] * wrow[x];
                                }
                                acc.s[base + q2] -= dot;
                            }
                        }
                    }
                }
            }
            Mode::Back(dc, out, predicted) => {
                // dp = V^-1 (-b_p - sum_c W_c^T dc_c).
                let mut rhs = [0.0; S];
                for x in 0..n {
                    rhs[x] = -bp[x];
                }
                for (si, &c) in sc.cams.iter().enumerate() {
                    let off = self.layout.offset[c];
                    for q in 0..self.layout.free[c].len() {
                        let step = dc[off + q];
                        for (r, w) in rhs[..n].iter_mut().zip(&sc.w[si][q * S..q * S + n]) {
                            *r -= w * step;
                        }
                    }
                }
                small_solve(&v, n, &mut rhs[..n]);
                for x in 0..n {
                    *predicted += -bp[x] * rhs[x] + damping[x] * rhs[x] * rhs[x];
                }
                for (li, &p) in g.points.iter().enumerate() {
                    let a = local[li];
                    if a != usize::MAX {
                        out.push((p, Vector3::new(rhs[3 * a], rhs[3 * a + 1], rhs[3 * a + 2])));
                    }
                }
            }
        }
    }

    /// The reduced camera system `(S, g, diag)` at damping `lambda` (undamped camera diagonal in
    /// `diag`; S has its upper triangle filled and is symmetrised here).
    fn reduce(&self, cameras: &[CameraModel], points: &[Point3<f64>], active: &Active, lambda: f64) -> Accum {
        let nr = self.layout.n;
        let n_cams = cameras.len();
        let run = |range: std::ops::Range<usize>| {
            let mut acc = Accum::new(nr);
            let mut sc = Scratch::new(n_cams);
            for g in &self.groups[range] {
                self.group(g, cameras, points, active, lambda, &mut sc, Mode::Reduce(&mut acc));
            }
            acc
        };
        let parts = chunks(self.groups.len(), self.threads);
        let mut accs: Vec<Accum> = if parts.len() == 1 {
            parts.into_iter().map(run).collect()
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = parts.into_iter().map(|r| s.spawn(move || run(r))).collect();
                handles.into_iter().map(join).collect()
            })
        };
        let mut acc = accs.pop().unwrap_or(Accum::new(nr));
        for other in accs {
            for (a, b) in acc.s.iter_mut().zip(&other.s) {
                *a += b;
            }
            for (a, b) in acc.g.iter_mut().zip(&other.g) {
                *a += b;
            }
            for (a, b) in acc.diag.iter_mut().zip(&other.diag) {
                *a += b;
            }
            for (a, b) in acc.graw.iter_mut().zip(&other.graw) {
                *a += b;
            }
        }
        acc
    }

    /// One damped Gauss-Newton step: camera steps (reduced-system order), point steps, and the
    /// decrease of the cost the linear model predicts for them.
    fn step(
        &self,
        cameras: &[CameraModel],
        points: &[Point3<f64>],
        active: &Active,
        lambda: f64,
    ) -> Option<(Vec<f64>, PointSteps, f64)> {
        let nr = self.layout.n;
        let mut predicted = 0.0;
        let dc = if nr > 0 {
            let acc = self.reduce(cameras, points, active, lambda);
            let mut s = DMatrix::from_row_slice(nr, nr, &acc.s);
            for i in 0..nr {
                for j in 0..i {
                    s[(i, j)] = s[(j, i)];
                }
                s[(i, i)] += lambda * acc.diag[i].max(1e-12);
            }
            let chol = s.cholesky()?;
            let x = chol.solve(&(-DVector::from_column_slice(&acc.g)));
            if !x.iter().all(|v| v.is_finite()) {
                return None;
            }
            for i in 0..nr {
                predicted += -acc.graw[i] * x[i] + lambda * acc.diag[i].max(1e-12) * x[i] * x[i];
            }
            x.as_slice().to_vec()
        } else {
            Vec::new()
        };
        let n_cams = cameras.len();
        let dc_ref = &dc;
        let run = |range: std::ops::Range<usize>| {
            let mut out = Vec::new();
            let mut pred = 0.0;
            let mut sc = Scratch::new(n_cams);
            for g in &self.groups[range] {
                self.group(g, cameras, points, active, lambda, &mut sc, Mode::Back(dc_ref, &mut out, &mut pred));
            }
            (out, pred)
        };
        let parts = chunks(self.groups.len(), self.threads);
        let outs: Vec<(PointSteps, f64)> = if parts.len() == 1 {
            parts.into_iter().map(run).collect()
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = parts.into_iter().map(|r| s.spawn(move || run(r))).collect();
                handles.into_iter().map(join).collect()
            })
        };
        let mut dp = Vec::new();
        for (d, p) in outs {
            dp.extend(d);
            predicted += p;
        }
        if dp.iter().any(|(_, d)| !d.iter().all(|v| v.is_finite())) {
            return None;
        }
        Some((dc, dp, predicted))
    }

    /// Apply a step to copies of the cameras and points.
    fn apply(
        &self,
        cameras: &[CameraModel],
        points: &[Point3<f64>],
        dc: &[f64],
        dp: &[(usize, Vector3<f64>)],
    ) -> (Vec<CameraModel>, Vec<Point3<f64>>) {
        let mut cams = cameras.to_vec();
        for (c, cam) in cams.iter_mut().enumerate() {
            let mut d = [0.0; CAMERA_PARAMS];
            for (q, &pi) in self.layout.free[c].iter().enumerate() {
                d[pi] = dc[self.layout.offset[c] + q];
            }
            if let Some(a) = self.layout.aspect[c] {
                d[7] = a * d[6];
            }
            *cam = apply_camera_delta(cam, &d);
        }
        let mut pts = points.to_vec();
        for (p, d) in dp {
            pts[*p] += d;
        }
        (cams, pts)
    }

    /// The threshold of a pass: `threshold_px`, raised so that every camera keeps at least
    /// `keep` of its observations.
    fn effective_threshold(&self, errors: &[f64], threshold_px: f64, keep: f64) -> f64 {
        if keep.is_nan() || keep <= 0.0 {
            return threshold_px;
        }
        let mut per_camera: Vec<Vec<f64>> = vec![Vec::new(); self.problem.cameras.len()];
        for (o, e) in self.problem.observations.iter().zip(errors) {
            if e.is_finite() {
                per_camera[o.camera].push(*e);
            }
        }
        let mut t = threshold_px;
        for errs in &mut per_camera {
            if errs.is_empty() {
                continue;
            }
            let k = ((keep.min(1.0) * errs.len() as f64).ceil() as usize).clamp(1, errs.len()) - 1;
            let (_, q, _) = errs.select_nth_unstable_by(k, f64::total_cmp);
            t = t.max(*q);
        }
        t
    }

    /// Observations and points of a pass with threshold `threshold_px`.
    fn select(&self, errors: &[f64], threshold_px: f64) -> Active {
        let obs = &self.problem.observations;
        let mut active_obs: Vec<bool> = errors.iter().map(|e| e.is_finite() && *e <= threshold_px).collect();
        let mut seen = vec![0u32; self.problem.points.len()];
        for (i, o) in obs.iter().enumerate() {
            if active_obs[i] {
                seen[o.point] += 1;
            }
        }
        let points: Vec<bool> = seen.iter().map(|&s| s >= 2).collect();
        for (i, o) in obs.iter().enumerate() {
            if !points[o.point] {
                active_obs[i] = false;
            }
        }
        Active { obs: active_obs, points }
    }
}

/// Apply a 15-parameter step to a camera (pose left update, additive intrinsics and distortion).
fn apply_camera_delta(cam: &CameraModel, d: &[f64; CAMERA_PARAMS]) -> CameraModel {
    let mut c = cam.clone();
    let iso = c.camera_from_world.0;
    let dw = Vector3::new(d[0], d[1], d[2]);
    let dt = Vector3::new(d[3], d[4], d[5]);
    let r = so3_exp(&dw) * iso.rotation.to_rotation_matrix();
    let t = iso.translation.vector + dt;
    c.camera_from_world =
        CameraFromWorld(Isometry3::from_parts(t.into(), nalgebra::UnitQuaternion::from_rotation_matrix(&r)));
    c.intrinsics.fx += d[6];
    c.intrinsics.fy += d[7];
    c.intrinsics.cx += d[8];
    c.intrinsics.cy += d[9];
    c.distortion.k1 += d[10];
    c.distortion.k2 += d[11];
    c.distortion.p1 += d[12];
    c.distortion.p2 += d[13];
    c.distortion.k3 += d[14];
    c
}

/// Refine cameras and points of `problem` (see the module documentation). Reports progress after
/// every iteration through `progress`.
pub fn bundle_adjust(
    problem: &BundleProblem,
    options: &BundleOptions,
    progress: &mut dyn FnMut(&BundleProgress),
) -> Result<BundleResult, BundleError> {
    let solver = Solver::new(problem, options)?;
    if problem.observations.is_empty() {
        return Err(BundleError::NotEnoughData("no observations".into()));
    }
    let mut cameras = problem.cameras.clone();
    let mut points = problem.points.clone();
    let before = ErrorStats::from_errors(&mut solver.errors(&cameras, &points));
    let thresholds: Vec<f64> =
        if options.thresholds_px.is_empty() { vec![f64::INFINITY] } else { options.thresholds_px.clone() };
    let passes = thresholds.len();
    let mut iterations = 0;
    let mut active = Active { obs: Vec::new(), points: Vec::new() };
    // Damping (Nielsen's update), carried from pass to pass.
    let mut lambda = options.initial_lambda;
    let mut nu = 2.0;
    for (pass, &threshold) in thresholds.iter().enumerate() {
        let errors = solver.errors(&cameras, &points);
        let threshold_px = solver.effective_threshold(&errors, threshold, options.min_keep_fraction);
        active = solver.select(&errors, threshold_px);
        let (mut cost, mut used) = solver.cost(&cameras, &points, &active);
        let report = |iteration: usize,
                      cost: f64,
                      used: &mut Vec<f64>,
                      accepted: bool,
                      lambda: f64,
                      progress: &mut dyn FnMut(&BundleProgress)| {
            let n = used.len();
            progress(&BundleProgress {
                pass,
                passes,
                threshold_px,
                iteration,
                cost,
                median_error_px: ErrorStats::from_errors(used).median_px,
                observations_used: n,
                accepted,
                lambda,
            });
        };
        report(0, cost, &mut used, true, lambda, progress);
        if used.is_empty() {
            continue;
        }
        for iteration in 1..=options.max_iterations {
            iterations += 1;
            let Some((dc, dp, predicted)) = solver.step(&cameras, &points, &active, lambda) else {
                lambda *= nu;
                nu *= 2.0;
                if lambda > 1e16 {
                    break;
                }
                continue;
            };
            let (new_cams, new_points) = solver.apply(&cameras, &points, &dc, &dp);
            let (new_cost, mut new_used) = solver.cost(&new_cams, &new_points, &active);
            if new_cost.is_finite() && new_cost < cost && predicted > 0.0 {
                let gain = (cost - new_cost) / cost.max(f64::MIN_POSITIVE);
                let rho = (cost - new_cost) / predicted;
                lambda = (lambda * (1.0 / 3.0f64).max(1.0 - (2.0 * rho - 1.0).powi(3))).max(1e-15);
                nu = 2.0;
                cameras = new_cams;
                points = new_points;
                cost = new_cost;
                used = new_used;
                report(iteration, cost, &mut used, true, lambda, progress);
                if gain < options.relative_tolerance {
                    break;
                }
            } else {
                lambda *= nu;
                nu *= 2.0;
                new_used.clear();
                report(iteration, cost, &mut used, false, lambda, progress);
                if lambda > 1e16 {
                    break;
                }
            }
        }
    }
    // Results.
    let obs = &problem.observations;
    let mut residuals = Vec::with_capacity(obs.len());
    let mut all = Vec::with_capacity(obs.len());
    let mut used_errors = Vec::new();
    let mut per_camera = vec![CameraStats::default(); cameras.len()];
    let mut sum_sq = vec![0.0; cameras.len()];
    for (i, o) in obs.iter().enumerate() {
        let r =
            project(&cameras[o.camera], &points[o.point]).map_or(Vector2::new(f64::NAN, f64::NAN), |px| px - o.pixel);
        let e = if r.x.is_finite() { r.norm() } else { f64::INFINITY };
        residuals.push(r);
        all.push(e);
        let st = &mut per_camera[o.camera];
        if active.obs[i] {
            st.used += 1;
            sum_sq[o.camera] += e * e;
            used_errors.push(e);
        } else {
            st.rejected += 1;
        }
    }
    for (st, ss) in per_camera.iter_mut().zip(&sum_sq) {
        st.rms_px = if st.used > 0 { (ss / st.used as f64).sqrt() } else { f64::NAN };
    }
    Ok(BundleResult {
        cameras,
        points,
        residuals,
        used: active.obs,
        per_camera,
        before,
        after: ErrorStats::from_errors(&mut all),
        after_used: ErrorStats::from_errors(&mut used_errors),
        iterations,
    })
}

/// Options of [`refine_from_observations`].
#[derive(Debug, Clone, PartialEq)]
pub struct RefineOptions {
    /// The bundle adjustment.
    pub bundle: BundleOptions,
    /// While a point has more than two views and its worst view's reprojection error exceeds both
    /// this and three times the median of its views, that view is dropped and the point
    /// re-triangulated, pixels.
    pub triangulation_outlier_px: f64,
    /// Most points in the adjustment: above this, an evenly spaced subset of the triangulated
    /// points is adjusted (the cameras have 15 parameters each; tens of thousands of points fix
    /// them as well as all would) and every point is re-triangulated with the refined cameras.
    pub max_points: usize,
}

impl Default for RefineOptions {
    /// Tuned on aniposelib's 12-camera mouse data: aniposelib's parameters per camera
    /// ([`CameraFlags::ANIPOSE`]; freeing the principal point or `k2` as well lowers the error a
    /// little but lets focal lengths and `k1` wander to implausible values on this rig), thresholds
    /// from 100 to 8 px without a per-camera floor (a floor keeps the worst camera's outliers in and
    /// lets its focal length drift), soft-L1 at 4 px, 30,000 points.
    fn default() -> Self {
        RefineOptions {
            bundle: BundleOptions {
                flags: vec![CameraFlags::ANIPOSE],
                thresholds_px: geometric_thresholds(100.0, 8.0, 6),
                min_keep_fraction: 0.0,
                loss: RobustLoss::SoftL1 { scale_px: 4.0 },
                relative_tolerance: 1e-5,
                ..BundleOptions::default()
            },
            triangulation_outlier_px: 20.0,
            max_points: 30_000,
        }
    }
}

/// The result of [`refine_from_observations`].
#[derive(Debug, Clone, PartialEq)]
pub struct RefineResult {
    /// The bundle adjustment (its problem: the triangulated points, or [`RefineOptions::max_points`]
    /// of them, with all their observations).
    pub bundle: BundleResult,
    /// Points triangulated with the starting cameras (of `n_points`).
    pub points_triangulated: usize,
    /// Every observation of the triangulated points, each point triangulated robustly with the
    /// starting cameras.
    pub before: ErrorStats,
    /// The same with every point re-triangulated robustly with the refined cameras.
    pub after: ErrorStats,
}

/// Robust N-view triangulation of one point: linear least squares on the undistorted rays, then
/// while more than two views remain and the worst reprojection error exceeds
/// `max(outlier_px, 3 median)`, drop that view and triangulate again. `None` with fewer than two
/// usable views or a point behind a camera it is triangulated from.
pub fn triangulate_robust(
    cameras: &[CameraModel],
    views: &[(usize, Point2<f64>)],
    outlier_px: f64,
) -> Option<Point3<f64>> {
    let mut use_views: Vec<(usize, Point2<f64>)> = views.iter().filter(|(c, _)| *c < cameras.len()).copied().collect();
    let mut rays: Vec<Ray> = Vec::with_capacity(use_views.len());
    let mut errs: Vec<f64> = Vec::with_capacity(use_views.len());
    loop {
        if use_views.len() < 2 {
            return None;
        }
        rays.clear();
        rays.extend(use_views.iter().map(|(c, px)| cameras[*c].ray(px)));
        let p = triangulate_rays(&rays)?;
        errs.clear();
        errs.extend(
            use_views.iter().map(|(c, px)| project(&cameras[*c], &p).map_or(f64::INFINITY, |q| (q - px).norm())),
        );
        let (worst, &emax) = errs.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
        if use_views.len() == 2 || emax <= outlier_px {
            return emax.is_finite().then_some(p);
        }
        let mut sorted = errs.clone();
        let median = ErrorStats::from_errors(&mut sorted).median_px;
        if emax <= 3.0 * median && emax.is_finite() {
            return Some(p);
        }
        use_views.swap_remove(worst);
    }
}

/// Triangulate every point of `obs` seen by two or more cameras (robustly, with `cameras`) and the
/// reprojection errors of all their observations. Points that fail are `None`.
fn triangulate_all(
    cameras: &[CameraModel],
    obs: &PointObservations,
    outlier_px: f64,
    threads: usize,
) -> Vec<Option<Point3<f64>>> {
    let run = |range: std::ops::Range<usize>| {
        let mut out = Vec::with_capacity(range.len());
        let mut views = Vec::new();
        for p in range {
            views.clear();
            views.extend((0..obs.n_cams).filter_map(|c| obs.pixel(c, p).map(|px| (c, px))));
            out.push(if views.len() >= 2 { triangulate_robust(cameras, &views, outlier_px) } else { None });
        }
        out
    };
    let parts = chunks(obs.n_points, threads);
    if parts.len() == 1 {
        return parts.into_iter().flat_map(run).collect();
    }
    std::thread::scope(|s| {
        let handles: Vec<_> = parts.into_iter().map(|r| s.spawn(move || run(r))).collect();
        handles.into_iter().flat_map(join).collect()
    })
}

fn triangulated_errors(cameras: &[CameraModel], obs: &PointObservations, points: &[Option<Point3<f64>>]) -> ErrorStats {
    let mut errors = Vec::new();
    for (p, pt) in points.iter().enumerate() {
        let Some(pt) = pt else { continue };
        for (c, cam) in cameras.iter().enumerate().take(obs.n_cams) {
            if let Some(px) = obs.pixel(c, p) {
                errors.push(project(cam, pt).map_or(f64::INFINITY, |q| (q - px).norm()));
            }
        }
    }
    ErrorStats::from_errors(&mut errors)
}

/// The whole pipeline for a camera x point array of pixels (aniposelib's `p2d`): triangulate every
/// point seen by two or more cameras with the starting `cameras` ([`triangulate_robust`]), bundle-
/// adjust cameras and points over all observations of the triangulated points, then re-triangulate
/// every point with the refined cameras to measure the result.
pub fn refine_from_observations(
    cameras: &[CameraModel],
    obs: &PointObservations,
    options: &RefineOptions,
    progress: &mut dyn FnMut(&BundleProgress),
) -> Result<RefineResult, BundleError> {
    if obs.n_cams != cameras.len() {
        return Err(BundleError::Invalid(format!(
            "the observations have {} cameras, the calibration {}",
            obs.n_cams,
            cameras.len()
        )));
    }
    if obs.data.len() != obs.n_cams * obs.n_points * 2 {
        return Err(BundleError::Invalid("observation array length does not match its shape".into()));
    }
    let threads = options.bundle.threads.max(1);
    let initial = triangulate_all(cameras, obs, options.triangulation_outlier_px, threads);
    let before = triangulated_errors(cameras, obs, &initial);
    let mut problem = BundleProblem { cameras: cameras.to_vec(), ..BundleProblem::default() };
    let triangulated: Vec<usize> = (0..initial.len()).filter(|&p| initial[p].is_some()).collect();
    let points_triangulated = triangulated.len();
    let keep = options.max_points.max(1).min(triangulated.len());
    for i in 0..keep {
        let p = triangulated[i * triangulated.len() / keep];
        let Some(pt) = initial[p] else { continue };
        let index = problem.points.len();
        problem.points.push(pt);
        for c in 0..obs.n_cams {
            if let Some(pixel) = obs.pixel(c, p) {
                problem.observations.push(Observation { camera: c, point: index, pixel });
            }
        }
    }
    if problem.points.is_empty() {
        return Err(BundleError::NotEnoughData("no point could be triangulated".into()));
    }
    let bundle = bundle_adjust(&problem, &options.bundle, progress)?;
    let refined = triangulate_all(&bundle.cameras, obs, options.triangulation_outlier_px, threads);
    let after = triangulated_errors(&bundle.cameras, obs, &refined);
    Ok(RefineResult { bundle, points_triangulated, before, after })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Distortion;
    use nalgebra::{Matrix3, Rotation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal, UnitSphere};
    use rand_pcg::Pcg64;

    /// Wand marker positions along the wand, metres.
    const WAND: [f64; 3] = [0.0, 0.2, 0.5];

    fn ring_cameras(n: usize) -> Vec<CameraModel> {
        crate::test_ring::Ring {
            radius_m: 4.0,
            heights_m: [2.5, 2.8],
            focal_px: 1100.0,
            distortion: Distortion { k1: -0.08, k2: 0.02, p1: 0.0, p2: 0.0, k3: 0.0 },
            target_z_m: 1.0,
        }
        .cameras(n)
    }

    struct Scene {
        truth_cameras: Vec<CameraModel>,
        truth_points: Vec<Point3<f64>>,
        problem: BundleProblem,
        /// Indices of the observations moved as gross outliers.
        outliers: Vec<usize>,
    }

    /// `frames` wand frames in a 2 x 2 x 1.6 m volume seen by a ring of 8 cameras, 0.3 px noise,
    /// `outlier_fraction` of the observations moved 50 px; starting cameras perturbed by ~1 deg,
    /// ~5 cm and ~2 % focal; starting points triangulated with the perturbed cameras.
    fn wand_scene(seed: u64, frames: usize, outlier_fraction: f64) -> Scene {
        let mut rng = Pcg64::seed_from_u64(seed);
        let truth = ring_cameras(8);
        let noise = Normal::new(0.0, 0.3).unwrap();
        let mut truth_points = Vec::new();
        let mut observations = Vec::new();
        let mut groups = Vec::new();
        while groups.len() < frames {
            let c = Point3::new(rng.gen_range(-1.6..1.6), rng.gen_range(-1.6..1.6), rng.gen_range(0.2..2.0));
            let d: [f64; 3] = UnitSphere.sample(&mut rng);
            let d = Vector3::from(d);
            let first = truth_points.len();
            let pts: Vec<Point3<f64>> = WAND.iter().map(|s| c + d * (s - 0.25)).collect();
            let mut obs = Vec::new();
            for (k, p) in pts.iter().enumerate() {
                for (ci, cam) in truth.iter().enumerate() {
                    let Some(px) = cam.project(p) else { continue };
                    if !cam.in_image(&px) {
                        continue;
                    }
                    let px = px + Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng));
                    obs.push(Observation { camera: ci, point: first + k, pixel: px });
                }
            }
            truth_points.extend(pts);
            observations.extend(obs);
            groups.push(RigidGroup {
                points: vec![first, first + 1, first + 2],
                distances: vec![
                    DistanceConstraint { a: 0, b: 1, length_m: WAND[1] - WAND[0] },
                    DistanceConstraint { a: 1, b: 2, length_m: WAND[2] - WAND[1] },
                    DistanceConstraint { a: 0, b: 2, length_m: WAND[2] - WAND[0] },
                ],
            });
        }
        let mut outliers = Vec::new();
        for (i, o) in observations.iter_mut().enumerate() {
            if rng.gen_bool(outlier_fraction) {
                let a = rng.gen_range(0.0..std::f64::consts::TAU);
                o.pixel += Vector2::new(a.cos(), a.sin()) * 50.0;
                outliers.push(i);
            }
        }
        let angle = Normal::new(0.0, 1f64.to_radians()).unwrap();
        let shift = Normal::new(0.0, 0.05).unwrap();
        let focal = Normal::new(0.0, 0.02).unwrap();
        let cameras: Vec<CameraModel> = truth
            .iter()
            .map(|c| {
                let mut c = c.clone();
                let axis: [f64; 3] = UnitSphere.sample(&mut rng);
                let dr = so3_exp(&(Vector3::from(axis) * angle.sample(&mut rng)));
                let centre =
                    c.center() + Vector3::new(shift.sample(&mut rng), shift.sample(&mut rng), shift.sample(&mut rng));
                let r = dr * c.camera_from_world.0.rotation.to_rotation_matrix();
                let t = -(r * centre.coords);
                c.camera_from_world =
                    CameraFromWorld(Isometry3::from_parts(t.into(), UnitQuaternion::from_rotation_matrix(&r)));
                let f = 1.0 + focal.sample(&mut rng);
                c.intrinsics.fx *= f;
                c.intrinsics.fy *= f;
                c
            })
            .collect();
        let mut views: Vec<Vec<(usize, Point2<f64>)>> = vec![Vec::new(); truth_points.len()];
        for o in &observations {
            views[o.point].push((o.camera, o.pixel));
        }
        let points =
            views.iter().map(|v| triangulate_robust(&cameras, v, 20.0).unwrap_or(Point3::new(0.0, 0.0, 1.0))).collect();
        Scene {
            truth_cameras: truth,
            truth_points,
            problem: BundleProblem { cameras, points, observations, groups },
            outliers,
        }
    }

    /// Similarity `(s, R, t)` minimising `sum |s R a + t - b|^2` (Umeyama).
    fn similarity(a: &[Point3<f64>], b: &[Point3<f64>]) -> (f64, Rotation3<f64>, Vector3<f64>) {
        let n = a.len() as f64;
        let ca = a.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
        let cb = b.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
        let mut cov = Matrix3::zeros();
        let mut var = 0.0;
        for (p, q) in a.iter().zip(b) {
            cov += (q.coords - cb) * (p.coords - ca).transpose();
            var += (p.coords - ca).norm_squared();
        }
        let svd = cov.svd(true, true);
        let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
        let mut d = Matrix3::identity();
        if (u * vt).determinant() < 0.0 {
            d[(2, 2)] = -1.0;
        }
        let r = u * d * vt;
        let s = (svd.singular_values.component_mul(&d.diagonal())).sum() / var;
        let t = cb - s * r * ca;
        (s, Rotation3::from_matrix_unchecked(r), t)
    }

    /// Worst camera centre error (m), orientation error (deg) and relative focal error after aligning
    /// the estimate to the truth by the similarity that maps the estimated points onto the true ones.
    fn camera_errors(scene: &Scene, cameras: &[CameraModel], points: &[Point3<f64>]) -> (f64, f64, f64) {
        let (s, r, t) = similarity(points, &scene.truth_points);
        let (mut dc, mut da, mut df) = (0.0f64, 0.0f64, 0.0f64);
        for (est, tru) in cameras.iter().zip(&scene.truth_cameras) {
            let c = s * (r * est.center().coords) + t;
            dc = dc.max((c - tru.center().coords).norm());
            // World-from-camera rotation of the estimate in the truth frame: R * R_wc.
            let rot_est = r * est.camera_from_world.0.rotation.to_rotation_matrix().inverse();
            let rot_true = tru.camera_from_world.0.rotation.to_rotation_matrix().inverse();
            da = da.max(rot_est.angle_to(&rot_true).to_degrees());
            df = df.max((est.intrinsics.fx / tru.intrinsics.fx - 1.0).abs());
            df = df.max((est.intrinsics.fy / tru.intrinsics.fy - 1.0).abs());
        }
        (dc, da, df)
    }

    /// Pose, focal lengths and k1, k2 free; the principal point held at its nominal value (the
    /// perturbation does not touch it). With it free too (`CameraFlags::STANDARD`) the optimum itself
    /// (reached also when starting from the truth) is up to 1.4 mm / 0.02 deg off on these scenes:
    /// the principal point trades against the camera centre, a limit of the data, not the solver.
    fn wand_options() -> BundleOptions {
        BundleOptions {
            flags: vec![CameraFlags {
                pose: true,
                intrinsics: [true, true, false, false],
                distortion: [true, true, false, false, false],
                fixed_aspect: false,
            }],
            // Wand data: the thresholds end at 2 px, ~7 sigma of the 0.3 px noise.
            thresholds_px: geometric_thresholds(15.0, 2.0, 6),
            threads: 2,
            ..BundleOptions::default()
        }
    }

    /// 2000 wand frames, perturbed cameras: the stage-level targets (centres 1 mm, orientation
    /// 0.05 deg, focal 0.1 %) hold with room to spare, and the perturbation was far larger.
    #[test]
    fn wand_recovers_perturbed_cameras() {
        let scene = wand_scene(7, 2000, 0.0);
        let (c0, a0, f0) = camera_errors(&scene, &scene.problem.cameras, &scene.problem.points);
        let t0 = std::time::Instant::now();
        let mut last = None;
        let result = bundle_adjust(&scene.problem, &wand_options(), &mut |p| last = Some(*p)).unwrap();
        let (c1, a1, f1) = camera_errors(&scene, &result.cameras, &result.points);
        eprintln!(
            "wand: {} obs; start: centre {:.1} mm, angle {:.3} deg, focal {:.3} %; after: centre {:.4} mm, angle {:.5} deg, \
             focal {:.5} %; median {:.3} -> {:.3} px; {} iterations, {:.2} s",
            scene.problem.observations.len(),
            c0 * 1e3,
            a0,
            f0 * 100.0,
            c1 * 1e3,
            a1,
            f1 * 100.0,
            result.before.median_px,
            result.after.median_px,
            result.iterations,
            t0.elapsed().as_secs_f64()
        );
        // Stage-level targets from the brief.
        assert!(c1 < 1e-3 && a1 < 0.05 && f1 < 1e-3, "centre {c1} m, angle {a1} deg, focal {f1}");
        // The perturbation was ~50 mm / ~1 deg / ~2 %: at least 20x better everywhere.
        assert!(c1 < c0 / 20.0 && a1 < a0 / 20.0 && f1 < f0 / 20.0);
        // Median of |r| for 2D Gaussian noise with sigma 0.3 px is 0.3 sqrt(2 ln 2) = 0.353 px; the
        // fit absorbs a little of it (~15 params per 6000 obs per camera), so 0.30-0.40.
        assert!((0.30..0.40).contains(&result.after.median_px), "{}", result.after.median_px);
        // Nothing is rejected without outliers: the last threshold (2 px) is ~7 sigma.
        let rejected: usize = result.per_camera.iter().map(|c| c.rejected).sum();
        assert!(rejected < scene.problem.observations.len() / 1000, "{rejected} rejected");
        let last = last.unwrap();
        assert_eq!((last.pass, last.passes), (5, 6));
    }

    /// 5 % of the observations moved 50 px: every one of them is rejected, almost no inlier is, and
    /// the cameras meet the same targets.
    #[test]
    fn wand_rejects_gross_outliers() {
        let scene = wand_scene(11, 2000, 0.05);
        let result = bundle_adjust(&scene.problem, &wand_options(), &mut |_| {}).unwrap();
        let (c1, a1, f1) = camera_errors(&scene, &result.cameras, &result.points);
        let kept_outliers = scene.outliers.iter().filter(|&&i| result.used[i]).count();
        let n_in = scene.problem.observations.len() - scene.outliers.len();
        let rejected_inliers = result.used.iter().filter(|&&u| !u).count() - (scene.outliers.len() - kept_outliers);
        eprintln!(
            "outliers: {} of {} obs; kept {kept_outliers}; inliers rejected {rejected_inliers}; centre {:.4} mm, \
             angle {:.5} deg, focal {:.5} %; used median {:.3} px",
            scene.outliers.len(),
            scene.problem.observations.len(),
            c1 * 1e3,
            a1,
            f1 * 100.0,
            result.after_used.median_px
        );
        assert_eq!(kept_outliers, 0, "a 50 px outlier is 25x the last threshold");
        // Inliers lost: those whose point lost its other views to outliers (a point needs 2 views),
        // well under 1 %.
        assert!(rejected_inliers < n_in / 100, "{rejected_inliers} inliers rejected");
        assert!(c1 < 1e-3 && a1 < 0.05 && f1 < 1e-3, "centre {c1} m, angle {a1} deg, focal {f1}");
    }

    /// The Schur-reduced step equals the dense solve of the damped normal equations on a tiny
    /// problem (3 cameras, one wand group, free points; every camera parameter free except the
    /// gauge). Agreement to 1e-8 relative: both are direct solves of a well-conditioned system.
    #[test]
    fn reduced_step_matches_dense_solve() {
        let mut scene = wand_scene(3, 3, 0.0);
        scene.problem.cameras.truncate(3);
        scene.problem.observations.retain(|o| o.camera < 3);
        // Frames 1 and 2 become free points; frame 0 stays a wand.
        scene.problem.groups.truncate(1);
        let options = BundleOptions {
            flags: vec![CameraFlags::ALL, CameraFlags::ANIPOSE, CameraFlags::POSE_ONLY],
            loss: RobustLoss::Huber { scale_px: 1.0 },
            ..BundleOptions::default()
        };
        let problem = &scene.problem;
        let solver = Solver::new(problem, &options).unwrap();
        let errors = solver.errors(&problem.cameras, &problem.points);
        let active = solver.select(&errors, f64::INFINITY);
        let lambda = 1e-3;
        let (dc, dp, _) = solver.step(&problem.cameras, &problem.points, &active, lambda).unwrap();
        // Dense: columns = reduced camera params, then 3 per point.
        let nc = solver.layout.n;
        let np = problem.points.len();
        let nt = nc + 3 * np;
        let mut rows: Vec<(Vec<f64>, f64)> = Vec::new();
        for (i, o) in problem.observations.iter().enumerate() {
            if !active.obs[i] {
                continue;
            }
            let cam = &problem.cameras[o.camera];
            let j = project_with_jacobian(
                &cam.intrinsics,
                &cam.distortion,
                &cam.camera_from_world.0,
                &problem.points[o.point],
            )
            .unwrap();
            let r = j.pixel - o.pixel;
            let sw = options.loss.weight(r.norm_squared()).sqrt();
            for row in 0..2 {
                let mut jr = vec![0.0; nt];
                for (q, &pi) in solver.layout.free[o.camera].iter().enumerate() {
                    jr[solver.layout.offset[o.camera] + q] =
                        sw * camera_column(&j, pi, row, solver.layout.aspect[o.camera]);
                }
                for x in 0..3 {
                    jr[nc + 3 * o.point + x] = sw * j.d_point[(row, x)];
                }
                rows.push((jr, sw * r[row]));
            }
        }
        for g in &problem.groups {
            for d in &g.distances {
                let (a, b) = (g.points[d.a], g.points[d.b]);
                let v = problem.points[a] - problem.points[b];
                let ja = v / (v.norm() * options.distance_sigma_m);
                let mut jr = vec![0.0; nt];
                for x in 0..3 {
                    jr[nc + 3 * a + x] = ja[x];
                    jr[nc + 3 * b + x] = -ja[x];
                }
                rows.push((jr, (v.norm() - d.length_m) / options.distance_sigma_m));
            }
        }
        let jm = DMatrix::from_fn(rows.len(), nt, |i, k| rows[i].0[k]);
        let rv = DVector::from_fn(rows.len(), |i, _| rows[i].1);
        let mut h = jm.transpose() * &jm;
        for i in 0..nt {
            h[(i, i)] += lambda * h[(i, i)].max(1e-12);
        }
        let dense = h.cholesky().unwrap().solve(&(-(jm.transpose() * rv)));
        let scale = dense.amax();
        for i in 0..nc {
            assert!((dense[i] - dc[i]).abs() < 1e-8 * scale, "camera param {i}: {} vs {}", dense[i], dc[i]);
        }
        assert_eq!(dp.len(), np);
        for (p, d) in &dp {
            for x in 0..3 {
                let e = dense[nc + 3 * p + x];
                assert!((e - d[x]).abs() < 1e-8 * scale, "point {p}[{x}]: {e} vs {}", d[x]);
            }
        }
    }

    /// aniposelib's 12-camera mouse data (176,868 points): triangulate with the starting calibration,
    /// adjust, re-triangulate. aniposelib's own adjustment reached ~12 px and its test expects a
    /// median below 10 px.
    #[test]
    fn aniposelib_12_cameras() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        let dir = dir.join("calib/aniposelib_mouse-outdoor_12cam");
        let text = std::fs::read_to_string(dir.join("calibration_right_4_10_2026_adjusted.toml")).unwrap();
        let cal = crate::calib::anipose::parse_calibration_toml(&text).unwrap();
        let bytes = std::fs::read(dir.join("points_right_4_10_2026_sub.npz")).unwrap();
        let obs = crate::calib::anipose::read_points_npz(&bytes).unwrap();
        let t0 = std::time::Instant::now();
        let options = RefineOptions {
            bundle: BundleOptions { threads: 2, ..RefineOptions::default().bundle },
            ..RefineOptions::default()
        };
        let r = refine_from_observations(&cal.cameras, &obs, &options, &mut |p| {
            if p.iteration == 0 {
                eprintln!(
                    "  pass {}/{} threshold {:.1} px: cost {:.4e}, median {:.2} px, {} obs, {:.1} s",
                    p.pass + 1,
                    p.passes,
                    p.threshold_px,
                    p.cost,
                    p.median_error_px,
                    p.observations_used,
                    t0.elapsed().as_secs_f64()
                );
            }
        })
        .unwrap();
        let secs = t0.elapsed().as_secs_f64();
        eprintln!(
            "aniposelib 12 cameras: {} points triangulated of {}, {} observations in the adjustment; before: median \
             {:.2} px, p90 {:.1} px, RMS {:.3e} px; after: median {:.2} px, p90 {:.1} px, RMS {:.3e} px (used in the \
             last pass: {} obs, median {:.2} px, RMS {:.2} px); {} iterations; {secs:.1} s",
            r.points_triangulated,
            obs.n_points,
            r.bundle.residuals.len(),
            r.before.median_px,
            r.before.p90_px,
            r.before.rms_px,
            r.after.median_px,
            r.after.p90_px,
            r.after.rms_px,
            r.bundle.after_used.count,
            r.bundle.after_used.median_px,
            r.bundle.after_used.rms_px,
            r.bundle.iterations
        );
        for (c, st) in r.bundle.per_camera.iter().enumerate() {
            let cam = &r.bundle.cameras[c];
            eprintln!(
                "  cam {c}: used {} rejected {} rms {:.2} px; fx {:.1} fy {:.1} k1 {:.3}",
                st.used, st.rejected, st.rms_px, cam.intrinsics.fx, cam.intrinsics.fy, cam.distortion.k1
            );
            // Not a truth test (there is no reference calibration), a sanity one: the starting focal
            // length is 527 px for every camera and the results lie in 439-556 px; a degenerate
            // solution (seen with other options) drifts to ~1000 px.
            let ratio = cam.intrinsics.fx / cal.cameras[c].intrinsics.fx;
            assert!((0.75..1.33).contains(&ratio), "camera {c}: focal {} px", cam.intrinsics.fx);
        }
        // README: plain DLT with the file's calibration gives a median of ~50 px; robust
        // triangulation (outlier views dropped) gives ~31 px. Either way far above the result.
        assert!(r.before.median_px > 20.0, "median before {}", r.before.median_px);
        // aniposelib's test expects below 10 px (its own run reached ~12 px); measured 0.78 px here,
        // so 2 px leaves room for platform differences but still fails a half-converged run.
        assert!(r.after.median_px < 2.0, "median after {}", r.after.median_px);
        // Measured ~12 s on the 2-core machine under load; the brief's budget is 60 s.
        assert!(secs < 60.0, "{secs} s");
    }

    #[test]
    fn malformed_problems_are_errors() {
        let scene = wand_scene(5, 5, 0.0);
        let mut p = scene.problem.clone();
        p.observations[0].camera = 99;
        assert!(bundle_adjust(&p, &BundleOptions::default(), &mut |_| {})
            .unwrap_err()
            .to_string()
            .contains("camera 99"));
        let mut p = scene.problem.clone();
        p.groups[1].points[0] = p.groups[0].points[0];
        assert!(bundle_adjust(&p, &BundleOptions::default(), &mut |_| {}).is_err());
        let mut p = scene.problem.clone();
        p.groups[0].distances[0].b = 7;
        assert!(bundle_adjust(&p, &BundleOptions::default(), &mut |_| {}).is_err());
        let opts = BundleOptions { flags: vec![CameraFlags::ALL; 3], ..BundleOptions::default() };
        assert!(bundle_adjust(&scene.problem, &opts, &mut |_| {}).unwrap_err().to_string().contains("3 camera flags"));
    }
}
