//! Time offsets of free-running cameras estimated from what they saw, for cameras whose timestamps
//! cannot be trusted (a USB stack that stamps at the end of a transfer, UVC cameras with pipelines of
//! different depths: each camera's stamps late by its own unknown constant).
//!
//! Every method gives, per camera `c`, the offset `d_c`: how much later camera `c` stamps an instant
//! than the reference camera (camera 0, offset 0) does; `stamp - d_c` is on the reference's clock.
//! A latency common to every camera changes nothing the images show and cannot be estimated: the
//! reference camera's clock is the stage's.
//!
//! # Epipolar (calibrated cameras): [`estimate_offsets_epipolar`]
//!
//! Two calibrated views of the same instant obey the epipolar constraint `x_b^T E_ba x_a = 0`
//! (normalised, undistorted coordinates; `E_ba = [t]_x R` of `b_from_a`; R. Hartley and A.
//! Zisserman, "Multiple View Geometry", 2nd ed., 2004, sec. 9.6). Views of *different* instants do
//! not: a marker moving at image speed `v` perpendicular to the epipolar line leaves it by `v |d|`.
//! The offset of camera `b` from camera `a` is the one that brings `b`'s 2D trajectories back onto
//! `a`'s epipolar lines: for a candidate `delta`, `b`'s 2D tracks are resampled at each of `a`'s
//! frame times plus `delta` (cubic Lagrange through the four frames around it, linear where a track
//! is shorter; tracks linked frame to frame by [`PointLinker`]), every point of `a` takes the
//! distance (pixels of `b`) of the nearest resampled point of `b` to its epipolar line, and the cost
//! is the mean of a robust Geman-McClure loss `e^2 / (e^2 + s^2)` of those distances (wrong nearest
//! points and markers only one camera sees saturate at 1 and do not pull the minimum). The cost is
//! searched on a grid of `search-frames` either way (steps of `1 / grid-steps-per-frame` frame), then
//! refined by golden-section search (J. Kiefer, "Sequential minimax search for a maximum", Proc. AMS
//! 1953) on the bracket around the grid's minimum, to `tolerance-s`. Offsets that minimise the
//! epipolar residual of tracked points are the temporal self-calibration of G. P. Stein, "Tracking
//! from multiple view points: self-calibration of space and time", CVPR 1999, and of Y. Caspi and
//! M. Irani, "Spatio-temporal alignment of sequences", IEEE PAMI 2002 (trajectory-based alignment);
//! here with sub-frame resampling of the trajectories rather than whole-frame shifts.
//!
//! Every pair of cameras is solved; the pairs whose cost has a clear interior minimum (its median
//! over the grid at least `min-contrast` above the minimum) give `d_b - d_a = delta_ab`, weighted by
//! that contrast times the points that voted, and the offsets are their weighted least-squares
//! solution with `d_0 = 0` (one robust pass: pairs further than 0.15 frame or three robust standard
//! deviations from the solution are left out and it is solved again). A camera that no reliable pair
//! reaches is an error.
//!
//! # Flash (any cameras): [`flash_events`], [`estimate_offsets_flash`]
//!
//! A flash all cameras see (a photographic flash or an LED slate lit for `duration` seconds, longer
//! than an exposure plus a frame period) shows in a blob camera as one very large blob in every frame
//! whose exposure it lit; the blob's size grows with the light the exposure collected (the simulator
//! makes it proportional: `sim/src/camera.rs`). A frame is lit when its largest blob is at least
//! `min-area-px`; a run of lit frames is one flash, and each frame's lit fraction is its area over
//! the run's largest (a frame wholly inside the flash). The onset is then known within an interval:
//! exactly (`end of exposure - fraction x exposure`) when the first lit exposure was lit in part,
//! else between the end of the exposure before and the start of the first lit one; the end of the
//! flash gives a second interval (shifted back by the known duration); their intersection is the
//! onset. The offset from the reference camera is the intersection, over flashes matched by time,
//! of the intervals `[lo_c - hi_0, hi_c - lo_0]`, and its middle is the estimate (with an exposure
//! much shorter than the period, to within half the dark gap, i.e. about a frame's resolution,
//! improved by every further flash at another phase).
//!
//! # Speed (uncalibrated cameras): [`estimate_offsets_speed`]
//!
//! The cross-correlation of per-camera image speeds ([`super::resample::estimate_offsets`], as
//! Pose2Sim synchronises on keypoint speeds), with its frame-counter lags turned into stamp offsets.
//! Weak on a walk with occlusions (the ignored test in `tests/tests/free_running.rs` measured 4.5
//! frames of error); the fallback when nothing better is available.

use nalgebra::{DMatrix, DVector, Matrix3, Point2, Vector3};
use serde::{Deserialize, Serialize};

use super::resample::{estimate_offsets, speed_signal, CameraFrame2D, FrameClock, PointLinker};
use crate::camera::CameraModel;

