//! The simulated stage's settings (`[sim]` in mocapd's TOML) and the crate's error type.
//!
//! Every key is optional: a missing key takes its [`Default`] value, an unknown key is an error.
//! [`StageConfig::validate`] checks ranges; its messages name the key (kebab-case, as written in the
//! file) and the allowed range.

use serde::{Deserialize, Serialize};

use crate::performer::JOINT_NAMES;

/// Errors of the simulator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A configuration value is out of range; the message names the key and the allowed range.
    #[error("`{key}` = {value}: {allowed}")]
    Config {
        /// The key, kebab-case as in the TOML file (`rate-hz`, `tracker.segment`).
        key: &'static str,
        /// The value given, formatted.
        value: String,
        /// What is allowed ("allowed 1..=480 Hz").
        allowed: String,
    },
}

/// Settings of the simulated stage.
///
/// Units are SI (metres, seconds, hertz); pixel quantities say so in their name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct StageConfig {
    /// Seed of every random choice the stage makes (noise, reflections, drops, per-camera lens
    /// variation). Same seed, same stage, bit for bit.
    pub seed: u64,
    /// Camera genlock rate, Hz (allowed 1..=480).
    pub rate_hz: f64,
    /// Number of cameras on the ring (allowed 2..=32).
    pub cameras: u32,
    /// Sensor width, pixels (allowed 64..=8192).
    pub width: u32,
    /// Sensor height, pixels (allowed 64..=8192).
    pub height: u32,
    /// Focal length, pixels (allowed 100..=20000). The default, 840 px on a 1280 x 1024 sensor with
    /// the cameras 5 m from the centre, keeps the whole 4 x 4 x 2.5 m volume in every camera's image.
    pub focal_px: f64,
    /// Radius of the camera ring around the volume's vertical axis, m (allowed 3..=20: the 4 x 4 m
    /// floor's corners are 2.83 m out).
    pub ring_radius_m: f64,
    /// Brown-Conrady distortion `k1, k2, p1, p2, k3` (OpenCV order) of a nominal lens; each camera's
    /// lens deviates from it by up to +-10 % per coefficient, deterministically from the seed.
    /// Each coefficient allowed in -1..=1.
    pub distortion: [f64; 5],
    /// Gaussian centroid noise: the RMS of the 2D centroid error, pixels (allowed 0..=10). Each axis
    /// gets an independent Gaussian of standard deviation `noise-px / sqrt(2)`, so the radial RMS error
    /// of a blob is `noise-px` (the way camera makers and reprojection residuals quote it).
    pub noise_px: f64,
    /// Mean number of false blobs (reflections) per camera frame, Poisson-distributed, at uniformly
    /// random pixels (allowed 0..=100).
    pub false_blobs_per_frame: f64,
    /// Probability that a camera frame is lost entirely (allowed 0..=1).
    pub drop_probability: f64,
    /// Marker radius, m (allowed 0.001..=0.05; the default 0.007 is a 14 mm marker).
    pub marker_radius_m: f64,
    /// Walking speed of the performer along its path, m/s (allowed 0..=2.5; 0 stands still).
    pub walk_speed_m_s: f64,
    /// Seconds the walk scenario holds a T-pose at its start before it blends into the walk over
    /// [`crate::performer::T_POSE_BLEND_S`] (allowed 0..=3600; 0 walks from the first frame). Takes
    /// that start in a T-pose can be labelled automatically. The crossing-hands, two-performers and
    /// marker-knocked-off scenarios start the same way.
    pub t_pose_s: f64,
    /// How the performer walks: `circle` (joint angles scripted along the circle, the feet sliding a
    /// little) or `planted` (each stance foot flat and still on the floor, the legs solved from the
    /// pelvis to the footprints; [`crate::performer::Gait`]).
    pub gait: crate::performer::Gait,
    /// What the cameras see: the walking performer, a calibration wand, or an L-frame
    /// (see [`crate::props`]).
    pub scenario: Scenario,
    /// Wand length, end marker to end marker, m (allowed 0.1..=2; scenario `wand`).
    pub wand_length_m: f64,
    /// Marker rigid bodies carried through the volume on top of the scenario's markers (allowed
    /// 0..=3; see [`crate::rigid_props`]): a head band, a hand tool, a camera rig, in that order.
    pub rigid_props: u32,
    /// Active markers (`[sim.active-markers]`): LEDs blinking an identity code in step with the
    /// genlock (see [`crate::active`]).
    pub active_markers: crate::active::ActiveMarkersConfig,
    /// The electromagnetic tracker.
    pub tracker: TrackerConfig,
    /// Injected device faults (`[[sim.faults]]`), for testing the daemon's supervisor.
    pub faults: Vec<Fault>,
    /// What the cameras send: `centroids` (detected on board, the default) or `images` (pixels rendered
    /// by [`crate::image`], which mocapd detects with its `[detection]` settings).
    pub camera_output: crate::image::CameraOutput,
    /// How image-mode cameras render (`[sim.image]`: bits, background, noise, motion blur, reflections).
    pub image: crate::image::ImageConfig,
    /// Cameras without genlock: each camera exposes on its own clock (a random offset of up to
    /// `camera-clock-offset-max-s`, a rate error of up to `camera-drift-ppm`, stamp jitter of
    /// `camera-jitter-us`); its frames carry no tick, and their host stamp is the mid-exposure time
    /// (see [`crate::camera::CameraClock`]). The daemon assembles them with `[stage] sync = "timestamps"`.
    pub free_running: bool,
    /// Free-running cameras: largest clock offset, s; each camera's first exposure is at a uniform
    /// random stage time in `[0, max)` (allowed 0..=1; the default is one frame at 120 Hz).
    pub camera_clock_offset_max_s: f64,
    /// Free-running cameras: largest clock rate error, ppm; each camera's drift is uniform in
    /// `[-max, max]` (allowed 0..=1000; crystals of consumer cameras are within about 100 ppm).
    pub camera_drift_ppm: f64,
    /// Free-running cameras: Gaussian jitter of each frame's host stamp, standard deviation, us
    /// (allowed 0..=10000; USB frame stamps jitter by tens of microseconds).
    pub camera_jitter_us: f64,
    /// Free-running cameras: per-camera clocks replacing the random draws (`[[sim.camera-clocks]]`),
    /// e.g. a camera configured off its rate.
    pub camera_clocks: Vec<CameraClockConfig>,
    /// Free-running cameras: largest stamp latency, s: each camera's host stamps are late by its own
    /// constant latency, uniform in `[0, max)` (allowed 0..=1; default 0: stamps are true). Stamps
    /// that lie so, by an offset the daemon cannot see from the stamps, are a USB stack stamping at
    /// the end of a transfer or UVC cameras with pipelines of different depths; `[stage] sync =
    /// "estimate"` recovers the offsets from the images.
    pub camera_stamp_latency_max_s: f64,
    /// Stage times of flashes every camera sees, s (each allowed 0..=86400; default none): while a
    /// flash is lit (`flash-duration-s`), every camera frame whose exposure it lights gets one very
    /// large blob (see [`crate::camera::flash_blob`]).
    pub flash_at_s: Vec<f64>,
    /// How long each flash lasts, s (allowed 0.001..=10; default 0.05: an LED slate, longer than an
    /// exposure plus a frame period, so one frame is wholly lit and the first and last in part).
    pub flash_duration_s: f64,
}

