//! The Polhemus Liberty / Patriot / Latus driver: the binary P&O protocol of
//! [`crate::protocol::liberty`] over any [`Transport`].
//!
//! Lifecycle:
//!
//! - [`Driver::start`] stops any continuous output (`P`), flushes input, then sends `F1` (binary),
//!   `O*,2,7,8,0` (position, quaternion, timestamp, space), `Q0` (clear the device clock) and `C`
//!   (continuous), in that order.
//! - [`Driver::read`] decodes records into [`Sample`]s with a [`PoseSample`] payload (station 0-based,
//!   metres, quaternion w,x,y,z) and the device clock as [`DeviceTime`].
//! - A watchdog escalates, as VRPN's reset does, when no record arrives for
//!   [`LibertyConfig::watchdog`]: first a carriage return and `C` again; then `^Y` (reboot), a wait of
//!   [`LibertyConfig::reboot_wait`] and the whole init sequence; after [`LibertyConfig::max_resets`]
//!   attempts without a record, [`DriverError::Disconnected`] telling the operator what to check.
//!
//! `read` never blocks past its timeout: the reboot wait is a state the driver passes through over
//! several reads (each returning [`DriverError::Timeout`]), not a sleep.
//!
//! **Records with an error byte** (anything but `b' '`) are counted and dropped, not returned as
//! samples: the pose of a flagged record cannot be trusted, and turning each one into a
//! [`DriverError::Protocol`] would flood the supervisor at the record rate (up to 240 Hz per station)
//! for a condition a reset cannot fix (a sensor unplugged or out of range). They still prove the
//! device alive, so they feed the watchdog. When *only* flagged records have arrived for a whole
//! watchdog period, `read` returns one [`DriverError::Protocol`] naming the station and the code (and
//! again at most once per period while it lasts), so the operator hears about it.

use std::time::Duration;

use crate::driver::{DeviceInfo, Driver, PoseTracker};
use crate::error::DriverError;
use crate::protocol::liberty::{cmd, Parser, ParserStats, PnoRecord, NO_ERROR};
use crate::sample::{DeviceIndex, Payload, PoseSample, Sample};
use crate::time::{monotonic_now, DeviceTime, HostTime};
use crate::transport::Transport;

/// Records decoded but not yet returned (one transport read yields at most ~7).
const QUEUE_LEN: usize = 16;
/// Bytes asked of the transport per read.
const READ_CHUNK: usize = 256;
/// Silence after which bytes held by the parser are judged without waiting for more (a 41-byte
/// record takes 3.6 ms at 115200 baud; records of one frame arrive back to back).
const IDLE_GAP: Duration = Duration::from_millis(5);

/// Settings of a [`LibertyDriver`].
#[derive(Debug, Clone, PartialEq)]
pub struct LibertyConfig {
    /// Index of this device in the acquisition run, stamped on every sample.
    pub device: DeviceIndex,
    /// Number of stations (sensors) attached, reported through [`PoseTracker::stations`]. Records
    /// from higher station numbers are still delivered but counted in
    /// [`LibertyStats::unexpected_station`] (a sign this setting is wrong).
    pub stations: u8,
    /// Longest silence before the reset escalation starts (default 500 ms).
    pub watchdog: Duration,
    /// Time a `^Y` reboot takes before the device listens again: 15 s for hardware (VRPN waits 10 s
    /// for a Liberty, 20 s to cover InterSense units); the simulator sets it short.
    pub reboot_wait: Duration,
    /// Reset attempts (1: restart continuous output; 2 and later: reboot) before giving up with
    /// [`DriverError::Disconnected`]. Default 2.
    pub max_resets: u32,
}

impl Default for LibertyConfig {
    fn default() -> Self {
        LibertyConfig {
            device: DeviceIndex(0),
            stations: 1,
            watchdog: Duration::from_millis(500),
            reboot_wait: Duration::from_secs(15),
            max_resets: 2,
        }
    }
}

/// Counters of a [`LibertyDriver`], for diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LibertyStats {
    /// The wire parser's counters (records, resyncs, discarded bytes, flagged records).
    pub parser: ParserStats,
    /// Samples returned by `read`.
    pub samples: u64,
    /// Records dropped because their error byte was set.
    pub error_records_dropped: u64,
    /// Records from a station number above [`LibertyConfig::stations`] (delivered anyway).
    pub unexpected_station: u64,
    /// Reset attempts made by the watchdog (soft restarts and reboots).
    pub resets: u64,
    /// Decoded records lost because the internal queue was full (should stay 0).
    pub queue_overflow: u64,
    /// Records after an init sequence that the device stamped before its `Q0` (kept on the clock
    /// before the clear; see `TimestampUnwrapper::unwrap_ms_at`).
    pub records_before_clear: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    /// Not started, or stopped.
    Idle,
    /// Continuous output requested; records expected.
    Streaming,
    /// `^Y` sent; the init sequence is due at `until`.
    Rebooting { until: HostTime },
    /// The watchdog gave up; `read` returns Disconnected until `start` again.
    Failed,
}

