//! [`SimFactory`]: the simulated stage's devices behind mocapd's [`Factory`] trait.
//!
//! - `sim:camera:N` opens a [`SimCameraDriver`]: a genlocked camera delivering the centroids of
//!   [`Stage::render`] at the host time of each genlock tick.
//! - `sim:tracker:0` opens the real [`LibertyDriver`] over a [`SimLibertyTransport`]: the simulator sits
//!   *below* the production protocol code, which therefore runs exactly as with hardware.
//!
//! Device indices: [`SimFactory::open_indexed`] stamps the index the caller gives (the daemon passes the
//! order in which it opens devices). [`Factory::open`] has no index argument, so it derives one from
//! the stage layout, stable across re-opens: camera `i` gets `DeviceIndex(i)`, tracker `j` gets
//! `DeviceIndex(cameras + j)`.

use std::sync::Arc;
use std::time::Duration;

use mocap_drivers::driver::{Camera, DeviceClass};
use mocap_drivers::polhemus::{LibertyConfig, LibertyDriver};
use mocap_drivers::selector::SimKind;
use mocap_drivers::time::{monotonic_now, sleep_until};
use mocap_drivers::{
    Accessibility, CentroidFrame, DeviceIndex, DeviceInfo, DeviceListing, Driver, DriverError, Factory, HostTime,
    Payload, Sample, Selector,
};

use crate::config::FaultKind;
use crate::image::{CameraOutput, ImageRenderer};
use crate::stage::Stage;
use crate::tracker::SimLibertyTransport;

/// Frames a camera driver holds for a slow reader before the oldest are lost (as a V4L2 camera with
/// four buffers).
pub const CAMERA_QUEUE_DEPTH: u64 = 4;

/// The simulated tracker driver: the production Liberty driver over the simulated device.
pub type SimTrackerDriver = LibertyDriver<SimLibertyTransport>;

/// Lists and opens the devices of a [`Stage`].
#[derive(Debug, Clone)]
pub struct SimFactory {
    stage: Arc<Stage>,
    start: HostTime,
}

impl SimFactory {
    /// A factory for `stage`, whose stage time 0 (genlock tick 0) is host time `start`
    /// (CLOCK_MONOTONIC; the daemon passes `monotonic_now()` plus a small lead).
    pub fn new(stage: Arc<Stage>, start: HostTime) -> Self {
        SimFactory { stage, start }
    }

    /// The stage.
    pub fn stage(&self) -> &Arc<Stage> {
        &self.stage
    }

    /// Host time of stage time 0.
    pub fn start(&self) -> HostTime {
        self.start
    }

    /// Host time of genlock tick `tick`: `start + tick * tick_period_ns`.
    pub fn tick_host_time(&self, tick: u64) -> HostTime {
        self.start.plus_ns((tick as i64).saturating_mul(self.stage.tick_period_ns()))
    }

    /// Stage time of host time `t`, s.
    fn stage_time_s(&self, t: HostTime) -> f64 {
        (t.0 - self.start.0) as f64 * 1e-9
    }

    /// Whether device `name` is unplugged (an injected `unplug` fault) now.
    pub fn unplugged_now(&self, name: &str) -> bool {
        let t = self.stage_time_s(monotonic_now());
        self.stage.config().faults.iter().any(|f| f.device == name && f.kind == FaultKind::Unplug && f.active_at(t))
    }

    fn unplugged_error(name: &str) -> DriverError {
        DriverError::Disconnected { device: name.to_string(), detail: "unplugged (simulated fault)".into() }
    }

    fn not_found(selector: &Selector, why: String) -> DriverError {
        DriverError::NotFound { selector: format!("{selector} ({why})") }
    }

    fn cameras(&self) -> u32 {
        self.stage.config().cameras
    }

