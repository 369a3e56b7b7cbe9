//! Frame sets from free-running cameras (no genlock): assembly by host timestamp, sans-IO like the
//! rest of the acquisition core ([`crate::core`], which feeds this when `[stage] sync =
//! "timestamps"` and a camera sample carries no genlock tick).
//!
//! A common frame clock runs at the stage rate: set `n` is at host time `origin + n / rate` (the
//! origin is the run's start, so set `n` of a simulated stage is stage time `n / rate`, where its
//! truth is). Each camera's frames go to a [`CameraResampler`] (engine): the camera's frame times
//! from a robust fit of its kernel stamps against its frame counter, its 2D points linked frame to
//! frame, and, for a set's time, each point moved to that time by interpolation between the camera's
//! frames before and after it (see [`mocap_engine::reconstruct::resample`]).
//!
//! Set `n` is emitted once every camera has a frame after its time (**one camera frame of latency**,
//! plus the stamp jitter and the pipeline's own delay), or when `wait` has passed beyond one frame
//! period after its time; a camera without a frame after the set's time then gives its nearest frame
//! unshifted (counted in [`FrameSet::out_of_sync`]), and a camera with no frame within a period is
//! missing. Sets to which no camera contributed are skipped (counted).
//!
//! **Rate watch**: each camera's measured rate (the slope of its clock fit over the last
//! `clock-window` frames: robust to jitter, dropped frames and a wild stamp) is compared with the
//! configured rate; leaving the band `rate +- rate-band-pct %` logs a warning and counts one
//! [`FreeRunStats::rate_warnings`]; coming back logs it too.
//!
//! **Offsets estimated from the images** (`[stage] sync = "estimate"`, settings in
//! `[acquisition.estimate]`, [`EstimateConfig`]): for cameras whose stamps are each late by an
//! unknown constant (a USB stack stamping at the end of a transfer). The first `window-s` seconds of
//! frames (from the first camera frame) are kept, not assembled; then the offsets are estimated on a
//! thread of their own ([`mocap_engine::reconstruct::sync`]: the epipolar residual of the 2D
//! trajectories against the calibration by default, or a flash, or cross-correlated 2D speeds),
//! logged, and every kept frame is replayed with its stamp corrected (`stamp - offset`), so the
//! sets of the window are assembled too (late by the window plus the estimate's time: the one
//! price). From then on it runs as `"timestamps"` on the corrected stamps. Camera slot 0 is the
//! reference (offset 0): a latency common to all cameras is invisible in the images. A failed
//! estimate is logged and counted, and the stamps are used as they are. With `reestimate-s` > 0 the
//! offsets are estimated again on each later window of that length (corrected frames; the residual
//! offsets are added) and applied when a camera's changed by more than a tenth of a frame (its 2D
//! history is restarted: a few sets without its interpolation). The figures (measured rates, rate
//! warnings per camera, offsets) are in [`FreeRunReport`], shared with the metrics listener.

use std::collections::{HashMap, VecDeque};
use std::sync::{mpsc, Arc, Mutex, PoisonError};

use mocap_drivers::{Centroid, CentroidFrame, DeviceIndex, HostTime};
use mocap_engine::camera::CameraModel;
use mocap_engine::reconstruct::resample::{CameraFrame2D, CameraResampler, ResampleParams};
use mocap_engine::reconstruct::sync::{
    estimate_offsets_epipolar, estimate_offsets_flash, estimate_offsets_speed, CameraOffset, EpipolarSyncParams,
    FlashFrame, FlashParams, SyncMethod,
};
use nalgebra::Point2;
use serde::{Deserialize, Serialize};

use crate::core::{FrameSet, View};
use crate::metrics::{Exposition, Labels};

/// `[acquisition.estimate]`: camera offsets estimated from the images (`[stage] sync = "estimate"`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default, rename_all = "kebab-case")]
pub struct EstimateConfig {
    /// Seconds of frames the estimate uses (from the first camera frame).
    pub window_s: f64,
    /// `epipolar` (calibrated cameras: the residual of 2D trajectories against the epipolar
    /// geometry), `flash` (a flash all cameras see in the window), `speed` (cross-correlated 2D
    /// speeds: uncalibrated, weak).
    pub method: SyncMethod,
    /// Offsets searched either way, frames.
    pub search_frames: f64,
    /// Scale of the epipolar method's robust loss, pixels.
    pub robust_px: f64,
    /// The cameras' exposure, us (flash method: the onset within the exposure).
    pub exposure_us: f64,
    /// How long a flash lasts, s (flash method; 0 = unknown).
    pub flash_duration_s: f64,
    /// A frame whose largest blob is at least this large, pixels, is lit by a flash.
    pub flash_min_area_px: f64,
    /// Estimate again every this many seconds on the corrected frames (0 = once).
    pub reestimate_s: f64,
}

impl Default for EstimateConfig {
    fn default() -> Self {
        EstimateConfig {
            window_s: 2.0,
            method: SyncMethod::Epipolar,
            search_frames: 1.5,
            robust_px: 1.5,
            exposure_us: 1000.0,
            flash_duration_s: 0.05,
            flash_min_area_px: 1000.0,
            reestimate_s: 0.0,
        }
    }
}

