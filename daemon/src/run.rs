//! `mocapd run`: the service. It opens the stage's devices under the [`crate::supervisor`] (one thread
//! per device feeding bounded queues, re-opened with backoff when lost), assembles frame sets in the
//! acquisition core, reconstructs them in the live pipeline, streams them, and records takes when asked
//! (`--record` at start, or `start`/`stop` over the control API). SIGTERM/SIGINT end the run after
//! closing the take in progress; SIGHUP reloads the configuration (devices added and removed without a
//! restart; a bad file keeps the old configuration running and says why). Under systemd it reports
//! `READY=1` once every required device streams, `STATUS=` every second and `WATCHDOG=1` from this
//! loop itself, so a hung pipeline is restarted.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex, PoisonError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mocap_drivers::time::{monotonic_now, realtime_now_ns};
use mocap_drivers::{DeviceClass, DeviceIndex, DeviceInfo, Driver, Factory, HostTime, Selector};
use mocap_engine::camera::calibration::Calibration;
use mocap_engine::camera::CameraModel;
use mocap_sim::{SimFactory, Stage};
use serde::Serialize;

use crate::bus::{QueueStats, SampleBus};
use crate::config::Config;
use crate::control::{
    ApiError, CalibrationLoaded, CameraSettings, ControlHandler, DeviceStatus, LoadCalibration, StartTake, Status,
    TakeEntry, TakeInfo,
};
use crate::core::{AcquisitionCore, CoreStats, Event};
use crate::evaluate::{Accuracy, Evaluator};
use crate::live_skeleton::LiveSkeleton;
use crate::metrics::{Exposition, Labels};
use crate::pipeline::LivePipeline;
use crate::recorder::{ActiveTake, DiskGuard, RecMsg};
use crate::service::Notifier;
use crate::stream::{
    self, LatencyHistogram, LiveFrame, LiveMarker, LiveRigidBody, ServerStats, ServerSummary, StreamHub, StreamModel,
};
use crate::supervisor::{self, DeviceCommand, DeviceHealth, DeviceThreadArgs, Opener, SupervisorEvent};
use crate::take::{self, Frame3D, TakeDevice, TakeMetadata, TakeWriter};

/// What `mocapd run` was asked to do.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The configuration.
    pub config: Config,
    /// The configuration's text (recorded in the take).
    pub config_text: String,
    /// The configuration file, re-read on SIGHUP (`None`: the embedded default, nothing to reload).
    pub config_path: Option<PathBuf>,
    /// Stop after this long (stage time); `None` = until `stop` is set.
    pub duration: Option<Duration>,
    /// Record a take from the start.
    pub record: bool,
    /// Override of the takes folder.
    pub takes_dir: Option<PathBuf>,
    /// The control socket (`--socket`; overrides `[control] socket`).
    pub socket: Option<PathBuf>,
    /// Set by SIGHUP: reload the configuration.
    pub reload: Option<Arc<AtomicBool>>,
}

/// Errors that stop a run before or while it starts.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The takes folder cannot be written.
    #[error("cannot record: {0} (choose another folder with --takes DIR or fix its permissions)")]
    Takes(#[from] take::TakeError),
    /// The simulated stage's settings are invalid.
    #[error("simulated stage: {0}")]
    Stage(String),
    /// A device could not be opened or started.
    #[error("device {selector}: {source}")]
    Device {
        /// Its selector.
        selector: String,
        /// Why.
        source: mocap_drivers::DriverError,
    },
    /// A camera has no entry in the calibration.
    #[error("camera {0} is not in the stage calibration: calibrate it or remove it from [stage] devices")]
    Uncalibrated(String),
    /// The stage calibration file could not be read.
    #[error("stage calibration: {0} (fix [stage] calibration, or remove it to use the simulator's cameras)")]
    Calibration(String),
    /// A bad selector in the configuration.
    #[error("{0}")]
    Selector(String),
    /// A thread could not be started.
    #[error("cannot start thread: {0}")]
    Thread(std::io::Error),
    /// A streaming server could not start.
    #[error("{0}")]
    Stream(#[from] stream::StreamError),
    /// The live skeleton's settings are invalid.
    #[error("[skeleton]: {0}")]
    Skeleton(String),
    /// The control API or the metrics endpoint could not start.
    #[error("control API: {0}")]
    Control(String),
    /// A marker rigid body could not be set up (its `markers-from` file, or its id).
    #[error("{0}")]
    RigidBody(String),
}

/// Per-device figures of a run.
#[derive(Debug, Clone, Serialize)]
pub struct DeviceSummary {
    /// Device name.
    pub name: String,
    /// Its selector.
    pub selector: String,
    /// Samples read from the driver.
    pub samples: u64,
    /// Read errors other than timeouts.
    pub errors: u64,
    /// Times the supervisor found it lost.
    pub losses: u64,
    /// Samples the device itself skipped (gaps in its sequence numbers), before mocapd saw them.
    pub sequence_gaps: u64,
    /// Queue counters.
    pub queue: QueueStats,
}

/// The run summary (`--summary-json`). The first eight keys are a contract.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// Frames (frame sets) reconstructed.
    pub frames: u64,
    /// Camera frame rate, Hz.
    pub frame_rate_hz: f64,
    /// Cameras in the stage.
    pub cameras: usize,
    /// Markers on the simulated performer.
    pub markers_truth: usize,
    /// Frames mocapd lost: samples dropped from full queues plus camera samples that arrived after their
    /// frame set had gone (device-side losses are `camera_frames_missing`).
    pub frames_dropped: u64,
    /// Mean reconstructed points per frame.
    pub points_per_frame_mean: f64,
    /// RMS 3D error against the simulator's truth, m (null off the simulator).
    pub rms_error_m: Option<f64>,
    /// The take folder, when recording.
    pub take_dir: Option<PathBuf>,
    /// Mean fraction of truth markers seen by >= 2 cameras that were reconstructed.
    pub reconstructed_fraction_mean: Option<f64>,
    /// Lowest per-frame fraction.
    pub reconstructed_fraction_min: Option<f64>,
    /// Frames below 95 %.
    pub frames_below_95pct: Option<u64>,
    /// Reconstructed points matching no truth marker, per frame.
    pub unmatched_points_per_frame: Option<f64>,
    /// Camera frames missing from frame sets (the 2D drop count).
    pub camera_frames_missing: u64,
    /// Camera views out of sync.
    pub out_of_sync: u64,
    /// Wall time of the acquisition, s.
    pub wall_time_s: f64,
    /// Acquisition core counters.
    pub core: CoreStats,
    /// Per-device figures.
    pub devices: Vec<DeviceSummary>,
    /// Tracker clock fits: device name -> (drift ppm, jitter us).
    pub clock_fits: Vec<ClockFitSummary>,
    /// Recording error of the take `--record` started, if its recorder failed (the run went on
    /// without it); `mocapd run --record` then exits non-zero.
    pub recording_error: Option<String>,
    /// Every take that did not close cleanly during the run (folder and why), `--record`'s included.
    pub take_errors: Vec<String>,
    /// Accuracy details.
    pub accuracy: Option<Accuracy>,
    /// Live streaming servers.
    pub streams: Vec<ServerSummary>,
    /// Camera samples read after the end of a `--duration` run (not part of it; counted so every
    /// sample is accounted for).
    pub camera_samples_after_end: u64,
    /// Free-running cameras: measured rates, rate warnings and estimated offsets (null with genlock).
    pub free_run: Option<crate::freerun::FreeRunReport>,
}

/// A device clock's fit at the end of the run.
#[derive(Debug, Clone, Serialize)]
pub struct ClockFitSummary {
    /// Device name.
    pub device: String,
    /// Estimated drift of host vs device clock, ppm.
    pub drift_ppm: f64,
    /// Residual jitter, microseconds.
    pub jitter_us: f64,
    /// Device clock steps detected (each restarted the fit).
    pub steps: u64,
}