    /// The index [`Factory::open`] gives a selector (see the [module docs](self)).
    pub fn default_index(&self, selector: &Selector) -> DeviceIndex {
        match selector {
            Selector::Sim { kind: SimKind::Tracker, index } => {
                DeviceIndex(u16::try_from(self.cameras() + index).unwrap_or(u16::MAX))
            }
            Selector::Sim { index, .. } => DeviceIndex(u16::try_from(*index).unwrap_or(u16::MAX)),
            _ => DeviceIndex(0),
        }
    }

    /// Open camera `index` as a concrete driver stamping `device` on its samples.
    pub fn open_camera(&self, index: u32, device: DeviceIndex) -> Result<SimCameraDriver, DriverError> {
        let selector = Selector::Sim { kind: SimKind::Camera, index };
        if index >= self.cameras() {
            let why = format!("the simulated stage has cameras 0..={}", self.cameras() - 1);
            return Err(Self::not_found(&selector, why));
        }
        if self.unplugged_now(&format!("cam{index}")) {
            return Err(Self::unplugged_error(&format!("cam{index}")));
        }
        let cfg = self.stage.config();
        let info = DeviceInfo {
            name: format!("cam{index}"),
            selector,
            class: DeviceClass::Camera,
            nominal_rate_hz: cfg.rate_hz,
            has_device_clock: false,
            detail: format!(
                "simulated {} camera, {}x{} px, f = {} px, centroids on board, seed {}",
                if cfg.free_running { "free-running" } else { "genlocked" },
                cfg.width,
                cfg.height,
                cfg.focal_px,
                cfg.seed
            ),
        };
        let clock = if cfg.free_running { self.stage.camera_clock(index as usize) } else { None };
        let renderer = match (cfg.camera_output, self.stage.cameras().get(index as usize)) {
            (CameraOutput::Images, Some(model)) => Some(ImageRenderer::new(cfg, index as usize, model)),
            _ => None,
        };
        Ok(SimCameraDriver {
            stage: self.stage.clone(),
            start: self.start,
            camera: index as usize,
            device,
            info,
            next_tick: None,
            exposure_us: 1000,
            threshold: 128,
            gain_db: 0.0,
            unplugged: false,
            clock,
            renderer,
        })
    }

    /// Open tracker `index` (only 0 exists) as a concrete driver stamping `device` on its samples.
    pub fn open_tracker(&self, index: u32, device: DeviceIndex) -> Result<SimTrackerDriver, DriverError> {
        let selector = Selector::Sim { kind: SimKind::Tracker, index };
        let cfg = self.stage.config();
        if !cfg.tracker.enabled {
            return Err(Self::not_found(&selector, "the simulated stage's tracker is disabled".into()));
        }
        if index != 0 {
            return Err(Self::not_found(&selector, "the simulated stage has tracker 0 only".into()));
        }
        if self.unplugged_now("tracker0") {
            return Err(Self::unplugged_error("tracker0"));
        }
        let transport = SimLibertyTransport::new(self.stage.clone(), self.start);
        let reboot_wait = transport.reboot_time() + Duration::from_millis(200);
        let info = DeviceInfo {
            name: "tracker0".into(),
            selector,
            class: DeviceClass::PoseTracker,
            nominal_rate_hz: cfg.tracker.rate_hz,
            has_device_clock: true,
            detail: format!(
                "simulated Polhemus Liberty, 1 station on `{}`, binary P&O over an in-process transport",
                cfg.tracker.segment
            ),
        };
        let config = LibertyConfig { device, stations: 1, reboot_wait, ..LibertyConfig::default() };
        Ok(LibertyDriver::new(transport, config, info))
    }

    /// Open `selector`, stamping `device` on every sample.
    pub fn open_indexed(&self, selector: &Selector, device: DeviceIndex) -> Result<Box<dyn Driver>, DriverError> {
        match selector {
            Selector::Sim { kind: SimKind::Camera, index } => Ok(Box::new(self.open_camera(*index, device)?)),
            Selector::Sim { kind: SimKind::Tracker, index } => Ok(Box::new(self.open_tracker(*index, device)?)),
            Selector::Sim { kind: SimKind::Genlock, .. } => Err(Self::not_found(
                selector,
                "the simulated stage has no genlock device: its cameras stamp the genlock tick on each frame".into(),
            )),
            _ => Err(DriverError::NotFound { selector: selector.to_string() }),
        }
    }
}

