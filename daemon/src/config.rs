//! The daemon's configuration: strict TOML (unknown keys are errors, with line and column), with an
//! embedded default that runs the simulated stage.
//!
//! Lookup order: `--config FILE`, else the embedded default ([`DEFAULT_CONFIG`]). (The service reads
//! `/etc/mocapd/mocapd.toml` through `--config` in its unit file.)

use std::path::{Path, PathBuf};

use mocap_engine::reconstruct::ReconstructionParams;
use mocap_engine::track::TrackerParams;
use mocap_sim::StageConfig;
use serde::{Deserialize, Serialize};

/// The embedded default configuration: the built-in simulated stage.
pub const DEFAULT_CONFIG: &str = include_str!("default.toml");

/// The whole configuration file.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct Config {
    /// Which stage runs: `sim` (the built-in simulated stage) is the only kind so far.
    pub stage: StageSection,
    /// The simulated stage's settings (used when `stage.kind = "sim"`).
    #[serde(default)]
    pub sim: StageConfig,
    /// Acquisition settings.
    #[serde(default)]
    pub acquisition: AcquisitionConfig,
    /// Reconstruction settings.
    #[serde(default)]
    pub reconstruction: ReconstructionParams,
    /// Tracking settings.
    #[serde(default)]
    pub tracking: TrackerParams,
    /// Recording settings.
    #[serde(default)]
    pub recording: RecordingConfig,
    /// Live streaming servers (each off unless enabled).
    #[serde(default)]
    pub stream: crate::stream::StreamConfig,
    /// The live skeleton solve (off unless a marker set is given).
    #[serde(default)]
    pub skeleton: crate::live_skeleton::SkeletonConfig,
    /// The control API (Unix socket, optional loopback TCP with a bearer token).
    #[serde(default)]
    pub control: ControlConfig,
    /// The Prometheus metrics endpoint (off unless `listen` is set).
    #[serde(default)]
    pub metrics: MetricsConfig,
    /// The device supervisor: re-opening lost devices.
    #[serde(default)]
    pub supervisor: SupervisorConfig,
    /// Blob detection for cameras that send pixels (V4L2).
    #[serde(default)]
    pub detection: crate::camera_detect::DetectionConfig,
    /// Marker rigid bodies (`[[rigid-body]]` tables), solved after tracking on every frame.
    #[serde(default)]
    pub rigid_body: Vec<crate::pipeline::RigidBodyConfig>,
    /// Tuning of the marker rigid-body solver (`[rigid-tracking]`).
    #[serde(default)]
    pub rigid_tracking: mocap_engine::track::rigid::RigidParams,
    /// Labels from active markers' blinking codes (`[active-markers]`, off by default).
    #[serde(default)]
    pub active_markers: crate::active_markers::ActiveMarkersConfig,
}

/// `[control]`: the control API.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct ControlConfig {
    /// The Unix socket (`mocapd run --socket PATH` overrides it). Empty = no control socket unless
    /// `--socket` is given. The unit file passes `/run/mocapd/control.sock`.
    pub socket: Option<PathBuf>,
    /// Group that owns the socket (mode 0660); empty or a group that does not exist = the daemon's group.
    pub socket_group: String,
    /// Optional loopback TCP listener, e.g. `127.0.0.1:7373` (requests need `Authorization: Bearer`).
    pub tcp: Option<String>,
    /// File holding the bearer token for `tcp` (one line; required when `tcp` is set).
    pub token_file: Option<PathBuf>,
    /// Largest request body accepted, bytes.
    pub max_body_bytes: usize,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            socket: None,
            socket_group: "mocap".into(),
            tcp: None,
            token_file: None,
            max_body_bytes: 65_536,
        }
    }
}

/// `[metrics]`: Prometheus text format over HTTP.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct MetricsConfig {
    /// Listen address, loopback only (e.g. `127.0.0.1:9464`); absent = off.
    pub listen: Option<String>,
}

