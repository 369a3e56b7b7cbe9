//! The stage: performer, cameras and tracker on one clock, and the ground truth of all of them.
//!
//! Stage time 0 is genlock tick 0. Tick `k` is at `k * tick_period_ns()` nanoseconds of stage time.
//! Everything here is a pure function of the [`StageConfig`] and the tick (or tracker record) asked
//! for: a [`Stage`] holds no mutable state, is `Send + Sync`, and is meant to be shared in an `Arc`
//! by the camera drivers, the tracker transport and whoever evaluates against truth.

use mocap_engine::camera::calibration::Calibration;
use mocap_engine::camera::CameraModel;
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_pcg::Pcg64Mcg;

use crate::camera::{self, frame_seed, MarkerStatus, Scene, SimCameraFrame};
use crate::config::{Scenario, SimError, StageConfig};
use crate::performer::{Performer, Pose, JOINT_NAMES};
use crate::props;
use crate::rigid_props;
use crate::scenarios;
use crate::tracker;

/// Camera index used in [`frame_seed`] for the tracker's noise stream (no camera has it).
const TRACKER_STREAM: usize = 0xFFFF;

/// Ground truth of one genlock tick.
#[derive(Debug, Clone, PartialEq)]
pub struct TruthFrame {
    /// Stage time of the tick, s.
    pub time_s: f64,
    /// Marker centres, world, m, in [`Stage::marker_names`] order.
    pub markers: Vec<Point3<f64>>,
    /// Joint centres, world, m, in [`Stage::joint_names`] order.
    pub joints: Vec<Point3<f64>>,
    /// Per marker, the bitmask of cameras (bit `i` = camera `i`) whose frame for this tick emitted it
    /// as a blob of its own: not dropped, in the image, not occluded, not merged.
    pub seen_by: Vec<u64>,
    /// True `world_from_prop` of each rigid prop (`rigid-props`), in [`crate::rigid_props::RIGID_PROPS`]
    /// order; their markers are the last ones of `markers`.
    pub rigid_props: Vec<Isometry3<f64>>,
}

/// Ground truth of one tracker record.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerTruth {
    /// Record index: record `k` is sampled at device time `clock_offset_s + k / rate_hz` (negative
    /// before stage time 0).
    pub record: i64,
    /// Stage time the record was sampled at, s.
    pub time_s: f64,
    /// The device clock at that moment (as if never cleared by `Q0`), s.
    pub device_time_s: f64,
    /// Pose of the sensor (= the tracked segment's frame) in the world.
    pub world_from_sensor: Isometry3<f64>,
    /// Pose of the sensor in the tracker's source frame (what a noise-free device reports).
    pub source_from_sensor: Isometry3<f64>,
}

/// What the tracker measured for one record: the truth in the source frame plus position noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerMeasurement {
    /// The truth it was made from.
    pub truth: TrackerTruth,
    /// Measured sensor position in the source frame, m.
    pub position_source_m: Vector3<f64>,
    /// Measured sensor orientation in the source frame (`source_from_sensor` rotation).
    pub orientation_source: UnitQuaternion<f64>,
}

/// The simulated stage. Cheap to share: wrap it in an `Arc`.
#[derive(Debug, Clone)]
pub struct Stage {
    config: StageConfig,
    performer: Performer,
    cameras: Vec<CameraModel>,
    tracker_segment: usize,
    period_ns: i64,
    /// The active markers (`[sim.active-markers]`), when enabled.
    active: Option<crate::active::ActiveMarkers>,
}

impl Stage {
    /// Build the stage; fails when the configuration is out of range ([`StageConfig::validate`]).
    pub fn new(config: StageConfig) -> Result<Stage, SimError> {
        config.validate()?;
        let performer = Performer::new(config.marker_radius_m, config.walk_speed_m_s).with_gait(config.gait);
        let cameras = camera::ring_cameras(&config);
        let tracker_segment = Performer::segment_index(&config.tracker.segment).unwrap_or(0);
        let period_ns = (1e9 / config.rate_hz).round() as i64;
        let mut stage = Stage { config, performer, cameras, tracker_segment, period_ns, active: None };
        stage.active = crate::active::ActiveMarkers::new(&stage.config.active_markers, &stage.marker_names())?;
        Ok(stage)
    }

    /// The active markers (`[sim.active-markers]`), when enabled: which marker blinks which code.
    pub fn active_markers(&self) -> Option<&crate::active::ActiveMarkers> {
        self.active.as_ref()
    }

    /// The configuration.
    pub fn config(&self) -> &StageConfig {
        &self.config
    }

