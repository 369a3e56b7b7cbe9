//! Tracking: give each reconstructed 3D point a persistent id from frame to frame, through occlusion,
//! without swapping two markers that pass close.
//!
//! # Prediction
//!
//! Each track carries a position, velocity and acceleration estimate, updated by a critically damped
//! g-h-k (alpha-beta-gamma) filter of fading-memory parameter θ ([`TrackerParams::smoothing`]):
//! `g = 1 - θ³`, `h = 1.5 (1 - θ)² (1 + θ)`, `k = 0.5 (1 - θ)³` (E. Brookner, *Tracking and Kalman
//! Filtering Made Easy*, Wiley 1998, section 1.3: the g-h-k filter with the critically damped
//! gains). Velocity and acceleration are clamped to [`TrackerParams::max_speed_m_s`] and
//! [`TrackerParams::max_accel_m_s2`] (human markers reach about 10 m/s and 200 m/s² at the hands). A
//! track seen once has no velocity; a track seen again after a gap restarts its velocity from the two
//! observations around the gap and its acceleration from zero. Over a gap the prediction accelerates for
//! one frame period and then coasts at the velocity reached (a quadratic extrapolation of a noisy
//! acceleration estimate diverges within a few frames).
//!
//! # Gates
//!
//! A point can continue a track only within the track's gate around the prediction. The gate is the
//! set the marker can reach under the acceleration limit: `gate(τ) = gate_m + ½ a_max τ²` for a track
//! last seen `τ` seconds ago (one frame at 120 Hz and 200 m/s²: 1 cm + 6.9 mm), capped at
//! [`TrackerParams::max_gate_m`]; a track seen once (velocity unknown) uses the speed limit instead,
//! `gate_m + v_max τ`. A dormant track's gate therefore grows with its gap, as its prediction's
//! uncertainty does.
//!
//! # Assignment
//!
//! Points are assigned to tracks by optimal assignment (the Hungarian method on the gated cost
//! matrix, cost = squared distance to the prediction, a missed track costing its gate squared; split
//! into the connected components of the gating graph: [`assign::assign_gated`]), in a matching
//! cascade by the tracks' state, as in DeepSORT's cascade by time since the last update (N. Wojke,
//! A. Bewley, D. Paulus, "Simple online and realtime tracking with a deep association metric", ICIP
//! 2017):
//!
//! 1. confirmed tracks seen in the previous frame ([`TrackerParams::confirm_frames`] observations or
//!    more), against every point;
//! 2. dormant confirmed tracks (unseen for 1..=[`TrackerParams::max_gap_frames`] frames), against the
//!    points left: a reappearing marker takes its old id back when its point lies inside the grown gate
//!    and the assignment prefers that track; any other point is a new track (a new id);
//! 3. tentative tracks (seen fewer than `confirm-frames` times, in the previous frame), against the
//!    points left. A tentative track that misses a frame is dropped: one-frame ghost points never
//!    become dormant tracks that could steal a reappearing marker's point.
//!
//! A confirmed track unseen for more than `max-gap-frames` frames is retired.
//!
//! # Ambiguity (swap detection)
//!
//! Two tracks passing close can be swapped by any frame-to-frame tracker. After the assignment, a pair
//! of tracks `A -> P`, `B -> Q` is *ambiguous* when each point also lies in the other track's gate and
//! the swapped assignment costs less than [`TrackerParams::ambiguity_margin_m`] squared more than the
//! chosen one (likewise a track `B` left unmatched with `A`'s point in its gate and nearly as close
//! to it). Ambiguous pairs are returned per frame ([`TrackUpdate::ambiguous`]) and counted, so the
//! labeller and the statistics can see where an identity may have been exchanged.

pub mod active;
pub mod assign;
pub mod label;
pub mod rigid;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

use assign::{assign_gated, GatedPair, GatedScratch};

/// Tuning of [`Tracker`]. Distances in metres, speeds in m/s, accelerations in m/s².
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct TrackerParams {
    /// Base radius of a track's gate around its prediction, m: reconstruction noise plus the error of
    /// the velocity estimate. The gate grows from it with the time since the track was last seen.
    pub gate_m: f64,
    /// A confirmed track unseen for more than this many consecutive frames is retired; up to it, it is
    /// dormant and can take its marker back when it reappears.
    pub max_gap_frames: u32,
    /// Speed limit of a marker, m/s: caps the velocity estimate, and bounds the gate of a track seen
    /// only once.
    pub max_speed_m_s: f64,
    /// Acceleration limit of a marker, m/s²: caps the acceleration estimate and makes the gate grow as
    /// `½ a τ²` with the time `τ` since the last observation.
    pub max_accel_m_s2: f64,
    /// Largest gate, m, however long the gap.
    pub max_gate_m: f64,
    /// Observations a track needs before it is confirmed (dormant-capable and first in the cascade).
    pub confirm_frames: u32,
    /// Two tracks are ambiguous in a frame when exchanging their points costs less than this more
    /// (in squared distance to the predictions), m.
    pub ambiguity_margin_m: f64,
    /// Fading-memory parameter θ of the g-h-k filter, 0..1 (0: the last observations only, no
    /// smoothing; nearer 1: smoother, slower to follow an acceleration).
    pub smoothing: f64,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self {
            gate_m: 0.01,
            max_gap_frames: 12,
            max_speed_m_s: 15.0,
            max_accel_m_s2: 200.0,
            max_gate_m: 0.05,
            confirm_frames: 3,
            ambiguity_margin_m: 0.01,
            smoothing: 0.2,
        }
    }
}