impl EstimateConfig {
    /// Range checks; the message names the key.
    pub fn validate(&self) -> Result<(), String> {
        let within = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        let checks = [
            ("window-s", self.window_s, 0.25, 60.0),
            ("search-frames", self.search_frames, 0.1, 20.0),
            ("robust-px", self.robust_px, 0.01, 100.0),
            ("exposure-us", self.exposure_us, 1.0, 1e6),
            ("flash-duration-s", self.flash_duration_s, 0.0, 10.0),
            ("flash-min-area-px", self.flash_min_area_px, 1.0, 1e8),
            ("reestimate-s", self.reestimate_s, 0.0, 86_400.0),
        ];
        for (key, v, lo, hi) in checks {
            if !within(v, lo, hi) {
                return Err(format!("[acquisition.estimate] {key} = {v}: allowed {lo}..={hi}"));
            }
        }
        if self.reestimate_s > 0.0 && self.reestimate_s < self.window_s {
            return Err(format!(
                "[acquisition.estimate] reestimate-s = {} is shorter than window-s = {}: use 0 (once) or at least the window",
                self.reestimate_s, self.window_s
            ));
        }
        Ok(())
    }
}

/// What `sync = "estimate"` needs: its settings and the cameras' calibration (slot order).
#[derive(Debug, Clone)]
pub struct EstimateSetup {
    /// The settings.
    pub config: EstimateConfig,
    /// The calibrated cameras, in slot order (the epipolar method's geometry).
    pub cameras: Vec<CameraModel>,
}

/// Settings of the free-running assembly.
#[derive(Debug, Clone)]
pub struct FreeRunSettings {
    /// The common frame clock's rate, Hz (the stage rate), and every camera's configured rate.
    pub rate_hz: f64,
    /// Host time of set 0.
    pub origin: HostTime,
    /// How long past one frame period after its time a set waits for cameras, ns.
    pub wait_ns: i64,
    /// Half-width of the rate band, percent of the configured rate.
    pub rate_band_pct: f64,
    /// Resampling.
    pub resample: ResampleParams,
    /// Offsets estimated from the images (`sync = "estimate"`); `None`: the stamps are trusted.
    pub estimate: Option<EstimateSetup>,
}

/// Frames a camera's clock fit must hold before its rate is judged (half a second at 120 Hz).
pub const RATE_WATCH_MIN_FRAMES: usize = 64;

/// Counters of the free-running assembly.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct FreeRunStats {
    /// Sets emitted.
    pub sets: u64,
    /// Sets skipped: no camera had a frame near their time.
    pub sets_skipped: u64,
    /// Points moved to their set's time.
    pub points_interpolated: u64,
    /// Points passed through unshifted (no partner in the neighbouring frame, or no frame after the
    /// set's time).
    pub points_unshifted: u64,
    /// Frames refused: a stamp not after the camera's previous frame.
    pub frames_refused: u64,
    /// Times a camera's measured rate left its band.
    pub rate_warnings: u64,
}

/// A camera's measured rate ([`FreeRunAssembler::camera_rates`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CameraRate {
    /// The camera.
    pub device: DeviceIndex,
    /// Its measured rate, Hz (once [`RATE_WATCH_MIN_FRAMES`] frames are in its clock fit).
    pub measured_hz: Option<f64>,
    /// Whether it is outside its band now.
    pub out_of_band: bool,
}

/// What is kept of a camera frame to rebuild centroids: stamp, size, areas.
#[derive(Debug, Clone)]
struct FrameMeta {
    seq: u64,
    host_time: HostTime,
    width: u32,
    height: u32,
    areas: Vec<f32>,
}

struct CameraState {
    device: DeviceIndex,
    resampler: CameraResampler,
    meta: VecDeque<FrameMeta>,
    measured_hz: Option<f64>,
    out_of_band: bool,
    rate_warnings: u64,
    /// Subtracted from its stamps, ns.
    offset_ns: i64,
    offset: Option<CameraOffset>,
}

/// Kept frame metadata per camera (as many as the resampler keeps frames).
const KEPT_META: usize = 16;

impl CameraState {
    fn new(device: DeviceIndex, params: ResampleParams) -> Self {
        CameraState {
            device,
            resampler: CameraResampler::new(params),
            meta: VecDeque::new(),
            measured_hz: None,
            out_of_band: false,
            rate_warnings: 0,
            offset_ns: 0,
            offset: None,
        }
    }
}

/// One camera's figures in a [`FreeRunReport`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CameraReport {
    /// The camera.
    pub device: DeviceIndex,
    /// Its measured frame rate, Hz.
    pub measured_hz: Option<f64>,
    /// Whether it is outside its rate band now.
    pub out_of_band: bool,
    /// Times its rate left the band.
    pub rate_warnings: u64,
    /// Its estimated time offset (`sync = "estimate"`), applied to its stamps.
    pub offset: Option<CameraOffset>,
}

