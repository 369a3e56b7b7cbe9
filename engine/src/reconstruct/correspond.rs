//! Correspondence of unlabelled 2D points across cameras: which centroids of which cameras see the
//! same marker, and where that marker is.
//!
//! The algorithm of [`Reconstructor::reconstruct`], stage by stage (each a method, so that later
//! stages such as epipolar gating of the pair search or seeding from track predictions slot in):
//!
//! 1. **Observations.** Every valid 2D point is undistorted once to a world ray. Each camera's points
//!    are indexed by a grid of 32-pixel cells, so "the nearest point within r pixels" visits a few
//!    cells (one to four for r <= 16 px).
//! 2. **Candidates.** For every camera pair and every point pair whose rays pass within
//!    [`ReconstructionParams::max_ray_distance_m`] of each other, further than
//!    [`ReconstructionParams::min_depth_m`] in front of both cameras: a candidate at the midpoint of
//!    the shortest segment between the rays.
//! 3. **Support.** Each candidate is projected into every other camera; its support is the number of
//!    cameras with a 2D point within `2 x max_reprojection_px`.
//! 4. **Greedy acceptance** in order of (support descending, near a seed first, chord ascending): a
//!    candidate whose two points are both still unused gathers the nearest unused point of every
//!    other camera within `2 x max_reprojection_px`, is triangulated (N-view least squares, then Gauss-Newton on the
//!    reprojection error), and sheds its worst ray while that ray reprojects further than
//!    `max_reprojection_px` (re-solving each time). The refined point then re-associates: in every
//!    camera the nearest unused point within `max_reprojection_px` of its projection (swapping a
//!    neighbour's point picked at the two-view midpoint for the right one, adding missed cameras),
//!    solved again and kept unless rays were lost. A solution that keeps fewer supporting cameras
//!    than its support promised goes back into the queue at its actual support; otherwise it is
//!    accepted (given at least [`ReconstructionParams::min_cameras`] rays) and its 2D points become
//!    used. Each 2D point is used at most once. Before the first two-view (unsupported) candidate,
//!    the accepted points take the unused points that fit them.
//!
//! A ghost (rays of two different markers crossing by chance) has the support of chance alone, so
//! real markers seen by three or more cameras are accepted first and take its points. A ghost next to
//! a real marker can borrow that marker's support, but loses it when solved, and is re-queued.
//!
//! # Seeding from the tracks ([`Reconstructor::reconstruct_seeded`])
//!
//! Live, the tracker knows where each marker will be (predict, project, match, as the commercial
//! systems do). Before stage 2, each seed (a track's predicted position) gathers the nearest unused
//! point within `2 x max_reprojection_px` of its projection in every camera, and is solved exactly
//! as a candidate is (triangulation, Gauss-Newton, shedding, re-association). It is accepted with at
//! least [`SEED_MIN_RAYS`] rays, so a ghost track cannot keep itself alive on two crossing rays. Seeds
//! within [`SEED_ISOLATION_M`] of another seed, and seeds that would take a 2D point within reach of
//! another seed's projection (two markers on one line of sight of a camera; a marker occluded in a
//! camera where a neighbour's point lies near its projection), are left to the full search: there
//! the nearest point to one prediction may be the other marker's, and the global ranking decides
//! better than the order of the seeds. Stages 2 to 4 then run on the points no seed took, so a frame whose markers are all
//! tracked costs one small solve per marker instead of the pair search over every camera pair.
//! There, a candidate within [`SEED_MATCH_M`] of any seed ranks before the others of its support: a
//! marker seen by only two cameras (no seed can take it) keeps its points from a ghost whose two
//! crossing rays happen to meet more closely.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use nalgebra::{Matrix3, Point2, Point3, Unit, Vector3};
use serde::{Deserialize, Serialize};

use super::triangulate::{closest_points, refine_reprojection, reprojection_errors_px, triangulate_iter};
use crate::camera::{CameraModel, Ray};

/// A projection is inside a camera's field of view when its undistorted normalised radius is at most
/// this times that of the widest image point (the corners). Beyond it, polynomial distortion can fold
/// far-off points back onto the sensor.
const FIELD_OF_VIEW_MARGIN: f64 = 1.2;

/// Side, pixels, of the square cells of the grid that indexes each camera's points.
const CELL_PX: f64 = 32.0;

/// Most valid 2D points per frame (all cameras): observations and candidates index them with `u32`.
const MAX_OBSERVATIONS: usize = u32::MAX as usize;

/// Fewest rays a seeded point needs (see the module documentation): two rays near a prediction could
/// be two other markers' rays crossing there, three cannot by chance.
pub const SEED_MIN_RAYS: usize = 3;

/// Seeds closer than this to another seed, metres, are left to the full search (markers passing
/// close: crossing hands, a marker next to its neighbour on a finger).
pub const SEED_ISOLATION_M: f64 = 0.03;

/// A candidate within this distance of a seed, metres, ranks before the others of its support: a
/// marker seen by two cameras near where its track predicts it beats a ghost of two crossing rays
/// that took one of its points (the tracker's base gate plus the depth error of a two-view midpoint).
pub const SEED_MATCH_M: f64 = 0.015;

/// Tuning of [`Reconstructor`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct ReconstructionParams {
    /// Two rays are a candidate pair when the shortest segment between them is at most this long,
    /// metres.
    pub max_ray_distance_m: f64,
    /// Largest reprojection error, pixels, of a ray in an accepted point (twice this gates the
    /// search for supporting points around a candidate).
    pub max_reprojection_px: f64,
    /// Fewest cameras (rays) an accepted point needs; values below 2 mean 2.
    pub min_cameras: usize,
    /// Points must lie at least this far in front of every contributing camera, metres.
    pub min_depth_m: f64,
    /// Use the seeds [`Reconstructor::reconstruct_seeded`] is given (the live pipeline passes its
    /// tracks' predictions); `false` ignores them, so every frame runs the full search.
    pub seed_from_tracks: bool,
}

impl Default for ReconstructionParams {
    fn default() -> Self {
        Self {
            max_ray_distance_m: 0.008,
            max_reprojection_px: 1.5,
            min_cameras: 2,
            min_depth_m: 0.1,
            seed_from_tracks: true,
        }
    }
}

/// A reconstructed 3D point (unlabelled: [`crate::track`] gives it an identity).
#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    /// Position in the world, metres.
    pub position: Point3<f64>,
    /// RMS reprojection error over the contributing observations, pixels.
    pub residual_px: f64,
    /// Bit `c` set = camera `c` contributed (cameras 64 and above appear only in `observations`).
    pub camera_mask: u64,
    /// Index of the seed ([`Reconstructor::reconstruct_seeded`]) the point grew from, if any.
    pub seed: Option<u32>,
    /// The contributing 2D points as `(camera index, index in that camera's input list)`, in camera
    /// order.
    pub observations: Vec<(u16, u32)>,
}

/// Counters of one [`Reconstructor::reconstruct`] call.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameStats {
    /// Candidate pairs: point pairs of two cameras whose rays pass within
    /// [`ReconstructionParams::max_ray_distance_m`] in front of both cameras.
    pub candidates: usize,
    /// 3D points produced.
    pub accepted: usize,
    /// Candidates tried (both points still unused) and abandoned because fewer than
    /// [`ReconstructionParams::min_cameras`] rays stayed within
    /// [`ReconstructionParams::max_reprojection_px`].
    pub rejected_residual: usize,
    /// Valid 2D points no 3D point used (false blobs, markers seen by one camera, rejections).
    pub unused_2d: usize,
    /// 2D points ignored: non-finite, outside the image, or of a camera the reconstructor lacks.
    pub invalid_2d: usize,
    /// Points accepted from seeds (included in `accepted`).
    pub seeded: usize,
    /// Seeds not used: too close to another seed, not finite, or too few rays near them.
    pub seeds_unused: usize,
}

/// Per-camera constants of the hot loops.
#[derive(Debug, Clone)]
struct CameraCache {
    /// `camera_from_world` rotation.
    rotation: Matrix3<f64>,
    /// `camera_from_world` translation.
    translation: Vector3<f64>,
    /// `world_from_camera` rotation.
    world_rotation: Matrix3<f64>,
    /// Camera centre in the world.
    center: Point3<f64>,
    /// Largest squared undistorted normalised radius still in the field of view.
    max_r2: f64,
    /// Grid columns (cells of [`CELL_PX`] covering the image width).
    grid_cols: usize,
    /// Grid rows.
    grid_rows: usize,
}