/// Sets its flag when dropped: threads watching the flag end on every return path.
struct StopOnDrop(Arc<AtomicBool>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// A configured device at start: its selector, whether it is required, and its driver when opened.
type FirstOpen = (Selector, bool, Option<Box<dyn Driver>>);

/// A device under supervision.
struct Dev {
    health: Arc<DeviceHealth>,
    stop: Arc<AtomicBool>,
    commands: mpsc::Sender<DeviceCommand>,
    handle: Option<JoinHandle<()>>,
    /// Removed by a reload (its thread stopped).
    removed: bool,
    /// Whether READY=1 waits for it.
    required: bool,
}

/// A control request for the pipeline thread, with where to answer.
enum ControlCmd {
    Start(StartTake, mpsc::Sender<Result<TakeInfo, ApiError>>),
    Stop(mpsc::Sender<Result<TakeInfo, ApiError>>),
    Calibration(LoadCalibration, mpsc::Sender<Result<CalibrationLoaded, ApiError>>),
    Camera(String, CameraSettings, mpsc::Sender<Result<CameraSettings, ApiError>>),
}

/// What the control API and the metrics read while the pipeline runs.
struct Shared {
    started: Instant,
    frame_rate_hz: f64,
    frames: AtomicU64,
    devices: Mutex<Vec<Arc<DeviceHealth>>>,
    take: Mutex<Option<TakeInfo>>,
    takes_root: PathBuf,
    degraded_after: Duration,
    commands: Mutex<mpsc::Sender<ControlCmd>>,
    bus: Arc<SampleBus>,
    /// Capture (median exposure stamp) to frame reconstructed.
    pipeline_latency: Mutex<LatencyHistogram>,
    /// Time the live processing of one frame set takes (correspondence, triangulation, tracking,
    /// rigid bodies, and labelling + skeleton when configured).
    processing_latency: Mutex<LatencyHistogram>,
    servers: Vec<(&'static str, Arc<ServerStats>)>,
    take_bytes_total: AtomicU64,
    takes_started: AtomicU64,
    takes_failed: AtomicU64,
    stopping: AtomicBool,
    /// Takes that did not close cleanly: (folder, why).
    take_errors: Mutex<Vec<(PathBuf, String)>>,
    /// Free-running cameras' figures (set once the pipeline is built).
    freerun: Mutex<Option<Arc<Mutex<crate::freerun::FreeRunReport>>>>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    fn device_status(&self, now: HostTime) -> Vec<DeviceStatus> {
        let queues = self.bus.stats();
        lock(&self.devices)
            .iter()
            .map(|h| {
                let info = h.info();
                DeviceStatus {
                    name: info.as_ref().map(|i| i.name.clone()).unwrap_or_else(|| h.selector.to_string()),
                    selector: h.selector.to_string(),
                    class: info.as_ref().map(|i| class_name(i.class)).unwrap_or("unknown").to_string(),
                    state: h.state(now, self.degraded_after),
                    rate_hz: h.rate_hz(now),
                    samples: h.samples.load(Ordering::Relaxed),
                    drops: queues.get(usize::from(h.index.0)).map(|q| q.dropped).unwrap_or(0),
                    errors: h.errors.load(Ordering::Relaxed),
                    losses: h.losses.load(Ordering::Relaxed),
                    latency_p50_us: h.latency_us(0.5),
                    latency_p99_us: h.latency_us(0.99),
                    last_error: h.last_error(),
                }
            })
            .collect()
    }

    /// Send a command to the pipeline thread and wait (at most 5 s) for its answer.
    fn ask<T>(&self, make: impl FnOnce(mpsc::Sender<Result<T, ApiError>>) -> ControlCmd) -> Result<T, ApiError> {
        if self.stopping.load(Ordering::Relaxed) {
            return Err(ApiError::unavailable("mocapd is shutting down"));
        }
        let (tx, rx) = mpsc::channel();
        if lock(&self.commands).send(make(tx)).is_err() {
            return Err(ApiError::unavailable("the pipeline has stopped"));
        }
        rx.recv_timeout(Duration::from_secs(5))
            .map_err(|_| ApiError::unavailable("the pipeline did not answer within 5 s"))?
    }
}

fn class_name(c: DeviceClass) -> &'static str {
    match c {
        DeviceClass::Camera => "camera",
        DeviceClass::PoseTracker => "pose-tracker",
        DeviceClass::Genlock => "genlock",
    }
}

impl ControlHandler for Shared {
    fn status(&self) -> Status {
        Status {
            version: format!("mocapd {}", env!("CARGO_PKG_VERSION")),
            uptime_s: self.started.elapsed().as_secs_f64(),
            stage: "sim".into(),
            frame_rate_hz: self.frame_rate_hz,
            frames: self.frames.load(Ordering::Relaxed),
            devices: self.device_status(monotonic_now()),
            take: lock(&self.take).clone(),
        }
    }

    fn takes(&self) -> Result<Vec<TakeEntry>, ApiError> {
        list_takes(&self.takes_root).map_err(|e| ApiError::new(500, "internal", e))
    }

    fn start_take(&self, req: &StartTake) -> Result<TakeInfo, ApiError> {
        self.ask(|tx| ControlCmd::Start(req.clone(), tx))
    }

    fn stop_take(&self) -> Result<TakeInfo, ApiError> {
        self.ask(ControlCmd::Stop)
    }

    fn load_calibration(&self, req: &LoadCalibration) -> Result<CalibrationLoaded, ApiError> {
        self.ask(|tx| ControlCmd::Calibration(req.clone(), tx))
    }

    fn set_camera(&self, camera: &str, req: &CameraSettings) -> Result<CameraSettings, ApiError> {
        self.ask(|tx| ControlCmd::Camera(camera.to_string(), req.clone(), tx))
    }

    fn metrics(&self) -> String {
        render_metrics(self)
    }
}

/// The takes under `root` (`<root>/<session>/<take>/take.json`), oldest first.
pub fn list_takes(root: &Path) -> Result<Vec<TakeEntry>, String> {
    let mut out: Vec<(i64, TakeEntry)> = Vec::new();
    let sessions = match std::fs::read_dir(root) {
        Ok(r) => r,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(format!("cannot list {}: {e}", root.display())),
    };
    for s in sessions.flatten() {
        let Ok(takes) = std::fs::read_dir(s.path()) else { continue };
        for t in takes.flatten() {
            let dir = t.path();
            let Ok(text) = std::fs::read_to_string(dir.join(take::META_FILE)) else { continue };
            let Ok(meta) = serde_json::from_str::<TakeMetadata>(&text) else { continue };
            let bytes = std::fs::read_dir(&dir)
                .map(|r| r.flatten().filter_map(|f| f.metadata().ok()).map(|m| m.len()).sum())
                .unwrap_or(0);
            out.push((
                meta.start_wall_clock_ns,
                TakeEntry {
                    name: meta.take,
                    session: meta.session,
                    path: dir,
                    start_utc: Some(meta.start_utc),
                    complete: meta.complete,
                    bytes,
                },
            ));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0).then_with(|| a.1.path.cmp(&b.1.path)));
    Ok(out.into_iter().map(|(_, e)| e).collect())
}

/// Everything the pipeline thread owns about cameras: which device feeds which calibration slot.
struct Slots {
    devices: Vec<DeviceIndex>,
    models: Vec<CameraModel>,
    sim: Vec<usize>,
}

/// Run the stage until the duration passes or `stop` is set. `on_recording` is called once a take
/// folder given by `--record` exists (the CLI prints it).
pub fn run(
    opts: &RunOptions,
    stop: Arc<AtomicBool>,
    on_recording: &dyn Fn(&std::path::Path),
) -> Result<RunSummary, RunError> {
    let mut cfg = opts.config.clone();
    let notifier = Notifier::from_env();
    // 1. Where takes go: checked before any device starts.
    let takes_root = opts.takes_dir.clone().unwrap_or_else(|| cfg.recording.takes_dir.clone());
    if opts.record {
        take::check_takes_root(&takes_root)?;
    }
    // 2. The stage.
    let stage = Arc::new(Stage::new(cfg.sim.clone()).map_err(|e| RunError::Stage(e.to_string()))?);
    let mut stage_cal = match &cfg.stage.calibration {
        None => stage.calibration(),
        Some(path) => read_calibration(path).map_err(RunError::Calibration)?,
    };
    let rate = cfg.sim.rate_hz;
    let start = monotonic_now().plus_ns(200_000_000);
    let factory = Arc::new(SimFactory::new(stage.clone(), start));
    // The simulated stage's devices first; any other selector goes to the hardware factory (serial
    // trackers, V4L2 cameras, HID, GPIO, CAN). The supervisor stamps each sample with its bus index.
    let opener: Opener = {
        let f = factory.clone();
        let hardware = Arc::new(mocap_drivers::hardware::HardwareFactory::new());
        Arc::new(move |sel: &Selector, index: DeviceIndex| match sel {
            Selector::Sim { .. } => f.open_indexed(sel, index),
            _ => mocap_drivers::Factory::open(hardware.as_ref(), sel),
        })
    };
    let selectors = stage_selectors(&cfg, &factory)?;

    // 3. Open every required device now (an error stops the start with a clear message); optional
    // ones are opened by their supervisor thread, with backoff.
    let mut first: Vec<FirstOpen> = Vec::new();
    for (i, sel) in selectors.iter().enumerate() {
        let required = !is_optional(&cfg, sel);
        let drv = if required {
            Some(
                opener(sel, DeviceIndex(i as u16))
                    .map_err(|source| RunError::Device { selector: sel.to_string(), source })?,
            )
        } else {
            None
        };
        first.push((sel.clone(), required, drv));
    }
    let mut slots = Slots { devices: Vec::new(), models: Vec::new(), sim: Vec::new() };
    for (i, (sel, _, drv)) in first.iter().enumerate() {
        if let Some(d) = drv {
            if d.info().class == DeviceClass::Camera {
                add_slot(&mut slots, &stage_cal, DeviceIndex(i as u16), sel, &d.info().name)?;
            }
        }
    }
    let calibration = Calibration { cameras: slots.models.clone() };
    let infos: Vec<Option<DeviceInfo>> = first.iter().map(|(_, _, d)| d.as_ref().map(|d| d.info().clone())).collect();

    // 4. Live streaming servers (before the devices start: a port in use stops the run first).
    let mut rigid_ids: Vec<(DeviceIndex, u32)> = infos
        .iter()
        .enumerate()
        .filter(|(_, i)| i.as_ref().is_some_and(|i| i.class == DeviceClass::PoseTracker))
        .enumerate()
        .map(|(k, (d, _))| (DeviceIndex(d as u16), k as u32 + 1))
        .collect();
    // Marker rigid bodies: learned now from their files (an error stops the start), streamed with ids
    // after the trackers'.
    let marker_defs = crate::pipeline::load_rigid_bodies(&cfg.rigid_body).map_err(RunError::RigidBody)?;
    let marker_ids = marker_body_ids(&cfg.rigid_body, &rigid_ids)?;
    let model = Arc::new(StreamModel {
        frame_rate_hz: rate,
        cameras: calibration.cameras.len() as u32,
        rigid_bodies: rigid_ids
            .iter()
            .map(|(d, id)| (*id, infos[usize::from(d.0)].as_ref().map(|i| i.name.clone()).unwrap_or_default()))
            .chain(marker_ids.iter().zip(&cfg.rigid_body).map(|(id, b)| (*id, b.name.clone())))
            .collect(),
        software: format!("mocapd {}", env!("CARGO_PKG_VERSION")),
    });
    let hub = Arc::new(StreamHub::new());
    let stream_stop = Arc::new(AtomicBool::new(false));
    let servers = stream::start_all(&cfg.stream, hub.clone(), model, stream_stop.clone())?;
    let _stop_servers = StopOnDrop(stream_stop.clone());
    for s in &servers {
        tracing::info!(server = s.name, endpoint = %s.endpoint, "streaming");
    }

    // 5. Shared state, the control API and the metrics endpoint.
    let bus = Arc::new(SampleBus::new(first.len(), cfg.acquisition.queue_capacity));
    let (cmd_tx, cmd_rx) = mpsc::channel::<ControlCmd>();
    let shared = Arc::new(Shared {
        started: Instant::now(),
        frame_rate_hz: rate,
        frames: AtomicU64::new(0),
        devices: Mutex::new(Vec::new()),
        take: Mutex::new(None),
        takes_root: takes_root.clone(),
        degraded_after: Duration::from_millis(cfg.supervisor.degraded_after_ms),
        commands: Mutex::new(cmd_tx),
        bus: bus.clone(),
        pipeline_latency: Mutex::new(LatencyHistogram::default()),
        processing_latency: Mutex::new(LatencyHistogram::default()),
        servers: servers.iter().map(|s| (s.name, s.stats.clone())).collect(),
        take_bytes_total: AtomicU64::new(0),
        takes_started: AtomicU64::new(0),
        takes_failed: AtomicU64::new(0),
        stopping: AtomicBool::new(false),
        take_errors: Mutex::new(Vec::new()),
        freerun: Mutex::new(None),
    });
    let control_stop = Arc::new(AtomicBool::new(false));
    let _stop_control = StopOnDrop(control_stop.clone());
    let socket = opts.socket.clone().or_else(|| cfg.control.socket.clone());
    let control = crate::control::server::start(&cfg.control, socket.as_deref(), shared.clone(), control_stop.clone())
        .map_err(|e| RunError::Control(e.to_string()))?;
    let metrics = crate::control::server::start_metrics(
        &cfg.metrics,
        shared.clone(),
        control_stop.clone(),
        crate::control::server::ServerOptions::default(),
    )
    .map_err(|e| RunError::Control(e.to_string()))?;

    // 6. Device threads.
    let (sup_tx, sup_rx) = mpsc::channel::<SupervisorEvent>();
    let dev_stop_all = Arc::new(AtomicBool::new(false));
    let _stop_devices = StopOnDrop(dev_stop_all.clone());
    let mut devs: Vec<Dev> = Vec::new();
    for (i, (sel, required, drv)) in first.into_iter().enumerate() {
        let mut drv = drv;
        if let Some(d) = drv.as_mut() {
            d.start().map_err(|source| RunError::Device { selector: sel.to_string(), source })?;
        }
        let dev = spawn_device(&opener, sel, DeviceIndex(i as u16), drv, required, &bus, &sup_tx, &cfg)?;
        lock(&shared.devices).push(dev.health.clone());
        devs.push(dev);
    }

    // 7. A take from the start (--record).
    let mut take_slot: Option<ActiveTake> = None;
    let mut last_take_dir = None;
    let mut first_take_dir: Option<PathBuf> = None;
    let mut closers: Vec<JoinHandle<()>> = Vec::new();
    let take_ctx = TakeContext { start, rate, cfg_text: opts.config_text.clone(), takes_root: takes_root.clone() };
    if opts.record {
        let t = start_take(&take_ctx, &cfg, None, &devs, &slots, &stage_cal).map_err(|e| match e {
            StartError::Take(t) => RunError::Takes(t),
            StartError::Api(a) => RunError::Control(a.message),
        })?;
        on_recording(&t.dir);
        last_take_dir = Some(t.dir.clone());
        first_take_dir = Some(t.dir.clone());
        shared.takes_started.fetch_add(1, Ordering::Relaxed);
        take_slot = Some(t);
    }

    // 8. The pipeline, on this thread (built as `mocap reconstruct` builds it).
    if cfg.stage.sync == crate::config::SyncMode::Genlock && cfg.sim.free_running {
        tracing::warn!(
            "[sim] free-running = true without [stage] sync = \"timestamps\": frames without a tick are dropped"
        );
    }
    let (mut core, mut pipeline, warnings) =
        crate::reconstruct::processing(&cfg, &calibration, &slots.devices, rate, start, marker_defs)
            .map_err(RunError::RigidBody)?;
    *lock(&shared.freerun) = core.free_running().map(|f| f.report_handle());
    for w in warnings {
        tracing::warn!("{w}");
    }
    let mut live_skeleton = LiveSkeleton::new(&cfg.skeleton, rate).map_err(RunError::Skeleton)?;
    let sim_slots = slots.sim.len() == slots.devices.len();
    let mut evaluator = sim_slots.then(|| Evaluator::new(stage.clone(), slots.sim.clone()));
    let end = opts.duration.map(|d| start.plus_ns(d.as_nanos() as i64));
    let wall_start = Instant::now();
    let mut latest_pose: HashMap<DeviceIndex, crate::core::PoseEvent> = HashMap::new();
    let mut batch = Vec::new();
    let mut events = Vec::new();
    let mut frames = 0u64;
    let mut points_total = 0u64;
    let mut after_end = 0u64;
    let mut stopping = false;
    let mut ready_sent = false;
    let watchdog_every = notifier.watchdog_interval();
    let mut next_watchdog = Instant::now();
    let mut next_status = Instant::now();
    loop {
        let now = monotonic_now();
        if !stopping && (stop.load(Ordering::Relaxed) || end.is_some_and(|e| now >= e)) {
            stopping = true;
            shared.stopping.store(true, Ordering::Relaxed);
            notifier.stopping();
            dev_stop_all.store(true, Ordering::Relaxed);
            for d in &devs {
                d.stop.store(true, Ordering::Relaxed);
            }
        }
        // The watchdog is fed from this loop, so a hung pipeline stops feeding it.
        if let Some(every) = watchdog_every {
            if Instant::now() >= next_watchdog {
                notifier.watchdog();
                next_watchdog = Instant::now() + every;
            }
        }
        if !ready_sent && devs.iter().filter(|d| d.required).all(|d| d.health.samples.load(Ordering::Relaxed) > 0) {
            notifier.ready();
            ready_sent = true;
            tracing::info!("every required device is streaming");
        }
        if Instant::now() >= next_status {
            notifier.status(&status_line(&shared, take_slot.as_ref()));
            next_status = Instant::now() + Duration::from_secs(1);
        }
        // Supervisor events: cameras joining, losses and returns (gaps in the take).
        while let Ok(ev) = sup_rx.try_recv() {
            match ev {
                SupervisorEvent::Opened { index, info, at, returned } => {
                    if returned {
                        if let Some(t) = &take_slot {
                            t.send(RecMsg::Back { index: index.0, at });
                        }
                    }
                    if let Some(t) = &take_slot {
                        t.send(RecMsg::AddDevice(take_device(index, &info)));
                    }
                    if info.class == DeviceClass::Camera && !slots.devices.contains(&index) {
                        let sel = info.selector.clone();
                        match add_slot(&mut slots, &stage_cal, index, &sel, &info.name) {
                            Ok(()) => {
                                tracing::info!(camera = %info.name, "camera joins the reconstruction");
                                relayout(&slots, &mut core, &mut pipeline, &cfg, evaluator.as_mut(), &mut events);
                            }
                            Err(e) => tracing::error!("{e}"),
                        }
                    }
                    if info.class == DeviceClass::PoseTracker && !rigid_ids.iter().any(|(d, _)| *d == index) {
                        let id =
                            rigid_ids.iter().map(|(_, i)| *i).chain(marker_ids.iter().copied()).max().unwrap_or(0) + 1;
                        rigid_ids.push((index, id));
                    }
                }
                SupervisorEvent::Lost { index, at, error } => {
                    if let Some(t) = &take_slot {
                        let name = devs
                            .get(usize::from(index.0))
                            .and_then(|d| d.health.info())
                            .map(|i| i.name)
                            .unwrap_or_default();
                        t.send(RecMsg::Lost { device: name, index: index.0, at, reason: error });
                    }
                }
            }
        }
        // Control requests.
        while let Ok(cmd) = cmd_rx.try_recv() {
            match cmd {
                ControlCmd::Start(req, reply) => {
                    let r = if take_slot.is_some() {
                        Err(ApiError::conflict("a take is already recording: stop it first"))
                    } else {
                        match start_take(&take_ctx, &cfg, Some(&req), &devs, &slots, &stage_cal) {
                            Ok(t) => {
                                let info = take_info(&t, true);
                                tracing::info!(take = %t.dir.display(), "take started");
                                last_take_dir = Some(t.dir.clone());
                                shared.takes_started.fetch_add(1, Ordering::Relaxed);
                                take_slot = Some(t);
                                Ok(info)
                            }
                            Err(StartError::Api(e)) => Err(e),
                            Err(StartError::Take(e)) => Err(ApiError::new(500, "internal", e.to_string())),
                        }
                    };
                    let _ = reply.send(r);
                }
                ControlCmd::Stop(reply) => match take_slot.take() {
                    None => {
                        let _ = reply.send(Err(ApiError::conflict("no take is recording")));
                    }
                    Some(t) => {
                        // Closing (flush, footer, fsync) happens off this thread: the pipeline never
                        // waits for the disk.
                        *lock(&shared.take) = None;
                        let sh = shared.clone();
                        let closer = std::thread::Builder::new()
                            .name("take-close".into())
                            .spawn(move || close_take(t, &sh, Some(reply)));
                        match closer {
                            Ok(h) => closers.push(h),
                            Err(e) => tracing::error!("cannot start the take closer: {e}"),
                        }
                    }
                },
                ControlCmd::Calibration(req, reply) => {
                    let r = match read_calibration(&req.path) {
                        Err(e) => Err(ApiError::bad_request(e)),
                        Ok(cal) => {
                            let missing: Vec<String> = slot_names(&devs, &slots)
                                .into_iter()
                                .filter(|n| !cal.cameras.iter().any(|c| &c.name == n))
                                .collect();
                            if !missing.is_empty() {
                                Err(ApiError::bad_request(format!(
                                    "{} lacks cameras {}: calibrate them or pick another file",
                                    req.path.display(),
                                    missing.join(", ")
                                )))
                            } else {
                                let names = slot_names(&devs, &slots);
                                slots.models = names
                                    .iter()
                                    .filter_map(|n| cal.cameras.iter().find(|c| &c.name == n).cloned())
                                    .collect();
                                relayout(&slots, &mut core, &mut pipeline, &cfg, evaluator.as_mut(), &mut events);
                                let cameras = cal.cameras.iter().map(|c| c.name.clone()).collect();
                                stage_cal = cal;
                                tracing::info!(file = %req.path.display(), "calibration loaded");
                                Ok(CalibrationLoaded { path: req.path.clone(), cameras })
                            }
                        }
                    };
                    let _ = reply.send(r);
                }
                ControlCmd::Camera(name, settings, reply) => {
                    let dev = devs.iter().find(|d| !d.removed && d.health.info().is_some_and(|i| i.name == name));
                    let r = match dev {
                        None => Err(ApiError::not_found(format!("no device named {name} (see `mocap ctl devices`)"))),
                        Some(d) => {
                            let (tx, rx) = mpsc::channel();
                            if d.commands.send(DeviceCommand::Camera(settings, tx)).is_err() {
                                Err(ApiError::unavailable(format!("{name} has stopped")))
                            } else {
                                match rx.recv_timeout(Duration::from_secs(2)) {
                                    Ok(Ok(applied)) => Ok(applied),
                                    Ok(Err(e)) => Err(ApiError::bad_request(e)),
                                    Err(_) => Err(ApiError::unavailable(format!(
                                        "{name} did not answer (lost or reconnecting; see `mocap ctl devices`)"
                                    ))),
                                }
                            }
                        }
                    };
                    let _ = reply.send(r);
                }
            }
        }
        // SIGHUP: reload.
        if !stopping && opts.reload.as_ref().is_some_and(|r| r.swap(false, Ordering::Relaxed)) {
            notifier.reloading();
            match reload(opts, &cfg, &factory) {
                Err(e) => {
                    tracing::error!("configuration reload refused, the running configuration stays: {e}");
                    notifier.status(&format!("reload refused: {e}"));
                }
                Ok((new_cfg, new_selectors)) => {
                    apply_reload(&mut devs, &new_cfg, &new_selectors, &opener, &bus, &sup_tx, &shared, &mut slots)?;
                    relayout(&slots, &mut core, &mut pipeline, &new_cfg, evaluator.as_mut(), &mut events);
                    cfg = new_cfg;
                    tracing::info!("configuration reloaded");
                }
            }
            notifier.ready_after_reload();
        }
        // A take that ended by itself (disk full, write error).
        if take_slot.as_ref().is_some_and(ActiveTake::ended) {
            if let Some(t) = take_slot.take() {
                *lock(&shared.take) = None;
                close_take(t, &shared, None);
            }
        }
        if let Some(t) = &take_slot {
            *lock(&shared.take) = Some(take_info(t, true));
        }

        batch.clear();
        let more = bus.drain(&mut batch, Duration::from_millis(5));
        let now = monotonic_now();
        for s in batch.drain(..) {
            // Samples past the end of the run are not part of it.
            if end.is_some_and(|e| s.host_time > e) {
                if matches!(s.payload, mocap_drivers::Payload::Centroids(_)) {
                    after_end += 1;
                }
                continue;
            }
            core.on_sample(&s, &mut events);
            if let Some(t) = &take_slot {
                t.send(RecMsg::Sample(s));
            }
        }
        core.on_time(now, &mut events);
        if !more {
            core.flush(&mut events);
        }
        for ev in events.drain(..) {
            if let Event::Pose(p) = &ev {
                latest_pose.insert(p.device, p.clone());
            }
            if let Event::FrameSet(set) = ev {
                let started = monotonic_now();
                let frame = pipeline.process(&set);
                let done = monotonic_now();
                lock(&shared.pipeline_latency).record_ns(done.0 - frame.host_time.0);
                let skeleton = live_skeleton.as_mut().and_then(|s| s.process(&frame).1).map(Arc::new);
                lock(&shared.processing_latency).record_ns(monotonic_now().0 - started.0);
                if !servers.is_empty() {
                    hub.publish(Arc::new(live_frame(&frame, rate, &rigid_ids, &marker_ids, &latest_pose, skeleton)));
                }
                frames += 1;
                shared.frames.store(frames, Ordering::Relaxed);
                points_total += frame.points.len() as u64;
                if let Some(e) = evaluator.as_mut() {
                    let present = set
                        .views
                        .iter()
                        .enumerate()
                        .filter(|(_, v)| v.is_some())
                        .fold(0u64, |m, (slot, _)| m | (1u64 << slot.min(63)));
                    e.add(&frame, present);
                }
                if let Some(t) = &take_slot {
                    t.send(RecMsg::Frame(frame));
                }
            }
        }
        if !more {
            break;
        }
    }
    let wall_time_s = wall_start.elapsed().as_secs_f64();
    shared.stopping.store(true, Ordering::Relaxed);
    // The take first: SIGTERM must close it within 2 s.
    if let Some(t) = take_slot.take() {
        *lock(&shared.take) = None;
        close_take(t, &shared, None);
    }
    for h in closers {
        let _ = h.join();
    }
    let take_errors = lock(&shared.take_errors).clone();
    let record_dir = opts.record.then(|| first_take_dir.clone()).flatten();
    let recording_error = take_errors.iter().find(|(d, _)| Some(d) == record_dir.as_ref()).map(|(_, e)| e.clone());
    let take_errors = take_errors.into_iter().map(|(d, e)| format!("{}: {e}", d.display())).collect();
    control_stop.store(true, Ordering::Relaxed);
    drop(control);
    drop(metrics);
    stream_stop.store(true, Ordering::Relaxed);
    hub.close();
    let mut streams = Vec::new();
    for s in servers {
        for t in s.threads {
            if t.join().is_err() {
                tracing::error!(server = s.name, "streaming thread panicked");
            }
        }
        streams.push(s.stats.snapshot(s.name));
    }
    let mut devices = Vec::new();
    let queue_stats = bus.stats();
    let mut clock_fits = Vec::new();
    for (i, d) in devs.into_iter().enumerate() {
        if let Some(h) = d.handle {
            if h.join().is_err() {
                tracing::error!(device = %d.health.selector, "device thread panicked");
            }
        }
        let name = d.health.info().map(|i| i.name).unwrap_or_else(|| d.health.selector.to_string());
        if let Some(fit) = core.clock_fit(DeviceIndex(i as u16)) {
            clock_fits.push(ClockFitSummary {
                device: name.clone(),
                drift_ppm: fit.drift * 1e6,
                jitter_us: fit.jitter_ns / 1e3,
                steps: core.clock_steps(DeviceIndex(i as u16)),
            });
        }
        devices.push(DeviceSummary {
            name,
            selector: d.health.selector.to_string(),
            samples: d.health.samples.load(Ordering::Relaxed),
            errors: d.health.errors.load(Ordering::Relaxed),
            losses: d.health.losses.load(Ordering::Relaxed),
            sequence_gaps: d.health.sequence_gaps.load(Ordering::Relaxed),
            queue: queue_stats.get(i).copied().unwrap_or_default(),
        });
    }
    let stats = core.stats();
    let acc = evaluator.map(|e| e.accuracy().clone());
    Ok(RunSummary {
        frames,
        frame_rate_hz: rate,
        cameras: slots.devices.len(),
        markers_truth: stage.marker_names().len(),
        frames_dropped: devices.iter().map(|d| d.queue.dropped).sum::<u64>() + stats.late_samples,
        points_per_frame_mean: if frames > 0 { points_total as f64 / frames as f64 } else { 0.0 },
        rms_error_m: acc.as_ref().and_then(Accuracy::rms_m),
        take_dir: last_take_dir,
        reconstructed_fraction_mean: acc.as_ref().and_then(Accuracy::mean_fraction),
        reconstructed_fraction_min: acc.as_ref().map(|a| a.min_fraction),
        frames_below_95pct: acc.as_ref().map(|a| a.frames_below_95),
        unmatched_points_per_frame: acc.as_ref().map(|a| a.unmatched_points as f64 / a.frames.max(1) as f64),
        camera_frames_missing: stats.camera_frames_missing,
        out_of_sync: stats.out_of_sync,
        wall_time_s,
        core: stats,
        devices,
        clock_fits,
        recording_error,
        take_errors,
        accuracy: acc,
        streams,
        camera_samples_after_end: after_end,
        free_run: core.free_running().map(|f| f.report()),
    })
}

/// Close a take (its recorder finishes the files) and account for it; answer `reply` when the control
/// API asked for it.
fn close_take(t: ActiveTake, shared: &Shared, reply: Option<mpsc::Sender<Result<TakeInfo, ApiError>>>) {
    let mut info = take_info(&t, false);
    let (dir, result) = t.finish();
    if let Ok(d) = &result {
        if let Some(totals) = take::TakeContents::read_meta(d).ok().and_then(|m| m.totals) {
            info.frames = totals.frames;
            info.bytes = totals.raw_bytes;
        }
    }
    shared.take_bytes_total.fetch_add(info.bytes, Ordering::Relaxed);
    let r = match result {
        Ok(_) => {
            tracing::info!(take = %dir.display(), "take closed");
            Ok(info)
        }
        Err(e) => {
            tracing::error!(take = %dir.display(), "take closed early: {e}");
            shared.takes_failed.fetch_add(1, Ordering::Relaxed);
            lock(&shared.take_errors).push((dir.clone(), e.clone()));
            Err(ApiError::new(500, "internal", format!("the take did not close cleanly: {e}")))
        }
    };
    if let Some(reply) = reply {
        let _ = reply.send(r);
    }
}

fn read_calibration(path: &Path) -> Result<Calibration, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    Calibration::from_toml(&text).map_err(|e| format!("{}: {e}", path.display()))
}