/// The free-running figures shared with the metrics listener and the run summary.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FreeRunReport {
    /// Per camera, slot order.
    pub cameras: Vec<CameraReport>,
    /// Estimates made (`sync = "estimate"`).
    pub estimates: u64,
    /// Estimates that failed (the stamps were then used as they were).
    pub estimate_failures: u64,
    /// The last failure's message.
    pub last_estimate_error: Option<String>,
    /// Whether the first estimate is still pending (frames kept, not yet assembled).
    pub estimating: bool,
}

impl FreeRunReport {
    /// Add the free-running metrics to `x`: per camera `mocapd_camera_measured_rate_hz`,
    /// `mocapd_camera_rate_warnings_total`, `mocapd_camera_time_offset_seconds`,
    /// `mocapd_camera_time_offset_spread_seconds`; `mocapd_sync_estimates_total`,
    /// `mocapd_sync_estimate_failures_total`. `name` gives a device's name for the `device` label.
    pub fn write_metrics(&self, x: &mut Exposition, name: &dyn Fn(DeviceIndex) -> String) {
        let names: Vec<String> = self.cameras.iter().map(|c| name(c.device)).collect();
        let labels: Vec<[(&str, &str); 1]> = names.iter().map(|n| [("device", n.as_str())]).collect();
        let per = |f: &dyn Fn(&CameraReport) -> Option<f64>| -> Vec<(Labels<'_>, f64)> {
            self.cameras.iter().zip(&labels).filter_map(|(c, l)| f(c).map(|v| (&l[..], v))).collect()
        };
        x.gauge(
            "mocapd_camera_measured_rate_hz",
            "Free-running camera frame rate measured from its stamps (clock fit slope).",
            &per(&|c| c.measured_hz),
        );
        x.counter(
            "mocapd_camera_rate_warnings_total",
            "Times a free-running camera's measured rate left its configured band.",
            &per(&|c| Some(c.rate_warnings as f64)),
        );
        x.gauge(
            "mocapd_camera_time_offset_seconds",
            "Estimated stamp offset of each camera from the reference camera, subtracted from its stamps.",
            &per(&|c| c.offset.map(|o| o.offset_s)),
        );
        x.gauge(
            "mocapd_camera_time_offset_spread_seconds",
            "Spread of each camera's estimated offset (pair residual RMS or flash interval half-width).",
            &per(&|c| c.offset.map(|o| o.spread_s)),
        );
        x.counter("mocapd_sync_estimates_total", "Camera offset estimates made.", &[(&[], self.estimates as f64)]);
        x.counter(
            "mocapd_sync_estimate_failures_total",
            "Camera offset estimates that failed (stamps used as they were).",
            &[(&[], self.estimate_failures as f64)],
        );
    }
}

/// A camera frame kept for the estimate.
#[derive(Debug, Clone)]
struct Kept {
    device: DeviceIndex,
    seq: u64,
    host_time: HostTime,
    frame: CentroidFrame,
}

/// Result of an estimate: offsets by device, or the error.
type EstimateResult = Result<Vec<(DeviceIndex, CameraOffset)>, String>;

/// Where the estimate is.
enum Phase {
    /// Assembling (stamps corrected by the offsets known).
    Running,
    /// Keeping frames for the first estimate.
    Gathering,
    /// The first estimate runs; frames are still kept.
    Estimating(mpsc::Receiver<EstimateResult>),
}

/// Run one estimate over kept frames (stamps in seconds from `origin`).
fn run_estimate(
    kept: &[Kept],
    devices: &[DeviceIndex],
    setup: &EstimateSetup,
    rate_hz: f64,
    origin: HostTime,
    gate_px: f64,
) -> EstimateResult {
    let mut frames: Vec<Vec<CameraFrame2D>> = vec![Vec::new(); devices.len()];
    let mut flashes: Vec<Vec<FlashFrame>> = vec![Vec::new(); devices.len()];
    for k in kept {
        let Some(slot) = devices.iter().position(|d| *d == k.device) else { continue };
        let (Some(f), Some(fl)) = (frames.get_mut(slot), flashes.get_mut(slot)) else { continue };
        if f.last().is_some_and(|l| l.seq >= k.seq) {
            continue;
        }
        let t = (k.host_time.0 - origin.0) as f64 * 1e-9;
        let pts: Vec<Point2<f64>> = k.frame.centroids.iter().map(|c| Point2::new(c.x, c.y)).collect();
        let largest = k.frame.centroids.iter().map(|c| f64::from(c.area)).fold(0.0, f64::max);
        f.push(CameraFrame2D { seq: k.seq, time_s: t, points: pts });
        fl.push(FlashFrame { seq: k.seq, time_s: t, largest_area_px: largest });
    }
    let c = setup.config;
    let offsets = match c.method {
        SyncMethod::Epipolar => {
            let params = EpipolarSyncParams {
                search_frames: c.search_frames,
                robust_px: c.robust_px,
                gate_px,
                ..EpipolarSyncParams::default()
            };
            estimate_offsets_epipolar(&setup.cameras, &frames, rate_hz, &params).map(|e| e.offsets)
        }
        SyncMethod::Flash => {
            let params = FlashParams {
                min_area_px: c.flash_min_area_px,
                exposure_s: c.exposure_us * 1e-6,
                duration_s: c.flash_duration_s,
                ..FlashParams::default()
            };
            estimate_offsets_flash(&flashes, rate_hz, &params)
        }
        SyncMethod::Speed => estimate_offsets_speed(&frames, rate_hz, gate_px, c.search_frames.ceil() as usize),
    };
    offsets.map(|o| devices.iter().copied().zip(o).collect()).map_err(|e| e.to_string())
}