impl Factory for SimFactory {
    fn name(&self) -> &'static str {
        "sim"
    }

    fn list(&self) -> Vec<DeviceListing> {
        let cfg = self.stage.config();
        let mut out: Vec<DeviceListing> = (0..cfg.cameras)
            .map(|i| DeviceListing {
                selector: Selector::Sim { kind: SimKind::Camera, index: i },
                name: format!("simulated camera cam{i}, {}x{} at {} Hz, genlocked", cfg.width, cfg.height, cfg.rate_hz),
                access: Accessibility::Accessible,
            })
            .collect();
        if cfg.tracker.enabled {
            out.push(DeviceListing {
                selector: Selector::Sim { kind: SimKind::Tracker, index: 0 },
                name: format!("simulated Polhemus Liberty, 1 station at {} Hz", cfg.tracker.rate_hz),
                access: Accessibility::Accessible,
            });
        }
        out
    }

    fn open(&self, selector: &Selector) -> Result<Box<dyn Driver>, DriverError> {
        self.open_indexed(selector, self.default_index(selector))
    }
}

/// A simulated genlocked camera (see the [module docs](self)).
///
/// [`Driver::start`] arms it at the first genlock tick not yet past; each [`Driver::read`] then
/// returns the next tick's frame at that tick's host time (`host_time` = the trigger time, as a kernel
/// buffer stamp would give), skipping dropped frames (the `seq` gap, = tick, shows them). A reader more
/// than [`CAMERA_QUEUE_DEPTH`] frames behind loses the oldest.
#[derive(Debug)]
pub struct SimCameraDriver {
    stage: Arc<Stage>,
    start: HostTime,
    camera: usize,
    device: DeviceIndex,
    info: DeviceInfo,
    /// The next tick to deliver; `None` while stopped.
    next_tick: Option<u64>,
    exposure_us: u32,
    threshold: u8,
    gain_db: f64,
    /// Pulled by an injected fault: every read fails from then on (the daemon opens a new driver).
    unplugged: bool,
    /// Free-running: the camera's own clock (frames are numbered by it, not by the genlock tick).
    clock: Option<crate::camera::CameraClock>,
    /// The image renderer of a camera that sends pixels (`camera-output = "images"`).
    renderer: Option<ImageRenderer>,
}

impl SimCameraDriver {
    /// Which camera of the ring this is.
    pub fn camera_index(&self) -> usize {
        self.camera
    }

    /// The exposure last set, us.
    pub fn exposure_us(&self) -> u32 {
        self.exposure_us
    }

    /// The blob threshold last set.
    pub fn threshold(&self) -> u8 {
        self.threshold
    }

    /// The gain last set, dB.
    pub fn gain_db(&self) -> f64 {
        self.gain_db
    }

    /// Stage time of frame `frame` (the genlock tick, or the free-running camera's own frame), s.
    fn frame_time_s(&self, frame: u64) -> f64 {
        match &self.clock {
            Some(c) => c.frame_time_s(frame),
            None => frame as f64 / self.stage.config().rate_hz,
        }
    }

    /// The injected fault of `kind` active at `tick`, if any.
    fn fault_at(&self, kind: FaultKind, tick: u64) -> bool {
        let t = self.frame_time_s(tick);
        self.stage.config().faults.iter().any(|f| f.device == self.info.name && f.kind == kind && f.active_at(t))
    }

    /// The next tick `read` will try to deliver (`None` while stopped).
    pub fn next_tick(&self) -> Option<u64> {
        self.next_tick
    }

    fn deadline(&self, tick: u64) -> HostTime {
        if let Some(c) = &self.clock {
            return self.start.plus_ns((c.frame_time_s(tick) * 1e9).round() as i64);
        }
        self.start.plus_ns((tick as i64).saturating_mul(self.stage.tick_period_ns()))
    }