fn stage_selectors(cfg: &Config, factory: &SimFactory) -> Result<Vec<Selector>, RunError> {
    if cfg.stage.devices.is_empty() {
        return Ok(factory.list().into_iter().map(|l| l.selector).collect());
    }
    cfg.stage.devices.iter().map(|s| s.parse::<Selector>().map_err(|e| RunError::Selector(e.to_string()))).collect()
}

fn is_optional(cfg: &Config, sel: &Selector) -> bool {
    cfg.supervisor.optional.iter().any(|o| o.parse::<Selector>().is_ok_and(|o| &o == sel))
}

/// Give camera `index` the next calibration slot.
fn add_slot(
    slots: &mut Slots,
    cal: &Calibration,
    index: DeviceIndex,
    sel: &Selector,
    name: &str,
) -> Result<(), RunError> {
    let Some(model) = cal.cameras.iter().find(|c| c.name == name) else {
        if !matches!(sel, Selector::Sim { .. }) {
            // A hardware camera being brought up before the stage is calibrated: its centroids are
            // recorded (and can be used by `mocap calibrate wand` later), not reconstructed.
            tracing::warn!(camera = name, "no calibration for this camera: its frames are recorded, not reconstructed");
            return Ok(());
        }
        return Err(RunError::Uncalibrated(name.to_string()));
    };
    slots.devices.push(index);
    slots.models.push(model.clone());
    if let Selector::Sim { index, .. } = sel {
        slots.sim.push(*index as usize);
    }
    Ok(())
}