/// Unwraps the device's u32 millisecond timestamp into a monotonically increasing i64.
///
/// Across a re-initialisation (which clears the device clock with `Q0`) the count continues from
/// the last value plus the host time elapsed, so device time stays monotonic for the driver's life.
#[derive(Debug, Clone, Copy, Default)]
struct TimestampUnwrapper {
    /// Added to every unwrapped value (non-zero after a re-initialisation).
    base_ms: i64,
    /// Last raw timestamp and its unwrapped (base excluded) value.
    last: Option<(u32, i64)>,
    /// Last value returned, base included.
    last_ms: Option<i64>,
    /// A `Q0` sent and not yet seen in the timestamps: when (host), and the gap to continue with.
    pending: Option<(HostTime, i64)>,
}

/// After a `Q0`, a timestamp within this (ms) of the time since the `Q0` is of the cleared clock.
const CLEARED_SLACK_MS: i64 = 100;

/// A device whose timestamps show no clear this long (ms) after the `Q0` did not clear.
const CLEARED_GIVE_UP_MS: i64 = 1000;

impl TimestampUnwrapper {
    const SPAN: i64 = 1 << 32;
    const HALF: i64 = 1 << 31;

    fn unwrap_ms(&mut self, raw: u32) -> i64 {
        let unwrapped = match self.last {
            None => i64::from(raw),
            Some((_, prev)) => {
                let wraps = prev.div_euclid(Self::SPAN);
                let mut candidate = wraps * Self::SPAN + i64::from(raw);
                if candidate < prev - Self::HALF {
                    candidate += Self::SPAN; // forward across the wrap
                } else if candidate > prev + Self::HALF && candidate >= Self::SPAN {
                    candidate -= Self::SPAN; // a late record from before the wrap
                }
                candidate
            }
        };
        // Keep the reference at the newest value so one late record cannot drag it back.
        let newest = self.last.map_or(unwrapped, |(_, prev)| prev.max(unwrapped));
        self.last = Some((raw, newest));
        let ms = self.base_ms.saturating_add(unwrapped);
        let ms = self.last_ms.map_or(ms, |l| l.max(ms));
        self.last_ms = Some(ms);
        ms
    }

    /// Unwrap a record's timestamp read at `host`, applying a pending [`Self::restart_at`] with the
    /// first timestamp of the cleared clock: one no larger than the time since the `Q0` (plus
    /// [`CLEARED_SLACK_MS`] of read latency). Records stamped before the device read the `Q0` (sent
    /// before it read the `P`, still in the tty or the cable after the flush) carry the old clock and
    /// continue it; unwrapped on the new one they would jump device time ahead by the old clock's
    /// reading (a probe test saw 750 ms). A device that never clears stays on its own clock.
    fn unwrap_ms_at(&mut self, raw: u32, host: HostTime) -> (i64, bool) {
        let mut stale = false;
        if let Some((at, gap_ms)) = self.pending {
            let since_ms = (host.0 - at.0) / 1_000_000;
            if i64::from(raw) <= since_ms.max(0) + CLEARED_SLACK_MS {
                self.pending = None;
                self.restart(gap_ms);
            } else {
                stale = true;
                if since_ms > CLEARED_GIVE_UP_MS {
                    self.pending = None; // the device did not clear: its clock goes on
                }
            }
        }
        (self.unwrap_ms(raw), stale)
    }

    /// A `Q0` was sent at `at`: the clock restarts (see [`Self::restart`]) at the first timestamp of
    /// the cleared clock.
    fn restart_at(&mut self, at: HostTime, gap_ms: i64) {
        self.pending = Some((at, gap_ms));
    }

    /// The device clock restarts at 0: continue from the last value plus `gap_ms` (at least 1).
    fn restart(&mut self, gap_ms: i64) {
        if let Some(last) = self.last_ms {
            self.base_ms = last.saturating_add(gap_ms.max(1));
        }
        self.last = None;
    }
}