    /// The performer.
    pub fn performer(&self) -> &Performer {
        &self.performer
    }

    /// The ground-truth cameras (names `cam0..`), as a calibration.
    pub fn calibration(&self) -> Calibration {
        Calibration { cameras: self.cameras.clone() }
    }

    /// The ground-truth cameras.
    pub fn cameras(&self) -> &[CameraModel] {
        &self.cameras
    }

    /// Marker names, in the order of [`TruthFrame::markers`].
    pub fn marker_names(&self) -> Vec<String> {
        let mut names = self.scenario_marker_names();
        names.extend(rigid_props::marker_names(self.config.rigid_props));
        names
    }

    /// The scenario's own marker names (the rigid props' follow them).
    fn scenario_marker_names(&self) -> Vec<String> {
        match self.config.scenario {
            Scenario::Walk | Scenario::TPose | Scenario::Rom | Scenario::CrossingHands | Scenario::MarkerKnockedOff => {
                self.performer.markers().iter().map(|m| m.name.to_string()).collect()
            }
            Scenario::TwoPerformers => {
                let own = self.performer.markers().iter().map(|m| m.name.to_string());
                let second = self
                    .performer
                    .markers()
                    .iter()
                    .map(|m| format!("{}{}", scenarios::SECOND_PERFORMER_PREFIX, m.name));
                own.chain(second).collect()
            }
            Scenario::Wand => props::WAND_MARKER_NAMES.iter().map(|n| n.to_string()).collect(),
            Scenario::Lframe => props::LFRAME_MARKER_NAMES.iter().map(|n| n.to_string()).collect(),
        }
    }

    /// Joint names, in the order of [`TruthFrame::joints`].
    pub fn joint_names(&self) -> Vec<String> {
        JOINT_NAMES.iter().map(|n| n.to_string()).collect()
    }

    /// Genlock period, ns (`1e9 / rate_hz`, rounded).
    pub fn tick_period_ns(&self) -> i64 {
        self.period_ns
    }

    /// Stage time of genlock tick `tick`, s (`tick * tick_period_ns() * 1e-9`).
    pub fn tick_time_s(&self, tick: u64) -> f64 {
        tick as f64 * self.period_ns as f64 * 1e-9
    }

    /// The performer's pose at stage time `t`, s.
    ///
    /// The walk (with its starting T-pose, `t-pose-s`), the static T-pose, or the range of motion; for
    /// the prop scenarios (wand, L-frame), where no performer is in the volume, the walk.
    pub fn pose(&self, t: f64) -> Pose {
        match self.config.scenario {
            Scenario::TPose => self.performer.static_pose(t),
            Scenario::Rom => self.performer.rom_pose(t),
            Scenario::CrossingHands => scenarios::crossing_hands_pose(&self.performer, t, self.config.t_pose_s),
            // The first performer (the second's joints are not in the truth).
            Scenario::TwoPerformers => scenarios::two_performers_poses(&self.performer, t, self.config.t_pose_s).0,
            Scenario::Walk | Scenario::Wand | Scenario::Lframe | Scenario::MarkerKnockedOff => {
                self.performer.walk_pose(t, self.config.t_pose_s)
            }
        }
    }

    /// What the cameras see at tick `tick`: markers and capsules in the world.
    pub fn scene(&self, tick: u64) -> Scene {
        self.scene_at_time(self.tick_time_s(tick))
    }

    /// What the cameras see at stage time `t`, s (any time, not only a tick's: free-running cameras
    /// expose between ticks).
    pub fn scene_at_time(&self, t: f64) -> Scene {
        let mut scene = self.scenario_scene_at_time(t);
        scene.markers.extend(rigid_props::markers_at(self.config.rigid_props, t));
        scene
    }