fn slot_names(devs: &[Dev], slots: &Slots) -> Vec<String> {
    slots
        .devices
        .iter()
        .filter_map(|d| devs.get(usize::from(d.0)).and_then(|d| d.health.info()).map(|i| i.name))
        .collect()
}

/// The camera layout changed: the core, the pipeline and the evaluator follow (tracks and counters
/// are kept; frame sets pending under the old layout are emitted first).
fn relayout(
    slots: &Slots,
    core: &mut AcquisitionCore,
    pipeline: &mut LivePipeline,
    cfg: &Config,
    evaluator: Option<&mut Evaluator>,
    events: &mut Vec<Event>,
) {
    core.set_cameras(&slots.devices, events);
    pipeline.set_calibration(&Calibration { cameras: slots.models.clone() }, cfg.reconstruction);
    if let Some(e) = evaluator {
        e.set_slots(slots.sim.clone());
    }
}

#[allow(clippy::too_many_arguments)]
fn spawn_device(
    opener: &Opener,
    selector: Selector,
    index: DeviceIndex,
    driver: Option<Box<dyn Driver>>,
    required: bool,
    bus: &Arc<SampleBus>,
    events: &mpsc::Sender<SupervisorEvent>,
    cfg: &Config,
) -> Result<Dev, RunError> {
    let health = Arc::new(DeviceHealth::new(selector, index));
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = mpsc::channel();
    let handle = supervisor::spawn(DeviceThreadArgs {
        opener: opener.clone(),
        driver,
        health: health.clone(),
        bus: bus.clone(),
        events: events.clone(),
        commands: rx,
        stop: stop.clone(),
        config: cfg.supervisor.clone(),
        detection: cfg.detection.clone(),
    })
    .map_err(RunError::Thread)?;
    Ok(Dev { health, stop, commands: tx, handle: Some(handle), removed: false, required })
}

