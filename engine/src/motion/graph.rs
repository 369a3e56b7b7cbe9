//! Motion graphs (Kovar, Gleicher and Pighin 2002): build one from clips of one skeleton, prune it to
//! its largest strongly connected component, and walk it along a path on the floor.
//!
//! # Transitions
//!
//! A transition from frame `i` of clip A to frame `j` of clip B blends A's frames `i .. i + k` into
//! B's frames `j - k + 1 ..= j` (see [`super::blend`]) and continues with B's frame `j + 1`. Candidates
//! are the local minima (no smaller value among the 8 neighbours) of the point-cloud distance
//! `D(i, j)` ([`super::metric`]) below `threshold^2` (the threshold is an RMS point distance in the
//! clips' length unit). Within one clip, pairs whose windows start less than `min_jump` frames apart
//! are near the trivial diagonal (`D = 0` where the two windows coincide) and are never transitions
//! (they still count as neighbours).
//!
//! # Building fast without the full matrix
//!
//! 72,000 frames would make a 5.2e9-cell matrix. [`find_transitions`] instead works per ordered clip
//! pair, coarse to fine:
//!
//! 1. **Coarse grid**: every `s`-th frame (`s` = [`GraphOptions::coarse_step`]) with a window of
//!    `(k - 1) / s + 1` subsampled frames spanning the same time; an approximation `D~` of `D`.
//! 2. **Lower-bound pruning**: an alignment-invariant per-frame feature (the first principal
//!    components of the weighted joint heights, which no floor transform changes, and the RMS radius
//!    of the frame's cloud about its own floor centroid) gives `LB <= D~` exactly: the common window
//!    transform is never better than aligning each frame alone, heights are untouched by it, the
//!    projection on orthonormal components can only shorten a vector, and two centred 2D clouds can
//!    at best be as close as their radii differ. `LB` slides along the grid's diagonals at a few
//!    flops a cell; only cells with `LB < (margin * threshold)^2` get `D~`.
//! 3. **Refinement**: every coarse cell with `D~ < (margin * threshold)^2` (outside the trivial band)
//!    marks its tile (the full-resolution cells within half a step of it). Runs of marked tiles along a
//!    coarse diagonal are refined as a strip of full-resolution diagonals: the same lower bound, now
//!    per full frame, slides along each diagonal, and the exact `D` (sliding sums of the cross terms)
//!    is computed on the stretches where the bound is below `threshold^2`; elsewhere `D >= LB >=
//!    threshold^2`, which is all a minimum test needs.
//! 4. **Exact minima**: a cell below the threshold is kept when none of its 8 neighbours is smaller,
//!    neighbours outside the strip being computed exactly. Every transition reported is therefore an
//!    exact local minimum of the full matrix below the threshold; what can be missed is a minimum in
//!    a tile whose coarse value was above the coarse threshold, which the margin (default 2) guards
//!    against. [`brute_force_transitions`] computes the full matrix; the tests assert both sets are
//!    equal on reference clips and their variants.
//!
//! Clip pairs can be split between two threads ([`GraphOptions::threads`]).
//!
//! # The graph
//!
//! Nodes are clip frames where a transition leaves (`(A, i)`) or arrives (`(B, j + 1)`), plus each
//! clip's first and one-past-last frame. Clip edges join consecutive nodes of a clip; transition
//! edges join `(A, i)` to `(B, j + 1)` and carry the floor transform that aligns B onto A. The graph
//! is pruned to its largest strongly connected component (Tarjan's algorithm, iterative), so every
//! walk can go on for ever.
//!
//! # Walking a path
//!
//! [`walk`]: the user path is a polyline on the floor (x, z in the clips' unit). The body's floor
//! position is the pelvis ([`super::blend::pelvis`]); at arc length `s` travelled by it, its target is
//! the path's point at arc length `s` (Kovar et al.). A branch-and-bound search over walks of the
//! graph to a horizon of `H` frames minimises the mean squared distance to the targets plus
//! `progress_weight * (path length - s at the horizon)` (so that standing still, whose distance is 0,
//! does not win); partial walks whose cost plus an optimistic bound on the rest (the remaining
//! frames at the clips' fastest pelvis speed) is already worse than the best complete walk are cut.
//! The first `H / 2` frames of the best walk are kept and the search runs again from there, until the
//! path's end is reached. The output concatenates the clip pieces, each moved on the floor by its
//! accumulated transform, with the transitions blended as in [`super::blend`].

use std::collections::{HashMap, HashSet};

use nalgebra::DMatrix;

use super::blend::{
    blend_rows, check_movable, make_rotations_continuous, move_row_on_floor, pelvis, same_skeleton, smooth_weight,
    trunk_chain, BlendError,
};
use super::metric::{normalised_weights, ClipCloud, FloorTransform, MetricError, Prepared};
use crate::formats::bvh::Bvh;

/// What went wrong building or walking a graph.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GraphError {
    /// Bad options, clips or paths.
    #[error("{0}")]
    BadInput(String),
    /// Blending failed.
    #[error(transparent)]
    Blend(#[from] BlendError),
    /// The metric failed.
    #[error(transparent)]
    Metric(#[from] MetricError),
}

/// Options of the graph build.
#[derive(Debug, Clone, PartialEq)]
pub struct GraphOptions {
    /// Window (and blend) length `k`, frames.
    pub window: usize,
    /// Largest RMS point distance of a transition, in the clips' length unit.
    pub threshold: f64,
    /// Coarse grid step `s` (frames); 0 = `max(1, k / 5)`.
    pub coarse_step: usize,
    /// Coarse threshold = `margin * threshold` (>= 1).
    pub margin: f64,
    /// Same-clip transitions need windows starting at least this many frames apart; 0 = `k`.
    pub min_jump: usize,
    /// Per-point weights of the metric (empty = uniform).
    pub point_weights: Vec<f64>,
    /// Threads for the transition search: 1, or 2 (clip pairs split between two threads).
    pub threads: usize,
}

impl GraphOptions {
    /// Window `k`, threshold (RMS, clip units), automatic coarse step, margin 2, `min_jump = k`, one thread.
    pub fn new(window: usize, threshold: f64) -> GraphOptions {
        GraphOptions {
            window,
            threshold,
            coarse_step: 0,
            margin: 2.0,
            min_jump: 0,
            point_weights: Vec::new(),
            threads: 1,
        }
    }

    fn step(&self) -> usize {
        if self.coarse_step == 0 {
            (self.window / 5).max(1)
        } else {
            self.coarse_step
        }
    }

    fn jump(&self) -> usize {
        if self.min_jump == 0 {
            self.window
        } else {
            self.min_jump
        }
    }

    fn check(&self) -> Result<(), GraphError> {
        if self.window < 2 {
            return Err(GraphError::BadInput(format!("the window must be at least 2 frames (got {})", self.window)));
        }
        if !(self.threshold.is_finite() && self.threshold > 0.0) {
            return Err(GraphError::BadInput(format!("the threshold must be positive (got {})", self.threshold)));
        }
        if !(self.margin.is_finite() && self.margin >= 1.0) {
            return Err(GraphError::BadInput(format!("the coarse margin must be at least 1 (got {})", self.margin)));
        }
        Ok(())
    }
}

/// One transition: leave clip `from_clip` at frame `from_frame` (`i`), blend `k` frames, continue in
/// `to_clip` after frame `to_frame` (`j`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Transition {
    /// Clip A.
    pub from_clip: usize,
    /// `i`: A's window starts here.
    pub from_frame: usize,
    /// Clip B.
    pub to_clip: usize,
    /// `j`: B's window ends here.
    pub to_frame: usize,
    /// RMS point distance after alignment.
    pub cost: f64,
    /// Moves B's coordinates onto A's.
    pub transform: FloorTransform,
}

