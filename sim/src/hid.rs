//! The simulated HID tracker: the stage's tracker sensor (see [`crate::tracker`]: the same source
//! frame, segment, noise and drifting device clock) reported in the mocapd HID tracker report
//! ([`mocap_drivers::hid::report`], `docs/hid-tracker.md`), so the *real*
//! [`mocap_drivers::hid::HidTracker`] runs on top of [`SimHidTransport`] as it runs on a hidraw node.
//!
//! Report `k` carries [`Stage::tracker_measurement`] of record `k`: position in the source frame
//! (10 um steps), the `source_from_sensor` rotation (w, x, y, z, Q14), and the device clock
//! `floor(device_time_s * 1e6) mod 2^32` microseconds (so a clock offset near 4295 s makes it wrap
//! soon). Sequence numbers count every report the device produced, lost ones included (see
//! [`SimHidConfig::drop_every`]).

use std::sync::Arc;
use std::time::Duration;

use mocap_drivers::hid::report::{Status, TrackerReport, REPORT_ID, REPORT_LEN};
use mocap_drivers::time::{monotonic_now, sleep_until};
use mocap_drivers::transport::Transport;
use mocap_drivers::{DriverError, HostTime};

use crate::stage::Stage;

/// Quality byte the simulated sensor reports (0.8 of full confidence: 204 / 255).
pub const SIM_QUALITY: f64 = 0.8;

/// Battery percent the simulated tracker reports.
pub const SIM_BATTERY: u8 = 87;

/// The report of tracker record `record` with sequence number `sequence` (POSE_VALID; BOOT too when
/// `sequence` is 0); `None` when the stage has no tracker.
pub fn encode_report(stage: &Stage, record: u64, sequence: u32) -> Option<[u8; REPORT_LEN]> {
    let m = stage.tracker_measurement(record)?;
    let q = m.orientation_source;
    let device_us = (m.truth.device_time_s * 1e6).floor();
    let device_us = device_us.rem_euclid(4_294_967_296.0) as u32;
    let mut status = Status::POSE_VALID;
    if sequence == 0 {
        status |= Status::BOOT;
    }
    let p = m.position_source_m;
    Some(
        TrackerReport::from_si(
            0,
            Status(status),
            sequence,
            device_us,
            [p.x, p.y, p.z],
            [q.w, q.i, q.j, q.k],
            SIM_QUALITY,
            SIM_BATTERY,
        )
        .to_bytes(),
    )
}

/// How a [`SimHidTransport`] delivers reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimHidConfig {
    /// Hand report `k` out no earlier than `start + ` its stage time (a real device's pace), starting
    /// with the record due when the transport is made. When false, every `read` returns the next
    /// report at once, from [`SimHidConfig::first_record`].
    pub paced: bool,
    /// First record when not paced.
    pub first_record: u64,
    /// Sequence number of the first report.
    pub first_sequence: u32,
    /// Lose every n-th report (its sequence number is used, the report never arrives); 0 = never.
    pub drop_every: u64,
    /// Send every n-th report with a wrong report id (0x02); 0 = never.
    pub corrupt_every: u64,
}

impl Default for SimHidConfig {
    fn default() -> Self {
        SimHidConfig { paced: true, first_record: 0, first_sequence: 1, drop_every: 0, corrupt_every: 0 }
    }
}

/// Counters of a [`SimHidTransport`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimHidStats {
    /// Reports delivered (corrupted ones included).
    pub sent: u64,
    /// Reports lost on purpose ([`SimHidConfig::drop_every`]).
    pub dropped: u64,
    /// Reports sent with a wrong id ([`SimHidConfig::corrupt_every`]).
    pub corrupted: u64,
    /// Output reports written to the device (ignored).
    pub writes: u64,
}