/// Errors of offset estimation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum EstimateError {
    /// Fewer than two cameras.
    #[error("offset estimation needs at least two cameras, got {0}")]
    TooFewCameras(usize),
    /// Frames were given for a different number of cameras than the calibration has.
    #[error("frames for {frames} cameras but {cameras} calibrated cameras: give one frame list per camera")]
    CameraCount {
        /// Calibrated cameras.
        cameras: usize,
        /// Frame lists.
        frames: usize,
    },
    /// The frame rate is not a finite positive number.
    #[error("frame rate {0} Hz: must be finite and positive")]
    BadRate(f64),
    /// A setting is out of range.
    #[error("offset estimation: {0}")]
    BadParams(String),
    /// No reliable pair (epipolar) or no matched flash reaches this camera.
    #[error("camera {camera}: no offset can be estimated ({why})")]
    Unreachable {
        /// The camera (index in the input).
        camera: usize,
        /// Why, in words.
        why: String,
    },
    /// The cross-correlation fallback failed.
    #[error("offsets from image speeds: {0}")]
    Speed(#[from] super::resample::SyncError),
}

/// Which estimator `[acquisition.estimate]` uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SyncMethod {
    /// Epipolar residual of 2D trajectories (calibrated cameras).
    #[default]
    Epipolar,
    /// A flash seen by every camera.
    Flash,
    /// Cross-correlated 2D speeds (uncalibrated cameras; weak).
    Speed,
}

/// Tuning of [`estimate_offsets_epipolar`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct EpipolarSyncParams {
    /// Offsets searched either way, frames (the coarse grid's half-width).
    pub search_frames: f64,
    /// Grid steps per frame (8: an eighth of a frame, 1 ms at 120 Hz).
    pub grid_steps_per_frame: u32,
    /// Golden-section refinement stops when the bracket is narrower than this, s.
    pub tolerance_s: f64,
    /// Scale of the robust loss, pixels (about the epipolar residual of a well-calibrated stage plus
    /// noise: beyond a few of it a point is a mismatch).
    pub robust_px: f64,
    /// Gate of the frame-to-frame 2D link, pixels ([`PointLinker`]).
    pub gate_px: f64,
    /// Use every `frame-stride`-th frame of the first camera of a pair.
    pub frame_stride: usize,
    /// A pair is used when the median of its grid costs is at least this fraction above the minimum.
    pub min_contrast: f64,
}

impl Default for EpipolarSyncParams {
    fn default() -> Self {
        EpipolarSyncParams {
            search_frames: 1.5,
            grid_steps_per_frame: 8,
            tolerance_s: 2e-5,
            robust_px: 1.5,
            gate_px: 15.0,
            frame_stride: 1,
            min_contrast: 0.02,
        }
    }
}

/// One camera's estimated offset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CameraOffset {
    /// How much later this camera stamps an instant than the reference camera, s.
    pub offset_s: f64,
    /// The same in frames at the nominal rate.
    pub offset_frames: f64,
    /// Pairs (epipolar) or flashes that went into it.
    pub support: usize,
    /// Spread: RMS residual of its pairs (epipolar), half-width of its interval (flash), s.
    pub spread_s: f64,
}

/// One pair's result of the epipolar search ([`EpipolarEstimate::pairs`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PairOffset {
    /// First camera.
    pub a: usize,
    /// Second camera.
    pub b: usize,
    /// `d_b - d_a`, s.
    pub offset_s: f64,
    /// Cost at the minimum (mean robust loss, 0..1).
    pub cost: f64,
    /// (median grid cost - minimum) / median.
    pub contrast: f64,
    /// Points of `a` that voted at the minimum.
    pub points: usize,
    /// Whether the pair went into the solution.
    pub used: bool,
}

/// Result of [`estimate_offsets_epipolar`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpipolarEstimate {
    /// Per camera (camera 0: 0).
    pub offsets: Vec<CameraOffset>,
    /// Every pair searched.
    pub pairs: Vec<PairOffset>,
}

/// A camera's frames prepared for resampling: smoothed times, undistorted normalised points, tracks.
struct Prepared {
    times: Vec<f64>,
    points: Vec<Vec<[f64; 2]>>,
    /// Per frame, (track, point index) sorted by track.
    index: Vec<Vec<(u64, usize)>>,
    tracks: Vec<Vec<u64>>,
    period_s: f64,
    focal_px: f64,
}

/// Smoothed frame times: a robust line through all stamps (Theil-Sen, [`FrameClock`]); the raw stamps
/// where the fit restarted (a step) or is missing.
fn smoothed_times(frames: &[CameraFrame2D]) -> Vec<f64> {
    let mut clock = FrameClock::new(frames.len());
    for f in frames {
        clock.observe(f.seq, f.time_s);
    }
    match clock.fit() {
        Some(fit) if clock.resets() == 0 && clock.len() + clock.rejected() as usize >= frames.len() => {
            frames.iter().map(|f| fit.time_of(f.seq)).collect()
        }
        _ => frames.iter().map(|f| f.time_s).collect(),
    }
}

impl Prepared {
    fn new(camera: &CameraModel, frames: &[CameraFrame2D], rate_hz: f64, gate_px: f64) -> Self {
        let times = smoothed_times(frames);
        let mut linker = PointLinker::new(gate_px);
        let mut points = Vec::with_capacity(frames.len());
        let mut index = Vec::with_capacity(frames.len());
        let mut tracks = Vec::with_capacity(frames.len());
        for (f, &t) in frames.iter().zip(&times) {
            let finite: Vec<Point2<f64>> =
                f.points.iter().copied().filter(|p| p.x.is_finite() && p.y.is_finite()).collect();
            let links = linker.link(t, &finite);
            let pts: Vec<[f64; 2]> = finite
                .iter()
                .map(|p| {
                    let (x, y) = camera.pixel_to_normalised(p);
                    [x, y]
                })
                .collect();
            let tr: Vec<u64> = links.iter().map(|l| l.track).collect();
            let mut ix: Vec<(u64, usize)> = tr.iter().copied().enumerate().map(|(i, t)| (t, i)).collect();
            ix.sort_unstable();
            points.push(pts);
            index.push(ix);
            tracks.push(tr);
        }
        Prepared { times, points, index, tracks, period_s: 1.0 / rate_hz, focal_px: camera.intrinsics.fx }
    }

