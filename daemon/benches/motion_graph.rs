//! Motion-graph build cost (issue 9's target: 10 minutes of 120 Hz clips, 72,000 frames, in under
//! 60 s on the 2-core VM, two threads; MOTION_GRAPH_THREADS=1 for one). Times one build of a set made from the reference CMU walk
//! (cmu_131_01.bvh frames 250 .. 800, the moving part, at 120 Hz): every combination of 13 time scales (0.70 .. 1.30, slerp
//! resampling) and 8 turning rates (-30 .. +30 degrees per second, the walk bent about the vertical)
//! of the clip, more combinations until the set holds at least 72,000 frames. Window 40 frames (1/3 s),
//! threshold 3% of the skeleton's height (the `mocap graph build` default).
//!
//! Run: `cargo bench -p mocapd --bench motion_graph` (prints the build time and the counts; skips
//! when the reference data is absent). `MOTION_GRAPH_FRAMES=N` sets another frame target,
//! `MOTION_GRAPH_THRESHOLD=F` the threshold as a fraction of the height.
#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::time::Instant;

use mocap_engine::formats::bvh::{joint_world_positions, read_bvh};
use mocap_engine::formats::reference_data_dir;
use mocap_engine::motion::graph::{build_graph, variants, GraphOptions};

fn main() {
    let Some(dir) = reference_data_dir() else {
        eprintln!("motion_graph bench: reference data not found; skipping");
        return;
    };
    let target: usize = std::env::var("MOTION_GRAPH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(72_000);
    let text = std::fs::read_to_string(dir.join("bvh/cmu_131_01.bvh")).unwrap();
    // The moving part (frames 250 .. 800: side steps and the walk); the standing start and end would make
    // large blocks of near-identical poses, every cell of which is below any threshold.
    let base = variants::split(&read_bvh(&text).unwrap(), 250..800);
    let t0 = Instant::now();
    let scales = [1.0, 0.8, 1.2, 0.9, 1.1, 0.85, 1.15, 0.95, 1.05, 0.75, 1.25, 0.7, 1.3];
    let turns = [0.0, -30.0, 30.0, -20.0, 20.0, -10.0, 10.0, -5.0, 5.0, -15.0, 15.0];
    let mut clips = Vec::new();
    let mut frames = 0;
    'outer: for turn in turns {
        for scale in scales {
            if frames >= target {
                break 'outer;
            }
            let c = variants::curved(&variants::time_scaled(&base, scale).unwrap(), turn).unwrap();
            frames += c.frames.len();
            clips.push(c);
        }
    }
    eprintln!(
        "{} clips, {frames} frames ({:.1} min at 120 Hz), made in {:.1} s",
        clips.len(),
        frames as f64 / 7200.0,
        t0.elapsed().as_secs_f64()
    );
    let p = joint_world_positions(&base, 0);
    let (lo, hi) = p.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), q| (l.min(q[1]), h.max(q[1])));
    let fraction: f64 = std::env::var("MOTION_GRAPH_THRESHOLD").ok().and_then(|v| v.parse().ok()).unwrap_or(0.03);
    let mut opts = GraphOptions::new(40, fraction * (hi - lo));
    opts.threads = std::env::var("MOTION_GRAPH_THREADS").ok().and_then(|v| v.parse().ok()).unwrap_or(2);
    let t0 = Instant::now();
    let mut last = Instant::now();
    let graph = build_graph(&clips, &[], &opts, &mut |p| {
        if last.elapsed().as_secs_f64() >= 1.0 {
            last = Instant::now();
            eprintln!("  {} {}/{} ({:.1} s)", p.stage, p.done, p.total, t0.elapsed().as_secs_f64());
        }
    })
    .unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let s = &graph.stats;
    println!(
        "motion_graph build: {} frames, {} clips, window 40, threshold {:.3}: {:.1} s; coarse cells {} ({:.2e} of the full {:.2e}), \
         coarse distances {}, fine cells {} ({:.2e} of full), {} transitions, kept {} nodes / {} edges ({} transitions)",
        s.frames,
        clips.len(),
        opts.threshold,
        secs,
        s.coarse_cells,
        s.coarse_cells as f64 / s.full_cells as f64,
        s.full_cells as f64,
        s.coarse_exact,
        s.fine_cells,
        s.fine_cells as f64 / s.full_cells as f64,
        s.transitions,
        s.nodes,
        s.edges,
        s.transition_edges
    );
}
