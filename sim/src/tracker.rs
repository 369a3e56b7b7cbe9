//! The simulated electromagnetic tracker: a Polhemus Liberty with one sensor worn on a body segment,
//! playing the device end of the wire so the *real* [`mocap_drivers::polhemus::LibertyDriver`] runs on
//! top of it.
//!
//! # Source frame
//!
//! The transmitter (source) stands on the floor at [`SOURCE_POSITION_M`] = (1.5, -1.5, 0) m, turned
//! [`SOURCE_YAW_RAD`] = 90 degrees about world +z: `world_from_source = translation(1.5, -1.5, 0) *
//! rot_z(90 deg)`, so source +x is world +y, source +y is world -x, source +z is world +z. (A real
//! Liberty's frame depends on how its source is mounted and on the hemisphere setting; the daemon must
//! use [`crate::Stage::source_from_world`], never assume one.)
//!
//! # Sensor
//!
//! The sensor sits at the origin of the configured segment's frame with the segment's orientation
//! (see [`crate::performer`]): it reports `source_from_sensor`, position in inches (centimetres after
//! `U1`) with Gaussian noise, quaternion in **w, x, y, z** order with w >= 0, and the device clock in
//! ms.
//!
//! # Clock
//!
//! Device time = stage time * (1 + drift_ppm * 1e-6) + clock_offset_s. Record `k` is sampled at device
//! time `clock_offset_s + k / rate_hz` (evenly spaced on the *device* clock, as a real tracker's
//! sampling is), i.e. at stage time `k / (rate_hz (1 + drift))`, and is handed to the reader no earlier
//! than `start + that` on CLOCK_MONOTONIC. A real tracker is free-running, so the device streams as soon
//! as continuous output is on, before the stage's time 0 too: those records have negative indices
//! ([`crate::Stage::tracker_truth_signed`]). The record's timestamp is `floor(device ms) - origin`, where
//! the origin is 0 at power-up and the device clock at the last `Q0` (timestamp clear) or reboot.
//!
//! # Commands understood
//!
//! `F1<CR>` binary / `F0<CR>` ASCII output; `O*,2,7,8,0<CR>` (also `O1,..`), `O*,2,7,8,10,0<CR>`
//! (+ stylus word, always 0), `O*,2,7,8,9,0<CR>` (+ frame count); `C<CR>` continuous output; `P` (no
//! CR): stops continuous output, or when not continuous, outputs one record at once (the next sample,
//! up to one record period before it is due, so a `P` and a flush leave nothing behind); `Q0<CR>`
//! clears the timestamp; `U0<CR>` / `U1<CR>` inches / centimetres; `^V<CR>` WhoAmI (an ASCII text);
//! `^Y` reboot: for [`SimLibertyTransport::reboot_time`] (default 300 ms) the device ignores input and
//! sends nothing, then it prints a boot banner and comes up as at power-up (ASCII, not continuous,
//! inches, timestamp 0). Anything else is counted in [`SimLibertyStats::unknown_commands`] and ignored.
//! Power-up state: ASCII, not continuous, inches, output list `2,7,8,0`.
//!
//! # Delivery
//!
//! Output bytes wait in a device-side queue and leave it in chunks of deterministic irregular sizes
//! (1 to 64 bytes, from a splitmix64 sequence seeded by the stage seed), so the driver's parser sees
//! records split across reads (and, when the reader lags, several records in one read). When the reader falls more than
//! [`BACKLOG_RECORDS`] records behind, the oldest are lost (a device's output buffer is finite); they are
//! counted in [`SimLibertyStats::records_lost`].

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use mocap_drivers::protocol::liberty::{PnoRecord, PREAMBLE_LIBERTY};
use mocap_drivers::time::{monotonic_now, sleep_until};
use mocap_drivers::transport::Transport;
use mocap_drivers::{DriverError, HostTime};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use crate::camera::splitmix64;
use crate::stage::Stage;

