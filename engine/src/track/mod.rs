//! Tracking: give each reconstructed 3D point a persistent id from frame to frame.
//!
//! Each track predicts its position with constant velocity (the velocity from its last two
//! observations, capped at [`TrackerParams::max_speed_m_s`]). Every (track, point) pair within the
//! track's gate is a possible match; pairs are assigned greedily in order of ascending distance
//! (each track and each point at most once). A track unseen for more than
//! [`TrackerParams::max_gap_frames`] frames is retired; a point that matches no track starts a new
//! one with the next id.

pub mod label;

use nalgebra::{Point3, Vector3};
use serde::{Deserialize, Serialize};

/// Each frame a track has gone unseen widens its gate by this fraction of
/// [`TrackerParams::gate_m`]: the constant-velocity prediction drifts with the square of the gap
/// (0.5 a t^2 is 2.5 cm after 5 missed frames at 120 Hz and 20 m/s^2), and a linear growth of 25 %
/// per frame stays ahead of that up to the default 12-frame gap (gate 0.2 m).
pub const GATE_GROWTH_PER_FRAME: f64 = 0.25;

/// Tuning of [`Tracker`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct TrackerParams {
    /// Largest distance, metres, between a track's prediction and a point it matches, one frame
    /// after its last observation (it grows with the gap: [`GATE_GROWTH_PER_FRAME`]).
    pub gate_m: f64,
    /// A track unseen for more than this many consecutive frames is retired.
    pub max_gap_frames: u32,
    /// Cap on the speed used for prediction, metres per second.
    pub max_speed_m_s: f64,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self { gate_m: 0.05, max_gap_frames: 12, max_speed_m_s: 15.0 }
    }
}

/// One live track.
#[derive(Debug, Clone, Copy)]
struct Track {
    id: u32,
    /// Last observed position.
    position: Point3<f64>,
    /// From the last two observations, metres per second (zero after one).
    velocity: Vector3<f64>,
    /// Frame of the last observation.
    last_frame: u64,
}

/// Frame-to-frame tracker of unlabelled 3D points.
#[derive(Debug, Clone)]
pub struct Tracker {
    params: TrackerParams,
    /// Frame period, seconds; 0 when the frame rate given was not a positive number (no prediction).
    dt: f64,
    tracks: Vec<Track>,
    next_id: u32,
    /// Scratch: `(distance, track, point)` of the pairs within the gate.
    pairs: Vec<(f64, u32, u32)>,
    /// Scratch: which tracks matched this frame.
    track_taken: Vec<bool>,
}

impl Tracker {
    /// The id [`Tracker::update`] returns for a point with a non-finite coordinate (it is ignored).
    pub const INVALID_ID: u32 = u32::MAX;

    /// A tracker for points arriving at `frame_rate_hz` frames per second (frame numbers count in
    /// that rate). A rate that is not a positive finite number disables velocity prediction.
    pub fn new(params: TrackerParams, frame_rate_hz: f64) -> Self {
        let dt = if frame_rate_hz.is_finite() && frame_rate_hz > 0.0 { 1.0 / frame_rate_hz } else { 0.0 };
        Self { params, dt, tracks: Vec::new(), next_id: 0, pairs: Vec::new(), track_taken: Vec::new() }
    }

    /// The tuning in use.
    pub fn params(&self) -> &TrackerParams {
        &self.params
    }