/// Counts of a build.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BuildStats {
    /// Frames over all clips.
    pub frames: usize,
    /// Cells of the full matrix (`frames^2`), which the build does not compute.
    pub full_cells: u64,
    /// Coarse cells whose lower bound was computed.
    pub coarse_cells: u64,
    /// Coarse cells that passed the lower bound and got the coarse distance.
    pub coarse_exact: u64,
    /// Coarse minima (seeds).
    pub seeds: u64,
    /// Full-resolution cells whose lower bound was computed in refinement.
    pub fine_bounds: u64,
    /// Full-resolution cells whose exact distance was computed.
    pub fine_cells: u64,
    /// Transitions found (exact local minima below the threshold).
    pub transitions: usize,
    /// Nodes and edges before pruning.
    pub nodes_before: usize,
    /// Edges before pruning.
    pub edges_before: usize,
    /// Nodes kept (the largest strongly connected component).
    pub nodes: usize,
    /// Edges kept.
    pub edges: usize,
    /// Transition edges kept.
    pub transition_edges: usize,
}

/// A clip of the graph.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GraphClip {
    /// Where it was read from (as given to the build).
    pub path: String,
    /// Its frames.
    pub frames: usize,
    /// Seconds per frame.
    pub frame_time_s: f64,
}

/// A node: the point just before `frame` of `clip` is played.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct GraphNode {
    /// Clip index.
    pub clip: usize,
    /// Frame.
    pub frame: usize,
}

/// What an edge plays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EdgeKind {
    /// Frames `from_frame .. to_frame` of one clip.
    Clip,
    /// A blended transition of `window` frames.
    Transition,
}

/// An edge.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GraphEdge {
    /// Source node index.
    pub from: usize,
    /// Target node index.
    pub to: usize,
    /// Clip piece or transition.
    pub kind: EdgeKind,
    /// Source clip.
    pub from_clip: usize,
    /// Source frame (a clip piece starts here; a transition's window `i`).
    pub from_frame: usize,
    /// Target clip.
    pub to_clip: usize,
    /// Target frame (a clip piece ends before it; a transition continues here, `j + 1`).
    pub to_frame: usize,
    /// Frames it plays.
    pub frames: usize,
    /// Transition cost (RMS point distance); 0 for clip pieces.
    pub cost: f64,
    /// For transitions, the transform moving the target clip onto the source clip; identity otherwise.
    pub transform: FloorTransform,
}

/// A motion graph, as written to `GRAPH.json`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MotionGraph {
    /// `"mocapd-motion-graph-1"`.
    pub format: String,
    /// Window (blend) length, frames.
    pub window: usize,
    /// Threshold (RMS point distance, clip length unit).
    pub threshold: f64,
    /// Seconds per frame (all clips share it).
    pub frame_time_s: f64,
    /// The clips.
    pub clips: Vec<GraphClip>,
    /// Nodes of the largest strongly connected component.
    pub nodes: Vec<GraphNode>,
    /// Its edges.
    pub edges: Vec<GraphEdge>,
    /// Build counts.
    pub stats: BuildStats,
}

/// The format tag of [`MotionGraph`].
pub const GRAPH_FORMAT: &str = "mocapd-motion-graph-1";

/// Progress of a long computation: what, how far (`done` of `total`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress<'a> {
    /// Stage name.
    pub stage: &'a str,
    /// Units done.
    pub done: usize,
    /// Units in all.
    pub total: usize,
}

/// Number of principal height components in the lower bound.
const LB_COMPONENTS: usize = 4;

/// Per-frame alignment-invariant features (see the module docs): `g[f * (C + 1) ..]`.
struct Features {
    dims: usize,
    g: Vec<f64>,
}

/// The principal directions of the weighted heights over all clips (orthonormal, `C` of them).
fn height_basis(clouds: &[ClipCloud], w: &[f64]) -> Vec<Vec<f64>> {
    let n = w.len();
    let mut mean = vec![0.0; n];
    let mut count = 0.0f64;
    for c in clouds {
        for f in 0..c.frames {
            for (p, q) in c.frame(f).iter().enumerate() {
                mean[p] += w[p].sqrt() * q[1];
            }
            count += 1.0;
        }
    }
    mean.iter_mut().for_each(|m| *m /= count.max(1.0));
    let mut cov = DMatrix::<f64>::zeros(n, n);
    let mut v = vec![0.0; n];
    for c in clouds {
        // Every 4th frame is plenty for the directions (they only need to be orthonormal to be valid).
        for f in (0..c.frames).step_by(4) {
            for (p, q) in c.frame(f).iter().enumerate() {
                v[p] = w[p].sqrt() * q[1] - mean[p];
            }
            for a in 0..n {
                for b in 0..n {
                    cov[(a, b)] += v[a] * v[b];
                }
            }
        }
    }
    let eig = cov.symmetric_eigen();
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    order.iter().take(LB_COMPONENTS.min(n)).map(|&m| eig.eigenvectors.column(m).iter().copied().collect()).collect()
}

impl Features {
    fn new(cloud: &ClipCloud, w: &[f64], basis: &[Vec<f64>]) -> Features {
        let dims = basis.len() + 1;
        let mut g = Vec::with_capacity(cloud.frames * dims);
        for f in 0..cloud.frames {
            let pts = cloud.frame(f);
            for e in basis {
                g.push(pts.iter().zip(e).zip(w).map(|((q, e), wp)| wp.sqrt() * q[1] * e).sum());
            }
            let (mx, mz) = pts.iter().zip(w).fold((0.0, 0.0), |(a, b), (q, wp)| (a + wp * q[0], b + wp * q[2]));
            let r2: f64 = pts.iter().zip(w).map(|(q, wp)| wp * ((q[0] - mx).powi(2) + (q[2] - mz).powi(2))).sum();
            g.push(r2.max(0.0).sqrt());
        }
        Features { dims, g }
    }

    #[inline]
    fn dist(&self, fa: usize, b: &Features, fb: usize) -> f64 {
        let (x, y) = (&self.g[fa * self.dims..(fa + 1) * self.dims], &b.g[fb * b.dims..(fb + 1) * b.dims]);
        x.iter().zip(y).map(|(u, v)| (u - v) * (u - v)).sum()
    }
}

/// A clip subsampled every `s` frames.
fn subsample(c: &ClipCloud, s: usize) -> ClipCloud {
    let frames: Vec<usize> = (0..c.frames).step_by(s).collect();
    let mut xyz = Vec::with_capacity(frames.len() * c.points_per_frame);
    for &f in &frames {
        xyz.extend_from_slice(c.frame(f));
    }
    ClipCloud { points_per_frame: c.points_per_frame, frames: frames.len(), xyz }
}

/// Whether `(i, j)` within one clip is near the trivial diagonal.
fn near_trivial(same: bool, i: usize, j: usize, k: usize, jump: usize) -> bool {
    same && ((j + 1 - k) as i64 - i as i64).unsigned_abs() < jump as u64
}

/// Full-resolution distances of one clip pair, memoised.
struct Fine<'a> {
    a: &'a Prepared,
    b: &'a Prepared,
    k: usize,
    memo: HashMap<(usize, usize), f64>,
}

impl Fine<'_> {
    fn get(&mut self, i: usize, j: usize) -> f64 {
        if let Some(d) = self.memo.get(&(i, j)) {
            return *d;
        }
        let d = self.a.cell(i, self.b, j, self.k);
        self.memo.insert((i, j), d);
        d
    }
}

/// Local minima of a dense grid (row-major, `rows x cols`, cell `(r, c)` at `r * cols + c`) below
/// `limit`, skipping cells for which `skip(r, c)`: no neighbour strictly smaller. Non-finite cells
/// (pruned) are never minima and never smaller.
fn grid_minima(
    d: &[f64],
    rows: usize,
    cols: usize,
    limit: f64,
    skip: impl Fn(usize, usize) -> bool,
) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            let v = d[r * cols + c];
            if v.is_nan() || v >= limit || skip(r, c) {
                continue;
            }
            let mut min = true;
            'n: for dr in -1i64..=1 {
                for dc in -1i64..=1 {
                    let (nr, nc) = (r as i64 + dr, c as i64 + dc);
                    if (dr, dc) == (0, 0) || nr < 0 || nc < 0 || nr as usize >= rows || nc as usize >= cols {
                        continue;
                    }
                    if d[nr as usize * cols + nc as usize] < v {
                        min = false;
                        break 'n;
                    }
                }
            }
            if min {
                out.push((r, c));
            }
        }
    }
    out
}

