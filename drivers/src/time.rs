//! Time on one clock.
//!
//! `host_time` is CLOCK_MONOTONIC in nanoseconds, taken where the kernel stamps the sample (V4L2
//! buffer timestamp, GPIO line event, CAN receive time), else at read. `device_time` is the device's
//! own clock, mapped onto host time by [`ClockMap`], an online fit of offset and drift. Wall-clock
//! time never orders samples.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

/// CLOCK_MONOTONIC, nanoseconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct HostTime(pub i64);

impl HostTime {
    /// Seconds since an arbitrary origin (boot), as f64.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }
    /// `self - earlier` in seconds.
    pub fn secs_since(self, earlier: HostTime) -> f64 {
        (self.0 - earlier.0) as f64 * 1e-9
    }
    /// This time plus `ns` nanoseconds.
    pub fn plus_ns(self, ns: i64) -> HostTime {
        HostTime(self.0.saturating_add(ns))
    }
}

/// A device's own clock, in nanoseconds of that clock (its origin and rate are the device's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct DeviceTime(pub i64);

/// A source of host time. Real code uses [`MonotonicClock`]; tests inject their own.
pub trait Clock: Send + Sync {
    /// Now, on CLOCK_MONOTONIC (or the test's stand-in).
    fn now(&self) -> HostTime;
}

/// The kernel's CLOCK_MONOTONIC.
#[derive(Debug, Clone, Copy, Default)]
pub struct MonotonicClock;

impl Clock for MonotonicClock {
    fn now(&self) -> HostTime {
        monotonic_now()
    }
}

/// Read CLOCK_MONOTONIC.
pub fn monotonic_now() -> HostTime {
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    HostTime(ts.tv_sec.saturating_mul(1_000_000_000).saturating_add(ts.tv_nsec))
}

/// Read CLOCK_REALTIME (wall clock), nanoseconds since the Unix epoch. Recorded in take metadata only.
pub fn realtime_now_ns() -> i64 {
    let ts = rustix::time::clock_gettime(rustix::time::ClockId::Realtime);
    ts.tv_sec.saturating_mul(1_000_000_000).saturating_add(ts.tv_nsec)
}

/// Sleep until an absolute CLOCK_MONOTONIC deadline (no drift accumulates across a loop of these).
pub fn sleep_until(deadline: HostTime) {
    loop {
        let now = monotonic_now();
        if now >= deadline {
            return;
        }
        let left = (deadline.0 - now.0) as u64;
        std::thread::sleep(std::time::Duration::from_nanos(left));
    }
}

/// Online fit of `host = device + offset + drift * (device - device_ref)`.
///
/// Host stamps taken at read time carry a positive, occasionally large, transport latency; device
/// stamps do not. So the fit over a sliding window takes its drift from least squares, refitted on the
/// points no more than 3 MADs above the first fit (one-sided: latency only ever adds), and its offset
/// from the fastest reads: the line is lowered onto the 1st percentile of the residuals, a lower
/// envelope, as LSL's clock-offset estimation keeps the quickest round trips. (The least-squares
/// offset alone maps to host time plus the *mean* latency: 100 us off for reads late by 0..200 us.)
///
/// A device clock that steps (reset, firmware timestamp clear, a jump) would otherwise poison the fit
/// until the window has emptied of old pairs. So a pair whose residual against the current fit is
/// negative beyond [`CLOCK_STEP_NS`] (host earlier than predicted: no latency does that), or positive
/// beyond it for [`CLOCK_STEP_RUN`] pairs in a row at a level residual (a host stall drains in a burst
/// whose residuals fall by a period per pair; a step's stay level), starts the fit afresh from the
/// pairs after the step; [`ClockMap::steps`] counts them. Pairs late beyond [`CLOCK_STEP_NS`] stay out
/// of the fit until they prove a step, so a stall's backlog never bends it.
#[derive(Debug, Clone)]
pub struct ClockMap {
    window: VecDeque<(i64, i64)>,
    capacity: usize,
    refit_every: usize,
    since_fit: usize,
    fit: Option<ClockFit>,
    /// The consecutive pairs late on the fit by more than a step (device, host, residual), kept out
    /// of the window until they prove a step or the run ends.
    held: Vec<(i64, i64, i64)>,
    /// The drift of the last window long enough to show it ([`MIN_DRIFT_SPAN_NS`]); 0 before one.
    drift_prior: f64,
    steps: u64,
    /// How far the mapping line was lowered below the least-squares line, ns (step detection measures
    /// residuals from the least-squares line, the middle of the read latency, as before the lowering).
    lowered_ns: f64,
}