/// Where the source stands, world, m.
pub const SOURCE_POSITION_M: [f64; 3] = [1.5, -1.5, 0.0];
/// The source's rotation about world +z, rad.
pub const SOURCE_YAW_RAD: f64 = std::f64::consts::FRAC_PI_2;
/// Records the device-side queue holds before the oldest are lost.
pub const BACKLOG_RECORDS: u64 = 64;
/// Metres per inch.
const M_PER_IN: f64 = 0.0254;

/// The source's pose in the world.
pub fn world_from_source() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(SOURCE_POSITION_M[0], SOURCE_POSITION_M[1], SOURCE_POSITION_M[2]),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), SOURCE_YAW_RAD),
    )
}

/// Output list items after the position, quaternion and timestamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Extra {
    None,
    Buttons,
    FrameCount,
}

/// Counters of a [`SimLibertyTransport`], for tests and diagnostics.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimLibertyStats {
    /// Command lines (and single-character commands) executed.
    pub commands: u64,
    /// Commands not understood (ignored).
    pub unknown_commands: u64,
    /// P&O records produced (continuous and polled).
    pub records_sent: u64,
    /// Records never produced because the reader fell more than [`BACKLOG_RECORDS`] behind.
    pub records_lost: u64,
    /// Reboots (`^Y`).
    pub reboots: u64,
    /// Timestamp clears (`Q0`).
    pub timestamp_clears: u64,
    /// Bytes discarded by `flush_input`.
    pub bytes_flushed: u64,
    /// Index of the first and of the last record produced ([`crate::TrackerTruth::record`]).
    pub first_record: Option<i64>,
    /// See `first_record`.
    pub last_record: Option<i64>,
}

/// The device end of a simulated Polhemus Liberty, as a [`Transport`] (see the [module docs](self)).
#[derive(Debug)]
pub struct SimLibertyTransport {
    stage: Arc<Stage>,
    start: HostTime,
    reboot_time: Duration,
    // Device state.
    binary: bool,
    continuous: bool,
    centimetres: bool,
    extra: Extra,
    ts_origin_ms: i64,
    rebooting_until: Option<HostTime>,
    // Wire state.
    line: Vec<u8>,
    out: VecDeque<u8>,
    next_record: i64,
    chunk_state: u64,
    stats: SimLibertyStats,
    /// Pulled by an injected fault.
    unplugged: bool,
}

impl SimLibertyTransport {
    /// The device of `stage`, whose stage time 0 is host time `start`, in its power-up state.
    pub fn new(stage: Arc<Stage>, start: HostTime) -> Self {
        let chunk_state = splitmix64(stage.config().seed ^ 0x4c49_4245_5254_5900);
        SimLibertyTransport {
            stage,
            start,
            reboot_time: Duration::from_millis(300),
            binary: false,
            continuous: false,
            centimetres: false,
            extra: Extra::None,
            ts_origin_ms: 0,
            rebooting_until: None,
            line: Vec::new(),
            out: VecDeque::new(),
            next_record: 0,
            chunk_state,
            stats: SimLibertyStats::default(),
            unplugged: false,
        }
    }

    /// Set how long a `^Y` reboot keeps the device silent (default 300 ms).
    pub fn with_reboot_time(mut self, reboot_time: Duration) -> Self {
        self.reboot_time = reboot_time;
        self
    }

    /// How long a `^Y` reboot keeps the device silent.
    pub fn reboot_time(&self) -> Duration {
        self.reboot_time
    }

    /// Counters so far.
    pub fn stats(&self) -> SimLibertyStats {
        self.stats
    }

    /// Whether the device is streaming continuously.
    pub fn is_continuous(&self) -> bool {
        self.continuous
    }

    /// Whether the device is in binary output mode.
    pub fn is_binary(&self) -> bool {
        self.binary
    }

    /// Stage time of host time `now`, s.
    fn stage_time(&self, now: HostTime) -> f64 {
        now.secs_since(self.start)
    }

    fn record_due(&self, record: i64) -> HostTime {
        self.start.plus_ns((self.stage.tracker_record_time_signed(record) * 1e9).round() as i64)
    }

    fn device_ms(&self, now: HostTime) -> i64 {
        (self.stage.tracker_device_time_s(self.stage_time(now)) * 1e3).floor() as i64
    }