fn prepare(clips: &[&ClipCloud], opts: &GraphOptions) -> Result<Vec<f64>, GraphError> {
    opts.check()?;
    let n = clips.first().map_or(0, |c| c.points_per_frame);
    if n == 0 {
        return Err(GraphError::BadInput("no clips, or clips without joints".into()));
    }
    if let Some(c) = clips.iter().find(|c| c.points_per_frame != n) {
        return Err(GraphError::BadInput(format!(
            "clips with {n} and {} points per frame: a graph needs clips of one skeleton",
            c.points_per_frame
        )));
    }
    Ok(normalised_weights(&opts.point_weights, n)?)
}

/// All transitions of `clouds` (one skeleton), fast (see the module docs). `progress` is called
/// after each clip pair.
///
/// # Errors
///
/// Bad options, clips of different skeletons.
pub fn find_transitions(
    clouds: &[ClipCloud],
    opts: &GraphOptions,
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<(Vec<Transition>, BuildStats), GraphError> {
    let refs: Vec<&ClipCloud> = clouds.iter().collect();
    let w = prepare(&refs, opts)?;
    let (k, s, jump) = (opts.window, opts.step(), opts.jump());
    let kc = (k - 1) / s + 1;
    let limit = opts.threshold * opts.threshold;
    let coarse_limit = limit * opts.margin * opts.margin;
    let mut stats = BuildStats { frames: clouds.iter().map(|c| c.frames).sum(), ..BuildStats::default() };
    stats.full_cells = (stats.frames as u64).pow(2);
    let fine: Vec<Prepared> = clouds.iter().map(|c| Prepared::new(c, &w)).collect();
    let coarse_clouds: Vec<ClipCloud> = clouds.iter().map(|c| subsample(c, s)).collect();
    let coarse: Vec<Prepared> = coarse_clouds.iter().map(|c| Prepared::new(c, &w)).collect();
    let basis = height_basis(clouds, &w);
    let feats: Vec<Features> = coarse_clouds.iter().map(|c| Features::new(c, &w, &basis)).collect();
    let ffeats: Vec<Features> = clouds.iter().map(|c| Features::new(c, &w, &basis)).collect();
    let run_pair = |a: usize, b: usize, stats: &mut BuildStats, out: &mut Vec<Transition>| -> Result<(), GraphError> {
        let (na, nb) = (coarse[a].frames(), coarse[b].frames());
        let same = a == b;
        if clouds[a].frames < k || clouds[b].frames < k {
            return Ok(());
        }
        // Coarse grid: rows I in 0 ..= na - kc, columns J in kc - 1 .. nb.
        let (rows, cols) = ((na + 1).saturating_sub(kc), (nb + 1).saturating_sub(kc));
        let mut d = vec![f64::INFINITY; rows * cols];
        let (fa, fb) = (&feats[a], &feats[b]);
        for off in -(rows as i64 - 1)..cols as i64 {
            // Cells (r, c) with c - r = off: A's coarse window starts at r, B's at c (ends c + kc - 1).
            let r0 = if off < 0 { (-off) as usize } else { 0 };
            let mut lb = 0.0;
            let mut r = r0;
            let mut first = true;
            while r < rows && ((r as i64 + off) as usize) < cols {
                let c = (r as i64 + off) as usize;
                if first || (r - r0) % 64 == 0 {
                    lb = (0..kc).map(|t| fa.dist(r + t, fb, c + t)).sum();
                    first = false;
                } else {
                    lb += fa.dist(r + kc - 1, fb, c + kc - 1) - fa.dist(r - 1, fb, c - 1);
                }
                stats.coarse_cells += 1;
                if lb / (kc as f64) < coarse_limit {
                    stats.coarse_exact += 1;
                    d[r * cols + c] = coarse[a].cell(r, &coarse[b], c + kc - 1, kc);
                }
                r += 1;
            }
        }
        // Coarse cell (r, c) ~ full cell (i = r s, B's window start jb = c s): its tile is the
        // full cells within half a step of that. Every coarse cell below the coarse threshold
        // (outside the trivial band) has its tile refined; tiles along one coarse diagonal form
        // runs, each computed as a strip of full diagonals by sliding sums.
        let (fna, fnb) = (clouds[a].frames, clouds[b].frames);
        let (irows, jcols) = (fna - k + 1, fnb - k + 1);
        let half = s / 2;
        let marked = |r: usize, c: usize| {
            let v = d[r * cols + c];
            v < coarse_limit && !(same && ((c * s) as i64 - (r * s) as i64).unsigned_abs() as usize + s < jump)
        };
        let mut f = Fine { a: &fine[a], b: &fine[b], k, memo: HashMap::new() };
        let mut found: HashSet<(usize, usize)> = HashSet::new();
        for oc in -(rows as i64 - 1)..cols as i64 {
            let r_lo = if oc < 0 { (-oc) as usize } else { 0 };
            let mut r = r_lo;
            while r < rows && ((r as i64 + oc) as usize) < cols {
                if !marked(r, (r as i64 + oc) as usize) {
                    r += 1;
                    continue;
                }
                let r0 = r;
                while r < rows && ((r as i64 + oc) as usize) < cols && marked(r, (r as i64 + oc) as usize) {
                    r += 1;
                }
                let r1 = r; // run r0 .. r1
                stats.seeds += (r1 - r0) as u64;
                let last = r1 == rows || (r1 as i64 + oc) as usize >= cols;
                let i0 = (r0 * s).saturating_sub(half);
                let i1 = if last { irows } else { (r1 * s + s - half).min(irows) };
                let e = if last || r0 == 0 || oc + r0 as i64 == 0 { s as i64 } else { 0 };
                let (dd0, dd1) = (oc * s as i64 - s as i64 + 1 - e, oc * s as i64 + s as i64 - 1 + e);
                let width = (dd1 - dd0 + 1) as usize;
                let len = i1.saturating_sub(i0);
                let mut strip = vec![f64::INFINITY; width * len];
                for dd in dd0..=dd1 {
                    // i with 0 <= i + dd < jcols.
                    let lo = (i0 as i64).max(-dd).max(0);
                    let hi = (i1 as i64).min(jcols as i64 - dd);
                    if lo >= hi {
                        continue;
                    }
                    // The exact distance only where the full-resolution lower bound is below
                    // the threshold: elsewhere D >= LB >= threshold^2, which is all a minimum
                    // test needs to know (the cell stays infinite).
                    let (lo, hi) = (lo as usize, hi as usize);
                    let (ga, gb) = (&ffeats[a], &ffeats[b]);
                    let row = (dd - dd0) as usize * len;
                    let mut lb = 0.0;
                    let mut run: Option<usize> = None;
                    for i in lo..=hi {
                        let pass = if i < hi {
                            let jb = (i as i64 + dd) as usize;
                            if i == lo || (i - lo) % 64 == 0 {
                                lb = (0..k).map(|t| ga.dist(i + t, gb, jb + t)).sum();
                            } else {
                                lb += ga.dist(i + k - 1, gb, jb + k - 1) - ga.dist(i - 1, gb, jb - 1);
                            }
                            stats.fine_bounds += 1;
                            lb / (k as f64) < limit
                        } else {
                            false
                        };
                        match (pass, run) {
                            (true, None) => run = Some(i),
                            (false, Some(start)) => {
                                let vals = fine[a].diagonal(start..i, &fine[b], dd, k);
                                stats.fine_cells += vals.len() as u64;
                                for (n, v) in vals.into_iter().enumerate() {
                                    strip[row + (start - i0) + n] = v;
                                }
                                run = None;
                            }
                            _ => {}
                        }
                    }
                }
                // Exact local minima among the strip's cells; neighbours outside it computed.
                for w in 0..width {
                    let dd = dd0 + w as i64;
                    if same && dd.unsigned_abs() < jump as u64 {
                        continue;
                    }
                    for n in 0..len {
                        let v = strip[w * len + n];
                        if v.is_nan() || v >= limit {
                            continue;
                        }
                        let i = i0 + n;
                        let jb = (i as i64 + dd) as usize;
                        let mut min = true;
                        'nb: for di in -1i64..=1 {
                            for dj in -1i64..=1 {
                                if (di, dj) == (0, 0) {
                                    continue;
                                }
                                let (ni, njb) = (i as i64 + di, jb as i64 + dj);
                                if ni < 0 || njb < 0 || ni as usize >= irows || njb as usize >= jcols {
                                    continue;
                                }
                                let (nn, nw) = (ni - i0 as i64, dd + dj - di - dd0);
                                let inside = nn >= 0 && (nn as usize) < len && nw >= 0 && (nw as usize) < width;
                                let nv = if inside {
                                    strip[nw as usize * len + nn as usize]
                                } else {
                                    f.get(ni as usize, njb as usize + k - 1)
                                };
                                if nv < v {
                                    min = false;
                                    break 'nb;
                                }
                            }
                        }
                        if min {
                            found.insert((i, jb + k - 1));
                        }
                    }
                }
            }
        }
        stats.fine_cells += f.memo.len() as u64;
        let mut found: Vec<(usize, usize)> = found.into_iter().collect();
        found.sort_unstable();
        for (i, j) in found {
            out.push(exact_transition(&clouds[a], a, i, &clouds[b], b, j, k, &opts.point_weights)?);
        }
        Ok(())
    };
    let pairs: Vec<(usize, usize)> = (0..clouds.len()).flat_map(|a| (0..clouds.len()).map(move |b| (a, b))).collect();
    let total = pairs.len();
    let mut out = Vec::new();
    if opts.threads <= 1 || total < 2 {
        for (n, &(a, b)) in pairs.iter().enumerate() {
            run_pair(a, b, &mut stats, &mut out)?;
            progress(Progress { stage: "transitions", done: n + 1, total });
        }
    } else {
        // Two threads: the odd pairs on a second thread, the even ones (and the progress) here.
        let (other, other_stats) = std::thread::scope(|scope| -> Result<(Vec<Transition>, BuildStats), GraphError> {
            let worker = scope.spawn(|| -> Result<(Vec<Transition>, BuildStats), GraphError> {
                let (mut o, mut st) = (Vec::new(), BuildStats::default());
                for &(a, b) in pairs.iter().skip(1).step_by(2) {
                    run_pair(a, b, &mut st, &mut o)?;
                }
                Ok((o, st))
            });
            for (n, &(a, b)) in pairs.iter().step_by(2).enumerate() {
                run_pair(a, b, &mut stats, &mut out)?;
                progress(Progress { stage: "transitions", done: (2 * n + 1).min(total), total });
            }
            worker.join().map_err(|_| GraphError::BadInput("the second build thread failed".into()))?
        })?;
        out.extend(other);
        stats.coarse_cells += other_stats.coarse_cells;
        stats.coarse_exact += other_stats.coarse_exact;
        stats.seeds += other_stats.seeds;
        stats.fine_bounds += other_stats.fine_bounds;
        stats.fine_cells += other_stats.fine_cells;
        progress(Progress { stage: "transitions", done: total, total });
    }
    out.sort_by_key(|t| (t.from_clip, t.to_clip, t.from_frame, t.to_frame));
    stats.transitions = out.len();
    Ok((out, stats))
}