    fn find(&self, frame: usize, track: u64) -> Option<[f64; 2]> {
        let ix = self.index.get(frame)?;
        let k = ix.binary_search_by(|(t, _)| t.cmp(&track)).ok()?;
        let (_, i) = ix.get(k)?;
        self.points.get(frame)?.get(*i).copied()
    }

    /// Whether frames `i` and `i + 1` are consecutive (no dropped frame between).
    fn adjacent(&self, i: usize) -> bool {
        match (self.times.get(i), self.times.get(i + 1)) {
            (Some(a), Some(b)) => b - a <= 1.5 * self.period_s && b > a,
            _ => false,
        }
    }

    /// The tracked points at time `t` (normalised), into `out`.
    fn sample(&self, t: f64, out: &mut Vec<[f64; 2]>) {
        out.clear();
        let after = self.times.partition_point(|&x| x <= t);
        let Some(k) = after.checked_sub(1) else { return };
        if !self.adjacent(k) {
            return;
        }
        let (Some(&tk), Some(&tk1)) = (self.times.get(k), self.times.get(k + 1)) else { return };
        let cubic_ok = k >= 1 && self.adjacent(k - 1) && self.adjacent(k + 1);
        let (Some(pts), Some(trs)) = (self.points.get(k), self.tracks.get(k)) else { return };
        for (p, &tr) in pts.iter().zip(trs) {
            let Some(p1) = self.find(k + 1, tr) else { continue };
            let cubic = if cubic_ok {
                match (self.find(k - 1, tr), self.find(k + 2, tr), self.times.get(k - 1), self.times.get(k + 2)) {
                    (Some(p0), Some(p2), Some(&t0), Some(&t2)) => {
                        Some(lagrange4([t0, tk, tk1, t2], [p0, *p, p1, p2], t))
                    }
                    _ => None,
                }
            } else {
                None
            };
            out.push(cubic.unwrap_or_else(|| {
                let s = (t - tk) / (tk1 - tk);
                [p[0] + (p1[0] - p[0]) * s, p[1] + (p1[1] - p[1]) * s]
            }));
        }
    }
}

/// The cubic Lagrange polynomial through four samples, at `at`.
fn lagrange4(t: [f64; 4], p: [[f64; 2]; 4], at: f64) -> [f64; 2] {
    let mut out = [0.0; 2];
    for i in 0..4 {
        let mut w = 1.0;
        for j in 0..4 {
            if i != j {
                w *= (at - t[j]) / (t[i] - t[j]);
            }
        }
        out[0] += w * p[i][0];
        out[1] += w * p[i][1];
    }
    out
}

/// The essential matrix `E_ba` with `x_b^T E x_a = 0`.
fn essential(a: &CameraModel, b: &CameraModel) -> Matrix3<f64> {
    let b_from_a = b.camera_from_world.0 * a.camera_from_world.0.inverse();
    let t = b_from_a.translation.vector;
    let r = b_from_a.rotation.to_rotation_matrix().into_inner();
    t.cross_matrix() * r
}

/// One pair's cost function: camera `a`'s epipolar lines in `b` per frame, and `b` prepared.
struct PairCost<'a> {
    a_times: Vec<f64>,
    /// Per used frame of `a`: lines `(l0, l1, l2)` normalised so that `l0^2 + l1^2 = 1`.
    lines: Vec<Vec<Vector3<f64>>>,
    b: &'a Prepared,
    robust2: f64,
}

impl PairCost<'_> {
    /// Mean robust loss and the number of points that voted.
    fn eval(&self, delta: f64, buf: &mut Vec<[f64; 2]>) -> (f64, usize) {
        let (mut sum, mut n) = (0.0, 0usize);
        let f = self.b.focal_px;
        for (t, lines) in self.a_times.iter().zip(&self.lines) {
            self.b.sample(t + delta, buf);
            if buf.is_empty() {
                continue;
            }
            for l in lines {
                let mut best = f64::INFINITY;
                for p in buf.iter() {
                    let e = (l.x * p[0] + l.y * p[1] + l.z).abs();
                    best = best.min(e);
                }
                let e_px = best * f;
                let e2 = e_px * e_px;
                sum += e2 / (e2 + self.robust2);
                n += 1;
            }
        }
        if n == 0 {
            (f64::INFINITY, 0)
        } else {
            (sum / n as f64, n)
        }
    }
}

fn check_rate(rate_hz: f64) -> Result<(), EstimateError> {
    if rate_hz.is_finite() && rate_hz > 0.0 {
        Ok(())
    } else {
        Err(EstimateError::BadRate(rate_hz))
    }
}