/// Counters of one [`Tracker::update_with`] call.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameStats {
    /// Finite points given.
    pub points: usize,
    /// Points with a non-finite coordinate (ignored, [`Tracker::INVALID_ID`]).
    pub invalid: usize,
    /// Points that continued an existing track.
    pub matched: usize,
    /// Of `matched`, those taken by a dormant track (a marker back after a gap, with its old id).
    pub reacquired: usize,
    /// Points that started a new track.
    pub new: usize,
    /// Confirmed tracks unseen this frame and kept (dormant).
    pub dormant: usize,
    /// Tracks retired this frame (confirmed ones past the gap, tentative ones that missed a frame).
    pub retired: usize,
    /// Ambiguous track pairs this frame ([`TrackUpdate::ambiguous`]).
    pub ambiguous: usize,
}

/// Counters of a [`Tracker`] since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrackerStats {
    /// Frames given.
    pub frames: u64,
    /// Points that continued a track.
    pub matched: u64,
    /// Points taken by dormant tracks.
    pub reacquired: u64,
    /// Tracks started.
    pub new_tracks: u64,
    /// Tracks retired.
    pub retired: u64,
    /// Ambiguous track pairs, summed over frames.
    pub ambiguous: u64,
    /// Non-finite points ignored.
    pub invalid: u64,
}

/// Two tracks whose points could have been exchanged this frame (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AmbiguousPair {
    /// The track with the smaller id.
    pub a: u32,
    /// The other track.
    pub b: u32,
    /// How much more the exchanged assignment would cost, as a distance (square root of the
    /// difference of the summed squared distances), m.
    pub margin_m: f64,
}

/// What [`Tracker::update_with`] returns.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrackUpdate {
    /// Per input point, its track id ([`Tracker::INVALID_ID`] for a non-finite point).
    pub ids: Vec<u32>,
    /// This frame's counters.
    pub stats: FrameStats,
    /// Pairs of tracks whose assignment was ambiguous this frame.
    pub ambiguous: Vec<AmbiguousPair>,
}

/// A read-only view of one live track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackView {
    /// Track id.
    pub id: u32,
    /// Filtered position at the last observation, m.
    pub position: Point3<f64>,
    /// Velocity estimate, m/s (zero for a track seen once).
    pub velocity: Vector3<f64>,
    /// Frame of the last observation.
    pub last_frame: u64,
    /// Observations so far.
    pub hits: u32,
    /// Whether the track is confirmed.
    pub confirmed: bool,
}

/// One live track.
#[derive(Debug, Clone, Copy)]
struct Track {
    id: u32,
    /// Filtered position at the last observation.
    position: Point3<f64>,
    /// The last observation itself.
    observed: Point3<f64>,
    velocity: Vector3<f64>,
    accel: Vector3<f64>,
    last_frame: u64,
    hits: u32,
}

/// Which step of the matching cascade a track is in this frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    Live = 0,
    Dormant = 1,
    Tentative = 2,
}

fn clamp_norm(v: Vector3<f64>, max: f64) -> Vector3<f64> {
    let n = v.norm();
    if n.is_finite() && n > max && n > 0.0 {
        v * (max / n)
    } else if n.is_finite() {
        v
    } else {
        Vector3::zeros()
    }
}

/// Frame-to-frame tracker of unlabelled 3D points. See the module documentation.
#[derive(Debug, Clone)]
pub struct Tracker {
    params: TrackerParams,
    /// Frame period, seconds; 0 when the frame rate given was not a positive number (no prediction).
    dt: f64,
    tracks: Vec<Track>,
    next_id: u32,
    stats: TrackerStats,
    // Scratch, kept between frames.
    /// Per track: prediction, gate, stage.
    predicted: Vec<(Point3<f64>, f64, Stage)>,
    /// Gated (track, point, squared distance), sorted by track.
    pairs: Vec<(u32, u32, f64)>,
    /// Valid point indices sorted by x.
    by_x: Vec<(f64, u32)>,
    /// Per point, the track (index) it went to.
    point_track: Vec<Option<u32>>,
    /// Per track, the point it took.
    track_point: Vec<Option<u32>>,
    stage_rows: Vec<u32>,
    stage_pairs: Vec<GatedPair>,
    stage_miss: Vec<f64>,
    scratch: GatedScratch,
}