#[allow(clippy::too_many_arguments)]
fn exact_transition(
    ca: &ClipCloud,
    a: usize,
    i: usize,
    cb: &ClipCloud,
    b: usize,
    j: usize,
    k: usize,
    w: &[f64],
) -> Result<Transition, GraphError> {
    let weights = super::metric::CloudWeights { point: w.to_vec(), window: Vec::new() };
    let al = super::metric::window_distance(ca, i, cb, j, k, &weights)?;
    Ok(Transition { from_clip: a, from_frame: i, to_clip: b, to_frame: j, cost: al.rms(), transform: al.transform })
}

/// The same transitions by the full matrix of every clip pair (for small sets: tests, recall).
///
/// # Errors
///
/// As [`find_transitions`].
pub fn brute_force_transitions(clouds: &[ClipCloud], opts: &GraphOptions) -> Result<Vec<Transition>, GraphError> {
    let refs: Vec<&ClipCloud> = clouds.iter().collect();
    let w = prepare(&refs, opts)?;
    let (k, jump) = (opts.window, opts.jump());
    let limit = opts.threshold * opts.threshold;
    let prepared: Vec<Prepared> = clouds.iter().map(|c| Prepared::new(c, &w)).collect();
    let mut out = Vec::new();
    for a in 0..clouds.len() {
        for b in 0..clouds.len() {
            let (na, nb) = (clouds[a].frames, clouds[b].frames);
            if na < k || nb < k {
                continue;
            }
            let (rows, cols) = (na - k + 1, nb - k + 1);
            let d = prepared[a].grid(0..rows, &prepared[b], k - 1..nb, k);
            for (r, c) in grid_minima(&d, rows, cols, limit, |r, c| near_trivial(a == b, r, c + k - 1, k, jump)) {
                out.push(exact_transition(&clouds[a], a, r, &clouds[b], b, c + k - 1, k, &opts.point_weights)?);
            }
        }
    }
    Ok(out)
}

/// Strongly connected components (Tarjan), iterative: the component index of every node.
pub fn strongly_connected_components(nodes: usize, edges: &[(usize, usize)]) -> Vec<usize> {
    let mut adj = vec![Vec::new(); nodes];
    for &(a, b) in edges {
        if a < nodes && b < nodes {
            adj[a].push(b);
        }
    }
    const NONE: usize = usize::MAX;
    let (mut index, mut low, mut comp) = (vec![NONE; nodes], vec![0; nodes], vec![NONE; nodes]);
    let mut on_stack = vec![false; nodes];
    let mut stack = Vec::new();
    let (mut next, mut ncomp) = (0, 0);
    for root in 0..nodes {
        if index[root] != NONE {
            continue;
        }
        // Call stack of (node, next child position).
        let mut call = vec![(root, 0usize)];
        index[root] = next;
        low[root] = next;
        next += 1;
        stack.push(root);
        on_stack[root] = true;
        while let Some(&mut (v, ref mut pos)) = call.last_mut() {
            if let Some(&w) = adj[v].get(*pos) {
                *pos += 1;
                if index[w] == NONE {
                    index[w] = next;
                    low[w] = next;
                    next += 1;
                    stack.push(w);
                    on_stack[w] = true;
                    call.push((w, 0));
                } else if on_stack[w] {
                    low[v] = low[v].min(index[w]);
                }
                continue;
            }
            call.pop();
            if let Some(&(parent, _)) = call.last() {
                low[parent] = low[parent].min(low[v]);
            }
            if low[v] == index[v] {
                while let Some(w) = stack.pop() {
                    on_stack[w] = false;
                    comp[w] = ncomp;
                    if w == v {
                        break;
                    }
                }
                ncomp += 1;
            }
        }
    }
    comp
}