impl CameraCache {
    fn new(camera: &CameraModel) -> Self {
        let iso = &camera.camera_from_world.0;
        let rotation = iso.rotation.to_rotation_matrix().into_inner();
        let translation = iso.translation.vector;
        let world_rotation = rotation.transpose();
        let center = Point3::from(-(world_rotation * translation));
        let (w, h) = (camera.width as f64 - 0.5, camera.height as f64 - 0.5);
        let (mw, mh) = (0.5 * (w - 0.5), 0.5 * (h - 0.5));
        let mut max_r2 = 0.0f64;
        for (u, v) in [(-0.5, -0.5), (w, -0.5), (-0.5, h), (w, h), (mw, -0.5), (mw, h), (-0.5, mh), (w, mh)] {
            let (x, y) = camera.pixel_to_normalised(&Point2::new(u, v));
            let r2 = x * x + y * y;
            if r2.is_finite() {
                max_r2 = max_r2.max(r2);
            }
        }
        let max_r2 = if max_r2 > 0.0 { max_r2 * FIELD_OF_VIEW_MARGIN * FIELD_OF_VIEW_MARGIN } else { f64::INFINITY };
        let grid_cols = (camera.width as f64 / CELL_PX).ceil().max(1.0) as usize;
        let grid_rows = (camera.height as f64 / CELL_PX).ceil().max(1.0) as usize;
        Self { rotation, translation, world_rotation, center, max_r2, grid_cols, grid_rows }
    }

    /// Grid column (or row) of a pixel coordinate: cells start at -0.5. The float-to-int cast
    /// truncates (= floor for non-negative values) and saturates (negative and NaN -> 0).
    #[inline]
    fn cell_coordinate(v: f64, count: usize) -> usize {
        (((v + 0.5) * (1.0 / CELL_PX)) as usize).min(count - 1)
    }

    /// Grid cell of an in-image pixel, row-major.
    #[inline]
    fn cell(&self, pixel: &Point2<f64>) -> u32 {
        (Self::cell_coordinate(pixel.y, self.grid_rows) * self.grid_cols
            + Self::cell_coordinate(pixel.x, self.grid_cols)) as u32
    }
}

/// One valid 2D point of the frame.
#[derive(Debug, Clone, Copy)]
struct Observation {
    /// Distorted pixel, as given.
    pixel: Point2<f64>,
    /// Its world ray.
    ray: Ray,
    /// Camera index.
    camera: u16,
    /// Index in the caller's list of that camera.
    index: u32,
    /// Grid cell (`CameraCache::cell`).
    cell: u32,
}

/// A two-view seed of a 3D point.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    /// Index of the first camera's observation in `Reconstructor::observations`.
    a: u32,
    /// Index of the second camera's observation.
    b: u32,
    /// Camera of `a`.
    camera_a: u16,
    /// Camera of `b`.
    camera_b: u16,
    /// Midpoint of the rays' shortest segment.
    position: Point3<f64>,
    /// Length of that segment, metres.
    chord_m: f64,
    /// Number of other cameras with a 2D point near the candidate's projection.
    support: u32,
    /// Within [`SEED_MATCH_M`] of a seed (a track's prediction): of two candidates with the same
    /// support, the one a track expects goes first.
    near_seed: bool,
}

/// Processing order of candidates, ascending: support descending, then those near a seed first,
/// then chord ascending (the bits of a non-negative float order like the float), then the observation
/// indices (determinism).
type Rank = (Reverse<u32>, Reverse<bool>, u64, u32, u32);

impl Candidate {
    fn rank(&self) -> Rank {
        (Reverse(self.support), Reverse(self.near_seed), self.chord_m.to_bits(), self.a, self.b)
    }
}

/// Correspondence and triangulation of a stage's unlabelled 2D points, frame by frame. Owns its
/// scratch buffers, so a frame allocates little beyond the returned points.
#[derive(Debug, Clone)]
pub struct Reconstructor {
    cameras: Vec<CameraModel>,
    cache: Vec<CameraCache>,
    params: ReconstructionParams,
    /// This frame's valid observations, grouped by camera, sorted by grid cell within a camera.
    observations: Vec<Observation>,
    /// `observations[camera_start[c]..camera_start[c + 1]]` are camera `c`'s.
    camera_start: Vec<usize>,
    /// `cell_start[grid_offset[c] + k]`: index of camera `c`'s first observation in a cell `>= k`
    /// (one more entry than cells, so a run of cells `k0..=k1` is `cell_start[k0]..cell_start[k1 + 1]`).
    cell_start: Vec<u32>,
    /// Start of each camera's grid in `cell_start` (one entry per camera, plus the end).
    grid_offset: Vec<usize>,
    /// Whether an accepted point took the observation.
    used: Vec<bool>,
    candidates: Vec<Candidate>,
    /// Candidates re-queued at a lower support by `accept` (a min-heap on rank).
    deferred: BinaryHeap<Reverse<(Rank, usize)>>,
    /// Scratch of `score_candidates`: the candidates' pixels in one camera (NaN = not visible).
    projected: Vec<Point2<f64>>,
    /// Observations of the point being solved.
    members: Vec<usize>,
    /// The previous `members` while `solve` tries a re-association.
    previous_members: Vec<usize>,
    /// `(camera, pixel)` of `members`, for the triangulation functions.
    member_pixels: Vec<(usize, Point2<f64>)>,
    /// Reprojection errors of `members`.
    errors: Vec<f64>,
    /// Members of the accepted points, concatenated; `accepted_members[accepted_ranges[k]]` are
    /// point `k`'s.
    accepted_members: Vec<usize>,
    /// See `accepted_members`.
    accepted_ranges: Vec<(usize, usize)>,
    /// Scratch of `accept_seeds`: `(x, seed index)` of the finite seeds, sorted.
    seed_order: Vec<(f64, u32)>,
    /// Scratch of `accept_seeds`: whether a seed is isolated.
    seed_isolated: Vec<bool>,
    /// Scratch of `accept_seeds`: per observation, how many isolated seeds have it within reach.
    claims: Vec<u16>,
}

impl Reconstructor {
    /// A reconstructor for a calibrated stage. Cameras with an index above `u16::MAX` are ignored
    /// (their points count as invalid).
    pub fn new(cameras: Vec<CameraModel>, params: ReconstructionParams) -> Self {
        let cache: Vec<CameraCache> = cameras.iter().map(CameraCache::new).collect();
        let mut grid_offset = vec![0];
        for c in &cache {
            grid_offset.push(grid_offset[grid_offset.len() - 1] + c.grid_cols * c.grid_rows + 1);
        }
        Self {
            cameras,
            cache,
            params,
            observations: Vec::new(),
            camera_start: Vec::new(),
            cell_start: vec![0; grid_offset[grid_offset.len() - 1]],
            grid_offset,
            used: Vec::new(),
            candidates: Vec::new(),
            projected: Vec::new(),
            deferred: BinaryHeap::new(),
            members: Vec::new(),
            previous_members: Vec::new(),
            member_pixels: Vec::new(),
            errors: Vec::new(),
            accepted_members: Vec::new(),
            accepted_ranges: Vec::new(),
            seed_order: Vec::new(),
            seed_isolated: Vec::new(),
            claims: Vec::new(),
        }
    }

    /// The stage's cameras.
    pub fn cameras(&self) -> &[CameraModel] {
        &self.cameras
    }

    /// The tuning in use.
    pub fn params(&self) -> &ReconstructionParams {
        &self.params
    }

    /// Reconstruct one frame. `points2d[c]` holds the unlabelled, distorted pixel centroids of camera
    /// `c` (empty, or missing from the end of the slice, when the camera saw nothing or dropped the
    /// frame). Non-finite and out-of-image points, and lists of cameras beyond the stage, are
    /// ignored and counted in [`FrameStats::invalid_2d`]. Each 2D point contributes to at most one
    /// 3D point.
    pub fn reconstruct(&mut self, points2d: &[Vec<Point2<f64>>]) -> (Vec<Point3D>, FrameStats) {
        self.reconstruct_seeded(points2d, &[])
    }