    /// The latest tick whose deadline is at or before `now` (`None` before tick 0).
    fn latest_due(&self, now: HostTime) -> Option<u64> {
        let since = now.0 - self.start.0;
        if let Some(c) = &self.clock {
            return c.frame_at_or_before(since as f64 * 1e-9);
        }
        (since >= 0).then(|| (since / self.stage.tick_period_ns()) as u64)
    }
}

impl SimCameraDriver {
    fn unplugged_here(name: &str) -> DriverError {
        SimFactory::unplugged_error(name)
    }

    /// Image mode: render frame `tick` (exposed at its stage time), deliver it at `deadline` (plus the
    /// stamp jitter of a free-running camera); `None` when the frame is dropped or stalled. `now` is
    /// when the read began (for the slow-consumer fault).
    fn image_sample(&mut self, tick: u64, deadline: HostTime, now: HostTime) -> Option<Sample> {
        let cfg = self.stage.config();
        let period_s = 1.0 / cfg.rate_hz;
        let t = self.frame_time_s(tick);
        let stall = self.fault_at(FaultKind::Stall, tick);
        let corrupt = self.fault_at(FaultKind::Corrupt, tick);
        let slow = self.fault_at(FaultKind::SlowConsumer, tick);
        let image = self.renderer.as_mut()?.render_stage_at(&self.stage, tick, t, period_s);
        if image.dropped || stall {
            return None;
        }
        let mut frame = image.into_image_frame(tick);
        frame.tick = self.clock.is_none().then_some(tick);
        if corrupt {
            // A broken link: the frame arrives cut short (the detector counts and drops it).
            frame.data.truncate(frame.data.len() / 2);
        }
        let jitter_s = match self.clock {
            Some(c) => c.stamp_latency_s + crate::camera::timestamp_jitter_s(self.stage.config(), self.camera, tick),
            None => 0.0,
        };
        let stamp = deadline.plus_ns((jitter_s * 1e9).round() as i64);
        sleep_until(deadline.max(stamp));
        if slow {
            sleep_until(now.plus_ns(self.stage.tick_period_ns() * 3 / 2));
        }
        self.next_tick = Some(tick + 1);
        Some(Sample {
            device: self.device,
            seq: tick,
            host_time: stamp,
            device_time: None,
            payload: Payload::Image(frame),
        })
    }
}

/// What a camera with a broken link sends: NaN, infinite and far out-of-image centroids in place of
/// some of the real ones (deterministic in the tick).
fn corrupt_centroids(c: &mut [mocap_drivers::Centroid], width: u32, tick: u64) {
    for (i, p) in c.iter_mut().enumerate() {
        match (i as u64 + tick) % 4 {
            0 => p.x = f64::NAN,
            1 => p.y = f64::INFINITY,
            2 => p.x = -(f64::from(width)) * 10.0,
            _ => {}
        }
    }
}

impl Driver for SimCameraDriver {
    fn info(&self) -> &DeviceInfo {
        &self.info
    }

    fn start(&mut self) -> Result<(), DriverError> {
        let now = monotonic_now();
        let first = match self.latest_due(now) {
            None => 0,
            Some(k) if self.deadline(k) == now => k,
            Some(k) => k + 1,
        };
        self.next_tick = Some(first);
        Ok(())
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        self.next_tick = None;
        Ok(())
    }