/// A residual this large (50 ms) is a clock step, not transport latency.
pub const CLOCK_STEP_NS: i64 = 50_000_000;

/// Device time a window must span (1 s) before its drift is fitted; a shorter one keeps the drift
/// fitted before.
pub const MIN_DRIFT_SPAN_NS: i64 = 1_000_000_000;

/// Consecutive late pairs beyond [`CLOCK_STEP_NS`] taken as a step rather than a host stall.
pub const CLOCK_STEP_RUN: usize = 8;

/// The current clock-map estimate.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClockFit {
    /// Device time the fit is centred on, ns.
    pub device_ref: i64,
    /// Host time at `device_ref`, ns (offset folded in).
    pub host_ref: f64,
    /// d(host)/d(device) - 1, dimensionless (1e-6 = 1 ppm fast host).
    pub drift: f64,
    /// Spread of the residuals of the kept points, ns (1.4826 * MAD).
    pub jitter_ns: f64,
}

impl ClockMap {
    /// A map over the last `capacity` pairs (at least 8).
    pub fn new(capacity: usize) -> Self {
        ClockMap {
            window: VecDeque::with_capacity(capacity.max(8)),
            capacity: capacity.max(8),
            refit_every: 16,
            since_fit: 0,
            fit: None,
            held: Vec::new(),
            drift_prior: 0.0,
            steps: 0,
            lowered_ns: 0.0,
        }
    }

    /// Device clock steps detected so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Add a (device, host) pair.
    pub fn observe(&mut self, device: DeviceTime, host: HostTime) {
        if let Some(pred) = self.to_host(device) {
            let r = host.0 - pred.0 - self.lowered_ns.round() as i64;
            if r < -CLOCK_STEP_NS {
                // Host earlier than the fit predicts (no latency does that): the device clock jumped
                // ahead. The fit starts afresh from this pair.
                self.held.clear();
                self.window.clear();
                self.restart_with(device.0, host.0);
                return;
            }
            if r > CLOCK_STEP_NS {
                // Late pairs are held aside, out of the fit: a host stall's backlog (every read late
                // by up to the stall) would otherwise pull a young window's fit late, and the reads
                // after the stall would then look like a step. A stall's backlog drains in a burst:
                // the reads come faster than the device's pairs, so the residual falls. After a step
                // the reads are paced by the device again and the residual stays level (within the
                // read jitter). So the held pairs prove a step when the last of them, at least
                // [`CLOCK_STEP_RUN`] and 10 ms of device time, have level residuals and host stamps
                // that advance with their device stamps (a device clock that stands still while a
                // backlog drains is level too, but its host stamps do not advance); a run that never
                // does but outlasts the window is a new clock too.
                self.held.push((device.0, host.0, r));
                let start = self.level_tail_start();
                let level = self.held.len() - start >= CLOCK_STEP_RUN && {
                    let (first, last) = (self.held[start], self.held[self.held.len() - 1]);
                    let device_span = last.0 - first.0;
                    device_span >= CLOCK_STEP_NS / 5 && 2 * (last.1 - first.1) >= device_span
                };
                if level || self.held.len() >= self.capacity {
                    let start = if level { start } else { 0 };
                    let held: Vec<(i64, i64)> = self.held.drain(..).skip(start).map(|p| (p.0, p.1)).collect();
                    self.window.clear();
                    self.steps += 1;
                    self.window.extend(held);
                    self.fit = None;
                    self.refit();
                }
                return;
            }
            self.held.clear();
        }
        self.push(device.0, host.0);
    }

    /// Where the held pairs' level tail starts: the last pairs whose residuals lie within 2.5 ms of
    /// the newest one's (so within 5 ms of each other).
    fn level_tail_start(&self) -> usize {
        let Some(&(_, _, r_last)) = self.held.last() else { return 0 };
        let mut start = self.held.len() - 1;
        while start > 0 && (self.held[start - 1].2 - r_last).abs() < CLOCK_STEP_NS / 20 {
            start -= 1;
        }
        start
    }

