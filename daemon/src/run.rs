//! `mocapd run`: open the stage's devices, one blocking thread per device feeding bounded queues, the
//! acquisition core assembling frame sets, the live pipeline reconstructing them, the recorder writing
//! the take, and a summary at the end.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use mocap_drivers::time::{monotonic_now, realtime_now_ns};
use mocap_drivers::{DeviceClass, DeviceIndex, DeviceInfo, Driver, ErrorKind, Factory, Sample, Selector};
use mocap_engine::camera::calibration::Calibration;
use mocap_sim::{SimFactory, Stage};
use serde::Serialize;

use crate::bus::{QueueStats, SampleBus};
use crate::config::Config;
use crate::core::{AcquisitionCore, CoreSettings, CoreStats, Event};
use crate::evaluate::{Accuracy, Evaluator};
use crate::live_skeleton::LiveSkeleton;
use crate::pipeline::LivePipeline;
use crate::stream::{self, LiveFrame, LiveMarker, LiveRigidBody, ServerSummary, StreamHub, StreamModel};
use crate::take::{self, Frame3D, TakeDevice, TakeMetadata, TakeWriter};

/// What `mocapd run` was asked to do.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The configuration.
    pub config: Config,
    /// The configuration's text (recorded in the take).
    pub config_text: String,
    /// Stop after this long (stage time); `None` = until `stop` is set.
    pub duration: Option<Duration>,
    /// Record a take.
    pub record: bool,
    /// Override of the takes folder.
    pub takes_dir: Option<PathBuf>,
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
    /// Recording error, if the recorder failed (the run went on without it).
    pub recording_error: Option<String>,
    /// Accuracy details.
    pub accuracy: Option<Accuracy>,
    /// Live streaming servers.
    pub streams: Vec<ServerSummary>,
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
}

/// The recorder thread: its channel and its handle (which returns the take folder or the error).
type Recorder = (mpsc::Sender<RecMsg>, JoinHandle<Result<PathBuf, String>>);

/// Sets its flag when dropped: threads watching the flag end on every return path.
struct StopOnDrop(Arc<AtomicBool>);

impl Drop for StopOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

enum RecMsg {
    Sample(Sample),
    Frame(Frame3D),
}

struct DeviceThread {
    info: DeviceInfo,
    samples: Arc<AtomicU64>,
    errors: Arc<AtomicU64>,
    handle: JoinHandle<()>,
}