/// A Polhemus Liberty / Patriot / Latus speaking the binary protocol over `T`.
#[derive(Debug)]
pub struct LibertyDriver<T: Transport> {
    transport: T,
    config: LibertyConfig,
    info: DeviceInfo,
    parser: Parser,
    queue: heapless::Deque<(PnoRecord, HostTime), QUEUE_LEN>,
    phase: Phase,
    seq: u64,
    clock: TimestampUnwrapper,
    /// Host time of the last record decoded, any kind (None before the first).
    last_record: Option<HostTime>,
    /// Host time of the last good record, or of the (re)start.
    last_good: HostTime,
    /// When the watchdog next fires, while streaming.
    watchdog_deadline: HostTime,
    /// Host time of the last transport read that returned bytes.
    last_rx: HostTime,
    /// Consecutive reset attempts without a record in between.
    attempts: u32,
    last_error_report: Option<HostTime>,
    stats: LibertyStats,
}

fn ns(d: Duration) -> i64 {
    i64::try_from(d.as_nanos()).unwrap_or(i64::MAX)
}

impl<T: Transport> LibertyDriver<T> {
    /// A driver over `transport`; nothing is sent until [`Driver::start`].
    pub fn new(transport: T, config: LibertyConfig, info: DeviceInfo) -> Self {
        let now = monotonic_now();
        LibertyDriver {
            transport,
            config,
            info,
            parser: Parser::new(),
            queue: heapless::Deque::new(),
            phase: Phase::Idle,
            seq: 0,
            clock: TimestampUnwrapper::default(),
            last_record: None,
            last_good: now,
            watchdog_deadline: now,
            last_rx: now,
            attempts: 0,
            last_error_report: None,
            stats: LibertyStats::default(),
        }
    }

    /// The settings.
    pub fn config(&self) -> &LibertyConfig {
        &self.config
    }

    /// Counters so far.
    pub fn stats(&self) -> LibertyStats {
        LibertyStats { parser: self.parser.stats(), ..self.stats }
    }

    /// The transport.
    pub fn transport(&self) -> &T {
        &self.transport
    }

    /// The transport, mutably (e.g. to change a serial port setting between runs).
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }

    /// Give back the transport.
    pub fn into_transport(self) -> T {
        self.transport
    }

    fn drop_pending(&mut self) {
        self.parser.reset();
        self.queue.clear();
    }

    /// Stop continuous output, flush, then `F1`, `O*,2,7,8,0`, `Q0`, `C`.
    fn init_sequence(&mut self) -> Result<(), DriverError> {
        self.transport.write(cmd::STOP_CONTINUOUS)?;
        self.transport.flush_input()?;
        self.drop_pending();
        self.transport.write(cmd::BINARY)?;
        self.transport.write(cmd::OUTPUT_LIST_PNO)?;
        self.transport.write(cmd::CLEAR_TIMESTAMP)?;
        let now = monotonic_now();
        let gap_ms = self.last_record.map_or(0, |t| (now.0 - t.0) / 1_000_000);
        self.clock.restart_at(now, gap_ms);
        self.transport.write(cmd::CONTINUOUS)?;
        let now = monotonic_now();
        self.phase = Phase::Streaming;
        self.last_good = now;
        self.watchdog_deadline = now.plus_ns(ns(self.config.watchdog));
        Ok(())
    }

    fn disconnected(&self) -> DriverError {
        DriverError::Disconnected {
            device: self.info.name.clone(),
            detail: format!(
                "no P&O record for {} ms after {} reset attempt(s) (restart of continuous output, then ^Y reboot); \
                 check the cable, that the tracker is powered on and its source and sensors are plugged in, and \
                 that the serial port runs at 115200 baud",
                self.config.watchdog.as_millis(),
                self.config.max_resets
            ),
        }
    }

    /// The watchdog fired at `now`: take the next reset step.
    fn escalate(&mut self, now: HostTime) -> Result<(), DriverError> {
        self.attempts += 1;
        if self.attempts > self.config.max_resets {
            self.phase = Phase::Failed;
            self.drop_pending();
            return Err(self.disconnected());
        }
        self.stats.resets += 1;
        if self.attempts == 1 {
            // Soft: finish any half-received command line, ask for continuous output again.
            self.transport.write(cmd::CR)?;
            self.transport.write(cmd::CONTINUOUS)?;
            self.watchdog_deadline = now.plus_ns(ns(self.config.watchdog));
        } else {
            self.transport.write(cmd::REBOOT)?;
            self.drop_pending();
            self.phase = Phase::Rebooting { until: now.plus_ns(ns(self.config.reboot_wait)) };
        }
        Ok(())
    }

    /// Turn one decoded record into a sample, or drop it (error byte), or report persistent errors.
    fn accept(&mut self, rec: PnoRecord, host: HostTime) -> Result<Option<Sample>, DriverError> {
        let watchdog = ns(self.config.watchdog);
        self.last_record = Some(host);
        self.attempts = 0;
        self.watchdog_deadline = host.plus_ns(watchdog);
        let seq = self.seq;
        self.seq += 1;
        let (device_ms, stale) = self.clock.unwrap_ms_at(rec.timestamp_ms, host);
        self.stats.records_before_clear += u64::from(stale);
        if rec.error != NO_ERROR {
            self.stats.error_records_dropped += 1;
            let silent_for = host.0 - self.last_good.0;
            let due = self.last_error_report.is_none_or(|t| host.0 - t.0 >= watchdog);
            if silent_for >= watchdog && due {
                self.last_error_report = Some(host);
                let shown = if rec.error.is_ascii_graphic() { rec.error as char } else { '?' };
                return Err(DriverError::Protocol {
                    device: self.info.name.clone(),
                    detail: format!(
                        "station {} flags error code 0x{:02x} ('{shown}') and no good record arrived for {} ms \
                         (flagged records are dropped); check that the sensor is plugged in and within range of \
                         the source",
                        rec.station,
                        rec.error,
                        silent_for / 1_000_000
                    ),
                });
            }
            return Ok(None);
        }
        self.last_good = host;
        if self.config.stations > 0 && rec.station > self.config.stations {
            self.stats.unexpected_station += 1;
        }
        self.stats.samples += 1;
        Ok(Some(Sample {
            device: self.config.device,
            seq,
            host_time: host,
            device_time: Some(DeviceTime(device_ms.saturating_mul(1_000_000))),
            payload: Payload::Pose(PoseSample {
                station: rec.station.saturating_sub(1),
                position_m: rec.position_m(),
                orientation_wxyz: rec.quat_wxyz_f64(),
                quality: 1.0,
            }),
        }))
    }
}