    /// Count a step and start the fit from the pair `(device, host)` alone.
    fn restart_with(&mut self, device: i64, host: i64) {
        self.steps += 1;
        self.fit = None;
        self.push(device, host);
    }

    fn push(&mut self, device: i64, host: i64) {
        if self.window.len() == self.capacity {
            self.window.pop_front();
        }
        self.window.push_back((device, host));
        self.since_fit += 1;
        if self.fit.is_none() || self.since_fit >= self.refit_every {
            self.refit();
        }
    }

    /// The current fit, once at least two pairs were seen.
    pub fn fit(&self) -> Option<ClockFit> {
        self.fit
    }

    /// Map a device time to host time (None before the first fit).
    pub fn to_host(&self, device: DeviceTime) -> Option<HostTime> {
        let f = self.fit?;
        let d = (device.0 - f.device_ref) as f64;
        Some(HostTime((f.host_ref + d * (1.0 + f.drift)).round() as i64))
    }

    fn refit(&mut self) {
        self.since_fit = 0;
        if self.window.len() < 2 {
            if let Some(&(d, h)) = self.window.back() {
                self.lowered_ns = 0.0;
                self.fit =
                    Some(ClockFit { device_ref: d, host_ref: h as f64, drift: self.drift_prior, jitter_ns: 0.0 });
            }
            return;
        }
        let d_ref = self.window.back().map(|p| p.0).unwrap_or(0);
        let h_ref = self.window.back().map(|p| p.1).unwrap_or(0);
        // Work in offsets relative to the newest pair to keep f64 precision.
        let pts: Vec<(f64, f64)> =
            self.window.iter().map(|&(d, h)| ((d - d_ref) as f64, ((h - h_ref) - (d - d_ref)) as f64)).collect();
        // Drift needs device time to show: over less than a second of pairs (after a step, or at the
        // start) the read jitter swamps it (0.4 ms over 30 ms is 1.3 %), and a line that steep
        // extrapolates the next reads tens of ms off. Such a window keeps the slope already known
        // (the oscillator did not change with the step) and fits the offset alone.
        let span = self.window.back().map_or(0, |p| p.0) - self.window.front().map_or(0, |p| p.0);
        let slope = (span < MIN_DRIFT_SPAN_NS).then_some(self.drift_prior);
        let all: Vec<usize> = (0..pts.len()).collect();
        let Some((a, b)) = line_fit(&pts, &all, slope) else { return };
        let resid: Vec<f64> = pts.iter().map(|&(x, y)| y - (a + b * x)).collect();
        let med = median(&resid);
        let mad = median(&resid.iter().map(|r| (r - med).abs()).collect::<Vec<_>>()) * 1.4826;
        let keep: Vec<usize> = (0..pts.len()).filter(|&i| resid[i] <= med + 3.0 * mad.max(1.0)).collect();
        let (a, b) = if keep.len() >= 2 { line_fit(&pts, &keep, slope).unwrap_or((a, b)) } else { (a, b) };
        if slope.is_none() {
            self.drift_prior = b;
        }
        // The least-squares line runs through the middle of the latency, so it maps device time to
        // "host time plus the mean read latency". Keep its slope (latency that does not trend with
        // time does not bias it) and lower it onto the fastest reads: the 1st percentile of the
        // residuals (the minimum in a window under 100 pairs), which maps to the moment the device
        // stamped plus the smallest latency seen.
        let low = low_quantile(pts.iter().map(|&(x, y)| y - (a + b * x)).collect(), 0.01).min(0.0);
        self.lowered_ns = -low;
        let a = a + low;
        let kept_resid: Vec<f64> = keep.iter().map(|&i| pts[i].1 - (a + b * pts[i].0)).collect();
        let kmed = median(&kept_resid);
        let jitter = median(&kept_resid.iter().map(|r| (r - kmed).abs()).collect::<Vec<_>>()) * 1.4826;
        self.fit = Some(ClockFit { device_ref: d_ref, host_ref: h_ref as f64 + a, drift: b, jitter_ns: jitter });
    }
}

/// The `q` quantile of `v` (the order statistic at `floor(q * (n - 1))`: the minimum for small `n`).
fn low_quantile(mut v: Vec<f64>, q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let i = ((v.len() - 1) as f64 * q).floor() as usize;
    v[i.min(v.len() - 1)]
}