/// The free-running frame-set assembler (see the [module docs](self)).
pub struct FreeRunAssembler {
    settings: FreeRunSettings,
    cameras: Vec<CameraState>,
    slot: HashMap<DeviceIndex, usize>,
    next_set: Option<u64>,
    stats: FreeRunStats,
    points: Vec<Point2<f64>>,
    phase: Phase,
    /// Frames kept for an estimate (the first: uncorrected; later ones: corrected).
    kept: Vec<Kept>,
    /// Stamp of the first kept frame.
    kept_from: Option<HostTime>,
    /// A later estimate running in the background.
    again: Option<mpsc::Receiver<EstimateResult>>,
    report: Arc<Mutex<FreeRunReport>>,
}

impl FreeRunAssembler {
    /// An assembler for these camera devices, in slot (calibration) order.
    pub fn new(cameras: &[DeviceIndex], settings: FreeRunSettings) -> Self {
        let mut a = FreeRunAssembler {
            settings,
            cameras: Vec::new(),
            slot: HashMap::new(),
            next_set: None,
            stats: FreeRunStats::default(),
            points: Vec::new(),
            phase: Phase::Running,
            kept: Vec::new(),
            kept_from: None,
            again: None,
            report: Arc::new(Mutex::new(FreeRunReport::default())),
        };
        if a.settings.estimate.is_some() {
            a.phase = Phase::Gathering;
        }
        a.set_cameras(cameras);
        a.publish();
        a
    }

    /// The shared report (measured rates, warnings, offsets), updated as frames come.
    pub fn report_handle(&self) -> Arc<Mutex<FreeRunReport>> {
        Arc::clone(&self.report)
    }

    /// A copy of the report now.
    pub fn report(&self) -> FreeRunReport {
        self.report.lock().unwrap_or_else(PoisonError::into_inner).clone()
    }

    fn publish(&self) {
        let mut r = self.report.lock().unwrap_or_else(PoisonError::into_inner);
        r.cameras = self
            .cameras
            .iter()
            .map(|c| CameraReport {
                device: c.device,
                measured_hz: c.measured_hz,
                out_of_band: c.out_of_band,
                rate_warnings: c.rate_warnings,
                offset: c.offset,
            })
            .collect();
        r.estimating = !matches!(self.phase, Phase::Running);
    }

    /// Change the camera devices (slot order), keeping the state of the cameras that stay.
    pub fn set_cameras(&mut self, cameras: &[DeviceIndex]) {
        let mut old: HashMap<DeviceIndex, CameraState> = self.cameras.drain(..).map(|c| (c.device, c)).collect();
        let params = self.settings.resample;
        self.cameras = cameras.iter().map(|d| old.remove(d).unwrap_or_else(|| CameraState::new(*d, params))).collect();
        self.slot = cameras.iter().enumerate().map(|(s, d)| (*d, s)).collect();
    }

    /// Counters so far.
    pub fn stats(&self) -> FreeRunStats {
        self.stats
    }

    /// Each camera's measured rate and whether it is out of its band, in slot order.
    pub fn camera_rates(&self) -> Vec<CameraRate> {
        self.cameras
            .iter()
            .map(|c| CameraRate { device: c.device, measured_hz: c.measured_hz, out_of_band: c.out_of_band })
            .collect()
    }

    fn period_ns(&self) -> f64 {
        1e9 / self.settings.rate_hz
    }

    /// Host time of set `n`, ns.
    fn set_time_ns(&self, n: u64) -> i64 {
        self.settings.origin.0 + (n as f64 * self.period_ns()).round() as i64
    }

    fn to_s(&self, t: i64) -> f64 {
        (t - self.settings.origin.0) as f64 * 1e-9
    }

    /// One camera frame (centroids already validated). Sets that became ready go to `out`. Returns
    /// false when the device is not one of the cameras.
    pub fn on_frame(
        &mut self,
        device: DeviceIndex,
        seq: u64,
        host_time: HostTime,
        frame: &CentroidFrame,
        out: &mut Vec<FrameSet>,
    ) -> bool {
        let Some(&slot) = self.slot.get(&device) else { return false };
        if matches!(self.phase, Phase::Running) {
            let offset = self.cameras.get(slot).map_or(0, |c| c.offset_ns);
            let corrected = HostTime(host_time.0 - offset);
            self.accept(slot, device, seq, corrected, frame, out);
            self.keep_for_reestimate(device, seq, corrected, frame);
        } else {
            self.kept.push(Kept { device, seq, host_time, frame: frame.clone() });
            let from = *self.kept_from.get_or_insert(host_time);
            let window = self.settings.estimate.as_ref().map_or(0.0, |e| e.config.window_s);
            if matches!(self.phase, Phase::Gathering) && (host_time.0 - from.0) as f64 * 1e-9 >= window {
                self.start_first_estimate();
            }
        }
        self.poll(out);
        true
    }