/// Read the configuration file again; `Err` keeps the running one.
fn reload(opts: &RunOptions, old: &Config, factory: &SimFactory) -> Result<(Config, Vec<Selector>), String> {
    let Some(path) = &opts.config_path else {
        return Err(
            "mocapd runs on the embedded default configuration: nothing to reload (start it with --config FILE)".into(),
        );
    };
    let (new, _) = Config::load_with_text(Some(path)).map_err(|e| e.to_string())?;
    if new.sim != old.sim {
        return Err("[sim] changed: the simulated stage itself cannot change without a restart".into());
    }
    fn differ<T: Serialize>(a: &T, b: &T) -> bool {
        serde_json::to_value(a).ok() != serde_json::to_value(b).ok()
    }
    let restart_only = [
        ("stream", differ(&new.stream, &old.stream)),
        ("control", differ(&new.control, &old.control)),
        ("metrics", differ(&new.metrics, &old.metrics)),
        ("skeleton", differ(&new.skeleton, &old.skeleton)),
        ("acquisition", differ(&new.acquisition, &old.acquisition)),
        ("reconstruction", differ(&new.reconstruction, &old.reconstruction)),
        ("tracking", differ(&new.tracking, &old.tracking)),
        ("rigid-body", differ(&new.rigid_body, &old.rigid_body)),
        ("rigid-tracking", differ(&new.rigid_tracking, &old.rigid_tracking)),
    ];
    for (section, changed) in restart_only {
        if changed {
            tracing::warn!("[{section}] changed: it takes effect at the next restart");
        }
    }
    let sel = stage_selectors(&new, factory).map_err(|e| e.to_string())?;
    Ok((new, sel))
}