    /// The scenario's own scene at stage time `t` (without the rigid props, which follow its markers).
    fn scenario_scene_at_time(&self, t: f64) -> Scene {
        let radius = self.performer.marker_radius_m();
        match self.config.scenario {
            Scenario::Walk | Scenario::TPose | Scenario::Rom | Scenario::CrossingHands => {
                let pose = self.pose(t);
                Scene {
                    markers: self.performer.marker_positions(&pose),
                    capsules: self.performer.world_capsules(&pose),
                    marker_radius_m: radius,
                }
            }
            Scenario::TwoPerformers => {
                let (a, b) = scenarios::two_performers_poses(&self.performer, t, self.config.t_pose_s);
                let mut markers = self.performer.marker_positions(&a);
                markers.extend(self.performer.marker_positions(&b));
                let mut capsules = self.performer.world_capsules(&a);
                capsules.extend(self.performer.world_capsules(&b));
                Scene { markers, capsules, marker_radius_m: radius }
            }
            Scenario::MarkerKnockedOff => {
                let pose = self.pose(t);
                let mut markers = self.performer.marker_positions(&pose);
                let k = self.performer.markers().iter().position(|m| m.name == scenarios::KNOCKED_OFF_MARKER);
                if let Some((k, slot)) = k.and_then(|k| markers.get_mut(k).map(|s| (k, s))) {
                    let attached = |s: f64| {
                        let p = self.pose(s);
                        self.performer.marker_positions(&p).get(k).copied().unwrap_or_else(Point3::origin)
                    };
                    if let Some(fallen) = scenarios::knocked_off_marker(attached, t, radius) {
                        *slot = fallen;
                    }
                }
                Scene { markers, capsules: self.performer.world_capsules(&pose), marker_radius_m: radius }
            }
            Scenario::Wand => Scene {
                markers: props::wand_markers(t, self.config.wand_length_m),
                capsules: Vec::new(),
                marker_radius_m: radius,
            },
            Scenario::Lframe => {
                Scene { markers: props::lframe_markers(radius), capsules: Vec::new(), marker_radius_m: radius }
            }
        }
    }

    /// The clock of free-running camera `camera` ([`crate::camera::CameraClock`]); `None` beyond the
    /// ring. Defined whether or not the stage is free-running (a genlocked stage does not use it).
    pub fn camera_clock(&self, camera: usize) -> Option<camera::CameraClock> {
        camera::camera_clocks(&self.config).get(camera).copied()
    }

    /// Free-running camera `camera`'s frame `frame`: the scene at the frame's exposure time
    /// ([`crate::camera::CameraClock::frame_time_s`]) rendered with the frame index in place of the tick
    /// (noise, drops and reflections drawn from `frame_seed(seed, camera, frame)`). A camera index
    /// beyond the ring gives a dropped frame.
    pub fn render_free(&self, camera: usize, frame: u64) -> SimCameraFrame {
        let Some(clock) = self.camera_clock(camera) else {
            return SimCameraFrame { dropped: true, centroids: Vec::new(), truth: Vec::new() };
        };
        let t = clock.frame_time_s(frame);
        let mut f = self.render_scene(camera, frame, &self.scene_at_time(t)).0;
        self.add_flash(camera, t, &mut f);
        f
    }

    /// A flash's blob ([`camera::flash_blob`]) appended to a frame that was not dropped.
    fn add_flash(&self, camera: usize, t_mid: f64, frame: &mut SimCameraFrame) {
        if frame.dropped || self.config.flash_at_s.is_empty() {
            return;
        }
        if let Some(b) = self.cameras.get(camera).and_then(|m| camera::flash_blob(&self.config, m, t_mid)) {
            frame.centroids.push(b);
            frame.truth.push(None);
        }
    }

    /// Marker centres at stage time `t`, s (world, m, [`Stage::marker_names`] order): the truth for any
    /// instant.
    pub fn markers_at_time(&self, t: f64) -> Vec<Point3<f64>> {
        self.scene_at_time(t).markers
    }

    /// Camera `camera`'s frame for tick `tick` (see [`crate::camera`] for the recipe). A camera index
    /// beyond the ring gives a dropped frame.
    pub fn render(&self, camera: usize, tick: u64) -> SimCameraFrame {
        let mut f = self.render_scene(camera, tick, &self.scene(tick)).0;
        self.add_flash(camera, self.tick_time_s(tick), &mut f);
        f
    }

    /// Camera `camera`'s frame for tick `tick` and every marker's status in it.
    pub fn render_detailed(&self, camera: usize, tick: u64) -> (SimCameraFrame, Vec<MarkerStatus>) {
        self.render_scene(camera, tick, &self.scene(tick))
    }

    fn render_scene(&self, camera: usize, tick: u64, scene: &Scene) -> (SimCameraFrame, Vec<MarkerStatus>) {
        match self.cameras.get(camera) {
            Some(model) => match &self.active {
                None => camera::render(&self.config, camera, model, tick, scene),
                Some(a) => {
                    let lit = a.lit_mask(scene.markers.len(), tick);
                    camera::render_lit(&self.config, camera, model, tick, scene, Some(&lit))
                }
            },
            None => (
                SimCameraFrame { dropped: true, centroids: Vec::new(), truth: Vec::new() },
                vec![MarkerStatus::Dropped; scene.markers.len()],
            ),
        }
    }