/// Build the graph: transitions ([`find_transitions`]), nodes and edges, pruning to the largest
/// strongly connected component. `paths` name the clips in the JSON.
///
/// # Errors
///
/// Clips of different skeletons or frame times, clips shorter than the window, bad options.
pub fn build_graph(
    clips: &[Bvh],
    paths: &[String],
    opts: &GraphOptions,
    progress: &mut dyn FnMut(Progress<'_>),
) -> Result<MotionGraph, GraphError> {
    let first = clips.first().ok_or_else(|| GraphError::BadInput("no clips given".into()))?;
    for (n, c) in clips.iter().enumerate() {
        same_skeleton(first, c).map_err(|e| GraphError::BadInput(format!("clip {n} ({}): {e}", name(paths, n))))?;
        let rel = (c.frame_time_s - first.frame_time_s).abs() / first.frame_time_s.max(c.frame_time_s);
        // Frame times are written with ~6 significant digits: 1e-4 relative tells one rate from another.
        if rel > 1e-4 {
            return Err(GraphError::BadInput(format!(
                "clip {n} ({}) has frame time {} s, clip 0 {} s: resample to one rate first",
                name(paths, n),
                c.frame_time_s,
                first.frame_time_s
            )));
        }
        if c.frames.len() < opts.window + 1 {
            return Err(GraphError::BadInput(format!(
                "clip {n} ({}) has {} frames, too few for the {}-frame window: use a smaller --window",
                name(paths, n),
                c.frames.len(),
                opts.window
            )));
        }
    }
    check_movable(first)?;
    let mut clouds = Vec::with_capacity(clips.len());
    for (n, c) in clips.iter().enumerate() {
        clouds.push(ClipCloud::body(c));
        progress(Progress { stage: "forward kinematics", done: n + 1, total: clips.len() });
    }
    let (transitions, mut stats) = find_transitions(&clouds, opts, progress)?;
    let k = opts.window;
    let mut node_set: Vec<std::collections::BTreeSet<usize>> =
        clips.iter().map(|c| [0, c.frames.len()].into_iter().collect()).collect();
    for t in &transitions {
        node_set[t.from_clip].insert(t.from_frame);
        node_set[t.to_clip].insert(t.to_frame + 1);
    }
    let mut nodes = Vec::new();
    let mut id: HashMap<GraphNode, usize> = HashMap::new();
    for (c, frames) in node_set.iter().enumerate() {
        for &f in frames {
            id.insert(GraphNode { clip: c, frame: f }, nodes.len());
            nodes.push(GraphNode { clip: c, frame: f });
        }
    }
    let mut edges = Vec::new();
    for (c, frames) in node_set.iter().enumerate() {
        let v: Vec<usize> = frames.iter().copied().collect();
        for w in v.windows(2) {
            let (from, to) = (id[&GraphNode { clip: c, frame: w[0] }], id[&GraphNode { clip: c, frame: w[1] }]);
            edges.push(GraphEdge {
                from,
                to,
                kind: EdgeKind::Clip,
                from_clip: c,
                from_frame: w[0],
                to_clip: c,
                to_frame: w[1],
                frames: w[1] - w[0],
                cost: 0.0,
                transform: FloorTransform::IDENTITY,
            });
        }
    }
    for t in &transitions {
        let from = id[&GraphNode { clip: t.from_clip, frame: t.from_frame }];
        let to = id[&GraphNode { clip: t.to_clip, frame: t.to_frame + 1 }];
        edges.push(GraphEdge {
            from,
            to,
            kind: EdgeKind::Transition,
            from_clip: t.from_clip,
            from_frame: t.from_frame,
            to_clip: t.to_clip,
            to_frame: t.to_frame + 1,
            frames: k,
            cost: t.cost,
            transform: t.transform,
        });
    }
    stats.nodes_before = nodes.len();
    stats.edges_before = edges.len();
    let pairs: Vec<(usize, usize)> = edges.iter().map(|e| (e.from, e.to)).collect();
    let comp = strongly_connected_components(nodes.len(), &pairs);
    let mut size: HashMap<usize, usize> = HashMap::new();
    for &c in &comp {
        *size.entry(c).or_insert(0) += 1;
    }
    // The largest component; among equals the one with the most frames of clip time.
    let best = size.iter().max_by_key(|(c, n)| (**n, usize::MAX - **c)).map(|(c, _)| *c);
    let keep: Vec<bool> = comp.iter().map(|c| Some(*c) == best && size.get(c).copied().unwrap_or(0) > 1).collect();
    let mut remap = vec![usize::MAX; nodes.len()];
    let mut kept_nodes = Vec::new();
    for (n, node) in nodes.iter().enumerate() {
        if keep[n] {
            remap[n] = kept_nodes.len();
            kept_nodes.push(*node);
        }
    }
    let kept_edges: Vec<GraphEdge> = edges
        .into_iter()
        .filter(|e| keep[e.from] && keep[e.to])
        .map(|mut e| {
            e.from = remap[e.from];
            e.to = remap[e.to];
            e
        })
        .collect();
    stats.nodes = kept_nodes.len();
    stats.edges = kept_edges.len();
    stats.transition_edges = kept_edges.iter().filter(|e| e.kind == EdgeKind::Transition).count();
    Ok(MotionGraph {
        format: GRAPH_FORMAT.into(),
        window: k,
        threshold: opts.threshold,
        frame_time_s: first.frame_time_s,
        clips: clips
            .iter()
            .enumerate()
            .map(|(n, c)| GraphClip { path: name(paths, n), frames: c.frames.len(), frame_time_s: c.frame_time_s })
            .collect(),
        nodes: kept_nodes,
        edges: kept_edges,
        stats,
    })
}

fn name(paths: &[String], n: usize) -> String {
    paths.get(n).cloned().unwrap_or_else(|| format!("clip {n}"))
}

/// A polyline on the floor, parameterised by arc length.
#[derive(Debug, Clone, PartialEq)]
pub struct FloorPath {
    /// Vertices `(x, z)`.
    pub points: Vec<[f64; 2]>,
    cumulative: Vec<f64>,
}

impl FloorPath {
    /// A path through `points` (at least two, not all the same, finite).
    ///
    /// # Errors
    ///
    /// Fewer than two points, non-finite values, zero length.
    pub fn new(points: Vec<[f64; 2]>) -> Result<FloorPath, GraphError> {
        if points.len() < 2 {
            return Err(GraphError::BadInput(format!("a path needs at least 2 points (got {})", points.len())));
        }
        if points.iter().flatten().any(|v| !v.is_finite()) {
            return Err(GraphError::BadInput("a path point is not a finite number".into()));
        }
        let mut cumulative = vec![0.0];
        for w in points.windows(2) {
            let l =
                cumulative[cumulative.len() - 1] + ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            cumulative.push(l);
        }
        if cumulative[cumulative.len() - 1] <= 0.0 {
            return Err(GraphError::BadInput("the path has zero length".into()));
        }
        Ok(FloorPath { points, cumulative })
    }

    /// Total length.
    pub fn length(&self) -> f64 {
        self.cumulative[self.cumulative.len() - 1]
    }

    /// The point at arc length `s` (clamped to the ends).
    pub fn at(&self, s: f64) -> [f64; 2] {
        let s = s.clamp(0.0, self.length());
        let seg = self.cumulative.partition_point(|&c| c <= s).clamp(1, self.points.len() - 1);
        let (a, b) = (self.points[seg - 1], self.points[seg]);
        let len = self.cumulative[seg] - self.cumulative[seg - 1];
        let u = if len > 0.0 { (s - self.cumulative[seg - 1]) / len } else { 0.0 };
        [a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])]
    }

    /// The distance from `p` to the nearest point of the polyline.
    pub fn distance(&self, p: [f64; 2]) -> f64 {
        self.points
            .windows(2)
            .map(|w| {
                let (a, b) = (w[0], w[1]);
                let (dx, dz) = (b[0] - a[0], b[1] - a[1]);
                let l2 = dx * dx + dz * dz;
                let u = if l2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dz) / l2).clamp(0.0, 1.0) } else { 0.0 };
                ((p[0] - a[0] - u * dx).powi(2) + (p[1] - a[1] - u * dz).powi(2)).sqrt()
            })
            .fold(f64::INFINITY, f64::min)
    }
}