/// Search one pair: grid, then golden section on the bracket around the grid's minimum.
fn search_pair(cost: &PairCost<'_>, params: &EpipolarSyncParams, period_s: f64, a: usize, b: usize) -> PairOffset {
    let mut buf = Vec::new();
    let steps_half = (params.search_frames * f64::from(params.grid_steps_per_frame)).round().max(1.0) as i64;
    let h = period_s / f64::from(params.grid_steps_per_frame);
    let grid: Vec<(f64, f64, usize)> = (-steps_half..=steps_half)
        .map(|i| {
            let d = i as f64 * h;
            let (c, n) = cost.eval(d, &mut buf);
            (d, c, n)
        })
        .collect();
    let none = PairOffset { a, b, offset_s: 0.0, cost: f64::INFINITY, contrast: 0.0, points: 0, used: false };
    let Some((imin, &(dmin, cmin, _))) = grid.iter().enumerate().min_by(|x, y| x.1 .1.total_cmp(&y.1 .1)) else {
        return none;
    };
    if !cmin.is_finite() {
        return none;
    }
    let mut costs: Vec<f64> = grid.iter().map(|g| g.1).filter(|c| c.is_finite()).collect();
    costs.sort_by(f64::total_cmp);
    let median = costs.get(costs.len() / 2).copied().unwrap_or(cmin);
    let contrast = if median > 0.0 { (median - cmin) / median } else { 0.0 };
    let interior = imin > 0 && imin + 1 < grid.len();
    // Golden section on [dmin - h, dmin + h].
    let (mut lo, mut hi) = (dmin - h, dmin + h);
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let mut x1 = hi - g * (hi - lo);
    let mut x2 = lo + g * (hi - lo);
    let mut f1 = cost.eval(x1, &mut buf).0;
    let mut f2 = cost.eval(x2, &mut buf).0;
    let tol = params.tolerance_s.max(1e-9);
    let mut guard = 0;
    while hi - lo > tol && guard < 200 {
        guard += 1;
        if f1 <= f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - g * (hi - lo);
            f1 = cost.eval(x1, &mut buf).0;
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + g * (hi - lo);
            f2 = cost.eval(x2, &mut buf).0;
        }
    }
    let mut best = 0.5 * (lo + hi);
    let (mut bc, mut bn) = cost.eval(best, &mut buf);
    if bc > cmin {
        best = dmin;
        bc = cmin;
        bn = grid.get(imin).map(|g| g.2).unwrap_or(0);
    }
    PairOffset {
        a,
        b,
        offset_s: best,
        cost: bc,
        contrast,
        points: bn,
        used: interior && contrast >= params.min_contrast,
    }
}

/// Weighted least squares of `d_b - d_a = delta` with `d_0 = 0`; `None` when some camera is not
/// reached.
fn solve_offsets(n: usize, pairs: &[PairOffset], weight: &dyn Fn(&PairOffset) -> f64) -> Option<Vec<f64>> {
    let m = n.checked_sub(1)?;
    if m == 0 {
        return Some(vec![0.0]);
    }
    let mut ata = DMatrix::<f64>::zeros(m, m);
    let mut aty = DVector::<f64>::zeros(m);
    for p in pairs.iter().filter(|p| p.used) {
        let w = weight(p);
        let (ia, ib) = (p.a.checked_sub(1), p.b.checked_sub(1));
        if let Some(ib) = ib {
            ata[(ib, ib)] += w;
            aty[ib] += w * p.offset_s;
        }
        if let Some(ia) = ia {
            ata[(ia, ia)] += w;
            aty[ia] -= w * p.offset_s;
        }
        if let (Some(ia), Some(ib)) = (ia, ib) {
            ata[(ia, ib)] -= w;
            ata[(ib, ia)] -= w;
        }
    }
    let chol = ata.cholesky()?;
    let x = chol.solve(&aty);
    let mut out = vec![0.0];
    out.extend(x.iter().copied());
    out.iter().all(|v| v.is_finite()).then_some(out)
}

/// The first camera that no used pair touches.
fn unreached(n: usize, pairs: &[PairOffset]) -> Option<usize> {
    // Connectivity from camera 0 over used pairs.
    let mut seen = vec![false; n];
    let mut stack = vec![0usize];
    if let Some(s) = seen.first_mut() {
        *s = true;
    }
    while let Some(c) = stack.pop() {
        for p in pairs.iter().filter(|p| p.used) {
            let other = if p.a == c {
                p.b
            } else if p.b == c {
                p.a
            } else {
                continue;
            };
            if let Some(s) = seen.get_mut(other) {
                if !*s {
                    *s = true;
                    stack.push(other);
                }
            }
        }
    }
    seen.iter().position(|s| !s)
}