    /// Bitmask of the markers (bit `m` = marker `m`; the set has 41 < 64) that camera `camera` emitted as
    /// blobs of their own at tick `tick`.
    pub fn visible_markers(&self, camera: usize, tick: u64) -> u64 {
        let (_, status) = self.render_detailed(camera, tick);
        status
            .iter()
            .enumerate()
            .filter(|(m, s)| **s == MarkerStatus::Emitted && *m < 64)
            .fold(0u64, |acc, (m, _)| acc | (1u64 << m))
    }

    /// Ground truth of tick `tick`: markers, joints, and which cameras emitted each marker.
    pub fn truth(&self, tick: u64) -> TruthFrame {
        let time_s = self.tick_time_s(tick);
        let pose = self.pose(time_s);
        let scene = self.scene(tick);
        let mut seen_by = vec![0u64; scene.markers.len()];
        for cam in 0..self.cameras.len().min(64) {
            let (frame, _) = self.render_scene(cam, tick, &scene);
            for m in frame.truth.iter().flatten() {
                seen_by[*m] |= 1u64 << cam;
            }
        }
        TruthFrame {
            time_s,
            markers: scene.markers,
            joints: pose.joint_positions(),
            seen_by,
            rigid_props: rigid_props::poses_at(self.config.rigid_props, time_s),
        }
    }

    /// The tracker source's pose in the world (see [`crate::tracker`]).
    pub fn world_from_source(&self) -> Isometry3<f64> {
        tracker::world_from_source()
    }

    /// Maps world points into the tracker's source frame (the inverse of [`Stage::world_from_source`]).
    pub fn source_from_world(&self) -> Isometry3<f64> {
        tracker::world_from_source().inverse()
    }

    /// `1 + clock_drift_ppm * 1e-6`: device seconds per stage second.
    pub fn tracker_rate_ratio(&self) -> f64 {
        1.0 + self.config.tracker.clock_drift_ppm * 1e-6
    }

    /// The tracker's device clock at stage time `t`, s: `t * (1 + drift) + offset`.
    pub fn tracker_device_time_s(&self, t: f64) -> f64 {
        t * self.tracker_rate_ratio() + self.config.tracker.clock_offset_s
    }

    /// Stage time at which tracker record `record` is sampled, s: records are evenly spaced on the
    /// device clock, `record / rate_hz` device seconds after stage time 0.
    pub fn tracker_record_time_s(&self, record: u64) -> f64 {
        self.tracker_record_time_signed(i64::try_from(record).unwrap_or(i64::MAX))
    }

    /// As [`Stage::tracker_record_time_s`], for any record index: the device streams before stage
    /// time 0 too (records with negative indices, the performer's motion being defined for all times).
    pub fn tracker_record_time_signed(&self, record: i64) -> f64 {
        record as f64 / (self.config.tracker.rate_hz * self.tracker_rate_ratio())
    }

    /// The first tracker record sampled at or after stage time `t` (0 for `t <= 0`).
    pub fn tracker_record_at_or_after(&self, t: f64) -> u64 {
        u64::try_from(self.tracker_record_at_or_after_signed(t)).unwrap_or(0)
    }

    /// The first tracker record (of any sign) sampled at or after stage time `t`.
    pub fn tracker_record_at_or_after_signed(&self, t: f64) -> i64 {
        let k = (t * self.config.tracker.rate_hz * self.tracker_rate_ratio()).ceil() as i64;
        // Guard the rounding of the product: step back while the previous record is still due.
        if self.tracker_record_time_signed(k - 1) >= t {
            k - 1
        } else {
            k
        }
    }

    /// Ground truth of tracker record `record`; `None` when the stage has no tracker.
    pub fn tracker_truth(&self, record: u64) -> Option<TrackerTruth> {
        self.tracker_truth_signed(i64::try_from(record).ok()?)
    }

    /// As [`Stage::tracker_truth`], for any record index (negative: before stage time 0).
    pub fn tracker_truth_signed(&self, record: i64) -> Option<TrackerTruth> {
        if !self.config.tracker.enabled {
            return None;
        }
        let time_s = self.tracker_record_time_signed(record);
        let pose = self.pose(time_s);
        let world_from_sensor = *pose.world_from_segment.get(self.tracker_segment)?;
        Some(TrackerTruth {
            record,
            time_s,
            device_time_s: self.tracker_device_time_s(time_s),
            world_from_sensor,
            source_from_sensor: self.source_from_world() * world_from_sensor,
        })
    }