/// Options of [`walk`].
#[derive(Debug, Clone, PartialEq)]
pub struct WalkOptions {
    /// Search horizon, frames (0 = 2 s of clip time).
    pub horizon: usize,
    /// Weight of the remaining path length in the cost (length unit); negative = 0.5% of the body's
    /// height.
    pub progress_weight: f64,
    /// Most walks expanded per search (a bound on the branch and bound's work).
    pub budget: usize,
    /// Most output frames (0 = 20 times the path length at the slowest clip speed, at least 10,000).
    pub max_frames: usize,
}

impl Default for WalkOptions {
    fn default() -> Self {
        WalkOptions { horizon: 0, progress_weight: -1.0, budget: 200_000, max_frames: 0 }
    }
}

/// One piece of the output.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub enum Piece {
    /// Frames `start .. end` of `clip`, moved by `transform`.
    Clip {
        /// Clip index.
        clip: usize,
        /// First frame.
        start: usize,
        /// One past the last frame.
        end: usize,
        /// Clip coordinates -> world.
        transform: FloorTransform,
    },
    /// A transition edge, A moved by `transform`.
    Transition {
        /// Edge index in the graph.
        edge: usize,
        /// A's coordinates -> world.
        transform: FloorTransform,
    },
}

/// What [`walk`] did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct WalkReport {
    /// Output frames.
    pub frames: usize,
    /// Transitions taken.
    pub transitions: usize,
    /// Path length.
    pub path_length: f64,
    /// Arc length the pelvis travelled.
    pub travelled: f64,
    /// Largest distance of the pelvis (floor projection) from the path polyline.
    pub max_deviation: f64,
    /// Mean of that distance.
    pub mean_deviation: f64,
    /// Whether the path's end was reached.
    pub reached_end: bool,
    /// Output frames where blended transitions are (start, end).
    pub seams: Vec<(usize, usize)>,
    /// The pieces.
    pub pieces: Vec<Piece>,
}

/// A walked motion.
#[derive(Debug, Clone, PartialEq)]
pub struct Walked {
    /// The motion.
    pub motion: Bvh,
    /// What was done.
    pub report: WalkReport,
}

/// Where the search stands: about to play `frame` of `clip`, clip coordinates -> world `t`.
#[derive(Debug, Clone, Copy)]
struct State {
    clip: usize,
    frame: usize,
    t: FloorTransform,
    s: f64,
    last: [f64; 2],
}

/// Precomputed per-graph data for the search.
struct Walker<'a> {
    graph: &'a MotionGraph,
    /// Pelvis floor positions per clip frame, clip coordinates.
    pelvis: Vec<Vec<[f64; 2]>>,
    /// Per transition edge: the blended pelvis floor positions, A's coordinates.
    blend_pelvis: HashMap<usize, Vec<[f64; 2]>>,
    /// Node frames per clip (sorted) and node ids.
    nodes_by_clip: Vec<Vec<(usize, usize)>>,
    /// Outgoing edges per node.
    out: Vec<Vec<usize>>,
    path: &'a FloorPath,
    horizon: usize,
    lambda: f64,
    vmax: f64,
    budget: usize,
}

/// A step of a walk: a clip segment or a transition edge.
#[derive(Debug, Clone, Copy)]
enum Step {
    Segment { clip: usize, start: usize, end: usize },
    Edge(usize),
}

impl Walker<'_> {
    /// The node at or after `frame` of `clip`: (frame, node id).
    fn next_node(&self, clip: usize, frame: usize) -> Option<(usize, usize)> {
        let v = &self.nodes_by_clip[clip];
        let at = v.partition_point(|(f, _)| *f < frame);
        v.get(at).copied()
    }

    /// Play `p` (clip coordinates under `st.t`) into the state; returns the squared deviation.
    fn advance(&self, st: &mut State, p: [f64; 2]) -> f64 {
        let q = st.t.apply([p[0], 0.0, p[1]]);
        let q = [q[0], q[2]];
        st.s += ((q[0] - st.last[0]).powi(2) + (q[1] - st.last[1]).powi(2)).sqrt();
        st.last = q;
        let target = self.path.at(st.s);
        (q[0] - target[0]).powi(2) + (q[1] - target[1]).powi(2)
    }

    /// Apply `step` to `st` for at most `limit` frames; returns (frames, sum of squared deviations).
    fn apply(&self, st: &mut State, step: Step, limit: usize) -> (usize, f64) {
        let mut cost = 0.0;
        match step {
            Step::Segment { clip, start, end } => {
                let end = end.min(start + limit);
                for f in start..end {
                    cost += self.advance(st, self.pelvis[clip][f]);
                }
                st.frame = end;
                (end - start, cost)
            }
            Step::Edge(e) => {
                let edge = &self.graph.edges[e];
                let pts = &self.blend_pelvis[&e];
                for p in pts {
                    cost += self.advance(st, *p);
                }
                st.t = st.t.compose(&edge.transform);
                st.clip = edge.to_clip;
                st.frame = edge.to_frame;
                (pts.len(), cost)
            }
        }
    }

    /// The steps available from `st`: the forced segment to the next node, or at a node its edges
    /// (a clip edge as a segment).
    fn choices(&self, st: &State) -> Vec<Step> {
        let Some((nf, node)) = self.next_node(st.clip, st.frame) else { return Vec::new() };
        if nf > st.frame {
            return vec![Step::Segment { clip: st.clip, start: st.frame, end: nf }];
        }
        self.out[node]
            .iter()
            .map(|&e| {
                let edge = &self.graph.edges[e];
                match edge.kind {
                    EdgeKind::Clip => {
                        Step::Segment { clip: edge.from_clip, start: edge.from_frame, end: edge.to_frame }
                    }
                    EdgeKind::Transition => Step::Edge(e),
                }
            })
            .collect()
    }

    /// Branch and bound from `st` to the horizon: the best cost and its steps.
    fn search(&self, st: State) -> (f64, Vec<Step>) {
        let mut best = (f64::INFINITY, Vec::new());
        let mut path = Vec::new();
        let mut expanded = 0usize;
        self.dfs(st, 0, 0.0, &mut path, &mut best, &mut expanded);
        best
    }

    fn terminal(&self, st: &State, frames: usize, dev: f64) -> f64 {
        dev / self.horizon as f64 + self.lambda * (self.path.length() - st.s).max(0.0) * (frames > 0) as u8 as f64
    }

    fn dfs(
        &self,
        st: State,
        frames: usize,
        dev: f64,
        path: &mut Vec<Step>,
        best: &mut (f64, Vec<Step>),
        expanded: &mut usize,
    ) {
        let done = frames >= self.horizon || st.s >= self.path.length();
        if done {
            let c = self.terminal(&st, frames, dev);
            if c < best.0 {
                *best = (c, path.clone());
            }
            return;
        }
        // Optimistic: no more deviation, the rest of the horizon at the fastest pelvis speed.
        let reach = st.s + (self.horizon - frames) as f64 * self.vmax;
        let bound = dev / self.horizon as f64 + self.lambda * (self.path.length() - reach).max(0.0);
        if bound >= best.0 || *expanded >= self.budget {
            return;
        }
        *expanded += 1;
        let choices = self.choices(&st);
        if choices.is_empty() {
            let c = self.terminal(&st, frames, dev) + 1e30;
            if c < best.0 {
                *best = (c, path.clone());
            }
            return;
        }
        for step in choices {
            let mut next = st;
            let (n, c) = self.apply(&mut next, step, self.horizon - frames);
            if n == 0 && matches!(step, Step::Segment { .. }) {
                continue;
            }
            path.push(step);
            self.dfs(next, frames + n, dev + c, path, best, expanded);
            path.pop();
        }
    }
}