    /// As [`Reconstructor::reconstruct`], seeded: each seed (a predicted marker position, world
    /// metres; the live pipeline passes its tracks' predictions) first takes the points near its
    /// projections (see the module documentation), and the full search runs on the rest. Ignored
    /// when [`ReconstructionParams::seed_from_tracks`] is off. The points grown from seeds come first,
    /// in seed order, with [`Point3D::seed`] set.
    pub fn reconstruct_seeded(
        &mut self,
        points2d: &[Vec<Point2<f64>>],
        seeds: &[Point3<f64>],
    ) -> (Vec<Point3D>, FrameStats) {
        let mut stats = FrameStats::default();
        self.collect_observations(points2d, &mut stats);
        self.accepted_members.clear();
        self.accepted_ranges.clear();
        let mut points = Vec::new();
        if self.params.seed_from_tracks {
            self.accept_seeds(seeds, &mut points, &mut stats);
        }
        self.generate_candidates();
        stats.candidates = self.candidates.len();
        self.score_candidates();
        if self.params.seed_from_tracks {
            self.mark_near_seeds(seeds);
        }
        self.candidates.sort_unstable_by_key(Candidate::rank);
        self.accept(&mut points, &mut stats);
        stats.accepted = points.len();
        stats.unused_2d = self.used.iter().filter(|used| !**used).count();
        (points, stats)
    }

    /// Stage 1: validate and undistort every 2D point; group by camera, index by grid cell.
    fn collect_observations(&mut self, points2d: &[Vec<Point2<f64>>], stats: &mut FrameStats) {
        self.observations.clear();
        self.camera_start.clear();
        let n = self.cameras.len();
        for (c, (camera, cache)) in self.cameras.iter().zip(&self.cache).enumerate() {
            let start = self.observations.len();
            self.camera_start.push(start);
            if let Some(list) = points2d.get(c) {
                if let Ok(camera_index) = u16::try_from(c) {
                    for (i, pixel) in list.iter().enumerate() {
                        let Ok(index) = u32::try_from(i) else {
                            stats.invalid_2d += 1;
                            continue;
                        };
                        if self.observations.len() >= MAX_OBSERVATIONS {
                            stats.invalid_2d += 1;
                            continue;
                        }
                        if !(pixel.x.is_finite() && pixel.y.is_finite() && camera.in_image(pixel)) {
                            stats.invalid_2d += 1;
                            continue;
                        }
                        let (x, y) = camera.pixel_to_normalised(pixel);
                        let direction = cache.world_rotation * Vector3::new(x, y, 1.0);
                        if !direction.iter().all(|v| v.is_finite()) {
                            stats.invalid_2d += 1;
                            continue;
                        }
                        let ray = Ray { origin: cache.center, direction: Unit::new_normalize(direction) };
                        let cell = cache.cell(pixel);
                        self.observations.push(Observation { pixel: *pixel, ray, camera: camera_index, index, cell });
                    }
                } else {
                    stats.invalid_2d += list.len();
                }
            }
            let list = &mut self.observations[start..];
            list.sort_unstable_by_key(|o| (o.cell, o.index));
            let grid = &mut self.cell_start[self.grid_offset[c]..self.grid_offset[c + 1]];
            let mut filled = 0; // grid[..filled] is final
            for (i, o) in list.iter().enumerate() {
                let cell = o.cell as usize;
                if cell >= filled {
                    grid[filled..=cell].fill((start + i) as u32);
                    filled = cell + 1;
                }
            }
            grid[filled..].fill((start + list.len()) as u32);
        }
        self.camera_start.push(self.observations.len());
        stats.invalid_2d += points2d.iter().skip(n).map(Vec::len).sum::<usize>();
        self.used.clear();
        self.used.resize(self.observations.len(), false);
    }

    /// Before stage 2: the seeds take their points (see the module documentation).
    fn accept_seeds(&mut self, seeds: &[Point3<f64>], points: &mut Vec<Point3D>, stats: &mut FrameStats) {
        self.seed_order.clear();
        if seeds.is_empty() || self.observations.is_empty() {
            stats.seeds_unused += seeds.len();
            return;
        }
        // Isolation: sweep the seeds in x order.
        self.seed_order.clear();
        self.seed_isolated.clear();
        self.seed_isolated.resize(seeds.len(), false);
        for (i, s) in seeds.iter().enumerate() {
            if s.coords.iter().all(|v| v.is_finite()) {
                if let Ok(i) = u32::try_from(i) {
                    self.seed_order.push((s.x, i));
                    self.seed_isolated[i as usize] = true;
                }
            }
        }
        self.seed_order.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let r2 = SEED_ISOLATION_M * SEED_ISOLATION_M;
        for (k, &(x, i)) in self.seed_order.iter().enumerate() {
            for &(xj, j) in &self.seed_order[k + 1..] {
                if xj - x > SEED_ISOLATION_M {
                    break;
                }
                if (seeds[i as usize] - seeds[j as usize]).norm_squared() < r2 {
                    self.seed_isolated[i as usize] = false;
                    self.seed_isolated[j as usize] = false;
                }
            }
        }
        let gate_px = self.params.max_reprojection_px;
        let (radius, r2) = (2.0 * gate_px, 4.0 * gate_px * gate_px);
        // Claims: every observation within the gather radius of an isolated seed's projection.
        self.claims.clear();
        self.claims.resize(self.observations.len(), 0);
        for (i, seed) in seeds.iter().enumerate() {
            if !self.seed_isolated[i] {
                continue;
            }
            for c in 0..self.cameras.len() {
                let Some(pixel) = self.project_visible(c, seed) else { continue };
                let grid = &self.cell_start[self.grid_offset[c]..self.grid_offset[c + 1]];
                let (observations, claims) = (&self.observations, &mut self.claims);
                for_each_near(grid, &self.cache[c], &self.cameras[c], &pixel, radius, |index| {
                    if (observations[index].pixel - pixel).norm_squared() <= r2 {
                        claims[index] = claims[index].saturating_add(1);
                    }
                    false
                });
            }
        }
        let min_rays = SEED_MIN_RAYS.max(self.params.min_cameras);
        for (i, seed) in seeds.iter().enumerate() {
            if !self.seed_isolated[i] {
                stats.seeds_unused += 1;
                continue;
            }
            self.members.clear();
            let gathered = self.gather(seed, radius);
            if gathered < min_rays || self.members.iter().any(|&m| self.claims[m] > 1) {
                stats.seeds_unused += 1;
                continue;
            }
            match self.fit_gathered().filter(|_| self.members.len() >= min_rays) {
                Some((position, residual_px)) => {
                    let mut point = self.commit(position, residual_px);
                    point.seed = u32::try_from(i).ok();
                    points.push(point);
                    let end = self.accepted_members.len();
                    self.accepted_ranges.push((end - self.members.len(), end));
                    stats.seeded += 1;
                }
                None => stats.seeds_unused += 1,
            }
        }
    }

    /// Stage 2: two-view candidates of every camera pair, from the points no seed took.
    fn generate_candidates(&mut self) {
        self.candidates.clear();
        let (gate, min_depth) = (self.params.max_ray_distance_m, self.params.min_depth_m);
        let gate2 = gate * gate;
        let n = self.cameras.len();
        for ca in 0..n {
            for cb in ca + 1..n {
                let w0 = self.cache[ca].center - self.cache[cb].center;
                let list_b = &self.observations[self.camera_start[cb]..self.camera_start[cb + 1]];
                for ia in self.camera_start[ca]..self.camera_start[ca + 1] {
                    if self.used[ia] {
                        continue;
                    }
                    let ray_a = &self.observations[ia].ray;
                    let da = ray_a.direction.into_inner();
                    // Prefilter on the line distance |w0 . (da x db)| / |da x db| without division:
                    // w0 . (da x db) = (w0 x da) . db and |da x db|^2 = 1 - (da . db)^2.
                    let u = w0.cross(&da);
                    let used_b = &self.used[self.camera_start[cb]..self.camera_start[cb + 1]];
                    for (k, (ob, &used)) in list_b.iter().zip(used_b).enumerate() {
                        if used {
                            continue;
                        }
                        let db = ob.ray.direction.into_inner();
                        let (t, cos) = (u.dot(&db), da.dot(&db));
                        if t * t > gate2 * (1.0 - cos * cos) {
                            continue;
                        }
                        let Some(cp) = closest_points(ray_a, &ob.ray) else { continue };
                        if cp.chord_m <= gate && cp.s_a > min_depth && cp.s_b > min_depth {
                            self.candidates.push(Candidate {
                                a: ia as u32,
                                b: (self.camera_start[cb] + k) as u32,
                                camera_a: ca as u16,
                                camera_b: cb as u16,
                                position: cp.midpoint,
                                chord_m: cp.chord_m,
                                support: 0,
                                near_seed: false,
                            });
                        }
                    }
                }
            }
        }
    }