    /// What the tracker measures for record `record`: [`Stage::tracker_truth`] in the source frame with
    /// Gaussian position noise (`position_noise_m` per axis, drawn from
    /// `Pcg64Mcg::seed_from_u64(frame_seed(seed, 0xFFFF, record as u64))`). The orientation is exact.
    pub fn tracker_measurement(&self, record: u64) -> Option<TrackerMeasurement> {
        self.tracker_measurement_signed(i64::try_from(record).ok()?)
    }

    /// As [`Stage::tracker_measurement`], for any record index (negative: before stage time 0).
    pub fn tracker_measurement_signed(&self, record: i64) -> Option<TrackerMeasurement> {
        let truth = self.tracker_truth_signed(record)?;
        let mut rng = Pcg64Mcg::seed_from_u64(frame_seed(self.config.seed, TRACKER_STREAM, record as u64));
        let sigma = self.config.tracker.position_noise_m;
        let mut n = || -> f64 { StandardNormal.sample(&mut rng) };
        let noise = Vector3::new(n(), n(), n()) * sigma;
        Some(TrackerMeasurement {
            truth,
            position_source_m: truth.source_from_sensor.translation.vector + noise,
            orientation_source: truth.source_from_sensor.rotation,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stage() -> Stage {
        Stage::new(StageConfig::default()).unwrap()
    }

    #[test]
    fn stage_is_send_sync() {
        fn check<T: Send + Sync>() {}
        check::<Stage>();
    }

    #[test]
    fn bad_config_is_rejected() {
        let cfg = StageConfig { cameras: 40, ..StageConfig::default() };
        let e = Stage::new(cfg).unwrap_err().to_string();
        assert!(e.contains("cameras") && e.contains("2..=32"), "{e}");
    }

    #[test]
    fn ticks_and_names() {
        let s = stage();
        assert_eq!(s.tick_period_ns(), 8_333_333);
        assert!((s.tick_time_s(120) - 0.99999996).abs() < 1e-12);
        assert_eq!(s.marker_names().len(), 41);
        assert!(s.joint_names().len() >= 15);
        let cal = s.calibration();
        assert_eq!(cal.cameras.len(), 8);
        assert_eq!(cal.cameras[3].name, "cam3");
    }

    #[test]
    fn seen_by_matches_renders() {
        let s = stage();
        for tick in [0u64, 17, 333] {
            let truth = s.truth(tick);
            for cam in 0..8 {
                let frame = s.render(cam, tick);
                let vis = s.visible_markers(cam, tick);
                for m in 0..truth.markers.len() {
                    let in_frame = frame.truth.contains(&Some(m));
                    assert_eq!(in_frame, truth.seen_by[m] & (1 << cam) != 0);
                    assert_eq!(in_frame, vis & (1 << m) != 0);
                }
            }
        }
    }

    #[test]
    fn tracker_record_timing() {
        let s = stage();
        let t = s.tracker_record_time_s(240);
        assert!((t - 1.0 / (1.0 + 40e-6)).abs() < 1e-12);
        assert!((s.tracker_device_time_s(t) - 3601.0).abs() < 1e-9);
        for k in [0u64, 1, 239, 240, 100_000] {
            let tk = s.tracker_record_time_s(k);
            assert_eq!(s.tracker_record_at_or_after(tk), k);
            assert_eq!(s.tracker_record_at_or_after(tk + 1e-6), k + 1);
        }
        for k in [-1i64, -240, -100_001] {
            let tk = s.tracker_record_time_signed(k);
            assert!(tk < 0.0);
            assert_eq!(s.tracker_record_at_or_after_signed(tk), k);
            assert_eq!(s.tracker_record_at_or_after_signed(tk + 1e-6), k + 1);
        }
        assert_eq!(s.tracker_record_at_or_after(-5.0), 0);
        let tr = s.tracker_truth(10).unwrap();
        let head = s.pose(tr.time_s).world_from_segment[4];
        assert!((tr.world_from_sensor.translation.vector - head.translation.vector).norm() < 1e-12);
        let back = s.world_from_source() * tr.source_from_sensor;
        assert!((back.translation.vector - head.translation.vector).norm() < 1e-12);
        let m = s.tracker_measurement(10).unwrap();
        let err = (m.position_source_m - tr.source_from_sensor.translation.vector).norm();
        assert!(err < 0.005, "noise 0.5 mm per axis: {err}");
        let off = Stage::new(StageConfig {
            tracker: crate::config::TrackerConfig { enabled: false, ..Default::default() },
            ..Default::default()
        })
        .unwrap();
        assert!(off.tracker_truth(0).is_none());
    }
}