/// Walk `graph` (its clips given in order, read from its `clips` paths) along `path`.
///
/// # Errors
///
/// Clips that do not match the graph (count, frames), an empty graph, a bad path.
pub fn walk(graph: &MotionGraph, clips: &[Bvh], path: &FloorPath, opts: &WalkOptions) -> Result<Walked, GraphError> {
    if clips.len() != graph.clips.len() {
        return Err(GraphError::BadInput(format!("the graph has {} clips, {} given", graph.clips.len(), clips.len())));
    }
    for (n, (c, g)) in clips.iter().zip(&graph.clips).enumerate() {
        if c.frames.len() != g.frames {
            return Err(GraphError::BadInput(format!(
                "clip {n} ({}) has {} frames, the graph was built from {}: rebuild the graph",
                g.path,
                c.frames.len(),
                g.frames
            )));
        }
        same_skeleton(&clips[0], c).map_err(|e| GraphError::BadInput(format!("clip {n} ({}): {e}", g.path)))?;
    }
    if graph.nodes.is_empty() || graph.edges.is_empty() {
        return Err(GraphError::BadInput(
            "the graph has no strongly connected part (no transitions below the threshold): rebuild it with a \
             larger --threshold or more clips"
                .into(),
        ));
    }
    for e in &graph.edges {
        let bad = e.from >= graph.nodes.len()
            || e.to >= graph.nodes.len()
            || e.from_clip >= clips.len()
            || e.to_clip >= clips.len()
            || e.to_frame > clips[e.to_clip].frames.len()
            || (e.kind == EdgeKind::Transition
                && (e.from_frame + graph.window > clips[e.from_clip].frames.len() || e.to_frame < graph.window));
        if bad {
            return Err(GraphError::BadInput("the graph's edges do not fit its clips: rebuild the graph".into()));
        }
    }
    let first = &clips[0];
    check_movable(first)?;
    let k = graph.window;
    let pel = pelvis(first);
    let pelvis_xz: Vec<Vec<[f64; 2]>> = clips
        .iter()
        .map(|c| {
            let cloud = ClipCloud::from_bvh(c);
            (0..cloud.frames).map(|f| cloud.frame(f).get(pel).map_or([0.0, 0.0], |p| [p[0], p[2]])).collect()
        })
        .collect();
    let mut blend_pelvis = HashMap::new();
    for (e, edge) in graph.edges.iter().enumerate() {
        if edge.kind == EdgeKind::Transition {
            let j_start = edge.to_frame - k;
            let pts = (0..k)
                .map(|t| {
                    let w = smooth_weight((t + 1) as f64 / k as f64);
                    let a = pelvis_xz[edge.from_clip][edge.from_frame + t];
                    let b = pelvis_xz[edge.to_clip][j_start + t];
                    let b = edge.transform.apply([b[0], 0.0, b[1]]);
                    [(1.0 - w) * a[0] + w * b[0], (1.0 - w) * a[1] + w * b[2]]
                })
                .collect::<Vec<_>>();
            blend_pelvis.insert(e, pts);
        }
    }
    let mut nodes_by_clip = vec![Vec::new(); clips.len()];
    for (n, node) in graph.nodes.iter().enumerate() {
        if node.clip < clips.len() {
            nodes_by_clip[node.clip].push((node.frame, n));
        }
    }
    nodes_by_clip.iter_mut().for_each(|v| v.sort_unstable());
    let mut out = vec![Vec::new(); graph.nodes.len()];
    for (e, edge) in graph.edges.iter().enumerate() {
        out[edge.from].push(e);
    }
    let ft = first.frame_time_s.max(1e-6);
    let horizon = if opts.horizon == 0 { (2.0 / ft).round().max(2.0) as usize } else { opts.horizon };
    let height = {
        let p = crate::formats::bvh::joint_world_positions(first, 0);
        let (lo, hi) = p.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), q| (l.min(q[1]), h.max(q[1])));
        (hi - lo).max(1e-9)
    };
    let lambda = if opts.progress_weight < 0.0 { 0.005 * height } else { opts.progress_weight };
    let mut vmax: f64 = 0.0;
    let mut vmin_mean = f64::INFINITY;
    for v in &pelvis_xz {
        let steps: Vec<f64> =
            v.windows(2).map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt()).collect();
        vmax = steps.iter().copied().fold(vmax, f64::max);
        if !steps.is_empty() {
            vmin_mean = vmin_mean.min(steps.iter().sum::<f64>() / steps.len() as f64);
        }
    }
    let max_frames = if opts.max_frames > 0 {
        opts.max_frames
    } else {
        let slow = vmin_mean.max(vmax * 0.05).max(1e-9);
        ((20.0 * path.length() / slow) as usize).max(10_000)
    };
    let walker = Walker {
        graph,
        pelvis: pelvis_xz,
        blend_pelvis,
        nodes_by_clip,
        out,
        path,
        horizon,
        lambda,
        vmax,
        budget: opts.budget.max(1),
    };
    // Start: the first node of the graph, placed at the path's start, heading along its first leg.
    let start = graph.nodes.iter().min().copied().ok_or_else(|| GraphError::BadInput("empty graph".into()))?;
    let pv = &walker.pelvis[start.clip];
    let ahead = (start.frame + horizon / 2).min(pv.len() - 1);
    let (p0, p1) = (pv[start.frame.min(pv.len() - 1)], pv[ahead]);
    let heading = (p1[0] - p0[0], p1[1] - p0[1]);
    let target = path.at(path.length().min(1e-9 + (heading.0.hypot(heading.1)).max(1e-9)));
    let leg = (target[0] - path.points[0][0], target[1] - path.points[0][1]);
    // theta turns `heading` onto `leg`: apply maps (x, z) -> (c x + s z, -s x + c z).
    let theta = (heading.1 * leg.0 - heading.0 * leg.1).atan2(heading.0 * leg.0 + heading.1 * leg.1);
    let rot = FloorTransform { theta, x: 0.0, z: 0.0 };
    let r0 = rot.apply([p0[0], 0.0, p0[1]]);
    let t0 = FloorTransform { theta, x: path.points[0][0] - r0[0], z: path.points[0][1] - r0[2] };
    let mut st = State { clip: start.clip, frame: start.frame, t: t0, s: 0.0, last: path.points[0] };
    let mut pieces: Vec<Piece> = Vec::new();
    let mut frames = 0usize;
    let commit = (horizon / 2).max(1);
    while st.s < path.length() && frames < max_frames {
        let (cost, steps) = walker.search(st);
        if !cost.is_finite() || steps.is_empty() {
            break;
        }
        let mut kept = 0;
        for step in steps {
            if kept >= commit {
                break;
            }
            let before = st;
            let (n, _) = walker.apply(&mut st, step, commit - kept);
            if n == 0 {
                continue;
            }
            kept += n;
            match step {
                Step::Segment { clip, start, .. } => {
                    pieces.push(Piece::Clip { clip, start, end: start + n, transform: before.t });
                }
                Step::Edge(e) => pieces.push(Piece::Transition { edge: e, transform: before.t }),
            }
            if st.s >= path.length() {
                break;
            }
        }
        if kept == 0 {
            break;
        }
        frames += kept;
    }
    assemble(graph, clips, pieces, path, st.s)
}