/// The least-squares line `y = a + b x` through `pts[idx]`, or with its slope given, the offset alone.
fn line_fit(pts: &[(f64, f64)], idx: &[usize], slope: Option<f64>) -> Option<(f64, f64)> {
    let n = idx.len() as f64;
    if idx.len() < 2 {
        return None;
    }
    let mx = idx.iter().map(|&i| pts[i].0).sum::<f64>() / n;
    let my = idx.iter().map(|&i| pts[i].1).sum::<f64>() / n;
    if let Some(b) = slope {
        return Some((my - b * mx, b));
    }
    let sxx: f64 = idx.iter().map(|&i| (pts[i].0 - mx).powi(2)).sum();
    let sxy: f64 = idx.iter().map(|&i| (pts[i].0 - mx) * (pts[i].1 - my)).sum();
    if sxx <= 0.0 {
        return Some((my, 0.0));
    }
    let b = sxy / sxx;
    Some((my - b * mx, b))
}

fn median(v: &[f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    let m = s.len() / 2;
    if s.len() % 2 == 0 {
        0.5 * (s[m - 1] + s[m])
    } else {
        s[m]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The daemon's clock-jump fault: a 240 Hz tracker with a 1 ms timestamp, reads late by 0..500 us,
    /// whose clock goes back 400 ms at 1.5 s: exactly one step, and the fit after it is of the new clock.
    #[test]
    fn a_backward_jump_of_the_device_clock_is_one_step() {
        let mut map = ClockMap::new(1024);
        let period = 4_166_667i64;
        let mut state = 99u64;
        for k in 0..960i64 {
            let true_dev = k * period;
            let jump = if k >= 360 { -400_000_000 } else { 0 };
            let dev = (true_dev + jump) / 1_000_000 * 1_000_000;
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let late = ((state >> 33) % 500_000) as i64;
            map.observe(DeviceTime(dev), HostTime(1_000_000_000 + true_dev + late));
        }
        assert_eq!(map.steps(), 1, "{:?}", map.fit());
        let fit = map.fit().unwrap();
        assert!(fit.drift.abs() < 200e-6, "{fit:?}");
    }

    /// A device clock 12.5 s behind host with +50 ppm drift, host stamps with 20 us of jitter and a
    /// 5 ms latency spike every 37th read: the map must recover offset to within 50 us and drift to
    /// within 2 ppm (the jitter over a 2 s window bounds both).
    #[test]
    fn recovers_offset_and_drift_through_latency_spikes() {
        let mut map = ClockMap::new(512);
        let offset = 12_500_000_000i64;
        let drift = 50e-6;
        let period = 4_166_667i64; // 240 Hz
        let mut state = 12345u64;
        for k in 0..2000i64 {
            let dev = k * period;
            let true_host = offset as f64 + dev as f64 * (1.0 + drift);
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let jitter = ((state >> 33) % 20_000) as f64;
            let spike = if k % 37 == 0 { 5_000_000.0 } else { 0.0 };
            map.observe(DeviceTime(dev), HostTime((true_host + jitter + spike) as i64));
        }
        let fit = map.fit().unwrap();
        assert!((fit.drift - drift).abs() < 2e-6, "drift {}", fit.drift);
        let dev = 1999 * period;
        let mapped = map.to_host(DeviceTime(dev)).unwrap().0 as f64;
        let truth = offset as f64 + dev as f64 * (1.0 + drift) + 10_000.0; // mean jitter
        assert!((mapped - truth).abs() < 50_000.0, "mapped {mapped} truth {truth}");
    }

    /// A device clock that steps by +500 ms (and later by -300 ms) mid-stream: the map notices each
    /// step and maps the new clock to within 50 us again after a few dozen pairs, where a plain window
    /// fit would stay hundreds of ms off for the window's length.
    #[test]
    fn device_clock_steps_restart_the_fit() {
        let mut map = ClockMap::new(1024);
        let period = 4_166_667i64;
        let offset = 3_000_000_000i64;
        let mut state = 99u64;
        let mut step = 0i64;
        let mut worst_after = 0f64;
        for k in 0..3000i64 {
            if k == 1000 {
                step += 500_000_000;
            }
            if k == 2000 {
                step -= 300_000_000;
            }
            let true_host = offset + k * period;
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let jitter = ((state >> 33) % 20_000) as i64;
            let dev = k * period + step;
            map.observe(DeviceTime(dev), HostTime(true_host + jitter));
            let since = if k >= 2000 {
                k - 2000
            } else if k >= 1000 {
                k - 1000
            } else {
                k
            };
            if since > 40 {
                let err = (map.to_host(DeviceTime(dev)).unwrap().0 - (true_host + 10_000)).abs() as f64;
                worst_after = worst_after.max(err);
            }
        }
        assert_eq!(map.steps(), 2);
        assert!(worst_after < 50_000.0, "mapped time off by {worst_after} ns after a step");
    }

    /// A host stall (reads delayed 200 ms, then the backlog drained at once) is not a step.
    #[test]
    fn a_host_stall_is_not_a_clock_step() {
        let mut map = ClockMap::new(1024);
        let period = 4_166_667i64;
        for k in 0..2000i64 {
            let dev = k * period;
            let mut host = 1_000_000_000 + k * period;
            // Records 1000..1048 (200 ms) are read together at the end of the stall.
            if (1000..1048).contains(&k) {
                host = 1_000_000_000 + 1048 * period;
            }
            map.observe(DeviceTime(dev), HostTime(host));
        }
        assert_eq!(map.steps(), 0);
    }

    /// The clock-jump fault on a machine that pauses the whole process (a loaded CI machine paused
    /// the daemon for 70 ms): pauses of 40-300 ms before, across and just after the tracker's 400 ms
    /// backward jump, each draining as a burst of reads; with the device's stamps as sent, and as the
    /// driver delivers them (never backwards: standing still until the new clock catches up). Exactly
    /// one step each time (before the fix, a pause soon after the step bent the young fit and gave
    /// 2-6; a burst at a standing clock was taken for a step; a pause 10 pairs after the step, with the
    /// drift fitted from those 10, looked like a forward step), and the fit after it maps the new
    /// clock to within 1 ms.
    #[test]
    fn host_pauses_around_a_clock_step_leave_one_step() {
        let period = 4_166_667i64;
        for (pause_ms, at, held) in [40i64, 60, 80, 100, 150, 200, 300]
            .into_iter()
            .flat_map(|p| [100i64, 300, 355, 365, 370, 400, 460, 470, 480, 500].into_iter().map(move |a| (p, a)))
            .flat_map(|(p, a)| [(p, a, false), (p, a, true)])
        {
            {
                let mut map = ClockMap::new(1024);
                let mut state = 99u64;
                let mut newest = i64::MIN;
                let pause_start = at * period + 1_000_000;
                let pause_end = pause_start + pause_ms * 1_000_000;
                let mut last = (0, 0);
                for k in 0..960i64 {
                    let true_dev = k * period;
                    let jump = if k >= 360 { -400_000_000 } else { 0 };
                    let mut dev = (true_dev + jump) / 1_000_000 * 1_000_000;
                    if held {
                        // The device's stamps as the Liberty driver unwraps them: never backwards, so
                        // they stand still until the jumped clock catches up.
                        dev = dev.max(newest);
                        newest = dev;
                    }
                    state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    let late = ((state >> 33) % 500_000) as i64;
                    let mut host = true_dev + late;
                    if host > pause_start && host < pause_end {
                        // Read in the burst after the pause, 20 us apart.
                        host = pause_end + (k - at) * 20_000;
                    }
                    map.observe(DeviceTime(dev), HostTime(1_000_000_000 + host));
                    last = (dev, 1_000_000_000 + true_dev);
                }
                assert_eq!(map.steps(), 1, "pause of {pause_ms} ms at pair {at} (held {held}): {:?}", map.fit());
                let err = map.to_host(DeviceTime(last.0)).unwrap().0 - last.1;
                assert!(
                    err.abs() < 1_000_000,
                    "pause of {pause_ms} ms at pair {at} (held {held}): mapped {err} ns off"
                );
            }
        }
    }

    #[test]
    fn monotonic_clock_advances() {
        let a = monotonic_now();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let b = monotonic_now();
        assert!(b.0 - a.0 >= 2_000_000);
    }
}