/// The device end of a HID tracker: a [`Transport`] whose `read` returns one whole report.
#[derive(Debug)]
pub struct SimHidTransport {
    stage: Arc<Stage>,
    config: SimHidConfig,
    start: HostTime,
    next_record: u64,
    sequence: u32,
    produced: u64,
    stats: SimHidStats,
}

impl SimHidTransport {
    /// A simulated HID tracker on `stage`, whose stage time 0 is `start` on CLOCK_MONOTONIC.
    pub fn new(stage: Arc<Stage>, start: HostTime, config: SimHidConfig) -> Self {
        let next_record = if config.paced {
            stage.tracker_record_at_or_after(monotonic_now().secs_since(start))
        } else {
            config.first_record
        };
        SimHidTransport {
            stage,
            config,
            start,
            next_record,
            sequence: config.first_sequence,
            produced: 0,
            stats: SimHidStats::default(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> SimHidStats {
        self.stats
    }

    /// The record the next report will carry.
    pub fn next_record(&self) -> u64 {
        self.next_record
    }

    fn due(&self, record: u64) -> HostTime {
        let t = self.stage.tracker_record_time_s(record);
        self.start.plus_ns((t * 1e9).round() as i64)
    }
}

impl Transport for SimHidTransport {
    fn write(&mut self, _bytes: &[u8]) -> Result<(), DriverError> {
        self.stats.writes += 1;
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, DriverError> {
        let deadline = monotonic_now().plus_ns(i64::try_from(timeout.as_nanos()).unwrap_or(i64::MAX));
        loop {
            if self.config.paced {
                let due = self.due(self.next_record);
                if monotonic_now() < due {
                    if due > deadline {
                        sleep_until(deadline);
                        return Ok(0);
                    }
                    sleep_until(due);
                }
            }
            let record = self.next_record;
            let sequence = self.sequence;
            self.next_record += 1;
            self.sequence = self.sequence.wrapping_add(1);
            self.produced += 1;
            if self.config.drop_every > 0 && self.produced % self.config.drop_every == 0 {
                self.stats.dropped += 1;
                continue;
            }
            let Some(mut report) = encode_report(&self.stage, record, sequence) else {
                return Err(DriverError::Config("the simulated stage has no tracker (sim.tracker.enabled)".into()));
            };
            if self.config.corrupt_every > 0 && self.produced % self.config.corrupt_every == 0 {
                report[0] = REPORT_ID.wrapping_add(1);
                self.stats.corrupted += 1;
            }
            self.stats.sent += 1;
            let n = report.len().min(buf.len());
            buf[..n].copy_from_slice(&report[..n]);
            return Ok(n);
        }
    }

    /// Drop what a real hidraw queue would hold: when paced, skip to the record due now.
    fn flush_input(&mut self) -> Result<(), DriverError> {
        if self.config.paced {
            let now = monotonic_now().secs_since(self.start);
            let next = self.stage.tracker_record_at_or_after(now);
            if next > self.next_record {
                let skipped = next - self.next_record;
                self.sequence = self.sequence.wrapping_add(skipped as u32);
                self.next_record = next;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::config::StageConfig;
    use mocap_drivers::driver::{DeviceClass, DeviceInfo, Driver};
    use mocap_drivers::hid::{Decoder, HidTracker, HidTrackerConfig};
    use mocap_drivers::selector::Selector;
    use mocap_drivers::time::ClockMap;
    use mocap_drivers::{DeviceTime, Payload};

    fn stage(offset_s: f64) -> Arc<Stage> {
        let mut config = StageConfig::default();
        config.tracker.clock_offset_s = offset_s;
        Arc::new(Stage::new(config).unwrap())
    }

    fn unpaced() -> SimHidConfig {
        SimHidConfig { paced: false, ..SimHidConfig::default() }
    }

    /// Property: for 3000 records (12.5 s at 240 Hz, seeded stage) the decoded report equals the
    /// stage's measurement within the wire's resolution: position within 5 um + 1e-9 (half a 10 um
    /// step), each quaternion component within 1e-4 (Q14 half-step 3.1e-5 per component, renormalised),
    /// device time within 1 us (floor to whole us), sequence exact.
    #[test]
    fn encoder_to_decoder_round_trip_matches_the_stage() {
        let s = stage(3600.0);
        let mut d = Decoder::new();
        for k in 0..3000u64 {
            let bytes = encode_report(&s, k, k as u32 + 10).unwrap();
            let r = d.decode(&bytes).unwrap();
            let m = s.tracker_measurement(k).unwrap();
            let p = r.report.position_m();
            let want = m.position_source_m;
            for (got, want) in p.iter().zip([want.x, want.y, want.z]) {
                assert!((got - want).abs() <= 5e-6 + 1e-9, "record {k}: {got} vs {want}");
            }
            let q = r.report.quat_wxyz_f64();
            let t = m.orientation_source;
            // q and -q are the same rotation; the encoder keeps the sign it is given.
            for (got, want) in q.iter().zip([t.w, t.i, t.j, t.k]) {
                assert!((got - want).abs() < 1e-4, "record {k}: {q:?} vs {t:?}");
            }
            let us = m.truth.device_time_s * 1e6;
            assert!((r.device_time_us as f64 - us).abs() <= 1.0, "record {k}");
            assert_eq!(r.sequence, k + 10);
        }
        assert_eq!(d.stats().reports, 3000);
        assert_eq!(d.stats().rejected(), 0);
    }

    /// A clock offset 0.05 s before the u32 wrap (4294.967296 s): the wrap comes at record ~12 and
    /// the unwrapped device time keeps rising by one period (records are 1/240 s apart on the device clock).
    #[test]
    fn device_time_wraps_and_unwraps() {
        let s = stage(4294.917);
        let mut d = Decoder::new();
        let mut prev: Option<i64> = None;
        for k in 0..100u64 {
            let r = d.decode(&encode_report(&s, k, k as u32).unwrap()).unwrap();
            if let Some(p) = prev {
                let step = r.device_time_us - p;
                assert!((4166..=4168).contains(&step), "record {k}: step {step} us");
            }
            prev = Some(r.device_time_us);
        }
        assert_eq!(d.stats().time_wraps, 1);
    }

    fn info() -> DeviceInfo {
        DeviceInfo {
            name: "hid-sim".into(),
            selector: Selector::Hid { vid: 0x1209, pid: 0x0001 },
            class: DeviceClass::PoseTracker,
            nominal_rate_hz: 240.0,
            has_device_clock: true,
            detail: "simulated".into(),
        }
    }

    /// The real HidTracker on the simulator with every 7th report lost and every 11th corrupted:
    /// every sample returned is the stage's measurement of its record, the losses show as sequence
    /// gaps and the corrupt ones as bad ids, exactly as many as the simulator made.
    #[test]
    fn hid_tracker_on_the_simulator_with_faults() {
        let s = stage(100.0);
        let config = SimHidConfig { drop_every: 7, corrupt_every: 11, ..unpaced() };
        let t = SimHidTransport::new(s.clone(), monotonic_now(), config);
        let mut d = HidTracker::new(t, HidTrackerConfig::default(), info());
        d.start().unwrap();
        let mut samples = 0u64;
        while samples < 500 {
            let sample = d.read(Duration::from_secs(1)).unwrap();
            // seq = first_sequence (1) + record index.
            let record = sample.seq - 1;
            let m = s.tracker_measurement(record).unwrap();
            let Payload::Pose(p) = sample.payload else { panic!("not a pose") };
            assert!((p.position_m[0] - m.position_source_m.x).abs() <= 5e-6 + 1e-9);
            let want_ns = (m.truth.device_time_s * 1e6).floor() as i64 * 1000;
            assert_eq!(sample.device_time, Some(DeviceTime(want_ns)));
            assert!((p.quality - 204.0 / 255.0).abs() < 1e-6);
            samples += 1;
        }
        let sim = d.transport().stats();
        let st = d.stats();
        assert_eq!(st.samples, 500);
        assert_eq!(st.decoder.bad_id, sim.corrupted);
        // Each lost report is one missed; a corrupted one right after a loss widens that gap.
        assert_eq!(st.decoder.reports_missed, sim.dropped + sim.corrupted);
        assert!(sim.dropped > 60 && sim.corrupted > 40, "{sim:?}");
    }

    /// Device clock 100 ppm fast, host read stamps with 0-200 us of uniform latency (seeded): the
    /// HID device time, unwrapped by the decoder across a u32 wrap and fitted by [`ClockMap`] as the
    /// daemon does, maps to the true host time of the sampling instant within 50 us (the issue's
    /// bound) for every report after 10 s of warm-up, over 20 s. (Measured here: within about 1 us:
    /// the map fits the latency's lower edge.)
    #[test]
    fn hid_device_time_maps_to_host_time_within_50_us() {
        let mut config = StageConfig::default();
        config.tracker.clock_drift_ppm = 100.0;
        config.tracker.clock_offset_s = 4294.0; // wraps the u32 us clock 0.97 s in, too
        let s = Stage::new(config).unwrap();
        let mut d = Decoder::new();
        let mut map = ClockMap::new(1024);
        let host0 = 5_000_000_000i64;
        let mut state = 0x1d_u64;
        let mut worst = 0f64;
        for k in 0..4800u64 {
            let r = d.decode(&encode_report(&s, k, k as u32).unwrap()).unwrap();
            let truth = host0 + (s.tracker_record_time_s(k) * 1e9).round() as i64;
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let latency = ((state >> 33) % 200_000) as i64;
            let device = DeviceTime(r.device_time_us * 1000);
            map.observe(device, HostTime(truth + latency));
            if s.tracker_record_time_s(k) >= 10.0 {
                let mapped = map.to_host(device).unwrap().0;
                worst = worst.max(((mapped - truth) as f64).abs());
            }
        }
        assert_eq!(d.stats().time_wraps, 1);
        assert!(worst < 50_000.0, "mapped device time off by {worst} ns");
    }

    /// Paced: reports arrive at the tracker rate on CLOCK_MONOTONIC, and the driver's clock map,
    /// fitted on 1 s of reports, maps device time to host time within 2 ms of the read stamps, as a
    /// median over the last 40 (scheduling jitter on a shared 2-core machine bounds this, not the
    /// fit).
    #[test]
    fn paced_reports_arrive_at_the_tracker_rate() {
        let s = stage(3600.0);
        let t = SimHidTransport::new(s, monotonic_now(), SimHidConfig::default());
        let mut d = HidTracker::new(t, HidTrackerConfig::default(), info());
        d.start().unwrap();
        let first = d.read(Duration::from_secs(1)).unwrap();
        let mut reads = vec![first.clone()];
        for _ in 0..240 {
            reads.push(d.read(Duration::from_secs(1)).unwrap());
        }
        let last = &reads[reads.len() - 1];
        let host_s = last.host_time.secs_since(first.host_time);
        assert!((0.95..1.2).contains(&host_s), "240 reports took {host_s} s");
        // Read stamp minus mapped device time over the last 40 reports: the read latency. Its median
        // is small; one read can be late by a VM's descheduling (a CI run saw 8.9 ms on the last one),
        // so single reads are not held to it, but none may come before its mapped time by 2 ms.
        let mut late: Vec<i64> = reads[reads.len() - 40..]
            .iter()
            .map(|r| r.host_time.0 - d.device_to_host(r.device_time.unwrap()).unwrap().0)
            .collect();
        late.sort_unstable();
        assert!(late[20].abs() < 2_000_000, "median read latency against the map {} ns: {late:?}", late[20]);
        assert!(late[0] > -2_000_000, "a read 2 ms before its mapped time: {late:?}");
    }
}