    fn read(&mut self, timeout: Duration) -> Result<Sample, DriverError> {
        if self.unplugged {
            return Err(Self::unplugged_here(&self.info.name));
        }
        let Some(mut tick) = self.next_tick else {
            return Err(DriverError::Stopped { device: self.info.name.clone() });
        };
        let now = monotonic_now();
        if let Some(latest) = self.latest_due(now) {
            if latest >= tick + CAMERA_QUEUE_DEPTH {
                tick = latest + 1 - CAMERA_QUEUE_DEPTH;
            }
        }
        let limit = now.plus_ns(i64::try_from(timeout.as_nanos()).unwrap_or(i64::MAX));
        loop {
            let deadline = self.deadline(tick);
            if deadline > limit {
                self.next_tick = Some(tick);
                sleep_until(limit);
                return Err(DriverError::Timeout {
                    device: self.info.name.clone(),
                    timeout_ms: u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX),
                });
            }
            if self.fault_at(FaultKind::Unplug, tick) {
                sleep_until(deadline);
                self.unplugged = true;
                return Err(Self::unplugged_here(&self.info.name));
            }
            // Render ahead of the deadline (the result is a pure function of the tick), then deliver on
            // time.
            if self.renderer.is_some() {
                match self.image_sample(tick, deadline, now) {
                    Some(sample) => return Ok(sample),
                    None => {
                        tick += 1;
                        continue;
                    }
                }
            }
            let mut frame = match self.clock {
                Some(_) => self.stage.render_free(self.camera, tick),
                None => self.stage.render(self.camera, tick),
            };
            if frame.dropped || self.fault_at(FaultKind::Stall, tick) {
                tick += 1;
                continue;
            }
            if self.fault_at(FaultKind::Corrupt, tick) {
                corrupt_centroids(&mut frame.centroids, self.stage.config().width, tick);
            }
            // Free-running: the stamp is the mid-exposure time plus the stamp latency and jitter, and
            // the frame is not delivered before its stamp.
            let stamp = match self.clock {
                Some(c) => {
                    let jitter_s = crate::camera::timestamp_jitter_s(self.stage.config(), self.camera, tick);
                    deadline.plus_ns(((jitter_s + c.stamp_latency_s) * 1e9).round() as i64)
                }
                None => deadline,
            };
            sleep_until(deadline.max(stamp));
            if self.fault_at(FaultKind::SlowConsumer, tick) {
                // Each read costs 1.5 frame periods from its call: the reader falls behind by half a
                // frame per frame until the queue overflows.
                sleep_until(now.plus_ns(self.stage.tick_period_ns() * 3 / 2));
            }
            self.next_tick = Some(tick + 1);
            let cfg = self.stage.config();
            return Ok(Sample {
                device: self.device,
                seq: tick,
                host_time: stamp,
                device_time: None,
                payload: Payload::Centroids(CentroidFrame {
                    tick: self.clock.is_none().then_some(tick),
                    width: cfg.width,
                    height: cfg.height,
                    centroids: frame.centroids,
                }),
            });
        }
    }

    fn as_camera(&mut self) -> Option<&mut dyn Camera> {
        Some(self)
    }
}

impl Camera for SimCameraDriver {
    fn resolution(&self) -> (u32, u32) {
        let cfg = self.stage.config();
        (cfg.width, cfg.height)
    }

    fn set_exposure_us(&mut self, us: u32) -> Result<(), DriverError> {
        if us == 0 {
            return Err(DriverError::Config(format!("{}: exposure must be at least 1 us", self.info.name)));
        }
        self.exposure_us = us;
        Ok(())
    }

    fn set_threshold(&mut self, threshold: u8) -> Result<(), DriverError> {
        self.threshold = threshold;
        Ok(())
    }