    fn power_up_state(&mut self) {
        self.binary = false;
        self.continuous = false;
        self.centimetres = false;
        self.extra = Extra::None;
        self.line.clear();
    }

    /// Encode record `record` (sampled at its due time) into the output queue.
    /// The injected tracker fault of `kind` active at stage time `t`.
    fn fault(&self, kind: crate::config::FaultKind, t: f64) -> Option<&crate::config::Fault> {
        self.stage.config().faults.iter().find(|f| f.device == "tracker0" && f.kind == kind && f.active_at(t))
    }

    /// Pulled by an injected `unplug` fault (the handle stays dead, as a vanished USB device's does).
    fn check_unplugged(&mut self, now: HostTime) -> Result<(), DriverError> {
        if !self.unplugged && self.fault(crate::config::FaultKind::Unplug, self.stage_time(now)).is_some() {
            self.unplugged = true;
        }
        if self.unplugged {
            return Err(DriverError::Disconnected {
                device: "tracker0".into(),
                detail: "unplugged (simulated fault)".into(),
            });
        }
        Ok(())
    }

    fn emit_record(&mut self, record: i64, command: u8) {
        let Some(m) = self.stage.tracker_measurement_signed(record) else { return };
        let record_t = self.stage.tracker_record_time_signed(record);
        // Injected clock steps: every jump that has happened by this record moves the device clock.
        let jump_ms: f64 = self
            .stage
            .config()
            .faults
            .iter()
            .filter(|f| f.device == "tracker0" && f.kind == crate::config::FaultKind::ClockJump && record_t >= f.at_s)
            .map(|f| f.jump_ms)
            .sum();
        let corrupt = self.fault(crate::config::FaultKind::Corrupt, record_t).is_some();
        let stalled = self.fault(crate::config::FaultKind::Stall, record_t).is_some();
        if stalled {
            return;
        }
        let start_len = self.out.len();
        let scale = if self.centimetres { 100.0 } else { 1.0 / M_PER_IN };
        let pos = m.position_source_m * scale;
        let q = m.orientation_source.into_inner();
        let (w, x, y, z) = if q.w < 0.0 { (-q.w, -q.i, -q.j, -q.k) } else { (q.w, q.i, q.j, q.k) };
        let device_ms = (m.truth.device_time_s * 1e3 + jump_ms + 1e-6).floor() as i64;
        let ts = (device_ms - self.ts_origin_ms).rem_euclid(1 << 32) as u32;
        self.stats.records_sent += 1;
        self.stats.first_record.get_or_insert(m.truth.record);
        self.stats.last_record = Some(m.truth.record);
        if self.binary {
            let rec = PnoRecord {
                preamble: PREAMBLE_LIBERTY,
                station: 1,
                command,
                error: b' ',
                position_in: [pos.x as f32, pos.y as f32, pos.z as f32],
                quat_wxyz: [w as f32, x as f32, y as f32, z as f32],
                timestamp_ms: ts,
                extra: match self.extra {
                    Extra::None => None,
                    Extra::Buttons => Some(0),
                    Extra::FrameCount => Some(record as u32),
                },
            };
            self.out.extend(rec.to_bytes().iter());
        } else {
            // Liberty-style ASCII: station, position, quaternion, timestamp, CR LF.
            let text = format!(
                "01  {:8.3} {:8.3} {:8.3} {:8.4} {:8.4} {:8.4} {:8.4} {:10}\r\n",
                pos.x, pos.y, pos.z, w, x, y, z, ts
            );
            self.out.extend(text.bytes());
        }
        if corrupt {
            // A garbled line: the preamble and a few bytes flipped, deterministically.
            let n = self.out.len() - start_len;
            for k in [0usize, 1, n / 2, n.saturating_sub(1)] {
                if let Some(b) = self.out.get_mut(start_len + k.min(n.saturating_sub(1))) {
                    *b ^= 0x5a ^ (record as u8);
                }
            }
        }
    }