/// Offsets of calibrated cameras from the epipolar residual of their 2D trajectories (see the
/// [module docs](self)). `frames[c]` are camera `c`'s frames in stamp order (stamps on the host
/// clock, each camera's late by its unknown offset), `cameras[c]` its calibration; `rate_hz` the
/// nominal frame rate.
pub fn estimate_offsets_epipolar(
    cameras: &[CameraModel],
    frames: &[Vec<CameraFrame2D>],
    rate_hz: f64,
    params: &EpipolarSyncParams,
) -> Result<EpipolarEstimate, EstimateError> {
    check_rate(rate_hz)?;
    if cameras.len() != frames.len() {
        return Err(EstimateError::CameraCount { cameras: cameras.len(), frames: frames.len() });
    }
    let n = cameras.len();
    if n < 2 {
        return Err(EstimateError::TooFewCameras(n));
    }
    let ok = params.search_frames.is_finite()
        && params.search_frames > 0.0
        && params.search_frames <= 100.0
        && params.grid_steps_per_frame >= 1
        && params.grid_steps_per_frame <= 1000
        && params.tolerance_s.is_finite()
        && params.tolerance_s > 0.0
        && params.robust_px.is_finite()
        && params.robust_px > 0.0
        && params.gate_px.is_finite()
        && params.gate_px > 0.0
        && params.frame_stride >= 1
        && params.min_contrast.is_finite();
    if !ok {
        return Err(EstimateError::BadParams(format!(
            "{params:?}: search-frames in (0, 100], grid-steps-per-frame 1..=1000, positive tolerance-s, robust-px, gate-px, frame-stride >= 1"
        )));
    }
    let prepared: Vec<Prepared> =
        cameras.iter().zip(frames).map(|(c, f)| Prepared::new(c, f, rate_hz, params.gate_px)).collect();
    let period = 1.0 / rate_hz;
    let mut pairs = Vec::new();
    for a in 0..n {
        for b in (a + 1)..n {
            let (Some(ca), Some(cb), Some(pa), Some(pb)) =
                (cameras.get(a), cameras.get(b), prepared.get(a), prepared.get(b))
            else {
                continue;
            };
            let e = essential(ca, cb);
            let mut a_times = Vec::new();
            let mut lines = Vec::new();
            for (i, (t, pts)) in pa.times.iter().zip(&pa.points).enumerate() {
                if i % params.frame_stride != 0 || pts.is_empty() {
                    continue;
                }
                let ls: Vec<Vector3<f64>> = pts
                    .iter()
                    .filter_map(|p| {
                        let l = e * Vector3::new(p[0], p[1], 1.0);
                        let norm = (l.x * l.x + l.y * l.y).sqrt();
                        (norm > 1e-12).then(|| l / norm)
                    })
                    .collect();
                a_times.push(*t);
                lines.push(ls);
            }
            let cost = PairCost { a_times, lines, b: pb, robust2: params.robust_px * params.robust_px };
            pairs.push(search_pair(&cost, params, period, a, b));
        }
    }
    let weight = |p: &PairOffset| p.contrast * p.points as f64;
    if let Some(camera) = unreached(n, &pairs) {
        return Err(EstimateError::Unreachable {
            camera,
            why: "no camera pair with it shows a clear minimum of the epipolar residual: too little motion seen by both, or a wrong calibration".into(),
        });
    }
    let Some(first) = solve_offsets(n, &pairs, &weight) else {
        return Err(EstimateError::Unreachable { camera: 1, why: "the pairs' equations are singular".into() });
    };
    // One robust pass.
    let resid = |d: &[f64], p: &PairOffset| {
        d.get(p.b).copied().unwrap_or(0.0) - d.get(p.a).copied().unwrap_or(0.0) - p.offset_s
    };
    let mut abs: Vec<f64> = pairs.iter().filter(|p| p.used).map(|p| resid(&first, p).abs()).collect();
    abs.sort_by(f64::total_cmp);
    let mad = abs.get(abs.len() / 2).copied().unwrap_or(0.0);
    let limit = (3.0 * 1.4826 * mad).max(0.15 * period);
    let mut trimmed = pairs.clone();
    for p in trimmed.iter_mut() {
        if p.used && resid(&first, p).abs() > limit {
            p.used = false;
        }
    }
    let solution = if unreached(n, &trimmed).is_none() {
        match solve_offsets(n, &trimmed, &weight) {
            Some(s) => {
                pairs = trimmed;
                s
            }
            None => first,
        }
    } else {
        first
    };
    let offsets = (0..n)
        .map(|c| {
            let mine: Vec<f64> =
                pairs.iter().filter(|p| p.used && (p.a == c || p.b == c)).map(|p| resid(&solution, p)).collect();
            let spread = if mine.is_empty() {
                0.0
            } else {
                (mine.iter().map(|r| r * r).sum::<f64>() / mine.len() as f64).sqrt()
            };
            let d = solution.get(c).copied().unwrap_or(0.0);
            CameraOffset { offset_s: d, offset_frames: d * rate_hz, support: mine.len(), spread_s: spread }
        })
        .collect();
    Ok(EpipolarEstimate { offsets, pairs })
}

/// Tuning of the flash estimator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct FlashParams {
    /// A frame whose largest blob has at least this area, pixels, is lit by a flash (markers are tens
    /// of pixels; a flash thousands).
    pub min_area_px: f64,
    /// The cameras' exposure time, s (mid-exposure stamps).
    pub exposure_s: f64,
    /// How long a flash lasts, s; 0 = unknown (only the onset is used).
    pub duration_s: f64,
    /// A flash of one camera matches one of the reference within this, s.
    pub match_s: f64,
}

impl Default for FlashParams {
    fn default() -> Self {
        FlashParams { min_area_px: 1000.0, exposure_s: 1e-3, duration_s: 0.05, match_s: 0.1 }
    }
}