/// Start and stop device threads so the running devices are `selectors`.
#[allow(clippy::too_many_arguments)]
fn apply_reload(
    devs: &mut Vec<Dev>,
    cfg: &Config,
    selectors: &[Selector],
    opener: &Opener,
    bus: &Arc<SampleBus>,
    events: &mpsc::Sender<SupervisorEvent>,
    shared: &Shared,
    slots: &mut Slots,
) -> Result<(), RunError> {
    for d in devs.iter_mut().filter(|d| !d.removed) {
        if !selectors.contains(&d.health.selector) {
            tracing::info!(device = %d.health.selector, "removed by the new configuration");
            d.stop.store(true, Ordering::Relaxed);
            d.removed = true;
            if let Some(pos) = slots.devices.iter().position(|&x| x == d.health.index) {
                slots.devices.remove(pos);
                slots.models.remove(pos);
                if pos < slots.sim.len() {
                    slots.sim.remove(pos);
                }
            }
        }
    }
    for sel in selectors {
        if devs.iter().any(|d| !d.removed && &d.health.selector == sel) {
            continue;
        }
        let index = DeviceIndex(bus.add_device() as u16);
        tracing::info!(device = %sel, "added by the new configuration");
        let dev = spawn_device(opener, sel.clone(), index, None, false, bus, events, cfg)?;
        lock(&shared.devices).push(dev.health.clone());
        devs.push(dev);
    }
    lock(&shared.devices).retain(|h| devs.iter().any(|d| !d.removed && Arc::ptr_eq(&d.health, h)));
    Ok(())
}

struct TakeContext {
    start: HostTime,
    rate: f64,
    cfg_text: String,
    takes_root: PathBuf,
}

enum StartError {
    Take(take::TakeError),
    Api(ApiError),
}