    /// The reply to `^V` (WhoAmI).
    fn who_am_i(&mut self) {
        let text = "\r\n0  Polhemus Liberty (simulated by mocap-sim)\r\n  1 sensor, 240 Hz, source at \
                    (1.5, -1.5, 0) m, yaw 90 deg\r\n  firmware sim-1.0\r\n";
        self.out.extend(text.bytes());
    }

    fn start_continuous(&mut self, now: HostTime) {
        self.continuous = true;
        self.next_record = self.stage.tracker_record_at_or_after_signed(self.stage_time(now));
    }

    fn execute(&mut self, now: HostTime) {
        let line = std::mem::take(&mut self.line);
        let text = String::from_utf8_lossy(&line);
        let text = text.trim();
        if text.is_empty() {
            return;
        }
        self.stats.commands += 1;
        match text {
            "F1" => self.binary = true,
            "F0" | "F" => self.binary = false,
            "C" => self.start_continuous(now),
            "Q0" | "Q" => {
                self.ts_origin_ms = self.device_ms(now);
                self.stats.timestamp_clears += 1;
            }
            "U0" => self.centimetres = false,
            "U1" => self.centimetres = true,
            "\u{16}" => self.who_am_i(),
            _ => {
                if let Some(list) = text.strip_prefix("O*,").or_else(|| text.strip_prefix("O1,")) {
                    let items: Vec<&str> = list.split(',').map(str::trim).collect();
                    match items.as_slice() {
                        ["2", "7", "8", "0"] => self.extra = Extra::None,
                        ["2", "7", "8", "10", "0"] => self.extra = Extra::Buttons,
                        ["2", "7", "8", "9", "0"] => self.extra = Extra::FrameCount,
                        _ => self.stats.unknown_commands += 1,
                    }
                } else {
                    self.stats.unknown_commands += 1;
                }
            }
        }
    }

    fn finish_reboot_if_due(&mut self, now: HostTime) {
        if let Some(until) = self.rebooting_until {
            if now >= until {
                self.rebooting_until = None;
                self.power_up_state();
                self.ts_origin_ms = self.device_ms(now);
                self.out.extend(b"\r\nPolhemus Liberty (sim) boot complete\r\n".iter());
            }
        }
    }

    /// Size of the next chunk handed to the reader: 1..=64 bytes, deterministic and irregular.
    fn next_chunk_len(&mut self) -> usize {
        self.chunk_state = splitmix64(self.chunk_state);
        1 + (self.chunk_state % 64) as usize
    }
}

