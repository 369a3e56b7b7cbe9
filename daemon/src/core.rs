//! The acquisition core: sans-IO. It takes samples and the current host time, and returns frame sets
//! and events. No threads, no clocks of its own, no I/O: the caller feeds it, so tests are
//! deterministic and a take can be replayed through it.
//!
//! Frame assembly: genlocked camera samples carry the genlock tick they belong to. A frame set for a
//! tick is emitted when every camera has delivered, or when the assembly window has passed since its
//! first sample; always in tick order. Each frame set carries its sync health, as Qualisys RT does in
//! every 3D packet: how many cameras are missing (2D drop rate) and how many were out of sync (their
//! host stamp further than the tolerance from the set's median stamp).
//!
//! Free-running cameras (samples without a tick) are assembled by host timestamp instead when the
//! core was built [`AcquisitionCore::with_free_running`]: see [`crate::freerun`].

use std::collections::{BTreeMap, HashMap};

use mocap_drivers::time::ClockMap;
use mocap_drivers::{CentroidFrame, DeviceIndex, HostTime, Payload, PoseSample, Sample};
use serde::Serialize;

/// One camera's contribution to a frame set.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// The device that sent it.
    pub device: DeviceIndex,
    /// Its host stamp.
    pub host_time: HostTime,
    /// The centroids.
    pub frame: CentroidFrame,
}

/// All cameras' views of one genlock tick.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSet {
    /// The genlock tick.
    pub tick: u64,
    /// Median host stamp of the views.
    pub host_time: HostTime,
    /// One entry per camera slot (calibration order); `None` = that camera's frame is missing.
    pub views: Vec<Option<View>>,
    /// Number of missing cameras.
    pub missing: u32,
    /// Number of views out of sync with the median.
    pub out_of_sync: u32,
}

/// A pose from a tracker, with its device time mapped to host time.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseEvent {
    /// The tracker.
    pub device: DeviceIndex,
    /// Its sequence number.
    pub seq: u64,
    /// The host stamp taken at read.
    pub host_time: HostTime,
    /// The device time mapped onto host time by the online clock fit (None without a device clock).
    pub mapped_time: Option<HostTime>,
    /// The pose.
    pub pose: PoseSample,
}

/// What the core emits.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A frame set is ready for reconstruction.
    FrameSet(FrameSet),
    /// A tracker pose arrived.
    Pose(PoseEvent),
}

/// Counters of the core.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct CoreStats {
    /// Frame sets emitted.
    pub frame_sets: u64,
    /// Frame sets with every camera present.
    pub complete_sets: u64,
    /// Camera frames missing from emitted sets (sum over sets).
    pub camera_frames_missing: u64,
    /// Camera views out of sync (sum over sets).
    pub out_of_sync: u64,
    /// Camera samples that arrived after their set was emitted (lost to reconstruction).
    pub late_samples: u64,
    /// Ticks between emitted sets for which no camera delivered anything.
    pub ticks_without_frames: u64,
    /// Camera samples without a genlock tick, or from a device that is not a known camera.
    pub unassignable_samples: u64,
    /// Pose samples handled.
    pub poses: u64,
    /// Centroids thrown away because they were NaN, infinite or outside the image (a confused device).
    pub invalid_centroids: u64,
    /// Free-running assembly: points passed into sets unshifted (no partner in the neighbouring frame).
    pub free_run_points_unshifted: u64,
    /// Free-running assembly: times a camera's measured rate left its configured band.
    pub rate_warnings: u64,
}

/// Settings of the core.
#[derive(Debug, Clone, Copy)]
pub struct CoreSettings {
    /// How long a frame set waits for missing cameras after its first sample, ns.
    pub assembly_window_ns: i64,
    /// Out-of-sync tolerance, ns.
    pub sync_tolerance_ns: i64,
}

struct Pending {
    first_seen: HostTime,
    views: Vec<Option<View>>,
    present: usize,
    /// Cameras this set waits for: the cameras of the layout when it was started (a camera that
    /// joins later is not missing from it).
    expected: usize,
}

