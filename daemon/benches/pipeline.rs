//! Per-frame cost of the live pipeline on the simulated stage (8 cameras, 0.3 px noise, reflections):
//! - `pipeline_frame_8cam_41markers`: correspondence + triangulation + tracking on the default stage;
//! - `pipeline_frame_8cam_60markers_labelled`: issue 4's latency case, 8 cameras x 60 markers
//!   (the performer's 41 plus 19 more markers on a second, partial body walking beside it), through
//!   correspondence + triangulation + tracking + labelling against the `mocapd-sim-41` marker set
//!   (the labeller initialised from the T-pose that starts the walk). Besides criterion's mean, every
//!   frame of a 20 s walk is timed on its own and p50 / p99 / max printed (target: p99 <= 1 ms on one
//!   core), by the wall clock and by the thread's CPU time (which the scheduler's preemption on a
//!   busy machine does not inflate), seeded from the tracks (the default) and with the full search;
//! - `sim_render_8cam_tick`: the simulator's own rendering.
//!
//! Run: `cargo bench -p mocapd --bench pipeline`. Figures go to BENCHMARKS.md.
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]
// One unsafe block: `clock_gettime` for the thread CPU time (see `thread_cpu_ms`).
#![allow(unsafe_code)]

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use mocap_drivers::{Centroid, CentroidFrame, DeviceIndex, HostTime};
use mocap_engine::track::label::{LabelParams, Labeller};
use mocap_sim::{Stage, StageConfig};
use mocapd::core::{FrameSet, View};
use mocapd::pipeline::LivePipeline;
use nalgebra::{Point3, Vector3};

/// Extra markers for the 60-marker case: the first 19 of the performer's, taken 0.4 s later in its
/// walk and 1.1 m to its side (a second, partial body), projected into every camera that sees them
/// (no occlusion: every extra marker costs correspondence in every camera, the worst case) with the
/// stage's 0.3 px noise.
const EXTRA_MARKERS: usize = 19;

#[path = "common/noise.rs"]
mod noise;
use noise::Noise;

/// Frame sets of the 60-marker case.
fn frame_sets_60(stage: &Stage, ticks: u64) -> Vec<FrameSet> {
    let mut sets = frame_sets(stage, ticks);
    let mut noise = Noise(7);
    let sigma = stage.config().noise_px;
    let offset = Vector3::new(0.0, 1.1, 0.0);
    for set in &mut sets {
        let t = stage.tick_time_s(set.tick) + 0.4;
        let pose = stage.performer().pose(t);
        let extra: Vec<Point3<f64>> =
            stage.performer().marker_positions(&pose).into_iter().take(EXTRA_MARKERS).map(|m| m + offset).collect();
        for (cam, view) in stage.cameras().iter().zip(set.views.iter_mut()) {
            let Some(view) = view else { continue };
            for m in &extra {
                if let Some(px) = cam.project(m) {
                    let px = nalgebra::Point2::new(px.x + sigma * noise.gauss(), px.y + sigma * noise.gauss());
                    if cam.in_image(&px) {
                        view.frame.centroids.push(Centroid { x: px.x, y: px.y, area: 20.0 });
                    }
                }
            }
        }
    }
    sets
}

/// CPU time of the calling thread, ms (`CLOCK_THREAD_CPUTIME_ID`): unlike the wall clock, it does
/// not count the time the scheduler gives other processes, so per-frame figures stay meaningful on a
/// shared machine.
fn thread_cpu_ms() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec; the clock id is a constant the kernel knows.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID)");
    ts.tv_sec as f64 * 1e3 + ts.tv_nsec as f64 * 1e-6
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// Every frame of the 60-marker walk timed on its own (after the labeller has initialised from the
/// T-pose), p50 / p99 / max printed.
fn time_each_frame(stage: &Stage, sets: &[FrameSet], cfg: &mocapd::config::Config) {
    let seeding = if cfg.reconstruction.seed_from_tracks { "seeded from the tracks" } else { "full search" };
    let set = mocapd::solve::load_markerset("mocapd-sim-41").unwrap();
    let mut labeller = Labeller::new(mocapd::solve::label_template(&set), LabelParams::default());
    let mut pipeline =
        LivePipeline::new(&stage.calibration(), cfg.reconstruction, cfg.tracking, stage.config().rate_hz);
    let mut times = Vec::with_capacity(sets.len());
    let mut label_times = Vec::with_capacity(sets.len());
    let mut cpu_times = Vec::with_capacity(sets.len());
    let (mut points, mut labelled) = (0usize, 0usize);
    for s in sets {
        let was_initialised = labeller.is_initialised();
        let (t0, c0) = (Instant::now(), thread_cpu_ms());
        let f = pipeline.process(s);
        let pts: Vec<(u32, Point3<f64>)> = f.points.iter().map(|p| (p.track, Point3::from(p.position_m))).collect();
        let t1 = Instant::now();
        let labels = labeller.update(f.tick, &pts);
        let dt = t0.elapsed().as_secs_f64() * 1e3;
        let cpu = thread_cpu_ms() - c0;
        if was_initialised {
            times.push(dt);
            cpu_times.push(cpu);
            label_times.push(t1.elapsed().as_secs_f64() * 1e3);
            points += pts.len();
            labelled += labels.iter().flatten().count();
        }
    }
    assert!(!times.is_empty(), "the labeller never initialised from the T-pose");
    let mut sorted = times.clone();
    sorted.sort_by(f64::total_cmp);
    label_times.sort_by(f64::total_cmp);
    cpu_times.sort_by(f64::total_cmp);
    eprintln!(
        "8 cameras x 60 markers ({seeding}), correspondence + triangulation + tracking + labelling, {} frames: \
         wall clock p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms, mean {:.3} ms; thread CPU time p50 {:.3} ms, \
         p99 {:.3} ms, max {:.3} ms (labelling alone: p50 {:.3} ms, p99 {:.3} ms); {:.1} points and {:.1} labels \
         per frame",
        times.len(),
        percentile(&sorted, 0.5),
        percentile(&sorted, 0.99),
        sorted[sorted.len() - 1],
        times.iter().sum::<f64>() / times.len() as f64,
        percentile(&cpu_times, 0.5),
        percentile(&cpu_times, 0.99),
        cpu_times[cpu_times.len() - 1],
        percentile(&label_times, 0.5),
        percentile(&label_times, 0.99),
        points as f64 / times.len() as f64,
        labelled as f64 / times.len() as f64,
    );
}