/// One camera frame for the flash estimator: its counter, stamp, and its largest blob's area.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlashFrame {
    /// Frame counter (gaps: dropped frames).
    pub seq: u64,
    /// Stamp (mid-exposure on the camera's clock), s.
    pub time_s: f64,
    /// Area of its largest blob, pixels (0 without blobs).
    pub largest_area_px: f64,
}

/// One flash as a camera saw it: its onset is in `[onset_lo_s, onset_hi_s]` (the camera's clock).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FlashEvent {
    /// Earliest onset consistent with the frames, s.
    pub onset_lo_s: f64,
    /// Latest onset, s.
    pub onset_hi_s: f64,
    /// Lit frames.
    pub frames: usize,
}

impl FlashEvent {
    /// The middle of the onset interval, s.
    pub fn onset_s(&self) -> f64 {
        0.5 * (self.onset_lo_s + self.onset_hi_s)
    }
}

/// Fractions this close to 1 count as a fully lit exposure (blob areas are whole pixels).
const FULL_LIT: f64 = 0.995;

/// The flashes in one camera's frames (stamp order; see the [module docs](self)). Runs of lit frames
/// that touch the first or last frame are left out (their start or end is unseen).
pub fn flash_events(frames: &[FlashFrame], rate_hz: f64, params: &FlashParams) -> Vec<FlashEvent> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Vec::new();
    }
    let e = params.exposure_s.max(0.0);
    let period = 1.0 / rate_hz;
    let lit = |f: &FlashFrame| f.largest_area_px.is_finite() && f.largest_area_px >= params.min_area_px;
    let mut out = Vec::new();
    let mut i = 0usize;
    while i < frames.len() {
        let Some(f) = frames.get(i) else { break };
        if !lit(f) {
            i += 1;
            continue;
        }
        let start = i;
        while frames.get(i + 1).is_some_and(|g| lit(g) && g.seq == frames.get(i).map_or(0, |h| h.seq) + 1) {
            i += 1;
        }
        let end = i;
        i += 1;
        if start == 0 || end + 1 >= frames.len() {
            continue;
        }
        let (Some(first), Some(last), Some(before), Some(after)) =
            (frames.get(start), frames.get(end), frames.get(start - 1), frames.get(end + 1))
        else {
            continue;
        };
        let peak = frames.get(start..=end).map_or(0.0, |r| r.iter().map(|f| f.largest_area_px).fold(0.0, f64::max));
        if peak <= 0.0 {
            continue;
        }
        // Previous exposure's end (the frame before; if it was dropped, one period earlier).
        let prev_end =
            if before.seq + 1 == first.seq { before.time_s + 0.5 * e } else { first.time_s - period + 0.5 * e };
        let next_start =
            if last.seq + 1 == after.seq { after.time_s - 0.5 * e } else { last.time_s + period - 0.5 * e };
        // A sliver of the flash below the area threshold may have lit the unlit neighbour.
        let sliver = (params.min_area_px / peak).min(1.0) * e;
        let f0 = first.largest_area_px / peak;
        let (mut lo, mut hi) = if f0 < FULL_LIT {
            let on = first.time_s + 0.5 * e - f0 * e;
            (on, on)
        } else {
            (prev_end - sliver, first.time_s - 0.5 * e)
        };
        if params.duration_s > 0.0 && end > start {
            let f1 = last.largest_area_px / peak;
            let (elo, ehi) = if f1 < FULL_LIT {
                let off = last.time_s - 0.5 * e + f1 * e;
                (off, off)
            } else {
                (last.time_s + 0.5 * e, next_start + sliver)
            };
            let (l2, h2) = (elo - params.duration_s, ehi - params.duration_s);
            let (nl, nh) = (lo.max(l2), hi.min(h2));
            if nl <= nh {
                lo = nl;
                hi = nh;
            } else {
                // Inconsistent (stamp jitter, a wrong duration): the onset alone.
            }
        }
        out.push(FlashEvent { onset_lo_s: lo.min(hi), onset_hi_s: hi.max(lo), frames: end - start + 1 });
    }
    out
}

/// Offsets from flashes (see the [module docs](self)): `frames[c]` are camera `c`'s frames in stamp
/// order. Each flash of a camera is matched to the reference camera's nearest within `match-s`; a
/// camera with no matched flash is an error.
pub fn estimate_offsets_flash(
    frames: &[Vec<FlashFrame>],
    rate_hz: f64,
    params: &FlashParams,
) -> Result<Vec<CameraOffset>, EstimateError> {
    check_rate(rate_hz)?;
    if frames.len() < 2 {
        return Err(EstimateError::TooFewCameras(frames.len()));
    }
    let events: Vec<Vec<FlashEvent>> = frames.iter().map(|f| flash_events(f, rate_hz, params)).collect();
    let Some(reference) = events.first() else { return Err(EstimateError::TooFewCameras(0)) };
    if reference.is_empty() {
        return Err(EstimateError::Unreachable { camera: 0, why: "the reference camera saw no whole flash".into() });
    }
    let mut out = Vec::with_capacity(frames.len());
    for (camera, evs) in events.iter().enumerate() {
        if camera == 0 {
            out.push(CameraOffset { offset_s: 0.0, offset_frames: 0.0, support: reference.len(), spread_s: 0.0 });
            continue;
        }
        let (mut lo, mut hi) = (f64::NEG_INFINITY, f64::INFINITY);
        let mut mids = Vec::new();
        for ev in evs {
            let Some(r) = reference
                .iter()
                .min_by(|x, y| (x.onset_s() - ev.onset_s()).abs().total_cmp(&(y.onset_s() - ev.onset_s()).abs()))
            else {
                continue;
            };
            if (r.onset_s() - ev.onset_s()).abs() > params.match_s {
                continue;
            }
            lo = lo.max(ev.onset_lo_s - r.onset_hi_s);
            hi = hi.min(ev.onset_hi_s - r.onset_lo_s);
            mids.push(ev.onset_s() - r.onset_s());
        }
        if mids.is_empty() {
            return Err(EstimateError::Unreachable {
                camera,
                why: format!("no flash matched one of the reference camera's within {} s", params.match_s),
            });
        }
        let (d, half) = if lo <= hi {
            (0.5 * (lo + hi), 0.5 * (hi - lo))
        } else {
            let m = mids.iter().sum::<f64>() / mids.len() as f64;
            let s = (mids.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / mids.len() as f64).sqrt();
            (m, s)
        };
        out.push(CameraOffset { offset_s: d, offset_frames: d * rate_hz, support: mids.len(), spread_s: half });
    }
    Ok(out)
}