/// The acquisition core.
pub struct AcquisitionCore {
    settings: CoreSettings,
    camera_slot: HashMap<DeviceIndex, usize>,
    cameras: usize,
    pending: BTreeMap<u64, Pending>,
    last_emitted: Option<u64>,
    clocks: HashMap<DeviceIndex, ClockMap>,
    stats: CoreStats,
    freerun: Option<crate::freerun::FreeRunAssembler>,
    freerun_out: Vec<FrameSet>,
}

impl AcquisitionCore {
    /// A core for these camera devices, in camera-slot (calibration) order.
    pub fn new(cameras: &[DeviceIndex], settings: CoreSettings) -> Self {
        AcquisitionCore {
            settings,
            camera_slot: cameras.iter().enumerate().map(|(slot, d)| (*d, slot)).collect(),
            cameras: cameras.len(),
            pending: BTreeMap::new(),
            last_emitted: None,
            clocks: HashMap::new(),
            stats: CoreStats::default(),
            freerun: None,
            freerun_out: Vec::new(),
        }
    }

    /// Assemble camera samples without a genlock tick by their host stamps (see [`crate::freerun`]);
    /// samples with a tick still go through genlock assembly.
    pub fn with_free_running(mut self, settings: crate::freerun::FreeRunSettings) -> Self {
        let cameras: Vec<DeviceIndex> = {
            let mut by_slot: Vec<(usize, DeviceIndex)> = self.camera_slot.iter().map(|(d, s)| (*s, *d)).collect();
            by_slot.sort_unstable();
            by_slot.into_iter().map(|(_, d)| d).collect()
        };
        self.freerun = Some(crate::freerun::FreeRunAssembler::new(&cameras, settings));
        self
    }

    /// The free-running assembler, when the core has one (its counters and the cameras' rates).
    pub fn free_running(&self) -> Option<&crate::freerun::FreeRunAssembler> {
        self.freerun.as_ref()
    }

    /// Count the free-running sets produced and hand them on.
    fn take_free_sets(&mut self, out: &mut Vec<Event>) {
        let Some(fr) = self.freerun.as_ref() else { return };
        let fst = fr.stats();
        self.stats.free_run_points_unshifted = fst.points_unshifted;
        self.stats.rate_warnings = fst.rate_warnings;
        for set in self.freerun_out.drain(..) {
            self.stats.frame_sets += 1;
            if set.missing == 0 {
                self.stats.complete_sets += 1;
            }
            self.stats.camera_frames_missing += u64::from(set.missing);
            self.stats.out_of_sync += u64::from(set.out_of_sync);
            out.push(Event::FrameSet(set));
        }
    }

    /// `frame` without the centroids no image can have (NaN, infinite, outside the image), which are
    /// counted: every frame a camera delivers is checked, whether or not it then joins a set.
    fn valid_centroids(&mut self, frame: &CentroidFrame) -> CentroidFrame {
        let mut frame = frame.clone();
        let (w, h) = (f64::from(frame.width), f64::from(frame.height));
        let before = frame.centroids.len();
        // Pixel centres are integers (OpenCV): the image spans -0.5 .. size - 0.5.
        frame.centroids.retain(|c| {
            c.x.is_finite() && c.y.is_finite() && c.x >= -0.5 && c.y >= -0.5 && c.x <= w - 0.5 && c.y <= h - 0.5
        });
        self.stats.invalid_centroids += (before - frame.centroids.len()) as u64;
        frame
    }

    fn on_free_camera(&mut self, sample: &Sample, frame: &CentroidFrame, out: &mut Vec<Event>) {
        let frame = self.valid_centroids(frame);
        let known = match self.freerun.as_mut() {
            Some(fr) => fr.on_frame(sample.device, sample.seq, sample.host_time, &frame, &mut self.freerun_out),
            None => false,
        };
        if !known {
            self.stats.unassignable_samples += 1;
        }
        self.take_free_sets(out);
    }