fn frame_sets(stage: &Stage, ticks: u64) -> Vec<FrameSet> {
    let cal = stage.calibration();
    (0..ticks)
        .map(|tick| FrameSet {
            tick,
            host_time: HostTime(tick as i64 * stage.tick_period_ns()),
            views: (0..cal.cameras.len())
                .map(|c| {
                    let f = stage.render(c, tick);
                    Some(View {
                        device: DeviceIndex(c as u16),
                        host_time: HostTime(tick as i64 * stage.tick_period_ns()),
                        frame: CentroidFrame { tick: Some(tick), width: 1280, height: 1024, centroids: f.centroids },
                    })
                })
                .collect(),
            missing: 0,
            out_of_sync: 0,
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let stage = Stage::new(StageConfig::default()).unwrap();
    let cfg = mocapd::config::Config::load(None).unwrap();
    let sets = frame_sets(&stage, 1200);
    let mut pipeline = LivePipeline::new(&stage.calibration(), cfg.reconstruction, cfg.tracking, 120.0);
    let mut k = 0usize;
    c.bench_function("pipeline_frame_8cam_41markers", |b| {
        b.iter(|| {
            let f = pipeline.process(&sets[k % sets.len()]);
            k += 1;
            f.points.len()
        })
    });
    // The 60-marker labelled case on a walk that starts with a 1.5 s T-pose (the labeller's static
    // frame).
    let stage60 = Stage::new(StageConfig { t_pose_s: 1.5, ..StageConfig::default() }).unwrap();
    let sets60 = frame_sets_60(&stage60, 20 * 120);
    time_each_frame(&stage60, &sets60, &cfg);
    let mut unseeded = cfg.clone();
    unseeded.reconstruction.seed_from_tracks = false;
    time_each_frame(&stage60, &sets60, &unseeded);
    // Criterion's own loop: frames in walk order; at the end of the walk a fresh pipeline and
    // labeller are initialised on the T-pose again, outside the timed part.
    let set = mocapd::solve::load_markerset("mocapd-sim-41").unwrap();
    let start = 200usize;
    let fresh = || {
        let mut labeller = Labeller::new(mocapd::solve::label_template(&set), LabelParams::default());
        let mut pipeline = LivePipeline::new(&stage60.calibration(), cfg.reconstruction, cfg.tracking, 120.0);
        for s in &sets60[..start] {
            let f = pipeline.process(s);
            let pts: Vec<(u32, Point3<f64>)> = f.points.iter().map(|p| (p.track, Point3::from(p.position_m))).collect();
            labeller.update(f.tick, &pts);
        }
        (pipeline, labeller)
    };
    let (mut pipeline60, mut labeller) = fresh();
    let mut k = start;
    c.bench_function("pipeline_frame_8cam_60markers_labelled", |b| {
        b.iter_custom(|iters| {
            let mut total = std::time::Duration::ZERO;
            for _ in 0..iters {
                if k == sets60.len() {
                    (pipeline60, labeller) = fresh();
                    k = start;
                }
                let t0 = Instant::now();
                let f = pipeline60.process(&sets60[k]);
                let pts: Vec<(u32, Point3<f64>)> =
                    f.points.iter().map(|p| (p.track, Point3::from(p.position_m))).collect();
                std::hint::black_box(labeller.update(f.tick, &pts));
                total += t0.elapsed();
                k += 1;
            }
            total
        })
    });
    let mut tick = 0u64;
    c.bench_function("sim_render_8cam_tick", |b| {
        b.iter(|| {
            tick += 1;
            (0..8).map(|cam| stage.render(cam, tick).centroids.len()).sum::<usize>()
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