/// One free-running camera's clock, replacing its random draws (see [`StageConfig::free_running`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct CameraClockConfig {
    /// The camera's index on the ring.
    pub camera: u32,
    /// Its first exposure's stage time, s (allowed 0..=1); absent = the random draw.
    #[serde(default)]
    pub offset_s: Option<f64>,
    /// Its rate error, ppm (allowed -100000..=100000, +-10 %: a camera off its configured rate);
    /// absent = the random draw.
    #[serde(default)]
    pub drift_ppm: Option<f64>,
    /// Its stamp latency, s (allowed 0..=1; see `camera-stamp-latency-max-s`); absent = the random
    /// draw.
    #[serde(default)]
    pub stamp_latency_s: Option<f64>,
}

/// One injected device fault, in stage time (tick / rate, s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct Fault {
    /// The device's name: `cam0`.. or `tracker0`.
    pub device: String,
    /// What happens.
    pub kind: FaultKind,
    /// When it starts, stage time, s (allowed 0..=86400).
    pub at_s: f64,
    /// How long it lasts, s (allowed 0..=3600; `clock-jump` ignores it).
    #[serde(default)]
    pub for_s: f64,
    /// `clock-jump`: the step of the device clock, ms (allowed -1e6..=1e6).
    #[serde(default)]
    pub jump_ms: f64,
}