    /// Assign persistent track ids to this frame's points (returned in input order). New ids count up
    /// from 0. `frame` is the frame number (frames with no call count as gaps); frames are expected
    /// to increase, and a repeated or earlier frame counts as one frame after the last. Points with a
    /// non-finite coordinate get [`Tracker::INVALID_ID`].
    pub fn update(&mut self, frame: u64, points: &[Point3<f64>]) -> Vec<u32> {
        let max_elapsed = u64::from(self.params.max_gap_frames) + 1;
        self.tracks.retain(|t| frame.saturating_sub(t.last_frame) <= max_elapsed);

        // Candidate pairs within each track's gate around its prediction.
        self.pairs.clear();
        for (ti, track) in self.tracks.iter().enumerate() {
            let elapsed = frame.saturating_sub(track.last_frame).max(1);
            let predicted = track.position + track.velocity * (elapsed as f64 * self.dt);
            let gate = self.params.gate_m * (1.0 + GATE_GROWTH_PER_FRAME * (elapsed - 1) as f64);
            for (pi, p) in points.iter().enumerate() {
                let d = (p - predicted).norm();
                if d <= gate {
                    self.pairs.push((d, ti as u32, pi as u32));
                }
            }
        }
        self.pairs.sort_unstable_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));

        // Greedy global assignment by ascending distance.
        let mut ids = vec![Self::INVALID_ID; points.len()];
        self.track_taken.clear();
        self.track_taken.resize(self.tracks.len(), false);
        for &(_, ti, pi) in &self.pairs {
            let (ti, pi) = (ti as usize, pi as usize);
            if self.track_taken[ti] || ids[pi] != Self::INVALID_ID {
                continue;
            }
            self.track_taken[ti] = true;
            let track = &mut self.tracks[ti];
            ids[pi] = track.id;
            let elapsed = frame.saturating_sub(track.last_frame).max(1);
            let p = points[pi];
            if self.dt > 0.0 {
                let v = (p - track.position) / (elapsed as f64 * self.dt);
                let speed = v.norm();
                track.velocity =
                    if speed > self.params.max_speed_m_s { v * (self.params.max_speed_m_s / speed) } else { v };
            }
            track.position = p;
            track.last_frame = frame;
        }

        // Unmatched points start tracks.
        for (pi, p) in points.iter().enumerate() {
            if ids[pi] != Self::INVALID_ID || !p.coords.iter().all(|v| v.is_finite()) {
                continue;
            }
            let id = self.next_id;
            self.next_id = match self.next_id.wrapping_add(1) {
                Self::INVALID_ID => 0,
                next => next,
            };
            ids[pi] = id;
            self.tracks.push(Track { id, position: *p, velocity: Vector3::zeros(), last_frame: frame });
        }
        ids
    }

    /// Number of live (not yet retired) tracks, including those currently unseen.
    pub fn active_tracks(&self) -> usize {
        self.tracks.len()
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
    /// Every id holds for 1000 frames.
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
            let ids = tracker.update(frame, &points);
            for (&k, id) in order.iter().zip(ids) {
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
    }

    /// Run two trajectories through the tracker (input order alternating) and return their ids.
    fn track_pair(a: impl Fn(f64) -> Point3<f64>, b: impl Fn(f64) -> Point3<f64>, frames: u64) -> Vec<(u32, u32)> {
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        (0..frames)
            .map(|f| {
                let t = f as f64 / RATE;
                if f % 2 == 0 {
                    let ids = tracker.update(f, &[a(t), b(t)]);
                    (ids[0], ids[1])
                } else {
                    let ids = tracker.update(f, &[b(t), a(t)]);
                    (ids[1], ids[0])
                }
            })
            .collect()
    }

    /// Head-on and perpendicular crossings at 1 m/s each, closest approach 2 cm: no swap.
    #[test]
    fn crossing_points_do_not_swap() {
        let head_on = track_pair(
            |t| Point3::new(-0.5 + t, 0.01, 1.0),
            |t| Point3::new(0.5 - t, -0.01, 1.0),
            120, // crossing at t = 0.5 s
        );
        let perpendicular = track_pair(|t| Point3::new(-0.5 + t, 0.0, 1.0), |t| Point3::new(0.0, -0.5 + t, 1.02), 120);
        for ids in [head_on, perpendicular] {
            assert!(ids.iter().all(|&pair| pair == (0, 1)), "{ids:?}");
        }
    }

    /// A point (on a curve, 1 m/s) missing for 5 frames keeps its id; one missing for 30 frames is
    /// retired and gets a new id. A second, always visible point keeps its id throughout.
    #[test]
    fn gaps_short_keep_id_long_get_new() {
        let moving = |t: f64| Point3::new(0.5 * (2.0 * t).sin(), 0.5 * (2.0 * t).cos(), 1.0);
        let still = Point3::new(2.0, 2.0, 0.5);
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        let mut gap_ids = Vec::new();
        for f in 0..300u64 {
            let t = f as f64 / RATE;
            let hidden = (100..105).contains(&f) || (200..230).contains(&f);
            let points: Vec<Point3<f64>> = if hidden { vec![still] } else { vec![still, moving(t)] };
            let ids = tracker.update(f, &points);
            assert_eq!(ids[0], 0, "the still point keeps id 0");
            if !hidden {
                gap_ids.push((f, ids[1]));
            }
            if f == 229 {
                assert_eq!(tracker.active_tracks(), 1, "the 30-frame gap retired the track");
            }
        }
        for &(f, id) in &gap_ids {
            let expected = if f < 200 { 1 } else { 2 };
            assert_eq!(id, expected, "frame {f}");
        }
        assert_eq!(tracker.active_tracks(), 2);
    }

    /// The retirement boundary: unseen for exactly max_gap_frames keeps the track, one more retires it.
    #[test]
    fn retirement_boundary() {
        let p = [Point3::new(0.0, 0.0, 1.0)];
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        assert_eq!(tracker.update(0, &p), vec![0]);
        assert_eq!(tracker.update(13, &p), vec![0], "12 unseen frames (1..=12)");
        assert_eq!(tracker.update(27, &p), vec![1], "13 unseen frames (14..=26)");
        assert_eq!(tracker.active_tracks(), 1);
    }

    #[test]
    fn new_ids_count_up_in_input_order_and_invalid_points_are_ignored() {
        let mut tracker = Tracker::new(TrackerParams::default(), RATE);
        let pts = [Point3::new(0.0, 0.0, 1.0), Point3::new(f64::NAN, 0.0, 1.0), Point3::new(1.0, 0.0, 1.0)];
        assert_eq!(tracker.update(0, &pts), vec![0, Tracker::INVALID_ID, 1]);
        assert_eq!(tracker.active_tracks(), 2);
        // A far-away point is new; the two known ones keep their ids in any order.
        let pts = [Point3::new(5.0, 0.0, 1.0), Point3::new(1.001, 0.0, 1.0), Point3::new(0.001, 0.0, 1.0)];
        assert_eq!(tracker.update(1, &pts), vec![2, 1, 0]);
        assert!(tracker.update(2, &[]).is_empty());
        // No usable frame rate: no prediction, matching still works.
        let mut still = Tracker::new(TrackerParams::default(), 0.0);
        assert_eq!(still.update(0, &[Point3::origin()]), vec![0]);
        assert_eq!(still.update(1, &[Point3::new(0.01, 0.0, 0.0)]), vec![0]);
    }

    /// The speed cap: a jump at 120 Hz of 0.5 m (60 m/s) is outside the gate anyway, but a track that
    /// measured a fast move predicts no further than max_speed allows.
    #[test]
    fn velocity_is_capped() {
        let params = TrackerParams { gate_m: 0.5, max_speed_m_s: 15.0, ..Default::default() };
        let mut tracker = Tracker::new(params, RATE);
        tracker.update(0, &[Point3::origin()]);
        tracker.update(1, &[Point3::new(0.4, 0.0, 0.0)]); // 48 m/s measured, capped to 15 m/s
                                                          // Prediction = 0.4 + 15/120 = 0.525; a point at 0.525 matches, one at 0.8 (0.275 off) too
                                                          // with gate 0.5, so offer both: the nearer to the capped prediction wins.
        let ids = tracker.update(2, &[Point3::new(0.8, 0.0, 0.0), Point3::new(0.53, 0.0, 0.0)]);
        assert_eq!(ids, vec![1, 0]);
    }

    #[test]
    fn params_serde_kebab_case_with_defaults() {
        let p: TrackerParams = toml::from_str("gate-m = 0.03\nmax-gap-frames = 4\n").unwrap();
        assert_eq!(p.max_gap_frames, 4);
        assert!((p.gate_m - 0.03).abs() < 1e-15 && (p.max_speed_m_s - 15.0).abs() < 1e-15);
        assert!(toml::from_str::<TrackerParams>("gate_m = 0.03").is_err());
        let back: TrackerParams = toml::from_str(&toml::to_string(&p).unwrap()).unwrap();
        assert_eq!(back, p);
    }
}