    /// Change the camera devices (slot order), keeping clocks, counters and the sets being assembled:
    /// their views move to the new slots; a camera that left is no longer waited for, one that joined
    /// is not counted missing from sets started before it. Sets that became complete go to `out`.
    pub fn set_cameras(&mut self, cameras: &[DeviceIndex], out: &mut Vec<Event>) {
        let old: std::collections::HashSet<DeviceIndex> = self.camera_slot.keys().copied().collect();
        self.camera_slot = cameras.iter().enumerate().map(|(slot, d)| (*d, slot)).collect();
        self.cameras = cameras.len();
        let mut complete = None;
        for (&tick, p) in self.pending.iter_mut() {
            let mut views = vec![None; cameras.len()];
            for v in p.views.drain(..).flatten() {
                if let Some(&slot) = self.camera_slot.get(&v.device) {
                    views[slot] = Some(v);
                }
            }
            p.present = views.iter().filter(|v| v.is_some()).count();
            p.expected = cameras.iter().filter(|d| old.contains(d)).count();
            p.views = views;
            if p.present >= p.expected {
                complete = Some(tick);
            }
        }
        if let Some(t) = complete {
            self.emit_through(t, out);
        }
        if let Some(fr) = self.freerun.as_mut() {
            fr.set_cameras(cameras);
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> CoreStats {
        self.stats
    }

    /// Device clock steps detected on a device (see [`mocap_drivers::time::ClockMap`]).
    pub fn clock_steps(&self, device: DeviceIndex) -> u64 {
        self.clocks.get(&device).map(ClockMap::steps).unwrap_or(0)
    }

    /// The current clock fit of a device, if it has a device clock.
    pub fn clock_fit(&self, device: DeviceIndex) -> Option<mocap_drivers::time::ClockFit> {
        self.clocks.get(&device).and_then(ClockMap::fit)
    }

    /// Feed one sample; events that became ready (a frame set complete, a pose) are appended to `out`.
    /// Expiry of incomplete sets is [`AcquisitionCore::on_time`]'s, called once after a whole batch:
    /// after a stall of the pipeline, the queued samples of every camera are in, and expiring sets
    /// before all of them were fed would turn the waiting cameras' samples into late ones.
    pub fn on_sample(&mut self, sample: &Sample, out: &mut Vec<Event>) {
        match &sample.payload {
            Payload::Centroids(frame) => self.on_camera(sample, frame, out),
            Payload::Pose(pose) => {
                self.stats.poses += 1;
                let mapped_time = sample.device_time.and_then(|dt| {
                    let map = self.clocks.entry(sample.device).or_insert_with(|| ClockMap::new(1024));
                    map.observe(dt, sample.host_time);
                    map.to_host(dt)
                });
                out.push(Event::Pose(PoseEvent {
                    device: sample.device,
                    seq: sample.seq,
                    host_time: sample.host_time,
                    mapped_time,
                    pose: *pose,
                }));
            }
            // Images go through detection first (a later stage); trigger edges will drive assembly of
            // free-running cameras. Neither is part of genlocked centroid assembly.
            Payload::Image(_) | Payload::Trigger(_) => {}
        }
    }

    fn on_camera(&mut self, sample: &Sample, frame: &CentroidFrame, out: &mut Vec<Event>) {
        if frame.tick.is_none() && self.freerun.is_some() {
            self.on_free_camera(sample, frame, out);
            return;
        }
        let (Some(&slot), Some(tick)) = (self.camera_slot.get(&sample.device), frame.tick) else {
            self.stats.unassignable_samples += 1;
            return;
        };
        let frame = self.valid_centroids(frame);
        if self.last_emitted.is_some_and(|last| tick <= last) {
            self.stats.late_samples += 1;
            return;
        }
        let cameras = self.cameras;
        let p = self.pending.entry(tick).or_insert_with(|| Pending {
            first_seen: sample.host_time,
            views: vec![None; cameras],
            present: 0,
            expected: cameras,
        });
        if p.views[slot].is_none() {
            p.present += 1;
        }
        p.views[slot] = Some(View { device: sample.device, host_time: sample.host_time, frame });
        if p.present >= p.expected {
            self.emit_through(tick, out);
        }
    }

    /// Let time pass: emit frame sets whose assembly window has expired.
    pub fn on_time(&mut self, now: HostTime, out: &mut Vec<Event>) {
        let window = self.settings.assembly_window_ns;
        let expired = self.pending.iter().filter(|(_, p)| now.0 - p.first_seen.0 > window).map(|(&t, _)| t).next_back();
        if let Some(tick) = expired {
            self.emit_through(tick, out);
        }
        if let Some(fr) = self.freerun.as_mut() {
            fr.on_time(now, &mut self.freerun_out);
            self.take_free_sets(out);
        }
    }

    /// Emit everything pending (end of a run).
    pub fn flush(&mut self, out: &mut Vec<Event>) {
        if let Some(&last) = self.pending.keys().next_back() {
            self.emit_through(last, out);
        }
        if let Some(fr) = self.freerun.as_mut() {
            fr.flush(&mut self.freerun_out);
            self.take_free_sets(out);
        }
    }

    /// Emit every pending set with tick <= `tick`, in order.
    fn emit_through(&mut self, tick: u64, out: &mut Vec<Event>) {
        let rest = self.pending.split_off(&(tick + 1));
        let ready = std::mem::replace(&mut self.pending, rest);
        for (t, p) in ready {
            if let Some(last) = self.last_emitted {
                self.stats.ticks_without_frames += t.saturating_sub(last + 1);
            }
            self.last_emitted = Some(t);
            out.push(Event::FrameSet(self.finish_set(t, p)));
        }
    }

    fn finish_set(&mut self, tick: u64, p: Pending) -> FrameSet {
        let mut stamps: Vec<i64> = p.views.iter().flatten().map(|v| v.host_time.0).collect();
        stamps.sort_unstable();
        let median = stamps.get(stamps.len() / 2).copied().unwrap_or(p.first_seen.0);
        let tol = self.settings.sync_tolerance_ns;
        let out_of_sync = p.views.iter().flatten().filter(|v| (v.host_time.0 - median).abs() > tol).count() as u32;
        let missing = p.expected.saturating_sub(p.present) as u32;
        self.stats.frame_sets += 1;
        if missing == 0 {
            self.stats.complete_sets += 1;
        }
        self.stats.camera_frames_missing += u64::from(missing);
        self.stats.out_of_sync += u64::from(out_of_sync);
        FrameSet { tick, host_time: HostTime(median), views: p.views, missing, out_of_sync }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocap_drivers::{Centroid, DeviceTime};

    const MS: i64 = 1_000_000;

    fn cam(device: u16, tick: u64, t_ms: f64) -> Sample {
        Sample {
            device: DeviceIndex(device),
            seq: tick,
            host_time: HostTime((t_ms * MS as f64) as i64),
            device_time: None,
            payload: Payload::Centroids(CentroidFrame {
                tick: Some(tick),
                width: 10,
                height: 10,
                centroids: vec![Centroid { x: 1.0, y: 2.0, area: 3.0 }],
            }),
        }
    }

    fn core3() -> AcquisitionCore {
        AcquisitionCore::new(
            &[DeviceIndex(0), DeviceIndex(1), DeviceIndex(2)],
            CoreSettings { assembly_window_ns: 20 * MS, sync_tolerance_ns: MS },
        )
    }

    fn sets(ev: &[Event]) -> Vec<&FrameSet> {
        ev.iter()
            .filter_map(|e| match e {
                Event::FrameSet(f) => Some(f),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn complete_set_is_emitted_at_once_in_order() {
        let mut core = core3();
        let mut ev = Vec::new();
        // Tick 1 arrives complete before tick 0 is: tick 0 must come out first (missing camera 2).
        for s in [cam(0, 0, 0.0), cam(1, 0, 0.1), cam(0, 1, 8.3), cam(1, 1, 8.4)] {
            core.on_sample(&s, &mut ev);
        }
        assert!(sets(&ev).is_empty());
        let s = cam(2, 1, 8.5);
        core.on_sample(&s, &mut ev);
        let got = sets(&ev);
        assert_eq!(got.iter().map(|f| f.tick).collect::<Vec<_>>(), vec![0, 1]);
        assert_eq!(got[0].missing, 1);
        assert!(got[0].views[2].is_none());
        assert_eq!(got[1].missing, 0);
        // A late sample for tick 0 is counted, not re-emitted.
        let s = cam(2, 0, 9.0);
        core.on_sample(&s, &mut ev);
        assert_eq!(core.stats().late_samples, 1);
        assert_eq!(core.stats().camera_frames_missing, 1);
    }

    /// Impossible centroids are counted in every frame a camera delivers, also in one that comes too
    /// late for its set (the faults test's counts under a pausing machine depend on it).
    #[test]
    fn invalid_centroids_are_counted_in_late_samples_too() {
        let mut core = core3();
        let mut ev = Vec::new();
        let bad = |device, tick, t_ms| {
            let mut s = cam(device, tick, t_ms);
            if let Payload::Centroids(f) = &mut s.payload {
                f.centroids.push(Centroid { x: f64::NAN, y: 2.0, area: 3.0 });
                f.centroids.push(Centroid { x: 10.5, y: 2.0, area: 3.0 });
            }
            s
        };
        for s in [bad(0, 0, 0.0), cam(1, 0, 0.1), cam(2, 0, 0.2)] {
            core.on_sample(&s, &mut ev);
        }
        assert_eq!(core.stats().invalid_centroids, 2);
        let views = &sets(&ev)[0].views;
        assert_eq!(views[0].as_ref().map(|v| v.frame.centroids.len()), Some(1));
        core.on_sample(&bad(0, 0, 30.0), &mut ev);
        assert_eq!(core.stats().late_samples, 1);
        assert_eq!(core.stats().invalid_centroids, 4);
    }

    #[test]
    fn window_expiry_emits_incomplete_set_and_counts_out_of_sync() {
        let mut core = core3();
        let mut ev = Vec::new();
        for s in [cam(0, 5, 100.0), cam(1, 5, 100.2), cam(2, 5, 103.0)] {
            core.on_sample(&s, &mut ev);
        }
        let got = sets(&ev);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].out_of_sync, 1, "camera 2 is 2.8 ms from the median");
        let s = cam(0, 6, 108.0);
        core.on_sample(&s, &mut ev);
        assert_eq!(sets(&ev).len(), 1);
        core.on_time(HostTime(129 * MS), &mut ev);
        let got = sets(&ev);
        assert_eq!(got.len(), 2);
        assert_eq!(got[1].missing, 2);
        // Ticks 7-9 never arrive; tick 10 does: 3 ticks without frames.
        for d in 0..3 {
            let s = cam(d, 10, 183.0);
            core.on_sample(&s, &mut ev);
        }
        assert_eq!(core.stats().ticks_without_frames, 3);
    }

    #[test]
    fn poses_get_mapped_device_time() {
        let mut core = core3();
        let mut ev = Vec::new();
        for k in 0..100i64 {
            let s = Sample {
                device: DeviceIndex(7),
                seq: k as u64,
                host_time: HostTime(1_000 * MS + k * 4 * MS + 50_000),
                device_time: Some(DeviceTime(k * 4 * MS)),
                payload: Payload::Pose(PoseSample {
                    station: 0,
                    position_m: [0.0; 3],
                    orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
                    quality: 1.0,
                }),
            };
            core.on_sample(&s, &mut ev);
        }
        let Some(Event::Pose(p)) = ev.last() else { panic!("no pose") };
        let mapped = p.mapped_time.unwrap();
        assert!((mapped.0 - p.host_time.0).abs() < 1_000, "{mapped:?} vs {:?}", p.host_time);
        assert_eq!(core.stats().poses, 100);
    }
}