/// `[supervisor]`: how lost devices come back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct SupervisorConfig {
    /// First re-open delay after a device is lost, ms (doubled after each failure).
    pub backoff_initial_ms: u64,
    /// Longest re-open delay, ms (at most 5000).
    pub backoff_max_ms: u64,
    /// A device with no sample for this long is degraded, ms.
    pub degraded_after_ms: u64,
    /// Devices that may be missing at start (selectors); the others must open for READY=1.
    pub optional: Vec<String>,
}

impl Default for SupervisorConfig {
    fn default() -> Self {
        SupervisorConfig { backoff_initial_ms: 100, backoff_max_ms: 5000, degraded_after_ms: 500, optional: Vec::new() }
    }
}

/// `[stage]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct StageSection {
    /// Stage kind.
    pub kind: StageKind,
    /// Device selectors to open; empty = every device the stage lists. Real hardware is named here
    /// (`v4l2:/dev/video0`, `liberty:serial:/dev/ttyUSB0:115200`, ...; `mocap devices` lists them),
    /// beside or instead of the simulated stage's devices.
    #[serde(default)]
    pub devices: Vec<String>,
    /// Stage calibration file (mocapd's TOML, as `mocap calibrate wand` writes it); a relative path is
    /// taken from the configuration file's folder. Absent: the simulator's own (true) cameras.
    #[serde(default)]
    pub calibration: Option<PathBuf>,
    /// How camera frames are grouped into frame sets: `genlock` (by the genlock tick each frame
    /// carries; the default) or `timestamps` (free-running cameras: by kernel timestamp on a common
    /// frame clock at the stage rate, each camera's 2D points interpolated to the set's time, one
    /// camera frame of latency; see `daemon/src/freerun.rs`). Frames with a tick are assembled by it
    /// in either mode.
    #[serde(default)]
    pub sync: SyncMode,
}

/// `[stage] sync`: frame-set assembly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SyncMode {
    /// By genlock tick.
    #[default]
    Genlock,
    /// By kernel timestamp, with 2D interpolation (free-running cameras).
    Timestamps,
    /// As `Timestamps`, after each camera's stamp offset is estimated from the images
    /// (`[acquisition.estimate]`; see `daemon/src/freerun.rs`).
    Estimate,
}

/// Stage kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StageKind {
    /// The built-in simulated stage.
    Sim,
}

/// `[acquisition]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct AcquisitionConfig {
    /// Per-device queue capacity, samples (drop-oldest beyond it; every drop counted).
    pub queue_capacity: usize,
    /// How long after a genlock tick's first sample the frame set waits for missing cameras, ms.
    pub assembly_window_ms: f64,
    /// A camera sample further than this from its frame set's median host time is out of sync, ms.
    pub sync_tolerance_ms: f64,
    /// Free-running cameras (`[stage] sync = "timestamps"`): a camera whose measured frame rate is
    /// further than this from the stage rate, percent, is warned about (and counted).
    pub rate_band_pct: f64,
    /// Free-running cameras: how their 2D points are brought to the set's time
    /// (`[acquisition.resample]`: `interpolation` = `quadratic` | `linear` | `nearest`, `gate-px`,
    /// `clock-window`, `max-distance-frames`).
    pub resample: mocap_engine::reconstruct::resample::ResampleParams,
    /// Free-running cameras with untrusted stamps (`[stage] sync = "estimate"`): how their offsets
    /// are estimated (`[acquisition.estimate]`).
    pub estimate: crate::freerun::EstimateConfig,
}

impl Default for AcquisitionConfig {
    fn default() -> Self {
        AcquisitionConfig {
            queue_capacity: 512,
            assembly_window_ms: 25.0,
            sync_tolerance_ms: 1.0,
            rate_band_pct: 1.0,
            resample: mocap_engine::reconstruct::resample::ResampleParams::default(),
            estimate: crate::freerun::EstimateConfig::default(),
        }
    }
}