impl<T: Transport> Driver for LibertyDriver<T> {
    fn info(&self) -> &DeviceInfo {
        &self.info
    }

    fn start(&mut self) -> Result<(), DriverError> {
        self.attempts = 0;
        self.last_error_report = None;
        self.init_sequence()
    }

    fn stop(&mut self) -> Result<(), DriverError> {
        match self.phase {
            Phase::Idle => Ok(()),
            Phase::Failed => {
                self.phase = Phase::Idle;
                Ok(())
            }
            Phase::Streaming | Phase::Rebooting { .. } => {
                self.phase = Phase::Idle;
                self.drop_pending();
                self.transport.write(cmd::STOP_CONTINUOUS)?;
                self.transport.flush_input()
            }
        }
    }

    fn read(&mut self, timeout: Duration) -> Result<Sample, DriverError> {
        match self.phase {
            Phase::Idle => return Err(DriverError::Stopped { device: self.info.name.clone() }),
            Phase::Failed => return Err(self.disconnected()),
            Phase::Streaming | Phase::Rebooting { .. } => {}
        }
        let deadline = monotonic_now().plus_ns(ns(timeout));
        let mut buf = [0u8; READ_CHUNK];
        let mut polled = false; // a zero timeout still gets one look at the transport
        loop {
            while let Some((rec, host)) = self.queue.pop_front() {
                if let Some(sample) = self.accept(rec, host)? {
                    return Ok(sample);
                }
            }
            let now = monotonic_now();
            let wake = match self.phase {
                Phase::Rebooting { until } if now >= until => {
                    self.init_sequence()?;
                    continue;
                }
                Phase::Rebooting { until } => until,
                Phase::Streaming if now >= self.watchdog_deadline => {
                    self.escalate(now)?;
                    continue;
                }
                Phase::Streaming => self.watchdog_deadline,
                Phase::Idle | Phase::Failed => return Err(self.disconnected()),
            };
            if now >= deadline && polled {
                return Err(DriverError::Timeout {
                    device: self.info.name.clone(),
                    timeout_ms: u64::try_from(timeout.as_millis()).unwrap_or(u64::MAX),
                });
            }
            let mut wait = deadline.min(wake).0 - now.0;
            let holding = self.parser.buffered() > 0;
            if holding {
                wait = wait.min(ns(IDLE_GAP));
            }
            let n = self.transport.read(&mut buf, Duration::from_nanos(wait.max(0) as u64))?;
            polled = true;
            let host = if n > 0 { monotonic_now() } else { self.last_rx };
            if matches!(self.phase, Phase::Rebooting { .. }) {
                continue; // boot chatter; the init sequence flushes and starts clean
            }
            self.last_rx = host;
            let queue = &mut self.queue;
            let overflow = &mut self.stats.queue_overflow;
            let mut enqueue = |rec| {
                if queue.push_back((rec, host)).is_err() {
                    *overflow += 1;
                }
            };
            if n == 0 {
                if holding {
                    // The line went quiet: release a record the parser held back (see `Parser`),
                    // stamped with the time its last byte arrived.
                    self.parser.flush_idle(&mut enqueue);
                }
                continue;
            }
            self.parser.push(&buf[..n.min(READ_CHUNK)], &mut enqueue);
        }
    }