    fn set_gain_db(&mut self, db: f64) -> Result<(), DriverError> {
        if !(db.is_finite() && (0.0..=48.0).contains(&db)) {
            return Err(DriverError::Config(format!("{}: gain {db} dB is out of range 0..=48", self.info.name)));
        }
        self.gain_db = db;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use mocap_drivers::ErrorKind;

    use super::*;
    use crate::config::StageConfig;

    fn factory_with(f: impl FnOnce(&mut StageConfig), lead_ns: i64) -> SimFactory {
        let mut cfg = StageConfig::default();
        f(&mut cfg);
        SimFactory::new(Arc::new(Stage::new(cfg).unwrap()), monotonic_now().plus_ns(lead_ns))
    }

    fn sel(s: &str) -> Selector {
        s.parse().unwrap()
    }

    #[test]
    fn lists_every_device_as_accessible() {
        let f = factory_with(|_| {}, 0);
        assert_eq!(f.name(), "sim");
        let list = f.list();
        assert_eq!(list.len(), 9);
        let sels: Vec<String> = list.iter().map(|l| l.selector.to_string()).collect();
        assert_eq!(sels[0], "sim:camera:0");
        assert_eq!(sels[7], "sim:camera:7");
        assert_eq!(sels[8], "sim:tracker:0");
        assert!(list.iter().all(|l| l.access == Accessibility::Accessible));
        let no_tracker = factory_with(|c| c.tracker.enabled = false, 0);
        assert_eq!(no_tracker.list().len(), 8);
        assert_eq!(no_tracker.open(&sel("sim:tracker:0")).err().map(|e| e.kind()), Some(ErrorKind::Disconnected));
    }

    #[test]
    fn open_rejects_foreign_and_out_of_range_selectors() {
        let f = factory_with(|_| {}, 0);
        for s in ["v4l2:/dev/video0", "polhemus:serial:/dev/ttyUSB0", "sim:camera:8", "sim:tracker:1", "sim:genlock:0"]
        {
            match f.open(&sel(s)) {
                Err(e @ DriverError::NotFound { .. }) => {
                    let msg = e.to_string();
                    assert!(msg.contains(s), "{msg}");
                    if s == "sim:camera:8" {
                        assert!(msg.contains("cameras 0..=7"), "{msg}");
                    }
                }
                Err(other) => panic!("{s}: {other}"),
                Ok(_) => panic!("{s} opened"),
            }
        }
        let d = f.open(&sel("sim:camera:3")).unwrap();
        assert_eq!(d.info().name, "cam3");
        assert_eq!(d.info().class, DeviceClass::Camera);
        let t = f.open(&sel("sim:tracker:0")).unwrap();
        assert_eq!(t.info().name, "tracker0");
        assert!(t.info().has_device_clock);
        assert_eq!(f.default_index(&sel("sim:tracker:0")), DeviceIndex(8));
        assert_eq!(f.default_index(&sel("sim:camera:5")), DeviceIndex(5));
    }

    /// 20 reads at 480 Hz: consecutive ticks, host_time exactly the tick's trigger time, payload equal
    /// to `Stage::render`, and all reads but one returning within 2 ms after their deadline. The
    /// lateness is the scheduler's wake-up latency after `sleep_until` (~0.1 ms on an idle machine);
    /// on a loaded 2-core VM one wake-up in a run can exceed 2 ms, so the timing part gets up to 3 runs
    /// (the exactness checks hold in every run).
    #[test]
    fn camera_reads_land_on_their_deadlines() {
        let mut runs = Vec::new();
        for _attempt in 0..3 {
            let f = factory_with(|c| c.rate_hz = 480.0, 30_000_000);
            let mut d = f.open_camera(2, DeviceIndex(4)).unwrap();
            assert!(matches!(d.read(Duration::from_millis(1)), Err(DriverError::Stopped { .. })));
            d.start().unwrap();
            assert_eq!(d.next_tick(), Some(0));
            let mut late = Vec::new();
            for i in 0..20u64 {
                let s = d.read(Duration::from_millis(100)).unwrap();
                let returned = monotonic_now();
                assert_eq!(s.seq, i);
                assert_eq!(s.device, DeviceIndex(4));
                assert_eq!(s.host_time, f.tick_host_time(i));
                assert!(s.device_time.is_none());
                assert!(returned >= s.host_time, "never early");
                late.push(returned.0 - s.host_time.0);
                let Payload::Centroids(frame) = &s.payload else { panic!("not centroids") };
                assert_eq!(frame.tick, Some(i));
                assert_eq!((frame.width, frame.height), (1280, 1024));
                assert_eq!(frame.centroids, f.stage().render(2, i).centroids);
            }
            let cam = d.as_camera().unwrap();
            assert_eq!(cam.resolution(), (1280, 1024));
            cam.set_exposure_us(500).unwrap();
            cam.set_threshold(90).unwrap();
            assert!(cam.set_exposure_us(0).is_err());
            assert_eq!((d.exposure_us(), d.threshold()), (500, 90));
            d.stop().unwrap();
            assert!(matches!(d.read(Duration::from_millis(1)), Err(DriverError::Stopped { .. })));
            let worst = late.iter().copied().max().unwrap_or(0);
            late.sort_unstable();
            println!(
                "camera reads at 480 Hz: median {:.3} ms, worst {:.3} ms after the deadline",
                late[late.len() / 2] as f64 / 1e6,
                worst as f64 / 1e6
            );
            // The second worst: one read of a run may land late when the VM's vCPU is descheduled
            // (a CI run saw 2.1-2.7 ms once in each of three runs).
            let second = late[late.len() - 2];
            runs.push((worst, second));
            if second < 2_000_000 {
                break;
            }
        }
        assert!(runs.iter().any(|w| w.1 < 2_000_000), "(worst, second worst) lateness per run (ns): {runs:?}");
    }

    #[test]
    fn camera_read_times_out_before_the_stage_starts() {
        let f = factory_with(|_| {}, 10_000_000_000);
        let mut d = f.open_camera(0, DeviceIndex(0)).unwrap();
        d.start().unwrap();
        let t0 = monotonic_now();
        let e = d.read(Duration::from_millis(20)).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout);
        assert!(monotonic_now().0 - t0.0 >= 20_000_000);
        assert_eq!(d.next_tick(), Some(0));
    }