/// Offsets from cross-correlated image speeds (the fallback for uncalibrated cameras; see the
/// [module docs](self)): the lag of camera `c`'s frame counter behind the reference's, turned into
/// a stamp offset with the stamps of the two cameras' first frames (smoothed).
pub fn estimate_offsets_speed(
    frames: &[Vec<CameraFrame2D>],
    rate_hz: f64,
    gate_px: f64,
    max_lag_frames: usize,
) -> Result<Vec<CameraOffset>, EstimateError> {
    check_rate(rate_hz)?;
    let signals: Vec<Vec<f64>> = frames.iter().map(|f| speed_signal(f, gate_px)).collect();
    let est = estimate_offsets(&signals, rate_hz, max_lag_frames)?;
    let first: Vec<f64> = frames.iter().map(|f| smoothed_times(f).first().copied().unwrap_or(0.0)).collect();
    let r0 = first.first().copied().unwrap_or(0.0);
    Ok(est
        .iter()
        .zip(&first)
        .map(|(e, s0)| {
            // True exposure of c's first frame is offset_s after the reference's: d_c = (s_c0 - s_r0) - offset.
            let d = (s0 - r0) - e.offset_s;
            CameraOffset {
                offset_s: d,
                offset_frames: d * rate_hz,
                support: 1,
                spread_s: (1.0 - e.correlation).max(0.0) / rate_hz,
            }
        })
        .collect())
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use nalgebra::Point3;
    use rand::{Rng, SeedableRng};
    use rand_distr::StandardNormal;
    use rand_pcg::Pcg64Mcg;

    use super::*;
    use crate::reconstruct::test_stage::ring_cameras;

    /// 30 markers on smooth, independent 3D paths in the volume (Lissajous-like, up to ~1.5 m/s).
    fn marker(i: usize, t: f64) -> Point3<f64> {
        let f = i as f64;
        let (w1, w2, w3) = (1.1 + 0.13 * f, 1.7 + 0.07 * f, 2.3 + 0.05 * f);
        Point3::new(0.8 * (w1 * t + f).sin(), 0.8 * (w2 * t + 0.5 * f).cos(), 1.0 + 0.5 * (w3 * t + 0.3 * f).sin())
    }

    /// Frames of free-running cameras exposed at `start_c + k / rate` and stamped `latency_c` late,
    /// with `noise_px` Gaussian centroid noise (radial RMS) and 20 us stamp jitter.
    fn frames_for(
        cams: &[CameraModel],
        start: &[f64],
        latency: &[f64],
        rate: f64,
        n: u64,
        noise_px: f64,
    ) -> Vec<Vec<CameraFrame2D>> {
        let mut rng = Pcg64Mcg::seed_from_u64(11);
        cams.iter()
            .enumerate()
            .map(|(c, cam)| {
                (0..n)
                    .map(|k| {
                        let t = start[c] + k as f64 / rate;
                        let s = noise_px / 2f64.sqrt();
                        let points = (0..30)
                            .filter_map(|i| cam.project(&marker(i, t)))
                            .map(|p| {
                                let (nx, ny): (f64, f64) = (rng.sample(StandardNormal), rng.sample(StandardNormal));
                                Point2::new(p.x + s * nx, p.y + s * ny)
                            })
                            .collect();
                        let jitter: f64 = rng.sample::<f64, _>(StandardNormal) * 20e-6;
                        CameraFrame2D { seq: k, time_s: t + latency[c] + jitter, points }
                    })
                    .collect()
            })
            .collect()
    }

    /// Six cameras, exposure starts spread over a frame, stamp latencies up to a frame (the truth
    /// offsets are the latencies minus camera 0's): recovered to 0.1 ms (0.012 frame at 120 Hz; the
    /// golden section stops at 20 us and 0.3 px noise over 2 s of 30 markers moves the minimum by
    /// well under that: measured in the printout).
    #[test]
    fn epipolar_recovers_synthetic_offsets() {
        let cams = ring_cameras(6);
        let rate = 120.0;
        let start = [0.0, 0.0021, 0.0063, 0.0011, 0.0077, 0.0040];
        let latency = [0.0015, 0.0081, 0.0002, 0.0050, 0.0033, 0.0071];
        let frames = frames_for(&cams, &start, &latency, rate, 240, 0.3);
        let est = estimate_offsets_epipolar(&cams, &frames, rate, &EpipolarSyncParams::default()).unwrap();
        let mut worst = 0.0f64;
        for (c, o) in est.offsets.iter().enumerate() {
            let truth = latency[c] - latency[0];
            println!(
                "cam{c}: truth {:+.3} ms, estimated {:+.3} ms ({} pairs, spread {:.3} ms)",
                truth * 1e3,
                o.offset_s * 1e3,
                o.support,
                o.spread_s * 1e3
            );
            worst = worst.max((o.offset_s - truth).abs());
        }
        println!("worst {:.1} us; pairs used {}", worst * 1e6, est.pairs.iter().filter(|p| p.used).count());
        assert!(worst < 1e-4, "{worst}");
        assert!((est.offsets[0].offset_s).abs() < 1e-15);
    }

    /// Bad input: wrong counts, a bad rate, cameras that saw nothing.
    #[test]
    fn epipolar_rejects_bad_input() {
        let cams = ring_cameras(3);
        let p = EpipolarSyncParams::default();
        assert!(matches!(
            estimate_offsets_epipolar(&cams, &[vec![]], 120.0, &p),
            Err(EstimateError::CameraCount { .. })
        ));
        let empty = vec![Vec::new(); 3];
        assert!(matches!(estimate_offsets_epipolar(&cams, &empty, f64::NAN, &p), Err(EstimateError::BadRate(_))));
        assert!(matches!(estimate_offsets_epipolar(&cams, &empty, 120.0, &p), Err(EstimateError::Unreachable { .. })));
        let bad = EpipolarSyncParams { frame_stride: 0, ..p };
        assert!(matches!(estimate_offsets_epipolar(&cams, &empty, 120.0, &bad), Err(EstimateError::BadParams(_))));
        // NaN points are skipped, not a panic.
        let mut frames = frames_for(&cams, &[0.0; 3], &[0.0, 0.002, 0.004], 120.0, 120, 0.0);
        frames[1][5].points.push(Point2::new(f64::NAN, 3.0));
        let est = estimate_offsets_epipolar(&cams, &frames, 120.0, &p).unwrap();
        assert!((est.offsets[2].offset_s - 0.004).abs() < 1e-4, "{:?}", est.offsets);
    }

    /// The sim's flash model in closed form: a flash of `dur` from `onset` lights each exposure
    /// `[t - e/2, t + e/2]` for its overlap; area = 20 000 px x overlap / e.
    fn flash_frames(start: f64, latency: f64, rate: f64, n: u64, onsets: &[f64], dur: f64, e: f64) -> Vec<FlashFrame> {
        (0..n)
            .map(|k| {
                let t = start + k as f64 / rate;
                let lit: f64 =
                    onsets.iter().map(|&on| ((t + 0.5 * e).min(on + dur) - (t - 0.5 * e).max(on)).max(0.0)).sum();
                let area = if lit > 0.0 { (20_000.0 * lit / e).round().max(1.0) } else { 30.0 };
                FlashFrame { seq: k, time_s: t + latency, largest_area_px: area }
            })
            .collect()
    }

    /// Exposure = the whole period (a webcam): every onset falls in an exposure: offsets exact to the
    /// area rounding (1/20000 of an exposure, 0.4 us). Exposure 1 ms at 120 Hz: the onset is known
    /// within the dark gap; two flashes at different phases narrow it; the truth is inside the
    /// reported interval and the error under half a frame.
    #[test]
    fn flash_offsets() {
        let rate = 120.0;
        let starts = [0.0, 0.0031, 0.0057];
        let lat = [0.0, 0.0044, 0.0012];
        for (e, onsets, tol) in [(1.0 / rate, vec![0.5013], 2e-6), (1e-3, vec![0.5013, 1.2071, 1.9007], 0.5 / rate)] {
            let p = FlashParams { exposure_s: e, duration_s: 0.05, ..Default::default() };
            let frames: Vec<Vec<FlashFrame>> =
                (0..3).map(|c| flash_frames(starts[c], lat[c], rate, 300, &onsets, 0.05, e)).collect();
            let est = estimate_offsets_flash(&frames, rate, &p).unwrap();
            for (c, o) in est.iter().enumerate() {
                let truth = lat[c] - lat[0];
                println!(
                    "exposure {:.2} ms cam{c}: truth {:+.4} ms, estimated {:+.4} ms +- {:.4} ms",
                    e * 1e3,
                    truth * 1e3,
                    o.offset_s * 1e3,
                    o.spread_s * 1e3
                );
                assert!((o.offset_s - truth).abs() <= tol, "{c}: {o:?} vs {truth}");
                assert!((o.offset_s - truth).abs() <= o.spread_s + 2e-6, "truth inside the interval");
                assert_eq!(o.support, onsets.len());
            }
        }
        // No flash: an error naming the camera.
        let dark = vec![flash_frames(0.0, 0.0, rate, 100, &[], 0.05, 1e-3); 2];
        assert!(matches!(
            estimate_offsets_flash(&dark, rate, &FlashParams::default()),
            Err(EstimateError::Unreachable { camera: 0, .. })
        ));
    }
}