    /// Start the first estimate on its own thread (inline when no thread can be made).
    fn start_first_estimate(&mut self) {
        let Some(setup) = self.settings.estimate.clone() else {
            self.phase = Phase::Running;
            return;
        };
        let kept = self.kept.clone();
        let devices: Vec<DeviceIndex> = self.cameras.iter().map(|c| c.device).collect();
        let (rate, origin, gate) = (self.settings.rate_hz, self.settings.origin, self.settings.resample.gate_px);
        let (tx, rx) = mpsc::channel();
        let setup_thread = setup.clone();
        let spawned = std::thread::Builder::new().name("sync-estimate".into()).spawn(move || {
            // The receiver may be gone (the run ended): nothing to do then.
            let _ = tx.send(run_estimate(&kept, &devices, &setup_thread, rate, origin, gate));
        });
        match spawned {
            Ok(_) => self.phase = Phase::Estimating(rx),
            Err(e) => {
                tracing::warn!("no thread for the offset estimate ({e}): estimating on the pipeline thread");
                let devices: Vec<DeviceIndex> = self.cameras.iter().map(|c| c.device).collect();
                let r = run_estimate(&self.kept, &devices, &setup, rate, origin, gate);
                let (tx, rx) = mpsc::channel();
                let _ = tx.send(r);
                self.phase = Phase::Estimating(rx);
            }
        }
        self.publish();
    }

    /// Keep corrected frames for the next estimate when re-estimation is on; start it when a window
    /// is full and `reestimate-s` has passed since the last.
    fn keep_for_reestimate(&mut self, device: DeviceIndex, seq: u64, host_time: HostTime, frame: &CentroidFrame) {
        let Some(setup) = self.settings.estimate.clone() else { return };
        let c = setup.config;
        if c.reestimate_s <= 0.0 || self.again.is_some() {
            return;
        }
        let from = *self.kept_from.get_or_insert(host_time);
        let since = (host_time.0 - from.0) as f64 * 1e-9;
        if since < c.reestimate_s - c.window_s {
            return;
        }
        self.kept.push(Kept { device, seq, host_time, frame: frame.clone() });
        if since >= c.reestimate_s {
            let kept = std::mem::take(&mut self.kept);
            self.kept_from = None;
            let devices: Vec<DeviceIndex> = self.cameras.iter().map(|c| c.device).collect();
            let (rate, origin, gate) = (self.settings.rate_hz, self.settings.origin, self.settings.resample.gate_px);
            let (tx, rx) = mpsc::channel();
            let spawned = std::thread::Builder::new().name("sync-estimate".into()).spawn(move || {
                let _ = tx.send(run_estimate(&kept, &devices, &setup, rate, origin, gate));
            });
            if spawned.is_ok() {
                self.again = Some(rx);
            }
        }
    }

    /// Take a finished estimate: the first replays the kept frames; a later one adjusts.
    fn poll(&mut self, out: &mut Vec<FrameSet>) {
        if let Phase::Estimating(rx) = &self.phase {
            match rx.try_recv() {
                Ok(result) => self.finish_first(result, out),
                Err(mpsc::TryRecvError::Empty) => {}
                Err(mpsc::TryRecvError::Disconnected) => {
                    self.finish_first(Err("the estimate's thread ended without a result".into()), out)
                }
            }
        }
        if let Some(rx) = &self.again {
            let result = match rx.try_recv() {
                Ok(r) => Some(r),
                Err(mpsc::TryRecvError::Empty) => None,
                Err(mpsc::TryRecvError::Disconnected) => Some(Err("the estimate's thread ended".into())),
            };
            if let Some(r) = result {
                self.again = None;
                self.apply_again(r);
            }
        }
    }

    fn count_estimate(&mut self, result: &EstimateResult) {
        let mut r = self.report.lock().unwrap_or_else(PoisonError::into_inner);
        r.estimates += 1;
        if let Err(e) = result {
            r.estimate_failures += 1;
            r.last_estimate_error = Some(e.clone());
        }
    }

    fn finish_first(&mut self, result: EstimateResult, out: &mut Vec<FrameSet>) {
        self.count_estimate(&result);
        let rate = self.settings.rate_hz;
        match result {
            Ok(offsets) => {
                for (device, o) in offsets {
                    if let Some(c) = self.slot.get(&device).and_then(|&s| self.cameras.get_mut(s)) {
                        c.offset_ns = (o.offset_s * 1e9).round() as i64;
                        c.offset = Some(o);
                    }
                    tracing::info!(
                        device = device.0,
                        offset_ms = o.offset_s * 1e3,
                        offset_frames = o.offset_s * rate,
                        spread_ms = o.spread_s * 1e3,
                        support = o.support,
                        "camera time offset estimated from the images; its stamps are corrected by it"
                    );
                }
            }
            Err(e) => tracing::warn!(
                "camera time offsets could not be estimated ({e}); running on the stamps as they are: check that the \
                 performer moves in view of every camera during [acquisition.estimate] window-s, or use method = \
                 \"flash\" with a flash in the window"
            ),
        }
        self.phase = Phase::Running;
        let kept = std::mem::take(&mut self.kept);
        self.kept_from = None;
        for k in kept {
            let Some(&slot) = self.slot.get(&k.device) else { continue };
            let offset = self.cameras.get(slot).map_or(0, |c| c.offset_ns);
            let corrected = HostTime(k.host_time.0 - offset);
            self.accept(slot, k.device, k.seq, corrected, &k.frame, out);
        }
        self.publish();
    }