    /// Mark the candidates near a seed (`seed_order`, the finite seeds sorted by x, is left by
    /// `accept_seeds`).
    fn mark_near_seeds(&mut self, seeds: &[Point3<f64>]) {
        if self.seed_order.is_empty() {
            return;
        }
        let r2 = SEED_MATCH_M * SEED_MATCH_M;
        for candidate in &mut self.candidates {
            let p = candidate.position;
            let from = self.seed_order.partition_point(|(x, _)| *x < p.x - SEED_MATCH_M);
            candidate.near_seed = self.seed_order[from..]
                .iter()
                .take_while(|(x, _)| *x <= p.x + SEED_MATCH_M)
                .any(|&(_, i)| (seeds[i as usize] - p).norm_squared() <= r2);
        }
    }

    /// Stage 3: count the other cameras with a 2D point near each candidate's projection.
    ///
    /// Camera by camera, all candidates are projected first and looked up second: the projections
    /// are long dependency chains free of data-dependent branches, so they overlap; the lookups'
    /// branches then only flush short chains when mispredicted (measurably faster than interleaving
    /// projection and lookup per candidate).
    fn score_candidates(&mut self) {
        let radius = 2.0 * self.params.max_reprojection_px;
        let nan = Point2::new(f64::NAN, f64::NAN);
        for c in 0..self.cameras.len() {
            if self.camera_start[c] == self.camera_start[c + 1] {
                continue;
            }
            let (cache, camera) = (&self.cache[c], &self.cameras[c]);
            let min_depth = self.params.min_depth_m;
            self.projected.clear();
            self.projected.extend(self.candidates.iter().map(|candidate| {
                let own = usize::from(candidate.camera_a) == c || usize::from(candidate.camera_b) == c;
                let pixel = if own { None } else { project_visible(cache, camera, min_depth, &candidate.position) };
                pixel.unwrap_or(nan)
            }));
            for (candidate, pixel) in self.candidates.iter_mut().zip(&self.projected) {
                // A NaN pixel fails the image-bounds test inside `any_within`.
                if any_within(
                    &self.observations,
                    &self.used,
                    &self.cell_start[self.grid_offset[c]..self.grid_offset[c + 1]],
                    cache,
                    camera,
                    pixel,
                    radius,
                ) {
                    candidate.support += 1;
                }
            }
        }
    }

    /// Stage 4: greedy acceptance in rank order (the candidates are sorted by [`Candidate::rank`]).
    ///
    /// Support is an upper bound on a candidate's worth: the points that supported it may not fit
    /// once it is solved (a ghost next to a real marker borrows that marker's support). A solution
    /// left with fewer supporting cameras than its rank claimed is not accepted but re-queued at its
    /// actual support, so the candidates it would have robbed go first. Before the first unsupported
    /// (two-view) candidate, the points accepted so far grow by the unused points that fit them.
    fn accept(&mut self, points: &mut Vec<Point3D>, stats: &mut FrameStats) {
        self.deferred.clear();
        let mut next = 0;
        let mut grown = false;
        loop {
            let from_deferred = match (self.candidates.get(next), self.deferred.peek()) {
                (None, None) => break,
                (Some(_), None) => false,
                (None, Some(_)) => true,
                (Some(c), Some(Reverse((rank, _)))) => *rank < c.rank(),
            };
            let k = if from_deferred {
                let Some(Reverse((_, k))) = self.deferred.pop() else { break };
                k
            } else {
                next += 1;
                next - 1
            };
            let candidate = self.candidates[k];
            if candidate.support == 0 && !grown {
                grown = true;
                self.grow_accepted(points);
            }
            if self.used[candidate.a as usize] || self.used[candidate.b as usize] {
                continue;
            }
            let Some((position, residual_px)) = self.solve(&candidate) else {
                stats.rejected_residual += 1;
                continue;
            };
            let support = self.members.len().saturating_sub(2) as u32;
            if support < candidate.support {
                self.candidates[k].support = support;
                self.deferred.push(Reverse((self.candidates[k].rank(), k)));
                continue;
            }
            points.push(self.commit(position, residual_px));
            let end = self.accepted_members.len();
            self.accepted_ranges.push((end - self.members.len(), end));
        }
    }

    /// One candidate: gather, triangulate, shed outliers, re-associate. Leaves the rays in `members`
    /// and returns position and RMS residual, or `None` if too few rays survive.
    fn solve(&mut self, candidate: &Candidate) -> Option<(Point3<f64>, f64)> {
        let gate_px = self.params.max_reprojection_px;
        self.members.clear();
        self.members.push(candidate.a as usize);
        self.members.push(candidate.b as usize);
        self.gather(&candidate.position, 2.0 * gate_px);
        self.fit_gathered()
    }

    /// Fit the gathered `members` (shedding outliers), then re-associate at the refined point; see
    /// [`Reconstructor::solve`].
    fn fit_gathered(&mut self) -> Option<(Point3<f64>, f64)> {
        let first = self.fit_members(true)?;
        // Gathering at the two-view midpoint can pick a neighbouring marker's point over the right one
        // (or miss a camera); the refined point tells them apart. Keep the new fit unless it lost rays.
        if self.reassociate(&first.0) {
            let rays = self.previous_members.len();
            if let Some(fit) = self.fit_members(true).filter(|_| self.members.len() >= rays) {
                return Some(fit);
            }
            std::mem::swap(&mut self.members, &mut self.previous_members);
        }
        Some(first)
    }

    /// Replace `members` by the nearest unused point within `max_reprojection_px` of `position`'s
    /// projection in every camera, keeping the old set in `previous_members`. Returns whether the set
    /// changed. Every current member is within the gate of `position` (fitted), so each camera keeps
    /// its member or swaps it for a nearer point, and cameras may join.
    fn reassociate(&mut self, position: &Point3<f64>) -> bool {
        let gate_px = self.params.max_reprojection_px;
        self.previous_members.clear();
        for c in 0..self.cameras.len() {
            if self.camera_start[c] == self.camera_start[c + 1] {
                continue;
            }
            let Some(pixel) = self.project_visible(c, position) else { continue };
            if let Some(m) = self.nearest(c, &pixel, gate_px, true) {
                self.previous_members.push(m);
            }
        }
        // Both lists are in camera order once sorted (observations are grouped by camera).
        self.members.sort_unstable();
        std::mem::swap(&mut self.members, &mut self.previous_members);
        self.members != self.previous_members
    }

    /// Give the points accepted so far any unused 2D points of the cameras they lack that reproject
    /// within the gate (all rays must then still fit, or the point stays as it was).
    fn grow_accepted(&mut self, points: &mut [Point3D]) {
        let gate_px = self.params.max_reprojection_px;
        for (k, point) in points.iter_mut().enumerate() {
            let Some(&(start, end)) = self.accepted_ranges.get(k) else { break };
            self.members.clear();
            self.members.extend_from_slice(&self.accepted_members[start..end]);
            if self.gather(&point.position, gate_px) == 0 {
                continue;
            }
            if let Some((position, residual_px)) = self.fit_members(false) {
                *point = self.commit(position, residual_px);
                self.accepted_ranges[k] =
                    (self.accepted_members.len() - self.members.len(), self.accepted_members.len());
            }
        }
    }

    /// Triangulate `members` (N-view least squares, then Gauss-Newton) and check every ray: in front
    /// of its camera beyond `min_depth_m` and within `max_reprojection_px`. With `shed`, drop the
    /// worst ray and solve again until all pass; without, fail at the first failing fit. `None` when
    /// fewer than `min_cameras` rays remain.
    fn fit_members(&mut self, shed: bool) -> Option<(Point3<f64>, f64)> {
        let gate_px = self.params.max_reprojection_px;
        let min_rays = self.params.min_cameras.max(2);
        loop {
            if self.members.len() < min_rays {
                return None;
            }
            let observations = &self.observations;
            let linear = triangulate_iter(self.members.iter().map(|&m| &observations[m].ray))?;
            self.member_pixels.clear();
            self.member_pixels
                .extend(self.members.iter().map(|&m| (observations[m].camera as usize, observations[m].pixel)));
            let position = refine_reprojection(&self.cameras, &self.member_pixels, &linear);
            let residual_px = reprojection_errors_px(&self.cameras, &self.member_pixels, &position, &mut self.errors);
            let mut worst = (0, 0.0f64);
            for (k, (error, &m)) in self.errors.iter().zip(&self.members).enumerate() {
                let ray = &observations[m].ray;
                let in_front = (position - ray.origin).dot(&ray.direction) > self.params.min_depth_m;
                let error = if in_front && error.is_finite() { *error } else { f64::INFINITY };
                if error > worst.1 {
                    worst = (k, error);
                }
            }
            if worst.1 <= gate_px {
                return Some((position, residual_px));
            }
            if !shed {
                return None;
            }
            self.members.swap_remove(worst.0);
        }
    }