/// Kinds of [`Fault`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FaultKind {
    /// The device is pulled: reads fail with "disconnected" and opens fail until it is back.
    Unplug,
    /// The device sends nothing (reads time out), then carries on.
    Stall,
    /// A camera sends NaN and out-of-image centroids; the tracker sends garbled bytes.
    Corrupt,
    /// The tracker's device clock steps by `jump-ms` at `at-s` (cameras have no device clock).
    ClockJump,
    /// The reader of a camera is slow: each read takes 1.5 frame periods longer, so the camera's
    /// four-buffer queue overflows and it loses its oldest frames (seen as gaps in its sequence).
    SlowConsumer,
}

impl Fault {
    /// Whether stage time `t` is inside the fault.
    pub fn active_at(&self, t: f64) -> bool {
        t >= self.at_s && t < self.at_s + self.for_s
    }
}

/// What the stage's cameras look at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scenario {
    /// The walking performer and its 41 markers.
    #[default]
    Walk,
    /// A 3-marker calibration wand waved through the volume.
    Wand,
    /// A 4-marker L-frame lying still on the floor at the origin.
    Lframe,
    /// A static trial: the performer standing still in the T-pose at the origin, facing +x
    /// ([`crate::performer::Performer::static_pose`]).
    TPose,
    /// A range-of-motion trial at the origin ([`crate::performer::Performer::rom_pose`]).
    Rom,
    /// Stepping in place with the feet crossing, clapping and crossing the hands past each other
    /// ([`crate::scenarios::crossing_hands_pose`]): markers of the two hands pass within ~3.3 cm.
    CrossingHands,
    /// Two performers walking on offset circles that pass near each other
    /// ([`crate::scenarios::two_performers_poses`]); the second one's markers are named `p2_*`.
    TwoPerformers,
    /// The walk, with one marker (`RWRA`) falling off at a set time and lying on the floor
    /// ([`crate::scenarios::knocked_off_marker`]).
    MarkerKnockedOff,
}

/// Settings of the simulated electromagnetic tracker (a Polhemus Liberty with one sensor).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct TrackerConfig {
    /// Whether the stage has the tracker (`sim:tracker:0`).
    pub enabled: bool,
    /// Record rate on the device's own clock, Hz (allowed 1..=960; a Liberty runs at 240).
    pub rate_hz: f64,
    /// The body segment wearing the sensor: one of the performer's joint names
    /// ([`crate::performer::JOINT_NAMES`]), e.g. `head`, `pelvis`, `l_wrist`.
    pub segment: String,
    /// Device clock reading at stage time 0, s (allowed 0..=1e6, so the u32 ms timestamp does not wrap
    /// for days): device time = stage time * (1 + drift) + offset.
    pub clock_offset_s: f64,
    /// Device clock rate error, parts per million (allowed -1000..=1000; positive = device clock fast).
    pub clock_drift_ppm: f64,
    /// Gaussian position noise, standard deviation per axis, m (allowed 0..=0.1).
    pub position_noise_m: f64,
}

impl Default for StageConfig {
    fn default() -> Self {
        StageConfig {
            seed: 1,
            rate_hz: 120.0,
            cameras: 8,
            width: 1280,
            height: 1024,
            focal_px: 1150.0,
            ring_radius_m: 4.0,
            distortion: [-0.06, 0.015, 0.0004, -0.0003, 0.0],
            noise_px: 0.3,
            false_blobs_per_frame: 0.5,
            drop_probability: 0.0,
            marker_radius_m: 0.007,
            walk_speed_m_s: 1.2,
            t_pose_s: 0.0,
            gait: crate::performer::Gait::Circle,
            scenario: Scenario::Walk,
            wand_length_m: 0.5,
            rigid_props: 0,
            active_markers: crate::active::ActiveMarkersConfig::default(),
            tracker: TrackerConfig::default(),
            faults: Vec::new(),
            camera_output: crate::image::CameraOutput::Centroids,
            image: crate::image::ImageConfig::default(),
            free_running: false,
            camera_clock_offset_max_s: 1.0 / 120.0,
            camera_drift_ppm: 100.0,
            camera_jitter_us: 50.0,
            camera_clocks: Vec::new(),
            camera_stamp_latency_max_s: 0.0,
            flash_at_s: Vec::new(),
            flash_duration_s: 0.05,
        }
    }
}