impl Tracker {
    /// The id [`Tracker::update`] returns for a point with a non-finite coordinate (it is ignored).
    pub const INVALID_ID: u32 = u32::MAX;

    /// A tracker for points arriving at `frame_rate_hz` frames per second (frame numbers count in
    /// that rate). A rate that is not a positive finite number disables prediction (every gate is then
    /// [`TrackerParams::gate_m`]).
    pub fn new(params: TrackerParams, frame_rate_hz: f64) -> Self {
        let dt = if frame_rate_hz.is_finite() && frame_rate_hz > 0.0 { 1.0 / frame_rate_hz } else { 0.0 };
        Self {
            params,
            dt,
            tracks: Vec::new(),
            next_id: 0,
            stats: TrackerStats::default(),
            predicted: Vec::new(),
            pairs: Vec::new(),
            by_x: Vec::new(),
            point_track: Vec::new(),
            track_point: Vec::new(),
            stage_rows: Vec::new(),
            stage_pairs: Vec::new(),
            stage_miss: Vec::new(),
            scratch: GatedScratch::default(),
        }
    }

    /// The tuning in use.
    pub fn params(&self) -> &TrackerParams {
        &self.params
    }

    /// Counters since the tracker was made.
    pub fn stats(&self) -> TrackerStats {
        self.stats
    }

    /// Number of live (not yet retired) tracks, including dormant ones.
    pub fn active_tracks(&self) -> usize {
        self.tracks.len()
    }