    fn as_pose_tracker(&mut self) -> Option<&mut dyn PoseTracker> {
        Some(self)
    }
}

impl<T: Transport> PoseTracker for LibertyDriver<T> {
    fn stations(&self) -> u8 {
        self.config.stations
    }
}

#[cfg(test)]
#[allow(clippy::float_cmp)]
mod tests {
    use std::time::Instant;

    use super::*;
    use crate::driver::DeviceClass;
    use crate::error::ErrorKind;
    use crate::protocol::liberty::PREAMBLE_LIBERTY;
    use crate::selector::{Selector, SimKind};
    use crate::transport::testing::{ScriptEvent, ScriptHandle, ScriptedTransport};

    fn info() -> DeviceInfo {
        DeviceInfo {
            name: "liberty0".to_string(),
            selector: Selector::Sim { kind: SimKind::Tracker, index: 0 },
            class: DeviceClass::PoseTracker,
            nominal_rate_hz: 240.0,
            has_device_clock: true,
            detail: "test".to_string(),
        }
    }

    fn driver(config: LibertyConfig) -> (LibertyDriver<ScriptedTransport>, ScriptHandle) {
        let (t, h) = ScriptedTransport::new();
        (LibertyDriver::new(t, config, info()), h)
    }

    fn calm() -> LibertyConfig {
        LibertyConfig {
            device: DeviceIndex(3),
            stations: 4,
            watchdog: Duration::from_secs(30),
            reboot_wait: Duration::from_millis(10),
            max_resets: 2,
        }
    }

    fn rec(station: u8, ts: u32) -> PnoRecord {
        PnoRecord {
            preamble: PREAMBLE_LIBERTY,
            station,
            command: b'C',
            error: b' ',
            position_in: [10.0, -20.0, 5.0],
            quat_wxyz: [0.5, -0.5, 0.5, -0.5],
            timestamp_ms: ts,
            extra: None,
        }
    }

    fn w(b: &[u8]) -> ScriptEvent {
        ScriptEvent::Write(b.to_vec())
    }

    fn init_events() -> Vec<ScriptEvent> {
        vec![w(b"P"), ScriptEvent::FlushInput, w(b"F1\r"), w(b"O*,2,7,8,0\r"), w(b"Q0\r"), w(b"C\r")]
    }

    fn pose(s: &Sample) -> PoseSample {
        match &s.payload {
            Payload::Pose(p) => *p,
            other => panic!("not a pose: {other:?}"),
        }
    }

    #[test]
    fn start_writes_the_init_sequence_in_order() {
        let (mut d, h) = driver(calm());
        assert!(h.events().is_empty(), "nothing is sent before start");
        d.start().unwrap();
        assert_eq!(h.events(), init_events());
        assert_eq!(d.info().name, "liberty0");
        assert_eq!(d.as_pose_tracker().map(|p| p.stations()), Some(4));
    }

    #[test]
    fn read_before_start_is_stopped_and_stop_is_idempotent() {
        let (mut d, h) = driver(calm());
        assert!(matches!(d.read(Duration::ZERO), Err(DriverError::Stopped { .. })));
        d.stop().unwrap();
        assert!(h.events().is_empty());
        d.start().unwrap();
        h.take_events();
        d.stop().unwrap();
        d.stop().unwrap();
        assert_eq!(h.events(), vec![w(b"P"), ScriptEvent::FlushInput]);
        assert!(matches!(d.read(Duration::ZERO), Err(DriverError::Stopped { .. })));
    }