impl Transport for SimLibertyTransport {
    fn write(&mut self, bytes: &[u8]) -> Result<(), DriverError> {
        let now = monotonic_now();
        self.check_unplugged(now)?;
        self.finish_reboot_if_due(now);
        for &b in bytes {
            if self.rebooting_until.is_some() {
                break; // a rebooting device hears nothing
            }
            match b {
                0x19 => {
                    self.stats.commands += 1;
                    self.stats.reboots += 1;
                    self.power_up_state();
                    self.out.clear();
                    self.rebooting_until = Some(now.plus_ns(self.reboot_time.as_nanos() as i64));
                }
                b'P' if self.line.is_empty() => {
                    self.stats.commands += 1;
                    if self.continuous {
                        self.continuous = false;
                    } else {
                        // The next sample, answered at once (up to one record period early) so that a
                        // `P` followed by a flush leaves nothing behind.
                        let k = self.stage.tracker_record_at_or_after_signed(self.stage_time(now));
                        self.emit_record(k, b'P');
                    }
                }
                b'\r' => self.execute(now),
                b'\n' => {}
                _ => {
                    if self.line.len() < 128 {
                        self.line.push(b);
                    } else {
                        self.line.clear();
                        self.stats.unknown_commands += 1;
                    }
                }
            }
        }
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, DriverError> {
        if buf.is_empty() {
            return Ok(0);
        }
        let deadline = monotonic_now().plus_ns(i64::try_from(timeout.as_nanos()).unwrap_or(i64::MAX));
        loop {
            let now = monotonic_now();
            self.check_unplugged(now)?;
            self.finish_reboot_if_due(now);
            if let Some(until) = self.rebooting_until {
                if until <= deadline {
                    sleep_until(until);
                    continue;
                }
                sleep_until(deadline);
                return Ok(0);
            }
            if !self.out.is_empty() {
                let n = self.next_chunk_len().min(self.out.len()).min(buf.len());
                for (slot, byte) in buf.iter_mut().zip(self.out.drain(..n)) {
                    *slot = byte;
                }
                return Ok(n);
            }
            if self.continuous {
                // Records the reader is too late for are lost (finite device buffer).
                let current = self.stage.tracker_record_at_or_after_signed(self.stage_time(now));
                if current > self.next_record + BACKLOG_RECORDS as i64 {
                    let keep_from = current - BACKLOG_RECORDS as i64;
                    self.stats.records_lost += u64::try_from(keep_from - self.next_record).unwrap_or(0);
                    self.next_record = keep_from;
                }
                let due = self.record_due(self.next_record);
                if due <= deadline {
                    sleep_until(due);
                    let k = self.next_record;
                    self.next_record += 1;
                    self.emit_record(k, b'C');
                    continue;
                }
            }
            sleep_until(deadline);
            return Ok(0);
        }
    }

    fn flush_input(&mut self) -> Result<(), DriverError> {
        self.stats.bytes_flushed += self.out.len() as u64;
        self.out.clear();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::time::Instant;

    use mocap_drivers::protocol::liberty::Parser;
    use mocap_drivers::{DeviceIndex, Driver, Payload, PoseSample};
    use nalgebra::{Point3, Quaternion};

    use super::*;
    use crate::config::{StageConfig, TrackerConfig};
    use crate::factory::SimFactory;

    fn stage(noise_m: f64) -> Arc<Stage> {
        let tracker = TrackerConfig { position_noise_m: noise_m, ..TrackerConfig::default() };
        Arc::new(Stage::new(StageConfig { tracker, ..StageConfig::default() }).unwrap())
    }

    /// Read from the transport for `dur`, parsing records; also returns the chunk sizes seen.
    fn collect(t: &mut SimLibertyTransport, dur: Duration) -> (Vec<PnoRecord>, Vec<usize>, Vec<u8>) {
        let mut parser = Parser::new();
        let (mut recs, mut sizes, mut raw) = (Vec::new(), Vec::new(), Vec::new());
        let end = Instant::now() + dur;
        let mut buf = [0u8; 256];
        while Instant::now() < end {
            let n = t.read(&mut buf, Duration::from_millis(5)).unwrap();
            if n > 0 {
                sizes.push(n);
                raw.extend_from_slice(&buf[..n]);
                parser.push(&buf[..n], |r| recs.push(r));
            }
        }
        (recs, sizes, raw)
    }

    /// Without `Q0`, the timestamp is the raw device clock: 10 000 s into the stage it reads
    /// 10 000 * (1 + 40e-6) + 3600 s = 13 600.4 s, 400 ms ahead of an undrifted clock. Every record's
    /// timestamp is exactly floor(device ms) of its record, records are consecutive, and none is
    /// delivered before its due time.
    #[test]
    fn raw_device_clock_follows_offset_and_drift() {
        let s = stage(0.0005);
        let start = monotonic_now().plus_ns(-10_000_000_000_000);
        let mut t = SimLibertyTransport::new(s.clone(), start);
        t.write(b"F1\rO*,2,7,8,0\rC\r").unwrap();
        assert!(t.is_binary() && t.is_continuous());
        let (recs, sizes, raw) = collect(&mut t, Duration::from_millis(150));
        assert_eq!(raw.len(), 41 * recs.len(), "nothing but whole records");
        let now_stage = monotonic_now().secs_since(start);
        assert!(recs.len() >= 25, "{} records in 150 ms at 240 Hz", recs.len());
        let off_ms = 3_600_000.0;
        let k0 = ((f64::from(recs[0].timestamp_ms) - off_ms) * 0.24).ceil() as u64;
        for (i, r) in recs.iter().enumerate() {
            let k = k0 + i as u64;
            let truth = s.tracker_truth(k).unwrap();
            assert_eq!(i64::from(r.timestamp_ms), (truth.device_time_s * 1e3 + 1e-6).floor() as i64);
            assert!(truth.time_s <= now_stage, "record {k} delivered before it was due");
            let m = s.tracker_measurement(k).unwrap();
            let pos = r.position_m();
            for (got, want) in pos.iter().zip(m.position_source_m.iter()) {
                // f32 inches: 6e-8 relative, under 1e-6 m at 5 m.
                assert!((got - want).abs() < 2e-6);
            }
            assert_eq!((r.station, r.command, r.error), (1, b'C', b' '));
        }
        let ts = f64::from(recs[0].timestamp_ms) / 1e3;
        let undrifted = 10_000.0 + 3600.0;
        println!("device clock at stage 10 000 s: {ts:.3} s (undrifted {undrifted:.3} s)");
        assert!((ts - (undrifted + 0.4)).abs() < 0.2, "{ts}");
        // Irregular chunks: records split across reads.
        assert!(sizes.iter().filter(|&&n| n < 41).count() > recs.len() / 2, "{sizes:?}");
    }

    #[test]
    fn commands_poll_units_lists_clear_and_reboot() {
        let s = stage(0.0);
        let start = monotonic_now().plus_ns(-5_000_000_000);
        let mut t = SimLibertyTransport::new(s.clone(), start).with_reboot_time(Duration::from_millis(50));
        // Power-up: ASCII, polled; `P` gives one ASCII line.
        t.write(b"P").unwrap();
        let (_, _, raw) = collect(&mut t, Duration::from_millis(20));
        let text = String::from_utf8(raw).unwrap();
        assert!(text.starts_with("01 ") && text.ends_with("\r\n"), "{text:?}");
        // Binary poll in centimetres, with frame count.
        t.write(b"F1\rU1\rO*,2,7,8,9,0\rQ0\r").unwrap();
        t.write(b"P").unwrap();
        let (recs, _, raw) = collect(&mut t, Duration::from_millis(20));
        assert_eq!((recs.len(), raw.len()), (1, 45));
        let r = recs[0];
        assert_eq!(r.command, b'P');
        assert!(r.timestamp_ms < 50, "cleared just before: {}", r.timestamp_ms);
        let k = r.extra.unwrap() as u64;
        let truth = s.tracker_truth(k).unwrap();
        for a in 0..3 {
            let cm = truth.source_from_sensor.translation.vector[a] * 100.0;
            assert!((f64::from(r.position_in[a]) - cm).abs() < 1e-3);
        }
        let q = truth.source_from_sensor.rotation;
        let qr = UnitQuaternion::from_quaternion(Quaternion::new(
            f64::from(r.quat_wxyz[0]),
            f64::from(r.quat_wxyz[1]),
            f64::from(r.quat_wxyz[2]),
            f64::from(r.quat_wxyz[3]),
        ));
        assert!(q.angle_to(&qr) < 1e-6 && r.quat_wxyz[0] >= 0.0);
        // Continuous, then `P` stops it.
        t.write(b"C\r").unwrap();
        let (recs, _, _) = collect(&mut t, Duration::from_millis(60));
        assert!(recs.len() >= 10);
        t.write(b"P").unwrap();
        assert!(!t.is_continuous());
        t.flush_input().unwrap();
        let (recs, _, raw) = collect(&mut t, Duration::from_millis(20));
        assert!(recs.is_empty() && raw.is_empty());
        // Unknown commands are ignored and counted.
        t.write(b"X0.2,0.2,0.8,0.8\rO*,2,4,1\r").unwrap();
        assert_eq!(t.stats().unknown_commands, 2);
        // Reboot: deaf and silent, then a banner and the power-up state.
        t.write(b"C\r\x19F1\rC\r").unwrap();
        assert!(!t.is_continuous() && !t.is_binary());
        let t0 = Instant::now();
        let mut buf = [0u8; 64];
        assert_eq!(t.read(&mut buf, Duration::from_millis(20)).unwrap(), 0);
        let (_, _, raw) = collect(&mut t, Duration::from_millis(80));
        assert!(t0.elapsed() >= Duration::from_millis(50));
        assert!(String::from_utf8_lossy(&raw).contains("boot complete"));
        assert!(!t.is_continuous() && !t.is_binary(), "commands sent while rebooting were lost");
        assert_eq!(t.stats().reboots, 1);
    }

    fn pose_of(s: &mocap_drivers::Sample) -> PoseSample {
        match &s.payload {
            Payload::Pose(p) => *p,
            other => panic!("not a pose: {other:?}"),
        }
    }

    /// The production Liberty driver over the simulated device: every pose, mapped to the world with
    /// `world_from_source`, equals the tracked segment's truth within f32 rounding (noise off: 1e-5 m,
    /// 1e-5 rad), records arrive consecutively, and device time advances by the record spacing on the
    /// device clock (to the 1 ms timestamp resolution).
    #[test]
    fn liberty_driver_over_the_sim_matches_truth() {
        let s = stage(0.0);
        let factory = SimFactory::new(s.clone(), monotonic_now().plus_ns(20_000_000));
        let mut d = factory.open_tracker(0, DeviceIndex(9)).unwrap();
        d.start().unwrap();
        let mut samples = Vec::new();
        while samples.len() < 120 {
            samples.push(d.read(Duration::from_millis(500)).unwrap());
        }
        let stats = d.stats();
        assert_eq!(stats.parser.bytes_discarded, 0);
        assert_eq!(stats.resets, 0);
        let world_from_source = s.world_from_source();
        let t_first = samples[0].host_time.secs_since(factory.start());
        let latest = s.tracker_record_at_or_after_signed(t_first);
        // The first record: one of the few due before the first sample's host stamp.
        let err_of = |k: i64, p: &PoseSample| {
            let truth = s.tracker_truth_signed(k).unwrap();
            let world = world_from_source * Point3::from(Vector3::from(p.position_m));
            (world - Point3::from(truth.world_from_sensor.translation.vector)).norm()
        };
        let k0 = (latest - 6..=latest)
            .min_by(|a, b| err_of(*a, &pose_of(&samples[0])).total_cmp(&err_of(*b, &pose_of(&samples[0]))))
            .unwrap();
        let dev0 = samples[0].device_time.unwrap().0;
        let mut worst_pos: f64 = 0.0;
        let mut worst_rot: f64 = 0.0;
        for s_i in &samples {
            assert_eq!(s_i.device, DeviceIndex(9));
            let k = k0 + (s_i.seq - samples[0].seq) as i64;
            let p = pose_of(s_i);
            assert_eq!(p.station, 0);
            worst_pos = worst_pos.max(err_of(k, &p));
            let truth = s.tracker_truth_signed(k).unwrap();
            let [w, x, y, z] = p.orientation_wxyz;
            let q_source = UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z));
            let q_world = world_from_source.rotation * q_source;
            worst_rot = worst_rot.max(q_world.angle_to(&truth.world_from_sensor.rotation));
            // Not delivered before it was sampled.
            assert!(s_i.host_time.secs_since(factory.start()) >= truth.time_s - 1e-9);
            let dev_ms = (s_i.device_time.unwrap().0 - dev0) as f64 / 1e6;
            let truth_ms = (truth.device_time_s - s.tracker_truth_signed(k0).unwrap().device_time_s) * 1e3;
            assert!((dev_ms - truth_ms).abs() <= 1.0 + 1e-9, "{dev_ms} vs {truth_ms}");
        }
        println!("tracker vs truth: worst position error {worst_pos:.2e} m, worst angle {worst_rot:.2e} rad");
        assert!(worst_pos < 1e-5 && worst_rot < 1e-5);
        let seqs: Vec<u64> = samples.iter().map(|x| x.seq).collect();
        assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "no record lost");
        d.stop().unwrap();
    }

    /// With the default 0.5 mm noise the driver's positions scatter around the truth with that
    /// standard deviation (per axis, over 3 x 200 values: within 20 %), and match the stage's
    /// `tracker_measurement` to f32 rounding.
    #[test]
    fn liberty_driver_noise_and_measurement() {
        let s = stage(0.0005);
        let factory = SimFactory::new(s.clone(), monotonic_now().plus_ns(-3_000_000_000));
        let mut d = factory.open_tracker(0, DeviceIndex(0)).unwrap();
        d.start().unwrap();
        let first = d.read(Duration::from_millis(500)).unwrap();
        let t_first = first.host_time.secs_since(factory.start());
        let latest = s.tracker_record_at_or_after(t_first);
        let pos0 = pose_of(&first).position_m;
        let k0 = (latest.saturating_sub(6)..=latest)
            .find(|k| {
                let m = s.tracker_measurement(*k).unwrap().position_source_m;
                (0..3).all(|a| (m[a] - pos0[a]).abs() < 1e-5)
            })
            .expect("the first sample is one of the records due");
        let (mut n, mut sq) = (0usize, 0.0);
        for _ in 0..200 {
            let smp = d.read(Duration::from_millis(500)).unwrap();
            let k = k0 + (smp.seq - first.seq);
            let p = pose_of(&smp).position_m;
            let m = s.tracker_measurement(k).unwrap();
            let truth = m.truth.source_from_sensor.translation.vector;
            for a in 0..3 {
                assert!((p[a] - m.position_source_m[a]).abs() < 1e-5);
                sq += (p[a] - truth[a]).powi(2);
                n += 1;
            }
        }
        let sigma = (sq / n as f64).sqrt();
        println!("tracker position noise: {:.3} mm per axis", sigma * 1e3);
        assert!((sigma - 0.0005).abs() < 0.0001, "{sigma}");
    }

    /// Opened long before the stage starts (2 s lead, four times the driver's watchdog), the tracker
    /// streams anyway: samples arrive at once, from records with negative indices, with no reset.
    #[test]
    fn tracker_streams_before_the_stage_starts() {
        let s = stage(0.0);
        let factory = SimFactory::new(s.clone(), monotonic_now().plus_ns(2_000_000_000));
        let mut d = factory.open_tracker(0, DeviceIndex(0)).unwrap();
        d.start().unwrap();
        for _ in 0..24 {
            let smp = d.read(Duration::from_millis(100)).unwrap();
            assert!(smp.host_time < factory.start());
            let t = smp.host_time.secs_since(factory.start());
            let k = s.tracker_record_at_or_after_signed(t);
            assert!(k < 0);
            let p = pose_of(&smp).position_m;
            let near = (k - 4..=k).any(|j| {
                let m = s.tracker_measurement_signed(j).unwrap().position_source_m;
                (0..3).all(|a| (m[a] - p[a]).abs() < 1e-5)
            });
            assert!(near, "sample matches a recent negative record");
        }
        assert_eq!(d.stats().resets, 0);
    }

    /// The real driver's watchdog against the sim: continuous output stopped behind its back, the
    /// driver restarts it (soft reset: CR, C) and samples resume.
    #[test]
    fn driver_watchdog_restarts_a_silenced_device() {
        let s = stage(0.0);
        let factory = SimFactory::new(s, monotonic_now());
        let mut d = factory.open_tracker(0, DeviceIndex(0)).unwrap();
        d.start().unwrap();
        d.read(Duration::from_millis(500)).unwrap();
        d.transport_mut().write(b"P").unwrap();
        d.transport_mut().flush_input().unwrap();
        let t0 = Instant::now();
        let mut got = None;
        while t0.elapsed() < Duration::from_secs(3) {
            match d.read(Duration::from_millis(100)) {
                Ok(smp) => {
                    got = Some(smp);
                    break;
                }
                Err(e) => assert_eq!(e.kind(), mocap_drivers::ErrorKind::Timeout, "{e}"),
            }
        }
        assert!(got.is_some(), "samples resumed");
        assert!(t0.elapsed() >= Duration::from_millis(400), "after the 500 ms watchdog");
        assert_eq!(d.stats().resets, 1);
    }
}
