//! mocap-sim: mocapd's deterministic simulated stage.
//!
//! A walking performer wearing a 41-marker Plug-in-Gait-style marker set, a ring of genlocked
//! cameras that render the markers as 2D centroids (lens distortion, noise, occlusion by the body,
//! merged blobs, reflections, dropped frames), and an electromagnetic tracker on one body segment that
//! plays a Polhemus Liberty over its real wire protocol, with its own drifting clock.
//!
//! Everything is a pure function of the [`StageConfig`] (seed included) and the genlock tick or tracker
//! record asked for, so the daemon's evaluation can recompute exactly what each device emitted and
//! compare against [`Stage::truth`].
//!
//! - [`config`]: [`StageConfig`] / [`TrackerConfig`] (the `[sim]` TOML section) and [`SimError`].
//! - [`performer`]: skeleton, procedural gait, marker set, body capsules.
//! - [`camera`]: the camera ring and the centroid renderer.
//! - [`image`]: the image renderer, for cameras that send pixels (`camera-output = "images"`).
//! - [`active`]: active markers blinking identity codes (`[sim.active-markers]`).
//! - [`props`]: the calibration wand and the L-frame (scenarios `wand` and `lframe`).
//! - [`tracker`]: the source frame and [`SimLibertyTransport`], the device end of the Liberty wire.
//! - [`stage`]: [`Stage`], the whole stage, and its ground truth ([`TruthFrame`], [`TrackerTruth`]).
//! - [`armature`]: a joint-encoder armature on a simulated CAN bus (CANopen SYNC + TPDOs), and the
//!   skeleton pose of decoded joint angles.
//! - [`factory`]: [`SimFactory`], the stage's devices behind the `Factory` / `Driver` traits.
//!
//! Conventions (as the rest of mocapd): SI units; world right-handed, z up, origin on the floor at the
//! centre of the 4 x 4 x 2.5 m volume; poses named `a_from_b`; quaternions w, x, y, z at the wire.
//!
//! ```
//! use std::sync::Arc;
//! use mocap_sim::{Stage, StageConfig};
//!
//! let stage = Arc::new(Stage::new(StageConfig::default()).unwrap());
//! let frame = stage.render(0, 42);
//! assert_eq!(frame, stage.render(0, 42)); // deterministic
//! let truth = stage.truth(42);
//! assert_eq!(truth.markers.len(), 41);
//! ```

pub mod active;
pub mod armature;
pub mod camera;
pub mod config;
pub mod factory;
pub mod fastrak;
pub mod flock;
pub mod hid;
pub mod image;
pub mod measure;
pub mod performer;
pub mod props;
pub mod rigid_props;
pub mod scenarios;
pub mod stage;
pub mod tracker;

pub use active::{ActiveMarkers, ActiveMarkersConfig};
pub use camera::CameraClock;
pub use camera::{MarkerStatus, Scene, SimCameraFrame};
pub use config::{CameraClockConfig, Fault, FaultKind, Scenario, SimError, StageConfig, TrackerConfig};
pub use factory::{SimCameraDriver, SimFactory, SimTrackerDriver};
pub use image::{CameraOutput, ImageConfig, ImageRenderer, SimImage};
pub use performer::Performer;
pub use stage::{Stage, TrackerMeasurement, TrackerTruth, TruthFrame};
pub use tracker::{SimLibertyStats, SimLibertyTransport};