/// `[recording]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct RecordingConfig {
    /// Root folder of takes: `<takes-dir>/<session>/<take>/`.
    pub takes_dir: PathBuf,
    /// Session folder name; empty = today's date (UTC, YYYY-MM-DD).
    pub session: String,
    /// How often buffered take data is written out, ms (at most 100: the crash-loss bound).
    pub flush_interval_ms: u64,
    /// No take starts when the takes folder's file system has less free space than this, MiB; a take
    /// that brings it below half of this is closed cleanly (the daemon keeps running).
    pub min_free_mb: u64,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        RecordingConfig {
            takes_dir: PathBuf::from("takes"),
            session: String::new(),
            flush_interval_ms: 50,
            min_free_mb: 512,
        }
    }
}

/// A configuration error, as one line: what and where.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML is malformed or has unknown keys / bad values.
    #[error("{origin}:{line}:{column}: {message}")]
    Parse {
        /// File name (or `<embedded default>`).
        origin: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        column: usize,
        /// What is wrong.
        message: String,
    },
    /// A value is out of range.
    #[error("{origin}: {message}")]
    Invalid {
        /// File name.
        origin: String,
        /// What is wrong.
        message: String,
    },
}

impl Config {
    /// Load `path`, or the embedded default when `None`.
    pub fn load(path: Option<&Path>) -> Result<Config, ConfigError> {
        Config::load_with_text(path).map(|(c, _)| c)
    }

    /// Load `path` (or the embedded default) and also return its text, as recorded in takes.
    pub fn load_with_text(path: Option<&Path>) -> Result<(Config, String), ConfigError> {
        match path {
            None => Ok((Config::parse(DEFAULT_CONFIG, "<embedded default>")?, DEFAULT_CONFIG.to_string())),
            Some(p) => {
                let text =
                    std::fs::read_to_string(p).map_err(|source| ConfigError::Read { path: p.to_path_buf(), source })?;
                let mut cfg = Config::parse(&text, &p.display().to_string())?;
                if let (Some(cal), Some(dir)) = (&cfg.stage.calibration, p.parent()) {
                    if cal.is_relative() {
                        cfg.stage.calibration = Some(dir.join(cal));
                    }
                }
                if let Some(dir) = p.parent() {
                    for b in &mut cfg.rigid_body {
                        if let Some(from) = b.markers_from.as_mut().filter(|f| f.is_relative()) {
                            *from = dir.join(&*from);
                        }
                    }
                }
                Ok((cfg, text))
            }
        }
    }

    /// Parse and check a configuration text; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let cfg: Config = toml::from_str(text).map_err(|e| {
            let (line, column) = e.span().map(|s| line_col(text, s.start)).unwrap_or((1, 1));
            ConfigError::Parse {
                origin: origin.to_string(),
                line,
                column,
                message: e.message().replace('\n', " ").trim().to_string(),
            }
        })?;
        cfg.check().map_err(|message| ConfigError::Invalid { origin: origin.to_string(), message })?;
        Ok(cfg)
    }

    fn check(&self) -> Result<(), String> {
        self.sim.validate().map_err(|e| format!("[sim] {e}"))?;
        self.acquisition.estimate.validate()?;
        if self.acquisition.queue_capacity < 4 {
            return Err("[acquisition] queue-capacity must be at least 4".into());
        }
        if !(self.acquisition.assembly_window_ms > 0.0 && self.acquisition.assembly_window_ms <= 1000.0) {
            return Err("[acquisition] assembly-window-ms must be in (0, 1000]".into());
        }
        if !(1..=100).contains(&self.recording.flush_interval_ms) {
            return Err("[recording] flush-interval-ms must be 1..=100 (it bounds what a crash loses)".into());
        }
        for d in &self.stage.devices {
            d.parse::<mocap_drivers::Selector>().map_err(|e| format!("[stage] devices: {e}"))?;
        }
        if self.supervisor.backoff_max_ms > 5000 || self.supervisor.backoff_initial_ms == 0 {
            return Err("[supervisor] backoff-initial-ms must be > 0 and backoff-max-ms at most 5000".into());
        }
        self.detection.validate()?;
        crate::pipeline::check_rigid_bodies(&self.rigid_body, &self.rigid_tracking)?;
        self.active_markers.check()?;
        if self.control.tcp.is_some() && self.control.token_file.is_none() {
            return Err("[control] tcp needs token-file (the bearer token clients must send)".into());
        }
        if let Some(l) = &self.metrics.listen {
            check_loopback(l).map_err(|e| format!("[metrics] listen: {e}"))?;
        }
        if let Some(l) = &self.control.tcp {
            check_loopback(l).map_err(|e| format!("[control] tcp: {e}"))?;
        }
        Ok(())
    }
}