fn take_device(index: DeviceIndex, info: &DeviceInfo) -> TakeDevice {
    TakeDevice { index: index.0, topic: format!("{}{}", take::DEVICE_TOPIC_PREFIX, info.name), info: info.clone() }
}

/// Create a take folder and start its recorder: named by the control API (`req`), or numbered.
fn start_take(
    ctx: &TakeContext,
    cfg: &Config,
    req: Option<&StartTake>,
    devs: &[Dev],
    slots: &Slots,
    cal: &Calibration,
) -> Result<ActiveTake, StartError> {
    let wall = realtime_now_ns();
    let (date, utc) = take::utc_strings(wall);
    let session = req.and_then(|r| r.session.clone()).unwrap_or_else(|| {
        if cfg.recording.session.is_empty() {
            date
        } else {
            cfg.recording.session.clone()
        }
    });
    if let Some(r) = req {
        for (what, n) in [("take name", &r.name), ("session name", &session)] {
            if !crate::control::valid_take_name(n) {
                return Err(StartError::Api(ApiError::bad_request(format!(
                    "{what} {n:?} must be 1-64 of A-Z a-z 0-9 . _ - (and not . or ..)"
                ))));
            }
        }
    }
    take::check_takes_root(&ctx.takes_root).map_err(StartError::Take)?;
    let min_free = cfg.recording.min_free_mb << 20;
    if let Ok(free) = crate::disk::free_bytes(&ctx.takes_root) {
        if free < min_free {
            return Err(StartError::Api(ApiError::insufficient_storage(format!(
                "{} has {} MiB free, below [recording] min-free-mb = {}: free space first",
                ctx.takes_root.display(),
                free >> 20,
                cfg.recording.min_free_mb
            ))));
        }
    }
    let (dir, name) = match req {
        Some(r) => match take::create_named_take_dir(&ctx.takes_root, &session, &r.name) {
            Ok(d) => (d, r.name.clone()),
            Err(take::TakeError::Io { source, .. }) if source.kind() == std::io::ErrorKind::AlreadyExists => {
                return Err(StartError::Api(ApiError::conflict(format!(
                    "take {} already exists in session {session}: choose another name",
                    r.name
                ))))
            }
            Err(e) => return Err(StartError::Take(e)),
        },
        None => take::create_take_dir(&ctx.takes_root, &session).map_err(StartError::Take)?,
    };
    let slot_names = slot_names(devs, slots);
    let calibration = Calibration {
        cameras: slot_names.iter().filter_map(|n| cal.cameras.iter().find(|c| &c.name == n).cloned()).collect(),
    };
    let meta = TakeMetadata {
        format: "mocapd-take".into(),
        format_version: 1,
        software: format!("mocapd {}", env!("CARGO_PKG_VERSION")),
        session: session.clone(),
        take: name.clone(),
        start_wall_clock_ns: wall,
        start_utc: utc,
        start_monotonic_ns: ctx.start.0,
        stage: "sim".into(),
        sim_seed: Some(cfg.sim.seed),
        frame_rate_hz: ctx.rate,
        camera_slots: slot_names,
        devices: devs
            .iter()
            .filter(|d| !d.removed)
            .filter_map(|d| d.health.info().map(|i| take_device(d.health.index, &i)))
            .collect(),
        config_toml: ctx.cfg_text.clone(),
        complete: false,
        totals: None,
        gaps: Vec::new(),
        error: None,
        reconstructed_from: None,
    };
    let writer = TakeWriter::create(&dir, meta, &calibration).map_err(StartError::Take)?;
    let flush = Duration::from_millis(cfg.recording.flush_interval_ms);
    let guard = DiskGuard { close_below_bytes: min_free / 2 };
    ActiveTake::start(writer, name, session, flush, guard)
        .map_err(|e| StartError::Api(ApiError::new(500, "internal", format!("cannot start the recorder: {e}"))))
}

fn take_info(t: &ActiveTake, recording: bool) -> TakeInfo {
    TakeInfo {
        name: t.name.clone(),
        session: t.session.clone(),
        path: t.dir.clone(),
        duration_s: monotonic_now().secs_since(t.started),
        frames: t.progress.frames.load(Ordering::Relaxed),
        bytes: t.progress.bytes.load(Ordering::Relaxed),
        recording,
    }
}

/// The `STATUS=` line systemctl shows.
fn status_line(shared: &Shared, take: Option<&ActiveTake>) -> String {
    let now = monotonic_now();
    let devs = shared.device_status(now);
    let cams: Vec<&DeviceStatus> = devs.iter().filter(|d| d.class == "camera").collect();
    let streaming = cams.iter().filter(|d| d.state == crate::control::DeviceState::Streaming).count();
    let rate = if cams.is_empty() { 0.0 } else { cams.iter().map(|d| d.rate_hz).sum::<f64>() / cams.len() as f64 };
    let mut s = format!("{streaming}/{} cameras at {rate:.1} Hz", cams.len());
    for d in devs.iter().filter(|d| d.class != "camera") {
        s.push_str(&format!(", {} {:.0} Hz", d.name, d.rate_hz));
    }
    let bad: Vec<&str> =
        devs.iter().filter(|d| d.state != crate::control::DeviceState::Streaming).map(|d| d.name.as_str()).collect();
    if !bad.is_empty() {
        s.push_str(&format!("; not streaming: {}", bad.join(", ")));
    }
    match take {
        Some(t) => s.push_str(&format!("; recording {}/{} ({:.0} s)", t.session, t.name, now.secs_since(t.started))),
        None => s.push_str("; not recording"),
    }
    s
}

/// Latency histogram bounds for the metrics, seconds (100 us .. 1 s).
const LATENCY_BOUNDS_S: [f64; 12] = [1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 1.0];

fn histogram_into(x: &mut Exposition, name: &str, help: &str, labels: Labels<'_>, h: &LatencyHistogram) {
    let us: Vec<f64> = LATENCY_BOUNDS_S.iter().map(|s| s * 1e6).collect();
    x.histogram(name, help, labels, &LATENCY_BOUNDS_S, &h.cumulative_at_us(&us), h.approx_sum_s(), h.count());
}