impl Default for TrackerConfig {
    fn default() -> Self {
        TrackerConfig {
            enabled: true,
            rate_hz: 240.0,
            segment: "head".to_string(),
            clock_offset_s: 3600.0,
            clock_drift_ppm: 40.0,
            position_noise_m: 0.0005,
        }
    }
}

fn check_f64(key: &'static str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<(), SimError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(SimError::Config { key, value: format!("{v}"), allowed: format!("allowed {lo}..={hi}{unit}") })
    }
}

fn check_u32(key: &'static str, v: u32, lo: u32, hi: u32, unit: &str) -> Result<(), SimError> {
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(SimError::Config { key, value: format!("{v}"), allowed: format!("allowed {lo}..={hi}{unit}") })
    }
}

impl StageConfig {
    /// Check every value against its allowed range. The error names the first offending key.
    ///
    /// ```
    /// let mut c = mocap_sim::StageConfig::default();
    /// assert!(c.validate().is_ok());
    /// c.rate_hz = 1000.0;
    /// let e = c.validate().unwrap_err().to_string();
    /// assert!(e.contains("rate-hz") && e.contains("1..=480"), "{e}");
    /// ```
    pub fn validate(&self) -> Result<(), SimError> {
        check_f64("rate-hz", self.rate_hz, 1.0, 480.0, " Hz")?;
        check_u32("cameras", self.cameras, 2, 32, "")?;
        check_u32("width", self.width, 64, 8192, " px")?;
        check_u32("height", self.height, 64, 8192, " px")?;
        check_f64("focal-px", self.focal_px, 100.0, 20000.0, " px")?;
        check_f64("ring-radius-m", self.ring_radius_m, 3.0, 20.0, " m")?;
        for (i, &k) in self.distortion.iter().enumerate() {
            const NAMES: [&str; 5] = [
                "distortion[0] (k1)",
                "distortion[1] (k2)",
                "distortion[2] (p1)",
                "distortion[3] (p2)",
                "distortion[4] (k3)",
            ];
            check_f64(NAMES[i], k, -1.0, 1.0, "")?;
        }
        check_f64("noise-px", self.noise_px, 0.0, 10.0, " px")?;
        for f in &self.faults {
            check_f64("faults.at-s", f.at_s, 0.0, 86400.0, " s")?;
            check_f64("faults.for-s", f.for_s, 0.0, 3600.0, " s")?;
            check_f64("faults.jump-ms", f.jump_ms, -1e6, 1e6, " ms")?;
            let known = f.device == "tracker0"
                || f.device.strip_prefix("cam").and_then(|n| n.parse::<u32>().ok()).is_some_and(|n| n < self.cameras);
            if !known {
                return Err(SimError::Config {
                    key: "faults.device",
                    value: f.device.clone(),
                    allowed: format!("allowed cam0..cam{} or tracker0", self.cameras.saturating_sub(1)),
                });
            }
            if f.kind == FaultKind::ClockJump && f.device != "tracker0" {
                return Err(SimError::Config {
                    key: "faults.kind",
                    value: "clock-jump".into(),
                    allowed: "clock-jump applies to tracker0 only (cameras have no device clock)".into(),
                });
            }
        }
        check_f64("false-blobs-per-frame", self.false_blobs_per_frame, 0.0, 100.0, "")?;
        check_f64("drop-probability", self.drop_probability, 0.0, 1.0, "")?;
        check_f64("marker-radius-m", self.marker_radius_m, 0.001, 0.05, " m")?;
        check_f64("walk-speed-m-s", self.walk_speed_m_s, 0.0, 2.5, " m/s")?;
        check_f64("t-pose-s", self.t_pose_s, 0.0, 3600.0, " s")?;
        check_f64("wand-length-m", self.wand_length_m, 0.1, 2.0, " m")?;
        self.image.validate()?;
        self.active_markers.validate()?;
        if self.active_markers.enabled && self.free_running {
            return Err(SimError::Config {
                key: "active-markers.enabled",
                value: "true".into(),
                allowed: "not with free-running cameras (the LEDs blink in step with the genlock)".into(),
            });
        }
        if self.active_markers.enabled && self.camera_output == crate::image::CameraOutput::Images {
            return Err(SimError::Config {
                key: "active-markers.enabled",
                value: "true".into(),
                allowed: "only with camera-output = \"centroids\" (not simulated for images)".into(),
            });
        }
        check_u32("rigid-props", self.rigid_props, 0, crate::rigid_props::MAX_PROPS, "")?;
        let t = &self.tracker;
        check_f64("tracker.rate-hz", t.rate_hz, 1.0, 960.0, " Hz")?;
        if !JOINT_NAMES.contains(&t.segment.as_str()) {
            return Err(SimError::Config {
                key: "tracker.segment",
                value: format!("{:?}", t.segment),
                allowed: format!("allowed: one of {}", JOINT_NAMES.join(", ")),
            });
        }
        check_f64("tracker.clock-offset-s", t.clock_offset_s, 0.0, 1e6, " s")?;
        check_f64("tracker.clock-drift-ppm", t.clock_drift_ppm, -1000.0, 1000.0, " ppm")?;
        check_f64("tracker.position-noise-m", t.position_noise_m, 0.0, 0.1, " m")?;
        check_f64("camera-clock-offset-max-s", self.camera_clock_offset_max_s, 0.0, 1.0, " s")?;
        check_f64("camera-drift-ppm", self.camera_drift_ppm, 0.0, 1000.0, " ppm")?;
        check_f64("camera-jitter-us", self.camera_jitter_us, 0.0, 10_000.0, " us")?;
        for c in &self.camera_clocks {
            check_u32("camera-clocks.camera", c.camera, 0, self.cameras.saturating_sub(1), "")?;
            if let Some(o) = c.offset_s {
                check_f64("camera-clocks.offset-s", o, 0.0, 1.0, " s")?;
            }
            if let Some(d) = c.drift_ppm {
                check_f64("camera-clocks.drift-ppm", d, -100_000.0, 100_000.0, " ppm")?;
            }
            if let Some(l) = c.stamp_latency_s {
                check_f64("camera-clocks.stamp-latency-s", l, 0.0, 1.0, " s")?;
            }
        }
        check_f64("camera-stamp-latency-max-s", self.camera_stamp_latency_max_s, 0.0, 1.0, " s")?;
        for &f in &self.flash_at_s {
            check_f64("flash-at-s", f, 0.0, 86_400.0, " s")?;
        }
        check_f64("flash-duration-s", self.flash_duration_s, 0.001, 10.0, " s")?;
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::float_cmp)] // defaults are exact literals
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        StageConfig::default().validate().unwrap();
    }

    #[test]
    fn out_of_range_names_key_and_range() {
        type Case = (Box<dyn Fn(&mut StageConfig)>, &'static str, &'static str);
        let cases: Vec<Case> = vec![
            (Box::new(|c| c.rate_hz = 0.5), "rate-hz", "1..=480"),
            (Box::new(|c| c.rate_hz = f64::NAN), "rate-hz", "1..=480"),
            (Box::new(|c| c.cameras = 1), "cameras", "2..=32"),
            (Box::new(|c| c.cameras = 33), "cameras", "2..=32"),
            (Box::new(|c| c.drop_probability = 1.5), "drop-probability", "0..=1"),
            (Box::new(|c| c.distortion[1] = 3.0), "k2", "-1..=1"),
            (Box::new(|c| c.tracker.segment = "tail".into()), "tracker.segment", "head"),
            (Box::new(|c| c.tracker.clock_drift_ppm = 1e4), "tracker.clock-drift-ppm", "-1000..=1000"),
        ];
        for (mutate, key, range) in cases {
            let mut c = StageConfig::default();
            mutate(&mut c);
            let e = c.validate().unwrap_err().to_string();
            assert!(e.contains(key) && e.contains(range), "{e}");
        }
    }

    #[test]
    fn unknown_keys_are_rejected_and_missing_keys_default() {
        let e = toml::from_str::<StageConfig>("seed = 3\nbogus-key = 1\n").unwrap_err().to_string();
        assert!(e.contains("bogus-key"), "{e}");
        let e = toml::from_str::<StageConfig>("[tracker]\nrate = 1\n").unwrap_err().to_string();
        assert!(e.contains("rate"), "{e}");
        let c: StageConfig = toml::from_str("rate-hz = 240.0\n[tracker]\nsegment = \"pelvis\"\n").unwrap();
        assert_eq!(c.rate_hz, 240.0);
        assert_eq!(c.cameras, 8);
        assert_eq!(c.tracker.segment, "pelvis");
        assert_eq!(c.tracker.rate_hz, 240.0);
        c.validate().unwrap();
    }
}