/// Run the stage until the duration passes or `stop` is set. `on_recording` is called once the take
/// folder exists (the CLI prints it).
pub fn run(
    opts: &RunOptions,
    stop: Arc<AtomicBool>,
    on_recording: &dyn Fn(&std::path::Path),
) -> Result<RunSummary, RunError> {
    let cfg = &opts.config;
    // 1. Where the take goes: checked before any device starts.
    let takes_root = opts.takes_dir.clone().unwrap_or_else(|| cfg.recording.takes_dir.clone());
    if opts.record {
        take::check_takes_root(&takes_root)?;
    }
    // 2. The stage.
    let stage = Arc::new(Stage::new(cfg.sim.clone()).map_err(|e| RunError::Stage(e.to_string()))?);
    let stage_cal = match &cfg.stage.calibration {
        None => stage.calibration(),
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| RunError::Calibration(format!("cannot read {}: {e}", path.display())))?;
            Calibration::from_toml(&text).map_err(|e| RunError::Calibration(format!("{}: {e}", path.display())))?
        }
    };
    let rate = cfg.sim.rate_hz;
    let start = monotonic_now().plus_ns(200_000_000);
    let factory = SimFactory::new(stage.clone(), start);
    let selectors: Vec<Selector> = if cfg.stage.devices.is_empty() {
        factory.list().into_iter().map(|l| l.selector).collect()
    } else {
        cfg.stage
            .devices
            .iter()
            .map(|s| s.parse::<Selector>().map_err(|e| RunError::Selector(e.to_string())))
            .collect::<Result<_, _>>()?
    };
    // 3. Open every device; cameras get calibration slots in the order they were opened.
    let mut drivers: Vec<Box<dyn Driver>> = Vec::new();
    let mut camera_devices = Vec::new();
    let mut slot_cameras = Vec::new();
    let mut slot_to_sim = Vec::new();
    for (i, sel) in selectors.iter().enumerate() {
        let index = DeviceIndex(i as u16);
        let drv = factory
            .open_indexed(sel, index)
            .map_err(|source| RunError::Device { selector: sel.to_string(), source })?;
        if drv.info().class == DeviceClass::Camera {
            let name = drv.info().name.clone();
            let Some(model) = stage_cal.cameras.iter().find(|c| c.name == name) else {
                return Err(RunError::Uncalibrated(name));
            };
            slot_cameras.push(model.clone());
            camera_devices.push(index);
            if let Selector::Sim { index, .. } = sel {
                slot_to_sim.push(*index as usize);
            }
        }
        drivers.push(drv);
    }
    let calibration = Calibration { cameras: slot_cameras };
    let infos: Vec<DeviceInfo> = drivers.iter().map(|d| d.info().clone()).collect();

    // 4. Live streaming servers (before the take and the devices: a port in use stops the run first).
    let rigid_ids: Vec<(DeviceIndex, u32)> = infos
        .iter()
        .enumerate()
        .filter(|(_, i)| i.class == DeviceClass::PoseTracker)
        .enumerate()
        .map(|(k, (d, _))| (DeviceIndex(d as u16), k as u32 + 1))
        .collect();
    let model = Arc::new(StreamModel {
        frame_rate_hz: rate,
        cameras: calibration.cameras.len() as u32,
        rigid_bodies: rigid_ids.iter().map(|(d, id)| (*id, infos[usize::from(d.0)].name.clone())).collect(),
        software: format!("mocapd {}", env!("CARGO_PKG_VERSION")),
    });
    let hub = Arc::new(StreamHub::new());
    let stream_stop = Arc::new(AtomicBool::new(false));
    let servers = stream::start_all(&cfg.stream, hub.clone(), model, stream_stop.clone())?;
    // Whatever way this function returns, the server threads stop.
    let _stop_servers = StopOnDrop(stream_stop.clone());
    for s in &servers {
        tracing::info!(server = s.name, endpoint = %s.endpoint, "streaming");
    }
    let mut latest_pose: std::collections::HashMap<DeviceIndex, crate::core::PoseEvent> = Default::default();

    // 5. The take.
    let mut recorder: Option<Recorder> = None;
    let mut take_dir = None;
    if opts.record {
        let wall = realtime_now_ns();
        let (date, utc) = take::utc_strings(wall);
        let session = if cfg.recording.session.is_empty() { date } else { cfg.recording.session.clone() };
        let (dir, name) = take::create_take_dir(&takes_root, &session)?;
        let meta = TakeMetadata {
            format: "mocapd-take".into(),
            format_version: 1,
            software: format!("mocapd {}", env!("CARGO_PKG_VERSION")),
            session,
            take: name,
            start_wall_clock_ns: wall,
            start_utc: utc,
            start_monotonic_ns: start.0,
            stage: "sim".into(),
            sim_seed: Some(cfg.sim.seed),
            frame_rate_hz: rate,
            camera_slots: calibration.cameras.iter().map(|c| c.name.clone()).collect(),
            devices: infos
                .iter()
                .enumerate()
                .map(|(i, info)| TakeDevice {
                    index: i as u16,
                    topic: format!("{}{}", take::DEVICE_TOPIC_PREFIX, info.name),
                    info: info.clone(),
                })
                .collect(),
            config_toml: opts.config_text.clone(),
            complete: false,
            totals: None,
        };
        let writer = TakeWriter::create(&dir, meta, &calibration)?;
        let (tx, rx) = mpsc::channel::<RecMsg>();
        let flush = Duration::from_millis(cfg.recording.flush_interval_ms);
        let handle = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || recorder_loop(writer, rx, flush))
            .map_err(RunError::Thread)?;
        recorder = Some((tx, handle));
        take_dir = Some(dir);
    }

    // 6. Device threads.
    let bus = Arc::new(SampleBus::new(drivers.len(), cfg.acquisition.queue_capacity));
    let dev_stop = Arc::new(AtomicBool::new(false));
    let _stop_devices = StopOnDrop(dev_stop.clone());
    let mut threads = Vec::new();
    for (i, mut drv) in drivers.into_iter().enumerate() {
        let info = drv.info().clone();
        drv.start().map_err(|source| RunError::Device { selector: info.selector.to_string(), source })?;
        let samples = Arc::new(AtomicU64::new(0));
        let errors = Arc::new(AtomicU64::new(0));
        let (b, s, e, st) = (bus.clone(), samples.clone(), errors.clone(), dev_stop.clone());
        let handle = std::thread::Builder::new()
            .name(format!("dev-{}", info.name))
            .spawn(move || device_loop(drv, i, &b, &s, &e, &st))
            .map_err(RunError::Thread)?;
        threads.push(DeviceThread { info, samples, errors, handle });
    }

    // Announced once devices and servers are up (scripts wait for this line).
    if let Some(dir) = &take_dir {
        on_recording(dir);
    }
    // 7. The pipeline, on this thread.
    let settings = CoreSettings {
        assembly_window_ns: (cfg.acquisition.assembly_window_ms * 1e6) as i64,
        sync_tolerance_ns: (cfg.acquisition.sync_tolerance_ms * 1e6) as i64,
    };
    let mut core = AcquisitionCore::new(&camera_devices, settings);
    let mut pipeline = LivePipeline::new(&calibration, cfg.reconstruction, cfg.tracking, rate);
    let mut live_skeleton = LiveSkeleton::new(&cfg.skeleton, rate).map_err(RunError::Skeleton)?;
    let mut evaluator =
        (slot_to_sim.len() == calibration.cameras.len()).then(|| Evaluator::new(stage.clone(), slot_to_sim));
    let end = opts.duration.map(|d| start.plus_ns(d.as_nanos() as i64));
    let wall_start = Instant::now();
    let mut batch = Vec::new();
    let mut events = Vec::new();
    let mut frames = 0u64;
    let mut points_total = 0u64;
    let mut rec_failed = false;
    let mut stopping = false;
    loop {
        let now = monotonic_now();
        if !stopping && (stop.load(Ordering::Relaxed) || end.is_some_and(|e| now >= e)) {
            stopping = true;
            dev_stop.store(true, Ordering::Relaxed);
        }
        batch.clear();
        let more = bus.drain(&mut batch, Duration::from_millis(5));
        let now = monotonic_now();
        for s in batch.drain(..) {
            // Samples past the end of the run are not part of it.
            if end.is_some_and(|e| s.host_time > e) {
                continue;
            }
            core.on_sample(&s, now, &mut events);
            if let Some((tx, _)) = &recorder {
                if !rec_failed && tx.send(RecMsg::Sample(s)).is_err() {
                    rec_failed = true;
                }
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
                let frame = pipeline.process(&set);
                let skeleton = live_skeleton.as_mut().and_then(|s| s.process(&frame).1).map(Arc::new);
                if !servers.is_empty() {
                    hub.publish(Arc::new(live_frame(&frame, rate, &rigid_ids, &latest_pose, skeleton)));
                }
                frames += 1;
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
                if let Some((tx, _)) = &recorder {
                    if !rec_failed && tx.send(RecMsg::Frame(frame)).is_err() {
                        rec_failed = true;
                    }
                }
            }
        }
        if !more {
            break;
        }
    }
    let wall_time_s = wall_start.elapsed().as_secs_f64();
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
    for (i, t) in threads.into_iter().enumerate() {
        if t.handle.join().is_err() {
            tracing::error!(device = %t.info.name, "device thread panicked");
        }
        if let Some(fit) = core.clock_fit(DeviceIndex(i as u16)) {
            clock_fits.push(ClockFitSummary {
                device: t.info.name.clone(),
                drift_ppm: fit.drift * 1e6,
                jitter_us: fit.jitter_ns / 1e3,
            });
        }
        devices.push(DeviceSummary {
            name: t.info.name.clone(),
            selector: t.info.selector.to_string(),
            samples: t.samples.load(Ordering::Relaxed),
            errors: t.errors.load(Ordering::Relaxed),
            queue: queue_stats.get(i).copied().unwrap_or_default(),
        });
    }
    let mut recording_error = None;
    if let Some((tx, handle)) = recorder {
        drop(tx);
        match handle.join() {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => recording_error = Some(e),
            Err(_) => recording_error = Some("recorder thread panicked".into()),
        }
    }
    let stats = core.stats();
    let acc = evaluator.map(|e| e.accuracy().clone());
    Ok(RunSummary {
        frames,
        frame_rate_hz: rate,
        cameras: calibration.cameras.len(),
        markers_truth: stage.marker_names().len(),
        frames_dropped: devices.iter().map(|d| d.queue.dropped).sum::<u64>() + stats.late_samples,
        points_per_frame_mean: if frames > 0 { points_total as f64 / frames as f64 } else { 0.0 },
        rms_error_m: acc.as_ref().and_then(Accuracy::rms_m),
        take_dir,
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
        accuracy: acc,
        streams,
    })
}