    /// Dropped frames are skipped (seq gaps) and match the stage's drop decisions exactly.
    #[test]
    fn dropped_frames_leave_seq_gaps() {
        let f = factory_with(
            |c| {
                c.rate_hz = 480.0;
                c.drop_probability = 0.4;
            },
            5_000_000,
        );
        let mut d = f.open_camera(1, DeviceIndex(1)).unwrap();
        d.start().unwrap();
        let seqs: Vec<u64> = (0..15).map(|_| d.read(Duration::from_millis(200)).unwrap().seq).collect();
        let expected: Vec<u64> = (0..).filter(|k| !f.stage().render(1, *k).dropped).take(15).collect();
        assert_eq!(seqs, expected);
        assert!(seqs.windows(2).any(|w| w[1] > w[0] + 1), "some frames dropped");
    }

    /// A reader that falls behind gets the oldest of the last CAMERA_QUEUE_DEPTH frames, then catches up.
    #[test]
    fn a_late_reader_loses_the_oldest_frames() {
        let f = factory_with(|c| c.rate_hz = 480.0, 0);
        let mut d = f.open_camera(0, DeviceIndex(0)).unwrap();
        d.start().unwrap();
        let first = d.next_tick().unwrap();
        std::thread::sleep(Duration::from_millis(50)); // 24 ticks
        let s = d.read(Duration::from_millis(100)).unwrap();
        let latest = (s.host_time.0 - f.start().0) / f.stage().tick_period_ns();
        assert!(s.seq > first + 10, "{} vs {first}", s.seq);
        let now_tick = ((monotonic_now().0 - f.start().0) / f.stage().tick_period_ns()) as u64;
        assert!(s.seq + CAMERA_QUEUE_DEPTH >= now_tick, "{} {now_tick} {latest}", s.seq);
    }

    /// The daemon's path: open everything with `open_indexed`, start, read one sample from each.
    #[test]
    fn open_indexed_stamps_the_callers_index() {
        let f = factory_with(|_| {}, 20_000_000);
        let mut drivers: Vec<Box<dyn Driver>> = f
            .list()
            .iter()
            .enumerate()
            .map(|(i, l)| f.open_indexed(&l.selector, DeviceIndex(100 + i as u16)).unwrap())
            .collect();
        for (i, d) in drivers.iter_mut().enumerate() {
            d.start().unwrap();
            let s = d.read(Duration::from_millis(500)).unwrap();
            assert_eq!(s.device, DeviceIndex(100 + i as u16));
            d.stop().unwrap();
        }
    }