/// The Prometheus exposition of the running daemon.
fn render_metrics(shared: &Shared) -> String {
    let now = monotonic_now();
    let devices = shared.device_status(now);
    let queues = shared.bus.stats();
    let mut x = Exposition::new();
    x.gauge(
        "mocapd_uptime_seconds",
        "Seconds since the daemon started.",
        &[(&[], shared.started.elapsed().as_secs_f64())],
    );
    x.counter(
        "mocapd_frames_total",
        "Frame sets reconstructed.",
        &[(&[], shared.frames.load(Ordering::Relaxed) as f64)],
    );
    let names: Vec<(String, String)> = devices.iter().map(|d| (d.name.clone(), d.class.clone())).collect();
    let lab: Vec<[(&str, &str); 2]> =
        names.iter().map(|(n, c)| [("device", n.as_str()), ("class", c.as_str())]).collect();
    let per = |f: &dyn Fn(&DeviceStatus) -> f64| -> Vec<(Labels<'_>, f64)> {
        devices.iter().zip(&lab).map(|(d, l)| (&l[..], f(d))).collect()
    };
    x.counter("mocapd_device_samples_total", "Samples read from each device.", &per(&|d| d.samples as f64));
    x.counter("mocapd_device_drops_total", "Samples dropped from each device's full queue.", &per(&|d| d.drops as f64));
    x.counter("mocapd_device_errors_total", "Read errors other than timeouts.", &per(&|d| d.errors as f64));
    x.counter("mocapd_device_losses_total", "Times each device was lost.", &per(&|d| d.losses as f64));
    x.gauge("mocapd_device_rate_hz", "Measured sample rate of each device.", &per(&|d| d.rate_hz));
    let states = ["starting", "streaming", "degraded", "lost"];
    let state_labels: Vec<[(&str, &str); 2]> =
        names.iter().flat_map(|(n, _)| states.iter().map(move |s| [("device", n.as_str()), ("state", *s)])).collect();
    let state_samples: Vec<(Labels<'_>, f64)> = state_labels
        .iter()
        .map(|l| {
            let d = devices.iter().find(|d| d.name == l[0].1);
            let on = d.is_some_and(|d| state_name(d.state) == l[1].1);
            (&l[..], if on { 1.0 } else { 0.0 })
        })
        .collect();
    x.gauge("mocapd_device_state", "1 for each device's current supervisor state.", &state_samples);
    let depth: Vec<(Labels<'_>, f64)> = lab
        .iter()
        .zip(lock(&shared.devices).iter())
        .map(|(l, h)| (&l[..], queues.get(usize::from(h.index.0)).map(|q| q.depth as f64).unwrap_or(0.0)))
        .collect();
    x.gauge("mocapd_device_queue_depth", "Samples waiting in each device's queue.", &depth);
    if let Some(report) = lock(&shared.freerun).as_ref().map(|h| lock(h).clone()) {
        let names: HashMap<DeviceIndex, String> =
            lock(&shared.devices).iter().zip(&devices).map(|(h, d)| (h.index, d.name.clone())).collect();
        report.write_metrics(&mut x, &|d| names.get(&d).cloned().unwrap_or_else(|| format!("device{}", d.0)));
    }
    for (h, l) in lock(&shared.devices).iter().zip(&lab) {
        histogram_into(
            &mut x,
            "mocapd_device_latency_seconds",
            "Sample arrival minus its host stamp.",
            &l[..],
            &h.latency(),
        );
    }
    histogram_into(
        &mut x,
        "mocapd_pipeline_latency_seconds",
        "Capture (median exposure stamp) to frame reconstructed.",
        &[],
        &lock(&shared.pipeline_latency),
    );
    histogram_into(
        &mut x,
        "mocapd_processing_seconds",
        "Live processing of one frame set: correspondence, triangulation, tracking, rigid bodies, labelling and skeleton.",
        &[],
        &lock(&shared.processing_latency),
    );
    for (name, stats) in &shared.servers {
        let l = [("server", *name)];
        let h = lock(&stats.latency).clone();
        histogram_into(&mut x, "mocapd_stream_latency_seconds", "Capture to frame sent, per streaming server.", &l, &h);
        x.counter(
            "mocapd_stream_frames_sent_total",
            "Frames sent per server (once per client).",
            &[(&l, stats.frames_sent.load(Ordering::Relaxed) as f64)],
        );
        x.counter(
            "mocapd_stream_frames_dropped_total",
            "Frames dropped for slow clients per server.",
            &[(&l, stats.frames_dropped.load(Ordering::Relaxed) as f64)],
        );
        x.gauge(
            "mocapd_stream_clients",
            "Clients connected per server.",
            &[(&l, stats.clients.load(Ordering::Relaxed) as f64)],
        );
    }
    let take = lock(&shared.take).clone();
    x.gauge("mocapd_take_recording", "1 while a take is recording.", &[(&[], if take.is_some() { 1.0 } else { 0.0 })]);
    x.gauge(
        "mocapd_take_bytes_written",
        "Bytes of the take being recorded.",
        &[(&[], take.as_ref().map(|t| t.bytes as f64).unwrap_or(0.0))],
    );
    let current = take.as_ref().map(|t| t.bytes).unwrap_or(0);
    x.counter(
        "mocapd_take_bytes_written_total",
        "Bytes written to takes since start (closed takes plus the one recording).",
        &[(&[], (shared.take_bytes_total.load(Ordering::Relaxed) + current) as f64)],
    );
    x.counter(
        "mocapd_takes_started_total",
        "Takes started.",
        &[(&[], shared.takes_started.load(Ordering::Relaxed) as f64)],
    );
    x.counter(
        "mocapd_takes_failed_total",
        "Takes closed early (disk full, write error).",
        &[(&[], shared.takes_failed.load(Ordering::Relaxed) as f64)],
    );
    if let Ok(free) = crate::disk::free_bytes(&shared.takes_root) {
        x.gauge("mocapd_disk_free_bytes", "Free space of the takes folder's file system.", &[(&[], free as f64)]);
    }
    x.finish()
}

fn state_name(s: crate::control::DeviceState) -> &'static str {
    match s {
        crate::control::DeviceState::Starting => "starting",
        crate::control::DeviceState::Streaming => "streaming",
        crate::control::DeviceState::Degraded => "degraded",
        crate::control::DeviceState::Lost => "lost",
    }
}

/// Stream ids of the marker rigid bodies: the configured ones (which must not be a tracker's), then
/// the rest numbered on from the highest id in use, in file order.
fn marker_body_ids(
    bodies: &[crate::pipeline::RigidBodyConfig],
    trackers: &[(DeviceIndex, u32)],
) -> Result<Vec<u32>, RunError> {
    let mut used: Vec<u32> = trackers.iter().map(|(_, id)| *id).collect();
    for b in bodies {
        if let Some(id) = b.id {
            if used.contains(&id) {
                return Err(RunError::RigidBody(format!(
                    "[[rigid-body]] {:?}: id {id} is an electromagnetic tracker's (trackers are numbered 1..={}): \
                     choose another or leave id out",
                    b.name,
                    trackers.len()
                )));
            }
            used.push(id);
        }
    }
    let mut next = used.iter().copied().max().unwrap_or(0);
    Ok(bodies
        .iter()
        .map(|b| {
            b.id.unwrap_or_else(|| {
                next += 1;
                next
            })
        })
        .collect())
}

/// The live form of a reconstructed frame: its markers, the latest pose of every tracker (tracked
/// when the pose is at most 50 ms older or newer than the frame), and the marker rigid bodies (ids
/// `marker_ids`, mean error = their RMS fit residual).
fn live_frame(
    frame: &Frame3D,
    rate: f64,
    rigid_ids: &[(DeviceIndex, u32)],
    marker_ids: &[u32],
    latest: &std::collections::HashMap<DeviceIndex, crate::core::PoseEvent>,
    skeleton: Option<Arc<crate::live_skeleton::LiveSkeletonFrame>>,
) -> LiveFrame {
    let rigid_bodies = rigid_ids
        .iter()
        .map(|(dev, id)| match latest.get(dev) {
            Some(p) => {
                let t = p.mapped_time.unwrap_or(p.host_time);
                LiveRigidBody {
                    id: *id,
                    position_m: p.pose.position_m,
                    orientation_wxyz: p.pose.orientation_wxyz,
                    mean_error_m: 0.0,
                    tracked: (t.0 - frame.host_time.0).abs() <= 50_000_000,
                }
            }
            None => LiveRigidBody {
                id: *id,
                position_m: [0.0; 3],
                orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
                mean_error_m: 0.0,
                tracked: false,
            },
        })
        .chain(frame.rigid_bodies.iter().zip(marker_ids).map(|(b, id)| LiveRigidBody {
            id: *id,
            position_m: b.position_m,
            orientation_wxyz: b.orientation_wxyz,
            mean_error_m: b.residual_m,
            tracked: b.tracked,
        }))
        .collect();
    LiveFrame {
        frame_number: frame.tick,
        stage_time_s: frame.tick as f64 / rate,
        capture_time: frame.host_time,
        processed_time: monotonic_now(),
        markers: frame
            .points
            .iter()
            .map(|p| LiveMarker { id: p.track, position_m: p.position_m, residual_m: p.residual_m, cameras: p.cameras })
            .collect(),
        rigid_bodies,
        cameras_missing: frame.cameras_missing,
        out_of_sync: frame.out_of_sync,
        skeleton,
    }
}