    #[test]
    fn records_split_over_reads_become_samples() {
        let (mut d, h) = driver(calm());
        d.start().unwrap();
        let a = rec(1, 100).to_bytes();
        let b = rec(3, 104).to_bytes();
        let mut c = rec(4, 108);
        c.extra = Some(1); // a 45-byte record (buttons)
        let c = c.to_bytes();
        // Chunks cut mid-header, mid-payload, and across records, with garbage between b and c.
        h.push_read(&a[..5]);
        h.push_read(&a[5..30]);
        let mut chunk = a[30..].to_vec();
        chunk.extend_from_slice(&b[..10]);
        h.push_read(&chunk);
        let mut chunk = b[10..].to_vec();
        chunk.extend_from_slice(b"\x01\x02junk");
        chunk.extend_from_slice(&c[..1]);
        h.push_read(&chunk);
        h.push_read(&c[1..]);

        let before = monotonic_now();
        let s1 = d.read(Duration::from_secs(5)).unwrap();
        let s2 = d.read(Duration::from_secs(5)).unwrap();
        let s3 = d.read(Duration::from_secs(5)).unwrap();
        let after = monotonic_now();

        for (s, station, seq, ts) in [(&s1, 0u8, 0u64, 100i64), (&s2, 2, 1, 104), (&s3, 3, 2, 108)] {
            assert_eq!(s.device, DeviceIndex(3));
            assert_eq!(s.seq, seq);
            assert!(s.host_time >= before && s.host_time <= after);
            assert_eq!(s.device_time, Some(DeviceTime(ts * 1_000_000)));
            let p = pose(s);
            assert_eq!(p.station, station);
            let want = [0.254, -0.508, 0.127];
            for (got, want) in p.position_m.iter().zip(want) {
                assert!((got - want).abs() < 1e-9, "{:?}", p.position_m);
            }
            assert_eq!(p.orientation_wxyz, [0.5, -0.5, 0.5, -0.5]);
            assert_eq!(p.quality, 1.0);
        }
        let st = d.stats();
        assert_eq!(st.samples, 3);
        assert_eq!(st.parser.records, 3);
        assert_eq!(st.parser.resyncs, 1);
        assert_eq!(st.parser.bytes_discarded, 6);
        assert!(matches!(d.read(Duration::from_millis(5)), Err(DriverError::Timeout { .. })));
    }

    #[test]
    fn several_records_in_one_read_are_queued() {
        let (mut d, h) = driver(calm());
        d.start().unwrap();
        let mut chunk = Vec::new();
        for st in 1..=4 {
            chunk.extend_from_slice(&rec(st, 7).to_bytes());
        }
        h.push_read(&chunk);
        let stations: Vec<u8> = (0..4).map(|_| pose(&d.read(Duration::from_secs(5)).unwrap()).station).collect();
        assert_eq!(stations, vec![0, 1, 2, 3]);
    }

    #[test]
    fn silent_device_escalates_then_disconnects() {
        let config = LibertyConfig {
            watchdog: Duration::from_millis(40),
            reboot_wait: Duration::from_millis(30),
            max_resets: 2,
            ..calm()
        };
        let (mut d, h) = driver(config);
        let t0 = Instant::now();
        d.start().unwrap();
        let err = loop {
            match d.read(Duration::from_millis(15)) {
                Err(DriverError::Timeout { .. }) => {}
                Err(e) => break e,
                Ok(s) => panic!("unexpected sample {s:?}"),
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "watchdog never gave up");
        };
        // start; watchdog; soft restart; watchdog; reboot; reboot wait; init; watchdog; give up.
        assert!(t0.elapsed() >= Duration::from_millis(3 * 40 + 30));
        assert_eq!(err.kind(), ErrorKind::Disconnected);
        let msg = err.to_string();
        assert!(msg.contains("liberty0") && msg.contains("cable") && msg.contains("115200"), "{msg}");
        let mut want = init_events();
        want.extend([w(b"\r"), w(b"C\r"), w(&[0x19])]);
        want.extend(init_events());
        assert_eq!(h.events(), want);
        assert_eq!(d.stats().resets, 2);
        // It stays failed until started again.
        assert_eq!(d.read(Duration::ZERO).unwrap_err().kind(), ErrorKind::Disconnected);
        d.start().unwrap();
        h.push_read(&rec(1, 1).to_bytes());
        assert!(d.read(Duration::from_secs(5)).is_ok());
    }