    /// The live tracks (dormant ones included), in creation order.
    pub fn tracks(&self) -> impl Iterator<Item = TrackView> + '_ {
        let confirm = self.params.confirm_frames.max(1);
        self.tracks.iter().map(move |t| TrackView {
            id: t.id,
            position: t.position,
            velocity: t.velocity,
            last_frame: t.last_frame,
            hits: t.hits,
            confirmed: t.hits >= confirm,
        })
    }

    /// Where track `id` is predicted at frame `frame`, and its gate radius there, m (`None`: no such
    /// live track).
    pub fn predict(&self, id: u32, frame: u64) -> Option<(Point3<f64>, f64)> {
        let t = self.tracks.iter().find(|t| t.id == id)?;
        let elapsed = frame.saturating_sub(t.last_frame).max(1);
        Some((self.prediction(t, elapsed), self.gate(t, elapsed)))
    }

    /// Append to `out` the predicted positions at `frame` of the confirmed tracks matched in the frame
    /// before it (the seeds of [`crate::reconstruct::Reconstructor::reconstruct_seeded`]), in track
    /// order.
    pub fn live_predictions(&self, frame: u64, out: &mut Vec<Point3<f64>>) {
        let confirm = self.params.confirm_frames.max(1);
        out.extend(
            self.tracks
                .iter()
                .filter(|t| t.hits >= confirm && t.last_frame.checked_add(1) == Some(frame))
                .map(|t| self.prediction(t, 1)),
        );
    }

    fn prediction(&self, t: &Track, elapsed: u64) -> Point3<f64> {
        if t.hits < 2 || self.dt <= 0.0 {
            return t.position;
        }
        let tau = elapsed as f64 * self.dt;
        let ta = tau.min(self.dt);
        t.position + t.velocity * tau + t.accel * (0.5 * ta * (2.0 * tau - ta))
    }

    fn gate(&self, t: &Track, elapsed: u64) -> f64 {
        let p = &self.params;
        let tau = elapsed as f64 * self.dt;
        let g =
            if t.hits < 2 { p.gate_m + p.max_speed_m_s * tau } else { p.gate_m + 0.5 * p.max_accel_m_s2 * tau * tau };
        if g.is_finite() {
            g.min(p.max_gate_m.max(p.gate_m))
        } else {
            p.gate_m
        }
    }

    fn fresh_id(&mut self) -> u32 {
        let id = self.next_id;
        self.next_id = match self.next_id.wrapping_add(1) {
            Self::INVALID_ID => 0,
            next => next,
        };
        id
    }

    /// Assign persistent track ids to this frame's points (returned in input order). New ids count up
    /// from 0. `frame` is the frame number (frames with no call count as gaps); frames are expected
    /// to increase, and a repeated or earlier frame counts as one frame after the last. Points with a
    /// non-finite coordinate get [`Tracker::INVALID_ID`].
    pub fn update(&mut self, frame: u64, points: &[Point3<f64>]) -> Vec<u32> {
        self.update_with(frame, points).ids
    }

    /// As [`Tracker::update`], with this frame's counters and ambiguous pairs.
    pub fn update_with(&mut self, frame: u64, points: &[Point3<f64>]) -> TrackUpdate {
        let p = self.params;
        let confirm = p.confirm_frames.max(1);
        let max_elapsed = u64::from(p.max_gap_frames) + 1;
        let mut stats = FrameStats::default();

        // Retire: confirmed tracks past the gap, tentative ones that missed a frame.
        let before = self.tracks.len();
        self.tracks.retain(|t| {
            let elapsed = frame.saturating_sub(t.last_frame).max(1);
            if t.hits >= confirm {
                elapsed <= max_elapsed
            } else {
                elapsed <= 1
            }
        });
        stats.retired = before - self.tracks.len();

        // Predictions, gates, stages.
        self.predicted.clear();
        for t in &self.tracks {
            let elapsed = frame.saturating_sub(t.last_frame).max(1);
            let stage = if t.hits < confirm {
                Stage::Tentative
            } else if elapsed > 1 {
                Stage::Dormant
            } else {
                Stage::Live
            };
            self.predicted.push((self.prediction(t, elapsed), self.gate(t, elapsed), stage));
        }

        // Gated pairs: each track against the points within its gate (points sorted by x).
        self.by_x.clear();
        for (i, q) in points.iter().enumerate() {
            if q.coords.iter().all(|v| v.is_finite()) {
                self.by_x.push((q.x, i as u32));
            }
        }
        stats.points = self.by_x.len();
        stats.invalid = points.len() - self.by_x.len();
        self.by_x.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        self.pairs.clear();
        for (ti, (pred, gate, _)) in self.predicted.iter().enumerate() {
            let lo = self.by_x.partition_point(|e| e.0 < pred.x - gate);
            for &(x, pi) in self.by_x.iter().skip(lo) {
                if x > pred.x + gate {
                    break;
                }
                let Some(q) = points.get(pi as usize) else { continue };
                let d2 = (q - pred).norm_squared();
                if d2 <= gate * gate {
                    self.pairs.push((ti as u32, pi, d2));
                }
            }
        }

        // The cascade.
        self.point_track.clear();
        self.point_track.resize(points.len(), None);
        self.track_point.clear();
        self.track_point.resize(self.tracks.len(), None);
        for stage in [Stage::Live, Stage::Dormant, Stage::Tentative] {
            self.stage_rows.clear();
            self.stage_pairs.clear();
            self.stage_miss.clear();
            let mut row_of_track = None::<(u32, u32)>;
            for &(ti, pi, d2) in &self.pairs {
                let Some(&(_, gate, s)) = self.predicted.get(ti as usize) else { continue };
                if s != stage || self.point_track.get(pi as usize).is_some_and(|o| o.is_some()) {
                    continue;
                }
                // Pairs come sorted by track: a new row at each new track.
                let row = match row_of_track {
                    Some((t, r)) if t == ti => r,
                    _ => {
                        let r = self.stage_rows.len() as u32;
                        self.stage_rows.push(ti);
                        self.stage_miss.push(gate * gate);
                        row_of_track = Some((ti, r));
                        r
                    }
                };
                self.stage_pairs.push(GatedPair { row, col: pi, cost: d2 });
            }
            if self.stage_rows.is_empty() {
                continue;
            }
            let sol = assign_gated(
                self.stage_rows.len(),
                points.len(),
                &self.stage_pairs,
                &self.stage_miss,
                &mut self.scratch,
            );
            for (row, col) in sol.iter().enumerate() {
                if let (Some(pi), Some(&ti)) = (col, self.stage_rows.get(row)) {
                    if let Some(slot) = self.point_track.get_mut(*pi as usize) {
                        *slot = Some(ti);
                    }
                    if let Some(slot) = self.track_point.get_mut(ti as usize) {
                        *slot = Some(*pi);
                    }
                }
            }
        }

        let ambiguous = self.find_ambiguous();
        stats.ambiguous = ambiguous.len();

        // Update the matched tracks.
        let mut ids = vec![Self::INVALID_ID; points.len()];
        let (g, h, k) = {
            let th = p.smoothing.clamp(0.0, 0.999);
            (1.0 - th.powi(3), 1.5 * (1.0 - th).powi(2) * (1.0 + th), 0.5 * (1.0 - th).powi(3))
        };
        let dt = self.dt;
        for (ti, track) in self.tracks.iter_mut().enumerate() {
            let stage = self.predicted.get(ti).map(|e| e.2);
            let Some(pi) = self.track_point.get(ti).copied().flatten() else {
                if stage == Some(Stage::Live) || stage == Some(Stage::Dormant) {
                    stats.dormant += 1;
                }
                continue;
            };
            let Some(z) = points.get(pi as usize).copied() else { continue };
            if let Some(id) = ids.get_mut(pi as usize) {
                *id = track.id;
            }
            stats.matched += 1;
            if stage == Some(Stage::Dormant) {
                stats.reacquired += 1;
            }
            let elapsed = frame.saturating_sub(track.last_frame).max(1);
            if dt <= 0.0 {
                track.position = z;
                track.velocity = Vector3::zeros();
                track.accel = Vector3::zeros();
            } else if track.hits < 2 || elapsed > 1 {
                let tau = elapsed as f64 * dt;
                track.velocity = clamp_norm((z - track.observed) / tau, p.max_speed_m_s);
                track.accel = Vector3::zeros();
                track.position = z;
            } else {
                let xp = track.position + track.velocity * dt + track.accel * (0.5 * dt * dt);
                let vp = track.velocity + track.accel * dt;
                let r = z - xp;
                track.position = xp + r * g;
                track.velocity = clamp_norm(vp + r * (h / dt), p.max_speed_m_s);
                track.accel = clamp_norm(track.accel + r * (2.0 * k / (dt * dt)), p.max_accel_m_s2);
            }
            track.observed = z;
            track.last_frame = frame;
            track.hits = track.hits.saturating_add(1);
        }

        // Tentative tracks that missed this frame are dropped.
        let before = self.tracks.len();
        self.tracks.retain(|t| t.hits >= confirm || t.last_frame == frame);
        stats.retired += before - self.tracks.len();

        // Unmatched points start tracks, in input order.
        for (pi, q) in points.iter().enumerate() {
            let taken = self.point_track.get(pi).is_some_and(|o| o.is_some());
            if taken || !q.coords.iter().all(|v| v.is_finite()) {
                continue;
            }
            let id = self.fresh_id();
            if let Some(slot) = ids.get_mut(pi) {
                *slot = id;
            }
            stats.new += 1;
            self.tracks.push(Track {
                id,
                position: *q,
                observed: *q,
                velocity: Vector3::zeros(),
                accel: Vector3::zeros(),
                last_frame: frame,
                hits: 1,
            });
        }

        let s = &mut self.stats;
        s.frames += 1;
        s.matched += stats.matched as u64;
        s.reacquired += stats.reacquired as u64;
        s.new_tracks += stats.new as u64;
        s.retired += stats.retired as u64;
        s.ambiguous += stats.ambiguous as u64;
        s.invalid += stats.invalid as u64;
        TrackUpdate { ids, stats, ambiguous }
    }

    /// Ambiguous pairs of this frame's assignment (see the module documentation). Uses `pairs` (sorted
    /// by track), `track_point` and `point_track`, before the tracks are updated.
    fn find_ambiguous(&self) -> Vec<AmbiguousPair> {
        let margin2 = self.params.ambiguity_margin_m.powi(2);
        let mut out: Vec<AmbiguousPair> = Vec::new();
        let pair_cost = |ti: u32, pi: u32| -> Option<f64> {
            let lo = self.pairs.partition_point(|e| e.0 < ti);
            self.pairs.iter().skip(lo).take_while(|e| e.0 == ti).find(|e| e.1 == pi).map(|e| e.2)
        };
        let id_of = |ti: u32| self.tracks.get(ti as usize).map(|t| t.id);
        for &(tb, pp, d_bp) in &self.pairs {
            // B has point P in its gate; P went to A != B.
            let Some(ta) = self.point_track.get(pp as usize).copied().flatten() else { continue };
            if ta == tb {
                continue;
            }
            let Some(d_ap) = pair_cost(ta, pp) else { continue };
            let extra = match self.track_point.get(tb as usize).copied().flatten() {
                Some(pq) => {
                    // B took Q: is Q in A's gate, and would the exchange cost little more?
                    let (Some(d_aq), Some(d_bq)) = (pair_cost(ta, pq), pair_cost(tb, pq)) else { continue };
                    // Each exchange is seen from both of its pairs: count it once.
                    if ta > tb {
                        continue;
                    }
                    (d_aq + d_bp) - (d_ap + d_bq)
                }
                None => d_bp - d_ap,
            };
            if extra < margin2 {
                if let (Some(ia), Some(ib)) = (id_of(ta), id_of(tb)) {
                    let (a, b) = if ia < ib { (ia, ib) } else { (ib, ia) };
                    if !out.iter().any(|e| e.a == a && e.b == b) {
                        out.push(AmbiguousPair { a, b, margin_m: extra.max(0.0).sqrt() });
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::seq::SliceRandom;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};
    use rand_pcg::Pcg64;

    const RATE: f64 = 120.0;

    /// 40 points on smooth trajectories: centres on a 4 x 5 x 2 grid 0.6 m apart, each axis offset by
    /// two sinusoids (0.2-1.5 Hz, amplitudes summing to <= 0.25 m, so neighbours stay >= 0.1 m apart;
    /// speeds up to ~2 m/s, accelerations up to ~20 m/s^2), 0.3 mm noise, shuffled input order.
    /// Every id holds for 1000 frames, and no frame is ambiguous (neighbours are >= 10 cm apart).
    #[test]
    fn forty_smooth_trajectories_keep_their_ids() {
        let mut rng = Pcg64::seed_from_u64(11);
        type Axis = [(f64, f64, f64); 2]; // (amplitude, angular frequency, phase)
        let mut paths: Vec<(Point3<f64>, [Axis; 3])> = Vec::new();
        for i in 0..40 {
            let centre = Point3::new((i % 4) as f64 * 0.6, ((i / 4) % 5) as f64 * 0.6, (i / 20) as f64 * 0.6 + 0.5);
            let mut axes = [[(0.0, 0.0, 0.0); 2]; 3];
            for axis in &mut axes {
                let a1: f64 = rng.gen_range(0.05..0.15);
                let a2 = rng.gen_range(0.0..(0.25 - a1).min(0.05));
                axis[0] = (a1, std::f64::consts::TAU * rng.gen_range(0.2..1.0), rng.gen_range(0.0..6.3));
                axis[1] = (a2, std::f64::consts::TAU * rng.gen_range(0.8..1.5), rng.gen_range(0.0..6.3));
            }
            paths.push((centre, axes));
        }
        let at = |k: usize, t: f64| -> Point3<f64> {
            let (c, axes) = &paths[k];
            let off = |a: &Axis| a.iter().map(|(amp, w, ph)| amp * (w * t + ph).sin()).sum::<f64>();
            Point3::new(c.x + off(&axes[0]), c.y + off(&axes[1]), c.z + off(&axes[2]))
        };
        let noise = Normal::new(0.0, 0.0003).unwrap();
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        let mut id_of: Vec<Option<u32>> = vec![None; 40];
        let mut order: Vec<usize> = (0..40).collect();
        for frame in 0..1000u64 {
            order.shuffle(&mut rng);
            let t = frame as f64 / RATE;
            let points: Vec<Point3<f64>> = order
                .iter()
                .map(|&k| {
                    at(k, t) + Vector3::new(noise.sample(&mut rng), noise.sample(&mut rng), noise.sample(&mut rng))
                })
                .collect();
            let up = tracker.update_with(frame, &points);
            assert!(up.ambiguous.is_empty(), "frame {frame}: {:?}", up.ambiguous);
            for (&k, id) in order.iter().zip(up.ids) {
                match id_of[k] {
                    None => id_of[k] = Some(id),
                    Some(prev) => assert_eq!(prev, id, "point {k} changed id at frame {frame}"),
                }
            }
        }
        let mut all: Vec<u32> = id_of.iter().map(|i| i.unwrap()).collect();
        all.sort_unstable();
        assert_eq!(all, (0..40).collect::<Vec<u32>>());
        assert_eq!(tracker.active_tracks(), 40);
        assert_eq!(tracker.stats().new_tracks, 40);
    }

    /// Run two trajectories through the tracker (input order alternating) and return their ids and
    /// the frames flagged ambiguous.
    fn track_pair(
        params: TrackerParams,
        a: impl Fn(f64) -> Point3<f64>,
        b: impl Fn(f64) -> Point3<f64>,
        frames: u64,
    ) -> (Vec<(u32, u32)>, usize) {
        let mut tracker = Tracker::new(params, RATE);
        let mut ambiguous = 0;
        let ids = (0..frames)
            .map(|f| {
                let t = f as f64 / RATE;
                let (pts, flip) = if f % 2 == 0 { ([a(t), b(t)], false) } else { ([b(t), a(t)], true) };
                let up = tracker.update_with(f, &pts);
                ambiguous += usize::from(!up.ambiguous.is_empty());
                if flip {
                    (up.ids[1], up.ids[0])
                } else {
                    (up.ids[0], up.ids[1])
                }
            })
            .collect();
        (ids, ambiguous)
    }

    /// Head-on and perpendicular crossings at 1 m/s each with closest approaches of 2 cm and 5 mm, and
    /// two hands accelerating at 150 m/s^2 towards each other and stopping (a clap: 2 m/s to rest in
    /// 13 ms) 2 cm apart: no swap. The 5 mm crossing is flagged ambiguous in some frame, the 2 cm ones
    /// at 1 m/s are not (their exchanged assignment costs >> 1 cm more).
    #[test]
    fn crossing_points_do_not_swap() {
        let p = TrackerParams::default();
        let (head_on, amb_head_on) =
            track_pair(p, |t| Point3::new(-0.5 + t, 0.01, 1.0), |t| Point3::new(0.5 - t, -0.01, 1.0), 120);
        let (perp, amb_perp) =
            track_pair(p, |t| Point3::new(-0.5 + t, 0.0, 1.0), |t| Point3::new(0.0, -0.5 + t, 1.02), 120);
        let (close, amb_close) =
            track_pair(p, |t| Point3::new(-0.5 + t, 0.0025, 1.0), |t| Point3::new(0.5 - t, -0.0025, 1.0), 120);
        // Clap: x(t) for a hand moving at 2 m/s, braking at 150 m/s^2 from t0 until it stops.
        let clap = |side: f64| {
            move |t: f64| {
                let (v0, a, t0) = (2.0, 150.0, 0.3);
                let stop = v0 / a;
                let s = if t < t0 {
                    v0 * t
                } else if t < t0 + stop {
                    v0 * t0 + v0 * (t - t0) - 0.5 * a * (t - t0).powi(2)
                } else {
                    v0 * t0 + 0.5 * v0 * stop
                };
                let end = v0 * t0 + 0.5 * v0 * stop;
                Point3::new(0.0, side * (0.01 + end - s), 1.2)
            }
        };
        let (claps, _) = track_pair(p, clap(1.0), clap(-1.0), 120);
        for (name, ids) in [("head-on", head_on), ("perpendicular", perp), ("5 mm", close), ("clap", claps)] {
            assert!(ids.iter().all(|&pair| pair == (0, 1)), "{name}: {ids:?}");
        }
        assert_eq!((amb_head_on, amb_perp), (0, 0));
        assert!(amb_close > 0, "the 5 mm pass is ambiguous");
    }

    /// A point (on a curve, 1 m/s) missing for 5 frames keeps its id (a dormant track reacquired); one
    /// missing for 30 frames is retired and gets a new id. A second, always visible point keeps its id.
    #[test]
    fn gaps_short_keep_id_long_get_new() {
        let moving = |t: f64| Point3::new(0.5 * (2.0 * t).sin(), 0.5 * (2.0 * t).cos(), 1.0);
        let still = Point3::new(2.0, 2.0, 0.5);
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        let mut gap_ids = Vec::new();
        let mut reacquired = 0;
        for f in 0..300u64 {
            let t = f as f64 / RATE;
            let hidden = (100..105).contains(&f) || (200..230).contains(&f);
            let points: Vec<Point3<f64>> = if hidden { vec![still] } else { vec![still, moving(t)] };
            let up = tracker.update_with(f, &points);
            assert_eq!(up.ids[0], 0, "the still point keeps id 0");
            reacquired += up.stats.reacquired;
            if (101..105).contains(&f) {
                assert_eq!(up.stats.dormant, 1, "frame {f}");
            }
            if !hidden {
                gap_ids.push((f, up.ids[1]));
            }
            if f == 229 {
                assert_eq!(tracker.active_tracks(), 1, "the 30-frame gap retired the track");
            }
        }
        for &(f, id) in &gap_ids {
            let expected = if f < 200 { 1 } else { 2 };
            assert_eq!(id, expected, "frame {f}");
        }
        assert_eq!(reacquired, 1);
        assert_eq!(tracker.active_tracks(), 2);
    }

    /// The retirement boundary: a confirmed track unseen for exactly max_gap_frames keeps its id, one
    /// more frame retires it; a tentative track (seen once) is dropped at its first miss.
    #[test]
    fn retirement_boundary() {
        let p = [Point3::new(0.0, 0.0, 1.0)];
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        for f in 0..3 {
            assert_eq!(tracker.update(f, &p), vec![0]);
        }
        assert_eq!(tracker.update(15, &p), vec![0], "12 unseen frames (3..=14)");
        assert_eq!(tracker.update(29, &p), vec![1], "13 unseen frames (16..=28)");
        assert_eq!(tracker.active_tracks(), 1);
        assert_eq!(tracker.update(31, &p), vec![2], "the tentative track 1 missed frame 30");
        assert_eq!(tracker.stats().retired, 2);
    }

    #[test]
    fn new_ids_count_up_in_input_order_and_invalid_points_are_ignored() {
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        let pts = [Point3::new(0.0, 0.0, 1.0), Point3::new(f64::NAN, 0.0, 1.0), Point3::new(1.0, 0.0, 1.0)];
        let up = tracker.update_with(0, &pts);
        assert_eq!(up.ids, vec![0, Tracker::INVALID_ID, 1]);
        assert_eq!((up.stats.points, up.stats.invalid, up.stats.new), (2, 1, 2));
        assert_eq!(tracker.active_tracks(), 2);
        // A far-away point is new; the two known ones keep their ids in any order.
        let pts = [Point3::new(5.0, 0.0, 1.0), Point3::new(1.001, 0.0, 1.0), Point3::new(0.001, 0.0, 1.0)];
        assert_eq!(tracker.update(1, &pts), vec![2, 1, 0]);
        // Point 2 was seen once and misses frame 2: dropped; the others go dormant... they were seen
        // twice only (tentative with the default confirm-frames = 3), so all are dropped.
        assert!(tracker.update(2, &[]).is_empty());
        assert_eq!(tracker.active_tracks(), 0);
        assert!(tracker.update(3, &[Point3::new(f64::INFINITY, 0.0, 0.0)]) == vec![Tracker::INVALID_ID]);
        // No usable frame rate: no prediction, matching still works.
        let mut still = Tracker::new(TrackerParams::default(), 0.0);
        assert_eq!(still.update(0, &[Point3::origin()]), vec![0]);
        assert_eq!(still.update(1, &[Point3::new(0.005, 0.0, 0.0)]), vec![0]);
        // A repeated frame number counts as the next frame.
        assert_eq!(still.update(1, &[Point3::new(0.01, 0.0, 0.0)]), vec![0]);
    }

    /// The limits: a track that measured 10.8 m/s predicts with the 10 m/s cap, and its gate follows
    /// the acceleration limit (1 cm + 0.5 * 200 * dt^2 one frame later, capped at max-gate-m after a
    /// long gap); a first move beyond the speed gate (1 cm + v_max dt) starts a new track.
    #[test]
    fn velocity_is_capped_and_gates_grow() {
        let params = TrackerParams { max_gate_m: 0.5, max_speed_m_s: 10.0, ..Default::default() };
        let mut tracker = Tracker::new(params, RATE);
        tracker.update(0, &[Point3::origin()]);
        // The first move is inside the speed gate (1 cm + 10 m/s * dt = 9.3 cm).
        assert_eq!(tracker.update(1, &[Point3::new(0.09, 0.0, 0.0)]), vec![0]); // 10.8 m/s
        let dt = 1.0 / RATE;
        let (pred, gate) = tracker.predict(0, 2).unwrap();
        assert!((pred - Point3::new(0.09 + 10.0 * dt, 0.0, 0.0)).norm() < 1e-12, "{pred}");
        assert!((gate - (0.01 + 0.5 * 200.0 * dt * dt)).abs() < 1e-12, "{gate}");
        let (_, long) = tracker.predict(0, 1000).unwrap();
        assert!((long - 0.5).abs() < 1e-12);
        assert!(tracker.predict(99, 2).is_none());
        let mut fast = Tracker::new(TrackerParams { max_gate_m: 1.0, ..Default::default() }, RATE);
        fast.update(0, &[Point3::origin()]);
        assert_eq!(fast.update(1, &[Point3::new(0.4, 0.0, 0.0)]), vec![1], "outside the 13.5 cm speed gate");
        assert_eq!(fast.update(2, &[Point3::new(0.4, 0.0, 0.0)]), vec![1]);
        assert_eq!(fast.active_tracks(), 1, "track 0 missed a frame while tentative: dropped");
    }

    /// A reappearing marker is told apart from a new one: a marker hidden for 6 frames reappears
    /// inside its grown gate and gets its id back; at the same time a new point appears 30 cm away
    /// (outside every gate) and gets a new id.
    #[test]
    fn reappearing_marker_keeps_its_id_and_a_new_point_is_new() {
        let path = |t: f64| Point3::new(0.8 * t, 0.1 * (3.0 * t).sin(), 1.0);
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        for f in 0..60u64 {
            let t = f as f64 / RATE;
            let pts = if (40..46).contains(&f) {
                vec![]
            } else if f >= 46 {
                vec![path(t), path(t) + Vector3::new(0.0, 0.3, 0.0)]
            } else {
                vec![path(t)]
            };
            let up = tracker.update_with(f, &pts);
            if f == 46 {
                assert_eq!(up.ids, vec![0, 1]);
                assert_eq!((up.stats.reacquired, up.stats.new), (1, 1));
            } else if !pts.is_empty() {
                assert_eq!(up.ids[0], 0);
            }
        }
    }

    #[test]
    fn params_serde_kebab_case_with_defaults() {
        let p: TrackerParams = toml::from_str("gate-m = 0.03\nmax-gap-frames = 4\nmax-accel-m-s2 = 100.0\n").unwrap();
        assert_eq!(p.max_gap_frames, 4);
        assert!((p.gate_m - 0.03).abs() < 1e-15 && (p.max_speed_m_s - 15.0).abs() < 1e-15);
        assert!((p.max_accel_m_s2 - 100.0).abs() < 1e-15);
        assert!(toml::from_str::<TrackerParams>("gate_m = 0.03").is_err());
        let back: TrackerParams = toml::from_str(&toml::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
    }
}