    /// Mark `members` used, append them to `accepted_members` (the caller records the range), and
    /// build the point.
    fn commit(&mut self, position: Point3<f64>, residual_px: f64) -> Point3D {
        self.members.sort_unstable(); // observation order is camera order
        self.accepted_members.extend_from_slice(&self.members);
        let mut camera_mask = 0u64;
        let mut observations = Vec::with_capacity(self.members.len());
        for &m in &self.members {
            self.used[m] = true;
            let o = &self.observations[m];
            camera_mask |= 1u64.checked_shl(u32::from(o.camera)).unwrap_or(0);
            observations.push((o.camera, o.index));
        }
        Point3D { position, residual_px, camera_mask, seed: None, observations }
    }

    /// Add to `members` the nearest unused point within `radius_px` of `position`'s projection in
    /// every camera not yet among them; returns how many were added.
    fn gather(&mut self, position: &Point3<f64>, radius_px: f64) -> usize {
        let before = self.members.len();
        for c in 0..self.cameras.len() {
            if self.camera_start[c] == self.camera_start[c + 1]
                || self.members.iter().any(|&m| self.observations[m].camera as usize == c)
            {
                continue;
            }
            let Some(pixel) = self.project_visible(c, position) else { continue };
            if let Some(m) = self.nearest(c, &pixel, radius_px, true) {
                self.members.push(m);
            }
        }
        self.members.len() - before
    }

    /// Project into camera `c` if the point is in front (beyond `min_depth_m`) and within the field
    /// of view.
    #[inline]
    fn project_visible(&self, c: usize, p: &Point3<f64>) -> Option<Point2<f64>> {
        project_visible(&self.cache[c], &self.cameras[c], self.params.min_depth_m, p)
    }

    /// The observation of camera `c` nearest to `pixel` within `radius_px` (optionally unused only).
    #[inline]
    fn nearest(&self, c: usize, pixel: &Point2<f64>, radius_px: f64, unused_only: bool) -> Option<usize> {
        let grid = &self.cell_start[self.grid_offset[c]..self.grid_offset[c + 1]];
        let mut best = None;
        let mut best_d2 = radius_px * radius_px;
        for_each_near(grid, &self.cache[c], &self.cameras[c], pixel, radius_px, |index| {
            let d2 = (self.observations[index].pixel - pixel).norm_squared();
            if d2 <= best_d2 && !(unused_only && self.used[index]) {
                best = Some(index);
                best_d2 = d2;
            }
            false
        });
        best
    }
}

/// [`Reconstructor::project_visible`] on one camera's parts.
#[inline]
fn project_visible(
    cache: &CameraCache,
    camera: &CameraModel,
    min_depth_m: f64,
    p: &Point3<f64>,
) -> Option<Point2<f64>> {
    let pc = cache.rotation * p.coords + cache.translation;
    if pc.z.is_nan() || pc.z <= min_depth_m {
        return None;
    }
    let iz = 1.0 / pc.z;
    let (x, y) = (pc.x * iz, pc.y * iz);
    if x * x + y * y > cache.max_r2 {
        return None;
    }
    let (xd, yd) = camera.distortion.distort(x, y);
    Some(camera.to_pixel(xd, yd))
}

/// Call `visit` with the index of every observation in the grid cells (of one camera: `grid` is its
/// slice of `cell_start`) that cover the square of half-side `radius_px` around `pixel`, until it
/// returns `true`; returns whether it did. Visits nothing when the square misses the image (or the
/// pixel is NaN).
#[inline]
fn for_each_near(
    grid: &[u32],
    cache: &CameraCache,
    camera: &CameraModel,
    pixel: &Point2<f64>,
    radius_px: f64,
    mut visit: impl FnMut(usize) -> bool,
) -> bool {
    let (lo_x, hi_x, lo_y, hi_y) = (pixel.x - radius_px, pixel.x + radius_px, pixel.y - radius_px, pixel.y + radius_px);
    // Also rejects a NaN pixel (every comparison with NaN is false).
    let in_reach =
        hi_x >= -0.5 && hi_y >= -0.5 && lo_x <= camera.width as f64 - 0.5 && lo_y <= camera.height as f64 - 0.5;
    if !in_reach {
        return false;
    }
    let (col0, col1) =
        (CameraCache::cell_coordinate(lo_x, cache.grid_cols), CameraCache::cell_coordinate(hi_x, cache.grid_cols));
    let (row0, row1) =
        (CameraCache::cell_coordinate(lo_y, cache.grid_rows), CameraCache::cell_coordinate(hi_y, cache.grid_rows));
    // Cells col0..=col1 of a row are consecutive in cell order: one index range per row.
    for row in row0..=row1 {
        let base = row * cache.grid_cols;
        for index in grid[base + col0] as usize..grid[base + col1 + 1] as usize {
            if visit(index) {
                return true;
            }
        }
    }
    false
}