/// The output motion of a list of pieces.
fn assemble(
    graph: &MotionGraph,
    clips: &[Bvh],
    pieces: Vec<Piece>,
    path: &FloorPath,
    travelled: f64,
) -> Result<Walked, GraphError> {
    let first = &clips[0];
    let chain = trunk_chain(first);
    let k = graph.window;
    let mut rows: Vec<Vec<f64>> = Vec::new();
    let mut seams = Vec::new();
    for piece in &pieces {
        match piece {
            Piece::Clip { clip, start, end, transform } => {
                for f in *start..*end {
                    rows.push(move_row_on_floor(first, &clips[*clip].frames[f], transform)?);
                }
            }
            Piece::Transition { edge, transform } => {
                let e = &graph.edges[*edge];
                let tb = transform.compose(&e.transform);
                let begin = rows.len();
                for t in 0..k {
                    let a = move_row_on_floor(first, &clips[e.from_clip].frames[e.from_frame + t], transform)?;
                    let b = move_row_on_floor(first, &clips[e.to_clip].frames[e.to_frame - k + t], &tb)?;
                    let w = smooth_weight((t + 1) as f64 / k as f64);
                    rows.push(blend_rows(first, &chain, &a, &b, w)?);
                }
                seams.push((begin, rows.len()));
            }
        }
    }
    let mut motion = Bvh { joints: first.joints.clone(), frame_time_s: first.frame_time_s, frames: rows };
    make_rotations_continuous(&mut motion, 0)?;
    let pel = pelvis(first);
    let cloud = ClipCloud::from_bvh(&motion);
    let devs: Vec<f64> =
        (0..cloud.frames).map(|f| cloud.frame(f).get(pel).map_or(0.0, |p| path.distance([p[0], p[2]]))).collect();
    let report = WalkReport {
        frames: motion.frames.len(),
        transitions: seams.len(),
        path_length: path.length(),
        travelled,
        max_deviation: devs.iter().copied().fold(0.0, f64::max),
        mean_deviation: if devs.is_empty() { 0.0 } else { devs.iter().sum::<f64>() / devs.len() as f64 },
        reached_end: travelled >= path.length(),
        seams,
        pieces,
    };
    Ok(Walked { motion, report })
}

/// Clip variants for graphs with real choices (and the benchmark's long sets).
pub mod variants {
    use super::super::blend::{blend_rows, check_movable, move_row_on_floor, pelvis, trunk_chain, BlendError};
    use super::super::metric::FloorTransform;
    use crate::formats::bvh::{joint_world_positions, Bvh};

    /// Frames `range` of `bvh`.
    pub fn split(bvh: &Bvh, range: std::ops::Range<usize>) -> Bvh {
        let end = range.end.min(bvh.frames.len());
        let start = range.start.min(end);
        Bvh { joints: bvh.joints.clone(), frame_time_s: bvh.frame_time_s, frames: bvh.frames[start..end].to_vec() }
    }

    /// The clip played `factor` times as fast (frames resampled by slerp/lerp, [`blend_rows`]).
    ///
    /// # Errors
    ///
    /// A factor that is not positive and finite.
    pub fn time_scaled(bvh: &Bvh, factor: f64) -> Result<Bvh, BlendError> {
        if !(factor.is_finite() && factor > 0.0) {
            return Err(BlendError::BadInput(format!("time scale {factor} is not positive")));
        }
        let n = bvh.frames.len();
        if n < 2 {
            return Ok(bvh.clone());
        }
        let chain = trunk_chain(bvh);
        let count = (((n - 1) as f64) / factor).floor() as usize + 1;
        let mut frames = Vec::with_capacity(count);
        for f in 0..count {
            let u = (f as f64 * factor).min((n - 1) as f64);
            let lo = u.floor() as usize;
            let hi = (lo + 1).min(n - 1);
            frames.push(blend_rows(bvh, &chain, &bvh.frames[lo], &bvh.frames[hi], u - lo as f64)?);
        }
        let mut out = Bvh { joints: bvh.joints.clone(), frame_time_s: bvh.frame_time_s, frames };
        super::super::blend::make_rotations_continuous(&mut out, 0)?;
        Ok(out)
    }

    /// The clip turning at `deg_per_s` about the vertical: each frame's floor displacement of the
    /// pelvis rotated by the angle reached so far, the whole body turned with it (a curved walk).
    ///
    /// # Errors
    ///
    /// A root that cannot be moved on the floor.
    pub fn curved(bvh: &Bvh, deg_per_s: f64) -> Result<Bvh, BlendError> {
        check_movable(bvh)?;
        let pel = pelvis(bvh);
        let mut frames = Vec::with_capacity(bvh.frames.len());
        let mut placed: Option<[f64; 2]> = None;
        let mut prev: Option<[f64; 2]> = None;
        for (f, row) in bvh.frames.iter().enumerate() {
            let p = joint_world_positions(bvh, f).get(pel).map_or([0.0, 0.0], |q| [q[0], q[2]]);
            let theta = (deg_per_s * f as f64 * bvh.frame_time_s).to_radians();
            let rot = FloorTransform { theta, x: 0.0, z: 0.0 };
            let target = match (placed, prev) {
                (Some(q), Some(pp)) => {
                    let (dx, dz) = rot.rotate_xz(p[0] - pp[0], p[1] - pp[1]);
                    [q[0] + dx, q[1] + dz]
                }
                _ => p,
            };
            let r = rot.apply([p[0], 0.0, p[1]]);
            let t = FloorTransform { theta, x: target[0] - r[0], z: target[1] - r[2] };
            frames.push(move_row_on_floor(bvh, row, &t)?);
            placed = Some(target);
            prev = Some(p);
        }
        Ok(Bvh { joints: bvh.joints.clone(), frame_time_s: bvh.frame_time_s, frames })
    }
}

#[cfg(test)]
// Exact comparisons are intended: values worked out by hand in binary-exact arithmetic.
#[allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]
mod tests {
    use super::*;

    #[test]
    fn tarjan_on_known_graphs() {
        // 0 -> 1 -> 2 -> 0 (a cycle), 2 -> 3, 3 -> 4 -> 3 (another), 5 alone.
        let comp = strongly_connected_components(6, &[(0, 1), (1, 2), (2, 0), (2, 3), (3, 4), (4, 3)]);
        assert_eq!(comp[0], comp[1]);
        assert_eq!(comp[1], comp[2]);
        assert_eq!(comp[3], comp[4]);
        assert_ne!(comp[0], comp[3]);
        assert_ne!(comp[5], comp[0]);
        assert_ne!(comp[5], comp[3]);
        // A long chain closed into one cycle: one component, and no recursion depth problem.
        let n = 200_000;
        let edges: Vec<(usize, usize)> = (0..n).map(|v| (v, (v + 1) % n)).collect();
        let comp = strongly_connected_components(n, &edges);
        assert!(comp.iter().all(|&c| c == comp[0]));
        // A chain without the closing edge: n components.
        let comp = strongly_connected_components(n, &edges[..n - 1]);
        let distinct: HashSet<usize> = comp.into_iter().collect();
        assert_eq!(distinct.len(), n);
    }

    #[test]
    fn floor_path() {
        let p = FloorPath::new(vec![[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]]).unwrap();
        assert_eq!(p.length(), 7.0);
        assert_eq!(p.at(1.5), [1.5, 0.0]);
        assert_eq!(p.at(5.0), [3.0, 2.0]);
        assert_eq!(p.at(99.0), [3.0, 4.0]);
        assert_eq!(p.distance([1.0, -2.0]), 2.0);
        assert_eq!(p.distance([5.0, 2.0]), 2.0);
        assert!(FloorPath::new(vec![[0.0, 0.0]]).is_err());
        assert!(FloorPath::new(vec![[1.0, 1.0], [1.0, 1.0]]).is_err());
        assert!(FloorPath::new(vec![[1.0, f64::NAN], [1.0, 1.0]]).is_err());
    }

    #[test]
    fn grid_minima_rules() {
        // 3 x 3 with the centre smallest; a pruned (infinite) cell never wins.
        let d = [5.0, 5.0, 5.0, 5.0, 1.0, 5.0, 5.0, 5.0, f64::INFINITY];
        assert_eq!(grid_minima(&d, 3, 3, 2.0, |_, _| false), vec![(1, 1)]);
        assert_eq!(grid_minima(&d, 3, 3, 0.5, |_, _| false), Vec::<(usize, usize)>::new());
        assert_eq!(grid_minima(&d, 3, 3, 2.0, |r, c| (r, c) == (1, 1)), Vec::<(usize, usize)>::new());
    }
}