    fn apply_again(&mut self, result: EstimateResult) {
        self.count_estimate(&result);
        let (rate, params) = (self.settings.rate_hz, self.settings.resample);
        match result {
            Ok(residuals) => {
                for (device, o) in residuals {
                    let Some(c) = self.slot.get(&device).and_then(|&s| self.cameras.get_mut(s)) else { continue };
                    if (o.offset_s * rate).abs() <= 0.1 {
                        continue;
                    }
                    let total = c.offset.map_or(0.0, |p| p.offset_s) + o.offset_s;
                    c.offset_ns = (total * 1e9).round() as i64;
                    c.offset = Some(CameraOffset { offset_s: total, offset_frames: total * rate, ..o });
                    c.resampler = CameraResampler::new(params);
                    c.meta.clear();
                    tracing::info!(
                        device = device.0,
                        offset_ms = total * 1e3,
                        change_ms = o.offset_s * 1e3,
                        "camera time offset re-estimated and changed"
                    );
                }
            }
            Err(e) => tracing::warn!("camera time offsets could not be re-estimated ({e}); keeping the last ones"),
        }
        self.publish();
    }

    /// One frame on the corrected clock into its camera's resampler; sets that became ready go to
    /// `out`.
    fn accept(
        &mut self,
        slot: usize,
        device: DeviceIndex,
        seq: u64,
        host_time: HostTime,
        frame: &CentroidFrame,
        out: &mut Vec<FrameSet>,
    ) {
        let t = self.to_s(host_time.0);
        self.points.clear();
        self.points.extend(frame.centroids.iter().map(|c| Point2::new(c.x, c.y)));
        let (rate, band) = (self.settings.rate_hz, self.settings.rate_band_pct);
        let Some(cam) = self.cameras.get_mut(slot) else { return };
        if !cam.resampler.push(seq, t, &self.points) {
            self.stats.frames_refused += 1;
            return;
        }
        cam.meta.push_back(FrameMeta {
            seq,
            host_time,
            width: frame.width,
            height: frame.height,
            areas: frame.centroids.iter().map(|c| c.area).collect(),
        });
        while cam.meta.len() > KEPT_META {
            cam.meta.pop_front();
        }
        // The rate watch.
        let clock = cam.resampler.clock();
        if clock.len() >= RATE_WATCH_MIN_FRAMES {
            if let Some(measured) = clock.rate_hz() {
                cam.measured_hz = Some(measured);
                let off = ((measured / rate) - 1.0).abs() * 100.0 > band;
                if off && !cam.out_of_band {
                    self.stats.rate_warnings += 1;
                    cam.rate_warnings += 1;
                    tracing::warn!(
                        device = device.0,
                        measured_hz = measured,
                        configured_hz = rate,
                        band_pct = band,
                        "camera frame rate outside its configured band: check the camera's mode (fps), its USB \
                         bandwidth and exposure (a long exposure lowers the rate)"
                    );
                } else if !off && cam.out_of_band {
                    tracing::info!(device = device.0, measured_hz = measured, "camera frame rate back in its band");
                }
                cam.out_of_band = off;
            }
        }
        if seq % 32 == 0 {
            self.publish();
        }
        if self.next_set.is_none() {
            // The first set at or after the first frame.
            let n = (t * rate).ceil().max(0.0);
            self.next_set = Some(n as u64);
        }
        self.emit(None, out);
    }

    /// Let time pass: sets whose wait has expired go to `out`.
    pub fn on_time(&mut self, now: HostTime, out: &mut Vec<FrameSet>) {
        self.poll(out);
        if matches!(self.phase, Phase::Running) {
            self.emit(Some(now), out);
        }
    }

    /// Emit every set up to the newest frame (end of a run). A first estimate still pending is made
    /// (or waited for) on what was kept.
    pub fn flush(&mut self, out: &mut Vec<FrameSet>) {
        if matches!(self.phase, Phase::Gathering) && !self.kept.is_empty() {
            self.start_first_estimate();
        }
        if let Phase::Estimating(rx) = &self.phase {
            let r = rx.recv().unwrap_or_else(|_| Err("the estimate's thread ended without a result".into()));
            self.finish_first(r, out);
        }
        self.phase = Phase::Running;
        self.publish();
        let newest = self.cameras.iter().filter_map(|c| c.resampler.latest_time_s()).fold(f64::NEG_INFINITY, f64::max);
        if newest.is_finite() {
            let until = self
                .settings
                .origin
                .plus_ns((newest * 1e9) as i64 + self.period_ns() as i64 + self.settings.wait_ns + 1);
            self.emit(Some(until), out);
        }
    }