    #[test]
    fn a_record_after_the_soft_restart_cancels_the_escalation() {
        let config = LibertyConfig { watchdog: Duration::from_millis(30), max_resets: 2, ..calm() };
        let (mut d, h) = driver(config);
        d.start().unwrap();
        h.take_events();
        let t0 = Instant::now();
        // Wait for the soft restart.
        while h.events().is_empty() {
            assert!(matches!(d.read(Duration::from_millis(10)), Err(DriverError::Timeout { .. })));
            assert!(t0.elapsed() < Duration::from_secs(10));
        }
        assert_eq!(h.take_events(), vec![w(b"\r"), w(b"C\r")]);
        h.push_read(&rec(2, 50).to_bytes());
        assert_eq!(pose(&d.read(Duration::from_secs(5)).unwrap()).station, 1);
        // The counter was reset: the next silence starts again with a soft restart, not a reboot.
        while h.events().is_empty() {
            assert!(matches!(d.read(Duration::from_millis(10)), Err(DriverError::Timeout { .. })));
            assert!(t0.elapsed() < Duration::from_secs(10));
        }
        assert_eq!(h.take_events(), vec![w(b"\r"), w(b"C\r")]);
    }

    #[test]
    fn timestamp_unwraps_across_u32_wrap() {
        let (mut d, h) = driver(calm());
        d.start().unwrap();
        for ts in [0xFFFF_FF00u32, 0xFFFF_FFFF, 0x0000_0005, 0x0000_0100] {
            h.push_read(&rec(1, ts).to_bytes());
        }
        let times: Vec<i64> =
            (0..4).map(|_| d.read(Duration::from_secs(5)).unwrap().device_time.unwrap().0 / 1_000_000).collect();
        assert_eq!(times, vec![0xFFFF_FF00, 0xFFFF_FFFF, (1i64 << 32) + 5, (1i64 << 32) + 0x100]);
    }

    /// After a `Q0`, records the device stamped before it (in flight past the flush) continue the
    /// old clock; the first stamped by the cleared clock restarts it. (The probe test over a pty saw
    /// device time jump 750 ms when the in-flight ones were taken for the new clock.) A device that
    /// never clears keeps its clock.
    #[test]
    fn records_stamped_before_the_clear_keep_the_old_clock() {
        let ms = |v: i64| HostTime(v * 1_000_000);
        let mut u = TimestampUnwrapper::default();
        assert_eq!(u.unwrap_ms_at(750, ms(10_000)), (750, false));
        u.restart_at(ms(10_002), 2);
        assert_eq!(u.unwrap_ms_at(754, ms(10_003)), (754, true));
        assert_eq!(u.unwrap_ms_at(758, ms(10_004)), (758, true));
        // The cleared clock: 0 at the Q0; time continues from 758 plus the 2 ms gap.
        assert_eq!(u.unwrap_ms_at(3, ms(10_006)), (763, false));
        assert_eq!(u.unwrap_ms_at(7, ms(10_010)), (767, false));

        let mut u = TimestampUnwrapper::default();
        assert_eq!(u.unwrap_ms_at(5_000, ms(1)), (5_000, false));
        u.restart_at(ms(2), 1);
        for k in 1..=300u32 {
            let (t, _) = u.unwrap_ms_at(5_000 + 4 * k, ms(2 + 4 * i64::from(k)));
            assert_eq!(t, 5_000 + 4 * i64::from(k), "a device that does not clear keeps its clock");
        }
        assert!(u.pending.is_none());
    }

    #[test]
    fn unwrapper_handles_late_records_and_restarts() {
        let mut u = TimestampUnwrapper::default();
        assert_eq!(u.unwrap_ms(10), 10);
        assert_eq!(u.unwrap_ms(10), 10); // several stations share a frame time
        assert_eq!(u.unwrap_ms(4_000_000_000), 4_000_000_000);
        assert_eq!(u.unwrap_ms(3), (1 << 32) + 3);
        // A late record from before the wrap does not move time backwards.
        assert_eq!(u.unwrap_ms(4_294_967_000), (1 << 32) + 3);
        assert_eq!(u.unwrap_ms(20), (1 << 32) + 20);
        // Q0 restarts the device clock at 0: time continues from the last value plus the gap.
        u.restart(100);
        assert_eq!(u.unwrap_ms(0), (1 << 32) + 120);
        assert_eq!(u.unwrap_ms(5), (1 << 32) + 125);
    }