/// A listen address must be `IP:PORT` on the loopback range (the control and metrics endpoints are
/// never exposed to the network).
fn check_loopback(addr: &str) -> Result<(), String> {
    let a: std::net::SocketAddr = addr.parse().map_err(|e| format!("{addr:?} is not IP:PORT ({e})"))?;
    if !a.ip().is_loopback() {
        return Err(format!("{addr} is not a loopback address (use 127.0.0.1 or [::1])"));
    }
    Ok(())
}

/// 1-based line and column of byte offset `pos` in `text`.
fn line_col(text: &str, pos: usize) -> (usize, usize) {
    let before = &text[..pos.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let column = before.rsplit('\n').next().map(|l| l.chars().count()).unwrap_or(0) + 1;
    (line, column)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_default_parses() {
        let c = Config::load(None).unwrap();
        assert_eq!(c.stage.kind, StageKind::Sim);
    }

    #[test]
    fn unknown_key_names_key_and_line() {
        let text = "[stage]\nkind = \"sim\"\n\n[sim]\nseed = 3\nbogus-key = 1\n";
        let e = Config::parse(text, "x.toml").unwrap_err().to_string();
        assert!(e.starts_with("x.toml:6:1:"), "{e}");
        assert!(e.contains("bogus-key"), "{e}");
        assert!(!e.contains('\n'));
    }

    #[test]
    fn rigid_bodies_parse_and_are_checked() {
        let text = "[stage]\nkind = \"sim\"\n[rigid-tracking]\ndistance-tolerance-m = 0.003\n\n[[rigid-body]]\nname = \
                    \"wand\"\nid = 7\nmarkers = [[0, 0, 0], [0.112, 0, 0], [0.031, 0.083, 0], [-0.047, 0.052, 0.024]]\n";
        let c = Config::parse(text, "x.toml").unwrap();
        assert_eq!(c.rigid_body.len(), 1);
        assert_eq!(c.rigid_body[0].id, Some(7));
        assert!((c.rigid_tracking.distance_tolerance_m - 0.003).abs() < 1e-12);
        let e = Config::parse(&text.replace("[0.031, 0.083, 0], [-0.047, 0.052, 0.024]", "[0.2, 0.001, 0]"), "x.toml")
            .unwrap_err();
        assert!(e.to_string().contains("one line"), "{e}");
        let e = Config::parse(&text.replace("id = 7", "idd = 7"), "x.toml").unwrap_err().to_string();
        assert!(e.contains("x.toml:8:1") && e.contains("idd"), "{e}");
    }

    #[test]
    fn bad_value_is_reported() {
        let text = "[stage]\nkind = \"sim\"\n[recording]\nflush-interval-ms = 500\n";
        let e = Config::parse(text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("flush-interval-ms"), "{e}");
        let text = "[stage]\nkind = \"sim\"\ndevices = [\"sim:lidar:0\"]\n";
        let e = Config::parse(text, "x.toml").unwrap_err().to_string();
        assert!(e.contains("unknown simulated device kind"), "{e}");
    }
}