    /// Free-running: frames numbered by the camera's own clock, no tick, stamped at mid-exposure plus
    /// the jitter (exactly the stage's functions), payload equal to `Stage::render_free`.
    #[test]
    fn free_running_camera_runs_on_its_own_clock() {
        let f = factory_with(
            |c| {
                c.rate_hz = 480.0;
                c.free_running = true;
                c.camera_clock_offset_max_s = 1.0 / 480.0;
            },
            20_000_000,
        );
        let mut d = f.open_camera(3, DeviceIndex(3)).unwrap();
        assert!(d.info().detail.contains("free-running"));
        d.start().unwrap();
        let clock = f.stage().camera_clock(3).unwrap();
        let cfg = f.stage().config().clone();
        let mut last: Option<u64> = None;
        for _ in 0..10 {
            let s = d.read(Duration::from_millis(200)).unwrap();
            let Payload::Centroids(frame) = &s.payload else { panic!("not centroids") };
            assert_eq!(frame.tick, None);
            let jitter_ns = (crate::camera::timestamp_jitter_s(&cfg, 3, s.seq) * 1e9).round() as i64;
            let mid_ns = (clock.frame_time_s(s.seq) * 1e9).round() as i64;
            assert_eq!(s.host_time, f.start().plus_ns(mid_ns + jitter_ns));
            assert_eq!(frame.centroids, f.stage().render_free(3, s.seq).centroids);
            if let Some(l) = last {
                assert_eq!(s.seq, l + 1);
            }
            last = Some(s.seq);
        }
    }

    /// The clocks: offsets in [0, max), drifts in [-max, max], deterministic, independent per camera,
    /// replaced by `camera-clocks`; `frame_at_or_before` inverts `frame_time_s`.
    #[test]
    fn camera_clocks_are_drawn_and_overridden() {
        let mut cfg = StageConfig { free_running: true, ..StageConfig::default() };
        let a = crate::camera::camera_clocks(&cfg);
        assert_eq!(a, crate::camera::camera_clocks(&cfg));
        assert_eq!(a.len(), 8);
        for c in &a {
            assert!((0.0..1.0 / 120.0).contains(&c.offset_s), "{c:?}");
            assert!(c.drift_ppm.abs() <= 100.0, "{c:?}");
            assert!((c.rate_hz() - 120.0 * (1.0 + c.drift_ppm * 1e-6)).abs() < 1e-9);
            for k in [0u64, 1, 1000, 123_456] {
                let t = c.frame_time_s(k);
                assert_eq!(c.frame_at_or_before(t), Some(k));
                assert_eq!(c.frame_at_or_before(t - 1e-7), k.checked_sub(1));
            }
        }
        let spread =
            a.iter().map(|c| c.offset_s).fold(0.0f64, f64::max) - a.iter().map(|c| c.offset_s).fold(1.0f64, f64::min);
        assert!(spread > 0.3 / 120.0, "offsets spread over the frame: {spread}");
        cfg.camera_clocks.push(crate::config::CameraClockConfig {
            camera: 2,
            offset_s: None,
            drift_ppm: Some(30_000.0),
            stamp_latency_s: None,
        });
        cfg.validate().unwrap();
        let b = crate::camera::camera_clocks(&cfg);
        assert_eq!(b[2].offset_s.to_bits(), a[2].offset_s.to_bits(), "the offset is still the draw");
        assert!((b[2].rate_hz() - 123.6).abs() < 1e-9);
        assert_eq!(b[3], a[3]);
        cfg.camera_clocks[0].camera = 8;
        assert!(cfg.validate().unwrap_err().to_string().contains("camera-clocks.camera"));
        let bad = StageConfig { camera_drift_ppm: 5000.0, ..StageConfig::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("camera-drift-ppm"));
    }
}