    #[test]
    fn flagged_records_are_dropped_then_reported() {
        let config = LibertyConfig { watchdog: Duration::from_millis(30), ..calm() };
        let (mut d, h) = driver(config);
        d.start().unwrap();
        let mut bad = rec(2, 10);
        bad.error = b'S';
        // A flagged record between good ones is dropped silently (and leaves a gap in seq).
        h.push_read(&rec(1, 9).to_bytes());
        h.push_read(&bad.to_bytes());
        h.push_read(&rec(1, 11).to_bytes());
        assert_eq!(d.read(Duration::from_secs(5)).unwrap().seq, 0);
        assert_eq!(d.read(Duration::from_secs(5)).unwrap().seq, 2);
        assert_eq!(d.stats().error_records_dropped, 1);
        assert_eq!(d.stats().parser.error_records, 1);
        // Only flagged records for longer than the watchdog: one Protocol error naming station and code.
        let t0 = Instant::now();
        let err = loop {
            h.push_read(&bad.to_bytes());
            match d.read(Duration::from_millis(5)) {
                Err(DriverError::Timeout { .. }) => {}
                Err(e) => break e,
                Ok(s) => panic!("flagged record returned as {s:?}"),
            }
            std::thread::sleep(Duration::from_millis(2));
            assert!(t0.elapsed() < Duration::from_secs(10));
        };
        assert_eq!(err.kind(), ErrorKind::Protocol);
        let msg = err.to_string();
        assert!(msg.contains("station 2") && msg.contains("0x53"), "{msg}");
        // The watchdog never fired: flagged records prove the device alive.
        assert_eq!(d.stats().resets, 0);
        assert_eq!(h.writes().len(), 5);
    }

    #[test]
    fn a_record_held_by_the_parser_is_released_when_the_line_goes_quiet() {
        let (mut d, h) = driver(calm());
        d.start().unwrap();
        // Timestamp bytes 00 00 4C 59 put "LY" just before the trailer: the parser holds the record
        // until it can tell that no frame starts there.
        let r = rec(1, 0x594C_0000);
        assert_eq!(&r.to_bytes()[36..41], &[0x00, 0x00, 0x4C, 0x59, 0x20]);
        h.push_read(&r.to_bytes());
        let t0 = Instant::now();
        let s = d.read(Duration::from_secs(5)).unwrap();
        assert!(t0.elapsed() < Duration::from_secs(1));
        assert_eq!(s.device_time, Some(DeviceTime(0x594C_0000 * 1_000_000)));
    }

    #[test]
    fn zero_timeout_still_reads_what_is_there() {
        let (mut d, h) = driver(calm());
        d.start().unwrap();
        assert!(matches!(d.read(Duration::ZERO), Err(DriverError::Timeout { timeout_ms: 0, .. })));
        h.push_read(&rec(2, 3).to_bytes());
        assert_eq!(pose(&d.read(Duration::ZERO).unwrap()).station, 1);
    }

    #[test]
    fn unexpected_station_is_delivered_and_counted() {
        let (mut d, h) = driver(LibertyConfig { stations: 1, ..calm() });
        d.start().unwrap();
        h.push_read(&rec(5, 1).to_bytes());
        assert_eq!(pose(&d.read(Duration::from_secs(5)).unwrap()).station, 4);
        assert_eq!(d.stats().unexpected_station, 1);
    }

    #[test]
    fn transport_disconnect_is_passed_through() {
        let (mut d, h) = driver(calm());
        d.start().unwrap();
        h.push_disconnect("USB device gone");
        assert_eq!(d.read(Duration::from_secs(5)).unwrap_err().kind(), ErrorKind::Disconnected);
    }

    #[test]
    fn boot_chatter_during_reboot_is_ignored() {
        let config = LibertyConfig {
            watchdog: Duration::from_millis(20),
            reboot_wait: Duration::from_millis(40),
            max_resets: 3,
            ..calm()
        };
        let (mut d, h) = driver(config);
        d.start().unwrap();
        let t0 = Instant::now();
        while !h.writes().contains(&vec![0x19]) {
            let _ = d.read(Duration::from_millis(5));
            assert!(t0.elapsed() < Duration::from_secs(10));
        }
        // A record arriving while rebooting is boot noise as far as the driver is concerned.
        h.push_read(&rec(1, 1).to_bytes());
        assert!(matches!(d.read(Duration::from_millis(5)), Err(DriverError::Timeout { .. })));
        assert_eq!(d.stats().samples, 0);
        // After the wait the init sequence runs and records flow again.
        while h.writes().iter().filter(|b| b.as_slice() == b"F1\r").count() < 2 {
            let _ = d.read(Duration::from_millis(5));
            assert!(t0.elapsed() < Duration::from_secs(10));
        }
        h.push_read(&rec(1, 2).to_bytes());
        let s = d.read(Duration::from_secs(5)).unwrap();
        assert_eq!(pose(&s).station, 0);
    }
}