/// The live form of a reconstructed frame: its markers, and the latest pose of every tracker (tracked
/// when the pose is at most 50 ms older or newer than the frame).
fn live_frame(
    frame: &Frame3D,
    rate: f64,
    rigid_ids: &[(DeviceIndex, u32)],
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

fn device_loop(
    mut drv: Box<dyn Driver>,
    index: usize,
    bus: &SampleBus,
    samples: &AtomicU64,
    errors: &AtomicU64,
    stop: &AtomicBool,
) {
    let name = drv.info().name.clone();
    let span = tracing::info_span!("device", name = %name);
    let _guard = span.enter();
    let mut consecutive = 0u32;
    while !stop.load(Ordering::Relaxed) {
        match drv.read(Duration::from_millis(100)) {
            Ok(s) => {
                consecutive = 0;
                samples.fetch_add(1, Ordering::Relaxed);
                bus.push(index, s);
            }
            Err(e) if e.kind() == ErrorKind::Timeout => {}
            Err(e) => {
                errors.fetch_add(1, Ordering::Relaxed);
                consecutive += 1;
                tracing::warn!("read failed: {e}");
                if e.kind() == ErrorKind::Disconnected || consecutive > 100 {
                    tracing::error!("giving up on {name}: {e}");
                    break;
                }
            }
        }
    }
    if let Err(e) = drv.stop() {
        tracing::warn!("stop failed: {e}");
    }
    bus.close(index);
}

fn recorder_loop(mut writer: TakeWriter, rx: mpsc::Receiver<RecMsg>, flush: Duration) -> Result<PathBuf, String> {
    let mut next_flush = Instant::now() + flush;
    let mut error: Option<String> = None;
    loop {
        let wait = next_flush.saturating_duration_since(Instant::now());
        match rx.recv_timeout(wait) {
            Ok(msg) => {
                if error.is_none() {
                    let r = match &msg {
                        RecMsg::Sample(s) => writer.write_sample(s),
                        RecMsg::Frame(f) => writer.write_frame(f),
                    };
                    if let Err(e) = r {
                        tracing::error!(
                            "recording stopped: {e}; acquisition continues, the take keeps what was written"
                        );
                        error = Some(e.to_string());
                    }
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        if Instant::now() >= next_flush {
            if error.is_none() {
                if let Err(e) = writer.flush() {
                    tracing::error!("recording stopped: {e}");
                    error = Some(e.to_string());
                }
            }
            next_flush += flush;
            if next_flush < Instant::now() {
                next_flush = Instant::now() + flush;
            }
        }
    }
    if let Some(e) = error {
        return Err(e);
    }
    writer.finish(monotonic_now()).map_err(|e| e.to_string())
}