/// Whether any unused one of `observations` in the cells of `grid` lies within `radius_px` of `pixel`.
#[inline]
fn any_within(
    observations: &[Observation],
    used: &[bool],
    grid: &[u32],
    cache: &CameraCache,
    camera: &CameraModel,
    pixel: &Point2<f64>,
    radius_px: f64,
) -> bool {
    let r2 = radius_px * radius_px;
    for_each_near(grid, cache, camera, pixel, radius_px, |index| {
        !used[index] && (observations[index].pixel - pixel).norm_squared() <= r2
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reconstruct::test_stage::ring_cameras;
    use nalgebra::Vector2;
    use rand::seq::SliceRandom;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};
    use rand_pcg::Pcg64;
    use std::collections::HashSet;

    /// One synthetic frame with ground truth.
    struct Frame {
        markers: Vec<Point3<f64>>,
        /// Number of cameras that observed each marker.
        seen_by: Vec<usize>,
        points2d: Vec<Vec<Point2<f64>>>,
        /// `labels[c][i]`: the marker of `points2d[c][i]`, `None` for a false blob.
        labels: Vec<Vec<Option<usize>>>,
    }

    /// `n_markers` random markers (>= 2 cm apart) in a 1.2 m cube around (x, y, 1.0) with x, y
    /// uniform in +-1 m; each marker is seen by each camera with a per-marker probability uniform in
    /// `visibility` (occlusion), by at least 2 cameras; 0.3 px Gaussian noise per axis; 0 to
    /// `max_false` false blobs per camera uniform over the image; every camera's list shuffled.
    fn synth_frame(
        rng: &mut Pcg64,
        cams: &[CameraModel],
        n_markers: usize,
        visibility: (f64, f64),
        max_false: usize,
    ) -> Frame {
        let noise = Normal::new(0.0, 0.3).unwrap();
        let centre = Point3::new(rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0), 1.0);
        let mut markers: Vec<Point3<f64>> = Vec::new();
        while markers.len() < n_markers {
            let p = centre + Vector3::new(rng.gen_range(-0.6..0.6), rng.gen_range(-0.6..0.6), rng.gen_range(-0.6..0.6));
            if markers.iter().all(|m| (m - p).norm() > 0.02) {
                markers.push(p);
            }
        }
        let mut lists: Vec<Vec<(Point2<f64>, Option<usize>)>> = vec![Vec::new(); cams.len()];
        let mut seen_by = Vec::new();
        for (k, m) in markers.iter().enumerate() {
            let p_visible = rng.gen_range(visibility.0..visibility.1);
            let mut visible: Vec<usize> = (0..cams.len()).filter(|_| rng.gen_bool(p_visible)).collect();
            while visible.len() < 2 {
                let c = rng.gen_range(0..cams.len());
                if !visible.contains(&c) {
                    visible.push(c);
                }
            }
            let mut count = 0;
            for c in visible {
                let Some(px) = cams[c].project(m) else { continue };
                let px = px + Vector2::new(noise.sample(rng), noise.sample(rng));
                if cams[c].in_image(&px) {
                    lists[c].push((px, Some(k)));
                    count += 1;
                }
            }
            seen_by.push(count);
        }
        for (cam, list) in cams.iter().zip(&mut lists) {
            for _ in 0..rng.gen_range(0..=max_false) {
                let blob = Point2::new(
                    rng.gen_range(-0.5..cam.width as f64 - 0.5),
                    rng.gen_range(-0.5..cam.height as f64 - 0.5),
                );
                list.push((blob, None));
            }
            list.shuffle(rng);
        }
        let points2d = lists.iter().map(|l| l.iter().map(|(p, _)| *p).collect()).collect();
        let labels = lists.iter().map(|l| l.iter().map(|(_, m)| *m).collect()).collect();
        Frame { markers, seen_by, points2d, labels }
    }

    /// Index of and distance to the marker nearest to `p`.
    fn nearest_marker(markers: &[Point3<f64>], p: &Point3<f64>) -> (usize, f64) {
        markers
            .iter()
            .map(|m| (m - p).norm())
            .enumerate()
            .fold((0, f64::INFINITY), |b, x| if x.1 < b.1 { x } else { b })
    }

    /// Expected squared 3D error (trace of the Cramer-Rao covariance) of a point at `p` seen by
    /// `cameras` with `sigma_px` isotropic pixel noise.
    fn cramer_rao_m2(
        cams: &[CameraModel],
        cameras: impl Iterator<Item = usize>,
        p: &Point3<f64>,
        sigma_px: f64,
    ) -> f64 {
        let mut info = nalgebra::Matrix3::zeros();
        for c in cameras {
            let (_, j) = crate::reconstruct::triangulate::project_with_jacobian(&cams[c], p).unwrap();
            info += j.transpose() * j;
        }
        info.try_inverse().map_or(f64::INFINITY, |cov| cov.trace() * sigma_px * sigma_px)
    }

    /// Totals over the frames of [`synthetic_stage_200_frames`] for one parameter set.
    #[derive(Default, Debug)]
    struct StageTotals {
        wanted3: usize,
        found3: usize,
        wanted2: usize,
        found2: usize,
        sum_sq: f64,
        sum_crb: f64,
        matched: usize,
        ghosts: usize,
        /// Ghosts holding a 2D point of a marker seen by >= 3 cameras.
        ghosts_stealing: usize,
        total: usize,
        rejected: usize,
    }

    fn score_frame(frame: &Frame, cams: &[CameraModel], rec: &mut Reconstructor, t: &mut StageTotals) {
        score_seeded(frame, cams, rec, &[], t);
    }

    fn score_seeded(
        frame: &Frame,
        cams: &[CameraModel],
        rec: &mut Reconstructor,
        seeds: &[Point3<f64>],
        t: &mut StageTotals,
    ) -> (Vec<Point3D>, FrameStats) {
        let (points, stats) = rec.reconstruct_seeded(&frame.points2d, seeds);
        // (a) each 2D point used at most once; bookkeeping consistent.
        let mut used = HashSet::new();
        for p in &points {
            assert!(p.observations.len() >= rec.params().min_cameras.max(2));
            assert!(p.residual_px <= rec.params().max_reprojection_px);
            assert_eq!(p.camera_mask.count_ones() as usize, p.observations.len());
            for &(c, i) in &p.observations {
                assert!((i as usize) < frame.points2d[c as usize].len());
                assert!(p.camera_mask & (1 << c) != 0);
                assert!(used.insert((c, i)), "2D point ({c}, {i}) used twice");
            }
        }
        let total_2d: usize = frame.points2d.iter().map(Vec::len).sum();
        assert_eq!(stats.accepted, points.len());
        assert_eq!(stats.invalid_2d, 0);
        assert_eq!(stats.unused_2d + used.len(), total_2d);
        t.rejected += stats.rejected_residual;
        // (b) recall.
        for (m, seen) in frame.markers.iter().zip(&frame.seen_by) {
            let found = points.iter().any(|p| (p.position - m).norm() < 0.005);
            if *seen >= 3 {
                t.wanted3 += 1;
                t.found3 += usize::from(found);
            } else if *seen == 2 {
                t.wanted2 += 1;
                t.found2 += usize::from(found);
            }
        }
        // (c), (d) accuracy and ghosts.
        for p in &points {
            let (k, d) = nearest_marker(&frame.markers, &p.position);
            if d < 0.005 {
                t.sum_sq += d * d;
                let cameras = p.observations.iter().map(|&(c, _)| c as usize);
                t.sum_crb += cramer_rao_m2(cams, cameras, &frame.markers[k], 0.3);
                t.matched += 1;
            } else if d > 0.010 {
                t.ghosts += 1;
                let stealing = p
                    .observations
                    .iter()
                    .any(|&(c, i)| frame.labels[c as usize][i as usize].is_some_and(|m| frame.seen_by[m] >= 3));
                t.ghosts_stealing += usize::from(stealing);
            }
        }
        t.total += points.len();
        (points, stats)
    }

    /// The main synthetic-stage test: 200 frames of 45 markers (visibility per marker and camera
    /// 0.3-0.95: on average ~5 cameras, ~12 % of markers by only 2), 0-3 false blobs per camera,
    /// 8 cameras. Run with the default parameters and with `min_cameras = 3`.
    ///
    /// Bounds (defaults unless said):
    /// - (a) every 2D point used at most once (checked per frame).
    /// - (b) >= 97 % of the markers seen by >= 3 cameras reconstructed within 5 mm (all of them are
    ///   findable: support ranking puts them before every unsupported ghost).
    /// - (c) 3D RMS error of the points within 5 mm of a marker below 1.25 x the Cramer-Rao bound of
    ///   their own camera sets (the best any unbiased estimator can do with 0.3 px noise, computed
    ///   from the projection Jacobians at the true marker; the sample of ~9000 points pins the RMS to
    ///   ~1 %, so the 25 % margin is for gating and association effects), and below 2 mm absolute.
    ///   Per ray, 0.3 px at 4.5 m and f = 1100 px is 1.23 mm; N rays around the ring give about
    ///   `1.23 mm x sqrt(5 / N)` (see `triangulate::n_view_accuracy_on_a_ring_of_eight`): ~1.2 mm
    ///   for the ~5 cameras of a typical marker here, ~2 mm for 2-camera points.
    /// - (d) ghosts (points further than 10 mm from every marker): with `min_cameras = 2`, false
    ///   blobs (~12 per frame) pair up two-view whenever their rays cross within 8 mm, which no
    ///   two-view method can tell from a real 2-camera marker; these stay below 1.5 % of the output
    ///   (0.7 per frame; measured 0.8 %). Ghosts that hold a point of a marker seen by >= 3 cameras
    ///   (i.e. that beat a better-supported marker) stay below 0.05 % (measured: none). With
    ///   `min_cameras = 3`, ghosts need a third chance coincidence: below 0.1 % of the output.
    #[test]
    fn synthetic_stage_200_frames() {
        let cams = ring_cameras(8);
        let mut rec2 = Reconstructor::new(cams.clone(), ReconstructionParams::default());
        let params3 = ReconstructionParams { min_cameras: 3, ..Default::default() };
        let mut rec3 = Reconstructor::new(cams.clone(), params3);
        let mut rng = Pcg64::seed_from_u64(2024);
        let (mut t2, mut t3) = (StageTotals::default(), StageTotals::default());
        for _ in 0..200 {
            let frame = synth_frame(&mut rng, &cams, 45, (0.3, 0.95), 3);
            score_frame(&frame, &cams, &mut rec2, &mut t2);
            score_frame(&frame, &cams, &mut rec3, &mut t3);
        }
        for (name, t) in [("min-cameras 2", &t2), ("min-cameras 3", &t3)] {
            let recall3 = t.found3 as f64 / t.wanted3 as f64;
            let recall2 = t.found2 as f64 / t.wanted2.max(1) as f64;
            let rms_mm = (t.sum_sq / t.matched as f64).sqrt() * 1e3;
            let crb_mm = (t.sum_crb / t.matched as f64).sqrt() * 1e3;
            println!(
                "stage {name}: recall >=3 cams {recall3:.4} ({}/{}), 2 cams {recall2:.4} ({}/{}); 3D RMS {rms_mm:.3} mm \
                 (Cramer-Rao {crb_mm:.3} mm, {} points); ghosts {} ({} stealing) of {}; rejected {}",
                t.found3, t.wanted3, t.found2, t.wanted2, t.matched, t.ghosts, t.ghosts_stealing, t.total, t.rejected
            );
            assert!(recall3 >= 0.97, "{name}: recall {recall3}");
            assert!(rms_mm < 1.25 * crb_mm && rms_mm < 2.0, "{name}: 3D RMS {rms_mm} mm vs Cramer-Rao {crb_mm} mm");
            assert!(t.ghosts_stealing as f64 <= 0.0005 * t.total as f64, "{name}: {t:?}");
        }
        assert!(t2.ghosts as f64 <= 0.015 * t2.total as f64, "{t2:?}");
        assert!(t3.ghosts as f64 <= 0.001 * t3.total as f64, "{t3:?}");
    }

    /// Seeded from the tracks: the synthetic stage of [`synthetic_stage_200_frames`], with a seed at
    /// every marker (its true position plus 2 mm of Gaussian error per axis, about what a g-h-k
    /// prediction misses by at 120 Hz) and 5 seeds at random places with no marker. The output must
    /// meet the same bounds as the full search ((a) to (d)). The seeds must take at least 88 % of the
    /// markers 4 cm from any other and seen by >= 4 cameras (measured 91.2 %: 45 markers in a 1.2 m
    /// cube often put another marker's point within reach of a projection in some camera, and such a
    /// seed is left to the full search). No seeded point may lie 10 mm or more from every marker (the
    /// ghost threshold of the stage tests), at most 0.2 % 5-10 mm (measured 1 in 7177). With the seeds turned off in the params, the same
    /// frames give exactly the unseeded output.
    #[test]
    fn seeded_from_predictions() {
        let cams = ring_cameras(8);
        let mut seeded = Reconstructor::new(cams.clone(), ReconstructionParams::default());
        let off = ReconstructionParams { seed_from_tracks: false, ..Default::default() };
        let mut ignored = Reconstructor::new(cams.clone(), off);
        let mut plain = Reconstructor::new(cams.clone(), ReconstructionParams::default());
        let mut rng = Pcg64::seed_from_u64(31);
        let err = Normal::new(0.0, 0.002).unwrap();
        let mut t = StageTotals::default();
        let (mut wanted, mut taken, mut seeded_points, mut off_5mm) = (0usize, 0usize, 0usize, 0usize);
        for _ in 0..200 {
            let frame = synth_frame(&mut rng, &cams, 45, (0.3, 0.95), 3);
            let mut seeds: Vec<Point3<f64>> = frame
                .markers
                .iter()
                .map(|m| m + Vector3::new(err.sample(&mut rng), err.sample(&mut rng), err.sample(&mut rng)))
                .collect();
            for _ in 0..5 {
                seeds.push(Point3::new(rng.gen_range(-2.0..2.0), rng.gen_range(-2.0..2.0), rng.gen_range(0.0..2.0)));
            }
            let (points, stats) = score_seeded(&frame, &cams, &mut seeded, &seeds, &mut t);
            assert_eq!(stats.seeded + stats.seeds_unused, seeds.len());
            for p in points.iter().filter(|p| p.seed.is_some()) {
                seeded_points += 1;
                let (_, d) = nearest_marker(&frame.markers, &p.position);
                // 10 mm: the stage tests' ghost threshold; 5-10 mm happens on poor 3-ray geometry.
                assert!(
                    d < 0.010,
                    "a seeded point {d} m from every marker: seed {:?} of {} markers, {} rays, residual {} px, seen_by {:?}",
                    p.seed,
                    frame.markers.len(),
                    p.observations.len(),
                    p.residual_px,
                    p.seed.and_then(|s| frame.seen_by.get(s as usize))
                );
                off_5mm += usize::from(d >= 0.005);
            }
            for (k, m) in frame.markers.iter().enumerate() {
                let isolated = frame.markers.iter().all(|o| o == m || (o - m).norm() >= SEED_ISOLATION_M + 0.01);
                if isolated && frame.seen_by[k] >= 4 {
                    wanted += 1;
                    taken += usize::from(points.iter().any(|p| p.seed == Some(k as u32)));
                }
            }
            let (a, _) = ignored.reconstruct_seeded(&frame.points2d, &seeds);
            let (b, _) = plain.reconstruct(&frame.points2d);
            assert_eq!(a, b, "seeds given but turned off");
        }
        let recall3 = t.found3 as f64 / t.wanted3 as f64;
        let rms_mm = (t.sum_sq / t.matched as f64).sqrt() * 1e3;
        let crb_mm = (t.sum_crb / t.matched as f64).sqrt() * 1e3;
        let take = taken as f64 / wanted as f64;
        println!(
            "seeded: recall >=3 cams {recall3:.4}; 3D RMS {rms_mm:.3} mm (Cramer-Rao {crb_mm:.3} mm); ghosts {} of {}; \
             isolated 4+-camera markers taken by their seed {take:.4} ({taken}/{wanted}); {seeded_points} seeded points, \
             {off_5mm} of them 5-10 mm from the marker",
            t.ghosts, t.total
        );
        assert!(recall3 >= 0.97, "recall {recall3}");
        assert!(rms_mm < 1.25 * crb_mm && rms_mm < 2.0, "3D RMS {rms_mm} mm vs Cramer-Rao {crb_mm} mm");
        assert!(t.ghosts_stealing as f64 <= 0.0005 * t.total as f64, "{t:?}");
        assert!(t.ghosts as f64 <= 0.015 * t.total as f64, "{t:?}");
        assert!(take >= 0.88, "seeds took {take} of the isolated markers");
        assert!(off_5mm as f64 <= 0.002 * seeded_points as f64, "{off_5mm} seeded points 5-10 mm off");
    }

    /// A ghost by construction: marker M1 lies on camera 0's ray through G = (0, 0, 1), marker M2 on
    /// camera 2's ray through G, so camera 0's image of M1 and camera 2's image of M2 back-project
    /// to rays crossing exactly at G (chord 0, as good as any real pair). Both markers are seen by all
    /// cameras; the ghost has no support elsewhere and must lose.
    #[test]
    fn constructed_ghost_loses_to_real_markers() {
        let cams = ring_cameras(8);
        let g = Point3::new(0.0, 0.0, 1.0);
        let m1 = g + (g - cams[0].center()).normalize() * 0.3;
        let m2 = g - (g - cams[2].center()).normalize() * 0.3;
        let points2d: Vec<Vec<Point2<f64>>> =
            cams.iter().map(|c| vec![c.project(&m1).unwrap(), c.project(&m2).unwrap()]).collect();
        let cp = closest_points(&cams[0].ray(&points2d[0][0]), &cams[2].ray(&points2d[2][1])).unwrap();
        assert!(cp.chord_m < 1e-9 && (cp.midpoint - g).norm() < 1e-9, "the ghost pair crosses at G");
        let mut rec = Reconstructor::new(cams, ReconstructionParams::default());
        let (points, stats) = rec.reconstruct(&points2d);
        assert_eq!(points.len(), 2, "{points:?}");
        for m in [m1, m2] {
            let p = points.iter().find(|p| (p.position - m).norm() < 1e-6).unwrap();
            assert_eq!(p.observations.len(), 8);
            assert_eq!(p.camera_mask, 0xff);
        }
        assert_eq!(stats.unused_2d, 0);
    }

    /// A marker M seen by two cameras only (0 and 2), camera 0's point 0.4 px off (noise), and a
    /// second point in camera 0 whose ray crosses camera 2's ray through M exactly, 0.25 m deeper: the
    /// ghost pair has chord 0, M's pair a few tenths of a millimetre. With no seed the ghost ranks first
    /// and takes camera 2's point; a seed near M (a track's prediction; two rays are too few for the
    /// seed to take them itself) ranks M's pair first.
    #[test]
    fn a_two_camera_marker_near_its_track_beats_a_tighter_ghost() {
        let cams = ring_cameras(8);
        let m = Point3::new(0.1, 0.0, 1.0);
        let g = m + (m - cams[2].center()).normalize() * 0.25;
        let mut points2d: Vec<Vec<Point2<f64>>> = vec![Vec::new(); cams.len()];
        points2d[0] = vec![cams[0].project(&m).unwrap() + Vector2::new(0.0, 0.4), cams[0].project(&g).unwrap()];
        points2d[2] = vec![cams[2].project(&m).unwrap()];
        let chord = |a: &Point2<f64>| closest_points(&cams[0].ray(a), &cams[2].ray(&points2d[2][0])).unwrap().chord_m;
        let (real, ghost) = (chord(&points2d[0][0]), chord(&points2d[0][1]));
        assert!(ghost < 1e-9 && real > 1e-4 && real < 0.008, "chords {real} {ghost}");
        let seed = [m + Vector3::new(0.002, -0.003, 0.001)];
        let mut rec = Reconstructor::new(cams.clone(), ReconstructionParams::default());
        let (unseeded, _) = rec.reconstruct(&points2d);
        assert_eq!(unseeded.len(), 1, "{unseeded:?}");
        assert!((unseeded[0].position - g).norm() < 1e-3, "without a seed the ghost wins: {unseeded:?}");
        let (seeded, stats) = rec.reconstruct_seeded(&points2d, &seed);
        assert_eq!((stats.seeded, stats.seeds_unused), (0, 1), "two rays: the seed itself takes nothing");
        assert_eq!(seeded.len(), 1, "{seeded:?}");
        assert!((seeded[0].position - m).norm() < 2e-3, "the seed's marker wins: {seeded:?}");
        assert_eq!(seeded[0].observations, vec![(0, 0), (2, 0)]);
        let params = ReconstructionParams { seed_from_tracks: false, ..ReconstructionParams::default() };
        let (off, _) = Reconstructor::new(cams, params).reconstruct_seeded(&points2d, &seed);
        assert!((off[0].position - g).norm() < 1e-3, "seeds are ignored when seeding is off: {off:?}");
    }

    /// (e) Hostile input: NaN, infinities, out-of-image points, empty lists, missing cameras, extra
    /// cameras, no cameras at all. Nothing panics and every ignored point is counted.
    #[test]
    fn hostile_input_is_counted_not_fatal() {
        let cams = ring_cameras(8);
        let mut rng = Pcg64::seed_from_u64(5);
        let frame = synth_frame(&mut rng, &cams, 20, (0.8, 1.0), 0);
        let mut rec = Reconstructor::new(cams.clone(), ReconstructionParams::default());
        let (clean, _) = rec.reconstruct(&frame.points2d);

        let mut dirty = frame.points2d.clone();
        let bad = [
            Point2::new(f64::NAN, 10.0),
            Point2::new(10.0, f64::NAN),
            Point2::new(f64::INFINITY, 10.0),
            Point2::new(-f64::INFINITY, f64::NEG_INFINITY),
            Point2::new(-0.6, 10.0),
            Point2::new(1279.6, 10.0),
            Point2::new(10.0, 1e300),
            Point2::new(-1e300, -1e300),
        ];
        for list in &mut dirty {
            list.extend_from_slice(&bad);
        }
        dirty.push(vec![Point2::new(1.0, 1.0); 3]); // a ninth camera the stage lacks
        let (points, stats) = rec.reconstruct(&dirty);
        assert_eq!(stats.invalid_2d, 8 * bad.len() + 3);
        assert_eq!(points.len(), clean.len());

        // Empty, missing and absent cameras.
        let (points, stats) = rec.reconstruct(&[]);
        assert!(points.is_empty() && stats == FrameStats::default());
        let (points, stats) = rec.reconstruct(&vec![Vec::new(); 8]);
        assert!(points.is_empty() && stats == FrameStats::default());
        let first_three = &frame.points2d[..3];
        let (points, stats) = rec.reconstruct(first_three);
        assert_eq!(stats.invalid_2d, 0);
        for p in &points {
            assert!(p.observations.iter().all(|&(c, _)| c < 3));
        }
        let mut gaps = frame.points2d.clone();
        gaps[1].clear();
        gaps[4].clear();
        let (points, _) = rec.reconstruct(&gaps);
        assert!(points.iter().all(|p| p.camera_mask & 0b1_0010 == 0));
        assert!(!points.is_empty());
        // One camera alone can reconstruct nothing.
        let (points, stats) = rec.reconstruct(&frame.points2d[..1]);
        assert!(points.is_empty() && stats.unused_2d == frame.points2d[0].len());

        let mut none = Reconstructor::new(Vec::new(), ReconstructionParams::default());
        let (points, stats) = none.reconstruct(&frame.points2d);
        assert!(points.is_empty());
        assert_eq!(stats.invalid_2d, frame.points2d.iter().map(Vec::len).sum::<usize>());
        assert!(none.cameras().is_empty());
    }

    /// Gates: a min_cameras above what is visible yields nothing; the residual gate holds.
    #[test]
    fn params_gate_the_output() {
        let cams = ring_cameras(8);
        let mut rng = Pcg64::seed_from_u64(9);
        let frame = synth_frame(&mut rng, &cams, 30, (0.3, 0.9), 2);
        let params = ReconstructionParams { min_cameras: 4, ..Default::default() };
        let mut rec = Reconstructor::new(cams.clone(), params);
        let (points, _) = rec.reconstruct(&frame.points2d);
        assert!(!points.is_empty() && points.iter().all(|p| p.observations.len() >= 4));
        let params = ReconstructionParams { min_cameras: 9, ..Default::default() };
        let (points, _) = Reconstructor::new(cams, params).reconstruct(&frame.points2d);
        assert!(points.is_empty());
    }

    #[test]
    fn params_serde_kebab_case_with_defaults() {
        let p: ReconstructionParams = toml::from_str("max-ray-distance-m = 0.01\nmin-cameras = 3\n").unwrap();
        assert_eq!(p.min_cameras, 3);
        assert!((p.max_ray_distance_m - 0.01).abs() < 1e-15);
        assert!((p.max_reprojection_px - 1.5).abs() < 1e-15 && (p.min_depth_m - 0.1).abs() < 1e-15);
        assert!(toml::from_str::<ReconstructionParams>("max_ray_distance_m = 0.01").is_err());
        assert!(toml::from_str::<ReconstructionParams>("bogus = 1").is_err());
        let back: ReconstructionParams = toml::from_str(&toml::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
    }

    /// Performance: 8 cameras x 45 markers (most seen by 5-8 cameras) + 0-3 false blobs per camera.
    /// Prints the mean and worst per-frame time and the per-stage means, each frame timed as the
    /// fastest of 5 passes (robust to a loaded machine). No assertion: machines differ; run in
    /// release.
    #[test]
    fn reconstruct_timing_8_cameras_45_markers() {
        use std::time::Instant;
        let cams = ring_cameras(8);
        let mut rng = Pcg64::seed_from_u64(77);
        let frames: Vec<Frame> = (0..300).map(|_| synth_frame(&mut rng, &cams, 45, (0.6, 1.0), 3)).collect();
        let mut rec = Reconstructor::new(cams, ReconstructionParams::default());
        for f in &frames[..20] {
            rec.reconstruct(&f.points2d);
        }
        // Per frame, the fastest of 5 passes (filters out preemption on a loaded machine).
        let n = frames.len() as f64;
        let mut best_frame = vec![f64::INFINITY; frames.len()];
        let (mut candidates, mut accepted) = (0usize, 0usize);
        for _ in 0..5 {
            (candidates, accepted) = (0, 0);
            for (f, best) in frames.iter().zip(&mut best_frame) {
                let t = Instant::now();
                let (points, stats) = rec.reconstruct(&f.points2d);
                *best = best.min(t.elapsed().as_secs_f64());
                candidates += stats.candidates;
                accepted += points.len();
            }
        }
        let best_mean = best_frame.iter().sum::<f64>() / n;
        let worst = best_frame.iter().fold(0.0f64, |a, b| a.max(*b));
        // Stage breakdown: the stages run by hand, then the acceptance as the remainder of a full call.
        let mut best = vec![[f64::INFINITY; 4]; frames.len()];
        for _ in 0..5 {
            for (f, best) in frames.iter().zip(&mut best) {
                let mut stats = FrameStats::default();
                let t0 = Instant::now();
                rec.collect_observations(&f.points2d, &mut stats);
                let t1 = Instant::now();
                rec.generate_candidates();
                let t2 = Instant::now();
                rec.score_candidates();
                let t3 = Instant::now();
                rec.reconstruct(&f.points2d);
                let t4 = Instant::now();
                let t = [t1 - t0, t2 - t1, t3 - t2, (t4 - t3).saturating_sub(t3 - t0)];
                for (b, t) in best.iter_mut().zip(t) {
                    *b = b.min(t.as_secs_f64());
                }
            }
        }
        let stage = |k: usize| best.iter().map(|b| b[k]).sum::<f64>() / n * 1e6;
        println!(
            "reconstruct timing: mean {:.1} us, worst frame {:.1} us (per frame the best of 5 passes); \
             {:.0} candidates, {:.1} points per frame; stages: observations {:.1}, candidates {:.1}, \
             support {:.1}, acceptance {:.1} us",
            best_mean * 1e6,
            worst * 1e6,
            candidates as f64 / n,
            accepted as f64 / n,
            stage(0),
            stage(1),
            stage(2),
            stage(3)
        );
    }
}