    fn emit(&mut self, now: Option<HostTime>, out: &mut Vec<FrameSet>) {
        // A long silence of every camera costs one cheap empty set per frame period (skipped, counted).
        let period = self.period_ns();
        while let Some(n) = self.next_set {
            let t_ns = self.set_time_ns(n);
            let t = self.to_s(t_ns);
            let all_ready = self.cameras.iter().all(|c| c.resampler.ready(t));
            let expired = now.is_some_and(|now| (now.0 - t_ns) as f64 > period + self.settings.wait_ns as f64);
            if !(all_ready || expired) {
                break;
            }
            let set = self.build(n, t_ns, t);
            self.next_set = Some(n + 1);
            for c in &mut self.cameras {
                c.resampler.discard_before(t);
            }
            match set {
                Some(s) => {
                    self.stats.sets += 1;
                    out.push(s);
                }
                None => self.stats.sets_skipped += 1,
            }
        }
    }

    fn build(&mut self, n: u64, t_ns: i64, t: f64) -> Option<FrameSet> {
        let mut views = Vec::with_capacity(self.cameras.len());
        let mut stamps = Vec::new();
        let (mut missing, mut unshifted_views) = (0u32, 0u32);
        for c in &self.cameras {
            let Some(r) = c.resampler.sample(t) else {
                missing += 1;
                views.push(None);
                continue;
            };
            let Some(meta) = c.meta.iter().find(|m| m.seq == r.base_seq) else {
                missing += 1;
                views.push(None);
                continue;
            };
            if !c.resampler.ready(t) {
                unshifted_views += 1;
            }
            let centroids: Vec<Centroid> = r
                .points
                .iter()
                .zip(&r.base_index)
                .map(|(p, &i)| Centroid { x: p.x, y: p.y, area: meta.areas.get(i).copied().unwrap_or(1.0) })
                .collect();
            let moved = r.interpolated.iter().filter(|m| **m).count() as u64;
            self.stats.points_interpolated += moved;
            self.stats.points_unshifted += r.interpolated.len() as u64 - moved;
            stamps.push(meta.host_time.0);
            views.push(Some(View {
                device: c.device,
                host_time: meta.host_time,
                frame: CentroidFrame { tick: Some(n), width: meta.width, height: meta.height, centroids },
            }));
        }
        if stamps.is_empty() {
            return None;
        }
        Some(FrameSet { tick: n, host_time: HostTime(t_ns), views, missing, out_of_sync: unshifted_views })
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn settings() -> FreeRunSettings {
        FreeRunSettings {
            rate_hz: 100.0,
            origin: HostTime(1_000 * MS),
            wait_ns: 5 * MS,
            rate_band_pct: 1.0,
            resample: ResampleParams::default(),
            estimate: None,
        }
    }

    fn frame(x: f64) -> CentroidFrame {
        CentroidFrame { tick: None, width: 640, height: 480, centroids: vec![Centroid { x, y: 100.0, area: 7.0 }] }
    }

    /// Two cameras 4.0 and 7.5 ms after the set clock, watching a point moving 1 px/ms: every set's
    /// point is at the set's time (x = set time in ms since the origin, exact for linear motion), is
    /// emitted once both cameras have a later frame, and carries the area and the tick.
    #[test]
    fn sets_carry_points_at_their_own_time() {
        let mut a = FreeRunAssembler::new(&[DeviceIndex(0), DeviceIndex(1)], settings());
        let mut out = Vec::new();
        for k in 0..30u64 {
            for (d, off_ms) in [(0u16, 4.0), (1u16, 7.5)] {
                let t_ms = k as f64 * 10.0 + off_ms;
                let host = HostTime(1_000 * MS + (t_ms * MS as f64) as i64);
                assert!(a.on_frame(DeviceIndex(d), k, host, &frame(t_ms), &mut out));
            }
        }
        assert!(!a.on_frame(DeviceIndex(9), 0, HostTime(0), &frame(0.0), &mut out), "not a camera");
        assert!(out.len() >= 27, "{}", out.len());
        for (i, s) in out.iter().enumerate() {
            assert_eq!(s.tick, i as u64 + 1, "the first set at or after the first frame");
            assert_eq!(s.missing, 0);
            for v in s.views.iter().flatten() {
                let c = v.frame.centroids[0];
                assert!((c.x - s.tick as f64 * 10.0).abs() < 1e-6, "set {} camera {:?}: {}", s.tick, v.device, c.x);
                assert!((c.area - 7.0).abs() < 1e-6);
                assert_eq!(v.frame.tick, Some(s.tick));
            }
        }
        let st = a.stats();
        assert_eq!(st.points_unshifted, 0);
        assert_eq!(st.rate_warnings, 0);
    }

    /// A camera whose stamps say 103 Hz in a 1 % band at 100 Hz: one warning; the other camera none.
    /// A camera that stops: its sets are emitted after the wait with it missing.
    #[test]
    fn rate_watch_and_a_silent_camera() {
        let mut a = FreeRunAssembler::new(&[DeviceIndex(0), DeviceIndex(1)], settings());
        let mut out = Vec::new();
        for k in 0..200u64 {
            let t0 = 1_000 * MS + 2 * MS + k as i64 * 10 * MS;
            let t1 = 1_000 * MS + 3 * MS + (k as f64 * 10.0 / 1.03 * MS as f64) as i64;
            a.on_frame(DeviceIndex(0), k, HostTime(t0), &frame(1.0), &mut out);
            a.on_frame(DeviceIndex(1), k, HostTime(t1), &frame(1.0), &mut out);
        }
        assert_eq!(a.stats().rate_warnings, 1);
        let rates = a.camera_rates();
        assert!(!rates[0].out_of_band && rates[1].out_of_band);
        assert!((rates[1].measured_hz.unwrap() - 103.0).abs() < 0.01, "{rates:?}");
        // Camera 0 goes silent; camera 1 goes on.
        let before = out.len();
        for k in 200..260u64 {
            let t1 = 1_000 * MS + 3 * MS + (k as f64 * 10.0 / 1.03 * MS as f64) as i64;
            a.on_frame(DeviceIndex(1), k, HostTime(t1), &frame(1.0), &mut out);
            a.on_time(HostTime(t1), &mut out);
        }
        assert!(out.len() > before + 30, "{} -> {}", before, out.len());
        // Once its buffered frames are used up (sets within max-distance-frames of its last frame
        // still take them), camera 0 is missing from every set: checked over the last 30.
        assert!(out.iter().rev().take(30).all(|s| s.missing == 1 && s.views[0].is_none()));
        let ticks: Vec<u64> = out.iter().map(|s| s.tick).collect();
        assert!(ticks.windows(2).all(|w| w[1] == w[0] + 1), "in order, none twice");
    }

    /// `sync = "estimate"` on the simulated walk (8 cameras, stamps late by up to a frame, camera 0
    /// true): nothing is assembled while frames are kept; a run that ends before its 1.5 s window is
    /// full estimates on what it kept (flush), and the kept frames become sets; the offsets in the report are within 0.2 ms of the latencies
    /// (the end-to-end test's tolerance, argued in tests/tests/free_running.rs), and the metrics
    /// carry them per device.
    #[test]
    fn estimate_mode_keeps_estimates_and_replays() {
        let mut cfg = mocap_sim::StageConfig {
            free_running: true,
            camera_stamp_latency_max_s: 1.0 / 120.0,
            ..Default::default()
        };
        cfg.camera_clocks.push(mocap_sim::CameraClockConfig {
            camera: 0,
            offset_s: None,
            drift_ppm: None,
            stamp_latency_s: Some(0.0),
        });
        let stage = mocap_sim::Stage::new(cfg.clone()).unwrap();
        let devices: Vec<DeviceIndex> = (0..8).map(DeviceIndex).collect();
        let mut st = settings();
        st.rate_hz = 120.0;
        st.origin = HostTime(0);
        st.estimate = Some(EstimateSetup {
            config: EstimateConfig { window_s: 1.5, ..EstimateConfig::default() },
            cameras: stage.cameras().to_vec(),
        });
        let mut a = FreeRunAssembler::new(&devices, st);
        let mut frames = Vec::new();
        for c in 0..8usize {
            let clk = stage.camera_clock(c).unwrap();
            let k0 = clk.frame_at_or_before(1.0).unwrap() + 1;
            for k in k0..k0 + 200 {
                let f = stage.render_free(c, k);
                let stamp =
                    clk.frame_time_s(k) + clk.stamp_latency_s + mocap_sim::camera::timestamp_jitter_s(&cfg, c, k);
                let frame = CentroidFrame { tick: None, width: cfg.width, height: cfg.height, centroids: f.centroids };
                frames.push((HostTime((stamp * 1e9).round() as i64), c, k, frame));
            }
        }
        frames.sort_by_key(|f| f.0);
        let mut out = Vec::new();
        for (t, c, k, frame) in frames.iter().take(8 * 150) {
            a.on_frame(devices[*c], *k, *t, frame, &mut out);
        }
        assert!(out.is_empty(), "nothing assembled before the estimate");
        assert!(a.report().estimating);
        a.flush(&mut out);
        let r = a.report();
        assert_eq!((r.estimates, r.estimate_failures), (1, 0), "{r:?}");
        // 150 frames per camera (1.25 s) fill no 1.5 s window: the end of the run estimates on them.
        assert!(out.len() >= 140, "the kept frames became {} sets", out.len());
        for (c, cam) in r.cameras.iter().enumerate() {
            let truth = stage.camera_clock(c).unwrap().stamp_latency_s;
            let got = cam.offset.unwrap().offset_s;
            assert!((got - truth).abs() <= 2e-4, "cam{c}: {got} vs {truth}");
        }
        let mut x = Exposition::new();
        r.write_metrics(&mut x, &|d| format!("cam{}", d.0));
        let text = x.finish();
        assert!(text.contains("mocapd_camera_time_offset_seconds{device=\"cam3\"}"), "{text}");
        assert!(text.contains("mocapd_camera_rate_warnings_total{device=\"cam0\"} 0"), "{text}");
        assert!(text.contains("mocapd_camera_measured_rate_hz{device=\"cam7\"}"), "{text}");
        assert!(text.contains("mocapd_sync_estimates_total 1"), "{text}");
    }
}
